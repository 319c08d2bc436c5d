"""The rigid-body arm in acceleration coordinates (filter.dynamics) and the filter built on it, with the real
Pinocchio model of configs/kuka_iiwa.urdf and the real OSQP/HiGHS planners."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from filter import ConfigError, Design, Mode, Reason, SafetyFilter, load_config
from filter.dynamics import RigidBodyArm, TorqueObserver, acceleration_box, authority, symmetric
from tests.conftest import CONFIGS

CONFIG = CONFIGS / "arm_push.yaml"
URDF = CONFIGS / "kuka_iiwa.urdf"


@pytest.fixture(scope="module")
def arm() -> RigidBodyArm:
    return RigidBodyArm(URDF)


@pytest.fixture(scope="module")
def design() -> Design:
    return Design.load(CONFIG)


@pytest.fixture
def safety_filter() -> SafetyFilter:
    return SafetyFilter.from_config(CONFIG)


def _states(design: Design, count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(design.x_min, design.x_max, size=(count, design.n))


def test_torque_to_acceleration_and_back_round_trips(arm, design):
    rng = np.random.default_rng(1)
    for x in _states(design, 50, seed=2):
        q, v = x[:7], x[7:]
        tau = rng.uniform(design.u_min, design.u_max)
        a = arm.acceleration(q, v, tau)
        np.testing.assert_allclose(arm.torque(q, v, a), tau, rtol=0, atol=1e-9)
        # and the acceleration is M⁻¹(τ − n), the definition
        np.testing.assert_allclose(arm.mass_matrix(q) @ a + arm.bias(q, v), tau, rtol=0, atol=1e-9)


def test_the_mass_matrix_is_pinocchios_upper_triangle_mirrored(arm):
    """``symmetric`` gives the same bits as ``triu(U) + triu(U, 1)ᵀ`` (what it replaced), C-ordered as
    that was, from Pinocchio's Fortran-ordered upper triangle."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        upper = arm._crba(arm.model, arm.data, rng.uniform(-2.0, 2.0, arm.nv)).copy(order="F")
        full = symmetric(upper)
        np.testing.assert_array_equal(full, np.triu(upper) + np.triu(upper, 1).T)
        assert full.flags.c_contiguous and np.array_equal(full, full.T)


def test_the_design_is_the_exact_double_integrator(design):
    acc, dt, eye = design.acceleration, design.dt, np.eye(7)
    A_d = np.block([[eye, dt * eye], [np.zeros((7, 7)), eye]])
    B_d = np.vstack([dt**2 / 2 * eye, dt * eye])
    np.testing.assert_allclose(acc.A_d, A_d, rtol=0, atol=1e-14)
    np.testing.assert_allclose(acc.B_d, B_d, rtol=0, atol=1e-14)
    assert acc.input_units == ("rad/s^2",) * 7 and design.input_units == ("N*m",) * 7
    np.testing.assert_allclose(acc.u_goal, 0.0)
    assert acc.spectral_radius < 1.0


def test_the_plant_facing_design_is_exact_through_the_model(arm, design):
    np.testing.assert_allclose(design.u_goal, arm.gravity(design.x_goal[:7]), atol=1e-12)
    np.testing.assert_allclose(design.u_max, [320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0])
    x = design.x_goal + np.r_[np.full(7, 0.2), np.full(7, 0.3)]
    tau = design.u_goal + 5.0
    a = arm.acceleration(x[:7], x[7:], tau)
    np.testing.assert_allclose(design.step(x, tau), design.acceleration.step(x, a), atol=1e-13)
    a_lqr = design.acceleration.lqr(x)
    np.testing.assert_allclose(design.lqr(x), arm.torque(x[:7], x[7:], a_lqr), atol=1e-12)
    np.testing.assert_allclose(design.P, design.acceleration.P)
    assert design.level == design.acceleration.level


def test_the_acceleration_box_maps_into_the_torque_limits_on_the_state_box(arm, design):
    a_bar = design.acceleration.u_max
    np.testing.assert_array_equal(design.acceleration.u_min, -a_bar)
    share = a_bar / authority(arm, design.x_goal[:7], (design.u_min, design.u_max))
    np.testing.assert_allclose(share, share[0], rtol=1e-12)  # every joint the same share of its authority
    assert 0.1 < share[0] < 0.3  # sampled 0.20 × margin 0.9; far less would starve the push
    for x in _states(design, 2000, seed=7):  # a sample independent of the design's
        q, v = x[:7], x[7:]
        n = arm.bias(q, v)
        worst = np.abs(arm.mass_matrix(q)) @ a_bar  # max over the box of |(M a)_i|
        assert np.all(n + worst <= design.u_max) and np.all(n - worst >= design.u_min)


