"""The Zenoh sidecar (``safety-filter serve CONFIG``): the safety filter as a service, one robot per process.

Key expressions (:class:`filter.sidecar.keys.Keys`), all under ``safety/<robot>/``:

- ``filter`` — queryable, request/reply: a binary request in, a binary reply (or a JSON error reply) out;
- ``state`` / ``cmd/raw`` — relay inputs (binary state and command messages); ``cmd/safe`` — relay output,
  one binary reply per fresh state sample from the robot's session (the state stream is the control clock).
  The command used is the latest valid one from a policy session no older than ``deadline`` (by the
  sender's ``t_ns``, monotonic ns on this host; replays refused);
  otherwise the saturated LQR command (``stale_command``, ``bad_command``, or ``policy_lost`` when the
  policy's liveliness token is gone). Without fresh state nothing is published and ``no_state`` is raised;
- ``status`` — JSON telemetry at ``status_rate`` (and at once when an alarm is raised); also a queryable;
- ``design`` — queryable, the design as JSON;
- ``alive/sidecar`` — the sidecar's liveliness token; ``alive/policy/**`` — the policy's tokens (watched).

``receive: callback`` (default) handles every message in a direct Zenoh callback (``indirect=False``: no
thread hop). The low-latency options: ``receive: poll``, one loop that busy-polls ring channels (it burns
one core; run at most one busy-polling process per two cores), and ``low_latency: true``, Zenoh's
low-latency transport (:func:`filter.sidecar.session.loopback_config`; the clients read the same setting).
The hot path is compiled: a relay state is read, checked (framing, replay, age), decided and answered in
one compiled call, a request's decision and reply in another (:mod:`filter.sidecar.core`), wherever the
filter's decision is its compiled kernel (:attr:`filter.safety_filter.SafetyFilter.kernel_arguments`).
Malformed input never stops the service: request/reply answers with an error reply, the relay raises an
alarm, and neither ever applies an unfiltered command.
"""

from __future__ import annotations

import argparse
import functools
import gc
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh
from zenoh import handlers

from filter import FilterConfig, SafetyFilter

from .config import ServiceConfig, configure, service_config
from .core import SidecarCore
from .session import loopback_config, open_session, session_config

log = logging.getLogger(__name__)

_IDLE_SPIN_NS = 50_000_000  # poll loop: spin this long after the last message, then nap
_IDLE_NAP_S = 0.0002


# -- the Zenoh side -------------------------------------------------------------------------------


class Sidecar:
    """One robot's sidecar: a Zenoh session around a :class:`SidecarCore`; :meth:`run` serves."""

    def __init__(
        self,
        config: FilterConfig,
        service: ServiceConfig | None = None,
        safety_filter: SafetyFilter | None = None,
    ):
        self.config = config
        self.service = service_config(config) if service is None else service
        self.core = SidecarCore(safety_filter or SafetyFilter(config), self.service)
        self.keys = self.core.keys
        self._design_json = json.dumps(self.core.filter.design.to_dict()).encode()
        self._safe_pub: zenoh.Publisher | None = None
        self._state_source, self._command_source = _Source(), _Source()

    def run(self, stop: threading.Event) -> None:
        """Open the session, declare everything, serve until ``stop`` is set, then close cleanly."""
        poll = self.service.receive == "poll"

        def handler(fn: Callable) -> handlers.RingChannel | handlers.Callback:
            return handlers.RingChannel(64) if poll else handlers.Callback(fn, indirect=False)

        with open_session(
            session_config(self.service), allow_non_loopback=self.service.allow_non_loopback
        ) as s:
            k = self.keys
            self._safe_pub = s.declare_publisher(
                k.cmd_safe,
                express=True,
                priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            status_pub = s.declare_publisher(k.status)
            served = []  # (entity, handler): polled in poll mode
            for declare, key, fn in (
                (s.declare_queryable, k.filter, self._on_filter),
                (s.declare_subscriber, k.state, self._on_state),
                (s.declare_subscriber, k.cmd_raw, self._on_command),
                (s.declare_queryable, k.design, self._on_design),
                (s.declare_queryable, k.status, self._on_status_query),
                (
                    functools.partial(s.liveliness().declare_subscriber, history=True),
                    k.policy_tokens,
                    self._on_policy_token,
                ),
                (
                    functools.partial(s.liveliness().declare_subscriber, history=True),
                    k.robot_tokens,
                    self._on_robot_token,
                ),
            ):
                fn = _guarded(fn)
                served.append((declare(key, handler(fn)), fn))
            token = s.liveliness().declare_token(k.sidecar_token)  # held until the session closes
            gc.freeze()  # what start-up built is permanent: the collector no longer walks it while serving
            log.info(
                "sidecar for %s serving %s/** on %s (receive=%s, tls=%s)",
                self.service.robot,
                k.prefix,
                self.service.listen or self.service.connect,
                self.service.receive,
                self.service.tls is not None,
            )
            self._loop(stop, status_pub, served if poll else [])
            token.undeclare()
        log.info("sidecar for %s stopped", self.service.robot)

    def _loop(self, stop: threading.Event, status_pub: zenoh.Publisher, polled: list) -> None:
        """Watchdog and status publishing; with ``polled`` (poll mode) also the busy-polling receive loop."""
        core = self.core
        status_period_ns = int(1e9 / self.service.status_rate)
        tick_ns = int(max(min(self.service.deadline, 1.0 / self.service.status_rate), 0.001) * 1e9)
        next_status = next_tick = last_activity = time.monotonic_ns()
        while not stop.is_set():
            if polled:
                active = False
                for entity, fn in polled:
                    item = entity.try_recv()
                    while item is not None:
                        fn(item)
                        active = True
                        item = entity.try_recv()
                now = time.monotonic_ns()
                if active:
                    last_activity = now
                elif now - last_activity > _IDLE_SPIN_NS:
                    time.sleep(_IDLE_NAP_S)
                else:
                    os.sched_yield()
            else:
                core.alarm_raised.wait((next_tick - time.monotonic_ns()) / 1e9)
                now = time.monotonic_ns()
            if now >= next_tick:
                core.tick()
                next_tick = now + tick_ns
            if core.alarm_raised.is_set() or now >= next_status:
                core.alarm_raised.clear()
                status_pub.put(self._status_json())
                next_status = now + status_period_ns

    # Handlers: each runs on a Zenoh thread (callback mode) or in the poll loop. None of them raises.
    def _on_filter(self, query: zenoh.Query) -> None:
        t0 = time.perf_counter_ns()
        payload = query.payload
        ok, body = self.core.on_request(b"" if payload is None else payload.to_bytes())
        if ok:
            query.reply(self.keys.filter, body)
        else:
            query.reply_err(body)
        query.drop()
        self.core.record_latency("filter", (time.perf_counter_ns() - t0) / 1e3)

    def _on_state(self, sample: zenoh.Sample) -> None:
        t0 = time.perf_counter_ns()
        source = self._state_source(sample)
        if self.core.on_state(sample.payload.to_bytes(), source, self._safe_pub.put) is not None:
            self.core.record_latency("relay", (time.perf_counter_ns() - t0) / 1e3)

    def _on_command(self, sample: zenoh.Sample) -> None:
        self.core.on_command(sample.payload.to_bytes(), self._command_source(sample))

    def _on_policy_token(self, sample: zenoh.Sample) -> None:
        self.core.on_policy_token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _on_robot_token(self, sample: zenoh.Sample) -> None:
        self.core.on_robot_token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _on_design(self, query: zenoh.Query) -> None:
        query.reply(self.keys.design, self._design_json)
        query.drop()

    def _on_status_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status, self._status_json())
        query.drop()

    def _status_json(self) -> bytes:
        return json.dumps(self.core.status(), default=_json_default).encode()


