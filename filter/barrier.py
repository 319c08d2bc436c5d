"""The LQR barrier: ``h(x) = c − x̃ᵀPx̃`` and its exact discrete-time condition.

**Level.** ``max_{x̃ᵀPx̃ ≤ c} aᵀx̃ = √(c · aᵀP⁻¹a)``, so the whole ellipsoid respects every linear limit
``|aᵢᵀx̃| ≤ bᵢ`` iff ``c ≤ minᵢ bᵢ² / (aᵢᵀP⁻¹aᵢ)``. Rows: the state box (``a = eᵢ``) and, because the
LQR law must stay admissible, the input box (``a = Kⱼᵀ``, ``b`` = distance from ``u*`` to the nearer
input limit). Inside S the LQR law is unsaturated and ``V`` decreases on the model, so S is invariant.

**Condition.** With ``x̃⁺ = A_d x̃ + B_d ũ`` the discrete CBF condition with a robustness band δ,
``h(x⁺) ≥ (1 − γ) h(x) + δc``, reads

    q(ũ) = ũᵀGũ + 2gᵀũ + s − ρ ≤ 0,   G = B_dᵀPB_d,  g = B_dᵀP A_d x̃,  s = x̃ᵀA_dᵀPA_d x̃,
                                       ρ = (γ − δ)c + (1 − γ) V(x̃),

a convex quadratic in ``ũ`` (an ellipsoid). The LQR command satisfies it strictly anywhere in S:
``h(x⁺) − (1 − γ)h(x) = γh(x) + x̃ᵀ(Q + KᵀRK)x̃ ≥ γ(c − V) + σV ≥ min(γ, σ) c > δc`` with σ the
smallest eigenvalue of ``P^-½(Q + KᵀRK)P^-½`` (the LQR's guaranteed decrease rate per step), which
makes the blend below exact — hence the design requires ``δ < min(γ, σ)``. The band keeps the
model's ``h`` at least ``δc`` above its decayed value, so a one-step model error below ``δc``
cannot take the true plant out of S.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .condition import blend, condition_value

__all__ = ["Barrier", "Condition", "Level", "admissible_level"]


@dataclass(frozen=True)
class Level:
    """The barrier level ``c = margin · c_max`` and the limit row that binds ``c_max``."""

    c: float
    c_max: float
    margin: float
    binding: str


def admissible_level(
    P: np.ndarray,
    K: np.ndarray,
    *,
    x_goal: np.ndarray,
    u_goal: np.ndarray,
    x_limits: tuple[np.ndarray, np.ndarray],
    u_limits: tuple[np.ndarray, np.ndarray],
    margin: float,
    state_names: list[str],
    input_names: list[str],
) -> Level:
    """The largest level whose ellipsoid respects every state and input limit, times ``margin``."""
    P_inv = np.linalg.inv(P)
    rows: list[tuple[float, str]] = []
    x_lo, x_hi = x_limits
    for i, name in enumerate(state_names):
        b = min(x_hi[i] - x_goal[i], x_goal[i] - x_lo[i])
        if np.isfinite(b):
            rows.append((b**2 / P_inv[i, i], f"state {name}"))
    u_lo, u_hi = u_limits
    for j, name in enumerate(input_names):
        b = min(u_hi[j] - u_goal[j], u_goal[j] - u_lo[j])
        a = K[j]
        rows.append((b**2 / float(a @ P_inv @ a), f"input {name} (through K)"))
    c_max, binding = min(rows)
    return Level(c=float(margin * c_max), c_max=float(c_max), margin=margin, binding=binding)


class Barrier:
    """The matrices of the discrete condition of ``h = c − x̃ᵀPx̃``, precomputed (``h`` itself is
    :meth:`filter.design.Design.barrier`)."""

    __slots__ = ("AtPA", "BtPA", "G", "band", "c", "gamma")

    def __init__(self, P: np.ndarray, A_d: np.ndarray, B_d: np.ndarray, c: float, gamma: float, delta: float):
        self.c, self.gamma, self.band = c, gamma, delta * c
        self.G = B_d.T @ P @ B_d
        self.BtPA = B_d.T @ P @ A_d
        self.AtPA = A_d.T @ P @ A_d

    def condition(self, e: np.ndarray, h: float) -> Condition:
        """The condition at deviation state ``e`` whose barrier value is ``h``."""
        rho = self.c - (1.0 - self.gamma) * h - self.band  # = (γ − δ)c + (1 − γ)V
        return Condition(self.G, self.BtPA.dot(e), float(e.dot(self.AtPA.dot(e))) - rho)


class Condition:
    """The exact discrete condition ``q(ũ) = ũᵀGũ + 2gᵀũ + offset ≤ 0`` at one state.

    The predicted barrier after applying ``ũ`` is ``h(x⁺) = (1 − γ) h(x) + δc − q(ũ)``.
    """

    __slots__ = ("G", "g", "offset")

    def __init__(self, G: np.ndarray, g: np.ndarray, offset: float):
        self.G, self.g, self.offset = G, g, offset

    def q(self, du: np.ndarray) -> float:
        """Constraint value: ``≤ 0`` iff ``du`` keeps ``h(x⁺) ≥ (1 − γ) h(x) + δc``."""
        return condition_value(self.G, self.g, self.offset, np.asarray(du, dtype=float))

    def blend(self, inside: np.ndarray, outside: np.ndarray) -> np.ndarray:
        """The point of segment ``[inside, outside]`` furthest from ``inside`` that satisfies q ≤ 0
        (``inside`` must): :func:`filter.condition.blend`."""
        return blend(
            self.G, self.g, self.offset, np.asarray(inside, dtype=float), np.asarray(outside, dtype=float)
        )
