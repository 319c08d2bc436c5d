"""``safety-bench``: the intervention-rate benchmark's command line (``make bench``).

``safety-bench run`` runs a matrix of episodes, sim × policy × filter × perturbation × seed, in parallel
worker processes, and writes an evidence record (one folder per run: ``--out``, else
``$SAFETY_RUNS/<UTC time>-<config hash>``, else ``runs/…`` in the working directory); re-running the same
command resumes it. ``safety-bench pid``, ``safety-bench sweep`` and ``safety-bench blend`` run the seed's
PID comparison, the Q/R lab and the push task's blend lab alone (``run`` includes all three);
``safety-bench authority`` splits the fallback steps after a push by whether the state is within the
filter's reach (:mod:`sim.bench.authority`);
``safety-bench report DIR`` rebuilds a run's summary, plots and report.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from sim.bench import report, text
from sim.bench.authority import authority, format_authority
from sim.bench.matrix import RunConfig
from sim.bench.record import runs_root, stamp, write_json
from sim.bench.runner import blend_task, pid_task, run, sweep_task

__all__ = ["main"]


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="safety-bench", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run (or resume) the benchmark matrix and write its record")
    r.add_argument(
        "--full", action="store_true", help="the full matrix (ACT on both plants, 10 seeds, longer)"
    )
    r.add_argument(
        "--out", type=Path, help="run folder (default: $SAFETY_RUNS or runs/, then <UTC time>-<config hash>)"
    )
    r.add_argument("--resume", type=Path, help="continue this run folder with its stored configuration")
    r.add_argument("--jobs", type=int, help="worker processes (default: the number of cores)")
    r.add_argument("--seeds", type=int, help="seeds 0..K-1 (default 2, --full 10)")
    r.add_argument("--sims", nargs="+", choices=sorted(RunConfig().steps))
    r.add_argument("--policies", nargs="+", help="policy names (learned, lqr, pid, stress)")
    r.add_argument("--perturbations", nargs="+", help="panel entries, e.g. none push latency")
    r.add_argument("--no-train", action="store_true", help="skip learned policies without a checkpoint")
    r.add_argument(
        "--artifacts",
        type=Path,
        help="checkpoint cache (default $SAFETY_ARTIFACTS/policies or artifacts/policies)",
    )
    r.add_argument("--no-extras", action="store_true", help="skip the PID comparison and the Q/R lab")
    _add_common(r)
    for name, help_ in (
        ("pid", "PID versus LQR on the cart-pole"),
        ("sweep", "the Q/R lab on the cart-pole"),
        ("blend", "the blend lab: the fallback's deviation threshold on the push task"),
    ):
        s = sub.add_parser(name, help=help_)
        s.add_argument(
            "--out", type=Path, help=f"folder (default $SAFETY_RUNS or runs/, then {name}-<UTC time>)"
        )
        _add_common(s)
    a = sub.add_parser(
        "authority",
        help="fallback steps after a push, predictive vs one-step filter, split by the LP's reach",
    )
    a.add_argument("--sim", default="cartpole_tight", choices=sorted(RunConfig().steps))
    a.add_argument("--policies", nargs="+", default=["lqr", "mlp", "act"])
    a.add_argument("--seeds", type=int, default=6, help="seeds 0..K-1 (default 6)")
    a.add_argument("--steps", type=int, help="steps per episode (default: the benchmark's)")
    a.add_argument("--artifacts", type=Path, help="checkpoint cache (default artifacts/policies)")
    a.add_argument(
        "--out", type=Path, help="folder (default $SAFETY_RUNS or runs/, then authority-<UTC time>)"
    )
    _add_common(a)
    rep = sub.add_parser("report", help="rebuild the summary, plots and report of a run folder")
    rep.add_argument("run_dir", type=Path)
    _add_common(rep)
    return parser


def main(argv: list[str] | None = None) -> int:
    """``safety-bench``: ``run`` (the matrix and its record), ``pid``, ``sweep``, ``blend``, ``authority``,
    ``report``."""
    parser = _parser()
    a = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )
    if a.command == "run":
        cfg = RunConfig.full_matrix() if a.full else RunConfig()
        try:
            cfg = cfg.restrict(a.sims, a.policies, a.perturbations, a.seeds)
        except ValueError as exc:
            parser.error(str(exc))
        t0 = time.perf_counter()
        try:
            run_dir, summary = run(
                cfg,
                a.out,
                resume=a.resume,
                jobs=a.jobs,
                train=not a.no_train,
                artifacts=a.artifacts,
                extras=not a.no_extras,
            )
        except KeyboardInterrupt:
            return 130
        print(text.headline_text(summary))
        print(f"\nrecord: {run_dir} ({time.perf_counter() - t0:.0f} s); report: {run_dir / 'report.md'}")
        return 0
    if a.command == "report":
        summary = report.build(a.run_dir)
        print(text.headline_text(summary))
        return 0
    out = a.out or runs_root() / f"{a.command}-{stamp()}"
    out.mkdir(parents=True, exist_ok=True)
    path = str(out / f"{a.command}.json")
    if a.command == "authority":
        r = authority(out, a.sim, a.policies, a.seeds, a.steps, a.artifacts)
        write_json(Path(path), r)
        print(format_authority(r))
        return 0
    if a.command == "blend":
        blend_task(path)
    else:
        (pid_task if a.command == "pid" else sweep_task)(path)
    print(report.extras(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
