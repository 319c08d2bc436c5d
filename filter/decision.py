"""What one control period's decision is: its mode, its reason, and the record the compiled decision writes.

The codes of modes and reasons are their positions in :class:`Mode` and :class:`Reason` (append-only):
the wire format (:mod:`filter.sidecar.wire`) and the record below use them.

**The record** (float64[``RECORD_SIZE + 2m``]) is what :func:`filter.kernels.decide` writes for each
decision, at the positions named below, followed by the applied command (m) and the LQR command (m):
mode and reason codes, the solver's code (0: no QP solved; else that of :func:`filter.projection.qp_solve`)
and iterations, then h(x), the predicted h(x⁺), the same under the raw command, and the correction.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

__all__ = ["Decision", "Mode", "Reason"]


class Mode(StrEnum):
    PASS = "pass"
    PROJECT = "project"
    FALLBACK = "fallback"


class Reason(StrEnum):
    """Why a decision was taken. The wire code is the position in this (append-only) list."""

    OK = "ok"
    PROJECTED = "projected"
    DEVIATION = "deviation"
    SOLVER_FAILURE = "solver_failure"
    OUTSIDE_SET = "outside_set"
    BAD_COMMAND = "bad_command"
    BAD_STATE = "bad_state"
    HYSTERESIS = "hysteresis"
    STALE_COMMAND = "stale_command"
    POLICY_LOST = "policy_lost"
    BACKUP_PLAN = "backup_plan"  # predictive: the verified backup's next input (no move toward u_π verifies)
    RECOVERY = "recovery"  # predictive: no verified plan; least predicted violation (ℓ1 QP, saturated LQR)
    TORQUE_LIMIT = "torque_limit"  # rigid-body arm: the decided torque beyond the limits; LQR's, clipped

    @property
    def code(self) -> int:
        return REASON_CODES[self]

    @classmethod
    def from_code(cls, code: int) -> Reason:
        return REASONS[code]


@dataclass(slots=True)
class Decision:
    """One control period's outcome. Commands in input units; barrier values in units of ``V``.

    ``barrier`` is h(x); ``barrier_next`` the predicted h(x⁺) under ``command`` on the discrete
    model, ``raw_barrier_next`` the same under the raw command (nan if malformed or if the state
    is); ``correction = ‖command − u_π‖₂`` (nan for a malformed command); ``solve_time_us`` is the
    whole decision's wall time in µs. ``certified``: the applied command carries a verified
    certificate (inside S the one-step condition, outside S a plan verified on the model,
    :mod:`filter.predictive`); ``horizon`` the predictive filter's N (0: none) and ``plan_margin``
    the worst normalized predicted margin of the certifying plan (a table's by a proved lower bound where
    it was not evaluated, :mod:`filter.plans`; nan without one). Treat it as
    read-only (not frozen only for speed).
    """

    command: np.ndarray
    mode: Mode
    reason: Reason
    barrier: float
    barrier_next: float
    raw_barrier_next: float
    correction: float
    lqr_command: np.ndarray
    solver_status: str
    solver_iterations: int
    solve_time_us: float
    certified: bool = False
    horizon: int = 0
    plan_margin: float = float("nan")

    @property
    def intervened(self) -> bool:
        return self.mode is not Mode.PASS


MODES: tuple[Mode, ...] = tuple(Mode)
REASONS: tuple[Reason, ...] = tuple(Reason)
MODE_CODES = {mode: i for i, mode in enumerate(MODES)}
REASON_CODES = {reason: i for i, reason in enumerate(REASONS)}

# the record's layout (module docstring); the commands start at RECORD_SIZE
R_MODE, R_REASON, R_CODE, R_ITERS, R_BARRIER, R_NEXT, R_RAW_NEXT, R_CORRECTION, RECORD_SIZE = range(9)
NOT_RUN = 0  # R_CODE when no QP was solved
