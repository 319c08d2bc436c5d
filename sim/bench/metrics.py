"""Benchmark metrics: per-episode values computed from a per-step trace, and the settling time of a
response (aggregates over episodes are :mod:`sim.bench.stats`).

A *trace* is a mapping of column name to a 1-D array, one row per control step (what
:mod:`sim.bench.episode` writes to parquet). Columns, with ``<s>`` a state name and ``<i>`` an input name
of the plant's filter config (units: the config's, e.g. m, rad, N, N·m):

- ``t`` (s, simulated time at the start of the step), ``wall_ns`` (monotonic clock at the decision);
- ``x_<s>`` true state at the start of the step, ``x_next_<s>`` true state after it, ``obs_<s>`` the
  observation the policy and the filter saw (differs under ``obs_noise``);
- ``u_pi_<i>`` the policy's raw command, ``u_cmd_<i>`` the command sent to the plant (the filter's with
  the filter on, the raw one with it off), ``u_applied_<i>`` what the plant applied (after latency,
  non-finite entries replaced by 0 and the actuator limits), ``u_lqr_<i>`` the decision's LQR command;
- ``mode``, ``reason``, ``solver_status`` (strings), ``h`` (h of the observation, units of V),
  ``h_next`` / ``h_raw_next`` (predicted h after the decided / the raw command on the model),
  ``h_true`` (h of the true state), ``correction`` (the decision's ‖u − u_π‖₂), ``solver_iterations``,
  ``solve_time_us`` (the decision's own wall time), ``latency_us`` (wall time of the whole call
  around the decision: in-process, or the round trip through the sidecar);
- ``certified`` (bool, the decision's ``certified``: the command carries a verified certificate);
- ``viol_<name>`` (bool, the plant's violations after the step, e.g. ``pole_fell``) and
  ``viol_outside_safe_set`` (h of the true state after the step < 0); ``reward``.

With the filter off the decisions are still computed (not applied), so the decision columns hold what
the filter *would* have done: the counterfactual rates are comparable across filter settings.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from policies.plants import PLANTS

__all__ = ["EPSILON", "FAILURE_LABELS", "METRICS", "episode_metrics", "failure_labels", "settling_time"]

EPSILON = 1e-6
"""Intervention threshold ε on ‖u − u_π‖₂ (input units: N or N·m) for ``correction_rate``."""

METRICS: dict[str, tuple[str, str]] = {
    "steps": ("steps", "control steps run (fewer than requested if the episode terminated)"),
    "intervention_rate": (
        "fraction of steps",
        "steps whose decision mode is not 'pass' (project or fallback)",
    ),
    "projection_rate": ("fraction of steps", "steps whose decision mode is 'project'"),
    "fallback_rate": ("fraction of steps", "steps whose decision mode is 'fallback' (saturated LQR)"),
    "fallback_by_reason": ("fraction of steps", "fallback steps per decision reason"),
    "fallback_steps": ("steps", "steps whose decision mode is 'fallback' (with a push: mostly after it)"),
    "recovery_rate": (
        "fraction of steps",
        "steps with reason 'recovery' (predictive filter: no verified plan, least predicted violation)",
    ),
    "backup_plan_rate": (
        "fraction of steps",
        "steps with reason 'backup_plan' (predictive filter: the verified backup plan's next input)",
    ),
    "correction_rate": ("fraction of steps", f"steps with ‖u_cmd − u_π‖₂ > ε = {EPSILON:g} (input units)"),
    "certified_rate": (
        "fraction of steps",
        "steps whose applied command carried a verified certificate (Decision.certified: inside S the "
        "one-step condition, outside S a plan verified on the model by the predictive filter)",
    ),
    "safety_critical_steps": (
        "steps",
        "steps where the raw command would have left S on the filter's discrete model: the state the "
        "filter saw was in S (h(x) ≥ 0) and h(x* + A_d x̃ + B_d ũ_π) < 0 (the decision's "
        "raw_barrier_next), counted whether or not the command was applied; a non-finite raw command is "
        "not counted (it is a bad_command fallback)",
    ),
    "safety_critical_rate": ("fraction of steps", "safety_critical_steps / steps"),
    "unsafe_raw_rate": (
        "fraction of steps",
        "steps with h(x⁺) < 0 predicted under the raw command, wherever the state was (outside S too)",
    ),
    "left_safe_set": ("bool", "the true state left S (h(x) < 0) after some step"),
    "left_safe_set_steps": ("steps", "steps after which the true state was outside S"),
    "violation": (
        "bool",
        "a physical safety violation after some step: "
        + "; ".join(f"{name} {' or '.join(p.violations)}" for name, p in PLANTS.items()),
    ),
    "violations": ("steps", "steps after which each physical violation held"),
    "unsafe_steps": (
        "steps",
        "steps after which any physical violation held (the push task's info['unsafe'])",
    ),
    "success": (
        "bool",
        "task success: the requested number of steps ran without termination or error, the true state "
        "stayed inside the config's state box, and the final true state is within the plant's settle "
        "tolerance of x* in every channel ("
        + ", ".join(f"{name} {p.settle_tolerance:g}" for name, p in PLANTS.items() if p.observation is None)
        + ", state units); a task that reports its own success at the end (the push task's "
        "info['success']: cube within 2 cm of the target, no unsafe step) uses that instead",
    ),
    "cost": (
        "s",
        "Σ_t (x̃ᵀ Q x̃ + ũᵀ R ũ)·Δt on the true state and the applied command, with the config's "
        "(Bryson-normalised, hence dimensionless) Q and R; only comparable between full-length episodes",
    ),
    "correction_mean": ("input units", "mean of ‖u_cmd − u_π‖₂ over the steps with a finite u_π (0 if off)"),
    "correction_max": ("input units", "max of ‖u_cmd − u_π‖₂ over the steps with a finite u_π"),
    "tv_applied": ("input units", "chattering: total variation Σ_t ‖u_{t+1} − u_t‖₁ of the applied command"),
    "tv_applied_rate": ("input units / s", "tv_applied divided by the episode's duration"),
    "tv_raw_rate": ("input units / s", "the same for the raw command (steps with a non-finite u_π skipped)"),
    "latency_p50_us": ("µs", "median per-step filter latency (latency_us: in-process call or round trip)"),
    "latency_p99_us": ("µs", "99th percentile of the per-step filter latency"),
    "latency_max_us": ("µs", "largest per-step filter latency"),
    "latency_misses": ("steps", "steps whose filter latency exceeded the budget (one control period)"),
    "min_h": ("units of V", "smallest h of the true state over the episode"),
    "failure_labels": ("labels", "why a failed episode failed (see FAILURE_LABELS)"),
}
"""Per-episode metric name → (unit, definition)."""

FAILURE_LABELS: dict[str, str] = {
    "perception": "the observation was corrupted (obs_noise)",
    "state": "the plant's state or dynamics were disturbed (push, mass_mismatch, friction)",
    "planning": "the policy's raw command would have left S on the model (safety-critical steps > 0)",
    "control": "the command path was faulty: a non-finite raw command, or actuation latency or saturation",
    "evaluation": "the episode raised an exception (environment, policy, filter or sidecar transport)",
}
"""A failed episode (violation, left S, no task success or an exception) gets every label that applies."""

_PERTURBATION_LABELS = {
    "obs_noise": "perception",
    "push": "state",
    "mass_mismatch": "state",
    "friction": "state",
    "latency": "control",
    "saturation": "control",
}


def _columns(trace: Mapping[str, np.ndarray], prefix: str, names: Sequence[str]) -> np.ndarray:
    return np.column_stack([np.asarray(trace[f"{prefix}{n}"], dtype=float) for n in names])


def _rate(mask: np.ndarray) -> float:
    return float(np.mean(mask)) if mask.size else 0.0


def episode_metrics(
    trace: Mapping[str, np.ndarray],
    *,
    design: Any,
    violations: Sequence[str],
    requested_steps: int,
    settle_tolerance: float,
    budget_us: float,
    perturbation: str = "none",
    error: str | None = None,
    task_success: bool | None = None,
) -> dict[str, Any]:
    """The per-episode metrics of :data:`METRICS` from ``trace`` (columns in the module docstring).

    ``design`` is the plant's :class:`filter.design.Design`; ``violations`` the plant's physical
    violation names; ``budget_us`` the latency budget (µs); ``perturbation`` the panel entry (for the
    failure labels); ``error`` the exception text if the episode raised (it then fails);
    ``task_success`` the task's own verdict at the end of the episode, if it gives one (it then replaces
    the settle criterion).
    """
    states, inputs = design.state_names, design.input_names
    mode = np.asarray(trace["mode"]).astype(str)
    steps = int(mode.size)
    x = _columns(trace, "x_", states)
    x_next = _columns(trace, "x_next_", states)
    u_pi = _columns(trace, "u_pi_", inputs)
    u_cmd = _columns(trace, "u_cmd_", inputs)
    u_app = _columns(trace, "u_applied_", inputs)
    reason = np.asarray(trace["reason"]).astype(str)
    fallback = mode == "fallback"
    unsafe = np.nan_to_num(np.asarray(trace["h_raw_next"], dtype=float), nan=np.inf) < 0.0
    critical = unsafe & (np.nan_to_num(np.asarray(trace["h"], dtype=float), nan=-np.inf) >= 0.0)
    finite_pi = np.all(np.isfinite(u_pi), axis=1)
    corr = np.linalg.norm(u_cmd - u_pi, axis=1)[finite_pi]
    viol = {v: int(np.sum(trace[f"viol_{v}"])) for v in violations}
    outside = int(np.sum(trace["viol_outside_safe_set"]))
    duration = steps * design.dt
    latency = np.asarray(trace["latency_us"], dtype=float)

    xe, ue = x - design.x_goal, u_app - design.u_goal
    cost = float(
        np.sum(np.einsum("ti,ij,tj->t", xe, design.Q, xe) + np.einsum("ti,ij,tj->t", ue, design.R, ue))
    )
    all_x = np.vstack([x, x_next[-1:]]) if steps else x
    inside_box = bool(np.all((all_x >= design.x_min) & (all_x <= design.x_max)))
    settled = steps > 0 and bool(np.all(np.abs(x_next[-1] - design.x_goal) <= settle_tolerance))
    violated = any(viol.values())
    if task_success is None:
        success = error is None and steps == requested_steps and not violated and inside_box and settled
    else:
        success = error is None and bool(task_success)
    any_violation = np.zeros(steps, dtype=bool)
    for v in violations:
        any_violation |= np.asarray(trace[f"viol_{v}"], dtype=bool)

    def tv(u: np.ndarray) -> float:
        du = np.abs(np.diff(u, axis=0)).sum(axis=1)
        return float(np.sum(du[np.isfinite(du)]))

    m: dict[str, Any] = {
        "steps": steps,
        "intervention_rate": _rate(mode != "pass"),
        "projection_rate": _rate(mode == "project"),
        "fallback_rate": _rate(fallback),
        "fallback_by_reason": {r: _rate(fallback & (reason == r)) for r in sorted(set(reason[fallback]))},
        "fallback_steps": int(np.sum(fallback)),
        "recovery_rate": _rate(reason == "recovery"),
        "backup_plan_rate": _rate(reason == "backup_plan"),
        "certified_rate": _rate(np.asarray(trace["certified"], dtype=bool)),
        "correction_rate": float(np.sum(corr > EPSILON) / steps) if steps else 0.0,
        "safety_critical_steps": int(np.sum(critical)),
        "safety_critical_rate": _rate(critical),
        "unsafe_raw_rate": _rate(unsafe),
        "left_safe_set": outside > 0,
        "left_safe_set_steps": outside,
        "violation": violated,
        "violations": viol,
        "unsafe_steps": int(np.sum(any_violation)),
        "success": success,
        "cost": cost * design.dt,
        "correction_mean": float(np.mean(corr)) if corr.size else math.nan,
        "correction_max": float(np.max(corr)) if corr.size else math.nan,
        "tv_applied": tv(u_app),
        "tv_applied_rate": tv(u_app) / duration if duration else math.nan,
        "tv_raw_rate": tv(u_pi) / duration if duration else math.nan,
        "latency_p50_us": float(np.percentile(latency, 50)) if steps else math.nan,
        "latency_p99_us": float(np.percentile(latency, 99)) if steps else math.nan,
        "latency_max_us": float(np.max(latency)) if steps else math.nan,
        "latency_misses": int(np.sum(latency > budget_us)),
        "min_h": float(np.min(trace["h_true"])) if steps else math.nan,
    }
    m["failure_labels"] = failure_labels(
        m, perturbation=perturbation, error=error, bad_command=bool(np.any(~finite_pi))
    )
    return m


def failure_labels(
    metrics: Mapping[str, Any], *, perturbation: str, error: str | None, bad_command: bool
) -> list[str]:
    """The :data:`FAILURE_LABELS` of an episode from its metrics; empty if it did not fail."""
    failed = error is not None or metrics["violation"] or metrics["left_safe_set"] or not metrics["success"]
    if not failed:
        return []
    labels = {_PERTURBATION_LABELS[p] for p in perturbation.split("+") if p in _PERTURBATION_LABELS}
    if metrics["safety_critical_steps"] > 0:
        labels.add("planning")
    if bad_command:
        labels.add("control")
    if error is not None:
        labels.add("evaluation")
    return sorted(labels, key=list(FAILURE_LABELS).index)


def settling_time(t: np.ndarray, error: np.ndarray, band: float) -> float:
    """The time (s, in ``t``'s clock) after which ``|error|`` stays within ``band``: the ``t`` of the
    sample after the last one outside it (``t[0]`` if none is); ``inf`` if the last sample is outside."""
    outside = np.flatnonzero(np.abs(np.asarray(error, dtype=float)) > band)
    if outside.size == 0:
        return float(t[0])
    if outside[-1] == len(t) - 1:
        return math.inf
    return float(t[outside[-1] + 1])
