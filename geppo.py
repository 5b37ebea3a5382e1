"""GePPO: Generalized Proximal Policy Optimization with Sample Reuse
(Queeney, Paschalidis and Cassandras, NeurIPS 2021), in plain NumPy.

    python geppo.py --env HalfCheetah-v4               # GePPO with the paper's defaults
    python geppo.py --env Hopper-v4 --algo ppo         # the PPO baseline (ppo-adapt: with the adaptive lr)
    python geppo.py --resume runs/RUN_DIR              # continue an interrupted run
    python geppo.py --evaluate runs/RUN_DIR            # mean-action return of a saved agent
    python geppo.py --env mymodule:MyEnv-v0 --env-kwargs '{"size": 3}'   # your own env (any 1-D Box action space)

In your own code, act = geppo.load_policy("runs/RUN_DIR") gives the trained agent
(NumPy only): action = act(obs).

Equation numbers are those of the paper's appendix. The file reads in the
paper's order: the objective and its bounds, `train` (the algorithm as one
loop, top to bottom), evaluation and the trained agent, then the command line.
The run's files (checkpoint, env state, log, config, report, the directory's
lock) are runs.py's. Where the authors' code, the paper and common practice
differ, the comment says which is followed and why.
"""
import argparse
import json
import math
import os
import signal
import sys
import time

# 64-wide layers gain nothing from BLAS threads and lose a lot when the cores are
# busy (measured: 10x slower beside two other runs); set before numpy loads BLAS.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np

import nets
import vtrace
import weights
from runs import (save_checkpoint, load_checkpoint, check_counters, set_rng_state, check_finite, check_env_output, make_env, check_renders,
                  dict_layout, env_state_saveable, time_limit, get_env_state, set_env_state, columns, open_log,
                  print_progress, report, record_inexact_resume, write_config, package_versions, blas_kernels, code_version, command_line,
                  RUN_FILES,
                  lock_run_dir, check_memory, run_name, upgrade_config, env_failure, died_before_checkpoint)

ALGOS = ("geppo", "ppo", "ppo-adapt")
CLI_ONLY = ("resume", "evaluate", "report", "out", "hidden", "video")     # flags that are not a run's settings


# ----------------------------------------------------------------------------
# The GePPO objective: Theorem 1's surrogate, clipped around r_k (the paper's main text)
# ----------------------------------------------------------------------------
def age_weights(nu, batches, n):
    """The policy weight of every sample in a buffer of `batches` batches of n, oldest
    first: w = M nu_i for a sample of age i (the newest batch is i = 0), so that
    w has mean 1. While fewer than M batches exist, nu is cut to the ages present
    and renormalised, and M is their number (the authors' warm-up rule)."""
    w_age = batches * nu[:batches] / nu[:batches].sum()
    return np.repeat(w_age[::-1], n)


def adapt_lr(lr, tv, eps, alpha, beta):
    """The adaptive learning rate, once per update (the authors' rule): keep the
    TV step of Lemma 3, eq. (27), inside [beta eps/2, eps/2] by dividing lr by
    1 + alpha when the step was above eps/2 and multiplying it when below."""
    if tv > eps / 2:
        return lr / (1 + alpha)
    if tv < beta * eps / 2:
        return lr * (1 + alpha)
    return lr


def ratio(logp, logp_beh):
    """pi / pi_beh from log-probabilities; the log-ratio is capped at 80 so that
    float32 (which overflows past 88) gives a huge but finite ratio."""
    return np.exp(np.minimum(logp - logp_beh, 80.0))


def policy_loss(pi, log_std, s, a, logp_beh, r_k, adv, w, eps, grad_pi, grad_log_std):
    """L = -mean( w min(r A, clip(r, r_k - eps, r_k + eps) A) ) over a minibatch, its
    gradient written into grad_pi and grad_log_std. r = pi_theta / pi_beh,
    r_k = pi_k / pi_beh, w = M nu_age.

    A is first standardised as eq. (43) asks: centred so that r_k A has mean
    zero over the samples of the prior policies, i ~ nu (the weights w take
    that expectation over the buffer): mu = mean(r_k w A) / mean(r_k w). The
    scale is the authors' code's, sigma = std(r_k w A) of the raw A, which
    does not give the centred r_k w A unit spread; we follow the code, whose
    numbers the paper reports.
    The clip is centred on r_k and additive; with M = 1, r_k = 1 and this is
    PPO's clipped objective exactly.
    """
    size, rkw = len(adv), r_k * w
    x = rkw * adv
    mean_x = x.sum() / size
    A = (adv - mean_x * size / rkw.sum()) / (math.sqrt(max(x @ x / size - mean_x * mean_x, 0.0)) + 1e-8)
    logp, cache = nets.policy_logp(pi, log_std, s, a)
    r = ratio(logp, logp_beh)
    rA, clipped_A = r * A, np.minimum(np.maximum(r, r_k - eps), r_k + eps) * A
    wA = w * A
    loss = -(w @ np.minimum(rA, clipped_A)) / size
    # where the min takes r A, the gradient flows through r, and dr/dlog pi = r
    nets.policy_backward(pi, log_std, cache, (rA <= clipped_A) * wA * r / -size, grad_pi, grad_log_std)
    return loss


def tv_step(r, r_k, w):
    """Lemma 3, eq. (27): the TV step of an update, 1/2 E_{i~nu} E_{pi_{k-i}}[|r - r_k|]
    with r = pi / pi_{k-i} and r_k = pi_k / pi_{k-i}, the weights w taking E_{i~nu}."""
    return 0.5 * np.mean(w * np.abs(r - r_k))


