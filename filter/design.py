"""The filter design of one plant: discrete model, LQR gain, barrier level.

Deviation coordinates ``x̃ = x − x*``, ``ũ = u − u*``. The model ``(A, B)`` is discretized by ZOH
at the control period, the LQR gain comes from the DARE, and the barrier is the LQR value
function's largest admissible level set (see :mod:`filter.barrier`).

**Actuation delay** (``model.delay_steps: d``, :func:`augment_delay`). When the command decided at
step k acts on the plant only from step k + d, the plant ``x̃_{k+1} = A_d x̃_k + B_d ũ_{k−d}`` is not a
function of (x̃_k, ũ_k), but it is one of the augmented state ``z_k = [x̃_k; ũ_{k−d}; …; ũ_{k−1}]`` (the
d commands in flight, oldest first, which the filter knows because it applied them):
``z_{k+1} = A_z z_k + B_z ũ_k`` with ``A_z = [[A_d, B_d, 0 … 0], [0, 0, I, 0 …], …, [0 … 0]]`` (the
oldest slot acts, the others shift up) and ``B_z = [0; …; 0; I]`` (the new command enters the newest
slot). LQR, the level of S and the predictive filter are then designed on ``(A_z, B_z)`` exactly as
for a plant without delay (standard for linear systems with input delay; e.g. Åström & Wittenmark,
*Computer-Controlled Systems*, §2.3): the state limits apply to x̃, the input box to every delayed
slot, and the in-flight commands are weighted like inputs (``R``) in the LQR cost, which keeps
``Q_z`` definite on the slots (a positive LQR decrease rate σ). The stabilizability of ``(A_z, B_z)``
is that of ``(A_d, B_d)``: the added modes are at 0. With d = 0 nothing is augmented.

**Rigid-body arm** (``model: {kind: rigid_body}``, :mod:`filter.dynamics`). LQR, S and the predictive
filter are designed on the arm's exact double integrator in acceleration coordinates (its input a in
rad/s², limited to the sampled acceleration box, weighed by ``R``; the QP metric ``M(q*)ᵀ W M(q*)``, the
torque metric at the goal): that design is :attr:`Design.acceleration`, and the filter runs on it. The
:class:`Design` itself faces the plant: torque limits, ``u* = g(q*)``, torque units, and :meth:`Design.lqr`
and :meth:`Design.step` exact through the rigid-body model (the LQR acceleration as the torque
``M(q) a + n(q, q̇)``; the torque's acceleration held over the period). Its ``A``, ``B``, ``A_d``, ``B_d`` and
``K`` are the linearizations at ``(x*, u*)`` of that model and law (``K = M(q*) K_a − [∂g/∂q, 0]``), for
display and analysis; its ``R`` and ``W`` are the torque metric ``weight``; ``P``, the level, σ and the
eigenvalues are the acceleration design's, which are those of the whole state space (the state is the same).

**State rows** (``state_rows``, ``model.table``: :meth:`filter.config.FilterConfig.state_constraints`). The
linear rows ``H x ≤ h`` on the plant state (zeros on a delayed design's slots) bound the level like the
box does: ``max_{x̃ᵀPx̃ ≤ c} H_i x̃ = √(c H_i P⁻¹ H_iᵀ)``, so S respects row i iff
``c ≤ (h_i − H_i x*)² / (H_i P⁻¹ H_iᵀ)``; the level is ``barrier.margin`` times the smallest of these and
the box's and inputs' bounds (:func:`filter.barrier.admissible_level`), and ``Level.binding`` names a
binding row ``state row <name>``. This is exact for the rows as written.

**A table** (``model.table``, :class:`filter.dynamics.Table`) enters as its points' rows linearized at q*
(the last rows), which S must respect with the margin ``m_S = κ ĉ`` that bounds the linearization's error
over S: ``κ = curvature · λ_max((P⁻¹)_qq)`` (m per unit of V; :mod:`filter.dynamics`) and ĉ the smaller of
the level the box, inputs and other rows admit and the row's own largest level, the root of
``√(c H P⁻¹ Hᵀ) + κ c = room`` (room = ``h − H x*``). The row is stored with ``h − m_S`` and bounds the level
like any row (to at most ĉ), so S ⊂ S_ĉ lies inside ``z_p(q) ≥ floor``; the predictive filter checks its
plans' states with the exact heights (:attr:`Design.table`), and ends them in the larger terminal set of
states in ``S_T = {V ≤ c_T}`` (``c_T``: the level without the table, :attr:`Design.terminal_level`) from
which the LQR law keeps the table until it reaches S (:mod:`filter.plans`). A workspace box
(``model.workspace``) is the same for each of its points' bounds on a coordinate (``s p_a(q) ≥ floor``,
:mod:`filter.dynamics`): its rows follow the table's, and :attr:`Design.table` holds them all.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.linalg import block_diag
from threadpoolctl import threadpool_limits

from .barrier import Level, admissible_level
from .config import FilterConfig, RigidBodyModel, load_config
from .lqr import controllability_rank, discretize, dlqr, spectral_radius

if TYPE_CHECKING:
    from .dynamics import RigidBodyArm, Table

__all__ = ["Design", "augment_delay"]


@dataclass(frozen=True, eq=False)
class Design:
    """The filter design of one plant: discrete model, LQR gain, barrier level (arrays read-only).

    Units are the config's: states in their channels' units (e.g. m, m/s, rad, rad/s), inputs in
    theirs (N, N·m); ``dt`` in s. Deviation coordinates ``x̃ = x − x*``, ``ũ = u − u*``.

    ``n`` is the size of the design's state: the plant's own ``n_plant`` states, followed (with an
    actuation delay of ``delay_steps = d`` periods) by the ``d`` commands in flight, oldest first
    (module docstring): ``n = n_plant + d m``. Every array below but ``A`` and ``B`` is on that model.

    Attributes
    ----------
    A, B : ndarray, shapes (n_plant, n_plant), (n_plant, m)
        The plant's continuous linearization at ``(x*, u*)``.
    A_d, B_d : ndarray, shapes (n, n), (n, m)
        The zero-order-hold discretization at ``dt`` (augmented by the delay, :func:`augment_delay`).
    Q, R, W : ndarray, shapes (n, n), (m, m), (m, m)
        LQR weights (``Q`` with ``R`` on every delayed slot) and the projection's metric.
    K : ndarray, shape (m, n)
        The discrete LQR gain; the law is ``u = clip(u* − K x̃)``.
    P : ndarray, shape (n, n)
        The DARE solution; ``V(x) = x̃ᵀPx̃``.
    eigenvalues : ndarray, shape (n,)
        Of ``A_d − B_d K`` (``|λ| < 1``).
    x_goal, u_goal : ndarray, shapes (n,), (m,)
        The goal configuration x* (then u* in every delayed slot) and its equilibrium input u*.
    u_min, u_max, x_min, x_max : ndarray
        Input and state limits (``±inf`` where unbounded; the input box on every delayed slot).
    state_rows, state_upper : ndarray, shapes (r, n), (r,)
        The linear state rows ``H x ≤ h`` in absolute units (module docstring), zero on delayed slots.
    state_row_names : tuple of str
        Their names (``table <point>`` for a table's, ``workspace <point> <axis> <op> <bound>`` for a
        workspace box's).
    delay_steps : int
        The actuation delay d, in control periods.
    acceleration : Design or None
        A rigid-body arm's design in acceleration coordinates, which the filter runs on (module
        docstring); None for other models.
    dynamics : RigidBodyArm or None
        A rigid-body arm's model (torque ↔ acceleration, :mod:`filter.dynamics`); None for other models.
    table : Table or None
        A rigid-body arm's bounds on points, the table's and the workspace box's (the last state rows, module
        docstring), or None.
    terminal_level : float
        The predictive filter's terminal level ``c_T ≥ c``: with a table, the level the box, inputs and
        other rows admit (module docstring); without one, ``level.c``.
    level : Level
        The barrier level ``c`` of ``S = {V ≤ c}`` and the limit that binds it.
    decrease_rate : float
        σ: ``V(x⁺) ≤ (1 − σ)V(x)`` under the LQR law in S.
    evaluation_error : float
        Bound on the condition's rounding error on S, relative to ``c``.

    Build it with :meth:`from_config` or :meth:`load` (no solver and no kernels are set up).
    """

    plant: str
    dt: float
    A: np.ndarray
    B: np.ndarray
    A_d: np.ndarray
    B_d: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    W: np.ndarray
    K: np.ndarray
    P: np.ndarray
    eigenvalues: np.ndarray
    ctrb_rank: int
    x_goal: np.ndarray
    u_goal: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    x_min: np.ndarray
    x_max: np.ndarray
    state_rows: np.ndarray
    state_upper: np.ndarray
    state_row_names: tuple[str, ...]
    level: Level
    decrease_rate: float
    evaluation_error: float
    """Bound on the rounding error of the barrier condition on S, relative to c (:func:`evaluation_error`)."""
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]
    delay_steps: int = 0
    acceleration: Design | None = None
    dynamics: RigidBodyArm | None = None
    table: Table | None = None
    terminal_level: float = math.nan

    @classmethod
    @threadpool_limits.wrap(limits=1, user_api="blas")
    def from_config(cls, cfg: FilterConfig) -> Design:
        """Design the LQR barrier filter of ``cfg``.

        The design runs on one BLAS thread, so that it is the same to the last bit whatever the machine's
        thread count and wherever it runs (a sidecar, a bench worker, a notebook): a multithreaded BLAS
        splits the Riccati solution's products differently and rounds differently (measured on the arm:
        ``K`` 1.0e-10, ``P`` 7.2e-10 apart between 1 and 2 OpenBLAS threads), which a closed loop with an
        actuation delay amplified to 3e-5 N·m between the in-process filter and the sidecar.

        Parameters
        ----------
        cfg : FilterConfig
            A validated plant configuration (:func:`filter.config.load_config`).

        Returns
        -------
        Design

        Raises
        ------
        ValueError
            If the design is not sound: an unstabilizable pair, a robustness band δ ≥ min(γ, σ), or a
            condition that cannot be evaluated to the accuracy the band needs.
        """
        if isinstance(cfg.model, RigidBodyModel):
            return _rigid_body_design(cfg)
        A, B = cfg.matrices()
        Q, R, W = cfg.weights()
        A_d, B_d = discretize(A, B, cfg.dt)
        x_goal, u_goal = np.array(cfg.x_goal, float), np.array(cfg.u_goal, float)
        u_min, u_max = cfg.input_limits.arrays()
        n = len(x_goal)
        x_min, x_max = (
            cfg.state_limits.arrays() if cfg.state_limits else (np.full(n, -np.inf), np.full(n, np.inf))
        )
        state_names = [c.name for c in cfg.states]
        state_units = [c.unit for c in cfg.states]
        rows = cfg.state_constraints()
        H = np.array([r for _, r, _ in rows], float).reshape(len(rows), n)
        h = np.array([u for _, _, u in rows], float)
        d = cfg.delay_steps
        if d:
            A_d, B_d = augment_delay(A_d, B_d, d)
            Q = block_diag(Q, *[R] * d)
            x_goal = np.concatenate([x_goal, np.tile(u_goal, d)])
            x_min, x_max = (
                np.concatenate([x_min, np.tile(u_min, d)]),
                np.concatenate([x_max, np.tile(u_max, d)]),
            )
            H = np.hstack([H, np.zeros((len(rows), d * len(u_goal)))])
            state_names += [f"{c.name}[k-{d - i}]" for i in range(d) for c in cfg.inputs]
            state_units += [c.unit for _ in range(d) for c in cfg.inputs]
        K, P, eig = dlqr(A_d, B_d, Q, R)
        L_inv = np.linalg.inv(np.linalg.cholesky(P))
        sigma = float(np.linalg.eigvalsh(L_inv @ (Q + K.T @ R @ K) @ L_inv.T).min())
        delta, gamma = cfg.barrier.robustness, cfg.barrier.gamma
        if delta >= min(gamma, sigma):
            raise ValueError(
                f"barrier.robustness = {delta} must be below min(gamma, sigma) = {min(gamma, sigma):.6g}: "
                f"beyond it the LQR command no longer satisfies the condition (sigma = {sigma:.6g} is the "
                "LQR's guaranteed decrease of V per step, relative to V)"
            )
        P = (P + P.T) / 2
        level = admissible_level(
            P,
            K,
            x_goal=x_goal,
            u_goal=u_goal,
            x_limits=(x_min, x_max),
            u_limits=(u_min, u_max),
            margin=cfg.barrier.margin,
            state_names=state_names,
            input_names=[c.name for c in cfg.inputs],
        )
        level = _row_level(level, P, H, h - H @ x_goal, [name for name, _, _ in rows])
        error = evaluation_error(A_d, B_d, P, level.c, u_min - u_goal, u_max - u_goal)
        if error > delta:
            raise ValueError(
                f"the barrier condition cannot be evaluated to the accuracy the design needs: its rounding "
                f"error on S can reach {error:.3g}·c (|A_d| up to {np.abs(A_d).max():.3g}, cond(P) = "
                f"{np.linalg.cond(P):.3g}, c = {level.c:.3g}), above the band barrier.robustness = "
                f"{delta:g} that must absorb it; raise barrier.robustness above it, or rescale the plant"
            )
        return cls(
            plant=cfg.plant,
            dt=cfg.dt,
            **{k: _frozen(v) for k, v in dict(A=A, B=B, A_d=A_d, B_d=B_d, Q=Q, R=R, W=W, K=K, P=P).items()},
            eigenvalues=eig,
            ctrb_rank=controllability_rank(A_d, B_d),
            x_goal=_frozen(x_goal),
            u_goal=_frozen(u_goal),
            u_min=_frozen(u_min),
            u_max=_frozen(u_max),
            x_min=_frozen(x_min),
            x_max=_frozen(x_max),
            state_rows=_frozen(H),
            state_upper=_frozen(h),
            state_row_names=tuple(name for name, _, _ in rows),
            level=level,
            terminal_level=level.c,
            decrease_rate=sigma,
            evaluation_error=error,
            state_names=tuple(state_names),
            state_units=tuple(state_units),
            **_input_channels(cfg),
            delay_steps=d,
        )

    @classmethod
    def load(cls, path: str | Path) -> Design:
        """The design of the YAML config at ``path``, without building a filter (no solver, no kernels)."""
        return cls.from_config(load_config(path))

    @property
    def n(self) -> int:
        """Size of the design's state: the plant's states and the delayed commands."""
        return self.A_d.shape[0]

    @property
    def n_plant(self) -> int:
        """The plant's own number of states (the measured ones; ``n`` without the delayed slots)."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def spectral_radius(self) -> float:
        return spectral_radius(self.eigenvalues)

    def lqr(self, x: np.ndarray) -> np.ndarray:
        """Saturated LQR command ``clip(u* − K (x − x*), u_min, u_max)`` in input units; for a rigid-body
        arm the acceleration design's command as a torque, ``clip(M(q) a_lqr + n(q, q̇))`` (N·m)."""
        if self.dynamics is not None:
            x = np.asarray(x, dtype=float)
            n = self.m
            u = self.dynamics.torque(x[:n], x[n:], self.acceleration.lqr(x))
        else:
            u = self.u_goal - self.K.dot(np.asarray(x, dtype=float) - self.x_goal)
        return np.minimum(np.maximum(u, self.u_min), self.u_max)

    def value(self, x: np.ndarray) -> float:
        """``V(x) = x̃ᵀ P x̃``."""
        e = np.asarray(x, dtype=float) - self.x_goal
        return float(e @ self.P @ e)

    def barrier(self, x: np.ndarray) -> float:
        """``h(x) = c − V(x)``: non-negative inside the safe set S."""
        return self.level.c - self.value(x)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step of the discrete model: ``x*  + A_d x̃ + B_d ũ``; for a rigid-body arm the torque's
        acceleration ``M(q)⁻¹(u − n(q, q̇))`` held over the period (exact on the model)."""
        if self.dynamics is not None:
            x, n = np.asarray(x, dtype=float), self.m
            return self.acceleration.step(x, self.dynamics.acceleration(x[:n], x[n:], np.asarray(u, float)))
        return (
            self.x_goal
            + self.A_d @ (np.asarray(x, float) - self.x_goal)
            + self.B_d @ (np.asarray(u, float) - self.u_goal)
        )

    def to_dict(self) -> dict:
        """The design as JSON-able data. ``eigenvalues`` are ``[re, im]`` pairs of ``A_d − B_d K``."""
        return {
            "plant": self.plant,
            "dt": self.dt,
            "n": self.n,
            "n_plant": self.n_plant,
            "delay_steps": self.delay_steps,
            "states": [
                {"name": n, "unit": u} for n, u in zip(self.state_names, self.state_units, strict=True)
            ],
            "inputs": [
                {"name": n, "unit": u} for n, u in zip(self.input_names, self.input_units, strict=True)
            ],
            "x_goal": self.x_goal.tolist(),
            "state_rows": [
                {"name": name, "row": row.tolist(), "upper": float(upper)}
                for name, row, upper in zip(
                    self.state_row_names, self.state_rows, self.state_upper, strict=True
                )
            ],
            "u_goal": self.u_goal.tolist(),
            "u_min": self.u_min.tolist(),
            "u_max": self.u_max.tolist(),
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "A_d": self.A_d.tolist(),
            "B_d": self.B_d.tolist(),
            "Q": self.Q.tolist(),
            "R": self.R.tolist(),
            "K": self.K.tolist(),
            "P": self.P.tolist(),
            "eigenvalues": [[float(z.real), float(z.imag)] for z in self.eigenvalues],
            "spectral_radius": self.spectral_radius,
            "ctrb_rank": self.ctrb_rank,
            "level": self.level.c,
            "level_max": self.level.c_max,
            "terminal_level": self.terminal_level,
            "binding": self.level.binding,
            "decrease_rate": self.decrease_rate,
            "evaluation_error": self.evaluation_error,
            **({"acceleration": self.acceleration.to_dict()} if self.acceleration is not None else {}),
        }


def _rigid_body_design(cfg: FilterConfig) -> Design:
    """The design of a ``rigid_body`` config (module docstring): the acceleration design, and the
    plant-facing design around it."""
    from .dynamics import load_arm

    arm = load_arm(cfg.model.path)
    nv = arm.nv
    x_goal = np.array(cfg.x_goal, float)
    q_goal = x_goal[:nv]
    tau_lo, tau_hi = cfg.input_limits.arrays()
    x_lo, x_hi = cfg.state_limits.arrays()
    a_bar = np.array(_acceleration_box(
        cfg.model.path, tuple(tau_lo), tuple(tau_hi), tuple(x_lo), tuple(x_hi), tuple(q_goal),
        cfg.model.samples, cfg.model.box_margin,
    ))  # fmt: skip
    Q, _, W = cfg.weights()
    M_goal = arm.mass_matrix(q_goal)
    A_a, B_a = cfg.matrices()
    rows = cfg.state_constraints()

    def design(rows: list[tuple[str, np.ndarray, float]]) -> Design:
        inner = FilterConfig.model_validate(
            {
                **cfg.model_dump(exclude=_PLANT_FACING),
                "model": {"kind": "matrices", "A": A_a.tolist(), "B": B_a.tolist()},
                "inputs": [{"name": f"{c.name}_ddot", "unit": f"{c.unit}/s^2"} for c in cfg.states[:nv]],
                "u_goal": [0.0] * nv,
                "input_limits": {"lower": (-a_bar).tolist(), "upper": a_bar.tolist()},
                "weight": (M_goal.T @ W @ M_goal).tolist(),
                "state_rows": [
                    {"name": name, "row": row.tolist(), "upper": upper} for name, row, upper in rows
                ],
            }
        )
        return Design.from_config(inner)

    bounds = cfg.point_bounds()
    if not bounds:
        acc = design(rows)
    else:
        from .dynamics import Table

        kin = Table(arm, [(frame, np.array(offset), a, sign, f) for _, frame, offset, a, sign, f in bounds])
        k = len(rows) - len(bounds)
        free = design(rows[:k])  # P, and the level without the table
        rows = rows[:k] + _table_margins(free, kin, rows[k:])
        acc = replace(design(rows), table=kin, terminal_level=free.level.c)
    A, B = arm.linearization(q_goal)
    A_d, B_d = discretize(A, B, cfg.dt)
    K = M_goal @ acc.K - np.hstack([arm.gravity_stiffness(q_goal), np.zeros((nv, nv))])
    plant_facing = dict(
        A=A, B=B, A_d=A_d, B_d=B_d, Q=Q, R=W, W=W, K=K, u_goal=cfg.u_goal, u_min=tau_lo, u_max=tau_hi
    )
    return Design(
        plant=cfg.plant,
        dt=cfg.dt,
        **{k: _frozen(v) for k, v in plant_facing.items()},
        **{k: getattr(acc, k) for k in _STATE_SIDE},
        **_input_channels(cfg),
        acceleration=acc,
        dynamics=arm,
        table=acc.table,
        terminal_level=acc.terminal_level,
    )


def _table_margins(d: Design, table: Table, rows: list[tuple[str, np.ndarray, float]]) -> list[tuple]:
    """The table's rows at q* with the margin ``m_S`` of S subtracted (module docstring), for the design ``d``
    without them (its P; its level, unlowered by the margin factor, that the other limits admit)."""
    P_inv = np.linalg.inv(d.P)
    nv = len(table.kinematics[4])
    kappa = table.curvature * float(np.linalg.eigvalsh(P_inv[:nv, :nv]).max())
    out = []
    for (name, row, upper), k in zip(rows, kappa, strict=True):
        a = float(row @ P_inv[: len(row), : len(row)] @ row)
        room = upper - float(row @ d.x_goal[: len(row)])
        s = 2.0 * room / (math.sqrt(a) + math.sqrt(a + 4.0 * k * room))  # √c: √(c a) + κ c = room
        out.append((name, row, upper - k * min(d.level.c_max, s * s)))
    return out


_PLANT_FACING = {"model", "source", "service", "inputs", "input_limits", "weight", "u_goal", "state_rows"}
"""The config keys a rigid-body arm's acceleration design replaces (or does not need)."""
_STATE_SIDE = (
    "P", "eigenvalues", "ctrb_rank", "x_goal", "x_min", "x_max", "state_rows", "state_upper",
    "state_row_names", "level", "decrease_rate", "evaluation_error", "state_names", "state_units",
)  # fmt: skip
"""The fields a rigid-body arm's design takes from its acceleration design: those of the state, which is
the same in both (module docstring)."""


