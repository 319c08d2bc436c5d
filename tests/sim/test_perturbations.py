"""Perturbations: each one does what it says, is seeded, and is recorded in info."""

from __future__ import annotations

import json

import numpy as np
import pybullet as p
import pytest

from sim.envs import ArmEnv, CartPoleEnv
from sim.perturbations import (
    DEFAULTS,
    ActionLatency,
    ActuatorSaturation,
    JointFriction,
    MassMismatch,
    ObservationNoise,
    Push,
    make_perturbation,
    make_perturbations,
)

DT = 1.0 / 240.0
UPRIGHT = [0.0, 0.0, 0.0, 0.0]


def run(env, actions, seed=0):
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for a in actions:
        obs, _, _, _, info = env.step(np.asarray(a, float))
        out.append((obs, info))
    return np.array([o for o, _ in out]), [i for _, i in out]


def test_push_at_given_time():
    """A 2 N, 0.05 s push on the pole at t = 0.1 s: force recorded for exactly 12 steps, the state
    is untouched before and changed after."""
    push = Push(magnitude=2.0, duration=0.05, times=[0.1], direction=(1.0, 0.0, 0.0), link=1)
    pushed = CartPoleEnv(render_mode=None, initial_state=UPRIGHT, perturbations=[push])
    calm = CartPoleEnv(render_mode=None, initial_state=UPRIGHT)
    x, infos = run(pushed, [[0.0]] * 60)
    x0, _ = run(calm, [[0.0]] * 60)
    forces = np.array([i["perturbations"][0]["force"] for i in infos[1:]])
    steps = np.flatnonzero(forces[:, 0])
    np.testing.assert_array_equal(steps, np.arange(24, 36))
    assert np.all(forces[steps] == [2.0, 0.0, 0.0]) and infos[-1]["perturbations"][0]["count"] == 1
    np.testing.assert_array_equal(x[:25], x0[:25])
    assert x[40, 2] > 0.005 and x[40, 3] > 0.1  # pushed toward +x at the COM: the pole tips to +θ
    pushed.close()
    calm.close()


def test_random_pushes_follow_interval():
    push = Push(magnitude=3.0, duration=0.02, interval=(0.2, 0.4), direction="x")
    env = CartPoleEnv(render_mode=None, initial_state=UPRIGHT, perturbations=[push], terminate_on=())
    _, infos = run(env, [[0.0]] * 480)
    forces = np.array([i["perturbations"][0]["force"] for i in infos[1:]])
    active = np.flatnonzero(forces[:, 0])
    starts = active[np.r_[True, np.diff(active) > 1]]
    count = infos[-1]["perturbations"][0]["count"]
    assert len(starts) == count and 5 <= count <= 10  # 2 s of pushes every 0.2 to 0.4 s
    gaps = np.diff(starts) * DT
    assert np.all((gaps >= 0.2 - DT) & (gaps <= 0.4 + DT))
    assert set(np.abs(forces[active, 0])) == {3.0} and len(set(np.sign(forces[active, 0]))) == 2
    env.close()


def test_latency_delays_by_k_steps_starting_from_u_goal():
    env = CartPoleEnv(render_mode=None, initial_state=UPRIGHT, perturbations=[ActionLatency(steps=3)])
    commands = [[f] for f in np.linspace(-1.0, 1.0, 20)]
    _, infos = run(env, commands)
    applied = [i["applied_action"][0] for i in infos[1:]]
    assert applied[:3] == [float(env.u_goal[0])] * 3  # the commands in flight at reset are u*
    assert applied[3:] == [c[0] for c in commands[:-3]]
    env.close()


def test_observation_noise_sigma_and_true_state():
    sigma = (0.01, 0.02, 0.003, 0.05)
    env = CartPoleEnv(render_mode=None, initial_state=UPRIGHT, perturbations=[ObservationNoise(sigma=sigma)])
    obs, infos = run(env, [[0.0]] * 1000)
    noise = obs - np.array([i["state"] for i in infos])
    np.testing.assert_allclose(noise.std(axis=0), sigma, rtol=0.1)
    assert np.all(np.array([i["state"] for i in infos]) == 0.0)  # the plant itself stays at rest
    np.testing.assert_array_equal(noise[-1], infos[-1]["perturbations"][0]["noise"])
    env.close()


def test_mass_mismatch_scales_dynamics_and_is_restored():
    """Doubling every mass halves the cart's response to a force; a new episode redraws the scale."""
    mismatch = MassMismatch(scale=(1.5, 2.5))
    env = CartPoleEnv(render_mode=None, initial_state=UPRIGHT, perturbations=[mismatch])
    nominal = CartPoleEnv(render_mode=None, initial_state=UPRIGHT)
    x, infos = run(env, [[1.0]])
    x0, _ = run(nominal, [[1.0]])
    scale = infos[-1]["perturbations"][0]["drawn_scale"]
    assert 1.5 <= scale <= 2.5
    assert p.getDynamicsInfo(env.body, 1, physicsClientId=env.client_id)[0] == pytest.approx(0.1 * scale)
    assert x[1, 1] == pytest.approx(x0[1, 1] / scale, rel=1e-9)
    _, infos = run(env, [], seed=1)
    assert infos[0]["perturbations"][0]["drawn_scale"] != scale
    env.close()
    nominal.close()


