"""`safety-filter coverage`: the three fractions of a state box, and the slice plot."""

import json

import numpy as np

from filter import load_config
from filter.cli import main as cli_main
from filter.coverage import Coverage, plot_slice
from tests.conftest import CONFIGS

TIGHT = CONFIGS / "cartpole_tight.yaml"


def test_the_sets_are_nested_on_chosen_states():
    """x* is in S; a state just outside S but well inside the box is certified by a plan; a state whose
    tilt and rate cannot be caught within the force limit is neither certified nor controllable."""
    cov = Coverage(load_config(TIGHT), horizon=25, hold=10)
    d = cov.design
    assert cov.in_S(np.zeros(4)) and cov.certified(np.zeros(4))
    edge = np.array([0.0, 0.0, 1.3, 0.0]) * np.sqrt(d.level.c / d.P[2, 2])  # outside S along θ
    assert not cov.in_S(edge) and cov.certified(edge) and cov.controllable(edge)
    hopeless = np.array([0.0, 0.0, 0.19, 1.9])  # falling at the edge of the |θ| ≤ 0.2 box
    assert not cov.certified(hopeless) and not cov.controllable(hopeless)


def test_coverage_json(capsys):
    assert cli_main(["coverage", str(TIGHT), "--samples", "40", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert {"in_S", "certified", "controllable"} <= set(r)
    assert 0.0 <= r["in_S"] <= r["certified"] <= 1.0 and r["samples"] == 40
    assert r["certified"] > r["in_S"]  # the predictive filter certifies beyond the ellipsoid


def test_slice_plot_is_a_png(tmp_path):
    png = tmp_path / "slice.png"
    plot_slice(load_config(TIGHT), str(png), horizon=25, hold=10, grid=5)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
