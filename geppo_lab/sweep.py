"""Run geppo.py for every (env, algo, seed), several at once, one process per core.

    python -m geppo_lab.sweep --envs Hopper-v4 HalfCheetah-v4 --algos geppo ppo ppo-adapt --seeds 0 1 2
    python -m geppo_lab.sweep ... --jobs 4 --root runs/sweep -- --total-steps 500000   # flags after -- go to geppo.py
    python -m geppo_lab.sweep ... --dry-run                                            # list the runs, start nothing

Each run lives in ROOT/ENV__ALGO__SEED, its output appended to stdout.txt there.
Run the same command again to continue: finished runs are skipped, interrupted
ones resume from their checkpoint, runs that died before their first one start
afresh (geppo.py replaces what they left; any other files are left alone).
Ctrl-C (or SIGTERM) asks every run to checkpoint and stop; a second Ctrl-C:
stop at once (a SIGTERM, however many, only asks).
The queue is seed-major (for seed: for env: for algo), so a sweep cut short stays
balanced. A lock (sweep.lock, held by the run's process) keeps sweeps apart.

A variant is a setting swept under a root of its own: the flags after -- (e.g. --weights
uniform-2b-1 with --algos geppo: Theorem 3's weights), which --dry-run names as the tables
will ("geppo weights=uniform-2b-1"); python -m geppo_lab.plot --base geppo tables it against
GePPO. On a cluster, each task of a job array runs one --index of the queue:
docs/sweep.sbatch (docs/cluster.md).
"""
import argparse
import glob
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

from geppo import ALGOS
from geppo_lab import rundir
from geppo_lab.cli import CLI_ONLY, parse_args, configure
from geppo_lab.envs import CheckedEnv, make_env
from geppo_lab.rundir import (GEPPO_PY, busy, rounded, run_name, upgrade_config, config_object, died_before_checkpoint,
                             legacy_file_name, variant, NOT_SETTINGS)
from geppo_lab.runs import geppo_command
from geppo_lab.tables import parse_seeds

try:
    import fcntl                  # POSIX: a lock per run directory, held by its child while it runs
except ImportError:
    fcntl = None

OWN_FLAGS = ("--env", "--algo", "--seed", "--out", "--resume", "--evaluate", "--report")


def run_status(run_dir, total=None):
    """("done" | "resume" | "new" | "logs" | "damaged" | "foreign", steps): done when the
    checkpoint leaves no room for another batch of n (steps + n > total_steps). With no
    checkpoint, a directory is new when it is empty of a run's files or holds what
    geppo.py itself replaces (runs.died_before_checkpoint: its own config.json, never
    resumed, of a run that died before its first checkpoint); logged updates ("logs"), a
    checkpoint without config.json ("damaged") and any other config.json ("foreign") are
    left alone, as geppo.py would leave them."""
    cfg_path, ckpt = os.path.join(run_dir, "config.json"), os.path.join(run_dir, "checkpoint.npz")
    log = os.path.join(run_dir, "progress.csv")
    if os.path.exists(log) and not os.path.exists(ckpt) and sum(1 for _ in open(log, "rb")) > 1:
        return "logs", 0          # logged updates but no checkpoint (shipped results): never overwritten
    if os.path.exists(ckpt) and not os.path.exists(cfg_path):
        return "damaged", 0       # a run's checkpoint, and perhaps its log: never started over
    if not os.path.exists(ckpt):
        present = os.path.exists(cfg_path) or os.path.exists(log)
        return ("foreign" if present and not died_before_checkpoint(run_dir) else "new"), 0
    try:
        cfg = json.load(open(cfg_path))
        n, total = int(cfg["n"]), int(total or cfg["total_steps"])
        with np.load(ckpt) as f:
            steps = int(f["steps"])
    except Exception:             # unreadable: geppo.py --resume says so and what to do
        return "resume", 0
    return ("done" if steps + n > total else "resume"), steps


def say(*args, **kwargs):
    """print, for the console: when the reader of a pipe has gone (`--dry-run | head`), the
    rest goes to /dev/null, quietly, and the sweep goes on (its runs log to their own files)."""
    try:
        print(*args, **kwargs)
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())     # Python's own flush at exit must not fail either
        os.close(devnull)


def env_of(out):
    """The env config.json in out names, or None (no such file, or not a run's)."""
    try:
        env = config_object(os.path.join(out, "config.json")).get("env")
    except (OSError, ValueError):
        return None
    return env if isinstance(env, str) else None


