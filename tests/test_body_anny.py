"""Anny: conversion into a BodyModel, the disk cache, agreement with Anny's own skinning
for random poses (within 1e-5 of the body height), and no network."""

from __future__ import annotations

import socket
import time

import pytest
import torch

pytest.importorskip("anny")

from gavatar_cl.body import anny as A  # noqa: E402
from gavatar_cl.body.kinematics import axis_angle_to_matrix  # noqa: E402

#: The issue's bound: our LBS within 1e-5 of the body height of Anny's skinned vertices.
AGREEMENT = 1e-5


@pytest.fixture(scope="module")
def anny_model():
    return A.create_anny_model()


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("gavatar_cache")


@pytest.fixture(scope="module")
def body(anny_model, cache):
    return A.load_anny(cache=cache, model=anny_model)


def anny_vertices(model, body, rot, trans, phenotype=None):
    params = A.anny_pose_parameters(body.to(torch.float64), rot, trans)
    phen = A.normalize_phenotype(phenotype)
    with torch.no_grad(), A.no_network():
        out = model(pose_parameters=params,
                    phenotype_kwargs={k: phen[k] for k in model.phenotype_labels},
                    pose_parameterization="local-ref")
    return out["vertices"]


def random_pose(b, j, seed, scale=0.5):
    g = torch.Generator().manual_seed(seed)
    aa = torch.randn(b, j, 3, generator=g, dtype=torch.float64) * scale
    trans = torch.randn(b, 3, generator=g, dtype=torch.float64) * 0.3
    return axis_angle_to_matrix(aa), trans


def test_structure(body):
    assert body.name == "anny" and body.num_joints == 104
    assert body.weights_idx.shape == (body.num_vertices, 9)
    assert torch.all(body.weights[:, :-1] >= body.weights[:, 1:])  # dominant first
    assert body.faces.shape[1] == 3 and body.uv_faces.shape == body.faces.shape
    assert body.up_axis == "z" and 1.4 < body.height() < 2.0
    assert body.shape_dirs is not None and body.shape_dirs.shape[:2] == (body.num_vertices, 3)
    assert {"body", "head", "hand.L", "hand.R", "foot.L", "foot.R"} <= set(body.part_names)
    assert body.face_parts.shape == (body.faces.shape[0],)
    assert int(body.face_parts.max()) < len(body.part_names)
    assert body.uv_part_map.dtype == torch.uint8 and body.uv_part_map.shape == (1024, 1024)
    assert body.joint_names[0] == "root" and body.parents[0] == -1


def test_cached_load_is_fast_and_needs_no_anny(body, cache, monkeypatch):
    def boom():
        raise AssertionError("the cached load must not import Anny")

    monkeypatch.setattr(A, "_import_anny", boom)
    t0 = time.perf_counter()
    again = A.load_anny(cache=cache)
    elapsed = time.perf_counter() - t0
    assert elapsed < 2.0, elapsed  # typically ~0.05 s
    assert torch.equal(again.vertices, body.vertices)
    assert torch.equal(again.weights_idx, body.weights_idx)
    assert again.source.endswith(".npz")
    assert not list((cache / "anny").glob("*.tmp"))  # written atomically


@pytest.mark.parametrize("backend,dtype", [("opencl", torch.float32), ("torch", torch.float64)])
def test_agrees_with_anny_skinning(anny_model, body, backend, dtype):
    rot, trans = random_pose(4, body.num_joints, seed=0)
    want = anny_vertices(anny_model, body, rot, trans)
    b = body.to(dtype)
    got = b.pose(rot.to(dtype), translation=trans.to(dtype), backend=backend).vertices
    err = float((got.double() - want).abs().max()) / body.height()
    print(f"Anny agreement ({backend}, {dtype}): max error {err:.2e} of the body height")
    assert err < AGREEMENT


def test_agreement_other_phenotype(anny_model, cache):
    phen = {"height": 0.9, "weight": 0.2, "gender": 0.1, "age": 0.7}
    tall = A.load_anny(phen, cache=cache, model=anny_model)
    assert A.cache_path(phen, cache).is_file()
    assert A.cache_path(phen, cache) != A.cache_path(None, cache)
    rot, trans = random_pose(2, tall.num_joints, seed=1)
    want = anny_vertices(anny_model, tall, rot, trans, phen)
    got = tall.pose(rot.float(), translation=trans.float(), backend="opencl").vertices
    assert float((got.double() - want).abs().max()) / tall.height() < AGREEMENT


def test_shape_space_reproduces_a_phenotype(anny_model, body, cache):
    """Anny's rest shape at another phenotype lies in the converted linear shape space."""
    phen = {"muscle": 0.8}
    other = A.load_anny(phen, cache=cache, model=anny_model, dtype=torch.float64)
    b64 = body.to(torch.float64)
    # Fit the betas to vertices and joints together (Anny's blend shapes are a basis of
    # rest states, so both are reached by one coefficient vector).
    s = torch.cat([b64.shape_dirs.reshape(-1, b64.num_betas),
                   b64.joint_shape_dirs.reshape(-1, b64.num_betas)])
    target = torch.cat([(other.vertices - b64.vertices).reshape(-1),
                        (other.rest_joints - b64.rest_joints).reshape(-1)])
    betas = torch.linalg.lstsq(s, target[:, None]).solution
    verts, joints = b64.shaped(betas.T)
    assert float((verts[0] - other.vertices).abs().max()) < 1e-4
    assert float((joints[0] - other.rest_joints).abs().max()) < 1e-4


@pytest.mark.parametrize("phen,match", [
    ({"heigth": 0.5}, "`phenotype` has unknown keys"),
    ({"age": 1.5}, r"`phenotype\['age'\]` must be in \[0, 1\]"),
    ([0.5], "`phenotype` must be a dict"),
])
def test_bad_phenotype(phen, match, cache):
    with pytest.raises(ValueError, match=match):
        A.load_anny(phen, cache=cache)


def test_broken_cache_is_rebuilt(anny_model, cache):
    phen = {"proportions": 0.3}
    path = A.cache_path(phen, cache)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"truncated")
    with pytest.warns(UserWarning, match="unreadable cache file"):
        b = A.load_anny(phen, cache=cache, model=anny_model)
    assert b.num_joints == 104
    assert A.load_anny(phen, cache=cache).num_joints == 104


def test_network_is_blocked():
    with A.no_network():
        with pytest.raises(A.NetworkBlockedError):
            socket.create_connection(("127.0.0.1", 9), timeout=1)
        with pytest.raises(A.NetworkBlockedError):
            socket.getaddrinfo("localhost", 80)
    assert socket.create_connection is not None and socket.getaddrinfo.__name__ == "getaddrinfo"
    anny_mod = A._import_anny()
    with pytest.raises(A.NetworkBlockedError):
        anny_mod.paths.download_noncommercial_data()
