"""Fused sub-layers: the attention block ``[res +] proj(window_attention(qkv(LN(x))))`` (tile and
row-wise kernels; forward only) and the MLP block ``x + fc2(gelu(fc1(LN(x))))`` (forward, and a
backward for training), one pass over memory each (at E = 4..64 a token's channels sit in registers)."""
from __future__ import annotations

import torch
import triton
import triton.language as tl

from .common import BWD_MAX_TILE, FP32_PRECISION, TL_DTYPES, _GEOM, _bias_constexpr, _common_args, _dot_pad, _finish, _freeze, _mm, _online_step, _plan, _probs, _tokens, bwd_fits, bwd_grid, bwd_pads, dense_bias
from .rows import _rows_chunk_width, _rows_grid, _rows_head, _rows_lin, _rows_load, _rows_put, _rows_tokens, _rows_window_base
from ..launch import launch


@triton.jit
def _layer_norm_rows(x, lnw_ptr, lnb_ptr, eps, C: tl.constexpr, CP: tl.constexpr):
    """LayerNorm over the first C of CP columns of ``x`` (fp32); columns past C come out zero."""
    c = tl.arange(0, CP)
    cm = (c < C)[None, :]
    mean = tl.sum(x, 1) / C
    xc = tl.where(cm, x - mean[:, None], 0.0)
    rstd = 1.0 / tl.sqrt(tl.sum(xc * xc, 1) / C + eps)
    w = tl.load(lnw_ptr + c, mask=c < C, other=0.0).to(tl.float32)
    b = tl.load(lnb_ptr + c, mask=c < C, other=0.0).to(tl.float32)
    return xc * rstd[:, None] * w[None, :] + b[None, :]


@triton.jit
def _layer_norm_stats(x, eps, C: tl.constexpr, CP: tl.constexpr):
    """``(x̂, rstd)`` over the first C of CP columns of ``x`` (fp32): the backwards' LayerNorm again;
    x̂ is zero past C."""
    cm = (tl.arange(0, CP) < C)[None, :]
    mean = tl.sum(x, 1) / C
    xc = tl.where(cm, x - mean[:, None], 0.0)
    rstd = 1.0 / tl.sqrt(tl.sum(xc * xc, 1) / C + eps)
    return xc * rstd[:, None], rstd


@triton.jit
def _layer_norm_backward_rows(dxn, lnw, xhat, rstd, C: tl.constexpr):
    """dx of ``xn = x̂·w + b`` from ``dxn`` (rows of fp32; ``lnw`` zero past C)."""
    dxhat = dxn * lnw[None, :]
    mean_d = tl.sum(dxhat, 1) / C
    mean_dx = tl.sum(dxhat * xhat, 1) / C
    return (dxhat - mean_d[:, None] - xhat * mean_dx[:, None]) * rstd[:, None]


@triton.jit
def _load_rows(ptr, off, sc, valid, C: tl.constexpr, CP: tl.constexpr):
    c = tl.arange(0, CP)
    return tl.load(ptr + off[:, None] + c[None, :] * sc, mask=valid[:, None] & (c < C)[None, :], other=0.0).to(tl.float32)


@triton.jit
def _weight_t(w_ptr, row0, R: tl.constexpr, RP: tl.constexpr, K: tl.constexpr, KP: tl.constexpr):
    """``[KP, RP]`` = rows ``row0 … row0+R-1`` of a row-major ``[*, K]`` weight, transposed, zero-padded."""
    kk = tl.arange(0, KP)
    rr = tl.arange(0, RP)
    return tl.load(w_ptr + (row0 + rr)[None, :] * K + kk[:, None], mask=(kk < K)[:, None] & (rr < R)[None, :], other=0.0)


@triton.jit
def _weight_cols_t(w_ptr, col0, ROWS: tl.constexpr, ROWSP: tl.constexpr, K: tl.constexpr, KW: tl.constexpr,
                   KWP: tl.constexpr):
    """``[KWP, ROWSP]`` = columns ``col0 … col0+KW-1`` of a row-major ``[ROWS, K]`` weight, transposed."""
    kk = tl.arange(0, KWP)
    rr = tl.arange(0, ROWSP)
    return tl.load(w_ptr + rr[None, :] * K + (col0 + kk)[:, None], mask=(kk < KW)[:, None] & (rr < ROWS)[None, :],
                   other=0.0)


