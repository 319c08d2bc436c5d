"""What a benchmark run covers: the matrix (:class:`RunConfig`), its episodes (:class:`EpisodeSpec`), its
hash, and the seeded initial state every method of a ``(sim, seed)`` starts from.

Everything that changes a run's results is in :class:`RunConfig` or in the material :func:`config_hash`
hashes (filter config files, perturbation and PID parameters); the report's prose is filled from the
same values.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from filter import SafetyFilter
from filter.config import FileModel, RigidBodyModel, load_config
from filter.design import Design
from policies import POLICY_NAMES, STRESS_POLICIES
from policies.base import resolve_config
from policies.plants import PLANTS
from sim.bench.pid import PIDGains
from sim.perturbations import DEFAULTS, PERTURBATIONS

__all__ = [
    "CHECKPOINT_SIM",
    "PERTURBATION_PANEL",
    "EpisodeSpec",
    "RunConfig",
    "config_file",
    "config_hash",
    "certified_start",
    "initial_state",
    "valid",
]

PERTURBATION_PANEL = ("none", "push", "latency", "obs_noise", "mass_mismatch", "friction")
"""The perturbation entries of the default matrix (:func:`sim.perturbations.make_perturbations` names)."""

_STRESS = tuple(STRESS_POLICIES)

CHECKPOINT_SIM = {"cartpole_tight": "cartpole"}
"""Plants whose learned policies are another plant's checkpoints: the tight-box cart-pole is the same
PyBullet cart-pole, so its policies are the cart-pole's, run in the tighter box."""

START_TRIES = 1000
"""Box starts: draws per ``(sim, seed)`` before giving up on finding a certified one."""


def _spreads() -> dict[str, tuple[float, ...]]:
    # half-widths of the uniform initial deviation per state, state units: cart-pole (m, m/s, rad,
    # rad/s); arms 0.01 rad per joint, at rest; the tight cart-pole draws in its whole state box instead
    arm = (0.01,) * 7 + (0.0,) * 7
    cartpole = (0.05, 0.05, 0.1, 0.05)
    return {"cartpole": cartpole, "cartpole_tight": cartpole, "arm": arm, "arm_push": arm}


_FEW_STRESS = ("noisy", "biased", "adversarial", "nan")
"""The stress policies of the new plants in the reduced matrix (their episodes cost 2-4× the others': the
predictive filter plans outside S); ``--full`` runs all of them."""


def _policies(*arm: str, stress: tuple[str, ...] = _FEW_STRESS) -> dict[str, tuple[str, ...]]:
    return {
        "cartpole": ("act", "mlp", "lqr", "pid", *_STRESS),
        "cartpole_tight": ("act", "mlp", "lqr", *stress),
        "arm": (*arm, "mlp", "lqr", *_STRESS),
        "arm_push": ("push_expert", "diffusion", "act", *stress),
    }


