"""Every kernel and variant under Oclgrind, a strict OpenCL simulator, against the reference.

PoCL runs a work-group's items as loops on a CPU, which hides the races, missing barriers
and out-of-bounds accesses a GPU exposes. Oclgrind interprets each work-item separately and
checks every global and local memory access against its buffer's bounds and, with
``OCLGRIND_DATA_RACES=1`` (set here), every data race and barrier divergence. Any report it
logs fails the test that ran the kernel, and the results must still match the reference
within the tolerances of the PoCL tests (this module calls those tests' bodies on the
Oclgrind device). Small cases of each stage (every projection variant, the SSIM loss), in
the CPU layouts and in the GPU layouts (``Runtime.is_cpu`` off: scan work-groups with
barriers, many-block sorts, blend ``GAVATAR_BLEND_ROWS`` 1..16, the multi-row skinning
reduction), plus kernels/peak.cl.
Oclgrind shares no host memory, so every case takes the copy path of cl/bridge.py (device
buffers), and its compiler is not PoCL's, so the portable math (``CLANG_BUILTINS=0``).

Left off: Oclgrind's uninitialised-value plugin (``OCLGRIND_UNINITIALIZED``), which crashes
on LLVM's ``freeze`` instruction in Debian's build (21.10) on optimised code. The runtime
builds unoptimised code for Oclgrind anyway (``Runtime.build_options``: that build stops
at the ``llvm.experimental.noalias.scope.decl`` intrinsic of optimised inlining), and
there the plugin runs but reports reads of buffer contents that were verifiably written
(the keys of a second binning run, read back and equal to the expected ones): false
reports, so it stays off. ``OCLGRIND_CHECK_API`` is on; the one API error pyopencl itself
provokes (probing an NVIDIA-only ``clGetDeviceInfo`` parameter) is ignored by its exact
text. Partial-gradient variants (``GRAD_*`` = 0) only remove code; the blend's are run
once (test_rasterize_partial_gradients), the projection's not.

Oclgrind must be installed (``apt-get install oclgrind``; tests/conftest.py registers its
ICD): without it these tests fail and say so, since a silent skip would let CI pass without
the check. ``GAVATAR_SKIP_OCLGRIND=1`` skips them on a machine that cannot install it.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys

import numpy as np
import pyopencl as cl
import pytest
import torch

import tests.test_lbs as lbs_tests
import tests.test_raster_stages as stages
import tests.test_rasterize as raster_tests
import tests.test_sort as sort_tests
import tests.test_ssim as ssim_tests
from gavatar_cl.cl import icd, reset_runtime
from gavatar_cl.cl.device import Runtime
from gavatar_cl.ops import lbs as ops_lbs
from gavatar_cl.ops import project as ops_project
from gavatar_cl.ops import scan as scan_mod
from gavatar_cl.ops import sort as sort_mod
from gavatar_cl.ops.scan import exclusive_scan_tensor
from gavatar_cl.ops.sort import radix_sort
from gavatar_cl.reference.sort import radix_sort as radix_sort_ref
from tests.helpers import camera, random_scene

pytestmark = pytest.mark.oclgrind

SKIP_ENV = "GAVATAR_SKIP_OCLGRIND"
HOW_TO_INSTALL = (
    "Oclgrind, the OpenCL simulator these tests run every kernel on, was not found as an "
    "OpenCL platform. Install it with `apt-get install oclgrind` (Debian/Ubuntu; .ci/run "
    "does this) and run pytest again: tests/conftest.py registers its ICD "
    "(liboclgrind-rt-icd.so) through OCL_ICD_VENDORS. Where it cannot be installed, "
    f"{SKIP_ENV}=1 skips these tests."
)
# pyopencl asks every device for NVIDIA's compute capability (pyopencl.characterize) and
# takes the refusal as "not NVIDIA"; Oclgrind's API check reports that refusal.
_PYOPENCL_PROBE = re.compile(
    r"Oclgrind - OpenCL runtime error detected\s+Function: clGetDeviceInfo\s+"
    r"Error:\s+CL_INVALID_VALUE\s+For argument 'param_name'\s*")


class Oclgrind:
    """The Oclgrind runtime and the test's captured stderr, where Oclgrind prints its
    reports (the plugins' and the runtime's own, fatal errors included)."""

    def __init__(self, rt: Runtime, capfd):
        self.rt, self._capfd = rt, capfd

    def new_reports(self) -> str:
        self.rt.queue.finish()
        return _PYOPENCL_PROBE.sub("", self._capfd.readouterr().err).strip()

    def run(self, fn, *args, **kwargs):
        """``fn(*args, **kwargs)``; fails with Oclgrind's reports if it printed any."""
        self.new_reports()  # anything before this case is not its doing
        try:
            return fn(*args, **kwargs)
        finally:
            reports = self.new_reports()
            if reports:
                pytest.fail(f"Oclgrind reported (in {getattr(fn, '__name__', fn)}):\n"
                            + reports[:12000], pytrace=False)


