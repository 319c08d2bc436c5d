"""The projection QP: one OSQP solver per filter, set up once, then updated and solved in place.

    min_ũ  ½ ũᵀ(W + 2λG)ũ + fᵀũ    s.t.   lo ≤ ũ ≤ hi,   aᵀũ ≤ b

in deviation coordinates, with ``m`` variables. :class:`filter.safety_filter.SafetyFilter` uses it
for the SQP steps of the exact projection: ``W + 2λG`` is the Lagrangian Hessian of the quadratic
barrier condition (``G = B_dᵀPB_d``), ``aᵀũ ≤ b`` its linearization. Both the upper triangle of the
Hessian and the constraint matrix ``[I; aᵀ]`` keep one sparsity pattern for the life of the solver:
they are dense with explicit (placeholder) entries at setup, and only their values change — and
only when they do: :func:`filter.kernels.qp_solve` updates the matrices (hence OSQP's
refactorization) only when λ or the row changed since the last solve, the box only when it was set
anew, ``q`` and the row's bound every solve.

**OSQP's C API, not its Python binding.** The binding costs 15–20 µs per solve in a control loop
(argument conversion, copies of the solution and of the info out, measured here), five times the
solve of these tiny QPs (3 µs on the cart-pole). The extension module in the osqp wheel exports
OSQP's C API; this module sets the solver up through it (ctypes, once) and the compiled kernels call
``osqp_update_data_vec`` / ``osqp_update_data_mat`` / ``osqp_warm_start`` / ``osqp_solve`` directly,
reading the solution and the status through arrays that view the solver's own memory. The structs
are those of OSQP 1.x's public header ``osqp_api_types.h`` as the wheel is built (32-bit
``OSQPInt``, double ``OSQPFloat``); :func:`check_abi` verifies the layout against OSQP's defaults
and a known solve before the first solver is set up, and refuses a build that differs.

Settings (:data:`SETTINGS`): ``eps_abs = eps_rel = 1e-7``, so that an active row is met to solver
precision (the exact check and blend afterwards absorb the rest); no polishing (it adds a
factorization); ``check_termination = 5`` because these QPs converge in tens of iterations and the
default 25 would dominate the cost; ``adaptive_rho_interval = 10``: ρ adapts every 10 iterations,
deterministically, and sooner than 25, which halved the iterations on the arm; ``max_iter = 2000``:
a rare QP needs hundreds of iterations, and stopping it at 400 left a feasible but suboptimal
command (12 000 random projections: 3 per 3 000 with 400, 1 per 12 000 with 2000); warm start on;
no slack variables (a large slack weight stalls ADMM).
"""

from __future__ import annotations

import ctypes
import functools
import weakref

import llvmlite.binding as llvm
import numpy as np
import osqp.ext_builtin

__all__ = ["INFINITY", "SETTINGS", "SOLVED", "Projection", "check_abi"]

LIBRARY = osqp.ext_builtin.__file__
llvm.load_library_permanently(LIBRARY)  # the compiled kernels resolve OSQP's functions by name
_lib = ctypes.CDLL(LIBRARY)

INFINITY = 1e30  # OSQP_INFTY
SOLVED = 1  # OSQP_SOLVED
SETTINGS = dict(
    eps_abs=1e-7,
    eps_rel=1e-7,
    polishing=0,
    check_termination=5,
    max_iter=2000,
    adaptive_rho_interval=10,
    warm_starting=1,
    verbose=0,
)

_Int, _Float, _Enum, _Ptr = ctypes.c_int32, ctypes.c_double, ctypes.c_int, ctypes.c_void_p


class _Settings(ctypes.Structure):
    _fields_ = [
        ("device", _Int),
        ("linsys_solver", _Enum),
        ("allocate_solution", _Int),
        ("verbose", _Int),
        ("profiler_level", _Int),
        ("warm_starting", _Int),
        ("scaling", _Int),
        ("polishing", _Int),
        ("rho", _Float),
        ("rho_is_vec", _Int),
        ("sigma", _Float),
        ("alpha", _Float),
        ("cg_max_iter", _Int),
        ("cg_tol_reduction", _Int),
        ("cg_tol_fraction", _Float),
        ("cg_precond", _Enum),
        ("adaptive_rho", _Int),
        ("adaptive_rho_interval", _Int),
        ("adaptive_rho_fraction", _Float),
        ("adaptive_rho_tolerance", _Float),
        ("max_iter", _Int),
        ("eps_abs", _Float),
        ("eps_rel", _Float),
        ("eps_prim_inf", _Float),
        ("eps_dual_inf", _Float),
        ("scaled_termination", _Int),
        ("check_termination", _Int),
        ("check_dualgap", _Int),
        ("time_limit", _Float),
        ("delta", _Float),
        ("polish_refine_iter", _Int),
    ]


