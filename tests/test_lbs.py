"""LBS: OpenCL kernels vs the float64 torch reference, finite differences, determinism,
backend dispatch and bad input.

Error analysis behind the tolerances (float32 kernel on float32 inputs vs the float64
reference on the *same* inputs, so input rounding is not part of the error; u = 2^-24 is the
float32 unit round-off and gamma(n) = n u / (1 - n u) bounds the relative error of an n-term
sum or dot product, Higham's Accuracy and Stability, ch. 3):

* forward: M = sum_k w_k T_k is a K-term sum with sum_k w_k = 1, so |dM| <= gamma(K) max|T|;
  y = M (p, 1) is a 4-term dot product: |dy| <= gamma(K + 4) S with S = max|T| (|p|_1 + 1).
* d/dp = sum_b sum_k w_k R_k^T g: B K 3 terms of size <= max|g|: gamma(3 B K) |g| max|T|.
* d/dw_k = sum_b g . (T_k (p, 1)): B 3 dot products of 4 terms: gamma(12 B) |g| S.
* d/dT_j = sum over the n_j <= N K (point, influence) pairs on joint j of w g (p, 1)^T,
  summed in sub-chunks then across them: whatever the order, |error| <= gamma(N K + 2)
  sum |w g (p, 1)| per entry (the +2 for the products); the absolute sums are computed
  exactly (float64) per entry, so this tolerance is elementwise.
* rotations: the blended quaternion a (K terms) is normalised, which divides its error by
  |a| (>= amin, measured on the data), then multiplied by q (4 terms):
  gamma(K + 8) |q| / amin; gradients get one more 1/amin and the same sums as above.

Every bound is multiplied by SAFETY = 4 for the rounding of the quantities the bound is
stated in (max|T| etc. are computed, not exact) and for rsqrt's few-ulp error on devices.
"""

from __future__ import annotations

import pytest
import torch

import gavatar_cl.ops.lbs as ops_lbs
from gavatar_cl import backend as backend_mod
from gavatar_cl import lbs
from gavatar_cl.body.kinematics import axis_angle_to_matrix
from gavatar_cl.quaternions import matrix_to_quat, quat_mul
from gavatar_cl.reference.lbs import lbs as ref_lbs

U = 2.0**-24
SAFETY = 4.0


def gamma(n: float) -> float:
    return n * U / (1 - n * U)


def make(n=500, k=9, j=24, b=2, seed=0, spread=1.0, dtype=torch.float32):
    """A problem in ``dtype`` (float32 values, so the float64 copy is the same numbers)."""
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(n, 3, generator=g, dtype=torch.float64)
    if k <= j:
        idx = torch.rand(n, j, generator=g).argsort(1)[:, :k].contiguous()
    else:
        idx = torch.randint(0, j, (n, k), generator=g)
    w = torch.rand(n, k, generator=g, dtype=torch.float64).sort(1, descending=True).values
    w = w / w.sum(1, keepdim=True)
    t = torch.eye(4, dtype=torch.float64).repeat(b, j, 1, 1)
    # spread < 1 keeps joint rotations close to each other (well-conditioned blends).
    aa = torch.randn(b * j, 3, generator=g, dtype=torch.float64) * spread
    t[..., :3, :3] = axis_angle_to_matrix(aa).view(b, j, 3, 3)
    t[..., :3, 3] = torch.randn(b, j, 3, generator=g, dtype=torch.float64)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    # Rounded to float32 values first, so the float64 copies hold the same numbers.
    pts, w, t, q = (x.float().to(dtype) for x in (pts, w, t, q))
    return pts, idx, w, t, q


def as64(*xs):
    return [x.double() if x is not None and x.is_floating_point() else x for x in xs]


