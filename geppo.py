"""GePPO: Generalized Proximal Policy Optimization with Sample Reuse
(Queeney, Paschalidis and Cassandras, NeurIPS 2021), in plain NumPy.

    python geppo.py --env HalfCheetah-v4               # GePPO with the paper's defaults (--help: every flag)
    run_dir = geppo_lab.train(env="Hopper-v4", total_steps=200_000, seed=0)     # the same from Python
    act = geppo_lab.load_policy(run_dir)               # the trained agent, NumPy only: action = act(obs)

The paper's algorithm alone, each function after what it uses: the settings, the
objective and its bounds, the buffer, then `rollout`, `update` and `learn`, the one
loop, whose steps are numbered 1-6 in this code's order (the appendix lists none).
Equation numbers are the appendix's; where the authors' code, the paper and common
practice differ, the comment says which is followed and why. This file imports
only nets.py and vtrace.py; the package geppo_lab, the program, imports it, and
`python geppo.py` hands over to its command line, geppo_lab/cli.py.

Names. Each has one meaning in geppo.py, nets.py, vtrace.py and weights.py. A sample of
age i was collected by pi_{k-i}; pi_k is the policy before the update, pi the one trained.
  code        paper             meaning
  r           pi / pi_{k-i}     the probability ratio of a sample at the policy being trained (PPO's
                                r_t(theta)), or just updated; never the reward, which is rew
  r_k         pi_k / pi_{k-i}   the same ratio at pi_k: the centre of the clip; 1 on the newest batch
  rew         r(s, a)           the reward (the appendix's r): raw in buf, scaled (nets.scale) in update
  G           (none)            buf["G"], S.ep["G"], S.G_stats: G_t = gamma G_{t-1} + rew_t, the discounted
                                sum of the episode's rewards so far (the newest weighs most), whose running
                                std scales rew (common PPO practice, OpenAI Baselines' VecNormalize). Not the
                                return: the textbook G_t, and the authors' reward scale, take the rewards from
                                t on (the reward-to-go)
  nu          nu_i              the policy weight of the batch of age i, i = 0..M-1 (Theorem 1)
  M           M                 the batches kept, len(nu): 4 at Table 2's defaults, 1 for PPO
  B           B = N / n         PPO's batch N in GePPO batches of n (Appendix D: 2048 / 1024 = 2); sets nu (Theorems 2-5)
  M_nu        M nu_i            a sample's weight by its age i, mean 1 over the buffer, so that a plain mean of
                                M_nu x is E_{i~nu} E_{pi_{k-i}}[x]; while the buffer holds only batches < M,
                                batches nu_i / sum_{j<batches} nu_j (age_weights)
  w           M nu_i            nets.value_loss's name for a per-sample weight: update passes M_nu
  n           n                 the new samples per update: Table 2's n (1024) for GePPO; for PPO and
                                PPO-Adapt it holds PPO's batch N (2048), PPO being GePPO with M = 1, n = N
  N           N = B n           no name in the code: PPO's batch, the n of a PPO run
  eps         eps^GePPO         the clip of the run's objective: eps^GePPO = eps_ppo / E_nu[i+1] (Lemma 4)
                                for geppo; for ppo and ppo-adapt (M = 1) that is eps^PPO (cli.configure)
  eps_ppo     eps^PPO           PPO's clip (Table 2: 0.2), from which Lemma 4 sets eps
  adv         A^{pi_k}(s, a)    the V-trace advantage estimate, eq. (42) lambda-averaged (vtrace's A_t),
                                raw; only policy_loss standardises it (eq. (43)), and names that adv_norm
  c           c_t               V-trace's truncated ratio min(c_bar, r_k), eqs. (41)-(42)
  rho         (rho_bar)         no name in the code: Espeholt et al.'s second truncation, which the paper
                                sets equal to c_bar; bound_terms' pi / pi_k is step_ratio
  v, v2       V(s), V(s')       the critic's values of s and of s2 (Adam's second moment is nets.adam_step's
                                state["v"], its local mom2)
  v_target    V_trace(s_t)      the V-trace value target, eq. (41) lambda-averaged (vtrace's V_hat_t)
  s, s2, a    s, s', a          the observation, the next one and the action as sampled (unclipped): raw in
                                buf, s and s2 normalised in update
  theta, phi  (Spinning Up's)   the flat parameter vectors of the policy and of the value network
  S           (none)            the training state: all that a checkpoint holds
"""
import math
import os
from dataclasses import dataclass
from types import SimpleNamespace

