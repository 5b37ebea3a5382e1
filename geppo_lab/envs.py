"""The env side of geppo.py: making an env from an id (`module:EnvId` too) and
its kwargs, with the spaces GePPO here handles; the env as the training loop
steps it, checked (CheckedEnv); the env's saved position, for an exact resume;
the camera that films it; evaluating a policy on it; and the env's failures
named. A misbehaving env stops with a message that names the env, the step and
what to do, never a traceback from deep inside the env or NumPy. Nothing here
knows of run directories (runs.py) or of the algorithm (geppo.py): how to go on
after a failure is the run's to say.
"""
import difflib
import json
import math
import os
import sys
import time

import numpy as np

SAID = set()        # the warnings that making an env has printed in this process (make_env says each once)
HERE = os.path.dirname(os.path.abspath(__file__))      # the package; the algorithm's modules lie beside it


def gym_make(env_id, **kwargs):
    """gym.make, printing each warning it gives at most once a process: the same env is
    made several times a run (checked first, trained on, evaluated on), and Gymnasium's
    'out of date' for the v4 ids and MuJoCo's 'settotalmass' for their models, which
    the README explains, would otherwise come with each."""
    import warnings
    import gymnasium as gym
    try:
        import mujoco            # MuJoCo's compiler warns through this hook, not Python's warnings
        mujoco.set_mju_user_warning(lambda text: once("WARNING: " + text))
    except ImportError:
        pass
    with warnings.catch_warnings(record=True) as caught:     # the filters still apply: an ignored one stays so
        try:
            return gym.make(env_id, **kwargs)
        finally:
            for w in caught:
                once(warnings.formatwarning(w.message, w.category, w.filename, w.lineno, w.line).rstrip("\n"))


def once(text):
    """text on stderr, unless this process has printed it already."""
    if text not in SAID:
        SAID.add(text)
        print(text, file=sys.stderr, flush=True)


def set_rng_state(bit_generator, text, key):
    """A random stream's state from its JSON in a checkpoint, or an error naming the key."""
    try:
        bit_generator.state = json.loads(str(text))
    except (ValueError, TypeError, KeyError) as e:
        raise SystemExit(f"error: the checkpoint's '{key}' is not a random state ({type(e).__name__}: {e}); "
                         "it was damaged: start a new run, or restore a copy")


