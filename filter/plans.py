"""Compiled operations on a plan (a ``(T, m)`` array of deviation inputs on the control-period grid) of
the predictive engine (:mod:`filter.predictive`, whose docstring states what each one guarantees):
the model rollout and the exact verification (:func:`verify`), the predicted violation of a plan
(:func:`violation`), the saturated-LQR rollout (:func:`lqr_rollout`), the shifted backup
(:func:`shift`), the tracked backup (:func:`track`), the exact line search along the first input
(:func:`line_search`) and its candidate (:func:`blend_first`). Plain IEEE arithmetic, no fastmath:
a verification must mean the same on every machine.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .osqp_api import INFINITY as _INF  # a state limit at ±_INF is none

__all__ = ["blend_first", "line_search", "lqr_rollout", "shift", "track", "verify", "violation"]


@njit(cache=True)
def _step(A, B, x, u, out):
    n, m = B.shape
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += A[i, j] * x[j]
        for j in range(m):
            acc += B[i, j] * u[j]
        out[i] = acc


@njit(cache=True)
def _quad(P, e):
    """``eᵀPe`` for the already formed deviation ``e``."""
    n = e.shape[0]
    acc = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += P[i, j] * e[j]
        acc += e[i] * row
    return acc


@njit(cache=True)
def _dot(a, x):
    acc = 0.0
    for i in range(x.shape[0]):
        acc += a[i] * x[i]
    return acc


@njit(cache=True)
def verify(A, B, P, c, ulo, uhi, xlo, xhi, x0, plan, xs, H=None, h=None):
    """Roll ``plan`` (T × m) forward from ``x0`` on the model and check it (module docstring).

    ``xs`` ((T + 1) × n) receives the predicted states; ``H``, ``h`` ((r, n), (r,)) are the normalized
    state rows ``H x̃ ≤ h`` (None: none). Returns ``(ok, margin)``: ``margin`` is the worst normalized
    slack — inputs relative to their half-range, states to their tightened half-width (unbounded
    channels skipped), rows in their normalized units, the terminal test as ``(c − V) / c`` — and
    ``ok`` is True iff every test holds (then ``margin ≥ 0``). Non-finite data never verify."""
    T, m = plan.shape
    n = x0.shape[0]
    margin = math.inf
    ok = True
    for i in range(n):
        xs[0, i] = x0[i]
        if not math.isfinite(x0[i]):
            ok = False
    for k in range(T):
        for j in range(m):
            u = plan[k, j]
            half = 0.5 * (uhi[j] - ulo[j])
            s = min(u - ulo[j], uhi[j] - u)
            if not (s >= 0.0):  # also catches NaN
                ok = False
            margin = min(margin, s / half)
        _step(A, B, xs[k], plan[k], xs[k + 1])
        for i in range(n):
            v = xs[k + 1, i]
            if not math.isfinite(v):
                ok = False
                continue
            if xhi[i] < _INF:
                half = 0.5 * (xhi[i] - xlo[i])
                s = min(v - xlo[i], xhi[i] - v)
                if s < 0.0:
                    ok = False
                margin = min(margin, s / half)
        if H is not None:
            for r in range(H.shape[0]):
                s = h[r] - _dot(H[r], xs[k + 1])
                if not (s >= 0.0):
                    ok = False
                margin = min(margin, s)
    V = _quad(P, xs[T])
    s = (c - V) / c
    if not (s >= 0.0):
        ok = False
    margin = min(margin, s)
    if not ok:
        margin = min(margin, -0.0)
    return ok, margin


@njit(cache=True)
def violation(P, c, ulo, uhi, xlo, xhi, xs, plan, H=None, h=None):
    """Total predicted violation of a rollout ``xs`` of ``plan``: Σ over states j ≥ 1 and finite
    channels of the excess beyond the (tightened) limits relative to the half-width, and of the excess
    beyond the normalized state rows ``H x̃ ≤ h`` (None: none), plus the terminal excess
    ``max(0, V − c) / c`` (inputs are clipped by construction)."""
    T = plan.shape[0]
    n = xs.shape[1]
    total = 0.0
    for k in range(1, T + 1):
        for i in range(n):
            if xhi[i] < _INF:
                half = 0.5 * (xhi[i] - xlo[i])
                v = xs[k, i]
                total += (max(v - xhi[i], 0.0) + max(xlo[i] - v, 0.0)) / half
        if H is not None:
            for r in range(H.shape[0]):
                total += max(_dot(H[r], xs[k]) - h[r], 0.0)
    V = _quad(P, xs[T])
    total += max(V - c, 0.0) / c
    return total


@njit(cache=True)
def lqr_rollout(A, B, K, ulo, uhi, x0, plan, xs):
    """The saturated-LQR plan from ``x0``: ``ũ_j = clip(−K x̃_j)``, written into ``plan``, ``xs`` (the
    zero plan about the goal, :func:`track`ed)."""
    T, m = plan.shape
    track(A, B, K, ulo, uhi, x0, np.zeros((T, m)), np.zeros((T + 1, x0.shape[0])), plan, xs)


@njit(cache=True)
def shift(K, ulo, uhi, plan, xs):
    """The backup after applying ``plan[0]``: inputs 1 … T − 1, then the LQR input at x̃_T
    (unsaturated inside S; clipped only as a guard), in place."""
    T, m = plan.shape
    n = xs.shape[1]
    for k in range(T - 1):
        for j in range(m):
            plan[k, j] = plan[k + 1, j]
    for j in range(m):
        acc = 0.0
        for i in range(n):
            acc -= K[j, i] * xs[T, i]
        plan[T - 1, j] = min(max(acc, ulo[j]), uhi[j])


@njit(cache=True)
def track(A, B, K, ulo, uhi, x0, plan, xs_nom, out, xs):
    """The backup ``plan`` tracked from ``x0`` by the LQR feedback on the deviation from its nominal
    rollout ``xs_nom`` (``xs_nom[j + 1]`` the nominal state of ``plan[j]``, as :func:`shift` leaves
    them): ``ũ_j = clip(plan_j − K (x̃_j − x̂_j))``, written into ``out``, ``xs`` (module docstring)."""
    T, m = plan.shape
    n = x0.shape[0]
    for i in range(n):
        xs[0, i] = x0[i]
    for k in range(T):
        for j in range(m):
            acc = plan[k, j]
            for i in range(n):
                acc -= K[j, i] * (xs[k, i] - xs_nom[k + 1, i])
            out[k, j] = min(max(acc, ulo[j]), uhi[j])
        _step(A, B, xs[k], out[k], xs[k + 1])


@njit(cache=True)
def line_search(A, B, P, c, ulo, uhi, xlo, xhi, backup, xs_b, u_pi, s_buf, H=None, h=None):
    """The largest α ∈ [0, 1] for which ``(b_0 + α(ũ_π − b_0), backup tail)`` passes every test of
    :func:`verify` (with the normalized state rows ``H``, ``h``; None: none), in closed form (module
    docstring). ``xs_b``: the verified rollout of ``backup``."""
    T, m = backup.shape
    n = xs_b.shape[1]
    alpha = 1.0
    d = np.empty(m)
    for j in range(m):
        d[j] = u_pi[j] - backup[0, j]
        if d[j] > 0.0:
            alpha = min(alpha, (uhi[j] - backup[0, j]) / d[j])
        elif d[j] < 0.0:
            alpha = min(alpha, (ulo[j] - backup[0, j]) / d[j])
    # s_1 = B d, s_{k+1} = A s_k
    for i in range(n):
        acc = 0.0
        for j in range(m):
            acc += B[i, j] * d[j]
        s_buf[1, i] = acc
    for k in range(1, T + 1):
        if k > 1:
            for i in range(n):
                acc = 0.0
                for j in range(n):
                    acc += A[i, j] * s_buf[k - 1, j]
                s_buf[k, i] = acc
        for i in range(n):
            if xhi[i] < _INF:
                s = s_buf[k, i]
                if s > 0.0:
                    alpha = min(alpha, (xhi[i] - xs_b[k, i]) / s)
                elif s < 0.0:
                    alpha = min(alpha, (xlo[i] - xs_b[k, i]) / s)
        if H is not None:
            for r in range(H.shape[0]):
                s = _dot(H[r], s_buf[k])
                if s > 0.0:
                    alpha = min(alpha, (h[r] - _dot(H[r], xs_b[k])) / s)
    sT = s_buf[T]
    a = _quad(P, sT)
    b = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += P[i, j] * xs_b[T, j]
        b += sT[i] * row
    slack = c - _quad(P, xs_b[T])  # ≥ 0: the backup is verified
    if a > 0.0:
        den = b + math.sqrt(max(b * b + a * max(slack, 0.0), 0.0))
        if den > 0.0:
            alpha = min(alpha, max(slack, 0.0) / den)
    return max(alpha, 0.0)


@njit(cache=True)
def blend_first(backup, u_pi, alpha, out):
    """``out`` = backup with its first input moved to ``b_0 + α(ũ_π − b_0)``."""
    T, m = backup.shape
    for k in range(1, T):
        for j in range(m):
            out[k, j] = backup[k, j]
    for j in range(m):
        out[0, j] = backup[0, j] + alpha * (u_pi[j] - backup[0, j])