# 64-wide layers are too small to gain from BLAS threads, which would only contend
# with other runs for the cores. Set before numpy loads BLAS, so
# the package geppo_lab, the program, imports this file before numpy.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np

if __name__ == "__main__":      # python geppo.py: its directory on sys.path even in safe-path mode (python -P)
    import sys
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import nets
import vtrace

ALGOS = ("geppo", "ppo", "ppo-adapt")


# ----------------------------------------------------------------------------
# The settings: the paper's defaults, each with its symbol and meaning
# ----------------------------------------------------------------------------
@dataclass
class Settings:
    """Every setting the algorithm reads, with its default and, in its comment, its meaning.
    The defaults are Table 2's where it has one, else Appendix D's text (B = 2, Theorem 5's
    weights, 64-64 networks) or the authors' code (M_max, prune, max_grad_norm); but
    reset_every_batch, off here, where the authors' runner always resets (docs/departures.md).
    geppo_lab/cli.py makes a flag of each field but the derived nu, M and adaptive_lr (lr_actor: --lr-actor),
    and the field's comment is the flag's help. cli.configure sets the derived ones, eps
    (Lemma 4), PPO's n and Ant's and Humanoid's lr_actor and std_mult."""
    algo: str = "geppo"          # geppo; ppo (GePPO with M = 1, n = N = 2048, eps 0.2); ppo-adapt (PPO + adaptive lr)
    seed: int = 0                # seeds env, init, sampling, shuffling (one numpy Generator; evaluations: seed + 10^6 + update)
    n: int = 1024                # new samples per update: n for GePPO (1024); for PPO its batch N = B * 1024 (2048)
    B: int = 2                   # B = N / n: PPO's batch N in B GePPO batches (Theorems 2-5); sets nu and PPO's N
    weights: str = "optimal-ess"  # policy weights nu: Theorem 2, 3, 4 or 5 (optimal-ess, the paper's choice)
    M_max: int = 10              # M-bar (Theorems 4, 5): the most prior policies nu may weigh (Theorem 5's optimum: 3B - 2)
    prune: float = 0.01          # weights nu_i below this are dropped and the rest renormalised (the authors' code)
    nu: tuple = None             # derived: nu_i, the weight of the batch of age i, from weights, B, M_max, prune
    M: int = None                # derived: M = len(nu), the batches kept; 1 for PPO
    eps_ppo: float = 0.2         # PPO's clipping parameter eps^PPO
    eps: float = None            # clipping parameter eps^GePPO; default eps^PPO / E_nu[i+1] (Lemma 4, eq. (31); PPO: eps^PPO)
    gamma: float = 0.995         # discount rate gamma
    lam: float = 0.97            # GAE / V-trace parameter lambda
    c_bar: float = 1.0           # V-trace truncation c_bar
    epochs: int = 10             # epochs per update
    minibatches: int = 32        # minibatches per epoch (size = samples in buffer / this)
    lr_actor: float = 3e-4       # initial policy learning rate eta (3e-4; Ant 1e-4, Humanoid 3e-5)
    lr_critic: float = 3e-4      # value function learning rate
    adaptive_lr: bool = None     # derived: whether the adaptive learning rate runs (geppo, ppo-adapt)
    alpha: float = 0.03          # adaptive lr factor alpha: lr /= or *= (1 + alpha)
    beta: float = 0.5            # adaptive lr lower threshold factor beta: band [beta eps/2, eps/2]
    std_mult: float = 1.0        # initial std as a multiple of half the action range (1.0; Ant, Humanoid 0.5)
    max_grad_norm: float = 0.5   # global-norm clip of the actor gradient, the authors' code's (inf: no clip)
    hidden_pi: tuple = (64, 64)  # hidden layer sizes of the policy (64 64; Appendix E's wide experiment: 400 300)
    hidden_v: tuple = (64, 64)   # hidden layer sizes of the value network (64 64)
    dtype: str = "float32"       # precision of the networks and the update (the normalisers' statistics stay float64)
    reset_every_batch: bool = False  # start every batch from env.reset(), the cut episode uncounted (the authors' runner)


