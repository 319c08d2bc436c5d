"""`safety-filter serve` as a real subprocess on loopback: request/reply, fuzzing, control plane, shutdown."""

import itertools
import json
import math
import signal
import struct
import time

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from filter import SafetyFilter, load_config
from filter.sidecar.cli import build_parser
from filter.sidecar.client import RequestRefused, SafetyFilterClient
from filter.sidecar.config import service_config, with_service
from filter.sidecar.ping import format_result, measure, sample_inputs
from filter.sidecar.process import SidecarProcess
from filter.sidecar.wire import ErrorCode, WireError, encode_request

CONFIG = "configs/cartpole.yaml"
X, U = [0.0, 0.0, 0.05, 0.0], [1.0]


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG)


def start(*args):
    return SidecarProcess(CONFIG, "--log-level", "WARNING", *args)


@pytest.fixture(scope="module")
def sidecar():
    served = start()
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
    served = start("--receive", receive, *(["--low-latency"] if low_latency else []))
    service = service_config(cfg).model_copy(update={"low_latency": low_latency})
    try:
        with SafetyFilterClient(with_service(cfg, service), served.endpoint) as client:
            assert client.status()["low_latency"] is low_latency
            reference = SafetyFilter(cfg)
            modes = set()
            for i, (x, u) in enumerate(itertools.islice(sample_inputs(reference.design, seed=1), 150)):
                # every 10th through the fixture's client, whose transport is the default one
                got, want = (served.client if i % 10 == 0 else client).filter(x, u), reference.filter(x, u)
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


payloads = st.one_of(
    st.binary(max_size=120),
    st.integers(0, 63).map(lambda k: encode_request(1, 0, X, U)[:k]),
    st.integers(0, 255).filter(lambda v: v != 1).map(lambda v: bytes([v]) + encode_request(1, 0, X, U)[1:]),
    st.tuples(st.integers(0, 8), st.integers(0, 3))
    .filter(lambda nm: nm != (4, 1))
    .map(lambda nm: encode_request(1, 0, [0.0] * nm[0], [0.0] * nm[1])),
    st.tuples(st.integers(0, 4), st.sampled_from([math.nan, math.inf, -math.inf])).map(
        lambda iv: (
            encode_request(1, 0, X, U)[: 24 + 8 * iv[0]]
            + struct.pack("<d", iv[1])
            + encode_request(1, 0, X, U)[32 + 8 * iv[0] :]
        )
    ),
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=payloads)
def test_fuzzed_payloads_get_error_replies_and_service_keeps_answering(sidecar, payload):
    ok, body = raw_request(sidecar, payload)
    assert not ok
    error = WireError.from_json(body)
    assert error.code in set(ErrorCode) - {ErrorCode.INTERNAL, ErrorCode.BAD_JSON}
    assert json.loads(body)["message"]
    d = sidecar.filter(X, U)  # and a well-formed request is still answered, filtered
    assert np.isfinite(d.command).all()


def test_client_raises_on_refusal(sidecar):
    with pytest.raises(RequestRefused, match="non_finite_state") as info:
        sidecar.filter([0.0, math.nan, 0.0, 0.0], U)
    assert info.value.error.code == ErrorCode.NON_FINITE_STATE
    with pytest.raises(ValueError, match="65535"):
        sidecar.filter(np.zeros(70000), U)


def test_design_and_status(sidecar, cfg):
    design = sidecar.design()
    assert design == json.loads(json.dumps(SafetyFilter(cfg).design.to_dict()))
    sidecar.filter(X, U)
    status = sidecar.status()
    assert status["robot"] == "cartpole" and status["wire_version"] == 1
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