def run(backend, pts, idx, w, t, q, grads=("p", "w", "t", "q"), gout=None, seed=1):
    p_ = pts.detach().clone().requires_grad_("p" in grads)
    w_ = w.detach().clone().requires_grad_("w" in grads)
    t_ = t.detach().clone().requires_grad_("t" in grads)
    q_ = None if q is None else q.detach().clone().requires_grad_("q" in grads)
    out = lbs(p_, idx, w_, t_, q_, backend=backend)
    outs = out if isinstance(out, tuple) else (out,)
    if gout is None:
        g = torch.Generator().manual_seed(seed)
        gout = [torch.randn(o.shape, generator=g, dtype=torch.float64).to(o.dtype) for o in outs]
    loss = sum((o * go.to(o.dtype)).sum() for o, go in zip(outs, gout, strict=True))
    if loss.requires_grad:
        loss.backward()
    return outs, {"p": p_.grad, "w": w_.grad, "t": t_.grad,
                  "q": None if q_ is None else q_.grad}, gout


def blend_norm_min(idx, w, t) -> float:
    """min |a| over points and frames (the conditioning of the quaternion blend)."""
    jq = matrix_to_quat(t[..., :3, :3].double())
    qg = jq[:, idx]
    s = torch.where((qg * qg[:, :, :1]).sum(-1) < 0, -1.0, 1.0).double()
    a = (w.double()[None, :, :, None] * s[..., None] * qg).sum(2)
    return float(a.norm(dim=-1).min())


def abs_joint_sums(pts, idx, w, t, g):
    """[B, J, 4, 4]: sum over (point, influence) pairs on each joint of |w g (p, 1)^T|."""
    b, j = t.shape[:2]
    pt = torch.cat([pts.double().abs(), torch.ones(len(pts), 1, dtype=torch.float64)], 1)
    terms = w.double()[None, :, :, None, None] * (g.double().abs()[:, :, None, :, None]
                                                  * pt[None, :, None, None, :])  # [B,N,K,3,4]
    out = torch.zeros(b, j, 3, 4, dtype=torch.float64)
    out.index_add_(1, idx.reshape(-1), terms.reshape(b, -1, 3, 4))
    return torch.cat([out, torch.zeros(b, j, 1, 4, dtype=torch.float64)], 2)


def tolerances(pts, idx, w, t, q, gout):
    n, k = idx.shape
    b = t.shape[0]
    tmax = float(t.abs().max())
    pmax = float(pts.abs().max())
    s_ = tmax * (3 * pmax + 1)
    gmax = float(gout[0].abs().max())
    tol = {
        "y": gamma(k + 4) * s_,
        "p": gamma(3 * b * k) * gmax * tmax,
        "w": gamma(12 * b) * gmax * s_,
        "t": gamma(n * k + 2) * abs_joint_sums(pts, idx, w, t, gout[0]),
    }
    if q is not None:
        amin = blend_norm_min(idx, w, t)
        gq = float(gout[1].abs().max())
        tol["r"] = gamma(k + 8) / amin
        tol["q"] = gamma(4 * b + k) * gq / amin
        tol["w"] += gamma(k + 8) * gq * b / amin**2
        # The quaternion part of dT: n K terms of size <= w |dqb|, |dqb| <= |g_r| / amin.
        tol["t"] = tol["t"] + gamma(n * k + k + 8) * n * k * gq / amin**2
    return {key: SAFETY * v for key, v in tol.items()}


CASES = [
    dict(n=700, k=9, j=24, b=2),
    dict(n=300, k=4, j=55, b=1),
    dict(n=257, k=1, j=3, b=3),
    dict(n=100, k=16, j=104, b=2),
    dict(n=64, k=12, j=5, b=1),  # K > J: repeated joints within a point
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: "n{n}-k{k}-j{j}-b{b}".format(**c))
@pytest.mark.parametrize("with_rot", [False, True], ids=["pos", "rot"])
def test_kernel_matches_reference(case, with_rot):
    pts, idx, w, t, q = make(**case, spread=0.6)
    q = q if with_rot else None
    outs, grads, gout = run("opencl", pts, idx, w, t, q)
    routs, rgrads, _ = run("torch", *as64(pts, idx, w, t, q), gout=as64(*gout))
    tol = tolerances(pts, idx, w, t, q, as64(*gout))
    assert outs[0].dtype == torch.float32
    assert (outs[0].double() - routs[0]).abs().max() <= tol["y"]
    if with_rot:
        assert (outs[1].double() - routs[1]).abs().max() <= tol["r"]
    for key in ("p", "w", "t") + (("q",) if with_rot else ()):
        err = (grads[key].double() - rgrads[key]).abs()
        assert bool((err <= tol[key]).all()), (key, float(err.max()))


