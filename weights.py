"""Policy weights nu for GePPO (Queeney et al., NeurIPS 2021, appendix B.4-C).

GePPO trains on the newest M batches; the batch of age i (collected by
pi_{k-i}) gets weight nu_i. nu fixes the clip eps_GePPO (Lemma 4), the
effective sample size (eq. 36) and how far the policy moves per N = B n samples
(eq. 37). Theorems 2 and 3 use uniform nu; Theorems 4 and 5 optimise nu with
small convex programs, which the authors solved with a commercial solver and
this module solves with scipy.optimize (SLSQP), verifying the result.

    python weights.py --B 2      # the numbers behind Figure 3 and Table 2
"""
import argparse
import math

import numpy as np

SCHEMES = ("uniform-m-b", "uniform-2b-1", "optimal-tv", "optimal-ess")
TOL = 1e-9  # constraint tolerance of a verified optimum; smaller weights are round-off


def _check_int(name, value, low, hint):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}; {hint}")
    return int(value)


def _check_B(B):
    return _check_int("B", B, 1, "B = N / n is PPO's batch N in GePPO batches of n (paper: 2)")


def _check_nu(nu):
    nu = np.asarray(nu, dtype=np.float64)
    if nu.ndim != 1 or nu.size == 0 or not np.all(np.isfinite(nu)) or nu.min() < 0 \
            or abs(nu.sum() - 1) > 1e-6:
        raise ValueError(f"nu must be a 1-D distribution (nu_i >= 0, sum nu_i = 1), got {nu}")
    return nu


def _E_i_plus_1(nu):
    return float(nu @ np.arange(1, nu.size + 1))  # E_{i~nu}[i+1]


def uniform_weights(M):
    """Uniform weights nu_i = 1/M, i = 0..M-1 (Theorem 2 with M = B, Theorem 3 with M = 2B-1)."""
    M = _check_int("M", M, 1, "GePPO needs at least the newest batch")
    return np.full(M, 1.0 / M)


