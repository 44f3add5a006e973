"""The hard cases that have broken the public rasterizers (shared/reference/rasterizer.md),
each on the OpenCL backend and on the pure-torch reference (float32 and float64).

Tolerances
----------
u = 2^-24 (float32 unit roundoff). Against the float64 reference, a float32 pixel of K
contributors is off by about (K + 128) u: each alpha carries ~128 u (the projected mean and
conic have ~20 u, amplified by |power| <= ln 255 in exp), the transmittance one u per factor
(tests/helpers.py has the full argument). ``img_tol(k)`` takes 4x that: ~3e-5 on [0, 1] values
for a handful of splats. Gradients compare relative to the tensor's largest entry,
4 (2K + 128) u (K divisions to recover T, K steps of the colour-behind recursion).
Where a test evaluates a pixel whose splats all sit exactly on its centre (power = 0, so
alpha = opacity exactly), only the K products and sums of the blend round: ``exact_tol``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from types import SimpleNamespace

import pytest
import torch

from gavatar_cl import rasterize_gaussians
from gavatar_cl.camera import fov_K, settings_from_K
from gavatar_cl.constants import ALPHA_MAX, ALPHA_MIN, NEAR_Z, T_MIN, TILE

U = 2.0 ** -24
BG = (0.1, 0.2, 0.3)

# (backend, dtype): the kernels take float32 only; the reference also runs in float64.
CASES = [("opencl", torch.float32), ("torch", torch.float32), ("torch", torch.float64)]
CASE_IDS = ["opencl", "torch32", "torch64"]
SORT_MODES = ["depth_first", "key64"]

def img_tol(k: int) -> float:
    return 4.0 * (k + 128) * U


def grad_tol(k: int) -> float:
    return 4.0 * (2 * k + 128) * U


def exact_tol(k: int) -> float:
    return 4.0 * (k + 8) * U


def cases():
    """CASES as pytest params."""
    return [pytest.param(be, dt, id=cid) for (be, dt), cid in zip(CASES, CASE_IDS, strict=True)]


def cam(W=41, H=31, fov=60.0, bg=BG, **options):
    """Camera at the origin looking down +z (OpenCV axes, identity view matrix): a mean's
    view z is its z, and (0, 0, z) lands on pixel ((W - 1) / 2, (H - 1) / 2) exactly."""
    return settings_from_K(torch.eye(4), fov_K(W, H, fov), W, H, bg=bg, **options)


def scene(means, scales=0.1, opacity=0.8, colors=None, seed=0):
    """Gaussians (float64 master copy) with identity rotations and seeded random colours."""
    f64 = torch.float64
    means = torch.as_tensor(means, dtype=f64).reshape(-1, 3)
    n = means.shape[0]
    scales = torch.as_tensor(scales, dtype=f64)
    scales = scales.expand(n, 3) if scales.dim() < 2 else scales
    q = torch.zeros(n, 4, dtype=f64)
    q[:, 0] = 1.0
    opac = torch.as_tensor(opacity, dtype=f64).expand(n).reshape(n, 1)
    if colors is None:
        colors = torch.rand(n, 3, generator=torch.Generator().manual_seed(seed), dtype=f64)
    return dict(means3D=means, scales=scales.contiguous(), rotations=q,
                opacities=opac.contiguous(), colors_precomp=torch.as_tensor(colors, dtype=f64),
                shs=None, cov3D_precomp=None)


def render(backend, dtype, settings, sc, grad=False):
    """Render ``sc`` (cast to dtype); with grad, backpropagate a fixed random weighting of
    the image and of extras["alpha"] and return every input's gradient (None -> zeros)."""
    x = {k: (v.to(dtype).clone().requires_grad_(grad) if v is not None else None)
         for k, v in sc.items()}
    n = x["means3D"].shape[0]
    m2d = torch.zeros(n, 3, dtype=dtype, requires_grad=True) if grad else None
    img, radii, ex = rasterize_gaussians(
        x["means3D"], m2d, x["opacities"], x["shs"], x["colors_precomp"], x["scales"],
        x["rotations"], x["cov3D_precomp"], settings, backend=backend)
    out = SimpleNamespace(img=img.detach(), radii=radii, ex=ex, grads={})
    if grad:
        g = torch.Generator().manual_seed(7)
        w = torch.rand(img.shape, generator=g, dtype=torch.float64).to(dtype)
        loss = (img * w).sum() + (ex["alpha"] * w[0]).sum()
        loss.backward()
        x["means2D"] = m2d
        out.grads = {k: (v.grad if v.grad is not None else torch.zeros_like(v))
                     for k, v in x.items() if v is not None}
    return out


def bg_image(settings, dtype=torch.float64):
    H, W = settings.image_height, settings.image_width
    return settings.bg.to(dtype)[:, None, None].expand(3, H, W)


def assert_finite(out):
    assert torch.isfinite(out.img).all(), "image not finite"
    assert torch.isfinite(out.ex["alpha"]).all()
    for k, g in out.grads.items():
        assert torch.isfinite(g).all(), f"gradient of {k} not finite"