# Settings added after runs were made, with the value every run made before had: a
# config.json or checkpoint without the key was made with it
ADDED = {"reset_every_batch": False}


# ----------------------------------------------------------------------------
# The GePPO objective: Theorem 1's surrogate, clipped around r_k (the paper's main text)
# ----------------------------------------------------------------------------
def ratio(logp, logp_beh):
    """The probability ratio pi / pi_beh from log-probabilities: r = pi / pi_{k-i}, or r_k
    at pi_k. The log-ratio is capped at 80 so that float32 (which overflows past 88) gives
    a huge but finite ratio (the authors' code has no cap; a sane run never reaches it)."""
    return np.exp(np.minimum(logp - logp_beh, 80.0))


def age_weights(nu, batches, n):
    """The policy weight M_nu = M nu_i of every sample in a buffer of `batches` batches of
    n, oldest first (the newest batch is i = 0), so that M_nu has mean 1. Why M nu_i: the
    objective is the expectation over i ~ nu of each prior policy's own expectation
    (Theorem 1, eq. (23)), and each age holds 1/M of the buffer, so a plain mean over the
    buffer of M_nu x takes exactly E_{i~nu} E_{pi_{k-i}}[x]. While fewer than M batches
    exist, nu is cut to the ages present and renormalised, and the factor is `batches`,
    their number, in place of M (the authors' warm-up rule; the paper gives none)."""
    M_nu_by_age = batches * nu[:batches] / nu[:batches].sum()
    return np.repeat(M_nu_by_age[::-1], n)


def policy_loss(mean_net, log_std, s, a, logp_beh, r_k, adv, M_nu, eps, grad_mean_net, grad_log_std):
    """GePPO's clipped objective on a minibatch (the paper's main text; the appendix has no
    number for it), eq. (23)'s surrogate E_{i~nu} E_{pi_{k-i}}[r A] clipped around r_k:
        L = -mean( M_nu min(r adv_norm, clip(r, r_k - eps, r_k + eps) adv_norm) ),
    r = pi_theta / pi_{k-i}, r_k = pi_k / pi_{k-i}, adv_norm the V-trace advantage adv
    standardised as eq. (43) asks. Returns L and writes its gradient into grad_mean_net and
    grad_log_std (mean_net: the layers of the mean action mu(s)).

    The clip is centred on r_k and additive; with M = 1, r_k = 1 (to round-off) and this
    is PPO's clipped objective. Why r_k and not 1: a sample of an older policy pi_{k-i}
    has r = 1 at pi_{k-i}, not at the current pi_k, and the trust region is around pi_k.
    What the clip does: eps says roughly how far pi can move from pi_k on a sample while
    the move still pays. Past r_k + eps or r_k - eps, in the direction that improves the
    objective, the clipped term is the smaller and does not depend on r, so the sample
    stops rewarding the move (its gradient is 0). The clip does not stop pi moving
    farther: about a third of the samples end an update at or past it (clip_frac 0.25 to
    0.39 by run, 0.33 on average, in the shipped GePPO runs). The move actually made is
    Lemma 3's TV step, eq. (27) (tv_step), which adapt_lr steers.
    """
    size = len(adv)
    # Forward: the loss, one quantity a line. First adv standardised as eq. (43) asks:
    # centred so that r_k adv has mean zero over i ~ nu
    r_k_M_nu = r_k * M_nu
    x = r_k_M_nu * adv                                           # eq. (43)'s r_k A, weighted by age
    mean_x = x.sum() / size
    centre = mean_x * size / r_k_M_nu.sum()                      # mean(r_k M_nu adv) / mean(r_k M_nu)
    # the scale is the authors' code's, std(r_k M_nu adv) of the raw adv (here as E[x^2] - E[x]^2),
    # which does not give the centred r_k M_nu adv_norm unit spread: we follow the code, whose
    # numbers the paper reports
    spread = math.sqrt(max(x @ x / size - mean_x * mean_x, 0.0))
    adv_norm = (adv - centre) / (spread + 1e-8)
    logp, cache = nets.policy_logp(mean_net, log_std, s, a)
    r = ratio(logp, logp_beh)
    r_clip = np.minimum(np.maximum(r, r_k - eps), r_k + eps)
    r_adv, r_clip_adv = r * adv_norm, r_clip * adv_norm
    surrogate = np.minimum(r_adv, r_clip_adv)                    # per sample: the smaller, pessimistic one
    loss = -(M_nu @ surrogate) / size

    # Backward: dL/dlog pi per sample, then through the network. Where the min takes
    # r adv_norm, the gradient flows through r, and dr/dlog pi = r; where it takes the
    # clipped term, the sample's gradient is 0
    dlogp = (r_adv <= r_clip_adv) * (M_nu * adv_norm) * r / -size
    nets.policy_backward(mean_net, log_std, cache, dlogp, grad_mean_net, grad_log_std)
    return loss


