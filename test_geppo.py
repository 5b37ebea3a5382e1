"""Tests that pin each piece of GePPO's math: gradients against finite
differences, Adam against hand-worked steps, running statistics against numpy,
V-trace against a literal reading of eqs. (41)-(42), the policy weights against
Theorems 2-5, whole runs by a fixed seed, and the sweep and plot scripts (which
never import matplotlib here)."""
import csv
import importlib.util
import inspect
import itertools
import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")      # as geppo.py sets them, before numpy loads BLAS: runs made in this
                                          # process and in child processes then compute alike
import gymnasium as gym
import numpy as np
import pytest
import scipy.optimize

import agent
import cli
import envs
import geppo
import nets
import plot
import runs
import sweep
import vtrace
import weights

HERE = os.path.dirname(os.path.abspath(__file__))     # the scripts under test, README.md and docs/


# ----------------------------------------------------------------------------
# Finite differences
# ----------------------------------------------------------------------------
def numeric_grad(f, x, h=1e-5):
    """Central differences of the scalar f() with respect to every entry of the
    float64 array x, perturbed in place."""
    g = np.zeros_like(x)
    flat, gflat = x.reshape(-1), g.reshape(-1)
    for i in range(flat.size):
        old = flat[i]
        flat[i] = old + h
        fp = f()
        flat[i] = old - h
        fm = f()
        flat[i] = old
        gflat[i] = (fp - fm) / (2 * h)
    return g


def rel_error(a, b):
    """max_i |a_i - b_i| / max(|a_i| + |b_i|, 1e-8): the usual gradient-check error."""
    return np.max(np.abs(a - b) / np.maximum(np.abs(a) + np.abs(b), 1e-8))


SIZES = [5, 7, 6, 3]     # a small net keeps the check fast and still has two hidden layers


def small_policy(seed=0):
    rng = np.random.default_rng(seed)
    theta = nets.policy_init(SIZES, np.array([0.5, 1.0, 2.0]), rng)
    theta[:-3] += 0.3 * rng.standard_normal(theta.size - 3)   # move off the 0.01-gain init
    *p, log_std = nets.views(theta, nets.policy_shapes(SIZES))
    s = rng.standard_normal((9, SIZES[0]))
    a = rng.standard_normal((9, SIZES[-1]))
    return theta, p, log_std, s, a, rng


def policy_grad_error():
    """Relative error of the analytic gradient of L = sum_j c_j log pi(a_j|s_j)."""
    theta, p, log_std, s, a, rng = small_policy()
    c = rng.standard_normal(len(s))
    grad = np.zeros_like(theta)
    *g, g_log_std = nets.views(grad, nets.policy_shapes(SIZES))
    logp, cache = nets.policy_logp(p, log_std, s, a)
    nets.policy_backward(p, log_std, cache, c, g, g_log_std)
    fd = numeric_grad(lambda: c @ nets.policy_logp(p, log_std, s, a)[0], theta)
    return rel_error(grad, fd), rel_error(g_log_std, fd[-3:])


# ----------------------------------------------------------------------------
# nets.py
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("sizes", [SIZES, [5, 7, 1, 1], [5, 1, 6, 3]])   # one-column layers: the outer-product path
def test_mlp_gradients_match_finite_differences(sizes):
    rng = np.random.default_rng(1)
    theta = nets.mlp_init(sizes, 1.0, rng)
    p = nets.views(theta, nets.layer_shapes(sizes))
    x = rng.standard_normal((8, sizes[0]))
    cy = rng.standard_normal((8, sizes[-1]))       # L = sum(cy * y)
    grad = np.zeros_like(theta)
    dx = nets.mlp_backward(p, nets.mlp_forward(p, x)[1], cy, nets.views(grad, nets.layer_shapes(sizes)))
    loss = lambda: np.sum(cy * nets.mlp_forward(p, x)[0])
    err_theta, err_x = rel_error(grad, numeric_grad(loss, theta)), rel_error(dx, numeric_grad(loss, x))
    print(f"mlp {sizes}: max rel error theta {err_theta:.2e}, input {err_x:.2e}")
    assert err_theta < 1e-6 and err_x < 1e-6


def test_policy_logp_gradients_match_finite_differences():
    err, err_log_std = policy_grad_error()
    print(f"gaussian log pi: max rel error theta {err:.2e}, log std {err_log_std:.2e}")
    assert err < 1e-6 and err_log_std < 1e-6


