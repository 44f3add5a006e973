"""The decoder's layers with each ReLU fused into the oneDNN primitive before it.

``F.linear(...).relu_()`` and ``F.conv2d(...).relu()`` are each one matrix product, a bias
copy (``addmm`` writes the bias into its output before the product) and a separate pass of
the activation over a 5 MB (MLP) or 2 MB (feature map) tensor, twice per layer counting
the backward's mask. oneDNN's ``_linear_pointwise`` / ``_convolution_pointwise`` (the ops
torch's inductor fuses to on CPUs) apply bias and ReLU inside the product: the same values
bit for bit (tests/test_fused.py), one pass fewer over memory per layer. The backward is
autograd's own sequence of ops (ReLU mask, then the product's gradients), so the gradients
keep their bits too; the point MLP runs as one autograd node, its masks applied in place.

Used for float32 CPU tensors where torch has oneDNN; anything else (float64 in gradient
checks, other devices) takes the plain ``nn`` path.

``bf16=True`` runs a layer's products, forward and backward, in oneDNN's bfloat16 math mode
(``torch.backends.mkldnn.{matmul,conv}.fp32_precision = "bf16"``, only while the layer runs):
the tensors stay float32, each product's inputs are rounded to bfloat16 (8 significant bits)
and accumulated in float32, as TF32 does on NVIDIA GPUs. On a CPU with AMX-BF16 units the
products run faster (a stage-1 training iteration of the demo 0.88x:
bench/results/train_ab_bf16.json); elsewhere oneDNN may compute them in float32.
:func:`resolve_precision` says which mode a model's ``network_precision`` names here.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

_mkldnn_ops = getattr(torch.ops, "mkldnn", None)
_HAVE_ONEDNN = bool(torch.backends.mkldnn.is_available()) and _mkldnn_ops is not None and \
    hasattr(_mkldnn_ops, "_linear_pointwise") and hasattr(_mkldnn_ops, "_convolution_pointwise")


#: ``network_precision`` values: "auto" (bfloat16 math where the CPU multiplies bfloat16 on
#: AMX units, else float32), "float32" (IEEE products), "bfloat16" (oneDNN's bf16 math mode).
PRECISIONS = ("auto", "float32", "bfloat16")
_BF16_MATH = _HAVE_ONEDNN and hasattr(getattr(torch.backends.mkldnn, "matmul", None),
                                      "fp32_precision")


def native_bf16() -> bool:
    """Whether this CPU has AMX-BF16 tile units (where bfloat16 products are measured faster
    than float32 ones: bench/train_ab.py) and this torch oneDNN's bf16 math mode."""
    amx = getattr(torch.cpu, "_is_amx_tile_supported", None)
    return _BF16_MATH and amx is not None and bool(amx())


def resolve_precision(name: str) -> str:
    """"float32" or "bfloat16": the math a model's ``network_precision`` ``name`` means on
    this machine. ValueError for a name not in :data:`PRECISIONS`, or "bfloat16" on a torch
    without oneDNN's bf16 math mode."""
    if name not in PRECISIONS:
        raise ValueError(f"network_precision: one of {', '.join(PRECISIONS)}, got {name!r}")
    if name == "auto":
        return "bfloat16" if native_bf16() else "float32"
    if name == "bfloat16" and not _BF16_MATH:
        raise ValueError("network_precision: 'bfloat16' needs a torch whose oneDNN has the "
                         "bf16 math mode (torch.backends.mkldnn.matmul.fp32_precision)")
    return name


@contextlib.contextmanager
def onednn_math(bf16: bool):
    """oneDNN's float32 products in bfloat16 math while the block runs (``bf16``), then the
    previous modes again; a no-op for ``bf16=False``."""
    if not bf16:
        yield
        return
    modes = torch.backends.mkldnn.matmul, torch.backends.mkldnn.conv
    saved = [m.fp32_precision for m in modes]
    for m in modes:
        m.fp32_precision = "bf16"
    try:
        yield
    finally:
        for m, v in zip(modes, saved, strict=True):
            m.fp32_precision = v


def fusable(*tensors: torch.Tensor) -> bool:
    """Whether the fused oneDNN path applies: float32 CPU tensors (on a torch with oneDNN)."""
    return _HAVE_ONEDNN and all(t.device.type == "cpu" and t.dtype == torch.float32
                                for t in tensors)


def _linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, relu: bool) -> torch.Tensor:
    return torch.ops.mkldnn._linear_pointwise(x, w, b, "relu" if relu else "none", [], "")