def tv_step(r, r_k, M_nu):
    """Lemma 3, eq. (27): the TV step of an update, E_{i~nu} E_{d^{pi_{k-i}}}[TV(pi, pi_k)(s)]
    = 1/2 E_{i~nu} E_{pi_{k-i}}[|r - r_k|], with r = pi / pi_{k-i} and r_k = pi_k / pi_{k-i},
    the weights M_nu taking E_{i~nu}: how far the update moved the policy."""
    return 0.5 * np.mean(M_nu * np.abs(r - r_k))


def adapt_lr(lr, tv, eps, alpha, beta):
    """The paper's adaptive learning rate (main text; Table 2's alpha, beta), once an update
    as in the authors' code: lr / (1 + alpha) after a TV step (Lemma 3, eq. (27)) above
    eps/2, lr (1 + alpha) after one below beta eps/2, else lr. It steers the TV step toward
    [beta eps/2, eps/2], by a factor 1 + alpha an update, and does not hold it there:
    single updates still leave the band (in the shipped runs 2.6 to 9.5 % of GePPO's
    updates by task, and 0.9 to 12.6 % of PPO-Adapt's, end above eps/2)."""
    if tv > eps / 2:
        return lr / (1 + alpha)
    if tv < beta * eps / 2:
        return lr * (1 + alpha)
    return lr


