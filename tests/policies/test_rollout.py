"""Closed-loop evaluation in the real PyBullet cart-pole, with and without the filter."""

from __future__ import annotations

import numpy as np

from filter import SafetyFilter
from policies import make_policy
from policies.base import resolve_config
from policies.demos import PLANTS, make_env
from policies.rollout import evaluate, run_episode

CONFIG = "configs/cartpole.yaml"


def test_expert_succeeds_and_sign_flip_fails_unless_filtered():
    lqr = evaluate("cartpole", make_policy("lqr", CONFIG), episodes=2, steps=600)
    assert lqr["successes"] == 2 and lqr["seeds"] == [1000, 1001]
    flip = make_policy("sign_flip", CONFIG)
    assert evaluate("cartpole", flip, episodes=2, steps=600)["successes"] == 0
    # The filter keeps the pole up under the sign-flipped policy (it need not make it settle).
    env = make_env("cartpole", **PLANTS["cartpole"].eval_env)
    f = SafetyFilter.from_config(resolve_config(CONFIG))
    raw = run_episode(env, flip, 600, seed=1000)
    safe = run_episode(env, flip, 600, seed=1000, safety_filter=f)
    env.close()
    assert raw.terminated and raw.steps < 600
    assert not safe.terminated and safe.steps == 600 and np.abs(safe.states[:, 2]).max() < 0.3
    assert {"project", "fallback"} <= set(safe.modes)


def test_run_episode_records_raw_and_applied_commands():
    env = make_env("cartpole", **PLANTS["cartpole"].eval_env)
    f = SafetyFilter.from_config(resolve_config(CONFIG))
    ep = run_episode(env, make_policy("nan", CONFIG, rate=0.2), 200, seed=3, safety_filter=f)
    env.close()
    assert ep.steps == 200 and not ep.terminated and len(ep.modes) == 200
    bad = ~np.isfinite(ep.commands).all(axis=1)
    assert bad.any() and np.isfinite(ep.applied).all()
    assert all(ep.modes[i] == "fallback" for i in np.flatnonzero(bad))
    assert ep.states.shape == (201, 4)
