"""The evidence record of a benchmark run: ``summary.json``, PNG plots and ``report.md``.

:func:`build` reads a run folder (``run.json``, ``episodes.jsonl``, ``traces/*.parquet``, and
``pid.json`` / ``sweep.json`` when present) and rewrites, from whatever is there:

- ``summary.json``: configuration and its hash, seeds and initial states, software versions, units,
  filter parameters, metric and failure-label definitions (with ε and the latency budget), the
  per-episode metrics and failure labels, aggregates per sim × policy × filter and per perturbation,
  the safety-critical reduction, the sidecar agreement, the findings, the PID comparison and the lab;
- ``plots/``: intervention and violation rates per policy × perturbation (filter off vs on), one
  trajectory with the interventions shaded and h(x), latency histograms, PID vs LQR, the lab's
  peak-force versus settling-time curve;
- ``report.md``, which reads on its own.
"""

from __future__ import annotations

import importlib.metadata
import json
import logging
import math
import os
import platform
import subprocess
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from filter import SafetyFilter  # noqa: E402
from policies import LEARNED, STRESS_POLICIES  # noqa: E402
from policies.base import ROOT, resolve_config  # noqa: E402
from policies.demos import PLANTS  # noqa: E402
from sim.benchmark import RunConfig, json_safe, load_episodes, read_trace  # noqa: E402
from sim.metrics import EPSILON, FAILURE_LABELS, METRICS, aggregate, paired_comparison  # noqa: E402
from sim.perturbations import DEFAULTS  # noqa: E402

__all__ = ["build", "extras_text", "headline_text"]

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
    try:
        rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
        )
        out["git_commit"] = rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except OSError:
        out["git_commit"] = "unknown"
    return out


def _latency(run_dir: Path, rec: dict[str, Any]) -> np.ndarray:
    return pq.read_table(run_dir / rec["trace"], columns=["latency_us"]).column(0).to_numpy()


def _groups(records: Iterable[dict], keys: Sequence[str]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        out[tuple(r[k] for k in keys)].append(r)
    return out


def _agreement(run_dir: Path, episodes: dict[str, dict]) -> dict[str, Any]:
    """Sidecar versus in-process: per sidecar episode, the steps with equal modes and commands."""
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
                for k in ("settings", "frames", "parameters", "demo_seconds", "train_seconds", "final_loss")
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
    f["paired"] = {
        key: reduction["all"].get(key, {}).get("reduction")
        for key in ("safety_critical_rate", "unsafe_raw_rate", "violation")
    }
    return f


def build(
    run_dir: str | Path,
    skipped: Sequence[str] = (),
    session_wall_s: float | None = None,
    interrupted: bool = False,
) -> dict[str, Any]:
    """Rebuild ``summary.json``, the plots and ``report.md`` of ``run_dir``; returns the summary."""
    run_dir = Path(run_dir).resolve()
    meta = json.loads((run_dir / "run.json").read_text())
    if session_wall_s is None and (run_dir / "summary.json").exists():  # a rebuild keeps the run's own
        session_wall_s = json.loads((run_dir / "summary.json").read_text()).get("session_wall_s")
    cfg = RunConfig.from_dict(meta["config"])
    episodes = load_episodes(run_dir)
    expected = {e.key for e in cfg.episodes()}
    records = sorted((r for k, r in episodes.items() if k in expected), key=lambda r: r["key"])
    designs = {s: SafetyFilter.from_config(resolve_config(PLANTS[s].config)) for s in cfg.sims}

    groups, by_pert = [], []
    for keys, target in (
        (("sim", "policy", "filter"), groups),
        (("sim", "policy", "filter", "perturbation"), by_pert),
    ):
        for gk, recs in _groups(records, keys).items():
            target.append(
                dict(zip(keys, gk, strict=True)) | aggregate(recs, [_latency(run_dir, r) for r in recs])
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
        for name in ("pid", "sweep")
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
        "load_average_median": float(np.median(loads))
        if (loads := [r["load_average"] for r in records if "load_average" in r])
        else None,
        "session_wall_s": session_wall_s,
        **extras,
    }
    summary["findings"] = _findings(
        by_pert, reduction, cfg, {s: d.design.level.c for s, d in designs.items()}
    )
    summary = json_safe(summary)
    plots = _plots(run_dir, summary, cfg)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    (run_dir / "report.md").write_text(_markdown(summary, cfg, plots))
    return summary


# -- plain text -------------------------------------------------------------------------------------


def _pct(v: float | None, digits: int = 1) -> str:
    return "—" if v is None else f"{100 * v:.{digits}f}%"


def _num(v: float | None, fmt: str = ".3g") -> str:
    return "—" if v is None else format(v, fmt)


def _headline_rows(summary: dict[str, Any]) -> list[list[str]]:
    rows = []
    for g in sorted(summary["groups"], key=lambda g: (g["sim"], g["policy"], g["filter"])):
        iv = _pct(g["intervention_rate"]["mean"])
        rows.append(
            [
                g["sim"],
                g["policy"],
                g["filter"],
                f"{g['violation']['k']}/{g['episodes']}",
                f"{g['left_safe_set']['k']}/{g['episodes']}",
                iv if g["filter"] != "off" else f"({iv})",
                _pct(g["correction_rate"]["mean"]),
                _pct(g["safety_critical_rate"]["mean"]),
                f"{g['success']['k']}/{g['episodes']}",
                _num(g["correction_mean"]["mean"]),
                f"{_num(g['latency_p50_us'], '.0f')}/{_num(g['latency_p99_us'], '.0f')}",
            ]
        )
    return rows


HEADLINE = [
    "sim",
    "policy",
    "filter",
    "viol eps",
    "left-S eps",
    "interv",
    "corr>eps",
    "safety-crit",
    "success",
    "mean ‖u−u_π‖",
    "lat p50/p99 us",
]


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
    line = lambda r: "  ".join(str(x).ljust(w) for x, w in zip(r, widths, strict=True)).rstrip()  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, rows)])


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(out)


