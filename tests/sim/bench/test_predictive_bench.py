"""The benchmark's new pieces through the real episode runner: the tight-box cart-pole from a certified
box start, the delay-aware filter under latency (in process and as the YAML a sidecar serves), a push
episode with the expert, the end of a push, the blend lab on a 2-point grid, a reused filter, and a filter
that cannot be built."""

from __future__ import annotations

import dataclasses

import numpy as np
import yaml

from filter import SafetyFilter
from sim.bench.blend import STRESS, blend, choose, covers, plot_blend
from sim.bench.episode import run_episode, stands_for_unfiltered
from sim.bench.filters import DELAY_ROBUSTNESS, build_filter, episode_filter, write_config
from sim.bench.matrix import EpisodeSpec, RunConfig, certified_start, config_file, initial_state
from sim.bench.record import read_trace, write_json
from sim.bench.text import extras_text
from sim.perturbations import DEFAULTS


def test_tight_cartpole_starts_certified_in_the_box_and_records_the_predictive_modes(tmp_path):
    cfg = RunConfig()
    x0 = initial_state("cartpole_tight", 0, None, cfg)
    f = SafetyFilter.from_config(config_file("cartpole_tight"))
    d = f.design
    assert np.all((x0 >= d.x_min) & (x0 <= d.x_max)) and f.filter(x0, d.lqr(x0)).certified
    np.testing.assert_array_equal(x0, certified_start("cartpole_tight", 0, f))  # same start, every method
    rec = run_episode(EpisodeSpec("cartpole_tight", "lqr", "on", "none", 0, 60), tmp_path, cfg=cfg)
    assert rec["error"] is None and rec["steps"] == 60
    trace = read_trace(tmp_path / rec["trace"])
    assert rec["certified_rate"] == np.mean(trace["certified"]) > 0.0
    reasons = trace["reason"].astype(str)
    assert rec["recovery_rate"] == np.mean(reasons == "recovery")
    assert rec["backup_plan_rate"] == np.mean(reasons == "backup_plan")
    assert rec["fallback_steps"] == np.sum(trace["mode"].astype(str) == "fallback")


def test_latency_builds_a_delay_aware_filter_and_serves_its_yaml(tmp_path):
    spec = EpisodeSpec("arm", "lqr", "sidecar", "latency", 0, 10)
    f, raw = build_filter(spec)
    d = DEFAULTS["arm"]["latency"]["steps"]
    assert f.design.delay_steps == d and f.design.n == f.design.n_plant + d * f.design.m
    assert f.config.barrier.robustness == DELAY_ROBUSTNESS  # the shipped 0.005 is above σ with the delay
    served = SafetyFilter.from_config(write_config(raw, tmp_path / "arm.yaml"))
    assert served.design.delay_steps == d and yaml.safe_load((tmp_path / "arm.yaml").read_text()) == raw
    plain, _ = build_filter(EpisodeSpec("arm", "lqr", "on", "push", 0, 10))
    assert plain.design.delay_steps == 0 and plain.design.n == plain.design.n_plant
    onestep, _ = build_filter(EpisodeSpec("arm", "lqr", "on_onestep", "push", 0, 10))
    assert onestep.config.barrier.horizon == 0 < plain.config.barrier.horizon


def test_push_episode_with_the_expert_reports_the_task(tmp_path):
    rec = run_episode(EpisodeSpec("arm_push", "push_expert", "off", "obs_noise", 0, 50), tmp_path)
    trace = read_trace(tmp_path / rec["trace"])
    assert rec["error"] is None and rec["steps"] == 50 and len(trace["obs_q1"]) == 50
    assert not np.array_equal(trace["obs_q1"], trace["x_q1"])  # the filter saw the noisy [q, q̇]
    assert rec["unsafe_steps"] == 0 and not rec["violation"]
    assert rec["success"] is False  # 50 steps: the cube has not moved to the target


