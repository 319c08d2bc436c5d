"""A learned policy's inference cost per control period: its networks traced against eager, on the
observations of one real rollout.

``python -m sim.policybench [--sim arm_push] [--policy diffusion] [--rounds 3] [--checkpoint DIR]`` loads
the cached checkpoint (``safety-train`` or ``make bench`` made it) or the one in ``DIR``, records the
observations of one nominal episode (seed 0, unfiltered), then feeds them to the policy again, reset at
the same seed, alternately with the traced graphs of :mod:`policies.traced` and with the eager networks,
``--rounds`` times each. It prints the thread CPU time per observation of each variant (mean and p99
over the rounds' steps), the ratio eager / traced, and the largest difference between the two variants'
actions (0: bit for bit the same). The CPU time is the calling thread's (``time.thread_time_ns``), on
one torch thread.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
import torch

from policies import make_policy
from policies.demos import make_env
from policies.lerobot import LeRobotPolicy
from policies.plants import PLANTS
from policies.rollout import run_episode

__all__ = ["main", "replay"]


def replay(policy: LeRobotPolicy, observations: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The actions for ``observations`` after a reset at ``seed``, and each call's thread CPU time, µs."""
    policy.reset(seed=seed)
    actions, cpu = [], []
    for obs in observations:
        t = time.thread_time_ns()
        actions.append(policy.act(obs))
        cpu.append((time.thread_time_ns() - t) / 1e3)
    return np.asarray(actions), np.asarray(cpu)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.policybench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--sim", default="arm_push", choices=sorted(PLANTS), help="the plant")
    parser.add_argument("--policy", default="diffusion", choices=("act", "diffusion"), help="a cached kind")
    parser.add_argument("--rounds", type=int, default=3, help="replays per variant, alternating")
    parser.add_argument("--steps", type=int, default=None, help="periods of the episode (default: its own)")
    parser.add_argument("--checkpoint", default=None, help="a checkpoint directory (default: the cached one)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    plant = PLANTS[args.sim]
    policy = make_policy(args.policy, plant.config, path=args.checkpoint)
    if not isinstance(policy, LeRobotPolicy):
        parser.error(f"{args.policy} on {args.sim} is not a LeRobot policy")
    env = make_env(args.sim, **plant.eval_env)
    try:
        observations = run_episode(env, policy, args.steps or plant.max_episode_steps, seed=0).states[:-1]
    finally:
        env.close()
    traced = policy.networks
    cpu: dict[str, list[np.ndarray]] = {"eager": [], "traced": []}
    actions: dict[str, np.ndarray] = {}
    for _ in range(args.rounds):
        for name, networks in (("eager", []), ("traced", traced)):
            policy.networks = networks
            actions[name], times = replay(policy, observations, seed=0)
            cpu[name].append(times)
    policy.networks = traced
    mean = {k: float(np.mean([t.mean() for t in v])) for k, v in cpu.items()}
    for name, times in cpu.items():
        p99 = float(np.percentile(np.concatenate(times), 99))
        print(f"{name:6s}  CPU per observation mean {mean[name]:7.0f} us  p99 {p99:7.0f} us")
    diff = float(np.abs(actions["eager"] - actions["traced"]).max())
    used = all(stand_in.traced for _, _, stand_in in traced)
    print(
        f"{args.sim} {args.policy}: {len(observations)} observations x {args.rounds} rounds, "
        f"eager / traced {mean['eager'] / mean['traced']:.2f}x, max |action difference| {diff:g}, "
        f"graph used: {used}"
    )
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    raise SystemExit(main())