def optimal_weights(B, M_max=10, objective="ess", prune=0.01):
    """Optimal nu over the last M_max policies, then pruned.

    objective "ess", Theorem 5, eq. (40): min sum nu_i^2
        s.t. sum nu_i (i+1) = B, sum nu_i = 1, nu >= 0   (needs M_max >= 2B-1);
    objective "tv", Theorem 4, eq. (38): min sum nu_i (i+1)
        s.t. sum nu_i^2 <= 1/B, sum nu_i = 1, nu >= 0    (needs M_max >= B).
    The un-pruned optimum is checked against the constraints. Then, as the
    authors do, weights below `prune` are set to 0 and the rest renormalised
    (a weight at `prune`, to the solver's tolerance TOL, is kept; the authors'
    `weights > 0.01` drops it, a case no default meets),
    so a pruned nu may miss its program's constraint: for "ess", eq. (40)'s sum nu_i (i+1)
    = B, and with it eq. (37)'s TV target, by about the pruned mass times how far the
    pruned ages' i + 1 lie from E[i+1] (B = 6, M_max = 20: E[i+1] = 5.93); for "tv", eq. (39)'s
    sum nu_i^2 <= 1/B by about twice the pruned mass over B (B = 5, M_max = 20: 0.2029
    against 0.2, an ESS of 4.93 n for 5 n); neither misses at B = 2. Index i
    is the age of a batch, so the array is cut after its last kept weight and
    any zero inside it would stay a zero; the optimum is nu_i = max(0, a - b i),
    decreasing in i, so in practice only the tail is pruned. M = len(nu).
    """
    B = _check_B(B)
    if objective not in ("ess", "tv"):
        raise ValueError(f"objective must be 'ess' (Theorem 5) or 'tv' (Theorem 4), got {objective!r}")
    maximise_ess = objective == "ess"
    need, rule, theorem = (2 * B - 1, "2B-1", 5) if maximise_ess else (B, "B", 4)
    M_max = _check_int("M_max", M_max, need,
                       f"Theorem {theorem} needs M_max >= {rule} = {need} for B={B}; raise M_max")
    if not 0 <= prune < 1:
        raise ValueError(f"prune must be in [0, 1), got {prune!r}; use e.g. 0.01, or 0 to keep every weight")
    if B == 1:
        return np.array([1.0])  # both programs' optimum is nu = (1, 0, ...): PPO
    if not maximise_ess and M_max == B:
        return uniform_weights(B)  # sum nu_i^2 >= 1/M with equality only at uniform: the one feasible point
    i_plus_1, ones = np.arange(1.0, M_max + 1), np.ones(M_max)
    x0 = np.pad(uniform_weights(need), (0, M_max - need))  # Theorem 3 / Theorem 2: feasible
    # SLSQP's ftol: Theorem 5 at 1e-12 cycles without end once M_max is past ~60
    # (1e-10 already gives [0.4, 0.3, 0.2, 0.1] to 1e-15, which the rounding below makes
    # exact); Theorem 4 needs 1e-12.
    ftol = 1e-10 if maximise_ess else 1e-12
    if maximise_ess:
        fun, jac = (lambda nu: nu @ nu), (lambda nu: 2 * nu)
        con = {"type": "eq", "fun": lambda nu: nu @ i_plus_1 - B, "jac": lambda nu: i_plus_1}
    else:
        # SLSQP stops on an absolute change of f below ftol; E[i+1] is up to
        # B*M_max times larger than ||nu||^2 and stalls ("positive directional
        # derivative") unless scaled to the same unit range.
        shrink = 1.0 / (B * M_max)
        fun, jac = (lambda nu: shrink * (nu @ i_plus_1)), (lambda nu: shrink * i_plus_1)
        con = {"type": "ineq", "fun": lambda nu: 1.0 / B - nu @ nu, "jac": lambda nu: -2 * nu}
    simplex = {"type": "eq", "fun": lambda nu: nu.sum() - 1, "jac": lambda nu: ones}
    from scipy import optimize           # here: importing this module loads SciPy only for Theorems 4 and 5
    res = optimize.minimize(fun, x0, jac=jac, method="SLSQP", bounds=[(0, None)] * M_max,
                            constraints=[con, simplex], options={"ftol": ftol, "maxiter": 1000})
    if not res.success:
        raise RuntimeError(f"SLSQP did not solve Theorem {theorem} (B={B}, M_max={M_max}): {res.message}")
    nu = np.asarray(res.x, dtype=np.float64)
    gap = abs(nu @ i_plus_1 - B) if maximise_ess else nu @ nu - 1.0 / B
    violation = max(abs(nu.sum() - 1), -nu.min(), gap)
    if not violation <= TOL:  # also catches NaN
        raise RuntimeError(f"SLSQP result for Theorem {theorem} (B={B}, M_max={M_max}) violates "
                           f"its constraints by {violation:.3g}: {res.message}")
    # Only weights below prune go. The solver's weights are good to TOL, so one within TOL
    # of the threshold is taken to be at it and kept (B = 2, prune 0.1: SLSQP's 0.1 is
    # 0.0999999999999995); below TOL a weight is round-off and goes at any prune.
    nu = np.where(nu < max(prune - TOL, TOL), 0.0, nu)
    if not nu.any():
        raise ValueError(f"prune={prune} removes every weight (largest is {res.x.max():.4f}); lower prune")
    nu = nu[: np.flatnonzero(nu)[-1] + 1]
    # a weight within 1e-13 of a 12-decimal number is that number: the solver's round-off
    # goes, and nu reads as Figure 3's weights are written ([0.4, 0.3, 0.2, 0.1], not 0.3999999999999997)
    nu = nu / nu.sum()
    short = np.round(nu, 12)
    return np.where(np.abs(short - nu) < 1e-13, short, nu)


