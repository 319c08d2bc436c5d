"""A learned policy's optimizer step: the 1-D convolutions as PyTorch's ``Conv1d`` against the matrix
product of :mod:`policies.convolution`, back to back in one process.

``python -m sim.trainbench [--sim arm_push] [--policy diffusion] [--steps 100] [--rounds 3] [--demos DIR]``
builds the recipe's trainer (:func:`policies.recipes.default_settings`,
:func:`policies.trainers.lerobot_trainer`) on the demonstrations in ``DIR`` (default: the cached
``artifacts/policies/<sim>-demos`` that ``make bench`` records, else ``--episodes`` demonstrations
recorded into a temporary folder), then runs ``--steps`` optimizer steps
(:func:`policies.trainers.optimize`: the same mini-batches and noise, from the same initial weights) with
each variant in turn, ``--rounds`` times. It prints the thread CPU time per optimizer step of each variant
(mean, min and max over the rounds), the ratio Conv1d / matmul, and each variant's last loss (the two
differ by rounding only). One torch thread.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from policies.demos import collect_demos, load_frames, repo_id
from policies.recipes import default_settings
from policies.train import checkpoint_dir, demo_spec
from policies.trainers import lerobot_trainer, optimize
from sim.bench.runner import DEMOS

__all__ = ["main", "step_times"]

VARIANTS = {"conv1d": False, "matmul": True}
"""Variant name → ``optimize(matmul=...)``."""


def step_times(
    sim: str, policy: str, ds: LeRobotDataset, steps: int, rounds: int
) -> tuple[dict[str, list[float]], dict[str, float]]:
    """Thread CPU time per optimizer step (ms) of each variant per round, and each variant's last loss,
    for the recipe of ``sim`` and ``policy`` trained on the dataset ``ds``."""
    s = default_settings(sim, policy)
    frames = load_frames(ds)
    trainer = lerobot_trainer(policy, ds, frames, s)
    initial = copy.deepcopy(trainer.model.state_dict())
    cpu: dict[str, list[float]] = {name: [] for name in VARIANTS}
    loss: dict[str, float] = {}
    for _ in range(rounds):
        for name, matmul in VARIANTS.items():
            trainer.model.load_state_dict(initial)
            torch.manual_seed(s.seed)  # the Diffusion's noise and timesteps come from the global generator
            t = time.thread_time_ns()
            log = optimize(
                trainer.model, trainer.loss, len(frames["state"]), s, steps, name, False, matmul=matmul
            )
            cpu[name].append((time.thread_time_ns() - t) / 1e6 / steps)
            loss[name] = log[-1][1]
    return cpu, loss


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.trainbench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--sim", default="arm_push", help="the plant whose recipe is trained")
    parser.add_argument("--policy", default="diffusion", choices=("act", "diffusion"), help="a LeRobot kind")
    parser.add_argument("--steps", type=int, default=100, help="optimizer steps per variant and round")
    parser.add_argument("--rounds", type=int, default=3, help="runs per variant, alternating")
    parser.add_argument("--demos", type=Path, default=None, help="a demonstrations dataset (default: cached)")
    parser.add_argument("--episodes", type=int, default=2, help="demonstrations to record without a cache")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.rounds < 1 or args.episodes < 1:
        parser.error("--steps, --rounds and --episodes must be ≥ 1")
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(1)
    spec = demo_spec(args.sim, default_settings(args.sim, args.policy))
    cached = args.demos or checkpoint_dir(args.sim, DEMOS)
    with tempfile.TemporaryDirectory() as tmp:
        if (cached / "meta" / "info.json").is_file():  # read as it is (collect_demos would replace it)
            ds, source = LeRobotDataset(repo_id(args.sim), root=cached), str(cached)
        else:
            if args.demos is not None:
                parser.error(f"{args.demos} holds no LeRobot dataset")
            spec = dataclasses.replace(spec, episodes=args.episodes)
            ds, source = collect_demos(spec, Path(tmp) / "demos"), f"{args.episodes} new demonstrations"
        cpu, loss = step_times(args.sim, args.policy, ds, args.steps, args.rounds)
    mean = {name: float(np.mean(v)) for name, v in cpu.items()}
    for name, times in cpu.items():
        print(
            f"{name:7s} CPU per optimizer step mean {mean[name]:6.1f} ms  (min {min(times):.1f}, "
            f"max {max(times):.1f})  last loss {loss[name]:.6f}"
        )
    print(
        f"{args.sim} {args.policy} on {source}: {args.steps} steps x {args.rounds} rounds per variant, "
        f"Conv1d / matmul {mean['conv1d'] / mean['matmul']:.2f}x"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
