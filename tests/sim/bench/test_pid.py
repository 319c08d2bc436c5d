"""The PID baseline of the seed's comparison: it balances, has a recovery limit, and the search finds it."""

from __future__ import annotations

import pytest

from sim.bench.pid import PIDPolicy, largest_recoverable_tilt, tilt_response
from sim.envs.cartpole import CartPoleEnv


def test_pid_baseline_balances_and_has_a_recovery_limit():
    r = tilt_response(PIDPolicy(), 0.2, 4.0)
    assert not r.failed and r.settling()["angle_s"] < 4.0
    assert tilt_response(PIDPolicy(), 0.75, 2.0).failed


@pytest.mark.slow
def test_largest_recoverable_tilt_search():
    env = CartPoleEnv(render_mode=None)
    largest = largest_recoverable_tilt(PIDPolicy(), 3.0, env, coarse=0.2, refine=1)
    env.close()
    assert 0.2 <= largest < 0.8
