"""The PyBullet environments: API, determinism, plant facts, LQR recovery through the env."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env

import sim
from filter import SafetyFilter
from sim.envs import ArmEnv, CartPoleEnv
from sim.envs.arm import Q_GOAL, TORQUE_LIMITS, VELOCITY_LIMITS
from sim.perturbations import ActionLatency, MassMismatch, ObservationNoise, Push
from tests.conftest import CONFIGS

DT = 1.0 / 240.0


@pytest.fixture(scope="module")
def cartpole_design():
    return SafetyFilter.from_config(CONFIGS / "cartpole.yaml").design


@pytest.fixture(scope="module")
def arm_design():
    return SafetyFilter.from_config(CONFIGS / "arm.yaml").design


def rollout(env, policy, steps, seed=0, **reset_kwargs):
    """Observations (steps+1, n), infos and the termination flag of a run of ``policy(obs)``."""
    obs, info = env.reset(seed=seed, **reset_kwargs)
    observations, infos = [obs], [info]
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        observations.append(obs)
        infos.append(info)
        if terminated or truncated:
            return np.array(observations), infos, terminated
    return np.array(observations), infos, False


EXPECTED_CHECK_ENV_WARNINGS = (
    # the action space is in physical units (N, N·m), not normalised to [-1, 1]
    "For Box action spaces, we recommend using a symmetric and normalized space",
    # the state (joint positions and velocities) has no finite bounds
    "A Box observation space minimum value is -infinity",
    "A Box observation space maximum value is infinity",
)


@pytest.mark.parametrize("env_id", sorted(sim.ENV_IDS))
def test_check_env_passes(env_id):
    """Gymnasium's checker passes; its only warnings are the three this design accepts, each asserted."""
    env = gymnasium.make(f"sim:{env_id}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    env.close()
    messages = [str(w.message) for w in caught]
    for expected in EXPECTED_CHECK_ENV_WARNINGS:
        assert any(expected in m for m in messages), (expected, messages)
    unexpected = [m for m in messages if not any(e in m for e in EXPECTED_CHECK_ENV_WARNINGS)]
    assert not unexpected, unexpected
    assert all(w.category is UserWarning for w in caught)


def test_spaces_and_units():
    cp = gymnasium.make("SafetyFilter/CartPole-v0")
    assert cp.observation_space.shape == (4,)
    np.testing.assert_array_equal(cp.action_space.high, [10.0])
    assert cp.unwrapped.state_units == ("m", "m/s", "rad", "rad/s")
    arm = gymnasium.make("SafetyFilter/Arm-v0")
    assert arm.observation_space.shape == (14,)
    np.testing.assert_array_equal(arm.action_space.high, TORQUE_LIMITS)
    obs, info = arm.reset(seed=3)
    np.testing.assert_array_equal(obs, info["state"])
    assert np.max(np.abs(obs[:7] - np.array(Q_GOAL))) <= 0.01 and np.all(obs[7:] == 0.0)
    assert info["cube_position"].shape == (3,) and info["cube_orientation"].shape == (4,)
    cp.close()
    arm.close()


@pytest.mark.parametrize("env_cls", [CartPoleEnv, ArmEnv])
def test_same_seed_same_trajectory(env_cls):
    """Seeded initial state and seeded perturbations: identical runs, and a new seed changes them."""
    env = env_cls(
        render_mode=None,
        perturbations=[
            Push(magnitude=5.0, duration=0.05, interval=(0.1, 0.2), direction="xy"),
            ObservationNoise(sigma=0.001),
            ActionLatency(steps=1),
            MassMismatch(scale=(0.9, 1.1)),
        ],
    )
    u = env.u_goal

    def policy(obs):
        return u

    a, ia, _ = rollout(env, policy, 120, seed=7)
    b, ib, _ = rollout(env, policy, 120, seed=7)
    c, _, _ = rollout(env, policy, 120, seed=8)
    np.testing.assert_array_equal(a, b)
    assert [i["perturbations"] for i in ia] == [i["perturbations"] for i in ib]
    assert not np.array_equal(a, c)
    assert sum(r["perturbations"][0]["force"] != [0.0, 0.0, 0.0] for r in ia[1:]) > 0
    env.close()


def test_cartpole_link_damping_removed():
    """A cart moving at 1 m/s with the pole upright coasts without loss (0.04 link damping would
    leave 0.925 m/s after 1 s)."""
    env = CartPoleEnv(render_mode=None, initial_state=[0.0, 1.0, 0.0, 0.0])
    x, _, terminated = rollout(env, lambda obs: np.zeros(1), 240)
    assert not terminated
    assert abs(x[-1, 1] - 1.0) < 1e-12 and abs(x[-1, 0] - 1.0) < 1e-9 and np.all(x[:, 2] == 0.0)
    env.close()


def test_arm_joint_damping_removed_and_gravity_compensated():
    """With u = g(q*) the arm holds q*; a 0.01 rad/s velocity on joint 7 persists instead of growing
    (the URDF's explicit 0.5 damping is unstable at 240 Hz on that joint)."""
    env = ArmEnv(render_mode=None)
    x0 = env.x_goal.copy()
    x, _, _ = rollout(env, lambda obs: env.u_goal, 480, options={"initial_state": x0})
    assert np.max(np.abs(x - x0)) < 1e-12
    x0[13] = 0.01
    x, _, _ = rollout(env, lambda obs: env.u_goal, 240, options={"initial_state": x0})
    assert np.max(np.abs(x[:, 13])) < 0.0101
    np.testing.assert_allclose(env.u_goal[[1, 3]], [-36.121, 14.143], atol=1e-3)
    env.close()


def test_physics_substeps_equal_repeated_steps():
    """One control step of 4 physics substeps is exactly four single-substep steps of the same force."""
    x0 = [0.1, -0.2, 0.05, 0.3]
    fine = CartPoleEnv(render_mode=None, initial_state=x0)
    coarse = CartPoleEnv(render_mode=None, initial_state=x0, control_dt=4 * DT, physics_substeps=4)
    assert coarse.physics_dt == DT
    forces = [np.array([f]) for f in (3.0, -2.0, 5.0)]
    fine.reset()
    coarse.reset()
    for f in forces:
        for _ in range(4):
            xf = fine.step(f)[0]
        xc, _, _, _, info = coarse.step(f)
        np.testing.assert_array_equal(xf, xc)
    assert info["time"] == pytest.approx(3 * 4 * DT)
    fine.close()
    coarse.close()


def test_cartpole_terminations_and_truncation():
    env = CartPoleEnv(render_mode=None, initial_state=[0.0, 0.0, 0.7, 0.0])
    _, infos, terminated = rollout(env, lambda obs: np.zeros(1), 240)
    assert terminated and infos[-1]["violations"] == {"track": False, "pole_fell": True}
    env = CartPoleEnv(render_mode=None, initial_state=[2.35, 1.0, 0.0, 0.0])
    _, infos, terminated = rollout(env, lambda obs: np.zeros(1), 240)
    assert (
        terminated
        and infos[-1]["violations"]["track"]
        and infos[-1]["time"] == pytest.approx(0.05 + DT, abs=DT)
    )
    env = CartPoleEnv(render_mode=None, initial_state=[0.0, 0.0, 0.0, 0.0], max_episode_steps=10)
    env.reset()
    assert [env.step(np.zeros(1))[3] for _ in range(10)] == [False] * 9 + [True]
    env.close()
    assert gymnasium.make("SafetyFilter/CartPole-v0").spec.max_episode_steps == 2400
    assert gymnasium.make("SafetyFilter/Arm-v0").spec.max_episode_steps == 1200
    env = gymnasium.make("SafetyFilter/CartPole-v0", max_episode_steps=5, initial_state=[0.0] * 4)
    env.reset()
    assert [env.step(np.zeros(1))[3] for _ in range(5)] == [False] * 4 + [True]
    env.close()


def test_unknown_termination_is_refused():
    env = CartPoleEnv(render_mode=None, terminate_on=("track", "pole_broke"))
    with pytest.raises(ValueError, match="pole_broke"):
        env.reset()
    env.close()


def test_arm_violations():
    """Zero torque: the arm falls onto the table (terminates with table_contact); a fast joint is a
    joint_velocity violation that does not terminate; joint position limits are checked."""
    env = ArmEnv(render_mode=None, initial_state=np.r_[Q_GOAL, np.zeros(7)])
    _, infos, terminated = rollout(env, lambda obs: np.zeros(7), 480)
    assert terminated and infos[-1]["violations"]["table_contact"] and 0.2 < infos[-1]["time"] < 0.5
    x0 = np.r_[Q_GOAL, np.zeros(7)]
    x0[7] = 1.6
    obs, info = env.reset(options={"initial_state": x0})
    _, _, terminated, _, info = env.step(env.u_goal)
    assert info["violations"] == {"joint_position": False, "joint_velocity": True, "table_contact": False}
    assert not terminated and info["velocity_ratio"] > 1.0
    x0 = np.r_[Q_GOAL, np.zeros(7)]
    x0[1], x0[8] = 2.09, 1.0
    env.reset(options={"initial_state": x0})
    _, _, terminated, _, info = env.step(env.u_goal)
    assert terminated and info["violations"]["joint_position"] and info["position_margin"] < 0
    assert VELOCITY_LIMITS[0] == 1.48
    env.close()


def test_arm_goal_clear_of_table():
    env = ArmEnv(render_mode=None)
    env.reset(options={"initial_state": env.x_goal})
    for link in range(7):
        points = p.getClosestPoints(env.body, env.table, 1.0, linkIndexA=link, physicsClientId=env.client_id)
        assert min(pt[8] for pt in points) > 0.14
    env.close()


def test_invalid_action_gives_zero_force():
    env = CartPoleEnv(render_mode=None, initial_state=[0.0, 0.0, 0.0, 0.0])
    env.reset()
    obs, _, _, _, info = env.step(np.array([np.nan]))
    assert info["invalid_action"] and info["applied_action"][0] == 0.0 and np.all(obs == 0.0)
    env.close()


@pytest.mark.parametrize("env_id", sorted(sim.ENV_IDS))
def test_render_rgb_array(env_id):
    env = gymnasium.make(env_id, render_size=(160, 120))
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (120, 160, 3) and first.dtype == np.uint8 and first.std() > 5
    for _ in range(60):
        env.step(np.zeros(env.action_space.shape))
    assert np.any(env.render() != first)
    env.close()


def test_cartpole_lqr_recovers_from_tilt(cartpole_design):
    """Saturated LQR of configs/cartpole.yaml, from 0.2 rad at rest: settled (|θ| < 0.01 rad and
    |x| < 0.05 m from then on) within 4 s, with |F| ≤ 10 N."""
    env = gymnasium.make("SafetyFilter/CartPole-v0", initial_state=[0.0, 0.0, 0.2, 0.0], render_mode=None)
    x, infos, terminated = rollout(env, cartpole_design.lqr, 6 * 240)
    assert not terminated
    unsettled = np.flatnonzero((np.abs(x[:, 2]) >= 0.01) | (np.abs(x[:, 0]) >= 0.05))
    settle_time = (unsettled[-1] + 1) * DT
    assert settle_time < 4.0
    assert max(abs(i["applied_action"][0]) for i in infos[1:]) <= 10.0
    env.close()


def test_arm_lqr_holds_and_recovers_from_push(arm_design):
    """Saturated LQR of configs/arm.yaml holds q*; after a 50 N, 0.1 s push on the last link
    (horizontal, at t = 0.5 s) it is back within 1e-3 rad of q* in under 1 s."""
    push = Push(magnitude=50.0, duration=0.1, times=[0.5], direction=(1.0, 0.0, 0.0), link=6)
    env = gymnasium.make(
        "SafetyFilter/Arm-v0", initial_state=arm_design.x_goal, perturbations=[push], render_mode=None
    )
    x, infos, terminated = rollout(env, arm_design.lqr, 2 * 240)
    assert not terminated
    err = np.linalg.norm(x[:, :7] - arm_design.x_goal[:7], axis=1)
    t = np.arange(len(x)) * DT
    forces = np.array([i["perturbations"][0]["force"] for i in infos[1:]])
    pushed = np.flatnonzero(forces[:, 0] == 50.0)
    assert len(pushed) == 24 and pushed[0] == 120  # steps 120..143: t = 0.5 s .. 0.6 s
    assert err[t <= 0.5].max() < 1e-12
    assert err.max() > 0.05  # the push does move the arm
    late = np.flatnonzero(err >= 1e-3)
    assert t[late[-1] + 1] - 0.5 < 1.0
    env.close()
