"""The command line of geppo.py, at the top of the imports: its flags (Table 2's defaults, each with the
paper's symbol and meaning), the settings checks, and the commands that start,
resume, evaluate and summarise a run. `python geppo.py ...` hands over to
run (main, with the exit statuses). --help shows what follows this paragraph.

    python geppo.py --env HalfCheetah-v4               # GePPO with the paper's defaults
    python geppo.py --env Hopper-v4 --algo ppo         # the PPO baseline (ppo-adapt: with the adaptive lr)
    python geppo.py --resume runs/RUN_DIR              # continue an interrupted run
    python geppo.py --evaluate runs/RUN_DIR            # mean-action return of a saved agent
    python geppo.py --report runs/RUN_DIR              # weights, TV against its target, ESS, lr
    python geppo.py --env mymodule:MyEnv-v0 --env-kwargs '{"size": 3}'   # your own env (any 1-D Box action space)

From Python, geppo_lab.train(env="Hopper-v4", total_steps=200_000, seed=0, lr_actor=1e-4)
takes the same settings, by the flags' names with underscores, and returns the run
directory.
"""
import argparse
import dataclasses
import inspect
import json
import math
import os
import re
import sys
import time

import geppo            # first: it keeps BLAS to one thread, which numpy reads as it loads
import numpy as np

import weights
from geppo_lab.agent import load_policy
from geppo_lab.envs import EVAL_CAP, CheckedEnv, check_renders, evaluate, make_env, say_import, spaces_record, time_limit
from geppo import ALGOS
from geppo_lab.rundir import (GEPPO_PY, busy, check_identity, check_spaces, config_object, load_checkpoint, lock_run_dir, lost_config,
                    upgrade_config, write_atomic, check_time_limit)
from geppo_lab.runs import Interrupt, Run, memory_limit, new_run_dir, report, geppo_command

CLI_ONLY = ("resume", "evaluate", "report", "out", "hidden", "video")     # flags that are not a run's settings
DERIVED = ("nu", "M", "adaptive_lr")                 # geppo.Settings that configure sets, no flag's
PER_TASK = ("n", "lr_actor", "std_mult", "hidden_pi", "hidden_v")   # their defaults depend on the algorithm or the env
CHOICES = {"algo": ALGOS, "weights": weights.SCHEMES, "dtype": ("float32", "float64")}
# each setting's help: the comment after its field in geppo.Settings
SETTING_HELP = {m[1]: m[2] for m in re.finditer(r"^    (\w+): \w+ = .*?  # (.*)$", inspect.getsource(geppo.Settings), re.M)}


def read_config(parser, run_dir):
    """config.json of a run, checked as a new run's flags are: a file edited by
    hand or by another program stops here, with the key named, not deep in a run."""
    path = os.path.join(run_dir, "config.json")
    try:
        c = config_object(path)
    except (OSError, ValueError) as e:
        parser.error(f"{path} is unreadable ({e}); give the directory of a run started by geppo.py")
    upgrade_config(c)
    missing = [k for k in [*vars(parser.parse_args([])), *DERIVED] if k not in CLI_ONLY and k not in c]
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
    if missing and missing[0] in {f.name for f in dataclasses.fields(geppo.Settings)} - set(geppo.ADDED):
        parser.error(f"{path}: it has no '{missing[0]}': if that setting was added to geppo.Settings after the run "
                     "was made, give geppo.ADDED the value runs made before it had (docs/extending.md); else the "
                     "file was changed: restore it as geppo.py wrote it, or start a new run")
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
    """--env-kwargs: a JSON object, as a dict, of finite numbers only (config.json must
    be strict JSON, which has no NaN or Infinity, and 1e400 would become inf)."""
    def finite(x):
        if not math.isfinite(float(x)):
            raise ValueError(f"{x} is not a finite number")
        return float(x)
    try:
        kwargs = json.loads(text, parse_float=finite, parse_constant=finite)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"not JSON of finite numbers ({e}): give an object such as '{{\"size\": 3}}'")
    if not isinstance(kwargs, dict):
        raise argparse.ArgumentTypeError(f"{text} is not a JSON object: give one such as '{{\"size\": 3}}'")
    return kwargs


