"""tables.py: the runs read and summarised, the results tables and their intervals,
the seed filter, samples to reach PPO's final return, the robust statistics, the
headline's average read off the authors' smoothed curves, five-seed experiments
drawn against the paper's number, and the README blocks."""
import json
import os

import numpy as np
import pytest

from geppo_lab import plot
from geppo_lab import stats
from geppo_lab import tables
from geppo_lab import cli
from geppo_lab import rundir

from geppo_lab.tests.helpers import NAN, PAIRS, brute_force_draws, fake_run, make_fake_sweep, set_config, write_run


def test_summarise_and_table_by_hand(tmp_path):
    make_fake_sweep(str(tmp_path))
    s = tables.summarise(str(tmp_path))
    g = s["groups"]["Hopper-v4", "geppo"]
    assert [r["seed"] for r in g["runs"]] == [0, 1]                  # the partial seed 2 is left out
    np.testing.assert_allclose(g["average"], [100, 200])           # the NaN row's bin forward-fills 100
    np.testing.assert_allclose(g["final"], [160, 260])            # the last bin: a quarter of 60,000 steps is under two
    assert g["minutes"] == pytest.approx(4.0)                       # median of 2 and 6
    assert stats.mean_se(g["average"]) == pytest.approx((150, 50))   # std ddof=1 = 70.71, / sqrt(2)
    assert s["improvement"]["Hopper-v4"] == pytest.approx({"ppo": 50.0, "ppo-adapt": 175.0})
    assert s["improvement"]["HalfCheetah-v4"] == pytest.approx({"ppo": 100.0, "ppo-adapt": 0.0})
    assert [(r["seed"], r["steps"]) for r in s["partial"]] == [(2, 30000)]

    text = tables.table(s)
    assert "| GePPO | 2 | 60,000 | 150.0 +- 50.0 | 210.0 +- 50.0 | 0: 100.0, 1: 200.0 | 4.00 |" in text
    assert "| PPO-Adapt | 1 | 60,000 | 20.0 (n=1) | 20.0 (n=1) | 0: 20.0 |" in text
    assert "GePPO over PPO: +50.0 %" in text and "GePPO over PPO-Adapt: +175.0 %" in text
    assert "Mean improvement of GePPO over PPO: +75.0 % over 2 envs" in text
    assert "Mean improvement of GePPO over PPO-Adapt: +87.5 % over 2 envs" in text
    assert "Hopper-v4 geppo seed 2: 30,000 of 60,000 steps" in text and "left out" in text

    s = tables.summarise(str(tmp_path), partial=True)                # seed 2 now counts: 1000 over its 3 bins
    np.testing.assert_allclose(s["groups"]["Hopper-v4", "geppo"]["average"], [100, 200, 1000])
    assert "30,000 - 60,000 (1 partial)" in tables.table(s)


def test_tv_edges_and_peak_end_by_hand(tmp_path):
    """The TV table's early -> late means and the return's peak and end, against numbers by hand."""
    runs = [{"curve": np.array([1.0, 5, 3, 2]), "tv": np.array([0.01, 0.03, NAN, 0.2])},
            {"curve": np.array([3.0, 7, 5, 4]), "tv": np.array([0.03, 0.05, 0.1, 0.1])}]
    # first 2 bins: seed means 0.02 and 0.04; last 2: 0.2 (the NaN bin left out) and 0.1
    assert tables.tv_edges(runs, edge=20_000) == "0.0300 -> 0.1500"
    assert tables.peak_end(runs, window=10_000) == "peak 6.0 at 0.02M; end 3.0"     # mean [2, 6, 4, 3]
    # a trailing mean over 2 bins: [1, 3, 4, 2.5] and [3, 5, 6, 4.5], mean [2, 4, 5, 3.5]
    assert tables.peak_end(runs, window=20_000) == "peak 5.0 at 0.03M; end 3.5"
    make_fake_sweep(str(tmp_path))
    text = tables.table(tables.summarise(str(tmp_path)))
    # fake runs: tv 0.01 ... 0.06 over 6 bins of 60,000 steps, so each end is a bin (a quarter of the run, in
    # whole bins) and the heading says so; GePPO's eps 0.1
    assert "| Hopper-v4 | 0.1 | 0.0500 | 0.0100 -> 0.0600 | 0.0100 -> 0.0600 | 0.0100 -> 0.0600 |" in text
    assert "## TV step per update (first and last 10,000 steps)" in text
    # GePPO: the mean [90, 150, 150, 150, 150, 210], unsmoothed (one bin); flat: the first bin
    assert "| Hopper-v4 | peak 210.0 at 0.06M; end 210.0 | peak 100.0 at 0.01M; end 100.0 |" in text


def test_tv_table_gives_each_algorithms_share_of_updates_in_its_band(tmp_path):
    """The TV table's in-band share per env and algorithm, mean over seeds, and its mean over envs:
    the TV step in [beta eps/2, eps/2] (Figure 5) with the algorithm's own eps, over the updates
    on a full buffer (from update M on)."""
    make_fake_sweep(str(tmp_path / "sweep"))
    text = tables.table(tables.summarise(str(tmp_path / "sweep")))
    # tv 0.01 ... 0.06: GePPO's band (eps 0.1) [0.025, 0.05] holds 0.03-0.05, PPO's (eps 0.2) [0.05, 0.1] 0.05, 0.06
    assert "| Hopper-v4 | 0.1 | 0.0500 | 0.0100 -> 0.0600 | 0.0100 -> 0.0600 | 0.0100 -> 0.0600 | 50.0 % | 33.3 % | 33.3 % |" in text
    assert "| HalfCheetah-v4 | 0.1 | 0.0500 | 0.0100 -> 0.0600 | 0.0100 -> 0.0600 | 0.0100 -> 0.0600 | 50.0 % | 33.3 % | 33.3 % |" in text
    assert "| **mean over envs** | | | | | | **50.0 %** | **33.3 %** | **33.3 %** |" in text
    assert "| env | eps_PPO/2 | eps_GePPO/2 | GePPO | PPO | PPO-Adapt | GePPO in band | PPO in band | PPO-Adapt in band |" in text
    d = fake_run(str(tmp_path / "full"), "Hopper-v4", "geppo", 0, [1.0] * 6)
    cfg = json.load(open(os.path.join(d, "config.json")))
    json.dump(dict(cfg, M=4, beta=0.7), open(os.path.join(d, "config.json"), "w"))
    # band [0.035, 0.05]; updates 4-6 (a full buffer of M = 4): 0.04, 0.05, 0.06; over all six it would be 2 of 6
    assert tables.load_run(d)["in_band"] == pytest.approx(2 / 3)
    assert tables.in_band(np.array([0.01, np.nan, 0.05]), 0.5, 0.1) == 0.5 and np.isnan(tables.in_band(np.array([]), 0.5, 0.1))