@pytest.fixture(scope="module")
def oclgrind_runtime():
    if os.environ.get(SKIP_ENV) == "1":
        pytest.skip(f"{SKIP_ENV}=1: the Oclgrind checks were not run")
    try:
        platforms = [p for p in cl.get_platforms() if p.name.strip() == "Oclgrind"]
    except cl.Error:
        platforms = []
    if not platforms:
        lib = icd.oclgrind_library()
        seen = f"its library is at {lib}" if lib else "its library was not found either"
        pytest.fail(f"{HOW_TO_INSTALL} ({seen}; OCL_ICD_VENDORS="
                    f"{os.environ.get('OCL_ICD_VENDORS')!r})", pytrace=False)
    with pytest.MonkeyPatch.context() as mp:
        # Oclgrind reads these when a context is created (its plugins are per context)
        mp.setenv("OCLGRIND_DATA_RACES", "1")
        mp.setenv("OCLGRIND_CHECK_API", "1")
        for var in ("OCLGRIND_UNINITIALIZED", "OCLGRIND_QUICK", "OCLGRIND_MAX_ERRORS",
                    "OCLGRIND_LOG", "GAVATAR_BRIDGE"):
            mp.delenv(var, raising=False)  # quick mode would skip work-groups; log: stderr
        ctx = cl.Context(platforms[0].get_devices())
        rt = reset_runtime(ctx)
        try:
            yield rt
        finally:
            reset_runtime()  # the next test gets the default device (PoCL) again


@pytest.fixture
def oclgrind(oclgrind_runtime, capfd):
    return Oclgrind(oclgrind_runtime, capfd)


@pytest.fixture(params=["cpu", "gpu"])
def layout(request, oclgrind, monkeypatch):
    """The launch layouts ops/ choose for CPU devices or for GPUs (Oclgrind reports every
    device type, so both are its own)."""
    monkeypatch.setattr(oclgrind.rt, "is_cpu", request.param == "cpu")
    monkeypatch.setattr(scan_mod, "_CONFIGS", {})  # scan configs are per runtime and layout
    return request.param


def test_runs_on_oclgrind_with_the_copy_path(oclgrind):
    rt = oclgrind.rt
    assert rt.device.platform.name.strip() == "Oclgrind"
    assert not rt.zero_copy  # device buffers, copied: what a discrete GPU gets
    assert rt.base_defines["CLANG_BUILTINS"] == 0


def test_reports_fail_the_test(oclgrind):
    """The checker itself: an out-of-bounds write and a missing barrier are reported."""
    src = """
    __kernel void oob(__global int *out, int n) { out[get_global_id(0) + n] = 1; }
    __kernel void race(__global int *out) {
        __local int s[16];
        int i = get_local_id(0);
        s[i] = i;
        out[get_global_id(0)] = s[(i + 1) % 16];   /* no barrier between */
    }"""
    rt = oclgrind.rt
    prog = cl.Program(rt.context, src).build()
    oob, race = cl.Kernel(prog, "oob"), cl.Kernel(prog, "race")
    buf = cl.Buffer(rt.context, cl.mem_flags.READ_WRITE, 4 * 16)
    oclgrind.new_reports()
    oob(rt.queue, (16,), (16,), buf, np.int32(1))
    assert "Invalid write" in oclgrind.new_reports()
    race(rt.queue, (16,), (16,), buf)
    assert "data race" in oclgrind.new_reports()
    oob(rt.queue, (16,), (16,), buf, np.int32(0))  # in bounds: nothing to report
    assert oclgrind.new_reports() == ""
    with pytest.raises(pytest.fail.Exception, match="Oclgrind reported"):
        oclgrind.run(oob, rt.queue, (16,), (16,), buf, np.int32(1))


