"""cli.py: the flags and their checks, the per-env defaults, geppo_lab.train from
Python, --evaluate and --video, and the messages for what a run cannot do."""
import dataclasses
import json
import math
import os
import re
import shlex
import shutil
import subprocess
import sys

import numpy as np
import pytest

import geppo_lab
from geppo_lab import cli
import geppo
import nets
from geppo_lab import plot
from geppo_lab import rundir
from geppo_lab import runs
import weights

from geppo_lab.tests.helpers import HERE, SMOKE, run, read_log, load, HOSTILE_RUN


def test_train_from_python_is_the_command_line_run(tmp_path, monkeypatch):
    """geppo_lab.train takes the flags by name, with their defaults and checks, and makes the
    run the command line makes: the same progress.csv and checkpoint, a config.json
    whose command makes it again."""
    monkeypatch.chdir(tmp_path)
    cmd = run(tmp_path, "cmd", "--total-steps", "768", "--lr-actor", "1e-4", "--hidden-pi", "32", "16")
    out = geppo_lab.train(env="Hopper-v4", total_steps=768, out=str(tmp_path / "py"), seed=3, n=256, minibatches=8,
                      epochs=2, lr_actor=1e-4, hidden_pi=(32, 16))
    assert out == str(tmp_path / "py") and read_log(out) == read_log(cmd) and len(read_log(out)) == 2
    a, b = load(cmd), load(out)
    assert all(np.array_equal(a[k], b[k]) for k in a if k != "wall")
    c = json.load(open(os.path.join(out, "config.json")))
    again = shlex.split(c["command"])
    assert again[:2] == ["python", os.path.relpath(os.path.join(HERE, "geppo.py"))]
    p, args = cli.parse_args(again[2:])
    remade = vars(cli.configure(p, args))
    assert len(c.keys() & remade.keys()) > 25 and all(remade[k] == c[k] for k in c.keys() & remade.keys() - {"out"})
    with pytest.raises(ValueError, match="--gamma must lie in"):
        geppo_lab.train(env="Hopper-v4", gamma=1.5, out=str(tmp_path / "bad"))
    with pytest.raises(TypeError, match="no setting 'learning_rate'"):
        geppo_lab.train(env="Hopper-v4", learning_rate=1e-3)
    with pytest.raises(ValueError, match="unknown environment 'NoSuchEnv-v0'"):
        geppo_lab.train(env="NoSuchEnv-v0", out=str(tmp_path / "bad"))
    with pytest.raises(ValueError, match="not JSON of finite numbers"):
        geppo_lab.train(env="Hopper-v4", env_kwargs={"g": math.inf}, out=str(tmp_path / "bad"))
    assert not os.path.exists(tmp_path / "bad")



def test_gamma_and_lambda_of_one_are_in_the_range():
    """gamma = 1 and lambda = 1 lie in (0, 1]: accepted, as the message says."""
    p, args = cli.parse_args(["--gamma", "1", "--lam", "1"])
    cfg = cli.configure(p, args)
    assert (cfg.gamma, cfg.lam) == (1.0, 1.0)
    assert cli.check_settings({**vars(cfg), "gamma": 1, "lam": 1}) is None


def test_default_directories_are_never_shared_and_out_is_checked_as_on_the_command_line(tmp_path, monkeypatch, capsys):
    """Runs started in the same second without out each get a default directory of their
    own (a suffix -2, ...), never 'in use' or 'holds a run already'; out="" is refused as
    --out "" is, and an out that is a symlink to a missing directory is named as one."""
    import time
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(time, "strftime", lambda *a: "20260101-000000")
    small = dict(env="Pendulum-v1", total_steps=512, n=256, minibatches=1, epochs=1, hidden=[4])
    outs = [geppo_lab.train(**small, lr_actor=lr) for lr in (1e-4, 3e-4)]
    base = os.path.join("runs", "Pendulum-v1__geppo__0__20260101-000000")
    assert outs == [base, base + "-2"]
    assert [json.load(open(os.path.join(o, "config.json")))["lr_actor"] for o in outs] == [1e-4, 3e-4]
    with pytest.raises(ValueError, match="--out got an empty directory name"):
        geppo_lab.train(**small, out="")
    os.symlink(tmp_path / "nowhere", "dl")
    said = f"--out dl is a symlink to a missing directory ({tmp_path / 'nowhere'})"
    with pytest.raises(ValueError, match=re.escape(said)):
        geppo_lab.train(**small, out="dl")
    with pytest.raises(SystemExit):
        cli.main(["--env", "Pendulum-v1", "--total-steps", "512", "--n", "256", "--out", "dl"])
    assert said in capsys.readouterr().err
    assert sorted(os.listdir("runs")) == [os.path.basename(o) for o in outs]


