"""``safety-filter bench-step``: per-step latency of the filter on a realistic closed loop.

The loop runs the filter on its own discrete model with a process disturbance and a policy that
pushes outward: ``u_π = u_lqr + δ``, where ``δ`` grows ``V`` at a random fraction (0–90 %) of the
deviation threshold, so that the state rides the barrier and a good share of steps is projected.
The same (state, command) sequence is then replayed through a filter whose projection QP is set up
afresh for every decision — the pattern many public filters use — to time identical projections. Latency is
the whole decision (``Decision.solve_time_us``), split by mode.

**By horizon** (``--horizons 0,10,25,50``): for each predictive horizon N (``barrier.horizon``, with the
config's ``barrier.hold`` unless ``--hold`` is given) the loop starts episodes from states sampled
uniformly in the state box (unbounded channels ±2 in their unit, as ``safety-filter coverage``;
``--box`` gives other half-widths) that a reference engine (N = 25) certifies — most of them outside S,
where the predictive filter decides — and drives them with a biased, disturbed policy: ``u_π = u_lqr + b
+ δ`` with a per-episode bias ``b`` and the outward push ``δ`` above, both within the deviation
threshold. Latency is split by mode and by where the state is (in S / outside S; ``backup_plan`` and
``recovery`` by reason). The baseline replays the first steps with fresh solvers for every decision: a
new one-step QP and, for N > 0, the planning QP built and set up again (``PredictiveFilter.reset``, the
plan carried over), which also times the Python construction of its sparse matrices, so it overstates a
bare OSQP setup.
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass

import numpy as np

from .config import FilterConfig, load_config
from .coverage import box_half_widths
from .decision import Decision, Mode, Reason
from .invariance import box_sample
from .planning import move_blocks
from .safety_filter import SafetyFilter

__all__ = ["bench_horizons", "bench_step", "certified_starts", "format_horizons"]

REFERENCE_HORIZON = 25  # the engine that certifies the starts of every horizon's loop


class FreshSetup(SafetyFilter):
    """The baseline: the same filter, but its QPs are set up afresh (new OSQP solvers) for every
    decision — the one-step projection and, with a horizon and ``planning``, the planning QP (module
    docstring)."""

    def __init__(self, config: FilterConfig, *, planning: bool = True) -> None:
        super().__init__(config)
        self._planning = planning

    def decide(self, x, u_pi, reason=None):
        self._qp.close()
        self._new_projection()
        p = self.predictive
        if p is not None and self._planning:
            plan, has_plan = p.plan.copy(), p.has_plan
            p.reset()
            p._qp.setup()  # a new planning QP: built and set up again, no warm start (reset keeps it)
            p.plan[:], p.has_plan = plan, has_plan
        return super().decide(x, u_pi, reason)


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


def _replay(
    f: SafetyFilter, trace: _Trace, episode: int = 2000, label=None
) -> tuple[np.ndarray, np.ndarray, list]:
    """The trace's (state, command) pairs through ``f`` (reset every ``episode`` steps): times, commands
    and the decisions' modes (or ``label(decision)``)."""
    times, outputs, modes = np.empty(len(trace.times)), np.empty_like(trace.outputs), []
    for k, (x, u) in enumerate(zip(trace.states, trace.commands, strict=True)):
        if k % episode == 0:
            f.reset()
        dec = f.filter(x, u)
        times[k], outputs[k] = dec.solve_time_us, dec.command
        modes.append(dec.mode if label is None else label(dec))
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
    fresh = FreshSetup(cfg, planning=False)  # the loop's projections are the one-step QP's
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


# ----------------------------------------------------------------------------------------------
# by horizon (module docstring)
LABELS = (
    "pass, in S",
    "project, in S",
    "fallback, in S",
    "pass, outside S",
    "project, outside S",
    "backup_plan",
    "fallback, outside S",
    "recovery",
)
"""The report's modes, in its order: mode and where the state is, or the predictive reason."""
OUTSIDE = "all, outside S"
"""The report's last row: every decision outside S (the predictive filter's), whatever its mode."""


def _label(dec: Decision) -> str:
    if dec.reason in (Reason.BACKUP_PLAN, Reason.RECOVERY):
        return dec.reason.value
    return f"{dec.mode.value}, {'in S' if dec.barrier >= 0.0 else 'outside S'}"


