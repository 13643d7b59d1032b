"""Triton kernel: one top-down step of PatchmatchNet's feature pyramid (FPN) in one pass. Installed as
``costformer._kernels.pyramid_merge``.

    merged[b, :, y, x] = up2(coarse)[b, :, y, x] + Wl · lateral[b, :, y, x] + bl
    out[b, :, y, x]    = Wo · merged[b, :, y, x]

``up2`` is ``F.interpolate(scale_factor=2, mode="bilinear", align_corners=False)`` as PyTorch's CUDA
kernel computes it: source row ``max(0.5·(y + 0.5) − 0.5, 0)``, corner ``y0 = floor``, ``y1 = y0 + 1``
clamped to the last row, weights ``1 − λ`` and ``λ``, ``λy0·(λx0·v00 + λx1·v01) + λy1·(λx0·v10 +
λx1·v11)``. Shapes: ``coarse [B, M, h, w]``, ``lateral [B, Cl, 2h, 2w]``, ``Wl [M, Cl]``, ``bl [M]``,
``Wo [Co, M]``, any strides (channels-last is what the pyramid has on a GPU); ``out [B, Co, 2h, 2w]``
and, with ``KEEP``, ``merged [B, M, 2h, 2w]``, both written with the strides they are given.
M, Cl and Co are powers of two from 16 (PatchmatchNet: M 64, Cl 32 / 16, Co 32 / 16).

A program takes BLOCK output pixels (flattened over b, y, x) and every channel: the four corners of
its M coarse channels as ``[BLOCK, M]`` tiles, the lateral ``[BLOCK, Cl]`` tile, the two 1x1
convolutions as tensor-core products (operands in the weights' dtype, fp32 accumulation, PREC for
fp32 operands: ``tf32`` where cuDNN's convolutions may use TF32, else ``ieee``), the merged map in
registers. Without ``KEEP`` the merged map, the largest tensor of the pyramid (64 channels at half
the image's size), is never written. No host sync: the launch can be captured in a CUDA graph.

Import lazily: Triton reads ``TRITON_INTERPRET`` when these ``@triton.jit`` functions are created.
"""
from __future__ import annotations

import triton
import triton.language as tl
from .launch import launch

BLOCK = 64  # output pixels per program
NUM_WARPS = 8  # [BLOCK, M] fp32 tiles: 16 values a thread at M = 64


