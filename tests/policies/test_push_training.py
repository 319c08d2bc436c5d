"""The push task's learning pipeline on the real ``SafetyFilter/ArmPush-v0`` (PyBullet) and real LeRobot
classes: DART demonstrations of the push expert as a LeRobotDataset, a few training steps of ACT and
Diffusion saved and reloaded with their processors (offline), and the rollout's success flag."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from policies import load_policy, make_policy
from policies.demos import PLANTS, DemoSpec, collect_demos, load_frames, make_env
from policies.push_expert import OBS_NAMES, OBS_SIZE, OBS_UNITS, ArmModel, PushExpert
from policies.push_features import (
    TASK_FEATURE_NAMES,
    GravityCompensationStep,
    PushTaskFeaturesStep,
    base_torques,
    task_features,
)
from policies.rollout import evaluate
from policies.train import default_settings, probe, train
from policies.trainers import lerobot_trainer
from tests.conftest import CONFIGS, ROOT

CONFIG = CONFIGS / "arm_push.yaml"
# Correlated DART noise (white is ρ = 0, the same generator draws): the AR(1) path is the one checked.
SPEC = DemoSpec("arm_push", episodes=2, steps=100, sigma=PLANTS["arm_push"].sigma, seed=5, correlation=0.9)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Two 100-step DART episodes of the push expert (shared by the tests of this module)."""
    return collect_demos(SPEC, tmp_path_factory.mktemp("push") / "demos", progress=False)


