"""rundir.py: a run directory's files: what a run writes, written whole or not at all
(a full disk, a crash mid-write), the lock that gives the directory one owner,
damaged or foreign files named, the record of the code, and checkpoints of
earlier versions."""
import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

import geppo_lab
from geppo_lab import agent
from geppo_lab import cli
import geppo
from geppo_lab import rundir

from geppo_lab.tests.helpers import HERE, SMOKE, files_of, run, read_log, load


def earlier_names(run_dir):
    """Rewrite a run's checkpoint and log under the names of earlier versions: 'batches' as
    'k', 'buf_rew' as 'buf_r', ep_ret and ep_G as the pair 'ep', the statistics obs_stats_*
    and G_stats_* as obs_* and ret_*, buf_G as buf_ret, no settings key; the log's
    tv_sum_B and tv_sum_B_target as tv_per_N and tv_per_N_ppo."""
    path = os.path.join(run_dir, "checkpoint.npz")
    c = dict(np.load(path))
    c["k"], c["buf_r"] = c.pop("batches"), c.pop("buf_rew")
    c["ep"] = np.array([c.pop("ep_ret"), c.pop("ep_G")])
    old = {new: old for old, new in rundir.RENAMED.items() if old not in ("k", "buf_r")}
    assert {"obs_stats_mean", "G_stats_var", "buf_G"} <= set(old) <= set(c)
    c = {old.get(k, k): x for k, x in c.items()}
    del c["settings"]                                          # a key those checkpoints lack
    np.savez(path[:-4], **c)
    log = os.path.join(run_dir, "progress.csv")
    text = open(log).read()
    assert "tv_sum_B,tv_sum_B_target," in text
    open(log, "w").write(text.replace("tv_sum_B,tv_sum_B_target,", "tv_per_N,tv_per_N_ppo,", 1))


def test_a_run_of_the_earlier_names_resumes_exactly_reports_and_loads(tmp_path, capsys):
    """A checkpoint and a log written under the names of earlier versions (earlier_names)
    resume as they did, to the same log (under today's names) and state as the whole run;
    --report and load_policy read them."""
    whole = run(tmp_path, "whole", "--total-steps", "1536")
    part = run(tmp_path, "part", "--total-steps", "1024")
    act_now = geppo_lab.load_policy(part)
    earlier_names(part)
    obs = np.random.default_rng(0).standard_normal(11)
    np.testing.assert_array_equal(geppo_lab.load_policy(part)(obs), act_now(obs))
    cli.main(["--report", part])
    assert "TV last B tv_sum_B, the sum of the last B = 2 TV steps" in capsys.readouterr().out
    cli.main(["--resume", part, "--total-steps", "1536"])
    assert read_log(part) == read_log(whole)
    a, b = load(whole), load(part)
    assert set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a if k != "wall")


def test_config_names_the_code_the_blas_kernel_and_a_portable_command(tmp_path, monkeypatch):
    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True, text=True)
    assert rundir.code_version(str(tmp_path)) == {"commit": None, "modified": None}     # no checkout: said so
    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "notes.txt").write_text("n\n")
    git("add", "a.py", "notes.txt")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    head = git("rev-parse", "HEAD").stdout.strip()
    assert rundir.code_version(str(tmp_path)) == {"commit": head, "modified": []}
    (tmp_path / "a.py").write_text("x = 2\n")
    (tmp_path / "notes.txt").write_text("m\n")          # not code: the run's numbers do not depend on it
    assert rundir.code_version(str(tmp_path)) == {"commit": head, "modified": ["a.py"]}
    installed = tmp_path / ".venv" / "lib" / "site-packages" / "geppo_lab"     # a wheel in a venv inside a clone
    installed.mkdir(parents=True)
    assert rundir.code_version(str(installed)) == {"commit": None, "modified": None}
    assert rundir.code_version()["commit"] == subprocess.run(["git", "-C", HERE, "rev-parse", "HEAD"],
                                                             capture_output=True, text=True).stdout.strip()
    monkeypatch.chdir(tmp_path)
    assert rundir.command_line([str(tmp_path / "geppo.py"), "--out", "my runs/x"]) == "python geppo.py --out 'my runs/x'"
    if sys.platform.startswith("linux") and any("openblas" in line.lower() for line in open("/proc/self/maps")):
        kernels = rundir.blas_kernels()
        assert "numpy" in kernels and kernels["numpy"].strip(), kernels   # numpy's wheel ships OpenBLAS


