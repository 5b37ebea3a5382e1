"""The statistics: pure functions of arrays of returns (a run's logged steps and returns,
its binned curves, per-seed values, and the run and group dicts of them that
tables.summarise makes), from a run's binned curve to the bootstrap intervals; what each
number means is in plot.py's docstring (python -m geppo_lab.plot --help). No file read and no text made
(tables.py), no figure drawn (plot.py).
"""
import inspect

import numpy as np
import scipy.stats

BIN = 10_000
WINDOW = 2048 * 100      # the authors' plot smoothing, in steps (plot_utils.py, --window)
RESAMPLES = 10_000       # bootstrap resamples of the seeds
LEVEL = 0.95             # the bootstrap interval's coverage
FINAL = 50_000           # steps at the end of training that final return averages
EDGE = 100_000           # steps at each end of training that the TV table averages
DEFAULT_WINDOWS = {"final": FINAL, "edge": EDGE, "trend": WINDOW}      # of a full-length run; see run_windows
SHARE = 4                # a window is at most 1/SHARE of a shorter run (run_window)
READ_EVERY = 5_000       # steps between the readings of the authors' curves (plot_utils.py, --interval)
DRAWS = 100_000          # five-seed experiments drawn from the shipped seeds (draws)


def binned_curve(steps, values, bin_size=BIN, total=None):
    """Bin j = mean of the non-NaN values of the rows with j*bin_size < steps <= (j+1)*bin_size,
    for j < ceil(total / bin_size) (total: the last row's steps by default). Empty bins take
    the previous bin's value (NaN before the first value and after the last row)."""
    steps, values = np.asarray(steps, float), np.asarray(values, float)
    nb = int(np.ceil((steps.max() if total is None else total) / bin_size)) if len(steps) else 0
    j = np.maximum(np.ceil(steps / bin_size).astype(int) - 1, 0)
    ok = (j < nb) & ~np.isnan(values)
    sums, counts = np.bincount(j[ok], values[ok], nb), np.bincount(j[ok], minlength=nb)
    curve = np.full(nb, np.nan)
    for b in range(min(j.max() + 1, nb) if len(j) else 0):
        curve[b] = sums[b] / counts[b] if counts[b] else (curve[b - 1] if b else np.nan)
    return curve


