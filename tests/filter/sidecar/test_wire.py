"""Wire format: round trips, the pinned code tables, and decoders that never raise on bad bytes."""

import hashlib
import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from filter import SafetyFilter
from filter.sidecar.keys import Keys
from filter.sidecar.wire import (
    FLAG_CERTIFIED,
    FLAG_RESET,
    HEADER_SIZE,
    MODES,
    REASONS,
    REPLY_HEADER_SIZE,
    VERSION,
    ErrorCode,
    Kind,
    Message,
    Reply,
    WireError,
    decode_message,
    decode_reply,
    digest,
    encode_command,
    encode_reply,
    encode_request,
    encode_state,
    reply_stamp,
    warm_up,
    write_binding,
)
from tests.conftest import CARTPOLE

N, M = 4, 1
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
seqs = st.integers(0, 2**64 - 1)
stamps = st.integers(-(2**63), 2**63 - 1)
warm_up()  # the codec's kernels compile before hypothesis times its first example


@pytest.fixture(scope="module")
def safety_filter():
    return SafetyFilter.from_config(CARTPOLE)


def test_code_tables_are_the_documented_ones():
    # The README's table; reordering these breaks every client in the field.
    assert [m.value for m in MODES] == ["pass", "project", "fallback"]
    assert [r.value for r in REASONS][:10] == [  # append-only: new reasons come after these
        "ok",
        "projected",
        "deviation",
        "solver_failure",
        "outside_set",
        "bad_command",
        "bad_state",
        "hysteresis",
        "stale_command",
        "policy_lost",
    ]
    assert (HEADER_SIZE, REPLY_HEADER_SIZE, VERSION) == (32, 88, 2)


def test_request_layout_is_little_endian_and_documented():
    buf = encode_request(0x0102, -5, [1.0, 2.0, 3.0, 4.0], [0.5], sender=9, flags=FLAG_RESET)
    assert buf[:32] == struct.pack("<BBHHHQqQ", 2, 1, 4, 1, 1, 0x0102, -5, 9)
    assert struct.unpack("<5d", buf[32:]) == (1.0, 2.0, 3.0, 4.0, 0.5)


def test_a_reply_is_bound_to_the_message_it_answers(safety_filter):
    buf = encode_request(3, 4, [0.0] * 4, [0.0], sender=5)
    d = safety_filter.filter([0.0] * 4, [0.0])
    reply = decode_reply(encode_reply(reply_stamp(buf), d), M)
    assert (reply.seq, reply.t_ns, reply.sender, reply.flags, reply.error) == (3, 4, 5, FLAG_CERTIFIED, 0)
    assert d.certified and reply.decision.certified  # a pass at x*: the one-step certificate travels
    assert reply.digest == int.from_bytes(hashlib.blake2b(buf, digest_size=8).digest(), "little")
    other = encode_request(3, 4, [0.0, 0.0, 0.3, 0.0], [0.0], sender=5)  # same seq, another state
    assert reply_stamp(other)[:24] == reply_stamp(buf)[:24] and digest(other) != digest(buf)


@settings(max_examples=300)
@given(message=st.binary(min_size=32, max_size=600))
def test_the_compiled_binding_is_reply_stamp(message):
    """The sidecar's compiled binding (BLAKE2b-64 in numba) is hashlib's, across block boundaries."""
    out = bytearray(REPLY_HEADER_SIZE)
    write_binding(out, message)
    assert bytes(out[16:48]) == reply_stamp(message) and not any(out[:16]) and not any(out[48:])


@given(
    seq=seqs,
    t_ns=stamps,
    state=st.lists(finite, min_size=N, max_size=N),
    command=st.lists(finite, min_size=M, max_size=M),
)
def test_request_state_command_round_trip(seq, t_ns, state, command):
    msg = decode_message(encode_request(seq, t_ns, state, command, sender=seq), Kind.REQUEST, N, M)
    assert isinstance(msg, Message) and (msg.seq, msg.t_ns, msg.sender) == (seq, t_ns, seq)
    assert msg.state.tolist() == state and msg.command.tolist() == command
    assert decode_message(encode_state(seq, t_ns, state), Kind.STATE, N, 0).state.tolist() == state
    assert decode_message(encode_command(seq, t_ns, command), Kind.COMMAND, 0, M).command.tolist() == command


