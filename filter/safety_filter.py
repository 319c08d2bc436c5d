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
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from .barrier import Barrier
from .config import FilterConfig, load_config
from .design import Design, design
from .kernels import project, step_forms, warm_up
from .qp import SOLVED, Projection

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
_PASS, _PROJECT, _FALLBACK = Mode.PASS, Mode.PROJECT, Mode.FALLBACK  # enum attribute access is slow
_OK, _PROJECTED = Reason.OK, Reason.PROJECTED
_MAX_CONDITION = 1e4  # ADMM stalls on worse-conditioned Hessians (measured on the arm: 5.6e4 → max_iter)


class SafetyFilter:
    """The LQR-barrier safety filter of one plant (not thread-safe: one per control loop)."""

    def __init__(self, config: FilterConfig, *, solver_settings: dict | None = None):
        """Design the filter of ``config``; ``solver_settings`` override OSQP's (see :mod:`filter.qp`)."""
        warm_up()  # compile or load the kernels now, not at the first control step
        self.config = config
        self.design: Design = design(config)
        d = self.design
        self._barrier = Barrier(d.P, d.A_d, d.B_d, d.level.c, config.barrier.gamma, config.barrier.robustness)
        self._G = self._barrier.G
        self._qp = Projection(d.W, self._G, **(solver_settings or {}))
        # writable copies of what the kernels take: they are compiled (warm_up) for writable arrays
        self._limits, self._W, self._u_goal = (d.u_min.copy(), d.u_max.copy()), d.W.copy(), d.u_goal.copy()
        self._deviation_limits = (d.u_min - d.u_goal, d.u_max - d.u_goal)
        self._qp.box(*self._deviation_limits)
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
        self._lam_cap = float(max(_MAX_CONDITION * w[0] - w[-1], 0.0) / (2.0 * g_max))
        self._E = _diagonalization(d.W, self._G)
        self._M = _stacked_forms(d)
        self._z_goal = np.concatenate([d.x_goal, d.u_goal])
        self._y = np.empty(self._M.shape[0])  # step buffers: M z, and the SQP's (below)
        self._work = np.zeros((6, d.m + 1))  # the projection's buffers (filter.kernels.project)
        self._work[4] = 1.0  # the QP's placeholder row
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
        self._mode_counts = dict.fromkeys(Mode, 0)  # every key present: a plain increment per decision
        self._reason_counts = dict.fromkeys(Reason, 0)

    @property
    def counters(self) -> dict[str, dict[str, int]]:
        """Decisions since the last reset, per mode and per reason."""
        return {
            "mode": {m.value: n for m, n in self._mode_counts.items() if n},
            "reason": {r.value: n for r, n in self._reason_counts.items() if n},
        }

    # ------------------------------------------------------------------------------------------
    def filter(self, state, command) -> Decision:
        """Decide the command to apply at ``state`` for the policy's ``command`` (absolute units)."""
        t0 = time.perf_counter_ns()
        d = self.design
        x, u_pi = _vector(state, d.n), _vector(command, d.m)
        lo, hi = self._box()
        if x is None or u_pi is None:
            v = v_next = dev2 = _NAN
        else:
            forms = step_forms(self._M, self._z_goal, x, u_pi, lo, hi, self._y)
            v_next, v, dev2, v_lqr, v_free, inside, u_lqr = forms
        if not (math.isfinite(v) and math.isfinite(v_next) and math.isfinite(dev2)):  # rare: find out which
            if x is None or not np.isfinite(x).all():
                return self._finish(t0, self._safe_state_command, _FALLBACK, Reason.BAD_STATE)
            return self._fallback(t0, x, Reason.BAD_COMMAND)
        c = d.level.c
        h, raw_next = c - v, c - v_next
        if h < 0.0:
            return self._fallback(t0, x, Reason.OUTSIDE_SET, u_pi, raw_next, h)
        # inside S the LQR command u_lqr is unsaturated, by construction of the level: it is the fallback
        lqr_next = c - v_lqr
        if dev2 > self._threshold2:
            return self._finish(t0, u_lqr, _FALLBACK, Reason.DEVIATION, h, lqr_next, raw_next, u_pi, u_lqr)
        if self._latched:
            self._acceptable_streak += 1
            if self._acceptable_streak <= self._hysteresis:
                return self._finish(
                    t0, u_lqr, _FALLBACK, Reason.HYSTERESIS, h, lqr_next, raw_next, u_pi, u_lqr
                )
            self._latched = False
        bound = self._decay * h + self._band  # the condition: h(x⁺) ≥ bound
        if inside and raw_next >= bound:
            return self._finish(t0, u_pi, _PASS, _OK, h, raw_next, raw_next, u_pi, u_lqr, correction=0.0)
        du_lo, du_hi = self._deviation_box(lo, hi)
        rho = c - bound  # q(ũ) = V(x̃⁺) − ρ
        u, q, dist, status, iters = self._project(u_pi - d.u_goal, rho, v_lqr, v_free, du_lo, du_hi)
        if u is None:
            return self._finish(
                t0, u_lqr, _FALLBACK, Reason.SOLVER_FAILURE, h, lqr_next, raw_next, u_pi, u_lqr, status, iters
            )
        return self._finish(
            t0, u, _PROJECT, _PROJECTED, h, bound - q, raw_next, u_pi, u_lqr, status, iters, dist
        )

    def fallback(self, state, reason: Reason) -> Decision:
        """The saturated LQR decision at ``state`` for an external ``reason`` (e.g. a stale command)."""
        t0 = time.perf_counter_ns()
        x = _vector(state, self.design.n)
        if x is None or not np.isfinite(x).all():
            return self._finish(t0, self._safe_state_command, _FALLBACK, Reason.BAD_STATE)
        lo, hi = self._limits
        _, v, _, v_lqr, _, _, u_lqr = step_forms(self._M, self._z_goal, x, self._u_goal, lo, hi, self._y)
        c = self.design.level.c
        if v > c:  # outside S the LQR command may saturate
            return self._fallback(t0, x, reason, h=c - v)
        return self._finish(t0, u_lqr, _FALLBACK, reason, c - v, c - v_lqr, _NAN, None, u_lqr)

    # ------------------------------------------------------------------------------------------
    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        """Input bounds this step (absolute units): the limits, tightened by the rate limit."""
        if self._rate is None or self._last_command is None:
            return self._limits
        d, u = self.design, self._last_command
        return np.maximum(d.u_min, u - self._rate), np.minimum(d.u_max, u + self._rate)

    def _deviation_box(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The box of this step in deviation coordinates, also set in the QP (once, without a rate limit)."""
        if self._rate is None:
            return self._deviation_limits
        du_lo, du_hi = lo - self.design.u_goal, hi - self.design.u_goal
        self._qp.box(du_lo, du_hi)
        return du_lo, du_hi

    def _project(self, du_pi, rho: float, v_lqr: float, v_free: float, lo, hi):
        """SQP on the exact condition, made exact by the closed-form blend (module docstring).

        ``q(ũ) = V(x̃⁺) − ρ``; ``v_lqr``, ``v_free`` are ``V(x̃⁺)`` under the LQR command and
        under ``ũ = 0``. The start point is the blend from the LQR command toward the command's
        projection onto the condition's ellipsoid, clipped into the box (exact when the box is
        inactive there: :func:`filter.kernels.sqp_start`). Each QP minimizes the Lagrangian's
        quadratic model ``W + 2λG`` subject to the box and the condition linearized at the
        current point; λ is the previous QP's row multiplier (first: least-squares stationarity
        at the start), capped so that ``cond(W + 2λG) ≤ 1e4`` (ADMM stalls beyond; the cap only
        slows convergence). From a
        boundary point this converges to the KKT point, quadratically while the cap is inactive;
        for one input the first QP is already exact. One compiled call
        (:func:`filter.kernels.project`); returns ``(command or None, q(ũ), ‖ũ − ũ_π‖₂, status of
        the last solved QP, iterations)``.
        """
        qp = self._qp
        code, iters, u, q, dist = project(
            qp.data, self._G, self._W, self._E, self._y, du_pi, v_lqr - rho, v_free - rho, lo, hi,
            self._lam_cap, self._refinements, self._work, self._u_goal,
        )  # fmt: skip
        if code != SOLVED:
            return None, q, dist, qp.status(code), iters
        return u, q, dist, "solved", iters

    def _fallback(self, t0, x, reason, u_pi=None, raw_next=_NAN, h=None):
        """The saturated LQR command at the (finite) state ``x``, whose barrier value ``h`` may be known
        (inside S, :meth:`filter` has the unsaturated one at hand and does not come here)."""
        d = self.design
        u_lqr = d.lqr(x)
        h = d.barrier(x) if h is None else h
        nxt = d.barrier(d.step(x, u_lqr))
        return self._finish(t0, u_lqr, _FALLBACK, reason, h, nxt, raw_next, u_pi, u_lqr)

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
        correction: float | None = None,
    ) -> Decision:
        self._last_command = u
        if mode is _FALLBACK and reason is not Reason.HYSTERESIS:
            self._latched, self._acceptable_streak = True, 0
        self._mode_counts[mode] += 1
        self._reason_counts[reason] += 1
        if correction is None:
            correction = _NAN if u_pi is None else float(np.linalg.norm(u - u_pi))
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


def _diagonalization(W: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``T``, ``T⁻¹`` and ``σ`` stacked ((2m + 1) × m), with ``TᵀWT = I`` and ``TᵀGT = diag(σ)``:
    ``W = LLᵀ``, ``L⁻¹GL⁻ᵀ = VΣVᵀ``, ``T = L⁻ᵀV`` (:func:`filter.kernels.ellipsoid_projection`)."""
    L = np.linalg.cholesky(W)
    L_inv = np.linalg.inv(L)
    sigma, V = np.linalg.eigh(L_inv @ G @ L_inv.T)
    return np.vstack([L_inv.T @ V, V.T @ L.T, np.maximum(sigma, 0.0)])