def assert_images_close(a, b, k=8):
    torch.testing.assert_close(a.double(), b.double(), rtol=0, atol=img_tol(k))


def assert_grads_close(ga, gb, k=8, amplified=(), amp=1.0):
    """Every gradient within grad_tol(k) of the largest entry; those in ``amplified``
    within ``amp`` times that (ill-conditioned chains)."""
    for name in ga:
        a, b = ga[name].double(), gb[name].double()
        tol = grad_tol(k) * (amp if name in amplified else 1.0)
        scale = max(float(a.abs().max()) if a.numel() else 0.0,
                    float(b.abs().max()) if b.numel() else 0.0, 1e-30)
        err = float((a - b).abs().max()) if a.numel() else 0.0
        assert err <= tol * scale + 1e-12, f"{name}: max error {err} (scale {scale})"


def reference(settings, sc, grad=False):
    return render("torch", torch.float64, settings, sc, grad)


# -- the camera: at, behind, on the near plane, w ~ 0 ------------------------------------

@pytest.mark.parametrize("color", ["rgb", "sh"])
@pytest.mark.parametrize("where", ["at_camera", "behind", "near_plane"])
@pytest.mark.parametrize("backend,dtype", cases())
def test_culled_by_the_near_plane(backend, dtype, where, color):
    """view z <= 0.2 is culled: radius 0, no effect on the image, zero (finite) gradients.
    z = 0.2 exactly is representable identically in both dtypes' comparisons."""
    z = {"at_camera": 0.0, "behind": -1.0, "near_plane": NEAR_Z}[where]
    s = cam(sh_degree=1)
    full = scene([[0.0, 0.0, z], [0.3, 0.2, 4.0]], scales=0.1)
    alone = scene([[0.3, 0.2, 4.0]], scales=0.1)
    if color == "sh":
        shs = torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(3),
                          dtype=torch.float64)
        full.update(shs=shs, colors_precomp=None)
        alone.update(shs=shs[1:].clone(), colors_precomp=None)
    else:
        alone["colors_precomp"] = full["colors_precomp"][1:].clone()
    out = render(backend, dtype, s, full, grad=True)
    one = render(backend, dtype, s, alone, grad=True)
    assert out.radii[0] == 0 and out.radii[1] > 0
    assert torch.equal(out.img, one.img)
    assert_finite(out)
    for k, g in out.grads.items():
        assert torch.all(g[0] == 0), f"culled Gaussian got a gradient in {k}"


@pytest.mark.parametrize("backend,dtype", cases())
def test_just_in_front_of_the_near_plane(backend, dtype):
    """The next representable z above 0.2 is kept; it projects large but finite."""
    z = torch.nextafter(torch.tensor(NEAR_Z, dtype=dtype), torch.tensor(1.0, dtype=dtype))
    s = cam()
    sc = scene([[0.0, 0.0, float(z)], [0.002, -0.001, float(z)]], scales=0.01)
    out = render(backend, dtype, s, sc, grad=True)
    assert (out.radii > 0).all()
    assert out.ex["num_intersections"] > 0
    assert_finite(out)
    ref = render("torch", dtype, s, sc)  # same dtype: the cull decision is the same one
    assert torch.equal(out.radii, ref.radii)


def _w_settings(dtype):
    """projmatrix with w = x (view-space x): p_proj = p / (x + 1e-7), so x = -1e-7 makes
    w + 1e-7 == 0 exactly (in float32 and float64) while view z = 4 > 0.2."""
    s = cam()
    P = torch.zeros(4, 4)
    P[0, 0], P[1, 1], P[2, 2], P[0, 3] = 0.1, 0.1, 1.0, 1.0
    return dataclasses.replace(s, projmatrix=P)


@pytest.mark.parametrize("backend,dtype", cases())
def test_projective_w_near_zero(backend, dtype):
    s = _w_settings(dtype)
    means = [[-1e-7, 0.0, 4.0],   # w + eps == 0, 0/0: culled
             [-1e-7, 0.1, 4.0],   # w + eps == 0, y/0 = inf: culled
             [1e-7, 0.0, 4.0],    # w = 2e-7: ndc x = 0.1, on screen
             [0.5, 0.0, 4.0],     # w = 0.5: ndc x = 0.1 as well
             [-1e-9, 0.0, 4.0]]   # w ~ 1e-7: kept
    sc = scene(means, scales=0.1)
    out = render(backend, dtype, s, sc, grad=True)
    assert out.radii[:2].tolist() == [0, 0]
    assert (out.radii[2:] > 0).all()
    ref = render("torch", dtype, s, sc)
    assert torch.equal(out.radii, ref.radii)
    assert torch.isfinite(out.ex["means2d"]).all()
    assert_finite(out)


# -- degenerate and extreme covariances ----------------------------------------------------

