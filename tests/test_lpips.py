"""LPIPS (AlexNet, v0.1) built from local weight files: loading layouts, errors, metric
properties, and the input normalisation against an independent float64 computation.

Random weights stand in for the published ones (nothing may be downloaded); the network's
arithmetic does not depend on which weights it holds."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from gavatar_cl.eval.lpips import (
    EXPECTED_SHAPES,
    LPIPS,
    SCALE,
    SHIFT,
    LPIPSWeightsError,
    save_weights,
)


@pytest.fixture(scope="module")
def net() -> LPIPS:
    torch.manual_seed(0)
    m = LPIPS()
    with torch.no_grad():
        for lin in m.lins:  # LPIPS linear weights are non-negative
            lin.model[1].weight.uniform_(0.0, 1.0)
    return m.requires_grad_(False).eval()


@pytest.fixture(scope="module")
def images() -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return torch.rand(2, 3, 64, 64, generator=g), torch.rand(2, 3, 64, 64, generator=g)


def _sd(net: LPIPS) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in net.state_dict().items()}


def _lpips_module_layout(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The key layout of the lpips package's ``LPIPS(net='alex').state_dict()``."""
    slice_of = {0: 1, 3: 2, 6: 3, 8: 4, 10: 5}
    out = {
        "scaling_layer.shift": torch.tensor(SHIFT).view(1, 3, 1, 1),
        "scaling_layer.scale": torch.tensor(SCALE).view(1, 3, 1, 1),
    }
    for k, v in sd.items():
        if k.startswith("features."):
            idx, what = k.split(".")[1:]
            out[f"net.slice{slice_of[int(idx)]}.{idx}.{what}"] = v
    for k, v in sd.items():
        if k.startswith("lin"):
            out[k] = v
    for k, v in sd.items():
        if k.startswith("lin"):
            out[f"lins.{k[3]}{k[4:]}"] = v
    return out


def test_state_dict_is_layout_a(net):
    assert {k: tuple(v.shape) for k, v in net.state_dict().items()} == EXPECTED_SHAPES


def test_accepted_layouts_load_identically(net, images, tmp_path):
    a, b = images
    want = net(a, b)
    sd = _sd(net)

    f_a = tmp_path / "lpips_alex.pth"
    save_weights(net, f_a)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]  # temp file renamed

    f_mod = tmp_path / "lpips_module.pth"
    torch.save({"module." + k: v for k, v in _lpips_module_layout(sd).items()}, f_mod)

    d = tmp_path / "dir"
    d.mkdir()
    tv = {k: v for k, v in sd.items() if k.startswith("features.")}
    tv["classifier.1.weight"] = torch.zeros(4, 4)  # torchvision's head is present and ignored
    torch.save(tv, d / "alexnet-owt-7be5be79.pth")
    torch.save({k: v for k, v in sd.items() if k.startswith("lin")}, d / "alex.pth")

    for src in (f_a, f_mod, d):
        m = LPIPS.from_file(src)
        assert not any(p.requires_grad for p in m.parameters())
        assert torch.equal(m(a, b), want), src


def test_metric_properties(net, images):
    a, b = images
    assert torch.equal(net(a, a), torch.zeros(2))
    assert torch.allclose(net(a, b), net(b, a), rtol=1e-6, atol=0)
    d = net(a, b)
    assert d.shape == (2,) and bool((d > 0).all())
    # Non-square, other batch size.
    assert net(a[:1, :, :40], b[:1, :, :40]).shape == (1,)


def test_gradient_flows_to_input(net, images):
    a, b = images
    x = a.clone().requires_grad_(True)
    net(x, b).sum().backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all())
    assert float(x.grad.abs().max()) > 0
    # At a == b the loss is at its minimum: gradient must be finite (0), not NaN.
    y = a.clone().requires_grad_(True)
    net(y, a.clone()).sum().backward()
    assert bool(torch.isfinite(y.grad).all())


