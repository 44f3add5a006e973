"""The decoder's fused oneDNN layers give the plain ``nn`` layers' values and gradients bit for
bit (they are a speed change only), and fall back to them where they do not apply."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from gavatar_cl.avatar import fused
from gavatar_cl.avatar.model import PointMLP

needs_onednn = pytest.mark.skipif(not fused.fusable(torch.zeros(1)),
                                  reason="this torch has no oneDNN")


def _plain_mlp(mlp: PointMLP, x: torch.Tensor) -> torch.Tensor:
    h = x
    for i, layer in enumerate(mlp.layers):
        if i == mlp.skip:
            h = torch.cat([h, x], -1)
        h = torch.relu(layer(h))
    return mlp.head(h)


def _grads(mod: nn.Module, x: torch.Tensor, out: torch.Tensor, g: torch.Tensor):
    ps = [x, *mod.parameters()]
    return torch.autograd.grad(out, ps, g)


@needs_onednn
@pytest.mark.parametrize("n,d_in,width,depth,skip", [
    (10253, 34, 128, 6, 4),  # the demo's decoder
    (777, 18, 32, 4, 2), (300, 5, 16, 3, -1)])
def test_point_mlp_matches_plain_layers_bitwise(n, d_in, width, depth, skip):
    torch.manual_seed(0)
    mlp = PointMLP(d_in, width, depth, skip, 7)
    x = torch.randn(n, d_in, requires_grad=True)
    g = torch.randn(n, 7)
    ref = _plain_mlp(mlp, x)
    out = mlp(x)
    assert "PointMLP" in type(out.grad_fn.next_functions[0][0]).__name__
    assert torch.equal(out, ref)
    for a, b in zip(_grads(mlp, x, out, g), _grads(mlp, x, ref, g), strict=True):
        assert torch.equal(a, b)


@needs_onednn
@pytest.mark.parametrize("c,r,k", [(32, 128, 5), (8, 24, 3)])
def test_conv_relu_matches_plain_layers_bitwise(c, r, k):
    torch.manual_seed(1)
    conv = nn.Conv2d(c, c, k, padding=k // 2)
    x = torch.randn(1, c, r, r).contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    g = torch.randn(1, c, r, r).contiguous(memory_format=torch.channels_last)
    ref = torch.relu(conv(x))
    out = fused.conv_relu(x, conv)
    assert "_Conv" in type(out.grad_fn).__name__
    assert torch.equal(out, ref)
    assert out.is_contiguous(memory_format=torch.channels_last)
    for a, b in zip(_grads(conv, x, out, g), _grads(conv, x, ref, g), strict=True):
        assert torch.equal(a, b)


def test_float64_takes_the_plain_path_and_passes_gradcheck():
    torch.manual_seed(2)
    mlp = PointMLP(4, 8, 3, 1, 2).double()
    x = torch.randn(6, 4, dtype=torch.float64, requires_grad=True)
    assert not fused.fusable(x)
    assert torch.autograd.gradcheck(lambda t: mlp(t), (x,))
    conv = nn.Conv2d(2, 2, 3, padding=1).double()
    y = torch.randn(1, 2, 5, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: fused.conv_relu(t, conv), (y,))


@needs_onednn
def test_no_input_gradient_when_none_is_needed():
    mlp = PointMLP(6, 16, 3, 1, 3)
    x = torch.randn(50, 6)  # a fixed input: only the parameters get gradients
    mlp(x).sum().backward()
    assert all(p.grad is not None for p in mlp.parameters())
