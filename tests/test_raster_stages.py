"""Each stage of the OpenCL rasterizer against its pure-torch twin (float64), forward and
gradients, on the same inputs -- so a failure names the stage (gsplat's test layout)."""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pytest
import torch

from gavatar_cl.backend import stages
from gavatar_cl.cl import get_runtime
from gavatar_cl.cl.bridge import Transfer
from gavatar_cl.constants import ALPHA_MIN, SPLAT_RECORD
from gavatar_cl.ops import blend as blend_ops
from gavatar_cl.reference import blend as ref_blend
from gavatar_cl.settings import RasterSettings
from tests.helpers import U32, as_dtype, camera, random_scene, tol

CL, REF = stages("opencl"), stages("torch")

PROJ_CASES = {
    "aniso_rgb": dict(),
    "iso_rgb": dict(iso=True),
    "cov3d_rgb": dict(cov=True),
    "axis_rgb": dict(axis=True),  # COV_MODE 3
    "aniso_sh0": dict(sh_degree=0),
    "aniso_sh1": dict(sh_degree=1),
    "aniso_sh2": dict(sh_degree=2),
    "aniso_sh3": dict(sh_degree=3),
    "iso_sh3": dict(iso=True, sh_degree=3),
}


def _proj_inputs(scene):
    return [scene[k] for k in ("means3D", "scales", "rotations", "cov3D_precomp", "shs")]


@pytest.mark.parametrize("case", list(PROJ_CASES))
def test_project_matches_reference(case):
    kw = PROJ_CASES[case]
    settings = camera(sh_degree=kw.get("sh_degree") or 0)
    scene64 = random_scene(n=400, seed=3, **kw)
    scene32 = as_dtype(scene64, torch.float32)
    ins64 = [t.clone().requires_grad_() if t is not None else None for t in _proj_inputs(scene64)]
    ins32 = [t.clone().requires_grad_() if t is not None else None for t in _proj_inputs(scene32)]
    out64 = REF.project(*ins64, settings)
    out32 = CL.project(*ins32, settings)
    m64, c64, d64, r64, t64, rgb64 = out64
    m32, c32, d32, r32, t32, rgb32 = out32
    # Culling and radii are decisions on float values: a ceil() at an integer boundary may
    # flip between float32 and float64; there must be (almost) none.
    assert (r64 > 0).sum() > 100
    flips = (r64 != r32)
    assert int(flips.sum()) <= 1
    keep = (~flips) & (r64 > 0)
    # Projection: ~20 flops deep, relative 64u on pixel positions of size ~W.
    torch.testing.assert_close(m32.double()[keep], m64[keep], rtol=0, atol=64 * U32 * 64)
    torch.testing.assert_close(c32.double()[keep], c64[keep], rtol=256 * U32,
                               atol=256 * U32 * float(c64[keep].detach().abs().max()))
    torch.testing.assert_close(d32.double()[keep], d64[keep], rtol=16 * U32, atol=0)
    assert torch.equal(t32[keep], t64[keep].to(torch.int32))
    if rgb64.numel():
        torch.testing.assert_close(rgb32.double()[keep], rgb64[keep], rtol=0, atol=64 * U32)
    # Gradients: a random linear functional of the differentiable outputs.
    g = torch.Generator().manual_seed(7)
    w = [torch.randn(t.shape, generator=g, dtype=torch.float64) * keep[:, None]
         for t in (m64, c64)]
    loss64 = (m64 * w[0]).sum() + (c64 * w[1]).sum()
    loss32 = (m32 * w[0].float()).sum() + (c32 * w[1].float()).sum()
    if rgb64.numel():
        wr = torch.randn(rgb64.shape, generator=g, dtype=torch.float64) * keep[:, None]
        loss64 = loss64 + (rgb64 * wr).sum()
        loss32 = loss32 + (rgb32 * wr.float()).sum()
    loss64.backward()
    loss32.backward()
    names = ["means3D", "scales", "rotations", "cov3D_precomp", "shs"]
    for name, a, b in zip(names, ins64, ins32, strict=True):
        if a is None:
            continue
        ga, gb = a.grad, b.grad.double()
        scale = float(ga.abs().max())
        assert scale > 0, name
        # The conic's derivatives chain through the 2x2 inverse (condition ~ the splat's
        # anisotropy, up to ~1e3 here): 256u x that condition, relative to the largest.
        torch.testing.assert_close(gb, ga, rtol=0, atol=256 * U32 * 1e3 * scale, msg=name)


