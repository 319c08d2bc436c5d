"""One plant registry: ``import sim`` registers every plant of :data:`policies.plants.PLANTS`."""

from __future__ import annotations

import gymnasium

import sim
from policies.base import resolve_config
from policies.plants import PLANTS
from sim.envs.base import SafetyEnv


def test_every_registry_plant_is_registered_with_its_entry_point_and_limit():
    assert set(sim.ENV_IDS.values()) == set(PLANTS)
    for name, plant in PLANTS.items():
        spec = gymnasium.spec(plant.gym_id)
        assert spec.entry_point == plant.entry_point and spec.max_episode_steps == plant.max_episode_steps
        assert sim.ENV_IDS[plant.gym_id] == name and plant.env_id == f"sim:{plant.gym_id}"
        assert issubclass(sim.env_class(name), SafetyEnv) and resolve_config(plant.config).is_file()


def test_violations_are_the_envs_own():
    for name in ("cartpole", "arm"):
        env = sim.env_class(name)(render_mode=None)
        _, info = env.reset(seed=0)
        _, _, _, _, info = env.step(env.u_goal)
        assert tuple(info["violations"]) == PLANTS[name].violations
        env.close()
