"""sweep.py: the queue, restart decisions, --index, locks, and one real sweep."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from geppo_lab import cli
from geppo_lab import rundir
from geppo_lab import sweep
from geppo_lab import tables

from geppo_lab.tests.helpers import HERE, tool, repo_env, run, load, wait_for, ENV_MODULE


def dry_run(capsys, *argv):
    assert sweep.main(["--dry-run", *argv]) == 0
    return [line for line in capsys.readouterr().out.splitlines() if line.startswith("[")]


def test_seed_ranges_queue_as_plot_reads_them(capsys):
    """--seeds takes ranges as plot does (0-2 5: seeds 0, 1, 2 and 5), each seed once."""
    from geppo_lab import sweep
    assert sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0-2", "5", "1", "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("4 runs") and [line.split("--seed ")[1].split()[0] for line in lines[1:]
                                              if line.startswith("[")] == ["0", "1", "2", "5"]


def test_dry_run_names_the_variant_as_the_tables_will(capsys):
    """A sweep of changed settings says which variant its runs are: the name plot.py's tables give
    them (rundir.variant), so --base/--variant can be given before a run is made."""
    assert sweep.main(["--envs", "Pendulum-v1", "--algos", "geppo", "--seeds", "0", "--dry-run", "--",
                       "--weights", "uniform-2b-1", "--n", "512"]) == 0
    assert "Pendulum-v1 geppo: the variant 'geppo weights=uniform-2b-1'" in capsys.readouterr().out

def test_dry_run_order_is_seed_major_and_interleaved(tmp_path, capsys):
    lines = dry_run(capsys, "--envs", "Pendulum-v1", "MountainCarContinuous-v0", "--algos", "geppo", "ppo", "--seeds", "0", "1", "--root", str(tmp_path),
                    "--", "--n", "512")
    outs = [line.split("--out ")[1].split()[0] for line in lines]
    assert [os.path.basename(o) for o in outs] == [f"{e}__{a}__{s}" for s in (0, 1) for e in ("Pendulum-v1", "MountainCarContinuous-v0")
                                                    for a in ("geppo", "ppo")]
    assert all(line.endswith("--n 512") and " new: " in line for line in lines)
    assert "--env MountainCarContinuous-v0 --algo ppo --seed 1" in lines[7]
    picked = dry_run(capsys, "--envs", "Pendulum-v1", "MountainCarContinuous-v0", "--algos", "geppo", "ppo", "--seeds", "0", "1",
                     "--root", str(tmp_path), "--index", "5")
    assert len(picked) == 1 and picked[0].startswith("[5] new:") and "Pendulum-v1__ppo__1" in picked[0]
    with pytest.raises(SystemExit):
        sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0", "--index", "1", "--dry-run"])
    for extra, message in ((["--seed", "5"], "the sweep sets --env, --algo, --seed"),
                           (["--se", "5"], "unrecognized arguments: --se 5"),     # an abbreviation of --seed
                           (["--n", "x"], "argument --n: invalid int value: 'x'")):
        with pytest.raises(SystemExit):
            sweep.main(["--envs", "Pendulum-v1", "--root", str(tmp_path), "--dry-run", "--", *extra])
        assert message in capsys.readouterr().err


def test_finished_unfinished_new(tmp_path, capsys):
    def run_dir(algo, steps=None, config=True):
        d = tmp_path / f"Pendulum-v1__{algo}__0"
        d.mkdir()
        if config:      # what geppo.py writes, in part
            (d / "config.json").write_text(json.dumps({"env": "Pendulum-v1", "algo": algo, "nu": [1.0], "out": str(d),
                                                       "command": "geppo.py", "n": 512, "total_steps": 4096,
                                                       "epochs": 2, "hidden_pi": [64, 64]}))
        if steps is not None:
            np.savez(d / "checkpoint.npz", steps=steps)
        return str(d)
    done, part, died = run_dir("geppo", 4096), run_dir("ppo", 3584), run_dir("ppo-adapt")
    assert sweep.run_status(done) == ("done", 4096)
    assert sweep.run_status(part) == ("resume", 3584)               # 3584 + 512 <= 4096: room for one more batch
    assert sweep.run_status(died) == ("new", 0)                     # its own config.json, no checkpoint: afresh
    assert sweep.run_status(str(tmp_path / "nothing")) == ("new", 0)
    cfg = json.loads(open(os.path.join(died, "config.json")).read())
    for other in ({**cfg, "out": str(tmp_path / "elsewhere")}, {**cfg, "resumes": [1024]},
                  {k: v for k, v in cfg.items() if k != "command"}):   # another's, resumed, not geppo.py's
        (tmp_path / "other").mkdir(exist_ok=True)
        (tmp_path / "other" / "config.json").write_text(json.dumps(other))
        assert sweep.run_status(str(tmp_path / "other")) == ("foreign", 0)   # geppo.py would refuse it too
    shipped = tmp_path / "shipped"                                 # logged updates, no checkpoint: left alone
    shipped.mkdir()
    (shipped / "progress.csv").write_text("steps,update\n512,1\n")
    assert sweep.run_status(str(shipped)) == ("logs", 0)
    (shipped / "progress.csv").write_text("steps,update\n")          # a header of no run geppo.py would replace
    assert sweep.run_status(str(shipped)) == ("foreign", 0)
    assert sweep.run_status(done, total=8192) == ("resume", 4096)
    argv = ["--envs", "Pendulum-v1", "--algos", "geppo", "ppo", "ppo-adapt", "--seeds", "0", "--root", str(tmp_path)]
    lines = dry_run(capsys, *argv, "--", "--n", "512", "--epochs", "2")      # the settings of the runs there
    assert lines[0].startswith("[0] skip") and "finished at 4,096 steps" in lines[0]
    assert lines[1].startswith("[1] resume:") and lines[1].endswith(f"--resume {part}")
    assert lines[2].startswith("[2] new:") and f"--out {died}" in lines[2]
    lines = dry_run(capsys, *argv, "--", "--n", "512", "--total-steps=8192", "--epochs", "2")
    assert lines[0].endswith(f"--resume {done} --total-steps 8192")   # only --total-steps goes with --resume
    assert lines[2].endswith("--total-steps=8192 --epochs 2")
    with pytest.raises(SystemExit):                       # a new setting would sit beside the old one's runs
        sweep.main(["--dry-run", *argv, "--", "--n", "512", "--epochs=3"])
    assert f"{done} was started with --epochs 2, and the flags after -- make it 3" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.main(["--dry-run", *argv, "--", "--n", "512", "--epochs", "2", "--hidden", "8", "8"])
    assert "was started with --hidden-pi [64, 64], and the flags after -- make it [8, 8]" in capsys.readouterr().err
    os.remove(os.path.join(part, "config.json"))          # a checkpoint without its config.json: left alone
    assert sweep.run_status(part) == ("damaged", 0)
    assert dry_run(capsys, *argv, "--", "--n", "512", "--epochs", "2")[1] == f"[1] skip {part}: it holds a checkpoint but no config.json; " \
                                        "restore config.json, or move the directory away to run it again"
    with open(os.path.join(died, "config.json"), "w") as f:
        f.write('{"n": 512}')                                             # a config.json geppo.py did not write
    assert dry_run(capsys, *argv, "--", "--n", "512", "--epochs", "2")[2] == f"[2] skip {died}: it holds a config.json " \
        "that geppo.py did not leave there for a run of this directory that died before its first checkpoint " \
        "(written by hand, or for another directory, or resumed); move the directory away to run it again"
    fd = rundir.try_lock(done)
    assert sweep.busy(done) and not sweep.busy(died)                       # a geppo.py holds done's lock
    os.close(fd)
    assert not sweep.busy(done)


def test_tiny_sweep_end_to_end_then_skips(tmp_path):
    cmd = [*tool("sweep"), "--envs", "InvertedPendulum-v4", "--algos", "geppo", "ppo",
           "--seeds", "0", "--jobs", "2", "--root", str(tmp_path), "--",
           "--total-steps", "4096", "--n", "512", "--minibatches", "8", "--epochs", "2"]
    died = tmp_path / "InvertedPendulum-v4__ppo__0"              # a run that died before its first checkpoint
    died.mkdir()
    (died / "config.json").write_text(json.dumps({"env": "InvertedPendulum-v4", "algo": "ppo", "nu": [1.0],
                                                  "command": "geppo.py", "out": str(died)}))
    (died / "progress.csv").write_text("steps,update\n")
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 finished" in out.stdout
    for algo in ("geppo", "ppo"):
        d = tmp_path / f"InvertedPendulum-v4__{algo}__0"
        assert sweep.run_status(str(d)) == ("done", 4096)
        assert "logging to" in (d / "stdout.txt").read_text()
        assert tables.load_run(str(d))["finished"]
    assert "of a run that stopped before its first checkpoint; starting afresh" in (died / "stdout.txt").read_text()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.count("] skip ") == 2 and "2 skipped" in out.stdout, out.stdout


def test_a_failing_run_fails_the_sweep_and_names_its_output(tmp_path):
    """A child that exits with an error (here its env raises at step 600) is counted as
    failed, its stdout.txt named, and the sweep exits 1; the other runs go on."""
    (tmp_path / "failing.py").write_text(ENV_MODULE.replace("ENV_ID", "Fine-v0") + '\ngym.register(id="Fails-v0", '
                                         'entry_point=__name__ + ":CountEnv", kwargs={"fail_at": 600})\n')
    cmd = [*tool("sweep"), "--envs", "failing:Fails-v0", "failing:Fine-v0",
           "--algos", "ppo", "--seeds", "0", "--jobs", "1", "--root", str(tmp_path / "root"), "--",
           "--total-steps", "1024", "--n", "512", "--minibatches", "8", "--epochs", "1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=repo_env(PYTHONPATH=str(tmp_path)))
    bad = tmp_path / "root" / rundir.run_name("failing:Fails-v0", "ppo", 0)
    assert out.returncode == 1, out.stdout + out.stderr
    assert "1 finished" in out.stdout and "1 failed" in out.stdout and f"failed: see {bad / 'stdout.txt'}" in out.stdout
    assert "failed at environment step 600: RuntimeError: the simulation diverged" in (bad / "stdout.txt").read_text()
    assert sweep.run_status(str(tmp_path / "root" / rundir.run_name("failing:Fine-v0", "ppo", 0)))[0] == "done"


def test_a_sweep_checks_every_run_setting_before_it_starts_one(tmp_path, capsys):
    """The settings of every (env, algo) are checked as geppo.py checks them, env
    included, before any run starts, and a root holds one setting: a run of the same
    (env, algo) under it, queued or not, with other settings stops the sweep."""
    root = str(tmp_path / "root")
    base = ["--envs", "Pendulum-v1", "--seeds", "0", "--root", root, "--dry-run"]
    for argv, message in (
            (["--envs", "Pendulm-v1", "--root", root], "the runs of Pendulm-v1 geppo: unknown environment 'Pendulm-v1'"),
            (base + ["--", "--weights", "uniform-2b-1"], "the runs of Pendulum-v1 ppo: --weights chooses GePPO's"),
            (base + ["--", "--gamma", "1.5"], "the runs of Pendulum-v1 geppo: --gamma"),
            (base + ["--", "--n", "512", "--total-steps", "600"], "--total-steps 600 must cover the warm-up batch"),
            (base + ["--jobs", "0"], "--jobs must be at least 1, got 0"),
            (base + ["--seeds", "-1"], "'-1' is neither a seed nor a range"),
            (["--envs", "Pendulum-v1", "--root", __file__], "is a file; give a directory")):
        with pytest.raises(SystemExit):
            sweep.main(argv)
        assert message in capsys.readouterr().err, argv
    assert not os.path.exists(root)
    done = os.path.join(root, "Pendulum-v1__ppo__0")
    cli.main(["--env", "Pendulum-v1", "--algo", "ppo", "--seed", "0", "--n", "256", "--minibatches", "4",
                "--epochs", "1", "--total-steps", "512", "--out", done])
    capsys.readouterr()
    with pytest.raises(SystemExit):                     # seed 1 with the defaults beside seed 0 with --n 256
        sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "1", "--root", root, "--dry-run"])
    assert f"{done} was started with --n 256, and the flags after -- make it 2048" in capsys.readouterr().err
    os.rename(os.path.join(done, "checkpoint.npz"), tmp_path / "ckpt.npz")      # its log alone counts too
    with pytest.raises(SystemExit):
        sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "1", "--root", root, "--dry-run"])
    assert f"{done} was started with --n 256" in capsys.readouterr().err
    os.rename(tmp_path / "ckpt.npz", os.path.join(done, "checkpoint.npz"))
    cfg_path = os.path.join(done, "config.json")              # an earlier version's round-off, and a key since gone
    json.dump({**json.load(open(cfg_path)), "eps": 0.2 * (1 - 1e-15), "nu": [0.9999999999999996], "old": 1},
              open(cfg_path, "w"))
    lines = dry_run(capsys, "--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0", "1", "--root", root, "--",
                    "--n", "256", "--minibatches", "4", "--epochs", "1", "--total-steps", "1024")
    assert lines[0].endswith(f"--resume {done} --total-steps 1024") and " new: " in lines[1]
    assert tables.rounded is sweep.rounded                   # one rule: the runs tables.py groups, sweep.py resumes
    json.dump({**json.load(open(cfg_path)), "eps": 0.2 * (1 - 1e-9)}, open(cfg_path, "w"))     # not round-off
    with pytest.raises(SystemExit):
        sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0", "--root", root, "--dry-run", "--",
                    "--n", "256", "--minibatches", "4", "--epochs", "1"])
    assert f"{done} was started with --eps 0.1999999998" in capsys.readouterr().err


@pytest.mark.parametrize("both", [False, True])
def test_ctrl_c_makes_the_runs_checkpoint_and_stop(tmp_path, both):
    """Ctrl-C to the sweep, or (both) a SIGTERM to the sweep and to its run at once, as a
    scheduler or a service manager sends one to every process of a job: each run
    checkpoints and stops, none aborts."""
    cmd = [*tool("sweep"), "--envs", "InvertedPendulum-v4", "--algos", "geppo",
           "--seeds", "0", "--root", str(tmp_path), "--", "--total-steps", "1000000", "--n", "512",
           "--minibatches", "8"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=repo_env())
    log = tmp_path / "InvertedPendulum-v4__geppo__0" / "stdout.txt"
    wait_for(proc, lambda: log.exists() and "\nsteps " in log.read_text(), 120, "print a progress line")
    if both:
        children = open(f"/proc/{proc.pid}/task/{proc.pid}/children").read().split()
        assert len(children) == 1
        proc.send_signal(signal.SIGTERM)
        os.kill(int(children[0]), signal.SIGTERM)
    else:
        proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=30)[0]
    assert proc.returncode == 130 and "stopped at" in out and "1 stopped early" in out, out
    status, steps = sweep.run_status(str(log.parent))
    assert status == "resume" and 512 < steps < 1_000_000
    assert "checkpoint" in log.read_text()


@pytest.mark.skipif(sweep.fcntl is None, reason="run directory locks need fcntl (POSIX)")
def test_a_sweep_leaves_a_directory_that_a_geppo_process_holds(tmp_path, capsys):
    """A geppo.py started by hand in a sweep's run directory, still in its warm-up
    (config.json, no checkpoint), holds the directory's lock: the sweep skips it and
    deletes nothing."""
    import fcntl
    d = tmp_path / "InvertedPendulum-v4__geppo__0"
    d.mkdir()
    started = json.dumps({"env": "InvertedPendulum-v4", "algo": "geppo", "nu": [1.0], "command": "geppo.py", "out": str(d)})
    (d / "config.json").write_text(started)          # what a dead run would leave too: only the lock tells them apart
    (tmp_path / "InvertedPendulum-v4__ppo__0").mkdir()
    (tmp_path / "InvertedPendulum-v4__ppo__0" / "config.json").write_text("{}")     # a foreign one, left alone too
    fd = os.open(d, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        code = sweep.main(["--envs", "InvertedPendulum-v4", "--algos", "geppo", "ppo", "--seeds", "0", "--root", str(tmp_path)])
    finally:
        os.close(fd)
    out = capsys.readouterr().out
    assert "a geppo.py process is writing to it" in out and code == 0
    assert "0 skipped as already finished, 1 left alone (their skip lines say why), 1 busy in another process" in out
    assert (tmp_path / "InvertedPendulum-v4__ppo__0" / "config.json").read_text() == "{}"
    assert (d / "config.json").read_text() == started


def test_a_run_directory_serves_one_sweep_at_a_time(tmp_path):
    d = tmp_path / "InvertedPendulum-v4__ppo__0"
    d.mkdir()
    with open(d / "sweep.lock", "w") as lock:                      # as a child of another sweep holds it
        sweep.fcntl.flock(lock, sweep.fcntl.LOCK_EX | sweep.fcntl.LOCK_NB)
        out = subprocess.run([*tool("sweep"), "--envs", "InvertedPendulum-v4",
                              "--algos", "ppo", "--seeds", "0", "--root", str(tmp_path), "--", "--total-steps", "1024",
                              "--n", "512", "--minibatches", "8"], capture_output=True, text=True, timeout=60,
                             env=repo_env())
    assert out.returncode == 0 and "another sweep is running it" in out.stdout and "1 busy" in out.stdout, out.stdout
    assert not (d / "config.json").exists()


def test_the_sweeps_settings_check_sees_seeds_of_two_digits(tmp_path, capsys):
    root = tmp_path / "root"
    out = run(tmp_path, "seed12", "--total-steps", "768", "--gamma", "0.99")
    (root).mkdir()
    shutil.copytree(out, root / "Hopper-v4__geppo__12")
    os.remove(root / "Hopper-v4__geppo__12" / "checkpoint.npz")
    with pytest.raises(SystemExit):
        sweep.main(["--envs", "Hopper-v4", "--algos", "geppo", "--seeds", "0", "--root", str(root), "--dry-run"])
    assert "Hopper-v4__geppo__12 was started with --" in capsys.readouterr().err


def test_a_sweeps_lock_is_held_while_its_run_is_alive_even_when_the_sweep_is_gone(tmp_path):
    """Each run's sweep.lock passes to its geppo.py child: a sweep killed with kill -9
    leaves the lock held for as long as the run goes on, so a second sweep cannot start
    beside it, and free once the run has ended."""
    import fcntl
    root = tmp_path / "root"
    sweep_proc = subprocess.Popen([*tool("sweep"), "--envs", "Hopper-v4", "--algos",
                                   "geppo", "--seeds", "0", "--root", str(root), "--jobs", "1", "--", "--n", "256",
                                   "--minibatches", "8", "--epochs", "2", "--total-steps", "2560"], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, env=repo_env())
    d = root / "Hopper-v4__geppo__0"
    deadline = time.time() + 120
    while not (d / "config.json").exists() and time.time() < deadline:
        time.sleep(0.05)
    assert (d / "sweep.lock").exists(), "the sweep did not start its run"
    sweep_proc.kill()
    sweep_proc.wait()

    def free():
        with open(d / "sweep.lock") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True
            except OSError:
                return False
    assert not free()                                          # the sweep is gone, its run is not
    while not free() and time.time() < deadline + 120:
        time.sleep(0.1)
    assert free() and int(load(str(d))["steps"]) == 2560          # freed when the run had finished


@pytest.mark.parametrize("text", ["[]", '"text"', "null", "42"])
def test_a_sweep_leaves_a_config_json_of_another_program_alone(tmp_path, capsys, text):
    """Under a sweep's root, a config.json that is JSON but no object is a foreign
    directory, said in the skip line, before any run starts."""
    d = tmp_path / "Pendulum-v1__ppo__0"
    d.mkdir()
    (d / "config.json").write_text(text)
    lines = dry_run(capsys, "--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0", "--root", str(tmp_path))
    assert lines == [f"[0] skip {d}: it holds a config.json that geppo.py did not leave there for a run of this "
                     "directory that died before its first checkpoint (written by hand, or for another directory, "
                     "or resumed); move the directory away to run it again"]
    assert sweep.run_status(str(d)) == ("foreign", 0)


def test_a_run_is_done_when_less_than_a_batch_of_steps_is_left(tmp_path):
    """A run of n = 512 and total_steps 4000 at 3,584 steps has no room for a batch: done,
    not resumed; at 3,072 one batch fits."""
    d = tmp_path / "r"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"n": 512, "total_steps": 4000}))
    for steps, status in ((3584, "done"), (3072, "resume")):
        np.savez(d / "checkpoint.npz", steps=steps)
        assert sweep.run_status(str(d)) == (status, steps)
    assert sweep.run_status(str(d), total=4096) == ("resume", 3072)


@pytest.mark.skipif(sweep.fcntl is None, reason="run directory locks need fcntl (POSIX)")
def test_a_run_another_process_holds_is_busy_whether_new_or_resumed(tmp_path, capsys):
    """A run of the sweep's root stopped and resumed by hand: while that geppo.py holds
    its directory, the sweep calls it busy, starts nothing there and leaves no file in it."""
    root = tmp_path / "root"
    d = str(root / "Pendulum-v1__ppo__0")
    flags = ["--n", "256", "--minibatches", "4", "--epochs", "1"]
    cli.main(["--env", "Pendulum-v1", "--algo", "ppo", "--seed", "0", *flags, "--total-steps", "512", "--out", d])
    before = sorted(os.listdir(d))
    fd = rundir.try_lock(d)                                  # as the resume started by hand holds it
    try:
        code = sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0", "--root", str(root), "--",
                           *flags, "--total-steps", "1024"])
    finally:
        os.close(fd)
    out = capsys.readouterr().out
    assert code == 0 and f"[0] skip {d}: a geppo.py process is writing to it" in out, out
    assert "1 busy in another process" in out and "0 failed" in out
    assert sorted(os.listdir(d)) == before


def test_two_envs_never_share_a_run_directory(tmp_path, capsys, monkeypatch):
    """namespace/Name and namespace_Name (or module:Name and module_Name) are two envs with
    two run directories: file_name is one to one. A sweep directory of an earlier version,
    named with '_' for both, is found again for the env its config.json names, and never
    skipped or resumed as another env's run."""
    ids = ("colenv:NS/Col-v0", "colenv:NS_Col-v0", "colenv_NS:Col-v0")
    assert len({rundir.file_name(e) for e in ids}) == 3 and len({rundir.legacy_file_name(e) for e in ids}) == 1
    (tmp_path / "colenv.py").write_text(ENV_MODULE.replace('gym.register(id="ENV_ID", entry_point=__name__ + ":CountEnv")',
                                                           'gym.register(id="NS/Col-v0", entry_point=__name__ + ":CountEnv")\n'
                                                           'gym.register(id="NS_Col-v0", entry_point=__name__ + ":CountEnv")'))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), HERE]))
    root = str(tmp_path / "col")
    flags = ["--", "--total-steps", "512", "--n", "256", "--minibatches", "1", "--epochs", "1", "--hidden", "4"]
    assert sweep.main(["--envs", *ids[:2], "--algos", "ppo", "--seeds", "0", "--root", root, *flags]) == 0
    assert sorted(os.listdir(root)) == sorted(rundir.run_name(e, "ppo", 0) for e in ids[:2])
    for e in ids[:2]:
        assert json.load(open(os.path.join(root, rundir.run_name(e, "ppo", 0), "config.json")))["env"] == e
    old = os.path.join(root, rundir.run_name(ids[0], "ppo", 0, name=rundir.legacy_file_name))
    os.rename(os.path.join(root, rundir.run_name(ids[0], "ppo", 0)), old)      # as an earlier version named it
    assert sweep.run_dir(root, (ids[0], "ppo", 0)) == old
    assert sweep.run_dir(root, (ids[2], "ppo", 0)) == os.path.join(root, rundir.run_name(ids[2], "ppo", 0))
    shutil.rmtree(os.path.join(root, rundir.run_name(ids[1], "ppo", 0)))
    capsys.readouterr()
    lines = dry_run(capsys, "--envs", *ids[:2], "--algos", "ppo", "--seeds", "0", "--root", root, *flags)
    assert lines[0].startswith(f"[0] skip {old}: finished") and " new: " in lines[1]