def test_the_acceleration_box_is_the_sampled_bound_times_the_margin(arm):
    lo, hi = np.full(7, -100.0), np.full(7, 100.0)
    x_lo = np.r_[np.full(7, -1.0), np.full(7, -1.0)]
    box = (lo, hi), (x_lo, -x_lo)
    shape = np.arange(1.0, 8.0)
    full = acceleration_box(arm, *box, samples=300, margin=1.0, shape=shape)
    np.testing.assert_allclose(full / shape, full[0], rtol=1e-12)  # the shape is kept
    half = acceleration_box(arm, *box, samples=300, margin=0.5, shape=shape)
    np.testing.assert_allclose(half, 0.5 * full, rtol=1e-12)
    with pytest.raises(ValueError, match="no acceleration box"):
        weak = (np.full(7, -1.0), np.full(7, 1.0))  # 1 N·m cannot hold the arm against gravity
        acceleration_box(arm, weak, box[1], samples=100, margin=1.0, shape=shape)


def test_a_pass_returns_the_policys_torque_bit_for_bit(safety_filter, design, arm):
    x = design.x_goal + np.r_[np.full(7, 0.02), np.zeros(7)]
    tau = design.lqr(x) + arm.mass_matrix(x[:7]) @ np.full(7, 2.0)  # 2 rad/s² more on every joint
    dec = safety_filter.filter(x, tau)
    assert dec.mode == "pass" and dec.certified
    assert np.array_equal(dec.command, tau)
    assert dec.correction == 0.0


def test_the_deviation_is_measured_in_torque(safety_filter, design):
    x = design.x_goal + np.r_[np.full(7, 0.05), np.zeros(7)]
    tau_lqr = design.lqr(x)
    W, threshold = design.W, safety_filter.config.fallback.threshold
    step = np.zeros(7)
    step[5] = 1.0 / np.sqrt(W[5, 5])  # one unit of ‖·‖_W on joint 6
    below = safety_filter.filter(x, tau_lqr + 0.9 * threshold * step)
    assert below.reason != Reason.DEVIATION
    safety_filter.reset()
    above = safety_filter.filter(x, tau_lqr + 1.1 * threshold * step)
    assert above.mode == "fallback" and above.reason == Reason.DEVIATION and above.certified
    np.testing.assert_allclose(above.lqr_command, tau_lqr, atol=1e-9)  # the LQR command, as a torque


def test_every_applied_torque_is_within_the_limits_even_outside_the_box(safety_filter, design):
    """Beyond the state box the acceleration box is not admissible: a fast spin of joint 1 needs more than
    the torque limits on joint 2; the filter then falls back to the LQR torque, clipped."""
    x = design.x_goal + np.r_[np.zeros(7), 25.0, np.zeros(6)]
    dec = safety_filter.filter(x, design.u_goal)
    assert np.all(dec.command >= design.u_min) and np.all(dec.command <= design.u_max)
    assert dec.mode == "fallback" and dec.reason == Reason.TORQUE_LIMIT and not dec.certified
    assert safety_filter.counters["reason"].get("torque_limit") == 1


def test_a_malformed_state_gets_gravity_compensation_at_the_goal(safety_filter, design):
    x = design.x_goal.copy()
    x[3] = np.nan
    dec = safety_filter.filter(x, design.u_goal)
    assert dec.reason == Reason.BAD_STATE
    np.testing.assert_array_equal(dec.command, design.u_goal)


