"""The scripted experts (no checkpoint): the saturated LQR law and the tabletop push expert, by name.

:func:`policies.make_policy` builds them through :func:`make_expert`, and the demonstrations
(:mod:`policies.demos`) take their demonstrator (``Plant.expert``) from here: a module of its own, so that
neither needs the package ``policies`` itself (whose ``make_policy`` also reaches the training).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from .base import LQRPolicy, Policy

if TYPE_CHECKING:
    from filter import Design

__all__ = ["EXPERTS", "make_expert"]

EXPERTS = ("lqr", "push_expert")
"""The expert names :func:`make_expert` accepts."""


def make_expert(name: str, config_path: str | Path | Design, **kw: Any) -> Policy:
    """The expert ``name`` for the plant of ``config_path`` (or of its design); ``seed`` is accepted and
    unused (both are deterministic), other options go to the class (:class:`~policies.base.LQRPolicy`,
    :class:`~policies.push_expert.PushExpert`)."""
    kw.pop("seed", None)
    if name == "lqr":
        return LQRPolicy(config_path, **kw)
    if name == "push_expert":
        from .push_expert import PushExpert

        return PushExpert(config_path, **kw)
    raise ValueError(f"unknown expert {name!r}; choose from {EXPERTS}")
