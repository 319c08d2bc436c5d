"""The runner's schedule: training first (a plant's demonstrations, then its kinds side by side), episodes
of a learned policy once their checkpoint is trained, the rest in the order added; the training plan orders
the plants' kinds longest first."""

from __future__ import annotations

import dataclasses
import json

from sim.bench import blend
from sim.bench.matrix import RunConfig
from sim.bench.runner import LEARNED_EPISODE, OTHER, TRAIN, Schedule, Task, _Lab, _plan_training


def _task(name: str) -> Task:
    return Task("episode", name, print, ())


def _drain(schedule: Schedule) -> list[str]:
    out = []
    while (task := schedule.pop()) is not None:
        out.append(task.item)
    return out


def test_ready_tasks_go_by_rank_then_in_the_order_added():
    s = Schedule()
    s.add(_task("lqr-1"), OTHER)
    s.add(_task("mlp-1"), LEARNED_EPISODE)
    s.add(_task("lqr-2"), OTHER)
    s.add(_task("train"), TRAIN)
    assert _drain(s) == ["train", "mlp-1", "lqr-1", "lqr-2"]


def test_a_task_waits_for_its_checkpoint_then_goes_first_or_is_dropped():
    s = Schedule()
    s.add(_task("act-1"), LEARNED_EPISODE, after=("cartpole", "act"))
    s.add(_task("dp-1"), LEARNED_EPISODE, after=("arm_push", "diffusion"))
    s.add(_task("lqr-1"), OTHER)
    s.add(_task("lqr-2"), OTHER)
    assert s.pop().item == "lqr-1" and s.waiting() == 2
    s.release(("cartpole", "act"))
    assert s.pop().item == "act-1"  # ahead of lqr-2, added before it was ready
    assert [t.item for t in s.drop(("arm_push", "diffusion"))] == ["dp-1"]
    assert _drain(s) == ["lqr-2"] and s.waiting() == 0


def test_a_plants_trainings_wait_for_its_demos_and_fall_with_them():
    s = Schedule()
    demos = ("arm_push", "demos")
    s.add(Task("demos", demos, print, ()), TRAIN)
    for kind in ("diffusion", "act"):
        s.add(Task("train", ("arm_push", kind), print, ()), TRAIN, after=demos)
        s.add(_task(f"{kind}-1"), LEARNED_EPISODE, after=("arm_push", kind))
    s.add(_task("lqr-1"), OTHER)
    assert s.pop().item == demos and s.waiting() == 4
    s.release(demos)  # both trainings ready at once, in the order added, ahead of everything else
    assert [s.pop().item, s.pop().item] == [("arm_push", "diffusion"), ("arm_push", "act")]
    s.release(("arm_push", "act"))
    assert _drain(s) == ["act-1", "lqr-1"]

    s = Schedule()  # demonstrations that failed: their trainings and those trainings' episodes go too
    s.add(Task("train", ("arm_push", "act"), print, ()), TRAIN, after=demos)
    s.add(_task("act-1"), LEARNED_EPISODE, after=("arm_push", "act"))
    s.add(_task("lqr-1"), OTHER)
    assert [t.item for t in s.drop(demos)] == [("arm_push", "act"), "act-1"]
    assert s.waiting() == 0 and _drain(s) == ["lqr-1"]


def test_training_plan_puts_the_longest_chain_first_and_skips_without_training(tmp_path):
    needed = {
        ("cartpole", "mlp"),
        ("cartpole", "act"),
        ("arm", "mlp"),
        ("arm_push", "act"),
        ("arm_push", "diffusion"),
    }
    chains, missing = _plan_training(needed, tmp_path, train=True)
    assert (
        list(chains.items())
        == [
            ("arm_push", ["diffusion", "act"]),
            ("cartpole", ["act", "mlp"]),
            ("arm", ["mlp"]),
        ]
        and not missing
    )
    done = tmp_path / "cartpole-act"
    done.mkdir()  # a checkpoint trained with other settings than the defaults is current as it is
    (done / "training.json").write_text(json.dumps({"sim": "cartpole", "policy": "act", "defaults": False}))
    chains, missing = _plan_training(needed, tmp_path, train=False)
    assert chains == {} and missing == needed - {("cartpole", "act")}


def test_the_blend_lab_runs_the_matrix_push_policies_and_writes_its_result_when_all_are_in(tmp_path):
    cfg = RunConfig().restrict(sims=["arm_push"], policies=["push_expert", "act"])
    lab = _Lab(cfg, tmp_path, tmp_path / "artifacts", {})
    assert list(dict.fromkeys(e.policy for e in lab.episodes)) == ["push_expert", "act", "biased"]
    # at the config's own threshold (3.0) the matrix's push_expert and act episodes are the lab's: run once
    own = [e for e in lab.episodes if dict(e.overrides)["fallback.threshold"] == 3.0]
    twins = [e for e in own if e.policy != "biased"]
    assert sorted(e.key for e in lab.twins.values()) == sorted(e.key for e in twins) and len(twins) == 4
    assert all(key in {e.key for e in cfg.episodes()} and "=" not in key for key in lab.twins)
    assert lab.left == len(lab.episodes) and len(lab.todo) == len(lab.episodes) - len(twins)
    metrics = {
        "success": 1.0,
        "unsafe_steps": 0,
        "intervention_rate": 0.1,
        "certified_rate": 1.0,
        "violation": 0,
    }
    for e in lab.todo:
        if e.policy == "act":  # as if its training failed
            lab.add(None)
        else:
            lab.add({"key": e.key, "policy": e.policy, "error": None, "trace": "none", **metrics})
    for key, e in list(lab.twins.items()):
        if e.policy == "act":
            lab.matrix_record(None, key)
        else:
            record = {"key": key, "policy": e.policy, "error": None, "trace": "traces/x.parquet", **metrics}
            lab.matrix_record(record, key)
    copies = [r for r in lab.records if r["trace"] == "../traces/x.parquet"]
    assert sorted(r["key"] for r in copies) == sorted(e.key for e in twins if e.policy == "push_expert")
    result = json.loads((tmp_path / "blend.json").read_text())
    assert {r["policy"] for r in result["rows"]} == {"push_expert", "biased"}
    assert all(r["episodes"] == 2 for r in result["rows"]) and result["chosen"]["threshold"] == 0.5
    resumed = _Lab(cfg, tmp_path, tmp_path / "artifacts", {})
    assert resumed.episodes == [] and resumed.left == 0  # written: nothing to run again


