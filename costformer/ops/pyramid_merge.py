"""One top-down step of PatchmatchNet's feature pyramid (its FPN, PatchmatchNet §3.1) as one op:

    merged = up2(coarse) + lateral_conv(lateral)      (up2: bilinear, scale 2, align_corners=False)
    out    = out_conv(merged)

``coarse`` ``[B, M, h, w]``, ``lateral`` ``[B, Cl, 2h, 2w]``, 1x1 convolutions ``lateral_weight``
``[M, Cl, 1, 1]`` with ``lateral_bias`` ``[M]`` and ``out_weight`` ``[Co, M, 1, 1]`` without bias
(PatchmatchNet: ``inner1`` / ``output2`` at 1/4 scale, ``inner2`` / ``output3`` at 1/2). Returns
``(out, merged)``, ``merged`` None unless ``keep_merged`` (the next step upsamples it).

Backends: ``reference`` — the model's own composition (``F.interpolate``, the lateral convolution
added in place, at inference the last step's lateral in bands of rows: the official network's
values bit for bit on the CPU, and a quarter of the merged map's memory); ``triton``
(``kernels/pyramid_merge.py``): one pass that samples, adds the lateral product and applies the
output convolution in registers, never writing the merged map unless it is kept (at 1/2 scale it
is the pyramid's largest tensor: 64 channels). The fused forward is the ``torch.library`` custom
op ``costformer::pyramid_merge`` with a fake kernel; its gradient recomputes the reference (exact,
saves nothing), so ``auto`` takes the reference itself where a gradient is recorded.

Measured (H100, ``benchmarks/bench_pyramid_merge.py``): the 1/2-scale step of a 1152x864 view
0.126 ms fused against 0.325 eager in fp32 (0.110 against 0.362 in bf16). Decided here: the 1x1
products take TF32 in float32 where cuDNN's convolutions may (``torch.backends.cudnn.allow_tf32``,
PyTorch's default), as the composition's do on a GPU; under autocast they take the autocast dtype,
and the outputs have the dtypes the composition gives (out in the autocast dtype, merged in
coarse's).
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from ..backend import always, register, resolve, set_auto_chooser, set_auto_order
from .eager import call as call_op
from .triton_kernels import TritonKernels
from .weight_cast import weight_as

OP = "pyramid_merge"
BANDS = 4  # the last step's lateral convolution at inference in this many bands of rows (reference) ...
BANDED_FROM = 1 << 20  # ... where the merged map has at least this many values. On the CPU PyTorch runs a 1x1
# conv of more than 20480 input values through oneDNN (with more than one thread) and a smaller one natively, and
# the two round differently: bands of a small map would leave the official network's bits; 2^20 keeps every band
# above it.
MAX_CHANNELS = 128  # M, Cl, Co: the kernel holds [BLOCK, M] tiles in registers
_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _check_inputs(coarse, lateral, lateral_weight, lateral_bias, out_weight) -> None:
    """``ValueError`` naming the expected shapes unless the five tensors fit together."""
    if coarse.dim() != 4 or lateral.dim() != 4:
        raise ValueError(f"coarse and lateral must be [B, C, H, W], got {tuple(coarse.shape)}, {tuple(lateral.shape)}")
    b, m, h, w = coarse.shape
    if lateral.shape[0] != b or tuple(lateral.shape[2:]) != (2 * h, 2 * w):
        raise ValueError(f"lateral must be [{b}, Cl, {2 * h}, {2 * w}] for coarse {tuple(coarse.shape)}, "
                         f"got {tuple(lateral.shape)}")
    cl = lateral.shape[1]
    if tuple(lateral_weight.shape) not in ((m, cl, 1, 1), (m, cl)):
        raise ValueError(f"lateral_weight must be [{m}, {cl}, 1, 1], got {tuple(lateral_weight.shape)}")
    if lateral_bias is not None and tuple(lateral_bias.shape) != (m,):
        raise ValueError(f"lateral_bias must be [{m}], got {tuple(lateral_bias.shape)}")
    if out_weight.dim() not in (2, 4) or out_weight.shape[1] != m or tuple(out_weight.shape[2:]) not in ((), (1, 1)):
        raise ValueError(f"out_weight must be [Co, {m}, 1, 1], got {tuple(out_weight.shape)}")


def _as_conv(weight: torch.Tensor) -> torch.Tensor:
    return weight if weight.dim() == 4 else weight[:, :, None, None]


def pyramid_merge_reference(coarse, lateral, lateral_weight, lateral_bias, out_weight, keep_merged: bool):
    """The model's composition (module doc): ``(out, merged or None)``."""
    _check_inputs(coarse, lateral, lateral_weight, lateral_bias, out_weight)
    lw, ow = _as_conv(lateral_weight), _as_conv(out_weight)
    top = F.interpolate(coarse, scale_factor=2.0, mode="bilinear", align_corners=False)
    if keep_merged or torch.is_grad_enabled() or top.numel() < BANDED_FROM:
        top += F.conv2d(lateral, lw, lateral_bias)  # in place: the same sum, one map less alive
    else:  # the lateral in bands of rows (the same sums): a quarter of the merged map alive besides it
        rows = -(-top.shape[-2] // BANDS)
        for r0 in range(0, top.shape[-2], rows):
            top[..., r0:r0 + rows, :] += F.conv2d(lateral[..., r0:r0 + rows, :], lw, lateral_bias)
    return F.conv2d(top, ow), (top if keep_merged else None)


# ============================================================================================
# triton backend: kernel loading, the torch.library custom op
# ============================================================================================
_KERNELS = TritonKernels("pyramid_merge", "Triton kernel")


def _like(ref: torch.Tensor, shape, dtype) -> torch.Tensor:
    """An output of ``shape``: channels-last where ``ref`` is (the pyramid on a GPU), else contiguous."""
    cl = ref.dim() == 4 and not ref.is_contiguous() and ref.is_contiguous(memory_format=torch.channels_last)
    return torch.empty(shape, dtype=dtype, device=ref.device,
                       memory_format=torch.channels_last if cl else torch.contiguous_format)


def _shapes(coarse, lateral, out_weight):
    b, m, h, w = coarse.shape
    return (b, out_weight.shape[0], 2 * h, 2 * w), (b, m, 2 * h, 2 * w)


def _fused_forward(coarse, lateral, lateral_weight, lateral_bias, out_weight, keep_merged, out_dtype, prec):
    out_shape, merged_shape = _shapes(coarse, lateral, out_weight)
    if not coarse.is_cuda and torch.bfloat16 in (coarse.dtype, lateral_weight.dtype):
        # Triton's interpreter has no bfloat16 arithmetic (its tl.dot multiplies the bit patterns,
        # triton-lang/triton#11584): interpreted, bf16 runs in fp32 and the results are cast back
        out, merged = _fused_forward(coarse.float(), lateral.float(), lateral_weight.float(), lateral_bias,
                                     out_weight.float(), keep_merged, torch.float32, prec)
        return out.to(out_dtype), merged.to(coarse.dtype)
    out = _like(lateral, out_shape, out_dtype)
    merged = _like(lateral, merged_shape, coarse.dtype) if keep_merged else None
    _KERNELS.module().pyramid_merge_forward(coarse, lateral, lateral_weight.contiguous(), lateral_bias.contiguous(),
                                            out_weight.contiguous(), out, merged, prec)
    return out, merged if keep_merged else coarse.new_empty(0)


@torch.library.custom_op("costformer::pyramid_merge", mutates_args=())
def _pyramid_merge_op(coarse: torch.Tensor, lateral: torch.Tensor, lateral_weight: torch.Tensor,
                      lateral_bias: torch.Tensor, out_weight: torch.Tensor, keep_merged: bool,
                      out_dtype: torch.dtype, prec: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Fused forward; weights ``[M, Cl]``, ``[M]``, ``[Co, M]`` in the products' dtype. ``(out, merged)``,
    ``merged`` (in coarse's dtype) empty unless kept."""
    return _fused_forward(coarse, lateral, lateral_weight, lateral_bias, out_weight, keep_merged, out_dtype, prec)


@_pyramid_merge_op.register_fake
def _(coarse, lateral, lateral_weight, lateral_bias, out_weight, keep_merged, out_dtype, prec):
    out_shape, merged_shape = _shapes(coarse, lateral, out_weight)
    merged = _like(lateral, merged_shape, coarse.dtype) if keep_merged else coarse.new_empty(0)
    return _like(lateral, out_shape, out_dtype), merged


def _setup_context(ctx, inputs, output):
    coarse, lateral, lateral_weight, lateral_bias, out_weight, keep_merged, out_dtype, _ = inputs
    ctx.save_for_backward(coarse, lateral, lateral_weight, lateral_bias, out_weight)
    ctx.keep_merged = keep_merged
    # the products' dtype (the weights were cast to it, the bias kept fp32): the recompute mixes them
    # under autocast, whether or not the maps came in that dtype already (bf16 maps under autocast)
    ctx.autocast = out_dtype if out_dtype in (torch.bfloat16, torch.float16) else None


def _backward(ctx, grad_out, grad_merged):
    """The reference's gradients, recomputed from the inputs (the fused forward kept nothing): an
    exact backward that saves nothing (with a gradient, ``auto`` takes the reference itself)."""
    saved = ctx.saved_tensors
    wanted = [i for i in range(5) if ctx.needs_input_grad[i]]
    grads = [None] * 5
    if wanted:
        dev = saved[0].device.type
        with torch.enable_grad(), torch.autocast(dev, ctx.autocast or torch.float32, enabled=ctx.autocast is not None):
            leaves = [t.detach().requires_grad_(i in wanted) for i, t in enumerate(saved)]
            out, merged = pyramid_merge_reference(*leaves, ctx.keep_merged)
            outs, gos = [out], [grad_out]
            if merged is not None and grad_merged is not None:
                outs.append(merged)
                gos.append(grad_merged.reshape(merged.shape))
            for i, g in zip(wanted, torch.autograd.grad(outs, [leaves[i] for i in wanted], gos, allow_unused=True)):
                grads[i] = g
    # the op took the weights reshaped [M, Cl] / [Co, M] and the bias as fp32: the grads in those shapes
    return (*grads[:2], *(None if g is None else g.reshape(t.shape).to(t.dtype) for g, t in zip(grads[2:], saved[2:])),
            None, None, None)


_pyramid_merge_op.register_autograd(_backward, setup_context=_setup_context)


@torch.compiler.assume_constant_result
def _triton_reason(on_cuda: bool) -> Optional[str]:
    """Why the Triton kernel cannot run on this device type (``None``: it can)."""
    return _KERNELS.reason(on_cuda)


def _pow2(n: int) -> bool:
    return 16 <= n <= MAX_CHANNELS and n & (n - 1) == 0


def _can_run_triton(coarse, lateral, lateral_weight, lateral_bias, out_weight, keep_merged) -> Optional[str]:
    tensors = (coarse, lateral, lateral_weight, lateral_bias, out_weight)
    if any(t is None for t in tensors):
        return "the fused kernel needs the lateral convolution's bias"
    if len({t.device for t in tensors}) != 1:
        return "tensors on several devices"
    if any(t.dtype not in _DTYPES for t in tensors) or coarse.dtype != lateral.dtype:
        return (f"dtypes {coarse.dtype}, {lateral.dtype}, {lateral_weight.dtype}: the fused kernel takes one of "
                "float32 / bfloat16 / float16 for the maps (float64: reference)")
    if coarse.dim() == 4 and lateral.dim() == 4 and out_weight.dim() >= 1:
        sizes = (coarse.shape[1], lateral.shape[1], out_weight.shape[0])
        if not all(_pow2(n) for n in sizes):
            return f"channels M, Cl, Co = {sizes}: the fused kernel takes powers of two from 16 to {MAX_CHANNELS}"
    return _triton_reason(coarse.is_cuda)


def pyramid_merge_triton(coarse, lateral, lateral_weight, lateral_bias, out_weight, keep_merged: bool):
    """``triton`` backend of :func:`pyramid_merge`: the fused forward."""
    _check_inputs(coarse, lateral, lateral_weight, lateral_bias, out_weight)
    dev = coarse.device.type
    dt = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else coarse.dtype
    if dt == torch.float32:
        prec = "tf32" if (coarse.is_cuda and torch.backends.cudnn.allow_tf32) else "ieee"
    else:
        prec = "ieee"  # (the precision applies to fp32 operands only)
    m, cl = lateral_weight.shape[:2]
    out, merged = call_op(_pyramid_merge_op, coarse, lateral, weight_as(lateral_weight, dt).view(m, cl),
                          weight_as(lateral_bias, torch.float32), weight_as(out_weight, dt).view(out_weight.shape[0], m),
                          bool(keep_merged), dt, prec)
    return out, (merged if keep_merged else None)


# ============================================================================================
# public op: the single dispatch point
# ============================================================================================
def pyramid_merge(coarse, lateral, lateral_weight, lateral_bias, out_weight, keep_merged: bool = False, *,
                  backend=None):
    """One top-down step of the feature pyramid (module doc): ``(out_conv(up2(coarse) +
    lateral_conv(lateral)), merged or None)``; ``backend`` overrides the switch."""
    args = (coarse, lateral, lateral_weight, lateral_bias, out_weight, keep_merged)
    _, fn = resolve(OP, *args, backend=backend)
    return fn(*args)


def _auto_order(coarse, lateral, lateral_weight, lateral_bias, out_weight, keep_merged):
    """``auto`` on a GPU: the fused forward at inference, the reference with a gradient to record."""
    tensors = (coarse, lateral, lateral_weight, lateral_bias, out_weight)
    if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors):
        return ("reference",)
    return None


register(OP, "reference", pyramid_merge_reference, always)
register(OP, "triton", pyramid_merge_triton, _can_run_triton)
set_auto_order(OP, ("triton",))
set_auto_chooser(OP, _auto_order)
