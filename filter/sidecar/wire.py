"""The sidecar's wire format: versioned little-endian binary messages on the hot path, JSON elsewhere.

Every binary message starts with ``u8 version`` (= :data:`VERSION`) and ``u8 kind`` (:class:`Kind`).

Request, state and command messages (kinds 1, 3, 4) share a 24-byte header, ``struct`` format ``<BBHHHQq``:
``version, kind, n, m, flags, seq, t_ns`` followed by ``float64[n]`` state and ``float64[m]`` command.
A state message has ``m = 0``, a command message ``n = 0``. ``flags`` is reserved (send 0; ignored).
``t_ns`` is the sender's clock in ns; the sidecar echoes it and never interprets it (command age is
measured on the sidecar's clock, at arrival).

A reply (kind 2) has a 72-byte header, ``<BBBBHHIIQqddddd``: ``version, kind, mode, reason, m, status_len,
solver_iterations, reserved, seq, t_ns, barrier, barrier_next, raw_barrier_next, correction, solve_time_us``,
followed by ``float64[m]`` applied command, ``float64[m]`` LQR command and ``status_len`` bytes of ASCII
solver status. ``seq``/``t_ns`` echo the request (request/reply) or the state sample (relay). ``mode`` and
``reason`` are positions in :data:`MODES` and :data:`REASONS` (append-only lists).

Decoders never raise on bad input: they return a :class:`WireError` (code + message), which the service
sends back as a JSON error reply (see :meth:`WireError.to_json`). The sidecar's side of the hot path is
compiled (numba): :func:`read_vectors` checks and decodes a message in one call, and :func:`encode_record`
writes a reply straight from the filter's decision record; :func:`warm_up` compiles them.
"""

from __future__ import annotations

import functools
import json
import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numpy as np
from numba import njit

from filter.decision import (
    MODE_CODES,
    MODES,
    R_BARRIER,
    R_ITERS,
    R_MODE,
    R_REASON,
    REASONS,
    RECORD_SIZE,
    Decision,
)

VERSION = 1

_HEADER = struct.Struct("<BBHHHQq")
_REPLY = struct.Struct("<BBBBHHIIQqddddd")
_STAMP = struct.Struct("<Qq")  # seq, t_ns: bytes 8:24 of a request, state or command message
HEADER_SIZE = _HEADER.size  # 24
REPLY_HEADER_SIZE = _REPLY.size  # 72
_F64 = np.dtype("<f8")
_NONE = np.empty(0)
_U64_MAX = 2**64 - 1


class Kind(IntEnum):
    """Message kind, byte 1 of every binary message."""

    REQUEST = 1
    REPLY = 2
    STATE = 3
    COMMAND = 4


# plain ints for the hot path (an enum attribute lookup costs a quarter of a microsecond)
_KIND_REQUEST, _KIND_REPLY, _KIND_STATE, _KIND_COMMAND = map(
    int, (Kind.REQUEST, Kind.REPLY, Kind.STATE, Kind.COMMAND)
)


class ErrorCode(IntEnum):
    """Why a message was refused (JSON ``code``; the name, lower case, is ``error``)."""

    LENGTH = 1  # shorter than its header, or the length does not match the header's sizes
    VERSION = 2  # unknown format version
    KIND = 3  # not the message kind expected on this key expression
    SIZE = 4  # n or m differ from the robot's configuration
    NON_FINITE_STATE = 5  # NaN or infinity in the state
    NON_FINITE_COMMAND = 6  # NaN or infinity in the command
    CODE = 7  # mode or reason code out of range, or a non-ASCII solver status (replies)
    INTERNAL = 8  # the sidecar failed to decide (the request was well-formed); never expected
    BAD_JSON = 9  # a JSON control-plane payload that cannot be parsed


