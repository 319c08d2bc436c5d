"""The matrix: restriction, episodes, seeded initial states inside S, a hash independent of where the
files are installed."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from filter import Design
from policies.plants import PLANTS
from sim.bench import matrix
from sim.bench.matrix import RunConfig, config_hash, initial_state
from tests.conftest import CONFIGS


def test_initial_states_are_shared_seeded_and_inside_the_safe_set():
    cfg = RunConfig()
    for sim in ("cartpole", "arm"):
        d = Design.load(CONFIGS / f"{sim}.yaml")
        states = [initial_state(sim, seed, d, cfg) for seed in range(20)]
        np.testing.assert_array_equal(states[3], initial_state(sim, 3, d, cfg))
        assert all(cfg.fill * d.level.c - 1e-9 <= d.barrier(x) <= d.level.c for x in states)
        assert len({tuple(x) for x in states}) == 20
        spread = np.asarray(cfg.initial_spread[sim])
        assert all(np.all(np.abs(x - d.x_goal) <= spread + 1e-15) for x in states)


def test_the_spread_and_fill_of_the_config_are_used():
    d = Design.load(CONFIGS / "cartpole.yaml")
    wide = dataclasses.replace(RunConfig(), initial_spread={"cartpole": (1.0, 1.0, 0.5, 1.0)}, fill=0.25)
    x = initial_state("cartpole", 0, d, wide)
    assert d.barrier(x) == pytest.approx((1 - 0.25) * d.level.c)  # scaled onto V = fill · c


def test_restrict_and_episodes():
    cfg = RunConfig().restrict(["cartpole"], ["lqr", "pid", "adversarial"], ["none"], 1)
    assert cfg.sims == ("cartpole",) and cfg.seeds == (0,) and set(cfg.initial_spread) == {"cartpole"}
    keys = [e.key for e in cfg.episodes()]
    assert keys[:2] == ["cartpole/lqr/off/none/0", "cartpole/lqr/on/none/0"]
    assert keys[-1] == "cartpole/adversarial/sidecar/none/0" and len(keys) == 3 * 2 + 2
    assert RunConfig().restrict(["arm"], ["pid", "lqr"]).policies == {"arm": ("lqr",)}  # PID: cart-pole only
    with pytest.raises(ValueError, match="wobble"):
        RunConfig().restrict(perturbations=["push+wobble"])
    assert RunConfig.from_dict(RunConfig.full_matrix().to_dict()) == RunConfig.full_matrix()


def test_every_benchmark_plant_is_a_registry_plant():
    cfg = RunConfig()
    assert set(cfg.sims) <= set(PLANTS) and set(cfg.steps) == set(cfg.initial_spread) == set(cfg.sims)


def test_hash_does_not_depend_on_where_the_configs_are(tmp_path, monkeypatch):
    cfg = RunConfig()
    digest, material = config_hash(cfg)
    assert set(material["files"]) == {
        "configs/cartpole.yaml",
        "configs/cartpole_tight.yaml",
        "configs/arm.yaml",
        "configs/arm_model.json",
        "configs/arm_push.yaml",
        "configs/kuka_iiwa.urdf",
    }
    elsewhere = tmp_path / "installed" / "configs"
    shutil.copytree(CONFIGS, elsewhere)
    monkeypatch.setattr(matrix, "config_file", lambda sim: elsewhere / PLANTS[sim].config.split("/")[-1])
    assert config_hash(cfg)[0] == digest
    (elsewhere / "arm_model.json").write_text((elsewhere / "arm_model.json").read_text() + " ")
    assert config_hash(cfg)[0] != digest  # the model file is hashed too
