"""The sidecar's wire format (version 2): versioned little-endian binary messages on the hot path, JSON
elsewhere.

Every binary message starts with ``u8 version`` (= :data:`VERSION`) and ``u8 kind`` (:class:`Kind`).

Request, state and command messages (kinds 1, 3, 4) share a 32-byte header, ``struct`` format
``<BBHHHQqQ``: ``version, kind, n, m, flags, seq, t_ns, sender`` followed by ``float64[n]`` state and
``float64[m]`` command. A state message has ``m = 0``, a command message ``n = 0``.

- ``flags``: bit 0 (:data:`FLAG_RESET`) = episode start: the sidecar resets this requester's filter (a
  request) or the relay's (a state) to a freshly built one before deciding. Other bits: reserved, send 0.
- ``seq``: the sender's sequence number; the sidecar accepts only a ``seq`` above the last one it accepted
  from the same sender (replays and reordering are refused).
- ``t_ns``: the sender's ``CLOCK_MONOTONIC`` in ns (``time.monotonic_ns()``, shared by all processes on one
  host): the sidecar measures the age of states, commands and requests from it, not from arrival.
- ``sender``: the requester id (request/reply: the sidecar keeps one filter memory per requester id), any
  64-bit value fixed for the lifetime of a client; states and commands carry it too (0 is allowed).

A reply (kind 2) has an 88-byte header, ``<BBBBHHIHHQqQQddddd``: ``version, kind, mode, reason, m,
status_len, solver_iterations, flags, error, seq, t_ns, sender, digest, barrier, barrier_next,
raw_barrier_next, correction, solve_time_us``, followed by ``float64[m]`` applied command, ``float64[m]``
LQR command and ``status_len`` bytes of ASCII solver status.

- ``seq``, ``t_ns``, ``sender`` echo the request (request/reply) or the state sample (relay), and
  ``digest`` is :func:`digest` of that whole message (the first 8 bytes of BLAKE2b, as a little-endian
  u64): a client applies a reply only if it answers the exact bytes it sent.
- ``flags``: bit 0 (:data:`FLAG_CERTIFIED`) is ``Decision.certified`` (the applied command carries a
  verified certificate on the model); other bits reserved, 0.
- ``error``: 0, or the :class:`ErrorCode` of a refused input when the reply is the safe fallback for it
  (a non-finite or wrongly sized state: ``u*`` with ``bad_state``; a bad command: LQR with
  ``bad_command``).
- ``mode`` and ``reason`` are positions in :data:`MODES` and :data:`REASONS` (append-only lists).

Decoders never raise on bad input: they return a :class:`WireError` (code + message), which the service
sends back as a JSON error reply (see :meth:`WireError.to_json`) when a message cannot even be framed. The
sidecar's side of the hot path is compiled (numba): :func:`read_vectors` checks and decodes a message in one
call, and :func:`encode_record` writes a reply straight from the filter's decision record;
:func:`warm_up` compiles them.
"""

from __future__ import annotations

import functools
import hashlib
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

VERSION = 2

_HEADER = struct.Struct("<BBHHHQqQ")
_REPLY = struct.Struct("<BBBBHHIHHQqQQddddd")
_STAMP = struct.Struct("<QqQ")  # seq, t_ns, sender: bytes 8:32 of a request, state or command message
HEADER_SIZE = _HEADER.size  # 32
REPLY_HEADER_SIZE = _REPLY.size  # 88
SOLVE_TIME_AT = REPLY_HEADER_SIZE - 8  # offset of a reply's solve_time_us (float64)
_REPLY_VALUES = 13  # index of the first double in a _REPLY unpack
_REPLY_COMMANDS = _REPLY_VALUES + 5  # ... and of the first command entry
_F64 = np.dtype("<f8")
_NONE = np.empty(0)
_U64_MAX = 2**64 - 1
FLAG_RESET = 1  # request / state flags: episode start, reset the filter memory before deciding
FLAG_CERTIFIED = 1  # reply flags: Decision.certified (the applied command carries a verified certificate)


class Kind(IntEnum):
    """Message kind, byte 1 of every binary message."""

    REQUEST = 1
    REPLY = 2
    STATE = 3
    COMMAND = 4


# plain ints for the hot path (an enum attribute lookup costs a quarter of a microsecond)
_KIND_REQUEST, _KIND_REPLY, KIND_STATE, _KIND_COMMAND = map(
    int, (Kind.REQUEST, Kind.REPLY, Kind.STATE, Kind.COMMAND)
)


