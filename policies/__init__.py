"""Policies that drive the plants through the safety filter, all behind one protocol
(:class:`~policies.base.Policy`: ``reset(seed)``, ``act(state) -> command``, ``name``):

- ``lqr``: the saturated LQR expert of the filter design (:mod:`policies.base`);
- ``push_expert``: the scripted tabletop-push expert, on the task's observation (:mod:`policies.push_expert`);
- ``act`` / ``diffusion``: small LeRobot policies (:mod:`policies.lerobot`, trained by :mod:`policies.train`);
- ``mlp``: a plain torch behaviour-cloning baseline (:mod:`policies.mlp`);
- ``noisy``, ``biased``, ``delayed``, ``frozen``, ``sign_flip``, ``bang_bang``, ``adversarial``, ``nan``:
  scripted stress policies (:mod:`policies.stress`).

``import policies`` is cheap: torch and lerobot are imported only when a learned policy is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from .base import LQRPolicy, Policy
from .checkpoint import load_policy
from .experts import EXPERTS, make_expert
from .stress import STRESS_POLICIES

if TYPE_CHECKING:
    from filter import Design

__all__ = ["LEARNED", "POLICY_NAMES", "LQRPolicy", "Policy", "load_policy", "make_policy"]

#: Learned policy kinds (need a checkpoint from ``safety-train``).
LEARNED = ("act", "diffusion", "mlp")
#: Every name :func:`make_policy` accepts.
POLICY_NAMES = ("lqr", "push_expert", *LEARNED, *STRESS_POLICIES)


def make_policy(name: str, config_path: str | Path | Design, **kw: Any) -> Policy:
    """Build a policy by benchmark name for the plant of ``config_path`` (or of its design, already
    loaded).

    - ``lqr``: no options (``seed`` is accepted and unused, as for learned policies: they take their
      seed at ``reset(seed=...)``).
    - ``push_expert``: the options of :class:`~policies.push_expert.PushExpert` (``seed`` is accepted
      and unused: the expert is deterministic).
    - stress names: ``seed`` and the class's options (e.g. ``sigma=0.3`` for ``noisy``).
    - learned names: ``path=DIR`` loads that checkpoint; otherwise ``artifacts/policies/<plant>-<name>``
      is used and, with ``train_if_missing=True``, trained first with the defaults.
    """
    if name in EXPERTS:
        return make_expert(name, config_path, **kw)
    if name in STRESS_POLICIES:
        return STRESS_POLICIES[name](config_path, **kw)
    if name in LEARNED:
        from .base import load_design
        from .train import checkpoint_dir, ensure_trained, is_trained

        kw.pop("seed", None)
        path = kw.pop("path", None)
        train_if_missing = kw.pop("train_if_missing", False)
        if kw:
            raise TypeError(f"unexpected options for {name}: {sorted(kw)}")
        if path is None:
            plant = load_design(config_path).plant
            path = checkpoint_dir(plant, name)
            if train_if_missing and not is_trained(path):
                path = ensure_trained(plant, name)
        return load_policy(path, name=name)
    raise ValueError(f"unknown policy {name!r}; choose from {POLICY_NAMES}")
