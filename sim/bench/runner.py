"""Running a benchmark matrix: training, episodes and the extras in one pool of worker processes, with a
progress bar, appending each finished episode to the record and rebuilding the report at the end.

The runner keeps at most one task per worker in flight and picks the next one from a :class:`Schedule`:

- learned policies without a current checkpoint are trained first, one thread each
  (``policies.train.ensure_trained``): a plant's demonstrations first, then its kinds side by side, in
  :data:`TRAINING_ORDER` where workers are short (the kinds with the first kind's demo settings share its
  dataset, any other records its own), the plant whose first kind comes earliest first: the push task's
  demonstrations and Diffusion are the critical path of a run from an empty cache;
- an episode of a learned policy waits for its checkpoint and goes first once it is trained; every other
  episode (and the extras) fills the other workers meanwhile, in the matrix's order;
- an unfiltered (``off``) episode runs after its filtered (``on``) twin, and if that one's filter passed
  every command it stands for it (:func:`sim.bench.episode.stands_for_unfiltered`): the unfiltered
  episode is recorded as its copy (:func:`sim.bench.record.copy_of`), not run;
- the blend lab's episodes (:mod:`sim.bench.blend`) are tasks like the matrix's, with the run's initial
  spreads, recorded in ``blend/episodes.jsonl``; those at the config's own threshold that the matrix also
  runs are run once and recorded for both, and each policy's and seed's run in increasing threshold, one
  after the other, so that one that never fell back on deviation stands for those above it (recorded as its
  copies, not run: :class:`_Lab`); ``blend.json`` is written when the last one is in.

Re-running the same configuration resumes the newest unfinished run folder (episodes already recorded
are skipped, nothing is duplicated); workers exit when the parent dies (:mod:`sim.bench.worker`).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import datetime as dt
import heapq
import itertools
import json
import logging
import multiprocessing
import os
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from policies import LEARNED
from sim.bench import blend, report
from sim.bench.episode import run_episode, stands_for_unfiltered
from sim.bench.matrix import CHECKPOINT_SIM, EpisodeSpec, RunConfig, config_hash
from sim.bench.record import (
    append_record,
    choose_run_dir,
    copy_of,
    link_latest,
    load_episodes,
    repair,
    write_json,
)
from sim.bench.worker import init_worker

__all__ = ["TRAINING_ORDER", "Schedule", "Task", "blend_task", "pid_task", "run", "sweep_task"]

log = logging.getLogger(__name__)

TRAINING_ORDER = ("diffusion", "act", "mlp")
"""Learned kinds, longest training first (push task, one thread: Diffusion ~850 s, ACT with its DAgger
rounds ~275 s; the MLPs seconds)."""

DEMOS = "demos"
"""The item of a plant's demonstrations in the schedule, ``(sim, DEMOS)``: its training tasks wait for it."""

TRAIN, LEARNED_EPISODE, OTHER = 0, 1, 2
"""Ranks of :class:`Schedule` (lowest first): training, episodes of a learned policy, everything else."""

Checkpoint = tuple[str, str]
"""``(plant whose checkpoint it is, learned kind)``."""


@dataclass(frozen=True)
class Task:
    """One call in a worker: ``fn(*args)``; ``kind`` says what its result is (``train``, ``episode``,
    ``blend`` for a blend-lab episode, ``pid``, ``sweep``), ``item`` what it is for (the checkpoint, the
    episode)."""

    kind: str
    item: Any
    fn: Callable[..., Any]
    args: tuple[Any, ...]