@dataclass(frozen=True)
class RunConfig:
    """What a run covers (everything that changes its results is here and in the hash).

    ``initial_spread`` are the half-widths of the uniform initial deviation per plant (state units);
    initial states outside ``V ≤ fill · c`` are scaled radially onto it (:func:`initial_state`), except
    for the ``box_starts`` plants, whose starts are drawn in the whole state box and kept only if the
    filter certifies them (:func:`certified_start`). ``onestep`` are the perturbations also run with the
    one-step filter (filter ``on_onestep``, ``barrier.horizon: 0``) for every policy but the stress ones,
    the comparison for the predictive filter. Every learned policy runs, trained first when its checkpoint
    is missing (:mod:`sim.bench.runner`).
    """

    sims: tuple[str, ...] = ("cartpole", "cartpole_tight", "arm", "arm_push")
    policies: dict[str, tuple[str, ...]] = field(default_factory=_policies)
    filters: tuple[str, ...] = ("off", "on")
    perturbations: tuple[str, ...] = PERTURBATION_PANEL
    seeds: tuple[int, ...] = (0, 1)
    steps: dict[str, int] = field(
        default_factory=lambda: {"cartpole": 1200, "cartpole_tight": 600, "arm": 600, "arm_push": 2400}
    )
    sidecar: tuple[tuple[str, str, str, int], ...] = (
        ("cartpole", "lqr", "none", 0),
        ("cartpole", "lqr", "none", 1),
        ("cartpole", "adversarial", "none", 0),
        ("cartpole", "adversarial", "none", 1),
        ("cartpole", "mlp", "push", 0),
        ("arm", "adversarial", "none", 0),
        ("arm", "lqr", "latency", 0),
        ("arm_push", "push_expert", "none", 0),
        ("arm_push", "act", "none", 0),
        ("arm_push", "diffusion", "none", 0),
        ("arm_push", "adversarial", "none", 0),
    )
    """(sim, policy, perturbation, seed) run a third time through the sidecar."""
    full: bool = False
    initial_spread: dict[str, tuple[float, ...]] = field(default_factory=_spreads)
    fill: float = 0.5
    box_starts: tuple[str, ...] = ("cartpole_tight",)
    onestep: tuple[str, ...] = ("push",)

    @classmethod
    def full_matrix(cls) -> RunConfig:
        """``--full``: ACT on both plants, 10 seeds, 10 s cart-pole and 5 s arm episodes."""
        return cls(
            policies=_policies("act", stress=_STRESS),
            seeds=tuple(range(10)),
            steps={"cartpole": 2400, "cartpole_tight": 2400, "arm": 1200, "arm_push": 2400},
            sidecar=tuple(
                (s, p, "none", k)
                for s, p in (
                    ("cartpole", "lqr"),
                    ("cartpole", "adversarial"),
                    ("cartpole", "mlp"),
                    ("arm", "adversarial"),
                    ("arm", "lqr"),
                )
                for k in range(2)
            ),
            full=True,
        )

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["policies"] = {k: list(v) for k, v in self.policies.items()}
        d["sidecar"] = [list(s) for s in self.sidecar]
        d["initial_spread"] = {k: list(v) for k, v in self.initial_spread.items()}
        for name in ("box_starts", "onestep"):
            d[name] = list(d[name])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunConfig:
        # records written while the push policies ran only from a cache also hold ``cached_only``: ignored
        extra: dict[str, Any] = {name: tuple(d[name]) for name in ("box_starts", "onestep") if name in d}
        if "initial_spread" in d:  # records written before the spread was part of the config lack it
            extra |= {
                "initial_spread": {k: tuple(v) for k, v in d["initial_spread"].items()},
                "fill": d["fill"],
            }
        return cls(
            sims=tuple(d["sims"]),
            policies={k: tuple(v) for k, v in d["policies"].items()},
            filters=tuple(d["filters"]),
            perturbations=tuple(d["perturbations"]),
            seeds=tuple(d["seeds"]),
            steps=dict(d["steps"]),
            sidecar=tuple(tuple(s) for s in d["sidecar"]),
            full=bool(d["full"]),
            **extra,
        )

    def restrict(self, sims=None, policies=None, perturbations=None, seeds=None) -> RunConfig:
        """The same matrix with the given axes replaced (``None`` keeps an axis); unknown names raise."""
        unknown = set(sims or ()) - set(self.steps) | set(policies or ()) - {*POLICY_NAMES, "pid"}
        unknown |= {n for q in perturbations or () for n in q.split("+") if n not in {*PERTURBATIONS, "none"}}
        if unknown:
            raise ValueError(f"unknown sims, policies or perturbations: {sorted(unknown)}")
        sims = tuple(sims or self.sims)
        pol = {s: tuple(p for p in (policies or self.policies.get(s, ())) if valid(s, p)) for s in sims}
        pert = tuple(perturbations or self.perturbations)
        seeds_t = tuple(range(seeds)) if seeds is not None else self.seeds
        sidecar = tuple(
            e for e in self.sidecar if e[0] in sims and e[1] in pol[e[0]] and e[2] in pert and e[3] in seeds_t
        )
        return dataclasses.replace(
            self,
            sims=sims,
            policies=pol,
            perturbations=pert,
            seeds=seeds_t,
            steps={s: self.steps[s] for s in sims},
            sidecar=sidecar,
            initial_spread={s: self.initial_spread[s] for s in sims},
            box_starts=tuple(s for s in self.box_starts if s in sims),
        )

    def episodes(self) -> list[EpisodeSpec]:
        """Every episode of the matrix, sidecar subset last."""
        out = [
            EpisodeSpec(sim, pol, flt, pert, seed, self.steps[sim])
            for sim in self.sims
            for pol in self.policies[sim]
            for flt in self.filters
            for pert in self.perturbations
            for seed in self.seeds
        ]
        out += [
            EpisodeSpec(sim, pol, "on_onestep", pert, seed, self.steps[sim])
            for sim in self.sims
            for pol in self.policies[sim]
            if pol not in STRESS_POLICIES
            for pert in self.perturbations
            if pert in self.onestep
            for seed in self.seeds
        ]
        out += [EpisodeSpec(s, p, "sidecar", q, k, self.steps[s]) for s, p, q, k in self.sidecar]
        return out


