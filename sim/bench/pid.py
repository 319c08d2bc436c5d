"""The PID baseline of the seed's comparison, and the tilt-recovery tests it is compared with LQR on.

:class:`PIDPolicy` is a cascaded cart-pole controller behind the :class:`policies.base.Policy`
protocol: an outer position PID turns the cart's position error into an angle set-point, an inner
angle PID turns the angle error into the cart force. Frames as in ``configs/cartpole.yaml``: ``x``
(m) along the rail, ``θ`` (rad) from upright, positive toward +x, force (N) along +x. To hold the
pole leaning at ``θ_ref`` the cart must accelerate toward the lean, so leaning toward the origin
brings the cart home: ``θ_ref = −(kp_x e + ki_x ∫e + kd_x ẋ)`` (the goal is x = 0), clipped to
``±theta_ref_max``; then ``F = kp_θ (θ − θ_ref) + ki_θ ∫(θ − θ_ref) + kd_θ θ̇``, clipped to the force
limit. Both integrators stop while their output is clipped (conditional anti-windup).

:func:`tilt_response` runs a controller on the PyBullet cart-pole from rest at a tilt;
:func:`compare` measures settling times and the largest recoverable tilt of PID and LQR on the
same plant and limits (``safety-bench pid``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from policies import LQRPolicy, Policy
from sim.bench.metrics import settling_time
from sim.envs.cartpole import CartPoleEnv

__all__ = [
    "ANGLE_BAND",
    "POSITION_BAND",
    "PIDGains",
    "PIDPolicy",
    "Response",
    "SEED_CLAIM",
    "compare",
    "largest_recoverable_tilt",
    "tilt_response",
]

log = logging.getLogger(__name__)

ANGLE_BAND = 0.01
"""Settled: |θ| ≤ 0.01 rad from then on."""
POSITION_BAND = 0.05
"""Fully settled: also |x| ≤ 0.05 m from then on."""
SEED_CLAIM = {"tilt_rad": 0.2, "pid_settle_s": (30.0, 60.0), "pid_fails_above_rad": 0.3, "lqr_settle_s": 2.0}
"""What the seed claims for independent PID loops and LQR (the comparison checks it)."""
COARSE = 0.05
"""The tilt grid of :func:`largest_recoverable_tilt`, rad."""
REFINE = 4
"""Bisections after the grid."""


@dataclass(frozen=True)
class PIDGains:
    """Hand-tuned gains (SI units), on the PyBullet cart-pole from a 0.2 rad tilt at ±10 N, by a handful of
    trial runs: inner loop ``kp_θ`` ∈ {40, 60, 80}, ``kd_θ`` ∈ {5, 10, 12} (5 rings, 40 is sluggish), then
    the outer loop ``kp_x`` ∈ {0.04, 0.08, 0.1, 0.15}, ``kd_x`` ∈ {0.08, 0.12, 0.15, 0.2}: the slower ones
    take 5–10 s to bring the cart home, 0.15 / 0.2 never settles (the loop is non-minimum-phase)."""

    kp_theta: float = 60.0  # N/rad
    ki_theta: float = 10.0  # N/(rad·s)
    kd_theta: float = 10.0  # N·s/rad
    kp_x: float = 0.1  # rad/m
    ki_x: float = 0.005  # rad/(m·s)
    kd_x: float = 0.15  # rad·s/m
    theta_ref_max: float = 0.15  # rad
    force_limit: float = 10.0  # N


class PIDPolicy:
    """Cascaded position → angle PID for the cart-pole (module docstring); ``act`` takes ``[x, ẋ, θ, θ̇]``."""

    def __init__(self, gains: PIDGains = PIDGains(), dt: float = 1.0 / 240.0, name: str = "pid") -> None:
        """``dt`` is the control period (s) the integrators advance by per call."""
        self.gains, self.dt, self.name = gains, dt, name
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Zero both integrators (deterministic: ``seed`` is unused)."""
        self._ix = 0.0
        self._itheta = 0.0

    def act(self, state: np.ndarray) -> np.ndarray:
        g = self.gains
        x, x_dot, theta, theta_dot = (float(v) for v in state)
        ref_raw = -(g.kp_x * x + g.ki_x * self._ix + g.kd_x * x_dot)
        ref = min(max(ref_raw, -g.theta_ref_max), g.theta_ref_max)
        if ref == ref_raw:
            self._ix += x * self.dt
        err = theta - ref
        force_raw = g.kp_theta * err + g.ki_theta * self._itheta + g.kd_theta * theta_dot
        force = min(max(force_raw, -g.force_limit), g.force_limit)
        if force == force_raw:
            self._itheta += err * self.dt
        return np.array([force])


