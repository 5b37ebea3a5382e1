"""The run as geppo.py's training loop sees it (Run: restore, save, log,
checkpoint, print, going, finish; Interrupt for Ctrl-C), a new run's directory
(new_run_dir), the console's lines and the commands they print, and the report.
The files of a run directory are rundir.py's, the env envs.py's. None of this
is the algorithm: geppo.py is.
"""
import json
import os
import signal
import sys
import time

import numpy as np

from geppo_lab.envs import (CheckedEnv, dict_layout, discard, evaluate, make_env, say_import, set_rng_state, spaces_record,
                            time_limit)
from geppo_lab.rundir import (GEPPO_PY, COUNTERS, RUN_FILES, blas_kernels, blas_threads, check_time_limit, session_differs,
                    check_counters, check_identity, check_like, check_log,
                    check_spaces, code_version, columns, command_line, died_before_checkpoint, is_run_config,
                    load_checkpoint, lock_run_dir, lost_config, open_log, package_versions, read_progress, run_name,
                    run_settings, save_checkpoint, write_config)


# the checkpoint's keys, as a user knows them (check_finite)
QUANTITIES = {"theta": "policy parameters theta", "phi": "value parameters phi", "adam_m": "Adam's first moments",
              "adam_v": "Adam's second moments", "lr": "policy learning rate", "tv_hist": "TV steps of the last updates",
              "ep_ret": "return of the episode under way",
              "ep_G": "discounted return of the episode under way", "o": "observation", "buf_a": "sampled actions",
              "buf_logp": "log-probabilities of the sampled actions", "buf_G": "discounted returns",
              "obs_stats_mean": "observation mean", "obs_stats_var": "observation variance",
              "G_stats_var": "return scale"}


SILENCE = 10.0      # seconds without a console line, within a batch, before its progress line


def check_finite(where, ckpt_path, **quantities):
    """Stop the run, naming the quantity, as soon as one is NaN or infinite
    (ckpt_path: the last good checkpoint, None before the first)."""
    for name, x in quantities.items():
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(
                f"{where}: the {QUANTITIES.get(name, name.replace('_', ' '))} became non-finite, as numbers too "
                "large overflow (lower --lr-actor, --lr-critic or --std-mult, or check the env's rewards and "
                "observations); " + (f"the last good checkpoint is {ckpt_path}" if ckpt_path else
                                      "no checkpoint was written"))


def print_progress(row, finished, cfg, now):
    """One console line: steps, return (the mean of the episodes that ended in this batch),
    the evaluation when one ran (--eval-every), TV step against eps/2, lr, speed, time left."""
    steps, n = row["steps"], cfg.n
    sps = (steps - n) / max(row["time"], 1e-9)
    ret = f"{np.mean(finished):9.1f}" if finished else "no episode ended"
    evaluation = f" | eval {row['eval_return']:9.1f}" if row.get("eval_return", "") != "" else ""
    print(f"steps {steps:>9,} | return {ret}{evaluation} | tv {row['tv']:.4f} / {row['tv_target']:.4f} | "
          f"lr {row['lr_actor']:.2e} | {row['sps']:,.0f} sps | "
          f"{(cfg.total_steps - steps) / max(sps, 1e-9) / 60:.1f} min left", flush=True)
    return now


def minutes(seconds):
    """A duration as the console says it: seconds under a minute, else minutes."""
    return f"{seconds:.0f} s" if seconds < 60 else f"{seconds / 60:.1f} min"


def python_command():
    """This Python as the user can paste it in the working directory: `python` (or
    `python3`) when that name on PATH is this interpreter (an activated venv), else its
    path, relative below the working directory (.venv/bin/python), absolute elsewhere.
    Paths are compared unresolved: a venv's python is a link to the system's, which
    does not see the venv's packages."""
    import shutil
    exe = os.path.abspath(sys.executable)
    for name in ("python", "python3"):
        found = shutil.which(name)
        if found and os.path.abspath(found) == exe:
            return name
    return below_cwd(exe)


def below_cwd(path):
    """path relative to the working directory when it lies below it, else absolute."""
    relative = os.path.relpath(path)
    return os.path.abspath(path) if relative.startswith(os.pardir) else relative


