"""The invariance campaign (filter.invariance, ``safety-filter invariance``): it passes on a shipped config
and on random plants, and it fails when the filter's verification is bypassed."""

import json

import numpy as np
import pytest

from filter import Design, SafetyFilter, load_config
from filter.cli import main
from filter.invariance import box_sample, campaign, command
from tests.conftest import CONFIGS

TIGHT = CONFIGS / "cartpole_tight.yaml"


def test_the_cli_runs_a_tiny_campaign_without_a_violation(capsys):
    argv = ["invariance", str(TIGHT), "--starts", "4", "--steps", "40", "--random-plants", "1"]
    assert main([*argv, "--plant-starts", "2", "--seed", "1", "--json"]) == 0
    config, plants = json.loads(capsys.readouterr().out)
    assert config["source"] == str(TIGHT) and config["starts"] == 4 and config["decisions"] == 4 * 41
    assert plants["plants"] == 1 and plants["starts"] == 2
    assert config["modes"]["project"] >= 40  # the edge start: weighed by the predictive filter, not refused
    for r in (config, plants):
        assert r["passed"] and r["violations"] == r["lost"] == r["non_finite"] == 0
        assert r["worst_margin"] >= 0


def test_a_filter_whose_verification_is_bypassed_fails_the_campaign(monkeypatch):
    """Every plan 'verifies': the policy's command passes outside S; the adversary drives the model out."""
    f = SafetyFilter(load_config(TIGHT))
    monkeypatch.setattr(f.predictive, "verify", lambda *args, **kwargs: (True, 1.0))
    r = campaign(f, 4, 100, seed=0)
    assert r.starts == 4 and r.violations > 0 and r.worst_margin < 0 and not r.passed


def test_the_time_limit_stops_the_starts():
    r = campaign(SafetyFilter(load_config(TIGHT)), 5, 10, time_limit=0.0)
    assert r.starts == 0 and r.requested == 5 and not r.passed


def test_box_sample_stays_in_the_box_and_the_limits():
    d = Design.load(CONFIGS / "arm.yaml")
    half = np.r_[np.full(7, 0.3), np.full(7, 1.0)]
    rng = np.random.default_rng(0)
    x = np.array([box_sample(d, rng, half) for _ in range(200)])
    assert np.all(np.abs(x - d.x_goal) <= half) and np.all((x >= d.x_min) & (x <= d.x_max))


def test_the_edge_command_is_the_steepest_growth_of_v_within_the_deviation_threshold():
    d, rng = Design.load(TIGHT), np.random.default_rng(2)
    tau = load_config(TIGHT).fallback.threshold
    for _ in range(20):
        x = box_sample(d, rng)
        u_lqr, u = d.lqr(x), command(d, x, "edge", rng, tau)
        dev = u - u_lqr
        assert np.sqrt(dev @ d.W @ dev) == pytest.approx(0.99 * tau)
        assert d.value(d.step(x, u)) > d.value(d.step(x, u_lqr))


def test_a_bad_config_or_box_exits_2(tmp_path, capsys):
    assert main(["invariance", str(tmp_path / "missing.yaml")]) == 2
    assert main(["invariance", str(TIGHT), "--box", "1,2"]) == 2
    err = capsys.readouterr().err
    assert "cannot read config" in err and "--box needs 4 half-widths" in err