class ErrorCode(IntEnum):
    """Why a message was refused (JSON ``code``, or a reply's ``error``; the lower-case name: ``error``)."""

    LENGTH = 1  # shorter than its header, or the length does not match the header's sizes
    VERSION = 2  # unknown format version
    KIND = 3  # not the message kind expected on this key expression
    SIZE = 4  # n or m differ from the robot's configuration
    NON_FINITE_STATE = 5  # NaN or infinity in the state
    NON_FINITE_COMMAND = 6  # NaN or infinity in the command
    CODE = 7  # mode or reason code out of range, or a non-ASCII solver status (replies)
    INTERNAL = 8  # the sidecar failed to decide (the request was well-formed); never expected
    BAD_JSON = 9  # a JSON control-plane payload that cannot be parsed
    REPLAY = 10  # seq not above the last one accepted from this sender
    STALE = 11  # t_ns older than the deadline (or ahead of the sidecar's clock by more)
    SOURCE = 12  # not from the robot's session (states) or a policy's session (commands)
    BINDING = 13  # (client side) a reply whose seq, sender or digest is not the request's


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
    new array; empty when absent), ready for :meth:`filter.safety_filter.SafetyFilter.decide`. ``stamp`` is
    what a reply to it carries (:func:`reply_stamp`)."""

    kind: Kind
    seq: int
    t_ns: int
    sender: int
    flags: int
    stamp: bytes
    state: np.ndarray
    command: np.ndarray


class Reply(NamedTuple):
    """A decoded reply: the decision, the echoed ``seq``, ``t_ns``, ``sender``, the request's ``digest``, the
    reply ``flags`` and ``error`` (0, or the :class:`ErrorCode` of the refused input it falls back for)."""

    seq: int
    t_ns: int
    sender: int
    digest: int
    flags: int
    error: int
    decision: Decision


def digest(message: bytes) -> bytes:
    """The 8-byte digest a reply carries of the message it answers: BLAKE2b-64 of the whole message."""
    return hashlib.blake2b(message, digest_size=8).digest()


def reply_stamp(message: bytes) -> bytes:
    """Bytes 16:48 of a reply to ``message`` (32 bytes or more): its seq, t_ns and sender, then its digest."""
    return message[8:32] + digest(message)


# -- encoding -------------------------------------------------------------------------------------


def _f64(values, name: str) -> np.ndarray:
    if type(values) is np.ndarray and values.ndim == 1 and values.dtype == _F64:
        a = values  # the usual case: already little-endian float64
    else:
        a = np.ascontiguousarray(values, dtype=_F64).reshape(-1)
    if a.size > 0xFFFF:
        raise ValueError(f"{name} has {a.size} entries, more than the format's 65535")
    return a


def _encode(kind: int, seq: int, t_ns: int, state, command, sender: int, flags: int) -> bytes:
    x, u = _f64(state, "state"), _f64(command, "command")
    header = _HEADER.pack(VERSION, kind, x.size, u.size, flags, seq & _U64_MAX, t_ns, sender & _U64_MAX)
    return header + x.tobytes() + u.tobytes()


def encode_request(seq: int, t_ns: int, state, command, *, sender: int = 0, flags: int = 0) -> bytes:
    """A request for ``…/filter``: state (n) and the policy's command (m), absolute units; ``t_ns``
    monotonic ns, ``sender`` the requester id, ``flags`` e.g. :data:`FLAG_RESET`."""
    return _encode(_KIND_REQUEST, seq, t_ns, state, command, sender, flags)


def encode_state(seq: int, t_ns: int, state, *, sender: int = 0, flags: int = 0) -> bytes:
    """A state sample for ``…/state`` (relay)."""
    return _encode(KIND_STATE, seq, t_ns, state, _NONE, sender, flags)


def encode_command(seq: int, t_ns: int, command, *, sender: int = 0) -> bytes:
    """A raw policy command for ``…/cmd/raw`` (relay)."""
    return _encode(_KIND_COMMAND, seq, t_ns, _NONE, command, sender, 0)


def encode_reply(stamp: bytes, d: Decision, error: int = 0) -> bytes:
    """A reply (``…/filter``) or safe command (``…/cmd/safe``) carrying decision ``d``; ``stamp`` is
    :func:`reply_stamp` of the message it answers, ``error`` the :class:`ErrorCode` of a refused input."""
    u, u_lqr = _f64(d.command, "command"), _f64(d.lqr_command, "LQR command")
    head = (MODE_CODES[d.mode], d.reason.code, 0, d.solver_iterations, d.barrier, d.barrier_next)
    record = np.concatenate([head, (d.raw_barrier_next, d.correction), u, u_lqr])
    flags = FLAG_CERTIFIED if d.certified else 0
    return encode_record(stamp, record, d.solver_status, d.solve_time_us, error, flags)


def encode_record(
    stamp: bytes, record: np.ndarray, status: str, solve_time_us: float, error: int = 0, flags: int = 0
) -> bytes:
    """The reply carrying a decision record (:mod:`filter.decision`, as written by
    :meth:`filter.safety_filter.SafetyFilter.decide`), its solver ``status`` and reply ``flags``
    (:data:`FLAG_CERTIFIED`); ``stamp`` as in :func:`encode_reply`."""
    m, text = (record.shape[0] - RECORD_SIZE) // 2, ascii_status(status)
    out = bytearray(reply_size(m, text))
    write_reply(out, record, m, text, float(solve_time_us), error, flags)
    out[16:48] = stamp
    return bytes(out)


def reply_size(m: int, status: bytes) -> int:
    """The size (bytes) of a reply with ``m`` inputs and the ASCII solver ``status``."""
    return REPLY_HEADER_SIZE + 16 * m + len(status)


@njit(cache=True)
def write_reply(out, record, m, status, solve_time_us, error, flags):
    """Write the reply of :func:`encode_record` but its binding (bytes 16:48: :func:`write_binding`)
    into ``out`` (a writable buffer of :func:`reply_size` bytes; compiled, callable from other kernels,
    and allocating no array of its own for the caller to receive: a returned array costs microseconds
    between messages); ``status`` ASCII bytes, ``m`` the number of inputs."""
    out[0], out[1] = VERSION, _KIND_REPLY
    out[2], out[3] = int(record[R_MODE]), int(record[R_REASON])
    _put(out, 4, m, 2)
    _put(out, 6, len(status), 2)
    _put(out, 8, min(int(record[R_ITERS]), 0xFFFFFFFF), 4)
    _put(out, 12, flags, 2)
    _put(out, 14, error, 2)
    values = np.empty(5 + 2 * m)
    values[:4] = record[R_BARRIER : R_BARRIER + 4]  # h, h next, raw h next, correction
    values[4] = solve_time_us
    values[5:] = record[RECORD_SIZE : RECORD_SIZE + 2 * m]
    bits = values.view(np.uint64)
    for i in range(values.shape[0]):
        _put(out, 48 + 8 * i, bits[i], 8)
    for i in range(len(status)):
        out[REPLY_HEADER_SIZE + 16 * m + i] = status[i]


@njit(cache=True)
def write_binding(out, message):
    """Bytes 16:48 of a reply to ``message`` (32 bytes or more) into ``out``: :func:`reply_stamp`, in
    compiled code (the digest by :func:`_blake2b_64`)."""
    for i in range(24):
        out[16 + i] = message[8 + i]
    _put(out, 40, _blake2b_64(message), 8)


# BLAKE2b (RFC 7693), unkeyed, 8-byte digest: the parameter block's first word is 0x01010000 | digest size
_IV = np.array(
    [
        0x6A09E667F3BCC908, 0xBB67AE8584CAA73B, 0x3C6EF372FE94F82B, 0xA54FF53A5F1D36F1,
        0x510E527FADE682D1, 0x9B05688C2B3E6C1F, 0x1F83D9ABFB41BD6B, 0x5BE0CD19137E2179,
    ],
    np.uint64,
)  # fmt: skip
_SIGMA = np.array(
    [
        [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15],
        [14, 10, 4, 8, 9, 15, 13, 6, 1, 12, 0, 2, 11, 7, 5, 3],
        [11, 8, 12, 0, 5, 2, 15, 13, 10, 14, 3, 6, 7, 1, 9, 4],
        [7, 9, 3, 1, 13, 12, 11, 14, 2, 6, 5, 10, 4, 0, 15, 8],
        [9, 0, 5, 7, 2, 4, 10, 15, 14, 1, 11, 12, 6, 8, 3, 13],
        [2, 12, 6, 10, 0, 11, 8, 3, 4, 13, 7, 5, 15, 14, 1, 9],
        [12, 5, 1, 15, 14, 13, 4, 10, 0, 7, 6, 3, 9, 2, 8, 11],
        [13, 11, 7, 14, 12, 1, 3, 9, 5, 0, 15, 4, 8, 6, 2, 10],
        [6, 15, 14, 9, 11, 3, 0, 8, 12, 2, 13, 7, 1, 4, 10, 5],
        [10, 2, 8, 4, 7, 6, 1, 5, 15, 11, 9, 14, 3, 12, 13, 0],
    ],
    np.int64,
)
_G_LANES = np.array(
    [[0, 4, 8, 12], [1, 5, 9, 13], [2, 6, 10, 14], [3, 7, 11, 15],
     [0, 5, 10, 15], [1, 6, 11, 12], [2, 7, 8, 13], [3, 4, 9, 14]],
    np.int64,
)  # fmt: skip
_BLOCK = 128


@njit(cache=True)
def _rotr(x, n):
    return (x >> np.uint64(n)) | (x << np.uint64(64 - n))


@njit(cache=True)
def _blake2b_64(message):
    """:func:`digest` of ``message`` as a u64 (its little-endian value), compiled."""
    h = _IV.copy()
    h[0] ^= np.uint64(0x01010008)
    v, w = np.empty(16, np.uint64), np.empty(16, np.uint64)
    size = len(message)
    start = 0
    while True:
        last = size - start <= _BLOCK
        for i in range(16):  # the block's words, little-endian, zero-padded
            word = np.uint64(0)
            for b in range(8):
                at = start + 8 * i + b
                if at < size:
                    word |= np.uint64(message[at]) << np.uint64(8 * b)
            w[i] = word
        v[:8] = h
        v[8:] = _IV
        v[12] ^= np.uint64(min(start + _BLOCK, size))  # bytes so far (the high words stay 0)
        if last:
            v[14] = ~v[14]
        for r in range(12):
            s = _SIGMA[r % 10]
            for g in range(8):
                a, b, c, d = _G_LANES[g, 0], _G_LANES[g, 1], _G_LANES[g, 2], _G_LANES[g, 3]
                v[a] = v[a] + v[b] + w[s[2 * g]]
                v[d] = _rotr(v[d] ^ v[a], 32)
                v[c] = v[c] + v[d]
                v[b] = _rotr(v[b] ^ v[c], 24)
                v[a] = v[a] + v[b] + w[s[2 * g + 1]]
                v[d] = _rotr(v[d] ^ v[a], 16)
                v[c] = v[c] + v[d]
                v[b] = _rotr(v[b] ^ v[c], 63)
        for i in range(8):
            h[i] ^= v[i] ^ v[i + 8]
        if last:
            return h[0]
        start += _BLOCK


@njit(cache=True)
def _put(out, at, value, size):
    """``value`` as ``size`` little-endian bytes at ``out[at]``."""
    v = np.uint64(value)
    for i in range(size):
        out[at + i] = (v >> np.uint64(8 * i)) & np.uint64(0xFF)


@functools.lru_cache(maxsize=64)
def ascii_status(status: str) -> bytes:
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
    (Freshness, replays and sources are the service's checks, not the codec's.)

    ``n``/``m`` are the robot's sizes; the caller passes 0 for the part the kind does not carry.
    """
    values = np.empty(n + m)
    if read_vectors(buf, int(kind), n, m, values):  # the usual case: one compiled call
        seq, t_ns, sender = _STAMP.unpack_from(buf, 8)
        flags = buf[6] | buf[7] << 8
        return Message(kind, seq, t_ns, sender, flags, reply_stamp(buf), values[:n], values[n:])
    error = _prefix(buf, kind, HEADER_SIZE)  # something is wrong: find out what, in order
    if error is not None:
        return error
    _, _, got_n, got_m, _, seq, _, _ = _HEADER.unpack_from(buf)
    if (got_n, got_m) != (n, m):
        return WireError(ErrorCode.SIZE, f"sizes n={got_n}, m={got_m}; this robot expects n={n}, m={m}", seq)
    layout = _message(n + m)
    if len(buf) != layout.size:
        return WireError(ErrorCode.LENGTH, f"{len(buf)} bytes, expected {layout.size} for n={n}, m={m}", seq)
    values = layout.unpack_from(buf)[8:]
    if not all(map(math.isfinite, values[:n])):
        return WireError(ErrorCode.NON_FINITE_STATE, "state contains NaN or infinity", seq)
    return WireError(ErrorCode.NON_FINITE_COMMAND, "command contains NaN or infinity", seq)


