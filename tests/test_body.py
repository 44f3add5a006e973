"""Rotations, forward kinematics against hand-computed chains, weights conversion and the
BodyModel abstraction (validation, shaping, posing)."""

from __future__ import annotations

import math

import pytest
import torch

from gavatar_cl.body import kinematics as K
from gavatar_cl.body.model import BodyModel
from gavatar_cl.body.weights import dense_to_sparse, merge_sparse, sparse_to_dense


def rz(deg: float) -> torch.Tensor:
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0],
                         [0, 0, 1]], dtype=torch.float64)


# -- rotations ------------------------------------------------------------------------------
def test_axis_angle_known_values():
    aa = torch.tensor([[0, 0, math.pi / 2], [0, 0, 0], [math.pi, 0, 0]], dtype=torch.float64)
    r = K.axis_angle_to_matrix(aa)
    assert torch.allclose(r[0], rz(90), atol=1e-12)
    assert torch.allclose(r[1], torch.eye(3, dtype=torch.float64))
    assert torch.allclose(r[2], torch.diag(torch.tensor([1.0, -1, -1], dtype=torch.float64)),
                          atol=1e-12)


def test_axis_angle_smooth_at_zero():
    aa = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    r = K.axis_angle_to_matrix(aa)
    r.sum().backward()
    assert torch.isfinite(aa.grad).all()
    assert torch.autograd.gradcheck(K.axis_angle_to_matrix,
                                    (torch.full((1, 3), 1e-5, dtype=torch.float64,
                                                requires_grad=True),))


def test_rotation_conversions_round_trip():
    g = torch.Generator().manual_seed(0)
    aa = torch.randn(50, 3, generator=g, dtype=torch.float64)
    aa = aa / aa.norm(dim=-1, keepdim=True) * torch.rand(50, 1, generator=g,
                                                         dtype=torch.float64) * 3.0
    r = K.axis_angle_to_matrix(aa)
    assert torch.allclose(K.matrix_to_axis_angle(r), aa, atol=1e-9)
    assert torch.allclose(K.rotation_6d_to_matrix(K.matrix_to_rotation_6d(r)), r, atol=1e-12)
    assert torch.allclose(K.as_rotation_matrices(K.matrix_to_rotation_6d(r)[None]), r[None],
                          atol=1e-12)


def test_as_rotation_matrices_errors():
    with pytest.raises(ValueError, match="`pose` must be axis-angle"):
        K.as_rotation_matrices(torch.zeros(2, 5, 4))
    with pytest.raises(ValueError, match="`pose` contains NaN"):
        K.as_rotation_matrices(torch.full((1, 3, 3), float("nan")))
    with pytest.raises(ValueError, match="`pose` must be rigid"):
        K.as_rotation_matrices(2 * torch.eye(3).repeat(1, 4, 1, 1))
    with pytest.raises(ValueError, match="has 3 joints, the body model has 4"):
        K.as_rotation_matrices(torch.zeros(1, 3, 3), num_joints=4, batch_dims=1)


# -- forward kinematics ---------------------------------------------------------------------
def test_fk_hand_computed_chain():
    """Root at the origin, joint 1 one unit along x, joint 2 one more along x. Root turns
    90 deg about z, joint 1 another 90: joint 1 ends at (0, 1, 0), joint 2 at (-1, 1, 0)."""
    rest = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=torch.float64)
    rot = torch.stack([rz(90), rz(90), torch.eye(3, dtype=torch.float64)])[None]
    fk = K.forward_kinematics(rot, rest, [-1, 0, 1])
    want = torch.tensor([[0.0, 0, 0], [0, 1, 0], [-1, 1, 0]], dtype=torch.float64)
    assert torch.allclose(fk.joints[0], want, atol=1e-12)
    # A point at the rest position of joint 2 moves with joint 2's skinning transform.
    a2 = fk.transforms[0, 2]
    assert torch.allclose(a2[:3, :3] @ rest[2] + a2[:3, 3], want[2], atol=1e-12)
    # World frames: rotations accumulate down the chain.
    assert torch.allclose(fk.world[0, 2, :3, :3], rz(180), atol=1e-12)


def test_fk_translation_and_branching():
    """A Y: root with two children; the translation moves everything; a rotation of one
    branch leaves the other alone."""
    rest = torch.tensor([[0.0, 0, 0], [0, 1, 0], [1, 0, 0], [0, 2, 0]], dtype=torch.float64)
    parents = [-1, 0, 0, 1]
    rot = torch.eye(3, dtype=torch.float64).repeat(1, 4, 1, 1)
    rot[0, 1] = rz(-90)  # joint 1's child at (0, 2) swings to (1, 1)
    t = torch.tensor([[0.0, 0, 5]], dtype=torch.float64)
    fk = K.forward_kinematics(rot, rest, parents, t)
    want = torch.tensor([[0.0, 0, 5], [0, 1, 5], [1, 0, 5], [1, 1, 5]], dtype=torch.float64)
    assert torch.allclose(fk.joints[0], want, atol=1e-12)
    eye = torch.eye(4, dtype=torch.float64)
    assert torch.allclose(fk.transforms[0, 2, :3, :3], eye[:3, :3])


