"""The rigid-body arm in acceleration coordinates (``model: {kind: rigid_body}``).

The joint-space dynamics of a fixed-base arm read ``τ = M(q) q̈ + n(q, q̇)`` with the mass matrix M
(kg·m², symmetric positive definite) and the bias ``n = C(q, q̇) q̇ + g(q)`` (N·m). With the joint
acceleration ``a = M(q)⁻¹ (τ − n(q, q̇))`` as the input, the arm *is* the double integrator
``q̈ = a`` everywhere, exactly: its zero-order-hold discretization at the control period,
``x⁺ = A_d x + B_d a`` on ``x = [q − q*; q̇]`` with ``A_d = [[I, Δt I], [0, I]]``,
``B_d = [[Δt²/2 I], [Δt I]]``, is the exact plant for an acceleration held over the period. The filter
is designed on it (:mod:`filter.design`), and a chosen acceleration becomes the torque
``τ = M(q) a + n(q, q̇)`` at the measured state: Pinocchio's articulated-body algorithm (ABA) gives
``a`` from ``τ``, recursive Newton–Euler (RNEA) ``τ`` from ``a``, each a few µs.

**The acceleration box.** The design needs input limits on ``a``; the plant's are on ``τ``. The box
``|a_j| ≤ ā_j = t w_j`` has a fixed shape ``w`` — each joint's own authority at the goal,
``w_j = min(τ_max,j, −τ_min,j) / M_jj(q*)`` (rad/s² per unit t), so that every joint keeps the same fraction
t of it: a uniform box would leave the wrist (M_77 ≈ 0.001 kg·m² on the iiwa) a thousandth of its
authority against a push. The box is admissible at a state when ``M(q) a + n(q, q̇)`` stays within the
torque limits for every ``a`` in it, i.e. when ``Σ_j |M_ij(q)| ā_j + n_i(q, q̇)`` and
``−Σ_j |M_ij(q)| ā_j + n_i(q, q̇)`` lie within ``[τ_min,i, τ_max,i]`` for every joint i. The largest such t
over the filter's state box is a minimum over a 2·nv-dimensional box that has no closed form:
:func:`acceleration_box` *samples* it (uniform states, half of them with the rates at the box's
vertices, where the Coriolis terms, quadratic in q̇, are largest) and keeps a margin below the
sampled minimum. A sample is not a proof, so the filter checks the torque of every command it applies
against the torque limits (:class:`filter.safety_filter.SafetyFilter`): a violation is a fallback
with reason ``torque_limit``, never an unchecked command.

**The table** (``model.table``, :class:`Table`, :func:`table_rows`). A table is a plane ``z = surface`` in the
URDF's base frame; the height of a point on the arm, ``z_p(q)`` (forward kinematics), is not linear in q. The
filter keeps each listed point at ``z_p(q) ≥ floor = surface + margin + clearance`` *exactly on the model*:
every predicted state of a plan is checked with the point's true height (:func:`bound_values`, the URDF's
kinematics compiled, equal to Pinocchio's to rounding), and the planners and the line search use the height
re-linearized at each predicted state of a reference rollout (:func:`bound_gradients`; the exact check then
decides). Both read the joint frames that one pass of :func:`forward_kinematics` gives per state, for all
bounds at once. Only the safe set S meets the table through a linear row (the predictive filter's terminal set
reaches beyond S, the table checked exactly there too: :mod:`filter.plans`): the first-order model at the
goal, ``z_p(q*) + J_z(q*)(q − q*) ≥ floor + m_S`` (:func:`table_rows` without ``m_S``; ``J_z = ∂z_p/∂q``, the
z row of the point's Jacobian), where ``m_S`` bounds the linearization's error over S, so that S lies inside
the exact constraint. The bound: for revolute joints i ≤ j on the point's chain ``∂²p/∂q_i∂q_j = a_i × (a_j ×
(p − o_j))`` (``a`` the axes, ``o_j`` joint j's origin), so ``|∂²z_p/∂q_i∂q_j| ≤ ℓ_{max(i, j)}`` with ``ℓ_j``
the summed link offsets from joint j to the point (a bound on ``|p − o_j|`` in every configuration; for the
point's own joint its distance from the axis, ``|a_j × (p − o_j)|``, constant; 0 for a root joint about the
vertical, which does not move any height), and by Taylor's theorem ``|z_p(q) − z_lin(q)| ≤ ½ λ_max(Λ) |q −
q*|²`` with ``Λ_ij = ℓ_{max(i, j)}`` (:attr:`Table.curvature`); over S, ``|q − q*|² ≤ c λ_max((P⁻¹)_qq)``
(:mod:`filter.design` sizes the level and ``m_S`` together). The same offsets bound the gradient,
``|∂z_p/∂q_j| ≤ ℓ_j`` (:attr:`Table.reach`).

**The workspace** (``model.workspace``) is the same constraint on any coordinate: a point's bound is
``s p_a(q) ≥ floor`` on the coordinate ``a`` (x, y or z) of the point, with ``s = +1`` for a lower bound
(floor = the bound) and ``s = −1`` for an upper one (floor = −the bound); a table point is ``a = z``,
``s = +1``.
:class:`Table` holds every bound, the table's and the workspace box's, and its heights, gradients and rows are
those of ``s p_a``. The second-derivative bound holds for any component of ``∂²p/∂q_i∂q_j``; only a vertical
root joint's 0 is particular to z (it moves x and y).

**The external-torque observer** (``model.observer``, :class:`TorqueObserver`). The model is exact up to
what it does not contain: a push, a contact, a payload, friction act on the arm as an external joint
torque ``τ_ext``, ``M(q) q̈ + n(q, q̇) = τ + τ_ext``. Over one control period the measured motion gives it
as the residual of the rigid-body equation, ``r = M(q) (q̇⁺ − q̇)/Δt + n(q, q̇) − τ`` (one RNEA at the
previous state with the measured mean acceleration, minus the torque applied over the period), and the
observer low-passes it, ``τ̂ ← τ̂ + α (r − τ̂)`` (α = 1: the last period's residual; below 1 against
measurement noise, at the price of lag). The filter treats ``τ̂`` as persisting over the next period (a
disturbance-observer-based barrier: A. Alan, T. G. Molnar, E. Daş, A. D. Ames, G. Orosz, "Disturbance
observers for robust safety-critical control with control barrier functions", IEEE L-CSS 7, 2023): it
decides on the acceleration the policy's torque will actually produce, ``M⁻¹(τ_π + τ̂ − n)``, and applies
a decided acceleration as ``M a + n − τ̂``, cancelling the estimate. A push is then unknown for one
period only (the state box should keep room for one period of it), instead of for as long as it lasts.
Its end is unknown for one period too: the cancellation then pushes back, and the predictive filter
keeps the first predicted state inside the box with and without it (:mod:`filter.predictive`, the end
of a disturbance).

Pinocchio (the ``pin`` wheel) is imported only when an arm is built: ``import filter`` does not load it.
"""

