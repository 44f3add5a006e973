"""Anny, the free default body (PyPI ``anny``: Apache-2.0 code, CC0 MakeHuman data).

:func:`load_anny` converts Anny (rig "anny": 104 bones, 9 weights per vertex; topology
"anny": triangles with a UV layout and a body-part segmentation of it) into a
:class:`~gavatar_cl.body.model.BodyModel` once per (anny version, phenotype) and caches the
result as an ``.npz`` under ``$GAVATAR_CACHE`` (default ``~/.cache/gavatar_cl``); later loads
read that file and do not import Anny. Anny itself keeps a cache of its own parsed assets in
``$ANNY_CACHE_DIR`` (default ``~/.cache/anny``, a few hundred MB), which makes its own first
load (about a minute) fast afterwards.

Network: Anny can download non-commercial SMPL-X interoperability data on some options. We
only use free options, replace Anny's downloader by an error and refuse every socket
connection while Anny runs, so nothing is ever fetched.

Pose convention: the converted body is posed like SMPL (local rotations about the rest
joints in world-aligned axes, :mod:`gavatar_cl.body.kinematics`); the rest mesh is Anny's
rest shape at the phenotype. :func:`anny_pose_parameters` maps such a pose to Anny's own
"local-ref" pose parameters, so Anny can pose the same body for comparison.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import os
import socket
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

from gavatar_cl.body.model import BodyModel

#: Bump when the cached layout changes, so old cache files are not read.
CACHE_FORMAT = 1
PHENOTYPE_LABELS = ("gender", "age", "muscle", "weight", "height", "proportions")
RIG = "anny"
TOPOLOGY = "anny"


class NetworkBlockedError(OSError):
    """Raised when something tries to use the network while Anny runs."""


@contextlib.contextmanager
def no_network():
    """Refuse every socket connection and DNS lookup inside the block (process-wide)."""

    def refuse(*_args, **_kwargs):
        raise NetworkBlockedError("gavatar_cl: network access is disabled while Anny runs")

    saved = (socket.socket.connect, socket.socket.connect_ex, socket.create_connection,
             socket.getaddrinfo)
    socket.socket.connect = refuse
    socket.socket.connect_ex = refuse
    socket.create_connection = refuse
    socket.getaddrinfo = refuse
    try:
        yield
    finally:
        (socket.socket.connect, socket.socket.connect_ex, socket.create_connection,
         socket.getaddrinfo) = saved


def _import_anny():
    try:
        import anny
        import anny.paths
    except ImportError as exc:
        raise ImportError(
            "The Anny body model needs the `anny` package: pip install anny (its `warp-lang` "
            "and `requests` dependencies are not needed here: `pip install --no-deps anny "
            "roma` plus pyyaml, pillow and safetensors is enough)"
        ) from exc

    def _refuse_download(*_a, **_k):
        raise NetworkBlockedError("gavatar_cl never lets Anny download data (non-commercial "
                                  "SMPL-X assets are not used)")

    anny.paths.download_noncommercial_data = _refuse_download
    return anny


def anny_version() -> str:
    try:
        return importlib.metadata.version("anny")
    except importlib.metadata.PackageNotFoundError:
        return "not-installed"


def normalize_phenotype(phenotype: dict | None) -> dict[str, float]:
    """All six phenotype values (default 0.5), validated to lie in [0, 1]."""
    out = {k: 0.5 for k in PHENOTYPE_LABELS}
    if phenotype is None:
        return out
    if not isinstance(phenotype, dict):
        raise ValueError(f"`phenotype` must be a dict of {PHENOTYPE_LABELS}, got "
                         f"{type(phenotype).__name__}")
    unknown = sorted(set(phenotype) - set(PHENOTYPE_LABELS))
    if unknown:
        raise ValueError(f"`phenotype` has unknown keys {unknown}; known: {PHENOTYPE_LABELS}")
    for k, v in phenotype.items():
        v = float(v)
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"`phenotype[{k!r}]` must be in [0, 1], got {v}")
        out[k] = v
    return out


def cache_dir(path: str | os.PathLike | None = None) -> Path:
    """``path``, else ``$GAVATAR_CACHE``, else ``~/.cache/gavatar_cl``."""
    if path is not None:
        return Path(path).expanduser()
    env = os.environ.get("GAVATAR_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "gavatar_cl"


def cache_path(phenotype: dict | None = None, cache: str | os.PathLike | None = None) -> Path:
    """Where :func:`load_anny` keeps the conversion for ``phenotype``."""
    phen = normalize_phenotype(phenotype)
    ver = anny_version()
    key = json.dumps({"anny": ver, "format": CACHE_FORMAT, "rig": RIG, "topology": TOPOLOGY,
                      "phenotype": phen}, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return cache_dir(cache) / "anny" / f"anny-{ver}-{digest}.npz"


def create_anny_model(anny=None):
    """Anny's own model (rig and topology as converted), built with the network blocked."""
    anny = anny or _import_anny()
    with no_network(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "fallback to lbs skinning": warp is not needed
        return anny.Anny(rig=RIG, topology=TOPOLOGY, skinning_method="lbs")


def _segmentation(anny_mod, uvs: np.ndarray, uv_faces: np.ndarray):
    """(part names, uv part map [H, W] uint8, face parts [F]) from Anny's segmentation image."""
    import yaml
    from PIL import Image

    root = Path(anny_mod.paths.get_anny_root_dir()) / "data" / "segmentation"
    img_path = root / "body_parts_segmentation.png"
    meta_path = root / "body_parts_segmentation.yaml"
    if not img_path.is_file() or not meta_path.is_file():
        return (), None, None
    colors = yaml.safe_load(meta_path.read_text())["colors"]
    names = tuple(colors)
    palette = np.asarray([colors[n] for n in names], np.int32)  # [P, 3]
    rgba = np.asarray(Image.open(img_path).convert("RGBA"))
    rgb = rgba[..., :3].astype(np.int32)
    # The image is anti-aliased at part borders: give every texel its nearest palette colour.
    d = ((rgb[:, :, None, :] - palette[None, None]) ** 2).sum(-1)
    labels = d.argmin(-1).astype(np.uint8)
    labels[rgba[..., 3] == 0] = 255
    h, w = labels.shape
    centre = uvs[uv_faces].mean(1)
    col = np.clip(np.round(centre[:, 0] * w).astype(np.int64), 0, w - 1)
    row = np.clip(np.round((1 - centre[:, 1]) * h).astype(np.int64), 0, h - 1)
    face_parts = labels[row, col].astype(np.int64)
    return names, labels, face_parts


def convert_anny(phenotype: dict | None = None, model=None) -> dict:
    """Anny at ``phenotype`` as a dict of numpy arrays plus ``"meta"`` (json-able)."""
    anny_mod = _import_anny()
    phen = normalize_phenotype(phenotype)
    m = model if model is not None else create_anny_model(anny_mod)
    with no_network(), torch.no_grad():
        out = m(pose_parameters=None, phenotype_kwargs={k: phen[k] for k in m.phenotype_labels})
    verts = out["rest_vertices"][0].double().numpy()
    heads = out["rest_bone_heads"][0].double().numpy()
    rest_orient = out["rest_bone_poses"][0, :, :3, :3].double().numpy()
    ref = m.reference_bone_orientations
    ref_orient = rest_orient if ref is None else ref.double().numpy()
    w = m.vertex_bone_weights.double()
    wi = m.vertex_bone_indices.long()
    order = torch.sort(w, dim=1, descending=True, stable=True).indices  # dominant first
    w, wi = torch.gather(w, 1, order), torch.gather(wi, 1, order)
    w = w / w.sum(1, keepdim=True)
    faces = m.faces.long().numpy()
    if faces.shape[1] != 3:
        faces = m.get_triangular_faces().long().numpy()
    uvs = m.texture_coordinates.double().numpy()
    uv_faces = m.face_texture_coordinate_indices.long().numpy()
    parents = np.asarray(m.bone_parents, np.int64)
    parents[0] = -1
    names, uv_map, face_parts = _segmentation(anny_mod, uvs, uv_faces)
    arrays = {
        "vertices": verts, "faces": faces, "uvs": uvs, "uv_faces": uv_faces,
        "weights_idx": wi.numpy(), "weights": w.numpy(), "parents": parents,
        "rest_joints": heads,
        # Linear shape space: Anny's (compacted) blend shapes; betas are offsets of their
        # coefficients from the converted phenotype's, so betas = 0 is this body.
        "shape_dirs": m.blendshapes.permute(1, 2, 0).float().numpy(),
        "joint_shape_dirs": m.bone_heads_blendshapes.permute(1, 2, 0).float().numpy(),
        "anny_rest_orientations": rest_orient, "anny_reference_orientations": ref_orient,
    }
    if uv_map is not None:
        arrays["uv_part_map"] = uv_map
        arrays["face_parts"] = face_parts
    meta = {"format": CACHE_FORMAT, "anny_version": anny_version(), "phenotype": phen,
            "rig": RIG, "topology": TOPOLOGY, "joint_names": list(m.bone_labels),
            "part_names": list(names), "pose_parameterization": "local-ref"}
    return {"arrays": arrays, "meta": meta}


def _write_atomic(path: Path, arrays: dict, meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, __meta__=np.asarray(json.dumps(meta)), **arrays)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o644 & ~umask)  # mkstemp makes 0600; a cache may be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read_cache(path: Path) -> tuple[dict, dict]:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["__meta__"]))
        arrays = {k: z[k] for k in z.files if k != "__meta__"}
    if meta.get("format") != CACHE_FORMAT:
        raise ValueError(f"{path}: cache format {meta.get('format')} != {CACHE_FORMAT}")
    return arrays, meta


