"""The push-authority split (``safety-bench authority``): where the fallback steps after a push are spent.

Issue 14 asks the predictive filter to cut the steps spent in fallback after a push ≥ 5× against the
one-step filter, pushes beyond the actuators' authority excepted and named. On a tight state box a push
can leave the plant where no admissible input sequence keeps it inside the box: there no filter has a
certificate to offer, and the fallback (recovery) is all that is left. This module measures that split:
push episodes of one plant with the predictive filter (``on``) and the one-step filter (``on_onestep``),
each a real benchmark episode (:func:`sim.bench.episode.run_episode`, the benchmark's own starts), and for
every fallback step of both whether its true state is *beyond authority*: the plant's N-step LP
(:meth:`filter.coverage.Coverage.controllable`, the filter's own horizon and hold, without margins) finds
no inputs within the limits that keep every state within the limits and end in S. That LP is a lower
bound of the controllable set, so "beyond authority" here means "beyond what the filter's horizon can
reach", measured on the model at the plant's measured state.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd
from tqdm.auto import tqdm

from filter import load_config
from filter.coverage import Coverage
from filter.design import Design
from policies import LEARNED
from sim.bench.episode import run_episode
from sim.bench.matrix import CHECKPOINT_SIM, EpisodeSpec, RunConfig, config_file

__all__ = ["FILTERS", "authority", "format_authority"]

FILTERS = ("on", "on_onestep")
"""The predictive filter and the one-step filter (``barrier.horizon: 0``)."""


def authority(
    out: Path,
    sim: str = "cartpole_tight",
    policies: Sequence[str] = ("lqr", "mlp", "act"),
    seeds: int = 6,
    steps: int | None = None,
    artifacts: Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the push episodes of ``sim`` × ``policies`` × :data:`FILTERS` × seeds 0..``seeds``−1 into
    ``out`` and count, per filter, the fallback steps and those beyond authority (module docstring).

    Returns ``{"sim", "policies", "seeds", "steps", "horizon", "hold", "filters": {filter: {"episodes",
    "fallback", "beyond_authority", "within_authority"}}, "cut": {"all", "within_authority"}}``, the cuts
    being the one-step filter's fallback steps over the predictive filter's (None if the latter is 0).
    Learned policies read their checkpoints from ``artifacts`` (default: the training cache).
    """
    from policies.train import checkpoint_dir

    run_cfg = RunConfig()
    steps = steps or run_cfg.steps[sim]
    cfg = load_config(config_file(sim))
    design = Design.from_config(cfg)
    reach = Coverage(cfg, cfg.barrier.horizon, cfg.barrier.hold)
    names = [f"x_{name}" for name in design.state_names]
    counts = {f: {"episodes": 0, "fallback": 0, "beyond_authority": 0} for f in FILTERS}
    grid = [(p, f, s) for p in policies for f in FILTERS for s in range(seeds)]
    specs = [EpisodeSpec(sim, p, f, "push", s, steps) for p, f, s in grid]
    for spec in tqdm(specs, desc="push episodes", unit="ep", disable=not progress):
        learned = spec.policy in LEARNED
        checkpoint = (
            str(checkpoint_dir(CHECKPOINT_SIM.get(sim, sim), spec.policy, artifacts)) if learned else None
        )
        record = run_episode(spec, out, checkpoint, run_cfg)
        if record.get("error"):
            raise RuntimeError(f"{spec.key}: {record['error']}")
        trace = pd.read_parquet(Path(out) / "traces" / spec.trace_name)
        states = trace.loc[trace["mode"] == "fallback", names].to_numpy()
        c = counts[spec.filter]
        c["episodes"] += 1
        c["fallback"] += len(states)
        c["beyond_authority"] += sum(not reach.controllable(x - design.x_goal) for x in states)
    for c in counts.values():
        c["within_authority"] = c["fallback"] - c["beyond_authority"]

    def cut(key: str) -> float | None:
        on = counts["on"][key]
        return counts["on_onestep"][key] / on if on else None

    return {
        "sim": sim,
        "policies": list(policies),
        "seeds": seeds,
        "steps": steps,
        "horizon": cfg.barrier.horizon,
        "hold": cfg.barrier.hold,
        "filters": counts,
        "cut": {"all": cut("fallback"), "within_authority": cut("within_authority")},
    }


def format_authority(r: dict[str, Any]) -> str:
    """The split as a short table."""
    lines = [
        f"{r['sim']}, push, {', '.join(r['policies'])} x {r['seeds']} seeds x {r['steps']} steps; "
        f"beyond authority: no admissible {r['horizon']} x {r['hold']} plan (LP) from the state",
        f"{'filter':12s} {'episodes':>8s} {'fallback':>9s} {'beyond':>7s} {'within':>7s}",
    ]
    for name, c in r["filters"].items():
        lines.append(
            f"{name:12s} {c['episodes']:8d} {c['fallback']:9d} {c['beyond_authority']:7d} "
            f"{c['within_authority']:7d}"
        )
    fmt = {k: "—" if v is None else f"{v:.1f}x" for k, v in r["cut"].items()}
    lines.append(f"cut (one-step / predictive): all {fmt['all']}, within authority {fmt['within_authority']}")
    return "\n".join(lines)
