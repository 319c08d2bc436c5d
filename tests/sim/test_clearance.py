"""sim.clearance on the real PyBullet arm: link heights at known postures and over a recorded push episode."""

from __future__ import annotations

import numpy as np
import pytest

from sim.bench.episode import run_episode
from sim.bench.matrix import EpisodeSpec
from sim.bench.record import read_trace
from sim.clearance import lowest_heights, main, run_clearance
from sim.envs.arm_push import Q_GOAL, ArmPushEnv


@pytest.fixture
def env():
    e = ArmPushEnv()
    e.reset(seed=0)
    yield e
    e.close()


def test_at_the_goal_link_7_is_lowest_near_the_tool_height_and_a_dive_goes_below(env):
    at_goal = lowest_heights(env, np.array([Q_GOAL]), [4, 5, 6])[0]
    assert 0.18 < at_goal[2] < 0.2 < at_goal[0]  # the tool point is 0.2 m above the table at q*
    dive = np.array(Q_GOAL, dtype=float)
    dive[1] += 0.6  # the shoulder forward: the wrist into the table
    assert np.all(lowest_heights(env, dive[None], [4, 5, 6])[0] < 0.0)


def test_a_runs_push_traces_give_the_lowest_height_per_policy_and_filter(tmp_path, env, capsys):
    rec = run_episode(EpisodeSpec("arm_push", "push_expert", "off", "none", 0, 40), tmp_path)
    trace = read_trace(tmp_path / rec["trace"])
    q = np.column_stack([trace[f"x_q{i}"] for i in range(1, 8)])
    result = run_clearance(tmp_path, [5, 6])
    low, where = result[("push_expert", "off")]
    assert list(result) == [("push_expert", "off")] and where == [rec["trace"].split("/")[-1]] * 2
    np.testing.assert_allclose(low, lowest_heights(env, q, [5, 6]).min(axis=0), atol=1e-12)
    assert main([str(tmp_path), "--links", "6", "7"]) == 0
    assert "link 7" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([str(tmp_path / "missing")])
