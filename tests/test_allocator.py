"""Training's allocator policy: glibc's thresholds fixed, so an iteration's freed blocks are
reused instead of faulted in again."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from gavatar_cl.train import allocator

glibc = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")

#: allocate and free 20 blocks of 5 MB, 30 times, touching every page (a training
#: iteration's activations); print the minor page faults that took
CHURN = textwrap.dedent("""
    import resource, sys, torch
    from gavatar_cl.train.allocator import keep_freed_memory
    if sys.argv[1] == "keep":
        assert keep_freed_memory()
    def faults():
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(3):  # warm up torch itself
        [torch.ones(10253, 128) for _ in range(20)]
    f0 = faults()
    for _ in range(30):
        [torch.ones(10253, 128) for _ in range(20)]
    print(faults() - f0)
""")


def _faults(mode: str, **env: str) -> int:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    res = subprocess.run([sys.executable, "-c", CHURN, mode], capture_output=True, text=True,
                         timeout=120, env={**clean, **env})
    assert res.returncode == 0, res.stderr[-2000:]
    return int(res.stdout.split()[-1])


@glibc
def test_freed_blocks_are_reused_not_faulted_in_again():
    """Each 5 MB block is 1282 pages, freed and allocated again 600 times: with the
    thresholds fixed the same pages come back. Both processes start from glibc's initial
    128 KiB mmap threshold, held (MALLOC_MMAP_THRESHOLD_), under which every block is mapped
    and unmapped: the churn faults unless keep_freed_memory's settings replace it. The bound:
    under a tenth of the pages touched (600 x 1282) with them, more without. glibc's dynamic
    threshold is not the baseline: whether it has risen past 5 MB and the trim threshold past
    the churn's 100 MB by then depends on the process's earlier frees (most runs here
    faulted 768030 pages, some none), so it could hide a policy that does nothing."""
    touched = 600 * (10253 * 128 * 4 // 4096)
    small = {"MALLOC_MMAP_THRESHOLD_": "131072"}
    kept, mapped = _faults("keep", **small), _faults("default", **small)
    assert kept < touched / 10 < mapped, (kept, mapped)


def test_the_policy_is_applied_once(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", None)
    calls = []

    class FakeLibc:
        def gnu_get_libc_version(self):
            return b"2.36"

        def mallopt(self, param, value):
            calls.append((param, value))
            return 1

    monkeypatch.setattr(allocator.ctypes, "CDLL", lambda name: FakeLibc())
    assert allocator.keep_freed_memory() and allocator.keep_freed_memory()
    assert calls == [(-3, allocator.MMAP_THRESHOLD), (-1, allocator.TRIM_THRESHOLD)]


def test_not_glibc_changes_nothing(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setattr(allocator.ctypes, "CDLL", lambda name: object())
    assert allocator.keep_freed_memory() is False
