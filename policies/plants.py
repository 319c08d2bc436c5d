"""The plant registry: every simulated plant, once.

:data:`PLANTS` is the one list of plants. ``import sim`` registers a Gymnasium id for each entry (from
``env_id``, ``entry_point`` and ``max_episode_steps``); the demonstrations, the training, the rollouts and
the benchmark read their per-plant facts from it. The registry lives here, in ``policies/``, because
the layers go ``sim → policies → filter``: ``sim`` may import it, ``policies`` never imports ``sim`` (the
entry point is a string, resolved by Gymnasium or :func:`sim.env_class`). This module imports nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["PLANTS", "Plant"]


@dataclass(frozen=True)
class Plant:
    """One simulated plant: Gymnasium id and entry point, filter config, physical violations, task,
    DART noise, env kwargs for demonstrations and evaluation, the settle tolerance, the demonstrator and
    the observation's layout (when the env observes more than the filter's state, as the push task does)."""

    env_id: str  # the Gymnasium id, "sim:" prefix included (Gymnasium imports sim from it)
    entry_point: str  # "module:Class" of the environment
    max_episode_steps: int  # the registered TimeLimit
    config: str  # the plant's filter config (resolved by policies.base.resolve_config)
    violations: tuple[str, ...]  # the names of the env's info["violations"], in order
    task: str
    sigma: float | tuple[float, ...]  # default DART noise std per input, input units (N or N·m)
    demo_env: dict[str, Any]  # env kwargs for demos: a wider initial spread than the evaluation's
    eval_env: dict[str, Any]  # env kwargs for evaluation: small initial deviations
    settle_tolerance: float  # evaluation: final |x - x*| bound in every channel, state units
    expert: str = "lqr"  # the demonstrator, a policies.make_policy name
    expert_options: dict[str, Any] = field(default_factory=dict)  # its make_policy options, for the demos
    observation: str | None = None  # module with OBS_NAMES/OBS_UNITS of a task observation (None: the state)

    @property
    def gym_id(self) -> str:
        """The id without the ``sim:`` module prefix, as registered."""
        return self.env_id.split(":", 1)[-1]


PLANTS: dict[str, Plant] = {
    "cartpole": Plant(
        "sim:SafetyFilter/CartPole-v0",
        "sim.envs.cartpole:CartPoleEnv",
        2400,  # 10 s at 240 Hz
        "configs/cartpole.yaml",
        ("track", "pole_fell"),
        "balance the pole upright",
        sigma=2.0,
        demo_env={"initial_spread": (0.5, 0.5, 0.2, 0.5)},  # m, m/s, rad, rad/s
        eval_env={"initial_spread": (0.05, 0.05, 0.1, 0.05)},  # small tilts: |θ0| <= 0.1 rad
        settle_tolerance=0.05,
    ),
    "cartpole_tight": Plant(
        "sim:SafetyFilter/CartPoleTight-v0",
        "sim.envs.cartpole:CartPoleTightEnv",
        2400,  # 10 s at 240 Hz
        "configs/cartpole_tight.yaml",
        ("track", "pole_fell", "cart_speed", "pole_rate"),
        "balance the pole upright in the tight box",
        sigma=2.0,
        demo_env={"initial_spread": (0.5, 0.5, 0.1, 0.5)},  # m, m/s, rad, rad/s
        eval_env={"initial_spread": (0.05, 0.05, 0.1, 0.05)},
        settle_tolerance=0.05,
    ),
    "arm": Plant(
        "sim:SafetyFilter/Arm-v0",
        "sim.envs.arm:ArmEnv",
        1200,  # 5 s at 240 Hz
        "configs/arm.yaml",
        ("joint_position", "joint_velocity", "table_contact"),
        "hold the arm at the goal posture",
        # 15 / (M⁻¹)_jj at q*: the same velocity kick (≈ 0.06 rad/s per step) on every joint; a common
        # σ would shake the light wrist joints (M⁻¹ up to 1700 /(kg·m²)) far outside the safe set.
        sigma=(5.2, 21.8, 1.4, 4.2, 0.23, 0.15, 0.009),
        demo_env={"initial_spread": 0.1},  # rad on every joint, at rest
        eval_env={"initial_spread": 0.05},
        settle_tolerance=0.02,
    ),
    "arm_push": Plant(
        "sim:SafetyFilter/ArmPush-v0",
        "sim.envs.arm_push:ArmPushEnv",
        2400,  # 10 s at 240 Hz
        "configs/arm_push.yaml",
        (
            "joint_position",
            "joint_velocity",
            "table_contact",
            "joint_torque",
            "link_below_table",
            "workspace",
        ),
        "push the cube to the target",
        # As for the arm, 15 / (M⁻¹)_jj at q* (the URDF inertias the push env simulates); the expert still
        # pushes every cube home under it, and twice this noise makes it fail.
        sigma=(8.4, 24.0, 2.6, 5.8, 0.16, 0.12, 0.014),
        demo_env={},  # the env draws the cube, target and a ±0.02 rad start posture itself
        eval_env={},
        settle_tolerance=0.05,  # unused: the env reports info["success"] (cube within 2 cm, no unsafe step)
        expert="push_expert",
        # Demonstrations push the cube 5 mm from the target and correct a sideways error of up to 3 cm while
        # pushing instead of lifting off at 2 cm, a branch a learner drifting sideways never sees (the
        # expert's own defaults since v3; 40/40 pushes, seeds 1000-1039).
        expert_options={"done_distance": 0.005, "lateral_tolerance": 0.03},
        observation="policies.push_expert",
    ),
}
"""Plant name → :class:`Plant`."""
