"""Linear state rows ``H x ≤ h`` (``state_rows``, ``model.table``): validated at load, respected by the level
of S, by the predictive engine's verification, line search, planners and recovery, and never violated by the
filter's model under adversarial commands. The table on the arm: its compiled heights are Pinocchio's, S lies
inside the exact constraint (the computed margin), plans are verified by the exact heights (not the row at
q*), the planners' re-linearized rows give plans above the table, and the real (PyBullet) arm stays above the
table under a table-seeking command."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from filter import Design, SafetyFilter, load_config
from filter.config import ConfigError
from filter.dynamics import (
    bound_gradients,
    bound_values,
    forward_kinematics,
    load_arm,
)
from filter.invariance import COMMANDS, box_sample, command
from filter.planning import PlanningLP
from filter.plans import line_search, lqr_rollout, verify, violation
from tests.conftest import CONFIGS

POINT = CONFIGS / "point3d.yaml"
ARM_PUSH = CONFIGS / "arm_push.yaml"
# a slanted wall and a floor that the rate may approach only slowly (neither is a box)
ROWS = [
    {"name": "wall", "row": [1.0, 0.0, 1.0, 0.0, 0.0, 0.0], "upper": 0.62},
    {"name": "floor", "row": [0.0, 0.0, -1.0, 0.0, 0.0, -0.3], "upper": -0.38},
]
TOOL = {"name": "tool", "frame": "lbr_iiwa_link_7", "offset": [0.0, 0.0, 0.045], "clearance": 0.008}
TABLE = {"height": 0.0, "margin": 0.024, "points": [TOOL]}


def _point(tmp_path: Path, rows=ROWS, **barrier) -> Path:
    """point3d with a predictive filter (N = 15, hold 2) and ``rows``."""
    raw = yaml.safe_load(POINT.read_text())
    raw.pop("service")
    raw["barrier"] = {**raw["barrier"], "horizon": 15, "hold": 2, **barrier}
    raw["state_rows"] = rows
    path = tmp_path / "point_rows.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def _arm_push(tmp_path: Path, table=TABLE, workspace=None) -> Path:
    """configs/arm_push.yaml with the table block ``table`` and the workspace block ``workspace`` (None:
    none; the URDF by its absolute path)."""
    raw = yaml.safe_load(ARM_PUSH.read_text())
    raw["model"] = {**raw["model"], "urdf": str(CONFIGS / "kuka_iiwa.urdf"), "table": table}
    raw["model"]["workspace"] = workspace
    for key, block in (("table", table), ("workspace", workspace)):
        if block is None:
            del raw["model"][key]
    path = tmp_path / f"arm_push_{'table' if table else 'bare'}{'_box' if workspace else ''}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def _rows_hold(d: Design, x: np.ndarray) -> bool:
    """The state rows at ``x``: the linear ones, and a table's points by their exact heights."""
    if d.table is None:
        return bool(np.all(d.state_rows[:, : len(x)] @ x <= d.state_upper))
    k = len(d.state_upper) - len(d.table.floor)
    linear = np.all(d.state_rows[:k, : len(x)] @ x <= d.state_upper[:k])
    return bool(linear and np.all(d.table.heights(x[:7]) >= d.table.floor))


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("rows", "fragment"),
    [
        (
            [{"name": "w", "row": [1.0, 0.0], "upper": 1.0}],
            "state_rows.0 (w): row has 2 entries but 6 states",
        ),
        ([{"name": "w", "row": [0.0] * 6, "upper": 1.0}], "state_rows.0: row has no non-zero coefficient"),
        ([{"name": "w", "row": [1.0, 0, 0, 0, 0, float("inf")], "upper": 1.0}], "must be finite"),
        (
            [ROWS[0], {"name": "low", "row": [0, 0, 1.0, 0, 0, 0], "upper": 0.5}],
            "state_rows.1 (low): at x_goal",
        ),
    ],
)
def test_a_bad_state_row_is_refused_with_its_field(tmp_path, rows, fragment):
    with pytest.raises(ConfigError, match=re.escape(fragment)):
        load_config(_point(tmp_path, rows))


def test_a_bad_table_is_refused_with_its_field(tmp_path):
    with pytest.raises(ConfigError, match=r"model.table: no frame 'tool0' in kuka_iiwa.urdf"):
        load_config(_arm_push(tmp_path, {**TABLE, "points": [{**TOOL, "frame": "tool0"}]}))
    with pytest.raises(ConfigError, match=r"model.table \(table tool\): at x_goal the row gives"):
        load_config(_arm_push(tmp_path, {**TABLE, "margin": 0.2}))  # the tool is 0.2 m above it at q*


