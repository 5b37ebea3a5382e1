"""plot.py: the figures (the return and the TV step, their smoothing, titles and
axes) and the command line, which never needs matplotlib for a table."""
import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from geppo_lab import plot
from geppo_lab import stats
from geppo_lab import tables

from geppo_lab.tests.helpers import HERE, run, fake_run, make_fake_sweep, write_run, tool, repo_env


def test_plot_window_is_in_steps(tmp_path, capsys):
    with pytest.raises(SystemExit):
        plot.main([str(tmp_path), "--no-plots", "--window", "10"])     # bins, as --window once took
    assert "--window is in environment steps" in capsys.readouterr().err


def test_plot_table_cli_needs_no_matplotlib(tmp_path):
    make_fake_sweep(str(tmp_path))
    code = ("import sys; from geppo_lab import plot; plot.main([sys.argv[1], '--table', '--no-plots']); "
            "assert 'matplotlib' not in sys.modules")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=HERE, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "150.0 +- 50.0" in out.stdout
    assert not (tmp_path / "results.md").exists()           # printed only: --md FILE writes it
    # without matplotlib the table still works and drawing says what to install
    code = "import sys; sys.modules['matplotlib'] = None; from geppo_lab import plot; plot.main([sys.argv[1], '--table'])"
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=HERE, capture_output=True, text=True)
    assert out.returncode == 1 and "150.0 +- 50.0" in out.stdout and "pip install matplotlib" in out.stderr


def test_plot_draws_both_figures_and_names_a_wide_policy(tmp_path, monkeypatch):
    """Each env's two figures, the return and the TV step (eq. (27)) with the targets
    eps_PPO/2 and eps_GePPO/2 and the band's lower edge beta eps_GePPO/2 as lines, each curve
    the group's smoothed one; a policy
    other than 64-64 named in the title."""
    figure = pytest.importorskip("matplotlib.figure", reason="drawing needs matplotlib")
    titles, drawn = [], {}
    def savefig(fig, path):
        ax = fig.axes[0]
        titles.append((os.path.basename(path), ax.get_title("left").split("\n")[0]))
        drawn[path] = [(tuple(line.get_xdata()), tuple(line.get_ydata())) for line in ax.get_lines()]
    monkeypatch.setattr(figure.Figure, "savefig", savefig)
    fake_run(str(tmp_path / "default"), "Hopper-v4", "geppo", 0, [5.0, 7.0, 6.0, 9.0, 8.0, 4.0])
    s = tables.summarise(str(tmp_path / "default"))
    plot.plot(s, str(tmp_path), window=20000)
    (g,) = s["groups"].values()
    for name, what, targets in (("return", "curve", []), ("tv", "tv", [0.1, 0.05, 0.025])):
        x, m, _ = stats.group_curve(g["runs"], what, 20000)
        curve, *lines = drawn[str(tmp_path / f"Hopper-v4_{name}.png")]
        assert curve == (tuple(x), tuple(m)) and [y[0] for _, y in lines] == targets     # axhline: y twice
    assert drawn[str(tmp_path / "Hopper-v4_tv.png")][0][1][-1] == pytest.approx((0.05 + 0.06) / 2)
    fake_run(str(tmp_path / "own"), "mymodule:My/Env-v0", "geppo", 0, [1.0] * 6)     # a file name, not a path
    plot.plot(tables.summarise(str(tmp_path / "own")), str(tmp_path))
    assert str(tmp_path / "mymodule+My~Env-v0_tv.png") in drawn     # rundir.file_name: one to one
    titles.clear()
    for seed in (0, 1):
        d = fake_run(str(tmp_path / "wide"), "Hopper-v4", "ppo", seed, [1.0] * 6)
        cfg = json.load(open(os.path.join(d, "config.json")))
        json.dump(dict(cfg, hidden_pi=[400, 300], hidden_v=[64, 64]), open(os.path.join(d, "config.json"), "w"))
    plot.plot(tables.summarise(str(tmp_path / "default")), str(tmp_path))
    plot.plot(tables.summarise(str(tmp_path / "wide")), str(tmp_path))
    assert titles == [("Hopper-v4_return.png", "Hopper-v4"), ("Hopper-v4_tv.png", "Hopper-v4"),
                      ("Hopper-v4_return.png", "Hopper-v4, policy 400-300"), ("Hopper-v4_tv.png", "Hopper-v4, policy 400-300")]