class _Source:
    """The session id (ZID, hex) in a sample's source info, None without one; the last ZID seen and its
    text are remembered (one attribute: consistent across Zenoh's threads), because comparing a ZID costs
    about 3 µs less than formatting it between messages a millisecond apart, and one handler's samples
    mostly come from one session."""

    __slots__ = ("_last",)

    def __init__(self) -> None:
        self._last: tuple[zenoh.ZenohId | None, str | None] = (None, None)

    def __call__(self, sample: zenoh.Sample) -> str | None:
        info = sample.source_info
        if info is None:
            return None
        zid = info.source_id.zid
        last = self._last
        if zid == last[0]:
            return last[1]
        name = str(zid)
        self._last = (zid, name)
        return name


def _guarded(fn: Callable[[object], None]) -> Callable[[object], None]:
    """``fn`` with any exception logged instead of raised: one bad message never stops the service."""

    def run(item) -> None:
        try:
            fn(item)
        except Exception:
            log.exception("%s failed; the message is dropped", fn.__name__)

    return run


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON-serializable: {type(value).__name__}")


# -- command line -----------------------------------------------------------------------------------


def add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``safety-filter serve``."""
    parser.add_argument("config", type=Path, help="plant configuration (YAML)")
    parser.add_argument("--service", type=Path, help="YAML whose 'service:' block replaces the config's")
    parser.add_argument("--robot", help="robot name: key expressions safety/<robot>/… (one per fleet member)")
    parser.add_argument(
        "--zenoh-mode", choices=["peer", "client"], help="Zenoh session mode (client: through a fleet router)"
    )
    parser.add_argument(
        "--listen", action="append", help="listen endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)"
    )
    parser.add_argument(
        "--connect", action="append", help="connect endpoint (repeatable), e.g. a fleet router"
    )
    parser.add_argument("--receive", choices=["callback", "poll"], help="receive loop (poll: low latency)")
    parser.add_argument(
        "--low-latency",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="Zenoh's low-latency transport (default: service.low_latency, true; alike on the clients)",
    )
    parser.add_argument("--deadline", type=float, help="max command age, s")
    parser.add_argument("--log-level", default="INFO", help="Python logging level (default INFO)")


def run_until_signal(sidecar: Sidecar, log_level: str) -> int:
    """Serve ``sidecar`` in this (main) thread until SIGINT/SIGTERM; 0 on a clean stop."""
    logging.basicConfig(format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(log_level.upper())
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    sidecar.run(stop)
    return 0


def serve_main(args: argparse.Namespace) -> int:
    """``safety-filter serve``: run the sidecar until SIGINT/SIGTERM; 0 on a clean stop, 1 if it cannot
    start."""
    try:
        return run_until_signal(Sidecar(*configure(args)), args.log_level)
    except zenoh.ZError as e:  # e.g. client mode with no router up
        log.error("cannot start the sidecar: %s", e)
        return 1


def router_main(listen: list[str]) -> int:
    """A loopback Zenoh router for a fleet (no zenohd needed), serving until SIGINT/SIGTERM."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with open_session(loopback_config(listen, mode="router")):
        stop.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m filter.sidecar.service CONFIG [options]`` (the sidecar), or ``… --router ENDPOINT…``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--router"]:
        return router_main(argv[1:])
    parser = argparse.ArgumentParser(
        prog="python -m filter.sidecar.service", description="Run the safety-filter sidecar."
    )
    add_serve_arguments(parser)
    return serve_main(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