@pytest.mark.parametrize("case", list(PROJ_CASES))
def test_project_lanes_give_the_same_bits(case, monkeypatch):
    """project_fwd and project_bwd take 16 Gaussians per work-item on a CPU device and one
    elsewhere, lane by lane the same expressions (kernels/project_math.h): every output and
    gradient bit for bit the same, the partly filled last work-item (n = 403) and culled
    Gaussians included."""
    kw = PROJ_CASES[case]
    settings = camera(sh_degree=kw.get("sh_degree") or 0)
    scene = as_dtype(random_scene(n=403, seed=5, **kw), torch.float32)
    scene["means3D"][::7] = settings.campos.float()  # at the eye: culled (depth < near)
    rt = get_runtime()
    grads, outs = {}, {}
    for cpu in (True, False):
        monkeypatch.setattr(rt, "is_cpu", cpu)
        ins = [t.clone().requires_grad_() if t is not None else None
               for t in _proj_inputs(scene)]
        outs[cpu] = CL.project(*ins, settings)
        m, c, _, radii, _, rgb = outs[cpu]
        g = torch.Generator().manual_seed(11)
        loss = (m * torch.randn(m.shape, generator=g)).sum() \
            + (c * torch.randn(c.shape, generator=g)).sum()
        if rgb.numel():
            loss = loss + (rgb * torch.randn(rgb.shape, generator=g)).sum()
        loss.backward()
        grads[cpu] = [t.grad for t in ins if t is not None]
    assert 0 < int((radii == 0).sum()) < 403  # some culled, most not
    for a, b in zip(outs[True], outs[False], strict=True):
        assert torch.equal(a.detach().view(torch.int32), b.detach().view(torch.int32))
    for a, b in zip(grads[True], grads[False], strict=True):
        assert a.abs().max() > 0
        assert torch.equal(a.view(torch.int32), b.view(torch.int32))


def _packed(means2d, conics, opacities, colors, fixed=None) -> np.ndarray:
    """pack_splats' records [n, REC] for these inputs (kernels/blend_fwd.cl)."""
    rt = get_runtime()
    n = means2d.shape[0]
    with Transfer(rt) as tr:
        buf = blend_ops._pack(tr, means2d, conics, opacities, colors, fixed)
    out = np.empty((n, SPLAT_RECORD.width), np.float32)
    cl.enqueue_copy(rt.queue, out, buf)
    return out


