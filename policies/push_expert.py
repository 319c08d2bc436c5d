"""The tabletop push task's observation layout, the arm's rigid-body model and its scripted expert.

**Observation** of ``SafetyFilter/ArmPush-v0`` (27 float64 entries, SI units; positions and orientations in
the robot *base frame*: axis-aligned with the world, origin at the base, which sits on the table top, so
the table surface is the plane z = 0):

=========================  =======  ============================================================
slice                      unit     content
=========================  =======  ============================================================
``OBS_Q`` 0:7              rad      joint angles q1…q7
``OBS_QD`` 7:14            rad/s    joint rates
``OBS_TOOL_POSITION``      m        the tool point (centre of link 7's flange face)
``OBS_TOOL_ORIENTATION``   –        link 7's orientation, unit quaternion (x, y, z, w)
``OBS_CUBE_POSITION``      m        the cube's centre
``OBS_CUBE_YAW`` 24        rad      the cube's yaw modulo its 90° symmetry, in [−π/4, π/4)
``OBS_TARGET`` 25:27       m        the target (x, y) on the table
=========================  =======  ============================================================

The environment (``sim.envs.arm_push``) imports this layout; ``policies/`` never imports ``sim/``.

**Expert** (:class:`PushExpert`): operational-space control on the Pinocchio model of the URDF the
environment simulates (``kuka_iiwa/model.urdf``, inertias from the file): a desired tool acceleration
(position and orientation, velocity-limited PD) mapped through the dynamically consistent pseudo-inverse
of the tool Jacobian, a joint posture in its null space, and ``τ = M(q) q̈ + C(q, q̇) q̇ + g(q)``. It is a
continuous function of the observation alone (no hidden phase, no switch), so a learner can imitate it:
smoothstep weights of the geometry blend flying to the pre-push point behind the cube (on the line
cube → target) and descending there, pushing along the line while steering the contact point against
lateral error, and, once the cube is at the target, lifting and returning to the config's goal posture
``q*`` in joint space. (A first version switched between these phases; a learner averaging its labels
across a switch stalled there.)
"""

from __future__ import annotations

import enum
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
import pybullet_data

from filter.dynamics import RigidBodyArm, symmetric

from .base import load_design

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from filter.design import Design

__all__ = [
    "OBS_CUBE_POSITION",
    "OBS_CUBE_YAW",
    "OBS_NAMES",
    "OBS_Q",
    "OBS_QD",
    "OBS_SIZE",
    "OBS_TARGET",
    "OBS_TOOL_ORIENTATION",
    "OBS_TOOL_POSITION",
    "OBS_UNITS",
    "TOOL_OFFSET",
    "URDF",
    "ArmModel",
    "Phase",
    "PushExpert",
]

log = logging.getLogger(__name__)

OBS_Q = slice(0, 7)
OBS_QD = slice(7, 14)
OBS_TOOL_POSITION = slice(14, 17)
OBS_TOOL_ORIENTATION = slice(17, 21)
OBS_CUBE_POSITION = slice(21, 24)
OBS_CUBE_YAW = 24
OBS_TARGET = slice(25, 27)
OBS_SIZE = 27
OBS_NAMES = (
    *(f"q{j}" for j in range(1, 8)),
    *(f"q{j}_dot" for j in range(1, 8)),
    "tool_x",
    "tool_y",
    "tool_z",
    "tool_qx",
    "tool_qy",
    "tool_qz",
    "tool_qw",
    "cube_x",
    "cube_y",
    "cube_z",
    "cube_yaw",
    "target_x",
    "target_y",
)
"""Observation channel names, in order."""
OBS_UNITS = ("rad",) * 7 + ("rad/s",) * 7 + ("m",) * 3 + ("1",) * 4 + ("m",) * 3 + ("rad",) + ("m",) * 2
"""Observation channel units, in order."""

URDF = Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf"
"""The arm's URDF (pybullet_data's KUKA iiwa)."""
TOOL_LINK = "lbr_iiwa_link_7"
TOOL_OFFSET = 0.045
"""The tool point: the centre of link 7's flange face, this far along link 7's z axis (m)."""


