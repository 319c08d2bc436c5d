"""The projection QP, set up once and updated in place every step (OSQP).

    min_ũ  ½ ũᵀ(W + 2λG)ũ + fᵀũ    s.t.   lo ≤ ũ ≤ hi,   aᵀũ ≤ b

in deviation coordinates, with ``m`` variables. :class:`filter.safety_filter.SafetyFilter` uses it
for the SQP steps of the exact projection: ``W + 2λG`` is the Lagrangian Hessian of the quadratic
barrier condition (``G = B_dᵀPB_d``), ``aᵀũ ≤ b`` its linearization. Both the upper triangle of the
Hessian and the constraint matrix ``[I; aᵀ]`` keep one sparsity pattern for the life of the solver:
they are dense with explicit (placeholder) entries at setup, and only their values change — and
only when they do: the matrices (hence OSQP's refactorization) are updated only when λ or the row
changed since the last solve, the box only when it was set anew; ``q`` and the row's bound every solve.

The calls go to the extension object under ``osqp.OSQP`` (``update_data_vec``, ``update_data_mat``,
``solve``): the Python wrapper's ``update()``/``solve()`` add ~20 µs of bookkeeping to each (a module
look-up per infinity clip, derivative caches, a namespace copy of the info), measured here, which is
more than the solve of these tiny problems. The box is finite (the input limits are).

Settings: ``eps_abs = eps_rel = 1e-7``, so that an active row is met to solver precision (the
exact check and blend afterwards absorb the rest); no polishing (it adds a factorization, and
OSQP 1.1 prints to stdout whenever it finds no active set); ``check_termination = 5``
because these QPs converge in tens of iterations and the default 25 would dominate the cost;
``adaptive_rho_interval = 10``: ρ adapts every 10 iterations, deterministically (OSQP's default
0 sets the interval from the measured setup time, so iteration counts would vary by machine),
and sooner than 25, which halved the iterations on the arm; ``max_iter = 2000``: a rare QP
needs hundreds of iterations, and stopping it at 400 left a feasible but suboptimal command
(12 000 random projections: 3 per 3 000 with 400, 1 per 12 000 with 2000); warm start on; no
slack variables (a large slack weight stalls ADMM).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp

__all__ = ["Projection", "QPResult"]

SETTINGS = dict(
    eps_abs=1e-7,
    eps_rel=1e-7,
    polishing=False,
    check_termination=5,
    max_iter=2000,
    adaptive_rho_interval=10,
    warm_starting=True,
    verbose=False,
)
_SOLVED = osqp.SolverStatus.OSQP_SOLVED


class QPResult(NamedTuple):
    """One solve: minimizer and the row's multiplier (None unless solved), status text, iterations."""

    du: np.ndarray | None
    row_dual: float | None
    status: str
    iterations: int


def _upper_pattern(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, indptr) of a dense upper triangle in CSC order: every entry stored, zeros too."""
    rows, cols = np.triu_indices(m)
    order = np.lexsort((rows, cols))  # by column, then row
    return rows[order], cols[order], np.concatenate([[0], np.cumsum(np.arange(1, m + 1))])


class Projection:
    """An OSQP problem with ``m`` variables, one box and one general row, Hessian ``W + 2λG``."""

    def __init__(self, W: np.ndarray, G: np.ndarray, **settings):
        W, G = np.asarray(W, dtype=float), np.asarray(G, dtype=float)
        m = W.shape[0]
        self.m = m
        rows, cols, indptr = _upper_pattern(m)
        self._w_x, self._2g_x = W[rows, cols], 2.0 * G[rows, cols]  # Hessian values: W_x + λ · 2G_x
        self._lam = 0.0
        self._solver = osqp.OSQP()
        # CSC of [I; aᵀ]: column j holds (j, 1.0) then (m, a_j); the row values sit at odd indices.
        indices = np.ravel(np.column_stack([np.arange(m), np.full(m, m)]))
        A = sp.csc_matrix((np.ones(2 * m), indices, np.arange(0, 2 * m + 1, 2)), shape=(m + 1, m))
        self._row_idx = np.arange(1, 2 * m, 2)
        self._row = [1.0] * m
        infinity = self._solver.constant("OSQP_INFTY")
        self._l = np.concatenate([-np.ones(m), [-infinity]])
        self._u = np.concatenate([np.ones(m), [1.0]])
        self._infinity = infinity
        self._box_changed = False
        P = sp.csc_matrix((self._w_x, rows, indptr), shape=(m, m))
        self._solver.setup(
            P=P, q=np.zeros(m), A=A, l=self._l.copy(), u=self._u.copy(), **{**SETTINGS, **settings}
        )
        self._ext = self._solver._solver  # the extension's OSQPSolver (see the module docstring)

    @property
    def lam(self) -> float:
        """The λ of the Hessian currently in the solver."""
        return self._lam

    def box(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Set the (finite) box ``lo ≤ ũ ≤ hi`` for the solves that follow."""
        self._l[: self.m] = lo
        self._u[: self.m] = hi
        self._box_changed = True

    def solve(
        self, lam: float, f: np.ndarray, a: np.ndarray, b: float, start: tuple | None = None
    ) -> QPResult:
        """Solve with multiplier ``lam ≥ 0``, linear term ``f`` and row ``aᵀũ ≤ b``, in the current box.

        ADMM starts from the last solution, or from ``start = (ũ, y)`` (primal, and duals of the
        box rows then the row) when given.
        """
        m, ext = self.m, self._ext
        if start is not None:
            ext.warm_start(x=start[0], y=start[1])
        self._u[m] = min(b, self._infinity)
        ext.update_data_vec(f, self._l if self._box_changed else None, self._u)  # (q, l, u)
        self._box_changed = False
        row = a.tolist()
        if lam != self._lam or row != self._row:
            self._lam, self._row = lam, row
            ext.update_data_mat(P_x=self._w_x + lam * self._2g_x, P_i=None, A_x=a, A_i=self._row_idx)
        ext.solve()
        info = ext.info
        if info.status_val != _SOLVED:
            return QPResult(None, None, info.status, info.iter)
        solution = ext.solution
        return QPResult(solution.x, solution.y[m], info.status, info.iter)
