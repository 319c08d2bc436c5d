"""The predictive safety filter (filter.predictive, barrier.horizon > 0): invariance on the model,
exactness of the line search, verified plans only, recovery, N = 0 unchanged, bad input."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from filter import FilterConfig, Mode, Reason, SafetyFilter
from filter.invariance import box_sample, campaign, command, random_plant
from filter.plans import line_search, lqr_rollout, verify, violation
from tests.conftest import CONFIGS

DATA = Path(__file__).resolve().parent / "data"


def make(path: Path, **barrier) -> SafetyFilter:
    raw = yaml.safe_load(path.read_text())
    raw["barrier"] = {**raw.get("barrier", {}), **barrier}
    raw["source"] = str(path)
    return SafetyFilter(FilterConfig.model_validate(raw))


@pytest.mark.parametrize(
    "path, barrier, starts",
    [
        (CONFIGS / "cartpole.yaml", {"horizon": 25, "hold": 10}, 6),
        (CONFIGS / "cartpole_tight.yaml", {}, 6),
        (DATA / "cartpole_25hz.yaml", {}, 6),
    ],
)
def test_invariance_on_the_model(path, barrier, starts):
    r = campaign(make(path, **barrier), starts, 200, seed=1)
    assert r.starts == starts
    assert r.violations == 0 and r.lost == 0 and r.non_finite == 0


@pytest.mark.parametrize("seed", range(20))
def test_invariance_on_random_plants(seed):
    r = campaign(SafetyFilter(random_plant(seed)), 2, 100, seed)
    assert r.violations == 0 and r.lost == 0 and r.non_finite == 0


def test_line_search_is_exact_against_a_grid():
    f = make(CONFIGS / "cartpole_tight.yaml")
    p, rng = f.predictive, np.random.default_rng(3)
    checked = 0
    for _ in range(200):
        e = box_sample(f.design, rng) - f.design.x_goal
        p.reset()
        if not p.find_plan(e, np.zeros(1)):
            continue
        backup, xs = p.plan.copy(), p._xs.copy()
        u_pi = rng.uniform(p.ulo * 1.5, p.uhi * 1.5)
        alpha = line_search(p.A, p.B, p.P, p.c, p.ulo, p.uhi, p.xlo, p.xhi, backup, xs, u_pi, p._s)
        grid = np.linspace(0, 1, 2001)
        ok = []
        for a in grid:
            cand = backup.copy()
            cand[0] = backup[0] + a * (u_pi - backup[0])
            ok.append(p.verify(e, cand)[0])
        ok = np.array(ok)
        # the feasible α form an interval [0, α*]: every grid point below α* verifies, none above
        assert ok[grid <= alpha - 1e-9].all()
        assert not ok[grid > alpha + 1e-9].any()
        checked += 1
        if checked == 15:
            break
    assert checked >= 5


def test_every_certified_command_comes_from_a_verified_plan():
    f = make(CONFIGS / "cartpole.yaml", horizon=25, hold=10)
    p, d, rng = f.predictive, f.design, np.random.default_rng(4)
    for _ in range(40):
        f.reset()
        x = box_sample(f.design, rng)
        dec = f.filter(x, command(f.design, x, "random", rng))
        if dec.certified and d.barrier(x) < 0:
            # the applied input followed by the (shifted) backup's inputs verifies from x
            plan = np.vstack([dec.command - d.u_goal, p.plan[:-1]])
            assert p.verify(x - d.x_goal, plan)[0]
            assert dec.plan_margin >= 0


def test_recovery_is_never_worse_than_saturated_lqr():
    f = make(CONFIGS / "cartpole_tight.yaml")
    p, rng = f.predictive, np.random.default_rng(5)
    recoveries = 0
    for _ in range(60):
        e = rng.uniform(-1, 1, 4) * np.array([1.0, 1.5, 0.2, 2.0]) * 1.2
        p.reset()
        if p.step(e, np.zeros(1)) != p.RECOVERY:
            continue
        recoveries += 1
        plan_l, xs_l = np.zeros((p.T, 1)), np.zeros((p.T + 1, 4))
        lqr_rollout(p.A, p.B, p.K, p.ulo, p.uhi, e, plan_l, xs_l)
        v_lqr = violation(p.P, p.c, p.ulo, p.uhi, p.xlo, p.xhi, xs_l, plan_l)
        if not np.array_equal(p.u, plan_l[0]):  # the QP's input was chosen: its plan is no worse
            assert violation(p.P, p.c, p.ulo, p.uhi, p.xlo, p.xhi, p._xs, p.plan) <= v_lqr
        assert not verify(p.A, p.B, p.P, p.c, p.ulo, p.uhi, p.xlo, p.xhi, e, plan_l, xs_l)[0]
    assert recoveries > 0


def test_horizon_zero_is_the_one_step_filter_bit_for_bit():
    """A config without the predictive keys and one with ``horizon: 0`` decide alike, bit for bit."""
    raw = yaml.safe_load((CONFIGS / "cartpole.yaml").read_text())
    for key in ("horizon", "hold"):
        raw["barrier"].pop(key, None)
    a = SafetyFilter(FilterConfig.model_validate(raw))
    b = make(CONFIGS / "cartpole.yaml", horizon=0, hold=3)
    assert a.predictive is None and b.predictive is None
    rng = np.random.default_rng(6)
    for _ in range(300):
        x = box_sample(a.design, rng) * rng.choice([0.02, 0.1, 1.0])
        u = command(a.design, x, "random", rng)
        da, db = a.filter(x, u), b.filter(x, u)
        assert np.array_equal(da.command, db.command) and da.reason is db.reason
        assert da.certified == (da.barrier >= 0)


def test_pass_outside_S_is_bit_for_bit_and_inside_S_unchanged():
    f = make(CONFIGS / "cartpole.yaml", horizon=25, hold=10)
    d = f.design
    x = d.x_goal + np.array([1.5, 0.0, 0.0, 0.0])
    assert d.barrier(x) < 0
    u = d.lqr(x) + 1e-3
    dec = f.filter(x, u)
    assert dec.mode is Mode.PASS and dec.reason is Reason.OK and dec.certified
    assert dec.command.tobytes() == u.tobytes()
    g = make(CONFIGS / "cartpole.yaml")
    y = d.x_goal + np.array([0.01, 0.0, 0.0, 0.0])
    assert f.filter(y, d.lqr(y)).command.tobytes() == g.filter(y, d.lqr(y)).command.tobytes()


@pytest.mark.parametrize("bad", [[np.nan], [1.0, 2.0], "x", [np.inf]])
def test_bad_command_outside_S_is_the_backup_never_the_raw_one(bad):
    f = make(CONFIGS / "cartpole.yaml", horizon=25, hold=10)
    d = f.design
    x = d.x_goal + np.array([1.5, 0.2, 0.05, 0.0])
    dec = f.filter(x, bad)
    assert dec.reason is Reason.BAD_COMMAND and dec.mode is Mode.FALLBACK
    assert np.all(np.isfinite(dec.command)) and dec.certified
    dec = f.filter([np.nan] * 4, [0.0])
    assert dec.reason is Reason.BAD_STATE and not dec.certified


def test_deviation_outside_S_applies_the_backup_plan():
    f = make(CONFIGS / "cartpole.yaml", horizon=25, hold=10)
    d = f.design
    x = d.x_goal + np.array([1.5, 0.2, 0.05, 0.0])
    dec = f.filter(x, d.lqr(x) + 9.9)
    assert dec.reason is Reason.DEVIATION and dec.certified
    dec = f.filter(d.step(x, dec.command), d.lqr(x))
    assert dec.reason is Reason.HYSTERESIS and dec.certified


def tracking_law(p, e, backup, nominal):
    """The backup tracked from ``e``, computed independently of :func:`filter.plans.track`:
    ``ũ_j = clip(plan_j − K(x̃_j − x̂_{j+1}))`` (the shifted plan's nominal), and its rollout."""
    plan, xs = np.empty_like(backup), np.empty((len(backup) + 1, len(e)))
    xs[0] = e
    for j in range(len(backup)):
        plan[j] = np.clip(backup[j] - p.K @ (xs[j] - nominal[j + 1]), p.ulo, p.uhi)
        xs[j + 1] = p.A @ xs[j] + p.B @ plan[j]
    return plan, xs


def test_a_disturbed_backup_is_repaired_by_tracking_it_with_the_lqr_feedback():
    """Off the predicted state the shifted backup fails (the unstable pole amplifies the error over its
    1 s), but the backup tracked by ũ_j = clip(plan_j − K(x̃_j − x̂_j)) verifies: no plan from scratch."""
    f = make(CONFIGS / "cartpole.yaml", horizon=25, hold=10)
    p, rng = f.predictive, np.random.default_rng(5)

    def from_scratch(*_):
        raise AssertionError("planned from scratch")

    repaired = 0
    for _ in range(200):
        p.reset()
        e = box_sample(f.design, rng) - f.design.x_goal
        if not p.find_plan(e, np.zeros(1)):
            continue
        p._apply(p.PASS)  # the first input applied, the plan shifted into the backup
        nominal = p._xs.copy()
        e1 = nominal[1] + rng.normal(scale=[1e-3, 1e-2, 1e-3, 1e-2])
        if p.verify(e1, p.plan, strict=False)[0] or p.lqr_plan(e1)[0]:  # tracking needed
            continue
        backup = p.plan.copy()
        p._plan_lp = p._plan_qp = from_scratch
        try:
            found = p.find_plan(e1, np.zeros(1))
        except AssertionError:
            found = False
        finally:
            del p._plan_lp, p._plan_qp
        if not found:
            continue
        expected, _ = tracking_law(p, e1, backup, nominal)
        np.testing.assert_allclose(p.plan, expected, rtol=0, atol=1e-9)
        assert p.verify(e1, p.plan)[0]
        repaired += 1
        if repaired == 5:
            break
    assert repaired == 5


def test_planning_from_scratch_waits_for_steps_not_for_failures():
    """The re-planning limit counts steps since the last plan from scratch: one at an episode's start does
    not keep the engine from planning after a push hundreds of steps later (it did: the wait counted only
    failed steps, and the tight cart-pole sat in recovery from a certifiable state)."""
    f = make(CONFIGS / "cartpole_tight.yaml")
    p, rng = f.predictive, np.random.default_rng(6)
    calls = []
    plan_qp = p._plan_qp  # the first planner from scratch (then the LP)
    p._plan_qp = lambda e, u: calls.append(1) or plan_qp(e, u)

    def needs_planning() -> np.ndarray:
        while True:  # certified, but neither S nor saturated LQR's rollout: the planners plan
            e = box_sample(f.design, rng) - f.design.x_goal
            p.reset()
            calls.clear()
            if not p.lqr_plan(e)[0] and p.find_plan(e, np.zeros(1)) and calls:
                return e

    e = needs_planning()
    for _ in range(50):  # the plan holds: no planning
        assert p.find_plan(e, np.zeros(1))
    assert len(calls) == 1
    p.has_plan = False  # the backup is gone (a push): the engine plans at once
    assert p.find_plan(e, np.zeros(1)) and len(calls) == 2
    p.has_plan = False  # and again right after: now it waits
    assert not p.find_plan(e, np.zeros(1)) and len(calls) == 2


def test_failed_plans_from_scratch_double_the_wait_and_a_verified_plan_resets_it():
    """From a state no planner can save, a plan from scratch runs at once after a reset, then after waits
    of 10, 20, 40, 40 … steps (replan_period 5 doubled per failure, up to max_replan_period 40); once a
    plan verifies, the next plan from scratch may run replan_period steps later again."""
    f = make(CONFIGS / "cartpole_tight.yaml")
    p = type(f.predictive)(f.design, 25, 1, replan_period=5, max_replan_period=40)
    hopeless = np.array([0.0, 50.0, 0.0, 0.0])  # the cart at 50 m/s: far beyond the box
    calls: list[int] = []  # the steps at which a plan from scratch ran
    step = [0]
    plan_qp = p._plan_qp
    p._plan_qp = lambda e, u: calls.append(step[0]) or plan_qp(e, u)
    p.reset()
    for step[0] in range(400):
        assert not p.find_plan(hopeless, np.zeros(1))
    assert calls[0] == 0  # at once after a reset
    assert np.diff(calls).tolist() == [10, 20, 40, 40, 40, 40, 40, 40, 40, 40, 40]
    rng = np.random.default_rng(6)
    while True:  # a certified state that needs the planners: the wait is back to replan_period
        e = box_sample(f.design, rng) - f.design.x_goal
        if not p.lqr_plan(e)[0]:
            p._since = 10**6
            if p.find_plan(e, np.zeros(1)):
                break
    p.has_plan = False
    calls.clear()
    for step[0] in range(25):
        p.find_plan(hopeless, np.zeros(1))
    assert calls == [4, 14]  # the 5th step after the verified plan, then 10 steps later
    with pytest.raises(ValueError, match="replan_period"):
        type(p)(f.design, 25, replan_period=20, max_replan_period=10)


def test_recovery_follows_the_failed_backup_tracked_while_it_does_no_worse_than_lqr():
    """Off a backup that neither verifies nor can be tracked into a verified plan (a push), with no plan
    from scratch allowed yet, recovery applies the backup tracked by the LQR feedback when its predicted
    violation is no larger than saturated LQR's (before, it dropped the backup and applied LQR)."""
    f = make(CONFIGS / "cartpole_tight.yaml")
    p, rng = f.predictive, np.random.default_rng(7)
    used = 0
    for _ in range(400):
        p.reset()
        e = box_sample(f.design, rng) - f.design.x_goal
        if not p.find_plan(e, np.zeros(1)):
            continue
        p._apply(p.PASS)
        backup, nominal = p.plan.copy(), p._xs.copy()
        e1 = nominal[1] + rng.normal(scale=[0.02, 0.2, 0.02, 0.3])
        p._since = 0  # a plan from scratch ran just now: this step may not plan
        if p.step(e1, np.zeros(1)) != p.RECOVERY:
            continue
        tracked, xs = tracking_law(p, e1, backup, nominal)
        plan_l, xs_l = np.zeros((p.T, 1)), np.zeros((p.T + 1, 4))
        lqr_rollout(p.A, p.B, p.K, p.ulo, p.uhi, e1, plan_l, xs_l)
        v_lqr = violation(p.P, p.c, p.ulo, p.uhi, p.xlo, p.xhi, xs_l, plan_l)
        v_tracked = violation(p.P, p.c, p.ulo, p.uhi, p.xlo, p.xhi, xs, tracked)
        expected = tracked[0] if v_tracked <= v_lqr else plan_l[0]
        np.testing.assert_allclose(p.u, expected, rtol=0, atol=1e-9)
        used += v_tracked <= v_lqr
        if used == 5:
            break
    assert used == 5


def disturbed_episode(f: SafetyFilter, seed: int, steps: int = 120) -> list[tuple[np.ndarray, np.ndarray]]:
    """From a certified box start outside S, ``steps`` decisions of ``f`` in closed loop on its model,
    mostly the edge command (which outside S the engine passes or projects), every 7th a random one
    (beyond the threshold: the backup), and a push every 25 steps (backups fail: tracking, recovery, the
    planning QP). Returns the (state, command) pairs decided."""
    d, rng = f.design, np.random.default_rng(seed)
    while True:
        f.reset()
        x = box_sample(d, rng)
        if d.barrier(x) < 0 and f.filter(x, d.lqr(x)).certified:
            break
    f.reset()
    pairs = []
    for k in range(steps):
        u = command(d, x, "random" if k % 7 == 6 else "edge", rng, f.config.fallback.threshold)
        pairs.append((x, u))
        x = d.step(x, f.filter(x, u).command)
        if k % 25 == 10:
            x = x + rng.normal(scale=[0.05, 0.4, 0.04, 0.5])
    return pairs


def test_a_reset_filter_decides_as_a_new_one_bit_for_bit(monkeypatch):
    """After an episode with plans, backups, recovery and planning QPs whose adaptive rho moved (OSQP's
    scaling and factorization follow each solve), ``reset`` (no rebuild) leaves a filter that decides
    exactly as a new one: commands bit for bit, modes, reasons, certificates, margins, QP iterations.
    Without the QP solver's reset the same decisions differ: the comparison sees the solver's state."""
    used, stale = make(CONFIGS / "cartpole_tight.yaml"), make(CONFIGS / "cartpole_tight.yaml")
    for f in (used, stale):
        disturbed_episode(f, seed=54)
    modes, reasons = used.counters["mode"], used.counters["reason"]
    assert modes.get("pass", 0) + modes.get("project", 0) > 0
    assert reasons.get("deviation", 0) > 0 and reasons.get("recovery", 0) > 0  # the backup, recovery
    qp = used.predictive._qp
    assert qp._solver._solver.get_settings().rho != qp._solver.settings.rho  # adaptive rho moved
    monkeypatch.setattr(stale.predictive._qp, "reset", lambda: None)
    used.reset()
    stale.reset()
    pairs = disturbed_episode(make(CONFIGS / "cartpole_tight.yaml"), seed=37)  # a closed loop's pairs
    fresh = make(CONFIGS / "cartpole_tight.yaml")
    qps = differ = 0
    for x, u in pairs:
        a, b, c = fresh.filter(x, u), used.filter(x, u), stale.filter(x, u)
        assert a.command.tobytes() == b.command.tobytes()
        assert (a.mode, a.reason, a.certified) == (b.mode, b.reason, b.certified)
        assert np.array_equal(a.plan_margin, b.plan_margin, equal_nan=True)
        assert (a.solver_status, a.solver_iterations) == (b.solver_status, b.solver_iterations)
        qps += a.reason is Reason.RECOVERY and a.solver_iterations > 0
        differ += a.command.tobytes() != c.command.tobytes()
    assert qps > 0 and differ > 0  # the planning QP ran; its stale state changed commands


def test_a_release_kick_keeps_the_first_state_in_the_box_both_ways():
    """``PredictiveFilter.release``: should the disturbance the model assumes end within the period, the next
    state moves by the kick; every certified decision then keeps ``x̃_1`` and ``x̃_1 + kick`` in the box,
    which the same decisions without the guard do not."""
    f = make(CONFIGS / "cartpole_tight.yaml")
    p, rng = f.predictive, np.random.default_rng(11)
    half = 0.5 * (p.xhi - p.xlo)

    def inside(x):
        return bool(np.all((x >= p.xlo) & (x <= p.xhi)))

    kept = left = 0
    for _ in range(60):
        e = rng.uniform(-0.6, 0.6, 4) * half
        du = rng.uniform(p.ulo, p.uhi)
        kick = np.zeros(4)
        kick[1] = rng.choice([-1.0, 1.0]) * 0.6 * half[1]  # the cart's speed, m/s
        for guard in (False, True):
            p.reset()
            p.release(kick if guard else None)
            if p.step(e, du) == p.RECOVERY:
                continue
            x1 = p.A @ e + p.B @ p.u
            assert inside(x1)
            if guard:
                assert inside(x1 + kick)
                kept += 1
            else:
                left += not inside(x1 + kick)
    assert kept >= 20 and left >= 3
    p.release(np.zeros(4))  # no kick: no guard
    assert p._first is None


@pytest.mark.parametrize("plant", ["cartpole_tight", "arm_push"])
def test_the_lps_plans_verify_on_the_whole_grid_near_the_goal(plant):
    """The planning LP (:class:`filter.planning.PlanningLP`, constraints at the block ends only) from starts
    at ±6 % of the state box, with a kick on every other one: every LP is feasible, and its plans (the
    interior-point solution inside the optimal face, not a vertex with block-end states on their limits)
    verify on every control period; by dual simplex the same LP's verified 13 and 0 of these 20."""
    p = SafetyFilter.from_config(CONFIGS / f"{plant}.yaml").predictive
    span = np.where(np.abs(p.xlo) < 1e29, p.xhi - p.xlo, 2.0)
    rng = np.random.default_rng(0)
    feasible = verified = 0
    for i in range(20):
        e = rng.uniform(-0.06, 0.06, p.n) * span
        target = rng.uniform(p.ulo, p.uhi) * 0.3
        kick = rng.normal(0, 0.01, p.n) * span if i % 2 else None
        p.lqr_plan(e)
        rows = p._rows_along(p._xs_lqr)
        plan = p._lp.solve(e, target, tightening=0.01, shrink=0.9, kick=kick, rows=rows)
        if plan is not None:
            feasible += 1
            verified += p.verify(e, np.clip(plan, p.ulo, p.uhi))[0]
    assert feasible == 20 and verified >= 18
