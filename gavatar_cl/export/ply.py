"""The 3D Gaussian Splatting PLY format (graphdeco's ``GaussianModel.save_ply``), in numpy.

One ``vertex`` element, binary little-endian, every property a float32, in this order::

    x y z                 position (world units)
    nx ny nz              zeros (graphdeco writes them; nothing reads them)
    f_dc_0 f_dc_1 f_dc_2  degree-0 SH coefficient per channel: rgb = 0.5 + SH_C0 * f_dc
    f_rest_0 .. f_rest_44 higher SH bands, channel-major (f_rest_{c * 15 + k}); zeros here
    opacity               logit: alpha = sigmoid(opacity)
    scale_0 scale_1 scale_2  log of the standard deviations along the local axes
    rot_0 .. rot_3        quaternion (w, x, y, z), not necessarily normalised

Why 45 zero ``f_rest`` by default (``sh_degree=3``) when the colours are view-independent:
graphdeco's loader (``GaussianModel.load_ply``) asserts exactly ``3 (D + 1)^2 - 3`` rest
coefficients for its ``sh_degree`` D (3 unless told otherwise), and the SIBR viewer reads
each vertex as a fixed degree-3 struct, so a file without them fails in both. Web viewers
(antimatter15/splat, gsplat.js, SuperSplat) find properties by name and also take
``sh_degree=0`` files (f_dc only, 17 floats a Gaussian instead of 62).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from gavatar_cl.constants import SH_C0  # the degree-0 real spherical harmonic, 1 / (2 sqrt(pi))
from gavatar_cl.data import io

#: Logit written for a fixed opacity of 1 (the paper's avatars): finite, and large enough
#: that float32 sigmoid(18) = 1 - 1.5e-8 rounds to exactly 1.0 (it does from 17.33 on), so
#: a viewer computes the very alpha our rasterizer uses; float64 readers get 0.99999998.
#: (logit(1) is +inf, which some viewers turn into NaN.)
OPAQUE_LOGIT = 18.0

_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
          "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
          "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
          "float64": "f8"}


class PlyError(ValueError):
    """A file that is not a PLY this module reads (names the file and the problem)."""


def property_names(sh_degree: int = 3) -> list[str]:
    """The 3DGS vertex properties in graphdeco's order for SH degree ``sh_degree``."""
    if sh_degree not in (0, 1, 2, 3):
        raise ValueError(f"sh_degree must be 0..3, got {sh_degree!r}")
    n_rest = 3 * (sh_degree + 1) ** 2 - 3
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(n_rest)] + ["opacity"]
            + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])


def rgb_to_sh(rgb: np.ndarray) -> np.ndarray:
    """Degree-0 SH coefficients giving colours ``rgb`` (graphdeco's RGB2SH)."""
    return (np.asarray(rgb, np.float64) - 0.5) / SH_C0


def sh_to_rgb(dc: np.ndarray) -> np.ndarray:
    """Colours of degree-0 SH coefficients (before graphdeco's clamp at 0)."""
    return np.asarray(dc, np.float64) * SH_C0 + 0.5


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, np.float64)
    with np.errstate(divide="ignore"):
        x = np.log(p) - np.log1p(-p)
    # Opacities are sigmoids, but float32 rounds those within 6e-8 of 1 to 1.0 exactly.
    return np.clip(x, -OPAQUE_LOGIT, OPAQUE_LOGIT)