def _lowpass_blob(s, o, col, dtype):
    """Image of one zero-size Gaussian centred on pixel (cx, cy): only the 0.3 low-pass,
    alpha = o exp(-(dx^2 + dy^2) / 0.6), skipped below 1/255, over bg (float64)."""
    H, W = s.image_height, s.image_width
    cy, cx = (H - 1) // 2, (W - 1) // 2
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                            torch.arange(W, dtype=torch.float64), indexing="ij")
    a = o * torch.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 0.6)
    a = torch.where(a >= ALPHA_MIN, a.clamp_max(ALPHA_MAX), torch.zeros_like(a))
    bg = s.bg.double()[:, None, None]
    return torch.as_tensor(col, dtype=torch.float64)[:, None, None] * a + (1 - a) * bg


@pytest.mark.parametrize("size", ["zero", "denormal", "needle_end_on"])
@pytest.mark.parametrize("backend,dtype", cases())
def test_vanishing_scale_is_a_lowpass_blob(backend, dtype, size):
    """Scale 0, a denormal scale (1e-40 in float32, 1e-310 in float64) or a needle seen end
    on: the 0.3 low-pass alone makes a ~1 px blob of radius ceil(3 sqrt(0.3 + sqrt(0.1)))=3."""
    tiny = 1e-40 if dtype == torch.float32 else 1e-310
    scales = {"zero": [0.0, 0.0, 0.0], "denormal": [tiny, tiny, tiny],
              "needle_end_on": [1e-8, 1e-8, 1.0]}[size]
    s = cam()
    sc = scene([[0.0, 0.0, 4.0]], scales=[scales], opacity=0.7, colors=[[1.0, 0.5, 0.0]])
    out = render(backend, dtype, s, sc, grad=True)
    assert out.radii.tolist() == [3]
    assert_finite(out)
    assert_images_close(out.img, _lowpass_blob(s, 0.7, [1.0, 0.5, 0.0], dtype), k=1)


@pytest.mark.parametrize("angle", [0.0, 30.0, 90.0])
@pytest.mark.parametrize("backend,dtype", cases())
def test_thin_needle_edge_on(backend, dtype, angle):
    """A needle (1e-8, 1, 1e-8) lying in the image plane, rotated about the view axis: a
    one-pixel-wide line; finite, and the backends agree."""
    s = cam(W=49, H=49)
    h = math.radians(angle) / 2
    sc = scene([[0.0, 0.0, 4.0], [0.4, 0.1, 5.0]], scales=[[1e-8, 1.0, 1e-8], [1e-8] * 3])
    sc["rotations"][0] = torch.tensor([math.cos(h), 0.0, 0.0, math.sin(h)])
    out = render(backend, dtype, s, sc, grad=True)
    ref = reference(s, sc, grad=True)
    assert_finite(out)
    assert torch.equal(out.radii, ref.radii) and out.radii[0] > 20
    assert_images_close(out.img, ref.img, k=2)
    # The backward of the conic (the inverse C^-1 of the 2D covariance), -C^-1 G C^-1, mixes
    # the needle's long and short axes once it is rotated; relative errors grow by up to
    # cond(C) = (sigma_long^2 + 0.3) / 0.3 in what reaches means3D, scales and rotations.
    cond = ((s.focal_x / 4.0) ** 2 + 0.3) / 0.3
    assert_grads_close(out.grads, ref.grads, k=2, amp=cond,
                       amplified=("means3D", "scales", "rotations"))
    # the line really is drawn: pixels along it, far from the centre, are not background
    c = 24
    dx, dy = -math.sin(math.radians(angle)), math.cos(math.radians(angle))
    px, py = round(c + 10 * dx), round(c + 10 * dy)
    assert (out.img[:, py, px].double() - s.bg.double()).abs().max() > 0.05


@pytest.mark.parametrize("backend,dtype", cases())
def test_rank_deficient_cov3d(backend, dtype):
    """cov3D_precomp of rank 1 and rank 0 (det = 0 in 3D): the low-pass keeps the 2D
    covariance invertible, so they render, finite, as the reference."""
    s = cam()
    sc = scene([[0.0, 0.0, 4.0], [0.3, -0.2, 4.5], [-0.4, 0.1, 5.0]])
    cov = torch.tensor([[0.04, 0.0, 0.0, 0.0, 0.0, 0.0],       # a segment along x
                        [0.0] * 6,                               # a point
                        [0.01, 0.01, 0.01, 0.01, 0.01, 0.01]],   # rank 1 along (1,1,1)
                       dtype=torch.float64)
    sc.update(scales=None, rotations=None, cov3D_precomp=cov)
    out = render(backend, dtype, s, sc, grad=True)
    ref = reference(s, sc, grad=True)
    assert_finite(out)
    assert (out.radii > 0).all() and torch.equal(out.radii, ref.radii)
    assert_images_close(out.img, ref.img, k=3)
    assert_grads_close(out.grads, ref.grads, k=3)


