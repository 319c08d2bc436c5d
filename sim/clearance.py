"""How high above the table each arm link stays over a benchmark run's push episodes.

    python -m sim.clearance RUN_DIR [--links 5 6 7]

The push task's filter keeps the four corners of link 7's flange above the table (``model.table`` in
``configs/arm_push.yaml``); links 5 and 6 are not among its points. This reads every push trace of a run
(the matrix's and the blend lab's), places the env's PyBullet arm at each recorded plant state
(kinematically: joint angles set, no step), and prints per policy and filter arm the lowest point of each
link's bounding box above the table top, m — the height by which the env flags ``link_below_table`` —
and the episode where it was lowest. A measurement on the recorded states of the plant, not a proof on
the model.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pybullet as p
from tqdm.auto import tqdm

from sim.bench.record import read_trace
from sim.envs.arm_push import ArmPushEnv

__all__ = ["lowest_heights", "main", "run_clearance"]

JOINTS = [f"x_q{i}" for i in range(1, 8)]
"""The trace columns of the joint angles (rad)."""


def lowest_heights(env: ArmPushEnv, q: np.ndarray, links: Sequence[int]) -> np.ndarray:
    """:meth:`~sim.envs.arm_push.ArmPushEnv.link_heights` (m) with the env's arm at each of the joint
    angles ``q`` (``(k, 7)``, rad; rates zero), ``(len(q), len(links))``. ``links`` are PyBullet's link
    indices (link j hangs on joint j + 1: link 6 is ``lbr_iiwa_link_7``)."""
    cid, body = env.client_id, env.body
    out = np.empty((len(q), len(links)))
    for row, angles in enumerate(np.asarray(q, dtype=float)):
        for joint, angle in zip(env.joints, angles, strict=True):
            p.resetJointState(body, joint, float(angle), 0.0, physicsClientId=cid)
        out[row] = env.link_heights(links)
    return out


def run_clearance(
    run_dir: str | Path, links: Sequence[int] = (4, 5, 6), progress: bool = False
) -> dict[tuple[str, str], tuple[np.ndarray, list[str]]]:
    """Per ``(policy, filter)`` of the run's push episodes: each link's lowest height above the table
    (m, :func:`lowest_heights` over every recorded state) and the trace where it occurred."""
    traces = sorted(Path(run_dir).glob("traces/arm_push__*.parquet"))
    traces += sorted(Path(run_dir).glob("blend/traces/arm_push__*.parquet"))
    env = ArmPushEnv()
    env.reset(seed=0)
    out: dict[tuple[str, str], tuple[np.ndarray, list[str]]] = {}
    try:
        for path in tqdm(traces, desc="clearance", unit="trace", disable=not progress):
            trace = read_trace(path, JOINTS)
            q = np.column_stack([trace[name] for name in JOINTS])
            if not len(q):
                continue
            _, policy, flt, *_ = path.name.split("__")
            low = lowest_heights(env, q, links).min(axis=0)
            best, where = out.get((policy, flt), (np.full(len(links), np.inf), [""] * len(links)))
            lower = low < best
            out[(policy, flt)] = (
                np.where(lower, low, best),
                [path.name if w else e for w, e in zip(lower, where, strict=True)],
            )
    finally:
        env.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.clearance", description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, help="a benchmark run folder (safety-bench run)")
    parser.add_argument(
        "--links", type=int, nargs="+", default=[5, 6, 7], help="links by the URDF's numbering (1-7)"
    )
    args = parser.parse_args(argv)
    if not (args.run_dir / "traces").is_dir():
        parser.error(f"{args.run_dir} holds no traces/ folder")
    if any(not 1 <= k <= 7 for k in args.links):
        parser.error("--links are 1-7 (lbr_iiwa_link_1 ... lbr_iiwa_link_7)")
    result = run_clearance(args.run_dir, [k - 1 for k in args.links], progress=True)
    if not result:
        parser.error(f"{args.run_dir} holds no push-task traces")
    print("lowest point above the table, m, over every recorded state (link: height, episode)")
    for (policy, flt), (low, where) in sorted(result.items()):
        cells = "  ".join(f"link {k}: {h:.4f}" for k, h in zip(args.links, low, strict=True))
        lowest = int(np.argmin(low))
        print(f"{policy:12s} {flt:11s} {cells}   (link {args.links[lowest]} lowest in {where[lowest]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
