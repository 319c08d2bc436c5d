"""The sidecar's decisions without Zenoh, on an injected clock: watchdog, policy liveliness, bad input."""

import itertools
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from filter import Mode, Reason, SafetyFilter, load_config
from filter.sidecar.config import service_config
from filter.sidecar.core import SidecarCore
from filter.sidecar.wire import (
    FLAG_RESET,
    ErrorCode,
    WireError,
    decode_reply,
    encode_command,
    encode_request,
    encode_state,
)
from tests.conftest import ARM, CARTPOLE

X = [0.0, 0.0, 0.05, 0.0]
U = [1.0]
ROBOT, POLICY = "0123abcd", "p1"  # session ids of the robot's and the policy's tokens
SEQ = itertools.count(1)


class Clock:
    def __init__(self):
        self.ns = 1_000_000_000

    def __call__(self) -> int:
        return self.ns

    def advance(self, seconds: float) -> None:
        self.ns += int(seconds * 1e9)


@pytest.fixture
def cfg():
    return load_config(CARTPOLE)


@pytest.fixture
def clock():
    return Clock()


@pytest.fixture
def core(cfg, clock):
    c = SidecarCore(SafetyFilter(cfg), service_config(cfg), clock)
    c.on_policy_token(f"safety/cartpole/alive/policy/{POLICY}", True)
    c.on_robot_token(f"safety/cartpole/alive/robot/{ROBOT}", True)
    return c


def relay(core, state=X, source=ROBOT, flags=0):
    out = core.on_state(encode_state(next(SEQ), core._clock(), state, flags=flags), source)
    return None if out is None else decode_reply(out, 1).decision


def command(core, u=U, source=POLICY, t_ns=None):
    core.on_command(encode_command(next(SEQ), core._clock() if t_ns is None else t_ns, u), source)


def request(core, x, u, sender=1, flags=0):
    ok, body = core.on_request(encode_request(next(SEQ), core._clock(), x, u, sender=sender, flags=flags))
    assert ok, body
    return decode_reply(body, 1)


def test_request_matches_the_in_process_filter(cfg, core):
    reference = SafetyFilter(cfg)
    rng = np.random.default_rng(0)
    for _ in range(50):
        x, u = rng.normal(0, [0.5, 0.5, 0.1, 0.5]), rng.normal(0, 4, 1)
        got, want = request(core, x, u).decision, reference.filter(x, u)
        assert (got.command.tolist(), got.mode, got.reason) == (want.command.tolist(), want.mode, want.reason)


def test_a_bad_command_or_state_is_answered_with_the_safe_fallback(core, cfg):
    design = SafetyFilter(cfg).design
    reply = request(core, X, [float("nan")])
    assert reply.error == ErrorCode.NON_FINITE_COMMAND
    assert (reply.decision.mode, reply.decision.reason) == (Mode.FALLBACK, Reason.BAD_COMMAND)
    np.testing.assert_allclose(reply.decision.command, design.lqr(np.array(X)), rtol=1e-12)
    for x, code in (([0.0, math.nan, 0.0, 0.0], ErrorCode.NON_FINITE_STATE), ([0.0] * 3, ErrorCode.SIZE)):
        reply = request(core, x, U)
        assert reply.error == code and reply.decision.reason is Reason.BAD_STATE
        np.testing.assert_allclose(reply.decision.command, np.clip(design.u_goal, design.u_min, design.u_max))
    assert core.status()["errors"] == {
        "filter/non_finite_command": 1,
        "filter/non_finite_state": 1,
        "filter/size": 1,
    }
    ok, body = core.on_request(b"\x07\x01garbage")
    assert not ok and WireError.from_json(body).code == ErrorCode.VERSION