def policy_weights(scheme, B, M_max=10, prune=0.01):
    """nu for the training loop's choice: "uniform-m-b" (Theorem 2), "uniform-2b-1"
    (Theorem 3), "optimal-tv" (Theorem 4, eq. 38) or "optimal-ess" (Theorem 5, eq. 40)."""
    B = _check_B(B)
    if scheme == "uniform-m-b":
        return uniform_weights(B)
    if scheme == "uniform-2b-1":
        return uniform_weights(2 * B - 1)
    if scheme in ("optimal-tv", "optimal-ess"):
        return optimal_weights(B, M_max, scheme[len("optimal-"):], prune)
    raise ValueError(f"unknown weight scheme {scheme!r}; choose one of {', '.join(SCHEMES)}")


def clip_epsilon(eps_ppo, nu):
    """Lemma 4, eq. (31): eps_GePPO = eps_PPO / E_{i~nu}[i+1], so that the approximate
    bound on Theorem 1's penalty, the worst-case expected performance loss of an update,
    is PPO's.
    Why smaller: a sample of age i was drawn i updates ago. By the triangle inequality
    (eq. (29)) the expected TV distance, over the states of the policy that drew it,
    between that policy and the one this update makes is at most the sum of the i + 1
    updates' expected TV steps; GePPO's updates bound each of those only approximately,
    by eps_GePPO / 2 (Appendix B.4), so the distance is approximately at most
    (i + 1) eps_GePPO / 2 (eq. (30)). Dividing eps by E[i+1] makes the penalty's bound,
    E_{i~nu}[(i + 1) eps_GePPO / 2], PPO's eps_PPO / 2 (eq. (28))."""
    if not 0 < eps_ppo < math.inf:
        raise ValueError(f"eps_ppo must be positive and finite (PPO's clip, paper: 0.2), got {eps_ppo!r}")
    return eps_ppo / _E_i_plus_1(_check_nu(nu))


def effective_sample_size(nu):
    """Eq. (36) in units of n: ESS / n = 1 / sum nu_i^2 (= M for uniform nu)."""
    nu = _check_nu(nu)
    return 1.0 / float(nu @ nu)


def tv_change_factor(nu, B):
    """Eq. (37) relative to PPO: total-variation change per N = B n samples is
    B / E_{i~nu}[i+1] times PPO's eps_PPO / 2 (for a nu whose ESS is at least N)."""
    return _check_B(B) / _E_i_plus_1(_check_nu(nu))


def main(argv=None):
    parser = argparse.ArgumentParser(description="GePPO policy weights (Theorems 2-5) for one B.")
    parser.add_argument("--B", type=int, required=True, help="N / n, PPO's batch in GePPO batches (paper: 2)")
    parser.add_argument("--M-max", type=int, default=10, help="most prior policies for Theorems 4, 5")
    parser.add_argument("--eps-ppo", type=float, default=0.2, help="PPO's clip eps_PPO")
    parser.add_argument("--prune", type=float, default=0.01, help="drop optimal weights below this")
    args = parser.parse_args(argv)
    names = ("Theorem 2 (uniform, M=B)", "Theorem 3 (uniform, M=2B-1)",
             "Theorem 4 (optimal TV)", "Theorem 5 (optimal ESS)")
    try:
        results = [(name, policy_weights(scheme, args.B, args.M_max, args.prune))
                   for name, scheme in zip(names, SCHEMES)]
        eps = [clip_epsilon(args.eps_ppo, nu) for _, nu in results]
    except (ValueError, RuntimeError) as err:
        parser.error(str(err))
    print(f"B = {args.B}, M_max = {args.M_max}, eps_PPO = {args.eps_ppo}, prune = {args.prune}")
    print(f"{'weights':<28}  {'M':>2}  {'eps_GePPO':>9}  {'ESS/n':>6}  {'TV factor':>9}  nu")
    for (name, nu), e in zip(results, eps):
        print(f"{name:<28}  {nu.size:>2}  {e:>9.4f}  {effective_sample_size(nu):>6.3f}  "
              f"{tv_change_factor(nu, args.B):>9.4f}  {' '.join(f'{nu_i:.4f}' for nu_i in nu)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
