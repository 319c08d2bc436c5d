"""The decision logic: pass, project or fall back, every control period.

``SafetyFilter.filter(x, u_π)`` returns a :class:`Decision`:

- **pass** — ``u_π`` is inside the input box (and rate limit) and satisfies the exact discrete
  barrier condition: it is returned bit-for-bit, and no QP is solved;
- **project** — the closest command in the W-metric that satisfies the condition (below);
- **fallback** — the saturated LQR command, when the command is malformed (``bad_command``), the
  state is outside S (``outside_set``), ``‖u_π − u_lqr‖_W`` exceeds the threshold (``deviation``),
  the QP is not solved (``solver_failure``), or while hysteresis holds after any of these
  (``hysteresis``). A malformed state cannot be regulated: the answer is the equilibrium input
  ``u*`` clipped to the limits (``bad_state``). Nothing that fails ever yields the raw command.

**Why the projection is exact.** Let ``C = {ũ : q(ũ) ≤ 0} ∩ box`` (convex; :mod:`filter.barrier`).
The QP replaces ``q ≤ 0`` by a tangent half-space ``H ⊇ {q ≤ 0}`` (convexity), so its minimizer
``ũ_qp`` (clipped into the box) minimizes the distance over a superset of ``C``. If ``q(ũ_qp) ≤ 0``
it lies in ``C`` and is therefore the exact projection. Otherwise the segment from the LQR command
(in ``C`` for every state in S) to ``ũ_qp`` lies in the box, and the closed-form root of ``q`` on it
gives a point of ``C`` on the boundary; the next QP is linearized there, which converges to the
KKT point of the exact problem. The command returned is always one that was *checked* against the
exact condition — never an unverified QP output.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np

from .barrier import Barrier
from .config import FilterConfig, load_config
from .design import Design, design
from .qp import Projection

__all__ = ["Decision", "Mode", "Reason", "SafetyFilter"]

log = logging.getLogger(__name__)


class Mode(str, Enum):
    PASS = "pass"
    PROJECT = "project"
    FALLBACK = "fallback"

    def __str__(self) -> str:
        return self.value


class Reason(str, Enum):
    """Why a decision was taken. The wire code is the position in this (append-only) list."""

    OK = "ok"
    PROJECTED = "projected"
    DEVIATION = "deviation"
    SOLVER_FAILURE = "solver_failure"
    OUTSIDE_SET = "outside_set"
    BAD_COMMAND = "bad_command"
    BAD_STATE = "bad_state"
    HYSTERESIS = "hysteresis"
    STALE_COMMAND = "stale_command"
    POLICY_LOST = "policy_lost"

    def __str__(self) -> str:
        return self.value

    @property
    def code(self) -> int:
        return _REASON_CODES[self]

    @classmethod
    def from_code(cls, code: int) -> Reason:
        return _REASONS[code]


_REASONS = list(Reason)
_REASON_CODES = {r: i for i, r in enumerate(_REASONS)}


@dataclass(frozen=True, slots=True)
class Decision:
    """One control period's outcome. Commands in input units; barrier values in units of ``V``.

    ``barrier`` is h(x); ``barrier_next`` the predicted h(x⁺) under ``command`` on the discrete
    model, ``raw_barrier_next`` the same under the raw command (nan if malformed or if the state
    is); ``correction = ‖command − u_π‖₂`` (nan for a malformed command); ``solve_time_us`` is the
    whole decision's wall time in µs.
    """

    command: np.ndarray
    mode: Mode
    reason: Reason
    barrier: float
    barrier_next: float
    raw_barrier_next: float
    correction: float
    lqr_command: np.ndarray
    solver_status: str
    solver_iterations: int
    solve_time_us: float

    @property
    def intervened(self) -> bool:
        return self.mode is not Mode.PASS


_NAN = float("nan")


class SafetyFilter:
    """The LQR-barrier safety filter of one plant (not thread-safe: one per control loop)."""

    def __init__(self, config: FilterConfig):
        self.config = config
        self.design: Design = design(config)
        d = self.design
        self._barrier = Barrier(d.P, d.A_d, d.B_d, d.level.c, config.barrier.gamma)
        self._qp = Projection(d.W)
        self._du_lo = d.u_min - d.u_goal
        self._du_hi = d.u_max - d.u_goal
        self._safe_state_command = np.clip(d.u_goal, d.u_min, d.u_max)
        rl = config.barrier.rate_limit
        self._rate = None if rl is None else np.array(rl, dtype=float)
        self._threshold = config.fallback.threshold
        self._hysteresis = config.fallback.hysteresis
        self._refinements = config.barrier.refinements
        self.reset()

    @classmethod
    def from_config(cls, path: str | Path) -> SafetyFilter:
        """Load ``path`` (YAML) and design the filter; raises ``ConfigError`` / ``ValueError``."""
        return cls(load_config(path))

    def reset(self) -> None:
        """Forget the episode: hysteresis, previous command, counters."""
        self._latched = False
        self._acceptable_streak = 0
        self._last_command: np.ndarray | None = None
        self.counters = {"mode": Counter(), "reason": Counter()}

    # ------------------------------------------------------------------------------------------
    def filter(self, state, command) -> Decision:
        """Decide the command to apply at ``state`` for the policy's ``command`` (absolute units)."""
        t0 = time.perf_counter_ns()
        d = self.design
        x = _vector(state, d.n)
        if x is None:
            return self._finish(t0, self._safe_state_command, Mode.FALLBACK, Reason.BAD_STATE)
        e = x - d.x_goal
        h = self._barrier.h(e)
        u_lqr = np.clip(d.u_goal - d.K @ e, d.u_min, d.u_max)
        u_pi = _vector(command, d.m)
        if u_pi is None:
            return self._fallback(t0, u_lqr, Reason.BAD_COMMAND, h, e)
        cond = self._barrier.condition(e, h)
        du_pi = u_pi - d.u_goal
        q_pi = cond.q(du_pi)
        raw_next = (1.0 - self._barrier.gamma) * h - q_pi
        if h < 0.0:
            return self._fallback(t0, u_lqr, Reason.OUTSIDE_SET, h, e, u_pi, raw_next)
        diff = u_pi - u_lqr
        if float(diff @ (d.W @ diff)) > self._threshold**2:
            return self._fallback(t0, u_lqr, Reason.DEVIATION, h, e, u_pi, raw_next)
        if self._latched:
            self._acceptable_streak += 1
            if self._acceptable_streak <= self._hysteresis:
                return self._fallback(t0, u_lqr, Reason.HYSTERESIS, h, e, u_pi, raw_next)
            self._latched = False
        lo, hi = self._box()
        if q_pi <= 0.0 and (du_pi >= lo).all() and (du_pi <= hi).all():
            return self._finish(t0, u_pi, Mode.PASS, Reason.OK, h, raw_next, raw_next, u_pi, u_lqr)
        du, status, iters = self._project(cond, du_pi, u_lqr - d.u_goal, lo, hi)
        if du is None:
            return self._fallback(t0, u_lqr, Reason.SOLVER_FAILURE, h, e, u_pi, raw_next, status, iters)
        u = du + d.u_goal
        nxt = (1.0 - self._barrier.gamma) * h - cond.q(du)
        return self._finish(t0, u, Mode.PROJECT, Reason.PROJECTED, h, nxt, raw_next, u_pi, u_lqr, status, iters)

    def fallback(self, state, reason: Reason) -> Decision:
        """The saturated LQR decision at ``state`` for an external ``reason`` (e.g. a stale command)."""
        t0 = time.perf_counter_ns()
        x = _vector(state, self.design.n)
        if x is None:
            return self._finish(t0, self._safe_state_command, Mode.FALLBACK, Reason.BAD_STATE)
        e = x - self.design.x_goal
        u_lqr = self.design.lqr(x)
        return self._fallback(t0, u_lqr, reason, self._barrier.h(e), e)

    # ------------------------------------------------------------------------------------------
    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        if self._rate is None or self._last_command is None:
            return self._du_lo, self._du_hi
        prev = self._last_command - self.design.u_goal
        return np.maximum(self._du_lo, prev - self._rate), np.minimum(self._du_hi, prev + self._rate)

    def _project(self, cond, du_pi, du_lqr, lo, hi):
        """Tangent-QP refinements made exact by the closed-form blend (module docstring)."""
        point = cond.blend(du_lqr, np.clip(du_pi, lo, hi))
        best, best_cost, status, iters = None, np.inf, "unsolved", 0
        W = self.design.W
        for _ in range(self._refinements):
            a, b = cond.tangent(point)
            res = self._qp.solve(du_pi, lo, hi, a, b)
            status, iters = res.status, iters + res.iterations
            if res.du is None:
                return None, status, iters
            du_qp = np.clip(res.du, lo, hi)
            exact = cond.q(du_qp) <= 0.0
            point = du_qp if exact else cond.blend(du_lqr, du_qp)
            r = point - du_pi
            cost = float(r @ (W @ r))
            if cost < best_cost:
                best, best_cost = point, cost
            if exact:
                break
        return best, status, iters

    def _fallback(self, t0, u_lqr, reason, h, e, u_pi=None, raw_next=_NAN, status="not_run", iters=0):
        du = u_lqr - self.design.u_goal
        nxt = (1.0 - self._barrier.gamma) * h - self._barrier.condition(e, h).q(du)
        return self._finish(t0, u_lqr, Mode.FALLBACK, reason, h, nxt, raw_next, u_pi, u_lqr, status, iters)

    def _finish(
        self,
        t0: int,
        u: np.ndarray,
        mode: Mode,
        reason: Reason,
        h: float = _NAN,
        nxt: float = _NAN,
        raw_next: float = _NAN,
        u_pi: np.ndarray | None = None,
        u_lqr: np.ndarray | None = None,
        status: str = "not_run",
        iters: int = 0,
    ) -> Decision:
        self._last_command = u
        if mode is Mode.FALLBACK and reason is not Reason.HYSTERESIS:
            self._latched, self._acceptable_streak = True, 0
        self.counters["mode"][mode.value] += 1
        self.counters["reason"][reason.value] += 1
        correction = _NAN if u_pi is None else float(np.linalg.norm(u - u_pi))
        return Decision(
            command=u,
            mode=mode,
            reason=reason,
            barrier=h,
            barrier_next=nxt,
            raw_barrier_next=raw_next,
            correction=correction,
            lqr_command=u if u_lqr is None else u_lqr,
            solver_status=status,
            solver_iterations=iters,
            solve_time_us=(time.perf_counter_ns() - t0) / 1e3,
        )


def _vector(v, size: int) -> np.ndarray | None:
    """``v`` as a finite float vector of ``size`` entries, or None."""
    try:
        a = np.array(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.shape[0] != size or not np.isfinite(a).all():
        return None
    return a