def test_push_demos_are_a_lerobot_dataset_of_dart_expert_labels(demos):
    again = LeRobotDataset("local/arm_push_expert", root=demos.root)  # reloaded from disk
    assert again.meta.total_episodes == 2 and again.meta.total_frames == 200
    feats = again.meta.features
    expert = PushExpert(CONFIG, **PLANTS["arm_push"].expert_options)
    d = expert.design
    for key in ("observation.state", "observation.environment_state"):
        assert tuple(feats[key]["shape"]) == (OBS_SIZE,)
        assert feats[key]["names"] == list(OBS_NAMES) and feats[key]["units"] == list(OBS_UNITS)
    assert feats["action"]["names"] == list(d.input_names) and tuple(feats["action"]["shape"]) == (7,)
    assert again.meta.tasks.index[0] == PLANTS["arm_push"].task
    assert np.asarray(again.meta.stats["observation.state"]["mean"]).shape == (OBS_SIZE,)

    frames = load_frames(again)
    table = again.hf_dataset.with_format("numpy")[:]
    executed = np.stack(table["executed_action"]).reshape(200, 7)
    # Labels are the expert's clean torque at the recorded observation (float32-stored: to a tolerance).
    labels = np.array([expert.act(x) for x in frames["state"]])
    np.testing.assert_allclose(frames["action"], labels, rtol=1e-4, atol=1e-3)
    # The executed torque is the label plus σ z, z the AR(1) noise of the spec's seeded generator.
    assert SPEC.correlation > 0
    rng, rho = np.random.default_rng(SPEC.seed), SPEC.correlation
    z = []
    for _ in range(SPEC.episodes):
        zt = np.zeros(7)
        for _ in range(SPEC.steps):
            zt = rho * zt + np.sqrt(1 - rho**2) * rng.standard_normal(7)
            z.append(zt)
    sigma = np.asarray(SPEC.sigma)
    np.testing.assert_allclose((executed - frames["action"]) / sigma, np.array(z), atol=0.02)

    # A real closed-loop push episode: its seeded reset, and the executed torques replay its observations.
    env = make_env("arm_push")
    obs, _ = env.reset(seed=SPEC.seed)
    np.testing.assert_allclose(frames["state"][0], obs, atol=1e-6)
    for t in range(99):
        obs, *_ = env.step(executed[t].astype(np.float64))
        np.testing.assert_allclose(frames["state"][t + 1], obs, rtol=1e-4, atol=1e-4, err_msg=str(t))
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["act", "diffusion"])
def test_push_policy_trains_saves_reloads_and_acts(kind, demos, tmp_path):
    recorded = (demos.root / "meta" / "info.json").stat().st_mtime_ns
    out = train(
        "arm_push",
        kind,
        tmp_path / kind,
        dataset=demos.root,
        steps=5,
        episodes=SPEC.episodes,
        episode_steps=SPEC.steps,
        sigma=SPEC.sigma,
        noise_correlation=SPEC.correlation,
        seed=SPEC.seed,
        dagger_episodes=1,  # the default DAgger rounds, shrunk
        dagger_steps=3,
        progress=False,
    )
    assert (demos.root / "meta" / "info.json").stat().st_mtime_ns == recorded  # the same demos: reused
    rounds = default_settings("arm_push", kind).dagger_rounds
    assert sorted(p.name for p in out.glob("dagger-*")) == [f"dagger-{r}" for r in range(1, rounds + 1)]
    names = {p.name for p in out.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= names
    info = json.loads((out / "training.json").read_text())
    rollout_frames = sum(
        LeRobotDataset("x", root=out / f"dagger-{r}").meta.total_frames for r in range(1, rounds + 1)
    )
    assert info["frames"] == 200 + rollout_frames and len(info["probe"]["states"][0]) == OBS_SIZE

    policy = load_policy(out)
    states = np.array(info["probe"]["states"])
    np.testing.assert_array_equal(probe(policy, states), np.array(info["probe"]["actions"]))
    # The reloaded preprocessor normalizes with the dataset's statistics.
    norm = next(s for s in policy.preprocessor.steps if type(s).__name__ == "NormalizerProcessorStep")
    mean = norm.stats["observation.state"]["mean"]
    np.testing.assert_allclose(np.asarray(mean), demos.meta.stats["observation.state"]["mean"], rtol=1e-5)
    # The push recipe's steps are restored: task features in (their statistics), τ − g(q) out.
    assert type(policy.preprocessor.steps[0]) is PushTaskFeaturesStep
    assert type(policy.postprocessor.steps[-1]) is GravityCompensationStep
    frames = load_frames(demos)
    features = task_features(torch.as_tensor(frames["state"])).numpy()
    env_mean = np.asarray(norm.stats["observation.environment_state"]["mean"])
    np.testing.assert_allclose(env_mean, features.mean(0), rtol=1e-4, atol=1e-6)
    arm = ArmModel()
    damping = default_settings("arm_push", kind).joint_damping
    assert policy.postprocessor.steps[-1].damping == damping
    residual = frames["action"] - base_torques(arm, frames["state"], damping)
    action_mean = np.asarray(norm.stats["action"]["mean"])
    np.testing.assert_allclose(action_mean, residual.mean(0), rtol=1e-4, atol=1e-4)

    env = make_env("arm_push")
    obs, _ = env.reset(seed=0)
    policy.reset(seed=0)
    for _ in range(5):
        u = policy.act(obs)
        assert u.shape == (7,) and u.dtype == np.float64 and np.all(np.isfinite(u))
        obs, *_ = env.step(u)
    env.close()

    # A checkpoint of another feature set (here: one feature fewer) is refused with a clear error.
    config = json.loads((out / "config.json").read_text())
    config["input_features"]["observation.environment_state"]["shape"] = [len(TASK_FEATURE_NAMES) - 1]
    (out / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="task features of shape .* retrain"):
        load_policy(out)


@pytest.mark.slow
def test_dagger_round_aggregates_relabelled_rollouts_and_reloads(demos, tmp_path):
    out = train(
        "arm_push",
        "act",
        tmp_path / "dagger",
        dataset=demos.root,
        steps=5,
        episodes=SPEC.episodes,
        episode_steps=SPEC.steps,
        sigma=SPEC.sigma,
        noise_correlation=SPEC.correlation,
        seed=SPEC.seed,
        dagger_rounds=1,
        dagger_episodes=1,
        dagger_steps=3,
        rollout_weight=2.0,  # the weighted draws (uniform draws are behaviour cloning's)
        progress=False,
    )
    info = json.loads((out / "training.json").read_text())
    assert info["settings"]["rollout_weight"] == 2.0 and info["defaults"] is False
    rollouts = LeRobotDataset("local/arm_push_expert", root=out / "dagger-1")
    assert (
        rollouts.meta.total_episodes == 1
        and json.loads((out / "dagger-1" / "demos.json").read_text())["actor"] == "act"
    )
    assert info["frames"] == 200 + rollouts.meta.total_frames
    with (out / "loss.csv").open() as fh:
        assert [int(row.split(",")[0]) for row in fh.readlines()[1:]] == list(range(1, 9))
    states = np.array(info["probe"]["states"])
    np.testing.assert_array_equal(probe(load_policy(out), states), np.array(info["probe"]["actions"]))


@pytest.mark.slow
def test_cli_trains_offline_with_an_empty_hub_cache(tmp_path):
    """``safety-train`` with no network: HF_HUB_OFFLINE=1 and an empty HF_HOME, so any download fails."""
    out = tmp_path / "act"
    args = "--sim arm_push --policy act --steps 3 --episodes 1 --episode-steps 40".split()
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_HOME": str(tmp_path / "hf"),
        "SAFETY_ARTIFACTS": str(tmp_path),
    }
    code = f"from policies.train import main; raise SystemExit(main({[*args, '--out', str(out)]!r}))"
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "saved" in run.stdout
    p = load_policy(out)
    assert p.act(np.zeros(OBS_SIZE)).shape == (7,)