def test_the_sweeps_file_operations_and_an_early_ctrl_c_are_messages(tmp_path, capsys, monkeypatch):
    """A --root that cannot be made (under a file, a dangling symlink), a file where a run
    directory goes, a read-only root whose runs are finished, a Ctrl-C while the settings
    are checked, and a console pipe closed (`--dry-run | head -1`): each a message or a
    quiet exit, never a traceback."""
    import builtins
    import errno
    (tmp_path / "afile").write_text("")
    os.symlink(tmp_path / "nowhere", tmp_path / "dangling")
    base = ["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0"]
    flags = ["--", "--total-steps", "512", "--n", "256", "--minibatches", "1", "--epochs", "1", "--hidden", "4"]
    for root, message in ((tmp_path / "afile" / "sub", f"cannot create --root {tmp_path / 'afile' / 'sub'}: Not a directory"),
                          (tmp_path / "dangling", "is a symlink to a missing directory")):
        with pytest.raises(SystemExit):
            sweep.main([*base, "--root", str(root), *flags])
        assert message in capsys.readouterr().err
    root = tmp_path / "r"
    root.mkdir()
    (root / "Pendulum-v1__ppo__0").write_text("")          # a file where the run directory goes
    assert sweep.main([*base, "--root", str(root), *flags]) == 1
    assert "skip" in (said := capsys.readouterr().out) and "cannot write there (File exists)" in said
    os.remove(root / "Pendulum-v1__ppo__0")
    assert sweep.main([*base, "--root", str(root), *flags]) == 0
    real_open = builtins.open

    def read_only(path, *args, **kwargs):
        if str(path).endswith("sweep.lock"):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, *args, **kwargs)
    monkeypatch.setattr(builtins, "open", read_only)
    capsys.readouterr()
    assert sweep.main([*base, "--root", str(root), *flags]) == 0
    assert "skip " in (said := capsys.readouterr().out) and "finished at 512 steps" in said
    monkeypatch.undo()
    monkeypatch.setattr(sweep, "make_env", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(SystemExit, match="sweep: aborted; no run was started"):
        sweep.run([*base, "--root", str(tmp_path / "k"), *flags])
    proc = subprocess.Popen([*tool("sweep"), "--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0-3000", "--root",
                             str(tmp_path / "bx"), "--dry-run"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=repo_env(), text=True)
    assert proc.stdout.readline().startswith("3001 runs")
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 0 and "Traceback" not in err, err


def test_one_setting_under_a_root_for_sweep_and_plot_alike(tmp_path, capsys, monkeypatch):
    """{"g": 9} and {"g": 9.0} are one setting for the sweep and for plot alike (numbers
    compared as numbers). A sweep checks the root's settings again as it starts each run,
    so that a second sweep with other flags, started beside it on the same root, never
    mixes settings there: a run of the other setting that appeared since is refused."""
    from geppo_lab.tests.helpers import write_run
    root = str(tmp_path / "kw")
    for seed, g in ((0, 9), (1, 9.0)):
        d = write_run(root, "Pendulum-v1", "ppo", seed, [1.0, 2.0])
        cfg = json.load(open(os.path.join(d, "config.json")))
        json.dump({**cfg, "env_kwargs": {"g": g}}, open(os.path.join(d, "config.json"), "w"))
    s = tables.summarise(root)
    assert [r["seed"] for r in s["groups"]["Pendulum-v1", "ppo"]["runs"]] == [0, 1]
    assert sweep.other_setting(os.path.join(root, "Pendulum-v1__ppo__0"), {"env_kwargs": {"g": 9.0}}) is None
    assert sweep.other_setting(os.path.join(root, "Pendulum-v1__ppo__0"), {"env_kwargs": {"g": 9.5}})
    flags = ["--total-steps", "512", "--n", "256", "--minibatches", "1", "--epochs", "1", "--hidden", "4"]
    first = str(tmp_path / "a")
    assert sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "1", "--root", first, "--",
                       *flags, "--gamma", "0.9"]) == 0
    race = str(tmp_path / "race")
    real, calls = sweep.root_conflict, []

    def beside(*args):            # the other sweep starts its seed 1 just after this one's check of the root
        calls.append(args)
        if len(calls) == 1:
            shutil.copytree(os.path.join(first, "Pendulum-v1__ppo__1"), os.path.join(race, "Pendulum-v1__ppo__1"))
            return None
        return real(*args)
    monkeypatch.setattr(sweep, "root_conflict", beside)
    capsys.readouterr()
    assert sweep.main(["--envs", "Pendulum-v1", "--algos", "ppo", "--seeds", "0", "1", "--root", race, "--",
                       *flags, "--gamma", "0.99"]) == 1
    said = capsys.readouterr().out
    assert "was started with --gamma 0.9, and the flags after -- make it 0.99" in said and " start " not in said
    assert not os.path.exists(os.path.join(race, "Pendulum-v1__ppo__0", "config.json"))