@dataclass(frozen=True, slots=True)
class WireError:
    """A refused message: ``code``, a human-readable ``message``, and the ``seq`` if it could be read."""

    code: ErrorCode
    message: str
    seq: int | None = None

    def to_json(self) -> bytes:
        """``{"code": int, "error": name, "message": str, "seq": int | null}`` as UTF-8."""
        body = {
            "code": int(self.code),
            "error": self.code.name.lower(),
            "message": self.message,
            "seq": self.seq,
        }
        return json.dumps(body).encode()

    @classmethod
    def from_json(cls, payload: bytes) -> WireError:
        """Parse :meth:`to_json` output; anything else becomes a BAD_JSON error carrying the text."""
        try:
            body = json.loads(payload)
            return cls(ErrorCode(int(body["code"])), str(body["message"]), body.get("seq"))
        except (ValueError, KeyError, TypeError):
            return cls(ErrorCode.BAD_JSON, payload.decode(errors="replace")[:200])


class Message(NamedTuple):
    """A decoded request, state or command message: ``state``/``command`` are float64 vectors (views of one
    new array; empty when absent), ready for :meth:`filter.safety_filter.SafetyFilter.decide`."""

    kind: Kind
    seq: int
    t_ns: int
    state: np.ndarray
    command: np.ndarray


class Reply(NamedTuple):
    """A decoded reply: the decision plus the echoed ``seq`` and ``t_ns``."""

    seq: int
    t_ns: int
    decision: Decision


# -- encoding -------------------------------------------------------------------------------------


def _f64(values, name: str) -> np.ndarray:
    if type(values) is np.ndarray and values.ndim == 1 and values.dtype == _F64:
        a = values  # the usual case: already little-endian float64
    else:
        a = np.ascontiguousarray(values, dtype=_F64).reshape(-1)
    if a.size > 0xFFFF:
        raise ValueError(f"{name} has {a.size} entries, more than the format's 65535")
    return a


def _encode(kind: int, seq: int, t_ns: int, state, command) -> bytes:
    x, u = _f64(state, "state"), _f64(command, "command")
    header = _HEADER.pack(VERSION, kind, x.size, u.size, 0, seq & _U64_MAX, t_ns)
    return header + x.tobytes() + u.tobytes()


def encode_request(seq: int, t_ns: int, state, command) -> bytes:
    """A request for ``…/filter``: state (n) and the policy's command (m), absolute units."""
    return _encode(_KIND_REQUEST, seq, t_ns, state, command)


def encode_state(seq: int, t_ns: int, state) -> bytes:
    """A state sample for ``…/state`` (relay)."""
    return _encode(_KIND_STATE, seq, t_ns, state, _NONE)


def encode_command(seq: int, t_ns: int, command) -> bytes:
    """A raw policy command for ``…/cmd/raw`` (relay)."""
    return _encode(_KIND_COMMAND, seq, t_ns, _NONE, command)


def encode_reply(seq: int, t_ns: int, d: Decision) -> bytes:
    """A reply (``…/filter``) or safe command (``…/cmd/safe``) carrying decision ``d``."""
    u, u_lqr = _f64(d.command, "command"), _f64(d.lqr_command, "LQR command")
    head = (MODE_CODES[d.mode], d.reason.code, 0, d.solver_iterations, d.barrier, d.barrier_next)
    record = np.concatenate([head, (d.raw_barrier_next, d.correction), u, u_lqr])
    return encode_record(seq, t_ns, record, d.solver_status, d.solve_time_us)


def encode_record(seq: int, t_ns: int, record: np.ndarray, status: str, solve_time_us: float) -> bytes:
    """The reply carrying a decision record (:mod:`filter.decision`, as written by
    :meth:`filter.safety_filter.SafetyFilter.decide`) and its solver ``status``."""
    stamp, m = _STAMP.pack(seq & _U64_MAX, t_ns), (record.shape[0] - RECORD_SIZE) // 2
    return _reply_bytes(stamp, record, m, _ascii(status), float(solve_time_us)).tobytes()


