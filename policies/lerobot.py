"""LeRobot policies behind the safety filter, in-process.

- :class:`LQRSafetyFilterStep`, registered as ``"lqr_safety_filter"``: a postprocessor step, placed after
  the unnormalizer, that filters the action (physical units) against the state found in the transition's
  observation. The default LeRobot postprocessor passes the action only; build (or, after loading, re-wrap)
  the pipeline with :func:`append_safety_filter` / :func:`with_observation` and call it on
  ``(action, raw_observation)``.
- :class:`LeRobotPolicy`: a pretrained policy plus its processors behind the :class:`~policies.base.Policy`
  protocol, ``post(policy.select_action(pre(obs)))``; the network runs as a traced graph
  (:mod:`policies.traced`: the same actions at about half the CPU time).
- :class:`SafePolicy`: the same with the filter step appended; ``select_action`` filters every executed
  action (including those popped from an ACT chunk queue) against the *current* state.

Observations are LeRobot dicts whose ``observation.state`` is the plant state (unbatched ``(n,)`` or
``(1, n)``); :func:`state_observation` builds one from a state vector.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import (
    PolicyActionProcessorStep,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    TransitionKey,
)
from lerobot.processor.converters import create_transition, policy_action_to_transition
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

from filter import Decision, SafetyFilter

from .base import resolve_config
from .push_features import TASK_FEATURE_NAMES, PushTaskFeaturesStep  # (registers the push task's steps)
from .traced import standing_in, traced_networks

__all__ = [
    "STEP_NAME",
    "LQRSafetyFilterStep",
    "LeRobotPolicy",
    "SafePolicy",
    "action_observation_to_transition",
    "append_safety_filter",
    "load_pretrained",
    "state_observation",
    "with_observation",
]

log = logging.getLogger(__name__)

STEP_NAME = "lqr_safety_filter"


def state_observation(state: np.ndarray) -> dict[str, torch.Tensor]:
    """A raw, unbatched LeRobot observation of a plant state: ``observation.state`` and
    ``observation.environment_state`` (the same vector; ACT/Diffusion need both), float32 tensors."""
    t = torch.as_tensor(np.asarray(state, dtype=np.float32))
    return {OBS_STATE: t, OBS_ENV_STATE: t.clone()}


def _state_of(observation: Any) -> np.ndarray:
    """The plant state (float64, ``(n,)``) in an observation dict; a batch must hold one state."""
    if observation is None or OBS_STATE not in observation:
        raise ValueError(
            f"the safety filter needs the raw observation with '{OBS_STATE}': call the postprocessor on "
            "(action, observation) after `with_observation(pipeline)`, never on the action alone"
        )
    s = observation[OBS_STATE]
    s = s.detach().cpu().double().numpy() if isinstance(s, torch.Tensor) else np.asarray(s, dtype=np.float64)
    if s.ndim == 2 and s.shape[0] == 1:
        s = s[0]
    if s.ndim != 1:
        raise ValueError(f"the safety filter takes one state per call, got '{OBS_STATE}' of shape {s.shape}")
    return s


@ProcessorStepRegistry.register(STEP_NAME)
@dataclass
class LQRSafetyFilterStep(PolicyActionProcessorStep):
    """Filters the policy action (physical units) with the LQR-barrier safety filter of ``config_path``.

    The action is ``(m,)`` or ``(1, m)``; the output has the same shape, dtype and device. Only
    ``config_path`` is serialized; ``safety_filter`` can hand in an existing filter object (it must have
    been built from that config). The last :class:`~filter.Decision` is ``last_decision``.
    """

    config_path: str
    safety_filter: SafetyFilter | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.safety_filter is None:
            self.safety_filter = SafetyFilter.from_config(resolve_config(self.config_path))
        self.last_decision: Decision | None = None

    def action(self, action: torch.Tensor) -> torch.Tensor:
        state = _state_of(self.transition.get(TransitionKey.OBSERVATION))
        if action.ndim == 2 and action.shape[0] != 1 or action.ndim > 2:
            raise ValueError(f"the safety filter takes one action per call, got shape {tuple(action.shape)}")
        u = action.detach().cpu().double().numpy().reshape(-1)
        self.last_decision = self.safety_filter.filter(state, u)
        command = np.asarray(self.last_decision.command, dtype=np.float64).reshape(action.shape)
        return torch.as_tensor(command, dtype=action.dtype, device=action.device)

    def get_config(self) -> dict[str, Any]:
        return {"config_path": str(self.config_path)}

    def reset(self) -> None:
        self.safety_filter.reset()
        self.last_decision = None

    def transform_features(self, features):
        return features


def action_observation_to_transition(data: Any) -> dict:
    """Postprocessor input converter: ``(action, observation)`` or a bare action tensor."""
    if isinstance(data, tuple):
        action, observation = data
        return create_transition(action=action, observation=observation)
    return policy_action_to_transition(data)


def with_observation(pipeline: PolicyProcessorPipeline) -> PolicyProcessorPipeline:
    """A copy of a postprocessor pipeline that accepts ``(action, observation)`` (same step objects)."""
    return dataclasses.replace(pipeline, to_transition=action_observation_to_transition)


def _filter_step(pipeline: PolicyProcessorPipeline) -> LQRSafetyFilterStep | None:
    return next((s for s in pipeline.steps if isinstance(s, LQRSafetyFilterStep)), None)


def append_safety_filter(
    postprocessor: PolicyProcessorPipeline,
    config_path: str | Path,
    safety_filter: SafetyFilter | None = None,
) -> PolicyProcessorPipeline:
    """A new postprocessor: the given steps, then :class:`LQRSafetyFilterStep`; it takes
    ``(action, observation)``. ``save_pretrained`` stores the step and ``make_pre_post_processors(cfg,
    pretrained_path=...)`` restores it (re-wrap the loaded pipeline with :func:`with_observation`)."""
    if _filter_step(postprocessor) is not None:
        raise ValueError("the postprocessor already has a safety filter step")
    step = LQRSafetyFilterStep(config_path=str(config_path), safety_filter=safety_filter)
    return dataclasses.replace(
        postprocessor, steps=[*postprocessor.steps, step], to_transition=action_observation_to_transition
    )


def load_pretrained(
    directory: str | Path,
) -> tuple[PreTrainedPolicy, PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """Policy (eval mode, CPU) and its pre/post processors saved in ``directory``.

    Raises
    ------
    FileNotFoundError
        If ``directory`` holds no LeRobot policy.
    ValueError
        If the policy reads the push task features but not as many as :func:`policies.push_features.
        task_features` computes (a checkpoint of another feature set: retrain it).
    """
    d = Path(directory)
    if not (d / "config.json").is_file():
        raise FileNotFoundError(f"no LeRobot policy in {d} (config.json missing)")
    cfg = PreTrainedConfig.from_pretrained(d)
    cfg.device = "cpu"
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=str(d), preprocessor_overrides={"device_processor": {"device": "cpu"}}
    )
    if any(isinstance(step, PushTaskFeaturesStep) for step in pre.steps):
        read = tuple(cfg.input_features[OBS_ENV_STATE].shape)
        if read != (len(TASK_FEATURE_NAMES),):
            raise ValueError(
                f"the policy in {d} reads task features of shape {read}, this version computes "
                f"{len(TASK_FEATURE_NAMES)} ({', '.join(TASK_FEATURE_NAMES)}): retrain it with safety-train"
            )
    policy = get_policy_class(cfg.type).from_pretrained(d, config=cfg)
    return policy.eval(), pre, with_observation(post)


class LeRobotPolicy:
    """A LeRobot policy with its processors behind the :class:`~policies.base.Policy` protocol.

    ``networks`` holds the stand-ins that run the policy's network as a traced graph inside each
    ``select_action`` call (:func:`policies.traced.traced_networks`); an empty list runs the eager
    network (``python -m sim.policybench`` compares the two)."""

    def __init__(
        self,
        policy: PreTrainedPolicy,
        preprocessor: PolicyProcessorPipeline,
        postprocessor: PolicyProcessorPipeline,
        name: str | None = None,
    ) -> None:
        self.policy = policy.eval()
        self.preprocessor = preprocessor
        self.postprocessor = with_observation(postprocessor)
        self.name = name or policy.config.type
        self.networks = traced_networks(policy)

    @classmethod
    def from_pretrained(cls, directory: str | Path, name: str | None = None) -> LeRobotPolicy:
        return cls(*load_pretrained(directory), name=name)

    def reset(self, seed: int | None = None) -> None:
        """Clear the action queue / observation history and every stateful processor step; with a seed,
        also seed torch's global RNG (Diffusion samples noise from it)."""
        self.policy.reset()
        self.preprocessor.reset()
        self.postprocessor.reset()
        if seed is not None:
            torch.manual_seed(seed)

    def select_action(self, observation: dict[str, Any]) -> torch.Tensor:
        """Action for a raw observation, ``(1, m)`` float32 in physical units (after every post step).

        ``observation.environment_state`` defaults to a copy of ``observation.state`` when the policy
        declares it."""
        return self._select(observation, observation[OBS_STATE])

    def act(self, state: np.ndarray) -> np.ndarray:
        """The protocol: the policy sees the float32 state, post steps (the filter) the exact one."""
        exact = torch.as_tensor(np.asarray(state, dtype=np.float64))
        return self._select(state_observation(state), exact).double().numpy().reshape(-1)

    def _select(self, observation: dict[str, Any], state: torch.Tensor) -> torch.Tensor:
        observation = dict(observation)
        raw = {OBS_STATE: torch.as_tensor(state)}
        if OBS_ENV_STATE in self.policy.config.input_features and OBS_ENV_STATE not in observation:
            observation[OBS_ENV_STATE] = torch.as_tensor(observation[OBS_STATE]).clone()
        with torch.inference_mode():
            with standing_in(self.networks):
                action = self.policy.select_action(self.preprocessor(observation))
            return self.postprocessor((action, raw))