@pytest.mark.parametrize("algo", geppo.ALGOS)
def test_smoke_run_writes_every_file(tmp_path, algo):
    out = run(tmp_path, algo, "--algo", algo, "--total-steps", "1536", "--eval-every", "512", "--episodes", "2")
    cfg = json.load(open(os.path.join(out, "config.json")))
    assert cfg["algo"] == algo and cfg["versions"]["numpy"] == np.__version__
    # the code's record (tested on a repository of its own above), not compared with now: a file may change meanwhile
    assert cfg["blas"] == rundir.blas_kernels() and set(cfg["code"]) == {"commit", "modified"}
    assert cfg["command"].startswith("python ") and os.path.isabs(out) == os.path.isabs(cfg["out"])
    assert cfg["M"] == (4 if algo == "geppo" else 1) and np.isclose(cfg["eps"], 0.1 if algo == "geppo" else 0.2)
    assert cfg["nu"] == ([0.4, 0.3, 0.2, 0.1] if algo == "geppo" else [1.0])       # as Table 2 prints it
    rows = read_log(out, drop_time=False)
    assert list(rows[0]) == rundir.columns(cfg["M"])
    assert [int(r["steps"]) for r in rows] == [512, 768, 1024, 1280, 1536]      # warm-up batch counted
    assert all(np.isfinite(float(r["tv"])) for r in rows)
    assert [r["eval_return"] != "" for r in rows] == [True, False, True, False, True]
    c = load(out)
    assert int(c["steps"]) == 1536 and int(c["update"]) == 5
    lr = [float(r["lr_actor"]) for r in rows]
    assert (len(set(lr)) == 1) == (algo == "ppo")          # only the adaptive variants move the lr
    tv, tv_sum_B = (np.array([float(r[c]) for r in rows]) for c in ("tv", "tv_sum_B"))
    B = 2 if algo == "geppo" else 1                        # eqs. (33), (35): the TV of the last B updates
    np.testing.assert_allclose(tv_sum_B[1:], tv[1:] + (tv[:-1] if B == 2 else 0), rtol=1e-5)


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
                os.path.join(out, "progress.csv"))                           # another n: other steps at every update
    with pytest.raises(SystemExit, match=r"line 2 logs update 1 at 1024 steps, where it is at 512 "):
        cli.main(["--resume", out, "--total-steps", "1536"])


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
    for foreign, message in (({"name": "my app's settings"}, "holds another program's config.json"),
                             ({**json.loads(saved["config.json"]), "resumes": [{"steps": 512}]},
                              "holds config.json of another run")):
        for f in os.listdir(out):                            # not a run's, or a resumed run's: its checkpoint existed
            os.remove(os.path.join(out, f))
        open(os.path.join(out, "config.json"), "w").write(json.dumps(foreign))
        with pytest.raises(SystemExit):
            cli.main(SMOKE + ["--out", out, "--total-steps", "4096"])
        assert message in capsys.readouterr().err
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
    with pytest.raises(SystemExit, match='says env = "Hopper-v5", but the run was made with "Hopper-v4"'):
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
            geppo_lab.load_policy(out)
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
    rundir.write_atomic(path, lambda f: f.write(b"new"))
    assert events == [("fsync", "f.txt.tmp"), ("replace", "f.txt"), ("fsync", tmp_path.name)]
    def fails(f):
        f.write(b"half")
        raise OSError("No space left on device")
    with pytest.raises(OSError):
        rundir.write_atomic(path, fails)
    assert open(path, "rb").read() == b"new" and os.listdir(tmp_path) == ["f.txt"]
    events.clear()
    run(tmp_path, "sync", "--total-steps", "1280", "--checkpoint-every", "512")
    files = [f for kind, f in events if kind == "fsync" and f in ("progress.csv", "checkpoint.npz.tmp")]
    assert files == ["checkpoint.npz.tmp"] + ["progress.csv", "checkpoint.npz.tmp"] * 3    # warm-up; 768, 1,280, the end



