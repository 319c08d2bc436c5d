"""The text of a benchmark run: the plain-text headline printed by ``safety-bench`` and ``report.md``,
rendered from the Jinja2 templates in ``sim/bench/templates/`` with the run's own summary and
configuration, so that the prose cannot drift from the parameters it describes.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import jinja2

from sim.bench.matrix import RunConfig
from sim.bench.stats import CONFIDENCE, SEED_REDUCTION_CLAIM

__all__ = ["EXTRAS", "extras_text", "headline_text", "markdown"]

EXTRAS = ("pid", "sweep", "blend")
"""The extras a run folder may hold as ``<name>.json`` (PID comparison, Q/R lab, blend lab)."""
ONESTEP_TARGET = 5.0
"""Issue 14's target: the predictive filter cuts the steps spent in fallback after a push ≥ 5× against the
one-step filter."""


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
    "certified / recovery / backup",
    "unsafe steps",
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
                " / ".join(
                    _pct(g[k]["mean"]) for k in ("certified_rate", "recovery_rate", "backup_plan_rate")
                ),
                _num(g["unsafe_steps"]["mean"]),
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


def _onestep_line(key: str, v: dict[str, Any]) -> str:
    """The predictive filter against the one-step filter (``on_onestep``) on one sim/perturbation."""
    if v["cut"] is not None:
        cut = f"{v['cut']:.1f}x"
    else:  # no fallback step with the predictive filter
        cut = "all removed" if v["fallback_steps_onestep"] else "none either way"
    return (
        f"{key}, non-stress policies, {v['episodes']} episodes each: predictive filter (on) "
        f"{v['fallback_steps_on']:.0f} vs one-step filter {v['fallback_steps_onestep']:.0f}, cut {cut}"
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
    for key, v in summary["findings"].get("onestep", {}).items():
        lines.append(f"fallback steps, {_onestep_line(key, v)}")
    ag = summary["sidecar_agreement"]
    if ag["episodes"]:
        same = sum(r["identical"] for r in ag["episodes"])
        lines.append(f"sidecar vs in-process: {same}/{len(ag['episodes'])} episodes decided identically.")
        lines += [f"  {r['key']}: {_first_difference(r)}" for r in ag["episodes"] if not r["identical"]]
    if not summary["complete"]:
        lines.append(f"INCOMPLETE: {summary['episodes_done']}/{summary['episodes_expected']} episodes.")
    return "\n".join(lines)


def _s(v: float | None, fmt: str = ".2f") -> str:
    return "never" if v is None else format(v, fmt)


def _eig(pairs: list[list[float]]) -> str:
    return ", ".join(f"{a:.2f}{'' if abs(b) < 1e-9 else f'{b:+.2f}j'}" for a, b in pairs)


def _spread(values: list[float], units: list[str]) -> str:
    """Half-widths with their units, runs of equal entries collapsed: ``0.01 rad ×7, 0 rad/s ×7``."""
    runs: list[list] = []
    for v, u in zip(values, units, strict=True):
        if runs and runs[-1][:2] == [v, u]:
            runs[-1][2] += 1
        else:
            runs.append([v, u, 1])
    return ", ".join(f"{v:g} {u}" + (f" ×{k}" if k > 1 else "") for v, u, k in runs)


def _pid_rows(pid: dict[str, Any]) -> list[list[str]]:
    return [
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


def _sweep_rows(sweep: dict[str, Any]) -> list[list[str]]:
    limit = f" (>{sweep['real_force_limit_N']:g})"
    return [
        [
            r["varied"],
            f"{r['Q_theta']:g}",
            f"{r['R']:g}",
            "[" + ", ".join(f"{k:.2f}" for k in r["K"]) + "]",
            f"{max(r['eig_discrete_abs']):.4f}",
            _eig(r["eig_continuous"]),
            f"{r['peak_abs_x_m']:.3f}",
            f"{r['peak_abs_force_N']:.1f}" + (limit if r["exceeds_limit"] else ""),
            _s(r["angle_s"]),
            _s(r["full_s"]),
        ]
        for r in sweep["rows"]
    ]


def _blend_rows(blend: dict[str, Any]) -> list[list[str]]:
    return [
        [
            r["policy"],
            _num(r["threshold"], "g"),
            str(r["episodes"]),
            _pct(r["success"], 0),
            _num(r["unsafe_steps"], ".1f"),
            _pct(r["violation"], 0),
            _pct(r["intervention_rate"]),
            _pct(r["certified_rate"]),
        ]
        for r in blend["rows"]
    ]


def _metric_rows(summary: dict[str, Any]) -> list[list[str]]:
    return [[k, v["unit"], v["definition"]] for k, v in summary["metric_definitions"].items()]


def _paired_rows(red: dict[str, Any]) -> list[list[str]]:
    keys = list(PAIRED)
    return [
        [k, v["pairs"]]
        + [f"{_pct(v[key]['off'], 2)} → {_pct(v[key]['on'], 2)}" for key in keys[:2]]
        + [f"{v[key]['off']} → {v[key]['on']}" for key in keys[2:]]
        for k, v in red.items()
        if v.get("pairs")
    ]


def _first_difference(row: dict[str, Any]) -> str:
    """Where a sidecar episode first departs from its in-process twin, and both sides' reasons there."""
    first = row.get("first_difference")
    if first is None:
        return "—" if row["identical"] else "an error in the episode"
    return f"step {first['step']}, reason {first['sidecar']} (sidecar) / {first['in_process']} (in-process)"


