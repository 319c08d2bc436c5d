"""The matrix-product convolution computes PyTorch's Conv1d, and stands in only inside its block."""

from __future__ import annotations

import pytest
import torch

from policies.convolution import MatmulConv1d, matmul_convolutions


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kernel_size": 3, "padding": 1},  # the U-Net's blocks
        {"kernel_size": 3, "stride": 2, "padding": 1},  # its down-sampling
        {"kernel_size": 1},  # its residual and final convolutions
        {"kernel_size": 5, "padding": 2, "bias": False},
        {"kernel_size": 3, "padding": "same"},  # PyTorch's own path
        {"kernel_size": 3, "dilation": 2, "padding": 2},
        {"kernel_size": 3, "groups": 2, "padding": 1},
    ],
)
def test_the_matrix_product_is_the_convolution(kwargs):
    torch.manual_seed(0)
    conv = torch.nn.Conv1d(4, 6, **kwargs)
    x = torch.randn(5, 4, 7, requires_grad=True)
    y = conv(x)
    grads = torch.autograd.grad(y.square().sum(), (x, conv.weight))
    conv.__class__ = MatmulConv1d
    y_mm = conv(x)
    grads_mm = torch.autograd.grad(y_mm.square().sum(), (x, conv.weight))
    assert y_mm.shape == y.shape
    torch.testing.assert_close(y_mm, y, rtol=1e-5, atol=1e-6)
    for g_mm, g in zip(grads_mm, grads, strict=True):
        torch.testing.assert_close(g_mm, g, rtol=1e-5, atol=1e-5)


def test_it_stands_in_only_inside_the_block():
    conv, mish = torch.nn.Conv1d, torch.nn.Mish
    model = torch.nn.Sequential(conv(2, 3, 3, padding=1), mish(), conv(3, 1, 1))
    state = {k: v.clone() for k, v in model.state_dict().items()}
    with matmul_convolutions(model) as replaced:
        assert replaced == 2
        assert all(type(m) is MatmulConv1d for m in (model[0], model[2]))
    assert all(type(m) is torch.nn.Conv1d for m in (model[0], model[2]))
    with pytest.raises(RuntimeError), matmul_convolutions(model):
        raise RuntimeError("an optimizer step failed")
    assert type(model[0]) is torch.nn.Conv1d  # restored on an error too
    assert model.state_dict().keys() == state.keys()
    assert all(torch.equal(model.state_dict()[k], v) for k, v in state.items())