class _Info(ctypes.Structure):
    _fields_ = [
        ("status", ctypes.c_char * 32),
        ("status_val", _Int),
        ("status_polish", _Int),
        ("obj_val", _Float),
        ("dual_obj_val", _Float),
        ("prim_res", _Float),
        ("dual_res", _Float),
        ("duality_gap", _Float),
        ("iter", _Int),
    ]


class _Solution(ctypes.Structure):
    _fields_ = [("x", ctypes.POINTER(_Float)), ("y", ctypes.POINTER(_Float))]


class _Solver(ctypes.Structure):
    _fields_ = [("settings", _Ptr), ("solution", ctypes.POINTER(_Solution)), ("info", ctypes.POINTER(_Info))]


class _Csc(ctypes.Structure):
    _fields_ = [
        ("m", _Int),
        ("n", _Int),
        ("p", _Ptr),
        ("i", _Ptr),
        ("x", _Ptr),
        ("nzmax", _Int),
        ("nz", _Int),
        ("owned", _Int),
    ]


_lib.osqp_set_default_settings.argtypes = [ctypes.POINTER(_Settings)]
_lib.osqp_set_default_settings.restype = None
_lib.osqp_setup.argtypes = [ctypes.POINTER(_Ptr), ctypes.POINTER(_Csc), _Ptr, ctypes.POINTER(_Csc)]
_lib.osqp_setup.argtypes += [_Ptr, _Ptr, _Int, _Int, ctypes.POINTER(_Settings)]
_lib.osqp_setup.restype = _Int
_lib.osqp_solve.argtypes = [_Ptr]
_lib.osqp_solve.restype = _Int
_lib.osqp_cleanup.argtypes = [_Ptr]
_lib.osqp_cleanup.restype = _Int
_lib.osqp_error_message.argtypes = [_Int]
_lib.osqp_error_message.restype = ctypes.c_char_p

# Where the kernels read the status and the iteration count, in 32-bit words of the info struct.
STATUS_WORD, ITER_WORD = _Info.status_val.offset // 4, _Info.iter.offset // 4


def _settings(overrides: dict) -> _Settings:
    s = _Settings()
    _lib.osqp_set_default_settings(ctypes.byref(s))
    names = {name for name, _ in _Settings._fields_}
    for key, value in {**SETTINGS, **overrides}.items():
        if key not in names:
            raise ValueError(f"unknown OSQP setting {key!r}")
        setattr(s, key, value)
    return s


def _csc(shape: tuple[int, int], x: np.ndarray, rows: np.ndarray, indptr: np.ndarray):
    """A CSC struct over the given arrays (returned too: they must outlive the setup call)."""
    arrays = (np.ascontiguousarray(x, dtype=float), rows.astype(np.int32), indptr.astype(np.int32))
    x, i, p = (a.ctypes.data for a in arrays)
    return _Csc(shape[0], shape[1], p, i, x, len(arrays[0]), -1, 0), arrays


def _setup(P: tuple, A: tuple, q, lo, hi, settings: _Settings) -> tuple[int, int]:
    """``osqp_setup`` with ``P`` (upper triangle) and ``A`` given as ``(shape, x, rows, indptr)`` in
    CSC; returns ``(error code, solver handle)``. Every array is referenced until the call returns
    (OSQP copies the data)."""
    (P_csc, _P_arrays), (A_csc, _A_arrays) = _csc(*P), _csc(*A)
    q, lo, hi = (np.ascontiguousarray(v, dtype=float) for v in (q, lo, hi))
    handle = _Ptr()
    rows, cols = A[0]
    code = _lib.osqp_setup(
        ctypes.byref(handle), ctypes.byref(P_csc), q.ctypes.data, ctypes.byref(A_csc),
        lo.ctypes.data, hi.ctypes.data, rows, cols, ctypes.byref(settings),
    )  # fmt: skip
    return code, handle.value