def test_an_env_failing_mid_run_in_train_is_an_exception(tmp_path, count_env):
    """train() of an env that fails mid-run raises a RuntimeError with the command line's
    message (the step, the checkpoint, how to go on), which `except Exception` catches and
    a thread reports, never a SystemExit."""
    out = str(tmp_path / "tf")
    try:
        geppo_lab.train(env=count_env, env_kwargs={"fail_at": 600}, total_steps=1536, n=256, minibatches=8,
                        epochs=1, checkpoint_every=256, out=out)
    except Exception as e:
        assert isinstance(e, RuntimeError) and "failed at environment step 600: RuntimeError" in str(e)
        assert f"the last good checkpoint is {out}/checkpoint.npz" in str(e) and not str(e).startswith("error:")
    else:
        pytest.fail("no exception")


def test_max_grad_norm_inf_trains_and_resumes(tmp_path, capsys):
    """--max-grad-norm inf, which --help names as no clip: config.json stays strict JSON
    (the string "inf"), and --resume, --evaluate, --report and the sweep read it back."""
    out = run(tmp_path, "mgn", "--total-steps", "512", "--max-grad-norm", "inf")
    text = open(os.path.join(out, "config.json")).read()
    strict = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in config.json"))
    assert strict["max_grad_norm"] == "inf"
    cli.main(["--resume", out, "--total-steps", "768"])
    assert json.load(open(os.path.join(out, "config.json")))["max_grad_norm"] == "inf"
    cli.main(["--evaluate", out, "--episodes", "1"])
    cli.main(["--report", out])
    assert read_log(out)[-1]["steps"] == "768"
    assert cli.read_config(cli.parse_args([])[0], out).max_grad_norm == math.inf
    python = geppo_lab.train(env="Hopper-v4", total_steps=512, n=256, minibatches=8, epochs=2, seed=3,
                             max_grad_norm=math.inf, out=str(tmp_path / "py"))
    assert json.load(open(os.path.join(python, "config.json")))["max_grad_norm"] == "inf"

def test_table2_defaults_for_ant_and_humanoid_unless_set():
    p, args = cli.parse_args(["--env", "Ant-v4"])
    cfg = cli.configure(p, args)
    assert (cfg.lr_actor, cfg.std_mult, cfg.n, cfg.M, cfg.adaptive_lr) == (1e-4, 0.5, 1024, 4, True)
    p, args = cli.parse_args(["--env", "Humanoid-v5"])
    cfg = cli.configure(p, args)
    assert (cfg.lr_actor, cfg.std_mult, cfg.n, cfg.M, cfg.adaptive_lr) == (3e-5, 0.5, 1024, 4, True)
    p, args = cli.parse_args(["--env", "Humanoid-v4", "--lr-actor", "3e-4", "--algo", "ppo"])
    cfg = cli.configure(p, args)
    assert (cfg.lr_actor, cfg.std_mult, cfg.n, cfg.M, cfg.eps, cfg.adaptive_lr) == (3e-4, 0.5, 2048, 1, 0.2, False)
    p, args = cli.parse_args(["--algo", "ppo-adapt", "--B", "3"])
    assert cli.configure(p, args).n == 3072            # PPO's N = B n, as the authors size it


def test_evaluate_reports_the_mean_action_return(tmp_path, capsys):
    """--evaluate against a by-hand rollout of the saved agent: the mean action of
    the saved theta on observations normalised with the saved statistics, clipped
    to the action space, episodes reset with seeds 10^9 + j."""
    import gymnasium as gym
    out = run(tmp_path, "ev", "--total-steps", "768")
    cli.main(["--evaluate", out, "--episodes", "2"])
    printed = capsys.readouterr().out
    c, env = load(out), gym.make("Hopper-v4")
    W1, b1, W2, b2, W3, b3 = nets.views(c["theta"][:-3].astype(np.float64), nets.layer_shapes([11, 64, 64, 3]))
    returns = []
    for j in range(2):
        o, _ = env.reset(seed=10**9 + j)
        total, done = 0.0, False
        while not done:
            s = np.clip((o - c["obs_stats_mean"]) / np.sqrt(c["obs_stats_var"] + 1e-8), -10, 10)
            mu = np.tanh(np.tanh(s @ W1 + b1) @ W2 + b2) @ W3 + b3
            o, r, term, trunc, _ = env.step(np.clip(mu, -1, 1))
            total, done = total + r, term or trunc
        returns.append(total)
    assert f"return {np.mean(returns):.1f} +- {np.std(returns):.1f} over 2 episodes (mean action)" in printed


