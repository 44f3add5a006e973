"""The 3DGS PLY export: format, round trip against the model, and render equality."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from gavatar_cl.animate import subject_camera
from gavatar_cl.app.cli import add_animate_parsers, run_export
from gavatar_cl.app.export import export_run
from gavatar_cl.camera import settings_from_K
from gavatar_cl.data.motions import load_motion
from gavatar_cl.export import (
    OPAQUE_LOGIT,
    SH_C0,
    PlyError,
    decode_gaussians,
    property_names,
    read_ply,
    write_ply,
)
from gavatar_cl.rendering import rasterize_gaussians
from gavatar_cl.runs import load_run
from tests.animate_helpers import tiny_run


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return tiny_run(tmp_path_factory)[1]


@pytest.fixture(scope="module")
def loaded(run):
    return load_run(run)


@pytest.fixture(scope="module")
def kick(run, loaded, tmp_path_factory):
    """Frame 2 of a 4-frame kick: the exported PLY, its properties, and the pose."""
    model, _, subject = loaded
    path = tmp_path_factory.mktemp("ply") / "kick.ply"
    res = export_run(run, path, "kick", 2, n_frames=4)
    assert res["gaussians"] == model.num_gaussians and res["stage"] == 1
    pose, trans = load_motion("kick", model.body, 4, floor=subject.metadata["floor_height"])
    return path, read_ply(path), pose[2:3], trans[2:3]


def test_header_is_graphdecos(kick):
    path, props, _, _ = kick
    head = path.read_bytes().split(b"end_header\n")[0].decode().splitlines()
    assert head[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 2558"]
    names = property_names(3)
    assert head[3:] == [f"property float {n}" for n in names]
    assert len(names) == 62 and list(props) == names  # 45 f_rest: graphdeco's degree 3
    assert path.stat().st_size == len("\n".join(head) + "\nend_header\n") + 2558 * 62 * 4
    assert not any(props[f"f_rest_{i}"].any() for i in range(45))
    assert not (props["nx"].any() or props["ny"].any() or props["nz"].any())


def test_round_trip_matches_the_model(kick, loaded):
    _, props, pose, trans = kick
    model = loaded[0]
    with torch.no_grad():
        p = model.posed(pose, trans, backend="opencl")
    g = decode_gaussians(props)
    # Positions are float32 in and out: bit-equal.
    np.testing.assert_array_equal(g["means"], p.means[0].numpy())
    # rgb -> (rgb - 0.5) / C0 -> 0.5 + C0 dc: a few float32 roundings of values <= 1.8.
    np.testing.assert_allclose(g["colors"], p.decoded.colors[0].numpy(), rtol=0, atol=1e-6)
    # Isotropic -> three equal log scales; exp(float32(log s)) is off by |log s| u + u
    # relative (|log s| < 10 here), so 1e-6.
    s = p.decoded.scales[0].numpy()
    for i in range(3):
        np.testing.assert_allclose(g["scales"][:, i], s[:, 0], rtol=1e-6)
    np.testing.assert_array_equal(props["scale_0"], props["scale_2"])
    assert (props["opacity"] == OPAQUE_LOGIT).all()
    assert g["opacities"].min() >= 0.999 and (1 / (1 + np.exp(-np.float64(18)))) >= 0.999
    np.testing.assert_array_equal(g["rotations"], np.tile([1, 0, 0, 0], (len(s), 1)))


@pytest.mark.parametrize("backend", ["opencl", "torch"])
def test_render_of_ply_equals_avatar_render(kick, loaded, backend):
    """Render the PLY's Gaussians as a 3DGS viewer would (degree-0 SH, exp scales, identity
    rotations, sigmoid opacity) and compare with the avatar's own render.

    Tolerance: the means are bit-equal and float32 sigmoid(18) is exactly 1, so the only
    differences are the colours (<= 2 u = 1.2e-7 after the SH round trip) and the scales
    (relative error e <= 5e-7, see above). A scale error e changes the conic by 2e and the
    exponent |power| <= ln 255 < 5.6 by the same fraction, so each alpha by <= 5.6 * 2e
    ~ 5.6e-6 relative. A pixel's colour C = sum c_i a_i T_i + T bg moves by at most
    sum_i T_i |c_i - C_behind_i| da_i <= sum_i T_i a_i (5.6e-6) <= 5.6e-6 (the weights sum
    to <= 1 and colours lie in [0, 1]); float32 blending noise of both renders adds
    ~(K + 128) u ~ 1e-5 at worst. Hence atol 2e-5. (Not covered: a Gaussian whose alpha
    sits within 5.6e-6 of the 1/255 cut-off, or whose 3-sigma radius within 1e-6 of an
    integer, could differ by ~1/255 at a pixel; this fixed scene has none -- measured max
    difference 2.4e-7 on OpenCL, 4.8e-7 on torch.)"""
    _, props, pose, trans = kick
    model, _, subject = loaded
    K, E = subject_camera(subject, 64)
    with torch.no_grad():
        ours = model.render(None, K, E, 64, 64, pose=pose, trans=trans, backend=backend,
                            bg=(1.0, 1.0, 1.0)).images[0]
    g = {k: torch.from_numpy(v) for k, v in decode_gaussians(props).items()}
    st = settings_from_K(E, K, 64, 64, bg=(1.0, 1.0, 1.0), sh_degree=0)
    img, _, _ = rasterize_gaussians(g["means"], None, g["opacities"][:, None], g["shs"], None,
                                    g["scales"], g["rotations"], None, st, backend=backend)
    assert (ours < 0.9).any()  # the avatar is in the picture
    torch.testing.assert_close(img, ours, rtol=0, atol=2e-5)


def test_canonical_export(run, loaded, tmp_path):
    model = loaded[0]
    res = export_run(run, tmp_path / "c.ply", sh_degree=0)
    assert res["frame"] is None
    props = read_ply(tmp_path / "c.ply")
    assert list(props) == property_names(0) and len(props) == 17
    with torch.no_grad():
        dec = model.decode()
    np.testing.assert_array_equal(decode_gaussians(props)["means"],
                                  (model.canonical_points + dec.offsets[0]).numpy())


def test_learned_opacity_and_rotation_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    m = 5
    means = rng.normal(size=(m, 3)).astype(np.float32)
    colors = rng.uniform(size=(m, 3))
    scales = rng.uniform(0.01, 0.1, size=(m, 3))
    q = rng.normal(size=(m, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    op = np.array([0.01, 0.3, 0.5, 0.999, 1.0])
    write_ply(tmp_path / "g.ply", means, colors, scales, q, op)
    g = decode_gaussians(read_ply(tmp_path / "g.ply"))
    np.testing.assert_allclose(g["opacities"], op, rtol=1e-6)  # 1.0 -> logit 18 -> 1.0
    np.testing.assert_allclose(g["rotations"], q, atol=1e-6)
    np.testing.assert_allclose(g["scales"], scales, rtol=1e-6)
    np.testing.assert_allclose(g["colors"], colors, atol=1e-6)
    np.testing.assert_allclose(read_ply(tmp_path / "g.ply")["f_dc_0"],
                               (colors[:, 0] - 0.5) / SH_C0, rtol=1e-6)
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind


def test_read_ply_refuses_bad_files(tmp_path):
    write_ply(tmp_path / "g.ply", np.zeros((3, 3)), np.zeros((3, 3)), np.ones((3, 1)))
    data = (tmp_path / "g.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-10])
    with pytest.raises(PlyError, match="truncated"):
        read_ply(tmp_path / "t.ply")
    (tmp_path / "a.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(PlyError, match="binary PLY only"):
        read_ply(tmp_path / "a.ply")
    (tmp_path / "n.ply").write_bytes(b"not a ply")
    with pytest.raises(PlyError, match="not a PLY"):
        read_ply(tmp_path / "n.ply")
    # A big-endian file with an extra leading element and a double property still reads.
    v = np.array([(1.5, 2.0)], dtype=[("x", ">f8"), ("y", ">f4")])
    (tmp_path / "b.ply").write_bytes(
        b"ply\nformat binary_big_endian 1.0\ncomment x\nelement camera 1\nproperty uchar k\n"
        b"element vertex 1\nproperty double x\nproperty float y\nend_header\n\x07"
        + v.tobytes())
    b = read_ply(tmp_path / "b.ply")
    assert list(b) == ["x", "y"] and b["x"].dtype == np.float64
    assert b["x"].tolist() == [1.5] and b["y"].tolist() == [2.0]


def test_cli_export(run, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_animate_parsers(parser.add_subparsers(dest="command"))
    out = tmp_path / "w.ply"
    args = parser.parse_args(["export", str(run), "--out", str(out), "--motion", "walk",
                              "--frame", "1", "--frames", "3"])
    assert run_export(args) == 0
    assert "wrote 2558 Gaussians (walk frame 1, stage 1)" in capsys.readouterr().out
    assert len(read_ply(out)["x"]) == 2558
    args = parser.parse_args(["export", str(run), "--out", str(out), "--motion", "walk",
                              "--frame", "3", "--frames", "3"])
    assert run_export(args) == 2
    assert "frame 3 asked for, the motion has 3 frames" in capsys.readouterr().err
    args = parser.parse_args(["export", str(tmp_path), "--out", str(out)])
    assert run_export(args) == 1
    assert "gavatar export:" in capsys.readouterr().err
