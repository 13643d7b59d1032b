"""Triton kernels: LayerNorm over a short last axis (E <= 128 channels), forward and backward, many
rows a program. Installed as ``costformer._kernels.layer_norm``.

    y = (x − mean) · rstd · weight + bias,   mean, rstd = 1 / sqrt(var + eps) over a row's E values

Layout: ``x [M, E]`` contiguous (float32 or 16-bit), ``weight``, ``bias [E]`` float32; statistics
``[M]`` float32. CostFormer's tokens have E = 4 to 64 channels, and ATen's LayerNorm gives each
row a block of its own (``vectorized_layer_norm_kernel``): 82 calls of a CostFormer-PatchmatchNet
training forward took 133 µs each on an H200 for a few MiB. Here a program holds a ``[ROWS, EP]``
tile (EP = E rounded up to a power of two, ROWS·EP = TILE elements), so a row's reductions stay in
its threads' registers.

forward   ``forward_kernel``   y, mean, rstd
backward  ``backward_kernel``  dx = rstd·(w·dy − mean(w·dy) − x̂·mean(x̂·w·dy)) per row, and the
                               program's partial Σ dy·x̂ and Σ dy over its rows (dweight, dbias),
                               summed over the programs by the launcher (no atomics: the same sums
                               on every run)

Nothing is read on the host: the launches can be captured in a CUDA graph.

Import lazily: Triton reads ``TRITON_INTERPRET`` when these ``@triton.jit`` functions are created.
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl
from .launch import launch

MAX_CHANNELS = 128
TILE = 4096  # elements of a program's [ROWS, EP] tile
NUM_WARPS = 4


@triton.jit
def _tile(M, E, ROWS: tl.constexpr, EP: tl.constexpr):
    """Program i's ``[ROWS, EP]`` tile: (rows, cols, row_ok, col_ok, ok, offsets into x)."""
    rows = tl.program_id(0) * ROWS + tl.arange(0, ROWS)
    cols = tl.arange(0, EP)
    row_ok = rows < M
    col_ok = cols < E
    return rows, cols, row_ok, col_ok, row_ok[:, None] & col_ok[None, :], rows.to(tl.int64)[:, None] * E + cols[None, :]


@triton.jit
def forward_kernel(x_ptr, w_ptr, b_ptr, y_ptr, mean_ptr, rstd_ptr, M, E, eps, ROWS: tl.constexpr, EP: tl.constexpr):
    """Program i: rows ``i·ROWS …`` of x."""
    rows, cols, row_ok, col_ok, ok, offs = _tile(M, E, ROWS, EP)
    x = tl.load(x_ptr + offs, mask=ok, other=0.0).to(tl.float32)
    mean = tl.sum(x, axis=1) / E
    d = tl.where(ok, x - mean[:, None], 0.0)
    rstd = 1.0 / tl.sqrt(tl.sum(d * d, axis=1) / E + eps)
    w = tl.load(w_ptr + cols, mask=col_ok, other=0.0).to(tl.float32)
    b = tl.load(b_ptr + cols, mask=col_ok, other=0.0).to(tl.float32)
    y = d * rstd[:, None] * w[None, :] + b[None, :]
    tl.store(y_ptr + offs, y.to(y_ptr.dtype.element_ty), mask=ok)
    tl.store(mean_ptr + rows, mean, mask=row_ok)
    tl.store(rstd_ptr + rows, rstd, mask=row_ok)


@triton.jit
def backward_kernel(dy_ptr, x_ptr, w_ptr, mean_ptr, rstd_ptr, dx_ptr, part_ptr, M, E,
                    ROWS: tl.constexpr, EP: tl.constexpr):
    """Program i: dx of rows ``i·ROWS …``; partials ``part[i, 0, :] = Σ dy·x̂``, ``part[i, 1, :] = Σ dy``."""
    pid = tl.program_id(0)
    rows, cols, row_ok, col_ok, ok, offs = _tile(M, E, ROWS, EP)
    x = tl.load(x_ptr + offs, mask=ok, other=0.0).to(tl.float32)
    dy = tl.load(dy_ptr + offs, mask=ok, other=0.0).to(tl.float32)
    mean = tl.load(mean_ptr + rows, mask=row_ok, other=0.0)
    rstd = tl.load(rstd_ptr + rows, mask=row_ok, other=0.0)
    w = tl.load(w_ptr + cols, mask=col_ok, other=0.0).to(tl.float32)
    xhat = tl.where(ok, (x - mean[:, None]) * rstd[:, None], 0.0)
    wdy = dy * w[None, :]
    c1 = tl.sum(xhat * wdy, axis=1) / E
    c2 = tl.sum(wdy, axis=1) / E
    dx = (wdy - (xhat * c1[:, None] + c2[:, None])) * rstd[:, None]
    tl.store(dx_ptr + offs, dx.to(dx_ptr.dtype.element_ty), mask=ok)
    tl.store(part_ptr + pid * 2 * E + cols, tl.sum(dy * xhat, axis=0), mask=col_ok)
    tl.store(part_ptr + pid * 2 * E + E + cols, tl.sum(dy, axis=0), mask=col_ok)


# --------------------------------------------------------------------------------------------
# launchers (plain tensors in, tensors out; the torch.library glue is in costformer.ops)
# --------------------------------------------------------------------------------------------
def _tile_shape(e: int, tile: int) -> tuple[int, int]:
    ep = triton.next_power_of_2(e)
    return max(1, tile // ep), ep


def layer_norm_forward(x, weight, bias, eps: float, out_dtype, tile: int = TILE, num_warps: int = NUM_WARPS):
    """x [M, E] contiguous (E <= MAX_CHANNELS), weight, bias [E] -> (y [M, E] in out_dtype, mean [M],
    rstd [M] float32)."""
    m, e = x.shape
    rows, ep = _tile_shape(e, tile)
    y = torch.empty((m, e), device=x.device, dtype=out_dtype)
    mean = torch.empty(m, device=x.device, dtype=torch.float32)
    rstd = torch.empty_like(mean)
    if m:
        launch(forward_kernel, (triton.cdiv(m, rows),), x, weight, bias, y, mean, rstd, m, e, float(eps), ROWS=rows, EP=ep,
                                                num_warps=num_warps)
    return y, mean, rstd


def layer_norm_backward(dy, x, weight, mean, rstd, tile: int = TILE, num_warps: int = NUM_WARPS):
    """dy, x [M, E] contiguous, weight [E], mean, rstd [M] -> (dx [M, E] in x's dtype, [dweight; dbias]
    [2, E] float32)."""
    m, e = x.shape
    rows, ep = _tile_shape(e, tile)
    programs = triton.cdiv(m, rows)
    dx = torch.empty_like(x)
    if not m:
        return dx, torch.zeros((2, e), device=x.device, dtype=torch.float32)
    part = torch.empty((programs, 2, e), device=x.device, dtype=torch.float32)  # every program writes its row
    launch(backward_kernel, (programs,), dy, x, weight, mean, rstd, dx, part, m, e, ROWS=rows, EP=ep, num_warps=num_warps)
    return dx, part.sum(0)
