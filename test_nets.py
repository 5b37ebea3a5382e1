"""nets.py beyond its gradients (test_geppo.py checks those by finite
differences): the Gaussian's density, the initial std, the orthogonal init, the
flat vector's views, Adam against hand-worked steps, the gradient clip and the
running statistics against numpy."""
import numpy as np
import pytest

import nets

from conftest import SIZES, small_policy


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
