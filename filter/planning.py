"""Plans from scratch: the predictive filter's planners, a linear program and a quadratic program.

When no verified plan exists (a start outside S, a measured state that invalidated the backup) and
neither saturated LQR's rollout nor the planning QP (:mod:`filter.predictive`) verifies, a plan is
sought by an LP solved with HiGHS (an interior-point method with an iteration budget that, unlike ADMM's
on the arm's 25 × 4-block QP, it does not run out of). It is the rare path — once a plan verifies, the
backup and the line search carry the certificate from step to step in microseconds — so its cost (ms) is
paid at a start or after a disturbance, not every period.

**The LP over the block ends.** With move blocking (``N`` free inputs ``v_b``, the first applied one
period, each later one held ``k_b = hold`` periods; ``T = 1 + (N − 1) hold``) the state at the end of
block ``b``, ``y_b = x̃_{e_b}`` (``e_b = k_0 + … + k_b``), is a variable of the LP beside the inputs, tied to
the previous one by the held-input dynamics ``y_b = A^{k_b} y_{b−1} + S_{k_b} v_b`` (``S_i = Σ_{l<i} A^l B``,
``y_{−1} = x̃_0``), and a state ``i`` periods into block ``b`` is ``A^i y_{b−1} + S_i v_b``. The LP is

    min ‖v_0 − ũ_target‖₁   s.t.  v_b ∈ U,  x̃_j ∈ X ⊖ τ (every j, finite channels),
                                 H x̃_j ≤ h − τ (every j, the state rows),
                                 |(Lᵀ x̃_T)_i| ≤ √(s c / n)   (P = LLᵀ),

the last an inner polytope of S (a cube in the coordinates where S is a ball of radius √c, inside
``S_{s c}``). The state rows ``H x̃ ≤ h`` (:mod:`filter.config`) arrive *normalized*: each divided by its
room at the goal, so that ``h`` is 1 minus the engine's tightening and a row's tightening, like a box
channel's, is a fraction of that room. With ``every_period=False`` (the predictive filter's) the state
constraints are kept only at the ends of the blocks, where the box is the variables' bounds: the LP is
sparse (each dynamics row has n + m + 1 entries, against the condensed LP's dense rows over all N m
inputs that this one replaced), and ``x̃_0`` enters only the first block's right-hand side. A solution is
only a candidate: the caller verifies it on the control-period grid. Rows that differ from state to state
(a table's, linearized along a rollout: :func:`filter.plans.linearize_rows`) are passed per solve,
``G_j x̃_j ≤ b_j`` in place of ``H x̃_j ≤ h``.

**Interior point, no crossover.** Only ``v_0`` is in the objective, so the optimal set is a face, not a
vertex; the interior-point method without crossover returns a point inside that face, away from the limits
it need not touch, where a simplex vertex puts block-end states on their tightened limits (the states
inside a block then overshoot them). On 20 starts per plant at ±6 % of the box, tightening 0.01
(interior point against the condensed LP's dual simplex): the plans verified on the whole grid 20 / 20 / 20
/ 20 against 20 / 20 / 20 / 7 (cart-pole, tight cart-pole, arm, push task), at 15 / 5 / 38 / 20 ms per LP
against 17 / 17 / 158 / 56 ms; the same LP by dual simplex verified 20 / 13 / 20 / 0.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import scipy.sparse as sp

from .osqp_api import INFINITY

__all__ = ["LP_ITERATIONS", "PlanningLP", "PlanningQP", "move_blocks"]

LP_ITERATIONS = 100
"""Interior-point iterations an LP may take before it counts as failed: the four plants' LPs took at most
32 (20 starts each at ±6 % and ±30 % of the box, every period or block ends); the limit bounds a
decision's cost (~2.5 ms per iteration on the arm) and, unlike a time limit, decides the same on every
machine."""

_INF = INFINITY


def move_blocks(horizon: int, hold: int) -> list[int]:
    """Control periods of each planned input: the first applied one period, each later one held ``hold``
    periods (move blocking); the plan spans ``T = sum = 1 + (horizon − 1) hold`` periods."""
    return [1] + [hold] * (horizon - 1)


class PlanningLP:
    """The planning LP of one model, horizon and hold, over the free inputs and the block-end states
    (module docstring).

    Parameters
    ----------
    A, B : ndarray, shapes (n, n), (n, m)
        The discrete model in deviation coordinates.
    P : ndarray, shape (n, n)
        The barrier's quadratic form; ``c`` its level (S = {x̃ᵀPx̃ ≤ c}).
    c : float
        The barrier level.
    ulo, uhi : ndarray, shape (m,)
        The input box, deviation coordinates.
    xlo, xhi : ndarray, shape (n,)
        The state box, deviation coordinates; ``±inf`` (or beyond ``±1e29``) where unbounded.
    horizon, hold : int
        Free inputs N and the periods each later one is held.
    every_period : bool
        State constraints at every control period (True) or only at the ends of the blocks.
    rows : (ndarray, ndarray), shapes (r, n), (r,), optional
        The normalized state rows ``H x̃ ≤ h`` (module docstring); None: none.
    """

    def __init__(
        self, A, B, P, c, ulo, uhi, xlo, xhi, horizon: int, hold: int, *, every_period: bool = True, rows=None
    ):
        n, m = B.shape
        self.n, self.m, self.N = n, m, horizon
        self.blocks = move_blocks(horizon, hold)
        self.T = sum(self.blocks)
        self.finite = np.flatnonzero(np.abs(xhi) < 1e29)
        self.c = float(c)
        self._ends = ends = np.cumsum(self.blocks)  # x̃ at the end of block b: x̃_{ends[b]}
        # powers A^i and held-input sums S_i = Σ_{k<i} A^k B, i = 0 … hold
        powers, sums = [np.eye(n)], [np.zeros((n, m))]
        for _ in range(max(self.blocks)):
            sums.append(A @ sums[-1] + B)
            powers.append(A @ powers[-1])
        nv, ny = horizon * m, horizon * n
        self._nv, self._ny = nv, ny
        cols = nv + ny + m  # [v, y, t]: inputs, block-end states, the ℓ1 bound of v_0 − target
        # y_b − A^{k_b} y_{b−1} − S_{k_b} v_b = 0 (b ≥ 1); y_0 − S_{k_0} v_0 = A^{k_0} x̃_0
        eq = sp.lil_matrix((ny, cols))
        for b, k in enumerate(self.blocks):
            rows_b = slice(b * n, (b + 1) * n)
            eq[rows_b, nv + b * n : nv + (b + 1) * n] = np.eye(n)
            eq[rows_b, b * m : (b + 1) * m] = -sums[k]
            if b:
                eq[rows_b, nv + (b - 1) * n : nv + b * n] = -powers[k]
        self._A_eq = eq.tocsc()
        self._A_first = powers[self.blocks[0]]
        # every constrained state as (period j, block b, periods i into it): x̃_j = A^i y_{b−1} + S_i v_b
        # (a block's end, i = k_b, is y_b itself: a bound, not a row); the first block is one period long
        inner = [
            (ends[b - 1] + i, b, i) for b in range(1, horizon) for i in range(1, self.blocks[b])
        ] if every_period else []  # fmt: skip
        self._inner = inner
        self._inner_map = [
            (np.hstack([np.zeros((n, b * m)), sums[i], np.zeros((n, nv - (b + 1) * m))]), powers[i], b)
            for _, b, i in inner
        ]
        self._Lt = np.linalg.cholesky(P).T
        H, h = (np.zeros((0, n)), np.zeros(0)) if rows is None else rows
        self._H, self._h = H, h
        self._cost = np.concatenate([np.zeros(nv + ny), np.ones(m)])
        self._xlo, self._xhi = np.asarray(xlo, float), np.asarray(xhi, float)
        self._fixed = self._fixed_rows(cols)
        self._ub = list(zip(np.tile(ulo, horizon), np.tile(uhi, horizon), strict=True))

    def _affine(self, G: np.ndarray, j: int) -> sp.csr_matrix:
        """``G x̃_j`` as a row block over ``[v, y, t]`` for an inner state ``j`` (index into ``_inner``)."""
        Sv, Ai, b = self._inner_map[j]
        n, ny, m = self.n, self._ny, self.m
        y = np.zeros((G.shape[0], ny))
        y[:, (b - 1) * n : b * n] = G @ Ai
        return sp.csr_matrix(np.hstack([G @ Sv, y, np.zeros((G.shape[0], m))]))

    def _fixed_rows(self, cols: int) -> sp.csr_matrix:
        """The rows that never change: the terminal cube (both sides), the ℓ1 bound, and every inner
        state's finite box channels (both sides)."""
        n, m, nv, ny = self.n, self.m, self._nv, self._ny
        cube = sp.lil_matrix((n, cols))
        cube[:, nv + ny - n : nv + ny] = self._Lt
        first = sp.lil_matrix((m, cols))
        first[:, :m] = np.eye(m)
        t = sp.hstack([sp.csr_matrix((m, nv + ny)), -sp.identity(m)])
        E = np.eye(n)[self.finite]
        box = [self._affine(E, j) for j in range(len(self._inner))]
        blocks = [cube, -cube, first + t, -first + t, *box, *(-r for r in box)]
        return sp.vstack(blocks, format="csr")

    def solve(
        self,
        x0: np.ndarray,
        target: np.ndarray,
        *,
        tightening: float = 0.0,
        shrink: float = 1.0,
        rows=None,
        kick: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """The LP's plan from ``x0`` as a (T, m) control-period array, or None if it is infeasible (or takes
        more than :data:`LP_ITERATIONS` iterations).

        Parameters
        ----------
        x0 : ndarray, shape (n,)
            The deviation state.
        target : ndarray, shape (m,)
            The deviation input the first one should approach (the policy's, or zeros).
        tightening : float
            Fraction of each finite state limit's half-width, and of each state row's room at the goal,
            kept free (a margin for the exact verification that follows).
        shrink : float
            The cube's level as a fraction of c (≤ 1).
        rows : (ndarray, ndarray), shapes (T + 1, r, n), (T + 1, r), optional
            The normalized rows at each state ``x̃_0 … x̃_T`` (module docstring), in place of the constant ones.
        kick : ndarray, shape (n,), optional
            ``x̃_1 + kick`` must lie in the state box too
            (:meth:`filter.predictive.PredictiveFilter.release`).
        """
        from scipy.optimize import OptimizeWarning, linprog

        n, m, N, F = self.n, self.m, self.N, self.finite
        half = 0.5 * (self._xhi[F] - self._xlo[F])
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        lo[F], hi[F] = self._xlo[F] + tightening * half, self._xhi[F] - tightening * half
        first_lo, first_hi = lo.copy(), hi.copy()
        if kick is not None:  # x̃_1 is the first block's end, y_0
            first_lo[F] -= np.minimum(kick[F], 0.0)
            first_hi[F] -= np.maximum(kick[F], 0.0)
        y_bounds = list(zip(first_lo, first_hi, strict=True)) + list(zip(lo, hi, strict=True)) * (N - 1)
        bounds = self._ub + y_bounds + [(0.0, None)] * m
        r = np.full(n, np.sqrt(shrink * self.c / n))
        inner = len(self._inner)
        b_ub = [r, r, target, -target, np.tile(hi[F], inner), -np.tile(lo[F], inner)]
        A_ub = [self._fixed]
        G_all = np.broadcast_to(self._H, (self.T + 1, *self._H.shape)) if rows is None else rows[0]
        g_all = np.broadcast_to(self._h, (self.T + 1, len(self._h))) if rows is None else rows[1]
        if self._H.shape[0]:
            ends = self._ends
            Gy = sp.block_diag([G_all[j] for j in ends], format="csr")
            pad = sp.csr_matrix((Gy.shape[0], self._nv)), sp.csr_matrix((Gy.shape[0], m))
            A_ub.append(sp.hstack([pad[0], Gy, pad[1]], format="csr"))
            b_ub.append((g_all[ends] - tightening).ravel())
            for j, (period, _, _) in enumerate(self._inner):
                A_ub.append(self._affine(G_all[period], j))
                b_ub.append(g_all[period] - tightening)
        b_eq = np.zeros(self._ny)
        b_eq[:n] = self._A_first @ x0
        with warnings.catch_warnings():  # run_crossover is HiGHS's own option, passed on verbatim
            warnings.simplefilter("ignore", OptimizeWarning)
            res = linprog(
                self._cost, A_ub=sp.vstack(A_ub, format="csr"), b_ub=np.concatenate(b_ub), A_eq=self._A_eq,
                b_eq=b_eq, bounds=bounds, method="highs-ipm",
                options={"maxiter": LP_ITERATIONS, "run_crossover": "off"},
            )  # fmt: skip
        if res.status != 0:  # infeasible, or LP_ITERATIONS reached
            return None
        v = res.x[: self._nv].reshape(N, m)
        return np.repeat(v, self.blocks, axis=0)


class PlanningQP:
    """The planning / recovery QP of the predictive filter (module docstring of
    :mod:`filter.predictive`): sparse OSQP over the N free inputs, the block-start states and ℓ1 slacks,
    set up once; per solve only ``q``, ``l``, ``u`` and the values of the terminal tangent (and, with
    ``linearize``, of the state rows) change.

    Parameters
    ----------
    A, B, P, c, W : the model, the barrier and the input metric (deviation coordinates).
    ulo, uhi : ndarray, shape (m,)
        The input box.
    xlo, xhi, half : ndarray, shape (n,)
        The (tightened) state box, ``±1e30`` where unbounded, and each channel's half-width.
    rows : (ndarray, ndarray), shapes (r, n), (r,)
        The normalized (tightened) state rows ``H x̃ ≤ h`` (module docstring of :class:`PlanningLP`).
    horizon, hold : int
        Free inputs N and the periods each later one is held.
    tightening : float
        Extra margin of the QP's state constraints, as a fraction of the half-width (of a state row's room
        at the goal; ADMM is accurate to its tolerance only).
    shrink : float
        The terminal set's level as a fraction of c.
    settings : dict
        OSQP settings.
    every_period : bool
        The state constraints at every control period (True) or only at the ends of the blocks (the last
        state of each held input: 1/hold of the rows).
    linearize : callable, optional
        ``linearize(xs) -> (G, b)``: the normalized rows at each state of a rollout ``xs`` ((T + 1) × n;
        shapes (T + 1, r, n), (T + 1, r), :func:`filter.plans.linearize_rows`), set before each solve at the
        reference rollout (every entry of the rows over q and q̇ is then in the sparsity pattern); None:
        the constant rows.
    """

    def __init__(self, A, B, P, c, W, ulo, uhi, xlo, xhi, half, rows, horizon: int, hold: int, *,
                 tightening: float, shrink: float, settings: dict, every_period: bool = True,
                 linearize=None):  # fmt: skip
        self.A, self.B, self.P, self.c, self.W = A, B, P, c, W
        self.ulo, self.uhi, self.xlo, self.xhi, self._half = ulo, uhi, xlo, xhi, half
        self._H, self._h = rows
        self.n, self.m = B.shape
        self.N, self.hold = horizon, hold
        self.blocks = move_blocks(horizon, hold)
        self.finite = np.flatnonzero(np.abs(xhi) < 1e29)
        self._tightening, self._shrink, self._settings = tightening, shrink, settings
        self._linearize = linearize
        self._every_period = every_period
        self.iterations, self.status = 0, "not_run"
        self.setup()

    def setup(self) -> None:
        """(Re)build the solver: fixed sparsity; per solve only vectors and the tangent's values change."""
        import osqp

        n, m, N = self.n, self.m, self.N
        F = self.finite
        nf, nr = len(F), len(self._h)
        nv, nx, ns = N * m, (N + 1) * n, N * (nf + nr) + 1
        iv, ix, isg = 0, nv, nv + nx
        nz = nv + nx + ns
        self._layout = (iv, ix, isg, nz)
        rows, cols, vals = [], [], []
        lo_l, up_l = [], []
        entries = []  # per control-period state: its rows' first entry and first constraint
        dense = self._linearize is not None  # every entry of the state rows kept (their values change)
        r = 0

        def add(block, r0, c0, dense=False):
            ii, jj = np.nonzero(np.ones_like(block) if dense else block)
            rows.extend((ii + r0).tolist())
            cols.extend((jj + c0).tolist())
            vals.extend(block[ii, jj].tolist())

        # x_0 = e
        add(np.eye(n), r, ix)
        self._r_x0 = r
        lo_l += [0.0] * n
        up_l += [0.0] * n
        r += n
        powers = [np.eye(n)]
        gammas = [np.zeros((n, m))]
        for _ in range(self.hold):
            gammas.append(self.A @ gammas[-1] + self.B)
            powers.append(self.A @ powers[-1])
        for b, L in enumerate(self.blocks):
            add(powers[L], r, ix + b * n)
            add(gammas[L], r, iv + b * m)
            add(-np.eye(n), r, ix + (b + 1) * n)
            lo_l += [0.0] * n
            up_l += [0.0] * n
            r += n
        add(np.eye(nv), r, iv)
        self._r_u = r
        lo_l += np.tile(self.ulo, N).tolist()
        up_l += np.tile(self.uhi, N).tolist()
        r += nv
        tight = self._tightening
        xhi_q = self.xhi - tight * self._half
        xlo_q = self.xlo + tight * self._half
        self._r_first = r  # x̃_1's box rows, upper then lower (its block is one period)
        # the constrained states: each block's periods j = 1 … L after its start, or its last one
        within = [np.arange(1, L + 1) if self._every_period else np.array([L]) for L in self.blocks]
        starts = np.cumsum([0, *self.blocks[:-1]])
        for b, js in enumerate(within):
            for j in js:
                Mx = powers[j][F] / self._half[F, None]
                Mu = gammas[j][F] / self._half[F, None]
                for sign in (1.0, -1.0):
                    add(sign * Mx, r, ix + b * n)
                    add(sign * Mu, r, iv + b * m)
                    add(-np.eye(nf), r, isg + b * nf)
                    bound = (xhi_q[F] if sign > 0 else -xlo_q[F]) / self._half[F]
                    lo_l += [-_INF] * nf
                    up_l += bound.tolist()
                    r += nf
                # the state rows, one-sided, their slacks after the box's
                entries.append((len(vals), r))
                add(self._H @ powers[j], r, ix + b * n, dense)
                add(self._H @ gammas[j], r, iv + b * m, dense)
                add(-np.eye(nr), r, isg + N * nf + b * nr)
                lo_l += [-_INF] * nr
                up_l += (self._h - tight).tolist()
                r += nr
        # an inner polytope of S_{c'}: the cube |(Lᵀx̃)_i| ≤ √(c'/n) in the coordinates where S is a ball
        Lt = np.linalg.cholesky(self.P).T / math.sqrt(self.c)
        for sign in (1.0, -1.0):
            add(sign * Lt, r, ix + N * n)
            add(-np.ones((n, 1)), r, isg + ns - 1)
            lo_l += [-_INF] * n
            up_l += [math.sqrt(self._shrink / n)] * n
            r += n
        add(np.eye(ns), r, isg)
        lo_l += [0.0] * ns
        up_l += [_INF] * ns
        r += ns
        self._r_term = r
        add(np.ones((1, n)), r, ix + N * n)  # placeholder values: the tangent's row, set per step
        add(-np.ones((1, 1)), r, isg + ns - 1)
        lo_l.append(-_INF)
        up_l.append(self._shrink)
        r += 1
        Acon = sp.csc_matrix((vals, (rows, cols)), shape=(r, nz))
        Acon.sort_indices()
        term_idx = []
        for col in range(ix + N * n, ix + (N + 1) * n):
            seg = slice(Acon.indptr[col], Acon.indptr[col + 1])
            term_idx.append(Acon.indptr[col] + int(np.flatnonzero(Acon.indices[seg] == self._r_term)[0]))
        self._term_idx = np.array(term_idx)
        if self._linearize is not None:  # where each state's row entries land in Acon.data
            ids = sp.csc_matrix((np.arange(1.0, len(vals) + 1), (rows, cols)), shape=(r, nz))
            ids.sort_indices()
            where = np.empty(len(vals), np.int64)
            where[ids.data.astype(np.int64) - 1] = np.arange(len(vals))
            xe, ue = nr * n, nr * (n + m)  # each state's x-block entries, then its u-block's
            self._row_entries = np.array(
                [
                    np.hstack([where[k : k + xe].reshape(nr, n), where[k + xe : k + ue].reshape(nr, m)])
                    for k, _ in entries
                ]
            )
            self._row_bounds = np.array([np.arange(r0, r0 + nr) for _, r0 in entries])
            j = np.concatenate(within)
            self._constrained = np.concatenate([s0 + js for s0, js in zip(starts, within, strict=True)])
            self._row_maps = np.concatenate(
                [np.array(powers)[j], np.array(gammas)[j]], axis=2
            )  # (constrained states, n, n + m)
        self._Ax = Acon.data.copy()
        # cost
        Pc = sp.lil_matrix((nz, nz))
        wr, wx = 1e-2, 1e-2
        Pc[iv : iv + m, iv : iv + m] = self.W
        for b in range(1, N):
            Pc[iv + b * m : iv + (b + 1) * m, iv + b * m : iv + (b + 1) * m] = wr * self.W
        Pn = self.P / self.c
        for b in range(1, N + 1):
            Pc[ix + b * n : ix + (b + 1) * n, ix + b * n : ix + (b + 1) * n] = wx * Pn
        Pc = sp.triu(Pc.tocsc(), format="csc")
        Pc.sort_indices()
        scale = float(np.sum(np.diag(self.W) * (self.uhi - self.ulo) ** 2))
        self._rho1 = max(scale, 1e-6)
        q = np.zeros(nz)
        q[isg:] = self._rho1
        self._q = q
        self._l, self._u = np.array(lo_l), np.array(up_l)
        r1 = self._r_first
        self._box_first = self._u[r1 : r1 + nf].copy(), self._u[r1 + nf : r1 + 2 * nf].copy()
        # what reset() restores: the matrices' values as set up (every solve sets q, l, u and the tangent)
        self._Px0, self._Ax0 = Pc.data.copy(), self._Ax.copy()
        self._solver = osqp.OSQP()
        # q = 0 here and in reset(): OSQP's scaling depends on q, and a matrix update rescales from the
        # unscaled q (rounded); only q = 0 comes back bit for bit, so that reset() reproduces this scaling
        self._solver.setup(P=Pc, q=np.zeros(nz), A=Acon, l=self._l, u=self._u, **self._settings)
        self._solved = False  # since setup or reset

    def reset(self) -> None:
        """Back to the solver state :meth:`setup` left, bit for bit, without rebuilding the problem or
        ordering the KKT matrix again: rho at its setup value (adaptive rho changes it), the matrices'
        values as set up — each update of A rescales P and A from their rounded unscaled values — and
        with them OSQP's scaling and a numeric refactorization, the warm start at zero. Nothing to do if
        no QP was solved since (the usual episode: its plans came from LQR or the LP)."""
        self.iterations, self.status = 0, "not_run"
        if not self._solved:
            return
        s, zeros = self._solver, np.zeros(len(self._q))
        s.update_settings(rho=s.settings.rho)
        s.update(q=zeros)
        s.update(Px=self._Px0, Ax=self._Ax0)
        if s.settings.warm_starting:  # (warm_start() would turn it on)
            s.warm_start(x=zeros, y=np.zeros(len(self._l)))
        self._solved = False

    def solve(self, e, target, reference, verify, relinearizations: int, kick=None):
        """Plan from ``e`` toward the first input ``target``: the tangent starts at the radial projection of
        the terminal state of the rollout ``reference`` ((T + 1) × n, e.g. saturated LQR's), the rows (with
        ``linearize``) at its states, and both move to each candidate's rollout while the candidate does not
        verify. ``verify(plan) -> (ok, rollout)``; ``kick`` (n,): ``x̃_1 + kick`` in the box too (None:
        only ``x̃_1``, :meth:`filter.predictive.PredictiveFilter.release`). Returns ``(plan, ok)``: the last
        solved QP's plan on the control-period grid (None if no QP solved) and whether it verified."""
        import osqp

        iv, ix, isg, nz = self._layout
        n, m, N = self.n, self.m, self.N
        self._l[self._r_x0 : self._r_x0 + n] = e
        self._u[self._r_x0 : self._r_x0 + n] = e
        F, nf, r1 = self.finite, len(self.finite), self._r_first
        up, low = self._box_first
        k = np.zeros(nf) if kick is None else kick[F] / self._half[F]
        self._u[r1 : r1 + nf] = up - np.maximum(k, 0.0)
        self._u[r1 + nf : r1 + 2 * nf] = low + np.minimum(k, 0.0)
        q = self._q
        q[iv : iv + m] = -self.W @ target
        xs = np.array(reference, float)
        self.iterations, plan = 0, None
        self._solved = True
        for _ in range(relinearizations):
            if self._linearize is not None:
                G, b = self._linearize(xs)
                k = self._constrained
                self._Ax[self._row_entries] = np.einsum("kri,kij->krj", G[k], self._row_maps)
                self._u[self._row_bounds] = b[k] - self._tightening
            xT = xs[-1]
            V = float(xT @ self.P @ xT)
            if not (V > 0.0 and math.isfinite(V)):
                xT = np.ones(n) * 1e-6
                V = float(xT @ self.P @ xT)
            p = xT * math.sqrt(self._shrink * self.c / V)  # on the boundary of S_{c'}
            g = self.P @ p / self.c  # row: gᵀx ≤ c'/c  ⇔  pᵀPx ≤ pᵀPp
            self._Ax[self._term_idx] = g
            self._u[self._r_term] = float(g @ p)
            self._solver.update(q=q, l=self._l, u=self._u, Ax=self._Ax)
            res = self._solver.solve(raise_error=False)
            self.iterations += int(res.info.iter)
            self.status = str(res.info.status)
            solved = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
            if res.info.status_val not in solved:
                break
            v = np.clip(res.x[iv : iv + N * m].reshape(N, m), self.ulo, self.uhi)
            plan = np.repeat(v, self.blocks, axis=0)
            ok, xs = verify(plan)
            if ok:
                return plan, True
        return plan, False
