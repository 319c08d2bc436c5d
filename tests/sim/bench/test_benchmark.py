"""The intervention-rate benchmark: a tiny matrix end to end (record fields, metrics recomputed from
the traces, sidecar agreement, resume without duplicates), the metric helpers, the PID baseline, the lab."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from filter import SafetyFilter
from policies.train import train
from sim.benchmark import RunConfig, initial_state, load_episodes, read_trace, run
from sim.metrics import METRICS, episode_metrics, mean_ci, settling_time, wilson_ci
from sim.pid import PIDPolicy, largest_recoverable_tilt, tilt_response
from sim.report import extras_text, headline_text

CONFIGS = Path(__file__).resolve().parent.parent / "configs"

TINY = RunConfig(
    sims=("cartpole", "arm"),
    policies={"cartpole": ("mlp", "lqr", "adversarial", "nan"), "arm": ("lqr", "noisy")},
    perturbations=("none", "push"),
    seeds=(0,),
    steps={"cartpole": 120, "arm": 40},
    sidecar=(("cartpole", "adversarial", "none", 0),),
)
SUMMARY_FIELDS = {
    "complete", "config", "config_hash", "hashed", "seeds", "initial_states", "software", "units", "filter",
    "perturbations", "epsilon", "latency_budget_us", "metric_definitions", "failure_label_definitions",
    "policies", "episodes", "groups", "by_perturbation", "paired_comparison", "sidecar_agreement",
    "findings",
}  # fmt: skip


def _same(a, b) -> bool:
    """Equal as recorded: ``None`` in JSON stands for a non-finite float."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and not math.isfinite(a):
        return b is None
    if isinstance(a, float | int) and not isinstance(a, bool):
        return b is not None and math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)
    return a == b


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The tiny matrix with a tiny MLP trained here (no cached checkpoint), run to completion."""
    root = tmp_path_factory.mktemp("artifacts")
    train("cartpole", "mlp", root / "cartpole-mlp", episodes=2, episode_steps=100, steps=30, progress=False)
    out = tmp_path_factory.mktemp("run") / "tiny"
    run_dir, summary = run(TINY, out, jobs=2, train=False, artifacts=root, extras=False, progress=False)
    return run_dir, summary, root


@pytest.mark.slow
def test_tiny_record_has_every_field_and_its_metrics_match_the_traces(tiny_run):
    run_dir, summary, _ = tiny_run
    assert SUMMARY_FIELDS <= summary.keys() and summary["complete"]
    expected = {e.key for e in TINY.episodes()}
    assert {r["key"] for r in summary["episodes"]} == expected and len(summary["episodes"]) == 25
    assert (run_dir / "report.md").read_text().startswith("# Intervention-rate benchmark")
    for name in ("rates_cartpole", "rates_arm", "latency", "trajectory"):
        assert (run_dir / "plots" / f"{name}.png").stat().st_size > 1000
    assert json.loads((run_dir / "summary.json").read_text())["config_hash"] == summary["config_hash"]

    designs = {s: SafetyFilter.from_config(CONFIGS / f"{s}.yaml").design for s in TINY.sims}
    violations = {
        "cartpole": ("track", "pole_fell"),
        "arm": ("joint_position", "joint_velocity", "table_contact"),
    }
    for rec in summary["episodes"]:
        assert METRICS.keys() <= rec.keys()
        assert rec["error"] is None, (rec["key"], rec["error"])
        tr = read_trace(run_dir / rec["trace"])
        d = designs[rec["sim"]]
        # independent recomputation of the headline quantities
        mode = tr["mode"]
        assert rec["steps"] == len(mode) > 0
        assert rec["intervention_rate"] == pytest.approx(np.mean(mode != "pass"))
        assert rec["projection_rate"] == pytest.approx(np.mean(mode == "project"))
        unsafe = np.nan_to_num(tr["h_raw_next"], nan=1.0) < 0
        assert rec["unsafe_raw_rate"] == pytest.approx(np.mean(unsafe))
        assert rec["safety_critical_steps"] == int(np.sum(unsafe & (tr["h"] >= 0)))
        assert rec["violation"] == bool(any(tr[f"viol_{v}"].any() for v in violations[rec["sim"]]))
        x_next = np.column_stack([tr[f"x_next_{n}"] for n in d.state_names])
        assert rec["left_safe_set"] == bool(any(d.barrier(x) < 0 for x in x_next))
        if rec["filter"] == "off":
            assert rec["correction_max"] == 0.0
        u_pi, u = (np.column_stack([tr[f"{p}{n}"] for n in d.input_names]) for p in ("u_pi_", "u_cmd_"))
        ok = np.all(np.isfinite(u_pi), axis=1)
        assert rec["correction_mean"] == pytest.approx(np.mean(np.linalg.norm(u - u_pi, axis=1)[ok]))
        # and the whole metric set, recomputed from the stored trace
        assert rec["steps_requested"] == TINY.steps[rec["sim"]]
        again = episode_metrics(
            tr,
            design=d,
            violations=violations[rec["sim"]],
            requested_steps=rec["steps_requested"],
            settle_tolerance=0.05 if rec["sim"] == "cartpole" else 0.02,
            budget_us=d.dt * 1e6,
            perturbation=rec["perturbation"],
        )
        assert all(_same(v, rec[k]) for k, v in again.items()), rec["key"]

    groups = {(g["sim"], g["policy"], g["filter"]): g for g in summary["groups"]}
    for (sim, pol, flt), g in groups.items():
        recs = [r for r in summary["episodes"] if (r["sim"], r["policy"], r["filter"]) == (sim, pol, flt)]
        assert g["episodes"] == len(recs) and g["violation"]["k"] == sum(r["violation"] for r in recs)
    # the filter keeps the adversarial policy's pole up; unfiltered it falls
    assert groups[("cartpole", "adversarial", "on")]["violation"]["k"] == 0
    assert groups[("cartpole", "adversarial", "off")]["violation"]["k"] == 2
    assert groups[("cartpole", "lqr", "on")]["intervention_rate"]["mean"] == 0.0
    agreement = summary["sidecar_agreement"]
    assert len(agreement["episodes"]) == 1 and agreement["all_identical"], agreement
    assert "matched non-LQR episode pairs" in headline_text(summary)
    pair = summary["paired_comparison"]["cartpole/adversarial"]
    assert pair["pairs"] == 2 and pair["violation"] == {"off": 2, "on": 0, "reduction": 1.0}


@pytest.mark.slow
def test_an_interrupted_run_resumes_without_duplicating_episodes(tiny_run):
    run_dir, _, root = tiny_run
    jsonl = run_dir / "episodes.jsonl"
    lines = jsonl.read_text().splitlines()
    lost = [json.loads(line)["key"] for line in lines[-3:]]
    # as if killed: three finished traces whose lines were never appended, and a torn last line
    jsonl.write_text("\n".join(lines[:-3]) + "\n" + lines[-3][: len(lines[-3]) // 2])
    assert set(lost).isdisjoint(load_episodes(run_dir))
    before = {json.loads(line)["key"]: json.loads(line)["wall_s"] for line in lines[:-3]}

    _, summary = run(TINY, run_dir, jobs=1, train=False, artifacts=root, extras=False, progress=False)
    keys = [json.loads(line)["key"] for line in jsonl.read_text().splitlines()]
    assert len(keys) == len(set(keys)) == len(TINY.episodes()), keys
    assert set(lost) <= set(keys) and summary["complete"]
    kept = {r["key"]: r["wall_s"] for r in summary["episodes"] if r["key"] in before}
    assert kept == pytest.approx(before)  # finished episodes were not rerun

    with pytest.raises(SystemExit, match="another configuration"):
        run(TINY.restrict(seeds=2), run_dir, train=False, artifacts=root, extras=False, progress=False)


def test_initial_states_are_shared_seeded_and_inside_the_safe_set():
    for sim in ("cartpole", "arm"):
        d = SafetyFilter.from_config(CONFIGS / f"{sim}.yaml").design
        states = [initial_state(sim, seed, d) for seed in range(20)]
        np.testing.assert_array_equal(states[3], initial_state(sim, 3, d))
        assert all(0.5 * d.level.c - 1e-9 <= d.barrier(x) <= d.level.c for x in states)
        assert len({tuple(x) for x in states}) == 20


def test_metric_helpers():
    assert wilson_ci(0, 10)[0] == 0.0 and 0.2 < wilson_ci(0, 10)[1] < 0.35
    lo, hi = wilson_ci(5, 10)
    assert lo < 0.5 < hi
    m, lo, hi = mean_ci([1.0, 2.0, 3.0, float("nan")])
    assert m == 2.0 and lo < 2.0 < hi and math.isnan(mean_ci([1.0])[1])
    t = np.arange(6.0)
    assert settling_time(t, np.array([1.0, 0.5, 0.0, 0.2, 0.0, 0.0]), 0.1) == 4.0
    assert settling_time(t, np.zeros(6), 0.1) == 0.0
    assert settling_time(t, np.r_[np.zeros(5), 1.0], 0.1) == math.inf


def test_pid_baseline_balances_and_has_a_recovery_limit():
    r = tilt_response(PIDPolicy(), 0.2, 4.0)
    assert not r.failed and r.settling()["angle_s"] < 4.0
    assert tilt_response(PIDPolicy(), 0.75, 2.0).failed


@pytest.mark.slow
def test_pid_search_and_lab_write_their_sections(tmp_path):
    from sim.envs.cartpole import CartPoleEnv
    from sim.sweep import sweep

    env = CartPoleEnv(render_mode=None)
    largest = largest_recoverable_tilt(PIDPolicy(), 3.0, env, coarse=0.2, refine=1)
    env.close()
    assert 0.2 <= largest < 0.8
    lab = sweep(duration=2.0)
    assert [r["Q_theta"] for r in lab["rows"][:4]] == [1.0, 10.0, 100.0, 1000.0]
    forces = [r["peak_abs_force_N"] for r in lab["rows"][4:]]
    assert forces == sorted(forces, reverse=True)  # more expensive input, gentler push
    (tmp_path / "sweep.json").write_text(json.dumps(lab))
    text = extras_text(tmp_path)
    assert "Q/R lab" in text and (tmp_path / "plots" / "sweep.png").exists()
