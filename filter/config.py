"""The filter configuration: one YAML file per plant, validated by pydantic at load.

A bad file is refused with :class:`ConfigError`, whose message names the field, the value and
the reason. Units: ``dt`` in seconds; every state and input channel declares its own unit, and
limits, goals and weights are in those units.

**State constraints.** Besides the box ``state_limits``, ``state_rows`` are general linear rows
``row · x ≤ upper`` on the plant state in absolute units (``row`` one coefficient per state, ``upper``
in the row's own unit); a rigid-body arm's ``model.table`` generates one row per listed point at load, and
its ``model.workspace`` one per point and bound of a box (:func:`filter.dynamics.table_rows`: the height, or
the coordinate, linearized at the goal, which S respects; the predictive filter checks the exact
coordinates, :mod:`filter.design`). The goal must satisfy
every row strictly. :meth:`FilterConfig.state_constraints` lists them all; the filter honours them
wherever it honours the box (:mod:`filter.design`, :mod:`filter.predictive`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .lqr import check_stabilizable_detectable, check_weight, discretize

__all__ = [
    "BarrierConfig",
    "Channel",
    "ConfigError",
    "FallbackConfig",
    "FilterConfig",
    "RigidBodyModel",
    "StateRow",
    "TableBlock",
    "load_config",
]


_MAX_GROWTH = 1e6  # largest |A_d| entry accepted: beyond it the per-step arithmetic loses its digits


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Channel(_Strict):
    """One state or input channel: its name and physical unit (e.g. ``rad/s``)."""

    name: str = Field(min_length=1)
    unit: str = Field(min_length=1)


class _ModelBlock(_Strict):
    """What every model kind has besides its matrices: the actuation delay (:mod:`filter.design`)."""

    delay_steps: int = Field(
        default=0,
        ge=0,
        le=50,
        description="control periods between deciding a command and its acting on the plant (0: none)",
    )


class CartPoleModel(_ModelBlock):
    """Analytic cart-pole about the upright (rigid pole with inertia, force on the cart).

    ``D = (M + m)(I + m l²) − (m l)²``; ``A[1,2] = −(m l)² g / D``, ``A[3,2] = (M + m) m g l / D``,
    ``B[1] = (I + m l²) / D``, ``B[3] = −m l / D`` for the state ``[x, ẋ, θ, θ̇]`` with θ = 0 upright
    and positive θ tipping the pole toward +x.
    """

    kind: Literal["cartpole"]
    cart_mass: float = Field(gt=0, description="kg")
    pole_mass: float = Field(gt=0, description="kg")
    pole_com: float = Field(gt=0, description="hinge to pole centre of mass, m")
    pole_inertia: float = Field(ge=0, description="pole inertia about its centre of mass, kg·m²")
    gravity: float = Field(default=9.81, gt=0, description="m/s²")

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        M, m, l, I, g = self.cart_mass, self.pole_mass, self.pole_com, self.pole_inertia, self.gravity
        D = (M + m) * (I + m * l**2) - (m * l) ** 2
        A = np.zeros((4, 4))
        A[0, 1] = A[2, 3] = 1.0
        A[1, 2] = -((m * l) ** 2) * g / D
        A[3, 2] = (M + m) * m * g * l / D
        B = np.array([[0.0], [(I + m * l**2) / D], [0.0], [-m * l / D]])
        return A, B


class MatrixModel(_ModelBlock):
    """Explicit continuous-time linearization ``ẋ̃ = A x̃ + B ũ``."""

    kind: Literal["matrices"]
    A: list[list[float]]
    B: list[list[float]]

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.A, dtype=float), np.array(self.B, dtype=float)


class FileModel(_ModelBlock):
    """A model artifact written by another tool (e.g. ``sim.linearize``): JSON with continuous
    ``A``, ``B`` and optionally ``x_goal``, ``u_goal``. The path is relative to the YAML file."""

    kind: Literal["file"]
    path: str
    data: dict[str, Any] = Field(default_factory=dict, exclude=True)

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.data["A"], dtype=float), np.array(self.data["B"], dtype=float)


class TablePoint(_Strict):
    """A point on the arm whose height the table row keeps above the surface: a URDF frame and an offset."""

    name: str = Field(min_length=1)
    frame: str = Field(min_length=1, description="a frame (link or joint) of the URDF")
    offset: list[float] = Field(
        default=[0.0, 0.0, 0.0], min_length=3, max_length=3, description="the point in the frame's axes, m"
    )
    clearance: float = Field(
        default=0.0, ge=0, description="how far the arm's surface reaches below the point, m (geometry)"
    )


class TableBlock(_Strict):
    """A table under a rigid-body arm: the plane ``z = height`` of the URDF's base frame, and the points
    kept ``margin`` plus their own ``clearance`` above it, by their exact heights at every predicted state
    (:mod:`filter.dynamics`; S by its row at q* with the margin of its linearization error, computed)."""

    height: float = Field(default=0.0, description="the surface's z in the URDF's base frame, m")
    margin: float = Field(
        default=0.0,
        ge=0,
        description="height kept free above the surface besides each clearance (model error), m",
    )
    points: list[TablePoint] = Field(min_length=1)


class WorkspaceBlock(_Strict):
    """A box of the URDF's base frame that points of a rigid-body arm stay in: per coordinate (x, y, z) a
    lower and an upper bound (m; null: none), each point kept ``margin`` plus its own ``clearance`` inside
    it, by its exact coordinates at every predicted state (as the table's heights, :mod:`filter.dynamics`)."""

    points: list[TablePoint] = Field(min_length=1)
    lower: list[float | None] = Field(min_length=3, max_length=3, description="x, y, z lower bounds, m")
    upper: list[float | None] = Field(min_length=3, max_length=3, description="x, y, z upper bounds, m")
    margin: float = Field(default=0.0, ge=0, description="kept free inside the box besides each clearance, m")

    @model_validator(mode="after")
    def _check(self) -> WorkspaceBlock:
        if all(v is None for v in (*self.lower, *self.upper)):
            raise ValueError("lower and upper give no bound")
        for a, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=True)):
            if lo is not None and hi is not None and not lo < hi:
                raise ValueError(f"lower[{a}] = {lo} must be below upper[{a}] = {hi} (m)")
        return self


