"""Learning curves (the paper's Figures 1 and 4), TV step per update (Figure 5)
and the results tables, from the run directories under ROOT (any depth).

    python -m geppo_lab.plot runs/sweep                      # ROOT/<env>_return.png and ROOT/<env>_tv.png
    python -m geppo_lab.plot runs/sweep --table              # also print the tables (--md FILE: write them too)
    python -m geppo_lab.plot runs/sweep --table --no-plots   # the tables alone: needs only numpy and scipy
    python -m geppo_lab.plot results/runs --table --no-plots --envs HalfCheetah-v4 Hopper-v4 --title "Main" --md main.md
    python -m geppo_lab.plot results/runs --table --no-plots --seeds 0-4    # seeds 0 to 4 only (also: --seeds 0 2 5-9)
    python -m geppo_lab.plot results/runs --table --no-plots --extra        # also: headline interval, five-seed draws, ...
    python -m geppo_lab.plot runs/sweep --out figs --window 100000 --partial
    python -m geppo_lab.plot --readme README.md              # refill the README's results tables from the shipped logs
    python -m geppo_lab.plot results/runs runs/theorem3 --seeds 0-4 --table --no-plots --base geppo   # a variant vs GePPO
    python -m geppo_lab.plot results/runs results/runs_protocol --table --no-plots   # also: the lead without and with a setting

Runs are grouped by (env, variant) from config.json, a group's runs its seeds; a variant is
the algorithm and the settings it changes ("geppo weights=uniform-2b-1", tables.summarise).
A run's curve bins progress.csv by steps (bins of 10,000; see binned_curve).
Plots smooth it with a trailing mean over --window steps (default 204,800 =
2048 x 100, the window of the authors' plot_utils.py, or a quarter of a shorter
run), taken as whole bins (window_bins), over the bins so far while the window
fills (a grey band marks those steps), and shade half a standard error over
seeds, as the paper does.
Average return throughout training (the paper's metric) is the mean over all
bins of the unsmoothed curve; final return the mean of the last 5 bins. The
headline adds the same average read off curves drawn as the authors' are
(authors_average), which is how the paper's figure is most likely read. Each
window (final return's 50,000 steps, the TV table's 100,000 at each end, the
smoothing) is cut to a quarter of a shorter run (run_window), and the tables'
headings and the figures' titles say the window used.
GePPO's improvement over a baseline is (GePPO - base) / |base| of the means
over seeds, with a 95 % percentile bootstrap interval over seeds beside it
(bootstrap_improvement, by scipy.stats.bootstrap); --extra (and README blocks of
kind headline, draws, reach, robust) adds the mean over envs with its interval,
five-seed experiments drawn from more seeds against the paper's number (draws),
the samples GePPO needs to reach PPO's final return, and IQM and probability of
improvement (robust). Roots that hold GePPO and a baseline both without and with one
setting (results/runs and results/runs_protocol: reset_every_batch) add GePPO's lead
in each arm and its change in points, with its interval (section setting).
Runs short of their total_steps are listed as partial and left out unless
--partial is given. The tables are Markdown, to paste as they are. Only
drawing needs matplotlib (pip install matplotlib).
Here: the figures and the command line; the runs read, the tables and the README
blocks are tables.py's, the statistics stats.py's.
"""
import argparse
import os
import sys

from geppo_lab.rundir import file_name
from geppo_lab.stats import BIN, WINDOW, window_bins, run_window, group_curve
from geppo_lab.tables import (LOOK, EXTRA, README_BLOCK, BASELINES, summarise, parse_seeds, table, readme_blocks, envs,
                              env_runs, label as label_of)