def test_int32_and_int64_indices_agree():
    pts, idx, w, t, q = make(n=200)
    a = lbs(pts, idx.int(), w, t, backend="opencl")
    b = lbs(pts, idx.long(), w, t, backend="opencl")
    assert torch.equal(a, b)


def test_only_requested_gradients():
    pts, idx, w, t, q = make(n=300)
    full_outs, full, gout = run("opencl", pts, idx, w, t, q)
    for subset in (("t",), ("p",), ("w",), ("q",), ("p", "t"), ("w", "q")):
        _, part, _ = run("opencl", pts, idx, w, t, q, grads=subset, gout=gout)
        for key in ("p", "w", "t", "q"):
            if key in subset:
                assert torch.allclose(part[key], full[key], rtol=1e-6, atol=1e-6), key
            else:
                assert part[key] is None, key


def test_no_grad_forward_only():
    pts, idx, w, t, _ = make(n=100)
    with torch.no_grad():
        y = lbs(pts, idx, w, t, backend="opencl")
    assert not y.requires_grad and y.shape == (2, 100, 3)


def test_float64_inputs_run_in_float32_and_return_float64():
    pts, idx, w, t, q = as64(*make(n=100))
    y, r = lbs(pts, idx, w, t, q, backend="opencl")
    assert y.dtype == r.dtype == torch.float64
    yr, rr = ref_lbs(pts, idx, w, t, q)
    assert (y - yr).abs().max() < 1e-5


def test_3x4_transforms_accepted():
    pts, idx, w, t, _ = make(n=50)
    assert torch.equal(lbs(pts, idx, w, t[..., :3, :], backend="opencl"),
                       lbs(pts, idx, w, t, backend="opencl"))


def test_identity_transforms_leave_points_and_rotations():
    pts, idx, w, _, q = make(n=80, j=7, b=2)
    eye = torch.eye(4).repeat(2, 7, 1, 1)
    y, r = lbs(pts, idx, w, eye, q, backend="opencl")
    assert torch.allclose(y, pts.expand(2, -1, -1), atol=1e-6)
    assert torch.allclose(r, q.expand(2, -1, -1), atol=1e-6)


def test_rotation_of_single_influence_is_joint_rotation():
    """K = 1: the carried rotation is exactly the joint's rotation applied to q."""
    pts, idx, w, t, q = make(n=40, k=1, j=6, b=2)
    _, r = lbs(pts, idx, w, t, q, backend="opencl")
    jq = matrix_to_quat(t[..., :3, :3].double())
    want = quat_mul(jq[:, idx[:, 0]], q.double()[None].expand(2, -1, -1))
    # q and -q are the same rotation: compare up to sign.
    sign = torch.sign((r.double() * want).sum(-1, keepdim=True))
    assert torch.allclose(r.double() * sign, want, atol=1e-6)


def test_empty_points():
    t = torch.eye(4).repeat(2, 3, 1, 1).requires_grad_()
    p = torch.zeros(0, 3, requires_grad=True)
    y = lbs(p, torch.zeros(0, 4, dtype=torch.long), torch.zeros(0, 4), t, backend="opencl")
    assert y.shape == (2, 0, 3)
    y.sum().backward()
    assert torch.equal(t.grad, torch.zeros_like(t))


