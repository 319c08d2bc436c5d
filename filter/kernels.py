"""The per-step decision of the filter, compiled (numba, nopython, cached on disk).

At these sizes (n ≲ 20 states, m ≲ 10 inputs) every numpy call costs about a microsecond of
dispatch whatever it computes, and a decision needs a hundred of them; one compiled call costs
about as much as a single numpy call and does a whole stage. So each stage of a decision is one
kernel over preallocated buffers: the stacked forms of the fast path, the start of the
projection, one SQP step between two QPs, and the exact finish. Plain IEEE arithmetic (no
``fastmath``): the exactness checks compare values computed here. Vectors are deviations from
the goal (``x̃``, ``ũ``); the condition is ``q(ũ) = ũᵀGũ + 2gᵀũ + offset ≤ 0`` (:mod:`filter.barrier`).

The projection (:mod:`filter.projection`) calls OSQP's C functions directly (:mod:`filter.qp` loads the
library and sets the solver up); the condition's arithmetic is :mod:`filter.condition`. The first use on
a machine compiles (a few seconds) and caches the machine code beside this file (or in
``NUMBA_CACHE_DIR``); later processes load it (~1 s). :func:`warm_up` does either when a filter is
constructed, so that no control step pays for it.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit

from .condition import blend, clip, condition_value, distance, forms_tail
from .decision import (
    MODE_CODES,
    NOT_RUN,
    R_BARRIER,
    R_CODE,
    R_CORRECTION,
    R_ITERS,
    R_MODE,
    R_NEXT,
    R_RAW_NEXT,
    R_REASON,
    REASON_CODES,
    RECORD_SIZE,
    Mode,
    Reason,
)
from .layout import (
    F_DEVIATION,
    F_FREE,
    F_LQR_NEXT,
    F_NEXT,
    F_VALUE,
    FORMS,
    K_ARRAYS,
    K_E,
    K_G,
    K_LIMITS,
    K_M,
    K_MEMORY,
    K_PARAMS,
    K_RATE,
    K_RECORD,
    K_W,
    K_WORK,
    K_Y,
    K_Z_GOAL,
    M_HAS_PREVIOUS,
    M_LATCHED,
    M_PREVIOUS,
    M_STREAK,
    P_BAND,
    P_DECAY,
    P_HYSTERESIS,
    P_LAMBDA_CAP,
    P_LEVEL,
    P_REFINEMENTS,
    P_SIZE,
    P_THRESHOLD2,
    QP_BOUNDS,
    QP_STATE,
    S_BOX_CHANGED,
    W_ROWS,
)
from .osqp_api import SOLVED
from .projection import project
from .qp import Projection

__all__ = ["MALFORMED", "OUTSIDE", "decide", "pack", "record_decision", "step_forms", "unpack", "warm_up"]

# codes as compile-time constants (filter.decision)
_PASS, _PROJECT, _FALLBACK = (MODE_CODES[mode] for mode in (Mode.PASS, Mode.PROJECT, Mode.FALLBACK))
_OK, _PROJECTED, _DEVIATION, _SOLVER_FAILURE, _HYSTERESIS = (
    REASON_CODES[r]
    for r in (Reason.OK, Reason.PROJECTED, Reason.DEVIATION, Reason.SOLVER_FAILURE, Reason.HYSTERESIS)
)
_N_MODES = len(MODE_CODES)
MALFORMED, OUTSIDE = -1, -2  # what decide leaves to its caller: a non-finite form; a state outside S


def pack(arrays: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """The kernel block of :func:`decide`'s float64 arrays (``arrays``, in the order ``K_*`` of
    :mod:`filter.layout`): ``(block, layout, views)``, ``block`` a copy of every array one after the
    other, ``layout[k] = [offset, rows, columns]`` (columns 0 for a vector) and ``views`` C-contiguous
    views of ``block`` shaped as ``arrays``, which the owner keeps in their place. :func:`unpack` gives
    the same views in compiled code."""
    if len(arrays) != K_ARRAYS or any(a.dtype != np.float64 or a.ndim not in (1, 2) for a in arrays):
        raise ValueError(f"pack takes the {K_ARRAYS} float64 vectors and matrices of filter.layout's K_*")
    block = np.empty(sum(a.size for a in arrays))
    layout = np.zeros((K_ARRAYS, 3), np.int64)
    views, offset = [], 0
    for k, a in enumerate(arrays):
        layout[k] = offset, a.shape[0], a.shape[1] if a.ndim == 2 else 0
        view = block[offset : offset + a.size].reshape(a.shape)
        view[...] = a
        views.append(view)
        offset += a.size
    return block, layout, tuple(views)


@njit(inline="always")
def _matrix(block, layout, k):
    offset, rows, columns = layout[k, 0], layout[k, 1], layout[k, 2]
    return block[offset : offset + rows * columns].reshape((rows, columns))


@njit(inline="always")
def _vector(block, layout, k):
    return block[layout[k, 0] : layout[k, 0] + layout[k, 1]]


@njit(cache=True)
def unpack(block, layout):
    """The views of a kernel block (:func:`pack`), in the order of :func:`decide`'s arguments: ``M,
    z_goal, G, W, E, limits, rate, params, memory, y, work, record``."""
    return (
        _matrix(block, layout, K_M), _vector(block, layout, K_Z_GOAL), _matrix(block, layout, K_G),
        _matrix(block, layout, K_W), _matrix(block, layout, K_E), _matrix(block, layout, K_LIMITS),
        _vector(block, layout, K_RATE), _vector(block, layout, K_PARAMS), _vector(block, layout, K_MEMORY),
        _vector(block, layout, K_Y), _matrix(block, layout, K_WORK), _vector(block, layout, K_RECORD),
    )  # fmt: skip


@njit(cache=True)
def step_forms(M: np.ndarray, z_goal: np.ndarray, x: np.ndarray, u: np.ndarray, lo, hi, y: np.ndarray):
    """The fast path: ``y ← M z`` with ``z = [x; u] − z_goal``, the quadratic forms, the box test.

    ``M`` stacks five quadratic forms (N rows each) over its linear rows (see
    :class:`filter.safety_filter.SafetyFilter`). Returns the five forms ``zᵀM_k z``, whether
    ``lo ≤ u ≤ hi`` (false for a NaN), and ``u_goal − y[5N : 5N + m]`` (the LQR command).
    """
    n, N, m = x.shape[0], z_goal.shape[0], u.shape[0]
    z = np.empty(N)
    for i in range(n):
        z[i] = x[i] - z_goal[i]
    for j in range(m):
        z[n + j] = u[j] - z_goal[n + j]
    for i in range(M.shape[0]):
        acc = 0.0
        for j in range(N):
            acc += M[i, j] * z[j]
        y[i] = acc
    f = np.zeros(FORMS)
    for k in range(FORMS):
        for j in range(N):
            f[k] += y[k * N + j] * z[j]
    inside = True
    u_lqr = np.empty(m)
    for j in range(m):
        if not (lo[j] <= u[j] <= hi[j]):
            inside = False
        u_lqr[j] = z_goal[n + j] - y[FORMS * N + j]
    return f[F_NEXT], f[F_VALUE], f[F_DEVIATION], f[F_LQR_NEXT], f[F_FREE], inside, u_lqr


@njit(cache=True)
def decide(qp, M, z_goal, G, W, E, limits, rate, params, memory, counts, y, work, x, u_pi, forced, record):
    """One decision of :class:`filter.safety_filter.SafetyFilter`, for finite ``x`` and ``u_π``.

    ``limits`` = ``[u_min; u_max]``; ``rate`` the rate limit (empty: none); ``params`` the
    filter's constants and ``memory`` what persists across decisions (layouts ``P_*`` and ``M_*``
    of :mod:`filter.layout`), ``counts`` the decisions per mode, then per reason.
    The box is the limits tightened by the rate limit around the previous
    command; then, in order: deviation → LQR (latches), hysteresis → LQR, the exact condition
    holds inside the box → pass, else the projection (:func:`project`; not solved → LQR).
    A ``forced`` reason code (≥ 0; an external one, e.g. a stale command) skips all that: the
    LQR command for that reason. Writes ``record`` (:mod:`filter.decision`) and returns the mode
    code; returns :data:`MALFORMED` (a non-finite form) or :data:`OUTSIDE` (``h(x) < 0``; h and
    the raw prediction are in ``record``) without deciding or changing anything.
    """
    n, m = x.shape[0], u_pi.shape[0]
    u_goal = z_goal[n:]
    lo, hi = limits[0].copy(), limits[1].copy()
    if rate.shape[0] > 0 and memory[M_HAS_PREVIOUS] != 0.0:
        for j in range(m):
            lo[j] = max(lo[j], memory[M_PREVIOUS + j] - rate[j])
            hi[j] = min(hi[j], memory[M_PREVIOUS + j] + rate[j])
    v_next, v, dev2, v_lqr, v_free, inside, u_lqr = step_forms(M, z_goal, x, u_pi, lo, hi, y)
    if not (math.isfinite(v) and math.isfinite(v_next) and math.isfinite(dev2)):
        return MALFORMED
    c = params[P_LEVEL]
    # V ≥ 0: a rounding-level negative value must not report h(x⁺) > c
    h, raw_next, lqr_next = c - v, c - max(v_next, 0.0), c - max(v_lqr, 0.0)
    record[R_BARRIER], record[R_RAW_NEXT] = h, raw_next
    if h < 0.0:
        return OUTSIDE
    bound = params[P_DECAY] * h + params[P_BAND]  # the condition: h(x⁺) ≥ bound
    rho = c - bound  # q(ũ) = V(x̃⁺) − ρ
    # inside S the LQR command u_lqr is unsaturated, by construction of the level: it is the fallback,
    # moved toward this step's rate-limited box as far as the condition allows
    u_fb, fb_next = u_lqr, lqr_next
    if rate.shape[0] > 0 and memory[M_HAS_PREVIOUS] != 0.0:
        u_fb, fb_next = _rate_limited(G, y, v_free - rho, bound, u_lqr, lo, hi, u_goal)
    if forced >= 0:
        return record_decision(
            memory, counts, record, _FALLBACK, forced, NOT_RUN, 0, u_fb, u_lqr, h, fb_next, math.nan,
            math.nan,
        )  # fmt: skip
    if dev2 > params[P_THRESHOLD2]:
        return _lqr_fallback(
            memory, counts, record, _DEVIATION, NOT_RUN, 0, u_fb, u_lqr, u_pi, h, fb_next, raw_next
        )
    if memory[M_LATCHED] != 0.0:
        memory[M_STREAK] += 1.0
        if memory[M_STREAK] <= params[P_HYSTERESIS]:
            return _lqr_fallback(
                memory, counts, record, _HYSTERESIS, NOT_RUN, 0, u_fb, u_lqr, u_pi, h, fb_next, raw_next
            )
        memory[M_LATCHED] = 0.0
    if inside and raw_next >= bound:
        return record_decision(
            memory, counts, record, _PASS, _OK, NOT_RUN, 0, u_pi, u_lqr, h, raw_next, raw_next, 0.0
        )
    du_pi, du_lo, du_hi = u_pi - u_goal, lo - u_goal, hi - u_goal
    if rate.shape[0] > 0:  # this step's box, in the QP too
        bounds, state = qp[QP_BOUNDS], qp[QP_STATE]
        bounds[0, :m] = du_lo
        bounds[1, :m] = du_hi
        state[S_BOX_CHANGED] = 1.0
    lam_cap, refinements = params[P_LAMBDA_CAP], int(params[P_REFINEMENTS])
    code, iters, u, q, dist = project(
        qp, G, W, E, y, du_pi, v_lqr - rho, v_free - rho, du_lo, du_hi, lam_cap, refinements, work, u_goal
    )
    if code != SOLVED:
        return _lqr_fallback(
            memory, counts, record, _SOLVER_FAILURE, code, iters, u_fb, u_lqr, u_pi, h, fb_next, raw_next
        )
    return record_decision(
        memory, counts, record, _PROJECT, _PROJECTED, code, iters, u, u_lqr, h, bound - q, raw_next, dist
    )


@njit(cache=True)
def _lqr_fallback(memory, counts, record, reason, code, iters, u, u_lqr, u_pi, h, nxt, raw_next):
    """Record ``u``, the (unsaturated, inside S) LQR command ``u_lqr`` or its rate-limited blend, as the
    fallback for ``reason``."""
    return record_decision(
        memory, counts, record, _FALLBACK, reason, code, iters, u, u_lqr, h, nxt, raw_next, distance(u, u_pi)
    )


@njit(cache=True)
def _rate_limited(G, y, offset, bound, u_lqr, lo, hi, u_goal):
    """The LQR command moved toward its clip into this step's box ``[lo, hi]`` (input limits tightened by
    the rate limit) as far as the condition ``q ≤ 0`` allows (:func:`blend`; the LQR command satisfies it
    in S). Returns the command and its predicted ``h(x⁺) = bound − q``."""
    m = u_lqr.shape[0]
    inside = u_lqr - u_goal
    target = np.empty(m)
    for j in range(m):
        target[j] = clip(u_lqr[j], lo[j], hi[j]) - u_goal[j]
    g = forms_tail(y, m)[1]
    du = blend(G, g, offset, inside, target)
    return u_goal + du, bound - condition_value(G, g, offset, du)


@njit(cache=True)
def record_decision(
    memory, counts, record, mode, reason, code, iters, u, u_lqr, h, nxt, raw_next, correction
):
    """Write a decision into ``record``, count it, remember its command (the rate limit's reference)
    and latch the hysteresis on a fallback other than a hysteresis one (:func:`decide`'s
    ``memory``, ``counts``). Returns ``mode``."""
    m = u.shape[0]
    record[R_MODE], record[R_REASON], record[R_CODE], record[R_ITERS] = mode, reason, code, iters
    record[R_BARRIER], record[R_NEXT], record[R_RAW_NEXT], record[R_CORRECTION] = h, nxt, raw_next, correction
    for j in range(m):
        record[RECORD_SIZE + j] = u[j]
        record[RECORD_SIZE + m + j] = u_lqr[j]
        memory[M_PREVIOUS + j] = u[j]
    memory[M_HAS_PREVIOUS] = 1.0
    if mode == _FALLBACK and reason != _HYSTERESIS:
        memory[M_LATCHED], memory[M_STREAK] = 1.0, 0.0
    counts[mode] += 1
    counts[_N_MODES + reason] += 1
    return mode


@functools.cache
def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, for the argument types the filter passes
    (C-contiguous float64 arrays, floats, a solver's ``data``), so that no
    control step pays for it. Once per process."""
    one, box = np.ones(1), (-np.ones(1), np.ones(1))  # a plant of one state and one input: N = n + m = 2
    rows = FORMS * 2 + 3  # the stacked forms and the linear rows Kx̃, g, r_lqr
    G, y, x = np.eye(1), np.zeros(rows), np.zeros(1)
    work = np.zeros((W_ROWS, 2))
    qp = Projection(G, G)  # referenced until the call returns: collecting it frees the solver
    memory, counts = np.zeros(M_PREVIOUS + 1), np.zeros(_N_MODES + len(REASON_CODES), np.int64)
    record = np.zeros(RECORD_SIZE + 2)
    decide(
        qp.data, np.zeros((rows, 2)), np.zeros(2), G, G, np.ones((3, 1)), np.vstack(box), np.zeros(0),
        np.zeros(P_SIZE), memory, counts, y, work, x, x.copy(), -1, record,
    )  # fmt: skip
    record_decision(memory, counts, record, _FALLBACK, _OK, NOT_RUN, 0, one, one, 0.0, 0.0, 0.0, 0.0)
