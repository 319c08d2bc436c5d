"""The tabletop push task: the KUKA iiwa of :class:`~sim.envs.arm.ArmEnv` pushes the small cube across
the table to a target, under joint-torque control.

Scene as in :mod:`sim.envs.arm` (table top at world z = 0.625 m, the arm's fixed base on it at
(0, 0, 0.625)), with two differences: the arm keeps the URDF's inertias
(``URDF_USE_INERTIA_FROM_FILE``), so the simulated plant is exactly the rigid-body model Pinocchio reads
from the same file (:class:`policies.push_expert.ArmModel`; M(q) and g(q) agree to 1e-15), and a flat
green disc (visual only) marks the target. Each ``reset(seed=...)`` draws the cube's centre uniformly in
``start_region`` with a yaw in ``±start_yaw``, and the target uniformly in ``target_region`` (both in the
robot base frame, x and y, m); the default regions are 0.18 m to 0.30 m apart. The arm starts at rest
at ``q*`` (the goal posture, tool 0.2 m above the table) plus ±``initial_spread`` rad per joint.

Observation: :data:`policies.push_expert.OBS_NAMES` (27 entries, the layout is defined there), in the
robot base frame, whose origin is on the table top. ``info["state"]`` is the filter's 14-state
``[q, q̇]``. The filter (``configs/arm_push.yaml``) uses the rigid-body model of the same URDF in
acceleration coordinates (:mod:`filter.dynamics`, ``configs/kuka_iiwa.urdf`` is a copy of this file);
the one-point linearization at q*, ``configs/arm_push_model.json``, is written by
``python -m sim.envs.arm_push --out configs/arm_push_model.json`` (:func:`model_artifact`) for analysis.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.metadata
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pybullet as p
from numpy.typing import ArrayLike

from policies.push_expert import (
    OBS_CUBE_POSITION,
    OBS_CUBE_YAW,
    OBS_Q,
    OBS_QD,
    OBS_SIZE,
    OBS_TARGET,
    OBS_TOOL_ORIENTATION,
    OBS_TOOL_POSITION,
    TOOL_OFFSET,
    URDF,
    ArmModel,
)
from sim.envs.arm import BASE_POSITION, TABLE_POSITION, TORQUE_LIMITS, VELOCITY_LIMITS, ArmEnv
from sim.linearize import dumps
from sim.perturbations import Perturbation

__all__ = [
    "CUBE_HALF_SIZE",
    "MAX_EPISODE_STEPS",
    "Q_GOAL",
    "START_REGION",
    "SUCCESS_DISTANCE",
    "TARGET_REGION",
    "WORKSPACE",
    "ArmPushEnv",
    "model_artifact",
]

log = logging.getLogger(__name__)

Q_GOAL = (0.0, 0.8398, 0.0, -1.6353, 0.0, 0.6665, 0.0)
"""Goal posture q* (rad), where the push ends and the episode starts: the tool point 0.2 m above the
table at (0.56, 0) in the base frame, link 7 pointing straight down (damped least-squares IK on
:class:`~policies.push_expert.ArmModel`, rounded to 1e-4 rad)."""
START_REGION = ((0.50, 0.62), (-0.18, -0.10))
"""Cube start region: (x range, y range), m, base frame."""
TARGET_REGION = ((0.50, 0.62), (0.08, 0.16))
"""Target region: (x range, y range), m, base frame."""
WORKSPACE = ((0.25, 0.85), (-0.45, 0.45), (0.0, 0.6))
"""The tool point must stay in this box: (x, y, z) ranges, m, base frame (z from the table top)."""
CUBE_HALF_SIZE = 0.025
"""Half the edge of ``cube_small.urdf``, m."""
SUCCESS_DISTANCE = 0.02
"""Success: the cube centre within this horizontal distance of the target at the end, m."""
MAX_EPISODE_STEPS = 2400
"""Default episode length: 10 s at 240 Hz (the expert needs 6 to 10 s to push, return and settle)."""
MIN_TARGET_DISTANCE = 0.15
"""Start and target regions must be at least this far apart, m."""


class ArmPushEnv(ArmEnv):
    """Gymnasium id ``SafetyFilter/ArmPush-v0``: push the cube to the target, joint torques (N·m) as the
    action, within the same limits as :class:`~sim.envs.arm.ArmEnv`. Reward: −(cube to target, m).

    Violations per step (``info["violations"]``; ``info["unsafe"]`` is their OR): ``joint_position``
    (outside the URDF limits), ``joint_velocity`` (above ``velocity_limits``), ``joint_torque`` (the
    commanded torque beyond ``torque_limits``: the actuator clips it), ``link_below_table`` (the
    bounding box of an arm link reaches below the table surface), ``table_contact`` (the arm presses on
    the table with more than ``contact_force_limit`` N in total, normal force), ``workspace`` (the tool
    point outside ``workspace``). ``joint_position`` and ``link_below_table`` end the episode by default.
    Truncation after ``max_episode_steps`` (default 2400, 10 s). ``info`` adds ``cube_distance``
    (m, horizontal, cube centre to target), ``target`` (m, world), ``unsafe_steps`` (this episode so far)
    and, on the last step only (terminated or truncated), ``success``: the cube within
    ``SUCCESS_DISTANCE`` of the target and no unsafe step in the episode. Plus ArmEnv's
    ``cube_position``, ``cube_orientation``, ``position_margin`` and ``velocity_ratio``.
    """

    plant = "arm_push"
    default_terminate_on = ("joint_position", "link_below_table")
    camera = {"target": (0.45, 0.0, 0.7), "distance": 1.3, "yaw": 65.0, "pitch": -35.0}

    def __init__(
        self,
        *,
        q_goal: ArrayLike = Q_GOAL,
        torque_limits: ArrayLike = TORQUE_LIMITS,
        velocity_limits: ArrayLike = VELOCITY_LIMITS,
        start_region: Sequence[Sequence[float]] = START_REGION,
        target_region: Sequence[Sequence[float]] = TARGET_REGION,
        start_yaw: float = 0.2,
        workspace: Sequence[Sequence[float]] = WORKSPACE,
        contact_force_limit: float = 1.0,
        control_dt: float = 1.0 / 240.0,
        physics_substeps: int = 1,
        max_episode_steps: int | None = MAX_EPISODE_STEPS,
        initial_state: ArrayLike | None = None,
        initial_spread: float = 0.02,
        perturbations: Sequence[Perturbation] = (),
        terminate_on: Sequence[str] | None = None,
        render_mode: str | None = "rgb_array",
        render_size: tuple[int, int] = (320, 240),
    ) -> None:
        """Regions and workspace in m (base frame), ``start_yaw`` rad, ``contact_force_limit`` N; the rest
        as :class:`~sim.envs.arm.ArmEnv`."""
        self.start_region = np.array(start_region, dtype=float)
        self.target_region = np.array(target_region, dtype=float)
        self.workspace = np.array(workspace, dtype=float)
        if self.start_region.shape != (2, 2) or self.target_region.shape != (2, 2):
            raise ValueError("start_region and target_region need (x range, y range)")
        if self.workspace.shape != (3, 2):
            raise ValueError("workspace needs (x range, y range, z range)")
        if _region_gap(self.start_region, self.target_region) < MIN_TARGET_DISTANCE:
            raise ValueError(f"start and target regions must be at least {MIN_TARGET_DISTANCE} m apart")
        self.start_yaw = float(start_yaw)
        self.contact_force_limit = float(contact_force_limit)
        self._command = np.full(7, np.nan)
        self._target = self.target_region.mean(axis=1)
        self._unsafe_steps = 0
        super().__init__(
            q_goal=q_goal,
            torque_limits=torque_limits,
            velocity_limits=velocity_limits,
            control_dt=control_dt,
            physics_substeps=physics_substeps,
            max_episode_steps=max_episode_steps,
            initial_state=initial_state,
            initial_spread=initial_spread,
            perturbations=perturbations,
            terminate_on=terminate_on,
            render_mode=render_mode,
            render_size=render_size,
        )
        self.torque_limits = self.action_space.high.copy()
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(OBS_SIZE,), dtype=np.float64)
        self._base = np.array(BASE_POSITION)

    def _build_scene(self) -> tuple[int, list[int], list[int]]:
        self.table = p.loadURDF("table/table.urdf", TABLE_POSITION, physicsClientId=self._cid)
        body = p.loadURDF(
            self.urdf,
            BASE_POSITION,
            useFixedBase=True,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=self._cid,
        )
        start = np.r_[self.start_region.mean(axis=1), CUBE_HALF_SIZE] + BASE_POSITION
        self.cube = p.loadURDF("cube_small.urdf", start.tolist(), physicsClientId=self._cid)
        p.changeDynamics(self.cube, -1, lateralFriction=0.3, physicsClientId=self._cid)
        self._cube_nominal = p.getDynamicsInfo(self.cube, -1, physicsClientId=self._cid)[:3:2]
        marker = p.createVisualShape(
            p.GEOM_CYLINDER,
            radius=SUCCESS_DISTANCE,
            length=0.002,
            rgbaColor=[0.1, 0.8, 0.2, 1.0],
            physicsClientId=self._cid,
        )
        self.marker = p.createMultiBody(baseVisualShapeIndex=marker, physicsClientId=self._cid)
        joints = list(range(7))
        return body, joints, joints

    # -- Gymnasium API ------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the arm as :class:`~sim.envs.base.SafetyEnv` does, then place the cube and the target.
        ``options["cube"]`` (x, y, yaw in m, m, rad) and ``options["target"]`` (x, y, m), base frame,
        override the draws."""
        self._command = np.full(7, np.nan)
        self.set_payload_mass_scale(1.0)  # before the perturbations draw theirs (in the base reset)
        super().reset(seed=seed, options=options)
        options = options or {}
        rng = self.np_random
        lo, hi = self.start_region[:, 0], self.start_region[:, 1]
        cube = np.r_[rng.uniform(lo, hi), rng.uniform(-self.start_yaw, self.start_yaw)]
        target = rng.uniform(self.target_region[:, 0], self.target_region[:, 1])
        cube = np.asarray(options.get("cube", cube), dtype=float)
        self._target = np.asarray(options.get("target", target), dtype=float)
        if cube.shape != (3,) or self._target.shape != (2,):
            raise ValueError("options['cube'] needs (x, y, yaw) and options['target'] (x, y)")
        p.resetBasePositionAndOrientation(
            self.cube,
            (np.r_[cube[:2], CUBE_HALF_SIZE] + self._base).tolist(),
            p.getQuaternionFromEuler([0.0, 0.0, float(cube[2])]),
            physicsClientId=self._cid,
        )
        self._forget_cube_contacts()
        p.resetBasePositionAndOrientation(
            self.marker,
            (np.r_[self._target, 0.001] + self._base).tolist(),
            [0, 0, 0, 1],
            physicsClientId=self._cid,
        )
        self._unsafe_steps = 0
        violations = self._violations(self._state)
        nan = np.full(self.action_space.shape, np.nan)
        return self._observe(), {**self._info(nan, nan, False, violations), "unsafe_steps": 0}

    def step(self, action: ArrayLike) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._command = np.array(action, dtype=float).reshape(self.action_space.shape)
        obs, reward, terminated, truncated, info = super().step(action)
        self._unsafe_steps += info["unsafe"]
        info["unsafe_steps"] = self._unsafe_steps
        if terminated or truncated:
            info["success"] = bool(info["cube_distance"] <= SUCCESS_DISTANCE and self._unsafe_steps == 0)
        return obs, reward, terminated, truncated, info

    # -- SafetyEnv hooks ----------------------------------------------------------------------------
    def _checked_state(self, x: ArrayLike) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (len(self.state_names),) or not np.all(np.isfinite(x)):
            raise ValueError(
                f"initial_state must be {len(self.state_names)} finite numbers [q, q_dot], got {x}"
            )
        return x.copy()

    def _observe(self) -> np.ndarray:
        q, qd = self._unpack(self._state)
        tool, orientation = self._tool_pose()
        cube, cube_orientation = p.getBasePositionAndOrientation(self.cube, physicsClientId=self._cid)
        yaw = p.getEulerFromQuaternion(cube_orientation)[2]
        obs = np.empty(OBS_SIZE)
        obs[OBS_Q], obs[OBS_QD] = q, qd
        obs[OBS_TOOL_POSITION], obs[OBS_TOOL_ORIENTATION] = tool - self._base, orientation
        obs[OBS_CUBE_POSITION] = np.array(cube) - self._base
        obs[OBS_CUBE_YAW] = (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
        obs[OBS_TARGET] = self._target
        for pert in self.perturbations:
            obs = pert.filter_observation(obs)
        return obs

    def _violations(self, x: np.ndarray) -> dict[str, bool]:
        violations = super()._violations(x)
        contacts = p.getContactPoints(bodyA=self.body, bodyB=self.table, physicsClientId=self._cid)
        below = bool(self.link_heights().min() < 0.0)  # before _tool_pose (its forward kinematics)
        tool = self._tool_pose()[0] - self._base
        return {
            **violations,
            "joint_torque": bool(np.any(np.abs(self._command) > self.torque_limits)),
            "link_below_table": below,
            "table_contact": sum(c[9] for c in contacts if c[3] >= 0) > self.contact_force_limit,
            "workspace": bool(np.any((tool < self.workspace[:, 0]) | (tool > self.workspace[:, 1]))),
        }

    def link_heights(self, links: Sequence[int] | None = None) -> np.ndarray:
        """The lowest point of each arm link's bounding box above the table top at the current state, m
        (PyBullet's link indices: link j hangs on joint j + 1; default every moving link). Below 0 is
        ``link_below_table``."""
        links = self.joints if links is None else links
        bottoms = [p.getAABB(self.body, link, physicsClientId=self._cid)[0][2] for link in links]
        return np.array(bottoms) - self._base[2]

    def _reward(self, x: np.ndarray, u: np.ndarray) -> float:
        return -self._cube_distance()

    def _extra_info(self) -> dict[str, Any]:
        return {
            **super()._extra_info(),
            "cube_distance": self._cube_distance(),
            "target": np.append(self._target, 0.0) + self._base,
        }

    def _info(
        self, commanded: np.ndarray, applied: np.ndarray, invalid: bool, violations: dict[str, bool]
    ) -> dict[str, Any]:
        return {**super()._info(commanded, applied, invalid, violations), "unsafe": any(violations.values())}

    # -- internals ----------------------------------------------------------------------------------
    def _tool_pose(self) -> tuple[np.ndarray, tuple[float, ...]]:
        """The tool point (m, world) and link 7's orientation (quaternion xyzw)."""
        state = p.getLinkState(
            self.body, self.joints[-1], computeForwardKinematics=1, physicsClientId=self._cid
        )
        position, orientation = state[4], state[5]
        axis = np.array(p.getMatrixFromQuaternion(orientation)).reshape(3, 3)[:, 2]
        return np.array(position) + TOOL_OFFSET * axis, orientation

    def set_payload_mass_scale(self, scale: float) -> None:
        """Set the cube's mass and inertia to ``scale`` times the URDF's (0.1 kg nominal)."""
        mass, inertia = self._cube_nominal
        p.changeDynamics(
            self.cube,
            -1,
            mass=mass * scale,
            localInertiaDiagonal=[i * scale for i in inertia],
            physicsClientId=self._cid,
        )

    def _forget_cube_contacts(self) -> None:
        """Drop the cube's cached contacts (with their warm-start impulses), which ``restoreState`` keeps:
        one collision pass with the cube's collisions off. Without this, an episode depends on the last."""
        p.setCollisionFilterGroupMask(self.cube, -1, 0, 0, physicsClientId=self._cid)
        p.performCollisionDetection(physicsClientId=self._cid)
        p.setCollisionFilterGroupMask(self.cube, -1, 1, -1, physicsClientId=self._cid)

    def _cube_distance(self) -> float:
        cube = p.getBasePositionAndOrientation(self.cube, physicsClientId=self._cid)[0]
        return float(np.linalg.norm(np.array(cube[:2]) - self._base[:2] - self._target))


def _region_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between two axis-aligned rectangles ((x range), (y range)), m."""
    gaps = np.maximum(0.0, np.maximum(a[:, 0] - b[:, 1], b[:, 0] - a[:, 1]))
    return float(np.linalg.norm(gaps))


def model_artifact(q_goal: ArrayLike = Q_GOAL, dt: float = 1.0 / 240.0) -> dict[str, Any]:
    """The filter's model file for the push task (``configs/arm_push_model.json``): the continuous linear
    model of :meth:`policies.push_expert.ArmModel.linearization` at ``(q*, 0)``, u* = g(q*) (N·m),
    with the same keys as ``sim.linearize`` writes for ``configs/arm_model.json``."""
    arm = ArmModel()
    q_goal = np.asarray(q_goal, float)
    A, B = arm.linearization(q_goal)
    names = ArmEnv.state_names
    return {
        "generator": "sim.envs.arm_push",
        "plant": ArmPushEnv.plant,
        "method": (
            "Pinocchio rigid-body model of the URDF (inertias from the file, as the env loads it): "
            "A = [[0, I], [-M^-1 dg/dq, 0]], B = [[0], [M^-1]] at (q*, 0), dg/dq from "
            "computeGeneralizedGravityDerivatives. Deviation state x - x*, input u - u*; continuous-time."
        ),
        "dt": dt,
        "urdf": "kuka_iiwa/model.urdf",
        "urdf_sha256": hashlib.sha256(URDF.read_bytes()).hexdigest(),
        "pinocchio": importlib.metadata.version("pin"),
        "states": [{"name": n, "unit": u} for n, u in zip(names, ArmEnv.state_units, strict=True)],
        "inputs": [
            {"name": n, "unit": u} for n, u in zip(ArmEnv.input_names, ArmEnv.input_units, strict=True)
        ],
        "x_goal": np.r_[q_goal, np.zeros(7)].tolist(),
        "u_goal": arm.gravity(q_goal).tolist(),
        "A": A.tolist(),
        "B": B.tolist(),
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.envs.arm_push [--out FILE]``: write (or print) the push task's model file."""
    parser = argparse.ArgumentParser(prog="python -m sim.envs.arm_push", description=model_artifact.__doc__)
    parser.add_argument("--out", type=Path, help="write the JSON model here (default: print it)")
    args = parser.parse_args(argv)
    text = dumps(model_artifact())
    if args.out is None:
        print(text, end="")
    else:
        args.out.write_text(text)
        log.info("wrote %s", args.out)
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    raise SystemExit(main())
