"""GePPO: Generalized Proximal Policy Optimization with Sample Reuse
(Queeney, Paschalidis and Cassandras, NeurIPS 2021), in plain NumPy.

    python geppo.py --env HalfCheetah-v4               # GePPO with the paper's defaults (cli.py: every flag)
    run_dir = cli.train(env="Hopper-v4", total_steps=200_000, seed=0)     # the same from Python
    act = geppo.load_policy(run_dir)                   # the trained agent, NumPy only: action = act(obs)

This file is the paper's algorithm alone, in the paper's order: the objective and
its bounds, then `learn`, the algorithm as one loop (collect, weights, V-trace,
epochs of minibatch steps, TV step and adaptive learning rate, normalisers), with
its rollout and update beside it. Equation numbers are those of the paper's
appendix. Where the authors' code, the paper and common practice differ, the
comment says which is followed and why. What makes it a program lives elsewhere,
and imports this file, never the other way: the env as the loop steps it in
envs.py (`CheckedEnv`), the run's checkpoint, log and interrupt in runs.py (`Run`),
the command line in cli.py, the trained agent in agent.py.
"""
import math
import os
from types import SimpleNamespace

# 64-wide layers gain nothing from BLAS threads and lose a lot when the cores are
# busy (measured: 10x slower beside two other runs); set before numpy loads BLAS.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np

import nets
import vtrace

ALGOS = ("geppo", "ppo", "ppo-adapt")


# ----------------------------------------------------------------------------
# The GePPO objective: Theorem 1's surrogate, clipped around r_k (the paper's main text)
# ----------------------------------------------------------------------------
def age_weights(nu, batches, n):
    """The policy weight of every sample in a buffer of `batches` batches of n, oldest
    first: w = M nu_i for a sample of age i (the newest batch is i = 0), so that
    w has mean 1. Why M nu_i: the objective is the expectation over i ~ nu of each
    prior policy's own expectation (Theorem 1), and each age holds 1/M of the buffer,
    so a plain mean over the buffer of w x takes exactly E_{i~nu} E_{pi_{k-i}}[x].
    While fewer than M batches exist, nu is cut to the ages present and
    renormalised, and M is their number (the authors' warm-up rule)."""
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


def policy_loss(mu, log_std, s, a, logp_beh, r_k, adv, w, eps, grad_mu, grad_log_std):
    """GePPO's clipped objective (the paper's main text; the appendix has no number for
    it): L = -mean( w min(r A, clip(r, r_k - eps, r_k + eps) A) ) over a minibatch, its
    gradient written into grad_mu and grad_log_std (mu: the mean network's layers).
    r = pi_theta / pi_beh,
    r_k = pi_k / pi_beh, w = M nu_age.

    A is first standardised as eq. (43) asks: centred so that r_k A has mean
    zero over the samples of the prior policies, i ~ nu (the weights w take
    that expectation over the buffer): m_A = mean(r_k w A) / mean(r_k w). The
    scale is the authors' code's, sigma = std(r_k w A) of the raw A (one pass here,
    two there: the same to round-off), which does not give the centred r_k w A
    unit spread; we follow the code, whose numbers the paper reports.
    The clip is centred on r_k and additive; with M = 1, r_k = 1 (to round-off) and
    this is PPO's clipped objective. Why r_k and not 1: a sample of an older policy
    pi_{k-i} has r = 1 at pi_{k-i}, not at the current pi_k, and the trust region is
    around pi_k; |r - r_k| <= eps bounds how far this update moves pi from pi_k,
    measured on that sample (Lemma 3's TV step, eq. (27)).
    """
    size, rkw = len(adv), r_k * w
    x = rkw * adv
    mean_x = x.sum() / size
    A = (adv - mean_x * size / rkw.sum()) / (math.sqrt(max(x @ x / size - mean_x * mean_x, 0.0)) + 1e-8)
    logp, cache = nets.policy_logp(mu, log_std, s, a)
    r = ratio(logp, logp_beh)
    rA, clipped_A = r * A, np.minimum(np.maximum(r, r_k - eps), r_k + eps) * A
    wA = w * A
    loss = -(w @ np.minimum(rA, clipped_A)) / size
    # where the min takes r A, the gradient flows through r, and dr/dlog pi = r
    nets.policy_backward(mu, log_std, cache, (rA <= clipped_A) * wA * r / -size, grad_mu, grad_log_std)
    return loss


