"""Bad input gives a clear ValueError/RuntimeError that names the argument, on both backends;
inputs that are merely unusual (non-contiguous) work and change nothing."""

from __future__ import annotations

import dataclasses

import pyopencl
import pytest
import torch

import gavatar_cl
from gavatar_cl import backend as backend_mod
from gavatar_cl import rasterization, rasterize_gaussians
from gavatar_cl.camera import fov_K, settings_from_K
from gavatar_cl.cl.device import Runtime
from gavatar_cl.compat.diff_gaussian_rasterization import (
    GaussianRasterizationSettings,
    GaussianRasterizer,
)

BACKENDS = ["opencl", "torch"]
N = 5
TENSOR_ARGS = ["means3D", "scales", "rotations", "opacities", "colors_precomp", "shs",
               "cov3D_precomp"]
SETTINGS_TENSORS = ["viewmatrix", "projmatrix", "bg", "campos"]


def cam(W=24, H=20, **options):
    return settings_from_K(torch.eye(4), fov_K(W, H, 60.0), W, H, bg=(0.1, 0.2, 0.3),
                           **options)


def inputs(uses: str | None = None, dtype=torch.float32, seed=0) -> dict:
    """Valid arguments for N Gaussians in front of cam(); ``uses`` = "shs" swaps the colours
    for SH (degree 1), "cov3D_precomp" swaps scales + rotations for a covariance."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(N, 3, generator=g) - 0.5) * 0.8
    means[:, 2] += 4.0
    q = torch.randn(N, 4, generator=g)
    args = dict(means3D=means, means2D=None, opacities=torch.rand(N, 1, generator=g) * 0.9,
                shs=None, colors_precomp=torch.rand(N, 3, generator=g),
                scales=torch.rand(N, 3, generator=g) * 0.2 + 0.05,
                rotations=q / q.norm(dim=1, keepdim=True), cov3D_precomp=None)
    if uses == "shs":
        args.update(shs=torch.randn(N, 4, 3, generator=g) * 0.3, colors_precomp=None)
    if uses == "cov3D_precomp":
        a = torch.rand(N, 1, generator=g) * 0.02 + 0.005
        args.update(cov3D_precomp=torch.cat([a, a * 0.1, a * 0.0, a, a * 0.0, a], 1),
                    scales=None, rotations=None)
    return {k: (v.to(dtype) if v is not None else None) for k, v in args.items()}


def call(backend, args=None, settings=None, **overrides):
    a = dict(inputs() if args is None else args)
    a.update(overrides)
    s = settings if settings is not None else cam(sh_degree=1)
    return rasterize_gaussians(settings=s, backend=backend, **a)


def uses(arg: str) -> str | None:
    return arg if arg in ("shs", "cov3D_precomp") else None


# -- shapes ---------------------------------------------------------------------------------

SHAPE_CASES = {
    "means3D_N2": (None, dict(means3D=torch.zeros(N, 2)), "means3D"),
    "means3D_1d": (None, dict(means3D=torch.zeros(N * 3)), "means3D"),
    "scales_N2": (None, dict(scales=torch.ones(N, 2)), "scales"),
    "scales_3d": (None, dict(scales=torch.ones(N, 3, 1)), "scales"),
    "rotations_N3": (None, dict(rotations=torch.ones(N, 3)), "rotations"),
    "opacities_N2": (None, dict(opacities=torch.ones(N, 2) * 0.5), "opacities"),
    "opacities_N11": (None, dict(opacities=torch.ones(N, 1, 1) * 0.5), "opacities"),
    "colors_N4": (None, dict(colors_precomp=torch.ones(N, 4)), "colors_precomp"),
    "shs_2d": ("shs", dict(shs=torch.ones(N, 3)), "shs"),
    "shs_too_few_for_degree": ("shs", dict(shs=torch.ones(N, 3, 3)), "shs"),
    "shs_N_K_4": ("shs", dict(shs=torch.ones(N, 4, 4)), "shs"),
    "cov3D_3x3": ("cov3D_precomp", dict(cov3D_precomp=torch.eye(3).expand(N, 3, 3)),
                  "cov3D_precomp"),
    "cov3D_N5": ("cov3D_precomp", dict(cov3D_precomp=torch.ones(N, 5)), "cov3D_precomp"),
    "means2D_N4": (None, dict(means2D=torch.zeros(N, 4)), "means2D"),
}


@pytest.mark.parametrize("case", list(SHAPE_CASES))
@pytest.mark.parametrize("backend", BACKENDS)
def test_wrong_shape(backend, case):
    kind, override, name = SHAPE_CASES[case]
    with pytest.raises(ValueError, match=name):
        call(backend, inputs(kind), **override)


def test_shs_too_few_coefficients_names_the_degree():
    with pytest.raises(ValueError, match=r"shs has 4 coefficients.*sh_degree=2 needs 9"):
        call("opencl", inputs("shs"), settings=cam(sh_degree=2))


# -- dtypes and devices ---------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.int32, torch.bool])
@pytest.mark.parametrize("arg", TENSOR_ARGS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_wrong_dtype(backend, arg, dtype):
    a = inputs(uses(arg))
    a[arg] = a[arg].to(dtype)
    with pytest.raises(ValueError, match=rf"{arg} must be torch\.float32"):
        call(backend, a)


@pytest.mark.parametrize("arg", TENSOR_ARGS)
def test_float64_on_opencl(arg):
    a = inputs(uses(arg))
    a[arg] = a[arg].double()
    with pytest.raises(ValueError, match=rf"{arg} must be torch\.float32, got torch\.float64"):
        call("opencl", a)


def test_float64_everywhere_on_opencl_names_means3D():
    with pytest.raises(ValueError, match=r"means3D must be torch\.float32"):
        call("opencl", inputs(dtype=torch.float64))


@pytest.mark.parametrize("arg", [a for a in TENSOR_ARGS if a != "means3D"])
def test_mixed_dtypes_on_torch(arg):
    """The reference takes float32 or float64, but one of them for every input."""
    a = inputs(uses(arg))
    a[arg] = a[arg].double()
    with pytest.raises(ValueError, match=rf"{arg} is torch\.float64 but means3D is"):
        call("torch", a)
    call("torch", inputs(uses(arg), dtype=torch.float64))  # all float64: fine


@pytest.mark.parametrize("arg", TENSOR_ARGS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_wrong_device(backend, arg):
    a = inputs(uses(arg))
    a[arg] = torch.empty(a[arg].shape, device="meta")
    with pytest.raises(ValueError, match=rf"{arg} (is on meta|is a meta tensor)"):
        call(backend, a)


@pytest.mark.parametrize("backend", BACKENDS)
def test_not_a_tensor(backend):
    with pytest.raises(ValueError, match="opacities must be a torch.Tensor"):
        call(backend, opacities=0.5)
    with pytest.raises(ValueError, match="means3D must be a torch.Tensor"):
        call(backend, means3D=[[0.0, 0.0, 4.0]] * N)
    with pytest.raises(ValueError, match="means2D"):
        call(backend, means2D=[[0.0, 0.0]] * N)


# -- non-contiguous inputs work -------------------------------------------------------------

def strided(t: torch.Tensor) -> torch.Tensor:
    """The same values, every dimension strided by 2 (a leaf, not contiguous)."""
    big = torch.zeros([2 * d for d in t.shape], dtype=t.dtype)
    v = big[tuple(slice(None, None, 2) for _ in t.shape)]
    v.copy_(t)
    assert not v.is_contiguous() and torch.equal(v, t)
    return v


def _render_grads(backend, a, settings):
    a = {k: (v.clone() if v is not None and v.is_contiguous() else v) for k, v in a.items()}
    leaves = {k: v.requires_grad_() for k, v in a.items() if v is not None}
    img, radii, _ = call(backend, a, settings=settings)
    w = torch.rand(img.shape, generator=torch.Generator().manual_seed(1))
    (img * w).sum().backward()
    return img.detach(), radii, {k: v.grad for k, v in leaves.items()}


@pytest.mark.parametrize("arg", TENSOR_ARGS + ["opacities_1d", "viewmatrix", "projmatrix"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_non_contiguous_inputs_work(backend, arg):
    """Non-contiguous tensors render, and differentiate, exactly as their contiguous copy."""
    name = "opacities" if arg == "opacities_1d" else arg
    a = inputs(uses(name))
    if arg == "opacities_1d":
        a["opacities"] = a["opacities"].reshape(N)
    s = cam(sh_degree=1)
    img0, radii0, g0 = _render_grads(backend, a, s)
    b = dict(a)
    if name in SETTINGS_TENSORS:
        s = dataclasses.replace(s, **{name: strided(getattr(s, name))})
    else:
        b[name] = strided(a[name])
    img1, radii1, g1 = _render_grads(backend, b, s)
    assert torch.equal(radii0, radii1) and (radii0 > 0).any()
    assert torch.equal(img0, img1)
    for k in g0:
        assert g1[k] is not None and g1[k].shape == g0[k].shape, k
        assert torch.equal(g0[k], g1[k]), k


# -- NaN and Inf -----------------------------------------------------------------------------

@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")],
                         ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("arg", TENSOR_ARGS + SETTINGS_TENSORS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_nan_and_inf_are_refused(backend, arg, value):
    """gaussian-splatting #781: an Inf scale made a NaN radius that passed every check."""
    a = inputs(uses(arg))
    s = cam(sh_degree=1)
    if arg in SETTINGS_TENSORS:
        t = getattr(s, arg).clone()
        t.view(-1)[1] = value
        s = dataclasses.replace(s, **{arg: t})
    else:
        a[arg] = a[arg].clone()
        a[arg].view(-1)[4] = value
    with pytest.raises(ValueError, match=rf"{arg} contains NaN or Inf"):
        call(backend, a, settings=s)