def _input_channels(cfg: FilterConfig) -> dict[str, tuple[str, ...]]:
    """``input_names`` and ``input_units`` of ``cfg``'s inputs (the plant's: torques for an arm)."""
    return {
        "input_names": tuple(c.name for c in cfg.inputs),
        "input_units": tuple(c.unit for c in cfg.inputs),
    }


def _row_level(level: Level, P: np.ndarray, H: np.ndarray, room: np.ndarray, names: list[str]) -> Level:
    """``level`` lowered where a state row binds (module docstring).

    Parameters
    ----------
    level : Level
        The level the box and the inputs admit (:func:`filter.barrier.admissible_level`).
    P : ndarray, shape (n, n)
        The barrier's quadratic form.
    H : ndarray, shape (r, n)
        The state rows, absolute units (``H x ≤ h``).
    room : ndarray, shape (r,)
        ``h − H x*`` (> 0: the goal satisfies each row strictly), in each row's unit.
    names : list of str
        The rows' names, for ``Level.binding``.

    Returns
    -------
    Level
        ``c_max = min(level.c_max, minᵢ roomᵢ² / (Hᵢ P⁻¹ Hᵢᵀ))``, ``c = level.margin · c_max``.
    """
    P_inv = np.linalg.inv(P)
    bounds = [
        (b**2 / float(row @ P_inv @ row), f"state row {name}")
        for row, b, name in zip(H, room, names, strict=True)
    ]
    c_max, binding = min([(level.c_max, level.binding), *bounds])
    return Level(c=float(level.margin * c_max), c_max=float(c_max), margin=level.margin, binding=binding)


