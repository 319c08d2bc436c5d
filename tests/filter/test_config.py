"""Configuration: the cart-pole file, Bryson weights, refusal of bad files by field, the design CLI."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from filter import ConfigError, SafetyFilter, load_config
from filter.cli import main as cli_main
from filter.design import Design
from tests.conftest import CONFIGS

CARTPOLE = CONFIGS / "cartpole.yaml"


def test_cartpole_analytic_model_includes_pole_inertia():
    """Matches PyBullet's own central-difference linearization (numbers in notes/pybullet.md)."""
    A, B = load_config(CARTPOLE).matrices()
    np.testing.assert_allclose(A[1, 2], -0.71732, atol=1e-5)
    np.testing.assert_allclose(A[3, 2], 15.78112, atol=5e-5)
    np.testing.assert_allclose(B.ravel(), [0, 0.97557, 0, -1.46243], atol=1e-5)


def test_bryson_weights():
    Q, R, W = load_config(CARTPOLE).weights()
    np.testing.assert_allclose(np.diag(Q), 1 / np.array([1.0, 1.0, 0.3, 1.0]) ** 2)
    np.testing.assert_allclose(R, [[1 / 9]])
    np.testing.assert_allclose(W, R)


def test_cartpole_design_is_stable_and_bounded_by_a_limit():
    d = Design.from_config(load_config(CARTPOLE))
    assert d.spectral_radius < 1
    assert d.ctrb_rank == 4
    assert d.level.c > 0 and d.level.c == pytest.approx(0.95 * d.level.c_max)
    # every point of the ellipsoid respects the force limit through the LQR law
    extent = np.sqrt(d.level.c * (d.K @ np.linalg.inv(d.P) @ d.K.T))
    assert extent.item() <= 10.0 + 1e-9


def _write(tmp_path, **changes) -> Path:
    raw = yaml.safe_load(CARTPOLE.read_text())
    for dotted, value in changes.items():
        node = raw
        *parents, leaf = dotted.split("__")
        for key in parents:
            node = node[key]
        if value is ...:
            del node[leaf]
        else:
            node[leaf] = value
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


@pytest.mark.parametrize(
    ("changes", "field", "fragment"),
    [
        ({"dt": -0.01}, "dt", "greater than 0"),
        ({"Q": [1.0, 2.0]}, "Q", "4x4"),
        ({"R": {"bryson": [-1.0]}}, "R.bryson.0", "greater than 0"),
        ({"fallback": ...}, "fallback", "required"),
        ({"u_goal": [20.0]}, "u_goal", "inside input_limits"),
        ({"model__cart_mass": 0}, "model.cart_mass", "greater than 0"),
        ({"model__kind": "magic"}, "model", "kind"),
        ({"barrier__gamma": 1.5}, "barrier.gamma", "less than or equal to 1"),
        ({"state_limits__lower": [-2.4, None, -0.8]}, "state_limits", "lower has 3 entries but upper has 4"),
        ({"input_limits__lower": [11.0]}, "input_limits", "not below upper"),
        ({"colour": "blue"}, "colour", "Extra inputs"),
    ],
)
def test_bad_config_names_its_field(tmp_path, changes, field, fragment):
    with pytest.raises(ConfigError) as info:
        load_config(_write(tmp_path, **changes))
    text = str(info.value)
    assert field in text and fragment in text, text


def test_not_yaml_and_missing_file(tmp_path):
    bad = tmp_path / "x.yaml"
    bad.write_text("plant: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")


def test_matrix_model_and_model_file(tmp_path):
    A, B = load_config(CARTPOLE).matrices()
    (tmp_path / "model.json").write_text(
        json.dumps({"A": A.tolist(), "B": B.tolist(), "x_goal": [0, 0, 0, 0]})
    )
    by_file = load_config(_write(tmp_path, model={"kind": "file", "path": "model.json"}, x_goal=None))
    np.testing.assert_allclose(by_file.matrices()[0], A)
    assert by_file.x_goal == [0, 0, 0, 0]
    by_matrix = load_config(_write(tmp_path, model={"kind": "matrices", "A": A.tolist(), "B": B.tolist()}))
    np.testing.assert_allclose(Design.from_config(by_matrix).K, Design.from_config(load_config(CARTPOLE)).K)
    with pytest.raises(ConfigError, match="model.path"):
        load_config(_write(tmp_path, model={"kind": "file", "path": "nowhere.json"}))