@pytest.mark.parametrize("fixed", [None, 0.7])
def test_pack_splats_records(fixed, monkeypatch):
    """pack_splats takes 16 Gaussians per work-item on a CPU device and one elsewhere
    (lanes.h): the same records bit for bit, a partly filled last work-item (n = 37)
    included; and each record is what the blend's filters need: the inputs copied, DET = a c
    - b^2 in float32, and for the three kinds of splat their reach -- none below ALPHA_MIN
    (or a NaN opacity), every pixel of its tiles for a conic that is not positive definite,
    else bounds around the mean no nearer than the ellipse q = t, t from the opacity."""
    g = torch.Generator().manual_seed(2)
    n = 37
    m2d = torch.rand(n, 2, generator=g) * 40
    a = torch.rand(n, generator=g) * 0.5 + 0.05
    c = torch.rand(n, generator=g) * 0.5 + 0.05
    b = (torch.rand(n, generator=g) - 0.5) * torch.sqrt(a * c)
    con = torch.stack([a, b, c], 1)
    opac = torch.rand(n, generator=g) * 0.9 + 0.05
    col = torch.rand(n, 3, generator=g)
    dim = [3, 20]                       # below ALPHA_MIN, and a NaN opacity
    opac[dim] = torch.tensor([1e-3, float("nan")])
    flat = [5, 21, 36]                  # a <= 0, det < 0, det = 0
    con[flat] = torch.tensor([[-0.1, 0.0, 0.2], [0.1, 0.3, 0.1], [0.2, 0.2, 0.2]])
    rt = get_runtime()
    recs = {}
    for cpu in (True, False):
        monkeypatch.setattr(rt, "is_cpu", cpu)
        recs[cpu] = _packed(m2d, con, opac, col, fixed)
    assert np.array_equal(recs[True].view(np.int32), recs[False].view(np.int32))
    r = {k: recs[True][:, SPLAT_RECORD.offset(k)] for k in
         ("MX", "MY", "A", "B", "C", "O", "T", "YLO", "YHI", "INVA", "DET", "XLO", "XHI")}
    for i, k in enumerate(("COL_R", "COL_G", "COL_B")):
        r[k] = recs[True][:, SPLAT_RECORD.offset("COL") + i]
    o = np.full(n, fixed, np.float32) if fixed is not None else opac.numpy()
    for k, v in (("MX", m2d[:, 0]), ("MY", m2d[:, 1]), ("A", con[:, 0]), ("B", con[:, 1]),
                 ("C", con[:, 2]), ("COL_R", col[:, 0]), ("COL_G", col[:, 1]),
                 ("COL_B", col[:, 2])):
        assert np.array_equal(r[k], v.numpy()), k
    assert np.array_equal(r["O"], o, equal_nan=True)
    ca, cb, cc = (con[:, i].numpy() for i in range(3))
    assert np.array_equal(r["DET"], ca * cc - cb * cb)
    lit = o >= ALPHA_MIN
    if fixed is None:
        assert not lit[dim].any()
    pd = lit & (ca > 0) & (ca * cc - cb * cb > 0)
    assert pd.sum() > n // 2 and (lit & ~pd).sum() == 3
    empty = np.stack([r["T"], r["YLO"], r["YHI"], r["XLO"], r["XHI"], r["INVA"]], 1)
    assert np.array_equal(empty[~lit], np.tile([-1, 1, 0, 1, 0, 0], ((~lit).sum(), 1)))
    # t = 2 log(255 o) 1.01 + 0.01 (float32: a few units in the last place of log)
    t64 = 2 * np.log(255 * o.astype(np.float64)) * 1.01 + 0.01
    np.testing.assert_allclose(r["T"][lit], t64[lit], rtol=8 * U32, atol=8 * U32)
    inf = np.array([-np.inf, np.inf, -np.inf, np.inf, 0], np.float32)
    assert np.array_equal(empty[lit & ~pd][:, 1:], np.tile(inf, ((lit & ~pd).sum(), 1)))
    # the ellipse q <= t spans |dy| <= sqrt(a t / det), |dx| <= sqrt(c t / det); the bounds
    # are whole pixels, one further out each side
    det = (ca * cc - cb * cb).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):   # the lanes outside pd
        hy, hx = np.sqrt(ca * t64 / det), np.sqrt(cc * t64 / det)
    mx, my = m2d[:, 0].numpy().astype(np.float64), m2d[:, 1].numpy().astype(np.float64)
    for k, v in (("YLO", np.floor(my - hy) - 1), ("YHI", np.ceil(my + hy) + 1),
                 ("XLO", np.floor(mx - hx) - 1), ("XHI", np.ceil(mx + hx) + 1)):
        assert np.all(np.abs(r[k][pd] - v[pd]) <= 1), k   # a floor across a rounding
        assert np.all(r[k][pd] == np.round(r[k][pd])), k
    assert np.all(r["YLO"][pd] < my[pd] - hy[pd]) and np.all(r["YHI"][pd] > my[pd] + hy[pd])
    assert np.all(r["XLO"][pd] < mx[pd] - hx[pd]) and np.all(r["XHI"][pd] > mx[pd] + hx[pd])
    assert np.array_equal(r["INVA"][pd], np.float32(1) / ca[pd])


def _binned(settings: RasterSettings, scene, dtype=torch.float64):
    s = as_dtype(scene, dtype)
    out = REF.project(s["means3D"], s["scales"], s["rotations"], s["cov3D_precomp"],
                              s["shs"], settings)
    return out


@pytest.mark.parametrize("sort_mode", ["depth_first", "key64"])
def test_bin_matches_reference(sort_mode):
    settings = camera(W=70, H=37, sort_mode=sort_mode)
    m2d, con, depth, radii, tiles, _ = _binned(settings, random_scene(n=500, seed=5),
                                               torch.float32)
    # identical depths on purpose: ties must keep Gaussian order in both implementations
    depth = depth.clone()
    depth[::7] = depth[3]
    b_ref = REF.bin_gaussians(m2d, radii, depth, tiles, settings)
    b_cl = CL.bin_gaussians(m2d, radii, depth, tiles, settings)
    assert b_cl.num_intersections == b_ref.num_intersections > 500
    for t in range(settings.num_tiles):
        s0, e0 = b_ref.ranges[t].tolist()
        s1, e1 = b_cl.ranges[t].tolist()
        assert e0 - s0 == e1 - s1, t
        assert torch.equal(b_ref.gid[s0:e0], b_cl.gid[s1:e1]), t
    # each Gaussian's slots are its own, contiguous: the backward's reduction relies on it
    for b in (b_ref, b_cl):
        slot_owner = torch.full((b.num_intersections,), -1, dtype=torch.int32)
        slot_owner[b.slots.long()] = b.gid
        expected = torch.full_like(slot_owner, -1)
        for g in torch.nonzero(b.tiles).reshape(-1).tolist():
            off = int(b.slot_offset[g])
            expected[off:off + int(b.tiles[g])] = g
        assert torch.equal(slot_owner, expected)


