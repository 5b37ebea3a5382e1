"""envs.py: making an env (an id, module:EnvId, kwargs), the checked env the loop
steps, an env's saved position, the camera, evaluations, and every way an env
can misbehave, named with the env, the step and what to do."""
import importlib.util
import json
import math
import os
import re
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import geppo_lab
from geppo_lab import agent
from geppo_lab import cli
from geppo_lab import envs
import geppo
from geppo_lab import runs

from geppo_lab.tests.helpers import HERE, SMOKE, run, read_log, load, ENV_MODULE, HOSTILE_RUN, files_of


class Poisoned(gym.Wrapper):
    """Returns a NaN observation or an infinite reward at one environment step, or
    (what = "reset") a NaN observation from the first reset after that step."""
    def __init__(self, env, at, what):
        super().__init__(env)
        self.t, self.at, self.what, self.reset_after = 0, at, what, None

    def reset(self, **kwargs):
        o, info = self.env.reset(**kwargs)
        if self.what == "reset" and self.t >= self.at and self.reset_after is None:
            self.reset_after, o = self.t, o * np.nan
        return o, info

    def step(self, action):
        o, r, term, trunc, info = self.env.step(action)
        self.t += 1
        if self.t == self.at and self.what != "reset":
            o, r = (o * np.nan, r) if self.what == "observation" else (o, math.inf)
        return o, r, term, trunc, info


@pytest.mark.parametrize("at, what", [(1, "reward"), (100, "observation"), (700, "reward"), (900, "observation"),
                                      (600, "reset")])
def test_a_non_finite_env_output_stops_the_run_and_no_checkpoint_holds_it(tmp_path, monkeypatch, at, what):
    """An env that returns NaN or inf once: the run stops naming the env, the step and
    the quantity, before it reaches the normalisers; any checkpoint left is finite."""
    real, made = envs.make_env, []
    monkeypatch.setattr(runs, "make_env", lambda *a, **kw: made.append(Poisoned(real(*a, **kw), at, what)) or made[-1])
    out = str(tmp_path / "p")
    with pytest.raises(FloatingPointError) as e:
        cli.main(SMOKE + ["--total-steps", "2048", "--checkpoint-every", "256", "--out", out])
    if what == "reset":                                      # named by the step that ended the episode
        at = made[-1].reset_after
        assert f"returned a non-finite observation of the reset after it at environment step {at}:" in str(e.value)
    else:
        assert f"Hopper-v4 returned a non-finite {what} at environment step {at}:" in str(e.value)
    ckpt = os.path.join(out, "checkpoint.npz")
    if at == 1:                                              # the step that checks the env, before anything is written
        assert "nothing was written" in str(e.value) and not os.path.exists(out)
    elif at <= 256:                                          # in the warm-up: no checkpoint was ever written
        assert "no checkpoint was written" in str(e.value) and not os.path.exists(ckpt)
    else:
        assert f"the last good checkpoint is {ckpt}" in str(e.value)
        c = load(out)
        assert all(np.isfinite(x).all() for x in c.values() if x.dtype.kind == "f")
        assert int(c["steps"]) == (at - 1) // 256 * 256        # the batch before the bad step
        monkeypatch.setattr(runs, "make_env", real)
        cli.main(["--resume", out])                          # and a resume with a sound env goes on


