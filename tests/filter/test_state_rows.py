"""Linear state rows ``H x ≤ h`` (``state_rows``, ``model.table``): validated at load, respected by the level
of S, by the predictive engine's verification, line search, planners and recovery, and never violated by the
filter's model under adversarial commands; the table row on the arm keeps the real (PyBullet) arm above the
table under a table-seeking command."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from filter import Design, SafetyFilter, load_config
from filter.config import ConfigError
from filter.dynamics import load_arm
from filter.invariance import COMMANDS, box_sample, command
from filter.planning import CondensedLP
from filter.plans import line_search, verify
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


def _arm_push(tmp_path: Path, table=TABLE) -> Path:
    """configs/arm_push.yaml with a table block (the URDF by its absolute path)."""
    raw = yaml.safe_load(ARM_PUSH.read_text())
    raw["model"] = {**raw["model"], "urdf": str(CONFIGS / "kuka_iiwa.urdf"), "table": table}
    path = tmp_path / "arm_push_table.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def _rows_hold(d: Design, x: np.ndarray) -> bool:
    return bool(np.all(d.state_rows[:, : len(x)] @ x <= d.state_upper))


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
    a first-order model elsewhere, whose error the margin must cover."""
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
    lp = CondensedLP(p.A, p.B, p.P, p.c, p.ulo, p.uhi, p.xlo, p.xhi, p.N, p.hold, rows=(p.H, p.h))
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


def _dive(d: Design, x: np.ndarray, threshold: float) -> np.ndarray:
    """The table-seeking command: the LQR torque plus 0.99 τ along the W⁻¹-steepest descent of the tool's
    height (within the deviation threshold τ, so the filter weighs it), N·m."""
    _, dz = d.dynamics.point_height(x[:7], TOOL["frame"], np.array(TOOL["offset"]))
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
def test_the_table_row_keeps_the_simulated_arm_above_the_table(tmp_path):
    """PyBullet ArmPush-v0, filter on: the table-seeking :func:`_dive` puts a link below the table without the
    table row and not with it."""
    gymnasium = pytest.importorskip("gymnasium")
    import sim  # noqa: F401  (registers the environments)

    lowest = {}
    for label, path in (("without", ARM_PUSH), ("with", _arm_push(tmp_path))):
        f = SafetyFilter.from_config(path)
        d, tau = f.design, f.config.fallback.threshold
        env = gymnasium.make(
            "SafetyFilter/ArmPush-v0", render_mode=None, max_episode_steps=600, terminate_on=()
        )
        try:
            obs, _ = env.reset(seed=0)
            below = 0
            for _ in range(600):
                x = obs[:14]
                obs, _, _, _, info = env.step(f.filter(x, _dive(d, x, tau)).command)
                below += info["violations"]["link_below_table"]
        finally:
            env.close()
        lowest[label] = below
    assert lowest["without"] > 0 and lowest["with"] == 0
