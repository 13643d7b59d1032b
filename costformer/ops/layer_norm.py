"""LayerNorm over a token's channels (the last axis), as CostFormer's transformer layers, patch
embeddings and heads apply it (eqs. 5, 12–18), forward and backward:

    y = (x − mean) / sqrt(var + eps) · weight + bias   over each row of ``x [..., E]``

Backends: ``reference`` (``F.layer_norm``) and ``triton`` (``kernels/layer_norm.py``, E <= 128): many
rows a program, where ATen gives every row a block of its own — the 82 LayerNorms of a
CostFormer-PatchmatchNet training forward at 640x512 (E = 4 to 64, a few MiB each) took 133 µs each
on an H200 (``benchmarks/results/profile_train_graphed_cudnn_batch_norm_NVIDIA_H200.txt``). The
forward is the ``torch.library`` custom op ``costformer::layer_norm`` (outputs y and the rows' mean
and rstd), its backward ``costformer::layer_norm_backward``; both have fake kernels.

Dtypes as ``F.layer_norm``'s: under CUDA autocast the result is float32 (LayerNorm autocasts to
float32), otherwise x's dtype; x is read in its own dtype either way (no cast pass), statistics in
float32.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from ..backend import always, register, resolve, set_auto_order
from .eager import call as call_op
from .triton_kernels import TritonKernels

OP = "layer_norm"
MAX_CHANNELS = 128  # kernels/layer_norm.py holds a row in one program's tile
_TRITON_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def layer_norm_reference(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float) -> torch.Tensor:
    """``F.layer_norm`` over the last axis: ``x [..., E]``, ``weight``, ``bias [E]`` → x's shape."""
    return F.layer_norm(x, (x.shape[-1],), weight, bias, eps)


def _out_dtype(x: torch.Tensor) -> torch.dtype:
    """``F.layer_norm``'s result dtype: CUDA autocast runs LayerNorm in float32; CPU autocast leaves
    it in the input's dtype."""
    return torch.float32 if x.is_cuda and torch.is_autocast_enabled("cuda") else x.dtype


# ============================================================================================
# triton backend: kernel loading, the torch.library custom ops
# ============================================================================================
_KERNELS = TritonKernels("layer_norm", "Triton kernels")


def _triton():
    """The Triton kernel module (imported on first use, see :class:`TritonKernels`)."""
    return _KERNELS.module()


def _check(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> None:
    if x.dim() < 1:
        raise ValueError("x must have a channel axis, [..., E]")
    e = x.shape[-1]
    if weight.shape != (e,) or bias.shape != (e,):
        raise ValueError(f"weight and bias must be [E] = [{e}] (x's last axis), got {tuple(weight.shape)} "
                         f"and {tuple(bias.shape)}")


@torch.library.custom_op("costformer::layer_norm", mutates_args=())
def _forward_op(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float,
                out_dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``x [..., E]``, ``weight``, ``bias [E]`` → (y, contiguous, x's shape, ``out_dtype``; the rows'
    mean and rstd, ``[M]`` float32 with M = x.numel() / E)."""
    _check(x, weight, bias)
    e = x.shape[-1]
    y, mean, rstd = _triton().layer_norm_forward(x.contiguous().view(-1, e), weight.contiguous(), bias.contiguous(),
                                                 eps, out_dtype)
    return y.view(x.shape), mean, rstd


@_forward_op.register_fake
def _(x, weight, bias, eps, out_dtype):
    _check(x, weight, bias)
    m = x.numel() // max(x.shape[-1], 1)
    return x.new_empty(x.shape, dtype=out_dtype), x.new_empty((m,), dtype=torch.float32), \
        x.new_empty((m,), dtype=torch.float32)


@torch.library.custom_op("costformer::layer_norm_backward", mutates_args=())
def _backward_op(dy: torch.Tensor, x: torch.Tensor, weight: torch.Tensor, mean: torch.Tensor,
                 rstd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``dy``, ``x [..., E]``, ``weight [E]``, ``mean``, ``rstd [M]`` → (dx in x's shape and dtype,
    ``[dweight; dbias]`` ``[2, E]`` float32)."""
    e = x.shape[-1]
    dx, dwb = _triton().layer_norm_backward(dy.contiguous().view(-1, e), x.contiguous().view(-1, e),
                                            weight.contiguous(), mean, rstd)
    return dx.view(x.shape), dwb


@_backward_op.register_fake
def _(dy, x, weight, mean, rstd):
    return x.new_empty(x.shape), weight.new_empty((2, x.shape[-1]), dtype=torch.float32)


def _setup_context(ctx, inputs, output):
    x, weight, bias, _, _ = inputs
    _, mean, rstd = output
    ctx.mark_non_differentiable(mean, rstd)
    ctx.save_for_backward(x, weight, mean, rstd)
    ctx.bias_dtype = bias.dtype


def _backward(ctx, dy, *_stats):
    x, weight, mean, rstd = ctx.saved_tensors
    dx, dwb = call_op(_backward_op, dy, x, weight, mean, rstd)
    return dx, dwb[0].to(weight.dtype), dwb[1].to(ctx.bias_dtype), None, None


_forward_op.register_autograd(_backward, setup_context=_setup_context)


@torch.compiler.assume_constant_result
def _triton_reason(on_cuda: bool) -> Optional[str]:
    """Why the Triton kernels cannot run on this device type (``None``: they can); a constant to
    ``torch.compile``."""
    return _KERNELS.reason(on_cuda)


def _can_run_triton(x, weight, bias, eps) -> Optional[str]:
    if weight is None or bias is None:
        return "no affine weight or bias: the reference runs it"
    if x.dtype not in _TRITON_DTYPES or weight.dtype not in _TRITON_DTYPES or bias.dtype not in _TRITON_DTYPES:
        return f"x {x.dtype}, weight {weight.dtype}, bias {bias.dtype}; the kernels read float32/bfloat16/float16"
    if x.dim() < 1 or x.shape[-1] > MAX_CHANNELS:
        return f"E = {x.shape[-1] if x.dim() else 0} channels > {MAX_CHANNELS} (a row is one program's tile)"
    if tuple(weight.shape) != (x.shape[-1],) or tuple(bias.shape) != (x.shape[-1],):
        return f"weight {tuple(weight.shape)}, bias {tuple(bias.shape)} for x [..., {x.shape[-1]}]: the reference says why"
    devices = {x.device, weight.device, bias.device}
    if len(devices) != 1:
        return f"inputs on several devices: {sorted(map(str, devices))}"
    return _triton_reason(x.is_cuda)


def layer_norm_triton(x, weight, bias, eps):
    """``triton`` backend of :func:`layer_norm`."""
    return call_op(_forward_op, x, weight, bias, float(eps), _out_dtype(x))[0]


# ============================================================================================
# public op: the single dispatch point
# ============================================================================================
def layer_norm(x: torch.Tensor, weight: Optional[torch.Tensor], bias: Optional[torch.Tensor], eps: float, *,
               backend: Optional[str] = None) -> torch.Tensor:
    """LayerNorm of ``x [..., E]`` over its last axis with ``weight``, ``bias [E]`` (module doc);
    ``backend`` overrides the switch."""
    _, fn = resolve(OP, x, weight, bias, eps, backend=backend)
    return fn(x, weight, bias, eps)


register(OP, "reference", layer_norm_reference, always)
register(OP, "triton", layer_norm_triton, _can_run_triton)
set_auto_order(OP, ("triton",))
