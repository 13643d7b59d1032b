"""A 1x1x1 convolution of few channels, as one op: the layers of PatchmatchNet's similarity,
pixel-wise view-weight and feature-weight nets (PatchmatchNet §3.3,
:class:`costformer.models.patchmatchnet.PointwiseNet3D`: G → 16 → 8 → 1) when they train.

    y[n, o, *] = Σ_c w[o, c] · x[n, c, *] + b[o]

``x`` is ``[N, Cin, *]`` (the nets': ``[B, C, D, H, W]``), ``w`` ``[Cout, Cin]`` (the conv's
weight flattened), ``b`` ``[Cout]`` or None; ``y`` ``[N, Cout, *]`` is in x's dtype, accumulated in
float32 (float64 for float64 inputs).

Backends: ``reference`` (the channel sum in PyTorch, the truth for the tests) and ``triton``
(``kernels/pointwise_conv.py``): one pass over x and y forward, one backward that reads x and dy,
writes dx and sums dw and db without atomics. The forward is the ``torch.library`` custom op
``costformer::pointwise_conv``, its backward ``costformer::pointwise_conv_backward``; both have
fake kernels. In inference the whole net is one op (:mod:`.pointwise_net`); in training its
BatchNorms need the batch's statistics, so the layers run one by one. There cuDNN ran these
convolutions on NDHWC copies of their volumes, and the last one (to one channel) as a ``gemv``
(12 calls of 206 µs in a graphed training step, H200). On the CPU the model keeps its
``nn.Conv3d`` (the official network's bits): :func:`conv3d` routes a module's call.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn

from ..backend import always, register, resolve, set_auto_order
from .eager import call as call_op
from .triton_kernels import TritonKernels

OP = "pointwise_conv"
MAX_CHANNELS = 64  # kernels/pointwise_conv.py: Cin unrolled, Cout a register tile
_TRITON_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _check_inputs(x: torch.Tensor, w: torch.Tensor, b: Optional[torch.Tensor]) -> None:
    """``ValueError`` naming the expected shapes unless ``x [N, Cin, *]``, ``w [Cout, Cin]``, ``b [Cout]``."""
    if x.dim() < 2:
        raise ValueError(f"x must be [N, Cin, *], got shape {tuple(x.shape)}")
    if w.dim() != 2 or w.shape[1] != x.shape[1]:
        raise ValueError(f"w must be [Cout, Cin] with Cin = {x.shape[1]} (x's channels), got {tuple(w.shape)}")
    if b is not None and tuple(b.shape) != (w.shape[0],):
        raise ValueError(f"b must be [Cout] = [{w.shape[0]}] (w's rows), got {tuple(b.shape)}")


def _compute_dtype(*tensors: Optional[torch.Tensor]) -> torch.dtype:
    return torch.float64 if any(t is not None and t.dtype == torch.float64 for t in tensors) else torch.float32


def pointwise_conv_reference(x: torch.Tensor, w: torch.Tensor, b: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``x [N, Cin, *]``, ``w [Cout, Cin]``, ``b [Cout]`` or None → ``[N, Cout, *]`` in x's dtype
    (module doc); differentiable in every input."""
    _check_inputs(x, w, b)
    dt = _compute_dtype(x, w, b)
    y = torch.einsum("oc,nc...->no...", w.to(dt), x.to(dt))
    if b is not None:
        y = y + b.to(dt).view((1, -1) + (1,) * (x.dim() - 2))
    return y.to(x.dtype)


# ============================================================================================
# triton backend: kernel loading, the torch.library custom ops
# ============================================================================================
_KERNELS = TritonKernels("pointwise_conv", "Triton kernels")


def _triton():
    """The Triton kernel module (imported on first use, see :class:`TritonKernels`)."""
    return _KERNELS.module()


def _rows(x: torch.Tensor) -> torch.Tensor:
    """``[N, C, *]`` as contiguous ``[N, C, S]``."""
    return x.contiguous().view(x.shape[0], x.shape[1], -1)


def _out_shape(x: torch.Tensor, w: torch.Tensor) -> tuple:
    return (x.shape[0], w.shape[0]) + tuple(x.shape[2:])


@torch.library.custom_op("costformer::pointwise_conv", mutates_args=())
def _forward_op(x: torch.Tensor, w: torch.Tensor, b: Optional[torch.Tensor]) -> torch.Tensor:
    """Fused forward: ``x [N, Cin, *]`` (any strides), ``w [Cout, Cin]``, ``b [Cout]`` or None →
    contiguous ``[N, Cout, *]``."""
    _check_inputs(x, w, b)
    y = _triton().pointwise_conv_forward(_rows(x), w.contiguous(), None if b is None else b.contiguous())
    return y.view(_out_shape(x, w))


@_forward_op.register_fake
def _(x, w, b):
    _check_inputs(x, w, b)
    return x.new_empty(_out_shape(x, w))