def test_blend_on_a_two_point_grid_chooses_from_the_runs_values(tmp_path):
    result = blend(tmp_path, thresholds=(0.5, 1e6), seeds=(0,), steps=40, jobs=1, progress=False)
    assert {(r["policy"], r["threshold"]) for r in result["rows"]} >= {
        ("push_expert", 0.5),
        ("push_expert", 1e6),
        (STRESS, 0.5),
        (STRESS, 1e6),
    }
    assert all(r["episodes"] == 1 and r["errors"] == 0 for r in result["rows"])
    assert result["chosen"] == choose(result) and result["chosen"]["threshold"] in (0.5, 1e6)
    low, inf = (
        next(r for r in result["rows"] if r["policy"] == STRESS and r["threshold"] == t) for t in (0.5, 1e6)
    )
    assert (
        low["intervention_rate"] >= inf["intervention_rate"]
    )  # a lower threshold never intervenes less here
    assert plot_blend(result, tmp_path) == "plots/blend.png" and (tmp_path / "blend.png").stat().st_size > 0
    text = extras_text_of(tmp_path, result)
    assert f"threshold {result['chosen']['threshold']:g}" in text and "Blend lab" in text


def extras_text_of(out, result):
    write_json(out / "blend.json", result)
    return extras_text(out, {"blend": "plots/blend.png"})


def test_the_end_of_a_push_does_not_take_a_joint_past_its_rate_limit(tmp_path):
    """The bench's 50 N push on link 7 (seed 0) ends before step 982 of this episode; the observer's estimate
    then cancels, for one period, a force that is gone. Without the guard on the first predicted state
    (``PredictiveFilter.release``) joint 6 went from −0.52 to −2.69 rad/s there (limit 2.36); with it the
    filtered episode keeps every rate limit, which the unfiltered one does not."""
    spec = EpisodeSpec("arm_push", "adversarial", "on", "push", 0, 1100)
    on = run_episode(spec, tmp_path)
    assert on["error"] is None and on["violations"]["joint_velocity"] == 0
    off = run_episode(dataclasses.replace(spec, filter="off"), tmp_path)
    assert off["violations"]["joint_velocity"] > 0


def test_a_worker_reuses_its_filters_and_decides_as_with_new_ones(tmp_path):
    """The episode runner builds a filter once per plant and overrides and resets it for the next episode
    (:func:`sim.bench.filters.episode_filter`): planning far outside S (the delay-aware arm, unfiltered
    noisy policy), then another plant's filter, then the first episode again on the reset filter, which
    decides bit for bit as the new one did (the same process, so the same rounding)."""
    far = EpisodeSpec("arm", "noisy", "off", "latency", 1, 60)
    other = EpisodeSpec("cartpole_tight", "lqr", "on", "push", 0, 60)
    first, _, again = (
        read_trace(tmp_path / str(i) / run_episode(s, tmp_path / str(i))["trace"])
        for i, s in enumerate((far, other, far))
    )
    f, _ = episode_filter(far)
    assert f is episode_filter(far)[0] and f is not episode_filter(other)[0]  # built once, per overrides
    timing = {"wall_ns", "solve_time_us", "latency_us"}
    assert (first["solver_iterations"] > 0).any()  # the planning QP ran
    for name in first.keys() - timing:
        np.testing.assert_array_equal(first[name], again[name], err_msg=name)


def test_a_filter_that_cannot_be_built_is_that_episodes_error_and_the_next_one_runs(tmp_path):
    refused = EpisodeSpec("cartpole", "lqr", "on", "none", 0, 20, (("barrier.tightening", 0.99),))
    rec = run_episode(refused, tmp_path)
    assert "barrier.tightening" in rec["error"] and rec["steps"] == 0
    assert rec["failure_labels"] == ["evaluation"] and rec["success"] is False
    assert (tmp_path / rec["trace"]).is_file()  # an empty trace, written as for any episode
    plain = run_episode(dataclasses.replace(refused, overrides=()), tmp_path)
    assert plain["error"] is None and plain["steps"] == 20


