"""``safety-filter coverage``: how much of a state box the filter certifies.

For uniform samples of a box around x* (default: the state limits, unbounded channels ±2 in their
unit) it reports three fractions, on the discrete linear model:

- ``in_S`` — inside the LQR ellipsoid S = {x̃ᵀPx̃ ≤ c} (the one-step filter's certified set);
- ``certified`` — the predictive engine (:mod:`filter.predictive`) finds a *verified* plan from that
  state with no prior plan (saturated LQR's rollout, else the planning QP, else the planning LP with
  its margins): the states where the filter's first command is certified;
- ``controllable`` — the N-step LP of :mod:`filter.planning` without margins (HiGHS): inputs within
  the limits that keep every control-period state within the state limits and the linear state rows
  (``state_rows``, a table's: :mod:`filter.config`) and end in an inner polytope of S (the cube
  |(Lᵀx̃_T)_i| ≤ √(c/n), P = LLᵀ). It is a lower bound of what a horizon-N
  plan with this blocking can reach; the independent check of both is a conic solver's
  (``../shared/tools/predictive_coverage.py``, cvxpy + Clarabel, the terminal set S itself).

The slice plot (``--plot``) shows the three sets on a plane of two channels (θ–θ̇ for the cart-pole,
the first joint's angle and rate otherwise), the others at x*. The box is sampled whole, also where a
state row cuts it: a sample beyond a row is outside S, and certified or controllable only if its first
predicted state already satisfies the row.
"""

from __future__ import annotations

import json
import time

import numpy as np

from .config import FilterConfig
from .design import Design
from .planning import PlanningLP
from .predictive import PredictiveFilter

__all__ = ["Coverage", "box_half_widths", "coverage", "parse_box"]

DEFAULT_RANGE = 2.0  # half-width for channels without state limits


class Coverage:
    """The three membership tests of one design, horizon and hold."""

    def __init__(self, cfg: FilterConfig, horizon: int, hold: int):
        self.design = d = Design.from_config(cfg)
        self.horizon, self.hold = horizon, hold
        b = cfg.barrier
        self.engine = PredictiveFilter(d, horizon, hold, b.tightening, qp_every_period=b.qp_every_period)
        e = self.engine
        self._lp = PlanningLP(
            e.A, e.B, e.P, e.c, e.ulo, e.uhi, e.xlo, e.xhi, horizon, hold, rows=(e.H, e.h)
        )  # fmt: skip

    def in_S(self, e: np.ndarray) -> bool:
        return bool(e @ self.design.P @ e <= self.design.level.c)

    def certified(self, e: np.ndarray) -> bool:
        self.engine.reset()
        return self.engine.find_plan(e, np.zeros(self.design.m))

    def controllable(self, e: np.ndarray) -> bool:
        return self._lp.solve(e, np.zeros(self.design.m)) is not None


def parse_box(text: str | None) -> list[float] | None:
    """The ``--box`` option: comma-separated half-widths (state units), brackets allowed; None stays None."""
    return None if text is None else [float(v) for v in text.strip("[]").split(",")]


def box_half_widths(d: Design, half=None) -> np.ndarray:
    """The half-widths of the sampled box around x*, state units: ``half`` (one per state) if given,
    else the state limits' (the nearer side), ``DEFAULT_RANGE`` on channels without limits."""
    if half is not None:
        half = np.asarray(half, float)
        if half.shape != (d.n,):
            raise ValueError(f"--box needs {d.n} half-widths, got {half.shape[0] if half.ndim else 1}")
        return half
    lim = np.minimum(d.x_max - d.x_goal, d.x_goal - d.x_min)
    return np.where(np.isfinite(lim), lim, DEFAULT_RANGE)


