"""LeRobot processor steps that make the push task learnable: task-relative observations in, a torque
residual over a base controller out.

- :class:`PushTaskFeaturesStep`, registered as ``"push_task_features"``: a preprocessor step (placed
  before the normalizer) that computes ``observation.environment_state`` from the raw push observation
  in ``observation.state`` (:data:`policies.push_expert.OBS_NAMES`): the geometry the expert's phases
  depend on, :data:`TASK_FEATURE_NAMES` (units :data:`TASK_FEATURE_UNITS`), in the frame of the push line
  cube → target. ``observation.state`` stays the raw observation.
- :class:`GravityCompensationStep`, registered as ``"gravity_compensation"``: a postprocessor step
  (placed after the unnormalizer) that adds the base controller ``g(q) − d M(q) q̇`` (Pinocchio,
  :class:`policies.push_expert.ArmModel`: gravity compensation and, with a joint damping ``d`` > 0, a
  brake on every joint) at the *current* joint angles and rates to the model's output, so the model's
  ``action`` channels are the residual ``τ − g(q) + d M(q) q̇`` in N·m and the pipeline outputs absolute
  joint torques in N·m. Like the safety filter step it needs the raw observation: call the postprocessor
  on ``(action, observation)`` (:func:`policies.lerobot.with_observation`).

Both steps are stateless and serialize to their registry name and settings (the damping, when not 0);
importing this module (which :mod:`policies.lerobot` does) registers them, so
``make_pre_post_processors(cfg, pretrained_path=...)`` restores them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyActionProcessorStep,
    ProcessorStepRegistry,
    TransitionKey,
)
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

from .push_expert import (
    OBS_CUBE_POSITION,
    OBS_CUBE_YAW,
    OBS_Q,
    OBS_QD,
    OBS_TARGET,
    OBS_TOOL_POSITION,
    ArmModel,
)

__all__ = [
    "DISTANCE_SCALE",
    "GRAVITY_STEP",
    "FEATURES_STEP",
    "TASK_FEATURE_NAMES",
    "TASK_FEATURE_UNITS",
    "GravityCompensationStep",
    "PushTaskFeaturesStep",
    "base_torques",
    "task_features",
]

FEATURES_STEP = "push_task_features"
GRAVITY_STEP = "gravity_compensation"

TASK_FEATURE_NAMES = (
    "tool_minus_cube_x",
    "tool_minus_cube_y",
    "tool_z",
    "target_minus_cube_x",
    "target_minus_cube_y",
    "cube_to_target",
    "log_cube_to_target",
    "push_direction_x",
    "push_direction_y",
    "tool_along_push",
    "tool_left_of_push",
    "cube_face_turn",
)
"""The task features, in order: the tool point relative to the cube centre (x, y) and its height above
the table, the target relative to the cube (x, y), its distance and that distance on a log scale
(:data:`DISTANCE_SCALE`), the unit push direction d (cube → target), the tool's offset from the cube
along d and to its left, and the angle from the cube's pushed face normal to d (wrapped to [−π/4, π/4),
as the expert's steering uses it)."""
TASK_FEATURE_UNITS = ("m",) * 6 + ("1",) * 3 + ("m",) * 2 + ("rad",)
"""Units of :data:`TASK_FEATURE_NAMES`."""
DISTANCE_SCALE = 0.005
"""m: ``log_cube_to_target = log(1 + cube_to_target / DISTANCE_SCALE)``, linear below this scale and
logarithmic above, so the expert's decisions near the target (the push done at 0.5-1.7 cm) are resolved
as finely as those far from it. Over the push demonstrations, mean-std normalized, 0.5 and 2.4 cm are
0.18 std apart on ``cube_to_target`` and 1.2 std on this feature; without it the Diffusion policy lifted
early, 1-2 cm short of the expert's push."""


