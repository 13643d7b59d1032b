"""Triton kernel: PatchmatchNet's 1x1x1 per-voxel MLP (the similarity / view-weight /
feature-weight net, PatchmatchNet §3.3) fused into one pass. Installed as
``costformer._kernels.pointwise_net``.

    out[b, s] = w2 · relu(w1 · relu(w0 · x[b, :, s] + b0) + b1) + b2

Layouts (contiguous): ``x [B, G, S]`` (S = D·H·W voxels) float32 or bfloat16; ``w0 [C1, G]``,
``b0 [C1]``, ``w1 [C2, C1]``, ``b1 [C2]``, ``w2 [C2]``, ``b2 [1]`` (BatchNorm folded in; any float
dtype, read as float32); ``out [B, S]`` in x's dtype. Accumulation in float32. A program reads the
G input values of BLOCK voxels and writes their outputs: the hidden layers live in registers only
(the first as a ``[C1P, BLOCK]`` tile, each unit of the second as a ``[BLOCK]`` row), never in
memory. ``b2`` is read in the kernel (no host sync: the launch can be captured in a CUDA graph).

The layers are far too narrow for ``tl.dot``: the first is G rank-1 updates of the tile, the
second a reduction over the tile's C1 rows, which a thread holds itself (the tile's threads are
spread along the voxels).

Import lazily: Triton reads ``TRITON_INTERPRET`` when these ``@triton.jit`` functions are created.
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl
from .launch import launch

MAX_GROUPS = 64  # the first layer is unrolled over the G input channels
BLOCK = 512  # voxels per program
NUM_WARPS = 4


@triton.jit
def pointwise_net_kernel(x_ptr, w0_ptr, b0_ptr, w1_ptr, b1_ptr, w2_ptr, b2_ptr, out_ptr, S,
                         G: tl.constexpr, C1: tl.constexpr, C1P: tl.constexpr, C2: tl.constexpr,
                         BLOCK: tl.constexpr):
    """Program (s-block, b): voxels ``s-block·BLOCK …`` of batch entry b."""
    pid_s = tl.program_id(0)
    pid_b = tl.program_id(1).to(tl.int64)
    offs = pid_s * BLOCK + tl.arange(0, BLOCK)
    valid = offs < S
    c1 = tl.arange(0, C1P)
    c1_ok = c1 < C1

    # layer 0: h0 = relu(w0 · x + b0), [C1P, BLOCK]; x read one channel row at a time
    h0 = tl.zeros((C1P, BLOCK), dtype=tl.float32)
    row = x_ptr + pid_b * G * S  # pointer steps of S: no 32-bit overflow of g·S
    for g in tl.static_range(G):
        xg = tl.load(row + offs, mask=valid, other=0.0).to(tl.float32)
        wg = tl.load(w0_ptr + c1 * G + g, mask=c1_ok, other=0.0).to(tl.float32)
        h0 += wg[:, None] * xg[None, :]
        row += S
    b0 = tl.load(b0_ptr + c1, mask=c1_ok, other=0.0).to(tl.float32)
    h0 = tl.maximum(h0 + b0[:, None], 0.0)  # padded rows stay 0

    # layer 1 and the last layer, one hidden unit at a time: out = b2 + Σ_j w2[j]·relu(w1[j] · h0 + b1[j])
    acc = tl.zeros((BLOCK,), dtype=tl.float32)
    for j in tl.static_range(C2):
        w1j = tl.load(w1_ptr + j * C1 + c1, mask=c1_ok, other=0.0).to(tl.float32)
        h1j = tl.sum(w1j[:, None] * h0, axis=0) + tl.load(b1_ptr + j).to(tl.float32)
        acc += tl.load(w2_ptr + j).to(tl.float32) * tl.maximum(h1j, 0.0)
    acc += tl.load(b2_ptr).to(tl.float32)
    tl.store(out_ptr + pid_b * S + offs, acc.to(out_ptr.dtype.element_ty), mask=valid)


# --------------------------------------------------------------------------------------------
# launcher (plain tensors in, tensor out; the torch.library glue is in costformer.ops)
# --------------------------------------------------------------------------------------------
def pointwise_net_forward(x, w0, b0, w1, b1, w2, b2, block: int = BLOCK, num_warps: int = NUM_WARPS):
    """x [B, G, S] contiguous, w0 [C1, G], b0 [C1], w1 [C2, C1], b1 [C2], w2 [C2], b2 [1]
    (contiguous) -> [B, S] in x's dtype."""
    b, g, s = x.shape
    c1, c2 = w0.shape[0], w1.shape[0]
    out = torch.empty((b, s), device=x.device, dtype=x.dtype)
    if out.numel() == 0:
        return out
    grid = (triton.cdiv(s, block), b)
    launch(pointwise_net_kernel, grid, x, w0, b0, w1, b1, w2, b2, out, s,
                               G=g, C1=c1, C1P=triton.next_power_of_2(c1), C2=c2, BLOCK=block,
                               num_warps=num_warps)
    return out