def test_stale_command_falls_back_within_one_deadline(core, clock, cfg):
    deadline = service_config(cfg).deadline
    command(core)
    clock.advance(0.9 * deadline)
    assert relay(core).mode is Mode.PASS
    clock.advance(0.2 * deadline)  # now 1.1 deadlines old
    d = relay(core)
    assert (d.mode, d.reason) == (Mode.FALLBACK, Reason.STALE_COMMAND)
    np.testing.assert_array_equal(d.command, core.filter.design.lqr(np.array(X)))
    assert "stale_command" in core.status()["alarms"]
    command(core)
    assert relay(core).reason is Reason.HYSTERESIS  # leaves fallback only after consistent steps
    assert "stale_command" not in core.status()["alarms"]


def test_no_command_yet_is_stale(core):
    assert relay(core).reason is Reason.STALE_COMMAND


def test_policy_token_loss_goes_to_lqr_at_once_and_needs_a_fresh_command(core):
    command(core)
    assert relay(core).mode is Mode.PASS
    core.on_policy_token("safety/cartpole/alive/policy/p1", False)
    assert core.alarm_raised.is_set() and "policy_lost" in core.status()["alarms"]
    d = relay(core)
    assert (d.mode, d.reason) == (Mode.FALLBACK, Reason.POLICY_LOST)
    core.on_policy_token("safety/cartpole/alive/policy/p2", True)
    assert relay(core).reason is Reason.STALE_COMMAND  # the old command was dropped


def test_one_of_two_policy_tokens_lost_is_not_policy_lost(core):
    core.on_policy_token("safety/cartpole/alive/policy/p2", True)
    core.on_policy_token("safety/cartpole/alive/policy/p1", False)
    command(core, source="p2")
    assert relay(core).mode is Mode.PASS


def test_without_a_token_commands_are_refused_unless_not_required(cfg, clock):
    strict = SidecarCore(SafetyFilter(cfg), service_config(cfg), clock)
    strict.on_robot_token(f"safety/cartpole/alive/robot/{ROBOT}", True)
    command(strict)
    assert relay(strict).reason is Reason.POLICY_LOST
    lax_service = service_config(cfg).model_copy(update={"require_policy_token": False})
    lax = SidecarCore(SafetyFilter(cfg), lax_service, clock)
    lax.on_robot_token(f"safety/cartpole/alive/robot/{ROBOT}", True)
    command(lax, source=None)  # any session may command
    assert relay(lax).mode is Mode.PASS


def test_malformed_command_forces_lqr_until_a_valid_one(core):
    command(core)
    command(core, [float("inf")])
    d = relay(core)
    assert (d.mode, d.reason) == (Mode.FALLBACK, Reason.BAD_COMMAND)
    assert "bad_command" in core.status()["alarms"]
    core.on_command(b"\x02\x04garbage", POLICY)
    assert relay(core).reason is Reason.BAD_COMMAND
    command(core)
    assert relay(core).reason is not Reason.BAD_COMMAND
    assert "bad_command" not in core.status()["alarms"]


def test_malformed_state_publishes_nothing_and_raises_an_alarm(core):
    command(core)
    assert relay(core, [0.0, float("nan"), 0.0, 0.0]) is None
    assert core.on_state(b"\x07\x03", ROBOT) is None
    status = core.status()
    assert "bad_state" in status["alarms"]
    assert status["errors"] == {"state/non_finite_state": 1, "state/version": 1}
    assert relay(core) is not None
    assert "bad_state" not in core.status()["alarms"]


def test_no_state_alarm_after_the_deadline(core, clock, cfg):
    core.tick()
    assert "no_state" not in core.status()["alarms"]  # the relay is not in use yet
    relay(core)
    clock.advance(2 * service_config(cfg).deadline)
    core.tick()
    assert "no_state" in core.status()["alarms"]
    relay(core)
    assert "no_state" not in core.status()["alarms"]


