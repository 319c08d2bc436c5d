"""`safety-filter serve` as a real subprocess on loopback: request/reply, fuzzing, control plane, shutdown."""

import itertools
import json
import math
import signal
import time

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from filter import Mode, Reason, SafetyFilter, load_config
from filter.sidecar.cli import build_parser
from filter.sidecar.client import SafetyFilterClient
from filter.sidecar.config import service_config, with_service
from filter.sidecar.ping import format_result, measure, sample_inputs
from filter.sidecar.process import SidecarProcess
from filter.sidecar.wire import ErrorCode, WireError, decode_reply, encode_request
from tests.conftest import CARTPOLE

CONFIG = str(CARTPOLE)
X, U = [0.0, 0.0, 0.05, 0.0], [1.0]


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG)


def start(*args):
    return SidecarProcess(CONFIG, "--log-level", "WARNING", *args)


@pytest.fixture(scope="module")
def sidecar():
    served = start("--deadline", "1")  # no request goes stale on a loaded machine (exact comparisons)
    yield served.client
    assert served.close() == 0


def raw_request(client, payload: bytes) -> tuple[bool, bytes]:
    """Send raw bytes to ``…/filter``: (ok, payload) of the single reply."""
    (reply,) = list(client.session.get(client.keys.filter, payload=payload, timeout=5.0))
    return (
        (True, reply.ok.payload.to_bytes()) if reply.ok is not None else (False, reply.err.payload.to_bytes())
    )


@pytest.mark.parametrize(("receive", "low_latency"), [("callback", False), ("poll", False), ("poll", True)])
def test_remote_decisions_equal_the_in_process_filter(cfg, receive, low_latency):
    # a 1 s deadline: on a loaded machine a request can be older than 20 ms on arrival (then: LQR, stale)
    served = start(
        "--receive", receive, "--deadline", "1", "--low-latency" if low_latency else "--no-low-latency"
    )
    service = service_config(cfg).model_copy(update={"low_latency": low_latency})
    try:
        with SafetyFilterClient(with_service(cfg, service), served.endpoint, timeout=5.0) as client:
            assert client.status()["low_latency"] is low_latency
            references = {client: SafetyFilter(cfg), served.client: SafetyFilter(cfg)}  # one memory each
            modes = set()
            for i, (x, u) in enumerate(
                itertools.islice(sample_inputs(SafetyFilter(cfg).design, seed=1), 150)
            ):
                # every 10th through the fixture's client, whose transport is the default one
                who = served.client if i % 10 == 0 else client
                got, want = who.filter(x, u), references[who].filter(x, u)
                modes.add(want.mode)
                assert got.command.tolist() == want.command.tolist()
                assert (got.mode, got.reason, got.solver_status) == (
                    want.mode,
                    want.reason,
                    want.solver_status,
                )
                assert got.barrier == want.barrier and got.barrier_next == want.barrier_next
            assert len(modes) == 3  # pass, project and fallback were all exercised
    finally:
        assert served.close() == 0


SEQ = itertools.count(1)
GOOD = encode_request(1, 0, X, U)
unframed = st.one_of(  # cannot be framed: a JSON error reply
    st.binary(max_size=120).filter(lambda b: b[:2] != GOOD[:2]),
    st.integers(0, 71).map(lambda k: GOOD[:k]),
    st.integers(0, 255).filter(lambda v: v != 2).map(lambda v: bytes([v]) + GOOD[1:]),
)


def with_bad(i: int, value: float) -> tuple[list, list]:
    values = X + U
    values[i] = value
    return values[:4], values[4:]


bad_values = st.one_of(  # framed, but a bad state or command: the safe fallback as a reply
    st.tuples(st.integers(0, 8), st.integers(0, 3))
    .filter(lambda nm: nm != (4, 1))
    .map(lambda nm: ([0.0] * nm[0], [0.0] * nm[1])),
    st.tuples(st.integers(0, 4), st.sampled_from([math.nan, math.inf, -math.inf])).map(
        lambda iv: with_bad(*iv)
    ),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=unframed)
def test_unframed_payloads_get_error_replies_and_service_keeps_answering(sidecar, payload):
    ok, body = raw_request(sidecar, payload)
    assert not ok
    error = WireError.from_json(body)
    assert error.code in set(ErrorCode) - {ErrorCode.INTERNAL, ErrorCode.BAD_JSON}
    assert json.loads(body)["message"]
    d = sidecar.filter(X, U)  # and a well-formed request is still answered, filtered
    assert np.isfinite(d.command).all()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(values=bad_values)
