"""Expert demonstrations as a local LeRobotDataset, collected DART-style in the PyBullet sims.

The expert is the plant's demonstrator (``Plant.expert`` with ``Plant.expert_options``: the saturated LQR
law of the filter design, or the scripted push expert on the push task's observation). At every control
period the env
executes the expert's command plus Gaussian noise (std ``sigma`` per input, input units), clipped to
the input limits, while the frame records the *clean* expert command as the label (DART: Laskey et al.
2017), so the learned policy sees, and is taught, recoveries from the states its own errors lead to.

Frames: ``observation.state`` and ``observation.environment_state`` (the same vector, ACT and Diffusion
need both: the plant state, or the task observation of ``Plant.observation``, e.g. the push task's 27
entries of :mod:`policies.push_expert`), ``action`` (the expert label), ``executed_action`` (what was
applied) and ``task``. Feature ``names`` and ``units`` come from the filter config; the plants are
:data:`policies.plants.PLANTS` (re-exported here). Environments are reached only
through Gymnasium (``gymnasium.make("sim:…")``), never by importing ``sim``.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import json
import logging
import shutil
import warnings
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from .base import Policy
from .experts import make_expert
from .plants import PLANTS, Plant

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

__all__ = [
    "PLANTS",
    "DemoSpec",
    "Plant",
    "collect_demos",
    "expert_version",
    "load_frames",
    "make_env",
    "observation_layout",
    "repo_id",
]

log = logging.getLogger(__name__)

EXECUTED = "executed_action"
SPEC_NAME = "demos.json"


@dataclass(frozen=True)
class DemoSpec:
    """What a demo dataset holds (stored beside it as ``demos.json`` so a matching one is reused)."""

    sim: str
    episodes: int
    steps: int  # control periods per episode (fewer if the env terminates)
    sigma: float | tuple[float, ...]  # DART noise std (scalar or per input), input units
    seed: int
    # Noise autocorrelation per control period, ρ in [0, 1): AR(1) noise n_t = ρ n_{t-1} + √(1-ρ²) σ ξ_t
    # of stationary std σ (0: white, as in DART). White noise at 240 Hz averages out within a few periods;
    # correlated noise drifts the state the way a learner's biased torques do.
    correlation: float = 0.0


def make_env(sim: str, **kwargs: Any) -> gym.Env:
    """The plant's Gymnasium env (``sim`` is imported by Gymnasium from the id prefix)."""
    return gym.make(PLANTS[sim].env_id, **kwargs)


def observation_layout(sim: str, design) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Names and units of what the plant's env observes: the filter state, or the task observation
    (``OBS_NAMES``/``OBS_UNITS`` of the module ``Plant.observation``)."""
    module = PLANTS[sim].observation
    if module is None:
        return tuple(design.state_names), tuple(design.state_units)
    layout = importlib.import_module(module)
    return tuple(layout.OBS_NAMES), tuple(layout.OBS_UNITS)


def _features(sim: str, design) -> dict[str, dict]:
    names, units = observation_layout(sim, design)
    state = {"dtype": "float32", "shape": (len(names),), "names": list(names), "units": list(units)}
    action = {
        "dtype": "float32",
        "shape": (design.m,),
        "names": list(design.input_names),
        "units": list(design.input_units),
    }
    return {
        "observation.state": state,
        "observation.environment_state": dict(state),
        "action": action,
        EXECUTED: dict(action),
    }


def repo_id(sim: str) -> str:
    """The LeRobot repo id of ``sim``'s demonstrations (a local label: nothing is pushed or pulled)."""
    return f"local/{sim}_expert"


@functools.cache
def expert_version(sim: str) -> int | None:
    """The version of the law of ``sim``'s demonstrator (its ``version`` attribute, ``None`` if it has
    none): the demos record it, so demos and checkpoints of an older law are not reused."""
    plant = PLANTS[sim]
    return getattr(make_expert(plant.expert, plant.config, **plant.expert_options), "version", None)