def test_fk_identity_is_identity():
    rest = torch.randn(6, 3, dtype=torch.float64)
    fk = K.forward_kinematics(torch.zeros(2, 6, 3, dtype=torch.float64), rest,
                              [-1, 0, 1, 1, 3, 0])
    assert torch.allclose(fk.transforms, torch.eye(4, dtype=torch.float64).expand(2, 6, 4, 4))


def test_fk_parent_order_free():
    """Parents need not precede children: a permuted tree gives permuted results."""
    g = torch.Generator().manual_seed(1)
    parents = [-1, 0, 1, 2, 1, 4]
    rest = torch.randn(6, 3, generator=g, dtype=torch.float64)
    aa = torch.randn(2, 6, 3, generator=g, dtype=torch.float64)
    perm = [3, 5, 0, 2, 4, 1]  # new index i holds old joint perm[i]
    inv = {old: new for new, old in enumerate(perm)}
    p2 = [-1 if parents[o] < 0 else inv[parents[o]] for o in perm]
    a = K.forward_kinematics(aa, rest, parents)
    b = K.forward_kinematics(aa[:, perm], rest[perm], p2)
    assert torch.allclose(a.transforms[:, perm], b.transforms, atol=1e-12)


def test_fk_gradcheck():
    g = torch.Generator().manual_seed(2)
    rest = torch.randn(4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    aa = (0.5 * torch.randn(1, 4, 3, generator=g, dtype=torch.float64)).requires_grad_()
    tr = torch.randn(1, 3, generator=g, dtype=torch.float64, requires_grad=True)

    def f(aa_, rest_, tr_):
        return K.forward_kinematics(aa_, rest_, [-1, 0, 1, 0], tr_).transforms

    assert torch.autograd.gradcheck(f, (aa, rest, tr))


@pytest.mark.parametrize("parents,match", [
    ([0, 0], "invalid parent"),
    ([1, 0], "no root"),
    ([-1, 2, 1], "not reachable"),
    ([-1, 5], "invalid parent"),
])
def test_bad_trees(parents, match):
    with pytest.raises(ValueError, match=match):
        K.check_parents(parents)


def test_fk_bad_inputs():
    rest = torch.zeros(3, 3)
    with pytest.raises(ValueError, match="`rest_joints` must be"):
        K.forward_kinematics(torch.zeros(1, 3, 3), torch.zeros(4, 3), [-1, 0, 1])
    with pytest.raises(ValueError, match="`translation` must be"):
        K.forward_kinematics(torch.zeros(1, 3, 3), rest, [-1, 0, 1], torch.zeros(2, 3))
    with pytest.raises(ValueError, match="`rotations` contains NaN"):
        K.forward_kinematics(torch.full((1, 3, 3), float("nan")), rest, [-1, 0, 1])


# -- weights --------------------------------------------------------------------------------
def test_dense_to_sparse_round_trip_and_order():
    g = torch.Generator().manual_seed(0)
    dense = torch.zeros(100, 24, dtype=torch.float64)
    for i in range(100):
        j = torch.randperm(24, generator=g)[:4]
        dense[i, j] = torch.rand(4, generator=g, dtype=torch.float64)
    dense /= dense.sum(1, keepdim=True)
    idx, w = dense_to_sparse(dense, 9)
    assert idx.shape == (100, 9) and idx.dtype == torch.long
    assert torch.all(w[:, :-1] >= w[:, 1:])  # dominant first
    assert torch.allclose(sparse_to_dense(idx, w, 24), dense)
    idx4, w4 = dense_to_sparse(dense, 4)
    assert torch.allclose(sparse_to_dense(idx4, w4, 24), dense)
    # Truncation renormalises.
    idx2, w2 = dense_to_sparse(dense, 2)
    assert torch.allclose(w2.sum(1), torch.ones(100, dtype=torch.float64))
    # More slots than joints: zero-weight padding on valid joints.
    idx5, w5 = dense_to_sparse(torch.eye(3, dtype=torch.float64), 5)
    assert idx5.shape == (3, 5) and int(idx5.max()) < 3
    assert torch.equal(w5[:, 0], torch.ones(3, dtype=torch.float64))


def test_dense_to_sparse_errors():
    with pytest.raises(ValueError, match="rows must sum to 1"):
        dense_to_sparse(torch.full((3, 4), 0.3))
    with pytest.raises(ValueError, match="non-negative"):
        dense_to_sparse(torch.tensor([[1.5, -0.5]]))
    with pytest.raises(ValueError, match="NaN"):
        dense_to_sparse(torch.tensor([[float("nan"), 1.0]]))


def test_merge_sparse_sums_to_one():
    g = torch.Generator().manual_seed(0)
    idx = torch.randint(0, 30, (200, 3, 4), generator=g)
    w = torch.rand(200, 3, 4, generator=g, dtype=torch.float64)
    w /= w.sum(-1, keepdim=True)
    c = torch.rand(200, 3, generator=g, dtype=torch.float64)
    c /= c.sum(-1, keepdim=True)
    mi, mw = merge_sparse(idx, w, c, 30, 12, chunk=64)
    dense = sum(sparse_to_dense(idx[:, r], w[:, r] * c[:, r:r + 1], 30) for r in range(3))
    assert torch.allclose(sparse_to_dense(mi, mw, 30), dense)  # 12 slots hold all joints
    assert torch.allclose(mw.sum(1), torch.ones(200, dtype=torch.float64))


# -- BodyModel ------------------------------------------------------------------------------
def tiny_body(dtype=torch.float64, **over) -> BodyModel:
    """Two triangles over a 3-joint chain along x, with one shape and pose blend shape."""
    verts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [1, 1, 0]], dtype=dtype)
    faces = torch.tensor([[0, 1, 3], [1, 2, 3]])
    widx = torch.tensor([[0, 1], [1, 0], [2, 1], [1, 2]])
    w = torch.tensor([[1.0, 0], [0.5, 0.5], [1, 0], [0.7, 0.3]], dtype=dtype)
    kw = dict(
        name="tiny", vertices=verts, faces=faces, weights_idx=widx, weights=w,
        parents=(-1, 0, 1), joint_names=("a", "b", "c"),
        rest_joints=torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=dtype),
        uvs=torch.tensor([[0.0, 0], [0.5, 0], [1, 0], [0.5, 1]], dtype=dtype),
        uv_faces=faces.clone(),
        shape_dirs=torch.ones(4, 3, 1, dtype=dtype) * 0.1,
        joint_regressor=torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]],
                                     dtype=dtype),
    )
    kw.update(over)
    return BodyModel(**kw)


