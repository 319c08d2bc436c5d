"""Running a benchmark matrix: episodes, training and the extras in a pool of worker processes, with a
progress bar, appending each finished episode to the record and rebuilding the report at the end.

Learned policies are trained first if their checkpoint is missing (``policies.train.ensure_trained``,
in a worker); re-running the same configuration resumes the newest unfinished run folder (episodes
already recorded are skipped, nothing is duplicated); workers exit when the parent dies
(:mod:`sim.bench.worker`).
"""

from __future__ import annotations

import concurrent.futures as cf
import datetime as dt
import json
import logging
import multiprocessing
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from policies import LEARNED
from sim.bench import report
from sim.bench.episode import run_episode
from sim.bench.matrix import CHECKPOINT_SIM, EpisodeSpec, RunConfig, config_hash
from sim.bench.record import (
    append_record,
    choose_run_dir,
    link_latest,
    load_episodes,
    repair,
    write_json,
)
from sim.bench.worker import init_worker

__all__ = ["blend_task", "pid_task", "run", "sweep_task"]

log = logging.getLogger(__name__)

TRAINING_ORDER = ("mlp", "act", "diffusion")  # per sim, in one worker: they share the demo dataset


def _train(sim: str, kinds: Sequence[str], root: str) -> dict[str, str]:
    """Ensure the checkpoints of ``kinds`` for ``sim`` (one demo dataset shared by all of them)."""
    import torch

    from policies.train import ensure_trained

    torch.set_num_threads(1)
    out = {}
    for kind in sorted(kinds, key=TRAINING_ORDER.index):
        path = ensure_trained(sim, kind, root=root, dataset=Path(root) / f"{sim}-demos", progress=False)
        out[kind] = str(path)
    return out


def pid_task(path: str) -> None:
    """Write the PID comparison (:func:`sim.bench.pid.compare`) to ``path``."""
    from sim.bench.pid import compare

    write_json(Path(path), compare())


def sweep_task(path: str) -> None:
    """Write the Q/R lab (:func:`sim.bench.sweep.sweep`) to ``path``."""
    from sim.bench.sweep import sweep

    write_json(Path(path), sweep())


def blend_task(path: str, jobs: int | None = 1) -> None:
    """Write the blend lab (:func:`sim.bench.blend.blend`, its episodes in ``blend/`` beside ``path``) to
    ``path``; ``jobs=1`` runs it in place (inside a benchmark worker), ``None`` on all cores."""
    from sim.bench.blend import blend

    write_json(Path(path), blend(Path(path).parent / "blend", jobs=jobs, progress=jobs != 1))


