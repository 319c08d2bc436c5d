"""The intervention-rate benchmark (``safety-bench``, ``make bench``).

``safety-bench run`` runs a matrix of episodes, sim × policy × filter × perturbation × seed, in parallel
worker processes, and writes an evidence record (one folder per run, see :mod:`sim.report`):

- filter ``off`` applies the raw command but still evaluates the filter on the side (decisions
  computed, not applied), so the counterfactual counts exist for unfiltered runs too; ``on`` applies
  the in-process filter; ``sidecar`` (a subset) gets every decision from a real sidecar subprocess
  over loopback Zenoh, to show that the service path decides exactly as the in-process filter;
- every method sees the same seeds, initial states and perturbation realisations: the initial state
  is drawn from ``(sim, seed)`` only, inside S (:func:`initial_state`), the environment, the
  perturbations and the stress policies are seeded with the episode seed;
- learned policies are trained first if their checkpoint is missing (``policies.train.ensure_trained``);
- each finished episode is kept: its trace goes to ``traces/<key>.parquet`` (temp file + rename) and
  its metrics to one line of ``episodes.jsonl`` (flushed and fsynced). Re-running with the same
  configuration resumes: episodes already there are skipped, nothing is duplicated.

``safety-bench pid`` and ``safety-bench sweep`` run the seed's PID comparison and Q/R lab alone
(``run`` includes both); ``safety-bench report DIR`` rebuilds a run's summary, plots and report.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import dataclasses
import datetime as dt
import hashlib
import json
import logging
import math
import multiprocessing
import os
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm.auto import tqdm

from filter import SafetyFilter
from filter.design import Design
from filter.sidecar.process import SidecarProcess
from policies import LEARNED, POLICY_NAMES, STRESS_POLICIES, Policy, make_policy
from policies.base import ROOT, resolve_config
from policies.demos import PLANTS
from sim.envs import ArmEnv, CartPoleEnv
from sim.envs.base import SafetyEnv
from sim.metrics import episode_metrics
from sim.perturbations import DEFAULTS, PERTURBATIONS, make_perturbations
from sim.pid import PIDGains, PIDPolicy

__all__ = [
    "PERTURBATION_PANEL",
    "EpisodeSpec",
    "RunConfig",
    "SIMS",
    "config_hash",
    "initial_state",
    "json_safe",
    "load_episodes",
    "main",
    "read_trace",
    "run",
    "run_episode",
]

log = logging.getLogger(__name__)

PERTURBATION_PANEL = ("none", "push", "latency", "obs_noise", "mass_mismatch", "friction")
RUNS = ROOT / "runs"
TRAINING_ORDER = ("mlp", "act", "diffusion")  # per sim, in one worker: they share the demo dataset


@dataclass(frozen=True)
class SimSpec:
    """A plant of the benchmark: environment class, physical violations, initial deviation box."""

    env: type[SafetyEnv]
    violations: tuple[str, ...]
    spread: tuple[float, ...]  # half-widths of the uniform initial deviation, state units
    fill: float = 0.5  # initial states are scaled into V(x̃) ≤ fill · c when outside it


SIMS: dict[str, SimSpec] = {
    "cartpole": SimSpec(CartPoleEnv, ("track", "pole_fell"), (0.05, 0.05, 0.1, 0.05)),
    "arm": SimSpec(ArmEnv, ("joint_position", "joint_velocity", "table_contact"), (0.01,) * 7 + (0.0,) * 7),
}

_STRESS = tuple(STRESS_POLICIES)


@dataclass(frozen=True)
class RunConfig:
    """What a run covers (everything that changes its results is here and in the hash)."""

    sims: tuple[str, ...] = ("cartpole", "arm")
    policies: dict[str, tuple[str, ...]] = field(
        default_factory=lambda: {
            "cartpole": ("act", "mlp", "lqr", "pid", *_STRESS),
            "arm": ("mlp", "lqr", *_STRESS),
        }
    )
    filters: tuple[str, ...] = ("off", "on")
    perturbations: tuple[str, ...] = PERTURBATION_PANEL
    seeds: tuple[int, ...] = (0, 1)
    steps: dict[str, int] = field(default_factory=lambda: {"cartpole": 1200, "arm": 600})
    sidecar: tuple[tuple[str, str, str, int], ...] = (
        ("cartpole", "lqr", "none", 0),
        ("cartpole", "lqr", "none", 1),
        ("cartpole", "adversarial", "none", 0),
        ("cartpole", "adversarial", "none", 1),
        ("cartpole", "mlp", "push", 0),
        ("arm", "adversarial", "none", 0),
    )
    """(sim, policy, perturbation, seed) run a third time through the sidecar."""
    full: bool = False

    @classmethod
    def full_matrix(cls) -> RunConfig:
        """``--full``: ACT on both plants, 10 seeds, 10 s cart-pole and 5 s arm episodes."""
        return cls(
            policies={
                "cartpole": ("act", "mlp", "lqr", "pid", *_STRESS),
                "arm": ("act", "mlp", "lqr", *_STRESS),
            },
            seeds=tuple(range(10)),
            steps={"cartpole": 2400, "arm": 1200},
            sidecar=tuple(
                (s, p, "none", k)
                for s, p in (
                    ("cartpole", "lqr"),
                    ("cartpole", "adversarial"),
                    ("cartpole", "mlp"),
                    ("arm", "adversarial"),
                    ("arm", "lqr"),
                )
                for k in range(2)
            ),
            full=True,
        )

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["policies"] = {k: list(v) for k, v in self.policies.items()}
        d["sidecar"] = [list(s) for s in self.sidecar]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunConfig:
        return cls(
            sims=tuple(d["sims"]),
            policies={k: tuple(v) for k, v in d["policies"].items()},
            filters=tuple(d["filters"]),
            perturbations=tuple(d["perturbations"]),
            seeds=tuple(d["seeds"]),
            steps=dict(d["steps"]),
            sidecar=tuple(tuple(s) for s in d["sidecar"]),
            full=bool(d["full"]),
        )

    def restrict(self, sims=None, policies=None, perturbations=None, seeds=None) -> RunConfig:
        """The same matrix with the given axes replaced (``None`` keeps an axis); unknown names raise."""
        unknown = set(sims or ()) - set(SIMS) | set(policies or ()) - {*POLICY_NAMES, "pid"}
        unknown |= {n for q in perturbations or () for n in q.split("+") if n not in {*PERTURBATIONS, "none"}}
        if unknown:
            raise ValueError(f"unknown sims, policies or perturbations: {sorted(unknown)}")
        sims = tuple(sims or self.sims)
        pol = {s: tuple(p for p in (policies or self.policies.get(s, ())) if _valid(s, p)) for s in sims}
        pert = tuple(perturbations or self.perturbations)
        seeds_t = tuple(range(seeds)) if seeds is not None else self.seeds
        sidecar = tuple(
            e for e in self.sidecar if e[0] in sims and e[1] in pol[e[0]] and e[2] in pert and e[3] in seeds_t
        )
        return dataclasses.replace(
            self,
            sims=sims,
            policies=pol,
            perturbations=pert,
            seeds=seeds_t,
            steps={s: self.steps[s] for s in sims},
            sidecar=sidecar,
        )

    def episodes(self) -> list[EpisodeSpec]:
        """Every episode of the matrix, sidecar subset last."""
        out = [
            EpisodeSpec(sim, pol, flt, pert, seed, self.steps[sim])
            for sim in self.sims
            for pol in self.policies[sim]
            for flt in self.filters
            for pert in self.perturbations
            for seed in self.seeds
        ]
        out += [EpisodeSpec(s, p, "sidecar", q, k, self.steps[s]) for s, p, q, k in self.sidecar]
        return out


def _config(sim: str) -> Path:
    """The absolute path of the plant's filter config."""
    return resolve_config(PLANTS[sim].config).resolve()