def coverage(
    cfg: FilterConfig,
    box=None,
    samples: int = 1000,
    horizon: int | None = None,
    hold: int | None = None,
    seed: int = 0,
    lp: bool = True,
) -> dict:
    """The fractions of the box (module docstring) and their sample sizes and timings."""
    horizon = cfg.barrier.horizon if horizon is None else horizon
    hold = cfg.barrier.hold if hold is None else hold
    if horizon < 1:
        horizon = 25  # the one-step filter certifies S only; measure what N = 25 would add
    cov = Coverage(cfg, horizon, hold)
    d = cov.design
    half = box_half_widths(d, box)
    lo = np.maximum(-half, d.x_min - d.x_goal)
    hi = np.minimum(half, d.x_max - d.x_goal)
    rng = np.random.default_rng(seed)
    counts = {"in_S": 0, "certified": 0, "controllable": 0}
    times = {"certified": 0.0, "controllable": 0.0}
    for _ in range(samples):
        e = rng.uniform(lo, hi)
        counts["in_S"] += cov.in_S(e)
        t = time.perf_counter()
        counts["certified"] += cov.certified(e)
        times["certified"] += time.perf_counter() - t
        if lp:
            t = time.perf_counter()
            counts["controllable"] += cov.controllable(e)
            times["controllable"] += time.perf_counter() - t
    out = {k: v / samples for k, v in counts.items()}
    if not lp:
        out["controllable"] = None
    out.update(
        plant=d.plant,
        samples=samples,
        box=half.tolist(),
        horizon=horizon,
        hold=hold,
        span_s=cov.engine.T * d.dt,
        seconds=times,
    )
    return out


def plot_slice(cfg: FilterConfig, path: str, horizon: int, hold: int, box=None, grid: int = 25) -> None:
    """A PNG of the three sets on a plane of two channels (module docstring)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise ValueError(
            "--plot needs matplotlib: pip install 'lqr-safety-filter[sim]' (or matplotlib)"
        ) from e
    horizon = horizon if horizon and horizon > 0 else 25
    cov = Coverage(cfg, horizon, hold)
    d = cov.design
    i, j = (2, 3) if d.plant.startswith("cartpole") and d.n == 4 else (0, d.n // 2)
    half = box_half_widths(d, box)
    a, b = np.linspace(-half[i], half[i], grid), np.linspace(-half[j], half[j], grid)
    sets = np.zeros((3, grid, grid))
    for p, va in enumerate(a):
        for q, vb in enumerate(b):
            e = np.zeros(d.n)
            e[i], e[j] = va, vb
            sets[:, q, p] = cov.in_S(e), cov.certified(e), cov.controllable(e)
    fig, ax = plt.subplots(figsize=(6, 5))
    for k, (name, color) in enumerate(
        [("controllable (LP)", "tab:gray"), ("certified (predictive)", "tab:green"), ("in S", "tab:blue")]
    ):
        layer = sets[[2, 1, 0][k]]
        ax.contourf(a, b, layer, levels=[0.5, 1.5], colors=[color], alpha=0.45)
        ax.plot([], [], color=color, lw=8, alpha=0.45, label=name)
    ax.set_xlabel(f"{d.state_names[i]} [{d.state_units[i]}]")
    ax.set_ylabel(f"{d.state_names[j]} [{d.state_units[j]}]")
    ax.set_title(f"{d.plant}: N = {horizon}, hold {hold} (other states at x*)")
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def format_coverage(r: dict) -> str:
    ctrl = "n/a" if r["controllable"] is None else f"{r['controllable']:.1%}"
    return (
        f"{r['plant']}: {r['samples']} samples of |x - x*| <= {r['box']},"
        f" horizon {r['horizon']} hold {r['hold']}"
        f" (plan spans {r['span_s']:.2f} s)\n"
        f"  in S {r['in_S']:.1%}, certified {r['certified']:.1%}, controllable (LP) {ctrl}\n"
        f"  time: certified {r['seconds']['certified']:.1f} s, LP {r['seconds']['controllable']:.1f} s"
    )


def dumps(r: dict) -> str:
    return json.dumps(r, indent=2)