def _agreement_rows(ag: dict[str, Any]) -> list[list[str]]:
    return [
        [
            r["key"],
            f"{r['steps'][0]}, {r['steps'][1]}",
            r["agreeing_steps"],
            _num(r["max_command_difference"]),
            "yes" if r["identical"] else "**no**",
            f"{_num(r['round_trip_p50_us'], '.0f')}/{_num(r['round_trip_p99_us'], '.0f')}",
            _num(r["in_process_p50_us"], ".0f"),
            _first_difference(r),
        ]
        for r in ag["episodes"]
    ]


def _environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.PackageLoader("sim.bench", "templates"),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
        autoescape=False,  # Markdown, not HTML
    )
    env.filters.update(pct=_pct, num=_num, s=_s)
    env.globals.update(
        md_table=_md_table,
        spread=_spread,
        pid_rows=_pid_rows,
        sweep_rows=_sweep_rows,
        blend_rows=_blend_rows,
        metric_rows=_metric_rows,
        paired_rows=_paired_rows,
        agreement_rows=_agreement_rows,
        paired_line=_paired_line,
        onestep_line=_onestep_line,
        onestep_target=ONESTEP_TARGET,
        PAIRED=PAIRED,
        seed_reduction=SEED_REDUCTION_CLAIM,
        confidence=CONFIDENCE,
        inf=math.inf,
    )
    return env


def markdown(summary: dict[str, Any], cfg: RunConfig, plots: dict[str, str]) -> str:
    """``report.md`` of a run: ``templates/report.md.j2`` filled from the summary, the run's matrix and
    the plot paths."""
    labels: dict[str, int] = {}
    for r in summary["episodes"]:
        for lab in r["failure_labels"]:
            key = f"{r['sim']}/{r['filter']}/{lab}"
            labels[key] = labels.get(key, 0) + 1
    cells = {(g["sim"], g["policy"], g["filter"], g["perturbation"]): g for g in summary["by_perturbation"]}
    per_perturbation = {}
    for sim in cfg.sims:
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
        per_perturbation[sim] = rows
    return (
        _environment()
        .get_template("report.md.j2")
        .render(
            s=summary,
            cfg=cfg,
            plots=plots,
            run_name=Path(summary["run_dir"]).name,
            headline=_md_table(HEADLINE, _headline_rows(summary)),
            details=_md_table(DETAILS, _detail_rows(summary)),
            per_perturbation=per_perturbation,
            failure_counts=dict(sorted(labels.items())),
            errors=[r for r in summary["episodes"] if r["error"]],
            latency_misses=sum(r["latency_misses"] for r in summary["episodes"]),
            cpu_count=os.cpu_count(),
        )
    )


def extras_text(out: Path, plots: dict[str, str]) -> str:
    """The Markdown of a standalone ``safety-bench pid`` / ``sweep`` folder (``templates/extras.md.j2``)."""
    data = {
        name: json.loads((out / f"{name}.json").read_text())
        for name in EXTRAS
        if (out / f"{name}.json").exists()
    }
    return _environment().get_template("extras.md.j2").render(data=data, plots=plots)
