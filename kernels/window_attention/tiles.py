"""The tile kernels: tensor-core products over padded window tiles, forward (online softmax over key
chunks), backward (one persistent kernel, deterministic bias-table partials) and the bias
gradient's reduction."""
from __future__ import annotations

import torch
import triton
import triton.language as tl

from .common import _NOSPEC_BWD, _NOSPEC_FWD, _finish, _load_heads, _mm, _online_step, _probs, _store_heads, _store_heads_t, _tokens


def is_interpreted() -> bool:
    """Whether this module's kernels were defined under ``TRITON_INTERPRET=1`` (CPU)."""
    return not isinstance(_fwd_kernel, triton.runtime.JITFunction)


@triton.jit(do_not_specialize=_NOSPEC_FWD)
def _fwd_kernel(
    q_ptr, k_ptr, v_ptr, o_ptr, bias_ptr,
    sqb, sqd, sqh, sqw, sqc,
    skb, skd, skh, skw, skc,
    svb, svd, svh, svw, svc,
    sob, sod, soh, sow, soc,
    n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP, scale,
    WIN: tl.constexpr, BIAS: tl.constexpr,
    NH: tl.constexpr, HD: tl.constexpr, HDP: tl.constexpr, N_PAD: tl.constexpr, G: tl.constexpr,
    BM: tl.constexpr, BN: tl.constexpr, PREC: tl.constexpr, QS: tl.constexpr, HS: tl.constexpr,
):
    """One program = G windows × NH / HS heads × (BLOCK / BM) / QS query chunks of BM rows (grid
    ``(tiles, QS, HS)``: more programs where the windows are few), keys in chunks of BN (online
    softmax, so no ``[BM, BLOCK]`` tile is ever live): ``out = softmax(scale·q kᵀ + B) v`` (eqs. 9 / 11)."""
    BLOCK: tl.constexpr = G * N_PAD
    MC: tl.constexpr = BLOCK // BM // QS
    HC: tl.constexpr = NH // HS
    tile = tl.program_id(0)
    geo = (n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP)
    for hi in range(HC):
        h = tl.program_id(2) * HC + hi
        for mi in range(MC):
            mc = tl.program_id(1) * MC + mi
            rq = mc * BM + tl.arange(0, BM)
            qkey, qlin, qb, qd, qh, qw, qvalid = _tokens(rq, tile, geo, WIN, G, N_PAD)
            qt = _load_heads(q_ptr, qb * sqb + qd * sqd + qh * sqh + qw * sqw, sqc, h, qvalid, HD, HDP)
            m = tl.full([BM], float("-inf"), dtype=tl.float32)
            l = tl.zeros([BM], dtype=tl.float32)
            acc = tl.zeros([BM, HDP], dtype=tl.float32)
            for kc in range(BLOCK // BN):
                rk = kc * BN + tl.arange(0, BN)
                kkey, klin, kb, kd, kh, kw, kvalid = _tokens(rk, tile, geo, WIN, G, N_PAD)
                kkey = tl.where(kvalid, kkey, -1)
                kt = _load_heads(k_ptr, kb * skb + kd * skd + kh * skh + kw * skw, skc, h, kvalid, HD, HDP)
                vt = _load_heads(v_ptr, kb * svb + kd * svd + kh * svh + kw * svw, svc, h, kvalid, HD, HDP)
                m, l, acc = _online_step(qt, tl.trans(kt), vt, bias_ptr, h, qkey, qlin, qvalid, kkey, klin, scale,
                                         m, l, acc, N_PAD, BIAS, PREC)
            _store_heads(o_ptr, qb * sob + qd * sod + qh * soh + qw * sow, soc, h, qvalid, _finish(acc, l), HD, HDP)


@triton.jit(do_not_specialize=_NOSPEC_BWD)
def _bwd_kernel(
    q_ptr, k_ptr, v_ptr, do_ptr, bias_ptr, dq_ptr, dk_ptr, dv_ptr, part_ptr,
    sqb, sqd, sqh, sqw, sqc,
    skb, skd, skh, skw, skc,
    svb, svd, svh, svw, svc,
    sgb, sgd, sgh, sgw, sgc,
    sxb, sxd, sxh, sxw, sxc,
    n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP, scale,
    WIN: tl.constexpr, BIAS: tl.constexpr,
    NH: tl.constexpr, HD: tl.constexpr, HDP: tl.constexpr, N_PAD: tl.constexpr, G: tl.constexpr,
    BM: tl.constexpr, PREC: tl.constexpr, DBIAS: tl.constexpr, ITERS: tl.constexpr,
):
    """Persistent: tiles ``pid + i·P`` for ``i < ITERS`` (tiles past the end are fully masked).
    dq per query chunk, dk / dv accumulated over the chunks in registers (strides ``sx*``, one
    layout for all three); with DBIAS, ``Σ dS`` of this program's tiles per head in
    ``part[pid, h]`` ``[BLOCK, BLOCK]`` (program-private, so no atomics), stored ``[key, query]``
    as the keys-x-queries ``dSᵀ`` tile comes (contiguous along its second axis)."""
    BLOCK: tl.constexpr = G * N_PAD
    pid = tl.program_id(0)
    nprog = tl.num_programs(0)
    geo = (n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP)
    rk = tl.arange(0, BLOCK)
    for h in range(NH):
        for it in range(ITERS):
            tile = pid + it * nprog
            kkey, klin, kb, kd, kh, kw, kvalid = _tokens(rk, tile, geo, WIN, G, N_PAD)
            kkey = tl.where(kvalid, kkey, -1)
            kt = _load_heads(k_ptr, kb * skb + kd * skd + kh * skh + kw * skw, skc, h, kvalid, HD, HDP)
            vt = _load_heads(v_ptr, kb * svb + kd * svd + kh * svh + kw * svw, svc, h, kvalid, HD, HDP)
            dk = tl.zeros([BLOCK, HDP], dtype=tl.float32)
            dv = tl.zeros([BLOCK, HDP], dtype=tl.float32)
            kT = tl.trans(kt)
            for mc in range(BLOCK // BM):
                rq = mc * BM + tl.arange(0, BM)
                qkey, qlin, qb, qd, qh, qw, qvalid = _tokens(rq, tile, geo, WIN, G, N_PAD)
                qt = _load_heads(q_ptr, qb * sqb + qd * sqd + qh * sqh + qw * sqw, sqc, h, qvalid, HD, HDP)
                gt = _load_heads(do_ptr, qb * sgb + qd * sgd + qh * sgh + qw * sgw, sgc, h, qvalid, HD, HDP)
                gt = gt.to(vt.dtype)
                # keys x queries: every product takes the previous one's result untransposed (_probs)
                p = _probs(kt, tl.trans(qt), bias_ptr, h, qkey, qlin, qvalid, kkey, klin, scale, N_PAD, BIAS, PREC,
                           True)
                dp = _mm(vt, tl.trans(gt), PREC)
                delta = tl.sum(p * dp, 0)
                ds = p * (dp - delta[None, :])
                dv += _mm(p.to(vt.dtype), gt, PREC)
                dsl = ds.to(qt.dtype)
                dk += _mm(dsl, qt, PREC)
                dqT = _mm(kT, dsl, PREC) * scale
                _store_heads_t(dq_ptr, qb * sxb + qd * sxd + qh * sxh + qw * sxw, sxc, h, qvalid, dqT, HD, HDP)
                if DBIAS:
                    pp = part_ptr + ((pid * NH + h) * BLOCK + rk[:, None]) * BLOCK + rq[None, :]  # [key, query]
                    tl.debug_barrier()
                    old = tl.load(pp, mask=(rq[None, :] >= 0) & (it > 0), other=0.0)
                    tl.store(pp, old + ds)
            xoff = kb * sxb + kd * sxd + kh * sxh + kw * sxw
            _store_heads(dk_ptr, xoff, sxc, h, kvalid, dk * scale, HD, HDP)
            _store_heads(dv_ptr, xoff, sxc, h, kvalid, dv, HD, HDP)


@triton.jit(do_not_specialize=["sdt", "sdh", "T", "N", "WD", "WH", "WW", "TSD", "TSH", "TD1", "TH1", "TW1"])
def _dbias_kernel(part_ptr, dt_ptr, sdt, sdh, T, N, WD, WH, WW, TSD, TSH, TD1, TH1, TW1,
                  NH: tl.constexpr, G: tl.constexpr, N_PAD: tl.constexpr, BT: tl.constexpr):
    """``dtable[t, h] = Σ`` over the pairs at offset ``t`` of the summed partial ``part``
    ``[1, NH, BLOCK, BLOCK]`` (``[key, query]``) — a fixed order, deterministic. A program takes
    ``BT`` table rows of one head (a ``[BT, BLOCK]`` gather, one row sum each)."""
    BLOCK: tl.constexpr = G * N_PAD
    t = tl.program_id(0) * BT + tl.arange(0, BT)
    h = tl.program_id(1)
    dd = (t // TSD - TD1)[:, None]
    dh = ((t % TSD) // TSH - TH1)[:, None]
    dw = (t % TSH - TW1)[:, None]
    r = tl.arange(0, BLOCK)[None, :]
    g = r // N_PAD
    i = r % N_PAD
    iw = i % WW
    ih = (i // WW) % WH
    idd = i // (WW * WH)
    jd = idd - dd
    jh = ih - dh
    jw = iw - dw
    ok = (t < T)[:, None] & (i < N) & (jd >= 0) & (jd < WD) & (jh >= 0) & (jh < WH) & (jw >= 0) & (jw < WW)
    col = g * N_PAD + (jd * WH + jh) * WW + jw
    col = tl.where(ok, col, 0)
    vals = tl.load(part_ptr + (h * BLOCK + col) * BLOCK + r, mask=ok, other=0.0)  # part is [key, query]
    tl.store(dt_ptr + t * sdt + h * sdh, tl.sum(vals, 1).to(dt_ptr.dtype.element_ty), mask=t < T)
