"""The default subject: a synthetic monocular video of a clothed-looking Anny, with truth.

:func:`generate` builds the subject described in :mod:`gavatar_cl.data.dataset` (the
on-disk layout): Anny at a phenotype, a texture painted from its body-part segmentation
(:mod:`~gavatar_cl.data.texture`), the motions of :mod:`~gavatar_cl.data.motions` with the
feet kept on the floor, and images rendered by ray casting (:mod:`~gavatar_cl.data.raycast`)
from a static camera (the novel-view split orbits it around the subject).

The hard subject (``SynthConfig.preset("hard")``, ``gavatar synth --preset hard``) adds
what real footage has, each an option: estimated poses (:mod:`~gavatar_cl.data.pose_errors`;
the truth is stored beside them), loose clothing with pose-dependent shape
(:mod:`~gavatar_cl.data.garments`), a backdrop (:mod:`~gavatar_cl.data.backdrop`), a
segmenter's masks (:mod:`~gavatar_cl.data.mask_errors`) and fine texture. With all of them
off the subject is byte for byte the default one.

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
from gavatar_cl.data import backdrop, io, motions, pose_errors
from gavatar_cl.data.dataset import (
    FORMAT,
    FORMAT_VERSION,
    POSE_FILE,
    SPLITS,
    TRUE_MASK_DIR,
    TRUE_POSE_FILE,
    frame_name,
)
from gavatar_cl.data.garments import Dresser
from gavatar_cl.data.mask_errors import segmenter_mask
from gavatar_cl.data.raycast import Lighting, MeshPart, render_mesh, render_meshes
from gavatar_cl.data.texture import garment_textures, paint_texture

#: Camera: distance (m) from the subject's vertical axis, height of the optical axis above
#: the floor (m), horizontal field of view (degrees).
CAMERA_DISTANCE = 3.1
CAMERA_HEIGHT = 0.97
CAMERA_FOV = 40.0
LIGHTING = Lighting()


GARMENTS = ("none", "skirt")
#: The train/test sequence: the A-pose turn, or the turn while exercising (the hard one).
TRAIN_MOTIONS = ("turn", "exercise")
#: ``--preset hard``: every difficulty of real footage on (the mask error is for 512 pixels
#: and scales with the image size).
HARD = {"pose_error": 4.0, "garment": "skirt", "backdrop": "procedural", "mask_error": 3.0,
        "fine_texture": True, "train_motion": "exercise"}
PRESETS = ("none", "hard")
#: The options of the hard subject and their defaults (off): left out of ``metadata.json``
#: when off, so the default subject stays byte for byte what it was before they existed.
_HARD_DEFAULTS = {"pose_error": 0.0, "garment": "none", "backdrop": "none",
                  "mask_error": 0.0, "fine_texture": False, "train_motion": "turn"}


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
    #: RMS rotation error (degrees) of the stored (estimated) poses; 0: the true poses
    pose_error: float = 0.0
    garment: str = "none"  #: loose clothing: "none" or "skirt" (with a ponytail, wrinkles)
    #: behind the subject: "none" (white), "procedural" (a room) or the path of a PNG
    backdrop: str = "none"
    mask_error: float = 0.0  #: segmenter boundary error (pixels) of the stored masks
    fine_texture: bool = False  #: detail a few texels wide (stripes, checks, marks)
    #: the train/test sequence: "turn" (A-pose) or "exercise" (bending while turning)
    train_motion: str = "turn"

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
        if not (math.isfinite(self.pose_error) and 0 <= self.pose_error <= 30):
            raise ValueError(f"pose_error (--pose-error) must be in [0, 30] degrees, got "
                             f"{self.pose_error}")
        if self.garment not in GARMENTS:
            raise ValueError(f"garment (--garment) must be one of {', '.join(GARMENTS)}, got "
                             f"{self.garment!r}")
        if self.train_motion not in TRAIN_MOTIONS:
            raise ValueError(f"train_motion (--train-motion) must be one of "
                             f"{', '.join(TRAIN_MOTIONS)}, got {self.train_motion!r}")
        if self.backdrop not in ("none", "procedural"):
            if not str(self.backdrop).lower().endswith(".png"):
                raise ValueError(f"backdrop (--backdrop) must be none, procedural or the path "
                                 f"of a .png image, got {self.backdrop!r}")
            if not os.path.isfile(self.backdrop):
                raise ValueError(f"backdrop (--backdrop): {self.backdrop}: no such file")
        if not (math.isfinite(self.mask_error) and 0 <= self.mask_error <= self.size / 8):
            raise ValueError(f"mask_error (--mask-error) must be in [0, {self.size / 8:g}] "
                             f"pixels (an eighth of --size), got {self.mask_error}")

    @classmethod
    def preset(cls, name: str, **options) -> SynthConfig:
        """The options of preset ``name`` ("none": the default subject; "hard": every
        difficulty on, the mask error scaled to ``size``), overridden by ``options``."""
        if name not in PRESETS:
            raise ValueError(f"preset (--preset) must be one of {', '.join(PRESETS)}, got "
                             f"{name!r}")
        base = {}
        if name == "hard":
            base = dict(HARD)
            base["mask_error"] = round(HARD["mask_error"] * options.get("size", cls.size)
                                       / 512, 3)
        return cls(**{**base, **options})

    @property
    def hard(self) -> bool:
        """True when any option of the hard subject is on."""
        return any(getattr(self, k) != v for k, v in _HARD_DEFAULTS.items())

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["motions"] = list(self.motions)
        d["phenotype"] = dict(self.phenotype)
        for k, v in _HARD_DEFAULTS.items():
            if d[k] == v:
                del d[k]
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
    make = motions.turn_and_exercise if cfg.train_motion == "exercise" else \
        motions.turn_in_place
    seq = make(rig, cfg.n_train + cfg.n_test, cfg.n_train, np.random.default_rng(ss))
    out = {"train": (seq[:cfg.n_train], 0.0), "test": (seq[cfg.n_train:], 0.0),
           "novel_pose": (motions.novel_poses(rig, cfg.n_novel_pose, cfg.motions), 0.0),
           "novel_view": (motions.a_pose(rig, cfg.n_novel_view),
                          2 * math.pi / max(cfg.n_novel_view, 1))}
    return {k: out[k] for k in SPLITS if len(out[k][0])}  # empty splits are left out


def _metadata(cfg: SynthConfig, body, counts: dict[str, int]) -> dict:
    meta = {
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
    if cfg.backdrop != "none":
        meta["background"] = ("procedural backdrop (a room)" if cfg.backdrop == "procedural"
                              else "image backdrop") + ", not a colour: see backdrop.png"
        meta["backdrop"] = "backdrop.png"
    if cfg.mask_error > 0:
        meta["mask"] = (f"binary, a segmenter's: boundary errors up to {cfg.mask_error:g} px "
                        f"(dilation and erosion) and holes; the true coverage (0 background "
                        f".. 255 fully covered) is in {TRUE_MASK_DIR}/")
        meta["true_mask_dir"] = TRUE_MASK_DIR
    if cfg.garment != "none":
        meta["garments"] = {"skirt": "skirt_texture.png", "hair": "hair_texture.png",
                            "wrinkles": "elbows and knees, scaled by the bend"}
    return meta


def _write_if_changed(path: Path, data: bytes) -> None:
    if not (path.is_file() and path.read_bytes() == data):
        io.write_bytes(path, data)


def _estimated(cfg: SynthConfig, body, splits, grounded) -> tuple[dict, dict]:
    """(stored poses per split: {split: (pose [N, J, 3] f32, trans [N, 3] f32)}, the
    estimator's phenotype) for ``pose_error``: train and test (one video) get the errors of
    :mod:`~gavatar_cl.data.pose_errors`, the other splits keep the truth."""
    ss = np.random.SeedSequence([cfg.seed, 101])
    rng = np.random.default_rng(ss)
    joints = [list(body.joint_names).index(j) for j in pose_errors.ESTIMATOR_JOINTS]
    video = [k for k in ("train", "test") if k in splits]
    pose = np.concatenate([grounded[k][0].numpy() for k in video])
    trans = np.concatenate([grounded[k][1].numpy() for k in video])
    est_pose, est_trans = pose_errors.estimate(pose, trans, joints, cfg.pose_error, rng)
    phen = pose_errors.estimate_phenotype(body.extras["phenotype"], cfg.pose_error, rng)
    est_body = load_anny(phen, shape_space=False)
    # The estimator fits its own body: its feet on the floor at rest.
    est_trans[:, 2] += motions.rest_floor(body) - motions.rest_floor(est_body)
    out = {k: (v[0].numpy(), v[1].numpy()) for k, v in grounded.items()}
    start = 0
    for k in video:
        n = len(grounded[k][0])
        out[k] = (est_pose[start:start + n].astype(np.float32),
                  est_trans[start:start + n].astype(np.float32))
        start += n
    return out, est_body


def _pose_bytes(pose: np.ndarray, trans: np.ndarray) -> bytes:
    n = len(pose)
    return io.npz_bytes({"body_pose": np.asarray(pose, np.float32).reshape(n, -1),
                         "trans": np.asarray(trans, np.float32),
                         "beta": np.zeros((1, 0), np.float32)})


def subject_parts(dresser: Dresser | None, body, pose: np.ndarray, verts: np.ndarray,
                  transforms: np.ndarray, trans: np.ndarray, textures: dict) -> list[MeshPart]:
    """The meshes of one frame: the body (with wrinkles when dressed), then the skirt and
    the ponytail. ``pose`` [J, 3] and ``verts`` [V, 3] (posed, translated) are the truth,
    ``transforms`` [J, 4, 4] the skinning transforms, ``trans`` [3] the translation."""
    faces = body.faces.numpy()
    uvs, uv_faces = body.uvs.double().numpy(), body.uv_faces.numpy()
    if dresser is None:
        return [MeshPart(verts, faces, uvs, uv_faces, textures["body"])]
    v, shade = dresser.wrinkles(pose, verts)
    sk, hair = dresser.skirt, dresser.hair
    return [MeshPart(v, faces, uvs, uv_faces, textures["body"], shade),
            MeshPart(dresser.pose_skirt(transforms, _joints(transforms, body), trans),
                     sk.faces, sk.uvs, sk.uv_faces, textures["skirt"]),
            MeshPart(dresser.pose_hair(transforms, trans), hair.faces, hair.uvs,
                     hair.uv_faces, textures["hair"])]


def _joints(transforms: np.ndarray, body) -> np.ndarray:
    """[J, 3] posed joints (before translation) from the skinning transforms."""
    rj = body.rest_joints.double().numpy()
    return np.einsum("jab,jb->ja", transforms[:, :3, :3], rj) + transforms[:, :3, 3]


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
    image_backdrop = None
    if cfg.backdrop not in ("none", "procedural"):  # read first: a bad file writes nothing
        image_backdrop = backdrop.from_image(cfg.backdrop, cfg.size, cfg.size)
    if body is None:
        body = load_anny(dict(cfg.phenotype) or None, shape_space=False)
    rig = motions.Rig(body)
    splits = _splits(cfg, rig)
    counts = {k: len(v[0]) for k, v in splits.items()}
    floor = motions.rest_floor(body)
    grounded = {}
    for name, (pose, _orbit) in splits.items():
        pose32 = torch.as_tensor(pose, dtype=torch.float32)  # the stored truth is float32
        trans, verts = motions.ground(body, pose32, floor)
        trans32 = trans.float()
        grounded[name] = (pose32, trans32, verts - trans[:, None] + trans32[:, None])
    stored = {k: (v[0].numpy(), v[1].numpy()) for k, v in grounded.items()}
    meta_body = body
    if cfg.pose_error > 0:
        stored, meta_body = _estimated(cfg, body, splits, grounded)
    meta = _metadata(cfg, meta_body, counts)
    meta["floor_height"] = floor
    if cfg.pose_error > 0:
        meta["poses"] = "estimated"  # motion refinement is on by default
        meta["true_pose_file"] = TRUE_POSE_FILE
        meta["true_phenotype"] = body.extras["phenotype"]
        meta["pose_errors"] = {
            "rotation_rms_deg": cfg.pose_error, "joints": list(pose_errors.ESTIMATOR_JOINTS),
            "smooth_frames": pose_errors.SMOOTH_FRAMES, "smooth_share": pose_errors.SMOOTH_SHARE,
            "translation_rms_m": {"depth (world Y)": pose_errors.DEPTH_ERROR * cfg.pose_error / 4,
                                  "across (world X, Z)":
                                      pose_errors.PLANE_ERROR * cfg.pose_error / 4},
            "splits": [k for k in ("train", "test") if k in splits],
            "shape": "the body model's phenotype is the estimate; true_phenotype the truth"}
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
    if cfg.fine_texture:
        texture = paint_texture(body, cfg.texture_size, seed=tex_seed, fine=True)
    else:
        texture = paint_texture(body, cfg.texture_size, seed=tex_seed)
    _write_if_changed(out / "texture.png", io.png_bytes(texture))
    textures = {"body": texture}
    dresser = None
    if cfg.garment != "none":
        dresser = Dresser(body)
        textures["skirt"], textures["hair"] = garment_textures(tex_seed, fine=cfg.fine_texture)
        _write_if_changed(out / "skirt_texture.png", io.png_bytes(textures["skirt"]))
        _write_if_changed(out / "hair_texture.png", io.png_bytes(textures["hair"]))
    backdrops: dict[bytes, np.ndarray] = {}

    def backdrop_for(K, E):
        if cfg.backdrop == "none":
            return (255, 255, 255)
        key = E.tobytes()
        if key not in backdrops:
            if cfg.backdrop == "procedural":
                backdrops[key] = backdrop.procedural(K, E, cfg.size, cfg.size, floor,
                                                     cfg.supersample)
            else:
                backdrops[key] = image_backdrop
        return backdrops[key]

    faces = body.faces.numpy()
    uvs, uv_faces = body.uvs.double().numpy(), body.uv_faces.numpy()
    jobs = []
    for si, (name, (pose, orbit)) in enumerate(splits.items()):
        n = len(pose)
        pose32, trans32, verts = grounded[name]
        K, E0 = camera(cfg.size, floor)
        if orbit:
            E = np.stack([camera(cfg.size, floor, yaw=orbit * i)[1] for i in range(n)])
        else:
            E = E0
        d = out / name
        _write_if_changed(d / "cam_parms.npz", io.npz_bytes(
            {"intrinsic": K.astype(np.float32), "extrinsic": E.astype(np.float32)}))
        _write_if_changed(d / POSE_FILE, _pose_bytes(*stored[name]))
        if cfg.pose_error > 0:
            _write_if_changed(d / TRUE_POSE_FILE, _pose_bytes(pose32.numpy(), trans32.numpy()))
        for i in range(n):
            fn = frame_name(i)
            if (d / "images" / fn).is_file() and (d / "masks" / fn).is_file() and (
                    cfg.mask_error <= 0 or (d / TRUE_MASK_DIR / fn).is_file()):
                continue
            Ei = E[i] if E.ndim == 3 else E
            jobs.append((d, fn, si, name, i, K.astype(np.float32).astype(np.float64),
                         Ei.astype(np.float32).astype(np.float64)))
    if cfg.backdrop != "none":
        K, E0 = camera(cfg.size, floor)
        bd = backdrop_for(K.astype(np.float32).astype(np.float64),
                          E0.astype(np.float32).astype(np.float64))
        _write_if_changed(out / "backdrop.png", io.png_bytes(bd))
    transforms: dict[str, np.ndarray] = {}
    total = sum(counts.values())
    bar = tqdm(total=total, initial=total - len(jobs), unit="frame", disable=not progress,
               desc="gavatar synth", dynamic_ncols=True)
    try:
        for k, (d, fn, si, name, i, K, E) in enumerate(jobs):
            if max_frames is not None and k >= max_frames:
                break
            pose32, trans32, verts = grounded[name]
            if not cfg.hard:  # the default subject, exactly as it always was
                r = render_mesh(verts[i].double().numpy(), faces, uvs, uv_faces, texture, K,
                                E, cfg.size, cfg.size, supersample=cfg.supersample,
                                lighting=LIGHTING)
            else:
                T = None
                if dresser is not None:
                    if name not in transforms:
                        transforms[name] = body.pose(pose32, backend="torch").transforms \
                            .double().numpy()
                    T = transforms[name][i]
                parts = subject_parts(dresser, body, pose32[i].double().numpy(),
                                      verts[i].double().numpy(), T,
                                      trans32[i].double().numpy(), textures)
                r = render_meshes(parts, K, E, cfg.size, cfg.size, supersample=cfg.supersample,
                                  lighting=LIGHTING, background=backdrop_for(K, E))
            io.write_png(d / "images" / fn, r.image)
            if cfg.mask_error > 0:
                rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 202, si, i]))
                io.write_png(d / TRUE_MASK_DIR / fn, r.mask)
                io.write_png(d / "masks" / fn, segmenter_mask(r.mask, cfg.mask_error, rng))
            else:
                io.write_png(d / "masks" / fn, r.mask)
            bar.update(1)
    finally:
        bar.close()
    return out