# -- values ----------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_zero_quaternion(backend):
    q = inputs()["rotations"].clone()
    q[3] = 0.0
    with pytest.raises(ValueError, match=r"rotations\[3\] is the zero quaternion"):
        call(backend, rotations=q)
    q[3] = torch.tensor([0.0, 0.0, 0.0, 1e-30])  # tiny but not zero: a rotation, renders
    call(backend, rotations=q)


@pytest.mark.parametrize("backend", BACKENDS)
def test_zero_quaternion_gsplat_api(backend):
    a = inputs()
    q = a["rotations"].clone()
    q[0] = 0.0
    with pytest.raises(ValueError, match="quats"):
        rasterization(a["means3D"], q, a["scales"], a["opacities"].reshape(-1),
                      a["colors_precomp"], torch.eye(4)[None], fov_K(24, 20, 60.0)[None].float(),
                      24, 20, backend=backend)


@pytest.mark.parametrize("isotropic", [False, True])
@pytest.mark.parametrize("backend", BACKENDS)
def test_negative_scales(backend, isotropic):
    sc = inputs()["scales"].clone()
    if isotropic:
        sc = sc[:, :1].contiguous()
    sc[2, 0] = -1e-3
    with pytest.raises(ValueError, match="scales has negative entries"):
        call(backend, scales=sc)


