"""What every benchmark shares: the environment line, medians, atomic JSON output."""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import sys
import tempfile
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results"


def environment() -> dict:
    """Device, library versions and date, printed and stored with every result."""
    from gavatar_cl.cl import get_runtime

    try:
        device = get_runtime().name
    except RuntimeError as exc:  # no OpenCL: the torch backend still runs
        device = f"none ({exc})"
    return {"opencl_device": device, "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
            "cpu_count": os.cpu_count(),
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}


def print_environment(env: dict) -> None:
    print(f"OpenCL device: {env['opencl_device']}")
    print(f"torch {env['torch']} ({env['torch_threads']} threads), Python {env['python']}, "
          f"{env['cpu_count']} CPUs, {env['date']}")


def median(xs) -> float:
    return float(statistics.median(xs))


def write_json(path: str | Path, data: dict) -> Path:
    """Write ``data`` to ``path`` atomically (temp file + rename): a crash leaves no half file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return path


def ensure_importable() -> None:
    """Let ``python bench/x.py`` run from a source checkout without installing."""
    try:
        import gavatar_cl  # noqa: F401
    except ImportError:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