def geppo_command(*args):
    """The command line that runs geppo.py with args, for the user to paste, in the form the
    user started with: `geppo ...` from the installed command (pyproject.toml's script),
    else this Python (python_command) and geppo.py (relative below the working directory)."""
    import shlex
    import shutil
    started, installed = sys.argv[0] if sys.argv else "", shutil.which("geppo")
    if os.path.basename(started) == "geppo" and installed and os.path.abspath(installed) == os.path.abspath(started):
        return shlex.join(["geppo", *args])
    return shlex.join([python_command(), below_cwd(GEPPO_PY), *args])


def report(run_dir):
    """A plain-text summary of a run: weights, eps (and weights.cap_note when M_max binds
    Theorem 4's or 5's optimum), the audit of the four bounds (bound_audit: the TV step's band,
    eq. (37), Lemma 4, the ESS), the learning-rate trajectory and the return (no plotting library)."""
    cfg = json.load(open(os.path.join(run_dir, "config.json")))
    path = os.path.join(run_dir, "progress.csv")
    rows = read_progress(path)
    if not rows:
        raise SystemExit(f"error: {path} has no updates yet")
    lacking = [c for c in ("steps", "time", "tv", "lr_actor", "return_mean") if c not in rows[0]]
    if lacking:
        raise SystemExit(f"error: {path} has no column {lacking[0]}: it is not a log geppo.py wrote")
    col = lambda c: np.array([float(r[c]) for r in rows if r.get(c, "") != ""])
    lr, eps = col("lr_actor"), cfg["eps"]
    returns = col("return_mean")
    q = np.linspace(0, len(lr) - 1, 5).astype(int)
    kwargs = f" {json.dumps(cfg['env_kwargs'])}" if cfg.get("env_kwargs") else ""
    note = run_cap_note(cfg)
    lines = [
        f"{cfg['env']}{kwargs} {cfg['algo']} seed {cfg['seed']}: {int(rows[-1]['steps']):,} of {cfg['total_steps']:,} steps, "
        f"{len(rows)} updates, {float(rows[-1]['time']) / 60:.1f} min",
        f"weights   nu = {np.round(cfg['nu'], 4).tolist()} (M = {cfg['M']}, {cfg['weights'] if cfg['algo'] == 'geppo' else 'PPO'}), "
        f"eps = {eps:.4g} (eps_PPO = {cfg['eps_ppo']}, Lemma 4)",
        *([f"note      {note}"] if note else []),
        *bound_audit(cfg, rows),
        f"lr        {' -> '.join(f'{x:.2e}' for x in lr[q])} (at 0, 25, 50, 75, 100% of updates); "
        f"min {lr.min():.2e}, max {lr.max():.2e}" + ("" if cfg["adaptive_lr"] else " (fixed: no adaptive lr)"),
        f"return    {returns.mean():.1f} averaged over training, {returns[-10:].mean():.1f} over the last 10 "
        f"updates with finished episodes" if returns.size else "return    no episode has finished yet",
    ]
    print("\n".join(lines))
    return lines


def run_cap_note(cfg):
    """weights.cap_note for a GePPO run of Theorem 4's or 5's weights (cfg: config.json's dict
    or the run's settings), None otherwise or when M_max does not bind."""
    get = cfg.get if isinstance(cfg, dict) else lambda k, d=None: getattr(cfg, k, d)
    if get("algo") != "geppo" or get("weights") not in ("optimal-tv", "optimal-ess"):
        return None
    import weights
    try:
        return weights.cap_note(get("weights"), get("B"), get("M_max", 10), get("prune", 0.01))
    except (ValueError, RuntimeError):       # settings the run could not have had: no note to give
        return None


