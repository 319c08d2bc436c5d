"""The sidecar's compiled hot path (:mod:`filter.sidecar.core` calls it): a relay state read and checked
(:func:`read_state`), the relay step — the command's age, the state, the decision and the reply bound to
the state — in one call (:func:`relay_step`), a request's decision and reply in one (:func:`decide_reply`),
and their compiled entry points for a filter's argument types (:func:`warm_up`). Outcome codes sit below
:func:`filter.kernels.decide`'s (a mode code ≥ 0, MALFORMED, OUTSIDE)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numba import njit

from filter import Reason, SafetyFilter
from filter.decision import R_CODE, REASON_CODES, RECORD_SIZE
from filter.kernels import decide, unpack

from . import wire
from .wire import FLAG_CERTIFIED, FLAG_RESET, KIND_STATE, read_uint, read_vectors, write_binding, write_reply

__all__ = [
    "ACCEPTED",
    "BAD_COMMAND",
    "NOT_FRAMED",
    "NO_REPLY",
    "POLICY_LOST",
    "REPLAY",
    "RESET",
    "STALE",
    "STALE_COMMAND",
    "UNDECIDED",
    "decide_reply",
    "read_state",
    "relay_step",
    "warm_up",
]

# read_state's outcomes, and the decision's beyond the kernel's
ACCEPTED, RESET, UNDECIDED, NOT_FRAMED, REPLAY, STALE = -10, -11, -12, -13, -14, -15
NO_REPLY = -1  # the compiled step wrote no reply
POLICY_LOST, BAD_COMMAND, STALE_COMMAND = (
    REASON_CODES[r] for r in (Reason.POLICY_LOST, Reason.BAD_COMMAND, Reason.STALE_COMMAND)
)


@njit(cache=True)
def read_state(buf, n, seq, now, deadline, x):
    """Read a relay state message into ``x`` and check it: its framing, sizes and finite values
    (:func:`~filter.sidecar.wire.read_vectors`; else ``NOT_FRAMED``), its seq above the last accepted
    one (``seq`` = [any accepted, last]; else ``REPLAY``; an accepted seq is remembered), its ``t_ns``
    within ``deadline`` ns of ``now`` (else ``STALE``; compared as floats: an arbitrary ``t_ns`` cannot
    overflow); ``RESET`` for an accepted episode start, else ``ACCEPTED``."""
    if not read_vectors(buf, KIND_STATE, n, 0, x):
        return NOT_FRAMED
    s = read_uint(buf, 8, 8)
    if seq[0] != 0 and s <= seq[1]:
        return REPLAY
    seq[0], seq[1] = 1, s
    t_ns = float(np.int64(read_uint(buf, 16, 8)))
    if abs(float(now) - t_ns) > deadline:
        return STALE
    return RESET if read_uint(buf, 6, 2) & np.uint64(FLAG_RESET) else ACCEPTED


@njit(cache=True)
def relay_step(buf, seq, now, deadline, statuses, replies, qp, block, layout, counts, x, u_pi,
                reason, t_pi):  # fmt: skip
    """The command's reason code ``forced``: ``reason`` (the core's, for a command it cannot use), or for
    −1 (a command ``u_pi`` stamped ``t_pi``) ``STALE_COMMAND`` when ``t_pi`` is more than ``deadline``
    ns from ``now`` (exact int64 arithmetic: an accepted command's ``t_pi`` was within the deadline of
    the clock); then :func:`read_state` into ``x``, and for an accepted state (not an episode start)
    :func:`decide_reply` (u* for a forced reason; the reply bound to ``buf``): ``(outcome, k, forced)``,
    the outcome being :func:`read_state`'s or the kernel's ``why``."""
    forced = reason
    if forced < 0 and abs(now - t_pi) > deadline:
        forced = STALE_COMMAND
    outcome = read_state(buf, x.shape[0], seq, now, deadline, x)
    if outcome != ACCEPTED:
        return outcome, NO_REPLY, forced
    u = u_pi if forced < 0 else unpack(block, layout)[1][x.shape[0] :]  # z_goal's u*
    why, k = decide_reply(buf, statuses, replies, 0, qp, block, layout, counts, x, u, forced)
    return why, k, forced


@njit(cache=True)
def decide_reply(message, statuses, replies, error, qp, block, layout, counts, x, u_pi, forced):
    """:func:`filter.kernels.decide` (its arguments packed: :attr:`SafetyFilter.kernel_arguments
    <filter.safety_filter.SafetyFilter.kernel_arguments>`) and, in the same compiled call, the reply
    (:func:`~filter.sidecar.wire.write_reply`, solve time 0, bound to ``message``, the request or state
    it answers: :func:`~filter.sidecar.wire.write_binding`) into ``replies[k]`` when the kernel decided
    inside S with no solver failure (``statuses``: the ASCII statuses of ``NOT_RUN`` and ``SOLVED``, k
    the record's code; ``replies``: a buffer of each one's size; certified); otherwise ``k`` =
    ``NO_REPLY``, and the caller completes the decision and encodes it. Returns ``(why, k)``: two
    integers, because an array returned to Python costs microseconds between messages."""
    M, z_goal, G, W, E, limits, rate, params, memory, y, work, record = unpack(block, layout)
    why = decide(
        qp, M, z_goal, G, W, E, limits, rate, params, memory, counts, y, work, x, u_pi, forced, record
    )
    code = int(record[R_CODE])
    if why < 0 or code >= len(statuses):
        return why, NO_REPLY
    m = (record.shape[0] - RECORD_SIZE) // 2
    write_reply(replies[code], record, m, statuses[code], 0.0, error, FLAG_CERTIFIED)
    write_binding(replies[code], message)
    return why, code


def warm_up(f: SafetyFilter, statuses: tuple[bytes, ...], replies: tuple[bytearray, ...]) -> tuple:
    """Compile (or load) the relay's kernels for ``f``'s argument types, on copies of its arrays: the
    decisions at the goal leave ``f`` untouched (``replies``, the core's reply buffers, are scratch that
    every reply overwrites). Returns ``(relay_step, decide_reply)``: the entry points of
    :func:`relay_step` and :func:`decide_reply` for those types (:func:`_entry`), or the dispatchers
    themselves when ``f``'s decision is not the compiled one."""
    x, u = f.design.x_goal.astype(float), f.design.u_goal.astype(float)
    state = wire.encode_state(1, 0, x)
    read_state(state, x.size, np.zeros(2, np.uint64), 0, 1, x.copy())
    kernel = f.kernel_arguments
    if kernel is None:
        return relay_step, decide_reply
    copies = tuple(a.copy() if isinstance(a, np.ndarray) else a for a in kernel)
    seq = np.zeros(2, np.uint64)
    return (
        _entry(relay_step, state, seq, 0, 1, statuses, replies, *copies, x, u, -1, 0),
        _entry(decide_reply, state, statuses, replies, 0, *copies, x, u, -1),
    )


def _entry(kernel, *args) -> Callable:
    """``kernel`` called on ``args`` (compiled or loaded for their types), and its compiled entry point for
    those types: called directly, it skips the dispatcher's resolution of the argument types (about 4 µs
    for the relay step's 14 arguments between messages a millisecond apart); it takes only those types."""
    kernel(*args)
    return kernel.overloads[tuple(kernel.typeof_pyval(a) for a in args)].entry_point