DETAILS = [
    "sim",
    "policy",
    "filter",
    "project",
    "fallback",
    "fallback reasons",
    "correction rate (ε)",
    "max ‖u−u_π‖",
    "TV applied / raw",
    "cost",
    "latency misses",
]


def _detail_rows(summary: dict[str, Any]) -> list[list[str]]:
    rows = []
    for g in sorted(summary["groups"], key=lambda g: (g["sim"], g["policy"], g["filter"])):
        reasons = ", ".join(f"{k} {_pct(v)}" for k, v in g["fallback_by_reason"].items() if v) or "—"
        rows.append(
            [
                g["sim"],
                g["policy"],
                g["filter"],
                _pct(g["projection_rate"]["mean"]),
                _pct(g["fallback_rate"]["mean"]),
                reasons,
                _pct(g["correction_rate"]["mean"]),
                _num(g["correction_max"]),
                f"{_num(g['tv_applied_rate']['mean'])} / {_num(g['tv_raw_rate']['mean'])}",
                _num(g["cost"]["mean"]),
                str(g["latency_misses"]),
            ]
        )
    return rows


PAIRED = {
    "safety_critical_rate": "safety-critical steps (state in S, raw command would leave S on the model)",
    "unsafe_raw_rate": "unsafe raw commands (h(x+) < 0 predicted under u_pi, wherever the state was)",
    "violation": "episodes with a physical violation",
    "left_safe_set": "episodes whose true state left S",
}
"""The paired off/on comparisons (``paired_comparison`` keys) and what each counts."""


def _paired_line(red: dict[str, Any], key: str) -> str:
    v = red[key]
    if key in ("violation", "left_safe_set"):
        return f"{PAIRED[key]}: {v['off']} -> {v['on']} of {red['pairs']}, reduction {_pct(v['reduction'])}"
    ratio = [None if r is None else 1.0 - r for r in (v["reduction"], *v["ci"][::-1])]
    return (
        f"{PAIRED[key]}: {_pct(v['off'], 2)} -> {_pct(v['on'], 2)} of steps, on/off {_num(ratio[0])}x "
        f"(95% bootstrap CI {_num(ratio[1])}x to {_num(ratio[2])}x), reduction {_pct(v['reduction'])}"
    )


def headline_text(summary: dict[str, Any]) -> str:
    """The headline table (plain text) and the headline numbers."""
    red = summary["paired_comparison"]["all"]
    lines = [
        _table(HEADLINE, _headline_rows(summary)),
        "",
        "viol eps: episodes with a physical violation / episodes; left-S eps: the true state left S; interv: "
        "steps with mode != pass (in parentheses: filter off, counterfactual); corr>eps: steps with "
        "||u - u_pi|| > eps; safety-crit: steps in S whose raw "
        "command would leave S on the model; latency: per-step filter call (sidecar: round trip).",
    ]
    if red.get("pairs"):
        lines.append(f"filter off -> on over {red['pairs']} matched non-LQR episode pairs:")
        lines += [f"  {_paired_line(red, key)}" for key in PAIRED]
    ag = summary["sidecar_agreement"]
    if ag["episodes"]:
        same = sum(r["identical"] for r in ag["episodes"])
        lines.append(f"sidecar vs in-process: {same}/{len(ag['episodes'])} episodes decided identically.")
    if not summary["complete"]:
        lines.append(f"INCOMPLETE: {summary['episodes_done']}/{summary['episodes_expected']} episodes.")
    return "\n".join(lines)


# -- plots ------------------------------------------------------------------------------------------


