"""How fast is GePPO here, measured against the environment it trains on.

    python -m geppo_lab.bench [--env HalfCheetah-v4] [--steps 50000] [--repeats 3] [--quick] [--json FILE] [--geppo-args "..."]
    python -m geppo_lab.bench --hidden-pi 400 300 --sb3-python /path/to/venv/bin/python   # Appendix E's wide policy, SB3 beside it
    python -m geppo_lab.bench --self-check        # checks the benchmark's own reference code, in a second

Measured side by side in one run (OMP_NUM_THREADS=1 everywhere, one core each):
  env alone      gym.make(env) stepped with actions drawn beforehand: the limit
                 no training loop can beat. Physics alone is mj_step only.
  training       geppo.py --algo geppo / ppo in a child process, with the networks
                 of --hidden-pi and --hidden-v (64 64 each): wall time, peak
                 RSS (wait4), and sps = (steps - warm-up batch) / the `time` of
                 the last progress.csv row (seconds since just before the warm-up
                 rollout, so it excludes start-up; geppo.py's progress line shows
                 the speed of the latest iteration instead). --repeats rounds,
                 the limit measured again after every run. "1M steps" is 10^6 / sps.
  time split     the t_env, t_policy, t_update columns of progress.csv summed;
                 "other" is the logged time they leave (warm-up batch, logging).
  V-trace, nets  vtrace.vtrace against a plain loop; one critic step; one action;
                 one minibatch step on 128 and on 8 rows (NumPy's fixed cost), Adam.
  wide step      where the arithmetic dominates: the minibatch step of geppo.py's
                 update with a --wide (400 300) policy and the --hidden-v critic,
                 in float32, on 128 rows (GePPO's 4,096 / 32) and 64 (PPO's
                 2,048 / 32), against np.matmul of the same matrix products on the
                 same thread (the machine's practical limit), interleaved in rounds,
                 medians of CPU time; its GFLOP/s, and where the rest of the time goes.
  SB3            stable_baselines3.PPO with its defaults and the same layer sizes,
                 if it is installed (in this interpreter or --sb3-python's).
Reading the ratios: training sps / env-alone sps is the share of the time the
loop leaves to the simulator; 100% would mean learning costs nothing. On a
shared machine absolute numbers drift by 20-30 % within minutes: each run is
held against the limits measured just before and after it, and the median
ratio over the rounds is reported. The speed targets are for the default
64-64 networks; the wide step's is step / matmul >= 70 %.
"""
import argparse, csv, datetime, json, os, shlex, subprocess, sys, tempfile, time, timeit, warnings
from importlib.metadata import version

os.environ["OMP_NUM_THREADS"] = "1"      # before numpy loads BLAS, and inherited by every child
import numpy as np

import vtrace
from geppo_lab.rundir import GEPPO_PY

HERE = os.path.dirname(GEPPO_PY)     # the clone: geppo.py and its git history
MiB = 1024.0                             # ru_maxrss is in KiB on Linux


def env_alone(env_id, steps):
    """Steps/s of gym.make(env) with its default wrappers, and of MuJoCo's physics alone."""
    import gymnasium as gym
    import mujoco
    env, rng = gym.make(env_id), np.random.default_rng(0)
    space = env.action_space      # drawn beforehand, so the loop times env.step and nothing else
    acts = rng.uniform(space.low, space.high, (steps, *space.shape)).astype(space.dtype)
    env.reset(seed=0)
    t = time.perf_counter()
    for a in acts:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    out = {"env_sps": steps / (time.perf_counter() - t)}
    u, t = env.unwrapped, time.perf_counter()
    if hasattr(u, "model"):       # the C integrator alone, none of the env's Python: frame_skip mj_steps per env step
        for _ in range(steps):
            mujoco.mj_step(u.model, u.data, nstep=u.frame_skip)
        out.update(physics_sps=steps / (time.perf_counter() - t), frame_skip=u.frame_skip)
    return out, env.observation_space.shape[0], space.shape[0]


