"""Numerical linearization against the analytic cart-pole and the committed arm artifact."""

from __future__ import annotations

import json

import numpy as np
import pytest

from filter import SafetyFilter, load_config
from sim.envs import ArmEnv, CartPoleEnv
from sim.envs.arm import Q_GOAL, TORQUE_LIMITS, VELOCITY_LIMITS
from sim.linearize import dumps, linearize, main, plant_model
from tests.conftest import CONFIGS


def test_cartpole_matches_analytic_model():
    """PyBullet's cart-pole is the analytic model of configs/cartpole.yaml, to 1e-9."""
    A0, B0 = load_config(CONFIGS / "cartpole.yaml").matrices()
    env = CartPoleEnv(render_mode=None)
    A, B = linearize(env, env.x_goal, env.u_goal)
    env.close()
    np.testing.assert_allclose(A, A0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(B, B0, rtol=0, atol=1e-9)


def test_arm_artifact_reproduces():
    """Re-running the arm linearization gives the committed file: the same keys, shapes and metadata, and
    the same values to 1e-9 (not byte for byte: the last float digits differ between CPUs)."""
    committed_text = (CONFIGS / "arm_model.json").read_text()
    committed = json.loads(committed_text)
    model = plant_model("arm")
    assert list(model) == list(committed)
    for key in ("A", "B", "x_goal", "u_goal"):
        assert np.shape(model[key]) == np.shape(committed[key]), key
        np.testing.assert_allclose(model[key], committed[key], rtol=0, atol=1e-9, err_msg=key)
    for key in model.keys() - {"A", "B", "x_goal", "u_goal", "pybullet"}:
        assert model[key] == committed[key], key
    assert json.loads(dumps(committed)) == committed  # the writer round-trips
    assert committed["generator"] == "sim.linearize" and committed["urdf"] == "kuka_iiwa/model.urdf"
    assert len(committed["urdf_sha256"]) == 64 and committed["dt"] == pytest.approx(1 / 240)


def test_arm_model_structure():
    """x̃ = [q − q*, q̇]: A = [[0, I], [−M⁻¹ ∂g/∂q, 0]] (no damping), B = [[0], [M⁻¹]], u* = g(q*)."""
    model = json.loads((CONFIGS / "arm_model.json").read_text())
    A, B = np.array(model["A"]), np.array(model["B"])
    env = ArmEnv(render_mode=None)
    Minv = np.linalg.inv(env.mass_matrix(Q_GOAL))
    np.testing.assert_allclose(model["u_goal"], env.bias_torque(Q_GOAL, np.zeros(7)), rtol=0, atol=1e-12)
    env.close()
    np.testing.assert_array_equal(A[:7, :7], 0.0)
    np.testing.assert_array_equal(A[:7, 7:], np.eye(7))
    assert np.max(np.abs(A[7:, 7:])) < 1e-6
    np.testing.assert_array_equal(B[:7], 0.0)
    np.testing.assert_allclose(B[7:], Minv, rtol=0, atol=1e-7)
    assert np.max(np.linalg.eigvals(A).real) == pytest.approx(4.655, abs=1e-3)  # open loop unstable


def test_arm_config_design():
    """configs/arm.yaml loads (the model from the artifact), is a stable design and has a barrier level."""
    f = SafetyFilter.from_config(CONFIGS / "arm.yaml")
    d = f.design
    env = ArmEnv(render_mode=None)
    np.testing.assert_array_equal(d.x_goal, env.x_goal)
    np.testing.assert_allclose(d.u_goal, env.u_goal, atol=1e-12)
    assert d.state_names == env.state_names and d.input_names == env.input_names
    np.testing.assert_array_equal(d.u_max, TORQUE_LIMITS)
    np.testing.assert_array_equal(d.x_max, np.r_[env.position_upper, VELOCITY_LIMITS])
    env.close()
    assert d.spectral_radius < 1 and d.ctrb_rank == 14 and d.level.c > 0


def test_linear_model_predicts_the_arm():
    """Closed-loop LQR from a 2 mrad offset on every joint over 0.5 s: the sim and the discrete model
    agree to 3 % of the offset (positions) and of the peak rate (velocities); the gap is semi-implicit
    Euler against ZOH plus second-order terms."""
    d = SafetyFilter.from_config(CONFIGS / "arm.yaml").design
    env = ArmEnv(render_mode=None)
    x = x_model = d.x_goal + np.r_[np.full(7, 0.002), np.zeros(7)]
    env.reset(options={"initial_state": x})
    sim_run, model_run = [x], [x_model]
    for _ in range(120):
        x = env.step(d.lqr(x))[0]
        x_model = d.step(x_model, d.lqr(x_model))
        sim_run.append(x)
        model_run.append(x_model)
    env.close()
    gap = np.abs(np.array(sim_run) - np.array(model_run))
    assert gap[:, :7].max() < 0.03 * 0.002
    assert gap[:, 7:].max() < 0.03 * np.abs(np.array(model_run)[:, 7:]).max()


def test_not_an_equilibrium_is_refused():
    env = CartPoleEnv(render_mode=None)
    with pytest.raises(ValueError, match="not an equilibrium"):
        linearize(env, np.array([0.0, 0.0, 0.3, 0.0]), np.zeros(1))
    env.close()


def test_cli_writes_cartpole_model(tmp_path, capsys):
    out = tmp_path / "cartpole_model.json"
    assert main(["cartpole", "--out", str(out)]) == 0
    model = json.loads(out.read_text())
    assert model["plant"] == "cartpole" and np.array(model["A"]).shape == (4, 4)
    assert [s["name"] for s in model["states"]] == ["x", "x_dot", "theta", "theta_dot"]
    assert "wrote" in capsys.readouterr().out
