"""Simulations: PyBullet cart-pole and 7-DoF arm as Gymnasium environments, perturbations,
linearization and the filter-in-the-loop wrapper.

Importing ``sim`` registers ``SafetyFilter/CartPole-v0`` and ``SafetyFilter/Arm-v0``, so
``gymnasium.make("sim:SafetyFilter/CartPole-v0")`` works from any code.
"""

from gymnasium.envs.registration import register, registry

ENV_IDS = {
    "SafetyFilter/CartPole-v0": ("sim.envs.cartpole:CartPoleEnv", 2400),
    "SafetyFilter/Arm-v0": ("sim.envs.arm:ArmEnv", 1200),
}
"""Registered environment ids: entry point and the default step limit (a ``TimeLimit``, 10 s and 5 s)."""

for _env_id, (_entry_point, _steps) in ENV_IDS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry_point, max_episode_steps=_steps)

__all__ = ["ENV_IDS"]
