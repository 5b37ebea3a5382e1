"""The core's tests, a section per module: every derivative against finite
differences first (the networks' and the clipped objective's), then nets.py
beyond its gradients, V-trace against a literal reading of eqs. (41)-(42) and a
plain loop, the weights against Theorems 2-5's closed forms, and the algorithm:
the objective against PPO's and a per-sample loop, the bound terms, what `learn`
passes between the pieces, and whole runs by a fixed seed (the same numbers
twice, an agent that learns). The gradient checks alone, with their errors:

    python -m pytest test_geppo.py -m gradients -s -q
"""
import inspect
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import geppo            # first: it keeps BLAS to one thread, which numpy reads as it loads
import gymnasium as gym
import numpy as np
import pytest
import scipy.optimize

import nets
import vtrace
import weights
from geppo_lab import agent, cli, envs, runs

from geppo_lab.tests.helpers import record, run, read_log, load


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


SIZES = [5, 7, 6, 3]     # a small net keeps the check fast and still has two hidden layers


def small_policy(seed=0):
    rng = np.random.default_rng(seed)
    theta = nets.policy_init(SIZES, np.array([0.5, 1.0, 2.0]), rng)
    theta[:-3] += 0.3 * rng.standard_normal(theta.size - 3)   # move off the 0.01-gain init
    *p, log_std = nets.views(theta, nets.policy_shapes(SIZES))
    s = rng.standard_normal((9, SIZES[0]))
    a = rng.standard_normal((9, SIZES[-1]))
    return theta, p, log_std, s, a, rng


# ====================================================================================================
# nets.py and the objective: every derivative against finite differences (-m gradients)
# ====================================================================================================
@pytest.mark.gradients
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


@pytest.mark.gradients
def test_policy_logp_gradients_match_finite_differences():
    err, err_log_std = policy_grad_error()
    print(f"gaussian log pi: max rel error theta {err:.2e}, log std {err_log_std:.2e}")
    assert err < 1e-6 and err_log_std < 1e-6


@pytest.mark.gradients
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


@pytest.mark.gradients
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


@pytest.mark.gradients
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


# ====================================================================================================
# nets.py beyond its gradients: the Gaussian's density, the initial std, the orthogonal init, the
# flat vector's views, Adam against hand-worked steps, the gradient clip, the running statistics
# ====================================================================================================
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
    with pytest.raises(AssertionError, match="do not cover params"):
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
    row = nets.normalizer(st)            # the rollout's, one row at a time: the bits of the formula on the batch
    np.testing.assert_array_equal(np.array([row(xi) for xi in x]),
                                  np.minimum(np.maximum((x - st["mean"]) / np.sqrt(st["var"] + 1e-8), -10), 10))
    r = nets.stats_init()                                            # scalar stats: reward scale
    nets.stats_update(r, np.array([1.0, 3.0]))
    assert np.isclose(nets.scale(r, np.array(2.0)), 2.0 / np.sqrt(1.0 + 1e-8))  # divides, no centring
    np.testing.assert_array_equal(nets.scale(r, np.array([-50.0, 50.0])), [-10.0, 10.0])   # clipped to +-10


# ====================================================================================================
# vtrace.py: V-trace against a literal reading of eqs. (41)-(42) and a plain backward loop, GAE and
# TD(lambda) as its on-policy case, and how it ends pieces
# ====================================================================================================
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


# ====================================================================================================
# weights.py: the policy weights against Theorems 2-5's closed forms and KKT conditions, Lemma 4's
# clip, pruning, and its command line
# ====================================================================================================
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
    (lambda: weights.effective_sample_size([0.5, 0.4]), r"sum nu_i = 1"),      # short of 1 as past it
    (lambda: weights.clip_epsilon(0.2, [0.5, 0.4]), r"sum nu_i = 1"),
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


@pytest.mark.parametrize("B", range(2, 11))
def test_uncapped_M_is_the_span_of_the_optimum_over_many_ages(B):
    """uncapped_M: the ages Theorems 4 and 5's optima span when M_max is large (3B - 2 for
    Theorem 5), read off the KKT closed forms above over 3B + 8 ages, and the smallest
    M_max whose SLSQP optimum is that of a larger one."""
    wide = 3 * B + 8
    for scheme, closed_form, tol in (("optimal-ess", truncated_linear_ess, 1e-8),
                                     ("optimal-tv", truncated_linear_tv, 1e-6)):
        need = weights.uncapped_M(scheme, B)
        assert np.count_nonzero(closed_form(B, wide) > 1e-12) == need
        objective = scheme[len("optimal-"):]
        at_need, wider = (padded(weights.optimal_weights(B, M_max, objective, prune=0), need + 3)
                          for M_max in (need, need + 3))
        np.testing.assert_allclose(at_need, wider, rtol=0, atol=tol)
        assert at_need[need - 1] > 1e-6                             # the last of the ages is used
    assert weights.uncapped_M("optimal-ess", B) == 3 * B - 2
    assert weights.uncapped_M("uniform-m-b", B) == B and weights.uncapped_M("uniform-2b-1", B) == 2 * B - 1


