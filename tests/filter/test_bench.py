"""The step benchmark runs, and its fresh-setup baseline reaches the same decisions; by horizon, the report
lists the modes that occurred, with the fresh-setup baseline."""

import json
import re

import numpy as np
import pytest

from filter.bench import LABELS, OUTSIDE, certified_starts
from filter.cli import main as cli_main
from filter.config import load_config
from filter.design import Design
from filter.predictive import PredictiveFilter
from tests.conftest import CONFIGS


def test_bench_step_reports_modes_and_identical_baseline(capsys):
    assert cli_main(["bench-step", str(CONFIGS / "cartpole.yaml"), "--steps", "3000"]) == 0
    out = capsys.readouterr().out
    shares = dict(re.findall(r"(pass|project|fallback) (\d+\.\d)%", out))
    assert float(shares["pass"]) > 5 and float(shares["project"]) > 5, out
    agree = float(re.search(r"modes agree on (\d+\.\d+)%", out).group(1))
    diff = float(re.search(r"max \|command difference\| (\S+)", out).group(1))
    assert agree == 100.0 and diff < 1e-4, out
    assert "fresh setup" in out and "faster" in out


def test_bench_step_by_horizon_reports_every_mode_it_lists(capsys):
    args = ["bench-step", str(CONFIGS / "cartpole.yaml"), "--horizons", "0,10", "--hold", "10"]
    args += ["--episodes", "3", "--episode-steps", "150", "--baseline-steps", "40", "--json"]
    assert cli_main(args) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["plant"] == "cartpole" and r["hold"] == 10 and r["steps"] == 450
    assert set(r["horizons"]) == {"0", "10"}
    for N, h in r["horizons"].items():
        modes = h["modes"]
        assert set(modes) <= {*LABELS, OUTSIDE} and modes, N
        assert sum(row["steps"] for name, row in modes.items() if name != OUTSIDE) == r["steps"]
        outside_rows = [row["steps"] for name, row in modes.items() if name in LABELS and "in S" not in name]
        assert modes[OUTSIDE]["steps"] == sum(outside_rows) > 0, N
        for name, row in modes.items():  # every mode listed occurred, and was timed
            assert row["steps"] > 0 and 0 < row["p50_us"] <= row["p99_us"] <= row["max_us"], (N, name)
            assert 0 < row["cpu_p99_us"] < 10 * row["max_us"] + 1e3, (N, name)  # CPU time of the call
            if "fresh_steps" in row:
                assert row["fresh_steps"] > 0 and row["ratio_p50"] > 0
        assert any("fresh_steps" in row for row in modes.values())
        assert 0.0 <= h["agree"] <= 1.0
    # the starts are certified box samples, most outside S: the one-step filter falls back there, the
    # predictive filter decides there with a verified plan
    assert "fallback, outside S" in r["horizons"]["0"]["modes"]
    outside = {"pass, outside S", "project, outside S", "backup_plan"}
    assert outside & set(r["horizons"]["10"]["modes"])
    assert r["horizons"]["10"]["span_s"] == pytest.approx(91 * 0.004166666666666667)


def test_certified_starts_are_certified_box_samples():
    cfg = load_config(CONFIGS / "cartpole.yaml")
    starts = certified_starts(cfg, 5, 10, np.random.default_rng(0))
    d = Design.from_config(cfg)
    engine = PredictiveFilter(d, 25, 10)
    assert starts.shape == (5, 4)
    assert np.all(np.abs(starts[:, [0, 2]]) <= [2.4, 0.8]) and np.all(np.abs(starts[:, [1, 3]]) <= 2.0)
    for x in starts:
        engine.reset()
        assert engine.find_plan(x - d.x_goal, np.zeros(1))
    assert any(d.barrier(x) < 0 for x in starts)  # the loop does visit states outside S


def test_certified_starts_lie_in_the_given_box():
    cfg = load_config(CONFIGS / "cartpole.yaml")
    half = np.array([0.5, 0.5, 0.3, 0.5])
    starts = certified_starts(cfg, 5, 10, np.random.default_rng(0), box=half)
    assert starts.shape == (5, 4) and np.all(np.abs(starts) <= half)
    with pytest.raises(ValueError, match="half-widths"):
        certified_starts(cfg, 1, 10, np.random.default_rng(0), box=[1.0, 2.0])
