"""Actuation delay (``model.delay_steps``): the augmented model is the delayed plant, the filter keeps the
commands in flight, and on the arm with the panel's 2-step latency the delay-aware filter is safe where
the delay-unaware one is not."""

import numpy as np
import pytest
import yaml

from filter import FilterConfig, Reason, SafetyFilter
from filter.cli import main as cli_main
from filter.config import ConfigError, load_config
from filter.design import Design, augment_delay
from tests.conftest import ARM, CARTPOLE


def config(path, delay: int, **barrier) -> FilterConfig:
    raw = yaml.safe_load(path.read_text())
    raw["model"] = {**raw["model"], "delay_steps": delay}
    raw["barrier"] = {**raw.get("barrier", {}), **barrier}
    raw["source"] = str(path)
    return FilterConfig.model_validate(raw)


# The arm's barrier band δ = 0.005 exceeds the LQR decrease rate σ = 3.1e-4 of the 2-step augmented
# design (the design refuses it); 1e-4 is inside it and 40x above the condition's rounding bound.
ARM_DELAYED = {"robustness": 1e-4}


class DelayedPlant:
    """The plant's discrete linear model with a queue of ``d`` commands in flight (initially u*)."""

    def __init__(self, design: Design, x0: np.ndarray, delay: int):
        self.d, self.x = design, np.array(x0, float)
        self.queue = [design.u_goal.copy() for _ in range(delay)]

    def step(self, u: np.ndarray) -> np.ndarray:
        self.queue.append(np.array(u, float))
        acting = self.queue.pop(0)
        self.x = self.d.step(self.x, acting)
        return self.x

    def z(self) -> np.ndarray:
        return np.concatenate([self.x, *self.queue])


@pytest.mark.parametrize("path, delay", [(CARTPOLE, 1), (CARTPOLE, 3), (ARM, 2)])
def test_augmented_rollout_equals_the_delayed_plant(path, delay):
    plant = Design.from_config(config(path, 0))
    aug = Design.from_config(config(path, delay, **(ARM_DELAYED if path == ARM else {})))
    n, m = plant.n, plant.m
    assert (aug.n, aug.n_plant, aug.delay_steps) == (n + delay * m, n, delay)
    rng = np.random.default_rng(delay)
    x0 = plant.x_goal + 0.01 * rng.normal(size=n)
    queue = DelayedPlant(plant, x0, delay)
    z = queue.z()
    for _ in range(200):
        u = rng.uniform(plant.u_min, plant.u_max)
        queue.step(u)
        z = aug.step(z, u)
        np.testing.assert_allclose(z, queue.z(), rtol=1e-12, atol=1e-12)
    # the same with the bare matrices, in deviation coordinates
    A_z, B_z = augment_delay(plant.A_d, plant.B_d, delay)
    np.testing.assert_array_equal(A_z, aug.A_d)
    np.testing.assert_array_equal(B_z, aug.B_d)


def test_the_augmented_limits_are_the_state_box_and_the_input_box_on_every_slot():
    plant, aug = Design.load(ARM), Design.from_config(config(ARM, 2, **ARM_DELAYED))
    np.testing.assert_array_equal(aug.x_min, np.concatenate([plant.x_min, plant.u_min, plant.u_min]))
    np.testing.assert_array_equal(aug.x_max, np.concatenate([plant.x_max, plant.u_max, plant.u_max]))
    np.testing.assert_array_equal(aug.x_goal, np.concatenate([plant.x_goal, plant.u_goal, plant.u_goal]))
    assert aug.spectral_radius < 1
    # S respects every limit of the augmented box: its extent along each axis is within the box
    extent = np.sqrt(aug.level.c * np.diag(np.linalg.inv(aug.P)))
    assert np.all(aug.x_goal + extent <= aug.x_max) and np.all(aug.x_goal - extent >= aug.x_min)


def test_zero_delay_is_the_undelayed_design_bit_for_bit():
    a, b = Design.load(CARTPOLE), Design.from_config(config(CARTPOLE, 0))
    for name in ("A_d", "B_d", "K", "P", "x_goal", "x_min", "x_max"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
    assert a.level.c == b.level.c and a.n == a.n_plant == 4 and a.delay_steps == 0


def test_a_negative_delay_is_refused(tmp_path):
    raw = yaml.safe_load(CARTPOLE.read_text())
    raw["model"]["delay_steps"] = -1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match="model.delay_steps"):
        load_config(bad)


