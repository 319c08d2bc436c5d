"""The safety filter in the loop of the PyBullet environments."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.error import ResetNeeded

import sim  # noqa: F401
from filter import Decision, SafetyFilter
from sim.stepbench import step_rate
from sim.wrappers import SafetyFilterWrapper
from tests.conftest import CONFIGS


def test_lqr_passes_and_info_carries_the_decision():
    env = SafetyFilterWrapper(
        gymnasium.make("SafetyFilter/CartPole-v0", render_mode=None), CONFIGS / "cartpole.yaml"
    )
    design = env.safety_filter.design
    obs, info = env.reset(seed=0)
    assert info["barrier"] == pytest.approx(design.barrier(obs)) and info["barrier"] > 0
    for _ in range(50):
        u = design.lqr(obs)
        obs, _, terminated, _, info = env.step(u)
        d = info["decision"]
        assert isinstance(d, Decision) and d.mode == "pass"
        np.testing.assert_array_equal(info["policy_action"], u)
        np.testing.assert_array_equal(info["commanded_action"], d.command)
        assert not info["violations"]["outside_safe_set"] and not terminated
    env.close()


def test_filter_keeps_a_bad_cartpole_policy_upright():
    """A policy that pushes +10 N forever drops the pole within 2 s; through the filter it stays up
    for 5 s, with projections or fallbacks instead of passes."""
    policy = np.array([10.0])
    raw = gymnasium.make("SafetyFilter/CartPole-v0", initial_state=[0.0, 0.0, 0.05, 0.0], render_mode=None)
    raw.reset()
    fell = next(k for k in range(480) if raw.step(policy)[2])
    assert fell < 480
    env = SafetyFilterWrapper(raw, CONFIGS / "cartpole.yaml")
    env.reset()
    modes = set()
    for _ in range(5 * 240):
        _, _, terminated, _, info = env.step(policy)
        modes.add(str(info["decision"].mode))
        assert not terminated and not info["violations"]["outside_safe_set"]
    assert modes - {"pass"}
    env.close()


def test_filter_keeps_a_limp_arm_off_the_table():
    """Zero torque makes the arm fall onto the table in 0.3 s; through the filter (projection or LQR
    fallback) it holds for 1 s without any violation."""
    env = SafetyFilterWrapper(gymnasium.make("SafetyFilter/Arm-v0", render_mode=None), CONFIGS / "arm.yaml")
    env.reset(seed=0)
    for _ in range(240):
        _, _, terminated, _, info = env.step(np.zeros(7))
        assert not terminated and not any(info["violations"].values())
    assert info["decision"].mode != "pass"
    env.close()


def test_reset_resets_the_filter():
    f = SafetyFilter.from_config(CONFIGS / "cartpole.yaml")
    env = SafetyFilterWrapper(gymnasium.make("SafetyFilter/CartPole-v0", render_mode=None), f)
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.array([10.0]))
    assert sum(f.counters["mode"].values()) == 20
    env.reset(seed=0)
    assert sum(f.counters["mode"].values()) == 0
    env.close()


def test_mismatched_env_and_filter_are_refused():
    with pytest.raises(ValueError, match="shape"):
        SafetyFilterWrapper(
            gymnasium.make("SafetyFilter/Arm-v0", render_mode=None), CONFIGS / "cartpole.yaml"
        )
    slow = gymnasium.make("SafetyFilter/CartPole-v0", control_dt=0.02, render_mode=None)
    with pytest.raises(ValueError, match="designed for"):
        SafetyFilterWrapper(slow, CONFIGS / "cartpole.yaml")
    env = SafetyFilterWrapper(
        gymnasium.make("SafetyFilter/CartPole-v0", render_mode=None), CONFIGS / "cartpole.yaml"
    )
    with pytest.raises(ResetNeeded):
        env.action(np.zeros(1))


def test_stepbench_measures_both_paths():
    rate, modes = step_rate("cartpole", steps=200, filtered=True, noise=0.5)
    assert rate > 0 and sum(modes.values()) == 200 and set(modes) - {"pass"}
    rate, modes = step_rate("arm", steps=100, filtered=False)
    assert rate > 0 and not modes