def test_gradients_bitwise_deterministic():
    # Enough points for many sub-chunks of the joint reduction.
    pts, idx, w, t, q = make(n=40_000, j=104, b=2, seed=3)
    first = None
    for _ in range(3):
        outs, grads, gout = run("opencl", pts, idx, w, t, q)
        if first is None:
            first = (outs, grads)
            continue
        for a, b in zip(outs, first[0], strict=True):
            assert torch.equal(a, b)
        for key in grads:
            assert torch.equal(grads[key], first[1][key]), key


@pytest.mark.parametrize("rows", [2, 4])
def test_multi_row_reduction_layout(monkeypatch, rows):
    """The GPU layout of the joint reduction (several rows per work-group), run here."""
    pts, idx, w, t, q = make(n=3001, j=30, b=2, seed=9)
    _, one_row, gout = run("opencl", pts, idx, w, t, q)
    monkeypatch.setattr(ops_lbs, "_rows_for", lambda rt, nc: rows)
    _, multi, _ = run("opencl", pts, idx, w, t, q, gout=gout)
    _, again, _ = run("opencl", pts, idx, w, t, q, gout=gout)
    assert torch.equal(multi["t"], again["t"])
    assert torch.allclose(multi["t"], one_row["t"], rtol=1e-5, atol=1e-4)
    for key in ("p", "w", "q"):
        assert torch.equal(multi[key], one_row[key])


