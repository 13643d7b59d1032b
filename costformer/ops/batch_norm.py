"""A BatchNorm followed by ReLU, the tail of every conv block of the backbones (``ConvBnReLU``,
``ConvBnReLU3D``, ``DeconvBnReLU3D``, PatchmatchNet's refinement), as one op:

    y = relu((x − mean[c]) / sqrt(var[c] + eps) · weight[c] + bias[c])

``x`` is ``[N, C, *]`` (2D or 3D maps; a ``channels_last`` / ``channels_last_3d`` map is read and
returned channels last, without a copy); ``bn`` the block's ``nn.BatchNorm{1,2,3}d`` (or the
``nn.Identity`` that :func:`costformer.models.fold_batchnorm` left in its place). In training mode the
statistics are the batch's (mean and biased variance over N and the spatial dims) and the running
estimates move by ``momentum`` towards the batch mean and unbiased variance, as ``nn.BatchNorm``
does; in eval mode they are the running ones.

Backends: ``reference`` (``F.relu(bn(x))``, the module itself: cuDNN on a GPU) and ``triton``
(``kernels/batch_norm.py``), for training mode only. cuDNN's training-mode kernels on NCHW give a
channel one block, so PatchmatchNet's layers of 8 to 16 channels over 20 images of 640x512 keep a
few of the card's multiprocessors busy: on an H200 they took 100 of the 168 ms of its graphed
training step (``benchmarks/profile_model.py --train --graphs``). The fused kernels spread every
channel over the whole grid. The forward is the ``torch.library`` custom op
``costformer::batch_norm_relu`` (outputs y and the batch statistics), its backward
``costformer::batch_norm_relu_backward``; both have fake kernels. Only x is kept for the backward,
as with a BatchNorm and an in-place ReLU (the ReLU's mask is recomputed from x). The running
estimates are updated outside the op, in one ``_foreach_lerp_``.

Decided where nn.BatchNorm leaves a choice: ``momentum=None`` (a cumulative average, which needs the
step count on the host) and ``affine=False`` run the reference.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..backend import always, register, resolve, set_auto_order
from .eager import call as call_op
from .triton_kernels import TritonKernels

OP = "batch_norm_relu"
_TRITON_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _uses_batch_stats(bn: nn.Module) -> bool:
    """Whether ``bn`` normalises by the batch's statistics (``nn.BatchNorm``'s own rule)."""
    return isinstance(bn, nn.modules.batchnorm._BatchNorm) and (
        bn.training or (bn.running_mean is None and bn.running_var is None))


def batch_norm_relu_reference(x: torch.Tensor, bn: nn.Module) -> torch.Tensor:
    """``relu(bn(x))`` (module doc): ``x [N, C, *]`` → the same shape, in place of bn's output."""
    return F.relu(bn(x), inplace=True)


# ============================================================================================
# triton backend: kernel loading, the torch.library custom ops
# ============================================================================================
_KERNELS = TritonKernels("batch_norm", "Triton kernels")


def _triton():
    """The Triton kernel module (imported on first use, see :class:`TritonKernels`)."""
    return _KERNELS.module()


def _channels_last(x: torch.Tensor) -> bool:
    """Whether ``x [N, C, *]`` is kept channels last (a ``channels_last`` / ``channels_last_3d`` map
    that is not also plain contiguous): the kernels then read it as ``[M, C]`` in place."""
    fmt = {4: torch.channels_last, 5: torch.channels_last_3d}.get(x.dim())
    return fmt is not None and x.shape[1] > 1 and x.is_contiguous(memory_format=fmt) and not x.is_contiguous()