def test_results_tables_are_markdown_with_intervals_and_means_without_ant(tmp_path, capsys):
    root = str(tmp_path)
    make_fake_sweep(root)
    for seed, ret in enumerate([300, 500]):
        fake_run(root, "Ant-v5", "geppo", seed, [ret] * 6)
    for seed, ret in enumerate([100, 300, 200]):                 # PPO +100 %; no PPO-Adapt on Ant
        fake_run(root, "Ant-v5", "ppo", seed, [ret] * 6, eps=0.2)
    s = tables.summarise(root)
    assert s["interval"]["Hopper-v4"]["ppo"] == pytest.approx(stats.bootstrap_improvement([100, 200], [50, 150]))
    assert s["interval"]["HalfCheetah-v4"]["ppo-adapt"] is None            # one PPO-Adapt seed
    text = tables.table(s)
    lines = text.splitlines()
    assert ("| Hopper-v4 | 2 | 150.0 +- 50.0 | 100.0 +- 50.0 | -200.0 +- 100.0 | +50.0 % [-33.3, +300.0] | "
            "+175.0 % [+133.3, +300.0] |") in lines
    assert "| HalfCheetah-v4 | 2 / 2 / 1 | 20.0 +- 10.0 | 10.0 +- 0.0 | 20.0 (n=1) | +100.0 % [+0.0, +200.0] | " \
           "+0.0 % (one seed: no interval) |" in lines
    assert "| Ant-v5 | 2 / 3 / 0 | 400.0 +- 100.0 | 200.0 +- 57.7 |  | +100.0 % [+12.5, +300.0] |  |" in lines
    assert "seeds: GePPO / PPO / PPO-Adapt where they differ." in lines
    # PPO: (100 + 100 + 50) / 3 and without Ant (100 + 50) / 2; PPO-Adapt has no Ant: (0 + 175) / 2 both
    assert "| **mean over envs** | | | | | **+83.3 %** (3 envs) | **+87.5 %** (2 envs) |" in lines
    assert "| **mean over envs without Ant-v5** | | | | | **+75.0 %** (2 envs) | **+87.5 %** (2 envs) |" in lines
    assert "| Hopper-v4 | 210.0 +- 50.0 | 100.0 +- 50.0 | -200.0 +- 100.0 |" in lines       # final return: the last bin
    assert "95 % bootstrap interval over seeds [-33.3, +300.0] % (2 and 2 seeds)" in text
    columns = None                                   # each Markdown table row has its header's columns
    for line in lines:
        columns = (columns or line.count("|")) if line.startswith("|") else None
        assert columns is None or line.count("|") == columns, line
    # --envs: only those, in that order, one root; the intervals do not depend on the other envs
    md = tmp_path / "second.md"
    plot.main([root, "--table", "--no-plots", "--envs", "Hopper-v4", "Ant-v5", "--title", "Second table",
               "--md", str(md)])
    text = md.read_text()
    assert text.startswith("# Second table\n") and "HalfCheetah" not in text and f"wrote {md}" in capsys.readouterr().out
    assert text.index("| Hopper-v4 | 2 |") < text.index("| Ant-v5 |") and "+50.0 % [-33.3, +300.0]" in text
    assert "| **mean over envs without Ant-v5** | | | | | **+50.0 %** (1 env) | **+175.0 %** (1 env) |" in text
    assert not (tmp_path / "results.md").exists()
    plot.main([root, "--table", "--no-plots", "--md", str(tmp_path / "new" / "dir" / "t.md")])   # its directory made
    assert (tmp_path / "new" / "dir" / "t.md").read_text().startswith("# Results: ")
    for argv, message in (([root, "--out", str(md)], f"--out {md} is a file; give a directory"),
                          ([root, "--table", "--md", str(md / "t.md")], f"--md {md} is a file; give a directory"),
                          (["--readme", str(tmp_path / "nothing.md")], "nothing.md: no such file")):
        with pytest.raises(SystemExit):
            plot.main(argv)
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no runs of Walker2d-v4 under .*envs there: Ant-v5, HalfCheetah-v4"):
        tables.summarise(root, only=["Hopper-v4", "Walker2d-v4"])


def test_summarise_refuses_duplicate_seeds_and_mixed_settings(tmp_path):
    fake_run(tmp_path / "a", "Hopper-v4", "geppo", 0, [1.0] * 6)
    fake_run(tmp_path / "b", "Hopper-v4", "geppo", 0, [2.0] * 6)          # the same seed again
    with pytest.raises(SystemExit, match="distinct seeds .*a seed repeats"):
        tables.summarise(str(tmp_path))
    cfg = os.path.join(tmp_path, "b", "nested", "Hopper-v4__geppo__0", "config.json")
    json.dump({**json.load(open(cfg)), "seed": 1, "gamma": 0.99}, open(cfg, "w"))       # another setting, not a seed
    s = tables.summarise(str(tmp_path))               # two variants: never averaged together
    assert {k: [r["seed"] for r in g["runs"]] for k, g in s["groups"].items()} == {
        ("Hopper-v4", "geppo"): [0], ("Hopper-v4", "geppo gamma=0.99"): [1]}
    json.dump({k: v for k, v in json.load(open(cfg)).items() if k != "gamma"} | {"env_kwargs": {}}, open(cfg, "w"))
    assert [r["seed"] for r in tables.summarise(str(tmp_path))["groups"][("Hopper-v4", "geppo")]["runs"]] == [0, 1]   # env_kwargs {} as absent
    open(cfg, "w").write('{"env": "Hopper-v4"')
    with pytest.raises(SystemExit, match="Hopper-v4__geppo__0 is not a run geppo.py wrote \\(JSONDecodeError"):
        tables.summarise(str(tmp_path))
    open(cfg, "w").write("{}")
    with pytest.raises(SystemExit, match="not a run geppo.py wrote \\(ValueError: config.json's 'env' is missing\\)"):
        tables.summarise(str(tmp_path))
    good = {"env": "Hopper-v4", "algo": "geppo", "seed": 1, "n": 10000, "total_steps": 60000, "eps": 0.1}
    for key, value in (("n", "256"), ("total_steps", None), ("seed", [1]), ("seed", True), ("eps", "x"),
                       ("eps_ppo", None), ("env", 5)):
        json.dump({**good, key: value}, open(cfg, "w"))
        with pytest.raises(SystemExit, match=f"not a run geppo.py wrote \\(ValueError: config.json's '{key}' is "):
            tables.summarise(str(tmp_path))
    json.dump(good, open(cfg, "w"))
    log = os.path.join(os.path.dirname(cfg), "progress.csv")
    text = open(log).read()
    open(log, "w").write(text + "70000,7,0")                   # a last line cut short by a crash: not logged yet
    assert tables.load_run(os.path.dirname(cfg))["steps"] == 60000
    for steps in ("nan", "1e30", "", "50000", "60000.5"):      # the last row's steps garbled, or going back
        open(log, "w").write(text + steps + text.splitlines()[-1][text.splitlines()[-1].index(","):] + "\n")
        with pytest.raises(SystemExit, match="progress.csv's steps are not increasing whole numbers"):
            tables.summarise(str(tmp_path))
    with pytest.raises(SystemExit, match="not a directory"):
        tables.summarise(str(tmp_path / "missing"))