def make_env(env_id, env_kwargs=None, render_mode=None):
    """gym.make(env_id, **env_kwargs) with errors that say what to do, and the spaces
    GePPO here handles: a 1-D Box action space; observations in a 1-D Box, or a Dict
    of Boxes, flattened by Gymnasium's FlattenObservation (so dm_control tasks work
    through shimmy). env_id is anything gym.make takes, 'module:EnvId' too: gym.make
    imports the module, which registers EnvId, so a resumed run finds it again.
    render_mode "rgb_array" (a video) films through the model's tracking camera where it
    has one (tracking_camera) and env_kwargs choose no other, so the agent stays in view."""
    import gymnasium as gym
    spaces = gym.spaces
    kwargs = {**(env_kwargs or {}), **({"render_mode": render_mode} if render_mode else {})}
    named = env_id + (f" with {json.dumps(kwargs)}" if kwargs else "")
    try:
        env = gym_make(env_id, **kwargs)
    except (gym.error.UnregisteredEnv, gym.error.DeprecatedEnv) as e:      # the id; its module, if any, was imported
        module, _, name = env_id.rpartition(":")
        prefix = f"{module}:" if module else ""          # the module is needed again in a new process
        home = lambda spec: getattr(spec.entry_point, "__module__", None) or str(spec.entry_point).split(":")[0]
        ids = [k for k, spec in gym.registry.items()     # a module's own ids: those whose entry point it holds
               if not module or home(spec).split(".")[0] == module.split(".")[0]]
        close = difflib.get_close_matches(name, ids, n=3, cutoff=0.5)
        # an id another package registers (shimmy's dm_control/...) needs that package imported in a new process
        imports = lambda c: prefix or ("" if (top := home(gym.registry[c]).split(".")[0]) in ("gymnasium", "__main__")
                                       else f"{top}:")
        imported = getattr(sys.modules.get(module), "__file__", None) if module else None
        own = imported and os.path.dirname(os.path.abspath(imported)) in (HERE, os.path.dirname(HERE))
        hint = (f" Did you mean {', '.join(imports(c) + c for c in close)}?" if close else
                f" {module} is the name of one of geppo's own modules ({imported}), which was imported instead of "
                "yours: rename your module" if own else
                f" The module {module}{f' ({imported})' if imported else ''} was imported, but registers no env of "
                "that name: give the id it passes to gym.register" if module else f" ({e})")
        if not module and isinstance(e, gym.error.NamespaceNotFound):
            hint = namespace_hint(name) or hint
        raise SystemExit(f"error: unknown environment '{env_id}'.{hint}")
    except Exception as e:  # a missing simulator, a bad install, a keyword the env does not take: say which env and why
        where = (" (python imports the module from the directory of geppo.py or from PYTHONPATH, "
                 "e.g. PYTHONPATH=. python geppo.py ...)") if ":" in env_id and isinstance(e, ImportError) else ""
        raise SystemExit(f"error: could not create '{named}': {type(e).__name__}: {e}{where}")
    chosen = {"camera_name", "camera_id"} & set(kwargs)
    camera = tracking_camera(env) if render_mode == "rgb_array" and not chosen else {}
    if camera:          # Gymnasium's default view is a free camera that stays where the agent started
        try:
            tracked = gym_make(env_id, **kwargs, **camera)
        except Exception:
            tracked = None          # an env that takes no camera at make time: its own view
        if tracked is not None:
            discard(env)
            env = tracked
    act, obs = env.action_space, env.observation_space
    if not (isinstance(act, spaces.Box) and len(act.shape) == 1 and act.shape[0] > 0):
        discard(env)
        raise SystemExit(f"error: '{env_id}' has the action space {act}; GePPO here needs continuous (Box) actions "
                         "in one vector, a 1-D Box of at least one action (its policy is a Gaussian over that vector)")
    if not np.issubdtype(act.dtype, np.floating):     # the Gaussian's actions are real: the env would get floats
        discard(env)
        raise SystemExit(f"error: '{env_id}' has the action space {act}, of {act.dtype} actions; GePPO here needs "
                         "continuous actions, a Box of floats (its policy is a Gaussian, whose actions are not "
                         "whole numbers): give the env a float Box and round inside it, if it needs integers")
    width = np.asarray(act.high, np.float64) - np.asarray(act.low, np.float64)
    if not np.all(width >= 1e-6):     # the initial std is half the width: log-probabilities would overflow
        discard(env)
        raise SystemExit(f"error: '{env_id}' has action bounds of width {width.min():g} (low {act.low}, high "
                         f"{act.high}); GePPO's Gaussian starts with a std of half the width, and bounds narrower "
                         "than 1e-6 overflow its log-probabilities: rescale the env's actions, e.g. with "
                         "gymnasium.wrappers.RescaleAction(env, -1, 1)")
    image = lambda s: s.dtype == np.uint8 and len(s.shape) >= 2
    if isinstance(obs, spaces.Dict) and all(isinstance(s, spaces.Box) and not image(s) for s in obs.values()):
        return gym.wrappers.FlattenObservation(env)
    if not (isinstance(obs, spaces.Box) and len(obs.shape) == 1):
        discard(env)
        raise SystemExit(f"error: '{env_id}' has the observation space {obs}; GePPO here needs observations in one "
                         "vector, a 1-D Box, or a Dict of Boxes, which it flattens: its networks are MLPs, with no "
                         "convolutions for images, so wrap the env to give a vector first")
    return env


def discard(env):
    """Close an env that is refused, replaced or done with, where its own error on closing
    (a CheckedEnv's is a SystemExit that names it) must not hide why."""
    try:
        env.close()
    except (Exception, SystemExit):
        pass


def say_import(env_id, source):
    """Before an env of someone else's run directory is made: say, on the console, which
    Python module its id (module:EnvId) imports, and so runs, and where that module is
    (for a top-level name, found without running it)."""
    module = env_id.rpartition(":")[0]
    if not module:
        return
    import importlib.util
    try:
        spec = importlib.util.find_spec(module) if "." not in module else None
    except (ImportError, ValueError):
        spec = None
    where = f" ({spec.origin})" if spec is not None and spec.origin else ""
    print(f"note: {source} names the env {env_id}: making it imports the Python module {module}{where}, "
          "which runs its code", flush=True)


