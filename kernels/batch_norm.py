"""Triton kernels: batch normalisation with batch statistics (training mode) followed by ReLU, forward
and backward, spread over the whole tensor. Installed as ``costformer._kernels.batch_norm``.

    y = relu(x̂ · weight[c] + bias[c]),   x̂ = (x − mean[c]) · invstd[c],   invstd = 1 / sqrt(var + eps)

Layout: ``x [N, C, S]`` contiguous (S = the spatial size, H·W or D·H·W), or channels last, ``x [M, C]``
contiguous (M = N·S: a ``channels_last`` map's memory, ``*_cl`` kernels), float32 or 16-bit; the
statistics, ``weight`` and ``bias`` float32. The cuDNN kernels of a training-mode BatchNorm on NCHW
spread a channel over one block, so a layer of few channels and many pixels (PatchmatchNet's
``[4, 8, 512, 640]`` features, ``[4, 16, 9, 256, 320]`` cost volumes) runs on a handful of the card's
multiprocessors. Here every program takes BLOCK elements of one (n, c) row, so the grid covers the
tensor whatever C is:

forward   ``stats_partial``  each program's mean and M2 = Σ(x − mean)² of its block (summed about
                             the block's first value, so a mean far from zero keeps its digits)
          ``stats_final``    one program per channel merges them (Chan's pairwise formula, two passes
                             over the partials: no E[x²] − E[x]² cancellation) into mean, invstd and
                             the unbiased variance the running estimate takes
          ``forward_apply``  y from x
backward  ``grad_partial``   each program's Σg and Σg·x̂ with g = dy · [x̂ · weight + bias > 0]
          ``grad_final``     per channel: dbias = Σg, dweight = Σg·x̂ (float32)
          ``backward_apply`` dx = weight · invstd · (g − dbias / M − x̂ · dweight / M), M = N·S

Channels last, a program takes ``BR`` whole rows of ``[M, C]`` (all channels of BR voxels, BR a
power of two, at most BLOCK elements), so that its loads and stores are contiguous; its partials are per channel, and
the final kernels are the same (one row of M voxels in P blocks of BR).

No atomics: the sums are the same, bit for bit, on every run. Nothing is read on the host, so the
launches can be captured in a CUDA graph. Only x is kept for the backward (the ReLU's mask is
recomputed from it), as a BatchNorm followed by an in-place ReLU keeps it.

Import lazily: Triton reads ``TRITON_INTERPRET`` when these ``@triton.jit`` functions are created.
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl
from .launch import launch

BLOCK = 2048  # elements of one (n, c) row per program
NUM_WARPS = 8
FINAL_BLOCK = 1024  # partials a channel's final program reads at a time


@triton.jit
def _row_block(S, C, BLOCK: tl.constexpr):
    """Program (s-block, c, n)'s block of row (n, c): (s-block, c, n, offsets in the row, valid, the
    row's start)."""
    sb = tl.program_id(0)
    c = tl.program_id(1)
    n = tl.program_id(2)
    offs = sb * BLOCK + tl.arange(0, BLOCK)
    return sb, c, n, offs, offs < S, (n.to(tl.int64) * C + c) * S


@triton.jit
def stats_partial_kernel(x_ptr, mean_ptr, m2_ptr, S, C, P, BLOCK: tl.constexpr):
    """Program (s-block, c, n): partial ``p = n·cdiv(S, BLOCK) + s-block`` of channel c."""
    sb, c, n, offs, valid, start = _row_block(S, C, BLOCK)
    row = x_ptr + start
    pivot = tl.load(row + sb * BLOCK).to(tl.float32)  # the block's first value: sums of x − pivot stay small
    x = tl.load(row + offs, mask=valid, other=0.0).to(tl.float32)
    count = tl.minimum(S - sb * BLOCK, BLOCK).to(tl.float32)
    shifted = tl.where(valid, x - pivot, 0.0)
    mean_shift = tl.sum(shifted, axis=0) / count
    mean = pivot + mean_shift
    d = tl.where(valid, shifted - mean_shift, 0.0)
    p = n * tl.num_programs(0) + sb
    tl.store(mean_ptr + c * P + p, mean)
    tl.store(m2_ptr + c * P + p, tl.sum(d * d, axis=0))


