"""The Q/R lab and its standalone report (plots and Markdown from the lab's own values)."""

from __future__ import annotations

import json

import pytest

from sim.bench import report
from sim.bench.sweep import Q_THETA, R_VALUES, sweep


@pytest.mark.slow
def test_lab_rows_and_its_section(tmp_path):
    lab = sweep(duration=2.0)
    assert [r["Q_theta"] for r in lab["rows"][:4]] == list(Q_THETA)
    assert [r["R"] for r in lab["rows"][4:]] == list(R_VALUES)
    forces = [r["peak_abs_force_N"] for r in lab["rows"][4:]]
    assert forces == sorted(forces, reverse=True)  # more expensive input, gentler push
    assert lab["real_force_limit_N"] == 10.0
    assert [r["exceeds_limit"] for r in lab["rows"]] == [r["peak_abs_force_N"] > 10.0 for r in lab["rows"]]
    (tmp_path / "sweep.json").write_text(json.dumps(lab))
    text = report.extras(tmp_path)
    assert "Q/R lab" in text and (tmp_path / "plots" / "sweep.png").exists()
    assert f"for {lab['duration_s']:.0f} s with the unsaturated law" in text  # the run's own duration
    assert (tmp_path / "report.md").read_text() == text
