"""Tests that pin each piece of GePPO's math: gradients against finite
differences, Adam against hand-worked steps, running statistics against numpy."""
import numpy as np
import pytest

import nets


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
def test_mlp_gradients_match_finite_differences():
    rng = np.random.default_rng(1)
    theta = nets.mlp_init(SIZES, 1.0, rng)
    p = nets.views(theta, nets.layer_shapes(SIZES))
    x = rng.standard_normal((8, SIZES[0]))
    cy = rng.standard_normal((8, SIZES[-1]))       # L = sum(cy * y)
    grad = np.zeros_like(theta)
    dx = nets.mlp_backward(p, nets.mlp_forward(p, x)[1], cy, nets.views(grad, nets.layer_shapes(SIZES)))
    loss = lambda: np.sum(cy * nets.mlp_forward(p, x)[0])
    err_theta, err_x = rel_error(grad, numeric_grad(loss, theta)), rel_error(dx, numeric_grad(loss, x))
    print(f"mlp: max rel error theta {err_theta:.2e}, input {err_x:.2e}")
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
    def broken(p, h, dy, g):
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
    a1, logp1 = nets.policy_sample(p, log_std, s[0], rng)           # 1-D fast path
    np.testing.assert_allclose(logp1, nets.policy_logp(p, log_std, s[:1], a1[None])[0][0], rtol=1e-12)
    draws = np.array([nets.policy_sample(p, log_std, s[0], rng)[0] for _ in range(4000)])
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
    # m_hat = (0.09*0.5 - 0.1)/0.19 = -0.28947..., worked out for the first entry
    assert np.isclose(m[0] / (1 - 0.81), -0.055 / 0.19)
    assert st["t"] == 2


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
