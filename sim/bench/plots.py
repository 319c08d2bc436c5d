"""The plots of a benchmark run (matplotlib, Agg, PNG in ``plots/``): intervention and violation rates
per policy × perturbation (filter off vs on), one trajectory with the interventions shaded and h(x),
latency histograms, PID vs LQR, and the Q/R lab's peak-force versus settling-time curve.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from policies import LEARNED, STRESS_POLICIES  # noqa: E402
from policies.base import load_design  # noqa: E402
from sim.bench.blend import plot_blend  # noqa: E402
from sim.bench.matrix import RunConfig, config_file  # noqa: E402
from sim.bench.record import read_trace  # noqa: E402
from sim.bench.summary import latencies  # noqa: E402

__all__ = ["draw", "plot_pid", "plot_sweep"]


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


def draw(run_dir: Path, summary: dict[str, Any], cfg: RunConfig) -> dict[str, str]:
    """Draw every plot of a run into ``run_dir/plots``; returns name → path relative to ``run_dir``."""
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
    if "blend" in summary:
        plots["blend"] = plot_blend(summary["blend"], out_dir)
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
    d = load_design(config_file(rec["sim"]))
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
            series[label].append(latencies(run_dir, r))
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
    axes[0].set_title(
        f"cart-pole from rest at {pid['tilt_rad']} rad, ±{pid['force_limit_N']:g} N", fontsize=9
    )
    axes[2].set_xlabel("t [s]")
    axes[2].set_xlim(0, 10)
    fig.tight_layout()
    fig.savefig(out_dir / "pid_lqr.png", dpi=110)
    plt.close(fig)
    return "plots/pid_lqr.png"


def plot_sweep(sweep: dict[str, Any], out_dir: Path) -> str:
    """Peak force versus full settling time, one curve per swept weight."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    q_theta = sweep["Q_base"][2]
    for varied, marker in (("Q", "o-"), ("R", "s-")):
        rows = [r for r in sweep["rows"] if r["varied"] == varied]
        ts = [r["full_s"] if r["full_s"] is not None else np.nan for r in rows]
        ax.plot(
            ts,
            [r["peak_abs_force_N"] for r in rows],
            marker,
            label=f"vary Q[θ,θ] (R = {sweep['R_base']:g})"
            if varied == "Q"
            else f"vary R (Q[θ,θ] = {q_theta:g})",
        )
        for r, t in zip(rows, ts, strict=True):
            ax.annotate(
                f"{'Q' if varied == 'Q' else 'R'}={r['Q_theta'] if varied == 'Q' else r['R']:g}",
                (t, r["peak_abs_force_N"]),
                fontsize=7,
                xytext=(4, 4),
                textcoords="offset points",
            )
    limit = sweep["real_force_limit_N"]
    ax.axhline(limit, color="k", ls="--", lw=0.8, label=f"real actuator limit {limit:g} N")
    ax.set_xlabel(
        f"settling time [s] (|θ| ≤ {sweep['angle_band_rad']:g} rad and |x| ≤ {sweep['position_band_m']:g} m"
        " thereafter)"
    )
    ax.set_ylabel("peak |force| [N] (unsaturated law)")
    ax.set_title(f"LQR Q/R lab: cart-pole from {sweep['tilt_rad']} rad", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "sweep.png", dpi=110)
    plt.close(fig)
    return "plots/sweep.png"
