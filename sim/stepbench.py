"""Step rate of the simulated plants under saturated LQR, without and with the safety filter.

    python -m sim.stepbench [--steps 4000] [--noise 0.0]

For each plant: the same seeded episodes (restarted on termination or truncation) are stepped
with the LQR command of the plant's config applied directly, then through
:class:`sim.wrappers.SafetyFilterWrapper`. ``--noise`` adds Gaussian noise (standard deviation as a
fraction of each input limit) to the policy's command so that the filter projects or falls back;
the decision counts are printed. Wall-clock time covers stepping only (not construction).
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

import gymnasium
import numpy as np

import sim  # noqa: F401  (registers the environments)
from filter import SafetyFilter
from policies.base import resolve_config
from policies.plants import PLANTS
from sim.wrappers import SafetyFilterWrapper

__all__ = ["main", "step_rate"]


def step_rate(
    plant: str, steps: int, filtered: bool, noise: float = 0.0, seed: int = 0
) -> tuple[float, Counter]:
    """Steps per second of ``steps`` LQR steps on ``plant``, and the filter's decision modes."""
    safety_filter = SafetyFilter.from_config(resolve_config(PLANTS[plant].config))
    design = safety_filter.design
    env = gymnasium.make(PLANTS[plant].env_id, render_mode=None)
    if filtered:
        env = SafetyFilterWrapper(env, safety_filter)
    rng = np.random.default_rng(seed)
    sigma = noise * np.maximum(np.abs(design.u_min), np.abs(design.u_max))
    modes: Counter = Counter()
    try:
        obs, _ = env.reset(seed=seed)
        t0 = time.perf_counter()
        for _ in range(steps):
            obs, _, terminated, truncated, info = env.step(
                design.lqr(obs) + sigma * rng.standard_normal(design.m)
            )
            if filtered:
                modes[str(info["decision"].mode)] += 1
            if terminated or truncated:
                obs, _ = env.reset()
        return steps / (time.perf_counter() - t0), modes
    finally:
        env.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.stepbench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=4000, help="control steps per measurement")
    parser.add_argument("--noise", type=float, default=0.0, help="policy noise, fraction of the input limit")
    args = parser.parse_args(argv)
    print(f"{'plant':9s} {'LQR only':>12s} {'with filter':>12s} {'ratio':>6s}  filter decisions")
    for plant in PLANTS:
        bare, _ = step_rate(plant, args.steps, filtered=False, noise=args.noise)
        wrapped, modes = step_rate(plant, args.steps, filtered=True, noise=args.noise)
        decisions = ", ".join(f"{m} {n}" for m, n in sorted(modes.items()))
        print(f"{plant:9s} {bare:10.0f}/s {wrapped:10.0f}/s {wrapped / bare:6.2f}  {decisions}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
