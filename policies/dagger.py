"""DAgger (Ross et al. 2011) on top of the DART demos: the rollouts of a round and the aggregate.

Each round rolls the learned policy out with the demos' DART noise (:func:`policies.demos.collect_demos`
with an ``actor``), the expert labelling every visited observation; :func:`aggregate` appends those
frames to the training set (:func:`policies.train.train` then trains on).
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np

from .demos import DemoSpec, collect_demos, load_frames
from .recipes import TrainSettings
from .trainers import Trainer, optimize

__all__ = ["DAGGER_SEED", "aggregate", "dagger", "dagger_spec"]

log = logging.getLogger(__name__)

DAGGER_SEED = 100_000  # first reset seed of DAgger's rollouts (demos start at 0, evaluations at 1000)


def aggregate(frames: dict[str, np.ndarray], new: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """DAgger's aggregate: ``frames`` then ``new`` (:func:`~policies.demos.load_frames` arrays), the new
    episodes renumbered after the last one of ``frames``."""
    episode = new["episode"] - new["episode"].min() + frames["episode"].max() + 1
    return {
        "state": np.concatenate([frames["state"], new["state"]]),
        "action": np.concatenate([frames["action"], new["action"]]),
        "episode": np.concatenate([frames["episode"], episode]),
    }


def dagger_spec(spec: DemoSpec, round_: int, episodes: int) -> DemoSpec:
    """The rollouts of DAgger round ``round_`` (1, 2, …): ``episodes`` episodes from seeds
    ``DAGGER_SEED + 1000 round_ + e`` (apart from the demos' and the evaluation's), the demos' noise."""
    return replace(spec, episodes=episodes, seed=DAGGER_SEED + 1000 * round_)


def dagger(
    trainer: Trainer,
    frames: dict[str, np.ndarray],
    spec: DemoSpec,
    s: TrainSettings,
    out: Path,
    env: gym.Env | None,
    progress: bool,
    desc: str,
    first: int,
) -> tuple[dict[str, np.ndarray], list[tuple[int, float]], float]:
    """``s.dagger_rounds`` DAgger rounds after behaviour cloning on ``frames`` (the demos of ``spec``).

    Round r records ``s.dagger_episodes`` rollouts of ``trainer.policy()`` (:func:`dagger_spec`) to
    ``out/dagger-r``, aggregates them, and takes ``s.dagger_steps`` optimizer steps on the aggregate, a
    rollout frame drawn ``s.rollout_weight`` times as often as a demo frame (1: uniform draws).

    Parameters
    ----------
    trainer
        The model trained by behaviour cloning; trained on in place.
    frames
        The demos' frames (:func:`policies.demos.load_frames` arrays).
    spec
        The demos' spec: the rollouts reuse its length and DART noise.
    s
        The settings (``dagger_*``, ``rollout_weight`` and the optimizer's).
    out
        The checkpoint directory; the rollouts are recorded under it.
    env
        The env to roll out in (``None``: each round makes the plant's own).
    progress
        Show tqdm progress bars.
    desc
        Progress-bar prefix.
    first
        Number of the first optimizer step in the loss log.

    Returns
    -------
    tuple
        The aggregate (:func:`aggregate` arrays), the loss log of the rounds ``[(step, loss)]`` numbered
        from ``first``, and the wall time of the rollouts, s.
    """
    losses: list[tuple[int, float]] = []
    rollout_seconds, n_demo = 0.0, len(frames["state"])
    for r in range(1, s.dagger_rounds + 1):
        t = time.perf_counter()
        rollouts = collect_demos(
            dagger_spec(spec, r, s.dagger_episodes),
            out / f"dagger-{r}",
            env=env,
            progress=progress,
            actor=trainer.policy(),
        )
        rollout_seconds += time.perf_counter() - t
        frames = aggregate(frames, load_frames(rollouts))
        trainer.set_frames(frames)
        n = len(frames["state"])
        log.info("DAgger round %d: %d frames", r, n)
        weights = None
        if s.rollout_weight != 1.0:
            weights = np.r_[np.ones(n_demo), np.full(n - n_demo, s.rollout_weight)]
        losses += optimize(
            trainer.model,
            trainer.loss,
            n,
            s,
            s.dagger_steps,
            f"{desc} dagger {r}",
            progress,
            first + len(losses),
            weights=weights,
        )
    return frames, losses, rollout_seconds