def test_seed_filter_in_summarise_on_the_command_line_and_in_readme_blocks(tmp_path, capsys):
    """--seeds keeps the runs of those seeds (seeds and inclusive ranges), in summarise, on the
    command line and in a README block; a block without --seeds keeps every seed."""
    assert tables.parse_seeds(["0-4"]) == [0, 1, 2, 3, 4] and tables.parse_seeds(["5-9", "0", "2", "2"]) == [0, 2, 5, 6, 7, 8, 9]
    assert tables.seeds_text([0, 1, 2, 3, 4, 7, 9, 10]) == "0-4 7 9-10" and tables.seeds_text([3]) == "3"
    for bad in ("4-0", "x", "-1", "1-"):
        with pytest.raises(SystemExit, match=f"'{bad}' is neither a seed nor a range"):
            tables.parse_seeds(["0", bad])
    root = tmp_path / "runs"
    for seed, g, b in ((0, 100, 50), (1, 200, 150), (5, 900, 100)):
        fake_run(str(root), "Hopper-v4", "geppo", seed, [g] * 6)
        fake_run(str(root), "Hopper-v4", "ppo", seed, [b] * 6, eps=0.2)
    fake_run(str(root), "Swimmer-v4", "geppo", 5, [1.0] * 6)          # seed 5 only
    s = tables.summarise(str(root), only=["Hopper-v4"], seeds=[0, 1])
    assert [r["seed"] for r in s["groups"]["Hopper-v4", "geppo"]["runs"]] == [0, 1]
    # GePPO 150 against PPO 100: +50 %, the interval of the two-seed bootstrap test above
    row = "| Hopper-v4 | 2 | 150.0 +- 50.0 | 100.0 +- 50.0 | +50.0 % [-33.3, +300.0] |"
    assert row in tables.table(s).splitlines() and "Seeds 0-1 only (--seeds)." in tables.table(s)
    assert s["improvement"]["Hopper-v4"]["ppo"] == pytest.approx(50)
    # every seed: GePPO (100 + 200 + 900) / 3 = 400 against (50 + 150 + 100) / 3 = 100: +300 %
    assert tables.summarise(str(root), only=["Hopper-v4"])["improvement"]["Hopper-v4"]["ppo"] == pytest.approx(300)
    assert "(--seeds)" not in tables.table(tables.summarise(str(root)))
    assert "Seeds 0-4 only (--seeds)." in tables.table(tables.summarise(str(root), seeds=[0, 1, 2, 3, 4]))   # as asked
    with pytest.raises(SystemExit, match=r"no runs of Swimmer-v4 \(seeds 0-4\) under"):
        tables.summarise(str(root), only=["Hopper-v4", "Swimmer-v4"], seeds=[0, 1, 2, 3, 4])
    with pytest.raises(SystemExit, match="no runs of seeds 7-9 under .* \\(seeds there: 0-1 5\\)"):
        tables.summarise(str(root), seeds=[7, 8, 9])
    md = tmp_path / "t.md"
    plot.main([str(root), "--table", "--no-plots", "--envs", "Hopper-v4", "--seeds", "0-1", "--md", str(md)])
    assert row in md.read_text().splitlines()
    readme = tmp_path / "R.md"
    readme.write_text(f"<!-- geppo_lab.plot {root} --envs Hopper-v4 --seeds 0-1 : average -->\n<!-- end -->\n"
                      f"<!-- geppo_lab.plot {root} --seeds 0 1 : average -->\n<!-- end -->\n"
                      f"<!-- geppo_lab.plot {root} --envs Hopper-v4 : average -->\n<!-- end -->\n")
    plot.main(["--readme", str(readme)])
    assert "3 results blocks refilled" in capsys.readouterr().out
    first, second, third = readme.read_text().split("<!-- end -->")[:3]
    assert row in first.splitlines() and row in second.splitlines() and "Swimmer" not in second
    assert "| Hopper-v4 | 3 | 400.0 +- 251.7 | 100.0 +- 28.9 | +300.0 % " in third
    assert tables.readme_blocks(readme.read_text()) == readme.read_text()
    readme.write_text(f"<!-- geppo_lab.plot {root} --seeds 0 --seeds 1 : average -->\n<!-- end -->\n")
    with pytest.raises(SystemExit, match="gives --seeds twice"):
        plot.main(["--readme", str(readme)])



def test_a_readme_block_without_its_end_marker_is_refused_and_the_file_left(tmp_path):
    """A results block whose <!-- end --> is missing would be refilled over the prose
    and the next block up to that block's end: --readme refuses it, naming its line,
    and the file stays as it was; so does a block at the end of the file."""
    root = tmp_path / "runs"
    fake_run(str(root), "Hopper-v4", "geppo", 0, [100.0] * 6)
    fake_run(str(root), "Hopper-v4", "ppo", 0, [50.0] * 6, eps=0.2)
    readme = tmp_path / "R.md"
    for text in (f"# R\n\n<!-- geppo_lab.plot {root} : average -->\nold table\n\nprose\n\n"
                 f"<!-- geppo_lab.plot {root} : headline -->\n<!-- end -->\n",
                 f"# R\n\n<!-- geppo_lab.plot {root} : average -->\n<!-- end -->\n\n"
                 f"<!-- geppo_lab.plot {root} : headline -->\nold\n"):
        readme.write_text(text)
        line = 3 if "old table" in text else 6
        with pytest.raises(SystemExit, match=f"the results block at line {line} .* is not whole"):
            plot.main(["--readme", str(readme)])
        assert readme.read_text() == text and sorted(os.listdir(tmp_path)) == ["R.md", "runs"]