class Schedule:
    """Which task goes to the pool next: the ready ones by rank (:data:`TRAIN`, :data:`LEARNED_EPISODE`,
    :data:`OTHER`), then in the order added; a task added ``after`` an item (a checkpoint, a task's item)
    waits until the item is done (:meth:`release`: a checkpoint trained, a lab episode finished) or will not
    be (:meth:`drop`: a training failed)."""

    def __init__(self) -> None:
        self._ready: list[tuple[int, int, Task]] = []
        self._waiting: dict[Any, list[tuple[int, Task]]] = defaultdict(list)
        self._order = itertools.count()

    def add(self, task: Task, rank: int, after: Any = None) -> None:
        """Queue ``task`` at ``rank``, ready now or once ``after`` is released."""
        if after is None:
            heapq.heappush(self._ready, (rank, next(self._order), task))
        else:
            self._waiting[after].append((rank, task))

    def release(self, item: Any) -> None:
        """``item`` is done: the tasks waiting for it are ready."""
        for rank, task in self._waiting.pop(item, []):
            self.add(task, rank)

    def drop(self, item: Any) -> list[Task]:
        """``item`` will not be done: remove and return the tasks waiting for it, and those waiting for
        theirs (a waiting training's checkpoint, a lab episode's successor)."""
        dropped = [task for _, task in self._waiting.pop(item, [])]
        return dropped + [t for task in dropped for t in self.drop(task.item)]

    def pop(self) -> Task | None:
        """The next ready task, or ``None`` if none is ready."""
        return heapq.heappop(self._ready)[2] if self._ready else None

    def waiting(self) -> int:
        """How many tasks wait for an item."""
        return sum(len(v) for v in self._waiting.values())


def _demos(sim: str, kind: str, root: str) -> dict[str, Any]:
    """Record (or reuse) the demonstrations of ``kind``'s default settings for ``sim`` in
    ``root/<sim>-demos``, the dataset its kinds share; returns its folder and the wall and CPU time it took
    (s), which the run keeps in ``demos.json``."""
    from policies.demos import collect_demos
    from policies.train import checkpoint_dir, default_settings, demo_spec

    folder = checkpoint_dir(sim, DEMOS, root)
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    collect_demos(demo_spec(sim, default_settings(sim, kind)), folder, progress=False)
    return {
        "folder": str(folder),
        "wall_s": time.perf_counter() - t_wall,
        "cpu_s": time.process_time() - t_cpu,
    }


def _train(sim: str, kind: str, root: str, shared: bool) -> str:
    """Ensure the checkpoint of ``kind`` for ``sim``, on the shared demonstrations (``shared``:
    ``root/<sim>-demos``, recorded by :func:`_demos`) or on its own (in its checkpoint folder), torch on one
    thread; returns its folder."""
    import torch

    from policies.train import checkpoint_dir, ensure_trained

    torch.set_num_threads(1)
    dataset = checkpoint_dir(sim, DEMOS, root) if shared else None
    return str(ensure_trained(sim, kind, root=root, dataset=dataset, progress=False))


def pid_task(path: str) -> None:
    """Write the PID comparison (:func:`sim.bench.pid.compare`) to ``path``."""
    from sim.bench.pid import compare

    write_json(Path(path), compare())


def sweep_task(path: str) -> None:
    """Write the Q/R lab (:func:`sim.bench.sweep.sweep`) to ``path``."""
    from sim.bench.sweep import sweep

    write_json(Path(path), sweep())


def blend_task(path: str) -> None:
    """Write the blend lab alone (:func:`sim.bench.blend.blend` on all cores, its episodes in ``blend/``
    beside ``path``) to ``path``."""
    write_json(Path(path), blend.blend(Path(path).parent / "blend", jobs=None))


def _plan_training(
    needed: set[Checkpoint], root: Path, train: bool
) -> tuple[dict[str, list[str]], set[Checkpoint]]:
    """The kinds to train per plant (the ``needed`` checkpoints without a current one in ``root``) in
    :data:`TRAINING_ORDER`, the plant whose first kind comes earliest first; with ``train=False`` none,
    and those missing checkpoints are returned instead (their episodes are skipped). The first kind's
    demo settings are the plant's shared demonstrations (:func:`_demos`)."""
    from policies.train import checkpoint_dir, is_trained

    missing = {ck for ck in needed if not is_trained(checkpoint_dir(*ck, root))}
    if not train:
        return {}, missing
    kinds: dict[str, list[str]] = defaultdict(list)
    for sim, kind in sorted(missing, key=lambda ck: (TRAINING_ORDER.index(ck[1]), ck[0])):
        kinds[sim].append(kind)
    return dict(kinds), set()


