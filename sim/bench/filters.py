"""The filter an episode runs: the plant's config with the episode's overrides applied to the raw YAML
before :class:`~filter.SafetyFilter` is built.

- a ``latency`` perturbation makes the filter delay-aware: ``model.delay_steps`` = the perturbation's
  delay (the design augments the model with the commands in flight, :mod:`filter.design`). The design
  needs ``barrier.robustness < min(γ, σ)``, and the delay shrinks σ (the arm with 2 steps: σ = 3.1e-4);
  if the design refuses the config's band it is lowered to :data:`DELAY_ROBUSTNESS`;
  a rigid-body arm's filter (``model: {kind: rigid_body}``) cannot be delay-aware (a torque in flight
  acts at a state not yet known); what it is told of the latency is that its external-torque observer
  (``model.observer``) does not hold: the observer takes the torque it issued as the one applied, so under
  a delay the commands in flight enter its estimate, and its compensation fed back on them (9 of 14
  filtered push-task episodes under latency violated a joint limit, 0 without it);
- the ``on_onestep`` filter setting is the one-step filter (``barrier.horizon: 0``), the comparison
  for the predictive filter;
- an episode's own ``overrides`` (the blend lab's ``fallback.threshold``) last.

A worker process builds each distinct filter (plant and overrides) once, :func:`episode_filter`, and
resets it (:meth:`filter.SafetyFilter.reset`) for each later episode: a reset filter decides bit for bit as
a new one (the sidecar comparison needs the in-process decisions exact; 667 matrix episodes, the cart-poles
with seeds 0-1, the arms with seed 0, run both ways agreed in every trace column), and building one cost
more than a short episode's steps: an episode's fixed cost fell from 0.22 to 0.013 s (cart-pole), 0.23 to
0.05 s (arm) and 0.32 to 0.06 s (push task), with the scripted policies also taking the plant's design
instead of loading its config again.

For the sidecar path the overridden YAML is written to the run folder (:func:`write_config`) and served.
"""

from __future__ import annotations

import copy
import functools
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from filter import SafetyFilter
from filter.config import FilterConfig
from sim.bench.matrix import EpisodeSpec, config_file
from sim.perturbations import DEFAULTS

__all__ = ["DELAY_ROBUSTNESS", "build_filter", "episode_filter", "overrides", "raw_config", "write_config"]

log = logging.getLogger(__name__)

DELAY_ROBUSTNESS = 1e-4
"""``barrier.robustness`` of a delay-aware filter whose config's band the design refuses (40× the
arm's rounding bound, below its σ = 3.1e-4 with a 2-step delay)."""


def overrides(spec: EpisodeSpec) -> dict[str, Any]:
    """The dotted config keys the episode changes (module docstring), in the order applied."""
    out: dict[str, Any] = {}
    if "latency" in spec.perturbation.split("+"):
        if _delay_aware(spec.sim):
            out["model.delay_steps"] = int(DEFAULTS[spec.sim]["latency"]["steps"])
        elif _observed(spec.sim):
            out["model.observer"] = None
    if spec.filter == "on_onestep":
        out["barrier.horizon"] = 0
    out.update(dict(spec.overrides))
    return out


@functools.cache
def _model(sim: str) -> dict[str, Any]:
    """The ``model`` block of the plant's config."""
    return yaml.safe_load(config_file(sim).read_text())["model"]


def _delay_aware(sim: str) -> bool:
    """Whether the plant's filter can be made delay-aware (not a ``rigid_body`` model)."""
    return _model(sim).get("kind") != "rigid_body"


def _observed(sim: str) -> bool:
    """Whether the plant's filter runs an external-torque observer (``model.observer``)."""
    return _model(sim).get("observer") is not None


def raw_config(sim: str, changes: Mapping[str, Any]) -> dict[str, Any]:
    """The plant's YAML config as a mapping with ``changes`` (dotted keys) applied and a model file's
    (or URDF's) path made absolute, so that the mapping validates (and serves) from anywhere."""
    path = config_file(sim)
    raw = yaml.safe_load(path.read_text())
    named = {"file": "path", "rigid_body": "urdf"}.get(raw["model"].get("kind"))
    if named is not None:
        raw["model"][named] = str((path.parent / raw["model"][named]).resolve())
    for key, value in changes.items():
        *parents, leaf = key.split(".")
        node = raw
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = value
    return raw


def _validated(raw: Mapping[str, Any], sim: str) -> FilterConfig:
    return FilterConfig.model_validate({**copy.deepcopy(dict(raw)), "source": str(config_file(sim))})


def build_filter(spec: EpisodeSpec) -> tuple[SafetyFilter, dict[str, Any]]:
    """The episode's filter and the raw config it was built from (the plant's config unchanged, as a
    mapping, when the episode overrides nothing)."""
    changes = overrides(spec)
    raw = raw_config(spec.sim, changes)
    try:
        return SafetyFilter(_validated(raw, spec.sim)), raw
    except ValueError:
        if "model.delay_steps" not in changes:
            raise
    band = raw.get("barrier", {}).get("robustness", DELAY_ROBUSTNESS)
    log.info("%s: barrier.robustness %g refused with a delay, using %g", spec.key, band, DELAY_ROBUSTNESS)
    raw = raw_config(spec.sim, {**changes, "barrier.robustness": min(band, DELAY_ROBUSTNESS)})
    return SafetyFilter(_validated(raw, spec.sim)), raw


_BUILT: dict[tuple[str, tuple[tuple[str, str], ...]], tuple[SafetyFilter, dict[str, Any]]] = {}
"""The filters built in this process, by plant and overrides (:func:`episode_filter`)."""


def episode_filter(spec: EpisodeSpec) -> tuple[SafetyFilter, dict[str, Any]]:
    """:func:`build_filter` once per process for each plant and set of overrides, reset for every later
    episode (module docstring); the raw config is the episode's own copy."""
    key = (spec.sim, tuple((k, repr(v)) for k, v in overrides(spec).items()))
    if key in _BUILT:
        _BUILT[key][0].reset()
    else:
        _BUILT[key] = build_filter(spec)
    safety_filter, raw = _BUILT[key]
    return safety_filter, copy.deepcopy(raw)


def write_config(raw: Mapping[str, Any], path: Path) -> Path:
    """Write a raw config (from :func:`build_filter`) as YAML to ``path`` (for the sidecar); returns it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(dict(raw), sort_keys=False))
    return path