def test_body_pose_matches_manual_lbs():
    body = tiny_body()
    aa = torch.zeros(1, 3, 3, dtype=torch.float64)
    aa[0, 1, 2] = math.pi / 2
    posed = body.pose(aa, backend="torch")
    fk = K.forward_kinematics(aa, body.rest_joints, body.parents)
    for v in range(4):
        m = sum(body.weights[v, i] * fk.transforms[0, body.weights_idx[v, i]] for i in range(2))
        want = m[:3, :3] @ body.vertices[v] + m[:3, 3]
        assert torch.allclose(posed.vertices[0, v], want, atol=1e-12)
    # The OpenCL backend agrees (float32 kernel).
    posed_cl = body.pose(aa, backend="opencl")
    assert torch.allclose(posed_cl.vertices, posed.vertices, atol=1e-5)


def test_body_shape_moves_joints_with_regressor():
    body = tiny_body()
    verts, joints = body.shaped(torch.tensor([[2.0]], dtype=torch.float64))
    assert torch.allclose(verts[0], body.vertices + 0.2)
    assert torch.allclose(joints[0], body.rest_joints + 0.2)
    with pytest.raises(ValueError, match="`betas` has 2 coefficients"):
        body.shaped(torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="`betas` contains NaN"):
        body.shaped(torch.full((1, 1), float("nan"), dtype=torch.float64))


def test_body_pose_errors():
    body = tiny_body()
    with pytest.raises(ValueError, match="`pose` has 2 joints, the body model has 3"):
        body.pose(torch.zeros(1, 2, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="`pose` contains NaN"):
        body.pose(torch.full((1, 3, 3), float("nan"), dtype=torch.float64))


def test_body_to_dtype_and_height():
    body = tiny_body()
    b32 = body.to(torch.float32)
    assert b32.vertices.dtype == torch.float32 and b32.shape_dirs.dtype == torch.float32
    assert b32.faces.dtype == torch.long
    assert body.height() == pytest.approx(1.0)


@pytest.mark.parametrize("over,match", [
    (dict(weights_idx=torch.tensor([[0, 1], [1, 0], [3, 1], [1, 2]])),
     "joint tree disagree on the joint count"),
    (dict(weights=torch.full((4, 2), 0.3, dtype=torch.float64)), "rows summing to 1"),
    (dict(joint_names=("a", "b")), "2 `joint_names` for 3 joints"),
    (dict(rest_joints=torch.zeros(2, 3, dtype=torch.float64)), "`rest_joints` must be"),
    (dict(faces=torch.tensor([[0, 1, 7]])), "`faces` index vertices outside"),
    (dict(joint_regressor=torch.zeros(2, 4, dtype=torch.float64)), "mismatched joint count"),
    (dict(pose_dirs=torch.zeros(4, 3, 9, dtype=torch.float64)), "mismatched joint count"),
    (dict(parents=(-1, 0, 5)), "invalid parent"),
    (dict(uv_faces=torch.tensor([[0, 1, 3]])), "must match `faces`"),
    (dict(vertices=torch.full((4, 3), float("nan"), dtype=torch.float64)), "NaN"),
])
def test_body_validation_names_field(over, match):
    with pytest.raises(ValueError, match=match):
        tiny_body(**over)