def _to_body(arrays: dict, meta: dict, dtype: torch.dtype, shape_space: bool,
             source: str) -> BodyModel:
    def f(name):
        return torch.as_tensor(arrays[name]).to(dtype)

    def i(name):
        return torch.as_tensor(arrays[name]).long()

    has_parts = "uv_part_map" in arrays
    return BodyModel(
        name="anny",
        vertices=f("vertices"), faces=i("faces"),
        weights_idx=i("weights_idx"), weights=f("weights"),
        parents=tuple(int(p) for p in arrays["parents"]),
        joint_names=tuple(meta["joint_names"]),
        rest_joints=f("rest_joints"),
        uvs=f("uvs"), uv_faces=i("uv_faces"),
        shape_dirs=f("shape_dirs") if shape_space else None,
        joint_shape_dirs=f("joint_shape_dirs") if shape_space else None,
        canonical_pose_name="rest",
        up_axis="z",
        part_names=tuple(meta.get("part_names", ())) if has_parts else (),
        face_parts=i("face_parts") if has_parts else None,
        uv_part_map=torch.as_tensor(arrays["uv_part_map"]) if has_parts else None,
        extras={"anny_rest_orientations": f("anny_rest_orientations"),
                "anny_reference_orientations": f("anny_reference_orientations"),
                "phenotype": meta["phenotype"], "anny_version": meta["anny_version"]},
        source=source,
    )


