"""A plain torch MLP behaviour-cloning baseline: ``state -> action``, one step, no chunking.

Inputs and targets are standardized inside the module with stored mean/std buffers, so the model
consumes and produces absolute physical units. Saved as ``mlp_config.json`` + ``mlp.safetensors``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

__all__ = ["MLP", "MLPConfig", "MLPPolicy"]

CONFIG_NAME = "mlp_config.json"
WEIGHTS_NAME = "mlp.safetensors"


@dataclass
class MLPConfig:
    """Architecture: ``state_dim -> hidden... -> action_dim`` with ReLU."""

    state_dim: int
    action_dim: int
    hidden: tuple[int, ...] = (128, 128)
    type: str = field(default="mlp", init=False)


class MLP(nn.Module):
    """Standardized MLP regressor from state to action (both in physical units)."""

    def __init__(self, config: MLPConfig) -> None:
        super().__init__()
        self.config = config
        dims = [config.state_dim, *config.hidden]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(dims[-1], config.action_dim))
        self.net = nn.Sequential(*layers)
        for name, dim in (("state", config.state_dim), ("action", config.action_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))

    def set_stats(self, states: np.ndarray, actions: np.ndarray, eps: float = 1e-6) -> None:
        """Standardization from training data (rows are samples)."""
        for name, data in (("state", states), ("action", actions)):
            t = torch.as_tensor(np.asarray(data), dtype=torch.float32)
            getattr(self, f"{name}_mean").copy_(t.mean(0))
            getattr(self, f"{name}_std").copy_(t.std(0).clamp_min(eps))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """Action (…, action_dim) for state (…, state_dim), physical units."""
        z = self.net((state - self.state_mean) / self.state_std)
        return z * self.action_std + self.action_mean

    def loss(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Mean squared error in standardized action units."""
        z = self.net((state - self.state_mean) / self.state_std)
        return torch.mean((z - (action - self.action_mean) / self.action_std) ** 2)

    def save_pretrained(self, directory: str | Path) -> None:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        (d / CONFIG_NAME).write_text(json.dumps(asdict(self.config), indent=2))
        save_file({k: v.contiguous() for k, v in self.state_dict().items()}, str(d / WEIGHTS_NAME))

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> MLP:
        d = Path(directory)
        raw = json.loads((d / CONFIG_NAME).read_text())
        raw.pop("type", None)
        model = cls(MLPConfig(**{**raw, "hidden": tuple(raw["hidden"])}))
        model.load_state_dict(load_file(str(d / WEIGHTS_NAME)))
        return model.eval()


class MLPPolicy:
    """The MLP behind the :class:`~policies.base.Policy` protocol (deterministic; ``seed`` is unused)."""

    def __init__(self, model: MLP, name: str = "mlp") -> None:
        self.model = model.eval()
        self.name = name

    @classmethod
    def from_pretrained(cls, directory: str | Path, name: str = "mlp") -> MLPPolicy:
        return cls(MLP.from_pretrained(directory), name=name)

    def reset(self, seed: int | None = None) -> None:
        """Stateless: nothing to reset."""

    def act(self, state: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            x = torch.as_tensor(np.asarray(state, dtype=np.float32))
            return self.model(x).double().numpy()