@pytest.mark.parametrize("backend,dtype", cases())
def test_2d_determinant_exactly_zero_is_culled(backend, dtype):
    """A (non-PSD) cov3D_precomp whose 2D covariance plus low-pass is [[.3, .3], [.3, .3]]
    exactly: det == 0 -> culled, as graphdeco. fx = fy = 32 and z = 4 make J = 8 I, a power
    of two, so every product is exact in either dtype."""
    K = torch.tensor([[32.0, 0, 16.5], [0, 32.0, 16.5], [0, 0, 1]], dtype=torch.float64)
    s = settings_from_K(torch.eye(4), K, 33, 33, bg=BG)
    sc = scene([[0.0, 0.0, 4.0], [0.5, 0.5, 4.0]])
    sc.update(scales=None, rotations=None, cov3D_precomp=torch.tensor(
        [[0.0, 0.3 / 64, 0.0, 0.0, 0.0, 0.0], [0.001, 0.0, 0.0, 0.001, 0.0, 0.001]],
        dtype=torch.float64))
    out = render(backend, dtype, s, sc, grad=True)
    assert out.radii[0] == 0 and out.radii[1] > 0
    assert_finite(out)
    assert torch.all(out.grads["cov3D_precomp"][0] == 0)


@pytest.mark.parametrize("scale", [1e20, 1e30])
@pytest.mark.parametrize("backend,dtype", cases())
def test_covariance_overflowing_float_is_culled(backend, dtype, scale):
    """A finite scale whose covariance overflows float32 (s^2 > 3e38): NaN conic -> culled,
    never a NaN radius (gaussian-splatting #781); gradients stay finite. In float64 the
    covariance is representable: it is a huge Gaussian that covers the whole image."""
    s = cam()
    sc = scene([[0.0, 0.0, 4.0], [0.3, 0.2, 4.0]], scales=[[scale] * 3, [0.1] * 3])
    out = render(backend, dtype, s, sc, grad=True)
    assert_finite(out)
    if dtype == torch.float32:
        assert out.radii[0] == 0
        assert torch.all(out.grads["scales"][0] == 0)
    assert out.radii[1] > 0


@pytest.mark.parametrize("sort_mode", SORT_MODES)
@pytest.mark.parametrize("backend,dtype", cases())
def test_huge_gaussians_touch_every_tile(backend, dtype, sort_mode):
    """Scale 100 at distance 5: every tile is touched by every Gaussian (the intersection
    count explodes as N x tiles, gsplat #464); finite, and as the reference."""
    s = cam(W=50, H=40, sort_mode=sort_mode)
    n = 6
    g = torch.Generator().manual_seed(11)
    means = torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.5
    means[:, 2] = 5.0 + torch.arange(n)
    sc = scene(means, scales=100.0, opacity=torch.linspace(0.2, 0.9, n))
    out = render(backend, dtype, s, sc, grad=True)
    ref = reference(s, sc, grad=True)
    assert out.ex["num_intersections"] == n * s.num_tiles
    assert (out.radii > 0).all() and torch.equal(out.radii, ref.radii)
    assert_finite(out)
    assert_images_close(out.img, ref.img, k=n)
    assert_grads_close(out.grads, ref.grads, k=n)


@pytest.mark.parametrize("backend,dtype", cases())
def test_far_outside_the_frustum(backend, dtype):
    """x/z (or y/z) up to 100 tan(fov): the 1.3 tan(fov) clamp before the Jacobian bounds the
    2D covariance, so a Gaussian far out has the radius it would have at the clamp; small
    ones there are culled (their rect misses the grid). Radii and culling as the reference."""
    s = cam()
    tx, ty = s.tanfovx, s.tanfovy
    z = 5.0
    # 1.31, not 1.3: exactly at the clamp, float32 and float64 may disagree on which side
    # the mean is, and the gradient through the clamped coordinate jumps to zero there
    offsets = [(100, 0), (-100, 0), (0, 100), (0, -100), (10, 0), (1.31, 0), (0, 1.31),
               (100, 100), (0.5, 0.5)]
    means = [[ox * tx * z, oy * ty * z, z] for ox, oy in offsets]
    big = scene(means, scales=100.0, opacity=0.5)
    small = scene(means, scales=0.05, opacity=0.5)
    for sc in (big, small):
        out = render(backend, dtype, s, sc, grad=True)
        ref = reference(s, sc, grad=True)
        assert torch.equal(out.radii, ref.radii)
        assert_finite(out)
        assert_images_close(out.img, ref.img, k=len(offsets))
        assert_grads_close(out.grads, ref.grads, k=len(offsets))
        vis = out.radii > 0
        torch.testing.assert_close(out.ex["means2d"][vis].double(),
                                   ref.ex["means2d"][vis].double(), rtol=1e-6, atol=1e-3)
    r = render(backend, dtype, s, big).radii.tolist()
    assert r[0] == r[1] == r[4] == r[5], r   # clamped in x: the radius at the clamp
    assert r[2] == r[3] == r[6], r           # clamped in y
    assert max(r) < 4 * r[8], r              # bounded: no blow-up with the distance
    small_r = render(backend, dtype, s, small).radii.tolist()
    assert small_r[:5] == [0] * 5 and small_r[7] == 0 and small_r[8] > 0, small_r


