"""A 1x1 convolution to one output channel, as one op: the last layer of PatchmatchNet's 1x1x1
similarity, pixel-wise view-weight and feature-weight nets (PatchmatchNet §3.3,
:class:`costformer.models.patchmatchnet.PointwiseNet3D`) when they train.

    out[n, *] = Σ_c w[c] · x[n, c, *] + b

``x`` is ``[N, C, *]`` (the nets': ``[B, 8, D, H, W]``), ``w`` ``[C]`` (the conv's weight
flattened), ``b`` ``[1]``; the output ``[N, *]`` is in x's dtype, accumulated in float32 (float64
for float64 inputs).

Backends: ``reference`` (the sum over channels in PyTorch, the truth for the tests) and
``triton`` (``kernels/channel_projection.py``): one pass over x forward, one backward that writes
dx and sums dw and db without atomics. The forward is the ``torch.library`` custom op
``costformer::channel_projection``, its backward ``costformer::channel_projection_backward``;
both have fake kernels. In inference the whole net is one op (:mod:`.pointwise_net`); in training
its BatchNorms need the batch's statistics, so the layers run one by one, and cuDNN ran this one
as a ``gemv`` after an NCDHW→NDHWC copy of x (12 calls of 206 µs in a graphed training step,
H200). On the CPU the model keeps its ``nn.Conv3d`` (the official network's bits).
"""
from __future__ import annotations

from typing import Optional

import torch

from ..backend import always, register, resolve, set_auto_order
from .eager import call as call_op
from .triton_kernels import TritonKernels

OP = "channel_projection"
MAX_CHANNELS = 64  # kernels/channel_projection.py unrolls its channel loop
_TRITON_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _check_inputs(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> None:
    """``ValueError`` naming the expected shapes unless ``x [N, C, *]``, ``w [C]``, ``b [1]``."""
    if x.dim() < 2:
        raise ValueError(f"x must be [N, C, *], got shape {tuple(x.shape)}")
    c = x.shape[1]
    if w.dim() != 1 or w.shape[0] != c:
        raise ValueError(f"w must be [C] = [{c}] (x's channels), got {tuple(w.shape)}")
    if b.dim() != 1 or b.shape[0] != 1:
        raise ValueError(f"b must be [1], got {tuple(b.shape)}")


def _compute_dtype(*tensors: torch.Tensor) -> torch.dtype:
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


def channel_projection_reference(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``x [N, C, *]``, ``w [C]``, ``b [1]`` → ``Σ_c w[c]·x[:, c] + b`` ``[N, *]`` in x's dtype
    (module doc); differentiable in every input."""
    _check_inputs(x, w, b)
    dt = _compute_dtype(x, w, b)
    shape = (1, -1) + (1,) * (x.dim() - 2)
    return ((x.to(dt) * w.to(dt).view(shape)).sum(1) + b.to(dt)).to(x.dtype)


# ============================================================================================
# triton backend: kernel loading, the torch.library custom ops
# ============================================================================================
_KERNELS = TritonKernels("channel_projection", "Triton kernels")


def _triton():
    """The Triton kernel module (imported on first use, see :class:`TritonKernels`)."""
    return _KERNELS.module()


def _rows(x: torch.Tensor) -> torch.Tensor:
    """``[N, C, *]`` as contiguous ``[N, C, S]``."""
    return x.contiguous().view(x.shape[0], x.shape[1], -1)


@torch.library.custom_op("costformer::channel_projection", mutates_args=())
def _forward_op(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Fused forward: ``x [N, C, *]`` (any strides), ``w [C]``, ``b [1]`` → contiguous ``[N, *]``."""
    _check_inputs(x, w, b)
    out = _triton().channel_projection_forward(_rows(x), w.contiguous(), b.contiguous())
    return out.view((x.shape[0],) + tuple(x.shape[2:]))


@_forward_op.register_fake
def _(x, w, b):
    _check_inputs(x, w, b)
    return x.new_empty((x.shape[0],) + tuple(x.shape[2:]))


@torch.library.custom_op("costformer::channel_projection_backward", mutates_args=())
def _backward_op(dout: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``dout [N, *]``, ``x [N, C, *]``, ``w [C]`` → (dx in x's shape and dtype, ``[dw, db]``
    ``[C + 1]`` float32)."""
    n = x.shape[0]
    dx, dwb = _triton().channel_projection_backward(dout.to(x.dtype).contiguous().view(n, -1), _rows(x),
                                                    w.contiguous())
    return dx.view(x.shape), dwb


@_backward_op.register_fake
def _(dout, x, w):
    return x.new_empty(x.shape), x.new_empty((x.shape[1] + 1,), dtype=torch.float32)


def _setup_context(ctx, inputs, output):
    x, w, b = inputs
    ctx.b_dtype = b.dtype
    ctx.save_for_backward(x, w)


def _backward(ctx, dout):
    x, w = ctx.saved_tensors
    dx, dwb = call_op(_backward_op, dout, x, w)
    return dx, dwb[:-1].to(w.dtype), dwb[-1:].to(ctx.b_dtype)


_forward_op.register_autograd(_backward, setup_context=_setup_context)


@torch.compiler.assume_constant_result
def _triton_reason(on_cuda: bool) -> Optional[str]:
    """Why the Triton kernels cannot run on this device type (``None``: they can); a constant to
    ``torch.compile``."""
    return _KERNELS.reason(on_cuda)


def _can_run_triton(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> Optional[str]:
    if any(t.dtype not in _TRITON_DTYPES for t in (x, w, b)):
        return (f"dtypes {sorted({str(t.dtype) for t in (x, w, b)})}; the kernels read float32/bfloat16/float16 "
                "(float64: reference)")
    devices = {t.device for t in (x, w, b)}
    if len(devices) != 1:
        return f"inputs on several devices: {sorted(map(str, devices))}"
    if x.dim() >= 2 and x.shape[1] > MAX_CHANNELS:
        return f"C = {x.shape[1]} channels > {MAX_CHANNELS} (the kernels unroll their channel loop)"
    return _triton_reason(x.is_cuda)


def channel_projection_triton(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``triton`` backend of :func:`channel_projection`: the fused forward and backward."""
    _check_inputs(x, w, b)
    return call_op(_forward_op, x, w, b)


# ============================================================================================
# public op: the single dispatch point
# ============================================================================================
def channel_projection(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, *,
                       backend: Optional[str] = None) -> torch.Tensor:
    """``Σ_c w[c]·x[:, c] + b``: ``x [N, C, *]``, ``w [C]``, ``b [1]`` → ``[N, *]`` in x's dtype (see
    :func:`channel_projection_reference`); ``backend`` overrides the switch."""
    _, fn = resolve(OP, x, w, b, backend=backend)
    return fn(x, w, b)


register(OP, "reference", channel_projection_reference, always)
register(OP, "triton", channel_projection_triton, _can_run_triton)
set_auto_order(OP, ("triton",))
