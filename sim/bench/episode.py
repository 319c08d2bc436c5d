"""One benchmark episode (runs in a worker process): build the plant, the policy and the filter, step
the loop, write the per-step trace and return the episode's record.

- filter ``off`` applies the raw command but still evaluates the filter on the side (decisions
  computed, not applied, and a finite raw command reported to the filter as the one applied:
  :meth:`filter.SafetyFilter.applied`), so the counterfactual counts exist for unfiltered runs too;
  ``on`` applies the in-process filter; ``sidecar`` gets every decision from a real sidecar subprocess
  over loopback Zenoh, to show that the service path decides exactly as the in-process filter;
- ``on_onestep`` applies the one-step filter (``barrier.horizon: 0``), the predictive filter's comparison;
  every filter is built with the episode's overrides (:mod:`sim.bench.filters`: delay-aware under
  ``latency``), and the sidecar serves the same overridden config, written to ``run_dir/configs``;
- the initial state is drawn from ``(sim, seed)`` only (:func:`sim.bench.matrix.initial_state`); the
  environment, the perturbations and the stress policies are seeded with the episode seed;
- the filter sees the plant's state as observed: the observation itself, or, for a task observation
  (the push task's 27 entries), its first ``n_plant`` entries ``[q, q̇]`` (the layout of
  :mod:`policies.push_expert`); the LQR and stress policies, which act on the filter's state, get the
  same, every other policy the whole observation. A task's own ``info["success"]`` at the end of the
  episode is its task success.

The trace's columns are documented in :mod:`sim.bench.metrics`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from filter import Decision
from filter.design import Design
from filter.sidecar.process import SidecarProcess
from policies import LEARNED, STRESS_POLICIES, Policy, make_policy
from policies.plants import PLANTS
from sim import env_class
from sim.bench.filters import episode_filter, overrides, write_config
from sim.bench.matrix import EpisodeSpec, RunConfig, config_file, initial_state
from sim.bench.metrics import episode_metrics
from sim.bench.pid import PIDPolicy
from sim.bench.record import write_trace
from sim.perturbations import make_perturbations

__all__ = ["run_episode", "stands_for_unfiltered", "trace_columns"]

log = logging.getLogger(__name__)

_POLICY_CACHE: dict[tuple[str, str], Policy] = {}
_STATE_POLICIES = frozenset(("lqr", "pid", *STRESS_POLICIES))  # policies that act on the filter's state


@functools.cache
def _design(sim: str) -> Design:
    """The plant's design from its config, loaded once per process (it is not changed by use)."""
    return Design.load(config_file(sim))


def _policy(spec: EpisodeSpec, design: Design, checkpoint: str | None) -> Policy:
    if spec.policy == "pid":
        return PIDPolicy(dt=design.dt)
    if spec.policy in LEARNED:
        key = (spec.sim, spec.policy)
        if key not in _POLICY_CACHE:
            _POLICY_CACHE[key] = make_policy(spec.policy, design, path=checkpoint)
        return _POLICY_CACHE[key]
    if spec.policy in STRESS_POLICIES:  # the scripted ones on the plant's design, not loaded again
        return make_policy(spec.policy, design, seed=spec.seed)
    return make_policy(spec.policy, design)


def trace_columns(design: Design, violations: Sequence[str]) -> list[str]:
    """The trace's column names for a plant's design and violation names."""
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
        "certified",
        *(f"viol_{v}" for v in violations),
        "viol_outside_safe_set",
        "reward",
    ]


def stands_for_unfiltered(record: dict[str, Any]) -> bool:
    """Whether a finished filtered (``on``) episode stands for its unfiltered (``off``) twin, the same plant,
    policy, perturbation, seed and length: its filter passed every command (every decision a pass, no
    error). The plant then got the policy's commands bit for bit, as it does unfiltered, so the states, and
    with them the unfiltered run's side decisions, are the same; and reporting the applied command
    (:meth:`filter.SafetyFilter.applied`) after a pass changes nothing the next decision builds on (the
    previous command, the commands in flight and the observer's torque are the pass's own)."""
    return record["error"] is None and record["filter"] == "on" and record["intervention_rate"] == 0.0