def smooth(x, window):
    """Trailing moving average over `window` bins (fewer at the start), NaNs left out."""
    ok = ~np.isnan(x)
    c, k = (np.concatenate([[0], np.cumsum(y)]) for y in (np.where(ok, x, 0), ok))
    i = np.arange(len(x))
    lo = np.maximum(i + 1 - window, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (c[i + 1] - c[lo]) / (k[i + 1] - k[lo])


def authors_average(steps, returns, n, window=WINDOW, every=READ_EVERY):
    """Average return throughout training read off a curve drawn as the authors' plot code draws
    the paper's (plot_utils.py at 1bfe1fe, aggregate_sim and plot.py): each update's return (the
    mean over the episodes its batch logs; NaN if none, left out) averaged over a trailing
    window of int(window / n) updates, n steps each (204,800 steps: 200 GePPO updates of 1,024,
    100 PPO updates of 2,048), over the updates so far while fewer have been made; read at steps
    0, every, 2 every, ... up to the last update's steps, each reading the first update whose
    steps reach it; the mean of those readings. The trailing mean counts early updates in up to
    a window's worth of readings and the last ones in fewer, so it weighs early training more
    than the mean of the bins (summarise's "average") does."""
    steps, returns = np.asarray(steps, float), np.asarray(returns, float)
    curve = smooth(returns, max(int(window / n), 1))
    return float(np.nanmean(curve[np.searchsorted(steps, np.arange(0, steps[-1] + 1, every))]))


def window_bins(steps, bin_size=BIN):
    """The trailing window of `steps` environment steps in whole bins: floor(steps / bin_size),
    at least 1. A window that is not a multiple of the bin is cut down to the bins it covers
    whole, as the authors' int(window / batch size) cuts it to whole batches: 204,800 steps
    make 20 bins of 10,000 (200,000 steps); 10,000 (or less) makes one bin, no smoothing."""
    return max(int(steps) // bin_size, 1)


def run_window(steps, total):
    """A window of `steps` environment steps for runs of `total` steps: window_bins(steps) bins,
    but never more than a 1/SHARE (a quarter) of the run, in whole bins and at least one; given
    back in steps, `steps` itself when it fits (so the authors' 204,800 keeps its name). A
    1,000,000-step run keeps every default (a quarter is 250,000); a 200,000-step run's final
    return and TV ends take 50,000 steps, a 20,000-step run's one bin, 10,000."""
    bins = min(window_bins(steps), max(int(total) // SHARE // BIN, 1))
    return steps if bins == window_bins(steps) else bins * BIN


def run_windows(total):
    """The tables' windows, in steps, for runs of `total` steps (None: the defaults): final
    return's (FINAL), the TV table's at each end (EDGE), the peak-and-end smoothing (WINDOW),
    each cut by run_window; and `length`, total itself."""
    return {"length": total, **{k: v if total is None else run_window(v, total) for k, v in DEFAULT_WINDOWS.items()}}


def group_curve(runs, what, window):
    """x (steps at each bin's end), the mean over seeds and half its standard error (None for
    one seed) of the runs' `what` curves ("curve" or "tv"), each cut to the group's shortest and
    smoothed by a trailing mean over `window` steps (window_bins)."""
    L = min(len(r[what]) for r in runs)
    y = np.array([smooth(r[what][:L], window_bins(window)) for r in runs])
    half_se = 0.5 * scipy.stats.sem(y, axis=0) if len(y) > 1 else None
    return (np.arange(L) + 1) * BIN, y.mean(0), half_se


def reach_step(geppo_runs, target, window):
    """The first step at which GePPO's return curve, the mean over seeds smoothed by a trailing
    mean over `window` steps (group_curve: fewer bins at the start), is at least `target`,
    to the bin (the step at the bin's end); None if it never is."""
    x, m, _ = group_curve(geppo_runs, "curve", window)
    hit = np.flatnonzero(m >= target)                  # NaN (no return logged yet) never reaches
    return int(x[hit[0]]) if hit.size else None


def improvement(g, b):
    """GePPO's relative improvement in % of the mean over seeds: 100 (mean g - mean b) / |mean b|
    (= 100 (mean g / mean b - 1) for a positive baseline); NaN when mean b is 0."""
    g, b = np.mean(g), np.mean(b)
    return 100 * (g - b) / abs(b) if b else np.nan


def bootstrap(samples, statistic, resamples=RESAMPLES, level=LEVEL, seed=0):
    """The percentile bootstrap interval (lo, hi) of statistic(samples), by scipy.stats.bootstrap
    (method "percentile", vectorised). Each array in `samples` (an algorithm's per-seed values in
    one env: a stratum) is resampled with replacement to its own size, independently of the
    others (SciPy's unpaired resampling of several samples): a (resamples, len) array of draws per
    sample, drawn in the order given from a Generator seeded afresh with `seed`, so an interval is
    reproducible call to call. statistic takes the list of resampled (resamples, len) arrays and
    gives one value per resample; the interval is the (1 - level)/2 and (1 + level)/2 quantiles
    of those (linear interpolation, as np.percentile's default)."""
    rng = np.random.default_rng(seed)
    seeded = {"rng": rng} if "rng" in _BOOTSTRAP_KEYWORDS else {"random_state": rng}     # SciPy < 1.15: random_state
    with np.errstate(divide="ignore", invalid="ignore"):       # a resampled baseline mean of 0: inf, as improvement's NaN
        ci = scipy.stats.bootstrap([np.asarray(x, float) for x in samples], lambda *drawn, axis=-1: statistic(list(drawn)),
                                   n_resamples=resamples, confidence_level=level, method="percentile",
                                   vectorized=True, **seeded).confidence_interval
    return float(ci.low), float(ci.high)


_BOOTSTRAP_KEYWORDS = set(inspect.signature(scipy.stats.bootstrap).parameters)


def bootstrap_improvement(g, b, resamples=RESAMPLES, level=LEVEL, seed=0):
    """The percentile bootstrap interval (lo, hi), in %, of improvement(g, b) over seeds (bootstrap():
    GePPO's seeds and the baseline's resampled independently, as different runs whose seed numbers
    are not paired, GePPO's drawn first), so an env's interval does not depend on which other envs
    are tabled. None if either side has fewer than 2 seeds: one seed resamples to itself."""
    return bootstrap_mean_improvement([(g, b)], resamples, level, seed)


def bootstrap_mean_improvement(pairs, resamples=RESAMPLES, level=LEVEL, seed=0):
    """The percentile bootstrap interval (lo, hi), in %, of the mean over envs of GePPO's
    improvement, (1/E) sum_e improvement(g_e, b_e), for pairs [(g_e, b_e), ...] of per-seed
    values: every (env, algorithm)'s seeds resampled independently (bootstrap(), in the order
    g_1, b_1, g_2, b_2, ...; for one env this is bootstrap_improvement). None if any side of any
    env has fewer than 2 seeds, as there. The draws follow the envs' order, so the same envs in
    another order (--envs) give another interval, as good, that differs by the Monte Carlo error
    of 10,000 resamples (a few tenths of a percent on the shipped logs)."""
    pairs = [(np.asarray(g, float), np.asarray(b, float)) for g, b in pairs]
    if not pairs or min(min(len(g), len(b)) for g, b in pairs) < 2:
        return None
    return bootstrap([x for pair in pairs for x in pair], _mean_improvement, resamples, level, seed)


def _mean_improvement(drawn):
    """Per resample, the mean over envs of improvement(g_e, b_e): drawn is [g_1, b_1, g_2, b_2,
    ...], each a (resamples, seeds) array."""
    gs, bs = drawn[0::2], drawn[1::2]
    return np.mean([100 * (g.mean(1) - b.mean(1)) / np.abs(b.mean(1)) for g, b in zip(gs, bs)], 0)


def bootstrap_lead_change(without, with_, resamples=RESAMPLES, level=LEVEL, seed=0):
    """The percentile bootstrap interval (lo, hi), in points, of what a setting does to GePPO's
    lead: the mean over envs of improvement(g_e, b_e) with it (with_, pairs [(g_e, b_e), ...] of
    per-seed values) minus the same without it (without; the same envs in the same order). Every
    (env, algorithm, arm)'s seeds resampled independently (bootstrap(), in the order of without's
    g_1, b_1, ..., then with_'s), as four sets of runs per env, none paired with another. None if
    any side of any env has fewer than 2 seeds."""
    arms = [[(np.asarray(g, float), np.asarray(b, float)) for g, b in pairs] for pairs in (without, with_)]
    if not arms[0] or len(arms[0]) != len(arms[1]) or min(len(x) for arm in arms for p in arm for x in p) < 2:
        return None
    E = 2 * len(arms[0])
    change = lambda drawn: _mean_improvement(drawn[E:]) - _mean_improvement(drawn[:E])
    return bootstrap([x for arm in arms for p in arm for x in p], change, resamples, level, seed)


def mean_se(x):
    """Mean and standard error (scipy.stats.sem: std with ddof=1 / sqrt(count)) over seeds; se is
    None for one seed."""
    x = np.asarray(x, float)
    return x.mean(), (float(scipy.stats.sem(x)) if len(x) > 1 else None)


def iqm(x, axis=-1):
    """The interquartile mean (Agarwal et al., 2021): scipy.stats.trim_mean(x, 0.25) along axis,
    the mean of the middle half of x's values, floor(n/4) of the n cut from each end of the
    sorted values (rliable's IQM). Half the values decide it, so one outlying seed moves it less
    than the mean, while it uses more of the runs than the median."""
    return scipy.stats.trim_mean(x, 0.25, axis=axis)


def improvement_probability(x, y):
    """P(X > Y) of two algorithms' runs in one env, the Mann-Whitney form: the mean over all
    pairs (i, j) of [x_i > y_j] + 1/2 [x_i = y_j], which is scipy.stats.mannwhitneyu's U of x
    over len(x) len(y) (the last axis of each holds the runs, any axes before it are resamples;
    its p-value, unused, by the cheap asymptotic method). Ranks only: a monotone normalisation
    leaves it unchanged."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    return scipy.stats.mannwhitneyu(x, y, axis=-1, method="asymptotic").statistic / (x.shape[-1] * y.shape[-1])


def normalised_scores(groups, names, algos):
    """Each run's average return throughout training, min-max normalised per env:
    (x - min) / (max - min) over that env's runs of every algorithm in algos (0: the env's
    lowest run, 1: its highest), so that envs of different return scales can be pooled; an env
    whose runs are all equal scores 1/2. {(env, algo): array over seeds}."""
    out = {}
    for env in names:
        every = np.concatenate([groups[env, a]["average"] for a in algos])
        lo, hi = every.min(), every.max()
        for a in algos:
            x = np.asarray(groups[env, a]["average"], float)
            out[env, a] = (x - lo) / (hi - lo) if hi > lo else np.full(len(x), 0.5)
    return out


def draw_means(pairs, k, count=DRAWS, seed=0, replace=False):
    """`count` draws of the mean over envs of improvement(g_e[S], b_e[T]) for pairs [(g_e, b_e),
    ...] of per-seed values, each S and T k of that side's seeds: without replacement (the
    first k of a uniform random permutation) or with, every (env, algorithm) independently,
    from a Generator seeded afresh with `seed`, in the order g_1, b_1, g_2, b_2, ..."""
    rng = np.random.default_rng(seed)
    def drawn(x):
        x = np.asarray(x, float)
        pick = rng.integers(0, len(x), (count, k)) if replace else np.argsort(rng.random((count, len(x))), 1)[:, :k]
        return x[pick].mean(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.mean([100 * (gm - bm) / np.abs(bm) for gm, bm in ((drawn(g), drawn(b)) for g, b in pairs)], 0)
