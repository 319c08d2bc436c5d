"""The benchmark through the real runner: a tiny matrix end to end (record fields, headline metrics
recomputed independently from the traces, sidecar agreement), a missing checkpoint trained in the pool
while the other episodes run, resume without duplicates, and workers that exit when the benchmark is
killed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest

from filter import SafetyFilter
from policies.train import is_trained, train
from sim.bench.matrix import RunConfig
from sim.bench.metrics import METRICS
from sim.bench.record import load_episodes, read_trace
from sim.bench.runner import run
from sim.bench.text import headline_text
from tests.conftest import CONFIGS, ROOT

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
    # 24 + 1 sidecar + 3 one-step filter episodes under push (non-stress: cart-pole MLP, LQR; arm LQR)
    assert {r["key"] for r in summary["episodes"]} == expected and len(summary["episodes"]) == 28
    assert (run_dir / "report.md").read_text().startswith("# Intervention-rate benchmark")
    for name in ("rates_cartpole", "rates_arm", "latency", "trajectory"):
        assert (run_dir / "plots" / f"{name}.png").stat().st_size > 1000
    assert json.loads((run_dir / "summary.json").read_text())["config_hash"] == summary["config_hash"]

    designs = {s: SafetyFilter.from_config(CONFIGS / f"{s}.yaml").design for s in TINY.sims}
    violations = {
        "cartpole": ("track", "pole_fell"),
        "arm": ("joint_position", "joint_velocity", "table_contact"),
    }
    assert summary["episode_cpu_sum_s"] == pytest.approx(sum(r["cpu_s"] for r in summary["episodes"]))
    by_key = {r["key"]: r for r in summary["episodes"]}
    copies = [r for r in summary["episodes"] if "twin_of" in r]  # unfiltered, stood for by a filtered twin
    assert {r["key"] for r in copies} >= {"cartpole/lqr/off/none/0", "cartpole/lqr/off/push/0"}
    for rec in copies:
        source = by_key[rec["twin_of"]]
        assert rec["filter"] == "off" and source["key"] == rec["key"].replace("/off/", "/on/")
        assert source["intervention_rate"] == 0.0 and rec["trace"] == source["trace"] and rec["cpu_s"] == 0
        assert {k: rec[k] for k in METRICS} == {k: source[k] for k in METRICS}
    for rec in summary["episodes"]:
        assert METRICS.keys() <= rec.keys() and (0 < rec["cpu_s"] or "twin_of" in rec)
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
        assert rec["steps_requested"] == TINY.steps[rec["sim"]]
        assert rec["certified_rate"] == pytest.approx(np.mean(tr["certified"]))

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


TRAINS = RunConfig(
    sims=("cartpole",),
    policies={"cartpole": ("mlp", "lqr", "adversarial")},
    perturbations=("none",),
    seeds=(0, 1),
    steps={"cartpole": 240},
    sidecar=(),
)


@pytest.mark.slow
def test_a_missing_checkpoint_is_trained_in_the_pool_while_the_other_episodes_run(tmp_path):
    root = tmp_path / "artifacts"  # empty: the cart-pole MLP is trained by the run, with its defaults
    run_dir, summary = run(TRAINS, tmp_path / "run", jobs=2, artifacts=root, extras=False, progress=False)
    assert is_trained(root / "cartpole-mlp") and (root / "cartpole-demos").is_dir()
    assert summary["complete"] and not summary["skipped"] and len(summary["episodes"]) == 12
    trained = (root / "cartpole-mlp" / "training.json").stat().st_mtime
    finished = {r["key"]: (run_dir / r["trace"]).stat().st_mtime for r in summary["episodes"]}
    learned = [r for r in summary["episodes"] if r["policy"] == "mlp"]
    assert len(learned) == 4 and all(r["checkpoint"] == str(root / "cartpole-mlp") for r in learned)
    assert all(finished[r["key"]] > trained for r in learned)
    assert any(t < trained for k, t in finished.items() if "/mlp/" not in k)  # run meanwhile
    assert summary["policies"]["cartpole-mlp"]["train_seconds"] > 0
    demos = summary["demos"]["cartpole"]  # the shared demonstrations, recorded by a task of their own
    assert demos["folder"] == str(root / "cartpole-demos") and demos["wall_s"] > 0 and demos["cpu_s"] > 0
    assert json.loads((run_dir / "demos.json").read_text()) == summary["demos"]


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


KILLED = RunConfig(
    sims=("cartpole",),
    policies={"cartpole": ("lqr", "adversarial", "noisy")},
    perturbations=("none", "push"),
    seeds=(0, 1),
    steps={"cartpole": 600},
    sidecar=(),
)
KILLED_SCRIPT = """
import sys
from pathlib import Path
from sim.bench.matrix import RunConfig
from sim.bench.runner import run
cfg = RunConfig.from_dict({config})
run(cfg, Path(sys.argv[1]), jobs=2, train=False, extras=False, progress=False)
"""


def _lines(path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


@pytest.mark.slow
def test_killed_benchmark_leaves_no_worker_and_resumes_exactly(tmp_path):
    out = tmp_path / "killed"
    script = KILLED_SCRIPT.format(config=repr(KILLED.to_dict()))
    proc = subprocess.Popen([sys.executable, "-c", script, str(out)], cwd=ROOT)
    try:
        deadline = time.monotonic() + 120
        while len(_lines(out / "episodes.jsonl")) < 2:  # a few episodes done, more running
            assert proc.poll() is None and time.monotonic() < deadline, "the benchmark did not start"
            time.sleep(0.05)
        children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 2, children  # the workers (and multiprocessing's resource tracker)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        _, alive = psutil.wait_procs(children, timeout=5)
        assert not alive, f"still running after the benchmark was killed: {alive}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    done = {json.loads(line)["key"]: json.loads(line)["wall_s"] for line in _lines(out / "episodes.jsonl")}
    assert 0 < len(done) < len(KILLED.episodes())

    _, summary = run(KILLED, out, jobs=2, train=False, extras=False, progress=False)
    keys = [json.loads(line)["key"] for line in _lines(out / "episodes.jsonl")]
    assert sorted(keys) == sorted(e.key for e in KILLED.episodes())  # none lost, none twice
    assert summary["complete"] and not list((out / "traces").glob("*.tmp*"))
    kept = {r["key"]: r["wall_s"] for r in summary["episodes"] if r["key"] in done}
    assert kept == pytest.approx(done)  # the episodes finished before the kill were not rerun


@pytest.mark.slow
def test_report_prose_follows_the_run_config(tiny_run):
    import dataclasses

    from sim.bench.text import markdown

    run_dir, summary, _ = tiny_run
    md = (run_dir / "report.md").read_text()
    assert "cartpole 240 Hz, arm 240 Hz" in md and "scaled onto V = 0.5 c" in md
    assert (
        "cartpole ±(0.05 m, 0.05 m/s, 0.1 rad, 0.05 rad/s)" in md and "arm ±(0.01 rad ×7, 0 rad/s ×7)" in md
    )
    assert "cartpole 120 steps (0.5 s), arm 40 steps (0.2 s)" in md  # TINY's episode lengths
    other = dataclasses.replace(TINY, fill=0.3, initial_spread={"cartpole": (0.2,) * 4, "arm": (0.03,) * 14})
    md = markdown(summary, other, {"latency": "plots/latency.png"})
    assert "scaled onto V = 0.3 c" in md and "cartpole ±(0.2 m, 0.2 m/s, 0.2 rad, 0.2 rad/s)" in md
