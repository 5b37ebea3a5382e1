"""Tests of sweep.py and plot.py: the binning and table numbers worked out by
hand, the sweep's queue order and restart decisions, and one tiny real sweep.
matplotlib is never imported here."""
import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import geppo
import plot
import sweep

HERE = os.path.dirname(os.path.abspath(__file__))
NAN = float("nan")


# ----------------------------------------------------------------------------
# plot.py: binning, smoothing, the table
# ----------------------------------------------------------------------------
def test_binned_curve_by_hand():
    # bins of 10,000: (0, 10000] (10000, 20000] (20000, 30000] (30000, 40000]
    steps = [2048, 4096, 6144, 8192, 10000, 12288, 14336, 32768, 34816]
    values = [NAN, 10, 20, NAN, 30, 40, NAN, 50, NAN]
    # bin 0: mean(10, 20, 30) (10000 belongs to bin 0); bin 1: 40; bin 2 empty: 40 again; bin 3: 50
    np.testing.assert_allclose(plot.binned_curve(steps, values), [20, 40, 40, 50])
    np.testing.assert_allclose(plot.binned_curve(steps, values, total=20000), [20, 40])
    np.testing.assert_allclose(plot.binned_curve(steps, values, total=60000), [20, 40, 40, 50, NAN, NAN])
    np.testing.assert_allclose(plot.binned_curve(steps, values, bin_size=5000), [10, 25, 40, 40, 40, 40, 50])
    # no value yet: NaN until the first one, then forward-filled
    np.testing.assert_allclose(plot.binned_curve([5000, 15000, 25000, 45000], [NAN, NAN, 7, NAN]), [NAN, NAN, 7, 7, 7])
    assert len(plot.binned_curve([], [])) == 0


