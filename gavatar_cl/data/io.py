"""Atomic, byte-reproducible writers (PNG, NPZ, JSON) shared by the dataset code.

Each file is written to a temporary file in its own folder and moved into place with
``os.replace``, so a reader (or an interrupted run resuming) sees either the whole file or
none. ``np.savez`` stamps the current time into its zip entries; :func:`write_npz` writes
the same ``.npz`` layout with a fixed timestamp so that equal arrays give equal bytes.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from pathlib import Path

import cv2
import numpy as np

_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o644 & ~umask)  # mkstemp makes 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The bytes of an ``.npz`` (readable by ``np.load``) with deterministic zip headers."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as z:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.external_attr = 0o644 << 16
            with z.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arrays[name]),
                                          allow_pickle=False)
    return buf.getvalue()


def write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    write_bytes(path, npz_bytes(arrays))


def write_json(path: str | os.PathLike, obj) -> None:
    write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def write_figure(path: str | os.PathLike, fig, dpi: int | None = None) -> None:
    """Save a matplotlib figure as PNG atomically, and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    write_bytes(path, buf.getvalue())


def read_json(path: str | os.PathLike):
    return json.loads(Path(path).read_text())


def png_bytes(image: np.ndarray) -> bytes:
    """PNG bytes of an RGB [H, W, 3] or grey [H, W] uint8 image (OpenCV stores BGR)."""
    img = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise OSError("OpenCV could not encode a PNG")
    return buf.tobytes()


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an RGB [H, W, 3] or grey [H, W] uint8 image as PNG, atomically."""
    write_bytes(path, png_bytes(image))


def read_png(path: str | os.PathLike, grey: bool = False) -> np.ndarray | None:
    """RGB [H, W, 3] (or grey [H, W]) uint8, or None when OpenCV cannot read the file."""
    flag = cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR
    try:
        img = cv2.imread(str(path), flag)
    except cv2.error:
        return None
    if img is None:
        return None
    return img if grey else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
