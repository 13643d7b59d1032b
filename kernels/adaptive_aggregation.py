"""Triton kernel: PatchmatchNet's adaptive spatial aggregation (PatchmatchNet eq. 3) in one pass.
Installed as ``costformer._kernels.adaptive_aggregation``.

    out[b, d, p] = Σ_k sim_k · (w_k / Σ_j w_j)
    w_k = sigmoid(4 − 2 · clamp(|inv_k − inv[b, d, p]| / interval_scale, 0, 4)) · fw[b, k, p]

``x_k`` is plane ``x[b, d]`` sampled at neighbour k of pixel p as ``F.grid_sample`` does
(bilinear, ``padding_mode="border"``, ``align_corners=False``). Layouts (contiguous; S = H·W):
``sim [B, D, S]``, ``inv [B, D, S]``, ``grid [B, K, S, 2]`` (normalised (x, y) of the K
neighbours), ``fw [B, K, S]``, each float32 or 16-bit and read as float32; ``out [B, D, S]``
float32. Accumulation in float32; indices within a batch entry in 32 bits (D·S < 2^31).

A program takes BLOCK pixels of one batch entry: it reads their K grid points and K feature
weights once and keeps, per neighbour, the offset of the top-left corner, the steps to the other
corners and the four bilinear weights in registers (tuples unrolled over the constexpr K), then
loops over the D hypotheses. Per hypothesis it samples inv at the K neighbours (the weights w_k,
summed k = 0 … K−1 in order), then sim, adding ``sim_k · (w_k / Σ w)`` in order k: the
reference's steps (normalise, multiply, sum) with IEEE divisions (``div_rn``). Nothing of size
[B, D, K, H, W] exists.

Bilinear sampling as PyTorch's grid sampler: ``ix = ((gx + 1)·W − 1) / 2`` clipped to
[0, W − 1] (NaN to 0), ``x0 = floor(ix)``, corners accumulated nw, ne, sw, se, with fused
multiply-adds where PyTorch's compiled CPU kernel has them (the same bits; nvcc's default
contraction fuses its CUDA kernel alike). The launch turns Triton's own contraction off, so every
other step rounds as the reference's separate elementwise ops do.
After clipping, a corner outside the image has weight 0 (ix = W − 1 exactly): it is read at the
clamped in-image column / row with weight 0 (for finite values the same sum as skipping it), so
every offset lies in the plane and the gathers need no mask. Against the reference on the CPU
(interpreter): most outputs to the bit, the others off by about 1e-7 relative (PyTorch sums over
K in another order, and its exp rounds otherwise). ``interval_scale`` is a float argument (no
host sync: the launch can be captured in a CUDA graph).

Import lazily: Triton reads ``TRITON_INTERPRET`` when these ``@triton.jit`` functions are created.
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl
from .launch import launch

MAX_K = 32  # neighbours are unrolled (tl.static_range), their geometry held in registers
BLOCK = 128  # pixels per program: one per thread at 4 warps (≈ 8·K registers of geometry each)
NUM_WARPS = 4


@triton.jit
def _sample(base, o, dx, dy, nw, ne, sw, se):
    """Bilinear sample at one neighbour per pixel: corner ``base[o]`` and its right / lower
    neighbours, accumulated in PyTorch's corner order."""
    acc = tl.load(base + o).to(tl.float32) * nw
    acc = tl.fma(tl.load(base + (o + dx)).to(tl.float32), ne, acc)
    acc = tl.fma(tl.load(base + (o + dy)).to(tl.float32), sw, acc)
    acc = tl.fma(tl.load(base + (o + dx + dy)).to(tl.float32), se, acc)
    return acc


