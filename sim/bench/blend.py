"""The blend lab (``safety-bench blend``): the fallback's deviation threshold against the push task.

On ``arm_push`` with the filter on, the nominal policies (the scripted ``push_expert`` and the learned
push policies: in ``safety-bench run`` those of its matrix, trained first if missing, alone those cached)
and one stress policy run with ``fallback.threshold`` (the ‖u_π − u_lqr‖_R beyond which the filter falls
back to LQR) swept over :data:`THRESHOLDS` (the last one practically ∞: the fallback never fires on
deviation). Each episode is a real benchmark episode
(:func:`sim.bench.episode.run_episode` with the threshold as an override). Per policy and threshold:
push success, unsafe steps, intervention rate and certified fraction; plotted against the threshold.

:func:`choose` names the setting: among the thresholds where the stress policy has the fewest unsafe
steps (the fallback corrects its violations), the one with the most nominal successes (it does not
fight the learned or scripted trajectory), the lowest such threshold on a tie (the most protective).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import multiprocessing
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from sim.bench.episode import run_episode  # noqa: E402
from sim.bench.matrix import EpisodeSpec  # noqa: E402
from sim.bench.worker import init_worker  # noqa: E402

__all__ = [
    "NOMINAL",
    "SIM",
    "STRESS",
    "THRESHOLDS",
    "blend",
    "cached_policies",
    "choose",
    "covers",
    "plot_blend",
    "result",
    "specs",
    "twin",
]

SIM = "arm_push"
THRESHOLDS = (0.5, 1.0, 1.5, 2.0, 3.0, 1e6)
"""``fallback.threshold`` grid (‖u_π − u_lqr‖_R); 1e6 stands for ∞. Dense where the curves bend: in the
run of d9d69e6 (2026-12-24) every policy fell back on every step at 0.5, all but Diffusion (half of its
steps) at 1, and 2, 3, 5, 10 and ∞ gave every policy the same outcomes; so 3 (the config's own, whose
episodes the matrix runs anyway) and ∞ stand for that flat stretch."""
NOMINAL = ("push_expert", "diffusion", "act")
STRESS = "biased"
METRIC_KEYS = ("success", "unsafe_steps", "intervention_rate", "certified_rate", "violation")


def cached_policies(artifacts: Path) -> list[str]:
    """The lab's policies when it runs alone: the expert, the learned push policies cached in
    ``artifacts`` and the stress policy."""
    from policies.train import checkpoint_dir, is_trained

    learned = [k for k in NOMINAL[1:] if is_trained(checkpoint_dir(SIM, k, artifacts))]
    return [NOMINAL[0], *learned, STRESS]


def specs(
    policies: Sequence[str],
    thresholds: Sequence[float] = THRESHOLDS,
    seeds: Sequence[int] = (0, 1),
    steps: int = 2400,
) -> list[EpisodeSpec]:
    """The lab's episodes: every policy × threshold × seed, filter on, nominal, ``steps`` periods each."""
    return [
        EpisodeSpec(SIM, pol, "on", "none", seed, steps, (("fallback.threshold", float(t)),))
        for pol in policies
        for t in thresholds
        for seed in seeds
    ]


def twin(spec: EpisodeSpec, threshold: float) -> EpisodeSpec:
    """The same episode without its override when the lab's threshold is the config's own
    (``threshold``): a benchmark matrix holding it records it once for both; else ``spec`` itself."""
    if dict(spec.overrides) == {"fallback.threshold": float(threshold)}:
        return dataclasses.replace(spec, overrides=())
    return spec


def covers(record: dict[str, Any], threshold: float, spec: EpisodeSpec) -> bool:
    """Whether ``record``, a finished episode run at ``threshold`` that is ``spec`` but for the threshold
    (the same plant, policy, filter, perturbation, seed, length and initial spreads), stands for ``spec``
    exactly: it never fell back on deviation (no step's ‖u_π − u_lqr‖ exceeded ``threshold``, hence no
    hysteresis either) and ``spec``'s threshold is no lower, so no step of ``spec`` exceeds its own: the
    threshold decides nothing in either, every decision and so the whole episode is the same."""
    return (
        record["error"] is None
        and "deviation" not in record["fallback_by_reason"]
        and dict(spec.overrides)["fallback.threshold"] >= threshold
    )


