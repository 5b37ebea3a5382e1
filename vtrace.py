"""V-trace advantages and value targets for GePPO (appendix D, eqs. (41)-(42)).

With delta_t = rew_t + gamma (1 - terminated_t) V(s_{t+1}) - V(s_t) (rew_t: the
appendix's r(s_t, a_t); r is the probability ratio in geppo.py) this computes
    A_t     = sum_{j>=0} (gamma lam)^j (prod_{i=1..j} c_{t+i}) delta_{t+j}
              = delta_t + gamma lam c_{t+1} A_{t+1},   (eq. (42), lambda-averaged)
    V_hat_t = V(s_t) + c_t A_t,                      (eq. (41), lambda-averaged)
the sums running to the end of the piece containing t (no second term in the
recursion where ends[t]; GAE's cut of a finite piece). The lambda-average is
GAE's: (1 - lam) sum_{K>=1} lam^(K-1) A^(K) turns gamma^j into (gamma lam)^j.
With lam = 1 and no ends, A_t is eq. (42) with K to the end of the data and
V_hat_t is eq. (41): c_t multiplies every term, so the product starts at i=0.
The (1 - terminated_t) mask is not in the paper's delta^V, which has no
episode ends; a true termination has no next value, a time-limit truncation
keeps it (bootstrapped), as in common practice and the authors' code.
Espeholt et al. truncate the last ratio of each term with rho_bar and the
others with c_bar; we follow the paper, one c_bar for both (it notes they are
equal in practice, 1.0), which is also what the authors' code computes.
In geppo.py's names, A_t is adv (raw, before eq. (43)'s standardisation) and
V_hat_t is v_target.
"""
import numpy as np


def vtrace_loop(rewards, values, next_values, terminated, ends, c, gamma, lam):
    """Eqs. (41)-(42) as the plain backward recursion, one sample at a time, on
    Python floats: the reading of the equations that `vtrace` is checked against
    (same arguments and results, float64), and the bench's baseline."""
    rew, v, v2, term, end, c = (np.asarray(x).tolist() for x in (rewards, values, next_values, terminated, ends, c))
    T, adv, nxt = len(rew), [0.0] * len(rew), 0.0
    for t in reversed(range(T)):
        delta = rew[t] + (0.0 if term[t] else gamma * v2[t]) - v[t]
        nxt = delta if end[t] or t == T - 1 else delta + gamma * lam * c[t + 1] * nxt     # A_t, eq. (42)
        adv[t] = nxt
    return np.array(adv), np.array(v) + np.array(c) * np.array(adv)                  # V_hat_t, eq. (41)


def _scan(x, decay):
    """Solve x_t <- x_t + decay_t x_{t+1} (t < T-1) backwards, in place, by doubling.

    Invariant: before the pass with offset span, x_t = sum_{j<span} (prod_{i<j}
    decay_{t+i}) delta_{t+j} (terms past T-1 absent) and, for t < T-span (the only
    entries read), decay_t = prod_{i<span} decay_{t+i} (of the decay passed in). The
    pass x_t += decay_t x_{t+span}, decay_t <- decay_t decay_{t+span} doubles span, so
    after ceil(log2 T) passes x holds the same sum as the loop, in tree order: exact up
    to rounding. Once decay[:T-span] is all 0, every later pass adds exact zeros, so
    stopping then is exact. Safe: with gamma lam c_bar <= 1 each product lies in [0, 1]:
    below the dtype's smallest normal (1e-38 in float32, 2e-308 in float64) it keeps
    fewer digits, and it becomes an exact 0, dropping its term, only below the smallest
    subnormal (1e-45, 5e-324), far below anything that counts beside |delta|; nothing is
    divided. Two decay buffers and one scratch array avoid overlapping writes.
    """
    T = x.shape[0]
    spare, tmp = np.empty_like(decay), np.empty_like(x)
    span = 1
    while span < T and decay[:T - span].any():
        len_x, len_decay = T - span, max(T - 2 * span, 0)
        np.multiply(decay[:len_x], x[span:], out=tmp[:len_x])
        x[:len_x] += tmp[:len_x]
        np.multiply(decay[:len_decay], decay[span:span + len_decay], out=spare[:len_decay])
        decay, spare = spare, decay
        span *= 2
    return x


def vtrace(rewards, values, next_values, terminated, ends, c, gamma, lam):
    """Return (adv, v_target): eqs. (42) and (41), lambda-averaged (see module).

    All inputs are 1-D of length T in time order; the result has the float
    dtype of the inputs (float32 stays float32). values[t] = V(s_t);
    next_values[t] = V(s_{t+1}) of the true next observation (on truncation the
    final observation the env returned, not the one after reset).
    terminated[t]: the episode truly ended at t, so V(s_{t+1}) is not used
        (where() is used, so a NaN there is harmless).
    ends[t]: the recursion stops after t (termination, time-limit truncation, a
        cut at the end of the buffer); must hold wherever terminated does. The
        last element always acts as an end, whatever ends[-1] says.
    c[t] = min(c_bar, pi_k(a_t|s_t) / pi_beh(a_t|s_t)), truncated by the caller.
        In Espeholt et al. two truncations do two things: c_bar cuts the trace, so
        that a product of ratios along an old policy's trajectory cannot grow without
        bound (less variance, slower contraction), and rho_bar on the last ratio of
        each term sets the fixed point, biased toward the behaviour policy's values.
        Here one c_bar plays both roles (see the module docstring).
    """
    arrays = [np.asarray(x) for x in (rewards, values, next_values, c)]
    dt = np.result_type(*arrays, np.float32)
    rew, v, v2, c = (x.astype(dt, copy=False) for x in arrays)
    term = np.asarray(terminated, dtype=bool)
    end = np.asarray(ends, dtype=bool)
    if any(x.ndim != 1 or x.shape != rew.shape for x in (v, v2, c, term, end)):
        raise ValueError("vtrace: all inputs must be 1-D arrays of one length")
    if np.any(term & ~end):
        raise ValueError("vtrace: set ends[t] wherever terminated[t] is set")
    gamma, lam = dt.type(gamma), dt.type(lam)
    adv = rew + gamma * np.where(term, dt.type(0), v2) - v      # delta_t, made A_t by the scan
    decay = np.where(end[:-1], dt.type(0), (gamma * lam) * c[1:])   # gamma lam c_{t+1}, t < T-1; 0 at an end
    _scan(adv, decay)                                           # A_t = delta_t + decay_t A_{t+1}, eq. (42)
    return adv, v + c * adv                                     # V_hat_t = V(s_t) + c_t A_t, eq. (41)


def gae(rewards, values, next_values, terminated, ends, gamma, lam):
    """GAE and the TD(lambda) return: vtrace with every c = 1 (vtrace's arguments without c)."""
    ones = np.ones(np.shape(rewards), np.asarray(values).dtype)
    return vtrace(rewards, values, next_values, terminated, ends, ones, gamma, lam)
