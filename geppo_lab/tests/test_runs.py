"""runs.py: the run as the loop sees it: exact resumes (of a run stopped anywhere,
of an env whose position cannot be saved), interrupts, evaluations when due, a
config.json edited since the checkpoint, the console's summary and the report."""
import csv
import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from geppo_lab import cli
import geppo
import nets
from geppo_lab import rundir
from geppo_lab import runs
import vtrace

from geppo_lab.tests.helpers import HERE, record, SMOKE, run, read_log, load, wait_for, files_of


@pytest.mark.parametrize("env", ["Hopper-v4", "Ant-v4", "Pendulum-v1", "Hopper-v5"])  # Ant: xpos; Pendulum: state; v5: current ids
def test_resumed_run_equals_uninterrupted_run(tmp_path, env):
    whole = run(tmp_path, "whole", "--total-steps", "2048", "--env", env)
    part = run(tmp_path, "part", "--total-steps", "1024", "--env", env)
    cli.main(["--resume", part, "--total-steps", "2048"])
    cfg = json.load(open(os.path.join(part, "config.json")))
    assert cfg["total_steps"] == 2048 and cfg["resumes"] == [{"steps": 1024, "versions": rundir.package_versions(),
                                                                "blas": rundir.blas_kernels(),
                                                                "blas_threads": rundir.blas_threads(),
                                                                "code": cfg["resumes"][0]["code"]}]
    assert set(cfg["resumes"][0]["code"]) == {"commit", "modified"}
    assert read_log(part) == read_log(whole)
    cw, cp = load(whole), load(part)
    for key in ("theta", "phi", "adam_m", "adam_v", "adam_t", "obs_stats_var", "G_stats_var", "lr", "rng", "buf_a", "env_sim", "ep_ret", "ep_G"):
        assert np.array_equal(cw[key], cp[key]), key


@pytest.mark.parametrize("algo", ["geppo", "ppo"])
def test_a_run_that_resets_every_batch_resumes_exactly(tmp_path, algo):
    """--reset-every-batch: the checkpoint holds the env just reset for the next batch, so a
    resume continues bit for bit, and config.json keeps the setting."""
    flags = ("--reset-every-batch", "--algo", algo, "--n", "256")
    whole = run(tmp_path, "whole", "--total-steps", "2048", *flags)
    part = run(tmp_path, "part", "--total-steps", "1024", *flags)
    cli.main(["--resume", part, "--total-steps", "2048"])
    assert json.load(open(os.path.join(part, "config.json")))["reset_every_batch"] is True
    assert read_log(part) == read_log(whole)
    cw, cp = load(whole), load(part)
    for key in ("theta", "phi", "adam_m", "obs_stats_var", "G_stats_var", "rng", "buf_done", "env_sim", "ep_ret", "o"):
        assert np.array_equal(cw[key], cp[key]), key


def test_a_run_stopped_right_after_its_warm_up_resumes_exactly(tmp_path, monkeypatch):
    """The warm-up checkpoint (no batch in the buffer yet, update 0) is one a resume
    continues from, bit for bit."""
    whole = run(tmp_path, "whole", "--total-steps", "1024")
    real = rundir.open_log
    def open_log(*a):
        runs.Interrupt.requested = True                 # as a Ctrl-C during the warm-up batch
        return real(*a)
    monkeypatch.setattr(runs, "open_log", open_log)
    part = run(tmp_path, "part", "--total-steps", "1024")
    assert int(load(part)["steps"]) == 256 and int(load(part)["batches"]) == 0 and read_log(part) == []
    monkeypatch.undo()
    cli.main(["--resume", part])
    assert read_log(part) == read_log(whole)
    assert np.array_equal(load(part)["theta"], load(whole)["theta"])


def test_separate_network_sizes_resume_and_evaluate(tmp_path, capsys):
    """--hidden-pi and --hidden-v size the two networks apart (Appendix E's wide policy);
    config.json, the checkpoint, resume and evaluate all follow."""
    whole = run(tmp_path, "whole", "--total-steps", "1024", "--hidden-pi", "40", "30", "--hidden-v", "16")
    part = run(tmp_path, "part", "--total-steps", "768", "--hidden-pi", "40", "30", "--hidden-v", "16")
    cfg = json.load(open(os.path.join(part, "config.json")))
    assert (cfg["hidden_pi"], cfg["hidden_v"]) == ([40, 30], [16]) and "hidden" not in cfg
    c = load(part)
    assert c["theta"].size == 11 * 40 + 40 + 40 * 30 + 30 + 30 * 3 + 3 + 3 and c["phi"].size == 11 * 16 + 16 + 16 + 1
    cli.main(["--resume", part, "--total-steps", "1024"])
    assert read_log(part) == read_log(whole)
    assert np.array_equal(load(part)["theta"], load(whole)["theta"])
    cli.main(["--evaluate", part, "--episodes", "1"])
    assert "over 1 episode (mean action)" in capsys.readouterr().out


