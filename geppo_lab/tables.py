"""The results as text: the runs under a root read and summarised (load_run, summarise),
the Markdown tables of a summary (section, table: python -m geppo_lab.plot --table) and the results blocks
of README.md and docs/results.md that python -m geppo_lab.plot --readme refills (readme_blocks). The
statistics are stats.py's, the figures and the command line plot.py's: no matplotlib.
"""
import csv
import json
import math
import os
import re
import sys

import numpy as np

from geppo import ALGOS
from geppo_lab.rundir import upgrade_config, rounded, setting_text, variant, NOT_SETTINGS
from geppo_lab.stats import (BIN, WINDOW, RESAMPLES, LEVEL, EDGE, DEFAULT_WINDOWS, READ_EVERY, DRAWS, binned_curve,
                   authors_average, window_bins, run_windows, group_curve, reach_step, improvement, bootstrap,
                   bootstrap_improvement, bootstrap_mean_improvement, bootstrap_lead_change, mean_se, iqm,
                   improvement_probability, normalised_scores, draw_means)

LOOK = dict(zip(ALGOS, [("GePPO", "tab:blue"), ("PPO", "tab:orange"), ("PPO-Adapt", "tab:green")]))   # label, colour
BASELINES = ("ppo", "ppo-adapt")
KINDS = ("average", "final", "tv", "trend")       # table()'s sections, in order: README block kinds
EXTRA = ("headline", "draws", "reach", "robust")    # sections that README blocks and table(extra=True) (--extra) add after those
PAIRED = ("setting",)    # the section that table() adds when its runs hold a setting's two arms (setting_of), a README block kind
PAPER_SEEDS = 5          # seeds per algorithm and task in the paper's experiments
# GePPO's mean improvement over the paper's six tasks in average performance throughout training (its
# Appendix E), by policy: Figure 4's 64-64 and Figure 6's 400-300
PAPER_IMPROVEMENT = {(64, 64): {"ppo": 31.0, "ppo-adapt": 32.0}, (400, 300): {"ppo": 63.0, "ppo-adapt": 34.0}}


def load_run(d):
    """A run directory's config.json and progress.csv, or an error naming the directory."""
    count = lambda x, least: isinstance(x, int) and not isinstance(x, bool) and x >= least
    positive = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool) and 0 < x < math.inf
    checks = {"env": lambda x: isinstance(x, str), "algo": lambda x: isinstance(x, str), "seed": lambda x: count(x, 0),
              "n": lambda x: count(x, 1), "total_steps": lambda x: count(x, 1), "eps": positive}
    try:
        cfg = json.load(open(os.path.join(d, "config.json")))
        if not isinstance(cfg, dict):
            raise ValueError("config.json is not an object")
        for k, ok in {**checks, **({"eps_ppo": positive} if "eps_ppo" in cfg else {})}.items():
            if not ok(cfg.get(k)):
                raise ValueError(f"config.json's '{k}' is " + (f"{cfg[k]!r}" if k in cfg else "missing"))
        with open(os.path.join(d, "progress.csv")) as f:
            rows = list(csv.DictReader(f))
        if rows and None in rows[-1].values():      # a last line cut short by a crash: not yet logged
            rows.pop()
        col = {c: np.array([float(r[c]) if r.get(c) else np.nan for r in rows]) for c in ("steps", "return_mean", "tv")}
        for c in ("return_mean", "tv"):        # empty (NaN) is no episode or no update; infinite is no log of geppo.py's
            if np.isinf(col[c]).any():
                i = int(np.flatnonzero(np.isinf(col[c]))[0])
                raise ValueError(f"progress.csv's line {i + 2} has {c} {rows[i][c]}, not a finite number")
        steps = col["steps"]
        if not (np.isfinite(steps).all() and (steps == np.round(steps)).all() and (np.diff(steps) > 0).all()
                and steps.max(initial=0) < 1e15):
            raise ValueError("progress.csv's steps are not increasing whole numbers")
        minutes = float(rows[-1]["time"]) / 60 if rows else np.nan
        curve, tv = binned_curve(col["steps"], col["return_mean"]), binned_curve(col["steps"], col["tv"])
    except (OSError, ValueError, KeyError, TypeError, csv.Error) as e:
        raise SystemExit(f"error: {d} is not a run geppo.py wrote ({type(e).__name__}: {e}); "
                         "move it out from under the root, or plot a root that holds runs only")
    upgrade_config(cfg)
    steps = int(col["steps"][-1]) if rows else 0
    beta, M = cfg.get("beta", 0.5), cfg.get("M", len(cfg.get("nu", [1.0])))
    settings = {k: json.dumps(rounded(v), sort_keys=True) for k, v in cfg.items() if k not in NOT_SETTINGS}
    return {"dir": d, "env": cfg["env"], "algo": cfg["algo"], "variant": variant(cfg), "seed": cfg["seed"], "steps": steps,
            "settings": settings,
            "total": cfg["total_steps"], "n": cfg["n"], "finished": steps + cfg["n"] > cfg["total_steps"],
            "eps": cfg["eps"], "eps_ppo": cfg.get("eps_ppo", 0.2), "hidden_pi": cfg.get("hidden_pi", [64, 64]),
            "minutes": minutes, "curve": curve, "tv": tv, "beta": beta,
            "in_band": in_band(col["tv"][M - 1:], beta, cfg["eps"]),     # the updates on a full buffer
            "updates": (col["steps"], col["return_mean"])}      # per update: its steps and its batch's return


def in_band(tv, beta, eps):
    """The share of TV steps tv (eq. (27), one per update) inside the adaptive rate's band
    [beta eps/2, eps/2] (Figure 5), NaN for none; --report gives it per run, with the shares
    above and below."""
    tv = tv[np.isfinite(tv)]
    return float(np.mean((tv >= beta * eps / 2) & (tv <= eps / 2))) if tv.size else np.nan


