"""1-D convolutions as one matrix product, for training on the CPU.

The push Diffusion's U-Net convolves sequences of two frames (``(batch, 64, 2)`` tensors). PyTorch's CPU
convolution (oneDNN) spends most of such a call on its set-up, not on arithmetic. Unfolding the padded
input into its windows and multiplying by the kernel is the same operation, one matrix product. On the
push Diffusion's optimizer step (batch 256, one thread): 50.0 → 41.0 ms, 1.22×, back to back in one process
on the same weights, mini-batches and noise, the last loss equal to 6 digits (``python -m sim.trainbench
--steps 100 --rounds 3``); about 57 → 50 ms between two ``make bench`` runs, the other core busy (training
CPU minus the rollouts' wall time, per step). The sums are formed in another order, so a model trained
this way is another draw of the recipe, not the same checkpoint.
Inference gains nothing measurable (the traced network, one observation: 15.0 s against 15.0 s for three
push episodes), so :func:`matmul_convolutions` stands in during optimization only: a saved checkpoint
holds LeRobot's own modules.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F

__all__ = ["MatmulConv1d", "matmul_convolutions"]


class MatmulConv1d(torch.nn.Conv1d):
    """A :class:`torch.nn.Conv1d` whose forward is an unfold and a matrix product (module docstring);
    grouped, dilated and non-zero-padded convolutions run PyTorch's own."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        plain = self.groups == 1 and self.dilation == (1,) and self.padding_mode == "zeros"
        if not plain or isinstance(self.padding, str):  # "same" / "valid"
            return super().forward(x)
        (k,), (stride,), (pad,) = self.kernel_size, self.stride, self.padding
        windows = F.pad(x, (pad, pad)).unfold(2, k, stride)  # (batch, in, length, k)
        windows = windows.transpose(1, 2).reshape(x.shape[0], windows.shape[2], -1)  # (batch, length, in·k)
        return F.linear(windows, self.weight.reshape(self.out_channels, -1), self.bias).transpose(1, 2)


@contextlib.contextmanager
def matmul_convolutions(model: torch.nn.Module) -> Iterator[int]:
    """Run every :class:`torch.nn.Conv1d` of ``model`` as a :class:`MatmulConv1d` inside the block (the
    same parameters and state dict); yields how many were replaced."""
    convs = [m for m in model.modules() if type(m) is torch.nn.Conv1d]
    for m in convs:
        m.__class__ = MatmulConv1d
    try:
        yield len(convs)
    finally:
        for m in convs:
            m.__class__ = torch.nn.Conv1d
