"""Device choice and its bad input: simulators never picked by themselves, devices lacking
what the kernels need, build failures and too little local memory named with the device and
the torch backend as the way on; the copy path forced by GAVATAR_BRIDGE; vendor drivers
without an .icd file registered for the ICD loader (cl/icd.py)."""

from __future__ import annotations

import os

import pyopencl as cl
import pytest

from gavatar_cl.cl import device as device_mod
from gavatar_cl.cl import icd
from gavatar_cl.cl import program as program_mod
from gavatar_cl.cl.bridge import ITEM_GROUP, Transfer
from gavatar_cl.cl.device import Runtime, check_device, get_runtime


class _Platform:
    def __init__(self, name, devices):
        self.name = name
        self._devices = devices
        for d in devices:
            d.platform = self

    def get_devices(self, *args, **kwargs):
        return self._devices


class _Device:
    def __init__(self, name, type_, **kw):
        self.name, self.type = name, type_
        self.available = kw.get("available", 1)
        self.compiler_available = kw.get("compiler_available", 1)
        self.opencl_c_version = kw.get("opencl_c_version", "OpenCL C 1.2 fake")
        self.profile = kw.get("profile", "FULL_PROFILE")
        self.extensions = kw.get("extensions", "")


ALL = cl.device_type.ALL


def _platforms(monkeypatch, *platforms):
    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    monkeypatch.setattr(cl, "get_platforms", lambda: list(platforms))


def test_simulator_is_not_picked_by_itself(monkeypatch):
    """Oclgrind reports every device type, GPU included; the CPU device wins over it."""
    grind = _Device("Oclgrind Simulator", ALL)
    cpu = _Device("cpu", cl.device_type.CPU)
    _platforms(monkeypatch, _Platform("Oclgrind", [grind]), _Platform("PoCL", [cpu]))
    assert device_mod._pick_device() is cpu
    gpu = _Device("gpu", cl.device_type.GPU)
    _platforms(monkeypatch, _Platform("Oclgrind", [grind]), _Platform("PoCL", [cpu]),
               _Platform("NVIDIA CUDA", [gpu]))
    assert device_mod._pick_device() is gpu


def test_only_a_simulator_says_how_to_select_it(monkeypatch):
    _platforms(monkeypatch, _Platform("Oclgrind", [_Device("Oclgrind Simulator", ALL)]))
    with pytest.raises(RuntimeError, match="Only OpenCL simulators") as info:
        device_mod._pick_device()
    assert "PYOPENCL_CTX" in str(info.value) and "set_backend('torch')" in str(info.value)


def test_the_default_device_here_is_not_the_simulator():
    assert not device_mod.is_simulator(get_runtime().device)


@pytest.mark.parametrize("lack,match", [
    (dict(compiler_available=0), "no OpenCL C compiler"),
    (dict(opencl_c_version="OpenCL C 1.1 fake"), "OpenCL C 1.2"),
    (dict(profile="EMBEDDED_PROFILE"), "64-bit integers"),
    (dict(available=0), "unavailable"),
])
def test_device_lacking_what_the_kernels_need(lack, match):
    dev = _Device("Tiny GPU", cl.device_type.GPU, **lack)
    _Platform("Vendor", [dev])
    with pytest.raises(RuntimeError, match=match) as info:
        check_device(dev)
    msg = str(info.value)
    assert "Tiny GPU (Vendor)" in msg and "set_backend('torch')" in msg
    ok = _Device("Tiny GPU", cl.device_type.GPU, profile="EMBEDDED_PROFILE",
                 extensions="cles_khr_int64")
    _Platform("Vendor", [ok])
    check_device(ok)


def test_kernel_needing_more_local_memory_than_the_device_has():
    rt = Runtime(get_runtime().context)  # its own kernel cache
    rt.local_mem_size = 1024
    with pytest.raises(RuntimeError, match="needs .* bytes of local memory") as info:
        rt.kernel("blend_bwd", "blend_bwd", {"ROWS": 1, "GRAD_GEOM": 1, "GRAD_OPACITY": 1,
                                             "GRAD_COLOR": 1})
    msg = str(info.value)
    assert "kernels/blend_bwd.cl" in msg and rt.name in msg and "torch" in msg
    rt.kernel("blend_fwd", "blend_fwd_vec")  # no local memory: fine


