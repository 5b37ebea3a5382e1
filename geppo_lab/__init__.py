"""The program and the study tools around the algorithm's four modules (geppo.py,
nets.py, vtrace.py, weights.py), which this package imports and is never imported by:
`geppo_lab.train(env="Hopper-v4", ...)` runs what `python geppo.py` runs and returns the
run directory; `geppo_lab.load_policy(run_dir)` is its agent; the tools run as
`python -m geppo_lab.sweep`, `geppo_lab.plot` and `geppo_lab.bench`."""
import geppo            # first: it keeps BLAS to one thread, which numpy reads as it loads


def __getattr__(name):
    """train and load_policy, imported on first use (PEP 562): `python geppo.py` runs
    geppo_lab.cli as its main module, which must not be imported before."""
    if name in ("train", "load_policy"):
        from geppo_lab import agent, cli
        return getattr(cli if name == "train" else agent, name)
    raise AttributeError(f"module 'geppo_lab' has no attribute {name!r}")