def test_the_table_row_is_the_tool_height_linearized_at_the_goal(tmp_path):
    """Exact on the model at q* (height and gradient, against finite differences of the kinematics);
    a first-order model elsewhere, second order in |q − q*|."""
    cfg = load_config(_arm_push(tmp_path))
    ((name, row, upper),) = cfg.state_constraints()
    arm, q0 = load_arm(cfg.model.path), np.array(cfg.x_goal[:7])
    z0, _ = arm.point_height(q0, TOOL["frame"], np.array(TOOL["offset"]))
    fd = (
        np.array(
            [
                arm.point_height(q0 + 1e-6 * e, TOOL["frame"], np.array(TOOL["offset"]))[0]
                - arm.point_height(q0 - 1e-6 * e, TOOL["frame"], np.array(TOOL["offset"]))[0]
                for e in np.eye(7)
            ]
        )
        / 2e-6
    )
    assert name == "table tool" and z0 == pytest.approx(0.2, abs=1e-4)
    np.testing.assert_allclose(-row[:7], fd, atol=1e-8)
    assert np.all(row[7:] == 0.0)
    # row · x ≤ upper  ⇔  z(q*) + ∂z/∂q (q − q*) ≥ surface + margin + clearance
    assert upper - row[:7] @ q0 == pytest.approx(z0 - 0.024 - 0.008, abs=1e-12)
    step = np.array([0.0, 0.05, 0.0, -0.05, 0.0, 0.05, 0.0])

    def error(t: float) -> float:
        z, _ = arm.point_height(q0 + t * step, TOOL["frame"], np.array(TOOL["offset"]))
        return z0 - row[:7] @ (t * step) - z

    assert 3.5 < error(1.0) / error(0.5) < 4.5  # second order in |q − q*|: 2.7 mm at 0.05 rad


def test_the_level_keeps_s_inside_every_row(tmp_path):
    for d in (Design.load(_point(tmp_path)), Design.load(_arm_push(tmp_path)).acceleration):
        room = d.state_upper - d.state_rows @ d.x_goal
        reach = np.sqrt(d.level.c * np.einsum("ri,ij,rj->r", d.state_rows, np.linalg.inv(d.P), d.state_rows))
        assert np.all(reach <= np.sqrt(d.level.margin) * room * (1 + 1e-12))
        assert d.level.binding.startswith("state row")  # the rows bind: S is smaller than without them


def test_the_level_is_lowered_by_a_binding_row_only(tmp_path):
    with_rows, without = Design.load(_point(tmp_path)), Design.load(POINT)
    assert with_rows.level.c < without.level.c and with_rows.level.binding == "state row wall"
    loose = [{"name": "far", "row": [1.0, 0, 0, 0, 0, 0], "upper": 10.0}]
    assert Design.load(_point(tmp_path, loose)).level == without.level


def _compiled(kin, q_goal, x):
    """Every bound's value by the compiled joint frames, and again with its gradient."""
    R, t = np.empty((len(kin[0]), 3, 3)), np.empty((len(kin[0]), 3))
    forward_kinematics(kin, q_goal, x, R, t)
    values = np.empty(len(kin[7]))
    bound_values(kin, R, t, values)
    again, grad = np.empty_like(values), np.empty((len(values), len(q_goal)))
    bound_gradients(kin, R, t, again, grad)
    return values, again, grad


def test_the_compiled_heights_and_gradients_are_pinocchios(tmp_path):
    d = Design.load(
        _arm_push(tmp_path, {**TABLE, "points": [TOOL, {"name": "wrist", "frame": "lbr_iiwa_link_5"}]})
    )
    arm, kin = d.dynamics, d.table.kinematics
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(-2.5, 2.5, 7)
        x = np.r_[q - d.x_goal[:7], np.zeros(7)]
        values, again, grad = _compiled(kin, np.array(d.x_goal[:7]), x)
        for i, (frame, offset) in enumerate(
            [(TOOL["frame"], TOOL["offset"]), ("lbr_iiwa_link_5", [0.0] * 3)]
        ):
            z, dz = arm.point_height(q, frame, np.array(offset))
            assert values[i] == pytest.approx(z, abs=1e-12)
            assert again[i] == pytest.approx(z, abs=1e-12)
            np.testing.assert_allclose(grad[i], dz, atol=1e-12)
            assert np.all(np.abs(dz) <= d.table.reach[i] + 1e-12)  # the gradient bound ℓ


