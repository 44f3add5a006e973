"""The fused SSIM loss kernel (kernels/ssim.cl) against its torch twin
(gavatar_cl.reference.ssim): value and gradients to 1e-5, bitwise repeatable, borders
(zero padding) included, bad input refused."""

from __future__ import annotations

import pytest
import torch

from gavatar_cl.backend import stages
from gavatar_cl.cl.device import get_runtime
from gavatar_cl.ops.ssim import ssim as cl_ssim
from gavatar_cl.reference.ssim import ssim as ref_ssim


def _images(b=2, c=3, h=29, w=41, seed=0):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(b, c, h, w, generator=g)
    # a noisy copy (high SSIM, as in training) with a flat patch at a border
    x = (a + 0.1 * torch.randn(b, c, h, w, generator=g)).clamp(0, 1)
    x[:, :, :4, -6:] = 0.5
    return a, x


def _run(fn, a, x, grad_b, dtype=torch.float32):
    a = a.detach().to(dtype).clone().requires_grad_()
    x = x.detach().to(dtype).clone().requires_grad_(grad_b)
    s = fn(a, x)
    w = torch.linspace(1.0, -0.5, s.numel(), dtype=dtype)
    (s * w).sum().backward()
    return s.detach(), a.grad, x.grad


@pytest.mark.parametrize("shape", [(2, 3, 29, 41), (1, 1, 7, 5), (1, 3, 64, 64), (1, 2, 75, 19)])
@pytest.mark.parametrize("grad_b", [False, True])
def test_matches_torch_twin(shape, grad_b):
    """Against the twin in float64: the value to 1e-5, each gradient to 1e-5 of its
    largest entry (the images here are smaller than the window in some dimension too)."""
    a, x = _images(*shape)
    s, ga, gx = _run(cl_ssim, a, x, grad_b)
    rs, rga, rgx = _run(ref_ssim, a, x, grad_b, torch.float64)
    assert (s.double() - rs).abs().max() <= 1e-5
    assert (ga.double() - rga).abs().max() <= 1e-5 * rga.abs().max()
    if grad_b:
        assert (gx.double() - rgx).abs().max() <= 1e-5 * rgx.abs().max()
    else:
        assert gx is None
    # and the float32 twin, as training ran it before, agrees as closely
    fs, fga, _ = _run(ref_ssim, a, x, grad_b)
    assert (s - fs).abs().max() <= 1e-5
    assert (ga - fga).abs().max() <= 1e-5 * fga.abs().max()


def test_bitwise_repeatable():
    a, x = _images(2, 3, 48, 40, seed=3)
    runs = [_run(cl_ssim, a, x, True) for _ in range(3)]
    for r in runs[1:]:
        for u, v in zip(runs[0], r, strict=True):
            assert torch.equal(u, v)


@pytest.mark.parametrize("shape", [(1, 3, 29, 41), (1, 1, 7, 5), (2, 1, 9, 40)])
def test_layouts_give_the_same_bits(shape, monkeypatch):
    """The CPU layout (a row per work-item, 16-pixel vectors) and the GPU one (a vector per
    work-item, 8 pixels) run the same operations per pixel in the same order: equal bits,
    widths that are not a multiple of either vector included."""
    a, x = _images(*shape, seed=5)
    rt = get_runtime()
    runs = []
    for cpu in (True, False):
        monkeypatch.setattr(rt, "is_cpu", cpu)
        runs.append(_run(cl_ssim, a, x, True))
    for u, v in zip(*runs, strict=True):
        assert torch.equal(u, v)


def test_identical_images_give_one():
    a, _ = _images(1, 3, 20, 24)
    s = cl_ssim(a, a.clone())
    assert (s - 1).abs().max() <= 1e-6


def test_registry_stage():
    a, x = _images(1, 3, 16, 16)
    assert torch.equal(stages("opencl").ssim(a, x), cl_ssim(a, x))
    assert torch.equal(stages("torch").ssim(a, x), ref_ssim(a, x))


@pytest.mark.parametrize("fn", [cl_ssim, ref_ssim])
def test_bad_input(fn):
    a, x = _images(1, 3, 16, 16)
    with pytest.raises(ValueError, match="differ in shape"):
        fn(a, x[:, :, :8])
    with pytest.raises(ValueError, match=r"\[B, C, H, W\]"):
        fn(a[0], x[0])
    with pytest.raises(ValueError, match="window"):
        fn(a, x, 4)
    if fn is cl_ssim:
        with pytest.raises(ValueError, match="float32 CPU"):
            fn(a.double(), x.double())