@triton.jit
def _vec(ptr, off0, R: tl.constexpr, RP: tl.constexpr):
    r = tl.arange(0, RP)
    return tl.load(ptr + off0 + r, mask=r < R, other=0.0).to(tl.float32)


@triton.jit
def _vec_as(ptr, off0, R: tl.constexpr, RP: tl.constexpr, WDT: tl.constexpr):
    """:func:`_vec` of a bias rounded to the products' dtype WDT first, as a cast weight would be."""
    r = tl.arange(0, RP)
    return tl.load(ptr + off0 + r, mask=r < R, other=0.0).to(WDT).to(tl.float32)


@triton.jit
def _head_proj(x, w_ptr, b_ptr, row0, HD: tl.constexpr, HDP: tl.constexpr, C: tl.constexpr, CP: tl.constexpr,
               PREC: tl.constexpr):
    """``[rows, HDP]`` = ``x`` ``[rows, CP]`` times rows ``row0 … row0+HD-1`` of the ``[3C, C]`` qkv
    weight, transposed, plus their bias (fp32): one head's q, k or v."""
    return _mm(x, _weight_t(w_ptr, row0, HD, HDP, C, CP), PREC) + _vec(b_ptr, row0, HD, HDP)[None, :]


@triton.jit
def _head_keys_t(x, w_ptr, b_ptr, row0, HD: tl.constexpr, HDP: tl.constexpr, C: tl.constexpr, CP: tl.constexpr,
                 PREC: tl.constexpr):
    """:func:`_head_proj` transposed, ``[HDP, rows]``: one head's keys as the score product takes
    them. 16-bit products project ``xᵀ`` (a loaded, normalised tile), so no dot result is
    transposed (see :func:`_probs`); fp32 transposes the projection, which that miscompile does
    not touch and which spills less (compile_check.py, RRT E = 64: 204 against 792 bytes)."""
    if x.dtype == tl.float32:
        return tl.trans(_head_proj(x, w_ptr, b_ptr, row0, HD, HDP, C, CP, PREC))
    else:
        rr = tl.arange(0, HDP)
        kk = tl.arange(0, CP)
        w = tl.load(w_ptr + (row0 + rr)[:, None] * C + kk[None, :], mask=(rr < HD)[:, None] & (kk < C)[None, :],
                    other=0.0)
        return _mm(w, tl.trans(x), PREC) + _vec(b_ptr, row0, HD, HDP)[:, None]