def test_mass_mismatch_scales_the_push_task_cube_and_restores_it():
    """The push task's mismatch also draws the cube's mass (0.1 kg nominal), independently of the arm's;
    the next episode draws again, an env without the perturbation keeps the URDF's mass, and a payload on
    a plant that manipulates nothing is refused."""
    from sim.envs.arm_push import ArmPushEnv

    def cube_mass(env) -> float:
        return p.getDynamicsInfo(env.cube, -1, physicsClientId=env.client_id)[0]

    mismatch = make_perturbation("mass_mismatch", "arm_push")  # drawn from the episode seed
    env = ArmPushEnv(render_mode=None, perturbations=[mismatch])
    env.reset(seed=0)
    drawn = mismatch.record()["drawn_payload"]
    assert 0.5 <= drawn <= 2.0 and cube_mass(env) == pytest.approx(0.1 * drawn, rel=1e-12)
    assert 0.8 <= mismatch.record()["drawn_scale"] <= 1.2
    env.reset(seed=1)
    assert mismatch.record()["drawn_payload"] != drawn
    assert cube_mass(env) == pytest.approx(0.1 * mismatch.record()["drawn_payload"], rel=1e-12)
    env.close()
    nominal = ArmPushEnv(render_mode=None)
    nominal.reset(seed=0)
    assert cube_mass(nominal) == pytest.approx(0.1, rel=1e-12)
    nominal.close()
    cartpole = CartPoleEnv(render_mode=None, initial_state=UPRIGHT, perturbations=[MassMismatch(payload=2.0)])
    with pytest.raises(ValueError, match="manipulates no object"):
        cartpole.reset(seed=0)
    cartpole.close()


def test_coulomb_friction_holds_below_breakaway():
    """0.5 N Coulomb friction on the cart: a 0.3 N force does not move it, 1 N does."""
    friction = JointFriction(coulomb=(0.5, 0.0))
    env = CartPoleEnv(render_mode=None, initial_state=UPRIGHT, perturbations=[friction])
    x, _ = run(env, [[0.3]] * 60)
    assert np.max(np.abs(x[:, 0])) < 1e-6
    x, _ = run(env, [[1.0]] * 60)
    free = CartPoleEnv(render_mode=None, initial_state=UPRIGHT)
    x_free, _ = run(free, [[1.0]] * 60)
    assert 0.2 * x_free[-1, 0] < x[-1, 0] < 0.8 * x_free[-1, 0]
    env.close()
    free.close()


def test_viscous_damping_slows_a_joint():
    damping = JointFriction(viscous=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.02))
    env = ArmEnv(render_mode=None, perturbations=[damping])
    x0 = env.x_goal.copy()
    x0[13] = 1.0
    env.reset(options={"initial_state": x0})
    for _ in range(24):
        obs = env.step(env.u_goal)[0]
    assert 0.0 < obs[13] < 0.99  # decays, stably (0.02 N·m·s/rad is inside PyBullet's explicit bound)
    env.close()


def test_saturation_clips_to_fraction_of_limits():
    env = ArmEnv(render_mode=None, perturbations=[ActuatorSaturation(fraction=0.25)])
    command = np.array([300.0, -300.0, 10.0, 0.0, 0.0, 0.0, 0.0])
    _, infos = run(env, [command])
    np.testing.assert_array_equal(infos[-1]["applied_action"], [80.0, -80.0, 10.0, 0, 0, 0, 0])
    np.testing.assert_array_equal(infos[-1]["commanded_action"], command)
    assert infos[-1]["perturbations"][0]["saturated"]
    env.close()


def test_registry_and_records_are_json():
    assert make_perturbations("none", plant="cartpole") == []
    panel = make_perturbations("push+latency+obs_noise", plant="arm", seed=5)
    assert [type(q) for q in panel] == [Push, ActionLatency, ObservationNoise]
    assert panel[0].magnitude == DEFAULTS["arm"]["push"]["magnitude"] == 50.0
    assert len({q.seed for q in panel}) == 3
    assert make_perturbation("saturation", "cartpole", fraction=0.3).fraction == 0.3
    for name in ("push", "latency", "obs_noise", "mass_mismatch", "friction", "saturation"):
        for plant in ("cartpole", "arm"):
            assert make_perturbation(name, plant).to_dict()["name"] == name
    with pytest.raises(ValueError, match="unknown perturbation"):
        make_perturbations("gust", plant="arm")
    with pytest.raises(ValueError, match="interval"):
        Push(duration=0.5, interval=(0.1, 0.2))
    env = ArmEnv(render_mode=None, perturbations=make_perturbations(list(DEFAULTS["arm"]), plant="arm"))
    _, infos = run(env, [env.u_goal] * 5)
    assert [r["name"] for r in infos[-1]["perturbations"]] == list(DEFAULTS["arm"])
    json.dumps(infos[-1]["perturbations"])
    env.close()


def test_own_seed_repeats_the_realisation_across_env_seeds():
    def schedule(env_seed):
        env = CartPoleEnv(render_mode=None, perturbations=[Push(interval=(0.1, 0.3), duration=0.05, seed=11)])
        _, infos = run(env, [[0.0]] * 120, seed=env_seed)
        env.close()
        return [i["perturbations"][0]["force"] for i in infos[1:]]

    assert schedule(1) == schedule(2)