def bound_audit(cfg, rows):
    """report's four audit lines, one per bound, each in one unit: the measured column
    against the scheme's own target, its median and maximum (the ESS's minimum, a lower
    bound's side) and the share of updates beyond the target, the first M - 1 updates (the
    buffer still filling, fewer than M batches in it) counted apart. The targets:
      TV step     `tv` (eq. (27)) in the adaptive rate's band [beta eps/2, eps/2] (Figure 5);
      TV last B   `tv_sum_B`, the sum of the last B TV steps (B = 1 for PPO), against eq. (37)'s
                  B eps/2, beside PPO's eps_PPO/2 (they differ under Theorems 2 and 4);
      penalty     `tv_penalty`, E_{i~nu}[TV(pi, pi_{k-i})], against eps_PPO/2 (Lemma 4, eqs. (29)-(31));
      ESS         `ess` (eq. (36)) in samples against N = B n (PPO: its n), and as a multiple of N."""
    geppo = cfg["algo"] == "geppo"
    eps, eps_ppo, beta, M = cfg["eps"], cfg["eps_ppo"], cfg["beta"], cfg["M"] if geppo else 1
    B = cfg["B"] if geppo else 1
    N = B * cfg["n"]
    fill = min(M - 1, len(rows))
    pct = lambda x: f"{100 * np.mean(x):.1f} %"

    def col(c):
        return np.array([float(r[c]) if r.get(c, "") != "" else np.nan for r in rows])

    def parts(c, say):
        """say(x, full) for the updates on a full buffer and, apart, for the filling ones."""
        x = col(c)
        full, filling = x[fill:], x[:fill]
        text = say(full, True) if full.size else "no update on a full buffer yet"
        if fill:
            text += f"; filling buffer (updates 1-{fill}" if fill > 1 else "; filling buffer (update 1"
            text += f", fewer than M = {M} batches): {say(filling, False)}"
        return text

    def of(x, full):
        return f" of {x.size:,} update{'s' * (x.size != 1)}" if full else ""

    def tv_step(x, full):
        lo, hi = beta * eps / 2, eps / 2
        return (f"median {np.median(x):.4f}, max {x.max():.4f}; inside {pct((x >= lo) & (x <= hi))}, "
                f"above {pct(x > hi)}, below {pct(x < lo)}{of(x, full)}")

    def above(target):
        return lambda x, full: f"median {np.median(x):.4f}, max {x.max():.4f}; above {pct(x > target)}{of(x, full)}"

    def ess(x, full):
        return (f"median {np.median(x):,.0f} samples = {np.median(x) / N:.2f} N, min {x.min():,.0f} = "
                f"{x.min() / N:.2f} N; below N {pct(x < N * (1 - 1e-9))}{of(x, full)}")

    have = lambda c: c in rows[0]
    own = B * eps / 2
    ppo = "the same" if abs(own - eps_ppo / 2) < 1e-12 else f"{eps_ppo / 2:.4f}, above it in {pct(col('tv_sum_B')[fill:] > eps_ppo / 2)}"
    return [
        f"TV step   tv (eq. (27)) in the band [beta eps/2, eps/2] = [{beta * eps / 2:.4f}, {eps / 2:.4f}] "
        f"(Figure 5): {parts('tv', tv_step)}",
        f"TV last B tv_sum_B, the sum of the last B = {B} TV step{'s' * (B != 1)}, against eq. (37)'s B eps/2 = {own:.4f} "
        f"(PPO's eps_PPO/2: {ppo}): {parts('tv_sum_B', above(own))}"
        if have("tv_sum_B") else "TV last B tv_sum_B not logged by this run",
        f"penalty   tv_penalty, E_{{i~nu}}[TV(pi, pi_{{k-i}})] (eq. (23)), against Lemma 4's eps_PPO/2 = "
        f"{eps_ppo / 2:.4f} (eqs. (29)-(31)): {parts('tv_penalty', above(eps_ppo / 2))}"
        if have("tv_penalty") else "penalty   tv_penalty not logged by this run",
        f"ESS       ess (eq. (36)) against N = B n = {B} x {cfg['n']:,} = {N:,} samples (eq. (37) needs ESS >= N): "
        f"{parts('ess', ess)}" if have("ess") else "ESS       ess not logged by this run",
    ]


def record_inexact_resume(cfg, steps):
    """Say on the console and in cfg (inexact_resumes, for config.json) that this resume
    starts a fresh episode, the env's position not being saved (env_state_saveable)."""
    print(f"resume at step {steps:,}: the position of {cfg.env} was not saved, so the run goes on from a fresh "
          "episode and is not bit-for-bit the uninterrupted run (the cut episode is not counted as finished)")
    cfg.inexact_resumes = [*getattr(cfg, "inexact_resumes", []), steps]