def bound_terms(r, r_k, adv, w, age, nu, eps):
    """The quantities of the paper's bounds on the buffer, after an update.

    r = pi / pi_{k-i} (the updated policy), r_k = pi_k / pi_{k-i}, adv the V-trace
    advantage, w = M nu_i per sample, age = i per sample (the ages present: 0..batches-1).
      tv_prior_i  Lemma 2, eq. (25): 1/2 E_{d^{pi_{k-i}}}[|pi / pi_{k-i} - 1|], TV to the policy of age i
      tv_penalty  Theorem 1, eq. (23): E_{i~nu}[TV(pi, pi_{k-i})], the penalty term (without its constant)
      surrogate_before/after  eq. (23)'s first term E_{i~nu} E[(pi / pi_{k-i}) A] at pi = pi_k and after
      ess         eq. (36), in samples: (sum w)^2 / sum w^2 = n / sum nu_i^2 on a full buffer
      clip_frac_i the fraction of age-i samples at the clip boundary, |r - r_k| >= eps
      approx_kl   KL(pi_k || pi) = E_{pi_k}[rho - 1 - log rho], rho = r / r_k, importance-weighted
    """
    batches = int(age.max()) + 1
    nu_present = nu[:batches] / nu[:batches].sum()      # the warm-up rule: nu cut to the ages present
    step = np.abs(r - r_k)                  # per sample: how far this update moved the ratio
    out = {}
    tv_prior = np.array([0.5 * np.mean(np.abs(r[age == i] - 1)) for i in range(batches)])
    out["tv_penalty"] = nu_present @ tv_prior
    out["surrogate_before"], out["surrogate_after"] = np.mean(w * r_k * adv), np.mean(w * r * adv)
    out["ess"] = w.sum() ** 2 / (w @ w)
    rho = r / r_k
    out["approx_kl"] = np.mean(w * r_k * (rho - 1 - np.log(rho)))
    out["clip_frac"] = np.mean(step >= eps)
    for i in range(len(nu)):
        out[f"tv_prior_{i}"] = tv_prior[i] if i < batches else ""
        out[f"clip_frac_{i}"] = np.mean(step[age == i] >= eps) if i < batches else ""
    return out