def test_a_run_from_before_hidden_pi_resumes(tmp_path, capsys):
    """config.json of the shipped runs has `hidden` (one size for both networks), and
    no env_kwargs or resume_exact (their env was made without kwargs and resumed exactly)."""
    whole = run(tmp_path, "whole", "--total-steps", "1024")
    part = run(tmp_path, "part", "--total-steps", "768")
    path = os.path.join(part, "config.json")
    cfg = json.load(open(path))
    cfg["hidden"] = cfg.pop("hidden_pi")
    for key in ("hidden_v", "env_kwargs", "resume_exact"):
        del cfg[key]
    json.dump(cfg, open(path, "w"))
    cli.main(["--resume", part, "--total-steps", "1024"])
    assert read_log(part) == read_log(whole)
    cli.main(["--evaluate", part, "--episodes", "1"])
    assert "over 1 episode (mean action)" in capsys.readouterr().out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_checkpoints_and_flushes(tmp_path, sig):
    out = str(tmp_path / "int")
    proc = subprocess.Popen([sys.executable, "geppo.py", *SMOKE, "--total-steps", "10000000", "--out", out],
                            cwd=HERE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    log = os.path.join(out, "progress.csv")
    wait_for(proc, lambda: os.path.exists(log) and len(open(log).readlines()) >= 3, 120, "log two updates")
    proc.send_signal(sig)
    stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, stdout                    # stopped, not finished
    assert "--resume" in stdout
    assert int(load(out)["update"]) == len(read_log(out))   # the checkpoint and the log agree


def test_second_ctrl_c_aborts_at_once_and_leaves_the_last_checkpoint(tmp_path):
    """Ctrl-C twice during a long update: no waiting for it to end, and the
    checkpoint on disk is the whole one from before (here the warm-up's)."""
    out = str(tmp_path / "abort")
    proc = subprocess.Popen([sys.executable, "geppo.py", *SMOKE, "--epochs", "3000", "--total-steps", "10000000",
                             "--out", out], cwd=HERE,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for(proc, lambda: os.path.exists(os.path.join(out, "progress.csv")), 120, "finish its warm-up")
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)                          # inside the first update, which takes seconds
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)                          # the second: abort now
    stdout, _ = proc.communicate(timeout=60)
    said = [line for line in stdout.splitlines() if line.startswith("aborted; continue with: ")]
    assert proc.returncode == 1 and len(said) == 1 and shlex.split(said[0])[-2:] == ["--resume", out], stdout
    assert "saving a checkpoint" in stdout                   # the first Ctrl-C was heard
    c = load(out)
    assert int(c["update"]) == 0 and int(c["steps"]) == 256 and read_log(out) == []



@pytest.mark.parametrize("signals", [(signal.SIGTERM, signal.SIGINT), (signal.SIGTERM, signal.SIGTERM),
                                     (signal.SIGINT, signal.SIGTERM)])
