"""The per-step arithmetic of the filter, compiled (numba, nopython, cached on disk).

At these sizes (n ≲ 20 states, m ≲ 10 inputs) every numpy call costs about a microsecond of
dispatch whatever it computes, and a decision needs a hundred of them; one compiled call costs
about as much as a single numpy call and does a whole stage. So each stage of a decision is one
kernel over preallocated buffers: the stacked forms of the fast path, the start of the
projection, one SQP step between two QPs, and the exact finish. Plain IEEE arithmetic (no
``fastmath``): the exactness checks compare values computed here. Vectors are deviations from
the goal (``x̃``, ``ũ``); the condition is ``q(ũ) = ũᵀGũ + 2gᵀũ + offset ≤ 0`` (:mod:`filter.barrier`).

The projection calls OSQP's C functions directly (:mod:`filter.qp` loads the library and sets
the solver up). The first use on a machine compiles (a few seconds) and caches the machine code
beside this file (or in ``NUMBA_CACHE_DIR``); later processes load it (~1 s). :func:`warm_up` does
either when a filter is constructed, so that no control step pays for it.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit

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
    W_DUAL,
    W_LINEAR,
    W_POINT,
    W_RESIDUAL,
    W_ROW,
    W_ROWS,
    W_WEIGHTED,
)
from .osqp_api import (
    INFINITY,
    ITER_WORD,
    SOLVED,
    STATUS_WORD,
    osqp_solve,
    osqp_update_data_mat,
    osqp_update_data_vec,
    osqp_warm_start,
)
from .qp import Projection

__all__ = [
    "MALFORMED",
    "OUTSIDE",
    "blend",
    "condition_value",
    "decide",
    "ellipsoid_projection",
    "project",
    "qp_solve",
    "record_decision",
    "segment_root",
    "step_forms",
    "warm_up",
]

# codes as compile-time constants (filter.decision)
_PASS, _PROJECT, _FALLBACK = (MODE_CODES[mode] for mode in (Mode.PASS, Mode.PROJECT, Mode.FALLBACK))
_OK, _PROJECTED, _DEVIATION, _SOLVER_FAILURE, _HYSTERESIS = (
    REASON_CODES[r]
    for r in (Reason.OK, Reason.PROJECTED, Reason.DEVIATION, Reason.SOLVER_FAILURE, Reason.HYSTERESIS)
)
_N_MODES = len(MODE_CODES)
MALFORMED, OUTSIDE = -1, -2  # what decide leaves to its caller: a non-finite form; a state outside S

_STEP_TOL = 1e-5  # SQP stop: W-norm step relative to the command, above OSQP's eps (1e-7) and its noise


@njit(cache=True)
def segment_root(a: float, b: float, c: float) -> float:
    """The largest ``t ∈ [0, 1]`` with ``a t² + b t + c ≤ 0``, for ``a ≥ 0`` and ``c ≤ 0`` (feasible at 0).

    The larger root of the convex quadratic, in the cancellation-free form.
    """
    if a + b + c <= 0.0:
        return 1.0
    if a <= 0.0:
        return min(max(-c / b, 0.0), 1.0)  # b > 0 here
    disc = math.sqrt(max(b * b - 4.0 * a * c, 0.0))
    t = (-2.0 * c) / (b + disc) if b > 0.0 else (disc - b) / (2.0 * a)
    return min(max(t, 0.0), 1.0)


@njit(cache=True)
def condition_value(G: np.ndarray, g: np.ndarray, offset: float, u: np.ndarray) -> float:
    """``q(u) = uᵀGu + 2gᵀu + offset``."""
    m = u.shape[0]
    acc = offset
    for i in range(m):
        gu = 2.0 * g[i]
        for j in range(m):
            gu += G[i, j] * u[j]
        acc += u[i] * gu
    return acc


@njit(cache=True)
def blend(G: np.ndarray, g: np.ndarray, offset: float, inside: np.ndarray, outside: np.ndarray) -> np.ndarray:
    """The point of segment ``[inside, outside]`` furthest from ``inside`` with ``q ≤ 0``.

    ``inside`` must satisfy the condition. Along ``inside + t d`` the condition is the scalar
    quadratic ``a t² + b t + q(inside) ≤ 0``; its larger root in closed form, then stepped back
    geometrically while rounding leaves the point outside.
    """
    m = inside.shape[0]
    d = outside - inside
    a = 0.0
    b = 0.0
    for i in range(m):
        Gd = 0.0
        for j in range(m):
            Gd += G[i, j] * d[j]
        a += d[i] * Gd
        b += 2.0 * (inside[i] * Gd + g[i] * d[i])
    t = segment_root(a, b, condition_value(G, g, offset, inside))
    u = inside + t * d
    shrink = 1e-12
    while t > 0.0 and condition_value(G, g, offset, u) > 0.0:
        t *= 1.0 - shrink
        shrink = min(10.0 * shrink, 1.0)
        u = inside + t * d
    return u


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
def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


@njit(cache=True)
def _row(g, lam_est, lam_model, lam_cap, q, p, r, Wu, f, a):
    """The next QP's data at point ``p`` (with ``r = Gp + g``, ``q = q(p)``): writes ``f`` and the
    unit row ``a`` (which holds the previous row); returns ``(λ of the model Hessian, |r|, b)``.

    The row is the linearization ``q(p) + 2rᵀ(ũ − p) ≤ 0`` scaled to a unit normal (none at the
    ellipsoid's centre, ``r = 0``); ``f = −Wũ_π − 2λGp`` so that ``½ũᵀ(W + 2λG)ũ + fᵀũ`` is the
    Lagrangian's quadratic model. Only the convergence rate depends on the model's λ (a fixed
    point of the SQP is a KKT point of the exact problem for any λ), and a new Hessian costs
    OSQP a refactorization: so λ is refreshed when the row changes (which refactors anyway) and
    the solver's ``lam_model`` kept when it does not — for one input the row is ±1 and the
    matrices stay as they are.
    """
    m = p.shape[0]
    rr = 0.0
    rp = 0.0
    for i in range(m):
        rr += r[i] * r[i]
        rp += r[i] * p[i]
    norm = math.sqrt(rr)
    same = True
    for i in range(m):
        ai = r[i] / norm if norm > 0.0 else 0.0
        same = same and ai == a[i]
        a[i] = ai
    lam = lam_model if same else _clip(lam_est, 0.0, lam_cap)
    for i in range(m):
        f[i] = 2.0 * lam * (g[i] - r[i]) - Wu[i]  # Gp = r − g
    b = (rp - 0.5 * q) / norm if norm > 0.0 else math.inf
    return lam, norm, b


@njit(cache=True)
def ellipsoid_projection(T, T_inv, sigma, g, offset, u):
    """The point of the ellipsoid ``q ≤ 0`` closest to ``u`` in the W-norm (the box ignored).

    With ``W = LLᵀ`` and ``L⁻¹GL⁻ᵀ = VΣVᵀ``, the change ``ũ = Tz`` (``T = L⁻ᵀV``, ``T⁻¹ = VᵀLᵀ``)
    makes the objective ``‖z − z_u‖²`` and the condition ``Σσᵢzᵢ² + 2g̃ᵀz + offset`` with
    ``g̃ = Tᵀg``. Stationarity of ``½‖z − z_u‖² + λq`` gives ``zᵢ(λ) = (z_uᵢ − 2λg̃ᵢ)/(1 + 2λσᵢ)``,
    and ``φ(λ) = q(z(λ))`` is convex and decreasing on ``λ ≥ 0`` (each term is ``σᵢ(zᵢ − cᵢ)²``
    plus a constant, with ``zᵢ − cᵢ ∝ 1/(1 + 2λσᵢ)``, or linear when ``σᵢ = 0``;
    ``φ' = −4Σ(σᵢzᵢ + g̃ᵢ)²/(1 + 2λσᵢ)``), so Newton from ``λ = 0`` rises monotonically to the
    root ``φ = 0``. Returns ``ũ`` (a new array; ``u`` itself when ``q(u) ≤ 0``).
    """
    m = u.shape[0]
    zu = np.zeros(m)
    gt = np.zeros(m)
    for i in range(m):
        for j in range(m):
            zu[i] += T_inv[i, j] * u[j]
            gt[i] += T[j, i] * g[j]
    z = zu.copy()
    lam = 0.0
    for _ in range(50):
        phi = offset
        dphi = 0.0
        for i in range(m):
            phi += z[i] * (sigma[i] * z[i] + 2.0 * gt[i])
            dphi -= 4.0 * (sigma[i] * z[i] + gt[i]) ** 2 / (1.0 + 2.0 * lam * sigma[i])
        if phi <= 0.0 or dphi >= 0.0:
            break
        step = -phi / dphi
        lam += step
        for i in range(m):
            z[i] = (zu[i] - 2.0 * lam * gt[i]) / (1.0 + 2.0 * lam * sigma[i])
        if step <= 1e-15 * lam:
            break
    v = np.zeros(m)
    for i in range(m):
        for j in range(m):
            v[i] += T[i, j] * z[j]
    return v


@njit(cache=True)
def sqp_start(G, W, E, y, du_pi, q_lqr, q_free, lo, hi, lam_model, lam_cap, p, r, Wu, f, a, dual):
    """The start of the projection and its first QP's data.

    ``y`` ends with ``[Kx̃; g; r_lqr]`` (:func:`step_forms`); ``E`` stacks ``T``, ``T⁻¹`` and
    ``σ`` (rows), which diagonalize the condition (:func:`ellipsoid_projection`). ``p`` ← the
    blend from the LQR command (``q(ũ_lqr) = q_lqr < 0``, ``Gũ_lqr + g = r_lqr``) toward the
    projection of the command onto the ellipsoid ``q ≤ 0`` (``q(0) = q_free``), clipped into the
    box — the exact solution when the box is inactive there, which the first QP then confirms
    (warm-started at it, ADMM stops at its first check); ``r ← Gp + g``; ``Wu ← Wũ_π``; first
    multiplier by least-squares stationarity ``W(p − ũ_π) + 2λr = 0`` (exact at that solution),
    and ``dual`` ← the QP's duals it implies (box rows 0, the row ``2λ|r|``). Returns ``(q(p),
    λ, |r|, b, tol²)`` where ``tol² = _STEP_TOL² (1 + ũ_πᵀWũ_π)`` is the squared W-norm of a step
    small enough to stop.
    """
    m = p.shape[0]
    Kx, g, r_lqr = _tail(y, m)  # ũ_lqr = −Kx̃
    d = ellipsoid_projection(E[:m], E[m : 2 * m], E[2 * m], g, q_free, du_pi)
    for i in range(m):
        d[i] = _clip(d[i], lo[i], hi[i]) + Kx[i]
    a2 = 0.0
    b1 = 0.0
    for i in range(m):
        Gd = 0.0
        for j in range(m):
            Gd += G[i, j] * d[j]
        r[i] = Gd  # r holds Gd until t is known
        a2 += d[i] * Gd
        b1 += 2.0 * d[i] * r_lqr[i]
    t = segment_root(a2, b1, q_lqr)  # q(ũ_lqr + t d) = q_lqr + b1 t + a2 t²
    for i in range(m):
        p[i] = t * d[i] - Kx[i]
        r[i] = r_lqr[i] + t * r[i]
    q = q_lqr + t * (b1 + a2 * t)
    num = 0.0
    rr = 0.0
    uWu = 0.0
    for i in range(m):
        wu = 0.0
        wp = 0.0
        for j in range(m):
            wu += W[i, j] * du_pi[j]
            wp += W[i, j] * p[j]
        Wu[i] = wu
        num += r[i] * (wp - wu)
        rr += r[i] * r[i]
        uWu += du_pi[i] * wu
    lam_est = -num / (2.0 * rr) if rr > 0.0 else 0.0
    lam, norm, b = _row(g, lam_est, lam_model, lam_cap, q, p, r, Wu, f, a)
    dual[:m] = 0.0
    dual[m] = 2.0 * max(lam_est, 0.0) * norm
    return q, lam, norm, b, _STEP_TOL**2 * (1.0 + uWu)


@njit(cache=True)
def sqp_step(G, W, y, x_qp, row_dual, norm, q, tol2, lo, hi, lam_model, lam_cap, p, r, Wu, f, a):
    """Take the QP's step from ``p`` (clipped into the box), and write the next QP's data.

    ``q`` and ``r`` follow the step ``s`` exactly, since ``q`` is quadratic: ``q(p + s) = q(p) +
    sᵀ(2r + Gs)``, ``r ← r + Gs``. The new multiplier is the row's dual over ``2|r|`` (the row
    is ``r/|r|``). Returns ``(q, λ, |r|, b, converged)``; converged when ``sᵀWs ≤ tol²``.
    """
    m = p.shape[0]
    g = _tail(y, m)[1]
    s = np.empty(m)
    for i in range(m):
        s[i] = _clip(x_qp[i], lo[i], hi[i]) - p[i]
    sWs = 0.0
    for i in range(m):
        Gs = 0.0
        Ws = 0.0
        for j in range(m):
            Gs += G[i, j] * s[j]
            Ws += W[i, j] * s[j]
        q += s[i] * (2.0 * r[i] + Gs)
        r[i] += Gs
        sWs += s[i] * Ws
    for i in range(m):
        p[i] += s[i]
    lam_est = row_dual / (2.0 * norm) if norm > 0.0 else 0.0
    lam, norm, b = _row(g, lam_est, lam_model, lam_cap, q, p, r, Wu, f, a)
    return q, lam, norm, b, sWs <= tol2


@njit(cache=True)
def sqp_finish(G, y, offset, p, du_pi, u_goal):
    """The exact check: ``p`` if ``q(p) ≤ 0`` (recomputed, not accumulated), else the blend from
    the LQR command toward it. Returns the command ``u_goal + ũ`` (a new array), ``q(ũ)`` and
    ``‖ũ − ũ_π‖₂``."""
    m = p.shape[0]
    Kx, g = _tail(y, m)[:2]
    du = blend(G, g, offset, -Kx, p) if condition_value(G, g, offset, p) > 0.0 else p
    return u_goal + du, condition_value(G, g, offset, du), _distance(du, du_pi)


@njit(cache=True)
def qp_solve(qp, lam, f, a, b, x0, y0, warm):
    """Solve the QP of :class:`filter.qp.Projection` (``qp`` is its ``data``) with multiplier
    ``lam``, linear term ``f`` and row ``aᵀũ ≤ b``, from ``(x0, y0)`` if ``warm`` (else from the
    last solution). Matrices are sent only when λ or the row changed.

    Returns ``(code, iterations)``: ``code`` is OSQP's status value (``SOLVED`` = 1), or minus
    its error code when a call failed (a rejected update: the solver then holds no valid
    problem, and its status is stale). The solution is in the views ``qp[QP_X]`` (primal) and
    ``qp[QP_Y]`` (duals).
    """
    handle, hess, bounds, row_index = qp[QP_HANDLE], qp[QP_HESSIAN], qp[QP_BOUNDS], qp[QP_ROW_INDEX]
    info, state = qp[QP_INFO], qp[QP_STATE]
    m = f.shape[0]
    bounds[1, m] = min(b, INFINITY)
    lower = bounds[0].ctypes.data if state[S_BOX_CHANGED] != 0.0 else 0
    error = osqp_update_data_vec(handle, f.ctypes.data, lower, bounds[1].ctypes.data)
    state[S_BOX_CHANGED] = 0.0
    changed = lam != state[S_LAMBDA]
    for i in range(m):
        if a[i] != state[S_ROW + i]:
            changed = True
            state[S_ROW + i] = a[i]
    if changed and error == 0:
        state[S_LAMBDA] = lam
        values = hess[2]
        for k in range(values.shape[0]):
            values[k] = hess[0, k] + lam * hess[1, k]
        error = osqp_update_data_mat(
            handle, values.ctypes.data, 0, values.shape[0], a.ctypes.data, row_index.ctypes.data, m
        )
    if warm and error == 0:  # after the updates: a matrix update rescales the stored iterate's problem
        error = osqp_warm_start(handle, x0.ctypes.data, y0.ctypes.data)
    if error == 0:
        error = osqp_solve(handle)
    if error != 0:
        state[S_LAMBDA] = math.nan  # the solver's data is not what state says: send everything next time
        state[S_BOX_CHANGED] = 1.0
        return -error, 0
    return info[STATUS_WORD], info[ITER_WORD]


@njit(cache=True)
def project(qp, G, W, E, y, du_pi, q_lqr, q_free, lo, hi, lam_cap, refinements, work, u_goal):
    """The exact projection: SQP start, at most ``refinements`` QPs, exact finish.

    ``q_lqr`` and ``q_free`` are ``q`` at the LQR command and at ``ũ = 0``; ``E`` diagonalizes the
    condition (:func:`sqp_start`); the rows of ``work`` (6 × (m + 1)) are the buffers ``p``,
    ``r``, ``Wũ_π``, ``f``, ``a`` (first m entries each) and the QP's duals (one array: numba
    unboxes each argument array separately). The first QP starts from the SQP's start point and
    multiplier; if it is not solved, nothing is returned; a later one that is not solved only
    ends the refinement (the point kept is checked like any other). Returns ``(code,
    iterations, command, q(ũ), ‖ũ − ũ_π‖₂)``: ``code`` is ``SOLVED`` or the first QP's code
    (:func:`qp_solve`), and the command ``u_goal`` when it is not solved.
    """
    m = work.shape[1] - 1
    p, r, Wu = work[W_POINT, :m], work[W_RESIDUAL, :m], work[W_WEIGHTED, :m]
    f, a, dual = work[W_LINEAR, :m], work[W_ROW, :m], work[W_DUAL]
    x_qp, y_qp, state = qp[QP_X], qp[QP_Y], qp[QP_STATE]
    q, lam, norm, b, tol2 = sqp_start(
        G, W, E, y, du_pi, q_lqr, q_free, lo, hi, state[S_LAMBDA], lam_cap, p, r, Wu, f, a, dual
    )
    iterations = 0
    for k in range(refinements):
        code, it = qp_solve(qp, lam, f, a, b, p, dual, k == 0)
        iterations += it
        if code != SOLVED:
            if k == 0:
                return code, iterations, u_goal.copy(), math.nan, math.nan
            break
        q, lam, norm, b, converged = sqp_step(
            G, W, y, x_qp, y_qp[m], norm, q, tol2, lo, hi, state[S_LAMBDA], lam_cap, p, r, Wu, f, a
        )
        if converged:
            break
    u, q, dist = sqp_finish(G, y, q_free, p, du_pi, u_goal)
    return SOLVED, iterations, u, q, dist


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
        memory, counts, record, _FALLBACK, reason, code, iters, u, u_lqr, h, nxt, raw_next, _distance(u, u_pi)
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
        target[j] = _clip(u_lqr[j], lo[j], hi[j]) - u_goal[j]
    g = _tail(y, m)[1]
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


@njit(cache=True)
def _distance(a: np.ndarray, b: np.ndarray) -> float:
    """``‖a − b‖₂``."""
    acc = 0.0
    for i in range(a.shape[0]):
        acc += (a[i] - b[i]) ** 2
    return math.sqrt(acc)


@njit(cache=True)
def _tail(y: np.ndarray, m: int):
    """Views ``(Kx̃, g, r_lqr)`` of the end of the stacked forms ``y``."""
    k = y.shape[0] - 3 * m
    return y[k : k + m], y[k + m : k + 2 * m], y[k + 2 * m :]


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