def test_status_is_json(core):
    command(core)
    relay(core)
    core.record_latency("relay", 42.0)
    status = json.loads(json.dumps(core.status()))
    assert status["robot"] == "cartpole" and status["policy_alive"] is True
    assert status["counters"]["mode"] == {"pass": 1}
    assert status["latency_us"]["relay"]["p50"] == 42.0


def test_states_are_taken_only_from_the_robots_session(core):
    command(core)
    for source in ("f00d", None):  # another session's states, or states without source info
        assert relay(core, [0.0, 0.0, 0.3, 0.0], source=source) is None
    assert core.status()["errors"] == {"state/source": 2}
    assert relay(core).mode is Mode.PASS  # the robot's own states are answered
    core.on_robot_token("safety/cartpole/alive/robot/f00d", True)  # a second robot token changes nothing
    assert "second_robot" in core.status()["alarms"]
    assert relay(core, source="f00d") is None and relay(core).mode is Mode.PASS


def test_commands_are_taken_only_from_policy_sessions(core):
    command(core)
    command(core, [1e6], source="f00d")  # a huge command from a session without a policy token
    assert relay(core).mode is Mode.PASS and core.status()["errors"] == {"cmd/raw/source": 1}


def test_command_and_state_age_are_the_senders_not_the_arrival(core, clock):
    command(core, t_ns=clock.ns - 700_000_000)  # sent 0.7 s ago, arrives now (a stalled sidecar)
    d = relay(core)
    assert (d.mode, d.reason) == (Mode.FALLBACK, Reason.STALE_COMMAND)
    command(core)
    stale_state = encode_state(next(SEQ), clock.ns - 750_000_000, X)
    assert core.on_state(stale_state, ROBOT) is None
    assert core.status()["errors"] == {"cmd/raw/stale": 1, "state/stale": 1}


def test_relay_state_checks_hold_at_the_ends_of_their_ranges(core, clock):
    """The compiled checks of a relay state: a t_ns at either end of int64 is stale (its difference to
    the clock cannot overflow), the largest u64 seq is accepted once and nothing after it, and a new
    robot session starts the sequence again."""
    command(core)
    for t_ns in (-(2**63), 2**63 - 1):
        assert core.on_state(encode_state(next(SEQ), t_ns, X), ROBOT) is None
    assert core.status()["errors"] == {"state/stale": 2}
    top = encode_state(2**64 - 1, clock.ns, X)
    assert decode_reply(core.on_state(top, ROBOT), 1).decision.mode is Mode.PASS
    assert core.on_state(top, ROBOT) is None and relay(core) is None  # seq 2^64 - 1 is the last one
    assert core.status()["errors"]["state/replay"] == 2
    core.on_robot_token(f"safety/cartpole/alive/robot/{ROBOT}", False)
    core.on_robot_token("safety/cartpole/alive/robot/beef", True)
    assert relay(core, source="beef").mode is Mode.PASS


def test_a_recorded_command_replayed_is_refused(core, clock, cfg):
    recorded = encode_command(next(SEQ), clock.ns, U)
    core.on_command(recorded, POLICY)
    assert relay(core).mode is Mode.PASS
    core.on_command(recorded, POLICY)  # at once: the same seq
    clock.advance(5.0)
    for _ in range(15):  # 5 s later, 15 times
        core.on_command(recorded, POLICY)
        assert relay(core).reason is Reason.STALE_COMMAND
    assert core.status()["errors"]["cmd/raw/replay"] == 16
    state = encode_state(next(SEQ), clock.ns, X)
    assert core.on_state(state, ROBOT) is not None and core.on_state(state, ROBOT) is None
    ok, body = core.on_request(encode_request(5, clock.ns, X, U, sender=3))
    assert ok and not core.on_request(encode_request(5, clock.ns, X, U, sender=3))[0]
    assert WireError.from_json(core.on_request(encode_request(4, clock.ns, X, U, sender=3))[1]).code == (
        ErrorCode.REPLAY
    )


