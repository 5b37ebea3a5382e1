"""runs.py: the run directory and its lock, the checkpoint, the log, config.json,
exact resumes, interrupts, a full disk, damaged files, the console's summary and
the report."""
import csv
import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import cli
import geppo
import nets
import runs
import vtrace

from conftest import HERE, record, SMOKE, run, read_log, load, wait_for


def test_a_checkpoint_of_the_earlier_key_names_resumes_exactly(tmp_path):
    """Checkpoints written before 'k' became 'batches', 'buf_r' 'buf_rew' and 'ep' the
    pair ep_ret, ep_G, and before they carried their settings, resume as they did:
    the same log and state as the whole run."""
    whole = run(tmp_path, "whole", "--total-steps", "1536")
    part = run(tmp_path, "part", "--total-steps", "1024")
    c = dict(np.load(os.path.join(part, "checkpoint.npz")))
    c["k"], c["buf_r"] = c.pop("batches"), c.pop("buf_rew")
    c["ep"] = np.array([c.pop("ep_ret"), c.pop("ep_G")])
    del c["settings"]                                          # a key those checkpoints lack
    np.savez(os.path.join(part, "checkpoint.npz")[:-4], **c)
    cli.main(["--resume", part, "--total-steps", "1536"])
    assert read_log(part) == read_log(whole)
    a, b = load(whole), load(part)
    assert set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a if k != "wall")


def test_config_names_the_code_the_blas_kernel_and_a_portable_command(tmp_path, monkeypatch):
    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True, text=True)
    assert runs.code_version(str(tmp_path)) == {"commit": None, "modified": None}     # no checkout: said so
    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "notes.txt").write_text("n\n")
    git("add", "a.py", "notes.txt")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    head = git("rev-parse", "HEAD").stdout.strip()
    assert runs.code_version(str(tmp_path)) == {"commit": head, "modified": []}
    (tmp_path / "a.py").write_text("x = 2\n")
    (tmp_path / "notes.txt").write_text("m\n")          # not code: the run's numbers do not depend on it
    assert runs.code_version(str(tmp_path)) == {"commit": head, "modified": ["a.py"]}
    monkeypatch.chdir(tmp_path)
    assert runs.command_line([str(tmp_path / "geppo.py"), "--out", "my runs/x"]) == "python geppo.py --out 'my runs/x'"
    if sys.platform.startswith("linux") and any("openblas" in line.lower() for line in open("/proc/self/maps")):
        kernels = runs.blas_kernels()
        assert "numpy" in kernels and kernels["numpy"].strip(), kernels   # numpy's wheel ships OpenBLAS


@pytest.mark.parametrize("algo", geppo.ALGOS)
def test_smoke_run_writes_every_file(tmp_path, algo):
    out = run(tmp_path, algo, "--algo", algo, "--total-steps", "1536", "--eval-every", "512", "--episodes", "2")
    cfg = json.load(open(os.path.join(out, "config.json")))
    assert cfg["algo"] == algo and cfg["versions"]["numpy"] == np.__version__
    # the code's record (tested on a repository of its own above), not compared with now: a file may change meanwhile
    assert cfg["blas"] == runs.blas_kernels() and set(cfg["code"]) == {"commit", "modified"}
    assert cfg["command"].startswith("python ") and os.path.isabs(out) == os.path.isabs(cfg["out"])
    assert cfg["M"] == (4 if algo == "geppo" else 1) and np.isclose(cfg["eps"], 0.1 if algo == "geppo" else 0.2)
    assert cfg["nu"] == ([0.4, 0.3, 0.2, 0.1] if algo == "geppo" else [1.0])       # as Table 2 prints it
    rows = read_log(out, drop_time=False)
    assert list(rows[0]) == runs.columns(cfg["M"])
    assert [int(r["steps"]) for r in rows] == [512, 768, 1024, 1280, 1536]      # warm-up batch counted
    assert all(np.isfinite(float(r["tv"])) for r in rows)
    assert [r["eval_return"] != "" for r in rows] == [True, False, True, False, True]
    c = load(out)
    assert int(c["steps"]) == 1536 and int(c["update"]) == 5
    lr = [float(r["lr_actor"]) for r in rows]
    assert (len(set(lr)) == 1) == (algo == "ppo")          # only the adaptive variants move the lr
    tv, tv_per_N = (np.array([float(r[c]) for r in rows]) for c in ("tv", "tv_per_N"))
    B = 2 if algo == "geppo" else 1                        # eqs. (33), (35): the TV of the last B updates
    np.testing.assert_allclose(tv_per_N[1:], tv[1:] + (tv[:-1] if B == 2 else 0), rtol=1e-5)