def parse_seeds(tokens):
    """The seeds that --seeds names, sorted: each token a seed (7) or an inclusive range (0-4),
    so `--seeds 0-4` is seeds 0, 1, 2, 3 and 4 and `--seeds 0 2 5-9` eight seeds."""
    seeds = set()
    for t in tokens:
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", t)
        if not m or (m.group(2) and int(m.group(2)) < int(m.group(1))):
            raise SystemExit(f"error: --seeds {' '.join(tokens)}: '{t}' is neither a seed nor a range "
                             "low-high of seeds (give e.g. --seeds 0-4, or --seeds 0 2 5-9)")
        seeds.update(range(int(m.group(1)), int(m.group(2) or m.group(1)) + 1))
    return sorted(seeds)


def seeds_text(seeds):
    """Seeds as --seeds would name them, runs of consecutive seeds as ranges: [0, 1, 2, 3, 4, 7] -> '0-4 7'."""
    out, seeds = [], sorted(seeds)
    for i, x in enumerate(seeds):
        if i and x == seeds[i - 1] + 1:
            out[-1][1] = x
        else:
            out.append([x, x])
    return " ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in out)


def run_dirs(root):
    """The run directories (config.json and progress.csv) under root, sorted, symlinked
    directories followed (a root of links to runs elsewhere); each directory once, however
    many links lead to it, and a link back up the tree is not followed round."""
    seen, out = set(), []
    for d, subdirs, files in os.walk(root, followlinks=True):
        real = os.path.realpath(d)
        if real in seen:
            subdirs[:] = []
            continue
        seen.add(real)
        subdirs.sort()
        if {"config.json", "progress.csv"} <= set(files):
            out.append(d)
    return sorted(out)


def summarise(root, partial=False, only=None, seeds=None, subject="geppo", bases=BASELINES, variants=None):
    """The runs under root (a directory, or a list) grouped by (env, variant), with each group's
    per-seed metrics, and per env the subject's relative improvement in average return throughout
    training over each of bases and its bootstrap interval. A variant is rundir.variant's name but
    the settings every run tabled changes (float64 runs alone are 'geppo', 'ppo'), and runs of one
    that differ in a setting (n, total_steps, ...) get its value added: runs of different settings
    are never averaged together. variants: the variants to keep (default all). only: a list of
    envs to keep, in the order to table them (default every env under root, sorted); an env in it
    with no run under root is an error. seeds: the seeds to keep (parse_seeds; default every seed),
    so a table of seeds 0-4 stays one while more seeds are added beside them; a seed with no run is
    no error (each row says how many seeds it has), but seeds none of which has a run are."""
    roots = [root] if isinstance(root, str) else list(root)
    root = ", ".join(roots)
    if missing := [r for r in roots if not os.path.isdir(r)]:
        raise SystemExit(f"error: {missing[0]} is not a directory")
    runs = [load_run(d) for r in roots for d in run_dirs(r)]
    if seeds is not None:
        kept = [r for r in runs if r["seed"] in seeds]
        if runs and not kept:
            raise SystemExit(f"error: no runs of seeds {seeds_text(seeds)} under {root} "
                             f"(seeds there: {seeds_text({r['seed'] for r in runs})})")
        runs = kept
    if only:
        missing = [e for e in only if e not in {r["env"] for r in runs}]
        if missing:
            found = ", ".join(sorted({r["env"] for r in runs})) or "none"
            of = f" (seeds {seeds_text(seeds)})" if seeds is not None else ""
            raise SystemExit(f"error: no runs of {', '.join(missing)}{of} under {root} (envs there: {found})")
        runs = [r for r in runs if r["env"] in only]
    env_rank = (lambda e: only.index(e)) if only else (lambda e: 0)
    named = [r for r in runs if r["steps"] and (r["finished"] or partial)]
    shared = set.intersection(*(set(r["variant"].split(" ")[1:]) for r in named)) if named else set()
    groups = {}
    for r in named:           # what every run tabled changes names none of them
        r["variant"] = " ".join(x for x in r["variant"].split(" ") if x not in shared)
        groups.setdefault((r["env"], r["variant"]), []).append(r)
    for rs in groups.values():    # runs of one variant that differ in a setting, told apart by it
        for k in sorted(k for k in set().union(*(r["settings"] for r in rs)) if len({r["settings"].get(k) for r in rs}) > 1):
            for r in rs:
                r["variant"] += f" {k}=" + (setting_text(json.loads(r["settings"][k])) if k in r["settings"] else "none")
    order = lambda r: (env_rank(r["env"]), r["env"], ALGOS.index(r["algo"]) if r["algo"] in ALGOS else 9,
                       r["algo"], r["variant"], r["seed"])
    runs.sort(key=order)
    if variants and (missing := [v for v in variants if v not in {r["variant"] for r in named}]):
        raise SystemExit(f"error: no variant {missing[0]!r} under {root} (the variants there: "
                         f"{', '.join(sorted({r['variant'] for r in named}))})")
    groups = {}
    for r in runs:
        if r["steps"] and (r["finished"] or partial) and not np.isfinite(r["curve"]).any():
            print(f"note: {r['dir']} logs no finished episode, so it has no return to table or plot; left out",
                  file=sys.stderr)
        elif r["steps"] and (r["finished"] or partial):
            if variants is None or r["variant"] in variants:
                groups.setdefault((r["env"], r["variant"]), []).append(r)
    for (env, algo), rs in groups.items():   # a group's runs are seeds of one setting: each seed once
        if len({r["seed"] for r in rs}) < len(rs):
            raise SystemExit(f"error: the {env} {algo} runs under {root} are not one setting with distinct seeds "
                             f"({', '.join(r['dir'] for r in rs)}; a seed repeats); move all but one run of a seed "
                             "out from under the roots")
    # one set of windows for the whole table, from the shortest run in it (its total_steps, so a
    # partial run included with --partial does not shorten them)
    w = run_windows(min((r["total"] for rs in groups.values() for r in rs), default=None))
    table = {key: {"runs": rs, "average": [np.nanmean(r["curve"]) for r in rs],
                   "authors": [authors_average(*r["updates"], r["n"], w["trend"]) for r in rs],
                   "final": [np.nanmean(r["curve"][-window_bins(w["final"]):]) for r in rs],
                   "minutes": float(np.median([r["minutes"] for r in rs]))} for key, rs in groups.items()}
    imp, interval = {}, {}
    for env in envs(table):
        for base in bases:
            if (env, subject) in table and (env, base) in table:
                g, b = table[env, subject]["average"], table[env, base]["average"]
                imp.setdefault(env, {})[base] = improvement(g, b)
                interval.setdefault(env, {})[base] = bootstrap_improvement(g, b)
    return {"root": root, "groups": table, "partial": [r for r in runs if not r["finished"]],
            "partial_included": partial, "improvement": imp, "interval": interval, "seeds": seeds, "windows": w,
            "subject": subject, "bases": tuple(bases), "shared": sorted(shared)}


