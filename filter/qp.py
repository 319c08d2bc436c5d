"""The projection QP, set up once and updated in place every step (OSQP).

    min_ũ  ½ ũᵀHũ + fᵀũ    s.t.   lo ≤ ũ ≤ hi,   aᵀũ ≤ b

in deviation coordinates, with ``m`` variables. :class:`filter.safety_filter.SafetyFilter` uses it
for the SQP steps of the exact projection: ``H = W + 2λG`` (the Lagrangian Hessian of the
quadratic barrier condition), ``aᵀũ ≤ b`` its linearization. Both the upper triangle of ``H`` and
the constraint matrix ``[I; aᵀ]`` keep one sparsity pattern for the life of the solver: they are
dense with explicit (placeholder) entries at setup, and only their values change
(``update(Px=, Ax=, Ax_idx=)``), with ``q``, ``l``, ``u``.

The calls go to the extension object under ``osqp.OSQP`` (``update_data_vec``, ``update_data_mat``,
``solve``): the Python wrapper's ``update()``/``solve()`` add ~20 µs of bookkeeping to each (a module
look-up per infinity clip, derivative caches, a namespace copy of the info), measured here, which is
more than the solve of these tiny problems. Infinite bounds are clipped to ``OSQP_INFTY`` as the
wrapper would.

Settings: ``eps_abs = eps_rel = 1e-7``, so that an active row is met to solver precision (the
exact check and blend afterwards absorb the rest); no polishing (it adds a factorization, and
OSQP 1.1 prints to stdout whenever it finds no active set); ``check_termination = 5``
because these QPs converge in tens of iterations and the default 25 would dominate the cost;
``max_iter = 400``; warm start on; no slack variables (a large slack weight stalls ADMM).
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
    polishing=False,
    check_termination=5,
    max_iter=400,
    warm_starting=True,
    verbose=False,
)


@dataclass(frozen=True, slots=True)
class QPResult:
    """One solve: minimizer and the row's multiplier (None unless solved), status text, iterations."""

    du: np.ndarray | None
    row_dual: float | None
    status: str
    iterations: int


def _dense_upper_csc(M: np.ndarray) -> sp.csc_matrix:
    """The upper triangle of ``M`` with *every* entry stored, zeros included (a fixed pattern)."""
    m = M.shape[0]
    rows = np.concatenate([np.arange(j + 1) for j in range(m)])
    cols = np.concatenate([np.full(j + 1, j) for j in range(m)])
    indptr = np.concatenate([[0], np.cumsum(np.arange(1, m + 1))])
    return sp.csc_matrix((M[rows, cols], rows, indptr), shape=(m, m))


class Projection:
    """An OSQP problem with ``m`` variables, one box and one general row; Hessian ``W`` at setup."""

    def __init__(self, W: np.ndarray, **settings):
        W = np.asarray(W, dtype=float)
        m = W.shape[0]
        self.m = m
        rows, cols = np.triu_indices(m)
        order = np.lexsort((rows, cols))  # CSC order: by column, then row
        self._px_idx = rows[order] * m + cols[order]  # flat indices of H's upper triangle, in CSC order
        self._solver = osqp.OSQP()
        # CSC of [I; aᵀ]: column j holds (j, 1.0) then (m, a_j); the row values sit at odd indices.
        indices = np.ravel(np.column_stack([np.arange(m), np.full(m, m)]))
        A = sp.csc_matrix((np.ones(2 * m), indices, np.arange(0, 2 * m + 1, 2)), shape=(m + 1, m))
        self._row_idx = np.arange(1, 2 * m, 2)
        self._infinity = self._solver.constant("OSQP_INFTY")
        self._l = np.concatenate([-np.ones(m), [-self._infinity]])
        self._u = np.concatenate([np.ones(m), [1.0]])
        self._solver.setup(
            P=_dense_upper_csc(W),
            q=np.zeros(m),
            A=A,
            l=self._l.copy(),
            u=self._u.copy(),
            **{**SETTINGS, **settings},
        )
        self._ext = self._solver._solver  # the extension's OSQPSolver (see the module docstring)

    def solve(
        self, H: np.ndarray, f: np.ndarray, lo: np.ndarray, hi: np.ndarray, a: np.ndarray, b: float
    ) -> QPResult:
        """Solve with Hessian ``H`` (m×m, symmetric positive definite), linear term ``f``, box, row."""
        m, inf = self.m, self._infinity
        self._l[:m] = np.maximum(lo, -inf)
        self._u[:m] = np.minimum(hi, inf)
        self._u[m] = min(b, inf)
        ext = self._ext
        ext.update_data_vec(q=np.ascontiguousarray(f, dtype=float), l=self._l, u=self._u)
        ext.update_data_mat(P_x=H.ravel()[self._px_idx], P_i=None, A_x=a, A_i=self._row_idx)
        ext.solve()
        info = ext.info
        if info.status_val != osqp.SolverStatus.OSQP_SOLVED:
            return QPResult(None, None, info.status, int(info.iter))
        return QPResult(np.array(ext.solution.x), float(ext.solution.y[m]), info.status, int(info.iter))