@njit(cache=True)
def _reply_bytes(stamp, record, m, status, solve_time_us):
    out = np.zeros(REPLY_HEADER_SIZE + 16 * m + len(status), np.uint8)
    out[0], out[1] = VERSION, _KIND_REPLY
    out[2], out[3] = int(record[R_MODE]), int(record[R_REASON])
    _put(out, 4, m, 2)
    _put(out, 6, len(status), 2)
    _put(out, 8, min(int(record[R_ITERS]), 0xFFFFFFFF), 4)
    for i in range(16):
        out[16 + i] = stamp[i]
    values = np.empty(5 + 2 * m)
    values[:4] = record[R_BARRIER : R_BARRIER + 4]  # h, h next, raw h next, correction
    values[4] = solve_time_us
    values[5:] = record[RECORD_SIZE : RECORD_SIZE + 2 * m]
    bits = values.view(np.uint64)
    for i in range(values.shape[0]):
        _put(out, 32 + 8 * i, bits[i], 8)
    for i in range(len(status)):
        out[REPLY_HEADER_SIZE + 16 * m + i] = status[i]
    return out


@njit(cache=True)
def _put(out, at, value, size):
    """``value`` as ``size`` little-endian bytes at ``out[at]``."""
    v = np.uint64(value)
    for i in range(size):
        out[at + i] = (v >> np.uint64(8 * i)) & np.uint64(0xFF)


@functools.lru_cache(maxsize=64)
def _ascii(status: str) -> bytes:
    """A solver status as ASCII (few distinct values: cached), at most 65535 bytes."""
    return status.encode("ascii", errors="replace")[:0xFFFF]


# -- decoding -------------------------------------------------------------------------------------


def _prefix(buf: bytes, kind: Kind, header_size: int) -> WireError | None:
    if len(buf) < 2:
        return WireError(ErrorCode.LENGTH, f"{len(buf)} bytes: too short for a message")
    if buf[0] != VERSION:
        return WireError(ErrorCode.VERSION, f"format version {buf[0]}, expected {VERSION}")
    if buf[1] != kind:
        return WireError(ErrorCode.KIND, f"message kind {buf[1]}, expected {kind.name} ({int(kind)})")
    if len(buf) < header_size:
        return WireError(ErrorCode.LENGTH, f"{len(buf)} bytes: shorter than the {header_size}-byte header")
    return None


def decode_message(buf: bytes, kind: Kind, n: int, m: int) -> Message | WireError:
    """Decode a request (n, m), state (n, 0) or command (0, m) message; never raises on bad bytes.

    ``n``/``m`` are the robot's sizes; the caller passes 0 for the part the kind does not carry.
    """
    values = np.empty(n + m)
    if read_vectors(buf, int(kind), n, m, values):  # the usual case: one compiled call
        seq, t_ns = _STAMP.unpack_from(buf, 8)
        return Message(kind, seq, t_ns, values[:n], values[n:])
    error = _prefix(buf, kind, HEADER_SIZE)  # something is wrong: find out what, in order
    if error is not None:
        return error
    _, _, got_n, got_m, _, seq, t_ns = _HEADER.unpack_from(buf)
    if (got_n, got_m) != (n, m):
        return WireError(ErrorCode.SIZE, f"sizes n={got_n}, m={got_m}; this robot expects n={n}, m={m}", seq)
    layout = _message(n + m)
    if len(buf) != layout.size:
        return WireError(ErrorCode.LENGTH, f"{len(buf)} bytes, expected {layout.size} for n={n}, m={m}", seq)
    values = layout.unpack_from(buf)[7:]
    if not all(map(math.isfinite, values[:n])):
        return WireError(ErrorCode.NON_FINITE_STATE, "state contains NaN or infinity", seq)
    return WireError(ErrorCode.NON_FINITE_COMMAND, "command contains NaN or infinity", seq)


@njit(cache=True)
def read_vectors(buf, kind, n, m, out) -> bool:
    """The state and command of a well-formed message of ``kind`` with sizes (n, m) into ``out``
    (float64[n + m]); False, with ``out`` untouched, for any other payload (then
    :func:`decode_message` tells what is wrong)."""
    k = n + m
    if len(buf) != HEADER_SIZE + 8 * k or buf[0] != VERSION or buf[1] != kind:
        return False
    if _get(buf, 2, 2) != n or _get(buf, 4, 2) != m:
        return False
    bits = np.empty(k, np.uint64)
    for i in range(k):
        bits[i] = _get(buf, HEADER_SIZE + 8 * i, 8)
    values = bits.view(np.float64)
    for i in range(k):
        if not math.isfinite(values[i]):
            return False
    out[:] = values
    return True


