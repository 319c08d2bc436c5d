"""The safety filter in the loop of a Gymnasium environment."""

from __future__ import annotations

import math
import os
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium.error import ResetNeeded

from filter import Decision, SafetyFilter

__all__ = ["SafetyFilterWrapper"]


class SafetyFilterWrapper(gymnasium.ActionWrapper[np.ndarray, np.ndarray, np.ndarray]):
    """Applies a :class:`filter.SafetyFilter` to every action of an environment whose observation is
    the filter's state (same channels, order and units; e.g. ``SafetyFilter/CartPole-v0`` with
    ``configs/cartpole.yaml``).

    Each step the policy's action is filtered against the *last observation* and the filter's command
    is sent to the environment. ``info`` gains ``decision`` (the :class:`filter.Decision`),
    ``policy_action`` (the action before the filter), ``barrier`` (h of the new state: the true state
    ``info["state"]`` if the environment reports it, else the observation) and the violation
    ``outside_safe_set`` (h < 0). ``reset`` resets the filter (hysteresis, counters).
    """

    def __init__(self, env: gymnasium.Env, safety_filter: SafetyFilter | str | os.PathLike[str]) -> None:
        super().__init__(env)
        self.safety_filter = (
            safety_filter
            if isinstance(safety_filter, SafetyFilter)
            else SafetyFilter.from_config(safety_filter)
        )
        d = self.safety_filter.design
        if env.observation_space.shape != (d.n_plant,) or env.action_space.shape != (d.m,):
            raise ValueError(
                f"the filter of plant {d.plant!r} needs observations of shape ({d.n_plant},) and actions of "
                f"shape ({d.m},), the environment has {env.observation_space.shape} and "
                f"{env.action_space.shape}"
            )
        control_dt = getattr(env.unwrapped, "control_dt", None)
        if control_dt is not None and not math.isclose(control_dt, d.dt, rel_tol=1e-9):
            raise ValueError(
                f"the environment steps every {control_dt} s but the filter is designed for {d.dt} s"
            )
        self._obs: np.ndarray | None = None
        self._decision: Decision | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.safety_filter.reset()
        self._obs, self._decision = obs, None
        return obs, self._safety_info(obs, info)

    def action(self, action: np.ndarray) -> np.ndarray:
        """The filter's command for ``action`` at the last observation."""
        if self._obs is None:
            raise ResetNeeded("call reset() before step()")
        self._decision = self.safety_filter.filter(self._obs, action)
        return self._decision.command

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        self._obs = obs
        info = self._safety_info(obs, info)
        info["decision"] = self._decision
        info["policy_action"] = np.array(action, dtype=float)
        return obs, reward, terminated, truncated, info

    def _safety_info(self, obs: np.ndarray, info: dict[str, Any]) -> dict[str, Any]:
        h = self.safety_filter.barrier(info.get("state", obs))
        info["barrier"] = h
        info["violations"] = {**info.get("violations", {}), "outside_safe_set": bool(h < 0)}
        return info
