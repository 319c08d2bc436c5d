"""The scripted push expert on the real PyBullet push task, with its Pinocchio model."""

import numpy as np
import pytest

from policies import POLICY_NAMES, make_policy
from policies.push_expert import (
    OBS_CUBE_POSITION,
    OBS_NAMES,
    OBS_SIZE,
    OBS_TARGET,
    OBS_UNITS,
    Phase,
    PushExpert,
)
from sim.envs.arm import TORQUE_LIMITS
from sim.envs.arm_push import ArmPushEnv
from tests.conftest import CONFIGS

CONFIG = CONFIGS / "arm_push.yaml"


@pytest.fixture(scope="module")
def env():
    e = ArmPushEnv(render_mode=None)
    yield e
    e.close()


def test_layout_names_every_channel_once():
    assert len(OBS_NAMES) == len(set(OBS_NAMES)) == len(OBS_UNITS) == OBS_SIZE == 27


def test_make_policy_builds_the_expert(env):
    assert "push_expert" in POLICY_NAMES
    policy = make_policy("push_expert", CONFIG, seed=3)
    assert isinstance(policy, PushExpert) and policy.name == "push_expert"
    obs, _ = env.reset(seed=0)
    policy.reset(seed=0)
    u = policy.act(obs)
    assert u.shape == (7,) and u.dtype == np.float64 and np.all(np.abs(u) <= TORQUE_LIMITS)
    np.testing.assert_array_equal(u, policy.act(obs))  # a function of the observation
    assert policy.phase is Phase.APPROACH


@pytest.mark.parametrize("seed", [0, 2, 3, 4])
def test_expert_pushes_the_cube_to_the_target_safely_and_settles_at_the_goal(env, seed):
    expert = PushExpert(CONFIG)
    obs, info = env.reset(seed=seed)
    expert.reset(seed=seed)
    start = info["cube_distance"]
    phases = set()
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        phases.add(expert.phase)
        if terminated or truncated:
            break
    assert truncated and not terminated and info["unsafe_steps"] == 0
    assert start >= 0.15 and info["cube_distance"] <= 0.02 and info["success"] is True
    assert phases == set(Phase)
    np.testing.assert_allclose(info["state"], expert.design.x_goal, atol=5e-3)  # settled at x*


def test_zero_torque_is_not_a_success(env):
    obs, _ = env.reset(seed=0)
    while True:
        _, _, terminated, truncated, info = env.step(np.zeros(7))
        if terminated or truncated:
            break
    assert info["success"] is False and info["unsafe_steps"] > 0


def _first_observation(env, expert, seed, phase):
    """The first observation of a seeded expert episode at which the expert is in ``phase``."""
    obs, _ = env.reset(seed=seed)
    expert.reset(seed=seed)
    for _ in range(2400):
        u = expert.act(obs)
        if expert.phase is phase:
            return obs
        obs, *_ = env.step(u)
    raise AssertionError(f"no {phase} in episode {seed}")


@pytest.mark.parametrize(
    ("phase", "axis", "span"),
    [
        (Phase.PUSH, "lateral", 0.05),  # out of the push corridor sideways: push -> lift and fly back
        (Phase.DESCEND, "along", 0.06),  # the pre-push point passes under the flying tool: descend
    ],
)
def test_expert_command_is_continuous_across_its_phases(env, phase, axis, span):
    """Sliding the cube and target (the arm's state fixed) through the geometry where the law changes
    its dominant part: the torque changes gradually, no step is a jump across the phase change."""
    expert = PushExpert(CONFIG)
    obs = _first_observation(env, expert, seed=2, phase=phase)
    to_target = obs[OBS_TARGET] - obs[OBS_CUBE_POSITION][:2]
    d = to_target / np.linalg.norm(to_target)
    direction = np.array([-d[1], d[0]]) if axis == "lateral" else d
    torques, phases = [], []
    for s in np.linspace(-span, span, 401):
        moved = obs.copy()
        moved[OBS_CUBE_POSITION][:2] += s * direction  # a view: moves the cube in `moved`
        moved[OBS_TARGET] += s * direction
        torques.append(expert.act(moved))
        phases.append(expert.phase)
    torques = np.array(torques)
    assert len(set(phases)) >= 2  # the sweep crosses a change of phase
    steps = np.linalg.norm(np.diff(torques, axis=0), axis=1)
    spread = np.linalg.norm(np.ptp(torques, axis=0))
    assert spread > 5.0 and steps.max() < 0.05 * spread, (steps.max(), spread)
