"""The backend registry (gavatar_cl.backend) and the layering it stands for: one table of
stages per backend with identical signatures, the kernels (ops/) and their pure-torch twins
(reference/) never importing each other, and no function-local imports in the library
layers (a lazy import that dodges a cycle hides an upward dependency)."""

from __future__ import annotations

import ast
import dataclasses
import inspect
from pathlib import Path

import pytest
import torch

import gavatar_cl
from gavatar_cl import backend as backend_mod
from gavatar_cl.backend import BACKENDS, Stages, stages

PACKAGE = Path(gavatar_cl.__file__).resolve().parent
STAGE_NAMES = [f.name for f in dataclasses.fields(Stages)]
# The library layers: everything below data, training, evaluation, animation and the CLI.
LIBRARY_DIRS = ("cl", "ops", "reference", "body", "avatar", "compat")
APP_MODULES = ("cli.py", "demo.py", "__main__.py")


def imported_modules(source: str, module: str) -> set[str]:
    """Every module an ``import`` anywhere in ``source`` (the text of ``module``) names,
    with relative imports resolved and ``from pkg import sub`` counted as ``pkg.sub``."""
    out = set()
    package = module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[:len(parts) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return out


def function_local_imports(source: str) -> list[int]:
    """Line numbers of gavatar_cl imports inside a function or class body."""
    lines = []
    for scope in ast.walk(ast.parse(source)):
        if not isinstance(scope, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            continue
        for node in ast.walk(scope):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if any(n.split(".")[0] == "gavatar_cl" or (isinstance(node, ast.ImportFrom)
                                                      and node.level) for n in names):
                lines.append(node.lineno)
    return sorted(set(lines))


def modules_under(sub: str):
    for path in sorted((PACKAGE / sub).rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        yield path, ".".join(rel.parts)


def _touches(names: set[str], forbidden: str) -> bool:
    return any(n == forbidden or n.startswith(forbidden + ".") for n in names)


@pytest.mark.parametrize("src", [
    "import gavatar_cl.reference.lbs",
    "from gavatar_cl.reference.sort import check_sort_args",
    "from gavatar_cl import reference",
    "from ..reference import lbs",
    "def f():\n    from gavatar_cl.reference import lbs\n",
])
def test_import_scan_sees_every_spelling(src):
    assert _touches(imported_modules(src, "gavatar_cl.ops.lbs"), "gavatar_cl.reference")


def test_import_scan_ignores_lookalikes():
    src = "import gavatar_cl.references_x\nfrom gavatar_cl.ops import scan\nimport torch\n"
    assert not _touches(imported_modules(src, "gavatar_cl.ops.lbs"), "gavatar_cl.reference")


@pytest.mark.parametrize("layer,forbidden", [
    ("ops", "gavatar_cl.reference"),
    ("ops", "gavatar_cl.backend"),  # the registry sits above both backends
    ("reference", "gavatar_cl.ops"),
    ("reference", "gavatar_cl.backend"),
])
def test_backends_do_not_import_each_other(layer, forbidden):
    bad = [mod for path, mod in modules_under(layer)
           if _touches(imported_modules(path.read_text(), mod), forbidden)]
    assert list(modules_under(layer)), f"no modules found under {layer}/"
    assert not bad, f"{bad} import {forbidden}"


def test_no_function_local_imports_in_library_layers():
    paths = [p for d in LIBRARY_DIRS for p, _ in modules_under(d)]
    paths += [p for p in sorted(PACKAGE.glob("*.py")) if p.name not in APP_MODULES]
    found = {str(p.relative_to(PACKAGE)): ln for p in paths
             if (ln := function_local_imports(p.read_text()))}
    assert len(paths) > 20
    assert not found, f"function-local gavatar_cl imports (file: lines): {found}"


def test_function_local_scan_sees_nested_and_relative():
    src = ("import torch\nfrom gavatar_cl import checks\n\n"
           "def f():\n    from gavatar_cl.camera import look_at\n\n"
           "class C:\n    def g(self):\n        from . import settings\n"
           "def h():\n    import numpy\n")
    assert function_local_imports(src) == [5, 9]


def test_every_backend_has_every_stage_with_one_signature():
    assert BACKENDS == ("opencl", "torch")
    table = {name: stages(name) for name in BACKENDS}
    for field in STAGE_NAMES:
        sigs = {name: inspect.signature(getattr(st, field)) for name, st in table.items()}
        assert sigs["opencl"] == sigs["torch"], f"{field}: {sigs}"
    for field in STAGE_NAMES:
        assert getattr(table["opencl"], field).__module__.startswith("gavatar_cl.ops.")
        assert getattr(table["torch"], field).__module__.startswith("gavatar_cl.reference.")
    assert STAGE_NAMES == ["project", "bin_gaussians", "blend", "radix_sort", "lbs", "ssim",
                           "photometric", "pipeline"]


def test_stages_follow_the_backend_in_force(monkeypatch):
    monkeypatch.setattr(backend_mod, "_current", None)
    monkeypatch.setenv("GAVATAR_BACKEND", "torch")
    assert stages() is stages("torch")
    backend_mod.set_backend("opencl")
    assert stages() is stages("opencl") and stages(None) is not stages("torch")
    assert stages(" Torch ") is stages("torch")
    with pytest.raises(ValueError, match=r"backend must be one of \('opencl', 'torch'\), "
                                         r"got 'cuda'"):
        stages("cuda")
    with pytest.raises(dataclasses.FrozenInstanceError):
        stages("torch").lbs = None


@pytest.mark.parametrize("be", BACKENDS)
def test_public_sort_and_skinning_dispatch_through_the_registry(be):
    g = torch.Generator().manual_seed(0)
    keys = torch.randint(0, 1 << 20, (3000,), generator=g, dtype=torch.int64)
    values = torch.arange(3000, dtype=torch.int32)
    k, v = gavatar_cl.radix_sort(keys, values, backend=be)
    order = torch.sort(keys, stable=True).indices
    assert torch.equal(k, keys[order]) and torch.equal(v, values[order])
    pts = torch.randn(50, 3, generator=g)
    idx = torch.zeros(50, 1, dtype=torch.int32)
    w = torch.ones(50, 1)
    t = torch.eye(4).repeat(1, 1, 1, 1)
    t[0, 0, :3, 3] = torch.tensor([1.0, -2.0, 0.5])
    y = gavatar_cl.lbs(pts, idx, w, t, backend=be)
    assert torch.allclose(y[0], pts + t[0, 0, :3, 3], atol=1e-6)
    assert torch.equal(y, stages(be).lbs(pts, idx, w, t))