def _with_horizon(cfg: FilterConfig, horizon: int, hold: int) -> FilterConfig:
    barrier = cfg.barrier.model_copy(update={"horizon": horizon, "hold": hold})
    return cfg.model_copy(update={"barrier": barrier})


def certified_starts(
    cfg: FilterConfig, count: int, hold: int, rng: np.random.Generator, box=None
) -> np.ndarray:
    """``count`` states sampled uniformly in a box around x* (half-widths ``box``, state units; default
    the state limits, as ``safety-filter coverage``) from which a fresh predictive engine
    (N = ``REFERENCE_HORIZON``, ``hold``) finds a verified plan."""
    f = SafetyFilter(_with_horizon(cfg, REFERENCE_HORIZON, hold))
    d, engine = f.design, f.predictive
    starts = []
    for _ in range(1000 * count):
        x = box_sample(d, rng, box)  # the commands in flight (a delayed design) at u*
        engine.reset()
        if engine.find_plan(x - d.x_goal, np.zeros(d.m)):
            starts.append(x[: d.n_plant])
            if len(starts) == count:
                return np.array(starts)
    raise ValueError(
        f"{cfg.plant}: fewer than {count} certified states in 1000x as many samples of"
        f" |x - x*| <= {box_half_widths(d, box)}"
    )