def run_episode(
    spec: EpisodeSpec, run_dir: str | Path, checkpoint: str | None = None, cfg: RunConfig | None = None
) -> dict[str, Any]:
    """Run one episode, write its trace to ``run_dir/traces`` (atomically) and return its record: the
    spec, the initial state, the error (if anything raised, the filter's build included: the run goes on),
    wall and CPU time (s) and :func:`~sim.bench.metrics.episode_metrics`. ``cfg`` is the run's matrix (its
    initial spreads)."""
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    plant = PLANTS[spec.sim]
    config = config_file(spec.sim)
    design = _design(spec.sim)  # the plant's own design: the trace's states, h of the true state, S
    x0 = initial_state(spec.sim, spec.seed, design, cfg)
    n = design.n_plant
    task_success = None
    columns = trace_columns(design, plant.violations)
    rows: list[tuple] = []
    error = None
    env = env_class(spec.sim)(
        render_mode=None,
        perturbations=make_perturbations(spec.perturbation, spec.sim, seed=spec.seed),
        max_episode_steps=spec.steps,
    )
    try:
        safety_filter, raw = episode_filter(spec)  # an override the design refuses: this episode's error
        policy = _policy(spec, design, checkpoint)
        policy.reset(seed=spec.seed)
        served = spec.filter == "sidecar"
        served_config = config
        if served and (overrides(spec) or "service" not in raw):
            raw.setdefault("service", {"robot": spec.sim})  # the push task's config has no service block
            served_config = write_config(
                raw, Path(run_dir) / "configs" / spec.trace_name.replace(".parquet", ".yaml")
            )
        on_state = plant.observation is None or spec.policy in _STATE_POLICIES
        with (
            SidecarProcess(served_config, "--log-level", "WARNING")
            if served
            else contextlib.nullcontext() as sidecar
        ):
            decide: Callable[..., Decision] = sidecar.client.filter if served else safety_filter.filter
            obs, info = env.reset(seed=spec.seed, options={"initial_state": x0})
            for _ in range(spec.steps):
                x = info["state"]
                seen = np.asarray(obs[:n], dtype=float)  # the filter's state as observed
                u_pi = np.asarray(policy.act(seen if on_state else obs), dtype=float).reshape(design.m)
                wall = time.perf_counter_ns()
                dec = decide(seen, u_pi)
                latency = (time.perf_counter_ns() - wall) / 1e3
                u_cmd = u_pi if spec.filter == "off" else np.asarray(dec.command, dtype=float)
                if spec.filter == "off" and np.isfinite(u_pi).all():
                    safety_filter.applied(u_pi)
                obs_next, reward, terminated, truncated, info = env.step(u_cmd)
                x_next = info["state"]
                v = info["violations"]
                rows.append(
                    (
                        float(info["time"]) - design.dt,
                        wall,
                        *x,
                        *x_next,
                        *seen,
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
                        bool(dec.certified),
                        *(bool(v[n]) for n in plant.violations),
                        bool(design.barrier(x_next) < 0.0),
                        float(reward),
                    )
                )
                obs = obs_next
                if terminated or truncated:
                    task_success = info.get("success")
                    break
    except Exception as exc:  # an evaluation error: recorded, labelled, and the run goes on
        log.exception("episode %s raised", spec.key)
        error = f"{type(exc).__name__}: {exc}"
    finally:
        env.close()
    trace = write_trace(Path(run_dir) / "traces" / spec.trace_name, columns, rows)
    metrics = episode_metrics(
        trace,
        design=design,
        violations=plant.violations,
        requested_steps=spec.steps,
        settle_tolerance=plant.settle_tolerance,
        budget_us=design.dt * 1e6,
        perturbation=spec.perturbation,
        error=error,
        task_success=task_success,
    )
    return {
        "key": spec.key,
        **{k: v for k, v in dataclasses.asdict(spec).items() if k not in ("steps", "overrides")},
        "overrides": dict(spec.overrides),
        "steps_requested": spec.steps,
        "trace": f"traces/{spec.trace_name}",
        "checkpoint": checkpoint,
        "initial_state": x0.tolist(),
        "error": error,
        "wall_s": time.perf_counter() - t_wall,
        "cpu_s": time.process_time() - t_cpu,  # the worker's own (a sidecar's process not included)
        "load_average": os.getloadavg()[0],  # 1-min load at the end: latency tails depend on it
        **metrics,
    }