def _filtered(e: EpisodeSpec) -> EpisodeSpec:
    """The filtered twin of an unfiltered (``off``) episode, which runs first and may stand for it
    (:func:`sim.bench.episode.stands_for_unfiltered`)."""
    return dataclasses.replace(e, filter="on")


def _checkpoint(e: EpisodeSpec) -> Checkpoint | None:
    """The checkpoint an episode runs (a learned policy's: its plant's, or :data:`CHECKPOINT_SIM`'s)."""
    return (CHECKPOINT_SIM.get(e.sim, e.sim), e.policy) if e.policy in LEARNED else None


def _open(cfg: RunConfig, out: Path | None, resume: Path | None) -> tuple[RunConfig, Path]:
    """The run's configuration (``resume``'s stored one) and folder, ``run.json`` written or checked
    against the configuration's hash."""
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
        created = dt.datetime.now(dt.UTC).isoformat()
        write_json(
            meta, {"config": cfg.to_dict(), "config_hash": digest, "hashed": material, "created": created}
        )
    link_latest(run_dir)
    return cfg, run_dir


class _Lab:
    """The blend lab inside a run: its episodes (the expert, the matrix's learned push policies and any
    other cached one, the stress policy), those recorded in ``blend/``, and ``blend.json`` once all are in.

    A lab episode at the config's own threshold that the matrix also runs (:func:`sim.bench.blend.twin`:
    the same spec, run with the run's initial spreads) is not run twice: ``twins`` maps the matrix
    episode's key to it, and :meth:`matrix_record` records the matrix's result for the lab as well.
    Nor is one that a finished episode of its policy and seed at a threshold no higher stands for
    (:func:`sim.bench.blend.covers`: it never fell back on deviation): :meth:`chains` orders each policy's
    and seed's episodes by threshold, each to run after the one before, and :meth:`resolve` records such
    an episode as that one's copy instead (``twin_of`` names it; its trace is that episode's)."""

    def __init__(self, cfg: RunConfig, run_dir: Path, root: Path, matrix_done: dict[str, Any]) -> None:
        """``matrix_done``: the matrix's records so far (a resumed run's twins may be among them)."""
        from sim.bench.filters import raw_config

        self.dir, self.path = run_dir / "blend", run_dir / "blend.json"
        learned = [k for k in blend.NOMINAL[1:] if k in cfg.policies.get(blend.SIM, ())]
        cached = [k for k in blend.cached_policies(root) if k in blend.NOMINAL[1:] and k not in learned]
        self.episodes = (
            [] if self.path.exists() else blend.specs([blend.NOMINAL[0], *learned, *cached, blend.STRESS])
        )
        repair(self.dir)
        keys = {e.key for e in self.episodes}
        self.records = [r for k, r in load_episodes(self.dir).items() if k in keys]
        done = {r["key"] for r in self.records}
        self.own = raw_config(blend.SIM, {})["fallback"]["threshold"]
        matrix = {e.key: e for e in cfg.episodes()}
        twins = ((blend.twin(e, self.own), e) for e in self.episodes if e.key not in done)
        self.twins = {t.key: e for t, e in twins if matrix.get(t.key) == t}  # the same length too
        self.todo = [e for e in self.episodes if e.key not in done and e not in self.twins.values()]
        self.left = len(self.episodes) - len(done)
        # the finished episodes that may stand for others: (policy, seed) -> [(threshold, record, trace)]
        self._finished: dict[tuple[str, int], list[tuple[float, dict[str, Any], str]]] = defaultdict(list)
        by_key = {e.key: e for e in self.episodes}
        for r in self.records:
            self._keep(by_key[r["key"]], r)
        for key in [k for k in self.twins if k in matrix_done]:  # resumed: in the matrix, not yet in the lab
            self.matrix_record(matrix_done[key], key)

    def chains(self) -> list[list[EpisodeSpec]]:
        """The episodes to run, per policy and seed, in increasing threshold: each runs after the one before
        (the runner's schedule), so that a finished one may stand for those after it."""
        chains: dict[tuple[str, int], list[EpisodeSpec]] = defaultdict(list)
        for e in self.todo:
            chains[(e.policy, e.seed)].append(e)
        return [sorted(c, key=lambda e: dict(e.overrides)["fallback.threshold"]) for c in chains.values()]

    def _keep(self, spec: EpisodeSpec, record: dict[str, Any], trace: str | None = None) -> None:
        threshold = dict(spec.overrides).get("fallback.threshold", self.own)
        self._finished[(spec.policy, spec.seed)].append((threshold, record, trace or record["trace"]))

    def resolve(self, spec: EpisodeSpec) -> bool:
        """If a finished episode stands for ``spec`` (class docstring), record ``spec`` as its copy: True."""
        for threshold, record, trace in self._finished[(spec.policy, spec.seed)]:
            if blend.covers(record, threshold, spec):
                self.add(copy_of(record, spec, trace))
                return True
        return False

    def matrix_record(self, record: dict[str, Any] | None, key: str) -> None:
        """The matrix episode ``key`` finished (``record``) or was dropped (``None``): if it is a lab
        episode's twin, that episode is in too (the record re-keyed, its trace the matrix's)."""
        e = self.twins.pop(key, None)
        if e is None:
            return
        if record is not None:
            trace = os.path.relpath(Path(self.dir).parent / record["trace"], self.dir)
            self._keep(e, record, trace)
            record = copy_of(record, e, trace)
        self.add(record)

    def add(self, record: dict[str, Any] | None, spec: EpisodeSpec | None = None) -> None:
        """One of its episodes finished (``record``; ``spec``: one it ran, which may stand for others) or
        was dropped (``None``); the last one writes ``blend.json``."""
        if record is not None:
            self.dir.mkdir(exist_ok=True)
            append_record(self.dir / "episodes.jsonl", record)
            self.records.append(record)
            if spec is not None:
                self._keep(spec, record)
        self.left -= 1
        self.finish()

    def finish(self) -> None:
        """Write ``blend.json`` if every episode is in and it is not written yet."""
        if self.episodes and not self.left and not self.path.exists():
            write_json(self.path, blend.result(self.episodes, self.records))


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
    checkpoints are cached (default ``artifacts/policies``); learned policies without a current one are
    trained there first, or with ``train=False`` their episodes are skipped. ``extras`` also runs the
    PID comparison, the Q/R lab and the blend lab. ``jobs`` worker processes (default: the cores).
    """
    from policies.train import ARTIFACTS, checkpoint_dir, default_settings, demo_spec

    cfg, run_dir = _open(cfg, out, resume)
    root = Path(artifacts or ARTIFACTS)
    repair(run_dir)
    done = load_episodes(run_dir)
    todo = [e for e in cfg.episodes() if e.key not in done]
    lab = _Lab(cfg, run_dir, root, done) if extras else None
    needed = {ck for e in todo + (lab.todo if lab else []) if (ck := _checkpoint(e))}
    training, missing = _plan_training(needed, root, train)
    for ck in sorted(missing):
        log.warning("no checkpoint %s: skipping its episodes (--no-train)", checkpoint_dir(*ck, root))
    skipped = [e.key for e in todo if _checkpoint(e) in missing]
    log.info(
        "%s: %d episodes done, %d to run, training %s", run_dir, len(done), len(todo), training or "none"
    )

    schedule = Schedule()
    pending = {(s, k) for s, kinds in training.items() for k in kinds}
    for s, kinds in training.items():  # the demonstrations, then every kind at once
        schedule.add(Task(DEMOS, (s, DEMOS), _demos, (s, kinds[0], str(root))), TRAIN)
        first = demo_spec(s, default_settings(s, kinds[0]))
        for k in kinds:
            shared = demo_spec(s, default_settings(s, k)) == first
            schedule.add(Task("train", (s, k), _train, (s, k, str(root), shared)), TRAIN, after=(s, DEMOS))
    for name, fn in (("pid", pid_task), ("sweep", sweep_task)) if extras else ():
        if not (run_dir / f"{name}.json").exists():
            schedule.add(Task(name, None, fn, (str(run_dir / f"{name}.json"),)), OTHER)
    planned = {e.key for e in todo}  # an unfiltered episode runs after its filtered twin
    first = {e.key: _filtered(e) for e in todo if e.filter == "off" and _filtered(e).key in planned}
    runs = [("episode", e, run_dir, cfg, first.get(e.key)) for e in todo]
    for chain in lab.chains() if lab else ():  # each after the one before it (_Lab)
        befores = [None, *chain[:-1]]
        runs += [("blend", e, lab.dir, cfg, b) for b, e in zip(befores, chain, strict=True)]
    for kind, e, folder, run_cfg, before in runs:
        ck = _checkpoint(e)
        if ck in missing:
            if kind == "blend":
                lab.add(None)
            elif lab:
                lab.matrix_record(None, e.key)
            continue
        task = Task(
            kind, e, run_episode, (e, str(folder), str(checkpoint_dir(*ck, root)) if ck else None, run_cfg)
        )
        after = before if before is not None else ck if ck in pending else None
        schedule.add(task, LEARNED_EPISODE if ck else OTHER, after=after)
    if lab:
        lab.finish()  # a resumed run whose lab episodes were all recorded

    def stood_for(task: Task) -> bool:
        """Whether a finished episode stands for the one ``task`` would run (:func:`_filtered`, the lab's
        :meth:`_Lab.resolve`): then its copy is recorded instead."""
        if task.kind == "blend":
            return lab.resolve(task.item)
        if task.kind != "episode" or task.item.filter != "off":
            return False
        source = done.get(_filtered(task.item).key)
        if source is None or not stands_for_unfiltered(source):
            return False
        record = copy_of(source, task.item)
        append_record(run_dir / "episodes.jsonl", record)
        done[record["key"]] = record
        if lab:
            lab.matrix_record(record, record["key"])
        return True

    t0 = time.perf_counter()
    workers = jobs or os.cpu_count() or 1
    interrupted = False
    with cf.ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=init_worker,
        initargs=(os.getpid(),),
    ) as pool:
        running: dict[cf.Future, Task] = {}
        total = len(todo) - len(skipped) + (lab.left - len(lab.twins) if lab else 0)  # the lab's own tasks
        bar = tqdm(total=total, desc="episodes", unit="ep", disable=not progress, smoothing=0.05)
        try:
            while True:
                while len(running) < workers and (task := schedule.pop()) is not None:
                    if stood_for(task):  # recorded as a finished one's copy
                        schedule.release(task.item)
                        bar.update()
                        continue
                    running[pool.submit(task.fn, *task.args)] = task
                if not running:
                    break
                finished, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                for fut in finished:
                    task = running.pop(fut)
                    if task.kind in ("episode", "blend"):  # run_episode records its own errors
                        result = fut.result()
                        if task.kind == "episode":
                            append_record(run_dir / "episodes.jsonl", result)
                            done[result["key"]] = result
                            schedule.release(task.item)
                            if lab:
                                lab.matrix_record(result, result["key"])
                        else:
                            lab.add(result, task.item)
                            schedule.release(task.item)
                        bar.update()
                        if result["error"]:
                            bar.write(f"evaluation error in {result['key']}: {result['error']}")
                    elif task.kind in (DEMOS, "train"):
                        sim, kind = task.item
                        if fut.exception() is None:
                            if kind == DEMOS:
                                demos = run_dir / "demos.json"
                                got = json.loads(demos.read_text()) if demos.exists() else {}
                                write_json(demos, got | {sim: fut.result()})
                                bar.write(f"recorded {sim}-demos: {fut.result()['folder']}")
                            else:
                                bar.write(f"trained {sim}-{kind}: {fut.result()}")
                            schedule.release(task.item)
                        else:
                            log.error("%s-%s failed: %s", sim, kind, fut.exception())
                            dropped = [t for t in schedule.drop(task.item) if t.kind in ("episode", "blend")]
                            skipped += [t.item.key for t in dropped if t.kind == "episode"]
                            for t in dropped:
                                if t.kind == "blend":
                                    lab.add(None)
                                elif lab:
                                    lab.matrix_record(None, t.item.key)
                            bar.total -= len(dropped)
                    elif fut.exception() is not None:
                        log.error("%s failed: %s", task.kind, fut.exception())
                    else:
                        bar.write(f"{task.kind} written")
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
