"""Sidecar clients over Zenoh: the policy's :class:`SafetyFilterClient`, the robot's :class:`RobotLink`.

Both open their own loopback session that connects to the sidecar's endpoint (they listen nowhere) and
must be closed (``with``), or the interpreter hangs at exit.
"""

from __future__ import annotations

import functools
import itertools
import json
import logging
import os
import queue
import random
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import zenoh
from zenoh import handlers

from filter import Decision, FilterConfig, load_config

from .acl import driver_access_control
from .config import ServiceConfig, TlsFiles, service_config
from .keys import Keys
from .session import loopback_config, open_session
from .wire import (
    FLAG_RESET,
    ErrorCode,
    Reply,
    WireError,
    decode_reply,
    digest,
    encode_command,
    encode_request,
    encode_state,
)

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_TIMEOUT = 0.1  # s


class SidecarUnavailable(ConnectionError):
    """No sidecar answered (none reachable, or no reply within the timeout)."""


class RequestRefused(RuntimeError):
    """The sidecar refused a request; ``error`` is its :class:`~filter.sidecar.wire.WireError`."""

    def __init__(self, error: WireError):
        super().__init__(
            f"sidecar refused the request: {error.code.name.lower()} ({error.code}): {error.message}"
        )
        self.error = error


def wait_until(condition: Callable[[], bool], timeout: float, unavailable: Callable[[], str]) -> None:
    """Poll ``condition`` every 50 ms until it holds; SidecarUnavailable with the message ``unavailable()``
    once ``timeout`` s have passed without it."""
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() >= end:
            raise SidecarUnavailable(unavailable())
        time.sleep(0.05)


