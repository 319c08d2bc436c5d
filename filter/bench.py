"""``safety-filter bench-step``: per-step latency of the filter on a realistic closed loop.

The loop runs the filter on its own discrete model with a process disturbance and a policy that
pushes outward: ``u_π = u_lqr + δ``, where ``δ`` grows ``V`` at a random fraction (0–90 %) of the
deviation threshold, so that the state rides the barrier and a good share of steps is projected.
The same (state, command) sequence is then replayed through a filter whose QP is set up afresh
for every decision — the pattern many public filters use — to time identical projections. Latency is
the whole decision (``Decision.solve_time_us``), split by mode.
"""

from __future__ import annotations

import resource
from dataclasses import dataclass

import numpy as np

from .config import load_config
from .decision import Mode
from .safety_filter import SafetyFilter

__all__ = ["bench_step"]


class FreshSetup(SafetyFilter):
    """The baseline: the same filter, but its QP is set up afresh (a new OSQP solver) for every
    decision (the benchmark compares the projected ones)."""

    def _decide(self, x, u_pi, forced):
        self._qp.close()
        self._qp = self._projection({})
        return super()._decide(x, u_pi, forced)


@dataclass
class _Trace:
    states: np.ndarray
    commands: np.ndarray
    modes: list[Mode]
    times: np.ndarray
    outputs: np.ndarray


def _closed_loop(f: SafetyFilter, steps: int, rng: np.random.Generator) -> _Trace:
    d = f.design
    n, m = d.n, d.m
    L = np.linalg.cholesky(np.linalg.inv(d.P))  # directions on the ellipsoid
    w_scale = 0.002 * np.sqrt(d.level.c) * np.abs(np.diag(L))
    W_inv = np.linalg.inv(d.W)
    states, commands = np.empty((steps, n)), np.empty((steps, m))
    outputs, times, modes = np.empty((steps, m)), np.empty(steps), []
    x = d.x_goal.copy()
    push = f.config.fallback.threshold * 0.9
    for k in range(steps):
        if k % 2000 == 0:  # a new episode from a random point inside S
            f.reset()
            v = L @ rng.normal(size=n)
            x = d.x_goal + v * np.sqrt(d.level.c / float(v @ d.P @ v)) * rng.uniform(0.2, 0.9)
        e = x - d.x_goal
        grow = d.B_d.T @ d.P @ d.A_d @ e  # ∂V(x⁺)/∂u / 2: the steepest growth, W-metric direction below
        direction = W_inv @ grow
        u_pi = d.lqr(x) + (push * rng.uniform()) * direction / (np.sqrt(float(grow @ direction)) or 1.0)
        dec = f.filter(x, u_pi)
        states[k], commands[k], outputs[k] = x, u_pi, dec.command
        times[k] = dec.solve_time_us
        modes.append(dec.mode)
        x = d.step(x, dec.command) + w_scale * rng.normal(size=n)
    return _Trace(states, commands, modes, times, outputs)


def _replay(f: SafetyFilter, trace: _Trace) -> tuple[np.ndarray, np.ndarray, list[Mode]]:
    times, outputs, modes = np.empty(len(trace.times)), np.empty_like(trace.outputs), []
    for k, (x, u) in enumerate(zip(trace.states, trace.commands, strict=True)):
        if k % 2000 == 0:
            f.reset()
        dec = f.filter(x, u)
        times[k], outputs[k] = dec.solve_time_us, dec.command
        modes.append(dec.mode)
    return times, outputs, modes


def _stats(t: np.ndarray) -> str:
    if len(t) == 0:
        return "      (none)"
    p50, p99 = np.percentile(t, [50, 99])
    return f"{len(t):8d}  {p50:8.1f}  {p99:8.1f}  {t.max():9.1f}"


def _rss_mib() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * resource.getpagesize() / 2**20


def bench_step(path: str, steps: int = 100_000, seed: int = 0, memory_steps: int = 0) -> str:
    """Run the benchmark on one config and return the report text."""
    rng = np.random.default_rng(seed)
    cfg = load_config(path)
    f = SafetyFilter(cfg)
    _closed_loop(f, 2000, np.random.default_rng(seed + 1))  # warm-up (imports, caches)
    trace = _closed_loop(f, steps, rng)
    baseline_steps = min(steps, 20_000)
    fresh = FreshSetup(cfg)
    sub = _Trace(
        trace.states[:baseline_steps],
        trace.commands[:baseline_steps],
        trace.modes[:baseline_steps],
        trace.times[:baseline_steps],
        trace.outputs[:baseline_steps],
    )
    t_fresh, out_fresh, modes_fresh = _replay(fresh, sub)
    agree = sum(a is b for a, b in zip(sub.modes, modes_fresh, strict=True)) / baseline_steps
    max_diff = float(np.max(np.abs(out_fresh - sub.outputs)))
    modes = np.array([m.value for m in trace.modes])
    lines = [
        f"{cfg.plant}: {steps} closed-loop steps, {len(cfg.inputs)} inputs (seed {seed})",
        f"  modes: pass {np.mean(modes == 'pass'):.1%}, project {np.mean(modes == 'project'):.1%},"
        f" fallback {np.mean(modes == 'fallback'):.1%}",
        "  latency per decision [us]      steps       p50       p99        max",
    ]
    for mode in ("pass", "project", "fallback"):
        lines.append(f"    {mode:26s}{_stats(trace.times[modes == mode])}")
    sub_modes = modes[:baseline_steps]
    proj = sub_modes == "project"
    lines.append(f"    {'project, fresh OSQP setup':26s}{_stats(t_fresh[proj])}")
    if proj.any():
        ratio = np.median(t_fresh[proj]) / np.median(sub.times[proj])
        lines.append(
            f"  set up once vs fresh setup, same {int(proj.sum())} projected steps: {ratio:.1f}x faster (p50)"
        )
    lines.append(f"  same decisions: modes agree on {agree:.2%}, max |command difference| {max_diff:.2e}")
    if memory_steps:
        before = _rss_mib()
        for _ in range(max(1, memory_steps // 10_000)):  # chunks, so that the trace arrays are freed
            _closed_loop(f, 10_000, rng)
        lines.append(
            f"  memory: RSS {before:.1f} MiB before, {_rss_mib():.1f} MiB after {memory_steps} more steps"
        )
    return "\n".join(lines)