def test_an_episode_that_never_fell_back_on_deviation_stands_for_it_at_higher_thresholds(tmp_path):
    """The exactness behind the lab's copies (:func:`sim.bench.blend.covers`): the push expert, filtered,
    at a threshold it never exceeds decides every step as at a higher one (every trace column but the
    clocks), while at a low threshold it falls back on deviation, which stands for nothing."""
    runs = {}
    for t in (0.5, 3.0, 50.0):
        spec = EpisodeSpec("arm_push", "push_expert", "on", "none", 1, 300, (("fallback.threshold", t),))
        runs[t] = (spec, run_episode(spec, tmp_path))
    (_, low), (_, mid), (high_spec, high) = runs[0.5], runs[3.0], runs[50.0]
    assert "deviation" in low["fallback_by_reason"] and not covers(low, 0.5, high_spec)
    assert "deviation" not in mid["fallback_by_reason"] and covers(mid, 3.0, high_spec)
    assert not covers(mid, 3.0, runs[0.5][0])  # a lower threshold: not covered
    a, b = (read_trace(tmp_path / r["trace"]) for r in (mid, high))
    clocks = {"wall_ns", "solve_time_us", "latency_us"}
    assert a.keys() == b.keys()
    for col in a.keys() - clocks:
        assert np.array_equal(np.asarray(a[col]), np.asarray(b[col])), col
    fell_back = read_trace(tmp_path / low["trace"])
    assert not np.array_equal(np.asarray(a["u_cmd_tau1"]), np.asarray(fell_back["u_cmd_tau1"]))


def test_a_filtered_episode_that_passed_every_command_is_its_unfiltered_twin(tmp_path):
    """The exactness behind the runner's copies (:func:`sim.bench.episode.stands_for_unfiltered`): the push
    expert's nominal seed-1 episode, whose filter passes every command, is unfiltered the same episode in
    every trace column but the clocks (its side decisions included); the cart-pole's adversarial policy,
    which the filter corrects, stands for nothing."""
    specs = (EpisodeSpec("arm_push", "push_expert", f, "none", 1, 300) for f in ("on", "off"))
    on, off = (run_episode(spec, tmp_path) for spec in specs)
    assert on["intervention_rate"] == 0.0 and stands_for_unfiltered(on) and not stands_for_unfiltered(off)
    a, b = (read_trace(tmp_path / r["trace"]) for r in (on, off))
    for col in a.keys() - {"wall_ns", "solve_time_us", "latency_us"}:
        assert np.array_equal(np.asarray(a[col]), np.asarray(b[col])), col
    corrected = run_episode(EpisodeSpec("cartpole", "adversarial", "on", "none", 0, 120), tmp_path)
    assert corrected["intervention_rate"] > 0 and not stands_for_unfiltered(corrected)


_NO_LATE_COMPILES = """
import sys
from numba.core.registry import CPUDispatcher
import filter.condition, filter.dynamics, filter.kernels, filter.plans, filter.projection
from sim.bench.episode import run_episode
from sim.bench.filters import episode_filter
from sim.bench.matrix import EpisodeSpec

modules = (filter.condition, filter.dynamics, filter.kernels, filter.plans, filter.projection)
kernels = [f for m in modules for f in vars(m).values() if isinstance(f, CPUDispatcher)]
for sim, steps in (("cartpole_tight", 600), ("arm_push", 1200)):
    spec = EpisodeSpec(sim, "push_expert" if sim == "arm_push" else "noisy", "on", "push", 0, steps)
    episode_filter(spec)  # built (and warmed up) as a worker builds it
    before = {f: len(f.signatures) for f in kernels}
    record = run_episode(spec, sys.argv[1])
    assert record["error"] is None and record["fallback_rate"] > 0, record
    late = [f.py_func.__name__ for f in kernels if len(f.signatures) != before[f]]
    assert not late, (sim, late)
print("ok")
"""


def test_no_kernel_is_compiled_during_an_episodes_decisions(tmp_path):
    """In a fresh process, a filter built as the benchmark's workers build it has every compiled kernel's
    argument types ready (:meth:`filter.predictive.PredictiveFilter._warm_up`): a pushed episode (plans from
    scratch, recovery, the push task's release kick) adds no specialization. Compiling one during a decision
    took 1.6–2.5 s of that decision."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _NO_LATE_COMPILES, str(tmp_path)], capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]