class RigidBodyModel(_ModelBlock):
    """A fixed-base arm's rigid-body model from a URDF (path relative to the YAML file), designed in
    acceleration coordinates (:mod:`filter.dynamics`): the model is the double integrator
    ``q̈ = a`` on the states ``[q1 … q_nv, q̇1 … q̇_nv]`` (joint angles, then rates, in the URDF's joint
    order), whose input is the joint acceleration a (rad/s²). ``R`` weighs that acceleration
    ((rad/s²)⁻²); ``weight`` (required) is the metric of the torque commands ((N·m)⁻²), and
    ``input_limits`` are the torque limits (N·m). ``u_goal`` defaults to ``g(q*)``.
    """

    kind: Literal["rigid_body"]
    urdf: str = Field(min_length=1)
    samples: int = Field(
        default=20000, ge=100, le=1_000_000, description="states sampled to size the acceleration box"
    )
    box_margin: float = Field(
        default=0.9, gt=0, le=1, description="the acceleration box as a fraction of the sampled largest one"
    )
    table: TableBlock | None = Field(default=None, description="a table under the arm: generated state rows")
    workspace: WorkspaceBlock | None = Field(
        default=None, description="a box the arm's points stay in: generated state rows"
    )
    observer: float | None = Field(
        default=None,
        gt=0,
        le=1,
        description="gain per period of the external-torque observer (filter.dynamics.TorqueObserver)",
    )
    path: str = Field(default="", exclude=True, description="the URDF's resolved path")
    nv: int = Field(default=0, exclude=True, description="the URDF's number of joints")

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.nv
        A = np.zeros((2 * n, 2 * n))
        A[:n, n:] = np.eye(n)
        return A, np.vstack([np.zeros((n, n)), np.eye(n)])


Model = Annotated[CartPoleModel | MatrixModel | FileModel | RigidBodyModel, Field(discriminator="kind")]


class Bryson(_Strict):
    """Bryson's rule: weight ``1 / max²`` per channel, from the largest acceptable deviation."""

    bryson: list[Annotated[float, Field(gt=0)]]

    def matrix(self) -> np.ndarray:
        return np.diag(1.0 / np.square(self.bryson))


