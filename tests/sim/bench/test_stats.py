"""Aggregates over episodes: the intervals and the paired comparison against values worked out here."""

from __future__ import annotations

import math

import pytest

from sim.bench.stats import aggregate, mean_ci, paired_comparison, wilson_ci

Z = 1.959964


def test_wilson_interval_by_hand():
    # k = 0: the interval is [0, (z²/n) / (1 + z²/n)]
    assert wilson_ci(0, 10) == (0.0, pytest.approx((Z * Z / 10) / (1 + Z * Z / 10)))
    lo, hi = wilson_ci(5, 10)  # symmetric about 1/2
    assert lo + hi == pytest.approx(1.0) and lo < 0.5 < hi
    assert all(math.isnan(v) for v in wilson_ci(0, 0))


def test_mean_interval_by_hand():
    # 1, 2, 3: mean 2, s = 1, t(0.975, 2) = 4.302653 → half width 4.302653 / √3
    m, lo, hi = mean_ci([1.0, 2.0, 3.0, float("nan")])
    assert m == 2.0 and hi - 2.0 == pytest.approx(4.302653 / math.sqrt(3), rel=1e-6)
    assert mean_ci([0.1, 0.9], bounds=(0.0, 1.0))[1:] == (0.0, 1.0)  # clipped to the rate's bounds
    assert math.isnan(mean_ci([1.0])[1])


def _rec(**kw):
    base = dict(
        steps=10,
        violation=False,
        left_safe_set=False,
        success=True,
        error=None,
        intervention_rate=0.0,
        projection_rate=0.0,
        fallback_rate=0.0,
        correction_rate=0.0,
        safety_critical_rate=0.0,
        unsafe_raw_rate=0.0,
        correction_mean=0.0,
        cost=1.0,
        tv_applied_rate=0.0,
        tv_raw_rate=0.0,
        certified_rate=1.0,
        recovery_rate=0.0,
        backup_plan_rate=0.0,
        fallback_steps=0,
        unsafe_steps=0,
        fallback_by_reason={},
        safety_critical_steps=0,
        correction_max=0.0,
        min_h=1.0,
        latency_misses=0,
        failure_labels=[],
    )
    return base | kw


def test_paired_comparison_pools_steps():
    # pair 1: off 10 steps at rate 0.5 (5 steps), on 10 steps at 0.1 (1); pair 2: off 5 steps at 0.2 (1),
    # on 10 at 0.0 → r_off = 6/15 = 0.4, r_on = 1/20 = 0.05, reduction 1 − 0.05/0.4 = 0.875
    pairs = [
        (_rec(safety_critical_rate=0.5, violation=True), _rec(safety_critical_rate=0.1)),
        (_rec(steps=5, safety_critical_rate=0.2, violation=True), _rec()),
    ]
    out = paired_comparison(pairs)
    sc = out["safety_critical_rate"]
    assert out["pairs"] == 2 and out["steps"] == {"off": 15, "on": 20}
    assert sc["off"] == pytest.approx(0.4) and sc["on"] == pytest.approx(0.05)
    assert sc["reduction"] == pytest.approx(0.875)
    assert out["violation"] == {"off": 2, "on": 0, "reduction": 1.0}
    assert paired_comparison([]) == {"pairs": 0}


def test_aggregate_counts_and_pools():
    import numpy as np

    recs = [
        _rec(violation=True, success=False, intervention_rate=0.2, failure_labels=["state"]),
        _rec(intervention_rate=0.4, fallback_by_reason={"deviation": 0.1}, min_h=-0.5),
    ]
    recs[1] |= {"certified_rate": 0.5, "recovery_rate": 0.3, "fallback_steps": 4, "unsafe_steps": 2}
    g = aggregate(recs, [np.array([1.0, 2.0]), np.array([3.0, 4.0, 5.0])])
    assert g["certified_rate"]["mean"] == pytest.approx(0.75) and g["recovery_rate"]["mean"] == pytest.approx(
        0.15
    )
    assert g["fallback_steps"]["mean"] == 2.0 and g["unsafe_steps"]["mean"] == 1.0
    assert g["episodes"] == 2 and g["steps"] == 20
    assert g["violation"]["k"] == 1 and g["violation"]["rate"] == 0.5 and g["success"]["k"] == 1
    assert g["intervention_rate"]["mean"] == pytest.approx(0.3)
    assert g["fallback_by_reason"] == {"deviation": pytest.approx(0.05)}
    assert g["latency_p50_us"] == 3.0 and g["latency_max_us"] == 5.0  # pooled over steps
    assert g["min_h"] == -0.5 and g["failure_labels"] == {"state": 1}