def test_gradient_check_catches_a_broken_derivative(monkeypatch):
    """Drop the '-1' of d log pi / d log sigma = z^2 - 1: the check must fail."""
    monkeypatch.setattr(nets, "gaussian_logp_backward",
                        lambda z, log_std, d: (d[:, None] * z * np.exp(-log_std), d @ (z * z)))
    assert policy_grad_error()[1] > 1e-2
    monkeypatch.undo()
    # and a wrong tanh derivative (1 - h instead of 1 - h^2) in the MLP backward
    def broken(p, h, dy, g, input_grad=True):
        dz = dy
        for l in range(len(p) // 2 - 1, -1, -1):
            np.matmul(h[l].T, dz, out=g[2 * l])
            np.sum(dz, axis=0, out=g[2 * l + 1])
            dz = (dz @ p[2 * l].T) * (1.0 - h[l])
    monkeypatch.setattr(nets, "mlp_backward", broken)
    assert policy_grad_error()[0] > 1e-2


def test_value_loss_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    sizes = [5, 7, 6, 1]
    theta = nets.value_init(sizes, rng)
    p = nets.views(theta, nets.layer_shapes(sizes))
    s, target, w = rng.standard_normal((10, 5)), rng.standard_normal(10), rng.uniform(0.5, 2, 10)
    grad = np.zeros_like(theta)
    loss = nets.value_loss(p, s, target, w, nets.views(grad, nets.layer_shapes(sizes)))
    assert np.isclose(loss, 0.5 * np.mean(w * (nets.value(p, s) - target) ** 2))
    g = nets.views(np.zeros_like(theta), nets.layer_shapes(sizes))
    err = rel_error(grad, numeric_grad(lambda: nets.value_loss(p, s, target, w, g), theta))
    print(f"value loss: max rel error {err:.2e}")
    assert err < 1e-6


def test_gaussian_logp_matches_the_density_and_sampling():
    theta, p, log_std, s, a, rng = small_policy()
    logp, _ = nets.policy_logp(p, log_std, s, a)
    mu, sd = nets.policy_mean(p, s), np.exp(log_std)
    density = np.prod(np.exp(-0.5 * ((a - mu) / sd) ** 2) / (sd * np.sqrt(2 * np.pi)), axis=1)
    np.testing.assert_allclose(np.exp(logp), density, rtol=1e-12)
    noise1, logp1 = nets.policy_noise(log_std, rng.standard_normal(3))
    a1 = nets.policy_mean(p, s[0]) + noise1                                          # 1-D fast path
    np.testing.assert_allclose(logp1, nets.policy_logp(p, log_std, s[:1], a1[None])[0][0], rtol=1e-12)
    noise, logp_draws = nets.policy_noise(log_std, rng.standard_normal((4000, 3)))
    draws = nets.policy_mean(p, s[:1]) + noise
    np.testing.assert_allclose(logp_draws, nets.policy_logp(p, log_std, np.repeat(s[:1], 4000, 0), draws)[0],
                               rtol=1e-12)
    assert np.all(np.abs(draws.mean(0) - mu[0]) < 4 * sd / np.sqrt(4000))
    assert np.all(np.abs(draws.std(0) / sd - 1) < 0.05)
    entropy_mc = -np.mean(nets.policy_logp(p, log_std, np.repeat(s[:1], 4000, 0), draws)[0])
    assert abs(nets.entropy(log_std) - entropy_mc) < 0.1


def test_initial_std_is_a_multiple_of_half_the_action_range():
    np.testing.assert_allclose(nets.initial_std([-1, -3], [1, 3], 0.5), [0.5, 1.5])
    np.testing.assert_allclose(nets.initial_std([-np.inf, 0], [np.inf, 4], 2.0), [2.0, 4.0])


def test_orthogonal_init_has_orthonormal_columns_or_rows_times_gain():
    rng = np.random.default_rng(3)
    for shape, gain in [((17, 64), np.sqrt(2)), ((64, 64), np.sqrt(2)), ((64, 6), 0.01), ((64, 1), 1.0)]:
        W = nets.orthogonal(shape, gain, rng)
        assert W.shape == shape
        gram = W @ W.T if shape[0] <= shape[1] else W.T @ W
        np.testing.assert_allclose(gram, gain ** 2 * np.eye(min(shape)), atol=1e-12)
    sizes = [17, 64, 64, 6]
    theta = nets.mlp_init(sizes, 0.01, rng)
    W1, b1, W2, b2, W3, b3 = nets.views(theta, nets.layer_shapes(sizes))
    assert not (b1.any() or b2.any() or b3.any())
    np.testing.assert_allclose(W3.T @ W3, 1e-4 * np.eye(6), atol=1e-15)
    np.testing.assert_allclose(W2.T @ W2, 2 * np.eye(64), atol=1e-12)


def test_views_share_memory_with_the_flat_vector():
    theta = np.zeros(nets.policy_init(SIZES, np.ones(3), np.random.default_rng(0)).size)
    *p, log_std = nets.views(theta, nets.policy_shapes(SIZES))
    theta += 1.0
    assert all(np.all(v == 1.0) for v in p) and np.all(log_std == 1.0)
    with pytest.raises(AssertionError):
        nets.views(theta, nets.policy_shapes(SIZES)[:-1])


def test_adam_first_steps_by_hand():
    theta, g = np.array([1.0, -2.0]), np.array([0.5, -4.0])
    st = nets.adam_init(theta)
    nets.adam_step(theta, g, st, lr=0.1)
    # t=1: m_hat = g, v_hat = g^2, so the step is lr * sign(g) (up to eps)
    np.testing.assert_allclose(theta, [1.0 - 0.1, -2.0 + 0.1], rtol=1e-7)
    theta1 = theta.copy()
    g2 = np.array([-1.0, 2.0])
    nets.adam_step(theta, g2, st, lr=0.05)     # the rate may change between steps
    m = 0.9 * 0.1 * g + 0.1 * g2
    v = 0.999 * 0.001 * g ** 2 + 0.001 * g2 ** 2
    step = 0.05 * (m / (1 - 0.9 ** 2)) / (np.sqrt(v / (1 - 0.999 ** 2)) + 1e-8)
    np.testing.assert_allclose(theta, theta1 - step, rtol=1e-12)
    # the first moment, worked out for the first entry: 0.9 * 0.1 * 0.5 + 0.1 * (-1) = -0.055
    np.testing.assert_allclose(st["m"], [-0.055, 0.9 * 0.1 * -4.0 + 0.1 * 2.0], rtol=1e-12)
    assert st["t"] == 2


def test_adam_groups_are_separate_adam_steps():
    """lr as ((size, rate), ...), train's form (eta for theta, the critic's rate for phi),
    is Adam on each group alone with its own rate, bias corrections included."""
    rng = np.random.default_rng(0)
    theta, gs = rng.standard_normal(7), rng.standard_normal((3, 7))
    parts = [theta[:4].copy(), theta[4:].copy()]
    st, st_parts = nets.adam_init(theta), [nets.adam_init(x) for x in parts]
    for t, (g, (r1, r2)) in enumerate(zip(gs, [(0.1, 0.02), (0.05, 0.02), (0.2, 0.01)])):
        nets.adam_step(theta, g, st, ((4, r1), (3, r2)))
        nets.adam_step(parts[0], g[:4], st_parts[0], r1)
        nets.adam_step(parts[1], g[4:], st_parts[1], r2)
        np.testing.assert_allclose(theta, np.concatenate(parts), rtol=1e-14)
    with pytest.raises(AssertionError, match="do not cover theta"):
        nets.adam_step(theta, gs[0], st, ((4, 0.1), (2, 0.1)))


def test_clip_grad_norm():
    small = np.array([0.3, -0.4])
    assert np.isclose(nets.clip_grad_norm(small, 0.5), 0.5) and np.allclose(small, [0.3, -0.4])
    big = np.array([3.0, -4.0, 12.0])
    assert np.isclose(nets.clip_grad_norm(big, 0.5), 13.0)
    np.testing.assert_allclose(big, np.array([3.0, -4.0, 12.0]) * 0.5 / 13.0)
    assert np.isclose(np.linalg.norm(big), 0.5)


def test_running_stats_over_uneven_chunks_equal_numpy():
    rng = np.random.default_rng(4)
    x = rng.normal(3.0, 2.0, (1000, 4)) * [1, 10, 0.1, 1e3]
    st = nets.stats_init(4)
    for chunk in np.split(x, [1, 2, 10, 11, 400, 999]):
        nets.stats_update(st, chunk)
    assert st["count"] == 1000
    np.testing.assert_allclose(st["mean"], x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(st["var"], x.var(0), rtol=1e-10)
    z = nets.normalize(st, x)
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-9)
    np.testing.assert_allclose(z.std(0), 1, rtol=1e-6)
    assert nets.normalize(st, x.mean(0) + 1e6).max() == 10.0      # clipped to +-10
    r = nets.stats_init()                                            # scalar stats: reward scale
    nets.stats_update(r, np.array([1.0, 3.0]))
    assert np.isclose(nets.scale(r, np.array(2.0)), 2.0 / np.sqrt(1.0 + 1e-8))  # divides, no centring
    np.testing.assert_array_equal(nets.scale(r, np.array([-50.0, 50.0])), [-10.0, 10.0])   # clipped to +-10


# ----------------------------------------------------------------------------
# vtrace.py: eqs. (41)-(42), GAE
# ----------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------
# weights.py: Theorems 2-5, Lemma 4, eqs. (36)-(40)
# ----------------------------------------------------------------------------
CASES = [(2, 3), (2, 10), (3, 7), (3, 12), (5, 9), (5, 20), (8, 30)]  # (B, M_max)


def padded(nu, M_max):
    return np.pad(nu, (0, M_max - nu.size))


def test_table2_theorem5_b2():
    nu = weights.optimal_weights(2)
    np.testing.assert_allclose(nu, [0.4, 0.3, 0.2, 0.1], rtol=0, atol=1e-9)
    assert nu.size == 4
    assert weights.clip_epsilon(0.2, nu) == pytest.approx(0.1, abs=1e-10)
    np.testing.assert_array_equal(weights.policy_weights("optimal-ess", 2), nu)
    raw = weights.optimal_weights(2, prune=0)  # before pruning; round-off (< TOL) counts as 0
    assert raw.size == 4
    raw = padded(raw, 10)
    np.testing.assert_allclose(raw, [0.4, 0.3, 0.2, 0.1] + [0] * 6, rtol=0, atol=1e-9)


@pytest.mark.parametrize("B", [1, 2, 3, 5, 10])
def test_uniform_closed_forms(B):
    eps = 0.2
    nu2 = weights.policy_weights("uniform-m-b", B)  # Theorem 2, eqs. (32), (33)
    np.testing.assert_allclose(nu2, np.full(B, 1 / B))
    assert weights.clip_epsilon(eps, nu2) == pytest.approx(2 / (B + 1) * eps, rel=1e-12)
    assert weights.tv_change_factor(nu2, B) == pytest.approx(2 * B / (B + 1), rel=1e-12)
    assert weights.effective_sample_size(nu2) == pytest.approx(B, rel=1e-12)
    nu3 = weights.policy_weights("uniform-2b-1", B)  # Theorem 3, eqs. (34), (35)
    assert nu3.size == 2 * B - 1
    assert weights.clip_epsilon(eps, nu3) == pytest.approx(eps / B, rel=1e-12)
    assert weights.tv_change_factor(nu3, B) == pytest.approx(1.0, rel=1e-12)
    assert weights.effective_sample_size(nu3) == pytest.approx(2 * B - 1, rel=1e-12)


@pytest.mark.parametrize("objective", ["ess", "tv"])
@pytest.mark.parametrize("prune", [0.0, 0.01])
def test_b1_is_ppo(objective, prune):
    nu = weights.optimal_weights(1, M_max=10, objective=objective, prune=prune)
    np.testing.assert_array_equal(nu, [1.0])
    assert weights.clip_epsilon(0.2, nu) == 0.2
    assert weights.tv_change_factor(nu, 1) == 1.0


def kkt_residuals(nu, B, objective):
    """Stationarity residual, smallest dual variable and complementary slackness of
    nu for eq. (40) ("ess") or eq. (38) ("tv"), multipliers fitted by least squares
    over the equality constraints, the ESS constraint and the active bounds nu_i = 0."""
    M = nu.size
    c = np.arange(1.0, M + 1)
    active = np.flatnonzero(nu < 1e-6)
    bounds = -np.eye(M)[:, active]  # gradient of -nu_i <= 0 is -e_i
    if objective == "ess":  # grad ||nu||^2 + lam1 * 1 + lam2 * c + kappa . (-e_i) = 0
        grad, A = 2 * nu, np.column_stack([np.ones(M), c, bounds])
        duals_start, slack = 2, 0.0  # lam1, lam2 are free (equalities)
    else:  # grad c.nu + lam * 1 + mu * 2 nu + kappa . (-e_i) = 0, mu >= 0
        grad, A = c, np.column_stack([np.ones(M), 2 * nu, bounds])
        duals_start, slack = 1, nu @ nu - 1 / B
    mult, *_ = np.linalg.lstsq(A, -grad, rcond=None)
    stationarity = np.abs(grad + A @ mult).max()
    duals = mult[duals_start:]  # mu (tv only) and kappa must be >= 0
    comp = abs(mult[1] * slack) if objective == "tv" else 0.0
    return stationarity, (duals.min() if duals.size else 0.0), comp


@pytest.mark.parametrize("B,M_max", CASES)
def test_theorem5_optimal(B, M_max):
    nu = padded(weights.optimal_weights(B, M_max, "ess", prune=0), M_max)
    c = np.arange(1.0, M_max + 1)
    assert abs(nu.sum() - 1) < 1e-9 and abs(nu @ c - B) < 1e-9 and nu.min() >= 0
    stat, dual_min, _ = kkt_residuals(nu, B, "ess")
    assert stat < 1e-7 and dual_min > -1e-7
    # Random feasible points of eq. (40): a random distribution mixed with e_0 or
    # e_{M-1} so that E[i+1] = B exactly; none may have a smaller sum nu_i^2.
    q = np.random.default_rng(B * 100 + M_max).dirichlet(np.full(M_max, 0.5), size=2000)
    m = q @ c
    end = np.where(m > B, 0, M_max - 1)
    t = np.where(m > B, (m - B) / (m - 1), (B - m) / (M_max - m))
    q = (1 - t)[:, None] * q + t[:, None] * np.eye(M_max)[end]
    np.testing.assert_allclose(q @ c, B, atol=1e-9)
    assert np.min(np.sum(q * q, axis=1)) >= nu @ nu - 1e-12
    # Beats the uniform Theorem 3 weights: ESS >= 2B-1.
    assert weights.effective_sample_size(nu) >= 2 * B - 1 - 1e-9


@pytest.mark.parametrize("B,M_max", CASES + [(2, 2), (4, 4)])
def test_theorem4_optimal(B, M_max):
    nu = padded(weights.optimal_weights(B, M_max, "tv", prune=0), M_max)
    c = np.arange(1.0, M_max + 1)
    assert abs(nu.sum() - 1) < 1e-9 and nu @ nu <= 1 / B + 1e-9 and nu.min() >= 0
    if M_max > B:  # at M_max = B the feasible set is one point, no multipliers exist
        stat, dual_min, comp = kkt_residuals(nu, B, "tv")
        assert stat < 1e-5 and dual_min > -1e-7 and comp < 1e-7
    # Random feasible points of eq. (38): a random distribution q mixed with the
    # uniform u over M_max until ||q||^2 <= 1/B; none may have a smaller E[i+1].
    q = np.random.default_rng(B * 100 + M_max).dirichlet(np.full(M_max, 0.5), size=2000)
    sq = np.sum(q * q, axis=1)
    keep = np.sqrt(np.clip((1 / B - 1 / M_max) / np.maximum(sq - 1 / M_max, 1e-300), 0, 1))
    q = keep[:, None] * q + (1 - keep)[:, None] / M_max
    assert np.max(np.sum(q * q, axis=1)) <= 1 / B + 1e-12
    assert np.min(q @ c) >= nu @ c - 1e-9
    # Beats the uniform Theorem 2 weights: TV factor >= 2B/(B+1).
    assert weights.tv_change_factor(nu, B) >= 2 * B / (B + 1) - 1e-9


def truncated_linear_ess(B, M_max):
    """Closed form of eq. (40) from its KKT conditions: nu_i = max(0, a - b i);
    try every support size K and keep the feasible profile of least sum nu_i^2."""
    best = None
    for K in range(1, M_max + 1):
        i = np.arange(K)
        A = np.array([[K, -i.sum()], [(i + 1).sum(), -(i * (i + 1)).sum()]], dtype=float)
        a, b = np.linalg.lstsq(A, [1.0, B], rcond=None)[0]
        nu = padded(a - b * i, M_max)
        if nu.min() >= -1e-12 and abs(nu.sum() - 1) < 1e-9 and abs(nu @ np.arange(1, M_max + 1) - B) < 1e-9:
            if best is None or nu @ nu < best @ best:
                best = nu
    return best


def truncated_linear_tv(B, M_max):
    """Closed form of eq. (38) from its KKT conditions: nu_i proportional to
    max(0, t - i), with t set so that sum nu_i^2 = 1/B (the constraint is active for B > 1)."""
    i = np.arange(M_max)
    profile = lambda t: np.maximum(0, t - i) / np.maximum(0, t - i).sum()
    t = scipy.optimize.brentq(lambda t: profile(t) @ profile(t) - 1 / B, 1.0, 1e8, xtol=1e-13)
    return profile(t)


@pytest.mark.parametrize("B,M_max", CASES)
def test_weights_closed_form_profiles(B, M_max):
    ess = padded(weights.optimal_weights(B, M_max, "ess", prune=0), M_max)
    np.testing.assert_allclose(ess, truncated_linear_ess(B, M_max), rtol=0, atol=1e-8)
    tv = padded(weights.optimal_weights(B, M_max, "tv", prune=0), M_max)
    np.testing.assert_allclose(tv, truncated_linear_tv(B, M_max), rtol=0, atol=1e-6)


def test_weights_pruning_drops_tail_and_renormalises():
    raw = weights.optimal_weights(3, 12, "tv", prune=0)
    nu = weights.optimal_weights(3, 12, "tv", prune=0.06)
    kept = raw[raw >= 0.06]
    assert nu.size == kept.size < raw.size
    np.testing.assert_allclose(nu, kept / kept.sum(), rtol=1e-12)


def test_weights_pruning_keeps_a_weight_at_the_threshold(monkeypatch):
    """Only weights below `prune` are dropped: one at it is kept, to the solver's
    tolerance TOL. Table 2's nu (Theorem 5, eq. (40), B = 2) keeps its 0.1 at
    --prune 0.1, though SLSQP returns it a round-off below 0.1; a weight clearly
    below the threshold goes and the rest are renormalised."""
    table2 = weights.optimal_weights(2)
    np.testing.assert_array_equal(weights.optimal_weights(2, prune=0.1), table2)
    np.testing.assert_allclose(table2, [0.4, 0.3, 0.2, 0.1], rtol=0, atol=1e-9)
    # a solver that returns the weights exactly: 0.1 is at the threshold
    exact = lambda *a, **k: scipy.optimize.OptimizeResult(x=np.array([0.4, 0.3, 0.2, 0.1] + [0.0] * 6),
                                                          success=True, message="ok")
    monkeypatch.setattr(scipy.optimize, "minimize", exact)
    np.testing.assert_allclose(weights.optimal_weights(2, prune=0.1), [0.4, 0.3, 0.2, 0.1], rtol=1e-12)
    assert weights.optimal_weights(2, prune=0.1 + weights.TOL / 2).size == 4          # within the tolerance
    np.testing.assert_allclose(weights.optimal_weights(2, prune=0.1 + 1e-6), [4 / 9, 3 / 9, 2 / 9], rtol=1e-12)


@pytest.mark.parametrize("call,match", [
    (lambda: weights.optimal_weights(0), r"B must be an integer >= 1"),
    (lambda: weights.optimal_weights(2.5), r"B must be an integer >= 1"),
    (lambda: weights.optimal_weights(3, M_max=4, objective="ess"), r"M_max >= 2B-1 = 5"),
    (lambda: weights.optimal_weights(3, M_max=2, objective="tv"), r"M_max >= B = 3"),
    (lambda: weights.optimal_weights(2, prune=1.0), r"prune must be in \[0, 1\)"),
    (lambda: weights.optimal_weights(2, prune=-0.1), r"prune must be in \[0, 1\)"),
    (lambda: weights.optimal_weights(2, prune=0.5), r"prune=0.5 removes every weight"),
    (lambda: weights.optimal_weights(2, objective="kl"), r"objective must be 'ess'"),
    (lambda: weights.clip_epsilon(0.0, [1.0]), r"eps_ppo must be positive and finite"),
    (lambda: weights.clip_epsilon(-0.2, [1.0]), r"eps_ppo must be positive and finite"),
    (lambda: weights.clip_epsilon(math.inf, [1.0]), r"eps_ppo must be positive and finite"),
    (lambda: weights.effective_sample_size([0.5, 0.6]), r"sum nu_i = 1"),
    (lambda: weights.tv_change_factor([1.0], 0), r"B must be an integer >= 1"),
    (lambda: weights.uniform_weights(0), r"M must be an integer >= 1"),
    (lambda: weights.policy_weights("optimal", 2),
     r"uniform-m-b, uniform-2b-1, optimal-tv, optimal-ess"),
])
def test_weights_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_weights_large_m_max_and_the_single_feasible_point():
    """The paper suggests a large M_max; the optimum does not move. With M_max = B,
    Theorem 4's only feasible nu is uniform (sum nu_i^2 >= 1/M, equality only there)."""
    np.testing.assert_allclose(weights.optimal_weights(2, 100, "ess"), [0.4, 0.3, 0.2, 0.1], atol=1e-9)
    np.testing.assert_allclose(padded(weights.optimal_weights(3, 90, "ess", 0), 90),
                               padded(weights.optimal_weights(3, 7, "ess", 0), 90), atol=1e-9)
    np.testing.assert_array_equal(weights.optimal_weights(13, 13, "tv", 0), np.full(13, 1 / 13))


def test_weights_solver_failure_is_an_error(monkeypatch):
    fail = lambda *a, **k: scipy.optimize.OptimizeResult(x=np.full(10, 0.1), success=False,
                                                         message="Iteration limit reached")
    monkeypatch.setattr(scipy.optimize, "minimize", fail)
    with pytest.raises(RuntimeError, match="Iteration limit reached"):
        weights.optimal_weights(2)
    # "Success" with infeasible weights (E[i+1] = 5.5, not B = 2) is also refused.
    lie = lambda *a, **k: scipy.optimize.OptimizeResult(x=np.full(10, 0.1), success=True, message="ok")
    monkeypatch.setattr(scipy.optimize, "minimize", lie)
    with pytest.raises(RuntimeError, match="violates its constraints by 3.5"):
        weights.optimal_weights(2)


def test_weights_cli_table(capsys):
    assert weights.main(["--B", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = re.split(r"\s{2,}", lines[1].strip())
    rows = {r[0]: dict(zip(header, r)) for r in (re.split(r"\s{2,}", ln.strip()) for ln in lines[2:])}
    assert len(rows) == 4
    t5 = rows["Theorem 5 (optimal ESS)"]
    assert float(t5["eps_GePPO"]) == pytest.approx(0.1, abs=1e-4)
    assert int(t5["M"]) == 4 and float(t5["ESS/n"]) == pytest.approx(10 / 3, abs=1e-3)
    assert [float(w) for w in t5["nu"].split()] == [0.4, 0.3, 0.2, 0.1]
    assert float(rows["Theorem 2 (uniform, M=B)"]["TV factor"]) == pytest.approx(4 / 3, abs=1e-4)


def test_weights_cli_bad_input_is_an_argparse_error():
    script = Path(weights.__file__)
    out = subprocess.run([sys.executable, str(script), "--B", "6"], capture_output=True, text=True)
    assert out.returncode == 2
    assert "M_max >= 2B-1 = 11" in out.stderr and "Traceback" not in out.stderr


# ----------------------------------------------------------------------------
# geppo.py: the objective
# ----------------------------------------------------------------------------


def objective_batch(seed=5, n=12):
    """A policy, a batch of off-policy samples with r_k != 1, weights and raw advantages."""
    theta, p, log_std, s, a, rng = small_policy(seed)
    s, a = rng.standard_normal((n, SIZES[0])), rng.standard_normal((n, SIZES[-1]))
    logp = nets.policy_logp(p, log_std, s, a)[0]
    r_k = rng.uniform(0.7, 1.3, n)                      # pi_k / pi_beh, pi_k taken as the current policy
    logp_beh = logp - np.log(r_k)
    w = rng.choice([1.6, 1.2, 0.8, 0.4], n)             # M nu_i for ages 0..3 of nu = [0.4, 0.3, 0.2, 0.1]
    adv = rng.standard_normal(n)
    return theta, p, log_std, s, a, logp_beh, r_k, w, adv


def test_policy_loss_gradient_matches_finite_differences_clipped_and_not():
    theta, p, log_std, s, a, logp_beh, r_k, w, adv = objective_batch()
    theta[:-3] += 0.05 * np.random.default_rng(9).standard_normal(theta.size - 3)   # move pi away from pi_k
    eps = 0.1
    grad = np.zeros_like(theta)
    *g, g_log_std = nets.views(grad, nets.policy_shapes(SIZES))
    geppo.policy_loss(p, log_std, s, a, logp_beh, r_k, adv, w, eps, g, g_log_std)
    r = np.exp(nets.policy_logp(p, log_std, s, a)[0] - logp_beh)
    outside = np.abs(r - r_k) > eps
    assert 0 < outside.sum() < len(r), "the batch must hold both clipped and unclipped samples"
    *scratch, scratch_log_std = nets.views(np.zeros_like(theta), nets.policy_shapes(SIZES))
    fd = numeric_grad(lambda: geppo.policy_loss(p, log_std, s, a, logp_beh, r_k, adv, w, eps, scratch, scratch_log_std),
                      theta)
    err = rel_error(grad, fd)
    print(f"GePPO policy loss: max rel error {err:.2e}, {outside.sum()} of {len(r)} samples outside the clip")
    assert err < 1e-6


def test_objective_with_one_policy_is_ppos_clipped_surrogate():
    theta, p, log_std, s, a, logp_beh, r_k, w, adv = objective_batch(seed=6, n=40)
    logp_beh = nets.policy_logp(p, log_std, s, a)[0] + 0.3 * np.random.default_rng(1).standard_normal(40)
    eps, g = 0.2, nets.views(np.zeros_like(theta), nets.policy_shapes(SIZES))
    loss = geppo.policy_loss(p, log_std, s, a, logp_beh, np.ones(40), adv, np.ones(40), eps, g[:-1], g[-1])
    A = (adv - adv.mean()) / (adv.std() + 1e-8)
    logp = nets.policy_logp(p, log_std, s, a)[0]
    total = 0.0
    for j in range(40):                                  # PPO, eq. (7) of Schulman et al. (2017), per sample
        ratio = np.exp(logp[j] - logp_beh[j])
        total += min(ratio * A[j], min(max(ratio, 1 - eps), 1 + eps) * A[j])
    assert np.isclose(loss, -total / 40, rtol=1e-12)


def test_standardised_advantage_makes_the_starting_objective_zero():
    """Eq. (43): r_k w A has mean zero after standardisation, so at theta = theta_k
    (r = r_k) the objective is exactly zero."""
    theta, p, log_std, s, a, logp_beh, r_k, w, adv = objective_batch(seed=7, n=30)
    g = nets.views(np.zeros_like(theta), nets.policy_shapes(SIZES))
    loss = geppo.policy_loss(p, log_std, s, a, logp_beh, r_k, adv + 5.0, w, 0.1, g[:-1], g[-1])
    assert abs(loss) < 1e-12


def test_objective_against_a_per_sample_loop():
    """The clipped objective written out sample by sample with r_k != 1, w != 1
    and samples beyond both ends of the clip: the additive clip [r_k - eps,
    r_k + eps] and eq. (43)'s centring and scale as the code follows them."""
    theta, p, log_std, s, a, logp_beh, r_k, w, adv = objective_batch(seed=8, n=60)
    theta[:-3] += 0.08 * np.random.default_rng(4).standard_normal(theta.size - 3)   # move pi away from pi_k
    eps, n = 0.1, 60
    g = nets.views(np.zeros_like(theta), nets.policy_shapes(SIZES))
    loss = geppo.policy_loss(p, log_std, s, a, logp_beh, r_k, adv, w, eps, g[:-1], g[-1])
    logp = nets.policy_logp(p, log_std, s, a)[0]
    x = [r_k[j] * w[j] * adv[j] for j in range(n)]
    mu = (sum(x) / n) / (sum(r_k[j] * w[j] for j in range(n)) / n)
    sigma = math.sqrt(sum(xj * xj for xj in x) / n - (sum(x) / n) ** 2)

    def objective(lo, hi):
        total = 0.0
        for j in range(n):
            r, A = math.exp(logp[j] - logp_beh[j]), (adv[j] - mu) / (sigma + 1e-8)
            total += w[j] * min(r * A, min(max(r, lo(j)), hi(j)) * A)
        return -total / n
    r = np.exp(logp - logp_beh)
    assert (r < r_k - eps).any() and (r > r_k + eps).any(), "samples beyond both ends of the clip"
    assert np.isclose(loss, objective(lambda j: r_k[j] - eps, lambda j: r_k[j] + eps), rtol=1e-12)
    # the multiplicative clip r_k (1 +- eps) gives another number: the test tells them apart
    assert not np.isclose(loss, objective(lambda j: r_k[j] * (1 - eps), lambda j: r_k[j] * (1 + eps)), rtol=1e-6)


def test_adapt_lr_keeps_the_tv_step_in_its_band():
    eps, alpha, beta = 0.1, 0.03, 0.5          # band [beta eps/2, eps/2] = [0.025, 0.05]
    assert geppo.adapt_lr(1e-3, 0.06, eps, alpha, beta) == 1e-3 / 1.03       # too far: smaller steps
    assert geppo.adapt_lr(1e-3, 0.01, eps, alpha, beta) == 1e-3 * 1.03       # too short: larger steps
    for tv in (0.025, 0.04, 0.05):                                            # inside, ends included
        assert geppo.adapt_lr(1e-3, tv, eps, alpha, beta) == 1e-3


def test_age_weights_follow_nu_and_the_warm_up_rule():
    nu, n = np.array([0.4, 0.3, 0.2, 0.1]), 3
    w = geppo.age_weights(nu, 4, n)                 # full buffer, oldest batch first
    np.testing.assert_allclose(w, np.repeat([0.4, 0.8, 1.2, 1.6], n))
    w2 = geppo.age_weights(nu, 2, n)                # two batches: nu cut to [0.4, 0.3] and renormalised, M = 2
    np.testing.assert_allclose(w2, np.repeat([2 * 0.3 / 0.7, 2 * 0.4 / 0.7], n))
    assert np.isclose(w.mean(), 1) and np.isclose(w2.mean(), 1) and np.all(geppo.age_weights(nu, 1, n) == 1)


def test_bound_terms_match_a_direct_computation():
    """Each column of the bound audit against eqs. (23), (25), (27), (36) written
    per age with the weights nu, on a buffer of 3 batches of 5 (warm-up: M = 4)."""
    rng = np.random.default_rng(11)
    nu, n, k, eps = np.array([0.4, 0.3, 0.2, 0.1]), 5, 3, 0.1
    age = np.repeat(np.arange(k)[::-1], n)                        # oldest first, as in the buffer
    nu_k = nu[:k] / nu[:k].sum()
    w = k * nu_k[age]
    r_k, r, adv = rng.uniform(0.8, 1.2, k * n), rng.uniform(0.7, 1.3, k * n), rng.standard_normal(k * n)
    out = geppo.bound_terms(r, r_k, adv, w, age, nu, eps)
    by_age = lambda x: np.array([np.mean(x[age == i]) for i in range(k)])
    assert np.isclose(geppo.tv_step(r, r_k, w), 0.5 * nu_k @ by_age(np.abs(r - r_k)))        # eq. (27)
    for i in range(k):
        assert np.isclose(out[f"tv_prior_{i}"], 0.5 * np.mean([abs(r[j] - 1) for j in range(k * n) if age[j] == i]))
        assert np.isclose(out[f"clip_frac_{i}"], np.mean(np.abs(r - r_k)[age == i] >= eps))
    assert out["tv_prior_3"] == "" and out["clip_frac_3"] == ""                            # age 3 not yet present
    assert np.isclose(out["tv_penalty"], nu_k @ (0.5 * by_age(np.abs(r - 1))))             # eq. (23), penalty
    assert np.isclose(out["surrogate_after"], nu_k @ by_age(r * adv))                     # eq. (23), surrogate
    assert np.isclose(out["surrogate_before"], nu_k @ by_age(r_k * adv))
    assert np.isclose(out["ess"], n / np.sum(nu_k ** 2))                                 # eq. (36)
    rho = r / r_k                                     # KL(pi_k || pi) over each age's samples, averaged with nu
    assert np.isclose(out["approx_kl"], nu_k @ by_age(r_k * (rho - 1 - np.log(rho)))) and out["approx_kl"] > 0
    assert np.isclose(out["clip_frac"], np.mean([abs(r[j] - r_k[j]) >= eps for j in range(k * n)]))
    assert 0 < out["clip_frac"] < 1
    full = geppo.bound_terms(np.ones(20), np.ones(20), adv[:1].repeat(20), 4 * nu[np.repeat(np.arange(4)[::-1], 5)],
                             np.repeat(np.arange(4)[::-1], 5), nu, eps)
    assert np.isclose(full["ess"], 5 * weights.effective_sample_size(nu)) and full["approx_kl"] == 0


def test_ratio_stays_finite_in_float32():
    r = geppo.ratio(np.float32([0.0, 200.0, 79.0, -200.0]), np.float32([0.0, 0.0, 0.0, 0.0]))
    assert r.dtype == np.float32 and r[0] == 1 and np.isfinite(r[1]) and r[3] == 0
    assert r[1] == np.exp(np.float32(80)) and r[2] == np.exp(np.float32(79))     # capped at 80, not below


# ----------------------------------------------------------------------------
# geppo.py: train's wiring, what it passes between the pieces
# ----------------------------------------------------------------------------
def snapshot(x):
    """A deep copy of arrays and of lists, tuples and dicts of them; other values as they are."""
    if isinstance(x, np.ndarray):
        return x.copy()
    if isinstance(x, (list, tuple)):
        return type(x)(snapshot(e) for e in x)
    if isinstance(x, dict):
        return {k: snapshot(v) for k, v in x.items()}
    return x


def record(monkeypatch, module, name):
    """Replace module.name by a wrapper that calls the original and appends, per call,
    its arguments by name as they came in ("in") and as the call left them ("after":
    gradients are written in place), and its result ("out"), to the list returned."""
    real = getattr(module, name)
    signature = inspect.signature(real)
    calls = []

    def wrapper(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)
        before = snapshot(bound.arguments)
        out = real(*args, **kwargs)
        calls.append({"in": before, "after": snapshot(bound.arguments), "out": snapshot(out)})
        return out
    monkeypatch.setattr(module, name, wrapper)
    return calls


def logp_under(theta, obs_mean, obs_var, s, a):
    """log pi(a|s) under the 64-64 policy saved as theta, the raw observations s
    normalised with the saved statistics: recomputed apart from train."""
    *p, log_std = nets.views(theta, nets.policy_shapes([s.shape[1], 64, 64, a.shape[1]]))
    return nets.policy_logp(p, log_std, nets.normalize({"mean": obs_mean, "var": obs_var}, s), a)[0]


class PushedPoint(gym.Env):
    """A point in R^3 that a 2-D action in [-1, 1]^2 pushes. It terminates at random
    (4 % of steps) and a 20-step TimeLimit truncates the rest, so a short run holds
    both kinds of ending; `state` lets train checkpoint it, as a classic-control env."""
    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.normal(size=3)
        return self.state.copy(), {}

    def step(self, action):
        self.state = self.state + 0.1 * np.array([action[0], action[1], 1.0])
        reward = float(self.state[0] - 0.1 * action @ action)
        return self.state.copy(), reward, bool(self.np_random.random() < 0.04), False, {}


class StepLog(gym.Wrapper):
    """What the env was sent and returned at each step, and each reset's observation
    keyed by the index of the step it precedes."""
    def __init__(self, env):
        super().__init__(env)
        self.steps, self.resets = [], {}

    def reset(self, **kwargs):
        o, info = self.env.reset(**kwargs)
        self.resets[len(self.steps)] = o.copy()
        return o, info

    def step(self, action):
        o, r, term, trunc, info = self.env.step(action)
        self.steps.append({"a": np.array(action), "o2": o.copy(), "r": r, "term": term, "trunc": trunc})
        return o, r, term, trunc, info


def test_rollout_stores_the_sample_its_log_prob_and_the_true_next_observation(tmp_path, monkeypatch):
    """The rollout's records against what the env was sent and returned, step by step:
    a is the unclipped Gaussian sample (the env gets it clipped) and logp its log pi(a|s)
    under the policy that acted, on s normalised as that policy saw it: the behaviour
    probability pi_{k-i} of eqs. (23) and (41)-(42). s2[t] is the observation the env
    returned, on truncation the final one and not the reset one, and s[t+1] = s2[t]
    inside an episode; done is set on truncation and termination, term on termination
    only (eq. (41)'s delta bootstraps a truncation). ret, the reward scale's statistic,
    is the forward discounted return G_t = r_t + gamma G_{t-1}, from 0 at each episode start."""
    envs = []

    def make_env(env_id, *args, **kwargs):
        envs.append(StepLog(gym.wrappers.TimeLimit(PushedPoint(), max_episode_steps=20)))
        return envs[-1]
    monkeypatch.setattr(runs, "make_env", make_env)
    saved = record(monkeypatch, runs, "save_checkpoint")
    out = run(tmp_path, "rollout", "--env", "Point-v0", "--total-steps", "1280", "--dtype", "float64",
              "--checkpoint-every", "256")
    cfg, log = json.load(open(os.path.join(out, "config.json"))), envs[-1]
    n, gamma = cfg["n"], cfg["gamma"]
    ckpts = [c["in"]["state"] for c in saved]           # after the warm-up, after each of 4 updates, the last again
    assert len(ckpts) == 6 and len(log.steps) == 5 * n
    # batch j (0: the warm-up) is the newest n rows of the buffer saved at the end of iteration j
    rec = {x: np.concatenate([c[f"buf_{x}"][-n:] for c in ckpts[:5]])
           for x in ("s", "s2", "a", "logp", "rew", "ret", "term", "done")}
    sent = lambda x: np.array([step[x] for step in log.steps])
    assert (np.abs(rec["a"]) > 1).any()                  # samples outside the action space are stored as drawn
    np.testing.assert_array_equal(sent("a"), np.clip(rec["a"], -1, 1))
    np.testing.assert_array_equal(rec["rew"], sent("r"))
    np.testing.assert_array_equal(rec["s2"], sent("o2"))
    term, trunc = sent("term"), sent("trunc")
    assert (term & ~trunc).any() and (trunc & ~term).any()
    np.testing.assert_array_equal(rec["term"], term)
    np.testing.assert_array_equal(rec["done"], term | trunc)
    inside, ends = ~rec["done"][:-1], np.flatnonzero(rec["done"][:-1])
    np.testing.assert_array_equal(rec["s"][1:][inside], rec["s2"][:-1][inside])
    np.testing.assert_array_equal(rec["s"][0], log.resets[0])
    np.testing.assert_array_equal(rec["s"][ends + 1], [log.resets[t + 1] for t in ends])
    assert not np.all(rec["s"][ends + 1] == rec["s2"][ends], axis=1).any()   # final and reset observations differ
    G, ret = 0.0, []
    for r, done in zip(rec["rew"], rec["done"]):
        G = gamma * G + r
        ret.append(G)
        G = 0.0 if done else G
    np.testing.assert_array_equal(rec["ret"], ret)
    # batch j acted with the policy and statistics saved at the end of iteration j - 1 (the warm-up: initial ones)
    for j in range(5):
        rows = slice(j * n, (j + 1) * n)
        stats = (ckpts[j - 1]["obs_mean"], ckpts[j - 1]["obs_var"]) if j else (np.zeros(3), np.ones(3))
        np.testing.assert_allclose(rec["logp"][rows], logp_under(ckpts[max(j - 1, 0)]["theta"], *stats,
                                                                 rec["s"][rows], rec["a"][rows]), rtol=1e-10)


def test_the_newest_batch_has_r_k_one_and_every_consumer_the_same_r_k(tmp_path, monkeypatch):
    """r_k = pi_k / pi_{k-i}, eq. (43)'s ratio, is 1 on the newest batch: pi_k collected
    it, and the normalisers take it in only after the update (step 6), so pi_k sees it
    as it did when acting. The older batches' r_k are not 1. The same r_k reaches
    V-trace as c = min(c_bar, r_k) (eqs. (41)-(42)), every minibatch of the loss, and
    the bound audit."""
    vt, loss, audit = (record(monkeypatch, m, f) for m, f in ((vtrace, "vtrace"), (geppo, "policy_loss"),
                                                              (geppo, "bound_terms")))
    out = run(tmp_path, "r_k", "--total-steps", "1280", "--dtype", "float64")
    cfg = json.load(open(os.path.join(out, "config.json")))
    n, per_epoch, epochs = cfg["n"], cfg["minibatches"], cfg["epochs"]
    assert len(vt) == len(audit) == 4 and len(loss) == 4 * epochs * per_epoch
    for u, (v, b) in enumerate(zip(vt, audit)):
        r_k = b["in"]["r_k"]
        np.testing.assert_allclose(r_k[-n:], 1.0, rtol=0, atol=1e-9)           # the buffer's last n rows
        if u:
            assert np.abs(r_k[:-n] - 1).max() > 1e-2                        # the older batches'
        np.testing.assert_array_equal(v["in"]["c"], np.minimum(cfg["c_bar"], r_k))
        for e in range(epochs):
            mbs = loss[(u * epochs + e) * per_epoch:(u * epochs + e + 1) * per_epoch]
            np.testing.assert_array_equal(np.sort(np.concatenate([x["in"]["r_k"] for x in mbs])), np.sort(r_k))


def test_train_feeds_vtrace_the_truncated_ratio_and_the_losses_the_age_weights(tmp_path, monkeypatch):
    """The wiring inside train: V-trace gets c = min(c_bar, r_k) with r_k = pi_k / pi_beh
    (the ratio computed just before it), and each epoch's minibatches carry the
    buffer's weights w = M nu_i, all of them once."""
    calls = []                                       # (name, arguments by name, result), in call order
    for module, name in ((geppo, "ratio"), (vtrace, "vtrace"), (geppo, "policy_loss")):
        def wrapper(*a, _real=getattr(module, name), _name=name, **kw):
            out = _real(*a, **kw)
            calls.append((_name, inspect.signature(_real).bind(*a, **kw).arguments, out))
            return out
        monkeypatch.setattr(module, name, wrapper)
    run(tmp_path, "wiring", "--total-steps", "1280", "--c-bar", "1.05")
    cfg = json.load(open(tmp_path / "wiring" / "config.json"))
    nu, n, mb, epochs = np.array(cfg["nu"]), cfg["n"], cfg["minibatches"], cfg["epochs"]
    at = [i for i, (name, _, _) in enumerate(calls) if name == "vtrace"]
    assert len(at) == 4                              # updates with k = 1, 2, 3, 4 batches
    for k, i in enumerate(at, start=1):
        assert calls[i - 1][0] == "ratio"
        r_k, c = calls[i - 1][2], calls[i][1]["c"]
        if k > 1:                                    # older batches: r_k on both sides of c_bar
            assert (r_k > 1.05).any() and (r_k < 1).any()
        np.testing.assert_array_equal(c, np.minimum(1.05, r_k))
        mbs = [args for name, args, _ in calls[i + 1:] if name == "policy_loss"][:epochs * mb]
        assert len(mbs) == epochs * mb and all(args["eps"] == cfg["eps"] for args in mbs)    # Lemma 4's eps, not PPO's
        w = geppo.age_weights(nu, k, n)
        for e in range(epochs):                      # one epoch's minibatches hold every sample once
            np.testing.assert_allclose(np.sort(np.concatenate([x["w"] for x in mbs[e * mb:(e + 1) * mb]])),
                                       np.sort(w), rtol=1e-6)
        # and each row's fields stay together through the shuffle: a sample is found by its advantage
        adv, logp_beh = calls[i][2][0], calls[i - 1][1]["logp_beh"]
        order = np.argsort(adv)
        assert np.unique(adv).size == adv.size
        for x in mbs:
            j = order[np.searchsorted(adv[order], x["adv"])]
            np.testing.assert_array_equal(x["adv"], adv[j])
            np.testing.assert_array_equal(x["r_k"], r_k[j])
            np.testing.assert_array_equal(x["logp_beh"], logp_beh[j])
            np.testing.assert_allclose(x["w"], w[j], rtol=1e-6)


def test_the_bound_audit_gets_ratios_against_the_behaviour_policy_and_the_ages(tmp_path, monkeypatch):
    """What train passes bound_terms after each update, recomputed from the saved
    policies: r = pi / pi_{k-i} (pi the updated policy) and r_k = pi_k / pi_{k-i}, both
    against the behaviour log-probability stored at sampling (eqs. (23), (25), (27));
    age 0 on the newest batch, k - 1 on the oldest; w = M nu_i by those ages, nu cut
    to the k ages present while the buffer fills; the V-trace advantage; nu and eps."""
    audit, vt = record(monkeypatch, geppo, "bound_terms"), record(monkeypatch, vtrace, "vtrace")
    saved = record(monkeypatch, runs, "save_checkpoint")
    out = run(tmp_path, "audit", "--total-steps", "1280", "--dtype", "float64", "--checkpoint-every", "256")
    cfg = json.load(open(os.path.join(out, "config.json")))
    nu, n, M = np.array(cfg["nu"]), cfg["n"], cfg["M"]
    ckpts = [c["in"]["state"] for c in saved]
    assert len(audit) == 4 and len(ckpts) == 6
    for u, b in enumerate(audit, start=1):
        x, k = b["in"], min(u, M)
        age = np.repeat(np.arange(k)[::-1], n)                     # the buffer is oldest first
        np.testing.assert_array_equal(x["age"], age)
        np.testing.assert_allclose(x["w"], k * nu[age] / nu[:k].sum(), rtol=1e-12)
        np.testing.assert_array_equal(x["adv"], vt[u - 1]["out"][0])
        np.testing.assert_array_equal(x["nu"], nu)
        assert x["eps"] == cfg["eps"]
        # pi_k and this update's statistics were saved after the last update, the updated pi after this one;
        # the checkpoint keeps the newest M - 1 batches
        before, after, m = ckpts[u - 1], ckpts[u], min(k, M - 1) * n
        s, a, logp_beh = (after[f"buf_{name}"][-m:] for name in ("s", "a", "logp"))
        stats = before["obs_mean"], before["obs_var"]
        np.testing.assert_allclose(x["r"][-m:], np.exp(logp_under(after["theta"], *stats, s, a) - logp_beh), rtol=1e-9)
        np.testing.assert_allclose(x["r_k"][-m:], np.exp(logp_under(before["theta"], *stats, s, a) - logp_beh),
                                   rtol=1e-9)
        if k > 1:                                                     # pi / pi_k would differ from pi / pi_{k-i}
            assert np.abs(x["r_k"][:-n] - 1).max() > 1e-2


def test_vtrace_gets_the_scaled_rewards_the_values_and_both_kinds_of_ending(tmp_path, monkeypatch):
    """V-trace's inputs, eqs. (41)-(42), recomputed from the saved state: rewards
    divided by the return scale and values V(s), V(s') under the critic and the
    statistics of the last update (the normalisers take in the newest batch after
    the update); terminated for the bootstrap, the episode ends (time limits,
    rollout cuts and the buffer's last row) for the recursion; gamma and lambda."""
    vt, saved = record(monkeypatch, vtrace, "vtrace"), record(monkeypatch, runs, "save_checkpoint")
    out = run(tmp_path, "vt", "--total-steps", "1280", "--dtype", "float64", "--checkpoint-every", "256")
    cfg = json.load(open(os.path.join(out, "config.json")))
    n, M = cfg["n"], cfg["M"]
    ckpts = [c["in"]["state"] for c in saved]
    assert len(vt) == 4 and len(ckpts) == 6
    kinds = []
    for u, call in enumerate(vt, start=1):
        x, before, after, m = call["in"], ckpts[u - 1], ckpts[u], min(u, M - 1) * n
        obs = {"mean": before["obs_mean"], "var": before["obs_var"]}
        critic = nets.views(before["phi"], nets.layer_shapes([after["buf_s"].shape[1], 64, 64, 1]))
        np.testing.assert_allclose(x["rewards"][-m:], nets.scale({"var": before["ret_var"]}, after["buf_rew"][-m:]),
                                   rtol=1e-12)
        np.testing.assert_allclose(x["values"][-m:], nets.value(critic, nets.normalize(obs, after["buf_s"][-m:])),
                                   rtol=1e-10)
        np.testing.assert_allclose(x["next_values"][-m:],
                                   nets.value(critic, nets.normalize(obs, after["buf_s2"][-m:])), rtol=1e-10)
        np.testing.assert_array_equal(x["terminated"][-m:], after["buf_term"][-m:])
        ends = after["buf_done"][-m:].copy()
        ends[-1] = True
        np.testing.assert_array_equal(x["ends"][-m:], ends)
        assert (x["gamma"], x["lam"]) == (cfg["gamma"], cfg["lam"]) and cfg["gamma"] != cfg["lam"]
        kinds.append((x["terminated"].any(), (x["ends"] & ~x["terminated"]).any()))
    assert np.any(kinds, axis=0).all()               # terminations, and ends that are not: a swap would show


def test_eval_return_is_the_mean_action_return_of_the_policy_and_statistics_of_that_step(tmp_path, monkeypatch):
    """--eval-every: the logged eval_return is, episode seeds and all, evaluate() of the
    policy and the observation statistics as the checkpoint of the same step holds them
    (after the update and the normalisers' step 6), not of the first ones."""
    saved = record(monkeypatch, runs, "save_checkpoint")
    out = run(tmp_path, "ev", "--total-steps", "1536", "--checkpoint-every", "256", "--eval-every", "512",
              "--episodes", "2", "--dtype", "float64")
    cfg, log = json.load(open(os.path.join(out, "config.json"))), read_log(out)
    by_step = {int(c["in"]["state"]["steps"]): c["in"]["state"] for c in saved}
    env = envs.make_env(cfg["env"], {})
    low, high, dims = env.action_space.low, env.action_space.high, [env.observation_space.shape[0], 64, 64, 3]
    evaluated = [row for row in log if row["eval_return"]]
    assert [int(row["steps"]) for row in evaluated] == [512, 1024, 1536]
    returns = []
    for row in evaluated:
        st = by_step[int(row["steps"])]
        *p, log_std = nets.views(st["theta"], nets.policy_shapes(dims))
        act = agent.policy_act(p, log_std, {"mean": st["obs_mean"], "var": st["obs_var"]}, low, high)
        returns.append(envs.evaluate(env, act, 2, cfg["seed"] + 10**6 + int(row["update"]))[0])
        assert float(row["eval_return"]) == pytest.approx(returns[-1], rel=1e-5)
    assert len(set(returns)) == 3


def test_the_logged_diagnostics_are_what_their_names_say(tmp_path, monkeypatch):
    """progress.csv's critic_loss (the mean of the update's minibatch losses),
    explained_var (1 - Var[V_hat - V] / Var[V_hat], V-trace's targets against the values
    it was given), entropy (of the updated policy's std) and tv_target (eps / 2)."""
    vt, critic = record(monkeypatch, vtrace, "vtrace"), record(monkeypatch, nets, "value_loss")
    saved = record(monkeypatch, runs, "save_checkpoint")
    out = run(tmp_path, "diag", "--total-steps", "1280", "--checkpoint-every", "256", "--dtype", "float64")
    cfg, log = json.load(open(os.path.join(out, "config.json"))), read_log(out)
    per_update = cfg["epochs"] * cfg["minibatches"]
    assert len(log) == len(vt) == 4 and len(critic) == 4 * per_update
    for u, (row, call) in enumerate(zip(log, vt)):
        v, v_target = call["in"]["values"], call["out"][1]
        log_std = saved[u + 1]["in"]["state"]["theta"][-3:]
        expected = {"critic_loss": np.mean([c["out"] for c in critic[u * per_update:(u + 1) * per_update]]),
                    "explained_var": 1 - np.var(v_target - v) / np.var(v_target),
                    "entropy": np.sum(log_std + 0.5 * np.log(2 * np.pi * np.e)), "tv_target": cfg["eps"] / 2}
        for key, x in expected.items():
            assert float(row[key]) == pytest.approx(x, rel=1e-5), (u, key)


@pytest.mark.parametrize("algo", ["geppo", "ppo-adapt"])
def test_adam_gets_the_adaptive_rate_of_the_last_update_and_the_critic_its_own(tmp_path, monkeypatch, algo):
    """Each update's Adam steps use eta for theta as the last update's adapt_lr left it,
    from the TV step against the algorithm's own eps (0.1 for GePPO, Lemma 4; 0.2
    for PPO-Adapt), and lr_critic for phi. A large eta puts the TV step on both
    sides of the targets, so the rule's branches, and which eps it reads, show."""
    adam = record(monkeypatch, nets, "adam_step")
    out = run(tmp_path, algo, "--algo", algo, "--total-steps", "3072", "--lr-actor", "3e-3")
    cfg, log = json.load(open(os.path.join(out, "config.json"))), read_log(out)
    per_update = cfg["epochs"] * cfg["minibatches"]
    tv = [float(row["tv"]) for row in log]             # the log's 6 digits: too few for the rate, enough for the rule
    assert len(adam) == len(tv) * per_update and len(tv) >= 8
    lrs = [cfg["lr_actor"]]
    for u, t in enumerate(tv):
        for call in adam[u * per_update:(u + 1) * per_update]:
            (size_theta, eta), (size_phi, lr_critic) = call["in"]["lr"]
            assert eta == lrs[u] and lr_critic == cfg["lr_critic"] and size_theta + size_phi == call["in"]["theta"].size
        lrs.append(geppo.adapt_lr(lrs[u], t, cfg["eps"], cfg["alpha"], cfg["beta"]))
        assert float(log[u]["lr_actor"]) == pytest.approx(lrs[-1], rel=1e-5)
    other = 0.2 if algo == "geppo" else 0.1                   # the other algorithm's eps would act otherwise here
    assert any(geppo.adapt_lr(1.0, t, other, cfg["alpha"], cfg["beta"]) !=
               geppo.adapt_lr(1.0, t, cfg["eps"], cfg["alpha"], cfg["beta"]) for t in tv)
    assert max(tv) > cfg["eps"] / 2 and len(set(lrs)) > 2       # the rate came down as well as up


def test_the_clip_sees_the_policy_gradient_and_the_critic_regresses_on_vtrace_targets(tmp_path, monkeypatch):
    """Every minibatch step: the global-norm clip gets the policy loss's gradient, all
    of it and nothing else; Adam then gets that clipped gradient for theta beside the
    critic's, unclipped, for phi. The critic's loss 0.5 mean(w (V_hat - V)^2) gets,
    sample by sample, eq. (41)'s V-trace target V_hat (matched through the advantage
    the policy loss gets for the same sample) and the policy loss's states and weights."""
    vt, critic, actor = (record(monkeypatch, m, f) for m, f in ((vtrace, "vtrace"), (nets, "value_loss"),
                                                                (geppo, "policy_loss")))
    clip, adam = record(monkeypatch, nets, "clip_grad_norm"), record(monkeypatch, nets, "adam_step")
    out = run(tmp_path, "clip", "--total-steps", "768", "--dtype", "float64", "--max-grad-norm", "0.05")
    cfg = json.load(open(os.path.join(out, "config.json")))
    per_update = cfg["epochs"] * cfg["minibatches"]
    assert len(vt) == 2 and len(critic) == len(actor) == len(clip) == len(adam) == 2 * per_update
    flat = lambda views: np.concatenate([v.ravel() for v in views])
    for c, p, g, o in zip(critic, actor, clip, adam):
        policy_grad = flat([*p["after"]["grad_mu"], p["after"]["grad_log_std"]])
        np.testing.assert_array_equal(g["in"]["grad"], policy_grad)
        assert g["in"]["max_norm"] == cfg["max_grad_norm"] and g["out"] == pytest.approx(np.linalg.norm(policy_grad))
        np.testing.assert_array_equal(o["in"]["grad"], np.concatenate([g["after"]["grad"], flat(c["after"]["g"])]))
    assert any(g["out"] > cfg["max_grad_norm"] for g in clip)                  # the clip acts
    for u, v in enumerate(vt):
        adv, v_target = v["out"]
        target_of = dict(zip(adv.tolist(), v_target.tolist()))
        assert len(target_of) == adv.size                             # the advantages tell the samples apart
        for e in range(cfg["epochs"]):
            mbs = critic[u * per_update + e * cfg["minibatches"]:][:cfg["minibatches"]]
            np.testing.assert_array_equal(np.sort(np.concatenate([c["in"]["target"] for c in mbs])), np.sort(v_target))
        for c, p in zip(critic[u * per_update:(u + 1) * per_update], actor[u * per_update:(u + 1) * per_update]):
            np.testing.assert_array_equal(c["in"]["target"], [target_of[x] for x in p["in"]["adv"].tolist()])
            np.testing.assert_array_equal(c["in"]["s"], p["in"]["s"])
            np.testing.assert_array_equal(c["in"]["w"], p["in"]["w"])


# ----------------------------------------------------------------------------
# geppo.py: whole runs
# ----------------------------------------------------------------------------
SMOKE = ["--env", "Hopper-v4", "--n", "256", "--minibatches", "8", "--epochs", "2", "--seed", "3"]


def run(tmp_path, name, *extra):
    out = str(tmp_path / name)
    cli.main(SMOKE + ["--out", out, *extra])
    return out


def read_log(out, drop_time=True):
    with open(os.path.join(out, "progress.csv")) as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in r.items() if not (drop_time and k in runs.TIME_COLUMNS)} for r in rows]


def load(out):
    return runs.load_checkpoint(os.path.join(out, "checkpoint.npz"))


def test_train_from_python_is_the_command_line_run(tmp_path, monkeypatch):
    """geppo.train takes the flags by name, with their defaults and checks, and makes the
    run the command line makes: the same progress.csv and checkpoint, a config.json
    whose command makes it again."""
    monkeypatch.chdir(tmp_path)
    cmd = run(tmp_path, "cmd", "--total-steps", "768", "--lr-actor", "1e-4", "--hidden-pi", "32", "16")
    out = cli.train(env="Hopper-v4", total_steps=768, out=str(tmp_path / "py"), seed=3, n=256, minibatches=8,
                      epochs=2, lr_actor=1e-4, hidden_pi=(32, 16))
    assert out == str(tmp_path / "py") and read_log(out) == read_log(cmd) and len(read_log(out)) == 2
    a, b = load(cmd), load(out)
    assert all(np.array_equal(a[k], b[k]) for k in a if k != "wall")
    c = json.load(open(os.path.join(out, "config.json")))
    again = shlex.split(c["command"])
    assert again[:2] == ["python", os.path.relpath(os.path.join(HERE, "geppo.py"))]
    p, args = cli.parse_args(again[2:])
    remade = vars(cli.configure(p, args))
    assert len(c.keys() & remade.keys()) > 25 and all(remade[k] == c[k] for k in c.keys() & remade.keys() - {"out"})
    with pytest.raises(ValueError, match="--gamma must lie in"):
        cli.train(env="Hopper-v4", gamma=1.5, out=str(tmp_path / "bad"))
    with pytest.raises(TypeError, match="no setting 'learning_rate'"):
        cli.train(env="Hopper-v4", learning_rate=1e-3)
    with pytest.raises(ValueError, match="unknown environment 'NoSuchEnv-v0'"):
        cli.train(env="NoSuchEnv-v0", out=str(tmp_path / "bad"))
    with pytest.raises(ValueError, match="not JSON of finite numbers"):
        cli.train(env="Hopper-v4", env_kwargs={"g": math.inf}, out=str(tmp_path / "bad"))
    assert not os.path.exists(tmp_path / "bad")


def test_a_checkpoint_of_the_earlier_key_names_resumes_exactly(tmp_path):
    """Checkpoints written before 'k' became 'batches', 'buf_r' 'buf_rew' and 'ep' the
    pair ep_ret, ep_G, and before they carried their settings, resume as they did:
    the same log and state as the whole run."""
    whole = run(tmp_path, "whole", "--total-steps", "1536")
    part = run(tmp_path, "part", "--total-steps", "1024")
    c = dict(np.load(os.path.join(part, "checkpoint.npz")))
    c["k"], c["buf_r"] = c.pop("batches"), c.pop("buf_rew")
    c["ep"] = np.array([c.pop("ep_ret"), c.pop("ep_G")])
    del c["settings"]                                          # a key those checkpoints lack
    np.savez(os.path.join(part, "checkpoint.npz")[:-4], **c)
    cli.main(["--resume", part, "--total-steps", "1536"])
    assert read_log(part) == read_log(whole)
    a, b = load(whole), load(part)
    assert set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a if k != "wall")