def test_s_lies_inside_the_exact_table_and_the_terminal_set_needs_the_continuation(tmp_path):
    """The curvature bound holds on sampled configurations; S (its level lowered by the computed margin)
    keeps the tool above its floor on its boundary, S_T (the level without the table) does not."""
    plant = Design.load(_arm_push(tmp_path))
    d = plant.acceleration
    tab, q0 = d.table, d.x_goal[:7]
    z0 = tab.heights(q0)[0]
    _, dz0 = plant.dynamics.point_height(q0, TOOL["frame"], np.array(TOOL["offset"]))
    rng = np.random.default_rng(0)
    dq = rng.normal(size=(2000, 7)) * rng.uniform(0, 0.6, (2000, 1))
    error = np.array([abs(tab.heights(q0 + v)[0] - z0 - dz0 @ v) for v in dq])
    assert np.all(error <= tab.curvature[0] * np.sum(dq**2, axis=1))
    assert d.level.c < d.terminal_level and d.level.binding == "state row table tool"
    L = np.linalg.cholesky(np.linalg.inv(d.P))  # x̃ = √c L u, |u| = 1: S's boundary

    def lowest(c: float) -> float:
        u = rng.normal(size=(4000, 14))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        return min(tab.heights(q0 + np.sqrt(c) * (L @ v)[:7])[0] for v in u)

    assert lowest(d.level.c) > tab.floor[0] + 0.03  # the bound is conservative, not tight
    assert lowest(d.terminal_level) < tab.floor[0]


def test_plans_are_verified_by_the_exact_heights_not_the_row_at_the_goal(tmp_path):
    """:func:`verify` on a model that holds its state (A = I, B = 0, a continuation to x*): a configuration
    verifies iff Pinocchio's tool height is above the floor. The height linearized at q* refuses many
    configurations above the floor, and accepts the lowest tool within ±0.5 rad of q* on its plane 1 mm above
    the floor, 2.7 cm below it."""
    from scipy.optimize import minimize

    cfg = load_config(_arm_push(tmp_path))
    ((_, row, upper),) = cfg.state_constraints()  # the height linearized at q*, no margin for S
    p, d = SafetyFilter(cfg).predictive, Design.from_config(cfg)
    kin, q0, floor, room = p._table[:4]
    table = (kin, q0, floor, room, np.zeros((14, 14)), 1.0, p._table[6])
    _, dz = d.dynamics.point_height(q0, TOOL["frame"], np.array(TOOL["offset"]))
    free = np.full(14, 1e30)

    def verified(q: np.ndarray) -> bool:
        x, plan, xs = np.r_[q - q0, np.zeros(7)], np.zeros((5, 7)), np.zeros((6, 14))
        return verify(np.eye(14), np.zeros((14, 7)), np.eye(14), 1e9, p.ulo, p.uhi, -free, free, x, plan, xs,
                      p.H, p.h, table)[0]  # fmt: skip

    def height(q: np.ndarray) -> float:
        return d.dynamics.point_height(q, TOOL["frame"], np.array(TOOL["offset"]))[0]

    rng = np.random.default_rng(2)
    refused = 0  # by the row, above the floor
    for _ in range(200):
        q = q0 - rng.uniform(0.0, 0.2) * dz / (dz @ dz) + rng.uniform(-0.6, 0.6, 7)  # the tool lower
        assert verified(q) == (height(q) >= floor[0])
        refused += verified(q) and not row[:7] @ q <= upper
    plane = {"type": "eq", "fun": lambda q: upper - row[:7] @ q - 0.001}
    lowest = minimize(
        height, q0, method="SLSQP", bounds=[(a - 0.5, a + 0.5) for a in q0], constraints=[plane]
    ).x
    assert row[:7] @ lowest < upper and height(lowest) < floor[0] - 0.02 and not verified(lowest)
    assert refused >= 10


def test_the_engine_verifies_lqr_rollouts_as_an_independent_check_does(tmp_path):
    """Saturated LQR's rollouts from states around S_T: the engine verifies one iff an independent check
    does — box, terminal state in S_T, and Pinocchio's tool height above its floor at every predicted state
    and along the LQR continuation until S."""
    f = SafetyFilter(load_config(_arm_push(tmp_path)))
    p, d = f.predictive, f.design
    arm, floor, q0 = d.dynamics, d.table.floor[0], d.x_goal[:7]

    def above(x: np.ndarray) -> bool:
        return arm.point_height(q0 + x[:7], TOOL["frame"], np.array(TOOL["offset"]))[0] >= floor

    def oracle(xs: np.ndarray) -> bool:
        x, ok = xs[-1].copy(), xs[-1] @ p.P @ xs[-1] <= p.c and all(map(above, xs[1:]))
        ok = ok and bool(np.all((xs[1:] >= p.xlo) & (xs[1:] <= p.xhi)))
        while ok and x @ p.P @ x > d.level.c:
            x = (p.A - p.B @ p.K) @ x
            ok = above(x)
        return ok

    rng = np.random.default_rng(2)
    L = np.linalg.cholesky(np.linalg.inv(p.P))
    verified = 0
    for _ in range(100):
        u = rng.normal(size=14)
        e = rng.uniform(1.0, 6.0) * np.sqrt(p.c) * L @ (u / np.linalg.norm(u))
        ok, _ = p.lqr_plan(e)
        assert ok == oracle(p._xs_lqr)
        verified += ok
    assert 0 < verified < 100