def _raw() -> dict:
    raw = yaml.safe_load(CONFIG.read_text())
    raw["model"]["urdf"] = str(URDF)
    return raw


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r["model"].update(urdf="no_such_arm.urdf"), "model.urdf: cannot read URDF"),
        (lambda r: r["model"].update(urdf=str(CONFIG)), "model.urdf: cannot read URDF"),
        (lambda r: r.update(states=r["states"][:6] + r["states"][7:13]), "the URDF has 7 joints"),
        (lambda r: r.pop("weight"), "weight: a rigid_body model needs the torque metric"),
        (lambda r: r["model"].update(delay_steps=1), "model.delay_steps: not supported"),
        (lambda r: r["model"].update(observer=0.0), "model.observer: Input should be greater than 0"),
        (
            lambda r: r["model"].update(observer=1.5),
            "model.observer: Input should be less than or equal to 1",
        ),
        (lambda r: r.update(x_goal=r["x_goal"][:7] + [0.1] * 7), "x_goal: a rigid_body goal is at rest"),
    ],
)
def test_a_bad_rigid_body_config_is_refused_naming_the_field(tmp_path, change, message):
    raw = _raw()
    change(raw)
    path = tmp_path / "arm.yaml"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_inside_s_a_command_that_leaves_s_passes_when_a_verified_plan_brings_it_back(tmp_path, arm):
    """The push must leave S: the one-step condition (h(x⁺) ≥ (1 − γ)h(x) + δc) projects a command that takes
    V beyond 0.9c; with ``predictive_inside`` it passes, certified by its plan back into S."""
    raw = _raw()
    raw["barrier"]["predictive_inside"] = False
    path = tmp_path / "one_step_inside.yaml"
    path.write_text(yaml.safe_dump(raw))
    one_step, predictive = SafetyFilter.from_config(path), SafetyFilter.from_config(CONFIG)
    d = predictive.design
    x = d.x_goal.copy()
    x[0] += np.sqrt(0.92 * d.level.c / d.P[0, 0])  # q1 only: V = 0.92 c
    a = d.acceleration.lqr(x)
    a[0] = 5.0  # rad/s², away from q1* (the LQR pulls back)
    tau = arm.torque(x[:7], x[7:], a)
    blocked, passed = one_step.filter(x, tau), predictive.filter(x, tau)
    assert blocked.mode == "project" and blocked.barrier > 0.0
    assert passed.mode == "pass" and passed.certified and np.array_equal(passed.command, tau)
    assert d.value(d.step(x, tau)) > 0.92 * d.level.c  # it does move V outward


def test_external_reasons_and_malformed_commands_get_the_lqr_torque(safety_filter, design):
    x = design.x_goal + np.r_[np.full(7, 0.05), np.full(7, 0.1)]
    stale = safety_filter.fallback(x, Reason.STALE_COMMAND)
    assert stale.mode == "fallback" and stale.reason == Reason.STALE_COMMAND and stale.certified
    np.testing.assert_allclose(stale.command, design.lqr(x), atol=1e-9)  # in N·m, at the measured state
    safety_filter.reset()
    broken = safety_filter.filter(x, np.full(7, np.nan))
    assert broken.reason == Reason.BAD_COMMAND and np.all(np.isfinite(broken.command))
    np.testing.assert_allclose(broken.command, design.lqr(x), atol=1e-9)


def _euler(arm: RigidBodyArm, q: np.ndarray, v: np.ndarray, tau: np.ndarray, dt: float) -> tuple:
    """One semi-implicit Euler period of the rigid-body model under the torque ``tau`` (PyBullet's step)."""
    v_next = v + dt * arm.acceleration(q, v, tau)
    return q + dt * v_next, v_next


@pytest.mark.parametrize("gain", [1.0, 0.5])
def test_the_observer_recovers_a_constant_external_torque(arm, design, gain):
    """On the model with a constant external torque on top of the issued ones, the estimate after k periods
    is ``1 − (1 − α)^k`` of it; nothing is estimated before a torque is issued, nor after a reset."""
    rng = np.random.default_rng(3)
    tau_ext = rng.uniform(-1.0, 1.0, 7)
    observer = TorqueObserver(arm, design.dt, gain)
    q, v = design.x_goal[:7].copy(), np.zeros(7)
    assert not observer.update(q, v).any()
    for k in range(1, 6):
        tau = arm.gravity(q) + rng.uniform(-1.0, 1.0, 7)
        observer.issue(q, v, tau)
        q, v = _euler(arm, q, v, tau + tau_ext, design.dt)
        np.testing.assert_allclose(observer.update(q, v), (1.0 - (1.0 - gain) ** k) * tau_ext, atol=1e-8)
    observer.reset()
    assert not observer.update(q, v).any()