def test_icd_registration_in_a_fresh_process(oclgrind, tmp_path):
    """What tests/conftest.py and .ci/run do, from scratch: a generated OCL_ICD_VENDORS
    folder makes pyopencl's bundled loader list Oclgrind, and PoCL (found through
    pyopencl's own folder) is still there and still the device chosen."""
    code = (
        "import os; os.environ.pop('OCL_ICD_VENDORS', None)\n"
        "from pathlib import Path\n"
        "from gavatar_cl.cl import icd\n"
        f"icd.register([icd.oclgrind_library()], folder=Path({str(tmp_path)!r}))\n"
        "import pyopencl as cl\n"
        "from gavatar_cl.cl import get_runtime\n"
        "print(sorted(p.name for p in cl.get_platforms()))\n"
        "print(get_runtime().device.platform.name)\n")
    env = {k: v for k, v in os.environ.items() if k != "PYOPENCL_CTX"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, timeout=120, check=True).stdout.splitlines()
    assert "Oclgrind" in out[0] and "Portable Computing Language" in out[0]
    assert out[1] == "Portable Computing Language"


# -- project, bin ------------------------------------------------------------------------

@pytest.mark.parametrize("case", list(stages.PROJ_CASES))
def test_project(oclgrind, case, layout):
    oclgrind.run(stages.test_project_matches_reference, case)


@pytest.mark.parametrize("case", ["aniso_sh3", "iso_rgb", "cov3d_rgb", "axis_rgb"])
def test_project_lanes(oclgrind, case, monkeypatch):
    """project_fwd's and project_bwd's 16 lanes and their one-Gaussian form: the partly
    filled last work-item (n = 403) reads and writes nothing past the buffers; the same
    bits."""
    oclgrind.run(stages.test_project_lanes_give_the_same_bits, case, monkeypatch)


def test_project_cases_cover_every_cov_mode():
    """PROJ_CASES reach each covariance variant of project.cl (3: axis-aligned)."""
    modes = set()
    for kw in stages.PROJ_CASES.values():
        sc = random_scene(n=2, **kw)
        modes.add(ops_project._variant(sc["scales"], sc["rotations"], sc["cov3D_precomp"],
                                       sc["shs"], camera())["COV_MODE"])
    assert modes == {0, 1, 2, 3}


@pytest.mark.parametrize("sort_mode", ["depth_first", "key64"])
def test_bin(oclgrind, layout, sort_mode):
    oclgrind.run(stages.test_bin_matches_reference, sort_mode)


# -- scan, sort ----------------------------------------------------------------------------

def _sort_case(keys, key_bits=None):
    values = sort_tests._positions(keys.numel())
    sort_tests._check(keys, values, key_bits)
    ours, ref = radix_sort(keys, values, key_bits), radix_sort_ref(keys, values, key_bits)
    assert torch.equal(ours[0], ref[0]) and torch.equal(ours[1], ref[1])


def test_sort_and_scan(oclgrind, layout, monkeypatch):
    """Multi-pass sorts (42-bit keys: 6 passes of 8 bits on GPUs, 4 of 11 on CPUs; 64-bit
    keys: 8) with the scatter scanning the histogram itself (few blocks) and with the
    separate scan launch; on the GPU layout 3000 keys in blocks of 32 make 94 blocks in 2
    work-groups and a histogram of 24064 entries, scanned in chunks with work-groups of 256
    (barriers). Scans of 1, 300 and 10000 entries (the last chunked on GPUs)."""
    rt = oclgrind.rt
    if layout == "gpu":
        monkeypatch.setattr(sort_mod, "_BLOCK_GPU", 32)  # many blocks from few keys
    else:
        monkeypatch.setattr(sort_mod, "_MIN_BLOCK_CPU", 1000)  # two blocks
    monkeypatch.setattr(sort_mod, "_SPLIT", False)  # plain LSD here; the split plan below
    oclgrind.run(_sort_case, sort_tests._keys(600, 32, torch.int32))
    oclgrind.run(_sort_case, sort_tests._keys(500, 64), 64)
    keys = sort_tests._keys(3000, 42)
    keys[::5] = keys[7]  # ties: stability
    monkeypatch.setattr(sort_mod, "_SCAN_IN_SCATTER_MAX", 0)
    _, steps, blocks, _ = sort_mod._plan(rt, keys.numel(), 42)
    assert (blocks, len(steps)) == ((94, 6) if layout == "gpu" else (2, 4))
    oclgrind.run(_sort_case, keys)
    gen = torch.Generator().manual_seed(3)
    for m in (1, 300, 10_000):
        t = torch.randint(-100, 100, (m,), dtype=torch.int32, generator=gen)
        out = oclgrind.run(exclusive_scan_tensor, t)
        assert torch.equal(out, sort_tests._cumsum_excl(t))