@pytest.mark.parametrize("env", ["Hopper-v4", "Ant-v4", "Pendulum-v1", "Hopper-v5"])  # Ant: xpos; Pendulum: state; v5: current ids
def test_resumed_run_equals_uninterrupted_run(tmp_path, env):
    whole = run(tmp_path, "whole", "--total-steps", "2048", "--env", env)
    part = run(tmp_path, "part", "--total-steps", "1024", "--env", env)
    cli.main(["--resume", part, "--total-steps", "2048"])
    cfg = json.load(open(os.path.join(part, "config.json")))
    assert cfg["total_steps"] == 2048 and cfg["resumes"] == [{"steps": 1024, "versions": runs.package_versions(),
                                                                "blas": runs.blas_kernels(), "code": cfg["resumes"][0]["code"]}]
    assert set(cfg["resumes"][0]["code"]) == {"commit", "modified"}
    assert read_log(part) == read_log(whole)
    cw, cp = load(whole), load(part)
    for key in ("theta", "phi", "adam_m", "adam_v", "adam_t", "obs_var", "ret_var", "lr", "rng", "buf_a", "env_sim", "ep_ret", "ep_G"):
        assert np.array_equal(cw[key], cp[key]), key


def test_a_run_stopped_right_after_its_warm_up_resumes_exactly(tmp_path, monkeypatch):
    """The warm-up checkpoint (no batch in the buffer yet, update 0) is one a resume
    continues from, bit for bit."""
    whole = run(tmp_path, "whole", "--total-steps", "1024")
    real = runs.open_log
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
    assert proc.returncode == 1 and f"aborted; continue with: python geppo.py --resume {out}" in stdout, stdout
    assert "saving a checkpoint" in stdout                   # the first Ctrl-C was heard
    c = load(out)
    assert int(c["update"]) == 0 and int(c["steps"]) == 256 and read_log(out) == []


def test_a_resume_says_which_rows_it_drops_and_refuses_another_runs_log(tmp_path, capsys):
    """Rows logged after the checkpoint (here: an older checkpoint put back) are dropped,
    and said so; a progress.csv whose row at the checkpoint's update shows other steps or
    episodes than the checkpoint is another run's, and the resume stops naming both."""
    out, other = run(tmp_path, "r", "--total-steps", "768"), run(tmp_path, "o", "--total-steps", "1536", "--seed", "4")
    shutil.copy(os.path.join(out, "checkpoint.npz"), tmp_path / "old.npz")
    cli.main(["--resume", out, "--total-steps", "1536"])
    shutil.copy(tmp_path / "old.npz", os.path.join(out, "checkpoint.npz"))
    capsys.readouterr()
    cli.main(["--resume", out, "--total-steps", "1024"])
    assert "goes on from the checkpoint's update 2; the 3 rows logged after it are dropped" in capsys.readouterr().out
    assert [int(r["steps"]) for r in read_log(out)] == [512, 768, 1024]
    shutil.copy(os.path.join(other, "progress.csv"), os.path.join(out, "progress.csv"))
    with pytest.raises(SystemExit, match=r"progress.csv and the checkpoint are of different runs: at update 3 the log "
                                         r"has (episodes \d+ against \d+, )?tv 0.0\d+ against 0.0\d+ in the checkpoint"):
        cli.main(["--resume", out, "--total-steps", "1536"])
    shutil.copy(os.path.join(run(tmp_path, "o2", "--total-steps", "2048", "--n", "512"), "progress.csv"),
                os.path.join(out, "progress.csv"))                           # another n: other steps at update 3
    with pytest.raises(SystemExit, match=r"at update 3 the log has steps 2048 against 1024, "):
        cli.main(["--resume", out, "--total-steps", "1536"])


def files_of(out):
    """Every file of a run directory and its bytes, to show that a refusal changed nothing."""
    return {f: open(os.path.join(out, f), "rb").read() for f in sorted(os.listdir(out))}