def bound_terms(r, r_k, adv, M_nu, age, nu, eps):
    """The terms of the paper's bounds on the buffer after an update (eqs. (23), (25),
    (36)), and two diagnostics (clip_frac, approx_kl).

    r = pi / pi_{k-i} (the updated policy), r_k = pi_k / pi_{k-i}, adv the V-trace
    advantage, M_nu = M nu_i per sample, age = i per sample (the ages present: 0..batches-1).
      tv_prior_i  Lemma 2, eq. (25) for pi_{k-i}: 1/2 E_{d^{pi_{k-i}}}[|pi / pi_{k-i} - 1|], TV to pi_{k-i}
      tv_penalty  Theorem 1, eq. (23): E_{i~nu}[TV(pi, pi_{k-i})], the penalty term (without its constant)
      surrogate_before/after  eq. (23)'s first term E_{i~nu} E[(pi / pi_{k-i}) A] at pi = pi_k and after,
                  without its factor 1/(1 - gamma) (a constant that only scales it: 200 at gamma 0.995)
      ess         eq. (36), in samples: (sum M_nu)^2 / sum M_nu^2 = n / sum nu_i^2 on a full buffer
      clip_frac, clip_frac_i  the fraction of all samples / of the age-i samples at or beyond the
                  clip, |r - r_k| >= eps (the authors' outside_clip is the first, counted with > eps)
      approx_kl   KL(pi_k || pi) = E_{pi_k}[x - 1 - log x] with x = pi / pi_k = r / r_k (step_ratio;
                  Schulman's k3 estimator, CleanRL's approx_kl), importance-weighted by r_k on the
                  buffer (the authors log the exact Gaussian KL on the buffer's states, unweighted)
    """
    batches = int(age.max()) + 1
    nu_present = nu[:batches] / nu[:batches].sum()      # the warm-up rule: nu cut to the ages present
    r_change = np.abs(r - r_k)              # per sample: how far this update moved the ratio
    out = {}
    tv_prior = np.array([0.5 * np.mean(np.abs(r[age == i] - 1)) for i in range(batches)])
    out["tv_penalty"] = nu_present @ tv_prior
    out["surrogate_before"], out["surrogate_after"] = np.mean(M_nu * r_k * adv), np.mean(M_nu * r * adv)
    out["ess"] = M_nu.sum() ** 2 / (M_nu @ M_nu)
    step_ratio = r / r_k                    # pi / pi_k: the ratio across this update
    out["approx_kl"] = np.mean(M_nu * r_k * (step_ratio - 1 - np.log(step_ratio)))
    out["clip_frac"] = np.mean(r_change >= eps)
    for i in range(len(nu)):
        out[f"tv_prior_{i}"] = tv_prior[i] if i < batches else ""
        out[f"clip_frac_{i}"] = np.mean(r_change[age == i] >= eps) if i < batches else ""
    return out


# ----------------------------------------------------------------------------
# The buffer: the newest M batches
# ----------------------------------------------------------------------------
def buffer(M, n, obs_dim, act_dim):
    """The newest M batches of n samples: M n rows in the order they were collected,
    so the batch of age i (collected by pi_{k-i}; the newest is i = 0) fills rows
    (M - 1 - i) n to (M - i) n - 1. A row holds one env step, raw: an update normalises
    it with the statistics of the moment (the authors store each batch normalised with
    the statistics of its collection and never normalise it again: docs/departures.md):
      s, a, s2    the observation, the action as sampled (unclipped: its log-probability
                  stays exact) and the observation the env returned (at a time limit the
                  final one, not the reset's)
      logp        log pi_{k-i}(a|s), the behaviour probability, recorded when a was sampled
      rew         the reward, the appendix's r(s, a)
      G           G_t = gamma G_{t-1} + rew_t over the episode so far (the newest reward weighs
                  most), which the reward scale's statistics take
      term, done  the episode truly ended (no V(s2)) / it ended or a time limit cut it
    While fewer than M batches exist (the first M - 1 updates), an update uses only the last
    S.batches of them; the rows above may still hold the warm-up batch, never used. Each
    iteration moves every row n up (drop_oldest), and rollout writes the new batch into the
    last n rows. A checkpoint saves the last (M - 1) n rows, every batch the next update
    can keep."""
    rows = M * n
    return {"s": np.zeros((rows, obs_dim)), "s2": np.zeros((rows, obs_dim)), "a": np.zeros((rows, act_dim)),
            "logp": np.zeros(rows), "rew": np.zeros(rows), "G": np.zeros(rows),
            "term": np.zeros(rows, bool), "done": np.zeros(rows, bool)}


def drop_oldest(buf, n):
    """The oldest batch out: every row moves n up, the last n are the new batch's."""
    for x in buf.values():
        x[:-n] = x[n:]


def present(buf, size, S, dtype):
    """The last `size` rows (the batches present) as the networks see them now, normalised
    with the current statistics (docs/departures.md) in the networks' dtype, and where
    V-trace's pieces end: at every episode end, and at the last row, whose episode goes on
    past what was collected, so its target bootstraps from V(s2) as at a time limit (the
    authors reset the env at every batch and so cut the pieces at every batch's end)."""
    D = {key: col[-size:] for key, col in buf.items()}
    s, s2 = nets.normalize(S.obs_stats, D["s"]).astype(dtype), nets.normalize(S.obs_stats, D["s2"]).astype(dtype)
    rew = nets.scale(S.G_stats, D["rew"]).astype(dtype)
    ends = D["done"].copy()
    ends[-1] = True
    return s, s2, D["a"].astype(dtype), D["logp"].astype(dtype), rew, D["term"], ends