def load_anny(
    phenotype: dict | None = None,
    *,
    cache: str | os.PathLike | None = None,
    refresh: bool = False,
    dtype: torch.dtype = torch.float32,
    shape_space: bool = True,
    model=None,
) -> BodyModel:
    """Anny as a :class:`BodyModel`, converted once and cached on disk.

    Args:
        phenotype: values in [0, 1] for any of gender, age, muscle, weight, height and
            proportions (the rest 0.5).
        cache: cache folder (default ``$GAVATAR_CACHE`` or ``~/.cache/gavatar_cl``).
        refresh: convert again even if a cache file exists.
        dtype: floating-point dtype of the result.
        shape_space: keep Anny's linear blend shapes as ``shape_dirs`` (22 MB in float32).
        model: an Anny model already built by :func:`create_anny_model` (saves its load).
    """
    phen = normalize_phenotype(phenotype)
    path = cache_path(phen, cache)
    if path.is_file() and not refresh:
        try:
            arrays, meta = _read_cache(path)
            return _to_body(arrays, meta, dtype, shape_space, str(path))
        except Exception as exc:  # noqa: BLE001 - a broken cache file is rebuilt
            warnings.warn(f"re-converting Anny: unreadable cache file {path} ({exc})",
                          stacklevel=2)
    conv = convert_anny(phen, model=model)
    _write_atomic(path, conv["arrays"], conv["meta"])
    return _to_body(conv["arrays"], conv["meta"], dtype, shape_space, str(path))


def anny_pose_parameters(body: BodyModel, rotations: torch.Tensor,
                         translation: torch.Tensor | None = None) -> torch.Tensor:
    """Anny "local-ref" pose parameters [B, J, 4, 4] that pose Anny like ``body.pose``.

    ``rotations`` [B, J, 3, 3] are local joint rotations in our convention (world-aligned
    axes about the rest joints), ``translation`` [B, 3] the root's. Exact for betas = 0
    (Anny's bone frames move with its shape).

    Derivation, with Anny's rest bone frames R_c, reference frames U_c, B_c = U_c R_c^T and
    rest heads h: Anny's skinning transform of bone c is [A_c B_c | ...] with A_c = A_p D_c,
    ours [G_c | ...] with G_c = G_p L_c; so D_c = B_p L_c B_c^T for non-roots, D_0 = U_0
    L_0 B_0^T and d_0 = U_0 (h_0 + t) for the root, and d_c = (B_0 - I)(h_c - h_0) for the
    root's children (Anny offsets them by the unrotated rest offset), zero elsewhere.
    """
    r = body.extras["anny_rest_orientations"].to(rotations.dtype)
    u = body.extras["anny_reference_orientations"].to(rotations.dtype)
    h = body.rest_joints.to(rotations.dtype)
    bmat = u @ r.transpose(-1, -2)  # [J, 3, 3]
    par = torch.tensor([max(p, 0) for p in body.parents])
    roots = torch.tensor([p < 0 for p in body.parents])
    d_rot = bmat[par] @ rotations @ bmat.transpose(-1, -2)
    d_root = u @ rotations @ bmat.transpose(-1, -2)
    d_rot = torch.where(roots[None, :, None, None], d_root, d_rot)
    b = rotations.shape[0]
    trans = torch.zeros(b, len(body.parents), 3, dtype=rotations.dtype)
    eye = torch.eye(3, dtype=rotations.dtype)
    child_of_root = torch.tensor([p >= 0 and body.parents[p] < 0 for p in body.parents])
    off = ((bmat[par] - eye) @ (h - h[par])[..., None]).squeeze(-1)
    trans = trans + torch.where(child_of_root[:, None], off, torch.zeros_like(off))[None]
    t = torch.zeros(b, 3, dtype=rotations.dtype) if translation is None else translation
    root_t = (u[None] @ (h[None] + t[:, None])[..., None]).squeeze(-1)  # [B, J, 3]
    trans = torch.where(roots[None, :, None], root_t, trans)
    out = torch.zeros(b, len(body.parents), 4, 4, dtype=rotations.dtype)
    out[..., :3, :3] = d_rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1
    return out