def test_an_env_that_fails_in_training_names_the_step_and_how_to_go_on(tmp_path, count_env, capsys):
    """An exception from env.step, or an observation of the wrong shape, mid-run: an
    error naming the env, the step and the cause, and the checkpoint to --resume from,
    not a traceback from inside the env or NumPy. Failing in the warm-up, before the first
    checkpoint, it leaves config.json alone, and the same command then starts afresh."""
    argv = ["--env", count_env, "--total-steps", "1536", "--checkpoint-every", "256"]
    for kwargs, cause in (('{"fail_at": 600}', "at environment step 600: RuntimeError: the simulation diverged"),
                          ('{"bad_obs_at": 700}', "at environment step 700: ValueError: an observation of shape (1,), "
                                                  "where its observation_space has (3,)")):
        out = str(tmp_path / kwargs[2:6])
        with pytest.raises(SystemExit) as e:
            cli.main(SMOKE + argv + ["--env-kwargs", kwargs, "--out", out])
        assert f"error: {count_env} failed {cause}" in str(e.value.code)
        assert str(e.value.code).endswith(f"the last good checkpoint is {out}/checkpoint.npz: fix the env, then "
                                          f"continue with {runs.geppo_command('--resume', out)}")
        assert load(out)["steps"] == 512 and len(read_log(out)) == 1       # what came before is whole
    out = str(tmp_path / "warm")
    command = SMOKE + argv + ["--env-kwargs", '{"fail_at": 100}', "--out", out]
    with pytest.raises(SystemExit, match="failed at environment step 100: .*run the command again"):
        cli.main(command)
    assert os.listdir(out) == ["config.json"]
    with pytest.raises(SystemExit, match="stopped before its first checkpoint, so there is nothing to continue"):
        cli.main(["--resume", out])
    capsys.readouterr()
    cli.main([*command[:-4], "--out", out])                            # the same run without the failure
    assert "held config.json of a run that stopped before its first checkpoint; starting afresh" in \
        capsys.readouterr().out
    assert load(out)["steps"] == 1536
    with pytest.raises(SystemExit, match="in an evaluation episode: RuntimeError: the simulation diverged"):
        envs.evaluate(envs.make_env(count_env, {"fail_at": 5}), lambda o: np.zeros(2), 1, 0)
    inner = envs.make_env(count_env, {"fail_at": 5}).unwrapped
    inner.spec = None                                     # an env made without gym.make: named by its own class
    with pytest.raises(SystemExit, match="^error: CountEnv failed in an evaluation episode"):
        envs.evaluate(gym.wrappers.TimeLimit(inner, 10), lambda o: np.zeros(2), 1, 0)
    with pytest.raises(SystemExit) as e:                 # an evaluation in training: the run's checkpoint to go on from
        cli.main(SMOKE + ["--env", count_env, "--env-kwargs", '{"fail_seed": 1000005}', "--eval-every", "512",
                            "--total-steps", "1536", "--checkpoint-every", "256", "--out", str(tmp_path / "ev")])
    assert f"error: {count_env} failed in an evaluation episode: RuntimeError" in str(e.value.code)
    assert f"then continue with {runs.geppo_command('--resume', str(tmp_path / 'ev'))}" in str(e.value.code)


def test_an_unknown_id_of_a_users_module_is_named_as_such(tmp_path, count_env, capsys):
    """module:EnvId where the module imports but registers no EnvId: the ids it does
    register are suggested, never Gymnasium's own under the module's name; the file
    imported is named, and one of geppo's own modules (nets, weights, ...), which
    shadows a user's module of that name, is said to be one."""
    module = count_env.split(":")[0]
    for env_id, message in ((f"{module}:CountEnvv-v0", f"Did you mean {count_env}?"),
                            (f"{module}:Nothing-v0", f"The module {module} ({tmp_path / module}.py) was imported, "
                                                     "but registers no env of that name"),
                            ("nets:MyEnv-v0", f"nets is the name of one of geppo's own modules "
                                              f"({os.path.join(HERE, 'nets.py')}), which was imported instead of "
                                              "yours: rename your module")):
        with pytest.raises(SystemExit, match=re.escape(message)):
            cli.main(SMOKE + ["--env", env_id, "--out", str(tmp_path / "x")])


def test_a_namespaced_id_whose_module_is_not_imported_names_the_id_that_imports_it(tmp_path, monkeypatch):
    """dm_control/cartpole-swingup-v0 is registered by shimmy when imported, which gym.make
    does not do for a bare id: the message gives shimmy:dm_control/..., and says what to
    install while shimmy is missing; a module named as its namespace the same. Here a
    fake shimmy in tmp_path registers the id (shimmy need not be installed)."""
    import importlib
    if any(k.startswith(("dm_control/", "myspace/")) for k in gym.registry):
        pytest.skip("a dm_control/ id is registered already: the namespace is known here")
    monkeypatch.syspath_prepend(str(tmp_path))
    env_id = "dm_control/cartpole-swingup-v0"
    if importlib.util.find_spec("shimmy") is None:
        with pytest.raises(SystemExit, match=re.escape(f"registered by the module shimmy when imported: pip install "
                                                       f"'shimmy[dm-control]', then give shimmy:{env_id}")):
            envs.make_env(env_id)
    for module, namespaced in (("shimmy", env_id), ("myspace", "myspace/Thing-v0")):
        (tmp_path / f"{module}.py").write_text(ENV_MODULE.replace("ENV_ID", namespaced))
        importlib.invalidate_caches()

        def fresh():              # as in a new process: the module not imported, its id not registered
            gym.registry.pop(namespaced, None)
            sys.modules.pop(module, None)
        try:
            fresh()
            with pytest.raises(SystemExit, match=re.escape(f"The module {module} registers the namespace "
                                                           f"{namespaced.split('/')[0]} when imported, which gym.make "
                                                           f"does not do by itself: give {module}:{namespaced}")):
                envs.make_env(namespaced)
            typo = namespaced.replace("-v0", "x-v0")
            fresh()
            with pytest.raises(SystemExit, match=re.escape(f"did you mean {module}:{namespaced}?")):
                envs.make_env(typo)
            with pytest.raises(SystemExit, match=re.escape(f"Did you mean {module}:{namespaced}?")):
                envs.make_env(typo)                        # the module imported now: the id still names it
            fresh()
            assert envs.make_env(f"{module}:{namespaced}").observation_space.shape == (3,)     # the id it gave
        finally:
            fresh()
    with pytest.raises(SystemExit, match=re.escape("(Namespace nowhere not found.")):           # Gymnasium's own
        envs.make_env("nowhere/Thing-v0")