@triton.jit
def _partial_counts(i, ok, S, SB, BLOCK: tl.constexpr):
    """Elements in partials ``i`` (s-block ``i mod SB`` of its row): BLOCK but the row's last."""
    sb = i % SB
    return tl.where(ok, tl.minimum(S - sb * BLOCK, BLOCK), 0).to(tl.float32)


@triton.jit
def stats_final_kernel(mean_ptr, m2_ptr, out_mean_ptr, out_invstd_ptr, out_var_ptr, S, P, SB, eps,
                       BLOCK: tl.constexpr, FINAL_BLOCK: tl.constexpr):
    """Program c: the P partials of channel c (SB per row of S) into its mean, invstd and unbiased
    variance: mean = Σ nᵢ·meanᵢ / M, M2 = Σ M2ᵢ + nᵢ·(meanᵢ − mean)²."""
    c = tl.program_id(0)
    base = c * P
    total = (S * (P // SB)).to(tl.float32)
    pivot = tl.load(mean_ptr + base)  # sums about the first partial's mean, as each block's about its first value
    acc = tl.zeros((FINAL_BLOCK,), dtype=tl.float32)
    for start in range(0, P, FINAL_BLOCK):
        i = start + tl.arange(0, FINAL_BLOCK)
        ok = i < P
        d = tl.load(mean_ptr + base + i, mask=ok, other=0.0) - pivot
        acc += d * _partial_counts(i, ok, S, SB, BLOCK)
    shift = tl.sum(acc, axis=0) / total
    mean = pivot + shift
    acc = tl.zeros((FINAL_BLOCK,), dtype=tl.float32)
    for start in range(0, P, FINAL_BLOCK):
        i = start + tl.arange(0, FINAL_BLOCK)
        ok = i < P
        d = (tl.load(mean_ptr + base + i, mask=ok, other=0.0) - pivot) - shift
        acc += tl.load(m2_ptr + base + i, mask=ok, other=0.0) + _partial_counts(i, ok, S, SB, BLOCK) * d * d
    m2 = tl.sum(acc, axis=0)
    tl.store(out_mean_ptr + c, mean)
    tl.store(out_invstd_ptr + c, 1.0 / tl.sqrt(m2 / total + eps))
    tl.store(out_var_ptr + c, m2 / tl.maximum(total - 1.0, 1.0))


@triton.jit
def forward_apply_kernel(x_ptr, y_ptr, mean_ptr, invstd_ptr, w_ptr, b_ptr, S, C, BLOCK: tl.constexpr):
    """Program (s-block, c, n): y = relu((x − mean)·invstd·w + b) over one block of row (n, c)."""
    sb, c, n, offs, valid, start = _row_block(S, C, BLOCK)
    scale = tl.load(invstd_ptr + c) * tl.load(w_ptr + c)
    x = tl.load(x_ptr + start + offs, mask=valid, other=0.0).to(tl.float32)
    y = tl.maximum((x - tl.load(mean_ptr + c)) * scale + tl.load(b_ptr + c), 0.0)  # (not x·scale + shift: mean ≫ std)
    tl.store(y_ptr + start + offs, y.to(y_ptr.dtype.element_ty), mask=valid)


@triton.jit
def _masked_grad(x_ptr, dy_ptr, start, offs, valid, mean, invstd, w, b):
    """(x̂, g) of one block (a row's, or channels last a [BR, CP] tile's with ``start`` 0): g = dy
    where the ReLU passed (x̂·w + b > 0), else 0; 0 off the tensor."""
    x = tl.load(x_ptr + start + offs, mask=valid, other=0.0).to(tl.float32)
    dy = tl.load(dy_ptr + start + offs, mask=valid, other=0.0).to(tl.float32)
    xhat = (x - mean) * invstd
    g = tl.where(valid & (xhat * w + b > 0.0), dy, 0.0)
    return xhat, g


@triton.jit
def grad_partial_kernel(x_ptr, dy_ptr, mean_ptr, invstd_ptr, w_ptr, b_ptr, sg_ptr, sgx_ptr, S, C, P,
                        BLOCK: tl.constexpr):
    """Program (s-block, c, n): partial Σg and Σg·x̂ of one block of row (n, c)."""
    sb, c, n, offs, valid, start = _row_block(S, C, BLOCK)
    xhat, g = _masked_grad(x_ptr, dy_ptr, start, offs, valid, tl.load(mean_ptr + c), tl.load(invstd_ptr + c),
                           tl.load(w_ptr + c), tl.load(b_ptr + c))
    p = n * tl.num_programs(0) + sb
    tl.store(sg_ptr + c * P + p, tl.sum(g, axis=0))
    tl.store(sgx_ptr + c * P + p, tl.sum(g * xhat, axis=0))


@triton.jit
def grad_final_kernel(sg_ptr, sgx_ptr, dw_ptr, db_ptr, P, FINAL_BLOCK: tl.constexpr):
    """Program c: dbias[c] = Σ partial Σg, dweight[c] = Σ partial Σg·x̂."""
    c = tl.program_id(0)
    acc_g = tl.zeros((FINAL_BLOCK,), dtype=tl.float32)
    acc_gx = tl.zeros((FINAL_BLOCK,), dtype=tl.float32)
    for start in range(0, P, FINAL_BLOCK):
        i = start + tl.arange(0, FINAL_BLOCK)
        ok = i < P
        acc_g += tl.load(sg_ptr + c * P + i, mask=ok, other=0.0)
        acc_gx += tl.load(sgx_ptr + c * P + i, mask=ok, other=0.0)
    tl.store(db_ptr + c, tl.sum(acc_g, axis=0))
    tl.store(dw_ptr + c, tl.sum(acc_gx, axis=0))


@triton.jit
def backward_apply_kernel(x_ptr, dy_ptr, dx_ptr, mean_ptr, invstd_ptr, w_ptr, b_ptr, dw_ptr, db_ptr, S, C, inv_m,
                          BLOCK: tl.constexpr):
    """Program (s-block, c, n): dx = w·invstd·(g − dbias/M − x̂·dweight/M) over one block of row (n, c)."""
    sb, c, n, offs, valid, start = _row_block(S, C, BLOCK)
    invstd = tl.load(invstd_ptr + c)
    w = tl.load(w_ptr + c)
    xhat, g = _masked_grad(x_ptr, dy_ptr, start, offs, valid, tl.load(mean_ptr + c), invstd, w, tl.load(b_ptr + c))
    dx = (w * invstd) * (g - tl.load(db_ptr + c) * inv_m - xhat * (tl.load(dw_ptr + c) * inv_m))
    tl.store(dx_ptr + start + offs, dx.to(dx_ptr.dtype.element_ty), mask=valid)


@triton.jit
def _cl_block(M, C, BR: tl.constexpr, CP: tl.constexpr):
    """Program p's rows of channels-last ``[M, C]``: (p, row offsets, channel offsets, valid
    ``[BR, CP]``, channel valid ``[CP]``, the rows in the block)."""
    p = tl.program_id(0)
    rows = p * BR + tl.arange(0, BR)
    ch = tl.arange(0, CP)
    ch_ok = ch < C
    valid = (rows < M)[:, None] & ch_ok[None, :]
    return p, rows.to(tl.int64)[:, None] * C + ch[None, :], ch, valid, ch_ok, tl.minimum(M - p * BR, BR)


@triton.jit
def stats_partial_cl_kernel(x_ptr, mean_ptr, m2_ptr, M, C, P, BR: tl.constexpr, CP: tl.constexpr):
    """Program p: each channel's partial mean and M2 over rows ``p·BR …`` (about the block's first row)."""
    p, offs, ch, valid, ch_ok, count = _cl_block(M, C, BR, CP)
    pivot = tl.load(x_ptr + p.to(tl.int64) * BR * C + ch, mask=ch_ok, other=0.0).to(tl.float32)
    x = tl.load(x_ptr + offs, mask=valid, other=0.0).to(tl.float32)
    shifted = tl.where(valid, x - pivot[None, :], 0.0)
    mean_shift = tl.sum(shifted, axis=0) / count.to(tl.float32)
    d = tl.where(valid, shifted - mean_shift[None, :], 0.0)
    tl.store(mean_ptr + ch * P + p, pivot + mean_shift, mask=ch_ok)
    tl.store(m2_ptr + ch * P + p, tl.sum(d * d, axis=0), mask=ch_ok)


@triton.jit
def _cl_params(ptr, ch, ch_ok):
    return tl.load(ptr + ch, mask=ch_ok, other=0.0)[None, :]


@triton.jit
def forward_apply_cl_kernel(x_ptr, y_ptr, mean_ptr, invstd_ptr, w_ptr, b_ptr, M, C, BR: tl.constexpr,
                            CP: tl.constexpr):
    """Program p: y = relu((x − mean)·invstd·w + b) over rows ``p·BR …``."""
    p, offs, ch, valid, ch_ok, count = _cl_block(M, C, BR, CP)
    scale = _cl_params(invstd_ptr, ch, ch_ok) * _cl_params(w_ptr, ch, ch_ok)
    x = tl.load(x_ptr + offs, mask=valid, other=0.0).to(tl.float32)
    y = tl.maximum((x - _cl_params(mean_ptr, ch, ch_ok)) * scale + _cl_params(b_ptr, ch, ch_ok), 0.0)
    tl.store(y_ptr + offs, y.to(y_ptr.dtype.element_ty), mask=valid)


@triton.jit
def grad_partial_cl_kernel(x_ptr, dy_ptr, mean_ptr, invstd_ptr, w_ptr, b_ptr, sg_ptr, sgx_ptr, M, C, P,
                           BR: tl.constexpr, CP: tl.constexpr):
    """Program p: each channel's partial Σg and Σg·x̂ over rows ``p·BR …``."""
    p, offs, ch, valid, ch_ok, count = _cl_block(M, C, BR, CP)
    xhat, g = _masked_grad(x_ptr, dy_ptr, 0, offs, valid, _cl_params(mean_ptr, ch, ch_ok),
                           _cl_params(invstd_ptr, ch, ch_ok), _cl_params(w_ptr, ch, ch_ok), _cl_params(b_ptr, ch, ch_ok))
    tl.store(sg_ptr + ch * P + p, tl.sum(g, axis=0), mask=ch_ok)
    tl.store(sgx_ptr + ch * P + p, tl.sum(g * xhat, axis=0), mask=ch_ok)


@triton.jit
def backward_apply_cl_kernel(x_ptr, dy_ptr, dx_ptr, mean_ptr, invstd_ptr, w_ptr, b_ptr, dw_ptr, db_ptr, M, C,
                             inv_m, BR: tl.constexpr, CP: tl.constexpr):
    """Program p: dx = w·invstd·(g − dbias/M − x̂·dweight/M) over rows ``p·BR …``."""
    p, offs, ch, valid, ch_ok, count = _cl_block(M, C, BR, CP)
    invstd = _cl_params(invstd_ptr, ch, ch_ok)
    w = _cl_params(w_ptr, ch, ch_ok)
    xhat, g = _masked_grad(x_ptr, dy_ptr, 0, offs, valid, _cl_params(mean_ptr, ch, ch_ok), invstd, w,
                           _cl_params(b_ptr, ch, ch_ok))
    dx = (w * invstd) * (g - _cl_params(db_ptr, ch, ch_ok) * inv_m - xhat * (_cl_params(dw_ptr, ch, ch_ok) * inv_m))
    tl.store(dx_ptr + offs, dx.to(dx_ptr.dtype.element_ty), mask=valid)


# --------------------------------------------------------------------------------------------
# launchers (plain tensors in, tensors out; the torch.library glue is in costformer.ops)
# --------------------------------------------------------------------------------------------
def _grid(x, block):
    n, c, s = x.shape
    return triton.cdiv(s, block), c, n


def _cl_rows(c: int, block: int) -> tuple[int, int]:
    """(BR, CP) of the channels-last kernels: ``CP`` the channels padded to a power of two, BR (a
    power of two) rows of at most ``block`` elements."""
    cp = triton.next_power_of_2(c)
    return max(1, 1 << (max(1, block // cp).bit_length() - 1)), cp


def batch_norm_relu_forward(x, weight, bias, eps: float, block: int = BLOCK, num_warps: int = NUM_WARPS,
                            final_block: int = FINAL_BLOCK, channels_last: bool = False):
    """x [N, C, S] contiguous, or with ``channels_last`` [M, C] contiguous (N·S or M > 1), weight, bias
    [C] float32 -> (y in x's shape and dtype, mean [C], invstd [C], unbiased var [C], all float32)."""
    if channels_last:
        m, c = x.shape
        br, cp = _cl_rows(c, block)
        p = triton.cdiv(m, br)
        s, sb, blk = m, p, br  # the final kernel's view: one row of M voxels in P blocks of BR
    else:
        n, c, s = x.shape
        grid = _grid(x, block)
        p, sb, blk = grid[0] * n, grid[0], block
    part_mean = torch.empty((c, p), device=x.device, dtype=torch.float32)
    part_m2 = torch.empty_like(part_mean)
    if channels_last:
        launch(stats_partial_cl_kernel, (p,), x, part_mean, part_m2, m, c, p, BR=br, CP=cp, num_warps=num_warps)
    else:
        launch(stats_partial_kernel, grid, x, part_mean, part_m2, s, c, p, BLOCK=block, num_warps=num_warps)
    mean = torch.empty(c, device=x.device, dtype=torch.float32)
    invstd, var = torch.empty_like(mean), torch.empty_like(mean)
    launch(stats_final_kernel, (c,), part_mean, part_m2, mean, invstd, var, s, p, sb, float(eps),
                             BLOCK=blk, FINAL_BLOCK=final_block, num_warps=4)
    y = torch.empty_like(x)
    if channels_last:
        launch(forward_apply_cl_kernel, (p,), x, y, mean, invstd, weight, bias, m, c, BR=br, CP=cp, num_warps=num_warps)
    else:
        launch(forward_apply_kernel, grid, x, y, mean, invstd, weight, bias, s, c, BLOCK=block, num_warps=num_warps)
    return y, mean, invstd, var


def batch_norm_relu_backward(dy, x, weight, bias, mean, invstd, block: int = BLOCK, num_warps: int = NUM_WARPS,
                             final_block: int = FINAL_BLOCK, channels_last: bool = False):
    """dy, x [N, C, S] contiguous, or with ``channels_last`` [M, C] contiguous, weight, bias, mean,
    invstd [C] float32 -> (dx in x's shape and dtype, dweight [C], dbias [C] float32)."""
    if channels_last:
        m, c = x.shape
        br, cp = _cl_rows(c, block)
        p = triton.cdiv(m, br)
        count = m
    else:
        n, c, s = x.shape
        grid = _grid(x, block)
        p = grid[0] * n
        count = n * s
    part_g = torch.empty((c, p), device=x.device, dtype=torch.float32)
    part_gx = torch.empty_like(part_g)
    if channels_last:
        launch(grad_partial_cl_kernel, (p,), x, dy, mean, invstd, weight, bias, part_g, part_gx, m, c, p, BR=br, CP=cp,
                                     num_warps=num_warps)
    else:
        launch(grad_partial_kernel, grid, x, dy, mean, invstd, weight, bias, part_g, part_gx, s, c, p, BLOCK=block,
                                  num_warps=num_warps)
    dweight = torch.empty(c, device=x.device, dtype=torch.float32)
    dbias = torch.empty_like(dweight)
    launch(grad_final_kernel, (c,), part_g, part_gx, dweight, dbias, p, FINAL_BLOCK=final_block, num_warps=4)
    dx = torch.empty_like(x)
    if channels_last:
        launch(backward_apply_cl_kernel, (p,), x, dy, dx, mean, invstd, weight, bias, dweight, dbias, m, c, 1.0 / count,
                                       BR=br, CP=cp, num_warps=num_warps)
    else:
        launch(backward_apply_kernel, grid, x, dy, dx, mean, invstd, weight, bias, dweight, dbias, s, c, 1.0 / count,
                                    BLOCK=block, num_warps=num_warps)
    return dx, dweight, dbias