def test_the_cap_does_not_bind_at_table2s_B():
    for scheme in weights.SCHEMES:
        assert weights.cap_note(scheme, 2) is None                   # the defaults: M_max 10, prune 0.01
    assert weights.uncapped_M("optimal-ess", 2) == 4 and weights.uncapped_M("optimal-tv", 2) == 3
    assert weights.cap_note("uniform-2b-1", 8, 3) is None            # Theorems 2 and 3 do not read M_max


def test_the_cap_binds_theorem5_at_B5_and_the_note_names_its_optimum():
    """B = 5 with M_max 10: Theorem 5's optimum needs M = 3B - 2 = 13 ages; the note says so,
    with an ESS larger than the capped weights' (the one a run would use)."""
    note = weights.cap_note("optimal-ess", 5, 10)
    assert note.startswith("M_max 10 binds: Theorem 5's optimum has M = 13 ") and note.endswith("raise --M-max to 13")
    best, capped = (float(x) for x in re.search(r"ESS ([\d.]+) n, against ([\d.]+) n at M = 10;", note).groups())
    assert best > capped
    ess = lambda M_max: weights.effective_sample_size(weights.policy_weights("optimal-ess", 5, M_max))
    assert best == pytest.approx(ess(13), abs=0.05) and capped == pytest.approx(ess(10), abs=0.005)
    assert weights.cap_note("optimal-ess", 5, 13) is None and weights.cap_note("optimal-tv", 5, 10) is None


def test_the_cap_binds_theorem4_at_B8_and_pruning_shows_in_the_note():
    """Theorem 4 at B = 8 needs 11 ages, which M_max 10 cuts; its TV factor (eq. (37), what it
    maximises) is then larger than the capped one. Theorem 5 at B = 8, M_max 15 spans 22
    ages, of which pruning keeps 20."""
    note = weights.cap_note("optimal-tv", 8, 10)
    assert note.startswith("M_max 10 binds: Theorem 4's optimum") and note.endswith("raise --M-max to 11")
    found = re.search(r"TV factor ([\d.]+) and ESS [\d.]+ n, against ([\d.]+) and", note)
    best, capped = (float(x) for x in found.groups())
    assert best > capped
    note = weights.cap_note("optimal-ess", 8, 15)
    assert "has M = 20 (22 before pruning)" in note and note.endswith("raise --M-max to 22")
    with pytest.raises(ValueError, match=r"M_max >= 2B-1 = 15"):
        weights.cap_note("optimal-ess", 8, 10)                     # as policy_weights: below Theorem 5's minimum