def spaces_record(env):
    """The observation and action spaces of env as a run's checkpoint records them (part
    of what a run is: rundir.check_spaces compares them on a resume and an evaluation)."""
    box = lambda s: {"shape": list(s.shape), "dtype": str(s.dtype), "low": np.asarray(s.low, float).tolist(),
                     "high": np.asarray(s.high, float).tolist()}
    return {"observation": box(env.observation_space), "action": box(env.action_space)}


# namespaces of ids that a module of another name registers when imported, and what installs it
NAMESPACE_MODULES = {"dm_control": ("shimmy", "shimmy[dm-control]")}


def namespace_hint(env_id):
    """For namespace/Name-vN whose namespace gym.make does not know, as nothing imported
    the module that registers it: that module (NAMESPACE_MODULES', or one named as the
    namespace), imported here to see, and the id that imports it first, module:env_id,
    as make_env's hint; what to install when the known module is missing; else None."""
    import importlib
    import importlib.util
    import gymnasium as gym
    namespace = env_id.split("/")[0]
    known = NAMESPACE_MODULES.get(namespace)
    for module in dict.fromkeys(([known[0]] if known else []) + [namespace]):
        if not module.isidentifier() or importlib.util.find_spec(module) is None:
            continue
        try:
            importlib.import_module(module)
        except Exception:                  # a module that does not import: not the one
            continue
        ids = [k for k in gym.registry if k.startswith(namespace + "/")]
        close = [env_id] if env_id in ids else difflib.get_close_matches(env_id, ids, n=3, cutoff=0.5)
        if close:
            return (f" The module {module} registers the namespace {namespace} when imported, which gym.make does "
                    f"not do by itself: " + ("give" if close == [env_id] else "did you mean") + " "
                    + ", ".join(f"{module}:{c}" for c in close) + ("" if close == [env_id] else "?"))
    if known:
        return (f" The namespace {namespace} is registered by the module {known[0]} when imported: "
                f"pip install '{known[1]}', then give {known[0]}:{env_id}")
    return None


def tracking_camera(env):
    """The gym.make keyword that films env through its MuJoCo model's camera that follows
    the agent: {"camera_name": "track"} for Gymnasium's locomotion tasks (their models name
    it so, mode trackcom), else the first camera in a tracking mode; {} for an env with no
    MuJoCo model or no such camera (its default view is kept)."""
    model = getattr(env.unwrapped, "model", None)
    try:
        import mujoco
    except ImportError:
        return {}
    if not isinstance(model, mujoco.MjModel):
        return {}
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "track") >= 0:
        return {"camera_name": "track"}
    tracking = {int(mujoco.mjtCamLight.mjCAMLIGHT_TRACK), int(mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)}
    ids = [i for i in range(model.ncam) if int(model.cam_mode[i]) in tracking]
    if not ids:
        return {}
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, ids[0])
    return {"camera_name": name} if name else {"camera_id": ids[0]}


def check_renders(env, env_id, command):
    """Stop, saying what to set, unless env.render() gives an image a GIF can hold (uint8,
    RGB or grey); MuJoCo without a display has no OpenGL context unless MUJOCO_GL names a
    headless one. env: a CheckedEnv (its reset checked) or any env; render() is guarded
    here, with that advice. Returns the frame."""
    import gc
    env.reset(seed=0)
    hook, sys.unraisablehook = sys.unraisablehook, lambda unraisable: None
    try:          # a renderer that failed half-made fails again in its __del__: its own error is said below
        frame = (env.env if isinstance(env, CheckedEnv) else env).render()
    except Exception as e:
        frame = f"{type(e).__name__}: {e}"
    finally:
        gc.collect()
        sys.unraisablehook = hook
    if not isinstance(frame, np.ndarray):
        gl, frame = os.environ.get("MUJOCO_GL"), f"render() gave {frame!r}" if not isinstance(frame, str) else frame
        other = {"egl": "osmesa", "osmesa": "egl"}.get(gl, "egl or osmesa")
        advice = ("install what it names" if "not installed" in frame else
                  "its render() must return an RGB image in render_mode 'rgb_array'"
                  if "mujoco" not in type(env.unwrapped).__module__ and "GL" not in frame else
                  f"MUJOCO_GL={gl} does not work here, try {other}; when neither works, no OpenGL renderer "
                  "is installed (e.g. libegl1 or libosmesa6)" if gl else
                  f"without a display set MUJOCO_GL=egl (or osmesa): MUJOCO_GL=egl {command}")
        raise SystemExit(f"error: could not render {env_id} ({frame}); {advice}")
    if frame.dtype != np.uint8 or not (frame.ndim == 2 or frame.ndim == 3 and frame.shape[2] in (3, 4)):
        raise SystemExit(f"error: {env_id}'s render() gives frames of dtype {frame.dtype} and shape {frame.shape}; a "
                         "GIF's frames are uint8 images (height x width x 3 for RGB, or height x width for grey): "
                         "make the env's render() return those (e.g. (255 * frame).astype(np.uint8) for floats in "
                         "[0, 1])")
    return frame


