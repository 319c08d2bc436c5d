"""Per-episode metrics on a tiny synthetic trace, every expected number worked out by hand here (not by
calling the code under test), and the settling time."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from sim.bench.metrics import EPSILON, METRICS, episode_metrics, settling_time

# A 1-state, 1-input plant: x* = 0, u* = 0, P = 1, c = 1 (h = 1 − x²), Q = 2, R = 0.5, dt = 0.5 s,
# state box [-1, 1].
DESIGN = SimpleNamespace(
    state_names=("x",),
    input_names=("u",),
    dt=0.5,
    x_goal=np.array([0.0]),
    u_goal=np.array([0.0]),
    Q=np.array([[2.0]]),
    R=np.array([[0.5]]),
    x_min=np.array([-1.0]),
    x_max=np.array([1.0]),
)


def trace(**over):
    """Four steps: pass, project, fallback (deviation), fallback (outside_set)."""
    t = {
        "t": np.array([0.0, 0.5, 1.0, 1.5]),
        "x_x": np.array([0.1, 0.2, 0.4, 0.3]),
        "x_next_x": np.array([0.2, 0.4, 0.3, 0.02]),
        "u_pi_u": np.array([1.0, 2.0, np.nan, 1.0]),
        "u_cmd_u": np.array([1.0, 1.5, 0.0, -1.0]),
        "u_applied_u": np.array([1.0, 1.5, 0.0, -1.0]),
        "mode": np.array(["pass", "project", "fallback", "fallback"]),
        "reason": np.array(["none", "barrier", "bad_command", "outside_set"]),
        "h": np.array([0.99, 0.96, 0.84, -0.5]),
        "h_raw_next": np.array([0.5, -0.2, np.nan, -0.1]),
        "h_true": np.array([0.99, 0.96, 0.84, 0.91]),
        "latency_us": np.array([10.0, 20.0, 30.0, 5000.0]),
        "viol_track": np.array([False, False, True, False]),
        "viol_outside_safe_set": np.array([False, False, False, False]),
        "certified": np.array([True, True, False, False]),
    }
    t.update(over)
    return t


def metrics(tr, **kw):
    args = dict(
        design=DESIGN,
        violations=("track",),
        requested_steps=4,
        settle_tolerance=0.05,
        budget_us=4000.0,
        perturbation="push+latency",
    )
    return episode_metrics(tr, **(args | kw))


def test_rates_counts_and_costs_by_hand():
    m = metrics(trace())
    assert METRICS.keys() <= m.keys() | {"failure_labels"}
    assert m["steps"] == 4
    assert m["intervention_rate"] == 0.75  # 3 of 4 not pass
    assert m["projection_rate"] == 0.25
    assert m["fallback_rate"] == 0.5
    assert m["fallback_by_reason"] == {"bad_command": 0.25, "outside_set": 0.25}
    assert m["certified_rate"] == 0.5
    # ‖u_cmd − u_π‖ on the finite-u_π steps 0, 1, 3: 0, 0.5, 2 → two above ε, over all 4 steps
    assert m["correction_rate"] == 0.5 and EPSILON < 0.5
    assert m["correction_mean"] == pytest.approx(2.5 / 3) and m["correction_max"] == 2.0
    # raw h(x⁺) < 0 on steps 1 and 3 (nan is not unsafe); in S (h ≥ 0) only step 1
    assert m["unsafe_raw_rate"] == 0.5
    assert m["safety_critical_steps"] == 1 and m["safety_critical_rate"] == 0.25
    assert m["violation"] is True and m["violations"] == {"track": 1}
    assert m["left_safe_set"] is False and m["left_safe_set_steps"] == 0
    # cost: Σ (2 x² + 0.5 u²)·dt = (2·(0.01+0.04+0.16+0.09) + 0.5·(1+2.25+0+1))·0.5 = (0.6 + 2.125)·0.5
    assert m["cost"] == pytest.approx(1.3625)
    # total variation of the applied command: |1.5−1| + |0−1.5| + |−1−0| = 3, over 4 · 0.5 s = 2 s
    assert m["tv_applied"] == pytest.approx(3.0) and m["tv_applied_rate"] == pytest.approx(1.5)
    # raw: |2−1| + nan + nan → only the finite difference, 1, over 2 s
    assert m["tv_raw_rate"] == pytest.approx(0.5)
    # latencies 10, 20, 30, 5000: median 25, one above the 4000 µs budget, max 5000;
    # p99 by linear interpolation at rank 0.99·3 = 2.97: 30 + 0.97·(5000 − 30)
    assert m["latency_p50_us"] == 25.0 and m["latency_misses"] == 1 and m["latency_max_us"] == 5000.0
    assert m["latency_p99_us"] == pytest.approx(30 + 0.97 * 4970)
    assert m["min_h"] == 0.84
    # a violation: failed; push → state, latency → control, a safety-critical step → planning,
    # a non-finite raw command → control
    assert m["success"] is False
    assert m["failure_labels"] == ["state", "planning", "control"]


def test_success_needs_full_length_inside_the_box_and_settled():
    calm = trace(
        viol_track=np.zeros(4, bool),
        h_raw_next=np.array([0.5, 0.4, 0.3, 0.2]),
        u_pi_u=np.array([1.0, 1.5, 0.0, -1.0]),
    )
    m = metrics(calm, perturbation="none")
    assert m["success"] is True and m["failure_labels"] == []  # final |x| = 0.02 ≤ 0.05
    assert metrics(calm, requested_steps=5)["success"] is False  # ended early
    assert metrics(calm, settle_tolerance=0.01)["success"] is False  # 0.02 > 0.01
    outside = dict(calm, x_x=np.array([0.1, 1.2, 0.4, 0.3]))  # left the [-1, 1] box
    assert metrics(outside)["success"] is False
    m = metrics(calm, error="RuntimeError: boom", perturbation="obs_noise")
    assert m["success"] is False and m["failure_labels"] == ["perception", "evaluation"]


def test_settling_time():
    t = np.arange(6.0)
    assert settling_time(t, np.array([1.0, 0.5, 0.0, 0.2, 0.0, 0.0]), 0.1) == 4.0
    assert settling_time(t, np.zeros(6), 0.1) == 0.0
    assert settling_time(t, np.r_[np.zeros(5), 1.0], 0.1) == math.inf