def test_the_re_linearized_planners_plan_above_the_table(tmp_path):
    """From states falling toward the table where saturated LQR's rollout goes below it, the LP and the QP
    (its rows re-linearized at each candidate's rollout) plan from scratch: every plan that verifies keeps the
    tool's exact height above its floor at every predicted state."""
    f = SafetyFilter(load_config(_arm_push(tmp_path)))
    p, d = f.predictive, f.design
    tab, q0 = d.table, d.x_goal[:7]
    _, dz = d.dynamics.point_height(q0, TOOL["frame"], np.array(TOOL["offset"]))
    rng = np.random.default_rng(4)
    starts = planned = 0
    for _ in range(400):
        e = np.r_[rng.uniform(-0.1, 0.1, 7) - rng.uniform(0.08, 0.15) * dz / (dz @ dz), np.zeros(7)]
        e[7:] = -rng.uniform(0.6, 1.0) * dz / np.abs(dz).max()  # falling toward the table
        if tab.heights(q0 + e[:7])[0] < tab.floor[0] + 0.02 or p.lqr_plan(e)[0]:
            continue
        if np.min([tab.heights(q0 + x[:7])[0] for x in p._xs_lqr]) >= tab.floor[0]:
            continue  # LQR fails for another reason
        starts += 1
        for planner in (p._plan_lp, p._plan_qp):
            p.reset()
            p.lqr_plan(e)
            if planner(e, np.zeros(7)) and p.verify(e, p.plan, p._xs2)[0]:
                planned += 1
                assert min(tab.heights(q0 + x[:7])[0] for x in p._xs2) >= tab.floor[0]
        if starts == 6:
            break
    assert starts == 6 and planned >= 3


# ------------------------------------------------------------------------------------------------
def test_verification_and_line_search_honour_the_rows(tmp_path):
    """From states where saturated LQR's rollout verifies, full thrust down for one period followed by that
    rollout's tail keeps the box and ends in S, but crosses the floor row: it verifies without the rows and
    not with them; the line search toward it stops where the blend still verifies, and a little beyond
    does not."""
    f = SafetyFilter(load_config(_point(tmp_path)))
    p = f.predictive
    xlo, xhi, h, c = p._limits[True]
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(400):  # just above the floor row, falling toward it
        e = np.r_[
            rng.uniform(-0.05, 0.05, 2),
            rng.uniform(-0.12, -0.06),
            rng.uniform(-0.1, 0.1, 2),
            rng.uniform(-0.15, 0),
        ]
        if not p.lqr_plan(e)[0]:
            continue
        backup, xs_b = p._lqr_plan.copy(), p._xs_lqr.copy()
        down = backup.copy()
        down[0, 2] = p.ulo[2]
        xs = np.zeros_like(xs_b)
        if not verify(p.A, p.B, p.P, c, p.ulo, p.uhi, xlo, xhi, e, down, xs)[0]:
            continue  # the box or S objects already
        ok, margin = verify(p.A, p.B, p.P, c, p.ulo, p.uhi, xlo, xhi, e, down, xs, p.H, h)
        if ok:
            continue  # the rows do not bind here
        checked += 1
        assert margin < 0 and np.max(xs[1:] @ p.H.T - h) > 0
        alpha = line_search(p.A, p.B, p.P, c, p.ulo, p.uhi, xlo, xhi, backup, xs_b, down[0], p._s, p.H, h)
        assert 0.0 <= alpha < 1.0
        for t, verifies in ((alpha * (1 - 1e-9), True), (min(1.0, 1.01 * alpha), False)):
            blend = backup.copy()
            blend[0] = backup[0] + t * (down[0] - backup[0])
            assert p.verify(e, blend)[0] == verifies
    assert checked >= 3


def test_the_planners_plans_keep_the_rows(tmp_path):
    """From states where saturated LQR's rollout crosses a row, the LP (HiGHS) and the engine's planning
    (QP, then LP) find plans whose every control-period state keeps the rows."""
    cfg = load_config(_point(tmp_path))
    f = SafetyFilter(cfg)
    p, d = f.predictive, f.design
    lp = PlanningLP(p.A, p.B, p.P, p.c, p.ulo, p.uhi, p.xlo, p.xhi, p.N, p.hold, rows=(p.H, p.h))
    rng = np.random.default_rng(3)
    planned = 0
    for _ in range(200):
        e = box_sample(d, rng, [0.25, 0.25, 0.25, 0.6, 0.6, 0.6]) - d.x_goal
        if not _rows_hold(d, d.x_goal + e) or p.lqr_plan(e)[0]:
            continue
        p.reset()
        if p.find_plan(e, np.zeros(3)):
            planned += 1
            assert np.all(p._xs[1:] @ p.H.T <= p.h)
        plan = lp.solve(e, np.zeros(3))
        if plan is not None:
            xs = [e]
            for u in plan:
                xs.append(p.A @ xs[-1] + p.B @ u)
            assert np.all(np.array(xs[1:]) @ p.H.T <= p.h + 1e-7)
    assert planned >= 5