def test_the_filter_keeps_the_applied_commands_in_flight():
    f = SafetyFilter(config(CARTPOLE, 2))
    d = f.design
    rng = np.random.default_rng(0)
    applied = [d.u_goal.copy(), d.u_goal.copy()]
    for k in range(60):
        x = d.x_goal[:4] + rng.normal(0, 0.05, 4)
        command = [np.nan] if k % 7 == 3 else rng.uniform(-12.0, 12.0, 1)  # bad commands too
        dec = f.filter(x, command)
        # the decision was taken at z = [x; the last two applied commands]
        assert dec.barrier == pytest.approx(d.barrier(np.concatenate([x, *applied])), rel=1e-12, abs=1e-12)
        applied = [applied[1], dec.command]
    f.fallback([np.nan] * 4, Reason.STALE_COMMAND)  # a bad state's command is applied and pushed as well
    applied = [applied[1], f.decision().command]
    x = d.x_goal[:4]
    assert f.filter(x, [0.0]).barrier == pytest.approx(d.barrier(np.concatenate([x, *applied])), abs=1e-12)
    f.reset()
    assert f.filter(x, [0.0]).barrier == pytest.approx(d.level.c, abs=1e-12)  # ring back at u*


def steepest_growth(f: SafetyFilter, z: np.ndarray, sign: float) -> np.ndarray:
    """A command within the deviation threshold that grows V(z⁺) (sign +1) fastest on ``f``'s model."""
    d = f.design
    g = d.B_d.T @ d.P @ d.A_d @ (z - d.x_goal)
    direction = np.linalg.solve(d.W, g)
    scale = 0.95 * f.config.fallback.threshold / (np.sqrt(float(g @ direction)) or 1.0)
    return d.lqr(z) + sign * scale * direction


