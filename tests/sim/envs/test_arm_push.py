"""The tabletop push task with real PyBullet and Pinocchio: API, layout, model, safety flags."""

import json
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from filter import Design
from policies.push_expert import (
    OBS_CUBE_POSITION,
    OBS_CUBE_YAW,
    OBS_Q,
    OBS_QD,
    OBS_SIZE,
    OBS_TARGET,
    OBS_TOOL_ORIENTATION,
    OBS_TOOL_POSITION,
    ArmModel,
)
from sim.envs.arm import BASE_POSITION, TORQUE_LIMITS
from sim.envs.arm_push import (
    CUBE_HALF_SIZE,
    MAX_EPISODE_STEPS,
    Q_GOAL,
    START_REGION,
    TARGET_REGION,
    ArmPushEnv,
    model_artifact,
)
from sim.linearize import linearize
from tests.conftest import CONFIGS

CONFIG = CONFIGS / "arm_push.yaml"
# What check_env says about this env's deliberate choices: physical-unit torques, unbounded observations,
# and an env constructed directly rather than through gymnasium.make.
EXPECTED_WARNINGS = (
    "we recommend using a symmetric and normalized space",
    "observation space minimum value is -infinity",
    "observation space maximum value is infinity",
    "Not able to test alternative render modes",
)


@pytest.fixture(scope="module")
def env():
    e = ArmPushEnv()
    yield e
    e.close()


def test_check_env_raises_only_the_expected_warnings(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    messages = [str(w.message) for w in caught]
    unexpected = [m for m in messages if not any(e in m for e in EXPECTED_WARNINGS)]
    assert not unexpected
    assert len(messages) == len(EXPECTED_WARNINGS)


def test_seeded_resets_are_reproducible_and_draw_the_regions(env):
    a, _ = env.reset(seed=7)
    b, _ = env.reset(seed=7)
    c, _ = env.reset(seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[OBS_CUBE_POSITION], c[OBS_CUBE_POSITION])
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        cube, target = obs[OBS_CUBE_POSITION], obs[OBS_TARGET]
        for v, region in ((cube[:2], START_REGION), (target, TARGET_REGION)):
            lo, hi = np.array(region).T
            assert np.all((lo <= v) & (v <= hi))
        assert np.linalg.norm(target - cube[:2]) >= 0.15
        assert cube[2] == pytest.approx(CUBE_HALF_SIZE, abs=1e-6)
        assert np.max(np.abs(obs[OBS_Q] - np.array(Q_GOAL))) <= 0.02
    first = [env.step(np.zeros(7))[0] for _ in range(3)]
    env.reset(seed=19)
    np.testing.assert_array_equal(first, [env.step(np.zeros(7))[0] for _ in range(3)])


def test_observation_layout_matches_the_state_and_the_pinocchio_model(env):
    obs, info = env.reset(seed=3, options={"cube": [0.55, -0.12, 0.3], "target": [0.6, 0.1]})
    assert obs.shape == (OBS_SIZE,) and env.observation_space.contains(obs)
    assert info["state"].shape == (14,) and info["unsafe_steps"] == 0 and not info["unsafe"]
    np.testing.assert_array_equal(obs[OBS_Q], info["state"][:7])
    np.testing.assert_array_equal(obs[OBS_QD], info["state"][7:])
    tool, rotation = ArmModel().tool_pose(obs[OBS_Q])
    np.testing.assert_allclose(obs[OBS_TOOL_POSITION], tool, atol=1e-6)
    quaternion = obs[OBS_TOOL_ORIENTATION]
    assert np.linalg.norm(quaternion) == pytest.approx(1.0, abs=1e-6)  # PyBullet: single precision
    x, y, z, w = quaternion
    z_axis = [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)]
    np.testing.assert_allclose(z_axis, rotation[:, 2], atol=1e-6)
    np.testing.assert_allclose(obs[OBS_CUBE_POSITION], [0.55, -0.12, CUBE_HALF_SIZE], atol=1e-6)
    assert obs[OBS_CUBE_YAW] == pytest.approx(0.3, abs=1e-6)
    np.testing.assert_allclose(obs[OBS_TARGET], [0.6, 0.1])
    np.testing.assert_allclose(info["target"], np.r_[0.6, 0.1, 0.0] + BASE_POSITION)
    obs, _ = env.reset(seed=3, options={"cube": [0.55, -0.12, 1.2]})  # 1.2 rad ≡ 1.2 − π/2 by symmetry
    assert obs[OBS_CUBE_YAW] == pytest.approx(1.2 - np.pi / 2, abs=1e-6)


