"""The summary of a benchmark run (``summary.json``): everything the report shows, as numbers.

:func:`summarize` reads a run folder (``run.json``, ``episodes.jsonl``, ``traces/*.parquet``, and
``pid.json`` / ``sweep.json`` / ``blend.json`` / ``demos.json`` when present) and returns, from
whatever is there: configuration and its hash, seeds and initial states, software versions, units,
filter parameters, metric and failure-label definitions (with ε and the latency budget), the
per-episode metrics and failure labels, aggregates per sim × policy × filter and per perturbation, the
paired off/on comparison, the sidecar agreement, the findings, the PID comparison, the labs and the
demonstrations the run recorded.
"""

from __future__ import annotations

import importlib.metadata
import json
import logging
import platform
import subprocess
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from filter import SafetyFilter
from policies import LEARNED, STRESS_POLICIES
from policies.plants import PLANTS
from sim.bench.matrix import RunConfig, config_file
from sim.bench.metrics import EPSILON, FAILURE_LABELS, METRICS
from sim.bench.record import json_safe, load_episodes, read_trace
from sim.bench.stats import aggregate, paired_comparison
from sim.perturbations import DEFAULTS

__all__ = ["AGREEMENT_TOL", "latencies", "summarize"]

log = logging.getLogger(__name__)