def _upper_pattern(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, indptr) of a dense upper triangle in CSC order: every entry stored, zeros too."""
    rows, cols = np.triu_indices(m)
    order = np.lexsort((rows, cols))  # by column, then row
    return rows[order], cols[order], np.concatenate([[0], np.cumsum(np.arange(1, m + 1))])


class Projection:
    """An OSQP solver with ``m`` variables, one box and one general row, Hessian ``W + 2λG``.

    ``settings`` override :data:`SETTINGS` (names of OSQP's C settings, e.g. ``max_iter``).
    ``data`` is what the kernels take of it (a plain tuple: numba unboxes one in a fraction of the
    time of a named one): ``(handle, hess, bounds, row_index, x, y, info, state)`` — ``hess``
    rows ``W`` and ``2G`` in the Hessian's CSC order, then the values last sent to OSQP;
    ``bounds`` the rows' bounds ``[lo, −∞; hi, b]``; ``row_index`` the positions of the row
    ``aᵀ`` among the constraint matrix's values; ``x``, ``y``, ``info`` views of the solver's
    solution and info; ``state = [λ in the solver, box changed, row in the solver (m)]``. The
    handle is valid while this object lives.
    """

    def __init__(self, W: np.ndarray, G: np.ndarray, **settings):
        check_abi()
        W, G = np.asarray(W, dtype=float), np.asarray(G, dtype=float)
        m = W.shape[0]
        self.m = m
        rows, cols, indptr = _upper_pattern(m)
        w_x = W[rows, cols]
        hess = np.vstack([w_x, 2.0 * G[rows, cols], w_x])
        # [I; aᵀ] with a = 1: column j holds (j, 1.0) then (m, a_j); the row's values at odd indices.
        a_rows = np.ravel(np.column_stack([np.arange(m), np.full(m, m)]))
        bounds = np.array([[-1.0] * m + [-INFINITY], [1.0] * m + [1.0]])
        code, handle = _setup(
            ((m, m), w_x, rows, indptr),
            ((m + 1, m), np.ones(2 * m), a_rows, np.arange(0, 2 * m + 1, 2)),
            np.zeros(m), bounds[0], bounds[1], _settings(settings),
        )  # fmt: skip
        if code != 0:
            raise ValueError(f"OSQP setup failed: {_lib.osqp_error_message(code).decode()}")
        self._finalizer = weakref.finalize(self, _lib.osqp_cleanup, handle)
        solver = _Solver.from_address(handle)
        self._info = solver.info.contents
        self.data = (
            handle,
            hess,
            bounds,
            np.arange(1, 2 * m, 2, dtype=np.int32),
            np.ctypeslib.as_array(solver.solution.contents.x, (m,)),
            np.ctypeslib.as_array(solver.solution.contents.y, (m + 1,)),
            np.ctypeslib.as_array(ctypes.cast(solver.info, ctypes.POINTER(_Int)), (ITER_WORD + 1,)),
            np.concatenate([[0.0, 0.0], np.ones(m)]),
        )
        self._state = self.data[-1]

    def box(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Set the (finite) box ``lo ≤ ũ ≤ hi`` for the solves that follow."""
        bounds = self.data[2]
        bounds[0, : self.m] = lo
        bounds[1, : self.m] = hi
        self._state[1] = 1.0

    def status(self, code: int) -> str:
        """The text of a code of :func:`filter.kernels.qp_solve`: OSQP's status of the last solve
        (e.g. ``solved inaccurate``, ``maximum iterations reached``) or the failed call's error."""
        if code < 0:
            return f"update rejected: {_lib.osqp_error_message(-code).decode()}"
        return self._info.status.decode()

    def close(self) -> None:
        """Free the solver now (also done when the object is collected)."""
        self._finalizer()


@functools.cache
def check_abi() -> None:
    """Refuse an osqp build whose C structs differ from the ones declared here.

    The settings' defaults must read back as OSQP 1.x documents them, and a one-variable QP
    (``min (u − 1)²`` s.t. ``u ≤ ½``) must report status, iterations and solution where expected.
    """
    s = _Settings()
    _lib.osqp_set_default_settings(ctypes.byref(s))
    expected = dict(rho=0.1, sigma=1e-6, alpha=1.6, max_iter=4000, eps_abs=1e-3, eps_prim_inf=1e-4,
                    check_termination=25, delta=1e-6, polish_refine_iter=3, allocate_solution=1)  # fmt: skip
    found = {k: getattr(s, k) for k in expected}
    if found != expected:
        raise ImportError(f"unsupported osqp build at {LIBRARY}: settings read back as {found}")
    s.verbose = 0
    P = ((1, 1), np.array([2.0]), np.array([0]), np.array([0, 1]))
    A = ((1, 1), np.array([1.0]), np.array([0]), np.array([0, 1]))
    code, handle = _setup(P, A, [-2.0], [-INFINITY], [0.5], s)
    if code != 0:
        raise ImportError(f"unsupported osqp build at {LIBRARY}: setup of a known QP failed")
    try:
        _lib.osqp_solve(handle)
        solver = _Solver.from_address(handle)
        info = solver.info.contents
        x, y = solver.solution.contents.x[0], solver.solution.contents.y[0]
        ok = info.status == b"solved" and info.status_val == SOLVED and 0 < info.iter <= 4000
        if not (ok and abs(x - 0.5) < 1e-3 and abs(y - 1.0) < 1e-2):
            raise ImportError(
                f"unsupported osqp build at {LIBRARY}: a known QP read back as status "
                f"{info.status!r}/{info.status_val}, {info.iter} iterations, x = {x}, y = {y}"
            )
    finally:
        _lib.osqp_cleanup(handle)