def run_child(cmd, log_path):
    """Run cmd to completion; its wall time, its own CPU time (user + system) and
    peak RSS (wait4, not ours)."""
    with open(log_path, "w") as log:
        t = time.perf_counter()     # cwd: MuJoCo's MUJOCO_LOG.TXT lands in the temporary directory
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=os.path.dirname(log_path))
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t
    p.returncode = os.waitstatus_to_exitcode(status)     # so Popen does not wait again
    if p.returncode:
        raise SystemExit(f"error: {shlex.join(cmd)} exited with {p.returncode}:\n{open(log_path).read()[-2000:]}")
    return wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / MiB


def split(rows):
    """Seconds in env.step, the rest of the rollout, the update; None without the columns."""
    cols = ("t_env", "t_policy", "t_update")
    if not rows or not set(cols) <= rows[0].keys():
        return None
    parts = {c: sum(float(r[c]) for r in rows) for c in cols}
    return {**parts, "other": float(rows[-1]["time"]) - sum(parts.values())}


def sizes_flags(a):
    return ["--hidden-pi", *map(str, a.hidden_pi), "--hidden-v", *map(str, a.hidden_v)]


def train(env_id, algo, steps, extra, tmp):
    os.makedirs(tmp, exist_ok=True)
    out = os.path.join(tmp, algo)
    cmd = [sys.executable, os.path.join(HERE, "geppo.py"), "--env", env_id, "--algo", algo, "--total-steps",
           str(steps), "--out", out, "--checkpoint-every", str(10**9), *extra]
    wall, cpu, rss = run_child(cmd, out + ".log")
    rows = list(csv.DictReader(open(os.path.join(out, "progress.csv"))))
    n = json.load(open(os.path.join(out, "config.json")))["n"]
    steps, t, s = int(rows[-1]["steps"]), float(rows[-1]["time"]), split(rows)
    res = {"steps": steps, "n": n, "updates": len(rows), "time": t, "sps": (steps - n) / t,   # the warm-up batch earns no credit
           "wall": wall, "cpu": cpu, "rss_mib": rss, "split": s}
    if s:
        res.update(update_ms_per_1024=1e3 * s["t_update"] / (len(rows) * n) * 1024, update_ms=1e3 * s["t_update"] / len(rows))
    return res