def test_plot_figures_follow_a_short_run_and_read_at_a_glance(tmp_path, monkeypatch):
    """The figures' default smoothing is cut to a quarter of a short run and the title says
    so; the x axis counts steps in k and M; the figure, its labels and the TV targets' labels
    are large enough to read."""
    assert [plot.steps_label(x) for x in (0, 500, 10_000, 12_500, 250_000, 1_000_000, 1_500_000)] == \
        ["0", "500", "10k", "12.5k", "250k", "1M", "1.5M"]
    figure = pytest.importorskip("matplotlib.figure", reason="drawing needs matplotlib")
    seen = {}
    def savefig(fig, path):
        ax = fig.axes[0]
        seen[os.path.basename(os.path.dirname(path)) + "/" + os.path.basename(path)] = dict(
            title=ax.get_title("left").split("\n")[1], y=tuple(ax.get_lines()[0].get_ydata()),
            tick=ax.xaxis.get_major_formatter()(250_000), size=tuple(fig.get_size_inches()), dpi=fig.dpi,
            notes=[(t.get_text(), t.get_fontsize(), t.xy[1]) for t in ax.texts], ylim=ax.get_ylim())
    monkeypatch.setattr(figure.Figure, "savefig", savefig)
    for total in (20_000, 1_000_000):
        root = str(tmp_path / f"r{total}")
        for seed in (0, 1):
            fake_run(root, "Hopper-v4", "geppo", seed, np.arange(total // 10_000) + 10.0 * seed, total=total)
        s = tables.summarise(root)
        plot.plot(s, str(tmp_path / f"r{total}"))
        plot.plot(s, str(tmp_path / f"w{total}"), window=30_000)          # a window asked for is kept
    runs = tables.summarise(str(tmp_path / "r20000"))["groups"]["Hopper-v4", "geppo"]["runs"]
    short, full = seen["r20000/Hopper-v4_return.png"], seen["r1000000/Hopper-v4_return.png"]
    assert short["title"] == "mean over seeds, $\\pm$1/2 SE, unsmoothed"
    assert short["y"] == tuple(stats.group_curve(runs, "curve", 10_000)[1]) == (5.0, 6.0)
    assert full["title"] == "mean over seeds, $\\pm$1/2 SE, trailing mean over 200,000 steps"
    assert seen["w20000/Hopper-v4_return.png"]["title"].endswith("trailing mean over 30,000 steps")
    assert full["tick"] == "250k" and full["size"] >= (6.4, 4.4) and full["dpi"] >= 150
    tv = seen["r1000000/Hopper-v4_tv.png"]
    assert [(text, y) for text, _, y in tv["notes"]] == [("$\\epsilon_{PPO}/2$ = 0.1", 0.1),
                                                         ("$\\epsilon_{GePPO}/2$ = 0.05", 0.05),
                                                         ("$\\beta\\epsilon_{GePPO}/2$ = 0.025", 0.025)]
    assert min(size for _, size, _ in tv["notes"]) >= 9
    lo, hi = seen["r20000/Hopper-v4_tv.png"]["ylim"]
    assert hi - 0.1 > 0.07 * (hi - lo)                  # room above the top target for its label, inside the axes


def test_plot_speaks_of_runs_without_a_finished_episode_and_of_a_bad_md_path(tmp_path, capsys):
    out = run(tmp_path / "root", "x", "--total-steps", "768")
    rows = list(csv.DictReader(open(os.path.join(out, "progress.csv"))))
    with open(os.path.join(out, "progress.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows([{**r, "return_mean": ""} for r in rows])
    with pytest.raises(SystemExit):
        plot.main([str(tmp_path / "root"), "--table", "--no-plots", "--partial"])
    assert "logs no finished episode" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plot.main([str(tmp_path / "root"), "--table", "--no-plots", "--md", str(tmp_path)])
    assert "is a directory; give the Markdown file" in capsys.readouterr().err


def test_figures_mark_where_the_smoothing_window_fills(tmp_path, monkeypatch):
    """Both figures of a full-length run shade the first 200,000 steps, where the trailing mean is
    over all the steps so far, and the legend says so; an unsmoothed figure has no band."""
    figure = pytest.importorskip("matplotlib.figure", reason="drawing needs matplotlib")
    seen = {}
    def savefig(fig, path):
        ax = fig.axes[0]
        bands = []
        for p in ax.patches:
            xs = p.get_path().transformed(p.get_patch_transform()).vertices[:, 0]
            bands.append((float(xs.min()), float(xs.max())))
        seen[os.path.basename(os.path.dirname(path)) + "/" + os.path.basename(path)] = (
            bands, [t.get_text() for t in ax.get_legend().get_texts()])
    monkeypatch.setattr(figure.Figure, "savefig", savefig)
    for total in (20_000, 1_000_000):
        root = str(tmp_path / f"r{total}")
        for seed in (0, 1):
            write_run(root, "Hopper-v4", "geppo", seed, np.arange(total // 10_000) + 10.0 * seed)
        plot.plot(tables.summarise(root), root)
    for name in ("return", "tv"):
        bands, legend = seen[f"r1000000/Hopper-v4_{name}.png"]
        assert bands == [(0.0, 200_000.0)] and legend == ["GePPO (n=2)", "to 200k: mean of all steps so far"]
        assert seen[f"r20000/Hopper-v4_{name}.png"] == ([], ["GePPO (n=2)"])


def test_tv_figure_draws_both_edges_of_each_band(tmp_path, monkeypatch):
    """Figure 5's band [beta eps/2, eps/2]: the TV figure draws its upper edges dotted and its
    lower edges dashed, GePPO's [0.025, 0.05] and PPO-Adapt's [0.05, 0.1] (whose lower edge is
    GePPO's upper one at beta = 0.5: one line, both names), each labelled (a lower edge alone under
    its line, so that close labels part; the legend upper left, clear of them); saved too."""
    figure = pytest.importorskip("matplotlib.figure", reason="drawing needs matplotlib")
    seen, save = {}, figure.Figure.savefig
    def savefig(fig, path):
        ax = fig.axes[0]
        seen[os.path.basename(path)] = ([(line.get_ydata()[0], line.get_linestyle()) for line in ax.get_lines()
                                         if len(set(line.get_ydata())) == 1 and line.get_xdata()[0] == 0],
                                        [t.get_text() for t in ax.texts], [t.get_va() for t in ax.texts],
                                        ax.get_legend()._loc)
        save(fig, path)
    monkeypatch.setattr(figure.Figure, "savefig", savefig)
    root = str(tmp_path / "runs")
    fake_run(root, "Hopper-v4", "geppo", 0, [1.0] * 6)
    fake_run(root, "Hopper-v4", "ppo-adapt", 0, [1.0] * 6, eps=0.2)
    plot.plot(tables.summarise(root), str(tmp_path))
    lines, notes, where, legend = seen["Hopper-v4_tv.png"]
    assert where == ["bottom", "bottom", "top"] and legend == 2     # a lower edge's label under it; legend upper left
    assert lines == [(0.1, ":"), (0.05, ":"), (0.025, "--")]
    assert notes == ["$\\epsilon_{PPO}/2$ = 0.1", "$\\epsilon_{GePPO}/2$ = $\\beta\\epsilon_{PPO}/2$ = 0.05",
                     "$\\beta\\epsilon_{GePPO}/2$ = 0.025"]
    assert (tmp_path / "Hopper-v4_tv.png").stat().st_size > 0
    d = fake_run(str(tmp_path / "beta"), "Hopper-v4", "ppo-adapt", 0, [1.0] * 6, eps=0.2)
    cfg = json.load(open(os.path.join(d, "config.json")))
    json.dump(dict(cfg, beta=0.6), open(os.path.join(d, "config.json"), "w"))
    assert plot.band_edges(tables.summarise(str(tmp_path / "beta"))["groups"]["Hopper-v4", "ppo-adapt"]["runs"]) == \
        {0.1: (["$\\epsilon_{PPO}/2$"], True), 0.06: (["$\\beta\\epsilon_{PPO}/2$"], False)}


def test_ci_runs_the_figure_tests_in_its_lock_file_venv():
    """.ci/run's second venv (the lock file's packages) installs matplotlib, so that the figure
    tests above run in CI instead of skipping in every venv."""
    script = open(os.path.join(HERE, ".ci", "run")).read()
    (lock,) = [line for line in script.splitlines() if line.startswith("lock=") and "requirements-lock.txt" in line]
    assert lock.rstrip('"').split()[-1] == "matplotlib" and "pytest" in lock


def test_a_ctrl_c_in_plot_is_one_line(tmp_path, monkeypatch):
    """A Ctrl-C while plot reads many runs: 'interrupted', no traceback."""
    make_fake_sweep(str(tmp_path))
    monkeypatch.setattr(plot, "summarise", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(SystemExit, match="interrupted"):
        plot.run([str(tmp_path), "--table", "--no-plots"])


def test_an_infinite_return_in_a_log_is_named_not_taken_for_no_episode(tmp_path):
    """A log with return_mean inf is no log geppo.py writes: plot names its line, where it
    said the run had no finished episode."""
    d = write_run(str(tmp_path), "Pendulum-v1", "geppo", 0, [1.0, 2.0, 3.0])
    write_run(str(tmp_path), "Pendulum-v1", "ppo", 0, [1.0, 2.0, 3.0])
    log = os.path.join(d, "progress.csv")
    rows = list(csv.DictReader(open(log)))
    rows[1]["return_mean"] = "inf"
    with open(log, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with pytest.raises(SystemExit, match="progress.csv's line 3 has return_mean inf, not a finite number"):
        tables.summarise(str(tmp_path))


def test_symlinked_run_directories_are_read_each_once(tmp_path):
    """A root of symlinks to runs (relative or absolute), a symlinked folder of runs, and
    a link back up the tree: every run is read, each once."""
    base = str(tmp_path / "base")
    for seed in (0, 1, 2):
        write_run(base, "Pendulum-v1", "geppo", seed, [1.0, 2.0])
        write_run(base, "Pendulum-v1", "ppo", seed, [1.0, 2.0])
    links = tmp_path / "links"
    links.mkdir()
    for i, name in enumerate(sorted(os.listdir(base))):
        os.symlink(os.path.join("..", "base", name) if i % 2 else os.path.join(base, name), links / name)
    groups = lambda root: sorted(len(g["runs"]) for g in tables.summarise(str(root))["groups"].values())
    assert groups(links) == [3, 3]
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for name in sorted(os.listdir(base))[:4]:
        os.rename(os.path.join(base, name), mixed / name)
    os.symlink(base, mixed / "more")                 # the other runs, through a linked folder
    os.symlink(mixed, mixed / "loop")                # back up the tree
    assert groups(mixed) == [3, 3]


def test_plotting_the_shipped_runs_changes_no_tracked_file(tmp_path):
    """python -m geppo_lab.plot results/runs --table prints the tables and writes nothing under
    results/ (no results.md over a shipped one; figures, when matplotlib is there, to
    runs/figures/results/runs): git status stays as it was."""
    status = lambda: subprocess.run(["git", "status", "--porcelain", "--untracked-files=all", "results"], cwd=HERE,
                                    capture_output=True, text=True, check=True).stdout
    before = status()
    out = subprocess.run(tool("plot") + ["results/runs", "--table"], cwd=HERE, capture_output=True, text=True,
                         env=repo_env())
    assert "# Results: results/runs" in out.stdout and status() == before
    assert plot.figure_dir(os.path.join(HERE, "results", "runs")) == os.path.join("runs", "figures", "results", "runs")
    assert plot.figure_dir(str(tmp_path)) == str(tmp_path)
