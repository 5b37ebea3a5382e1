"""The trained agent: the policy as a function of the observation (policy_act)
and load_policy (a saved run's agent, in your own code). NumPy only; Gymnasium
is needed only for a checkpoint of an early version, which lacks the action
bounds (envs.evaluate gives an agent's mean-action return on an env).

    act = geppo_lab.load_policy("runs/RUN_DIR")
    obs, reward, terminated, truncated, _ = env.step(act(obs))
"""
import os

import numpy as np

import nets
from geppo_lab.envs import make_env
from geppo_lab.rundir import check_identity, config_object, load_checkpoint, upgrade_config


def policy_act(mean_net, log_std, obs_stats, low, high, dict_keys=None, dict_dtypes=None, dict_sizes=None):
    """The policy as a function act(obs, deterministic=True, rng=None) -> action:
    obs normalised with obs_stats, then the mean mu(s) of the layers mean_net (deterministic) or a sample
    mu(s) + sigma xi, xi ~ N(0, I) drawn from the numpy Generator rng (a fresh
    default_rng() if None), clipped to [low, high] as the env sees it in training.
    A batch of observations (one per row) gives a batch of actions. A dict obs (an
    env with a Dict observation space) is flattened as Gymnasium's FlattenObservation
    does, which training saw: each entry cast to its dtype, raveled, in dict_keys'
    order (the space's, whatever the order of the dict), each of its dict_sizes.
    An observation that is not real and finite is refused: its action would be NaN."""
    size = np.shape(obs_stats["mean"])

    def act(obs, deterministic=True, rng=None):
        if not (rng is None or isinstance(rng, np.random.Generator)):
            raise TypeError(f"act: rng must be a numpy Generator, such as np.random.default_rng(0), not {rng!r}")
        if isinstance(obs, dict) and dict_keys is None:
            raise ValueError(f"act: a dict observation, and this agent takes a vector of size {size[0]}: is the env "
                             "the run's (config.json's env)?")
        if isinstance(obs, dict):
            missing = [k for k in dict_keys if k not in obs]
            wrong = [(k, np.size(obs[k]), n) for k, n in zip(dict_keys, dict_sizes or [])
                     if k in obs and np.size(obs[k]) != n]
            if missing or wrong:
                raise ValueError(f"act: the observation has no entry '{missing[0]}'" if missing else
                                 f"act: the observation's '{wrong[0][0]}' has {wrong[0][1]} numbers, and this agent "
                                 f"takes {wrong[0][2]}: is the env the run's (config.json's env)?")
            obs = np.concatenate([np.asarray(obs[k], dt).ravel() for k, dt in zip(dict_keys, dict_dtypes)])
        obs = np.asarray(obs)
        if obs.shape[-1:] != size:
            raise ValueError(f"act: an observation of size {obs.shape[-1:]}, and this agent takes "
                             f"{size}: is the env the run's (config.json's env)?")
        if obs.dtype.kind not in "biuf" or not np.isfinite(obs).all():
            what = "NaN or infinite" if obs.dtype.kind in "biuf" else f"{obs.dtype} (not real numbers)"
            raise ValueError(f"act: the observation holds {what} values, which give no meaningful action; "
                             "check what the env returned")
        a = nets.policy_mean(mean_net, nets.normalize(obs_stats, obs))
        if not deterministic:
            rng = np.random.default_rng() if rng is None else rng
            a = a + np.exp(log_std) * rng.standard_normal(np.shape(a))
        return np.clip(a, low, high)
    return act


def load_policy(run_dir, ckpt=None):
    """The agent saved in run_dir as act(obs, deterministic=True, rng=None) (see
    policy_act), for your own code (as the module's docstring shows): NumPy alone, no
    Gymnasium and no env made. It applies the saved observation normaliser (frozen), the
    policy of checkpoint.npz and the action bounds; obs is what the env returns (for a
    Dict observation space the dict itself, or the vector FlattenObservation makes of it).
    The network's sizes come from the checkpoint and config.json's hidden_pi. A checkpoint
    from before the bounds were saved in it (act_low, act_high) has them read from the env
    instead. ckpt: the checkpoint's arrays, when the caller has read and checked them
    already. A run_dir without a run is a FileNotFoundError, a damaged or foreign one (a
    checkpoint of another run among them: rundir.check_identity) a ValueError."""
    try:
        cfg = upgrade_config(config_object(os.path.join(run_dir, "config.json")))
        hidden = cfg.get("hidden_pi")
        if not (isinstance(hidden, list) and hidden and all(isinstance(h, int) and h > 0 for h in hidden)):
            raise ValueError(f"its hidden_pi is {hidden!r}")
    except FileNotFoundError:
        raise FileNotFoundError(f"{run_dir}/config.json does not exist; give the directory of a run started by geppo.py")
    except (OSError, ValueError) as e:
        raise ValueError(f"{run_dir}/config.json is unreadable ({e}); give the directory of a run started by geppo.py")
    try:
        st = ckpt
        if st is None:
            st = load_checkpoint(os.path.join(run_dir, "checkpoint.npz"))
            check_identity(run_dir, cfg, st)         # the run config.json describes, as a resume checks it
    except SystemExit as e:           # load_checkpoint speaks to the command line; a library call raises
        missing = not os.path.exists(os.path.join(run_dir, "checkpoint.npz"))
        raise (FileNotFoundError if missing else ValueError)(str(e).removeprefix("error: ")) from None
    lacking = [k for k in ("theta", "obs_stats_mean", "obs_stats_var") if k not in st]
    if lacking or st["obs_stats_mean"].shape != st["obs_stats_var"].shape or st["theta"].ndim != 1:
        raise ValueError(f"{run_dir}/checkpoint.npz does not hold a policy ("
                         + (f"no '{lacking[0]}'" if lacking else "its arrays are of other shapes") +
                         "); it belongs to another program or another version of geppo.py")
    theta = st["theta"]
    # theta = the mean MLP [obs_dim, *hidden, act_dim], then log sigma (act_dim): the
    # last layer and log sigma hold act_dim * (hidden[-1] + 2) numbers
    obs_dim = st["obs_stats_mean"].size
    inner = sum(int(np.prod(s)) for s in nets.layer_shapes([obs_dim, *hidden]))
    act_dim, rest = divmod(theta.size - inner, hidden[-1] + 2)
    if rest or act_dim < 1:
        raise ValueError(f"{run_dir}/checkpoint.npz does not hold a policy of config.json's hidden_pi {hidden}; "
                         "the two belong to different runs")
    *mean_net, log_std = nets.views(theta, nets.policy_shapes([obs_dim, *hidden, act_dim]))
    if "act_low" in st:
        low, high = st["act_low"], st["act_high"]
    else:
        env = make_env(cfg["env"], cfg.get("env_kwargs"))
        low, high = env.action_space.low, env.action_space.high
        env.close()
    return policy_act(mean_net, log_std, {"mean": st["obs_stats_mean"], "var": st["obs_stats_var"]}, low, high,
                      *(st[k].tolist() if k in st else None for k in ("dict_keys", "dict_dtypes", "dict_sizes")))