SBATCH = os.path.join(HERE, "docs", "sweep.sbatch")


def test_the_slurm_script_runs_its_array_tasks_run_and_sizes_each_env_s_array(tmp_path):
    """docs/sweep.sbatch as Slurm runs it (SLURM_ARRAY_TASK_ID set): task 1 of a two-run queue
    makes run 1 of the sweep's queue, exactly that one, with the given Python. On a login node
    (no task id) it submits one array per env, sized by the dry run and timed by the env's
    speed: sbatch, here a stand-in that records its arguments."""
    variables = dict(PYTHON=sys.executable, ENVS="Pendulum-v1", ALGOS="geppo ppo", SEEDS="0", ROOT=str(tmp_path / "root"),
                     FLAGS="--total-steps 512 --n 256 --minibatches 8 --epochs 1")
    done = subprocess.run(["bash", SBATCH], cwd=HERE, env=repo_env(**variables, SLURM_ARRAY_TASK_ID="1"),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert os.listdir(tmp_path / "root") == ["Pendulum-v1__ppo__0"]
    assert {"config.json", "progress.csv", "checkpoint.npz"} <= set(os.listdir(tmp_path / "root" / "Pendulum-v1__ppo__0"))
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text(f'#!/bin/sh\necho "$@" >> {tmp_path / "submitted"}\n')
    (bin_dir / "sbatch").chmod(0o755)
    env = repo_env(**{**variables, "ENVS": "Pendulum-v1 Humanoid-v5"})
    env["PATH"] = f"{bin_dir}{os.pathsep}{env['PATH']}"
    done = subprocess.run(["bash", "docs/sweep.sbatch"], cwd=HERE, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "submitted").read_text().splitlines() == [
        "--array=0-1 --time=60 --export=ALL,ENVS=Pendulum-v1 docs/sweep.sbatch",
        "--array=0-1 --time=42 --export=ALL,ENVS=Humanoid-v5 docs/sweep.sbatch"]