def _valid(sim: str, policy: str) -> bool:
    return policy != "pid" or sim == "cartpole"  # the PID baseline is a cart-pole controller


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode of the matrix; ``key`` identifies it in the record."""

    sim: str
    policy: str
    filter: str
    perturbation: str
    seed: int
    steps: int

    @property
    def key(self) -> str:
        return f"{self.sim}/{self.policy}/{self.filter}/{self.perturbation}/{self.seed}"

    @property
    def trace_name(self) -> str:
        return self.key.replace("/", "__") + ".parquet"


def config_hash(cfg: RunConfig) -> tuple[str, dict[str, Any]]:
    """SHA-256 (hex) of the run config, the filter config files and the perturbation and PID parameters,
    and the hashed material itself."""
    files = {}
    for sim in cfg.sims:
        path = _config(sim)
        files[str(path.relative_to(ROOT))] = hashlib.sha256(path.read_bytes()).hexdigest()
        model = path.parent / "arm_model.json"
        if sim == "arm" and model.exists():
            files[str(model.relative_to(ROOT))] = hashlib.sha256(model.read_bytes()).hexdigest()
    material = {
        "run": cfg.to_dict(),
        "files": files,
        "perturbation_defaults": {s: DEFAULTS[s] for s in cfg.sims},
        "pid_gains": dataclasses.asdict(PIDGains()),
        "initial_states": {s: dataclasses.asdict(SIMS[s]) | {"env": SIMS[s].env.__name__} for s in cfg.sims},
    }
    blob = json.dumps(material, sort_keys=True, default=list).encode()
    return hashlib.sha256(blob).hexdigest(), material


def initial_state(sim: str, seed: int, design: Design) -> np.ndarray:
    """The initial state of every episode of ``(sim, seed)``: ``x* + δ``, ``δ`` uniform in the plant's
    spread box (generator seeded by ``[seed, crc32(sim)]``), scaled radially onto ``V = fill · c`` if
    ``V(x* + δ)`` is larger, so that it lies well inside S."""
    spec = SIMS[sim]
    rng = np.random.default_rng([seed, zlib.crc32(sim.encode())])
    spread = np.asarray(spec.spread)
    delta = rng.uniform(-spread, spread)
    v, bound = float(delta @ design.P @ delta), spec.fill * design.level.c
    if v > bound:
        delta *= math.sqrt(bound / v)
    return design.x_goal + delta


# -- the episode (runs in a worker process) -----------------------------------------------------------

_POLICY_CACHE: dict[tuple[str, str], Policy] = {}


def _policy(spec: EpisodeSpec, design: Design, checkpoint: str | None) -> Policy:
    config = _config(spec.sim)
    if spec.policy == "pid":
        return PIDPolicy(dt=design.dt)
    if spec.policy in LEARNED:
        key = (spec.sim, spec.policy)
        if key not in _POLICY_CACHE:
            _POLICY_CACHE[key] = make_policy(spec.policy, config, path=checkpoint)
        return _POLICY_CACHE[key]
    if spec.policy in STRESS_POLICIES:
        return make_policy(spec.policy, config, seed=spec.seed)
    return make_policy(spec.policy, config)


def _trace_columns(design: Design, violations: Sequence[str]) -> list[str]:
    s, i = design.state_names, design.input_names
    return [
        "t",
        "wall_ns",
        *(f"x_{n}" for n in s),
        *(f"x_next_{n}" for n in s),
        *(f"obs_{n}" for n in s),
        *(f"u_pi_{n}" for n in i),
        *(f"u_cmd_{n}" for n in i),
        *(f"u_applied_{n}" for n in i),
        *(f"u_lqr_{n}" for n in i),
        "mode",
        "reason",
        "solver_status",
        "h",
        "h_next",
        "h_raw_next",
        "h_true",
        "correction",
        "solver_iterations",
        "solve_time_us",
        "latency_us",
        *(f"viol_{v}" for v in violations),
        "viol_outside_safe_set",
        "reward",
    ]


def run_episode(spec: EpisodeSpec, run_dir: str | Path, checkpoint: str | None = None) -> dict[str, Any]:
    """Run one episode, write its trace to ``run_dir/traces`` (atomically) and return its record: the
    spec, the initial state, the error (if it raised), wall time and :func:`~sim.metrics.episode_metrics`."""
    t_wall = time.perf_counter()
    sim = SIMS[spec.sim]
    config = _config(spec.sim)
    safety_filter = SafetyFilter.from_config(config)
    design = safety_filter.design
    x0 = initial_state(spec.sim, spec.seed, design)
    columns = _trace_columns(design, sim.violations)
    rows: list[tuple] = []
    error = None
    env = sim.env(
        render_mode=None, perturbations=make_perturbations(spec.perturbation, spec.sim, seed=spec.seed)
    )
    try:
        policy = _policy(spec, design, checkpoint)
        policy.reset(seed=spec.seed)
        served = spec.filter == "sidecar"
        with (
            SidecarProcess(config, "--log-level", "WARNING")
            if served
            else contextlib.nullcontext() as sidecar
        ):
            decide: Callable = sidecar.client.filter if served else safety_filter.filter
            obs, info = env.reset(seed=spec.seed, options={"initial_state": x0})
            for _ in range(spec.steps):
                x = info["state"]
                u_pi = np.asarray(policy.act(obs), dtype=float).reshape(design.m)
                wall = time.perf_counter_ns()
                dec = decide(obs, u_pi)
                latency = (time.perf_counter_ns() - wall) / 1e3
                u_cmd = u_pi if spec.filter == "off" else np.asarray(dec.command, dtype=float)
                obs_next, reward, terminated, truncated, info = env.step(u_cmd)
                x_next = info["state"]
                v = info["violations"]
                rows.append(
                    (
                        float(info["time"]) - design.dt,
                        wall,
                        *x,
                        *x_next,
                        *obs,
                        *u_pi,
                        *u_cmd,
                        *info["applied_action"],
                        *dec.lqr_command,
                        str(dec.mode),
                        str(dec.reason),
                        dec.solver_status,
                        dec.barrier,
                        dec.barrier_next,
                        dec.raw_barrier_next,
                        design.barrier(x),
                        dec.correction,
                        int(dec.solver_iterations),
                        dec.solve_time_us,
                        latency,
                        *(bool(v[n]) for n in sim.violations),
                        bool(design.barrier(x_next) < 0.0),
                        float(reward),
                    )
                )
                obs = obs_next
                if terminated or truncated:
                    break
    except Exception as exc:  # an evaluation error: recorded, labelled, and the run goes on
        log.exception("episode %s raised", spec.key)
        error = f"{type(exc).__name__}: {exc}"
    finally:
        env.close()
    trace = _write_trace(Path(run_dir) / "traces" / spec.trace_name, columns, rows)
    metrics = episode_metrics(
        trace,
        design=design,
        violations=sim.violations,
        requested_steps=spec.steps,
        settle_tolerance=PLANTS[spec.sim].settle_tolerance,
        budget_us=design.dt * 1e6,
        perturbation=spec.perturbation,
        error=error,
    )
    return {
        "key": spec.key,
        **{k: v for k, v in dataclasses.asdict(spec).items() if k != "steps"},
        "steps_requested": spec.steps,
        "trace": f"traces/{spec.trace_name}",
        "checkpoint": checkpoint,
        "initial_state": x0.tolist(),
        "error": error,
        "wall_s": time.perf_counter() - t_wall,
        "load_average": os.getloadavg()[0],  # 1-min load at the end: latency tails depend on it
        **metrics,
    }


def _write_trace(path: Path, columns: list[str], rows: list[tuple]) -> dict[str, np.ndarray]:
    """Write the rows as parquet via a temporary file and a rename; return the columns as arrays."""
    cols = list(zip(*rows, strict=True)) if rows else [()] * len(columns)
    data = {}
    for name, values in zip(columns, cols, strict=True):
        if name in ("mode", "reason", "solver_status"):
            data[name] = np.array(values, dtype=str)
        elif name.startswith("viol_"):
            data[name] = np.array(values, dtype=bool)
        elif name in ("wall_ns", "solver_iterations"):
            data[name] = np.array(values, dtype=np.int64)
        else:
            data[name] = np.array(values, dtype=float)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    pq.write_table(pa.table(data), tmp)
    os.replace(tmp, path)
    return data


def read_trace(path: str | Path) -> dict[str, np.ndarray]:
    """A trace written by :func:`run_episode`, as column arrays."""
    table = pq.read_table(path)
    return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}


# -- worker tasks other than episodes --------------------------------------------------------------


def _init_worker() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"  # before torch is imported: on shared cores more threads spin
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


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


def _pid_task(path: str) -> None:
    from sim.pid import compare

    _write_json(Path(path), compare())


def _sweep_task(path: str) -> None:
    from sim.sweep import sweep

    _write_json(Path(path), sweep())


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(json_safe(data), indent=1))
    os.replace(tmp, path)


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as ``None`` and numpy scalars as Python ones (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# -- the run ---------------------------------------------------------------------------------------


def load_episodes(run_dir: str | Path) -> dict[str, dict[str, Any]]:
    """The finished episodes of a run by key (lines of ``episodes.jsonl`` whose trace exists; a torn
    last line from an interrupted write is ignored)."""
    path = Path(run_dir) / "episodes.jsonl"
    out: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            log.warning("ignoring a torn line in %s", path)
            continue
        if (Path(run_dir) / rec["trace"]).exists():
            out[rec["key"]] = rec
    return out


def _repair(path: Path) -> None:
    """Cut a torn last line (an append interrupted mid-write) so the next append starts a fresh line."""
    if path.exists():
        data = path.read_bytes()
        if data and not data.endswith(b"\n"):
            with path.open("r+b") as fh:
                fh.truncate(data.rfind(b"\n") + 1)
            log.warning("cut a torn last line from %s", path)


def _append(path: Path, record: dict[str, Any]) -> None:
    with path.open("a") as fh:
        fh.write(json.dumps(json_safe(record)) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def _run_dir(cfg: RunConfig, digest: str, out: Path | None, resume: Path | None) -> Path:
    """``resume``, ``out``, else the newest unfinished ``runs/*-<hash>``, else a new timestamped folder."""
    if resume is not None:
        return resume
    if out is not None:
        return out
    short = digest[:8]
    unfinished = sorted(
        (
            p
            for p in RUNS.glob(f"*-{short}")
            if not (p / "summary.json").exists()
            or not json.loads((p / "summary.json").read_text()).get("complete")
        ),
        reverse=True,
    )
    if unfinished:
        log.info("resuming %s", unfinished[0])
        return unfinished[0]
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return RUNS / f"{stamp}-{short}"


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
    without one are skipped. ``extras`` also runs the PID comparison and the Q/R lab.
    """
    from policies.train import ARTIFACTS, is_trained
    from sim.report import build

    if resume is not None:
        cfg = RunConfig.from_dict(json.loads((resume / "run.json").read_text())["config"])
    digest, material = config_hash(cfg)
    run_dir = _run_dir(cfg, digest, out, resume)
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
        _write_json(
            meta,
            {
                "config": cfg.to_dict(),
                "config_hash": digest,
                "hashed": material,
                "created": dt.datetime.now(dt.UTC).isoformat(),
            },
        )
    if (RUNS / "latest").is_symlink() or not (RUNS / "latest").exists():
        if run_dir.resolve().parent == RUNS.resolve():
            (RUNS / "latest").unlink(missing_ok=True)
            (RUNS / "latest").symlink_to(run_dir.name)

    root = Path(artifacts or ARTIFACTS)
    jsonl = run_dir / "episodes.jsonl"
    _repair(jsonl)
    done = load_episodes(run_dir)
    todo = [e for e in cfg.episodes() if e.key not in done]
    needed: dict[str, list[str]] = {}
    for e in todo:
        if e.policy in LEARNED and e.policy not in needed.get(e.sim, []):
            needed.setdefault(e.sim, []).append(e.policy)
    skipped: list[str] = []
    if not train:
        missing = {(s, k) for s, ks in needed.items() for k in ks if not is_trained(root / f"{s}-{k}")}
        skipped = [e.key for e in todo if (e.sim, e.policy) in missing]
        todo = [e for e in todo if (e.sim, e.policy) not in missing]
        for s, k in sorted(missing):
            log.warning("no checkpoint %s: skipping its episodes (--no-train)", root / f"{s}-{k}")
    log.info("%s: %d episodes done, %d to run", run_dir, len(done), len(todo))

    t0 = time.perf_counter()
    checkpoints = {(s, k): str(root / f"{s}-{k}") for s in needed for k in needed[s]}
    ctx = multiprocessing.get_context("spawn")
    interrupted = False
    trainable = {s: [k for k in ks if not is_trained(root / f"{s}-{k}")] for s, ks in needed.items()}
    trainable = {s: ks for s, ks in trainable.items() if ks and train}
    with cf.ProcessPoolExecutor(
        max_workers=jobs or os.cpu_count() or 1, mp_context=ctx, initializer=_init_worker
    ) as pool:
        pending: dict[cf.Future, tuple[str, Any]] = {}

        def submit(e: EpisodeSpec) -> None:
            pending[pool.submit(run_episode, e, str(run_dir), checkpoints.get((e.sim, e.policy)))] = ("ep", e)

        def after_training(sim: str) -> list[EpisodeSpec]:
            return [e for e in todo if e.sim == sim and e.policy in LEARNED]

        for s, ks in trainable.items():
            pending[pool.submit(_train, s, ks, str(root))] = ("train", s)
        for name, task in (("pid", _pid_task), ("sweep", _sweep_task)) if extras else ():
            if not (run_dir / f"{name}.json").exists():
                pending[pool.submit(task, str(run_dir / f"{name}.json"))] = (name, None)
        for e in todo:
            if e.policy not in LEARNED or e.sim not in trainable:
                submit(e)
        bar = tqdm(total=len(todo), desc="episodes", unit="ep", disable=not progress, smoothing=0.05)
        try:
            while pending:
                finished, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for fut in finished:
                    kind, item = pending.pop(fut)
                    if kind == "ep":  # run_episode records its own errors: anything here is fatal
                        result = fut.result()
                        _append(jsonl, result)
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
    summary = build(run_dir, skipped=skipped, session_wall_s=elapsed, interrupted=interrupted)
    if interrupted:
        raise KeyboardInterrupt
    return run_dir, summary


# -- command line ----------------------------------------------------------------------------------


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO")


def main(argv: list[str] | None = None) -> int:
    """``safety-bench``: ``run`` (the matrix and its record), ``pid``, ``sweep``, ``report`` (rebuild)."""
    parser = argparse.ArgumentParser(prog="safety-bench", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run (or resume) the benchmark matrix and write its record")
    r.add_argument(
        "--full", action="store_true", help="the full matrix (ACT on both plants, 10 seeds, longer)"
    )
    r.add_argument("--out", type=Path, help="run folder (default: runs/<UTC time>-<config hash>)")
    r.add_argument("--resume", type=Path, help="continue this run folder with its stored configuration")
    r.add_argument("--jobs", type=int, help="worker processes (default: the number of cores)")
    r.add_argument("--seeds", type=int, help="seeds 0..K-1 (default 2, --full 10)")
    r.add_argument("--sims", nargs="+", choices=sorted(SIMS))
    r.add_argument("--policies", nargs="+", help="policy names (learned, lqr, pid, stress)")
    r.add_argument("--perturbations", nargs="+", help="panel entries, e.g. none push latency")
    r.add_argument("--no-train", action="store_true", help="skip learned policies without a checkpoint")
    r.add_argument("--artifacts", type=Path, help="checkpoint cache (default artifacts/policies)")
    r.add_argument("--no-extras", action="store_true", help="skip the PID comparison and the Q/R lab")
    _add_common(r)
    for name, help_ in (
        ("pid", "PID versus LQR on the cart-pole"),
        ("sweep", "the Q/R lab on the cart-pole"),
    ):
        s = sub.add_parser(name, help=help_)
        s.add_argument("--out", type=Path, help=f"folder (default runs/{name}-<UTC time>)")
        _add_common(s)
    rep = sub.add_parser("report", help="rebuild the summary, plots and report of a run folder")
    rep.add_argument("run_dir", type=Path)
    _add_common(rep)
    a = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )
    from sim import report

    if a.command == "run":
        cfg = RunConfig.full_matrix() if a.full else RunConfig()
        try:
            cfg = cfg.restrict(a.sims, a.policies, a.perturbations, a.seeds)
        except ValueError as exc:
            parser.error(str(exc))
        t0 = time.perf_counter()
        try:
            run_dir, summary = run(
                cfg,
                a.out,
                resume=a.resume,
                jobs=a.jobs,
                train=not a.no_train,
                artifacts=a.artifacts,
                extras=not a.no_extras,
            )
        except KeyboardInterrupt:
            return 130
        print(report.headline_text(summary))
        print(f"\nrecord: {run_dir} ({time.perf_counter() - t0:.0f} s); report: {run_dir / 'report.md'}")
        return 0
    if a.command == "report":
        summary = report.build(a.run_dir)
        print(report.headline_text(summary))
        return 0
    out = a.out or RUNS / f"{a.command}-{dt.datetime.now(dt.UTC).strftime('%Y%m%dT%H%M%SZ')}"
    out.mkdir(parents=True, exist_ok=True)
    (_pid_task if a.command == "pid" else _sweep_task)(str(out / f"{a.command}.json"))
    text = report.extras_text(out)
    (out / "report.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
