"""The run folder on disk: atomic traces, torn lines, stale temporary files, where run folders go."""

from __future__ import annotations

import json
import math

import numpy as np

from sim.bench import record
from sim.bench.record import (
    append_record,
    choose_run_dir,
    json_safe,
    link_latest,
    load_episodes,
    read_trace,
    repair,
    write_trace,
)


def test_trace_round_trip_keeps_column_types(tmp_path):
    cols = ["t", "mode", "viol_track", "certified", "solver_iterations"]
    data = write_trace(tmp_path / "traces" / "a.parquet", cols, [(0.0, "pass", False, True, 3)])
    back = read_trace(tmp_path / "traces" / "a.parquet")
    assert back.keys() == data.keys() and back["mode"][0] == "pass" and back["certified"].dtype == bool
    assert back["solver_iterations"].dtype == np.int64 and not list((tmp_path / "traces").glob("*.tmp*"))
    assert read_trace(tmp_path / "traces" / "a.parquet", ["t"]).keys() == {"t"}


def test_episodes_need_their_trace_and_torn_lines_are_cut(tmp_path):
    (tmp_path / "traces").mkdir()
    (tmp_path / "traces" / "a.parquet").write_bytes(b"x")
    (tmp_path / "traces" / "b.parquet.tmp123").write_bytes(b"half")
    jsonl = tmp_path / "episodes.jsonl"
    append_record(jsonl, {"key": "a", "trace": "traces/a.parquet", "v": math.nan})
    append_record(jsonl, {"key": "c", "trace": "traces/c.parquet"})  # its trace is missing
    with jsonl.open("a") as fh:
        fh.write('{"key": "b", "tra')  # killed mid-append
    assert set(load_episodes(tmp_path)) == {"a"} and load_episodes(tmp_path)["a"]["v"] is None
    repair(tmp_path)
    assert jsonl.read_text().endswith("}\n") and len(jsonl.read_text().splitlines()) == 2
    assert not list((tmp_path / "traces").glob("*.tmp*"))


def test_run_folders_go_to_the_flag_the_environment_or_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("SAFETY_RUNS", raising=False)
    assert record.runs_root() == record.Path("runs")
    new = choose_run_dir("abcdef0123", None, None)
    assert new.parent == record.Path("runs") and new.name.endswith("-abcdef01")
    monkeypatch.setenv("SAFETY_RUNS", str(tmp_path / "elsewhere"))
    assert choose_run_dir("abcdef0123", None, None).parent == tmp_path / "elsewhere"
    assert choose_run_dir("abcdef0123", tmp_path / "mine", None) == tmp_path / "mine"
    # an unfinished run of the same configuration is resumed
    old = tmp_path / "elsewhere" / "20260101T000000Z-abcdef01"
    old.mkdir(parents=True)
    assert choose_run_dir("abcdef0123", None, None) == old
    link_latest(old)
    assert (tmp_path / "elsewhere" / "latest").resolve() == old.resolve()
    (old / "summary.json").write_text(json.dumps({"complete": True}))
    assert choose_run_dir("abcdef0123", None, None) != old


def test_json_safe():
    assert json_safe({"a": [np.float64(1.5), math.inf], 2: np.int64(3)}) == {"a": [1.5, None], "2": 3}
