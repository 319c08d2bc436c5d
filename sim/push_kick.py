"""The joint-rate change one control period of a push causes before the filter's observer has seen it.

    python -m sim.push_kick [--samples 200000] [--seed 0] [--magnitude 50] [--link 6]

The external-torque observer (:class:`filter.dynamics.TorqueObserver`) estimates a push from the last
period's motion, so a push is unknown to the filter for one period when it starts, and again when it
ends (the estimate then cancels a force that is gone). Over that period the push, a force ``F`` at the
centre of mass of a link, changes the joint rates by ``Δq̇ = Δt M(q)⁻¹ J(q)ᵀ F`` (one physics step per
control step: PyBullet's semi-implicit Euler), with ``J`` the linear Jacobian of that point. For the
benchmark's push (:data:`sim.perturbations.DEFAULTS`: 50 N, a random horizontal direction, link index 6
= ``lbr_iiwa_link_7``) the worst case per joint is ``|F| Δt ‖(M⁻¹ J_xyᵀ)_j‖`` (the row's norm over the
horizontal directions). This prints it at the goal q* and its maximum over configurations drawn uniformly
in the URDF's joint limits with the tool point inside the push task's workspace (a sample, not a proof),
next to the plant's velocity limits: a rate box keeps room for one period of the push on joint j only if
``|q̇_j| ≤ limit_j − Δq̇_j``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pinocchio as pin

from filter.dynamics import RigidBodyArm
from sim.envs.arm import VELOCITY_LIMITS
from sim.envs.arm_push import Q_GOAL, WORKSPACE
from sim.perturbations import DEFAULTS

__all__ = ["PushKick", "main"]

URDF = Path(__file__).resolve().parents[1] / "configs" / "kuka_iiwa.urdf"
"""The filter's copy of pybullet_data's kuka_iiwa/model.urdf (the env's plant, same inertias)."""
TOOL = ("lbr_iiwa_link_7", np.array([0.0, 0.0, 0.045]))
"""The tool point (frame, offset in it, m), as configs/arm_push.yaml's workspace block."""


class PushKick:
    """``Δq̇`` per newton of a horizontal force at a link's centre of mass, over one control period.

    Parameters
    ----------
    dt : float
        The control period (= the physics step), s.
    link : int
        PyBullet's link index of the pushed link (joint index: link j hangs on joint j + 1 of the URDF).
    urdf : Path
        The arm's URDF.
    """

    def __init__(self, dt: float = 1.0 / 240.0, link: int = 6, urdf: Path = URDF) -> None:
        self.arm = RigidBodyArm(urdf)
        self.dt = float(dt)
        model = self.arm.model
        self.joint = link + 1  # Pinocchio's joint 0 is the universe
        self.lever = model.inertias[self.joint].lever.copy()  # the centre of mass in the joint's frame, m
        self._tool = model.getFrameId(TOOL[0])

    def gain(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``Δt M(q)⁻¹ J_xy(q)ᵀ`` (rad/s per N, nv × 2: the x and y force components, base frame) and the
        tool point (m, base frame) at ``q`` (rad)."""
        arm = self.arm
        model, data = arm.model, arm.data
        q = np.asarray(q, float)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        J = pin.getJointJacobian(model, data, self.joint, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        r = data.oMi[self.joint].rotation @ self.lever
        J_point = J[:3] + np.cross(J[3:].T, r).T  # v_p = v_o + ω × r
        tool = data.oMf[self._tool]
        G = self.dt * np.linalg.solve(arm.mass_matrix(q), J_point[:2].T)
        return G, tool.translation + tool.rotation @ TOOL[1]

    def worst(self, q: np.ndarray, magnitude: float) -> np.ndarray:
        """The largest ``|Δq̇_j|`` per joint over horizontal forces of ``magnitude`` N at ``q``, rad/s."""
        return magnitude * np.linalg.norm(self.gain(q)[0], axis=1)

    def sampled(
        self, magnitude: float, samples: int, seed: int = 0, workspace=WORKSPACE
    ) -> tuple[np.ndarray, int]:
        """:meth:`worst`'s maximum per joint over ``samples`` configurations uniform in the joint limits,
        of those with the tool point inside ``workspace`` ((x, y, z) ranges, m), and their number."""
        model = self.arm.model
        lo, hi = model.lowerPositionLimit, model.upperPositionLimit
        box = np.asarray(workspace, float)
        rng = np.random.default_rng(seed)
        out, kept = np.zeros(model.nv), 0
        for q in rng.uniform(lo, hi, size=(samples, model.nv)):
            G, tool = self.gain(q)
            if np.all((tool >= box[:, 0]) & (tool <= box[:, 1])):
                out = np.maximum(out, magnitude * np.linalg.norm(G, axis=1))
                kept += 1
        return out, kept


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.push_kick", description=__doc__.split("\n\n")[0])
    push = DEFAULTS["arm_push"]["push"]
    parser.add_argument("--magnitude", type=float, default=push["magnitude"], help="push force, N")
    parser.add_argument("--link", type=int, default=push["link"], help="PyBullet link index pushed")
    parser.add_argument("--samples", type=int, default=200_000, help="configurations drawn")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    kick = PushKick(link=args.link)
    limits = np.array(VELOCITY_LIMITS)
    at_goal = kick.worst(np.array(Q_GOAL), args.magnitude)
    worst, kept = kick.sampled(args.magnitude, args.samples, args.seed)

    def row(name: str, v: np.ndarray) -> str:
        return f"{name:<34}" + " ".join(f"{x:6.3f}" for x in v)

    print(f"one period ({1e3 * kick.dt:.2f} ms) of a {args.magnitude:g} N horizontal push, link {args.link}")
    print(row("joint", np.arange(1, 8)).replace(".000", "    "))
    print(row("velocity limit, rad/s", limits))
    print(row("|dqd| at q*, rad/s", at_goal))
    print(row(f"|dqd| max, {kept} configurations", worst))
    print(row("room: limit - max |dqd|", limits - worst))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
