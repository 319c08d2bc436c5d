"""PyBullet cart-pole (``pybullet_data/cartpole.urdf``) with a continuous force on the cart.

State / observation ``[x, ẋ, θ, θ̇]`` in m, m/s, rad, rad/s: ``x`` is the cart position along world
+x, ``θ`` the pole angle from upright (positive tips the pole toward +x, not wrapped). Action: the
horizontal force on the cart, N. PyBullet recomputes the inertias from the collision boxes, so the
plant is cart 1.0 kg, pole 0.1 kg with its centre of mass 0.5 m above the hinge and
I_com = 0.0083542 kg·m², g = 9.81 m/s²; the hidden 0.04 link damping is removed, so this is exactly
the analytic model of ``configs/cartpole.yaml`` (no friction).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pybullet as p
from numpy.typing import ArrayLike

from sim.envs.base import SafetyEnv
from sim.perturbations import Perturbation

__all__ = ["CartPoleEnv", "CartPoleTightEnv"]


class CartPoleEnv(SafetyEnv):
    """Gymnasium id ``SafetyFilter/CartPole-v0``.

    Terminates when the cart leaves the track (``|x| > track_half_length``, violation ``track``) or
    the pole falls (``|θ| > fall_angle``, violation ``pole_fell``); truncation: see
    :class:`~sim.envs.base.SafetyEnv` (``gymnasium.make``: 2400 steps, 10 s). Reward: 1 per step.
    Initial state: the ``initial_state`` kwarg, else uniform in ``±initial_spread`` around upright at
    rest (default ±0.05 in every channel's unit). ``info`` adds ``track_margin``
    (m, ``track_half_length − |x|``) and ``angle_margin`` (rad, ``fall_angle − |θ|``).
    """

    plant = "cartpole"
    urdf = "cartpole.urdf"
    state_names = ("x", "x_dot", "theta", "theta_dot")
    state_units = ("m", "m/s", "rad", "rad/s")
    input_names = ("force",)
    input_units = ("N",)
    default_terminate_on = ("track", "pole_fell")
    push_link = 1
    camera = {"target": (0.0, 0.0, 0.5), "distance": 3.0, "yaw": 0.0, "pitch": -10.0}

    def __init__(
        self,
        *,
        force_limit: float = 10.0,
        control_dt: float = 1.0 / 240.0,
        physics_substeps: int = 1,
        max_episode_steps: int | None = None,
        initial_state: ArrayLike | None = None,
        initial_spread: ArrayLike = 0.05,
        track_half_length: float = 2.4,
        fall_angle: float = 0.8,
        perturbations: Sequence[Perturbation] = (),
        terminate_on: Sequence[str] | None = None,
        render_mode: str | None = "rgb_array",
        render_size: tuple[int, int] = (320, 240),
    ) -> None:
        """``force_limit`` N; ``control_dt`` s per action, split into ``physics_substeps`` physics steps."""
        if not force_limit > 0:
            raise ValueError(f"force_limit must be > 0 N, got {force_limit}")
        self.track_half_length = float(track_half_length)
        self.fall_angle = float(fall_angle)
        super().__init__(
            action_low=[-force_limit],
            action_high=[force_limit],
            initial_spread=initial_spread,
            control_dt=control_dt,
            physics_substeps=physics_substeps,
            max_episode_steps=max_episode_steps,
            initial_state=initial_state,
            perturbations=perturbations,
            terminate_on=terminate_on,
            render_mode=render_mode,
            render_size=render_size,
        )

    def _build_scene(self) -> tuple[int, list[int], list[int]]:
        body = p.loadURDF(self.urdf, [0.0, 0.0, 0.0], physicsClientId=self._cid)
        return body, [0, 1], [0]

    @property
    def x_goal(self) -> np.ndarray:
        return np.zeros(4)

    def _pack(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return np.array([q[0], qd[0], q[1], qd[1]])

    def _unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return x[[0, 2]], x[[1, 3]]

    def _violations(self, x: np.ndarray) -> dict[str, bool]:
        return {
            "track": bool(abs(x[0]) > self.track_half_length),
            "pole_fell": bool(abs(x[2]) > self.fall_angle),
        }

    def _reward(self, x: np.ndarray, u: np.ndarray) -> float:
        return 1.0

    def _extra_info(self) -> dict[str, Any]:
        x = self._state
        return {
            "track_margin": self.track_half_length - abs(float(x[0])),
            "angle_margin": self.fall_angle - abs(float(x[2])),
        }


class CartPoleTightEnv(CartPoleEnv):
    """Gymnasium id ``SafetyFilter/CartPoleTight-v0``: the same cart-pole in the tight state box of
    ``configs/cartpole_tight.yaml`` (issue 14): ``|x| ≤ 1`` m (violation ``track``), ``|θ| ≤ 0.2`` rad
    (``pole_fell``), both ending the episode, and ``|ẋ| ≤ 1.5`` m/s (``cart_speed``) and
    ``|θ̇| ≤ 2`` rad/s (``pole_rate``), recorded."""

    speed_limit = 1.5  # m/s
    rate_limit = 2.0  # rad/s

    def __init__(self, *, track_half_length: float = 1.0, fall_angle: float = 0.2, **kwargs: Any) -> None:
        """The :class:`CartPoleEnv` options, with the tight box's defaults."""
        super().__init__(track_half_length=track_half_length, fall_angle=fall_angle, **kwargs)

    def _violations(self, x: np.ndarray) -> dict[str, bool]:
        return {
            **super()._violations(x),
            "cart_speed": bool(abs(x[1]) > self.speed_limit),
            "pole_rate": bool(abs(x[3]) > self.rate_limit),
        }
