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
import geppo            # first: it keeps BLAS to one thread, which numpy reads as it loads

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