def _reference_f64(sd: dict[str, torch.Tensor], a: torch.Tensor, b: torch.Tensor,
                   normalise: bool = True) -> torch.Tensor:
    """LPIPS written out step by step in float64, independent of the module's code."""
    w = {k: v.double() for k, v in sd.items()}
    shift = torch.tensor(SHIFT, dtype=torch.float64).view(1, 3, 1, 1)
    scale = torch.tensor(SCALE, dtype=torch.float64).view(1, 3, 1, 1)

    def feats(x):
        x = x.double()
        if normalise:
            x = ((x * 2 - 1) - shift) / scale
        out = []
        x = F.relu(F.conv2d(x, w["features.0.weight"], w["features.0.bias"], stride=4, padding=2))
        out.append(x)
        x = F.max_pool2d(x, 3, 2)
        x = F.relu(F.conv2d(x, w["features.3.weight"], w["features.3.bias"], padding=2))
        out.append(x)
        x = F.max_pool2d(x, 3, 2)
        for i in (6, 8, 10):
            x = F.relu(F.conv2d(x, w[f"features.{i}.weight"], w[f"features.{i}.bias"], padding=1))
            out.append(x)
        return out

    total = torch.zeros(a.shape[0], dtype=torch.float64)
    for k, (fa, fb) in enumerate(zip(feats(a), feats(b), strict=True)):
        na = fa / (torch.sqrt((fa**2).sum(1, keepdim=True)) + 1e-10)
        nb = fb / (torch.sqrt((fb**2).sum(1, keepdim=True)) + 1e-10)
        lin = w[f"lin{k}.model.1.weight"].view(1, -1, 1, 1)
        total += (lin * (na - nb) ** 2).sum(1).mean((1, 2))
    return total


def test_matches_float64_reference_with_normalisation(net, images):
    a, b = images
    got = net(a, b).double()
    ref = _reference_f64(net.state_dict(), a, b)
    # Tolerance: float32 has unit roundoff u = 2**-24 ~ 6e-8. Each conv sums K <= 3456
    # products; rounding errors add like a random walk, ~sqrt(K) * u ~ 4e-6 relative per
    # layer, compounding over 5 layers to ~1e-5 (the worst-case bound K * u ~ 2e-4 is not
    # reached in practice). The result is a sum of non-negative terms, and a and b are
    # independent noise so (f_a - f_b) does not cancel: the relative error of the distance
    # stays ~1e-5. rtol 1e-4 leaves a 10x margin, while skipping the [0,1] -> [-1,1] ->
    # scaling-layer step changes the value by far more (checked below), so the test
    # distinguishes them. (Observed on CPU: ~1e-7 relative.)
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-7)
    unnormalised = _reference_f64(net.state_dict(), a, b, normalise=False)
    assert float(((unnormalised - ref).abs() / ref).min()) > 1e-2


def test_bad_files_name_the_key(net, tmp_path):
    sd = _sd(net)
    missing = dict(sd)
    del missing["lin3.model.1.weight"]
    f = tmp_path / "missing.pth"
    torch.save(missing, f)
    with pytest.raises(LPIPSWeightsError, match=r"missing keys: lin3\.model\.1\.weight") as e:
        LPIPS.from_file(f)
    assert str(f) in str(e.value)

    shape = dict(sd)
    shape["features.3.weight"] = torch.zeros(192, 64, 3, 3)
    f = tmp_path / "shape.pth"
    torch.save(shape, f)
    with pytest.raises(LPIPSWeightsError, match=r"features\.3\.weight has shape \[192, 64, 3, 3\]"):
        LPIPS.from_file(f)

    extra = dict(sd, **{"foo.weight": torch.zeros(1)})
    f = tmp_path / "extra.pth"
    torch.save(extra, f)
    with pytest.raises(LPIPSWeightsError, match=r"unexpected keys: foo\.weight"):
        LPIPS.from_file(f)

    neg = dict(sd)
    neg["lin0.model.1.weight"] = -neg["lin0.model.1.weight"] - 1
    f = tmp_path / "neg.pth"
    torch.save(neg, f)
    with pytest.raises(LPIPSWeightsError, match=r"lin0\.model\.1\.weight has negative"):
        LPIPS.from_file(f)

    f = tmp_path / "list.pth"
    torch.save([1, 2], f)
    with pytest.raises(LPIPSWeightsError, match="not a state dict"):
        LPIPS.from_file(f)

    f = tmp_path / "junk.pth"
    f.write_bytes(b"not a torch file")
    with pytest.raises(LPIPSWeightsError, match="could not be read"):
        LPIPS.from_file(f)


def test_missing_paths(tmp_path):
    p = tmp_path / "nope.pth"
    with pytest.raises(LPIPSWeightsError, match="not found") as e:
        LPIPS.from_file(p)
    assert str(p) in str(e.value)
    with pytest.raises(LPIPSWeightsError, match=r"no torchvision alexnet\*\.pth.*no lpips alex"):
        LPIPS.from_file(tmp_path)


def test_input_checks(net, images):
    a, b = images
    with pytest.raises(ValueError, match="one shape"):
        net(a, b[:1])
    with pytest.raises(ValueError, match=">= 31"):
        net(a[..., :30], b[..., :30])
    assert net(a[..., :31, :31], b[..., :31, :31]).shape == (2,)  # the stated minimum works
