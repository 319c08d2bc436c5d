"""Composable, seeded perturbations of the simulated plants.

A perturbation is a small object the environment calls at fixed points (see :class:`Perturbation`);
an environment takes a list of them (``perturbations=[...]``), applies action filters in list order,
then the actuator limits, and records every perturbation's :meth:`~Perturbation.record` in
``info["perturbations"]`` each step. Randomness comes from a generator the environment spawns from
its own seed at each ``reset(seed=...)``, unless the perturbation has its own ``seed`` (then the same
realisation repeats every episode, whatever the environment's seed).

:func:`make_perturbations` builds a benchmark panel entry by name (``none``, ``push``, ``latency``,
``obs_noise``, ``mass_mismatch``, ``friction``, ``saturation``) with defaults per plant.
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Sequence
from typing import Any, ClassVar, Protocol

import gymnasium
import numpy as np

__all__ = [
    "DEFAULTS",
    "PERTURBATIONS",
    "ActionLatency",
    "ActuatorSaturation",
    "JointFriction",
    "MassMismatch",
    "ObservationNoise",
    "Perturbation",
    "PerturbedEnv",
    "Push",
    "make_perturbation",
    "make_perturbations",
]


class PerturbedEnv(Protocol):
    """What a perturbation may use of its environment (:class:`sim.envs.base.SafetyEnv` provides it).

    Declared here so that this module imports no environment: the environments import the perturbations.
    """

    physics_dt: float  # s
    push_link: int  # the default link a push acts on
    observation_space: gymnasium.spaces.Box
    action_space: gymnasium.spaces.Box
    u_goal: np.ndarray  # the equilibrium input u* (action units)

    def apply_external_force(self, link: int, force: np.ndarray) -> None:
        """Apply ``force`` (N, world frame) at the centre of mass of ``link`` for the next physics step."""

    def set_mass_scale(self, scale: float) -> None:
        """Scale every robot link's mass and inertia by ``scale`` (relative to the URDF's)."""

    # and, in an environment with a manipulated object (the push task's cube), set_payload_mass_scale(scale)

    def set_joint_friction(self, coulomb: float | Sequence[float]) -> None:
        """Coulomb friction per movable joint (N or N·m)."""

    def set_joint_damping(self, viscous: float | Sequence[float]) -> None:
        """Viscous damping per movable joint (N·s/m or N·m·s/rad)."""


@dataclasses.dataclass(kw_only=True)
class Perturbation:
    """Base class. The environment calls, in this order:

    - ``reset(env, rng)`` at every ``env.reset``, after the initial state is set (→ :meth:`on_reset`);
    - ``filter_action(u) -> u`` once per control step, on the commanded action (action units);
    - ``before_physics_step(env)`` before every physics step (``physics_substeps`` per control step);
    - ``filter_observation(obs) -> obs`` once per control step, on the true state;
    - ``record()`` once per step, for ``info["perturbations"]``.
    """

    name: ClassVar[str]
    seed: int | None = None

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def reset(self, env: PerturbedEnv, rng: np.random.Generator) -> None:
        """Start an episode: take ``rng`` (or re-seed from ``seed``) and call :meth:`on_reset`."""
        self.rng = rng if self.seed is None else np.random.default_rng(self.seed)
        self.on_reset(env)

    def on_reset(self, env: PerturbedEnv) -> None:
        """Episode set-up (draw random parameters, change the plant)."""

    def filter_action(self, u: np.ndarray) -> np.ndarray:
        return u

    def before_physics_step(self, env: PerturbedEnv) -> None:
        """Act on the plant for the next physics step (forces are cleared after each step)."""

    def filter_observation(self, obs: np.ndarray) -> np.ndarray:
        return obs

    def to_dict(self) -> dict[str, Any]:
        """The specification: ``name`` and the constructor parameters (JSON-able)."""
        params = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        return {"name": self.name, **{k: list(v) if isinstance(v, tuple) else v for k, v in params.items()}}

    def record(self) -> dict[str, Any]:
        """The specification plus what the perturbation did in the last step."""
        return {**self.to_dict(), **self._state()}

    def _state(self) -> dict[str, Any]:
        return {}


@dataclasses.dataclass(kw_only=True)
class Push(Perturbation):
    """Pushes: a constant force of ``magnitude`` N for ``duration`` s at the centre of mass of ``link``
    (``None``: the plant's default push link), in the world frame.

    Start times are ``times`` (s since reset) if given, else random: the first start and each gap
    between starts are uniform in ``interval`` (s). ``direction`` is a fixed world vector
    (normalised), ``"x"`` (±x, random sign) or ``"xy"`` (random horizontal direction).
    Recorded per step: ``force`` (N, world, the force applied during the step, zeros if none) and
    ``count`` (pushes started so far).
    """

    name: ClassVar[str] = "push"
    magnitude: float = 20.0
    duration: float = 0.1
    times: Sequence[float] | None = None
    interval: Sequence[float] = (1.0, 3.0)
    direction: str | Sequence[float] = "x"
    link: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.magnitude >= 0 or not self.duration > 0:
            raise ValueError("push magnitude must be >= 0 N and duration > 0 s")
        lo, hi = self.interval
        if self.times is None and not self.duration <= lo <= hi:
            raise ValueError(f"push interval {self.interval} must satisfy duration <= lo <= hi")
        if not isinstance(self.direction, str):
            d = np.asarray(self.direction, float)
            if d.shape != (3,) or not np.linalg.norm(d) > 0:
                raise ValueError(
                    f"push direction must be 'x', 'xy' or a non-zero 3-vector, got {self.direction}"
                )
        elif self.direction not in ("x", "xy"):
            raise ValueError(f"push direction must be 'x', 'xy' or a 3-vector, got {self.direction!r}")

    def on_reset(self, env: PerturbedEnv) -> None:
        self._dt = env.physics_dt
        self._link = env.push_link if self.link is None else self.link
        self._k = 0  # physics steps since reset
        self._count = 0
        self._pending = [] if self.times is None else sorted(self.times, reverse=True)
        self._start = self._draw_start(0.0) if self.times is None else None
        self._force = np.zeros(3)
        self._end = -1
        self._applied = np.zeros(3)

    def _draw_start(self, after: float) -> float:
        return after + float(self.rng.uniform(*self.interval))

    def _draw_force(self) -> np.ndarray:
        if self.direction == "x":
            d = np.array([1.0 if self.rng.random() < 0.5 else -1.0, 0.0, 0.0])
        elif self.direction == "xy":
            a = self.rng.uniform(0.0, 2.0 * np.pi)
            d = np.array([np.cos(a), np.sin(a), 0.0])
        else:
            d = np.asarray(self.direction, float) / np.linalg.norm(self.direction)
        return self.magnitude * d

    def filter_action(self, u: np.ndarray) -> np.ndarray:
        self._applied = np.zeros(3)
        return u

    def before_physics_step(self, env: PerturbedEnv) -> None:
        k = self._k
        self._k += 1
        if self._pending and k >= round(self._pending[-1] / self._dt):
            self._pending.pop()
            self._begin(k)
        elif self._start is not None and k >= round(self._start / self._dt):
            self._begin(k)
            self._start = self._draw_start(self._start)
        if k < self._end:
            env.apply_external_force(self._link, self._force)
            self._applied = self._force

    def _begin(self, k: int) -> None:
        self._force = self._draw_force()
        self._end = k + max(1, round(self.duration / self._dt))
        self._count += 1

    def _state(self) -> dict[str, Any]:
        return {"force": self._applied.tolist(), "count": self._count}


@dataclasses.dataclass(kw_only=True)
class ActionLatency(Perturbation):
    """Action latency: the command applied at step t is the one received at step t − ``steps``.
    Until ``steps`` commands have arrived, the equilibrium input u* is applied (the commands in flight
    at reset are u*, as in a delay-aware filter's ring, :mod:`filter.design`)."""

    name: ClassVar[str] = "latency"
    steps: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.steps < 0:
            raise ValueError(f"latency steps must be >= 0, got {self.steps}")
        self._queue: collections.deque[np.ndarray] = collections.deque()

    def on_reset(self, env: PerturbedEnv) -> None:
        self._queue.clear()
        self._queue.extend([np.array(env.u_goal, dtype=float)] * self.steps)

    def filter_action(self, u: np.ndarray) -> np.ndarray:
        self._queue.append(u.copy())
        return self._queue.popleft()


@dataclasses.dataclass(kw_only=True)
class ObservationNoise(Perturbation):
    """Additive Gaussian observation noise, standard deviation ``sigma`` per channel in the channel's
    unit (a scalar applies to all). The environment's ``info["state"]`` stays noise-free.
    Recorded per step: ``noise`` (the sample added)."""

    name: ClassVar[str] = "obs_noise"
    sigma: float | Sequence[float] = 0.01

    def __post_init__(self) -> None:
        super().__post_init__()
        if np.any(np.asarray(self.sigma, float) < 0):
            raise ValueError(f"obs_noise sigma must be >= 0, got {self.sigma}")
        self._noise: np.ndarray | None = None

    def on_reset(self, env: PerturbedEnv) -> None:
        self._sigma = np.broadcast_to(np.asarray(self.sigma, float), env.observation_space.shape)

    def filter_observation(self, obs: np.ndarray) -> np.ndarray:
        self._noise = self.rng.normal(0.0, self._sigma)
        return obs + self._noise

    def _state(self) -> dict[str, Any]:
        return {"noise": None if self._noise is None else self._noise.tolist()}


@dataclasses.dataclass(kw_only=True)
class MassMismatch(Perturbation):
    """Model mismatch: every robot link's mass and inertia times ``scale`` (a float, or ``(lo, hi)``
    for a uniform draw per episode) and, with ``payload``, the manipulated object's (the push task's
    cube) times ``payload`` (drawn alike, independently). Recorded: ``drawn_scale``, ``drawn_payload``."""

    name: ClassVar[str] = "mass_mismatch"
    scale: float | Sequence[float] = 1.2
    payload: float | Sequence[float] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, value in (("scale", self.scale), ("payload", self.payload)):
            if value is not None and np.any(np.asarray(value, float) <= 0):
                raise ValueError(f"mass {name} must be > 0, got {value}")
        self._drawn = self._drawn_payload = float("nan")

    def _draw(self, s: float | Sequence[float]) -> float:
        return float(s) if np.isscalar(s) else float(self.rng.uniform(*s))

    def on_reset(self, env: PerturbedEnv) -> None:
        self._drawn = self._draw(self.scale)
        env.set_mass_scale(self._drawn)
        if self.payload is not None:
            scale_payload = getattr(env, "set_payload_mass_scale", None)
            if scale_payload is None:
                raise ValueError(f"mass_mismatch payload: {type(env).__name__} manipulates no object")
            self._drawn_payload = self._draw(self.payload)
            scale_payload(self._drawn_payload)

    def _state(self) -> dict[str, Any]:
        return {"drawn_scale": self._drawn, "drawn_payload": self._drawn_payload}


@dataclasses.dataclass(kw_only=True)
class JointFriction(Perturbation):
    """Joint friction per movable joint: Coulomb ``coulomb`` (N or N·m, through PyBullet velocity
    motors, stable) and viscous ``viscous`` (N·s/m or N·m·s/rad, PyBullet joint damping, explicit:
    keep ``viscous · physics_dt · (M⁻¹)_jj < 2``). Scalars apply to every joint."""

    name: ClassVar[str] = "friction"
    coulomb: float | Sequence[float] = 0.0
    viscous: float | Sequence[float] = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if np.any(np.asarray(self.coulomb, float) < 0) or np.any(np.asarray(self.viscous, float) < 0):
            raise ValueError("friction coefficients must be >= 0")

    def on_reset(self, env: PerturbedEnv) -> None:
        env.set_joint_friction(self.coulomb)
        env.set_joint_damping(self.viscous)


@dataclasses.dataclass(kw_only=True)
class ActuatorSaturation(Perturbation):
    """Weaker actuators: the command is clipped to ``fraction`` of the environment's action limits.
    Recorded per step: ``saturated`` (the command was clipped)."""

    name: ClassVar[str] = "saturation"
    fraction: float = 0.5

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 < self.fraction <= 1:
            raise ValueError(f"saturation fraction must be in (0, 1], got {self.fraction}")
        self._saturated = False

    def on_reset(self, env: PerturbedEnv) -> None:
        self._low = self.fraction * env.action_space.low
        self._high = self.fraction * env.action_space.high

    def filter_action(self, u: np.ndarray) -> np.ndarray:
        clipped = np.clip(u, self._low, self._high)
        self._saturated = bool(np.any(clipped != u))
        return clipped

    def _state(self) -> dict[str, Any]:
        return {"saturated": self._saturated}


PERTURBATIONS: dict[str, type[Perturbation]] = {
    cls.name: cls
    for cls in (Push, ActionLatency, ObservationNoise, MassMismatch, JointFriction, ActuatorSaturation)
}
"""Perturbation classes by name."""

DEFAULTS: dict[str, dict[str, dict[str, Any]]] = {
    "cartpole": {
        "push": {"magnitude": 1.0, "duration": 0.1, "interval": (1.0, 3.0), "direction": "x", "link": 1},
        "latency": {"steps": 2},
        "obs_noise": {"sigma": (0.002, 0.01, 0.002, 0.01)},
        "mass_mismatch": {"scale": (0.7, 1.3)},
        "friction": {"coulomb": (0.2, 0.002), "viscous": (0.1, 0.0005)},
        "saturation": {"fraction": 0.5},
    },
    "arm": {
        "push": {"magnitude": 50.0, "duration": 0.1, "interval": (1.0, 3.0), "direction": "xy", "link": 6},
        "latency": {"steps": 2},
        "obs_noise": {"sigma": (0.001,) * 7 + (0.01,) * 7},
        "mass_mismatch": {"scale": (0.8, 1.2)},
        "friction": {
            "coulomb": (2.0, 2.0, 1.0, 1.0, 0.5, 0.2, 0.2),
            "viscous": (0.5, 0.5, 0.2, 0.2, 0.05, 0.02, 0.02),
        },
        "saturation": {"fraction": 0.5},
    },
}
DEFAULTS["cartpole_tight"] = DEFAULTS["cartpole"]  # the same cart-pole, in a tighter box
DEFAULTS["arm_push"] = {
    **DEFAULTS["arm"],
    # the arm's links as the arm's, and the cube (0.1 kg) from half to twice its mass
    "mass_mismatch": {"scale": (0.8, 1.2), "payload": (0.5, 2.0)},
    # the 27 observation channels (policies.push_expert.OBS_NAMES): q, q̇ as the arm's; tool position (m)
    # and orientation quaternion 1 mm / 1e-3, cube position 2 mm and yaw 0.01 rad; the target is exact
    "obs_noise": {"sigma": (0.001,) * 7 + (0.01,) * 7 + (0.001,) * 7 + (0.002,) * 3 + (0.01,) + (0.0,) * 2},
}
"""Default parameters per plant and perturbation name (``none`` has none)."""


def make_perturbation(name: str, plant: str, seed: int | None = None, **overrides: Any) -> Perturbation:
    """One perturbation by name, with the plant's defaults updated by ``overrides``."""
    if name not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {name!r}; known: none, {', '.join(PERTURBATIONS)}")
    if plant not in DEFAULTS:
        raise ValueError(f"no perturbation defaults for plant {plant!r}; known: {', '.join(DEFAULTS)}")
    return PERTURBATIONS[name](seed=seed, **{**DEFAULTS[plant][name], **overrides})


def make_perturbations(names: str | Sequence[str], plant: str, seed: int | None = None) -> list[Perturbation]:
    """A panel entry: ``"none"``, one name, ``"push+latency"`` or a list of names, with per-plant
    defaults. With ``seed``, each perturbation gets its own seed derived from it."""
    if isinstance(names, str):
        names = [n.strip() for n in names.split("+")]
    names = [n for n in names if n != "none"]
    seeds: list[int | None] = [None] * len(names)
    if seed is not None:
        seeds = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(len(names))]
    return [make_perturbation(n, plant, s) for n, s in zip(names, seeds, strict=True)]
