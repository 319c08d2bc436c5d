"""The packed arrays the compiled kernels share with Python, named once.

numba unboxes a plain float64 array (or a tuple of arrays) in a fraction of the time of a structured
record, so the per-step state of a filter lives in a few flat arrays. Their layouts are declared here,
and only here: a new parameter or buffer row is one new name (and a larger ``*_SIZE``), and every
kernel and its Python caller index by name. numba reads module-level integers as compile-time
constants, so the names cost nothing at run time. The decision record's layout, which the wire format
shares, is in :mod:`filter.decision`.
"""

from __future__ import annotations

__all__ = [
    "FORMS",
    "K_ARRAYS",
    "K_E",
    "K_G",
    "K_LIMITS",
    "K_M",
    "K_MEMORY",
    "K_PARAMS",
    "K_RATE",
    "K_RECORD",
    "K_W",
    "K_WORK",
    "K_Y",
    "K_Z_GOAL",
    "F_FREE",
    "F_LQR_NEXT",
    "F_NEXT",
    "F_VALUE",
    "F_DEVIATION",
    "M_HAS_PREVIOUS",
    "M_LATCHED",
    "M_PREVIOUS",
    "M_STREAK",
    "P_BAND",
    "P_DECAY",
    "P_HYSTERESIS",
    "P_LAMBDA_CAP",
    "P_LEVEL",
    "P_REFINEMENTS",
    "P_SIZE",
    "P_THRESHOLD2",
    "QP_BOUNDS",
    "QP_HANDLE",
    "QP_HESSIAN",
    "QP_INFO",
    "QP_ROW_INDEX",
    "QP_STATE",
    "QP_X",
    "QP_Y",
    "S_BOX_CHANGED",
    "S_LAMBDA",
    "S_ROW",
    "W_DUAL",
    "W_LINEAR",
    "W_POINT",
    "W_RESIDUAL",
    "W_ROW",
    "W_ROWS",
    "W_WEIGHTED",
]

# the kernel block (filter.kernels.pack / unpack): the float64 arrays that filter.kernels.decide takes, one
# after the other in one block, so that a call from Python (the sidecar's, one per message) unboxes one
# array for twelve: cold, between messages, each argument unboxed costs about 0.4 µs
K_M = 0  # the stacked fast-path forms (F_* below)
K_Z_GOAL = 1  # [x*; u*]
K_G = 2  # the condition's quadratic form in ũ
K_W = 3  # the metric of the commands
K_E = 4  # the diagonalization of W against G
K_LIMITS = 5  # [u_min; u_max]
K_RATE = 6  # the rate limit per period (empty: none)
K_PARAMS = 7  # the constants (P_* below)
K_MEMORY = 8  # what persists across decisions (M_* below)
K_Y = 9  # the step buffer M z
K_WORK = 10  # the projection's work buffer (W_* below)
K_RECORD = 11  # the decision record (filter.decision)
K_ARRAYS = 12

# params, float64[P_SIZE]: the filter's constants (filter.safety_filter.SafetyFilter)
P_LEVEL = 0  # c, the barrier level
P_THRESHOLD2 = 1  # threshold² of the deviation ‖u_π − u_lqr‖²_W
P_DECAY = 2  # 1 − γ: the condition is h(x⁺) ≥ (1 − γ) h(x) + band
P_BAND = 3  # δc, the robustness band
P_LAMBDA_CAP = 4  # cap of the SQP multiplier, so that cond(W + 2λG) stays bounded
P_HYSTERESIS = 5  # acceptable steps needed to leave a fallback
P_REFINEMENTS = 6  # max QPs per projection
P_SIZE = 7

# memory, float64[M_PREVIOUS + m]: what persists across decisions (cleared by reset)
M_LATCHED = 0  # 1 while the hysteresis holds after a fallback
M_STREAK = 1  # acceptable steps since the latch
M_HAS_PREVIOUS = 2  # 1 once a command was applied (the rate limit's reference exists)
M_PREVIOUS = 3  # the previous applied command (m entries from here)

# the stacked fast-path forms (filter.safety_filter._stacked_forms): FORMS quadratic forms of N = n + m
# rows each, in this order, then the linear rows Kx̃, g and r_lqr (m each)
F_NEXT = 0  # V(x̃⁺) under ũ_π
F_VALUE = 1  # V(x̃)
F_DEVIATION = 2  # ‖ũ_π + Kx̃‖²_W
F_LQR_NEXT = 3  # V(x̃⁺) under the LQR law
F_FREE = 4  # V(A_d x̃)
FORMS = 5

# the projection solver's data tuple (filter.qp.Projection.data)
QP_HANDLE = 0  # the OSQP solver's address
QP_HESSIAN = 1  # rows W, 2G (the Hessian's CSC values) and the values last sent
QP_BOUNDS = 2  # [lo; hi] of the rows: the box, then the linearized condition
QP_ROW_INDEX = 3  # positions of the condition's row among the constraint matrix's values
QP_X = 4  # view of the primal solution
QP_Y = 5  # view of the duals
QP_INFO = 6  # view of the info struct's leading 32-bit words
QP_STATE = 7  # what the solver holds: see S_*

# the QP state, float64[S_ROW + m]
S_LAMBDA = 0  # the multiplier λ of the Hessian in the solver (nan: resend everything)
S_BOX_CHANGED = 1  # 1 when the box bounds must be sent
S_ROW = 2  # the condition's row in the solver (m entries from here)

# the projection's work buffer, float64[W_ROWS, m + 1] (first m entries of each row but the duals)
W_POINT = 0  # p, the SQP iterate
W_RESIDUAL = 1  # r = Gp + g
W_WEIGHTED = 2  # Wũ_π
W_LINEAR = 3  # the QP's linear term f
W_ROW = 4  # the unit row a of the linearized condition
W_DUAL = 5  # the QP's duals (m + 1)
W_ROWS = 6
