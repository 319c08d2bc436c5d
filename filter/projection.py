"""The exact projection of a command onto the barrier condition, compiled (numba, nopython, cached).

Sequential QPs on the Lagrangian's quadratic model and the linearized condition (OSQP's C functions,
called directly: :mod:`filter.qp` sets the solver up, :mod:`filter.osqp_api` declares them), started
at the closed-form projection onto the condition's ellipsoid (:func:`ellipsoid_projection`) and
finished by the exact check (:func:`sqp_finish`): a QP solution that satisfies the exact condition is
the exact projection, any other is pulled back along the segment toward the LQR command. The
argument is in :mod:`filter.safety_filter`'s docstring; :func:`project` is what
:func:`filter.kernels.decide` calls.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .condition import blend, clip, condition_value, distance, forms_tail, segment_root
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
    W_DUAL,
    W_LINEAR,
    W_POINT,
    W_RESIDUAL,
    W_ROW,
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

__all__ = ["ellipsoid_projection", "project", "qp_solve", "sqp_finish", "sqp_start", "sqp_step"]

_STEP_TOL = 1e-5  # SQP stop: W-norm step relative to the command, above OSQP's eps (1e-7) and its noise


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
    lam = lam_model if same else clip(lam_est, 0.0, lam_cap)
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
    Kx, g, r_lqr = forms_tail(y, m)  # ũ_lqr = −Kx̃
    d = ellipsoid_projection(E[:m], E[m : 2 * m], E[2 * m], g, q_free, du_pi)
    for i in range(m):
        d[i] = clip(d[i], lo[i], hi[i]) + Kx[i]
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
    g = forms_tail(y, m)[1]
    s = np.empty(m)
    for i in range(m):
        s[i] = clip(x_qp[i], lo[i], hi[i]) - p[i]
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
    Kx, g = forms_tail(y, m)[:2]
    du = blend(G, g, offset, -Kx, p) if condition_value(G, g, offset, p) > 0.0 else p
    return u_goal + du, condition_value(G, g, offset, du), distance(du, du_pi)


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
