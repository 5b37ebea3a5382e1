"""stats.py: the binned curve and its smoothing, the windows, the bootstrap intervals
against enumerations, the IQM and the probability of improvement, the average read off
the authors' smoothed curves and the draws of a few seeds, each by hand."""
import itertools

import numpy as np
import pytest

from geppo_lab import stats

from geppo_lab.tests.helpers import NAN, PAIRS, brute_force_draws


def test_binned_curve_by_hand():
    # bins of 10,000: (0, 10000] (10000, 20000] (20000, 30000] (30000, 40000]
    steps = [2048, 4096, 6144, 8192, 10000, 12288, 14336, 32768, 34816]
    values = [NAN, 10, 20, NAN, 30, 40, NAN, 50, NAN]
    # bin 0: mean(10, 20, 30) (10000 belongs to bin 0); bin 1: 40; bin 2 empty: 40 again; bin 3: 50
    np.testing.assert_allclose(stats.binned_curve(steps, values), [20, 40, 40, 50])
    np.testing.assert_allclose(stats.binned_curve(steps, values, total=20000), [20, 40])
    np.testing.assert_allclose(stats.binned_curve(steps, values, total=60000), [20, 40, 40, 50, NAN, NAN])
    np.testing.assert_allclose(stats.binned_curve(steps, values, bin_size=5000), [10, 25, 40, 40, 40, 40, 50])
    # no value yet: NaN until the first one, then forward-filled
    np.testing.assert_allclose(stats.binned_curve([5000, 15000, 25000, 45000], [NAN, NAN, 7, NAN]), [NAN, NAN, 7, 7, 7])
    assert len(stats.binned_curve([], [])) == 0


