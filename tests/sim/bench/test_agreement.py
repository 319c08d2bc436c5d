"""Sidecar versus in-process agreement: where an episode first departs from its twin, and why."""

from __future__ import annotations

from sim.bench.record import write_trace
from sim.bench.summary import _agreement
from sim.bench.text import _first_difference

COLUMNS = ["mode", "reason", "u_cmd_F", "latency_us"]


def _episodes(tmp_path, sidecar_rows, in_process_rows):
    traces = {"sidecar": sidecar_rows, "on": in_process_rows}
    episodes = {}
    for flt, rows in traces.items():
        key = f"cartpole/lqr/{flt}/none/0"
        write_trace(tmp_path / "traces" / f"{flt}.parquet", COLUMNS, rows)
        episodes[key] = {"key": key, "filter": flt, "trace": f"traces/{flt}.parquet", "error": None}
    return episodes


def test_a_late_sidecar_decision_is_named_where_the_episode_departs(tmp_path):
    plain = [("pass", "ok", 1.0, 20.0)] * 3
    late = [("pass", "ok", 1.0, 900.0), ("fallback", "stale_command", 0.5, 23000.0)]
    late.append(("fallback", "hysteresis", 0.4, 800.0))
    (row,) = _agreement(tmp_path, _episodes(tmp_path, late, plain))["episodes"]
    assert not row["identical"] and row["agreeing_steps"] == 1
    assert row["first_difference"] == {"step": 1, "sidecar": "stale_command", "in_process": "ok"}
    assert _first_difference(row) == "step 1, reason stale_command (sidecar) / ok (in-process)"


def test_identical_episodes_have_no_first_difference_and_a_shorter_one_departs_where_it_ends(tmp_path):
    plain = [("pass", "ok", 1.0, 20.0)] * 3
    ag = _agreement(tmp_path, _episodes(tmp_path, plain, plain))
    assert ag["all_identical"] and ag["episodes"][0]["first_difference"] is None
    assert _first_difference(ag["episodes"][0]) == "—"
    (row,) = _agreement(tmp_path, _episodes(tmp_path, plain[:2], plain))["episodes"]
    assert row["first_difference"] == {"step": 2, "sidecar": None, "in_process": "ok"}