# -- many opaque Gaussians on one pixel ---------------------------------------------------

@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("opacity", [1.0, 0.999])
@pytest.mark.parametrize("backend,dtype", cases())
def test_opaque_stack_backward_is_finite(backend, dtype, opacity, exact):
    """500 identical big Gaussians of opacity 1 (alpha capped at 0.99) or 0.999 on the same
    pixels: T underflows fast, and recovering T by division by (1 - alpha) must not blow up
    (gsplat's test_backward_high_opacity_no_nan)."""
    n = 500
    s = cam(W=33, H=31, exact_alpha_grad=exact)
    sc = scene([[0.0, 0.0, 4.0]] * n, scales=0.3, opacity=opacity)
    out = render(backend, dtype, s, sc, grad=True)
    assert_finite(out)
    assert (out.radii > 0).all()
    for k, g in out.grads.items():
        assert float(g.abs().max()) < 1e4, k
    if backend == "opencl":
        ref = render("torch", torch.float32, s, sc, grad=True)
        assert_images_close(out.img, ref.img, k=n)
        assert_grads_close(out.grads, ref.grads, k=n)


# -- empty, culled, tiny and odd-sized --------------------------------------------------

@pytest.mark.parametrize("sort_mode", SORT_MODES)
@pytest.mark.parametrize("backend,dtype", cases())
def test_zero_gaussians(backend, dtype, sort_mode):
    s = cam(W=37, H=21, sort_mode=sort_mode)
    e = torch.zeros(0, 3, dtype=dtype)
    img, radii, ex = rasterize_gaussians(e, None, torch.zeros(0, 1, dtype=dtype), None, e, e,
                                         torch.zeros(0, 4, dtype=dtype), None, s,
                                         backend=backend)
    assert img.shape == (3, 21, 37) and img.dtype == dtype
    assert torch.equal(img, bg_image(s, dtype))
    assert radii.shape == (0,) and radii.dtype == torch.int32
    assert ex["num_intersections"] == 0
    assert torch.equal(ex["alpha"], torch.zeros(21, 37, dtype=dtype))
    assert int(ex["n_contrib"].sum()) == 0


@pytest.mark.parametrize("backend,dtype", cases())
def test_all_culled(backend, dtype):
    """Every Gaussian behind the camera: background, zero radii, and backward still works
    (a training step on a frame where the avatar is out of view) with zero gradients."""
    s = cam()
    sc = scene([[0.0, 0.0, -1.0], [0.1, 0.0, -3.0], [0.0, 0.0, 0.1], [2.0, 0.0, 0.0]])
    out = render(backend, dtype, s, sc, grad=True)
    assert torch.equal(out.img, bg_image(s, dtype))
    assert out.radii.tolist() == [0, 0, 0, 0]
    assert out.ex["num_intersections"] == 0
    for k, g in out.grads.items():
        assert torch.all(g == 0), k


@pytest.mark.parametrize("backend,dtype", cases())
def test_one_gaussian(backend, dtype):
    s = cam()
    sc = scene([[0.2, -0.1, 3.0]], scales=[[0.2, 0.1, 0.3]], opacity=0.6)
    sc["rotations"][0] = torch.tensor([0.9, 0.1, -0.3, 0.2])
    out = render(backend, dtype, s, sc, grad=True)
    ref = reference(s, sc, grad=True)
    assert torch.equal(out.radii, ref.radii) and out.radii[0] > 0
    assert_images_close(out.img, ref.img, k=1)
    assert_grads_close(out.grads, ref.grads, k=1)


