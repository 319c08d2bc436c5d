"""Relay mode against a real sidecar subprocess: pass-through, watchdog, bad input, policy loss, restart."""

import contextlib
import signal
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest
import zenoh

from filter import Mode, Reason, SafetyFilter, load_config
from filter.sidecar import process
from filter.sidecar.client import RobotLink, SafetyFilterClient, SidecarUnavailable
from filter.sidecar.process import stop_process
from filter.sidecar.session import loopback_config, open_session
from filter.sidecar.wire import encode_state
from tests.conftest import CARTPOLE

CONFIG = str(CARTPOLE)
X, U = [0.0, 0.0, 0.05, 0.0], [1.0]
POLICY = """
import sys, time
from filter.sidecar.client import SafetyFilterClient
with SafetyFilterClient(sys.argv[1], sys.argv[2]) as c:
    while True:
        c.send_command([1.0])
        time.sleep(0.005)
"""


def start(endpoint, *args, spawn=process.spawn):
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


RELAY_DEADLINE = 0.25  # s: the module's sidecar; 20 ms let a loaded machine turn fresh commands stale


@contextlib.contextmanager
def served(*args):
    """A sidecar on a free loopback port (``args``: its options), a policy client and a robot link that
    both see it; the sidecar must exit cleanly afterwards."""
    endpoint = f"tcp/127.0.0.1:{process.free_port()}"
    proc = start(endpoint, *args)
    try:
        with (
            SafetyFilterClient(CONFIG, endpoint, timeout=5.0) as policy,
            RobotLink(CONFIG, endpoint) as robot,
        ):
            policy.wait(30)
            robot.wait(30)
            yield policy, robot
    finally:
        assert stop_process(proc) == 0


@pytest.fixture(scope="module")
def relay():
    with served("--deadline", str(RELAY_DEADLINE)) as (policy, robot):
        until(robot, lambda d: d.mode is Mode.PASS, policy)  # the sidecar has seen the policy's token
        yield policy, robot


def test_fresh_command_passes_with_the_state_sequence_number(relay):
    policy, robot = relay
    policy.send_command(U)
    time.sleep(0.002)
    seq = robot.send_state(X)
    reply = robot.recv(seq, 5.0)
    assert reply is not None and reply.seq == seq
    assert reply.decision.mode is Mode.PASS and reply.decision.command.tolist() == U


def test_busy_polling_robot_link_gets_the_same_answers(spawn, free_port):
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # its own sidecar: one robot session per sidecar
    start(endpoint, spawn=spawn)
    with (
        SafetyFilterClient(CONFIG, endpoint, timeout=5.0) as policy,
        RobotLink(CONFIG, endpoint, busy_poll=True, timeout=5.0) as spinning,
    ):
        spinning.wait(30)
        d = until(spinning, lambda d: d.mode is Mode.PASS, policy)
        assert d.mode is Mode.PASS and d.command.tolist() == U
        policy.send_command(U)
        seq = spinning.send_state(X)
        assert spinning.recv(seq).seq == seq


def test_stale_command_is_replaced_by_lqr(relay):
    policy, robot = relay
    until(robot, lambda d: d.mode is Mode.PASS, policy)
    time.sleep(4 * RELAY_DEADLINE)  # no command since (with room for a late delivery on a busy machine)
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


