"""The predictive safety filter: certify the states from which *some* admissible plan stays safe.

References: K. P. Wabersich, M. N. Zeilinger, "Linear model predictive safety certification for
learning-based control", CDC 2018; "A predictive safety filter for learning-based control of
constrained nonlinear dynamical systems", Automatica 129, 2021. Move blocking: R. Cagienard et al.,
"Move blocking strategies in receding horizon control", J. Process Control 17, 2007. Exact ℓ1
penalties: Kerrigan & Maciejowski, "Soft constraints and exact penalty functions in MPC", UKACC 2000.

The compiled operations on plans named below (:func:`verify`, :func:`violation`, :func:`track`, the
line search) are in :mod:`filter.plans`.

**Formulation** (deviation coordinates ``x̃ = x − x*``, ``ũ = u − u*``, discrete model
``x̃_{k+1} = A_d x̃_k + B_d ũ_k`` at the control period). A *plan* is a sequence of ``T`` inputs on
the control-period grid, stored as a ``(T, m)`` array. With horizon ``N`` and ``hold`` ``k`` the
planner's plans have N free inputs: ``ũ_0`` applied one period, each later one held ``k`` periods
(move blocking), so ``T = 1 + (N − 1) k``. A plan is *verified* from ``x̃_0`` (:func:`verify`) iff
its forward rollout on the model satisfies, exactly in IEEE arithmetic:

- every input within the input box, ``ũ_min ≤ ũ_j ≤ ũ_max`` (j = 0 … T − 1);
- every state within the state limits tightened by the band, ``x̃_j ∈ X ⊖ τ`` (j = 1 … T);
- every state within the linear state rows tightened by the band (j = 1 … T, below);
- the terminal state in S by the exact quadratic test ``x̃_Tᵀ P x̃_T ≤ c`` (x̃_T formed first).

**State rows** (``H x ≤ h`` on the plant state, absolute units: ``state_rows`` and a table's, see
:mod:`filter.config`). In deviation coordinates each row is divided by its room at the goal,
``H_i x̃ / (h_i − H_i x*) ≤ 1``, so that its tightening, like a box channel's by its half-width, is a fraction
of that room: the engine's rows are ``H̄ x̃ ≤ 1 − τ``, and every test, margin and violation below treats a
row as a one-sided box channel in those units (the QP with its own slack per block and row, tightened by
``τ_qp`` more). S lies inside the tightened rows (checked at construction; the level already respects the
rows, :mod:`filter.design`), so recursive feasibility holds for the rows as for the box. The verification
is exact for the rows as written.

**A table** (``model.table``, :attr:`filter.design.Design.table`): its points' rows are the last rows, and
every test on them — verification, violation — uses the points' true heights on the model, not the rows
(:mod:`filter.plans`): a plan is verified only if every point of every predicted state is above its floor
(tightened like a row). S lies inside the exact constraint (its row at q* has the margin of its
linearization error, :mod:`filter.design`); the terminal set is larger: x̃_T in ``S_T = {V ≤ c_T}``
(:attr:`filter.design.Design.terminal_level`, the level without the table, where the unsaturated LQR law is
admissible) from which the LQR continuation keeps the table until it reaches S, which the verification
checks exactly too (:func:`filter.plans.verify`). It is invariant under LQR (a successor's continuation is a
suffix of its predecessor's), so recursive feasibility holds as below with S_T for S. Where a closed form or
a QP needs a linear row, each predicted state gets the height linearized at the matching state of a
reference rollout (:func:`filter.plans.linearize_rows`, sequential linearization): the line search at the
backup's states, the LP at saturated LQR's, the QP at LQR's and then at each candidate's rollout (a value
update of its rows, the sparsity fixed), each result verified exactly.

**Recursive feasibility.** S = {x̃ᵀPx̃ ≤ c} lies inside the tightened state box (checked at
construction) and inside S the unsaturated LQR law is admissible and decreases V by the factor
``1 − σ`` (:mod:`filter.barrier`). So if a plan is verified from x̃_0, then after applying its first
input the *shifted* plan — its inputs 1 … T − 1 followed by the LQR input ``−K x̃_T`` — is verified from
the model's next state x̃_1: the same states up to x̃_T, then x̃_{T+1} = (A − BK) x̃_T ∈ S, strictly
inside (V shrinks by 1 − σ, far above rounding). This shifted plan is the *backup*: a certificate
for the next step that exists whatever the policy does. On the real plant the state differs from
the prediction, so the backup is re-verified from the measured state at every step.

**The end of a disturbance** (:meth:`PredictiveFilter.release`). A disturbance the model carries over the
coming period — an arm's external-torque estimate τ̂, which the applied torque cancels
(:class:`filter.dynamics.TorqueObserver`) — may end within it; the next state is then ``x̃_1 + kick``
instead of ``x̃_1`` (on the arm ``kick = −B_d M(q)⁻¹ τ̂``: a 50 N push on the iiwa's link 7 is up to 2.2 rad/s
on joint 6 in one period, ``python -m sim.push_kick``). With a kick set, a plan's first predicted state must
meet the state box both ways, ``x̃_1`` and ``x̃_1 + kick``: its box narrowed by the kick, in the verification,
the line search, the LP and the QP alike. Only the first state: one period later the observer has seen the
end and the next decision plans from the measured state. A channel whose kick exceeds the box's width keeps
its box (no state meets both).

**Tracking the backup** (the ancillary feedback of tube MPC: Mayne, Seron, Raković, "Robust model
predictive control of constrained linear systems with bounded disturbances", Automatica 41, 2005).
Off the predicted state the open-loop backup drifts: on the cart-pole the unstable pole amplifies a
small error ~150× over a 1 s plan, and the shifted backup failed its terminal test on 35 % of the
steps outside S of ``bench-step --horizons``. Before planning from scratch the backup is therefore
tracked from the measured state with the LQR feedback on the deviation from its nominal rollout,
``ũ_j = clip(plan_j − K (x̃_j − x̂_j))`` (:func:`track`): the error then evolves with ``A − BK``
(stable) instead of ``A``. The tracked sequence is just another plan, verified exactly as any other.
Measured (``bench-step`` loop, 10 cart-pole starts × 300 steps): plans from scratch 21 → 2.

**Verify first, then an exact line search.** Each step the candidate is (ũ_π, tail of the backup),
verified before the backup itself. If it verifies it is applied bit for bit (no QP), and it is the next
backup: the current one needs no verification of its own (one rollout per step instead of two). Else the
backup is verified (tracked or replaced as below; a candidate on an unchanged backup is not verified twice).
With ``lqr_tail`` a second candidate follows ũ_π by
saturated LQR from the predicted next state (one more rollout): when the backup's tail, planned from
an earlier state, no longer fits, a command that LQR can still bring back into S passes too. Else the
first input moves on the segment ``ũ_0(α) = b_0 + α (ũ_π − b_0)`` with the tail fixed; every predicted
state is affine in α, ``x̃_j(α) = x̃_j^b + α s_j`` with ``s_1 = B d``, ``s_{j+1} = A s_j``, so each linear
limit bounds α in closed form and the terminal test is the scalar quadratic ``a α² + 2 b α + (V_b − c) ≤ 0``
(``a = s_TᵀPs_T``, ``b = s_TᵀP x̃_T^b``) whose larger root ``α = (c − V_b) / (b + √(b² + a (c − V_b)))``
is taken in the cancellation-free form. The feasible α form an interval containing 0 (the
backup is verified); the largest one is the exact projection along the segment. The result is
verified again (rounding at the boundary is handled by backing α off; α = 0 is the backup itself).

**Planning QP** (when no verified plan exists: no backup, or the measured state invalidated it and
tracking did not repair it; the state rows enter as the box's channels, one-sided):
a sparse OSQP problem set up once (fixed sparsity; per step only ``q``, ``l``, ``u`` and the terminal
row's values change), over the N free inputs, the block-start states and ℓ1 slacks:

    min ‖ũ_0 − ũ_π‖²_W + w_r Σ_{i≥1} ‖ũ_i‖²_W + w_x Σ_b ‖x̃_b‖²_{P/c} + ρ₁ (Σ σ)
    s.t. x̃_0 = x̃, block dynamics, ũ_i ∈ U, every control-period state of block b (with
         ``qp_every_period`` false its last one only) within
         X ⊖ (τ + τ_qp) up to the slack σ_{b,i} (per block and channel), σ ≥ 0, and the tangent
         half-space of S_{c'} (c' < c) at the radial (P-metric) projection of the predicted terminal
         state, up to its slack, and an inner polytope of S_{c'} (the cube |(Lᵀx̃_N)_i| ≤ √(c'/n),
         P = LLᵀ, in whose coordinates S is a ball), up to the same slack.

With ρ₁ large the ℓ1 penalty is exact: it returns zero slacks whenever the hard problem is feasible
(Kerrigan & Maciejowski). The cube lies inside S_{c'} ⊂ S, so a converged QP's terminal state is in S;
but ADMM's answer is only accurate to its tolerance (hence the margins τ_qp and c' = 0.9c), so the QP
output is only a *candidate*: it is used as a plan only if it verifies; else the tangent is moved to
the new terminal state and the QP re-solved (a few times at most). Measured: without the cube the
tangent alone let the terminal state slide far along the plane (V/c up to 10⁴), 35 % of the
cart-pole box certified; with it 52 %, as a conic solver's estimate of the same problem.

**Recovery.** If no plan verifies, the recovery plan steers back: the planning QP's plan when it ran
this step (its slacks minimize the predicted state-limit violation, an exact ℓ1 penalty, and steer
toward S), else the last plan — the backup that failed (a push drove the plant off it) or the last
recovery plan — tracked from the measured state (:func:`track`). Its first input is applied only if
its predicted total violation (:func:`violation`) is no larger than that of the saturated-LQR
rollout; else saturated LQR. Once any rollout verifies — LQR's, the tracked recovery plan's, a new
plan's — it becomes the backup plan. Planning from scratch costs milliseconds (the QP and the LP), so
it runs at most once every ``replan_period`` steps, whether it succeeded or not; in between, a step
without a verified backup is a recovery step (microseconds), so that neither a state beyond the
actuators' authority nor a model whose backups keep failing on the plant costs a solve every period.
Each plan from scratch that fails doubles the wait, up to ``max_replan_period`` steps; a verified plan
(by any route) brings it back to ``replan_period``. Where plans keep failing (a state far beyond the
actuators' authority: on the arm with the filter off, 0 of 58 plans from scratch verified in one episode,
183 ms each) planning then costs half as many solves, and a recovery from a state where planning succeeds
is delayed at most one wait. Longer waits cost safety: on the tight cart-pole pushed for 24 periods (its 14
filtered `push` episodes of the benchmark) the filtered episodes had 171 unsafe steps with no back-off, 163
with at most 20 steps, 261 with 40 and 262 with 80.
Measured on the tight cart-pole pushed during a plan (the push lasts 24 periods): saturated LQR as the
recovery drove the cart to its speed limit; the tracked plan keeps to the plan.
"""

