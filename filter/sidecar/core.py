"""The sidecar's decisions without a transport: what :class:`filter.sidecar.service.Sidecar` does with
each message it receives, on an injectable clock, so that it is tested without Zenoh.

- request/reply (``on_request``): decode, refuse replays and stale requests, decide with the requester's
  own filter (least recently used evicted beyond ``max_requesters``), reply bound to the request;
- relay (``on_state``, ``on_command``): states only from the robot's session, commands only from a policy's,
  ages from the senders' ``t_ns``, replays refused per sender; one filter fed by the robot's states;
- telemetry (``status``): counters, alarms, latency windows.

The hot path is compiled: with a filter whose decision is its compiled kernel (not a rigid-body arm, no
actuation delay, no predictive engine inside S) a relay state is read, checked (framing, sizes, finite
values, replay, age; the command's age), decided and answered in one call, and a request's decision and
reply in one (:mod:`filter.sidecar.steps`), both called through their compiled entry points
(no type dispatch); the relay's reply is published before the bookkeeping. Python around them only
routes. Each Python operation costs several times its warm cost between messages a millisecond apart
(cold caches), so fewer of them is what counts.

A malformed state or command is answered with the safe fallback and its reason; nothing unfiltered is ever
issued.
"""

from __future__ import annotations

import functools
import logging
import struct
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable

import numpy as np

from filter import Reason, SafetyFilter
from filter.decision import NOT_RUN, R_CODE, REASONS
from filter.osqp_api import SOLVED

from . import wire
from .config import ServiceConfig
from .keys import Keys
from .steps import (
    ACCEPTED,
    BAD_COMMAND,
    NO_REPLY,
    NOT_FRAMED,
    POLICY_LOST,
    REPLAY,
    RESET,
    STALE_COMMAND,
    UNDECIDED,
    read_state,
    warm_up,
)
from .wire import (
    FLAG_CERTIFIED,
    FLAG_RESET,
    SOLVE_TIME_AT,
    VERSION,
    ErrorCode,
    Kind,
    WireError,
    decode_message,
    encode_record,
    encode_reply,
    reply_stamp,
)

__all__ = ["LatencyWindow", "SidecarCore"]

log = logging.getLogger(__name__)

_FALLBACK_CODES = (ErrorCode.SIZE, ErrorCode.NON_FINITE_STATE, ErrorCode.NON_FINITE_COMMAND)
_SOLVE_TIME = struct.Struct("<d")


class LatencyWindow:
    """The most recent ``size`` durations in µs, summarised as percentiles."""

    def __init__(self, size: int = 4096):
        self._values = np.zeros(size)
        self._count = 0

    def add(self, us: float) -> None:
        self._values[self._count % self._values.size] = us
        self._count += 1

    def summary(self) -> dict:
        """``{"count", "p50", "p90", "p99", "max"}`` (µs) over the window; count is the total seen."""
        window = self._values[: min(self._count, self._values.size)]
        if window.size == 0:
            return {"count": 0}
        p50, p90, p99 = np.percentile(window, [50, 90, 99])
        return {"count": self._count, "p50": p50, "p90": p90, "p99": p99, "max": float(window.max())}


class _Requester:
    """One requester's filter memory (request/reply): its own filter, and the last seq accepted from it."""

    __slots__ = ("filter", "seq")

    def __init__(self, safety_filter: SafetyFilter):
        self.filter = safety_filter
        self.seq = -1


