"""The program and the study tools around the algorithm's four modules (geppo.py,
nets.py, vtrace.py, weights.py), which this package imports and is never imported by:
`geppo_lab.train(env="Hopper-v4", ...)` runs what `python geppo.py` runs and returns the
run directory; `geppo_lab.load_policy(run_dir)` is its agent; the tools run as
`python -m geppo_lab.sweep`, `geppo_lab.plot` and `geppo_lab.bench`."""
import importlib.util as _util
import os as _os


def _check_own_modules():
    """The algorithm's modules beside this package, or an ImportError naming the file that
    shadows one (a user's nets.py or weights.py on PYTHONPATH or in the working directory,
    which Python finds first), where the program would fail deep inside with another error."""
    home = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
    for name in ("geppo", "nets", "vtrace", "weights"):
        spec = _util.find_spec(name)
        origin = spec.origin if spec else None
        if origin and _os.path.dirname(_os.path.abspath(origin)) != home:
            raise ImportError(f"the module {name} Python finds is {origin}, not geppo's own "
                              f"({_os.path.join(home, name + '.py')}): a file of that name on PYTHONPATH or in the "
                              "working directory shadows it; rename that file")


_check_own_modules()
import geppo            # first: it keeps BLAS to one thread, which numpy reads as it loads  # noqa: E402


def __getattr__(name):
    """train and load_policy, imported on first use (PEP 562): `python geppo.py` runs
    geppo_lab.cli as its main module, which must not be imported before."""
    if name in ("train", "load_policy"):
        from geppo_lab import agent, cli
        return getattr(cli if name == "train" else agent, name)
    raise AttributeError(f"module 'geppo_lab' has no attribute {name!r}")
