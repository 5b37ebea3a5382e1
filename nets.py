"""Networks for GePPO in plain NumPy: a tanh MLP with its backward pass, a
diagonal Gaussian policy, the actor-critic pair in one flat vector, Adam, and
running mean/variance normalisers.

Every network keeps its parameters in one flat vector; the layers are views
into it (`views`). Adam, the global-norm clip and the checkpoint then each work
on a single array, and updating the vector in place updates every layer (theta
is the policy's vector and phi the value network's, as in geppo.py). Gradients live in a flat vector of the same layout.

Shapes: a batch is a 2-D array with one row per sample. mlp_forward also takes
a single 1-D observation (the rollout's).

Names as in geppo.py's table. Where the code is shaped for speed (in-place
operations, a broadcast outer product, scratch arrays), it gives the numbers of
the plain form; docs/performance.md says what each shape wins.
"""
import math
from types import SimpleNamespace

import numpy as np

LOG_2PI = math.log(2.0 * math.pi)   # a Python float, so float32 arrays stay float32


# ----------------------------------------------------------------------------
# Parameters: one flat vector, layers as views
# ----------------------------------------------------------------------------
def layer_shapes(sizes):
    """The shapes of each layer's weight matrix and bias, for layer sizes `sizes`:
    [(sizes[0], sizes[1]), (sizes[1],), (sizes[1], sizes[2]), (sizes[2],), ...]."""
    return [shape for fan_in, fan_out in zip(sizes[:-1], sizes[1:]) for shape in ((fan_in, fan_out), (fan_out,))]


def views(flat, shapes):
    """Split a flat vector into reshaped views (no copies) of the given shapes."""
    out, offset = [], 0
    for shape in shapes:
        size = int(np.prod(shape))
        out.append(flat[offset:offset + size].reshape(shape))
        offset += size
    assert offset == flat.size, "shapes do not cover the flat vector"
    return out


def orthogonal(shape, gain, rng):
    """A (rows, cols) matrix with orthonormal columns (rows if wider), times gain.

    Saxe et al. (2014), as in the authors' code and common PPO practice. The
    sign fix on diag(R) makes Q uniformly distributed (Mezzadri, 2007).
    """
    rows, cols = shape
    q, R = np.linalg.qr(rng.standard_normal((max(rows, cols), min(rows, cols))))
    q *= np.sign(np.diag(R))
    return gain * (q if rows >= cols else q.T)


def mlp_init(sizes, out_gain, rng):
    """The flat vector of a tanh MLP: orthogonal weights, gain sqrt(2) for hidden
    layers and out_gain for the last (0.01 policy mean, 1.0 value), zero biases."""
    shapes = layer_shapes(sizes)
    flat = np.zeros(sum(int(np.prod(shape)) for shape in shapes))
    Ws = views(flat, shapes)[::2]
    for l, W in enumerate(Ws):
        W[...] = orthogonal(W.shape, out_gain if l == len(Ws) - 1 else np.sqrt(2.0), rng)
    return flat


# ----------------------------------------------------------------------------
# tanh MLP: forward and backward side by side
# ----------------------------------------------------------------------------
def mlp_forward(p, x):
    """y = h_{L-1} W_L + b_L with h_l = tanh(z_l), z_l = h_{l-1} W_l + b_l, h_0 = x.

    p = [W_1, b_1, ..., W_L, b_L]. Returns y and the list h = [h_0, ..., h_{L-1}]
    that mlp_backward needs.
    """
    h = [x]
    for W, b in zip(p[0:-2:2], p[1:-2:2]):
        z = h[-1] @ W
        z += b
        h.append(np.tanh(z, out=z))        # in place: one array per layer
    y = h[-1] @ p[-2]
    y += p[-1]
    return y, h