Weight = Bryson | list[list[float]] | list[float]


def _weight_matrix(w: Weight) -> np.ndarray:
    if isinstance(w, Bryson):
        return w.matrix()
    a = np.array(w, dtype=float)
    return np.diag(a) if a.ndim == 1 else a


class Limits(_Strict):
    """Box limits ``lower ≤ v ≤ upper`` per channel; ``null`` means unbounded on that side."""

    lower: list[float | None]
    upper: list[float | None]

    @model_validator(mode="after")
    def _ordered(self) -> Limits:
        if len(self.lower) != len(self.upper):
            raise ValueError(f"lower has {len(self.lower)} entries but upper has {len(self.upper)}")
        for i, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=True)):
            if lo is not None and hi is not None and not lo < hi:
                raise ValueError(f"channel {i}: lower {lo} is not below upper {hi}")
        return self

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.array([-np.inf if v is None else v for v in self.lower], dtype=float)
        hi = np.array([np.inf if v is None else v for v in self.upper], dtype=float)
        return lo, hi


class StateRow(_Strict):
    """One linear state constraint ``row · x ≤ upper`` on the plant state, absolute units."""

    name: str = Field(min_length=1)
    row: list[float] = Field(
        min_length=1, description="one coefficient per state, upper's unit per state unit"
    )
    upper: float

    @model_validator(mode="after")
    def _finite(self) -> StateRow:
        if not (np.all(np.isfinite(self.row)) and math.isfinite(self.upper)):
            raise ValueError(f"row {self.row} and upper {self.upper} must be finite")
        if not np.any(np.array(self.row) != 0.0):
            raise ValueError("row has no non-zero coefficient")
        return self


class BarrierConfig(_Strict):
    """Discrete CBF ``h(x⁺) ≥ (1 − γ) h(x) + δc`` on the level set ``{x̃ᵀPx̃ ≤ c = margin · c_max}``."""

    gamma: float = Field(default=0.2, gt=0, le=1, description="decay rate per step, 0 < γ ≤ 1")
    margin: float = Field(default=0.95, gt=0, le=1, description="fraction of the largest admissible level")
    robustness: float = Field(
        default=1e-6,
        ge=0,
        lt=1,
        description="δ: demand h(x⁺) ≥ (1 − γ)h(x) + δc; must be < min(γ, σ) and above the rounding error",
    )
    refinements: int = Field(
        default=12, ge=1, le=50, description="max SQP iterations (QP solves) per projected step"
    )
    rate_limit: list[Annotated[float, Field(gt=0)]] | None = Field(
        default=None, description="optional |u_k − u_(k−1)| bound per input, input units per step"
    )
    horizon: int = Field(
        default=0, ge=0, le=400, description="predictive filter's free inputs N (0: the one-step filter only)"
    )
    hold: int = Field(
        default=1, ge=1, le=100, description="control periods each planned input after the first is held"
    )
    tightening: float = Field(
        default=0.0,
        ge=0,
        lt=0.5,
        description="predictive plans keep each state this fraction of its half-range inside its limits",
    )
    qp_every_period: bool = Field(
        default=True,
        description=(
            "the planning QP constrains every control-period state of a plan (false: only the last state "
            "of each held input, 1/hold of the rows; every plan is verified on every state either way)"
        ),
    )
    predictive_inside: bool = Field(
        default=False,
        description=(
            "the predictive engine decides inside S too, and a command passes if it verifies followed by the "
            "backup's tail or by saturated LQR (false: inside S the one-step condition, which keeps V below "
            "(1 - robustness/gamma) c, decides)"
        ),
    )


class FallbackConfig(_Strict):
    """When the policy is not trusted: deviation threshold and hysteresis."""

    threshold: float = Field(gt=0, description="max ||u_pi − u_lqr||_W (W = R unless weight is set)")
    hysteresis: int = Field(default=10, ge=0, description="consecutive acceptable steps to leave fallback")