def memory_limit():
    """The bytes of memory this process may use: the machine's, or less where a cgroup
    (v2's memory.max, v1's memory.limit_in_bytes) caps it; None where it cannot tell."""
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):         # not POSIX: let the allocation say it
        return None
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = open(path).read().strip()
        except OSError:
            continue
        if text.isdigit():
            have = min(have, int(text))
    return have


def check_memory(parser, cfg, obs_dim, act_dim):
    """Refuse a buffer and networks larger than the memory this process may use (the
    machine's, or its cgroup's) before anything is written."""
    need = cfg.M * cfg.n * (2 * obs_dim + act_dim + 4) * 8 * 2      # the buffer, and the update's copies of it
    sizes = [[obs_dim, *cfg.hidden_pi, act_dim], [obs_dim, *cfg.hidden_v, 1]]
    params = sum(a * b + b for layers in sizes for a, b in zip(layers, layers[1:]))
    widest = max(max(a, b) for layers in sizes for a, b in zip(layers, layers[1:]))
    # parameters, gradients, Adam's two moments and a copy, in float64 at most; the orthogonal init's square
    nets_need = params * 8 * 5 + widest ** 2 * 8 * 3
    have = memory_limit()
    if have is None:
        return
    if nets_need > have:
        parser.error(f"networks of {params:,} parameters (--hidden-pi {' '.join(map(str, cfg.hidden_pi))}, --hidden-v "
                     f"{' '.join(map(str, cfg.hidden_v))}) need about {nets_need / 2**30:,.1f} GiB, and this "
                     f"process may use {have / 2**30:,.1f} GiB: lower the network sizes")
    if need + nets_need > have:
        parser.error(f"a buffer of M n = {cfg.M} x {cfg.n:,} samples needs about {need / 2**30:,.1f} GiB and this "
                     f"machine has {have / 2**30:,.1f} GiB: lower --n or --B")


# ----------------------------------------------------------------------------
# The run: checkpoint, log, evaluations, checks and the interrupt, for the loop
# ----------------------------------------------------------------------------
class Interrupt:
    """The first Ctrl-C (or SIGTERM, as a scheduler sends before a time limit)
    asks the loop to stop after the current update, then it checkpoints and
    exits (with status 130); a second Ctrl-C stops at once. A SIGTERM, however
    many, only asks: a scheduler or a service manager signals every process of a
    job, so a run gets a SIGTERM and its sweep's forwarded Ctrl-C together, and
    the two are one request to checkpoint and stop."""
    requested = stopped_early = False
    run_dir = None

    @classmethod
    def handler(cls, signum, frame):
        cls.requested = True
        ctrl_c = signum == signal.SIGINT
        if ctrl_c:                 # only a Ctrl-C arms the next Ctrl-C's abort
            signal.signal(signal.SIGINT, signal.default_int_handler)
        try:              # os.write: a print could land inside the console line's own, and raise
            os.write(sys.stdout.fileno(), b"\ninterrupt: finishing this update, then saving a checkpoint "
                     + (b"(Ctrl-C again to abort)\n" if ctrl_c else b"(Ctrl-C twice to abort)\n"))
        except (OSError, ValueError, AttributeError):
            pass


def flat_state(S):
    """The checkpoint's arrays of the training state S (a namespace): a dict entry
    {"m": ...} of "adam" becomes "adam_m" (entries named _x are scratch space, not
    state), a random Generator its state as JSON, the env its saved position (env_*),
    a list an array, a number a 0-d array."""
    out = {}

    def put(name, x):
        if isinstance(x, dict):
            for key, v in x.items():
                if not key.startswith("_"):
                    put(f"{name}_{key}", v)
        elif isinstance(x, CheckedEnv):
            put(name, x.get_state())
        elif isinstance(x, np.random.Generator):
            out[name] = json.dumps(x.bit_generator.state)
        else:
            out[name] = np.array(x) if isinstance(x, list) else x
    for key, x in vars(S).items():
        put(key, x)
    return out


