"""Render a trained avatar through a motion: PNG frames, an MP4 or GIF, and render timing.

Outputs of ``animate_run(RUN, "walk")`` (``<name>`` is the motion's name or the pose file's
stem, with ``_turntable`` appended for an orbiting camera)::

    RUN/animate/<name>.mp4 (or .gif)   the video
    RUN/animate/<name>/frames/00000.png ...
    RUN/animate/<name>.json            frames, render fps, backend, device, stage, ...

Each file is written atomically (temporary file in the same folder + ``os.replace``).
"""

from __future__ import annotations

import io as _io
import math
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from gavatar_cl import backend as _backend
from gavatar_cl.animate.motion import (
    DEFAULT_TURNTABLE_FRAMES,
    STATIC_POSES,
    MotionError,
    load_motion,
    motion_label,
)
from gavatar_cl.data import io

FORMATS = ("mp4", "gif")
_UP = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def subject_camera(subject, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(K [3, 3] at ``size`` x ``size``, world-to-camera [4, 4]) of the subject's camera:
    the test split's (the training camera's, for a subject without one), first frame.

    K is rescaled as for training (:func:`gavatar_cl.train.runs.scaled_intrinsics`), so a
    render at the run's image size matches what training saw."""
    from gavatar_cl.train.runs import scaled_intrinsics

    sp = subject["test" if "test" in subject.splits else "train"]
    K = scaled_intrinsics(sp, size)
    E = torch.as_tensor(np.asarray(sp.extrinsics)[0] if np.ndim(sp.extrinsics) == 3
                        else sp.extrinsics, dtype=torch.float64)
    return K, E


def _axis_rotation(axis, angle: float) -> torch.Tensor:
    """4x4 rotation by ``angle`` radians about the unit ``axis`` (Rodrigues)."""
    a = torch.as_tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    k = torch.tensor([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]],
                     dtype=torch.float64)
    R = torch.eye(3, dtype=torch.float64) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    M = torch.eye(4, dtype=torch.float64)
    M[:3, :3] = R
    return M


def orbit_extrinsics(world2cam: torch.Tensor, n: int, pivot, up) -> torch.Tensor:
    """[n, 4, 4] world-to-camera matrices of the camera carried once round the vertical
    line through ``pivot`` (direction ``up``), frame i at 360 i / n degrees, so a loop of
    the video does not repeat a frame. Positive angles turn counter-clockwise seen from
    above, as :func:`gavatar_cl.data.synth.camera`'s ``yaw``."""
    E0 = torch.as_tensor(world2cam, dtype=torch.float64)
    c = torch.as_tensor(pivot, dtype=torch.float64)
    T, Ti = torch.eye(4, dtype=torch.float64), torch.eye(4, dtype=torch.float64)
    T[:3, 3], Ti[:3, 3] = c, -c
    # The camera moves by M = T(c) R T(-c); its world-to-camera matrix is E0 inv(M).
    out = [E0 @ (T @ _axis_rotation(up, -2 * math.pi * i / n) @ Ti) for i in range(n)]
    return torch.stack(out) if out else E0.new_zeros(0, 4, 4)


def device_name(backend: str) -> str:
    """The device a backend renders on, in words."""
    if backend == "opencl":
        from gavatar_cl.cl import get_runtime

        return get_runtime().name
    return f"CPU (torch {torch.__version__})"


def _to_uint8(img: torch.Tensor) -> np.ndarray:
    """[3, H, W] in [0, 1] -> [H, W, 3] uint8, rounded to nearest."""
    return (img.clamp(0, 1).permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)