class ArmModel(RigidBodyArm):
    """The iiwa's rigid-body model (:class:`filter.dynamics.RigidBodyArm` of the URDF, robot base frame)
    with a ``tool`` frame at :data:`TOOL_OFFSET` on link 7, and what operational-space control needs of
    it. Joint order q1…q7; SI units.
    """

    def __init__(self, urdf: str | Path = URDF) -> None:
        super().__init__(urdf)
        parent = self.model.frames[self.model.getFrameId(TOOL_LINK)]
        placement = parent.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, TOOL_OFFSET]))
        self.tool = self.model.addFrame(
            pin.Frame("tool", parent.parentJoint, self.model.getFrameId(TOOL_LINK), placement, pin.OP_FRAME)
        )
        self.data = self.model.createData()

    def tool_pose(self, q: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """The tool point (m) and link 7's rotation matrix, base frame."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        frame = self.data.oMf[self.tool]
        return frame.translation.copy(), frame.rotation.copy()

    def dynamics(
        self, q: ArrayLike, qd: ArrayLike
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Everything operational-space control needs at (q, q̇): M (kg·m²), the bias torque
        C(q, q̇) q̇ + g(q) (N·m), the tool's 6 × 7 Jacobian (linear rows first, base-frame axes), the
        tool point (m) and link 7's rotation."""
        q, qd = np.asarray(q, float), np.asarray(qd, float)
        pin.computeAllTerms(self.model, self.data, q, qd)
        pin.updateFramePlacements(self.model, self.data)
        M = symmetric(self.data.M)
        J = pin.getFrameJacobian(self.model, self.data, self.tool, pin.LOCAL_WORLD_ALIGNED)
        frame = self.data.oMf[self.tool]
        return M, self.data.nle.copy(), J.copy(), frame.translation.copy(), frame.rotation.copy()


class Phase(enum.StrEnum):
    """The dominant part of the expert's law this step (the law blends them continuously)."""

    APPROACH = "approach"  # fly at the safe height to the pre-push point behind the cube
    DESCEND = "descend"  # lower the tool to push height at the pre-push point
    PUSH = "push"  # push the cube along the line to the target
    LIFT = "lift"  # raise the tool straight up (done, or low outside the push corridor)
    HOME = "home"  # joint-space return to the goal posture q*


def _ramp(x: float, start: float, end: float) -> float:
    """Smoothstep from 0 at ``x = start`` to 1 at ``x = end`` (either order), C¹, clamped outside."""
    t = min(1.0, max(0.0, (x - start) / (end - start)))
    return t * t * (3.0 - 2.0 * t)


class PushExpert:
    """Scripted push expert: ``act(observation) -> torques`` (N·m, 7, float64, inside the config's input
    limits); the observation is :data:`OBS_NAMES` (see the module docstring). Deterministic and stateless
    between steps: ``reset`` has nothing to draw. ``phase`` is the dominant part of the last ``act``.

    The command is a continuous function of the observation (a learner imitating it sees no jump in the
    demonstrated torque between nearby states): the parts of the law below are blended with smoothstep
    weights of the geometry, never switched.

    - *Fly*: toward the pre-push point behind the cube at ``safe_height``, descending to ``push_height``
      within ``descend_radius`` of it; the horizontal part is scaled down to 0 as the tool sinks from
      ``clear_height`` to the cube's top plus 5 mm (so a tool low beside or on the cube rises first).
    - *Push*: along the line to the target while steering the contact point; its weight is the product of
      the tool being in the push corridor (behind the contact point, within the lateral tolerance) and at
      push height.
    - *Lift* once the cube is within ``done_distance`` of the target (the threshold grows to
      ``done_high`` and ``done_home`` as the tool rises, so a lift that started completes), then
      *home*: joint-space return to ``q*``, blended in near ``safe_height``.

    Parameters
    ----------
    config
        The filter config of the task (``configs/arm_push.yaml``): its goal state gives ``q*`` (the posture
        the expert returns to and settles at, rad) and its input limits clip the torques (N·m).
    push_speed
        Tool speed along the push line, m/s (slowed linearly within ``slow_distance`` of the target).
    travel_speed
        Largest tool speed while flying and lifting, m/s (horizontal and vertical each).
    joint_speed
        Largest joint rate on the way home, rad/s.
    push_height, safe_height
        Tool point heights above the table while pushing and while flying, m.
    clear_height
        Below this tool point height (m) the horizontal flight slows (to 0 at the cube's top plus 5 mm).
    descend_radius
        Horizontal distance from the pre-push point (m) within which the flight descends.
    contact_distance
        Tool point to cube centre (horizontal) at contact, m: half the cube plus link 7's radius there.
    standoff
        Extra distance behind the contact point where the descent happens, m.
    done_distance
        The push stops once the cube centre is this close to the target, m (success needs 0.02 m).
    done_high, done_home
        The push counts as done with the cube this close to the target (m) once the tool is 3 cm above
        ``push_height``, and growing on to ``done_home`` as it rises from ``safe_height`` to its height
        at ``q*``: a lift that started completes, and a tool high above a cube short of ``done_high``
        goes back to push (a learner that lifts early is taught to push on). Keep ``done_distance <
        done_high < done_home`` (+ 3 mm within 2 cm): where the threshold stops growing with the height
        the tool can hover half-lifted (measured: 0.015 for both thresholds left the tool low with the
        cube at 1.6 cm; a threshold constant above 5.5 cm left it at the safe height with the cube at
        1.12 cm).
    slow_distance
        Within this distance of the target (m) the push slows down, stops steering and tolerates up to
        twice ``lateral_tolerance``. Measured on seeds 1000-1039 (nominal): 27 of 40 episodes enter the push
        more than once. In the two traced (1000, 1008) the cube has turned 43° and 34° and slides along its
        face normal, beside the target; the tool leaves the corridor 1.4-1.5 cm short, and the expert
        lifts, flies back and pushes again, to 0.7 cm. Four times ``lateral_tolerance`` at the target
        pushes once in 36 of 40 (40/40 successes) but leaves the cube where it passes the target,
        0.7-1.2 cm away (mean 1.0 cm; the same with ``done_distance`` 3 mm).
    steer_gain, max_offset
        Steering: the contact point is offset sideways from the cube centre by ``steer_gain`` (m/rad) times
        the angle from the pushed face's normal to the line to the target, at most ``max_offset`` (m).
    lateral_tolerance
        Largest sideways error of the tool from its contact point while pushing (m): the push's weight
        falls from 1 at half of it to 0 at it, and the flight (back to the pre-push point) takes over.
    """

    name = "push_expert"
    version = 4
    """The law's version: demonstrations record it, so those of an older law are recorded afresh."""

    def __init__(
        self,
        config: str | Path | Design,
        *,
        push_speed: float = 0.1,
        travel_speed: float = 0.25,
        joint_speed: float = 1.0,
        push_height: float = 0.025,
        safe_height: float = 0.1,
        clear_height: float = 0.08,
        descend_radius: float = 0.03,
        contact_distance: float = 0.07,
        standoff: float = 0.04,
        done_distance: float = 0.005,
        done_high: float = 0.010,
        done_home: float = 0.017,
        slow_distance: float = 0.05,
        steer_gain: float = 0.05,
        max_offset: float = 0.015,
        lateral_tolerance: float = 0.03,
    ) -> None:
        self.design = load_design(config)
        self.q_goal = np.asarray(self.design.x_goal[:7], float)
        self.push_speed, self.travel_speed, self.joint_speed = push_speed, travel_speed, joint_speed
        self.push_height, self.safe_height, self.clear_height = push_height, safe_height, clear_height
        self.descend_radius = descend_radius
        self.contact_distance, self.standoff = contact_distance, standoff
        self.done_distance, self.done_high, self.done_home = done_distance, done_high, done_home
        self.slow_distance = slow_distance
        self.steer_gain, self.max_offset, self.lateral_tolerance = steer_gain, max_offset, lateral_tolerance
        self.arm = ArmModel()
        tool_goal, self.rotation_goal = self.arm.tool_pose(self.q_goal)
        self.home_height = float(tool_goal[2])
        self.phase = Phase.APPROACH
        # Gains, 1/s: velocity loops (kd) and position-to-velocity loops (kp); posture in the null space.
        self.kd, self.kp, self.kd_rot, self.kp_rot = 40.0, 6.0, 40.0, 6.0
        self.kd_joint, self.kp_joint = 30.0, 4.0
        self.kd_null, self.kp_null = 10.0, 2.0

    def reset(self, seed: int | None = None) -> None:
        """Nothing to reset: the expert is a deterministic function of the observation."""
        self.phase = Phase.APPROACH

    def act(self, observation: np.ndarray) -> np.ndarray:
        obs = np.asarray(observation, dtype=np.float64)
        q, qd = obs[OBS_Q], obs[OBS_QD]
        M, bias, J, tool, rotation = self.arm.dynamics(q, qd)
        v_des, home = self._plan(obs, tool)
        qdd = np.zeros(7)
        if home > 0.0:
            qd_des = _clip_norm(self.kp_joint * (self.q_goal - q), self.joint_speed)
            qdd += home * self.kd_joint * (qd_des - qd)
        if home < 1.0:
            twist = J @ qd
            w_des = _clip_norm(self.kp_rot * pin.log3(self.rotation_goal @ rotation.T), 1.0)
            a_task = np.concatenate((self.kd * (v_des - twist[:3]), self.kd_rot * (w_des - twist[3:])))
            Minv = np.linalg.inv(M)
            lam = np.linalg.inv(J @ Minv @ J.T)
            J_bar = Minv @ J.T @ lam  # dynamically consistent pseudo-inverse
            posture = self.kp_null * (self.q_goal - q) - self.kd_null * qd
            qdd += (1.0 - home) * (J_bar @ a_task + (np.eye(7) - J_bar @ J) @ posture)
        tau = M @ qdd + bias
        return np.clip(tau, self.design.u_min, self.design.u_max)

    def _plan(self, obs: np.ndarray, tool: np.ndarray) -> tuple[np.ndarray, float]:
        """The desired tool velocity (m/s, base frame) and the weight of the joint-space return home, in
        [0, 1], for this observation; sets ``phase``."""
        cube, target = obs[OBS_CUBE_POSITION][:2], obs[OBS_TARGET]
        to_target = target - cube
        distance = _norm(to_target)
        height = float(tool[2])
        lift = np.array([0.0, 0.0, self._climb(self.safe_height - height)])
        # Done: lift, then home near the safe height. A rising tool raises the threshold (a lift that
        # started completes even if the cube settles between the thresholds).
        high = _ramp(height, self.push_height + 0.005, self.push_height + 0.03)
        rising = _ramp(height, self.safe_height, self.home_height)
        threshold = max(self.done_distance, self.done_high * high)
        threshold += (self.done_home - self.done_high) * rising
        done = _ramp(distance, threshold + 0.003, threshold)
        home = done * _ramp(height, self.safe_height - 0.02, self.safe_height - 0.005)
        if done == 1.0:
            self.phase = Phase.HOME if home > 0.5 else Phase.LIFT
            return lift, home
        d = to_target / distance
        n = np.array([-d[1], d[0]])  # left of the push line
        rel = tool[:2] - cube
        along, lateral = float(rel @ d), float(rel @ n)
        # The cube slides along the normal of the face pushed (the tool-cube friction is low): to turn its
        # motion toward the target, push off-centre on the side away from the turn (pushing right of the
        # centre turns the cube left), in proportion to the angle from the face normal to the push line.
        turn = (math.atan2(d[1], d[0]) - float(obs[OBS_CUBE_YAW]) + math.pi / 4) % (math.pi / 2) - math.pi / 4
        # Near the target the line to it swings with any residual error: stop steering, tolerate more.
        near = 1.0 - min(1.0, distance / self.slow_distance)
        offset = float(np.clip(-self.steer_gain * turn, -self.max_offset, self.max_offset)) * (1.0 - near)
        tolerance = self.lateral_tolerance * (1.0 + near)
        behind = -(self.contact_distance - 0.02)  # the tool is behind the cube's pushed face below this
        corridor = _ramp(abs(lateral - offset), tolerance, 0.5 * tolerance) * _ramp(
            along, behind + 0.01, behind - 0.01
        )
        push_weight = corridor * _ramp(height, self.push_height + 0.02, self.push_height + 0.005)
        # Fly to the pre-push point (descending near it); horizontally only when clear of the cube's top
        # or inside the push corridor.
        pre = cube + offset * n - (self.contact_distance + self.standoff) * d
        r = _norm(pre - tool[:2])
        fly_height = self.push_height + (self.safe_height - self.push_height) * _ramp(
            r, 0.2 * self.descend_radius, self.descend_radius
        )
        cube_top = float(obs[OBS_CUBE_POSITION][2]) * 2.0
        clear = max(corridor, _ramp(height, cube_top + 0.005, self.clear_height))
        horizontal = clear * _clip_norm(self.kp * (pre - tool[:2]), self.travel_speed)
        fly = np.append(horizontal, self._climb(fly_height - height))
        speed = self.push_speed * min(1.0, distance / self.slow_distance)
        push = np.append(speed * d + self.kp * (offset - lateral) * n, self.kp * (self.push_height - height))
        v = (1.0 - push_weight) * fly + push_weight * push
        if push_weight > 0.5:
            self.phase = Phase.PUSH
        elif clear < 0.5:
            self.phase = Phase.LIFT
        else:
            self.phase = Phase.DESCEND if fly_height < self.safe_height - 0.01 else Phase.APPROACH
        if done > 0.5:
            self.phase = Phase.LIFT
        return (1.0 - done) * v + done * lift, home

    def _climb(self, dz: float) -> float:
        """Vertical tool velocity (m/s) closing a height error ``dz`` (m), at most ``travel_speed``."""
        return float(np.clip(self.kp * dz, -self.travel_speed, self.travel_speed))


def _norm(v: np.ndarray) -> float:
    """The Euclidean norm of a vector, as ``np.linalg.norm`` computes it (√(v·v)), without its overhead."""
    return math.sqrt(v.dot(v))


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    norm = _norm(v)
    return v if norm <= limit else v * (limit / norm)
