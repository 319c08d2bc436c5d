"""Numerical linearization of the PyBullet plants and the model artifact the filter reads.

The continuous dynamics ``ẋ = f(x, u)`` with ``q̈ = M(q)⁻¹ (S u − ID(q, q̇, 0))`` (mass matrix and
inverse dynamics from PyBullet, ``S`` the actuation map) are differenced centrally at the goal
``(x*, u*)``, ``u*`` = gravity compensation g(q*): ``A = ∂f/∂x``, ``B = ∂f/∂u``, for the deviation
state ``x̃ = x − x*`` (for the arm ``[q − q*, q̇]``) and input ``ũ = u − u*``. The artifact is JSON with
shortest round-trip float formatting, so re-running on the same software reproduces it byte for
byte; ``filter/`` and the sidecar read it without PyBullet.

    python -m sim.linearize arm --out configs/arm_model.json
    python -m sim.linearize cartpole            # prints the JSON
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.metadata
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import pybullet_data

from policies.plants import PLANTS
from sim import env_class
from sim.envs import SafetyEnv

__all__ = ["dumps", "linearize", "main", "plant_model"]

log = logging.getLogger(__name__)

EPS = 1e-6
"""Default central-difference step, in the state's and input's units."""

METHOD = (
    "Central differences (step eps) of the continuous forward dynamics qdd = M(q)^-1 (S u - ID(q, qd, 0)), "
    "with PyBullet's calculateMassMatrix and calculateInverseDynamics (gravity on, joint and link damping "
    "zeroed, inertias recomputed by PyBullet from the collision shapes), at x* = x_goal, u* = u_goal "
    "(gravity compensation). Deviation state x - x*, input u - u*; A and B are continuous-time."
)


def linearize(
    env: SafetyEnv, x_goal: np.ndarray, u_goal: np.ndarray, eps: float = EPS
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous ``(A, B)`` of ``env``'s dynamics at ``(x_goal, u_goal)`` by central differences."""
    x_goal, u_goal = np.asarray(x_goal, float), np.asarray(u_goal, float)
    residual = np.max(np.abs(env.state_derivative(x_goal, u_goal)))
    if residual > 1e-9:
        raise ValueError(f"(x_goal, u_goal) is not an equilibrium: max |f(x*, u*)| = {residual:.3g}")

    def column(f: Any, v: np.ndarray, i: int) -> np.ndarray:
        e = np.zeros_like(v)
        e[i] = eps
        return (f(v + e) - f(v - e)) / (2.0 * eps)

    A = np.column_stack(
        [column(lambda x: env.state_derivative(x, u_goal), x_goal, i) for i in range(len(x_goal))]
    )
    B = np.column_stack(
        [column(lambda u: env.state_derivative(x_goal, u), u_goal, j) for j in range(len(u_goal))]
    )
    return A, B


def plant_model(plant: str, eps: float = EPS) -> dict[str, Any]:
    """The model artifact of ``plant`` (its environment's default goal and control period)."""
    env = env_class(plant)(render_mode=None)
    try:
        x_goal, u_goal = env.x_goal, env.u_goal
        A, B = linearize(env, x_goal, u_goal, eps)
        urdf = Path(pybullet_data.getDataPath()) / env.urdf
        return {
            "generator": "sim.linearize",
            "plant": plant,
            "method": METHOD,
            "eps": eps,
            "dt": env.control_dt,
            "urdf": env.urdf,
            "urdf_sha256": hashlib.sha256(urdf.read_bytes()).hexdigest(),
            "pybullet": importlib.metadata.version("pybullet"),
            "states": [{"name": n, "unit": u} for n, u in zip(env.state_names, env.state_units, strict=True)],
            "inputs": [{"name": n, "unit": u} for n, u in zip(env.input_names, env.input_units, strict=True)],
            "x_goal": x_goal.tolist(),
            "u_goal": u_goal.tolist(),
            "A": A.tolist(),
            "B": B.tolist(),
        }
    finally:
        env.close()


def dumps(model: dict[str, Any]) -> str:
    """JSON text: one key per line, one matrix row per line, shortest round-trip floats."""
    lines = []
    for key, value in model.items():
        if isinstance(value, list) and value and isinstance(value[0], list):
            rows = ",\n".join(f"    {json.dumps(row)}" for row in value)
            text = f"[\n{rows}\n  ]"
        else:
            text = json.dumps(value, ensure_ascii=False)
        lines.append(f"  {json.dumps(key)}: {text}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.linearize", description=__doc__.split("\n\n")[0])
    parser.add_argument("plant", choices=sorted(PLANTS))
    parser.add_argument("--out", type=Path, help="write the JSON model here (default: print it)")
    parser.add_argument("--eps", type=float, default=EPS, help=f"central-difference step (default {EPS})")
    args = parser.parse_args(argv)
    text = dumps(plant_model(args.plant, args.eps))
    if args.out is None:
        print(text, end="")
    else:
        args.out.write_text(text)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
