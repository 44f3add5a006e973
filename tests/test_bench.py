"""The benchmarks' quick modes run, verify their own results and write JSON: they cannot
rot unnoticed. (Speed targets are checked by the benchmarks themselves, not here.)"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, out: Path, *extra: str) -> dict:
    res = subprocess.run([sys.executable, str(ROOT / "bench" / script), "--quick", "--json",
                          str(out), *extra], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "device" in res.stdout.lower()
    return json.loads(out.read_text())


def test_fps_quick(tmp_path):
    d = _run("fps.py", tmp_path / "fps.json")
    assert {(r["scene"], r["backend"]) for r in d["results"]} == {
        (s, b) for s in ("avatar", "general") for b in ("opencl", "torch")}
    for r in d["results"]:
        assert r["forward"]["fps"] > 0 and r["forward_backward"]["fps"] > 0
        # float32 against float64: discontinuity flips (depth order, 1/255) stay rare
        assert r["error_vs_float64_reference"]["psnr_db"] > 50
    assert d["environment"]["opencl_device"]


@pytest.mark.parametrize("script", ["sort.py", "skin.py"])
def test_other_benchmarks_quick(tmp_path, script):
    d = _run(script, tmp_path / "out.json")
    assert d["results"]
    if script == "sort.py":
        assert all(r["correct"] for r in d["results"].values())