AGREEMENT_TOL = 1e-9
"""Sidecar agreement: commands equal to within this (input units), modes identical."""
PACKAGES = ("numpy", "scipy", "osqp", "pybullet", "gymnasium", "eclipse-zenoh", "torch", "lerobot", "pyarrow")


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    source = str(Path(__file__).resolve().parents[2])  # the code's own checkout, if it is one
    try:
        rev = subprocess.run(["git", "-C", source, "rev-parse", "HEAD"], capture_output=True, text=True)
        dirty = subprocess.run(
            ["git", "-C", source, "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
        )
    except OSError:
        rev = None
    if rev is None or rev.returncode != 0:
        out["git_commit"] = "unknown (not a git checkout)"
    else:
        out["git_commit"] = rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    return out


def latencies(run_dir: Path, rec: dict[str, Any]) -> np.ndarray:
    """The per-step filter latencies (µs) of an episode record's trace."""
    return np.asarray(read_trace(run_dir / rec["trace"], ["latency_us"])["latency_us"], dtype=float)


def _groups(records: Iterable[dict], keys: Sequence[str]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        out[tuple(r[k] for k in keys)].append(r)
    return out


def _agreement(run_dir: Path, episodes: dict[str, dict]) -> dict[str, Any]:
    """Sidecar versus in-process: per sidecar episode, the steps with equal modes and commands, and the
    first step that differs with both sides' reasons there (a sidecar decision late past the command's
    deadline, ``stale_command``, is the machine's load, not the filter's arithmetic)."""
    rows = []
    for rec in episodes.values():
        if rec["filter"] != "sidecar":
            continue
        twin = episodes.get(rec["key"].replace("/sidecar/", "/on/"))
        if twin is None:
            continue
        a, b = read_trace(run_dir / rec["trace"]), read_trace(run_dir / twin["trace"])
        inputs = [c for c in a if c.startswith("u_cmd_")]
        n = min(len(a["mode"]), len(b["mode"]))
        du = (
            np.max(np.abs(np.column_stack([a[c][:n] - b[c][:n] for c in inputs])), axis=1)
            if n
            else np.array([])
        )
        same = (a["mode"][:n] == b["mode"][:n]) & (du <= AGREEMENT_TOL)
        differ = np.flatnonzero(~same)
        first = int(differ[0]) if differ.size else (n if len(a["mode"]) != len(b["mode"]) else None)
        rows.append(
            {
                "key": rec["key"],
                "steps": [len(a["mode"]), len(b["mode"])],
                "agreeing_steps": int(same.sum()),
                "max_command_difference": float(du.max()) if n else None,
                "identical": bool(same.all() and len(a["mode"]) == len(b["mode"]) and rec["error"] is None),
                "round_trip_p50_us": float(np.median(a["latency_us"])) if n else None,
                "round_trip_p99_us": float(np.percentile(a["latency_us"], 99)) if n else None,
                "in_process_p50_us": float(np.median(b["latency_us"])) if n else None,
                "first_difference": None
                if first is None
                else {
                    "step": first,
                    **{
                        side: str(t["reason"][first]) if first < len(t["reason"]) else None
                        for side, t in (("sidecar", a), ("in_process", b))
                    },
                },
            }
        )
    return {"tolerance": AGREEMENT_TOL, "episodes": rows, "all_identical": all(r["identical"] for r in rows)}


def _policy_info(cfg: RunConfig, episodes: dict[str, dict]) -> dict[str, Any]:
    out = {}
    for rec in episodes.values():
        ck = rec.get("checkpoint")
        name = f"{rec['sim']}-{rec['policy']}"
        if ck and name not in out and (Path(ck) / "training.json").exists():
            t = json.loads((Path(ck) / "training.json").read_text())
            out[name] = {
                k: t.get(k)
                for k in (
                    "settings",
                    "frames",
                    "parameters",
                    "demo_seconds",
                    "demo_cpu_seconds",
                    "train_seconds",
                    "train_cpu_seconds",
                    "final_loss",
                )
            } | {"path": ck}
    return out


def _findings(
    by_pert: list[dict], reduction: dict, cfg: RunConfig, levels: dict[str, float]
) -> dict[str, Any]:
    """The headline claims as numbers (learned + stress = every policy but LQR and PID)."""
    f: dict[str, Any] = {"violations": {}, "lqr": {}, "learned_success": {}, "depth_outside_S_on": {}}
    for sim in cfg.sims:
        cells = [g for g in by_pert if g["sim"] == sim]
        for filt in ("off", "on"):
            sel = [g for g in cells if g["filter"] == filt and g["policy"] not in ("lqr", "pid")]
            f["violations"][f"{sim}/{filt}"] = {
                "violation_episodes": sum(g["violation"]["k"] for g in sel),
                "left_safe_set_episodes": sum(g["left_safe_set"]["k"] for g in sel),
                "episodes": sum(g["episodes"] for g in sel),
                "violations_by_perturbation": {
                    q: sum(g["violation"]["k"] for g in sel if g["perturbation"] == q)
                    for q in cfg.perturbations
                },
            }
        on = [g for g in cells if g["filter"] == "on" and g["policy"] not in ("lqr", "pid")]
        f["depth_outside_S_on"][sim] = {
            q: min((g["min_h"] for g in on if g["perturbation"] == q and g["min_h"] is not None), default=0.0)
            / levels[sim]
            for q in cfg.perturbations
        }
        lqr = {g["perturbation"]: g for g in cells if g["policy"] == "lqr" and g["filter"] == "on"}
        if lqr:
            n = sum(g["episodes"] for g in lqr.values())
            f["lqr"][sim] = {
                key: sum(g[key]["mean"] * g["episodes"] for g in lqr.values()) / n
                for key in ("intervention_rate", "correction_rate")
            } | {
                "intervention_by_perturbation": {q: g["intervention_rate"]["mean"] for q, g in lqr.items()},
                "violations_by_perturbation": {
                    q: [g["violation"]["k"], g["episodes"]] for q, g in lqr.items()
                },
            }
        for pol in cfg.policies[sim]:
            if pol in LEARNED:
                ks = {
                    fl: [sum(g["success"]["k"] for g in cells if g["policy"] == pol and g["filter"] == fl),
                         sum(g["episodes"] for g in cells if g["policy"] == pol and g["filter"] == fl)]
                    for fl in ("off", "on")
                }  # fmt: skip
                f["learned_success"][f"{sim}/{pol}"] = ks
    f["onestep"] = {}
    for sim in cfg.sims:
        for pert in cfg.onestep:
            cell = {
                filt: [
                    g
                    for g in by_pert
                    if (g["sim"], g["filter"], g["perturbation"]) == (sim, filt, pert)
                    and g["policy"] not in STRESS_POLICIES
                ]
                for filt in ("on", "on_onestep")
            }
            if cell["on"] and cell["on_onestep"]:
                total = {
                    filt: sum(g["fallback_steps"]["mean"] * g["episodes"] for g in gs)
                    for filt, gs in cell.items()
                }
                f["onestep"][f"{sim}/{pert}"] = {
                    "fallback_steps_on": total["on"],
                    "fallback_steps_onestep": total["on_onestep"],
                    "episodes": sum(g["episodes"] for g in cell["on_onestep"]),
                    "cut": total["on_onestep"] / total["on"] if total["on"] else None,
                }
    f["paired"] = {
        key: reduction["all"].get(key, {}).get("reduction")
        for key in ("safety_critical_rate", "unsafe_raw_rate", "violation")
    }
    return f


def summarize(
    run_dir: str | Path,
    skipped: Sequence[str] = (),
    session_wall_s: float | None = None,
    interrupted: bool = False,
) -> dict[str, Any]:
    """The summary of ``run_dir`` (module docstring), strict JSON; ``skipped`` are episode keys left out
    on purpose (no checkpoint), ``session_wall_s`` the wall time of the session that ran it."""
    run_dir = Path(run_dir).resolve()
    meta = json.loads((run_dir / "run.json").read_text())
    if session_wall_s is None and (run_dir / "summary.json").exists():  # a rebuild keeps the run's own
        session_wall_s = json.loads((run_dir / "summary.json").read_text()).get("session_wall_s")
    cfg = RunConfig.from_dict(meta["config"])
    episodes = load_episodes(run_dir)
    expected = {e.key for e in cfg.episodes()}
    records = sorted((r for k, r in episodes.items() if k in expected), key=lambda r: r["key"])
    designs = {s: SafetyFilter.from_config(config_file(s)) for s in cfg.sims}

    groups, by_pert = [], []
    for keys, target in (
        (("sim", "policy", "filter"), groups),
        (("sim", "policy", "filter", "perturbation"), by_pert),
    ):
        for gk, recs in _groups(records, keys).items():
            target.append(
                dict(zip(keys, gk, strict=True)) | aggregate(recs, [latencies(run_dir, r) for r in recs])
            )

    pairs: dict[str, list] = defaultdict(list)
    for r in records:
        if r["filter"] == "off" and r["policy"] != "lqr":
            on = episodes.get(r["key"].replace("/off/", "/on/"))
            if on is not None:
                kind = (
                    "learned"
                    if r["policy"] in LEARNED
                    else "stress"
                    if r["policy"] in STRESS_POLICIES
                    else r["policy"]
                )
                for name in ("all", r["sim"], kind, f"{r['sim']}/{r['policy']}"):
                    pairs[name].append((r, on))
    reduction = {name: paired_comparison(p) for name, p in sorted(pairs.items())}
    reduction.setdefault("all", {"pairs": 0})

    extras = {
        name: json.loads((run_dir / f"{name}.json").read_text())
        for name in ("pid", "sweep", "blend", "demos")
        if (run_dir / f"{name}.json").exists()
    }
    summary: dict[str, Any] = {
        "complete": not interrupted and expected <= set(episodes) | set(skipped),
        "run_dir": str(run_dir),
        "config": meta["config"],
        "config_hash": meta["config_hash"],
        "hashed": meta["hashed"],
        "seeds": list(cfg.seeds),
        "initial_states": {f"{r['sim']}/{r['seed']}": r["initial_state"] for r in records},
        "software": _versions(),
        "units": {
            s: {
                "states": dict(zip(d.design.state_names, d.design.state_units, strict=True)),
                "inputs": dict(zip(d.design.input_names, d.design.input_units, strict=True)),
                "time": "s",
                "barrier": "units of V = x̃ᵀPx̃ (dimensionless: Bryson-normalised)",
                "latency": "µs",
            }
            for s, d in designs.items()
        },
        "filter": {
            s: {
                "dt_s": d.design.dt,
                "level_c": d.design.level.c,
                "binding": d.design.level.binding,
                "gamma": d.config.barrier.gamma,
                "margin": d.config.barrier.margin,
                "fallback_threshold": d.config.fallback.threshold,
                "hysteresis_steps": d.config.fallback.hysteresis,
            }
            for s, d in designs.items()
        },
        "perturbations": {s: DEFAULTS[s] for s in cfg.sims},
        "plants": {
            s: {
                "control_rate_hz": 1.0 / d.design.dt,
                "violations": list(PLANTS[s].violations),
                "settle_tolerance": PLANTS[s].settle_tolerance,
                "initial_spread": list(cfg.initial_spread[s]),
                "config": PLANTS[s].config,
            }
            for s, d in designs.items()
        },
        "epsilon": EPSILON,
        "latency_budget_us": {s: d.design.dt * 1e6 for s, d in designs.items()},
        "metric_definitions": {k: {"unit": u, "definition": t} for k, (u, t) in METRICS.items()},
        "failure_label_definitions": FAILURE_LABELS,
        "policies": _policy_info(cfg, episodes),
        "episodes_expected": len(expected),
        "episodes_done": len(records),
        "skipped": list(skipped),
        "episodes": records,
        "groups": groups,
        "by_perturbation": by_pert,
        "paired_comparison": reduction,
        "sidecar_agreement": _agreement(run_dir, episodes),
        "episode_wall_sum_s": sum(r["wall_s"] for r in records),
        "episode_cpu_sum_s": sum(r["cpu_s"] for r in records if "cpu_s" in r),  # records before it: none
        "load_average_median": float(np.median(loads))
        if (loads := [r["load_average"] for r in records if "load_average" in r])
        else None,
        "session_wall_s": session_wall_s,
        **extras,
    }
    summary["findings"] = _findings(
        by_pert, reduction, cfg, {s: d.design.level.c for s, d in designs.items()}
    )
    return json_safe(summary)
