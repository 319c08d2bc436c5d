"""Simulations: PyBullet cart-pole and 7-DoF arm as Gymnasium environments, perturbations,
linearization and the filter-in-the-loop wrapper; the benchmark is :mod:`sim.bench`.

Importing ``sim`` registers a Gymnasium id for every plant of the registry
(:data:`policies.plants.PLANTS`: ``SafetyFilter/CartPole-v0``, ``SafetyFilter/Arm-v0``), so
``gymnasium.make("sim:SafetyFilter/CartPole-v0")`` works from any code.
"""

from __future__ import annotations

from gymnasium.envs.registration import load_env_creator, register, registry

from policies.plants import PLANTS

__all__ = ["ENV_IDS", "env_class"]

ENV_IDS: dict[str, str] = {plant.gym_id: name for name, plant in PLANTS.items()}
"""Registered environment id → plant name (the registry's entries, derived, not a second list)."""

for _plant in PLANTS.values():
    if _plant.gym_id not in registry:
        register(id=_plant.gym_id, entry_point=_plant.entry_point, max_episode_steps=_plant.max_episode_steps)


def env_class(plant: str) -> type:
    """The environment class of a registry plant (its ``entry_point``), for direct construction."""
    return load_env_creator(PLANTS[plant].entry_point)