def test_table2_defaults_for_ant_and_humanoid_unless_set():
    p, args = cli.parse_args(["--env", "Ant-v4"])
    cfg = cli.configure(p, args)
    assert (cfg.lr_actor, cfg.std_mult, cfg.n, cfg.M, cfg.adaptive_lr) == (1e-4, 0.5, 1024, 4, True)
    p, args = cli.parse_args(["--env", "Humanoid-v5"])
    cfg = cli.configure(p, args)
    assert (cfg.lr_actor, cfg.std_mult, cfg.n, cfg.M, cfg.adaptive_lr) == (3e-5, 0.5, 1024, 4, True)
    p, args = cli.parse_args(["--env", "Humanoid-v4", "--lr-actor", "3e-4", "--algo", "ppo"])
    cfg = cli.configure(p, args)
    assert (cfg.lr_actor, cfg.std_mult, cfg.n, cfg.M, cfg.eps, cfg.adaptive_lr) == (3e-4, 0.5, 2048, 1, 0.2, False)
    p, args = cli.parse_args(["--algo", "ppo-adapt", "--B", "3"])
    assert cli.configure(p, args).n == 3072            # PPO's N = B n, as the authors size it


def test_config_names_the_code_the_blas_kernel_and_a_portable_command(tmp_path, monkeypatch):
    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True, text=True)
    assert runs.code_version(str(tmp_path)) == {"commit": None, "modified": None}     # no checkout: said so
    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "notes.txt").write_text("n\n")
    git("add", "a.py", "notes.txt")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    head = git("rev-parse", "HEAD").stdout.strip()
    assert runs.code_version(str(tmp_path)) == {"commit": head, "modified": []}
    (tmp_path / "a.py").write_text("x = 2\n")
    (tmp_path / "notes.txt").write_text("m\n")          # not code: the run's numbers do not depend on it
    assert runs.code_version(str(tmp_path)) == {"commit": head, "modified": ["a.py"]}
    monkeypatch.chdir(tmp_path)
    assert runs.command_line([str(tmp_path / "geppo.py"), "--out", "my runs/x"]) == "python geppo.py --out 'my runs/x'"
    if sys.platform.startswith("linux") and any("openblas" in line.lower() for line in open("/proc/self/maps")):
        kernels = runs.blas_kernels()
        assert "numpy" in kernels and kernels["numpy"].strip(), kernels   # numpy's wheel ships OpenBLAS


@pytest.mark.parametrize("algo", geppo.ALGOS)
def test_smoke_run_writes_every_file(tmp_path, algo):
    out = run(tmp_path, algo, "--algo", algo, "--total-steps", "1536", "--eval-every", "512", "--episodes", "2")
    cfg = json.load(open(os.path.join(out, "config.json")))
    assert cfg["algo"] == algo and cfg["versions"]["numpy"] == np.__version__
    # the code's record (tested on a repository of its own above), not compared with now: a file may change meanwhile
    assert cfg["blas"] == runs.blas_kernels() and set(cfg["code"]) == {"commit", "modified"}
    assert cfg["command"].startswith("python ") and os.path.isabs(out) == os.path.isabs(cfg["out"])
    assert cfg["M"] == (4 if algo == "geppo" else 1) and np.isclose(cfg["eps"], 0.1 if algo == "geppo" else 0.2)
    assert cfg["nu"] == ([0.4, 0.3, 0.2, 0.1] if algo == "geppo" else [1.0])       # as Table 2 prints it
    rows = read_log(out, drop_time=False)
    assert list(rows[0]) == runs.columns(cfg["M"])
    assert [int(r["steps"]) for r in rows] == [512, 768, 1024, 1280, 1536]      # warm-up batch counted
    assert all(np.isfinite(float(r["tv"])) for r in rows)
    assert [r["eval_return"] != "" for r in rows] == [True, False, True, False, True]
    c = load(out)
    assert int(c["steps"]) == 1536 and int(c["update"]) == 5
    lr = [float(r["lr_actor"]) for r in rows]
    assert (len(set(lr)) == 1) == (algo == "ppo")          # only the adaptive variants move the lr
    tv, tv_per_N = (np.array([float(r[c]) for r in rows]) for c in ("tv", "tv_per_N"))
    B = 2 if algo == "geppo" else 1                        # eqs. (33), (35): the TV of the last B updates
    np.testing.assert_allclose(tv_per_N[1:], tv[1:] + (tv[:-1] if B == 2 else 0), rtol=1e-5)


def test_same_seed_gives_identical_runs(tmp_path):
    a = run(tmp_path, "a", "--total-steps", "1280")
    b = run(tmp_path, "b", "--total-steps", "1280", "--eval-every", "512")    # evaluation must not disturb training
    assert read_log(a) == [{**r, "eval_return": ""} for r in read_log(b)]
    ca, cb = load(a), load(b)
    for key in ("theta", "phi", "adam_m", "obs_mean", "buf_s", "env_sim"):
        assert np.array_equal(ca[key], cb[key]), key
    c = run(tmp_path, "c", "--total-steps", "1280", "--seed", "4")
    assert not np.array_equal(load(c)["theta"], ca["theta"])


@pytest.mark.parametrize("env", ["Hopper-v4", "Ant-v4", "Pendulum-v1", "Hopper-v5"])  # Ant: xpos; Pendulum: state; v5: current ids
def test_resumed_run_equals_uninterrupted_run(tmp_path, env):
    whole = run(tmp_path, "whole", "--total-steps", "2048", "--env", env)
    part = run(tmp_path, "part", "--total-steps", "1024", "--env", env)
    cli.main(["--resume", part, "--total-steps", "2048"])
    cfg = json.load(open(os.path.join(part, "config.json")))
    assert cfg["total_steps"] == 2048 and cfg["resumes"] == [{"steps": 1024, "versions": runs.package_versions(),
                                                                "blas": runs.blas_kernels(), "code": cfg["resumes"][0]["code"]}]
    assert set(cfg["resumes"][0]["code"]) == {"commit", "modified"}
    assert read_log(part) == read_log(whole)
    cw, cp = load(whole), load(part)
    for key in ("theta", "phi", "adam_m", "adam_v", "adam_t", "obs_var", "ret_var", "lr", "rng", "buf_a", "env_sim", "ep_ret", "ep_G"):
        assert np.array_equal(cw[key], cp[key]), key


def test_a_run_stopped_right_after_its_warm_up_resumes_exactly(tmp_path, monkeypatch):
    """The warm-up checkpoint (no batch in the buffer yet, update 0) is one a resume
    continues from, bit for bit."""
    whole = run(tmp_path, "whole", "--total-steps", "1024")
    real = runs.open_log
    def open_log(*a):
        runs.Interrupt.requested = True                 # as a Ctrl-C during the warm-up batch
        return real(*a)
    monkeypatch.setattr(runs, "open_log", open_log)
    part = run(tmp_path, "part", "--total-steps", "1024")
    assert int(load(part)["steps"]) == 256 and int(load(part)["batches"]) == 0 and read_log(part) == []
    monkeypatch.undo()
    cli.main(["--resume", part])
    assert read_log(part) == read_log(whole)
    assert np.array_equal(load(part)["theta"], load(whole)["theta"])


def test_separate_network_sizes_resume_and_evaluate(tmp_path, capsys):
    """--hidden-pi and --hidden-v size the two networks apart (Appendix E's wide policy);
    config.json, the checkpoint, resume and evaluate all follow."""
    whole = run(tmp_path, "whole", "--total-steps", "1024", "--hidden-pi", "40", "30", "--hidden-v", "16")
    part = run(tmp_path, "part", "--total-steps", "768", "--hidden-pi", "40", "30", "--hidden-v", "16")
    cfg = json.load(open(os.path.join(part, "config.json")))
    assert (cfg["hidden_pi"], cfg["hidden_v"]) == ([40, 30], [16]) and "hidden" not in cfg
    c = load(part)
    assert c["theta"].size == 11 * 40 + 40 + 40 * 30 + 30 + 30 * 3 + 3 + 3 and c["phi"].size == 11 * 16 + 16 + 16 + 1
    cli.main(["--resume", part, "--total-steps", "1024"])
    assert read_log(part) == read_log(whole)
    assert np.array_equal(load(part)["theta"], load(whole)["theta"])
    cli.main(["--evaluate", part, "--episodes", "1"])
    assert "over 1 episode (mean action)" in capsys.readouterr().out


def test_a_run_from_before_hidden_pi_resumes(tmp_path, capsys):
    """config.json of the shipped runs has `hidden` (one size for both networks), and
    no env_kwargs or resume_exact (their env was made without kwargs and resumed exactly)."""
    whole = run(tmp_path, "whole", "--total-steps", "1024")
    part = run(tmp_path, "part", "--total-steps", "768")
    path = os.path.join(part, "config.json")
    cfg = json.load(open(path))
    cfg["hidden"] = cfg.pop("hidden_pi")
    for key in ("hidden_v", "env_kwargs", "resume_exact"):
        del cfg[key]
    json.dump(cfg, open(path, "w"))
    cli.main(["--resume", part, "--total-steps", "1024"])
    assert read_log(part) == read_log(whole)
    cli.main(["--evaluate", part, "--episodes", "1"])
    assert "over 1 episode (mean action)" in capsys.readouterr().out


def wait_for(proc, ready, seconds, what):
    """Poll until ready() or the deadline; past it, stop the child and fail saying
    it was too slow to start (a loaded machine), not that the signal went wrong."""
    deadline = time.time() + seconds
    while not ready():
        if time.time() > deadline or proc.poll() is not None:
            proc.kill()
            pytest.fail(f"the child did not {what} within {seconds} s (exit {proc.poll()}):\n{proc.communicate()[0]}")
        time.sleep(0.05)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_checkpoints_and_flushes(tmp_path, sig):
    out = str(tmp_path / "int")
    proc = subprocess.Popen([sys.executable, "geppo.py", *SMOKE, "--total-steps", "10000000", "--out", out],
                            cwd=HERE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    log = os.path.join(out, "progress.csv")
    wait_for(proc, lambda: os.path.exists(log) and len(open(log).readlines()) >= 3, 120, "log two updates")
    proc.send_signal(sig)
    stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, stdout                    # stopped, not finished
    assert "--resume" in stdout
    assert int(load(out)["update"]) == len(read_log(out))   # the checkpoint and the log agree


def test_second_ctrl_c_aborts_at_once_and_leaves_the_last_checkpoint(tmp_path):
    """Ctrl-C twice during a long update: no waiting for it to end, and the
    checkpoint on disk is the whole one from before (here the warm-up's)."""
    out = str(tmp_path / "abort")
    proc = subprocess.Popen([sys.executable, "geppo.py", *SMOKE, "--epochs", "3000", "--total-steps", "10000000",
                             "--out", out], cwd=HERE,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for(proc, lambda: os.path.exists(os.path.join(out, "progress.csv")), 120, "finish its warm-up")
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)                          # inside the first update, which takes seconds
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)                          # the second: abort now
    stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1 and f"aborted; continue with: python geppo.py --resume {out}" in stdout, stdout
    assert "saving a checkpoint" in stdout                   # the first Ctrl-C was heard
    c = load(out)
    assert int(c["update"]) == 0 and int(c["steps"]) == 256 and read_log(out) == []


def test_non_finite_loss_stops_with_a_message(tmp_path, monkeypatch):
    out = run(tmp_path, "ok", "--total-steps", "1024")
    before = load(out)["theta"]
    real = nets.value_loss
    monkeypatch.setattr(nets, "value_loss", lambda *args: real(*args) * np.nan)
    with pytest.raises(FloatingPointError, match=r"update 4 \(step 1280\): the critic loss"):
        cli.main(["--resume", out, "--total-steps", "2048"])
    assert np.array_equal(load(out)["theta"], before)     # the last good checkpoint is untouched


def test_evaluate_reports_the_mean_action_return(tmp_path, capsys):
    """--evaluate against a by-hand rollout of the saved agent: the mean action of
    the saved theta on observations normalised with the saved statistics, clipped
    to the action space, episodes reset with seeds 10^9 + j."""
    import gymnasium as gym
    out = run(tmp_path, "ev", "--total-steps", "768")
    cli.main(["--evaluate", out, "--episodes", "2"])
    printed = capsys.readouterr().out
    c, env = load(out), gym.make("Hopper-v4")
    W1, b1, W2, b2, W3, b3 = nets.views(c["theta"][:-3].astype(np.float64), nets.layer_shapes([11, 64, 64, 3]))
    returns = []
    for j in range(2):
        o, _ = env.reset(seed=10**9 + j)
        total, done = 0.0, False
        while not done:
            s = np.clip((o - c["obs_mean"]) / np.sqrt(c["obs_var"] + 1e-8), -10, 10)
            mu = np.tanh(np.tanh(s @ W1 + b1) @ W2 + b2) @ W3 + b3
            o, r, term, trunc, _ = env.step(np.clip(mu, -1, 1))
            total, done = total + r, term or trunc
        returns.append(total)
    assert f"return {np.mean(returns):.1f} +- {np.std(returns):.1f} over 2 episodes (mean action)" in printed


