"""``safety-filter ping``: round-trip latency against a running sidecar and a bare Zenoh echo, in one run.

The echo (:class:`EchoSidecar`, started here as a subprocess on a free loopback port) has the sidecar's
Zenoh entities, session config and receive loop (its ``receive``; the transport, ``low_latency``, is this
client's) but does no work: it answers with a fixed reply carrying the request's sequence number and
timestamp. Both targets are
measured by the same client code, paced at ``--rate`` Hz, in interleaved blocks so that background load
hits both alike; the difference is what the filter (decode, decide, encode) adds. The inputs are
:func:`sample_inputs` (mostly pass, some projections and fallbacks), the same sequence for both.

- ``--mode request``: ``SafetyFilterClient.filter`` round trips (query ``…/filter``);
- ``--mode relay``: the policy's command on ``…/cmd/raw`` (untimed), ``--command-lead`` before a state on
  ``…/state`` and the wait for its ``…/cmd/safe``, timed (the robot's view: state out to safe command in).
  By default the command leads by half a period, as from a policy running asynchronously with the
  robot; with ``--command-lead 0`` it goes out back to back with the state and its handling (same
  Zenoh reader thread) delays the state's: the worst case of a policy that happens to publish just
  before the robot's state.

A lost reply (none within the timeout) counts as a deadline miss.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import zenoh

from filter import Design, FilterConfig

from .client import RobotLink, SafetyFilterClient, SidecarUnavailable, wait_until
from .config import ServiceConfig, configure, identity, with_service
from .process import free_port, spawn, stop_process
from .service import Sidecar, add_serve_arguments, run_until_signal
from .wire import encode_reply, reply_stamp

log = logging.getLogger(__name__)

ECHO_SUFFIX = "-echo"
_WARMUP = 200


class EchoSidecar(Sidecar):
    """The sidecar without the filter: same session, entities and loop; replies are a fixed template."""

    def __init__(self, config: FilterConfig, service: ServiceConfig | None = None):
        super().__init__(config, service)
        d = self.core.filter.design
        self._template = encode_reply(bytes(32), self.core.filter.filter(d.x_goal, d.u_goal))

    def _echo(self, request: bytes) -> bytes:
        """The template bound to the request (its seq, t_ns, sender and digest: reply bytes 16:48)."""
        return self._template[:16] + reply_stamp(request) + self._template[48:]

    def _on_filter(self, query: zenoh.Query) -> None:
        query.reply(self.keys.filter, self._echo(query.payload.to_bytes()))
        query.drop()

    def _on_state(self, sample: zenoh.Sample) -> None:
        self._safe_pub.put(self._echo(sample.payload.to_bytes()))

    def _on_command(self, sample: zenoh.Sample) -> None:
        pass


def stats(rtt_us: np.ndarray, deadline_us: float) -> dict:
    """Percentiles (µs) of the received round trips; ``misses`` = lost + over the deadline."""
    got = rtt_us[np.isfinite(rtt_us)]
    out = {"count": int(rtt_us.size), "lost": int(rtt_us.size - got.size)}
    if got.size:
        p50, p90, p99, p999 = np.percentile(got, [50, 90, 99, 99.9])
        out.update(p50=p50, p90=p90, p99=p99, p999=p999, max=float(got.max()))
    misses = out["lost"] + int((got > deadline_us).sum())
    out.update(misses=misses, miss_pct=100.0 * misses / max(1, rtt_us.size))
    return out


def paced(round_trip: Callable[[], float], rate: float, seconds: float) -> np.ndarray:
    """Call ``round_trip`` (its duration in µs, NaN: lost) at ``rate`` Hz for ``seconds``; the durations."""
    period = 1.0 / rate
    count = max(1, int(rate * seconds))
    out = np.full(count, np.nan)
    next_t = time.perf_counter()
    for i in range(count):
        out[i] = round_trip()
        next_t += period
        delay = next_t - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        else:
            next_t = time.perf_counter()  # overran: restart the schedule instead of bursting
    return out


def sample_inputs(d: Design, seed: int = 0, wild_every: int = 50) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Endless (state, command) pairs: states inside the safe set, commands near the LQR law (N(0, 2²) in
    input units), and every ``wild_every``-th command 20 units off (a deviation fallback)."""
    rng = np.random.default_rng(seed)
    for i in itertools.count(1):
        z = rng.normal(size=d.n)
        x = d.x_goal + z / np.sqrt(z @ d.P @ z) * np.sqrt(d.level.c) * rng.uniform(0.5, 0.98)
        yield x, d.lqr(x) + rng.normal(0, 2.0, d.m) + (20.0 if i % wild_every == 0 else 0.0)


