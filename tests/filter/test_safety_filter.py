"""The filter core on real OSQP: invariance, minimality, fallbacks and their reasons."""

import os
import subprocess
import sys

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import nnls

from filter import FilterConfig, Mode, Reason, SafetyFilter, load_config
from tests.conftest import CONFIGS

TOL = 1e-9


def cartpole_filter(**overrides) -> SafetyFilter:
    raw = yaml.safe_load((CONFIGS / "cartpole.yaml").read_text())
    for section, values in overrides.items():
        raw[section] = {**raw[section], **values} if isinstance(values, dict) else values
    return SafetyFilter(FilterConfig.model_validate(raw))


def random_plant(seed: int, n: int, m: int, threshold: float = 1e9) -> SafetyFilter:
    """A random stabilizable plant with random limits, as a matrix-model config, and a robustness band
    drawn between the design's rounding bound and min(σ, γ) (plants where that window is empty, which
    the design refuses, are drawn again)."""
    rng = np.random.default_rng(seed)
    while True:
        while True:
            A = rng.normal(scale=1.0, size=(n, n))
            B = rng.normal(size=(n, m))
            if np.linalg.matrix_rank(np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])) == n:
                break
        u_goal = rng.uniform(-0.5, 0.5, m)
        raw = {
            "plant": f"random{seed}",
            "dt": float(rng.choice([0.002, 0.01, 0.05])),
            "states": [{"name": f"x{i}", "unit": "1"} for i in range(n)],
            "inputs": [{"name": f"u{j}", "unit": "1"} for j in range(m)],
            "model": {"kind": "matrices", "A": A.tolist(), "B": B.tolist()},
            "x_goal": rng.normal(size=n).tolist(),
            "u_goal": u_goal.tolist(),
            "Q": {"bryson": rng.uniform(0.2, 2.0, n).tolist()},
            "R": {"bryson": rng.uniform(0.5, 3.0, m).tolist()},
            "input_limits": {
                "lower": (u_goal - rng.uniform(1, 5, m)).tolist(),
                "upper": (u_goal + rng.uniform(1, 5, m)).tolist(),
            },
            "barrier": {"gamma": float(rng.uniform(0.05, 1.0)), "margin": float(rng.uniform(0.5, 1.0))},
            "fallback": {"threshold": threshold, "hysteresis": 3},
            "service": {"robot": "random"},
        }
        design = None
        for delta in (1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4):  # a band it accepts, to read σ and the bound
            raw["barrier"]["robustness"] = delta
            try:
                design = SafetyFilter(FilterConfig.model_validate(raw)).design
                break
            except ValueError:
                continue
        if design is None:
            continue
        lo, hi = design.evaluation_error, 0.9 * min(design.decrease_rate, raw["barrier"]["gamma"])
        if lo < hi:
            raw["barrier"]["robustness"] = float(rng.uniform(lo, hi))
            return SafetyFilter(FilterConfig.model_validate(raw))


def start_inside(f: SafetyFilter, rng: np.random.Generator, depth: float = 1.0) -> np.ndarray:
    """A random state with V ≤ depth · c (uniform direction, random radius)."""
    d = f.design
    v = rng.normal(size=d.n)
    v /= np.sqrt(v @ d.P @ v)
    return d.x_goal + v * np.sqrt(d.level.c * depth) * rng.uniform(0.0, 1.0) ** 0.5