def gaussians_to_vertices(means: np.ndarray, colors: np.ndarray, scales: np.ndarray,
                          rotations: np.ndarray | None = None,
                          opacities: np.ndarray | None = None, *,
                          sh_degree: int = 3) -> np.ndarray:
    """A structured array (one record a Gaussian, fields :func:`property_names`).

    Args:
        means: [M, 3] positions.
        colors: [M, 3] RGB in [0, 1] (view-independent: degree-0 SH).
        scales: [M, 1] (isotropic: three equal log scales) or [M, 3] standard deviations.
        rotations: [M, 4] quaternions (w, x, y, z), or None for the identity.
        opacities: [M] or [M, 1] in (0, 1], or None for a fixed opacity of 1
            (:data:`OPAQUE_LOGIT`).
    """
    means = np.asarray(means, np.float64)
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means must be [M, 3], got {list(means.shape)}")
    m = means.shape[0]
    colors = np.asarray(colors, np.float64)
    if colors.shape != (m, 3):
        raise ValueError(f"colors must be [{m}, 3], got {list(colors.shape)}")
    scales = np.asarray(scales, np.float64)
    if scales.ndim != 2 or scales.shape[0] != m or scales.shape[1] not in (1, 3):
        raise ValueError(f"scales must be [{m}, 1] or [{m}, 3], got {list(scales.shape)}")
    if (scales < 0).any() or not np.isfinite(scales).all():
        raise ValueError("scales must be finite and >= 0")
    scales = np.broadcast_to(scales, (m, 3))
    if rotations is None:
        rot = np.zeros((m, 4))
        rot[:, 0] = 1.0
    else:
        rot = np.asarray(rotations, np.float64)
        if rot.shape != (m, 4):
            raise ValueError(f"rotations must be [{m}, 4], got {list(rot.shape)}")
    if opacities is None:
        logit = np.full(m, OPAQUE_LOGIT)
    else:
        op = np.asarray(opacities, np.float64).reshape(-1)
        if op.shape != (m,) or not ((op >= 0) & (op <= 1)).all():
            raise ValueError(f"opacities must be [{m}] or [{m}, 1] in [0, 1]")
        logit = _logit(op)
    names = property_names(sh_degree)
    v = np.zeros(m, dtype=[(n, "<f4") for n in names])
    for i, k in enumerate("xyz"):
        v[k] = means[:, i]
    dc = rgb_to_sh(colors)
    for i in range(3):
        v[f"f_dc_{i}"] = dc[:, i]
        # Smallest positive float32 instead of 0: log(0) = -inf, which viewers choke on.
        v[f"scale_{i}"] = np.log(np.maximum(scales[:, i], np.finfo(np.float32).tiny))
    for i in range(4):
        v[f"rot_{i}"] = rot[:, i]
    v["opacity"] = logit
    return v


def ply_bytes(vertices: np.ndarray) -> bytes:
    """A binary little-endian PLY of one ``vertex`` element from a structured array."""
    if vertices.dtype.names is None:
        raise ValueError("vertices must be a structured array (one field a property)")
    inv = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int",
           "u4": "uint", "f4": "float", "f8": "double"}
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}"]
    fields = []
    for name in vertices.dtype.names:
        dt = vertices.dtype[name]
        key = f"{dt.kind}{dt.itemsize}"
        if key not in inv or dt.shape:
            raise ValueError(f"property {name}: unsupported dtype {dt}")
        lines.append(f"property {inv[key]} {name}")
        fields.append((name, "<" + key))
    lines.append("end_header")
    body = np.ascontiguousarray(vertices.astype(np.dtype(fields)))
    return ("\n".join(lines) + "\n").encode("ascii") + body.tobytes()


def write_ply(path: str | os.PathLike, means, colors, scales, rotations=None, opacities=None,
              *, sh_degree: int = 3) -> int:
    """Write Gaussians as a 3DGS PLY, atomically (see :func:`gaussians_to_vertices` for
    the arguments). Returns the number of Gaussians written."""
    v = gaussians_to_vertices(means, colors, scales, rotations, opacities,
                              sh_degree=sh_degree)
    io.write_bytes(path, ply_bytes(v))
    return len(v)


