"""weights.py: the policy weights against Theorems 2-5's closed forms and KKT
conditions, Lemma 4's clip, pruning, and its command line."""
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize

import weights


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
