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

**Predictive extension** (``barrier.horizon: N > 0``, :mod:`filter.predictive`). Inside S nothing
changes. Outside S (where the one-step filter could only apply saturated LQR) the predictive engine
decides: the policy's command with the backup plan's tail verified on the model → pass (bit for
bit); else the exact line search toward it → project (``projected``; ``backup_plan`` when no move
toward u_π verifies and the backup's next input is applied); deviation, hysteresis, a malformed
command or an external reason → the backup plan's next input (mode fallback, that reason); no
verified plan at all → ``recovery``. ``Decision.certified`` says whether the applied command carries a
verified certificate (the one-step condition inside S, a verified plan outside). The rate limit is
enforced by the one-step filter only. With N = 0 the filter is the one-step filter, bit for bit.

**Predictive inside S** (``barrier.predictive_inside: true``). The one-step condition keeps the state
at ``V ≤ (1 − δ/γ) c``: a policy that must travel beyond S (the arm's push) is projected at every step
there. With this option the predictive engine decides inside S too: a command passes when it verifies
followed by the backup's tail or by saturated LQR (a plan back into S within the horizon), and
everything else is as outside S.

**Rigid-body arm** (``model: {kind: rigid_body}``, :mod:`filter.dynamics`). The commands are torques
(N·m) and the design is made in acceleration coordinates (:attr:`filter.design.Design.acceleration`).
Each decision evaluates the arm's dynamics at the measured state: the deviation test is exact in torque,
``‖τ_π − τ_lqr‖_W > threshold`` with ``τ_lqr = M(q) a_lqr + n(q, q̇)`` (W the config's ``weight``,
(N·m)⁻²; a deviation is then the decision's external reason); the command's acceleration
``a_π = M(q)⁻¹(τ_π − n(q, q̇))`` is decided on the double integrator (the projection's metric is the torque
metric at the goal, ``M(q*)ᵀ W M(q*)``); and the decided acceleration is applied as the torque
``M(q) a + n(q, q̇)`` — the policy's own torque, bit for bit, on a pass. Every torque is checked against
the torque limits (the acceleration box is sampled, :mod:`filter.dynamics`): one beyond them is replaced
by the LQR torque clipped into them, a fallback with reason ``torque_limit`` and no certificate.
With ``model.observer`` the external torque ``τ̂`` estimated from the last period's motion
(:class:`filter.dynamics.TorqueObserver`) enters both ways: the command's acceleration is
``M(q)⁻¹(τ_π + τ̂ − n)``, what it will actually do, and a decided acceleration is applied as
``M(q) a + n − τ̂`` (the LQR torque too); a pass is still the policy's torque, bit for bit.

**Actuation delay** (``model.delay_steps: d > 0``, :mod:`filter.design`). The design's state is
``z = [x; u_{k−d}; …; u_{k−1}]``: the measured plant state and the d commands in flight, which the
filter knows because it applied them. It keeps them in a ring (reset to u*), builds z from the
measured x and the ring for every decision, and pushes the applied command after every decision,
whatever its mode. Callers pass the plant's own ``n_plant`` states, as without delay.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from .barrier import Barrier
from .config import FilterConfig, load_config
from .decision import (
    MODE_CODES,
    MODES,
    NOT_RUN,
    R_BARRIER,
    R_CORRECTION,
    R_MODE,
    R_RAW_NEXT,
    R_REASON,
    REASON_CODES,
    REASONS,
    RECORD_SIZE,
    Decision,
    Mode,
    Reason,
)
from .design import Design
from .dynamics import TorqueObserver
from .kernels import MALFORMED, decide, pack, record_decision, warm_up
from .layout import (
    M_HAS_PREVIOUS,
    M_PREVIOUS,
    P_BAND,
    P_DECAY,
    P_HYSTERESIS,
    P_LAMBDA_CAP,
    P_LEVEL,
    P_REFINEMENTS,
    P_SIZE,
    P_THRESHOLD2,
    W_ROW,
    W_ROWS,
)
from .osqp_api import SOLVED
from .predictive import PredictiveFilter
from .qp import Projection

__all__ = ["SafetyFilter"]


_NAN = float("nan")
_FALLBACK = MODE_CODES[Mode.FALLBACK]
_BAD_STATE, _BAD_COMMAND, _OUTSIDE_SET, _TORQUE_LIMIT = (
    REASON_CODES[r] for r in (Reason.BAD_STATE, Reason.BAD_COMMAND, Reason.OUTSIDE_SET, Reason.TORQUE_LIMIT)
)
_PASS_CODE, _PROJECT_CODE = MODE_CODES[Mode.PASS], MODE_CODES[Mode.PROJECT]
_OK, _PROJECTED, _DEVIATION, _HYSTERESIS, _BACKUP_PLAN, _RECOVERY = (
    REASON_CODES[r]
    for r in (
        Reason.OK, Reason.PROJECTED, Reason.DEVIATION, Reason.HYSTERESIS, Reason.BACKUP_PLAN, Reason.RECOVERY
    )
)  # fmt: skip
_MAX_CONDITION = 1e4  # ADMM stalls on worse-conditioned Hessians (measured on the arm: 5.6e4 → max_iter)


class SafetyFilter:
    """The LQR-barrier safety filter of one plant (not thread-safe: one per control loop)."""

    def __init__(self, config: FilterConfig, *, solver_settings: dict | None = None):
        """Design the filter of ``config``; ``solver_settings`` override OSQP's (see :mod:`filter.qp`)."""
        warm_up()  # compile or load the kernels now, not at the first control step
        self.config = config
        self.design: Design = Design.from_config(config)
        """The plant's design (its inputs are the plant's: torques for a rigid-body arm)."""
        d = self._design = self.design.acceleration or self.design  # what the kernels and the engine run on
        self._arm = self.design.dynamics
        gain = getattr(config.model, "observer", None)
        self._observer = None if gain is None else TorqueObserver(self._arm, config.dt, gain)
        self._no_torque = np.zeros(d.m)  # τ̂ without an observer
        self._sent: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # the arm's last (q, q̇, τ̂)
        self._n, self._m = d.n_plant, d.m
        self._delayed = np.tile(d.u_goal, d.delay_steps)  # the commands in flight, oldest first
        self._z = np.empty(d.n)  # the design's state [x; delayed commands] (delay_steps > 0)
        self._barrier = Barrier(d.P, d.A_d, d.B_d, d.level.c, config.barrier.gamma, config.barrier.robustness)
        self._G = self._barrier.G
        self._solver_settings = solver_settings or {}
        # writable copies of what the kernels take: they are compiled (warm_up) for writable arrays
        self._W, self._u_goal = d.W.copy(), d.u_goal.copy()
        self._limits = np.vstack([d.u_min, d.u_max])
        self._safe_state_command = np.clip(self.design.u_goal, self.design.u_min, self.design.u_max)
        self._limits_plant = (self.design.u_min.copy(), self.design.u_max.copy())
        rl = config.barrier.rate_limit
        self._rate = np.zeros(0) if rl is None else np.array(rl, dtype=float)
        # Cap of the multiplier λ in the SQP Hessian W + 2λG, so that cond(H) ≤ _MAX_CONDITION.
        w = np.linalg.eigvalsh(d.W)
        g_max = float(np.linalg.eigvalsh(self._barrier.G).max())
        lam_cap = float(max(_MAX_CONDITION * w[0] - w[-1], 0.0) / (2.0 * g_max))
        self._params = np.empty(P_SIZE)
        self._params[P_LEVEL] = d.level.c
        # a rigid-body arm's deviation is tested in torque before the decision (module docstring)
        self._params[P_THRESHOLD2] = math.inf if self._arm is not None else config.fallback.threshold**2
        self._threshold2 = config.fallback.threshold**2
        self._W_plant = self.design.W.copy()
        self._params[P_DECAY] = 1.0 - config.barrier.gamma  # h(x⁺) ≥ (1 − γ) h(x) + band
        self._params[P_BAND] = self._barrier.band
        self._params[P_LAMBDA_CAP] = lam_cap
        self._params[P_HYSTERESIS] = config.fallback.hysteresis
        self._params[P_REFINEMENTS] = config.barrier.refinements
        self._E = _diagonalization(d.W, self._G)
        self._M = _stacked_forms(d)
        self._z_goal = np.concatenate([d.x_goal, d.u_goal])
        self._y = np.empty(self._M.shape[0])  # step buffers: M z, and the projection's (below)
        self._work = np.empty((W_ROWS, d.m + 1))  # filter.projection.project (set by _new_projection)
        self._memory = np.zeros(M_PREVIOUS + d.m)  # filter.kernels.decide: hysteresis, previous command
        self._counts = np.zeros(len(MODES) + len(REASONS), dtype=np.int64)
        record = np.full(RECORD_SIZE + 2 * d.m, np.nan)
        # the kernels' float arrays live in one block (filter.kernels.pack): each attribute is a view of it
        self._block, self._layout, views = pack((
            self._M, self._z_goal, self._G, self._W, self._E, self._limits, self._rate, self._params,
            self._memory, self._y, self._work, record,
        ))  # fmt: skip
        self._M, self._z_goal, self._G, self._W, self._E, self._limits, self._rate, self._params = views[:8]
        self._memory, self._y, self._work, self.record = views[8:]
        """The last decision (:mod:`filter.decision`); overwritten by the next one."""
        b = config.barrier
        self.horizon = b.horizon
        self.predictive = (
            PredictiveFilter(
                d,
                b.horizon,
                b.hold,
                b.tightening,
                lqr_tail=b.predictive_inside,
                qp_every_period=b.qp_every_period,
            )
            if b.horizon > 0
            else None
        )
        """The predictive engine outside S (:mod:`filter.predictive`), or None (``horizon: 0``)."""
        self._inside = self.predictive is not None and b.predictive_inside
        self._new_projection()
        self.certified = False
        """Whether the last decision's command carries a verified certificate."""
        self.plan_margin = _NAN

    @classmethod
    def from_config(cls, path: str | Path) -> SafetyFilter:
        """Load ``path`` (YAML) and design the filter; raises ``ConfigError`` / ``ValueError``."""
        return cls(load_config(path))

    def reset(self) -> None:
        """Forget the episode: hysteresis, previous command, counters, the commands in flight, the
        observer's estimate and the solvers' state (the projection's solver is set up afresh; its
        adaptive rho and warm start would otherwise carry over), so that the filter decides bit for bit
        as a new one."""
        self._memory[:] = 0.0
        self._counts[:] = 0
        self._qp.close()
        self._new_projection()
        self._delayed[:] = np.tile(self._design.u_goal, self._design.delay_steps)
        if self.predictive is not None:
            self.predictive.reset()
        if self._observer is not None:
            self._observer.reset()
        self._sent = None

    @property
    def counters(self) -> dict[str, dict[str, int]]:
        """Decisions since the last reset, per mode and per reason."""
        counts = self._counts.tolist()
        modes, reasons = counts[: len(MODES)], counts[len(MODES) :]
        return {
            "mode": {m.value: k for m, k in zip(MODES, modes, strict=True) if k},
            "reason": {r.value: k for r, k in zip(REASONS, reasons, strict=True) if k},
        }

    # ------------------------------------------------------------------------------------------
    def filter(self, state, command) -> Decision:
        """Decide the command to apply at ``state`` for the policy's ``command`` (absolute units)."""
        t0 = time.perf_counter_ns()
        x, u_pi = _vector(state, self._n), _vector(command, self._m)
        if x is None or (u_pi is None and self.predictive is None and self._arm is None):
            self._undecided(MALFORMED, x, u_pi, None)
            self._push_applied()
        else:
            self.decide(x, u_pi)
        return self.decision((time.perf_counter_ns() - t0) / 1e3)

    def fallback(self, state, reason: Reason) -> Decision:
        """The saturated LQR decision at ``state`` for an external ``reason`` (e.g. a stale command)."""
        t0 = time.perf_counter_ns()
        x = _vector(state, self._n)
        if x is None:
            self._undecided(MALFORMED, x, None, reason)
            self._push_applied()
        else:
            self.decide(x, None, reason)
        return self.decision((time.perf_counter_ns() - t0) / 1e3)

    def applied(self, command) -> None:
        """Report that the plant was sent ``command`` (absolute units, e.g. N·m) for the last decision
        instead of the filter's: a run that only evaluates the filter on the side (the benchmark's
        filter-off arm), an operator's override. What the next decision builds on takes it — the rate
        limit's previous command, the newest command in flight of an actuation delay, and the torque the
        external-torque observer takes as applied (else it would read the difference as an external
        torque); :attr:`record` keeps the filter's own decision. Raises ValueError for a command that is
        not ``m`` finite numbers, or before any decision."""
        u = _vector(command, self._m)
        if u is None or not bool(np.isfinite(u).all()):
            raise ValueError(f"applied takes {self._m} finite inputs, got {command!r}")
        if self._memory[M_HAS_PREVIOUS] == 0.0:
            raise ValueError("applied reports the command of the last decision: no decision yet")
        m, previous = self._m, self._memory[M_PREVIOUS : M_PREVIOUS + self._m]
        if self._arm is None:
            previous[:] = u
            if self._delayed.size:
                self._delayed[-m:] = u
        elif self._sent is not None:  # the arm decides in acceleration: the torque's, with τ̂ as decided
            q, v, w = self._sent
            previous[:] = self._arm.acceleration(q, v, u + w)
            if self._observer is not None:
                self._observer.issue(q, v, u)

    def decide(self, x: np.ndarray, u_pi: np.ndarray | None, reason: Reason | None = None) -> np.ndarray:
        """:meth:`filter` (or, with ``reason``, :meth:`fallback`; ``u_pi`` is then ignored) for writable,
        C-contiguous float64 vectors of the right sizes (e.g. decoded from the wire), without building a
        :class:`Decision`: returns :attr:`record`. Other sizes raise ValueError (the kernel does not
        check bounds). ``x`` is the plant's state; with an actuation delay the commands in flight are
        appended here (module docstring)."""
        if x.shape != (self._n,) or (u_pi is not None and u_pi.shape != (self._m,)):
            raise ValueError(f"decide takes vectors of {self._n} states and {self._m} inputs")
        if self._arm is not None:
            self._decide_arm(x, u_pi, reason)
        else:
            self._decide_design(x, u_pi, reason)
        self._push_applied()
        return self.record

    def _decide_design(self, x: np.ndarray, u_pi: np.ndarray | None, reason: Reason | None) -> None:
        """:meth:`decide` on the design's own inputs (module docstring), into :attr:`record`."""
        if self._delayed.size:
            self._z[: self._n], self._z[self._n :] = x, self._delayed
            x = self._z
        if self._inside and math.isfinite(self._value(x)):
            self._predictive(x, u_pi, reason)
            return
        if reason is not None:
            why = self._decide(x, self._u_goal, reason.code)
        else:
            why = MALFORMED if u_pi is None else self._decide(x, u_pi, -1)
        self._settle(why, x, u_pi, reason)

    def complete(self, why: int, x: np.ndarray, u_pi: np.ndarray | None, reason: Reason | None) -> None:
        """Finish a decision whose :func:`filter.kernels.decide` call (with :attr:`kernel_arguments`, the
        state ``x``, the command ``u_pi`` and ``reason``'s code, or −1) returned ``why``: what
        :meth:`decide` does after the kernel (the predictive engine outside S, the fallbacks)."""
        self._settle(why, x, u_pi, reason)
        self._push_applied()

    def _settle(self, why: int, x: np.ndarray, u_pi: np.ndarray | None, reason: Reason | None) -> None:
        """:meth:`_decide_design` after the kernel returned ``why``."""
        if why >= 0:  # decided inside S by the kernel: the one-step condition (or LQR there) holds
            self.certified, self.plan_margin = True, _NAN
        elif self.predictive is not None and self._design.level.c < self._value(x) < math.inf:
            self._predictive(x, u_pi, reason)
        else:
            self._undecided(why, x, u_pi, reason)
            self.certified, self.plan_margin = bool(self.record[R_BARRIER] >= 0.0), _NAN

    def _decide_arm(self, x: np.ndarray, tau_pi: np.ndarray | None, reason: Reason | None) -> None:
        """:meth:`decide` for a rigid-body arm (module docstring): the torque deviation test, the decision
        on the command's acceleration, and its torque, checked against the torque limits."""
        arm, d, m, r, observer = self._arm, self._design, self._m, self.record, self._observer
        q, v = x[:m], x[m:]
        finite = bool(np.isfinite(x).all())
        w = observer.update(q, v) if observer is not None and finite else self._no_torque  # τ̂, N·m
        p = self.predictive
        if p is not None:  # should τ̂ be gone this period: x̃_1 moves by −B_d M(q)⁻¹ τ̂
            guard = observer is not None and finite and bool(w.any())
            p.release(
                -p.B @ (arm.acceleration(q, v, w) - arm.acceleration(q, v, self._no_torque))
                if guard
                else None
            )
        a_pi = None if reason is not None else tau_pi  # a non-finite one is reported as it is
        if finite and a_pi is not None and np.isfinite(tau_pi).all():
            dev = tau_pi - (arm.torque(q, v, d.lqr(x)) - w)
            if float(dev @ self._W_plant @ dev) > self._threshold2:
                reason, a_pi = Reason.DEVIATION, None
            else:
                a_pi = arm.acceleration(q, v, tau_pi + w)
        self._decide_design(x, a_pi, reason)
        if not finite or r[R_REASON] == _BAD_STATE:
            if observer is not None:
                observer.reset()  # its next residual would span the bad state
            self._sent = None
            return  # the bad-state command is already the plant's (u* clipped)
        self._sent = q.copy(), v.copy(), w.copy()
        command, lqr = r[RECORD_SIZE : RECORD_SIZE + m], r[RECORD_SIZE + m : RECORD_SIZE + 2 * m]
        tau_lqr = arm.torque(q, v, lqr) - w
        tau = tau_pi.copy() if r[R_MODE] == _PASS_CODE else arm.torque(q, v, command) - w
        lo, hi = self._limits_plant
        if not bool(np.all((tau >= lo) & (tau <= hi))):
            counts = self._counts
            counts[int(r[R_MODE])] -= 1
            counts[len(MODES) + int(r[R_REASON])] -= 1
            tau_lqr = np.minimum(np.maximum(tau_lqr, lo), hi)
            self._record(_TORQUE_LIMIT, tau_lqr, r[R_BARRIER], _NAN, r[R_RAW_NEXT])
            self.certified, self.plan_margin = False, _NAN
            tau = tau_lqr
        command[:], lqr[:] = tau, tau_lqr
        if observer is not None:
            observer.issue(q, v, tau)
        r[R_CORRECTION] = (
            float(np.linalg.norm(tau - tau_pi)) if tau_pi is not None and np.isfinite(tau_pi).all() else _NAN
        )

    def _push_applied(self) -> None:
        """Shift the applied command (the record's) into the ring of commands in flight (delay > 0)."""
        q, m = self._delayed, self._m
        if q.size:
            q[:-m] = q[m:]
            q[-m:] = self.record[RECORD_SIZE : RECORD_SIZE + m]

    def barrier(self, state) -> float:
        """``h`` of the plant ``state`` (its own n states, absolute units) with the commands this filter
        has applied and that are still in flight (actuation delay; none without it), in units of ``V``."""
        x = np.asarray(state, dtype=float)
        return self._design.barrier(np.concatenate([x, self._delayed]) if self._delayed.size else x)

    def decision(self, solve_time_us: float = _NAN) -> Decision:
        """:attr:`record` as a :class:`Decision` (``solve_time_us``: the decision's wall time, µs)."""
        r, m = self.record, self._m
        mode, reason, code, iters, h, nxt, raw_next, correction = r[:RECORD_SIZE].tolist()
        return Decision(  # positional: keyword construction costs microseconds here
            r[RECORD_SIZE : RECORD_SIZE + m].copy(),
            MODES[int(mode)],
            REASONS[int(reason)],
            h,
            nxt,
            raw_next,
            correction,
            r[RECORD_SIZE + m :].copy(),
            self.status(int(code)),
            int(iters),
            solve_time_us,
            self.certified,
            self.horizon,
            self.plan_margin,
        )

    def status(self, code: int) -> str:
        """The solver status of a record's code: ``not_run`` (no QP), ``solved``, or the failure's text."""
        if code == NOT_RUN:
            return "not_run"
        return "solved" if code == SOLVED else self._qp.status(code)

    # ------------------------------------------------------------------------------------------
    def _new_projection(self) -> None:
        """Set the projection's QP solver up afresh (its box: the input limits, in deviation coordinates),
        with its work buffer, and collect the compiled decision's arguments (and
        :attr:`kernel_arguments`: the solver's ``data`` is among them)."""
        d = self._design
        self._qp = Projection(d.W, self._G, **self._solver_settings)
        self._qp.box(d.u_min - d.u_goal, d.u_max - d.u_goal)
        self._work[:] = 0.0
        self._work[W_ROW] = 1.0  # the QP's placeholder row
        self._kernel = (
            self._qp.data, self._M, self._z_goal, self._G, self._W, self._E, self._limits, self._rate,
            self._params, self._memory, self._counts, self._y, self._work,
        )  # fmt: skip
        beyond = self._arm is not None or self._delayed.size or self._inside  # more than the kernel decides
        self.kernel_arguments = None if beyond else (self._qp.data, self._block, self._layout, self._counts)
        """``(qp, block, layout, counts)``: the arguments of :func:`filter.kernels.decide` but ``x, u_pi,
        forced``, packed (the projection solver's data, the kernel block of :func:`filter.kernels.pack`
        with its layout, the counters; :func:`filter.kernels.unpack` gives the rest and ``record``), for
        a caller that runs the kernel inside its own compiled code and then calls :meth:`complete` (the
        sidecar's hot path, where an attribute costs less than a property); None when a decision takes
        more than the kernel (a rigid-body arm, an actuation delay, the predictive engine inside S). The
        arrays are this filter's own: the kernel updates them."""

    def _decide(self, x: np.ndarray, u_pi: np.ndarray, forced: int) -> int:
        """The compiled decision (:func:`filter.kernels.decide`): pass, deviation, hysteresis, the
        projection — an SQP on the exact condition, made exact by the closed-form blend (module
        docstring): it starts at the blend from the LQR command toward the command's projection onto
        the condition's ellipsoid, clipped into the box (exact when the box is inactive there); each QP
        minimizes the Lagrangian's model ``W + 2λG`` subject to the box and the linearized condition, λ
        capped so that ``cond(W + 2λG) ≤ 1e4`` (ADMM stalls beyond; the cap only slows convergence).
        From a boundary point this converges to the KKT point, quadratically while the cap is inactive;
        for one input the first QP is already exact. ``forced``: an external reason's code, or −1."""
        return decide(*self._kernel, x, u_pi, forced, self.record)

    def _predictive(self, x: np.ndarray, u_pi: np.ndarray | None, reason: Reason | None) -> None:
        """A decision outside S by the predictive engine (module docstring)."""
        d, p, mem = self._design, self.predictive, self._memory
        e = x - d.x_goal
        u_lqr = d.lqr(x)
        valid = u_pi is not None and bool(np.isfinite(u_pi).all())
        forced = reason.code if reason is not None else (-1 if valid else _BAD_COMMAND)
        du_pi = u_pi - d.u_goal if valid and reason is None else None
        if du_pi is not None:
            dev = u_pi - u_lqr
            if float(dev @ self._W @ dev) > self._params[1]:
                forced, du_pi = _DEVIATION, None
            elif mem[0] != 0.0:
                mem[1] += 1.0
                if mem[1] <= self._params[5]:
                    forced, du_pi = _HYSTERESIS, None
                else:
                    mem[0] = 0.0
        outcome = p.step(e, du_pi)
        u = d.u_goal + p.u
        if outcome == p.PASS:
            mode, why = _PASS_CODE, _OK
            u = u_pi  # bit for bit (p.u = u_pi − u*; adding u* back could round)
        elif outcome == p.PROJECT:
            mode, why = _PROJECT_CODE, (_BACKUP_PLAN if p.alpha == 0.0 else _PROJECTED)
        elif outcome == p.BACKUP:
            mode, why = _FALLBACK, forced
        else:
            mode, why = _FALLBACK, _RECOVERY
        self.certified = outcome != p.RECOVERY
        self.plan_margin = p.margin
        h = d.barrier(x)
        raw_next = d.barrier(d.step(x, u_pi)) if valid else _NAN
        correction = float(np.linalg.norm(u - u_pi)) if valid else _NAN
        iterations = p.qp_iterations if outcome == p.RECOVERY else 0
        nxt = raw_next if outcome == p.PASS else d.barrier(d.step(x, u))  # a pass applies u_pi itself
        record_decision(
            mem, self._counts, self.record, mode, why, NOT_RUN, iterations,
            u, u_lqr, float(h), float(nxt), float(raw_next), correction,
        )  # fmt: skip

    def _undecided(
        self, why: int, x: np.ndarray | None, u_pi: np.ndarray | None, reason: Reason | None
    ) -> None:
        """What the compiled decision leaves here: a malformed input (``why`` = MALFORMED: the state, else
        the command) or a state outside S (OUTSIDE: h and the raw prediction are in the record), where an
        external ``reason`` gets the saturated LQR command too."""
        if x is None or not np.isfinite(self._value(x)):  # NaN, ±inf, or V(x) overflows
            self._record(_BAD_STATE, self._safe_state_command)
        elif reason is not None:
            self._fallback(x, reason.code)
        elif why == MALFORMED or u_pi is None:
            self._fallback(x, _BAD_COMMAND)
        else:
            r = self.record
            self._fallback(x, _OUTSIDE_SET, u_pi, r[R_RAW_NEXT], r[R_BARRIER])

    def _value(self, x: np.ndarray) -> float:
        """``V(x)``, inf where it overflows (a finite state too far out to regulate is a bad state)."""
        with np.errstate(over="ignore", invalid="ignore"):
            return self._design.value(x)

    def _fallback(self, x, reason: int, u_pi=None, raw_next=_NAN, h=None) -> None:
        """The saturated LQR command at the (finite) state ``x``, whose barrier value ``h`` may be known
        (inside S the compiled decision has the unsaturated one at hand and does not come here)."""
        d = self._design
        u_lqr = d.lqr(x)
        h = d.barrier(x) if h is None else h
        nxt = d.barrier(d.step(x, u_lqr))
        correction = _NAN if u_pi is None else float(np.linalg.norm(u_lqr - u_pi))
        self._record(reason, u_lqr, h, nxt, raw_next, correction)

    def _record(self, reason: int, u, h=_NAN, nxt=_NAN, raw_next=_NAN, correction=_NAN) -> None:
        """Record a fallback decided here (:func:`filter.kernels.record_decision`)."""
        record_decision(
            self._memory, self._counts, self.record, _FALLBACK, reason, NOT_RUN, 0, u, u,
            float(h), float(nxt), float(raw_next), float(correction),
        )  # fmt: skip


def _diagonalization(W: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``T``, ``T⁻¹`` and ``σ`` stacked ((2m + 1) × m), with ``TᵀWT = I`` and ``TᵀGT = diag(σ)``:
    ``W = LLᵀ``, ``L⁻¹GL⁻ᵀ = VΣVᵀ``, ``T = L⁻ᵀV`` (:func:`filter.projection.ellipsoid_projection`)."""
    L = np.linalg.cholesky(W)
    L_inv = np.linalg.inv(L)
    sigma, V = np.linalg.eigh(L_inv @ G @ L_inv.T)
    return np.vstack([L_inv.T @ V, V.T @ L.T, np.maximum(sigma, 0.0)])


def _stacked_forms(d: Design) -> np.ndarray:
    """The fast path's forms, stacked so that one product and five dots give them all (in the order
    of the ``F_*`` names of :mod:`filter.layout`).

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
    """``v`` copied as a float64 vector if it is a one-dimensional array of ``size`` real numbers, else
    None: other shapes (``(1, size)``, ``(size, 1)``, …), booleans, strings and objects are refused, not
    reinterpreted."""
    try:
        a = np.asarray(v)
    except (TypeError, ValueError):
        return None
    if a.dtype.kind not in "iuf" or a.shape != (size,):
        return None
    return np.array(a, dtype=float)
