"""The seed's Q/R lab on the cart-pole (``safety-bench sweep``).

Weights as in the seed: ``Q = diag(1, 1, Q_θθ, 1)`` and ``R``, with ``Q_θθ ∈ {1, 10, 100, 1000}`` at
``R = 0.1``, then ``R ∈ {0.01, 0.1, 1, 10}`` at ``Q_θθ = 10`` (states in m, m/s, rad, rad/s; force in N).
For each: the discrete LQR gain of the cart-pole config's model (``dlqr`` at the 240 Hz control
period), the closed-loop eigenvalues (discrete, and their continuous equivalents ``ln λ / Δt``), and,
on the PyBullet cart-pole from rest at a 0.2 rad tilt with the *unsaturated* law ``u = −K x`` (the
actuator limit raised to 1 kN so the trade-off is visible; whether the force would have exceeded the
real ±10 N limit is reported), the peak cart displacement, the peak force and the settling time.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from filter import SafetyFilter
from filter.lqr import dlqr
from policies.base import resolve_config
from sim.bench.pid import ANGLE_BAND, POSITION_BAND, tilt_response
from sim.envs.cartpole import CartPoleEnv

__all__ = ["Q_BASE", "Q_THETA", "R_BASE", "R_VALUES", "LinearPolicy", "sweep"]

log = logging.getLogger(__name__)

Q_BASE = (1.0, 1.0, 10.0, 1.0)
"""Q = diag(Q_BASE) with Q[θ,θ] (index 2) replaced by the swept value (1/m², s²/m², 1/rad², s²/rad²)."""
R_BASE = 0.1
"""R (1/N²) while Q[θ,θ] is swept."""
Q_THETA = (1.0, 10.0, 100.0, 1000.0)
"""Q[θ,θ] values (1/rad²) at R = R_BASE."""
R_VALUES = (0.01, 0.1, 1.0, 10.0)
"""R values (1/N²) at Q[θ,θ] = Q_BASE[2]."""
UNLIMITED = 1000.0
"""The actuator limit of the sweep's plant, N (the real one is 10 N)."""


class LinearPolicy:
    """``u = −K x`` (no saturation but the plant's), behind the :class:`policies.base.Policy` protocol."""

    def __init__(self, K: np.ndarray, name: str = "lqr") -> None:
        self.K, self.name = np.asarray(K, dtype=float), name

    def reset(self, seed: int | None = None) -> None:
        """Stateless."""

    def act(self, state: np.ndarray) -> np.ndarray:
        return -self.K @ np.asarray(state, dtype=float)


def sweep(config: str = "configs/cartpole.yaml", tilt: float = 0.2, duration: float = 10.0) -> dict[str, Any]:
    """Run the lab; JSON-able rows, one per (Q_θθ, R) setting, plus the settings themselves."""
    design = SafetyFilter.from_config(resolve_config(config)).design
    settings = [(q, R_BASE, "Q") for q in Q_THETA] + [(Q_BASE[2], r, "R") for r in R_VALUES]
    real_limit = float(np.max(np.abs(design.u_max)))
    rows = []
    env = CartPoleEnv(render_mode=None, force_limit=UNLIMITED)
    try:
        for q_theta, r, varied in settings:
            Q, R = np.diag([*Q_BASE[:2], q_theta, *Q_BASE[3:]]), np.array([[r]])
            K, _, eig = dlqr(design.A_d, design.B_d, Q, R)
            resp = tilt_response(LinearPolicy(K), tilt, duration, force_limit=UNLIMITED, env=env)
            s = resp.summary()
            cont = np.log(eig.astype(complex)) / design.dt
            rows.append(
                {
                    "varied": varied,
                    "Q_theta": q_theta,
                    "R": r,
                    "K": K.ravel().tolist(),
                    "eig_discrete_abs": np.sort(np.abs(eig)).tolist(),
                    "eig_continuous": [
                        [float(z.real), float(z.imag)] for z in sorted(cont, key=lambda z: z.real)
                    ],
                    **s,
                    "exceeds_limit": s["peak_abs_force_N"] > real_limit,
                }
            )
            log.info("Q_theta=%g R=%g: K=%s %s", q_theta, r, K.round(2), s)
    finally:
        env.close()
    return {
        "tilt_rad": tilt,
        "duration_s": duration,
        "force_limit_N": UNLIMITED,
        "real_force_limit_N": real_limit,
        "Q_base": list(Q_BASE),
        "R_base": R_BASE,
        "angle_band_rad": ANGLE_BAND,
        "position_band_m": POSITION_BAND,
        "dt_s": design.dt,
        "rows": rows,
    }