def test_out_never_overwrites_a_directory_with_any_run_file(tmp_path, capsys):
    """--out refuses a directory that holds any of config.json, progress.csv and
    checkpoint.npz (a shipped result has the first two only), and a file; config.json
    alone is a run that stopped before its first checkpoint, which --out replaces
    (test_an_env_that_fails_in_training_names_the_step_and_how_to_go_on)."""
    out = run(tmp_path, "m", "--total-steps", "768")
    os.remove(os.path.join(out, "checkpoint.npz"))          # as a shipped result, or a deleted corrupt checkpoint
    saved = files_of(out)
    for keep in (("config.json", "progress.csv"), ("progress.csv",)):
        for f in os.listdir(out):
            os.remove(os.path.join(out, f))
        for f in keep:
            open(os.path.join(out, f), "wb").write(saved[f])
        before = files_of(out)
        with pytest.raises(SystemExit):
            cli.main(SMOKE + ["--out", out, "--total-steps", "4096"])
        assert f"holds {' and '.join(keep)} of another run" in capsys.readouterr().err
        assert files_of(out) == before
    for foreign in ({"name": "my app's settings"}, {**json.loads(saved["config.json"]), "resumes": [{"steps": 512}]}):
        for f in os.listdir(out):                            # not a run's, or a resumed run's: its checkpoint existed
            os.remove(os.path.join(out, f))
        open(os.path.join(out, "config.json"), "w").write(json.dumps(foreign))
        with pytest.raises(SystemExit):
            cli.main(SMOKE + ["--out", out, "--total-steps", "4096"])
        assert "holds config.json of another run" in capsys.readouterr().err
        assert json.load(open(os.path.join(out, "config.json"))) == foreign
    open(tmp_path / "afile", "w").write("x")
    with pytest.raises(SystemExit):
        cli.main(SMOKE + ["--out", str(tmp_path / "afile")])
    assert "is a file" in capsys.readouterr().err


def test_directories_that_cannot_be_written_are_messages(tmp_path, capsys, monkeypatch):
    """A resume of a read-only run directory, and an --out that cannot be made (a
    read-only parent), stop before anything is written, naming the directory. (As root,
    permissions do not stop writes, so the refusals are simulated.)"""
    out = run(tmp_path, "ro", "--total-steps", "768")
    before = files_of(out)
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    with pytest.raises(SystemExit):
        cli.main(["--resume", out, "--total-steps", "1024"])
    assert f"{out} is not writable" in capsys.readouterr().err and files_of(out) == before
    monkeypatch.undo()
    def makedirs(path, exist_ok=False):
        raise PermissionError(13, "Permission denied", path)
    monkeypatch.setattr(os, "makedirs", makedirs)
    with pytest.raises(SystemExit):
        cli.main(SMOKE + ["--out", str(tmp_path / "locked" / "run")])
    assert "cannot create --out" in capsys.readouterr().err and not os.path.exists(tmp_path / "locked")


def test_a_run_directory_has_one_owner(tmp_path, capsys):
    """While a process holds a run directory's lock, a second run, resume or new run
    with the same --out refuses and leaves the files as they were."""
    import fcntl
    out = run(tmp_path, "m", "--total-steps", "768")
    fd = os.open(out, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)            # as a training process holds it
    try:
        before = files_of(out)
        for argv in (["--resume", out, "--total-steps", "1024"], SMOKE + ["--out", out]):
            with pytest.raises(SystemExit):
                cli.main(argv)
            assert "is in use: another geppo.py process is writing to it" in capsys.readouterr().err
            assert files_of(out) == before
    finally:
        os.close(fd)
    cli.main(["--resume", out, "--total-steps", "1024"])      # released: it goes on, and so does the lock
    cli.main(["--resume", out, "--total-steps", "1280"])