def measure_training(a, tmp):
    """--repeats rounds of GePPO then PPO, one run at a time (two at once would
    share the 2 cores), each run held against the mean of the env-alone limits
    measured just before and just after it (the module's docstring says why)."""
    limits, runs = [env_alone(a.env, a.env_steps)[0]["env_sps"]], {"geppo": [], "ppo": []}
    for i in range(a.repeats):
        for algo in runs:
            run = train(a.env, algo, a.steps, sizes_flags(a) + shlex.split(a.geppo_args), os.path.join(tmp, str(i)))
            limits.append(env_alone(a.env, a.env_steps)[0]["env_sps"])
            run["ratio"] = run["sps"] / np.mean(limits[-2:])
            runs[algo].append(run)
    out = {"env_sps_runs": limits}
    for algo, rs in runs.items():
        ratios = [r["ratio"] for r in rs]
        median = rs[int(np.argsort(ratios)[(len(rs) - 1) // 2])]      # the run with the median ratio
        out[algo] = {**median, "ratio_runs": ratios, "rss_mib": max(r["rss_mib"] for r in rs)}
    return out


SB3_CHILD = """
import json, sys, time
try:
    import stable_baselines3, torch, gymnasium as gym
except ImportError as e:
    print(json.dumps({"skip": str(e)})); sys.exit()
torch.set_num_threads(1)
pi, vf = json.loads(sys.argv[3])        # its defaults but the layer sizes (64 64 each: its default too)
model = stable_baselines3.PPO("MlpPolicy", gym.make(sys.argv[1]), device="cpu", seed=0,
                              policy_kwargs={"net_arch": {"pi": pi, "vf": vf}})
t = time.perf_counter()
model.learn(total_timesteps=int(sys.argv[2]))
print(json.dumps({"steps": model.num_timesteps, "time": time.perf_counter() - t,
                  "version": stable_baselines3.__version__, "torch": torch.__version__.split("+")[0]}))
"""


def sb3(env_id, steps, hidden_pi, hidden_v, python, tmp):
    """SB3's PPO in its own process, so its peak RSS (torch included) is its own;
    python: an interpreter that has stable_baselines3 (it may live in another venv)."""
    log = os.path.join(tmp, "sb3.log")
    wall, cpu, rss = run_child([python, "-c", SB3_CHILD, env_id, str(steps), json.dumps([hidden_pi, hidden_v])], log)
    res = json.loads([line for line in open(log) if line.startswith("{")][-1])    # warnings share the log
    if "skip" not in res:
        res.update(sps=res["steps"] / res["time"], wall=wall, cpu=cpu, rss_mib=rss)
    return res


def best(f, number, repeat=7):
    """Best of several repeats, in seconds per call: the least disturbed by other load."""
    return min(timeit.repeat(f, number=number, repeat=repeat)) / number


def bench_vtrace(T=4096):
    """T random samples; episodes end with probability 1/1000 (half as terminations) and at T."""
    rng = np.random.default_rng(1)
    ends = (rng.random(T) < 1e-3) | (np.arange(T) == T - 1)
    c = np.minimum(1.0, np.exp(0.3 * rng.standard_normal(T)))
    x = (*rng.standard_normal((3, T)), ends & (rng.random(T) < 0.5), ends, c, 0.995, 0.97)
    diff = max(np.max(np.abs(a - b)) for a, b in zip(vtrace.vtrace(*x), vtrace.vtrace_loop(*x)))
    fast, loop = best(lambda: vtrace.vtrace(*x), 200), best(lambda: vtrace.vtrace_loop(*x), 3)
    return {"T": T, "vtrace_ms": 1e3 * fast, "loop_ms": 1e3 * loop, "speedup": loop / fast, "max_diff": float(diff)}


def bench_nets(obs_dim, act_dim, rows=128):
    """One 64-64 critic step (forward, backward, Adam) per dtype; one action of the rollout."""
    import nets
    rng, out, sizes = np.random.default_rng(2), {}, [obs_dim, 64, 64, 1]
    for dt in (np.float64, np.float32):
        phi = nets.value_init(sizes, rng).astype(dt)
        grad, opt = np.zeros_like(phi), nets.adam_init(phi)
        q, gq = nets.views(phi, nets.layer_shapes(sizes)), nets.views(grad, nets.layer_shapes(sizes))
        s, y, w = rng.standard_normal((rows, obs_dim)).astype(dt), rng.standard_normal(rows).astype(dt), np.ones(rows, dt)
        step = lambda: (nets.value_loss(q, s, y, w, gq), nets.adam_step(phi, grad, opt, 3e-4))
        out[f"value_step_{np.dtype(dt).name}_us"] = 1e6 * best(step, 500)
    sizes = [obs_dim, 64, 64, act_dim]
    *p, log_std = nets.views(nets.policy_init(sizes, np.ones(act_dim), rng), nets.policy_shapes(sizes))
    o = rng.standard_normal(obs_dim)       # geppo.py draws the noise sigma xi a batch at a time
    noise = nets.policy_noise(log_std, rng.standard_normal(act_dim))[0]
    out["action_us"] = 1e6 * best(lambda: nets.policy_mean(p, o) + noise, 2000)
    out.update(bench_minibatch_step(obs_dim, act_dim, rng))
    return out


def bench_minibatch_step(obs_dim, act_dim, rng):
    """One minibatch step as geppo.update runs it in float32: both losses with their
    backward passes, on 128 rows (GePPO's 4,096 / 32) and on 8, where the
    arithmetic is 16 times smaller and what remains is NumPy's fixed cost per
    call; then the Adam step over both networks' parameters."""
    import geppo, nets
    dt, out = np.float32, {}
    sizes_pi, sizes_v = [obs_dim, 64, 64, act_dim], [obs_dim, 64, 64, 1]
    theta = nets.policy_init(sizes_pi, np.ones(act_dim), rng)
    params = np.concatenate([theta, nets.value_init(sizes_v, rng)]).astype(dt)
    grad = np.zeros_like(params)
    *p, log_std = nets.views(params[:theta.size], nets.policy_shapes(sizes_pi))
    *g, g_log_std = nets.views(grad[:theta.size], nets.policy_shapes(sizes_pi))
    q, gq = nets.views(params[theta.size:], nets.layer_shapes(sizes_v)), nets.views(grad[theta.size:], nets.layer_shapes(sizes_v))
    for rows in (128, 8):
        s, a = rng.standard_normal((rows, obs_dim)).astype(dt), rng.standard_normal((rows, act_dim)).astype(dt)
        logp_beh = nets.policy_logp(p, log_std, s, a)[0]
        r_k, adv, w, v_target = (np.exp(0.05 * rng.standard_normal(rows)).astype(dt),
                                 *rng.standard_normal((2, rows)).astype(dt), np.ones(rows, dt))
        losses = lambda: (nets.value_loss(q, s, v_target, w, gq),
                          geppo.policy_loss(p, log_std, s, a, logp_beh, r_k, adv, w, 0.1, g, g_log_std))
        out[f"losses_{rows}_us"] = 1e6 * best(losses, 500)
    opt = nets.adam_init(params)
    opt["m"][:], opt["v"][:], grad[:] = 1e-3, 1e-6, 1e-3       # typical sizes: no subnormal numbers
    rates = ((theta.size, 3e-4), (params.size - theta.size, 3e-4))          # as geppo.py passes them
    out["adam_us"] = 1e6 * best(lambda: nets.adam_step(params, grad, opt, rates), 500)
    out["n_params"] = params.size
    return out


def products(sizes, rows):
    """(m, k, n) of every matrix product in one forward and backward pass of an
    MLP of these layer sizes on `rows` rows, as nets.py computes them: per layer
    the forward h W (rows, in) x (in, out) and the weight gradient h^T dz
    (in, rows) x (rows, out); per layer but the first the input gradient dz W^T
    (rows, out) x (out, in), which training does not need for the first layer
    (a one-output layer's is an outer product, done by broadcasting, and counted
    here like the rest). Each costs 2 m k n floating-point operations."""
    out = []
    for l, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
        out += [(rows, i, o), (i, rows, o)] + ([(rows, o, i)] if l else [])
    return out


def wide_step(obs_dim, act_dim, hidden_pi, hidden_v, rows_list, rounds, calls):
    """The minibatch step of geppo.update in float32 (critic loss and backward,
    actor loss and backward, the actor's gradient clip, one Adam call over both
    networks) against a bare float32 np.matmul of the same products, in rounds
    that interleave the two, timed in CPU time of this thread (time.thread_time:
    the time the scheduler gives to other processes is not counted, the caches
    they share with us are). Per rows, medians over the rounds of:
      step       the whole step, as geppo.py runs it
      matmul     every product of `products` for both networks, operands and
                 results preallocated and C-contiguous: the practical limit
      layout     the same products with the step's own operands (h^T and W^T are
                 transposed views), and the one-output layer's outer product by
                 broadcasting, as nets.mlp_backward does it
      losses     the critic and actor losses with their backward passes alone
    and, once per round, the clip and Adam alone, and the losses and layout on 8
    rows, where the arithmetic is small: their difference is NumPy's and
    Python's fixed cost per call."""
    import geppo, nets
    dt, rng = np.float32, np.random.default_rng(3)
    sizes_pi, sizes_v = [obs_dim, *hidden_pi, act_dim], [obs_dim, *hidden_v, 1]
    theta = nets.policy_init(sizes_pi, np.ones(act_dim), rng)
    params = np.concatenate([theta, nets.value_init(sizes_v, rng)]).astype(dt)
    theta, grad = params[:theta.size], np.zeros_like(params)
    grad_theta = grad[:theta.size]
    *p, log_std = nets.views(theta, nets.policy_shapes(sizes_pi))
    *g, g_log_std = nets.views(grad_theta, nets.policy_shapes(sizes_pi))
    q, gq = nets.views(params[theta.size:], nets.layer_shapes(sizes_v)), nets.views(grad[theta.size:], nets.layer_shapes(sizes_v))
    opt = nets.adam_init(params)
    opt["m"][:], opt["v"][:] = 1e-3, 1e-6           # typical sizes: no subnormal numbers
    rates = ((theta.size, 1e-4), (params.size - theta.size, 3e-4))     # geppo.py's: the policy's, the critic's

    def batch(rows):
        s, a = rng.standard_normal((rows, obs_dim)).astype(dt), rng.standard_normal((rows, act_dim)).astype(dt)
        logp_beh = nets.policy_logp(p, log_std, s, a)[0] + (0.05 * rng.standard_normal(rows)).astype(dt)
        r_k, adv, v_target = (np.exp(0.05 * rng.standard_normal(rows)).astype(dt), *rng.standard_normal((2, rows)).astype(dt))
        return s, a, logp_beh, r_k, adv, np.ones(rows, dt), v_target

    def losses(s, a, logp_beh, r_k, adv, w, v_target):
        nets.value_loss(q, s, v_target, w, gq)
        geppo.policy_loss(p, log_std, s, a, logp_beh, r_k, adv, w, 0.1, g, g_log_std)

    def step(*mb):                                   # geppo.update's inner loop, one minibatch
        losses(*mb)
        nets.clip_grad_norm(grad_theta, 0.5)
        nets.adam_step(params, grad, opt, rates)

    def reference(rows):
        """A loop of np.matmul over preallocated C-contiguous operands."""
        ops = [(rng.standard_normal((m, k)).astype(dt), rng.standard_normal((k, n)).astype(dt), np.empty((m, n), dt))
               for m, k, n in products(sizes_pi, rows) + products(sizes_v, rows)]
        return lambda: [np.matmul(x, y, out=z) for x, y, z in ops]

    def layout(rows):
        """The same products with the operands laid out as nets.py has them."""
        ops = []
        for sizes in (sizes_pi, sizes_v):
            for l, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
                h, dz = rng.standard_normal((rows, i)).astype(dt), rng.standard_normal((rows, o)).astype(dt)
                W, dW = rng.standard_normal((i, o)).astype(dt), np.empty((i, o), dt)
                ops += [lambda h=h, W=W: h @ W, lambda h=h, dz=dz, dW=dW: np.matmul(h.T, dz, out=dW)]
                if l:
                    ops.append((lambda dz=dz, W=W: dz * W[:, 0]) if o == 1 else (lambda dz=dz, W=W: dz @ W.T))
        return lambda: [f() for f in ops]

    def cpu(f, *x):
        t = time.thread_time()
        for _ in range(calls):
            f(*x)
        return (time.thread_time() - t) / calls

    mbs = {rows: batch(rows) for rows in (*rows_list, 8)}
    refs, lays = {rows: reference(rows) for rows in mbs}, {rows: layout(rows) for rows in mbs}
    timed = [(f"{k}_{rows}", f, x) for rows in rows_list for k, f, x in (("step", step, mbs[rows]),
             ("matmul", refs[rows], ()), ("layout", lays[rows], ()), ("losses", losses, mbs[rows]))]
    timed += [("losses_8", losses, mbs[8]), ("layout_8", lays[8], ()), ("clip", nets.clip_grad_norm, (grad_theta, 0.5)),
              ("adam", nets.adam_step, (params, grad, opt, rates))]         # a round times these, in this order
    t = {k: [] for k in ("clip", "adam", "losses_8", "layout_8", *(k for k, _, _ in timed))}
    for _ in range(rounds):
        for k, f, x in timed:
            t[k].append(cpu(f, *x))
    us = {k: 1e6 * float(np.median(v)) for k, v in t.items()}
    out = {"sizes_pi": sizes_pi, "sizes_v": sizes_v, "n_params": params.size, "rounds": rounds,
           "calls": calls, "clock": "time.thread_time", "us": us,
           "ratio_runs": {rows: [m / s for m, s in zip(t[f"matmul_{rows}"], t[f"step_{rows}"])] for rows in rows_list}}
    fixed = max(us["losses_8"] - us["layout_8"], 0.0)   # the losses' cost per call, which does not grow with rows
    for rows in rows_list:
        flops = sum(2 * m * k * n for m, k, n in products(sizes_pi, rows) + products(sizes_v, rows))
        s, mm, lay, los = (us[f"{k}_{rows}"] for k in ("step", "matmul", "layout", "losses"))
        out[rows] = {"flops": flops, "step_us": s, "matmul_us": mm, "gflops_step": flops / s / 1e3,
                     "gflops_matmul": flops / mm / 1e3, "ratio": mm / s,
                     "rest_us": {"layout": lay - mm, "elementwise": los - lay - fixed, "fixed": fixed,
                                 "clip": us["clip"], "adam": us["adam"],
                                 "between": s - los - us["clip"] - us["adam"]}}
    return out


def report(a, R):
    e, g, p, sb, v, n, wd, i = (R[k] for k in ("env", "geppo", "ppo", "sb3", "vtrace", "nets", "wide", "info"))
    ok = lambda x: "PASS" if x else "FAIL"
    default = a.hidden_pi == a.hidden_v == [64, 64]       # the speed and memory targets are for the default networks
    goal = lambda text, x: f"{text}    {ok(x)}" if default else "(no target: the targets are for 64-64)"
    runs = [("GePPO", g), ("PPO", p)] + ([(f"SB3 {sb['version']} PPO", sb)] if "sps" in sb else [])
    dash = lambda sizes: "-".join(map(str, sizes))
    L = [f"GePPO benchmark: {a.env}, {a.steps:,} training steps, policy {dash(a.hidden_pi)}, critic {dash(a.hidden_v)}, "
         "OMP_NUM_THREADS=1",
         f"  {'':36}{'steps/s':>9}{'time s':>9}{'wall s':>9}{'cpu s':>8}{'peak MiB':>10}",
         f"  {'env alone (gym.make, fixed actions)':36}{e['env_sps']:9,.0f}   median of {len(e['env_sps_runs'])}: "
         + ", ".join(f"{x / 1e3:.1f}k" for x in e["env_sps_runs"])]
    if "physics_sps" in e:
        L.append(f"  {'MuJoCo physics alone (mj_step x%d)' % e['frame_skip']:36}{e['physics_sps']:9,.0f}")
    L += [f"  {name + ' training':36}{r['sps']:9,.0f}{r['time']:9.1f}{r['wall']:9.1f}{r['cpu']:8.1f}{r['rss_mib']:10.1f}"
          for name, r in runs]
    L += ["  (training: the run with the median ratio; time: as logged, start-up excluded;",
          "   wall: the whole child process, Python start-up included; cpu: its user + system time, less than wall",
          "   when other processes share the cores; peak: the highest of the runs;",
          "   ratios: each run's steps/s against the mean of the env-alone measurements just before and after it)",
          f"time split{'env.step':>13}{'policy':>15}{'update':>15}{'other':>15}   update ms: per 1,024 new samples, per update"]
    for name, r in runs[:2]:
        s = r["split"]
        L.append(f"  {name:7}" + ("unavailable (no t_env, t_policy, t_update columns in progress.csv)" if s is None else
                 "".join(f"{s[c]:8.2f}s {100 * s[c] / r['time']:4.0f}%" for c in ("t_env", "t_policy", "t_update", "other"))
                 + f"   {r['update_ms_per_1024']:.1f}, {r['update_ms']:.1f}"))
    if g["split"] and p["split"]:   # the policy's clipped Gaussian actions can cost more physics than uniform ones
        L.append("  env.step inside training: " + ", ".join(
            f"{name} {r['updates'] * r['n'] / r['split']['t_env']:,.0f}/s" for name, r in runs[:2]))
    L += ["ratios",
          *(f"  {name + ' / env alone':18}{100 * r['ratio']:7.1f} %    {goal(f'target >= {target} %', r['ratio'] >= target / 100)}"
            f"   median of {len(r['ratio_runs'])}: " + ", ".join(f"{100 * x:.1f}" for x in r["ratio_runs"])
            for (name, r), target in zip(runs[:2], (30, 40))),
          *(f"  {name + ', 1M steps':18}{1e6 / r['sps'] / 60:7.1f} min  " + (goal("target < 4 min", 1e6 / r["sps"] < 240)
            if name == "GePPO" else "(at its steps/s)") for name, r in runs[:2] + [("SB3 PPO", sb)] * ("sps" in sb))]
    L += [f"  {name + ' peak memory':18}{r['rss_mib']:7.1f} MiB  target < 150 MiB  {ok(r['rss_mib'] < 150)}" for name, r in runs[:2]]
    if "sps" in sb:
        L += [f"  {name + ' / SB3':18}speed {r['sps'] / sb['sps']:5.2f}x, memory {r['rss_mib'] / sb['rss_mib']:5.2f}x" for name, r in runs[:2]]
    else:
        L.append("  SB3: skipped (--quick)" if sb.get("quick") else f"  stable_baselines3 not installed: skipped ({sb['skip']})")
    L += [f"V-trace, T = {v['T']:,}: vtrace {v['vtrace_ms']:.3f} ms, Python loop {v['loop_ms']:.2f} ms, "
          f"speed-up {v['speedup']:.0f}x, max |diff| {v['max_diff']:.1e} {ok(v['max_diff'] < 1e-10)}",
          f"nets: 64-64 critic step, 128 rows: {n['value_step_float64_us']:.0f} us float64, "
          f"{n['value_step_float32_us']:.0f} us float32; one action mu(s) + sigma xi: {n['action_us']:.1f} us",
          f"minibatch step, float32: critic and actor losses with their backward passes {n['losses_128_us']:.0f} us "
          f"on 128 rows, {n['losses_8_us']:.0f} us on 8; Adam over {n['n_params']:,} parameters {n['adam_us']:.0f} us",
          *report_wide(wd, dash),
          f"command: {i['command']}",
          f"python {i['python']}, numpy {i['numpy']}, mujoco {i['mujoco']}, gymnasium {i['gymnasium']}; "
          f"cpu_count {i['cpu_count']}; git {i['git']}; {i['date']}"]
    return "\n".join(L)


def report_wide(w, dash):
    rows = [r for r in w if isinstance(r, int)]
    L = [f"wide minibatch step, float32: policy {dash(w['sizes_pi'])}, critic {dash(w['sizes_v'])}, {w['n_params']:,} "
         f"parameters; CPU time of this thread, median of {w['rounds']} rounds of {w['calls']} calls",
         f"  {'rows':>6}{'step us':>10}{'MFLOP':>8}{'GFLOP/s':>9}{'matmul us':>11}{'GFLOP/s':>9}   step / matmul"]
    for r in rows:
        x = w[r]
        L.append(f"  {r:6}{x['step_us']:10.0f}{x['flops'] / 1e6:8.1f}{x['gflops_step']:9.1f}{x['matmul_us']:11.0f}"
                 f"{x['gflops_matmul']:9.1f}   {100 * x['ratio']:5.1f} %  target >= 70 %  {'PASS' if x['ratio'] >= 0.7 else 'FAIL'}"
                 f"   rounds {100 * min(w['ratio_runs'][r]):.0f}-{100 * max(w['ratio_runs'][r]):.0f} %")
    parts = (("adam", "Adam"), ("fixed", "per-call cost"), ("elementwise", "elementwise"), ("between", "between the parts"),
             ("layout", "operand layout"), ("clip", "clip"))
    L += ["  the rest, us on " + ", ".join(map(str, rows)) + " rows: " + "; ".join(
              f"{name} " + ", ".join(f"{w[r]['rest_us'][k]:.0f}" for r in rows) for k, name in parts),
          "  (MFLOP: 2 m k n for every matrix product of both networks' forward and backward passes, the first layers'"
          " input gradients excepted; matmul: those products alone, np.matmul on C-contiguous operands, interleaved"
          " with the step)"]
    return L


def git_state():
    """The commit and the tracked files changed since (read-only git calls)."""
    run = lambda *c: subprocess.run(["git", "-C", HERE, *c], capture_output=True, text=True).stdout.split()
    head, changed = run("log", "-1", "--format=%h"), run("diff", "HEAD", "--name-only")
    return (head[0] if head else "unknown") + (f" + uncommitted changes to {' '.join(changed)}" if changed else "")


def self_check():
    """The loop reference against a hand-computed case and vtrace.vtrace; the split without its columns."""
    adv, _ = vtrace.vtrace_loop(np.array([1.0, 2, 3]), np.zeros(3), np.ones(3), np.array([0, 1, 0], bool),
                                np.array([0, 1, 0], bool), np.array([1.0, 0.5, 1]), 0.5, 1.0)
    assert np.allclose(adv, [1.5 + 0.5 * 0.5 * 2.0, 2.0, 3.5]), adv
    assert bench_vtrace(1000)["max_diff"] < 1e-10 and split([{"time": "1"}]) is None
    assert split([{"t_env": "1", "t_policy": "2", "t_update": "3", "time": "7"}])["other"] == 1
    print("geppo_lab.bench self-check: ok")


def main():
    p = argparse.ArgumentParser(prog="python -m geppo_lab.bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    arg = p.add_argument
    arg("--env", default="HalfCheetah-v4")
    arg("--steps", type=int, default=50_000, help="environment steps of each training run")
    arg("--env-steps", type=int, default=20_000, help="steps of the env-alone measurement")
    arg("--repeats", type=int, default=3, help="rounds of GePPO and PPO runs, odd; the median ratio is reported")
    arg("--quick", action="store_true", help="small everything, one round, no SB3: a ~20 s smoke test")
    arg("--json", metavar="FILE", help="also write every number to FILE")
    arg("--hidden-pi", type=int, nargs="+", default=[64, 64], help="policy sizes of the training runs (and SB3's)")
    arg("--hidden-v", type=int, nargs="+", default=[64, 64], help="critic sizes of the training runs and the wide step")
    arg("--wide", type=int, nargs="+", default=[400, 300], help="policy sizes of the wide minibatch step (Appendix E)")
    arg("--sb3-python", default=sys.executable, help="an interpreter with stable_baselines3 (default: this one)")
    arg("--geppo-args", default="", help='extra flags for geppo.py, e.g. "--lr-actor 1e-4"')
    arg("--self-check", action="store_true", help="check the benchmark's own reference code and exit")
    a = p.parse_args()
    if a.self_check:
        return self_check()
    if a.repeats < 1 or a.repeats % 2 == 0:
        p.error(f"--repeats must be odd, so that the median ratio is one run's (got {a.repeats})")
    if a.quick:
        a.steps, a.env_steps, a.repeats = 6144, 2000, 1
    warnings.filterwarnings("ignore")        # gymnasium's deprecation notes would break the report's layout
    R = {}
    R["env"], obs_dim, act_dim = env_alone(a.env, a.env_steps)      # the in-process parts first, then the children
    R["vtrace"], R["nets"] = bench_vtrace(), bench_nets(obs_dim, act_dim)
    R["wide"] = wide_step(obs_dim, act_dim, a.wide, a.hidden_v, (128, 64), *((3, 4) if a.quick else (21, 10)))
    with tempfile.TemporaryDirectory(prefix="geppo_bench_") as tmp:
        R.update(measure_training(a, tmp))
        R["sb3"] = {"quick": True} if a.quick else sb3(a.env, a.steps, a.hidden_pi, a.hidden_v, a.sb3_python, tmp)
    limits = R.pop("env_sps_runs")
    R["env"].update(env_sps=float(np.median(limits)), env_sps_runs=limits)
    R["info"] = {"command": shlex.join([sys.executable, *sys.argv]), "python": sys.version.split()[0],
                 **{m: version(m) for m in ("numpy", "mujoco", "gymnasium")}, "cpu_count": os.cpu_count(),
                 "git": git_state(), "date": datetime.datetime.now().isoformat(timespec="seconds")}
    print(report(a, R))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(R, f, indent=2)


if __name__ == "__main__":
    main()
