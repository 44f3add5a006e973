"""The fused SSIM loss kernel (kernels/ssim.cl) against its torch twin
(gavatar_cl.reference.ssim): value and gradients to 1e-5, bitwise repeatable, borders
(zero padding) included, bad input refused."""

from __future__ import annotations

import pytest
import torch

import gavatar_cl.ops.ssim as ssim_ops
from gavatar_cl.backend import stages
from gavatar_cl.cl.device import get_runtime
from gavatar_cl.ops.ssim import photometric as cl_photometric
from gavatar_cl.ops.ssim import ssim as cl_ssim
from gavatar_cl.reference.ssim import photometric as ref_photometric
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


@pytest.mark.parametrize("min_band, units", [(100, 1), (4, 4), (1, 64)])
def test_forward_bands_give_the_same_bits(min_band, units, monkeypatch):
    """The CPU's one-launch forward in bands of 20 rows against one band a plane, bands of
    5 rows and of one row (each band passes its neighbours' rows again): the same bits."""
    a, x = _images(1, 3, 40, 37, seed=6)
    rt = get_runtime()
    monkeypatch.setattr(rt, "is_cpu", True)
    runs = []
    for mb, cu in ((16, 2), (min_band, units)):
        monkeypatch.setattr(ssim_ops, "MIN_BAND", mb)
        monkeypatch.setattr(rt, "compute_units", cu)
        pa = a.clone().requires_grad_()
        s, l1, se = cl_photometric(pa, x)
        (s.sum() + 0.5 * l1.sum()).backward()
        runs.append((s, l1, se, pa.grad))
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


# -- the photometric pass (training's loss: SSIM, L1 sum, squared error) -------------------

def _pred(shape, seed=0):
    """A prediction that leaves [0, 1] here and there (the squared error clamps it) and
    equals the truth on a patch (L1's gradient is 0 there, torch's sign)."""
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(*shape, generator=g)
    pred = gt + 0.15 * torch.randn(*shape, generator=g)
    pred[..., :3, :4] = gt[..., :3, :4]
    return pred, gt


def _loss(fn_or_none, a, b):
    """Training's L1 + D-SSIM loss: from the photometric pass ``fn``, or (None) as before
    it: torch's L1 mean beside the SSIM op."""
    if fn_or_none is None:
        return 0.8 * (a - b).abs().mean() + 0.2 * (1 - cl_ssim(a, b).mean())
    s, l1, _ = fn_or_none(a, b)
    return 0.8 * (l1.sum() / a.numel()) + 0.2 * (1 - s.mean())


@pytest.mark.parametrize("shape", [(1, 3, 29, 41), (2, 3, 16, 70), (1, 1, 7, 5)])
def test_photometric_sums_against_float64(shape):
    """The sums against float64. Error analysis: each is float32 adds in order, a row's W
    terms then an image's C*H row sums, of terms that are >= 0 and rounded once (|a - b|)
    or twice ((clamp(a) - b)^2): |error| <= (W + C H + 2) 2^-24 of the exact sum."""
    pred, gt = _pred(shape)
    s, l1, se = cl_photometric(pred, gt)
    p, g = pred.double(), gt.double()
    ref_l1 = (p - g).abs().flatten(1).sum(1)
    ref_se = ((p.clamp(0, 1) - g) ** 2).flatten(1).sum(1)
    bound = (shape[3] + shape[1] * shape[2] + 2) * 2.0 ** -24
    assert ((l1.double() - ref_l1).abs() <= bound * ref_l1).all()
    assert ((se.double() - ref_se).abs() <= bound * ref_se).all()
    assert torch.equal(s, cl_ssim(pred, gt))  # the SSIM is the SSIM op's, bit for bit
    # the torch twin: the same terms
    rs, rl1, rse = ref_photometric(pred.double(), gt.double())
    assert (s.double() - rs).abs().max() <= 1e-5
    assert torch.allclose(rl1, ref_l1) and torch.allclose(rse, ref_se)


@pytest.mark.parametrize("shape", [(1, 3, 29, 41), (2, 3, 16, 70)])
@pytest.mark.parametrize("grad_b", [False, True])
def test_photometric_gradient_is_torchs(shape, grad_b):
    """The L1 gradient added in the SSIM's backward kernel: bit for bit the gradient of
    torch's L1 mean summed with the SSIM op's (training's gradients unchanged)."""
    pred, gt = _pred(shape, seed=2)
    grads = []
    for fn in (None, cl_photometric):
        a = pred.clone().requires_grad_()
        b = gt.clone().requires_grad_(grad_b)
        _loss(fn, a, b).backward()
        grads.append((a.grad, b.grad))
    assert torch.equal(grads[0][0], grads[1][0])
    if grad_b:
        assert torch.equal(grads[0][1], grads[1][1])
    else:
        assert grads[1][1] is None


def test_photometric_one_term_only():
    """Only the L1 sum or only the SSIM in the loss: the other's gradient is left out."""
    pred, gt = _pred((1, 3, 20, 24), seed=4)
    a = pred.clone().requires_grad_()
    cl_photometric(a, gt)[1].sum().backward()
    assert torch.equal(a.grad, torch.sign(pred - gt))
    b = pred.clone().requires_grad_()
    cl_photometric(b, gt)[0].sum().backward()
    c = pred.clone().requires_grad_()
    cl_ssim(c, gt).sum().backward()
    assert torch.equal(b.grad, c.grad)
    s, l1, se = cl_photometric(pred.clone().requires_grad_(), gt)
    assert s.requires_grad and l1.requires_grad and not se.requires_grad


@pytest.mark.parametrize("shape", [(1, 3, 29, 41), (2, 1, 9, 40)])
def test_photometric_layouts_give_the_same_bits(shape, monkeypatch):
    pred, gt = _pred(shape, seed=5)
    rt = get_runtime()
    runs = []
    for cpu in (True, False):
        monkeypatch.setattr(rt, "is_cpu", cpu)
        a = pred.clone().requires_grad_()
        s, l1, se = cl_photometric(a, gt)
        (s.sum() + 0.5 * l1.sum()).backward()
        runs.append((s, l1, se, a.grad))
    for u, v in zip(*runs, strict=True):
        assert torch.equal(u, v)


def test_photometric_bad_input():
    pred, gt = _pred((1, 3, 16, 16))
    with pytest.raises(ValueError, match="differ in shape"):
        cl_photometric(pred, gt[:, :, :8])