@functools.cache
def _acceleration_box(urdf: str, tau_lo, tau_hi, x_lo, x_hi, q_goal, samples: int, margin: float) -> tuple:
    """:func:`filter.dynamics.acceleration_box` of the shape :func:`filter.dynamics.authority` at q*, once
    per process and argument set (it samples for ~1 s)."""
    from .dynamics import acceleration_box, authority, load_arm

    arm, tau = load_arm(urdf), (np.array(tau_lo), np.array(tau_hi))
    box = acceleration_box(
        arm, tau, (np.array(x_lo), np.array(x_hi)), samples=samples, margin=margin,
        shape=authority(arm, np.array(q_goal), tau),
    )  # fmt: skip
    return tuple(box.tolist())


def augment_delay(A_d: np.ndarray, B_d: np.ndarray, delay_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The discrete model with ``delay_steps`` periods of actuation delay, on the augmented state.

    Parameters
    ----------
    A_d, B_d : ndarray, shapes (n, n), (n, m)
        The plant's discrete model (deviation coordinates, the control period's units).
    delay_steps : int
        d ≥ 1: the command decided at step k acts on the plant during period k + d.

    Returns
    -------
    A_z, B_z : ndarray, shapes (n + d m, n + d m), (n + d m, m)
        The model of ``z = [x̃; ũ_{k−d}; …; ũ_{k−1}]`` (module docstring): ``z⁺ = A_z z + B_z ũ_k``.
    """
    n, m = B_d.shape
    nz = n + delay_steps * m
    A_z, B_z = np.zeros((nz, nz)), np.zeros((nz, m))
    A_z[:n, :n], A_z[:n, n : n + m] = A_d, B_d
    A_z[n : nz - m, n + m :] = np.eye((delay_steps - 1) * m)
    B_z[nz - m :] = np.eye(m)
    return A_z, B_z


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def evaluation_error(
    A_d: np.ndarray, B_d: np.ndarray, P: np.ndarray, c: float, du_min: np.ndarray, du_max: np.ndarray
) -> float:
    """A bound on the rounding error, relative to ``c``, of the one-step condition as the kernels
    evaluate it: the quadratic form ``zᵀMz`` with ``z = [x̃; ũ]``, ``M = [A_d B_d]ᵀP[A_d B_d]``, over
    ``x̃ ∈ S`` and ``ũ`` in the input box.

    A dot-product evaluation of ``zᵀMz`` errs by at most ``(n + m) ε |z|ᵀ|M||z|`` (ε the unit roundoff;
    Higham, *Accuracy and Stability of Numerical Algorithms*, §3.1), and ``|z|ᵀ|M||z| ≤ ‖|M|‖₂ ‖z‖²``
    with ``‖z‖² ≤ c / λ_min(P) + ‖ũ‖²_max``.

    Parameters
    ----------
    A_d, B_d : ndarray, shapes (n, n), (n, m)
        The discrete model.
    P : ndarray, shape (n, n)
        The Riccati solution (symmetric positive definite).
    c : float
        The barrier level, in units of ``V``.
    du_min, du_max : ndarray, shape (m,)
        The input box in deviation coordinates, input units.

    Returns
    -------
    float
        The bound, as a fraction of ``c``.
    """
    AB = np.hstack([A_d, B_d])
    M = AB.T @ P @ AB
    du = np.maximum(np.abs(du_min), np.abs(du_max))
    z2 = c / float(np.linalg.eigvalsh(P).min()) + float(du @ du)
    return float((AB.shape[1]) * np.finfo(float).eps * np.linalg.norm(np.abs(M), 2) * z2 / c)
