"""Simulations: PyBullet cart-pole and 7-DoF arm as Gymnasium environments, perturbations,
linearization and the filter-in-the-loop wrapper.

Importing ``sim`` registers ``SafetyFilter/CartPole-v0`` and ``SafetyFilter/Arm-v0``, so
``gymnasium.make("sim:SafetyFilter/CartPole-v0")`` works from any code.
"""

from gymnasium.envs.registration import register, registry

ENV_IDS = {
    "SafetyFilter/CartPole-v0": "sim.envs.cartpole:CartPoleEnv",
    "SafetyFilter/Arm-v0": "sim.envs.arm:ArmEnv",
}
"""Registered environment ids and their entry points."""

for _env_id, _entry_point in ENV_IDS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry_point)

__all__ = ["ENV_IDS"]