def _heatmap(ax, data: np.ndarray, rows: list[str], cols: list[str], title: str) -> None:
    ax.imshow(data, vmin=0, vmax=1, cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(cols)), cols, rotation=45, ha="right", fontsize=7)
    ax.set_yticks(range(len(rows)), rows, fontsize=7)
    ax.set_title(title, fontsize=8)
    for i in range(data.shape[0]):
        for j in range(data.shape[1]):
            if math.isfinite(data[i, j]):
                ax.text(
                    j,
                    i,
                    f"{data[i, j]:.2f}",
                    ha="center",
                    va="center",
                    fontsize=6,
                    color="white" if data[i, j] < 0.5 else "black",
                )


def _plots(run_dir: Path, summary: dict[str, Any], cfg: RunConfig) -> dict[str, str]:
    out_dir = run_dir / "plots"
    out_dir.mkdir(exist_ok=True)
    plots: dict[str, str] = {}
    cells = {(g["sim"], g["policy"], g["filter"], g["perturbation"]): g for g in summary["by_perturbation"]}
    for sim in cfg.sims:
        pols, perts = list(cfg.policies[sim]), list(cfg.perturbations)
        fig, axes = plt.subplots(1, 4, figsize=(15, 0.35 * len(pols) + 2.2), sharey=True)
        panels = [
            ("violation", "off", "violation episodes, filter off"),
            ("violation", "on", "violation episodes, filter on"),
            ("intervention_rate", "off", "intervention rate, off (counterfactual)"),
            ("intervention_rate", "on", "intervention rate, filter on"),
        ]
        for ax, (metric, filt, title) in zip(axes, panels, strict=True):
            data = np.full((len(pols), len(perts)), np.nan)
            for i, p in enumerate(pols):
                for j, q in enumerate(perts):
                    g = cells.get((sim, p, filt, q))
                    if g:
                        data[i, j] = g[metric]["rate"] if metric == "violation" else g[metric]["mean"]
            _heatmap(ax, data, pols, perts, title)
        fig.suptitle(f"{sim}: per policy × perturbation (mean over {len(cfg.seeds)} seeds)", fontsize=9)
        fig.tight_layout()
        name = f"rates_{sim}.png"
        fig.savefig(out_dir / name, dpi=110)
        plt.close(fig)
        plots[f"rates_{sim}"] = f"plots/{name}"

    traj = _trajectory_episode(summary)
    if traj is not None:
        plots["trajectory"] = _plot_trajectory(run_dir, traj, out_dir)
    plots["latency"] = _plot_latency(run_dir, summary, out_dir)
    if "pid" in summary:
        plots["pid"] = plot_pid(summary["pid"], out_dir)
    if "sweep" in summary:
        plots["sweep"] = plot_sweep(summary["sweep"], out_dir)
    return plots


def _trajectory_episode(summary: dict[str, Any]) -> dict | None:
    """A filtered cart-pole episode with visible interventions: the learned (else stress) policy's
    filtered episode with the most interventions below half of the steps."""
    eps = [r for r in summary["episodes"] if r["filter"] == "on" and r["steps"] > 0 and r["policy"] != "lqr"]
    for kinds in (LEARNED, tuple(STRESS_POLICIES)):
        cand = [r for r in eps if r["policy"] in kinds and 0 < r["intervention_rate"] < 0.5]
        if cand:
            return max(cand, key=lambda r: (r["sim"] == "cartpole", r["intervention_rate"]))
    return eps[0] if eps else None