def test_split_sort(oclgrind, layout, monkeypatch):
    """The split plan (a radix pass on the top digit, then kernels/sort_bucket.cl per
    bucket), forced on small sizes: 4-bit and 8-bit splits, 2 blocks, buckets of every size
    (empty, one pair, ties, one holding most pairs), odd and even bucket-pass counts
    (42 bits after an 8-bit split: 5 passes; 64 after a 4-bit one: 8) and skipped passes
    (equal low bits)."""
    monkeypatch.setattr(sort_mod, "_SPLIT", layout == "cpu")  # the GPU layout: forced below
    monkeypatch.setattr(sort_mod, "_MIN_SPLIT_N", 2)
    monkeypatch.setattr(sort_mod, "_MIN_BUCKET", 4)
    monkeypatch.setattr(sort_mod, "_MIN_BLOCK_CPU", 1000)
    if layout == "gpu":
        monkeypatch.setattr(sort_mod, "_BLOCK_GPU", 256)
        real = sort_mod._split_bits
        monkeypatch.setattr(sort_mod, "_split_bits",
                            lambda rt, n, p, rb, split=None: real(rt, n, p, rb, True))
    rt = oclgrind.rt
    keys = sort_tests._keys(2500, 42)
    keys[::3] = keys[11]  # one big bucket, ties
    assert sort_mod.layout(keys.numel(), 42, rt)["bucket_passes"] == 5
    assert sort_mod.layout(100, 64, rt)["bucket_passes"] == 8
    oclgrind.run(_sort_case, keys)
    oclgrind.run(_sort_case, sort_tests._keys(100, 64), 64)  # 4-bit split, 8 passes
    oclgrind.run(_sort_case, sort_tests._keys(700, 32, torch.int32))
    oclgrind.run(_sort_case, torch.full((300,), 5 << 30, dtype=torch.int64) + torch.arange(300)
                 .to(torch.int64) % 7 * (1 << 38), 42)


# -- blend -------------------------------------------------------------------------------

# The PoCL test's body on 3 x 3 tiles, the last row and column partial; 200 Gaussians
BLEND_SIZE = dict(W=40, H=36, n=200)


@pytest.mark.parametrize("rows", ["vec", "16", "8", "4", "2", "1"])
def test_blend_every_layout(oclgrind, rows, monkeypatch):
    oclgrind.run(stages.check_blend, "opacity", rows, monkeypatch, **BLEND_SIZE)


@pytest.mark.parametrize("rows", ["vec", "1"])
@pytest.mark.parametrize("case", [c for c in stages.BLEND_CASES if c != "opacity"])
def test_blend_variants(oclgrind, case, rows, monkeypatch):
    """Fixed opacity (pack_splats' variant), the exact alpha gradient, the 0.99 cap."""
    oclgrind.run(stages.check_blend, case, rows, monkeypatch, **BLEND_SIZE)


def test_rasterize_partial_gradients(oclgrind, layout, monkeypatch):
    """The whole pipeline with only the colours' gradient asked for (blend_bwd without
    GRAD_GEOM and GRAD_OPACITY), in each layout."""
    monkeypatch.setenv("GAVATAR_BLEND_ROWS", "vec" if layout == "cpu" else "1")
    oclgrind.run(raster_tests.test_only_required_gradients_are_computed)


# -- ssim ----------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(1, 1, 7, 5), (1, 2, 13, 17)])
@pytest.mark.parametrize("grad_b", [False, True])
def test_ssim(oclgrind, layout, shape, grad_b):
    """kernels/ssim.cl's kernels in each layout: an image smaller than the window and one
    that is not (partial vectors and work-groups along x in both)."""
    oclgrind.run(ssim_tests.test_matches_torch_twin, shape, grad_b)