def test_spoofed_states_are_neither_answered_nor_applied(relay):
    """An intruder session learns the robot's seq on cmd/safe and puts states with the next seqs."""
    policy, robot = relay
    until(robot, lambda d: d.mode is Mode.PASS, policy)
    learned = []
    sub = policy.session.declare_subscriber(
        robot.keys.cmd_safe, lambda s: learned.append(s.payload.to_bytes())
    )
    before = policy.status()["errors"].get("state/source", 0)
    applied, fakes = [], 0
    try:
        with process_session(robot.endpoint) as intruder:
            forged = intruder.declare_publisher(robot.keys.state)
            for _ in range(100):
                policy.send_command(U)
                seq = robot.send_state(X)
                if learned:  # the next seqs, a 0.3 rad tilt; half with the intruder's source info
                    last = int.from_bytes(learned[-1][16:24], "little")
                    for k in (1, 2):
                        fake = encode_state(last + k, time.monotonic_ns(), [0.0, 0.0, 0.3, 0.0])
                        info = zenoh.SourceInfo(forged.id, 0) if k == 1 else None
                        forged.put(fake, source_info=info)
                        fakes += 1
                reply = robot.recv(seq, 0.5)
                if reply is not None:
                    applied.append(reply.decision)
                time.sleep(0.005)
    finally:
        sub.undeclare()
    assert fakes >= 150
    assert policy.status()["errors"]["state/source"] - before >= fakes  # none was answered
    # every reply answers the robot's own state at rest (its LQR command is X's, not the forged tilt's),
    # and applies the policy's command; a stall of the loaded machine may make a few stale, and the
    # hysteresis then holds the fallback for a few periods: LQR at X, never the tilt's push
    lqr_at_rest = SafetyFilter(load_config(CONFIG)).design.lqr(np.array(X)).tolist()
    assert all(d.lqr_command.tolist() == pytest.approx(lqr_at_rest) for d in applied)
    assert sum(d.command.tolist() == U for d in applied) >= 50
    held = [d for d in applied if d.command.tolist() != U]
    assert all(d.reason in (Reason.STALE_COMMAND, Reason.HYSTERESIS) for d in held), [d.reason for d in held]
    assert all(d.command.tolist() == pytest.approx(lqr_at_rest) for d in held)


def process_session(endpoint):
    return open_session(loopback_config((), [endpoint]))


def test_a_stalled_sidecar_does_not_apply_an_old_command_as_fresh(spawn, free_port):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start(endpoint, spawn=spawn)
    with (
        SafetyFilterClient(CONFIG, endpoint, timeout=5.0) as policy,
        RobotLink(CONFIG, endpoint) as robot,
    ):
        policy.wait(30)
        robot.wait(30)
        assert until(robot, lambda d: d.mode is Mode.PASS, policy).mode is Mode.PASS
        proc.send_signal(signal.SIGSTOP)
        try:
            stopped = psutil.Process(proc.pid)
            end = time.monotonic() + 5.0  # the signal is asynchronous: send only once the sidecar is stopped
            while stopped.status() != psutil.STATUS_STOPPED and time.monotonic() < end:
                time.sleep(0.001)
            policy.send_command(U)
            seq = robot.send_state(X)
            time.sleep(0.75)
        finally:
            proc.send_signal(signal.SIGCONT)
        reply = robot.recv(seq, 2.0)
        assert reply is None or reply.decision.mode is Mode.FALLBACK  # never the 0.75 s old command
        assert policy.status()["errors"].get("cmd/raw/stale", 0) >= 1
        assert until(robot, lambda d: d.mode is Mode.PASS, policy).mode is Mode.PASS  # then serves on


def test_reset_over_the_wire_equals_a_fresh_filter(relay):
    policy, robot = relay
    cfg = load_config(CONFIG)
    rng = np.random.default_rng(2)
    d = SafetyFilter(cfg).design
    fresh = SafetyFilter(cfg)
    robot.reset()
    for _ in range(20):
        x = d.x_goal + rng.normal(0, 0.05, d.n)
        policy.send_command(U)
        time.sleep(0.003)
        got = step(robot, x)
        want = fresh.filter(x, U)
        assert got is not None and got.command.tolist() == want.command.tolist()
        assert (got.mode, got.reason, got.barrier_next) == (want.mode, want.reason, want.barrier_next)


def test_killed_policy_process_sends_the_relay_to_lqr(free_port):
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
def test_clients_recover_when_the_sidecar_restarts(free_port):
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


def test_wait_ready_means_the_first_state_is_answered():
    """wait_ready returns once the sidecar takes the link's session as the robot's: then its very first
    state gets its safe command (before that, a state would be refused as another session's)."""
    with served() as (policy, robot):
        robot.wait_ready(30)
        assert policy.status()["robot_session"] == str(robot.session.zid())
        policy.send_command(U)
        assert step(robot) is not None
