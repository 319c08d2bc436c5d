"""Soak test of the sidecar: a subprocess served at 1 kHz for 10 minutes, RSS at start and end.

    python -m filter.sidecar.soak configs/cartpole.yaml [--seconds 600] [--rate 1000] [--mode relay|request]
                           [--receive callback|poll] [--low-latency] [--robot-busy-poll]
                           [--report 60] [--json PATH]

Prints one line per report interval (sidecar RSS, round-trip percentiles, misses of a 2 ms deadline) and
a summary with the RSS growth. Bounded in time; the sidecar is stopped by its PID at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from filter import load_config

from .config import service_config, with_service
from .ping import Target, paced, stats
from .process import free_port, spawn, stop_process

DEADLINE_US = 2000.0


def rss_kib(pid: int) -> int:
    """Resident set size of process ``pid``, KiB (``VmRSS`` in /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for pid {pid}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", type=Path)
    parser.add_argument("--seconds", type=float, default=600.0, help="soak duration, s (default 600)")
    parser.add_argument("--rate", type=float, default=1000.0, help="Hz (default 1000)")
    parser.add_argument("--mode", choices=["relay", "request"], default="relay")
    parser.add_argument("--receive", choices=["callback", "poll"], default="callback")
    parser.add_argument(
        "--low-latency",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="Zenoh's low-latency transport, both sides (default: on)",
    )
    parser.add_argument(
        "--robot-busy-poll", action="store_true", help="relay: the robot spins on its channel"
    )
    parser.add_argument("--report", type=float, default=60.0, help="report interval, s (default 60)")
    parser.add_argument("--json", type=Path, help="write the summary here")
    args = parser.parse_args(argv)

    cfg = load_config(args.config)
    cfg = with_service(cfg, service_config(cfg).model_copy(update={"low_latency": args.low_latency}))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    serve_args = ["--listen", endpoint, "--receive", args.receive, "--log-level", "ERROR"]
    proc = spawn(args.config, *serve_args, "--low-latency" if args.low_latency else "--no-low-latency")
    target = None
    try:
        target = Target(cfg, endpoint, args.mode, timeout=0.1, busy_poll=args.robot_busy_poll)
        target.wait(30)
        paced(target.round_trip, args.rate, 2.0)  # warm-up
        rss = [(0.0, rss_kib(proc.pid))]
        print(
            f"soak: {args.mode}, receive={args.receive}, low_latency={args.low_latency}, "
            f"robot_busy_poll={args.robot_busy_poll}, {args.rate:g} Hz, {args.seconds:g} s; "
            f"RSS {rss[0][1]} KiB"
        )
        chunks, t0 = [], time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            chunk = paced(
                target.round_trip, args.rate, min(args.report, args.seconds - (time.monotonic() - t0))
            )
            chunks.append(chunk)
            rss.append((time.monotonic() - t0, rss_kib(proc.pid)))
            s = stats(chunk, DEADLINE_US)
            print(
                f"t={rss[-1][0]:6.0f} s  RSS {rss[-1][1]} KiB  p50 {s.get('p50', np.nan):.0f} µs  "
                f"p99 {s.get('p99', np.nan):.0f} µs  max {s.get('max', np.nan):.0f} µs  "
                f"misses {s['miss_pct']:.2f} %",
                flush=True,
            )
        summary = {
            "settings": vars(args) | {"config": str(args.config), "json": None},
            "rss_kib": {
                "start": rss[0][1],
                "end": rss[-1][1],
                "growth": rss[-1][1] - rss[0][1],
                "trace": rss,
            },
            "round_trip_us": stats(np.concatenate(chunks), DEADLINE_US),
            "sidecar_status": target.client.status(),
        }
    finally:
        if target is not None:
            target.close()
        code = stop_process(proc)
    r = summary["rss_kib"]
    print(
        f"RSS start {r['start']} KiB, end {r['end']} KiB, growth {r['growth']:+d} KiB; "
        f"sidecar exit code {code}"
    )
    print("round trip (µs):", json.dumps({k: round(v, 1) for k, v in summary["round_trip_us"].items()}))
    if args.json is not None:
        args.json.write_text(json.dumps(summary, indent=2, default=float))
    return 0 if code == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