def adversarial_command(f: SafetyFilter, x: np.ndarray, kind: str, k: int, rng: np.random.Generator):
    """Commands meant to break the filter: growth of V at full torque, random, bang-bang, NaN bursts."""
    d = f.design
    span = d.u_max - d.u_min
    if kind == "grow":  # the box corner that increases V(x⁺) the most, to first order
        g = d.B_d.T @ d.P @ d.A_d @ (x - d.x_goal)
        return np.where(g >= 0, d.u_max, d.u_min)
    if kind == "random":
        return d.u_min - 0.5 * span + 2 * span * rng.uniform(size=d.m)
    if kind == "bang_bang":
        return d.u_max if (k // 7) % 2 == 0 else d.u_min
    if kind == "nan_bursts":
        return np.full(d.m, np.nan) if (k // 5) % 3 == 0 else d.u_max * rng.choice([-2, 2], size=d.m)
    raise ValueError(kind)


KINDS = ["grow", "random", "bang_bang", "nan_bursts"]


def closed_loop_min_barrier(f: SafetyFilter, x: np.ndarray, kind: str, steps: int, rng) -> float:
    """Run the filter on its own discrete model; return the smallest h seen (must stay ≥ 0)."""
    d = f.design
    h_min = d.barrier(x)
    for k in range(steps):
        dec = f.filter(x, adversarial_command(f, x, kind, k, rng))
        assert np.all(dec.command >= d.u_min - 1e-12) and np.all(dec.command <= d.u_max + 1e-12)
        x = d.step(x, dec.command)
        h = d.barrier(x)
        assert h >= dec.barrier_next - 1e-7 * max(1.0, d.level.c)  # the prediction is the model
        h_min = min(h_min, h)
    return h_min / d.level.c


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 5), m=st.integers(1, 3), kind=st.sampled_from(KINDS))
def test_invariance_random_plants(seed, n, m, kind):
    f = random_plant(seed, n, m)
    rng = np.random.default_rng(seed + 1)
    assert closed_loop_min_barrier(f, start_inside(f, rng), kind, 300, rng) >= -TOL


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("config", ["cartpole.yaml", "point3d.yaml"])
def test_invariance_shipped_configs_projection_only(config, kind):
    """With the deviation fallback disabled, only the projection keeps the state in S."""
    raw = yaml.safe_load((CONFIGS / config).read_text())
    raw["fallback"] = {"threshold": 1e9, "hysteresis": 0}
    f = SafetyFilter(FilterConfig.model_validate(raw))
    rng = np.random.default_rng(7)
    for _ in range(5):
        f.reset()
        assert closed_loop_min_barrier(f, start_inside(f, rng), kind, 2000, rng) >= -TOL
    assert f.counters["mode"].get("project", 0) > 0


def test_safe_command_passes_bit_for_bit():
    f = cartpole_filter()
    x = np.array([0.05, 0.0, 0.01, 0.0])
    u = np.array([0.123456789012345])
    dec = f.filter(x, u)
    assert dec.mode is Mode.PASS and dec.reason is Reason.OK
    assert dec.command.tobytes() == u.tobytes() and dec.command is not u
    assert dec.correction == 0.0 and dec.solver_status == "not_run"
    assert f.filter(x, [0.123456789012345]).mode == "pass"  # lists and str-enum comparison work too


def interval_oracle(f: SafetyFilter, x: np.ndarray, u_pi: float) -> float:
    """One input: the exact feasible set is an interval; the projection is a clip onto it."""
    d = f.design
    e = x - d.x_goal
    z, b = d.A_d @ e, d.B_d[:, 0]
    h = d.barrier(x)
    rho = d.level.c - (1 - f.config.barrier.gamma) * h - f.config.barrier.robustness * d.level.c
    a2, a1, a0 = b @ d.P @ b, 2 * b @ d.P @ z, z @ d.P @ z - rho
    r = np.sqrt(a1**2 - 4 * a2 * a0)
    lo = max((-a1 - r) / (2 * a2), d.u_min[0] - d.u_goal[0])
    hi = min((-a1 + r) / (2 * a2), d.u_max[0] - d.u_goal[0])
    return float(np.clip(u_pi - d.u_goal[0], lo, hi) + d.u_goal[0])


def test_projection_matches_closed_form_interval():
    f = cartpole_filter(fallback={"threshold": 1e9, "hysteresis": 0})
    rng = np.random.default_rng(3)
    projected = 0
    for _ in range(400):
        x = start_inside(f, rng)
        u_pi = rng.uniform(-25, 25)
        dec = f.filter(x, [u_pi])
        expected = interval_oracle(f, x, u_pi)
        if dec.mode is Mode.PASS:
            assert expected == pytest.approx(u_pi, abs=1e-9)
        else:
            assert dec.mode is Mode.PROJECT, dec.reason
            assert dec.command[0] == pytest.approx(expected, abs=1e-6 * max(1, abs(expected)))
            assert dec.barrier_next >= (1 - f.config.barrier.gamma) * dec.barrier - 1e-9
            projected += 1
    assert projected > 50