def test_a_stale_longer_tmp_leaves_exactly_the_new_bytes(tmp_path):
    """A .tmp left by a crash, longer than what is written now, is truncated: the file
    holds the new bytes alone, and no .tmp stays."""
    path = str(tmp_path / "f.txt")
    open(path + ".tmp", "wb").write(b"x" * 1000)
    rundir.write_atomic(path, lambda f: f.write(b"new"))
    assert open(path, "rb").read() == b"new" and os.listdir(tmp_path) == ["f.txt"]


def test_a_log_row_with_extra_fields_is_damage(tmp_path):
    """read_progress sees a row with more fields than the header, as one cut short: a
    resume that needs the row stops naming its line."""
    part = run(tmp_path, "part", "--total-steps", "1280", "--checkpoint-every", "100000")
    log = os.path.join(part, "progress.csv")
    lines = open(log).read().splitlines(keepends=True)
    for i in (2, 4):                                            # a middle row, and the checkpoint's own
        open(log, "w").write("".join(lines[:i] + [lines[i].rstrip("\n") + ",7\n"] + lines[i + 1:]))
        with pytest.raises(SystemExit, match=f"line {i + 1} is cut short or has extra fields"):
            cli.main(["--resume", part, "--total-steps", "1536"])
        with pytest.raises(SystemExit, match=f"line {i + 1} is cut short or has extra fields"):
            rundir.read_progress(log, 4)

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
        with pytest.raises(SystemExit, match="holds a run's logs only .* geppo_lab.plot and --report read it"):
            cli.main(argv)
    os.remove(os.path.join(out, "progress.csv"))         # config.json alone: a run that stopped in its warm-up
    with pytest.raises(SystemExit, match="stopped before its first checkpoint, so there is nothing to continue"):
        cli.main(["--evaluate", out])


@pytest.mark.parametrize("key, value", [("lr", -1.0), ("obs_stats_count", -5.0), ("G_stats_var", -1.0)])
def test_a_checkpoint_edited_to_impossible_values_does_not_resume(tmp_path, key, value):
    out = run(tmp_path, "c", "--total-steps", "768")
    path = os.path.join(out, "checkpoint.npz")
    c = dict(np.load(path))
    c[key] = np.full_like(c[key], value)
    np.savez(path[:-4], **c)
    with pytest.raises(SystemExit, match=f"holds '{key}' = .*which no run reaches"):
        cli.main(["--resume", out, "--total-steps", "1024"])


@pytest.mark.parametrize("text", ["[]", '"text"', "null", "42"])
def test_out_refuses_a_config_json_of_another_program(tmp_path, capsys, text):
    """A config.json that is JSON but no object is no run's: --out says so and leaves it."""
    out = tmp_path / "o"
    out.mkdir()
    (out / "config.json").write_text(text)
    with pytest.raises(SystemExit):
        cli.main(SMOKE + ["--out", str(out)])
    err = capsys.readouterr().err
    assert f"--out {out} holds another program's config.json (not a run's settings); choose another --out" in err
    assert os.listdir(out) == ["config.json"] and (out / "config.json").read_text() == text
    assert rundir.died_before_checkpoint(str(out)) is False