class _Link:
    """A Zenoh session connected to one robot's sidecar (it listens nowhere); close it, or use ``with``.

    Parameters
    ----------
    config_or_robot : FilterConfig, str or Path
        The plant config (its ``service:`` block gives the robot key, mode, endpoints and transport), a
        YAML path, or a bare robot name (then the sizes come from the sidecar's ``…/design`` and the
        endpoint defaults to :data:`DEFAULT_ENDPOINT`).
    endpoint : str, optional
        ``tcp/127.0.0.1:PORT`` or ``tls/127.0.0.1:PORT``; overrides the config's first listen endpoint.
    tls : TlsFiles, optional
        This side's own mTLS identity; required for a ``tls/`` endpoint.
    timeout : float
        Bound on each reply, s.
    access_control : callable, optional
        Maps the robot name to this session's own Zenoh ACL (a robot driver's, see
        :func:`filter.sidecar.acl.driver_access_control`).

    Raises
    ------
    SidecarUnavailable
        When the session cannot connect (client mode with no router up).
    ValueError
        For a ``tls/`` endpoint without ``tls``.
    """

    def __init__(
        self,
        config_or_robot: FilterConfig | str | Path,
        endpoint: str | None = None,
        *,
        tls: TlsFiles | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        access_control: Callable[[str], dict] | None = None,
    ):
        service, self._sizes = _resolve(config_or_robot)
        self.endpoint = endpoint or (service.listen or service.connect or [DEFAULT_ENDPOINT])[0]
        if self.endpoint.startswith("tls/") and tls is None:
            raise ValueError(
                f"{self.endpoint} is a TLS endpoint: pass tls=TlsFiles(ca, cert, key) (this client's)"
            )
        self.keys = Keys(service.robot)
        self.timeout = timeout
        self._seq = itertools.count(random.getrandbits(48))  # distinct from other links on the same key
        self.sender = random.getrandbits(64)
        """This link's requester id (the ``sender`` of its messages): the sidecar keeps its filter memory."""
        self._flags = 0  # FLAG_RESET once reset() was called, until the next message carries it
        config = loopback_config(
            (),
            [self.endpoint],
            service.mode,  # "client" when the sidecar is reached through a fleet router
            tls=tls,
            access_control=None if access_control is None else access_control(service.robot),
            lease_ms=int(service.lease * 1000),
            low_latency=service.low_latency,
            allow_non_loopback=service.allow_non_loopback,
        )
        try:
            self.session = open_session(config, allow_non_loopback=service.allow_non_loopback)
        except zenoh.ZError as e:  # client mode: the router is not up
            raise SidecarUnavailable(self._unreachable(f"(cannot connect: {e})")) from None
        try:
            self._declare(self.session)
        except BaseException:
            self.session.close()  # an open session left behind hangs the interpreter at exit
            raise

    def _declare(self, session: zenoh.Session) -> None:
        """Declare the subclass's publishers, subscribers, queriers and tokens on ``session``."""

    # sizes --------------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return self._load_sizes()[0]

    @property
    def m(self) -> int:
        return self._load_sizes()[1]

    def _load_sizes(self) -> tuple[int, int]:
        if self._sizes is None:
            d = self.design()
            self._sizes = (len(d["states"]), len(d["inputs"]))
        return self._sizes

    # control plane ---------------------------------------------------------------------------
    def wait(self, timeout: float = 10.0, gone: Callable[[], str | None] | None = None) -> None:
        """Block until the sidecar's liveliness token is visible; SidecarUnavailable after ``timeout`` s, or
        at once with the message ``gone()`` returns once it returns one (e.g. the sidecar's process ended)."""

        def visible() -> bool:
            reason = gone() if gone is not None else None
            if reason is not None:
                raise SidecarUnavailable(reason)
            replies = self.session.liveliness().get(self.keys.sidecar_token, timeout=min(1.0, timeout))
            return any(r.ok is not None for r in replies)

        wait_until(visible, timeout, lambda: self._unreachable(f"within {timeout:g} s"))

    def design(self) -> dict:
        """The filter design as JSON (``Design.to_dict()``)."""
        return json.loads(self._get(self.keys.design))

    def status(self) -> dict:
        """The sidecar's telemetry now (the same JSON as on ``…/status``)."""
        return json.loads(self._get(self.keys.status))

    def _get(self, key: str) -> bytes:
        replies = self.session.get(key, timeout=self.timeout, consolidation=zenoh.ConsolidationMode.NONE)
        return _first_ok(replies, self._unreachable)

    def _unreachable(self, detail: str) -> str:
        return (
            f"no sidecar for robot {self.keys.robot!r} answered {detail} via {self.endpoint} "
            "(is `safety-filter serve` running with this robot and endpoint, and is this identity allowed?)"
        )

    def _stamp(self) -> tuple[int, int]:
        return next(self._seq), time.monotonic_ns()

    def reset(self) -> None:
        """Start a new episode: the next request (client) or state (robot link) carries
        :data:`~filter.sidecar.wire.FLAG_RESET`, and the sidecar decides it with a fresh filter
        (hysteresis, previous command, solver warm start and counters as a new in-process
        :class:`~filter.SafetyFilter`)."""
        self._flags |= FLAG_RESET

    def _take_flags(self) -> int:
        flags, self._flags = self._flags, 0
        return flags

    def _source(self, publisher: zenoh.Publisher, seq: int) -> zenoh.SourceInfo:
        """The source info put with every state and command: the sidecar takes states only from the
        robot's session and commands only from a policy's (plain profile: self-declared, see README)."""
        return zenoh.SourceInfo(publisher.id, seq & 0xFFFFFFFF)  # source_sn is a u32

    # lifetime ------------------------------------------------------------------------------------
    def close(self) -> None:
        if not self.session.is_closed():
            self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


