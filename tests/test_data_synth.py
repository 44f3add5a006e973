"""The synthetic default subject: layout, silhouettes, texture lookup, determinism, resume.

A small subject (64x64, a few frames per split) is generated once per module in seconds;
the default one (512x512, 214 frames) is timed by hand (see the report of issue 4).
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from gavatar_cl.app.cli import main
from gavatar_cl.body import load_anny
from gavatar_cl.camera import look_at
from gavatar_cl.data import SPLITS, load_subject, synth
from gavatar_cl.data.raycast import Lighting, render_mesh
from gavatar_cl.data.texture import HAIR, SHIRT, SHOES, SKIN, TROUSERS, classify

SMALL = synth.SynthConfig(size=64, n_train=4, n_test=2, n_novel_pose=4, n_novel_view=3,
                          supersample=2, texture_size=256, seed=3)


@pytest.fixture(scope="module")
def body():
    return load_anny(shape_space=False)


@pytest.fixture(scope="module")
def subject(tmp_path_factory, body):
    return synth.generate(tmp_path_factory.mktemp("subj") / "s", SMALL, progress=False,
                          body=body)


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_counts(subject):
    counts = {"train": 4, "test": 2, "novel_pose": 4, "novel_view": 3}
    files = _files(subject)
    assert {"metadata.json", "texture.png"} <= set(files)
    for split, n in counts.items():
        names = [f"{i:05d}.png" for i in range(n)]
        assert sorted(f for f in files if f.startswith(f"{split}/images/")) == [
            f"{split}/images/{x}" for x in names]
        assert sorted(f for f in files if f.startswith(f"{split}/masks/")) == [
            f"{split}/masks/{x}" for x in names]
        assert f"{split}/cam_parms.npz" in files and f"{split}/body_parms.npz" in files
    assert not [f for f in files if f.rsplit("/", 1)[-1].startswith(".")]  # no temp files
    meta = json.loads(files["metadata.json"])
    assert meta["body_model"]["name"] == "anny" and meta["splits"] == counts
    assert meta["generator"]["options"]["seed"] == 3

    sub = load_subject(subject)
    assert list(sub.splits) == list(SPLITS) and sub.body_model_name == "anny"
    for split, n in counts.items():
        s = sub[split]
        assert len(s) == n and s.image_size == (64, 64)
        assert s.body_pose.shape == (n, 104, 3) and s.trans.shape == (n, 3)
        assert s.intrinsic.shape == (3, 3) and s.extrinsics.shape == (n, 4, 4)
        assert s.images().shape == (n, 64, 64, 3) and s.masks().shape == (n, 64, 64)
    # Static camera for the video splits, an orbit for novel_view.
    for split in ("train", "test", "novel_pose"):
        assert np.array_equal(sub[split].extrinsics[0], sub["train"].extrinsics[-1])
    nv = sub["novel_view"].extrinsics
    assert not np.allclose(nv[0], nv[1]) and np.allclose(nv[0], sub["train"].extrinsics[0],
                                                         atol=1e-6)
    # Test frames continue the training sequence; novel poses move the limbs much more.
    assert not np.allclose(sub["test"].body_pose[0], sub["train"].body_pose[-1])
    spread = {k: np.ptp(sub[k].body_pose[:, 1:], axis=0).max() for k in ("train", "novel_pose")}
    assert spread["novel_pose"] > 3 * spread["train"]
    assert sub.texture().shape == (256, 256, 3)


def _silhouette(verts, faces, K, E, size, scale=8):
    """Coverage [size, size] in [0, 1] of the projected triangles (OpenCV polygon fill of
    an upscaled image, then area averaging): independent of the ray caster."""
    cam = verts @ E[:3, :3].T + E[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    pts = np.rint((uv * scale - 0.5) * 16).astype(np.int32)  # 4 fractional bits
    img = np.zeros((size * scale, size * scale), np.uint8)
    for t in pts[faces]:
        cv2.fillConvexPoly(img, t, 255, cv2.LINE_8, 4)
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA) / 255.0


def test_masks_match_silhouettes_of_the_ground_truth(subject, body):
    sub = load_subject(subject)
    for split in SPLITS:
        s = sub[split]
        out = body.pose(torch.as_tensor(s.body_pose), translation=torch.as_tensor(s.trans),
                        backend="torch")
        for i in (0, len(s) - 1):
            mask = s.mask(i) / 255.0
            ref = _silhouette(out.vertices[i].double().numpy(), body.faces.numpy(),
                              s.intrinsic, s.extrinsics[i], 64)
            inter = ((mask > 0.5) & (ref > 0.5)).sum()
            union = ((mask > 0.5) | (ref > 0.5)).sum()
            assert union > 60 and inter / union > 0.93, (split, i, inter / union)
            assert np.abs(mask - ref).mean() < 0.02
            img = s.image(i)
            assert (img[mask == 0] == 255).all()  # white background
            assert (img[mask == 1].min(-1) < 250).mean() > 0.9  # the person is not white


def test_rendered_pixels_show_the_texture_at_their_uv():
    """A camera-facing quad with UV [0, 1]^2 and a 2x2-colour texture: every pixel inside
    shows the colour of the texel its UV falls in; outside, white with a zero mask."""
    h = 0.975  # edges at 9.75 pixels from the centre: partly covered pixels
    v = h * np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64)
    tex = np.zeros((8, 8, 3), np.uint8)
    colours = {(0, 0): (200, 30, 40), (0, 1): (20, 180, 60), (1, 0): (10, 40, 220),
               (1, 1): (240, 200, 10)}  # (row half, column half) of the texture image
    for (r, c), col in colours.items():
        tex[4 * r:4 * r + 4, 4 * c:4 * c + 4] = col
    K = np.array([[40.0, 0, 32], [0, 40.0, 32], [0, 0, 1]])
    E = look_at((0.0, 0.0, -4.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)).numpy()
    r = render_mesh(v, faces, uvs, faces, tex, K, E, 64, 64, supersample=3, lighting=None)
    # Where each pixel centre's ray meets the plane z = 0, and the UV there.
    ys, xs = np.mgrid[0:64, 0:64] + 0.5
    d = np.stack([(xs - 32) / 40, (ys - 32) / 40, np.ones_like(xs)], -1) @ E[:3, :3]
    hit = np.array([0.0, 0.0, -4.0]) + d * (4.0 / d[..., 2:])
    u, vv = (hit[..., 0] / h + 1) / 2, (hit[..., 1] / h + 1) / 2
    # Pixels well inside one quadrant (a pixel is 0.05 in UV; bilinear reach 1/16).
    inside = ((np.abs(u - 0.5) > 0.15) & (np.abs(vv - 0.5) > 0.15)
              & (np.minimum(u, vv) > 0.1) & (np.maximum(u, vv) < 0.9))
    assert inside.sum() > 80
    for y, x in zip(*np.nonzero(inside), strict=True):
        quad = (int(vv[y, x] < 0.5), int(u[y, x] >= 0.5))  # texture row 0 is v = 1
        assert tuple(r.image[y, x]) == colours[quad] and r.mask[y, x] == 255
    assert tuple(r.image[5, 5]) == (255, 255, 255) and r.mask[5, 5] == 0
    assert r.mask[32, 22] == round(255 * 6 / 9)  # 2 of 3 sample columns inside
    assert r.mask.sum() / 255 == pytest.approx(19.5 ** 2, rel=0.03)
    # Lit from the camera's side onto the facing quad: ambient + diffuse, exactly.
    lit = render_mesh(v, faces, uvs, faces, tex, K, E, 64, 64, supersample=1,
                      lighting=Lighting(direction=(0, 0, -1), ambient=0.3, diffuse=0.5))
    y, x = np.argwhere(inside)[0]
    assert np.abs(lit.image[y, x] - 0.8 * r.image[y, x].astype(float)).max() <= 0.5


def test_texture_regions_follow_the_body(body):
    smp, region = classify(body, 256)
    p = smp.points.double().numpy()
    j = {n: body.rest_joints[i].double().numpy() for i, n in enumerate(body.joint_names)}

    def at(point):
        return region[np.argmin(np.linalg.norm(p - point, axis=1))]

    top = p[np.argmax(p[:, 2])]
    assert at(top) == HAIR
    chest = j["spine01"] + np.array([0, -0.15, 0])
    assert at(chest) == SHIRT
    assert at(j["lowerleg01.L"] + np.array([0, -0.08, 0])) == TROUSERS
    assert at(p[np.argmin(p[:, 2])]) == SHOES
    assert at(j["wrist.R"]) == SKIN
    counts = np.bincount(region, minlength=8)
    assert (counts[[SKIN, SHIRT, TROUSERS, SHOES, HAIR]] > 100).all()


def test_fixed_seed_is_byte_identical_and_seeds_differ(tmp_path, subject, body):
    again = synth.generate(tmp_path / "again", SMALL, progress=False, body=body)
    assert _files(again) == _files(subject)
    other = synth.SynthConfig(**{**SMALL.__dict__, "seed": 4, "n_novel_pose": 0,
                                 "n_novel_view": 0, "n_test": 0, "n_train": 1})
    o = synth.generate(tmp_path / "other", other, progress=False, body=body)
    assert (o / "texture.png").read_bytes() != (subject / "texture.png").read_bytes()


def test_interrupted_run_resumes_to_the_same_bytes(tmp_path, subject, body, monkeypatch):
    out = tmp_path / "r"
    synth.generate(out, SMALL, progress=False, body=body, max_frames=5)
    assert len(list(out.rglob("images/*.png"))) == 5
    # Simulate a crash in the middle of writing a file: only a hidden temp file remains.
    (out / "test" / "images" / ".00001.png.123.tmp").write_bytes(b"partial")
    calls = []
    real = synth.render_mesh
    monkeypatch.setattr(synth, "render_mesh", lambda *a, **k: calls.append(1) or real(*a, **k))
    synth.generate(out, SMALL, progress=False, body=body)
    assert len(calls) == 13 - 5  # only the missing frames were rendered
    (out / "test" / "images" / ".00001.png.123.tmp").unlink()
    assert _files(out) == _files(subject)
    load_subject(out)


def test_other_options_into_the_same_folder_are_refused(tmp_path, subject, body):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(subject, out)
    bigger = synth.SynthConfig(**{**SMALL.__dict__, "size": 80})
    with pytest.raises(synth.SynthError, match="other options"):
        synth.generate(out, bigger, progress=False, body=body)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(synth.SynthError, match="not empty"):
        synth.generate(tmp_path / "busy", SMALL, progress=False, body=body)


def test_cli(tmp_path, capsys):
    out = tmp_path / "cli"
    args = ["synth", "--out", str(out), "--size", "32", "--train", "2", "--test", "1",
            "--novel-pose", "2", "--novel-view", "1", "--motions", "squat", "--seed", "1",
            "--supersample", "1", "--quiet"]
    assert main(args) == 0
    sub = load_subject(out)
    assert [len(s) for s in sub.splits.values()] == [2, 1, 2, 1]
    assert main(args) == 0  # resumes: nothing left to do
    assert main([*args[:-1], "--motions", "dance", "--quiet"]) == 2
    assert "unknown motions" in capsys.readouterr().err