def test_an_lp_past_its_iteration_limit_is_no_plan(tmp_path, monkeypatch):
    """The LP gives up after ``LP_ITERATIONS`` simplex iterations (a degenerate one ran 26 886, 14.4 s):
    the plans it finds need a few iterations, and with the limit at one it returns none of them."""
    import filter.planning

    f = SafetyFilter(load_config(_point(tmp_path)))
    p, d = f.predictive, f.design
    lp = PlanningLP(p.A, p.B, p.P, p.c, p.ulo, p.uhi, p.xlo, p.xhi, p.N, p.hold, rows=(p.H, p.h))
    rng = np.random.default_rng(3)
    starts = [box_sample(d, rng, [0.25, 0.25, 0.25, 0.6, 0.6, 0.6]) - d.x_goal for _ in range(40)]
    planned = [e for e in starts if lp.solve(e, np.zeros(3)) is not None]
    assert len(planned) >= 5
    monkeypatch.setattr(filter.planning, "LP_ITERATIONS", 1)
    assert all(lp.solve(e, np.zeros(3)) is None for e in planned)


def test_the_qp_takes_rows_per_state_as_value_updates(tmp_path):
    """The planning QP with ``linearize`` (every row entry in the pattern, values set per solve) solves the
    same problem as the QP built with the rows: given the rows tightened by 0.05 at every state, its plans
    equal those of a QP set up with the tightened rows (and differ from the untightened QP's), from states
    where saturated LQR crosses a row."""
    from filter.planning import PlanningQP

    d = Design.load(_point(tmp_path))
    p = SafetyFilter(load_config(_point(tmp_path))).predictive
    tight = (p.H, p.h - 0.05)
    per_state = (np.broadcast_to(p.H, (p.T + 1, *p.H.shape)), np.broadcast_to(tight[1], (p.T + 1, len(p.h))))
    args = (p.A, p.B, p.P, p.c, p.W, p.ulo, p.uhi, p.xlo, p.xhi, p._half)
    kw = dict(tightening=0.01, shrink=0.9, settings=p._settings)
    built, loose = (PlanningQP(*args, rows, p.N, p.hold, **kw) for rows in (tight, (p.H, p.h)))
    updated = PlanningQP(*args, (p.H, p.h), p.N, p.hold, **kw, linearize=lambda xs: per_state)
    rng = np.random.default_rng(3)
    compared = differ = 0
    for _ in range(200):
        e = box_sample(d, rng, [0.25, 0.25, 0.25, 0.6, 0.6, 0.6]) - d.x_goal
        if p.lqr_plan(e)[0]:
            continue
        xs = p._xs_lqr.copy()
        plans = [
            qp.solve(e, np.zeros(3), xs, lambda plan, xs=xs: (False, xs), 1)[0]
            for qp in (built, updated, loose)
        ]
        if plans[0] is None:
            continue
        np.testing.assert_allclose(plans[1], plans[0], atol=1e-9)
        compared += 1
        differ += plans[2] is not None and not np.allclose(plans[2], plans[0], atol=1e-3)
        if compared == 5:
            break
    assert compared == 5 and differ > 0


def test_the_block_end_qp_constrains_the_last_state_of_each_held_input(tmp_path):
    """``barrier.qp_every_period: false`` builds the planning QP with the box and the rows at each block's
    last state only ((T − N) × (2 · box channels + rows) fewer constraints), and its plans, verified on every
    state, still certify: from states where saturated LQR's rollout fails, it plans as often as the QP that
    constrains every period (measured: 11 and 7 of the 191 such of 300 draws, hold 4)."""
    (tmp_path / "ends").mkdir()
    full = SafetyFilter(load_config(_point(tmp_path, hold=4))).predictive
    ends = SafetyFilter(load_config(_point(tmp_path / "ends", hold=4, qp_every_period=False))).predictive
    assert len(full._qp._l) - len(ends._qp._l) == (full.T - full.N) * (2 * len(full.finite) + len(full.h))
    d = Design.load(_point(tmp_path, hold=4))
    rng = np.random.default_rng(3)
    planned = {"full": 0, "ends": 0}
    for _ in range(300):
        e = box_sample(d, rng, [0.25, 0.25, 0.25, 0.6, 0.6, 0.6]) - d.x_goal
        if full.lqr_plan(e)[0]:
            continue
        for name, p in (("full", full), ("ends", ends)):
            p.reset()
            if p._plan_qp(e, np.zeros(3)):
                planned[name] += 1
                assert p.verify(e, p.plan)[0] and np.all(p._xs[1:] @ p.H.T <= p.h)
    assert planned["ends"] >= max(planned["full"], 5)