def test_smooth_is_a_trailing_mean():
    np.testing.assert_allclose(stats.smooth(np.array([1.0, 2, 3, 4]), 2), [1, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(stats.smooth(np.array([1.0, 2, 3, 4]), 10), [1, 1.5, 2, 2.5])
    np.testing.assert_allclose(stats.smooth(np.array([NAN, 2, 4]), 2), [NAN, 2, 3])


def exact_bootstrap(g, b):
    """Every equally likely bootstrap resample, enumerated: len(g)**len(g) ordered draws of GePPO's
    seeds times len(b)**len(b) of the baseline's, and the improvement of each, sorted."""
    return np.sort([round(100 * (np.mean(gs) - np.mean(bs)) / abs(np.mean(bs)), 9)
                    for gs in itertools.product(g, repeat=len(g)) for bs in itertools.product(b, repeat=len(b))])


def test_bootstrap_interval_by_enumeration():
    # every seed alike: every resample is the point itself
    assert stats.bootstrap_improvement([150.0] * 3, [100.0] * 4) == pytest.approx((50, 50))
    # 2 and 2 seeds: the lowest improvement, both GePPO draws its worst seed and both PPO draws its best,
    # has probability 1/4 x 1/4 = 6.25 % > 2.5 %, so it is the interval's lower end; the highest the upper
    assert stats.bootstrap_improvement([100, 200], [50, 150]) == pytest.approx((100 * (100 / 150 - 1), 100 * (200 / 50 - 1)))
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
    assert stats.bootstrap_improvement(g, b) == pytest.approx(expect)
    # a negative baseline: (GePPO - base) / |base|, as the point estimate
    assert stats.bootstrap_improvement([100, 200], [-100, -300]) == pytest.approx((100 * (1 + 100 / 300), 100 * (1 + 200 / 100)))
    assert stats.bootstrap_improvement([1.0], [1.0, 2.0]) is None and stats.bootstrap_improvement([1.0, 2.0], [3.0]) is None
    # the same resampling written out: a fresh Generator(0), GePPO's draws first, then the baseline's
    # (five seeds each, as in results/: 5**5 x 5**5 resamples, so the percentiles fall between distinct values)
    g = np.array([2571.4, 2965.4, 2746.0, 2511.9, 3118.8])
    b = np.array([2735.9, 2401.3, 2545.9, 2525.1, 2428.0])
    rng = np.random.default_rng(0)
    gi, bi = rng.integers(0, 5, (10_000, 5)), rng.integers(0, 5, (10_000, 5))
    imp = [100 * (g[gi[r]].mean() - b[bi[r]].mean()) / abs(b[bi[r]].mean()) for r in range(10_000)]
    assert stats.bootstrap_improvement(g, b) == pytest.approx(tuple(np.percentile(imp, [2.5, 97.5])), rel=1e-12)
    assert stats.bootstrap_improvement(g, b) == stats.bootstrap_improvement(g, b)      # reproducible call to call


def test_bootstrap_interval_is_too_narrow_at_few_seeds_as_the_readme_says():
    """The README's warning, measured: with equal algorithms (normal per-seed returns, sd
    10 % of the mean) the 95 % percentile interval leaves 0 out in about a third of the
    comparisons at two seeds a side, a fifth at three, a tenth at five and 7 % to 8 % at ten, not 5 %."""
    rng = np.random.default_rng(0)
    for k, (low, high) in {2: (0.27, 0.37), 3: (0.16, 0.25), 5: (0.08, 0.14), 10: (0.045, 0.1)}.items():
        g, b = rng.normal(1000, 100, (2, 1000, k))
        left_out = np.mean([not lo <= 0 <= hi for lo, hi in
                            (stats.bootstrap_improvement(x, y, seed=i) for i, (x, y) in enumerate(zip(g, b)))])
        assert low < left_out < high, (k, left_out)


def test_a_window_is_in_steps_and_whole_bins_and_smooths_a_groups_curve():
    assert [stats.window_bins(w) for w in (204_800, 200_000, 29_999, 10_000, 1)] == [20, 20, 2, 1, 1]
    runs = [{"curve": np.arange(30.0) + 10 * seed} for seed in (0, 1)]        # the bins of two 300,000-step runs
    x, m, h = stats.group_curve(runs, "curve", stats.WINDOW)
    assert x[0] == 10_000 and x[-1] == 300_000
    # bin 25 (steps 250,000 to 260,000): the mean of bins 6-25 of seed 0 (15.5) and of seed 1 (25.5);
    # near the start, the bins there are (bin 3: the mean of 0-3)
    assert m[25] == pytest.approx(20.5) and m[3] == pytest.approx(6.5)
    np.testing.assert_allclose(h, 0.5 * np.std([10, 0], ddof=1) / np.sqrt(2))
    np.testing.assert_allclose(stats.group_curve(runs, "curve", 10_000)[1], np.arange(30.0) + 5)   # unsmoothed
    assert stats.group_curve(runs[:1], "curve", 10_000)[2] is None


def test_run_window_is_at_most_a_quarter_of_the_run():
    """A window is never more than a quarter of the run, in whole bins and at least one; a
    full-length run keeps every default, and the authors' 204,800 steps keep their name."""
    assert [stats.run_window(50_000, t) for t in (1_000_000, 200_000, 100_000, 60_000, 20_000, 5_000)] == \
        [50_000, 50_000, 20_000, 10_000, 10_000, 10_000]
    assert [stats.run_window(stats.WINDOW, t) for t in (1_000_000, 819_200, 200_000)] == [204_800, 204_800, 50_000]


def test_bootstrap_mean_improvement_written_out():
    """The bootstrap interval of the mean over envs of GePPO's improvement: for one env
    bootstrap_improvement's, for two the draws written out, each env's and algorithm's seeds
    resampled independently; none where a side has one seed."""
    # one env: the same draws as bootstrap_improvement, so the same interval
    g, b = [2571.4, 2965.4, 2746.0, 2511.9, 3118.8], [2735.9, 2401.3, 2545.9, 2525.1, 2428.0]
    assert stats.bootstrap_mean_improvement([(g, b)]) == stats.bootstrap_improvement(g, b)
    # two envs written out: a fresh Generator(0), draws in the order g1, b1, g2, b2
    g2, b2 = [10.0, 30.0, 20.0], [10.0, 12.0]
    rng = np.random.default_rng(0)
    draws = [np.asarray(x)[rng.integers(0, len(x), (10_000, len(x)))].mean(1) for x in (g, b, g2, b2)]
    mean = (100 * (draws[0] - draws[1]) / draws[1] + 100 * (draws[2] - draws[3]) / draws[3]) / 2
    assert stats.bootstrap_mean_improvement([(g, b), (g2, b2)]) == pytest.approx(tuple(np.percentile(mean, [2.5, 97.5])),
                                                                                rel=1e-12)
    assert stats.bootstrap_mean_improvement([(g, b), ([1.0], b2)]) is None          # one seed: no interval


def test_stratified_bootstrap_of_the_mean_over_envs_by_enumeration():
    """bootstrap_mean_improvement (scipy.stats.bootstrap, each side of each env resampled on its
    own) against every equally likely resample enumerated: its ends are the exact 2.5 % and
    97.5 % quantiles where those fall on values of the distribution held with some margin."""
    pairs = [([100.0, 200], [50.0, 150]), ([10.0, 30], [10.0, 12])]     # 4 x 4 x 4 x 4 resamples, equally likely
    sides = [[np.mean(c) for c in itertools.product(x, repeat=len(x))] for pair in pairs for x in pair]
    v = np.sort([np.mean([100 * (c[i] - c[i + 1]) / c[i + 1] for i in (0, 2)]) for c in itertools.product(*sides)])
    expect = []
    for q in (0.025, 0.975):
        x = v[np.searchsorted(np.arange(1, len(v) + 1) / len(v), q)]
        # three standard errors (0.16 % at 10,000 resamples) from q on both sides, so the percentile lands on x
        assert np.mean(v < x) < q - 0.005 and np.mean(v <= x) > q + 0.005
        expect.append(x)
    assert stats.bootstrap_mean_improvement(pairs) == pytest.approx(expect)


def test_iqm_and_probability_of_improvement_by_hand():
    """The IQM and the probability of improvement (Agarwal et al., 2021) against numbers by hand."""
    rng = np.random.default_rng(1)
    for n in range(1, 14):                                   # floor(n/4) cut from each end of the sorted values
        x = rng.normal(size=(3, n))
        np.testing.assert_allclose(stats.iqm(x, 1), np.sort(x, 1)[:, n // 4:n - n // 4].mean(1))
    assert stats.iqm(np.array([5.0, 0, 1, 2, 3, 4, 100, -50])) == pytest.approx(2.5)     # mean of 1, 2, 3, 4
    # pairs (1, 2), (1, 2), (2, 2), (2, 2), (3, 2), (3, 2): 0 + 0 + 1/2 + 1/2 + 1 + 1 over 6
    assert stats.improvement_probability([1.0, 2, 3], [2.0, 2]) == pytest.approx(0.5)


def authors_curve_reading(steps, returns, n, window, every=5_000):
    """The authors' plot code at 1bfe1fe, transcribed (plot_utils.py, aggregate_sim, and
    plot.py's x = np.arange(0, timesteps + 1, interval)), on a run's cumulative steps and per-update
    returns, timesteps its last step; then the mean of the curve's readings."""
    window = int(window / n)                                             # open_and_aggregate's window_batch
    x = np.arange(0, steps[-1] + 1, every)
    x_filter = np.argmax(np.expand_dims(steps, 1) >= np.expand_dims(x, 0), 0)
    data_totsmooth = np.convolve(returns, np.ones(window), "full")[:-(window - 1)]
    len_totsmooth = np.convolve(np.ones_like(returns), np.ones(window), "full")[:-(window - 1)]
    return np.mean((data_totsmooth / len_totsmooth)[x_filter])


def test_authors_average_reads_the_curve_the_authors_plot_code_draws():
    # by hand: 2,048-step updates, a window of 4,096 steps = 2 updates; the NaN update (no episode ended) is
    # left out of its windows: smoothed [10, 15, 20, 40, 45]; read at 0, 5,000 and 10,000 steps, the updates
    # ending at 2,048, 6,144 and 10,240: (10 + 20 + 45) / 3
    steps, returns = np.array([2048, 4096, 6144, 8192, 10240.0]), np.array([10, 20, np.nan, 40, 50.0])
    assert stats.authors_average(steps, returns, 2048, window=4096) == pytest.approx(25)
    # the authors' code transcribed, on GePPO's and PPO's batches and the default 204,800 steps: 200 and 100 updates
    rng = np.random.default_rng(0)
    for n in (1024, 2048):
        steps = n * np.arange(2, 1_000_000 // n + 1.0)                   # the warm-up batch counted, as here
        returns = np.cumsum(rng.normal(3, 10, len(steps)))
        assert stats.authors_average(steps, returns, n) == pytest.approx(
            authors_curve_reading(steps, returns, n, stats.WINDOW), rel=1e-12)
        # and a plain loop: the mean of the last int(204,800 / n) updates up to the first that reaches each reading
        k, readings = int(204_800 / n), []
        for x in range(0, int(steps[-1]) + 1, 5_000):
            j = int(np.flatnonzero(steps >= x)[0])
            readings.append(returns[max(0, j - k + 1):j + 1].mean())
        assert stats.authors_average(steps, returns, n) == pytest.approx(np.mean(readings), rel=1e-12)


def test_draw_means_are_draws_of_k_seeds_with_and_without_replacement():
    """draw_means against every draw enumerated: the share that reaches a target and the
    quantiles, to the Monte Carlo error of 100,000 draws, with replacement and without (which
    differ here by far more than that error)."""
    for replace in (False, True):
        exact = brute_force_draws(PAIRS, 2, replace)
        drawn = stats.draw_means(PAIRS, 2, 100_000, replace=replace)
        assert drawn.shape == (100_000,) and set(np.round(drawn, 9)) <= set(np.round(exact, 9))   # only possible values
        for target in (20.0, 31.0, 40.0):
            assert np.mean(drawn >= target) == pytest.approx(np.mean(exact >= target), abs=0.006)
        np.testing.assert_allclose(np.percentile(drawn, [10, 50, 90]), np.percentile(exact, [10, 50, 90]), atol=1.0)
    without, with_ = brute_force_draws(PAIRS, 2, False), brute_force_draws(PAIRS, 2, True)
    assert abs(np.mean(without >= 40) - np.mean(with_ >= 40)) > 0.04        # the two are told apart
    # all of a side's seeds drawn without replacement: always the full means
    full = stats.draw_means(PAIRS, 4, 1_000)
    np.testing.assert_allclose(full, np.mean([100 * (np.mean(g) - np.mean(b)) / np.mean(b) for g, b in PAIRS]))
    assert (stats.draw_means(PAIRS, 2, 1_000, seed=3) == stats.draw_means(PAIRS, 2, 1_000, seed=3)).all()