@pytest.mark.parametrize("W,H", [(17, 33), (1, 1), (1, 40), (40, 1), (33, 17), (16, 16)])
@pytest.mark.parametrize("backend,dtype", cases())
def test_image_sizes_not_multiples_of_16(backend, dtype, W, H):
    s = cam(W=W, H=H)
    g = torch.Generator().manual_seed(W * 100 + H)
    means = torch.randn(6, 3, generator=g, dtype=torch.float64) * 0.3
    means[:, 2] = 3.0 + torch.rand(6, generator=g, dtype=torch.float64)
    means[0] = torch.tensor([0.0, 0.0, 3.0])  # on the central pixel, whatever the size
    sc = scene(means, scales=0.1, opacity=0.7, seed=W + H)
    out = render(backend, dtype, s, sc, grad=True)
    ref = reference(s, sc, grad=True)
    assert out.img.shape == (3, H, W)
    assert out.ex["alpha"].shape == (H, W) and out.ex["n_contrib"].shape == (H, W)
    assert torch.equal(out.radii, ref.radii) and out.radii[0] > 0
    assert out.ex["num_intersections"] == ref.ex["num_intersections"]
    assert_finite(out)
    assert_images_close(out.img, ref.img, k=6)
    assert_grads_close(out.grads, ref.grads, k=6)
    assert float(out.ex["alpha"].detach()[(H - 1) // 2, (W - 1) // 2]) > 0.5


# -- many tiles, many intersections -------------------------------------------------------

_BIG = 4160  # 260 x 260 = 67600 tiles > 65536: tile ids need 17 bits


def _big_scene():
    # the last one lands in tile (253, 253), id 66033 > 65535
    means = [[0.0, 0.0, 4.0], [1.5, 1.5, 4.0], [-1.0, -0.5, 3.0], [2.2, 2.2, 4.0],
             [2.2, 2.2, 4.0001]]
    return scene(means, scales=0.02, opacity=0.8)


@pytest.fixture(scope="module")
def big_reference():
    s = cam(W=_BIG, H=_BIG, fov=60.0)
    out = render("torch", torch.float32, s, _big_scene())
    return out.img, out.radii, out.ex["means2d"], out.ex["num_intersections"]


@pytest.mark.parametrize("sort_mode", SORT_MODES)
def test_more_than_65536_tiles(big_reference, sort_mode):
    """A naive 16-bit tile field would alias tiles >= 65536; opencl (both key layouts) must
    match the reference around every splat, and be the background everywhere else."""
    s = cam(W=_BIG, H=_BIG, fov=60.0, sort_mode=sort_mode)
    assert s.num_tiles > 65536
    ref_img, ref_radii, ref_m2d, ref_count = big_reference
    out = render("opencl", torch.float32, s, _big_scene())
    assert torch.equal(out.radii, ref_radii)
    assert out.ex["num_intersections"] == ref_count > 0
    gx, _ = s.grid
    m2d = out.ex["means2d"]
    assert int(m2d[3, 1] // TILE) * gx + int(m2d[3, 0] // TILE) > 65535
    covered = torch.zeros(_BIG, _BIG, dtype=torch.bool)
    for (mx, my), r in zip(m2d.tolist(), out.radii.tolist(), strict=True):
        # the splat's tile rectangle (graphdeco's getRect): the pixels it may reach
        x0, x1 = int((mx - r) / TILE) * TILE, min(int((mx + r + TILE - 1) / TILE) * TILE, _BIG)
        y0, y1 = int((my - r) / TILE) * TILE, min(int((my + r + TILE - 1) / TILE) * TILE, _BIG)
        crop = (slice(None), slice(y0, y1), slice(x0, x1))
        assert_images_close(out.img[crop], ref_img[crop], k=2)
        assert (out.img[crop] != s.bg[:, None, None]).any()
        covered[y0:y1, x0:x1] = True
    assert (out.img[:, ~covered] == s.bg[:, None]).all()


@pytest.mark.parametrize("backend", ["opencl", "torch"])
def test_intersections_beyond_int32_are_refused_quickly(backend):
    """40000 Gaussians covering all 65536 tiles of a 4096^2 image: 2.6e9 intersections.
    The count is summed in 64 bits (it must not wrap to a small or negative int32) and the
    scene refused before anything that size is allocated."""
    n = 40000
    s = cam(W=4096, H=4096)
    sc = scene(torch.tensor([[0.0, 0.0, 5.0]]).expand(n, 3), scales=100.0, opacity=0.5)
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match="max_intersections") as info:
        render(backend, torch.float32, s, sc)
    assert time.perf_counter() - t0 < 20.0
    count = int(re.search(r"makes (\d+) tile intersections", str(info.value)).group(1))
    assert count == n * s.num_tiles > 2 ** 31


def test_max_intersections_beyond_int32_is_rejected():
    s = cam(max_intersections=2 ** 32)
    with pytest.raises(ValueError, match="max_intersections"):
        render("opencl", torch.float32, s, scene([[0.0, 0.0, 4.0]]))


# -- depth ties and duplicates --------------------------------------------------------------

def _front_to_back(alphas, colors, bg):
    """graphdeco's blend of one pixel in float64: (colour, T, number blended)."""
    C, T, k = torch.zeros(3, dtype=torch.float64), 1.0, 0
    for a, c in zip(alphas, colors, strict=True):
        if a < ALPHA_MIN:
            continue
        if T * (1 - a) < T_MIN:
            break
        C = C + a * T * torch.as_tensor(c, dtype=torch.float64)
        T *= 1 - a
        k += 1
    return C + T * torch.as_tensor(bg, dtype=torch.float64), T, k


@pytest.mark.parametrize("sort_mode", SORT_MODES)
@pytest.mark.parametrize("backend,dtype", cases())
def test_depth_ties_keep_index_order(backend, dtype, sort_mode):
    """Five Gaussians at the very same point (equal depths), different sizes and colours:
    ties are broken by index, so the centre pixel is the index-order blend, and reversing
    the input reverses it. Both key layouts give bitwise-identical images."""
    s = cam(sort_mode=sort_mode)
    n = 5
    opac = [0.3, 0.5, 0.7, 0.4, 0.6]
    cols = torch.eye(3, dtype=torch.float64)[[0, 1, 2, 0, 1]] * 0.9 + 0.05
    sc = scene([[0.0, 0.0, 4.0]] * n, scales=torch.linspace(0.05, 0.3, n)[:, None].expand(n, 3),
               opacity=opac, colors=cols)
    rev = {k: (v.flip(0) if v is not None else None) for k, v in sc.items()}
    out = render(backend, dtype, s, sc)
    out_rev = render(backend, dtype, s, rev)
    a = [float(torch.tensor(o, dtype=dtype)) for o in opac]
    c = cols.to(dtype).double()
    bg = s.bg.double()
    want, _, _ = _front_to_back(a, c, bg)
    want_rev, _, _ = _front_to_back(a[::-1], c.flip(0), bg)
    assert (want - want_rev).abs().max() > 0.05  # the order is visible
    torch.testing.assert_close(out.img[:, 15, 20].double(), want, rtol=0, atol=exact_tol(n))
    torch.testing.assert_close(out_rev.img[:, 15, 20].double(), want_rev, rtol=0,
                               atol=exact_tol(n))
    other = render(backend, dtype, dataclasses.replace(
        s, sort_mode=[m for m in SORT_MODES if m != sort_mode][0]), sc)
    assert torch.equal(out.img, other.img)
    assert_images_close(out.img, reference(s, sc).img, k=n)


@pytest.mark.parametrize("backend,dtype", cases())
def test_depth_ties_scattered(backend, dtype):
    """Sixty overlapping Gaussians sharing three depths: identical images for both key
    layouts (bitwise), and as the reference."""
    g = torch.Generator().manual_seed(5)
    n = 60
    means = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * 1.2
    means[:, 2] = torch.tensor([3.0, 3.5, 4.0], dtype=torch.float64)[torch.arange(n) % 3]
    sc = scene(means, scales=0.15, opacity=0.5 + 0.4 * torch.rand(n, generator=g,
                                                                  dtype=torch.float64))
    outs = [render(backend, dtype, cam(W=48, H=40, sort_mode=m), sc, grad=True)
            for m in SORT_MODES]
    assert torch.equal(outs[0].img, outs[1].img)
    for k in outs[0].grads:
        assert torch.equal(outs[0].grads[k], outs[1].grads[k]), k
    ref = reference(cam(W=48, H=40), sc, grad=True)
    k_max = int(ref.ex["n_contrib"].max())
    assert_images_close(outs[0].img, ref.img, k=k_max)
    assert_grads_close(outs[0].grads, ref.grads, k=k_max)


@pytest.mark.parametrize("backend,dtype", cases())
def test_identical_duplicates(backend, dtype):
    """k copies of one Gaussian: the centre pixel is col (1 - (1-a)^k) + (1-a)^k bg."""
    k, o = 8, 0.35
    s = cam()
    sc = scene([[0.0, 0.0, 4.0]] * k, scales=0.2, opacity=o, colors=[[0.9, 0.6, 0.1]] * k)
    out = render(backend, dtype, s, sc, grad=True)
    ref = reference(s, sc, grad=True)
    a = float(torch.tensor(o, dtype=dtype))
    T = (1 - a) ** k
    want = torch.tensor([0.9, 0.6, 0.1], dtype=dtype).double() * (1 - T) \
        + torch.tensor(BG, dtype=torch.float32).double() * T
    torch.testing.assert_close(out.img[:, 15, 20].double(), want, rtol=0, atol=exact_tol(k))
    assert int(out.ex["n_contrib"][15, 20]) == k
    assert_finite(out)
    assert_images_close(out.img, ref.img, k=k)
    assert_grads_close(out.grads, ref.grads, k=k)


# -- the 1/255 and 1e-4 thresholds --------------------------------------------------------

@pytest.mark.parametrize("side", ["at", "below"])
@pytest.mark.parametrize("backend,dtype", cases())
def test_alpha_threshold_1_over_255(backend, dtype, side):
    """A zero-size Gaussian centred on pixel (20, 15) has alpha = opacity there (power = 0).
    opacity == 1/255 (in the working dtype) is blended; the next value below is skipped."""
    s = cam()
    o = torch.tensor(ALPHA_MIN, dtype=dtype)
    if side == "below":
        o = torch.nextafter(o, torch.zeros((), dtype=dtype))
    col = torch.tensor([[1.0, 0.0, 0.5]], dtype=torch.float64)
    sc = scene([[0.0, 0.0, 4.0]], scales=0.0, opacity=o.double(), colors=col)
    out = render(backend, dtype, s, sc)
    assert out.ex["means2d"][0].tolist() == [20.0, 15.0]
    bg = bg_image(s, dtype)
    others = torch.ones(31, 41, dtype=torch.bool)
    others[15, 20] = False
    assert torch.equal(out.img[:, others], bg[:, others])   # exp(power) < 1 there
    if side == "below":
        assert torch.equal(out.img, bg)
        assert int(out.ex["n_contrib"].sum()) == 0
    else:
        a = float(o)
        want = col[0] * a + (1 - a) * s.bg.double()
        torch.testing.assert_close(out.img[:, 15, 20].double(), want, rtol=0,
                                   atol=exact_tol(1))
        assert (out.img[:, 15, 20] != bg[:, 15, 20]).all()
        assert int(out.ex["n_contrib"][15, 20]) == 1


def _stop_alpha(n, rel):
    """The alpha whose transmittance after n splats is 1e-4 (1 + rel)."""
    return 1.0 - (T_MIN * (1.0 + rel)) ** (1.0 / n)


STOP_CASES = {
    "half": 0.5,                      # T = 2^-13 = 1.2e-4 blended, 6.1e-5 stops: clear
    "above_1e-3": _stop_alpha(6, 1e-3),   # T_6 = 1.001e-4: the 6th is blended
    "below_1e-3": _stop_alpha(6, -1e-3),  # T_6 = 0.999e-4: the 6th stops the pixel
    "tenth": 0.9,                     # 0.1^4 = 1e-4 up to rounding: a band case
    "capped": 1.0,                    # alpha = 0.99: 0.01^2 = 1e-4 up to rounding
}


@pytest.mark.parametrize("sort_mode", SORT_MODES)
@pytest.mark.parametrize("case", list(STOP_CASES))
@pytest.mark.parametrize("backend,dtype", cases())
def test_transmittance_stop(backend, dtype, case, sort_mode):
    """k Gaussians of opacity a stacked on pixel (20, 15) at the same depth (index order),
    each its own colour. The pixel stops *without* blending the splat that would take T
    below 1e-4, and blends nothing after. Expected in float64 from the dtype's alpha; where
    the product of the (1 - a) lands within 1e-5 (relative) of 1e-4, float rounding may take
    either branch, and either outcome is accepted."""
    o = STOP_CASES[case]
    o_dt = float(torch.tensor(o, dtype=dtype))
    a = min(o_dt, float(torch.tensor(ALPHA_MAX, dtype=dtype)))
    Ts = [(1 - a) ** (i + 1) for i in range(64)]
    k_exact = next(i for i, t in enumerate(Ts) if t < T_MIN)
    band = [i for i, t in enumerate(Ts) if abs(t / T_MIN - 1) < 1e-5]
    candidates = sorted({k_exact} | {i for i in band} | {i + 1 for i in band})
    k = max(candidates) + 3
    cols = torch.stack([torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]),
                        torch.tensor([0.0, 0.0, 1.0])]).double()[torch.arange(k) % 3]
    s = cam(bg=(0.0, 0.0, 0.0), sort_mode=sort_mode)
    sc = scene([[0.0, 0.0, 4.0]] * k, scales=0.0, opacity=o_dt, colors=cols)
    out = render(backend, dtype, s, sc)
    got = out.img[:, 15, 20].double()
    wants = {}
    for K in candidates:
        T = (1 - a) ** K
        wants[K] = (sum(a * (1 - a) ** i * cols[i] for i in range(K)) + T * 0.0, T)
    matches = [K for K, (w, _) in wants.items()
               if float((got - w).abs().max()) <= exact_tol(k)]
    assert matches, f"pixel {got.tolist()} matches none of {wants}"
    K = matches[0]
    assert int(out.ex["n_contrib"][15, 20]) == K
    torch.testing.assert_close(float(out.ex["alpha"][15, 20]), 1 - wants[K][1], rtol=0,
                               atol=exact_tol(k))
    if not band:
        assert K == k_exact
    # had the stopping splat been blended, the pixel would differ by a (1-a)^K, far more
    # than the tolerance: the check above does tell the two rules apart
    assert a * (1 - a) ** K > 2 * exact_tol(k)


