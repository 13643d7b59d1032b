"""Triton kernels: a 1x1x1 convolution of few channels on an NCDHW volume (PatchmatchNet's
similarity, pixel-wise view-weight and feature-weight nets in training: 4 or 8 → 16 → 8 → 1),
forward and backward. Installed as ``costformer._kernels.pointwise_conv``.

    y[n, o, s] = Σ_c w[o, c] · x[n, c, s] + b[o]
    dx[n, c, s] = Σ_o w[o, c] · dy[n, o, s],   dw[o, c] = Σ_{n,s} dy[n, o, s] · x[n, c, s],   db[o] = Σ_{n,s} dy[n, o, s]

Layouts (contiguous): ``x [N, Cin, S]`` (S = D·H·W) float32 or 16-bit; ``w [Cout, Cin]`` and ``b
[Cout]`` read as float32; ``y [N, Cout, S]`` and ``dx`` in x's dtype. Accumulation in float32. A
program takes BLOCK voxels of one n and every channel: the forward holds y as a ``[COUTP,
BLOCK]`` tile built by Cin rank-1 updates; the backward holds dy as one, writes dx a channel at a
time, and stores its partial sums of ``dy·xᵀ`` and ``dy`` (``[Cout·Cin + Cout]``), which the
caller sums (no atomics: the same bits on every run). Nothing is read on the host, so the
launches can be captured in a CUDA graph.

cuDNN runs these convolutions on NDHWC copies of x and y (NCDHW↔NDHWC copies around each one, both
ways) and the one to one channel as a ``gemv`` (206 µs a call in the graphed training step on an
H200, 12 calls a step); here each pass reads and writes every tensor once, in its own layout.

Import lazily: Triton reads ``TRITON_INTERPRET`` when these ``@triton.jit`` functions are created.
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl
from .launch import launch

MAX_CHANNELS = 64  # the input-channel loop is unrolled; the output channels are a register tile
NUM_WARPS = 4


def block_for(cout: int) -> int:
    """Voxels per program (with NUM_WARPS warps): 8 a thread up to 16 output channels, a ``[COUTP,
    BLOCK]`` tile of at most 16384 values. Measured on an H100 at the training step's shapes (4 to
    16 channels, 0.3-0.7 M voxels), the tiles of 4096 values this replaced (2 voxels a thread at 16
    output channels, 4 at 8) made the backward 3.9-5.4x as slow in bf16 and 1.1-1.6x in fp32, the
    forward up to 1.3x (one shape 6 % faster; ``docs/performance.md``)."""
    return max(256, min(1024, 16384 // triton.next_power_of_2(cout)))


@triton.jit
def _program_block(S, COUT: tl.constexpr, COUTP: tl.constexpr, BLOCK: tl.constexpr):
    """Program (s-block, n)'s voxels and the output channels: (s-block, n as int64, voxel offsets,
    their validity, output channels ``[COUTP]``, their validity)."""
    pid_s = tl.program_id(0)
    offs = pid_s * BLOCK + tl.arange(0, BLOCK)
    o = tl.arange(0, COUTP)
    return pid_s, tl.program_id(1).to(tl.int64), offs, offs < S, o, o < COUT


@triton.jit
def pointwise_conv_fwd_kernel(x_ptr, w_ptr, b_ptr, y_ptr, S, CIN: tl.constexpr, COUT: tl.constexpr,
                              COUTP: tl.constexpr, HAS_BIAS: tl.constexpr, BLOCK: tl.constexpr):
    """Program (s-block, n): ``y[n, :, s-block·BLOCK …]``."""
    pid_s, n, offs, valid, o, o_ok = _program_block(S, COUT, COUTP, BLOCK)
    row = x_ptr + n * CIN * S  # pointer steps of S: no 32-bit overflow of c·S
    acc = tl.zeros((COUTP, BLOCK), dtype=tl.float32)
    for c in tl.static_range(CIN):
        wc = tl.load(w_ptr + o * CIN + c, mask=o_ok, other=0.0).to(tl.float32)
        acc += wc[:, None] * tl.load(row + offs, mask=valid, other=0.0).to(tl.float32)[None, :]
        row += S
    if HAS_BIAS:
        acc += tl.load(b_ptr + o, mask=o_ok, other=0.0).to(tl.float32)[:, None]
    out = y_ptr + n * COUT * S + o[:, None].to(tl.int64) * S + offs[None, :]
    tl.store(out, acc.to(y_ptr.dtype.element_ty), mask=o_ok[:, None] & valid[None, :])


@triton.jit
def pointwise_conv_bwd_kernel(x_ptr, w_ptr, dy_ptr, dx_ptr, part_ptr, S, CIN: tl.constexpr, COUT: tl.constexpr,
                              COUTP: tl.constexpr, NEED_DX: tl.constexpr, BLOCK: tl.constexpr):
    """Program (s-block, n): ``dx`` of its voxels (with NEED_DX) and its partials
    ``part[p, o·CIN + c]`` = Σ dy[o]·x[c], ``part[p, COUT·CIN + o]`` = Σ dy[o], with
    ``p = n·cdiv(S, BLOCK) + s-block``."""
    pid_s, n, offs, valid, o, o_ok = _program_block(S, COUT, COUTP, BLOCK)
    g = tl.load(dy_ptr + n * COUT * S + o[:, None].to(tl.int64) * S + offs[None, :],
                mask=o_ok[:, None] & valid[None, :], other=0.0).to(tl.float32)
    part = part_ptr + (n * tl.num_programs(0) + pid_s) * ((CIN + 1) * COUT)
    row = n * CIN * S
    for c in tl.static_range(CIN):
        x = tl.load(x_ptr + row + offs, mask=valid, other=0.0).to(tl.float32)
        if NEED_DX:
            wc = tl.load(w_ptr + o * CIN + c, mask=o_ok, other=0.0).to(tl.float32)
            tl.store(dx_ptr + row + offs, tl.sum(wc[:, None] * g, axis=0).to(dx_ptr.dtype.element_ty), mask=valid)
        tl.store(part + o * CIN + c, tl.sum(g * x[None, :], axis=1), mask=o_ok)
        row += S
    tl.store(part + CIN * COUT + o, tl.sum(g, axis=1), mask=o_ok)


# --------------------------------------------------------------------------------------------
# launchers (plain tensors in, tensors out; the torch.library glue is in costformer.ops)
# --------------------------------------------------------------------------------------------
def pointwise_conv_forward(x, w, b=None, num_warps: int = NUM_WARPS):
    """x [N, Cin, S] contiguous, w [Cout, Cin], b [Cout] or None (contiguous) -> y [N, Cout, S] in x's dtype."""
    n, cin, s = x.shape
    cout = w.shape[0]
    y = torch.empty((n, cout, s), device=x.device, dtype=x.dtype)
    if y.numel() == 0:
        return y
    block = block_for(cout)
    launch(pointwise_conv_fwd_kernel, (triton.cdiv(s, block), n),
        x, w, w if b is None else b, y, s, CIN=cin, COUT=cout, COUTP=triton.next_power_of_2(cout),
        HAS_BIAS=b is not None, BLOCK=block, num_warps=num_warps)
    return y


def pointwise_conv_backward(dy, x, w, need_dx: bool = True, num_warps: int = NUM_WARPS):
    """dy [N, Cout, S], x [N, Cin, S] contiguous, w [Cout, Cin] -> (dx [N, Cin, S] in x's dtype
    (uninitialised without need_dx), ``[dw [Cout, Cin], db [Cout]]`` flat, float32)."""
    n, cin, s = x.shape
    cout = w.shape[0]
    dx = torch.empty_like(x)
    if x.numel() == 0:
        return dx, torch.zeros((cin + 1) * cout, device=x.device, dtype=torch.float32)
    block = block_for(cout)
    grid = (triton.cdiv(s, block), n)
    part = torch.empty((grid[0] * n, (cin + 1) * cout), device=x.device, dtype=torch.float32)
    launch(pointwise_conv_bwd_kernel, grid, x, w, dy, dx, part, s, CIN=cin, COUT=cout, COUTP=triton.next_power_of_2(cout),
                                    NEED_DX=bool(need_dx), BLOCK=block, num_warps=num_warps)
    return dx, part.sum(0)
