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

The recipe (demo, model and optimisation settings per sim and policy) is :mod:`policies.recipes`, the
models and their optimizer loop :mod:`policies.trainers`, DAgger's rollouts and aggregate
:mod:`policies.dagger`; this module runs them and caches the checkpoints.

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
import os
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .base import Policy
from .dagger import DAGGER_SEED, aggregate, dagger, dagger_spec
from .demos import PLANTS, DemoSpec, collect_demos, expert_version, load_frames
from .recipes import POLICY_KINDS, TrainSettings, default_settings
from .trainers import lerobot_trainer, mlp_trainer, optimize

__all__ = [
    "ARTIFACTS",
    "checkpoint_dir",
    "DAGGER_SEED",
    "POLICY_KINDS",
    "TrainSettings",
    "aggregate",
    "dagger_spec",
    "default_settings",
    "demo_spec",
    "ensure_trained",
    "is_trained",
    "main",
    "probe",
    "settings_record",
    "task_feature_names",
    "train",
]

log = logging.getLogger(__name__)

PROBES = 8  # probe states stored in training.json
#: Where ``ensure_trained`` caches checkpoints: ``artifacts/policies/<sim>-<policy>/``.
ARTIFACTS = Path(os.environ.get("SAFETY_ARTIFACTS", "artifacts")) / "policies"
"""Trained checkpoints: ``$SAFETY_ARTIFACTS/policies`` (default ``artifacts/`` in the working directory)."""


def checkpoint_dir(sim: str, policy: str, root: str | Path | None = None) -> Path:
    """Where the cache keeps ``policy``'s checkpoint for ``sim``: ``root/<sim>-<policy>`` (default root
    :data:`ARTIFACTS`); ``policy`` ``demos`` names the demonstrations the sim's policies share."""
    return Path(root or ARTIFACTS) / f"{sim}-{policy}"


def demo_spec(sim: str, settings: TrainSettings) -> DemoSpec:
    """The demonstrations ``settings`` train on for ``sim`` (``sigma`` ``None``: the plant's DART noise)."""
    sigma = PLANTS[sim].sigma if settings.sigma is None else settings.sigma
    return DemoSpec(
        sim=sim,
        episodes=settings.episodes,
        steps=settings.episode_steps,
        sigma=sigma,
        seed=settings.seed,
        correlation=settings.noise_correlation,
    )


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
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "training.json").unlink(missing_ok=True)  # written last: a checkpoint is finished only then
    torch.manual_seed(s.seed)

    t0, c0 = time.perf_counter(), time.process_time()
    spec = demo_spec(sim, s)
    ds = collect_demos(spec, Path(dataset) if dataset else out / "dataset", env=env, progress=progress)
    frames = load_frames(ds)
    t_demos, c_demos = time.perf_counter() - t0, time.process_time() - c0

    trainer = mlp_trainer(frames) if policy == "mlp" else lerobot_trainer(policy, ds, frames, s)
    model = trainer.model
    n_params = sum(p.numel() for p in model.parameters())
    log.info("training %s on %s: %d params, %d frames", policy, sim, n_params, len(frames["state"]))
    desc = f"train {sim}-{policy}"
    t1, c1 = time.perf_counter(), time.process_time()
    losses = optimize(model, trainer.loss, len(frames["state"]), s, s.steps, desc, progress)
    frames, dagger_losses, rollout_seconds = dagger(
        trainer, frames, spec, s, out, env, progress, desc, len(losses) + 1
    )
    losses += dagger_losses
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
        "settings": settings_record(sim, s),
        "defaults": settings_record(sim, s) == settings_record(sim, default_settings(sim, policy)),
        "expert_version": expert_version(sim),
        "task_features": task_feature_names(s),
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


def settings_record(sim: str, settings: TrainSettings) -> dict[str, Any]:
    """The settings as ``training.json`` stores them (JSON values, ``sigma`` resolved to the plant's
    default when ``None``): the cache key of a checkpoint."""
    sigma = PLANTS[sim].sigma if settings.sigma is None else settings.sigma
    return json.loads(json.dumps({**asdict(settings), "sigma": sigma}))