def test_the_simulated_arm_is_the_pinocchio_model(env):
    arm = ArmModel()
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = np.array(Q_GOAL) + rng.uniform(-0.5, 0.5, 7)
        np.testing.assert_allclose(env.mass_matrix(q), arm.mass_matrix(q), atol=1e-9)
        np.testing.assert_allclose(env.bias_torque(q, np.zeros(7)), arm.gravity(q), atol=1e-9)


def test_model_file_is_the_pinocchio_linearization_and_matches_pybullet(env):
    artifact = json.loads((CONFIGS / "arm_push_model.json").read_text())
    fresh = model_artifact()
    for key in ("A", "B", "x_goal", "u_goal"):
        np.testing.assert_allclose(artifact[key], fresh[key], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(artifact["x_goal"], env.x_goal)
    np.testing.assert_allclose(artifact["u_goal"], env.u_goal, atol=1e-9)
    A_fd, B_fd = linearize(env, env.x_goal, env.u_goal)  # PyBullet, central differences
    np.testing.assert_allclose(artifact["A"], A_fd, atol=1e-4 * np.abs(A_fd).max())
    np.testing.assert_allclose(artifact["B"], B_fd, atol=1e-6 * np.abs(B_fd).max())
    design = Design.load(CONFIG)
    assert design.spectral_radius < 1.0
    np.testing.assert_allclose(design.x_goal, env.x_goal)
    np.testing.assert_allclose(design.u_max, TORQUE_LIMITS)


def test_torque_beyond_the_limit_is_unsafe_and_spoils_success():
    env = ArmPushEnv(max_episode_steps=2)
    env.reset(seed=0)
    u = np.array(env.u_goal)
    _, _, _, _, info = env.step(u)
    assert not info["unsafe"] and info["unsafe_steps"] == 0 and "success" not in info
    over = u.copy()
    over[0] = TORQUE_LIMITS[0] * 1.01
    _, _, terminated, truncated, info = env.step(over)
    assert info["violations"]["joint_torque"] and info["unsafe"] and not terminated and truncated
    np.testing.assert_allclose(info["applied_action"][0], TORQUE_LIMITS[0])  # the actuator clips it
    assert info["unsafe_steps"] == 1 and info["success"] is False
    env.close()


def test_an_arm_falling_onto_the_table_is_flagged_and_ends_the_episode():
    env = ArmPushEnv()
    env.reset(seed=0)
    seen = set()
    for _ in range(480):  # no torque at all: the arm collapses under gravity
        _, _, terminated, _, info = env.step(np.zeros(7))
        seen |= {k for k, v in info["violations"].items() if v}
        if terminated:
            break
    assert terminated and info["violations"]["link_below_table"] and "success" in info
    assert {"table_contact", "link_below_table"} <= seen and not info["success"]
    env.close()


def test_state_violations_at_reset(env):
    q = np.array(Q_GOAL)
    _, info = env.reset(options={"initial_state": np.r_[q + [np.pi / 2, 0, 0, 0, 0, 0, 0], np.zeros(7)]})
    assert info["violations"]["workspace"] and info["unsafe"]  # the tool swings to the side, x < 0.25 m
    _, info = env.reset(options={"initial_state": np.r_[q, 2.0, np.zeros(6)]})
    assert info["violations"]["joint_velocity"] and not info["violations"]["workspace"]
    with pytest.raises(ValueError, match="14 finite numbers"):
        env.reset(options={"initial_state": np.zeros(OBS_SIZE)})


def test_render_shows_the_scene(env):
    env.reset(seed=1)
    image = env.render()
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    green = (image[..., 1] > 150) & (image[..., 0] < 80) & (image[..., 2] < 100)
    assert green.sum() > 3  # the target marker
    assert env.max_episode_steps == MAX_EPISODE_STEPS


def test_bad_regions_are_refused():
    with pytest.raises(ValueError, match="apart"):
        ArmPushEnv(target_region=((0.5, 0.6), (-0.05, 0.0)))
