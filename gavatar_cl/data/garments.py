"""Loose clothing and hair of the hard synthetic subject, meshes of their own on Anny.

* a **skirt**: a ring-and-column sheet hung from the belt line to above the knees, wide
  enough to clear the body, skinned with weights copied from the nearest body vertices and
  then smoothed over the sheet (more towards the hem, so the cloth between the legs follows
  both thighs halfway); posed by linear blend skinning, then pushed out of the thighs and
  shins (capsules), so it swings with the hip and knee angles, and folded where it bunches
  (vertical compression of the sheet raises radial folds);
* a **ponytail**: a tapered tube from the back of the head, attached rigidly to the head and
  bending towards gravity along its length, so it moves with the head but hangs down;
* **wrinkles** at the elbows and knees: a displacement along the normal and a darkening of
  the troughs, both scaled by the joint's bend angle.

Everything is computed in float64 NumPy from the body's skinning transforms
(:meth:`gavatar_cl.body.BodyModel.pose`), so a frame's meshes follow from its pose alone.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gavatar_cl.body.model import BodyModel
from gavatar_cl.data.raycast import vertex_normals

#: Skirt: rings (top to hem), columns around; margin (m) beyond the body and flare at the hem.
SKIRT_RINGS, SKIRT_COLUMNS = 22, 80
SKIRT_MARGIN, SKIRT_FLARE = 0.012, 0.075
#: Share of the hem's skinning handed to the thighs, and the width (m) across the middle
#: over which it passes from one thigh to the other.
SKIRT_LAP, SKIRT_LAP_BLEND = 0.8, 0.12
#: Folds where the skirt bunches: radial amplitude (m) per unit of compression, count around.
FOLD_AMPLITUDE, FOLD_COUNT = 0.06, 12
#: Ponytail: length (m), base and tip radius (m), segments, tube sides.
HAIR_LENGTH, HAIR_RADII, HAIR_SEGMENTS, HAIR_SIDES = 0.24, (0.03, 0.007), 12, 12
#: Wrinkles: wavelength (m) along the bone, reach (m) from the joint, depth (m) at full
#: bend, darkening of the troughs at full bend, and the bend angle (rad) of "full bend".
WRINKLE_WAVE, WRINKLE_REACH, WRINKLE_DEPTH, WRINKLE_DARK = 0.022, 0.07, 0.004, 0.35
WRINKLE_FULL_BEND = np.radians(100.0)

_SKIRT_JOINTS = ("root", "pelvis", "upperleg", "spine05", "spine04")


@dataclasses.dataclass
class Garment:
    """A garment's rest mesh and skinning (dense weights over the body's joints)."""

    name: str
    rest: np.ndarray  #: [V, 3] vertices on the rest body
    faces: np.ndarray  #: [F, 3]
    uvs: np.ndarray  #: [T, 2]
    uv_faces: np.ndarray  #: [F, 3]
    weights: np.ndarray  #: [V, J] skinning weights, rows sum to 1


def dense_weights(body: BodyModel) -> np.ndarray:
    """[V, J] skinning weights of the body."""
    w = np.zeros((body.num_vertices, body.num_joints))
    idx = body.weights_idx.numpy()
    np.add.at(w, (np.arange(len(idx))[:, None], idx), body.weights.double().numpy())
    return w


def _joint(body: BodyModel, name: str) -> int:
    try:
        return list(body.joint_names).index(name)
    except ValueError:
        raise ValueError(f"{body.name} has no joint {name!r} (the garments are made for "
                         f"Anny)") from None


def _grid_faces(rows: int, cols: int, wrap: bool) -> np.ndarray:
    """Two triangles per cell of a rows x cols vertex grid (columns wrap around if asked)."""
    i, j = np.mgrid[0:rows - 1, 0:cols if wrap else cols - 1]
    a = i * cols + j
    b = i * cols + (j + 1) % cols
    c = a + cols
    d = b + cols
    return np.concatenate([np.stack([a, c, b], -1), np.stack([b, c, d], -1)], 0).reshape(-1, 3)


def _uv_grid(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """UVs of a wrapped grid: cols + 1 columns (the seam doubled), u around, v = 1 at row 0."""
    v, u = np.mgrid[0:rows, 0:cols + 1]
    uvs = np.stack([u / cols, 1.0 - v / (rows - 1)], -1).reshape(-1, 2)
    i, j = np.mgrid[0:rows - 1, 0:cols]
    a = i * (cols + 1) + j
    b = a + 1
    c = a + cols + 1
    d = c + 1
    return uvs, np.concatenate([np.stack([a, c, b], -1), np.stack([b, c, d], -1)],
                               0).reshape(-1, 3)


def _circular_smooth(r: np.ndarray, width: int, passes: int) -> np.ndarray:
    for _ in range(passes):
        r = np.mean([np.roll(r, k, axis=-1) for k in range(-width, width + 1)], axis=0)
    return r


def make_skirt(body: BodyModel) -> Garment:
    """The skirt on the rest body (Anny: Z up, facing -Y)."""
    rv = body.vertices.double().numpy()
    rj = body.rest_joints.double().numpy()
    names = np.array(body.joint_names)[body.weights_idx[:, 0].numpy()]
    on = np.array([n.startswith(_SKIRT_JOINTS) for n in names])
    cx, cy = rj[_joint(body, "root"), :2]
    top = rj[_joint(body, "root"), 2] + 0.07  # the belt line of the texture
    hem = rj[_joint(body, "lowerleg01.L"), 2] + 0.07
    zs = np.linspace(top, hem, SKIRT_RINGS)
    na = SKIRT_COLUMNS
    theta = -np.pi + 2 * np.pi * np.arange(na) / na
    p = rv[on]
    ang = np.arctan2(p[:, 1] - cy, p[:, 0] - cx)
    rad = np.hypot(p[:, 0] - cx, p[:, 1] - cy)
    col = np.rint((ang + np.pi) / (2 * np.pi) * na).astype(np.int64) % na
    prof = np.zeros((SKIRT_RINGS, na))
    last = np.zeros(na)
    for i, z in enumerate(zs):
        sel = np.abs(p[:, 2] - z) < 0.02
        ring = np.zeros(na)
        np.maximum.at(ring, col[sel], rad[sel])
        ring = np.max([np.roll(ring, k) for k in range(-4, 5)], axis=0)  # close the gaps
        last = np.maximum(last, ring)  # hangs from the widest part above
        prof[i] = last
    prof = _circular_smooth(prof, 3, 3)
    t = np.linspace(0.0, 1.0, SKIRT_RINGS)[:, None]
    prof = prof + SKIRT_MARGIN + SKIRT_FLARE * t ** 1.3 + 0.004 * t * np.sin(24 * theta)
    rest = np.stack([cx + prof * np.cos(theta), cy + prof * np.sin(theta),
                     np.broadcast_to(zs[:, None], prof.shape)], -1).reshape(-1, 3)
    faces = _grid_faces(SKIRT_RINGS, na, wrap=True)
    uvs, uv_faces = _uv_grid(SKIRT_RINGS, na)
    # Weights of the 12 nearest body vertices (inverse distance), then smoothed over the
    # sheet: a little at the waist (it is held there), much at the hem (it hangs free).
    wb = dense_weights(body)[on]
    w = np.zeros((len(rest), body.num_joints))
    for s in range(0, len(rest), 256):
        d = np.linalg.norm(rest[s:s + 256, None] - p[None], axis=-1)
        nn = np.argpartition(d, 12, axis=1)[:, :12]
        inv = 1.0 / np.maximum(np.take_along_axis(d, nn, 1), 1e-4)
        w[s:s + 256] = (wb[nn] * inv[..., None]).sum(1) / inv.sum(1, keepdims=True)
    w = w.reshape(SKIRT_RINGS, na, -1)
    a = (0.15 + 0.8 * t)[..., None]
    for _ in range(40):
        up = np.concatenate([w[:1], w[:-1]])
        down = np.concatenate([w[1:], w[-1:]])
        nb = (np.roll(w, 1, 1) + np.roll(w, -1, 1) + up + down) / 4
        w = (1 - a) * w + a * nb
    # Towards the hem the cloth rests on the thighs: hand weight over to them (each side to
    # its own thigh, the middle to both), so that it drapes over the lap in a squat or a
    # knee lift instead of hanging from the pelvis while the thighs come through it.
    lap = np.zeros_like(w)
    left = np.clip(0.5 + (rest[:, 0].reshape(SKIRT_RINGS, na) - cx) / SKIRT_LAP_BLEND, 0, 1)
    lap[..., _joint(body, "upperleg01.L")] = left  # Anny's left is +X
    lap[..., _joint(body, "upperleg01.R")] = 1.0 - left
    u = np.clip((t - 0.2) / 0.6, 0.0, 1.0)
    f = (SKIRT_LAP * u * u * (3 - 2 * u))[..., None]
    w = ((1 - f) * w + f * lap).reshape(len(rest), -1)
    return Garment("skirt", rest, faces, uvs, uv_faces, w / w.sum(1, keepdims=True))


def _capsules(body: BodyModel) -> list[tuple[int, int, float]]:
    """(joint a, joint b, radius) of the thighs and shins, radii measured on the rest body
    (the 90th percentile of the distance of each bone's vertices to its axis)."""
    rv = body.vertices.double().numpy()
    rj = body.rest_joints.double().numpy()
    names = np.array(body.joint_names)[body.weights_idx[:, 0].numpy()]
    out = []
    for side in ("L", "R"):
        for a, b, pre in (("upperleg01", "lowerleg01", "upperleg"),
                          ("lowerleg01", "foot", "lowerleg")):
            ja, jb = _joint(body, f"{a}.{side}"), _joint(body, f"{b}.{side}")
            sel = np.array([n.startswith(pre) and n.endswith(side) for n in names])
            dist = _segment_distance(rv[sel], rj[ja], rj[jb])[0]
            out.append((ja, jb, float(np.percentile(dist, 90))))
    return out


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray):
    """(distance [N], closest point [N, 3]) of points ``p`` to the segment a-b."""
    ab = b - a
    s = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    q = a + s[:, None] * ab
    return np.linalg.norm(p - q, axis=1), q