def same(a, b):
    assert a.command.tolist() == b.command.tolist() and (a.mode, a.reason) == (b.mode, b.reason)
    assert a.barrier_next == b.barrier_next or (math.isnan(a.barrier_next) and math.isnan(b.barrier_next))


def test_a_foreign_message_does_not_change_a_requesters_decisions(core, cfg):
    reference, rng = SafetyFilter(cfg), np.random.default_rng(3)
    for i in range(40):
        x, u = rng.normal(0, [0.5, 0.5, 0.1, 0.5]), rng.normal(0, 4, 1)
        same(request(core, x, u).decision, reference.filter(x, u))
        if i % 10 == 0:  # another requester: a state outside S, then a huge command
            assert request(core, [0.0, 0.0, 1.5, 0.0], U, sender=666).decision.mode is Mode.FALLBACK
            request(core, X, [1e9], sender=666)


def test_reset_makes_the_decisions_those_of_a_fresh_filter(core, cfg):
    rng = np.random.default_rng(5)
    inputs = [(rng.normal(0, [0.5, 0.5, 0.1, 0.5]), rng.normal(0, 4, 1)) for _ in range(60)]
    for x, u in inputs:  # a long episode: hysteresis, previous command, warm start, counters
        request(core, x, u)
        command(core, u)
        relay(core, x)
    fresh_request, fresh_relay = SafetyFilter(cfg), SafetyFilter(cfg)
    for i, (x, u) in enumerate(inputs):
        got = request(core, x, u, flags=FLAG_RESET if i == 0 else 0).decision
        want = fresh_request.filter(x, u)
        assert got.command.tolist() == want.command.tolist() and got.barrier_next == want.barrier_next
        command(core, u)
        same(relay(core, x, flags=FLAG_RESET if i == 0 else 0), fresh_relay.filter(x, u))
    assert sum(core.filter.counters["mode"].values()) == len(inputs)


def test_requesters_are_bounded(cfg, clock):
    service = service_config(cfg).model_copy(update={"max_requesters": 3})
    core = SidecarCore(SafetyFilter(cfg), service, clock)
    for sender in range(10):
        request(core, X, U, sender=sender)
    assert core.status()["requesters"] == 3


_CODEC_SIGNATURES = """
import sys
from filter import SafetyFilter, load_config
from filter.sidecar import steps, wire
from filter.sidecar.config import service_config
from filter.sidecar.core import SidecarCore
from filter.sidecar.wire import encode_command, encode_request, encode_state
from time import monotonic_ns as now
def signatures():
    kernels = (wire.read_vectors, wire.write_reply, steps.decide_reply)
    return {k.__name__: len(k.signatures) for k in kernels}
cfg = load_config(sys.argv[1])
core = SidecarCore(SafetyFilter(cfg), service_config(cfg))
print(signatures())  # warmed up at construction
n, m = core.n, core.m
core.on_policy_token("safety/x/alive/policy/p", True)
core.on_robot_token("safety/x/alive/robot/r", True)
assert core.on_request(encode_request(1, now(), [0.0] * n, [0.0] * m))[0]
assert core.on_request(encode_request(2, now(), [float("nan")] * n, [0.0] * m))[0]  # the fallback
core.on_command(encode_command(3, now(), [0.0] * m), "p")
assert core.on_state(encode_state(4, now(), [0.0] * n), "r") is not None
print(signatures())  # and nothing else was compiled by the messages
"""


@pytest.mark.parametrize("config", [CARTPOLE, ARM])
def test_no_codec_kernel_compiles_at_a_message(config):
    """In a fresh process, the codec kernels warmed up with the sidecar (and the fused decision and
    reply) are the ones every message uses."""
    out = subprocess.run(
        [sys.executable, "-c", _CODEC_SIGNATURES, str(config)], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    expected = "{'read_vectors': 1, 'write_reply': 1, 'decide_reply': 1}"
    assert out.stdout.split("\n")[:2] == [expected] * 2