from __future__ import annotations

import math

import numpy as np

from .osqp_api import INFINITY
from .planning import PlanningLP, PlanningQP, move_blocks
from .plans import blend_first, line_search, linearize_rows, lqr_rollout, shift, track, verify, violation

__all__ = ["PredictiveFilter"]

_INF = INFINITY  # an unbounded channel's limit
# A new plan (the policy's, the line search's, LQR's rollout, the QP's) must verify with this margin
# (relative to each limit's half-width, and to c for the terminal test), a backup with half of it: the
# shifted plan's states are those already verified, recomputed from a state the plant's arithmetic
# rounded differently, so a certificate never flips on rounding (nor does a state land on a limit).
_STRICT = 2e-9
_BACKUP = 1e-9


# ----------------------------------------------------------------------------------------------
class PredictiveFilter:
    """The predictive engine of one design (deviation coordinates throughout; not thread-safe).

    ``step`` outcomes (:attr:`PASS` …): the applied deviation input is in :attr:`u`, the plan that
    certifies it (if any) in :attr:`plan`, its worst predicted margin in :attr:`margin`. The design's state
    rows are :attr:`H`, :attr:`h` here, normalized and tightened (module docstring)."""

    PASS, PROJECT, BACKUP, RECOVERY = range(4)

    def __init__(
        self,
        design,
        horizon: int,
        hold: int = 1,
        tightening: float = 0.0,
        *,
        qp_tightening: float = 0.01,
        terminal_shrink: float = 0.9,
        relinearizations: int = 2,
        replan_period: int = 10,
        max_replan_period: int = 20,
        lqr_tail: bool = False,
        qp_every_period: bool = True,
        settings: dict | None = None,
    ):
        if horizon < 1 or hold < 1:
            raise ValueError(f"horizon ({horizon}) and hold ({hold}) must be ≥ 1")
        d = design
        self.n, self.m = n, m = d.n, d.m
        self.N, self.hold = horizon, hold
        self.T = T = sum(move_blocks(horizon, hold))
        self.A, self.B = np.array(d.A_d, float), np.array(d.B_d, float)
        self.K, self.P = np.array(d.K, float), np.array(d.P, float)
        self.c = float(d.terminal_level)
        self.W = np.array(d.W, float)
        self.ulo, self.uhi = np.array(d.u_min - d.u_goal), np.array(d.u_max - d.u_goal)
        lo, hi = np.array(d.x_min - d.x_goal), np.array(d.x_max - d.x_goal)
        finite = np.isfinite(lo) & np.isfinite(hi)
        if np.any(np.isfinite(lo) != np.isfinite(hi)):
            raise ValueError("the predictive filter needs state limits on both sides or neither")
        self.finite = np.flatnonzero(finite)
        half = np.where(finite, 0.5 * (hi - lo), 1.0)
        self.xlo = np.where(finite, lo + tightening * half, -_INF)
        self.xhi = np.where(finite, hi - tightening * half, _INF)
        # S must lie inside the tightened box (recursive feasibility)
        extent = np.sqrt(self.c * np.diag(np.linalg.inv(self.P)))
        bad = finite & ((extent > self.xhi) | (-extent < self.xlo))
        if bad.any():
            raise ValueError(
                f"barrier.tightening = {tightening} leaves S outside the tightened state box on channel(s) "
                f"{np.flatnonzero(bad).tolist()}: lower the tightening or the barrier margin"
            )
        room = d.state_upper - d.state_rows @ d.x_goal  # > 0 (filter.config)
        self.H = np.ascontiguousarray(d.state_rows / room[:, None])
        self.h = np.full(len(room), 1.0 - tightening)
        # S_T inside the linear rows, S inside a table's (module docstring)
        level = np.where(np.arange(len(room)) < len(room) - (0 if d.table is None else len(d.table.floor)),
                         self.c, d.level.c)  # fmt: skip
        reach = np.sqrt(level * np.einsum("ri,ij,rj->r", self.H, np.linalg.inv(self.P), self.H))
        if np.any(reach > self.h):
            names = [name for name, out in zip(d.state_row_names, reach > self.h, strict=True) if out]
            raise ValueError(
                f"barrier.tightening = {tightening} leaves S outside the tightened state row(s) {names}: "
                "lower the tightening or the barrier margin"
            )
        self._half = half
        tab, self._table = d.table, None
        if tab is not None:
            room_table = np.ascontiguousarray(room[len(room) - len(tab.floor) :])
            self._table = (
                tab.kinematics, np.array(d.x_goal[: len(tab.kinematics[4])]), tab.floor.copy(), room_table,
                self.A - self.B @ self.K, float(d.level.c),
                tab.curvature / room_table,
            )  # fmt: skip
        self._G, self._b = np.zeros((T + 1, len(room), n)), np.zeros((T + 1, len(room)))
        # the limits as verified: (state box, state rows, level) for new plans and for backups (module
        # constants)
        self._limits = {
            strict: (
                np.where(finite, self.xlo + floor * half, -_INF),
                np.where(finite, self.xhi - floor * half, _INF),
                self.h - floor,
                self.c * (1.0 - floor),
            )
            for strict, floor in ((True, _STRICT), (False, _BACKUP))
        }
        self._first: dict[bool, tuple[np.ndarray, np.ndarray]] | None = None  # release(): x̃_1's box
        self._kick: np.ndarray | None = None
        self.plan = np.zeros((T, m))
        self.has_plan = False
        self.u = np.zeros(m)
        self.margin = math.nan
        self.qp_iterations = 0
        self.qp_status = "not_run"
        self.alpha = math.nan
        self._qp_ok = False
        self._last_margin = self._plan_margin = math.nan
        self._xs = np.zeros((T + 1, n))
        self._xs2 = np.zeros((T + 1, n))
        self._s = np.zeros((T + 1, n))
        self._cand = np.zeros((T, m))
        self._tried = np.zeros((T, m))  # step()'s first candidate
        self._lqr_plan = np.zeros((T, m))
        self._xs_lqr = np.zeros((T + 1, n))
        self._qp_tightening, self._shrink, self._relin = qp_tightening, terminal_shrink, relinearizations
        # planning from scratch (the QP, then the LP: milliseconds) runs at most once every replan_period
        # steps, so a decision's cost stays bounded on average also where the model's backups keep failing
        # on the plant: in between, recovery shifts its last plan and checks LQR's rollout (µs). _since
        # counts the steps since the last one (not the failed steps: a plan from scratch at an episode's
        # start must not delay the next one, after a push hundreds of steps later); each failed one doubles
        # the wait, _wait, up to max_replan_period (module docstring)
        if not 1 <= replan_period <= max_replan_period:
            raise ValueError(
                f"need 1 ≤ replan_period ({replan_period}) ≤ max_replan_period ({max_replan_period})"
            )
        self._replan_period = self._since = self._wait = replan_period
        self._max_wait = max_replan_period
        self._lqr_tail = lqr_tail
        # recovery's plan and its nominal rollout (as after a shift: plan[k]'s nominal state is [k + 1])
        self._recovery_plan: np.ndarray | None = None
        self._rec_nominal = np.zeros((T + 1, n))
        self._rec = np.zeros((T, m))
        self._xs_rec = np.zeros((T + 1, n))
        # max_iter 400 instead of 1000 cut the planning time of 5 arm filter-off stress episodes 42 → 25 s
        # (the LP then verified most plans: 81 either way) but raised the unsafe steps of 4 filtered tight
        # cart-pole episodes under push from 41/50/14/0 to 71/58/38/64: ADMM's late convergence recovers
        # those states. adaptive_rho_interval 10: 54 of those 144 QPs verified (42) but 80 plans in all (81),
        # and those 4 episodes' unsafe steps went to 41/29/0/45. rho 0.01: those 5 arm episodes' planning
        # 42 → 34 s; over the whole make bench matrix (947 episodes against 7c39cc8's run) the push expert
        # under latency certified on 96.5 % of steps (95.2 %), but 10 violating filtered episodes (9): the
        # tight cart-pole under push, one fewer and two more. No setting tried was better on both.
        self._settings = dict(
            eps_abs=1e-3, eps_rel=1e-3, rho=0.1, max_iter=1000, polishing=False, verbose=False,
            adaptive_rho_interval=25, warm_starting=True, check_termination=10,
        )  # fmt: skip
        self._settings.update(settings or {})
        self._lp = PlanningLP(
            self.A, self.B, self.P, self.c, self.ulo, self.uhi, self.xlo, self.xhi, horizon, hold,
            every_period=False, rows=(self.H, self.h),
        )  # fmt: skip
        self._qp = PlanningQP(
            self.A, self.B, self.P, self.c, self.W, self.ulo, self.uhi, self.xlo, self.xhi, half,
            (self.H, self.h), horizon, hold, tightening=qp_tightening, shrink=terminal_shrink,
            settings=self._settings, linearize=None if tab is None else self._rows_along,
            every_period=qp_every_period,
        )  # fmt: skip
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile (or load) the kernels now, not at the first control step outside S: every argument type
        a decision passes, the first state's box of :meth:`release` both absent and present (a kernel
        first compiled during a decision took 1.6–2.5 s of it, in a fresh process without numba's cache)."""
        z = np.zeros(self.n)
        for kick in (None, np.full(self.n, 1e-12)):
            self.release(kick)
            self.lqr_plan(z)
            xlo, xhi, h, c = self._limits[True]
            first = None if self._first is None else self._first[True]
            line_search(self.A, self.B, self.P, c, self.ulo, self.uhi, xlo, xhi, self._lqr_plan, self._xs_lqr,
                        np.zeros(self.m), self._s, self.H, h, self._table, first)  # fmt: skip
        self.release(None)
        self._rows_along(self._xs_lqr)
        blend_first(self._lqr_plan, np.zeros(self.m), 0.5, self._cand)
        self._violation(self._xs_lqr, self._lqr_plan)
        shift(self.K, self.ulo, self.uhi, self._cand, self._xs_lqr)
        track(self.A, self.B, self.K, self.ulo, self.uhi, z, self._lqr_plan, self._xs_lqr,
              self._cand, self._xs)  # fmt: skip

    # ------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the episode: the plan, the recovery plan, the re-planning wait, the last QP's report and
        the QP solver's state (:meth:`filter.planning.PlanningQP.reset`: its setup state, bit for bit,
        without rebuilding it), so that the engine decides exactly as a new one. What else an episode
        leaves (the plan buffers' contents) is overwritten before it is read."""
        self.has_plan = self._qp_ok = False
        self._first = self._kick = None
        self._since = self._wait = self._replan_period
        self._recovery_plan = None
        self.margin = self.alpha = math.nan
        self.qp_iterations, self.qp_status = 0, "not_run"
        self._qp.reset()

    def release(self, kick: np.ndarray | None) -> None:
        """Guard the next step against the end of an estimated disturbance (module docstring): ``kick``
        (n,) is how far the next state moves from its prediction if the disturbance the model assumes for
        this period is gone (an arm's observer: ``−B_d M(q)⁻¹ τ̂``), so every plan's first predicted state
        must lie in the state box both without and with it, ``x̃_1`` and ``x̃_1 + kick``; None (or zeros):
        no guard. Holds for the decisions until the next call; a channel whose kick exceeds its box's
        width keeps its box (no state can meet both)."""
        if kick is None or not np.any(kick):
            self._first = self._kick = None
            return
        xlo, xhi = self._limits[True][:2]  # an unbounded channel's box: ±_INF, wider than any kick
        self._kick = kick = np.where(np.abs(kick) > xhi - xlo, 0.0, np.asarray(kick, float))
        self._first = {
            strict: (lim[0] - np.minimum(kick, 0.0), lim[1] - np.maximum(kick, 0.0))
            for strict, lim in self._limits.items()
        }

    def verify(
        self, x0: np.ndarray, plan: np.ndarray, xs: np.ndarray | None = None, *, strict: bool = True
    ) -> tuple[bool, float]:
        """:func:`verify` of ``plan`` from the deviation state ``x0``, with the margin of a new plan
        (``strict``) or of a backup (module constants ``_STRICT``, ``_BACKUP``), and the first state's box
        of :meth:`release`."""
        xs = self._xs2 if xs is None else xs
        xlo, xhi, h, c = self._limits[strict]
        first = None if self._first is None else self._first[strict]
        ok, self._last_margin = verify(self.A, self.B, self.P, c, self.ulo, self.uhi, xlo, xhi,
                      np.ascontiguousarray(x0, float), np.ascontiguousarray(plan, float), xs,
                      self.H, h, self._table, first)  # fmt: skip
        return ok, self._last_margin

    def _violation(self, xs: np.ndarray, plan: np.ndarray) -> float:
        """:func:`violation` of the rollout ``xs`` of ``plan`` beyond the tightened box and rows and S."""
        return violation(
            self.P, self.c, self.ulo, self.uhi, self.xlo, self.xhi, xs, plan, self.H, self.h, self._table
        )

    def _rows_along(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The state rows linearized at every state of the rollout ``xs`` (:func:`linearize_rows`, into the
        engine's buffers), or None without a table (the rows are then the same everywhere)."""
        if self._table is None:
            return None
        linearize_rows(self.H, self.h, self._table, xs, self._G, self._b)
        return self._G, self._b

    def lqr_plan(self, e: np.ndarray) -> tuple[bool, float]:
        """The saturated-LQR rollout from ``e`` into the engine's buffers; verified?"""
        lqr_rollout(self.A, self.B, self.K, self.ulo, self.uhi, e, self._lqr_plan, self._xs_lqr)
        return self.verify(e, self._lqr_plan, self._xs_lqr)

    def find_plan(self, e: np.ndarray, du_target: np.ndarray) -> bool:
        """Make sure a verified backup from ``e`` exists (the backup, else LQR's rollout, else the
        planning QP, else the LP); on success :attr:`plan`, ``_xs`` hold it and its rollout."""
        self._since += 1
        if self.has_plan:
            ok, margin = self.verify(e, self.plan, self._xs2, strict=False)
            if ok:
                self._adopt(self.plan, margin)  # the same plan, its rollout from e
                return True
            # the measured state left the backup's tube: track it with the LQR feedback
            track(self.A, self.B, self.K, self.ulo, self.uhi, e, self.plan, self._xs,
                  self._cand, self._xs2)  # fmt: skip
            ok, margin = self.verify(e, self._cand, self._xs2)
            if ok:
                self._cand = self._adopt(self._cand, margin)
                return True
            # nor tracked: recovery follows it while it does no worse than saturated LQR
            self._recovery_plan = self.plan.copy()
            self._rec_nominal[:] = self._xs
        ok, _ = self.lqr_plan(e)
        if ok:
            self.plan[:] = self._lqr_plan
            self._xs[:] = self._xs_lqr
            self._plan_margin = self._last_margin
            self.has_plan = True
            self._wait = self._replan_period
            return True
        if self._since < self._wait:
            self._qp_ok = False
            return False
        ok = self._plan_qp(e, du_target) or self._plan_lp(e, du_target)
        self.has_plan = ok
        self._since = 0  # at most one plan from scratch per wait, which a failure doubles
        self._wait = self._replan_period if ok else min(2 * self._wait, self._max_wait)
        return ok

    def _plan_lp(self, e: np.ndarray, du_target: np.ndarray) -> bool:
        """The planner of last resort (:mod:`filter.planning`): True iff its plan verifies (then it is
        :attr:`plan`); otherwise the QP's plan stays for the recovery comparison."""
        plan = self._lp.solve(
            e,
            du_target,
            tightening=self._qp_tightening,
            shrink=self._shrink,
            rows=self._rows_along(self._xs_lqr),
            kick=self._kick,
        )
        if plan is None:
            return False
        plan = np.clip(plan, self.ulo, self.uhi)
        ok, margin = self.verify(e, plan, self._xs2)
        if ok:
            self._adopt(plan, margin)
        return ok

    def step(self, e: np.ndarray, du_pi: np.ndarray | None, target: np.ndarray | None = None) -> int:
        """One decision from the deviation state ``e`` for the policy's deviation command ``du_pi``
        (None: apply the backup — deviation, hysteresis, external reasons). ``target``: the input the
        planning QP should approach when there is no ``du_pi`` (default: saturated LQR).
        Returns the outcome; :attr:`u` is the input to apply, then the plan is shifted."""
        tried = du_pi is not None and self.has_plan
        if tried:  # the candidate on the backup's tail first (module docstring)
            self._tried[:] = self.plan
            self._tried[0] = du_pi
            ok, margin = self.verify(e, self._tried, self._xs2)
            if ok:
                self._since += 1  # as find_plan counts its steps
                self._tried = self._adopt(self._tried, margin)
                return self._apply(self.PASS)
        goal = du_pi if du_pi is not None else (target if target is not None else self._lqr_first(e))
        if not self.find_plan(e, goal):
            return self._recover(e)
        if du_pi is None:
            return self._apply(self.BACKUP)
        cand = self._cand
        cand[:] = self.plan
        cand[0] = du_pi
        ok = False
        if not (tried and np.array_equal(cand, self._tried)):  # the same candidate failed above
            ok, margin = self.verify(e, cand, self._xs2)
        if not ok and self._lqr_tail:
            x1 = self.A @ e + self.B @ du_pi
            lqr_rollout(self.A, self.B, self.K, self.ulo, self.uhi, x1, cand[1:], self._xs2[1:])
            ok, margin = self.verify(e, cand, self._xs2)
        if ok:
            self._cand = self._adopt(cand, margin)
            return self._apply(self.PASS)
        xlo, xhi, h, c = self._limits[True]
        first = None if self._first is None else self._first[True]
        alpha = line_search(self.A, self.B, self.P, c, self.ulo, self.uhi, xlo, xhi,
                            self.plan, self._xs, du_pi, self._s, self.H, h, self._table, first)  # fmt: skip
        for _ in range(60):
            if alpha <= 0.0:
                break
            blend_first(self.plan, du_pi, alpha, cand)
            ok, margin = self.verify(e, cand, self._xs2)
            if ok:
                self._cand = self._adopt(cand, margin)
                self.alpha = alpha
                return self._apply(self.PROJECT)
            alpha = alpha * (1.0 - 1e-12) if alpha > 0.999999 else alpha - max(alpha * 1e-9, 1e-15)
            alpha = alpha if _ < 3 else alpha * 0.5
        self.alpha = 0.0
        return self._apply(self.PROJECT)  # α = 0: the backup itself (verified above)

    # ------------------------------------------------------------------------------------------
    def _lqr_first(self, e: np.ndarray) -> np.ndarray:
        return np.clip(-self.K @ e, self.ulo, self.uhi)

    def _adopt(self, plan: np.ndarray, margin: float) -> np.ndarray:
        """Make the verified ``plan`` (its rollout in ``_xs2``, its margin ``margin``) the plan; returns the
        buffer of the plan it replaces, for reuse."""
        replaced, self.plan = self.plan, plan
        self._xs, self._xs2 = self._xs2, self._xs
        self._plan_margin = margin
        return replaced

    def _apply(self, outcome: int) -> int:
        """Apply the verified plan's first input and shift it into the next backup."""
        self.u = self.plan[0].copy()
        self.margin = float(self._plan_margin)
        shift(self.K, self.ulo, self.uhi, self.plan, self._xs)
        return outcome

    def _recover(self, e: np.ndarray) -> int:
        """No verified plan: the recovery plan — the QP's softened plan if one was solved this step,
        else the last plan (the failed backup, or the last recovery plan) tracked from ``e`` with the
        LQR feedback (:func:`track`) — if its predicted violation is no worse than saturated LQR's,
        else saturated LQR (module docstring). A recovery plan that verifies is a backup again."""
        lqr_rollout(self.A, self.B, self.K, self.ulo, self.uhi, e, self._lqr_plan, self._xs_lqr)
        v_lqr = self._violation(self._xs_lqr, self._lqr_plan)
        self.u = self._lqr_plan[0].copy()
        self.has_plan = False
        self.margin = -math.inf
        rec = self._rec
        if self._qp_ok:  # planned this step: the QP's softened plan, from e
            rec[:] = self.plan
        elif self._recovery_plan is not None:
            track(self.A, self.B, self.K, self.ulo, self.uhi, e, self._recovery_plan, self._rec_nominal,
                  rec, self._xs_rec)  # fmt: skip
        else:
            return self.RECOVERY
        self._qp_ok = False
        ok, margin = self.verify(e, rec, self._xs_rec)  # and its rollout from the measured state
        if ok:
            self.plan[:], self._xs[:] = rec, self._xs_rec
            self._plan_margin, self.has_plan, self._recovery_plan = margin, True, None
            self._wait = self._replan_period
            return self._apply(self.BACKUP)
        v_rec = self._violation(self._xs_rec, rec)
        if v_rec <= v_lqr:
            self.u = rec[0].copy()
            self._recovery_plan, self._rec_nominal[:] = rec.copy(), self._xs_rec
            shift(self.K, self.ulo, self.uhi, self._recovery_plan, self._rec_nominal)
        else:
            self._recovery_plan = None
        return self.RECOVERY

    def _plan_qp(self, e: np.ndarray, du_target: np.ndarray) -> bool:
        """Solve the planning QP from ``e`` (:class:`filter.planning.PlanningQP`), keep its plan; True iff
        it verifies. ``_qp_ok``: a solved QP's plan (and its rollout) is in :attr:`plan` (for recovery)."""
        lqr_rollout(self.A, self.B, self.K, self.ulo, self.uhi, e, self._lqr_plan, self._xs_lqr)

        def verified(plan: np.ndarray) -> tuple[bool, np.ndarray]:
            ok, _ = self.verify(e, plan, self._xs)
            return ok, self._xs.copy()

        plan, ok = self._qp.solve(e, du_target, self._xs_lqr, verified, self._relin, kick=self._kick)
        self.qp_iterations, self.qp_status = self._qp.iterations, self._qp.status
        self._qp_ok = plan is not None
        if plan is not None:
            self.plan[:] = plan
            if ok:
                self._plan_margin = self._last_margin
        return ok