def run_dir(root, run):
    """The directory of run (env, algo, seed) under root, named as geppo.py names its own
    (rundir.run_name); a sweep's directory of an earlier version, whose name mapped ':'
    and '/' to '_', when only it exists and its config.json names this env."""
    out, old = (os.path.join(root, run_name(*run, name=name)) for name in (rundir.file_name, legacy_file_name))
    return old if old != out and not os.path.exists(out) and env_of(old) == run[0] else out


def command(run, out, extra, total=None):
    """The geppo.py command of one run, after run_status's decision (total: --total-steps)."""
    env, algo, seed = run
    status, steps = run_status(out, total)
    cmd = [sys.executable, GEPPO_PY]
    if status == "resume":
        cmd += ["--resume", out] + (["--total-steps", str(total)] if total else [])
    else:
        cmd += ["--env", env, "--algo", algo, "--seed", str(seed), "--out", out] + extra
    return status, steps, cmd


def run_settings(p, env, algo, extra, made):
    """geppo.py's settings for the runs of (env, algo) with the flags after --, as
    {flag's key: value} (config.json's keys), checked as geppo.py checks them, flags and
    env (made: the envs made so far), so that a setting no run could start with stops
    the sweep before any run starts."""
    parser, args = parse_args(["--env", env, "--algo", algo, *extra])
    flags = [k for k in vars(args) if k not in (*NOT_SETTINGS, *CLI_ONLY, "total_steps")]
    parser.error = lambda message: p.error(f"the runs of {env} {algo}: {message}")
    settings = vars(configure(parser, args))
    key = (env, json.dumps(settings["env_kwargs"]))
    if key not in made:
        try:
            CheckedEnv(make_env(env, settings["env_kwargs"]), env).close()
        except SystemExit as e:
            p.error(f"the runs of {env} {algo}: {str(e.code).removeprefix('error: ')}")
        made.add(key)
    return {k: settings[k] for k in flags}


def other_setting(out, settings):
    """The first flag's setting (run_settings) that the run in out was not started with,
    as (flag, its value there, the value now), or None; floats are compared as tables.py
    groups them (runs.rounded). Runs with a checkpoint or a logged update count, and a
    run that a geppo.py holds in its warm-up: one with neither starts afresh anyway."""
    status = run_status(out)[0]
    if status == "new" and not busy(out):     # a live run in its warm-up (another sweep's) counts: it will go on
        return None
    try:
        cfg = upgrade_config(config_object(os.path.join(out, "config.json")))
    except (OSError, ValueError):
        return None               # unreadable, missing or no object: run_status and geppo.py --resume name it
    for k, v in settings.items():
        if k in cfg and rounded(cfg[k]) != rounded(v):
            return "--" + k.replace("_", "-"), cfg[k], v
    return None


