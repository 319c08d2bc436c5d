"""The simulated plants (PyBullet, Gymnasium API)."""

from sim.envs.arm import ArmEnv
from sim.envs.base import SafetyEnv
from sim.envs.cartpole import CartPoleEnv

__all__ = ["ArmEnv", "CartPoleEnv", "SafetyEnv"]