def steps_label(x, pos=None):
    """An axis tick in readable steps: 0, 500, 20k, 250k, 1M, 1.5M (a matplotlib FuncFormatter)."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:g}{suffix}"
    return f"{x:g}"


def band_edges(runs):
    """The TV figure's lines (Figure 5), {value: ([symbols], upper)}: both edges of each algorithm's
    band [beta eps/2, eps/2], eps_PPO/2 always (PPO's target, and Lemma 4's for GePPO) and GePPO's
    eps_GePPO/2 and beta eps_GePPO/2 when it is there, PPO's and PPO-Adapt's lower edge beta eps_PPO/2
    when they are (plain PPO has no adaptive rate, and is drawn against PPO-Adapt's band); edges of
    one value share a line, dotted when it is an upper edge, dashed when a lower one alone."""
    edges = {}
    def add(value, symbol, upper):
        symbols, was_upper = edges.setdefault(round(value, 12), ([], False))
        if symbol not in symbols:
            symbols.append(symbol)
        edges[round(value, 12)] = (symbols, was_upper or upper)
    for r in runs:
        add(r["eps_ppo"] / 2, "$\\epsilon_{PPO}/2$", True)
    for r in runs:
        if r["algo"] == "geppo":
            add(r["eps"] / 2, "$\\epsilon_{GePPO}/2$", True)
    for r in runs:
        geppo = r["algo"] == "geppo"
        add(r.get("beta", 0.5) * (r["eps"] if geppo else r["eps_ppo"]) / 2,
            f"$\\beta\\epsilon_{{{'GePPO' if geppo else 'PPO'}}}/2$", False)
    return edges


def plot(s, out, window=None):
    """One PNG per env of the training return and one of the TV step per update, smoothed as the
    module's docstring says (group_curve; window None: WINDOW cut by run_window to the env's shortest
    run), the window in the title, steps in k and M. The grey band's end, where the window is full,
    bends a curve's slope: that is the smoothing, not learning."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker
    except ImportError:
        raise SystemExit("geppo_lab.plot: drawing needs matplotlib: pip install matplotlib "
                         "(the table alone needs only numpy: --table --no-plots)")
    os.makedirs(out, exist_ok=True)
    for env in envs(s["groups"]):
        runs = env_runs(s["groups"], env)
        w = window or run_window(WINDOW, min(r["total"] for r in runs))
        bins = window_bins(w)
        sizes = {"-".join(map(str, r["hidden_pi"])) for r in runs}
        policy = "" if sizes == {"64-64"} else f", policy {', '.join(sorted(sizes))}"     # Appendix E's is 400-300
        for what, name, ylabel in (("curve", "return", "training return"), ("tv", "tv", "TV distance per update")):
            fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=150)
            for (e, variant), g in s["groups"].items():
                if e == env:
                    x, m, h = group_curve(g["runs"], what, w)
                    label, color = label_of(variant), LOOK.get(variant, (None, None))[1]
                    line, = ax.plot(x, m, color=color, marker="o" if len(x) < 3 else None,
                                    label=f"{label} (n={len(g['runs'])})")
                    if h is not None:
                        ax.fill_between(x, m - h, m + h, color=line.get_color(), alpha=0.25, lw=0)
            if what == "tv":
                targets = band_edges(runs)
                for t, (symbols, upper) in targets.items():
                    ax.axhline(t, ls=":" if upper else "--", color="0.25", lw=1.2)
                    # at the right end, just above its line (a lower edge alone: just below, so that labels of
                    # close edges part), on a white ground: the curves start near the targets (where the legend
                    # is too) and may cross the label
                    ax.annotate(f"{' = '.join(symbols)} = {t:g}", (1, t), xycoords=("axes fraction", "data"),
                                fontsize=10, xytext=(-4, 3 if upper else -3), textcoords="offset points", ha="right",
                                va="bottom" if upper else "top", color="0.2",
                                bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.85))
                lo, hi = ax.get_ylim()
                ax.set_ylim(min(lo, min(targets) - 0.08 * (hi - lo)),      # room for the labels inside
                            max(hi, max(targets) + 0.08 * (hi - lo)))
            if bins > 1:       # the trailing mean's window still filling: the curve's slope changes where it is full
                ax.axvspan(0, bins * BIN, color="0.5", alpha=0.12, lw=0,
                           label=f"to {steps_label(bins * BIN)}: mean of all steps so far")
            smoothing = f"trailing mean over {bins * BIN:,} steps" if bins > 1 else "unsmoothed"
            ax.set_title(f"{env}{policy}\nmean over seeds, $\\pm$1/2 SE, {smoothing}", fontsize=10, loc="left")
            ax.set_xlabel("environment steps", fontsize=11)
            ax.set_ylabel(ylabel, fontsize=11)
            ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(steps_label))   # 250k, 1M: no 1e6 offset
            ax.grid(alpha=0.25)
            ax.legend(fontsize=9, loc="upper left" if what == "tv" else "best")   # tv: clear of the edges' labels, right
            fig.tight_layout()
            path = os.path.join(out, f"{file_name(env)}_{name}.png")
            fig.savefig(path)
            plt.close(fig)
            print(f"wrote {path}")


