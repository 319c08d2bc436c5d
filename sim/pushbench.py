"""The push task's filter figures on nominal episodes: certified and changed fractions, push success filtered
and unfiltered, and the filter's per-step cost (wall and CPU time of ``SafetyFilter.filter``).

``python -m sim.pushbench [--config configs/arm_push.yaml] [--policy push_expert] [--episodes 5]`` runs
``SafetyFilter/ArmPush-v0`` from seeds 0 … episodes − 1, once with the filter's command applied and once with
the policy's (the decisions then computed on the side, the filter told that the policy's command was applied,
as in the benchmark's filter-off arm), and prints one line per arm. *Changed*: the applied command differs
from the policy's (``mode ≠ pass``). The CPU time is the calling thread's (``time.thread_time_ns``): on a
shared machine preemption inflates the wall time's tail, not the CPU time's. ``--policy`` is a name
:func:`policies.make_policy` knows (``push_expert``, or a learned one whose checkpoint is cached: ``act``,
``diffusion``, ``mlp``).
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass

import gymnasium
import numpy as np

import sim  # noqa: F401  (registers the environments)
from filter import SafetyFilter
from policies import make_policy
from policies.base import resolve_config

__all__ = ["Figures", "main", "run"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Figures:
    """One arm's figures: fractions of steps, successes, and per-step cost in µs."""

    filtered: bool
    steps: int
    certified: float
    changed: float
    successes: int
    episodes: int
    wall_us: tuple[float, float, float]
    """p50, p99, max of the wall time of a decision, µs."""
    cpu_us: tuple[float, float, float]
    """p50, p99, max of the thread CPU time of a decision, µs."""

    def line(self) -> str:
        w, c = self.wall_us, self.cpu_us
        return (
            f"filter {'on ' if self.filtered else 'off'}  success {self.successes}/{self.episodes}  "
            f"certified {100 * self.certified:.1f} %  changed {100 * self.changed:.1f} %  "
            f"steps {self.steps}  "
            f"per step wall p50/p99/max {w[0]:.0f}/{w[1]:.0f}/{w[2]:.0f} us  "
            f"CPU p50/p99/max {c[0]:.0f}/{c[1]:.0f}/{c[2]:.0f} us"
        )


def run(config: str, policy: str, episodes: int, filtered: bool, max_steps: int = 2400) -> Figures:
    """The figures of ``episodes`` nominal push episodes (module docstring)."""
    path = resolve_config(config)
    safety_filter = SafetyFilter.from_config(path)
    pol = make_policy(policy, path)
    n = safety_filter.design.n_plant
    wall, cpu, certified, changed, successes = [], [], 0, 0, 0
    for seed in range(episodes):
        env = gymnasium.make("SafetyFilter/ArmPush-v0", render_mode=None, max_episode_steps=max_steps)
        try:
            obs, info = env.reset(seed=seed)
            pol.reset(seed=seed)
            safety_filter.reset()
            for _ in range(max_steps):
                u_pi = np.asarray(pol.act(obs), dtype=float)
                x = np.asarray(obs[:n], dtype=float)
                t_wall, t_cpu = time.perf_counter_ns(), time.thread_time_ns()
                dec = safety_filter.filter(x, u_pi)
                cpu.append(time.thread_time_ns() - t_cpu)
                wall.append(time.perf_counter_ns() - t_wall)
                certified += dec.certified
                changed += dec.mode != "pass"
                if not filtered and np.isfinite(u_pi).all():
                    safety_filter.applied(u_pi)  # the policy's torque, not the filter's, was applied
                obs, _, terminated, truncated, info = env.step(dec.command if filtered else u_pi)
                if terminated or truncated:
                    break
            successes += bool(info.get("success"))
        finally:
            env.close()

    def quantiles(ns: list[int]) -> tuple[float, float, float]:
        a = np.asarray(ns, dtype=float) / 1e3
        return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())

    steps = len(wall)
    rates = certified / steps, changed / steps
    return Figures(filtered, steps, *rates, successes, episodes, quantiles(wall), quantiles(cpu))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.pushbench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="configs/arm_push.yaml", help="the filter config (YAML)")
    parser.add_argument("--policy", default="push_expert", help="push_expert, or a cached act|diffusion|mlp")
    parser.add_argument("--episodes", type=int, default=5, help="seeds 0 … episodes − 1")
    parser.add_argument("--steps", type=int, default=2400, help="steps per episode at most (240 Hz)")
    args = parser.parse_args(argv)
    for filtered in (False, True):
        print(run(args.config, args.policy, args.episodes, filtered, args.steps).line())
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    raise SystemExit(main())