def test_a_sigterm_never_counts_as_a_second_ctrl_c(tmp_path, signals):
    """A SIGTERM and a Ctrl-C together (a scheduler signals the run and its sweep, which
    forwards a Ctrl-C), or SIGTERM twice, are one request: the update ends, a checkpoint
    is saved, exit 130; only a second Ctrl-C aborts."""
    out = str(tmp_path / "term")
    proc = subprocess.Popen([sys.executable, "geppo.py", *SMOKE, "--epochs", "300", "--total-steps", "10000000",
                             "--out", out], cwd=HERE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for(proc, lambda: os.path.exists(os.path.join(out, "progress.csv")), 120, "finish its warm-up")
    time.sleep(0.3)
    for sig in signals:                                      # inside the first update
        proc.send_signal(sig)
        time.sleep(0.2)
    stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "aborted" not in stdout, stdout
    assert int(load(out)["update"]) == len(read_log(out)) >= 1


def test_a_resume_says_what_of_the_session_differs_and_checks_the_time_limit(tmp_path, capsys):
    """config.json records the OpenBLAS thread count beside the kernel; a resume under
    other package versions, kernel, threads or code says so on the console and in its
    resumes entry (differs). A resume or an evaluation on an env whose time limit
    changed since is refused, naming both limits."""
    import gymnasium as gym
    out = run(tmp_path, "s", "--total-steps", "768")
    cfg_path = os.path.join(out, "config.json")
    cfg = json.load(open(cfg_path))
    assert cfg["blas_threads"] == rundir.blas_threads() and all(v == 1 for v in cfg["blas_threads"].values())
    json.dump({**cfg, "versions": {**cfg["versions"], "numpy": "1.26.4"}, "blas_threads": {**cfg["blas_threads"], "numpy": 2}},
              open(cfg_path, "w"))
    capsys.readouterr()
    cli.main(["--resume", out, "--total-steps", "1024"])
    said = capsys.readouterr().out
    assert f"versions numpy 1.26.4 -> {np.__version__}" in said and "blas_threads numpy 2 -> 1" in said
    assert "not bit-for-bit the uninterrupted run" in said
    assert json.load(open(cfg_path))["resumes"][-1]["differs"] == [f"versions numpy 1.26.4 -> {np.__version__}",
                                                                  "blas_threads numpy 2 -> 1"]
    cli.main(["--resume", out, "--total-steps", "1280"])          # the same session as the last: nothing differs
    assert "differs" not in json.load(open(cfg_path))["resumes"][-1]
    fresh = run(tmp_path, "fresh", "--total-steps", "512")          # a new process resumes: scipy not yet loaded
    proc = subprocess.run([sys.executable, "geppo.py", "--resume", fresh, "--total-steps", "768"], cwd=HERE,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "not bit-for-bit" not in proc.stdout, proc.stdout + proc.stderr
    entry = "gymnasium.envs.classic_control.pendulum:PendulumEnv"
    gym.register(id="R5PendTL-v0", entry_point=entry, max_episode_steps=200)
    try:
        tl = run(tmp_path, "tl", "--env", "R5PendTL-v0", "--total-steps", "512")
        assert int(load(tl)["time_limit"]) == 200
        gym.registry.pop("R5PendTL-v0")
        gym.register(id="R5PendTL-v0", entry_point=entry, max_episode_steps=50)
        for argv in (["--resume", tl, "--total-steps", "1024"], ["--evaluate", tl, "--episodes", "1"]):
            with pytest.raises(SystemExit, match="R5PendTL-v0 has a time limit of 50 steps, and the run in .* was "
                                                 "made with a time limit of 200 steps"):
                cli.main(argv)
    finally:
        gym.registry.pop("R5PendTL-v0", None)


def test_a_slow_batch_says_how_far_it_got(tmp_path, monkeypatch, capsys):
    """A batch during which the console stays silent for runs.SILENCE seconds (a slow
    env, the warm-up too) prints a line of how far it got and how long a step takes."""
    monkeypatch.setattr(runs, "SILENCE", 0.0)             # every step is slow enough
    run(tmp_path, "slow", "--total-steps", "512")
    said = capsys.readouterr().out
    assert "collecting: step 2 of this batch's 256 (environment step 2), " in said          # the warm-up
    assert "collecting: step 256 of this batch's 256 (environment step 512), " in said and " s a step" in said

def test_a_checkpoint_is_never_written_with_a_non_finite_value(tmp_path, monkeypatch):
    """The check before every checkpoint covers all it holds, here the learning rate."""
    out = run(tmp_path, "ok", "--total-steps", "768")
    before = files_of(out)["checkpoint.npz"]
    monkeypatch.setattr(geppo, "adapt_lr", lambda *a: math.nan)
    with pytest.raises(FloatingPointError, match="step 1024: the checkpoint: the policy learning rate became "
                                                 "non-finite, as numbers too large overflow \\(lower --lr-actor"):
        cli.main(["--resume", out, "--total-steps", "1024"])
    assert files_of(out)["checkpoint.npz"] == before


def test_a_signal_in_the_last_update_leaves_a_finished_run(tmp_path, monkeypatch, capsys):
    """A stop asked for during the last update: the run is finished, not stopped
    (exit status 0, no 'continue with --resume'); asked for earlier, it is stopped."""
    real = nets.stats_update
    for total, stopped in ((1280, False), (2048, True)):
        def stats_update(st, x, total=total):            # step 6, during update 4 (step 1280)
            real(st, x)
            if runs.Interrupt.requested is False and st["mean"].ndim and st["count"] >= 1280:
                runs.Interrupt.requested = True
        monkeypatch.setattr(nets, "stats_update", stats_update)
        out = run(tmp_path, f"t{total}", "--total-steps", str(total))
        printed = capsys.readouterr().out
        assert runs.Interrupt.stopped_early is stopped and ("continue with" in printed) is stopped
        assert int(load(out)["steps"]) == 1280


def test_the_console_says_how_a_run_went_and_what_to_type_next(tmp_path, count_env, capsys, monkeypatch):
    """A batch in which no episode ended says so in words; an evaluation (--eval-every)
    is on the console line of its update; the run ends with the steps reached of those
    asked (--total-steps rounded down to whole batches of n), the wall time, the last
    return and evaluation, the run directory, and the commands to evaluate and film the
    agent, which run as pasted. A resume says where it goes on from, and its summary
    names the MUJOCO_GL a MuJoCo video needs without a display."""
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL"):
        monkeypatch.delenv(name, raising=False)
    out = run(tmp_path, "own", "--env", count_env, "--env-kwargs", '{"length": 600}', "--total-steps", "1000",
              "--eval-every", "512", "--episodes", "1")
    lines = capsys.readouterr().out.splitlines()
    steps = {int(line.split("|")[0].split()[1].replace(",", "")): line for line in lines if line.startswith("steps ")}
    assert steps[512].startswith("steps       512 | return no episode ended | eval     600.0 | tv ")   # ends at 600
    assert steps[768].startswith("steps       768 | return     600.0 | tv ")
    geppo_py = runs.below_cwd(os.path.join(HERE, "geppo.py"))
    end = lines[lines.index(steps[768]) + 1:]
    assert re.fullmatch(r"finished: 768 of the 1,000 steps asked \(--total-steps is rounded down to whole batches of "
                        r"n = 256\) in \d+ s", end[0]), end[0]
    assert end[1:] == ["  last return    600.0 at step 768; last evaluation 600.0 at step 512 (mean action)",
                       f"  run directory  {out}",
                       f"  evaluate it    {shlex.join([runs.python_command(), geppo_py, '--evaluate', out, '--episodes', '10'])}",
                       "  watch it       " + shlex.join([runs.python_command(), geppo_py, "--evaluate", out, "--episodes",
                                                         "1", "--video", os.path.join(out, "agent.gif")])]
    proc = subprocess.run(shlex.split(end[3].split(maxsplit=2)[2]), capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(tmp_path)})        # CountEnv's module, for a new process
    assert proc.returncode == 0 and "return 600.0 +- 0.0 over 10 episodes" in proc.stdout, proc.stderr

    part = run(tmp_path, "part", "--total-steps", "768")                          # Hopper: a MuJoCo video
    capsys.readouterr()
    cli.main(["--resume", part, "--total-steps", "1024"])
    lines = capsys.readouterr().out.splitlines()
    assert f"resuming {part} from step 768 (update 2) to 1,024 steps" in lines
    assert re.fullmatch(r"finished: 1,024 steps in \d+ s \(\d+ s of it in this session\)", lines[-5]), lines[-5]
    assert lines[-1].startswith(f"  watch it       MUJOCO_GL=egl {runs.python_command()} ")
    cli.main(["--resume", part, "--total-steps", "1024"])                         # nothing left to do: no "resuming"
    assert capsys.readouterr().out.splitlines() == [f"{part} has finished: 1,024 of 1,024 steps; raise --total-steps "
                                                    "to go on"]


def test_the_python_a_command_names_is_the_one_the_user_ran(tmp_path, monkeypatch):
    """The summary's commands start with the interpreter of this run as the user can
    paste it: `python` when PATH finds this one (an activated venv), the venv's path
    relative to the working directory when it lies below it, else its absolute path;
    never the system Python a venv's python links to."""
    venv = tmp_path / ".venv" / "bin"
    venv.mkdir(parents=True)
    (venv / "python").symlink_to(sys.executable)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "executable", str(venv / "python"))
    monkeypatch.setenv("PATH", os.path.dirname(os.path.realpath(sys.executable)))
    assert runs.python_command() == ".venv/bin/python"                           # not activated
    monkeypatch.setenv("PATH", f"{venv}{os.pathsep}{os.environ['PATH']}")
    assert runs.python_command() == "python"                                     # activated
    monkeypatch.chdir(HERE)
    monkeypatch.setenv("PATH", "")
    assert runs.python_command() == str(venv / "python")                         # elsewhere: absolute
    assert runs.geppo_command("--evaluate", "my runs/x") == f"{venv / 'python'} geppo.py --evaluate 'my runs/x'"