# ----------------------------------------------------------------------------
# Training: the paper's algorithm, one iteration per batch of n new samples
# ----------------------------------------------------------------------------
def train(cfg, out, resume=False):
    """Train cfg.algo on cfg.env; progress.csv and checkpoint.npz go to out (and
    with resume, the run continues from the checkpoint there). Returns (theta, phi)."""
    env = make_env(cfg.env, cfg.env_kwargs)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    agent = {"act_low": low, "act_high": high, **dict_layout(env)}     # what load_policy needs beside theta and obs_*
    n, M, nu, eps, gamma = cfg.n, cfg.M, np.array(cfg.nu), cfg.eps, cfg.gamma
    rng = np.random.default_rng(cfg.seed)

    # Networks: separate policy-mean and value MLPs (Appendix D). Policy theta and
    # value phi share one flat vector (and one gradient vector), so one Adam call
    # steps both: the two losses do not depend on each other's parameters, so this
    # equals the authors' critic step followed by an actor step.
    sizes_pi, sizes_v = [obs_dim, *cfg.hidden_pi, act_dim], [obs_dim, *cfg.hidden_v, 1]
    dt = np.dtype(cfg.dtype)
    theta = nets.policy_init(sizes_pi, nets.initial_std(low, high, cfg.std_mult), rng)
    params = np.concatenate([theta, nets.value_init(sizes_v, rng)]).astype(dt)
    theta, phi = params[:theta.size], params[theta.size:]
    grad = np.zeros_like(params)
    grad_theta = grad[:theta.size]
    *pi, log_std = nets.views(theta, nets.policy_shapes(sizes_pi))      # the layers of mu(s), and log sigma
    critic = nets.views(phi, nets.layer_shapes(sizes_v))               # the layers of V(s)
    *grad_pi, grad_log_std = nets.views(grad_theta, nets.policy_shapes(sizes_pi))
    grad_critic = nets.views(grad[theta.size:], nets.layer_shapes(sizes_v))
    opt = nets.adam_init(params)
    obs_stats, ret_stats = nets.stats_init(obs_dim), nets.stats_init()
    lr = cfg.lr_actor

    # The buffer: the newest M batches, oldest first, in time order, inputs raw
    buf = {"s": np.zeros((M * n, obs_dim)), "s2": np.zeros((M * n, obs_dim)), "a": np.zeros((M * n, act_dim)),
           "logp": np.zeros(M * n), "r": np.zeros(M * n), "ret": np.zeros(M * n),
           "term": np.zeros(M * n, bool), "done": np.zeros(M * n, bool)}
    batches = 0                                    # batches in the buffer: fewer than M in the first updates
    steps = update = episodes = 0
    ep = {"ret": 0.0, "G": 0.0}                    # running episode return and discounted return
    updates_per_N = cfg.B if cfg.algo == "geppo" else 1     # PPO's batch N = B n spans B GePPO updates
    tv_hist = []                                   # the TV steps of the last updates_per_N updates
    ckpt_path, wall0, t0 = os.path.join(out, "checkpoint.npz"), 0.0, time.time()

    env.action_space.seed(int(rng.integers(2**31)))
    o, _ = env.reset(seed=int(rng.integers(2**31)))

    def check_shape(x, what):
        """An observation must have the space's shape: a single entry would broadcast
        into the buffer unseen."""
        if np.shape(x) != (obs_dim,):
            raise ValueError(f"an {what} of shape {np.shape(x)}, where its observation_space has {(obs_dim,)}")

    def rollout(n):
        """Collect n steps with the current policy; episodes continue across calls.
        The batch is written into the last n rows of buf (raw inputs, unclipped actions)."""
        nonlocal o, episodes
        finished, t_env = [], 0.0
        # the batch's sampling noise, drawn at once: sigma xi and log pi(a|s) of every action
        noise, buf["logp"][-n:] = nets.policy_noise(log_std, rng.standard_normal((n, act_dim), dtype=dt))
        for t in range(M * n - n, M * n):
            s = nets.normalize(obs_stats, o).astype(dt)
            a = nets.policy_mean(pi, s) + noise[t - (M - 1) * n]
            t_step = time.perf_counter()
            try:
                o2, r, term, trunc, _ = env.step(np.minimum(np.maximum(a, low), high))   # the env sees a clipped copy
                t_env += time.perf_counter() - t_step
                ep["ret"] += r
                ep["G"] = gamma * ep["G"] + r           # forward discounted return, for the reward scale (README)
                check_shape(o2, "observation")
                buf["s"][t], buf["a"][t], buf["r"][t] = o, a, r
                buf["s2"][t], buf["ret"][t], buf["term"][t], buf["done"][t] = o2, ep["G"], term, term or trunc
                if term or trunc:
                    finished.append(ep["ret"])
                    ep.update(ret=0.0, G=0.0)
                    o2, _ = env.reset()
                    check_shape(o2, "observation of a reset")
            except MemoryError:
                raise
            except Exception as e:           # the env's own error, or a wrong shape or type of what it returned
                raise env_failure(cfg.env, e, steps + t - (M - 1) * n + 1, ckpt_path, out) from e
            o = o2
        episodes += len(finished)
        return finished, t_env

    def checkpoint_state():
        """Everything needed to continue exactly: parameters, Adam, lr, counters,
        random streams, normalisers, the last M-1 batches and the env position."""
        st = {"theta": theta, "phi": phi, "adam_m": opt["m"], "adam_v": opt["v"], "adam_t": opt["t"],
              "lr": lr, "k": batches, "steps": steps, "update": update, "tv_hist": np.array(tv_hist),
              "episodes": episodes, "wall": wall0 + time.time() - t0, "o": o,
              "ep": np.array([ep["ret"], ep["G"]]), "rng": json.dumps(rng.bit_generator.state), "gym_id": cfg.env}
        for name, stats in (("obs", obs_stats), ("ret", ret_stats)):
            st.update({f"{name}_{x}": stats[x] for x in ("mean", "var", "count")})
        st.update({f"buf_{x}": v[n:] for x, v in buf.items()})
        st.update({f"env_{x}": v for x, v in get_env_state(env).items()})
        return st

    def restore_state(st):
        """checkpoint_state's mirror: the same keys, in the same order."""
        nonlocal lr, batches, steps, update, tv_hist, episodes, wall0, o
        theta[...], phi[...], opt["m"][...], opt["v"][...], opt["t"] = \
            st["theta"], st["phi"], st["adam_m"], st["adam_v"], int(st["adam_t"])
        lr, batches, steps, update, tv_hist = float(st["lr"]), int(st["k"]), int(st["steps"]), int(st["update"]), \
            st["tv_hist"].tolist()
        episodes, wall0, o = int(st["episodes"]), float(st["wall"]), st["o"]
        ep.update(ret=float(st["ep"][0]), G=float(st["ep"][1]))
        set_rng_state(rng.bit_generator, st["rng"], "rng")
        for name, stats in (("obs", obs_stats), ("ret", ret_stats)):
            stats.update(mean=st[f"{name}_mean"], var=st[f"{name}_var"], count=float(st[f"{name}_count"]))
        for x, v in buf.items():
            v[n:] = st[f"buf_{x}"]
        if env_state_saveable(env):
            set_env_state(env, {x: st[f"env_{x}"] for x in ("sim", "elapsed", "np_random")})
        else:
            # The env's position was not saved (main has said so): go on from a fresh
            # episode. The cut one is not counted as finished, and V-trace must not run
            # across the cut, so its last step ends the piece as a time limit would
            # (bootstrapping from the true next observation stored with it).
            o, _ = env.reset(seed=int(rng.integers(2**31)))
            ep.update(ret=0.0, G=0.0)
            buf["done"][-1] = True

    def save(logf=None):
        if logf:                          # the log on disk first: a power cut never leaves a checkpoint ahead of it
            os.fsync(logf.fileno())
        st = checkpoint_state()           # never a checkpoint that a resume could not continue from
        check_finite(f"step {steps}: the checkpoint", ckpt_path if steps > n or resume else None,
                     **{key: x for key, x in st.items() if np.asarray(x).dtype.kind == "f"})
        save_checkpoint(ckpt_path, {**st, **agent})       # the action bounds may be infinite
        return steps

    if resume:
        st = load_checkpoint(ckpt_path, like=checkpoint_state(), env_id=cfg.env)
        check_counters(st, ckpt_path, n, M)
        restore_state(st)
        if steps + n <= cfg.total_steps:       # it goes on: from which step, under which packages
            cfg.resumes = [*getattr(cfg, "resumes", []), {"steps": steps, "versions": package_versions(),
                                                            "blas": blas_kernels(), "code": code_version()}]
            if not env_state_saveable(env):
                record_inexact_resume(cfg, steps)
    start_update = update
    if steps == 0:
        # Warm-up: one batch with the initial policy, only to start the normalisers
        # (the authors discard one batch too); its steps count toward the budget.
        rollout(n)
        check_env_output(cfg.env, 0, buf, n, None, o)
        nets.stats_update(obs_stats, buf["s"][-n:])
        nets.stats_update(ret_stats, buf["ret"][-n:])
        steps = n
        save()                                   # so a run always has a checkpoint to resume from
    eval_env = make_env(cfg.env, cfg.env_kwargs) if cfg.eval_every else None
    eval_act = policy_act(pi, log_std, obs_stats, low, high)     # reads obs_stats as it is at each evaluation
    logf, log = open_log(os.path.join(out, "progress.csv"), columns(M), update,
                         {"steps": steps, "episodes": episodes, "tv": tv_hist[-1] if tv_hist else ""})
    if resume:
        write_config(out, vars(cfg))           # once the log is known good: a new --total-steps, the resume's record
    last_print, last_ckpt = 0.0, steps
    try:
        while steps + n <= cfg.total_steps and not Interrupt.requested:
            t_iter = time.time()
            # 1. Collect n new samples with pi_k; the oldest batch leaves the buffer
            for x in buf.values():
                x[:-n] = x[n:]
            finished, t_env = rollout(n)
            check_env_output(cfg.env, steps, buf, n, ckpt_path, o)
            t_rollout = time.time() - t_iter
            steps += n
            batches = min(batches + 1, M)
            size = batches * n
            D = {x: v[-size:] for x, v in buf.items()}          # the data of the batches present

            # 2. Policy weights by age, w = M nu_i. While the buffer fills (batches < M)
            #    eps stays the full nu's, the smaller clip: Lemma 4 with nu cut to the
            #    ages present would allow 0.2, 0.14 and 0.11 in the first updates.
            w = age_weights(nu, batches, n).astype(dt)

            # 3. V-trace, eqs. (41)-(42), with c = min(c_bar, pi_k / pi_{k-i}) per sample;
            #    inputs normalised with the current statistics (see the README's departures).
            s, s2 = nets.normalize(obs_stats, D["s"]).astype(dt), nets.normalize(obs_stats, D["s2"]).astype(dt)
            rew = nets.scale(ret_stats, D["r"]).astype(dt)
            a, logp_beh = D["a"].astype(dt), D["logp"].astype(dt)       # logp_beh: recorded when a was sampled
            r_k = ratio(nets.policy_logp(pi, log_std, s, a)[0], logp_beh)    # pi_k / pi_{k-i}
            v, v2 = nets.value(critic, s), nets.value(critic, s2)
            ends = D["done"].copy()
            ends[-1] = True                                                 # the buffer's end cuts the recursion
            adv, v_target = vtrace.vtrace(rew, v, v2, D["term"], ends, np.minimum(cfg.c_bar, r_k), gamma, cfg.lam)

            # 4. Epochs of minibatch steps on the clipped objective: a critic step, then an
            #    actor step. Shuffled once an epoch, so that each minibatch is a slice.
            data = {"s": s, "a": a, "logp_beh": logp_beh, "r_k": r_k, "adv": adv, "w": w, "v_target": v_target}
            critic_loss = actor_loss = actor_grad_norm = 0.0
            edges = np.arange(cfg.minibatches + 1) * size // cfg.minibatches
            rates = ((theta.size, lr), (phi.size, cfg.lr_critic))      # Adam's: eta for theta, the critic's for phi
            for epoch in range(cfg.epochs):
                perm = rng.permutation(size)
                shuffled = {key: np.take(x, perm, axis=0) for key, x in data.items()}
                for j0, j1 in zip(edges[:-1], edges[1:]):
                    mb = {key: x[j0:j1] for key, x in shuffled.items()}
                    critic_loss += nets.value_loss(critic, mb["s"], mb["v_target"], mb["w"], grad_critic)
                    actor_loss += policy_loss(pi, log_std, mb["s"], mb["a"], mb["logp_beh"], mb["r_k"], mb["adv"],
                                              mb["w"], eps, grad_pi, grad_log_std)
                    actor_grad_norm += nets.clip_grad_norm(grad_theta, cfg.max_grad_norm)
                    nets.adam_step(params, grad, opt, rates)
            update += 1
            check_finite(f"update {update} (step {steps})", ckpt_path, critic_loss=critic_loss,
                         actor_loss=actor_loss, actor_gradient=actor_grad_norm, policy_parameters=theta,
                         value_parameters=phi)

            # 5. The TV step of this update, Lemma 3, eq. (27), and the adaptive
            #    learning rate that keeps it inside [beta eps/2, eps/2]
            r = ratio(nets.policy_logp(pi, log_std, s, a)[0], logp_beh)     # pi / pi_{k-i}, after the update
            tv = tv_step(r, r_k, w)
            if cfg.adaptive_lr:
                lr = adapt_lr(lr, tv, eps, cfg.alpha, cfg.beta)
            tv_hist = (tv_hist + [tv])[-updates_per_N:]     # eq. (37): the TV moved per N = B n samples

            # 6. The normalisers take in the newest batch
            nets.stats_update(obs_stats, buf["s"][-n:])
            nets.stats_update(ret_stats, buf["ret"][-n:])
            t_update = time.time() - t_iter - t_rollout

            # Diagnostics and the bound audit; log, checkpoint, print
            due = cfg.eval_every and steps // cfg.eval_every > (steps - n) // cfg.eval_every
            eval_return = evaluate(eval_env, eval_act, cfg.episodes, cfg.seed + 10**6 + update,
                                   failure=lambda e: env_failure(cfg.env, e, None, ckpt_path, out))[0] if due else ""
            now = time.time()
            row = {"steps": steps, "update": update, "episodes": episodes,
                   "return_mean": np.mean(finished) if finished else "", "eval_return": eval_return,
                   "tv": tv, "tv_target": eps / 2, "lr_actor": lr, "entropy": nets.entropy(log_std),
                   "critic_loss": critic_loss / (cfg.epochs * cfg.minibatches),
                   "explained_var": 1 - np.var(v_target - v) / (np.var(v_target) + 1e-12),
                   "sps": n / (now - t_iter), "time": wall0 + now - t0,
                   "t_env": t_env, "t_policy": t_rollout - t_env, "t_update": t_update,
                   "tv_per_N": sum(tv_hist), "tv_per_N_ppo": cfg.eps_ppo / 2,
                   **bound_terms(r, r_k, adv, w, np.repeat(np.arange(batches)[::-1], n), nu, eps)}
            log(row)
            if steps - last_ckpt >= cfg.checkpoint_every:
                last_ckpt = save(logf)
            if now - last_print > 5 or steps + n > cfg.total_steps:
                last_print = print_progress(row, finished, cfg, now)
    finally:
        os.fsync(logf.fileno())
        logf.close()
    save()
    Interrupt.stopped_early = steps + n <= cfg.total_steps     # False when the signal came in the last update
    if Interrupt.stopped_early:
        print(f"stopped at step {steps:,}; continue with: python geppo.py --resume {out}")
    elif resume and update == start_update:
        print(f"{out} has finished: {steps:,} of {cfg.total_steps:,} steps; raise --total-steps to go on")
    return theta, phi


