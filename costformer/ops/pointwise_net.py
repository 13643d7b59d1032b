"""PatchmatchNet's 1x1x1 per-voxel net (the similarity, pixel-wise view-weight and feature-weight
nets of PatchmatchNet §3.3, :class:`costformer.models.patchmatchnet.PointwiseNet3D`) as one op.

    out[b, d, h, w] = w2 · relu(w1 · relu(w0 · x[b, :, d, h, w] + b0) + b1) + b2

``x`` is ``[B, G, D, H, W]``; ``w0 [C1, G]``, ``b0 [C1]``, ``w1 [C2, C1]``, ``b1 [C2]``, ``w2 [C2]``,
``b2 [1]`` are the three 1x1x1 convolutions with eval-mode BatchNorm folded in
(:func:`pointwise_net_params`; C1 = 16, C2 = 8 in PatchmatchNet); the output is ``[B, D, H, W]`` in
x's dtype, accumulated in float32 (float64 for float64 inputs).

Backends: ``reference`` (three convolutions, the truth) and ``triton`` (``kernels/pointwise_net.py``):
one pass that reads a voxel's G values and writes its one output, keeping no hidden activation
(the reference's ``[B, 16, D, H, W]`` and ``[B, 8, D, H, W]`` are the largest tensors alive at
the PatchmatchNet forward's memory peak). The fused forward is the ``torch.library`` custom op
``costformer::pointwise_net`` with a fake kernel; its gradient recomputes the reference, so
training through it is correct but saves nothing.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..backend import always, register, resolve, set_auto_order
from .eager import call as call_op
from .recompute import recomputed_gradients
from .triton_kernels import TritonKernels

OP = "pointwise_net"
MAX_GROUPS = 64  # kernels/pointwise_net.py unrolls its first layer over the G input channels
MAX_HIDDEN = 64  # C1, C2: the first hidden layer is a [C1, BLOCK] register tile
_TRITON_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _check_inputs(x, w0, b0, w1, b1, w2, b2) -> None:
    """``ValueError`` naming the expected shapes unless the inputs form one net."""
    if x.dim() != 5:
        raise ValueError(f"x must be [B, G, D, H, W], got shape {tuple(x.shape)}")
    g = x.shape[1]
    if w0.dim() != 2 or w0.shape[1] != g:
        raise ValueError(f"w0 must be [C1, G] with G = {g} (x's channels), got {tuple(w0.shape)}")
    c1 = w0.shape[0]
    if w1.dim() != 2 or w1.shape[1] != c1:
        raise ValueError(f"w1 must be [C2, C1] with C1 = {c1} (w0's rows), got {tuple(w1.shape)}")
    c2 = w1.shape[0]
    want = {"b0": (b0, (c1,)), "b1": (b1, (c2,)), "w2": (w2, (c2,))}
    bad = [f"{name} {tuple(t.shape)} (expected {shape})" for name, (t, shape) in want.items() if tuple(t.shape) != shape]
    if b2.numel() != 1:
        bad.append(f"b2 {tuple(b2.shape)} (expected one element, [1])")
    if bad:
        raise ValueError("pointwise net weights of other shapes: " + "; ".join(bad))


def _compute_dtype(*tensors: torch.Tensor) -> torch.dtype:
    """float64 if any input is float64, else float32: the net never accumulates in 16 bits."""
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


def pointwise_net_reference(x, w0, b0, w1, b1, w2, b2):
    """The net as three 1x1x1 convolutions (module doc): ``x [B, G, D, H, W]`` → ``[B, D, H, W]``
    in x's dtype; weights ``w0 [C1, G]``, ``b0 [C1]``, ``w1 [C2, C1]``, ``b1 [C2]``, ``w2 [C2]``,
    ``b2 [1]``. Differentiable in every input."""
    _check_inputs(x, w0, b0, w1, b1, w2, b2)
    dt = _compute_dtype(x, w0, b0, w1, b1, w2, b2)
    c1, c2 = w0.shape[0], w1.shape[0]
    h = F.relu(F.conv3d(x.to(dt), w0.to(dt).reshape(c1, -1, 1, 1, 1), b0.to(dt)))
    h = F.relu(F.conv3d(h, w1.to(dt).reshape(c2, c1, 1, 1, 1), b1.to(dt)))
    out = F.conv3d(h, w2.to(dt).reshape(1, c2, 1, 1, 1), b2.to(dt).reshape(1))
    return out.squeeze(1).to(x.dtype)


# ============================================================================================
# parameters of a PointwiseNet3D
# ============================================================================================
def _fold_block(block: nn.Module, name: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(w [Cout, Cin], b [Cout])`` of a conv → BatchNorm (eval) or conv (bias) → Identity block."""
    conv, bn = block.conv, block.bn
    _check_pointwise_conv(conv, name)
    dt = torch.promote_types(conv.weight.dtype, torch.float32)  # 16-bit weights fold in float32
    w = conv.weight.to(dt).flatten(1)
    bias = conv.bias.to(dt) if conv.bias is not None else None
    if isinstance(bn, nn.Identity):  # folded by costformer.models.inference.fold_batchnorm
        return w, bias if bias is not None else w.new_zeros(w.shape[0])
    if not isinstance(bn, nn.modules.batchnorm._BatchNorm):
        raise ValueError(f"{name}.bn must be a BatchNorm or nn.Identity, got {type(bn).__name__}")
    if bn.training:
        raise ValueError(f"{name}.bn is in training mode: the fused net folds eval-mode statistics (call .eval())")
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError(f"{name}.bn keeps no running statistics (track_running_stats=False): nothing to fold")
    mean, var = bn.running_mean.to(dt), bn.running_var.to(dt)
    scale = torch.rsqrt(var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight.to(dt)
    shift = (bias - mean) * scale if bias is not None else -mean * scale
    if bn.bias is not None:
        shift = shift + bn.bias.to(dt)
    return w * scale.unsqueeze(1), shift


def _check_pointwise_conv(conv: nn.Module, name: str) -> None:
    if not isinstance(conv, nn.Conv3d) or tuple(conv.kernel_size) != (1, 1, 1) or conv.groups != 1:
        raise ValueError(f"{name} must be a 1x1x1 nn.Conv3d without groups, got {conv!r}")


def pointwise_net_params(net: nn.Module):
    """``(w0 [16, G], b0 [16], w1 [8, 16], b1 [8], w2 [8], b2 [1])`` of a ``PointwiseNet3D``-like
    module: ``net.conv0``, ``net.conv1`` (``ConvBnReLU3D``: ``.conv`` then ``.bn``, BatchNorm in eval
    mode or ``nn.Identity`` after ``fold_batchnorm``) and the last conv ``getattr(net, net.last)``,
    with BatchNorm folded in: ``s = γ / sqrt(var + ε)``, ``w' = s·w``, ``b' = s·(b − mean) + β``.

    A few tiny tensor ops and no host sync (it runs every forward); 16-bit weights come back in
    float32, others in their dtype; differentiable in the module's parameters."""
    w0, b0 = _fold_block(net.conv0, "conv0")
    w1, b1 = _fold_block(net.conv1, "conv1")
    last = getattr(net, net.last)
    _check_pointwise_conv(last, net.last)
    if last.out_channels != 1:
        raise ValueError(f"{net.last} must have one output channel, got {last.out_channels}")
    dt = torch.promote_types(last.weight.dtype, torch.float32)
    w2 = last.weight.to(dt).reshape(-1)
    b2 = last.bias.to(dt).reshape(1) if last.bias is not None else w2.new_zeros(1)
    return w0, b0, w1, b1, w2, b2


# ============================================================================================
# triton backend: kernel loading, the torch.library custom op
# ============================================================================================
_KERNELS = TritonKernels("pointwise_net", "Triton kernel")


def _triton():
    """The Triton kernel module (imported on first use, see :class:`TritonKernels`)."""
    return _KERNELS.module()


@torch.library.custom_op("costformer::pointwise_net", mutates_args=())
def _pointwise_net_op(x: torch.Tensor, w0: torch.Tensor, b0: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor,
                      w2: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
    """Fused forward: ``x [B, G, D, H, W]`` (any strides) → contiguous ``[B, D, H, W]``."""
    _check_inputs(x, w0, b0, w1, b1, w2, b2)
    b, g, d, h, w = x.shape
    out = _triton().pointwise_net_forward(x.contiguous().view(b, g, d * h * w), w0.contiguous(), b0.contiguous(),
                                          w1.contiguous(), b1.contiguous(), w2.contiguous(),
                                          b2.contiguous().view(1))
    return out.view(b, d, h, w)


@_pointwise_net_op.register_fake
def _(x, w0, b0, w1, b1, w2, b2):
    _check_inputs(x, w0, b0, w1, b1, w2, b2)
    b, _, d, h, w = x.shape
    return x.new_empty((b, d, h, w))


def _setup_context(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _backward(ctx, grad_out):
    """The reference's gradient, recomputed (the fused forward stored no hidden activation)."""
    return recomputed_gradients(pointwise_net_reference, ctx.saved_tensors, ctx.needs_input_grad, grad_out)


_pointwise_net_op.register_autograd(_backward, setup_context=_setup_context)


@torch.compiler.assume_constant_result
def _triton_reason(on_cuda: bool) -> Optional[str]:
    """Why the Triton kernel cannot run on this device type (``None``: it can). A constant to
    ``torch.compile``, which cannot trace the kernel's first import."""
    return _KERNELS.reason(on_cuda)


def _can_run_triton(x, w0, b0, w1, b1, w2, b2) -> Optional[str]:
    tensors = (x, w0, b0, w1, b1, w2, b2)
    if x.dtype not in _TRITON_DTYPES:
        return f"x is {x.dtype}; the fused kernel takes float32/bfloat16/float16 (float64: reference)"
    if any(t.dtype not in _TRITON_DTYPES for t in tensors[1:]):
        return f"weights of dtypes {sorted({str(t.dtype) for t in tensors[1:]})}; the kernel reads 32- or 16-bit floats"
    devices = {t.device for t in tensors}
    if len(devices) != 1:
        return f"inputs on several devices: {sorted(map(str, devices))}"
    if x.dim() == 5 and x.shape[1] > MAX_GROUPS:
        return f"G = {x.shape[1]} input channels > {MAX_GROUPS} (the kernel unrolls its first layer over them)"
    if w0.dim() == 2 and w1.dim() == 2 and max(w0.shape[0], w1.shape[0]) > MAX_HIDDEN:
        return f"hidden layers of {w0.shape[0]} and {w1.shape[0]} units; the kernel holds at most {MAX_HIDDEN}"
    return _triton_reason(x.is_cuda)


def pointwise_net_triton(x, w0, b0, w1, b1, w2, b2):
    """``triton`` backend of :func:`pointwise_net`: the fused forward, no hidden activation stored."""
    _check_inputs(x, w0, b0, w1, b1, w2, b2)
    return call_op(_pointwise_net_op, x, w0, b0, w1, b1, w2, b2)


# ============================================================================================
# public op: the single dispatch point
# ============================================================================================
def pointwise_net(x, w0, b0, w1, b1, w2, b2, *, backend=None):
    """PatchmatchNet's 1x1x1 net: ``x [B, G, D, H, W]`` → ``[B, D, H, W]``; weights as
    :func:`pointwise_net_params` returns them. See :func:`pointwise_net_reference`; ``backend``
    overrides the switch."""
    args = (x, w0, b0, w1, b1, w2, b2)
    _, fn = resolve(OP, *args, backend=backend)
    return fn(*args)


register(OP, "reference", pointwise_net_reference, always)
register(OP, "triton", pointwise_net_triton, _can_run_triton)
set_auto_order(OP, ("triton",))
