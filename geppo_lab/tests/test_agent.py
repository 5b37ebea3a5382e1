"""agent.py: the trained agent in a user's own code, load_policy, and what it
refuses."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

import geppo_lab
from geppo_lab import agent
from geppo_lab import cli
import nets

from geppo_lab.tests.helpers import HERE, run, load


def test_load_policy_gives_the_actions_of_evaluate(tmp_path, capsys):
    """load_policy(run_dir): the saved normaliser, policy and action bounds in NumPy
    alone; --evaluate's return is its mean action's; a sample comes from the given Generator."""
    import gymnasium as gym
    out = run(tmp_path, "lp", "--total-steps", "768")
    capsys.readouterr()
    cli.main(["--evaluate", out, "--episodes", "2"])
    printed = capsys.readouterr().out
    act, c, env = geppo_lab.load_policy(out), load(out), gym.make("Hopper-v4")
    returns = []
    for j in range(2):
        o, _ = env.reset(seed=10**9 + j)
        total, done = 0.0, False
        while not done:
            o, r, term, trunc, _ = env.step(act(o))
            total, done = total + r, term or trunc
        returns.append(total)
    assert f"return {np.mean(returns):.1f} +- {np.std(returns):.1f} over 2 episodes" in printed
    o = np.random.default_rng(0).standard_normal((2, 11)) * 3
    *p, log_std = nets.views(c["theta"].astype(np.float64), nets.policy_shapes([11, 64, 64, 3]))
    mu = nets.policy_mean(p, np.clip((o - c["obs_stats_mean"]) / np.sqrt(c["obs_stats_var"] + 1e-8), -10, 10))
    np.testing.assert_allclose(act(o), np.clip(mu, -1, 1), rtol=1e-6)
    np.testing.assert_allclose(act(o[0]), act(o)[0], rtol=1e-12)           # one observation, or a batch
    sample = act(o[0], deterministic=False, rng=np.random.default_rng(1))
    xi = np.random.default_rng(1).standard_normal(3)
    np.testing.assert_allclose(sample, np.clip(mu[0] + np.exp(log_std) * xi, -1, 1), rtol=1e-6)
    assert not np.allclose(act(o[0], deterministic=False), sample)
    # in a new process: nothing but NumPy is loaded (no Gymnasium, no MuJoCo)
    code = ("import sys, numpy as np, geppo_lab; print(geppo_lab.load_policy(sys.argv[1])(np.zeros(11)).tolist()); "
            "assert not {'gymnasium', 'mujoco', 'scipy'} & set(sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code, out], cwd=HERE,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    np.testing.assert_allclose(json.loads(proc.stdout), act(np.zeros(11)), rtol=1e-12)
    with pytest.raises(ValueError, match="an observation of size \\(17,\\), and this agent takes \\(11,\\)"):
        act(np.zeros(17))                                       # another env's observation
    # a checkpoint from before the action bounds were saved: they come from the env
    np.savez(os.path.join(out, "checkpoint.npz"), **{k: v for k, v in c.items() if k not in ("act_low", "act_high")})
    np.testing.assert_array_equal(geppo_lab.load_policy(out)(o * 10), act(o * 10))
    # errors a script can catch (not SystemExit): no run there, or a damaged one
    with pytest.raises(FileNotFoundError, match="config.json does not exist"):
        geppo_lab.load_policy(str(tmp_path / "nowhere"))
    open(os.path.join(out, "checkpoint.npz"), "wb").write(b"not a zip")
    with pytest.raises(ValueError, match="checkpoint.npz is corrupt or unreadable"):
        geppo_lab.load_policy(out)
    os.remove(os.path.join(out, "checkpoint.npz"))
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        geppo_lab.load_policy(out)


def test_load_policy_refuses_what_would_give_a_wrong_action(tmp_path, count_env, hostile):
    """NaN, complex, a dict for a vector agent or entries of the wrong sizes, another
    env's checkpoint, an rng that is not a Generator: each a clear error; actions,
    mean and sampled, always inside the bounds; a dict in any key order."""
    out = run(tmp_path, "box", "--env", hostile[0], "--total-steps", "768")
    act = geppo_lab.load_policy(out)
    for bad in (np.array([np.nan, 0, 0]), np.array([1j, 0, 0])):
        with pytest.raises(ValueError, match="no meaningful action"):
            act(bad)
    with pytest.raises(ValueError, match="a dict observation, and this agent takes a vector"):
        act({"x": np.zeros(3)})
    with pytest.raises(TypeError, match="rng must be a numpy Generator"):
        act(np.zeros(3), deterministic=False, rng=0)
    big = np.full((50, 3), 1e6) * np.random.default_rng(0).choice([-1, 1], (50, 3))
    mean, sampled = act(big), act(big, deterministic=False, rng=np.random.default_rng(1))
    for a in (mean, sampled):
        assert (a >= -1).all() and (a <= 1).all()
    assert (np.abs(sampled) == 1).any()                        # the initial std of 1 takes samples past the bounds
    d = run(tmp_path, "dict", "--env", count_env, "--env-kwargs", '{"obs": "dict"}', "--total-steps", "768")
    act = geppo_lab.load_policy(d)
    obs = {"z": np.float64(0.3), "a": np.arange(4.0).reshape(2, 2)}
    assert np.array_equal(act(obs), act(dict(reversed(list(obs.items())))))     # the space's order, not the dict's
    with pytest.raises(ValueError, match="'a' has 3 numbers, and this agent takes 4"):
        act({"z": np.zeros(2), "a": np.zeros(3)})          # the right total, the wrong sizes
    other = run(tmp_path, "other", "--env", hostile[0], "--seed", "4", "--total-steps", "768")
    shutil.copy(os.path.join(other, "checkpoint.npz"), os.path.join(out, "checkpoint.npz"))
    cfg = json.load(open(os.path.join(out, "config.json")))
    json.dump({**cfg, "env": "Pendulum-v1"}, open(os.path.join(out, "config.json"), "w"))
    with pytest.raises(ValueError, match='checkpoint.npz is of another run: it was made with env = ".*Drift.*", where '
                                         '.*config.json says "Pendulum-v1"'):
        geppo_lab.load_policy(out)
