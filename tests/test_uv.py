"""UV rasterisation and sampling: exact coverage on hand-made layouts, brute-force
containment, every valid texel on the surface, interpolated weights summing to 1, and
posed UV position maps."""

from __future__ import annotations

import math

import pytest
import torch

from gavatar_cl import lbs
from gavatar_cl.body.kinematics import axis_angle_to_matrix
from gavatar_cl.body.model import BodyModel
from gavatar_cl.body.uv import posed_position_map, rasterize_uv, sample_uv, to_uv_map
from gavatar_cl.body.weights import dense_to_sparse


def texel_uv(h, w):
    y, x = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return torch.stack(((x + 0.5) / w, 1 - (y + 0.5) / h), -1).double()


def brute_inside(uvs, faces, h, w):
    """[H, W] bool: does any triangle contain the texel centre (independent edge test)."""
    q = texel_uv(h, w).reshape(-1, 1, 2)
    a, b, c = (uvs.double()[faces[:, i]][None] for i in range(3))

    def edge(p0, p1, p):
        return (p1[..., 0] - p0[..., 0]) * (p[..., 1] - p0[..., 1]) - \
               (p1[..., 1] - p0[..., 1]) * (p[..., 0] - p0[..., 0])

    e0, e1, e2 = edge(a, b, q), edge(b, c, q), edge(c, a, q)
    eps = 1e-12
    inside = ((e0 >= -eps) & (e1 >= -eps) & (e2 >= -eps)) | \
             ((e0 <= eps) & (e1 <= eps) & (e2 <= eps))
    area = edge(a, b, c)
    inside &= area.abs() > 1e-15
    return inside.any(1).view(h, w)


def test_full_square_covers_every_texel():
    uvs = torch.tensor([[0.0, 0], [1, 0], [1, 1], [0, 1]])
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    r = rasterize_uv(uvs, faces, (8, 12))
    assert r.valid.all()
    # The diagonal u = v: texels below it (smaller v than u) belong to face 0.
    uv = texel_uv(8, 12)
    assert torch.equal(r.face == 0, uv[..., 0] >= uv[..., 1])
    assert torch.allclose(r.bary.sum(-1), torch.ones(8, 12, dtype=torch.float64))


def test_half_triangle_and_interpolation():
    uvs = torch.tensor([[0.0, 0], [1, 0], [0, 1]])
    faces = torch.tensor([[0, 1, 2]])
    for res in (4, 7, 16):
        r = rasterize_uv(uvs, faces, res)
        assert torch.equal(r.valid, brute_inside(uvs, faces, res, res))
        # Barycentric coordinates reproduce the texel centres' uv.
        uv = (r.bary[..., :, None] * uvs.double()[faces[0]][None, None]).sum(-2)
        assert torch.allclose(uv[r.valid], texel_uv(res, res)[r.valid], atol=1e-12)


def test_overlap_lowest_face_wins_and_degenerate_ignored():
    uvs = torch.tensor([[0.0, 0], [1, 0], [0, 1], [0.5, 0.5]])
    faces = torch.tensor([[0, 1, 2], [0, 1, 2], [0, 3, 3]])
    r = rasterize_uv(uvs, faces, 16)
    assert set(r.face[r.valid].tolist()) == {0}


def test_random_layout_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    uvs = torch.rand(60, 2, generator=g)
    faces = torch.randint(0, 60, (40, 3), generator=g)
    r = rasterize_uv(uvs, faces, (23, 31))
    assert torch.equal(r.valid, brute_inside(uvs, faces, 23, 31))
    f = faces[r.face[r.valid]]
    uv = (r.bary[r.valid][..., None] * uvs.double()[f]).sum(1)
    assert torch.allclose(uv, texel_uv(23, 31)[r.valid], atol=1e-9)
    assert bool((r.bary[r.valid] >= 0).all())


@pytest.mark.parametrize("res,match", [(0, "positive"), ((4, -1), "positive"),
                                       ("big", "int or")])
def test_bad_resolution(res, match):
    with pytest.raises(ValueError, match=match):
        rasterize_uv(torch.zeros(3, 2), torch.tensor([[0, 1, 2]]), res)


def test_bad_layout():
    with pytest.raises(ValueError, match="`uv_faces` index texture coordinates out of range"):
        rasterize_uv(torch.zeros(3, 2), torch.tensor([[0, 1, 3]]), 4)
    with pytest.raises(ValueError, match="`uvs` contains NaN"):
        rasterize_uv(torch.full((3, 2), float("nan")), torch.tensor([[0, 1, 2]]), 4)


def strip_body() -> BodyModel:
    """A 1 x 3 strip of quads along x with joints at x = 0, 1, 2, unwrapped to the UV square."""
    xs = torch.arange(4, dtype=torch.float64)
    verts = torch.cat([torch.stack([xs, torch.zeros(4), torch.zeros(4)], 1),
                       torch.stack([xs, torch.ones(4), torch.zeros(4)], 1)])
    faces = []
    for i in range(3):
        a, b, c, d = i, i + 1, i + 5, i + 4
        faces += [[a, b, c], [a, c, d]]
    faces = torch.tensor(faces)
    uvs = torch.stack([verts[:, 0] / 3, verts[:, 1]], 1)
    w = torch.zeros(8, 3, dtype=torch.float64)
    for v in range(8):
        x = float(verts[v, 0])
        j = min(int(x), 2)
        w[v, j] = 1.0
    wi, ww = dense_to_sparse(w, 2)
    return BodyModel(name="strip", vertices=verts, faces=faces, weights_idx=wi, weights=ww,
                     parents=(-1, 0, 1), joint_names=("a", "b", "c"),
                     rest_joints=torch.tensor([[0.0, 0.5, 0], [1, 0.5, 0], [2, 0.5, 0]],
                                              dtype=torch.float64),
                     uvs=uvs, uv_faces=faces.clone())