@pytest.mark.parametrize("with_rot", [False, True])
def test_reference_gradcheck(with_rot):
    """The reference's autograd gradients against central finite differences, float64."""
    pts, idx, w, t, q = as64(*make(n=12, k=3, j=4, b=2, seed=5))
    args = [pts.requires_grad_(), idx, w.requires_grad_(), t.requires_grad_()]
    if with_rot:
        args.append(q.requires_grad_())

    def f(*a):
        return ref_lbs(*a)

    assert torch.autograd.gradcheck(f, tuple(args), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_kernel_gradients_against_finite_differences():
    """The kernel's gradients against float64 central differences of the reference: a check
    of the kernel that does not go through the reference's autograd."""
    pts, idx, w, t, q = make(n=6, k=3, j=4, b=1, seed=7)
    _, grads, gout = run("opencl", pts, idx, w, t, q)
    p64, _, w64, t64, q64 = as64(pts, idx, w, t, q)
    g64 = as64(*gout)

    def loss(p, ww, tt, qq):
        y, r = ref_lbs(p, idx, ww, tt, qq)
        return float((y * g64[0]).sum() + (r * g64[1]).sum())

    h = 1e-6
    for key, x in (("p", p64), ("t", t64), ("q", q64)):
        num = torch.zeros_like(x)
        flat = x.view(-1)
        for i in range(flat.numel()):
            if key == "t" and (i % 16) >= 12:
                continue  # the bottom row is not read
            old = float(flat[i])
            flat[i] = old + h
            lp = loss(p64, w64, t64, q64)
            flat[i] = old - h
            lm = loss(p64, w64, t64, q64)
            flat[i] = old
            num.view(-1)[i] = (lp - lm) / (2 * h)
        assert torch.allclose(grads[key].double(), num, atol=2e-4, rtol=1e-4), key


def test_backend_switch(monkeypatch):
    pts, idx, w, t, _ = make(n=50)
    ref = ref_lbs(pts, idx, w, t)
    monkeypatch.setenv("GAVATAR_BACKEND", "torch")
    monkeypatch.setattr(backend_mod, "_current", None)
    assert torch.equal(lbs(pts, idx, w, t), ref)
    backend_mod.set_backend("opencl")
    try:
        assert torch.allclose(lbs(pts, idx, w, t), ref, atol=1e-5)
    finally:
        monkeypatch.setattr(backend_mod, "_current", None)
    with pytest.raises(ValueError, match="backend"):
        lbs(pts, idx, w, t, backend="cuda")


def _bad_inputs():
    pts, idx, w, t, q = make(n=20, k=4, j=5, b=1)
    nan_pts = pts.clone()
    nan_pts[3, 1] = float("nan")
    inf_t = t.clone()
    inf_t[0, 2, 0, 3] = float("inf")
    bad_idx = idx.clone()
    bad_idx[0, 0] = 5
    neg_idx = idx.clone()
    neg_idx[1, 2] = -1
    unnorm = w.clone()
    unnorm[4] *= 1.5
    neg_w = w.clone()
    neg_w[0, 0], neg_w[0, 1] = -0.2, neg_w[0, 1] + neg_w[0, 0] + 0.2
    proj = t.clone()
    proj[0, 1, 3, 0] = 0.5
    scaled = t.clone()
    scaled[0, 2, :3, :3] *= 1.1
    mirrored = t.clone()
    mirrored[0, 0, :3, 0] *= -1
    nan_q = q.clone()
    nan_q[2, 0] = float("nan")
    ok = dict(points=pts, weights_idx=idx, weights=w, transforms=t, rotations=None)
    cases = [
        ("points", dict(points=pts[:, :2]), r"`points` must have shape \[N, 3\]"),
        ("points", dict(points=pts.long()), "`points` must be floating point"),
        ("points", dict(points=nan_pts), "`points` contains NaN or Inf"),
        ("points", dict(points=pts.tolist()), "`points` must be a torch.Tensor"),
        ("weights_idx", dict(weights_idx=idx[:10]), r"`weights_idx` must have shape \[N, K\]"),
        ("weights_idx", dict(weights_idx=idx.float()), "`weights_idx` must be int32 or int64"),
        ("weights_idx", dict(weights_idx=bad_idx), r"`weights_idx` must index joints in \[0, 5\)"),
        ("weights_idx", dict(weights_idx=neg_idx), "`weights_idx` must index joints"),
        ("weights_idx", dict(weights_idx=torch.zeros(20, 17, dtype=torch.long),
                             weights=torch.full((20, 17), 1 / 17)), "K = 17"),
        ("weights", dict(weights=w[:, :3]), "`weights` must have the shape of `weights_idx`"),
        ("weights", dict(weights=w.double()), "`weights` dtype"),
        ("weights", dict(weights=unnorm), "`weights` rows must sum to 1"),
        ("weights", dict(weights=neg_w), "`weights` must be non-negative"),
        ("transforms", dict(transforms=t[0]), r"`transforms` must have shape \[B, J, 4, 4\]"),
        ("transforms", dict(transforms=t.double()), "`transforms` dtype"),
        ("transforms", dict(transforms=inf_t), "`transforms` contains NaN or Inf"),
        ("transforms", dict(transforms=proj), "`transforms` must be affine"),
        ("transforms", dict(transforms=scaled, rotations=q), "`transforms` must be rigid"),
        ("transforms", dict(transforms=mirrored, rotations=q), "`transforms` must be rigid"),
        ("rotations", dict(rotations=q[:, :3]), r"`rotations` must have shape \[N, 4\]"),
        ("rotations", dict(rotations=nan_q), "`rotations` contains NaN or Inf"),
    ]
    return ok, cases


_OK, _CASES = _bad_inputs()


@pytest.mark.parametrize("backend", ["opencl", "torch"])
@pytest.mark.parametrize("arg,change,match", _CASES,
                         ids=[f"{c[0]}-{i}" for i, c in enumerate(_CASES)])
def test_bad_input_names_the_argument(backend, arg, change, match):
    kw = dict(_OK, **change)
    with pytest.raises(ValueError, match=match):
        lbs(kw["points"], kw["weights_idx"], kw["weights"], kw["transforms"], kw["rotations"],
            backend=backend)


def test_scaled_transforms_are_fine_without_rotations():
    """Rigidity is only assumed where rotations are carried: affine LBS is allowed."""
    pts, idx, w, t, _ = make(n=30)
    t = t.clone()
    t[..., :3, :3] *= 1.5
    assert torch.allclose(lbs(pts, idx, w, t, backend="opencl"), ref_lbs(pts, idx, w, t),
                          atol=1e-5)