def decode_unchecked(buf: bytes, kind: Kind) -> Message | None:
    """A ``kind`` message whose framing is consistent with its own ``n``, ``m`` (values unchecked: maybe
    non-finite, sizes maybe not the robot's), for a fallback reply to it; None if even that fails."""
    if _prefix(buf, kind, HEADER_SIZE) is not None:
        return None
    _, _, n, m, flags, seq, t_ns, sender = _HEADER.unpack_from(buf)
    if len(buf) != HEADER_SIZE + 8 * (n + m):
        return None
    values = np.frombuffer(buf, _F64, n + m, HEADER_SIZE).copy()
    return Message(kind, seq, t_ns, sender, flags, reply_stamp(buf), values[:n], values[n:])


@njit(cache=True)
def read_vectors(buf, kind, n, m, out) -> bool:
    """The state and command of a well-formed message of ``kind`` with sizes (n, m) into ``out``
    (float64[n + m]); False, with ``out`` untouched, for any other payload (then
    :func:`decode_message` tells what is wrong)."""
    k = n + m
    if len(buf) != HEADER_SIZE + 8 * k or buf[0] != VERSION or buf[1] != kind:
        return False
    if read_uint(buf, 2, 2) != n or read_uint(buf, 4, 2) != m:
        return False
    bits = np.empty(k, np.uint64)
    for i in range(k):
        bits[i] = read_uint(buf, HEADER_SIZE + 8 * i, 8)
    values = bits.view(np.float64)
    for i in range(k):
        if not math.isfinite(values[i]):
            return False
    out[:] = values
    return True


