"""LPIPS (Zhang et al. 2018, "The Unreasonable Effectiveness of Deep Features as a Perceptual
Metric"), AlexNet variant with the "v0.1" linear layers, in plain torch.

Nothing is ever downloaded: the weights come only from a local file or directory that the
user names (``--lpips-weights PATH``). Accepted layouts, all read with
``torch.load(..., weights_only=True, map_location="cpu")``:

(a) one state dict holding torchvision's AlexNet feature keys (``features.{0,3,6,8,10}.
    {weight,bias}``) and the lpips package's linear keys (``lin{0..4}.model.1.weight``, each
    ``[1, C, 1, 1]``). This is what :func:`save_weights` writes and what
    ``LPIPS().state_dict()`` holds. The lpips package's whole-module state dict is accepted
    too: ``net.sliceK.N.*`` is torchvision's ``features.N.*`` (the lpips package cuts
    torchvision's ``features`` into slices without renumbering), ``lins.K.*`` duplicates
    ``linK.*``, and ``scaling_layer.{shift,scale}`` must hold the standard constants. A
    leading ``module.`` (DataParallel) is stripped and torchvision's ``classifier.*`` is
    ignored.
(b) a directory with torchvision's ``alexnet-owt-7be5be79.pth`` (any single ``alexnet*.pth``)
    plus the lpips package's ``alex.pth`` (its ``weights/v0.1/alex.pth``).
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

__all__ = ["LPIPS", "LPIPSWeightsError", "load_state_dict", "save_weights"]

# The lpips package's ScalingLayer constants (v0.1): applied to inputs already in [-1, 1].
SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)
# lpips.normalize_tensor's eps: added to the channel norm, not inside the square root.
EPS = 1e-10

# torchvision AlexNet ``features`` index -> conv weight shape. Indices are kept as torchvision
# numbers them so that state-dict keys match its checkpoint without renaming.
_CONV_SHAPES: dict[int, tuple[int, int, int, int]] = {
    0: (64, 3, 11, 11),
    3: (192, 64, 5, 5),
    6: (384, 192, 3, 3),
    8: (256, 384, 3, 3),
    10: (256, 256, 3, 3),
}
# Channels at the five taps (after each conv's ReLU), i.e. the linear layers' inputs.
TAP_CHANNELS = (64, 192, 384, 256, 256)
# lpips's alexnet wrapper: which slice (1-based) each torchvision features index lands in.
_SLICE_OF_INDEX = {0: 1, 3: 2, 6: 3, 8: 4, 10: 5}
# Smallest H and W that survive conv1 (11x11 s4 p2) and two 3x3 s2 max-pools.
MIN_SIZE = 31


class LPIPSWeightsError(ValueError):
    """A weights path that is missing, unreadable, or does not hold LPIPS-AlexNet weights."""


def _expected_shapes() -> dict[str, tuple[int, ...]]:
    shapes: dict[str, tuple[int, ...]] = {}
    for i, s in _CONV_SHAPES.items():
        shapes[f"features.{i}.weight"] = s
        shapes[f"features.{i}.bias"] = (s[0],)
    for k, c in enumerate(TAP_CHANNELS):
        shapes[f"lin{k}.model.1.weight"] = (1, c, 1, 1)
    return shapes


EXPECTED_SHAPES = _expected_shapes()


class _Lin(nn.Module):
    """1x1 conv, no bias. ``model.0`` stands where the lpips package has a Dropout (off at
    evaluation, and unwanted in a loss), so the weight's key is ``linK.model.1.weight``."""

    def __init__(self, channels: int):
        super().__init__()
        self.model = nn.Sequential(nn.Identity(), nn.Conv2d(channels, 1, 1, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


class LPIPS(nn.Module):
    """LPIPS distance, AlexNet / v0.1.

    Inputs are images in **[0, 1]**. Inside, they are mapped to [-1, 1] (``2x - 1``) and then
    through the LPIPS scaling layer ``(x - shift) / scale`` with shift ``(-.030, -.088,
    -.188)`` and scale ``(.458, .448, .450)``, which is what the published linear weights were
    trained on. (The original GaussianAvatar code fed [0, 1] images to ``lpips.LPIPS`` without
    ``normalize=True``, i.e. skipped the [0, 1] -> [-1, 1] step; this module does not.)

    Per tap (after each of AlexNet's five conv+ReLU): unit-normalise over channels
    (``f / (||f|| + 1e-10)``), square the difference of the two images' features, apply the
    non-negative 1x1 linear layer, average over space; sum the five.

    ``LPIPS()`` is randomly initialised (a metric only in shape); use :meth:`from_file` for the
    real one, which comes back frozen (no parameter gradients) in eval mode. Gradients flow to
    the inputs, so it serves as a training loss. No input clamping is done, so out-of-range
    inputs are processed as given.
    """

    def __init__(self) -> None:
        super().__init__()
        c = [s[0] for s in _CONV_SHAPES.values()]
        self.features = nn.Sequential(
            nn.Conv2d(3, c[0], 11, stride=4, padding=2),  # 0
            nn.ReLU(),  # 1  tap
            nn.MaxPool2d(3, 2),  # 2
            nn.Conv2d(c[0], c[1], 5, padding=2),  # 3
            nn.ReLU(),  # 4  tap
            nn.MaxPool2d(3, 2),  # 5
            nn.Conv2d(c[1], c[2], 3, padding=1),  # 6
            nn.ReLU(),  # 7  tap
            nn.Conv2d(c[2], c[3], 3, padding=1),  # 8
            nn.ReLU(),  # 9  tap
            nn.Conv2d(c[3], c[4], 3, padding=1),  # 10
            nn.ReLU(),  # 11 tap
        )
        self._taps = (1, 4, 7, 9, 11)
        for k, ch in enumerate(TAP_CHANNELS):
            self.add_module(f"lin{k}", _Lin(ch))
        # Not persistent: they are fixed constants, so they stay out of the state dict.
        self.register_buffer("shift", torch.tensor(SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(SCALE).view(1, 3, 1, 1), persistent=False)

    @property
    def lins(self) -> list[_Lin]:
        return [getattr(self, f"lin{k}") for k in range(len(TAP_CHANNELS))]

    @classmethod
    def from_state_dict(cls, state: Mapping[str, torch.Tensor], source: str = "<state dict>"
                        ) -> LPIPS:
        """Build a frozen, eval-mode LPIPS from a state dict in any accepted key layout."""
        m = cls()
        m.load_state_dict(canonical_state_dict(state, source))
        m.requires_grad_(False)
        return m.eval()

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> LPIPS:
        """Load from a weights file or directory (see the module docstring for layouts).

        Raises :class:`LPIPSWeightsError` naming the path and every missing, unexpected or
        wrongly shaped key, or saying that the path does not exist / cannot be read.
        """
        return cls.from_state_dict(load_state_dict(path), str(path))

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """LPIPS distance of ``a`` and ``b``, both ``[B, 3, H, W]`` in [0, 1]; returns ``[B]``."""
        if a.shape != b.shape or a.dim() != 4 or a.shape[1] != 3:
            raise ValueError(f"LPIPS wants two [B, 3, H, W] images of one shape, got "
                             f"{tuple(a.shape)} and {tuple(b.shape)}")
        if min(a.shape[-2:]) < MIN_SIZE:
            raise ValueError(f"LPIPS (AlexNet) needs H, W >= {MIN_SIZE}, got {tuple(a.shape)}")
        n = a.shape[0]
        # One pass over both images halves the number of conv launches.
        x = (torch.cat([a, b]) * 2 - 1 - self.shift) / self.scale
        total = a.new_zeros(n)
        k = 0
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in self._taps:
                # vector_norm's backward gives 0 (not NaN, as sqrt(sum(x^2)) would) where all
                # channels are zero, which matters when LPIPS is a loss; the value is the same.
                f = x / (torch.linalg.vector_norm(x, dim=1, keepdim=True) + EPS)
                d = (f[:n] - f[n:]) ** 2
                total = total + self.lins[k](d).mean(dim=(1, 2, 3))
                k += 1
        return total


def _read(path: Path) -> dict[str, torch.Tensor]:
    try:
        # map_location: the lpips package's alex.pth was saved from CUDA tensors.
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # any unpickling / format error: report it against the file
        raise LPIPSWeightsError(f"LPIPS weights file {path} could not be read: {e}") from e
    if not isinstance(obj, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()
    ):
        raise LPIPSWeightsError(f"LPIPS weights file {path} is not a state dict "
                                f"(a mapping of names to tensors), got {type(obj).__name__}")
    return dict(obj)


def load_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read the raw (not yet canonicalised) state dict from a file or directory."""
    p = Path(path)
    if not p.exists():
        raise LPIPSWeightsError(f"LPIPS weights not found: {p} does not exist")
    if not p.is_dir():
        return _read(p)
    nets = sorted(q for q in p.glob("alexnet*.pth") if q.is_file())
    lin = p / "alex.pth"
    problems = []
    if len(nets) != 1:
        problems.append("no torchvision alexnet*.pth (e.g. alexnet-owt-7be5be79.pth)" if not nets
                        else f"several alexnet*.pth, which is ambiguous: "
                             f"{', '.join(q.name for q in nets)}")
    if not lin.is_file():
        problems.append("no lpips alex.pth (the v0.1 linear layers)")
    if problems:
        raise LPIPSWeightsError(f"LPIPS weights directory {p}: " + "; ".join(problems))
    state = _read(nets[0])
    for k, v in _read(lin).items():
        if k in state and not torch.equal(state[k], v):
            raise LPIPSWeightsError(f"LPIPS weights directory {p}: key {k} differs between "
                                    f"{nets[0].name} and alex.pth")
        state[k] = v
    return state


_SLICE_KEY = re.compile(r"^net\.slice(\d)\.(\d+)\.(weight|bias)$")
_LINS_KEY = re.compile(r"^lins\.(\d)\.(.*)$")


def canonical_state_dict(state: Mapping[str, torch.Tensor], source: str = "<state dict>"
                         ) -> dict[str, torch.Tensor]:
    """Map any accepted key layout to layout (a) and check it; float32, on the CPU.

    Raises :class:`LPIPSWeightsError` naming ``source`` and all problems found at once.
    """
    out: dict[str, torch.Tensor] = {}
    problems: list[str] = []
    unexpected: list[str] = []
    bad: set[str] = set()  # canonical keys already reported, so not also called missing
    for key, v in state.items():
        k = key
        while k.startswith("module."):
            k = k[len("module."):]
        if k.startswith("classifier."):  # torchvision's ImageNet head: not used by LPIPS
            continue
        if k in ("scaling_layer.shift", "scaling_layer.scale"):
            want = torch.tensor(SHIFT if k.endswith("shift") else SCALE).view(1, 3, 1, 1)
            if v.shape != want.shape or not torch.allclose(v.float().cpu(), want, atol=1e-6):
                problems.append(f"{key} is not the LPIPS v0.1 constant {want.flatten().tolist()}")
            continue
        m = _SLICE_KEY.match(k)
        if m:
            sl, idx = int(m.group(1)), int(m.group(2))
            if _SLICE_OF_INDEX.get(idx) == sl:
                k = f"features.{idx}.{m.group(3)}"
        m = _LINS_KEY.match(k)
        if m:
            k = f"lin{m.group(1)}.{m.group(2)}"
        if k not in EXPECTED_SHAPES:
            unexpected.append(key)
            continue
        if k in out or k in bad:
            # The lpips module's state dict holds each linear weight twice (linK and lins.K).
            if k in out and not torch.equal(out[k], v.to(out[k].dtype).cpu()):
                problems.append(f"{key} disagrees with another key that also maps to {k}")
            continue
        if tuple(v.shape) != EXPECTED_SHAPES[k]:
            problems.append(f"{key} has shape {list(v.shape)}, expected {list(EXPECTED_SHAPES[k])}")
            bad.add(k)
            continue
        if not v.is_floating_point():
            problems.append(f"{key} has dtype {v.dtype}, expected floating point")
            bad.add(k)
            continue
        v = v.detach().to("cpu", torch.float32)
        if not bool(torch.isfinite(v).all()):
            problems.append(f"{key} has non-finite entries")
            bad.add(k)
            continue
        if k.startswith("lin") and bool((v < 0).any()):
            # v0.1 weights are trained clamped at 0; negatives mean some other file.
            problems.append(f"{key} has negative entries (LPIPS linear weights are >= 0)")
            bad.add(k)
            continue
        out[k] = v
    missing = [k for k in EXPECTED_SHAPES if k not in out and k not in bad]
    if missing:
        problems.insert(0, "missing keys: " + ", ".join(missing))
    if unexpected:
        problems.append("unexpected keys: " + ", ".join(unexpected))
    if problems:
        raise LPIPSWeightsError(f"LPIPS weights {source} are not AlexNet-LPIPS v0.1 weights: "
                                + "; ".join(problems))
    return out


def save_weights(module: LPIPS, path: str | os.PathLike) -> None:
    """Write ``module``'s weights as layout (a), atomically (temp file, then os.replace), so a
    crash never leaves a half-written file under ``path``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu").contiguous() for k, v in module.state_dict().items()}
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(state, tmp)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
