"""Triton kernels: fused homography warping (eq. 1) + group-wise correlation (eq. 2) and the
CasMVSNet variance cost, forward and backward; UniMVSNet's adaptive cost, forward. Installed as
``costformer._kernels.correlation``.

Layouts (all contiguous): features NCHW, ``ref [B, C, H, W]``, ``src [B, V, C, Hs, Ws]``;
``proj [B, V, 12]`` float32 = rows of ``(src_proj @ inv(ref_proj))[:3, :4]``; ``depth [B, D, H, W]``
and ``weights [B, V, H, W]`` float32. Projections and bilinear weights are computed in float32,
accumulation in float32, outputs written in the features' dtype. Conventions as
:mod:`costformer.ops.warp` (align_corners=True pixels, zero padding, source z <= 1e-3 samples
nothing). The warped ``[B, C, D, H, W]`` volume is never written.

Backward: the reference-feature and view-weight gradients are gathered per program
(deterministic); the source-feature gradient is a bilinear scatter with float32 atomics
(non-deterministic summation order, like ``grid_sample``'s backward).

Import lazily: Triton reads ``TRITON_INTERPRET`` when these ``@triton.jit`` functions are created.
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl
from .launch import launch

MIN_SOURCE_DEPTH = 1e-3
VIEW_WEIGHT_EPS = 1e-5


@triton.jit
def _bilinear_setup(proj_ptr, pv, px, py, dep, Hs, Ws):
    """Source corners of reference pixels (px, py) at depth ``dep`` for projection row ``pv``.

    Returns (i00, w00, m00, w01, m01, w10, m10, w11, m11): flat index of the top-left corner
    and, per corner (y, x) in {0,1}², bilinear weight and in-image mask (eq. 1).
    """
    m0 = tl.load(proj_ptr + pv + 0)
    m1 = tl.load(proj_ptr + pv + 1)
    m2 = tl.load(proj_ptr + pv + 2)
    m3 = tl.load(proj_ptr + pv + 3)
    m4 = tl.load(proj_ptr + pv + 4)
    m5 = tl.load(proj_ptr + pv + 5)
    m6 = tl.load(proj_ptr + pv + 6)
    m7 = tl.load(proj_ptr + pv + 7)
    m8 = tl.load(proj_ptr + pv + 8)
    m9 = tl.load(proj_ptr + pv + 9)
    m10 = tl.load(proj_ptr + pv + 10)
    m11 = tl.load(proj_ptr + pv + 11)
    X = (m0 * px + m1 * py + m2) * dep + m3
    Y = (m4 * px + m5 * py + m6) * dep + m7
    Z = (m8 * px + m9 * py + m10) * dep + m11
    valid = Z > 1e-3
    zs = tl.where(valid, Z, 1.0)
    wsf = Ws.to(tl.float32)
    hsf = Hs.to(tl.float32)
    x = tl.minimum(tl.maximum(X / zs, -2.0), wsf + 1.0)
    y = tl.minimum(tl.maximum(Y / zs, -2.0), hsf + 1.0)
    x0f = tl.floor(x)
    y0f = tl.floor(y)
    fx = x - x0f
    fy = y - y0f
    x0 = x0f.to(tl.int32)
    y0 = y0f.to(tl.int32)
    vx0 = (x0 >= 0) & (x0 < Ws)
    vx1 = (x0 >= -1) & (x0 < Ws - 1)
    vy0 = (y0 >= 0) & (y0 < Hs) & valid
    vy1 = (y0 >= -1) & (y0 < Hs - 1) & valid
    i00 = y0 * Ws + x0
    return (i00,
            (1.0 - fx) * (1.0 - fy), vx0 & vy0,
            fx * (1.0 - fy), vx1 & vy0,
            (1.0 - fx) * fy, vx0 & vy1,
            fx * fy, vx1 & vy1)


# --------------------------------------------------------------------------------------------
# group-wise correlation, single- or multi-view (view-weighted), forward
# --------------------------------------------------------------------------------------------
@triton.jit
def corr_fwd_kernel(ref_ptr, src_ptr, proj_ptr, depth_ptr, w_ptr, out_ptr,
                    C, H, W, Hs, Ws, CPG, inv_cpg,
                    D: tl.constexpr, V: tl.constexpr, G: tl.constexpr, BLOCK_P: tl.constexpr,
                    BLOCK_G: tl.constexpr, BLOCK_K: tl.constexpr, WEIGHTED: tl.constexpr):
    """out[b, g, d, p] = Σ_v w_v S_v / (Σ_v w_v + ε)  (or S_0 unweighted), S_v from eq. 2.

    Tiles are [group, channel-in-group, pixel] with pixels fastest, so a warp's gathers hit
    neighbouring source pixels of one channel plane."""
    pid_p = tl.program_id(0)
    d = tl.program_id(1)
    b = tl.program_id(2).to(tl.int64)
    HW = H * W
    HWs = Hs * Ws
    p = pid_p * BLOCK_P + tl.arange(0, BLOCK_P)
    pm = p < HW
    px = (p % W).to(tl.float32)
    py = (p // W).to(tl.float32)
    gi = tl.arange(0, BLOCK_G)
    ki = tl.arange(0, BLOCK_K)
    ch = gi[:, None] * CPG + ki[None, :]                       # [BG, BK]
    cm = (gi[:, None] < G) & (ki[None, :] < CPG)
    m3 = cm[:, :, None] & pm[None, None, :]                   # [BG, BK, BP]
    ref = tl.load(ref_ptr + b * C * HW + ch[:, :, None] * HW + p[None, None, :], mask=m3, other=0.0)
    ref = ref.to(tl.float32)
    dep = tl.load(depth_ptr + (b * D + d) * HW + p, mask=pm, other=1.0)
    acc = tl.zeros([BLOCK_G, BLOCK_P], dtype=tl.float32)
    wsum = tl.zeros([BLOCK_P], dtype=tl.float32)
    coff = ch[:, :, None] * HWs
    for v in range(V):
        i00, w00, k00, w01, k01, w10, k10, w11, k11 = _bilinear_setup(
            proj_ptr, (b * V + v) * 12, px, py, dep, Hs, Ws)
        sb = src_ptr + (b * V + v) * C * HWs + coff
        a = i00[None, None, :]
        s = w00[None, None, :] * tl.load(sb + a, mask=m3 & k00[None, None, :], other=0.0).to(tl.float32)
        s += w01[None, None, :] * tl.load(sb + a + 1, mask=m3 & k01[None, None, :], other=0.0).to(tl.float32)
        s += w10[None, None, :] * tl.load(sb + a + Ws, mask=m3 & k10[None, None, :], other=0.0).to(tl.float32)
        s += w11[None, None, :] * tl.load(sb + a + Ws + 1, mask=m3 & k11[None, None, :], other=0.0).to(tl.float32)
        sim = tl.sum(ref * s, axis=1) * inv_cpg                # [BG, BP]
        if WEIGHTED:
            wv = tl.load(w_ptr + (b * V + v) * HW + p, mask=pm, other=0.0)
            acc += wv[None, :] * sim
            wsum += wv
        else:
            acc += sim
    if WEIGHTED:
        acc = acc / (wsum[None, :] + 1e-5)
    optr = out_ptr + ((b * G + gi[:, None]) * D + d) * HW + p[None, :]
    tl.store(optr, acc.to(out_ptr.dtype.element_ty), mask=(gi[:, None] < G) & pm[None, :])


# --------------------------------------------------------------------------------------------
# backward: one program per (pixel block, group, batch), loops over views and hypotheses
# --------------------------------------------------------------------------------------------
@triton.jit
def corr_bwd_kernel(gout_ptr, ref_ptr, src_ptr, proj_ptr, depth_ptr, w_ptr,
                    gref_ptr, gsrc_ptr, gw_ptr,
                    B, C, H, W, Hs, Ws, CPG, inv_cpg,
                    D: tl.constexpr, V: tl.constexpr, G: tl.constexpr, BLOCK_P: tl.constexpr,
                    BLOCK_K: tl.constexpr, WEIGHTED: tl.constexpr):
    """gref (gather, deterministic), gsrc (float32 atomics), gw partials [G, B, V, HW]:
    Σ_d ∂L/∂out_d · S_v,d / (Σ w + ε), from which the caller forms ∂L/∂w (the output is not read)."""
    pid_p = tl.program_id(0)
    g = tl.program_id(1)
    b = tl.program_id(2).to(tl.int64)
    HW = H * W
    HWs = Hs * Ws
    p = pid_p * BLOCK_P + tl.arange(0, BLOCK_P)
    pm = p < HW
    px = (p % W).to(tl.float32)
    py = (p // W).to(tl.float32)
    ki = tl.arange(0, BLOCK_K)
    km = ki < CPG
    ch = g * CPG + ki
    m2 = km[:, None] & pm[None, :]                             # [BK, BP]
    ref = tl.load(ref_ptr + b * C * HW + ch[:, None] * HW + p[None, :], mask=m2, other=0.0).to(tl.float32)
    inv_den = tl.zeros([BLOCK_P], dtype=tl.float32) + 1.0
    if WEIGHTED:
        wsum = tl.zeros([BLOCK_P], dtype=tl.float32)
        for v in range(V):
            wsum += tl.load(w_ptr + (b * V + v) * HW + p, mask=pm, other=0.0)
        inv_den = 1.0 / (wsum + 1e-5)
    gref = tl.zeros([BLOCK_K, BLOCK_P], dtype=tl.float32)
    coff = ch[:, None] * HWs
    for v in range(V):
        if WEIGHTED:
            scale = tl.load(w_ptr + (b * V + v) * HW + p, mask=pm, other=0.0) * inv_den
        else:
            scale = inv_den
        scale = scale * inv_cpg
        gw = tl.zeros([BLOCK_P], dtype=tl.float32)
        sb = src_ptr + (b * V + v) * C * HWs + coff
        gb = gsrc_ptr + (b * V + v) * C * HWs + coff
        for d in range(D):
            oidx = ((b * G + g) * D + d) * HW + p
            go = tl.load(gout_ptr + oidx, mask=pm, other=0.0).to(tl.float32)
            dep = tl.load(depth_ptr + (b * D + d) * HW + p, mask=pm, other=1.0)
            i00, w00, k00, w01, k01, w10, k10, w11, k11 = _bilinear_setup(
                proj_ptr, (b * V + v) * 12, px, py, dep, Hs, Ws)
            a = i00[None, :]
            k00 = m2 & k00[None, :]
            k01 = m2 & k01[None, :]
            k10 = m2 & k10[None, :]
            k11 = m2 & k11[None, :]
            s = w00[None, :] * tl.load(sb + a, mask=k00, other=0.0).to(tl.float32)
            s += w01[None, :] * tl.load(sb + a + 1, mask=k01, other=0.0).to(tl.float32)
            s += w10[None, :] * tl.load(sb + a + Ws, mask=k10, other=0.0).to(tl.float32)
            s += w11[None, :] * tl.load(sb + a + Ws + 1, mask=k11, other=0.0).to(tl.float32)
            if WEIGHTED:
                gw += go * (tl.sum(ref * s, axis=0) * inv_cpg)
            gs = go * scale
            gref += gs[None, :] * s
            t = gs[None, :] * ref
            tl.atomic_add(gb + a, t * w00[None, :], mask=k00, sem="relaxed")
            tl.atomic_add(gb + a + 1, t * w01[None, :], mask=k01, sem="relaxed")
            tl.atomic_add(gb + a + Ws, t * w10[None, :], mask=k10, sem="relaxed")
            tl.atomic_add(gb + a + Ws + 1, t * w11[None, :], mask=k11, sem="relaxed")
        if WEIGHTED:
            tl.store(gw_ptr + ((g * B + b) * V + v) * HW + p, gw * inv_den, mask=pm)
    tl.store(gref_ptr + b * C * HW + ch[:, None] * HW + p[None, :],
             gref.to(gref_ptr.dtype.element_ty), mask=m2)


# --------------------------------------------------------------------------------------------
# CasMVSNet variance cost: mean over V+1 views of f² minus the squared mean
# --------------------------------------------------------------------------------------------
@triton.jit
def _sample_tile(sb, i00, w00, k00, w01, k01, w10, k10, w11, k11, m2, Ws):
    """Bilinear sample of a [channels, pixels] tile; sb holds the channel plane offsets."""
    a = i00[None, :]
    s = w00[None, :] * tl.load(sb + a, mask=m2 & k00[None, :], other=0.0).to(tl.float32)
    s += w01[None, :] * tl.load(sb + a + 1, mask=m2 & k01[None, :], other=0.0).to(tl.float32)
    s += w10[None, :] * tl.load(sb + a + Ws, mask=m2 & k10[None, :], other=0.0).to(tl.float32)
    s += w11[None, :] * tl.load(sb + a + Ws + 1, mask=m2 & k11[None, :], other=0.0).to(tl.float32)
    return s


@triton.jit
def var_fwd_kernel(ref_ptr, src_ptr, proj_ptr, depth_ptr, out_ptr,
                   C, H, W, Hs, Ws, NCB, inv_n,
                   D: tl.constexpr, V: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr):
    """out[b, c, d, p] = mean_v f_v² − (mean_v f_v)², f_0 = ref, f_v = warped source v."""
    pid_p = tl.program_id(0)
    d = tl.program_id(1)
    pid_bc = tl.program_id(2)
    b = (pid_bc // NCB).to(tl.int64)
    cb = pid_bc % NCB
    HW = H * W
    HWs = Hs * Ws
    p = pid_p * BLOCK_P + tl.arange(0, BLOCK_P)
    pm = p < HW
    px = (p % W).to(tl.float32)
    py = (p // W).to(tl.float32)
    ch = cb * BLOCK_C + tl.arange(0, BLOCK_C)
    m2 = (ch[:, None] < C) & pm[None, :]                       # [BC, BP]
    ref = tl.load(ref_ptr + b * C * HW + ch[:, None] * HW + p[None, :], mask=m2, other=0.0).to(tl.float32)
    dep = tl.load(depth_ptr + (b * D + d) * HW + p, mask=pm, other=1.0)
    s1 = ref
    s2 = ref * ref
    coff = ch[:, None] * HWs
    for v in range(V):
        i00, w00, k00, w01, k01, w10, k10, w11, k11 = _bilinear_setup(
            proj_ptr, (b * V + v) * 12, px, py, dep, Hs, Ws)
        s = _sample_tile(src_ptr + (b * V + v) * C * HWs + coff, i00, w00, k00, w01, k01, w10, k10,
                         w11, k11, m2, Ws)
        s1 += s
        s2 += s * s
    mean = s1 * inv_n
    res = s2 * inv_n - mean * mean
    optr = out_ptr + ((b * C + ch[:, None]) * D + d) * HW + p[None, :]
    tl.store(optr, res.to(out_ptr.dtype.element_ty), mask=m2)


@triton.jit
def var_bwd_kernel(gout_ptr, ref_ptr, src_ptr, proj_ptr, depth_ptr, gref_ptr, gsrc_ptr,
                   C, H, W, Hs, Ws, NCB, inv_n,
                   D: tl.constexpr, V: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr):
    """∂/∂f_v = 2 (f_v − mean) / N · g: gathered for ref, scattered (atomics) for sources."""
    pid_p = tl.program_id(0)
    pid_bc = tl.program_id(1)
    b = (pid_bc // NCB).to(tl.int64)
    cb = pid_bc % NCB
    HW = H * W
    HWs = Hs * Ws
    p = pid_p * BLOCK_P + tl.arange(0, BLOCK_P)
    pm = p < HW
    px = (p % W).to(tl.float32)
    py = (p // W).to(tl.float32)
    ch = cb * BLOCK_C + tl.arange(0, BLOCK_C)
    m2 = (ch[:, None] < C) & pm[None, :]
    ref = tl.load(ref_ptr + b * C * HW + ch[:, None] * HW + p[None, :], mask=m2, other=0.0).to(tl.float32)
    gref = tl.zeros([BLOCK_C, BLOCK_P], dtype=tl.float32)
    coff = ch[:, None] * HWs
    for d in range(D):
        dep = tl.load(depth_ptr + (b * D + d) * HW + p, mask=pm, other=1.0)
        go = tl.load(gout_ptr + ((b * C + ch[:, None]) * D + d) * HW + p[None, :], mask=m2, other=0.0)
        kk = go.to(tl.float32) * (2.0 * inv_n)
        s1 = ref
        for v in range(V):
            i00, w00, k00, w01, k01, w10, k10, w11, k11 = _bilinear_setup(
                proj_ptr, (b * V + v) * 12, px, py, dep, Hs, Ws)
            s1 += _sample_tile(src_ptr + (b * V + v) * C * HWs + coff, i00, w00, k00, w01, k01, w10,
                               k10, w11, k11, m2, Ws)
        mean = s1 * inv_n
        gref += kk * (ref - mean)
        for v in range(V):
            i00, w00, k00, w01, k01, w10, k10, w11, k11 = _bilinear_setup(
                proj_ptr, (b * V + v) * 12, px, py, dep, Hs, Ws)
            s = _sample_tile(src_ptr + (b * V + v) * C * HWs + coff, i00, w00, k00, w01, k01, w10, k10,
                             w11, k11, m2, Ws)
            t = kk * (s - mean)
            gb = gsrc_ptr + (b * V + v) * C * HWs + coff
            a = i00[None, :]
            tl.atomic_add(gb + a, t * w00[None, :], mask=m2 & k00[None, :], sem="relaxed")
            tl.atomic_add(gb + a + 1, t * w01[None, :], mask=m2 & k01[None, :], sem="relaxed")
            tl.atomic_add(gb + a + Ws, t * w10[None, :], mask=m2 & k10[None, :], sem="relaxed")
            tl.atomic_add(gb + a + Ws + 1, t * w11[None, :], mask=m2 & k11[None, :], sem="relaxed")
    tl.store(gref_ptr + b * C * HW + ch[:, None] * HW + p[None, :],
             gref.to(gref_ptr.dtype.element_ty), mask=m2)


# --------------------------------------------------------------------------------------------
# UniMVSNet's adaptive cost: Σ_v (1 + w(e_v)) · e_v / V with e_v = (ref − warped source v)²
# --------------------------------------------------------------------------------------------
@triton.jit
def view_adaptive_fwd_kernel(ref_ptr, src_ptr, proj_ptr, depth_ptr, par_ptr, out_ptr,
                             C, H, W, Hs, Ws, inv_v,
                             D: tl.constexpr, V: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr):
    """out[b, :, d, p] = mean_v (1 + w_v) e_v, e_v = (ref − f_v)² per channel, w_v = relu(a2 · relu(a1 · e_v
    + b1) + b2); ``par`` = (a1[0..C−1], b1, a2, b2) float32. One program holds every channel of its pixels."""
    pid_p = tl.program_id(0)
    d = tl.program_id(1)
    b = tl.program_id(2).to(tl.int64)
    HW = H * W
    HWs = Hs * Ws
    p = pid_p * BLOCK_P + tl.arange(0, BLOCK_P)
    pm = p < HW
    px = (p % W).to(tl.float32)
    py = (p // W).to(tl.float32)
    ch = tl.arange(0, BLOCK_C)
    cm = ch < C
    m2 = cm[:, None] & pm[None, :]                              # [BC, BP]
    ref = tl.load(ref_ptr + b * C * HW + ch[:, None] * HW + p[None, :], mask=m2, other=0.0).to(tl.float32)
    dep = tl.load(depth_ptr + (b * D + d) * HW + p, mask=pm, other=1.0)
    a1 = tl.load(par_ptr + ch, mask=cm, other=0.0)
    b1 = tl.load(par_ptr + C)
    a2 = tl.load(par_ptr + C + 1)
    b2 = tl.load(par_ptr + C + 2)
    acc = tl.zeros([BLOCK_C, BLOCK_P], dtype=tl.float32)
    coff = ch[:, None] * HWs
    for v in range(V):
        i00, w00, k00, w01, k01, w10, k10, w11, k11 = _bilinear_setup(
            proj_ptr, (b * V + v) * 12, px, py, dep, Hs, Ws)
        s = _sample_tile(src_ptr + (b * V + v) * C * HWs + coff, i00, w00, k00, w01, k01, w10, k10,
                         w11, k11, m2, Ws)
        e = ref - s
        e = e * e                                                 # 0 in the masked channels
        hidden = tl.maximum(tl.sum(a1[:, None] * e, axis=0) + b1, 0.0)
        wgt = tl.maximum(a2 * hidden + b2, 0.0)
        acc += (1.0 + wgt)[None, :] * e
    optr = out_ptr + ((b * C + ch[:, None]) * D + d) * HW + p[None, :]
    tl.store(optr, (acc * inv_v).to(out_ptr.dtype.element_ty), mask=m2)


# --------------------------------------------------------------------------------------------
# launchers (plain tensors in, tensors out; the torch.library glue is in costformer.ops)
# --------------------------------------------------------------------------------------------
def _p2(n: int) -> int:
    return triton.next_power_of_2(max(int(n), 1))


def _block_p(elems_per_pixel: int, target: int) -> int:
    return max(16, min(256, _p2(target // max(elems_per_pixel, 1))))


def corr_forward(ref, srcs, proj, depth, weights, groups: int, block_p: int | None = None,
                 num_warps: int = 4):
    """ref [B,C,H,W], srcs [B,V,C,Hs,Ws], proj [B,V,12] f32, depth [B,D,H,W] f32,
    weights [B,V,H,W] f32 or None -> [B,G,D,H,W] in ref's dtype."""
    b, c, h, w = ref.shape
    v, hs, ws = srcs.shape[1], srcs.shape[3], srcs.shape[4]
    d = depth.shape[1]
    cpg = c // groups
    out = torch.empty((b, groups, d, h, w), device=ref.device, dtype=ref.dtype)
    bg, bk = _p2(groups), _p2(cpg)
    bp = block_p or _block_p(bg * bk, 2048)
    grid = (triton.cdiv(h * w, bp), d, b)
    launch(corr_fwd_kernel, grid, ref, srcs, proj, depth, weights if weights is not None else depth, out,
                          c, h, w, hs, ws, cpg, 1.0 / cpg,
                          D=d, V=v, G=groups, BLOCK_P=bp, BLOCK_G=bg, BLOCK_K=bk, WEIGHTED=weights is not None,
                          num_warps=num_warps)
    return out