@njit(cache=True)
def read_uint(buf, at, size):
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
            if (
                math.isfinite(sum(fields[_REPLY_COMMANDS:-1])) and fields[-1].isascii()
            ):  # a finite sum: all finite
                return _reply_of(fields, m)
    return _reply_problem(buf, m)


def _reply_of(fields: tuple, m: int) -> Reply:
    """The reply of a checked ``_reply`` unpack."""
    values = np.array(fields[_REPLY_COMMANDS:-1])
    # positional, in Decision's field order: keyword construction costs microseconds on the hot path
    decision = Decision(
        values[:m],
        MODES[fields[2]],
        REASONS[fields[3]],
        *fields[_REPLY_VALUES : _REPLY_VALUES + 4],
        values[m:],
        fields[-1].decode("ascii"),
        fields[6],
        fields[_REPLY_VALUES + 4],
        bool(fields[7] & FLAG_CERTIFIED),
    )
    return Reply(*fields[9:13], fields[7], fields[8], decision)


def _reply_problem(buf: bytes, m: int) -> Reply | WireError:
    """What is wrong with a reply, checked in order (or the reply, if nothing is)."""
    error = _prefix(buf, Kind.REPLY, REPLY_HEADER_SIZE)
    if error is not None:
        return error
    _, _, mode, reason, got_m, status_len, _, _, _, seq = _REPLY.unpack_from(buf)[:10]
    if got_m != m:
        return WireError(ErrorCode.SIZE, f"m={got_m}; this robot expects m={m}", seq)
    expected = REPLY_HEADER_SIZE + 16 * m + status_len
    if len(buf) != expected:
        return WireError(ErrorCode.LENGTH, f"{len(buf)} bytes, expected {expected}", seq)
    if mode >= len(MODES) or reason >= len(REASONS):
        return WireError(ErrorCode.CODE, f"mode code {mode} or reason code {reason} out of range", seq)
    fields = _reply(m, status_len).unpack_from(buf)
    if not all(map(math.isfinite, fields[_REPLY_COMMANDS:-1])):
        return WireError(ErrorCode.NON_FINITE_COMMAND, "reply command contains NaN or infinity", seq)
    if not fields[-1].isascii():
        return WireError(ErrorCode.CODE, "solver status is not ASCII", seq)
    return _reply_of(fields, m)  # finite values whose sum overflowed


@functools.cache
def warm_up() -> None:
    """Compile (or load from the cache) the codec's kernels now, not at the first message. Once per
    process."""
    record = np.zeros(RECORD_SIZE + 2)
    encode_record(bytes(32), record, "not_run", 0.0)
    write_binding(bytearray(reply_size(1, b"")), bytes(32))
    decode_message(encode_request(0, 0, [0.0], [0.0]), Kind.REQUEST, 1, 1)