@triton.jit(do_not_specialize=_GEOM + ["sxb", "sxd", "sxh", "sxw", "srb", "srd", "srh", "srw", "eps"])
def _attn_block_kernel(
    x_ptr, res_ptr, o_ptr, lnw_ptr, lnb_ptr, wqkv_ptr, bqkv_ptr, wp_ptr, bp_ptr, bias_ptr,
    sxb, sxd, sxh, sxw, srb, srd, srh, srw,
    n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP, scale, eps,
    WIN: tl.constexpr, BIAS: tl.constexpr,
    NH: tl.constexpr, HD: tl.constexpr, HDP: tl.constexpr, C: tl.constexpr, CP: tl.constexpr,
    N_PAD: tl.constexpr, G: tl.constexpr, BM: tl.constexpr, BN: tl.constexpr, PREC: tl.constexpr,
    HAS_RES: tl.constexpr, QS: tl.constexpr, KVW: tl.constexpr,
):
    """One program = G windows: ``LN`` → ``qkv`` → window attention (all heads) → ``proj`` [→ + res],
    x / res with channel stride 1, out contiguous ``[B, D, H, W, C]``. Queries in chunks of BM,
    keys in chunks of BN with the online softmax (as ``_fwd_kernel``); each key chunk's rows are
    normalised and projected where they are used (tiny tensor-core products) rather than kept.
    With KVW the tile's rows are normalised once per program and kept (``[BLOCK, CP]``); each
    (query chunk, head) projects them to K, V for the whole tile and takes one full-row softmax
    (no key chunks). Grid ``(tiles, QS)``: each program takes (BLOCK / BM) / QS of the query chunks."""
    BLOCK: tl.constexpr = G * N_PAD
    MC: tl.constexpr = BLOCK // BM // QS
    tile = tl.program_id(0)
    cc = tl.arange(0, CP)
    geo = (n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP)
    if KVW:
        rw = tl.arange(0, BLOCK)
        wkey, wlin, wb, wd, wh, ww, wvalid = _tokens(rw, tile, geo, WIN, G, N_PAD)
        wkey = tl.where(wvalid, wkey, -1)
        xw = _layer_norm_rows(_load_rows(x_ptr, wb * sxb + wd * sxd + wh * sxh + ww * sxw, 1, wvalid, C, CP),
                              lnw_ptr, lnb_ptr, eps, C, CP).to(wqkv_ptr.dtype.element_ty)
    for mi in range(MC):
        mc = tl.program_id(1) * MC + mi
        rq = mc * BM + tl.arange(0, BM)
        qkey, qlin, qb, qd, qh, qw, qvalid = _tokens(rq, tile, geo, WIN, G, N_PAD)
        xq = _layer_norm_rows(_load_rows(x_ptr, qb * sxb + qd * sxd + qh * sxh + qw * sxw, 1, qvalid, C, CP),
                              lnw_ptr, lnb_ptr, eps, C, CP).to(wqkv_ptr.dtype.element_ty)
        out = tl.zeros([BM, CP], dtype=tl.float32)
        for h in range(NH):
            qt = _head_proj(xq, wqkv_ptr, bqkv_ptr, h * HD, HD, HDP, C, CP, PREC).to(xq.dtype)
            if KVW:
                kT = _head_keys_t(xw, wqkv_ptr, bqkv_ptr, C + h * HD, HD, HDP, C, CP, PREC)
                vt = _head_proj(xw, wqkv_ptr, bqkv_ptr, 2 * C + h * HD, HD, HDP, C, CP, PREC)
                p = _probs(qt, kT.to(xq.dtype), bias_ptr, h, qkey, qlin, qvalid, wkey, wlin, scale, N_PAD, BIAS, PREC)
                o = _mm(p.to(xq.dtype), vt.to(xq.dtype), PREC).to(xq.dtype)
            else:
                m = tl.full([BM], float("-inf"), dtype=tl.float32)
                l = tl.zeros([BM], dtype=tl.float32)
                acc = tl.zeros([BM, HDP], dtype=tl.float32)
                for kc in range(BLOCK // BN):
                    rk = kc * BN + tl.arange(0, BN)
                    kkey, klin, kb, kd, kh, kw, kvalid = _tokens(rk, tile, geo, WIN, G, N_PAD)
                    kkey = tl.where(kvalid, kkey, -1)
                    xk = _layer_norm_rows(_load_rows(x_ptr, kb * sxb + kd * sxd + kh * sxh + kw * sxw, 1, kvalid, C,
                                                     CP), lnw_ptr, lnb_ptr, eps, C, CP).to(wqkv_ptr.dtype.element_ty)
                    kT = _head_keys_t(xk, wqkv_ptr, bqkv_ptr, C + h * HD, HD, HDP, C, CP, PREC)
                    vt = _head_proj(xk, wqkv_ptr, bqkv_ptr, 2 * C + h * HD, HD, HDP, C, CP, PREC)
                    m, l, acc = _online_step(qt, kT.to(xq.dtype), vt.to(xq.dtype), bias_ptr, h, qkey, qlin,
                                             qvalid, kkey, klin, scale, m, l, acc, N_PAD, BIAS, PREC)
                o = _finish(acc, l).to(xq.dtype)
            out += _mm(o, _weight_cols_t(wp_ptr, h * HD, C, CP, C, HD, HDP), PREC)
        out += _vec(bp_ptr, 0, C, CP)[None, :]
        if HAS_RES:
            out += _load_rows(res_ptr, qb * srb + qd * srd + qh * srh + qw * srw, 1, qvalid, C, CP)
        ooff = (((qb * D + qd) * H + qh) * W + qw) * C
        tl.store(o_ptr + ooff[:, None] + cc[None, :], out.to(o_ptr.dtype.element_ty),
                 mask=qvalid[:, None] & (cc < C)[None, :])


@triton.jit(do_not_specialize=_GEOM + ["sxb", "sxd", "sxh", "sxw", "srb", "srd", "srh", "srw", "eps", "n_tiles"])
def _attn_block_rows_kernel(
    x_ptr, res_ptr, o_ptr, lnw_ptr, lnb_ptr, wqkv_ptr, bqkv_ptr, wp_ptr, bp_ptr, bias_ptr, scr_ptr, tag_ptr,
    sxb, sxd, sxh, sxw, srb, srd, srh, srw,
    n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP, scale, eps, n_tiles,
    WIN: tl.constexpr, BIAS: tl.constexpr,
    NH: tl.constexpr, HD: tl.constexpr, HDP: tl.constexpr, CW: tl.constexpr, C: tl.constexpr, CP: tl.constexpr,
    N_PAD: tl.constexpr, G: tl.constexpr, RS: tl.constexpr, BLOCK: tl.constexpr, PREC: tl.constexpr,
    HAS_RES: tl.constexpr,
):
    """The attention block of :func:`_attn_block_kernel` with the row-wise attention: per tile,
    ``LN`` and the q, k, v projections of all rows (tensor-core products of ``[BLOCK, C]`` by
    ``[C, C]``) go to the program's scratch slot ``scr[pid]`` ``[4, BLOCK, C]`` (q, k, v, o) in the
    weights' dtype, as the unfused layer rounds them; then each head walks its keys
    (:func:`_rows_attend`) and writes o; then ``proj`` [+ res] of o. Persistent, as
    :func:`_fwd_rows_kernel` (its tiles of G windows of RS rows in BLOCK rows); two barriers per
    tile (after the projections, after the attention)."""
    pid = tl.program_id(0)
    r = tl.arange(0, BLOCK)
    cc = tl.arange(0, CP)
    slot = scr_ptr + pid.to(tl.int64) * (4 * BLOCK * C)
    qs = slot
    ks = slot + BLOCK * C
    vs = slot + 2 * BLOCK * C
    os_ = slot + 3 * BLOCK * C
    tags = tag_ptr + pid.to(tl.int64) * BLOCK
    gbase = _rows_window_base(r, G, RS, BLOCK)
    everyone = r >= 0
    geo = (n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP)
    for tile in range(pid, n_tiles, tl.num_programs(0)):
        key, t, b, od, oh, ow, valid = _rows_tokens(r, tile, geo, WIN, G, RS, BLOCK)
        xn = _layer_norm_rows(_load_rows(x_ptr, b * sxb + od * sxd + oh * sxh + ow * sxw, 1, valid, C, CP),
                              lnw_ptr, lnb_ptr, eps, C, CP).to(wqkv_ptr.dtype.element_ty)
        for j in range(3 * NH):  # q, k, v one head at a time: [BLOCK, HD] accumulators, not [BLOCK, C]
            y = _head_proj(xn, wqkv_ptr, bqkv_ptr, j * HD, HD, HDP, C, CP, PREC)
            _rows_put(slot + (j // NH) * (BLOCK * C) + (j % NH) * HD, r * C, 1, everyone,
                      y.to(wqkv_ptr.dtype.element_ty), HD, HDP)  # rounded as the unfused layer rounds them
        tl.store(tags + r, tl.where(valid, key, -1))
        tl.debug_barrier()
        qlin = _rows_lin(t, WIN[0], BIAS)
        for h in range(NH):
            _rows_head(qs, r * C, 1, os_, r * C, 1, everyone, key, qlin, gbase, ks, vs, tags, bias_ptr, h,
                       scale * 1.4426950408889634, WIN, BIAS, C, HD, N_PAD, BLOCK, CW)
        tl.debug_barrier()
        o = _rows_load(os_, r * C, 1, everyone, C, CP).to(wqkv_ptr.dtype.element_ty)
        ooff = (((b * D + od) * H + oh) * W + ow) * C
        roff = b * srb + od * srd + oh * srh + ow * srw
        for j in range(NH):  # the projection's output columns in chunks of HD
            out = _head_proj(o, wp_ptr, bp_ptr, j * HD, HD, HDP, C, CP, PREC)
            if HAS_RES:
                out += _rows_load(res_ptr + j * HD, roff, 1, valid, HD, HDP).to(tl.float32)
            _rows_put(o_ptr + j * HD, ooff, 1, valid, out, HD, HDP)


@triton.jit(do_not_specialize=["M", "eps"])
def _mlp_block_kernel(x_ptr, o_ptr, lnw_ptr, lnb_ptr, w1_ptr, b1_ptr, w2_ptr, b2_ptr, M, eps,
                      C: tl.constexpr, CP: tl.constexpr, HID: tl.constexpr, HIDP: tl.constexpr, BM: tl.constexpr,
                      PREC: tl.constexpr, WDT: tl.constexpr):
    """``out = x + fc2(gelu(fc1(LN(x))))`` on BM rows of a contiguous ``[M, C]`` token matrix (exact GELU);
    the weights (any float dtype) rounded to WDT, the products' dtype, as they are loaded."""
    rows = tl.program_id(0) * BM + tl.arange(0, BM)
    valid = rows < M
    off = rows.to(tl.int64) * C
    x = _load_rows(x_ptr, off, 1, valid, C, CP)
    xn = _layer_norm_rows(x, lnw_ptr, lnb_ptr, eps, C, CP).to(WDT)
    hid = _mm(xn, _weight_t(w1_ptr, 0, HID, HIDP, C, CP).to(WDT), PREC)
    hid += _vec_as(b1_ptr, 0, HID, HIDP, WDT)[None, :]
    hid = 0.5 * hid * (1.0 + tl.erf(hid * 0.7071067811865476))
    y = _mm(hid.to(WDT), _weight_t(w2_ptr, 0, C, CP, HID, HIDP).to(WDT), PREC)
    y += _vec_as(b2_ptr, 0, C, CP, WDT)[None, :] + x
    cc = tl.arange(0, CP)
    tl.store(o_ptr + off[:, None] + cc[None, :], y.to(o_ptr.dtype.element_ty), mask=valid[:, None] & (cc < C)[None, :])


def attention_block_forward(x, residual, ln_weight, ln_bias, eps, qkv_weight, qkv_bias, proj_weight, proj_bias,
                            bias_table, num_heads, window, shift, table_window, scale, out_dtype, variant=()):
    """``[B, D, H, W, C]`` x (channel stride 1) → contiguous ``[B, D, H, W, C]`` of ``out_dtype``;
    the weights' dtype is the products' dtype; ``window``/``shift`` already shrunk."""
    run = attention_block_runner(x, residual, qkv_weight.dtype, bias_table, eps, num_heads, window, shift,
                                 table_window, scale, out_dtype, variant)
    return run(x, residual, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight, proj_bias, bias_table)


def attention_block_runner(x, residual, weight_dtype, bias_table, eps, num_heads, window, shift, table_window, scale,
                           out_dtype, variant=()):
    """:func:`attention_block_forward` for every call whose x and residual have these shapes, strides,
    dtypes and device, weights of ``weight_dtype`` and a bias table of ``bias_table``'s shape: ``run(x,
    residual, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight, proj_bias, bias_table) → out``. What
    depends on those alone (the plan, the grid, the launch's scalars and constexprs) is computed here,
    once; ``run`` allocates the output and the scratch, reads the bias table and launches."""
    b, d, h, w, c = x.shape
    shape, device = (b, d, h, w, c), x.device
    hd = c // num_heads
    pl = _plan((d, h, w), tuple(window), tuple(shift), tuple(table_window), num_heads, hd, weight_dtype,
               _freeze(variant, device))
    if x.numel() == 0:
        return lambda *tensors: torch.empty(shape, dtype=out_dtype, device=device)
    res = residual if residual is not None else x
    out = torch.empty(shape, dtype=out_dtype, device="meta")  # the output's strides, for the offsets' reach
    n_windows, args, geom = _common_args(pl, b, (d, h, w), window, shift, num_heads, scale, (x, res, out))
    bias_kind = _bias_constexpr(pl, bias_table.shape[1], window)
    dense = (tuple(int(v) for v in window), tuple(int(v) for v in table_window), pl["n_pad"]) if bias_kind[0] != 1 else None
    has_res = residual is not None
    cp = _dot_pad(c, weight_dtype, dict(variant).get("min_k", 0))
    strides = (*x.stride()[:4], *res.stride()[:4])
    if pl["block_impl"] == "rows":
        g, block, n_tiles, n_prog = _rows_grid(pl, n_windows, device, forward=True)
        kernel, grid = _attn_block_rows_kernel, (n_prog,)
        scalars = (*strides, *args, float(eps), n_tiles)
        consts = dict(**geom, BIAS=bias_kind, NH=num_heads, HD=hd, HDP=pl["hdp"], CW=_rows_chunk_width(hd), C=c, CP=cp,
                      N_PAD=pl["n_pad"], G=g, RS=pl["rows_rs"], BLOCK=block, PREC=pl["prec"], HAS_RES=has_res,
                      num_warps=pl["rows_fwd_warps"], num_stages=1, maxnreg=pl["rows_maxnreg"])
        scratch = ((n_prog, 4, block, c), (n_prog, block))
    else:
        if device.type == "cuda" and pl["block_warps"] >= 8 and pl["block_bm"] >= 64:
            # a fault of the block sweep (H100, Triton 3.6): the tile block at 8 warps and
            # 64-row query chunks stopped with an illegal address at RDACT stage 1 (fp32, shifted 2x7x7, E 4); each
            # knob alone ran clean
            raise ValueError(f"the attention block's tile kernel at {pl['block_warps']} warps with {pl['block_bm']}-row "
                             "query chunks faulted on the H100 (Triton 3.6); use fewer warps or smaller chunks")
        kernel, grid = _attn_block_kernel, (-(-n_windows // pl["g"]), pl["block_qsplit"])
        scalars = (*strides, *args, float(eps))
        consts = dict(**geom, BIAS=bias_kind, NH=num_heads, HD=hd, HDP=pl["hdp"], C=c, CP=cp, N_PAD=pl["n_pad"],
                      G=pl["g"], BM=pl["block_bm"], BN=pl["bn"], PREC=pl["prec"], HAS_RES=has_res,
                      QS=pl["block_qsplit"], KVW=pl["block_kv"] == "window", num_warps=pl["block_warps"],
                      num_stages=pl["fwd_stages"], maxnreg=pl["block_maxnreg"])
        scratch = ()

    def run(x, residual, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight, proj_bias, bias_table):
        out = torch.empty(shape, dtype=out_dtype, device=device)
        bias_arg = bias_table.contiguous() if dense is None else dense_bias(bias_table, *dense)
        bufs = (torch.empty(scratch[0], dtype=torch.float32, device=device),
                torch.empty(scratch[1], dtype=torch.int32, device=device)) if scratch else ()
        launch(kernel, grid, x, residual if has_res else x, out, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight,
               proj_bias, bias_arg, *bufs, *scalars, **consts)
        return out
    return run


def mlp_block_forward(x, ln_weight, ln_bias, eps, fc1_weight, fc1_bias, fc2_weight, fc2_bias, out_dtype,
                      product_dtype=None):
    """Contiguous ``[..., C]`` x → ``x + fc2(gelu(fc1(LN(x))))`` of ``out_dtype``; the products in
    ``product_dtype`` (default the weights' dtype), the weights rounded to it in the kernel."""
    run = mlp_block_runner(x, fc1_weight.shape[0], product_dtype or fc1_weight.dtype, eps, out_dtype)
    return run(x, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias)


def mlp_block_runner(x, hid, product_dtype, eps, out_dtype):
    """:func:`mlp_block_forward` for every call whose x has this shape, dtype and device (contiguous),
    a hidden size ``hid`` and products in ``product_dtype`` (weights of any float dtype): ``run(x,
    ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias) → out``, the launch's grid and
    constants computed once."""
    shape, device = x.shape, x.device
    c = shape[-1]
    m = x.numel() // c if c else 0
    if m == 0:
        return lambda *tensors: torch.empty(shape, dtype=out_dtype, device=device)
    hidp = _dot_pad(hid, product_dtype)
    # no spills (ptxas -v, sm_90a): 32 rows up to a hidden size of 64, 16 rows above, 8 warps at 256
    bm = 32 if hidp <= 64 else 16
    warps = 8 if hidp >= 256 else 4
    if device.type != "cuda":  # the interpreter runs a program at a time: fewer, bigger ones
        bm = 256
    prec = FP32_PRECISION if product_dtype == torch.float32 else "tf32"
    grid, scalars = (-(-m // bm),), (m, float(eps))
    consts = dict(C=c, CP=_dot_pad(c, product_dtype), HID=hid, HIDP=hidp, BM=bm, PREC=prec,
                  WDT=TL_DTYPES[product_dtype], num_warps=warps)

    def run(x, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias):
        out = torch.empty(shape, dtype=out_dtype, device=device)
        launch(_mlp_block_kernel, grid, x, out, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias,
               *scalars, **consts)
        return out
    return run


# ---------------------------------------------------------------------------------------------- MLP backward
@triton.jit
def _mlp_block_bwd_kernel(x_ptr, dy_ptr, dx_ptr, part_ptr, lnw_ptr, lnb_ptr, w1_ptr, b1_ptr, w2_ptr, M, eps,
                          n_blocks, C: tl.constexpr, CP: tl.constexpr, HID: tl.constexpr, HIDP: tl.constexpr,
                          BM: tl.constexpr, PREC: tl.constexpr, WDT: tl.constexpr):
    """Backward of :func:`_mlp_block_kernel`, persistent over blocks of BM rows of ``[M, C]``.

    Per block, from x and dy alone (nothing else was kept): LN, ``h = fc1(xn)`` and GELU again,
    ``dg = dy·W2``, ``dh = dg·gelu'(h)``, ``dxn = dh·W1``, then LN's backward plus the residual's
    ``dy`` into dx. The parameters' gradients (``dW1 = dhᵀ·xn``, ``dW2 = dyᵀ·g``, the biases', the
    LN's) add up in registers over the program's blocks and go to its row of ``part``
    ``[programs, 2·HID·C + HID + 3·C]`` fp32, unpadded (dW1, dW2 row-major, db1, db2, d ln_weight,
    d ln_bias), so that the sum over the programs is the gradients themselves (no atomics).
    Products in WDT (the weights, of any float dtype, rounded to it), accumulated in fp32."""
    pid = tl.program_id(0)
    c = tl.arange(0, CP)
    hh = tl.arange(0, HIDP)
    cm = c < C
    hm = hh < HID
    wdt: tl.constexpr = WDT
    lnw = tl.load(lnw_ptr + c, mask=cm, other=0.0).to(tl.float32)
    lnb = tl.load(lnb_ptr + c, mask=cm, other=0.0).to(tl.float32)
    b1 = _vec_as(b1_ptr, 0, HID, HIDP, WDT)
    w1t = _weight_t(w1_ptr, 0, HID, HIDP, C, CP).to(wdt)  # [CP, HIDP] = W1ᵀ
    w1 = tl.trans(w1t)  # [HIDP, CP]
    w2 = tl.load(w2_ptr + c[:, None] * HID + hh[None, :], mask=cm[:, None] & hm[None, :],
                 other=0.0).to(wdt)  # [CP, HIDP]
    acc_w1 = tl.zeros([HIDP, CP], dtype=tl.float32)
    acc_w2 = tl.zeros([CP, HIDP], dtype=tl.float32)
    acc_b1 = tl.zeros([HIDP], dtype=tl.float32)
    acc_b2 = tl.zeros([CP], dtype=tl.float32)
    acc_lnw = tl.zeros([CP], dtype=tl.float32)
    acc_lnb = tl.zeros([CP], dtype=tl.float32)
    for blk in range(pid, n_blocks, tl.num_programs(0)):
        rows = blk * BM + tl.arange(0, BM)
        valid = rows < M
        off = rows.to(tl.int64) * C
        m2 = valid[:, None] & cm[None, :]
        x = tl.load(x_ptr + off[:, None] + c[None, :], mask=m2, other=0.0).to(tl.float32)
        xhat, rstd = _layer_norm_stats(x, eps, C, CP)
        xn = (xhat * lnw[None, :] + lnb[None, :]).to(wdt)
        h = _mm(xn, w1t, PREC) + b1[None, :]
        cdf = 0.5 * (1.0 + tl.erf(h * 0.7071067811865476))
        g = (h * cdf).to(wdt)
        dgelu = cdf + h * 0.3989422804014327 * tl.exp(-0.5 * h * h)
        dy = tl.load(dy_ptr + off[:, None] + c[None, :], mask=m2, other=0.0).to(tl.float32)
        dyw = dy.to(wdt)
        dh = _mm(dyw, w2, PREC) * dgelu  # rows past M: dy = 0, so dh = 0
        dhw = dh.to(wdt)
        dxn = _mm(dhw, w1, PREC)
        dx = _layer_norm_backward_rows(dxn, lnw, xhat, rstd, C) + dy
        tl.store(dx_ptr + off[:, None] + c[None, :], dx.to(dx_ptr.dtype.element_ty), mask=m2)
        acc_w2 += _mm(tl.trans(dyw), g, PREC)
        acc_w1 += _mm(tl.trans(dhw), xn, PREC)
        acc_b1 += tl.sum(dh, 0)
        acc_b2 += tl.sum(dy, 0)
        acc_lnw += tl.sum(dxn * xhat, 0)
        acc_lnb += tl.sum(dxn, 0)
    T: tl.constexpr = HID * C
    P: tl.constexpr = 2 * T + HID + 3 * C
    base = part_ptr + pid.to(tl.int64) * P
    tl.store(base + hh[:, None] * C + c[None, :], acc_w1, mask=hm[:, None] & cm[None, :])
    tl.store(base + T + c[:, None] * HID + hh[None, :], acc_w2, mask=cm[:, None] & hm[None, :])
    tl.store(base + 2 * T + hh, acc_b1, mask=hm)
    tl.store(base + 2 * T + HID + c, acc_b2, mask=cm)
    tl.store(base + 2 * T + HID + C + c, acc_lnw, mask=cm)
    tl.store(base + 2 * T + HID + 2 * C + c, acc_lnb, mask=cm)


def mlp_block_backward(dy, x, ln_weight, ln_bias, eps, fc1_weight, fc1_bias, fc2_weight, programs=0,
                       product_dtype=None):
    """Gradients of :func:`mlp_block_forward` (contiguous ``[..., C]`` x and dy): ``(dx`` in x's dtype,
    ``sums`` fp32 ``[2·HID·C + HID + 3·C]`` = dW1 and dW2 row-major, db1, db2, d ln_weight,
    d ln_bias``)``; ``programs``: the persistent grid (0: two per SM on a GPU, 3 interpreted);
    ``product_dtype``: as the forward's (default the weights' dtype).
    Deterministic: the programs' partials are summed by one ``torch.sum`` (no atomics)."""
    c = x.shape[-1]
    hid = fc1_weight.shape[0]
    if not bwd_fits(hid, c):
        raise ValueError(f"the MLP block's backward holds C x HID <= {BWD_MAX_TILE} padded, got {c} x {hid}")
    cp, hidp = bwd_pads(c, hid)
    m = x.numel() // c if c else 0
    dx = torch.empty(x.shape, dtype=x.dtype, device=x.device)
    width = 2 * hid * c + hid + 3 * c
    if m == 0:
        return dx, torch.zeros(width, dtype=torch.float32, device=x.device)
    bm, n_blocks, n_prog = bwd_grid(m, hidp, x.device, programs)
    part = torch.empty((n_prog, width), dtype=torch.float32, device=x.device)
    product_dtype = product_dtype or fc1_weight.dtype
    prec = FP32_PRECISION if product_dtype == torch.float32 else "tf32"
    launch(_mlp_block_bwd_kernel, (n_prog,),
        x, dy, dx, part, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, m, float(eps), n_blocks,
        C=c, CP=cp, HID=hid, HIDP=hidp, BM=bm, PREC=prec, WDT=TL_DTYPES[product_dtype],
        num_warps=4 if cp * hidp <= 1024 else 8,
    )
    return dx, part.sum(0)