def test_bad_states_and_commands_get_the_safe_fallback(sidecar, values):
    state, command = values
    d = sidecar.filter(state, command)  # returned, not raised
    assert d.mode is Mode.FALLBACK and d.reason in (Reason.BAD_STATE, Reason.BAD_COMMAND)
    assert np.isfinite(d.command).all()
    assert sidecar.filter(X, U).mode is not Mode.PROJECT  # answered (in hysteresis after the fallback)


def test_a_request_that_cannot_be_framed_raises(sidecar):
    ok, body = raw_request(sidecar, GOOD[:-1])
    assert not ok and WireError.from_json(body).code == ErrorCode.LENGTH
    with pytest.raises(ValueError, match="65535"):
        sidecar.filter(np.zeros(70000), U)


def test_a_replayed_request_is_refused(sidecar):
    request = encode_request(next(SEQ) + 2**40, time.monotonic_ns(), X, U, sender=4242)
    ok, body = raw_request(sidecar, request)
    assert ok and decode_reply(body, 1).decision.mode is Mode.PASS
    ok, body = raw_request(sidecar, request)
    assert not ok and WireError.from_json(body).code == ErrorCode.REPLAY


def test_reset_over_the_wire_equals_a_fresh_filter(sidecar, cfg):
    inputs = list(itertools.islice(sample_inputs(SafetyFilter(cfg).design, seed=4), 60))
    for x, u in inputs:
        sidecar.filter(x, u)
    sidecar.reset()
    fresh = SafetyFilter(cfg)
    for x, u in inputs:
        got, want = sidecar.filter(x, u), fresh.filter(x, u)
        assert got.command.tolist() == want.command.tolist()
        assert (got.mode, got.reason, got.barrier, got.barrier_next) == (
            want.mode,
            want.reason,
            want.barrier,
            want.barrier_next,
        )


def test_design_and_status(sidecar, cfg):
    design = sidecar.design()
    assert design == json.loads(json.dumps(SafetyFilter(cfg).design.to_dict()))
    sidecar.filter(X, U)
    status = sidecar.status()
    assert status["robot"] == "cartpole" and status["wire_version"] == 2
    assert status["latency_us"]["filter"]["count"] >= 1
    assert sum(status["counters"]["mode"].values()) >= 1


def test_status_is_published(sidecar):
    sub = sidecar.session.declare_subscriber(sidecar.keys.status, zenoh.handlers.RingChannel(4))
    try:
        end = time.monotonic() + 10  # published at a few Hz
        while (sample := sub.try_recv()) is None and time.monotonic() < end:
            time.sleep(0.01)
        assert sample is not None, "no status within 10 s"
        assert json.loads(sample.payload.to_bytes())["robot"] == "cartpole"
    finally:
        sub.undeclare()


def test_client_by_robot_name_learns_sizes_from_design(sidecar):
    with SafetyFilterClient("cartpole", sidecar.endpoint, timeout=5.0) as by_name:
        assert (by_name.n, by_name.m) == (4, 1)
        assert by_name.filter(X, U).command.shape == (1,)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_clean_shutdown_on_signal(sig):
    served = start()
    served.client.close()
    served.process.send_signal(sig)
    try:
        assert served.process.wait(20) == 0
    finally:
        served.close()


@pytest.mark.parametrize("mode", ["request", "relay"])
def test_ping_measures_the_sidecar_and_the_echo_alike(mode):
    """A short `safety-filter ping` over the low-latency transport (sidecar, echo and clients)."""
    with start("--receive", "poll", "--low-latency") as served:
        args = build_parser().parse_args(
            ["ping", CONFIG, "--endpoint", served.endpoint, "--mode", mode, "--low-latency"]
            + ["--rate", "500", "--seconds", "0.4", "--block", "0.2"]
        )
        result = measure(args)
    assert result["settings"]["low_latency"] is True and result["settings"]["receive"] == "poll"
    for target in ("sidecar", "echo"):
        r = result[target]
        assert r["count"] == 200 and r["lost"] == 0
        assert 0 < r["p50"] <= r["p99"] <= r["max"] < 100_000  # µs, under the 0.1 s timeout
    handler = result["sidecar_handler_us"]["filter" if mode == "request" else "relay"]
    assert handler["count"] >= 200 + 200  # the warm-up and the measured round trips were all decided
    assert "overhead of the filter" in format_result(result)
    # relay: the policy's command leads the state by half a period unless told otherwise
    assert result["settings"]["command_lead_ms"] == (pytest.approx(1.0) if mode == "relay" else None)
