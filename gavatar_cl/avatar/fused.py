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
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

_mkldnn_ops = getattr(torch.ops, "mkldnn", None)
_HAVE_ONEDNN = bool(torch.backends.mkldnn.is_available()) and _mkldnn_ops is not None and \
    hasattr(_mkldnn_ops, "_linear_pointwise") and hasattr(_mkldnn_ops, "_convolution_pointwise")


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
    def forward(ctx, x: torch.Tensor, skip: int, *params: torch.Tensor) -> torch.Tensor:
        n_layers = len(params) // 2 - 1
        inputs = []  # each layer's input, as the plain path's addmm saves them
        h = x
        for i in range(n_layers):
            if i == skip:
                h = torch.cat([h, x], -1)
            inputs.append(h)
            h = _linear(h, params[2 * i], params[2 * i + 1], relu=True)
        inputs.append(h)
        out = _linear(h, params[-2], params[-1], relu=False)
        ctx.skip, ctx.n_layers = skip, n_layers
        ctx.save_for_backward(*inputs, *params)
        return out

    @staticmethod
    @once_differentiable  # the masks are applied in place: no graph of the backward
    def backward(ctx, grad: torch.Tensor):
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
            if ctx.needs_input_grad[2 + 2 * i]:
                grads[2 * i] = g.t().mm(inputs[i])
            if ctx.needs_input_grad[3 + 2 * i]:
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
        return (gx, None, *grads)


def point_mlp(x: torch.Tensor, layers, head, skip: int) -> torch.Tensor:
    """The point MLP on rows ``x`` [N, d_in] (``layers``: ``nn.Linear`` each followed by a
    ReLU, the input concatenated again before layer ``skip`` (-1: none); ``head``: the last
    ``nn.Linear``). Fused where :func:`fusable`, else the plain layers."""
    params = [t for layer in (*layers, head) for t in (layer.weight, layer.bias)]
    if fusable(x, *params):
        return _PointMLP.apply(x, skip, *params)
    h = x
    for i, layer in enumerate(layers):
        if i == skip:
            h = torch.cat([h, x], -1)
        h = layer(h).relu_()  # in place: the same values, one tensor fewer per layer
    return head(h)


class _ConvReLU(torch.autograd.Function):
    """``relu(conv2d(x, w, b))`` (stride 1, square padding) as one oneDNN primitive."""

    @staticmethod
    def forward(ctx, x, w, b, padding: int):
        out = torch.ops.mkldnn._convolution_pointwise(
            x, w, b, [padding, padding], [1, 1], [1, 1], 1, "relu", [], "")
        ctx.padding = padding
        ctx.save_for_backward(x, w, out)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        x, w, out = ctx.saved_tensors
        g = torch.ops.aten.threshold_backward(grad, out, 0)
        p = ctx.padding
        gx, gw, gb = torch.ops.aten.convolution_backward(
            g, x, w, [w.shape[0]], [1, 1], [p, p], [1, 1], False, [0, 0], 1,
            list(ctx.needs_input_grad[:3]))
        return gx, gw, gb, None


def conv_relu(x: torch.Tensor, conv: torch.nn.Conv2d) -> torch.Tensor:
    """``relu(conv(x))`` for a stride-1, undilated, ungrouped ``conv`` with symmetric
    padding; fused where :func:`fusable`."""
    pad = conv.padding[0]
    if fusable(x, conv.weight, conv.bias) and conv.stride == (1, 1) and \
            conv.dilation == (1, 1) and conv.groups == 1 and conv.padding == (pad, pad) and \
            conv.padding_mode == "zeros":
        return _ConvReLU.apply(x, conv.weight, conv.bias, pad)
    return F.relu(conv(x))
