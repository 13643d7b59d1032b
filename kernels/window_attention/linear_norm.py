"""RDACT's and RRT's embeddings and heads: ``LN(x Wᵀ + b)`` and ``[res +] LN(x) Wᵀ + b`` over token rows,
and the patch forms that read and write the ``[B, G, D, H, W]`` cost volume in place."""
from __future__ import annotations

import torch
import triton
import triton.language as tl

from .common import BWD_MAX_TILE, FP32_PRECISION, TL_DTYPES, _dot_pad, _mm, bwd_fits, bwd_grid, bwd_pads
from .blocks import _layer_norm_backward_rows, _layer_norm_rows, _layer_norm_stats, _vec, _vec_as, _weight_t
from ..launch import launch


# the pixel and channel strides are specialised (a stride of 1 becomes a constant), so that with the
# per-batch grid the compiler sees which axis of a tile is contiguous and reads / writes along it
@triton.jit(do_not_specialize=["M", "P", "sxb", "sob", "eps"])
def _linear_norm_kernel(x_ptr, o_ptr, res_ptr, w_ptr, b_ptr, lnw_ptr, lnb_ptr, M, P, sxb, sxp, sxk, sob, sop, son, eps,
                        K: tl.constexpr, KP: tl.constexpr, N: tl.constexpr, NP: tl.constexpr, BM: tl.constexpr,
                        NORM_IN: tl.constexpr, HAS_RES: tl.constexpr, PREC: tl.constexpr, WDT: tl.constexpr,
                        PER_BATCH: tl.constexpr = False, LN: tl.constexpr = True):
    """A plug-in's embedding or re-embedding on BM token rows: ``LN(x Wᵀ + b)`` (NORM_IN False) or
    ``[res +] LN(x) Wᵀ + b`` (NORM_IN True). Row ``m`` is (``m // P``, ``m % P``) with strides
    (``sxb``, ``sxp``) and channel stride ``sxk`` (so a ``[B, D, H, W]`` cost read as ``[B·H·W, D]``
    needs no copy); the output (and residual) use (``sob``, ``sop``, ``son``). Flat grid: program
    ``i`` takes rows ``i·BM …``; PER_BATCH: program ``(i, b)`` takes pixels ``i·BM …`` of batch
    entry ``b`` (affine in the program's pixels, so a pixel stride of 1 is seen as contiguous).
    Products in WDT: the weight and bias (any float dtype) are rounded to it as they are loaded. LN
    False: no LayerNorm, ``[res +] x Wᵀ + b`` (the attention's output projection)."""
    if PER_BATCH:
        rb = tl.program_id(1).to(tl.int64)
        pix = tl.program_id(0) * BM + tl.arange(0, BM)
        valid = pix < P
        rp = pix.to(tl.int64)
    else:
        rows = tl.program_id(0) * BM + tl.arange(0, BM)
        valid = rows < M
        rb = (rows // P).to(tl.int64)
        rp = (rows % P).to(tl.int64)
    kk = tl.arange(0, KP)
    x = tl.load(x_ptr + (rb * sxb + rp * sxp)[:, None] + kk[None, :].to(tl.int64) * sxk,
                mask=valid[:, None] & (kk < K)[None, :], other=0.0).to(tl.float32)
    if NORM_IN and LN:
        x = _layer_norm_rows(x, lnw_ptr, lnb_ptr, eps, K, KP)
    y = _mm(x.to(WDT), _weight_t(w_ptr, 0, N, NP, K, KP).to(WDT), PREC) + _vec_as(b_ptr, 0, N, NP, WDT)[None, :]
    if not NORM_IN and LN:
        y = _layer_norm_rows(y, lnw_ptr, lnb_ptr, eps, N, NP)
    nn_ = tl.arange(0, NP)
    ooff = (rb * sob + rp * sop)[:, None] + nn_[None, :].to(tl.int64) * son
    omask = valid[:, None] & (nn_ < N)[None, :]
    if HAS_RES:
        y += tl.load(res_ptr + ooff, mask=omask, other=0.0).to(tl.float32)
    tl.store(o_ptr + ooff, y.to(o_ptr.dtype.element_ty), mask=omask)


@triton.jit
def _patch_offsets(rows, D, HQ, WQ, cb, cg, cd, ch, cw, G: tl.constexpr, PH: tl.constexpr, PW: tl.constexpr,
                   I64: tl.constexpr):
    """``[rows, G, PH, PW]`` element offsets into a ``[B, G, D, H, W]`` volume (strides ``cb … cw``)
    of token ``rows`` = (b, d, h', w') (``[B, D, H/PH, W/PW]`` order) and patch value (g, a, c): the
    value at (b, g, d, h'·PH + a, w'·PW + c). The last axis is the volume's W, so with ``cw`` = 1
    (specialised) a token's PW values are one vector load. 32-bit unless I64 (an offset may pass
    2**31 - 1): the 64-bit divisions took the embedding to 255 registers and 1.8 KB of spills
    (compile_check.py, sm_90a), 167 and none in 32 bits."""
    r = rows.to(tl.int64) if I64 else rows
    wq = r % WQ
    t = r // WQ
    hq = t % HQ
    t = t // HQ
    dd = t % D
    bb = t // D
    row = bb * cb + dd * cd + hq * (PH * ch) + wq * (PW * cw)
    g = tl.arange(0, G)
    a = tl.arange(0, PH)
    c = tl.arange(0, PW)
    col = (g * cg)[:, None, None] + (a * ch)[None, :, None] + (c * cw)[None, None, :]
    return row[:, None, None, None] + col[None, :, :, :]


@triton.jit(do_not_specialize=["M", "D", "HQ", "WQ", "cb", "cg", "cd", "eps"])
def _patch_linear_norm_kernel(x_ptr, o_ptr, res_ptr, w_ptr, b_ptr, lnw_ptr, lnb_ptr, M, D, HQ, WQ, cb, cg, cd, ch, cw,
                              eps, G: tl.constexpr, PH: tl.constexpr, PW: tl.constexpr, K: tl.constexpr,
                              KP: tl.constexpr, N: tl.constexpr, NP: tl.constexpr, BM: tl.constexpr,
                              NORM_IN: tl.constexpr, PREC: tl.constexpr, I64: tl.constexpr = True):
    """RDACT's patch embedding and REC on the cost volume in place (eqs. 5 and 6): NORM_IN False,
    ``LN(x Wᵀ + b)`` with ``x`` the ``[B, G, D, H, W]`` cost read patch by patch (K = G·PH·PW) and
    the tokens written ``[M, N]``; NORM_IN True, ``cost + LN(x) Wᵀ + b`` with ``x`` the ``[M, K]``
    tokens and the sum written patch by patch into the output volume (N = G·PH·PW; the cost ``res``
    and the output share the strides ``cb … cw``). G, PH, PW are powers of two: a patch is a
    ``[G, PH, PW]`` tile (reshaped to G·PH·PW columns for the product). No patch-major copy of the
    volume, no separate add."""
    rows = tl.program_id(0) * BM + tl.arange(0, BM)
    valid = rows < M
    vmask = valid[:, None, None, None]
    trow = rows.to(tl.int64) if I64 else rows
    if NORM_IN:
        kk = tl.arange(0, KP)
        x = tl.load(x_ptr + trow[:, None] * K + kk[None, :], mask=valid[:, None] & (kk < K)[None, :],
                    other=0.0).to(tl.float32)
        x = _layer_norm_rows(x, lnw_ptr, lnb_ptr, eps, K, KP)
    else:
        x4 = tl.load(x_ptr + _patch_offsets(rows, D, HQ, WQ, cb, cg, cd, ch, cw, G, PH, PW, I64), mask=vmask, other=0.0)
        x = tl.reshape(x4.to(tl.float32), [BM, K])
    y = _mm(x.to(w_ptr.dtype.element_ty), _weight_t(w_ptr, 0, N, NP, K, KP), PREC) + _vec(b_ptr, 0, N, NP)[None, :]
    if NORM_IN:
        ooff = _patch_offsets(rows, D, HQ, WQ, cb, cg, cd, ch, cw, G, PH, PW, I64)
        y4 = tl.reshape(y, [BM, G, PH, PW]) + tl.load(res_ptr + ooff, mask=vmask, other=0.0).to(tl.float32)
        tl.store(o_ptr + ooff, y4.to(o_ptr.dtype.element_ty), mask=vmask)
    else:
        y = _layer_norm_rows(y, lnw_ptr, lnb_ptr, eps, N, NP)
        nn_ = tl.arange(0, NP)
        tl.store(o_ptr + trow[:, None] * N + nn_[None, :], y.to(o_ptr.dtype.element_ty),
                 mask=valid[:, None] & (nn_ < N)[None, :])


def patch_linear_norm_forward(x, out, cost, patch, weight, bias, ln_weight, ln_bias, eps, norm_input):
    """Launch :func:`_patch_linear_norm_kernel`. Embedding (``norm_input`` False): ``x`` is the
    ``[B, G, D, H, W]`` cost, ``out`` contiguous ``[B·D·H'·W', E]``. Head: ``x`` contiguous
    ``[B·D·H'·W', E]``, ``out`` and ``cost`` ``[B, G, D, H, W]`` with equal strides. H and W are
    multiples of the patch ``(PH, PW)``."""
    run = patch_linear_norm_runner(x, out, cost, patch, tuple(weight.shape), weight.dtype, eps, norm_input, x.device)
    run(x, out, cost, weight, bias, ln_weight, ln_bias)
    return out


def patch_linear_norm_runner(x, out, cost, patch, weight_shape, weight_dtype, eps, norm_input, device):
    """:func:`patch_linear_norm_forward` for every call on ``device`` whose ``x``, ``out`` and ``cost``
    have these shapes and strides (meta tensors will do) and whose weight has this shape and dtype:
    ``run(x, out, cost, weight, bias, ln_weight, ln_bias)``, the checks, grid and constants done once."""
    n, k = weight_shape
    b, g, d, h, w = cost.shape
    ph, pw = patch
    if h % ph or w % pw:
        raise ValueError(f"the cost's H x W {h} x {w} must be multiples of the patch {ph} x {pw}")
    hq, wq = h // ph, w // pw
    m = b * d * hq * wq
    if (g * ph * pw) != (n if norm_input else k):
        raise ValueError(f"weight {tuple(weight_shape)} does not match G·PH·PW = {g * ph * pw}")
    if m == 0:
        return lambda *tensors: None
    strides = cost.stride() if not norm_input else out.stride()
    if norm_input and any(so != sc for so, sc, size in zip(out.stride(), cost.stride(), cost.shape) if size > 1):
        raise ValueError("the head's output and the cost must share their strides")
    kp, np_ = _dot_pad(k, weight_dtype), _dot_pad(n, weight_dtype)
    if any(v & (v - 1) for v in (g, ph, pw)) or (k if not norm_input else n) != (kp if not norm_input else np_):
        raise ValueError(f"G, PH and PW must be powers of two with G·PH·PW a dot size, got {g}, {ph}, {pw}")
    bm = _linear_norm_rows(kp, np_, patch_head=bool(norm_input))
    warps = 4
    if device.type != "cuda":  # the interpreter runs a program at a time: fewer, bigger ones
        bm = 256
    prec = FP32_PRECISION if weight_dtype == torch.float32 else "tf32"
    grid, scalars = (-(-m // bm),), (m, d, hq, wq, *strides, float(eps))
    consts = dict(G=g, PH=ph, PW=pw, K=k, KP=kp, N=n, NP=np_, BM=bm, NORM_IN=bool(norm_input), PREC=prec,
                  I64=max(sum((s - 1) * st for s, st in zip(t.shape, t.stride())) + 1 for t in (x, out, cost))
                  >= 2 ** 31 - 1, num_warps=warps)

    def run(x, out, cost, weight, bias, ln_weight, ln_bias):
        launch(_patch_linear_norm_kernel, grid, x, out, cost, weight, bias, ln_weight, ln_bias, *scalars, **consts)
    return run


def linear_norm_forward(x, rows_per_batch, x_strides, out, out_strides, weight, bias, ln_weight, ln_bias, eps,
                        norm_input, residual=None, product_dtype=None):
    """Launch :func:`_linear_norm_kernel` over ``M = out rows``; ``x_strides`` / ``out_strides`` are
    ``(batch, pixel, channel)`` element strides, ``rows_per_batch`` the pixels per batch entry;
    products in ``product_dtype`` (default the weight's dtype); ``ln_weight`` None: no LayerNorm."""
    run = linear_norm_runner(x, rows_per_batch, x_strides, out_strides, tuple(weight.shape),
                             product_dtype or weight.dtype, eps, norm_input, residual is not None,
                             layer_norm=ln_weight is not None)
    run(x, out, weight, bias, ln_weight, ln_bias, residual)
    return out


def linear_norm_runner(x, rows_per_batch, x_strides, out_strides, weight_shape, product_dtype, eps, norm_input,
                       has_residual, layer_norm=True):
    """:func:`linear_norm_forward` for every call whose ``x`` has this shape and device, with these
    strides, a weight of this shape (any float dtype), products in ``product_dtype``, a residual or
    not and a LayerNorm or not: ``run(x, out, weight, bias, ln_weight, ln_bias, residual)`` (the
    LayerNorm's parameters None without one), the grid and constants computed once."""
    n, k = weight_shape
    m = x.numel() // k if k else 0
    if m == 0:
        return lambda *tensors: None
    kp, np_ = _dot_pad(k, product_dtype), _dot_pad(n, product_dtype)
    bm = _linear_norm_rows(kp, np_)
    warps = 4
    if x.device.type != "cuda":  # the interpreter runs a program at a time: fewer, bigger ones
        bm = 256
    prec = FP32_PRECISION if product_dtype == torch.float32 else "tf32"
    batches = m // rows_per_batch
    per_batch = batches <= LN_GRID_BATCHES  # programs over each batch entry's pixels (measured); else over all rows
    grid = (-(-rows_per_batch // bm), batches) if per_batch else (-(-m // bm),)
    scalars = (m, rows_per_batch, *x_strides, *out_strides, float(eps))
    consts = dict(K=k, KP=kp, N=n, NP=np_, BM=bm, NORM_IN=bool(norm_input), HAS_RES=bool(has_residual), PREC=prec,
                  WDT=TL_DTYPES[product_dtype], PER_BATCH=per_batch, num_warps=warps)
    if not layer_norm:
        consts["LN"] = False  # (the default True stays out of the launch key)

    def run(x, out, weight, bias, ln_weight, ln_bias, residual):
        if ln_weight is None:  # not read: the pointers of the weight in their place
            ln_weight = ln_bias = weight
        launch(_linear_norm_kernel, grid, x, out, residual if has_residual else out, weight, bias, ln_weight, ln_bias,
               *scalars, **consts)
    return run


# The embeddings' and heads' launches, from bench_linear_norm.py on an H200 (fp32, the 16
# distinct calls of CostFormer-PatchmatchNet at 1152x864; benchmarks/results/linear_norm_NVIDIA_H200.json):
# 64 rows a program were 1.3-1.45x faster than 32 for the patch embedding and 1.0-1.65x for the token
# embeddings and heads, the per-batch grid as fast or faster than the flat one at 6 of the 8 token
# calls; the patch head lost with 64 rows (0.026 against 0.022 ms). Per forward 0.406 -> 0.351 ms.
LN_ROWS = 64


LN_PATCH_HEAD_ROWS = 32


LN_GRID_BATCHES = 65535  # the grid's second axis: more batch entries take the flat grid over all rows


def _linear_norm_rows(kp: int, np_: int, patch_head: bool = False) -> int:
    """Rows per program of the embedding kernels: the measured 64 (32 for the patch head), halved
    while a program's ``BM·K·N`` passes 32·64·64, the old rule's largest (none of the model's does:
    its largest product is 128 x 8)."""
    bm = LN_PATCH_HEAD_ROWS if patch_head else LN_ROWS
    while bm > 16 and bm * kp * np_ > 32 * 64 * 64:
        bm //= 2
    return bm


# ---------------------------------------------------------------------------------------------- backward
@triton.jit
def _norm_linear_bwd_kernel(x_ptr, dy_ptr, dx_ptr, part_ptr, lnw_ptr, lnb_ptr, w_ptr, M, eps, n_blocks,
                            K: tl.constexpr, KP: tl.constexpr, N: tl.constexpr, NP: tl.constexpr,
                            BM: tl.constexpr, PREC: tl.constexpr, WDT: tl.constexpr, LN: tl.constexpr = True):
    """Backward of ``y = LN(x) Wᵀ + b`` (``NORM_IN`` of :func:`_linear_norm_kernel`, no residual),
    persistent over blocks of BM rows of the contiguous ``[M, K]`` x and ``[M, N]`` dy. Per block:
    LN again, ``dxn = dy·W``, LN's backward into dx. ``dW = dyᵀ·xn``, ``db``, and the LN's gradients
    add up in registers over the program's blocks and go to its row of ``part``
    ``[programs, N·K + N + 2·K]`` fp32, unpadded (dW row-major, then db, d ln_weight, d ln_bias),
    so that the sum over the programs is the gradients themselves. Products in WDT (the weight, of any
    float dtype, rounded to it). LN False: ``y = x Wᵀ + b``, no LayerNorm (its gradients stay 0)."""
    pid = tl.program_id(0)
    k = tl.arange(0, KP)
    nn_ = tl.arange(0, NP)
    km = k < K
    nm = nn_ < N
    wdt: tl.constexpr = WDT
    if LN:
        lnw = tl.load(lnw_ptr + k, mask=km, other=0.0).to(tl.float32)
        lnb = tl.load(lnb_ptr + k, mask=km, other=0.0).to(tl.float32)
    w = tl.load(w_ptr + nn_[:, None] * K + k[None, :], mask=nm[:, None] & km[None, :], other=0.0).to(wdt)  # [NP, KP]
    acc_w = tl.zeros([NP, KP], dtype=tl.float32)
    acc_b = tl.zeros([NP], dtype=tl.float32)
    acc_lnw = tl.zeros([KP], dtype=tl.float32)
    acc_lnb = tl.zeros([KP], dtype=tl.float32)
    for blk in range(pid, n_blocks, tl.num_programs(0)):
        rows = blk * BM + tl.arange(0, BM)
        valid = rows < M
        r64 = rows.to(tl.int64)
        xm = valid[:, None] & km[None, :]
        x = tl.load(x_ptr + r64[:, None] * K + k[None, :], mask=xm, other=0.0).to(tl.float32)
        if LN:
            xhat, rstd = _layer_norm_stats(x, eps, K, KP)
            xn = (xhat * lnw[None, :] + lnb[None, :]).to(wdt)
        else:
            xn = x.to(wdt)
        dy = tl.load(dy_ptr + r64[:, None] * N + nn_[None, :], mask=valid[:, None] & nm[None, :], other=0.0)
        dy = dy.to(tl.float32)
        dyw = dy.to(wdt)
        dxn = _mm(dyw, w, PREC)  # rows past M: dy = 0, so dxn = 0
        if LN:
            dx = _layer_norm_backward_rows(dxn, lnw, xhat, rstd, K)
            acc_lnw += tl.sum(dxn * xhat, 0)
            acc_lnb += tl.sum(dxn, 0)
        else:
            dx = dxn
        tl.store(dx_ptr + r64[:, None] * K + k[None, :], dx.to(dx_ptr.dtype.element_ty), mask=xm)
        acc_w += _mm(tl.trans(dyw), xn, PREC)
        acc_b += tl.sum(dy, 0)
    P: tl.constexpr = N * K + N + 2 * K
    base = part_ptr + pid.to(tl.int64) * P
    tl.store(base + nn_[:, None] * K + k[None, :], acc_w, mask=nm[:, None] & km[None, :])
    tl.store(base + N * K + nn_, acc_b, mask=nm)
    tl.store(base + N * K + N + k, acc_lnw, mask=km)
    tl.store(base + N * K + N + K + k, acc_lnb, mask=km)


def norm_linear_backward(dy, x, ln_weight, ln_bias, eps, weight, programs=0, product_dtype=None):
    """Gradients of ``y = LN(x) Wᵀ + b`` over rows (contiguous ``[M, K]`` x, ``[M, N]`` dy):
    ``(dx`` in x's dtype, ``sums`` fp32 ``[N·K + N + 2·K]`` = dW row-major, db, d ln_weight,
    d ln_bias``)``; ``programs``: the persistent grid (0: two per SM on a GPU, 3 interpreted);
    ``product_dtype``: as the forward's (default the weight's dtype); ``ln_weight`` None: no LayerNorm
    (``y = x Wᵀ + b``; the sums' LayerNorm part is 0).
    Deterministic: the programs' partials are summed by one ``torch.sum`` (no atomics)."""
    n, k = weight.shape
    if not bwd_fits(n, k):
        raise ValueError(f"the LN + linear backward holds N x K <= {BWD_MAX_TILE} padded, got {n} x {k}")
    kp, np_ = bwd_pads(k, n)
    m = x.numel() // k if k else 0
    dx = torch.empty(x.shape, dtype=x.dtype, device=x.device)
    width = n * k + n + 2 * k
    if m == 0:
        return dx, torch.zeros(width, dtype=torch.float32, device=x.device)
    bm, n_blocks, n_prog = bwd_grid(m, np_, x.device, programs)
    part = torch.empty((n_prog, width), dtype=torch.float32, device=x.device)
    product_dtype = product_dtype or weight.dtype
    prec = FP32_PRECISION if product_dtype == torch.float32 else "tf32"
    launch(_norm_linear_bwd_kernel, (n_prog,),
        x, dy, dx, part, weight if ln_weight is None else ln_weight, weight if ln_bias is None else ln_bias, weight, m,
        float(eps), n_blocks,
        K=k, KP=kp, N=n, NP=np_, BM=bm, PREC=prec, WDT=TL_DTYPES[product_dtype], num_warps=4 if kp * np_ <= 1024 else 8,
        **({} if ln_weight is not None else {"LN": False}),
    )
    return dx, part.sum(0)