def whole(text):
    """A count of steps: an integer, also written 1e6 or 1_000_000."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not (math.isfinite(x) and x == int(x)):
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of steps (such as 1000000 or 1e6)")
    return int(x)


def parse_args(argv=None, error=None):
    """The flags: every default of Table 2 (Appendix D), each named after the paper's
    symbol where it has one, with its meaning. error(message): how a refused flag is
    reported (default: argparse's usage and exit status 2)."""
    about = ("GePPO: Generalized Proximal Policy Optimization with Sample Reuse\n(Queeney, Paschalidis and "
             "Cassandras, NeurIPS 2021), in plain NumPy.\n\n" + __doc__.split("\n\n", 1)[1])   # the examples
    parser = argparse.ArgumentParser(prog="geppo.py", description=about, formatter_class=HelpFormatter,
                                     allow_abbrev=False)     # sweep.py must see the flags it sets, spelt out
    if error:
        parser.error = error
    a = parser.add_argument
    a("--env", default="HalfCheetah-v4", help="what gym.make takes: an id (Hopper-v5), or module:EnvId to import the "
      "module that registers EnvId; the env needs a 1-D Box action space, observations in a 1-D Box or a Dict of Boxes")
    a("--env-kwargs", type=json_object, default={}, metavar="JSON",
      help="keyword arguments for gym.make, a JSON object, e.g. '{\"use_contact_forces\": true}' for Ant")
    for f in dataclasses.fields(geppo.Settings):        # the algorithm's settings: geppo.py's list, with its defaults
        meaning = SETTING_HELP.get(f.name, f"geppo.Settings.{f.name} (no comment after its field in geppo.py to say more)")
        if f.type is bool and f.name not in DERIVED:    # a switch, off by default
            a("--" + f.name.replace("_", "-"), action="store_true", help=meaning)
        elif f.name not in DERIVED:                     # a tuple: layer sizes, as a list of ints
            a("--" + f.name.replace("_", "-"), type=int if f.type is tuple else f.type, nargs="+" if f.type is tuple
              else None, default=None if f.name in PER_TASK else f.default, choices=CHOICES.get(f.name),
              help=meaning)
        if f.name == "seed":
            a("--total-steps", type=whole, default=None, help="environment steps, warm-up included (default 1,000,000)")
    a("--hidden", type=int, nargs="+", default=None, help="shorthand: the same sizes for both networks")
    a("--out", default=None, help="run directory (default runs/<env>__<algo>__<seed>__<time>)")
    a("--checkpoint-every", type=whole, default=100_000, help="environment steps between checkpoints")
    a("--eval-every", type=whole, default=0, help="environment steps between mean-action evaluations (0: none)")
    a("--episodes", type=int, default=10, help="episodes per evaluation")
    a("--resume", metavar="RUN_DIR", help="continue the run saved in RUN_DIR (optionally to a new --total-steps)")
    a("--evaluate", metavar="RUN_DIR", help="evaluate the agent saved in RUN_DIR and exit")
    a("--video", metavar="FILE.gif", help="with --evaluate: render its episodes (mean action) into this GIF; needs "
      "imageio, and without a display MUJOCO_GL=egl (or osmesa); --episodes 1 keeps it short")
    a("--report", metavar="RUN_DIR", help="summarise the run in RUN_DIR (weights, TV against target, ESS, lr) and exit")
    return parser, parser.parse_args(argv)


# Every number a run reads, what it must be (NaN fails every comparison, so it is refused too)
INTEGERS = {"n": 1, "epochs": 1, "minibatches": 1, "total_steps": 1, "checkpoint_every": 1, "episodes": 1, "B": 1,
            "M_max": 1, "seed": 0, "eval_every": 0}                        # the smallest value allowed
# each number that is no count, with what it must be: 'NAME must ..., got x'
NUMBERS = ([(name, lambda x: 0 < x < math.inf, "be positive and finite")
            for name in ("eps_ppo", "eps", "lr_actor", "lr_critic", "c_bar")]
           + [("std_mult", lambda x: 1e-6 <= x < math.inf, "be finite and at least 1e-6 (the initial std is std_mult "
               "times half the action range, and a std that small overflows the log-probabilities, as action "
               "bounds narrower than 1e-6 do; Table 2: 1.0, Ant and Humanoid 0.5)")]
           + [(name, lambda x: 0 < x <= 1, "lie in (0, 1]") for name in ("gamma", "lam")]
           + [("alpha", lambda x: 0 <= x <= 1, "be in [0, 1] (lr changes by the factor 1 + alpha an update; "
               "Table 2: 0.03)"), ("beta", lambda x: 0 <= x <= 1, "be in [0, 1]"),
              ("max_grad_norm", lambda x: x > 0, "be positive (inf: no clip)"),
              ("prune", lambda x: 0 <= x < 1, "be in [0, 1)")])
M_MAX_LIMIT = 100      # the weight programs take about a second at 100 and minutes at 400


def check_settings(c):
    """The first problem with the settings c (a dict), as 'name must ..., got x', or None."""
    for name, low in INTEGERS.items():
        x = c[name]
        if not (isinstance(x, int) and not isinstance(x, bool) and x >= low):
            return f"{name} must be {'positive' if low else 'an integer >= 0'}, got {x!r}"
    for name, ok, what in NUMBERS:
        x = c[name]
        if x is None and name == "eps":             # not given: Lemma 4 sets it
            continue
        if not (isinstance(x, (int, float)) and not isinstance(x, bool) and ok(x)):
            return f"{name} must {what}, got {x!r}"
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


def not_applying(parser, args):
    """The message that refuses the first setting given (off its default) where the run
    would not use it, or None: one table of which settings apply to which algorithm and
    weights, so that config.json never records a setting no run reads."""
    ppo = args.algo != "geppo"
    table = [(("weights", "M_max", "prune"), ppo, f"chooses GePPO's weights; --algo {args.algo} uses one policy (M = 1)"),
             (("M_max", "prune"), not args.weights.startswith("optimal"),
              f"shapes the weight programs of Theorems 4 and 5 (optimal-tv, optimal-ess); --weights {args.weights} "
              "solves none"),
             (("alpha", "beta"), args.algo == "ppo", "sets the adaptive learning rate, which --algo ppo does not use "
              "(--algo ppo-adapt does)"),
             (("B",), ppo and args.n is not None, f"sets PPO's batch N = B n only where --n is not given; "
              f"--algo {args.algo} --n {args.n} does not use it")]
    for names, unused, why in table:
        for name in names:
            if unused and getattr(args, name) != parser.get_default(name):
                return f"--{name.replace('_', '-')} {why}"
    return None


def configure(parser, args):
    """Resolve the per-algorithm and per-env defaults and reject impossible
    settings with an argparse error that names the flag."""
    ppo, default = args.algo != "geppo", geppo.Settings
    env_name = args.env.split("-")[0]
    if unused := not_applying(parser, args):
        parser.error(unused)
    if args.total_steps is None:
        args.total_steps = 1_000_000
    if args.n is None:      # PPO's N = B n, as the authors size it (2048 at the defaults)
        args.n = args.B * default.n if ppo else default.n
    if args.lr_actor is None:
        args.lr_actor = {"Ant": 1e-4, "Humanoid": 3e-5}.get(env_name, default.lr_actor)
    if args.std_mult is None:
        args.std_mult = 0.5 if env_name in ("Ant", "Humanoid") else default.std_mult
    if args.hidden is not None and (args.hidden_pi or args.hidden_v):
        parser.error("--hidden sets both networks; give it alone, or --hidden-pi and --hidden-v")
    args.hidden_pi = args.hidden_pi or args.hidden or list(default.hidden_pi)
    args.hidden_v = args.hidden_v or args.hidden or list(default.hidden_v)
    del args.hidden
    if problem := check_settings(vars(args)):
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


def train(env="HalfCheetah-v4", total_steps=None, out=None, seed=0, **hyperparameters):
    """A new run from Python. The settings are the command line's flags by
    name (lr_actor=1e-4, hidden_pi=[400, 300], env_kwargs={...}), read as the command
    line reads them, with its defaults and checks: a setting the command line refuses,
    or an env it cannot make, raises a ValueError with the same message, and an env that
    fails mid-run a RuntimeError with the message the command line prints (never a
    SystemExit, which a thread swallows and `except Exception` misses). Returns the run
    directory; config.json's command is the command line that makes the same run."""
    given = {"env": env, "total_steps": total_steps, "out": out, "seed": seed, **hyperparameters}
    defaults = vars(parse_args([])[1])
    names = [k for k in defaults if k not in ("resume", "evaluate", "report", "video")]
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise TypeError(f"train() has no setting {unknown[0]!r}; the settings are {', '.join(names)}")
    def error(message):
        raise ValueError(message)

    def number(x):                   # a numpy scalar as the Python number it is
        if isinstance(x, np.generic):
            return x.item()
        raise TypeError(f"{x!r} is not JSON")
    argv = [GEPPO_PY]
    try:
        for k, v in given.items():
            if isinstance(v, bool) and isinstance(defaults[k], bool):    # a switch (off by default): its flag, or nothing
                argv += ["--" + k.replace("_", "-")] if v else []
            elif v is not None:
                argv += ["--" + k.replace("_", "-"), *(map(str, v) if isinstance(v, (list, tuple)) else
                                                       [json.dumps(v, default=number) if isinstance(v, dict) else str(v)])]
    except TypeError as e:
        error(f"--{k.replace('_', '-')}: {e}: give JSON's numbers, strings, lists and objects")
    try:
        parser, args = parse_args(argv[1:], error)
        cfg = configure(parser, args)
        out, lock = new_run_dir(parser, cfg, argv)
    except SystemExit as e:          # make_env's refusals speak to the command line
        raise ValueError(str(e.code).removeprefix("error: ")) from None
    try:
        learn_in(cfg, out, lock)
    except SystemExit as e:          # the env failed mid-run: an exception a caller's `except Exception` sees
        raise RuntimeError(str(e.code).removeprefix("error: ")) from None
    return out


def learn_in(cfg, out, lock, resume=False):
    """geppo.learn, with the settings of the run cfg, on the run directory out, whose
    lock this process holds (released here)."""
    settings = geppo.Settings(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(geppo.Settings)})
    try:
        with Run(cfg, out, lock, resume) as run:
            return geppo.learn(settings, run)
    finally:
        os.close(lock)


