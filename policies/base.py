"""The common policy interface and the LQR expert.

Every policy in this package (scripted stress policies, the torch MLP, LeRobot ACT/Diffusion) maps the
plant state to a command, both in the absolute physical units of the filter config (cart-pole: state
``[x, ẋ, θ, θ̇]`` in m, m/s, rad, rad/s and force in N; arm: ``[q, q̇]`` in rad, rad/s and torques in N·m).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from filter.design import Design

__all__ = ["Policy", "LQRPolicy", "load_design", "resolve_config"]

#: Repository root: relative config paths that do not exist from the working directory are looked up here.
ROOT = Path(__file__).resolve().parents[1]


@runtime_checkable
class Policy(Protocol):
    """A state-feedback policy: ``act(state) -> command`` in absolute physical units (float64)."""

    name: str

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode; ``seed`` fixes every random choice the policy makes in it."""

    def act(self, state: np.ndarray) -> np.ndarray:
        """Command for ``state`` (shape ``(n,)``), shape ``(m,)``, float64. May be non-finite (stress)."""


def resolve_config(path: str | Path) -> Path:
    """``path`` as given if it exists, else relative to the repository root (``configs/…``)."""
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    q = ROOT / p
    return q if q.exists() else p


def load_design(config: str | Path | Design) -> Design:
    """The filter design of a config file (or the design itself); no filter is built."""
    from filter import Design

    if isinstance(config, str | Path):
        return Design.load(resolve_config(config))
    return config


class LQRPolicy:
    """The saturated LQR law of the filter design, ``clip(u* − K (x − x*), u_min, u_max)``: the expert."""

    def __init__(self, config: str | Path | Design, name: str = "lqr") -> None:
        self.design = load_design(config)
        self.name = name

    def reset(self, seed: int | None = None) -> None:
        """Stateless: nothing to reset."""

    def act(self, state: np.ndarray) -> np.ndarray:
        return np.asarray(self.design.lqr(state), dtype=np.float64)