def test_strip_samples():
    body = strip_body()
    s = sample_uv(body, (4, 12))
    assert s.mask.all() and s.points.shape == (48, 3)
    # Points: the texel centre mapped back to the strip (x = 3u, y = v).
    uv = texel_uv(4, 12)[s.texels[:, 0], s.texels[:, 1]]
    assert torch.allclose(s.points[:, 0], 3 * uv[:, 0], atol=1e-12)
    assert torch.allclose(s.points[:, 1], uv[:, 1], atol=1e-12)
    assert torch.allclose(s.normals, torch.tensor([0.0, 0, 1], dtype=torch.float64).expand(48, 3))
    assert torch.allclose(s.weights.sum(1), torch.ones(48, dtype=torch.float64))
    assert s.parts is None
    with pytest.raises(ValueError, match="no UV layout"):
        sample_uv(BodyModel(**{**body.__dict__, "uvs": None, "uv_faces": None}), 8)


def test_posed_map_identity_and_gradient():
    body = strip_body()
    s = sample_uv(body, 8)
    canon = posed_position_map(body, s, body.vertices[None])
    assert torch.allclose(canon[0][s.mask], s.points)
    assert torch.equal(canon[0][~s.mask], torch.zeros_like(canon[0][~s.mask]))
    verts = body.vertices[None].clone().requires_grad_()
    posed_position_map(body, s, verts).sum().backward()
    assert torch.isfinite(verts.grad).all() and verts.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="`posed_vertices` must be"):
        posed_position_map(body, s, body.vertices)
    with pytest.raises(ValueError, match="one per valid texel"):
        to_uv_map(s, torch.zeros(3, 2))


# -- on Anny ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def anny_body(tmp_path_factory):
    pytest.importorskip("anny")
    from gavatar_cl.body.anny import load_anny

    return load_anny(cache=tmp_path_factory.mktemp("uv_cache"), dtype=torch.float64)


@pytest.fixture(scope="module")
def anny_samples(anny_body):
    return sample_uv(anny_body, 96)


def test_anny_every_valid_texel_on_the_surface(anny_body, anny_samples):
    s, body = anny_samples, anny_body
    assert s.mask.sum() == s.points.shape[0] > 0
    # On the plane of its triangle, inside it (barycentrics in [0, 1], summing to 1).
    tri = body.vertices[body.faces[s.face]]
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    dist = ((s.points - tri[:, 0]) * n).sum(-1).abs()
    assert float(dist.max()) < 1e-12 * body.height() + 1e-15
    assert bool((s.bary >= 0).all()) and torch.allclose(s.bary.sum(1),
                                                        torch.ones_like(s.bary[:, 0]))
    # The texel's uv is its barycentric point in UV space: the surface point is the one the
    # UV layout maps to that texel.
    uvt = (s.bary[..., None] * body.uvs[body.uv_faces[s.face]]).sum(1)
    want = texel_uv(96, 96)[s.texels[:, 0], s.texels[:, 1]]
    assert torch.allclose(uvt, want, atol=1e-9)
    # Normals are unit and (for a closed outward mesh) mostly agree with the face normals.
    assert torch.allclose(s.normals.norm(dim=-1), torch.ones_like(dist))
    assert float(((s.normals * n).sum(-1) > 0).double().mean()) > 0.95


def test_anny_coverage_matches_uv_area_and_brute_force(anny_body):
    body = anny_body
    r = rasterize_uv(body.uvs, body.uv_faces, 28)
    assert torch.equal(r.valid, brute_inside(body.uvs, body.uv_faces, 28, 28))
    uv = body.uvs[body.uv_faces]
    area = 0.5 * ((uv[:, 1, 0] - uv[:, 0, 0]) * (uv[:, 2, 1] - uv[:, 0, 1])
                  - (uv[:, 2, 0] - uv[:, 0, 0]) * (uv[:, 1, 1] - uv[:, 0, 1])).abs().sum()
    big = rasterize_uv(body.uvs, body.uv_faces, 256)
    assert abs(float(big.valid.double().mean()) - float(area)) < 0.01


def test_anny_weights_and_parts(anny_body, anny_samples):
    s = anny_samples
    assert s.weights_idx.shape[1] == 9
    assert float((s.weights.sum(1) - 1).abs().max()) < 1e-9
    assert bool((s.weights >= 0).all()) and int(s.weights_idx.max()) < anny_body.num_joints
    assert s.parts is not None and set(s.parts.unique().tolist()) > {0, 1}


def test_anny_posed_position_map(anny_body, anny_samples):
    body, s = anny_body, anny_samples
    g = torch.Generator().manual_seed(0)
    aa = torch.randn(2, body.num_joints, 3, generator=g, dtype=torch.float64) * 0.3
    posed = body.pose(axis_angle_to_matrix(aa), backend="torch")
    maps = posed_position_map(body, s, posed.vertices)
    assert maps.shape == (2, 96, 96, 3)
    # Skinning the texel points with their interpolated weights is close to the map (equal
    # where a triangle's vertices share weights; LBS is not linear across a triangle).
    direct = lbs(s.points, s.weights_idx, s.weights, posed.transforms, backend="torch")
    diff = (maps[:, s.mask] - direct).norm(dim=-1)
    assert float(diff.median()) < 1e-3 * body.height()
    assert math.isfinite(float(diff.max()))