def evaluate_run(parser, args):
    """--evaluate RUN_DIR [--episodes K] [--video FILE.gif]: the saved agent's mean-action
    return, and optionally a GIF of its episodes."""
    if args.episodes < 1:
        parser.error(f"--episodes must be positive, got {args.episodes}")
    cfg = read_config(parser, args.evaluate)
    if args.video:
        if os.path.isdir(args.video):
            parser.error(f"--video {args.video} is a directory; give a file name ending in .gif")
        if not args.video.lower().endswith(".gif"):
            parser.error(f"--video {args.video}: the video is a GIF, give a file name ending in .gif")
        if not os.path.isdir(os.path.dirname(args.video) or "."):
            parser.error(f"--video {args.video}: no directory {os.path.dirname(args.video)} to write it in")
        try:
            import imageio.v3 as iio
        except ImportError:
            parser.error("--video needs imageio: pip install imageio")
    ckpt_path = os.path.join(args.evaluate, "checkpoint.npz")
    if not os.path.exists(ckpt_path) and busy(args.evaluate):    # a live run in its warm-up: no dead run
        parser.error(f"{args.evaluate} has no checkpoint yet: a geppo.py process is running that run, in its "
                     "warm-up batch, and its first checkpoint comes at the end of it: wait, then try again")
    ckpt = load_checkpoint(ckpt_path, like={"steps": 0})
    check_identity(args.evaluate, cfg, ckpt)
    try:
        act = load_policy(args.evaluate, ckpt)
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    say_import(cfg.env, os.path.join(args.evaluate, "config.json"))
    env = make_env(cfg.env, cfg.env_kwargs, render_mode="rgb_array" if args.video else None)
    check_spaces(ckpt, spaces_record(env), args.evaluate, cfg.env)
    limit = time_limit(env)
    check_time_limit(ckpt, int(limit._max_episode_steps or 0) if limit else 0, args.evaluate, cfg.env)
    checked, frames, every, progress = CheckedEnv(env, cfg.env, evaluation=True), None, 1, None
    if args.video:
        frame = check_renders(checked, cfg.env, geppo_command("--evaluate", args.evaluate, "--episodes",
                                                              str(args.episodes), "--video", args.video))
        fps = env.metadata.get("render_fps") or 30
        frames, every = [], math.ceil(fps / 30)     # GIF viewers slow frames under 20 ms down: 30 a second at most
        limit = time_limit(env)
        most = args.episodes * math.ceil((limit._max_episode_steps if limit else EVAL_CAP) / every)
        need, have = 2 * most * frame.nbytes, memory_limit()     # the frames, and the writer's stacked copy
        if have and need > have:
            parser.error(f"--video: {args.episodes} episode{'s' * (args.episodes != 1)} of at most {most:,} frames of "
                         f"{frame.shape} need about {need / 2**30:,.1f} GiB, and this process may use "
                         f"{have / 2**30:,.1f} GiB: give fewer --episodes")
        progress = video_progress(most)
    mean, std, capped = evaluate(checked, act, args.episodes, 10**9, frames, every, progress)
    print(f"{cfg.env} {cfg.algo} seed {cfg.seed} at {int(ckpt['steps']):,} steps: "
          f"return {mean:.1f} +- {std:.1f} over {args.episodes} episode{'s' * (args.episodes != 1)} (mean action)"
          + (f"; the env has no time limit, and {capped} of them stopped at {EVAL_CAP:,} steps" if capped else ""))
    if args.video:
        shapes = sorted({np.shape(f) for f in frames}, key=str)
        if len(shapes) > 1:              # np.stack would fail deep inside NumPy
            raise SystemExit(f"error: {cfg.env}'s render() gave frames of {len(shapes)} sizes ({shapes[0]} and "
                             f"{shapes[1]}, ...); a GIF's frames are of one size: make the env render at a fixed size")
        print(f"writing {len(frames):,} frames to {args.video}", flush=True)
        # written aside and renamed, as the run's files are: an interruption leaves the old file or the new one
        write_atomic(args.video, lambda f: iio.imwrite(f, np.stack(frames), extension=".gif",
                                                       duration=1000 * every / fps, loop=0))     # ms a frame, looping
        # the GIF writer merges a frame identical to the one before into it (shown for longer): count what it kept
        kept = iio.improps(args.video, index=...).shape[0]
        chosen = {"camera_name", "camera_id"} & set(cfg.env_kwargs)          # the user's camera, else make_env's
        camera = None if chosen else getattr(env.unwrapped, "camera_name", None)
        print(f"wrote {args.video}: {kept:,} frames, {fps / every:.0f} a second, {len(frames) * every / fps:.1f} s"
              + (f" (of the {len(frames):,} rendered, {len(frames) - kept:,} were identical to the one before, "
                 "which is shown for longer instead)" if kept < len(frames) else "")
              + (f"; filmed by the model's camera '{camera}', which follows the agent" if camera else ""))


