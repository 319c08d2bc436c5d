"""DART expert demos in the real PyBullet envs, stored as a real local LeRobotDataset."""

from __future__ import annotations

import json

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from policies.base import LQRPolicy
from policies.demos import PLANTS, DemoSpec, collect_demos, load_frames, make_env
from policies.push_expert import PushExpert


@pytest.mark.slow
@pytest.mark.parametrize("sim", ["cartpole", "arm"])
def test_demos_are_seeded_dart_expert_episodes(sim, tmp_path):
    spec = DemoSpec(sim=sim, episodes=2, steps=60, sigma=PLANTS[sim].sigma, seed=3)
    ds = collect_demos(spec, tmp_path / "a", progress=False)
    assert isinstance(ds, LeRobotDataset)
    assert ds.meta.total_episodes == 2 and ds.meta.total_frames == 120
    expert = LQRPolicy(PLANTS[sim].config)
    d = expert.design

    # Reloaded from disk like any LeRobot dataset, with names and units from the filter config.
    again = LeRobotDataset(f"local/{sim}_expert", root=tmp_path / "a")
    feats = again.meta.features
    assert feats["observation.state"]["names"] == list(d.state_names)
    assert feats["observation.state"]["units"] == list(d.state_units)
    assert feats["action"]["names"] == list(d.input_names)
    assert feats["action"]["units"] == list(d.input_units)
    assert {"observation.environment_state", "executed_action"} <= set(feats)
    assert again.meta.tasks.index[0] == PLANTS[sim].task
    assert "observation.state" in again.meta.stats

    frames = load_frames(again)
    table = again.hf_dataset.with_format("numpy")[:]
    env_state = np.stack(table["observation.environment_state"]).reshape(120, d.n)
    executed = np.stack(table["executed_action"]).reshape(120, d.m)
    np.testing.assert_array_equal(env_state, frames["state"].astype(np.float32))
    # Labels are the clean expert command; the executed command is noisy and inside the limits.
    labels = np.array([expert.act(x) for x in frames["state"]])
    np.testing.assert_allclose(frames["action"], labels, rtol=1e-5, atol=1e-4 * np.abs(d.u_max).max())
    noise = (executed - frames["action"]).std(axis=0)
    assert np.all(noise > 0.6 * np.asarray(spec.sigma)) and np.all(noise < 1.4 * np.asarray(spec.sigma))
    assert np.all(executed >= d.u_min - 1e-3) and np.all(executed <= d.u_max + 1e-3)

    # The frames are a real closed-loop trajectory: replaying the executed commands reproduces it.
    env = make_env(sim, **PLANTS[sim].demo_env)
    x, _ = env.reset(seed=spec.seed + 0)
    np.testing.assert_allclose(frames["state"][0], x, atol=1e-6)
    for t in range(59):
        x, *_ = env.step(executed[t].astype(np.float64))
        assert np.all(np.abs(frames["state"][t + 1] - x) <= 1e-3 * (1 + np.abs(x))), t
    env.close()

    # Seeded: the same spec gives the same data; the spec file lets a matching dataset be reused.
    again_frames = load_frames(collect_demos(spec, tmp_path / "b", progress=False))
    np.testing.assert_array_equal(again_frames["state"], frames["state"])
    assert json.loads((tmp_path / "a" / "demos.json").read_text())["seed"] == 3
    mtime = (tmp_path / "a" / "meta" / "info.json").stat().st_mtime_ns
    collect_demos(spec, tmp_path / "a", progress=False)
    assert (tmp_path / "a" / "meta" / "info.json").stat().st_mtime_ns == mtime


def test_demos_of_an_older_expert_law_are_recorded_afresh(tmp_path):
    spec = DemoSpec(sim="arm_push", episodes=1, steps=3, sigma=PLANTS["arm_push"].sigma, seed=0)
    collect_demos(spec, tmp_path, progress=False)
    spec_file, info = tmp_path / "demos.json", tmp_path / "meta" / "info.json"
    record = json.loads(spec_file.read_text())
    assert record["expert_version"] == PushExpert.version
    mtime = info.stat().st_mtime_ns
    collect_demos(spec, tmp_path, progress=False)  # the same law: reused
    assert info.stat().st_mtime_ns == mtime
    spec_file.write_text(json.dumps({**record, "expert_version": PushExpert.version - 1}))
    collect_demos(spec, tmp_path, progress=False)  # an older law's demos: recorded again
    assert info.stat().st_mtime_ns != mtime
    assert json.loads(spec_file.read_text())["expert_version"] == PushExpert.version


def test_recording_skips_lerobots_image_embedding_only_without_images(tmp_path, monkeypatch):
    import contextlib
    from types import SimpleNamespace

    import lerobot.datasets.lerobot_dataset as lds

    import policies.demos as demos

    embed = lds.embed_images
    spec = DemoSpec(sim="arm_push", episodes=2, steps=40, sigma=PLANTS["arm_push"].sigma, seed=5)
    fast = collect_demos(spec, tmp_path / "fast", progress=False)
    assert lds.embed_images is embed  # restored
    with monkeypatch.context() as m:  # LeRobot's own path: every frame through embed_images
        m.setattr(demos, "_without_image_embedding", lambda ds: contextlib.nullcontext())
        calls = []
        m.setattr(lds, "embed_images", lambda ds: calls.append(len(ds)) or embed(ds))
        slow = collect_demos(spec, tmp_path / "slow", progress=False)
    assert calls == [40, 40]
    a, b = (d.hf_dataset.with_format("numpy")[:] for d in (fast, slow))
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(np.stack(a[key]), np.stack(b[key]), err_msg=key)
    assert fast.meta.total_frames == slow.meta.total_frames == 80

    # A dataset with an image feature keeps the library's embedding.
    with_images = SimpleNamespace(meta=SimpleNamespace(features={"observation.image": {"dtype": "image"}}))
    with demos._without_image_embedding(with_images):
        assert lds.embed_images is embed
    with demos._without_image_embedding(fast):
        assert lds.embed_images is not embed
    assert lds.embed_images is embed