def test_evaluate_reports_the_push_success_flag():
    expert = make_policy("push_expert", CONFIG)
    done = evaluate("arm_push", expert, episodes=1, seed=7)
    assert done["steps"] == PLANTS["arm_push"].max_episode_steps
    assert done["successes"] == 1 and done["criterion"] == "the env's info['success'] at the last step"
    assert done["unsafe_steps"] == [0] and done["cube_distance"][0] <= 0.02
    # Without torques the arm falls onto the table: the env ends the episode, and the flag says failure.
    limp = evaluate("arm_push", _Limp(), episodes=1, seed=7)
    assert limp["successes"] == 0 and limp["unsafe_steps"][0] > 0 and limp["cube_distance"][0] > 0.1


class _Limp:
    name = "limp"

    def reset(self, seed=None):
        pass

    def act(self, observation):
        return np.zeros(7)


def test_diffusion_labels_beyond_the_samplers_reach_are_clipped_to_it(demos):
    """Diffusion's sampler clips its actions to ±sample_clip std of the demos': a DAgger label far beyond
    (here 10 kN·m) is trained as the reachable bound, so it cannot swamp the loss of the other frames."""
    s = default_settings("arm_push", "diffusion")
    frames = load_frames(demos)
    torch.manual_seed(0)
    trainer = lerobot_trainer("diffusion", demos, frames, s)
    idx = torch.arange(16)
    torch.manual_seed(1)
    near = float(trainer.loss(idx).detach())
    trainer.set_frames({**frames, "action": frames["action"] + 1e4})
    torch.manual_seed(1)
    far = float(trainer.loss(idx).detach())
    assert near < far < (s.sample_clip + 3.0) ** 2  # unclipped: ~(1e4 / std)² ≥ 1e6


def test_trainbench_times_both_convolutions_on_the_same_batches(demos, capsys):
    """``python -m sim.trainbench``: the recipe's optimizer steps with PyTorch's Conv1d and with the matrix
    product, from the same weights on the same mini-batches (the losses differ by rounding only)."""
    from sim import trainbench

    cpu, loss = trainbench.step_times("arm_push", "diffusion", demos, steps=5, rounds=1)
    assert set(cpu) == set(loss) == {"conv1d", "matmul"} and all(t[0] > 0.0 for t in cpu.values())
    assert loss["conv1d"] == pytest.approx(loss["matmul"], rel=1e-3)
    assert trainbench.main(["--demos", str(demos.root), "--steps", "2", "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert "conv1d " in out and "matmul " in out and "Conv1d / matmul" in out
