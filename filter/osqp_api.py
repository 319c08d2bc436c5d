"""OSQP's C API, declared once: the library, its structs (ctypes), its functions for ctypes and for the
compiled kernels (numba external functions), and the check that this build matches the declarations.

The osqp wheel's extension module exports OSQP's C API. :mod:`filter.qp` sets solvers up through it
(ctypes, once per solver), and :mod:`filter.kernels` calls ``osqp_update_data_vec``,
``osqp_update_data_mat``, ``osqp_warm_start`` and ``osqp_solve`` directly, resolved by name from this
library. The structs are those of ``osqp_api_types.h`` of the OSQP minor release this module was checked
against (:data:`CHECKED_VERSION`: 32-bit ``OSQPInt``, double ``OSQPFloat``). :func:`check_abi` refuses
another minor release, a build with other integer or float widths, settings whose field names differ
from the binding's own ``OSQPSettings``, and a build whose defaults or a known solve do not read back
where declared. The settings struct is allocated with headroom, so that a grown struct in a build that
slipped past the checks is never written past its buffer.
"""

from __future__ import annotations

import ctypes
import functools

import llvmlite.binding as llvm
import numpy as np
import osqp
import osqp.ext_builtin
from numba import types

__all__ = [
    "CHECKED_VERSION",
    "INFINITY",
    "ITER_WORD",
    "LIBRARY",
    "SETTINGS",
    "SOLVED",
    "STATUS_WORD",
    "check_abi",
    "cleanup",
    "error_message",
    "osqp_solve",
    "osqp_update_data_mat",
    "osqp_update_data_vec",
    "osqp_warm_start",
    "settings",
    "setup",
    "solve",
    "solver_views",
]

CHECKED_VERSION = (1, 1)  # the osqp minor release whose osqp_api_types.h the structs below copy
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
"""The project's solver settings (see :mod:`filter.qp` for why each differs from OSQP's default)."""

_HEADROOM = 512  # bytes beyond the declared settings struct, allocated and never read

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

# the fields of OSQPSettings that the Python binding does not expose
_UNEXPOSED = {"allocate_solution", "profiler_level"}


# OSQP's C API (osqp_api_functions.h); pointers as integers, OSQPInt is 32-bit (checked by filter.qp)
_i32, _ptr = types.int32, types.intp
osqp_solve = types.ExternalFunction("osqp_solve", _i32(_ptr))
osqp_warm_start = types.ExternalFunction("osqp_warm_start", _i32(_ptr, _ptr, _ptr))
osqp_update_data_vec = types.ExternalFunction("osqp_update_data_vec", _i32(_ptr, _ptr, _ptr, _ptr))
osqp_update_data_mat = types.ExternalFunction(
    "osqp_update_data_mat", _i32(_ptr, _ptr, _ptr, _i32, _ptr, _ptr, _i32)
)


def settings(overrides: dict | None = None) -> _Settings:
    """OSQP's default settings updated with :data:`SETTINGS` and ``overrides`` (names of the C settings)."""
    s = _Settings.from_buffer((ctypes.c_char * (ctypes.sizeof(_Settings) + _HEADROOM))())
    _lib.osqp_set_default_settings(ctypes.byref(s))
    names = {name for name, _ in _Settings._fields_}
    for key, value in {**SETTINGS, **(overrides or {})}.items():
        if key not in names:
            raise ValueError(f"unknown OSQP setting {key!r}")
        setattr(s, key, value)
    return s


def _csc(shape: tuple[int, int], x: np.ndarray, rows: np.ndarray, indptr: np.ndarray):
    """A CSC struct over the given arrays (returned too: they must outlive the setup call)."""
    arrays = (np.ascontiguousarray(x, dtype=float), rows.astype(np.int32), indptr.astype(np.int32))
    x, i, p = (a.ctypes.data for a in arrays)
    return _Csc(shape[0], shape[1], p, i, x, len(arrays[0]), -1, 0), arrays


def setup(P: tuple, A: tuple, q, lo, hi, settings: _Settings) -> tuple[int, int]:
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


def solver_views(handle: int, n: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, _Info]:
    """Views of a solver's own memory: primal solution (n), duals (m), the info struct's leading 32-bit
    words (status value at :data:`STATUS_WORD`, iterations at :data:`ITER_WORD`), and the info struct."""
    solver = _Solver.from_address(handle)
    x = np.ctypeslib.as_array(solver.solution.contents.x, (n,))
    y = np.ctypeslib.as_array(solver.solution.contents.y, (m,))
    words = np.ctypeslib.as_array(ctypes.cast(solver.info, ctypes.POINTER(_Int)), (ITER_WORD + 1,))
    return x, y, words, solver.info.contents


def solve(handle: int) -> int:
    """``osqp_solve``; returns its error code (0: it ran; the status is in the info struct)."""
    return _lib.osqp_solve(handle)


def cleanup(handle: int) -> int:
    """``osqp_cleanup``: free a solver."""
    return _lib.osqp_cleanup(handle)


def error_message(code: int) -> str:
    """OSQP's text of an error code."""
    return _lib.osqp_error_message(code).decode()


@functools.cache
def check_abi() -> None:
    """Refuse an osqp build whose C structs differ from the ones declared here.

    The release must be :data:`CHECKED_VERSION`'s minor, with 32-bit integers and double floats; the
    settings' field names must be the binding's own (``osqp.ext_builtin.OSQPSettings``); their defaults
    must read back as OSQP 1.x documents them, and a one-variable QP (``min (u − 1)²`` s.t. ``u ≤ ½``)
    must report status, iterations and solution where expected.
    """
    version = tuple(int(p) for p in osqp.__version__.split(".")[:2])
    if version != CHECKED_VERSION:
        raise ImportError(
            f"osqp {osqp.__version__} is installed; filter.osqp_api declares the C structs of osqp "
            f"{CHECKED_VERSION[0]}.{CHECKED_VERSION[1]}.x: pip install 'osqp>=1.1,<1.2'"
        )
    ext = osqp.ext_builtin
    if ext.OSQP_USE_LONG or ext.OSQP_USE_FLOAT:
        raise ImportError(
            f"unsupported osqp build at {LIBRARY}: 64-bit OSQPInt or single-precision OSQPFloat"
        )
    declared = {name for name, _ in _Settings._fields_} - _UNEXPOSED
    exposed = {name for name in dir(ext.OSQPSettings()) if not name.startswith("_")}
    if declared != exposed:
        raise ImportError(
            f"unsupported osqp build at {LIBRARY}: OSQPSettings fields differ from the declared ones "
            f"(declared only: {sorted(declared - exposed)}, binding only: {sorted(exposed - declared)})"
        )
    s = _Settings.from_buffer((ctypes.c_char * (ctypes.sizeof(_Settings) + _HEADROOM))())
    _lib.osqp_set_default_settings(ctypes.byref(s))
    expected = dict(rho=0.1, sigma=1e-6, alpha=1.6, max_iter=4000, eps_abs=1e-3, eps_prim_inf=1e-4,
                    check_termination=25, delta=1e-6, polish_refine_iter=3, allocate_solution=1)  # fmt: skip
    found = {k: getattr(s, k) for k in expected}
    if found != expected:
        raise ImportError(f"unsupported osqp build at {LIBRARY}: settings read back as {found}")
    s.verbose = 0
    P = ((1, 1), np.array([2.0]), np.array([0]), np.array([0, 1]))
    A = ((1, 1), np.array([1.0]), np.array([0]), np.array([0, 1]))
    code, handle = setup(P, A, [-2.0], [-INFINITY], [0.5], s)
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