def test_the_filter_cancels_the_estimated_torque_and_decides_on_what_the_command_will_do(arm, design):
    """With the observer the decided acceleration is applied as ``M a + n − τ̂``, and a pass is the
    policy's torque bit for bit; on the model pushed by a constant external torque the arm then moves,
    from the second period on, exactly as the decisions say."""
    f = SafetyFilter.from_config(CONFIG)
    assert f.config.model.observer is not None
    tau_ext = np.array([20.0, -20.0, 5.0, 5.0, 1.0, 0.5, 0.1])
    x = design.x_goal.copy()
    for k in range(40):
        q, v = x[:7], x[7:]
        lqr = design.lqr(x)  # the plant-facing LQR torque, which knows nothing of the push
        r = f.filter(x, lqr)
        tau = r.command
        if r.mode is Mode.PASS:
            assert np.array_equal(tau, lqr)
        if k >= 1:  # the estimate is the last period's external torque, exactly
            a = arm.acceleration(q, v, tau + tau_ext)
            np.testing.assert_allclose(arm.torque(q, v, a) - tau_ext, tau, atol=1e-8)
            np.testing.assert_allclose(
                r.lqr_command, arm.torque(q, v, f.design.acceleration.lqr(x)) - tau_ext, atol=1e-8
            )
        x = np.concatenate(_euler(arm, q, v, tau + tau_ext, design.dt))


def test_a_command_applied_instead_of_the_filters_is_not_read_as_an_external_torque(arm, design):
    """When the plant is sent another torque than the filter's (its decisions evaluated on the side),
    ``applied`` tells the filter: the observer then estimates no external torque on the undisturbed model,
    where without it the difference would be read as one. Bad reports are refused."""
    reported, silent = SafetyFilter.from_config(CONFIG), SafetyFilter.from_config(CONFIG)
    with pytest.raises(ValueError, match="no decision yet"):
        reported.applied(np.zeros(7))
    x = design.x_goal.copy()
    x[1] += 0.05
    for _ in range(3):
        q, v = x[:7], x[7:]
        tau = design.lqr(x) + np.array([30.0, 30.0, 10.0, 10.0, 2.0, 1.0, 1.0])  # beyond the threshold
        r, s = reported.filter(x, tau), silent.filter(x, tau)
        assert r.mode is not Mode.PASS and s.mode is not Mode.PASS  # the filter's command is not τ
        reported.applied(tau)
        x = np.concatenate(_euler(arm, q, v, tau, design.dt))
        np.testing.assert_allclose(reported._observer.update(x[:7], x[7:]), 0.0, atol=1e-8)
        assert np.abs(silent._observer.update(x[:7], x[7:]) - (tau - s.command)).max() < 1e-6
    for bad in (np.zeros(6), [np.nan] * 7):
        with pytest.raises(ValueError, match="7 finite inputs"):
            reported.applied(bad)


def test_the_observer_keeps_a_pushed_arm_within_its_limits_in_pybullet(tmp_path):
    """PyBullet ArmPush-v0, the adversarial stress policy, a 50 N push on link 7 for 0.1 s at 0.5 s: the
    filter without the observer lets a joint exceed its limits, with it none does."""
    gymnasium = pytest.importorskip("gymnasium")
    import sim  # noqa: F401  (registers the environments)
    from policies import make_policy
    from sim.perturbations import make_perturbation

    raw = _raw()
    raw["model"].pop("observer")
    without = tmp_path / "arm_push.yaml"
    without.write_text(yaml.safe_dump(raw))
    unsafe = {}
    for label, config in (("with", CONFIG), ("without", without)):
        f, policy = SafetyFilter.from_config(config), make_policy("adversarial", CONFIG)
        policy.reset(seed=0)
        push = make_perturbation("push", "arm_push", seed=0, times=[0.5])
        env = gymnasium.make(
            "SafetyFilter/ArmPush-v0",
            render_mode=None,
            max_episode_steps=400,
            terminate_on=(),
            perturbations=[push],
        )
        try:
            _, info = env.reset(seed=0)
            unsafe[label] = 0
            for _ in range(400):
                x = info["state"]
                _, _, _, _, info = env.step(f.filter(x, policy.act(x)).command)
                unsafe[label] += info["unsafe"]
        finally:
            env.close()
    assert unsafe["without"] > 0 and unsafe["with"] == 0
