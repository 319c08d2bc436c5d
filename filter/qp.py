"""The projection QP, set up once and updated in place every step (OSQP).

    min_ũ  ½ (ũ − ũ_π)ᵀ W (ũ − ũ_π)    s.t.   ũ_lo ≤ ũ ≤ ũ_hi,   aᵀũ ≤ b

in deviation coordinates. The barrier row ``aᵀũ ≤ b`` is a tangent half-space of the exact
(quadratic) condition, supplied per solve; :class:`filter.safety_filter.SafetyFilter` makes the
result exact. The constraint matrix ``[I; aᵀ]`` keeps one sparsity pattern for the life of the
solver: the row is dense with placeholder non-zeros at setup, and only its values change
(``update(Ax=, Ax_idx=)``), with ``q``, ``l``, ``u``.

Settings: ``eps_abs = eps_rel = 1e-7`` and polishing, so that an active barrier row is met to
solver precision (the exact check and blend afterwards absorb the rest); ``check_termination = 5``
because these QPs converge in tens of iterations and the default 25 would dominate the cost;
``max_iter = 400``; warm start on; no slack variables at all (a large slack weight stalls ADMM).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

__all__ = ["Projection", "QPResult"]

SETTINGS = dict(
    eps_abs=1e-7,
    eps_rel=1e-7,
    polishing=True,
    check_termination=5,
    max_iter=400,
    warm_starting=True,
    verbose=False,
)


@dataclass(frozen=True, slots=True)
class QPResult:
    """One solve: the minimizer (None unless solved), OSQP's status text and iteration count."""

    du: np.ndarray | None
    status: str
    iterations: int


class Projection:
    """An OSQP problem for ``m`` inputs with metric ``W`` (m×m, positive definite)."""

    def __init__(self, W: np.ndarray, **settings):
        W = np.asarray(W, dtype=float)
        m = W.shape[0]
        self.m, self.W = m, W
        self._settings = {**SETTINGS, **settings}
        self._solver = osqp.OSQP()
        # CSC of [I; aᵀ]: column j holds (j, 1.0) then (m, a_j); the row values sit at odd indices.
        A = sp.csc_matrix(np.vstack([np.eye(m), np.ones((1, m))]))
        self._row_idx = np.arange(1, 2 * m, 2)
        self._l = np.concatenate([-np.ones(m), [-np.inf]])
        self._u = np.concatenate([np.ones(m), [1.0]])
        self._solver.setup(
            P=sp.triu(sp.csc_matrix(W), format="csc"),
            q=np.zeros(m),
            A=A,
            l=self._l.copy(),
            u=self._u.copy(),
            **self._settings,
        )

    def solve(self, du_pi: np.ndarray, lo: np.ndarray, hi: np.ndarray, a: np.ndarray, b: float) -> QPResult:
        """Solve for the target ``du_pi`` with box ``[lo, hi]`` and row ``aᵀũ ≤ b``."""
        m = self.m
        self._l[:m], self._u[:m], self._u[m] = lo, hi, b
        self._solver.update(q=-(self.W @ du_pi), l=self._l, u=self._u, Ax=a, Ax_idx=self._row_idx)
        res = self._solver.solve(raise_error=False)
        status = res.info.status
        solved = res.info.status_val == osqp.SolverStatus.OSQP_SOLVED
        return QPResult(du=np.array(res.x) if solved else None, status=status, iterations=int(res.info.iter))
