"""A run directory's files, as geppo.py writes and reads them: each written whole
or not at all (write_atomic), the checkpoint, the progress.csv log, config.json
(and what in it makes a run's setting), the record of the code and packages that
made the run, and the lock that gives the directory one owner. What a run reads
back is checked here, so that a damaged or foreign file stops with a message that
names it, never a traceback from deep inside NumPy. runs.py's Run, the run as the
training loop sees it, is built on these; tables.py and sweep.py read runs with them.
"""
import csv
import dataclasses
import io
import json
import math
import os
import sys
import zipfile

try:
    import fcntl                  # POSIX: the lock that gives a run directory one owner
except ImportError:
    fcntl = None

import numpy as np

import geppo
from geppo import ADDED

# the script of a run's commands: geppo.py, beside this package in a clone and once installed
GEPPO_PY = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "geppo.py")


def write_atomic(path, write, dir_fd=None):
    """write(f) into path.tmp, on disk before it is renamed to path: an interruption,
    a full disk or a power cut leaves the old file or the new one, whole, and no .tmp.
    With dir_fd (the run directory's own descriptor: its lock), the file goes into that
    directory, whatever its path names by now (a run directory renamed while its run
    goes on, and another run started under the old name)."""
    if dir_fd is not None and not {os.open, os.rename} <= os.supports_dir_fd:   # os.replace is os.rename's twin
        dir_fd = None                     # not POSIX: by path
    at = {} if dir_fd is None else {"dir_fd": dir_fd}
    target = path if dir_fd is None else os.path.basename(path)
    tmp = target + ".tmp"
    try:
        with os.fdopen(os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o666, **at), "w+b") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())          # the data first: a rename could otherwise reach the disk before it
        if dir_fd is None:
            os.replace(tmp, path)
            sync_dir(os.path.dirname(path))
        else:
            os.replace(tmp, target, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
            os.fsync(dir_fd)
    finally:
        try:                              # a failed write: the last file stays as it was
            os.remove(tmp, **at)
        except FileNotFoundError:
            pass


def sync_dir(d):
    """Put the directory's entries (a rename) on disk, where the system allows it."""
    try:
        fd = os.open(d or ".", os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass                              # not every system syncs a directory
    finally:
        os.close(fd)


def save_checkpoint(path, state, dir_fd=None):
    write_atomic(path, lambda f: np.savez(f, **state), dir_fd)


OPTIONAL_KEYS = ("gym_id", "settings")      # keys that checkpoints of earlier versions lack
RENAMED = {"k": "batches", "buf_r": "buf_rew",     # keys that checkpoints of earlier versions named so
           "obs_mean": "obs_stats_mean", "obs_var": "obs_stats_var", "obs_count": "obs_stats_count",
           "ret_mean": "G_stats_mean", "ret_var": "G_stats_var", "ret_count": "G_stats_count", "buf_ret": "buf_G"}
RENAMED_COLUMNS = {"tv_per_N": "tv_sum_B", "tv_per_N_ppo": "tv_sum_B_target"}   # progress.csv's, likewise

# what a checkpoint must hold for its counters and identity to be checked before the env is made
COUNTERS = ("batches", "update", "steps", "adam_t", "episodes", "tv_hist", "lr", "obs_stats_count", "G_stats_count",
            "obs_stats_var", "G_stats_var")


def load_checkpoint(path, like=None):
    """The arrays of a checkpoint.npz. With `like` (what this run's flat_state
    holds), every key must be there with its shape (check_like)."""
    if not os.path.exists(path):
        d = os.path.dirname(path)
        raise SystemExit(f"error: no checkpoint at {path}: " + (
            "the run there stopped before its first checkpoint, so there is nothing to continue or evaluate; "
            "run its command again (config.json's \"command\"): it starts afresh in that directory"
            if died_before_checkpoint(d) else
            "this directory holds a run's logs only (the shipped results keep config.json and progress.csv): "
            "python -m geppo_lab.plot and --report read it; to evaluate or continue that run, train it again"
            if os.path.exists(os.path.join(d, "progress.csv")) else "was the run started with this --out directory?"))
    try:
        f = np.load(path)
        if not isinstance(f, np.lib.npyio.NpzFile):
            raise ValueError("a single array, not an .npz archive")
        with f:
            st = {k: f[k] for k in f.files}
    except PermissionError as e:          # the file may be whole: nothing to delete
        raise SystemExit(f"error: cannot read the checkpoint {path} ({e.strerror}): give this user read access "
                         f"to it (chmod u+r {path}), then run the command again")
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise SystemExit(f"error: the checkpoint {path} is corrupt or unreadable ({type(e).__name__}: {e}); "
                         "delete it and start a new run, or restore a copy")
    for old, new in RENAMED.items():         # a checkpoint of an earlier version
        if old in st and new not in st:
            st[new] = st.pop(old)
    if "ep" in st and np.shape(st["ep"]) == (2,):
        st["ep_ret"], st["ep_G"] = st.pop("ep")
    check_like(st, like or {}, path)
    bad = [k for k, x in st.items() if x.dtype.kind == "f" and not np.all(np.isfinite(x)) and not k.startswith("act_")]
    if bad:
        raise SystemExit(f"error: the checkpoint {path} holds non-finite values ('{bad[0]}'), so no run can continue "
                         "from it; start a new run, or restore a copy")
    return st


def check_like(st, like, path):
    """Every key of like in the checkpoint st with its shape (None: any shape; tv_hist holds
    up to B values, so its length varies), or the error names the first that is not."""
    for key, x in like.items():
        if key in OPTIONAL_KEYS and key not in st:
            continue
        if key not in st or (x is not None and key != "tv_hist" and np.shape(st[key]) != np.shape(x)):
            found = f"has shape {np.shape(st[key])}, not {np.shape(x)}" if key in st else "is missing"
            raise SystemExit(f"error: the checkpoint {path} does not match this run's config.json ('{key}' {found}); "
                             "it belongs to another run or another version of geppo.py")


def check_identity(run_dir, cfg, st):
    """The checkpoint st must be of the run that config.json (cfg, a dict or namespace)
    describes: the settings it was made with (run_settings: the env, the seed and every
    other but what a resume may change) are config.json's, or, for a checkpoint of an
    earlier version, its env (gym_id). When they differ, the file blamed is the one that
    disagrees with the other two: progress.csv's row of the checkpoint's update sides with
    the checkpoint (config.json was changed) or not (the checkpoint is another run's)."""
    ckpt, cfg_path = os.path.join(run_dir, "checkpoint.npz"), os.path.join(run_dir, "config.json")
    now = json.loads(run_settings(cfg))
    made = json.loads(str(st["settings"])) if "settings" in st else {"env": str(st["gym_id"])} if "gym_id" in st else {}
    if "settings" in st:
        made = {**ADDED, **made}          # a setting added since: the value the run was made with
    changed = [k for k in ({**made, **now} if "settings" in st else made)
               if made.get(k, "absent") != now.get(k, "absent")]
    if not changed:
        return
    k = changed[0]
    was, says = (json.dumps(d.get(k, "absent")) for d in (made, now))
    update = int(st["update"]) if "update" in st else 0
    try:
        rows = read_progress(os.path.join(run_dir, "progress.csv"), update) if update else []
    except SystemExit:                    # missing, damaged or short: it cannot tell
        rows = []
    differ = log_differs(rows[-1], st) if rows else None
    if differ is None:
        raise SystemExit(f"error: {cfg_path} says {k} = {says}, and {ckpt} was made with {was}: the two are of "
                         "different runs, and progress.csv has no row of the checkpoint's update to tell which is "
                         "this one's; restore the one that was replaced from a copy, or start a new run")
    if differ:
        raise SystemExit(f"error: {ckpt} is of another run: it was made with {k} = {was}, where {cfg_path} says "
                         f"{says}, and progress.csv disagrees with it too (at update {update} the log has "
                         f"{differ} in the checkpoint); restore this run's checkpoint.npz from a copy, or start a "
                         "new run")
    raise SystemExit(f"error: {cfg_path} says {k} = {says}, but the run was made with {was} (checkpoint.npz and "
                     "progress.csv agree): config.json was changed since, and a resume goes on with the run's own "
                     "settings, changing --total-steps only; restore config.json, or start a new run")


def log_differs(row, st):
    """How a progress.csv row of the checkpoint st's update differs from what st knows of
    it (steps, episodes, the TV step), as text: '' when they agree."""
    known = {"steps": int(st["steps"]), "episodes": int(st["episodes"]),
             "tv": float(st["tv_hist"][-1]) if np.size(st["tv_hist"]) else ""}
    return ", ".join(f"{k} {row[k]} against {log_value(v)}" for k, v in known.items() if row[k] != str(log_value(v)))


def check_spaces(st, now, run_dir, env_id):
    """The env's spaces now (envs.spaces_record) must be those the run was made with: its
    checkpoint's record, or for a checkpoint of an earlier version what it holds of them
    (the observation's size, the action bounds). An env that reads its bounds from outside
    its kwargs (the environment, a file) would otherwise go on as another run."""
    made = json.loads(str(st["spaces"])) if "spaces" in st else {
        "observation": {"shape": list(np.shape(st["obs_stats_mean"]))} if "obs_stats_mean" in st else {},
        "action": {"low": st["act_low"].tolist(), "high": st["act_high"].tolist()} if "act_low" in st else {}}
    for which in ("observation", "action"):
        was, has = made.get(which, {}), now[which]
        if any(json.dumps(has.get(k)) != json.dumps(v) for k, v in was.items()):
            raise SystemExit(f"error: {env_id} has the {which} space {box_text(has)}, and the run in {run_dir} was "
                             f"made with {box_text(was)} (its checkpoint records it): the env changed since (its code, "
                             "or what it reads its spaces from, such as the environment or a file); restore the env "
                             "as the run had it, or start a new run")


def box_text(space):
    """A space of envs.spaces_record (all of it or a part) as Gymnasium prints a Box."""
    text = {"low": lambda x: str(x[0]) if len(set(x)) == 1 else str(x), "shape": lambda x: str(tuple(x)), "dtype": str}
    text["high"] = text["low"]
    return "Box(" + ", ".join(text[k](space[k]) for k in ("low", "high", "shape", "dtype") if k in space) + ")"


def check_counters(st, path, n, M):
    """The checkpoint's counters must be ones a run can have reached."""
    ok = {"batches": 0 <= st["batches"] <= M, "update": st["update"] >= 0, "steps": st["steps"] >= n,
          "adam_t": st["adam_t"] >= 0, "episodes": st["episodes"] >= 0, "tv_hist": st["tv_hist"].ndim == 1,
          "lr": st["lr"] > 0, "obs_stats_count": st["obs_stats_count"] >= 0,
          "G_stats_count": st["G_stats_count"] >= 0, "obs_stats_var": np.all(st["obs_stats_var"] >= 0),
          "G_stats_var": np.all(st["G_stats_var"] >= 0)}
    bad = [key for key, good in ok.items() if not good]
    if bad:
        raise SystemExit(f"error: the checkpoint {path} holds '{bad[0]}' = {np.array2string(st[bad[0]], threshold=6)}, "
                         "which no run reaches; it was damaged: start a new run, or restore a copy")


def config_object(path):
    """The JSON object of the config.json at path; a ValueError saying why it is not one
    (not JSON, or JSON of another type: another program's file)."""
    with open(path) as f:
        c = json.load(f)
    if not isinstance(c, dict):
        raise ValueError(f"JSON of a {type(c).__name__}, not an object")
    return c


RUN_KEYS = {"env", "algo", "nu", "command"}      # what makes a config.json one geppo.py could have written


def is_run_config(path):
    """Whether path holds a config.json geppo.py could have written: a JSON object with a run's keys."""
    try:
        return RUN_KEYS <= set(config_object(path))
    except (OSError, ValueError):
        return False


def died_before_checkpoint(out):
    """True when out holds what a run that stopped before its first checkpoint leaves:
    a config.json geppo.py wrote for this directory and never resumed, perhaps a
    progress.csv of its header alone, no checkpoint. Nothing of it can be resumed,
    so starting there afresh loses nothing; anything else in doubt is False."""
    log = os.path.join(out, "progress.csv")
    try:
        cfg = config_object(os.path.join(out, "config.json"))
        recorded = os.path.normpath(str(cfg.get("out")))     # as given: relative to the directory it was given in
        here = os.path.realpath(out)
        ours = (RUN_KEYS <= set(cfg) and "resumes" not in cfg
                and (here == os.path.realpath(recorded) if os.path.isabs(recorded) else
                     not recorded.startswith("..") and (here + os.sep).endswith(os.sep + recorded + os.sep)))
        return (ours and not os.path.exists(os.path.join(out, "checkpoint.npz"))
                and (not os.path.exists(log) or sum(1 for _ in open(log, "rb")) <= 1))
    except (OSError, ValueError):
        return False


def lost_config(d):
    """For a directory that holds a run's checkpoint or log but no config.json: what it
    lacks and how to restore it; else None."""
    present = [f for f in ("checkpoint.npz", "progress.csv") if os.path.exists(os.path.join(d, f))]
    if not present or os.path.exists(os.path.join(d, "config.json")):
        return None
    return (f"{d} holds {' and '.join(present)} but no config.json, which holds the run's settings: restore "
            "config.json from a copy (a resume checks it against the settings the checkpoint was made with)")


COLUMNS = ["steps", "update", "episodes", "return_mean", "eval_return", "tv", "tv_target", "lr_actor",
           "clip_frac", "approx_kl", "entropy", "critic_loss", "explained_var", "sps", "time",
           "t_env", "t_policy", "t_update",
           "tv_sum_B", "tv_sum_B_target", "tv_penalty", "surrogate_before", "surrogate_after", "ess"]
TIME_COLUMNS = ("sps", "time", "t_env", "t_policy", "t_update")   # seconds: wall time, and this iteration's split


def columns(M):
    """progress.csv's columns: COLUMNS, then TV to and clip fraction of each prior policy by age."""
    return COLUMNS + [f"tv_prior_{i}" for i in range(M)] + [f"clip_frac_{i}" for i in range(M)]


def read_progress(path, updates=None, fields=None, n=None):
    """The rows of progress.csv, each checked to be whole and numeric; with `updates`,
    only the rows of updates 1..updates, which must all be there in order; with
    `fields`, the header must be those columns; with n, each row's steps and episodes
    must be ones a run of batches of n logs. Errors name the line and what to do."""
    if not os.path.exists(path):
        raise SystemExit(f"error: {path} is missing" + (f", but the checkpoint is at update {updates}: restore it "
                         "from a copy, or start a new run" if updates else "; the run has not logged an update yet"))
    rows = []
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            reader.fieldnames = [RENAMED_COLUMNS.get(c, c) for c in reader.fieldnames or []]   # an earlier version's
            if fields is not None and reader.fieldnames != fields:
                raise ValueError(f"its columns are not this run's ({len(reader.fieldnames or [])} of {len(fields)})")
            cut = None
            for line, row in enumerate(reader, start=2):
                if updates is not None and len(rows) == updates:
                    break                      # rows logged after the checkpoint, a cut one among them
                if cut:
                    raise ValueError(f"line {cut} is cut short or has extra fields")
                if None in row or None in row.values():
                    cut = line                 # the last line, cut by a crash, is not logged yet; another is damage
                    continue
                try:
                    [float(v) for v in row.values() if v != ""]
                except ValueError:
                    raise ValueError(f"line {line} is not numbers") from None
                u = len(rows) + 1
                if row["update"] != str(u):           # as geppo.py writes it: an integer
                    raise ValueError(f"line {line} logs update {row['update']} where {u} belongs")
                if n is not None:
                    episodes = float(row["episodes"])
                    if row["steps"] != str(n * (u + 1)):
                        raise ValueError(f"line {line} logs update {u} at {row['steps']} steps, where it is at "
                                         f"{n * (u + 1)} (the warm-up's {n}, then {n} an update)")
                    if not episodes.is_integer():
                        raise ValueError(f"line {line} logs {row['episodes']} episodes, not a whole number")
                    if rows and episodes < float(rows[-1]["episodes"]):
                        raise ValueError(f"line {line} logs {row['episodes']} episodes, fewer than the "
                                         f"{rows[-1]['episodes']} of line {line - 1}")
                rows.append(row)
            if cut and updates is not None and len(rows) < updates:
                raise ValueError(f"line {cut} is cut short or has extra fields")     # a row the checkpoint needs
    except (ValueError, csv.Error, KeyError) as e:       # UnicodeDecodeError is a ValueError
        raise SystemExit(f"error: {path} is damaged: {e}; restore it from a copy, or start a new run")
    if updates is not None and len(rows) < updates:
        raise SystemExit(f"error: {path} holds {len(rows)} updates, but the checkpoint is at update {updates}: "
                         f"the rows of updates {len(rows) + 1}..{updates} are lost; restore the file from a copy, "
                         "or start a new run")
    return rows


def check_log(path, st, fields, n):
    """The rows of progress.csv that a resume from the checkpoint st keeps, checked: those
    of updates 1..u (st's update), each one geppo.py writes (read_progress), the last
    showing what st knows of it (steps, episodes, TV step)."""
    update = int(st["update"])
    rows = read_progress(path, update, fields, n) if update else []
    differ = log_differs(rows[-1], st) if rows else ""
    if differ:
        raise SystemExit(f"error: {path} and the checkpoint are of different runs: at update {update} the log has "
                         f"{differ} in the checkpoint; restore this run's progress.csv from a copy, or start a new "
                         "run")
    return rows


def log_value(x):
    """A value as progress.csv holds it: floats to 6 significant digits."""
    return f"{x:.6g}" if isinstance(x, (float, np.floating)) else x


def open_log(path, fields, rows, dir_fd=None):
    """progress.csv, opened to append one row per update after the rows kept (check_log's,
    those up to the checkpoint's update; none for a new run): rows logged after them are
    dropped, and said so, as the run logs those updates anew; the kept rows are written
    aside and renamed, never lost. Returns the file and a function that writes and
    flushes one row."""
    update = len(rows)
    later = sum(1 for _ in open(path, "rb")) - 1 - update if update else 0
    if later > 0:
        print(f"note: {path} goes on from the checkpoint's update {update}; the {later} row{'s' * (later > 1)} "
              "logged after it are dropped: the run logs those updates anew")
    text = io.StringIO(newline="")
    kept = csv.DictWriter(text, fieldnames=fields)
    kept.writeheader()
    kept.writerows(rows)
    write_atomic(path, lambda f: f.write(text.getvalue().encode()), dir_fd)
    logf = open(path, "a", newline="") if dir_fd is None else \
        os.fdopen(os.open(os.path.basename(path), os.O_WRONLY | os.O_APPEND, dir_fd=dir_fd), "a", newline="")
    writer = csv.DictWriter(logf, fieldnames=fields)

    def log(row):
        writer.writerow({c: log_value(row[c]) for c in fields})
        logf.flush()
    return logf, log


def file_name(env_id):
    """An env id as part of a file name, one to one: module:EnvId's ':' as '+' and
    namespace/EnvId's '/' as '~', characters no env id holds, so that two ids never
    share a name (earlier versions wrote both as '_', which ids hold: legacy_file_name)."""
    return env_id.replace(":", "+").replace("/", "~")


def legacy_file_name(env_id):
    """file_name of earlier versions: ':' and '/' both as '_' (a run directory of a sweep
    made then is found under it, if its config.json names the env)."""
    return env_id.replace(":", "_").replace("/", "_")


def run_name(env_id, algo, seed, name=file_name):
    """A run directory's name, env__algo__seed (name: file_name, or legacy_file_name)."""
    return f"{name(env_id)}__{algo}__{seed}"


# config.json's bookkeeping; every other key must agree for runs to be seeds of one setting
NOT_SETTINGS = ("env", "algo", "seed", "out", "command", "versions", "blas", "blas_threads", "code", "checkpoint_every", "eval_every",
                "episodes", "resume_exact", "resume_note", "resumes", "inexact_resumes")


# settings that name no variant: the run's identity, what cli.configure derives (DERIVED, eps) and what has
# per-task defaults (cli.PER_TASK); runs tabled together that differ in one are told apart by it (tables.summarise)
UNNAMED = ("algo", "seed", "nu", "M", "adaptive_lr", "eps", "n", "lr_actor", "std_mult", "hidden_pi", "hidden_v")


def setting_text(x):      # a setting's value as a variant names it: 400-300, 0.99, uniform-2b-1, True
    return "-".join(map(setting_text, x)) if isinstance(x, (list, tuple)) else f"{x:g}" if isinstance(x, float) \
        else str(x)


def variant(cfg):
    """A run's variant (cfg: config.json's dict): its algo, then name=value for each geppo.Settings field
    but UNNAMED set off its default (a key cfg lacks is at it): 'geppo', 'geppo B=4 dtype=float64'."""
    cfg = {**ADDED, **cfg}
    return " ".join([cfg["algo"]] + [f"{f.name}={setting_text(cfg[f.name])}" for f in dataclasses.fields(geppo.Settings)
                                     if f.name not in UNNAMED and f.name in cfg and rounded(cfg[f.name]) != rounded(f.default)])


def rounded(x):
    """A setting with its floats to 12 significant digits and its numbers compared as
    numbers (9 and 9.0 alike, as floats), the one rule by which runs are of one setting
    (tables.py groups them by its JSON, sweep.py refuses another): an eps that Lemma 4
    set from an earlier version's nu differs from today's in its last digits."""
    if isinstance(x, float):
        return float(f"{x:.12g}")
    if isinstance(x, int) and not isinstance(x, bool) and abs(x) < 2**53:     # exactly a float
        return float(x)
    if isinstance(x, list):
        return [rounded(v) for v in x]
    if isinstance(x, dict):
        return {k: rounded(v) for k, v in x.items()}
    return x


# what a resume may change in config.json (--total-steps), and what only records the run's history
RESUME_MAY_CHANGE = ("total_steps", "out", "command", "versions", "blas", "blas_threads", "code", "resumes", "inexact_resumes",
                     "resume_note", "resume", "evaluate", "report", "video")


def run_settings(cfg):
    """The settings a run was made under (cfg: a namespace, or config.json's dict), as
    JSON: a checkpoint carries them, so that a resume, --evaluate and load_policy refuse
    a config.json or a checkpoint of another run (check_identity)."""
    return json.dumps({k: v for k, v in sorted((cfg if isinstance(cfg, dict) else vars(cfg)).items())
                       if k not in RESUME_MAY_CHANGE})


def upgrade_config(c):
    """A config.json of an earlier version in today's keys (the dict itself, changed)."""
    if "hidden" in c:                    # from before --hidden-pi/--hidden-v: one size for both
        c["hidden_pi"] = c["hidden_v"] = c.pop("hidden")
    c.setdefault("env_kwargs", {})       # from before --env-kwargs
    c.setdefault("resume_exact", True)   # from before any env without a saveable position could train
    if c.get("max_grad_norm") == "inf":   # write_config's "inf": no clip
        c["max_grad_norm"] = math.inf
    for k, v in ADDED.items():           # a setting added since: the value the run was made with
        c.setdefault(k, v)
    return c


def write_config(out, config, dir_fd=None):
    """config.json, strict JSON (a NaN or infinity has no place in it): the one setting
    that may be infinite, --max-grad-norm inf (no clip), is written as the string "inf",
    which upgrade_config reads back as the number."""
    if config.get("max_grad_norm") == math.inf:
        config = {**config, "max_grad_norm": "inf"}
    write_atomic(os.path.join(out, "config.json"),
                 lambda f: f.write(json.dumps(config, indent=2, allow_nan=False).encode()), dir_fd)


def package_versions():
    from importlib.metadata import version, PackageNotFoundError
    out = {"python": sys.version.split()[0]}
    for name in ("numpy", "scipy", "gymnasium", "mujoco"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def openblas(query, restype):
    """{library: query()} of each OpenBLAS this process has loaded (numpy's, scipy's), by the
    function's name in each build (scipy_openblas_QUERY64_, ..., openblas_QUERY); {} where it
    cannot tell (no /proc/self/maps, another BLAS)."""
    import ctypes
    try:
        paths = {line.split()[-1] for line in open("/proc/self/maps") if "openblas" in line.lower()}
    except OSError:
        return {}
    out = {}
    for path in sorted(p for p in paths if ".so" in p):
        for symbol in (f"scipy_openblas_{query}64_", f"scipy_openblas_{query}", f"openblas_{query}64_", f"openblas_{query}"):
            try:
                f = getattr(ctypes.CDLL(path), symbol)
            except (OSError, AttributeError):
                continue
            f.restype = restype
            out[os.path.basename(os.path.dirname(path)).removesuffix(".libs")] = f()     # numpy.libs/...: numpy
            break
    return out


def blas_kernels():
    """{library: kernel} of each OpenBLAS loaded: the kernel OpenBLAS picks for the CPU (Haswell,
    Zen, ...) sets the round-off of every matrix product, so the same seed and package versions
    repeat a run only on the same kernel."""
    import ctypes
    return {lib: name.decode() for lib, name in openblas("get_corename", ctypes.c_char_p).items()}


def blas_threads():
    """{library: threads} of each OpenBLAS loaded: the thread count splits a matrix product's
    sums, so it sets the round-off as the kernel does (geppo.py asks for one thread, but only
    where the environment sets none)."""
    import ctypes
    return openblas("get_num_threads", ctypes.c_int)


def session_differs(before, now):
    """What of the package versions, the OpenBLAS kernel and threads and the code (a
    config.json's or a resume's record) differs between two sessions of a run, as
    'numpy 1.26.4 -> 2.4.6' texts; a record either lacks is not compared, nor an OpenBLAS
    that one session had not loaded when it recorded (scipy's, before the weights)."""
    out = []
    for key in ("versions", "blas", "blas_threads", "code"):
        a, b = before.get(key), now.get(key)
        if a is None or b is None:
            continue
        for k in sorted(set(a) & set(b) if key.startswith("blas") else set(a) | set(b)):
            if a.get(k) != b.get(k):
                out.append(f"{key} {k} {a.get(k)} -> {b.get(k)}")
    return out


def check_time_limit(st, limit, run_dir, env_id):
    """The env's time limit now (its TimeLimit's max_episode_steps, 0 for none) must be
    the one the run was made with (the checkpoint's time_limit; a checkpoint of an
    earlier version records none): another one makes other episodes, another run."""
    if "time_limit" in st and int(st["time_limit"]) != limit:
        text = lambda x: f"a time limit of {x:,} steps" if x else "no time limit"
        raise SystemExit(f"error: {env_id} has {text(limit)}, and the run in {run_dir} was made with "
                         f"{text(int(st['time_limit']))} (its checkpoint records it): the env changed since (its "
                         "registration, or what it reads it from); restore the env as the run had it, or start a "
                         "new run")


def code_version(here=os.path.dirname(os.path.abspath(__file__))):
    """{"commit": the git commit of the checkout here (this file's), "modified": its
    tracked .py files with uncommitted changes}, so that a run's config.json names the
    code that made it; None for each where the code is no git checkout of its own (a
    copied tree, or a package installed into a venv or site-packages that some other
    clone encloses: the checkout's top must be here or its parent, as in a clone of
    this project, whose package lies at its top)."""
    import subprocess
    git = lambda *a: subprocess.run(["git", "-C", here, *a], capture_output=True, text=True, timeout=30)
    try:
        top = git("rev-parse", "--show-toplevel")
        head = git("rev-parse", "HEAD")
        changed = git("status", "--porcelain", "--untracked-files=no", "--", "*.py")
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "modified": None}
    if top.returncode or head.returncode or changed.returncode:
        return {"commit": None, "modified": None}
    own = {os.path.realpath(here), os.path.dirname(os.path.realpath(here))}
    if os.path.realpath(top.stdout.strip()) not in own:        # an enclosing clone, not the code's own
        return {"commit": None, "modified": None}
    return {"commit": head.stdout.strip(), "modified": sorted(line[3:] for line in changed.stdout.splitlines())}


def command_line(argv):
    """The command as a user on another machine would type it: python, then the
    script's path relative to the working directory, then the flags as given."""
    import shlex
    return shlex.join(["python", os.path.relpath(argv[0]) if argv else "geppo.py", *argv[1:]])


RUN_FILES = ("config.json", "progress.csv", "checkpoint.npz")


def try_lock(out):
    """An exclusive flock on the directory out, held until the returned descriptor is
    closed (or the process ends); None when another process holds it."""
    fd = os.open(out, os.O_RDONLY)
    try:
        if fcntl:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return fd
    except OSError:
        os.close(fd)
        return None


def busy(out):
    """True when a geppo.py holds the run directory's lock (lock_run_dir): one started or
    resumed, perhaps in its warm-up, that a sweep must not start beside, nor leave a file
    of its own in, and whose directory --evaluate must not take for a dead run's."""
    fd = try_lock(out)
    if fd is None:
        return True
    os.close(fd)                  # closing releases it: the next owner takes it
    return False


def lock_run_dir(parser, out):
    """The run directory's lock, held while this process writes into it: a second
    run, resume or sweep on the same directory stops instead of mixing files."""
    fd = try_lock(out)
    if fd is None:
        parser.error(f"{out} is in use: another geppo.py process is writing to it; wait for it to end, or stop it")
    return fd
