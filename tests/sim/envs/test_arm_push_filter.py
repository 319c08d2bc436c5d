"""The filter of configs/arm_push.yaml (rigid-body arm in acceleration coordinates) through a whole nominal
push in PyBullet with the scripted expert: certified, hardly intervening, and the push still succeeds."""

from __future__ import annotations

from pathlib import Path

import gymnasium
import numpy as np
import pybullet as p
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


def test_the_table_points_are_the_flange_end_of_link_7s_collision_box():
    """configs/arm_push.yaml's table points are the corners of the flange end of link 7's collision box
    (PyBullet's local AABB of the link, rounded outward to 0.1 mm). Wherever link 7 points down, the lowest of
    their heights on the filter's model is the bottom of the AABB by which the env flags ``link_below_table``:
    never above it, at most 0.2 mm below."""
    f = SafetyFilter.from_config(CONFIG)
    table = [i for i, bound in enumerate(f.config.point_bounds()) if bound[0].startswith("table ")]
    assert len(table) == 4
    env = gymnasium.make("SafetyFilter/ArmPush-v0", render_mode=None)
    rng = np.random.default_rng(0)
    down = 0
    try:
        env.reset(seed=0)
        arm, cid = env.unwrapped, env.unwrapped._cid
        link7 = arm.joints[6]
        for _ in range(300):
            q = rng.uniform(-2.0, 2.0, 7)
            for joint, angle in zip(arm.joints, q, strict=True):
                p.resetJointState(arm.body, joint, angle, physicsClientId=cid)
            state = p.getLinkState(arm.body, link7, computeForwardKinematics=True, physicsClientId=cid)
            if p.getMatrixFromQuaternion(state[5])[8] >= 0.0:  # link 7's z axis up: its other end is lower
                continue
            bottom = p.getAABB(arm.body, link7, physicsClientId=cid)[0][2] - arm._base[2]
            gap = bottom - f.design.table.heights(q)[table].min()
            assert 0.0 <= gap <= 2e-4, (q, gap)
            down += 1
    finally:
        env.close()
    assert down > 100
