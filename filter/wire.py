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
sends back as a JSON error reply (see :meth:`WireError.to_json`).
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

from .safety_filter import Decision, Mode, Reason

VERSION = 1
MODES: tuple[Mode, ...] = tuple(Mode)
REASONS: tuple[Reason, ...] = tuple(Reason)
_MODE_CODES = {mode: i for i, mode in enumerate(MODES)}

_HEADER = struct.Struct("<BBHHHQq")
_REPLY = struct.Struct("<BBBBHHIIQqddddd")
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
    """A decoded request, state or command message: ``state``/``command`` are read-only float64 views of
    the payload (empty when absent)."""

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
    status = _ascii(d.solver_status)
    header = _REPLY.pack(
        VERSION,
        _KIND_REPLY,
        _MODE_CODES[d.mode],
        d.reason.code,
        u.size,
        len(status),
        min(d.solver_iterations, 0xFFFFFFFF),
        0,
        seq & _U64_MAX,
        t_ns,
        d.barrier,
        d.barrier_next,
        d.raw_barrier_next,
        d.correction,
        d.solve_time_us,
    )
    return header + u.tobytes() + u_lqr.tobytes() + status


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
    layout = _message(n + m)
    if len(buf) == layout.size and buf[0] == VERSION and buf[1] == kind:  # the usual case: one unpack
        fields = layout.unpack_from(buf)
        if fields[2] == n and fields[3] == m:
            return _message_or_error(buf, kind, n, m, fields[5], fields[6], fields[7:])
    error = _prefix(buf, kind, HEADER_SIZE)  # something is wrong: find out what, in order
    if error is not None:
        return error
    _, _, got_n, got_m, _, seq, t_ns = _HEADER.unpack_from(buf)
    if (got_n, got_m) != (n, m):
        return WireError(ErrorCode.SIZE, f"sizes n={got_n}, m={got_m}; this robot expects n={n}, m={m}", seq)
    return WireError(ErrorCode.LENGTH, f"{len(buf)} bytes, expected {layout.size} for n={n}, m={m}", seq)


def _message_or_error(buf: bytes, kind: Kind, n: int, m: int, seq: int, t_ns: int, values: tuple):
    if not math.isfinite(sum(values)):  # a finite sum means all are finite; otherwise look closer
        if not all(map(math.isfinite, values[:n])):
            return WireError(ErrorCode.NON_FINITE_STATE, "state contains NaN or infinity", seq)
        if not all(map(math.isfinite, values[n:])):
            return WireError(ErrorCode.NON_FINITE_COMMAND, "command contains NaN or infinity", seq)
    both = np.frombuffer(buf, _F64, n + m, HEADER_SIZE)
    return Message(kind, seq, t_ns, both[:n], both[n:])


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


# -- key expressions -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Keys:
    """The key expressions of one robot's sidecar, all under ``safety/<robot>/``."""

    robot: str

    @property
    def prefix(self) -> str:
        return f"safety/{self.robot}"

    @property
    def filter(self) -> str:
        """Queryable: binary request -> binary reply (or a JSON error reply)."""
        return f"{self.prefix}/filter"

    @property
    def state(self) -> str:
        """Relay input: binary state messages from the robot."""
        return f"{self.prefix}/state"

    @property
    def cmd_raw(self) -> str:
        """Relay input: binary command messages from the policy."""
        return f"{self.prefix}/cmd/raw"

    @property
    def cmd_safe(self) -> str:
        """Relay output: binary reply messages, one per fresh state sample."""
        return f"{self.prefix}/cmd/safe"

    @property
    def status(self) -> str:
        """JSON telemetry, published at the status rate and at once when an alarm is raised."""
        return f"{self.prefix}/status"

    @property
    def design(self) -> str:
        """Queryable: the filter design as JSON."""
        return f"{self.prefix}/design"

    @property
    def sidecar_token(self) -> str:
        """Liveliness token held by the sidecar."""
        return f"{self.prefix}/alive/sidecar"

    def policy_token(self, session_id: str) -> str:
        """Liveliness token held by one policy session (relay): ``…/alive/policy/<session id>``."""
        return f"{self.prefix}/alive/policy/{session_id}"

    @property
    def policy_tokens(self) -> str:
        """What the sidecar watches: losing the last policy token sends the relay to LQR at once."""
        return f"{self.prefix}/alive/policy/**"