def kkt_residual(f: SafetyFilter, x: np.ndarray, u_pi: np.ndarray, u: np.ndarray) -> float:
    """Relative residual of the KKT stationarity condition with non-negative multipliers."""
    d = f.design
    e, du, du_pi = x - d.x_goal, u - d.u_goal, u_pi - d.u_goal
    h = d.barrier(x)
    cond = f._barrier.condition(e, h)
    grad_f = d.W @ (du - du_pi)
    cols = []
    scale = max(1.0, abs(cond.offset))
    active_tol = 1e-5  # the SQP stops at a relative step of 1e-5 (filter.projection._STEP_TOL)
    if cond.q(du) >= -active_tol * scale:
        cols.append(2 * (cond.G @ du + cond.g))
    for j in range(d.m):
        if u[j] >= d.u_max[j] - active_tol:
            cols.append(np.eye(d.m)[j])
        if u[j] <= d.u_min[j] + active_tol:
            cols.append(-np.eye(d.m)[j])
    if not cols:
        return float(np.linalg.norm(grad_f)) / max(1e-12, float(np.linalg.norm(d.W @ du_pi)))
    _, res = nnls(np.array(cols).T, -grad_f)
    return res / max(1e-12, float(np.linalg.norm(grad_f)))


def check_projections_are_kkt_points(seed: int, n: int, m: int) -> None:
    f = random_plant(seed, n, m)
    rng = np.random.default_rng(seed)
    d = f.design
    projected = 0
    for _ in range(20):
        x = start_inside(f, rng, depth=0.98)
        u_pi = d.u_goal + rng.normal(scale=3.0, size=m) * (d.u_max - d.u_min)
        dec = f.filter(x, u_pi)
        if dec.mode is Mode.PROJECT:
            assert dec.barrier_next >= (1 - f.config.barrier.gamma) * dec.barrier - 1e-9
            assert kkt_residual(f, x, u_pi, dec.command) < 1e-3
            projected += 1
    assert projected > 0  # commands three input ranges wide near the boundary of S get projected


# Derandomized so that CI is deterministic; the plants random exploration found hard are pinned below.
@settings(max_examples=30, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 6), m=st.integers(2, 4))
def test_projection_satisfies_kkt_several_inputs(seed, n, m):
    check_projections_are_kkt_points(seed, n, m)


# Plants where random exploration found a refinement QP stopped at 400 ADMM iterations, which left a
# feasible but suboptimal command (KKT residual up to 0.8); OSQP's max_iter is 2000 since.
@pytest.mark.parametrize(("seed", "n", "m"), [(1232283, 3, 3), (13548, 6, 4), (6601, 3, 4)])
def test_projection_optimal_where_admm_needs_many_iterations(seed, n, m):
    check_projections_are_kkt_points(seed, n, m)


def _stopped_early(f: SafetyFilter) -> SafetyFilter:
    """ADMM stopped after one iteration, before its (tiny) tolerance: ``solved inaccurate``."""
    return SafetyFilter(f.config, solver_settings={"max_iter": 1, "eps_abs": 1e-14, "eps_rel": 1e-14})


def _corrupted(f: SafetyFilter) -> SafetyFilter:
    """NaN in the QP's Hessian data: OSQP rejects the matrix update (OSQP prints the error)."""
    bad = SafetyFilter(f.config)
    bad._qp.data[1][:] = np.nan  # the Hessian's values (qp.Projection.data)
    return bad


@pytest.mark.parametrize(
    ("inject", "status"), [(_stopped_early, "solved inaccurate"), (_corrupted, "update rejected")]
)
def test_solver_failure_falls_back_never_raw(inject, status):
    f = cartpole_filter(fallback={"threshold": 1e9, "hysteresis": 0})
    f_bad = inject(f)
    x = np.array([0.1, 0.2, 0.05, 0.1])
    u_pi = np.array([-10.0])
    good = f.filter(x, u_pi)
    assert good.mode is Mode.PROJECT and good.solver_status == "solved"
    for _ in range(2):  # and again: a failed solve leaves nothing behind that passes
        bad = f_bad.filter(x, u_pi)
        assert bad.mode is Mode.FALLBACK and bad.reason is Reason.SOLVER_FAILURE
        assert status in bad.solver_status
        np.testing.assert_allclose(bad.command, f.design.lqr(x))
        assert bad.command[0] != u_pi[0]


def test_deviation_threshold_and_hysteresis():
    f = cartpole_filter(fallback={"threshold": 1.0, "hysteresis": 3})  # ||.||_R = 1 means 3 N
    x = np.array([0.0, 0.0, 0.02, 0.0])
    u_lqr = f.design.lqr(x)
    dec = f.filter(x, u_lqr + 3.5)
    assert (dec.mode, dec.reason) == (Mode.FALLBACK, Reason.DEVIATION)
    np.testing.assert_array_equal(dec.command, u_lqr)
    reasons = [f.filter(x, u_lqr + 0.5).reason for _ in range(4)]
    assert reasons == [Reason.HYSTERESIS] * 3 + [Reason.OK]
    assert f.counters["reason"] == {"deviation": 1, "hysteresis": 3, "ok": 1}
    f.reset()
    assert f.counters == {"mode": {}, "reason": {}}


