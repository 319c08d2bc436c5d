"""Closed-loop episodes of a :class:`~policies.base.Policy` in a Gymnasium env, optionally filtered.

Used to check that trained policies are useful (the ≥ 8/10 balance criterion) and by the tests; the
benchmark proper lives in ``sim/``. An episode *succeeds* as the env says when it reports
``info["success"]`` at the last step (the push task: cube within 2 cm of the target, no unsafe step);
otherwise when the env never terminates, every state stays inside the design's state box, and the final
state has settled near the goal (per-plant tolerance).

The policy acts on the env's observation; the filter gets the plant state ``info["state"]`` (the same
vector on the cart-pole and the arm, the first 14 of the push task's 27 observation entries).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from filter import SafetyFilter

from .base import Policy, load_design
from .demos import PLANTS, make_env

__all__ = ["Episode", "evaluate", "run_episode"]

log = logging.getLogger(__name__)


@dataclass
class Episode:
    """One rollout: observations ``states`` (T+1, n_obs), ``commands`` (policy, T×m), ``applied`` (T×m),
    filter ``modes`` and the ``info`` of the last step (of the reset if no step was taken)."""

    states: np.ndarray
    commands: np.ndarray
    applied: np.ndarray
    terminated: bool
    modes: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.commands)


def run_episode(
    env: gym.Env,
    policy: Policy,
    steps: int,
    seed: int,
    safety_filter: SafetyFilter | None = None,
    options: dict[str, Any] | None = None,
) -> Episode:
    """Reset env and policy with ``seed`` and run up to ``steps`` control periods."""
    x, info = env.reset(seed=seed, options=options)
    policy.reset(seed=seed)
    if safety_filter is not None:
        safety_filter.reset()
    states, commands, applied, modes = [np.asarray(x, float)], [], [], []
    terminated = False
    for _ in range(steps):
        u = np.asarray(policy.act(states[-1]), dtype=float)
        if safety_filter is not None:
            dec = safety_filter.filter(np.asarray(info.get("state", states[-1]), float), u)
            a, _ = dec.command, modes.append(str(dec.mode))
        else:
            a = u
        x, _, terminated, truncated, info = env.step(a)
        commands.append(u)
        applied.append(np.asarray(a, float))
        states.append(np.asarray(x, float))
        if terminated or truncated:
            break
    return Episode(np.array(states), np.array(commands), np.array(applied), bool(terminated), modes, info)


def succeeded(design, ep: Episode, steps: int, tolerance: float) -> bool:
    """The env's ``info["success"]`` at the last step if it reports one; otherwise full length, no
    termination, inside the state box throughout, and settled at the end: ``|x_T − x*| ≤ tolerance`` in
    every channel (state units)."""
    if "success" in ep.info:
        return bool(ep.info["success"])
    inside = np.all((ep.states >= design.x_min) & (ep.states <= design.x_max))
    settled = np.all(np.abs(ep.states[-1] - design.x_goal) <= tolerance)
    return ep.steps == steps and not ep.terminated and bool(inside) and bool(settled)


def evaluate(
    sim: str,
    policy: Policy,
    episodes: int = 10,
    steps: int | None = None,
    seed: int = 1000,
    safety_filter: SafetyFilter | None = None,
    env: gym.Env | None = None,
) -> dict[str, Any]:
    """Run seeded episodes ``seed, seed+1, …`` (the env draws the initial deviation) and summarize.

    ``steps`` defaults to the plant's episode length (``max_episode_steps``). Deviations from x* are
    reported for the plant state (the first ``design.n`` observation entries); when the env reports
    ``info["success"]``, that is the criterion, and the summary adds each episode's unsafe steps and final
    cube distance (m) if the env reports them."""
    design = load_design(PLANTS[sim].config)
    steps = PLANTS[sim].max_episode_steps if steps is None else steps
    own = env is None
    env = make_env(sim, **PLANTS[sim].eval_env) if own else env
    try:
        eps = [run_episode(env, policy, steps, seed + i, safety_filter) for i in range(episodes)]
    finally:
        if own:
            env.close()
    tol = PLANTS[sim].settle_tolerance
    ok = [succeeded(design, ep, steps, tol) for ep in eps]
    dev = [np.abs(ep.states[:, : design.n] - design.x_goal).max(axis=0).tolist() for ep in eps]
    final = [np.abs(ep.states[-1, : design.n] - design.x_goal).tolist() for ep in eps]
    if all("success" in ep.info for ep in eps):
        criterion = "the env's info['success'] at the last step"
    else:
        criterion = f"full length, inside the state box, final |x - x*| <= {tol} in every channel"
    summary = {
        "policy": policy.name,
        "episodes": episodes,
        "steps": steps,
        "seeds": [seed + i for i in range(episodes)],
        "successes": int(sum(ok)),
        "success": ok,
        "criterion": criterion,
        "max_abs_deviation": dev,
        "final_abs_deviation": final,
        "state_names": list(design.state_names),
    }
    for key in ("unsafe_steps", "cube_distance"):
        if all(key in ep.info for ep in eps):
            summary[key] = [ep.info[key] for ep in eps]
    log.info("%s on %s: %d/%d", policy.name, sim, summary["successes"], episodes)
    return summary