class _PointMLP(torch.autograd.Function):
    """Linear layers with ReLU (and one skip: the input concatenated again before layer
    ``skip``), then a linear head, on rows ``x`` [N, d_in]. ``params``: weight and bias of
    each layer, the head's last."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, skip: int, bf16: bool, *params: torch.Tensor
                ) -> torch.Tensor:
        n_layers = len(params) // 2 - 1
        inputs = []  # each layer's input, as the plain path's addmm saves them
        h = x
        with onednn_math(bf16):
            for i in range(n_layers):
                if i == skip:
                    h = torch.cat([h, x], -1)
                inputs.append(h)
                h = _linear(h, params[2 * i], params[2 * i + 1], relu=True)
            inputs.append(h)
            out = _linear(h, params[-2], params[-1], relu=False)
        ctx.skip, ctx.n_layers, ctx.bf16 = skip, n_layers, bf16
        ctx.save_for_backward(*inputs, *params)
        return out

    @staticmethod
    @once_differentiable  # the masks are applied in place: no graph of the backward
    def backward(ctx, grad: torch.Tensor):
        with onednn_math(ctx.bf16):
            return _PointMLP._backward(ctx, grad)

    @staticmethod
    def _backward(ctx, grad: torch.Tensor):
        n = ctx.n_layers
        saved = ctx.saved_tensors
        inputs, params = saved[:n + 1], saved[n + 1:]
        needs_x = ctx.needs_input_grad[0]
        grads: list[torch.Tensor | None] = [None] * len(params)
        # the same ops as autograd's AddmmBackward0 (weight: grad^T @ input, the weight
        # being the column-major mat2 of addmm; bias: the column sums; input: grad @ W)
        # and ThresholdBackward0, so every gradient has the plain path's bits
        g = grad.contiguous()
        gx = None
        for i in range(n, -1, -1):  # the head (i == n), then the layers back to front
            w = params[2 * i]
            if i < n:
                out = inputs[i + 1] if i + 1 != ctx.skip else inputs[i + 1][:, :w.shape[0]]
                if g.is_contiguous():  # a product's result, ours: masked in place
                    torch.ops.aten.threshold_backward.grad_input(g, out, 0, grad_input=g)
                else:  # the skip's slice: a new tensor, as autograd makes
                    g = torch.ops.aten.threshold_backward(g, out, 0)
            if ctx.needs_input_grad[3 + 2 * i]:
                grads[2 * i] = g.t().mm(inputs[i])
            if ctx.needs_input_grad[4 + 2 * i]:
                grads[2 * i + 1] = g.sum(0)
            if i == 0 and not needs_x:
                break
            gin = g.mm(w)
            if i == ctx.skip:
                width = inputs[i].shape[1] - inputs[0].shape[1]
                gx = gin[:, width:]
                g = gin[:, :width]
            elif i == 0:
                gx = gin if gx is None else gin + gx
            else:
                g = gin
        return (gx, None, None, *grads)


def point_mlp(x: torch.Tensor, layers, head, skip: int, bf16: bool = False) -> torch.Tensor:
    """The point MLP on rows ``x`` [N, d_in] (``layers``: ``nn.Linear`` each followed by a
    ReLU, the input concatenated again before layer ``skip`` (-1: none); ``head``: the last
    ``nn.Linear``). Fused where :func:`fusable`, else the plain layers; ``bf16``: the fused
    path's products in bfloat16 math."""
    params = [t for layer in (*layers, head) for t in (layer.weight, layer.bias)]
    if fusable(x, *params):
        return _PointMLP.apply(x, skip, bf16, *params)
    h = x
    for i, layer in enumerate(layers):
        if i == skip:
            h = torch.cat([h, x], -1)
        h = layer(h).relu_()  # in place: the same values, one tensor fewer per layer
    return head(h)


class _Conv(torch.autograd.Function):
    """``conv2d(x, w, b)`` (stride 1, square padding), with a ReLU inside the oneDNN
    primitive (``relu``), its products in bfloat16 math (``bf16``)."""

    @staticmethod
    def forward(ctx, x, w, b, padding: int, relu: bool, bf16: bool):
        with onednn_math(bf16):
            out = torch.ops.mkldnn._convolution_pointwise(
                x, w, b, [padding, padding], [1, 1], [1, 1], 1, "relu" if relu else "none",
                [], "")
        ctx.padding, ctx.relu, ctx.bf16 = padding, relu, bf16
        ctx.save_for_backward(x, w, out if relu else None)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        x, w, out = ctx.saved_tensors
        g = torch.ops.aten.threshold_backward(grad, out, 0) if ctx.relu else grad
        p = ctx.padding
        with onednn_math(ctx.bf16):
            gx, gw, gb = torch.ops.aten.convolution_backward(
                g, x, w, [w.shape[0]], [1, 1], [p, p], [1, 1], False, [0, 0], 1,
                list(ctx.needs_input_grad[:3]))
        return gx, gw, gb, None, None, None


def _conv_fusable(x: torch.Tensor, conv: torch.nn.Conv2d) -> bool:
    pad = conv.padding[0]
    return fusable(x, conv.weight, conv.bias) and conv.stride == (1, 1) and \
        conv.dilation == (1, 1) and conv.groups == 1 and conv.padding == (pad, pad) and \
        conv.padding_mode == "zeros"


def conv_relu(x: torch.Tensor, conv: torch.nn.Conv2d, bf16: bool = False) -> torch.Tensor:
    """``relu(conv(x))`` for a stride-1, undilated, ungrouped ``conv`` with symmetric
    padding; fused where :func:`fusable` (``bf16``: its products in bfloat16 math)."""
    if _conv_fusable(x, conv):
        return _Conv.apply(x, conv.weight, conv.bias, conv.padding[0], True, bf16)
    return F.relu(conv(x))


def conv2d(x: torch.Tensor, conv: torch.nn.Conv2d, bf16: bool = False) -> torch.Tensor:
    """``conv(x)``; with ``bf16`` (where :func:`fusable`, for the convolutions
    :func:`conv_relu` takes) one oneDNN primitive whose products, forward and backward, run
    in bfloat16 math. Without it the plain layer: the bits it always had."""
    if bf16 and _conv_fusable(x, conv):
        return _Conv.apply(x, conv.weight, conv.bias, conv.padding[0], False, True)
    return conv(x)