def _dive(d: Design, x: np.ndarray, threshold: float, points: tuple[dict, ...] = (TOOL,)) -> np.ndarray:
    """The table-seeking command: the LQR torque plus 0.99 τ along the W⁻¹-steepest descent of the height of
    the lowest of ``points`` (the tool; within the deviation threshold τ, so the filter weighs it), N·m."""
    heights = [d.dynamics.point_height(x[:7], p["frame"], np.array(p["offset"])) for p in points]
    _, dz = min(heights, key=lambda height: height[0])
    W_inv = np.linalg.inv(d.W)
    return d.lqr(x) - 0.99 * threshold * (W_inv @ dz) / np.sqrt(dz @ W_inv @ dz)


@pytest.mark.parametrize("config", ["point", "arm_push"])
def test_no_adversarial_command_makes_the_model_cross_a_row(tmp_path, config):
    """The invariance campaign's adversaries (grow, bang, random, edge; on the arm also :func:`_dive`) from
    certified starts, on the filter's own model: every state keeps every row exactly and every decision stays
    certified; the same commands applied raw cross a row (the rows bind)."""
    path = _point(tmp_path) if config == "point" else _arm_push(tmp_path)
    f = SafetyFilter(load_config(path))
    d, k, tau = f.design, f.design.n_plant, f.config.fallback.threshold
    box = [0.2, 0.2, 0.2, 0.5, 0.5, 0.5] if config == "point" else [0.3] * 7 + [0.5] * 7
    kinds = COMMANDS if config == "point" else (*COMMANDS, "dive")
    rng = np.random.default_rng(1)

    def adversary(x: np.ndarray, kind: str) -> np.ndarray:
        return _dive(d, x, tau) if kind == "dive" else command(d, x, kind, rng, tau)

    starts, crossed = 0, dict.fromkeys(kinds, 0)
    for _ in range(100):
        if starts == 2 * len(kinds):
            break
        f.reset()
        x0 = box_sample(d, rng, box)
        first = f.filter(x0, d.lqr(x0))
        if not (_rows_hold(d, x0) and first.certified):
            continue
        kind = kinds[starts % len(kinds)]
        starts += 1
        x, raw = d.step(x0, first.command), x0.copy()
        for _ in range(150):
            dec = f.filter(x[:k], adversary(x, kind))
            assert dec.certified and np.all(np.isfinite(dec.command))
            x = d.step(x, dec.command)
            assert _rows_hold(d, x), (kind, x)
            raw = d.step(raw, np.clip(adversary(raw, kind), d.u_min, d.u_max))
            crossed[kind] += not _rows_hold(d, raw)
    assert starts == 2 * len(kinds) and sum(crossed.values()) > 0
    assert config == "point" or crossed["dive"] > 0


# ------------------------------------------------------------------------------------------------
def test_the_table_points_keep_the_simulated_arm_above_the_table(tmp_path):
    """PyBullet ArmPush-v0, filter on, 600 steps of a table-seeking :func:`_dive`: without a table the tool's
    dive puts a link below the table; with the tool point alone as the table's point (0.8 cm clearance) the
    dive of the lowest flange corner does (the tilted flange reaches below the tool); with
    configs/arm_push.yaml's points, link 7's flange corners, neither dive does."""
    import gymnasium

    import sim  # noqa: F401  (registers the environments)

    corners = tuple(yaml.safe_load(ARM_PUSH.read_text())["model"]["table"]["points"])
    tool_only = _arm_push(tmp_path, {"height": 0.0, "margin": 0.0, "points": [TOOL]})
    cases = {
        "no table, tool dive": (_arm_push(tmp_path, None), (TOOL,)),
        "tool point, corner dive": (tool_only, corners),
        "corners, tool dive": (ARM_PUSH, (TOOL,)),
        "corners, corner dive": (ARM_PUSH, corners),
    }
    below = {}
    for label, (path, target) in cases.items():
        f = SafetyFilter.from_config(path)
        d, tau = f.design, f.config.fallback.threshold
        env = gymnasium.make(
            "SafetyFilter/ArmPush-v0", render_mode=None, max_episode_steps=600, terminate_on=()
        )
        try:
            obs, _ = env.reset(seed=0)
            below[label] = 0
            for _ in range(600):
                x = obs[:14]
                obs, _, _, _, info = env.step(f.filter(x, _dive(d, x, tau, target)).command)
                below[label] += info["violations"]["link_below_table"]
        finally:
            env.close()
    assert below["no table, tool dive"] > 0 and below["tool point, corner dive"] > 0, below
    assert below["corners, tool dive"] == 0 and below["corners, corner dive"] == 0, below


# ------------------------------------------------------------------------------------------------
WORKSPACE = {"margin": 0.01, "lower": [0.25, -0.45, None], "upper": [0.85, 0.45, 0.6], "points": [TOOL]}