@njit(cache=True)
def _get(buf, at, size):
    """The little-endian unsigned integer of ``size`` bytes at ``buf[at]``."""
    v = np.uint64(0)
    for i in range(size):
        v |= np.uint64(buf[at + i]) << np.uint64(8 * i)
    return v


@functools.cache
def _message(count: int) -> struct.Struct:
    """The whole message: header and ``count`` doubles."""
    return struct.Struct(_HEADER.format + f"{count}d")


@functools.lru_cache(maxsize=256)
def _reply(m: int, status_len: int) -> struct.Struct:
    """The whole reply: header, two commands of ``m`` doubles, ``status_len`` ASCII bytes."""
    return struct.Struct(_REPLY.format + f"{2 * m}d{status_len}s")


def decode_reply(buf: bytes, m: int) -> Reply | WireError:
    """Decode a reply for a robot with ``m`` inputs; never raises on bad bytes.

    The applied command must be finite; barrier values may be NaN (e.g. for a malformed state).
    """
    if len(buf) >= REPLY_HEADER_SIZE and buf[0] == VERSION and buf[1] == _KIND_REPLY:  # usual: one unpack
        layout = _reply(m, buf[6] | buf[7] << 8)  # status_len, u16 at byte 6
        if (
            len(buf) == layout.size
            and buf[4] | buf[5] << 8 == m
            and buf[2] < len(MODES)
            and buf[3] < len(REASONS)
        ):
            fields = layout.unpack_from(buf)
            if math.isfinite(sum(fields[15:-1])) and fields[-1].isascii():  # a finite sum: all finite
                return _reply_of(fields, m)
    return _reply_problem(buf, m)


def _reply_of(fields: tuple, m: int) -> Reply:
    """The reply of a checked ``_reply`` unpack."""
    values = np.array(fields[15:-1])
    # positional, in Decision's field order: keyword construction costs microseconds on the hot path
    decision = Decision(
        values[:m],
        MODES[fields[2]],
        REASONS[fields[3]],
        *fields[10:14],
        values[m:],
        fields[-1].decode("ascii"),
        fields[6],
        fields[14],
    )
    return Reply(fields[8], fields[9], decision)


def _reply_problem(buf: bytes, m: int) -> Reply | WireError:
    """What is wrong with a reply, checked in order (or the reply, if nothing is)."""
    error = _prefix(buf, Kind.REPLY, REPLY_HEADER_SIZE)
    if error is not None:
        return error
    _, _, mode, reason, got_m, status_len, _, _, seq = _REPLY.unpack_from(buf)[:9]
    if got_m != m:
        return WireError(ErrorCode.SIZE, f"m={got_m}; this robot expects m={m}", seq)
    expected = REPLY_HEADER_SIZE + 16 * m + status_len
    if len(buf) != expected:
        return WireError(ErrorCode.LENGTH, f"{len(buf)} bytes, expected {expected}", seq)
    if mode >= len(MODES) or reason >= len(REASONS):
        return WireError(ErrorCode.CODE, f"mode code {mode} or reason code {reason} out of range", seq)
    fields = _reply(m, status_len).unpack_from(buf)
    if not all(map(math.isfinite, fields[15:-1])):
        return WireError(ErrorCode.NON_FINITE_COMMAND, "reply command contains NaN or infinity", seq)
    if not fields[-1].isascii():
        return WireError(ErrorCode.CODE, "solver status is not ASCII", seq)
    return _reply_of(fields, m)  # finite values whose sum overflowed


@functools.cache
def warm_up() -> None:
    """Compile (or load from the cache) the codec's kernels now, not at the first message. Once per
    process."""
    record = np.zeros(RECORD_SIZE + 2)
    encode_record(0, 0, record, "not_run", 0.0)
    decode_message(encode_request(0, 0, [0.0], [0.0]), Kind.REQUEST, 1, 1)
