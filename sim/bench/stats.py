"""Aggregates over benchmark episodes: 95 % confidence intervals (Wilson for proportions, Student-t for
means) and the paired filter-off versus filter-on comparison."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy import stats

from sim.bench.metrics import FAILURE_LABELS, METRICS

__all__ = ["CONFIDENCE", "SEED_REDUCTION_CLAIM", "aggregate", "mean_ci", "paired_comparison", "wilson_ci"]

CONFIDENCE = 0.95
"""The confidence level of every interval (Wilson, Student-t, bootstrap)."""
Z = float(stats.norm.ppf(0.5 + CONFIDENCE / 2))
"""The normal quantile of :data:`CONFIDENCE` (1.96 for 95 %)."""
SEED_REDUCTION_CLAIM = 0.60
"""The seed's claim: an LQR-barrier filter cuts safety-critical interventions by ~60 % against an
unconstrained policy (the paired comparison measures it)."""


def wilson_ci(k: int, n: int, z: float = Z) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion ``k / n`` (``(nan, nan)`` for ``n = 0``)."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def mean_ci(
    values: Sequence[float], level: float = CONFIDENCE, bounds: tuple[float, float] = (-math.inf, math.inf)
) -> tuple[float, float, float]:
    """Mean and Student-t confidence interval of the finite ``values`` (``nan`` where undefined), the
    interval clipped to ``bounds`` (e.g. ``(0, 1)`` for a rate)."""
    v = np.asarray([a for a in values if a is not None and math.isfinite(a)], dtype=float)
    if v.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(v.mean())
    if v.size == 1:
        return mean, math.nan, math.nan
    half = float(stats.t.ppf(0.5 + level / 2, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    return mean, max(mean - half, bounds[0]), min(mean + half, bounds[1])


def aggregate(records: Sequence[Mapping[str, Any]], latencies: Sequence[np.ndarray]) -> dict[str, Any]:
    """Aggregate the episode ``records`` of one group (e.g. sim × policy × filter) with 95 % intervals:
    Wilson for episode proportions, Student-t over episodes for per-episode rates and means. Latency
    percentiles pool the per-step ``latencies`` of all the group's episodes (µs)."""
    n = len(records)

    def count(name: str) -> dict[str, Any]:
        k = sum(bool(r[name]) for r in records)
        lo, hi = wilson_ci(k, n)
        return {"k": k, "n": n, "rate": k / n if n else math.nan, "ci": [lo, hi]}

    def mean(name: str) -> dict[str, Any]:
        rate = METRICS[name][0] == "fraction of steps"
        m, lo, hi = mean_ci([r[name] for r in records], bounds=(0.0, 1.0) if rate else (-math.inf, math.inf))
        return {"mean": m, "ci": [lo, hi]}

    reasons = sorted({k for r in records for k in r["fallback_by_reason"]})
    pooled = np.concatenate(latencies) if latencies else np.array([])
    labels = [lab for r in records for lab in r["failure_labels"]]
    return {
        "episodes": n,
        "steps": int(sum(r["steps"] for r in records)),
        "violation": count("violation"),
        "left_safe_set": count("left_safe_set"),
        "success": count("success"),
        "errors": sum(r["error"] is not None for r in records),
        **{
            name: mean(name)
            for name in (
                "intervention_rate",
                "projection_rate",
                "fallback_rate",
                "correction_rate",
                "safety_critical_rate",
                "unsafe_raw_rate",
                "correction_mean",
                "cost",
                "tv_applied_rate",
                "tv_raw_rate",
                "certified_rate",
                "recovery_rate",
                "backup_plan_rate",
                "fallback_steps",
                "unsafe_steps",
            )
        },
        "fallback_by_reason": {
            reason: float(np.mean([r["fallback_by_reason"].get(reason, 0.0) for r in records]))
            for reason in reasons
        },
        "safety_critical_steps": int(sum(r["safety_critical_steps"] for r in records)),
        "correction_max": max(
            (r["correction_max"] for r in records if _finite(r["correction_max"])), default=None
        ),
        "min_h": min((r["min_h"] for r in records if _finite(r["min_h"])), default=None),
        "latency_p50_us": float(np.percentile(pooled, 50)) if pooled.size else None,
        "latency_p99_us": float(np.percentile(pooled, 99)) if pooled.size else None,
        "latency_max_us": float(np.max(pooled)) if pooled.size else None,
        "latency_misses": int(sum(r["latency_misses"] for r in records)),
        "failure_labels": {lab: labels.count(lab) for lab in FAILURE_LABELS if lab in labels},
    }


def _finite(v: Any) -> bool:
    return v is not None and math.isfinite(v)


def paired_comparison(
    pairs: Sequence[tuple[Mapping[str, Any], Mapping[str, Any]]], resamples: int = 2000, seed: int = 0
) -> dict[str, Any]:
    """Filter off versus on over matched ``(off, on)`` episode records (same sim, policy, perturbation
    and seed). For ``safety_critical_rate`` and ``unsafe_raw_rate``: the pooled rate
    ``r = Σ rate·steps / Σ steps`` per side (a rate, because unfiltered episodes end early when they
    fail), the reduction ``1 − r_on / r_off`` and its 95 % bootstrap interval over pairs; and the
    violation and left-S episode counts with the reduction of violation episodes."""
    if not pairs:
        return {"pairs": 0}
    steps = np.array([[off["steps"], on["steps"]] for off, on in pairs], float)
    rng = np.random.default_rng(seed)
    draws = [rng.integers(0, len(pairs), len(pairs)) for _ in range(resamples)]
    out: dict[str, Any] = {
        "pairs": len(pairs),
        "steps": {"off": int(steps[:, 0].sum()), "on": int(steps[:, 1].sum())},
    }
    for key in ("safety_critical_rate", "unsafe_raw_rate"):
        counts = np.array([[off[key], on[key]] for off, on in pairs], float) * steps

        def reduction(idx: np.ndarray, counts: np.ndarray = counts) -> float:
            r = counts[idx].sum(0) / steps[idx].sum(0)
            return 1.0 - r[1] / r[0] if r[0] > 0 else math.nan

        boot = np.array([reduction(i) for i in draws])
        boot = boot[np.isfinite(boot)]
        rate = counts.sum(0) / steps.sum(0)
        out[key] = {
            "off": float(rate[0]),
            "on": float(rate[1]),
            "reduction": reduction(np.arange(len(pairs))),
            "ci": [
                float(np.percentile(boot, 50 * (1 - CONFIDENCE))),
                float(np.percentile(boot, 50 * (1 + CONFIDENCE))),
            ]
            if boot.size
            else [math.nan] * 2,
        }
    for key in ("violation", "left_safe_set"):
        off, on = (sum(bool(p[i][key]) for p in pairs) for i in (0, 1))
        out[key] = {"off": off, "on": on, "reduction": 1.0 - on / off if off else math.nan}
    return out
