"""Relations of the algorithm that no other test pins: each epoch's own shuffle, and
the warm-up batch starting both normalisers (to be folded into test_geppo.py)."""
import json
import os

import numpy as np

import nets
import runs

from conftest import record, run


def test_every_epoch_draws_its_own_shuffle_of_the_buffer(tmp_path, monkeypatch):
    """Step 4 shuffles the buffer once an epoch: each epoch's minibatches are another
    partition of the same samples, so no epoch steps through the last one's minibatches
    again (the samples are told apart by their V-trace targets)."""
    calls = record(monkeypatch, nets, "value_loss")
    out = run(tmp_path, "shuffle", "--total-steps", "1024", "--epochs", "3", "--dtype", "float64")
    cfg = json.load(open(os.path.join(out, "config.json")))
    per_epoch, epochs = cfg["minibatches"], cfg["epochs"]
    per_update = per_epoch * epochs
    assert len(calls) == 3 * per_update
    for u in range(3):
        epoch = [[frozenset(c["in"]["target"].tolist()) for c in calls[u * per_update + e * per_epoch:][:per_epoch]]
                 for e in range(epochs)]
        samples = set().union(*epoch[0])
        assert len(samples) == sum(len(mb) for mb in epoch[0])             # targets tell the samples apart
        for e in range(1, epochs):
            assert set().union(*epoch[e]) == samples                          # the same samples, every one once
            assert not set(epoch[e]) & set(epoch[e - 1]), (u, e)              # and no minibatch of the epoch before


def test_the_warm_up_batch_starts_both_normalisers(tmp_path, monkeypatch):
    """The warm-up batch, the initial policy's, feeds the observation normaliser and the
    return scale (the variance of its discounted returns G_t) before the first update,
    which scales its rewards by that variance."""
    saved = record(monkeypatch, runs, "save_checkpoint")
    out = run(tmp_path, "warm", "--total-steps", "512", "--dtype", "float64")
    n = json.load(open(os.path.join(out, "config.json")))["n"]
    first = saved[0]["in"]["state"]                                          # the checkpoint after the warm-up
    assert int(first["steps"]) == n and int(first["update"]) == 0
    s, G = first["buf_s"][-n:], first["buf_G"][-n:]                            # the warm-up batch, the buffer's newest
    assert first["obs_stats_count"] == n and first["G_stats_count"] == n
    np.testing.assert_allclose(first["obs_stats_mean"], s.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(first["obs_stats_var"], s.var(axis=0), rtol=1e-12)
    np.testing.assert_allclose(first["G_stats_mean"], G.mean(), rtol=1e-12)
    np.testing.assert_allclose(first["G_stats_var"], G.var(), rtol=1e-12)
    assert abs(float(first["G_stats_var"]) - 1.0) > 1e-3                     # not the initial scale of 1