# ----------------------------------------------------------------------------
# Evaluation: the deterministic (mean-action) policy, frozen normaliser
# ----------------------------------------------------------------------------
EVAL_CAP = 1000     # steps of an evaluation episode on an env without a time limit (MuJoCo's own is 1000)


def evaluate(env, act, episodes, seed, frames=None, frame_every=1, failure=None):
    """Mean and std of the undiscounted return of act(o) (policy_act's mean action),
    each episode reset with its own seed so evaluations never touch the training stream,
    and how many episodes were cut at EVAL_CAP steps (only on an env without a time limit).
    With a list `frames`, every frame_every-th image of env.render() is appended to it.
    failure(e): the error to raise when the env raises e (default: env_failure's)."""
    returns, cap, capped = [], math.inf if time_limit(env) else EVAL_CAP, 0
    failure = failure or (lambda e: env_failure(env.spec.id if env.spec else type(env.unwrapped).__name__, e))
    for j in range(episodes):
        o, _ = env.reset(seed=seed + j)
        total, done, t = 0.0, False, 0
        while not done and t < cap:
            if frames is not None and t % frame_every == 0:
                frames.append(env.render())
            try:
                o, r, term, trunc, _ = env.step(act(o))
                total, t = total + float(r), t + 1
            except MemoryError:
                raise
            except Exception as e:
                raise failure(e) from e
            done = term or trunc
        returns.append(total)
        capped += not done
    return float(np.mean(returns)), float(np.std(returns)), capped


def policy_act(pi, log_std, obs_stats, low, high, dict_keys=None, dict_dtypes=None):
    """The policy as a function act(obs, deterministic=True, rng=None) -> action:
    obs normalised with obs_stats, then the mean mu(s) (deterministic) or a sample
    mu(s) + sigma xi, xi ~ N(0, I) drawn from the numpy Generator rng (a fresh
    default_rng() if None), clipped to [low, high] as the env sees it in training.
    A batch of observations (one per row) gives a batch of actions. A dict obs (an
    env with a Dict observation space) is flattened as Gymnasium's FlattenObservation
    does, which training saw: each entry cast to its dtype, raveled, in dict_keys' order."""
    def act(obs, deterministic=True, rng=None):
        if isinstance(obs, dict):
            obs = np.concatenate([np.asarray(obs[k], dt).ravel() for k, dt in zip(dict_keys, dict_dtypes)])
        if np.shape(obs)[-1:] != np.shape(obs_stats["mean"]):
            raise ValueError(f"act: an observation of size {np.shape(obs)[-1:]}, and this agent takes "
                             f"{np.shape(obs_stats['mean'])}: is the env the run's (config.json's env)?")
        a = nets.policy_mean(pi, nets.normalize(obs_stats, obs))
        if not deterministic:
            rng = np.random.default_rng() if rng is None else rng
            a = a + np.exp(log_std) * rng.standard_normal(np.shape(a))
        return np.clip(a, low, high)
    return act