def test_design_cli_text_and_json(capsys):
    assert cli_main(["design", str(CARTPOLE)]) == 0
    text = capsys.readouterr().out
    assert "spectral radius" in text and "(stable)" in text and "barrier level" in text
    assert cli_main(["design", str(CARTPOLE), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    for key in ("dt", "x_goal", "u_goal", "A_d", "B_d", "K", "P", "eigenvalues", "level", "binding"):
        assert key in data
    assert all(np.hypot(re, im) < 1 for re, im in data["eigenvalues"])
    assert data["dt"] == pytest.approx(1 / 240)


def test_design_cli_refuses_bad_config(tmp_path, capsys):
    assert cli_main(["design", str(_write(tmp_path, dt=0))]) == 2
    assert "dt" in capsys.readouterr().err


def test_service_block_is_optional_in_process(tmp_path):
    """An in-process user needs no service: block; the core never validates it."""
    raw = yaml.safe_load(CARTPOLE.read_text())
    del raw["service"]
    path = tmp_path / "no_service.yaml"
    path.write_text(yaml.safe_dump(raw))
    f = SafetyFilter.from_config(path)
    assert f.config.service is None
    assert f.filter(np.zeros(4), np.zeros(1)).mode == "pass"


@pytest.mark.parametrize(
    ("changes", "fragment"),
    [
        ({"R": [-1.0]}, "R must be positive definite"),
        ({"Q": [-1.0, 1.0, 1.0, 1.0]}, "Q must be positive semi-definite"),
        ({"Q": [[1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "Q must be symmetric"),
        ({"weight": [0.0]}, "weight must be positive definite"),
        ({"weight": [-2.0]}, "weight must be positive definite"),
        (
            {
                "model": {
                    "kind": "matrices",
                    "A": [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, ".nan"]],
                    "B": [[0], [1], [0], [1]],
                }
            },
            "finite",
        ),
        (
            {
                "model": {
                    "kind": "matrices",
                    "A": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                    "B": [[0], [0], [0], [1]],
                }
            },
            "not stabilizable",
        ),
    ],
)
def test_unsound_weights_and_models_are_refused_at_load(tmp_path, changes, fragment):
    """Refused by load_config, with the field and the reason, before any filter is built."""
    raw = yaml.safe_load(CARTPOLE.read_text())
    raw.update(changes)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw).replace("'.nan'", ".nan"))
    with pytest.raises(ConfigError, match=fragment):
        load_config(path)


def _unstable_plant(tmp_path, dt: float, robustness: float = 1e-6):
    """The 2-state plant A = [[15, 1], [0, 7.5]], B = [0, 1]ᵀ of the hardening issue."""
    raw = {
        "plant": "fast",
        "dt": dt,
        "states": [{"name": "x1", "unit": "m"}, {"name": "x2", "unit": "m"}],
        "inputs": [{"name": "u", "unit": "N"}],
        "model": {"kind": "matrices", "A": [[15.0, 1.0], [0.0, 7.5]], "B": [[0.0], [1.0]]},
        "x_goal": [0.0, 0.0],
        "u_goal": [0.0],
        "Q": [1.0, 1.0],
        "R": [1.0],
        "input_limits": {"lower": [-1.0], "upper": [1.0]},
        "barrier": {"gamma": 0.2, "robustness": robustness},
        "fallback": {"threshold": 1e6},
    }
    path = tmp_path / f"fast-{dt}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_designs_that_cannot_be_evaluated_accurately_are_refused(tmp_path):
    """A plant that grows 3e6-fold per period is refused at load; at dt = 0.5 s the condition's rounding
    error (0.06 c) exceeds the band and the design is refused naming it; at dt = 0.1 s it is accepted
    with a bound far below the band."""
    with pytest.raises(ConfigError, match="grows by more than"):
        load_config(_unstable_plant(tmp_path, 1.0))
    with pytest.raises(ValueError, match="cannot be evaluated to the accuracy"):
        Design.load(_unstable_plant(tmp_path, 0.5))
    d = Design.load(_unstable_plant(tmp_path, 0.1))
    assert 0.0 < d.evaluation_error < 1e-7 and d.to_dict()["evaluation_error"] == d.evaluation_error


def test_predicted_barrier_never_exceeds_the_level(tmp_path):
    """h(x⁺) = c − V(x⁺) ≤ c whatever rounding does to V near x*."""
    f = SafetyFilter.from_config(_unstable_plant(tmp_path, 0.1))
    rng = np.random.default_rng(0)
    for _ in range(500):
        d = f.filter(rng.normal(0, 1e-9, 2), rng.normal(0, 1e-9, 1))
        assert d.barrier_next <= f.design.level.c and d.raw_barrier_next <= f.design.level.c