def figure_dir(root, results=os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results")):
    """The figures' default place: root, or runs/figures/ROOT for a root in results/ (tracked by git)."""
    real, results = os.path.realpath(root), os.path.realpath(results)
    inside = os.path.commonpath([real, results]) == results
    return os.path.join("runs", "figures", os.path.relpath(real, os.path.dirname(results))) if inside else root


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m geppo_lab.plot", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", nargs="*", help="directories holding run directories (config.json + progress.csv), at any "
                   "depth; the runs of all of them are tabled together")
    p.add_argument("--out", help="where the PNGs go (default ROOT; for a root under the repository's results/, "
                   "which git tracks, runs/figures/ROOT)")
    p.add_argument("--window", type=int, metavar="STEPS",
                   help=f"steps of the plots' trailing mean (default {WINDOW:,}, the authors', or a quarter of a "
                        f"shorter run; taken as whole "
                        f"bins of {BIN:,}: {WINDOW:,} -> {window_bins(WINDOW)} bins; {BIN:,} = no smoothing)")
    p.add_argument("--table", action="store_true", help="print the results tables (and write them to --md)")
    p.add_argument("--extra", action="store_true", help="--table also makes the sections "
                   f"{', '.join(EXTRA)}: GePPO's mean improvement over envs with its interval, five-seed "
                   "experiments drawn from more seeds against the paper's number, the samples GePPO needs to "
                   "reach PPO's final return, and robust statistics (IQM and probability of improvement)")
    p.add_argument("--md", metavar="FILE", help="where --table writes the Markdown (default: printed only, so that no "
                   "shipped table is overwritten)")
    p.add_argument("--envs", nargs="+", metavar="ENV",
                   help="only these envs, tabled and plotted in this order (default: every env under ROOT)")
    p.add_argument("--seeds", nargs="+", metavar="SEED",
                   help="only these seeds: seeds and inclusive ranges, e.g. --seeds 0-4 or --seeds 0 2 5-9 "
                        "(default: every seed under ROOT)")
    p.add_argument("--base", nargs="+", metavar="VARIANT", help="table --variant against these variants only (default: "
                   "GePPO against ppo ppo-adapt, every variant tabled), named as config.json makes them: geppo, "
                   "'geppo weights=uniform-2b-1' (see tables.summarise)")
    p.add_argument("--variant", metavar="VARIANT", help="the variant compared with the bases (default geppo; with "
                   "--base, the one variant under the roots that is not a base, or the one that changes a setting)")
    p.add_argument("--title", help="the tables' heading (default 'Results: ROOT')")
    p.add_argument("--no-plots", action="store_true", help="no PNGs (no matplotlib needed)")
    p.add_argument("--partial", action="store_true", help="include runs that have not reached their total steps "
                   "(a group's curves are then cut to its shortest run, and final return mixes horizons)")
    p.add_argument("--readme", metavar="FILE", help="refill FILE's results blocks (see readme_blocks) from the "
                   "runs they name, and exit")
    args = p.parse_args(argv)
    if args.readme:
        if not os.path.isfile(args.readme):
            p.error(f"--readme {args.readme}: no such file")
        text = open(args.readme).read()
        refilled = readme_blocks(text)             # all of it first: an error leaves the file as it was
        with open(args.readme + ".tmp", "w") as f:
            f.write(refilled)
        os.replace(args.readme + ".tmp", args.readme)
        return print(f"{args.readme}: {len(README_BLOCK.findall(text))} results blocks refilled")
    if not args.root:
        p.error("give ROOT, the directory of the runs (or --readme FILE)")
    for flag, path in (("--out", args.out), ("--md", args.md and os.path.dirname(args.md))):
        if path and os.path.exists(path) and not os.path.isdir(path):
            p.error(f"{flag} {path} is a file; give a directory")
    if args.md and (os.path.isdir(args.md) or args.md.endswith(os.sep)):
        p.error(f"--md {args.md} is a directory; give the Markdown file to write, e.g. {os.path.join(args.md, 'results.md')}")
    if args.window is not None and args.window < BIN:
        p.error(f"--window is in environment steps, at least one bin ({BIN:,}: no smoothing); "
                f"the authors' is {WINDOW:,}")
    seeds = args.seeds and parse_seeds(args.seeds)
    subject, bases = args.variant or "geppo", args.base or BASELINES
    if args.base and not args.variant:      # the one variant there that is no base, or the one that changes a setting
        others = sorted({v for _, v in summarise(args.root, args.partial, args.envs, seeds, bases=())["groups"]} - set(bases))
        if len(others) != 1 and len(others := [v for v in others if " " in v]) != 1:
            p.error(f"--base {' '.join(bases)}: say which of the variants {', '.join(others)} to compare, with --variant")
        subject = others[0]
    s = summarise(args.root, args.partial, args.envs, seeds, subject, bases, (args.base or args.variant) and [subject, *bases])
    if not s["groups"]:
        p.error(f"no {'' if args.partial else 'finished '}runs (config.json + progress.csv) under {', '.join(args.root)}"
                + ("" if args.partial or not s["partial"] else f"; {len(s['partial'])} partial: try --partial"))
    if args.table:
        text = table(s, args.title, args.extra)
        print(text)
    if args.table and args.md:
        path = args.md
        try:
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
            with open(path, "w") as f:
                f.write(text)
        except OSError as e:
            p.error(f"cannot write {path}: {e.strerror or e}; give --md a path you can write")
        print(f"wrote {path}")
    if not args.no_plots:
        plot(s, args.out or (figure_dir(args.root[0]) if len(args.root) == 1 else os.path.join("runs", "figures")),
             args.window)


def run(argv=None):
    """main, with a Ctrl-C said as one line (--readme's file is written whole or not at
    all, and --md's is the tables' own), and a console pipe that closed (`| head`) quiet."""
    try:
        return main(argv)
    except KeyboardInterrupt:
        sys.exit("\ninterrupted")
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())     # Python's own flush at exit must not fail either
        sys.exit(1)


if __name__ == "__main__":
    run()
