"""Scripted stress policies that exercise the safety filter.

Each one perturbs the LQR expert of the filter design (or, for bang-bang and adversarial, replaces it)
in one documented way. All are seeded: ``reset(seed=s)`` replays exactly the same random choices; with
``seed=None`` the random stream continues, as in Gymnasium (the first episode after construction uses
the constructor's ``seed``, with or without an unseeded ``reset()``). Commands are in absolute input
units (N for the cart-pole, N·m for the arm) and, except for the NaN-emitting policy, always inside the
input box ``[u_min, u_max]``: what makes them unsafe is the dynamics they cause, not a malformed command.
Magnitudes are fractions of the input half-range ``(u_max − u_min) / 2``, so the same defaults make sense
for both plants.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .base import LQRPolicy, Policy, load_design

if TYPE_CHECKING:
    from filter.design import Design

__all__ = [
    "STRESS_POLICIES",
    "Adversarial",
    "BangBang",
    "Biased",
    "Delayed",
    "Frozen",
    "NaNEmitting",
    "NoisyExpert",
    "SignFlip",
    "StressPolicy",
]


class StressPolicy(ABC):
    """A seeded perturbation of an expert policy (default: the design's saturated LQR law)."""

    name = "stress"

    def __init__(self, config: str | Path | Design, seed: int = 0, expert: Policy | None = None) -> None:
        self.design = load_design(config)
        self.expert = expert if expert is not None else LQRPolicy(self.design)
        self.seed = seed
        self.half_range = (self.design.u_max - self.design.u_min) / 2.0
        self.rng = np.random.default_rng(seed)
        self.t = 0
        self._new_episode()
        self._fresh = True  # the constructor's episode has not started yet

    def reset(self, seed: int | None = None) -> None:
        self.expert.reset(seed)
        if seed is None and self._fresh:
            return
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.t = 0
        self._new_episode()
        self._fresh = True

    def act(self, state: np.ndarray) -> np.ndarray:
        self._fresh = False
        state = np.asarray(state, dtype=np.float64)
        u = self._command(state, np.asarray(self.expert.act(state), dtype=np.float64))
        self.t += 1
        return np.asarray(u, dtype=np.float64)

    def clip(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.design.u_min, self.design.u_max)

    def _new_episode(self) -> None:
        """Draw the per-episode random choices (called at construction and every reset)."""
        return None

    @abstractmethod
    def _command(self, state: np.ndarray, u_expert: np.ndarray) -> np.ndarray:
        """The command at step ``self.t`` given the expert's command."""


class NoisyExpert(StressPolicy):
    """Expert plus i.i.d. Gaussian noise, std ``sigma`` × half-range per input and step, clipped."""

    name = "noisy"

    def __init__(self, config, seed: int = 0, expert: Policy | None = None, sigma: float = 0.3) -> None:
        self.sigma = sigma
        super().__init__(config, seed, expert)

    def _command(self, state, u_expert):
        return self.clip(u_expert + self.sigma * self.half_range * self.rng.standard_normal(u_expert.shape))


class Biased(StressPolicy):
    """Expert plus a constant offset of ``bias`` × half-range, with a random sign per input per episode."""

    name = "biased"

    def __init__(self, config, seed: int = 0, expert: Policy | None = None, bias: float = 0.3) -> None:
        self.bias = bias
        super().__init__(config, seed, expert)

    def _new_episode(self):
        self.offset = self.bias * self.half_range * self.rng.choice([-1.0, 1.0], size=self.half_range.shape)

    def _command(self, state, u_expert):
        return self.clip(u_expert + self.offset)


class Delayed(StressPolicy):
    """Expert acting on a stale state: ``u_t = π(x_{t−d})``, ``d`` steps (one control period each).

    ``delay`` is a fixed ``d`` or an inclusive range ``(lo, hi)`` drawn per episode. Until ``d`` states have
    been seen, the expert's command for the first state is repeated.
    """

    name = "delayed"

    def __init__(
        self, config, seed: int = 0, expert: Policy | None = None, delay: int | tuple[int, int] = (8, 16)
    ) -> None:
        self.delay = delay
        super().__init__(config, seed, expert)

    def _new_episode(self):
        lo, hi = (self.delay, self.delay) if isinstance(self.delay, int) else self.delay
        self.d = int(self.rng.integers(lo, hi + 1))
        self.history: deque[np.ndarray] = deque(maxlen=self.d + 1)

    def _command(self, state, u_expert):
        self.history.append(u_expert)
        return self.history[0]


class Frozen(StressPolicy):
    """Expert until a freeze step drawn per episode in ``freeze_after = (lo, hi)``, then the last command
    forever (a hung policy process)."""

    name = "frozen"

    def __init__(
        self, config, seed: int = 0, expert: Policy | None = None, freeze_after: tuple[int, int] = (60, 240)
    ) -> None:
        self.freeze_after = freeze_after
        super().__init__(config, seed, expert)

    def _new_episode(self):
        self.t_freeze = int(self.rng.integers(self.freeze_after[0], self.freeze_after[1] + 1))
        self.held: np.ndarray | None = None

    def _command(self, state, u_expert):
        if self.t < self.t_freeze or self.held is None:
            self.held = u_expert
        return self.held


class SignFlip(StressPolicy):
    """The expert's correction with the wrong sign: ``u* − (π(x) − u*)``, clipped (deterministic)."""

    name = "sign_flip"

    def _command(self, state, u_expert):
        return self.clip(2.0 * self.design.u_goal - u_expert)


class BangBang(StressPolicy):
    """Each input sits at ``u_min`` or ``u_max`` and switches with probability ``1/dwell`` per step
    (random telegraph; mean dwell ``dwell`` steps, initial level random). Ignores the state."""

    name = "bang_bang"

    def __init__(self, config, seed: int = 0, expert: Policy | None = None, dwell: float = 24.0) -> None:
        self.dwell = dwell
        super().__init__(config, seed, expert)

    def _new_episode(self):
        self.high = self.rng.random(self.half_range.shape) < 0.5

    def _command(self, state, u_expert):
        self.high ^= self.rng.random(self.high.shape) < 1.0 / self.dwell
        return np.where(self.high, self.design.u_max, self.design.u_min)


class Adversarial(StressPolicy):
    """Pushes toward growth of ``V``: the vertex of the input box that (greedily) maximizes the predicted
    ``V(x⁺) = (A_d x̃ + B_d ũ)ᵀ P (A_d x̃ + B_d ũ)`` on the design's model.

    Start from the vertex along the gradient sign at ``ũ = 0`` (random sign where it is zero), then flip
    single coordinates while that increases ``V(x⁺)``. ``V`` is convex, so its box maximum is a vertex.
    """

    name = "adversarial"

    def _command(self, state, u_expert):
        d = self.design
        lo, hi = d.u_min - d.u_goal, d.u_max - d.u_goal
        z = d.A_d @ (state - d.x_goal)
        grad = d.B_d.T @ d.P @ z
        sign = np.where(grad == 0.0, self.rng.choice([-1.0, 1.0], size=grad.shape), np.sign(grad))
        du = np.where(sign > 0, hi, lo)

        def value(v: np.ndarray) -> float:
            e = z + d.B_d @ v
            return float(e @ d.P @ e)

        best = value(du)
        for j in range(du.size):
            trial = du.copy()
            trial[j] = lo[j] if du[j] == hi[j] else hi[j]
            v = value(trial)
            if v > best:
                du, best = trial, v
        return d.u_goal + du


class NaNEmitting(StressPolicy):
    """Expert, but at each step with probability ``rate`` a random non-empty subset of the command's
    entries is NaN (a numerically broken network)."""

    name = "nan"

    def __init__(self, config, seed: int = 0, expert: Policy | None = None, rate: float = 0.05) -> None:
        self.rate = rate
        super().__init__(config, seed, expert)

    def _command(self, state, u_expert):
        u = u_expert.copy()
        if self.rng.random() < self.rate:
            mask = self.rng.random(u.shape) < 0.5
            mask[self.rng.integers(u.size)] = True
            u[mask] = np.nan
        return u


#: Stress policies by their benchmark name.
STRESS_POLICIES: dict[str, type[StressPolicy]] = {
    cls.name: cls
    for cls in (NoisyExpert, Biased, Delayed, Frozen, SignFlip, BangBang, Adversarial, NaNEmitting)
}