def dict_layout(env):
    """For an env that make_env flattened, what policy_act needs to flatten its Dict
    observations without Gymnasium: the keys in order and each entry's dtype; else {}."""
    import gymnasium as gym
    if not isinstance(env, gym.wrappers.FlattenObservation):
        return {}
    entries = env.env.observation_space.spaces
    return {"dict_keys": np.array(list(entries)), "dict_dtypes": np.array([str(s.dtype) for s in entries.values()]),
            "dict_sizes": np.array([int(np.prod(s.shape)) for s in entries.values()])}


def env_state_saveable(env):
    """Whether get_env_state saves all of the env's position, so that a resume is
    exact: Gymnasium's own MuJoCo envs (the simulator's state) and classic-control envs
    (their `state`), under gym.make's own wrappers only. Any other env (Box2D's worlds,
    a custom env) or wrapper may keep its position where these do not look, so it is
    not saved and a resume starts a fresh episode."""
    import gymnasium as gym
    known = (gym.wrappers.TimeLimit, gym.wrappers.OrderEnforcing, gym.wrappers.PassiveEnvChecker,
             gym.wrappers.FlattenObservation)        # TimeLimit's counter is saved; the others hold no position
    while isinstance(env, gym.Wrapper):
        if type(env) not in known:                   # a wrapper of its own may keep state (a random stream, ...)
            return False
        env = env.env
    return type(env).__module__.startswith(("gymnasium.envs.mujoco.", "gymnasium.envs.classic_control."))


def time_limit(env):
    """The TimeLimit wrapper of a gym.make env (checked or not), or None."""
    import gymnasium as gym
    env = env.env if isinstance(env, CheckedEnv) else env
    while isinstance(env, gym.Wrapper) and not isinstance(env, gym.wrappers.TimeLimit):
        env = env.env
    return env if isinstance(env, gym.wrappers.TimeLimit) else None


def get_env_state(env):
    """What an env needs to continue exactly where it is: the simulator state
    (MuJoCo's integration state, or a classic-control `state`), the time-limit
    counter and the env's random stream.

    MuJoCo's integration state is all the next mj_step reads, but the envs'
    rewards also read body positions left by the last step (Ant's and
    Reacher's xpos, Humanoid's xipos), so those are saved too. Nothing ({}) for an
    env whose position cannot be saved (env_state_saveable)."""
    if not env_state_saveable(env):
        return {}
    import mujoco
    u, limit = env.unwrapped, time_limit(env)
    if hasattr(u, "data"):
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        sim = np.empty(mujoco.mj_stateSize(u.model, spec))
        mujoco.mj_getState(u.model, u.data, sim, spec)
        sim = np.concatenate([sim, u.data.xpos.ravel(), u.data.xipos.ravel()])
    else:
        sim = np.array(u.state, dtype=np.float64)
    return {"sim": sim, "elapsed": limit._elapsed_steps if limit else 0,
            "np_random": json.dumps(u.np_random.bit_generator.state)}


def set_env_state(env, st):
    """get_env_state's mirror."""
    import mujoco
    u, limit = env.unwrapped, time_limit(env)
    if hasattr(u, "data"):
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        size, nx = mujoco.mj_stateSize(u.model, spec), u.data.xpos.size
        mujoco.mj_setState(u.model, u.data, st["sim"][:size], spec)
        u.data.xpos.flat[:] = st["sim"][size:size + nx]
        u.data.xipos.flat[:] = st["sim"][size + nx:]
    else:
        u.state = st["sim"].copy()
    if limit:
        limit._elapsed_steps = int(st["elapsed"])
    set_rng_state(u.np_random.bit_generator, st["np_random"], "env_np_random")


