"""vtrace.py: V-trace against a literal reading of eqs. (41)-(42) and a plain
backward loop, GAE and TD(lambda) as its on-policy case, and how it ends pieces."""
import math

import numpy as np
import pytest

import vtrace


def _random_data(rng, T, p_end=0.2, c_bar=1.0):
    """Random rewards/values, terminations, truncations, cuts and truncated ratios."""
    r, v, nv = rng.normal(size=(3, T))
    u = rng.random(T)
    terminated = u < p_end / 2
    ends = u < p_end                      # terminations, truncations and cuts
    ends[-1] = terminated[-1] or rng.random() < 0.5   # vtrace must ignore ends[-1]
    ratio = np.exp(rng.normal(scale=0.8, size=T))
    ratio[rng.random(T) < 0.15] = 0.0     # c = 0 entries
    return r, v, nv, terminated, ends, np.minimum(c_bar, ratio)


def _delta(r, v, nv, terminated, gamma):
    return [r[t] + (0.0 if terminated[t] else gamma * nv[t]) - v[t] for t in range(len(r))]


def _piece_end(ends, t):
    while t < len(ends) - 1 and not ends[t]:
        t += 1
    return t


def _literal_reference(r, v, nv, terminated, ends, c, gamma, lam):
    """Eqs. (41)-(42) as written: K-step estimates, then GAE's lambda-average.

    For a piece with L steps left, the K = 1..L-1 estimates get weight
    (1 - lam) lam^(K-1) and the full one (K = L) keeps the rest, lam^(L-1).
    """
    d = _delta(r, v, nv, terminated, gamma)
    adv, vt = [], []
    for t in range(len(r)):
        L = _piece_end(ends, t) - t + 1

        def a_k(K):   # eq. (42)
            return d[t] + sum(gamma**j * math.prod(c[t + 1:t + j + 1]) * d[t + j]
                              for j in range(1, K))

        def v_k(K):   # eq. (41), product from i = 0
            return v[t] + sum(gamma**j * math.prod(c[t:t + j + 1]) * d[t + j]
                              for j in range(K))

        w = [(1 - lam) * lam**(K - 1) for K in range(1, L)] + [lam**(L - 1)]
        adv.append(sum(wk * a_k(K) for K, wk in enumerate(w, 1)))
        vt.append(sum(wk * v_k(K) for K, wk in enumerate(w, 1)))
    return np.array(adv), np.array(vt)


@pytest.mark.parametrize("impl", [vtrace.vtrace, vtrace.vtrace_loop], ids=["scan", "loop"])
@pytest.mark.parametrize("gamma", [0.9, 0.995])
@pytest.mark.parametrize("lam", [0.0, 0.5, 0.97, 1.0])
@pytest.mark.parametrize("c_bar", [1.0, 2.5])
def test_vtrace_matches_literal_eqs_41_42(impl, gamma, lam, c_bar):
    """Both the scan and the plain recursion against eqs. (41)-(42) written as K-step sums."""
    rng = np.random.default_rng(int(1000 * gamma + 10 * lam + c_bar))
    for T, p_end in [(1, 0.0), (1, 1.0), (2, 0.0), (2, 1.0), (7, 0.3), (40, 0.15),
                     (25, 0.0), (12, 1.0)]:
        data = _random_data(rng, T, p_end, c_bar)
        adv, vt = impl(*data, gamma, lam)
        ref_adv, ref_vt = _literal_reference(*data, gamma, lam)
        assert np.max(np.abs(adv - ref_adv)) < 1e-10
        assert np.max(np.abs(vt - ref_vt)) < 1e-10


@pytest.mark.parametrize("p_end", [0.0, 0.001, 0.05, 0.5, 1.0])
def test_vtrace_matches_backward_loop(p_end):
    rng = np.random.default_rng(7)
    for gamma, lam, c_bar in [(0.995, 0.97, 1.0), (0.9, 0.5, 2.0), (1.0, 1.0, 1.5)]:
        data = _random_data(rng, 3000, p_end, c_bar)
        adv, vt = vtrace.vtrace(*data, gamma, lam)
        ref_adv, ref_vt = vtrace.vtrace_loop(*data, gamma, lam)
        assert np.max(np.abs(adv - ref_adv)) < 1e-10
        assert np.max(np.abs(vt - ref_vt)) < 1e-10