def result(episodes: Sequence[EpisodeSpec], records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The lab's rows (per policy and threshold: episodes, errors and the mean of :data:`METRIC_KEYS`
    over the ``records`` of ``episodes`` that ran) and its chosen setting (:func:`choose`)."""
    ran = {r["key"]: r for r in records}
    rows = []
    for pol in dict.fromkeys(e.policy for e in episodes):
        for t in dict.fromkeys(dict(e.overrides)["fallback.threshold"] for e in episodes):
            recs = [
                ran[e.key]
                for e in episodes
                if e.key in ran and e.policy == pol and dict(e.overrides)["fallback.threshold"] == t
            ]
            if recs:
                rows.append(
                    {"policy": pol, "threshold": t, "episodes": len(recs)}
                    | {"errors": sum(bool(r["error"]) for r in recs)}
                    | {k: float(np.mean([float(r[k]) for r in recs])) for k in METRIC_KEYS}
                )
    seeds = sorted({e.seed for e in episodes})
    out = {"sim": SIM, "stress": STRESS, "seeds": seeds, "steps": episodes[0].steps, "rows": rows}
    return out | {"chosen": choose(out)}


def blend(
    out: Path,
    thresholds: Sequence[float] = THRESHOLDS,
    seeds: Sequence[int] = (0, 1),
    steps: int = 2400,
    jobs: int | None = None,
    artifacts: Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the sweep alone (episodes and traces under ``out``) and return its :func:`result`; learned
    push policies come from ``artifacts`` (default ``artifacts/policies``) when cached there (the
    benchmark runner schedules the same :func:`specs` in its own pool instead, training them first)."""
    from policies.train import ARTIFACTS, checkpoint_dir

    root = Path(artifacts or ARTIFACTS)
    episodes = specs(cached_policies(root), thresholds, seeds, steps)
    args = [
        (s, str(out), str(checkpoint_dir(SIM, s.policy, root)) if s.policy in NOMINAL[1:] else None)
        for s in episodes
    ]
    bar = tqdm(total=len(episodes), desc="blend", unit="ep", disable=not progress)
    records = []
    if (jobs or os.cpu_count() or 1) == 1:  # in place
        for a in args:
            records.append(run_episode(*a))
            bar.update()
    else:
        ctx = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(
            max_workers=jobs or os.cpu_count(),
            mp_context=ctx,
            initializer=init_worker,
            initargs=(os.getpid(),),
        ) as pool:
            for fut in cf.as_completed([pool.submit(run_episode, *a) for a in args]):
                records.append(fut.result())
                bar.update()
    bar.close()
    return result(episodes, records)


def choose(result: dict[str, Any]) -> dict[str, Any]:
    """The chosen threshold (module docstring) and the numbers behind the choice."""
    rows = result["rows"]
    stress = {r["threshold"]: r["unsafe_steps"] for r in rows if r["policy"] == result["stress"]}
    thresholds = sorted(stress)
    nominal = {
        t: sum(r["success"] for r in rows if r["threshold"] == t and r["policy"] != result["stress"])
        for t in thresholds
    }
    fewest = min(stress.values())
    safe = [t for t in thresholds if stress[t] <= fewest]
    best = max(nominal[t] for t in safe)
    chosen = min(t for t in safe if nominal[t] >= best)
    return {
        "threshold": chosen,
        "stress_unsafe_steps": stress[chosen],
        "stress_unsafe_steps_at_inf": stress[thresholds[-1]],
        "nominal_success_sum": nominal[chosen],
        "nominal_success_best_anywhere": max(nominal.values()),
    }


def plot_blend(result: dict[str, Any], out_dir: Path) -> str:
    """Push success, unsafe steps and intervention rate against the threshold, one line per policy."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    panels = (("success", "push success (fraction)"), ("unsafe_steps", "unsafe steps per episode"))
    panels += (("intervention_rate", "intervention rate"),)
    for ax, (key, label) in zip(axes, panels, strict=True):
        for pol in dict.fromkeys(r["policy"] for r in result["rows"]):
            rows = [r for r in result["rows"] if r["policy"] == pol]
            ax.plot([r["threshold"] for r in rows], [r[key] for r in rows], "o-", label=pol)
        ax.axvline(result["chosen"]["threshold"], color="k", ls="--", lw=0.8)
        ax.set_xscale("log")
        ax.set_xlabel("fallback.threshold ‖u_π − u_lqr‖_R (1e6: ∞)")
        ax.set_title(label, fontsize=9)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"blend lab, {result['sim']}, filter on (dashed: chosen)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out_dir / "blend.png", dpi=110)
    plt.close(fig)
    return "plots/blend.png"
