"""Backend choice: ``opencl`` (the kernels) or ``torch`` (the pure-torch reference).

Set per process with :func:`set_backend`, per call with the ``backend=`` argument of the
public functions, or by the environment variable ``GAVATAR_BACKEND``.
"""

from __future__ import annotations

import os

BACKENDS = ("opencl", "torch")
_current: str | None = None


def set_backend(name: str) -> None:
    """Use ``name`` ("opencl" or "torch") for every later call that does not say otherwise."""
    global _current
    _current = _check(name, "set_backend(name)")


def get_backend() -> str:
    """The backend in force: set_backend's, else GAVATAR_BACKEND, else "opencl"."""
    if _current is not None:
        return _current
    return _check(os.environ.get("GAVATAR_BACKEND", "opencl"), "GAVATAR_BACKEND")


def resolve(backend: str | None) -> str:
    """``backend`` if given (validated), else the one in force."""
    return get_backend() if backend is None else _check(backend, "backend")


def _check(name: str, what: str) -> str:
    name = str(name).strip().lower()
    if name not in BACKENDS:
        raise ValueError(f"{what} must be one of {BACKENDS}, got {name!r}")
    return name