def run(
    cfg: RunConfig,
    out: Path | None = None,
    *,
    resume: Path | None = None,
    jobs: int | None = None,
    train: bool = True,
    artifacts: Path | None = None,
    extras: bool = True,
    progress: bool = True,
) -> tuple[Path, dict[str, Any]]:
    """Run (or resume) the matrix of ``cfg`` and rebuild the record; returns ``(run_dir, summary)``.

    ``resume`` continues a run folder with the configuration stored in it. ``artifacts`` is where
    checkpoints are cached (default ``artifacts/policies``); with ``train=False`` learned policies
    without one are skipped. ``extras`` also runs the PID comparison, the Q/R lab and the blend lab.
    """
    from policies.train import ARTIFACTS, is_trained

    if resume is not None:
        cfg = RunConfig.from_dict(json.loads((resume / "run.json").read_text())["config"])
    digest, material = config_hash(cfg)
    run_dir = choose_run_dir(digest, out, resume)
    run_dir.mkdir(parents=True, exist_ok=True)
    meta = run_dir / "run.json"
    if meta.exists():
        stored = json.loads(meta.read_text())
        if stored["config_hash"] != digest:
            raise SystemExit(
                f"{run_dir} holds a run of another configuration (hash {stored['config_hash'][:8]}, this one "
                f"{digest[:8]}): use --resume {run_dir} to continue it, or another --out"
            )
    else:
        write_json(
            meta,
            {
                "config": cfg.to_dict(),
                "config_hash": digest,
                "hashed": material,
                "created": dt.datetime.now(dt.UTC).isoformat(),
            },
        )
    link_latest(run_dir)

    root = Path(artifacts or ARTIFACTS)
    jsonl = run_dir / "episodes.jsonl"
    repair(run_dir)
    done = load_episodes(run_dir)
    todo = [e for e in cfg.episodes() if e.key not in done]
    owner = {e.sim: CHECKPOINT_SIM.get(e.sim, e.sim) for e in todo}  # whose checkpoints a sim runs
    needed: dict[str, list[str]] = {}
    for e in todo:
        if e.policy in LEARNED and e.policy not in needed.get(owner[e.sim], []):
            needed.setdefault(owner[e.sim], []).append(e.policy)
    untrained = {s for s in needed if not train or s in cfg.cached_only}
    missing = {(s, k) for s in untrained for k in needed[s] if not is_trained(root / f"{s}-{k}")}
    skipped = [e.key for e in todo if (owner[e.sim], e.policy) in missing]
    todo = [e for e in todo if (owner[e.sim], e.policy) not in missing]
    for s, k in sorted(missing):
        why = "--no-train" if not train else "the bench does not train it"
        log.warning("no checkpoint %s: skipping its episodes (%s)", root / f"{s}-{k}", why)
    log.info("%s: %d episodes done, %d to run", run_dir, len(done), len(todo))

    t0 = time.perf_counter()
    checkpoints = {(s, k): str(root / f"{s}-{k}") for s in needed for k in needed[s]}
    ctx = multiprocessing.get_context("spawn")
    interrupted = False
    trainable = {s: [k for k in ks if not is_trained(root / f"{s}-{k}")] for s, ks in needed.items()}
    trainable = {s: ks for s, ks in trainable.items() if ks and s not in untrained}
    with cf.ProcessPoolExecutor(
        max_workers=jobs or os.cpu_count() or 1,
        mp_context=ctx,
        initializer=init_worker,
        initargs=(os.getpid(),),
    ) as pool:
        pending: dict[cf.Future, tuple[str, Any]] = {}

        def submit(e: EpisodeSpec) -> None:
            ck = checkpoints.get((owner[e.sim], e.policy))
            fut = pool.submit(run_episode, e, str(run_dir), ck, cfg)
            pending[fut] = ("ep", e)

        def after_training(sim: str) -> list[EpisodeSpec]:
            return [e for e in todo if owner[e.sim] == sim and e.policy in LEARNED]

        for s, ks in trainable.items():
            pending[pool.submit(_train, s, ks, str(root))] = ("train", s)
        for name, task in (("pid", pid_task), ("sweep", sweep_task), ("blend", blend_task)) if extras else ():
            if not (run_dir / f"{name}.json").exists():
                pending[pool.submit(task, str(run_dir / f"{name}.json"))] = (name, None)
        for e in todo:
            if e.policy not in LEARNED or owner[e.sim] not in trainable:
                submit(e)
        bar = tqdm(total=len(todo), desc="episodes", unit="ep", disable=not progress, smoothing=0.05)
        try:
            while pending:
                finished, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for fut in finished:
                    kind, item = pending.pop(fut)
                    if kind == "ep":  # run_episode records its own errors: anything here is fatal
                        result = fut.result()
                        append_record(jsonl, result)
                        bar.update()
                        if result["error"]:
                            bar.write(f"evaluation error in {result['key']}: {result['error']}")
                    elif fut.exception() is not None:
                        log.error("%s %s failed: %s", kind, item or "", fut.exception())
                        if kind == "train":
                            skipped += [e.key for e in after_training(item)]
                            bar.total -= len(after_training(item))
                    elif kind == "train":
                        bar.write(f"trained {item}: {', '.join(fut.result())}")
                        for e in after_training(item):
                            submit(e)
                    else:
                        bar.write(f"{kind} written")
        except KeyboardInterrupt:
            interrupted = True
            bar.write("interrupted: finished episodes are kept; run the same command again to resume")
            pool.shutdown(wait=False, cancel_futures=True)
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        finally:
            bar.close()
    elapsed = time.perf_counter() - t0
    summary = report.build(run_dir, skipped=skipped, session_wall_s=elapsed, interrupted=interrupted)
    if interrupted:
        raise KeyboardInterrupt
    return run_dir, summary