def mlp_backward(p, h, dy, g, input_grad=True):
    """Backward of mlp_forward. Given dy = dL/dy (rows), writes dL/dW_l and
    dL/db_l into g (views laid out like p) and returns dL/dx (None when
    input_grad is False: training needs no input gradient).

    dW_l = h_{l-1}^T dz_l, db_l = sum_rows dz_l, dh_{l-1} = dz_l W_l^T and,
    through the tanh, dz_{l-1} = dh_{l-1} * (1 - h_{l-1}^2).
    """
    dz = dy
    for l in range(len(p) // 2 - 1, -1, -1):
        np.matmul(h[l].T, dz, out=g[2 * l])
        np.add.reduce(dz, axis=0, out=g[2 * l + 1])
        if l == 0:
            return dz @ p[0].T if input_grad else None
        W = p[2 * l]
        # one output column (the value head, or a 1-D action's mean): dz W^T is an outer product,
        # broadcast (same numbers, faster)
        dz = dz * W[:, 0] if W.shape[1] == 1 else dz @ W.T
        h2 = h[l] * h[l]
        dz *= np.subtract(1.0, h2, out=h2)      # 1 - h^2 in one temporary, not two


# ----------------------------------------------------------------------------
# Diagonal Gaussian policy: mean = MLP(s), state-independent log std
# ----------------------------------------------------------------------------
def policy_shapes(sizes):
    """Layout of the policy's theta: the mean MLP, then log_std (one per action)."""
    return layer_shapes(sizes) + [(sizes[-1],)]


def policy_init(sizes, std0, rng):
    """Policy theta; the log std starts at log(std0), std0 = mult * (high - low) / 2
    (Table 2, 'initial policy std. deviation multiple')."""
    return np.concatenate([mlp_init(sizes, 0.01, rng), np.log(std0)])


def initial_std(low, high, mult):
    """mult * (high - low) / 2 per action dimension; mult alone where the action
    space is unbounded (the paper's rule needs a finite range; the authors' code
    starts every dimension at std 1 if any is unbounded, no MuJoCo task's case)."""
    half = (np.asarray(high, np.float64) - np.asarray(low, np.float64)) / 2.0
    return mult * np.where(np.isfinite(half), half, 1.0)


def gaussian_logp(mean, log_std, a):
    """log pi(a|s) = -1/2 |xi|^2 - sum(log sigma) - d/2 log(2 pi), xi = (a - mu(s)) / sigma
    (the standard normal noise of a = mu(s) + sigma xi, as in policy_noise), for the mean
    actions mean = mu(s) (one row per sample).

    Returns log pi (one per row) and xi, which gaussian_logp_backward needs.
    """
    xi = (a - mean) * np.exp(-log_std)
    return -0.5 * (xi * xi).sum(-1) - log_std.sum() - 0.5 * LOG_2PI * a.shape[-1], xi


def gaussian_logp_backward(xi, log_std, dlogp):
    """Backward of gaussian_logp: dL/dmean and dL/dlog_std from dL/dlog pi.

    d log pi / d mu(s) = xi / sigma and d log pi / d log sigma = xi^2 - 1.
    """
    dmean = dlogp[:, None] * xi * np.exp(-log_std)
    return dmean, dlogp @ (xi * xi - 1.0)


def policy_logp(p, log_std, s, a):
    """log pi_theta(a|s) for a batch (p: the layers of the mean network), and the
    cache policy_backward needs."""
    mean, h = mlp_forward(p, s)
    logp, xi = gaussian_logp(mean, log_std, a)
    return logp, (h, xi)


def policy_backward(p, log_std, cache, dlogp, g, g_log_std):
    """Gradient of any loss written in terms of log pi, given dL/dlog pi per row:
    writes dL/dtheta of the mean network into g and of log std into g_log_std."""
    h, xi = cache
    dmean, g_log_std[...] = gaussian_logp_backward(xi, log_std, dlogp)
    mlp_backward(p, h, dmean, g, input_grad=False)


def policy_noise(log_std, xi):
    """For standard normal noise xi (one row per step, one column per action dimension), the offsets sigma * xi
    of the actions a = mu(s) + sigma * xi, and their log pi(a|s) = log N(xi; 0, I) - sum(log sigma).

    Neither depends on s, so the rollout takes a whole batch's before it sees the
    states, and each step adds mu(s). The caller clips the action for the
    environment and stores it unclipped, so its log-probability stays exact.
    """
    logp = -0.5 * (xi * xi).sum(-1) - log_std.sum() - 0.5 * LOG_2PI * xi.shape[-1]
    return np.exp(log_std) * xi, logp


def policy_mean(p, s):
    """The mean action mu(s): the deterministic policy used for evaluation."""
    return mlp_forward(p, s)[0]


def actor_critic(sizes_pi, sizes_v, std0, dtype, rng):
    """Separate policy-mean and value MLPs (Appendix D) in one flat vector of dtype:
    theta (the policy: the mean network's layers, then log sigma) and phi (the value
    network's), and one gradient vector laid out alike, so that one Adam call steps
    both. That equals the authors' critic step followed by an actor step: the two
    losses do not depend on each other's parameters and Adam is elementwise (up to
    its epsilon, docs/departures.md). The fields are views into params and grad:
    mean_net (the layers of mu(s)), log_std, critic (the layers of V(s)) and their
    gradients; opt is Adam's state."""
    theta = policy_init(sizes_pi, std0, rng)
    params = np.concatenate([theta, value_init(sizes_v, rng)]).astype(dtype)
    theta, phi = params[:theta.size], params[theta.size:]
    grad = np.zeros_like(params)
    *mean_net, log_std = views(theta, policy_shapes(sizes_pi))
    *grad_mean_net, grad_log_std = views(grad[:theta.size], policy_shapes(sizes_pi))
    return SimpleNamespace(params=params, grad=grad, theta=theta, phi=phi, mean_net=mean_net, log_std=log_std,
                           critic=views(phi, layer_shapes(sizes_v)), grad_theta=grad[:theta.size],
                           grad_mean_net=grad_mean_net, grad_log_std=grad_log_std,
                           grad_critic=views(grad[theta.size:], layer_shapes(sizes_v)), opt=adam_init(params))


def entropy(log_std):
    """Entropy of the diagonal Gaussian: sum(log sigma) + d/2 (1 + log 2 pi)."""
    return log_std.sum() + 0.5 * log_std.size * (1.0 + LOG_2PI)


# ----------------------------------------------------------------------------
# Value network: an MLP with one output
# ----------------------------------------------------------------------------
def value_init(sizes, rng):
    """The value network's flat vector phi: sizes ends in 1; output gain 1.0."""
    return mlp_init(sizes, 1.0, rng)


def value(p, s):
    """V(s) for a batch of rows."""
    return mlp_forward(p, s)[0][:, 0]


def value_loss(p, s, target, w, g):
    """Critic loss 0.5 * mean(w (V_hat - V(s))^2), with its gradient written into g: V(s)
    regressed on the targets V_hat (target; geppo.update passes eq. (41)'s V-trace targets),
    each sample weighted by w. geppo.update passes w = M_nu = M nu_i, as the authors' code
    weighs its critic: the paper says only that V is fitted by minibatch SGD (Appendix D),
    not how it uses old data."""
    v, h = mlp_forward(p, s)
    err = v[:, 0] - target
    w_err = w * err
    mlp_backward(p, h, (w_err / err.size)[:, None], g, input_grad=False)
    return 0.5 * (w_err @ err) / err.size


# ----------------------------------------------------------------------------
# Adam and the global-norm gradient clip
# ----------------------------------------------------------------------------
def adam_init(params):
    """Adam state: the first and second moment estimates m and v, the step count t,
    and scratch space for adam_step's intermediate results."""
    return {"m": np.zeros_like(params), "v": np.zeros_like(params), "t": 0,
            "_work": np.empty_like(params)}          # _: scratch space, not state (a checkpoint leaves it out)


def adam_step(params, grad, state, lr, b1=0.9, b2=0.999, eps_adam=1e-8):
    """One Adam step (Kingma and Ba, 2015, Algorithm 1), params updated in place, with
    g = grad and their m_t, v_t kept as state["m"], state["v"] (here mom1, mom2):
    mom1 = b1 mom1 + (1 - b1) g, mom2 = b2 mom2 + (1 - b2) g^2, t = t + 1,
    params -= lr * mom1_hat / (sqrt(mom2_hat) + eps_adam), mom1_hat = mom1 / (1 - b1^t),
    mom2_hat = mom2 / (1 - b2^t) (the authors' Keras Adam adds its epsilon 1e-7 before the
    bias correction: docs/departures.md). lr may change between calls (the adaptive
    learning rate): a number, or one rate per consecutive group of parameters as
    ((size, rate), ...), e.g. the policy's and the critic's parts of one vector."""
    state["t"] += 1
    mom1, mom2, t, work = state["m"], state["v"], state["t"], state["_work"]
    mom1 *= b1
    mom1 += np.multiply(grad, 1.0 - b1, out=work)
    mom2 *= b2
    np.multiply(grad, 1.0 - b2, out=work)
    mom2 += np.multiply(work, grad, out=work)
    # lr mom1_hat / (sqrt(mom2_hat) + eps_adam), the corrections folded into scalars (Kingma and Ba,
    # Section 2): lr sqrt(1 - b2^t) / (1 - b1^t) mom1 / (sqrt(mom2) + eps_adam sqrt(1 - b2^t))
    sqrt_corr2 = math.sqrt(1.0 - b2 ** t)
    step = np.sqrt(mom2, out=work)
    step += eps_adam * sqrt_corr2
    np.divide(mom1, step, out=step)
    if np.ndim(lr) == 0:
        step *= lr * sqrt_corr2 / (1.0 - b1 ** t)
    else:       # each group's scale in params' precision, as one rate per parameter would give it
        cast, offset = params.dtype.type, 0
        for size, rate in lr:
            step[offset:offset + size] *= cast(rate) * cast(sqrt_corr2) / cast(1.0 - b1 ** t)
            offset += size
        assert offset == params.size, "the groups of lr do not cover params"
    params -= step


def clip_grad_norm(grad, max_norm):
    """Scale grad in place so that its global L2 norm is at most max_norm;
    returns the norm before clipping."""
    norm = math.sqrt(grad @ grad)
    if norm > max_norm:
        grad *= max_norm / norm
    return norm


# ----------------------------------------------------------------------------
# Running mean and variance (observation normaliser, reward scale)
# ----------------------------------------------------------------------------
def stats_init(shape=()):
    """Running statistics of rows of shape `shape`, before any data."""
    return {"mean": np.zeros(shape), "var": np.ones(shape), "count": 0.0}


def stats_update(st, x):
    """Merge the rows of x into the running mean and variance (Chan, Golub and
    LeVeque, 1979): with shift = mean_x - mean and total = count + rows,
    mean += shift rows / total,
    var = (var count + var_x rows + shift^2 count rows / total) / total.
    Exact for any split of the data into chunks."""
    rows = x.shape[0]
    if rows == 0:
        return
    mean_x, var_x = x.mean(axis=0), x.var(axis=0)
    count = st["count"]
    total = count + rows
    shift = mean_x - st["mean"]
    st["mean"] = st["mean"] + shift * (rows / total)
    st["var"] = (st["var"] * count + var_x * rows + shift * shift * (count * rows / total)) / total
    st["count"] = total


def normalize(st, x, clip=10.0):
    """(x - mean) / sqrt(var + 1e-8), clipped to +-clip: the observation normaliser
    (Appendix D: a running mean and std; the clip at 10 is the authors' code's, not in
    the paper, whose Appendix D bases all such choices on Henderson et al.'s PPO). The
    authors divide by max(std, 1e-8) of the unbiased (count - 1) variance, in float32:
    close to this (the variances differ by count/(count - 1), under 0.1 % after the first
    batch), far apart only for a dimension whose std is below about 1e-3 (a constant one),
    where the 1e-8 under the root counts (ours divides by 1.41 times theirs at 1e-4)."""
    return normalizer(st, clip)(x)


def normalizer(st, clip=10.0):
    """normalize(st, x, clip) as a function of x, with sqrt(var + 1e-8) taken once, for
    statistics that hold still (the rollout's, until the update)."""
    mean, std = st["mean"], np.sqrt(st["var"] + 1e-8)
    return lambda x: np.minimum(np.maximum((x - mean) / std, -clip), clip)


def scale(st, rew, clip=10.0):
    """rew / sqrt(var + 1e-8), clipped to +-clip: the reward scale divides by the running
    std of the running discounted sum G_t = gamma G_{t-1} + rew_t (the rewards up to t)
    at every step, and does not centre (the authors' code scales so, with the discounted
    reward-to-go of complete episodes, the rewards from t on: docs/departures.md;
    Appendix D standardises only observations)."""
    return np.clip(rew / np.sqrt(st["var"] + 1e-8), -clip, clip)
