"""The shipped conformance vectors (tests/filter/sidecar/vectors/): the codec and the sidecar still match
them, so a client in another language can check itself against the same files."""

import json
import math
from pathlib import Path

import pytest

from filter.sidecar.vectors import CLOCK_NS, cases, decoded, generate
from filter.sidecar.wire import VERSION, ErrorCode
from tests.conftest import CARTPOLE

VECTORS = Path(__file__).parent / "vectors" / "cartpole.json"


@pytest.fixture(scope="module")
def shipped():
    return json.loads(VECTORS.read_text())


@pytest.fixture(scope="module")
def now():
    return generate(CARTPOLE)


def close(a, b, name):
    if isinstance(a, float) or isinstance(b, float):
        assert a is not None and b is not None and math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9), name
    elif isinstance(a, list):
        assert len(a) == len(b), name
        for x, y in zip(a, b, strict=True):
            close(x, y, name)
    else:
        assert a == b, name


def test_the_requests_are_what_the_encoder_writes(shipped):
    assert shipped["clock_ns"] == CLOCK_NS and bytes.fromhex(shipped["cases"][0]["request"])[0] == VERSION
    assert [(name, request.hex()) for name, request in cases(shipped["n"], shipped["m"])] == [
        (c["name"], c["request"]) for c in shipped["cases"]
    ]


def test_the_decoder_reads_the_shipped_replies(shipped):
    for c in shipped["cases"]:
        got = decoded(c["ok"], bytes.fromhex(c["reply"]), shipped["m"])
        assert set(got) == set(c["decoded"]), c["name"]
        for key, value in c["decoded"].items():
            close(got[key], value, f"{c['name']}: {key}")


def test_the_sidecar_still_answers_as_shipped(shipped, now):
    assert [c["ok"] for c in now["cases"]] == [c["ok"] for c in shipped["cases"]]
    for got, want in zip(now["cases"], shipped["cases"], strict=True):
        for key, value in want["decoded"].items():
            if key not in ("solve_time_us", "message"):  # wall time; wording
                close(got["decoded"][key], value, f"{want['name']}: {key}")


def test_every_error_a_client_can_meet_is_covered(shipped):
    errors = {c["decoded"]["error"] for c in shipped["cases"] if not c["ok"]}  # JSON error replies
    fallbacks = {
        ErrorCode(c["decoded"]["error"]).name.lower()
        for c in shipped["cases"]
        if c["ok"] and c["decoded"]["error"]
    }
    assert errors == {"length", "version", "kind", "replay"}
    assert fallbacks >= {"size", "non_finite_state", "non_finite_command", "stale"}
