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
Each QP replaces ``q ≤ 0`` by its linearization, a half-space that contains ``{q ≤ 0}`` (convexity),
and the SQP iterates converge to the KKT point of the exact problem (optimality). Feasibility does
not rest on that convergence: the final point is clipped into the box and checked against the exact
condition; if it fails, the segment from the LQR command (in ``C`` for every state in S) to it lies
in the box, and the closed-form root of ``q`` on that segment gives a point of ``C``. The command
returned is always one that was *checked* against the exact condition — never an unverified QP
output.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from .barrier import Barrier
from .config import FilterConfig, load_config
from .design import Design, design
from .qp import Projection

__all__ = ["Decision", "Mode", "Reason", "SafetyFilter"]


class Mode(StrEnum):
    PASS = "pass"
    PROJECT = "project"
    FALLBACK = "fallback"


class Reason(StrEnum):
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

    @property
    def code(self) -> int:
        return _REASON_CODES[self]

    @classmethod
    def from_code(cls, code: int) -> Reason:
        return _REASONS[code]


_REASONS = list(Reason)
_REASON_CODES = {r: i for i, r in enumerate(_REASONS)}


@dataclass(slots=True)
class Decision:
    """One control period's outcome. Commands in input units; barrier values in units of ``V``.

    ``barrier`` is h(x); ``barrier_next`` the predicted h(x⁺) under ``command`` on the discrete
    model, ``raw_barrier_next`` the same under the raw command (nan if malformed or if the state
    is); ``correction = ‖command − u_π‖₂`` (nan for a malformed command); ``solve_time_us`` is the
    whole decision's wall time in µs. Treat it as read-only (not frozen only for speed).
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
_PASS, _FALLBACK, _OK = Mode.PASS, Mode.FALLBACK, Reason.OK  # enum attribute access is slow in 3.11
_BAD = (_NAN, _NAN, _NAN, None)
_STEP_TOL = 1e-5  # SQP stop: W-norm step relative to the point, above OSQP's eps (1e-7) and its noise
_MAX_CONDITION = 1e4  # ADMM stalls on worse-conditioned Hessians (measured on the arm: 5.6e4 → max_iter)


class SafetyFilter:
    """The LQR-barrier safety filter of one plant (not thread-safe: one per control loop)."""

    def __init__(self, config: FilterConfig, *, solver_settings: dict | None = None):
        """Design the filter of ``config``; ``solver_settings`` override OSQP's (see :mod:`filter.qp`)."""
        self.config = config
        self.design: Design = design(config)
        d = self.design
        self._barrier = Barrier(d.P, d.A_d, d.B_d, d.level.c, config.barrier.gamma, config.barrier.robustness)
        self._qp = Projection(d.W, **(solver_settings or {}))
        self._bounds = (d.u_min.tolist(), d.u_max.tolist())
        self._safe_state_command = np.clip(d.u_goal, d.u_min, d.u_max)
        rl = config.barrier.rate_limit
        self._rate = None if rl is None else np.array(rl, dtype=float)
        self._threshold2 = config.fallback.threshold**2
        self._decay = 1.0 - config.barrier.gamma  # h(x⁺) ≥ decay · h(x) + band
        self._band = self._barrier.band
        self._hysteresis = config.fallback.hysteresis
        self._refinements = config.barrier.refinements
        # Cap of the multiplier λ in the SQP Hessian W + 2λG, so that cond(H) ≤ _MAX_CONDITION.
        w = np.linalg.eigvalsh(d.W)
        g_max = float(np.linalg.eigvalsh(self._barrier.G).max())
        self._lam_cap = max(_MAX_CONDITION * w[0] - w[-1], 0.0) / (2.0 * g_max)
        self._forms = _StepForms(d)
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
        self._mode_counts: Counter[Mode] = Counter()
        self._reason_counts: Counter[Reason] = Counter()

    @property
    def counters(self) -> dict[str, dict[str, int]]:
        """Decisions since the last reset, per mode and per reason."""
        return {
            "mode": {m.value: n for m, n in self._mode_counts.items()},
            "reason": {r.value: n for r, n in self._reason_counts.items()},
        }

    # ------------------------------------------------------------------------------------------
    def filter(self, state, command) -> Decision:
        """Decide the command to apply at ``state`` for the policy's ``command`` (absolute units)."""
        t0 = time.perf_counter_ns()
        d = self.design
        x, u_pi = _vector(state, d.n), _vector(command, d.m)
        v, v_next, dev2, Ke = self._forms.evaluate(x, u_pi) if x is not None and u_pi is not None else _BAD
        if not (math.isfinite(v) and math.isfinite(v_next) and math.isfinite(dev2)):  # rare: find out which
            if x is None or not np.isfinite(x).all():
                return self._finish(t0, self._safe_state_command, _FALLBACK, Reason.BAD_STATE)
            return self._fallback(t0, x, Reason.BAD_COMMAND)
        c = d.level.c
        h, raw_next = c - v, c - v_next
        if h < 0.0:
            return self._fallback(t0, x, Reason.OUTSIDE_SET, u_pi, raw_next, h)
        if dev2 > self._threshold2:
            return self._fallback(t0, x, Reason.DEVIATION, u_pi, raw_next, h)
        if self._latched:
            self._acceptable_streak += 1
            if self._acceptable_streak <= self._hysteresis:
                return self._fallback(t0, x, Reason.HYSTERESIS, u_pi, raw_next, h)
            self._latched = False
        u_lqr = d.u_goal - Ke  # inside S the LQR command is unsaturated, by construction of the level
        lo, hi = self._box()
        if raw_next >= self._decay * h + self._band and _inside(u_pi.tolist(), lo, hi):
            return self._finish(t0, u_pi, _PASS, _OK, h, raw_next, raw_next, u_pi, u_lqr)
        cond = self._barrier.condition(x - d.x_goal, h)
        du_lo, du_hi = np.array(lo) - d.u_goal, np.array(hi) - d.u_goal
        du, status, iters = self._project(cond, u_pi - d.u_goal, u_lqr - d.u_goal, du_lo, du_hi)
        if du is None:
            return self._fallback(t0, x, Reason.SOLVER_FAILURE, u_pi, raw_next, h, status, iters)
        nxt = self._decay * h + self._band - cond.q(du)
        return self._finish(
            t0, du + d.u_goal, Mode.PROJECT, Reason.PROJECTED, h, nxt, raw_next, u_pi, u_lqr, status, iters
        )

    def fallback(self, state, reason: Reason) -> Decision:
        """The saturated LQR decision at ``state`` for an external ``reason`` (e.g. a stale command)."""
        t0 = time.perf_counter_ns()
        x = _vector(state, self.design.n)
        if x is None or not np.isfinite(x).all():
            return self._finish(t0, self._safe_state_command, _FALLBACK, Reason.BAD_STATE)
        return self._fallback(t0, x, reason)

    # ------------------------------------------------------------------------------------------
    def _box(self) -> tuple[list[float], list[float]]:
        """Input bounds this step (absolute units): the limits, tightened by the rate limit."""
        if self._rate is None or self._last_command is None:
            return self._bounds
        d = self.design
        lo = np.maximum(d.u_min, self._last_command - self._rate)
        hi = np.minimum(d.u_max, self._last_command + self._rate)
        return lo.tolist(), hi.tolist()

    def _project(self, cond, du_pi, du_lqr, lo, hi):
        """SQP on the exact condition, made exact by the closed-form blend (module docstring).

        Each QP minimizes the Lagrangian's quadratic model ``H = W + 2λG`` subject to the box and
        the condition linearized at the current point; λ is the previous QP's row multiplier,
        capped so that ``cond(H) ≤ 1e4`` (ADMM stalls beyond; the cap only slows convergence).
        From a boundary point this converges to the KKT point, quadratically while the cap is
        inactive; for one input the first QP is already exact. If the first QP is not solved the
        step falls back; a later one that is not solved only ends the refinement, since the point
        kept is checked against the exact condition like any other. Returns
        ``(du or None, status of the last solved QP, iterations)``.
        """
        W = self.design.W
        Wu = W.dot(du_pi)
        point = cond.blend(du_lqr, np.minimum(np.maximum(du_pi, lo), hi))
        a, b, grad_norm = cond.tangent(point)
        # first multiplier: least-squares stationarity W(p − ũ_π) + λ∇q = 0 at the start point (∇q = a|∇q|)
        lam = -float(a.dot(W.dot(point - du_pi))) / grad_norm if grad_norm > 0.0 else 0.0
        lam = min(max(lam, 0.0), self._lam_cap)
        status, iters = "unsolved", 0
        for k in range(self._refinements):
            H = W + (2.0 * lam) * cond.G
            res = self._qp.solve(H, -Wu - (2.0 * lam) * cond.G.dot(point), lo, hi, a, b)
            iters += res.iterations
            if res.du is None:
                if k == 0:
                    return None, res.status, iters
                break  # a refinement failed: keep the last point (verified below), which is safe
            status = res.status
            step = np.minimum(np.maximum(res.du, lo), hi) - point
            point = point + step
            lam = max(res.row_dual, 0.0) / grad_norm if grad_norm > 0.0 else 0.0  # the row is a/|∇q|
            lam = min(lam, self._lam_cap)
            if float(step.dot(W.dot(step))) <= _STEP_TOL**2 * (1.0 + float(point.dot(W.dot(point)))):
                break  # converged to the QP's own accuracy
            a, b, grad_norm = cond.tangent(point)
        if cond.q(point) > 0.0:
            point = cond.blend(du_lqr, point)
        return point, status, iters

    def _fallback(self, t0, x, reason, u_pi=None, raw_next=_NAN, h=None, status="not_run", iters=0):
        """The saturated LQR command at the (finite) state ``x``, whose barrier value ``h`` may be known."""
        d = self.design
        u_lqr = d.lqr(x)
        h = d.barrier(x) if h is None else h
        nxt = d.barrier(d.step(x, u_lqr))
        return self._finish(t0, u_lqr, _FALLBACK, reason, h, nxt, raw_next, u_pi, u_lqr, status, iters)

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
        if mode is _FALLBACK and reason is not Reason.HYSTERESIS:
            self._latched, self._acceptable_streak = True, 0
        self._mode_counts[mode] += 1
        self._reason_counts[reason] += 1
        if u_pi is None:
            correction = _NAN
        elif mode is _PASS:
            correction = 0.0
        else:
            r = u - u_pi
            correction = math.sqrt(float(r.dot(r)))
        return Decision(  # positional: keyword construction costs microseconds here
            u,
            mode,
            reason,
            h,
            nxt,
            raw_next,
            correction,
            u if u_lqr is None else u_lqr,
            status,
            iters,
            (time.perf_counter_ns() - t0) / 1e3,
        )