# -- determinism ----------------------------------------------------------------------------

@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("sort_mode", SORT_MODES)
def test_backward_is_bitwise_deterministic(sort_mode, exact):
    """graphdeco and gsplat accumulate with float atomics; ours must not vary run to run."""
    g = torch.Generator().manual_seed(9)
    n = 400
    means = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * 1.5
    means[:, 2] += 4.0
    sc = scene(means, scales=torch.exp(torch.randn(n, 3, generator=g, dtype=torch.float64)
                                       * 0.3 - 2.5),
               opacity=torch.rand(n, generator=g, dtype=torch.float64) * 0.999, seed=9)
    sc["rotations"] = torch.randn(n, 4, generator=g, dtype=torch.float64)
    sc["rotations"] /= sc["rotations"].norm(dim=1, keepdim=True)
    s = cam(W=64, H=48, sort_mode=sort_mode, exact_alpha_grad=exact)
    runs = [render("opencl", torch.float32, s, sc, grad=True) for _ in range(2)]
    assert int(runs[0].ex["n_contrib"].max()) > 10  # overlapping
    assert torch.equal(runs[0].img, runs[1].img)
    for k in runs[0].grads:
        assert runs[0].grads[k].abs().sum() > 0, k
        assert torch.equal(runs[0].grads[k], runs[1].grads[k]), k