def collect_demos(
    spec: DemoSpec,
    root: str | Path,
    env: gym.Env | None = None,
    progress: bool = True,
    actor: Policy | None = None,
) -> LeRobotDataset:
    """Record ``spec.episodes`` DART expert episodes into a LeRobotDataset at ``root``.

    Episode ``e`` starts from ``env.reset(seed=spec.seed + e)`` (the env draws the small initial
    deviation); noise comes from ``numpy.random.default_rng(spec.seed)``. An existing dataset at ``root``
    with the same ``demos.json`` (the spec, the demonstrator, its options and, if it has one, its
    ``version``) is reused; any other content at ``root`` is replaced.

    With an ``actor`` (DAgger: ``TrainSettings.dagger_rounds`` in :mod:`policies.train`) the env executes
    the actor's command plus the same DART noise, and the frames still record the expert's command at
    each visited observation as the label; such a dataset is always recorded afresh (the actor's
    weights are not in the spec).
    """
    from datasets.utils.logging import disable_progress_bar, enable_progress_bar
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    name = repo_id(spec.sim)
    spec_file = root / SPEC_NAME
    plant = PLANTS[spec.sim]
    record = {**asdict(spec), "expert": plant.expert, "expert_options": plant.expert_options}
    if (version := expert_version(spec.sim)) is not None:
        record["expert_version"] = version
    if actor is not None:
        record["actor"] = actor.name
    elif spec_file.is_file() and json.loads(spec_file.read_text()) == json.loads(json.dumps(record)):
        log.info("reusing demos in %s", root)
        return LeRobotDataset(name, root=root)
    if root.exists():
        shutil.rmtree(root)
    expert = make_expert(plant.expert, plant.config, **plant.expert_options)
    d = expert.design
    own_env = env is None
    env = make_env(spec.sim, **plant.demo_env) if own_env else env
    ds = LeRobotDataset.create(
        repo_id=name, fps=round(1.0 / d.dt), features=_features(spec.sim, d), root=root, use_videos=False
    )
    disable_progress_bar()  # the datasets library draws a bar per saved episode
    try:
        with warnings.catch_warnings():
            # datasets stores a (1,)-shaped feature as a scalar through float(array): deprecated in numpy
            warnings.filterwarnings("ignore", "Conversion of an array with ndim > 0", DeprecationWarning)
            with _without_image_embedding(ds):
                _record(ds, env, expert, spec, progress, actor)
            ds.finalize()
    finally:
        enable_progress_bar()
        if own_env:
            env.close()
    spec_file.write_text(json.dumps(record, indent=2))
    log.info("recorded %d episodes, %d frames in %s", ds.meta.total_episodes, ds.meta.total_frames, root)
    return LeRobotDataset(name, root=root)  # reloaded from disk: the writer's frames are not readable


@contextlib.contextmanager
def _without_image_embedding(ds: LeRobotDataset) -> Iterator[None]:
    """While recording ``ds``, skip LeRobot's per-frame image embedding if it has no image features.

    LeRobot 0.4.4's ``save_episode`` maps ``embed_table_storage`` over every frame (``batched=False``),
    images or not: ~1 ms per frame, half the recording of a push demo (3.7 → 1.8 s CPU per 2400-frame
    episode, the saved frames unchanged). With no image or video feature there is nothing to embed, so
    ``embed_images`` is the identity here; the library's own function is restored on exit.
    """
    import lerobot.datasets.lerobot_dataset as lds

    if any(f["dtype"] in ("image", "video") for f in ds.meta.features.values()):
        yield
        return
    embed = lds.embed_images
    lds.embed_images = lambda dataset: dataset
    try:
        yield
    finally:
        lds.embed_images = embed


def _record(
    ds: LeRobotDataset, env: gym.Env, expert: Policy, spec: DemoSpec, progress: bool, actor: Policy | None
) -> None:
    d, task = expert.design, PLANTS[spec.sim].task
    sigma = np.broadcast_to(np.asarray(spec.sigma, dtype=np.float64), (d.m,))
    rho = float(spec.correlation)
    if not 0.0 <= rho < 1.0:
        raise ValueError(f"noise correlation must be in [0, 1), got {rho}")
    rng = np.random.default_rng(spec.seed)
    desc = f"demos {spec.sim}" if actor is None else f"rollouts {spec.sim} {actor.name}"
    for e in tqdm(range(spec.episodes), desc=desc, unit="ep", disable=not progress):
        x, _ = env.reset(seed=spec.seed + e)
        expert.reset(seed=spec.seed + e)
        if actor is not None:
            actor.reset(seed=spec.seed + e)
        z = np.zeros(d.m)  # the noise in units of sigma
        for _ in range(spec.steps):
            x = np.asarray(x, dtype=np.float64)
            label = expert.act(x)
            z = rho * z + np.sqrt(1.0 - rho**2) * rng.standard_normal(label.shape)
            command = label if actor is None else np.asarray(actor.act(x), dtype=np.float64)
            u = np.clip(command + sigma * z, d.u_min, d.u_max)
            ds.add_frame(
                {
                    "observation.state": x.astype(np.float32),
                    "observation.environment_state": x.astype(np.float32),
                    "action": label.astype(np.float32),
                    EXECUTED: u.astype(np.float32),
                    "task": task,
                }
            )
            x, _, terminated, truncated, _ = env.step(u)
            if terminated or truncated:
                break
        ds.save_episode()


def load_frames(ds: LeRobotDataset) -> dict[str, np.ndarray]:
    """All frames as arrays: ``state`` (N, n), ``action`` (N, m), ``episode`` (N,), float64/int64."""
    table = ds.hf_dataset.with_format("numpy")[:]
    n = len(table["episode_index"])

    def column(key: str) -> np.ndarray:  # a (1,) feature comes back as a scalar per frame
        return np.asarray(np.stack(table[key]), dtype=np.float64).reshape(n, *ds.meta.features[key]["shape"])

    return {
        "state": column("observation.state"),
        "action": column("action"),
        "episode": np.asarray(table["episode_index"], dtype=np.int64).reshape(-1),
    }