class _StepForms:
    """The fast path's quadratic forms, stacked so that two products give them all.

    With ``z = [x̃; ũ_π]`` (length N = n + m) and ``M = [H; P̄; D; K̄]``: ``V(x̃⁺) = zᵀHz`` with
    ``H = [A_d B_d]ᵀP[A_d B_d]``, ``V(x̃) = zᵀP̄z`` (P padded with zeros), the squared deviation from
    the unsaturated LQR command ``‖ũ_π + Kx̃‖²_W = zᵀDz``, and ``Kx̃ = K̄z``. Inside S the LQR
    command is unsaturated by construction of the level, so there this is the deviation from the
    applied LQR command. A non-finite entry anywhere makes ``V(x̃)`` non-finite.
    """

    def __init__(self, d: Design):
        n, m = d.n, d.m
        N = n + m
        AB = np.hstack([d.A_d, d.B_d])
        KI = np.hstack([d.K, np.eye(m)])
        P_pad = np.zeros((N, N))
        P_pad[:n, :n] = d.P
        self._n, self._N = n, N
        self._M = np.vstack([AB.T @ d.P @ AB, P_pad, KI.T @ d.W @ KI, np.hstack([d.K, np.zeros((m, m))])])
        self._z = np.empty(N)
        self._z_goal = np.concatenate([d.x_goal, d.u_goal])

    def evaluate(self, x: np.ndarray, u_pi: np.ndarray) -> tuple[float, float, float, np.ndarray]:
        """``(V(x̃), V(x̃⁺) under u_π, ‖u_π − u_lqr‖²_W, Kx̃)``."""
        n, N, z = self._n, self._N, self._z
        z[:n] = x
        z[n:] = u_pi
        z -= self._z_goal
        y = self._M.dot(z)
        v_next, v, dev2 = y[: 3 * N].reshape(3, N).dot(z).tolist()
        return v, v_next, dev2, y[3 * N :]


def _inside(v: list[float], lo: list[float], hi: list[float]) -> bool:
    """``lo ≤ v ≤ hi`` element-wise (Python floats: faster than numpy for a handful of inputs)."""
    return all(a <= b <= c for a, b, c in zip(lo, v, hi, strict=True))


def _vector(v, size: int) -> np.ndarray | None:
    """``v`` copied as a float vector of ``size`` entries (``(1, size)`` batches too), or None."""
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.ndim != 1:
        a = a.reshape(-1)
    return a if a.shape[0] == size else None