def run_delayed_arm(f: SafetyFilter, starts: list[np.ndarray], steps: int, seed: int) -> tuple[int, int]:
    """(steps with a state-limit violation, steps outside the delay-aware S) of ``f`` on the linear arm
    with a 2-step actuation delay, under commands that push V up, push it down, or are random."""
    plant = Design.load(ARM)
    aware = Design.from_config(config(ARM, 2, **ARM_DELAYED))
    rng = np.random.default_rng(seed)
    violations = outside = 0
    for x0 in starts:
        f.reset()
        sim = DelayedPlant(plant, x0, 2)
        for k in range(steps):
            z = sim.z() if f.design.delay_steps else sim.x  # what f's own model sees
            kind = (k // 50) % 3
            if kind == 2:
                u_pi = f.design.lqr(z) + rng.uniform(-0.03, 0.03, plant.m) * (plant.u_max - plant.u_min)
            else:
                u_pi = steepest_growth(f, z, 1.0 if kind == 0 else -1.0)
            sim.step(f.filter(sim.x, u_pi).command)
            violations += bool(np.any(sim.x < plant.x_min) or np.any(sim.x > plant.x_max))
            outside += aware.barrier(sim.z()) < 0
    return violations, outside


def test_delay_aware_filter_keeps_the_delayed_arm_safe_where_the_unaware_one_fails():
    aware = SafetyFilter(config(ARM, 2, **ARM_DELAYED))
    unaware = SafetyFilter(config(ARM, 0))
    d = aware.design
    rng = np.random.default_rng(1)
    L = np.linalg.cholesky(np.linalg.inv(d.P))
    starts = []
    while len(starts) < 4:  # plant states inside the aware S with u* in flight
        v = L @ rng.normal(size=d.n)
        z = d.x_goal + v * np.sqrt(d.level.c / float(v @ d.P @ v)) * rng.uniform(0.3, 0.9)
        z[d.n_plant :] = d.x_goal[d.n_plant :]
        if d.barrier(z) >= 0:
            starts.append(z[: d.n_plant])
    assert run_delayed_arm(aware, starts, 300, seed=2) == (0, 0)
    violations, outside = run_delayed_arm(unaware, starts, 300, seed=2)
    assert violations > 0 and outside > 0
    # why: the unaware LQR gain, applied 2 periods late, destabilizes the linear arm
    plant = unaware.design
    A_z, B_z = augment_delay(plant.A_d, plant.B_d, 2)
    K_late = np.hstack([plant.K, np.zeros((plant.m, 2 * plant.m))])
    assert np.abs(np.linalg.eigvals(A_z - B_z @ K_late)).max() > 1.0


def test_design_prints_the_plant_and_the_augmented_size(tmp_path, capsys):
    raw = yaml.safe_load(CARTPOLE.read_text())
    raw["model"]["delay_steps"] = 2
    path = tmp_path / "delayed.yaml"
    path.write_text(yaml.safe_dump(raw))
    assert cli_main(["design", str(path)]) == 0
    out = capsys.readouterr().out
    assert "4 plant states" in out and "2 steps" in out and "6 model states" in out, out


def test_barrier_of_a_plant_state_counts_the_commands_in_flight():
    """``SafetyFilter.barrier`` takes the plant's own state and appends the commands still in flight."""
    raw = yaml.safe_load(CARTPOLE.read_text())
    raw["model"]["delay_steps"] = 2
    raw["barrier"]["horizon"] = 0
    f = SafetyFilter(FilterConfig.model_validate(raw))
    x = np.array([0.0, 0.0, 0.02, 0.0])
    assert f.barrier(x) == pytest.approx(f.design.barrier(np.concatenate([x, [0.0, 0.0]])))
    d = f.filter(x, [2.0])
    assert f.barrier(x) == pytest.approx(f.design.barrier(np.concatenate([x, [0.0], d.command])))


@pytest.mark.parametrize(("path", "delay", "barrier"), [(CARTPOLE, 0, {}), (ARM, 2, ARM_DELAYED)])
def test_a_reset_filter_decides_bit_for_bit_as_a_new_one(path, delay, barrier):
    """After an episode of projections and fallbacks, ``reset`` leaves nothing behind: the next
    episode's commands equal a new filter's exactly (the projection's solver, its adaptive rho and warm
    start, included)."""

    def episode(f: SafetyFilter, seed: int) -> list[list[float]]:
        rng, d = np.random.default_rng(seed), f.design
        sim = DelayedPlant(Design.load(path), d.x_goal[: d.n_plant], delay)
        commands = []
        for k in range(150):
            z = sim.z() if delay else sim.x
            u_pi = steepest_growth(f, z, 1.0) if k % 3 else d.lqr(z) + rng.normal(0, 0.3, d.m)
            dec = f.filter(sim.x, u_pi)
            sim.step(dec.command)
            commands.append(dec.command.tolist())
        return commands

    used = SafetyFilter(config(path, delay, **barrier))
    episode(used, 1)
    assert used.counters["mode"].get("project", 0) > 10
    used.reset()
    assert episode(used, 2) == episode(SafetyFilter(config(path, delay, **barrier)), 2)


def test_a_command_applied_instead_of_the_filters_enters_the_commands_in_flight():
    """``applied`` replaces the newest command in flight (and the rate limit's reference): the next
    decision is taken at z = [x; the commands the plant really was sent]."""
    f = SafetyFilter(config(CARTPOLE, 2, rate_limit=[0.5]))
    d = f.design
    rng = np.random.default_rng(1)
    sent = [d.u_goal.copy(), d.u_goal.copy()]
    for k in range(31):  # the last period's command is not the filter's
        x = d.x_goal[:4] + rng.normal(0, 0.05, 4)
        dec = f.filter(x, rng.uniform(-12.0, 12.0, 1))
        assert dec.barrier == pytest.approx(d.barrier(np.concatenate([x, *sent])), rel=1e-12, abs=1e-12)
        u = dec.command if k % 2 else rng.uniform(-10.0, 10.0, 1)  # every other period, not the filter's
        if k % 2 == 0:
            f.applied(u)
        sent = [sent[1], u]
    assert abs(dec.command[0] - u[0]) > 1.0
    assert abs(f.filter(d.x_goal[:4], u + 0.4).command[0] - u[0]) <= 0.5  # rate-limited around u
