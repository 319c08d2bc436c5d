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

**The table rows** (``model.table``, :func:`table_rows`). The filter's state constraints are linear rows
``H x ≤ h`` on ``x = [q; q̇]`` (:mod:`filter.config`); a table is a plane ``z = surface`` in the URDF's base
frame, and the height of a point on the arm, ``z_p(q)`` (forward kinematics), is not linear in q. Each
point's row is the first-order model at the goal, ``z_p(q*) + J_z(q*)(q − q*) ≥ surface + margin`` with
``J_z = ∂z_p/∂q`` (the z row of the point's Jacobian, base-frame axes): *exact on the model* are
``z_p(q*)`` and ``J_z(q*)`` (Pinocchio's kinematics of the URDF, to rounding); *a linearization* is the
row itself, whose error ``z_lin(q) − z_p(q)`` grows with ``|q − q*|`` (quadratically near q*). The row
keeps the real point above the surface only where that error is below ``margin``: the margin is sized
from the error measured over the task's workspace (``configs/arm_push.yaml`` says how), not proved.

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

Pinocchio (the ``pin`` wheel) is imported only when an arm is built: ``import filter`` does not load it.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import numpy as np

__all__ = ["RigidBodyArm", "TorqueObserver", "acceleration_box", "authority", "load_arm", "table_rows"]

log = logging.getLogger(__name__)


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
        upper = self._crba(self.model, self.data, np.asarray(q, float))
        return np.triu(upper) + np.triu(upper, 1).T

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
        """The height of a point fixed on the arm and its gradient at ``q`` (rad).

        Parameters
        ----------
        q : ndarray, shape (nv,)
            Joint angles, rad.
        frame : str
            A frame of the URDF (a link, a joint), e.g. ``lbr_iiwa_link_7``.
        offset : ndarray, shape (3,)
            The point in that frame's axes, from its origin, m.

        Returns
        -------
        z : float
            The point's z in the URDF's base frame, m.
        dz_dq : ndarray, shape (nv,)
            ``∂z/∂q``, m/rad: the z row of the point's linear Jacobian in base-frame axes,
            ``J_v,z + (ω × R r)_z``: ``J_v``, ``ω`` the frame origin's, ``R r`` the offset in base axes.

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
        dz = J[2] + J[3] * r[1] - J[4] * r[0]
        return float(placement.translation[2] + r[2]), np.array(dz)


@functools.cache
def load_arm(urdf: str) -> RigidBodyArm:
    """The arm of the URDF at the resolved path ``urdf``, built once per process (raises as
    :class:`RigidBodyArm`)."""
    return RigidBodyArm(urdf)


def table_rows(
    arm: RigidBodyArm, q_goal: np.ndarray, surface: float, points: list[tuple[str, str, tuple, float]]
) -> list[tuple[str, np.ndarray, float]]:
    """The table's linear state rows (module docstring): per point, ``H x ≤ h`` on ``x = [q; q̇]`` meaning
    ``z_p(q*) + J_z(q*)(q − q*) ≥ surface + margin``.

    Parameters
    ----------
    arm : RigidBodyArm
        The model.
    q_goal : ndarray, shape (nv,)
        The linearization point q* (the goal posture), rad.
    surface : float
        The table surface's z in the URDF's base frame, m.
    points : list of (name, frame, offset, margin)
        The points: a name for messages, a frame of the URDF, the offset in it (m) and the clearance
        the point's linearized height keeps above the surface (m).

    Returns
    -------
    list of (name, row, upper)
        ``row`` (2 nv,) = ``[−J_z(q*), 0]`` (m/rad on q, 0 on q̇) and ``upper`` (m)
        ``= z_p(q*) − J_z(q*) q* − surface − margin``, so that ``row · x ≤ upper``.
    """
    q_goal = np.asarray(q_goal, float)
    rows = []
    for name, frame, offset, margin in points:
        z, dz = arm.point_height(q_goal, frame, np.asarray(offset, float))
        rows.append((name, np.r_[-dz, np.zeros(arm.nv)], float(z - dz @ q_goal - surface - margin)))
    return rows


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