def _recorded_settings(info: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's stored settings, fields added to :class:`TrainSettings` since it was trained filled
    with their defaults (a new field's default keeps the behaviour from before it existed)."""
    return {**json.loads(json.dumps(asdict(TrainSettings()))), **info["settings"]}


def task_feature_names(settings: TrainSettings) -> list[str] | None:
    """The task features a model trained with ``settings`` reads (:data:`policies.push_features.
    TASK_FEATURE_NAMES`), ``None`` without them: ``training.json`` records them, so a checkpoint of an
    older feature set is not reused."""
    if not settings.task_features:
        return None
    from .push_features import TASK_FEATURE_NAMES

    return list(TASK_FEATURE_NAMES)


def _trained_as(info: dict[str, Any], settings: TrainSettings) -> bool:
    """Whether the checkpoint of ``training.json`` ``info`` was trained with ``settings`` on the demos of
    today's expert (:func:`policies.demos.expert_version`) and reads today's task features
    (:func:`task_feature_names`); either not recorded reads as ``None``."""
    sim = info["sim"]
    same_settings = _recorded_settings(info) == settings_record(sim, settings)
    same_features = info.get("task_features") == task_feature_names(settings)
    return same_settings and same_features and info.get("expert_version") == expert_version(sim)


def is_trained(directory: str | Path) -> bool:
    """Whether ``directory`` holds a finished, current checkpoint.

    Finished: ``training.json`` is written last. Current: a checkpoint trained with the defaults of its
    sim and policy (``training.json``'s ``defaults``; checkpoints from before that record count as
    defaults) must still match today's :func:`default_settings` and expert version, so a changed recipe
    or expert law retrains the cached checkpoints instead of reusing them. A checkpoint trained with
    other settings is current as it is.
    """
    path = Path(directory) / "training.json"
    if not path.is_file():
        return False
    info = json.loads(path.read_text())
    if not info.get("defaults", True):
        return True
    return _trained_as(info, default_settings(info["sim"], info["policy"]))


def ensure_trained(sim: str, policy: str, root: str | Path = ARTIFACTS, **overrides: Any) -> Path:
    """The cached checkpoint ``root/<sim>-<policy>``, (re)trained unless it is finished and was trained
    with the requested settings (the defaults, with the ``overrides`` that are :class:`TrainSettings`
    fields; the others go to :func:`train`) on the demos of today's expert."""
    out = checkpoint_dir(sim, policy, root)
    fields = {f.name for f in dataclasses.fields(TrainSettings)}
    wanted = replace(default_settings(sim, policy), **{k: v for k, v in overrides.items() if k in fields})
    path = out / "training.json"
    if path.is_file():
        if _trained_as(json.loads(path.read_text()), wanted):
            return out
        log.warning(
            "the checkpoint in %s was trained with other settings or expert: retraining %s for %s",
            out,
            policy,
            sim,
        )
    else:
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
    p.add_argument("--ema-decay", type=float, help="keep an EMA of the weights with this decay per step")
    p.add_argument("--prediction-type", choices=("epsilon", "sample"), help="Diffusion: denoiser target")
    p.add_argument("--inference-steps", type=int, help="Diffusion: DDIM denoising steps per plan")
    p.add_argument("--obs-steps", type=int, help="Diffusion: observations per plan (n_obs_steps)")
    p.add_argument(
        "--sample-clip", type=float, help="Diffusion: sampler and label clip, action standard deviations"
    )
    p.add_argument("--unet-dims", type=int, nargs="+", help="Diffusion: U-Net channels per level (down_dims)")
    p.add_argument("--dagger-rounds", type=int, help="DAgger rounds after behaviour cloning (default 0)")
    p.add_argument("--dagger-episodes", type=int, help="learner rollouts per DAgger round")
    p.add_argument("--dagger-steps", type=int, help="optimizer steps after each DAgger round")
    p.add_argument("--rollout-weight", type=float, help="DAgger: draws of a rollout frame per demo frame's")
    p.add_argument(
        "--joint-damping",
        type=float,
        help="push task: the residual is over g(q) - d M(q) qdot, this joint damping d (1/s)",
    )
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
        "ema_decay",
        "dagger_rounds",
        "dagger_episodes",
        "dagger_steps",
        "prediction_type",
        "inference_steps",
        "obs_steps",
        "sample_clip",
        "unet_dims",
        "rollout_weight",
        "joint_damping",
    )
    overrides = {k: getattr(a, k) for k in keys if getattr(a, k) is not None}
    if "unet_dims" in overrides:
        overrides["unet_dims"] = tuple(overrides["unet_dims"])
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
