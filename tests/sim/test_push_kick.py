"""sim.push_kick: the one-period rate change of a push, checked against the simulated plant."""

from __future__ import annotations

import numpy as np
import pytest

from sim.envs.arm_push import Q_GOAL, ArmPushEnv
from sim.perturbations import Push
from sim.push_kick import PushKick, main


@pytest.mark.parametrize("direction", [(1.0, 0.0, 0.0), (0.6, -0.8, 0.0)])
def test_the_kick_is_the_plants_first_period_of_a_push(direction):
    """From rest at q* under gravity compensation, the first control period of a 50 N push on link 7 changes
    the rates by dt M^-1 J^T F (PyBullet's one semi-implicit step), to 1e-9 rad/s; with no push, by 0."""
    kick = PushKick()
    force = 50.0 * np.array(direction)
    x0 = np.r_[Q_GOAL, np.zeros(7)]
    for pushed in (True, False):
        push = Push(magnitude=50.0, duration=0.1, times=[0.0], direction=direction, link=6)
        pushes = [push] if pushed else []
        env = ArmPushEnv(render_mode=None, perturbations=pushes)
        env.reset(seed=0, options={"initial_state": x0})
        _, _, _, _, info = env.step(kick.arm.gravity(np.array(Q_GOAL)))
        env.close()
        expected = kick.gain(np.array(Q_GOAL))[0] @ force[:2] if pushed else np.zeros(7)
        np.testing.assert_allclose(info["state"][7:], expected, atol=1e-9)
    assert np.abs(expected).max() == pytest.approx(np.abs(expected[5]))  # joint 6 takes the most


def test_worst_direction_and_cli(capsys):
    """The worst horizontal direction's kick bounds every direction's, and the CLI prints the rows."""
    kick = PushKick()
    q = np.array(Q_GOAL)
    worst = kick.worst(q, 50.0)
    G = kick.gain(q)[0]
    for a in np.linspace(0.0, 2.0 * np.pi, 37):
        assert np.all(np.abs(G @ (50.0 * np.array([np.cos(a), np.sin(a)]))) <= worst + 1e-12)
    assert worst[5] == pytest.approx(2.202, abs=1e-3)
    assert main(["--samples", "200"]) == 0
    out = capsys.readouterr().out
    assert "|dqd| at q*" in out and "room" in out