def _box_loop(
    f: SafetyFilter, starts: np.ndarray, episode: int, rng: np.random.Generator
) -> tuple[_Trace, list[str], np.ndarray]:
    """The closed loop on ``f``'s model from each start for ``episode`` steps (module docstring): the
    trace, the labels and each decision's CPU time (this thread's, µs: what preemption does not inflate)."""
    d = f.design
    m = d.m
    steps = len(starts) * episode
    L = np.linalg.cholesky(np.linalg.inv(d.P))
    w_scale = 0.002 * np.sqrt(d.level.c) * np.abs(np.diag(L))
    W_inv = np.linalg.inv(d.W)
    threshold = f.config.fallback.threshold
    states, commands = np.empty((steps, d.n_plant)), np.empty((steps, m))
    outputs, times, cpu, labels = np.empty((steps, m)), np.empty(steps), np.empty(steps), []
    for k in range(steps):
        if k % episode == 0:
            f.reset()
            z = d.x_goal.copy()
            z[: d.n_plant] = starts[k // episode]
            b = rng.normal(size=m)
            bias = (0.5 * threshold * rng.uniform()) * b / np.sqrt(float(b @ d.W @ b))
        grow = d.B_d.T @ d.P @ d.A_d @ (z - d.x_goal)
        direction = W_inv @ grow
        push = (0.4 * threshold * rng.uniform()) * direction / (np.sqrt(float(grow @ direction)) or 1.0)
        u_pi = d.lqr(z) + bias + push
        x = z[: d.n_plant]
        t0 = time.thread_time_ns()
        dec = f.filter(x, u_pi)
        cpu[k] = (time.thread_time_ns() - t0) / 1e3
        states[k], commands[k], outputs[k], times[k] = x, u_pi, dec.command, dec.solve_time_us
        labels.append(_label(dec))
        z = d.step(z, dec.command)
        z[: d.n_plant] += w_scale[: d.n_plant] * rng.normal(size=d.n_plant)
    return _Trace(states, commands, [], times, outputs), labels, cpu


def _percentiles(t: np.ndarray) -> tuple[float, float]:
    return tuple(float(v) for v in np.percentile(t, [50, 99])) if len(t) else (np.nan, np.nan)


def bench_horizons(
    path: str,
    horizons: tuple[int, ...] = (0, 10, 25, 50),
    hold: int | None = None,
    episodes: int = 20,
    episode: int = 500,
    baseline_steps: int = 300,
    seed: int = 0,
    box=None,
) -> dict:
    """Latency by mode for each horizon on one config, against fresh solvers per decision.

    Parameters
    ----------
    path : str
        The plant configuration (YAML).
    horizons : tuple of int
        The predictive horizons N to measure (0: the one-step filter).
    hold : int, optional
        Control periods each later planned input is held (default: the config's ``barrier.hold``).
    episodes, episode : int
        Starts (certified box samples, shared by every horizon) and control periods per start.
    baseline_steps : int
        Steps replayed with fresh solvers per decision (the first ones of the loop).
    seed : int
        Seed of the starts, biases, pushes and disturbances.
    box : sequence of float, optional
        Half-widths around x* of the box the starts are sampled in, state units (default: the state
        limits; the arm's joint-limit box is mostly beyond its linear model's reach: use e.g. ±0.3 rad,
        ±1 rad/s).

    Returns
    -------
    dict
        ``plant``, ``hold``, ``steps`` and ``horizons``: per N a dict with ``span_s`` (the plan's span,
        s), ``agree`` (fraction of replayed decisions of the same mode) and ``modes``: per label of
        :data:`LABELS` that occurred and :data:`OUTSIDE` (all decisions outside S), ``steps``,
        ``p50_us``, ``p99_us``, ``max_us`` of the whole decision (wall time), ``cpu_p99_us`` (its CPU
        time, which preemption on a loaded machine does not inflate) and, where the baseline saw it,
        ``fresh_steps``, ``fresh_p50_us``, ``fresh_p99_us`` and ``ratio_p50`` (fresh over set-up-once).
    """
    cfg = load_config(path)
    hold = cfg.barrier.hold if hold is None else hold
    starts = certified_starts(cfg, episodes, hold, np.random.default_rng(seed), box)
    out: dict = {"plant": cfg.plant, "hold": hold, "steps": episodes * episode, "horizons": {}}
    for N in horizons:
        hcfg = _with_horizon(cfg, N, hold)
        f = SafetyFilter(hcfg)
        _box_loop(f, starts[:2], 200, np.random.default_rng(seed + 1))  # warm-up (imports, caches)
        trace, labels, cpu = _box_loop(f, starts, episode, np.random.default_rng(seed + 2))
        k = min(baseline_steps, len(labels))
        sub = _Trace(trace.states[:k], trace.commands[:k], [], trace.times[:k], trace.outputs[:k])
        t_fresh, _, l_fresh = _replay(FreshSetup(hcfg), sub, episode, _label)
        lab, lab_sub = np.array(labels), np.array(labels[:k])
        modes = {}
        outside = np.array([not name.endswith(", in S") for name in labels])
        for name in (*LABELS, OUTSIDE):
            sel_all = outside if name == OUTSIDE else lab == name
            t = trace.times[sel_all]
            if not len(t):
                continue
            p50, p99 = _percentiles(t)
            row = {"steps": len(t), "p50_us": p50, "p99_us": p99, "max_us": float(t.max())}
            row["cpu_p99_us"] = _percentiles(cpu[sel_all])[1]
            sel = outside[:k] if name == OUTSIDE else lab_sub == name
            if sel.any():
                f50, f99 = _percentiles(t_fresh[sel])
                ratio = f50 / float(np.median(sub.times[sel]))
                row.update(fresh_steps=int(sel.sum()), fresh_p50_us=f50, fresh_p99_us=f99, ratio_p50=ratio)
            modes[name] = row
        out["horizons"][N] = {
            "span_s": (sum(move_blocks(N, hold)) if N else 0) * cfg.dt,
            "agree": float(np.mean([a == b for a, b in zip(lab_sub, l_fresh, strict=True)])),
            "modes": modes,
        }
    return out


def format_horizons(r: dict) -> str:
    """The text report of :func:`bench_horizons`."""
    lines = [
        f"{r['plant']}: latency by horizon, hold {r['hold']}, {r['steps']} closed-loop steps per horizon from"
        " certified box starts (biased, disturbed policy); fresh = new solvers every decision",
        f"  {'N':>3} {'mode':20s} {'steps':>7} {'p50':>8} {'p99':>8} {'max':>9} {'cpu p99':>8}"
        f" | {'fresh':>5} {'p50':>9} {'p99':>9} {'ratio':>7}   [us]",
    ]
    for N, h in r["horizons"].items():
        for name, row in h["modes"].items():
            line = (
                f"  {N:>3} {name:20s} {row['steps']:7d} {row['p50_us']:8.1f} {row['p99_us']:8.1f}"
                f" {row['max_us']:9.1f} {row['cpu_p99_us']:8.1f}"
            )
            if "fresh_steps" in row:
                line += (
                    f" | {row['fresh_steps']:5d} {row['fresh_p50_us']:9.1f} {row['fresh_p99_us']:9.1f}"
                    f" {row['ratio_p50']:6.1f}x"
                )
            lines.append(line)
        lines.append(
            f"  {N:>3} plan span {h['span_s']:.3f} s; fresh baseline: modes agree on {h['agree']:.1%}"
        )
    return "\n".join(lines)