@pytest.mark.parametrize("command", [[np.nan], [np.inf], [1.0, 2.0], [], "abc", None, [[1.0, 2.0]]])
def test_bad_command_gives_lqr(command):
    f = cartpole_filter()
    x = np.array([0.0, 0.1, 0.02, -0.1])
    dec = f.filter(x, command)
    assert (dec.mode, dec.reason) == (Mode.FALLBACK, Reason.BAD_COMMAND)
    np.testing.assert_allclose(dec.command, f.design.lqr(x))


@pytest.mark.parametrize("state", [[np.nan, 0, 0, 0], [0, 0, np.inf, 0], [0.0, 0.0, 0.0], "abcd", None, 5.0])
def test_bad_state_gives_saturated_equilibrium_input(state):
    f = cartpole_filter()
    dec = f.filter(state, [1.0])
    assert (dec.mode, dec.reason) == (Mode.FALLBACK, Reason.BAD_STATE)
    np.testing.assert_array_equal(dec.command, f.design.u_goal)


def test_outside_set_start_gives_saturated_lqr_in_the_one_step_filter_and_a_plan_in_the_predictive_one():
    x = np.array([0.0, 0.0, 0.4, 0.0])
    f = cartpole_filter(barrier={"horizon": 0})
    assert f.design.barrier(x) < 0
    dec = f.filter(x, [0.0])
    assert (dec.mode, dec.reason) == (Mode.FALLBACK, Reason.OUTSIDE_SET) and not dec.certified
    shipped = cartpole_filter()  # configs/cartpole.yaml: horizon 25, hold 10
    dec = shipped.filter(x, shipped.design.lqr(x))
    assert dec.certified and dec.mode in (Mode.PASS, Mode.PROJECT) and dec.horizon == 25
    assert dec.command[0] == pytest.approx(np.clip(-(f.design.K @ x)[0], -10, 10))
    assert abs(dec.command[0]) <= 10.0


def test_decide_writes_the_record_of_filter_and_refuses_other_sizes():
    f, g = (cartpole_filter(fallback={"threshold": 1e9, "hysteresis": 0}) for _ in range(2))
    x, u = np.array([0.1, 0.2, 0.05, 0.1]), np.array([-10.0])
    assert f.decide(x, u) is f.record
    got, want = f.decision(), g.filter(x, u)
    assert want.mode is Mode.PROJECT and got.command.tolist() == want.command.tolist()
    assert (got.mode, got.reason, got.barrier_next) == (want.mode, want.reason, want.barrier_next)
    for bad in ((x[:3], u), (x, np.array([1.0, 2.0]))):
        with pytest.raises(ValueError, match="4 states and 1 inputs"):
            f.decide(*bad)


def test_the_packed_kernel_state_is_the_filters_own():
    """The sidecar's compiled calls take the filter's kernel arrays packed in one block
    (``kernel_arguments``): ``unpack`` gives views of the block equal to the filter's arrays, and a
    decision made through them is seen by the filter (its record, counters, memory)."""
    from filter.kernels import decide, unpack

    f, g = (cartpole_filter(barrier={"rate_limit": [0.5]}) for _ in range(2))
    qp, block, layout, counts = f.kernel_arguments
    views = unpack(block, layout)
    own = (
        f._M,
        f._z_goal,
        f._G,
        f._W,
        f._E,
        f._limits,
        f._rate,
        f._params,
        f._memory,
        f._y,
        f._work,
        f.record,
    )
    for view, array in zip(views, own, strict=True):
        assert view.shape == array.shape and np.shares_memory(view, block) and np.shares_memory(array, block)
        np.testing.assert_array_equal(view, array)
    x, u = np.array([0.1, 0.2, 0.05, 0.1]), np.array([-10.0])
    M, z_goal, G, W, E, limits, rate, params, memory, y, work, record = views
    why = decide(qp, M, z_goal, G, W, E, limits, rate, params, memory, counts, y, work, x, u, -1, record)
    f.complete(why, x, u, None)
    assert f.decision().command.tolist() == g.filter(x, u).command.tolist()
    assert f.counters == g.counters and f._memory.tolist() == g._memory.tolist()


