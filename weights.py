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
    M_max caps the program: from uncapped_M(scheme, B) ages on (3B - 2 for "ess") the
    optimum no longer changes; below, the cap binds and the weights are the best over
    M_max ages only (cap_note says so; at Appendix D's B = 2 "ess" needs 4 and "tv" 3).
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


def uncapped_M(scheme, B):
    """The number of ages the scheme's un-pruned weights span when M_max does not bind:
    B and 2B - 1 for Theorems 2 and 3; for Theorems 4 and 5 the smallest M_max from which
    the optimum no longer changes (Appendix C: "by selecting M_max to be large, Theorem 4
    and Theorem 5 solve for both the optimal choice of M and the corresponding optimal
    weights"). Both programs' KKT conditions make the optimum a line cut at zero,
    nu_i = max(0, a - b i), so it spans the L ages before the line reaches 0:
      Theorem 5, eq. (40): nu_i = (L - i) / sum_j (L - j), whose E[i+1] = (L + 2) / 3 is
        B at L = 3B - 2 (B = 2: [0.4, 0.3, 0.2, 0.1]; B = 5: 13);
      Theorem 4, eq. (38): on L ages, sum nu_i = 1 and a binding sum nu_i^2 = 1/B give
        nu_i = 1/L - slope (i - (L - 1)/2), slope = sqrt(12 (1/B - 1/L) / (L (L^2 - 1)));
        L is the first, from B + 1 on, whose line is <= 0 at i = L (B = 2: 3; 5: 7; 8: 11)."""
    B = _check_B(B)
    if scheme == "uniform-m-b" or (scheme == "optimal-tv" and B == 1):
        return B
    if scheme == "uniform-2b-1":
        return 2 * B - 1
    if scheme == "optimal-ess":
        return 3 * B - 2
    if scheme != "optimal-tv":
        raise ValueError(f"unknown weight scheme {scheme!r}; choose one of {', '.join(SCHEMES)}")
    L = B
    while True:
        L += 1
        slope = math.sqrt(12 * (1 / B - 1 / L) / (L * (L * L - 1)))
        if 1 / L - slope * (L + 1) / 2 <= 0:
            return L


def cap_note(scheme, B, M_max=10, prune=0.01):
    """None when M_max does not bind the scheme's weights (Theorems 2 and 3 never read it),
    else one sentence that says so, with the M and the ESS (eq. (36)) of the optimum
    against those of the capped weights, and for Theorem 4 the TV factor (eq. (37)), the
    quantity it maximises. E.g. at B = 5: "M_max 10 binds: Theorem 5's optimum has M = 13
    and ESS 10.1 n, against 9.71 n at M = 10; raise --M-max to 13". The cap binds when
    M_max < uncapped_M(scheme, B); the optimum is then solved with M_max = uncapped_M and
    pruned alike, so its M may be smaller. Raises as policy_weights does."""
    capped = policy_weights(scheme, B, M_max, prune)
    need = uncapped_M(scheme, B)
    if not scheme.startswith("optimal-") or M_max >= need:
        return None
    best = policy_weights(scheme, B, need, prune)
    if np.array_equal(best, capped):
        return None
    ess = [f"{effective_sample_size(nu):.3g} n" for nu in (best, capped)]
    tv_factor = [f"{tv_change_factor(nu, B):.3g}" for nu in (best, capped)]
    M_best = f"M = {best.size}" + (f" ({need} before pruning)" if best.size < need else "")
    if scheme == "optimal-ess":
        has, against = f"{M_best} and ESS {ess[0]}", ess[1]
    else:
        has, against = f"{M_best}, TV factor {tv_factor[0]} and ESS {ess[0]}", f"{tv_factor[1]} and {ess[1]}"
    theorem = 5 if scheme == "optimal-ess" else 4
    return (f"M_max {M_max} binds: Theorem {theorem}'s optimum has {has}, against {against} at "
            f"M = {capped.size}; raise --M-max to {need}")


def clip_epsilon(eps_ppo, nu):
    """Lemma 4, eq. (31): eps_GePPO = eps_PPO / E_{i~nu}[i+1], so that the approximate
    bound on Theorem 1's penalty, the worst-case expected performance loss of an update,
    is PPO's.
    Why smaller: a sample of age i was drawn i updates ago. By the triangle inequality
    (eq. (29)) the expected TV distance, over the states of the policy that drew it,
    between that policy and the one this update makes is at most the sum of the i + 1
    updates' TV steps, each an expectation over that same policy's states d^{pi_{k-i}}
    (not over each update's own data); GePPO's updates bound each of those only approximately,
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
    parser.add_argument("--M-max", type=int, default=10, help="most prior policies for Theorems 4, 5 "
                        "(Theorem 5's optimum needs 3B - 2, Theorem 4's about 4B/3)")
    parser.add_argument("--eps-ppo", type=float, default=0.2, help="PPO's clip eps_PPO")
    parser.add_argument("--prune", type=float, default=0.01, help="drop optimal weights below this")
    args = parser.parse_args(argv)
    names = ("Theorem 2 (uniform, M=B)", "Theorem 3 (uniform, M=2B-1)",
             "Theorem 4 (optimal TV)", "Theorem 5 (optimal ESS)")
    try:
        results = [(name, policy_weights(scheme, args.B, args.M_max, args.prune))
                   for name, scheme in zip(names, SCHEMES)]
        eps = [clip_epsilon(args.eps_ppo, nu) for _, nu in results]
        notes = [cap_note(scheme, args.B, args.M_max, args.prune) for scheme in SCHEMES]
    except (ValueError, RuntimeError) as err:
        parser.error(str(err))
    print(f"B = {args.B}, M_max = {args.M_max}, eps_PPO = {args.eps_ppo}, prune = {args.prune}")
    print(f"{'weights':<28}  {'M':>2}  {'eps_GePPO':>9}  {'ESS/n':>6}  {'TV factor':>9}  nu")
    for (name, nu), e in zip(results, eps):
        print(f"{name:<28}  {nu.size:>2}  {e:>9.4f}  {effective_sample_size(nu):>6.3f}  "
              f"{tv_change_factor(nu, args.B):>9.4f}  {' '.join(f'{nu_i:.4f}' for nu_i in nu)}")
    for note in notes:          # after the table, so that its rows stay the table's
        if note:
            print(note)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