@torch.library.custom_op("costformer::pointwise_conv_backward", mutates_args=())
def _backward_op(dy: torch.Tensor, x: torch.Tensor, w: torch.Tensor, need_dx: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``dy [N, Cout, *]``, ``x [N, Cin, *]``, ``w [Cout, Cin]`` → (dx in x's shape and dtype, or
    ``[0]`` without ``need_dx``; ``[dw, db]`` flat, ``[(Cin + 1)·Cout]`` float32)."""
    n, cout = x.shape[0], w.shape[0]
    dx, dwb = _triton().pointwise_conv_backward(dy.to(x.dtype).contiguous().view(n, cout, -1), _rows(x),
                                                w.contiguous(), need_dx)
    return (dx.view(x.shape) if need_dx else x.new_empty(0)), dwb


@_backward_op.register_fake
def _(dy, x, w, need_dx):
    cin, cout = w.shape[1], w.shape[0]
    return x.new_empty(x.shape if need_dx else (0,)), x.new_empty(((cin + 1) * cout,), dtype=torch.float32)


def _setup_context(ctx, inputs, output):
    x, w, b = inputs
    ctx.b_dtype = None if b is None else b.dtype
    ctx.save_for_backward(x, w)


def _backward(ctx, dy):
    x, w = ctx.saved_tensors
    need_dx = ctx.needs_input_grad[0]
    dx, dwb = call_op(_backward_op, dy, x, w, need_dx)
    cout, cin = w.shape
    dw = dwb[: cout * cin].view(cout, cin).to(w.dtype)
    db = dwb[cin * cout:].to(ctx.b_dtype) if ctx.b_dtype is not None else None
    return (dx if need_dx else None), dw, db


_forward_op.register_autograd(_backward, setup_context=_setup_context)


@torch.compiler.assume_constant_result
def _triton_reason(on_cuda: bool) -> Optional[str]:
    """Why the Triton kernels cannot run on this device type (``None``: they can); a constant to
    ``torch.compile``."""
    return _KERNELS.reason(on_cuda)


def _can_run_triton(x: torch.Tensor, w: torch.Tensor, b: Optional[torch.Tensor]) -> Optional[str]:
    tensors = [t for t in (x, w, b) if t is not None]
    if any(t.dtype not in _TRITON_DTYPES for t in tensors):
        return (f"dtypes {sorted({str(t.dtype) for t in tensors})}; the kernels read float32/bfloat16/float16 "
                "(float64: reference)")
    devices = {t.device for t in tensors}
    if len(devices) != 1:
        return f"inputs on several devices: {sorted(map(str, devices))}"
    if x.dim() >= 2 and w.dim() == 2 and max(x.shape[1], w.shape[0]) > MAX_CHANNELS:
        return f"{x.shape[1]} → {w.shape[0]} channels: the kernels take at most {MAX_CHANNELS} each way"
    return _triton_reason(x.is_cuda)


def pointwise_conv_triton(x: torch.Tensor, w: torch.Tensor, b: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``triton`` backend of :func:`pointwise_conv`: the fused forward and backward."""
    _check_inputs(x, w, b)
    return call_op(_forward_op, x, w, b)


# ============================================================================================
# public op: the single dispatch point, and a module's call routed through it
# ============================================================================================
def pointwise_conv(x: torch.Tensor, w: torch.Tensor, b: Optional[torch.Tensor] = None, *,
                   backend: Optional[str] = None) -> torch.Tensor:
    """``y[:, o] = Σ_c w[o, c]·x[:, c] + b[o]``: ``x [N, Cin, *]``, ``w [Cout, Cin]``, ``b [Cout]``
    or None → ``[N, Cout, *]`` in x's dtype (see :func:`pointwise_conv_reference`); ``backend``
    overrides the switch."""
    _, fn = resolve(OP, x, w, b, backend=backend)
    return fn(x, w, b)


def _is_pointwise(conv: nn.Module) -> bool:
    """A plain 1x1x1 ``nn.Conv3d``: kernel 1, stride 1, no padding, dilation 1, no groups."""
    return (isinstance(conv, nn.Conv3d) and tuple(conv.kernel_size) == (1, 1, 1) and tuple(conv.stride) == (1, 1, 1)
            and tuple(conv.padding) == (0, 0, 0) and tuple(conv.dilation) == (1, 1, 1) and conv.groups == 1)


def conv3d(conv: nn.Conv3d, x: torch.Tensor) -> torch.Tensor:
    """``conv(x)``, through :func:`pointwise_conv` where ``conv`` is 1x1x1 and a fused backend runs
    (on a GPU); else the module itself (cuDNN on a GPU, the official bits on the CPU). Under
    autocast x goes in the autocast dtype, so y comes out in it as the conv's would; the weights
    stay float32 (the kernels accumulate in float32 either way)."""
    if _is_pointwise(conv):
        w = conv.weight.view(conv.out_channels, conv.in_channels)
        backend, fn = resolve(OP, x, w, conv.bias)
        if backend != "reference":
            if torch.is_autocast_enabled(x.device.type):
                x = x.to(torch.get_autocast_dtype(x.device.type))
            return fn(x, w, conv.bias)
    return conv(x)


register(OP, "reference", pointwise_conv_reference, always)
register(OP, "triton", pointwise_conv_triton, _can_run_triton)
set_auto_order(OP, ("triton",))