def test_float32_command_is_accepted_and_a_batch_is_refused():
    """A float32 action of shape (m,) is decided in float64; a batch of shape (1, m) is not reinterpreted
    (the LeRobot step flattens its one action itself)."""
    f = cartpole_filter()
    x = np.array([0.0, 0.0, 0.01, 0.0])
    dec = f.filter(x.astype(np.float32), np.array([0.5], dtype=np.float32))
    assert dec.mode is Mode.PASS and dec.command.dtype == np.float64 and dec.command.shape == (1,)
    assert f.filter(x, np.array([[0.5]], dtype=np.float32)).reason == "bad_command"


def test_rate_limit_is_honoured_when_safe():
    f = cartpole_filter(barrier={"rate_limit": [0.5]}, fallback={"threshold": 1e9, "hysteresis": 0})
    x = np.array([0.0, 0.0, 0.01, 0.0])
    first = f.filter(x, [0.0])
    second = f.filter(x, [3.0])
    assert first.mode is Mode.PASS
    assert second.mode is Mode.PROJECT and second.command[0] == pytest.approx(0.5, abs=1e-6)


def test_external_fallback_and_reason_codes():
    f = cartpole_filter()
    d = f.design
    for x in ([0.0, 0.0, 0.02, 0.0], [0.0, 0.0, 0.4, 0.0]):  # inside S, then outside (saturated)
        dec = f.fallback(x, Reason.STALE_COMMAND)
        assert (dec.mode, dec.reason) == (Mode.FALLBACK, Reason.STALE_COMMAND)
        np.testing.assert_allclose(dec.command, d.lqr(np.array(x)), rtol=1e-12)
        assert dec.barrier == pytest.approx(d.barrier(np.array(x)), rel=1e-12)
        assert dec.barrier_next == pytest.approx(d.barrier(d.step(np.array(x), dec.command)), rel=1e-9)
    assert abs(dec.command[0]) == 10.0  # the outside state's LQR command saturates
    bad = f.fallback([np.nan, 0.0, 0.0, 0.0], Reason.POLICY_LOST)  # no state to regulate: u* (clipped)
    assert bad.reason is Reason.BAD_STATE and bad.command.tolist() == d.u_goal.tolist()
    assert f.counters["reason"] == {"stale_command": 2, "bad_state": 1}
    assert [Reason.from_code(r.code) for r in Reason] == list(Reason)
    assert str(Mode.PROJECT) == "project" and Mode("pass") is Mode.PASS


def test_robustness_beyond_the_lqr_decrease_is_refused():
    sigma = cartpole_filter().design.decrease_rate
    with pytest.raises(ValueError, match=r"barrier.robustness = .* must be below min\(gamma, sigma\)"):
        cartpole_filter(barrier={"robustness": 1.01 * sigma})


def test_robustness_band_holds_on_the_model():
    """Projected or passed, h(x⁺) ≥ (1 − γ) h(x) + δc on the model."""
    f = cartpole_filter(fallback={"threshold": 1e9, "hysteresis": 0})
    gamma, delta, c = f.config.barrier.gamma, f.config.barrier.robustness, f.design.level.c
    assert delta > 0
    rng = np.random.default_rng(11)
    x = start_inside(f, rng)
    checked = 0
    for k in range(1500):
        dec = f.filter(x, adversarial_command(f, x, "grow", k, rng))
        if dec.mode is not Mode.FALLBACK:
            assert dec.barrier_next >= (1 - gamma) * dec.barrier + delta * c - 1e-9
            checked += 1
        x = f.design.step(x, dec.command)
    assert checked > 1000


def test_shipped_configs_load():
    for path in sorted(CONFIGS.glob("*.yaml")):
        f = SafetyFilter(load_config(path))
        assert f.design.spectral_radius < 1 and f.design.level.c > 0


_SIGNATURES = """
import sys
import numpy as np
from filter import Mode, SafetyFilter, kernels
from filter.bench import _closed_loop
def signatures():
    return {k.__name__: len(k.signatures) for k in (kernels.decide, kernels.record_decision)}
f = SafetyFilter.from_config(sys.argv[1])
print(signatures())  # warmed up at construction
trace = _closed_loop(f, 300, np.random.default_rng(0))
f.fallback(f.design.x_goal, f.filter(f.design.x_goal, [np.nan] * f.design.m).reason)
assert Mode.PROJECT in trace.modes and Mode.PASS in trace.modes, set(trace.modes)
print(signatures())  # and nothing else was compiled by the decisions
"""