def _stacked_forms(d: Design) -> np.ndarray:
    """The fast path's forms, stacked so that one product and five dots give them all.

    With ``z = [x̃; ũ_π]`` (length N = n + m), five N×N quadratic forms: ``V(x̃⁺)`` under ``ũ_π``,
    ``V(x̃)``, the squared deviation from the unsaturated LQR command ``‖ũ_π + Kx̃‖²_W``, ``V(x̃⁺)``
    under the LQR law and ``V(A_d x̃)`` (the free response); then three m-row linear forms
    ``Kx̃``, ``g = B_dᵀPA_d x̃`` and ``Gũ_lqr + g = B_dᵀP(A_d − B_dK)x̃`` (half the condition's
    gradient at the LQR command). Inside S the LQR command is unsaturated by construction of
    the level, so there the deviation is from the applied LQR command. A non-finite entry
    anywhere makes ``V(x̃)`` non-finite.
    """
    n, m = d.n, d.m

    def pad(M: np.ndarray) -> np.ndarray:  # rows over x̃ only: zero columns for ũ
        return np.hstack([M, np.zeros((M.shape[0], m))])

    def embed(M: np.ndarray) -> np.ndarray:  # a form in x̃ only, as a form in z
        return np.vstack([pad(M), np.zeros((m, n + m))])

    A_cl = d.A_d - d.B_d @ d.K
    AB, KI, PA = np.hstack([d.A_d, d.B_d]), np.hstack([d.K, np.eye(m)]), d.B_d.T @ d.P
    return np.vstack(
        [
            AB.T @ d.P @ AB,
            embed(d.P),
            KI.T @ d.W @ KI,
            embed(A_cl.T @ d.P @ A_cl),
            embed(d.A_d.T @ d.P @ d.A_d),
            pad(d.K),
            pad(PA @ d.A_d),
            pad(PA @ A_cl),
        ]
    )


def _vector(v, size: int) -> np.ndarray | None:
    """``v`` copied as a float vector of ``size`` entries (``(1, size)`` batches too), or None."""
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.ndim != 1:
        a = a.reshape(-1)
    return a if a.shape[0] == size else None