class Target:
    """One measured endpoint: a policy client (and a robot link in relay mode) and its round trip."""

    def __init__(
        self,
        cfg: FilterConfig,
        endpoint: str,
        mode: str,
        timeout: float,
        tls=None,
        robot_tls=None,
        busy_poll: bool = False,
        command_lead: float = 0.0,
    ):
        self.client = SafetyFilterClient(cfg, endpoint, tls=tls, timeout=timeout)
        self.link = None
        if mode == "relay":
            try:
                self.link = RobotLink(cfg, endpoint, tls=robot_tls, timeout=timeout, busy_poll=busy_poll)
            except BaseException:
                self.client.close()  # an open session left behind hangs the interpreter at exit
                raise
        self.mode, self.timeout, self.command_lead = mode, timeout, command_lead
        self.inputs = sample_inputs(Design.from_config(cfg))

    def wait(self, timeout: float) -> None:
        """Until the target answers: its token (request), and for the relay the robot link served and the
        policy's token seen (README: when the relay is ready)."""
        self.client.wait(timeout)
        if self.link is None:
            return
        self.link.wait_ready(timeout)
        wait_until(
            lambda: self.client.status()["policy_alive"],
            timeout,
            lambda: f"the sidecar at {self.client.endpoint} never saw the policy token",
        )

    def round_trip(self) -> float:
        """One round trip, µs (NaN: no answer): the client's ``filter`` call (request), or from the state
        put to its safe command (relay: the robot's view; the policy's command is put ``command_lead``
        seconds before, untimed, as another process would: 0 puts it back to back with the state, so that
        its handling delays the state's)."""
        state, command = next(self.inputs)
        try:
            if self.link is None:
                t0 = time.perf_counter_ns()
                self.client.filter(state, command)
            else:
                self.client.send_command(command)
                if self.command_lead > 0:
                    time.sleep(self.command_lead)
                t0 = time.perf_counter_ns()
                if self.link.recv(self.link.send_state(state), self.timeout) is None:
                    return math.nan
            return (time.perf_counter_ns() - t0) / 1e3
        except SidecarUnavailable:
            return math.nan

    def close(self) -> None:
        for c in (self.link, self.client):
            if c is not None:
                c.close()


def measure(args: argparse.Namespace) -> dict:
    """Interleaved sidecar/echo measurement; returns the summary (also printed by :func:`ping_main`)."""
    cfg, service = configure(args)
    cfg = with_service(cfg, service)
    endpoint = args.endpoint or (service.listen or service.connect)[0]
    tls = robot_tls = None
    if endpoint.startswith("tls/"):
        cert_dir = args.tls_dir or Path(service.tls.ca).parent
        tls, robot_tls = identity(cert_dir, args.identity), identity(cert_dir, args.robot_identity)
    timeout = max(args.timeout, 2 * args.miss_deadline)
    lead = 0.5 / args.rate if args.command_lead is None else args.command_lead
    targets = {
        "sidecar": Target(cfg, endpoint, args.mode, timeout, tls, robot_tls, args.robot_busy_poll, lead)
    }
    echo_proc = None
    try:
        targets["sidecar"].wait(args.wait)
        remote = targets["sidecar"].client.status()
        receive, low_latency = remote["receive"], remote["low_latency"]
        if low_latency != service.low_latency:
            log.warning(
                "the sidecar's low_latency is %s, this client's %s: pass the same setting (--low-latency)",
                low_latency,
                service.low_latency,
            )
        echo_ep = f"tcp/127.0.0.1:{free_port()}"
        echo_service = ServiceConfig(
            robot=service.robot + ECHO_SUFFIX,
            listen=[echo_ep],
            receive=receive,
            lease=service.lease,
            low_latency=service.low_latency,
        )
        echo_cfg = with_service(cfg, echo_service)
        echo_args = ["--listen", echo_ep, "--receive", receive, "--log-level", "ERROR"]
        echo_args += ["--low-latency" if service.low_latency else "--no-low-latency"]
        echo_proc = spawn("--echo", args.config, *echo_args, module="filter.sidecar.ping")
        targets["echo"] = Target(
            echo_cfg, echo_ep, args.mode, timeout, busy_poll=args.robot_busy_poll, command_lead=lead
        )
        targets["echo"].wait(args.wait)
        for t in targets.values():
            for _ in range(_WARMUP):
                t.round_trip()
        blocks = max(1, round(args.seconds / args.block))
        rtts: dict[str, list[np.ndarray]] = {name: [] for name in targets}
        for _ in range(blocks):
            for name, t in targets.items():
                rtts[name].append(paced(t.round_trip, args.rate, args.seconds / blocks))
        deadline_us = args.miss_deadline * 1e6
        result = {name: stats(np.concatenate(v), deadline_us) for name, v in rtts.items()}
        result["sidecar_handler_us"] = targets["sidecar"].client.status()["latency_us"]
    finally:
        for t in targets.values():
            t.close()
        if echo_proc is not None:
            stop_process(echo_proc)
    result["settings"] = {
        "robot": service.robot,
        "mode": args.mode,
        "receive": receive,
        "low_latency": service.low_latency,
        "robot_busy_poll": args.robot_busy_poll,
        "command_lead_ms": lead * 1e3 if args.mode == "relay" else None,
        "rate_hz": args.rate,
        "seconds_per_target": args.seconds,
        "deadline_ms": args.miss_deadline * 1e3,
        "endpoint": endpoint,
    }
    return result