@settings(max_examples=50, deadline=None)
@given(
    seq=seqs,
    t_ns=stamps,
    state=st.lists(st.floats(-3, 3), min_size=N, max_size=N),
    command=st.lists(st.floats(-20, 20), min_size=M, max_size=M),
)
def test_reply_round_trip_is_exact(safety_filter, seq, t_ns, state, command):
    d = safety_filter.filter(state, command)
    stamp = reply_stamp(encode_request(seq, t_ns, state, command, sender=7))
    reply = decode_reply(encode_reply(stamp, d, int(ErrorCode.STALE)), M)
    assert isinstance(reply, Reply) and (reply.seq, reply.t_ns, reply.sender) == (seq, t_ns, 7)
    assert reply.error == ErrorCode.STALE
    got = reply.decision
    assert got.command.tolist() == d.command.tolist() and got.lqr_command.tolist() == d.lqr_command.tolist()
    assert (got.mode, got.reason, got.solver_status, got.solver_iterations) == (
        d.mode,
        d.reason,
        d.solver_status,
        d.solver_iterations,
    )
    for name in ("barrier", "barrier_next", "raw_barrier_next", "correction", "solve_time_us"):
        a, b = getattr(got, name), getattr(d, name)
        assert a == b or (math.isnan(a) and math.isnan(b)), name


GOOD = encode_request(7, 123, [0.0, 0.0, 0.1, 0.0], [1.0])


@pytest.mark.parametrize(
    "payload, code",
    [
        (b"", ErrorCode.LENGTH),
        (GOOD[:1], ErrorCode.LENGTH),
        (GOOD[: HEADER_SIZE - 1], ErrorCode.LENGTH),
        (GOOD[:-1], ErrorCode.LENGTH),
        (GOOD + b"\0", ErrorCode.LENGTH),
        (bytes([3]) + GOOD[1:], ErrorCode.VERSION),
        (GOOD[:1] + bytes([Kind.STATE]) + GOOD[2:], ErrorCode.KIND),
        (bytes([1]) + GOOD[1:], ErrorCode.VERSION),  # version 1 (24-byte header) is not read
        (encode_request(7, 0, [0.0] * 3, [1.0]), ErrorCode.SIZE),
        (encode_request(7, 0, [0.0] * 4, [1.0, 2.0]), ErrorCode.SIZE),
        (encode_request(7, 0, [0.0, math.nan, 0.0, 0.0], [1.0]), ErrorCode.NON_FINITE_STATE),
        (encode_request(7, 0, [0.0, 0.0, -math.inf, 0.0], [1.0]), ErrorCode.NON_FINITE_STATE),
        (encode_request(7, 0, [0.0] * 4, [math.inf]), ErrorCode.NON_FINITE_COMMAND),
    ],
)
def test_bad_requests_are_structured_errors(payload, code):
    err = decode_message(payload, Kind.REQUEST, N, M)
    assert isinstance(err, WireError) and err.code == code and err.message
    body = json.loads(err.to_json())
    assert body["code"] == int(code) and body["error"] == code.name.lower()
    assert WireError.from_json(err.to_json()) == err


@given(st.binary(max_size=200))
def test_decoders_never_raise_on_random_bytes(payload):
    for kind, n, m in ((Kind.REQUEST, N, M), (Kind.STATE, N, 0), (Kind.COMMAND, 0, M)):
        assert isinstance(decode_message(payload, kind, n, m), Message | WireError)
    assert isinstance(decode_reply(payload, M), Reply | WireError)


def test_bad_replies_are_structured_errors(safety_filter):
    good = encode_reply(bytes(32), safety_filter.filter([0.0] * 4, [0.0]))
    assert decode_reply(good[:-1], M).code == ErrorCode.LENGTH
    assert decode_reply(good, 2).code == ErrorCode.SIZE
    assert decode_reply(good[:2] + bytes([9]) + good[3:], M).code == ErrorCode.CODE
    assert decode_reply(good[:3] + bytes([len(REASONS)]) + good[4:], M).code == ErrorCode.CODE
    nan_command = good[:REPLY_HEADER_SIZE] + struct.pack("<d", math.nan) + good[REPLY_HEADER_SIZE + 8 :]
    assert decode_reply(nan_command, M).code == ErrorCode.NON_FINITE_COMMAND
    assert decode_reply(GOOD, M).code == ErrorCode.KIND


def test_from_json_never_raises():
    assert WireError.from_json(b"\xff not json").code == ErrorCode.BAD_JSON
    assert WireError.from_json(b'{"code": 999, "message": "x"}').code == ErrorCode.BAD_JSON


def test_keys():
    k = Keys("arm-2")
    keys = [k.filter, k.state, k.cmd_raw, k.cmd_safe, k.status, k.design, k.sidecar_token, k.policy_tokens]
    assert (k.robot_token("ab"), k.robot_tokens) == (
        "safety/arm-2/alive/robot/ab",
        "safety/arm-2/alive/robot/**",
    )
    assert keys == [
        "safety/arm-2/filter",
        "safety/arm-2/state",
        "safety/arm-2/cmd/raw",
        "safety/arm-2/cmd/safe",
        "safety/arm-2/status",
        "safety/arm-2/design",
        "safety/arm-2/alive/sidecar",
        "safety/arm-2/alive/policy/**",
    ]
    assert k.policy_token("ab12") == "safety/arm-2/alive/policy/ab12"


def test_oversized_vectors_are_refused_at_encode():
    with pytest.raises(ValueError, match="65535"):
        encode_state(1, 0, np.zeros(70000))
