"""The rasterizer's constants and the layouts of the records its kernels write, once.

The lowest layer of the package: it imports nothing from it. Every kernel build receives
these as ``-D`` options (:func:`kernel_defines`, applied by ``cl/program.py``), so the
``.cl`` files and ``kernels/common.h`` name them and never restate them; the Python side
(settings, ops, reference, tests, bench) imports them from here.

Float constants become C literals as ``repr(value) + "f"``: the compiler rounds that decimal
string to float32 once, so a constant written here the way it used to be written in C keeps
its float32 value bit for bit (tests/test_kernel_math.py checks every define against
``numpy.float32`` of the value here).
"""

from __future__ import annotations

from dataclasses import dataclass

# -- the rules of the rasterizer (graphdeco's config.h and auxiliary.h) ---------------------

#: Tiles are 16x16 pixels, as in graphdeco: the tile grid and the key layout depend on it.
TILE = 16
#: Gaussians with view-space z at or below this are culled (graphdeco's near plane).
NEAR_Z = 0.2
#: Added to w before the perspective divide, so w == 0 cannot divide by zero.
W_EPS = 1e-7
#: x/z and y/z are clamped to +-1.3 tan(fov) before the EWA Jacobian (graphdeco's guard
#: against huge covariances of Gaussians far outside the frustum).
FRUSTUM_CLAMP = 1.3
#: Low-pass filter added to the 2D covariance diagonal: every splat covers ~1 pixel.
LOWPASS = 0.3
#: Radius = ceil(SIGMA_EXTENT sigma of the larger eigenvalue), the eigenvalue's
#: discriminant at least MIN_LAMBDA (graphdeco's 3 sigma and 0.1).
SIGMA_EXTENT = 3.0
MIN_LAMBDA = 0.1
#: Radii are capped here (2^30) to stay in int range; the tile rectangle is clamped anyway.
RADIUS_MAX = 1073741824.0
#: Alphas below 1/255 are skipped (they cannot change an 8-bit pixel); alphas are capped at
#: 0.99 so that 1 - alpha >= 0.01 and the backward's T recovery by division stays stable.
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
#: A pixel stops when its transmittance would fall below this (without blending).
T_MIN = 1e-4

# -- the SSIM loss (Wang et al. 2004, as the 3DGS code) --------------------------------------

#: Gaussian window: size and sigma (pixels).
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
#: C1 = (K1 L)^2, C2 = (K2 L)^2 with the dynamic range L = 1.
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2

# -- real spherical harmonics of degrees 0..3, graphdeco's ordering and signs ---------------

#: 1 / (2 sqrt(pi)): the degree-0 basis function (also the PLY f_dc scale).
SH_C0 = 0.28209479177387814
#: sqrt(3) / (2 sqrt(pi)): degree 1 (basis -C1 y, C1 z, -C1 x).
SH_C1 = 0.4886025119029199
#: degree 2: xy, yz, 2zz - xx - yy, xz, xx - yy.
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396)
#: degree 3: y(3xx - yy), xyz, y(4zz - xx - yy), z(2zz - 3xx - 3yy), x(4zz - xx - yy),
#: z(xx - yy), x(xx - 3yy).
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


# -- record layouts ----------------------------------------------------------------------


@dataclass(frozen=True)
class Layout:
    """A fixed-width float record: named fields of one or more slots, in order.

    The kernels see ``<prefix>_<FIELD>`` (the field's first slot), ``<prefix>_<FIELD>_<C>``
    for each named component, and ``<width_name>`` (floats per record); Python indexes
    with :meth:`offset` and :meth:`slice`.
    """

    prefix: str
    width_name: str
    fields: tuple[tuple[str, tuple[str, ...]], ...]  # (field, component names; () = 1 slot)

    @property
    def width(self) -> int:
        return sum(max(len(c), 1) for _, c in self.fields)

    def offset(self, field: str) -> int:
        """The first slot of ``field`` (case-insensitive)."""
        off = 0
        for name, comps in self.fields:
            if name == field.upper():
                return off
            off += max(len(comps), 1)
        raise KeyError(f"{self.prefix} record has no field {field!r}")

    def size(self, field: str) -> int:
        return next(max(len(c), 1) for n, c in self.fields if n == field.upper())

    def slice(self, field: str) -> slice:
        """``field``'s slots, for indexing the record's last axis."""
        o = self.offset(field)
        return slice(o, o + self.size(field))

    def defines(self) -> dict[str, int]:
        out = {self.width_name: self.width}
        for name, comps in self.fields:
            o = self.offset(name)
            out[f"{self.prefix}_{name}"] = o
            for k, c in enumerate(comps):
                out[f"{self.prefix}_{name}_{c}"] = o + k
        return out