def test_weights_cli_says_when_the_cap_binds(capsys):
    assert weights.main(["--B", "5"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1] == weights.cap_note("optimal-ess", 5) and len(lines) == 7      # the table's 6, then the note
    assert weights.main(["--B", "2"]) == 0
    assert "binds" not in capsys.readouterr().out


# ====================================================================================================
# geppo.py: the objective against PPO's and a per-sample loop, the bound terms, what learn passes
# between the pieces, whole runs by a fixed seed
# ====================================================================================================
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
    is the running discounted sum G_t = r_t + gamma G_{t-1}, from 0 at each episode start."""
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
           for x in ("s", "s2", "a", "logp", "rew", "G", "term", "done")}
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
    np.testing.assert_array_equal(rec["G"], ret)
    # batch j acted with the policy and statistics saved at the end of iteration j - 1 (the warm-up: initial ones)
    for j in range(5):
        rows = slice(j * n, (j + 1) * n)
        stats = (ckpts[j - 1]["obs_stats_mean"], ckpts[j - 1]["obs_stats_var"]) if j else (np.zeros(3), np.ones(3))
        np.testing.assert_allclose(rec["logp"][rows], logp_under(ckpts[max(j - 1, 0)]["theta"], *stats,
                                                                 rec["s"][rows], rec["a"][rows]), rtol=1e-10)


class EndlessPoint(PushedPoint):
    """PushedPoint that never terminates: under a long TimeLimit an episode outlasts a batch."""
    def step(self, action):
        o, reward, _, trunc, info = super().step(action)
        return o, reward, False, trunc, info


@pytest.mark.parametrize("reset", [True, False])
def test_reset_every_batch_starts_each_batch_anew_and_cuts_its_last_step(tmp_path, monkeypatch, reset):
    """--reset-every-batch, the authors' protocol: every batch starts from env.reset()
    (its first s is a reset's observation), its last step is cut as a time limit cuts
    (done, not term, so V-trace bootstraps from V(s2), the observation the env returned,
    and the piece ends at every batch's end, old batches included), and the cut episode
    never counts: with episodes of 1,000 steps and batches of 256, none ends. Off, the
    episodes run on across batches, and one of 1,000 steps ends."""
    envs = []

    def make_env(env_id, *args, **kwargs):
        envs.append(StepLog(gym.wrappers.TimeLimit(EndlessPoint(), max_episode_steps=1000)))
        return envs[-1]
    monkeypatch.setattr(runs, "make_env", make_env)
    saved, vt = record(monkeypatch, runs, "save_checkpoint"), record(monkeypatch, vtrace, "vtrace")
    out = run(tmp_path, "reset", "--env", "Point-v0", "--total-steps", "1280", "--dtype", "float64",
              "--checkpoint-every", "256", *(["--reset-every-batch"] if reset else []))
    cfg, log, n = json.load(open(os.path.join(out, "config.json"))), envs[-1], 256
    assert cfg["reset_every_batch"] is reset and len(log.steps) == 5 * n
    ckpts = [c["in"]["state"] for c in saved][:5]        # after the warm-up and each of 4 updates
    rec = {x: np.concatenate([c[f"buf_{x}"][-n:] for c in ckpts]) for x in ("s", "s2", "term", "done")}
    starts = range(0, 5 * n, n)
    if reset:
        assert sorted(log.resets) == [*starts, 5 * n]
        for t in starts:
            np.testing.assert_array_equal(rec["s"][t], log.resets[t])
        assert not rec["term"].any()
        np.testing.assert_array_equal(np.flatnonzero(rec["done"]), np.arange(n - 1, 5 * n, n))
        np.testing.assert_array_equal(rec["s2"][n - 1::n], [log.steps[t]["o2"] for t in range(n - 1, 5 * n, n)])
        assert all(int(c["episodes"]) == 0 for c in ckpts) and {r["return_mean"] for r in read_log(out)} == {""}
        ends, terminated = vt[-1]["in"]["ends"], vt[-1]["in"]["terminated"]
        assert ends[n - 1::n].all() and ends.sum() == len(ends) // n and not terminated.any()
    else:
        assert sorted(log.resets) == [0, 1000] and np.flatnonzero(rec["done"]).tolist() == [999]
        assert int(ckpts[-1]["episodes"]) == 1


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
            np.testing.assert_allclose(np.sort(np.concatenate([x["M_nu"] for x in mbs[e * mb:(e + 1) * mb]])),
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
            np.testing.assert_allclose(x["M_nu"], w[j], rtol=1e-6)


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
        np.testing.assert_allclose(x["M_nu"], k * nu[age] / nu[:k].sum(), rtol=1e-12)
        np.testing.assert_array_equal(x["adv"], vt[u - 1]["out"][0])
        np.testing.assert_array_equal(x["nu"], nu)
        assert x["eps"] == cfg["eps"]
        # pi_k and this update's statistics were saved after the last update, the updated pi after this one;
        # the checkpoint keeps the newest M - 1 batches
        before, after, m = ckpts[u - 1], ckpts[u], min(k, M - 1) * n
        s, a, logp_beh = (after[f"buf_{name}"][-m:] for name in ("s", "a", "logp"))
        stats = before["obs_stats_mean"], before["obs_stats_var"]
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
        obs = {"mean": before["obs_stats_mean"], "var": before["obs_stats_var"]}
        critic = nets.views(before["phi"], nets.layer_shapes([after["buf_s"].shape[1], 64, 64, 1]))
        np.testing.assert_allclose(x["rewards"][-m:], nets.scale({"var": before["G_stats_var"]}, after["buf_rew"][-m:]),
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
        act = agent.policy_act(p, log_std, {"mean": st["obs_stats_mean"], "var": st["obs_stats_var"]}, low, high)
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
            assert eta == lrs[u] and lr_critic == cfg["lr_critic"] and size_theta + size_phi == call["in"]["params"].size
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
        policy_grad = flat([*p["after"]["grad_mean_net"], p["after"]["grad_log_std"]])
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
            np.testing.assert_array_equal(c["in"]["w"], p["in"]["M_nu"])


def test_same_seed_gives_identical_runs(tmp_path):
    a = run(tmp_path, "a", "--total-steps", "1280")
    b = run(tmp_path, "b", "--total-steps", "1280", "--eval-every", "512")    # evaluation must not disturb training
    assert read_log(a) == [{**r, "eval_return": ""} for r in read_log(b)]
    ca, cb = load(a), load(b)
    for key in ("theta", "phi", "adam_m", "obs_stats_mean", "buf_s", "env_sim"):
        assert np.array_equal(ca[key], cb[key]), key
    c = run(tmp_path, "c", "--total-steps", "1280", "--seed", "4")
    assert not np.array_equal(load(c)["theta"], ca["theta"])


def test_non_finite_loss_stops_with_a_message(tmp_path, monkeypatch):
    out = run(tmp_path, "ok", "--total-steps", "1024")
    before = load(out)["theta"]
    real = nets.value_loss
    monkeypatch.setattr(nets, "value_loss", lambda *args: real(*args) * np.nan)
    with pytest.raises(FloatingPointError, match=r"update 4 \(step 1280\): the critic loss"):
        cli.main(["--resume", out, "--total-steps", "2048"])
    assert np.array_equal(load(out)["theta"], before)     # the last good checkpoint is untouched


def test_geppo_learns_inverted_pendulum(tmp_path):
    out = str(tmp_path / "ip")
    cli.main(["--env", "InvertedPendulum-v4", "--total-steps", "40960", "--seed", "1", "--out", out])
    returns = [float(r["return_mean"]) for r in read_log(out) if r["return_mean"]]
    print(f"InvertedPendulum: best iteration mean return {max(returns):.0f}, last {returns[-1]:.0f}")
    assert max(returns[-5:]) >= 900


def test_every_row_is_in_one_minibatch_an_epoch_when_the_count_does_not_divide_it(tmp_path, monkeypatch):
    calls = record(monkeypatch, nets, "value_loss")
    run(tmp_path, "mb", "--n", "250", "--minibatches", "8", "--total-steps", "500")
    first = [c["in"]["s"] for c in calls[:16]]                # the one update: 2 epochs x 8 minibatches
    for epoch in (first[:8], first[8:]):
        rows = np.concatenate(epoch)
        assert len(rows) == 250 and len(np.unique(rows, axis=0)) == 250
        assert {len(x) for x in epoch} == {31, 32}


def test_every_epoch_draws_its_own_shuffle_of_the_buffer(tmp_path, monkeypatch):
    """The update shuffles the buffer once an epoch: each epoch's minibatches are another
    partition of the same samples, so no epoch steps through the last one's minibatches
    again (the samples are told apart by their V-trace targets)."""
    calls = record(monkeypatch, nets, "value_loss")
    out = run(tmp_path, "shuffle", "--total-steps", "1024", "--epochs", "3", "--dtype", "float64")
    cfg = json.load(open(os.path.join(out, "config.json")))
    per_epoch, epochs = cfg["minibatches"], cfg["epochs"]
    per_update = per_epoch * epochs
    assert len(calls) == 3 * per_update
    for u in range(3):
        epoch = [[frozenset(c["in"]["target"].tolist()) for c in calls[u * per_update + e * per_epoch:][:per_epoch]]
                 for e in range(epochs)]
        samples = set().union(*epoch[0])
        assert len(samples) == sum(len(mb) for mb in epoch[0])             # targets tell the samples apart
        for e in range(1, epochs):
            assert set().union(*epoch[e]) == samples                          # the same samples, every one once
            assert not set(epoch[e]) & set(epoch[e - 1]), (u, e)              # and no minibatch of the epoch before


def test_the_warm_up_batch_starts_both_normalisers(tmp_path, monkeypatch):
    """The warm-up batch, the initial policy's, feeds the observation normaliser and the
    return scale (the variance of its discounted returns G_t) before the first update,
    which scales its rewards by that variance."""
    saved = record(monkeypatch, runs, "save_checkpoint")
    out = run(tmp_path, "warm", "--total-steps", "512", "--dtype", "float64")
    n = json.load(open(os.path.join(out, "config.json")))["n"]
    first = saved[0]["in"]["state"]                                          # the checkpoint after the warm-up
    assert int(first["steps"]) == n and int(first["update"]) == 0
    s, G = first["buf_s"][-n:], first["buf_G"][-n:]                            # the warm-up batch, the buffer's newest
    assert first["obs_stats_count"] == n and first["G_stats_count"] == n
    np.testing.assert_allclose(first["obs_stats_mean"], s.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(first["obs_stats_var"], s.var(axis=0), rtol=1e-12)
    np.testing.assert_allclose(first["G_stats_mean"], G.mean(), rtol=1e-12)
    np.testing.assert_allclose(first["G_stats_var"], G.var(), rtol=1e-12)
    assert abs(float(first["G_stats_var"]) - 1.0) > 1e-3                     # not the initial scale of 1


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
