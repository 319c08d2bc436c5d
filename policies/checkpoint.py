"""Loading a trained checkpoint behind the :class:`~policies.base.Policy` protocol (re-exported by
:mod:`policies`; its own module so that :mod:`policies.train` can load what it trained without importing
the package it belongs to)."""

from __future__ import annotations

from pathlib import Path

from .base import Policy

__all__ = ["load_policy"]


def load_policy(directory: str | Path, name: str | None = None) -> Policy:
    """A trained checkpoint behind the protocol: an MLP (``mlp_config.json``) or a LeRobot policy
    (``config.json``) with its processors."""
    d = Path(directory)
    if (d / "mlp_config.json").is_file():
        from .mlp import MLPPolicy

        return MLPPolicy.from_pretrained(d, name=name or "mlp")
    if (d / "config.json").is_file():
        from .lerobot import LeRobotPolicy

        return LeRobotPolicy.from_pretrained(d, name=name)
    raise FileNotFoundError(f"no trained policy in {d}; train one with `safety-train --out {d} ...`")