def restore_state(S, st):
    """flat_state's inverse, from the checkpoint's arrays st: arrays are written in
    place (the networks' layers and the buffer are views into them), numbers and
    lists replaced, each as the type it has in S."""
    def get(holder, key, name, x):
        if isinstance(x, dict):
            for k, v in list(x.items()):
                if not k.startswith("_"):
                    get(x, k, f"{name}_{k}", v)
        elif isinstance(x, CheckedEnv):
            if x.saveable:
                x.set_state({k: st[f"{name}_{k}"] for k in ("sim", "elapsed", "np_random")})
        elif isinstance(x, np.random.Generator):
            set_rng_state(x.bit_generator, st[name], name)
        elif isinstance(x, np.ndarray):
            x[...] = st[name]
        else:
            holder[key] = st[name].tolist() if isinstance(x, list) else type(x)(st[name])
    for key, x in vars(S).items():
        get(vars(S), key, key, x)


class Run:
    """A run directory as the training loop sees it, one line of the loop per
    concern: restore (a resume), save, log (with the evaluation when one is due
    and the timings), checkpoint (when one is due), print, going (the stop: the
    step budget or a Ctrl-C) and finish. `env` is the run's CheckedEnv. Used as
    `with Run(cfg, out, lock) as run:`, which holds Interrupt's handlers for its length;
    lock (rundir.lock_run_dir's) is the directory's descriptor, into which every file goes."""

    def __init__(self, cfg, out, lock, resume=False):
        self.cfg, self.out, self.resume, self.dir_fd = cfg, out, resume, lock     # lock: the directory's descriptor
        self.ckpt = os.path.join(out, "checkpoint.npz")
        self.settings = run_settings(cfg)
        if resume:            # all that can be checked before the env's module is imported: perhaps another's run
            self.st = load_checkpoint(self.ckpt, like=dict.fromkeys(COUNTERS))
            check_counters(self.st, self.ckpt, cfg.n, cfg.M)
            check_identity(out, cfg, self.st)
            self.rows = check_log(os.path.join(out, "progress.csv"), self.st, columns(cfg.M), cfg.n)
            say_import(cfg.env, os.path.join(out, "config.json"))
        env = make_env(cfg.env, cfg.env_kwargs)
        self.env = CheckedEnv(env, cfg.env, self.go_on)
        # the env's position is saved only when config.json says so: a resume must find what the run saved
        self.env.saveable = self.env.saveable and getattr(cfg, "resume_exact", True)
        spaces = spaces_record(env)           # part of what the run is: a resume on other spaces is another run
        limit = time_limit(env)
        limit = int(limit._max_episode_steps or 0) if limit else 0       # and on another time limit
        if resume:
            check_spaces(self.st, spaces, out, cfg.env)
            check_time_limit(self.st, limit, out, cfg.env)
        self.agent = {"act_low": env.action_space.low, "act_high": env.action_space.high,  # what load_policy needs
                      "spaces": json.dumps(spaces), "time_limit": limit, **dict_layout(env)}
        self.wall0, self.t0, self.logf, self.eval_env = 0.0, time.time(), None, None
        self.t_batch, self.last_print = self.t0, 0.0
        self.env.progress = self.collecting          # a slow env's batch says how far it got
        self.quiet()

    def quiet(self):
        """The console line just printed: the env's progress line is due SILENCE seconds on."""
        self.env.next_say = time.perf_counter() + SILENCE

    def collecting(self, step):
        """The console line of a batch that takes long (a slow env): how far it got."""
        n = self.cfg.n
        done = (step - 1) % n + 1
        rate = (time.time() - self.t_batch) / max(done - 1, 1)
        print(f"collecting: step {done:,} of this batch's {n:,} (environment step {step:,}), "
              f"{rate:.2g} s a step", flush=True)
        self.quiet()

    def go_on(self):
        """How to go on after the env failed, for its messages: from the last good checkpoint,
        with the command that resumes it, or from the start."""
        if os.path.exists(self.ckpt):
            return (f"the last good checkpoint is {self.ckpt}: fix the env, then continue with "
                    f"{geppo_command('--resume', self.out)}")
        return "no checkpoint was written: fix the env, then run the command again"

    def __enter__(self):
        import threading
        Interrupt.requested, Interrupt.run_dir = False, self.out
        main = threading.current_thread() is threading.main_thread()     # signals reach the main thread alone
        self.handlers = {sig: signal.signal(sig, Interrupt.handler) for sig in (signal.SIGINT, signal.SIGTERM)
                         if main}
        return self

    def close_log(self):
        """progress.csv on disk and closed (a run that fails closes it too)."""
        if self.logf and not self.logf.closed:
            os.fsync(self.logf.fileno())
            self.logf.close()

    def __exit__(self, *exc):
        self.close_log()
        for sig, handler in self.handlers.items():
            signal.signal(sig, handler)
        for env in (self.env, self.eval_env):
            env is None or discard(env)       # an env that fails to close must not hide why the run ended

    def restore(self, S):
        """On a resume, S as the checkpoint left it, and the resume recorded in cfg."""
        if not self.resume:
            return
        cfg, st = self.cfg, self.st                  # checked in __init__, but for the shapes of S
        check_like(st, {**flat_state(S), "wall": 0.0, "gym_id": cfg.env}, self.ckpt)
        restore_state(S, st)
        self.wall0, self.env.steps = float(st["wall"]), S.steps
        if not self.env.saveable:
            # The env's position was not saved (config.json says so): go on from a fresh
            # episode. The cut one is not counted as finished, and V-trace must not run
            # across the cut, so its last step ends the piece as a time limit would
            # (bootstrapping from the true next observation stored with it).
            S.o, _ = self.env.reset(seed=int(S.rng.integers(2**31)))
            S.ep.update(ret=0.0, G=0.0)
            if S.buf["done"].size:        # PPO (M = 1) keeps no batch: there is nothing to cut
                S.buf["done"][-1] = True
        if self.room(S.steps):                       # it goes on: from which step, under which code and packages
            print(f"resuming {self.out} from step {S.steps:,} (update {S.update}) to {cfg.total_steps:,} steps")
            now = {"steps": S.steps, "versions": package_versions(), "blas": blas_kernels(),
                   "blas_threads": blas_threads(), "code": code_version()}
            before = (getattr(cfg, "resumes", None) or [vars(cfg)])[-1]      # the session that saved the checkpoint
            differs = session_differs(before, now)
            if differs:       # each sets the round-off: the run goes on, but not bit for bit
                now["differs"] = differs
                print(f"note: resume at step {S.steps:,} under {'; '.join(differs)} (the last session's -> this "
                      "one's): not bit-for-bit the uninterrupted run")
            cfg.resumes = [*getattr(cfg, "resumes", []), now]
            if not self.env.saveable:
                record_inexact_resume(cfg, S.steps)

    def save(self, S):
        """checkpoint.npz of S, never one that a resume could not continue from."""
        if self.logf and not self.logf.closed:    # the log on disk first: no checkpoint ahead of it
            os.fsync(self.logf.fileno())
        st = {**flat_state(S), "wall": self.wall0 + time.time() - self.t0, "gym_id": self.cfg.env,
              "settings": self.settings}
        check_finite(f"step {S.steps}: the checkpoint", self.ckpt if S.steps > self.cfg.n or self.resume else None,
                     **{key: x for key, x in st.items() if np.asarray(x).dtype.kind == "f"})
        save_checkpoint(self.ckpt, {**st, **self.agent}, self.dir_fd)       # the action bounds may be infinite
        self.last_ckpt = S.steps

    def open_log(self, S, act):
        """progress.csv, going on from S's update; act: the policy the evaluations run."""
        cfg = self.cfg
        self.act, self.start_update, self.last_ckpt, self.last_print = act, S.update, S.steps, 0.0
        self.eval_env = CheckedEnv(make_env(cfg.env, cfg.env_kwargs), cfg.env, self.go_on,
                                   evaluation=True) if cfg.eval_every else None
        rows = self.rows if self.resume else []
        self.logf, self.write = open_log(os.path.join(self.out, "progress.csv"), columns(cfg.M), rows, self.dir_fd)
        # the last return and evaluation logged, for the summary: kept here, as the directory may move
        self.last = {c: next(((float(r[c]), int(r["steps"])) for r in reversed(rows) if r[c] != ""), None)
                     for c in ("return_mean", "eval_return")}
        if self.resume:
            write_config(self.out, vars(cfg), self.dir_fd)    # the log is good: a new --total-steps, the resume

    def room(self, steps):
        """Whether another batch of n fits the step budget after steps."""
        return steps + self.cfg.n <= self.cfg.total_steps

    def going(self, S):
        """Whether another batch of n fits the step budget and no Ctrl-C came; starts its clock."""
        self.t_iter, self.env.seconds = time.time(), 0.0
        self.t_batch = self.t_iter
        return self.room(S.steps) and not Interrupt.requested

    def lap(self):
        """The rollout is done: the rest of the iteration is the update's time."""
        self.t_rollout = time.time() - self.t_iter

    def check_finite(self, where, **quantities):
        check_finite(where, self.ckpt, **quantities)

    def log(self, row):
        """One row of progress.csv: row, the evaluation when a multiple of eval_every was
        crossed, and the timings."""
        cfg, steps, n = self.cfg, row["steps"], self.cfg.n
        t_update = time.time() - self.t_iter - self.t_rollout
        due = cfg.eval_every and steps // cfg.eval_every > (steps - n) // cfg.eval_every
        row["eval_return"] = evaluate(self.eval_env, self.act, cfg.episodes,
                                      cfg.seed + 10**6 + row["update"])[0] if due else ""
        now = time.time()
        row.update(sps=n / (now - self.t_iter), time=self.wall0 + now - self.t0, t_env=self.env.seconds,
                   t_policy=self.t_rollout - self.env.seconds, t_update=t_update)
        self.write(row)
        self.last.update({c: (float(row[c]), steps) for c in self.last if row[c] != ""})

    def checkpoint(self, S):
        if S.steps - self.last_ckpt >= self.cfg.checkpoint_every:
            self.save(S)

    def print(self, row, finished):
        now = time.time()
        if now - self.last_print > 5 or not self.room(row["steps"]) or row["eval_return"] != "":
            self.last_print = print_progress(row, finished, self.cfg, now)
            self.quiet()

    def finish(self, S):
        """The last checkpoint, and what the console should know of how the run ended."""
        self.close_log()
        self.save(S)
        Interrupt.stopped_early = self.room(S.steps)     # False when the signal came in the last update
        if self.resume and S.update == self.start_update and not Interrupt.stopped_early:
            print(f"{self.out} has finished: {S.steps:,} of {self.cfg.total_steps:,} steps; "
                  "raise --total-steps to go on")
            return
        print("\n".join(self.summary(S)), flush=True)

    def summary(self, S):
        """The lines that end a run on the console: the steps reached of those asked, the
        wall time, the last return (and evaluation), the run directory, and the commands
        that evaluate and film the saved agent, as the user can paste them."""
        cfg, out, wall = self.cfg, self.out, self.wall0 + time.time() - self.t0
        ret, evaluation = self.last["return_mean"], self.last["eval_return"]
        head = (f"stopped at step {S.steps:,} of {cfg.total_steps:,}" if Interrupt.stopped_early else
                f"finished: {S.steps:,} of the {cfg.total_steps:,} steps asked (--total-steps is rounded down to "
                f"whole batches of n = {cfg.n:,})" if S.steps < cfg.total_steps else f"finished: {S.steps:,} steps")
        session = f" ({minutes(time.time() - self.t0)} of it in this session)" if self.resume else ""
        mujoco = sys.modules.get("mujoco")              # a MuJoCo env without a display renders with MUJOCO_GL
        gl = mujoco and isinstance(getattr(self.env.unwrapped, "model", None), mujoco.MjModel) and (
            os.environ.get("MUJOCO_GL") or (None if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                                            else "egl"))
        return [f"{head} in {minutes(wall)}{session}",
                "  last return    " + (f"{ret[0]:.1f} at step {ret[1]:,}" if ret else "none: no episode has ended yet")
                + (f"; last evaluation {evaluation[0]:.1f} at step {evaluation[1]:,} (mean action)"
                   if evaluation else ""),
                f"  run directory  {out}",
                f"  evaluate it    {geppo_command('--evaluate', out, '--episodes', '10')}",
                f"  watch it       {f'MUJOCO_GL={gl} ' if gl else ''}"
                f"{geppo_command('--evaluate', out, '--episodes', '1', '--video', os.path.join(out, 'agent.gif'))}"
                ] + ([f"  continue with  {geppo_command('--resume', out)}"] if Interrupt.stopped_early else [])


