"""What several test files share (test_geppo.py at the root too): the paths, small
networks, whole runs of a few updates, a user's env module (count_env) and
misbehaving envs (hostile), the fixtures conftest.py hands to pytest, fake runs for
tables, plot and sweep, and the draws of a few seeds enumerated."""
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")      # as geppo.py sets them, before numpy loads BLAS: runs made in this
                                          # process and in child processes then compute alike
import csv
import inspect
import itertools
import json
import sys
import time

import numpy as np
import pytest

from geppo_lab import cli
import nets
from geppo_lab import rundir

HERE = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # the repository: geppo.py, README.md, docs/




def snapshot(x):
    """A deep copy of arrays and of lists, tuples and dicts of them; other values as they are."""
    if isinstance(x, np.ndarray):
        return x.copy()
    if isinstance(x, (list, tuple)):
        return type(x)(snapshot(e) for e in x)
    if isinstance(x, dict):
        return {k: snapshot(v) for k, v in x.items()}
    return x


def record(monkeypatch, module, name):
    """Replace module.name by a wrapper that calls the original and appends, per call,
    its arguments by name as they came in ("in") and as the call left them ("after":
    gradients are written in place), and its result ("out"), to the list returned."""
    real = getattr(module, name)
    signature = inspect.signature(real)
    calls = []

    def wrapper(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)
        before = snapshot(bound.arguments)
        out = real(*args, **kwargs)
        calls.append({"in": before, "after": snapshot(bound.arguments), "out": snapshot(out)})
        return out
    monkeypatch.setattr(module, name, wrapper)
    return calls


def tool(name):
    """A tool of the package as the README runs it, python -m geppo_lab.NAME."""
    return [sys.executable, "-m", f"geppo_lab.{name}"]


def repo_env(env=None, **extra):
    """os.environ (or env) with the repository first on PYTHONPATH, so that a child finds
    the package from any directory whether or not it is installed; extra: more variables."""
    env = {**(os.environ if env is None else env), **extra}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (HERE, env.get("PYTHONPATH")) if p)
    return env


SMOKE = ["--env", "Hopper-v4", "--n", "256", "--minibatches", "8", "--epochs", "2", "--seed", "3"]


def run(tmp_path, name, *extra):
    out = str(tmp_path / name)
    cli.main(SMOKE + ["--out", out, *extra])
    return out


def read_log(out, drop_time=True):
    with open(os.path.join(out, "progress.csv")) as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in r.items() if not (drop_time and k in rundir.TIME_COLUMNS)} for r in rows]


def load(out):
    return rundir.load_checkpoint(os.path.join(out, "checkpoint.npz"))


def wait_for(proc, ready, seconds, what):
    """Poll until ready() or the deadline; past it, stop the child and fail saying
    it was too slow to start (a loaded machine), not that the signal went wrong."""
    deadline = time.time() + seconds
    while not ready():
        if time.time() > deadline or proc.poll() is not None:
            proc.kill()
            pytest.fail(f"the child did not {what} within {seconds} s (exit {proc.poll()}):\n{proc.communicate()[0]}")
        time.sleep(0.05)


# A user's module: it registers its env when imported, so that `--env module:EnvId`
# finds it, in this process or in a new one (a resume). Written into tmp_path, a new id per test.
ENV_MODULE = '''
import gymnasium as gym
import numpy as np


class CountEnv(gym.Env):
    """Reward 1 a step and episodes of exactly `length` steps, so that every finished
    episode returns `length`; observations drawn from the env's random stream. Its
    position (the step count) is nowhere geppo.py could save it from."""
    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, length=100, obs="box", action_shape=(2,), fps=30, render_error=None, render_mode=None,
                 fail_at=None, bad_obs_at=None, fail_seed=None, still=False, growing=False):
        box = lambda shape, dtype=np.float32: gym.spaces.Box(-5.0, 5.0, shape, dtype)
        image = gym.spaces.Box(0, 255, (8, 8, 3), np.uint8)
        self.observation_space = {"box": box((3,)), "box2d": box((4, 4)), "image": image,
                                  "dict": gym.spaces.Dict({"z": box((), np.float64), "a": box((2, 2))}),
                                  "dict_image": gym.spaces.Dict({"z": box(()), "pixels": image})}[obs]
        self.action_space = gym.spaces.Box(-1.0, 1.0, tuple(action_shape), np.float32)
        self.metadata = {**self.metadata, "render_fps": fps}
        self.length, self.render_error, self.render_mode, self.t, self.still = length, render_error, render_mode, 0, still
        self.growing = growing                                                  # frames of changing sizes
        self.fail_at, self.bad_obs_at, self.steps = fail_at, bad_obs_at, 0     # counted over all episodes
        self.fail_seed = self.doomed = fail_seed                                # fail after reset(seed=fail_seed)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.observation_space.seed(int(self.np_random.integers(2**31)))
        self.t, self.doomed = 0, seed is not None and seed == self.fail_seed
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t, self.steps = self.t + 1, self.steps + 1
        if self.steps == self.fail_at or self.doomed:
            raise RuntimeError("the simulation diverged")
        o = self.observation_space.sample()
        return (o[:1] if self.steps == self.bad_obs_at else o), 1.0, False, self.t >= self.length, {}

    def render(self):
        if self.render_error:
            raise RuntimeError(self.render_error)
        size = 16 + self.t % 3 if self.growing else 16
        return np.full((size, 16, 3), 0 if self.still else self.t * 37 % 256, np.uint8)    # consecutive frames differ


gym.register(id="ENV_ID", entry_point=__name__ + ":CountEnv")
'''