def load_policy(run_dir, ckpt=None):
    """The agent saved in run_dir as act(obs, deterministic=True, rng=None) (see
    policy_act), for your own code: NumPy alone, no Gymnasium and no env made.

        act = geppo.load_policy("runs/RUN_DIR")
        obs, _ = env.reset()
        obs, reward, terminated, truncated, _ = env.step(act(obs))

    It applies the saved observation normaliser (frozen), the policy of checkpoint.npz
    and the action bounds; obs is what the env returns (for a Dict observation space
    the dict itself, or the vector FlattenObservation makes of it). The network's sizes
    come from the checkpoint and config.json's hidden_pi. A checkpoint from before the
    bounds were saved in it (act_low, act_high) has them read from the env instead.
    ckpt: the checkpoint's arrays, when the caller has read them already. A run_dir
    without a run is a FileNotFoundError, a damaged or foreign one a ValueError."""
    try:
        cfg = upgrade_config(json.load(open(os.path.join(run_dir, "config.json"))))
        hidden = cfg.get("hidden_pi")
        if not (isinstance(hidden, list) and hidden and all(isinstance(h, int) and h > 0 for h in hidden)):
            raise ValueError(f"its hidden_pi is {hidden!r}")
    except FileNotFoundError:
        raise FileNotFoundError(f"{run_dir}/config.json does not exist; give the directory of a run started by geppo.py")
    except (OSError, ValueError, AttributeError, TypeError) as e:
        raise ValueError(f"{run_dir}/config.json is unreadable ({e}); give the directory of a run started by geppo.py")
    try:
        st = load_checkpoint(os.path.join(run_dir, "checkpoint.npz")) if ckpt is None else ckpt
    except SystemExit as e:           # load_checkpoint speaks to the command line; a library call raises
        missing = not os.path.exists(os.path.join(run_dir, "checkpoint.npz"))
        raise (FileNotFoundError if missing else ValueError)(str(e).removeprefix("error: ")) from None
    lacking = [k for k in ("theta", "obs_mean", "obs_var") if k not in st]
    if lacking or st["obs_mean"].shape != st["obs_var"].shape or st["theta"].ndim != 1:
        raise ValueError(f"{run_dir}/checkpoint.npz does not hold a policy ("
                         + (f"no '{lacking[0]}'" if lacking else "its arrays are of other shapes") +
                         "); it belongs to another program or another version of geppo.py")
    theta = st["theta"]
    # theta = the mean MLP [obs_dim, *hidden, act_dim], then log sigma (act_dim): the
    # last layer and log sigma hold act_dim * (hidden[-1] + 2) numbers
    inner = sum(int(np.prod(s)) for s in nets.layer_shapes([st["obs_mean"].size, *hidden]))
    act_dim, rest = divmod(theta.size - inner, hidden[-1] + 2)
    if rest or act_dim < 1:
        raise ValueError(f"{run_dir}/checkpoint.npz does not hold a policy of config.json's hidden_pi {hidden}; "
                         "the two belong to different runs")
    *pi, log_std = nets.views(theta, nets.policy_shapes([st["obs_mean"].size, *hidden, act_dim]))
    if "act_low" in st:
        low, high = st["act_low"], st["act_high"]
    else:
        env = make_env(cfg["env"], cfg.get("env_kwargs"))
        low, high = env.action_space.low, env.action_space.high
        env.close()
    return policy_act(pi, log_std, {"mean": st["obs_mean"], "var": st["obs_var"]}, low, high,
                      st["dict_keys"].tolist() if "dict_keys" in st else None,
                      st["dict_dtypes"].tolist() if "dict_dtypes" in st else None)