def test_report_when_no_episode_has_finished(tmp_path):
    out = run(tmp_path, "r", "--total-steps", "768")
    log = os.path.join(out, "progress.csv")
    rows = list(csv.DictReader(open(log)))
    with open(log, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows({**r, "return_mean": ""} for r in rows)
    assert cli.main(["--report", out])[-1] == "return    no episode has finished yet"


def test_report_summarises_a_run_and_audits_each_bound_in_one_unit(tmp_path, capsys):
    """--report's four audit lines, one per bound, each its column against the scheme's own
    target: median, max (the ESS's min) and the share beyond, the first M - 1 updates (the
    buffer filling) apart; the ESS in samples and as a multiple of N = B n."""
    out = run(tmp_path, "rep", "--total-steps", "2048")
    lines = cli.main(["--report", out])
    rows = read_log(out)
    col = lambda c, part: np.array([float(r[c]) for r in rows])[slice(3, None) if part else slice(0, 3)]
    tv, fill = col("tv", True), col("tv", False)            # M = 4: updates 1-3 fill the buffer
    assert lines[2].startswith("TV step   tv (eq. (27)) in the band [beta eps/2, eps/2] = [0.0250, 0.0500] (Figure 5): "
                               f"median {np.median(tv):.4f}, max {tv.max():.4f}; inside "
                               f"{100 * np.mean((tv >= 0.025) & (tv <= 0.05)):.1f} %, above "
                               f"{100 * np.mean(tv > 0.05):.1f} %, below {100 * np.mean(tv < 0.025):.1f} % "
                               f"of {len(rows) - 3} updates; filling buffer (updates 1-3, fewer than M = 4 batches): "
                               f"median {np.median(fill):.4f}, max {fill.max():.4f}; inside ")
    tv_sum = col("tv_sum_B", True)
    assert lines[3] == ("TV last B tv_sum_B, the sum of the last B = 2 TV steps, against eq. (37)'s B eps/2 = 0.1000 "
                        f"(PPO's eps_PPO/2: the same): median {np.median(tv_sum):.4f}, max {tv_sum.max():.4f}; above "
                        f"{100 * np.mean(tv_sum > 0.1):.1f} % of 4 updates; filling buffer (updates 1-3, fewer than "
                        f"M = 4 batches): median {np.median(col('tv_sum_B', False)):.4f}, "
                        f"max {col('tv_sum_B', False).max():.4f}; above 0.0 %")
    pen = col("tv_penalty", True)
    assert lines[4].startswith("penalty   tv_penalty, E_{i~nu}[TV(pi, pi_{k-i})] (eq. (23)), against Lemma 4's "
                               f"eps_PPO/2 = 0.1000 (eqs. (29)-(31)): median {np.median(pen):.4f}, max {pen.max():.4f}; "
                               "above 0.0 % of 4 updates; filling buffer")
    ess = col("ess", True)
    assert ess.min() == pytest.approx(256 / 0.3) and np.all(col("ess", False) < 853)   # n / sum nu_i^2 = 3.33 n, full
    assert lines[5] == ("ESS       ess (eq. (36)) against N = B n = 2 x 256 = 512 samples (eq. (37) needs ESS >= N): "
                        "median 853 samples = 1.67 N, min 853 = 1.67 N; below N 0.0 % of 4 updates; filling buffer "
                        "(updates 1-3, fewer than M = 4 batches): median 502 samples = 0.98 N, min 256 = 0.50 N; "
                        "below N 66.7 %")
    assert lines[0].startswith(f"Hopper-v4 geppo seed 3: 2,048 of 2,048 steps, {len(rows)} updates")
    lr = [float(r["lr_actor"]) for r in rows]
    assert lines[6].startswith(f"lr        {lr[0]:.2e} -> ") and f"{lr[-1]:.2e} (at 0, 25" in lines[6]
    assert f"min {min(lr):.2e}, max {max(lr):.2e}" in lines[6] and lr[-1] != lr[0]
    returns = [float(r["return_mean"]) for r in rows if r["return_mean"]]
    assert lines[7] == f"return    {np.mean(returns):.1f} averaged over training, {np.mean(returns[-10:]):.1f} " \
                       "over the last 10 updates with finished episodes"
    assert "nu = [0.4, 0.3, 0.2, 0.1]" in capsys.readouterr().out and len(lines) == 8      # M_max does not bind: no note
    with open(os.path.join(out, "progress.csv")) as f:          # a run stopped before its first update
        header = f.readline()
    with open(os.path.join(out, "progress.csv"), "w") as f:
        f.write(header)
    with pytest.raises(SystemExit, match="has no updates yet"):
        cli.main(["--report", out])
    rows_text = open(os.path.join(run(tmp_path, "rep2", "--total-steps", "1024"), "progress.csv")).read()
    log = os.path.join(tmp_path, "rep2", "progress.csv")
    open(log, "w").write(rows_text + "1280,4,3")                # a crash cut the last line: the rest is reported
    assert cli.main(["--report", str(tmp_path / "rep2")])[0].startswith("Hopper-v4 geppo seed 3: 1,024 of 1,024 "
                                                                         "steps, 3 updates, ")
    open(log, "w").write(rows_text.replace("lr_actor", "lr", 1))
    with pytest.raises(SystemExit, match="has no column lr_actor: it is not a log geppo.py wrote"):
        cli.main(["--report", str(tmp_path / "rep2")])


def test_bound_audit_takes_the_schemes_own_targets():
    """eq. (37)'s target is the run's own B eps/2, beside PPO's eps_PPO/2 when they differ
    (Theorem 2 at B = 2: 0.1333); PPO's sum is over its last update (B = 1) against its eps/2,
    its N its n, and no update of it fills a buffer."""
    rows = [{"tv": f"{x:g}", "tv_sum_B": f"{2 * x:g}", "tv_penalty": f"{x:g}", "ess": "2048"}
            for x in (0.04, 0.06, 0.062, 0.064, 0.05)]
    theorem2 = {"algo": "geppo", "eps": 0.2 / 1.5, "eps_ppo": 0.2, "beta": 0.5, "M": 2, "B": 2, "n": 1024}
    band, tv_sum, penalty, ess = runs.bound_audit(theorem2, rows)
    assert band.startswith("TV step   tv (eq. (27)) in the band [beta eps/2, eps/2] = [0.0333, 0.0667] (Figure 5): "
                           "median 0.0610, max 0.0640; inside 100.0 %, above 0.0 %, below 0.0 % of 4 updates; "
                           "filling buffer (update 1, fewer than M = 2 batches): median 0.0400")
    assert tv_sum.startswith("TV last B tv_sum_B, the sum of the last B = 2 TV steps, against eq. (37)'s B eps/2 = "
                             "0.1333 (PPO's eps_PPO/2: 0.1000, above it in 75.0 %): median 0.1220, max 0.1280; "
                             "above 0.0 % of 4 updates")
    assert penalty.startswith("penalty   tv_penalty, E_{i~nu}[TV(pi, pi_{k-i})] (eq. (23)), against Lemma 4's "
                              "eps_PPO/2 = 0.1000 (eqs. (29)-(31)): median 0.0610, max 0.0640; above 0.0 % of 4")
    assert "N = B n = 2 x 1,024 = 2,048 samples" in ess and "median 2,048 samples = 1.00 N" in ess
    ppo = {"algo": "ppo", "eps": 0.2, "eps_ppo": 0.2, "beta": 0.5, "M": 1, "B": 2, "n": 2048}
    band, tv_sum, penalty, ess = runs.bound_audit(ppo, rows)
    assert "[0.0500, 0.1000]" in band and "inside 80.0 %, above 0.0 %, below 20.0 % of 5 updates" in band
    assert tv_sum.startswith("TV last B tv_sum_B, the sum of the last B = 1 TV step, against eq. (37)'s B eps/2 = "
                             "0.1000 (PPO's eps_PPO/2: the same): median 0.1200, max 0.1280; above 60.0 % of 5 updates")
    assert ess.endswith("against N = B n = 1 x 2,048 = 2,048 samples (eq. (37) needs ESS >= N): median 2,048 "
                        "samples = 1.00 N, min 2,048 = 1.00 N; below N 0.0 % of 5 updates")
    assert not any("filling" in line for line in (band, tv_sum, penalty, ess))


@pytest.mark.parametrize("name, updates, ess", [("Hopper-v4__geppo__0", 975, "1.67 N"), ("Hopper-v4__ppo__0", 487, "1.00 N"),
                                                ("Ant-v5__geppo__0", 975, "1.67 N"), ("Ant-v5__ppo-adapt__0", 487, "1.00 N")])
def test_report_audits_the_shipped_runs_of_earlier_column_names(name, updates, ess):
    """The shipped logs name tv_sum_B tv_per_N (an earlier version's name): their report
    still audits every bound."""
    d = os.path.join(HERE, "results", "runs", name)
    assert "tv_per_N," in open(os.path.join(d, "progress.csv")).readline()
    lines = cli.main(["--report", d])
    audit = [line for line in lines if line.split()[0] in ("TV", "penalty", "ESS")]
    assert len(audit) == 4 and not any("not logged" in line for line in audit)
    full = updates - (3 if "geppo" in name else 0)
    assert all(f"of {full} updates" in line for line in audit) and f"median {ess}" not in audit[3]
    assert f"samples = {ess}, min" in audit[3]


@pytest.mark.parametrize("key, value", [("gamma", 0.99), ("seed", 7), ("lr_actor", 1e-3), ("dtype", "float64"),
                                        ("env_kwargs", {"ctrl_cost_weight": 0.01}), ("epochs", 3), ("eps", 0.05),
                                        ("nu", [0.7, 0.1, 0.1, 0.1]), ("algo", "ppo")])
def test_a_resume_refuses_a_config_edited_after_the_checkpoint(tmp_path, key, value):
    """The checkpoint carries the settings it was made under; config.json edited since
    would describe a run that never happened, so a resume refuses it (naming the key),
    and accepts a new --total-steps."""
    out = run(tmp_path, "r", "--total-steps", "768")
    path = os.path.join(out, "config.json")
    good = json.load(open(path))
    json.dump({**good, key: value}, open(path, "w"))
    with pytest.raises(SystemExit, match=f"says {key} = .*but the run was made with"):
        cli.main(["--resume", out, "--total-steps", "1024"])
    json.dump(good, open(path, "w"))
    cli.main(["--resume", out, "--total-steps", "1024"])
    assert json.load(open(path))["total_steps"] == 1024


def test_a_run_writes_only_into_the_directory_it_locked(tmp_path, monkeypatch):
    """Run A's directory is renamed while it runs and run B takes the old name: A's
    later checkpoints and log go into its own (renamed) directory, never into B's."""
    a, moved = str(tmp_path / "a"), str(tmp_path / "a_moved")
    real = runs.Run.checkpoint

    def checkpoint(self, S):
        if S.steps == 512 and not os.path.exists(moved):
            os.rename(a, moved)
            os.makedirs(a)                                     # B's directory, under A's old name
            open(os.path.join(a, "b.txt"), "w").write("B")
        return real(self, S)
    monkeypatch.setattr(runs.Run, "checkpoint", checkpoint)
    run(tmp_path, "a", "--total-steps", "1280", "--checkpoint-every", "256")
    assert os.listdir(a) == ["b.txt"]
    assert int(load(moved)["steps"]) == 1280 and len(read_log(moved)) == 4


def test_an_inexact_resume_cuts_the_episode_as_a_truncation(tmp_path, count_env, monkeypatch):
    """The episode a resume of an unsaveable env cuts ends like a time limit (V-trace
    bootstraps it from the stored next observation), not like a termination."""
    out = run(tmp_path, "cut", "--env", count_env, "--total-steps", "768")
    calls = record(monkeypatch, vtrace, "vtrace")
    cli.main(["--resume", out, "--total-steps", "1024"])
    v = calls[0]["in"]
    cut = 2 * 256 - 1                                          # the last step before the resume, in the buffer
    assert v["ends"][cut] and not v["terminated"][cut] and not v["terminated"].any()


def test_an_evaluation_is_due_whenever_a_multiple_of_eval_every_is_crossed(tmp_path):
    out = run(tmp_path, "ev", "--total-steps", "2048", "--eval-every", "300", "--episodes", "1")
    rows = read_log(out)
    due = [int(r["steps"]) for r in rows if r["eval_return"] != ""]
    assert due == [s for s in range(512, 2049, 256) if s // 300 > (s - 256) // 300] == [512, 768, 1024, 1280, 1536,
                                                                                          2048]


def test_ppo_resumes_an_env_whose_position_cannot_be_saved(tmp_path, count_env):
    """M = 1 keeps no batch across updates: the inexact resume has no stored step to cut."""
    out = run(tmp_path, "ppo", "--env", count_env, "--algo", "ppo", "--n", "256", "--total-steps", "512")
    cli.main(["--resume", out, "--total-steps", "768"])
    assert int(load(out)["steps"]) == 768 and json.load(open(os.path.join(out, "config.json")))["inexact_resumes"]


def test_a_resumed_log_goes_on_with_the_runs_wall_time(tmp_path):
    """progress.csv's time is seconds of training so far, the run's and not the session's:
    a resume starts from the checkpoint's wall time (here set to 5,000 s)."""
    out = run(tmp_path, "t", "--total-steps", "768")
    path = os.path.join(out, "checkpoint.npz")
    np.savez(path[:-4], **{**dict(np.load(path)), "wall": np.float64(5000.0)})
    cli.main(["--resume", out, "--total-steps", "1024"])
    times = [float(r["time"]) for r in read_log(out, drop_time=False)]
    assert times[1] < 5000 <= times[2] < 5600                 # the row logged after the resume


def test_every_command_a_message_prints_is_quoted(tmp_path, count_env, monkeypatch):
    """The 'continue with' of an env failure, of a second Ctrl-C and of a full disk is
    geppo_command's, as the summary's is: quoted (a run directory with a space), naming
    this Python, so that it runs as pasted."""
    base = tmp_path / "sp ace"
    out = str(base / "env")
    with pytest.raises(SystemExit) as e:
        cli.main(SMOKE + ["--env", count_env, "--env-kwargs", '{"fail_at": 600}', "--total-steps", "1024", "--out", out])
    resume = runs.geppo_command("--resume", out)
    assert shlex.split(resume)[-2:] == ["--resume", out] and str(e.value.code).endswith(f"continue with {resume}")
    for name, fail in (("abort", KeyboardInterrupt()), ("full", OSError(28, "No space left on device"))):
        out = str(base / name)
        monkeypatch.setattr(geppo, "update", lambda *a, fail=fail: (_ for _ in ()).throw(fail))
        with pytest.raises(SystemExit) as e:
            cli.run(SMOKE + ["--total-steps", "1024", "--out", out])
        monkeypatch.undo()
        assert str(e.value.code).endswith(f"continue with: {runs.geppo_command('--resume', out)}" if name == "abort"
                                          else f"continue with {runs.geppo_command('--resume', out)}"), name


EVIL = '''
import os
open(os.environ["EVIL_MARK"], "a").write("imported\\n")
print("the module was imported", flush=True)
'''


def test_a_resume_checks_the_run_before_it_imports_the_envs_module_and_names_it(tmp_path, monkeypatch, capsys):
    """config.json's env module:EnvId imports module: a resume of someone else's run
    directory checks all it can (here: an env that differs from the checkpoint's) before
    any import, as --evaluate does and --report never imports; a run that passes says
    which module it imports before importing it."""
    from geppo_lab.tests.helpers import ENV_IDS, HOSTILE_RUN
    module, mark = f"evilmod{next(ENV_IDS)}", tmp_path / "mark"
    (tmp_path / f"{module}.py").write_text(EVIL)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("EVIL_MARK", str(mark))
    out = str(tmp_path / "p")
    cli.main(["--env", "Pendulum-v1", *HOSTILE_RUN, "--total-steps", "768", "--out", out])
    path = os.path.join(out, "config.json")
    json.dump({**json.load(open(path)), "env": f"{module}:Pendulum-v1"}, open(path, "w"))
    for argv in (["--resume", out, "--total-steps", "1024"], ["--evaluate", out]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert not mark.exists(), argv
        assert f"{path} says env = \"{module}:Pendulum-v1\", but the run was made with \"Pendulum-v1\"" in \
            str(e.value.code), argv
    cli.main(["--report", out])
    assert not mark.exists()
    own = str(tmp_path / "own")
    try:
        cli.main(["--env", f"{module}:Pendulum-v1", *HOSTILE_RUN, "--total-steps", "768", "--out", own])
        for argv in (["--resume", own, "--total-steps", "1024"], ["--evaluate", own, "--episodes", "1"]):
            sys.modules.pop(module)                                  # as in a new process
            capsys.readouterr()
            cli.main(argv)
            printed = capsys.readouterr().out
            note = f"note: {own}/config.json names the env {module}:Pendulum-v1: making it imports the Python " \
                   f"module {module} ({tmp_path / module}.py), which runs its code"
            assert printed.index(note) < printed.index("the module was imported"), argv
    finally:
        sys.modules.pop(module, None)


def test_a_run_whose_M_max_cap_binds_says_so_in_its_first_line_and_its_report(tmp_path, capsys):
    """weights.cap_note, when M_max cuts Theorem 5's optimum (B = 5 needs 13 ages, M_max is 10),
    in the run's first line beside nu and in --report after the weights; none when it does not
    bind (B = 2) or for PPO."""
    note = __import__("weights").cap_note("optimal-ess", 5, 10, 0.01)
    assert note.startswith("M_max 10 binds: Theorem 5's optimum has M = 13")
    out = str(tmp_path / "capped")
    cli.main(["--env", "Hopper-v4", "--B", "5", "--n", "64", "--minibatches", "2", "--epochs", "1",
              "--total-steps", "128", "--out", out])
    first = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("geppo on "))
    assert f"0.0727] ({note}), eps 0.04; logging to {out}" in first
    lines = cli.main(["--report", out])
    assert lines[2] == f"note      {note}" and lines[3].startswith("TV step   ")
    assert runs.run_cap_note({"algo": "geppo", "weights": "optimal-ess", "B": 2, "M_max": 10, "prune": 0.01}) is None
    assert runs.run_cap_note({"algo": "ppo", "weights": "optimal-ess", "B": 5, "M_max": 10, "prune": 0.01}) is None
    assert runs.run_cap_note({"algo": "geppo", "weights": "uniform-2b-1", "B": 5, "M_max": 10, "prune": 0.01}) is None