ENV_IDS = iter(range(10**6))


@pytest.fixture
def count_env(tmp_path, monkeypatch):
    """'module:EnvId' of CountEnv, its module in tmp_path (on sys.path for this test;
    PYTHONPATH for a child process); the module and its id are gone after the test."""
    import gymnasium as gym
    i = next(ENV_IDS)
    module, env_id = f"countenv{i}", f"CountEnv{i}-v0"
    (tmp_path / f"{module}.py").write_text(ENV_MODULE.replace("ENV_ID", env_id))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield f"{module}:{env_id}"
    gym.registry.pop(env_id, None)
    sys.modules.pop(module, None)


NAN = float("nan")


def run_files(d, cfg, returns, tv, time):
    """Run directory d as geppo.py writes it: config.json `cfg`, and progress.csv with one row
    per update of cfg["n"] steps, whose return_mean is the next of `returns` (NaN: no episode
    ended, an empty cell), its tv and time tv(i) and time(i) of the row's index i."""
    os.makedirs(d)
    json.dump(cfg, open(os.path.join(d, "config.json"), "w"))
    with open(os.path.join(d, "progress.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=rundir.COLUMNS)
        w.writeheader()
        for i, ret in enumerate(returns):
            row = dict.fromkeys(rundir.COLUMNS, 0)
            row.update(steps=cfg["n"] * (i + 1), update=i + 1, return_mean="" if np.isnan(ret) else ret, eval_return="",
                       tv=tv(i), time=time(i))
            w.writerow(row)
    return d


def fake_run(root, env, algo, seed, returns, minutes=1.0, total=60000, eps=0.1):
    """A run directory as geppo.py writes it: one progress row per 10,000 steps."""
    cfg = {"env": env, "algo": algo, "seed": seed, "n": 10000, "total_steps": total, "eps": eps, "eps_ppo": 0.2}
    return run_files(os.path.join(root, "nested", f"{env}__{algo}__{seed}"), cfg, returns,
                     lambda i: 0.01 * (i + 1), lambda i: minutes * 60 * (i + 1) / len(returns))


def set_config(d, **settings):
    """Run directory d's config.json with these keys set, as a run made with other settings would have it."""
    path = os.path.join(d, "config.json")
    json.dump({**json.load(open(path)), **settings}, open(path, "w"))


def write_run(root, env, algo, seed, returns, n=10_000, total=None, hidden_pi=None):
    """A run directory as geppo.py writes it: one progress row per update of n steps, whose
    return_mean is the next of `returns` (NaN: no episode ended, an empty cell)."""
    cfg = {"env": env, "algo": algo, "seed": seed, "n": n, "total_steps": total or n * len(returns),
           "eps": 0.1 if algo == "geppo" else 0.2, "eps_ppo": 0.2}
    if hidden_pi:
        cfg.update(hidden_pi=hidden_pi, hidden_v=[64, 64])
    return run_files(os.path.join(root, f"{env}__{algo}__{seed}"), cfg, returns, lambda i: 0.01, lambda i: i + 1)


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


def brute_force_draws(pairs, k, replace):
    """Every equally likely draw of k seeds per side of every env, enumerated: without replacement
    the k-subsets, with replacement the ordered k-tuples; the mean over envs of the improvement
    of each combination, with its probability (all equal)."""
    choose = (lambda x: list(itertools.product(x, repeat=k))) if replace else (lambda x: list(itertools.combinations(x, k)))
    sides = [[np.mean(c) for c in choose(x)] for pair in pairs for x in pair]
    values = []
    for combo in itertools.product(*sides):
        values.append(np.mean([100 * (combo[i] - combo[i + 1]) / abs(combo[i + 1]) for i in range(0, len(combo), 2)]))
    return np.array(values)


PAIRS = [([100.0, 112, 140, 150], [100.0, 96, 110, 124]), ([50.0, 60, 95, 70], [50.0, 56, 64, 45])]


HOSTILE = '''
import os
import sys
import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv


class Drift(gym.Env):
    """A point pushed by its action; `alias`: the env returns its own state array, which
    it changes in place at the next step (a common way to write an env)."""
    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self, alias=False, nan_reward_after_seed=None, exit_at=None, reset_shape=None, width=2.0,
                 actions=2, odd=None, odd_at=None, width_var=None):
        self.alias, self.nan_seed, self.exit_at, self.reset_shape = alias, nan_reward_after_seed, exit_at, reset_shape
        self.odd, self.odd_at = odd, odd_at          # a way to misbehave (see step, reset, close), and its step
        width = float(os.environ.get(width_var, width)) if width_var else width     # bounds read from outside
        self.action_space = gym.spaces.Box(-width / 2, width / 2, (actions,), np.float32)
        self.steps, self.resets, self.poisoned = 0, 0, False

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.normal(size=3)
        self.t, self.poisoned = 0, self.nan_seed is not None and seed is not None and (   # evaluations' seeds
            self.nan_seed <= seed < self.nan_seed + 1000 or 10**9 <= seed < 10**9 + 1000)
        self.resets += 1
        if self.reset_shape:
            return np.zeros(self.reset_shape), {}
        if self.odd == "reset_values" and self.resets > 1:
            return self.state.copy(), {}, 1          # three values, after a first reset of two
        return (self.state if self.alias else self.state.copy()), {}

    def close(self):
        if self.odd == "close":
            raise RuntimeError("the viewer was never opened")

    def step(self, action):
        self.steps, self.t = self.steps + 1, self.t + 1
        if self.steps == self.exit_at:
            sys.exit(3)
        if self.steps == self.odd_at and self.odd in ("GeneratorExit", "MemoryError", "KeyboardInterrupt"):
            raise {"GeneratorExit": GeneratorExit, "MemoryError": MemoryError,
                   "KeyboardInterrupt": KeyboardInterrupt}[self.odd]()
        a = np.resize(np.asarray(action, float), 2)
        self.state += 0.1 * np.array([a[0], a[1], 1.0])        # in place: an alias sees it
        reward = float("nan") if self.poisoned else float(self.state[0] - 0.1 * a @ a)
        o = self.state if self.alias else self.state.copy()
        if self.odd == "step_values" and self.steps == self.odd_at:
            return o, reward, self.t >= 50, {}         # the four values of the old Gym API
        return o, reward, False, self.t >= 50, {}


class NoisyReward(gym.Wrapper):
    """A wrapper with a random stream of its own, which no checkpoint of geppo.py saves."""
    def __init__(self, env):
        super().__init__(env)
        self.rng = np.random.default_rng(0)

    def step(self, action):
        o, r, term, trunc, info = self.env.step(action)
        return o, r + self.rng.normal(), term, trunc, info


def noisy_pendulum():
    return NoisyReward(PendulumEnv())


gym.register(id="DriftID", entry_point=__name__ + ":Drift")
gym.register(id="NoisyID", entry_point=__name__ + ":noisy_pendulum", max_episode_steps=200)
'''


@pytest.fixture
def hostile(tmp_path, monkeypatch):
    """(id of Drift, id of a Pendulum inside a stateful wrapper), as module:EnvId."""
    import gymnasium as gym
    i = next(ENV_IDS)
    module, ids = f"hostile{i}", (f"Drift{i}-v0", f"Noisy{i}-v0")
    (tmp_path / f"{module}.py").write_text(HOSTILE.replace("DriftID", ids[0]).replace("NoisyID", ids[1]))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tuple(f"{module}:{x}" for x in ids)
    for x in ids:
        gym.registry.pop(x, None)
    sys.modules.pop(module, None)


HOSTILE_RUN = ["--n", "256", "--minibatches", "8", "--epochs", "2", "--seed", "1"]


def files_of(out):
    """Every file of a run directory and its bytes, to show that a refusal changed nothing."""
    return {f: open(os.path.join(out, f), "rb").read() for f in sorted(os.listdir(out))}