@pytest.mark.parametrize("config", ["cartpole.yaml", "arm.yaml", "point3d.yaml"])
def test_no_kernel_compiles_at_a_control_step(config):
    """In a fresh process, the kernels warmed up at construction are the ones every decision calls: one
    signature each after passes, projections and fallbacks (another would compile inside a step)."""
    command = [sys.executable, "-c", _SIGNATURES, str(CONFIGS / config)]
    out = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["{'decide': 1, 'record_decision': 1}"] * 2


@pytest.mark.parametrize(
    "state",
    [
        np.zeros((2, 2)),
        np.zeros((4, 1)),
        np.zeros((1, 4)),
        "abcd",
        [True] * 4,
        ["1", "2", "3", "4"],
        [1e200, 0, 0, 0],
    ],
)
def test_malformed_or_unregulable_state_is_bad_state(state):
    """Other shapes, booleans and strings are refused, not reinterpreted; a state whose V(x) overflows is
    a bad state (not a bad command); the answer is u* clipped, never the raw command."""
    f = SafetyFilter.from_config(CONFIGS / "cartpole.yaml")
    d = f.filter(state, np.array([3.0]))
    assert (d.mode, d.reason) == ("fallback", "bad_state")
    np.testing.assert_array_equal(d.command, [0.0])


@pytest.mark.parametrize("command", [np.zeros((1, 1)), "x", [True], np.array([[3.0]])])
def test_malformed_command_is_bad_command(command):
    f = SafetyFilter.from_config(CONFIGS / "cartpole.yaml")
    d = f.filter(np.array([0.1, 0.0, 0.02, 0.0]), command)
    assert (d.mode, d.reason) == ("fallback", "bad_command")
    np.testing.assert_allclose(d.command, d.lqr_command)


def test_fallback_respects_the_rate_limit_wherever_the_barrier_allows():
    """A deviating policy (fallback every step) at states inside S: each fallback command moves at most
    the rate limit from the previous command, unless the condition is active (the blend stopped at
    h(x⁺) = bound), and it always satisfies the condition."""
    rate = 0.2
    f = cartpole_filter(barrier={"rate_limit": [rate]}, fallback={"hysteresis": 3})
    d, gamma, delta = f.design, f.config.barrier.gamma, f.config.barrier.robustness
    rng = np.random.default_rng(3)
    limited = active = 0
    for _ in range(20):
        f.reset()
        z = rng.normal(size=4)
        x = d.x_goal + z / np.sqrt(z @ d.P @ z) * np.sqrt(d.level.c) * 0.9
        previous = None
        for _ in range(30):
            dec = f.filter(x, d.lqr(x) + 40.0 * rng.choice([-1.0, 1.0]))
            assert dec.mode == "fallback" and dec.reason in ("deviation", "hysteresis")
            bound = (1 - gamma) * dec.barrier + delta * d.level.c
            assert dec.barrier_next >= bound - 1e-9 * d.level.c
            if previous is not None:
                if abs(dec.command[0] - previous) <= rate * (1 + 1e-9):
                    limited += 1
                else:
                    assert dec.barrier_next == pytest.approx(bound, rel=1e-6, abs=1e-9 * d.level.c)
                    active += 1
            previous = dec.command[0]
            x = d.step(x, dec.command)
    assert limited > 0


_DESIGN_BITS = """
import hashlib, sys
import numpy as np
from filter import SafetyFilter
from filter.bench import _closed_loop
f = SafetyFilter.from_config(sys.argv[1])
d = f.design
h = hashlib.sha256()
for a in (d.A_d, d.B_d, d.K, d.P, d.level.c, d.terminal_level):
    h.update(np.ascontiguousarray(a, dtype=float).tobytes())
trace = _closed_loop(f, 200, np.random.default_rng(0))
h.update(np.ascontiguousarray(trace.outputs, dtype=float).tobytes())
print(h.hexdigest())
"""


@pytest.mark.parametrize("config", ["arm.yaml", "arm_push.yaml"])
def test_design_and_decisions_do_not_depend_on_the_blas_thread_count(config):
    """The same bits with one BLAS thread and with two (a sidecar and a bench worker may run with
    either): with OpenBLAS's two threads the arm's ``K`` came out 1e-10 apart, and an episode with an
    actuation delay drifted 3e-5 N·m apart between the in-process filter and the sidecar. The runs are
    on the same machine, so the comparison is exact."""
    digests = set()
    for threads in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads}
        command = [sys.executable, "-c", _DESIGN_BITS, str(CONFIGS / config)]
        out = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
        assert out.returncode == 0, out.stderr
        digests.add(out.stdout.split()[-1])
    assert len(digests) == 1
