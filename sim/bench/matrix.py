"""What a benchmark run covers: the matrix (:class:`RunConfig`), its episodes (:class:`EpisodeSpec`), its
hash, and the seeded initial state every method of a ``(sim, seed)`` starts from.

Everything that changes a run's results is in :class:`RunConfig` or in the material :func:`config_hash`
hashes (filter config files, perturbation and PID parameters); the report's prose is filled from the
same values.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from filter.config import FileModel, load_config
from filter.design import Design
from policies import POLICY_NAMES, STRESS_POLICIES
from policies.base import resolve_config
from policies.plants import PLANTS
from sim.bench.pid import PIDGains
from sim.perturbations import DEFAULTS, PERTURBATIONS

__all__ = [
    "PERTURBATION_PANEL",
    "EpisodeSpec",
    "RunConfig",
    "config_file",
    "config_hash",
    "initial_state",
    "valid",
]

PERTURBATION_PANEL = ("none", "push", "latency", "obs_noise", "mass_mismatch", "friction")
"""The perturbation entries of the default matrix (:func:`sim.perturbations.make_perturbations` names)."""

_STRESS = tuple(STRESS_POLICIES)


def _spreads() -> dict[str, tuple[float, ...]]:
    # half-widths of the uniform initial deviation per state, state units: cart-pole (m, m/s, rad,
    # rad/s); arm 0.01 rad per joint, at rest
    return {"cartpole": (0.05, 0.05, 0.1, 0.05), "arm": (0.01,) * 7 + (0.0,) * 7}


@dataclass(frozen=True)
class RunConfig:
    """What a run covers (everything that changes its results is here and in the hash).

    ``initial_spread`` are the half-widths of the uniform initial deviation per plant (state units);
    initial states outside ``V ≤ fill · c`` are scaled radially onto it (:func:`initial_state`).
    """

    sims: tuple[str, ...] = ("cartpole", "arm")
    policies: dict[str, tuple[str, ...]] = field(
        default_factory=lambda: {
            "cartpole": ("act", "mlp", "lqr", "pid", *_STRESS),
            "arm": ("mlp", "lqr", *_STRESS),
        }
    )
    filters: tuple[str, ...] = ("off", "on")
    perturbations: tuple[str, ...] = PERTURBATION_PANEL
    seeds: tuple[int, ...] = (0, 1)
    steps: dict[str, int] = field(default_factory=lambda: {"cartpole": 1200, "arm": 600})
    sidecar: tuple[tuple[str, str, str, int], ...] = (
        ("cartpole", "lqr", "none", 0),
        ("cartpole", "lqr", "none", 1),
        ("cartpole", "adversarial", "none", 0),
        ("cartpole", "adversarial", "none", 1),
        ("cartpole", "mlp", "push", 0),
        ("arm", "adversarial", "none", 0),
    )
    """(sim, policy, perturbation, seed) run a third time through the sidecar."""
    full: bool = False
    initial_spread: dict[str, tuple[float, ...]] = field(default_factory=_spreads)
    fill: float = 0.5

    @classmethod
    def full_matrix(cls) -> RunConfig:
        """``--full``: ACT on both plants, 10 seeds, 10 s cart-pole and 5 s arm episodes."""
        return cls(
            policies={
                "cartpole": ("act", "mlp", "lqr", "pid", *_STRESS),
                "arm": ("act", "mlp", "lqr", *_STRESS),
            },
            seeds=tuple(range(10)),
            steps={"cartpole": 2400, "arm": 1200},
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
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunConfig:
        extra = {}
        if "initial_spread" in d:  # records written before the spread was part of the config lack it
            extra = {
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
        out += [EpisodeSpec(s, p, "sidecar", q, k, self.steps[s]) for s, p, q, k in self.sidecar]
        return out


def valid(sim: str, policy: str) -> bool:
    """Whether ``policy`` runs on ``sim``: the PID baseline is a cart-pole controller."""
    return policy != "pid" or sim == "cartpole"


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode of the matrix; ``key`` identifies it in the record."""

    sim: str
    policy: str
    filter: str
    perturbation: str
    seed: int
    steps: int

    @property
    def key(self) -> str:
        return f"{self.sim}/{self.policy}/{self.filter}/{self.perturbation}/{self.seed}"

    @property
    def trace_name(self) -> str:
        return self.key.replace("/", "__") + ".parquet"


def config_file(sim: str) -> Path:
    """The absolute path of the plant's filter config."""
    return resolve_config(PLANTS[sim].config).resolve()


def _hashed_files(sim: str) -> dict[str, str]:
    """SHA-256 of the plant's config file and the model file it names, keyed by the registry's name of
    the config (and that name's folder for the model file): the same wherever the files are installed."""
    path = config_file(sim)
    name = Path(PLANTS[sim].config)
    out = {str(name): hashlib.sha256(path.read_bytes()).hexdigest()}
    model = load_config(path).model
    if isinstance(model, FileModel):
        file = (path.parent / model.path).resolve()
        out[str(name.parent / model.path)] = hashlib.sha256(file.read_bytes()).hexdigest()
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


def initial_state(sim: str, seed: int, design: Design, cfg: RunConfig | None = None) -> np.ndarray:
    """The initial state of every episode of ``(sim, seed)``: ``x* + δ``, ``δ`` uniform in the run's
    spread box (generator seeded by ``[seed, crc32(sim)]``), scaled radially onto ``V = fill · c`` if
    ``V(x* + δ)`` is larger, so that it lies well inside S."""
    cfg = cfg or RunConfig()
    rng = np.random.default_rng([seed, zlib.crc32(sim.encode())])
    spread = np.asarray(cfg.initial_spread[sim])
    delta = rng.uniform(-spread, spread)
    v, bound = float(delta @ design.P @ delta), cfg.fill * design.level.c
    if v > bound:
        delta *= math.sqrt(bound / v)
    return design.x_goal + delta