def test_vtrace_last_element_is_an_end_and_flags_may_be_float():
    r, v, nv, term, ends, c = _random_data(np.random.default_rng(3), 50, 0.1)
    term[-1] = False
    ends[-1] = False
    a0, v0 = vtrace.vtrace(r, v, nv, term, ends, c, 0.99, 0.9)
    ends[-1] = True
    a1, v1 = vtrace.vtrace(r, v, nv, term.astype(float), ends.astype(float), c, 0.99, 0.9)
    np.testing.assert_array_equal(a0, a1)
    np.testing.assert_array_equal(v0, v1)
    assert a0[-1] == r[-1] + 0.99 * nv[-1] - v[-1]      # the last advantage is delta


def _consistent_episodes(rng, T, p_end):
    """Data as a runner produces it: next_values[t] = values[t + 1] inside a piece."""
    r, v, nv, term, ends, _ = _random_data(rng, T, p_end)
    inside = ~ends[:-1]
    nv[:-1][inside] = v[1:][inside]
    return r, v, nv, term, ends


def _sb3_style_gae(r, v, nv, terminated, ends, gamma, lam):
    """SB3's reversed GAE loop; a truncation's bootstrap is folded into the reward."""
    T = len(r)
    r = r.copy()
    boot = ends & ~terminated
    boot[-1] = False
    r[boot] += gamma * nv[boot]
    adv = np.zeros(T)
    last_gae_lam = 0.0
    for step in reversed(range(T)):
        if step == T - 1:
            next_non_terminal = 1.0 - terminated[step]
            next_value = nv[step]
        else:
            next_non_terminal = 1.0 - ends[step]
            next_value = v[step + 1]
        delta = r[step] + gamma * next_value * next_non_terminal - v[step]
        last_gae_lam = delta + gamma * lam * next_non_terminal * last_gae_lam
        adv[step] = last_gae_lam
    return adv, adv + v


def _td_lambda_return(r, v, nv, terminated, ends, gamma, lam):
    T = len(r)
    G = np.zeros(T)
    for t in reversed(range(T)):
        boot = 0.0 if terminated[t] else nv[t]
        if t == T - 1 or ends[t]:
            G[t] = r[t] + gamma * boot
        else:
            G[t] = r[t] + gamma * ((1 - lam) * boot + lam * G[t + 1])
    return G


@pytest.mark.parametrize("gamma, lam", [(0.99, 0.95), (0.995, 0.97), (0.9, 0.0), (1.0, 1.0)])
def test_gae_is_vtrace_with_c_one_and_textbook_gae(gamma, lam):
    rng = np.random.default_rng(11)
    for T, p_end in [(1, 0.0), (2, 1.0), (500, 0.02), (300, 0.4)]:
        data = _consistent_episodes(rng, T, p_end)
        adv, vt = vtrace.gae(*data, gamma, lam)
        a1, v1 = vtrace.vtrace(*data, np.ones(T), gamma, lam)
        np.testing.assert_array_equal(adv, a1)
        np.testing.assert_array_equal(vt, v1)
        sb_adv, sb_ret = _sb3_style_gae(*data, gamma, lam)
        assert np.max(np.abs(adv - sb_adv)) < 1e-10
        assert np.max(np.abs(vt - sb_ret)) < 1e-10
        assert np.max(np.abs(vt - _td_lambda_return(*data, gamma, lam))) < 1e-10


def test_time_limit_bootstraps_and_termination_does_not():
    gamma, T = 0.99, 200
    v = np.full(T, 1.0 / (1.0 - gamma))
    r, ones = np.ones(T), np.ones(T)
    truncated = np.zeros(T, bool)
    truncated[[49, 99, 100, 150]] = True
    no_term = np.zeros(T, bool)
    adv, vt = vtrace.vtrace(r, v, v, no_term, truncated, ones, gamma, 0.97)
    assert np.max(np.abs(adv)) < 1e-10
    assert np.max(np.abs(vt - v)) < 1e-10
    # One episode terminating at T-1, values still 1/(1-gamma): with lam = 1 the
    # target telescopes to the exact finite-horizon value (1 - gamma^(T-t))/(1 - gamma).
    term = np.zeros(T, bool)
    term[-1] = True
    _, vt = vtrace.vtrace(r, v, v, term, term, ones, gamma, 1.0)
    exact = (1.0 - gamma ** np.arange(T, 0, -1)) / (1.0 - gamma)
    assert vt[-1] == 1.0
    assert np.max(np.abs(vt - exact)) < 1e-10
    # With the exact finite-horizon values the advantages vanish for any lam.
    nv = np.append(exact[1:], 0.0)
    adv, vt = vtrace.vtrace(r, exact, nv, term, term, ones, gamma, 0.97)
    assert np.max(np.abs(adv)) < 1e-10
    assert np.max(np.abs(vt - exact)) < 1e-10