def test_build_failure_names_the_device_and_the_way_on():
    ctx = get_runtime().context
    with pytest.raises(RuntimeError, match="building kernels/scan.cl") as info:
        # WG as a broken expression: a syntax error wherever the source uses it
        program_mod.build(ctx, "scan", {}, options=("-DWG=(2+)",))
    msg = str(info.value)
    assert ctx.devices[0].name.strip() in msg and "set_backend('torch')" in msg


def test_pyopencl_ctx_that_matches_nothing(monkeypatch):
    monkeypatch.setenv("PYOPENCL_CTX", "no-such-platform")
    with pytest.raises(RuntimeError, match="PYOPENCL_CTX='no-such-platform'") as info:
        Runtime()
    assert "gavatar info" in str(info.value) and "torch" in str(info.value)


def test_copy_path_forced(monkeypatch):
    ctx = get_runtime().context
    monkeypatch.setenv("GAVATAR_BRIDGE", "copy")
    assert not Runtime(ctx).zero_copy
    monkeypatch.setenv("GAVATAR_BRIDGE", "auto")
    assert Runtime(ctx).zero_copy == bool(ctx.devices[0].host_unified_memory)
    monkeypatch.setenv("GAVATAR_BRIDGE", "mapped")
    with pytest.raises(ValueError, match="GAVATAR_BRIDGE"):
        Runtime(ctx)


# -- drivers without an .icd file ------------------------------------------------------------

def test_vendor_library_without_icd_is_registered(tmp_path, monkeypatch):
    libs = tmp_path / "lib"
    libs.mkdir()
    (libs / "libnvidia-opencl.so.1").write_bytes(b"")
    (libs / "libigdrcl.so").write_bytes(b"")
    vendors = tmp_path / "vendors"
    vendors.mkdir()
    (vendors / "intel.icd").write_text("libigdrcl.so\n")  # Intel's is registered
    monkeypatch.setenv("OCL_ICD_VENDORS", str(vendors))
    found = icd.unregistered_vendor_libraries([libs])
    assert found == {libs / "libnvidia-opencl.so.1": "NVIDIA"}
    out = icd.register(list(found), folder=tmp_path / "out")
    assert out == tmp_path / "out"
    assert os.environ["OCL_ICD_VENDORS"] == str(out)
    files = {p.name: p.read_text().strip() for p in out.iterdir()}
    assert files == {"intel.icd": "libigdrcl.so",
                     "gavatar-libnvidia-opencl.icd": str(libs / "libnvidia-opencl.so.1")}
    assert icd.unregistered_vendor_libraries([libs]) == {}  # now named by an .icd file


def test_register_found_vendors_reports_and_can_be_turned_off(tmp_path, monkeypatch):
    lib = tmp_path / "libamdocl64.so"
    lib.write_bytes(b"")
    monkeypatch.setenv("LD_LIBRARY_PATH", str(tmp_path))
    monkeypatch.setenv("OCL_ICD_VENDORS", str(tmp_path / "none"))
    monkeypatch.setattr(icd, "LAST", icd.LAST)
    monkeypatch.setattr(icd.tempfile, "gettempdir", lambda: str(tmp_path / "tmp"))
    monkeypatch.delenv("GAVATAR_ICD_SCAN", raising=False)
    monkeypatch.delenv("OCL_ICD_FILENAMES", raising=False)
    reg = icd.register_found_vendors()
    assert reg.found == {str(lib): "AMD ROCm"}
    assert "AMD ROCm" in reg.describe() and str(reg.folder) in reg.describe()
    monkeypatch.setenv("GAVATAR_ICD_SCAN", "0")
    assert "off" in icd.register_found_vendors().describe()


@pytest.mark.parametrize("limit", [4096, 48])
def test_launch_items_groups_within_the_kernels_limit(limit, monkeypatch):
    """launch_items: fixed groups of ITEM_GROUP, or the kernel's own smaller limit on the
    device (a GPU kernel heavy in registers), the global size rounded up to a multiple."""
    class FakeKernel:
        def get_work_group_info(self, what, device):
            assert what == cl.kernel_work_group_info.WORK_GROUP_SIZE
            return limit

    seen = []
    monkeypatch.setattr(Transfer, "launch", lambda self, stage, k, g, ls, *a: seen.append((g, ls)))
    k = FakeKernel()
    Transfer(get_runtime()).launch_items("bin", k, 1000)
    Transfer(get_runtime()).launch_items("bin", k, 1)
    ls = min(ITEM_GROUP, limit)
    assert seen == [((-(-1000 // ls) * ls,), (ls,)), ((ls,), (ls,))]
