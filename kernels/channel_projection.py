"""Triton kernels: a 1x1 convolution to one output channel (the last layer of PatchmatchNet's
1x1x1 similarity, view-weight and feature-weight nets in training), forward and backward.
Installed as ``costformer._kernels.channel_projection``.

    out[n, s] = Σ_c w[c] · x[n, c, s] + b
    dx[n, c, s] = w[c] · dout[n, s],   dw[c] = Σ_{n,s} x[n, c, s] · dout[n, s],   db = Σ_{n,s} dout[n, s]

Layouts (contiguous): ``x [N, C, S]`` (S = D·H·W) float32 or 16-bit; ``w [C]``, ``b [1]`` read as
float32; ``out [N, S]`` and ``dx`` in x's dtype; ``dw``, ``db`` float32. Accumulation in float32.
A program takes BLOCK voxels of one n and all C channels. The backward writes dx and each
program's partial sums ``[C + 1]`` of x·dout and dout; the caller sums the partials (no atomics:
the same bits on every run). ``b`` is read in the kernel (no host sync: the launches can be
captured in a CUDA graph).

cuDNN runs this layer as a ``gemv`` (206 µs a call in the graphed training step on an H200, 12
calls a step) after copying x to NHWC; here it is one pass over x each way.

Import lazily: Triton reads ``TRITON_INTERPRET`` when these ``@triton.jit`` functions are created.
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl

MAX_CHANNELS = 64  # the channel loop is unrolled
BLOCK = 1024  # voxels per program
NUM_WARPS = 4


@triton.jit
def channel_projection_fwd_kernel(x_ptr, w_ptr, b_ptr, out_ptr, S, C: tl.constexpr, BLOCK: tl.constexpr):
    """Program (s-block, n): ``out[n, s-block·BLOCK …]``."""
    pid_s = tl.program_id(0)
    n = tl.program_id(1).to(tl.int64)
    offs = pid_s * BLOCK + tl.arange(0, BLOCK)
    valid = offs < S
    row = x_ptr + n * C * S  # pointer steps of S: no 32-bit overflow of c·S
    acc = tl.zeros((BLOCK,), dtype=tl.float32)
    for c in tl.static_range(C):
        acc += tl.load(w_ptr + c).to(tl.float32) * tl.load(row + offs, mask=valid, other=0.0).to(tl.float32)
        row += S
    acc += tl.load(b_ptr).to(tl.float32)
    tl.store(out_ptr + n * S + offs, acc.to(out_ptr.dtype.element_ty), mask=valid)


@triton.jit
def channel_projection_bwd_kernel(x_ptr, w_ptr, dout_ptr, dx_ptr, part_ptr, S, C: tl.constexpr,
                                  BLOCK: tl.constexpr):
    """Program (s-block, n): ``dx`` of its voxels, and its partials ``part[p, :C]`` = Σ x·dout per
    channel, ``part[p, C]`` = Σ dout, ``p = n·cdiv(S, BLOCK) + s-block``."""
    pid_s = tl.program_id(0)
    n = tl.program_id(1).to(tl.int64)
    offs = pid_s * BLOCK + tl.arange(0, BLOCK)
    valid = offs < S
    g = tl.load(dout_ptr + n * S + offs, mask=valid, other=0.0).to(tl.float32)
    part = part_ptr + (n * tl.num_programs(0) + pid_s) * (C + 1)
    row = n * C * S
    for c in tl.static_range(C):
        x = tl.load(x_ptr + row + offs, mask=valid, other=0.0).to(tl.float32)
        tl.store(dx_ptr + row + offs, (tl.load(w_ptr + c).to(tl.float32) * g).to(dx_ptr.dtype.element_ty), mask=valid)
        tl.store(part + c, tl.sum(x * g, axis=0))
        row += S
    tl.store(part + C, tl.sum(g, axis=0))


# --------------------------------------------------------------------------------------------
# launchers (plain tensors in, tensors out; the torch.library glue is in costformer.ops)
# --------------------------------------------------------------------------------------------
def channel_projection_forward(x, w, b, block: int = BLOCK, num_warps: int = NUM_WARPS):
    """x [N, C, S] contiguous, w [C], b [1] (contiguous) -> out [N, S] in x's dtype."""
    n, c, s = x.shape
    out = torch.empty((n, s), device=x.device, dtype=x.dtype)
    if out.numel() == 0:
        return out
    channel_projection_fwd_kernel[(triton.cdiv(s, block), n)](x, w, b, out, s, C=c, BLOCK=block, num_warps=num_warps)
    return out


def channel_projection_backward(dout, x, w, block: int = BLOCK, num_warps: int = NUM_WARPS):
    """dout [N, S], x [N, C, S] contiguous, w [C] -> (dx [N, C, S] in x's dtype, [dw, db] [C + 1]
    float32)."""
    n, c, s = x.shape
    dx = torch.empty_like(x)
    if x.numel() == 0:
        return dx, torch.zeros(c + 1, device=x.device, dtype=torch.float32)
    grid = (triton.cdiv(s, block), n)
    part = torch.empty((grid[0] * n, c + 1), device=x.device, dtype=torch.float32)
    channel_projection_bwd_kernel[grid](x, w, dout, dx, part, s, C=c, BLOCK=block, num_warps=num_warps)
    return dx, part.sum(0)