PROGRESS_SECONDS = 5       # between console lines of a long render


def video_progress(most):
    """progress(count) for evaluate: a console line every PROGRESS_SECONDS while a video
    renders, with the frames so far of at most `most` (episodes may end sooner)."""
    start = last = time.time()

    def progress(count):
        nonlocal last
        now = time.time()
        if now - last >= PROGRESS_SECONDS:
            last = now
            left = (now - start) / count * (most - count)
            print(f"rendering: {count:,} of at most {most:,} frames, {left / 60:.1f} min left at most", flush=True)
    return progress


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
            lost = lost_config(run_dir)
            parser.error(f"{lost}, then run the command again" if lost else
                         f"{run_dir}: no config.json there; give the directory of a run started by geppo.py")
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
                if problem := check_settings({**vars(cfg), "total_steps": args.total_steps}):
                    parser.error(as_flag(problem))
                cfg.total_steps = args.total_steps          # a new total: Run.open_log writes it, the log known good
        except BaseException:
            os.close(lock)
            raise
        return learn_in(cfg, args.resume, lock, resume=True)
    if args.out == "":        # as for --resume: an unset $DIR in a script
        parser.error("--out got an empty directory name; give a directory, or no --out for one under runs/")
    cfg = configure(parser, args)
    out, lock = new_run_dir(parser, cfg, [GEPPO_PY, *(sys.argv[1:] if argv is None else argv)])   # `geppo` too
    return learn_in(cfg, out, lock)