def test_own_env_by_module_env_id_with_env_kwargs(tmp_path, count_env, capsys):
    """--env module:EnvId imports the module that registers EnvId; --env-kwargs reach
    gym.make; config.json records both and --evaluate and --report use them again."""
    out = run(tmp_path, "own", "--env", count_env, "--env-kwargs", '{"length": 50}', "--total-steps", "768")
    cfg = json.load(open(os.path.join(out, "config.json")))
    assert (cfg["env"], cfg["env_kwargs"], cfg["resume_exact"]) == (count_env, {"length": 50}, False)
    returns = {float(r["return_mean"]) for r in read_log(out) if r["return_mean"]}
    assert returns == {50.0}                                 # episodes of 50 steps: the env's default is 100
    capsys.readouterr()
    cli.main(["--evaluate", out, "--episodes", "2"])
    printed = capsys.readouterr().out
    assert "return 50.0 +- 0.0 over 2 episodes" in printed and "stopped at" not in printed   # ended by the env
    assert '{"length": 50}' in cli.main(["--report", out])[0]
    typo = count_env.replace("CountEnv", "CountEnf")          # the hint keeps the module, which a new process needs
    cases = [(["--env", typo], f"unknown environment '{typo}'. Did you mean {count_env}"),
             (["--env", count_env, "--env-kwargs", '{"lenght": 5}'], "could not create"),
             (["--env", count_env, "--env-kwargs", "{length: 5}"], "--env-kwargs: not JSON"),
             (["--env", count_env, "--env-kwargs", "[5]"], "is not a JSON object"),
             (["--env", "nomodule:CountEnv-v0"], "PYTHONPATH")]
    for argv, message in cases:
        with pytest.raises(SystemExit) as e:
            cli.main(argv + ["--out", str(tmp_path / "bad")])
        assert message in str(e.value.code) + capsys.readouterr().err, argv
        assert not os.path.exists(tmp_path / "bad")


def test_dict_observations_are_flattened(tmp_path, count_env):
    """A Dict of Boxes trains on Gymnasium's flattening (keys sorted, entries raveled);
    the saved agent takes the env's dict as it comes, or the flattened vector."""
    import gymnasium as gym
    out = run(tmp_path, "dict", "--env", count_env, "--env-kwargs", '{"obs": "dict"}', "--total-steps", "768")
    c = load(out)
    assert c["obs_stats_mean"].shape == (5,) and c["dict_keys"].tolist() == ["a", "z"]
    env = gym.make(count_env, obs="dict")                      # the env itself, not flattened: it gives dicts
    o, _ = env.reset(seed=0)
    flat = gym.spaces.flatten(env.observation_space, o)
    np.testing.assert_array_equal(flat, np.concatenate([o["a"].ravel(), [o["z"]]]))
    act = geppo_lab.load_policy(out)
    np.testing.assert_array_equal(act(o), act(flat))
    assert not np.array_equal(act(o), act(flat + 1))


