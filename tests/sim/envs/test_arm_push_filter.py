"""The filter of configs/arm_push.yaml (rigid-body arm in acceleration coordinates) through a whole nominal
push in PyBullet with the scripted expert: certified, hardly intervening, and the push still succeeds."""

from __future__ import annotations

from pathlib import Path

import gymnasium
import numpy as np
import pybullet_data

import sim  # noqa: F401  (registers the environments)
from filter import SafetyFilter
from filter.dynamics import RigidBodyArm
from policies import make_policy
from tests.conftest import CONFIGS

CONFIG = CONFIGS / "arm_push.yaml"


def test_the_shipped_urdf_is_the_simulated_one():
    shipped = (CONFIGS / "kuka_iiwa.urdf").read_bytes()
    assert shipped == (Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf").read_bytes()
    assert RigidBodyArm(CONFIGS / "kuka_iiwa.urdf").nv == 7


def test_a_filtered_nominal_expert_push_is_certified_and_left_alone():
    f = SafetyFilter.from_config(CONFIG)
    expert = make_policy("push_expert", CONFIG)
    env = gymnasium.make("SafetyFilter/ArmPush-v0", render_mode=None)
    certified = changed = steps = 0
    try:
        obs, info = env.reset(seed=0)
        expert.reset(seed=0)
        for _ in range(2400):
            tau_pi = expert.act(obs)
            dec = f.filter(np.asarray(obs[:14], dtype=float), tau_pi)
            assert np.all(dec.command >= f.design.u_min) and np.all(dec.command <= f.design.u_max)
            steps += 1
            certified += dec.certified
            changed += not np.array_equal(dec.command, tau_pi)
            obs, _, terminated, truncated, info = env.step(dec.command)
            if terminated or truncated:
                break
    finally:
        env.close()
    assert steps > 1000  # the push takes seconds: the episode ran
    assert certified / steps >= 0.95
    assert changed / steps <= 0.10
    assert info["success"] and info["unsafe_steps"] == 0
