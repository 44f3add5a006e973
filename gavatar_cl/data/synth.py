"""The default subject: a synthetic monocular video of a clothed-looking Anny, with truth.

:func:`generate` builds the subject described in :mod:`gavatar_cl.data.dataset` (the
on-disk layout): Anny at a phenotype, a texture painted from its body-part segmentation
(:mod:`~gavatar_cl.data.texture`), the motions of :mod:`~gavatar_cl.data.motions` with the
feet kept on the floor, and images rendered by ray casting (:mod:`~gavatar_cl.data.raycast`)
from a static camera (the novel-view split orbits it around the subject).

Re-running with the same options skips frames already on disk (each file is written
atomically, so a frame on disk is complete); running with other options into a folder that
holds a subject refuses, rather than mixing two subjects. The output depends only on the
options: a fixed seed gives byte-identical files.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import gavatar_cl
from gavatar_cl.body import load_anny
from gavatar_cl.camera import fov_K, look_at
from gavatar_cl.data import io, motions
from gavatar_cl.data.dataset import FORMAT, FORMAT_VERSION, POSE_FILE, SPLITS, frame_name
from gavatar_cl.data.raycast import Lighting, render_mesh
from gavatar_cl.data.texture import paint_texture

#: Camera: distance (m) from the subject's vertical axis, height of the optical axis above
#: the floor (m), horizontal field of view (degrees).
CAMERA_DISTANCE = 3.1
CAMERA_HEIGHT = 0.97
CAMERA_FOV = 40.0
LIGHTING = Lighting()


class SynthError(RuntimeError):
    """The output folder cannot take this subject (e.g. it holds one made otherwise)."""


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """Options of the synthetic subject (all of them recorded in ``metadata.json``)."""

    size: int = 512  #: image width and height (pixels)
    n_train: int = 100  #: frames of the turning sequence used for training
    n_test: int = 30  #: later frames of the same sequence
    n_novel_pose: int = 60
    n_novel_view: int = 24
    motions: tuple[str, ...] = motions.NOVEL_MOTIONS  #: novel-pose motions, in order
    seed: int = 0
    supersample: int = 3  #: samples per pixel along each axis (anti-aliasing)
    texture_size: int = 1024
    phenotype: tuple[tuple[str, float], ...] = ()  #: Anny phenotype overrides

    def __post_init__(self):
        if not 16 <= self.size <= 4096:
            raise ValueError(f"size must be in [16, 4096], got {self.size}")
        for name in ("n_train", "n_test", "n_novel_pose", "n_novel_view"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        if self.n_train < 1:
            raise ValueError("n_train must be >= 1")
        if not 1 <= self.supersample <= 8:
            raise ValueError("supersample must be in [1, 8]")
        unknown = [m for m in self.motions if m not in motions.NOVEL_MOTIONS]
        if unknown or (self.n_novel_pose and not self.motions):
            raise ValueError(f"unknown motions {unknown}; known: {list(motions.NOVEL_MOTIONS)}")

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["motions"] = list(self.motions)
        d["phenotype"] = dict(self.phenotype)
        return d


def camera(size: int, floor: float, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(K [3, 3], world-to-camera [4, 4]) of the camera looking at the subject from the
    front (-Y), turned by ``yaw`` radians about the vertical axis through the subject."""
    h = floor + CAMERA_HEIGHT
    eye = (CAMERA_DISTANCE * math.sin(yaw), -CAMERA_DISTANCE * math.cos(yaw), h)
    E = look_at(eye, (0.0, 0.0, h), up=(0.0, 0.0, 1.0)).numpy()
    K = fov_K(size, size, CAMERA_FOV).numpy()
    return K, E


def _splits(cfg: SynthConfig, rig: motions.Rig) -> dict[str, tuple[np.ndarray, float]]:
    """Per split: (poses [N, J, 3], camera orbit step in radians: 0 for the static camera)."""
    ss = np.random.SeedSequence(cfg.seed).spawn(2)[1]  # [0] is the texture's
    seq = motions.turn_in_place(rig, cfg.n_train + cfg.n_test, cfg.n_train,
                                np.random.default_rng(ss))
    out = {"train": (seq[:cfg.n_train], 0.0), "test": (seq[cfg.n_train:], 0.0),
           "novel_pose": (motions.novel_poses(rig, cfg.n_novel_pose, cfg.motions), 0.0),
           "novel_view": (motions.a_pose(rig, cfg.n_novel_view),
                          2 * math.pi / max(cfg.n_novel_view, 1))}
    return {k: out[k] for k in SPLITS if len(out[k][0])}  # empty splits are left out


