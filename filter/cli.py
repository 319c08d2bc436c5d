"""``safety-filter``: design a filter, benchmark its step, serve it over Zenoh, ping a sidecar."""

from __future__ import annotations

import argparse
import json
import logging
import sys

import numpy as np

from . import ping, service
from .config import ConfigError, load_config
from .design import Design, design

__all__ = ["main"]


def _matrix(name: str, M: np.ndarray) -> str:
    rows = "\n".join("    " + " ".join(f"{v:12.6g}" for v in row) for row in np.atleast_2d(M))
    return f"  {name} =\n{rows}"


def format_design(d: Design) -> str:
    """A human-readable design report."""
    eig = ", ".join(f"{abs(z):.6f}" for z in d.eigenvalues)
    verdict = "stable" if d.spectral_radius < 1 else "UNSTABLE"
    states = ", ".join(f"{n} [{u}]" for n, u in zip(d.state_names, d.state_units, strict=True))
    inputs = ", ".join(f"{n} [{u}]" for n, u in zip(d.input_names, d.input_units, strict=True))
    return "\n".join(
        [
            f"plant {d.plant}: {d.n} states, {d.m} inputs, dt = {d.dt:.6g} s ({1 / d.dt:.6g} Hz), ZOH",
            f"  states: {states}",
            f"  inputs: {inputs}",
            f"  x* = {np.array2string(d.x_goal, precision=6)}",
            f"  u* = {np.array2string(d.u_goal, precision=6)}",
            _matrix("A_d", d.A_d),
            _matrix("B_d", d.B_d),
            _matrix("K", d.K),
            _matrix("P", d.P),
            f"  controllability rank: {d.ctrb_rank} of {d.n}",
            f"  |eig(A_d - B_d K)|: {eig}",
            f"  spectral radius: {d.spectral_radius:.6f} ({verdict})",
            f"  barrier level c = {d.level.c:.6g} (margin {d.level.margin} x {d.level.c_max:.6g}),"
            f" bound by {d.level.binding}",
            f"  LQR decrease rate sigma = {d.decrease_rate:.6g} per step (V(x+) <= (1 - sigma) V(x) in S)",
        ]
    )


def _design_main(args: argparse.Namespace) -> int:
    d = design(load_config(args.config))
    print(json.dumps(d.to_dict(), indent=2) if args.json else format_design(d))
    return 0


def _bench_step_main(args: argparse.Namespace) -> int:
    from .bench import bench_step

    for path in args.config:
        print(bench_step(path, steps=args.steps, seed=args.seed, memory_steps=args.memory_steps))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="safety-filter",
        description="LQR-barrier safety filter: design, benchmark, serve over Zenoh, ping.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("design", help="print the LQR design and barrier level of a config")
    p.add_argument("config", help="plant configuration (YAML), e.g. configs/cartpole.yaml")
    p.add_argument("--json", action="store_true", help="one JSON object (eigenvalues as [re, im] pairs)")
    p.set_defaults(run=_design_main)

    p = sub.add_parser(
        "bench-step",
        help="per-step latency of the filter (pass / project) vs a fresh OSQP setup per decision",
    )
    p.add_argument("config", nargs="+", help="plant configuration(s) (YAML)")
    p.add_argument("--steps", type=int, default=100_000, help="closed-loop steps per config (default 1e5)")
    p.add_argument("--memory-steps", type=int, default=0, help="extra steps for the memory check (e.g. 1e6)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the disturbance sequence")
    p.set_defaults(run=_bench_step_main)

    p = sub.add_parser("serve", help="run the filter as a Zenoh sidecar service")
    service.add_serve_arguments(p)
    p.set_defaults(run=service.serve_main)

    p = sub.add_parser("ping", help="round-trip latency to a running sidecar vs a bare Zenoh echo")
    ping.add_ping_arguments(p)
    p.set_defaults(run=ping.ping_main)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )
    try:
        return int(args.run(args) or 0)
    except (ConfigError, ValueError) as e:
        print(f"safety-filter: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