# ----------------------------------------------------------------------------
# The algorithm: one iteration per batch of n new samples
# ----------------------------------------------------------------------------
def rollout(env, S, buf, n, net, gamma, reset_every_batch=False):
    """Collect n steps with the current policy into the last n rows of buf (raw
    inputs, unclipped actions); episodes continue across calls, or, with
    reset_every_batch, the next batch starts from env.reset(), as the authors' runner
    does (docs/departures.md). Returns the undiscounted returns of the episodes that
    finished."""
    low, high, start = env.action_space.low, env.action_space.high, len(buf["a"]) - n
    # the batch's sampling noise, drawn at once: sigma xi and log pi(a|s) of every action
    noise, buf["logp"][-n:] = nets.policy_noise(net.log_std, S.rng.standard_normal((n, len(net.log_std)),
                                                                                    dtype=net.params.dtype))
    finished, o, ep, normalize = [], S.o, S.ep, nets.normalizer(S.obs_stats)     # S.obs_stats holds still here
    for t in range(start, start + n):
        a = nets.policy_mean(net.mean_net, normalize(o).astype(net.params.dtype)) + noise[t - start]
        o2, rew, term, trunc, _ = env.step(np.minimum(np.maximum(a, low), high))   # the env sees a clipped copy
        ep["ret"] += rew
        ep["G"] = gamma * ep["G"] + rew            # the running discounted sum, for the reward scale
        buf["s"][t], buf["a"][t], buf["rew"][t], buf["s2"][t] = o, a, rew, o2
        buf["G"][t], buf["term"][t], buf["done"][t] = ep["G"], term, term or trunc
        if term or trunc:
            finished.append(ep["ret"])
            ep.update(ret=0.0, G=0.0)
            o2, _ = env.reset()
        o = o2
    if reset_every_batch and not buf["done"][-1]:
        # The authors' protocol: the batch's last step is cut as a time limit cuts (V-trace
        # bootstraps from V(s2) there), the cut episode never counts as finished, and the
        # next batch starts from a new episode. An episode that truly ends on the batch's last
        # step counts here; the authors' runner, which checks the batch's end first, drops it
        buf["done"][-1] = True
        ep.update(ret=0.0, G=0.0)
        o, _ = env.reset()
    S.o, S.episodes = o, S.episodes + len(finished)
    return finished