def _metadata(cfg: SynthConfig, body, counts: dict[str, int]) -> dict:
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "body_model": {"name": "anny", "anny_version": body.extras["anny_version"],
                       "phenotype": body.extras["phenotype"], "up_axis": body.up_axis,
                       "joint_names": list(body.joint_names), "num_betas": 0},
        "pose_file": POSE_FILE,
        "poses": "ground truth",  # the rendered meshes' own poses: nothing to refine
        "image_size": [cfg.size, cfg.size],
        "splits": counts,
        "texture": "texture.png",
        "background": [255, 255, 255],
        "mask": "coverage: 0 background .. 255 fully covered (anti-aliased edges)",
        "floor_height": None,  # filled in by generate
        "lighting": {"direction_to_light": list(LIGHTING.direction),
                     "ambient": LIGHTING.ambient, "diffuse": LIGHTING.diffuse},
        "generator": {"name": "gavatar_cl.data.synth", "gavatar_cl": gavatar_cl.__version__,
                      "options": cfg.to_json()},
    }


def _write_if_changed(path: Path, data: bytes) -> None:
    if not (path.is_file() and path.read_bytes() == data):
        io.write_bytes(path, data)


def generate(out: str | os.PathLike, config: SynthConfig | None = None, *,
             progress: bool = True, body=None, max_frames: int | None = None) -> Path:
    """Generate (or finish generating) the synthetic subject in folder ``out``.

    Args:
        out: the subject folder (created if needed).
        config: the options (default: :class:`SynthConfig`).
        progress: show a progress bar (tqdm, on stderr).
        body: the Anny :class:`BodyModel` for the phenotype (default: :func:`load_anny`).
        max_frames: stop after rendering this many new frames (the rest is left for a later
            run; used to test resuming).
    Returns the folder.
    """
    cfg = config or SynthConfig()
    out = Path(out)
    if body is None:
        body = load_anny(dict(cfg.phenotype) or None, shape_space=False)
    rig = motions.Rig(body)
    splits = _splits(cfg, rig)
    counts = {k: len(v[0]) for k, v in splits.items()}
    floor = motions.rest_floor(body)
    meta = _metadata(cfg, body, counts)
    meta["floor_height"] = floor
    meta_path = out / "metadata.json"
    if meta_path.is_file():
        try:
            old = json.loads(meta_path.read_text())
        except (OSError, ValueError):
            old = None
        if old != json.loads(json.dumps(meta)):
            raise SynthError(f"{out} holds a subject made with other options or another "
                             f"version ({meta_path}); choose another --out or delete it")
    elif out.exists() and any(out.iterdir()):
        raise SynthError(f"{out} is not empty and holds no subject: choose an empty folder")
    out.mkdir(parents=True, exist_ok=True)
    # Written first, so that an interrupted run is recognised (and resumed) by the next one.
    _write_if_changed(meta_path, (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode())

    tex_seed = int(np.random.SeedSequence(cfg.seed).spawn(2)[0].generate_state(1)[0])
    texture = paint_texture(body, cfg.texture_size, seed=tex_seed)
    _write_if_changed(out / "texture.png", io.png_bytes(texture))

    faces = body.faces.numpy()
    uvs, uv_faces = body.uvs.double().numpy(), body.uv_faces.numpy()
    jobs = []
    for name, (pose, orbit) in splits.items():
        n = len(pose)
        pose32 = torch.as_tensor(pose, dtype=torch.float32)  # the stored truth is float32
        trans, verts = motions.ground(body, pose32, floor)
        trans32 = trans.float()
        verts = verts - trans[:, None] + trans32[:, None]
        K, E0 = camera(cfg.size, floor)
        if orbit:
            E = np.stack([camera(cfg.size, floor, yaw=orbit * i)[1] for i in range(n)])
        else:
            E = E0
        d = out / name
        _write_if_changed(d / "cam_parms.npz", io.npz_bytes(
            {"intrinsic": K.astype(np.float32), "extrinsic": E.astype(np.float32)}))
        _write_if_changed(d / POSE_FILE, io.npz_bytes({
            "body_pose": pose32.reshape(n, -1).numpy(), "trans": trans32.numpy(),
            "beta": np.zeros((1, 0), np.float32)}))
        for i in range(n):
            fn = frame_name(i)
            if (d / "images" / fn).is_file() and (d / "masks" / fn).is_file():
                continue
            Ei = E[i] if E.ndim == 3 else E
            jobs.append((d, fn, verts[i], K.astype(np.float32).astype(np.float64),
                         Ei.astype(np.float32).astype(np.float64)))
    total = sum(counts.values())
    bar = tqdm(total=total, initial=total - len(jobs), unit="frame", disable=not progress,
               desc="gavatar synth", dynamic_ncols=True)
    try:
        for k, (d, fn, v, K, E) in enumerate(jobs):
            if max_frames is not None and k >= max_frames:
                break
            r = render_mesh(v.double().numpy(), faces, uvs, uv_faces, texture, K, E,
                            cfg.size, cfg.size, supersample=cfg.supersample, lighting=LIGHTING)
            io.write_png(d / "images" / fn, r.image)
            io.write_png(d / "masks" / fn, r.mask)
            bar.update(1)
    finally:
        bar.close()
    return out