def test_smooth_is_a_trailing_mean():
    np.testing.assert_allclose(plot.smooth(np.array([1.0, 2, 3, 4]), 2), [1, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(plot.smooth(np.array([1.0, 2, 3, 4]), 10), [1, 1.5, 2, 2.5])
    np.testing.assert_allclose(plot.smooth(np.array([NAN, 2, 4]), 2), [NAN, 2, 3])


def fake_run(root, env, algo, seed, returns, minutes=1.0, total=60000, eps=0.1):
    """A run directory as geppo.py writes it: one progress row per 10,000 steps."""
    d = os.path.join(root, "nested", f"{env}__{algo}__{seed}")
    os.makedirs(d)
    json.dump({"env": env, "algo": algo, "seed": seed, "n": 10000, "total_steps": total, "eps": eps,
               "eps_ppo": 0.2}, open(os.path.join(d, "config.json"), "w"))
    with open(os.path.join(d, "progress.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=geppo.COLUMNS)
        w.writeheader()
        for i, ret in enumerate(returns):
            row = dict.fromkeys(geppo.COLUMNS, 0)
            row.update(steps=10000 * (i + 1), update=i + 1, return_mean="" if np.isnan(ret) else ret, eval_return="",
                       tv=0.01 * (i + 1), time=minutes * 60 * (i + 1) / len(returns))
            w.writerow(row)
    return d


def make_fake_sweep(root):
    # Hopper: GePPO averages 100 and 200 (final 112, 212); PPO 50, 150; PPO-Adapt -100, -300
    fake_run(root, "Hopper-v4", "geppo", 0, [40, 100, 100, NAN, 100, 160], minutes=2)
    fake_run(root, "Hopper-v4", "geppo", 1, [140, 200, 200, 200, 200, 260], minutes=6)
    fake_run(root, "Hopper-v4", "geppo", 2, [1000, 1000, 1000])                 # partial: 30,000 of 60,000
    fake_run(root, "Hopper-v4", "ppo", 0, [50] * 6, eps=0.2)
    fake_run(root, "Hopper-v4", "ppo", 1, [150] * 6, eps=0.2)
    fake_run(root, "Hopper-v4", "ppo-adapt", 0, [-100] * 6, eps=0.2)
    fake_run(root, "Hopper-v4", "ppo-adapt", 1, [-300] * 6, eps=0.2)
    # HalfCheetah: GePPO 10 and 30 against PPO 10 and 10: +100 %; one PPO-Adapt seed only
    fake_run(root, "HalfCheetah-v4", "geppo", 0, [10] * 6)
    fake_run(root, "HalfCheetah-v4", "geppo", 1, [30] * 6)
    fake_run(root, "HalfCheetah-v4", "ppo", 0, [10] * 6, eps=0.2)
    fake_run(root, "HalfCheetah-v4", "ppo", 1, [10] * 6, eps=0.2)
    fake_run(root, "HalfCheetah-v4", "ppo-adapt", 0, [20] * 6, eps=0.2)


def test_summarise_and_table_by_hand(tmp_path):
    make_fake_sweep(str(tmp_path))
    s = plot.summarise(str(tmp_path))
    g = s["groups"]["Hopper-v4", "geppo"]
    assert [r["seed"] for r in g["runs"]] == [0, 1]                  # the partial seed 2 is left out
    np.testing.assert_allclose(g["average"], [100, 200])           # the NaN row's bin forward-fills 100
    np.testing.assert_allclose(g["final"], [112, 212])
    assert g["minutes"] == pytest.approx(4.0)                       # median of 2 and 6
    assert plot.mean_se(g["average"]) == pytest.approx((150, 50))   # std ddof=1 = 70.71, / sqrt(2)
    assert s["improvement"]["Hopper-v4"] == pytest.approx({"ppo": 50.0, "ppo-adapt": 175.0})
    assert s["improvement"]["HalfCheetah-v4"] == pytest.approx({"ppo": 100.0, "ppo-adapt": 0.0})
    assert [(r["seed"], r["steps"]) for r in s["partial"]] == [(2, 30000)]

    text = plot.table(s)
    assert "| GePPO | 2 | 60,000 | 150.0 +- 50.0 | 162.0 +- 50.0 | 0: 100.0, 1: 200.0 | 4.00 |" in text
    assert "| PPO-Adapt | 1 | 60,000 | 20.0 (n=1) | 20.0 (n=1) | 0: 20.0 |" in text
    assert "GePPO over PPO: +50.0 %" in text and "GePPO over PPO-Adapt: +175.0 %" in text
    assert "Mean improvement of GePPO over PPO: +75.0 % over 2 envs" in text
    assert "Mean improvement of GePPO over PPO-Adapt: +87.5 % over 2 envs" in text
    assert "Hopper-v4 geppo seed 2: 30,000 of 60,000 steps" in text and "left out" in text

    s = plot.summarise(str(tmp_path), partial=True)                # seed 2 now counts: 1000 over its 3 bins
    np.testing.assert_allclose(s["groups"]["Hopper-v4", "geppo"]["average"], [100, 200, 1000])
    assert "30,000 - 60,000 (1 partial)" in plot.table(s)


def test_plot_table_cli_needs_no_matplotlib(tmp_path):
    make_fake_sweep(str(tmp_path))
    code = ("import sys, plot; plot.main([sys.argv[1], '--table', '--no-plots']); "
            "assert 'matplotlib' not in sys.modules")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=HERE, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "150.0 +- 50.0" in out.stdout
    assert "150.0 +- 50.0" in (tmp_path / "results.md").read_text()
    # without matplotlib the table still works and drawing says what to install
    code = "import sys; sys.modules['matplotlib'] = None; import plot; plot.main([sys.argv[1], '--table'])"
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=HERE, capture_output=True, text=True)
    assert out.returncode == 1 and "150.0 +- 50.0" in out.stdout and "pip install matplotlib" in out.stderr


# ----------------------------------------------------------------------------
# sweep.py: the queue, restart decisions, --index, one real sweep
# ----------------------------------------------------------------------------
def dry_run(capsys, *argv):
    assert sweep.main(["--dry-run", *argv]) == 0
    return [line for line in capsys.readouterr().out.splitlines() if line.startswith("[")]


def test_dry_run_order_is_seed_major_and_interleaved(tmp_path, capsys):
    lines = dry_run(capsys, "--envs", "A", "B", "--algos", "geppo", "ppo", "--seeds", "0", "1", "--root", str(tmp_path),
                    "--", "--n", "512")
    outs = [line.split("--out ")[1].split()[0] for line in lines]
    assert [os.path.basename(o) for o in outs] == ["A__geppo__0", "A__ppo__0", "B__geppo__0", "B__ppo__0",
                                                    "A__geppo__1", "A__ppo__1", "B__geppo__1", "B__ppo__1"]
    assert all(line.endswith("--n 512") and " new: " in line for line in lines)
    assert "--env B --algo ppo --seed 1" in lines[7]
    picked = dry_run(capsys, "--envs", "A", "B", "--algos", "geppo", "ppo", "--seeds", "0", "1", "--root", str(tmp_path),
                     "--index", "5")
    assert len(picked) == 1 and picked[0].startswith("[5] new:") and "A__ppo__1" in picked[0]
    with pytest.raises(SystemExit):
        sweep.main(["--envs", "A", "--algos", "ppo", "--seeds", "0", "--index", "1", "--dry-run"])


def test_finished_unfinished_new(tmp_path, capsys):
    def run_dir(algo, steps=None, config=True):
        d = tmp_path / f"E__{algo}__0"
        d.mkdir()
        if config:
            (d / "config.json").write_text(json.dumps({"n": 512, "total_steps": 4096}))
        if steps is not None:
            np.savez(d / "checkpoint.npz", steps=steps)
        return str(d)
    done, part, died = run_dir("geppo", 4096), run_dir("ppo", 3584), run_dir("ppo-adapt")
    assert sweep.run_status(done) == ("done", 4096)
    assert sweep.run_status(part) == ("resume", 3584)               # 3584 + 512 <= 4096: room for one more batch
    assert sweep.run_status(died) == ("new", 0)                     # config.json but no checkpoint: start afresh
    assert sweep.run_status(str(tmp_path / "nothing")) == ("new", 0)
    assert sweep.run_status(done, total=8192) == ("resume", 4096)
    argv = ["--envs", "E", "--algos", "geppo", "ppo", "ppo-adapt", "--seeds", "0", "--root", str(tmp_path)]
    lines = dry_run(capsys, *argv)
    assert lines[0].startswith("[0] skip") and "finished at 4,096 steps" in lines[0]
    assert lines[1].startswith("[1] resume:") and lines[1].endswith(f"--resume {part}")
    assert lines[2].startswith("[2] new:") and f"--out {died}" in lines[2]
    lines = dry_run(capsys, *argv, "--", "--total-steps=8192", "--epochs", "2")
    assert lines[0].endswith(f"--resume {done} --total-steps 8192")   # only --total-steps goes with --resume
    assert lines[2].endswith("--total-steps=8192 --epochs 2")


def test_tiny_sweep_end_to_end_then_skips(tmp_path):
    cmd = [sys.executable, os.path.join(HERE, "sweep.py"), "--envs", "InvertedPendulum-v4", "--algos", "geppo", "ppo",
           "--seeds", "0", "--jobs", "2", "--root", str(tmp_path), "--",
           "--total-steps", "4096", "--n", "512", "--minibatches", "8", "--epochs", "2"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 finished" in out.stdout
    for algo in ("geppo", "ppo"):
        d = tmp_path / f"InvertedPendulum-v4__{algo}__0"
        assert sweep.run_status(str(d)) == ("done", 4096)
        assert "logging to" in (d / "stdout.txt").read_text()
        assert plot.load_run(str(d))["finished"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.count("] skip ") == 2 and "2 skipped" in out.stdout, out.stdout


def test_ctrl_c_makes_the_runs_checkpoint_and_stop(tmp_path):
    cmd = [sys.executable, os.path.join(HERE, "sweep.py"), "--envs", "InvertedPendulum-v4", "--algos", "geppo",
           "--seeds", "0", "--root", str(tmp_path), "--", "--total-steps", "1000000", "--n", "512", "--minibatches", "8"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    log, t0 = tmp_path / "InvertedPendulum-v4__geppo__0" / "stdout.txt", time.time()
    while not (log.exists() and "\nsteps " in log.read_text()) and time.time() - t0 < 30:   # a progress line
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=30)[0]
    assert proc.returncode == 130 and "stopped at" in out and "1 stopped early" in out, out
    status, steps = sweep.run_status(str(log.parent))
    assert status == "resume" and 512 < steps < 1_000_000
    assert "checkpoint" in log.read_text()


@pytest.mark.skipif(sweep.fcntl is None, reason="run directory locks need fcntl (POSIX)")
def test_a_run_directory_serves_one_sweep_at_a_time(tmp_path):
    d = tmp_path / "InvertedPendulum-v4__ppo__0"
    d.mkdir()
    with open(d / "sweep.lock", "w") as lock:                      # as a child of another sweep holds it
        sweep.fcntl.flock(lock, sweep.fcntl.LOCK_EX | sweep.fcntl.LOCK_NB)
        out = subprocess.run([sys.executable, os.path.join(HERE, "sweep.py"), "--envs", "InvertedPendulum-v4",
                              "--algos", "ppo", "--seeds", "0", "--root", str(tmp_path), "--", "--total-steps", "1024",
                              "--n", "512", "--minibatches", "8"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "another sweep is running it" in out.stdout and "1 busy" in out.stdout, out.stdout
    assert not (d / "config.json").exists()