class SafePolicy(LeRobotPolicy):
    """A LeRobot policy whose every executed action goes through the safety filter.

    ``select_action`` returns the *applied* command; ``last_decision`` is the filter's decision for it.
    If the postprocessor already ends in a safety filter step, that step is used.
    """

    def __init__(
        self,
        policy: PreTrainedPolicy,
        preprocessor: PolicyProcessorPipeline,
        postprocessor: PolicyProcessorPipeline,
        safety_filter: SafetyFilter | str | Path | None = None,
        name: str | None = None,
    ) -> None:
        step = _filter_step(postprocessor)
        if step is None:
            if safety_filter is None:
                raise ValueError("SafePolicy needs a safety filter (object or config path)")
            if isinstance(safety_filter, SafetyFilter):
                config_path = safety_filter.config.source or "<in-memory>"
                if safety_filter.config.source is None:
                    log.warning("safety filter has no config file: its pipeline cannot be saved and reloaded")
                postprocessor = append_safety_filter(postprocessor, config_path, safety_filter)
            else:
                postprocessor = append_safety_filter(postprocessor, safety_filter)
        elif safety_filter is not None:
            raise ValueError("the postprocessor already has a safety filter step; pass safety_filter=None")
        super().__init__(policy, preprocessor, postprocessor, name=name or f"safe_{policy.config.type}")
        self.step = _filter_step(self.postprocessor)

    @classmethod
    def from_pretrained(
        cls,
        directory: str | Path,
        safety_filter: SafetyFilter | str | Path | None = None,
        name: str | None = None,
    ) -> SafePolicy:
        return cls(*load_pretrained(directory), safety_filter=safety_filter, name=name)

    def act(self, state: np.ndarray) -> np.ndarray:
        """The protocol: the filter's float64 command (``select_action`` returns it cast to float32)."""
        super().act(state)
        return np.array(self.last_decision.command, dtype=np.float64)

    @property
    def safety_filter(self) -> SafetyFilter:
        return self.step.safety_filter

    @property
    def last_decision(self) -> Decision | None:
        return self.step.last_decision
