"""Plans from scratch as a linear program: the predictive filter's planner of last resort.

When no verified plan exists (a start outside S, a measured state that invalidated the backup) and
neither saturated LQR's rollout nor the planning QP (:mod:`filter.predictive`) verifies, a plan is
sought by an LP solved with HiGHS (simplex: exact vertices, no iteration budget to run out of, which
ADMM on the arm's 25 × 4-block QP often does). It is the rare path — once a plan verifies, the backup
and the line search carry the certificate from step to step in microseconds — so its cost (ms) is
paid at a start or after a disturbance, not every period.

**Condensed prediction.** With move blocking (``N`` free inputs ``v_b``, the first applied one
period, each later one held ``hold`` periods; ``T = 1 + (N − 1) hold``) every control-period state is
affine in the free inputs, ``x̃_j = Φ_j x̃_0 + Γ_j v`` (``j = 1 … T``), with ``Φ_{j+1} = A Φ_j`` and
``Γ_{j+1} = A Γ_j + B E_{b(j)}`` (``E_b`` selects block ``b``). The LP is

    min ‖v_0 − ũ_target‖₁   s.t.  v_b ∈ U,  x̃_j ∈ X ⊖ τ (every j, finite channels),
                                 |(Lᵀ x̃_T)_i| ≤ √(s c / n)   (P = LLᵀ),

the last an inner polytope of S (a cube in the coordinates where S is a ball of radius √c, inside
``S_{s c}``). With ``every_period=False`` the state rows are kept only at the ends of the blocks (a
quarter of the rows with hold 4: measured on the arm, 25 × 4 blocks, 0.10 s per LP instead of 0.55 s,
and 20 of 20 plans from the ±0.3 rad / ±1 rad/s box still verified on the whole grid). A solution is
only a candidate: the caller verifies it on the control-period grid.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CondensedLP"]


class CondensedLP:
    """The condensed prediction of one model, horizon and hold, and its planning LP.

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
        State rows at every control period (True) or only at the ends of the blocks.
    """

    def __init__(self, A, B, P, c, ulo, uhi, xlo, xhi, horizon: int, hold: int, *, every_period: bool = True):
        n, m = B.shape
        self.n, self.m, self.N = n, m, horizon
        self.T = T = 1 + (horizon - 1) * hold
        self.blocks = [1] + [hold] * (horizon - 1)
        block_of = np.repeat(np.arange(horizon), self.blocks)
        Phi, Gam = np.zeros((T, n, n)), np.zeros((T, n, horizon * m))
        Ph, Gm = np.eye(n), np.zeros((n, horizon * m))
        for j in range(T):
            Gm = A @ Gm
            b = block_of[j]
            Gm[:, b * m : (b + 1) * m] += B
            Ph = A @ Ph
            Phi[j], Gam[j] = Ph, Gm
        self.finite = F = np.flatnonzero(np.abs(xhi) < 1e29)
        steps = np.arange(T) if every_period else np.cumsum(self.blocks) - 1
        Phi, Gam = Phi[steps], Gam[steps]
        self._Lt = np.linalg.cholesky(P).T
        self.c = float(c)
        self._Phi_F = Phi[:, F, :].reshape(-1, n)
        self._Phi_T = self._Lt @ Phi[-1]
        rows = np.vstack([Gam[:, F, :].reshape(-1, horizon * m), self._Lt @ Gam[-1]])
        # [box and cube rows, upper then lower] over v, then the |v_0 − target| ≤ t rows over (v, t)
        first = np.zeros((m, horizon * m))
        first[:, :m] = np.eye(m)
        self._A_ub = np.block(
            [
                [rows, np.zeros((rows.shape[0], m))],
                [-rows, np.zeros((rows.shape[0], m))],
                [first, -np.eye(m)],
                [-first, -np.eye(m)],
            ]
        )
        self._xlo, self._xhi = np.tile(xlo[F], len(steps)), np.tile(xhi[F], len(steps))
        self._half = np.tile(0.5 * (xhi[F] - xlo[F]), len(steps))
        self._bounds = list(zip(np.tile(ulo, horizon), np.tile(uhi, horizon), strict=True))
        self._bounds += [(0.0, None)] * m

    def solve(
        self, x0: np.ndarray, target: np.ndarray, *, tightening: float = 0.0, shrink: float = 1.0
    ) -> np.ndarray | None:
        """The LP's plan from ``x0`` as a (T, m) control-period array, or None if it is infeasible.

        Parameters
        ----------
        x0 : ndarray, shape (n,)
            The deviation state.
        target : ndarray, shape (m,)
            The deviation input the first one should approach (the policy's, or zeros).
        tightening : float
            Fraction of each finite state limit's half-width kept free (a margin for the exact
            verification that follows).
        shrink : float
            The cube's level as a fraction of c (≤ 1).
        """
        from scipy.optimize import linprog

        m = self.m
        pf, pt = self._Phi_F @ x0, self._Phi_T @ x0
        hi = self._xhi - tightening * self._half - pf
        lo = self._xlo + tightening * self._half - pf
        r = np.full(self.n, np.sqrt(shrink * self.c / self.n))
        b = np.concatenate([hi, r - pt, -lo, r + pt, target, -target])
        cost = np.concatenate([np.zeros(self.N * m), np.ones(m)])
        res = linprog(cost, A_ub=self._A_ub, b_ub=b, bounds=self._bounds, method="highs")
        if res.status != 0:
            return None
        v = res.x[: self.N * m].reshape(self.N, m)
        return np.repeat(v, self.blocks, axis=0)