def root_conflict(root, env, algo, setting, seen=None):
    """The first run of (env, algo) under root that was started with another setting than
    `setting` (run_settings'), as the message that says so; None when there is none.
    seen: {run directory: (its config.json's mtime and size, other_setting's answer)}, so
    that checking again as each run starts reads only the config.json files written since."""
    seen = {} if seen is None else seen
    outs = {out for name in (rundir.file_name, legacy_file_name)
            for out in glob.glob(os.path.join(glob.escape(root), run_name(env, algo, "[0-9]*", name)))}
    for out in sorted(outs):
        try:
            st = os.stat(os.path.join(out, "config.json"))
            stamp = (st.st_mtime_ns, st.st_size)
        except OSError:
            stamp = None
        if stamp is not None and out in seen and seen[out][0] == stamp:
            other = seen[out][1]
        else:
            other = other_setting(out, setting) if env_of(out) in (None, env) else None   # not another env's
            seen[out] = (stamp, other)
        if other:
            return (f"{out} was started with {other[0]} {other[1]}, and the flags after -- make it {other[2]}; "
                    "sweep the new setting under another --root, or give the flags the root's runs were "
                    "started with")
    return None


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    argv, extra = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    p = argparse.ArgumentParser(prog="python -m geppo_lab.sweep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", required=True, help="Gymnasium env ids, e.g. Hopper-v4 Walker2d-v4")
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS, help="default: all three")
    p.add_argument("--seeds", nargs="+", default=["0-4"], help="seeds and ranges of them, e.g. 0-9 or 0 2 5-9 "
                   "(default: 0-4, the paper's 5)")
    p.add_argument("--jobs", type=int, default=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                   else os.cpu_count(), help="runs at once (default: one per core this process may use)")
    p.add_argument("--root", default=os.path.join("runs", "sweep"), help="directory of the run directories "
                   "(default: runs/sweep)")
    p.add_argument("--index", type=int, help="run only the I-th run of the queue (for job arrays)")
    p.add_argument("--dry-run", action="store_true", help="print the commands, start nothing")
    args = p.parse_args(argv)
    if any(x.split("=")[0] in OWN_FLAGS for x in extra):
        p.error(f"the sweep sets {', '.join(OWN_FLAGS)} itself; give only other geppo.py flags after --")
    if args.jobs < 1:
        p.error(f"--jobs must be at least 1, got {args.jobs}")
    try:
        args.seeds = parse_seeds(args.seeds)
    except SystemExit as e:
        p.error(str(e.code).removeprefix("error: "))
    if os.path.exists(args.root) and not os.path.isdir(args.root):
        p.error(f"--root {args.root} is a file; give a directory")
    if os.path.islink(args.root) and not os.path.exists(args.root):
        p.error(f"--root {args.root} is a symlink to a missing directory ({os.readlink(args.root)}); create that "
                "directory first, or give another --root")
    total = parse_args(extra)[1].total_steps       # None unless given: a resume keeps its own
    queue = list(enumerate(dict.fromkeys((e, a, s) for s in args.seeds for e in args.envs for a in args.algos)))
    if args.index is not None:
        if not 0 <= args.index < len(queue):
            p.error(f"--index {args.index} is outside the queue of {len(queue)} runs (0..{len(queue) - 1})")
        queue = [queue[args.index]]          # a job array's task checks its own run only
    elif args.dry_run:
        say(f"{len(queue)} runs (for a job array: --array=0-{len(queue) - 1})")
    # a root holds one setting: a resume would keep the old one beside new runs (the directories
    # are named by env, algo and seed only), so every run of (env, algo) under the root, queued
    # or not, must have the settings this sweep gives; a variant gets a root of its own
    made, settings, seen = set(), {}, {}
    for env, algo in dict.fromkeys(run[:2] for _, run in queue):
        settings[env, algo] = run_settings(p, env, algo, extra, made)
        if args.dry_run:
            say(f"{env} {algo}: the variant '{variant({**settings[env, algo], 'algo': algo})}' (as the tables name it)")
        conflict = root_conflict(args.root, env, algo, settings[env, algo], seen)
        if conflict:
            p.error(conflict)
    if not args.dry_run:
        try:
            os.makedirs(args.root, exist_ok=True)
        except OSError as e:
            p.error(f"cannot create --root {args.root}: {e.strerror}")
    # the signals heard, by kind; the loop forwards each to every run as the same signal, so
    # that a run counts as geppo.py does: a SIGTERM (however many, the run's own one
    # too) asks it to checkpoint and stop, and only a second Ctrl-C aborts it
    stops = {signal.SIGINT: 0, signal.SIGTERM: 0}
    for sig in stops if not args.dry_run else ():
        signal.signal(sig, lambda signum, _: stops.__setitem__(signum, stops[signum] + 1))
    running, results, forwarded = {}, {}, dict(stops)
    while (queue and not any(stops.values())) or running:
        while queue and not any(stops.values()) and len(running) < max(args.jobs, 1):
            i, run = queue.pop(0)
            out, lock = run_dir(args.root, run), None
            if not args.dry_run:     # lock, then decide: a run directory serves one child at a time
                try:
                    os.makedirs(out, exist_ok=True)
                    held = busy(out)     # a geppo.py of its own holds it (new or resumed by hand): nothing goes in
                    lock = None if held else open(os.path.join(out, "sweep.lock"), "a")
                except OSError as e:     # a file in its place, a read-only root: a finished run needs nothing
                    status, steps = run_status(out, total) if os.path.isdir(out) else ("new", 0)
                    if status == "done":
                        say(f"[{i}] skip {out}: finished at {steps:,} steps", flush=True)
                        results[i] = "skipped"
                    else:
                        say(f"[{i}] skip {out}: cannot write there ({e.strerror})", flush=True)
                        results[i] = f"failed: cannot write in {out}: {e.strerror}"
                    continue
                if held:
                    say(f"[{i}] skip {out}: a geppo.py process is writing to it", flush=True)
                    results[i] = "busy"
                    continue
                try:
                    fcntl and fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    say(f"[{i}] skip {out}: another sweep is running it", flush=True)
                    results[i] = "busy"
                    lock.close()
                    continue
            # again as each run starts: another sweep with other flags may have started runs here since
            conflict = None if args.dry_run else root_conflict(args.root, *run[:2], settings[run[:2]], seen)
            if conflict:
                say(f"[{i}] skip {out}: {conflict}", flush=True)
                results[i] = f"failed: {conflict}"
                lock.close()
                continue
            status, steps, cmd = command(run, out, extra, total)
            if status in ("done", "resume") and env_of(out) not in (None, run[0]):
                status = "other env"       # never skip or resume another env's run as this one's
            skip = {"done": f"finished at {steps:,} steps",
                    "logs": "it holds a log but no checkpoint; move it away to run it again",
                    "damaged": "it holds a checkpoint but no config.json; restore config.json, or move the "
                               "directory away to run it again",
                    "other env": f"it holds a run of {env_of(out)}, not of {run[0]}; move it away to run "
                                 "this one there",
                    "foreign": "it holds a config.json that geppo.py did not leave there for a run of this "
                               "directory that died before its first checkpoint (written by hand, or for "
                               "another directory, or resumed); move the directory away to run it again"}
            if status in skip or args.dry_run:
                say(f"[{i}] skip {out}: {skip[status]}" if status in skip else
                      f"[{i}] {status}: {geppo_command(*cmd[2:])}", flush=True)
                results[i] = "skipped" if status == "done" or args.dry_run else "left"
                lock and lock.close()
                continue
            log = open(os.path.join(out, "stdout.txt"), "a")
            print(f"\n$ {geppo_command(*cmd[2:])}", file=log, flush=True)
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                    pass_fds=(lock.fileno(),) if fcntl else (),     # the child keeps the lock
                                    env=dict(os.environ, OMP_NUM_THREADS="1"))   # new session: Ctrl-C comes via us
            lock.close()
            running[i] = (proc, log, time.time(), out)
            say(f"[{i}] start {out} ({status}{f' at {steps:,} steps' if steps > 0 else ''})", flush=True)
        if stops != forwarded:
            if stops[signal.SIGINT] > 1 >= forwarded[signal.SIGINT]:
                say(f"sweep: stopping {len(running)} runs at once", flush=True)
            elif not any(forwarded.values()):
                say(f"sweep: asking {len(running)} runs to checkpoint and stop (Ctrl-C again: stop at once)",
                      flush=True)
            for sig in stops:
                for _ in range(stops[sig] - forwarded[sig]):
                    for proc, *_ in running.values():
                        proc.send_signal(sig)
            forwarded = dict(stops)
        for i, (proc, log, t0, out) in list(running.items()):
            if proc.poll() is not None:
                log.close()
                del running[i]
                status, steps = run_status(out, total)
                # geppo.py exits 130 when asked to stop (a checkpointed run, not a failure), and
                # non-zero when a second Ctrl-C aborts it (the user's doing, not a failure either)
                rc = proc.returncode
                results[i] = status if rc in (0, 130) else "aborted" if stops[signal.SIGINT] > 1 else \
                    f"failed: see {os.path.join(out, 'stdout.txt')}"
                say(f"[{i}] end {out}: exit {proc.returncode} after {(time.time() - t0) / 60:.2f} min, "
                      f"{'finished' if status == 'done' else f'stopped at {steps:,} steps'}", flush=True)
        time.sleep(0.05 if running else 0)
    if args.dry_run:
        return 0
    failed = [r for r in results.values() if r.startswith("failed")]
    count = list(results.values()).count
    say(f"sweep: {count('done')} finished, {count('resume')} stopped early, {count('skipped')} skipped as already "
          f"finished, {count('left')} left alone (their skip lines say why), {count('busy')} busy in another "
          f"process, {count('aborted')} aborted, {len(failed)} failed, {len(queue)} not started")
    say("".join(f"  {r}\n" for r in failed), end="")
    return 1 if failed else (130 if any(stops.values()) else 0)


def run(argv=None):
    """main, with a Ctrl-C that comes before the sweep's own handlers (while it checks the
    settings and makes each env once) said as what it is: nothing was started."""
    try:
        return main(argv)
    except KeyboardInterrupt:
        say("", flush=True)
        sys.exit("sweep: aborted; no run was started")


if __name__ == "__main__":
    sys.exit(run())
