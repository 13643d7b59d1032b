"""Triton kernel: the feature similarity of PatchmatchNet's evaluation neighbours (the input of
adaptive evaluation's feature-weight net, PatchmatchNet §3.3 / eq. 3) in one pass. Installed as
``costformer._kernels.neighbour_correlation``.

    out[b, g, k, p] = 1/(C/G) · Σ_{c in group g} feat[b, c](grid[b, k, p]) · feat[b, c, p]

Layouts (contiguous): ``feat [B, C, H, W]`` float32 / bfloat16 / float16 (read as float32);
``grid [B, K·H, W, 2]`` normalised (x, y) of neighbour k of pixel p in row ``k·H + p // W``, any
float dtype (read as float32); ``out [B, G, K, H, W]`` (written in its dtype, float32 as the op
uses it). ``feat[b, c](x, y)`` is ``grid_sample``'s bilinear sample with border padding and
``align_corners=False``, computed as PyTorch's CUDA grid sampler does: ``ix = ((gx + 1)·W − 1) / 2``
clipped to ``[0, W − 1]``, corners ``x0 = floor(ix)``, ``x0 + 1``, corners outside the image
contribute nothing, the nw, ne, sw, se terms added in that order. Accumulation in float32, the
group's channels summed in channel order, then divided by C/G (correctly rounded).

A program takes BLOCK pixels of one batch entry and, per neighbour k, a ``[G, BLOCK]`` tile: the
bilinear corners and weights are computed once per neighbour and shared by every channel; the
channel loop gathers the four corners of channel ``g·C/G + c`` of every group at once and adds
the product with the centre's value. The sampled ``[B, C, K, H, W]`` neighbours are never
written. No host sync: the launch can be captured in a CUDA graph.

Import lazily: Triton reads ``TRITON_INTERPRET`` when these ``@triton.jit`` functions are created.
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl
from .launch import launch

BLOCK = 256  # pixels per program
NUM_WARPS = 8  # two pixels a thread: sm_90 ptxas gives 128 registers at G = 8 (254 at 4 warps), 80 at G = 4


@triton.jit
def neighbour_correlation_kernel(feat_ptr, grid_ptr, out_ptr, H, W,
                                 C: tl.constexpr, G: tl.constexpr, GP: tl.constexpr, K: tl.constexpr,
                                 BLOCK: tl.constexpr):
    """Program (p-block, b): pixels ``p-block·BLOCK …`` of batch entry b, all K neighbours and G groups."""
    pid_p = tl.program_id(0)
    b = tl.program_id(1).to(tl.int64)
    CG: tl.constexpr = C // G
    HW = H * W
    p = pid_p * BLOCK + tl.arange(0, BLOCK)
    pm = p < HW
    gi = tl.arange(0, GP)
    m2 = (gi < G)[:, None] & pm[None, :]                                   # [GP, BLOCK]
    # first channel plane of each group; channel steps of HW (64-bit: no overflow of c·HW)
    planes = feat_ptr + b * C * HW + (gi * CG).to(tl.int64)[:, None] * HW  # [GP, 1]
    outs = out_ptr + b * G * K * HW + (gi * K).to(tl.int64)[:, None] * HW + p[None, :]
    wf = W * 1.0  # (not W.to: an H or W of 1 may come specialised as a constant)
    hf = H * 1.0
    for k in tl.static_range(K):
        # grid_sampler_compute_source_index (bilinear, border, align_corners=False)
        gofs = ((b * K + k) * HW + p) * 2
        gx = tl.load(grid_ptr + gofs, mask=pm, other=0.0).to(tl.float32)
        gy = tl.load(grid_ptr + gofs + 1, mask=pm, other=0.0).to(tl.float32)
        ix = tl.minimum(tl.maximum(((gx + 1.0) * wf - 1.0) * 0.5, 0.0), wf - 1.0)
        iy = tl.minimum(tl.maximum(((gy + 1.0) * hf - 1.0) * 0.5, 0.0), hf - 1.0)
        x0f = tl.floor(ix)
        y0f = tl.floor(iy)
        x1f = x0f + 1.0
        y1f = y0f + 1.0
        nw = (x1f - ix) * (y1f - iy)
        ne = (ix - x0f) * (y1f - iy)
        sw = (x1f - ix) * (iy - y0f)
        se = (ix - x0f) * (iy - y0f)
        x0 = x0f.to(tl.int32)
        y0 = y0f.to(tl.int32)
        vx0 = (x0 >= 0) & (x0 < W)  # always after clipping, save for NaN coordinates
        vx1 = (x0 >= -1) & (x0 < W - 1)
        vy0 = (y0 >= 0) & (y0 < H)
        vy1 = (y0 >= -1) & (y0 < H - 1)
        mnw = (vx0 & vy0)[None, :]
        mne = (vx1 & vy0)[None, :]
        msw = (vx0 & vy1)[None, :]
        mse = (vx1 & vy1)[None, :]
        inw = tl.where(vx0 & vy0, y0 * W + x0, 0)[None, :]  # in-image offsets only
        nw2 = nw[None, :]
        ne2 = ne[None, :]
        sw2 = sw[None, :]
        se2 = se[None, :]

        acc = tl.zeros((GP, BLOCK), dtype=tl.float32)
        plane = planes
        for c in range(CG):
            v = tl.load(plane + inw, mask=m2 & mnw, other=0.0).to(tl.float32)
            s = tl.where(mnw, v * nw2, 0.0)
            v = tl.load(plane + inw + 1, mask=m2 & mne, other=0.0).to(tl.float32)
            s = tl.where(mne, s + v * ne2, s)
            v = tl.load(plane + inw + W, mask=m2 & msw, other=0.0).to(tl.float32)
            s = tl.where(msw, s + v * sw2, s)
            v = tl.load(plane + inw + W + 1, mask=m2 & mse, other=0.0).to(tl.float32)
            s = tl.where(mse, s + v * se2, s)
            centre = tl.load(plane + p[None, :], mask=m2, other=0.0).to(tl.float32)
            acc += s * centre
            plane += HW
        res = tl.math.div_rn(acc, tl.full((GP, BLOCK), CG, tl.float32))
        tl.store(outs + k * HW, res.to(out_ptr.dtype.element_ty), mask=m2)


# --------------------------------------------------------------------------------------------
# launcher (plain tensors in, tensor out; the torch.library glue is in costformer.ops)
# --------------------------------------------------------------------------------------------
def neighbour_correlation_forward(feat, grid, groups: int, out_dtype=torch.float32,
                                  block: int = BLOCK, num_warps: int = NUM_WARPS):
    """feat [B, C, H, W] and grid [B, K·H, W, 2] contiguous -> [B, G, K, H, W] in ``out_dtype``."""
    b, c, h, w = feat.shape
    k = grid.shape[1] // h
    out = torch.empty((b, groups, k, h, w), device=feat.device, dtype=out_dtype)
    if out.numel() == 0:
        return out
    launch(neighbour_correlation_kernel, (triton.cdiv(h * w, block), b), feat, grid, out, h, w,
           C=c, G=groups, GP=triton.next_power_of_2(groups), K=k, BLOCK=block, num_warps=num_warps)
    return out
