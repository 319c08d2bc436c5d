"""Stress policies, the LQR expert and the policy factory, on the real filter designs (no torch)."""

from __future__ import annotations

import numpy as np
import pytest

from filter import SafetyFilter
from policies import POLICY_NAMES, LQRPolicy, Policy, make_policy
from policies.base import resolve_config
from policies.stress import STRESS_POLICIES, Adversarial, Delayed, Frozen, NaNEmitting

CONFIGS = ["configs/cartpole.yaml", "configs/arm.yaml"]


@pytest.fixture(scope="module", params=CONFIGS)
def config(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def design(config):
    return SafetyFilter.from_config(resolve_config(config)).design


def _states(design, steps: int, seed: int) -> np.ndarray:
    """A fixed state sequence inside the safe set (the policies under test are open-loop here)."""
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(np.linalg.inv(design.P))
    z = rng.standard_normal((steps, design.n))
    z *= (0.5 * np.sqrt(design.level.c) / np.linalg.norm(z, axis=1))[:, None]
    return design.x_goal + z @ L.T


def _run(policy: Policy, states: np.ndarray, seed: int | None) -> np.ndarray:
    policy.reset(seed=seed)
    return np.array([policy.act(x) for x in states])


def test_names_and_protocol(config):
    assert set(POLICY_NAMES) >= {"lqr", "act", "diffusion", "mlp", *STRESS_POLICIES}
    assert set(STRESS_POLICIES) == {
        "noisy",
        "biased",
        "delayed",
        "frozen",
        "sign_flip",
        "bang_bang",
        "adversarial",
        "nan",
    }
    for name in ("lqr", *STRESS_POLICIES):
        p = make_policy(name, config, **({} if name == "lqr" else {"seed": 1}))
        assert isinstance(p, Policy)
        assert p.name == name
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("nonsense", config)


def test_lqr_policy_is_the_design_law(design, config):
    states = _states(design, 20, 0)
    u = _run(LQRPolicy(config), states, None)
    expected = np.clip(design.u_goal - (states - design.x_goal) @ design.K.T, design.u_min, design.u_max)
    np.testing.assert_allclose(u, expected, rtol=0, atol=1e-12)
    assert u.dtype == np.float64 and u.shape == (20, design.m)


@pytest.mark.parametrize("name", sorted(STRESS_POLICIES))
def test_deterministic_per_seed(name, design, config):
    states = _states(design, 300, 1)
    p = make_policy(name, config, seed=5)
    a, b = _run(p, states, 11), _run(p, states, 11)
    np.testing.assert_array_equal(a, b)  # NaN positions included
    # A second instance built with the same constructor seed replays the same first episode.
    np.testing.assert_array_equal(_run(make_policy(name, config, seed=5), states, None), _run(p, states, 5))
    if name not in ("sign_flip", "adversarial"):  # those two have no randomness on these states
        assert not np.array_equal(a, _run(p, states, 12), equal_nan=True), "another seed, same episode"
    assert a.dtype == np.float64 and a.shape == (300, design.m)
    if name != "nan":
        assert np.all(np.isfinite(a))
        assert np.all(a >= design.u_min - 1e-12) and np.all(a <= design.u_max + 1e-12)


def test_perturbations_do_what_they_say(design, config):
    states = _states(design, 200, 2)
    lqr = _run(LQRPolicy(config), states, None)
    half = (design.u_max - design.u_min) / 2

    flip = _run(make_policy("sign_flip", config), states, 0)
    np.testing.assert_allclose(flip, np.clip(2 * design.u_goal - lqr, design.u_min, design.u_max))

    biased = make_policy("biased", config, bias=0.1)
    b = _run(biased, states, 3)
    unclipped = np.abs(lqr + biased.offset) < design.u_max  # rows where the clip is inactive
    np.testing.assert_allclose(
        (b - lqr)[unclipped.all(1)], np.broadcast_to(biased.offset, b.shape)[unclipped.all(1)]
    )
    np.testing.assert_allclose(np.abs(biased.offset), 0.1 * half)

    delayed = Delayed(config, delay=7)
    d = _run(delayed, states, 0)
    np.testing.assert_array_equal(d[7:], lqr[:-7])
    np.testing.assert_array_equal(d[:7], np.broadcast_to(lqr[0], (7, design.m)))

    frozen = Frozen(config, freeze_after=(20, 60))
    f = _run(frozen, states, 4)
    k = frozen.t_freeze
    assert 20 <= k <= 60
    np.testing.assert_array_equal(f[:k], lqr[:k])
    np.testing.assert_array_equal(f[k:], np.broadcast_to(lqr[k - 1], (200 - k, design.m)))

    bang = _run(make_policy("bang_bang", config, dwell=10), states, 0)
    assert np.all((bang == design.u_min) | (bang == design.u_max))
    switches = np.count_nonzero(np.diff(bang, axis=0)) / bang.shape[1]
    assert 5 < switches < 60  # about 200 / 10

    noisy = _run(make_policy("noisy", config, sigma=0.01), states, 0)
    resid = (noisy - lqr) / half
    assert 0.005 < resid.std() < 0.02


def test_nan_rate(design, config):
    states = _states(design, 2000, 3)
    u = _run(NaNEmitting(config, rate=0.1), states, 0)
    bad = ~np.isfinite(u).all(axis=1)
    assert 0.07 < bad.mean() < 0.13
    np.testing.assert_array_equal(u[~bad], _run(LQRPolicy(config), states[~bad], None))


def test_adversarial_maximizes_predicted_value(design, config):
    """The command is a box vertex, grows V(x⁺) beyond what LQR gives, and (one input: both vertices
    checked) is the exact maximizer."""
    adv = Adversarial(config)
    adv.reset(seed=0)

    def v_next(x, u):
        e = design.step(x, u) - design.x_goal
        return e @ design.P @ e

    for x in _states(design, 50, 4):
        u = adv.act(x)
        assert np.all((u == design.u_min) | (u == design.u_max))
        assert v_next(x, u) > v_next(x, design.lqr(x))
        if design.m == 1:
            assert v_next(x, u) >= max(v_next(x, design.u_min), v_next(x, design.u_max))


def test_filter_intervenes_on_stress_but_passes_the_expert(design, config):
    f = SafetyFilter.from_config(resolve_config(config))
    states = _states(design, 100, 5)
    modes = {}
    for name in ("lqr", "adversarial", "nan"):
        p = make_policy(name, config, **({} if name == "lqr" else {"seed": 0}))
        p.reset(seed=0)
        f.reset()
        modes[name] = [str(f.filter(x, p.act(x)).mode) for x in states]
    assert set(modes["lqr"]) == {"pass"}
    assert modes["adversarial"].count("pass") < 10
    assert "fallback" in modes["nan"]