class SidecarCore:
    """What the sidecar decides, without Zenoh: thread-safe; ``clock`` returns monotonic ns (the clock the
    senders stamp ``t_ns`` with). ``safety_filter`` serves the relay (the robot's control loop);
    ``make_filter`` builds a fresh filter, for each requester and for every reset (default: the same
    config)."""

    def __init__(
        self,
        safety_filter: SafetyFilter,
        service: ServiceConfig,
        clock: Callable[[], int] = time.monotonic_ns,
        make_filter: Callable[[], SafetyFilter] | None = None,
    ):
        wire.warm_up()
        self.filter = safety_filter
        self.service = service
        self.keys = Keys(service.robot)
        self.n, self.m = safety_filter.design.n_plant, safety_filter.design.m
        self._make_filter = make_filter or functools.partial(SafetyFilter, safety_filter.config)
        self._deadline_ns = int(service.deadline * 1e9)
        self._clock = clock
        self._lock = threading.Lock()
        self._started_ns = clock()
        self._requesters: OrderedDict[int, _Requester] = OrderedDict()  # least recently used first
        self._command: np.ndarray | None = None
        self._command_ns = 0  # the command's t_ns (the sender's clock)
        self._command_bad = False
        self._command_seqs: OrderedDict[tuple[str | None, int], int] = OrderedDict()
        self._policy_tokens: set[str] = set()
        self._policy_seen = False
        self._command_code = self._command_reason()  # updated wherever what it depends on changes
        self._robot_tokens: list[str] = []  # session ids, in order of appearance: the first is the robot
        self._robot: str | None = None  # the first of them
        self._seq = np.zeros(2, np.uint64)  # the relay's last accepted state: [any accepted, its seq]
        self._last_state_ns: int | None = None
        self._alarms: dict[str, dict] = {}
        self._errors: Counter[str] = Counter()
        self._last_error: dict | None = None
        self._latency = {"filter": LatencyWindow(), "relay": LatencyWindow()}
        self.alarm_raised = threading.Event()  # set when a new alarm is raised: publish status now
        self._x = np.empty(self.n)  # the relay's state, read from its message by read_state
        self._u_goal = safety_filter.design.u_goal.copy()  # the kernel's command for an external reason
        self._statuses = tuple(wire.ascii_status(safety_filter.status(code)) for code in (NOT_RUN, SOLVED))
        self._replies = tuple(bytearray(wire.reply_size(self.m, s)) for s in self._statuses)  # written by
        # the compiled step, copied out under the lock
        self._relay_step, self._decide_reply = warm_up(safety_filter, self._statuses, self._replies)

    # -- inputs --------------------------------------------------------------------------------
    def on_request(self, payload: bytes) -> tuple[bool, bytes]:
        """Request/reply: ``(True, reply)`` or ``(False, JSON error)`` for ``payload``.

        A request with a bad state or command (non-finite, wrong size) gets the safe fallback as a reply
        (its ``error`` field set); one that cannot be framed, a replay (seq not above the requester's last)
        or a failure of the filter gets a JSON error. A request older than the deadline gets the LQR
        fallback (``stale_command``, ``error`` = STALE)."""
        now = self._clock()
        msg, error = decode_message(payload, Kind.REQUEST, self.n, self.m), 0
        if isinstance(msg, WireError):
            loose = wire.decode_unchecked(payload, Kind.REQUEST) if msg.code in _FALLBACK_CODES else None
            with self._lock:
                self._refused("filter", msg)
            if loose is None:
                return False, msg.to_json()
            msg, error = loose, int(msg.code)
        with self._lock:
            requester = self._requester(msg.sender, bool(msg.flags & FLAG_RESET))
            if msg.seq <= requester.seq:
                refusal = WireError(ErrorCode.REPLAY, f"seq {msg.seq} not above {requester.seq}", msg.seq)
                self._refused("filter", refusal)
                return False, refusal.to_json()
            requester.seq = msg.seq
            f = requester.filter
            if error:
                return True, encode_reply(msg.stamp, f.filter(msg.state, msg.command), error)
            if self._stale(msg.t_ns, now):
                self._refused(
                    "filter", WireError(ErrorCode.STALE, "request older than the deadline", msg.seq)
                )
                body = self._reply(f, payload, msg.state, None, Reason.STALE_COMMAND, int(ErrorCode.STALE))
            else:
                body = self._reply(f, payload, msg.state, msg.command, None)
            if body is None:
                return False, WireError(
                    ErrorCode.INTERNAL, "the filter failed; see the sidecar log", msg.seq
                ).to_json()
            return True, body

    def on_command(self, payload: bytes, source: str | None = None) -> None:
        """Relay: remember the latest command from a policy session (``source``: the sample's session id);
        a malformed one forces LQR until the next valid one. Commands from other sessions (when a policy
        token is required), replays and stale commands are refused and change nothing."""
        now = self._clock()
        msg = decode_message(payload, Kind.COMMAND, 0, self.m)
        with self._lock:
            if self.service.require_policy_token and source not in self._policy_tokens:
                self._refused("cmd/raw", WireError(ErrorCode.SOURCE, f"command from session {source}"))
                return
            if isinstance(msg, WireError):
                self._refused("cmd/raw", msg)
                self._command_bad = True
                self._command_code = self._command_reason()
                self._raise("bad_command", f"malformed command: {msg.message}")
                return
            key = (source, msg.sender)
            if msg.seq <= self._command_seqs.get(key, -1):
                self._refused("cmd/raw", WireError(ErrorCode.REPLAY, "command replayed", msg.seq))
                return
            _remember(self._command_seqs, key, msg.seq, 4 * self.service.max_requesters)
            if self._stale(msg.t_ns, now):
                self._refused(
                    "cmd/raw", WireError(ErrorCode.STALE, "command older than the deadline", msg.seq)
                )
                return
            self._command, self._command_ns, self._command_bad = msg.command, msg.t_ns, False
            self._command_code = self._command_reason()
            self._clear("bad_command")

    def on_state(
        self, payload: bytes, source: str | None = None, publish: Callable[[bytes], None] | None = None
    ) -> bytes | None:
        """Relay: the safe-command message for a state sample from the robot's session (``source``), or
        None: a state from another session, a replay or a stale state is dropped (counted in ``errors``);
        a malformed one raises an alarm. Flag :data:`~filter.sidecar.wire.FLAG_RESET` starts a new
        episode (a fresh relay filter) before deciding. Where the filter's decision is the compiled one,
        reading and checking the message, the command's age, the decision and the reply are one compiled
        call. ``publish`` (e.g. the ``…/cmd/safe`` publisher's ``put``), if given, is called with the
        reply as soon as it is written, under the lock (replies leave in the order of the decisions);
        the bookkeeping (the filter's flags, alarms) follows it."""
        now = self._clock()
        with self._lock:
            if source is None or source != self._robot:
                self._refused("state", WireError(ErrorCode.SOURCE, f"state from session {source}"))
                return None
            t0 = time.perf_counter_ns()
            f, x, command = self.filter, self._x, self._command
            kernel = f.kernel_arguments
            if kernel is None:
                problem = self._command_problem(now)
                why, k = read_state(payload, self.n, self._seq, now, self._deadline_ns, x), NO_REPLY
            else:
                u = self._u_goal if command is None else command
                try:
                    why, k, forced = self._relay_step(payload, self._seq, now, self._deadline_ns,
                                                      self._statuses, self._replies, *kernel, x, u,
                                                      self._command_code, self._command_ns)  # fmt: skip
                except Exception:
                    return self._failed()
                problem = None if forced < 0 else REASONS[forced]
            if why <= NOT_FRAMED:
                out = self._dropped(payload, why)
            else:
                if why == RESET:
                    f = self.filter = self._make_filter()
                if why == RESET or why == ACCEPTED:
                    out = self._reply(f, payload, x, command, problem, 0, publish)
                else:
                    out = self._completed(f, why, k, payload, x, command, problem, 0, t0, publish)
                self._last_state_ns = now
                if self._alarms:
                    self._clear("bad_state")
                    self._clear("no_state")
            if kernel is not None:
                self._command_alarm(problem)
            return out

    def on_robot_token(self, key: str, alive: bool) -> None:
        """Relay: a robot liveliness token (``…/alive/robot/<session id>``) appeared or disappeared. The
        session of the oldest live one is the robot; its sequence numbers start again with a new one."""
        session = key.rsplit("/", 1)[-1]
        with self._lock:
            robot = self._robot_tokens[:1]
            if alive and session not in self._robot_tokens:
                self._robot_tokens.append(session)
            elif not alive and session in self._robot_tokens:
                self._robot_tokens.remove(session)
            if self._robot_tokens[:1] != robot:
                self._robot = self._robot_tokens[0] if self._robot_tokens else None
                self._seq[0] = 0
                log.info("robot session: %s", self._robot)
            if len(self._robot_tokens) > 1:
                self._raise(
                    "second_robot",
                    f"robot tokens of {len(self._robot_tokens)} sessions; states "
                    f"are taken only from {self._robot_tokens[0]}",
                )
            else:
                self._clear("second_robot")

    def on_policy_token(self, key: str, alive: bool) -> None:
        """Relay: a policy liveliness token (``…/alive/policy/<session id>``) appeared (``alive``) or
        disappeared; commands are taken only from sessions holding one."""
        session = key.rsplit("/", 1)[-1]
        with self._lock:
            if alive:
                self._policy_tokens.add(session)
                self._policy_seen = True
                self._command_code = self._command_reason()
                self._clear("policy_lost")
                log.info("policy token %s: alive", key)
                return
            self._policy_tokens.discard(session)
            level = logging.WARNING if self._last_state_ns is not None else logging.INFO  # relay in use?
            if not self._policy_tokens:
                self._command = None  # a returning policy must send a fresh command
                self._command_code = self._command_reason()
                self._raise("policy_lost", f"policy token {key} disappeared", level)
            log.log(level, "policy token %s: gone (%d left)", key, len(self._policy_tokens))

    def tick(self) -> None:
        """Watchdog: raise ``no_state`` when the relay's state stream stopped for longer than the deadline."""
        now = self._clock()
        with self._lock:
            if self._last_state_ns is not None and now - self._last_state_ns > self._deadline_ns:
                self._raise("no_state", f"no state sample for more than {self.service.deadline * 1e3:.1f} ms")

    def record_latency(self, path: str, us: float) -> None:
        """Handler time (arrival to reply sent) of one ``path`` ("filter" or "relay") message, µs."""
        with self._lock:
            self._latency[path].add(us)

    # -- telemetry ----------------------------------------------------------------------------
    def status(self) -> dict:
        """The JSON telemetry published on ``…/status`` (ages in ms, latencies in µs)."""
        now = self._clock()
        with self._lock:

            def age_ms(t_ns: int | None) -> float | None:
                return None if t_ns is None else (now - t_ns) / 1e6

            return {
                "robot": self.service.robot,
                "wire_version": VERSION,
                "uptime_s": (now - self._started_ns) / 1e9,
                "receive": self.service.receive,
                "low_latency": self.service.low_latency,
                "counters": self._counters(),
                "requesters": len(self._requesters),
                "robot_session": self._robot,
                "errors": dict(self._errors),
                "last_error": self._last_error,
                "latency_us": {k: v.summary() for k, v in self._latency.items()},
                "alarms": {k: {**v, "age_s": (now - v["since_ns"]) / 1e9} for k, v in self._alarms.items()},
                "policy_alive": bool(self._policy_tokens),
                "command_age_ms": age_ms(self._command_ns if self._command is not None else None),
                "state_age_ms": age_ms(self._last_state_ns),
            }

    # -- internals (lock held) ----------------------------------------------------------------
    def _stale(self, t_ns: int, now: int) -> bool:
        """True if a message stamped ``t_ns`` is older than the deadline, or as far ahead of ``now``."""
        return abs(now - t_ns) > self._deadline_ns

    def _requester(self, sender: int, reset: bool) -> _Requester:
        """The memory of requester ``sender`` (a fresh one if new or ``reset``; the least recently used is
        evicted beyond ``max_requesters``)."""
        requester = self._requesters.pop(sender, None)
        if requester is None or reset:
            seq = -1 if requester is None else requester.seq
            requester = _Requester(self._make_filter())
            requester.seq = seq
        self._requesters[sender] = requester
        while len(self._requesters) > self.service.max_requesters:
            evicted, _ = self._requesters.popitem(last=False)
            log.info("requester %d evicted (more than %d)", evicted, self.service.max_requesters)
        return requester

    def _command_reason(self) -> int:
        """The reason code for which the relay cannot use its command (policy lost, a malformed command,
        none at all), or −1: the command is used while it is younger than the deadline."""
        if not self._policy_tokens and (self.service.require_policy_token or self._policy_seen):
            return POLICY_LOST
        if self._command_bad:
            return BAD_COMMAND
        return STALE_COMMAND if self._command is None else -1

    def _command_problem(self, now: int) -> Reason | None:
        """Why the relay cannot use its command at ``now`` (None: it can), its alarm updated."""
        code = self._command_code
        if code < 0 and self._stale(self._command_ns, now):
            code = STALE_COMMAND
        problem = None if code < 0 else REASONS[code]
        self._command_alarm(problem)
        return problem

    def _command_alarm(self, problem: Reason | None) -> None:
        """Raise ``stale_command`` for that ``problem``, clear it when there is none."""
        if problem is Reason.STALE_COMMAND:
            self._raise("stale_command", f"no command younger than {self.service.deadline * 1e3:.1f} ms")
        elif problem is None and self._alarms:
            self._clear("stale_command")

    def _reply(
        self,
        f: SafetyFilter,
        message: bytes,
        x: np.ndarray,
        command: np.ndarray | None,
        reason: Reason | None,
        error: int = 0,
        publish: Callable[[bytes], None] | None = None,
    ) -> bytes | None:
        """The reply to ``message`` (the request or state it answers, bound to it):
        ``f``'s decision for the state ``x`` and ``command``, or the LQR fallback for ``reason``; None if
        the filter itself failed (nothing is applied then). Where the compiled decision suffices
        (:attr:`SafetyFilter.kernel_arguments`), it and the reply are one compiled call. ``publish``: as
        in :meth:`on_state`."""
        t0 = time.perf_counter_ns()
        kernel = f.kernel_arguments
        if kernel is None:
            why, k = UNDECIDED, NO_REPLY
        else:
            forced, u = (-1, command) if reason is None else (reason.code, self._u_goal)
            try:
                why, k = self._decide_reply(
                    message, self._statuses, self._replies, error, *kernel, x, u, forced
                )
            except Exception:
                return self._failed()
        return self._completed(f, why, k, message, x, command, reason, error, t0, publish)

    def _completed(
        self,
        f: SafetyFilter,
        why: int,
        k: int,
        message: bytes,
        x: np.ndarray,
        command: np.ndarray | None,
        reason: Reason | None,
        error: int,
        t0: int,
        publish: Callable[[bytes], None] | None = None,
    ) -> bytes | None:
        """The reply after the compiled step: the reply buffer ``k`` the kernel wrote (≥ 0) with its
        solve time (µs since ``t0``, ns), published (``publish``, if given) before ``f`` completes the
        kernel's decision (which sets only its flags: the reply stands); else the decision completed
        (``why`` from the kernel) or made (:data:`UNDECIDED`) by ``f``, encoded and published."""
        try:
            if k >= 0:
                reply = self._replies[k]
                _SOLVE_TIME.pack_into(reply, SOLVE_TIME_AT, (time.perf_counter_ns() - t0) / 1e3)
                out = bytes(reply)
            else:
                if why == UNDECIDED:
                    f.decide(x, command, reason)
                else:
                    f.complete(why, x, command, reason)
                record = f.record
                status = f.status(int(record[R_CODE]))
                flags = FLAG_CERTIFIED if f.certified else 0
                solve_time_us = (time.perf_counter_ns() - t0) / 1e3
                out = encode_record(reply_stamp(message), record, status, solve_time_us, error, flags)
        except Exception:
            return self._failed()
        if publish is not None:
            publish(out)
        if k >= 0:
            try:
                f.complete(why, x, command, reason)
            except Exception:
                return self._failed()
        return out

    def _failed(self) -> None:
        """A bug in the filter must not stop the service: log it, raise ``internal``, apply nothing."""
        log.exception("the filter raised; no command issued")
        self._raise("internal", "the filter raised an exception; see the sidecar log")

    def _dropped(self, payload: bytes, why: int) -> None:
        """Count and report a relay state that :func:`read_state` refused (``why``)."""
        if why == NOT_FRAMED:
            error = decode_message(payload, Kind.STATE, self.n, 0)  # a WireError: what is wrong
            self._refused("state", error)
            self._raise("bad_state", f"malformed state: {error.message}")
            return None
        seq = wire.decode_unchecked(payload, Kind.STATE).seq  # well-formed: read_vectors accepted it
        replay = why == REPLAY
        message = "state replayed" if replay else "state older than the deadline"
        self._refused("state", WireError(ErrorCode.REPLAY if replay else ErrorCode.STALE, message, seq))
        return None

    def _counters(self) -> dict[str, dict[str, int]]:
        """Decisions per mode and reason, summed over the relay's filter and every requester's."""
        total: dict[str, Counter[str]] = {"mode": Counter(), "reason": Counter()}
        for f in (self.filter, *(r.filter for r in self._requesters.values())):
            for kind, counts in f.counters.items():
                total[kind].update(counts)
        return {k: dict(v) for k, v in total.items()}

    def _refused(self, channel: str, error: WireError) -> None:
        self._errors[f"{channel}/{error.code.name.lower()}"] += 1
        self._last_error = {"channel": channel, "code": int(error.code), "message": error.message}
        log.debug("refused %s message: %s", channel, error.message)

    def _raise(self, name: str, message: str, level: int = logging.WARNING) -> None:
        if name not in self._alarms:
            self._alarms[name] = {"message": message, "since_ns": self._clock()}
            log.log(level, "alarm %s: %s", name, message)
            self.alarm_raised.set()

    def _clear(self, name: str) -> None:
        if self._alarms.pop(name, None) is not None:
            log.info("alarm %s cleared", name)


def _remember(table: OrderedDict, key, value, limit: int) -> None:
    """``table[key] = value`` as the most recent entry, dropping the oldest beyond ``limit``."""
    table.pop(key, None)
    table[key] = value
    while len(table) > limit:
        table.popitem(last=False)