def test_vtrace_c_placement_hand_computed():
    # gamma = lam = 0.5, V = 0, so delta = r and gamma lam = 0.25.
    r, zeros, c = np.array([1.0, 2.0, 3.0]), np.zeros(3), np.array([0.5, 0.25, 2.0])
    flags = np.zeros(3, bool)
    adv, vt = vtrace.vtrace(r, zeros, zeros, flags, flags, c, 0.5, 0.5)
    # adv_2 = 3; adv_1 = 2 + 0.25 * c_2 * 3 = 3.5; adv_0 = 1 + 0.25 * c_1 * 3.5
    np.testing.assert_array_equal(adv, [1.21875, 3.5, 3.0])
    np.testing.assert_array_equal(vt, c * adv)          # [0.609375, 0.875, 6.0]
    # Using c_t instead of c_{t+1} in the recursion gives a different number:
    # adv_1 = 2 + 0.25 * 0.25 * 3 = 2.1875, adv_0 = 1 + 0.25 * 0.5 * 2.1875.
    # (Shifting c by one makes vtrace's c_{t+1} the original c_t.)
    shifted, _ = vtrace.vtrace(r, zeros, zeros, flags, flags, np.r_[9.0, c[:2]], 0.5, 0.5)
    np.testing.assert_array_equal(shifted, [1.2734375, 2.1875, 3.0])
    assert shifted[0] != adv[0]


@pytest.mark.parametrize("gamma, lam, c_val", [(1.0, 1.0, 1.0), (1.0, 1.0, 1e-300),
                                               (0.995, 0.97, 1.0)])
def test_vtrace_long_piece_underflow(gamma, lam, c_val):
    T = 100_000
    rng = np.random.default_rng(5)
    r, v, nv = rng.normal(size=(3, T))
    flags, c = np.zeros(T, bool), np.full(T, c_val)
    adv, vt = vtrace.vtrace(r, v, nv, flags, flags, c, gamma, lam)
    ref_adv, ref_vt = vtrace.vtrace_loop(r, v, nv, flags, flags, c, gamma, lam)
    assert np.all(np.isfinite(adv)) and np.all(np.isfinite(vt))
    assert np.max(np.abs(adv - ref_adv)) < 1e-10
    assert np.max(np.abs(vt - ref_vt)) < 1e-10


def test_vtrace_float32_in_float32_out():
    data = _random_data(np.random.default_rng(9), 4096, 0.001)
    adv64, vt64 = vtrace.vtrace(*data, 0.995, 0.97)
    r, v, nv, term, ends, c = data
    f = np.float32
    adv32, vt32 = vtrace.vtrace(r.astype(f), v.astype(f), nv.astype(f), term, ends,
                                c.astype(f), 0.995, 0.97)
    assert adv32.dtype == np.float32 and vt32.dtype == np.float32
    scale = np.max(np.abs(adv64))
    assert np.max(np.abs(adv32 - adv64)) < 1e-5 * scale
    assert np.max(np.abs(vt32 - vt64)) < 1e-5 * scale
    g32 = vtrace.gae(r.astype(f), v.astype(f), nv.astype(f), term, ends, 0.995, 0.97)
    assert g32[0].dtype == np.float32 and g32[1].dtype == np.float32


def test_terminal_next_value_is_ignored_and_bad_input_is_rejected():
    r, v, nv, term, ends, c = _random_data(np.random.default_rng(2), 30, 0.3)
    term[-1] = ends[-1] = True
    nv2 = nv.copy()
    nv2[term] = np.nan
    a0, _ = vtrace.vtrace(r, v, nv, term, ends, c, 0.99, 0.9)
    a1, _ = vtrace.vtrace(r, v, nv2, term, ends, c, 0.99, 0.9)
    np.testing.assert_array_equal(a0, a1)
    with pytest.raises(ValueError, match="one length"):
        vtrace.vtrace(r, v[:-1], nv, term, ends, c, 0.99, 0.9)
    with pytest.raises(ValueError, match="ends"):
        vtrace.vtrace(r, v, nv, term, np.zeros(30, bool), c, 0.99, 0.9)