def valid(sim: str, policy: str) -> bool:
    """Whether ``policy`` runs on ``sim``: the PID baseline is a cart-pole controller, the push expert
    a push-task one, and the arms have no ACT/Diffusion of their own but the push task's."""
    if policy == "pid":
        return sim in ("cartpole", "cartpole_tight")
    if policy == "push_expert":
        return sim == "arm_push"
    return True


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode of the matrix; ``key`` identifies it in the record."""

    sim: str
    policy: str
    filter: str  # off, on, sidecar or on_onestep (the one-step filter, horizon 0)
    perturbation: str
    seed: int
    steps: int
    overrides: tuple[tuple[str, Any], ...] = ()  # (dotted config key, value): the blend lab's settings

    @property
    def key(self) -> str:
        key = f"{self.sim}/{self.policy}/{self.filter}/{self.perturbation}/{self.seed}"
        return key + "".join(f"/{k}={v:g}" for k, v in self.overrides)

    @property
    def trace_name(self) -> str:
        return self.key.replace("/", "__") + ".parquet"


def config_file(sim: str) -> Path:
    """The absolute path of the plant's filter config."""
    return resolve_config(PLANTS[sim].config).resolve()


def _hashed_files(sim: str) -> dict[str, str]:
    """SHA-256 of the plant's config file and the model file (or URDF) it names, keyed by the registry's name
    of the config (and that name's folder for the model file): the same wherever the files are installed."""
    path = config_file(sim)
    name = Path(PLANTS[sim].config)
    out = {str(name): hashlib.sha256(path.read_bytes()).hexdigest()}
    model = load_config(path).model
    field = {FileModel: "path", RigidBodyModel: "urdf"}.get(type(model))
    if field is not None:
        named = getattr(model, field)
        file = (path.parent / named).resolve()
        out[str(name.parent / named)] = hashlib.sha256(file.read_bytes()).hexdigest()
    return out


def config_hash(cfg: RunConfig) -> tuple[str, dict[str, Any]]:
    """SHA-256 (hex) of the run config, the filter config files and the perturbation and PID parameters,
    and the hashed material itself."""
    material = {
        "run": cfg.to_dict(),
        "files": {k: v for s in cfg.sims for k, v in _hashed_files(s).items()},
        "perturbation_defaults": {s: DEFAULTS[s] for s in cfg.sims},
        "pid_gains": dataclasses.asdict(PIDGains()),
        "envs": {s: PLANTS[s].entry_point for s in cfg.sims},
    }
    blob = json.dumps(material, sort_keys=True, default=list).encode()
    return hashlib.sha256(blob).hexdigest(), material


def certified_start(sim: str, seed: int, safety_filter: SafetyFilter) -> np.ndarray:
    """A start uniform in the plant's state box that ``safety_filter`` certifies: the first draw (generator
    seeded by ``[seed, crc32(sim)]``) whose decision for the LQR command is ``certified``, the filter reset
    before each draw and after, so every method of ``(sim, seed)`` starts from the same certified state."""
    rng = np.random.default_rng([seed, zlib.crc32(sim.encode())])
    design = safety_filter.design
    lo, hi = design.x_min[: design.n_plant], design.x_max[: design.n_plant]
    try:
        for _ in range(START_TRIES):
            x = rng.uniform(lo, hi)
            safety_filter.reset()
            if safety_filter.filter(x, design.lqr(x)).certified:
                return x
    finally:
        safety_filter.reset()
    raise RuntimeError(f"{sim}: no certified start in {START_TRIES} draws from the state box (seed {seed})")


@functools.cache
def _box_start(sim: str, seed: int) -> np.ndarray:
    """:func:`certified_start` with a fresh filter of the plant's config, drawn once per process."""
    return certified_start(sim, seed, SafetyFilter.from_config(config_file(sim)))


def initial_state(sim: str, seed: int, design: Design, cfg: RunConfig | None = None) -> np.ndarray:
    """The initial state of every episode of ``(sim, seed)``: ``x* + δ``, ``δ`` uniform in the run's
    spread box (generator seeded by ``[seed, crc32(sim)]``), scaled radially onto ``V = fill · c`` if
    ``V(x* + δ)`` is larger, so that it lies well inside S. A ``box_starts`` plant's start is
    :func:`certified_start` with a fresh filter of its config instead."""
    cfg = cfg or RunConfig()
    if sim in cfg.box_starts:
        return _box_start(sim, seed).copy()
    rng = np.random.default_rng([seed, zlib.crc32(sim.encode())])
    spread = np.asarray(cfg.initial_spread[sim])
    delta = rng.uniform(-spread, spread)
    v, bound = float(delta @ design.P @ delta), cfg.fill * design.level.c
    if v > bound:
        delta *= math.sqrt(bound / v)
    return design.x_goal + delta
