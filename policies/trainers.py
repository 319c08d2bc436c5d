"""Behaviour-cloning trainers: a model, its loss on a mini-batch of frame indices, and the optimizer loop.

:func:`lerobot_trainer` (ACT / Diffusion with their pre/post processors) and :func:`mlp_trainer` wrap a
model as a :class:`Trainer`; :func:`optimize` runs AdamW on random mini-batches. Training samples
pre-stacked tensors (windows from ``cfg.observation_delta_indices`` / ``cfg.action_delta_indices``,
clamped at episode edges with ``*_is_pad`` masks), which is ~3x faster than the LeRobot DataLoader for
these tiny models.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tqdm.auto import tqdm

from .base import Policy
from .convolution import matmul_convolutions
from .recipes import TrainSettings, lerobot_config

__all__ = ["STD_FLOOR", "Trainer", "lerobot_trainer", "mlp_trainer", "optimize"]

#: Smallest observation std the LeRobot normalizers divide by, observation units (1 cm, 0.01 rad, …):
#: channels that barely vary in the demos (the push task's cube height, the tool's tilt: std ~1e-4)
#: would otherwise turn sub-millimetre deviations at run time into tens of standard deviations.
STD_FLOOR = 1e-2


class _Windows:
    """Frame windows ``i + offsets`` clamped to frame i's episode, with a padding mask."""

    def __init__(self, episode: np.ndarray) -> None:
        n = len(episode)
        change = np.flatnonzero(np.diff(episode)) + 1
        starts, ends = np.r_[0, change], np.r_[change, n]
        lengths = ends - starts
        self.start = torch.as_tensor(np.repeat(starts, lengths))
        self.end = torch.as_tensor(np.repeat(ends, lengths))

    def __call__(self, idx: torch.Tensor, offsets: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        raw = idx[:, None] + torch.as_tensor(offsets)[None, :]
        lo, hi = self.start[idx][:, None], self.end[idx][:, None] - 1
        return torch.minimum(torch.maximum(raw, lo), hi), (raw < lo) | (raw > hi)


def _floored(stats: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Dataset statistics with every observation std raised to at least :data:`STD_FLOOR`."""
    return {
        key: {**value, "std": np.maximum(np.asarray(value["std"]), STD_FLOOR)}
        if key.startswith("observation.")
        else value
        for key, value in stats.items()
    }


def _stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Normalizer statistics (mean, std, min, max per channel) of ``(N, k)`` samples."""
    return {"mean": values.mean(0), "std": values.std(0), "min": values.min(0), "max": values.max(0)}


class Trainer(NamedTuple):
    """A model with its loss on a mini-batch of frame indices, its saver, the model behind the policy
    protocol, and ``set_frames`` to train on new frames (DAgger's aggregate) with the same statistics."""

    model: torch.nn.Module
    loss: Callable[[torch.Tensor], torch.Tensor]
    save: Callable[[Path], None]
    policy: Callable[[], Policy]
    set_frames: Callable[[dict[str, np.ndarray]], None]


def lerobot_trainer(policy_kind: str, ds, frames: dict[str, np.ndarray], s: TrainSettings) -> Trainer:
    """A LeRobot policy trained on the frames; normalizer statistics from the first frames.

    With ``s.task_features`` the preprocessor starts with
    :class:`~policies.push_features.PushTaskFeaturesStep` (``observation.environment_state`` = the task
    features); with ``s.gravity_residual`` the model learns ``τ − g(q) + s.joint_damping · M(q) q̇`` (N·m,
    the residual over the base controller) and the postprocessor ends with
    :class:`~policies.push_features.GravityCompensationStep`, which adds the base controller back.
    """
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

    from .lerobot import LeRobotPolicy
    from .push_expert import ArmModel
    from .push_features import (
        TASK_FEATURE_NAMES,
        GravityCompensationStep,
        PushTaskFeaturesStep,
        base_torques,
        task_features,
    )

    feats = dataset_to_policy_features(ds.meta.features)
    inputs = {k: feats[k] for k in (OBS_STATE, OBS_ENV_STATE)}
    stats = dict(ds.meta.stats)
    arm = ArmModel() if s.gravity_residual else None

    def targets(frames: dict[str, np.ndarray]) -> np.ndarray:
        if arm is None:
            return frames["action"]
        return frames["action"] - base_torques(arm, frames["state"], s.joint_damping)

    if s.task_features:
        inputs[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (len(TASK_FEATURE_NAMES),))
        env = task_features(torch.as_tensor(frames["state"])).numpy()
        stats[OBS_ENV_STATE] = _stats(env)
    labels = targets(frames)
    if s.gravity_residual:
        stats[ACTION] = _stats(labels)
    # Diffusion's sampler clips its actions to ±sample_clip std: labels beyond are clipped to that range.
    mean, std = (np.asarray(stats[ACTION][k], dtype=np.float64) for k in ("mean", "std"))
    reach = s.sample_clip * std if policy_kind == "diffusion" else np.inf
    cfg = lerobot_config(policy_kind, inputs, {ACTION: feats[ACTION]}, s)
    model = get_policy_class(cfg.type)(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=_floored(stats))
    if s.task_features:
        pre = dataclasses.replace(pre, steps=[PushTaskFeaturesStep(), *pre.steps])
    if s.gravity_residual:
        base = GravityCompensationStep(arm, damping=s.joint_damping)
        post = dataclasses.replace(post, steps=[*post.steps, base])
    obs_offsets, act_offsets = cfg.observation_delta_indices, cfg.action_delta_indices
    data: dict[str, Any] = {}

    def load(frames: dict[str, np.ndarray], labels: np.ndarray) -> None:
        data["states"] = torch.as_tensor(frames["state"], dtype=torch.float32)
        data["actions"] = torch.as_tensor(np.clip(labels, mean - reach, mean + reach), dtype=torch.float32)
        data["windows"] = _Windows(frames["episode"])

    def loss_fn(idx: torch.Tensor) -> torch.Tensor:
        states, windows = data["states"], data["windows"]
        x = states[idx] if obs_offsets is None else states[windows(idx, obs_offsets)[0]]
        a_idx, a_pad = windows(idx, act_offsets)
        batch = {OBS_STATE: x, OBS_ENV_STATE: x, ACTION: data["actions"][a_idx], "action_is_pad": a_pad}
        loss, _ = model.forward(pre(batch))
        return loss

    def save_fn(out: Path) -> None:
        model.save_pretrained(out)
        pre.save_pretrained(out)
        post.save_pretrained(out)

    load(frames, labels)
    return Trainer(
        model, loss_fn, save_fn, lambda: LeRobotPolicy(model, pre, post), lambda f: load(f, targets(f))
    )


def mlp_trainer(frames: dict[str, np.ndarray]) -> Trainer:
    from .mlp import MLP, MLPConfig, MLPPolicy

    model = MLP(MLPConfig(state_dim=frames["state"].shape[1], action_dim=frames["action"].shape[1]))
    model.set_stats(frames["state"], frames["action"])
    data: dict[str, torch.Tensor] = {}

    def set_frames(frames: dict[str, np.ndarray]) -> None:
        data["states"] = torch.as_tensor(frames["state"], dtype=torch.float32)
        data["actions"] = torch.as_tensor(frames["action"], dtype=torch.float32)

    set_frames(frames)
    return Trainer(
        model,
        lambda idx: model.loss(data["states"][idx], data["actions"][idx]),
        model.save_pretrained,
        lambda: MLPPolicy(model),
        set_frames,
    )


def _lr_factor(schedule: str, steps: int) -> Callable[[int], float]:
    """The learning-rate factor per optimizer step of ``schedule`` ("constant" or "cosine")."""
    if schedule == "constant":
        return lambda step: 1.0
    if schedule == "cosine":
        warmup = max(1, steps // 50)
        return lambda step: min(1.0, (step + 1) / warmup) * 0.5 * (1.0 + math.cos(math.pi * step / steps))
    raise ValueError(f"unknown lr schedule {schedule!r}; choose 'constant' or 'cosine'")


def optimize(
    model: torch.nn.Module,
    loss_fn: Callable[[torch.Tensor], torch.Tensor],
    n_frames: int,
    s: TrainSettings,
    steps: int,
    desc: str,
    progress: bool,
    first: int = 1,
    weights: np.ndarray | None = None,
    matmul: bool = True,
) -> list[tuple[int, float]]:
    """``steps`` AdamW steps on random mini-batches of frame indices (a fresh optimizer and learning-rate
    schedule); returns the loss log ``[(step, loss)]`` numbered from ``first``.

    Frames are drawn uniformly, or with ``weights`` (``(n_frames,)``, non-negative, relative) in
    proportion to their weight, with replacement. With ``s.ema_decay`` the model ends with the
    exponential moving average of its iterates (from the first; the loss log is the iterates'). With
    ``matmul`` the model's 1-D convolutions run as matrix products meanwhile (:mod:`policies.convolution`;
    False: PyTorch's own, the baseline of ``python -m sim.trainbench``)."""
    gen = torch.Generator().manual_seed(s.seed + first - 1)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=s.lr, fused=True)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_factor(s.lr_schedule, steps))
    p = None if weights is None else torch.as_tensor(weights, dtype=torch.float64)
    ema = None
    if s.ema_decay is not None:
        avg = torch.optim.swa_utils.get_ema_multi_avg_fn(s.ema_decay)
        ema = torch.optim.swa_utils.AveragedModel(model, multi_avg_fn=avg, use_buffers=True)
    model.train()
    losses: list[tuple[int, float]] = []
    bar = tqdm(range(first, first + steps), desc=desc, unit="step", disable=not progress)
    with matmul_convolutions(model) if matmul else contextlib.nullcontext():
        for step in bar:
            if p is None:
                idx = torch.randint(0, n_frames, (s.batch_size,), generator=gen)
            else:
                idx = torch.multinomial(p, s.batch_size, replacement=True, generator=gen)
            loss = loss_fn(idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if ema is not None:
                ema.update_parameters(model)
            value = float(loss.detach())
            losses.append((step, value))
            if step % 50 == 0 or step == first + steps - 1:
                bar.set_postfix(loss=f"{value:.4f}")
    if ema is not None:
        model.load_state_dict(ema.module.state_dict())
    model.eval()
    return losses