def update(cfg, S, net, buf, check_finite):
    """Steps 2-6 of an iteration, on the batches in the buffer (step 1, collecting, is
    learn's): 2. the batches present and their weights, 3. V-trace, 4. epochs of minibatch
    steps, 5. the TV step with the adaptive learning rate, 6. the normalisers. pi_k, the
    policy before the update, becomes pi_{k+1}. Returns the diagnostics of the update for
    the log."""
    n, nu, eps = cfg.n, np.array(cfg.nu), cfg.eps
    size = S.batches * n

    # 2. The batches present, as the networks see them now, and their weights by age,
    # M_nu = M nu_i (Theorem 1's E_{i~nu}). While the buffer fills (batches < M) eps stays
    # the full nu's, the smaller clip, as in the authors' code: Lemma 4 with nu cut
    # to the ages present would allow 0.2, 0.14 and 0.11 at first.
    s, s2, a, logp_beh, rew, term, ends = present(buf, size, S, net.params.dtype)
    M_nu = age_weights(nu, S.batches, n).astype(net.params.dtype)

    # 3. V-trace, eqs. (41)-(42), with c = min(c_bar, pi_k / pi_{k-i}) per sample. c_bar
    # cuts the trace, so that a product of ratios along an old policy's trajectory
    # cannot grow without bound (variance, at the price of slower contraction); Espeholt
    # et al.'s rho_bar on the last ratio of each term, which sets the bias toward the
    # behaviour policy's values, is the same c_bar here (the appendix: equal in practice).
    r_k = ratio(nets.policy_logp(net.mean_net, net.log_std, s, a)[0], logp_beh)    # pi_k / pi_{k-i}
    v, v2 = nets.value(net.critic, s), nets.value(net.critic, s2)
    adv, v_target = vtrace.vtrace(rew, v, v2, term, ends, np.minimum(cfg.c_bar, r_k), cfg.gamma, cfg.lam)

    # 4. Epochs of minibatch steps, the rows shuffled anew each epoch and cut into
    # minibatches. Each step: the critic's loss 0.5 mean(M_nu (v_target - V(s))^2), weighted
    # by M_nu as the authors' code does (the paper says only that V is fitted by minibatch
    # SGD, not how it uses old data), and the clipped objective (policy_loss); both
    # gradients, then one Adam step for theta and phi (equal to the authors' critic step
    # then actor step: see nets.actor_critic).
    data = {"s": s, "a": a, "logp_beh": logp_beh, "r_k": r_k, "adv": adv, "M_nu": M_nu, "v_target": v_target}
    critic_loss = actor_loss = actor_grad_norm = 0.0
    edges = np.arange(cfg.minibatches + 1) * size // cfg.minibatches
    rates = ((net.theta.size, S.lr), (net.phi.size, cfg.lr_critic))      # Adam's: eta for theta, the critic's for phi
    for epoch in range(cfg.epochs):
        perm = S.rng.permutation(size)
        shuffled = {key: np.take(x, perm, axis=0) for key, x in data.items()}
        for j0, j1 in zip(edges[:-1], edges[1:]):
            mb = {key: x[j0:j1] for key, x in shuffled.items()}
            critic_loss += nets.value_loss(net.critic, mb["s"], mb["v_target"], mb["M_nu"], net.grad_critic)
            actor_loss += policy_loss(net.mean_net, net.log_std, mb["s"], mb["a"], mb["logp_beh"], mb["r_k"],
                                      mb["adv"], mb["M_nu"], eps, net.grad_mean_net, net.grad_log_std)
            # the actor's gradient clipped at global norm 0.5, as in the authors' code (not in Table 2)
            actor_grad_norm += nets.clip_grad_norm(net.grad_theta, cfg.max_grad_norm)
            nets.adam_step(net.params, net.grad, net.opt, rates)
    S.update += 1
    check_finite(f"update {S.update} (step {S.steps})", critic_loss=critic_loss, actor_loss=actor_loss,
                 actor_gradient=actor_grad_norm, policy_parameters=net.theta, value_parameters=net.phi)

    # 5. The TV step of this update, Lemma 3, eq. (27), and the adaptive learning rate,
    # which steers it toward [beta eps/2, eps/2] by a factor 1 + alpha an update (adapt_lr)
    r = ratio(nets.policy_logp(net.mean_net, net.log_std, s, a)[0], logp_beh)     # pi / pi_{k-i}, after the update
    tv = tv_step(r, r_k, M_nu)
    if cfg.adaptive_lr:
        S.lr = adapt_lr(S.lr, tv, eps, cfg.alpha, cfg.beta)
    # the TV steps of the last N = B n samples (B GePPO updates, one PPO update): their sum
    # is the measured counterpart of eq. (37)'s B eps/2, a proxy for the TV moved over them
    # in the spirit of eq. (29) (not a bound: each step is measured on its own buffer)
    S.tv_hist = (S.tv_hist + [tv])[-(cfg.B if cfg.algo == "geppo" else 1):]

    # 6. The normalisers take in the newest batch, after the update as in the authors'
    # code: so pi_k saw that batch in this update as it did when acting (r_k = 1 there)
    nets.stats_update(S.obs_stats, buf["s"][-n:])
    nets.stats_update(S.G_stats, buf["G"][-n:])

    # The diagnostics, for the log
    return {"tv": tv, "tv_target": eps / 2, "lr_actor": S.lr, "entropy": nets.entropy(net.log_std),
            "critic_loss": critic_loss / (cfg.epochs * cfg.minibatches),
            "explained_var": 1 - np.var(v_target - v) / (np.var(v_target) + 1e-12),
            # against PPO's eps^PPO/2 per N samples, which eq. (37)'s B eps/2 equals under Theorems 3
            # and 5's weights and exceeds under Theorems 2 and 4's (by 2B/(B+1) and 1.41 at B = 2)
            "tv_sum_B": sum(S.tv_hist), "tv_sum_B_target": cfg.eps_ppo / 2,
            **bound_terms(r, r_k, adv, M_nu, np.repeat(np.arange(S.batches)[::-1], n), nu, eps)}


