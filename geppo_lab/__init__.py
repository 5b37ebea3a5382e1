"""geppo_lab: the program and the study tools around the reference GePPO, whose
algorithm is the four modules beside this package (geppo.py, nets.py, vtrace.py,
weights.py). Imports run one way: this package imports those, never the reverse.

    geppo --env Hopper-v4                              # installed: the same as python geppo.py --env Hopper-v4
    run_dir = geppo_lab.train(env="Hopper-v4", total_steps=200_000, seed=0)
    act = geppo_lab.load_policy(run_dir)               # the trained agent, NumPy only: action = act(obs)
    python -m geppo_lab.sweep --envs Hopper-v4 --seeds 0-4    # and geppo_lab.plot, geppo_lab.bench

cli (the command line, train), envs (the env and its checks), rundir (a run
directory's files), runs (the run as the training loop sees it), agent
(load_policy), sweep, tables, stats, plot (the results) and bench (speed).
"""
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

__all__ = ["train", "load_policy"]


def __getattr__(name):
    """geppo_lab.train and geppo_lab.load_policy, imported on first use (PEP 562): `python
    geppo.py` runs geppo_lab.cli as its main module, which must not be imported before."""
    if name == "train":
        from geppo_lab.cli import train
        return train
    if name == "load_policy":
        from geppo_lab.agent import load_policy
        return load_policy
    raise AttributeError(f"module 'geppo_lab' has no attribute {name!r}")