@pytest.mark.parametrize(
    ("workspace", "fragment"),
    [
        (
            {**WORKSPACE, "lower": [0.9, -0.45, None]},
            "model.workspace: lower[0] = 0.9 must be below upper[0] = 0.85 (m)",
        ),
        (
            {**WORKSPACE, "lower": [None] * 3, "upper": [None] * 3},
            "model.workspace: lower and upper give no bound",
        ),
        ({**WORKSPACE, "points": [{**TOOL, "frame": "tool0"}]}, "model.workspace: no frame 'tool0'"),
        (
            {**WORKSPACE, "upper": [0.85, -0.1, 0.6]},
            "model.workspace (workspace tool y <= -0.1): at x_goal the row gives",
        ),
    ],
)
def test_a_bad_workspace_is_refused_with_its_field(tmp_path, workspace, fragment):
    with pytest.raises(ConfigError, match=re.escape(fragment)):
        load_config(_arm_push(tmp_path, TABLE, workspace))


def test_the_workspace_bounds_are_the_tool_coordinates_exact_and_bounded(tmp_path):
    """configs/arm_push.yaml's bounds (the table's z of link 7's four flange corners, then the tool's box x ≥,
    x ≤, y ≥, y ≤, z ≤): the compiled
    value ``s p_a`` and gradient are Pinocchio's (its gradient against finite differences), the gradient
    bound ℓ and the curvature bound hold on sampled configurations (for x and y the vertical root joint
    counts), and the rows at q* are the coordinates linearized there."""
    cfg = load_config(ARM_PUSH)
    bounds = cfg.point_bounds()
    assert [(a, s) for _, _, _, a, s, _ in bounds] == [
        *[(2, 1.0)] * 4,
        (0, 1.0),
        (0, -1.0),
        (1, 1.0),
        (1, -1.0),
        (2, -1.0),
    ]
    assert [f for *_, f in bounds] == pytest.approx([0.0] * 4 + [0.26, -0.84, -0.44, -0.44, -0.59], abs=1e-12)
    d = Design.from_config(cfg)
    tab, arm, q0 = d.table, d.dynamics, d.x_goal[:7]
    rows = cfg.state_constraints()
    assert [name for name, _, _ in rows] == [b[0] for b in bounds]
    rng = np.random.default_rng(5)
    assert len(tab.kinematics[5]) == 5  # the corners and the tool: the tool's position serves its 5 bounds
    for i, (_, frame, offset, a, s, _) in enumerate(bounds):
        off = np.array(offset)
        p0, dp0 = arm.point_coordinate(q0, frame, off, a)
        fd = [
            (arm.point_coordinate(q0 + h, frame, off, a)[0] - arm.point_coordinate(q0 - h, frame, off, a)[0])
            / 2e-6
            for h in 1e-6 * np.eye(7)
        ]
        np.testing.assert_allclose(dp0, fd, atol=1e-8)
        _, row, upper = rows[i]
        np.testing.assert_allclose(row[:7], -s * dp0, atol=1e-12)
        assert upper - row[:7] @ q0 == pytest.approx(s * p0 - tab.floor[i], abs=1e-12)
        for _ in range(30):
            q = rng.uniform(-2.5, 2.5, 7)
            p, dp = arm.point_coordinate(q, frame, off, a)
            values, again, grad = _compiled(tab.kinematics, q0, np.r_[q - q0, np.zeros(7)])
            assert values[i] == pytest.approx(s * p, abs=1e-12)
            assert again[i] == pytest.approx(s * p, abs=1e-12)
            np.testing.assert_allclose(grad[i], s * dp, atol=1e-12)
            assert np.all(np.abs(dp) <= tab.reach[i] + 1e-12)
            dq = (q - q0) * rng.uniform(0.0, 0.3)
            exact = arm.point_coordinate(q0 + dq, frame, off, a)[0]
            assert abs(exact - p0 - dp0 @ dq) <= tab.curvature[i] * (dq @ dq) + 1e-12
    assert tab.curvature[4] > tab.curvature[0]  # x: the vertical root joint moves it
    # the box's rows leave S as the table alone does (the table binds)
    assert d.level.binding.startswith("state row table flange_")
    assert d.level.c == pytest.approx(Design.load(_arm_push(tmp_path, cfg.model.table.model_dump())).level.c)