@triton.jit
def pyramid_merge_kernel(coarse_ptr, lat_ptr, wl_ptr, bl_ptr, wo_ptr, out_ptr, merged_ptr,
                         n_pix, h, w, sc_b, sc_c, sc_y, sc_x, sl_b, sl_c, sl_y, sl_x,
                         so_b, so_c, so_y, so_x, sm_b, sm_c, sm_y, sm_x,
                         M: tl.constexpr, CL: tl.constexpr, CO: tl.constexpr, KEEP: tl.constexpr,
                         PREC: tl.constexpr, BLOCK: tl.constexpr):
    """Program p: output pixels ``p·BLOCK …`` of the ``[B, 2h, 2w]`` grid, every channel."""
    pid = tl.program_id(0)
    pix = pid * BLOCK + tl.arange(0, BLOCK)
    valid = pix < n_pix
    pix = tl.where(valid, pix, 0).to(tl.int64)
    W2 = 2 * w
    H2 = 2 * h
    xo = pix % W2
    t = pix // W2
    yo = t % H2
    b = t // H2
    # area_pixel_compute_source_index (align_corners=False, scale 1/2), clamped at 0
    sy = tl.maximum((yo.to(tl.float32) + 0.5) * 0.5 - 0.5, 0.0)
    sx = tl.maximum((xo.to(tl.float32) + 0.5) * 0.5 - 0.5, 0.0)
    y0 = sy.to(tl.int64)  # floor: sy >= 0
    x0 = sx.to(tl.int64)
    ly1 = sy - y0.to(tl.float32)
    lx1 = sx - x0.to(tl.float32)
    ly0 = 1.0 - ly1
    lx0 = 1.0 - lx1
    y1 = y0 + (y0 < h - 1).to(tl.int64)
    x1 = x0 + (x0 < w - 1).to(tl.int64)

    m = tl.arange(0, M)
    vm = valid[:, None]
    cm = m.to(tl.int64)[None, :] * sc_c
    base = coarse_ptr + b[:, None] * sc_b + cm
    v00 = tl.load(base + (y0 * sc_y + x0 * sc_x)[:, None], mask=vm, other=0.0).to(tl.float32)
    v01 = tl.load(base + (y0 * sc_y + x1 * sc_x)[:, None], mask=vm, other=0.0).to(tl.float32)
    v10 = tl.load(base + (y1 * sc_y + x0 * sc_x)[:, None], mask=vm, other=0.0).to(tl.float32)
    v11 = tl.load(base + (y1 * sc_y + x1 * sc_x)[:, None], mask=vm, other=0.0).to(tl.float32)
    up = ly0[:, None] * (lx0[:, None] * v00 + lx1[:, None] * v01) + ly1[:, None] * (lx0[:, None] * v10 + lx1[:, None] * v11)

    wdt = wl_ptr.dtype.element_ty
    cl = tl.arange(0, CL)
    lat = tl.load(lat_ptr + (b * sl_b + yo * sl_y + xo * sl_x)[:, None] + cl.to(tl.int64)[None, :] * sl_c,
                  mask=vm, other=0.0).to(wdt)                                    # [BLOCK, CL]
    wl_t = tl.load(wl_ptr + m[None, :] * CL + cl[:, None])                      # [CL, M] = Wlᵀ
    merged = tl.dot(lat, wl_t, input_precision=PREC) + tl.load(bl_ptr + m).to(tl.float32)[None, :] + up
    if KEEP:
        tl.store(merged_ptr + (b * sm_b + yo * sm_y + xo * sm_x)[:, None] + m.to(tl.int64)[None, :] * sm_c,
                 merged.to(merged_ptr.dtype.element_ty), mask=vm)
    co = tl.arange(0, CO)
    wo_t = tl.load(wo_ptr + co[None, :] * M + m[:, None])                        # [M, CO] = Woᵀ
    out = tl.dot(merged.to(wdt), wo_t, input_precision=PREC)
    tl.store(out_ptr + (b * so_b + yo * so_y + xo * so_x)[:, None] + co.to(tl.int64)[None, :] * so_c,
             out.to(out_ptr.dtype.element_ty), mask=vm)


# --------------------------------------------------------------------------------------------
# launcher (plain tensors in, tensors out; the torch.library glue is in costformer.ops)
# --------------------------------------------------------------------------------------------
def pyramid_merge_forward(coarse, lateral, lateral_weight, lateral_bias, out_weight, out, merged, prec: str,
                          block: int = BLOCK, num_warps: int = NUM_WARPS):
    """Writes ``out`` (and ``merged``, unless None) from ``coarse [B, M, h, w]`` and ``lateral
    [B, Cl, 2h, 2w]`` (any strides); the weights ``[M, Cl]``, ``[M]``, ``[Co, M]`` contiguous, in
    the products' dtype."""
    b, m, h, w = coarse.shape
    cl, co = lateral.shape[1], out_weight.shape[0]
    n_pix = b * 4 * h * w
    if n_pix == 0:
        return
    keep = merged is not None
    mref = merged if keep else out
    launch(pyramid_merge_kernel, (triton.cdiv(n_pix, block),),
        coarse, lateral, lateral_weight, lateral_bias, out_weight, out, mref, n_pix, h, w,
        *coarse.stride(), *lateral.stride(), *out.stride(), *(mref.stride() if keep else (0, 0, 0, 0)),
        M=m, CL=cl, CO=co, KEEP=keep, PREC=prec, BLOCK=block, num_warps=num_warps)