def skin(g: Garment, transforms: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """[V, 3] the garment's vertices under the body's skinning ``transforms`` [J, 4, 4]."""
    T = np.einsum("vj,jab->vab", g.weights, transforms)
    return np.einsum("vab,vb->va", T[:, :3, :3], g.rest) + T[:, :3, 3] + trans


class Dresser:
    """Poses the garments and wrinkles of one body, frame by frame."""

    def __init__(self, body: BodyModel):
        self.body = body
        self.skirt = make_skirt(body)
        self.capsules = _capsules(body)
        self.hair = _make_hair(body)
        self._wrinkles = _make_wrinkles(body)
        sk = self.skirt.rest.reshape(SKIRT_RINGS, SKIRT_COLUMNS, 3)
        self._rest_edge = np.linalg.norm(sk[1:] - sk[:-1], axis=-1)
        # The body under the skirt (hips, thighs, belly), which the cloth must stay out of.
        names = np.array(body.joint_names)[body.weights_idx[:, 0].numpy()]
        under = np.array([n.startswith(_SKIRT_JOINTS) for n in names])
        rv = body.vertices.double().numpy()
        self._under = Garment("under", rv[under], np.zeros((0, 3), np.int64),
                              np.zeros((0, 2)), np.zeros((0, 3), np.int64),
                              dense_weights(body)[under])
        self._under_normals = vertex_normals(rv, body.faces.numpy())[under]

    def pose_skirt(self, transforms: np.ndarray, joints: np.ndarray,
                   trans: np.ndarray) -> np.ndarray:
        """[V, 3] skirt vertices: skinned, pushed out of the legs, folded where bunched, then
        kept out of the hips and thighs."""
        v = skin(self.skirt, transforms, trans)
        t = np.repeat(np.linspace(0.0, 1.0, SKIRT_RINGS), SKIRT_COLUMNS)
        free = t > 0.1  # the waistband stays where the skinning puts it
        for _ in range(2):
            for ja, jb, r in self.capsules:
                a, b = joints[ja] + trans, joints[jb] + trans
                dist, q = _segment_distance(v, a, b)
                push = free & (dist < r + SKIRT_MARGIN)
                if push.any():
                    dirn = (v[push] - q[push]) / np.maximum(dist[push], 1e-6)[:, None]
                    v[push] = q[push] + dirn * (r + SKIRT_MARGIN)
        g = v.reshape(SKIRT_RINGS, SKIRT_COLUMNS, 3)
        edge = np.linalg.norm(g[1:] - g[:-1], axis=-1)
        c = np.clip(1.0 - edge / self._rest_edge, 0.0, 0.6)
        c = np.concatenate([c[:1], 0.5 * (c[1:] + c[:-1]), c[-1:]])  # edges -> vertices
        c = _circular_smooth(c, 2, 2).reshape(-1)
        if c.max() > 0:
            n = vertex_normals(v, self.skirt.faces)
            axis = g.mean(1, keepdims=True)
            out = (g - axis).reshape(-1, 3)
            n *= np.where((n * out).sum(1, keepdims=True) < 0, -1.0, 1.0)  # outwards
            theta = np.tile(2 * np.pi * np.arange(SKIRT_COLUMNS) / SKIRT_COLUMNS, SKIRT_RINGS)
            v = v + n * (FOLD_AMPLITUDE * c * np.sin(FOLD_COUNT * theta + 5 * t))[:, None]
        v[free] = self._out_of_body(v[free], transforms, trans)  # folds reach in too
        return v

    def _out_of_body(self, v: np.ndarray, transforms: np.ndarray,
                     trans: np.ndarray) -> np.ndarray:
        """Skirt vertices ``v`` [N, 3] moved out of the skinned body under the skirt:
        each to at least half the margin outside its nearest body vertex's tangent plane
        (where the thighs meet the belly in a squat the capsules leave cloth inside)."""
        u = self._under
        T = np.einsum("vj,jab->vab", u.weights, transforms)
        bv = np.einsum("vab,vb->va", T[:, :3, :3], u.rest) + T[:, :3, 3] + trans
        n = np.einsum("vab,vb->va", T[:, :3, :3], self._under_normals)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        idx = np.concatenate([((v[s:s + 256, None] - bv[None]) ** 2).sum(-1).argmin(1)
                              for s in range(0, len(v), 256)])
        depth = ((v - bv[idx]) * n[idx]).sum(1)
        lift = np.maximum(0.5 * SKIRT_MARGIN - depth, 0.0)
        return v + n[idx] * lift[:, None]

    def pose_hair(self, transforms: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """[V, 3] ponytail vertices: the base rigid with the head, bending towards gravity."""
        h = self.hair
        T = transforms[h.joint]
        R = T[:3, :3]
        base = R @ h.base + T[:3, 3] + trans
        d_head = R @ h.direction
        side = R @ np.array([1.0, 0.0, 0.0])
        down = np.array([0.0, 0.0, -1.0])
        pts = [base]
        k = np.arange(HAIR_SEGMENTS)
        for g in 0.2 + 0.65 * k / max(HAIR_SEGMENTS - 1, 1):
            d = (1 - g) * d_head + g * down
            d = d / max(np.linalg.norm(d), 1e-9)
            pts.append(pts[-1] + d * HAIR_LENGTH / HAIR_SEGMENTS)
        pts = np.array(pts)
        tang = np.gradient(pts, axis=0)
        tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
        nrm = np.cross(tang, side)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-9)
        bin_ = np.cross(tang, nrm)
        phi = 2 * np.pi * np.arange(HAIR_SIDES) / HAIR_SIDES
        r = np.linspace(*HAIR_RADII, len(pts))[:, None, None]
        ring = pts[:, None] + r * (np.cos(phi)[None, :, None] * nrm[:, None]
                                   + np.sin(phi)[None, :, None] * bin_[:, None])
        return np.concatenate([ring.reshape(-1, 3), pts[-1:] + tang[-1:] * HAIR_RADII[1]])

    def wrinkles(self, pose: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(displaced vertices [V, 3], shading factor [V]) of the posed body ``vertices``
        for ``pose`` [J, 3] (axis-angle): wrinkles at the elbows and knees, scaled by the
        bend of each."""
        amp = np.zeros(len(vertices))
        wave = np.zeros(len(vertices))
        for j, idx, s, f, phase in self._wrinkles:
            bend = min(float(np.linalg.norm(pose[j])) / WRINKLE_FULL_BEND, 1.0)
            if bend > 0:
                amp[idx] += bend * f
                wave[idx] = np.sin(2 * np.pi * s / WRINKLE_WAVE + phase)
        amp = np.minimum(amp, 1.0)
        if not amp.any():
            return vertices, np.ones(len(vertices))
        n = vertex_normals(vertices, self.body.faces.numpy())
        v = vertices + n * (WRINKLE_DEPTH * amp * wave)[:, None]
        return v, 1.0 - WRINKLE_DARK * amp * 0.5 * (1.0 - wave)


@dataclasses.dataclass
class _Hair:
    joint: int
    base: np.ndarray  #: rest position of the root of the tail
    direction: np.ndarray  #: rest direction of the tail
    faces: np.ndarray
    uvs: np.ndarray
    uv_faces: np.ndarray


def _make_hair(body: BodyModel) -> _Hair:
    rv = body.vertices.double().numpy()
    rj = body.rest_joints.double().numpy()
    jh = _joint(body, "head")
    names = np.array(body.joint_names)[body.weights_idx[:, 0].numpy()]
    eye_z = 0.5 * (rj[_joint(body, "eye.L"), 2] + rj[_joint(body, "eye.R"), 2])
    head = rv[(names == "head") & (rv[:, 2] > eye_z + 0.02) & (rv[:, 2] < eye_z + 0.1)]
    base = head[np.argmax(head[:, 1])] + np.array([0.0, -0.012, 0.0])  # into the scalp
    direction = np.array([0.0, 0.45, -1.0]) / np.hypot(0.45, 1.0)  # back and down
    rows, cols = HAIR_SEGMENTS + 1, HAIR_SIDES
    faces = _grid_faces(rows, cols, wrap=True)
    tip = rows * cols
    last = (rows - 1) * cols + np.arange(cols)
    faces = np.concatenate([faces, np.stack([last, np.full(cols, tip),
                                             (last + 1 - (rows - 1) * cols) % cols
                                             + (rows - 1) * cols], -1)])
    uvs, uv_faces = _uv_grid(rows, cols)
    uvs = np.concatenate([uvs, [[0.5, 0.0]]])
    tip_uv = len(uvs) - 1
    lu = (rows - 1) * (cols + 1) + np.arange(cols)
    uv_faces = np.concatenate([uv_faces, np.stack([lu, np.full(cols, tip_uv), lu + 1], -1)])
    return _Hair(jh, base, direction, faces, uvs, uv_faces)


def _make_wrinkles(body: BodyModel):
    """Per bending joint: (joint, vertex ids, distance along the lower bone, falloff,
    phase) of the body vertices near the elbows and knees."""
    rv = body.vertices.double().numpy()
    rj = body.rest_joints.double().numpy()
    names = np.array(body.joint_names)[body.weights_idx[:, 0].numpy()]
    out = []
    for side in ("L", "R"):
        for bend, tip, pre in (("lowerarm01", "wrist", ("upperarm", "lowerarm")),
                               ("lowerleg01", "foot", ("upperleg", "lowerleg"))):
            j, jt = _joint(body, f"{bend}.{side}"), _joint(body, f"{tip}.{side}")
            axis = rj[jt] - rj[j]
            axis /= np.linalg.norm(axis)
            rel = rv - rj[j]
            s = rel @ axis
            radial = np.linalg.norm(rel - s[:, None] * axis, axis=1)
            sel = np.array([n.startswith(pre) and n.endswith(side) for n in names])
            sel &= (np.abs(s) < 2.5 * WRINKLE_REACH) & (radial < 0.12)
            idx = np.flatnonzero(sel)
            # The crests wobble around the limb, as real wrinkles do.
            ref = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
            ref /= np.linalg.norm(ref)
            phi = np.arctan2(rel[idx] @ np.cross(axis, ref), rel[idx] @ ref)
            f = np.exp(-(s[idx] / WRINKLE_REACH) ** 2)
            out.append((j, idx, s[idx], f, 0.8 * np.sin(3 * phi)))
    return out