def test_short_runs_tables_windows_and_headings_follow_their_length(tmp_path):
    """The windows follow the run's length (stats.run_window), and the headings and the text say
    the window used; full-length runs keep every default."""
    texts = {}
    for total in (20_000, 200_000, 1_000_000):
        root = str(tmp_path / str(total))
        for seed in (0, 1):
            fake_run(root, "Hopper-v4", "geppo", seed, np.arange(total // 10_000) + 10.0 * seed, total=total)
        s = tables.summarise(root)
        texts[total] = tables.table(s)
        assert s["windows"]["length"] == total
    short = texts[20_000]
    # two bins: the last one is the final return: seed 0's curve [0, 1], seed 1's [10, 11]
    assert "## Final return (last 10,000 steps)" in short and "| Hopper-v4 | 6.0 +- 5.0 |" in short
    assert "## TV step per update (first and last 10,000 steps)" in short
    assert "| Hopper-v4 | 0.1 | 0.0500 | 0.0100 -> 0.0200 |" in short        # tv 0.01, 0.02: one bin each end
    assert "final return: mean of the last bin (10,000 steps)" in short and "over the first and the last 10,000" in short
    assert "a trailing mean over 10,000 steps" in short and "cut to a quarter of the shortest run (20,000 steps)" in short
    assert "| Hopper-v4 | peak 6.0 at 0.02M; end 6.0 |" in short                # unsmoothed: mean [5, 6]
    mid = texts[200_000]
    # 20 bins, a quarter is 5: final return the mean of bins 15-19, (15 + ... + 19) / 5 = 17 and 27
    assert "## Final return (last 50,000 steps)" in mid and "| Hopper-v4 | 22.0 +- 5.0 |" in mid
    assert "## TV step per update (first and last 50,000 steps)" in mid and "a trailing mean over 50,000 steps" in mid
    # tv 0.01 ... 0.20: the first five bins' mean 0.03, the last five's 0.18
    assert "| Hopper-v4 | 0.1 | 0.0500 | 0.0300 -> 0.1800 |" in mid
    full = texts[1_000_000]
    assert "## Final return (last 50,000 steps)" in full and "## TV step per update (first and last 100,000 steps)" in full
    assert "a trailing mean over 204,800 steps, in whole bins" in full and "cut to a quarter" not in full
    assert "| Hopper-v4 | 0.1 | 0.0500 | 0.0550 -> 0.9550 |" in full            # ten bins each end
    # a partial run included with --partial does not shorten the windows: they follow total_steps
    fake_run(str(tmp_path / "1000000"), "Hopper-v4", "geppo", 2, np.arange(3.0), total=1_000_000)
    assert tables.summarise(str(tmp_path / "1000000"), partial=True)["windows"]["final"] == 50_000
    # a README block of the short run: the same section, its body
    readme = tmp_path / "R.md"
    readme.write_text(f"<!-- geppo_lab.plot {tmp_path / '20000'} : tv -->\n<!-- end -->\n")
    plot.main(["--readme", str(readme)])
    assert "| Hopper-v4 | 0.1 | 0.0500 | 0.0100 -> 0.0200 |" in readme.read_text()


def test_headline_mean_improvement_has_a_bootstrap_interval(tmp_path):
    """The mean over envs of GePPO's improvement, in average and final return, with the
    bootstrap interval of that mean (each env's and algorithm's seeds resampled independently),
    against an enumeration by hand."""
    root = str(tmp_path)
    # Hopper: GePPO [100, 200] against PPO [100, 100]: +50 %, a resample +0, +50 or +100 % with chance 1/4, 1/2, 1/4;
    # Walker2d: +0 % in every resample; Ant: +200 % in every resample
    for env, gs, bs in (("Hopper-v4", (100, 200), (100, 100)), ("Walker2d-v4", (100, 100), (100, 100)),
                        ("Ant-v5", (300, 300), (100, 100))):
        for seed, (x, y) in enumerate(zip(gs, bs)):
            fake_run(root, env, "geppo", seed, [x] * 6)
            fake_run(root, env, "ppo", seed, [y] * 6, eps=0.2)
    fake_run(root, "Hopper-v4", "ppo-adapt", 0, [150] * 6, eps=0.2)               # one seed
    s = tables.summarise(root, only=["Hopper-v4", "Walker2d-v4", "Ant-v5"])
    heading, lines = tables.section(s, "headline")
    assert heading == "## Mean improvement over envs, with its 95 % interval"
    # over the three: (50 + 0 + 200) / 3; a resample's mean is 200/3, 250/3 or 100 (each at least 1/4: the ends);
    # without Ant: (50 + 0) / 2, a resample 0, 25 or 50; PPO-Adapt has Hopper only, at one seed; the authors'
    # smoothed curves of these flat runs are flat too, so their row is the first one's
    assert lines[:7] == [
        "| mean over envs | GePPO vs PPO | GePPO vs PPO-Adapt |", "|---|---|---|",
        "| average return throughout training | +83.3 % [+66.7, +100.0] (3 envs) | +0.0 % (a side with one seed: "
        "no interval) (1 env) |",
        "| average return throughout training, the authors' smoothed curves | +83.3 % [+66.7, +100.0] (3 envs) | "
        "+0.0 % (a side with one seed: no interval) (1 env) |",
        "| average return throughout training, without Ant-v5 | +25.0 % [+0.0, +50.0] (2 envs) | +0.0 % (a side with "
        "one seed: no interval) (1 env) |",
        "| final return (last 10,000 steps) | +83.3 % [+66.7, +100.0] (3 envs) | +0.0 % (a side with one seed: "
        "no interval) (1 env) |",
        "| final return (last 10,000 steps), without Ant-v5 | +25.0 % [+0.0, +50.0] (2 envs) | +0.0 % (a side with "
        "one seed: no interval) (1 env) |"]
    # the average table's mean rows are the same numbers, without the interval; table() leaves the section out
    # unless asked, and --extra asks
    assert "| **mean over envs** | | | | | **+83.3 %** (3 envs) | **+0.0 %** (1 env) |" in tables.table(s)
    assert "## Mean improvement" not in tables.table(s) and heading in tables.table(s, extra=True)
    plot.main([root, "--table", "--no-plots", "--extra", "--md", str(tmp_path / "t.md")])
    assert "| average return throughout training, without Ant-v5 | +25.0 % [+0.0, +50.0]" in (tmp_path / "t.md").read_text()
    readme = tmp_path / "R.md"
    readme.write_text(f"<!-- geppo_lab.plot {root} --envs Hopper-v4 Walker2d-v4 --seeds 0-1 : headline -->\n<!-- end -->\n")
    plot.main(["--readme", str(readme)])
    assert "| average return throughout training | +25.0 % [+0.0, +50.0] (2 envs) |" in readme.read_text()
    assert "without" not in readme.read_text()                 # no Ant tabled: no row without it


def test_samples_to_reach_ppo_final_return_by_hand(tmp_path):
    """PPO's final return (mean over seeds of the last 50,000 steps of a 200,000-step run), the
    first step where GePPO's seed-mean return smoothed over the same 50,000 steps reaches it,
    and the share of PPO's steps saved; not reached where it never does; the range row."""
    root, total = str(tmp_path), 200_000
    j = np.arange(20.0)                        # bins 0-19; bin j ends at step 10,000 (j + 1)
    # Hopper: PPO's final (92 + 110) / 2 = 101; GePPO's seed mean 10 (j + 1), over 5 bins 10 (j - 1) from bin 4 on
    # (5 (j + 2) before): 100 at bin 11, 110 at bin 12, step 130,000, so 1 - 130,000 / 200,000 = 35 % saved
    for seed, (g, b) in enumerate(((10 * (j + 1) - 5, 92), (10 * (j + 1) + 5, 110))):
        fake_run(root, "Hopper-v4", "geppo", seed, g, total=total)
        fake_run(root, "Hopper-v4", "ppo", seed, [b] * 20, total=total, eps=0.2)
    # Walker2d: GePPO 50 throughout against PPO's 100: not reached; Swimmer: 200 against 100, at the first bin
    for env, g, b in (("Walker2d-v4", 50, 100), ("Swimmer-v4", 200, 100)):
        for seed in (0, 1):
            fake_run(root, env, "geppo", seed, [g] * 20, total=total)
            fake_run(root, env, "ppo", seed, [b] * 20, total=total, eps=0.2)
    fake_run(root, "Ant-v5", "geppo", 0, [1.0] * 20, total=total)                 # no PPO: left out
    s = tables.summarise(root, only=["Hopper-v4", "Walker2d-v4", "Swimmer-v4", "Ant-v5"])
    assert stats.reach_step(s["groups"]["Hopper-v4", "geppo"]["runs"], 101, 50_000) == 130_000
    assert stats.reach_step(s["groups"]["Hopper-v4", "geppo"]["runs"], 100, 50_000) == 120_000    # reaching is >=
    heading, lines = tables.section(s, "reach")
    assert heading == "## Samples to reach PPO's final return (means over 50,000 steps)"
    assert lines[:6] == ["| env | PPO's final return | GePPO reaches it at | samples saved |", "|---|---|---|---|",
                         "| Hopper-v4 | 101.0 +- 9.0 | 130,000 | 35.0 % |",
                         "| Walker2d-v4 | 100.0 +- 0.0 | not reached | |",
                         "| Swimmer-v4 | 100.0 +- 0.0 | 10,000 | 95.0 % |",
                         "| **range over envs** | | | **35.0 % to 95.0 %** (2 of 3 envs reach it) |"]
    assert "1 - that step / PPO's 200,000 steps." in lines[-1]
    one = tables.summarise(root, only=["Walker2d-v4", "Swimmer-v4"])
    assert "| **range over envs** | | | **95.0 %** (1 of 2 envs reaches it) |" in tables.section(one, "reach")[1]
    assert tables.section(tables.summarise(root, only=["Ant-v5"]), "reach")[1] == ["No env has runs of GePPO and of PPO."]
    assert heading in tables.table(s, extra=True) and heading not in tables.table(s)
    # a short run's windows: 60,000 steps, the last bin, GePPO [40, 100, 100, 100, 100, 160] and [140, 200, ...]
    # unsmoothed, mean 90, 150, ...; PPO's final 100: reached at the second bin, 1 - 20,000 / 60,000 saved
    make_fake_sweep(str(tmp_path / "short"))
    heading, lines = tables.section(tables.summarise(str(tmp_path / "short")), "reach")
    assert heading.endswith("(means over 10,000 steps)") and "| Hopper-v4 | 100.0 +- 50.0 | 20,000 | 66.7 % |" in lines


def test_robust_statistics_by_hand(tmp_path):
    """IQM of min-max normalised scores and the probability of improvement (Agarwal et al.,
    2021), with stratified bootstrap intervals, against numbers by hand."""
    root = str(tmp_path / "hand")
    # Hopper's runs span 0 to 8: GePPO (4, 8) -> (0.5, 1), PPO (0, 4) -> (0, 0.5), PPO-Adapt (2, 6) -> (0.25, 0.75);
    # Walker2d's 10 to 50: GePPO (30, 50) -> (0.5, 1), PPO (10, 10) -> (0, 0), PPO-Adapt (50, 10) -> (1, 0)
    for env, runs_of in (("Hopper-v4", {"geppo": (4, 8), "ppo": (0, 4), "ppo-adapt": (2, 6)}),
                         ("Walker2d-v4", {"geppo": (30, 50), "ppo": (10, 10), "ppo-adapt": (50, 10)})):
        for algo, values in runs_of.items():
            for seed, v in enumerate(values):
                fake_run(root, env, algo, seed, [v] * 6, eps=0.1 if algo == "geppo" else 0.2)
    s = tables.summarise(root)
    z = stats.normalised_scores(s["groups"], ["Hopper-v4", "Walker2d-v4"], ["geppo", "ppo", "ppo-adapt"])
    np.testing.assert_allclose(z["Walker2d-v4", "ppo-adapt"], [1, 0])
    np.testing.assert_allclose(z["Hopper-v4", "ppo-adapt"], [0.25, 0.75])
    heading, lines = tables.section(s, "robust")
    assert heading == "## Robust statistics: IQM and P(GePPO > X) of the min-max normalised average return"
    # IQM of 4 scores: the middle 2 of the sorted: GePPO (0.5, 1) -> 0.75; PPO (0, 0) -> 0; PPO-Adapt (0.25, 0.75) -> 0.5
    # P(GePPO > PPO): Hopper (4, 8) vs (0, 4): (1 + 1/2 + 1 + 1) / 4, Walker2d 1, mean 0.9375;
    # P(GePPO > PPO-Adapt): Hopper (4, 8) vs (2, 6): 3/4, Walker2d (30, 50) vs (50, 10): 2.5/4, mean 0.6875
    # IQM intervals by enumeration (each env's two seeds drawn again; a chance of at least 1/16 > 2.5 % at each end):
    # GePPO draws k of four 1s (the rest 0.5): k <= 1 gives 0.5 (5/16), k >= 3 gives 1; PPO: Hopper's two draws
    # of (0, 0.5), Walker2d's 0: 0 or, both 0.5 (1/4), 0.25; PPO-Adapt: lowest both 0.25 and both 0,
    # (0 + 0.25) / 2 = 0.125 (1/16), highest both 0.75 and both 1, 0.875
    rows = [line.split(" | ")[:3] + [line.split(" | ")[3].split(" [")[0]] for line in lines[2:5]]
    assert rows == [["| GePPO", "4", "0.75 [0.50, 1.00]", " |"], ["| PPO", "4", "0.00 [0.00, 0.25]", "0.94"],
                    ["| PPO-Adapt", "4", "0.50 [0.12, 0.88]", "0.69"]]
    # the intervals are the stratified bootstrap written out: a fresh Generator(0), per algorithm each env's draws
    # in turn (for P(GePPO > X): GePPO's then X's, env by env)
    def written_out(strata, statistic):
        rng = np.random.default_rng(0)
        drawn = [x[rng.integers(0, len(x), (10_000, len(x)))] for x in strata]
        return tuple(np.percentile(statistic(drawn), [2.5, 97.5]))
    g, p = [z["Hopper-v4", "geppo"], z["Walker2d-v4", "geppo"]], [z["Hopper-v4", "ppo"], z["Walker2d-v4", "ppo"]]
    lo, hi = written_out(g, lambda d: np.sort(np.concatenate(d, 1), 1)[:, 1:3].mean(1))     # the middle 2 of 4
    assert f"0.75 [{lo:.2f}, {hi:.2f}]" in lines[2]
    def prob_all(d):            # per resample r: per env the pairs' mean, then the mean over the two envs
        return np.array([np.mean([np.mean([(x > y) + 0.5 * (x == y) for x in d[i][r] for y in d[i + 1][r]])
                                  for i in (0, 2)]) for r in range(10_000)])
    lo, hi = written_out([g[0], p[0], g[1], p[1]], prob_all)
    assert lines[3].endswith(f"| 0.94 [{lo:.2f}, {hi:.2f}] |")
    # stratified, not pooled: an algorithm at the bottom of one env and the top of the other resamples to the
    # same four scores (0, 0, 1, 1) every time, so its IQM and its P(GePPO > X) have no spread
    root = str(tmp_path / "strata")
    for env, (x, y) in (("Hopper-v4", (0, 10)), ("Walker2d-v4", (10, 0))):
        for seed in (0, 1):
            fake_run(root, env, "geppo", seed, [x] * 6)
            fake_run(root, env, "ppo", seed, [y] * 6, eps=0.2)
    lines = tables.section(tables.summarise(root), "robust")[1]
    assert lines[2:4] == ["| GePPO | 4 | 0.50 [0.50, 0.50] |  |", "| PPO | 4 | 0.50 [0.50, 0.50] | 0.50 [0.50, 0.50] |"]
    assert "in the 2 envs with runs of each" in lines[-1] and "of GePPO, PPO (0: its lowest run" in lines[-1]
    # a single seed in a stratum: no interval; an env without every algorithm is left out; equal runs score 1/2
    fake_run(root, "Swimmer-v4", "geppo", 0, [3.0] * 6)
    fake_run(root, "Ant-v5", "geppo", 0, [3.0] * 6)
    fake_run(root, "Ant-v5", "ppo", 0, [3.0] * 6, eps=0.2)
    s = tables.summarise(root)
    assert stats.normalised_scores(s["groups"], ["Ant-v5"], ["geppo", "ppo"])["Ant-v5", "ppo"].tolist() == [0.5]
    lines = tables.section(s, "robust")[1]
    assert lines[2] == "| GePPO | 5 | 0.50 (a single seed: no interval) |  |" and "in the 3 envs" in lines[-1]
    assert tables.section(s, "robust")[0] in tables.table(s, extra=True)


# ----------------------------------------------------------------------------
# The paper's number: the headline's row read off the authors' smoothed curves, and
# five-seed draws against it
# ----------------------------------------------------------------------------
def test_headline_has_the_average_of_the_authors_smoothed_curves(tmp_path):
    """The headline's second row: GePPO's mean improvement over envs in the average read off the
    authors' smoothed curves, each run's value as a loop computes it, with its bootstrap interval
    (two seeds a side: the interval's ends are the extreme resamples)."""
    root = str(tmp_path)
    rise = np.linspace(0, 1000, 100)                  # 100 updates of 10,000 steps: a full-length run, window 20
    for seed, scale in enumerate((1.0, 2.0)):
        write_run(root, "Hopper-v4", "geppo", seed, scale * rise)
        write_run(root, "Hopper-v4", "ppo", seed, [300.0 + 100 * seed] * 100)
    s = tables.summarise(root)
    def by_loop(returns):
        steps = 10_000 * np.arange(1, 101)
        return np.mean([np.mean(returns[max(0, j - 19):j + 1])
                        for j in (int(np.flatnonzero(steps >= x)[0]) for x in range(0, 1_000_001, 5_000))])
    g = [by_loop(rise), by_loop(2 * rise)]
    np.testing.assert_allclose(s["groups"]["Hopper-v4", "geppo"]["authors"], g, rtol=1e-12)
    np.testing.assert_allclose(s["groups"]["Hopper-v4", "ppo"]["authors"], [300, 400])
    imp = lambda gs, bs: 100 * (np.mean(gs) - np.mean(bs)) / np.mean(bs)
    lo, hi = 100 * (g[0] - 400) / 400, 100 * (g[1] - 300) / 300           # both GePPO draws its worst, PPO its best
    lines = tables.section(s, "headline")[1]
    row = ("| average return throughout training, the authors' smoothed curves | "
           f"{imp(g, [300, 400]):+.1f} % [{lo:+.1f}, {hi:+.1f}] (1 env) |")
    assert lines[3] == row and lines[2].startswith("| average return throughout training | ")
    # the rising curve: its trailing mean lags it, so it reads lower than the plain average of the bins
    assert np.mean(g) < 1.5 * rise.mean()
    assert "averaged over the trailing 204,800 steps (fewer at the start), read every 5,000 steps" in lines[-1]


def test_draws_section_shares_against_the_papers_number(tmp_path, monkeypatch):
    """The draws block: the paper's number for the runs' policy, the share of draws that reach
    it and the middle 95 % of the draws, each as the enumeration gives it; a message where the
    seeds are too few, and no paper row for a policy the paper did not run."""
    root = str(tmp_path / "runs")
    for e, (g, b) in zip(("Hopper-v4", "Walker2d-v4"), PAIRS):
        for seed, (x, y) in enumerate(zip(g, b)):
            write_run(root, e, "geppo", seed, [x] * 6)
            write_run(root, e, "ppo", seed, [y] * 6)
    s = tables.summarise(root)
    lines = tables.draws(s, k=2)
    rows = {line.split(" | ")[0][2:]: line.split(" | ")[1].rstrip(" |") for line in lines if line.startswith("| ")}
    assert lines[0] == "| 2 of each env's and algorithm's 4 seeds, drawn 100,000 times | GePPO vs PPO |"
    assert rows["the paper's mean improvement over its six tasks"] == "+31 %"
    for replace, how in ((False, "without replacement"), (True, "with replacement")):
        exact = brute_force_draws(PAIRS, 2, replace)
        for of in ("", ", the authors' smoothed curves"):         # flat runs: the two metrics agree
            share = float(rows[f"draws that reach it{of}: {how}"].rstrip(" %"))
            assert share == pytest.approx(100 * np.mean(exact >= 31), abs=0.6)
        lo, hi = (float(v.rstrip(" %")) for v in rows[f"middle 95 % of the draws' means: {how}"].split(" to "))
        assert (lo, hi) == pytest.approx(tuple(np.percentile(exact, [2.5, 97.5])), abs=0.6)
    assert "the 2 envs in average return throughout training" in lines[-1] and "64-64 policy" in lines[-1]
    assert "about 0.71 of theirs, from 4 seeds" in lines[-1] and "about 0.87:" in lines[-1]   # sqrt(2/4), sqrt(3/4)
    assert tables.draws(s) == ["Drawing 5 seeds (the paper's count) needs at least 5 seeds of every algorithm in "
                             "every env (more than 5 to draw them without replacement); the fewest here are 4."]
    assert tables.section(s, "draws")[0] == "## Experiments of the paper's 5 seeds, drawn from these"
    # k of k seeds: without replacement that is the runs themselves, so with replacement only (the bootstrap)
    two = [(g[:2], b[:2]) for g, b in PAIRS]
    for e, (g, b) in zip(("Hopper-v4", "Walker2d-v4"), two):
        for seed, (x, y) in enumerate(zip(g, b)):
            write_run(str(tmp_path / "two"), e, "geppo", seed, [x] * 6)
            write_run(str(tmp_path / "two"), e, "ppo", seed, [y] * 6)
    lines = tables.draws(tables.summarise(str(tmp_path / "two")), k=2)
    rows = {line.split(" | ")[0][2:]: line.split(" | ")[1].rstrip(" |") for line in lines if line.startswith("| ")}
    assert not [r for r in rows if "without replacement" in r] and len(rows) == 5
    exact = brute_force_draws(two, 2, True)
    assert float(rows["draws that reach it: with replacement"].rstrip(" %")) == pytest.approx(100 * np.mean(exact >= 31), abs=0.6)
    lo, hi = (float(v.rstrip(" %")) for v in rows["middle 95 % of the draws' means: with replacement"].split(" to "))
    assert (lo, hi) == pytest.approx(tuple(np.percentile(exact, [2.5, 97.5])), abs=0.6)       # -2.4 to +14.9
    assert "with replacement only: resamples of these runs (the bootstrap), centred on their own mean, that spread " \
           "about 0.71 of independent 2-seed experiments: the share understates" in lines[-1]
    # the wide policy: the paper's 63 %; another policy: no number to reach
    for policy, expect in (([400, 300], "+63 %"), ([32, 32], None)):
        other = str(tmp_path / "-".join(map(str, policy)))
        for seed in range(3):
            write_run(other, "Hopper-v4", "geppo", seed, [100.0 + seed] * 6, hidden_pi=policy)
            write_run(other, "Hopper-v4", "ppo", seed, [100.0 - seed] * 6, hidden_pi=policy)
        lines = tables.draws(tables.summarise(other), k=2)
        assert (expect in lines[2]) if expect else ("paper" not in lines[2] and "reaches" not in "".join(lines)), lines
        assert lines[-1].endswith("for the 400-300 policy." if expect else "no mean improvement for this policy.")
    # in a README block: the section's lines, refilled from the logs
    readme = tmp_path / "R.md"
    readme.write_text(f"<!-- geppo_lab.plot {root} : draws -->\n<!-- end -->\n")
    plot.main(["--readme", str(readme)])
    assert "needs at least 5 seeds" in readme.read_text() and tables.readme_blocks(readme.read_text()) == readme.read_text()


def test_a_variant_is_named_by_the_settings_it_changes_and_tabled_against_any_other(tmp_path, capsys):
    """rundir.variant names a run by its algo and the settings it changes off geppo.Settings'
    defaults; the tables group by (env, variant) over several roots, and plot --base compares
    a variant with GePPO: its own columns, improvement, headline, reach and robust rows."""
    assert rundir.variant({"algo": "geppo", "weights": "optimal-ess", "n": 1024, "eps": 0.1}) == "geppo"
    assert rundir.variant({"algo": "ppo", "B": 4, "dtype": "float64", "alpha": 0.03}) == "ppo B=4 dtype=float64"
    assert rundir.variant({"algo": "geppo", "weights": "uniform-2b-1", "hidden_pi": [400, 300]}) == \
        "geppo weights=uniform-2b-1"                                    # per-task settings name no variant
    assert set(cli.DERIVED) | set(cli.PER_TASK) <= set(rundir.UNNAMED)
    make_fake_sweep(str(tmp_path / "main"))
    for seed, returns in ((0, [20] * 6), (1, [40] * 6)):                 # Hopper's GePPO averages 100 and 200
        d = fake_run(str(tmp_path / "theorem3"), "Hopper-v4", "geppo", seed, returns)
        set_config(d, weights="uniform-2b-1")
    s = tables.summarise([str(tmp_path / "main"), str(tmp_path / "theorem3")])
    assert ("Hopper-v4", "geppo weights=uniform-2b-1") in s["groups"] and ("Hopper-v4", "geppo") in s["groups"]
    assert s["root"] == f"{tmp_path / 'main'}, {tmp_path / 'theorem3'}"
    md = tmp_path / "t.md"
    plot.main([str(tmp_path / "main"), str(tmp_path / "theorem3"), "--table", "--no-plots", "--extra",
               "--base", "geppo", "--envs", "Hopper-v4", "--md", str(md)])
    text = md.read_text()
    assert "| env | seeds | GePPO | GePPO weights=uniform-2b-1 | GePPO weights=uniform-2b-1 vs GePPO |" in text
    assert "| Hopper-v4 | 2 | 150.0 +- 50.0 | 30.0 +- 10.0 | -80.0 % " in text and "| PPO" not in text
    assert "| average return throughout training | -80.0 % " in text and "P(GePPO weights=uniform-2b-1 > X)" in text
    assert "## Samples to reach GePPO's final return" in text
    # without --variant, the one variant that changes a setting; a name that is not there is an error
    d = fake_run(str(tmp_path / "f"), "Hopper-v4", "geppo", 0, [1] * 6)
    set_config(d, dtype="float64")
    for argv, message in ((["--base", "geppo", "ppo", "ppo-adapt"], None),
                          (["--base", "geppo", "--variant", "geppo B=4"], "no variant 'geppo B=4' under"),
                          (["--base", "gepo"], "no variant 'gepo' under")):
        if message is None:
            plot.main([str(tmp_path / "main"), str(tmp_path / "theorem3"), "--table", "--no-plots", *argv])
            assert "| GePPO weights=uniform-2b-1 vs PPO | GePPO weights=uniform-2b-1 vs PPO-Adapt |" in \
                capsys.readouterr().out
            continue
        with pytest.raises(SystemExit, match=message):
            plot.main([str(tmp_path / "main"), str(tmp_path / "theorem3"), "--table", "--no-plots", *argv])
    with pytest.raises(SystemExit):                      # two variants that change a setting: say which
        plot.main([str(tmp_path / "main"), str(tmp_path / "theorem3"), str(tmp_path / "f"), "--table", "--base", "ppo"])
    assert "say which of the variants geppo dtype=float64, geppo weights=uniform-2b-1" in capsys.readouterr().err


def test_variants_shared_by_every_run_name_none_and_per_task_settings_split_groups(tmp_path):
    """A table of runs that all change one setting (the shipped float64 runs) names them by their
    algorithm, as before; runs of one variant that differ in a per-task setting (n) are two groups,
    each named by its value."""
    for algo in ("geppo", "ppo"):
        d = fake_run(str(tmp_path / "f64"), "Hopper-v4", algo, 0, [10] * 6)
        set_config(d, dtype="float64")
    s = tables.summarise(str(tmp_path / "f64"))
    assert set(s["groups"]) == {("Hopper-v4", "geppo"), ("Hopper-v4", "ppo")}
    assert "Every run here has dtype=float64, which the names leave out." in tables.table(s)
    fake_run(str(tmp_path / "n"), "Hopper-v4", "geppo", 0, [10] * 6)
    d = fake_run(str(tmp_path / "n"), "Hopper-v4", "geppo", 1, [10] * 6)
    set_config(d, n=5000)
    assert set(tables.summarise(str(tmp_path / "n"))["groups"]) == {("Hopper-v4", "geppo n=10000"),
                                                                    ("Hopper-v4", "geppo n=5000")}


def test_a_settings_effect_on_the_lead_by_hand(tmp_path, capsys):
    """Runs of GePPO and a baseline without a setting (one root) and with it (another): the
    'setting' section gives the lead in each arm, the change in points with its bootstrap interval
    (each (env, algorithm, arm)'s seeds resampled independently), and each algorithm against
    itself, against an enumeration by hand; plot ROOT ROOT --table adds it, a README block of two
    roots refills it, and a setting only GePPO has (an ablation) makes no such section."""
    without, with_ = str(tmp_path / "main"), str(tmp_path / "protocol")
    # Hopper without: GePPO [100, 200] vs PPO [100, 100], +50 % (a resample +0, +50, +100 % with chance 1/4, 1/2,
    # 1/4); with: [120, 120] vs [100, 100], +20 % in every resample. Walker2d: +0 % without, +100 % with, always
    for root, env, gs, bs in ((without, "Hopper-v4", (100, 200), (100, 100)), (with_, "Hopper-v4", (120, 120), (100, 100)),
                              (without, "Walker2d-v4", (100, 100), (100, 100)), (with_, "Walker2d-v4", (100, 100), (50, 50))):
        for seed, (x, y) in enumerate(zip(gs, bs)):
            for algo, value, eps in (("geppo", x, 0.1), ("ppo", y, 0.2)):
                d = fake_run(root, env, algo, seed, [value] * 6, eps=eps)
                if root == with_:
                    set_config(d, reset_every_batch=True)
    s = tables.summarise([without, with_])
    assert tables.setting_of(s) == "reset_every_batch=True"
    heading, lines = tables.section(s, "setting")
    assert heading == "## GePPO's lead without and with reset_every_batch=True"
    # Hopper's change: 20 - (0, 50, 100) = +20, -30, -80, the ends at chance 1/4; the mean over the two envs
    # changes from 25 to 60, a resample (Hopper's change + 100) / 2 = 60, 35 or 10
    assert lines[:7] == [
        "Average return throughout training (the paper's metric):", "",
        "| env | seeds without / with | GePPO vs PPO without | with | change, points |", "|---|---|---|---|---|",
        "| Hopper-v4 | 2 / 2 | +50.0 % [+0.0, +100.0] | +20.0 % [+20.0, +20.0] | -30.0 [-80.0, +20.0] |",
        "| Walker2d-v4 | 2 / 2 | +0.0 % [+0.0, +0.0] | +100.0 % [+100.0, +100.0] | +100.0 [+100.0, +100.0] |",
        "| **mean over envs** (2) | | **+25.0 % [+0.0, +50.0]** | **+60.0 % [+60.0, +60.0]** | **+35.0 [+10.0, +60.0]** |"]
    assert lines[10:15] == lines[2:7]       # flat runs: the smoothed curves' leads are the same
    # GePPO with it against without on Hopper: 120 against 100, 150 or 200 -> +20, -20, -40 %
    i = lines.index("Each algorithm with reset_every_batch=True against itself without, average return throughout training:")
    assert lines[i + 2:i + 7] == [
        "| env | GePPO reset_every_batch=True vs GePPO | PPO reset_every_batch=True vs PPO |", "|---|---|---|",
        "| Hopper-v4 | -20.0 % [-40.0, +20.0] | +0.0 % [+0.0, +0.0] |",
        "| Walker2d-v4 | +0.0 % [+0.0, +0.0] | -50.0 % [-50.0, -50.0] |",
        "| **mean over envs** (2) | **-10.0 % [-20.0, +10.0]** | **-25.0 % [-25.0, -25.0]** |"]
    plot.main([without, with_, "--table", "--no-plots"])
    assert heading in capsys.readouterr().out
    plot.main([without, "--table", "--no-plots", "--extra"])            # one arm only: no such section
    assert "lead without and with" not in capsys.readouterr().out
    readme = tmp_path / "R.md"
    readme.write_text(f"<!-- geppo_lab.plot {without} {with_} --envs Hopper-v4 : setting -->\n<!-- end -->\n")
    plot.main(["--readme", str(readme)])
    assert "| Hopper-v4 | 2 / 2 | +50.0 % [+0.0, +100.0] |" in readme.read_text() and "Walker2d" not in readme.read_text()
    assert tables.readme_blocks(readme.read_text()) == readme.read_text()
    d = fake_run(with_, "Walker2d-v4", "ppo", 2, [50] * 6, eps=0.2)        # a third seed of one algorithm: a range
    set_config(d, reset_every_batch=True)
    assert "| Walker2d-v4 | 2 / 2-3 | +0.0 % " in "\n".join(tables.section(tables.summarise([without, with_]), "setting")[1])
    fake_run(without, "Swimmer-v4", "geppo", 0, [1] * 6)                 # one arm only: named as left out
    note = tables.section(tables.summarise([without, with_]), "setting")[1][-1]
    assert note.endswith("Left out, as not every algorithm has runs in both arms there: Swimmer-v4.")
    assert "with as few as 2 seeds on a side such an interval is too narrow" in note
    # the arms in different envs: no env to table; two settings at once: one at a time
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    for root, env, extra in ((a, "Hopper-v4", {}), (b, "Walker2d-v4", {"reset_every_batch": True}),
                             (b, "Hopper-v4", {"dtype": "float64"})):
        for algo in ("geppo", "ppo"):
            d = fake_run(root, env, algo, 0, [1] * 6)
            set_config(d, **extra)
    assert tables.section(tables.summarise([a, b], only=["Hopper-v4", "Walker2d-v4"]), "setting")[1] == [
        "More than one setting is tabled both without and with it (dtype=float64, reset_every_batch=True): table the "
        "roots of one setting at a time."]
    s = tables.summarise([a, b], only=["Walker2d-v4", "Hopper-v4"], variants=["geppo", "ppo", "geppo reset_every_batch=True",
                                                                           "ppo reset_every_batch=True"])
    assert tables.section(s, "setting")[1] == ["No env has runs of GePPO, PPO both without and with reset_every_batch=True."]
    # a setting GePPO alone has (Theorem 3's weights): no baseline in both arms, no section
    d = fake_run(str(tmp_path / "theorem3"), "Hopper-v4", "geppo", 0, [1] * 6)
    set_config(d, weights="uniform-2b-1")
    s = tables.summarise([without, str(tmp_path / "theorem3")])
    assert tables.setting_of(s) is None and "lead without and with" not in tables.table(s, extra=True)
    assert tables.section(s, "setting")[1] == ["No setting is tabled both without and with it for GePPO and for a baseline."]


def test_bootstrap_lead_change_is_the_difference_of_the_arms(tmp_path):
    """bootstrap_lead_change's interval, with an arm whose seeds are all equal (it resamples to itself),
    is the other arm's bootstrap_mean_improvement interval shifted by the first's lead, to the Monte
    Carlo error of 10,000 resamples; with a single seed on a side there is none."""
    rng = np.random.default_rng(3)
    spread = [(rng.normal(120, 15, 5), rng.normal(100, 10, 6)), (rng.normal(90, 5, 4), rng.normal(80, 20, 5))]
    flat = [(np.full(3, 110.0), np.full(4, 100.0)), (np.full(5, 60.0), np.full(2, 80.0))]   # +10 % and -25 %
    lo, hi = stats.bootstrap_mean_improvement(spread)
    for without, with_, sign in ((flat, spread, 1), (spread, flat, -1)):
        a, b = stats.bootstrap_lead_change(without, with_)
        expect = sorted((sign * (lo + 7.5), sign * (hi + 7.5)))      # with minus without; the flat arm's mean -7.5 %
        assert abs(a - expect[0]) < 1.0 and abs(b - expect[1]) < 1.0, (a, b, expect)
    assert stats.bootstrap_lead_change(flat, flat) == (0.0, 0.0)
    # two spread arms, resampled independently: the change's interval is about as wide as the root of the sum of
    # the squares of the arms' own (their widths add in quadrature), centred near the change itself
    other = [(rng.normal(100, 12, 8), rng.normal(90, 9, 8)), (rng.normal(70, 6, 8), rng.normal(75, 12, 8))]
    spread = [(rng.normal(120, 15, 8), rng.normal(100, 10, 8)), (rng.normal(90, 5, 8), rng.normal(80, 20, 8))]
    w = [np.subtract(*reversed(stats.bootstrap_mean_improvement(arm))) for arm in (other, spread)]
    lo, hi = stats.bootstrap_lead_change(other, spread)
    change = np.mean([stats.improvement(*p) for p in spread]) - np.mean([stats.improvement(*p) for p in other])
    assert hi - lo == pytest.approx(np.hypot(*w), rel=0.15) and lo < change < hi and hi - lo > max(w)
    assert stats.bootstrap_lead_change([(np.ones(1), np.ones(3))] + flat[1:], flat) is None