#: A splat as the blend reads it (blend_fwd.cl: pack_splats): 16 floats, one cache line, so
#: a tile's walk touches one line per splat. MX, MY: the mean in pixels; A, B, C: the conic;
#: O: opacity; COL: colour; T: the bound on q = a dx^2 + 2 b dx dy + c dy^2 inside which the
#: splat may reach ALPHA_MIN (< 0: reaches no pixel); YLO, YHI and XLO, XHI: the first and
#: last pixel row and column it can reach; INVA: 1 / a, or 0 for a conic that is not
#: positive definite; DET: a c - b^2 (blend_fwd.cl: splat_reach).
SPLAT_RECORD = Layout("R", "REC", (
    ("MX", ()), ("MY", ()), ("A", ()), ("B", ()), ("C", ()), ("O", ()),
    ("COL", ("R", "G", "B")), ("T", ()), ("YLO", ()), ("YHI", ()), ("INVA", ()),
    ("DET", ()), ("XLO", ()), ("XHI", ())))

#: The blend backward's gradient of one splat, per intersection slot (blend_bwd.cl) and per
#: Gaussian after reduce_slots: dL/dmean2d, dL/dconic (a, b, c), dL/dopacity, dL/dcolour.
GRAD_SLOTS = Layout("GSLOT", "NG", (
    ("MEAN2D", ("X", "Y")), ("CONIC", ("A", "B", "C")), ("OPACITY", ()),
    ("COLOR", ("R", "G", "B"))))

#: What blend_bwd sums over the pixels of one splat in one tile before it stores the
#: splat's GRAD_SLOTS. With h = G dL/dalpha at a pixel and (dx, dy) = mean - pixel:
#: H = sum h (dL/dopacity); HX, HY = sum h dx, sum h dy; HXX, HXY, HYY = sum h dx^2,
#: h dx dy, h dy^2; COLOR = sum alpha T dL/dpixel. The splat's conic (a, b, c) and opacity o
#: are the same at every pixel, so they multiply the sums once per splat instead of once per
#: pixel: dL/dmean2d = -o (a HX + b HY, b HX + c HY), dL/dconic = -o (HXX / 2, HXY, HYY / 2).
BWD_MOMENTS = Layout("GM", "NM", (
    ("H", ()), ("HX", ()), ("HY", ()), ("HXX", ()), ("HXY", ()), ("HYY", ()),
    ("COLOR", ("R", "G", "B"))))

#: A point as lbs_backward_joints stages it in local memory (lbs.cl), one per work-item of a
#: tile: G, the incoming gradient dL/dposed; P, the canonical point; DQB, dL/d(blended
#: quaternion) (read only with rotations). Beside it the kernel stages the point's K joint
#: indices, K weights and (with rotations) K quaternion signs: LBS_STAGED.width + 3 K floats
#: of local memory per point.
LBS_STAGED = Layout("LS", "LS_WIDTH", (
    ("G", ("X", "Y", "Z")), ("P", ("X", "Y", "Z")), ("DQB", ("W", "X", "Y", "Z"))))

LAYOUTS = (SPLAT_RECORD, GRAD_SLOTS, BWD_MOMENTS, LBS_STAGED)


# -- the kernels' view ---------------------------------------------------------------------


def c_literal(value) -> str:
    """``value`` as the C token the kernels see: ints as they are, floats as float32 literals
    (``repr`` + ``f``, negative ones parenthesised so that ``x - C`` stays ``x - (-c)``)."""
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, float):
        text = repr(value) + "f"
        return f"({text})" if value < 0 else text
    return str(int(value))


def kernel_constants() -> dict[str, int | float]:
    """Every shared constant by its kernel name (the layouts' slots included)."""
    out: dict[str, int | float] = {
        "TILE": TILE, "NEAR_Z": NEAR_Z, "W_EPS": W_EPS, "FRUSTUM_CLAMP": FRUSTUM_CLAMP,
        "LOWPASS": LOWPASS, "SIGMA_EXTENT": SIGMA_EXTENT, "MIN_LAMBDA": MIN_LAMBDA,
        "RADIUS_MAX": RADIUS_MAX, "ALPHA_MIN": ALPHA_MIN, "ALPHA_MAX": ALPHA_MAX,
        "T_MIN": T_MIN, "SH_C0": SH_C0, "SH_C1": SH_C1, "SSIM_C1": SSIM_C1,
        "SSIM_C2": SSIM_C2,
    }
    out.update({f"SH_C2_{k}": v for k, v in enumerate(SH_C2)})
    out.update({f"SH_C3_{k}": v for k, v in enumerate(SH_C3)})
    for layout in LAYOUTS:
        out.update(layout.defines())
    return out


def kernel_defines() -> dict[str, str]:
    """The ``-D`` options of every kernel build: name -> C token."""
    return {k: c_literal(v) for k, v in kernel_constants().items()}