@dataclass
class Response:
    """One tilt test: time (s), states (T+1 × 4), forces (T, N), and whether the pole fell or the cart
    left the track."""

    t: np.ndarray
    states: np.ndarray
    forces: np.ndarray
    failed: bool

    def settling(self) -> dict[str, float]:
        """Angle settling (|θ| ≤ ANGLE_BAND) and full settling (also |x| ≤ POSITION_BAND), s; inf if never."""
        if self.failed:
            return {"angle_s": math.inf, "full_s": math.inf}
        angle = settling_time(self.t, self.states[:, 2], ANGLE_BAND)
        full = max(angle, settling_time(self.t, self.states[:, 0], POSITION_BAND))
        return {"angle_s": angle, "full_s": full}

    def recovered(self) -> bool:
        """Stayed up and on the track and ends within the angle band."""
        return not self.failed and abs(self.states[-1, 2]) <= ANGLE_BAND

    def summary(self) -> dict[str, Any]:
        return {
            **self.settling(),
            "failed": self.failed,
            "peak_abs_x_m": float(np.max(np.abs(self.states[:, 0]))),
            "peak_abs_force_N": float(np.max(np.abs(self.forces))) if self.forces.size else 0.0,
        }


def tilt_response(
    policy: Policy, theta0: float, duration: float, force_limit: float = 10.0, env: CartPoleEnv | None = None
) -> Response:
    """Run ``policy`` on the PyBullet cart-pole from rest at tilt ``theta0`` (rad) for ``duration`` s with
    actuator limit ``force_limit`` (N); stop early if the pole falls or the cart leaves the track."""
    own = env is None
    env = CartPoleEnv(render_mode=None, force_limit=force_limit) if own else env
    try:
        x, info = env.reset(options={"initial_state": [0.0, 0.0, theta0, 0.0]})
        policy.reset(seed=0)
        states, forces, failed = [x], [], False
        for _ in range(round(duration / env.control_dt)):
            u = policy.act(x)
            x, _, terminated, _, info = env.step(u)
            states.append(x)
            forces.append(float(info["applied_action"][0]))
            if terminated:
                failed = True
                break
    finally:
        if own:
            env.close()
    states_a = np.array(states)
    return Response(np.arange(len(states_a)) * env.control_dt, states_a, np.array(forces), failed)


def largest_recoverable_tilt(
    policy: Policy, duration: float, env: CartPoleEnv, coarse: float = COARSE, refine: int = REFINE
) -> float:
    """The largest θ₀ (rad) such that every tilt on a ``coarse`` grid up to it recovers within ``duration``
    s (:meth:`Response.recovered`), refined by ``refine`` bisections between the last success and the
    first failure."""
    lo, hi = 0.0, None
    theta = coarse
    while theta < env.fall_angle:
        if not tilt_response(policy, theta, duration, env=env).recovered():
            hi = theta
            break
        lo, theta = theta, theta + coarse
    if hi is None:
        return lo
    for _ in range(refine):
        mid = (lo + hi) / 2
        if tilt_response(policy, mid, duration, env=env).recovered():
            lo = mid
        else:
            hi = mid
    return lo


def compare(
    config: str = "configs/cartpole.yaml",
    tilt: float = 0.2,
    settle_duration: float = 60.0,
    recover_duration: float = 30.0,
) -> dict[str, Any]:
    """PID versus the config's saturated LQR on the PyBullet cart-pole (its default force limit, track and
    fall angle, recorded in the result): the response from ``tilt`` rad over ``settle_duration`` s and
    the largest recoverable tilt within ``recover_duration`` s. Returns JSON-able results, including the
    two ``tilt`` responses (decimated)."""
    env = CartPoleEnv(render_mode=None)
    try:
        controllers: dict[str, Policy] = {"pid": PIDPolicy(dt=env.control_dt), "lqr": LQRPolicy(config)}
        out: dict[str, Any] = {
            "tilt_rad": tilt,
            "settle_duration_s": settle_duration,
            "recover_duration_s": recover_duration,
            "angle_band_rad": ANGLE_BAND,
            "position_band_m": POSITION_BAND,
            "force_limit_N": float(env.action_space.high[0]),
            "track_half_length_m": env.track_half_length,
            "fall_angle_rad": env.fall_angle,
            "grid_rad": COARSE,
            "bisections": REFINE,
            "seed_claim": SEED_CLAIM,
            "config": config,
            "pid_gains": asdict(controllers["pid"].gains),
            "controllers": {},
        }
        for name, policy in controllers.items():
            r = tilt_response(policy, tilt, settle_duration, env=env)
            largest = largest_recoverable_tilt(policy, recover_duration, env)
            log.info("%s: %s, largest recoverable tilt %.3f rad", name, r.settling(), largest)
            every = max(1, len(r.t) // 2000)
            out["controllers"][name] = {
                **r.summary(),
                "largest_recoverable_tilt_rad": largest,
                "trace": {
                    "t": r.t[::every].tolist(),
                    "x": r.states[::every, 0].tolist(),
                    "theta": r.states[::every, 2].tolist(),
                    "force": r.forces[::every].tolist(),
                },
            }
    finally:
        env.close()
    return out