def test_an_env_whose_position_cannot_be_saved_resumes_from_a_fresh_episode(tmp_path, count_env, capsys):
    """CountEnv's step count cannot be saved: the run says so before it trains, its
    checkpoint holds all else, and a resume (in a new process, which imports the
    module again) goes on from a fresh episode: no row lost or repeated, the cut
    episode not counted, V-trace stopped at the cut, and config.json and the console say so."""
    kw = ["--env", count_env, "--env-kwargs", '{"length": 384}']
    whole = run(tmp_path, "whole", *kw, "--total-steps", "1536")
    part = run(tmp_path, "part", *kw, "--total-steps", "1024")
    printed = capsys.readouterr().out
    assert printed.index("note: the position of") < printed.index("logging to")   # said before training
    assert "not bit-for-bit" in json.load(open(os.path.join(part, "config.json")))["resume_note"]
    c = load(part)
    assert not [k for k in c if k.startswith("env_")]
    assert {"theta", "phi", "adam_m", "obs_stats_mean", "obs_stats_var", "G_stats_var", "rng", "buf_s", "ep_ret"} <= set(c)
    child = [sys.executable, "geppo.py", "--resume", part, "--total-steps", "1536"]
    lost = subprocess.run(child, cwd=HERE, capture_output=True, text=True)       # without the module's directory
    assert lost.returncode != 0 and "PYTHONPATH" in lost.stderr, lost.stderr
    proc = subprocess.run(child, cwd=HERE, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "resume at step 1,024" in proc.stdout and "not bit-for-bit" in proc.stdout
    assert json.load(open(os.path.join(part, "config.json")))["inexact_resumes"] == [1024]
    rows, ref = read_log(part), read_log(whole)
    assert [r["update"] for r in rows] == ["1", "2", "3", "4", "5"]
    assert [r["steps"] for r in rows] == [r["steps"] for r in ref] and rows[:3] == ref[:3]
    # Episodes end at steps 384, 768, 1152, 1536 in the whole run; the resumed one cuts the
    # third at 1024, 256 steps in, and its fresh episode ends at 1408, both returning 384.
    assert [r["episodes"] for r in ref] == ["1", "2", "2", "3", "4"]
    assert [r["episodes"] for r in rows] == ["1", "2", "2", "2", "3"]
    assert {r["return_mean"] for r in rows if r["return_mean"]} == {"384"}
    # the saved buffer holds steps 769-1536: episode ends (and the cut, at 1024) by row
    assert np.flatnonzero(load(whole)["buf_done"]).tolist() == [1152 - 769, 1536 - 769]
    assert np.flatnonzero(load(part)["buf_done"]).tolist() == [1024 - 769, 1408 - 769]


def test_evaluate_caps_an_endless_episode_and_checks_the_checkpoint(tmp_path, count_env, capsys):
    """On an env with no time limit, --evaluate stops each episode at EVAL_CAP steps and
    says so; a checkpoint without a policy, or of another env's size, is a message."""
    out = run(tmp_path, "endless", "--env", count_env, "--env-kwargs", '{"length": 1000000000}', "--total-steps", "768")
    capsys.readouterr()
    cli.main(["--evaluate", out, "--episodes", "1"])
    assert "return 1000.0 +- 0.0 over 1 episode (mean action); the env has no time limit, and 1 of them stopped " \
           "at 1,000 steps" in capsys.readouterr().out
    c = load(out)
    ckpt = os.path.join(out, "checkpoint.npz")
    np.savez(ckpt, **{k: v for k, v in c.items() if k != "theta"})
    with pytest.raises(SystemExit, match="does not hold a policy \\(no 'theta'\\)"):
        cli.main(["--evaluate", out])
    np.savez(ckpt, **{**c, "obs_stats_mean": np.zeros(5), "obs_stats_var": np.ones(5)})
    with pytest.raises(SystemExit, match="does not hold a policy of config.json's hidden_pi"):
        cli.main(["--evaluate", out])
    hopper = run(tmp_path, "hopper", "--total-steps", "768")
    cfg = json.load(open(os.path.join(hopper, "config.json")))
    json.dump({**cfg, "env": "Hopper-v5"}, open(os.path.join(hopper, "config.json"), "w"))     # the same sizes
    with pytest.raises(SystemExit, match='says env = "Hopper-v5", but the run was made with "Hopper-v4" .*restore '
                                         'config.json'):
        cli.main(["--evaluate", hopper])
    json.dump({**cfg, "env": "Walker2d-v4"}, open(os.path.join(hopper, "config.json"), "w"))
    older = {k: v for k, v in load(hopper).items() if k not in ("gym_id", "settings", "spaces")}   # an early version's
    np.savez(os.path.join(hopper, "checkpoint.npz"), **older)
    with pytest.raises(SystemExit, match=re.escape(f"Walker2d-v4 has the observation space Box(-inf, inf, (17,), "
                                                   f"float64), and the run in {hopper} was made with Box((11,))")):
        cli.main(["--evaluate", hopper])


@pytest.mark.parametrize("kwargs, message", [
    ({"obs": "image"}, "Box(0, 255, (8, 8, 3), uint8)"),
    ({"obs": "box2d"}, "observations in one vector, a 1-D Box, or a Dict of Boxes"),
    ({"obs": "dict_image"}, "observations in one vector, a 1-D Box, or a Dict of Boxes"),
    ({"action_shape": [2, 2]}, "continuous (Box) actions in one vector, a 1-D Box"),
])
def test_envs_it_cannot_train_are_refused_before_anything_is_written(tmp_path, count_env, kwargs, message):
    with pytest.raises(SystemExit) as e:
        cli.main(["--env", count_env, "--env-kwargs", json.dumps(kwargs), "--out", str(tmp_path / "bad")])
    assert message in str(e.value.code)
    assert not os.path.exists(tmp_path / "bad")



def test_an_integer_box_action_space_is_refused(tmp_path):
    """A Box of integers would be sent the Gaussian's float actions: refused like a
    discrete space, before anything is written."""
    class IntActions(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        action_space = gym.spaces.Box(-3, 3, (1,), np.int64)
    gym.register(id="R5IntActions-v0", entry_point=IntActions)
    try:
        with pytest.raises(SystemExit, match="of int64 actions; GePPO here needs continuous actions, a Box of floats"):
            cli.main(["--env", "R5IntActions-v0", "--n", "256", "--total-steps", "512", "--out", str(tmp_path / "i")])
        assert not os.path.exists(tmp_path / "i")
    finally:
        gym.registry.pop("R5IntActions-v0", None)

@pytest.mark.filterwarnings("ignore:.*is out of date")
def test_a_video_films_through_the_models_tracking_camera():
    """HalfCheetah's default view stays where the cheetah started, which leaves it within
    two seconds: a video renders through the model's camera 'track' (mode trackcom, as in
    each of Gymnasium's locomotion tasks), unless the env has none or env_kwargs choose
    one. Training makes the env as before. No OpenGL context is needed to see it."""
    import mujoco
    env = envs.make_env("HalfCheetah-v4", render_mode="rgb_array")
    u = env.unwrapped
    assert u.camera_name == "track" and u.mujoco_renderer.camera_id == \
        mujoco.mj_name2id(u.model, mujoco.mjtObj.mjOBJ_CAMERA, "track") >= 0
    assert envs.tracking_camera(env) == {"camera_name": "track"}
    for env_id in ("Hopper-v4", "Walker2d-v4", "Swimmer-v4", "Ant-v5", "Humanoid-v5"):
        assert envs.make_env(env_id, render_mode="rgb_array").unwrapped.camera_name == "track", env_id
    assert envs.make_env("HalfCheetah-v4").unwrapped.camera_name is None                # training: no camera asked
    assert envs.make_env("HalfCheetah-v4", {"camera_id": -1}, render_mode="rgb_array").unwrapped.camera_id == -1
    pendulum = envs.make_env("InvertedPendulum-v4", render_mode="rgb_array")             # its model has no camera
    assert envs.tracking_camera(pendulum) == {} and pendulum.unwrapped.camera_name is None
    assert envs.tracking_camera(envs.make_env("Pendulum-v1")) == {}                     # no MuJoCo model at all


def test_a_renderer_that_needs_a_package_says_install_it():
    """Classic control draws with pygame: without it, the advice is to install it, not MUJOCO_GL."""
    if importlib.util.find_spec("pygame"):
        pytest.skip("pygame is installed here, so Pendulum renders")
    env = envs.make_env("Pendulum-v1", render_mode="rgb_array")
    with pytest.raises(SystemExit, match="could not render Pendulum-v1 .*pygame.*; install what it names$"):
        envs.check_renders(env, "Pendulum-v1", "python geppo.py ...")


@pytest.mark.filterwarnings("ignore:.*without specifying any render mode")
def test_a_render_that_gives_no_image_is_named():
    env = envs.make_env("Pendulum-v1")                  # no render_mode: render() gives None
    with pytest.raises(SystemExit, match=r"could not render Pendulum-v1 \(render\(\) gave None\); its render\(\) must "
                                         r"return an RGB image in render_mode 'rgb_array'"):
        envs.check_renders(env, "Pendulum-v1", "python geppo.py ...")


def test_an_env_returning_one_array_it_changes_trains_as_one_returning_fresh_arrays(tmp_path, hostile):
    """The stored s must be the observation the action was taken in, not the next one
    that the env wrote into the same array: the run is that of an env returning copies."""
    fresh, alias = (str(tmp_path / x) for x in ("fresh", "alias"))
    cli.main(["--env", hostile[0], *HOSTILE_RUN, "--total-steps", "1024", "--out", fresh])
    cli.main(["--env", hostile[0], "--env-kwargs", '{"alias": true}', *HOSTILE_RUN, "--total-steps", "1024",
              "--out", alias])
    assert read_log(alias) == read_log(fresh)
    a, f = load(alias), load(fresh)
    assert all(np.array_equal(a[k], f[k]) for k in ("theta", "phi", "buf_s", "buf_s2", "o"))
    assert not np.array_equal(a["buf_s"], a["buf_s2"])


def test_a_stateful_wrapper_makes_a_resume_inexact(tmp_path, hostile, capsys):
    """Saveability is judged on the whole wrapper chain: a classic-control env inside a
    wrapper with its own random stream cannot be resumed bit for bit, and says so."""
    import gymnasium as gym
    assert envs.env_state_saveable(gym.make("Pendulum-v1"))
    assert not envs.env_state_saveable(envs.make_env(hostile[1]))
    out = str(tmp_path / "noisy")
    cli.main(["--env", hostile[1], *HOSTILE_RUN, "--total-steps", "768", "--out", out])
    cfg = json.load(open(os.path.join(out, "config.json")))
    assert cfg["resume_exact"] is False and "cannot be saved" in cfg["resume_note"]


def test_an_evaluation_that_meets_a_nan_stops_with_a_message(tmp_path, hostile):
    """A NaN reward while evaluating: --evaluate and a run's --eval-every both stop, naming
    the env and the evaluation, instead of logging a return of nan."""
    kwargs = ["--env-kwargs", json.dumps({"nan_reward_after_seed": 10**6})]
    out = str(tmp_path / "e")
    with pytest.raises(FloatingPointError, match="non-finite reward in an evaluation episode"):
        cli.main(["--env", hostile[0], *kwargs, *HOSTILE_RUN, "--total-steps", "1024", "--eval-every", "512",
                  "--episodes", "1", "--out", out])
    assert "eval_return" in open(os.path.join(out, "progress.csv")).readline() and "nan" not in \
        open(os.path.join(out, "progress.csv")).read()
    with pytest.raises(FloatingPointError, match="non-finite reward in an evaluation episode"):
        cli.main(["--evaluate", out, "--episodes", "1"])


def test_an_env_that_calls_sys_exit_is_named_with_the_step_and_the_checkpoint(tmp_path, hostile):
    out = str(tmp_path / "x")
    with pytest.raises(SystemExit) as e:
        cli.main(["--env", hostile[0], "--env-kwargs", '{"exit_at": 600}', *HOSTILE_RUN, "--total-steps", "2048",
                  "--out", out])
    message = str(e.value.code)
    assert e.value.code != 3 and "failed at environment step 600" in message
    assert "sys.exit(3)" in message and f"--resume {out}" in message


def test_the_first_reset_is_checked_too(tmp_path, hostile):
    with pytest.raises(SystemExit, match=r"an observation of a reset of shape \(5,\), where its observation_space "
                                         r"has \(3,\)"):
        cli.main(["--env", hostile[0], "--env-kwargs", '{"reset_shape": [5]}', *HOSTILE_RUN, "--out",
                  str(tmp_path / "r")])


def test_a_renderer_that_fails_half_made_says_its_error_alone(monkeypatch):
    """A renderer whose constructor fails leaves an object whose __del__ fails too
    (Gymnasium's OffScreenViewer without OSMesa): only the message is shown."""
    class HalfMade:
        def __init__(self):
            raise RuntimeError("no OpenGL context")

        def __del__(self):
            self.context.free()                               # never set: AttributeError, "Exception ignored"

    class Unrendered(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(2), {}

        def render(self):
            return HalfMade()
    ignored = []                                              # what Python would print as "Exception ignored in"
    monkeypatch.setattr(sys, "unraisablehook", ignored.append)
    with pytest.raises(SystemExit, match="could not render Unrendered .*RuntimeError: no OpenGL context"):
        envs.check_renders(Unrendered(), "Unrendered", "python geppo.py ...")
    import gc
    gc.collect()
    assert ignored == [] and sys.unraisablehook == ignored.append


@pytest.mark.parametrize("kwargs, message", [
    ({"ragged": True}, "ValueError: setting an array element with a sequence"),
    ({"complex": True}, "an observation of dtype complex128, where its observation_space has real numbers"),
    ({"huge_reward": True}, "TypeError: a reward of type int and shape ()"),
])
def test_an_env_returning_what_cannot_be_a_number_is_named(tmp_path, kwargs, message, monkeypatch):
    class Odd(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(2), {}

        def step(self, action):
            o = [1.0, [2, 3]] if kwargs.get("ragged") else np.array([1j, 0]) if kwargs.get("complex") else np.zeros(2)
            return o, 10**400 if kwargs.get("huge_reward") else 0.0, False, False, {}
    env = envs.CheckedEnv(Odd(), "Odd-v0")
    env.reset(seed=0)
    with pytest.raises(SystemExit, match=re.escape(message)):
        env.step(np.zeros(1))


def test_the_checks_fast_path_passes_what_the_full_checks_pass():
    """A float64 observation of the space's shape and a float reward take CheckedEnv.step's
    fast path: still a copy, still checked for NaN and inf, and a sum that overflows from
    finite entries passes; a float32 observation and an int reward take the full checks."""
    class Plain(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        o, rew = np.zeros(2), 0.0

        def reset(self, *, seed=None, options=None):
            return self.o, {}

        def step(self, action):
            return self.o, self.rew, False, False, {}
    env = envs.CheckedEnv(Plain(), "Plain-v0")
    env.reset(seed=0)
    passing = [(np.array([1e308, 1e308]), 1.5), (np.array([1.0, -0.0], np.float32), 3),
               (np.array([-0.0, 2]), np.float32(2))]
    for o, rew in passing:
        env.env.o, env.env.rew = o, rew
        got = env.step(np.zeros(1))
        assert got[0] is not o and got[0].dtype == np.float64 and got[1] is rew
        np.testing.assert_array_equal(got[0], o)
        assert (np.signbit(got[0]) == np.signbit(o)).all()          # a copy bit for bit, -0.0 kept
    for o, rew, what in [(np.array([0.0, np.nan]), 0.0, "observation"), (np.zeros(2), -math.inf, "reward"),
                         (np.array([np.inf, -np.inf]), 0.0, "observation")]:
        env.env.o, env.env.rew = o, rew
        with pytest.raises(FloatingPointError, match=f"Plain-v0 returned a non-finite {what} at environment step"):
            env.step(np.zeros(1))

    env.env.o, env.env.rew = np.zeros(1), 0.0          # float64, as the fast path takes, but of another shape
    with pytest.raises(SystemExit, match=re.escape("an observation of shape (1,), where its observation_space has (2,)")):
        env.step(np.zeros(1))


def test_a_failure_after_a_resume_is_named_at_the_runs_environment_step(tmp_path, count_env, monkeypatch):
    """A resume at step 512 counts on from there: an env failing 100 steps later is named
    at environment step 612, not at 100."""
    out = run(tmp_path, "r", "--env", count_env, "--total-steps", "512")
    module = sys.modules[count_env.split(":")[0]]
    init = module.CountEnv.__init__

    def failing(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.fail_at = 100                              # the 100th step of the env the resume makes
    monkeypatch.setattr(module.CountEnv, "__init__", failing)
    with pytest.raises(SystemExit, match="failed at environment step 612: RuntimeError"):
        cli.main(["--resume", out, "--total-steps", "1024"])


def test_each_known_warning_of_making_an_env_is_printed_once_a_run(tmp_path):
    """A HalfCheetah-v4 run makes its env three times (checked, trained on, evaluated on):
    Gymnasium's 'out of date' and MuJoCo's 'settotalmass' come once each, and nothing
    else comes before the run's first line."""
    proc = subprocess.run([sys.executable, os.path.join(HERE, "geppo.py"), "--env", "HalfCheetah-v4", "--n", "256",
                           "--minibatches", "4", "--epochs", "1", "--total-steps", "512", "--eval-every", "256",
                           "--episodes", "1", "--out", str(tmp_path / "hc")], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.count("is out of date") == 1 and proc.stderr.count("'settotalmass' is deprecated") == 1
    assert [line for line in proc.stderr.splitlines() if line.strip()
            and "is out of date" not in line and "settotalmass" not in line and "logger.deprecation(" not in line] == []
    assert proc.stdout.startswith("geppo on HalfCheetah-v4")


@pytest.mark.parametrize("odd, at, message", [
    ("reset_values", None, "at environment step 50: TypeError: env.reset() returned 3 values, where Gymnasium's API "
                           "has 2"),
    ("step_values", 600, "at environment step 600: TypeError: env.step() returned 4 values, where Gymnasium's API "
                         "has 5")])
def test_an_env_returning_the_wrong_number_of_values_is_named(tmp_path, hostile, odd, at, message):
    """reset() or step() returning more or fewer values than Gymnasium's API, at any
    call and not only the first: the env, the step and the count are named, never a
    'too many values to unpack' from inside the checked env."""
    out = str(tmp_path / "odd")
    with pytest.raises(SystemExit) as e:
        cli.main(["--env", hostile[0], "--env-kwargs", json.dumps({"odd": odd, "odd_at": at}), *HOSTILE_RUN,
                  "--total-steps", "1024", "--out", out])
    assert f"error: {hostile[0]} failed {message}" in str(e.value.code)
    assert str(e.value.code).endswith(runs.geppo_command("--resume", out) if at else "run the command again")


def test_an_env_whose_close_fails_is_named_before_anything_is_written(tmp_path, hostile, capsys):
    """An env whose close() raises, met where the env is first made and stepped (a run,
    a sweep's check of its settings): a message naming the env and close(), not a traceback."""
    out = str(tmp_path / "c")
    kwargs = ["--env-kwargs", '{"odd": "close"}']
    with pytest.raises(SystemExit) as e:
        cli.main(["--env", hostile[0], *kwargs, *HOSTILE_RUN, "--out", out])
    assert f"error: {hostile[0]} failed in close(): RuntimeError: the viewer was never opened" in str(e.value.code)
    assert not os.path.exists(out)
    from geppo_lab import sweep
    with pytest.raises(SystemExit):
        sweep.main(["--envs", hostile[0], "--algos", "ppo", "--seeds", "0", "--root", str(tmp_path), "--dry-run",
                    "--", *kwargs])
    assert f"the runs of {hostile[0]} ppo: {hostile[0]} failed in close()" in capsys.readouterr().err


def test_any_exception_from_the_env_is_named_and_a_ctrl_c_keeps_its_meaning(tmp_path, hostile):
    """A BaseException that is neither an Exception nor SystemExit (GeneratorExit) from
    step() is the env's failure, named; a KeyboardInterrupt is a Ctrl-C wherever it
    comes from: the run aborts, with the command that resumes it."""
    out = str(tmp_path / "g")
    with pytest.raises(SystemExit) as e:
        cli.main(["--env", hostile[0], "--env-kwargs", '{"odd": "GeneratorExit", "odd_at": 600}', *HOSTILE_RUN,
                  "--total-steps", "1024", "--out", out])
    assert f"error: {hostile[0]} failed at environment step 600: GeneratorExit" in str(e.value.code)
    out = str(tmp_path / "k")
    with pytest.raises(SystemExit) as e:
        cli.run(["--env", hostile[0], "--env-kwargs", '{"odd": "KeyboardInterrupt", "odd_at": 600}', *HOSTILE_RUN,
                 "--total-steps", "1024", "--out", out])
    assert e.value.code == "aborted; continue with: " + runs.geppo_command("--resume", out)


def test_an_env_out_of_memory_is_named_with_the_step_and_what_a_resume_can_do(tmp_path, hostile, monkeypatch):
    """A MemoryError inside the env names the env and the step, and the command that
    resumes; out of memory outside the env, a resume is told to free memory: it cannot
    change --n, --B or the network sizes, which are the run's."""
    out = str(tmp_path / "m")
    with pytest.raises(SystemExit) as e:
        cli.main(["--env", hostile[0], "--env-kwargs", '{"odd": "MemoryError", "odd_at": 600}', *HOSTILE_RUN,
                  "--total-steps", "1024", "--out", out])
    message = str(e.value.code)
    assert f"error: {hostile[0]} failed at environment step 600: MemoryError" in message and "--n" not in message
    assert message.endswith("continue with " + runs.geppo_command("--resume", out))
    monkeypatch.setattr(geppo, "update", lambda *a: (_ for _ in ()).throw(MemoryError()))
    with pytest.raises(SystemExit) as e:
        cli.run(["--resume", out])
    message = str(e.value.code)
    assert message.startswith("error: out of memory") and "lower --n" not in message
    assert "a resume keeps the run's --n, --B and network sizes" in message
    assert "continue with " + runs.geppo_command("--resume", out) in message


def test_a_resume_and_an_evaluation_refuse_an_env_whose_spaces_changed(tmp_path, hostile, monkeypatch, capsys):
    """An env that reads its action bounds from outside its kwargs (here the environment):
    the spaces a run was made with are part of what it is, so a resume and --evaluate
    on other bounds stop, naming both, and the checkpoint keeps the run's own."""
    out = str(tmp_path / "w")
    cli.main(["--env", hostile[0], "--env-kwargs", '{"width_var": "DRIFT_WIDTH"}', *HOSTILE_RUN, "--total-steps", "768",
              "--out", out])
    before = files_of(out)
    monkeypatch.setenv("DRIFT_WIDTH", "4.0")                 # bounds of +-2, where the run had +-1
    for argv in (["--resume", out, "--total-steps", "1024"], ["--evaluate", out]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        message = str(e.value.code)
        assert f"{hostile[0]} has the action space Box(-2.0, 2.0, (2,), float32), and the run in {out} was made with " \
               "Box(-1.0, 1.0, (2,), float32)" in message, argv
    assert files_of(out) == before
    monkeypatch.delenv("DRIFT_WIDTH")
    cli.main(["--resume", out, "--total-steps", "1024"])        # the env as the run had it: it goes on
    np.testing.assert_array_equal(load(out)["act_high"], [1.0, 1.0])