@pytest.mark.parametrize("grad_b", [False, True])
def test_photometric(oclgrind, layout, grad_b):
    """The photometric pass's variants (STATS sums, the L1 gradient in the backward) in
    each layout."""
    oclgrind.run(ssim_tests.test_photometric_sums_against_float64, (2, 1, 9, 13))
    oclgrind.run(ssim_tests.test_photometric_gradient_is_torchs, (1, 2, 11, 17), grad_b)


def test_ssim_forward_bands(oclgrind, monkeypatch):
    """The CPU's one-launch forward in bands of one row and of 20 (each band's horizontal
    rows in its ring: the ring's reuse and the bands' edges)."""
    oclgrind.run(ssim_tests.test_forward_bands_give_the_same_bits, 1, 64, monkeypatch)


def test_ssim_repeatable(oclgrind):
    a, x = ssim_tests._images(1, 3, 12, 20, seed=3)
    runs = [oclgrind.run(ssim_tests._run, ssim_tests.cl_ssim, a, x, True) for _ in range(2)]
    for u, v in zip(*runs, strict=True):
        assert torch.equal(u, v)


# -- skinning ------------------------------------------------------------------------------

@pytest.mark.parametrize("with_rot", [False, True], ids=["pos", "rot"])
@pytest.mark.parametrize("case", [dict(n=200, k=9, j=24, b=2), dict(n=100, k=16, j=60, b=2)],
                         ids=lambda c: "n{n}-k{k}-j{j}-b{b}".format(**c))
def test_lbs(oclgrind, layout, case, with_rot):
    if layout == "gpu":
        rows, _, _ = ops_lbs._joint_layout(oclgrind.rt, case["n"], case["b"], case["j"],
                                           case["k"], 16 if with_rot else 12)
        assert rows > 1  # the GPU reduction layout: several rows per work-group
    oclgrind.run(lbs_tests.test_kernel_matches_reference, case, with_rot)


# -- kernels/peak.cl ----------------------------------------------------------------------

@pytest.mark.parametrize("vec", [1, 4, 8, 16])
def test_peak_fma(oclgrind, vec):
    rt = oclgrind.rt
    chains, iters, gs, ls = 4, 50, 64, 16
    k = rt.kernel("peak", "fma_peak", {"VEC": vec, "CHAINS": chains})
    out = np.empty(gs, np.float32)
    buf = cl.Buffer(rt.context, cl.mem_flags.WRITE_ONLY, out.nbytes)
    s = np.float32(0.999)
    oclgrind.run(k, rt.queue, (gs,), (ls,), np.int32(iters), s, buf)
    cl.enqueue_copy(rt.queue, out, buf)
    # a <- a s + (1 - s) converges to 1: a_n = 1 + (a_0 - 1) s^n, summed over lanes, chains
    gid = np.arange(gs)
    a0 = (gid[:, None] & 1023) * 1e-3 + np.arange(chains)[None, :] * 1e-2
    want = vec * (1 + (a0 - 1) * 0.999 ** iters).sum(1)
    np.testing.assert_allclose(out, want, rtol=1e-4)


@pytest.mark.parametrize("layout_kernels", [("copy_f4", "read_sum_f4"),
                                            ("copy_chunk_f4", "read_sum_chunk_f4")])
def test_peak_bandwidth(oclgrind, layout_kernels):
    rt = oclgrind.rt
    kcopy, kread = (rt.kernel("peak", name) for name in layout_kernels)
    n4, gs, ls = 1003, 64, 16  # not a multiple of the items: the tails are bounds-checked
    src = np.random.default_rng(0).random(4 * n4, dtype=np.float32)
    mf = cl.mem_flags
    a = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=src)
    b = cl.Buffer(rt.context, mf.READ_WRITE, src.nbytes)
    out = cl.Buffer(rt.context, mf.READ_WRITE, 4 * gs)
    oclgrind.run(kcopy, rt.queue, (gs,), (ls,), np.uint32(n4), a, b)
    oclgrind.run(kread, rt.queue, (gs,), (ls,), np.uint32(n4), a, out)
    copied, sums = np.empty_like(src), np.empty(gs, np.float32)
    cl.enqueue_copy(rt.queue, copied, b)
    cl.enqueue_copy(rt.queue, sums, out)
    np.testing.assert_array_equal(copied, src)
    # float32 sums of <= 4 * ceil(n4 / gs) terms in [0, 1): gamma_64 * 64 is far below 1e-3
    np.testing.assert_allclose(sums.astype(np.float64).sum(), src.astype(np.float64).sum(),
                               rtol=1e-5)
