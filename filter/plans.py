"""Compiled operations on a plan (a ``(T, m)`` array of deviation inputs on the control-period grid) of
the predictive engine (:mod:`filter.predictive`, whose docstring states what each one guarantees):
the model rollout and the exact verification (:func:`verify`), the predicted violation of a plan
(:func:`violation`), the saturated-LQR rollout (:func:`lqr_rollout`), the shifted backup
(:func:`shift`), the tracked backup (:func:`track`), the exact line search along the first input
(:func:`line_search`) and its candidate (:func:`blend_first`), and the state rows linearized along a
rollout for the planners (:func:`linearize_rows`). Plain IEEE arithmetic, no fastmath: a verification must
mean the same on every machine.

**A table's rows** (``table``: :mod:`filter.dynamics`; None: none) are the last rows of ``H``, one per point,
and are evaluated exactly, not by their row: point i's value is ``1 − (z_i(q* + x̃_q) − floor_i) / room_i``
(its true height by :func:`filter.dynamics.bound_values`, normalized like its row, whose room at the goal is
``room_i``; one forward kinematics per state serves every bound), tested against ``h`` as a
row's value ``H_r x̃`` is. With a table the terminal test is ``x̃_T ∈ S_T`` (the level ``c`` passed, at which
the LQR law is admissible) *and* the unsaturated LQR continuation ``x̃_{T+1} = (A − BK) x̃_T, …`` keeps every
point above its floor until it reaches the inner level ``c_in`` (whose set lies inside the exact constraint,
:mod:`filter.design`): the terminal set is the set of states from which LQR keeps the table (a finitely
determined output-admissible set: E. G. Gilbert, K. T. Tan, "Linear systems with state and control
constraints: the theory and application of maximal output admissible sets", IEEE TAC 36, 1991), invariant
under LQR like S. ``table = (kinematics, q*, floor, room, A − BK, c_in, κ / room)``. A workspace box's
bounds are such rows too (``model.workspace``): point i's value is then its bounded coordinate ``s p_a``
(:class:`filter.dynamics.Table`) in place of its height.

**Proved states.** A forward kinematics per predicted state is most of a verification's cost, and most
states need none. The second derivatives of ``s p_a`` are bounded everywhere (``κ_i``,
:attr:`filter.dynamics.Table.curvature`), so from the last state evaluated exactly, x̃', with its slack
``σ'_i`` and gradient ``g'_i`` (one forward kinematics gives both), a slack is at least
``σ'_i + g'_i (x̃_q − x̃'_q) − κ_i |x̃_q − x̃'_q|² / room_i`` (Taylor). A state whose every slack that bound
proves positive is not evaluated: the outcome and the summed excess are those of evaluating every state, bit
for bit, and the margin takes the bounds there, a lower bound of the exact worst slack. The line search skips
the same way each backup state whose linearized rows the bound shows to leave its step as it is (the
gradient's change bounded by the same second derivatives): its step is that of linearizing every state.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .dynamics import bound_gradients, forward_kinematics
from .osqp_api import INFINITY as _INF  # a state limit at ±_INF is none

_PROVED = 1e-9
"""The least slack a proof must give (normalized units, far above the rounding of a forward kinematics)."""

__all__ = [
    "blend_first",
    "line_search",
    "linearize_rows",
    "lqr_rollout",
    "shift",
    "track",
    "verify",
    "violation",
]


@njit(cache=True)
def _model(A, B):
    """The model ``x⁺ = A x + B u`` by its nonzero entries: per row of ``[A B]``, the columns (``u``'s after
    ``x``'s), the values and their count, in the order of the row (``A_d`` of a double integrator is 21 of
    196 entries on the arm)."""
    n, m = B.shape
    cols, vals, count = np.empty((n, n + m), np.int64), np.empty((n, n + m)), np.zeros(n, np.int64)
    for i in range(n):
        for j in range(n + m):
            a = A[i, j] if j < n else B[i, j - n]
            if a != 0.0:
                cols[i, count[i]], vals[i, count[i]] = j, a
                count[i] += 1
    return cols, vals, count


@njit(cache=True, inline="always")
def _step(model, x, u, out):
    """``out = A x + B u`` of the :func:`_model`: each element summed in the order of its row, the zero
    terms left out (the same sum for finite ``x``, ``u``)."""
    cols, vals, count = model
    n = x.shape[0]
    for i in range(out.shape[0]):
        acc = 0.0
        for k in range(count[i]):
            j = cols[i, k]
            acc += vals[i, k] * (x[j] if j < n else u[j - n])
        out[i] = acc


@njit(cache=True)
def _form(P):
    """The quadratic form of ``P`` by its nonzero entries, for :func:`_quad` (a :func:`_model` with no
    inputs)."""
    return _model(P, np.zeros((P.shape[0], 0)))


@njit(cache=True)
def _quad(form, e, row):
    """``eᵀPe`` for the already formed deviation ``e``, ``P`` as its :func:`_form` (``row`` (n,): room for
    ``P e``): each row's sum and the total in the order of ``P``'s entries, the zero ones left out (the same
    sums for finite ``e``; a zero's sign aside)."""
    _step(form, e, row[:0], row)
    acc = 0.0
    for i in range(e.shape[0]):
        acc += e[i] * row[i]
    return acc


@njit(cache=True)
def _dot(a, x):
    acc = 0.0
    for i in range(x.shape[0]):
        acc += a[i] * x[i]
    return acc


@njit(cache=True, inline="always")
def _linear_rows(H, table):
    """How many rows of ``H`` are linear (a table's are the last ones)."""
    return H.shape[0] - table[2].shape[0]


@njit(cache=True)
def _scratch(table):
    """Room for a table's exact values at one state: the joint frames ``(R, t)``, the bounds' values and
    their gradients, the slacks at the last state evaluated exactly, its angles and its normalized gradients
    transposed (angles × bounds: the Taylor bound runs over the bounds at once; empty without a table)."""
    if table is None:
        return (np.empty((0, 3, 3)), np.empty((0, 3)), np.empty(0), np.empty((0, 0)), np.empty(0),
                np.empty(0), np.empty((0, 0)))  # fmt: skip
    nj, nb, nv = table[0][1].shape[0], table[2].shape[0], table[1].shape[0]
    return (np.empty((nj, 3, 3)), np.empty((nj, 3)), np.empty(nb), np.empty((nb, nv)), np.empty(nb),
            np.empty(nv), np.empty((nv, nb)))  # fmt: skip


@njit(cache=True, inline="always")
def _normalize(table, values):
    """A table's point values (m) as their rows' values, in place (module docstring)."""
    floor, room = table[2], table[3]
    for i in range(values.shape[0]):
        values[i] = 1.0 - (values[i] - floor[i]) / room[i]


@njit(cache=True, inline="always")
def _table_gradients(table, x, scratch):
    """Every table point's exact value (module docstring) into ``scratch[2]`` and its ``∂z_i/∂q`` (m/rad) into
    ``scratch[3]``: one forward kinematics."""
    forward_kinematics(table[0], table[1], x, scratch[0], scratch[1])
    bound_gradients(table[0], scratch[0], scratch[1], scratch[2], scratch[3])
    _normalize(table, scratch[2])


@njit(cache=True, inline="always")
def _bounds(table, x, s, alpha, scratch):
    """Whether the Taylor bounds from the anchor (the last exactly evaluated state x̃': its slacks
    ``scratch[4]``, normalized gradients ``g'`` ``scratch[6]``, angles ``scratch[5]``; module docstring) prove
    ``σ_i(x̃) − α s_i ≥ _PROVED`` for every bound at the state ``x``, the bounds into ``scratch[2]``: ``σ_i``
    the slack, ``s_i = −g_i(x̃) s_q`` (``s_q`` the angles of ``s``) the rate of the bound's value along ``s``
    (:func:`_table_alpha`), whose change from ``−g'_i s_q`` the same second derivatives bound,
    ``|(g_i(x̃) − g'_i) s_q| ≤ 2 κ_i |x̃_q − x̃'_q| |s_q|``; α = 0: the slacks (:func:`_proved`). Each bound's
    sum is formed in the order of its angles, the bounds side by side (independent sums, which the compiler
    runs in vector lanes)."""
    kappa, out, slack, q, gradT = table[6], scratch[2], scratch[4], scratch[5], scratch[6]
    step, norm = 0.0, 0.0
    for j in range(q.shape[0]):
        step += (x[j] - q[j]) ** 2
        norm += s[j] ** 2
    spread = 2.0 * alpha * math.sqrt(step * norm)
    for i in range(slack.shape[0]):
        out[i] = slack[i] - kappa[i] * (step + spread)
    for j in range(q.shape[0]):
        dq = x[j] - q[j] + alpha * s[j]
        for i in range(slack.shape[0]):
            out[i] += gradT[j, i] * dq
    proved = True
    for i in range(slack.shape[0]):
        if not (out[i] >= _PROVED):  # also NaN: evaluated exactly
            proved = False
    return proved


@njit(cache=True, inline="always")
def _proved(table, x, scratch):
    """Whether the Taylor bounds from the anchor prove every table slack at the state ``x`` at least
    ``_PROVED`` (:func:`_bounds` with α = 0: the slacks' bounds, into ``scratch[2]``)."""
    return _bounds(table, x, x, 0.0, scratch)


@njit(cache=True, inline="always")
def _anchor(table, h, nlin, x, scratch):
    """The table's exact slacks ``h − value`` at the state ``x`` into ``scratch[2]``, and ``x`` the anchor of
    :func:`_proved` (its slacks, normalized gradients and angles). Callers test first and evaluate only if
    not proved, two calls: one function that did both (returning whether it evaluated) compiled to ~6× the
    time per proved state (numba 0.68: 150 vs 25 µs for the table pass of a 385-state plan)."""
    room, out, grad, slack, q, gradT = table[3], scratch[2], scratch[3], scratch[4], scratch[5], scratch[6]
    _table_gradients(table, x, scratch)
    for i in range(slack.shape[0]):
        out[i] = h[nlin + i] - out[i]
        slack[i] = out[i]
        for j in range(q.shape[0]):
            gradT[j, i] = grad[i, j] / room[i]
    for j in range(q.shape[0]):
        q[j] = x[j]


@njit(cache=True)
def _row_slacks(H, h, table, xs):
    """``(worst, excess)``: the smallest slack ``h_r − value_r(x)`` and the summed excess ``max(0, −slack)``
    over the rows and the (finite) states ``xs[1:]``, a linear row's value ``H_r x``, a table point's its
    exact value (module docstring; at a proved state its lower bound, so that ``worst`` is a lower bound and
    the excess exact). The linear rows and the table are separate passes over the states: one loop holding
    both compiles to slower code for each."""
    worst, excess = math.inf, 0.0
    nlin = H.shape[0]
    if table is not None:
        nlin = _linear_rows(H, table)
    for k in range(1, xs.shape[0]):
        for r in range(nlin):
            acc = 0.0
            for j in range(xs.shape[1]):
                acc += H[r, j] * xs[k, j]
            s = h[r] - acc
            worst = min(worst, s)
            excess += max(-s, 0.0)
    if table is not None:
        scratch = _scratch(table)
        slacks, anchored = scratch[2], False
        for k in range(1, xs.shape[0]):
            if not (anchored and _proved(table, xs[k], scratch)):
                _anchor(table, h, nlin, xs[k], scratch)
                anchored = True
            for i in range(slacks.shape[0]):
                worst = min(worst, slacks[i])
                excess += max(-slacks[i], 0.0)
    return worst, excess


@njit(cache=True)
def verify(A, B, P, c, ulo, uhi, xlo, xhi, x0, plan, xs, H=None, h=None, table=None, first=None):
    """Roll ``plan`` (T × m) forward from ``x0`` on the model and check it (module docstring).

    ``xs`` ((T + 1) × n) receives the predicted states; ``H``, ``h`` ((r, n), (r,)) are the normalized state
    rows ``H x̃ ≤ h`` (None: none), the last of them the ``table``'s, evaluated exactly (module docstring);
    ``first`` = ``(lo, hi)``, the state box of ``x̃_1`` in place of ``xlo``, ``xhi`` (a narrower one,
    :meth:`filter.predictive.PredictiveFilter.release`; None: the same). Returns ``(ok, margin)``: ``margin``
    is the worst normalized slack — inputs relative to their half-range, states to their tightened half-width
    (unbounded channels skipped), rows in their normalized units, the terminal test as ``(c − V) / c``; a
    table's at proved states by its lower bound (module docstring) — and ``ok`` is True iff every test holds
    (then ``margin ≥ 0``). The state rows are tested only if the box and the terminal test hold (a failed
    plan's margin is then theirs, < 0). Non-finite data never verify."""
    T, m = plan.shape
    n = x0.shape[0]
    margin = math.inf
    ok = True
    model = _model(A, B)
    for i in range(n):
        xs[0, i] = x0[i]
        if not math.isfinite(x0[i]):
            ok = False
    for k in range(T):
        for j in range(m):
            u = plan[k, j]
            half = 0.5 * (uhi[j] - ulo[j])
            s = min(u - ulo[j], uhi[j] - u)
            if not (s >= 0.0):  # also catches NaN
                ok = False
            margin = min(margin, s / half)
        _step(model, xs[k], plan[k], xs[k + 1])
        lo, hi = xlo, xhi
        if first is not None:
            if k == 0:
                lo, hi = first[0], first[1]
        for i in range(n):
            v = xs[k + 1, i]
            if not math.isfinite(v):
                ok = False
                continue
            if xhi[i] < _INF:
                half = 0.5 * (xhi[i] - xlo[i])
                s = min(v - lo[i], hi[i] - v)
                if s < 0.0:
                    ok = False
                margin = min(margin, s / half)
    form, row = _form(P), np.empty(n)
    V = _quad(form, xs[T], row)
    s = (c - V) / c
    if not (s >= 0.0):
        ok = False
    margin = min(margin, s)
    if H is not None and ok:  # the rows (a table's are the costly part) only for a plan that can still pass
        s, _ = _row_slacks(H, h, table, xs)
        if not (s >= 0.0):
            ok = False
        margin = min(margin, s)
    if table is not None:
        if ok:
            ok, margin = _continuation(form, H, h, table, xs[T], margin)
    if not ok:
        margin = min(margin, -0.0)
    return ok, margin


@njit(cache=True)
def _continuation(form, H, h, table, x_T, margin):
    """The table along the LQR continuation from ``x_T`` (in S_T) until it is inside the inner level
    (module docstring; ``form``: P's :func:`_form`): ``(ok, margin)`` with the continuation's worst table
    slack in ``margin``. ``A − BK`` by its nonzero entries (:func:`_form`: the same states, a zero's sign
    aside; 28 of 196 entries on the arm)."""
    closed, c_in = _form(table[4]), table[5]
    nlin = _linear_rows(H, table)
    scratch = _scratch(table)
    x, y, row = x_T.copy(), np.empty(x_T.shape[0]), np.empty(x_T.shape[0])
    anchored = False
    for _ in range(1_000_000):  # V shrinks by 1 − σ per step: the inner level is reached
        if not (_quad(form, x, row) > c_in):
            return True, margin
        _step(closed, x, row[:0], y)
        x, y = y, x
        if not (anchored and _proved(table, x, scratch)):
            _anchor(table, h, nlin, x, scratch)
            anchored = True
        for i in range(H.shape[0] - nlin):
            s = scratch[2][i]
            margin = min(margin, s)
            if not (s >= 0.0):
                return False, margin
    return False, margin


@njit(cache=True)
def violation(P, c, ulo, uhi, xlo, xhi, xs, plan, H=None, h=None, table=None):
    """Total predicted violation of a rollout ``xs`` of ``plan``: Σ over states j ≥ 1 and finite
    channels of the excess beyond the (tightened) limits relative to the half-width, and of the excess
    beyond the normalized state rows ``H x̃ ≤ h`` (None: none; the ``table``'s exactly), plus the terminal
    excess ``max(0, V − c) / c`` (inputs are clipped by construction)."""
    T = plan.shape[0]
    n = xs.shape[1]
    total = 0.0
    for k in range(1, T + 1):
        for i in range(n):
            if xhi[i] < _INF:
                half = 0.5 * (xhi[i] - xlo[i])
                v = xs[k, i]
                total += (max(v - xhi[i], 0.0) + max(xlo[i] - v, 0.0)) / half
    if H is not None:
        total += _row_slacks(H, h, table, xs)[1]
    V = _quad(_form(P), xs[T], np.empty(n))
    total += max(V - c, 0.0) / c
    return total


@njit(cache=True)
def lqr_rollout(A, B, K, ulo, uhi, x0, plan, xs):
    """The saturated-LQR plan from ``x0``: ``ũ_j = clip(−K x̃_j)``, written into ``plan``, ``xs`` (the
    zero plan about the goal, :func:`track`ed)."""
    T, m = plan.shape
    track(A, B, K, ulo, uhi, x0, np.zeros((T, m)), np.zeros((T + 1, x0.shape[0])), plan, xs)


@njit(cache=True)
def shift(K, ulo, uhi, plan, xs):
    """The backup after applying ``plan[0]``: inputs 1 … T − 1, then the LQR input at x̃_T
    (unsaturated inside S; clipped only as a guard), in place."""
    T, m = plan.shape
    n = xs.shape[1]
    for k in range(T - 1):
        for j in range(m):
            plan[k, j] = plan[k + 1, j]
    for j in range(m):
        acc = 0.0
        for i in range(n):
            acc -= K[j, i] * xs[T, i]
        plan[T - 1, j] = min(max(acc, ulo[j]), uhi[j])


@njit(cache=True)
def track(A, B, K, ulo, uhi, x0, plan, xs_nom, out, xs):
    """The backup ``plan`` tracked from ``x0`` by the LQR feedback on the deviation from its nominal
    rollout ``xs_nom`` (``xs_nom[j + 1]`` the nominal state of ``plan[j]``, as :func:`shift` leaves
    them): ``ũ_j = clip(plan_j − K (x̃_j − x̂_j))``, written into ``out``, ``xs`` (module docstring)."""
    T, m = plan.shape
    n = x0.shape[0]
    model = _model(A, B)
    for i in range(n):
        xs[0, i] = x0[i]
    for k in range(T):
        for j in range(m):
            acc = plan[k, j]
            for i in range(n):
                acc -= K[j, i] * (xs[k, i] - xs_nom[k + 1, i])
            out[k, j] = min(max(acc, ulo[j]), uhi[j])
        _step(model, xs[k], out[k], xs[k + 1])


@njit(cache=True)
def line_search(
    A, B, P, c, ulo, uhi, xlo, xhi, backup, xs_b, u_pi, s_buf, H=None, h=None, table=None, first=None
):
    """The largest α ∈ [0, 1] for which ``(b_0 + α(ũ_π − b_0), backup tail)`` passes every test of
    :func:`verify` (with the normalized state rows ``H``, ``h``; None: none; ``first`` as there), in closed
    form (module docstring of :mod:`filter.predictive`); a ``table``'s rows by their linearization at each
    state of the backup (:func:`_table_alpha`; the caller verifies the candidate exactly). ``xs_b``: the
    verified rollout of ``backup``."""
    T, m = backup.shape
    n = xs_b.shape[1]
    model = _model(A, B)
    alpha = 1.0
    d = np.empty(m)
    for j in range(m):
        d[j] = u_pi[j] - backup[0, j]
        if d[j] > 0.0:
            alpha = min(alpha, (uhi[j] - backup[0, j]) / d[j])
        elif d[j] < 0.0:
            alpha = min(alpha, (ulo[j] - backup[0, j]) / d[j])
    # s_1 = B d, s_{k+1} = A s_k (by the model's nonzero entries: the same values, a zero's sign aside)
    _step(model, np.zeros(n), d, s_buf[1])
    nlin = 0
    if H is not None:
        nlin = H.shape[0]
        if table is not None:
            nlin = _linear_rows(H, table)
    zero = np.zeros(m)
    for k in range(1, T + 1):
        if k > 1:
            _step(model, s_buf[k - 1], zero, s_buf[k])
        lo, hi = xlo, xhi
        if first is not None:
            if k == 1:
                lo, hi = first[0], first[1]
        for i in range(n):
            if xhi[i] < _INF:
                s = s_buf[k, i]
                if s > 0.0:
                    alpha = min(alpha, (hi[i] - xs_b[k, i]) / s)
                elif s < 0.0:
                    alpha = min(alpha, (lo[i] - xs_b[k, i]) / s)
        if H is not None:
            for r in range(nlin):
                s = _dot(H[r], s_buf[k])
                if s > 0.0:
                    alpha = min(alpha, (h[r] - _dot(H[r], xs_b[k])) / s)
    sT, form, Pe = s_buf[T], _form(P), np.empty(n)
    a = _quad(form, sT, Pe)
    b = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += P[i, j] * xs_b[T, j]
        b += sT[i] * row
    slack = c - _quad(form, xs_b[T], Pe)  # ≥ 0: the backup is verified
    if a > 0.0:
        den = b + math.sqrt(max(b * b + a * max(slack, 0.0), 0.0))
        if den > 0.0:
            alpha = min(alpha, max(slack, 0.0) / den)
    if table is not None:
        alpha = _table_alpha(table, h, nlin, xs_b, s_buf, alpha)
    return max(alpha, 0.0)


@njit(cache=True)
def _table_alpha(table, h, nlin, xs_b, s_buf, alpha):
    """:func:`line_search`'s ``alpha`` lowered by the table's rows linearized at each state of the backup:
    ``α ≤ σ_i / s_i`` for ``s_i = ∂value_i/∂q · s_q > 0`` (``σ_i`` the slack, ``s_q`` the angles of
    ``s_buf[k]``). A state is evaluated only if the Taylor bounds from the anchor (:func:`_bounds`) cannot
    prove ``σ_i − α s_i ≥ _PROVED`` for every bound, with ``s_i`` at most ``−g'_i s_q + 2 κ_i |x̃_q − x̃'_q|
    |s_q|`` (the gradient's change over the step, by the same bound on the second derivatives): a row it skips
    would leave α as it is, so α is that of evaluating every state, bit for bit. Once α ≤ 0 the line search's
    answer is 0 (the backup) and the pass stops."""
    room, scratch = table[3], _scratch(table)
    out, grad = scratch[2], scratch[3]
    anchored = False
    for k in range(1, xs_b.shape[0]):
        if not (alpha > 0.0):
            break
        if anchored and _bounds(table, xs_b[k], s_buf[k], alpha, scratch):
            continue
        _anchor(table, h, nlin, xs_b[k], scratch)
        anchored = True
        for i in range(out.shape[0]):
            s = -_dot(s_buf[k], grad[i]) / room[i]  # over the nv angles
            if s > 0.0:
                alpha = min(alpha, out[i] / s)
    return alpha


@njit(cache=True)
def linearize_rows(H, h, table, xs, G, b):
    """The normalized state rows linearized at every state of the rollout ``xs`` ((T + 1) × n):
    ``G[k] x̃ ≤ b[k]`` (``G`` (T + 1, r, n), ``b`` (T + 1, r)), the linear rows as they are, a ``table``'s as
    the first-order model of its exact value at ``xs[k]`` (module docstring)."""
    nlin = _linear_rows(H, table)
    r = H.shape[0]
    room = table[3]
    scratch = _scratch(table)
    values, grad = scratch[2], scratch[3]
    for k in range(xs.shape[0]):
        for q in range(nlin):
            G[k, q] = H[q]
            b[k, q] = h[q]
        _table_gradients(table, xs[k], scratch)
        for i in range(r - nlin):
            G[k, nlin + i] = 0.0
            acc = 0.0
            for j in range(grad.shape[1]):
                G[k, nlin + i, j] = -grad[i, j] / room[i]
                acc += G[k, nlin + i, j] * xs[k, j]
            b[k, nlin + i] = h[nlin + i] - values[i] + acc


@njit(cache=True)
def blend_first(backup, u_pi, alpha, out):
    """``out`` = backup with its first input moved to ``b_0 + α(ũ_π − b_0)``."""
    T, m = backup.shape
    for k in range(1, T):
        for j in range(m):
            out[k, j] = backup[k, j]
    for j in range(m):
        out[0, j] = backup[0, j] + alpha * (u_pi[j] - backup[0, j])
