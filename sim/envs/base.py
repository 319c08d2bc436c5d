"""The shared PyBullet base of the simulated plants.

One ``p.DIRECT`` physics client per environment, addressed with ``physicsClientId`` on every call,
so several environments can live in one process. Gravity is on (``-9.81 m/s²`` along world ``-z``),
the default velocity motors are disabled and the hidden link and joint damping is zeroed, so a
torque command reaches the rigid-body dynamics unchanged. The state (= observation, before any
observation perturbation) is the plant's joint positions and velocities in SI units, in the order
its ``state_names`` give.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium
import numpy as np
import pybullet as p
import pybullet_data
from numpy.typing import ArrayLike

from sim.perturbations import Perturbation

__all__ = ["GRAVITY", "SafetyEnv"]

log = logging.getLogger(__name__)

GRAVITY = 9.81
"""Magnitude of the world gravity, m/s² (along world ``-z``)."""


class SafetyEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """Base class: client lifecycle, seeding, the control step with physics substeps, perturbation
    hooks, safety bookkeeping and TinyRenderer rendering.

    A subclass loads its scene in :meth:`_build_scene` and sets the class attributes below; it maps
    joint coordinates to its state vector with :meth:`_pack` / :meth:`_unpack` and reports its
    safety quantities with :meth:`_violations`.

    Per step ``info`` holds: ``time`` (s, after the step), ``state`` (the true state, free of
    observation noise), ``commanded_action`` and ``applied_action`` (after perturbations and the
    actuator limits, action units), ``invalid_action`` (a non-finite entry was replaced by 0, as a
    drive refusing a setpoint would), ``violations`` (dict of bools), ``perturbations`` (one record
    per perturbation) and the plant's own quantities.

    Truncation: the ``max_episode_steps`` kwarg (control steps; ``None``, the default, never
    truncates). ``gymnasium.make`` instead wraps the registered ids in a ``TimeLimit`` (10 s for the
    cart-pole, 5 s for the arm), which ``gymnasium.make(id, max_episode_steps=N)`` overrides.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 30}

    plant: ClassVar[str]
    """Plant name, as in the filter configuration (``cartpole``, ``arm``)."""
    urdf: ClassVar[str]
    """The robot's URDF, relative to ``pybullet_data``."""
    state_names: ClassVar[tuple[str, ...]]
    state_units: ClassVar[tuple[str, ...]]
    input_names: ClassVar[tuple[str, ...]]
    input_units: ClassVar[tuple[str, ...]]
    default_terminate_on: ClassVar[tuple[str, ...]]
    """Violations that end the episode unless ``terminate_on`` says otherwise."""
    push_link: ClassVar[int]
    """Link a push perturbation acts on by default."""
    camera: ClassVar[dict[str, Any]]
    """``computeViewMatrixFromYawPitchRoll`` arguments: target (m), distance (m), yaw, pitch (deg)."""

    def __init__(
        self,
        *,
        action_low: ArrayLike,
        action_high: ArrayLike,
        initial_spread: ArrayLike,
        control_dt: float,
        physics_substeps: int,
        max_episode_steps: int | None,
        initial_state: ArrayLike | None,
        perturbations: Sequence[Perturbation],
        terminate_on: Sequence[str] | None,
        render_mode: str | None,
        render_size: tuple[int, int],
    ) -> None:
        if not (control_dt > 0 and math.isfinite(control_dt)):
            raise ValueError(f"control_dt must be a positive number of seconds, got {control_dt}")
        if physics_substeps < 1:
            raise ValueError(f"physics_substeps must be >= 1, got {physics_substeps}")
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1 or None, got {max_episode_steps}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        self.control_dt = float(control_dt)
        self.physics_substeps = int(physics_substeps)
        self.physics_dt = self.control_dt / self.physics_substeps
        self.max_episode_steps = max_episode_steps
        self.render_mode = render_mode
        self.render_size = render_size
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.control_dt)}
        self.perturbations = list(perturbations)
        self.terminate_on = tuple(self.default_terminate_on if terminate_on is None else terminate_on)

        low, high = np.asarray(action_low, float), np.asarray(action_high, float)
        self.action_space = gymnasium.spaces.Box(low, high, dtype=np.float64)
        n = len(self.state_names)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float64)
        self.initial_spread = np.broadcast_to(np.asarray(initial_spread, float), (n,)).copy()
        self.initial_state = None if initial_state is None else self._checked_state(initial_state)

        self._cid = p.connect(p.DIRECT)
        self._closed = False
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self._cid)
        p.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=self._cid)
        p.setTimeStep(self.physics_dt, physicsClientId=self._cid)
        self.body, self.joints, self.actuated = self._build_scene()
        self._selection = np.zeros((len(self.joints), len(self.actuated)))
        self._selection[[self.joints.index(j) for j in self.actuated], range(len(self.actuated))] = 1.0
        self.links = list(range(-1, p.getNumJoints(self.body, physicsClientId=self._cid)))
        for link in self.links:
            p.changeDynamics(
                self.body,
                link,
                linearDamping=0.0,
                angularDamping=0.0,
                jointDamping=0.0,
                physicsClientId=self._cid,
            )
        self._nominal = {
            link: p.getDynamicsInfo(self.body, link, physicsClientId=self._cid)[:3:2] for link in self.links
        }
        self.set_joint_friction(np.zeros(len(self.joints)))
        self._snapshot = p.saveState(physicsClientId=self._cid)
        self._steps = 0
        self._state = np.zeros(n)

    # -- subclass interface -------------------------------------------------------------------------
    def _build_scene(self) -> tuple[int, list[int], list[int]]:
        """Load the URDFs; return the robot body id, its movable joints and the actuated subset."""
        raise NotImplementedError

    def _pack(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """State vector from joint positions and velocities (joint order of ``self.joints``)."""
        raise NotImplementedError

    def _unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions and velocities from a state vector."""
        raise NotImplementedError

    def _violations(self, x: np.ndarray) -> dict[str, bool]:
        """Safety violations of the current state (after the step)."""
        raise NotImplementedError

    def _reward(self, x: np.ndarray, u: np.ndarray) -> float:
        raise NotImplementedError

    def _extra_info(self) -> dict[str, Any]:
        """Plant-specific additions to ``info``."""
        return {}

    @property
    def x_goal(self) -> np.ndarray:
        """The goal (equilibrium) state x*, the centre of the initial distribution."""
        raise NotImplementedError

    @property
    def u_goal(self) -> np.ndarray:
        """The equilibrium input u* at ``x_goal``: the actuated part of the gravity torque g(q*)
        (gravity compensation; 0 for the upright cart-pole)."""
        q, _ = self._unpack(self.x_goal)
        return self._selection.T @ self.bias_torque(q, np.zeros(len(self.joints)))

    @property
    def client_id(self) -> int:
        """The PyBullet physics client of this environment (pass it as ``physicsClientId``)."""
        return self._cid

    # -- perturbation interface ---------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Simulated time since reset, s (at the end of the last completed control step)."""
        return self._steps * self.control_dt

    def apply_external_force(self, link: int, force: ArrayLike) -> None:
        """Apply ``force`` (N, world frame) at the centre of mass of ``link`` for the next physics step."""
        pos = (
            p.getBasePositionAndOrientation(self.body, physicsClientId=self._cid)[0]
            if link < 0
            else p.getLinkState(self.body, link, computeForwardKinematics=1, physicsClientId=self._cid)[0]
        )
        p.applyExternalForce(
            self.body, link, [float(f) for f in force], pos, p.WORLD_FRAME, physicsClientId=self._cid
        )

    def set_mass_scale(self, scale: float) -> None:
        """Set every robot link's mass and inertia to ``scale`` times its nominal value."""
        for link, (mass, inertia) in self._nominal.items():
            if mass > 0.0:
                p.changeDynamics(
                    self.body,
                    link,
                    mass=mass * scale,
                    localInertiaDiagonal=[i * scale for i in inertia],
                    physicsClientId=self._cid,
                )

    def set_joint_friction(self, coulomb: ArrayLike) -> None:
        """Coulomb friction per movable joint (N or N·m), as velocity motors of target 0 whose force is
        bounded by the friction: implicit in the solver, hence stable at any step. 0 disables them."""
        forces = np.broadcast_to(np.asarray(coulomb, float), (len(self.joints),))
        p.setJointMotorControlArray(
            self.body,
            self.joints,
            p.VELOCITY_CONTROL,
            targetVelocities=[0.0] * len(self.joints),
            forces=forces.tolist(),
            physicsClientId=self._cid,
        )

    def set_joint_damping(self, damping: ArrayLike) -> None:
        """Viscous joint damping per movable joint (N·s/m or N·m·s/rad). PyBullet applies it explicitly:
        it is stable only while ``damping · physics_dt · (M⁻¹)_jj < 2``."""
        for j, c in zip(
            self.joints, np.broadcast_to(np.asarray(damping, float), (len(self.joints),)), strict=True
        ):
            p.changeDynamics(self.body, j, jointDamping=float(c), physicsClientId=self._cid)

    # -- model interface (used by sim.linearize) ----------------------------------------------------
    def mass_matrix(self, q: ArrayLike) -> np.ndarray:
        """Joint-space mass matrix M(q) (SI units)."""
        return np.array(p.calculateMassMatrix(self.body, _floats(q), physicsClientId=self._cid))

    def bias_torque(self, q: ArrayLike, qd: ArrayLike) -> np.ndarray:
        """Inverse dynamics at zero acceleration: Coriolis, centrifugal and gravity torques (N·m or N)."""
        zero = [0.0] * len(self.joints)
        return np.array(
            p.calculateInverseDynamics(self.body, _floats(q), _floats(qd), zero, physicsClientId=self._cid)
        )

    def state_derivative(self, x: ArrayLike, u: ArrayLike) -> np.ndarray:
        """Continuous dynamics ẋ = f(x, u): q̈ = M(q)⁻¹ (S u − ID(q, q̇, 0)) with S the actuation map."""
        q, qd = self._unpack(np.asarray(x, float))
        qdd = np.linalg.solve(
            self.mass_matrix(q), self._selection @ np.asarray(u, float) - self.bias_torque(q, qd)
        )
        return self._pack(qd, qdd)

    # -- Gymnasium API ------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Restore the scene, then set the initial state: ``options["initial_state"]``, else the
        ``initial_state`` kwarg, else ``x_goal`` plus uniform noise of half-width ``initial_spread``."""
        super().reset(seed=seed)
        p.restoreState(self._snapshot, physicsClientId=self._cid)
        self.set_mass_scale(1.0)
        self.set_joint_friction(np.zeros(len(self.joints)))
        self.set_joint_damping(np.zeros(len(self.joints)))
        options = options or {}
        if options.get("initial_state") is not None:
            x0 = self._checked_state(options["initial_state"])
        elif self.initial_state is not None:
            x0 = self.initial_state
        else:
            x0 = self.x_goal + self.np_random.uniform(-self.initial_spread, self.initial_spread)
        q0, qd0 = self._unpack(x0)
        for j, qj, vj in zip(self.joints, q0, qd0, strict=True):
            p.resetJointState(self.body, j, float(qj), float(vj), physicsClientId=self._cid)
        self._steps = 0
        for pert, rng in zip(self.perturbations, self.np_random.spawn(len(self.perturbations)), strict=True):
            pert.reset(self, rng)
        self._state = self._read_state()
        violations = self._violations(self._state)
        unknown = set(self.terminate_on) - set(violations)
        if unknown:
            raise ValueError(
                f"terminate_on names unknown violations {sorted(unknown)}; known: {sorted(violations)}"
            )
        nan = np.full(self.action_space.shape, np.nan)
        obs = self._observe()
        return obs, self._info(nan, nan, False, violations)

    def step(self, action: ArrayLike) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        commanded = np.array(action, dtype=float).reshape(self.action_space.shape)
        u = commanded
        for pert in self.perturbations:
            u = pert.filter_action(u)
        finite = np.isfinite(u)
        invalid = not finite.all()
        if invalid:
            u = np.where(finite, u, 0.0)
        u = np.minimum(np.maximum(u, self.action_space.low), self.action_space.high)
        tau = (self._selection @ u).tolist()
        for _ in range(self.physics_substeps):
            p.setJointMotorControlArray(
                self.body, self.joints, p.TORQUE_CONTROL, forces=tau, physicsClientId=self._cid
            )
            for pert in self.perturbations:
                pert.before_physics_step(self)
            p.stepSimulation(physicsClientId=self._cid)
        self._steps += 1
        x = self._state = self._read_state()
        violations = self._violations(x)
        terminated = not np.isfinite(x).all() or any(violations[k] for k in self.terminate_on)
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        obs = self._observe()
        info = self._info(commanded, u, invalid, violations)
        return obs, self._reward(x, u), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        """An RGB image (uint8, height × width × 3) from the TinyRenderer (works headless)."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        width, height = self.render_size
        view = p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=self.camera["target"],
            distance=self.camera["distance"],
            yaw=self.camera["yaw"],
            pitch=self.camera["pitch"],
            roll=0.0,
            upAxisIndex=2,
            physicsClientId=self._cid,
        )
        proj = p.computeProjectionMatrixFOV(
            fov=60.0, aspect=width / height, nearVal=0.05, farVal=20.0, physicsClientId=self._cid
        )
        _, _, rgba, _, _ = p.getCameraImage(
            width, height, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=self._cid
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()

    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        if not self._closed:
            self._closed = True
            p.disconnect(physicsClientId=self._cid)

    # -- internals ----------------------------------------------------------------------------------
    def _checked_state(self, x: ArrayLike) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != self.observation_space.shape or not np.all(np.isfinite(x)):
            raise ValueError(
                f"initial_state must be {self.observation_space.shape[0]} finite numbers, got {x}"
            )
        return x.copy()

    def _read_state(self) -> np.ndarray:
        states = p.getJointStates(self.body, self.joints, physicsClientId=self._cid)
        return self._pack(np.array([s[0] for s in states]), np.array([s[1] for s in states]))

    def _observe(self) -> np.ndarray:
        obs = self._state.copy()
        for pert in self.perturbations:
            obs = pert.filter_observation(obs)
        return obs

    def _info(
        self, commanded: np.ndarray, applied: np.ndarray, invalid: bool, violations: dict[str, bool]
    ) -> dict[str, Any]:
        return {
            "time": self.time,
            "state": self._state.copy(),
            "commanded_action": commanded,
            "applied_action": applied,
            "invalid_action": invalid,
            "violations": violations,
            "perturbations": [pert.record() for pert in self.perturbations],
            **self._extra_info(),
        }

    def __del__(self) -> None:
        # At interpreter shutdown pybullet may already be torn down (p.disconnect is None): nothing to free.
        if not getattr(self, "_closed", True) and getattr(p, "disconnect", None) is not None:
            self.close()


def _floats(v: ArrayLike) -> list[float]:
    """A list of Python floats: PyBullet's dynamics calls segfault on numpy arrays."""
    return [float(a) for a in np.ravel(v)]