def corr_backward(gout, ref, srcs, proj, depth, weights, groups: int,
                  block_p: int | None = None, num_warps: int = 4):
    """-> (grad_ref [B,C,H,W] ref dtype, grad_srcs [B,V,C,Hs,Ws] f32, the view-weight partials
    [B,V,H,W] f32 summed over groups, or None): ∂L/∂w is ``view_weight_grad(partials, weights)``
    of ``costformer.ops.correlation``."""
    b, c, h, w = ref.shape
    v, hs, ws = srcs.shape[1], srcs.shape[3], srcs.shape[4]
    d = depth.shape[1]
    cpg = c // groups
    gref = torch.empty_like(ref)
    gsrc = torch.zeros(srcs.shape, device=ref.device, dtype=torch.float32)
    weighted = weights is not None
    gw = torch.empty((groups, b, v, h, w), device=ref.device, dtype=torch.float32) if weighted else gsrc
    bk = _p2(cpg)
    bp = block_p or _block_p(bk, 1024)
    grid = (triton.cdiv(h * w, bp), groups, b)
    launch(corr_bwd_kernel, grid, gout, ref, srcs, proj, depth, weights if weighted else depth,
                          gref, gsrc, gw,
                          b, c, h, w, hs, ws, cpg, 1.0 / cpg,
                          D=d, V=v, G=groups, BLOCK_P=bp, BLOCK_K=bk, WEIGHTED=weighted, num_warps=num_warps)
    return gref, gsrc, (gw.sum(0) if weighted else None)