def _layout_like(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``t`` (x's shape) in the layout the kernels take for ``x``: channels last, or contiguous."""
    if _channels_last(x):
        return t.contiguous(memory_format=torch.channels_last if x.dim() == 4 else torch.channels_last_3d)
    return t.contiguous()


def _rows(x: torch.Tensor) -> torch.Tensor:
    """``x`` as the kernels read it: ``[M, C]`` channels last (:func:`_channels_last`), else
    contiguous ``[N, C, S]``. ``x`` must already be in that layout (:func:`_layout_like`)."""
    if _channels_last(x):
        return x.movedim(1, -1).reshape(-1, x.shape[1])
    return x.contiguous().view(x.shape[0], x.shape[1], -1)


def _unrows(rows: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """The kernels' output ``rows`` (:func:`_rows` of ``like``'s layout) as ``like``'s shape and layout."""
    if _channels_last(like):
        shape = (like.shape[0], *like.shape[2:], like.shape[1])
        return rows.view(shape).movedim(-1, 1)
    return rows.view(like.shape)


def _empty_like_layout(x: torch.Tensor) -> torch.Tensor:
    """An uninitialised tensor of x's shape in the layout the op returns for ``x`` (its fake kernels)."""
    return _layout_like(x, x.new_empty(x.shape))


def _check(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> None:
    if x.dim() < 2:
        raise ValueError(f"x must be [N, C, *], got shape {tuple(x.shape)}")
    c = x.shape[1]
    if weight.shape != (c,) or bias.shape != (c,):
        raise ValueError(f"weight and bias must be [C] = [{c}] (x's channels), got {tuple(weight.shape)} "
                         f"and {tuple(bias.shape)}")
    if x.numel() // max(c, 1) < 2:
        raise ValueError(f"batch statistics need more than 1 value per channel, got input of shape {tuple(x.shape)}")


@torch.library.custom_op("costformer::batch_norm_relu", mutates_args=())
def _forward_op(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                eps: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``x [N, C, *]``, ``weight``, ``bias [C]`` float32 → (y in x's shape and dtype, channels last
    where x is, else contiguous; batch mean, invstd, unbiased variance ``[C]`` float32)."""
    _check(x, weight, bias)
    y, mean, invstd, var = _triton().batch_norm_relu_forward(_rows(x), weight.contiguous(), bias.contiguous(), eps,
                                                             channels_last=_channels_last(x))
    return _unrows(y, x), mean, invstd, var


@_forward_op.register_fake
def _(x, weight, bias, eps):
    _check(x, weight, bias)
    stat = x.new_empty((x.shape[1],), dtype=torch.float32)
    return _empty_like_layout(x), stat, stat.clone(), stat.clone()


@torch.library.custom_op("costformer::batch_norm_relu_backward", mutates_args=())
def _backward_op(dy: torch.Tensor, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, mean: torch.Tensor,
                 invstd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``dy``, ``x [N, C, *]``, ``weight``, ``bias``, ``mean``, ``invstd [C]`` float32 → (dx in x's
    shape, dtype and layout (channels last or contiguous, as the forward's y), dweight, dbias
    ``[C]`` float32)."""
    dx, dw, db = _triton().batch_norm_relu_backward(_rows(_layout_like(x, dy.to(x.dtype))), _rows(x),
                                                    weight.contiguous(), bias.contiguous(), mean, invstd,
                                                    channels_last=_channels_last(x))
    return _unrows(dx, x), dw, db


@_backward_op.register_fake
def _(dy, x, weight, bias, mean, invstd):
    return _empty_like_layout(x), weight.new_empty(weight.shape), bias.new_empty(bias.shape)


def _setup_context(ctx, inputs, output):
    x, weight, bias, _ = inputs
    _, mean, invstd, var = output
    ctx.mark_non_differentiable(mean, invstd, var)
    ctx.save_for_backward(x, weight, bias, mean, invstd)


def _backward(ctx, dy, *_stats):
    x, weight, bias, mean, invstd = ctx.saved_tensors
    dx, dw, db = call_op(_backward_op, dy, x, weight, bias, mean, invstd)
    return dx, dw.to(weight.dtype), db.to(bias.dtype), None


_forward_op.register_autograd(_backward, setup_context=_setup_context)


@torch.compiler.assume_constant_result
def _triton_reason(on_cuda: bool) -> Optional[str]:
    """Why the Triton kernels cannot run on this device type (``None``: they can); a constant to
    ``torch.compile``."""
    return _KERNELS.reason(on_cuda)


def _can_run_triton(x: torch.Tensor, bn: nn.Module) -> Optional[str]:
    if not _uses_batch_stats(bn):
        return "no batch statistics (eval mode, or folded): the module itself runs"
    if not bn.affine:
        return "affine=False (no weight and bias): the reference runs it"
    if bn.track_running_stats and bn.momentum is None:
        return "momentum=None (a cumulative average over the step count): the reference runs it"
    if x.dtype not in _TRITON_DTYPES:
        return f"x {x.dtype}; the fused kernels read float32/bfloat16/float16 (float64: reference)"
    if bn.weight.dtype != torch.float32 or bn.bias.dtype != torch.float32:
        return f"weight {bn.weight.dtype}, bias {bn.bias.dtype}: the kernels take float32 parameters"
    if x.dim() < 2 or x.shape[1] != bn.num_features or x.numel() // max(x.shape[1], 1) < 2:
        return f"x of shape {tuple(x.shape)} for {bn.num_features} features: the reference says why"
    devices = {x.device, bn.weight.device}
    if len(devices) != 1:
        return f"x and the BatchNorm on several devices: {sorted(map(str, devices))}"
    return _triton_reason(x.is_cuda)


def batch_norm_relu_triton(x: torch.Tensor, bn: nn.Module) -> torch.Tensor:
    """``triton`` backend of :func:`batch_norm_relu` (training mode): the fused forward, then the
    running estimates' update (``nn.BatchNorm``'s: ``r ← r + momentum·(batch − r)``)."""
    y, mean, _, var = call_op(_forward_op, x, bn.weight, bn.bias, float(bn.eps))
    if bn.training and bn.track_running_stats:  # (the running estimates exist exactly then)
        with torch.no_grad():
            bn.num_batches_tracked.add_(1)
            torch._foreach_lerp_([bn.running_mean, bn.running_var], [mean, var], float(bn.momentum))
    return y


# ============================================================================================
# public op: the single dispatch point
# ============================================================================================
def batch_norm_relu(x: torch.Tensor, bn: nn.Module, *, backend: Optional[str] = None) -> torch.Tensor:
    """``relu(bn(x))`` for ``x [N, C, *]`` and a BatchNorm (or the Identity a fold left): see the
    module doc; ``backend`` overrides the switch. With running statistics (eval mode) or a folded
    BatchNorm there is nothing to fuse: the module itself runs, whichever backend is asked for."""
    if not _uses_batch_stats(bn):
        return batch_norm_relu_reference(x, bn)
    _, fn = resolve(OP, x, bn, backend=backend)
    return fn(x, bn)


register(OP, "reference", batch_norm_relu_reference, always)
register(OP, "triton", batch_norm_relu_triton, _can_run_triton)
set_auto_order(OP, ("triton",))