def test_another_seeds_checkpoint_is_refused_by_every_consumer_and_blamed(tmp_path, capsys):
    """checkpoint.npz of another seed copied into a run directory: --resume, --evaluate
    and load_policy check the same identity and refuse it, blaming the checkpoint (the
    file that disagrees with the other two), not config.json; config.json edited is
    blamed itself, as the checkpoint and the log agree."""
    out, other = run(tmp_path, "s3", "--total-steps", "768"), run(tmp_path, "s4", "--total-steps", "768", "--seed", "4")
    ckpt = os.path.join(out, "checkpoint.npz")
    shutil.copy(os.path.join(other, "checkpoint.npz"), ckpt)
    before = files_of(out)
    for argv in (["--resume", out, "--total-steps", "1024"], ["--evaluate", out]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        message = str(e.value.code) + capsys.readouterr().err
        assert f"error: {ckpt} is of another run: it was made with seed = 4, where {out}/config.json says 3, and " \
               "progress.csv disagrees with it too" in message, argv
        assert "restore this run's checkpoint.npz from a copy" in message and "restore config.json" not in message
    with pytest.raises(ValueError, match=re.escape(f"{ckpt} is of another run: it was made with seed = 4")):
        geppo_lab.load_policy(out)
    assert files_of(out) == before
    shutil.copy(os.path.join(other, "config.json"), os.path.join(out, "config.json"))     # now the log disagrees
    with pytest.raises(SystemExit, match="progress.csv and the checkpoint are of different runs"):
        cli.main(["--resume", out, "--total-steps", "1024"])


def test_a_resume_checks_every_row_of_the_log_it_keeps(tmp_path):
    """Each kept row must be one geppo.py writes: update u at n (u + 1) steps (the warm-up
    batch counted), episodes whole and never falling. A row edited otherwise (plot.py
    would refuse the run later) stops the resume with the line, and changes nothing."""
    import csv
    import io
    from geppo_lab import tables
    out = run(tmp_path, "e", "--total-steps", "1280")                     # updates 1..4 at 512..1280 steps
    log = os.path.join(out, "progress.csv")
    good = open(log).read()
    rows = list(csv.DictReader(io.StringIO(good)))
    last_episodes = int(rows[2]["episodes"])
    for i, column, value, message in ((0, "steps", "900", "line 2 logs update 1 at 900 steps, where it is at 512 "
                                                             "(the warm-up's 256, then 256 an update)"),
                                      (1, "episodes", str(last_episodes + 3), f"line 4 logs {last_episodes} episodes, "
                                                                              f"fewer than the {last_episodes + 3} of "
                                                                              "line 3"),
                                      (1, "episodes", "2.5", "line 3 logs 2.5 episodes, not a whole number")):
        edited = [{**r, column: value} if j == i else r for j, r in enumerate(rows)]
        text = io.StringIO(newline="")
        w = csv.DictWriter(text, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(edited)
        open(log, "w", newline="").write(text.getvalue())
        with pytest.raises(SystemExit, match=re.escape(message)):
            cli.main(["--resume", out, "--total-steps", "1536"])
        assert open(log, newline="").read() == text.getvalue()
        if column == "steps":
            with pytest.raises(SystemExit, match="steps are not increasing"):      # as plot.py would refuse it later
                tables.load_run(out)
    open(log, "w").write(good)
    cli.main(["--resume", out, "--total-steps", "1536"])


def test_a_deleted_config_json_is_named_with_how_to_restore_it(tmp_path, capsys):
    """A run directory whose config.json is gone: --resume, --evaluate and --out each say
    what is missing and how to restore it, rather than sending the user to the other."""
    out = run(tmp_path, "c", "--total-steps", "768")
    os.rename(os.path.join(out, "config.json"), tmp_path / "saved.json")
    for argv in (["--resume", out], ["--evaluate", out], SMOKE + ["--out", out]):
        with pytest.raises(SystemExit):
            cli.main(argv)
        err = capsys.readouterr().err
        assert f"{out} holds checkpoint.npz and progress.csv but no config.json, which holds the run's settings: " \
               "restore config.json from a copy" in err, argv
        assert "give the directory of a run" not in err and "holds a run already" not in err, argv
    os.rename(tmp_path / "saved.json", os.path.join(out, "config.json"))
    cli.main(["--resume", out, "--total-steps", "1024"])


def test_a_log_of_one_update_is_a_run_and_not_one_that_died(tmp_path, capsys):
    """A run directory without its checkpoint whose log holds one update is a run's logs
    (never replaced); only a log of its header alone is what a run that died before its
    first checkpoint leaves."""
    out = run(tmp_path, "one", "--total-steps", "512")                   # the warm-up, then one update
    os.remove(os.path.join(out, "checkpoint.npz"))
    assert len(read_log(out)) == 1 and rundir.died_before_checkpoint(out) is False
    before = files_of(out)
    with pytest.raises(SystemExit):
        cli.main(SMOKE + ["--out", out])
    assert "holds config.json and progress.csv of another run" in capsys.readouterr().err and files_of(out) == before
    log = os.path.join(out, "progress.csv")
    open(log, "w").write(open(log).readline())                           # its header alone
    assert rundir.died_before_checkpoint(out) is True
