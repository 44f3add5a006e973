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


# --- bfloat16 math (network_precision) --------------------------------------------------

#: bfloat16's unit roundoff (8 significant bits, round to nearest): each product's inputs
#: are rounded by a relative error of at most U, so a product a*b by at most 2U + U^2; the
#: float32 sums of K terms add at most K * 2^-24 (relative to sum |a||b|).
U = 2.0 ** -8
needs_bf16 = pytest.mark.skipif(not fused.native_bf16(),
                                reason="bfloat16 math is measured only on CPUs with AMX-BF16")


def _bound(k: int) -> float:
    return 2 * U + U * U + k * 2.0 ** -24


def _mlp_bound(mlp: PointMLP, x: torch.Tensor) -> torch.Tensor:
    """A first-order bound on |bf16 MLP(x) - exact MLP(x)|, carried layer by layer in
    float64: a layer's error is its weights' magnitude times the error it is given
    (ReLU is 1-Lipschitz) plus its own products' rounding, _bound(K) * |W| |h|."""
    layers = [*mlp.layers, mlp.head]
    x = x.double()
    h, e = x, torch.zeros_like(x)
    for i, layer in enumerate(layers):
        if i == mlp.skip:
            h, e = torch.cat([h, x], -1), torch.cat([e, torch.zeros_like(x)], -1)
        w = layer.weight.double()
        y = h @ w.t() + layer.bias.double()
        e = e @ w.abs().t() + _bound(w.shape[1]) * ((h.abs() + e) @ w.abs().t())
        h = torch.relu(y) if i < len(layers) - 1 else y
    return e


@needs_bf16
def test_bf16_products_within_their_rounding_bound():
    torch.manual_seed(3)
    x, w, b = torch.randn(2000, 162), torch.randn(128, 162), torch.randn(128)
    g = torch.randn(2000, 128)
    exact = x.double() @ w.double().t() + b.double()
    mag = x.double().abs() @ w.double().abs().t()
    with fused.onednn_math(True):
        lin = torch.ops.mkldnn._linear_pointwise(x, w, b, "none", [], "")
        gw = g.t().mm(x)
    assert ((lin.double() - exact).abs() <= _bound(162) * mag + 1e-6).all()
    gw_exact = g.double().t() @ x.double()
    assert ((gw.double() - gw_exact).abs() <=
            _bound(2000) * (g.double().abs().t() @ x.double().abs())).all()
    # bf16 really ran: float32 products would be ~2^-24-close, these are not
    assert (lin.double() - exact).abs().max() > 1e3 * 2.0 ** -24 * mag.max()


@needs_bf16
def test_bf16_point_mlp_within_the_propagated_bound_and_scoped():
    torch.manual_seed(4)
    mlp = PointMLP(34, 128, 6, 4, 7)
    x = torch.randn(3000, 34, requires_grad=True)
    before = torch.backends.mkldnn.matmul.fp32_precision, torch.backends.mkldnn.conv.fp32_precision
    out = mlp(x, bf16=True)
    ref = _plain_mlp(mlp.double(), x.detach().double())
    mlp.float()
    bound = _mlp_bound(mlp, x.detach())
    err = (out.detach().double() - ref).abs()
    assert (err <= bound).all()
    assert err.max() > 0  # not the float32 path
    out.square().sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    # the mode is only held inside the layers: a float32 product after them is IEEE
    assert (torch.backends.mkldnn.matmul.fp32_precision,
            torch.backends.mkldnn.conv.fp32_precision) == before
    a, c = torch.randn(64, 300), torch.randn(300, 64)
    assert (a.mm(c).double() - a.double() @ c.double()).abs().max() < \
        300 * 2.0 ** -24 * (a.double().abs() @ c.double().abs()).max()


@needs_bf16
def test_bf16_gradients_within_their_rounding_bound():
    """The backward's products run in bf16 too. With every input, weight and output
    gradient positive there is no cancellation and no ReLU mask can flip (a flip moves a
    ReLU network's gradient by far more than rounding, in any precision), so each value
    carries at most (1 + b)^m - 1 relative error after a chain of m products, b =
    _bound(K) for the longest sum K: checked element by element against float64."""
    torch.manual_seed(5)
    mlp = PointMLP(34, 64, 4, 2, 7)
    conv = nn.Conv2d(16, 16, 3, padding=1)
    with torch.no_grad():
        for p in (*mlp.parameters(), *conv.parameters()):
            p.uniform_(0.01, 0.1)
    x = torch.rand(2000, 34).add_(0.1).requires_grad_(True)
    y = torch.rand(1, 16, 40, 40).add_(0.1).contiguous(memory_format=torch.channels_last)
    y.requires_grad_(True)
    g, gy = torch.rand(2000, 7).add_(0.1), torch.rand(1, 16, 40, 40).add_(0.1)
    cases = ((mlp, lambda t, b: mlp(t, bf16=b), x, g, 2 * 5 + 1),
             (conv, lambda t, b: fused.conv_relu(t, conv, b), y, gy, 2),
             (conv, lambda t, b: fused.conv2d(t, conv, b), y, gy, 2))
    ran_bf16 = False
    for module, fwd, inp, gout, m in cases:
        g16 = _grads(module, inp, fwd(inp, True), gout)
        module.double()
        i64 = inp.detach().double().requires_grad_(True)
        g64 = _grads(module, i64, fwd(i64, False), gout.double())
        module.float()
        rel = (1 + _bound(2000)) ** m - 1
        for a, b in zip(g16, g64, strict=True):
            err = (a.double() - b).abs() / b.abs()
            assert (err <= rel).all(), float(err.max())
            ran_bf16 |= bool(err.max() > 1e3 * 2.0 ** -24)
    assert ran_bf16
    assert torch.equal(fused.conv2d(y, conv), conv(y))  # without bf16: the plain layer


def test_precision_names(monkeypatch):
    assert fused.resolve_precision("float32") == "float32"
    with pytest.raises(ValueError, match="network_precision"):
        fused.resolve_precision("fp16")
    monkeypatch.setattr(fused, "native_bf16", lambda: False)
    assert fused.resolve_precision("auto") == "float32"
    monkeypatch.setattr(fused, "native_bf16", lambda: True)
    assert fused.resolve_precision("auto") == "bfloat16"
    monkeypatch.setattr(fused, "_BF16_MATH", False)
    with pytest.raises(ValueError, match="bf16 math mode"):
        fused.resolve_precision("bfloat16")
