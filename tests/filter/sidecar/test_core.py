"""The sidecar's decisions without Zenoh, on an injected clock: watchdog, policy liveliness, bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from filter import Mode, Reason, SafetyFilter, load_config
from filter.sidecar.config import service_config
from filter.sidecar.service import SidecarCore
from filter.sidecar.wire import (
    ErrorCode,
    WireError,
    decode_reply,
    encode_command,
    encode_request,
    encode_state,
)

X = [0.0, 0.0, 0.05, 0.0]
U = [1.0]


class Clock:
    def __init__(self):
        self.ns = 1_000_000_000

    def __call__(self) -> int:
        return self.ns

    def advance(self, seconds: float) -> None:
        self.ns += int(seconds * 1e9)


@pytest.fixture
def cfg():
    return load_config("configs/cartpole.yaml")


@pytest.fixture
def clock():
    return Clock()


@pytest.fixture
def core(cfg, clock):
    c = SidecarCore(SafetyFilter(cfg), service_config(cfg), clock)
    c.on_policy_token("safety/cartpole/alive/policy/p1", True)
    return c


def relay(core, state=X):
    out = core.on_state(encode_state(1, 0, state))
    return None if out is None else decode_reply(out, 1).decision


def test_request_matches_the_in_process_filter(cfg, core):
    reference = SafetyFilter(cfg)
    rng = np.random.default_rng(0)
    for _ in range(50):
        x, u = rng.normal(0, [0.5, 0.5, 0.1, 0.5]), rng.normal(0, 4, 1)
        ok, body = core.on_request(encode_request(3, 4, x, u))
        assert ok
        got, want = decode_reply(body, 1).decision, reference.filter(x, u)
        assert (got.command.tolist(), got.mode, got.reason) == (want.command.tolist(), want.mode, want.reason)


def test_malformed_request_is_an_error_reply_and_the_filter_is_untouched(core):
    ok, body = core.on_request(encode_request(9, 0, X, [float("nan")]))
    assert not ok and WireError.from_json(body).code == ErrorCode.NON_FINITE_COMMAND
    assert WireError.from_json(body).seq == 9
    assert sum(core.filter.counters["mode"].values()) == 0
    assert core.status()["errors"] == {"filter/non_finite_command": 1}


def test_stale_command_falls_back_within_one_deadline(core, clock, cfg):
    deadline = service_config(cfg).deadline
    core.on_command(encode_command(1, 0, U))
    clock.advance(0.9 * deadline)
    assert relay(core).mode is Mode.PASS
    clock.advance(0.2 * deadline)  # now 1.1 deadlines old
    d = relay(core)
    assert (d.mode, d.reason) == (Mode.FALLBACK, Reason.STALE_COMMAND)
    np.testing.assert_array_equal(d.command, core.filter.design.lqr(np.array(X)))
    assert "stale_command" in core.status()["alarms"]
    core.on_command(encode_command(2, 0, U))
    assert relay(core).reason is Reason.HYSTERESIS  # leaves fallback only after consistent steps
    assert "stale_command" not in core.status()["alarms"]


def test_no_command_yet_is_stale(core):
    assert relay(core).reason is Reason.STALE_COMMAND


def test_policy_token_loss_goes_to_lqr_at_once_and_needs_a_fresh_command(core):
    core.on_command(encode_command(1, 0, U))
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
    core.on_command(encode_command(1, 0, U))
    assert relay(core).mode is Mode.PASS


def test_without_a_token_commands_are_refused_unless_not_required(cfg, clock):
    strict = SidecarCore(SafetyFilter(cfg), service_config(cfg), clock)
    strict.on_command(encode_command(1, 0, U))
    assert relay(strict).reason is Reason.POLICY_LOST
    lax_service = service_config(cfg).model_copy(update={"require_policy_token": False})
    lax = SidecarCore(SafetyFilter(cfg), lax_service, clock)
    lax.on_command(encode_command(1, 0, U))
    assert relay(lax).mode is Mode.PASS


def test_malformed_command_forces_lqr_until_a_valid_one(core):
    core.on_command(encode_command(1, 0, U))
    core.on_command(encode_command(2, 0, [float("inf")]))
    d = relay(core)
    assert (d.mode, d.reason) == (Mode.FALLBACK, Reason.BAD_COMMAND)
    assert "bad_command" in core.status()["alarms"]
    core.on_command(b"\x01\x04garbage")
    assert relay(core).reason is Reason.BAD_COMMAND
    core.on_command(encode_command(3, 0, U))
    assert relay(core).reason is not Reason.BAD_COMMAND
    assert "bad_command" not in core.status()["alarms"]


def test_malformed_state_publishes_nothing_and_raises_an_alarm(core):
    core.on_command(encode_command(1, 0, U))
    assert relay(core, [0.0, float("nan"), 0.0, 0.0]) is None
    assert core.on_state(b"\x07\x03") is None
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
    core.on_command(encode_command(1, 0, U))
    relay(core)
    core.record_latency("relay", 42.0)
    status = json.loads(json.dumps(core.status()))
    assert status["robot"] == "cartpole" and status["policy_alive"] is True
    assert status["counters"]["mode"] == {"pass": 1}
    assert status["latency_us"]["relay"]["p50"] == 42.0


_CODEC_SIGNATURES = """
import sys
from filter import SafetyFilter, load_config
from filter.sidecar import wire
from filter.sidecar.config import service_config
from filter.sidecar.service import SidecarCore
from filter.sidecar.wire import encode_command, encode_request, encode_state
def signatures():
    return {k.__name__: len(k.signatures) for k in (wire.read_vectors, wire._reply_bytes)}
cfg = load_config(sys.argv[1])
core = SidecarCore(SafetyFilter(cfg), service_config(cfg))
print(signatures())  # warmed up at construction
n, m = core.n, core.m
core.on_policy_token("safety/x/alive/policy/p", True)
assert core.on_request(encode_request(1, 0, [0.0] * n, [0.0] * m))[0]
assert not core.on_request(encode_request(2, 0, [float("nan")] * n, [0.0] * m))[0]
core.on_command(encode_command(3, 0, [0.0] * m))
assert core.on_state(encode_state(4, 0, [0.0] * n)) is not None
print(signatures())  # and nothing else was compiled by the messages
"""


@pytest.mark.parametrize("config", ["configs/cartpole.yaml", "configs/arm.yaml"])
def test_no_codec_kernel_compiles_at_a_message(config):
    """In a fresh process, the codec kernels warmed up with the sidecar are the ones every message uses."""
    out = subprocess.run(
        [sys.executable, "-c", _CODEC_SIGNATURES, config], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["{'read_vectors': 1, '_reply_bytes': 1}"] * 2