# ----------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------
def read_config(parser, run_dir):
    """config.json of a run, checked as a new run's flags are: a file edited by
    hand or by another program stops here, with the key named, not deep in train."""
    path = os.path.join(run_dir, "config.json")
    try:
        with open(path) as f:
            c = json.load(f)
        if not isinstance(c, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as e:
        parser.error(f"{path} is unreadable ({e}); give the directory of a run started by geppo.py")
    upgrade_config(c)
    needed = [k for k in vars(parser.parse_args([])) if k not in CLI_ONLY]
    missing = [k for k in needed + ["nu", "M", "adaptive_lr"] if k not in c]
    problem = f"it has no '{missing[0]}'" if missing else check_settings(c)
    if not problem:
        kinds = {"env": str, "env_kwargs": dict, "algo": str, "weights": str, "dtype": str, "adaptive_lr": bool,
                 "nu": list, "M": int, "eps": (int, float)}      # eps: set by Lemma 4 when the run was made
        wrong = [k for k, kind in kinds.items() if not isinstance(c[k], kind)]
        problem = f"'{wrong[0]}' is {c[wrong[0]]!r}" if wrong else None
    if not problem and (c["algo"] not in ALGOS or c["dtype"] not in ("float32", "float64") or c["M"] != len(c["nu"])
                        or not all(isinstance(x, (int, float)) and x > 0 for x in c["nu"])
                        or abs(sum(c["nu"]) - 1) > 1e-9):          # a distribution over the policies' ages
        problem = "its algo, dtype, nu or M is not one geppo.py writes"
    if problem:
        parser.error(f"{path}: {problem}; restore the file as geppo.py wrote it, or start a new run")
    return argparse.Namespace(**c)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """--help shows each flag's default after its meaning (flags whose default
    depends on the algorithm or the env say so in their text)."""
    def _get_help_string(self, action):
        if action.default in (None, argparse.SUPPRESS) or "%(default)" in action.help:
            return action.help
        return action.help + " (default: %(default)s)"


def json_object(text):
    """--env-kwargs: a JSON object, as a dict."""
    try:
        kwargs = json.loads(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"not JSON ({e}): give an object such as '{{\"size\": 3}}'")
    if not isinstance(kwargs, dict):
        raise argparse.ArgumentTypeError(f"{text} is not a JSON object: give one such as '{{\"size\": 3}}'")
    return kwargs


def parse_args(argv=None):
    """Every default of Table 2, named after the paper's symbol where it has one."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter,
                                     allow_abbrev=False)     # sweep.py must see the flags it sets, spelt out
    a = parser.add_argument
    a("--env", default="HalfCheetah-v4", help="what gym.make takes: an id (Hopper-v5), or module:EnvId to import the "
      "module that registers EnvId; the env needs a 1-D Box action space, observations in a 1-D Box or a Dict of Boxes")
    a("--env-kwargs", type=json_object, default={}, metavar="JSON",
      help="keyword arguments for gym.make, a JSON object, e.g. '{\"use_contact_forces\": true}' for Ant")
    a("--algo", default="geppo", choices=ALGOS, help="geppo; ppo (M=1, N=2048, eps 0.2); ppo-adapt (PPO + adaptive lr)")
    a("--seed", type=int, default=0, help="seeds env, init, sampling and shuffling through one numpy Generator")
    a("--total-steps", type=int, default=None, help="environment steps, warm-up included (default 1,000,000)")
    a("--n", type=int, default=None, help="new samples per update: n for GePPO (1024), N = B * 1024 for PPO (2048)")
    a("--B", type=int, default=2, help="B = N / n: PPO's batch N in B GePPO batches of n (Theorems 2-5); "
      "sets GePPO's weights and PPO's default N, not n")
    a("--weights", default="optimal-ess", choices=weights.SCHEMES,
      help="policy weights nu: Theorem 2, 3, 4 or 5 (optimal-ess, the paper's choice)")
    a("--M-max", type=int, default=10, help="largest number M of prior policies the weight programs consider")
    a("--prune", type=float, default=0.01, help="weights nu_i below this are dropped and the rest renormalised")
    a("--eps-ppo", type=float, default=0.2, help="PPO's clipping parameter eps^PPO")
    a("--eps", type=float, default=None, help="clipping parameter; default eps^PPO / E_nu[i+1] (Lemma 4, eq. (31))")
    a("--gamma", type=float, default=0.995, help="discount rate gamma")
    a("--lam", type=float, default=0.97, help="GAE / V-trace parameter lambda")
    a("--c-bar", type=float, default=1.0, help="V-trace truncation c_bar")
    a("--epochs", type=int, default=10, help="epochs per update")
    a("--minibatches", type=int, default=32, help="minibatches per epoch (size = samples in buffer / this)")
    a("--lr-actor", type=float, default=None, help="initial policy learning rate eta (3e-4; Ant 1e-4, Humanoid 3e-5)")
    a("--lr-critic", type=float, default=3e-4, help="value function learning rate")
    a("--alpha", type=float, default=0.03, help="adaptive lr factor alpha: lr /= or *= (1 + alpha)")
    a("--beta", type=float, default=0.5, help="adaptive lr lower threshold factor beta: band [beta eps/2, eps/2]")
    a("--std-mult", type=float, default=None, help="initial std as a multiple of half the action range (1.0; Ant, Humanoid 0.5)")
    a("--max-grad-norm", type=float, default=0.5, help="global-norm clip of the actor gradient (inf: no clip)")
    a("--hidden-pi", type=int, nargs="+", default=None, help="hidden layer sizes of the policy (64 64; Appendix E's wide "
      "experiment: 400 300)")
    a("--hidden-v", type=int, nargs="+", default=None, help="hidden layer sizes of the value network (64 64)")
    a("--hidden", type=int, nargs="+", default=None, help="shorthand: the same sizes for both networks")
    a("--dtype", default="float32", choices=("float32", "float64"),
      help="precision of the networks and the update; float32 makes a critic step about twice as fast "
      "(statistics stay float64)")
    a("--out", default=None, help="run directory (default runs/<env>__<algo>__<seed>__<time>)")
    a("--checkpoint-every", type=int, default=100_000, help="environment steps between checkpoints")
    a("--eval-every", type=int, default=0, help="environment steps between mean-action evaluations (0: none)")
    a("--episodes", type=int, default=10, help="episodes per evaluation")
    a("--resume", metavar="RUN_DIR", help="continue the run saved in RUN_DIR (optionally to a new --total-steps)")
    a("--evaluate", metavar="RUN_DIR", help="evaluate the agent saved in RUN_DIR and exit")
    a("--video", metavar="FILE.gif", help="with --evaluate: render its episodes (mean action) into this GIF; needs "
      "imageio, and without a display MUJOCO_GL=egl (or osmesa); --episodes 1 keeps it short")
    a("--report", metavar="RUN_DIR", help="summarise the run in RUN_DIR (weights, TV against target, ESS, lr) and exit")
    args = parser.parse_args(argv)
    return parser, args


# Every number a run reads, what it must be (NaN fails every comparison, so it is refused too)
INTEGERS = {"n": 1, "epochs": 1, "minibatches": 1, "total_steps": 1, "checkpoint_every": 1, "episodes": 1, "B": 1,
            "M_max": 1, "seed": 0, "eval_every": 0}                        # the smallest value allowed
RANGES = {"eps_ppo": (0, math.inf), "eps": (0, math.inf), "lr_actor": (0, math.inf), "lr_critic": (0, math.inf),
          "c_bar": (0, math.inf), "std_mult": (0, math.inf), "gamma": (0, 1), "lam": (0, 1)}   # (low, high]
M_MAX_LIMIT = 100      # the weight programs take about a second at 100 and minutes at 400


def check_settings(c):
    """The first problem with the settings c (a dict), as 'name must ..., got x', or None."""
    for name, low in INTEGERS.items():
        x = c[name]
        if not (isinstance(x, int) and not isinstance(x, bool) and x >= low):
            return f"{name} must be {'positive' if low else 'an integer >= 0'}, got {x!r}"
    for name, (low, high) in RANGES.items():
        x = c[name]
        if x is None and name == "eps":             # not given: Lemma 4 sets it
            continue
        if not (isinstance(x, (int, float)) and not isinstance(x, bool) and low < x <= high and math.isfinite(x)):
            return (f"{name} must lie in (0, 1], got {x!r}" if high == 1 else
                    f"{name} must be positive and finite, got {x!r}")
    checks = [("alpha", lambda x: 0 <= x < math.inf, ">= 0 and finite"), ("beta", lambda x: 0 <= x <= 1, "in [0, 1]"),
              ("max_grad_norm", lambda x: x > 0, "positive (inf: no clip)"), ("prune", lambda x: 0 <= x < 1, "in [0, 1)")]
    for name, ok, what in checks:
        x = c[name]
        if not (isinstance(x, (int, float)) and not isinstance(x, bool) and ok(x)):
            return f"{name} must be {what}, got {x!r}"
    for name in ("hidden_pi", "hidden_v"):
        x = c[name]
        if not (isinstance(x, list) and x and all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in x)):
            return f"{name} sizes must be positive, got {x!r}"
    if c["M_max"] > M_MAX_LIMIT:
        return f"M_max must be at most {M_MAX_LIMIT} (the paper's is 10; the solver slows down steeply), got {c['M_max']}"
    theorem, rule, top = {"optimal-ess": (5, "2B-1", (M_MAX_LIMIT + 1) // 2), "optimal-tv": (4, "B", M_MAX_LIMIT)}.get(
        c["weights"], (None, None, math.inf))        # the uniform schemes do not use M_max
    if c["algo"] == "geppo" and c["B"] > top:
        return (f"B must be at most {top} with --weights {c['weights']}: Theorem {theorem} needs M_max >= {rule}, "
                f"and M_max is at most {M_MAX_LIMIT}; got {c['B']}")
    if c["n"] < c["minibatches"]:
        return f"n {c['n']} gives fewer samples than --minibatches {c['minibatches']}: raise --n or lower --minibatches"
    if c["total_steps"] < 2 * c["n"]:
        return (f"total_steps {c['total_steps']} must cover the warm-up batch and one update: "
                f"at least 2 * n = {2 * c['n']}")
    return None


def as_flag(problem):
    """check_settings' 'name must ...' as the flag says it: '--name-with-dashes must ...'."""
    name = problem.split(" ")[0]
    return "--" + name.replace("_", "-") + problem[len(name):]


def configure(parser, args):
    """Resolve the per-algorithm and per-env defaults and reject impossible
    settings with an argparse error that names the flag."""
    ppo = args.algo != "geppo"
    env_name = args.env.split("-")[0]
    if args.total_steps is None:
        args.total_steps = 1_000_000
    if args.n is None:      # PPO's N = B n, as the authors size it (2048 at the defaults)
        args.n = args.B * 1024 if ppo else 1024
    given = [f for f in ("weights", "M_max", "prune") if getattr(args, f) != parser.get_default(f)]
    if ppo and given:
        parser.error(f"--{given[0].replace('_', '-')} chooses GePPO's weights; --algo {args.algo} uses one policy (M = 1)")
    if args.lr_actor is None:
        args.lr_actor = {"Ant": 1e-4, "Humanoid": 3e-5}.get(env_name, 3e-4)
    if args.std_mult is None:
        args.std_mult = 0.5 if env_name in ("Ant", "Humanoid") else 1.0
    if args.hidden is not None and (args.hidden_pi or args.hidden_v):
        parser.error("--hidden sets both networks; give it alone, or --hidden-pi and --hidden-v")
    args.hidden_pi = args.hidden_pi or args.hidden or [64, 64]
    args.hidden_v = args.hidden_v or args.hidden or [64, 64]
    del args.hidden
    problem = check_settings(vars(args))
    if problem:
        parser.error(as_flag(problem))
    try:
        nu = np.array([1.0]) if ppo else weights.policy_weights(args.weights, args.B, args.M_max, args.prune)
    except (ValueError, RuntimeError) as e:        # an impossible setting, or a solver that did not converge
        parser.error(f"--weights {args.weights} with --B {args.B} --M-max {args.M_max} --prune {args.prune}: {e}")
    args.nu = nu.tolist()
    args.M = len(nu)
    if args.eps is None:
        args.eps = weights.clip_epsilon(args.eps_ppo, nu)      # Lemma 4, eq. (31)
    args.adaptive_lr = args.algo != "ppo"
    return args


class Interrupt:
    """The first Ctrl-C (or SIGTERM, as a scheduler sends before a time limit)
    asks the loop to stop after the current update, then it checkpoints and
    exits (with status 130); a second Ctrl-C stops at once."""
    requested = stopped_early = False
    run_dir = None

    @classmethod
    def handler(cls, signum, frame):
        cls.requested = True
        signal.signal(signal.SIGINT, signal.default_int_handler)
        print("\ninterrupt: finishing this update, then saving a checkpoint (Ctrl-C again to abort)", flush=True)


def train_interruptibly(cfg, out, resume=False):
    """train() with Interrupt's handlers in place for its whole length, restored after."""
    Interrupt.requested, Interrupt.run_dir = False, out
    old = {sig: signal.signal(sig, Interrupt.handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return train(cfg, out, resume)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def evaluate_run(parser, args):
    """--evaluate RUN_DIR [--episodes K] [--video FILE.gif]: the saved agent's mean-action
    return, and optionally a GIF of its episodes."""
    if args.episodes < 1:
        parser.error(f"--episodes must be positive, got {args.episodes}")
    cfg = read_config(parser, args.evaluate)
    if args.video:
        if not args.video.lower().endswith(".gif"):
            parser.error(f"--video {args.video}: the video is a GIF, give a file name ending in .gif")
        if not os.path.isdir(os.path.dirname(args.video) or "."):
            parser.error(f"--video {args.video}: no directory {os.path.dirname(args.video)} to write it in")
        try:
            import imageio.v3 as iio
        except ImportError:
            parser.error("--video needs imageio: pip install imageio")
    ckpt = load_checkpoint(os.path.join(args.evaluate, "checkpoint.npz"), like={"steps": 0}, env_id=cfg.env)
    try:
        act = load_policy(args.evaluate, ckpt)
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    env = make_env(cfg.env, cfg.env_kwargs, render_mode="rgb_array" if args.video else None)
    if ckpt["obs_mean"].size != env.observation_space.shape[0]:
        parser.error(f"the agent in {args.evaluate} takes observations of size {ckpt['obs_mean'].size}, and {cfg.env} "
                     f"gives {env.observation_space.shape[0]}: config.json and checkpoint.npz belong to different runs")
    frames, every = None, 1
    if args.video:
        check_renders(env, cfg.env, f"python geppo.py --evaluate {args.evaluate} --video {args.video}")
        fps = env.metadata.get("render_fps") or 30
        frames, every = [], math.ceil(fps / 30)     # GIF viewers slow frames under 20 ms down: 30 a second at most
    mean, std, capped = evaluate(env, act, args.episodes, 10**9, frames, every, lambda e: env_failure(cfg.env, e))
    print(f"{cfg.env} {cfg.algo} seed {cfg.seed} at {int(ckpt['steps']):,} steps: "
          f"return {mean:.1f} +- {std:.1f} over {args.episodes} episode{'s' * (args.episodes != 1)} (mean action)"
          + (f"; the env has no time limit, and {capped} of them stopped at {EVAL_CAP:,} steps" if capped else ""))
    if args.video:
        iio.imwrite(args.video, np.stack(frames), duration=1000 * every / fps, loop=0)     # ms a frame, looping
        print(f"wrote {len(frames)} frames ({fps / every:.0f} a second) to {args.video}")


def main(argv=None):
    parser, args = parse_args(argv)
    typed = {x.split("=")[0][2:].replace("-", "_") for x in (sys.argv[1:] if argv is None else argv)
             if x.startswith("--")}                  # flags given, even at their default values
    if args.video and not args.evaluate:
        parser.error("--video records an evaluation: give it with --evaluate RUN_DIR")
    for flag, allowed in (("report", ()), ("evaluate", ("episodes", "video")), ("resume", ("total_steps",))):
        run_dir = getattr(args, flag)
        if run_dir is None:
            continue
        if not run_dir:      # an unset $DIR in a script: it would otherwise start a new run
            parser.error(f"--{flag} got an empty directory name; give the directory of a run started by geppo.py")
        if not os.path.exists(os.path.join(run_dir, "config.json")):
            parser.error(f"{run_dir}: no config.json there; give the directory of a run started by geppo.py")
        ignored = [k for k, v in vars(args).items()
                   if k not in (flag, *allowed) and (k in typed or v != parser.get_default(k))]
        if ignored:
            parser.error(f"--{flag} uses the run's own config.json; it takes "
                         + (" ".join("--" + a.replace("_", "-") for a in allowed) or "no other flag")
                         + f", not --{ignored[0].replace('_', '-')}")
        break
    if args.report:
        read_config(parser, args.report)
        return report(args.report)
    if args.evaluate:
        return evaluate_run(parser, args)
    if args.resume:
        cfg = read_config(parser, args.resume)
        if not os.access(args.resume, os.W_OK):
            parser.error(f"{args.resume} is not writable, and a resumed run writes its log and checkpoint there")
        lock = lock_run_dir(parser, args.resume)
        try:
            if args.total_steps is not None and args.total_steps != cfg.total_steps:
                done = int(load_checkpoint(os.path.join(args.resume, "checkpoint.npz"), like={"steps": 0})["steps"])
                if args.total_steps < done:
                    parser.error(f"--total-steps {args.total_steps} is below the {done:,} steps this run has taken")
                if args.total_steps < done + cfg.n:
                    parser.error(f"--total-steps {args.total_steps} leaves no room for another batch of n = {cfg.n} "
                                 f"after the {done:,} steps this run has taken; give at least {done + cfg.n:,}")
                problem = check_settings({**vars(cfg), "total_steps": args.total_steps})
                if problem:
                    parser.error(as_flag(problem))
                cfg.total_steps = args.total_steps          # a new total: train writes it once the checkpoint loads
            return train_interruptibly(cfg, args.resume, resume=True)
        finally:
            os.close(lock)
    if args.out == "":        # as for --resume: an unset $DIR in a script
        parser.error("--out got an empty directory name; give a directory, or no --out for one under runs/")
    cfg = configure(parser, args)
    env = make_env(cfg.env, cfg.env_kwargs)      # an unknown env or unsupported spaces fail here, before anything is written
    try:                                         # and an env that cannot take its first step
        env.reset(seed=0)
        env.step(env.action_space.sample())
    except Exception as e:
        parser.error(f"{cfg.env} fails on its first step: {type(e).__name__}: {e}")
    check_memory(parser, cfg, env.observation_space.shape[0], env.action_space.shape[0])
    cfg.resume_exact = env_state_saveable(env)
    env.close()
    out = cfg.out or os.path.join("runs", f"{run_name(cfg.env, cfg.algo, cfg.seed)}__{time.strftime('%Y%m%d-%H%M%S')}")
    if os.path.exists(out) and not os.path.isdir(out):
        parser.error(f"--out {out} is a file; give a directory")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        parser.error(f"cannot create --out {out}: {e.strerror}")
    lock = lock_run_dir(parser, out)
    try:
        present = [f for f in RUN_FILES if os.path.exists(os.path.join(out, f))]
        if died_before_checkpoint(out):          # its config.json alone: nothing to lose, so the same command retries
            print(f"note: {out} held {' and '.join(present)} of a run that stopped before its first checkpoint; "
                  "starting afresh")
            for f in present:
                os.remove(os.path.join(out, f))
            present = []
        if "checkpoint.npz" in present:
            parser.error(f"--out {out} holds a run already: continue it with --resume {out}, or choose another --out")
        if present:      # a finished run's logs, or a run whose checkpoint is gone: never overwritten
            parser.error(f"--out {out} holds {' and '.join(present)} of another run; choose another --out, "
                         "or move those files away first")
        config = {k: v for k, v in vars(cfg).items() if k not in ("resume", "evaluate", "report", "video")}
        config.update(out=out, versions=package_versions(), blas=blas_kernels(), code=code_version(),
                      command=command_line(sys.argv))
        if not cfg.resume_exact:
            config["resume_note"] = (f"the position of {cfg.env} cannot be saved (only that of Gymnasium's MuJoCo and "
                                     "classic-control envs can), so a resume starts a fresh episode and is not "
                                     "bit-for-bit the uninterrupted run; the episode it cuts is not counted as "
                                     "finished; inexact_resumes lists the steps of such resumes")
            print(f"note: {config['resume_note']}")
        write_config(out, config)
        print(f"{cfg.algo} on {cfg.env}: n {cfg.n}, M {cfg.M}, nu {np.round(cfg.nu, 4).tolist()}, eps {cfg.eps:.4g}; "
              f"logging to {out}")
        return train_interruptibly(cfg, out)
    finally:
        os.close(lock)


if __name__ == "__main__":
    try:
        main()
        sys.exit(130 if Interrupt.stopped_early else 0)     # a stopped run is not a finished one
    except FloatingPointError as e:
        sys.exit(f"error: {e}")
    except MemoryError as e:
        sys.exit(f"error: out of memory ({e}); lower --n, --B or the network sizes")
    except OSError as e:          # a full disk, a file size limit, a directory made read-only under the run
        d = Interrupt.run_dir
        sys.exit(f"error: cannot write {e.filename or 'a file of the run'}: {e.strerror or e}"
                 + (f"; the last checkpoint is whole: free space or fix the permissions, then continue with "
                    f"python geppo.py --resume {d}" if d and os.path.exists(os.path.join(d, "checkpoint.npz")) else ""))
    except KeyboardInterrupt:
        d = Interrupt.run_dir
        sys.exit(f"aborted; continue with: python geppo.py --resume {d}"
                 if d and os.path.exists(os.path.join(d, "checkpoint.npz")) else "aborted")