BLEND_CASES = {
    "opacity": dict(),
    "fixed_opacity": dict(fixed_opacity=0.7),
    "exact_alpha_grad": dict(exact_alpha_grad=True),
    "opaque_capped": dict(fixed_opacity=1.0),
    "opaque_capped_exact": dict(fixed_opacity=1.0, exact_alpha_grad=True),
}


@pytest.mark.parametrize("rows", ["vec", "16", "4", "1"])
@pytest.mark.parametrize("case", list(BLEND_CASES))
def test_blend_matches_reference(case, rows, monkeypatch):
    """Blend forward and every gradient, in every layout: "vec" is the CPU one, 1 the GPU
    one."""
    check_blend(case, rows, monkeypatch)


def check_blend(case, rows, monkeypatch, W=53, H=45, n=350):
    """test_blend_matches_reference on a W x H image of n Gaussians (test_oclgrind.py runs
    smaller ones)."""
    monkeypatch.setenv("GAVATAR_BLEND_ROWS", rows)
    settings = camera(W=W, H=H, **BLEND_CASES[case])
    scene = random_scene(n=n, seed=11, scale=(-2.8, 0.4),
                         opacity=(0.3, 1.0) if "capped" not in case else (0.3, 0.9))
    m2d, con, depth, radii, tiles, _ = _binned(settings, scene)
    binning = REF.bin_gaussians(m2d.float(), radii, depth.float(), tiles, settings)
    colors = scene["colors_precomp"]
    opac = scene["opacities"].reshape(-1)
    bg = settings.bg.double()
    g = torch.Generator().manual_seed(2)
    w_img = torch.randn(3, H, W, generator=g, dtype=torch.float64)
    w_T = torch.randn(H, W, generator=g, dtype=torch.float64)

    def run(backend_stages, dt):
        ins = [t.detach().to(dt).clone().requires_grad_() for t in (m2d, con, opac, colors, bg)]
        img, T, nc = backend_stages.blend(*ins, binning, settings)
        ((img * w_img.to(dt)).sum() + (T * w_T.to(dt)).sum()).backward()
        return img.detach().double(), T.detach().double(), nc, [
            i.grad.double() if i.grad is not None else None for i in ins]

    img64, T64, nc64, g64 = run(REF, torch.float64)
    img32, T32, nc32, g32 = run(CL, torch.float32)
    band, in_band = ref_blend.threshold_band(m2d, con, opac, colors, bg, binning, settings,
                                             rel=1e-4)
    assert float(band.float().mean()) < 0.02, "scene too close to the thresholds to test"
    ok = ~band
    k_max = int(nc64.max())
    assert k_max >= 5
    torch.testing.assert_close(img32[:, ok], img64[:, ok], rtol=0, atol=tol(k_max, 1.0))
    torch.testing.assert_close(T32[ok], T64[ok], rtol=0, atol=tol(k_max, 1.0))
    assert torch.equal(nc32[ok], nc64[ok])
    # Gaussians drawn in a band pixel may see a flipped branch: compare the others.
    assert float(in_band.float().mean()) < 0.1
    names = ["means2d", "conics", "opacities", "colors", "bg"]
    for name, a, b in zip(names, g64, g32, strict=True):
        if name == "opacities" and settings.fixed_opacity is not None:
            assert b is None or not b.any()
            continue
        sel = ~in_band if name != "bg" else slice(None)
        scale = float(a.abs().max())
        assert scale > 0, name
        torch.testing.assert_close(b[sel], a[sel], rtol=0, atol=tol(k_max, scale), msg=name)


@pytest.mark.parametrize("rows", ["vec", "1"])
def test_portable_math_variant(rows, monkeypatch):
    """Kernels built without the clang builtins (what non-PoCL compilers get) pass the same
    stage comparisons."""
    monkeypatch.setitem(get_runtime().base_defines, "CLANG_BUILTINS", 0)
    test_project_matches_reference("aniso_sh3")
    test_blend_matches_reference("opacity", rows, monkeypatch)