@pytest.mark.parametrize("argv, message", [
    (["--env", "HalfCheeta-v4"], "HalfCheetah-v4"),
    (["--env", "CartPole-v1"], "continuous (Box)"),
    (["--n", "0"], "--n must be positive"),
    (["--gamma", "1.5"], "--gamma must lie in (0, 1]"),
    (["--lam", "0"], "--lam must lie in (0, 1]"),
    (["--eps", "-0.1"], "--eps must be positive"),
    (["--lr-actor", "0"], "--lr-actor must be positive"),
    (["--n", "16"], "fewer samples than --minibatches"),
    (["--B", "3", "--M-max", "4"], "Theorem 5 needs M_max >= 2B-1 = 5 for B=3; raise M_max"),
    (["--B", "51"], "--B must be at most 50 with --weights optimal-ess"),
    (["--se", "3"], "unrecognized arguments: --se"),         # no abbreviations: sweep.py must see the flags it sets
    (["--evaluate", ""], "--evaluate got an empty directory name"), (["--resume", ""], "--resume got an empty"),
    (["--total-steps", "1000"], "--total-steps 1000 must cover the warm-up batch and one update: at least 2 * n"),
    (["--hidden", "64", "0"], "--hidden-pi sizes must be positive"),
    (["--hidden-v", "0"], "--hidden-v sizes must be positive"),
    (["--hidden", "64", "--hidden-pi", "400", "300"], "--hidden sets both networks"),
    (["--algo", "ppo", "--weights", "uniform-2b-1"], "--weights chooses GePPO's weights"),
    *[([flag, bad], f"{flag} must be positive and finite, got {bad}")
      for flag in ("--eps", "--eps-ppo", "--lr-actor", "--lr-critic", "--c-bar", "--std-mult") for bad in ("nan", "inf")],
    (["--alpha", "nan"], "--alpha must be >= 0 and finite"), (["--alpha", "inf"], "--alpha must be >= 0 and finite"),
    (["--max-grad-norm", "nan"], "--max-grad-norm must be positive (inf: no clip), got nan"),
    (["--beta", "nan"], "--beta must be in [0, 1]"), (["--prune", "nan"], "--prune must be in [0, 1)"),
    (["--gamma", "nan"], "--gamma must lie in (0, 1]"), (["--seed", "-5"], "--seed must be an integer >= 0"),
    (["--M-max", "1000"], "--M-max must be at most 100"),
    (["--n", "1000000000", "--total-steps", "2000000000"], "GiB and this machine has"),
    (["--env", "Pendulum-v1", "--env-kwargs", '{"g": "x"}'], "Pendulum-v1 fails on its first step: TypeError"),
])
def test_bad_input_gives_a_clear_message(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        cli.main(argv + ["--out", str(tmp_path / "bad")])
    text = str(e.value.code) + capsys.readouterr().err
    assert message in text
    assert not os.path.exists(tmp_path / "bad")              # nothing written for a run that cannot start


def test_a_resume_says_which_rows_it_drops_and_refuses_another_runs_log(tmp_path, capsys):
    """Rows logged after the checkpoint (here: an older checkpoint put back) are dropped,
    and said so; a progress.csv whose row at the checkpoint's update shows other steps or
    episodes than the checkpoint is another run's, and the resume stops naming both."""
    out, other = run(tmp_path, "r", "--total-steps", "768"), run(tmp_path, "o", "--total-steps", "1536", "--seed", "4")
    shutil.copy(os.path.join(out, "checkpoint.npz"), tmp_path / "old.npz")
    cli.main(["--resume", out, "--total-steps", "1536"])
    shutil.copy(tmp_path / "old.npz", os.path.join(out, "checkpoint.npz"))
    capsys.readouterr()
    cli.main(["--resume", out, "--total-steps", "1024"])
    assert "goes on from the checkpoint's update 2; the 3 rows logged after it are dropped" in capsys.readouterr().out
    assert [int(r["steps"]) for r in read_log(out)] == [512, 768, 1024]
    shutil.copy(os.path.join(other, "progress.csv"), os.path.join(out, "progress.csv"))
    with pytest.raises(SystemExit, match=r"progress.csv and the checkpoint are of different runs: at update 3 the log "
                                         r"has (episodes \d+ against \d+, )?tv 0.0\d+ against 0.0\d+ in the checkpoint"):
        cli.main(["--resume", out, "--total-steps", "1536"])
    shutil.copy(os.path.join(run(tmp_path, "o2", "--total-steps", "2048", "--n", "512"), "progress.csv"),
                os.path.join(out, "progress.csv"))                           # another n: other steps at update 3
    with pytest.raises(SystemExit, match=r"at update 3 the log has steps 2048 against 1024, "):
        cli.main(["--resume", out, "--total-steps", "1536"])


def test_misused_run_directories_are_clear_errors(tmp_path, capsys, monkeypatch):
    out = run(tmp_path, "m", "--total-steps", "768")
    cases = [(SMOKE + ["--out", out], "holds a run already"),                    # never overwrite a run
             (["--resume", out, "--eval-every", "100"], "takes --total-steps, not --eval-every"),
             (["--resume", out, "--total-steps", "256"], "below the 768 steps"),
             (["--evaluate", out, "--episodes", "0"], "--episodes must be positive"),
             (SMOKE + ["--out", ""], "--out got an empty directory name"),
             (["--resume", out, "--epochs", "10"], "takes --total-steps, not --epochs"),      # 10: the default
             (["--evaluate", out, "--seed", "0"], "takes --episodes --video, not --seed"),     # 0: the default
             (["--resume", out, "--total-steps", "900"], "--total-steps 900 leaves no room for another batch of "
                                                          "n = 256 after the 768 steps this run has taken; give at "
                                                          "least 1,024")]
    for argv, message in cases:
        with pytest.raises(SystemExit):
            cli.main(argv)
        assert message in capsys.readouterr().err, argv
    open(os.path.join(out, "config.json"), "w").write("{not json")
    with pytest.raises(SystemExit):
        cli.main(["--report", out])
    assert "config.json is unreadable" in capsys.readouterr().err
    monkeypatch.setattr(weights, "optimal_weights", lambda *a: (_ for _ in ()).throw(RuntimeError("SLSQP failed")))
    with pytest.raises(SystemExit):
        cli.main(["--out", str(tmp_path / "w")])
    assert "SLSQP failed" in capsys.readouterr().err and not os.path.exists(tmp_path / "w")


def files_of(out):
    """Every file of a run directory and its bytes, to show that a refusal changed nothing."""
    return {f: open(os.path.join(out, f), "rb").read() for f in sorted(os.listdir(out))}


def test_out_never_overwrites_a_directory_with_any_run_file(tmp_path, capsys):
    """--out refuses a directory that holds any of config.json, progress.csv and
    checkpoint.npz (a shipped result has the first two only), and a file; config.json
    alone is a run that stopped before its first checkpoint, which --out replaces
    (test_an_env_that_fails_in_training_names_the_step_and_how_to_go_on)."""
    out = run(tmp_path, "m", "--total-steps", "768")
    os.remove(os.path.join(out, "checkpoint.npz"))          # as a shipped result, or a deleted corrupt checkpoint
    saved = files_of(out)
    for keep in (("config.json", "progress.csv"), ("progress.csv",)):
        for f in os.listdir(out):
            os.remove(os.path.join(out, f))
        for f in keep:
            open(os.path.join(out, f), "wb").write(saved[f])
        before = files_of(out)
        with pytest.raises(SystemExit):
            cli.main(SMOKE + ["--out", out, "--total-steps", "4096"])
        assert f"holds {' and '.join(keep)} of another run" in capsys.readouterr().err
        assert files_of(out) == before
    for foreign in ({"name": "my app's settings"}, {**json.loads(saved["config.json"]), "resumes": [{"steps": 512}]}):
        for f in os.listdir(out):                            # not a run's, or a resumed run's: its checkpoint existed
            os.remove(os.path.join(out, f))
        open(os.path.join(out, "config.json"), "w").write(json.dumps(foreign))
        with pytest.raises(SystemExit):
            cli.main(SMOKE + ["--out", out, "--total-steps", "4096"])
        assert "holds config.json of another run" in capsys.readouterr().err
        assert json.load(open(os.path.join(out, "config.json"))) == foreign
    open(tmp_path / "afile", "w").write("x")
    with pytest.raises(SystemExit):
        cli.main(SMOKE + ["--out", str(tmp_path / "afile")])
    assert "is a file" in capsys.readouterr().err


def test_directories_that_cannot_be_written_are_messages(tmp_path, capsys, monkeypatch):
    """A resume of a read-only run directory, and an --out that cannot be made (a
    read-only parent), stop before anything is written, naming the directory. (As root,
    permissions do not stop writes, so the refusals are simulated.)"""
    out = run(tmp_path, "ro", "--total-steps", "768")
    before = files_of(out)
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    with pytest.raises(SystemExit):
        cli.main(["--resume", out, "--total-steps", "1024"])
    assert f"{out} is not writable" in capsys.readouterr().err and files_of(out) == before
    monkeypatch.undo()
    def makedirs(path, exist_ok=False):
        raise PermissionError(13, "Permission denied", path)
    monkeypatch.setattr(os, "makedirs", makedirs)
    with pytest.raises(SystemExit):
        cli.main(SMOKE + ["--out", str(tmp_path / "locked" / "run")])
    assert "cannot create --out" in capsys.readouterr().err and not os.path.exists(tmp_path / "locked")


def test_a_run_directory_has_one_owner(tmp_path, capsys):
    """While a process holds a run directory's lock, a second run, resume or new run
    with the same --out refuses and leaves the files as they were."""
    import fcntl
    out = run(tmp_path, "m", "--total-steps", "768")
    fd = os.open(out, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)            # as a training process holds it
    try:
        before = files_of(out)
        for argv in (["--resume", out, "--total-steps", "1024"], SMOKE + ["--out", out]):
            with pytest.raises(SystemExit):
                cli.main(argv)
            assert "is in use: another geppo.py process is writing to it" in capsys.readouterr().err
            assert files_of(out) == before
    finally:
        os.close(fd)
    cli.main(["--resume", out, "--total-steps", "1024"])      # released: it goes on, and so does the lock
    cli.main(["--resume", out, "--total-steps", "1280"])


def test_two_runs_started_together_on_one_directory(tmp_path):
    """Two processes with the same --out at the same moment: one trains, the other
    refuses (exit 2); what is left is one run's config, log and checkpoint."""
    out = str(tmp_path / "same")
    cmd = lambda seed: [sys.executable, os.path.join(HERE, "geppo.py"), *SMOKE[:-2], "--seed", str(seed),
                        "--total-steps", "1024", "--out", out]
    procs = [subprocess.Popen(cmd(s), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for s in (1, 2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    refused = next(err for rc, err in results if rc == 2)
    assert "is in use" in refused or "of another run" in refused or "holds a run already" in refused
    seed = json.load(open(os.path.join(out, "config.json")))["seed"]
    cli.main(["--resume", out, "--total-steps", "1280"])
    again = run(tmp_path, "again", "--seed", str(seed), "--total-steps", "1280")
    assert read_log(out) == read_log(again)                    # one run's files, whole


class Poisoned(gym.Wrapper):
    """Returns a NaN observation or an infinite reward at one environment step, or
    (what = "reset") a NaN observation from the first reset after that step."""
    def __init__(self, env, at, what):
        super().__init__(env)
        self.t, self.at, self.what, self.reset_after = 0, at, what, None

    def reset(self, **kwargs):
        o, info = self.env.reset(**kwargs)
        if self.what == "reset" and self.t >= self.at and self.reset_after is None:
            self.reset_after, o = self.t, o * np.nan
        return o, info

    def step(self, action):
        o, r, term, trunc, info = self.env.step(action)
        self.t += 1
        if self.t == self.at and self.what != "reset":
            o, r = (o * np.nan, r) if self.what == "observation" else (o, math.inf)
        return o, r, term, trunc, info


@pytest.mark.parametrize("at, what", [(100, "observation"), (700, "reward"), (900, "observation"), (600, "reset")])
def test_a_non_finite_env_output_stops_the_run_and_no_checkpoint_holds_it(tmp_path, monkeypatch, at, what):
    """An env that returns NaN or inf once: the run stops naming the env, the step and
    the quantity, before it reaches the normalisers; any checkpoint left is finite."""
    real, envs = envs.make_env, []
    monkeypatch.setattr(runs, "make_env", lambda *a, **kw: envs.append(Poisoned(real(*a, **kw), at, what)) or envs[-1])
    out = str(tmp_path / "p")
    with pytest.raises(FloatingPointError) as e:
        cli.main(SMOKE + ["--total-steps", "2048", "--checkpoint-every", "256", "--out", out])
    if what == "reset":                                      # named by the step that ended the episode
        at = envs[-1].reset_after
        assert f"returned a non-finite observation of the reset after it at environment step {at}:" in str(e.value)
    else:
        assert f"Hopper-v4 returned a non-finite {what} at environment step {at}:" in str(e.value)
    ckpt = os.path.join(out, "checkpoint.npz")
    if at <= 256:                                            # in the warm-up: no checkpoint was ever written
        assert "no checkpoint was written" in str(e.value) and not os.path.exists(ckpt)
    else:
        assert f"the last good checkpoint is {ckpt}" in str(e.value)
        c = load(out)
        assert all(np.isfinite(x).all() for x in c.values() if x.dtype.kind == "f")
        assert int(c["steps"]) == (at - 1) // 256 * 256        # the batch before the bad step
        monkeypatch.setattr(runs, "make_env", real)
        cli.main(["--resume", out])                          # and a resume with a sound env goes on


def test_a_checkpoint_is_never_written_with_a_non_finite_value(tmp_path, monkeypatch):
    """The check before every checkpoint covers all it holds, here the learning rate."""
    out = run(tmp_path, "ok", "--total-steps", "768")
    before = files_of(out)["checkpoint.npz"]
    monkeypatch.setattr(geppo, "adapt_lr", lambda *a: math.nan)
    with pytest.raises(FloatingPointError, match="step 1024: the checkpoint: the policy learning rate became "
                                                 "non-finite, as numbers too large overflow \\(lower --lr-actor"):
        cli.main(["--resume", out, "--total-steps", "1024"])
    assert files_of(out)["checkpoint.npz"] == before


def test_resume_refuses_a_log_that_lost_rows(tmp_path, capsys):
    """progress.csv must hold the rows of updates 1..u of a checkpoint at update u:
    a row cut mid-line, a missing row, garbage or a deleted log stop the resume with
    what is missing; rows logged after the checkpoint (a cut one too) are dropped."""
    whole = run(tmp_path, "whole", "--total-steps", "1536")
    part = run(tmp_path, "part", "--total-steps", "1280", "--checkpoint-every", "100000")
    log = os.path.join(part, "progress.csv")
    good = open(log).read()
    lines = good.splitlines(keepends=True)                     # header, updates 1..4; the checkpoint is at 4
    damaged = {"cut": "".join(lines[:-1]) + lines[-1][:20],
               "missing": "".join(lines[:3] + lines[4:]),
               "garbage": "".join(lines[:2]) + "\x00\xff garbage,,\n" + "".join(lines[3:]),
               "short": "".join(lines[:-1]),
               "inf": "".join(lines[:4]) + lines[4].replace(",4,", ",inf,", 1)}
    messages = {"cut": "line 5 is cut short", "missing": "logs update 4 where 3 belongs",
                "garbage": "is damaged", "short": "the rows of updates 4..4 are lost",
                "inf": "logs update inf where 4 belongs"}
    for name, text in damaged.items():
        open(log, "w").write(text)
        with pytest.raises(SystemExit, match=re.escape(messages[name])):
            cli.main(["--resume", part, "--total-steps", "1536"])
        assert open(log).read() == text, name                    # nothing rewritten, config.json neither
        assert "resumes" not in json.load(open(os.path.join(part, "config.json"))), name
        assert json.load(open(os.path.join(part, "config.json")))["total_steps"] == 1280, name
    os.remove(log)
    with pytest.raises(SystemExit, match="progress.csv is missing, but the checkpoint is at update 4"):
        cli.main(["--resume", part, "--total-steps", "1536"])
    open(log, "w").write(good + "1536,5,4,12")                  # a row after the checkpoint, cut by a crash
    cli.main(["--resume", part, "--total-steps", "1536"])
    assert read_log(part) == read_log(whole)


def test_damaged_run_files_are_messages_not_tracebacks(tmp_path, capsys):
    """config.json edited (a wrong type, a missing key, a value out of range, another
    env of the same shapes), a checkpoint that is an .npy file or holds NaN, --report
    without a log or with a damaged one: each stops with the file and what is wrong."""
    out = run(tmp_path, "d", "--total-steps", "768")
    cfg_path, ckpt_path = os.path.join(out, "config.json"), os.path.join(out, "checkpoint.npz")
    good_cfg, good_ckpt = open(cfg_path).read(), open(ckpt_path, "rb").read()
    edits = [({"gamma": 5.0}, "gamma must lie in (0, 1], got 5.0"), ({"n": "256"}, "n must be positive, got '256'"),
             ({"hidden_pi": [64, 0]}, "hidden_pi sizes must be positive"), ({"nu": [0.5]}, "nu or M"),
             ({"nu": [5.0, 5.0, 5.0, 5.0]}, "nu or M"),
             ({"algo": 3}, "'algo' is 3"), ({"eps": None}, "'eps' is None"), (None, "it has no 'lam'")]
    for edit, message in edits:
        cfg = json.loads(good_cfg)
        cfg.update(edit) if edit else cfg.pop("lam")
        open(cfg_path, "w").write(json.dumps(cfg))
        for flag in ("--resume", "--evaluate", "--report"):
            with pytest.raises(SystemExit):
                cli.main([flag, out])
            assert message in capsys.readouterr().err, (edit, flag)
    cfg = json.loads(good_cfg)
    cfg["env"] = "Hopper-v5"                                     # the same shapes: it would silently go on
    open(cfg_path, "w").write(json.dumps(cfg))
    with pytest.raises(SystemExit, match="was trained on Hopper-v4, but config.json says Hopper-v5"):
        cli.main(["--resume", out])
    open(cfg_path, "w").write(good_cfg)
    np.save(ckpt_path, np.zeros(3))                               # np.save adds .npy: write the bytes instead
    os.replace(ckpt_path + ".npy", ckpt_path)
    for flag in ("--resume", "--evaluate"):
        with pytest.raises(SystemExit, match="corrupt or unreadable"):
            cli.main([flag, out])
    c = {k: v for k, v in np.load(io_bytes(good_ckpt)).items()}
    for key, value, message in (("adam_v", c["adam_v"] * np.nan, "holds non-finite values ('adam_v')"),
                                ("rng", "garbage", "'rng' is not a random state"),
                                ("env_np_random", "[1]", "'env_np_random' is not a random state"),
                                ("batches", -3, "holds 'batches' = -3, which no run reaches"),
                                ("update", -1, "holds 'update' = -1")):
        np.savez(ckpt_path[:-4], **{**c, key: value})
        with pytest.raises(SystemExit, match=re.escape(message)):
            cli.main(["--resume", out, "--total-steps", "1024"])
    np.savez(ckpt_path[:-4], **{k: v for k, v in c.items() if k != "steps"})
    for argv in (["--resume", out, "--total-steps", "1024"], ["--evaluate", out]):
        with pytest.raises(SystemExit, match="'steps' is missing"):
            cli.main(argv)
    np.savez(ckpt_path[:-4], **{**c, "steps": 256})         # as a run stopped after its warm-up
    with pytest.raises(SystemExit):                          # a new total must still cover the warm-up and one update
        cli.main(["--resume", out, "--total-steps", "300"])
    assert "--total-steps 300 leaves no room for another batch of n = 256 after the 256 steps this run has taken; " \
           "give at least 512" in capsys.readouterr().err
    assert json.load(open(cfg_path))["total_steps"] == 768
    open(ckpt_path, "wb").write(good_ckpt)
    for text in ("[1, 2]", "3", json.dumps({**json.loads(good_cfg), "hidden_pi": None})):   # load_policy reads it alone
        open(cfg_path, "w").write(text)
        with pytest.raises(ValueError, match="config.json is unreadable"):
            geppo.load_policy(out)
    open(cfg_path, "w").write(good_cfg)
    log = os.path.join(out, "progress.csv")
    text = open(log).read()
    head, *rows = text.splitlines(keepends=True)
    open(log, "w").write(head + "\x00garbage\n" + "".join(rows))        # at the end, it would be a cut line
    with pytest.raises(SystemExit, match="progress.csv is damaged"):
        cli.main(["--report", out])
    os.remove(log)
    with pytest.raises(SystemExit, match="progress.csv is missing"):
        cli.main(["--report", out])


def io_bytes(b):
    import io
    return io.BytesIO(b)


def test_a_signal_in_the_last_update_leaves_a_finished_run(tmp_path, monkeypatch, capsys):
    """A stop asked for during the last update: the run is finished, not stopped
    (exit status 0, no 'continue with --resume'); asked for earlier, it is stopped."""
    real = nets.stats_update
    for total, stopped in ((1280, False), (2048, True)):
        def stats_update(st, x, total=total):            # step 6, during update 4 (step 1280)
            real(st, x)
            if runs.Interrupt.requested is False and st["mean"].ndim and st["count"] >= 1280:
                runs.Interrupt.requested = True
        monkeypatch.setattr(nets, "stats_update", stats_update)
        out = run(tmp_path, f"t{total}", "--total-steps", str(total))
        printed = capsys.readouterr().out
        assert runs.Interrupt.stopped_early is stopped and ("continue with" in printed) is stopped
        assert int(load(out)["steps"]) == 1280


def test_the_console_says_how_a_run_went_and_what_to_type_next(tmp_path, count_env, capsys, monkeypatch):
    """A batch in which no episode ended says so in words; an evaluation (--eval-every)
    is on the console line of its update; the run ends with the steps reached of those
    asked (--total-steps rounded down to whole batches of n), the wall time, the last
    return and evaluation, the run directory, and the commands to evaluate and film the
    agent, which run as pasted. A resume says where it goes on from, and its summary
    names the MUJOCO_GL a MuJoCo video needs without a display."""
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL"):
        monkeypatch.delenv(name, raising=False)
    out = run(tmp_path, "own", "--env", count_env, "--env-kwargs", '{"length": 600}', "--total-steps", "1000",
              "--eval-every", "512", "--episodes", "1")
    lines = capsys.readouterr().out.splitlines()
    steps = {int(line.split("|")[0].split()[1].replace(",", "")): line for line in lines if line.startswith("steps ")}
    assert steps[512].startswith("steps       512 | return no episode ended | eval     600.0 | tv ")   # ends at 600
    assert steps[768].startswith("steps       768 | return     600.0 | tv ")
    geppo_py = runs.below_cwd(os.path.join(HERE, "geppo.py"))
    end = lines[lines.index(steps[768]) + 1:]
    assert re.fullmatch(r"finished: 768 of the 1,000 steps asked \(--total-steps is rounded down to whole batches of "
                        r"n = 256\) in \d+ s", end[0]), end[0]
    assert end[1:] == ["  last return    600.0 at step 768; last evaluation 600.0 at step 512 (mean action)",
                       f"  run directory  {out}",
                       f"  evaluate it    {shlex.join([runs.python_command(), geppo_py, '--evaluate', out, '--episodes', '10'])}",
                       "  watch it       " + shlex.join([runs.python_command(), geppo_py, "--evaluate", out, "--episodes",
                                                         "1", "--video", os.path.join(out, "agent.gif")])]
    proc = subprocess.run(shlex.split(end[3].split(maxsplit=2)[2]), capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(tmp_path)})        # CountEnv's module, for a new process
    assert proc.returncode == 0 and "return 600.0 +- 0.0 over 10 episodes" in proc.stdout, proc.stderr

    part = run(tmp_path, "part", "--total-steps", "768")                          # Hopper: a MuJoCo video
    capsys.readouterr()
    cli.main(["--resume", part, "--total-steps", "1024"])
    lines = capsys.readouterr().out.splitlines()
    assert f"resuming {part} from step 768 (update 2) to 1,024 steps" in lines
    assert re.fullmatch(r"finished: 1,024 steps in \d+ s \(\d+ s of it in this session\)", lines[-5]), lines[-5]
    assert lines[-1].startswith(f"  watch it       MUJOCO_GL=egl {runs.python_command()} ")
    cli.main(["--resume", part, "--total-steps", "1024"])                         # nothing left to do: no "resuming"
    assert capsys.readouterr().out.splitlines() == [f"{part} has finished: 1,024 of 1,024 steps; raise --total-steps "
                                                    "to go on"]


def test_the_python_a_command_names_is_the_one_the_user_ran(tmp_path, monkeypatch):
    """The summary's commands start with the interpreter of this run as the user can
    paste it: `python` when PATH finds this one (an activated venv), the venv's path
    relative to the working directory when it lies below it, else its absolute path;
    never the system Python a venv's python links to."""
    venv = tmp_path / ".venv" / "bin"
    venv.mkdir(parents=True)
    (venv / "python").symlink_to(sys.executable)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "executable", str(venv / "python"))
    monkeypatch.setenv("PATH", os.path.dirname(os.path.realpath(sys.executable)))
    assert runs.python_command() == ".venv/bin/python"                           # not activated
    monkeypatch.setenv("PATH", f"{venv}{os.pathsep}{os.environ['PATH']}")
    assert runs.python_command() == "python"                                     # activated
    monkeypatch.chdir(HERE)
    monkeypatch.setenv("PATH", "")
    assert runs.python_command() == str(venv / "python")                         # elsewhere: absolute
    assert runs.geppo_command("--evaluate", "my runs/x") == f"{venv / 'python'} geppo.py --evaluate 'my runs/x'"


def test_report_when_no_episode_has_finished(tmp_path):
    out = run(tmp_path, "r", "--total-steps", "768")
    log = os.path.join(out, "progress.csv")
    rows = list(csv.DictReader(open(log)))
    with open(log, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows({**r, "return_mean": ""} for r in rows)
    assert cli.main(["--report", out])[-1] == "return    no episode has finished yet"


def test_a_full_disk_stops_with_a_message_and_no_half_written_file(tmp_path):
    """A write that fails (here a file size limit, as a full disk would) ends the run
    with the file named and leaves no temporary file behind."""
    out = str(tmp_path / "full")
    code = ("import resource, runpy, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000)); "
            f"sys.argv = {['geppo.py', *SMOKE, '--total-steps', '768', '--out', out]!r}; "
            f"runpy.run_path({os.path.join(HERE, 'geppo.py')!r}, run_name='__main__')")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 1 and "error: cannot write" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not [f for f in os.listdir(out) if "tmp" in f]


def test_files_reach_the_disk_before_their_rename_and_the_log_before_the_checkpoint(tmp_path, monkeypatch):
    """write_atomic: the data synced, then renamed, then the directory synced; a write
    that fails leaves the old file and no .tmp. In train, each checkpoint comes after
    the log is synced, so a power cut cannot leave a checkpoint ahead of its log."""
    events, real_fsync, real_replace = [], os.fsync, os.replace
    name = lambda fd: os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(("fsync", name(fd))), real_fsync(fd)))
    monkeypatch.setattr(os, "replace", lambda a, b, **kw: (events.append(("replace", os.path.basename(b))), real_replace(a, b, **kw)))
    path = str(tmp_path / "f.txt")
    runs.write_atomic(path, lambda f: f.write(b"new"))
    assert events == [("fsync", "f.txt.tmp"), ("replace", "f.txt"), ("fsync", tmp_path.name)]
    def fails(f):
        f.write(b"half")
        raise OSError("No space left on device")
    with pytest.raises(OSError):
        runs.write_atomic(path, fails)
    assert open(path, "rb").read() == b"new" and os.listdir(tmp_path) == ["f.txt"]
    events.clear()
    run(tmp_path, "sync", "--total-steps", "1280", "--checkpoint-every", "512")
    files = [f for kind, f in events if kind == "fsync" and f in ("progress.csv", "checkpoint.npz.tmp")]
    assert files == ["checkpoint.npz.tmp"] + ["progress.csv", "checkpoint.npz.tmp"] * 3    # warm-up; 768, 1,280, the end


def test_missing_or_corrupt_checkpoint_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.main(["--resume", str(tmp_path)])
    assert "no config.json" in capsys.readouterr().err
    out = run(tmp_path, "c", "--total-steps", "768")
    with open(os.path.join(out, "checkpoint.npz"), "wb") as f:
        f.write(b"not a checkpoint")
    for argv in (["--resume", out], ["--evaluate", out]):
        with pytest.raises(SystemExit, match="corrupt"):
            cli.main(argv)
    os.remove(os.path.join(out, "checkpoint.npz"))
    for argv in (["--evaluate", out], ["--resume", out, "--total-steps", "2048"]):   # as a shipped result
        with pytest.raises(SystemExit, match="holds a run's logs only .* plot.py and --report read it"):
            cli.main(argv)
    os.remove(os.path.join(out, "progress.csv"))         # config.json alone: a run that stopped in its warm-up
    with pytest.raises(SystemExit, match="stopped before its first checkpoint, so there is nothing to continue"):
        cli.main(["--evaluate", out])


def test_geppo_learns_inverted_pendulum(tmp_path):
    out = str(tmp_path / "ip")
    cli.main(["--env", "InvertedPendulum-v4", "--total-steps", "40960", "--seed", "1", "--out", out])
    returns = [float(r["return_mean"]) for r in read_log(out) if r["return_mean"]]
    print(f"InvertedPendulum: best iteration mean return {max(returns):.0f}, last {returns[-1]:.0f}")
    assert max(returns[-5:]) >= 900


def test_report_summarises_a_run(tmp_path, capsys):
    out = run(tmp_path, "rep", "--total-steps", "2048")
    lines = cli.main(["--report", out])
    rows = read_log(out)
    tv = np.array([float(r["tv"]) for r in rows])
    inside = np.mean((tv >= 0.5 * 0.1 / 2) & (tv <= 0.1 / 2))
    assert f"inside [beta eps/2, eps/2] in {inside:.0%} of updates" in lines[2]
    assert f"median {np.median(tv):.4f}" in lines[2]
    ess = np.mean([float(r["ess"]) for r in rows])
    assert f"mean {ess:,.0f} samples" in lines[4]
    assert lines[0].startswith(f"Hopper-v4 geppo seed 3: 2,048 of 2,048 steps, {len(rows)} updates")
    assert f"median {np.median([float(r['tv_per_N']) for r in rows]):.4f} against PPO's eps_PPO/2 = 0.1000" in lines[3]
    lr = [float(r["lr_actor"]) for r in rows]
    assert lines[5].startswith(f"lr        {lr[0]:.2e} -> ") and f"{lr[-1]:.2e} (at 0, 25" in lines[5]
    assert f"min {min(lr):.2e}, max {max(lr):.2e}" in lines[5] and lr[-1] != lr[0]
    returns = [float(r["return_mean"]) for r in rows if r["return_mean"]]
    assert lines[6] == f"return    {np.mean(returns):.1f} averaged over training, {np.mean(returns[-10:]):.1f} " \
                       "over the last 10 updates with finished episodes"
    assert "nu = [0.4, 0.3, 0.2, 0.1]" in capsys.readouterr().out
    with open(os.path.join(out, "progress.csv")) as f:          # a run stopped before its first update
        header = f.readline()
    with open(os.path.join(out, "progress.csv"), "w") as f:
        f.write(header)
    with pytest.raises(SystemExit, match="has no updates yet"):
        cli.main(["--report", out])
    rows_text = open(os.path.join(run(tmp_path, "rep2", "--total-steps", "1024"), "progress.csv")).read()
    log = os.path.join(tmp_path, "rep2", "progress.csv")
    open(log, "w").write(rows_text + "1280,4,3")                # a crash cut the last line: the rest is reported
    assert cli.main(["--report", str(tmp_path / "rep2")])[0].startswith("Hopper-v4 geppo seed 3: 1,024 of 1,024 "
                                                                         "steps, 3 updates, ")
    open(log, "w").write(rows_text.replace("lr_actor", "lr", 1))
    with pytest.raises(SystemExit, match="has no column lr_actor: it is not a log geppo.py wrote"):
        cli.main(["--report", str(tmp_path / "rep2")])


# ----------------------------------------------------------------------------
# geppo.py: your own env, and the trained agent in your own code
# ----------------------------------------------------------------------------
# A user's module: it registers its env when imported, so that `--env module:EnvId`
# finds it, in this process or in a new one (a resume). Written into tmp_path, a new id per test.
ENV_MODULE = '''
import gymnasium as gym
import numpy as np


class CountEnv(gym.Env):
    """Reward 1 a step and episodes of exactly `length` steps, so that every finished
    episode returns `length`; observations drawn from the env's random stream. Its
    position (the step count) is nowhere geppo.py could save it from."""
    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, length=100, obs="box", action_shape=(2,), fps=30, render_error=None, render_mode=None,
                 fail_at=None, bad_obs_at=None, fail_seed=None, still=False, growing=False):
        box = lambda shape, dtype=np.float32: gym.spaces.Box(-5.0, 5.0, shape, dtype)
        image = gym.spaces.Box(0, 255, (8, 8, 3), np.uint8)
        self.observation_space = {"box": box((3,)), "box2d": box((4, 4)), "image": image,
                                  "dict": gym.spaces.Dict({"z": box((), np.float64), "a": box((2, 2))}),
                                  "dict_image": gym.spaces.Dict({"z": box(()), "pixels": image})}[obs]
        self.action_space = gym.spaces.Box(-1.0, 1.0, tuple(action_shape), np.float32)
        self.metadata = {**self.metadata, "render_fps": fps}
        self.length, self.render_error, self.render_mode, self.t, self.still = length, render_error, render_mode, 0, still
        self.growing = growing                                                  # frames of changing sizes
        self.fail_at, self.bad_obs_at, self.steps = fail_at, bad_obs_at, 0     # counted over all episodes
        self.fail_seed = self.doomed = fail_seed                                # fail after reset(seed=fail_seed)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.observation_space.seed(int(self.np_random.integers(2**31)))
        self.t, self.doomed = 0, seed is not None and seed == self.fail_seed
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t, self.steps = self.t + 1, self.steps + 1
        if self.steps == self.fail_at or self.doomed:
            raise RuntimeError("the simulation diverged")
        o = self.observation_space.sample()
        return (o[:1] if self.steps == self.bad_obs_at else o), 1.0, False, self.t >= self.length, {}

    def render(self):
        if self.render_error:
            raise RuntimeError(self.render_error)
        size = 16 + self.t % 3 if self.growing else 16
        return np.full((size, 16, 3), 0 if self.still else self.t * 37 % 256, np.uint8)    # consecutive frames differ


gym.register(id="ENV_ID", entry_point=__name__ + ":CountEnv")
'''
ENV_IDS = iter(range(10**6))


@pytest.fixture
def count_env(tmp_path, monkeypatch):
    """'module:EnvId' of CountEnv, its module in tmp_path (on sys.path for this test;
    PYTHONPATH for a child process); the module and its id are gone after the test."""
    import gymnasium as gym
    i = next(ENV_IDS)
    module, env_id = f"countenv{i}", f"CountEnv{i}-v0"
    (tmp_path / f"{module}.py").write_text(ENV_MODULE.replace("ENV_ID", env_id))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield f"{module}:{env_id}"
    gym.registry.pop(env_id, None)
    sys.modules.pop(module, None)


def test_an_env_that_fails_in_training_names_the_step_and_how_to_go_on(tmp_path, count_env, capsys):
    """An exception from env.step, or an observation of the wrong shape, mid-run: an
    error naming the env, the step and the cause, and the checkpoint to --resume from,
    not a traceback from inside the env or NumPy. Failing in the warm-up, before the first
    checkpoint, it leaves config.json alone, and the same command then starts afresh."""
    argv = ["--env", count_env, "--total-steps", "1536", "--checkpoint-every", "256"]
    for kwargs, cause in (('{"fail_at": 600}', "at environment step 600: RuntimeError: the simulation diverged"),
                          ('{"bad_obs_at": 700}', "at environment step 700: ValueError: an observation of shape (1,), "
                                                  "where its observation_space has (3,)")):
        out = str(tmp_path / kwargs[2:6])
        with pytest.raises(SystemExit) as e:
            cli.main(SMOKE + argv + ["--env-kwargs", kwargs, "--out", out])
        assert f"error: {count_env} failed {cause}" in str(e.value.code)
        assert str(e.value.code).endswith(f"the last good checkpoint is {out}/checkpoint.npz: fix the env, then "
                                          f"continue with python geppo.py --resume {out}")
        assert load(out)["steps"] == 512 and len(read_log(out)) == 1       # what came before is whole
    out = str(tmp_path / "warm")
    command = SMOKE + argv + ["--env-kwargs", '{"fail_at": 100}', "--out", out]
    with pytest.raises(SystemExit, match="failed at environment step 100: .*run the command again"):
        cli.main(command)
    assert os.listdir(out) == ["config.json"]
    with pytest.raises(SystemExit, match="stopped before its first checkpoint, so there is nothing to continue"):
        cli.main(["--resume", out])
    capsys.readouterr()
    cli.main([*command[:-4], "--out", out])                            # the same run without the failure
    assert "held config.json of a run that stopped before its first checkpoint; starting afresh" in \
        capsys.readouterr().out
    assert load(out)["steps"] == 1536
    with pytest.raises(SystemExit, match="in an evaluation episode: RuntimeError: the simulation diverged"):
        envs.evaluate(envs.make_env(count_env, {"fail_at": 5}), lambda o: np.zeros(2), 1, 0)
    inner = envs.make_env(count_env, {"fail_at": 5}).unwrapped
    inner.spec = None                                     # an env made without gym.make: named by its own class
    with pytest.raises(SystemExit, match="^error: CountEnv failed in an evaluation episode"):
        envs.evaluate(gym.wrappers.TimeLimit(inner, 10), lambda o: np.zeros(2), 1, 0)
    with pytest.raises(SystemExit) as e:                 # an evaluation in training: the run's checkpoint to go on from
        cli.main(SMOKE + ["--env", count_env, "--env-kwargs", '{"fail_seed": 1000005}', "--eval-every", "512",
                            "--total-steps", "1536", "--checkpoint-every", "256", "--out", str(tmp_path / "ev")])
    assert f"error: {count_env} failed in an evaluation episode: RuntimeError" in str(e.value.code)
    assert f"then continue with python geppo.py --resume {tmp_path / 'ev'}" in str(e.value.code)


def test_an_unknown_id_of_a_users_module_is_named_as_such(tmp_path, count_env, capsys):
    """module:EnvId where the module imports but registers no EnvId: the ids it does
    register are suggested, never Gymnasium's own under the module's name."""
    module = count_env.split(":")[0]
    for env_id, message in ((f"{module}:CountEnvv-v0", f"Did you mean {count_env}?"),
                            (f"{module}:Nothing-v0", f"The module {module} was imported, but registers no env of "
                                                     "that name")):
        with pytest.raises(SystemExit, match=re.escape(message)):
            cli.main(SMOKE + ["--env", env_id, "--out", str(tmp_path / "x")])


def test_a_namespaced_id_whose_module_is_not_imported_names_the_id_that_imports_it(tmp_path, monkeypatch):
    """dm_control/cartpole-swingup-v0 is registered by shimmy when imported, which gym.make
    does not do for a bare id: the message gives shimmy:dm_control/..., and says what to
    install while shimmy is missing; a module named as its namespace the same. Here a
    fake shimmy in tmp_path registers the id (shimmy need not be installed)."""
    import importlib
    if any(k.startswith(("dm_control/", "myspace/")) for k in gym.registry):
        pytest.skip("a dm_control/ id is registered already: the namespace is known here")
    monkeypatch.syspath_prepend(str(tmp_path))
    env_id = "dm_control/cartpole-swingup-v0"
    if importlib.util.find_spec("shimmy") is None:
        with pytest.raises(SystemExit, match=re.escape(f"registered by the module shimmy when imported: pip install "
                                                       f"'shimmy[dm-control]', then give shimmy:{env_id}")):
            envs.make_env(env_id)
    for module, namespaced in (("shimmy", env_id), ("myspace", "myspace/Thing-v0")):
        (tmp_path / f"{module}.py").write_text(ENV_MODULE.replace("ENV_ID", namespaced))
        importlib.invalidate_caches()

        def fresh():              # as in a new process: the module not imported, its id not registered
            gym.registry.pop(namespaced, None)
            sys.modules.pop(module, None)
        try:
            fresh()
            with pytest.raises(SystemExit, match=re.escape(f"The module {module} registers the namespace "
                                                           f"{namespaced.split('/')[0]} when imported, which gym.make "
                                                           f"does not do by itself: give {module}:{namespaced}")):
                envs.make_env(namespaced)
            typo = namespaced.replace("-v0", "x-v0")
            fresh()
            with pytest.raises(SystemExit, match=re.escape(f"did you mean {module}:{namespaced}?")):
                envs.make_env(typo)
            with pytest.raises(SystemExit, match=re.escape(f"Did you mean {module}:{namespaced}?")):
                envs.make_env(typo)                        # the module imported now: the id still names it
            fresh()
            assert envs.make_env(f"{module}:{namespaced}").observation_space.shape == (3,)     # the id it gave
        finally:
            fresh()
    with pytest.raises(SystemExit, match=re.escape("(Namespace nowhere not found.")):           # Gymnasium's own
        envs.make_env("nowhere/Thing-v0")


def test_own_env_by_module_env_id_with_env_kwargs(tmp_path, count_env, capsys):
    """--env module:EnvId imports the module that registers EnvId; --env-kwargs reach
    gym.make; config.json records both and --evaluate and --report use them again."""
    out = run(tmp_path, "own", "--env", count_env, "--env-kwargs", '{"length": 50}', "--total-steps", "768")
    cfg = json.load(open(os.path.join(out, "config.json")))
    assert (cfg["env"], cfg["env_kwargs"], cfg["resume_exact"]) == (count_env, {"length": 50}, False)
    returns = {float(r["return_mean"]) for r in read_log(out) if r["return_mean"]}
    assert returns == {50.0}                                 # episodes of 50 steps: the env's default is 100
    capsys.readouterr()
    cli.main(["--evaluate", out, "--episodes", "2"])
    printed = capsys.readouterr().out
    assert "return 50.0 +- 0.0 over 2 episodes" in printed and "stopped at" not in printed   # ended by the env
    assert '{"length": 50}' in cli.main(["--report", out])[0]
    typo = count_env.replace("CountEnv", "CountEnf")          # the hint keeps the module, which a new process needs
    cases = [(["--env", typo], f"unknown environment '{typo}'. Did you mean {count_env}"),
             (["--env", count_env, "--env-kwargs", '{"lenght": 5}'], "could not create"),
             (["--env", count_env, "--env-kwargs", "{length: 5}"], "--env-kwargs: not JSON"),
             (["--env", count_env, "--env-kwargs", "[5]"], "is not a JSON object"),
             (["--env", "nomodule:CountEnv-v0"], "PYTHONPATH")]
    for argv, message in cases:
        with pytest.raises(SystemExit) as e:
            cli.main(argv + ["--out", str(tmp_path / "bad")])
        assert message in str(e.value.code) + capsys.readouterr().err, argv
        assert not os.path.exists(tmp_path / "bad")


def test_dict_observations_are_flattened(tmp_path, count_env):
    """A Dict of Boxes trains on Gymnasium's flattening (keys sorted, entries raveled);
    the saved agent takes the env's dict as it comes, or the flattened vector."""
    import gymnasium as gym
    out = run(tmp_path, "dict", "--env", count_env, "--env-kwargs", '{"obs": "dict"}', "--total-steps", "768")
    c = load(out)
    assert c["obs_mean"].shape == (5,) and c["dict_keys"].tolist() == ["a", "z"]
    env = gym.make(count_env, obs="dict")                      # the env itself, not flattened: it gives dicts
    o, _ = env.reset(seed=0)
    flat = gym.spaces.flatten(env.observation_space, o)
    np.testing.assert_array_equal(flat, np.concatenate([o["a"].ravel(), [o["z"]]]))
    act = geppo.load_policy(out)
    np.testing.assert_array_equal(act(o), act(flat))
    assert not np.array_equal(act(o), act(flat + 1))


def test_an_env_whose_position_cannot_be_saved_resumes_from_a_fresh_episode(tmp_path, count_env, capsys):
    """CountEnv's step count cannot be saved: the run says so before it trains, its
    checkpoint holds all else, and a resume (in a new process, which imports the
    module again) goes on from a fresh episode: no row lost or repeated, the cut
    episode not counted, V-trace stopped at the cut, and config.json and the console say so."""
    kw = ["--env", count_env, "--env-kwargs", '{"length": 384}']
    whole = run(tmp_path, "whole", *kw, "--total-steps", "1536")
    part = run(tmp_path, "part", *kw, "--total-steps", "1024")
    printed = capsys.readouterr().out
    assert printed.index("note: the position of") < printed.index("logging to")   # said before training
    assert "not bit-for-bit" in json.load(open(os.path.join(part, "config.json")))["resume_note"]
    c = load(part)
    assert not [k for k in c if k.startswith("env_")]
    assert {"theta", "phi", "adam_m", "obs_mean", "obs_var", "ret_var", "rng", "buf_s", "ep_ret"} <= set(c)
    child = [sys.executable, "geppo.py", "--resume", part, "--total-steps", "1536"]
    lost = subprocess.run(child, cwd=HERE, capture_output=True, text=True)       # without the module's directory
    assert lost.returncode != 0 and "PYTHONPATH" in lost.stderr, lost.stderr
    proc = subprocess.run(child, cwd=HERE, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "resume at step 1,024" in proc.stdout and "not bit-for-bit" in proc.stdout
    assert json.load(open(os.path.join(part, "config.json")))["inexact_resumes"] == [1024]
    rows, ref = read_log(part), read_log(whole)
    assert [r["update"] for r in rows] == ["1", "2", "3", "4", "5"]
    assert [r["steps"] for r in rows] == [r["steps"] for r in ref] and rows[:3] == ref[:3]
    # Episodes end at steps 384, 768, 1152, 1536 in the whole run; the resumed one cuts the
    # third at 1024, 256 steps in, and its fresh episode ends at 1408, both returning 384.
    assert [r["episodes"] for r in ref] == ["1", "2", "2", "3", "4"]
    assert [r["episodes"] for r in rows] == ["1", "2", "2", "2", "3"]
    assert {r["return_mean"] for r in rows if r["return_mean"]} == {"384"}
    # the saved buffer holds steps 769-1536: episode ends (and the cut, at 1024) by row
    assert np.flatnonzero(load(whole)["buf_done"]).tolist() == [1152 - 769, 1536 - 769]
    assert np.flatnonzero(load(part)["buf_done"]).tolist() == [1024 - 769, 1408 - 769]


def test_evaluate_caps_an_endless_episode_and_checks_the_checkpoint(tmp_path, count_env, capsys):
    """On an env with no time limit, --evaluate stops each episode at EVAL_CAP steps and
    says so; a checkpoint without a policy, or of another env's size, is a message."""
    out = run(tmp_path, "endless", "--env", count_env, "--env-kwargs", '{"length": 1000000000}', "--total-steps", "768")
    capsys.readouterr()
    cli.main(["--evaluate", out, "--episodes", "1"])
    assert "return 1000.0 +- 0.0 over 1 episode (mean action); the env has no time limit, and 1 of them stopped " \
           "at 1,000 steps" in capsys.readouterr().out
    c = load(out)
    ckpt = os.path.join(out, "checkpoint.npz")
    np.savez(ckpt, **{k: v for k, v in c.items() if k != "theta"})
    with pytest.raises(SystemExit, match="does not hold a policy \\(no 'theta'\\)"):
        cli.main(["--evaluate", out])
    np.savez(ckpt, **{**c, "obs_mean": np.zeros(5), "obs_var": np.ones(5)})
    with pytest.raises(SystemExit, match="does not hold a policy of config.json's hidden_pi"):
        cli.main(["--evaluate", out])
    hopper = run(tmp_path, "hopper", "--total-steps", "768")
    cfg = json.load(open(os.path.join(hopper, "config.json")))
    json.dump({**cfg, "env": "Hopper-v5"}, open(os.path.join(hopper, "config.json"), "w"))     # the same sizes
    with pytest.raises(SystemExit, match="was trained on Hopper-v4, but config.json says Hopper-v5; restore config.json"):
        cli.main(["--evaluate", hopper])
    json.dump({**cfg, "env": "Walker2d-v4"}, open(os.path.join(hopper, "config.json"), "w"))
    older = {k: v for k, v in load(hopper).items() if k != "gym_id"}        # a checkpoint from before gym_id
    np.savez(os.path.join(hopper, "checkpoint.npz"), **older)
    with pytest.raises(SystemExit):
        cli.main(["--evaluate", hopper])
    assert "takes observations of size 11, and Walker2d-v4 gives 17" in capsys.readouterr().err


def test_load_policy_gives_the_actions_of_evaluate(tmp_path, capsys):
    """load_policy(run_dir): the saved normaliser, policy and action bounds in NumPy
    alone; --evaluate's return is its mean action's; a sample comes from the given Generator."""
    import gymnasium as gym
    out = run(tmp_path, "lp", "--total-steps", "768")
    capsys.readouterr()
    cli.main(["--evaluate", out, "--episodes", "2"])
    printed = capsys.readouterr().out
    act, c, env = geppo.load_policy(out), load(out), gym.make("Hopper-v4")
    returns = []
    for j in range(2):
        o, _ = env.reset(seed=10**9 + j)
        total, done = 0.0, False
        while not done:
            o, r, term, trunc, _ = env.step(act(o))
            total, done = total + r, term or trunc
        returns.append(total)
    assert f"return {np.mean(returns):.1f} +- {np.std(returns):.1f} over 2 episodes" in printed
    o = np.random.default_rng(0).standard_normal((2, 11)) * 3
    *p, log_std = nets.views(c["theta"].astype(np.float64), nets.policy_shapes([11, 64, 64, 3]))
    mu = nets.policy_mean(p, np.clip((o - c["obs_mean"]) / np.sqrt(c["obs_var"] + 1e-8), -10, 10))
    np.testing.assert_allclose(act(o), np.clip(mu, -1, 1), rtol=1e-6)
    np.testing.assert_allclose(act(o[0]), act(o)[0], rtol=1e-12)           # one observation, or a batch
    sample = act(o[0], deterministic=False, rng=np.random.default_rng(1))
    xi = np.random.default_rng(1).standard_normal(3)
    np.testing.assert_allclose(sample, np.clip(mu[0] + np.exp(log_std) * xi, -1, 1), rtol=1e-6)
    assert not np.allclose(act(o[0], deterministic=False), sample)
    # in a new process: nothing but NumPy is loaded (no Gymnasium, no MuJoCo)
    code = ("import sys, numpy as np, geppo; print(geppo.load_policy(sys.argv[1])(np.zeros(11)).tolist()); "
            "assert not {'gymnasium', 'mujoco', 'scipy'} & set(sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code, out], cwd=HERE,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    np.testing.assert_allclose(json.loads(proc.stdout), act(np.zeros(11)), rtol=1e-12)
    with pytest.raises(ValueError, match="an observation of size \\(17,\\), and this agent takes \\(11,\\)"):
        act(np.zeros(17))                                       # another env's observation
    # a checkpoint from before the action bounds were saved: they come from the env
    np.savez(os.path.join(out, "checkpoint.npz"), **{k: v for k, v in c.items() if k not in ("act_low", "act_high")})
    np.testing.assert_array_equal(geppo.load_policy(out)(o * 10), act(o * 10))
    # errors a script can catch (not SystemExit): no run there, or a damaged one
    with pytest.raises(FileNotFoundError, match="config.json does not exist"):
        geppo.load_policy(str(tmp_path / "nowhere"))
    open(os.path.join(out, "checkpoint.npz"), "wb").write(b"not a zip")
    with pytest.raises(ValueError, match="checkpoint.npz is corrupt or unreadable"):
        geppo.load_policy(out)
    os.remove(os.path.join(out, "checkpoint.npz"))
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        geppo.load_policy(out)


@pytest.mark.parametrize("kwargs, message", [
    ({"obs": "image"}, "Box(0, 255, (8, 8, 3), uint8)"),
    ({"obs": "box2d"}, "observations in one vector, a 1-D Box, or a Dict of Boxes"),
    ({"obs": "dict_image"}, "observations in one vector, a 1-D Box, or a Dict of Boxes"),
    ({"action_shape": [2, 2]}, "continuous (Box) actions in one vector, a 1-D Box"),
])
def test_envs_it_cannot_train_are_refused_before_anything_is_written(tmp_path, count_env, kwargs, message):
    with pytest.raises(SystemExit) as e:
        cli.main(["--env", count_env, "--env-kwargs", json.dumps(kwargs), "--out", str(tmp_path / "bad")])
    assert message in str(e.value.code)
    assert not os.path.exists(tmp_path / "bad")


def test_video_of_an_evaluation_is_a_gif(tmp_path, count_env, capsys, monkeypatch):
    """--evaluate --video writes the mean-action episodes as a GIF, at most 30 frames
    per simulated second, shows its progress while it renders, and says how many frames
    the GIF holds: the writer merges a frame identical to the one before into it (an
    agent out of the picture leaves only the floor), so it counts them in the file.
    A renderer that fails says what to set."""
    iio = pytest.importorskip("imageio.v3", reason="--video needs imageio (pip install imageio)")
    out = run(tmp_path, "vid", "--env", count_env, "--env-kwargs", '{"length": 20, "fps": 125}', "--total-steps", "768")
    gif = str(tmp_path / "agent.gif")
    monkeypatch.setattr(cli, "PROGRESS_SECONDS", 0)        # a progress line at every frame
    capsys.readouterr()
    cli.main(["--evaluate", out, "--episodes", "2", "--video", gif])
    printed = capsys.readouterr().out
    assert f"wrote {gif}: 8 frames, 25 a second, 0.3 s\n" in printed     # every 5th of 2 x 20 steps at 125 fps
    for count in (1, 8):                                    # CountEnv has no TimeLimit: at most EVAL_CAP steps each
        assert f"rendering: {count} of at most 400 frames" in printed
    assert iio.imread(gif, index=None).shape == (8, 16, 16, 3)
    assert iio.immeta(gif)["duration"] == 40
    cfg_path = os.path.join(out, "config.json")
    cfg = json.load(open(cfg_path))
    cfg["env_kwargs"]["still"] = True                       # every frame the same picture
    json.dump(cfg, open(cfg_path, "w"))
    cli.main(["--evaluate", out, "--episodes", "2", "--video", gif])
    held = iio.improps(gif, index=...).shape[0]
    assert held == 1 and f"wrote {gif}: {held} frames, 25 a second, 0.3 s (of the 8 rendered, 7 were identical to " \
        "the one before, which is shown for longer instead)" in capsys.readouterr().out
    cfg["env_kwargs"]["render_error"] = "no OpenGL context"
    json.dump(cfg, open(cfg_path, "w"))
    cases = [(None, ["--evaluate", out, "--video", gif], "without a display set MUJOCO_GL=egl"),
             ("osmesa", ["--evaluate", out, "--video", gif], "MUJOCO_GL=osmesa does not work here, try egl"),
             (None, ["--evaluate", out, "--video", str(tmp_path / "no" / "a.gif")], f"no directory {tmp_path / 'no'}"),
             (None, ["--evaluate", out, "--video", str(tmp_path / "agent.mp4")], "ending in .gif"),
             (None, SMOKE + ["--video", gif], "give it with --evaluate")]
    for gl, argv, message in cases:
        monkeypatch.delenv("MUJOCO_GL", raising=False)
        if gl:
            monkeypatch.setenv("MUJOCO_GL", gl)
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert message in str(e.value.code) + capsys.readouterr().err, argv


@pytest.mark.filterwarnings("ignore:.*is out of date")
def test_a_video_films_through_the_models_tracking_camera():
    """HalfCheetah's default view stays where the cheetah started, which leaves it within
    two seconds: a video renders through the model's camera 'track' (mode trackcom, as in
    each of Gymnasium's locomotion tasks), unless the env has none or env_kwargs choose
    one. Training makes the env as before. No OpenGL context is needed to see it."""
    import mujoco
    env = envs.make_env("HalfCheetah-v4", render_mode="rgb_array")
    u = env.unwrapped
    assert u.camera_name == "track" and u.mujoco_renderer.camera_id == \
        mujoco.mj_name2id(u.model, mujoco.mjtObj.mjOBJ_CAMERA, "track") >= 0
    assert envs.tracking_camera(env) == {"camera_name": "track"}
    for env_id in ("Hopper-v4", "Walker2d-v4", "Swimmer-v4", "Ant-v5", "Humanoid-v5"):
        assert envs.make_env(env_id, render_mode="rgb_array").unwrapped.camera_name == "track", env_id
    assert envs.make_env("HalfCheetah-v4").unwrapped.camera_name is None                # training: no camera asked
    assert envs.make_env("HalfCheetah-v4", {"camera_id": -1}, render_mode="rgb_array").unwrapped.camera_id == -1
    pendulum = envs.make_env("InvertedPendulum-v4", render_mode="rgb_array")             # its model has no camera
    assert envs.tracking_camera(pendulum) == {} and pendulum.unwrapped.camera_name is None
    assert envs.tracking_camera(envs.make_env("Pendulum-v1")) == {}                     # no MuJoCo model at all


def test_a_renderer_that_needs_a_package_says_install_it():
    """Classic control draws with pygame: without it, the advice is to install it, not MUJOCO_GL."""
    if importlib.util.find_spec("pygame"):
        pytest.skip("pygame is installed here, so Pendulum renders")
    env = envs.make_env("Pendulum-v1", render_mode="rgb_array")
    with pytest.raises(SystemExit, match="could not render Pendulum-v1 .*pygame.*; install what it names$"):
        envs.check_renders(env, "Pendulum-v1", "python geppo.py ...")


@pytest.mark.filterwarnings("ignore:.*without specifying any render mode")
def test_a_render_that_gives_no_image_is_named():
    env = envs.make_env("Pendulum-v1")                  # no render_mode: render() gives None
    with pytest.raises(SystemExit, match=r"could not render Pendulum-v1 \(render\(\) gave None\); its render\(\) must "
                                         r"return an RGB image in render_mode 'rgb_array'"):
        envs.check_renders(env, "Pendulum-v1", "python geppo.py ...")


def test_video_of_a_mujoco_agent(tmp_path):
    """The same with MuJoCo's renderer (MUJOCO_GL=egl unless set), in a new process, as
    MuJoCo picks its OpenGL backend when first imported; skipped, saying why, where
    MuJoCo itself cannot render."""
    iio = pytest.importorskip("imageio.v3", reason="--video needs imageio (pip install imageio)")
    env = {"MUJOCO_GL": "egl", **os.environ}
    probe = ("import gymnasium as gym\ntry:\n    e = gym.make('Hopper-v4', render_mode='rgb_array')\n"
             "    e.reset(seed=0)\n    e.render()\nexcept Exception as x:\n    print(type(x).__name__, x)\n    raise SystemExit(1)")
    probe = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env)
    if probe.returncode:
        pytest.skip(f"MuJoCo cannot render here with MUJOCO_GL={env['MUJOCO_GL']}: {probe.stdout.strip()}")
    out = run(tmp_path, "hop", "--total-steps", "768", "--env-kwargs", '{"width": 64, "height": 64}')   # small, quick
    gif = str(tmp_path / "hopper.gif")
    proc = subprocess.run([sys.executable, "geppo.py", "--evaluate", out, "--episodes", "1", "--video", gif],
                          cwd=HERE, capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    frames = iio.imread(gif, index=None)
    assert frames.ndim == 4 and frames.shape[1:] == (64, 64, 3) and len(frames) >= 2
    assert f"wrote {gif}: {len(frames)} frames, 25 a second" in proc.stdout              # Hopper renders 125 a second
    assert "filmed by the model's camera 'track', which follows the agent" in proc.stdout


OUTPUT_DIRS = ("runs", ".venv", ".venv-lock")     # made by the README's commands, ignored by git: never repository paths


# ----------------------------------------------------------------------------
# README.md and docs/*.md: the paper map, and every path and anchor they name is tracked
# ----------------------------------------------------------------------------
def doc_files():
    """README.md and every Markdown page under docs/, as paths relative to the repository."""
    docs = os.path.join(HERE, "docs")
    return ["README.md"] + sorted(f"docs/{f}" for f in os.listdir(docs) if f.endswith(".md"))


def read_doc(name):
    return open(os.path.join(HERE, name)).read()


def test_readme_paper_map_names_existing_code_and_tests():
    text = read_doc("README.md")
    table = re.split(r"\n#{1,3} ", text.split("## The paper map")[1])[0]      # up to the next heading
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| paper")]
    modules = {"geppo": geppo, "nets": nets, "vtrace": vtrace, "weights": weights, "cli": cli, "agent": agent,
               "runs": runs}
    for row in rows:
        paper, _, code, tests = [cell.strip() for cell in row.strip("|").split("|")]
        for name in re.findall(r"`(\w+)\.(\w+)`", code):
            assert hasattr(modules[name[0]], name[1]), f"{paper}: {name} does not exist"
        for name in re.findall(r"`(test_\w+)`", tests):
            assert callable(globals().get(name)), f"{paper}: {name} is not a test here"
        assert re.findall(r"`(test_\w+)`", tests), f"{paper}: no test named"
    listed = " ".join(row.split("|")[1] for row in rows)
    for needed in ["eq. (23)", "eq. (25)", "eq. (27)", "eq. (31)", "eq. (36)", "eq. (37)", "(38)", "eq. (40)",
                   "eq. (41)", "eq. (42)", "eq. (43)", "Theorem 2", "Theorem 3", "Theorem 4", "Theorem 5", "Lemma 4"]:
        assert needed in listed, f"the paper map does not list {needed}"


LINK = r"!?\[[^\]]*\]\(([^)\s]+)"        # [text](target) and ![alt](target)


def page_links(text, page):
    """(target, path, anchor) of every Markdown link and image on `page` whose target has no
    scheme (http:, https:, mailto:): the path resolved against the page's directory, relative to
    the repository (docs/results.md's ../results/runs is results/runs; a pure anchor, #section,
    is the page itself), and the anchor after the #, '' when there is none."""
    for target in re.findall(LINK, text):
        if not re.match(r"[a-z][a-z0-9+.-]*:", target, re.I):
            path, _, anchor = target.partition("#")
            yield target, os.path.normpath(os.path.join(os.path.dirname(page), path)) if path else page, anchor


def readme_repository_paths(text, where="README.md"):
    """The repository paths the page `where` (README.md or docs/NAME.md) promises, as (path, where)
    pairs, each relative to the repository:
    - the path of every Markdown link and image (see page_links) but pure anchors (#section);
      an anchor after a path (results/results.md#hopper) is cut off;
    - every backticked name in the first column of the code table (README.md's "## The code");
    - every argument of a command that looks like a path: in the ```sh blocks (a # comment cut
      off) and in inline code spans that start with `python `, a word (quotes and [ ] stripped)
      that contains a / or ends in a file extension (plot.py, requirements.txt, results/runs),
      is not an option (-x, --x) and is not under runs/ or .venv/, which the commands themselves
      make (runs/RUN_DIR, runs/sweep: the user's output, ignored by git). Commands run from the
      repository's top directory, so these are relative to it, whatever the page."""
    found = [(path, f"{where}: link ({target})") for target, path, _ in page_links(text, where)
             if not target.startswith("#")]
    if "\n## The code" in text:
        files = text.split("\n## The code")[1].split("\n## ")[0]
        for row in files.splitlines():
            if row.startswith("| `"):
                found += [(name, f"{where}: code table") for name in re.findall(r"`([^`]+)`", row.split("|")[1])]
    commands = [line.split(" #")[0] for block in re.findall(r"```sh\n(.*?)```", text, re.S) for line in block.splitlines()]
    commands += re.findall(r"`(python [^`]+)`", text)
    for command in commands:
        for word in command.split():
            word = word.strip("'\"[]")
            first = word.split("/")[0]
            if (not word.startswith("-") and re.fullmatch(r"[\w.-]+(/[\w.-]*)*", word)
                    and ("/" in word or re.search(r"\.[A-Za-z]\w*$", word)) and first not in OUTPUT_DIRS):
                found.append((word, f"{where}: command ({' '.join(command.split())})"))
    return found


def heading_anchors(text):
    """The anchors of a Markdown page's headings, as GitHub makes them: lower case, punctuation
    but - and _ dropped, spaces as -, a repeated heading's anchor numbered -1, -2, ...;
    lines inside ``` fences are not headings."""
    anchors, seen, fenced = set(), {}, False
    for line in text.splitlines():
        fenced ^= line.startswith("```")
        m = not fenced and re.match(r"#{1,6} +(.*?)\s*$", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m.group(1).lower()).replace(" ", "-")
            anchors.add(f"{slug}-{seen[slug]}" if slug in seen else slug)
            seen[slug] = seen.get(slug, 0) + 1
    return anchors


def test_readme_heading_anchors_are_githubs():
    text = "# Results\n## `progress.csv` columns\n```sh\n# not a heading\n```\n## Results\n### Wide policy: final return\n"
    assert heading_anchors(text) == {"results", "progresscsv-columns", "results-1", "wide-policy-final-return"}


def test_readme_names_only_tracked_paths():
    """Every repository path README.md or a page of docs/ links to or names in a command (see
    readme_repository_paths) is tracked by git: a file in `git ls-files`, or a directory holding
    one, so that no link or command can point at nothing in a clone. Every page of docs/ is
    linked from README.md, and every anchor (#section) of a link is a heading of the page it
    points to."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=HERE, capture_output=True, text=True)
    except FileNotFoundError:
        pytest.skip("git is not installed")
    if out.returncode != 0:
        pytest.skip(f"not a git checkout: {out.stderr.strip()}")
    tracked = set(out.stdout.split("\0")) - {""}
    tracked_dirs = {f.rsplit("/", i)[0] for f in tracked for i in range(1, f.count("/") + 1)}   # a/b/c.txt: a/b, a
    pages = doc_files()
    paths = {page: readme_repository_paths(read_doc(page), page) for page in pages}
    found = lambda page: {p for p, _ in paths[page]}
    assert {"plot.py", "requirements.txt", "results/figures/HalfCheetah-v4_return.png", ".ci/run",
            "docs/results.md"} <= found("README.md"), "readme_repository_paths no longer finds the README's paths"
    assert {"results/results.md", "results/results_wide.md", "results/runs", "results/figures/Hopper-v4_return.png",
            "plot.py"} <= found("docs/results.md"), "readme_repository_paths no longer finds docs/results.md's paths"
    assert {"docs/results.md", "docs/runs.md", "docs/departures.md", "docs/performance.md"} <= set(pages)
    unlinked = set(pages[1:]) - found("README.md")
    assert not unlinked, f"README.md does not link to {sorted(unlinked)}"
    missing = sorted({f"{p} ({where})" for page in pages for p, where in paths[page]
                      if os.path.normpath(p) not in tracked and os.path.normpath(p) not in tracked_dirs})
    assert not missing, "README.md and docs/ name paths that git does not track:\n" + "\n".join(missing)
    links, broken = set(), []
    for page in pages:
        for target, path, anchor in page_links(read_doc(page), page):
            if anchor:
                links.add((path, anchor))
                if anchor not in heading_anchors(read_doc(path)):
                    broken.append(f"{page}: {target}")
    assert {("README.md", "the-paper-map"), ("docs/results.md", "the-tasks"),
            ("docs/runs.md", "progresscsv-columns")} <= links, "no longer finds the anchors of the links"
    assert not broken, "links whose anchor is no heading of their page:\n" + "\n".join(broken)


def test_readme_results_are_the_shipped_logs():
    """Every results table in README.md and docs/ is what plot.py makes of the shipped logs now
    (python plot.py --readme README.md, and --readme docs/results.md, refill them): no number
    there is typed by hand. The README shows the average return of both experiments (the
    64-64 and the wide policy); docs/results.md has every table, the README's among them."""
    blocks = {page: plot.README_BLOCK.findall(read_doc(page)) for page in doc_files()}
    kinds = lambda page: {(m[1], m[2], m[3]) for m in blocks[page]}          # (root, --envs, kind)
    envs = " --envs HalfCheetah-v4 Hopper-v4 Walker2d-v4 Swimmer-v4 Ant-v5 Humanoid-v5"
    five, ten = envs + " --seeds 0-4", envs + " --seeds 0-9"        # the main experiment's five and ten seeds
    assert kinds("README.md") == {("results/runs", five, "average"), ("results/runs_wide", envs, "average"),
                                  ("results/runs", five, "headline"), ("results/runs", ten, "headline")}
    assert kinds("README.md") <= kinds("docs/results.md") and len(blocks["docs/results.md"]) >= 14
    assert {kind for _, _, kind in kinds("docs/results.md")} == {"average", "final", "tv", "trend", "headline",
                                                                  "reach", "robust"}
    assert {("results/runs", ten, kind)
            for kind in ("average", "headline", "robust", "reach")} <= kinds("docs/results.md")
    cwd = os.getcwd()
    os.chdir(HERE)                                 # the blocks name their roots relative to the repository
    try:
        for page in blocks:
            if blocks[page]:
                text = read_doc(page)
                assert plot.readme_blocks(text) == text, \
                    f"{page}'s results differ from the logs: run python plot.py --readme {page}"
    finally:
        os.chdir(cwd)


def test_shipped_results_md_files_are_what_the_readme_commands_make(tmp_path, monkeypatch, capsys):
    """results/results.md, results/results_ten_seeds.md and results/results_wide.md are, byte
    for byte, what the `python plot.py ... --table ... --md FILE` commands of README.md and
    docs/ make of the shipped logs now."""
    commands = [c for page in doc_files()
                for c in re.findall(r"^python plot\.py (\S+ --table .*--md (\S+))$", read_doc(page), re.M)]
    assert sorted(md for _, md in commands) == ["results/results.md", "results/results_ten_seeds.md",
                                                "results/results_wide.md"]
    monkeypatch.chdir(HERE)                        # the commands name their roots relative to the repository
    for line, md in commands:
        argv = shlex.split(line)
        argv[argv.index("--md") + 1] = str(tmp_path / "made.md")
        plot.main(argv)
        assert (tmp_path / "made.md").read_text() == open(md).read(), f"{md} differs: run {line}"
    capsys.readouterr()


def test_plot_readme_refills_blocks_and_leaves_the_file_whole_on_an_error(tmp_path, monkeypatch):
    """plot.py --readme refills a block from its runs; a block naming a root that is not
    there stops with the error and leaves the file as it was."""
    root = tmp_path / "runs"
    make_fake_sweep(str(root))
    readme = tmp_path / "R.md"
    readme.write_text(f"text\n<!-- plot.py {root} : final -->\nstale\n<!-- end -->\nmore\n")
    plot.main(["--readme", str(readme)])
    text = readme.read_text()
    assert "stale" not in text and "| env | GePPO |" in text and text.endswith("<!-- end -->\nmore\n")
    assert plot.readme_blocks(text) == text
    bad = text.replace(str(root), str(tmp_path / "gone"))
    readme.write_text(bad)
    with pytest.raises(SystemExit, match="is not a directory"):
        plot.main(["--readme", str(readme)])
    assert readme.read_text() == bad


def test_remade_runs_have_the_numbers_the_readme_reported_before():
    """The runs made again after their logs were lost have, per seed, the average
    return that results/results.md reported at commit 9169646 (runs are deterministic)."""
    old = subprocess.run(["git", "show", "9169646:results/results.md"], cwd=HERE, capture_output=True, text=True)
    if old.returncode:
        pytest.skip(f"no git history here ({old.stderr.strip()})")
    before, env = {}, None
    for line in old.stdout.splitlines():
        env = line[3:] if line.startswith("## ") else env
        m = re.match(r"\| (GePPO|PPO|PPO-Adapt) \|.*\| ((?:\d+: -?[\d.]+(?:, )?)+) \|", line)
        if m:
            algo = {"GePPO": "geppo", "PPO": "ppo", "PPO-Adapt": "ppo-adapt"}[m.group(1)]
            for seed, value in re.findall(r"(\d+): (-?[\d.]+)", m.group(2)):
                before[env, algo, int(seed)] = value
    s = plot.summarise(os.path.join(HERE, "results", "runs"), seeds=range(5))    # seeds 5-9 came later
    now = {(env, algo, r["seed"]): f"{a:.1f}" for (env, algo), g in s["groups"].items()
           for r, a in zip(g["runs"], g["average"])}
    common = sorted(set(before) & set(now))
    # every shipped run in a v4 id is a remade one: 4 tasks x 3 algorithms x 5 seeds
    assert {k for k in now if k[0].endswith("-v4")} == set(common) and len(common) == 60 and len(before) > 80
    assert {k: now[k] for k in common} == {k: before[k] for k in common}


# ----------------------------------------------------------------------------
# plot.py: curves, the results tables, the bootstrap interval
# ----------------------------------------------------------------------------
NAN = float("nan")


def test_binned_curve_by_hand():
    # bins of 10,000: (0, 10000] (10000, 20000] (20000, 30000] (30000, 40000]
    steps = [2048, 4096, 6144, 8192, 10000, 12288, 14336, 32768, 34816]
    values = [NAN, 10, 20, NAN, 30, 40, NAN, 50, NAN]
    # bin 0: mean(10, 20, 30) (10000 belongs to bin 0); bin 1: 40; bin 2 empty: 40 again; bin 3: 50
    np.testing.assert_allclose(plot.binned_curve(steps, values), [20, 40, 40, 50])
    np.testing.assert_allclose(plot.binned_curve(steps, values, total=20000), [20, 40])
    np.testing.assert_allclose(plot.binned_curve(steps, values, total=60000), [20, 40, 40, 50, NAN, NAN])
    np.testing.assert_allclose(plot.binned_curve(steps, values, bin_size=5000), [10, 25, 40, 40, 40, 40, 50])
    # no value yet: NaN until the first one, then forward-filled
    np.testing.assert_allclose(plot.binned_curve([5000, 15000, 25000, 45000], [NAN, NAN, 7, NAN]), [NAN, NAN, 7, 7, 7])
    assert len(plot.binned_curve([], [])) == 0


def test_smooth_is_a_trailing_mean():
    np.testing.assert_allclose(plot.smooth(np.array([1.0, 2, 3, 4]), 2), [1, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(plot.smooth(np.array([1.0, 2, 3, 4]), 10), [1, 1.5, 2, 2.5])
    np.testing.assert_allclose(plot.smooth(np.array([NAN, 2, 4]), 2), [NAN, 2, 3])


def fake_run(root, env, algo, seed, returns, minutes=1.0, total=60000, eps=0.1):
    """A run directory as geppo.py writes it: one progress row per 10,000 steps."""
    d = os.path.join(root, "nested", f"{env}__{algo}__{seed}")
    os.makedirs(d)
    json.dump({"env": env, "algo": algo, "seed": seed, "n": 10000, "total_steps": total, "eps": eps,
               "eps_ppo": 0.2}, open(os.path.join(d, "config.json"), "w"))
    with open(os.path.join(d, "progress.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=runs.COLUMNS)
        w.writeheader()
        for i, ret in enumerate(returns):
            row = dict.fromkeys(runs.COLUMNS, 0)
            row.update(steps=10000 * (i + 1), update=i + 1, return_mean="" if np.isnan(ret) else ret, eval_return="",
                       tv=0.01 * (i + 1), time=minutes * 60 * (i + 1) / len(returns))
            w.writerow(row)
    return d


def make_fake_sweep(root):
    # Hopper: GePPO averages 100 and 200 (final 112, 212); PPO 50, 150; PPO-Adapt -100, -300
    fake_run(root, "Hopper-v4", "geppo", 0, [40, 100, 100, NAN, 100, 160], minutes=2)
    fake_run(root, "Hopper-v4", "geppo", 1, [140, 200, 200, 200, 200, 260], minutes=6)
    fake_run(root, "Hopper-v4", "geppo", 2, [1000, 1000, 1000])                 # partial: 30,000 of 60,000
    fake_run(root, "Hopper-v4", "ppo", 0, [50] * 6, eps=0.2)
    fake_run(root, "Hopper-v4", "ppo", 1, [150] * 6, eps=0.2)
    fake_run(root, "Hopper-v4", "ppo-adapt", 0, [-100] * 6, eps=0.2)
    fake_run(root, "Hopper-v4", "ppo-adapt", 1, [-300] * 6, eps=0.2)
    # HalfCheetah: GePPO 10 and 30 against PPO 10 and 10: +100 %; one PPO-Adapt seed only
    fake_run(root, "HalfCheetah-v4", "geppo", 0, [10] * 6)
    fake_run(root, "HalfCheetah-v4", "geppo", 1, [30] * 6)
    fake_run(root, "HalfCheetah-v4", "ppo", 0, [10] * 6, eps=0.2)
    fake_run(root, "HalfCheetah-v4", "ppo", 1, [10] * 6, eps=0.2)
    fake_run(root, "HalfCheetah-v4", "ppo-adapt", 0, [20] * 6, eps=0.2)


def test_summarise_and_table_by_hand(tmp_path):
    make_fake_sweep(str(tmp_path))
    s = plot.summarise(str(tmp_path))
    g = s["groups"]["Hopper-v4", "geppo"]
    assert [r["seed"] for r in g["runs"]] == [0, 1]                  # the partial seed 2 is left out
    np.testing.assert_allclose(g["average"], [100, 200])           # the NaN row's bin forward-fills 100
    np.testing.assert_allclose(g["final"], [160, 260])            # the last bin: a quarter of 60,000 steps is under two
    assert g["minutes"] == pytest.approx(4.0)                       # median of 2 and 6
    assert plot.mean_se(g["average"]) == pytest.approx((150, 50))   # std ddof=1 = 70.71, / sqrt(2)
    assert s["improvement"]["Hopper-v4"] == pytest.approx({"ppo": 50.0, "ppo-adapt": 175.0})
    assert s["improvement"]["HalfCheetah-v4"] == pytest.approx({"ppo": 100.0, "ppo-adapt": 0.0})
    assert [(r["seed"], r["steps"]) for r in s["partial"]] == [(2, 30000)]

    text = plot.table(s)
    assert "| GePPO | 2 | 60,000 | 150.0 +- 50.0 | 210.0 +- 50.0 | 0: 100.0, 1: 200.0 | 4.00 |" in text
    assert "| PPO-Adapt | 1 | 60,000 | 20.0 (n=1) | 20.0 (n=1) | 0: 20.0 |" in text
    assert "GePPO over PPO: +50.0 %" in text and "GePPO over PPO-Adapt: +175.0 %" in text
    assert "Mean improvement of GePPO over PPO: +75.0 % over 2 envs" in text
    assert "Mean improvement of GePPO over PPO-Adapt: +87.5 % over 2 envs" in text
    assert "Hopper-v4 geppo seed 2: 30,000 of 60,000 steps" in text and "left out" in text

    s = plot.summarise(str(tmp_path), partial=True)                # seed 2 now counts: 1000 over its 3 bins
    np.testing.assert_allclose(s["groups"]["Hopper-v4", "geppo"]["average"], [100, 200, 1000])
    assert "30,000 - 60,000 (1 partial)" in plot.table(s)


def test_tv_edges_and_peak_end_by_hand(tmp_path):
    """The TV table's early -> late means and the return's peak and end, against numbers by hand."""
    runs = [{"curve": np.array([1.0, 5, 3, 2]), "tv": np.array([0.01, 0.03, NAN, 0.2])},
            {"curve": np.array([3.0, 7, 5, 4]), "tv": np.array([0.03, 0.05, 0.1, 0.1])}]
    # first 2 bins: seed means 0.02 and 0.04; last 2: 0.2 (the NaN bin left out) and 0.1
    assert plot.tv_edges(runs, edge=20_000) == "0.0300 -> 0.1500"
    assert plot.peak_end(runs, window=10_000) == "peak 6.0 at 0.02M; end 3.0"     # mean [2, 6, 4, 3]
    # a trailing mean over 2 bins: [1, 3, 4, 2.5] and [3, 5, 6, 4.5], mean [2, 4, 5, 3.5]
    assert plot.peak_end(runs, window=20_000) == "peak 5.0 at 0.03M; end 3.5"
    make_fake_sweep(str(tmp_path))
    text = plot.table(plot.summarise(str(tmp_path)))
    # fake runs: tv 0.01 ... 0.06 over 6 bins of 60,000 steps, so each end is a bin (a quarter of the run, in
    # whole bins) and the heading says so; GePPO's eps 0.1
    assert "| Hopper-v4 | 0.1 | 0.0500 | 0.0100 -> 0.0600 | 0.0100 -> 0.0600 | 0.0100 -> 0.0600 |" in text
    assert "## TV step per update (first and last 10,000 steps)" in text
    # GePPO: the mean [90, 150, 150, 150, 150, 210], unsmoothed (one bin); flat: the first bin
    assert "| Hopper-v4 | peak 210.0 at 0.06M; end 210.0 | peak 100.0 at 0.01M; end 100.0 |" in text


def exact_bootstrap(g, b):
    """Every equally likely bootstrap resample, enumerated: len(g)**len(g) ordered draws of GePPO's
    seeds times len(b)**len(b) of the baseline's, and the improvement of each, sorted."""
    return np.sort([round(100 * (np.mean(gs) - np.mean(bs)) / abs(np.mean(bs)), 9)
                    for gs in itertools.product(g, repeat=len(g)) for bs in itertools.product(b, repeat=len(b))])


def test_bootstrap_interval_by_enumeration():
    # every seed alike: every resample is the point itself
    assert plot.bootstrap_improvement([150.0] * 3, [100.0] * 4) == pytest.approx((50, 50))
    # 2 and 2 seeds: the lowest improvement, both GePPO draws its worst seed and both PPO draws its best,
    # has probability 1/4 x 1/4 = 6.25 % > 2.5 %, so it is the interval's lower end; the highest the upper
    assert plot.bootstrap_improvement([100, 200], [50, 150]) == pytest.approx((100 * (100 / 150 - 1), 100 * (200 / 50 - 1)))
    # 3 and 2 seeds: the 2.5 % and 97.5 % quantiles of the enumerated distribution
    g, b = [100, 200, 400], [100, 300]
    v = exact_bootstrap(g, b)
    expect = []
    for q in (0.025, 0.975):
        x = v[np.searchsorted(np.arange(1, len(v) + 1) / len(v), q)]    # the first value whose CDF reaches q
        below, upto = np.mean(v < x), np.mean(v <= x)
        # far enough from q, against the 0.16 % sampling error of a CDF near 2.5 % with 10,000 resamples,
        # that the resampled percentile lands on x
        assert below < q - 0.01 and upto > q + 0.01
        expect.append(x)
    assert plot.bootstrap_improvement(g, b) == pytest.approx(expect)
    # a negative baseline: (GePPO - base) / |base|, as the point estimate
    assert plot.bootstrap_improvement([100, 200], [-100, -300]) == pytest.approx((100 * (1 + 100 / 300), 100 * (1 + 200 / 100)))
    assert plot.bootstrap_improvement([1.0], [1.0, 2.0]) is None and plot.bootstrap_improvement([1.0, 2.0], [3.0]) is None
    # the same resampling written out: a fresh Generator(0), GePPO's draws first, then the baseline's
    # (five seeds each, as in results/: 5**5 x 5**5 resamples, so the percentiles fall between distinct values)
    g = np.array([2571.4, 2965.4, 2746.0, 2511.9, 3118.8])
    b = np.array([2735.9, 2401.3, 2545.9, 2525.1, 2428.0])
    rng = np.random.default_rng(0)
    gi, bi = rng.integers(0, 5, (10_000, 5)), rng.integers(0, 5, (10_000, 5))
    imp = [100 * (g[gi[r]].mean() - b[bi[r]].mean()) / abs(b[bi[r]].mean()) for r in range(10_000)]
    assert plot.bootstrap_improvement(g, b) == pytest.approx(tuple(np.percentile(imp, [2.5, 97.5])), rel=1e-12)
    assert plot.bootstrap_improvement(g, b) == plot.bootstrap_improvement(g, b)      # reproducible call to call


def test_bootstrap_interval_is_too_narrow_at_few_seeds_as_the_readme_says():
    """The README's warning, measured: with equal algorithms (normal per-seed returns, sd
    10 % of the mean) the 95 % percentile interval leaves 0 out in about a third of the
    comparisons at two seeds a side, a fifth at three, a tenth at five and 7 % to 8 % at ten, not 5 %."""
    rng = np.random.default_rng(0)
    for k, (low, high) in {2: (0.27, 0.37), 3: (0.16, 0.25), 5: (0.08, 0.14), 10: (0.045, 0.1)}.items():
        g, b = rng.normal(1000, 100, (2, 1000, k))
        left_out = np.mean([not lo <= 0 <= hi for lo, hi in
                            (plot.bootstrap_improvement(x, y, seed=i) for i, (x, y) in enumerate(zip(g, b)))])
        assert low < left_out < high, (k, left_out)


def test_results_tables_are_markdown_with_intervals_and_means_without_ant(tmp_path, capsys):
    root = str(tmp_path)
    make_fake_sweep(root)
    for seed, ret in enumerate([300, 500]):
        fake_run(root, "Ant-v5", "geppo", seed, [ret] * 6)
    for seed, ret in enumerate([100, 300, 200]):                 # PPO +100 %; no PPO-Adapt on Ant
        fake_run(root, "Ant-v5", "ppo", seed, [ret] * 6, eps=0.2)
    s = plot.summarise(root)
    assert s["interval"]["Hopper-v4"]["ppo"] == pytest.approx(plot.bootstrap_improvement([100, 200], [50, 150]))
    assert s["interval"]["HalfCheetah-v4"]["ppo-adapt"] is None            # one PPO-Adapt seed
    text = plot.table(s)
    lines = text.splitlines()
    assert ("| Hopper-v4 | 2 | 150.0 +- 50.0 | 100.0 +- 50.0 | -200.0 +- 100.0 | +50.0 % [-33.3, +300.0] | "
            "+175.0 % [+133.3, +300.0] |") in lines
    assert "| HalfCheetah-v4 | 2 / 2 / 1 | 20.0 +- 10.0 | 10.0 +- 0.0 | 20.0 (n=1) | +100.0 % [+0.0, +200.0] | " \
           "+0.0 % (one seed: no interval) |" in lines
    assert "| Ant-v5 | 2 / 3 / 0 | 400.0 +- 100.0 | 200.0 +- 57.7 |  | +100.0 % [+12.5, +300.0] |  |" in lines
    assert "seeds: GePPO / PPO / PPO-Adapt where they differ." in lines
    # PPO: (100 + 100 + 50) / 3 and without Ant (100 + 50) / 2; PPO-Adapt has no Ant: (0 + 175) / 2 both
    assert "| **mean over envs** | | | | | **+83.3 %** (3 envs) | **+87.5 %** (2 envs) |" in lines
    assert "| **mean over envs without Ant-v5** | | | | | **+75.0 %** (2 envs) | **+87.5 %** (2 envs) |" in lines
    assert "| Hopper-v4 | 210.0 +- 50.0 | 100.0 +- 50.0 | -200.0 +- 100.0 |" in lines       # final return: the last bin
    assert "95 % bootstrap interval over seeds [-33.3, +300.0] % (2 and 2 seeds)" in text
    columns = None                                   # each Markdown table row has its header's columns
    for line in lines:
        columns = (columns or line.count("|")) if line.startswith("|") else None
        assert columns is None or line.count("|") == columns, line
    # --envs: only those, in that order, one root; the intervals do not depend on the other envs
    md = tmp_path / "second.md"
    plot.main([root, "--table", "--no-plots", "--envs", "Hopper-v4", "Ant-v5", "--title", "Second table",
               "--md", str(md)])
    text = md.read_text()
    assert text.startswith("# Second table\n") and "HalfCheetah" not in text and f"wrote {md}" in capsys.readouterr().out
    assert text.index("| Hopper-v4 | 2 |") < text.index("| Ant-v5 |") and "+50.0 % [-33.3, +300.0]" in text
    assert "| **mean over envs without Ant-v5** | | | | | **+50.0 %** (1 env) | **+175.0 %** (1 env) |" in text
    assert not (tmp_path / "results.md").exists()
    plot.main([root, "--table", "--no-plots", "--md", str(tmp_path / "new" / "dir" / "t.md")])   # its directory made
    assert (tmp_path / "new" / "dir" / "t.md").read_text().startswith("# Results: ")
    for argv, message in (([root, "--out", str(md)], f"--out {md} is a file; give a directory"),
                          ([root, "--table", "--md", str(md / "t.md")], f"--md {md} is a file; give a directory"),
                          (["--readme", str(tmp_path / "nothing.md")], "nothing.md: no such file")):
        with pytest.raises(SystemExit):
            plot.main(argv)
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no runs of Walker2d-v4 under .*envs there: Ant-v5, HalfCheetah-v4"):
        plot.summarise(root, only=["Hopper-v4", "Walker2d-v4"])


def test_plot_window_is_in_steps_and_whole_bins(tmp_path, capsys):
    assert [plot.window_bins(w) for w in (204_800, 200_000, 29_999, 10_000, 1)] == [20, 20, 2, 1, 1]
    runs = [plot.load_run(fake_run(str(tmp_path), "Hopper-v4", "geppo", seed, np.arange(30.0) + 10 * seed,
                                   total=300_000)) for seed in (0, 1)]
    x, m, h = plot.group_curve(runs, "curve", plot.WINDOW)
    assert x[0] == 10_000 and x[-1] == 300_000
    # bin 25 (steps 250,000 to 260,000): the mean of bins 6-25 of seed 0 (15.5) and of seed 1 (25.5);
    # near the start, the bins there are (bin 3: the mean of 0-3)
    assert m[25] == pytest.approx(20.5) and m[3] == pytest.approx(6.5)
    np.testing.assert_allclose(h, 0.5 * np.std([10, 0], ddof=1) / np.sqrt(2))
    np.testing.assert_allclose(plot.group_curve(runs, "curve", 10_000)[1], np.arange(30.0) + 5)   # unsmoothed
    assert plot.group_curve(runs[:1], "curve", 10_000)[2] is None
    with pytest.raises(SystemExit):
        plot.main([str(tmp_path), "--no-plots", "--window", "10"])     # bins, as --window once took
    assert "--window is in environment steps" in capsys.readouterr().err


def test_plot_table_cli_needs_no_matplotlib(tmp_path):
    make_fake_sweep(str(tmp_path))
    code = ("import sys, plot; plot.main([sys.argv[1], '--table', '--no-plots']); "
            "assert 'matplotlib' not in sys.modules")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=HERE, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "150.0 +- 50.0" in out.stdout
    assert "150.0 +- 50.0" in (tmp_path / "results.md").read_text()
    # without matplotlib the table still works and drawing says what to install
    code = "import sys; sys.modules['matplotlib'] = None; import plot; plot.main([sys.argv[1], '--table'])"
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=HERE, capture_output=True, text=True)
    assert out.returncode == 1 and "150.0 +- 50.0" in out.stdout and "pip install matplotlib" in out.stderr


def test_plot_draws_both_figures_and_names_a_wide_policy(tmp_path, monkeypatch):
    """Each env's two figures, the return and the TV step (eq. (27)) with the targets
    eps_PPO/2 and eps_GePPO/2 as lines, each curve the group's smoothed one; a policy
    other than 64-64 named in the title."""
    figure = pytest.importorskip("matplotlib.figure", reason="drawing needs matplotlib")
    titles, drawn = [], {}
    def savefig(fig, path):
        ax = fig.axes[0]
        titles.append((os.path.basename(path), ax.get_title("left").split("\n")[0]))
        drawn[path] = [(tuple(line.get_xdata()), tuple(line.get_ydata())) for line in ax.get_lines()]
    monkeypatch.setattr(figure.Figure, "savefig", savefig)
    fake_run(str(tmp_path / "default"), "Hopper-v4", "geppo", 0, [5.0, 7.0, 6.0, 9.0, 8.0, 4.0])
    s = plot.summarise(str(tmp_path / "default"))
    plot.plot(s, str(tmp_path), window=20000)
    (g,) = s["groups"].values()
    for name, what, targets in (("return", "curve", []), ("tv", "tv", [0.1, 0.05])):
        x, m, _ = plot.group_curve(g["runs"], what, 20000)
        curve, *lines = drawn[str(tmp_path / f"Hopper-v4_{name}.png")]
        assert curve == (tuple(x), tuple(m)) and [y[0] for _, y in lines] == targets     # axhline: y twice
    assert drawn[str(tmp_path / "Hopper-v4_tv.png")][0][1][-1] == pytest.approx((0.05 + 0.06) / 2)
    fake_run(str(tmp_path / "own"), "mymodule:My/Env-v0", "geppo", 0, [1.0] * 6)     # a file name, not a path
    plot.plot(plot.summarise(str(tmp_path / "own")), str(tmp_path))
    assert str(tmp_path / "mymodule_My_Env-v0_tv.png") in drawn
    titles.clear()
    for seed in (0, 1):
        d = fake_run(str(tmp_path / "wide"), "Hopper-v4", "ppo", seed, [1.0] * 6)
        cfg = json.load(open(os.path.join(d, "config.json")))
        json.dump(dict(cfg, hidden_pi=[400, 300], hidden_v=[64, 64]), open(os.path.join(d, "config.json"), "w"))
    plot.plot(plot.summarise(str(tmp_path / "default")), str(tmp_path))
    plot.plot(plot.summarise(str(tmp_path / "wide")), str(tmp_path))
    assert titles == [("Hopper-v4_return.png", "Hopper-v4"), ("Hopper-v4_tv.png", "Hopper-v4"),
                      ("Hopper-v4_return.png", "Hopper-v4, policy 400-300"), ("Hopper-v4_tv.png", "Hopper-v4, policy 400-300")]


def test_plot_refuses_duplicate_seeds_and_mixed_settings(tmp_path):
    fake_run(tmp_path / "a", "Hopper-v4", "geppo", 0, [1.0] * 6)
    fake_run(tmp_path / "b", "Hopper-v4", "geppo", 0, [2.0] * 6)          # the same seed again
    with pytest.raises(SystemExit, match="distinct seeds .*a seed repeats"):
        plot.summarise(str(tmp_path))
    cfg = os.path.join(tmp_path, "b", "nested", "Hopper-v4__geppo__0", "config.json")
    json.dump({**json.load(open(cfg)), "seed": 1, "gamma": 0.99}, open(cfg, "w"))       # another setting, not a seed
    with pytest.raises(SystemExit, match="distinct seeds .*they differ in gamma\\)"):
        plot.summarise(str(tmp_path))
    json.dump({k: v for k, v in json.load(open(cfg)).items() if k != "gamma"} | {"env_kwargs": {}}, open(cfg, "w"))
    assert [r["seed"] for r in plot.summarise(str(tmp_path))["groups"][("Hopper-v4", "geppo")]["runs"]] == [0, 1]   # env_kwargs {} as absent
    open(cfg, "w").write('{"env": "Hopper-v4"')
    with pytest.raises(SystemExit, match="Hopper-v4__geppo__0 is not a run geppo.py wrote \\(JSONDecodeError"):
        plot.summarise(str(tmp_path))
    open(cfg, "w").write("{}")
    with pytest.raises(SystemExit, match="not a run geppo.py wrote \\(ValueError: config.json's 'env' is missing\\)"):
        plot.summarise(str(tmp_path))
    good = {"env": "Hopper-v4", "algo": "geppo", "seed": 1, "n": 10000, "total_steps": 60000, "eps": 0.1}
    for key, value in (("n", "256"), ("total_steps", None), ("seed", [1]), ("seed", True), ("eps", "x"),
                       ("eps_ppo", None), ("env", 5)):
        json.dump({**good, key: value}, open(cfg, "w"))
        with pytest.raises(SystemExit, match=f"not a run geppo.py wrote \\(ValueError: config.json's '{key}' is "):
            plot.summarise(str(tmp_path))
    json.dump(good, open(cfg, "w"))
    log = os.path.join(os.path.dirname(cfg), "progress.csv")
    text = open(log).read()
    open(log, "w").write(text + "70000,7,0")                   # a last line cut short by a crash: not logged yet
    assert plot.load_run(os.path.dirname(cfg))["steps"] == 60000
    for steps in ("nan", "1e30", "", "50000", "60000.5"):      # the last row's steps garbled, or going back
        open(log, "w").write(text + steps + text.splitlines()[-1][text.splitlines()[-1].index(","):] + "\n")
        with pytest.raises(SystemExit, match="progress.csv's steps are not increasing whole numbers"):
            plot.summarise(str(tmp_path))
    with pytest.raises(SystemExit, match="not a directory"):
        plot.summarise(str(tmp_path / "missing"))


# ----------------------------------------------------------------------------
# sweep.py: the queue, restart decisions, --index, one real sweep
# ----------------------------------------------------------------------------
def dry_run(capsys, *argv):
    assert sweep.main(["--dry-run", *argv]) == 0
    return [line for line in capsys.readouterr().out.splitlines() if line.startswith("[")]


def test_dry_run_order_is_seed_major_and_interleaved(tmp_path, capsys):
    lines = dry_run(capsys, "--envs", "Pendulum-v1", "MountainCarContinuous-v0", "--algos", "geppo", "ppo", "--seeds", "0", "1", "--root", str(tmp_path),
                    "--", "--n", "512")
    outs = [line.split("--out ")[1].split()[0] for line in lines]
    assert [os.path.basename(o) for o in outs] == [f"{e}__{a}__{s}" for s in (0, 1) for e in ("Pendulum-v1", "MountainCarContinuous-v0")
                                                    for a in ("geppo", "ppo")]
    assert all(line.endswith("--n 512") and " new: " in line for line in lines)
    assert "--env MountainCarContinuous-v0 --algo ppo --seed 1" in lines[7]
    picked = dry_run(capsys, "--envs", "Pendulum-v1", "MountainCarContinuous-v0", "--algos", "geppo", "ppo", "--seeds", "0", "1",
                     "--root", str(tmp_path), "--index", "5")
    assert len(picked) == 1 and picked[0].startswith("[5] new:") and "Pendulum-v1__ppo__1" in picked[0]
    with pytest.raises(SystemExit):
        sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0", "--index", "1", "--dry-run"])
    for extra, message in ((["--seed", "5"], "the sweep sets --env, --algo, --seed"),
                           (["--se", "5"], "unrecognized arguments: --se 5"),     # an abbreviation of --seed
                           (["--n", "x"], "argument --n: invalid int value: 'x'")):
        with pytest.raises(SystemExit):
            sweep.main(["--envs", "Pendulum-v1", "--root", str(tmp_path), "--dry-run", "--", *extra])
        assert message in capsys.readouterr().err


def test_finished_unfinished_new(tmp_path, capsys):
    def run_dir(algo, steps=None, config=True):
        d = tmp_path / f"Pendulum-v1__{algo}__0"
        d.mkdir()
        if config:      # what geppo.py writes, in part
            (d / "config.json").write_text(json.dumps({"env": "Pendulum-v1", "algo": algo, "nu": [1.0], "out": str(d),
                                                       "command": "geppo.py", "n": 512, "total_steps": 4096,
                                                       "epochs": 2, "hidden_pi": [64, 64]}))
        if steps is not None:
            np.savez(d / "checkpoint.npz", steps=steps)
        return str(d)
    done, part, died = run_dir("geppo", 4096), run_dir("ppo", 3584), run_dir("ppo-adapt")
    assert sweep.run_status(done) == ("done", 4096)
    assert sweep.run_status(part) == ("resume", 3584)               # 3584 + 512 <= 4096: room for one more batch
    assert sweep.run_status(died) == ("new", 0)                     # its own config.json, no checkpoint: afresh
    assert sweep.run_status(str(tmp_path / "nothing")) == ("new", 0)
    cfg = json.loads(open(os.path.join(died, "config.json")).read())
    for other in ({**cfg, "out": str(tmp_path / "elsewhere")}, {**cfg, "resumes": [1024]},
                  {k: v for k, v in cfg.items() if k != "command"}):   # another's, resumed, not geppo.py's
        (tmp_path / "other").mkdir(exist_ok=True)
        (tmp_path / "other" / "config.json").write_text(json.dumps(other))
        assert sweep.run_status(str(tmp_path / "other")) == ("foreign", 0)   # geppo.py would refuse it too
    shipped = tmp_path / "shipped"                                 # logged updates, no checkpoint: left alone
    shipped.mkdir()
    (shipped / "progress.csv").write_text("steps,update\n512,1\n")
    assert sweep.run_status(str(shipped)) == ("logs", 0)
    (shipped / "progress.csv").write_text("steps,update\n")          # a header of no run geppo.py would replace
    assert sweep.run_status(str(shipped)) == ("foreign", 0)
    assert sweep.run_status(done, total=8192) == ("resume", 4096)
    argv = ["--envs", "Pendulum-v1", "--algos", "geppo", "ppo", "ppo-adapt", "--seeds", "0", "--root", str(tmp_path)]
    lines = dry_run(capsys, *argv, "--", "--n", "512", "--epochs", "2")      # the settings of the runs there
    assert lines[0].startswith("[0] skip") and "finished at 4,096 steps" in lines[0]
    assert lines[1].startswith("[1] resume:") and lines[1].endswith(f"--resume {part}")
    assert lines[2].startswith("[2] new:") and f"--out {died}" in lines[2]
    lines = dry_run(capsys, *argv, "--", "--n", "512", "--total-steps=8192", "--epochs", "2")
    assert lines[0].endswith(f"--resume {done} --total-steps 8192")   # only --total-steps goes with --resume
    assert lines[2].endswith("--total-steps=8192 --epochs 2")
    with pytest.raises(SystemExit):                       # a new setting would sit beside the old one's runs
        sweep.main(["--dry-run", *argv, "--", "--n", "512", "--epochs=3"])
    assert f"{done} was started with --epochs 2, and the flags after -- make it 3" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.main(["--dry-run", *argv, "--", "--n", "512", "--epochs", "2", "--hidden", "8", "8"])
    assert "was started with --hidden-pi [64, 64], and the flags after -- make it [8, 8]" in capsys.readouterr().err
    os.remove(os.path.join(part, "config.json"))          # a checkpoint without its config.json: left alone
    assert sweep.run_status(part) == ("damaged", 0)
    assert dry_run(capsys, *argv, "--", "--n", "512", "--epochs", "2")[1] == f"[1] skip {part}: it holds a checkpoint but no config.json; " \
                                        "restore config.json, or move the directory away to run it again"
    with open(os.path.join(died, "config.json"), "w") as f:
        f.write('{"n": 512}')                                             # a config.json geppo.py did not write
    assert dry_run(capsys, *argv, "--", "--n", "512", "--epochs", "2")[2] == f"[2] skip {died}: it holds a config.json " \
        "that geppo.py did not leave there for a run of this directory that died before its first checkpoint " \
        "(written by hand, or for another directory, or resumed); move the directory away to run it again"
    fd = runs.try_lock(done)
    assert sweep.busy(done) and not sweep.busy(died)                       # a geppo.py holds done's lock
    os.close(fd)
    assert not sweep.busy(done)


def test_tiny_sweep_end_to_end_then_skips(tmp_path):
    cmd = [sys.executable, os.path.join(HERE, "sweep.py"), "--envs", "InvertedPendulum-v4", "--algos", "geppo", "ppo",
           "--seeds", "0", "--jobs", "2", "--root", str(tmp_path), "--",
           "--total-steps", "4096", "--n", "512", "--minibatches", "8", "--epochs", "2"]
    died = tmp_path / "InvertedPendulum-v4__ppo__0"              # a run that died before its first checkpoint
    died.mkdir()
    (died / "config.json").write_text(json.dumps({"env": "InvertedPendulum-v4", "algo": "ppo", "nu": [1.0],
                                                  "command": "geppo.py", "out": str(died)}))
    (died / "progress.csv").write_text("steps,update\n")
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 finished" in out.stdout
    for algo in ("geppo", "ppo"):
        d = tmp_path / f"InvertedPendulum-v4__{algo}__0"
        assert sweep.run_status(str(d)) == ("done", 4096)
        assert "logging to" in (d / "stdout.txt").read_text()
        assert plot.load_run(str(d))["finished"]
    assert "of a run that stopped before its first checkpoint; starting afresh" in (died / "stdout.txt").read_text()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.count("] skip ") == 2 and "2 skipped" in out.stdout, out.stdout


def test_a_failing_run_fails_the_sweep_and_names_its_output(tmp_path):
    """A child that exits with an error (here its env raises at step 600) is counted as
    failed, its stdout.txt named, and the sweep exits 1; the other runs go on."""
    (tmp_path / "failing.py").write_text(ENV_MODULE.replace("ENV_ID", "Fine-v0") + '\ngym.register(id="Fails-v0", '
                                         'entry_point=__name__ + ":CountEnv", kwargs={"fail_at": 600})\n')
    cmd = [sys.executable, os.path.join(HERE, "sweep.py"), "--envs", "failing:Fails-v0", "failing:Fine-v0",
           "--algos", "ppo", "--seeds", "0", "--jobs", "1", "--root", str(tmp_path / "root"), "--",
           "--total-steps", "1024", "--n", "512", "--minibatches", "8", "--epochs", "1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(tmp_path)))
    bad = tmp_path / "root" / "failing_Fails-v0__ppo__0"
    assert out.returncode == 1, out.stdout + out.stderr
    assert "1 finished" in out.stdout and "1 failed" in out.stdout and f"failed: see {bad / 'stdout.txt'}" in out.stdout
    assert "failed at environment step 600: RuntimeError: the simulation diverged" in (bad / "stdout.txt").read_text()
    assert sweep.run_status(str(tmp_path / "root" / "failing_Fine-v0__ppo__0"))[0] == "done"


def test_a_sweep_checks_every_run_setting_before_it_starts_one(tmp_path, capsys):
    """The settings of every (env, algo) are checked as geppo.py checks them, env
    included, before any run starts, and a root holds one setting: a run of the same
    (env, algo) under it, queued or not, with other settings stops the sweep."""
    root = str(tmp_path / "root")
    base = ["--envs", "Pendulum-v1", "--seeds", "0", "--root", root, "--dry-run"]
    for argv, message in (
            (["--envs", "Pendulm-v1", "--root", root], "the runs of Pendulm-v1 geppo: unknown environment 'Pendulm-v1'"),
            (base + ["--", "--weights", "uniform-2b-1"], "the runs of Pendulum-v1 ppo: --weights chooses GePPO's"),
            (base + ["--", "--gamma", "1.5"], "the runs of Pendulum-v1 geppo: --gamma"),
            (base + ["--", "--n", "512", "--total-steps", "600"], "--total-steps 600 must cover the warm-up batch"),
            (base + ["--jobs", "0"], "--jobs must be at least 1, got 0"),
            (base + ["--seeds", "-1"], "--seeds must be integers >= 0, got -1"),
            (["--envs", "Pendulum-v1", "--root", __file__], "is a file; give a directory")):
        with pytest.raises(SystemExit):
            sweep.main(argv)
        assert message in capsys.readouterr().err, argv
    assert not os.path.exists(root)
    done = os.path.join(root, "Pendulum-v1__ppo__0")
    cli.main(["--env", "Pendulum-v1", "--algo", "ppo", "--seed", "0", "--n", "256", "--minibatches", "4",
                "--epochs", "1", "--total-steps", "512", "--out", done])
    capsys.readouterr()
    with pytest.raises(SystemExit):                     # seed 1 with the defaults beside seed 0 with --n 256
        sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "1", "--root", root, "--dry-run"])
    assert f"{done} was started with --n 256, and the flags after -- make it 2048" in capsys.readouterr().err
    os.rename(os.path.join(done, "checkpoint.npz"), tmp_path / "ckpt.npz")      # its log alone counts too
    with pytest.raises(SystemExit):
        sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "1", "--root", root, "--dry-run"])
    assert f"{done} was started with --n 256" in capsys.readouterr().err
    os.rename(tmp_path / "ckpt.npz", os.path.join(done, "checkpoint.npz"))
    cfg_path = os.path.join(done, "config.json")              # an earlier version's round-off, and a key since gone
    json.dump({**json.load(open(cfg_path)), "eps": 0.2 * (1 - 1e-15), "nu": [0.9999999999999996], "old": 1},
              open(cfg_path, "w"))
    lines = dry_run(capsys, "--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0", "1", "--root", root, "--",
                    "--n", "256", "--minibatches", "4", "--epochs", "1", "--total-steps", "1024")
    assert lines[0].endswith(f"--resume {done} --total-steps 1024") and " new: " in lines[1]
    assert plot.rounded is sweep.rounded                     # one rule: the runs plot.py groups, sweep.py resumes
    json.dump({**json.load(open(cfg_path)), "eps": 0.2 * (1 - 1e-9)}, open(cfg_path, "w"))     # not round-off
    with pytest.raises(SystemExit):
        sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0", "--root", root, "--dry-run", "--",
                    "--n", "256", "--minibatches", "4", "--epochs", "1"])
    assert f"{done} was started with --eps 0.1999999998" in capsys.readouterr().err


def test_ctrl_c_makes_the_runs_checkpoint_and_stop(tmp_path):
    cmd = [sys.executable, os.path.join(HERE, "sweep.py"), "--envs", "InvertedPendulum-v4", "--algos", "geppo",
           "--seeds", "0", "--root", str(tmp_path), "--", "--total-steps", "1000000", "--n", "512",
           "--minibatches", "8"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    log = tmp_path / "InvertedPendulum-v4__geppo__0" / "stdout.txt"
    wait_for(proc, lambda: log.exists() and "\nsteps " in log.read_text(), 120, "print a progress line")
    proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=30)[0]
    assert proc.returncode == 130 and "stopped at" in out and "1 stopped early" in out, out
    status, steps = sweep.run_status(str(log.parent))
    assert status == "resume" and 512 < steps < 1_000_000
    assert "checkpoint" in log.read_text()


@pytest.mark.skipif(sweep.fcntl is None, reason="run directory locks need fcntl (POSIX)")
def test_a_sweep_leaves_a_directory_that_a_geppo_process_holds(tmp_path, capsys):
    """A geppo.py started by hand in a sweep's run directory, still in its warm-up
    (config.json, no checkpoint), holds the directory's lock: the sweep skips it and
    deletes nothing."""
    import fcntl
    d = tmp_path / "InvertedPendulum-v4__geppo__0"
    d.mkdir()
    started = json.dumps({"env": "InvertedPendulum-v4", "algo": "geppo", "nu": [1.0], "command": "geppo.py", "out": str(d)})
    (d / "config.json").write_text(started)          # what a dead run would leave too: only the lock tells them apart
    (tmp_path / "InvertedPendulum-v4__ppo__0").mkdir()
    (tmp_path / "InvertedPendulum-v4__ppo__0" / "config.json").write_text("{}")     # a foreign one, left alone too
    fd = os.open(d, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        code = sweep.main(["--envs", "InvertedPendulum-v4", "--algos", "geppo", "ppo", "--seeds", "0", "--root", str(tmp_path)])
    finally:
        os.close(fd)
    out = capsys.readouterr().out
    assert "a geppo.py process is writing to it" in out and code == 0
    assert "0 skipped as already finished, 1 left alone (their skip lines say why), 1 busy in another process" in out
    assert (tmp_path / "InvertedPendulum-v4__ppo__0" / "config.json").read_text() == "{}"
    assert (d / "config.json").read_text() == started


def test_a_run_directory_serves_one_sweep_at_a_time(tmp_path):
    d = tmp_path / "InvertedPendulum-v4__ppo__0"
    d.mkdir()
    with open(d / "sweep.lock", "w") as lock:                      # as a child of another sweep holds it
        sweep.fcntl.flock(lock, sweep.fcntl.LOCK_EX | sweep.fcntl.LOCK_NB)
        out = subprocess.run([sys.executable, os.path.join(HERE, "sweep.py"), "--envs", "InvertedPendulum-v4",
                              "--algos", "ppo", "--seeds", "0", "--root", str(tmp_path), "--", "--total-steps", "1024",
                              "--n", "512", "--minibatches", "8"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "another sweep is running it" in out.stdout and "1 busy" in out.stdout, out.stdout
    assert not (d / "config.json").exists()


# ----------------------------------------------------------------------------
# bench.py
# ----------------------------------------------------------------------------
def test_bench_quick_reports_every_ratio(tmp_path):
    subprocess.run([sys.executable, "bench.py", "--self-check"], cwd=HERE, check=True, capture_output=True)
    bad = subprocess.run([sys.executable, "bench.py", "--repeats", "2"], cwd=HERE, capture_output=True, text=True)
    assert bad.returncode == 2 and "--repeats must be odd" in bad.stderr
    out = subprocess.run([sys.executable, os.path.join(HERE, "bench.py"), "--quick", "--json", str(tmp_path / "b.json")],
                         cwd=tmp_path, check=True, capture_output=True, text=True).stdout
    for line in ("GePPO / env alone", "PPO / env alone", "GePPO, 1M steps", "PPO, 1M steps", "peak memory",
                 "V-trace, T = 4,096", "minibatch step, float32", "wide minibatch step, float32: policy 17-400-300-6",
                 "step / matmul", "the rest, us on 128, 64 rows: Adam"):
        assert line in out
    R = json.load(open(tmp_path / "b.json"))
    wide, pi, v = R["wide"]["128"], (17 * 400, 400 * 300, 300 * 6), (17 * 64, 64 * 64, 64 * 1)
    # 2 m k n per product: forward and weight gradient of every layer, input gradient of all but the first
    assert wide["flops"] == 2 * 128 * (2 * sum(pi) + sum(pi[1:]) + 2 * sum(v) + sum(v[1:]))
    assert 0 < wide["ratio"] == wide["matmul_us"] / wide["step_us"] and wide["gflops_step"] > 0
    assert R["vtrace"]["max_diff"] < 1e-10 and len(R["env"]["env_sps_runs"]) == 3     # before, between, after
    assert R["geppo"]["sps"] > 0 and R["env"]["env_sps"] > 0 and R["geppo"]["split"]["t_update"] > 0
    assert R["nets"]["losses_8_us"] > 0 and R["nets"]["losses_128_us"] > 0 and R["nets"]["n_params"] > 0
    lim = R["env"]["env_sps_runs"]              # each run against the mean of the limits beside it
    assert R["geppo"]["ratio"] == R["geppo"]["sps"] / np.mean(lim[:2]) and R["ppo"]["ratio_runs"] == [
        R["ppo"]["sps"] / np.mean(lim[1:])]


# ----------------------------------------------------------------------------
# plot.py: the seed filter, the headline's interval, samples to reach PPO's final
# return, robust statistics (IQM, probability of improvement), short runs' windows
# ----------------------------------------------------------------------------
def test_plot_seed_filter_on_the_command_line_and_in_readme_blocks(tmp_path, capsys):
    """--seeds keeps the runs of those seeds (seeds and inclusive ranges), in summarise, on the
    command line and in a README block; a block without --seeds keeps every seed."""
    assert plot.parse_seeds(["0-4"]) == [0, 1, 2, 3, 4] and plot.parse_seeds(["5-9", "0", "2", "2"]) == [0, 2, 5, 6, 7, 8, 9]
    assert plot.seeds_text([0, 1, 2, 3, 4, 7, 9, 10]) == "0-4 7 9-10" and plot.seeds_text([3]) == "3"
    for bad in ("4-0", "x", "-1", "1-"):
        with pytest.raises(SystemExit, match=f"'{bad}' is neither a seed nor a range"):
            plot.parse_seeds(["0", bad])
    root = tmp_path / "runs"
    for seed, g, b in ((0, 100, 50), (1, 200, 150), (5, 900, 100)):
        fake_run(str(root), "Hopper-v4", "geppo", seed, [g] * 6)
        fake_run(str(root), "Hopper-v4", "ppo", seed, [b] * 6, eps=0.2)
    fake_run(str(root), "Swimmer-v4", "geppo", 5, [1.0] * 6)          # seed 5 only
    s = plot.summarise(str(root), only=["Hopper-v4"], seeds=[0, 1])
    assert [r["seed"] for r in s["groups"]["Hopper-v4", "geppo"]["runs"]] == [0, 1]
    # GePPO 150 against PPO 100: +50 %, the interval of the two-seed bootstrap test above
    row = "| Hopper-v4 | 2 | 150.0 +- 50.0 | 100.0 +- 50.0 | +50.0 % [-33.3, +300.0] |"
    assert row in plot.table(s).splitlines() and "Seeds 0-1 only (--seeds)." in plot.table(s)
    assert s["improvement"]["Hopper-v4"]["ppo"] == pytest.approx(50)
    # every seed: GePPO (100 + 200 + 900) / 3 = 400 against (50 + 150 + 100) / 3 = 100: +300 %
    assert plot.summarise(str(root), only=["Hopper-v4"])["improvement"]["Hopper-v4"]["ppo"] == pytest.approx(300)
    assert "(--seeds)" not in plot.table(plot.summarise(str(root)))
    assert "Seeds 0-4 only (--seeds)." in plot.table(plot.summarise(str(root), seeds=[0, 1, 2, 3, 4]))   # as asked
    with pytest.raises(SystemExit, match=r"no runs of Swimmer-v4 \(seeds 0-4\) under"):
        plot.summarise(str(root), only=["Hopper-v4", "Swimmer-v4"], seeds=[0, 1, 2, 3, 4])
    with pytest.raises(SystemExit, match="no runs of seeds 7-9 under .* \\(seeds there: 0-1 5\\)"):
        plot.summarise(str(root), seeds=[7, 8, 9])
    md = tmp_path / "t.md"
    plot.main([str(root), "--table", "--no-plots", "--envs", "Hopper-v4", "--seeds", "0-1", "--md", str(md)])
    assert row in md.read_text().splitlines()
    readme = tmp_path / "R.md"
    readme.write_text(f"<!-- plot.py {root} --envs Hopper-v4 --seeds 0-1 : average -->\n<!-- end -->\n"
                      f"<!-- plot.py {root} --seeds 0 1 : average -->\n<!-- end -->\n"
                      f"<!-- plot.py {root} --envs Hopper-v4 : average -->\n<!-- end -->\n")
    plot.main(["--readme", str(readme)])
    assert "3 results blocks refilled" in capsys.readouterr().out
    first, second, third = readme.read_text().split("<!-- end -->")[:3]
    assert row in first.splitlines() and row in second.splitlines() and "Swimmer" not in second
    assert "| Hopper-v4 | 3 | 400.0 +- 251.7 | 100.0 +- 28.9 | +300.0 % " in third
    assert plot.readme_blocks(readme.read_text()) == readme.read_text()
    readme.write_text(f"<!-- plot.py {root} --seeds 0 --seeds 1 : average -->\n<!-- end -->\n")
    with pytest.raises(SystemExit, match="gives --seeds twice"):
        plot.main(["--readme", str(readme)])


def test_plot_short_runs_tables_windows_and_headings_follow_their_length(tmp_path):
    """A window is never more than a quarter of the run (in whole bins, at least one), and the
    headings and the text say the window used; full-length runs keep every default."""
    assert [plot.run_window(50_000, t) for t in (1_000_000, 200_000, 100_000, 60_000, 20_000, 5_000)] == \
        [50_000, 50_000, 20_000, 10_000, 10_000, 10_000]
    assert [plot.run_window(plot.WINDOW, t) for t in (1_000_000, 819_200, 200_000)] == [204_800, 204_800, 50_000]
    texts = {}
    for total in (20_000, 200_000, 1_000_000):
        root = str(tmp_path / str(total))
        for seed in (0, 1):
            fake_run(root, "Hopper-v4", "geppo", seed, np.arange(total // 10_000) + 10.0 * seed, total=total)
        s = plot.summarise(root)
        texts[total] = plot.table(s)
        assert s["windows"]["length"] == total
    short = texts[20_000]
    # two bins: the last one is the final return: seed 0's curve [0, 1], seed 1's [10, 11]
    assert "## Final return (last 10,000 steps)" in short and "| Hopper-v4 | 6.0 +- 5.0 |" in short
    assert "## TV step per update (first and last 10,000 steps)" in short
    assert "| Hopper-v4 | 0.1 | 0.0500 | 0.0100 -> 0.0200 |" in short        # tv 0.01, 0.02: one bin each end
    assert "final return: mean of the last bin (10,000 steps)" in short and "over the first and the last 10,000" in short
    assert "a trailing mean over 10,000 steps" in short and "cut to a quarter of the shortest run (20,000 steps)" in short
    assert "| Hopper-v4 | peak 6.0 at 0.02M; end 6.0 |" in short                # unsmoothed: mean [5, 6]
    mid = texts[200_000]
    # 20 bins, a quarter is 5: final return the mean of bins 15-19, (15 + ... + 19) / 5 = 17 and 27
    assert "## Final return (last 50,000 steps)" in mid and "| Hopper-v4 | 22.0 +- 5.0 |" in mid
    assert "## TV step per update (first and last 50,000 steps)" in mid and "a trailing mean over 50,000 steps" in mid
    # tv 0.01 ... 0.20: the first five bins' mean 0.03, the last five's 0.18
    assert "| Hopper-v4 | 0.1 | 0.0500 | 0.0300 -> 0.1800 |" in mid
    full = texts[1_000_000]
    assert "## Final return (last 50,000 steps)" in full and "## TV step per update (first and last 100,000 steps)" in full
    assert "a trailing mean over 204,800 steps, in whole bins" in full and "cut to a quarter" not in full
    assert "| Hopper-v4 | 0.1 | 0.0500 | 0.0550 -> 0.9550 |" in full            # ten bins each end
    # a partial run included with --partial does not shorten the windows: they follow total_steps
    fake_run(str(tmp_path / "1000000"), "Hopper-v4", "geppo", 2, np.arange(3.0), total=1_000_000)
    assert plot.summarise(str(tmp_path / "1000000"), partial=True)["windows"]["final"] == 50_000
    # a README block of the short run: the same section, its body
    readme = tmp_path / "R.md"
    readme.write_text(f"<!-- plot.py {tmp_path / '20000'} : tv -->\n<!-- end -->\n")
    plot.main(["--readme", str(readme)])
    assert "| Hopper-v4 | 0.1 | 0.0500 | 0.0100 -> 0.0200 |" in readme.read_text()


def test_plot_headline_mean_improvement_has_a_bootstrap_interval(tmp_path):
    """The mean over envs of GePPO's improvement, in average and final return, with the
    bootstrap interval of that mean (each env's and algorithm's seeds resampled independently),
    against an enumeration by hand."""
    # one env: the same draws as bootstrap_improvement, so the same interval
    g, b = [2571.4, 2965.4, 2746.0, 2511.9, 3118.8], [2735.9, 2401.3, 2545.9, 2525.1, 2428.0]
    assert plot.bootstrap_mean_improvement([(g, b)]) == plot.bootstrap_improvement(g, b)
    # two envs written out: a fresh Generator(0), draws in the order g1, b1, g2, b2
    g2, b2 = [10.0, 30.0, 20.0], [10.0, 12.0]
    rng = np.random.default_rng(0)
    draws = [np.asarray(x)[rng.integers(0, len(x), (10_000, len(x)))].mean(1) for x in (g, b, g2, b2)]
    mean = (100 * (draws[0] - draws[1]) / draws[1] + 100 * (draws[2] - draws[3]) / draws[3]) / 2
    assert plot.bootstrap_mean_improvement([(g, b), (g2, b2)]) == pytest.approx(tuple(np.percentile(mean, [2.5, 97.5])),
                                                                                rel=1e-12)
    assert plot.bootstrap_mean_improvement([(g, b), ([1.0], b2)]) is None          # one seed: no interval
    root = str(tmp_path)
    # Hopper: GePPO [100, 200] against PPO [100, 100]: +50 %, a resample +0, +50 or +100 % with chance 1/4, 1/2, 1/4;
    # Walker2d: +0 % in every resample; Ant: +200 % in every resample
    for env, gs, bs in (("Hopper-v4", (100, 200), (100, 100)), ("Walker2d-v4", (100, 100), (100, 100)),
                        ("Ant-v5", (300, 300), (100, 100))):
        for seed, (x, y) in enumerate(zip(gs, bs)):
            fake_run(root, env, "geppo", seed, [x] * 6)
            fake_run(root, env, "ppo", seed, [y] * 6, eps=0.2)
    fake_run(root, "Hopper-v4", "ppo-adapt", 0, [150] * 6, eps=0.2)               # one seed
    s = plot.summarise(root, only=["Hopper-v4", "Walker2d-v4", "Ant-v5"])
    heading, lines = plot.section(s, "headline")
    assert heading == "## Mean improvement over envs, with its 95 % interval"
    # over the three: (50 + 0 + 200) / 3; a resample's mean is 200/3, 250/3 or 100 (each at least 1/4: the ends);
    # without Ant: (50 + 0) / 2, a resample 0, 25 or 50; PPO-Adapt has Hopper only, at one seed
    assert lines[:6] == [
        "| mean over envs | GePPO vs PPO | GePPO vs PPO-Adapt |", "|---|---|---|",
        "| average return throughout training | +83.3 % [+66.7, +100.0] (3 envs) | +0.0 % (a side with one seed: "
        "no interval) (1 env) |",
        "| average return throughout training, without Ant-v5 | +25.0 % [+0.0, +50.0] (2 envs) | +0.0 % (a side with "
        "one seed: no interval) (1 env) |",
        "| final return (last 10,000 steps) | +83.3 % [+66.7, +100.0] (3 envs) | +0.0 % (a side with one seed: "
        "no interval) (1 env) |",
        "| final return (last 10,000 steps), without Ant-v5 | +25.0 % [+0.0, +50.0] (2 envs) | +0.0 % (a side with "
        "one seed: no interval) (1 env) |"]
    # the average table's mean rows are the same numbers, without the interval; table() leaves the section out
    # unless asked, and --extra asks
    assert "| **mean over envs** | | | | | **+83.3 %** (3 envs) | **+0.0 %** (1 env) |" in plot.table(s)
    assert "## Mean improvement" not in plot.table(s) and heading in plot.table(s, extra=True)
    plot.main([root, "--table", "--no-plots", "--extra", "--md", str(tmp_path / "t.md")])
    assert "| average return throughout training, without Ant-v5 | +25.0 % [+0.0, +50.0]" in (tmp_path / "t.md").read_text()
    readme = tmp_path / "R.md"
    readme.write_text(f"<!-- plot.py {root} --envs Hopper-v4 Walker2d-v4 --seeds 0-1 : headline -->\n<!-- end -->\n")
    plot.main(["--readme", str(readme)])
    assert "| average return throughout training | +25.0 % [+0.0, +50.0] (2 envs) |" in readme.read_text()
    assert "without" not in readme.read_text()                 # no Ant tabled: no row without it


def test_plot_samples_to_reach_ppo_final_return_by_hand(tmp_path):
    """PPO's final return (mean over seeds of the last 50,000 steps of a 200,000-step run), the
    first step where GePPO's seed-mean return smoothed over the same 50,000 steps reaches it,
    and the share of PPO's steps saved; not reached where it never does; the range row."""
    root, total = str(tmp_path), 200_000
    j = np.arange(20.0)                        # bins 0-19; bin j ends at step 10,000 (j + 1)
    # Hopper: PPO's final (92 + 110) / 2 = 101; GePPO's seed mean 10 (j + 1), over 5 bins 10 (j - 1) from bin 4 on
    # (5 (j + 2) before): 100 at bin 11, 110 at bin 12, step 130,000, so 1 - 130,000 / 200,000 = 35 % saved
    for seed, (g, b) in enumerate(((10 * (j + 1) - 5, 92), (10 * (j + 1) + 5, 110))):
        fake_run(root, "Hopper-v4", "geppo", seed, g, total=total)
        fake_run(root, "Hopper-v4", "ppo", seed, [b] * 20, total=total, eps=0.2)
    # Walker2d: GePPO 50 throughout against PPO's 100: not reached; Swimmer: 200 against 100, at the first bin
    for env, g, b in (("Walker2d-v4", 50, 100), ("Swimmer-v4", 200, 100)):
        for seed in (0, 1):
            fake_run(root, env, "geppo", seed, [g] * 20, total=total)
            fake_run(root, env, "ppo", seed, [b] * 20, total=total, eps=0.2)
    fake_run(root, "Ant-v5", "geppo", 0, [1.0] * 20, total=total)                 # no PPO: left out
    s = plot.summarise(root, only=["Hopper-v4", "Walker2d-v4", "Swimmer-v4", "Ant-v5"])
    assert plot.reach_step(s["groups"]["Hopper-v4", "geppo"]["runs"], 101, 50_000) == 130_000
    assert plot.reach_step(s["groups"]["Hopper-v4", "geppo"]["runs"], 100, 50_000) == 120_000    # reaching is >=
    heading, lines = plot.section(s, "reach")
    assert heading == "## Samples to reach PPO's final return (means over 50,000 steps)"
    assert lines[:6] == ["| env | PPO's final return | GePPO reaches it at | samples saved |", "|---|---|---|---|",
                         "| Hopper-v4 | 101.0 +- 9.0 | 130,000 | 35.0 % |",
                         "| Walker2d-v4 | 100.0 +- 0.0 | not reached | |",
                         "| Swimmer-v4 | 100.0 +- 0.0 | 10,000 | 95.0 % |",
                         "| **range over envs** | | | **35.0 % to 95.0 %** (2 of 3 envs reach it) |"]
    assert "1 - that step / PPO's 200,000 steps." in lines[-1]
    one = plot.summarise(root, only=["Walker2d-v4", "Swimmer-v4"])
    assert "| **range over envs** | | | **95.0 %** (1 of 2 envs reaches it) |" in plot.section(one, "reach")[1]
    assert plot.section(plot.summarise(root, only=["Ant-v5"]), "reach")[1] == ["No env has runs of GePPO and of PPO."]
    assert heading in plot.table(s, extra=True) and heading not in plot.table(s)
    # a short run's windows: 60,000 steps, the last bin, GePPO [40, 100, 100, 100, 100, 160] and [140, 200, ...]
    # unsmoothed, mean 90, 150, ...; PPO's final 100: reached at the second bin, 1 - 20,000 / 60,000 saved
    make_fake_sweep(str(tmp_path / "short"))
    heading, lines = plot.section(plot.summarise(str(tmp_path / "short")), "reach")
    assert heading.endswith("(means over 10,000 steps)") and "| Hopper-v4 | 100.0 +- 50.0 | 20,000 | 66.7 % |" in lines


def test_plot_robust_statistics_by_hand(tmp_path):
    """IQM of min-max normalised scores and the probability of improvement (Agarwal et al.,
    2021), with stratified bootstrap intervals, against numbers by hand."""
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(1)
    for n in range(1, 14):                                   # floor(n/4) cut from each end, as trim_mean
        x = rng.normal(size=(3, n))
        np.testing.assert_allclose(plot.iqm(x, 1), scipy_stats.trim_mean(x, 0.25, axis=1))
    assert plot.iqm(np.array([5.0, 0, 1, 2, 3, 4, 100, -50])) == pytest.approx(2.5)     # mean of 1, 2, 3, 4
    # pairs (1, 2), (1, 2), (2, 2), (2, 2), (3, 2), (3, 2): 0 + 0 + 1/2 + 1/2 + 1 + 1 over 6
    assert plot.improvement_probability([1.0, 2, 3], [2.0, 2]) == pytest.approx(0.5)
    root = str(tmp_path / "hand")
    # Hopper's runs span 0 to 8: GePPO (4, 8) -> (0.5, 1), PPO (0, 4) -> (0, 0.5), PPO-Adapt (2, 6) -> (0.25, 0.75);
    # Walker2d's 10 to 50: GePPO (30, 50) -> (0.5, 1), PPO (10, 10) -> (0, 0), PPO-Adapt (50, 10) -> (1, 0)
    for env, runs_of in (("Hopper-v4", {"geppo": (4, 8), "ppo": (0, 4), "ppo-adapt": (2, 6)}),
                         ("Walker2d-v4", {"geppo": (30, 50), "ppo": (10, 10), "ppo-adapt": (50, 10)})):
        for algo, values in runs_of.items():
            for seed, v in enumerate(values):
                fake_run(root, env, algo, seed, [v] * 6, eps=0.1 if algo == "geppo" else 0.2)
    s = plot.summarise(root)
    z = plot.normalised_scores(s["groups"], ["Hopper-v4", "Walker2d-v4"], ["geppo", "ppo", "ppo-adapt"])
    np.testing.assert_allclose(z["Walker2d-v4", "ppo-adapt"], [1, 0])
    np.testing.assert_allclose(z["Hopper-v4", "ppo-adapt"], [0.25, 0.75])
    heading, lines = plot.section(s, "robust")
    assert heading == "## Robust statistics: IQM and P(GePPO > X) of the min-max normalised average return"
    # IQM of 4 scores: the middle 2 of the sorted: GePPO (0.5, 1) -> 0.75; PPO (0, 0) -> 0; PPO-Adapt (0.25, 0.75) -> 0.5
    # P(GePPO > PPO): Hopper (4, 8) vs (0, 4): (1 + 1/2 + 1 + 1) / 4, Walker2d 1, mean 0.9375;
    # P(GePPO > PPO-Adapt): Hopper (4, 8) vs (2, 6): 3/4, Walker2d (30, 50) vs (50, 10): 2.5/4, mean 0.6875
    # IQM intervals by enumeration (each env's two seeds drawn again; a chance of at least 1/16 > 2.5 % at each end):
    # GePPO draws k of four 1s (the rest 0.5): k <= 1 gives 0.5 (5/16), k >= 3 gives 1; PPO: Hopper's two draws
    # of (0, 0.5), Walker2d's 0: 0 or, both 0.5 (1/4), 0.25; PPO-Adapt: lowest both 0.25 and both 0,
    # (0 + 0.25) / 2 = 0.125 (1/16), highest both 0.75 and both 1, 0.875
    rows = [line.split(" | ")[:3] + [line.split(" | ")[3].split(" [")[0]] for line in lines[2:5]]
    assert rows == [["| GePPO", "4", "0.75 [0.50, 1.00]", " |"], ["| PPO", "4", "0.00 [0.00, 0.25]", "0.94"],
                    ["| PPO-Adapt", "4", "0.50 [0.12, 0.88]", "0.69"]]
    # the intervals are the stratified bootstrap written out: a fresh Generator(0), per algorithm each env's draws
    # in turn (for P(GePPO > X): GePPO's then X's, env by env)
    def written_out(strata, statistic):
        rng = np.random.default_rng(0)
        drawn = [x[rng.integers(0, len(x), (10_000, len(x)))] for x in strata]
        return tuple(np.percentile(statistic(drawn), [2.5, 97.5]))
    g, p = [z["Hopper-v4", "geppo"], z["Walker2d-v4", "geppo"]], [z["Hopper-v4", "ppo"], z["Walker2d-v4", "ppo"]]
    lo, hi = written_out(g, lambda d: scipy_stats.trim_mean(np.concatenate(d, 1), 0.25, axis=1))
    assert f"0.75 [{lo:.2f}, {hi:.2f}]" in lines[2]
    def prob_all(d):            # per resample r: per env the pairs' mean, then the mean over the two envs
        return np.array([np.mean([np.mean([(x > y) + 0.5 * (x == y) for x in d[i][r] for y in d[i + 1][r]])
                                  for i in (0, 2)]) for r in range(10_000)])
    lo, hi = written_out([g[0], p[0], g[1], p[1]], prob_all)
    assert lines[3].endswith(f"| 0.94 [{lo:.2f}, {hi:.2f}] |")
    # stratified, not pooled: an algorithm at the bottom of one env and the top of the other resamples to the
    # same four scores (0, 0, 1, 1) every time, so its IQM and its P(GePPO > X) have no spread
    root = str(tmp_path / "strata")
    for env, (x, y) in (("Hopper-v4", (0, 10)), ("Walker2d-v4", (10, 0))):
        for seed in (0, 1):
            fake_run(root, env, "geppo", seed, [x] * 6)
            fake_run(root, env, "ppo", seed, [y] * 6, eps=0.2)
    lines = plot.section(plot.summarise(root), "robust")[1]
    assert lines[2:4] == ["| GePPO | 4 | 0.50 [0.50, 0.50] |  |", "| PPO | 4 | 0.50 [0.50, 0.50] | 0.50 [0.50, 0.50] |"]
    assert "in the 2 envs with runs of each" in lines[-1] and "of GePPO, PPO (0: its lowest run" in lines[-1]
    # a single seed in a stratum: no interval; an env without every algorithm is left out; equal runs score 1/2
    fake_run(root, "Swimmer-v4", "geppo", 0, [3.0] * 6)
    fake_run(root, "Ant-v5", "geppo", 0, [3.0] * 6)
    fake_run(root, "Ant-v5", "ppo", 0, [3.0] * 6, eps=0.2)
    s = plot.summarise(root)
    assert plot.normalised_scores(s["groups"], ["Ant-v5"], ["geppo", "ppo"])["Ant-v5", "ppo"].tolist() == [0.5]
    lines = plot.section(s, "robust")[1]
    assert lines[2] == "| GePPO | 5 | 0.50 (a single seed: no interval) |  |" and "in the 3 envs" in lines[-1]
    assert plot.section(s, "robust")[0] in plot.table(s, extra=True)


def test_plot_figures_follow_a_short_run_and_read_at_a_glance(tmp_path, monkeypatch):
    """The figures' default smoothing is cut to a quarter of a short run and the title says
    so; the x axis counts steps in k and M; the figure, its labels and the TV targets' labels
    are large enough to read."""
    assert [plot.steps_label(x) for x in (0, 500, 10_000, 12_500, 250_000, 1_000_000, 1_500_000)] == \
        ["0", "500", "10k", "12.5k", "250k", "1M", "1.5M"]
    figure = pytest.importorskip("matplotlib.figure", reason="drawing needs matplotlib")
    seen = {}
    def savefig(fig, path):
        ax = fig.axes[0]
        seen[os.path.basename(os.path.dirname(path)) + "/" + os.path.basename(path)] = dict(
            title=ax.get_title("left").split("\n")[1], y=tuple(ax.get_lines()[0].get_ydata()),
            tick=ax.xaxis.get_major_formatter()(250_000), size=tuple(fig.get_size_inches()), dpi=fig.dpi,
            notes=[(t.get_text(), t.get_fontsize(), t.xy[1]) for t in ax.texts], ylim=ax.get_ylim())
    monkeypatch.setattr(figure.Figure, "savefig", savefig)
    for total in (20_000, 1_000_000):
        root = str(tmp_path / f"r{total}")
        for seed in (0, 1):
            fake_run(root, "Hopper-v4", "geppo", seed, np.arange(total // 10_000) + 10.0 * seed, total=total)
        s = plot.summarise(root)
        plot.plot(s, str(tmp_path / f"r{total}"))
        plot.plot(s, str(tmp_path / f"w{total}"), window=30_000)          # a window asked for is kept
    runs = plot.summarise(str(tmp_path / "r20000"))["groups"]["Hopper-v4", "geppo"]["runs"]
    short, full = seen["r20000/Hopper-v4_return.png"], seen["r1000000/Hopper-v4_return.png"]
    assert short["title"] == "mean over seeds, $\\pm$1/2 SE, unsmoothed"
    assert short["y"] == tuple(plot.group_curve(runs, "curve", 10_000)[1]) == (5.0, 6.0)
    assert full["title"] == "mean over seeds, $\\pm$1/2 SE, trailing mean over 200,000 steps"
    assert seen["w20000/Hopper-v4_return.png"]["title"].endswith("trailing mean over 30,000 steps")
    assert full["tick"] == "250k" and full["size"] >= (6.4, 4.4) and full["dpi"] >= 150
    tv = seen["r1000000/Hopper-v4_tv.png"]
    assert [(text, y) for text, _, y in tv["notes"]] == [("$\\epsilon_{PPO}/2$ = 0.1", 0.1),
                                                         ("$\\epsilon_{GePPO}/2$ = 0.05", 0.05)]
    assert min(size for _, size, _ in tv["notes"]) >= 9
    lo, hi = seen["r20000/Hopper-v4_tv.png"]["ylim"]
    assert hi - 0.1 > 0.07 * (hi - lo)                  # room above the top target for its label, inside the axes


# ----------------------------------------------------------------------------
# Wrong data never trains silently: what a hostile user tries
# ----------------------------------------------------------------------------
HOSTILE = '''
import sys
import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv


class Drift(gym.Env):
    """A point pushed by its action; `alias`: the env returns its own state array, which
    it changes in place at the next step (a common way to write an env)."""
    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self, alias=False, nan_reward_after_seed=None, exit_at=None, reset_shape=None, width=2.0,
                 actions=2):
        self.alias, self.nan_seed, self.exit_at, self.reset_shape = alias, nan_reward_after_seed, exit_at, reset_shape
        self.action_space = gym.spaces.Box(-width / 2, width / 2, (actions,), np.float32)
        self.steps, self.poisoned = 0, False

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.normal(size=3)
        self.t, self.poisoned = 0, self.nan_seed is not None and seed is not None and (   # evaluations' seeds
            self.nan_seed <= seed < self.nan_seed + 1000 or 10**9 <= seed < 10**9 + 1000)
        if self.reset_shape:
            return np.zeros(self.reset_shape), {}
        return (self.state if self.alias else self.state.copy()), {}

    def step(self, action):
        self.steps, self.t = self.steps + 1, self.t + 1
        if self.steps == self.exit_at:
            sys.exit(3)
        a = np.resize(np.asarray(action, float), 2)
        self.state += 0.1 * np.array([a[0], a[1], 1.0])        # in place: an alias sees it
        reward = float("nan") if self.poisoned else float(self.state[0] - 0.1 * a @ a)
        o = self.state if self.alias else self.state.copy()
        return o, reward, False, self.t >= 50, {}


class NoisyReward(gym.Wrapper):
    """A wrapper with a random stream of its own, which no checkpoint of geppo.py saves."""
    def __init__(self, env):
        super().__init__(env)
        self.rng = np.random.default_rng(0)

    def step(self, action):
        o, r, term, trunc, info = self.env.step(action)
        return o, r + self.rng.normal(), term, trunc, info


def noisy_pendulum():
    return NoisyReward(PendulumEnv())


gym.register(id="DriftID", entry_point=__name__ + ":Drift")
gym.register(id="NoisyID", entry_point=__name__ + ":noisy_pendulum", max_episode_steps=200)
'''


@pytest.fixture
def hostile(tmp_path, monkeypatch):
    """(id of Drift, id of a Pendulum inside a stateful wrapper), as module:EnvId."""
    import gymnasium as gym
    i = next(ENV_IDS)
    module, ids = f"hostile{i}", (f"Drift{i}-v0", f"Noisy{i}-v0")
    (tmp_path / f"{module}.py").write_text(HOSTILE.replace("DriftID", ids[0]).replace("NoisyID", ids[1]))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tuple(f"{module}:{x}" for x in ids)
    for x in ids:
        gym.registry.pop(x, None)
    sys.modules.pop(module, None)


HOSTILE_RUN = ["--n", "256", "--minibatches", "8", "--epochs", "2", "--seed", "1"]


def test_an_env_returning_one_array_it_changes_trains_as_one_returning_fresh_arrays(tmp_path, hostile):
    """The stored s must be the observation the action was taken in, not the next one
    that the env wrote into the same array: the run is that of an env returning copies."""
    fresh, alias = (str(tmp_path / x) for x in ("fresh", "alias"))
    cli.main(["--env", hostile[0], *HOSTILE_RUN, "--total-steps", "1024", "--out", fresh])
    cli.main(["--env", hostile[0], "--env-kwargs", '{"alias": true}', *HOSTILE_RUN, "--total-steps", "1024",
              "--out", alias])
    assert read_log(alias) == read_log(fresh)
    a, f = load(alias), load(fresh)
    assert all(np.array_equal(a[k], f[k]) for k in ("theta", "phi", "buf_s", "buf_s2", "o"))
    assert not np.array_equal(a["buf_s"], a["buf_s2"])


def test_a_stateful_wrapper_makes_a_resume_inexact(tmp_path, hostile, capsys):
    """Saveability is judged on the whole wrapper chain: a classic-control env inside a
    wrapper with its own random stream cannot be resumed bit for bit, and says so."""
    import gymnasium as gym
    assert envs.env_state_saveable(gym.make("Pendulum-v1"))
    assert not envs.env_state_saveable(envs.make_env(hostile[1]))
    out = str(tmp_path / "noisy")
    cli.main(["--env", hostile[1], *HOSTILE_RUN, "--total-steps", "768", "--out", out])
    cfg = json.load(open(os.path.join(out, "config.json")))
    assert cfg["resume_exact"] is False and "cannot be saved" in cfg["resume_note"]


@pytest.mark.parametrize("key, value", [("gamma", 0.99), ("seed", 7), ("lr_actor", 1e-3), ("dtype", "float64"),
                                        ("env_kwargs", {"ctrl_cost_weight": 0.01}), ("epochs", 3), ("eps", 0.05),
                                        ("nu", [0.7, 0.1, 0.1, 0.1]), ("algo", "ppo")])
def test_a_resume_refuses_a_config_edited_after_the_checkpoint(tmp_path, key, value):
    """The checkpoint carries the settings it was made under; config.json edited since
    would describe a run that never happened, so a resume refuses it (naming the key),
    and accepts a new --total-steps."""
    out = run(tmp_path, "r", "--total-steps", "768")
    path = os.path.join(out, "config.json")
    good = json.load(open(path))
    json.dump({**good, key: value}, open(path, "w"))
    with pytest.raises(SystemExit, match=f"says {key} = .*but the run was made with"):
        cli.main(["--resume", out, "--total-steps", "1024"])
    json.dump(good, open(path, "w"))
    cli.main(["--resume", out, "--total-steps", "1024"])
    assert json.load(open(path))["total_steps"] == 1024


def test_an_evaluation_that_meets_a_nan_stops_with_a_message(tmp_path, hostile):
    """A NaN reward while evaluating: --evaluate and a run's --eval-every both stop, naming
    the env and the evaluation, instead of logging a return of nan."""
    kwargs = ["--env-kwargs", json.dumps({"nan_reward_after_seed": 10**6})]
    out = str(tmp_path / "e")
    with pytest.raises(FloatingPointError, match="non-finite reward in an evaluation episode"):
        cli.main(["--env", hostile[0], *kwargs, *HOSTILE_RUN, "--total-steps", "1024", "--eval-every", "512",
                  "--episodes", "1", "--out", out])
    assert "eval_return" in open(os.path.join(out, "progress.csv")).readline() and "nan" not in \
        open(os.path.join(out, "progress.csv")).read()
    with pytest.raises(FloatingPointError, match="non-finite reward in an evaluation episode"):
        cli.main(["--evaluate", out, "--episodes", "1"])


def test_an_env_that_calls_sys_exit_is_named_with_the_step_and_the_checkpoint(tmp_path, hostile):
    out = str(tmp_path / "x")
    with pytest.raises(SystemExit) as e:
        cli.main(["--env", hostile[0], "--env-kwargs", '{"exit_at": 600}', *HOSTILE_RUN, "--total-steps", "2048",
                  "--out", out])
    message = str(e.value.code)
    assert e.value.code != 3 and "failed at environment step 600" in message
    assert "sys.exit(3)" in message and f"--resume {out}" in message


def test_load_policy_refuses_what_would_give_a_wrong_action(tmp_path, count_env, hostile):
    """NaN, complex, a dict for a vector agent or entries of the wrong sizes, another
    env's checkpoint, an rng that is not a Generator: each a clear error; actions,
    mean and sampled, always inside the bounds; a dict in any key order."""
    out = run(tmp_path, "box", "--env", hostile[0], "--total-steps", "768")
    act = geppo.load_policy(out)
    for bad in (np.array([np.nan, 0, 0]), np.array([1j, 0, 0])):
        with pytest.raises(ValueError, match="no meaningful action"):
            act(bad)
    with pytest.raises(ValueError, match="a dict observation, and this agent takes a vector"):
        act({"x": np.zeros(3)})
    with pytest.raises(TypeError, match="rng must be a numpy Generator"):
        act(np.zeros(3), deterministic=False, rng=0)
    big = np.full((50, 3), 1e6) * np.random.default_rng(0).choice([-1, 1], (50, 3))
    mean, sampled = act(big), act(big, deterministic=False, rng=np.random.default_rng(1))
    for a in (mean, sampled):
        assert (a >= -1).all() and (a <= 1).all()
    assert (np.abs(sampled) == 1).any()                        # the initial std of 1 takes samples past the bounds
    d = run(tmp_path, "dict", "--env", count_env, "--env-kwargs", '{"obs": "dict"}', "--total-steps", "768")
    act = geppo.load_policy(d)
    obs = {"z": np.float64(0.3), "a": np.arange(4.0).reshape(2, 2)}
    assert np.array_equal(act(obs), act(dict(reversed(list(obs.items())))))     # the space's order, not the dict's
    with pytest.raises(ValueError, match="'a' has 3 numbers, and this agent takes 4"):
        act({"z": np.zeros(2), "a": np.zeros(3)})          # the right total, the wrong sizes
    other = run(tmp_path, "other", "--env", hostile[0], "--seed", "4", "--total-steps", "768")
    shutil.copy(os.path.join(other, "checkpoint.npz"), os.path.join(out, "checkpoint.npz"))
    cfg = json.load(open(os.path.join(out, "config.json")))
    json.dump({**cfg, "env": "Pendulum-v1"}, open(os.path.join(out, "config.json"), "w"))
    with pytest.raises(ValueError, match="was trained on .*Drift.*but config.json says Pendulum-v1"):
        geppo.load_policy(out)


def test_settings_that_cannot_be_written_or_trained_are_refused(tmp_path, hostile, capsys):
    with pytest.raises(SystemExit):
        cli.main(["--env", hostile[0], "--env-kwargs", '{"g": 1e400}', "--out", str(tmp_path / "inf")])
    assert "not JSON of finite numbers" in capsys.readouterr().err and not os.path.exists(tmp_path / "inf")
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        runs.write_config(str(tmp_path), {"g": math.inf})
    for kwargs, message in (({"actions": 0}, "a 1-D Box of at least one action"),
                            ({"width": 0.0}, "action bounds of width 0"), ({"width": 1e-30}, "width 1e-30")):
        with pytest.raises(SystemExit, match=re.escape(message)):
            cli.main(["--env", hostile[0], "--env-kwargs", json.dumps(kwargs), "--out", str(tmp_path / "bad")])
    assert not os.path.exists(tmp_path / "bad")
    assert cli.parse_args(["--total-steps", "1e6"])[1].total_steps == 10**6


@pytest.mark.parametrize("key, value", [("lr", -1.0), ("obs_count", -5.0), ("ret_var", -1.0)])
def test_a_checkpoint_edited_to_impossible_values_does_not_resume(tmp_path, key, value):
    out = run(tmp_path, "c", "--total-steps", "768")
    path = os.path.join(out, "checkpoint.npz")
    c = dict(np.load(path))
    c[key] = np.full_like(c[key], value)
    np.savez(path[:-4], **c)
    with pytest.raises(SystemExit, match=f"holds '{key}' = .*which no run reaches"):
        cli.main(["--resume", out, "--total-steps", "1024"])


def test_the_first_reset_is_checked_too(tmp_path, hostile):
    with pytest.raises(SystemExit, match=r"an observation of a reset of shape \(5,\), where its observation_space "
                                         r"has \(3,\)"):
        cli.main(["--env", hostile[0], "--env-kwargs", '{"reset_shape": [5]}', *HOSTILE_RUN, "--out",
                  str(tmp_path / "r")])


def test_a_run_writes_only_into_the_directory_it_locked(tmp_path, monkeypatch):
    """Run A's directory is renamed while it runs and run B takes the old name: A's
    later checkpoints and log go into its own (renamed) directory, never into B's."""
    a, moved = str(tmp_path / "a"), str(tmp_path / "a_moved")
    real = runs.Run.checkpoint

    def checkpoint(self, S):
        if S.steps == 512 and not os.path.exists(moved):
            os.rename(a, moved)
            os.makedirs(a)                                     # B's directory, under A's old name
            open(os.path.join(a, "b.txt"), "w").write("B")
        return real(self, S)
    monkeypatch.setattr(runs.Run, "checkpoint", checkpoint)
    run(tmp_path, "a", "--total-steps", "1280", "--checkpoint-every", "256")
    assert os.listdir(a) == ["b.txt"]
    assert int(load(moved)["steps"]) == 1280 and len(read_log(moved)) == 4


def test_wrong_advice_is_gone(tmp_path, monkeypatch, hostile):
    """An unreadable checkpoint is not called corrupt (deleting it would lose a whole
    run); a run in its warm-up is not called dead; a relative --out given again from
    another directory is the same directory."""
    out = run(tmp_path, "w", "--total-steps", "768")
    real = np.load
    monkeypatch.setattr(np, "load", lambda *a, **k: (_ for _ in ()).throw(PermissionError(13, "Permission denied")))
    with pytest.raises(SystemExit) as e:
        cli.main(["--resume", out, "--total-steps", "1024"])
    assert "cannot read the checkpoint" in str(e.value.code) and "delete" not in str(e.value.code)
    monkeypatch.setattr(np, "load", real)
    warm = tmp_path / "warm"
    warm.mkdir()
    shutil.copy(os.path.join(out, "config.json"), warm / "config.json")
    fd = runs.try_lock(str(warm))                              # a live run, before its first checkpoint
    try:
        with pytest.raises(SystemExit):
            cli.main(["--evaluate", str(warm)])
    finally:
        os.close(fd)
    sub = tmp_path / "sub"
    sub.mkdir()
    monkeypatch.chdir(sub)
    with pytest.raises(SystemExit):                            # dies in its warm-up, config.json alone
        cli.main(["--env", hostile[0], "--env-kwargs", '{"exit_at": 100}', *HOSTILE_RUN, "--out", "rel"])
    assert os.listdir(sub / "rel") == ["config.json"]
    monkeypatch.chdir(tmp_path)
    cli.main(["--env", hostile[0], *HOSTILE_RUN, "--total-steps", "512", "--out", os.path.join("sub", "rel")])
    assert runs.died_before_checkpoint(str(sub / "rel")) is False and os.path.exists(sub / "rel" / "checkpoint.npz")


def test_wrong_advice_warm_up_message(tmp_path, capsys):
    out = run(tmp_path, "w", "--total-steps", "768")
    warm = tmp_path / "warm"
    warm.mkdir()
    shutil.copy(os.path.join(out, "config.json"), warm / "config.json")
    fd = runs.try_lock(str(warm))
    try:
        with pytest.raises(SystemExit):
            cli.main(["--evaluate", str(warm)])
    finally:
        os.close(fd)
    assert "has no checkpoint yet: a geppo.py process is running that run" in capsys.readouterr().err


def test_plot_speaks_of_runs_without_a_finished_episode_and_of_a_bad_md_path(tmp_path, capsys):
    out = run(tmp_path / "root", "x", "--total-steps", "768")
    rows = list(csv.DictReader(open(os.path.join(out, "progress.csv"))))
    with open(os.path.join(out, "progress.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows([{**r, "return_mean": ""} for r in rows])
    with pytest.raises(SystemExit):
        plot.main([str(tmp_path / "root"), "--table", "--no-plots", "--partial"])
    assert "logs no finished episode" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plot.main([str(tmp_path / "root"), "--table", "--no-plots", "--md", str(tmp_path)])
    assert "is a directory; give the Markdown file" in capsys.readouterr().err


def test_every_row_is_in_one_minibatch_an_epoch_when_the_count_does_not_divide_it(tmp_path, monkeypatch):
    calls = record(monkeypatch, nets, "value_loss")
    run(tmp_path, "mb", "--n", "250", "--minibatches", "8", "--total-steps", "500")
    first = [c["in"]["s"] for c in calls[:16]]                # the one update: 2 epochs x 8 minibatches
    for epoch in (first[:8], first[8:]):
        rows = np.concatenate(epoch)
        assert len(rows) == 250 and len(np.unique(rows, axis=0)) == 250
        assert {len(x) for x in epoch} == {31, 32}


def test_the_update_stops_when_only_the_value_parameters_go_non_finite(tmp_path, monkeypatch):
    real, count = nets.adam_step, [0]

    def adam_step(params, grad, opt, rates):
        real(params, grad, opt, rates)
        count[0] += 1
        if count[0] == 16:                                     # the update's last step: the losses stay finite
            params[-1] = np.nan
    monkeypatch.setattr(nets, "adam_step", adam_step)
    with pytest.raises(FloatingPointError, match=r"update 1 \(step 512\): the value parameters became non-finite"):
        run(tmp_path, "v", "--total-steps", "768")


def test_an_inexact_resume_cuts_the_episode_as_a_truncation(tmp_path, count_env, monkeypatch):
    """The episode a resume of an unsaveable env cuts ends like a time limit (V-trace
    bootstraps it from the stored next observation), not like a termination."""
    out = run(tmp_path, "cut", "--env", count_env, "--total-steps", "768")
    calls = record(monkeypatch, vtrace, "vtrace")
    cli.main(["--resume", out, "--total-steps", "1024"])
    v = calls[0]["in"]
    cut = 2 * 256 - 1                                          # the last step before the resume, in the buffer
    assert v["ends"][cut] and not v["terminated"][cut] and not v["terminated"].any()


def test_an_evaluation_is_due_whenever_a_multiple_of_eval_every_is_crossed(tmp_path):
    out = run(tmp_path, "ev", "--total-steps", "2048", "--eval-every", "300", "--episodes", "1")
    rows = read_log(out)
    due = [int(r["steps"]) for r in rows if r["eval_return"] != ""]
    assert due == [s for s in range(512, 2049, 256) if s // 300 > (s - 256) // 300] == [512, 768, 1024, 1280, 1536,
                                                                                          2048]


def test_the_sweeps_settings_check_sees_seeds_of_two_digits(tmp_path, capsys):
    root = tmp_path / "root"
    out = run(tmp_path, "seed12", "--total-steps", "768", "--gamma", "0.99")
    (root).mkdir()
    shutil.copytree(out, root / "Hopper-v4__geppo__12")
    os.remove(root / "Hopper-v4__geppo__12" / "checkpoint.npz")
    with pytest.raises(SystemExit):
        sweep.main(["--envs", "Hopper-v4", "--algos", "geppo", "--seeds", "0", "--root", str(root), "--dry-run"])
    assert "Hopper-v4__geppo__12 was started with --" in capsys.readouterr().err


# Reproduction: a shipped run made again, under its packages and BLAS kernel
# ----------------------------------------------------------------------------
LOCK_FILE = os.path.join(HERE, "requirements-lock.txt")
REPRO_UPDATES = 4                              # the rows compared: a few updates, seconds of training
CHEAP_ENVS = ("Hopper-v4", "HalfCheetah-v4")   # the cheapest simulators of the shipped runs
THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def locked_versions(path=LOCK_FILE):
    """{name: version} of the lock file's `name==version` lines."""
    pins = {}
    for line in open(path):
        line = line.split("#")[0].strip()
        if line:
            name, sep, ver = line.partition("==")
            assert sep and ver, f"{path}: {line!r} is not name==version"
            pins[name.strip()] = ver.strip()
    return pins


def installed_version(name):
    from importlib.metadata import version, PackageNotFoundError
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def shipped_runs_with_a_kernel(root=HERE):
    """(run directory, config, its first REPRO_UPDATES rows) of every shipped run under
    results/runs* whose config.json records the BLAS kernels it ran on (runs since
    6e3feef do), made by committed code, and not resumed within those rows (a resume
    may have run under other packages)."""
    for path in sorted(Path(root, "results").glob("runs*/*/config.json")):
        cfg = json.load(open(path))
        if not cfg.get("blas") or (cfg.get("code") or {}).get("modified") != []:
            continue
        rows = read_log(str(path.parent), drop_time=False)[:REPRO_UPDATES]
        if len(rows) == REPRO_UPDATES and all(r["steps"] >= int(rows[-1]["steps"]) for r in cfg.get("resumes", [])):
            yield path.parent, cfg, rows


def without_flag(argv, flag):
    """argv less `flag VALUE` and `flag=VALUE`."""
    out, skip = [], False
    for word in argv:
        if skip:
            skip = False
        elif word == flag:
            skip = True
        elif not word.startswith(flag + "="):
            out.append(word)
    return out


def test_without_flag_drops_both_spellings():
    assert without_flag(["--env", "Hopper-v4", "--out", "a", "--seed", "5", "--out=b"], "--out") == [
        "--env", "Hopper-v4", "--seed", "5"]


def test_a_shipped_run_is_reproduced_row_for_row(tmp_path):
    """Under the packages of requirements-lock.txt and the OpenBLAS kernel a shipped run
    records, its command (with another --out, and --total-steps for REPRO_UPDATES
    updates) gives its first rows of progress.csv again, every column but the timings:
    a seed is a run, and the current code still makes the shipped logs. Elsewhere the
    test is skipped, saying what differs: other versions or another kernel give another
    trajectory from the same seed (another sample of the same algorithm)."""
    differ = [f"{name} {installed_version(name) or 'not'} installed, {ver} locked"
              for name, ver in locked_versions().items() if installed_version(name) != ver]
    if differ:
        pytest.skip("the installed packages are not requirements-lock.txt's (pip install -r requirements-lock.txt "
                    "to run this test): " + "; ".join(differ))
    candidates = list(shipped_runs_with_a_kernel())
    if not candidates:
        pytest.skip("no shipped run under results/runs* records its BLAS kernel yet (config.json's 'blas')")
    versions, kernels = runs.package_versions(), runs.blas_kernels()

    def differences(cfg):
        return ([f"{name}: {versions.get(name)} here, {ver} in the run" for name, ver in cfg["versions"].items()
                 if versions.get(name) != ver] +
                [f"{lib}'s OpenBLAS kernel: {kernels.get(lib)} here, {kernel} in the run"
                 for lib, kernel in cfg["blas"].items() if kernels.get(lib) != kernel])

    cost = lambda c: (c[1]["env"] not in CHEAP_ENVS, float(c[2][-1]["time"]))    # its own seconds for those rows
    matching = [c for c in candidates if not differences(c[1])]
    if not matching:
        d, cfg, _ = min(candidates, key=cost)
        pytest.skip(f"no shipped run was made under this machine's versions and BLAS kernels: {d.parent.name}/{d.name} "
                    f"differs in {'; '.join(differences(cfg))}" +
                    (f" (and {len(candidates) - 1} other runs that record a kernel differ too)"
                     if len(candidates) > 1 else ""))
    d, cfg, shipped = min(matching, key=cost)
    argv = shlex.split(cfg["command"])                       # python geppo.py --env ... --out ...
    argv = argv[next(i for i, w in enumerate(argv) if os.path.basename(w) == "geppo.py") + 1:]
    out = tmp_path / "again"
    cmd = [sys.executable, "geppo.py", *without_flag(without_flag(argv, "--out"), "--total-steps"),
           "--out", str(out), "--total-steps", shipped[-1]["steps"]]
    proc = subprocess.run(cmd, cwd=HERE, capture_output=True, text=True, timeout=900,
                          env={**os.environ, **dict.fromkeys(THREADS, "1")})     # one thread, as sweep.py runs them
    assert proc.returncode == 0, f"{shlex.join(cmd)} failed:\n{proc.stderr[-3000:]}"
    made = json.load(open(out / "config.json"))
    assert (made["versions"], made["blas"]) == (cfg["versions"], cfg["blas"]), "the run's process saw other ones"
    again = read_log(str(out))
    shipped = [{k: v for k, v in r.items() if k not in runs.TIME_COLUMNS} for r in shipped]
    settings = lambda c: {k: v for k, v in c.items() if k not in runs.NOT_SETTINGS and k != "total_steps"}
    changed = sorted(k for k in settings(cfg).keys() | settings(made).keys() if cfg.get(k) != made.get(k))
    where = f"{d.parent.name}/{d.name} (made at {cfg['code']['commit'][:7]})" + (
        f"; settings now other than the run's: {changed}" if changed else "")
    assert [list(r) for r in again] == [list(r) for r in shipped], f"{where}: other columns"
    for i, (a, s) in enumerate(zip(again, shipped)):
        diff = {k: (s[k], a[k]) for k in s if a[k] != s[k]}
        assert not diff, f"{where}: row {i + 1} (steps {s['steps']}) differs, {{column: (shipped, now)}}: {diff}"
    assert len(again) == len(shipped) == REPRO_UPDATES


# ----------------------------------------------------------------------------
# pyproject.toml: the wheel of the flat modules
# ----------------------------------------------------------------------------
def test_the_wheel_holds_every_module_and_requirements_txt(tmp_path):
    """pip wheel . (setuptools, no network) makes a wheel that holds every module of the
    repository, each .py here but the tests, and nothing else besides its metadata; it
    requires what requirements.txt does, with the same lower bounds."""
    from importlib.util import find_spec
    if find_spec("setuptools") is None:
        pytest.skip("setuptools is not installed: pip install 'setuptools>=70.1' to build the wheel without a network")
    if find_spec("setuptools.command.bdist_wheel") is None and find_spec("wheel") is None:
        pytest.skip("this setuptools makes no wheel without the wheel package: pip install 'setuptools>=70.1' "
                    "(or wheel) to build it without a network")
    src = tmp_path / "src"                      # a copy: a build leaves build/ and *.egg-info/ beside the sources
    src.mkdir()
    for f in os.listdir(HERE):
        if os.path.isfile(os.path.join(HERE, f)) and not f.startswith("."):
            shutil.copy(os.path.join(HERE, f), src)
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                           "-w", str(tmp_path / "dist"), str(src)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    import zipfile
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tracked = subprocess.run(["git", "-C", HERE, "ls-files", "*.py"], capture_output=True, text=True)
    files = tracked.stdout.split() if tracked.returncode == 0 and tracked.stdout.strip() else os.listdir(HERE)
    modules = {f for f in files if f.endswith(".py") and "/" not in f and not f.startswith("test_")}  # a user's own
    assert {"geppo.py", "nets.py", "vtrace.py", "weights.py", "runs.py", "cli.py", "agent.py"} <= modules  # aside
    assert {n for n in names if ".dist-info/" not in n} == modules
    (meta,) = [n for n in names if n.endswith(".dist-info/METADATA")]
    requires = [line.split(":", 1)[1].replace(" ", "") for line in zipfile.ZipFile(wheel).read(meta).decode().splitlines()
                if line.startswith("Requires-Dist:")]
    wanted = [line.split("#")[0].strip().replace(" ", "") for line in open(os.path.join(HERE, "requirements.txt"))]
    assert sorted(r for r in requires if "extra==" not in r) == sorted(w for w in wanted if w)
    assert 'matplotlib;extra=="plot"' in requires


def test_a_video_of_frames_of_changing_sizes_is_refused_with_a_message(tmp_path, count_env):
    pytest.importorskip("imageio.v3", reason="--video needs imageio (pip install imageio)")
    out = run(tmp_path, "grow", "--env", count_env, "--env-kwargs", '{"length": 20, "growing": true}',
              "--total-steps", "768")
    with pytest.raises(SystemExit, match="render\\(\\) gave frames of 3 sizes"):
        cli.main(["--evaluate", out, "--episodes", "1", "--video", str(tmp_path / "g.gif")])
    assert not os.path.exists(tmp_path / "g.gif")


def test_a_renderer_that_fails_half_made_says_its_error_alone(monkeypatch):
    """A renderer whose constructor fails leaves an object whose __del__ fails too
    (Gymnasium's OffScreenViewer without OSMesa): only the message is shown."""
    class HalfMade:
        def __init__(self):
            raise RuntimeError("no OpenGL context")

        def __del__(self):
            self.context.free()                               # never set: AttributeError, "Exception ignored"

    class Unrendered(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(2), {}

        def render(self):
            return HalfMade()
    ignored = []                                              # what Python would print as "Exception ignored in"
    monkeypatch.setattr(sys, "unraisablehook", ignored.append)
    with pytest.raises(SystemExit, match="could not render Unrendered .*RuntimeError: no OpenGL context"):
        envs.check_renders(Unrendered(), "Unrendered", "python geppo.py ...")
    import gc
    gc.collect()
    assert ignored == [] and sys.unraisablehook == ignored.append


def test_ppo_resumes_an_env_whose_position_cannot_be_saved(tmp_path, count_env):
    """M = 1 keeps no batch across updates: the inexact resume has no stored step to cut."""
    out = run(tmp_path, "ppo", "--env", count_env, "--algo", "ppo", "--n", "256", "--total-steps", "512")
    cli.main(["--resume", out, "--total-steps", "768"])
    assert int(load(out)["steps"]) == 768 and json.load(open(os.path.join(out, "config.json")))["inexact_resumes"]


@pytest.mark.parametrize("kwargs, message", [
    ({"ragged": True}, "ValueError: setting an array element with a sequence"),
    ({"complex": True}, "an observation of dtype complex128, where its observation_space has real numbers"),
    ({"huge_reward": True}, "TypeError: a reward of type int and shape ()"),
])
def test_an_env_returning_what_cannot_be_a_number_is_named(tmp_path, kwargs, message, monkeypatch):
    class Odd(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(2), {}

        def step(self, action):
            o = [1.0, [2, 3]] if kwargs.get("ragged") else np.array([1j, 0]) if kwargs.get("complex") else np.zeros(2)
            return o, 10**400 if kwargs.get("huge_reward") else 0.0, False, False, {}
    env = envs.CheckedEnv(Odd(), "Odd-v0")
    env.reset(seed=0)
    with pytest.raises(SystemExit, match=re.escape(message)):
        env.step(np.zeros(1))


def test_a_sweeps_lock_is_held_while_its_run_is_alive_even_when_the_sweep_is_gone(tmp_path):
    """Each run's sweep.lock passes to its geppo.py child: a sweep killed with kill -9
    leaves the lock held for as long as the run goes on, so a second sweep cannot start
    beside it, and free once the run has ended."""
    import fcntl
    root = tmp_path / "root"
    sweep_proc = subprocess.Popen([sys.executable, os.path.join(HERE, "sweep.py"), "--envs", "Hopper-v4", "--algos",
                                   "geppo", "--seeds", "0", "--root", str(root), "--jobs", "1", "--", "--n", "256",
                                   "--minibatches", "8", "--epochs", "2", "--total-steps", "2560"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    d = root / "Hopper-v4__geppo__0"
    deadline = time.time() + 120
    while not (d / "config.json").exists() and time.time() < deadline:
        time.sleep(0.05)
    assert (d / "sweep.lock").exists(), "the sweep did not start its run"
    sweep_proc.kill()
    sweep_proc.wait()

    def free():
        with open(d / "sweep.lock") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True
            except OSError:
                return False
    assert not free()                                          # the sweep is gone, its run is not
    while not free() and time.time() < deadline + 120:
        time.sleep(0.1)
    assert free() and int(load(str(d))["steps"]) == 2560          # freed when the run had finished


def test_outputs_that_cannot_be_written_are_refused_with_a_message(tmp_path, capsys):
    """--video into a directory, plot.py --md where no file can be made: a usage error
    naming the path, before or instead of a traceback."""
    out = run(tmp_path, "o", "--total-steps", "768")
    with pytest.raises(SystemExit):
        cli.main(["--evaluate", out, "--episodes", "1", "--video", str(tmp_path)])
    assert "is a directory; give a file name ending in .gif" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plot.main([str(tmp_path), "--table", "--no-plots", "--partial", "--md", "/proc/no/such.md"])
    assert "cannot write /proc/no/such.md" in capsys.readouterr().err
