"""The push task's processor steps: task features (preprocessor) and gravity compensation (postprocessor),
checked against hand-computed geometry and the arm's Pinocchio model, in real LeRobot pipelines; DAgger's
rollouts (the learner drives, the expert labels) and aggregation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from lerobot.processor import PolicyProcessorPipeline, ProcessorStepRegistry
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

from policies.demos import PLANTS, DemoSpec, collect_demos, load_frames
from policies.lerobot import action_observation_to_transition
from policies.push_expert import (
    OBS_CUBE_POSITION,
    OBS_CUBE_YAW,
    OBS_Q,
    OBS_QD,
    OBS_SIZE,
    OBS_TARGET,
    OBS_TOOL_POSITION,
    ArmModel,
    PushExpert,
)
from policies.push_features import (
    DISTANCE_SCALE,
    GRAVITY_STEP,
    TASK_FEATURE_NAMES,
    TASK_FEATURE_UNITS,
    GravityCompensationStep,
    PushTaskFeaturesStep,
    base_torques,
    task_features,
)
from policies.train import DAGGER_SEED, aggregate, dagger_spec
from tests.conftest import CONFIGS

CONFIG = CONFIGS / "arm_push.yaml"


def _observation(tool, cube, yaw, target, q=None) -> np.ndarray:
    obs = np.zeros(OBS_SIZE)
    obs[OBS_TOOL_POSITION], obs[OBS_CUBE_POSITION] = tool, cube
    obs[OBS_CUBE_YAW], obs[OBS_TARGET] = yaw, target
    if q is not None:
        obs[OBS_Q] = q
    return obs


def test_task_features_are_the_push_line_geometry():
    # Cube at (0.5, −0.1), target 0.2 m in +y: d = (0, 1), left n = (−1, 0). Tool 0.1 m behind, 1 cm right.
    obs = _observation((0.51, -0.2, 0.05), (0.5, -0.1, 0.025), 0.1, (0.5, 0.1))
    f = dict(zip(TASK_FEATURE_NAMES, task_features(torch.as_tensor(obs)).numpy(), strict=True))
    assert len(TASK_FEATURE_NAMES) == len(TASK_FEATURE_UNITS)
    expected = {
        "tool_minus_cube_x": 0.01,
        "tool_minus_cube_y": -0.1,
        "tool_z": 0.05,
        "target_minus_cube_x": 0.0,
        "target_minus_cube_y": 0.2,
        "cube_to_target": 0.2,
        "log_cube_to_target": math.log(1 + 0.2 / DISTANCE_SCALE),
        "push_direction_x": 0.0,
        "push_direction_y": 1.0,
        "tool_along_push": -0.1,
        "tool_left_of_push": -0.01,
        "cube_face_turn": math.pi / 2 - 0.1 - math.pi / 2,  # heading π/2 minus yaw, wrapped by 90°
    }
    assert set(expected) == set(TASK_FEATURE_NAMES)
    for name, value in expected.items():
        assert f[name] == pytest.approx(value, abs=1e-12), name


def test_features_step_fills_the_env_state_for_any_batch_shape():
    rng = np.random.default_rng(0)
    obs = torch.as_tensor(rng.uniform(-0.5, 0.5, (4, 2, OBS_SIZE)), dtype=torch.float32)
    out = PushTaskFeaturesStep().observation({OBS_STATE: obs, OBS_ENV_STATE: obs})
    assert out[OBS_STATE] is obs  # the raw observation stays
    assert out[OBS_ENV_STATE].shape == (4, 2, len(TASK_FEATURE_NAMES))
    torch.testing.assert_close(out[OBS_ENV_STATE][3, 1], task_features(obs[3, 1]))


def test_gravity_step_adds_g_of_the_observed_joint_angles():
    arm = ArmModel()
    post = PolicyProcessorPipeline(
        steps=[GravityCompensationStep(arm)],
        name="policy_postprocessor",
        to_transition=action_observation_to_transition,
        to_output=lambda t: t["action"],
    )
    q = np.array([0.1, 0.9, -0.2, -1.5, 0.3, 0.6, -0.1])
    obs = {OBS_STATE: torch.as_tensor(_observation((0.5, 0, 0.1), (0.5, -0.1, 0.025), 0, (0.5, 0.1), q))}
    residual = torch.tensor([[1.0, -2.0, 0.5, 0.0, 0.1, -0.1, 0.01]])
    tau = post((residual, obs))
    assert tau.shape == (1, 7) and tau.dtype == torch.float32
    g = arm.gravity(q)
    assert np.abs(g).max() > 10.0  # the arm's gravity load is not negligible
    np.testing.assert_allclose(tau.double().numpy()[0], residual.double().numpy()[0] + g, atol=1e-4)
    with pytest.raises(ValueError, match="raw observation"):
        post(residual)  # the action alone: no joint angles to compensate for


def test_damped_base_controller_decelerates_every_joint_and_is_restored_from_its_config():
    arm = ArmModel()
    q = np.array([0.1, 0.9, -0.2, -1.5, 0.3, 0.6, -0.1])
    qd = np.array([0.5, -0.3, 0.2, 0.4, -1.0, 1.5, -2.0])
    obs = _observation((0.5, 0, 0.1), (0.5, -0.1, 0.025), 0, (0.5, 0.1), q)
    obs[OBS_QD] = qd
    step = GravityCompensationStep(arm, damping=10.0)
    # The base torque alone (a zero residual) is the arm's inverse dynamics of q̈ = −10 q̇ at zero rate:
    # g(q) − 10 M(q) q̇, so on the model each joint decelerates at 10/s (with the rate's own bias added).
    base = base_torques(arm, obs[None], 10.0)[0]
    np.testing.assert_allclose(base, arm.torque(q, np.zeros(7), -10.0 * qd), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(base_torques(arm, obs[None])[0], arm.gravity(q), rtol=1e-12)
    restored = ProcessorStepRegistry.get(GRAVITY_STEP)(**step.get_config())
    before = ProcessorStepRegistry.get(GRAVITY_STEP)(**GravityCompensationStep(arm).get_config())
    assert restored.damping == 10.0 and before.damping == 0.0  # a checkpoint saved before the field
    post = PolicyProcessorPipeline(
        steps=[restored],
        name="policy_postprocessor",
        to_transition=action_observation_to_transition,
        to_output=lambda t: t["action"],
    )
    residual = torch.tensor([[1.0, -2.0, 0.5, 0.0, 0.1, -0.1, 0.01]])
    tau = post((residual, {OBS_STATE: torch.as_tensor(obs)}))
    np.testing.assert_allclose(tau.double().numpy()[0], residual.double().numpy()[0] + base, atol=1e-4)


class _GravityHold:
    """A deterministic learner stand-in that only holds the arm against gravity (not the expert)."""

    name = "gravity_hold"

    def __init__(self) -> None:
        self.arm = ArmModel()

    def reset(self, seed=None):
        pass

    def act(self, observation):
        return self.arm.gravity(np.asarray(observation)[OBS_Q])


def test_dagger_rollouts_execute_the_learner_and_are_labelled_by_the_expert(tmp_path):
    spec = dagger_spec(DemoSpec("arm_push", 1, 60, PLANTS["arm_push"].sigma, seed=3), 2, episodes=2)
    assert spec.seed == DAGGER_SEED + 2000 and spec.episodes == 2 and spec.steps == 60
    learner = _GravityHold()
    ds = collect_demos(spec, tmp_path / "dagger", progress=False, actor=learner)
    frames = load_frames(ds)
    executed = np.stack(ds.hf_dataset.with_format("numpy")[:]["executed_action"]).reshape(-1, 7)
    expert = PushExpert(CONFIG, **PLANTS["arm_push"].expert_options)
    labels = np.array([expert.act(x) for x in frames["state"]])
    np.testing.assert_allclose(frames["action"], labels, rtol=1e-4, atol=1e-3)  # the expert's torques
    # The env executed the learner's torque plus the spec's DART noise, not the expert's.
    rng, sigma = np.random.default_rng(spec.seed), np.asarray(spec.sigma)
    noise = sigma * rng.standard_normal((len(executed), 7))
    commanded = np.array([learner.act(x) for x in frames["state"]])
    design = expert.design
    np.testing.assert_allclose(
        executed, np.clip(commanded + noise, design.u_min, design.u_max), rtol=1e-4, atol=1e-3
    )
    assert np.abs(labels - commanded).max() > 1.0

    demos = {"state": np.zeros((3, OBS_SIZE)), "action": np.ones((3, 7)), "episode": np.array([0, 0, 1])}
    both = aggregate(demos, frames)
    assert len(both["state"]) == 3 + len(frames["state"])
    assert sorted(set(both["episode"].tolist())) == [0, 1, 2, 3]
    np.testing.assert_array_equal(both["action"][3:], frames["action"])