@pytest.mark.parametrize("value", [-1e-6, 1.0 + 1e-6, 2.0])
@pytest.mark.parametrize("backend", BACKENDS)
def test_opacities_outside_unit_interval(backend, value):
    o = inputs()["opacities"].clone()
    o[1] = value
    with pytest.raises(ValueError, match=r"opacities must lie in \[0, 1\]"):
        call(backend, opacities=o)


@pytest.mark.parametrize("backend", BACKENDS)
def test_opacities_at_the_bounds_are_fine(backend):
    o = inputs()["opacities"].clone()
    o[0], o[1] = 0.0, 1.0
    call(backend, opacities=o)


@pytest.mark.parametrize("backend", BACKENDS)
def test_missing_opacities(backend):
    with pytest.raises(ValueError, match="opacities is required"):
        call(backend, opacities=None)
    call(backend, opacities=None, settings=cam(sh_degree=1, fixed_opacity=0.5))  # fine


@pytest.mark.parametrize("value", [-0.5, 1.5, float("nan")])
@pytest.mark.parametrize("backend", BACKENDS)
def test_fixed_opacity_outside_unit_interval(backend, value):
    with pytest.raises(ValueError, match="fixed_opacity"):
        call(backend, settings=cam(fixed_opacity=value))


@pytest.mark.parametrize("which", ["both", "neither"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_shs_xor_colors(backend, which):
    a = inputs()
    a["shs"] = inputs("shs")["shs"] if which == "both" else None
    if which == "neither":
        a["colors_precomp"] = None
    with pytest.raises(ValueError, match="exactly one of shs and colors_precomp"):
        call(backend, a)


@pytest.mark.parametrize("backend", BACKENDS)
def test_scales_xor_cov3d(backend):
    a = inputs()
    with pytest.raises(ValueError, match="scales.*or cov3D_precomp, not both"):
        call(backend, a, cov3D_precomp=inputs("cov3D_precomp")["cov3D_precomp"])
    with pytest.raises(ValueError, match=r"give scales \(\+rotations\) or cov3D_precomp"):
        call(backend, a, scales=None, rotations=None)
    with pytest.raises(ValueError, match="rotations is required"):
        call(backend, a, rotations=None)


@pytest.mark.parametrize("arg", [a for a in TENSOR_ARGS if a != "means3D"] + ["means2D"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_mismatched_rows(backend, arg):
    a = inputs(uses(arg))
    if arg == "means2D":
        a["means2D"] = torch.zeros(N, 3)
    a[arg] = a[arg][: N - 1].contiguous()
    with pytest.raises(ValueError, match=rf"{arg} has {N - 1} rows but means3D has {N}"):
        call(backend, a)


# -- settings --------------------------------------------------------------------------------

BAD_SETTINGS = [
    ("image_width", 0), ("image_width", -16), ("image_width", 40000), ("image_width", 24.0),
    ("image_height", 0), ("image_height", True), ("tanfovx", 0.0), ("tanfovx", -0.5),
    ("tanfovx", float("nan")), ("tanfovy", 0.0), ("tanfovy", float("inf")),
    ("scale_modifier", 0.0), ("sh_degree", 4), ("sh_degree", -1),
    ("sort_mode", "radix"), ("viewmatrix", torch.eye(3)), ("projmatrix", torch.eye(4)[:3]),
    ("bg", torch.zeros(4)), ("campos", (0.0, 0.0, 0.0)),
]


@pytest.mark.parametrize("field,value", BAD_SETTINGS,
                         ids=[f"{f}={v!r}"[:30] for f, v in BAD_SETTINGS])
@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_settings(backend, field, value):
    s = dataclasses.replace(cam(sh_degree=1), **{field: value})
    with pytest.raises(ValueError, match=rf"raster_settings\.{field}"):
        call(backend, settings=s)


def _compat_settings(**kw):
    s = cam()
    base = dict(image_height=s.image_height, image_width=s.image_width, tanfovx=s.tanfovx,
                tanfovy=s.tanfovy, bg=s.bg, scale_modifier=1.0, viewmatrix=s.viewmatrix,
                projmatrix=s.projmatrix, sh_degree=0, campos=s.campos, prefiltered=False,
                debug=False)
    base.update(kw)
    return GaussianRasterizationSettings(**base)


@pytest.mark.parametrize("kw,match", [
    (dict(antialiasing=True), "antialiasing"),
    (dict(image_width=0), "image_width"),
    (dict(tanfovy=-1.0), "tanfovy"),
    (dict(sh_degree=4), "sh_degree"),
    (dict(bg=torch.tensor([0.0, float("nan"), 0.0])), "bg"),
])
@pytest.mark.parametrize("backend", BACKENDS)
def test_compat_bad_settings(backend, kw, match, monkeypatch):
    monkeypatch.setattr(backend_mod, "_current", backend)
    a = inputs()
    r = GaussianRasterizer(_compat_settings(**kw))
    with pytest.raises(ValueError, match=match):
        r(a["means3D"], torch.zeros(N, 3), a["opacities"], colors_precomp=a["colors_precomp"],
          scales=a["scales"], rotations=a["rotations"])


def test_gsplat_api_bad_cameras():
    a = inputs()
    args = (a["means3D"], a["rotations"], a["scales"], a["opacities"].reshape(-1),
            a["colors_precomp"])
    K = fov_K(24, 20, 60.0)[None].float()
    with pytest.raises(ValueError, match="viewmats"):
        rasterization(*args, torch.eye(4), K, 24, 20, backend="torch")
    with pytest.raises(ValueError, match="Ks"):
        rasterization(*args, torch.eye(4)[None], torch.eye(3).expand(2, 3, 3), 24, 20,
                      backend="torch")
    with pytest.raises(ValueError, match="sh_degree"):
        rasterization(a["means3D"], a["rotations"], a["scales"], a["opacities"].reshape(-1),
                      torch.zeros(N, 4, 3), torch.eye(4)[None], K, 24, 20, backend="torch")


# -- environment -----------------------------------------------------------------------------

class _EmptyPlatform:
    name = "empty"

    def get_devices(self, *args, **kwargs):
        return []


@pytest.mark.parametrize("how", ["no_platform", "no_device", "icd_error"])
def test_no_opencl_platform_says_how_to_install_pocl(monkeypatch, how):
    def raise_icd():
        raise pyopencl.RuntimeError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")

    fake = {"no_platform": lambda: [], "no_device": lambda: [_EmptyPlatform()],
            "icd_error": raise_icd}[how]
    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    monkeypatch.setattr(pyopencl, "get_platforms", fake)
    with pytest.raises(RuntimeError, match="PoCL") as info:
        Runtime()
    msg = str(info.value)
    assert "pip install pocl-binary-distribution" in msg
    assert "set_backend('torch')" in msg  # and the way out without OpenCL


def test_unknown_backend(monkeypatch):
    monkeypatch.setattr(backend_mod, "_current", None)
    monkeypatch.delenv("GAVATAR_BACKEND", raising=False)
    with pytest.raises(ValueError, match=r"set_backend\(name\) must be one of"):
        gavatar_cl.set_backend("cuda")
    assert gavatar_cl.get_backend() == "opencl"  # unchanged by the failed call
    with pytest.raises(ValueError, match="backend must be one of"):
        call("vulkan")
    monkeypatch.setenv("GAVATAR_BACKEND", "metal")
    with pytest.raises(ValueError, match="GAVATAR_BACKEND must be one of"):
        gavatar_cl.get_backend()
    with pytest.raises(ValueError, match="GAVATAR_BACKEND"):
        call(None)
    monkeypatch.setenv("GAVATAR_BACKEND", " Torch ")  # case and spaces are forgiven
    assert gavatar_cl.get_backend() == "torch"
