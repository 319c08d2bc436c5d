"""The barrier condition's arithmetic, compiled (numba, nopython, cached on disk): shared by the
projection (:mod:`filter.projection`), the decision (:mod:`filter.kernels`) and :mod:`filter.barrier`.

The condition is ``q(ũ) = ũᵀGũ + 2gᵀũ + offset ≤ 0`` in deviation coordinates
(:mod:`filter.barrier`); along a segment it is a scalar quadratic, whose feasible end is found in
closed form (:func:`segment_root`, :func:`blend`). Plain IEEE arithmetic (no ``fastmath``): the
exactness checks compare values computed here.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["blend", "clip", "condition_value", "distance", "forms_tail", "segment_root"]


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
def clip(v: float, lo: float, hi: float) -> float:
    """``v`` clipped into ``[lo, hi]``."""
    return min(max(v, lo), hi)


@njit(cache=True)
def distance(a: np.ndarray, b: np.ndarray) -> float:
    """``‖a − b‖₂``."""
    acc = 0.0
    for i in range(a.shape[0]):
        acc += (a[i] - b[i]) ** 2
    return math.sqrt(acc)


@njit(cache=True)
def forms_tail(y: np.ndarray, m: int):
    """Views ``(Kx̃, g, r_lqr)`` of the end of the stacked forms ``y``."""
    k = y.shape[0] - 3 * m
    return y[k : k + m], y[k + m : k + 2 * m], y[k + 2 * m :]