def tv_step(r, r_k, w):
    """Lemma 3, eq. (27): the TV step of an update, 1/2 E_{i~nu} E_{pi_{k-i}}[|r - r_k|]
    with r = pi / pi_{k-i} and r_k = pi_k / pi_{k-i}, the weights w taking E_{i~nu}."""
    return 0.5 * np.mean(w * np.abs(r - r_k))


def bound_terms(r, r_k, adv, w, age, nu, eps):
    """The quantities of the paper's bounds on the buffer, after an update.

    r = pi / pi_{k-i} (the updated policy), r_k = pi_k / pi_{k-i}, adv the V-trace
    advantage, w = M nu_i per sample, age = i per sample (the ages present: 0..batches-1).
      tv_prior_i  Lemma 2, eq. (25) for pi_{k-i}: 1/2 E_{d^{pi_{k-i}}}[|pi / pi_{k-i} - 1|], TV to pi_{k-i}
      tv_penalty  Theorem 1, eq. (23): E_{i~nu}[TV(pi, pi_{k-i})], the penalty term (without its constant)
      surrogate_before/after  eq. (23)'s first term E_{i~nu} E[(pi / pi_{k-i}) A] at pi = pi_k and after,
                  without its factor 1/(1 - gamma) (a constant that only scales it: 200 at gamma 0.995)
      ess         eq. (36), in samples: (sum w)^2 / sum w^2 = n / sum nu_i^2 on a full buffer
      clip_frac_i the fraction of age-i samples at or beyond the clip, |r - r_k| >= eps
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
# The algorithm: one iteration per batch of n new samples
# ----------------------------------------------------------------------------
def networks(cfg, obs_dim, act_dim, low, high, rng):
    """Separate policy-mean and value MLPs (Appendix D). Policy theta and value phi
    share one flat vector (and one gradient vector), so one Adam call steps both: the
    two losses do not depend on each other's parameters, so this equals the authors'
    critic step followed by an actor step (up to Adam's epsilon, docs/departures.md).
    mu: the layers of the mean mu(s) (views into theta), log_std: log sigma, critic:
    the layers of V(s)."""
    sizes_pi, sizes_v = [obs_dim, *cfg.hidden_pi, act_dim], [obs_dim, *cfg.hidden_v, 1]
    theta = nets.policy_init(sizes_pi, nets.initial_std(low, high, cfg.std_mult), rng)
    params = np.concatenate([theta, nets.value_init(sizes_v, rng)]).astype(cfg.dtype)
    theta, phi = params[:theta.size], params[theta.size:]
    grad = np.zeros_like(params)
    *mu, log_std = nets.views(theta, nets.policy_shapes(sizes_pi))
    *grad_mu, grad_log_std = nets.views(grad[:theta.size], nets.policy_shapes(sizes_pi))
    return SimpleNamespace(params=params, grad=grad, theta=theta, phi=phi, mu=mu, log_std=log_std,
                           critic=nets.views(phi, nets.layer_shapes(sizes_v)), grad_theta=grad[:theta.size],
                           grad_mu=grad_mu, grad_log_std=grad_log_std,
                           grad_critic=nets.views(grad[theta.size:], nets.layer_shapes(sizes_v)),
                           opt=nets.adam_init(params))


def learn(cfg, run):
    """The paper's algorithm (cfg.algo: GePPO, or PPO as its special case M = 1) on
    run.env, until cfg.total_steps environment steps or a Ctrl-C. S holds everything
    a checkpoint holds, so that a resume continues exactly. Returns (theta, phi)."""
    env, n, M = run.env, cfg.n, cfg.M
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(cfg.seed)
    net = networks(cfg, obs_dim, act_dim, low, high, rng)
    # The buffer: the newest M batches, oldest first, in time order, inputs raw
    buf = {"s": np.zeros((M * n, obs_dim)), "s2": np.zeros((M * n, obs_dim)), "a": np.zeros((M * n, act_dim)),
           "logp": np.zeros(M * n), "rew": np.zeros(M * n), "ret": np.zeros(M * n),
           "term": np.zeros(M * n, bool), "done": np.zeros(M * n, bool)}
    S = SimpleNamespace(theta=net.theta, phi=net.phi, adam=net.opt, lr=cfg.lr_actor,
                        batches=0,              # batches in the buffer: fewer than M in the first updates
                        steps=0, update=0, tv_hist=[], episodes=0, o=None,
                        ep={"ret": 0.0, "G": 0.0},      # the running episode's return and discounted return
                        rng=rng, obs=nets.stats_init(obs_dim), ret=nets.stats_init(),   # obs, return normalisers
                        buf={x: v[n:] for x, v in buf.items()},     # the M - 1 batches the next update keeps
                        env=env)
    env.action_space.seed(int(rng.integers(2**31)))
    S.o, _ = env.reset(seed=int(rng.integers(2**31)))
    run.restore(S)                                 # a resume: S as the checkpoint left it
    if S.steps == 0:
        # Warm-up: one batch with the initial policy, only to start the normalisers
        # (the authors discard one batch too); its steps count toward the budget.
        rollout(env, S, buf, n, net, cfg.gamma)
        nets.stats_update(S.obs, buf["s"][-n:])
        nets.stats_update(S.ret, buf["ret"][-n:])
        S.steps = n
        run.save(S)                                # so a run always has a checkpoint to resume from
    act = lambda o: np.clip(nets.policy_mean(net.mu, nets.normalize(S.obs, o)), low, high)   # S.obs as it is then
    run.open_log(S, act)                           # act: the mean action, which the evaluations take
    while run.going(S):                            # stop: the step budget, or a Ctrl-C
        # 1. Collect n new samples with pi_k; the oldest batch leaves the buffer
        for x in buf.values():
            x[:-n] = x[n:]
        finished = rollout(env, S, buf, n, net, cfg.gamma)
        run.lap()
        S.steps += n
        S.batches = min(S.batches + 1, M)
        diagnostics = update(cfg, S, net, buf, run.check_finite)          # steps 2-6
        row = {"steps": S.steps, "update": S.update, "episodes": S.episodes,
               "return_mean": np.mean(finished) if finished else "", **diagnostics}
        run.log(row)
        run.checkpoint(S)
        run.print(row, finished)
    run.finish(S)
    return net.theta, net.phi


def rollout(env, S, buf, n, net, gamma):
    """Collect n steps with the current policy into the last n rows of buf (raw
    inputs, unclipped actions); episodes continue across calls. Returns the returns
    of the episodes that finished."""
    low, high, start = env.action_space.low, env.action_space.high, len(buf["a"]) - n
    # the batch's sampling noise, drawn at once: sigma xi and log pi(a|s) of every action
    noise, buf["logp"][-n:] = nets.policy_noise(net.log_std, S.rng.standard_normal((n, len(net.log_std)),
                                                                                    dtype=net.params.dtype))
    finished, o, ep = [], S.o, S.ep
    for t in range(start, start + n):
        a = nets.policy_mean(net.mu, nets.normalize(S.obs, o).astype(net.params.dtype)) + noise[t - start]
        o2, rew, term, trunc, _ = env.step(np.minimum(np.maximum(a, low), high))   # the env sees a clipped copy
        ep["ret"] += rew
        ep["G"] = gamma * ep["G"] + rew            # forward discounted return, for the reward scale
        buf["s"][t], buf["a"][t], buf["rew"][t], buf["s2"][t] = o, a, rew, o2
        buf["ret"][t], buf["term"][t], buf["done"][t] = ep["G"], term, term or trunc
        if term or trunc:
            finished.append(ep["ret"])
            ep.update(ret=0.0, G=0.0)
            o2, _ = env.reset()
        o = o2
    S.o, S.episodes = o, S.episodes + len(finished)
    return finished


def update(cfg, S, net, buf, check_finite):
    """Steps 2-6 of an iteration on the batches in the buffer: weights, V-trace,
    epochs of minibatch steps, the TV step with the adaptive learning rate, and the
    normalisers. Returns the diagnostics of the update for the log."""
    n, nu, eps, dt = cfg.n, np.array(cfg.nu), cfg.eps, net.params.dtype
    size = S.batches * n
    D = {x: v[-size:] for x, v in buf.items()}          # the data of the batches present

    # 2. Policy weights by age, w = M nu_i. While the buffer fills (batches < M)
    #    eps stays the full nu's, the smaller clip, as in the authors' code: Lemma 4
    #    with nu cut to the ages present would allow 0.2, 0.14 and 0.11 at first.
    w = age_weights(nu, S.batches, n).astype(dt)

    # 3. V-trace, eqs. (41)-(42), with c = min(c_bar, pi_k / pi_{k-i}) per sample;
    #    inputs normalised with the current statistics (docs/departures.md).
    #    Truncating c keeps the product of ratios along a trajectory from exploding
    #    on old samples, at the price of a bias toward the behaviour policy's values.
    s, s2 = nets.normalize(S.obs, D["s"]).astype(dt), nets.normalize(S.obs, D["s2"]).astype(dt)
    rew = nets.scale(S.ret, D["rew"]).astype(dt)
    a, logp_beh = D["a"].astype(dt), D["logp"].astype(dt)       # logp_beh: recorded when a was sampled
    r_k = ratio(nets.policy_logp(net.mu, net.log_std, s, a)[0], logp_beh)    # pi_k / pi_{k-i}
    v, v2 = nets.value(net.critic, s), nets.value(net.critic, s2)
    ends = D["done"].copy()
    ends[-1] = True                                                 # the buffer's end cuts the recursion
    adv, v_target = vtrace.vtrace(rew, v, v2, D["term"], ends, np.minimum(cfg.c_bar, r_k), cfg.gamma, cfg.lam)

    # 4. Epochs of minibatch steps on the clipped objective: a critic step, then an
    #    actor step. Shuffled once an epoch, so that each minibatch is a slice.
    data = {"s": s, "a": a, "logp_beh": logp_beh, "r_k": r_k, "adv": adv, "w": w, "v_target": v_target}
    critic_loss = actor_loss = actor_grad_norm = 0.0
    edges = np.arange(cfg.minibatches + 1) * size // cfg.minibatches
    rates = ((net.theta.size, S.lr), (net.phi.size, cfg.lr_critic))      # Adam's: eta for theta, the critic's for phi
    for epoch in range(cfg.epochs):
        perm = S.rng.permutation(size)
        shuffled = {key: np.take(x, perm, axis=0) for key, x in data.items()}
        for j0, j1 in zip(edges[:-1], edges[1:]):
            mb = {key: x[j0:j1] for key, x in shuffled.items()}
            critic_loss += nets.value_loss(net.critic, mb["s"], mb["v_target"], mb["w"], net.grad_critic)
            actor_loss += policy_loss(net.mu, net.log_std, mb["s"], mb["a"], mb["logp_beh"], mb["r_k"], mb["adv"],
                                      mb["w"], eps, net.grad_mu, net.grad_log_std)
            actor_grad_norm += nets.clip_grad_norm(net.grad_theta, cfg.max_grad_norm)
            nets.adam_step(net.params, net.grad, net.opt, rates)
    S.update += 1
    check_finite(f"update {S.update} (step {S.steps})", critic_loss=critic_loss, actor_loss=actor_loss,
                 actor_gradient=actor_grad_norm, policy_parameters=net.theta, value_parameters=net.phi)

    # 5. The TV step of this update, Lemma 3, eq. (27), and the adaptive
    #    learning rate that keeps it inside [beta eps/2, eps/2]
    r = ratio(nets.policy_logp(net.mu, net.log_std, s, a)[0], logp_beh)     # pi / pi_{k-i}, after the update
    tv = tv_step(r, r_k, w)
    if cfg.adaptive_lr:
        S.lr = adapt_lr(S.lr, tv, eps, cfg.alpha, cfg.beta)
    S.tv_hist = (S.tv_hist + [tv])[-(cfg.B if cfg.algo == "geppo" else 1):]   # eq. (37): the TV moved per N = B n

    # 6. The normalisers take in the newest batch
    nets.stats_update(S.obs, buf["s"][-n:])
    nets.stats_update(S.ret, buf["ret"][-n:])
    return {"tv": tv, "tv_target": eps / 2, "lr_actor": S.lr, "entropy": nets.entropy(net.log_std),
            "critic_loss": critic_loss / (cfg.epochs * cfg.minibatches),
            "explained_var": 1 - np.var(v_target - v) / (np.var(v_target) + 1e-12),
            "tv_per_N": sum(S.tv_hist), "tv_per_N_ppo": cfg.eps_ppo / 2,
            **bound_terms(r, r_k, adv, w, np.repeat(np.arange(S.batches)[::-1], n), nu, eps)}


def load_policy(run_dir):
    """The agent saved in run_dir as act(obs) -> action, NumPy only (agent.load_policy)."""
    import agent
    return agent.load_policy(run_dir)


if __name__ == "__main__":      # python geppo.py ...: the program is the command line, cli.py, which imports this file
    import runpy
    runpy.run_module("cli", run_name="__main__")