def format_result(result: dict) -> str:
    """The human-readable table of :func:`measure`'s result."""
    s = result["settings"]
    lines = [
        f"safety-filter ping: robot {s['robot']}, {s['mode']}, receive={s['receive']}"
        f"{' + robot busy-poll' if s['robot_busy_poll'] else ''}"
        f"{', low-latency transport' if s['low_latency'] else ''}, {s['rate_hz']:g} Hz, "
        + (f"command lead {s['command_lead_ms']:g} ms, " if s["command_lead_ms"] is not None else "")
        + f"{s['seconds_per_target']:g} s per target, deadline {s['deadline_ms']:g} ms",
        f"{'target':<8} {'count':>7} {'lost':>5} "
        + " ".join(f"{k:>8}" for k in ("p50", "p90", "p99", "p99.9", "max"))
        + "  misses (µs)",
    ]
    for name in ("sidecar", "echo"):
        r = result[name]
        cols = " ".join(f"{r.get(k, float('nan')):8.0f}" for k in ("p50", "p90", "p99", "p999", "max"))
        lines.append(
            f"{name:<8} {r['count']:>7} {r['lost']:>5} {cols}  {r['misses']} ({r['miss_pct']:.2f} %)"
        )
    a, b = result["sidecar"], result["echo"]
    if "p50" in a and "p50" in b:
        lines.append(
            f"overhead of the filter (sidecar - echo), µs: p50 {a['p50'] - b['p50']:+.0f}, "
            f"p99 {a['p99'] - b['p99']:+.0f}; sidecar/echo p50 ratio {a['p50'] / b['p50']:.2f}"
        )
    return "\n".join(lines)


def add_ping_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``safety-filter ping``."""
    parser.add_argument("config", type=Path, help="plant configuration (YAML) of the running sidecar")
    parser.add_argument("--service", type=Path, help="YAML whose 'service:' block replaces the config's")
    parser.add_argument("--endpoint", help="the sidecar's endpoint (default: its first listen endpoint)")
    parser.add_argument("--mode", choices=["request", "relay"], default="request")
    parser.add_argument(
        "--low-latency",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="Zenoh's low-latency transport, as the sidecar's (default: service.low_latency, true)",
    )
    parser.add_argument("--rate", type=float, default=1000.0, help="requests per second, Hz (default 1000)")
    parser.add_argument(
        "--seconds", type=float, default=10.0, help="measured seconds per target (default 10)"
    )
    parser.add_argument("--block", type=float, default=2.0, help="interleaving block length, s (default 2)")
    parser.add_argument(
        "--deadline",
        dest="miss_deadline",
        type=float,
        default=0.002,
        help="deadline for misses, s (default 0.002)",
    )
    parser.add_argument("--timeout", type=float, default=0.1, help="reply timeout, s (default 0.1)")
    parser.add_argument("--wait", type=float, default=10.0, help="how long to wait for the sidecar, s")
    parser.add_argument(
        "--tls-dir", type=Path, help="certificate directory (default: that of the service's CA)"
    )
    parser.add_argument(
        "--identity", default="policy", help="policy certificate name for tls/ (default policy)"
    )
    parser.add_argument("--robot-identity", default="robot", help="robot certificate name (relay over tls/)")
    parser.add_argument(
        "--robot-busy-poll", action="store_true", help="relay: the robot side spins on its receive channel"
    )
    parser.add_argument(
        "--command-lead",
        type=float,
        help="relay: the policy's command goes out this long before the state, s (default: half the"
        " period, as an asynchronous policy; 0: back to back, its handling then delays the state's)",
    )
    parser.add_argument("--json", type=Path, help="also write the result as JSON here")


def ping_main(args: argparse.Namespace) -> int:
    """``safety-filter ping``: print the latency table; 1 if the sidecar cannot be reached."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        result = measure(args)
    except SidecarUnavailable as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(format_result(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2, default=float))
    return 0


def echo_main(args: argparse.Namespace) -> int:
    """The echo process (``python -m filter.sidecar.ping --echo CONFIG --listen EP --receive MODE``)."""
    cfg, service = configure(args)
    service = service.model_copy(update={"robot": service.robot + ECHO_SUFFIX})
    return run_until_signal(EchoSidecar(cfg, service), args.log_level)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--echo"]:
        parser = argparse.ArgumentParser(prog="python -m filter.sidecar.ping --echo")
        add_serve_arguments(parser)
        return echo_main(parser.parse_args(argv[1:]))
    parser = argparse.ArgumentParser(
        prog="python -m filter.sidecar.ping", description=__doc__.splitlines()[0]
    )
    add_ping_arguments(parser)
    return ping_main(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