def learn(cfg, run):
    """The paper's algorithm (cfg.algo: GePPO, or PPO as its special case M = 1, n = N)
    on run.env with the Settings cfg, until the step budget or a Ctrl-C. S holds all a
    checkpoint holds, so that a resume continues exactly. Returns (theta, phi)."""
    env, n, M = run.env, cfg.n, cfg.M
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(cfg.seed)
    net = nets.actor_critic([obs_dim, *cfg.hidden_pi, act_dim], [obs_dim, *cfg.hidden_v, 1],
                            nets.initial_std(low, high, cfg.std_mult), cfg.dtype, rng)
    buf = buffer(M, n, obs_dim, act_dim)
    S = SimpleNamespace(theta=net.theta, phi=net.phi, adam=net.opt, lr=cfg.lr_actor,
                        batches=0,              # batches in the buffer: fewer than M in the first updates
                        steps=0, update=0, tv_hist=[], episodes=0, o=None,
                        ep={"ret": 0.0, "G": 0.0},      # the running episode's return and its G
                        rng=rng, obs_stats=nets.stats_init(obs_dim), G_stats=nets.stats_init(),
                        buf={key: col[n:] for key, col in buf.items()},     # the M - 1 batches the next update keeps
                        env=env)
    env.action_space.seed(int(rng.integers(2**31)))
    S.o, _ = env.reset(seed=int(rng.integers(2**31)))
    run.restore(S)                                 # a resume: S as the checkpoint left it
    if S.steps == 0:
        # Warm-up: one batch with the initial policy, only to start the normalisers (the
        # authors' code discards one batch too; the paper has none); its steps count here,
        # not in the authors' step budget (docs/departures.md).
        rollout(env, S, buf, n, net, cfg.gamma, cfg.reset_every_batch)
        nets.stats_update(S.obs_stats, buf["s"][-n:])
        nets.stats_update(S.G_stats, buf["G"][-n:])
        S.steps = n
        run.save(S)                                # so a run always has a checkpoint to resume from
    act = lambda o: np.clip(nets.policy_mean(net.mean_net, nets.normalize(S.obs_stats, o)), low, high)
    run.open_log(S, act)                           # evaluations take the mean action, S.obs_stats as it is then
    while run.going(S):                            # stop: the step budget, or a Ctrl-C
        # 1. Collect: the oldest batch leaves the buffer, and pi_k collects n new samples
        drop_oldest(buf, n)
        finished = rollout(env, S, buf, n, net, cfg.gamma, cfg.reset_every_batch)
        run.lap()
        S.steps += n
        S.batches = min(S.batches + 1, M)
        diagnostics = update(cfg, S, net, buf, run.check_finite)        # 2.-6.: pi_k becomes pi_{k+1}
        row = {"steps": S.steps, "update": S.update, "episodes": S.episodes,
               "return_mean": np.mean(finished) if finished else "", **diagnostics}
        run.log(row)
        run.checkpoint(S)
        run.print(row, finished)
    run.finish(S)
    return net.theta, net.phi


if __name__ == "__main__":      # python geppo.py ...: the program is the package's command line, which imports this file
    import runpy
    runpy.run_module("geppo_lab.cli", run_name="__main__")