FLOATS = (float, int, np.float64, np.float32)     # rewards that are numbers without a conversion
REALS = (float, np.float64, np.float32)           # the ones math.isfinite takes as they are (an int can overflow it)
F64 = np.dtype(np.float64)                        # one object: `is` tells an observation that needs no conversion


# what Gymnasium's API has each call of the env return, for the failure's message
RETURNS = {"reset": (2, "env.reset must return (observation, info)"),
           "step": (5, "env.step must return (observation, reward, terminated, truncated, info), an observation of "
                       "its observation_space's shape and a number as reward")}


class CheckedEnv:
    """An env that the training loop steps like any other, with every call into it
    guarded (call: reset, step, close, render) and what it returns checked: the number
    of values, an observation of the space's shape (a single entry would broadcast into
    the buffer unseen), a number as reward, finite values (before they reach the
    normalisers, the update or a checkpoint). The observation is returned as a float64
    copy, so that an env returning one array it keeps changing cannot rewrite what the
    buffer holds. Whatever the env raises (a Ctrl-C aside) becomes a message that names
    the env, the step and what was wrong, ending in go_on(): how to go on, which the run
    supplies (the checkpoint, the command that resumes). It counts the run's environment
    steps (`steps`; a resume sets it) and sums the seconds spent inside the env
    (`seconds`, the log's t_env); a Run has it call progress(step) when its console
    has been silent until next_say (a slow env's batch). Everything else is the env's own."""

    def __init__(self, env, env_id, go_on=None, evaluation=False):
        self.env, self.env_id, self.evaluation = env, env_id, evaluation     # evaluation: no step numbers
        self.go_on = go_on or (lambda: "fix the env, then run the command again")
        self.shape = env.observation_space.shape
        self.ones = np.ones(self.shape)
        self.steps, self.seconds = 0, 0.0
        self.saveable = env_state_saveable(env)     # a Run makes it config.json's resume_exact too
        self.progress, self.next_say = None, math.inf   # progress(step): a Run's console line, due at next_say

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, **kwargs):
        step = max(self.steps, 1)
        o, info = self.call("reset", step, **kwargs)
        after = "observation of the reset after it" if self.steps else "observation of the first reset, before"
        return self.checked(o, "observation of a reset", after, step, "reset"), info

    def step(self, action):
        # This runs at every step of training, beside an env step of tens of microseconds, and
        # in full it took a tenth of that: what most envs return (a float reward, a float64
        # array of the space's shape) passes in a few cheap tests and one copy; anything else
        # takes check_reward and checked, which accept the same and say what is wrong.
        t = time.perf_counter()
        if t > self.next_say:            # a slow env: the console has been silent for a while
            self.next_say = math.inf
            self.progress(self.steps + 1)
        o, rew, term, trunc, info = self.call("step", self.steps + 1, action)
        self.seconds += time.perf_counter() - t
        self.steps += 1
        if not (type(rew) in REALS and math.isfinite(rew)):
            self.check_reward(rew)
        if type(o) is np.ndarray and o.dtype is F64 and o.shape == self.shape:
            o = o.copy()                 # checked's copy, for an array that needs no conversion
            if not math.isfinite(o.dot(self.ones)):
                self.check_finite(o, "observation", self.steps)
        else:
            o = self.checked(o, "observation", "observation", self.steps)
        return o, rew, term, trunc, info

    def check_reward(self, rew):
        try:
            number = type(rew) in FLOATS or np.ndim(rew) == 0 and isinstance(np.asarray(rew).item(), (int, float))
            finite = number and math.isfinite(rew)
        except (TypeError, ValueError, OverflowError):        # ragged, or an int past the float range
            number = finite = False
        if not number:
            raise self.failure(TypeError(f"a reward of type {type(rew).__name__} and shape {np.shape(rew)}"))
        if not finite:
            self.nonfinite("reward", self.steps, rew)

    def close(self):
        self.call("close")

    def render(self):
        return self.call("render")

    def call(self, name, step=None, *args, **kwargs):
        """The env's own method `name`, the one way into the env: anything it raises is the
        env's failure, named (a KeyboardInterrupt stays a Ctrl-C), and what it returns is
        counted as Gymnasium's API has it."""
        try:
            out = getattr(self.env, name)(*args, **kwargs)
        except KeyboardInterrupt:
            raise
        except SystemExit as e:          # sys.exit in the env would end the run without a word
            raise self.failure(RuntimeError(f"the env called sys.exit({e.code!r})"), step, name, own=True) from e
        except BaseException as e:       # the env's own error, a MemoryError inside it, a GeneratorExit
            raise self.failure(e, step, name, own=True) from e
        count = RETURNS.get(name, (None,))[0]
        if count and not (isinstance(out, (tuple, list)) and len(out) == count):
            raise self.failure(TypeError(f"env.{name}() returned " + (f"{len(out)} values" if isinstance(
                out, (tuple, list)) else f"a {type(out).__name__}") + f", where Gymnasium's API has {count}"), step, name)
        return out

    def failure(self, e, step=None, name="step", own=False):
        """The SystemExit that names the env, where (step, evaluation, or close() and render()),
        what was wrong and how to go on; own: an error the env's code raised, else one of
        what it returned (then what its API must return is said)."""
        where = (f" in {name}()" if name not in RETURNS else " in an evaluation episode" if self.evaluation
                 else f" at environment step {self.steps if step is None else step:,}")
        hint = ("the memory ran out inside the env: free memory, e.g. by stopping other processes"
                if isinstance(e, MemoryError) else None if own else RETURNS.get(name, (None, None))[1])
        return SystemExit(f"error: {self.env_id} failed{where}: {type(e).__name__}: {e}".rstrip(": ")
                          + (f" ({hint})" if hint else "") + f"; {self.go_on()}")

    def checked(self, o, what, finite_what, step, name="step"):
        try:
            x = np.asarray(o)
            if x.shape != self.shape:
                raise ValueError(f"an {what} of shape {x.shape}, where its observation_space has {self.shape}")
            if x.dtype.kind not in "biuf":       # complex, strings, objects: no silent cast
                raise TypeError(f"an {what} of dtype {x.dtype}, where its observation_space has real numbers")
            o = np.array(x, dtype=np.float64)    # a copy; exact for float32 and integer observations
        except (TypeError, ValueError, OverflowError) as e:    # a ragged list among them
            raise self.failure(e, step, name) from e
        if not math.isfinite(o.dot(self.ones)):
            self.check_finite(o, finite_what, step)
        return o

    def check_finite(self, o, what, step):
        """After a sum of o that is not finite: the sum is finite only if every entry is (a
        NaN or inf carries through), and is quick; one that overflowed from finite entries
        is told apart by the entries themselves."""
        if not np.isfinite(o).all():
            self.nonfinite(what, step, o)

    def nonfinite(self, what, step, x):
        if self.evaluation:
            raise FloatingPointError(f"{self.env_id} returned a non-finite {what} in an evaluation episode: {x}; "
                                     f"its return would be meaningless (check the env); {self.go_on()}")
        raise FloatingPointError(f"{self.env_id} returned a non-finite {what} at environment step {step:,}: {x}; "
                                 f"GePPO cannot learn from it (check the env); {self.go_on()}")

    def get_state(self):
        return get_env_state(self.env) if self.saveable else {}

    def set_state(self, st):
        set_env_state(self.env, st)