def test_a_lab_episode_is_a_twin_only_of_the_same_matrix_episode(tmp_path):
    longer = RunConfig().restrict(sims=["arm_push"], policies=["push_expert"])
    longer = dataclasses.replace(longer, steps={**longer.steps, "arm_push": 4800})
    assert _Lab(longer, tmp_path, tmp_path / "artifacts", {}).twins == {}  # other lengths: both run
    cfg = RunConfig().restrict(sims=["arm_push"], policies=["push_expert"])
    key = "arm_push/push_expert/on/none/0"
    record = {"key": key, "error": None, "trace": "traces/t.parquet", "success": 1.0}
    (tmp_path / "run").mkdir()
    resumed = _Lab(cfg, tmp_path / "run", tmp_path / "artifacts", {key: record})  # the matrix had it
    assert key not in resumed.twins and [r["key"] for r in resumed.records] == [f"{key}/fallback.threshold=3"]
    assert resumed.left == len(resumed.episodes) - 1
    spec = blend.specs(["push_expert"], thresholds=(3.0, 5.0), seeds=(0,))
    assert [blend.twin(e, 3.0).overrides for e in spec] == [(), (("fallback.threshold", 5.0),)]


def test_the_labs_chains_run_in_increasing_threshold_and_a_clean_episode_stands_for_those_above(tmp_path):
    cfg = RunConfig().restrict(sims=["arm_push"], policies=["push_expert"])
    lab = _Lab(cfg, tmp_path, tmp_path / "artifacts", {})
    chains = lab.chains()
    assert sorted((c[0].policy, c[0].seed) for c in chains) == [("biased", 0), ("biased", 1)] + [
        ("push_expert", 0),
        ("push_expert", 1),
    ]
    for chain in chains:  # the config's own threshold (3.0): the matrix's twin, not in a chain, if it runs it
        ts = [dict(e.overrides)["fallback.threshold"] for e in chain]
        assert ts == sorted(ts) and len({(e.policy, e.seed) for e in chain}) == 1
        assert (3.0 in ts) == (chain[0].policy == "biased")  # the matrix here: the expert only
    expert = next(c for c in chains if c[0].policy == "push_expert" and c[0].seed == 0)
    by_t = {dict(e.overrides)["fallback.threshold"]: e for e in expert}
    base = {"error": None, "trace": "traces/a.parquet", "success": 1.0}
    lab.add({"key": by_t[1.0].key, "fallback_by_reason": {"deviation": 1.0}} | base, by_t[1.0])
    assert not lab.resolve(by_t[1.5])  # it fell back on deviation at 1.0: 1.5 must run
    lab.add({"key": by_t[1.5].key, "fallback_by_reason": {}} | base, by_t[1.5])
    assert not lab.resolve(by_t[1.0]) and lab.resolve(by_t[2.0]) and lab.resolve(by_t[1e6])
    copies = {r["key"]: r for r in lab.records if "twin_of" in r}
    assert set(copies) == {by_t[2.0].key, by_t[1e6].key}
    assert all(r["twin_of"] == by_t[1.5].key and r["trace"] == "traces/a.parquet" for r in copies.values())
    assert copies[by_t[2.0].key]["overrides"] == {"fallback.threshold": 2.0}
    other = next(c for c in chains if c[0].policy == "push_expert" and c[0].seed == 1)
    matrix_key = "arm_push/push_expert/on/none/1"  # the matrix's, at the config's 3.0, never fell back
    lab.matrix_record({"key": matrix_key, "fallback_by_reason": {}} | base, matrix_key)
    top = other[-1]
    assert dict(top.overrides)["fallback.threshold"] == 1e6 and lab.resolve(top)
    assert not lab.resolve(other[-2])  # 2.0 < 3.0
    assert next(r for r in lab.records if r["key"] == top.key)["trace"] == "../traces/a.parquet"


def test_a_chained_lab_episode_waits_for_the_one_before_and_falls_with_its_checkpoint():
    s = Schedule()
    ck = ("arm_push", "act")
    s.add(Task("train", ck, print, ()), TRAIN)
    s.add(_task("low"), LEARNED_EPISODE, after=ck)
    s.add(_task("high"), LEARNED_EPISODE, after="low")
    s.add(_task("top"), LEARNED_EPISODE, after="high")
    assert s.pop().item == ck and s.pop() is None and s.waiting() == 3
    s.release(ck)
    assert s.pop().item == "low" and s.pop() is None
    s.release("low")
    assert s.pop().item == "high"
    s = Schedule()
    s.add(_task("low"), LEARNED_EPISODE, after=ck)
    s.add(_task("high"), LEARNED_EPISODE, after="low")
    assert [t.item for t in s.drop(ck)] == ["low", "high"] and s.waiting() == 0