def default_run_dir(parser, cfg):
    """A new directory runs/ENV__ALGO__SEED__TIME of its own, made here: runs started in
    the same second (a loop, or two processes at once) each get one, the later ones
    with a suffix -2, -3, ..., as a directory is made by one process only."""
    base = os.path.join("runs", f"{run_name(cfg.env, cfg.algo, cfg.seed)}__{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        os.makedirs("runs", exist_ok=True)
        for i in range(1, 10**6):
            out = base if i == 1 else f"{base}-{i}"
            try:
                os.mkdir(out)
                return out
            except FileExistsError:
                continue
    except OSError as e:
        parser.error(f"cannot create a run directory under runs/: {e.strerror}; give --out a directory you can write")
    parser.error(f"every name {base}-N is taken; give --out")


def new_run_dir(parser, cfg, argv):
    """The directory of a new run, checked, locked and holding its config.json: cfg.out,
    or runs/ENV__ALGO__SEED__TIME. The env is made, reset, stepped and closed once first
    (checked: a CheckedEnv), so that an unknown env or one that cannot step fails before
    anything is written. A default directory is one no other run has (default_run_dir).
    Returns the directory and its lock (a descriptor: closing it releases the directory).
    parser.error(message) reports a problem (and does not return)."""
    env = CheckedEnv(make_env(cfg.env, cfg.env_kwargs), cfg.env,
                     lambda: "nothing was written: fix the env or its --env-kwargs, then run the command again")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    check_memory(parser, cfg, env.observation_space.shape[0], env.action_space.shape[0])
    cfg.resume_exact = env.saveable
    env.close()
    if cfg.out == "":         # an unset $DIR in a script, or train(out=""): never the default directory
        parser.error("--out got an empty directory name; give a directory, or no --out for one under runs/")
    out = cfg.out if cfg.out is not None else default_run_dir(parser, cfg)
    if os.path.islink(out) and not os.path.exists(out):
        parser.error(f"--out {out} is a symlink to a missing directory ({os.readlink(out)}); create that "
                     "directory first, or give another --out")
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
            parser.error((f"--out {lost_config(out)}, then continue the run with " if "config.json" not in present
                          else f"--out {out} holds a run already: continue it with ")
                         + f"{geppo_command('--resume', out)}, or choose another --out")
        if "config.json" in present and not is_run_config(os.path.join(out, "config.json")):
            parser.error(f"--out {out} holds another program's config.json (not a run's settings); choose another "
                         "--out, or move it away first")
        if present:      # a finished run's logs, or a run whose checkpoint is gone: never overwritten
            parser.error(f"--out {out} holds {' and '.join(present)} of another run; choose another --out, "
                         "or move those files away first")
        config = {k: v for k, v in vars(cfg).items() if k not in ("resume", "evaluate", "report", "video")}
        config.update(out=out, versions=package_versions(), blas=blas_kernels(), blas_threads=blas_threads(),
                      code=code_version(), command=command_line(argv))
        if not cfg.resume_exact:
            config["resume_note"] = (f"the position of {cfg.env} cannot be saved (only that of Gymnasium's MuJoCo and "
                                     "classic-control envs can), so a resume starts a fresh episode and is not "
                                     "bit-for-bit the uninterrupted run; the episode it cuts is not counted as "
                                     "finished; inexact_resumes lists the steps of such resumes")
            print(f"note: {config['resume_note']}")
        write_config(out, config)
    except BaseException:
        os.close(lock)
        raise
    note = run_cap_note(cfg)          # Theorem 4's or 5's optimum cut by M_max: said before anything runs
    print(f"{cfg.algo} on {cfg.env}: n {cfg.n}, M {cfg.M}, nu {np.round(cfg.nu, 4).tolist()}"
          + (f" ({note})" if note else "") + f", eps {cfg.eps:.4g}; logging to {out}")
    return out, lock