@triton.jit
def adaptive_aggregation_kernel(sim_ptr, inv_ptr, grid_ptr, fw_ptr, out_ptr, D, H, W, interval_scale,
                                K: tl.constexpr, BLOCK: tl.constexpr):
    """Program (pixel block, b): pixels ``block·BLOCK …`` of batch entry b, all D hypotheses."""
    pid_p = tl.program_id(0)
    pid_b = tl.program_id(1).to(tl.int64)
    S = H * W
    offs = pid_p * BLOCK + tl.arange(0, BLOCK)
    valid = offs < S
    wf = W * 1.0  # (not W.to: a side of 1 may come specialised as a constant)
    hf = H * 1.0

    # per neighbour, once: corner offset and steps, bilinear weights, feature weight
    o_t = ()
    dx_t = ()
    dy_t = ()
    nw_t = ()
    ne_t = ()
    sw_t = ()
    se_t = ()
    fw_t = ()
    for k in tl.static_range(K):
        g = grid_ptr + ((pid_b * K + k) * S + offs) * 2
        gx = tl.load(g, mask=valid, other=0.0).to(tl.float32)
        gy = tl.load(g + 1, mask=valid, other=0.0).to(tl.float32)
        ix = tl.fma(gx + 1.0, wf * 0.5, -0.5)  # unnormalise (align_corners=False), then clip (border)
        iy = tl.fma(gy + 1.0, hf * 0.5, -0.5)
        ix = tl.minimum(tl.maximum(ix, 0.0), wf - 1.0)  # maximum(NaN, 0) = 0, as PyTorch clips
        iy = tl.minimum(tl.maximum(iy, 0.0), hf - 1.0)
        x0 = tl.floor(ix)
        y0 = tl.floor(iy)
        x1 = x0 + 1.0
        y1 = y0 + 1.0
        x0i = x0.to(tl.int32)
        y0i = y0.to(tl.int32)
        in_x1 = x0i + 1 < W  # else ix = W − 1: the east corners' weights are 0
        in_y1 = y0i + 1 < H
        o_t = o_t + (y0i * W + x0i,)
        dx_t = dx_t + (tl.where(in_x1, 1, 0),)
        dy_t = dy_t + (tl.where(in_y1, W, 0),)
        nw_t = nw_t + ((x1 - ix) * (y1 - iy),)
        ne_t = ne_t + (tl.where(in_x1, (ix - x0) * (y1 - iy), 0.0),)
        sw_t = sw_t + (tl.where(in_y1, (x1 - ix) * (iy - y0), 0.0),)
        se_t = se_t + (tl.where(in_x1 & in_y1, (ix - x0) * (iy - y0), 0.0),)
        fw_t = fw_t + (tl.load(fw_ptr + (pid_b * K + k) * S + offs, mask=valid, other=1.0).to(tl.float32),)

    inv_b = inv_ptr + pid_b * D * S
    sim_b = sim_ptr + pid_b * D * S
    out_b = out_ptr + pid_b * D * S
    for d in range(D):
        # 32-bit indices into the batch entry (D·S < 2^31, the launcher checks): 64-bit corner
        # offsets would be hoisted out of this loop, 8·K registers more
        plane = d * S
        centre = tl.load(inv_b + (plane + offs), mask=valid, other=0.0).to(tl.float32)
        # depth x feature weights and their sum, k = 0 … K−1
        w_t = ()
        total = tl.zeros((BLOCK,), dtype=tl.float32)
        for k in tl.static_range(K):
            inv_k = _sample(inv_b, plane + o_t[k], dx_t[k], dy_t[k], nw_t[k], ne_t[k], sw_t[k], se_t[k])
            dist = tl.math.div_rn(tl.abs(inv_k - centre), interval_scale)
            z = 4.0 - 2.0 * tl.minimum(tl.maximum(dist, 0.0), 4.0)
            w_k = tl.math.div_rn(1.0, 1.0 + tl.exp(-z)) * fw_t[k]  # sigmoid as PyTorch's: 1 / (1 + exp(−z))
            w_t = w_t + (w_k,)
            total += w_k
        # the normalised weights applied to the sampled similarity
        acc = tl.zeros((BLOCK,), dtype=tl.float32)
        for k in tl.static_range(K):
            sim_k = _sample(sim_b, plane + o_t[k], dx_t[k], dy_t[k], nw_t[k], ne_t[k], sw_t[k], se_t[k])
            acc += sim_k * tl.math.div_rn(w_t[k], total)
        tl.store(out_b + (plane + offs), acc, mask=valid)


# --------------------------------------------------------------------------------------------
# launcher (plain tensors in, tensor out; the torch.library glue is in costformer.ops)
# --------------------------------------------------------------------------------------------
def adaptive_aggregation_forward(sim, inv, grid, fw, interval_scale: float, height: int, width: int,
                                 block: int = BLOCK, num_warps: int = NUM_WARPS):
    """sim [B, D, S], inv [B, D, S], grid [B, K, S, 2], fw [B, K, S] (contiguous; S = height·width)
    -> out [B, D, S] float32."""
    b, d, s = sim.shape
    k = fw.shape[1]
    if d * s >= 2**31:
        raise ValueError(f"D·H·W = {d * s} values per batch entry: the kernel indexes them in 32 bits")
    out = torch.empty((b, d, s), device=sim.device, dtype=torch.float32)
    if out.numel() == 0:
        return out
    launch(adaptive_aggregation_kernel, (triton.cdiv(s, block), b), sim, inv, grid, fw, out, d, height, width,
           float(interval_scale), K=k, BLOCK=block, num_warps=num_warps, enable_fp_fusion=False)
    return out
