"""Behaviour cloning from DART expert demos: small LeRobot ACT / Diffusion, or a plain torch MLP, on CPU.

``safety-train --sim cartpole|arm|arm_push --policy act|diffusion|mlp --out DIR`` (or :func:`train`)
records the demos as a LeRobotDataset under ``DIR/dataset`` (reused when it matches), trains with a tqdm
progress bar, and writes to ``DIR``:

- LeRobot: ``config.json``, ``model.safetensors`` (``save_pretrained``) and the pre/post processor
  pipelines (``policy_preprocessor.json``, ``policy_postprocessor.json`` + their stats);
- MLP: ``mlp_config.json``, ``mlp.safetensors``;
- both: ``loss.csv`` (step, loss) and ``training.json`` (settings, timings, final loss, a probe of the
  trained model's actions at 8 demo states that a reloaded checkpoint must reproduce exactly, and with
  ``--eval N`` the unfiltered evaluation).

Training samples pre-stacked tensors (windows from ``cfg.observation_delta_indices`` /
``cfg.action_delta_indices``, clamped at episode edges with ``*_is_pad`` masks), which is ~3x faster
than the LeRobot DataLoader for these tiny models.

The push task's LeRobot policies see the task-relative features of :mod:`policies.push_features` as
``observation.environment_state`` and learn the torque residual ``τ − g(q)`` (N·m); their processors
compute both, so the saved pipeline still maps the raw 27-entry observation to absolute joint torques
(N·m). ``--dagger-rounds R`` adds DAgger (Ross et al. 2011) after behaviour cloning: each round rolls the
learned policy out with the demos' DART noise, labels every visited observation with the expert's
torque, aggregates, and trains on.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tqdm.auto import tqdm

from .base import Policy
from .demos import PLANTS, DemoSpec, collect_demos, load_frames

__all__ = [
    "ARTIFACTS",
    "POLICY_KINDS",
    "TrainSettings",
    "aggregate",
    "dagger_spec",
    "default_settings",
    "ensure_trained",
    "is_trained",
    "main",
    "probe",
    "train",
]

log = logging.getLogger(__name__)

POLICY_KINDS = ("act", "diffusion", "mlp")
PROBES = 8  # probe states stored in training.json
DAGGER_SEED = 100_000  # first reset seed of DAgger's rollouts (demos start at 0, evaluations at 1000)
#: Smallest observation std the LeRobot normalizers divide by, observation units (1 cm, 0.01 rad, …):
#: channels that barely vary in the demos (the push task's cube height, the tool's tilt: std ~1e-4)
#: would otherwise turn sub-millimetre deviations at run time into tens of standard deviations.
STD_FLOOR = 1e-2
#: Where ``ensure_trained`` caches checkpoints: ``artifacts/policies/<sim>-<policy>/``.
ARTIFACTS = Path(os.environ.get("SAFETY_ARTIFACTS", "artifacts")) / "policies"
"""Trained checkpoints: ``$SAFETY_ARTIFACTS/policies`` (default ``artifacts/`` in the working directory)."""


@dataclass(frozen=True)
class TrainSettings:
    """Demo and optimisation settings (defaults per sim/policy in :func:`default_settings`)."""

    episodes: int = 20  # demo episodes
    episode_steps: int = 1200  # control periods per demo episode
    sigma: float | tuple[float, ...] | None = None  # DART noise std (input units); None: the plant's default
    noise_correlation: float = 0.0  # DART noise autocorrelation per control period (0: white)
    steps: int = 3000  # optimizer steps
    batch_size: int = 64
    lr: float = 1e-3
    seed: int = 0
    n_action_steps: int | None = None  # LeRobot: chunk actions executed per plan (None: 10 ACT, 8 Diffusion)
    chunk_size: int | None = (
        None  # actions predicted per plan: ACT chunk_size (None: 10), Diffusion horizon (16)
    )
    prediction_type: str = "epsilon"  # Diffusion: what the denoiser predicts, "epsilon" (noise) or "sample"
    inference_steps: int = 10  # Diffusion: DDIM denoising steps per plan
    # DAgger: rounds of rollouts of the learned policy (with the DART noise), relabelled by the expert,
    # aggregated, then dagger_steps more optimizer steps on everything.
    dagger_rounds: int = 0
    dagger_episodes: int = 10
    dagger_steps: int = 2000
    lr_schedule: str = "constant"  # "constant", or "cosine": decay to 0 after a linear warm-up (2 % of steps)
    # Push task (LeRobot policies): observation.environment_state = the task-relative features of
    # policies.push_features, and the model's action = the torque residual τ − g(q) (N·m), g(q) added back
    # by the postprocessor at run time.
    task_features: bool = False
    gravity_residual: bool = False


#: Push demos: whole episodes, white DART noise at the plant's σ. (Correlated noise, ρ = 0.95 at 0.3 σ,
#: drifts the arm sideways as a biased learner does, but the MLP trained on it pushed 3/20 against 11/20.)
_PUSH_DEMOS: dict[str, Any] = {"episodes": 80, "episode_steps": 2400}

#: Push learning (LeRobot): the raw observation alone (tool, cube and target in the base frame) left ACT
#: at 5/20 and Diffusion at 0/20; the push-line features and the τ − g(q) residual bring ACT to 20/20.
_PUSH_LEARNING: dict[str, Any] = {**_PUSH_DEMOS, "task_features": True, "gravity_residual": True}

_DEFAULTS: dict[tuple[str, str], dict[str, Any]] = {
    ("cartpole", "act"): {},
    ("cartpole", "diffusion"): {"steps": 3000},
    ("cartpole", "mlp"): {"steps": 4000, "batch_size": 256},
    # The wrist joints are fast (closed-loop ω ≈ 50 rad/s on joint 7): an open-loop 10-step (42 ms)
    # chunk destabilizes them, so the arm's ACT re-plans every period and executes the first action.
    ("arm", "act"): {"episodes": 20, "episode_steps": 480, "n_action_steps": 1},
    ("arm", "diffusion"): {"episodes": 20, "episode_steps": 480},
    ("arm", "mlp"): {"episodes": 20, "episode_steps": 480, "steps": 4000, "batch_size": 256},
    # The push: whole 10 s episodes (approach, push, return, settle), the same fast wrist as the arm.
    ("arm_push", "act"): {**_PUSH_LEARNING, "steps": 12000, "n_action_steps": 1, "chunk_size": 1},
    # Diffusion: each label past the current one depends on DART noise not yet drawn, so a long horizon
    # is mostly irreducible loss (horizon 8, n_action_steps 4: 0/20, loss ~0.3 with either target);
    # horizon 4 (t−1 … t+2), re-planned every 2 periods, the denoiser predicting the clean sample: 5/20
    # (10000 steps: 1/20). It drifts into states the expert's demos rarely visit (low and misaligned, to
    # be lifted out of): one DAgger round of 8 rollouts, 5 DDIM steps: 7/20.
    ("arm_push", "diffusion"): {
        **_PUSH_LEARNING,
        "steps": 6000,
        "chunk_size": 4,
        "n_action_steps": 2,
        "prediction_type": "sample",
        "inference_steps": 5,
        "lr_schedule": "cosine",
        "dagger_rounds": 1,
        "dagger_episodes": 8,
        "dagger_steps": 3000,
    },
    ("arm_push", "mlp"): {**_PUSH_DEMOS, "steps": 8000, "batch_size": 256},
}


def default_settings(sim: str, policy: str) -> TrainSettings:
    """The defaults used by ``safety-train`` and the benchmark for ``sim`` and ``policy``."""
    return TrainSettings(**_DEFAULTS[(sim, policy)])


def _lerobot_config(policy: str, input_features: dict, output_features: dict, s: TrainSettings):
    """Small CPU configs (lerobot notes §1); ENV is normalized explicitly (it is not by default)."""
    from lerobot.configs.types import NormalizationMode

    nm = {
        "STATE": NormalizationMode.MEAN_STD,
        "ENV": NormalizationMode.MEAN_STD,
        "ACTION": NormalizationMode.MEAN_STD,
    }
    common = dict(input_features=input_features, output_features=output_features, device="cpu")
    if policy == "act":
        from lerobot.policies.act.configuration_act import ACTConfig

        return ACTConfig(
            chunk_size=s.chunk_size or 10,
            n_action_steps=s.n_action_steps or 10,
            dim_model=64,
            n_heads=4,
            dim_feedforward=256,
            n_encoder_layers=2,
            n_decoder_layers=1,
            n_vae_encoder_layers=1,
            latent_dim=16,
            use_vae=False,
            dropout=0.0,
            normalization_mapping=nm,
            **common,
        )
    if policy == "diffusion":
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

        return DiffusionConfig(
            n_obs_steps=2,
            horizon=s.chunk_size or 16,
            n_action_steps=s.n_action_steps or 8,
            down_dims=(64, 128),
            kernel_size=3,
            n_groups=8,
            diffusion_step_embed_dim=32,
            noise_scheduler_type="DDIM",
            num_train_timesteps=100,
            num_inference_steps=s.inference_steps,
            prediction_type=s.prediction_type,
            # The sampler clips every denoising step to ±clip_sample_range (default 1: MEAN_STD actions
            # would be clipped at ±1 std). MIN_MAX fits [-1, 1] but the push's rare transients stretch the
            # range to ~10 std (joint 1: ±27 N·m, std 2.5 N·m): MEAN_STD, clipped at 5 std, resolves more.
            normalization_mapping=nm,
            clip_sample_range=5.0,
            **common,
        )
    raise ValueError(f"unknown LeRobot policy {policy!r}")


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


class _Trainer(NamedTuple):
    """A model with its loss on a mini-batch of frame indices, its saver, the model behind the policy
    protocol, and ``set_frames`` to train on new frames (DAgger's aggregate) with the same statistics."""

    model: torch.nn.Module
    loss: Callable[[torch.Tensor], torch.Tensor]
    save: Callable[[Path], None]
    policy: Callable[[], Policy]
    set_frames: Callable[[dict[str, np.ndarray]], None]


def _lerobot_trainer(policy_kind: str, ds, frames: dict[str, np.ndarray], s: TrainSettings) -> _Trainer:
    """A LeRobot policy trained on the frames; normalizer statistics from the first frames.

    With ``s.task_features`` the preprocessor starts with
    :class:`~policies.push_features.PushTaskFeaturesStep` (``observation.environment_state`` = the task
    features); with ``s.gravity_residual`` the model learns ``τ − g(q)`` (N·m) and the postprocessor ends
    with :class:`~policies.push_features.GravityCompensationStep`.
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
        gravity_torques,
        task_features,
    )

    feats = dataset_to_policy_features(ds.meta.features)
    inputs = {k: feats[k] for k in (OBS_STATE, OBS_ENV_STATE)}
    stats = dict(ds.meta.stats)
    arm = ArmModel() if s.gravity_residual else None

    def targets(frames: dict[str, np.ndarray]) -> np.ndarray:
        if arm is None:
            return frames["action"]
        return frames["action"] - gravity_torques(arm, frames["state"])

    if s.task_features:
        inputs[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (len(TASK_FEATURE_NAMES),))
        env = task_features(torch.as_tensor(frames["state"])).numpy()
        stats[OBS_ENV_STATE] = _stats(env)
    if s.gravity_residual:
        stats[ACTION] = _stats(targets(frames))
    cfg = _lerobot_config(policy_kind, inputs, {ACTION: feats[ACTION]}, s)
    model = get_policy_class(cfg.type)(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=_floored(stats))
    if s.task_features:
        pre = dataclasses.replace(pre, steps=[PushTaskFeaturesStep(), *pre.steps])
    if s.gravity_residual:
        post = dataclasses.replace(post, steps=[*post.steps, GravityCompensationStep(arm)])
    obs_offsets, act_offsets = cfg.observation_delta_indices, cfg.action_delta_indices
    data: dict[str, Any] = {}

    def set_frames(frames: dict[str, np.ndarray]) -> None:
        data["states"] = torch.as_tensor(frames["state"], dtype=torch.float32)
        data["actions"] = torch.as_tensor(targets(frames), dtype=torch.float32)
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

    set_frames(frames)
    return _Trainer(model, loss_fn, save_fn, lambda: LeRobotPolicy(model, pre, post), set_frames)


def _mlp_trainer(frames: dict[str, np.ndarray]) -> _Trainer:
    from .mlp import MLP, MLPConfig, MLPPolicy

    model = MLP(MLPConfig(state_dim=frames["state"].shape[1], action_dim=frames["action"].shape[1]))
    model.set_stats(frames["state"], frames["action"])
    data: dict[str, torch.Tensor] = {}

    def set_frames(frames: dict[str, np.ndarray]) -> None:
        data["states"] = torch.as_tensor(frames["state"], dtype=torch.float32)
        data["actions"] = torch.as_tensor(frames["action"], dtype=torch.float32)

    set_frames(frames)
    return _Trainer(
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


def _optimize(
    model: torch.nn.Module,
    loss_fn: Callable[[torch.Tensor], torch.Tensor],
    n_frames: int,
    s: TrainSettings,
    steps: int,
    desc: str,
    progress: bool,
    first: int = 1,
) -> list[tuple[int, float]]:
    """``steps`` AdamW steps on random mini-batches of frame indices (a fresh optimizer and learning-rate
    schedule); returns the loss log ``[(step, loss)]`` numbered from ``first``."""
    gen = torch.Generator().manual_seed(s.seed + first - 1)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=s.lr, fused=True)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_factor(s.lr_schedule, steps))
    model.train()
    losses: list[tuple[int, float]] = []
    bar = tqdm(range(first, first + steps), desc=desc, unit="step", disable=not progress)
    for step in bar:
        idx = torch.randint(0, n_frames, (s.batch_size,), generator=gen)
        loss = loss_fn(idx)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        value = float(loss.detach())
        losses.append((step, value))
        if step % 50 == 0 or step == first + steps - 1:
            bar.set_postfix(loss=f"{value:.4f}")
    model.eval()
    return losses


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


def train(
    sim: str,
    policy: str,
    out: str | Path,
    settings: TrainSettings | None = None,
    dataset: str | Path | None = None,
    env=None,
    progress: bool = True,
    **overrides: Any,
) -> Path:
    """Collect demos (or reuse ``dataset``), train ``policy`` for ``sim``, save everything to ``out``.

    ``overrides`` replace single fields of ``settings`` (default :func:`default_settings`), e.g.
    ``steps=50, episodes=2``. Seeds torch's global RNG with ``settings.seed`` (weight init). Returns ``out``.
    """
    if sim not in PLANTS:
        raise ValueError(f"unknown sim {sim!r}; choose from {sorted(PLANTS)}")
    if policy not in POLICY_KINDS:
        raise ValueError(f"unknown policy {policy!r}; choose from {POLICY_KINDS}")
    s = replace(settings or default_settings(sim, policy), **overrides)
    sigma = PLANTS[sim].sigma if s.sigma is None else s.sigma
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(s.seed)

    t0, c0 = time.perf_counter(), time.process_time()
    spec = DemoSpec(
        sim=sim,
        episodes=s.episodes,
        steps=s.episode_steps,
        sigma=sigma,
        seed=s.seed,
        correlation=s.noise_correlation,
    )
    ds = collect_demos(spec, Path(dataset) if dataset else out / "dataset", env=env, progress=progress)
    frames = load_frames(ds)
    t_demos, c_demos = time.perf_counter() - t0, time.process_time() - c0

    trainer = _mlp_trainer(frames) if policy == "mlp" else _lerobot_trainer(policy, ds, frames, s)
    model = trainer.model
    n_params = sum(p.numel() for p in model.parameters())
    log.info("training %s on %s: %d params, %d frames", policy, sim, n_params, len(frames["state"]))
    desc = f"train {sim}-{policy}"
    t1, c1 = time.perf_counter(), time.process_time()
    losses = _optimize(model, trainer.loss, len(frames["state"]), s, s.steps, desc, progress)
    rollout_seconds = 0.0
    for r in range(1, s.dagger_rounds + 1):
        t2 = time.perf_counter()
        rollouts = collect_demos(
            dagger_spec(spec, r, s.dagger_episodes),
            out / f"dagger-{r}",
            env=env,
            progress=progress,
            actor=trainer.policy(),
        )
        rollout_seconds += time.perf_counter() - t2
        frames = aggregate(frames, load_frames(rollouts))
        trainer.set_frames(frames)
        log.info("DAgger round %d: %d frames", r, len(frames["state"]))
        n = len(frames["state"])
        losses += _optimize(
            model, trainer.loss, n, s, s.dagger_steps, f"{desc} dagger {r}", progress, len(losses) + 1
        )
    t_train, c_train = time.perf_counter() - t1, time.process_time() - c1

    trainer.save(out)
    probe_states = frames["state"][np.linspace(0, len(frames["state"]) - 1, PROBES).astype(int)]
    with (out / "loss.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "loss"])
        w.writerows(losses)
    info = {
        "sim": sim,
        "policy": policy,
        "config": PLANTS[sim].config,
        "settings": {**asdict(s), "sigma": sigma},
        "dataset": str(ds.root),
        "frames": len(frames["state"]),
        "parameters": n_params,
        "torch_threads": torch.get_num_threads(),
        "demo_seconds": round(t_demos, 2),  # wall clock (0 when a matching dataset was reused)
        "demo_cpu_seconds": round(c_demos, 2),
        "train_seconds": round(t_train, 2),  # wall clock, DAgger rounds included
        "dagger_rollout_seconds": round(rollout_seconds, 2),  # wall clock, part of train_seconds
        "train_cpu_seconds": round(c_train, 2),  # process CPU time (wall time on shared cores varies)
        "final_loss": float(np.mean([v for _, v in losses[-50:]])),
        "probe": {"states": probe_states.tolist(), "actions": probe(trainer.policy(), probe_states).tolist()},
    }
    (out / "training.json").write_text(json.dumps(info, indent=2))
    log.info("saved %s (train %.1f s, final loss %.4g)", out, t_train, info["final_loss"])
    return out


def probe(policy: Policy, states: np.ndarray) -> np.ndarray:
    """The first action of ``policy`` at each state after ``reset(seed=0)``: a fingerprint stored in
    ``training.json`` at training time, so a reloaded checkpoint can be checked (it must match exactly)."""
    out = []
    for x in states:
        policy.reset(seed=0)
        out.append(policy.act(x))
    return np.array(out)


class _Timed:
    """A policy whose ``act`` calls are timed (wall clock, per call)."""

    def __init__(self, policy: Policy) -> None:
        self.policy, self.name, self.seconds = policy, policy.name, []

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed=seed)

    def act(self, state: np.ndarray) -> np.ndarray:
        t = time.perf_counter()
        u = self.policy.act(state)
        self.seconds.append(time.perf_counter() - t)
        return u

    def summary(self) -> dict[str, float]:
        """Milliseconds per ``act``: mean, median, p99."""
        ms = 1e3 * np.asarray(self.seconds)
        return {"mean": float(ms.mean()), "median": float(np.median(ms)), "p99": float(np.quantile(ms, 0.99))}


def is_trained(directory: str | Path) -> bool:
    """Whether ``directory`` holds a finished checkpoint (``training.json`` is written last)."""
    return (Path(directory) / "training.json").is_file()


def ensure_trained(sim: str, policy: str, root: str | Path = ARTIFACTS, **overrides: Any) -> Path:
    """The cached checkpoint ``root/<sim>-<policy>``, trained with the defaults if missing."""
    out = Path(root) / f"{sim}-{policy}"
    if not is_trained(out):
        log.info("no checkpoint in %s: training %s for %s", out, policy, sim)
        train(sim, policy, out, **overrides)
    return out


def main(argv: list[str] | None = None) -> int:
    """``safety-train``: train a policy, optionally evaluate it without the filter."""
    p = argparse.ArgumentParser(prog="safety-train", description=__doc__.split("\n\n")[0])
    p.add_argument("--sim", choices=sorted(PLANTS), required=True)
    p.add_argument("--policy", choices=POLICY_KINDS, required=True)
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--steps", type=int, help="optimizer steps")
    p.add_argument("--episodes", type=int, help="demo episodes")
    p.add_argument("--episode-steps", type=int, help="control periods per demo episode")
    p.add_argument("--sigma", type=float, help="DART noise std, input units (same on every input)")
    p.add_argument("--noise-correlation", type=float, help="DART noise autocorrelation per period, [0, 1)")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--n-action-steps", type=int, help="LeRobot: chunk actions executed per plan")
    p.add_argument(
        "--chunk-size", type=int, help="actions predicted per plan (ACT chunk size, Diffusion horizon)"
    )
    p.add_argument("--lr-schedule", choices=("constant", "cosine"))
    p.add_argument("--prediction-type", choices=("epsilon", "sample"), help="Diffusion: denoiser target")
    p.add_argument("--inference-steps", type=int, help="Diffusion: DDIM denoising steps per plan")
    p.add_argument("--dagger-rounds", type=int, help="DAgger rounds after behaviour cloning (default 0)")
    p.add_argument("--dagger-episodes", type=int, help="learner rollouts per DAgger round")
    p.add_argument("--dagger-steps", type=int, help="optimizer steps after each DAgger round")
    p.add_argument("--dataset", type=Path, help="demo dataset directory (default OUT/dataset)")
    p.add_argument(
        "--threads", type=int, default=1, help="torch threads (default 1: on shared cores 2 threads spin)"
    )
    p.add_argument("--eval", type=int, default=0, metavar="N", help="then run N seeded episodes unfiltered")
    p.add_argument("-v", "--verbose", action="store_true")
    a = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )
    torch.set_num_threads(a.threads)
    keys = (
        "steps",
        "episodes",
        "episode_steps",
        "sigma",
        "noise_correlation",
        "batch_size",
        "lr",
        "seed",
        "n_action_steps",
        "chunk_size",
        "lr_schedule",
        "dagger_rounds",
        "dagger_episodes",
        "dagger_steps",
        "prediction_type",
        "inference_steps",
    )
    overrides = {k: getattr(a, k) for k in keys if getattr(a, k) is not None}
    out = train(a.sim, a.policy, a.out, dataset=a.dataset, **overrides)
    info = json.loads((out / "training.json").read_text())
    print(
        f"saved {out}: {info['parameters']} parameters, {info['frames']} frames, "
        f"demos {info['demo_seconds']} s, training {info['train_seconds']} s, "
        f"final loss {info['final_loss']:.4g}"
    )
    if a.eval:
        from .checkpoint import load_policy
        from .rollout import evaluate

        timed = _Timed(load_policy(out))
        summary = evaluate(a.sim, timed, episodes=a.eval)
        summary["act_ms"] = timed.summary()
        info["evaluation"] = summary
        (out / "training.json").write_text(json.dumps(info, indent=2))
        print(
            f"unfiltered: {summary['successes']}/{summary['episodes']} episodes {summary['criterion']}; "
            f"act() mean {summary['act_ms']['mean']:.2f} ms, p99 {summary['act_ms']['p99']:.2f} ms per step"
        )
    return 0
