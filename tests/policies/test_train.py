"""Training (``safety-train`` / ``train``): MLP, Diffusion, arm ACT, save → reload, caching, the CLI.
Every model here trains for seconds on real PyBullet demos; nothing depends on a cached checkpoint."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from policies import load_policy, make_policy
from policies.base import LQRPolicy
from policies.demos import PLANTS, load_frames
from policies.mlp import MLP, MLPPolicy
from policies.push_expert import PushExpert
from policies.train import (
    default_settings,
    ensure_trained,
    is_trained,
    main,
    probe,
    settings_record,
    task_feature_names,
    train,
)
from policies.trainers import optimize

TINY = {"episodes": 2, "episode_steps": 150}


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    torch.set_num_threads(1)


def _probe_matches(out) -> None:
    info = json.loads((out / "training.json").read_text())
    states = np.array(info["probe"]["states"])
    np.testing.assert_array_equal(probe(load_policy(out), states), np.array(info["probe"]["actions"]))


def test_mlp_learns_the_expert_and_reloads_identically(tmp_path):
    out = train("cartpole", "mlp", tmp_path / "mlp", steps=400, batch_size=128, progress=False, **TINY)
    _probe_matches(out)
    policy = load_policy(out)
    assert isinstance(policy, MLPPolicy) and policy.name == "mlp"

    # Behaviour cloning did something: far closer to the LQR labels than the untrained network.
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frames = load_frames(LeRobotDataset("local/cartpole_expert", root=out / "dataset"))
    states, labels = frames["state"], frames["action"]
    trained = np.array([policy.act(x) for x in states])
    torch.manual_seed(0)
    untrained = MLP(policy.model.config)
    untrained.set_stats(states, labels)
    before = np.array([MLPPolicy(untrained).act(x) for x in states])
    err, err0 = np.abs(trained - labels).mean(), np.abs(before - labels).mean()
    assert err < 0.3 * err0, (err, err0)
    assert np.array_equal(LQRPolicy(PLANTS["cartpole"].config).act(states[0]), labels[0].astype(np.float32))


def test_cli_writes_checkpoint_loss_log_and_reuses_the_dataset(tmp_path, capsys):
    out = tmp_path / "cli"
    args = "--sim cartpole --policy mlp --steps 30 --episodes 1 --episode-steps 100 --seed 4".split()
    assert main([*args, "--out", str(out)]) == 0
    assert "saved" in capsys.readouterr().out
    info = json.loads((out / "training.json").read_text())
    assert info["settings"]["steps"] == 30 and info["settings"]["seed"] == 4 and info["frames"] == 100
    assert info["settings"]["sigma"] == PLANTS["cartpole"].sigma
    with (out / "loss.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == list(range(1, 31))
    assert all(np.isfinite(float(r["loss"])) for r in rows)
    assert {"mlp_config.json", "mlp.safetensors"} <= {p.name for p in out.iterdir()}

    # A second model on the first one's demos: no new dataset is recorded.
    info_file = out / "dataset" / "meta" / "info.json"
    mtime = info_file.stat().st_mtime_ns
    spec = {"seed": 4, "episodes": 1, "episode_steps": 100}
    out2 = train(
        "cartpole", "mlp", tmp_path / "cli2", dataset=out / "dataset", steps=5, progress=False, **spec
    )
    assert info_file.stat().st_mtime_ns == mtime and not (out2 / "dataset").exists()
    assert json.loads((out2 / "training.json").read_text())["frames"] == 100


def test_ensure_trained_caches_and_make_policy_loads(tmp_path):
    root = tmp_path / "artifacts"
    out = ensure_trained("cartpole", "mlp", root=root, steps=10, episodes=1, episode_steps=50)
    assert out == root / "cartpole-mlp"
    stamp = (out / "training.json").stat().st_mtime_ns
    assert ensure_trained("cartpole", "mlp", root=root, steps=10, episodes=1, episode_steps=50) == out
    assert (out / "training.json").stat().st_mtime_ns == stamp  # not retrained
    p = make_policy("mlp", "configs/cartpole.yaml", path=out)
    assert p.act(np.zeros(4)).shape == (1,)
    with pytest.raises(FileNotFoundError, match="safety-train"):
        make_policy("mlp", "configs/cartpole.yaml", path=tmp_path / "nothing")


def test_a_changed_recipe_retrains_the_cached_checkpoint(tmp_path, caplog):
    root, small = tmp_path / "artifacts", {"steps": 10, "episodes": 1, "episode_steps": 50}
    out = ensure_trained("cartpole", "mlp", root=root, **small)
    assert json.loads((out / "training.json").read_text())["defaults"] is False and is_trained(out)
    with caplog.at_level("WARNING", logger="policies.train"):
        ensure_trained("cartpole", "mlp", root=root, **{**small, "steps": 12})
    assert "trained with other settings" in caplog.text
    with (out / "loss.csv").open() as fh:
        assert len(fh.readlines()) == 1 + 12  # retrained with the new settings

    # A checkpoint of the defaults from before training.json recorded "defaults" (and before a field
    # existed): current while its settings are today's defaults, stale once the recipe changes.
    info = json.loads((out / "training.json").read_text())
    del info["defaults"]
    info["settings"] = settings_record("cartpole", default_settings("cartpole", "mlp"))
    del info["settings"]["dagger_rounds"]
    (out / "training.json").write_text(json.dumps(info))
    assert is_trained(out)
    info["settings"]["steps"] += 1
    (out / "training.json").write_text(json.dumps(info))
    assert not is_trained(out)


def test_defaults_and_validation():
    s = default_settings("cartpole", "act")
    assert s.episodes * s.episode_steps >= 10_000 and s.steps >= 1000
    with pytest.raises(ValueError, match="unknown sim"):
        train("pendulum", "act", "/nonexistent")
    with pytest.raises(ValueError, match="unknown policy"):
        train("cartpole", "vqbet", "/nonexistent")
    push = default_settings("arm_push", "diffusion")
    assert push.gravity_residual and push.joint_damping == 10.0
    for damping in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="joint_damping must be ≥ 0"):
            replace(push, joint_damping=damping)
    with pytest.raises(ValueError, match="set both"):
        replace(push, gravity_residual=False)  # a brake with no base controller to brake


@pytest.mark.slow
def test_diffusion_reloads_identically_per_seed(tmp_path):
    out = train("cartpole", "diffusion", tmp_path / "diff", steps=20, progress=False, **TINY)
    _probe_matches(out)
    p = load_policy(out)
    assert p.name == "diffusion"
    x = np.array([0.0, 0.0, 0.05, 0.0])
    p.reset(seed=1)
    a = [p.act(x) for _ in range(10)]  # n_action_steps = 8: a second chunk is sampled
    p.reset(seed=1)
    np.testing.assert_array_equal([p.act(x) for _ in range(10)], a)


@pytest.mark.slow
def test_arm_act_trains_and_acts(tmp_path):
    out = train("arm", "act", tmp_path / "arm", steps=20, progress=False, **TINY)
    _probe_matches(out)
    p = load_policy(out)
    u = p.act(np.concatenate([np.array([0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0]), np.zeros(7)]))
    assert u.shape == (7,) and u.dtype == np.float64 and np.all(np.isfinite(u))


def test_optimize_draws_frames_in_proportion_to_their_weights():
    model = torch.nn.Linear(1, 1)
    drawn: list[torch.Tensor] = []

    def loss_fn(idx: torch.Tensor) -> torch.Tensor:
        drawn.append(idx)
        return model(idx[:, None].float()).pow(2).mean()

    s = replace(default_settings("cartpole", "mlp"), batch_size=500)
    weights = np.r_[
        np.zeros(10), np.ones(10), 3 * np.ones(10)
    ]  # frames 0-9 never, 20-29 3x as often as 10-19
    losses = optimize(model, loss_fn, 30, s, steps=4, desc="weighted", progress=False, weights=weights)
    assert [step for step, _ in losses] == [1, 2, 3, 4]
    idx = torch.cat(drawn).numpy()
    assert idx.min() >= 10 and idx.max() <= 29
    assert np.mean(idx >= 20) == pytest.approx(0.75, abs=0.03)  # 2000 draws: 3 sigma ~ 0.03
    drawn.clear()
    optimize(model, loss_fn, 30, s, steps=2, desc="uniform", progress=False)
    assert np.mean(torch.cat(drawn).numpy() < 10) == pytest.approx(1 / 3, abs=0.04)


def test_optimize_keeps_the_moving_average_of_the_weights():
    def trained(decay: float | None, steps: int = 200) -> torch.Tensor:
        torch.manual_seed(0)
        model = torch.nn.Linear(2, 1)
        target = torch.tensor([[1.0, -2.0]])
        s = replace(default_settings("cartpole", "mlp"), batch_size=8, lr=0.1, ema_decay=decay)
        x = torch.randn(64, 2)

        def loss_fn(idx: torch.Tensor) -> torch.Tensor:
            return (model(x[idx]) - x[idx] @ target.T).pow(2).mean()

        optimize(model, loss_fn, 64, s, steps=steps, desc="ema", progress=False)
        return model.weight.detach()

    last = trained(None)
    assert torch.allclose(last, torch.tensor([[1.0, -2.0]]), atol=1e-2)  # it learns
    assert torch.equal(trained(0.0), last)  # decay 0: the average is the last iterate
    assert torch.equal(trained(1.0), trained(None, steps=1))  # decay 1: it stays at the first iterate
    averaged = trained(0.9)
    assert not torch.equal(averaged, last) and torch.allclose(averaged, last, atol=5e-2)


@pytest.mark.parametrize("policy", ["mlp", "act"])
def test_a_checkpoint_of_an_older_expert_law_or_feature_set_is_stale(tmp_path, policy):
    """The push expert's law has a version and the LeRobot policies' task features a list of names: a
    default checkpoint trained on an older law's demos or another feature set (or recorded before
    checkpoints stored them) is retrained, one of today's is current."""
    out = tmp_path / f"arm_push-{policy}"
    out.mkdir()
    settings = default_settings("arm_push", policy)
    info = {
        "sim": "arm_push",
        "policy": policy,
        "defaults": True,
        "settings": settings_record("arm_push", settings),
        "expert_version": PushExpert.version,
        "task_features": task_feature_names(settings),
    }
    assert (info["task_features"] is None) == (policy == "mlp")
    (out / "training.json").write_text(json.dumps(info))
    assert is_trained(out)
    stale = [{**info, "expert_version": PushExpert.version - 1}, {k: info[k] for k in list(info)[:4]}]
    if policy == "act":
        stale.append({**info, "task_features": info["task_features"][:-1]})
    for record in stale:
        (out / "training.json").write_text(json.dumps(record))
        assert not is_trained(out)