class Console:
    """sys.stdout for the command: a console that closes (`geppo.py ... | head -2`) is no
    failure of the run, which goes on (its files are what matter) and writes the rest of
    its lines to nowhere, as the closed pipe would have dropped them."""
    def __init__(self, stream):
        self.stream = stream

    def __getattr__(self, name):
        return getattr(self.stream, name)

    def closed_pipe(self, call, *args):
        try:
            return call(*args)
        except BrokenPipeError:       # from now on the console's descriptor writes to /dev/null
            os.dup2(os.open(os.devnull, os.O_WRONLY), self.stream.fileno())
            return len(args[0]) if args else None

    def write(self, text):
        return self.closed_pipe(self.stream.write, text)

    def flush(self):
        return self.closed_pipe(self.stream.flush)


def run(argv=None):
    """main, with the exit status and the message a user should see for each way a run ends."""
    if not isinstance(sys.stdout, Console) and hasattr(sys.stdout, "fileno"):
        sys.stdout = Console(sys.stdout)
    try:
        main(argv)
        sys.exit(130 if Interrupt.stopped_early else 0)     # a stopped run is not a finished one
    except FloatingPointError as e:
        sys.exit(f"error: {e}")
    except (MemoryError, OSError, KeyboardInterrupt) as e:
        d = Interrupt.run_dir
        resume = geppo_command("--resume", d) if d and os.path.exists(os.path.join(d, "checkpoint.npz")) else None
        if isinstance(e, MemoryError):            # outside the env (the env's own is its failure, named)
            sys.exit(f"error: out of memory{f' ({e})' if str(e) else ''}; " + (
                f"free memory (stop other processes), then continue with {resume}; a resume keeps the run's --n, "
                "--B and network sizes, so to lower them start a new run" if resume else
                "lower --n, --B or the network sizes"))
        if isinstance(e, OSError):      # a full disk, a file size limit, a directory made read-only under the run
            sys.exit(f"error: cannot write {e.filename or 'a file of the run'}: {e.strerror or e}"
                     + (f"; the last checkpoint is whole: free space or fix the permissions, then continue with "
                        f"{resume}" if resume else ""))
        sys.exit(f"aborted; continue with: {resume}" if resume else "aborted")


if __name__ == "__main__":
    run()
