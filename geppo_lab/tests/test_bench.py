"""bench.py: the quick benchmark reports every ratio."""
import json
import os
import subprocess
import sys

import numpy as np

from geppo_lab.tests.helpers import HERE, tool, repo_env


def test_bench_quick_reports_every_ratio(tmp_path):
    subprocess.run([*tool("bench"), "--self-check"], env=repo_env(), check=True, capture_output=True)
    bad = subprocess.run([*tool("bench"), "--repeats", "2"], env=repo_env(), capture_output=True, text=True)
    assert bad.returncode == 2 and "--repeats must be odd" in bad.stderr
    out = subprocess.run([*tool("bench"), "--quick", "--json", str(tmp_path / "b.json")],
                         cwd=tmp_path, env=repo_env(), check=True, capture_output=True, text=True).stdout
    for line in ("GePPO / env alone", "PPO / env alone", "GePPO, 1M steps", "PPO, 1M steps", "peak memory",
                 "V-trace, T = 4,096", "minibatch step, float32", "wide minibatch step, float32: policy 17-400-300-6",
                 "step / matmul", "the rest, us on 128, 64 rows: Adam"):
        assert line in out
    R = json.load(open(tmp_path / "b.json"))
    wide, pi, v = R["wide"]["128"], (17 * 400, 400 * 300, 300 * 6), (17 * 64, 64 * 64, 64 * 1)
    # 2 m k n per product: forward and weight gradient of every layer, input gradient of all but the first
    assert wide["flops"] == 2 * 128 * (2 * sum(pi) + sum(pi[1:]) + 2 * sum(v) + sum(v[1:]))
    assert 0 < wide["ratio"] == wide["matmul_us"] / wide["step_us"] and wide["gflops_step"] > 0
    assert R["vtrace"]["max_diff"] < 1e-10 and len(R["env"]["env_sps_runs"]) == 3     # before, between, after
    assert R["geppo"]["sps"] > 0 and R["env"]["env_sps"] > 0 and R["geppo"]["split"]["t_update"] > 0
    assert R["nets"]["losses_8_us"] > 0 and R["nets"]["losses_128_us"] > 0 and R["nets"]["n_params"] > 0
    lim = R["env"]["env_sps_runs"]              # each run against the mean of the limits beside it
    assert R["geppo"]["ratio"] == R["geppo"]["sps"] / np.mean(lim[:2]) and R["ppo"]["ratio_runs"] == [
        R["ppo"]["sps"] / np.mean(lim[1:])]