from __future__ import annotations

import functools
import logging
import math
from pathlib import Path

import numpy as np
from numba import njit

__all__ = [
    "RigidBodyArm",
    "Table",
    "TorqueObserver",
    "acceleration_box",
    "authority",
    "bound_gradients",
    "bound_values",
    "forward_kinematics",
    "load_arm",
    "symmetric",
    "table_rows",
]

log = logging.getLogger(__name__)


@functools.cache
def _lower_triangle(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.tril_indices(n, -1)


def symmetric(upper: np.ndarray) -> np.ndarray:
    """The symmetric ``(n, n)`` matrix whose upper triangle Pinocchio filled (``crba``'s ``M``): a new array,
    the strict lower triangle copied from the upper one."""
    full = np.array(upper, dtype=float, order="C")  # Pinocchio's is Fortran-ordered; products round by layout
    lower = _lower_triangle(len(full))
    full[lower] = full.T[lower]
    return full


class RigidBodyArm:
    """A fixed-base arm's rigid-body model from its URDF (Pinocchio), joint order as in the file.

    Parameters
    ----------
    urdf : str or Path
        The URDF file: kinematics and inertias are read; meshes are not needed.

    Raises
    ------
    ValueError
        If the file cannot be read as a URDF, or its joints are not all one-degree-of-freedom
        (``nq ≠ nv``: a floating base, a spherical or planar joint).
    """

    def __init__(self, urdf: str | Path) -> None:
        import pinocchio as pin

        self.urdf = Path(urdf)
        if not self.urdf.is_file():
            raise ValueError(f"cannot read URDF {self.urdf}: no such file")
        try:
            self.model = pin.buildModelFromUrdf(str(self.urdf))
        except (ValueError, RuntimeError) as e:
            raise ValueError(f"cannot read URDF {self.urdf}: {str(e).splitlines()[0]}") from None
        if self.model.nq != self.model.nv or self.model.nv == 0:
            raise ValueError(
                f"URDF {self.urdf}: {self.model.nq} configuration and {self.model.nv} velocity coordinates; "
                "only arms of one-degree-of-freedom joints are supported"
            )
        self.data = self.model.createData()
        self._aba, self._rnea, self._crba = pin.aba, pin.rnea, pin.crba
        self._nle, self._gravity = pin.nonLinearEffects, pin.computeGeneralizedGravity
        self._gravity_derivatives = pin.computeGeneralizedGravityDerivatives
        self._pin = pin

    @property
    def nv(self) -> int:
        """Number of joints (degrees of freedom)."""
        return int(self.model.nv)

    def acceleration(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """``a = M(q)⁻¹ (τ − n(q, q̇))`` (rad/s²) for joint angles ``q`` (rad), rates ``v`` (rad/s) and
        torques ``tau`` (N·m) (ABA; a new array)."""
        return self._aba(self.model, self.data, q, v, tau)

    def torque(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``τ = M(q) a + n(q, q̇)`` (N·m) for accelerations ``a`` (rad/s²) (RNEA; a new array)."""
        return self._rnea(self.model, self.data, q, v, a)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """``M(q)``, kg·m² (symmetric, nv × nv)."""
        return symmetric(self._crba(self.model, self.data, np.asarray(q, float)))

    def bias(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``n(q, q̇) = C(q, q̇) q̇ + g(q)``, N·m."""
        return self._nle(self.model, self.data, np.asarray(q, float), np.asarray(v, float)).copy()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """``g(q)``, N·m: the torque that holds the arm at rest at ``q``."""
        return self._gravity(self.model, self.data, np.asarray(q, float)).copy()

    def linearization(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The continuous linear model in *torque* at rest at ``q``: state ``[q − q*, q̇]`` (rad, rad/s),
        input ``τ − g(q*)`` (N·m): ``A = [[0, I], [−M⁻¹ ∂g/∂q, 0]]``, ``B = [[0], [M⁻¹]]`` (the Coriolis
        terms are quadratic in q̇ and vanish at rest)."""
        q = np.asarray(q, float)
        n = self.nv
        dg = self._gravity_derivatives(self.model, self.data, q)
        M_inv = np.linalg.inv(self.mass_matrix(q))
        A = np.block([[np.zeros((n, n)), np.eye(n)], [-M_inv @ dg, np.zeros((n, n))]])
        return A, np.vstack([np.zeros((n, n)), M_inv])

    def gravity_stiffness(self, q: np.ndarray) -> np.ndarray:
        """``∂g/∂q`` at ``q``, N·m/rad (nv × nv)."""
        return np.array(self._gravity_derivatives(self.model, self.data, np.asarray(q, float)))

    def point_height(self, q: np.ndarray, frame: str, offset: np.ndarray) -> tuple[float, np.ndarray]:
        """The height of a point fixed on the arm and its gradient at ``q`` (rad): :meth:`point_coordinate`
        with ``axis = 2`` (z, m; ``∂z/∂q``, m/rad)."""
        return self.point_coordinate(q, frame, offset, 2)

    def point_coordinate(
        self, q: np.ndarray, frame: str, offset: np.ndarray, axis: int
    ) -> tuple[float, np.ndarray]:
        """One coordinate of a point fixed on the arm and its gradient at ``q`` (rad).

        Parameters
        ----------
        q : ndarray, shape (nv,)
            Joint angles, rad.
        frame : str
            A frame of the URDF (a link, a joint), e.g. ``lbr_iiwa_link_7``.
        offset : ndarray, shape (3,)
            The point in that frame's axes, from its origin, m.
        axis : int
            The coordinate: 0, 1, 2 for x, y, z of the URDF's base frame.

        Returns
        -------
        p_a : float
            The point's coordinate in the URDF's base frame, m.
        dp_dq : ndarray, shape (nv,)
            ``∂p_a/∂q``, m/rad: the row ``a`` of the point's linear Jacobian in base-frame axes,
            ``J_v + ω × R r``: ``J_v``, ``ω`` the frame origin's, ``R r`` the offset in base axes.

        Raises
        ------
        ValueError
            If the URDF has no frame of that name.
        """
        pin, model, data = self._pin, self.model, self.data
        if not model.existFrame(frame):
            names = sorted({f.name for f in model.frames} - {"universe"})
            raise ValueError(f"no frame {frame!r} in {self.urdf.name} (frames: {', '.join(names)})")
        fid = model.getFrameId(frame)
        q = np.asarray(q, float)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        placement = data.oMf[fid]
        r = placement.rotation @ np.asarray(offset, float)
        J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        b, c = (axis + 1) % 3, (axis + 2) % 3  # (ω × r)_a = ω_b r_c − ω_c r_b
        dp = J[axis] + J[3 + b] * r[c] - J[3 + c] * r[b]
        return float(placement.translation[axis] + r[axis]), np.array(dp)


@functools.cache
def load_arm(urdf: str) -> RigidBodyArm:
    """The arm of the URDF at the resolved path ``urdf``, built once per process (raises as
    :class:`RigidBodyArm`)."""
    return RigidBodyArm(urdf)


def table_rows(
    arm: RigidBodyArm, q_goal: np.ndarray, points: list[tuple[str, str, tuple, int, float, float]]
) -> list[tuple[str, np.ndarray, float]]:
    """The bounds' rows linearized at the goal (module docstring): per bound, ``H x ≤ h`` on ``x = [q; q̇]``
    meaning ``s (p_a(q*) + J_a(q*)(q − q*)) ≥ floor``.

    Parameters
    ----------
    arm : RigidBodyArm
        The model.
    q_goal : ndarray, shape (nv,)
        The linearization point q* (the goal posture), rad.
    points : list of (name, frame, offset, axis, sign, floor)
        The bounds: a name for messages, a frame of the URDF, the offset in it (m), the coordinate (0, 1, 2:
        x, y, z of the base frame), ``s`` (+1: a lower bound, −1: an upper one) and the floor, m: the lowest
        value of ``s p_a`` (a lower bound itself, an upper one negated, clearances included).

    Returns
    -------
    list of (name, row, upper)
        ``row`` (2 nv,) = ``[−s J_a(q*), 0]`` (m/rad on q, 0 on q̇) and ``upper`` (m)
        ``= s (p_a(q*) − J_a(q*) q*) − floor``, so that ``row · x ≤ upper``.
    """
    q_goal = np.asarray(q_goal, float)
    rows = []
    for name, frame, offset, axis, sign, floor in points:
        p, dp = arm.point_coordinate(q_goal, frame, np.asarray(offset, float), axis)
        rows.append((name, np.r_[-sign * dp, np.zeros(arm.nv)], float(sign * (p - dp @ q_goal) - floor)))
    return rows


class Table:
    """The bounds on points of the arm (the table's, the workspace's), their floors and the arm's kinematics
    compiled (module docstring).

    Parameters
    ----------
    arm : RigidBodyArm
        The model (revolute joints on every point's chain).
    points : list of (frame, offset, axis, sign, floor)
        Each bound: a frame of the URDF, the offset in it (m), the coordinate (0, 1, 2: x, y, z of the base
        frame), ``s`` (+1: a lower bound, −1: an upper one) and the lowest value of ``s p_a`` (m: for the
        table the surface plus the margin and the point's clearance).

    Raises
    ------
    ValueError
        If a frame is missing or a point's chain has a joint that is not revolute.
    """

    def __init__(self, arm: RigidBodyArm, points: list[tuple[str, np.ndarray, int, float, float]]) -> None:
        pin, model = arm._pin, arm.model
        nj, nv = model.njoints - 1, arm.nv
        data = model.createData()
        pin.forwardKinematics(model, data, np.ones(model.nq))
        parent = np.array([model.parents[i] - 1 for i in range(1, nj + 1)], np.int64)
        assert np.all(parent < np.arange(nj)), "Pinocchio orders a joint's parent before it"
        rot = np.array([model.jointPlacements[i].rotation for i in range(1, nj + 1)])
        trans = np.array([model.jointPlacements[i].translation for i in range(1, nj + 1)])
        # each joint's motion at q_i = 1 rad: a rotation about its axis (revolute), or not
        motion = [model.jointPlacements[i].inverse() * data.liMi[i] for i in range(1, nj + 1)]
        axis = np.array([pin.log3(M.rotation) for M in motion])
        revolute = np.array(
            [abs(np.linalg.norm(a) - 1.0) < 1e-9 and np.linalg.norm(M.translation) < 1e-12
             for a, M in zip(axis, motion, strict=True)]
        )  # fmt: skip
        qidx = np.array([model.joints[i].idx_q for i in range(1, nj + 1)], np.int64)
        floor, point, index = [], [], []  # the distinct points (joint, position in its frame); each bound's
        self.reach = np.zeros((len(points), nv))
        """``ℓ`` (m) per bound and joint: the bound on ``|∂p_a/∂q_j|`` (0 off the point's chain)."""
        self.curvature = np.zeros(len(points))
        """``½ λ_max(Λ)`` per bound (m/rad²): ``|p_a(q) − p_a,lin(q)| ≤ curvature · |q − q*|²``."""
        coord, sign = np.array([p[2] for p in points], np.int64), np.array([float(p[3]) for p in points])
        for k, (frame, offset, a, _, low) in enumerate(points):
            if not model.existFrame(frame):
                arm.point_height(np.zeros(nv), frame, np.zeros(3))  # raises with the frames' names
            f = model.frames[model.getFrameId(frame)]
            r = f.placement.rotation @ np.asarray(offset, float) + f.placement.translation
            key = (f.parentJoint - 1, tuple(r))
            if key not in point:  # the workspace box's bounds share their point's position
                point.append(key)
            index.append(point.index(key))
            floor.append(float(low))
            j, length = f.parentJoint - 1, float(np.linalg.norm(r))
            # the point's own joint: its distance from the axis
            ell = float(np.linalg.norm(np.cross(axis[j], r)))
            while j >= 0:
                if not revolute[j]:
                    raise ValueError(f"point on {frame}: joint {model.names[j + 1]} is not revolute")
                vertical = (  # moves no height
                    a == 2
                    and parent[j] < 0
                    and np.linalg.norm(np.cross(rot[j] @ axis[j], (0.0, 0.0, 1.0))) < 1e-12
                )
                self.reach[k, qidx[j]] = 0.0 if vertical else ell
                length += float(np.linalg.norm(trans[j]))
                ell, j = length, parent[j]
            # non-increasing down the chain but for a vertical root's 0: Λ_ij = min(ℓ_i, ℓ_j)
            ell = self.reach[k]
            self.curvature[k] = 0.5 * float(np.linalg.eigvalsh(np.minimum.outer(ell, ell)).max())
        self.floor = np.array(floor)
        """The lowest value of each bound's ``s p_a``, m."""
        self.kinematics = (
            parent, rot, trans, axis, qidx, np.array([j for j, _ in point], np.int64),
            np.array([r for _, r in point]), np.array(index, np.int64), coord, sign,
        )  # fmt: skip
        """The compiled kernels' argument: parents, placements (rotations, translations), axes, angle
        indices of the joints; each point's joint and its position in that joint's frame; each bound's point,
        coordinate and sign."""

    def heights(self, q: np.ndarray) -> np.ndarray:
        """Every bound's value ``s p_a`` at the joint angles ``q`` (rad), m (:func:`bound_values`)."""
        q = np.ascontiguousarray(q, float)
        nj = len(self.kinematics[0])
        R, t = np.empty((nj, 3, 3)), np.empty((nj, 3))
        forward_kinematics(self.kinematics, q, np.zeros_like(q), R, t)
        out = np.empty(len(self.floor))
        bound_values(self.kinematics, R, t, out)
        return out


@njit(cache=True, inline="always")
def forward_kinematics(kin, q_goal, x, R, t):
    """Every joint's frame in the base frame at the joint angles ``q_goal + x[:nv]`` (rad; ``x`` may be
    longer: a state), once for all bounds: ``R[j]`` the rotation of joint j's child frame (after its own
    rotation), ``t[j]`` its origin (m), written in place (shapes (joints, 3, 3), (joints, 3)). Joints are in
    Pinocchio's order, a parent before its children."""
    parent, rot, trans, axis, qidx = kin[0], kin[1], kin[2], kin[3], kin[4]
    for j in range(rot.shape[0]):
        p = parent[j]
        # the joint's placement in the base frame: R_p rot_j, t_p + R_p trans_j (rot_j, trans_j at a root)
        for r in range(3):
            if p < 0:
                t[j, r] = trans[j, r]
                for q in range(3):
                    R[j, r, q] = rot[j, r, q]
            else:
                e0, e1, e2 = R[p, r, 0], R[p, r, 1], R[p, r, 2]
                t[j, r] = t[p, r] + e0 * trans[j, 0] + e1 * trans[j, 1] + e2 * trans[j, 2]
                for q in range(3):
                    R[j, r, q] = e0 * rot[j, 0, q] + e1 * rot[j, 1, q] + e2 * rot[j, 2, q]
        # then its rotation about the axis a by q_j (Rodrigues: c I + s [a]x + (1 − c) a aᵀ)
        k = qidx[j]
        th = q_goal[k] + x[k]
        c, s = math.cos(th), math.sin(th)
        a0, a1, a2 = axis[j, 0], axis[j, 1], axis[j, 2]
        d = 1.0 - c
        m00, m01, m02 = c + d * a0 * a0, d * a0 * a1 - s * a2, d * a0 * a2 + s * a1
        m10, m11, m12 = d * a1 * a0 + s * a2, c + d * a1 * a1, d * a1 * a2 - s * a0
        m20, m21, m22 = d * a2 * a0 - s * a1, d * a2 * a1 + s * a0, c + d * a2 * a2
        for r in range(3):
            e0, e1, e2 = R[j, r, 0], R[j, r, 1], R[j, r, 2]
            R[j, r, 0] = e0 * m00 + e1 * m10 + e2 * m20
            R[j, r, 1] = e0 * m01 + e1 * m11 + e2 * m21
            R[j, r, 2] = e0 * m02 + e1 * m12 + e2 * m22


@njit(cache=True, inline="always")
def _coordinate(kin, R, t, b, i):
    """Coordinate ``i`` (base frame, m) of bound ``b``'s point, from the joint frames ``R``, ``t``."""
    j, v = kin[5][kin[7][b]], kin[6][kin[7][b]]
    return R[j, i, 0] * v[0] + R[j, i, 1] * v[1] + R[j, i, 2] * v[2] + t[j, i]


@njit(cache=True, inline="always")
def bound_values(kin, R, t, out):
    """Every bound's value ``s p_a`` (m; the height for a table's) from the joint frames ``R``, ``t``
    (:func:`forward_kinematics`), written into ``out`` (bounds,)."""
    coord, sign = kin[8], kin[9]
    for b in range(out.shape[0]):
        out[b] = sign[b] * _coordinate(kin, R, t, b, coord[b])


@njit(cache=True, inline="always")
def bound_gradients(kin, R, t, out, grad):
    """Every bound's value (:func:`bound_values`) from the joint frames ``R``, ``t``
    (:func:`forward_kinematics`) into ``out``, and its gradient ``∂(s p_a)/∂q`` (m/rad) into ``grad``
    (bounds, nv): ``s (a_j × (p − o_j))_a`` for the joints j on the point's chain (``a_j`` the world axis,
    ``o_j`` the origin of joint j), 0 elsewhere."""
    parent, axis, qidx, joint, point, coord, sign = kin[0], kin[3], kin[4], kin[5], kin[7], kin[8], kin[9]
    for b in range(out.shape[0]):
        a, s = coord[b], sign[b]
        u, w = (a + 1) % 3, (a + 2) % 3
        p_a, p_u, p_w = (_coordinate(kin, R, t, b, a), _coordinate(kin, R, t, b, u),
                         _coordinate(kin, R, t, b, w))  # fmt: skip
        out[b] = s * p_a
        for k in range(grad.shape[1]):
            grad[b, k] = 0.0
        j = joint[point[b]]
        while j >= 0:  # R[j] a_j is the world axis: the joint's own rotation leaves it
            n_u = R[j, u, 0] * axis[j, 0] + R[j, u, 1] * axis[j, 1] + R[j, u, 2] * axis[j, 2]
            n_w = R[j, w, 0] * axis[j, 0] + R[j, w, 1] * axis[j, 1] + R[j, w, 2] * axis[j, 2]
            grad[b, qidx[j]] = s * (n_u * (p_w - t[j, w]) - n_w * (p_u - t[j, u]))
            j = parent[j]


def acceleration_box(
    arm: RigidBodyArm,
    tau_limits: tuple[np.ndarray, np.ndarray],
    x_limits: tuple[np.ndarray, np.ndarray],
    *,
    samples: int,
    margin: float,
    shape: np.ndarray,
    seed: int = 0,
) -> np.ndarray:
    """The half-widths ``ā = t w`` (rad/s² per joint) of an acceleration box of shape ``w`` whose torques
    ``M(q) a + n(q, q̇)`` stay within ``tau_limits`` over ``x_limits``, *sampled* (module docstring).

    Parameters
    ----------
    arm : RigidBodyArm
        The model.
    tau_limits : (ndarray, ndarray), shapes (nv,), (nv,)
        Lower and upper torque limits, N·m (finite, lower < 0 < upper is not required).
    x_limits : (ndarray, ndarray), shapes (2 nv,), (2 nv,)
        The state box ``[q; q̇]`` (rad, rad/s), finite.
    samples : int
        Number of sampled states (half of them with the rates at the box's vertices).
    margin : float
        The returned box is ``margin`` times the sampled largest one (0 < margin ≤ 1).
    shape : ndarray, shape (nv,)
        ``w`` > 0, rad/s² per unit t (e.g. :func:`authority`).
    seed : int
        Seed of the sample (the box is reproducible).

    Returns
    -------
    ndarray, shape (nv,)
        ā > 0, rad/s².

    Raises
    ------
    ValueError
        If some sampled state needs more than the torque limits just to hold its bias ``n(q, q̇)``
        (no acceleration box is admissible there), or the limits are not finite.
    """
    tau_lo, tau_hi = (np.asarray(v, float) for v in tau_limits)
    x_lo, x_hi = (np.asarray(v, float) for v in x_limits)
    nv = arm.nv
    if not (np.all(np.isfinite(x_lo)) and np.all(np.isfinite(x_hi))):
        raise ValueError("the acceleration box needs finite state limits on every joint angle and rate")
    rng = np.random.default_rng(seed)
    states = rng.uniform(x_lo, x_hi, size=(samples, 2 * nv))
    vertices = rng.random((samples, nv)) < 0.5
    odd = np.arange(samples) % 2 == 1
    states[odd, nv:] = np.where(vertices[odd], x_lo[nv:], x_hi[nv:])
    w = np.asarray(shape, float)
    best = np.inf
    for x in states:
        q, v = x[:nv], x[nv:]
        spread = np.abs(arm.mass_matrix(q)) @ w  # Σ_j |M_ij| w_j per unit t
        n = arm.bias(q, v)
        room = np.minimum(tau_hi - n, n - tau_lo)
        if np.any(room <= 0.0):
            raise ValueError(
                f"at the state {np.round(x, 4).tolist()} the bias torque {np.round(n, 3).tolist()} N·m "
                "already reaches the torque limits: no acceleration box is admissible on this state box"
            )
        best = min(best, float(np.min(room / spread)))
    log.debug("acceleration box: t = %.4g (sampled over %d states), margin %g", best, samples, margin)
    return margin * best * w


class TorqueObserver:
    """The external joint torque on a rigid-body arm, estimated from its motion (module docstring).

    Parameters
    ----------
    arm : RigidBodyArm
        The arm's model.
    dt : float
        The control period, s.
    gain : float
        α in (0, 1]: the low-pass gain per period (1: the last period's residual).
    """

    def __init__(self, arm: RigidBodyArm, dt: float, gain: float) -> None:
        if not 0.0 < gain <= 1.0 or not dt > 0.0:
            raise ValueError(f"observer gain {gain} must be in (0, 1] and dt {dt} > 0 s")
        self._arm, self._dt, self._gain = arm, dt, gain
        self.estimate = np.zeros(arm.nv)
        """``τ̂`` (N·m), the external torque assumed over the next period."""
        self._previous: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # q, q̇, τ sent there

    def reset(self) -> None:
        """Forget the motion so far: the estimate is zero until a state, its torque and the next state
        are known."""
        self.estimate[:] = 0.0
        self._previous = None

    def update(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The estimate (:attr:`estimate`, N·m) after measuring joint angles ``q`` (rad) and rates ``v``
        (rad/s) one period after the last :meth:`issue`."""
        if self._previous is not None:
            q0, v0, tau = self._previous
            residual = self._arm.torque(q0, v0, (v - v0) / self._dt) - tau
            self.estimate += self._gain * (residual - self.estimate)
        return self.estimate

    def issue(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> None:
        """Record the torque ``tau`` (N·m) sent at the state ``q``, ``v`` (applied over the next period)."""
        self._previous = (q.copy(), v.copy(), np.array(tau, dtype=float))


def authority(arm: RigidBodyArm, q: np.ndarray, tau_limits: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Each joint's own acceleration authority at ``q``, ``min(τ_max,j, −τ_min,j) / M_jj(q)`` (rad/s²): the
    shape of the acceleration box (module docstring)."""
    tau_lo, tau_hi = (np.asarray(v, float) for v in tau_limits)
    return np.minimum(tau_hi, -tau_lo) / np.diag(arm.mass_matrix(q))