def read_ply(path: str | os.PathLike, element: str = "vertex") -> dict[str, np.ndarray]:
    """{property: [M] array} of one element of a binary PLY (little- or big-endian).

    Reads any scalar-property element layout (other elements are skipped), so files from
    graphdeco's code or other tools load too; list properties (meshes' faces) before the
    element asked for are not supported.
    """
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise PlyError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header)")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise PlyError(f"{path}: truncated header")
    header = data[:nl].decode("ascii", "replace").replace("\r", "").split("\n")
    offset = nl + 1
    order, elements, current = "<", [], None
    for line in header[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info", "end_header"):
            continue
        if tok[0] == "format":
            if tok[1:2] == ["binary_little_endian"]:
                order = "<"
            elif tok[1:2] == ["binary_big_endian"]:
                order = ">"
            else:
                raise PlyError(f"{path}: format {' '.join(tok[1:])} is not supported "
                               f"(binary PLY only)")
        elif tok[0] == "element" and len(tok) == 3:
            current = (tok[1], int(tok[2]), [])
            elements.append(current)
        elif tok[0] == "property" and current is not None:
            if tok[1] == "list":
                current[2].append((tok[-1], None))
            elif len(tok) == 3 and tok[1] in _TYPES:
                current[2].append((tok[2], _TYPES[tok[1]]))
            else:
                raise PlyError(f"{path}: bad property line {line!r}")
        else:
            raise PlyError(f"{path}: bad header line {line!r}")
    for name, count, props in elements:
        if any(t is None for _, t in props):
            if name == element:
                raise PlyError(f"{path}: element {name} has list properties")
            raise PlyError(f"{path}: element {name} (list properties) comes before {element}")
        dt = np.dtype([(p, order + t) for p, t in props])
        if name == element:
            if len(data) < offset + count * dt.itemsize:
                raise PlyError(f"{path}: truncated: {count} {name} records of "
                               f"{dt.itemsize} bytes need {count * dt.itemsize} bytes, "
                               f"{len(data) - offset} follow the header")
            arr = np.frombuffer(data, dtype=dt, count=count, offset=offset)
            return {p: arr[p].astype(arr.dtype[p].newbyteorder("=")) for p, _ in props}
        offset += count * dt.itemsize
    raise PlyError(f"{path}: no element {element!r}")


def _sorted(props: dict, prefix: str) -> list[str]:
    names = [k for k in props if re.fullmatch(rf"{prefix}_\d+", k)]
    return sorted(names, key=lambda k: int(k.rsplit("_", 1)[1]))


def decode_gaussians(props: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Activated Gaussians of :func:`read_ply`'s output, as a 3DGS viewer computes them:
    means [M, 3], shs [M, K, 3] (channel-major f_rest unpacked), colors [M, 3]
    (degree 0 only), scales [M, 3] = exp, rotations [M, 4] normalised, opacities [M] =
    sigmoid. All float32."""
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
            "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [k for k in need if k not in props]
    if missing:
        raise PlyError(f"not a 3DGS PLY: missing {', '.join(missing)}")

    def stack(keys):
        return np.stack([np.asarray(props[k], np.float32) for k in keys], -1)

    dc = stack(["f_dc_0", "f_dc_1", "f_dc_2"])
    rest_names = _sorted(props, "f_rest")
    k_rest = len(rest_names) // 3
    rest = stack(rest_names).reshape(-1, 3, k_rest).transpose(0, 2, 1) if k_rest else \
        np.zeros((len(dc), 0, 3), np.float32)
    rot = stack(["rot_0", "rot_1", "rot_2", "rot_3"])
    rot = rot / np.linalg.norm(rot, axis=-1, keepdims=True)
    op = np.asarray(props["opacity"], np.float32)
    return {"means": stack(["x", "y", "z"]),
            "shs": np.concatenate([dc[:, None], rest], 1),
            "colors": (dc * np.float32(SH_C0) + np.float32(0.5)).astype(np.float32),
            "scales": np.exp(stack(["scale_0", "scale_1", "scale_2"])),
            "rotations": rot.astype(np.float32),
            "opacities": (1 / (1 + np.exp(-op))).astype(np.float32)}
