"""PyBullet KUKA iiwa 7-DoF arm (``pybullet_data/kuka_iiwa/model.urdf``) under joint-torque control,
mounted on a table (``table/table.urdf``) with a small cube (``cube_small.urdf``) on it.

World frame: z up; the table top (its only collision shape, 1.5 × 1 m) is at z = 0.625 m, centred at
(0.5, 0); the arm's fixed base sits on it at (0, 0, 0.625); the cube (5 cm, 0.1 kg, lateral friction
0.3 so it slides rather than tips) rests at (0.6, 0.25, 0.65), in reach. State / observation
``[q, q̇]`` (rad, rad/s; 14 entries, exactly the filter's state); the cube pose is in ``info``.
Action: the 7 absolute joint torques (N·m), gravity included, limited to ``torque_limits``.

Gravity is on; the default motors are off; the URDF joint damping (0.5, explicit and unstable at
240 Hz on joint 7) and the hidden link damping are zeroed. The plant is then the rigid-body dynamics
``M(q) q̈ + C(q, q̇) q̇ + g(q) = τ`` (inertias as PyBullet computes them from the collision meshes),
whose linearization at ``(q*, 0, g(q*))`` is ``configs/arm_model.json`` (``python -m sim.linearize arm``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pybullet as p
from numpy.typing import ArrayLike

from sim.envs.base import SafetyEnv
from sim.perturbations import Perturbation

__all__ = ["Q_GOAL", "TORQUE_LIMITS", "VELOCITY_LIMITS", "ArmEnv"]

Q_GOAL = (0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0)
"""Goal configuration q* (rad): the arm stands over the table, every link at least 0.14 m above it."""
TORQUE_LIMITS = (320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0)
"""Joint torque limits of the iiwa 14 (N·m); the URDF's 300 everywhere is not realistic."""
VELOCITY_LIMITS = (1.48, 1.48, 1.75, 1.31, 2.27, 2.36, 2.36)
"""Joint velocity limits of the iiwa 14 (rad/s), for the ``joint_velocity`` violation."""
BASE_POSITION = (0.0, 0.0, 0.625)
TABLE_POSITION = (0.5, 0.0, 0.0)
CUBE_POSITION = (0.6, 0.25, 0.65)


class ArmEnv(SafetyEnv):
    """Gymnasium id ``SafetyFilter/Arm-v0``. Task: reach and hold ``q*`` (reward ``−‖q − q*‖₂``, rad).

    Violations per step: ``joint_position`` (outside the URDF limits, which PyBullet does not
    enforce), ``joint_velocity`` (above ``VELOCITY_LIMITS``), ``table_contact`` (any arm link touching
    the table; the base resting on it does not count). By default ``joint_position`` and
    ``table_contact`` terminate the episode. Truncation: ``gymnasium.make`` gives 1200 steps (5 s).
    Initial state: ``initial_state`` kwarg, else q* plus uniform noise of ±``initial_spread`` rad
    on every joint, at rest (the default 0.01 rad keeps it inside the safe set of ``configs/arm.yaml``).
    ``info`` adds ``cube_position`` (m, world), ``cube_orientation`` (quaternion xyzw, world),
    ``position_margin`` (rad, min distance to a joint limit) and ``velocity_ratio`` (max |q̇_j| / limit_j).
    """

    plant = "arm"
    urdf = "kuka_iiwa/model.urdf"
    state_names = tuple(f"q{j}" for j in range(1, 8)) + tuple(f"q{j}_dot" for j in range(1, 8))
    state_units = ("rad",) * 7 + ("rad/s",) * 7
    input_names = tuple(f"tau{j}" for j in range(1, 8))
    input_units = ("N*m",) * 7
    default_terminate_on = ("joint_position", "table_contact")
    push_link = 6
    camera = {"target": (0.35, 0.0, 0.8), "distance": 2.0, "yaw": 50.0, "pitch": -25.0}

    def __init__(
        self,
        *,
        q_goal: ArrayLike = Q_GOAL,
        torque_limits: ArrayLike = TORQUE_LIMITS,
        velocity_limits: ArrayLike = VELOCITY_LIMITS,
        control_dt: float = 1.0 / 240.0,
        physics_substeps: int = 1,
        max_episode_steps: int | None = None,
        initial_state: ArrayLike | None = None,
        initial_spread: float = 0.01,
        perturbations: Sequence[Perturbation] = (),
        terminate_on: Sequence[str] | None = None,
        render_mode: str | None = "rgb_array",
        render_size: tuple[int, int] = (320, 240),
    ) -> None:
        """``q_goal`` rad; limits in N·m and rad/s; ``control_dt`` s split into ``physics_substeps``."""
        self.q_goal = np.array(q_goal, dtype=float)
        self.velocity_limits = np.array(velocity_limits, dtype=float)
        limits = np.array(torque_limits, dtype=float)
        if self.q_goal.shape != (7,) or limits.shape != (7,) or self.velocity_limits.shape != (7,):
            raise ValueError("q_goal, torque_limits and velocity_limits need 7 entries each")
        super().__init__(
            action_low=-limits,
            action_high=limits,
            initial_spread=np.r_[np.full(7, initial_spread), np.zeros(7)],
            control_dt=control_dt,
            physics_substeps=physics_substeps,
            max_episode_steps=max_episode_steps,
            initial_state=initial_state,
            perturbations=perturbations,
            terminate_on=terminate_on,
            render_mode=render_mode,
            render_size=render_size,
        )
        info = [p.getJointInfo(self.body, j, physicsClientId=self._cid) for j in self.joints]
        self.position_lower = np.array([i[8] for i in info])
        self.position_upper = np.array([i[9] for i in info])

    def _build_scene(self) -> tuple[int, list[int], list[int]]:
        self.table = p.loadURDF("table/table.urdf", TABLE_POSITION, physicsClientId=self._cid)
        body = p.loadURDF(self.urdf, BASE_POSITION, useFixedBase=True, physicsClientId=self._cid)
        self.cube = p.loadURDF("cube_small.urdf", CUBE_POSITION, physicsClientId=self._cid)
        p.changeDynamics(self.cube, -1, lateralFriction=0.3, physicsClientId=self._cid)
        joints = list(range(7))
        return body, joints, joints

    @property
    def x_goal(self) -> np.ndarray:
        return np.concatenate((self.q_goal, np.zeros(7)))

    def _pack(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return np.concatenate([q, qd])

    def _unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return x[:7], x[7:]

    def _violations(self, x: np.ndarray) -> dict[str, bool]:
        q, qd = x[:7], x[7:]
        contacts = p.getContactPoints(bodyA=self.body, bodyB=self.table, physicsClientId=self._cid)
        return {
            "joint_position": bool(np.any((q < self.position_lower) | (q > self.position_upper))),
            "joint_velocity": bool(np.any(np.abs(qd) > self.velocity_limits)),
            "table_contact": any(c[3] >= 0 for c in contacts),
        }

    def _reward(self, x: np.ndarray, u: np.ndarray) -> float:
        return -float(np.linalg.norm(x[:7] - self.q_goal))

    def _extra_info(self) -> dict[str, Any]:
        q, qd = self._state[:7], self._state[7:]
        pos, orn = p.getBasePositionAndOrientation(self.cube, physicsClientId=self._cid)
        return {
            "cube_position": np.array(pos),
            "cube_orientation": np.array(orn),
            "position_margin": float(np.min(np.minimum(q - self.position_lower, self.position_upper - q))),
            "velocity_ratio": float(np.max(np.abs(qd) / self.velocity_limits)),
        }
