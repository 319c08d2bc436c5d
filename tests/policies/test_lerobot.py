"""LeRobot wrapping with a real, freshly trained (seconds) ACT on real PyBullet cart-pole demos:
SafePolicy, the ``lqr_safety_filter`` processor step, save/reload."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors

from filter import SafetyFilter
from policies import load_policy, make_policy
from policies.base import resolve_config
from policies.demos import make_env
from policies.lerobot import (
    STEP_NAME,
    LeRobotPolicy,
    LQRSafetyFilterStep,
    SafePolicy,
    append_safety_filter,
    load_pretrained,
    state_observation,
    with_observation,
)
from policies.train import probe, train

CONFIG = "configs/cartpole.yaml"
pytestmark = pytest.mark.slow  # the module fixture records demos and trains an ACT (~10 s)


@pytest.fixture(scope="module")
def act_dir(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("act")
    return train("cartpole", "act", out, steps=120, episodes=2, episode_steps=200, progress=False)


@pytest.fixture(scope="module")
def safety_filter():
    return SafetyFilter.from_config(resolve_config(CONFIG))


def _raw(policy: LeRobotPolicy, state: np.ndarray) -> torch.Tensor:
    """The unfiltered action of a freshly reset policy at ``state``."""
    policy.reset()
    return policy.select_action(state_observation(state))


def _boundary_states(design, count: int, seed: int) -> np.ndarray:
    """States well outside the demos, just inside the safe set (h ≈ 5 % of c)."""
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(np.linalg.inv(design.P))
    z = rng.standard_normal((count, design.n))
    z *= (np.sqrt(0.95 * design.level.c) / np.linalg.norm(z, axis=1))[:, None]
    return design.x_goal + z @ L.T


def _safe_and_unsafe(raw_policy, f):
    """A state whose raw ACT action the filter passes, and one it changes (checked independently)."""
    safe = np.array([0.0, 0.0, 0.01, 0.0])
    f.reset()
    assert f.filter(safe, _raw(raw_policy, safe).double().numpy()[0]).mode == "pass"
    for x in _boundary_states(f.design, 200, 0):
        f.reset()
        if f.filter(x, _raw(raw_policy, x).double().numpy()[0]).mode != "pass":
            return safe, x
    pytest.fail("the tiny ACT never commanded an unsafe action near the boundary of the safe set")


def test_saved_checkpoint_reloads_with_identical_actions(act_dir):
    info = json.loads((act_dir / "training.json").read_text())
    assert info["policy"] == "act" and info["settings"]["steps"] == 120
    states = np.array(info["probe"]["states"])
    reloaded = load_policy(act_dir)
    np.testing.assert_array_equal(probe(reloaded, states), np.array(info["probe"]["actions"]))
    # A second, independent load agrees too, through make_policy.
    again = make_policy("act", CONFIG, path=act_dir)
    np.testing.assert_array_equal(probe(again, states), probe(reloaded, states))
    assert isinstance(reloaded.policy, ACTPolicy) and reloaded.name == "act"


def test_safe_policy_changes_unsafe_and_keeps_safe_actions(act_dir, safety_filter):
    raw_policy = LeRobotPolicy.from_pretrained(act_dir)
    safe_x, unsafe_x = _safe_and_unsafe(raw_policy, safety_filter)
    sp = SafePolicy.from_pretrained(act_dir, safety_filter=CONFIG)

    sp.reset()
    raw = _raw(raw_policy, safe_x)
    out = sp.select_action(state_observation(safe_x))
    assert sp.last_decision.mode == "pass"
    assert torch.equal(out, raw)  # untouched, bit for bit

    sp.reset()
    raw = _raw(raw_policy, unsafe_x)
    out = sp.select_action(state_observation(unsafe_x))
    safety_filter.reset()
    expected = safety_filter.filter(unsafe_x, raw.double().numpy()[0])
    assert sp.last_decision.mode == expected.mode != "pass"
    assert not torch.equal(out, raw)
    assert out.shape == raw.shape and out.dtype == raw.dtype
    np.testing.assert_allclose(out.double().numpy()[0], expected.command, rtol=0, atol=1e-5)
    sp.reset()
    u = sp.act(unsafe_x)  # the Policy protocol: the filter's float64 command (OSQP warm starts differ)
    assert u.dtype == np.float64
    np.testing.assert_allclose(u, expected.command, rtol=0, atol=1e-9)

    # A filter object is used as is; the step records the config file it came from.
    own = SafePolicy(*load_pretrained(act_dir), safety_filter=safety_filter)
    assert own.safety_filter is safety_filter and own.step.config_path == safety_filter.config.source


def test_safe_policy_filters_every_chunk_action_against_the_current_state(act_dir):
    """ACT plans 10 actions from the chunk's first state; each one, as executed, is filtered at the
    state the plant is in *then* (closed loop in PyBullet, the raw twin fed the same states)."""
    policy, pre, post = load_pretrained(act_dir)
    assert policy.config.n_action_steps == 10
    sp = SafePolicy(policy, pre, post, safety_filter=CONFIG)
    twin = LeRobotPolicy.from_pretrained(act_dir)
    oracle = SafetyFilter.from_config(resolve_config(CONFIG))
    d = oracle.design
    tilt = np.array([0.0, 0.0, 1.0, 0.0])
    x0 = tilt * np.sqrt(0.9 * d.level.c / (tilt @ d.P @ tilt))  # inside S, near its edge: ~0.15 rad
    env = make_env("cartpole", initial_state=x0)
    x, _ = env.reset(seed=0)
    sp.reset()
    twin.reset()
    modes, states, raws = [], [], []
    for _ in range(25):  # not a multiple of the chunk: the queue is not empty at the end
        raw = twin.select_action(state_observation(x))
        applied = sp.act(x)
        dec = oracle.filter(x, raw.double().numpy()[0])
        assert sp.last_decision.barrier == pytest.approx(d.barrier(x), rel=1e-12)
        assert sp.last_decision.mode == dec.mode
        np.testing.assert_array_equal(applied, dec.command)
        modes.append(str(dec.mode))
        states.append(x)
        raws.append(raw.double().numpy()[0])
        x, _, terminated, _, _ = env.step(applied)
        assert not terminated
    env.close()
    # The raw actions 0..9 are one chunk planned at states[0], although the state moved meanwhile.
    twin.reset()
    with torch.inference_mode():
        chunk = twin.policy.predict_action_chunk(twin.preprocessor(state_observation(states[0])))
        chunk = twin.postprocessor(chunk).double().numpy()[0]
    np.testing.assert_allclose(np.array(raws[:10]), chunk[:10], atol=1e-5)
    assert np.abs(states[9] - states[0]).max() > 1e-3
    assert set(modes) != {"pass"}

    # reset() clears the ACT queue, the processors and the filter (counters, hysteresis, last decision).
    assert len(sp.policy._action_queue) > 0 and sp.safety_filter.counters["mode"]
    sp.reset()
    assert len(sp.policy._action_queue) == 0
    assert not sp.safety_filter.counters["mode"] and sp.last_decision is None


def test_processor_step_saves_reloads_and_filters(act_dir, safety_filter, tmp_path):
    policy, pre, post = load_pretrained(act_dir)
    raw_policy = LeRobotPolicy(policy, pre, post)
    safe_x, unsafe_x = _safe_and_unsafe(raw_policy, safety_filter)
    safe_post = append_safety_filter(post, CONFIG)
    assert isinstance(safe_post.steps[-1], LQRSafetyFilterStep)
    with pytest.raises(ValueError, match="already has"):
        append_safety_filter(safe_post, CONFIG)

    # Saved with the policy, restored by LeRobot's own factory once policies.lerobot is imported.
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    safe_post.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "policy_postprocessor.json").read_text())
    entry = saved["steps"][-1]
    assert entry["registry_name"] == STEP_NAME and entry["config"] == {"config_path": CONFIG}
    pre2, post2 = make_pre_post_processors(policy.config, pretrained_path=str(tmp_path))
    step = post2.steps[-1]
    assert isinstance(step, LQRSafetyFilterStep) and step.config_path == CONFIG
    post2 = with_observation(post2)

    for x, expect_pass in ((safe_x, True), (unsafe_x, False)):
        policy.reset()
        obs = state_observation(x)
        with torch.inference_mode():
            a_norm = policy.select_action(pre2(dict(obs)))
        raw = post(a_norm)  # the plain postprocessor: physical units, unfiltered
        step.reset()
        out = post2((a_norm, obs))
        safety_filter.reset()
        expected = safety_filter.filter(x, raw.double().numpy()[0])
        assert (step.last_decision.mode == "pass") is expect_pass
        assert step.last_decision.mode == expected.mode
        if expect_pass:
            assert torch.equal(out, raw)
        else:
            assert not torch.equal(out, raw)
            np.testing.assert_allclose(out.double().numpy()[0], expected.command, atol=1e-5)
        # Without the observation the step refuses rather than pass the action through unfiltered.
        with pytest.raises(ValueError, match="raw observation"):
            post2(a_norm)

    # A SafePolicy over the reloaded pipeline uses that step instead of adding a second one.
    sp = SafePolicy(policy, pre2, post2)
    assert sp.step is step and sum(isinstance(s, LQRSafetyFilterStep) for s in sp.postprocessor.steps) == 1
    with pytest.raises(ValueError, match="already has"):
        SafePolicy(policy, pre2, post2, safety_filter=CONFIG)


def test_policybench_replays_a_trained_act_traced_and_eager_to_the_same_actions(act_dir, capsys):
    from sim import policybench

    argv = ["--sim", "cartpole", "--policy", "act", "--checkpoint", str(act_dir), "--steps", "40"]
    assert policybench.main([*argv, "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert "max |action difference| 0," in out and "graph used: True" in out, out
