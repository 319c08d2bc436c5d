"""Relay mode against a real sidecar subprocess: pass-through, watchdog, bad input, policy loss, restart."""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from filter import Mode, Reason, SafetyFilter, load_config
from filter.sidecar.client import RobotLink, SafetyFilterClient, SidecarUnavailable
from filter.sidecar.config import service_config
from filter.sidecar.process import free_port, spawn, stop_process

CONFIG = "configs/cartpole.yaml"
X, U = [0.0, 0.0, 0.05, 0.0], [1.0]
POLICY = """
import sys, time
from filter.sidecar.client import SafetyFilterClient
with SafetyFilterClient(sys.argv[1], sys.argv[2]) as c:
    while True:
        c.send_command([1.0])
        time.sleep(0.005)
"""


def start(endpoint, *args):
    return spawn(CONFIG, "--listen", endpoint, "--log-level", "WARNING", *args)


def step(robot, state=X, timeout=5.0):
    """One relay cycle: publish a state and wait for its safe command (None if nothing came)."""
    reply = robot.recv(robot.send_state(state), timeout)
    return None if reply is None else reply.decision


def until(robot, predicate, policy=None, seconds=15.0):
    """Step the relay at ~100 Hz (with a fresh command from ``policy`` each time, if given) until
    ``predicate(decision)``; returns the last decision (bounded in time)."""
    end = time.monotonic() + seconds
    while True:
        if policy is not None:
            policy.send_command(U)
        d = step(robot, timeout=0.5)
        if (d is not None and predicate(d)) or time.monotonic() > end:
            return d
        time.sleep(0.01)


@pytest.fixture(scope="module")
def relay():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start(endpoint)
    try:
        with (
            SafetyFilterClient(CONFIG, endpoint, timeout=5.0) as policy,
            RobotLink(CONFIG, endpoint) as robot,
        ):
            policy.wait(30)
            robot.wait(30)
            until(robot, lambda d: d.mode is Mode.PASS, policy)  # the sidecar has seen the policy's token
            yield policy, robot
    finally:
        assert stop_process(proc) == 0


def test_fresh_command_passes_with_the_state_sequence_number(relay):
    policy, robot = relay
    policy.send_command(U)
    time.sleep(0.002)
    seq = robot.send_state(X)
    reply = robot.recv(seq, 5.0)
    assert reply is not None and reply.seq == seq
    assert reply.decision.mode is Mode.PASS and reply.decision.command.tolist() == U


def test_busy_polling_robot_link_gets_the_same_answers(relay):
    policy, robot = relay
    with RobotLink(CONFIG, robot.endpoint, busy_poll=True, timeout=5.0) as spinning:
        spinning.wait(30)
        d = until(spinning, lambda d: d.mode is Mode.PASS, policy)
        assert d.mode is Mode.PASS and d.command.tolist() == U
        policy.send_command(U)
        seq = spinning.send_state(X)
        assert spinning.recv(seq).seq == seq


def test_stale_command_is_replaced_by_lqr(relay):
    policy, robot = relay
    deadline = service_config(load_config(CONFIG)).deadline
    until(robot, lambda d: d.mode is Mode.PASS, policy)
    time.sleep(max(10 * deadline, 0.5))  # no command since (with room for a late delivery on a busy machine)
    d = step(robot)
    assert (d.mode, d.reason) == (Mode.FALLBACK, Reason.STALE_COMMAND)
    np.testing.assert_array_equal(d.command, SafetyFilter(load_config(CONFIG)).design.lqr(np.array(X)))
    assert "stale_command" in policy.status()["alarms"]


def test_bad_command_forces_lqr_and_bad_state_publishes_nothing(relay):
    policy, robot = relay
    policy.send_command([float("nan")])
    d = until(robot, lambda d: d.reason is Reason.BAD_COMMAND)  # once the bad command has arrived
    assert (d.mode, d.reason) == (Mode.FALLBACK, Reason.BAD_COMMAND)
    assert step(robot, [0.0, float("inf"), 0.0, 0.0], timeout=0.3) is None
    status = policy.status()
    assert {"bad_command", "bad_state"} <= set(status["alarms"])
    assert (
        status["errors"]["cmd/raw/non_finite_command"] >= 1
        and status["errors"]["state/non_finite_state"] >= 1
    )
    assert until(robot, lambda d: d.mode is Mode.PASS, policy).mode is Mode.PASS  # still serving


def test_no_state_raises_an_alarm(relay):
    policy, robot = relay
    step(robot)
    end = time.monotonic() + 10
    while "no_state" not in policy.status()["alarms"] and time.monotonic() < end:
        time.sleep(0.05)
    assert "no_state" in policy.status()["alarms"]


def test_killed_policy_process_sends_the_relay_to_lqr():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start(endpoint, "--deadline", "30")  # a stale command cannot explain what follows
    policy = subprocess.Popen([sys.executable, "-c", POLICY, CONFIG, endpoint])
    try:
        with RobotLink(CONFIG, endpoint) as robot:
            robot.wait(30)
            assert until(robot, lambda d: d.mode is Mode.PASS).mode is Mode.PASS
            policy.send_signal(signal.SIGKILL)
            policy.wait(10)
            d = until(robot, lambda d: d.reason is Reason.POLICY_LOST)
            assert (d.mode, d.reason) == (Mode.FALLBACK, Reason.POLICY_LOST)
            np.testing.assert_array_equal(d.command, d.lqr_command)
    finally:
        stop_process(policy)
        assert stop_process(proc) == 0


@pytest.mark.slow
def test_clients_recover_when_the_sidecar_restarts():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start(endpoint)
    try:
        with (
            SafetyFilterClient(CONFIG, endpoint, timeout=2.0) as policy,
            RobotLink(CONFIG, endpoint) as robot,
        ):
            policy.wait(30)
            assert policy.filter(X, U).mode is Mode.PASS
            assert stop_process(proc) == 0
            with pytest.raises(SidecarUnavailable, match="no sidecar for robot 'cartpole'"):
                policy.filter(X, U)
            proc = start(endpoint)
            policy.wait(30)
            end = time.monotonic() + 20
            while True:
                try:
                    assert policy.filter(X, U).mode is Mode.PASS
                    break
                except SidecarUnavailable:
                    if time.monotonic() > end:
                        raise
                    time.sleep(0.1)
            assert until(robot, lambda d: d.mode is Mode.PASS, policy).mode is Mode.PASS
    finally:
        assert stop_process(proc) == 0