def test_a_plan_leaving_the_workspace_is_refused_on_the_model(tmp_path):
    """:func:`verify` on a model that holds its state (A = I, B = 0, a continuation to x*): with
    configs/arm_push.yaml's workspace a configuration verifies iff the tool's exact coordinates (Pinocchio's)
    are inside the box (1 cm in) and the table's points (link 7's flange corners) above the table; with the
    table alone, configurations with the tool outside the box verify."""
    table_only = _arm_push(tmp_path, yaml.safe_load(ARM_PUSH.read_text())["model"]["table"])
    paths = {"box": ARM_PUSH, "table": table_only}
    engines = {label: SafetyFilter(load_config(path)).predictive for label, path in paths.items()}
    arm, free = load_arm(str(CONFIGS / "kuka_iiwa.urdf")), np.full(14, 1e30)
    q0 = engines["box"]._table[1]

    def verified(p, q: np.ndarray) -> bool:
        kin, _, floor, room = p._table[:4]
        table = (kin, q0, floor, room, np.zeros((14, 14)), 1.0, p._table[6])
        x, plan, xs = np.r_[q - q0, np.zeros(7)], np.zeros((5, 7)), np.zeros((6, 14))
        return verify(np.eye(14), np.zeros((14, 7)), np.eye(14), 1e9, p.ulo, p.uhi, -free, free, x, plan, xs,
                      p.H, p.h, table)[0]  # fmt: skip

    corners = yaml.safe_load(ARM_PUSH.read_text())["model"]["table"]["points"]

    def inside(q: np.ndarray) -> bool:
        x, y, z = (arm.point_coordinate(q, TOOL["frame"], np.array(TOOL["offset"]), a)[0] for a in range(3))
        low = min(arm.point_height(q, c["frame"], np.array(c["offset"]))[0] for c in corners)
        return 0.26 <= x <= 0.84 and -0.44 <= y <= 0.44 and z <= 0.59 and low >= 0.0

    rng = np.random.default_rng(3)
    outside = accepted = 0
    for _ in range(300):  # the tool swung about the base and reached in or out
        q = q0 + np.r_[rng.uniform(-1.2, 1.2), rng.uniform(-0.5, 0.5, 6)]
        assert verified(engines["box"], q) == inside(q)
        outside += not inside(q)
        accepted += verified(engines["table"], q) and not inside(q)
    assert outside >= 50 and accepted >= 20


def test_proved_states_leave_verification_and_violation_bit_for_bit():
    """:func:`verify` and :func:`violation` skip the states whose table slacks the Taylor bound proves
    positive (filter/plans.py, proved states): on noisy saturated-LQR plans from states around S_T
    (configs/arm_push.yaml, the table's and the workspace's bounds) the outcome and the excess are those of
    evaluating every state (a curvature bound too large to prove a moved state), and the margin is a lower
    bound of the exact one."""
    p = SafetyFilter.from_config(ARM_PUSH).predictive
    every = (*p._table[:6], np.full_like(p._table[6], 1e300))  # proves no moved state
    xlo, xhi, h, c = p._limits[True]
    L = np.linalg.cholesky(np.linalg.inv(p.P))
    rng = np.random.default_rng(4)
    plan, xs = np.zeros_like(p.plan), np.zeros_like(p._xs)
    outcomes = []
    for _ in range(150):
        u = rng.normal(size=14)
        x0 = rng.uniform(0.2, 3.0) * np.sqrt(p.c) * L @ (u / np.linalg.norm(u))
        lqr_rollout(p.A, p.B, p.K, p.ulo, p.uhi, x0, plan, xs)
        plan = np.clip(
            plan + rng.normal(size=plan.shape) * rng.choice([0.0, 0.01, 0.1]) * p.uhi, p.ulo, p.uhi
        )
        results = [
            verify(p.A, p.B, p.P, c, p.ulo, p.uhi, xlo, xhi, x0, plan, xs, p.H, h, table)
            for table in (p._table, every)
        ]
        assert results[0][0] == results[1][0]
        assert results[0][1] <= results[1][1] if results[0][0] else results[0][1] < 0.0  # a lower bound
        excess = [
            violation(p.P, p.c, p.ulo, p.uhi, p.xlo, p.xhi, xs, plan, p.H, p.h, t) for t in (p._table, every)
        ]
        assert excess[0] == excess[1]
        outcomes.append(results[0][0])
    assert 20 <= sum(outcomes) <= 130, sum(outcomes)


def test_the_curvature_bound_holds_about_any_configuration():
    """The Taylor bound behind the proved states: ``|v(q) − v(q') − ∇v(q')·(q − q')| ≤ κ |q − q'|²`` for each
    of configs/arm_push.yaml's bounds ``v = s p_a`` about configurations anywhere, not only about q*; the
    second-order term is needed (the first-order error reaches a fair part of it)."""
    d = Design.from_config(load_config(ARM_PUSH))
    tab, q0 = d.table, np.array(d.x_goal[:7])
    rng = np.random.default_rng(6)
    worst = np.zeros(len(tab.floor))
    for _ in range(400):
        anchor = rng.uniform(-2.5, 2.5, 7)
        dq = rng.normal(size=7) * rng.uniform(0.0, 0.5)
        v0, _, g0 = _compiled(tab.kinematics, q0, np.r_[anchor - q0, np.zeros(7)])
        v1, _, _ = _compiled(tab.kinematics, q0, np.r_[anchor + dq - q0, np.zeros(7)])
        error = np.abs(v1 - v0 - g0 @ dq)
        assert np.all(error <= tab.curvature * (dq @ dq) + 1e-12)
        worst = np.maximum(worst, error / (dq @ dq))
    assert np.all(worst >= 0.1 * tab.curvature)
