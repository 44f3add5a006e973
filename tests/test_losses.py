"""train/losses.py's helpers: the shared photometric terms on the fused pass, the dot-product
mean square and the frame selection, against the elementwise forms training used before."""

from __future__ import annotations

import types

import pytest
import torch

from gavatar_cl.backend import stages
from gavatar_cl.train.losses import frames, image_terms, mean_square, one_thread, weighted

CFG = types.SimpleNamespace(w_l1=0.8, w_dssim=0.2, w_lpips=0.2)


@pytest.mark.parametrize("shape", [(1, 32, 16, 16), (2, 8, 5, 7)])
def test_mean_square_gradient_bits_and_value(shape):
    """The gradient bit for bit as (x ** 2).mean()'s (both are exact doublings of g x); the
    value to float32 summation error: n 2^-24 of the sum of squares (all terms >= 0)."""
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(0))
    grads = []
    for fn in (lambda t: (t ** 2).mean(), mean_square):
        t = x.clone().requires_grad_()
        v = fn(t)
        (0.7 * v).backward()
        grads.append((v.detach(), t.grad))
    assert torch.equal(grads[0][1], grads[1][1])
    ref = (x.double() ** 2).mean()
    assert abs(grads[1][0].double() - ref) <= x.numel() * 2.0 ** -24 * ref


def test_frames_is_the_indexing():
    images = torch.rand(5, 3, 4, 6)
    one = frames(images, torch.tensor([3]))
    assert torch.equal(one, images[torch.tensor([3])]) and one.data_ptr() == images[3].data_ptr()
    idx = torch.tensor([4, 0, 2])
    assert torch.equal(frames(images, idx), images[idx])


@pytest.mark.parametrize("backend", ["opencl", "torch"])
def test_image_terms_as_before(backend):
    """L1 and D-SSIM from the photometric pass: the loss's gradient bit for bit as the
    elementwise L1 mean beside the backend's SSIM (training's trajectory unchanged), the
    values to float32 summation order; "mse" is the clamped prediction's."""
    g = torch.Generator().manual_seed(1)
    gt = torch.rand(2, 3, 24, 40, generator=g)
    pred = gt + 0.1 * torch.randn(2, 3, 24, 40, generator=g)
    a, b = pred.clone().requires_grad_(), pred.clone().requires_grad_()
    metrics: dict = {}
    new = weighted(image_terms(CFG, a, gt, None, False, backend, metrics=metrics))
    old = 0.8 * (b - gt).abs().mean() + 0.2 * (1 - stages(backend).ssim(b, gt).mean())
    new.backward()
    old.backward()
    assert torch.equal(a.grad, b.grad)
    assert abs(new.item() - old.item()) <= 1e-6 * old.item()
    mse = ((pred.clamp(0, 1) - gt) ** 2).flatten(1).mean(1)
    assert torch.allclose(metrics["mse"], mse, rtol=1e-5, atol=0)


def test_weighted_is_the_sum_bit_for_bit():
    """The loss and every term's gradient with the same bits as ``sum(w * v ...)`` (weights
    of 1 and 0 among them; at this seed the sum's bits depend on its order); no weighted
    term: 0, as the sum's."""
    g = torch.Generator().manual_seed(6)
    vals = torch.rand(5, generator=g) * torch.tensor([1e-3, 0.4, 3.0, 7e-5, 0.9])
    weights = (0.8, 1.0, 0.0, 10.0 * 0.85 ** 3, 1.0)
    out = []
    for fn in (weighted, lambda terms: sum(w * v for w, v in terms.values() if w)):
        leaves = vals.clone().requires_grad_()
        terms = {f"t{i}": (w, (leaves[i] * 1.5).exp()) for i, w in enumerate(weights)}
        loss = fn(terms)
        loss.backward()
        out.append((loss.detach(), leaves.grad))
    assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1])
    assert weighted({"a": (0.0, torch.ones(()))}) == 0


def test_one_thread_restores_the_thread_count():
    n = torch.get_num_threads()
    with pytest.raises(RuntimeError):
        with one_thread():
            assert torch.get_num_threads() == 1
            raise RuntimeError
    assert torch.get_num_threads() == n