def test_two_runs_started_together_on_one_directory(tmp_path):
    """Two processes with the same --out at the same moment: one trains, the other
    refuses (exit 2); what is left is one run's config, log and checkpoint."""
    out = str(tmp_path / "same")
    cmd = lambda seed: [sys.executable, os.path.join(HERE, "geppo.py"), *SMOKE[:-2], "--seed", str(seed),
                        "--total-steps", "1024", "--out", out]
    procs = [subprocess.Popen(cmd(s), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for s in (1, 2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    refused = next(err for rc, err in results if rc == 2)
    assert "is in use" in refused or "of another run" in refused or "holds a run already" in refused
    seed = json.load(open(os.path.join(out, "config.json")))["seed"]
    cli.main(["--resume", out, "--total-steps", "1280"])
    again = run(tmp_path, "again", "--seed", str(seed), "--total-steps", "1280")
    assert read_log(out) == read_log(again)                    # one run's files, whole


def test_a_checkpoint_is_never_written_with_a_non_finite_value(tmp_path, monkeypatch):
    """The check before every checkpoint covers all it holds, here the learning rate."""
    out = run(tmp_path, "ok", "--total-steps", "768")
    before = files_of(out)["checkpoint.npz"]
    monkeypatch.setattr(geppo, "adapt_lr", lambda *a: math.nan)
    with pytest.raises(FloatingPointError, match="step 1024: the checkpoint: the policy learning rate became "
                                                 "non-finite, as numbers too large overflow \\(lower --lr-actor"):
        cli.main(["--resume", out, "--total-steps", "1024"])
    assert files_of(out)["checkpoint.npz"] == before


def test_resume_refuses_a_log_that_lost_rows(tmp_path, capsys):
    """progress.csv must hold the rows of updates 1..u of a checkpoint at update u:
    a row cut mid-line, a missing row, garbage or a deleted log stop the resume with
    what is missing; rows logged after the checkpoint (a cut one too) are dropped."""
    whole = run(tmp_path, "whole", "--total-steps", "1536")
    part = run(tmp_path, "part", "--total-steps", "1280", "--checkpoint-every", "100000")
    log = os.path.join(part, "progress.csv")
    good = open(log).read()
    lines = good.splitlines(keepends=True)                     # header, updates 1..4; the checkpoint is at 4
    damaged = {"cut": "".join(lines[:-1]) + lines[-1][:20],
               "missing": "".join(lines[:3] + lines[4:]),
               "garbage": "".join(lines[:2]) + "\x00\xff garbage,,\n" + "".join(lines[3:]),
               "short": "".join(lines[:-1]),
               "inf": "".join(lines[:4]) + lines[4].replace(",4,", ",inf,", 1)}
    messages = {"cut": "line 5 is cut short", "missing": "logs update 4 where 3 belongs",
                "garbage": "is damaged", "short": "the rows of updates 4..4 are lost",
                "inf": "logs update inf where 4 belongs"}
    for name, text in damaged.items():
        open(log, "w").write(text)
        with pytest.raises(SystemExit, match=re.escape(messages[name])):
            cli.main(["--resume", part, "--total-steps", "1536"])
        assert open(log).read() == text, name                    # nothing rewritten, config.json neither
        assert "resumes" not in json.load(open(os.path.join(part, "config.json"))), name
        assert json.load(open(os.path.join(part, "config.json")))["total_steps"] == 1280, name
    os.remove(log)
    with pytest.raises(SystemExit, match="progress.csv is missing, but the checkpoint is at update 4"):
        cli.main(["--resume", part, "--total-steps", "1536"])
    open(log, "w").write(good + "1536,5,4,12")                  # a row after the checkpoint, cut by a crash
    cli.main(["--resume", part, "--total-steps", "1536"])
    assert read_log(part) == read_log(whole)


def test_damaged_run_files_are_messages_not_tracebacks(tmp_path, capsys):
    """config.json edited (a wrong type, a missing key, a value out of range, another
    env of the same shapes), a checkpoint that is an .npy file or holds NaN, --report
    without a log or with a damaged one: each stops with the file and what is wrong."""
    out = run(tmp_path, "d", "--total-steps", "768")
    cfg_path, ckpt_path = os.path.join(out, "config.json"), os.path.join(out, "checkpoint.npz")
    good_cfg, good_ckpt = open(cfg_path).read(), open(ckpt_path, "rb").read()
    edits = [({"gamma": 5.0}, "gamma must lie in (0, 1], got 5.0"), ({"n": "256"}, "n must be positive, got '256'"),
             ({"hidden_pi": [64, 0]}, "hidden_pi sizes must be positive"), ({"nu": [0.5]}, "nu or M"),
             ({"nu": [5.0, 5.0, 5.0, 5.0]}, "nu or M"),
             ({"algo": 3}, "'algo' is 3"), ({"eps": None}, "'eps' is None"), (None, "it has no 'lam'")]
    for edit, message in edits:
        cfg = json.loads(good_cfg)
        cfg.update(edit) if edit else cfg.pop("lam")
        open(cfg_path, "w").write(json.dumps(cfg))
        for flag in ("--resume", "--evaluate", "--report"):
            with pytest.raises(SystemExit):
                cli.main([flag, out])
            assert message in capsys.readouterr().err, (edit, flag)
    cfg = json.loads(good_cfg)
    cfg["env"] = "Hopper-v5"                                     # the same shapes: it would silently go on
    open(cfg_path, "w").write(json.dumps(cfg))
    with pytest.raises(SystemExit, match="was trained on Hopper-v4, but config.json says Hopper-v5"):
        cli.main(["--resume", out])
    open(cfg_path, "w").write(good_cfg)
    np.save(ckpt_path, np.zeros(3))                               # np.save adds .npy: write the bytes instead
    os.replace(ckpt_path + ".npy", ckpt_path)
    for flag in ("--resume", "--evaluate"):
        with pytest.raises(SystemExit, match="corrupt or unreadable"):
            cli.main([flag, out])
    c = {k: v for k, v in np.load(io_bytes(good_ckpt)).items()}
    for key, value, message in (("adam_v", c["adam_v"] * np.nan, "holds non-finite values ('adam_v')"),
                                ("rng", "garbage", "'rng' is not a random state"),
                                ("env_np_random", "[1]", "'env_np_random' is not a random state"),
                                ("batches", -3, "holds 'batches' = -3, which no run reaches"),
                                ("update", -1, "holds 'update' = -1")):
        np.savez(ckpt_path[:-4], **{**c, key: value})
        with pytest.raises(SystemExit, match=re.escape(message)):
            cli.main(["--resume", out, "--total-steps", "1024"])
    np.savez(ckpt_path[:-4], **{k: v for k, v in c.items() if k != "steps"})
    for argv in (["--resume", out, "--total-steps", "1024"], ["--evaluate", out]):
        with pytest.raises(SystemExit, match="'steps' is missing"):
            cli.main(argv)
    np.savez(ckpt_path[:-4], **{**c, "steps": 256})         # as a run stopped after its warm-up
    with pytest.raises(SystemExit):                          # a new total must still cover the warm-up and one update
        cli.main(["--resume", out, "--total-steps", "300"])
    assert "--total-steps 300 leaves no room for another batch of n = 256 after the 256 steps this run has taken; " \
           "give at least 512" in capsys.readouterr().err
    assert json.load(open(cfg_path))["total_steps"] == 768
    open(ckpt_path, "wb").write(good_ckpt)
    for text in ("[1, 2]", "3", json.dumps({**json.loads(good_cfg), "hidden_pi": None})):   # load_policy reads it alone
        open(cfg_path, "w").write(text)
        with pytest.raises(ValueError, match="config.json is unreadable"):
            geppo.load_policy(out)
    open(cfg_path, "w").write(good_cfg)
    log = os.path.join(out, "progress.csv")
    text = open(log).read()
    head, *rows = text.splitlines(keepends=True)
    open(log, "w").write(head + "\x00garbage\n" + "".join(rows))        # at the end, it would be a cut line
    with pytest.raises(SystemExit, match="progress.csv is damaged"):
        cli.main(["--report", out])
    os.remove(log)
    with pytest.raises(SystemExit, match="progress.csv is missing"):
        cli.main(["--report", out])


def io_bytes(b):
    import io
    return io.BytesIO(b)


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


def test_a_full_disk_stops_with_a_message_and_no_half_written_file(tmp_path):
    """A write that fails (here a file size limit, as a full disk would) ends the run
    with the file named and leaves no temporary file behind."""
    out = str(tmp_path / "full")
    code = ("import resource, runpy, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000)); "
            f"sys.argv = {['geppo.py', *SMOKE, '--total-steps', '768', '--out', out]!r}; "
            f"runpy.run_path({os.path.join(HERE, 'geppo.py')!r}, run_name='__main__')")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 1 and "error: cannot write" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not [f for f in os.listdir(out) if "tmp" in f]


def test_files_reach_the_disk_before_their_rename_and_the_log_before_the_checkpoint(tmp_path, monkeypatch):
    """write_atomic: the data synced, then renamed, then the directory synced; a write
    that fails leaves the old file and no .tmp. In train, each checkpoint comes after
    the log is synced, so a power cut cannot leave a checkpoint ahead of its log."""
    events, real_fsync, real_replace = [], os.fsync, os.replace
    name = lambda fd: os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(("fsync", name(fd))), real_fsync(fd)))
    monkeypatch.setattr(os, "replace", lambda a, b, **kw: (events.append(("replace", os.path.basename(b))), real_replace(a, b, **kw)))
    path = str(tmp_path / "f.txt")
    runs.write_atomic(path, lambda f: f.write(b"new"))
    assert events == [("fsync", "f.txt.tmp"), ("replace", "f.txt"), ("fsync", tmp_path.name)]
    def fails(f):
        f.write(b"half")
        raise OSError("No space left on device")
    with pytest.raises(OSError):
        runs.write_atomic(path, fails)
    assert open(path, "rb").read() == b"new" and os.listdir(tmp_path) == ["f.txt"]
    events.clear()
    run(tmp_path, "sync", "--total-steps", "1280", "--checkpoint-every", "512")
    files = [f for kind, f in events if kind == "fsync" and f in ("progress.csv", "checkpoint.npz.tmp")]
    assert files == ["checkpoint.npz.tmp"] + ["progress.csv", "checkpoint.npz.tmp"] * 3    # warm-up; 768, 1,280, the end


def test_missing_or_corrupt_checkpoint_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.main(["--resume", str(tmp_path)])
    assert "no config.json" in capsys.readouterr().err
    out = run(tmp_path, "c", "--total-steps", "768")
    with open(os.path.join(out, "checkpoint.npz"), "wb") as f:
        f.write(b"not a checkpoint")
    for argv in (["--resume", out], ["--evaluate", out]):
        with pytest.raises(SystemExit, match="corrupt"):
            cli.main(argv)
    os.remove(os.path.join(out, "checkpoint.npz"))
    for argv in (["--evaluate", out], ["--resume", out, "--total-steps", "2048"]):   # as a shipped result
        with pytest.raises(SystemExit, match="holds a run's logs only .* plot.py and --report read it"):
            cli.main(argv)
    os.remove(os.path.join(out, "progress.csv"))         # config.json alone: a run that stopped in its warm-up
    with pytest.raises(SystemExit, match="stopped before its first checkpoint, so there is nothing to continue"):
        cli.main(["--evaluate", out])


def test_report_summarises_a_run(tmp_path, capsys):
    out = run(tmp_path, "rep", "--total-steps", "2048")
    lines = cli.main(["--report", out])
    rows = read_log(out)
    tv = np.array([float(r["tv"]) for r in rows])
    inside = np.mean((tv >= 0.5 * 0.1 / 2) & (tv <= 0.1 / 2))
    assert f"inside [beta eps/2, eps/2] in {inside:.0%} of updates" in lines[2]
    assert f"median {np.median(tv):.4f}" in lines[2]
    ess = np.mean([float(r["ess"]) for r in rows])
    assert f"mean {ess:,.0f} samples" in lines[4]
    assert lines[0].startswith(f"Hopper-v4 geppo seed 3: 2,048 of 2,048 steps, {len(rows)} updates")
    assert f"median {np.median([float(r['tv_per_N']) for r in rows]):.4f} against PPO's eps_PPO/2 = 0.1000" in lines[3]
    lr = [float(r["lr_actor"]) for r in rows]
    assert lines[5].startswith(f"lr        {lr[0]:.2e} -> ") and f"{lr[-1]:.2e} (at 0, 25" in lines[5]
    assert f"min {min(lr):.2e}, max {max(lr):.2e}" in lines[5] and lr[-1] != lr[0]
    returns = [float(r["return_mean"]) for r in rows if r["return_mean"]]
    assert lines[6] == f"return    {np.mean(returns):.1f} averaged over training, {np.mean(returns[-10:]):.1f} " \
                       "over the last 10 updates with finished episodes"
    assert "nu = [0.4, 0.3, 0.2, 0.1]" in capsys.readouterr().out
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


@pytest.mark.parametrize("key, value", [("lr", -1.0), ("obs_count", -5.0), ("ret_var", -1.0)])
def test_a_checkpoint_edited_to_impossible_values_does_not_resume(tmp_path, key, value):
    out = run(tmp_path, "c", "--total-steps", "768")
    path = os.path.join(out, "checkpoint.npz")
    c = dict(np.load(path))
    c[key] = np.full_like(c[key], value)
    np.savez(path[:-4], **c)
    with pytest.raises(SystemExit, match=f"holds '{key}' = .*which no run reaches"):
        cli.main(["--resume", out, "--total-steps", "1024"])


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