@pytest.mark.parametrize("argv, message", [
    (["--env", "HalfCheeta-v4"], "HalfCheetah-v4"),
    (["--env", "CartPole-v1"], "continuous (Box)"),
    (["--n", "0"], "--n must be positive"),
    (["--gamma", "1.5"], "--gamma must lie in (0, 1]"),
    (["--lam", "0"], "--lam must lie in (0, 1]"),
    (["--eps", "-0.1"], "--eps must be positive"),
    (["--lr-actor", "0"], "--lr-actor must be positive"),
    (["--n", "16"], "fewer samples than --minibatches"),
    (["--B", "3", "--M-max", "4"], "Theorem 5 needs M_max >= 2B-1 = 5 for B=3; raise M_max"),
    (["--B", "51"], "--B must be at most 50 with --weights optimal-ess"),
    (["--se", "3"], "unrecognized arguments: --se"),         # no abbreviations: sweep.py must see the flags it sets
    (["--evaluate", ""], "--evaluate got an empty directory name"), (["--resume", ""], "--resume got an empty"),
    (["--total-steps", "1000"], "--total-steps 1000 must cover the warm-up batch and one update: at least 2 * n"),
    (["--hidden", "64", "0"], "--hidden-pi sizes must be positive"),
    (["--hidden-v", "0"], "--hidden-v sizes must be positive"),
    (["--hidden", "64", "--hidden-pi", "400", "300"], "--hidden sets both networks"),
    (["--algo", "ppo", "--weights", "uniform-2b-1"], "--weights chooses GePPO's weights"),
    *[([flag, bad], f"{flag} must be positive and finite, got {bad}")
      for flag in ("--eps", "--eps-ppo", "--lr-actor", "--lr-critic", "--c-bar") for bad in ("nan", "inf")],
    *[(["--std-mult", bad], f"--std-mult must be finite and at least 1e-6 (the initial std is std_mult times half the "
       f"action range, and a std that small overflows the log-probabilities, as action bounds narrower than 1e-6 do; "
       f"Table 2: 1.0, Ant and Humanoid 0.5), got {bad}") for bad in ("nan", "inf", "1e-300", "1e-30", "0")],
    (["--alpha", "nan"], "--alpha must be in [0, 1]"), (["--alpha", "inf"], "--alpha must be in [0, 1]"),
    (["--alpha", "1e300"], "--alpha must be in [0, 1] (lr changes by the factor 1 + alpha an update"),
    (["--algo", "ppo", "--alpha", "0.5"], "--alpha sets the adaptive learning rate, which --algo ppo does not use"),
    (["--algo", "ppo", "--beta", "0.9"], "--beta sets the adaptive learning rate, which --algo ppo does not use"),
    (["--algo", "ppo", "--n", "512", "--B", "7"], "--B sets PPO's batch N = B n only where --n is not given"),
    (["--weights", "uniform-m-b", "--prune", "0.6"], "--prune shapes the weight programs of Theorems 4 and 5"),
    (["--weights", "uniform-2b-1", "--M-max", "20"], "--M-max shapes the weight programs of Theorems 4 and 5"),
    (["--max-grad-norm", "nan"], "--max-grad-norm must be positive (inf: no clip), got nan"),
    (["--beta", "nan"], "--beta must be in [0, 1]"), (["--prune", "nan"], "--prune must be in [0, 1)"),
    (["--gamma", "nan"], "--gamma must lie in (0, 1]"), (["--seed", "-5"], "--seed must be an integer >= 0"),
    (["--M-max", "1000"], "--M-max must be at most 100"),
    (["--n", "1000000000", "--total-steps", "2000000000"], "GiB and this machine has"),
    (["--hidden", "50000", "50000"], "parameters (--hidden-pi 50000 50000, --hidden-v 50000 "
                                     "50000) need about"),
    (["--env", "Pendulum-v1", "--env-kwargs", '{"g": "x"}'], "Pendulum-v1 failed at environment step 1: TypeError"),
])
def test_bad_input_gives_a_clear_message(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        cli.main(argv + ["--out", str(tmp_path / "bad")])
    text = str(e.value.code) + capsys.readouterr().err
    assert message in text
    assert not os.path.exists(tmp_path / "bad")              # nothing written for a run that cannot start


def test_misused_run_directories_are_clear_errors(tmp_path, capsys, monkeypatch):
    out = run(tmp_path, "m", "--total-steps", "768")
    cases = [(SMOKE + ["--out", out], "holds a run already"),                    # never overwrite a run
             (["--resume", out, "--eval-every", "100"], "takes --total-steps, not --eval-every"),
             (["--resume", out, "--total-steps", "256"], "below the 768 steps"),
             (["--evaluate", out, "--episodes", "0"], "--episodes must be positive"),
             (SMOKE + ["--out", ""], "--out got an empty directory name"),
             (["--resume", out, "--epochs", "10"], "takes --total-steps, not --epochs"),      # 10: the default
             (["--evaluate", out, "--seed", "0"], "takes --episodes --video, not --seed"),     # 0: the default
             (["--resume", out, "--total-steps", "900"], "--total-steps 900 leaves no room for another batch of "
                                                          "n = 256 after the 768 steps this run has taken; give at "
                                                          "least 1,024")]
    for argv, message in cases:
        with pytest.raises(SystemExit):
            cli.main(argv)
        assert message in capsys.readouterr().err, argv
    open(os.path.join(out, "config.json"), "w").write("{not json")
    with pytest.raises(SystemExit):
        cli.main(["--report", out])
    assert "config.json is unreadable" in capsys.readouterr().err
    monkeypatch.setattr(weights, "optimal_weights", lambda *a: (_ for _ in ()).throw(RuntimeError("SLSQP failed")))
    with pytest.raises(SystemExit):
        cli.main(["--out", str(tmp_path / "w")])
    assert "SLSQP failed" in capsys.readouterr().err and not os.path.exists(tmp_path / "w")


def test_video_of_an_evaluation_is_a_gif(tmp_path, count_env, capsys, monkeypatch):
    """--evaluate --video writes the mean-action episodes as a GIF, at most 30 frames
    per simulated second, shows its progress while it renders, and says how many frames
    the GIF holds: the writer merges a frame identical to the one before into it (an
    agent out of the picture leaves only the floor), so it counts them in the file.
    A renderer that fails says what to set."""
    iio = pytest.importorskip("imageio.v3", reason="--video needs imageio (pip install imageio)")
    out = run(tmp_path, "vid", "--env", count_env, "--env-kwargs", '{"length": 20, "fps": 125}', "--total-steps", "768")
    gif = str(tmp_path / "agent.gif")
    monkeypatch.setattr(cli, "PROGRESS_SECONDS", 0)        # a progress line at every frame
    capsys.readouterr()
    cli.main(["--evaluate", out, "--episodes", "2", "--video", gif])
    printed = capsys.readouterr().out
    assert f"wrote {gif}: 8 frames, 25 a second, 0.3 s\n" in printed     # every 5th of 2 x 20 steps at 125 fps
    for count in (1, 8):                                    # CountEnv has no TimeLimit: at most EVAL_CAP steps each
        assert f"rendering: {count} of at most 400 frames" in printed
    assert iio.imread(gif, index=None).shape == (8, 16, 16, 3)
    assert iio.immeta(gif)["duration"] == 40
    still = run(tmp_path, "still", "--env", count_env, "--env-kwargs", '{"length": 20, "fps": 125, "still": true}',
                "--total-steps", "768")                     # every frame the same picture
    cli.main(["--evaluate", still, "--episodes", "2", "--video", gif])
    held = iio.improps(gif, index=...).shape[0]
    assert held == 1 and f"wrote {gif}: {held} frames, 25 a second, 0.3 s (of the 8 rendered, 7 were identical to " \
        "the one before, which is shown for longer instead)" in capsys.readouterr().out
    out = run(tmp_path, "broken", "--env", count_env, "--env-kwargs", '{"render_error": "no OpenGL context"}',
              "--total-steps", "768")
    cases = [(None, ["--evaluate", out, "--video", gif], "without a display set MUJOCO_GL=egl"),
             ("osmesa", ["--evaluate", out, "--video", gif], "MUJOCO_GL=osmesa does not work here, try egl"),
             (None, ["--evaluate", out, "--video", str(tmp_path / "no" / "a.gif")], f"no directory {tmp_path / 'no'}"),
             (None, ["--evaluate", out, "--video", str(tmp_path / "agent.mp4")], "ending in .gif"),
             (None, SMOKE + ["--video", gif], "give it with --evaluate")]
    for gl, argv, message in cases:
        monkeypatch.delenv("MUJOCO_GL", raising=False)
        if gl:
            monkeypatch.setenv("MUJOCO_GL", gl)
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert message in str(e.value.code) + capsys.readouterr().err, argv


def test_video_of_a_mujoco_agent(tmp_path):
    """The same with MuJoCo's renderer (MUJOCO_GL=egl unless set), in a new process, as
    MuJoCo picks its OpenGL backend when first imported; skipped, saying why, where
    MuJoCo itself cannot render."""
    iio = pytest.importorskip("imageio.v3", reason="--video needs imageio (pip install imageio)")
    env = {"MUJOCO_GL": "egl", **os.environ}
    probe = ("import gymnasium as gym\ntry:\n    e = gym.make('Hopper-v4', render_mode='rgb_array')\n"
             "    e.reset(seed=0)\n    e.render()\nexcept Exception as x:\n    print(type(x).__name__, x)\n    raise SystemExit(1)")
    probe = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env)
    if probe.returncode:
        pytest.skip(f"MuJoCo cannot render here with MUJOCO_GL={env['MUJOCO_GL']}: {probe.stdout.strip()}")
    out = run(tmp_path, "hop", "--total-steps", "768", "--env-kwargs", '{"width": 64, "height": 64}')   # small, quick
    gif = str(tmp_path / "hopper.gif")
    proc = subprocess.run([sys.executable, "geppo.py", "--evaluate", out, "--episodes", "1", "--video", gif],
                          cwd=HERE, capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    frames = iio.imread(gif, index=None)
    assert frames.ndim == 4 and frames.shape[1:] == (64, 64, 3) and len(frames) >= 2
    assert f"wrote {gif}: {len(frames)} frames, 25 a second" in proc.stdout              # Hopper renders 125 a second
    assert "filmed by the model's camera 'track', which follows the agent" in proc.stdout


def test_settings_that_cannot_be_written_or_trained_are_refused(tmp_path, hostile, capsys):
    with pytest.raises(SystemExit):
        cli.main(["--env", hostile[0], "--env-kwargs", '{"g": 1e400}', "--out", str(tmp_path / "inf")])
    assert "not JSON of finite numbers" in capsys.readouterr().err and not os.path.exists(tmp_path / "inf")
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        rundir.write_config(str(tmp_path), {"g": math.inf})
    for kwargs, message in (({"actions": 0}, "a 1-D Box of at least one action"),
                            ({"width": 0.0}, "action bounds of width 0"), ({"width": 1e-30}, "width 1e-30")):
        with pytest.raises(SystemExit, match=re.escape(message)):
            cli.main(["--env", hostile[0], "--env-kwargs", json.dumps(kwargs), "--out", str(tmp_path / "bad")])
    assert not os.path.exists(tmp_path / "bad")
    assert cli.parse_args(["--total-steps", "1e6"])[1].total_steps == 10**6


def test_wrong_advice_is_gone(tmp_path, monkeypatch, hostile):
    """An unreadable checkpoint is not called corrupt (deleting it would lose a whole
    run); a run in its warm-up is not called dead; a relative --out given again from
    another directory is the same directory."""
    out = run(tmp_path, "w", "--total-steps", "768")
    real = np.load
    monkeypatch.setattr(np, "load", lambda *a, **k: (_ for _ in ()).throw(PermissionError(13, "Permission denied")))
    with pytest.raises(SystemExit) as e:
        cli.main(["--resume", out, "--total-steps", "1024"])
    assert "cannot read the checkpoint" in str(e.value.code) and "delete" not in str(e.value.code)
    monkeypatch.setattr(np, "load", real)
    warm = tmp_path / "warm"
    warm.mkdir()
    shutil.copy(os.path.join(out, "config.json"), warm / "config.json")
    fd = rundir.try_lock(str(warm))                              # a live run, before its first checkpoint
    try:
        with pytest.raises(SystemExit):
            cli.main(["--evaluate", str(warm)])
    finally:
        os.close(fd)
    sub = tmp_path / "sub"
    sub.mkdir()
    monkeypatch.chdir(sub)
    with pytest.raises(SystemExit):                            # dies in its warm-up, config.json alone
        cli.main(["--env", hostile[0], "--env-kwargs", '{"exit_at": 100}', *HOSTILE_RUN, "--out", "rel"])
    assert os.listdir(sub / "rel") == ["config.json"]
    monkeypatch.chdir(tmp_path)
    cli.main(["--env", hostile[0], *HOSTILE_RUN, "--total-steps", "512", "--out", os.path.join("sub", "rel")])
    assert rundir.died_before_checkpoint(str(sub / "rel")) is False and os.path.exists(sub / "rel" / "checkpoint.npz")


def test_wrong_advice_warm_up_message(tmp_path, capsys):
    out = run(tmp_path, "w", "--total-steps", "768")
    warm = tmp_path / "warm"
    warm.mkdir()
    shutil.copy(os.path.join(out, "config.json"), warm / "config.json")
    fd = rundir.try_lock(str(warm))
    try:
        with pytest.raises(SystemExit):
            cli.main(["--evaluate", str(warm)])
    finally:
        os.close(fd)
    assert "has no checkpoint yet: a geppo.py process is running that run" in capsys.readouterr().err



def test_a_video_is_written_aside_and_checked_before_it_renders(tmp_path, count_env, monkeypatch, capsys):
    """--video over a GIF, interrupted while writing, leaves the GIF that was there and no
    .tmp; render() frames that are not uint8 images are refused before rendering, and a
    video whose frames cannot fit in memory before anything is rendered; the MUJOCO_GL
    advice repeats the user's command, --episodes included."""
    iio = pytest.importorskip("imageio.v3", reason="--video needs imageio (pip install imageio)")
    out = run(tmp_path, "vid", "--env", count_env, "--env-kwargs", '{"length": 20}', "--total-steps", "768")
    gif = str(tmp_path / "agent.gif")
    cli.main(["--evaluate", out, "--episodes", "1", "--video", gif])
    good = open(gif, "rb").read()
    real = iio.imwrite

    def cut(f, frames, **kwargs):                   # a Ctrl-C halfway through the file
        real(f, frames[:2], **kwargs)
        raise KeyboardInterrupt
    monkeypatch.setattr(iio, "imwrite", cut)
    with pytest.raises(KeyboardInterrupt):
        cli.main(["--evaluate", out, "--episodes", "2", "--video", gif])
    assert open(gif, "rb").read() == good and not [f for f in os.listdir(tmp_path) if "tmp" in f]
    monkeypatch.setattr(iio, "imwrite", real)
    monkeypatch.setattr(cli, "memory_limit", lambda: 10**6)
    with pytest.raises(SystemExit):
        cli.main(["--evaluate", out, "--episodes", "3", "--video", gif])
    assert "3 episodes of at most 3,000 frames of (16, 16, 3) need about" in capsys.readouterr().err
    monkeypatch.undo()
    module = sys.modules[count_env.split(":")[0]]
    monkeypatch.setattr(module.CountEnv, "render", lambda self: np.full((4, 4, 3), 0.5))
    with pytest.raises(SystemExit, match=re.escape("render() gives frames of dtype float64 and shape (4, 4, 3); "
                                                   "a GIF's frames are uint8 images")):
        cli.main(["--evaluate", out, "--episodes", "1", "--video", gif])
    monkeypatch.setattr(module.CountEnv, "render", lambda self: (_ for _ in ()).throw(RuntimeError("no OpenGL")))
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    with pytest.raises(SystemExit) as e:
        cli.main(["--evaluate", out, "--episodes", "3", "--video", gif])
    assert f"MUJOCO_GL=egl {runs.geppo_command('--evaluate', out, '--episodes', '3', '--video', gif)}" in \
        str(e.value.code)
    assert open(gif, "rb").read() == good

def test_a_video_of_frames_of_changing_sizes_is_refused_with_a_message(tmp_path, count_env):
    pytest.importorskip("imageio.v3", reason="--video needs imageio (pip install imageio)")
    out = run(tmp_path, "grow", "--env", count_env, "--env-kwargs", '{"length": 20, "growing": true}',
              "--total-steps", "768")
    with pytest.raises(SystemExit, match="render\\(\\) gave frames of 3 sizes"):
        cli.main(["--evaluate", out, "--episodes", "1", "--video", str(tmp_path / "g.gif")])
    assert not os.path.exists(tmp_path / "g.gif")


def test_outputs_that_cannot_be_written_are_refused_with_a_message(tmp_path, capsys):
    """--video into a directory, plot.py --md where no file can be made: a usage error
    naming the path, before or instead of a traceback."""
    out = run(tmp_path, "o", "--total-steps", "768")
    with pytest.raises(SystemExit):
        cli.main(["--evaluate", out, "--episodes", "1", "--video", str(tmp_path)])
    assert "is a directory; give a file name ending in .gif" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plot.main([str(tmp_path), "--table", "--no-plots", "--partial", "--md", "/proc/no/such.md"])
    assert "cannot write /proc/no/such.md" in capsys.readouterr().err


def test_the_flags_are_geppo_settings_with_their_defaults_and_meanings():
    """One list of the algorithm's settings and their defaults, geppo.Settings: each is a
    flag (but the derived nu, M and adaptive_lr) whose help is the field's comment and
    whose default is the field's (None where it depends on the algorithm or the env, and
    configure then gives the field's for GePPO on HalfCheetah)."""
    parser, args = cli.parse_args([])
    actions = {a.dest: a for a in parser._actions}
    for f in dataclasses.fields(geppo.Settings):
        if f.name in cli.DERIVED:
            assert f.name not in actions and f.default is None
            continue
        assert actions[f.name].help == cli.SETTING_HELP[f.name] and len(cli.SETTING_HELP[f.name]) > 10
        assert actions[f.name].default == (None if f.name in cli.PER_TASK else f.default), f.name
    cfg = vars(cli.configure(parser, args))
    for f in dataclasses.fields(geppo.Settings):
        if f.name not in cli.DERIVED and f.default is not None:     # eps: Lemma 4's unless given
            assert cfg[f.name] == (list(f.default) if isinstance(f.default, tuple) else f.default), f.name


def test_train_takes_numpy_numbers_as_the_python_numbers_they_are(tmp_path, hostile):
    """numpy scalars in env_kwargs, as in seed or lr_actor: the numbers they are, in
    config.json and the command that makes the run again; a value JSON has no form for
    is refused with the command line's message."""
    out = geppo_lab.train(env=hostile[0], env_kwargs={"width": np.float32(3.0), "actions": np.int64(2)}, seed=np.int64(1),
                    lr_actor=np.float32(1e-3), total_steps=np.int64(512), n=256, minibatches=8, epochs=1,
                    out=str(tmp_path / "np"))
    cfg = json.load(open(os.path.join(out, "config.json")))
    assert cfg["env_kwargs"] == {"width": 3.0, "actions": 2} and isinstance(cfg["env_kwargs"]["actions"], int)
    assert load(out)["act_high"].tolist() == [1.5, 1.5]
    with pytest.raises(ValueError, match="--env-kwargs: .*not JSON"):
        geppo_lab.train(env=hostile[0], env_kwargs={"width": {1, 2}}, out=str(tmp_path / "bad"))
    assert not os.path.exists(tmp_path / "bad")


# Table 2 (Appendix D) of the paper, and the sizes of Appendix D's networks: every default of a run
TABLE2 = {"gamma": 0.995, "lam": 0.97, "c_bar": 1.0, "epochs": 10, "minibatches": 32, "lr_actor": 3e-4,
          "lr_critic": 3e-4, "eps_ppo": 0.2, "n": 1024, "B": 2, "M_max": 10, "prune": 0.01, "alpha": 0.03, "beta": 0.5,
          "std_mult": 1.0, "max_grad_norm": 0.5, "nu": [0.4, 0.3, 0.2, 0.1], "M": 4, "eps": 0.1,
          "hidden_pi": [64, 64], "hidden_v": [64, 64]}


def test_every_table2_default_is_the_runs_setting_and_config_json_says_so(tmp_path):
    """Every default of Table 2 as the settings of a run given no flag, and as its
    config.json records them (eps: Lemma 4's 0.2 / E_nu[i + 1] = 0.1; PPO: N = 2048)."""
    from geppo_lab import runs
    out = str(tmp_path / "defaults")
    parser, args = cli.parse_args(["--out", out])
    cfg = cli.configure(parser, args)
    d, lock = runs.new_run_dir(parser, cfg, [cli.GEPPO_PY, "--out", out])
    os.close(lock)
    written = json.load(open(os.path.join(d, "config.json")))
    for settings in (vars(cfg), written):
        for k, v in TABLE2.items():
            assert settings[k] == pytest.approx(v, rel=1e-12), k
        assert (settings["weights"], settings["algo"], settings["adaptive_lr"]) == ("optimal-ess", "geppo", True)
    parser, args = cli.parse_args(["--algo", "ppo"])
    ppo = cli.configure(parser, args)
    assert (ppo.n, ppo.M, ppo.eps, ppo.nu) == (2048, 1, 0.2, [1.0])


def test_geppo_py_runs_in_safe_path_mode(tmp_path):
    """python -P geppo.py (PYTHONSAFEPATH: no script directory on sys.path) finds the
    modules beside it, from any working directory."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-P", os.path.join(HERE, "geppo.py"), "--help"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.startswith("usage: geppo.py"), proc.stderr


def test_a_users_module_shadowing_one_of_geppos_is_named(tmp_path):
    """A user's nets.py ahead on PYTHONPATH (as the installed `geppo` command sees it)
    shadows geppo's own module: importing the package says which file, and what to do."""
    (tmp_path / "nets.py").write_text("x = 1\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), HERE])}
    proc = subprocess.run([sys.executable, "-c", "import geppo_lab.cli"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 1 and proc.stderr.strip().splitlines()[-1] == (
        f"ImportError: the module nets Python finds is {tmp_path / 'nets.py'}, not geppo's own "
        f"({os.path.join(HERE, 'nets.py')}): a file of that name on PYTHONPATH or in the working directory shadows "
        "it; rename that file"), proc.stderr


def add_setting(monkeypatch, comment=True):
    """geppo.Settings with one more field, `window_scale: float = 1.0`, and its ADDED entry: a
    setting added after runs were made, as the next version of geppo.py would add one. comment:
    whether the field has its trailing comment (the flag's --help, cli.SETTING_HELP)."""
    import dataclasses
    added = dataclasses.make_dataclass("Settings", [("window_scale", float, dataclasses.field(default=1.0))],
                                       bases=(geppo.Settings,))
    monkeypatch.setattr(geppo, "Settings", added)
    monkeypatch.setitem(geppo.ADDED, "window_scale", 1.0)
    if comment:
        monkeypatch.setitem(cli.SETTING_HELP, "window_scale", "a setting added after the runs were made")


def test_a_setting_added_after_a_run_was_made_takes_the_value_the_run_used(tmp_path, monkeypatch, capsys):
    """A run made before a Settings field existed still reports, evaluates and resumes once it
    is added (with its geppo.ADDED entry), and so does a shipped run: its config.json and
    checkpoint lack the key, and it takes the value ADDED gives; no message asks to restore
    the files, which are intact."""
    out = run(tmp_path, "before", "--total-steps", "512")
    add_setting(monkeypatch)
    assert "--window-scale" in cli.parse_args([])[0].format_help()
    cli.main(["--report", os.path.join(HERE, "results", "runs", "Hopper-v4__geppo__0")])
    cli.main(["--report", out])
    cli.main(["--evaluate", out, "--episodes", "1"])
    cli.main(["--resume", out, "--total-steps", "768"])
    text = capsys.readouterr()
    assert "restore" not in text.out + text.err and load(out)["steps"] == 768
    assert json.load(open(os.path.join(out, "config.json")))["window_scale"] == 1.0      # recorded from now on


def test_a_setting_without_its_help_comment_still_makes_its_flag(monkeypatch, capsys):
    """A Settings field added without its trailing comment (which cli.SETTING_HELP reads as the
    flag's help) gives a flag all the same, its help saying that the comment is missing, not a
    KeyError from every command."""
    add_setting(monkeypatch, comment=False)
    parser, args = cli.parse_args(["--window-scale", "2"])
    assert args.window_scale == 2.0 and "no comment after its field" in " ".join(parser.format_help().split())
    monkeypatch.delitem(geppo.ADDED, "window_scale")          # the field without its ADDED entry: the message says so
    with pytest.raises(SystemExit):
        cli.main(["--report", os.path.join(HERE, "results", "runs", "Hopper-v4__geppo__0")])
    err = capsys.readouterr().err
    assert "it has no 'window_scale': if that setting was added to geppo.Settings after the run was made, give " \
        "geppo.ADDED the value" in " ".join(err.split())


def test_a_closed_console_is_no_failure_of_the_run(tmp_path):
    """`geppo.py ... | head -2`: the console's pipe closes after two lines; the run trains to
    its end and writes its last checkpoint, exit 0, and --report | head -1 exits 0 too
    (never "cannot write a file of the run", the advice for a full disk)."""
    out = tmp_path / "bp"
    cmd = [sys.executable, os.path.join(HERE, "geppo.py"), "--env", "Pendulum-v1", "--total-steps", "6144", "--n", "512",
           "--minibatches", "4", "--epochs", "1", "--checkpoint-every", "4096", "--out", str(out)]
    for argv in (cmd, [sys.executable, os.path.join(HERE, "geppo.py"), "--report", str(out)]):
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        proc.stdout.readline()
        proc.stdout.close()                      # the reader is gone, as `| head -1` leaves it
        err = proc.stderr.read()
        assert proc.wait(timeout=300) == 0 and "cannot write" not in err, err
        assert int(load(str(out))["steps"]) == 6144
