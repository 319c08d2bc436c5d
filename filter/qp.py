"""The projection QP: one OSQP solver per filter, set up once, then updated and solved in place.

    min_ũ  ½ ũᵀ(W + 2λG)ũ + fᵀũ    s.t.   lo ≤ ũ ≤ hi,   aᵀũ ≤ b

in deviation coordinates, with ``m`` variables. :class:`filter.safety_filter.SafetyFilter` uses it
for the SQP steps of the exact projection: ``W + 2λG`` is the Lagrangian Hessian of the quadratic
barrier condition (``G = B_dᵀPB_d``), ``aᵀũ ≤ b`` its linearization. Both the upper triangle of the
Hessian and the constraint matrix ``[I; aᵀ]`` keep one sparsity pattern for the life of the solver:
they are dense with explicit (placeholder) entries at setup, and only their values change — and
only when they do: :func:`filter.projection.qp_solve` updates the matrices (hence OSQP's
refactorization) only when λ or the row changed since the last solve, the box only when it was set
anew, ``q`` and the row's bound every solve.

**OSQP's C API, not its Python binding** (:mod:`filter.osqp_api`). The binding costs 15–20 µs per
solve in a control loop (argument conversion, copies of the solution and of the info out, measured
here), five times the solve of these tiny QPs (3 µs on the cart-pole). This module sets the solver
up through the C API (once), and the compiled kernels update and solve it directly, reading the
solution and the status through arrays that view the solver's own memory.

Settings (:data:`~filter.osqp_api.SETTINGS`):
``eps_abs = eps_rel = 1e-7``, so that an active row is met to solver
precision (the exact check and blend afterwards absorb the rest); no polishing (it adds a
factorization); ``check_termination = 5`` because these QPs converge in tens of iterations and the
default 25 would dominate the cost; ``adaptive_rho_interval = 10``: ρ adapts every 10 iterations,
deterministically, and sooner than 25, which halved the iterations on the arm; ``max_iter = 2000``:
a rare QP needs hundreds of iterations, and stopping it at 400 left a feasible but suboptimal
command (12 000 random projections: 3 per 3 000 with 400, 1 per 12 000 with 2000); warm start on;
no slack variables (a large slack weight stalls ADMM).
"""

from __future__ import annotations

import weakref

import numpy as np

from . import osqp_api as api
from .layout import (
    QP_BOUNDS,
    QP_HANDLE,
    QP_HESSIAN,
    QP_INFO,
    QP_ROW_INDEX,
    QP_STATE,
    QP_X,
    QP_Y,
    S_BOX_CHANGED,
    S_LAMBDA,
    S_ROW,
)

__all__ = ["Projection"]


def _upper_pattern(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, indptr) of a dense upper triangle in CSC order: every entry stored, zeros too."""
    rows, cols = np.triu_indices(m)
    order = np.lexsort((rows, cols))  # by column, then row
    return rows[order], cols[order], np.concatenate([[0], np.cumsum(np.arange(1, m + 1))])


class Projection:
    """An OSQP solver with ``m`` variables, one box and one general row, Hessian ``W + 2λG``.

    ``settings`` override :data:`filter.osqp_api.SETTINGS` (names of OSQP's C settings, e.g. ``max_iter``).
    ``data`` is what the kernels take of it (a plain tuple: numba unboxes one in a fraction of the
    time of a named one), indexed by the ``QP_*`` names of :mod:`filter.layout` — ``hess``
    rows ``W`` and ``2G`` in the Hessian's CSC order, then the values last sent to OSQP;
    ``bounds`` the rows' bounds ``[lo, −∞; hi, b]``; ``row_index`` the positions of the row
    ``aᵀ`` among the constraint matrix's values; ``x``, ``y``, ``info`` views of the solver's
    solution and info; ``state = [λ in the solver, box changed, row in the solver (m)]``. The
    handle is valid while this object lives.
    """

    def __init__(self, W: np.ndarray, G: np.ndarray, **settings):
        api.check_abi()
        W, G = np.asarray(W, dtype=float), np.asarray(G, dtype=float)
        m = W.shape[0]
        self.m = m
        rows, cols, indptr = _upper_pattern(m)
        w_x = W[rows, cols]
        hess = np.vstack([w_x, 2.0 * G[rows, cols], w_x])
        # [I; aᵀ] with a = 1: column j holds (j, 1.0) then (m, a_j); the row's values at odd indices.
        a_rows = np.ravel(np.column_stack([np.arange(m), np.full(m, m)]))
        bounds = np.array([[-1.0] * m + [-api.INFINITY], [1.0] * m + [1.0]])
        code, handle = api.setup(
            ((m, m), w_x, rows, indptr),
            ((m + 1, m), np.ones(2 * m), a_rows, np.arange(0, 2 * m + 1, 2)),
            np.zeros(m), bounds[0], bounds[1], api.settings(settings),
        )  # fmt: skip
        if code != 0:
            raise ValueError(f"OSQP setup failed: {api.error_message(code)}")
        self._finalizer = weakref.finalize(self, api.cleanup, handle)
        x, y, words, self._info = api.solver_views(handle, m, m + 1)
        state = np.empty(S_ROW + m)
        state[S_LAMBDA], state[S_BOX_CHANGED], state[S_ROW:] = 0.0, 0.0, 1.0
        data: list = [None] * (QP_STATE + 1)
        data[QP_HANDLE], data[QP_HESSIAN], data[QP_BOUNDS] = handle, hess, bounds
        data[QP_ROW_INDEX] = np.arange(1, 2 * m, 2, dtype=np.int32)
        data[QP_X], data[QP_Y], data[QP_INFO], data[QP_STATE] = x, y, words, state
        self.data = tuple(data)
        self._state = state

    def box(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Set the (finite) box ``lo ≤ ũ ≤ hi`` for the solves that follow."""
        bounds = self.data[QP_BOUNDS]
        bounds[0, : self.m] = lo
        bounds[1, : self.m] = hi
        self._state[S_BOX_CHANGED] = 1.0

    def status(self, code: int) -> str:
        """The text of a code of :func:`filter.projection.qp_solve`: OSQP's status of the last solve
        (e.g. ``solved inaccurate``, ``maximum iterations reached``) or the failed call's error."""
        if code < 0:
            return f"update rejected: {api.error_message(-code)}"
        return self._info.status.decode()

    def close(self) -> None:
        """Free the solver now (also done when the object is collected)."""
        self._finalizer()