def task_features(observation: torch.Tensor) -> torch.Tensor:
    """The task features (:data:`TASK_FEATURE_NAMES`) of raw push observations.

    Parameters
    ----------
    observation
        ``(..., 27)`` push observations (:data:`policies.push_expert.OBS_NAMES`, SI units, base frame).

    Returns
    -------
    torch.Tensor
        ``(..., 12)`` features, same dtype and device (m, unit vector, rad as listed in
        :data:`TASK_FEATURE_UNITS`).
    """
    tool = observation[..., OBS_TOOL_POSITION]
    cube = observation[..., OBS_CUBE_POSITION][..., :2]
    to_target = observation[..., OBS_TARGET] - cube
    distance = torch.linalg.vector_norm(to_target, dim=-1, keepdim=True)
    d = to_target / distance.clamp_min(1e-6)
    n = torch.stack([-d[..., 1], d[..., 0]], dim=-1)
    rel = tool[..., :2] - cube
    along = (rel * d).sum(-1, keepdim=True)
    lateral = (rel * n).sum(-1, keepdim=True)
    heading = torch.atan2(d[..., 1], d[..., 0]) - observation[..., OBS_CUBE_YAW]
    turn = torch.remainder(heading + math.pi / 4, math.pi / 2) - math.pi / 4
    log_distance = torch.log((distance + DISTANCE_SCALE) / DISTANCE_SCALE)
    return torch.cat(
        [rel, tool[..., 2:3], to_target, distance, log_distance, d, along, lateral, turn[..., None]], dim=-1
    )


@ProcessorStepRegistry.register(FEATURES_STEP)
@dataclass
class PushTaskFeaturesStep(ObservationProcessorStep):
    """Sets ``observation.environment_state`` to :func:`task_features` of ``observation.state`` (any
    leading batch / time dimensions)."""

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        state = torch.as_tensor(observation[OBS_STATE])
        observation[OBS_ENV_STATE] = task_features(state)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        obs[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (len(TASK_FEATURE_NAMES),))
        return {**features, PipelineFeatureType.OBSERVATION: obs}


def base_torques(arm: ArmModel, observations: np.ndarray, damping: float = 0.0) -> np.ndarray:
    """The base controller ``g(q) − damping · M(q) q̇`` (N·m, ``(N, 7)`` float64) at the joint angles and
    rates of ``(N, 27)`` push observations; ``damping`` in 1/s (0: gravity compensation alone)."""
    obs = np.asarray(observations, dtype=np.float64).reshape(-1, observations.shape[-1])
    return np.array([_base(arm, x, damping) for x in obs])


def _base(arm: ArmModel, observation: np.ndarray, damping: float) -> np.ndarray:
    tau = arm.gravity(observation[OBS_Q])
    if damping:
        tau -= damping * (arm.mass_matrix(observation[OBS_Q]) @ observation[OBS_QD])
    return tau


@ProcessorStepRegistry.register(GRAVITY_STEP)
@dataclass
class GravityCompensationStep(PolicyActionProcessorStep):
    """Adds the base controller ``g(q) − damping · M(q) q̇`` (N·m) at the observed joint angles and rates
    to a ``(7,)`` / ``(1, 7)`` / ``(1, k, 7)`` torque residual (N·m); the transition's observation must
    hold the raw ``observation.state`` of one step.

    Attributes
    ----------
    damping
        The base controller's joint damping, 1/s: it decelerates every joint as ``q̈ = −damping · q̇``
        would (0: gravity compensation alone, as checkpoints saved before the field read).
    """

    arm: ArmModel = field(default_factory=ArmModel, repr=False, compare=False)
    damping: float = 0.0

    def action(self, action: torch.Tensor) -> torch.Tensor:
        observation = self.transition.get(TransitionKey.OBSERVATION)
        if observation is None or OBS_STATE not in observation:
            raise ValueError(
                f"gravity compensation needs the raw observation with '{OBS_STATE}': call the "
                "postprocessor on (action, observation) after `with_observation(pipeline)`"
            )
        state = torch.as_tensor(observation[OBS_STATE]).detach().cpu().double().reshape(-1)
        if state.numel() < OBS_QD.stop or action.shape[0] != 1 and action.ndim > 1:
            raise ValueError(
                f"gravity compensation takes one observation and one action per call, got observation "
                f"{tuple(state.shape)} and action {tuple(action.shape)}"
            )
        base = torch.as_tensor(_base(self.arm, state.numpy(), self.damping), dtype=torch.float64)
        return (action.double() + base).to(dtype=action.dtype, device=action.device)

    def get_config(self) -> dict[str, Any]:
        return {"damping": self.damping} if self.damping else {}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features