class SafetyFilterClient(_Link):
    """The policy's side. Request/reply: :meth:`filter`. Relay: :meth:`send_command` (the robot sends the
    state); while the client is open it holds the policy liveliness token the relay watches."""

    def _declare(self, s: zenoh.Session) -> None:
        self._querier = s.declare_querier(
            self.keys.filter,
            timeout=self.timeout,
            consolidation=zenoh.ConsolidationMode.NONE,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._cmd_pub = s.declare_publisher(
            self.keys.cmd_raw, express=True, priority=zenoh.Priority.REAL_TIME
        )
        self._token = s.liveliness().declare_token(self.keys.policy_token(str(s.zid())))

    def filter(self, state, command) -> Decision:
        """The applied command for ``state`` and the policy's ``command`` (absolute units), decided remotely.

        A bad state or command (NaN, wrong size) is answered with the safe fallback (``bad_state``: u*;
        ``bad_command``: LQR), returned like any decision. Raises SidecarUnavailable (no sidecar, or no
        reply within the timeout) or RequestRefused (an error reply, or a reply that does not answer this
        request: seq, sender or digest differ). Never returns an unchecked command."""
        return self.request(state, command).decision

    def request(self, state, command) -> Reply:
        """Like :meth:`filter`, with the echoed sequence number, timestamp, digest and error code."""
        seq, t_ns = self._stamp()
        payload = encode_request(seq, t_ns, state, command, sender=self.sender, flags=self._flags)
        if not self._querier.matching_status.matching:
            raise SidecarUnavailable(self._unreachable("(no queryable on " + self.keys.filter + ")"))
        replies = self._querier.get(payload=payload)
        self._flags = 0  # sent: a reset applies to this request whatever its reply
        reply = decode_reply(_first_ok(replies, self._unreachable), self.m)
        if isinstance(reply, WireError):
            raise RequestRefused(reply)
        expected = int.from_bytes(digest(payload), "little")
        if (reply.seq, reply.sender, reply.digest) != (seq, self.sender, expected):
            raise RequestRefused(
                WireError(ErrorCode.BINDING, f"reply for seq {reply.seq} does not answer seq {seq}", seq)
            )
        return reply

    def send_command(self, command) -> int:
        """Relay: publish the policy's command on ``…/cmd/raw``; returns its sequence number."""
        seq, t_ns = self._stamp()
        self._cmd_pub.put(
            encode_command(seq, t_ns, command, sender=self.sender),
            source_info=self._source(self._cmd_pub, seq),
        )
        return seq


class RobotLink(_Link):
    """The robot's side of the relay: publish state on ``…/state``, receive safe commands on ``…/cmd/safe``.

    ``busy_poll=True`` is the low-latency receive: :meth:`recv` spins on the channel (yielding the CPU and
    the GIL each turn) instead of sleeping on a queue; it burns a core while waiting, so do not combine it
    with a busy-polling sidecar on a two-core machine.
    With ``tls`` and ``sidecar_identities`` (certificate common names) the link enforces, in its own Zenoh
    config, that only those identities may put on ``…/cmd/safe``
    (:func:`filter.sidecar.acl.driver_access_control`): what a deployment's robot driver must do too."""

    def __init__(
        self,
        config_or_robot,
        endpoint=None,
        *,
        tls=None,
        timeout=DEFAULT_TIMEOUT,
        sidecar_identities=None,
        busy_poll: bool = False,
    ):
        acl = None
        if sidecar_identities is not None:
            if tls is None:
                raise ValueError("sidecar_identities are certificate common names: they need tls")
            acl = functools.partial(driver_access_control, sidecar_identities=list(sidecar_identities))
        self._busy_poll = busy_poll
        super().__init__(config_or_robot, endpoint, tls=tls, timeout=timeout, access_control=acl)

    def _declare(self, s: zenoh.Session) -> None:
        self._state_pub = s.declare_publisher(
            self.keys.state, express=True, priority=zenoh.Priority.REAL_TIME
        )
        self._safe = queue.SimpleQueue()
        handler = (
            handlers.RingChannel(16)
            if self._busy_poll
            else handlers.Callback(lambda sample: self._safe.put(sample.payload.to_bytes()), indirect=False)
        )
        self._safe_sub = s.declare_subscriber(self.keys.cmd_safe, handler)
        self._sent: OrderedDict[int, int] = OrderedDict()  # seq -> digest of the state sent, the last 64
        self.rejected = 0
        """Messages on ``…/cmd/safe`` skipped because they answer no state of this link, or are malformed."""
        self._token = s.liveliness().declare_token(self.keys.robot_token(str(s.zid())))

    @property
    def matching(self) -> bool:
        """True once the sidecar's state subscriber is known to this session."""
        return self._state_pub.matching_status.matching

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Block until the relay serves this link: the sidecar's state subscriber is matched and the
        sidecar takes this session as the robot's (its status' ``robot_session``; states sent before that
        are refused, not answered); SidecarUnavailable after ``timeout`` s."""
        me = str(self.session.zid())
        wait_until(
            lambda: self.matching and self._robot_session() == me,
            timeout,
            lambda: self._unreachable(f"to robot session {me} within {timeout:g} s"),
        )

    def _robot_session(self) -> str | None:
        try:
            return self.status()["robot_session"]
        except SidecarUnavailable:
            return None

    def send_state(self, state) -> int:
        """Publish a state sample; returns its sequence number (echoed in the safe command)."""
        seq, t_ns = self._stamp()
        payload = encode_state(seq, t_ns, state, sender=self.sender, flags=self._take_flags())
        self._sent[seq] = int.from_bytes(digest(payload), "little")
        while len(self._sent) > 64:
            self._sent.popitem(last=False)
        self._state_pub.put(payload, source_info=self._source(self._state_pub, seq))
        return seq

    def recv(self, seq: int | None = None, timeout: float | None = None) -> Reply | None:
        """The safe command for ``seq`` (for any state of this link if None), or None after ``timeout`` s.

        Only a reply bound to a state this link sent (same seq, sender and digest of the state message) is
        returned; anything else on ``…/cmd/safe`` (another link's, forged, malformed) is skipped and counted
        in :attr:`rejected`, and is never returned as a command."""
        end = time.monotonic() + (self.timeout if timeout is None else timeout)
        while (body := self._next(end)) is not None:
            reply = decode_reply(body, self.m)
            if (
                isinstance(reply, Reply)
                and reply.sender == self.sender
                and self._sent.get(reply.seq) == reply.digest
            ):
                if seq is None or reply.seq == seq:
                    return reply
                continue  # a late reply to an earlier state of this link
            self.rejected += 1
            log.debug("skipped a message on %s that answers no state of this link", self.keys.cmd_safe)
        return None

    def _next(self, end: float) -> bytes | None:
        if not self._busy_poll:
            try:
                return self._safe.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                return None
        while (sample := self._safe_sub.try_recv()) is None:
            if time.monotonic() >= end:
                return None
            os.sched_yield()  # lets this process's other threads take the GIL
        return sample.payload.to_bytes()


def _resolve(config_or_robot: FilterConfig | str | Path) -> tuple[ServiceConfig, tuple[int, int] | None]:
    if isinstance(config_or_robot, FilterConfig):
        cfg = config_or_robot
    elif isinstance(config_or_robot, Path) or str(config_or_robot).endswith((".yaml", ".yml")):
        cfg = load_config(config_or_robot)
    else:
        return ServiceConfig(robot=str(config_or_robot), listen=[DEFAULT_ENDPOINT]), None
    return service_config(cfg), (len(cfg.states), len(cfg.inputs))


def _first_ok(replies, unreachable) -> bytes:
    """The payload of the first reply; SidecarUnavailable on none or a timeout, RequestRefused on an error."""
    for reply in replies:
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        body = reply.err.payload.to_bytes()
        if body == b"Timeout":
            raise SidecarUnavailable(unreachable("before the timeout"))
        raise RequestRefused(WireError.from_json(body))
    raise SidecarUnavailable(unreachable("(no reply)"))


__all__ = ["RequestRefused", "RobotLink", "SafetyFilterClient", "SidecarUnavailable", "wait_until"]