class FilterConfig(_Strict):
    """A whole plant configuration (see ``configs/cartpole.yaml`` for a commented example)."""

    plant: str = Field(min_length=1)
    dt: float = Field(gt=0, description="control period, s")
    states: list[Channel] = Field(min_length=1)
    inputs: list[Channel] = Field(min_length=1)
    model: Model
    x_goal: list[float] | None = None
    u_goal: list[float] | None = None
    Q: Weight
    R: Weight
    weight: Weight | None = Field(default=None, description="QP metric W; defaults to R")
    input_limits: Limits
    state_limits: Limits | None = None
    state_rows: list[StateRow] = Field(
        default_factory=list, description="linear state constraints row · x <= upper (module docstring)"
    )
    barrier: BarrierConfig = BarrierConfig()
    fallback: FallbackConfig
    service: dict[str, Any] | None = Field(
        default=None,
        description="the sidecar's block, validated by filter.sidecar.config (in-process: unused)",
    )
    source: str | None = Field(default=None, exclude=True, description="the file it was loaded from")

    @model_validator(mode="before")
    @classmethod
    def _read_urdf(cls, raw: Any) -> Any:
        """Read a ``model: {kind: rigid_body}`` URDF (path relative to the YAML file, else to the working
        directory): its joint count, and ``u_goal = g(q*)`` when the YAML leaves it out."""
        model = raw.get("model") if isinstance(raw, dict) else None
        is_arm = isinstance(model, dict) and model.get("kind") == "rigid_body"
        if not (is_arm and isinstance(model.get("urdf"), str)):
            return raw
        from .dynamics import load_arm

        base = Path(raw["source"]).parent if raw.get("source") else Path.cwd()
        path = (base / model["urdf"]).resolve()
        try:
            arm = load_arm(str(path))
        except ValueError as e:
            raise ValueError(f"model.urdf: {e}") from None
        raw = {**raw, "model": {**model, "path": str(path), "nv": arm.nv}}
        goal = raw.get("x_goal")
        if raw.get("u_goal") is None and isinstance(goal, list) and len(goal) == 2 * arm.nv:
            try:
                raw["u_goal"] = arm.gravity(np.array(goal[: arm.nv], dtype=float)).tolist()
            except (TypeError, ValueError):
                pass  # a malformed x_goal is reported by its own check
        return raw

    @model_validator(mode="before")
    @classmethod
    def _read_model_file(cls, raw: Any) -> Any:
        """Read a ``model: {kind: file}`` artifact (path relative to the YAML file, else to the working
        directory) and take from it the goals the YAML leaves out."""
        model = raw.get("model") if isinstance(raw, dict) else None
        is_file = isinstance(model, dict) and model.get("kind") == "file"
        if not is_file or not isinstance(model.get("path"), str):
            return raw
        base = Path(raw["source"]).parent if raw.get("source") else Path.cwd()
        path = (base / model["path"]).resolve()
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"model.path: cannot read model file {path}: {e}") from e
        missing = [key for key in ("A", "B") if key not in data]
        if missing:
            raise ValueError(f"model.path: model file {path} has no {missing}")
        raw = {**raw, "model": {**model, "data": data}}
        for key in ("x_goal", "u_goal"):
            if raw.get(key) is None and key in data:
                raw[key] = data[key]
        return raw

    @field_validator("dt")
    @classmethod
    def _finite_dt(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("must be finite")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> FilterConfig:
        n, m = len(self.states), len(self.inputs)
        if isinstance(self.model, RigidBodyModel):
            self._check_rigid_body(n, m)
        A, B = self.model.matrices()
        if A.shape != (n, n):
            raise ValueError(f"model.A has shape {A.shape} but {n} states are declared")
        if B.shape != (n, m):
            raise ValueError(f"model.B has shape {B.shape} but ({n}, {m}) is expected")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
            raise ValueError("model: A and B must have finite entries")
        for name, size in (("x_goal", n), ("u_goal", m)):
            v = getattr(self, name)
            if v is None:
                raise ValueError(f"{name} is missing (and the model file does not give it)")
            if len(v) != size or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be {size} finite numbers, got {v}")
        for name, size in (("Q", n), ("R", m), ("weight", m)):
            w = getattr(self, name)
            if w is None:
                continue
            W = _weight_matrix(w)
            if W.shape != (size, size):
                raise ValueError(f"{name} must be {size}x{size} (or {size} diagonal entries), got {W.shape}")
            if not np.all(np.isfinite(W)):
                raise ValueError(f"{name} has non-finite entries")
            check_weight(name, W, definite=name != "Q")  # Q ⪰ 0; R and the QP metric ≻ 0
        lo, hi = self.input_limits.arrays()
        if len(lo) != m or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ValueError(f"input_limits must give {m} finite lower and upper bounds")
        if not np.all((lo < self.u_goal) & (np.array(self.u_goal) < hi)):
            raise ValueError(f"u_goal {self.u_goal} must lie strictly inside input_limits")
        if self.state_limits is not None:
            slo, shi = self.state_limits.arrays()
            if len(slo) != n:
                raise ValueError(f"state_limits must have {n} entries per side, got {len(slo)}")
            if not np.all((slo < self.x_goal) & (np.array(self.x_goal) < shi)):
                raise ValueError(f"x_goal {self.x_goal} must lie strictly inside state_limits")
        self._check_rows(n)
        rl = self.barrier.rate_limit
        if rl is not None and len(rl) != m:
            raise ValueError(f"barrier.rate_limit must have {m} entries, got {len(rl)}")
        A_d, B_d = discretize(A, B, self.dt)
        growth = float(np.abs(A_d).max())
        if growth > _MAX_GROWTH:
            raise ValueError(
                f"model: the discretized A_d has entries up to {growth:.3g} at dt = {self.dt:g} s (the plant "
                f"grows by more than {_MAX_GROWTH:.0e} in one control period): its condition cannot be "
                "evaluated accurately in floating point; use a shorter dt"
            )
        try:
            check_stabilizable_detectable(A_d, B_d, _weight_matrix(self.Q), discrete=True)
        except ValueError as e:
            raise ValueError(f"model (discretized at dt = {self.dt:g} s) with Q: {e}") from None
        return self

    def _check_rows(self, n: int) -> None:
        """Every state row has one coefficient per state and holds strictly at the goal."""
        for i, r in enumerate(self.state_rows):
            if len(r.row) != n:
                raise ValueError(
                    f"state_rows.{i} ({r.name}): row has {len(r.row)} entries but {n} states are declared"
                )
        rows = self.state_constraints()
        places = [f"state_rows.{i}" for i in range(len(self.state_rows))] + [
            f"model.{block}" for block, bounds in self._point_bounds_by_block().items() for _ in bounds
        ]
        for where, (name, row, upper) in zip(places, rows, strict=True):
            at_goal = float(row @ np.array(self.x_goal, float))
            if not at_goal < upper:
                raise ValueError(
                    f"{where} ({name}): at x_goal the row gives {at_goal:.6g}, not below its upper bound "
                    f"{upper:.6g}: the goal must satisfy every state row strictly"
                )

    def point_bounds(self) -> list[tuple[str, str, tuple, int, float, float]]:
        """The bounds on the arm's points that ``model.table`` and ``model.workspace`` set (none without a
        rigid-body arm), in that order, as ``(name, frame, offset, axis, sign, floor)`` (the meaning of
        :func:`filter.dynamics.table_rows`): a table point's ``table <point>``, z ≥ surface + margin +
        clearance; a workspace point's ``workspace <point> <x|y|z> >= | <= <bound>`` per finite bound, kept
        margin + clearance inside it."""
        return [b for bounds in self._point_bounds_by_block().values() for b in bounds]

    def _point_bounds_by_block(self) -> dict[str, list[tuple[str, str, tuple, int, float, float]]]:
        """:meth:`point_bounds` under the name of the block that sets them (``table``, ``workspace``)."""
        out = {}
        table = getattr(self.model, "table", None)
        if table is not None:
            low = table.height + table.margin
            out["table"] = [
                (f"table {p.name}", p.frame, tuple(p.offset), 2, 1.0, low + p.clearance) for p in table.points
            ]
        box = getattr(self.model, "workspace", None)
        if box is not None:
            out["workspace"] = [
                (f"workspace {p.name} {'xyz'[a]} {'>=' if sign > 0 else '<='} {bound:g}", p.frame,
                 tuple(p.offset), a, sign, sign * bound + box.margin + p.clearance)
                for p in box.points
                for a, (lo, hi) in enumerate(zip(box.lower, box.upper, strict=True))
                for sign, bound in ((1.0, lo), (-1.0, hi))
                if bound is not None
            ]  # fmt: skip
        return out

    def state_constraints(self) -> list[tuple[str, np.ndarray, float]]:
        """Every linear state row ``row · x ≤ upper`` on the plant state (absolute units), as ``(name,
        row, upper)``: ``state_rows``, then those ``model.table`` and ``model.workspace`` generate at x*
        (:meth:`point_bounds`, :func:`filter.dynamics.table_rows`). Raises ValueError, naming the block, for
        a point whose frame the URDF lacks."""
        rows = [(r.name, np.array(r.row, float), float(r.upper)) for r in self.state_rows]
        q_goal = np.array(self.x_goal[: getattr(self.model, "nv", 0)], float)
        blocks = self._point_bounds_by_block()
        if blocks:
            from .dynamics import load_arm, table_rows
        for block, bounds in blocks.items():
            try:
                rows += table_rows(load_arm(self.model.path), q_goal, bounds)
            except ValueError as e:
                raise ValueError(f"model.{block}: {e}") from None
        return rows

    def _check_rigid_body(self, n: int, m: int) -> None:
        """What acceleration coordinates need besides the common checks (:class:`RigidBodyModel`)."""
        nv = self.model.nv
        if n != 2 * nv or m != nv:
            raise ValueError(
                f"model.urdf: the URDF has {nv} joints, so {2 * nv} states (angles, then rates) and {nv} "
                f"inputs (torques) are expected, but the config declares {n} states and {m} inputs"
            )
        if self.weight is None:
            raise ValueError("weight: a rigid_body model needs the torque metric of the commands, (N·m)^-2")
        if self.state_limits is None or not all(
            v is not None for v in (*self.state_limits.lower, *self.state_limits.upper)
        ):
            raise ValueError("state_limits: a rigid_body model needs finite limits on every angle and rate")
        if self.x_goal is not None and any(v != 0.0 for v in self.x_goal[nv:]):
            raise ValueError(f"x_goal: a rigid_body goal is at rest (rates 0), got {self.x_goal[nv:]}")
        if self.model.delay_steps:
            raise ValueError(
                "model.delay_steps: not supported with a rigid_body model (a torque in flight acts at a "
                "state not yet known, so its acceleration is not)"
            )
        if self.barrier.rate_limit is not None:
            raise ValueError("barrier.rate_limit: not supported with a rigid_body model")

    @property
    def delay_steps(self) -> int:
        """``model.delay_steps``: actuation delay d in control periods (the design augments the model)."""
        return self.model.delay_steps

    # Matrices in the configured units -------------------------------------------------------
    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous-time ``(A, B)`` of the deviation dynamics."""
        return self.model.matrices()

    def weights(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Q, R, W)``: state and input weights and the QP metric."""
        R = _weight_matrix(self.R)
        return _weight_matrix(self.Q), R, R if self.weight is None else _weight_matrix(self.weight)


def _field_path(loc: tuple) -> str:
    return ".".join(str(p) for p in loc if not (isinstance(p, str) and p in _UNION_TAGS)) or "(file)"


_UNION_TAGS = {"cartpole", "matrices", "file", "rigid_body", "Bryson", "list[list[float]]", "list[float]"}


def load_config(path: str | Path) -> FilterConfig:
    """Load and validate a YAML configuration; raise :class:`ConfigError` naming the bad field."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as e:
        raise ConfigError(f"cannot read config {path}: {e}") from e
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from e
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(raw).__name__}")
    raw["source"] = str(path)
    try:
        return FilterConfig.model_validate(raw)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            value = err.get("input")
            shown = "" if isinstance(value, dict) else f" (value: {value!r})"
            message = err["msg"].removeprefix("Value error, ")
            where = _field_path(err["loc"])
            lines.append(f"{message}{shown}" if where == "(file)" else f"{where}: {message}{shown}")
        raise ConfigError(f"{path}: invalid configuration\n  " + "\n  ".join(lines)) from None
