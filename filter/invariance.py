"""``safety-filter invariance``: the invariance campaign on the model.

The claim checked (issue 14): from every state where the filter's first decision is certified, no
sequence of commands — however adversarial — makes the filter's *model* leave its state limits, and
every later decision stays certified (``Decision.certified``: the one-step condition inside S, or a
plan verified on the model outside it, :mod:`filter.predictive`).

One campaign on one filter:

1. draw a state uniformly in a box around x* (:func:`box_sample`: the half-widths of
   :func:`filter.coverage.box_half_widths`, cut to the state limits; the commands in flight of a
   delayed design at u*), reset the filter and decide at it for the saturated-LQR command; keep the
   start only if that first decision is certified (at most ``max_samples`` draws in all);
2. apply the decided command to the filter's own discrete model (:meth:`filter.design.Design.step`)
   and, for ``steps`` control periods, ask the filter for one of the :data:`COMMANDS` (:func:`command`)
   and apply what it decides;
3. after every applied command count a *violation* if any state is beyond its limit or its state rows (a
   table's points by their exact heights, :mod:`filter.dynamics`; exactly, no tolerance), a *lost* step if
   that decision was not certified, and a *non-finite* command (which ends the start); keep the worst
   normalized state margin and the modes and reasons of all decisions.

The commands cycle over the starts: ``grow`` is the adversary of the LQR value — every input at the
limit that increases ``V(x⁺)``, the sign of ``∂V(x⁺)/∂u = 2 B_dᵀ P (A_d x̃ + B_d ũ)`` at ``ũ = 0`` —
``bang`` a random vertex of the input box, ``random`` uniform in the input box widened by 25 % of its
width on each side (so beyond the limits, which the filter must clip or refuse). These three are mostly
farther from the LQR command than the deviation threshold, so the filter applies its backup without
considering them. ``edge`` is the adversary the filter must weigh: the steepest growth of ``V(x⁺)`` from
the LQR command in the W metric, ``u_lqr + 0.99 τ W⁻¹g / √(gᵀW⁻¹g)`` with ``g`` the gradient at ``u_lqr``
and τ the deviation threshold (clipped to the widened box when τ is that large), so that the predictive
filter passes or projects it at every step outside S.

:func:`random_plant` makes the second population: stabilizable random plants (2–4 states, 1–2 inputs)
with random asymmetric state and input boxes and a predictive filter (default N = 15, hold 2).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from .config import FilterConfig
from .coverage import box_half_widths
from .design import Design
from .safety_filter import SafetyFilter

__all__ = [
    "COMMANDS",
    "Invariance",
    "box_sample",
    "campaign",
    "command",
    "format_invariance",
    "random_plant",
    "random_plants",
]

log = logging.getLogger(__name__)

COMMANDS = ("grow", "bang", "random", "edge")
"""The command generators of :func:`command`, in the order the starts cycle through them."""


@dataclass
class Invariance:
    """The outcome of a campaign (counts over all starts; one plant, or a population's sum).

    Attributes
    ----------
    plant : str
        The config's plant name (or the population's, e.g. ``50 random plants``).
    source : str
        The config's file (empty if it was built in memory).
    starts, requested : int
        Certified starts run, and asked for (fewer if the sample budget or the time limit ran out).
    samples : int
        Box states drawn (certified or not).
    steps : int
        Control periods per start after its first decision (each decision is one period).
    decisions : int
        Decisions in all, first ones included.
    violations : int
        Applied commands after which the model state was beyond a state limit or a state row (a table's
        point below its floor).
    lost : int
        Decisions after a start's first whose ``certified`` was False.
    non_finite : int
        Decisions whose command had a NaN or an infinity (each ends its start).
    worst_margin : float
        The smallest normalized state margin after any applied command, ``min(x − x_min, x_max − x)``
        over the channels with limits divided by the limits' half-width, and each state row's slack
        divided by its slack at x* (a table's point: its height above its floor, exact; dimensionless; < 0
        is a violation, 1 is the box's centre); inf if no step ran.
    modes, reasons : dict of str to int
        Decisions per :class:`filter.Mode` and per :class:`filter.Reason` value.
    seconds : float
        Wall time, s (sampling, planning and decisions).
    box : list of float
        Half-widths around x* of the start box, state units (the model's n states).
    horizon, hold : int
        The predictive filter's N and hold (0, 1: the one-step filter).
    plants : int
        Plants summed into this result.
    """

    plant: str
    starts: int
    requested: int
    samples: int
    steps: int
    decisions: int = 0
    violations: int = 0
    lost: int = 0
    non_finite: int = 0
    worst_margin: float = float("inf")
    modes: dict[str, int] = field(default_factory=dict)
    reasons: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0
    box: list[float] = field(default_factory=list)
    horizon: int = 0
    hold: int = 1
    plants: int = 1
    source: str = ""

    @property
    def passed(self) -> bool:
        """No violation, no certificate lost, no non-finite command, and at least one start ran."""
        return self.starts > 0 and self.violations == self.lost == self.non_finite == 0

    def to_dict(self) -> dict:
        """JSON-able (``worst_margin`` None if no step ran), with ``passed``."""
        out = asdict(self)
        out["worst_margin"] = None if not np.isfinite(self.worst_margin) else self.worst_margin
        out["passed"] = self.passed
        return out

    @classmethod
    def total(cls, plant: str, results: Sequence[Invariance]) -> Invariance:
        """The sum of ``results`` (e.g. one per random plant) under the name ``plant``; ``box`` empty,
        ``horizon`` and ``hold`` of the first."""
        modes: Counter[str] = Counter()
        reasons: Counter[str] = Counter()
        for r in results:
            modes.update(r.modes)
            reasons.update(r.reasons)
        first = results[0] if results else cls(plant, 0, 0, 0, 0)
        return cls(
            plant=plant,
            starts=sum(r.starts for r in results),
            requested=sum(r.requested for r in results),
            samples=sum(r.samples for r in results),
            steps=first.steps,
            decisions=sum(r.decisions for r in results),
            violations=sum(r.violations for r in results),
            lost=sum(r.lost for r in results),
            non_finite=sum(r.non_finite for r in results),
            worst_margin=min((r.worst_margin for r in results), default=float("inf")),
            modes=dict(modes),
            reasons=dict(reasons),
            seconds=sum(r.seconds for r in results),
            horizon=first.horizon,
            hold=first.hold,
            plants=sum(r.plants for r in results),
        )


# ----------------------------------------------------------------------------------------------
def random_plant(seed: int, horizon: int = 15, hold: int = 2) -> FilterConfig:
    """A random stabilizable plant with random state and input boxes, as a filter configuration.

    Parameters
    ----------
    seed : int
        Seed of everything drawn: 2–4 states, 1–2 inputs, ``A`` with N(0, 1) entries and ``B`` (redrawn
        until (A, B) is controllable), ``dt`` 0.01 or 0.05 s, Bryson weights, input limits ±(1–5) and
        state limits ±(0.5–2) per channel (independent sides; dimensionless units ``1``).
    horizon, hold : int
        The predictive filter's ``barrier.horizon`` and ``barrier.hold``.

    Returns
    -------
    FilterConfig
        Plant ``random<seed>``, goal at the origin, ``gamma`` 0.2, ``margin`` 0.9, no deviation fallback
        (threshold 1e9).
    """
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(2, 5)), int(rng.integers(1, 3))
    while True:
        A = rng.normal(scale=1.0, size=(n, n))
        B = rng.normal(size=(n, m))
        if np.linalg.matrix_rank(np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])) == n:
            break
    raw = {
        "plant": f"random{seed}",
        "dt": float(rng.choice([0.01, 0.05])),
        "states": [{"name": f"x{i}", "unit": "1"} for i in range(n)],
        "inputs": [{"name": f"u{j}", "unit": "1"} for j in range(m)],
        "model": {"kind": "matrices", "A": A.tolist(), "B": B.tolist()},
        "x_goal": [0.0] * n,
        "u_goal": [0.0] * m,
        "Q": {"bryson": rng.uniform(0.2, 2.0, n).tolist()},
        "R": {"bryson": rng.uniform(0.5, 3.0, m).tolist()},
        "input_limits": {"lower": (-rng.uniform(1, 5, m)).tolist(), "upper": rng.uniform(1, 5, m).tolist()},
        "state_limits": {
            "lower": (-rng.uniform(0.5, 2, n)).tolist(),
            "upper": rng.uniform(0.5, 2, n).tolist(),
        },
        "barrier": {"gamma": 0.2, "margin": 0.9, "horizon": horizon, "hold": hold},
        "fallback": {"threshold": 1e9, "hysteresis": 3},
    }
    return FilterConfig.model_validate(raw)


def box_sample(d: Design, rng: np.random.Generator, box: Sequence[float] | None = None) -> np.ndarray:
    """A model state drawn uniformly in the box around x* (module docstring).

    Parameters
    ----------
    d : Design
        The design whose model state is drawn.
    rng : numpy.random.Generator
        The source of the draw.
    box : sequence of float, optional
        Half-widths around x*, state units, one per model state (:func:`filter.coverage.box_half_widths`:
        default the state limits' nearer side, ±2 on unbounded channels); the box is cut to the limits.

    Returns
    -------
    ndarray, shape (n,)
        The state, absolute units; with an actuation delay the commands in flight are u*.
    """
    half = box_half_widths(d, box)
    lo, hi = np.maximum(d.x_goal - half, d.x_min), np.minimum(d.x_goal + half, d.x_max)
    x = d.x_goal.copy()
    k = d.n_plant
    x[:k] = rng.uniform(lo[:k], hi[:k])
    return x


def command(
    d: Design, x: np.ndarray, kind: str, rng: np.random.Generator, threshold: float = np.inf
) -> np.ndarray:
    """A policy's command at the model state ``x`` (absolute units; module docstring).

    Parameters
    ----------
    d : Design
        The filter's design.
    x : ndarray, shape (n,)
        The model state.
    kind : str
        One of :data:`COMMANDS`.
    rng : numpy.random.Generator
        The source of ``bang`` and ``random``.
    threshold : float
        The deviation threshold τ of ``edge`` (``fallback.threshold``, in the W metric's input units).

    Returns
    -------
    ndarray, shape (m,)
        The command, input units.
    """
    span = d.u_max - d.u_min
    if kind == "grow":
        g = d.B_d.T @ d.P @ d.A_d @ (x - d.x_goal)
        return np.where(g >= 0, d.u_max, d.u_min)
    if kind == "bang":
        return np.where(rng.uniform(size=d.m) < 0.5, d.u_min, d.u_max)
    if kind == "random":
        return d.u_min - 0.25 * span + 1.5 * span * rng.uniform(size=d.m)
    if kind == "edge":
        u = d.lqr(x)
        g = d.B_d.T @ d.P @ (d.A_d @ (x - d.x_goal) + d.B_d @ (u - d.u_goal))
        direction = np.linalg.solve(d.W, g)
        norm = np.sqrt(float(g @ direction)) or 1.0
        u = u + min(0.99 * threshold, 1e3 * float(np.max(span))) * direction / norm
        return np.clip(u, d.u_min - 0.25 * span, d.u_max + 0.25 * span)
    raise ValueError(f"unknown command kind {kind!r}: one of {COMMANDS}")


def _margin(d: Design, x: np.ndarray) -> float:
    """The normalized state margin of the model state ``x`` over the channels with limits and the state rows
    (:class:`Invariance`)."""
    finite = np.isfinite(d.x_min) & np.isfinite(d.x_max)
    lo, hi = d.x_min[finite], d.x_max[finite]
    margins = [np.minimum(x[finite] - lo, hi - x[finite]) / (0.5 * (hi - lo))]
    k = len(d.state_upper) - (0 if d.table is None else len(d.table.floor))
    H, h = d.state_rows[:k], d.state_upper[:k]
    margins.append((h - H @ x) / (h - H @ d.x_goal))
    if d.table is not None:
        nv = len(d.table.kinematics[4])
        low = d.table.floor
        margins.append((d.table.heights(x[:nv]) - low) / (d.table.heights(d.x_goal[:nv]) - low))
    return float(np.min(np.concatenate(margins), initial=np.inf))


def campaign(
    f: SafetyFilter,
    starts: int,
    steps: int = 200,
    seed: int = 0,
    box: Sequence[float] | None = None,
    *,
    max_samples: int | None = None,
    time_limit: float | None = None,
    progress: Callable[[int], object] | None = None,
) -> Invariance:
    """Run the invariance campaign (module docstring) on the filter ``f`` and its own model.

    Parameters
    ----------
    f : SafetyFilter
        The filter under test; reset at every start.
    starts : int
        Certified starts to run.
    steps : int
        Control periods per start after its first decision.
    seed : int
        Seed of the start states and the commands.
    box : sequence of float, optional
        Half-widths of the start box around x*, state units (:func:`box_sample`).
    max_samples : int, optional
        Box draws allowed in all (default ``20 * starts``).
    time_limit : float, optional
        Wall time, s, after which no new start begins (the result says how many ran).
    progress : callable, optional
        Called with 1 after each certified start (e.g. ``tqdm.update``).

    Returns
    -------
    Invariance
        The counts, the worst margin and the wall time.
    """
    d, rng = f.design, np.random.default_rng(seed)
    k, threshold = d.n_plant, f.config.fallback.threshold
    p = f.predictive
    r = Invariance(
        plant=d.plant,
        starts=0,
        requested=starts,
        samples=0,
        steps=steps,
        box=box_half_widths(d, box).tolist(),
        source=f.config.source or "",
        horizon=f.horizon,
        hold=p.hold if p is not None else 1,
    )
    modes: Counter[str] = Counter()
    reasons: Counter[str] = Counter()
    t0 = time.perf_counter()
    budget = 20 * starts if max_samples is None else max_samples
    while r.starts < starts and r.samples < budget:
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            log.warning("%s: time limit of %.0f s reached after %d starts", d.plant, time_limit, r.starts)
            break
        r.samples += 1
        f.reset()
        x = box_sample(d, rng, box)
        dec = f.filter(x[:k], d.lqr(x))
        if not dec.certified:
            continue
        kind = COMMANDS[r.starts % len(COMMANDS)]
        r.starts += 1
        for step in range(steps + 1):
            if step:
                dec = f.filter(x[:k], command(d, x, kind, rng, threshold))
                r.lost += not dec.certified
            if not np.all(np.isfinite(dec.command)):
                r.non_finite += 1
                break
            x = d.step(x, dec.command)
            margin = _margin(d, x)
            r.violations += not margin >= 0.0  # a NaN state counts too
            r.worst_margin = min(r.worst_margin, margin)
        counts = f.counters
        modes.update(counts["mode"])
        reasons.update(counts["reason"])
        if progress is not None:
            progress(1)
    r.decisions = sum(modes.values())
    r.modes, r.reasons = dict(modes), dict(reasons)
    r.seconds = time.perf_counter() - t0
    log.info(
        "%s: %d certified starts of %d draws x %d steps: %d violations, %d lost, %d non-finite (%.1f s)",
        d.plant, r.starts, r.samples, steps, r.violations, r.lost, r.non_finite, r.seconds,
    )  # fmt: skip
    return r


def random_plants(
    count: int,
    starts: int,
    steps: int = 200,
    seed: int = 0,
    *,
    time_limit: float | None = None,
    progress: Callable[[int], object] | None = None,
) -> tuple[Invariance, list[Invariance]]:
    """The campaign on ``count`` random plants (:func:`random_plant` of seeds ``seed``, ``seed + 1``, …).

    Parameters
    ----------
    count, starts, steps : int
        Plants, certified starts per plant, control periods per start after the first decision.
    seed : int
        The first plant's seed; each plant's campaign uses its own seed.
    time_limit : float, optional
        Wall time per plant, s (:func:`campaign`).
    progress : callable, optional
        Called with 1 after each plant.

    Returns
    -------
    total : Invariance
        The sum over the plants (``plant``: ``<count> random plants``).
    each : list of Invariance
        One per plant, in seed order.
    """
    each = []
    for s in range(seed, seed + count):
        each.append(campaign(SafetyFilter(random_plant(s)), starts, steps, s, time_limit=time_limit))
        if progress is not None:
            progress(1)
    return Invariance.total(f"{count} random plants", each), each


def format_invariance(r: Invariance) -> str:
    """A short text report of one result."""
    verdict = "PASSED" if r.passed else "FAILED"
    name = f"{r.source} ({r.plant})" if r.source else r.plant
    box = f", box |x - x*| <= {np.array2string(np.asarray(r.box), precision=3)}" if r.box else ""
    margin = "n/a" if not np.isfinite(r.worst_margin) else f"{r.worst_margin:.3g}"
    modes = ", ".join(f"{k} {v}" for k, v in sorted(r.modes.items()))
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(r.reasons.items()))
    return "\n".join(
        [
            f"{name}: {verdict} — {r.starts} of {r.requested} certified starts"
            f" ({r.samples} draws{box}) x {r.steps} steps, horizon {r.horizon} hold {r.hold}",
            f"  state-limit/row violations {r.violations}, certified lost {r.lost}, non-finite commands"
            f" {r.non_finite}; worst state margin {margin} (fraction of the half-width)",
            f"  {r.decisions} decisions in {r.seconds:.1f} s: modes {modes}; reasons {reasons}",
        ]
    )