def envs(groups):
    return list(dict.fromkeys(e for e, _ in groups))


def env_runs(groups, env):
    """Every run of env, of any algorithm."""
    return [r for (e, _), g in groups.items() if e == env for r in g["runs"]]


def is_ant(env):
    return env.startswith("Ant-")


def fmt(x):
    m, se = mean_se(x)
    return f"{m:.1f} +- {se:.1f}" if se is not None else f"{m:.1f} (n=1)"


def fmt_interval(ci):
    return f"[{ci[0]:+.1f}, {ci[1]:+.1f}]" if ci else "(one seed: no interval)"


def mean_improvements(s, base, keep=lambda env: True):
    v = [imp[base] for env, imp in s["improvement"].items() if base in imp and keep(env)]
    return (float(np.mean(v)), len(v)) if v else (None, 0)


def tv_edges(runs, edge=EDGE):
    """'early -> late': the mean TV step per update (eq. (27)) over the first and the last `edge`
    steps of training (whole bins), mean over seeds: does the step hold or grow?"""
    k = max(edge // BIN, 1)
    early, late = (np.mean([np.nanmean(r["tv"][sl]) for r in runs]) for sl in (slice(0, k), slice(-k, None)))
    return f"{early:.4f} -> {late:.4f}"


def peak_end(runs, window=WINDOW):
    """'peak P at S; end E' of the mean-over-seeds return curve smoothed as in the figures (a
    trailing mean over `window` steps): end below peak is a return that declined in training."""
    x, m, _ = group_curve(runs, "curve", window)
    i = int(np.nanargmax(m))
    return f"peak {m[i]:.1f} at {x[i] / 1e6:.2f}M; end {m[-1]:.1f}"


def algorithms(groups):
    rank = lambda v: ALGOS.index(v.split(" ")[0]) if v.split(" ")[0] in ALGOS else 9
    return sorted({a for _, a in groups}, key=lambda v: (rank(v), v.split(" ")[0], v))


def label(variant):
    algo, _, changes = variant.partition(" ")
    return LOOK.get(algo, (algo,))[0] + (" " + changes if changes else "")


def section(s, kind):
    """One section of table(): its heading and its lines, for README block `kind` (KINDS)."""
    groups, names, w = s["groups"], envs(s["groups"]), s["windows"]
    algos = algorithms(groups)
    bases, me = [b for b in s["bases"] if any(b in imp for imp in s["improvement"].values())], label(s["subject"])
    ants = [e for e in names if is_ant(e)]
    out = []
    if kind == "average":
        out += ["| env | seeds | " + " | ".join(label(a) for a in algos)
                + "".join(f" | {me} vs {label(b)}" for b in bases) + " |", "|---" * (2 + len(algos) + len(bases)) + "|"]
        uneven = False
        for env in names:
            n = [len(groups[env, a]["runs"]) if (env, a) in groups else 0 for a in algos]
            uneven |= len(set(n)) > 1
            cells = [env, str(n[0]) if len(set(n)) == 1 else " / ".join(map(str, n))]
            cells += [fmt(groups[env, a]["average"]) if (env, a) in groups else "" for a in algos]
            for b in bases:
                v = s["improvement"].get(env, {})
                cells.append(f"{v[b]:+.1f} % {fmt_interval(s['interval'][env][b])}" if b in v else "")
            out.append("| " + " | ".join(cells) + " |")
        means = [("mean over envs", lambda env: True)]
        if ants and len(ants) < len(names):
            means.append((f"mean over envs without {', '.join(ants)}", lambda env: not is_ant(env)))
        for name, keep in means if bases else []:
            vals = [mean_improvements(s, b, keep) for b in bases]
            out.append(f"| **{name}** | |" + " |" * len(algos)
                       + "".join(f" **{m:+.1f} %** ({k} env{'s' * (k != 1)}) |" if k else " |" for m, k in vals))
        out.append("")
        if uneven:
            out += ["seeds: " + " / ".join(label(a) for a in algos) + " where they differ.", ""]
        for base in bases:
            m, k = mean_improvements(s, base)
            if k:
                line = f"Mean improvement of {me} over {label(base)}: {m:+.1f} % over {k} env{'s' * (k > 1)}"
                m2, k2 = mean_improvements(s, base, lambda env: not is_ant(env))
                if ants and k2:
                    line += f"; {m2:+.1f} % over {k2} without {', '.join(ants)}"
                out.append(line)
        return "## Average return throughout training", out
    if kind in ("final", "trend"):       # one cell per env and algorithm: its final return, or its peak and end
        cell = (lambda g: fmt(g["final"])) if kind == "final" else (lambda g: peak_end(g["runs"], w["trend"]))
        out += ["| env | " + " | ".join(label(a) for a in algos) + " |", "|---" * (1 + len(algos)) + "|"]
        out += [f"| {env} | " + " | ".join(cell(groups[env, a]) if (env, a) in groups else "" for a in algos) + " |"
                for env in names]
        return (f"## Final return (last {w['final']:,} steps)" if kind == "final"
                else "## Peak and end of the smoothed return"), out
    if kind == "tv":       # the early -> late means, then each algorithm's share of updates in its band
        share = lambda g: f"{100 * np.nanmean([r['in_band'] for r in g['runs']]):.1f} %"
        out += ["| env | eps_PPO/2 | eps_GePPO/2 | " + " | ".join(label(a) for a in algos) + " | "
                + " | ".join(f"{label(a)} in band" for a in algos) + " |", "|---" * (3 + 2 * len(algos)) + "|"]
        for env in names:
            runs = env_runs(groups, env)
            geppo = [r["eps"] / 2 for r in runs if r["algo"] == "geppo"]
            out.append(f"| {env} | {runs[0]['eps_ppo'] / 2:g} | {f'{geppo[0]:.4f}' if geppo else ''} | "
                       + " | ".join(tv_edges(groups[env, a]["runs"], w["edge"]) if (env, a) in groups else ""
                                    for a in algos) + " | "
                       + " | ".join(share(groups[env, a]) if (env, a) in groups else "" for a in algos) + " |")
        if len(names) > 1:
            means = [[np.nanmean([r["in_band"] for r in groups[env, a]["runs"]]) for env in names if (env, a) in groups]
                     for a in algos]
            out.append("| **mean over envs** | | |" + " |" * len(algos)
                       + "".join(f" **{100 * np.mean(m):.1f} %** |" for m in means))
        betas = sorted({r["beta"] for g in groups.values() for r in g["runs"]})
        out += ["", "In band: the share of the updates on a full buffer whose TV step lies in the adaptive rate's "
                f"band [beta eps/2, eps/2] (Figure 5; beta = {', '.join(f'{b:g}' for b in betas)}), each algorithm's "
                "own eps (plain PPO, which has no adaptive rate, against PPO-Adapt's band), mean over seeds; "
                "`python geppo.py --report RUN_DIR` gives a run's, with the shares above and below."]
        return f"## TV step per update (first and last {w['edge']:,} steps) and its share in the band", out
    extra = {"headline": (f"## Mean improvement over envs, with its {100 * LEVEL:g} % interval", headline),
             "draws": (f"## Experiments of the paper's {PAPER_SEEDS} seeds, drawn from these", draws),
             "reach": (f"## Samples to reach {label(reach_base(s))}'s final return (means over {w['final']:,} steps)", reach),
             "robust": (f"## Robust statistics: IQM and P({label(s['subject'])} > X) of the min-max normalised average "
                        "return", robust)}
    if kind in extra:
        return extra[kind][0], extra[kind][1](s)
    if kind == "setting":
        return f"## {label(s['subject'])}'s lead without and with {setting_of(s) or 'a setting'}", lead_change(s)
    raise ValueError(f"no section {kind!r}; the sections are {', '.join(KINDS + EXTRA + PAIRED)}")


def setting_of(s):
    """The setting (the change a variant's name adds, e.g. 'reset_every_batch=True') that the
    subject and at least one of its bases are tabled both without and with, or None if there is
    no such setting or more than one (settings_of): the two arms that lead_change sets side by side."""
    found = settings_of(s)
    return found[0] if len(found) == 1 else None


def settings_of(s):
    """Every setting the subject and at least one of its bases are tabled both without and with."""
    algos, me = set(algorithms(s["groups"])), s["subject"]
    return [c for c in sorted({a[len(me) + 1:] for a in algos if a.startswith(me + " ")}) if bases_of(s, c)]


def bases_of(s, c):
    """The bases tabled both without and with setting c, if the subject is too."""
    algos, me = set(algorithms(s["groups"])), s["subject"]
    both = lambda x: x in algos and f"{x} {c}" in algos
    return [b for b in s["bases"] if both(b)] if both(me) else []


def mean_lead(pairs):
    """The mean over envs of the improvement, (1/E) sum_e improvement(g_e, b_e), for pairs [(g_e, b_e), ...]
    of per-seed values, and its bootstrap interval (bootstrap_mean_improvement; for one env the env's own,
    bootstrap_improvement)."""
    return float(np.mean([improvement(g, b) for g, b in pairs])), bootstrap_mean_improvement(pairs)


def lead_change(s):
    """What a setting (setting_of) does to GePPO's lead: per env and as the mean over envs,
    GePPO's improvement over each baseline without the setting, with it (each with its bootstrap
    interval: bootstrap_improvement, bootstrap_mean_improvement) and the change in points, with
    it minus without (bootstrap_lead_change: every (env, algorithm, arm)'s seeds resampled
    independently), in average return throughout training and read off the authors' smoothed
    curves; then each algorithm with the setting against itself without (improvement), which
    says whose return the setting moves. Over the envs that have all the runs."""
    found = settings_of(s)
    if len(found) != 1:
        return ([f"More than one setting is tabled both without and with it ({', '.join(found)}): table the roots "
                 "of one setting at a time."] if found else
                [f"No setting is tabled both without and with it for {label(s['subject'])} and for a baseline."])
    c = found[0]
    groups, me, bases = s["groups"], s["subject"], bases_of(s, c)
    on = lambda x: f"{x} {c}"
    names = [e for e in envs(groups) if all((e, x) in groups and (e, on(x)) in groups for x in [me, *bases])]
    if not names:
        return [f"No env has runs of {', '.join(label(x) for x in [me, *bases])} both without and with {c}."]
    left_out = [e for e in envs(groups) if e not in names]
    fewest = min(len(groups[e, arm]["runs"]) for e in names for x in [me, *bases] for arm in (x, on(x)))
    pairs = lambda es, a, b, metric: [(groups[e, a][metric], groups[e, b][metric]) for e in es]
    def lead(value, ci, unit=" %"):
        return ("a baseline mean of 0: no improvement" if not np.isfinite(value) else
                f"{value:+.1f}{unit} " + (fmt_interval(ci) if ci else "(a side with one seed: no interval)"))
    def count(e, arm):       # the seeds of an arm's runs in env e, a range where its algorithms differ
        n = sorted({len(groups[e, arm(x)]["runs"]) for x in [me, *bases]})
        return f"{n[0]}" + (f"-{n[-1]}" if n[-1] > n[0] else "")
    # each env's row, then the mean over them: the same numbers of one env's pairs or of all envs' pairs
    rows = [(e, [e], f"{count(e, lambda x: x)} / {count(e, on)}") for e in names]
    rows.append((f"**mean over envs** ({len(names)})", names, ""))
    bold = lambda es, cell: f"**{cell}**" if es is names else cell
    out = []
    for metric, what in (("average", "Average return throughout training (the paper's metric)"),
                         ("authors", "Average return throughout training read off the authors' smoothed curves")):
        out += [f"{what}:", "", "| env | seeds without / with | "
                + " | ".join(f"{label(me)} vs {label(b)} without | with | change, points" for b in bases) + " |",
                "|---" * (2 + 3 * len(bases)) + "|"]
        for name, es, seeds in rows:
            cells = []
            for b in bases:
                off_, on_ = pairs(es, me, b, metric), pairs(es, on(me), on(b), metric)
                (l0, ci0), (l1, ci1) = mean_lead(off_), mean_lead(on_)
                cells += [bold(es, x) for x in (lead(l0, ci0), lead(l1, ci1),
                                                  lead(l1 - l0, bootstrap_lead_change(off_, on_), ""))]
            out.append(f"| {name} | {seeds + ' ' if seeds else ''}| " + " | ".join(cells) + " |")   # the mean's seeds: "| |"
        out.append("")
    algos = [me, *bases]
    out += [f"Each algorithm with {c} against itself without, average return throughout training:", "",
            "| env | " + " | ".join(f"{label(on(a))} vs {label(a)}" for a in algos) + " |", "|---" * (1 + len(algos)) + "|"]
    out += ["| " + " | ".join([name] + [bold(es, lead(*mean_lead(pairs(es, on(a), a, "average")))) for a in algos]) + " |"
            for name, es, _ in rows]
    out += ["", f"Without: the runs that leave the setting at its default; with: those that set {c}. The change is "
            f"the lead with it minus the lead without, in percentage points, and in brackets its {100 * LEVEL:g} % "
            f"bootstrap interval: {RESAMPLES:,} resamples, each (env, algorithm, arm)'s seeds drawn independently "
            "(four sets of runs per env; percentile interval), as are the leads' own"
            + (f"; with as few as {fewest} seeds on a side such an interval is too narrow (a side of two seeds "
               "resamples to three values), a sign rather than a bound" if 1 < fewest < PAPER_SEEDS else "")
            + ". The authors' smoothed curves: "
            f"the headline's second row (its return per update averaged over the trailing {s['windows']['trend']:,} "
            f"steps, read every {READ_EVERY:,} steps). The last table says whose return the setting moves: "
            f"({label(on(me))} - {label(me)}) / |{label(me)}| and the same for each baseline."
            + (f" Left out, as not every algorithm has runs in both arms there: {', '.join(left_out)}." if left_out else "")]
    return out


def robust(s):
    """Robust statistics of the average return throughout training (Agarwal et al., NeurIPS
    2021, "Deep RL at the edge of the statistical precipice"), over the envs with runs of every
    algorithm tabled: per algorithm the IQM (iqm) of all its runs' normalised scores
    (normalised_scores; all envs x seeds), and GePPO's probability of improvement over each
    other algorithm X, the mean over envs of improvement_probability(GePPO_e, X_e). Each with a
    95 % stratified bootstrap interval (bootstrap: each env's and algorithm's seeds resampled
    independently, rliable's stratified bootstrap), none if a stratum has a single seed."""
    groups, algos, me = s["groups"], algorithms(s["groups"]), s["subject"]
    names = [e for e in envs(groups) if all((e, a) in groups for a in algos)]
    if not names:
        return ["No env has runs of every algorithm."]
    z = normalised_scores(groups, names, algos)
    interval = lambda strata, statistic: (bootstrap(strata, statistic) if min(map(len, strata)) > 1 else None)
    show = lambda v, ci: f"{v:.2f} " + (f"[{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "(a single seed: no interval)")
    out = [f"| algorithm | runs | IQM | P({label(me)} > algorithm) |", "|---|---|---|---|"]
    for a in algos:
        strata = [z[e, a] for e in names]
        cells = [label(a), str(sum(map(len, strata))),
                 show(iqm(np.concatenate(strata)), interval(strata, lambda d: iqm(np.concatenate(d, 1), 1)))]
        if a != me and me in algos:
            pairs = [x for e in names for x in (z[e, me], z[e, a])]
            p = lambda d: np.mean([improvement_probability(d[i], d[i + 1]) for i in range(0, len(d), 2)], 0)
            cells.append(show(float(p(pairs)), interval(pairs, p)))
        else:
            cells.append("")
        out.append("| " + " | ".join(cells) + " |")
    out += ["", f"Score: a run's average return throughout training, min-max normalised per env over that env's runs "
            f"of {', '.join(map(label, algos))} (0: its lowest run, 1: its highest), in the {len(names)} "
            f"env{'s' * (len(names) != 1)} with runs of each. IQM: the interquartile mean, the mean of the middle half "
            f"of an algorithm's scores over all envs and seeds. P({label(me)} > X): per env the share of ({label(me)} run, X "
            f"run) pairs in which {label(me)}'s is the higher, ties counting one half, mean over envs. In brackets the "
            f"{100 * LEVEL:g} % stratified bootstrap interval: {RESAMPLES:,} resamples, each env's and algorithm's "
            "seeds drawn independently (percentile interval). After Agarwal et al. (NeurIPS 2021)."]
    return out


def reach_base(s):        # the variant whose final return reach() measures the subject against
    return "ppo" if "ppo" in s.get("bases", BASELINES) else s["bases"][0]


def reach(s):
    """Per env, PPO's final return (the mean over its seeds of the final table's return, the
    last w["final"] steps) and the samples GePPO needs to reach it: reach_step with the same
    window, and the share of PPO's run it saves, 1 - step / PPO's total_steps (the measure of
    the paper's main-text claim of 15 % to 77 % fewer samples than PPO to reach PPO's final
    performance); then the range of that share over the envs where GePPO reaches it."""
    groups, w, me, base = s["groups"], s["windows"], s["subject"], reach_base(s)
    names = [e for e in envs(groups) if (e, me) in groups and (e, base) in groups]
    if not names:
        return [f"No env has runs of {label(me)} and of {label(base)}."]
    out = [f"| env | {label(base)}'s final return | {label(me)} reaches it at | samples saved |", "|---|---|---|---|"]
    saved, totals = [], set()
    for env in names:
        ppo = groups[env, base]
        total = min(r["total"] for r in ppo["runs"])
        totals.add(total)
        step = reach_step(groups[env, me]["runs"], np.mean(ppo["final"]), w["final"])
        if step is not None:
            saved.append(100 * (1 - step / total))
        out.append(f"| {env} | {fmt(ppo['final'])} | " + (f"{step:,} | {saved[-1]:.1f} % |" if step is not None
                                                         else "not reached | |"))
    k = len(saved)
    reached = f"({k} of {len(names)} env{'s' * (len(names) != 1)} reach{'es' * (k == 1)} it)"
    spread = f"**{min(saved):.1f} % to {max(saved):.1f} %** " if k > 1 else f"**{saved[0]:.1f} %** " if k else ""
    out.append(f"| **range over envs** | | | {spread}{reached} |")
    run = f"{totals.pop():,} steps" if len(totals) == 1 else "steps (its total_steps)"
    out += ["", f"{label(base)}'s final return: the mean over its seeds of the return of its last {w['final']:,} steps. {label(me)} "
            "reaches it at the first step (to the 10,000-step bin) where the mean over its seeds of the return, "
            f"smoothed by a trailing mean over the same {w['final']:,} steps, is at least that; samples saved: "
            f"1 - that step / {label(base)}'s {run}."]
    return out


def headline(s):
    """The headline: GePPO's improvement over each baseline averaged over envs, (1/E) sum_e
    improvement(GePPO_e, base_e), in average return throughout training (the average table's
    mean rows, the same numbers), in the same read off the authors' smoothed curves
    (authors_average; over every env) and in final return, over every env and without Ant,
    each with the bootstrap interval of that mean (bootstrap_mean_improvement: every env's and
    algorithm's seeds resampled independently)."""
    groups, names, w, me = s["groups"], envs(s["groups"]), s["windows"], s["subject"]
    bases = [b for b in s["bases"] if any((e, me) in groups and (e, b) in groups for e in names)]
    if not bases:
        return [f"No env has runs of {label(me)} and of a baseline: no improvement to average."]
    ants = [e for e in names if is_ant(e)]
    keeps = [("", lambda env: True)]
    if ants and len(ants) < len(names):
        keeps.append((f", without {', '.join(ants)}", lambda env: not is_ant(env)))
    out = ["| mean over envs | " + " | ".join(f"{label(me)} vs {label(b)}" for b in bases) + " |",
           "|---" * (1 + len(bases)) + "|"]
    for metric, name, rows in (("average", "average return throughout training", keeps[:1]),
                               ("authors", "average return throughout training, the authors' smoothed curves",
                                keeps[:1]),
                               ("average", "average return throughout training", keeps[1:]),
                               ("final", f"final return (last {w['final']:,} steps)", keeps)):
        for suffix, keep in rows:
            cells = []
            for b in bases:
                pairs = [(groups[e, me][metric], groups[e, b][metric]) for e in names
                         if keep(e) and (e, me) in groups and (e, b) in groups]
                if not pairs:
                    cells.append("")
                    continue
                m, ci = mean_lead(pairs)
                cells.append(f"{m:+.1f} % " + (fmt_interval(ci) if ci else "(a side with one seed: no interval)")
                             + f" ({len(pairs)} env{'s' * (len(pairs) != 1)})")
            out.append(f"| {name}{suffix} | " + " | ".join(cells) + " |")
    out += ["", f"In brackets the {100 * LEVEL:g} % bootstrap interval of the mean over envs: {RESAMPLES:,} "
            "resamples, each env's and algorithm's seeds drawn independently (percentile interval). Average "
            "return throughout training: the mean of a run's 10,000-step bins; the authors' smoothed curves: "
            f"its return per update averaged over the trailing {w['trend']:,} steps (fewer at the start), read "
            f"every {READ_EVERY:,} steps and averaged, as the authors' plot code draws the paper's figures "
            "(plot_utils.py)."]
    return out


def draws(s, k=PAPER_SEEDS, count=DRAWS):
    """Experiments of the paper's k seeds, drawn from at least k: per baseline, `count` draws of
    GePPO's mean improvement over envs in average return throughout training and in the same read
    off the authors' smoothed curves (the headline's first two rows), each from k of every (env,
    algorithm)'s seeds (draw_means), drawn without replacement (k distinct runs, as an experiment
    has; from more than k seeds only) and, apart, with replacement; against the paper's mean
    improvement for the runs' policy (PAPER_IMPROVEMENT): the share of draws that reach it, and
    the middle 95 % of the draws of the first metric. So it says how often this code, run as the
    paper ran it, would have given the paper's number."""
    groups, names, me = s["groups"], envs(s["groups"]), s["subject"]
    bases = [b for b in s["bases"] if any((e, me) in groups and (e, b) in groups for e in names)]
    if not bases:
        return [f"No env has runs of {label(me)} and of a baseline: no improvement to draw."]
    pairs = lambda b, metric: [(groups[e, me][metric], groups[e, b][metric]) for e in names
                               if (e, me) in groups and (e, b) in groups]
    sizes = sorted({len(x) for b in bases for pair in pairs(b, "average") for x in pair})
    if sizes[0] < k:
        return [f"Drawing {k} seeds (the paper's count) needs at least {k} seeds of every algorithm in every env "
                f"(more than {k} to draw them without replacement); the fewest here are {sizes[0]}."]
    policies = {tuple(r["hidden_pi"]) for g in groups.values() for r in g["runs"]}
    policy = policies.pop() if len(policies) == 1 else None
    paper = PAPER_IMPROVEMENT.get(policy) if me == "geppo" else None       # the paper's are GePPO's over PPO's
    paper = paper if paper and all(b in paper for b in bases) else None
    seeds = f"{sizes[0]}" if len(sizes) == 1 else f"{sizes[0]} to {sizes[-1]}"
    row = lambda name, cell: f"| {name} | " + " | ".join(cell(b) for b in bases) + " |"
    hows = ((False, "without replacement"), (True, "with replacement"))[sizes[0] == k:]   # k of k: the runs themselves
    means = {(metric, replace): {b: draw_means(pairs(b, metric), k, count, replace=replace) for b in bases}
             for metric in ("average", "authors") for replace, _ in hows}
    out = [row(f"{k} of each env's and algorithm's {seeds} seeds, drawn {count:,} times", lambda b: f"{label(me)} vs {label(b)}"),
           "|---" * (1 + len(bases)) + "|"]
    if paper:
        out.append(row("the paper's mean improvement over its six tasks", lambda b: f"{paper[b]:+.0f} %"))
        for metric, of in (("average", ""), ("authors", ", the authors' smoothed curves")):
            for replace, how in hows:
                out.append(row(f"draws that reach it{of}: {how}",
                               lambda b: f"{100 * np.mean(means[metric, replace][b] >= paper[b]):.1f} %"))
    for replace, how in hows:
        out.append(row(f"middle {100 * LEVEL:g} % of the draws' means: {how}", lambda b: "{:+.1f} % to {:+.1f} %".format(
            *np.percentile(means["average", replace][b], [50 * (1 - LEVEL), 50 * (1 + LEVEL)]))))
    E = len(pairs(bases[0], "average"))
    n = sizes[0]
    if n > k:
        spread = (f"Drawn without replacement, {k} distinct runs as in an experiment, the draws share runs and spread "
                  f"less than independent {k}-seed experiments would (a standard deviation about "
                  f"{np.sqrt((n - k) / n):.2f} of theirs, from {n} seeds); drawn with replacement, about "
                  f"{np.sqrt((n - 1) / n):.2f}")
    else:
        spread = (f"From {k} seeds, {k} drawn without replacement are those runs themselves, so the draws are with "
                  f"replacement only: resamples of these runs (the bootstrap), centred on their own mean, that spread "
                  f"about {np.sqrt((k - 1) / k):.2f} of independent {k}-seed experiments")
    if paper:       # draws that spread too little reach a number beyond their centre too rarely, one short of it too often
        below = [np.median(means["average", True][b]) < paper[b] for b in bases]
        errs = "understates" if all(below) else "overstates" if not any(below) else "misstates"
        which = "the first share" if n > k else "the share"
        spread += (f": {which} {errs} their chance of reaching the paper's number"
                   + (" (the draws' centre lies " + ("below" if all(below) else "above" if not any(below) else
                      "below it for some baselines and above it for others") + " it)")
                   + (", the second is nearer it" if n > k else "") + ". A share's Monte Carlo error at "
                   f"{count:,} draws is under {50 / np.sqrt(count):.1f} points (one standard error). The paper's numbers: "
                   f"its Appendix E, for the {'-'.join(map(str, policy))} policy.")
    else:
        spread += (". The paper reports no mean improvement for this policy." if me == "geppo" else
                   f". The paper reports no number for {label(me)} to reach.")
    out += ["", f"Each draw takes {k} of the seeds of every env and algorithm, each (env, algorithm) independently, "
            f"and computes {label(me)}'s mean improvement over the {E} env{'s' * (E != 1)} in average return throughout "
            "training and read off the authors' smoothed curves (the headline's first two rows): "
            + (f"the result of a {k}-seed experiment made with this code. " if n > k else
               f"what a {k}-seed experiment made with this code might give. ") + spread]
    return out


def markdown(lines):
    """Lines joined, blank lines never more than one in a row."""
    return re.sub(r"\n{3,}", "\n\n", "\n".join(lines))


def table(s, title=None, extra=False):
    """The Markdown results of a summarise() result: the sections of KINDS (section), with extra those
    of EXTRA too (left out by default so that the tables made before them, results/*.md, stay as they
    were), then per env each algorithm's per-seed numbers, steps reached and wall time. The windows are
    s["windows"] (run_windows): the defaults, or a quarter of a shorter run."""
    groups, names, w, me = s["groups"], envs(s["groups"]), s["windows"], label(s["subject"])
    k = window_bins(w["final"])
    cut = w["length"] is not None and any(w[x] != v for x, v in DEFAULT_WINDOWS.items())
    out = [f"# {title or 'Results: ' + s['root']}", "",
           "Average return throughout training: mean over all 10,000-step bins of the training return (the paper's "
           f"metric); final return: mean of the last {f'{k} bins' if k > 1 else 'bin'} ({w['final']:,} steps); "
           "mean +- standard error over seeds. "
           f"{me} vs a baseline: ({me} - baseline) / |baseline| of the means over seeds, and in brackets its 95 % "
           f"bootstrap interval over seeds ({RESAMPLES:,} resamples of each algorithm's seeds, drawn independently; "
           "percentile interval). TV step per update: the mean of eq. (27)'s TV distance per update over the first "
           f"and the last {w['edge']:,} steps, mean over seeds, beside the targets. Peak and end: the mean-over-seeds "
           f"return curve smoothed as in the figures (a trailing mean over {w['trend']:,} steps, in whole bins), its "
           "highest value, where, and its last."
           + (f" These windows are cut to a quarter of the shortest run ({w['length']:,} steps), in whole bins "
              f"(at least one); full-length runs get {DEFAULT_WINDOWS['final']:,}, {DEFAULT_WINDOWS['edge']:,} and "
              f"{DEFAULT_WINDOWS['trend']:,}." if cut else "")
           + (f" Seeds {seeds_text(s['seeds'])} only (--seeds)." if s["seeds"] is not None else "")
           + (f" Every run here has {', '.join(s['shared'])}, which the names leave out." if s.get("shared") else ""), ""]
    for kind in KINDS + EXTRA * extra + PAIRED * (setting_of(s) is not None):
        heading, lines = section(s, kind)
        out += [heading, ""] + lines + [""]
    out += ["## Per env and seed", ""]
    for env in names:
        out += [f"### {env}", "", "| algorithm | seeds | steps reached | average return | final return | "
                "per seed: average return | wall time, median (minutes) |", "|---|---|---|---|---|---|---|"]
        for (e, algo), g in groups.items():
            if e == env:
                st = sorted({r["steps"] for r in g["runs"]})
                steps = f"{st[0]:,}" + (f" - {st[-1]:,}" if len(st) > 1 else "")
                n_partial = sum(not r["finished"] for r in g["runs"])
                steps += f" ({n_partial} partial)" if n_partial else ""
                seeds = ", ".join(f"{r['seed']}: {a:.1f}" for r, a in zip(g["runs"], g["average"]))
                minutes = f"{g['minutes']:.{1 if g['minutes'] >= 10 else 2}f}"
                out.append(f"| {label(algo)} | {len(g['runs'])} | {steps} | {fmt(g['average'])} | "
                           f"{fmt(g['final'])} | {seeds} | {minutes} |")
        out.append("")
        for base, v in s["improvement"].get(env, {}).items():
            n_g, n_b = len(groups[env, s["subject"]]["runs"]), len(groups[env, base]["runs"])
            ci = s["interval"][env][base]
            out += [f"{me} over {label(base)}: {v:+.1f} % in average return throughout training "
                    f"(({me} - {label(base)}) / |{label(base)}|); "
                    + (f"95 % bootstrap interval over seeds {fmt_interval(ci)} %" if ci else "no bootstrap interval")
                    + f" ({n_g} and {n_b} seeds)", ""]
    if s["partial"]:
        out += [f"Partial runs ({'included' if s['partial_included'] else 'left out; --partial includes them'}):"]
        out += [f"- {r['env']} {r['algo']} seed {r['seed']}: {r['steps']:,} of {r['total']:,} steps ({r['dir']})"
                for r in s["partial"]]
    return markdown(out).rstrip("\n") + "\n"


README_BLOCK = re.compile(r"(<!-- geppo_lab\.plot (\S+(?: (?!--|: )\S+)*)((?: --(?:envs|seeds)(?: (?!--)[^ :]+)+)*) : ("
                          + "|".join(KINDS + EXTRA + PAIRED) + ") -->\n)"
                         r"(.*?)(<!-- end -->)", re.S)


def block_options(text):
    """The --envs and --seeds of a README block's command, as {"envs": [...] or None, "seeds": [...] or None}."""
    options, flag = {"envs": None, "seeds": None}, None
    for token in text.split():
        if token.startswith("--"):
            flag = token[2:]
            if options[flag] is not None:
                raise SystemExit(f"error: a README block gives {token} twice: <!-- geppo_lab.plot ...{text} : ... -->")
            options[flag] = []
        else:
            options[flag].append(token)
    if options["seeds"] is not None:
        options["seeds"] = parse_seeds(options["seeds"])
    return options


def readme_blocks(text):
    """text with every block `<!-- geppo_lab.plot ROOT [ROOT ...] [--envs ENV ...] [--seeds 0-4 ...] : KIND -->`
    (KIND: one of KINDS + EXTRA + PAIRED) ... `<!-- end -->` (README.md's results) refilled with that
    section of table() for those runs (those envs, in that order; those seeds, see parse_seeds;
    without --envs or --seeds, every one), read from the logs under the ROOTs (split at spaces: a
    root's path holds none), tabled together as plot's ROOT ROOT ... tables them: so the README's
    numbers are the shipped logs', never typed by hand. Blocks of the same runs (ROOTs, --envs and
    --seeds) share one summarise(). A block without its end marker (or a header it does not parse)
    is refused, naming its line, before anything is refilled."""
    blocks = list(README_BLOCK.finditer(text))
    heads = [h.start() for h in re.finditer(r"<!-- geppo_lab\.plot ", text)]
    whole = {m.start() for m in blocks if "<!-- geppo_lab.plot " not in m.group(5)}
    for start in heads:            # a block cut short would be refilled over the prose and blocks after it
        if start not in whole:
            line = text.count("\n", 0, start) + 1
            raise SystemExit(f"error: the results block at line {line} ({text[start:].splitlines()[0]}) is not whole: "
                             "it has no <!-- end --> before the next block or the end of the file, or its header is "
                             "not one geppo_lab.plot writes; mend it (the file is left as it was)")
    summaries = {}
    def fill(m):
        options = block_options(m.group(3))
        key = (m.group(2), tuple(options["envs"] or ()), tuple(options["seeds"] or ()))
        if key not in summaries:
            summaries[key] = summarise(m.group(2).split(), only=options["envs"], seeds=options["seeds"])
        _, lines = section(summaries[key], m.group(4))
        return m.group(1) + markdown(lines).strip("\n") + "\n" + m.group(6)
    return README_BLOCK.sub(fill, text)