EVAL_CAP = 1000     # steps of an evaluation episode on an env without a time limit (MuJoCo's own is 1000)


def evaluate(env, act, episodes, seed, frames=None, frame_every=1, progress=None):
    """Mean and std of the undiscounted return of act(o) (policy_act's mean action),
    each episode reset with its own seed so evaluations never touch the training stream,
    and how many episodes were cut at EVAL_CAP steps (only on an env without a time limit).
    With a list `frames`, every frame_every-th image of env.render() is appended to it,
    and progress(len(frames)) called after each (a video's console line). An env that is
    not a CheckedEnv is stepped through one, so that its failures are named alike."""
    if not isinstance(env, CheckedEnv):
        env = CheckedEnv(env, env.spec.id if env.spec else type(env.unwrapped).__name__, evaluation=True)
    returns, cap, capped = [], math.inf if time_limit(env) else EVAL_CAP, 0
    for j in range(episodes):
        o, _ = env.reset(seed=seed + j)
        total, done, t = 0.0, False, 0
        while not done and t < cap:
            if frames is not None and t % frame_every == 0:
                frames.append(env.render())
                if progress:
                    progress(len(frames))
            o, r, term, trunc, _ = env.step(act(o))
            total, t = total + float(r), t + 1
            done = term or trunc
        returns.append(total)
        capped += not done
    return float(np.mean(returns)), float(np.std(returns)), capped