class _VideoFile:
    """An MP4 written to a hidden temporary name beside ``path`` and moved into place on
    :meth:`commit`, so a reader never sees a half-written video."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]):
        path.parent.mkdir(parents=True, exist_ok=True)
        # The suffix stays .mp4: OpenCV picks the container from the file name.
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".mp4")
        os.close(fd)
        self.path, self.tmp = path, Path(tmp)
        # MPEG-4 needs even dimensions (FFmpeg silently crops odd ones): odd sizes get their
        # last row / column repeated.
        self.size = (size[0] + size[0] % 2, size[1] + size[1] % 2)
        self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"),
                                      float(fps), self.size)
        if not self.writer.isOpened():
            self.abort()
            raise OSError(f"{path}: OpenCV cannot write MP4 (mp4v) video here")

    def write(self, rgb: np.ndarray) -> None:
        h, w = rgb.shape[:2]
        if (w, h) != self.size:
            rgb = cv2.copyMakeBorder(rgb, 0, self.size[1] - h, 0, self.size[0] - w,
                                     cv2.BORDER_REPLICATE)
        self.writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    def commit(self) -> None:
        self.writer.release()
        if self.tmp.stat().st_size == 0:
            self.abort()
            raise OSError(f"{self.path}: OpenCV wrote an empty video")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self.tmp, 0o644 & ~umask)  # mkstemp makes 0600
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        writer = getattr(self, "writer", None)
        if writer is not None:
            writer.release()
        self.tmp.unlink(missing_ok=True)


def gif_bytes(frames: list[np.ndarray], fps: float) -> bytes:
    """An endlessly looping GIF of RGB uint8 frames (Pillow)."""
    from PIL import Image

    if not frames:
        raise ValueError("a GIF needs at least one frame")
    ims = [Image.fromarray(f) for f in frames]
    buf = _io.BytesIO()
    # GIF delays are in 1/100 s; Pillow takes milliseconds and rounds to 10 ms.
    ims[0].save(buf, format="GIF", save_all=True, append_images=ims[1:], loop=0,
                duration=max(20, round(1000 / fps)), disposal=1, optimize=False)
    return buf.getvalue()


def _prune_frames(folder: Path, n: int) -> None:
    """Remove frames numbered >= n left by an earlier, longer animation."""
    if not folder.is_dir():
        return
    for p in folder.glob("*.png"):
        if p.stem.isdigit() and int(p.stem) >= n:
            p.unlink(missing_ok=True)


@torch.no_grad()
def animate_run(run: str | os.PathLike, motion: str | os.PathLike,
                out: str | os.PathLike | None = None, *, size: int | None = None,
                fps: float = 25, fmt: str = "mp4", turntable: bool = False,
                n_frames: int | None = None, backend: str | None = None,
                stage: int | None = None, data: str | os.PathLike | None = None,
                write_frames: bool = True, progress: bool = True) -> dict:
    """Render a trained run's avatar through ``motion`` and write frames and a video.

    Args:
        run: the run folder.
        motion: a motion name or a pose file (:func:`~gavatar_cl.animate.load_motion`).
        out: the video's path (default ``RUN/animate/<name>.<fmt>``); the frames go to
            ``<out without suffix>/frames/`` and the summary to ``<out>.json`` beside it.
        size: square render size (default: the run's training size).
        fps: playback rate of the video.
        fmt: "mp4" (OpenCV, mp4v) or "gif" (Pillow).
        turntable: the camera orbits the subject once over the animation (a static pose
            then gets 48 frames unless ``n_frames`` says otherwise).
        n_frames: frames of the motion (see :func:`~gavatar_cl.animate.load_motion`).
        backend: "opencl" or "torch" (default: the run's).
        stage: the trained stage to render (default: the latest).
        data: the subject folder, if it moved since training.
        write_frames: also write each frame as a PNG.
        progress: show a progress bar.
    Returns a summary: frames, ``fps`` (frames rendered per second of rendering, file
    writing excluded), ``fps_warm`` (the same without the first frame, which includes
    OpenCL kernel builds), seconds, size, backend, device, stage and the paths written.
    Raises:
        MotionError: the motion cannot drive this avatar.
        TrainingError: the run cannot be loaded.
    """
    from tqdm import tqdm

    if fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {FORMATS}, got {fmt!r}")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    if size is not None and not (isinstance(size, int) and 16 <= size <= 4096):
        raise ValueError(f"size must be an integer in [16, 4096], got {size!r}")
    run = Path(run)
    from gavatar_cl.train import load_run

    model, cfg, subject = load_run(run, data=data, stage=stage)
    body = model.body
    be = _backend.resolve(backend or cfg.get("backend"))
    s = int(size or cfg["image_size"])
    static = isinstance(motion, str) and motion in STATIC_POSES
    pose, trans = load_motion(
        motion, body, n_frames, floor=subject.metadata.get("floor_height"),
        static_frames=DEFAULT_TURNTABLE_FRAMES if turntable and static else None)
    n = pose.shape[0]
    label = motion_label(motion) + ("_turntable" if turntable else "")
    video = Path(out) if out is not None else run / "animate" / f"{label}.{fmt}"
    if video.suffix.lower() != f".{fmt}":
        raise ValueError(f"{video}: the video's suffix must be .{fmt}")
    frames_dir = video.with_suffix("") / "frames"
    K, E = subject_camera(subject, s)
    if turntable:
        # Pivot on the root joint over the motion's mean translation: fixed, so a walk in
        # place does not make the camera wobble with the hips.
        pivot = body.rest_joints[0].double() + trans.double().mean(0)
        ext = orbit_extrinsics(E, n, pivot, _UP[body.up_axis])
    else:
        ext = E[None].expand(n, 4, 4)
    bg = tuple(c / 255 for c in subject.metadata.get("background", (255, 255, 255)))
    st = cfg["stage"]

    writer = _VideoFile(video, fps, (s, s)) if fmt == "mp4" else None
    gif_frames: list[np.ndarray] = []
    times: list[float] = []
    # Stage 1's attributes do not depend on the pose: decode once, skin and splat per frame.
    t0 = time.perf_counter()
    cached = model.decode() if not model.use_pose_encoder else None
    t_decode = time.perf_counter() - t0
    bar = tqdm(total=n, unit="frame", desc=f"animate {label}", disable=not progress,
               dynamic_ncols=True)
    try:
        for i in range(n):
            t0 = time.perf_counter()
            r = model.render(None, K, ext[i], s, s, pose=pose[i:i + 1], trans=trans[i:i + 1],
                             backend=be, bg=bg, decoded=cached)
            if not bool(torch.isfinite(r.images).all()):
                raise MotionError(f"frame {i} of {motion}: the render is not finite (a pose "
                                  f"far outside what the avatar was trained on?)")
            img = _to_uint8(r.images[0])
            times.append(time.perf_counter() - t0)
            if write_frames:
                io.write_png(frames_dir / f"{i:05d}.png", img)
            if writer is not None:
                writer.write(img)
            else:
                gif_frames.append(img)
            bar.update(1)
        if writer is not None:
            writer.commit()
        else:
            io.write_bytes(video, gif_bytes(gif_frames, fps))
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        bar.close()
    if write_frames:
        _prune_frames(frames_dir, n)
    total = float(sum(times)) + t_decode  # "fps" pays for stage 1's one decode
    warm = float(sum(times[1:]))
    summary = {
        "run": str(run.resolve()), "motion": str(motion), "name": label, "frames": n,
        "fps": n / total if total > 0 else None,
        "fps_warm": (n - 1) / warm if n > 1 and warm > 0 else None,
        "render_seconds": total, "first_frame_seconds": times[0] if times else None,
        "decode_once_seconds": t_decode if cached is not None else None,
        "size": [s, s], "video_fps": fps, "format": fmt, "turntable": bool(turntable),
        "backend": be, "device": device_name(be), "stage": st,
        "num_gaussians": model.num_gaussians, "video": str(video),
        "frames_dir": str(frames_dir) if write_frames else None,
    }
    io.write_json(video.with_suffix(".json"), summary)
    return summary