def _var_blocks(c: int, target: int, block_p: int | None):
    bc = min(_p2(c), 64)
    return bc, triton.cdiv(c, bc), block_p or _block_p(bc, target)


def var_forward(ref, srcs, proj, depth, block_p: int | None = None, num_warps: int = 4):
    """ref [B,C,H,W], srcs [B,V,C,Hs,Ws], proj [B,V,12], depth [B,D,H,W] -> [B,C,D,H,W]."""
    b, c, h, w = ref.shape
    v, hs, ws = srcs.shape[1], srcs.shape[3], srcs.shape[4]
    d = depth.shape[1]
    out = torch.empty((b, c, d, h, w), device=ref.device, dtype=ref.dtype)
    bc, ncb, bp = _var_blocks(c, 2048, block_p)
    grid = (triton.cdiv(h * w, bp), d, b * ncb)
    launch(var_fwd_kernel, grid, ref, srcs, proj, depth, out, c, h, w, hs, ws, ncb, 1.0 / (v + 1),
                         D=d, V=v, BLOCK_P=bp, BLOCK_C=bc, num_warps=num_warps)
    return out


def var_backward(gout, ref, srcs, proj, depth, block_p: int | None = None, num_warps: int = 4):
    """-> (grad_ref [B,C,H,W] ref dtype, grad_srcs [B,V,C,Hs,Ws] float32)."""
    b, c, h, w = ref.shape
    v, hs, ws = srcs.shape[1], srcs.shape[3], srcs.shape[4]
    d = depth.shape[1]
    gref = torch.empty_like(ref)
    gsrc = torch.zeros(srcs.shape, device=ref.device, dtype=torch.float32)
    bc, ncb, bp = _var_blocks(c, 1024, block_p)
    grid = (triton.cdiv(h * w, bp), b * ncb)
    launch(var_bwd_kernel, grid, gout, ref, srcs, proj, depth, gref, gsrc, c, h, w, hs, ws, ncb,
                         1.0 / (v + 1), D=d, V=v, BLOCK_P=bp, BLOCK_C=bc, num_warps=num_warps)
    return gref, gsrc


def view_adaptive_forward(ref, srcs, proj, depth, params, out_dtype, block_p: int | None = None, num_warps: int = 4):
    """ref [B,C,H,W], srcs [B,V,C,Hs,Ws], proj [B,V,12] f32, depth [B,D,H,W] f32, params [C+3] f32
    -> [B,C,D,H,W] of ``out_dtype``."""
    b, c, h, w = ref.shape
    v, hs, ws = srcs.shape[1], srcs.shape[3], srcs.shape[4]
    d = depth.shape[1]
    out = torch.empty((b, c, d, h, w), device=ref.device, dtype=out_dtype)
    if out.numel() == 0:
        return out
    bc = _p2(c)
    # 1024 values a program: 119-128 registers at 4 warps (sm_90a, compile_check.py --cascades), as many as
    # the variance forward takes at its 2048 (2048 here took 168-213); not timed on a GPU yet
    bp = block_p or _block_p(bc, 1024)
    grid = (triton.cdiv(h * w, bp), d, b)
    launch(view_adaptive_fwd_kernel, grid, ref, srcs, proj, depth, params, out, c, h, w, hs, ws, 1.0 / v,
           D=d, V=v, BLOCK_P=bp, BLOCK_C=bc, num_warps=num_warps)
    return out