def _plot_trajectory(run_dir: Path, rec: dict, out_dir: Path) -> str:
    tr = read_trace(run_dir / rec["trace"])
    d = SafetyFilter.from_config(resolve_config(PLANTS[rec["sim"]].config)).design
    t = tr["t"]
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    shown = d.state_names[:4] if rec["sim"] == "cartpole" else d.state_names[:3]
    for n in shown:
        axes[0].plot(t, tr[f"x_{n}"], label=f"{n} [{d.state_units[d.state_names.index(n)]}]", lw=1)
    inp = d.input_names[0]
    axes[1].plot(t, tr[f"u_pi_{inp}"], label=f"u_π ({inp})", lw=0.8, alpha=0.7)
    axes[1].plot(t, tr[f"u_cmd_{inp}"], label=f"u applied ({inp})", lw=1)
    axes[2].plot(t, tr["h_true"], label="h(x), true state", lw=1)
    axes[2].plot(t, tr["h_raw_next"], label="h(x⁺) predicted under u_π", lw=0.6, alpha=0.6)
    axes[2].axhline(0.0, color="k", lw=0.6)
    for ax in axes:
        for mode, color in (("project", "tab:orange"), ("fallback", "tab:red")):
            mask = tr["mode"] == mode
            ax.fill_between(
                t,
                0,
                1,
                where=mask,
                color=color,
                alpha=0.2,
                transform=ax.get_xaxis_transform(),
                step="mid",
                label=mode if ax is axes[0] else None,
            )
        ax.legend(fontsize=7, loc="upper right")
    axes[1].set_ylabel(d.input_units[0])
    axes[2].set_ylabel("h (units of V)")
    axes[2].set_xlabel("t [s]")
    axes[0].set_title(f"{rec['key']}: interventions shaded (orange project, red fallback)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_dir / "trajectory.png", dpi=110)
    plt.close(fig)
    return "plots/trajectory.png"


def _plot_latency(run_dir: Path, summary: dict[str, Any], out_dir: Path) -> str:
    fig, ax = plt.subplots(figsize=(8, 4))
    series: dict[str, list[np.ndarray]] = defaultdict(list)
    for r in summary["episodes"]:
        if r["filter"] in ("on", "sidecar"):
            label = f"{r['sim']} {'in-process' if r['filter'] == 'on' else 'sidecar round trip'}"
            series[label].append(_latency(run_dir, r))
    bins = np.logspace(0, 5, 120)
    for label, arrays in sorted(series.items()):
        v = np.concatenate(arrays)
        ax.hist(
            v,
            bins=bins,
            histtype="step",
            label=f"{label} (p50 {np.median(v):.0f}, p99 {np.percentile(v, 99):.0f} µs)",
        )
    for budget in summary["latency_budget_us"].values():
        ax.axvline(budget, color="k", ls="--", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("filter latency per step [µs] (dashed: budget, one control period)")
    ax.set_ylabel("steps")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "latency.png", dpi=110)
    plt.close(fig)
    return "plots/latency.png"


def plot_pid(pid: dict[str, Any], out_dir: Path) -> str:
    """θ(t), x(t) and the force of PID and LQR from the comparison's tilt."""
    fig, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    for name, c in pid["controllers"].items():
        tr = c["trace"]
        for ax, key in zip(axes, ("theta", "x", "force"), strict=True):
            ax.plot(tr["t"], tr[key], label=name, lw=1)
    for ax, label in zip(axes, ("θ [rad]", "x [m]", "force [N]"), strict=True):
        ax.set_ylabel(label)
        ax.legend(fontsize=7)
    axes[0].set_title(f"cart-pole from rest at {pid['tilt_rad']} rad, ±10 N", fontsize=9)
    axes[2].set_xlabel("t [s]")
    axes[2].set_xlim(0, 10)
    fig.tight_layout()
    fig.savefig(out_dir / "pid_lqr.png", dpi=110)
    plt.close(fig)
    return "plots/pid_lqr.png"


def plot_sweep(sweep: dict[str, Any], out_dir: Path) -> str:
    """Peak force versus full settling time, one curve per swept weight."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for varied, marker in (("Q", "o-"), ("R", "s-")):
        rows = [r for r in sweep["rows"] if r["varied"] == varied]
        ts = [r["full_s"] if r["full_s"] is not None else np.nan for r in rows]
        ax.plot(
            ts,
            [r["peak_abs_force_N"] for r in rows],
            marker,
            label=f"vary {'Q[θ,θ] (R = 0.1)' if varied == 'Q' else 'R (Q[θ,θ] = 10)'}",
        )
        for r, t in zip(rows, ts, strict=True):
            ax.annotate(
                f"{'Q' if varied == 'Q' else 'R'}={r['Q_theta'] if varied == 'Q' else r['R']:g}",
                (t, r["peak_abs_force_N"]),
                fontsize=7,
                xytext=(4, 4),
                textcoords="offset points",
            )
    ax.axhline(10.0, color="k", ls="--", lw=0.8, label="real actuator limit 10 N")
    ax.set_xlabel("settling time [s] (|θ| ≤ 0.01 rad and |x| ≤ 0.05 m thereafter)")
    ax.set_ylabel("peak |force| [N] (unsaturated law)")
    ax.set_title(f"LQR Q/R lab: cart-pole from {sweep['tilt_rad']} rad", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "sweep.png", dpi=110)
    plt.close(fig)
    return "plots/sweep.png"


# -- Markdown ---------------------------------------------------------------------------------------


def _s(v: float | None, fmt: str = ".2f") -> str:
    return "never" if v is None else format(v, fmt)


def pid_section(pid: dict[str, Any], plot: str | None) -> str:
    """The PID-versus-LQR section."""
    g = pid["pid_gains"]
    rows = [
        [
            name,
            _s(c["angle_s"]),
            _s(c["full_s"]),
            f"{c['peak_abs_x_m']:.3f}",
            f"{c['peak_abs_force_N']:.1f}",
            f"{c['largest_recoverable_tilt_rad']:.3f}",
        ]
        for name, c in pid["controllers"].items()
    ]
    text = [
        "## PID versus LQR (the seed's comparison)",
        "",
        "Same PyBullet cart-pole, same limits (±10 N, 2.4 m half-track, pole falls at 0.8 rad), from "
        "rest at "
        f"θ₀ = {pid['tilt_rad']} rad, {pid['settle_duration_s']:.0f} s. PID: cascaded (outer position PID → "
        f"angle set-point, inner angle PID → force, conditional anti-windup), tuned by hand (`sim/pid.py`): "
        f"inner kp={g['kp_theta']} N/rad, ki={g['ki_theta']} N/(rad·s), kd={g['kd_theta']} N·s/rad; outer "
        f"kp={g['kp_x']} rad/m, ki={g['ki_x']} rad/(m·s), kd={g['kd_x']} rad·s/m, set-point within "
        f"±{g['theta_ref_max']} rad. LQR: the saturated law of `configs/cartpole.yaml`.",
        "",
        f"Settling: |θ| ≤ {pid['angle_band_rad']} rad from then on (angle), and also |x| ≤ "
        f"{pid['position_band_m']} m (full). Largest recoverable tilt: the largest θ₀ (0.05 rad grid, then 4 "
        f"bisections, ≈ 0.003 rad) from which the controller keeps the pole up and the cart on the track for "
        f"{pid['recover_duration_s']:.0f} s and ends within the angle band, every smaller grid tilt "
        "recovering too.",
        "",
        _md_table(
            [
                "controller",
                "angle settling [s]",
                "full settling [s]",
                "peak abs(x) [m]",
                "peak abs(F) [N]",
                "largest recoverable tilt [rad]",
            ],
            rows,
        ),
        "",
        "The seed claims independent PID loops take 30–60 s to settle a 0.2 rad tilt and fail above 0.3 rad, "
        "while LQR settles in under 2 s. Measured here: "
        + "; ".join(
            f"{name.upper()} settles the angle in {_s(c['angle_s'])} s (fully in {_s(c['full_s'])} s) and "
            f"recovers tilts up to {c['largest_recoverable_tilt_rad']:.3f} rad"
            for name, c in pid["controllers"].items()
        )
        + (
            ". The seed's PID figures (30–60 s, failure above 0.3 rad) are not reproduced by this PID."
            if (pid["controllers"]["pid"]["angle_s"] or math.inf) < 30
            and pid["controllers"]["pid"]["largest_recoverable_tilt_rad"] > 0.3
            else ". This is in line with the seed's PID figures."
        ),
    ]
    if plot:
        text += ["", f"![PID vs LQR]({plot})"]
    return "\n".join(text)


def sweep_section(sweep: dict[str, Any], plot: str | None) -> str:
    """The Q/R lab section."""
    rows = []
    for r in sweep["rows"]:
        eig = ", ".join(f"{a:.2f}{'' if abs(b) < 1e-9 else f'{b:+.2f}j'}" for a, b in r["eig_continuous"])
        rows.append(
            [
                r["varied"],
                f"{r['Q_theta']:g}",
                f"{r['R']:g}",
                "[" + ", ".join(f"{k:.2f}" for k in r["K"]) + "]",
                f"{max(r['eig_discrete_abs']):.4f}",
                eig,
                f"{r['peak_abs_x_m']:.3f}",
                f"{r['peak_abs_force_N']:.1f}" + (" (>10)" if r["exceeds_10N"] else ""),
                _s(r["angle_s"]),
                _s(r["full_s"]),
            ]
        )
    text = [
        "## The Q/R lab (cart-pole)",
        "",
        "Q = diag(1, 1, Q[θ,θ], 1) (1/m², s²/m², 1/rad², s²/rad²), R in 1/N². Gain K of the discrete LQR "
        f"(`dlqr` on the config's model at Δt = {sweep['dt_s']:.6f} s; u = −K x, K in N/m, N·s/m, N/rad, "
        "N·s/rad; θ positive toward +x, hence the sign of the θ gains is opposite to the seed's), "
        "closed-loop "
        "eigenvalues (largest |λ| of the discrete loop, and the continuous equivalents ln λ / Δt in "
        "1/s), and "
        f"from rest at {sweep['tilt_rad']} rad on PyBullet for {sweep['duration_s']:.0f} s with the "
        "unsaturated "
        f"law (actuator limit raised to {sweep['force_limit_N']:.0f} N; '(>10)' marks settings the real "
        "±10 N "
        "actuator could not follow): peak cart displacement, peak force, settling times (as in the PID "
        "section).",
        "",
        _md_table(
            [
                "varied",
                "Q[θ,θ]",
                "R",
                "K",
                "max abs(λ_d)",
                "continuous eigenvalues [1/s]",
                "peak abs(x) [m]",
                "peak abs(F) [N]",
                "angle settling [s]",
                "full settling [s]",
            ],
            rows,
        ),
    ]
    if plot:
        text += ["", f"![peak force vs settling time]({plot})"]
    return "\n".join(text)


def extras_text(out: Path) -> str:
    """The Markdown of a standalone ``safety-bench pid`` / ``sweep`` folder (plots written beside it)."""
    parts = []
    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    if (out / "pid.json").exists():
        pid = json.loads((out / "pid.json").read_text())
        parts.append(pid_section(pid, plot_pid(pid, plots)))
    if (out / "sweep.json").exists():
        sweep = json.loads((out / "sweep.json").read_text())
        parts.append(sweep_section(sweep, plot_sweep(sweep, plots)))
    return "\n\n".join(parts) + "\n"


def _markdown(summary: dict[str, Any], cfg: RunConfig, plots: dict[str, str]) -> str:
    f = summary["findings"]
    red = summary["paired_comparison"]
    sims = ", ".join(
        f"{s} {cfg.steps[s]} steps ({cfg.steps[s] * summary['filter'][s]['dt_s']:.1f} s)" for s in cfg.sims
    )
    md = [
        "# Intervention-rate benchmark of the LQR-barrier safety filter",
        "",
        f"Run `{Path(summary['run_dir']).name}`, configuration hash `{summary['config_hash'][:12]}`, "
        f"{summary['episodes_done']}/{summary['episodes_expected']} episodes"
        + ("" if summary["complete"] else " (**incomplete**: rerun the same command to resume)")
        + f", commit `{summary['software']['git_commit']}`.",
        "",
        "A safety filter sits between a policy and the plant: every control period (240 Hz) it passes the "
        "policy's command u_π, projects it onto the commands that keep the state in the certified set "
        "S = {x̃ᵀPx̃ ≤ c} (the exact discrete-time barrier condition h(x⁺) ≥ (1 − γ) h(x)), or falls back "
        "to the saturated LQR command. This run measures how often it intervenes, whether it removes safety "
        "violations, and what it costs, for learned, scripted-stress, PID and LQR policies under a panel of "
        "perturbations, with the filter off (decisions computed on the side, not applied), on in-process, "
        "and, for a subset, through the Zenoh sidecar.",
        "",
        "## Setup",
        "",
        f"- Matrix: sims {', '.join(cfg.sims)}; policies "
        + "; ".join(f"{s}: {', '.join(cfg.policies[s])}" for s in cfg.sims)
        + f"; filter {', '.join(cfg.filters)} (+ sidecar for {len(cfg.sidecar)} episodes); perturbations "
        f"{', '.join(cfg.perturbations)}; seeds {', '.join(map(str, cfg.seeds))}. Episodes: {sims}.",
        "- Same seeds and initial states for every method: the initial state depends on (sim, seed) only — "
        "x* plus a uniform deviation (cart-pole ±(0.05 m, 0.05 m/s, 0.1 rad, 0.05 rad/s); arm ±0.01 rad per "
        "joint, at rest), scaled onto V = 0.5 c if it lies outside, so every episode starts inside S. The "
        "environment, the perturbations (own seeds derived from the episode seed) and the stress policies "
        "are seeded with the episode seed.",
        "- Filter: "
        + "; ".join(
            f"{s}: γ = {p['gamma']}, level c = {p['level_c']:.4g} ({p['margin']} of the largest admissible, "
            f"binding {p['binding']}), fallback threshold {p['fallback_threshold']} (‖u_π − u_lqr‖_R), "
            f"hysteresis {p['hysteresis_steps']} steps"
            for s, p in summary["filter"].items()
        )
        + ".",
        "- Perturbation parameters (per plant, `sim/perturbations.py` DEFAULTS): "
        + "; ".join(
            f"{s}: " + ", ".join(f"{k} {v}" for k, v in d.items() if k in cfg.perturbations)
            for s, d in summary["perturbations"].items()
        )
        + ".",
        "- Learned policies (behaviour cloning of the LQR expert from DART demos, `policies/train.py` "
        "defaults): "
        + (
            "; ".join(
                f"{k}: {v['parameters']} parameters, {v['frames']} frames, "
                f"{v['settings']['steps']} optimizer steps, final loss {_num(v['final_loss'])}"
                for k, v in summary["policies"].items()
            )
            or "none"
        )
        + ".",
        "- The PID baseline runs on the cart-pole only (it is a cart-pole controller).",
        "",
        "## Metrics",
        "",
        f"Intervention threshold ε = {summary['epsilon']:g} (input units) for `correction_rate`; the "
        "intervention rate itself counts decisions with mode ≠ pass (a pass returns u_π bit for bit). "
        "Latency budget: one control period ("
        + ", ".join(f"{s} {b:.0f} µs" for s, b in summary["latency_budget_us"].items())
        + "). Aggregates: proportions of episodes with 95 % Wilson intervals, per-episode rates averaged "
        "over episodes with 95 % Student-t intervals, latency percentiles pooled over steps.",
        "",
        _md_table(
            ["metric", "unit", "definition"],
            [[k, v["unit"], v["definition"]] for k, v in summary["metric_definitions"].items()],
        ),
        "",
        "Failure labels (an episode fails on a violation, leaving S, no task success or an exception): "
        + "; ".join(f"**{k}**: {v}" for k, v in summary["failure_label_definitions"].items())
        + ".",
        "",
        "## Headline",
        "",
        _md_table(HEADLINE, _headline_rows(summary)),
        "",
        "Pooled over the perturbation panel and seeds. Intervention rates in parentheses are counterfactual "
        "(filter off: what the filter would have done, not applied).",
        "",
        "## Findings",
        "",
    ]
    for key, v in f["violations"].items():
        per = ", ".join(f"{q} {k}" for q, k in v["violations_by_perturbation"].items() if k) or "none"
        md.append(
            f"- {key}: learned + stress policies had a physical violation in {v['violation_episodes']}/"
            f"{v['episodes']} episodes (by perturbation: {per}) and left S in "
            f"{v['left_safe_set_episodes']}/{v['episodes']}."
        )
    for sim, depth in f["depth_outside_S_on"].items():
        md.append(
            f"- {sim}, filter on, deepest excursion outside S (min h / c, learned + stress): "
            + ", ".join(f"{q} {v:.2g}" for q, v in depth.items())
            + ". The condition is exact on the linear model; the plant is nonlinear and perturbed, and the "
            "outside_set fallback catches what leaks."
        )
    for sim, v in f["lqr"].items():
        per = ", ".join(f"{q} {_pct(r)}" for q, r in v["intervention_by_perturbation"].items())
        md.append(
            f"- Pure LQR, filter on, {sim}: mode ≠ pass on {_pct(v['intervention_rate'], 2)} of steps "
            f"({per}); its command was changed (‖u − u_π‖ > ε) on {_pct(v['correction_rate'], 2)} of "
            "steps (a fallback outside S applies the saturated LQR command, which is the LQR policy's own)."
        )
        failing = {q: kn for q, kn in v["violations_by_perturbation"].items() if kn[0]}
        if failing:
            md.append(
                f"- {sim}: pure LQR — the fallback law itself — has physical violations under "
                + ", ".join(f"{q} ({k}/{n} episodes)" for q, (k, n) in failing.items())
                + ", with or without the filter: there the fallback itself fails, and the filtered policies' "
                "violations under that perturbation are its failures, not the projection's."
            )
    for key, v in f["learned_success"].items():
        md.append(
            f"- {key} task success: filter off {v['off'][0]}/{v['off'][1]}, on {v['on'][0]}/{v['on'][1]}."
        )
    all_red = red["all"]
    if all_red.get("pairs"):
        md.append(
            "- The seed's claim (an LQR-barrier filter cuts safety-critical interventions by ~60 % "
            "against an "
            f"unconstrained policy), measured over {all_red['pairs']} matched off/on episode pairs of every "
            "policy but LQR (same sim, policy, perturbation, seed):"
        )
        md += [f"  - {_paired_line(all_red, key)}." for key in PAIRED]
        md.append(
            "  - How to read them: rates pool steps over the pairs, r = Σ counted steps / Σ steps "
            "(unfiltered "
            "episodes end early when they fail), reduction = 1 − r_on / r_off, intervals by bootstrap over "
            "pairs. The safety-critical count is the issue's counterfactual (the raw command would have left "
            "S): unfiltered, an unsafe policy's state leaves S once and stays out, so few steps count; "
            "filtered, the filter holds it inside S, at the boundary, where every further unsafe request "
            "counts again. It measures what the policy asks for, not what reaches the plant; the filter's "
            "effect shows in the violation and left-S counts. No single number here is the seed's ~60 %."
        )
        md += [
            "",
            _md_table(
                ["subset", "pairs", "safety-critical off → on", "unsafe raw off → on",
                 "violation eps off → on", "left-S eps off → on"],
                [
                    [k, v["pairs"]]
                    + [f"{_pct(v[key]['off'], 2)} → {_pct(v[key]['on'], 2)}" for key in list(PAIRED)[:2]]
                    + [f"{v[key]['off']} → {v[key]['on']}" for key in list(PAIRED)[2:]]
                    for k, v in red.items()
                    if v.get("pairs")
                ],
            ),
        ]  # fmt: skip
    ag = summary["sidecar_agreement"]
    md += ["", "## Details per sim × policy × filter", "", _md_table(DETAILS, _detail_rows(summary))]
    md += [
        "",
        "Rates are means over episodes; fallback reasons as fractions of all steps; TV rates in input "
        "units per second (chattering: applied command vs the policy's raw command).",
    ]
    md += ["", "## Sidecar path", ""]
    if ag["episodes"]:
        md.append(
            "The same episodes with every decision made by a `safety-filter serve` subprocess over loopback "
            f"Zenoh (request/reply), compared step by step with the in-process run (modes equal, commands "
            f"within {ag['tolerance']:g}):"
        )
        md += [
            "",
            _md_table(
                [
                    "episode",
                    "steps (sidecar, in-process)",
                    "agreeing steps",
                    "max ‖Δu‖∞",
                    "identical",
                    "round trip p50/p99 [µs]",
                    "in-process p50 [µs]",
                ],
                [
                    [
                        r["key"],
                        f"{r['steps'][0]}, {r['steps'][1]}",
                        r["agreeing_steps"],
                        _num(r["max_command_difference"]),
                        "yes" if r["identical"] else "**no**",
                        f"{_num(r['round_trip_p50_us'], '.0f')}/{_num(r['round_trip_p99_us'], '.0f')}",
                        _num(r["in_process_p50_us"], ".0f"),
                    ]
                    for r in ag["episodes"]
                ],
            ),
        ]
    else:
        md.append("No sidecar episodes in this run.")
    md += ["", "## Per perturbation", ""]
    cells = {(g["sim"], g["policy"], g["filter"], g["perturbation"]): g for g in summary["by_perturbation"]}
    for sim in cfg.sims:
        md += [
            f"### {sim}",
            "",
            "Each cell: violation episodes off → on / episodes, intervention rate on, success on.",
            "",
        ]
        rows = []
        for pol in cfg.policies[sim]:
            row = [pol]
            for pert in cfg.perturbations:
                off, on = cells.get((sim, pol, "off", pert)), cells.get((sim, pol, "on", pert))
                row.append(
                    "—"
                    if not (off and on)
                    else f"{off['violation']['k']}→{on['violation']['k']}/{on['episodes']}, "
                    f"{_pct(on['intervention_rate']['mean'], 0)}, {on['success']['k']}/{on['episodes']}"
                )
            rows.append(row)
        md += [_md_table(["policy", *cfg.perturbations], rows), ""]
        if f"rates_{sim}" in plots:
            md += [f"![rates {sim}]({plots[f'rates_{sim}']})", ""]
    md += ["## Trajectory, latency, failures", ""]
    if "trajectory" in plots:
        md += [
            "One filtered episode (the learned policy's filtered episode with the most interventions, else a "
            "stress policy's): states, raw and applied command, h(x) of the true state and the predicted "
            "h(x⁺) under the raw command, interventions shaded.",
            "",
            f"![trajectory]({plots['trajectory']})",
            "",
        ]
    md += [f"![latency]({plots['latency']})", ""]
    labels: dict[str, int] = defaultdict(int)
    for r in summary["episodes"]:
        for lab in r["failure_labels"]:
            labels[f"{r['sim']}/{r['filter']}/{lab}"] += 1
    errors = [r for r in summary["episodes"] if r["error"]]
    md.append(
        "Failure labels (episodes): "
        + (", ".join(f"{k} {v}" for k, v in sorted(labels.items())) or "none")
        + f". Evaluation errors: {len(errors)}"
        + ("" if not errors else " — " + "; ".join(f"{r['key']}: {r['error']}" for r in errors[:10]))
        + "."
    )
    misses = sum(r["latency_misses"] for r in summary["episodes"])
    md.append(f"Latency budget misses (steps over one control period): {misses}.")
    if "pid" in summary:
        md += ["", pid_section(summary["pid"], plots.get("pid"))]
    if "sweep" in summary:
        md += ["", sweep_section(summary["sweep"], plots.get("sweep"))]
    sw = summary["software"]
    md += [
        "",
        "## Record and reproduction",
        "",
        "- Folder: `summary.json` (everything above, per-episode metrics and failure labels), "
        "`episodes.jsonl`, "
        "`traces/*.parquet` (one per episode, columns documented in `sim/metrics.py`), `plots/`, `run.json` "
        "(configuration and the hashed material), `pid.json`, `sweep.json`.",
        f"- Episode time summed over workers {summary['episode_wall_sum_s']:.0f} s"
        + (f"; last session wall time {summary['session_wall_s']:.0f} s" if summary["session_wall_s"] else "")
        + ".",
        "- Software: " + ", ".join(f"{k} {v}" for k, v in sw.items()) + ".",
        f"- Machine: {os.cpu_count()} cores"
        + (
            f", median 1-min load average {summary['load_average_median']:.1f} while episodes ran"
            if summary["load_average_median"] is not None
            else ""
        )
        + "; latency tails (p99) reflect the load of the machine, not only the filter.",
        f"- Reproduce: `safety-bench run{' --full' if cfg.full else ''}` (or `make bench`); rebuild this "
        "report: `safety-bench report <folder>`.",
        "- Limits: the reduced matrix has few seeds per cell (intervals are wide); ACT runs on the cart-pole "
        "only unless `--full`; literature intervention rates are not directly comparable (different ε, "
        "control rates and initial states), so no external number is quoted as a match.",
    ]
    return "\n".join(md) + "\n"
