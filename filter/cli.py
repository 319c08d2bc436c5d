"""The core's commands of ``safety-filter``: ``design``, ``coverage``, ``bench-step`` and ``invariance`` (no
Zenoh needed).

The console script is :func:`filter.sidecar.cli.main`, which adds the sidecar's ``serve`` and ``ping`` to
the parser built here.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

import numpy as np

from .config import ConfigError
from .design import Design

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
    sizes = f"{d.n} states"
    if d.delay_steps:
        sizes = f"{d.n_plant} plant states (actuation delay {d.delay_steps} steps: {d.n} model states)"
    return "\n".join(
        [
            f"plant {d.plant}: {sizes}, {d.m} inputs, dt = {d.dt:.6g} s ({1 / d.dt:.6g} Hz), ZOH",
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
            *(
                [f"  predictive terminal level c_T = {d.terminal_level:.6g} (the table checked on to S)"]
                if d.table is not None
                else []
            ),
            f"  LQR decrease rate sigma = {d.decrease_rate:.6g} per step (V(x+) <= (1 - sigma) V(x) in S)",
        ]
    )


def _design_main(args: argparse.Namespace) -> int:
    d = Design.load(args.config)
    print(json.dumps(d.to_dict(), indent=2) if args.json else format_design(d))
    return 0


def _bench_step_main(args: argparse.Namespace) -> int:
    from .bench import bench_step

    if args.horizons is None:
        for path in args.config:
            print(bench_step(path, steps=args.steps, seed=args.seed, memory_steps=args.memory_steps))
        return 0
    from .bench import bench_horizons, format_horizons
    from .coverage import parse_box

    horizons = tuple(int(v) for v in args.horizons.split(","))
    for path in args.config:
        r = bench_horizons(
            path,
            horizons,
            hold=args.hold,
            episodes=args.episodes,
            episode=args.episode_steps,
            baseline_steps=args.baseline_steps,
            seed=args.seed,
            box=parse_box(args.box),
        )
        print(json.dumps(r, indent=2) if args.json else format_horizons(r))
    return 0


def _coverage_main(args: argparse.Namespace) -> int:
    from .config import load_config
    from .coverage import coverage, dumps, format_coverage, parse_box, plot_slice

    cfg = load_config(args.config)
    box = parse_box(args.box)
    r = coverage(cfg, box=box, samples=args.samples, horizon=args.horizon, hold=args.hold, seed=args.seed)
    print(dumps(r) if args.json else format_coverage(r))
    if args.plot:
        plot_slice(cfg, args.plot, r["horizon"], r["hold"], box=box)
    return 0


def _invariance_main(args: argparse.Namespace) -> int:
    from contextlib import nullcontext

    from .coverage import box_half_widths, parse_box
    from .invariance import campaign, format_invariance, random_plants
    from .safety_filter import SafetyFilter

    if not args.config and args.random_plants < 1:
        raise ValueError("invariance: give a CONFIG or --random-plants N (N >= 1)")
    box = parse_box(args.box)
    filters = [SafetyFilter.from_config(path) for path in args.config]  # every config refused up front
    for path, f in zip(args.config, filters, strict=True):
        try:
            box_half_widths(f.design, box)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
    try:
        from tqdm import tqdm  # the [sim] extra; without it, no progress bar
    except ImportError:
        tqdm = None

    def bar(desc: str, total: int):
        return nullcontext() if tqdm is None else tqdm(total=total, desc=desc, mininterval=5.0)

    results = []
    for path, f in zip(args.config, filters, strict=True):
        with bar(path, args.starts) as b:
            progress = None if b is None else b.update
            results.append(campaign(f, args.starts, args.steps, args.seed, box, time_limit=args.time_limit,
                                    progress=progress))  # fmt: skip
    if args.random_plants:
        with bar("random plants", args.random_plants) as b:
            progress = None if b is None else b.update
            total, _ = random_plants(args.random_plants, args.plant_starts, args.steps, args.seed,
                                     time_limit=args.time_limit, progress=progress)  # fmt: skip
        results.append(total)
    if args.json:
        print(json.dumps([r.to_dict() for r in results], indent=2))
    else:
        print("\n".join(format_invariance(r) for r in results))
    return 0 if all(r.passed for r in results) else 1


def build_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """The ``safety-filter`` parser with the core's commands, and its sub-parsers (for more commands)."""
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
    p.add_argument(
        "--horizons",
        help="latency by predictive horizon instead, e.g. 0,10,25,50 (box starts, biased policy)",
    )
    p.add_argument(
        "--hold", type=int, help="with --horizons: periods each later input is held (default: config)"
    )
    p.add_argument("--episodes", type=int, default=20, help="with --horizons: certified starts (default 20)")
    p.add_argument("--episode-steps", type=int, default=500, help="with --horizons: steps per start (500)")
    p.add_argument(
        "--baseline-steps",
        type=int,
        default=300,
        help="with --horizons: steps replayed with fresh solvers (300)",
    )
    p.add_argument(
        "--box",
        help="with --horizons: half-widths around x* of the start box, e.g. 0.3,...,1 (default: the state"
        " limits, ±2 if unbounded)",
    )
    p.add_argument("--json", action="store_true", help="with --horizons: one JSON object")
    p.set_defaults(run=_bench_step_main)

    p = sub.add_parser(
        "coverage",
        help="fractions of a state box in S, certified by the predictive filter, N-step controllable (LP)",
    )
    p.add_argument("config", help="plant configuration (YAML)")
    p.add_argument(
        "--box", help="half-widths around x*, e.g. 2.4,2,0.8,2 (default: the state limits, ±2 if unbounded)"
    )
    p.add_argument("--samples", type=int, default=1000, help="uniform samples of the box (default 1000)")
    p.add_argument("--horizon", type=int, help="predictive horizon N (default: the config's, else 25)")
    p.add_argument(
        "--hold", type=int, help="periods each later planned input is held (default: the config's)"
    )
    p.add_argument("--seed", type=int, default=0, help="sampling seed")
    p.add_argument("--json", action="store_true", help="one JSON object (keys in_S, certified, controllable)")
    p.add_argument(
        "--plot", metavar="PNG", help="a slice of the three sets (needs matplotlib: the [sim] extra)"
    )
    p.set_defaults(run=_coverage_main)

    p = sub.add_parser(
        "invariance",
        help="invariance campaign on the model: certified random starts x adversarial commands",
        description="From random box states whose first decision is certified, drive the filter's own"
        " discrete model with adversarial (grow V), bang-bang and beyond-the-limits random commands and"
        " count state-limit and state-row (table) violations, lost certificates and non-finite commands. Exit"
        " 0 if there are none, 1 if any, 2 on a bad config or option.",
    )
    p.add_argument("config", nargs="*", help="plant configuration(s) (YAML)")
    p.add_argument(
        "--starts", type=int, default=10_000, metavar="N", help="certified starts per config (default 1e4)"
    )
    p.add_argument(
        "--steps", type=int, default=200, metavar="N", help="periods per start after its first (default 200)"
    )
    p.add_argument(
        "--random-plants",
        type=int,
        default=50,
        metavar="N",
        help="random stabilizable plants too (default 50; 0: none)",
    )
    p.add_argument(
        "--plant-starts", type=int, default=200, metavar="N", help="certified starts per random plant (200)"
    )
    p.add_argument(
        "--box",
        metavar="H,...",
        help="half-widths around x* of the configs' start box, e.g. 0.3,...,1 (default: the state limits,"
        " ±2 if unbounded; random plants always use their limits)",
    )
    p.add_argument(
        "--seed", type=int, default=0, metavar="S", help="seed of the starts and commands (and first plant)"
    )
    p.add_argument(
        "--time-limit",
        type=float,
        metavar="SECONDS",
        help="per config (and per random plant): no new start after this wall time (the report says how"
        " many ran)",
    )
    p.add_argument("--json", action="store_true", help="a JSON list, one object per config (and plants)")
    p.set_defaults(run=_invariance_main)
    return parser, sub


def run(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the chosen command; a bad config or value exits 2 with its message."""
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )
    try:
        return int(args.run(args) or 0)
    except (ConfigError, ValueError) as e:
        print(f"safety-filter: error: {e}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    """``safety-filter`` with the core's commands only."""
    return run(build_parser()[0], argv)


if __name__ == "__main__":
    sys.exit(main())
