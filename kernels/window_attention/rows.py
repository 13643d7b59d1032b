"""The row-wise kernels (``fwd="rows"``, ``bwd="rows"``): one query row per thread, the window's keys walked one at a time on
the CUDA cores. At head dims of 4-16 a tensor-core tile is mostly padding (a 2x7x7 window's 98
tokens fill 128 rows, its head dim of 4 a K of 8 or 16) and each tl.dot pays a round trip through
shared memory and a barrier; from Nsight Compute figures on an H100, the tile forward issues roughly 140 instructions
per score at 12.5 % occupancy (190 registers). Here a score costs its HD multiply-adds, one bias
load and the online-softmax update, only real keys are visited (N, not N_PAD), and a thread holds
its query, its output accumulator and three running scalars.

The program's tile of G windows is first staged: its keys and values (all heads) and a key tag
(shift region, -1 for padding) are copied to a program-private scratch slot, so that the key loop
reads them at affine addresses; a barrier (bar.sync: global writes of the CTA become visible to
it) separates the copy from the loop and the loop from the next tile's copy. Programs are
persistent (``P`` slots, tiles ``pid, pid + P, ...``), so the scratch is ``P × BLOCK × C``.
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl

from .common import _BWD_PARTIAL_BYTES, _NOSPEC_BWD, _NOSPEC_FWD, _ROWS, _next_pow2, _num_sms, _tokens
from ..launch import launch


@triton.jit
def _rows_lin(t, N: tl.constexpr, BIAS: tl.constexpr):
    """The table-linear position ``d·TSD + h·TSH + w`` of in-window index ``t`` (0 past ``N``)."""
    if BIAS[0] == 1:
        t = tl.where(t < N, t, 0)
        return (t // (BIAS[2] * BIAS[3])) * BIAS[4] + ((t // BIAS[3]) % BIAS[2]) * BIAS[5] + t % BIAS[3]
    else:
        return t


@triton.jit
def _rows_chunk(ptr, off, sc, valid, c0: tl.constexpr, K: tl.constexpr, CW: tl.constexpr):
    """``[rows, CW]`` channels ``c0 … c0+CW-1`` (those below K) of the rows at ``off``, as fp32."""
    c = c0 + tl.arange(0, CW)
    if c0 + CW <= K:
        return tl.load(ptr + off[:, None] + c[None, :] * sc, mask=valid[:, None], other=0.0).to(tl.float32)
    else:
        return tl.load(ptr + off[:, None] + c[None, :] * sc, mask=valid[:, None] & (c < K)[None, :],
                       other=0.0).to(tl.float32)


@triton.jit
def _rows_chunk_put(ptr, off, sc, valid, x, c0: tl.constexpr, K: tl.constexpr, CW: tl.constexpr):
    c = c0 + tl.arange(0, CW)
    if c0 + CW <= K:
        tl.store(ptr + off[:, None] + c[None, :] * sc, x.to(ptr.dtype.element_ty), mask=valid[:, None])
    else:
        tl.store(ptr + off[:, None] + c[None, :] * sc, x.to(ptr.dtype.element_ty), mask=valid[:, None] & (c < K)[None, :])


@triton.jit
def _rows_key(ks_ptr, krow, c0: tl.constexpr, HD: tl.constexpr, C: tl.constexpr, CW: tl.constexpr):
    """Key (or value) channels ``c0 … c0+CW-1`` of head-local dim HD at staged rows ``krow`` ([rows, CW])."""
    c = c0 + tl.arange(0, CW)
    if c0 + CW <= HD:  # no channel mask: a mask of unknown constancy keeps Triton from vectorising
        return tl.load(ks_ptr + krow[:, None] * C + c[None, :])
    else:
        return tl.load(ks_ptr + krow[:, None] * C + c[None, :], mask=(c < HD)[None, :], other=0.0)


@triton.jit
def _rows_head(q_ptr, qoff, sqc, o_ptr, ooff, soc, qvalid, qkey, qlin, gbase, ks_ptr, vs_ptr, tag_ptr, bias_ptr, h,
               qscale, WIN: tl.constexpr, BIAS: tl.constexpr, C: tl.constexpr, HD: tl.constexpr, N_PAD: tl.constexpr,
               BLOCK: tl.constexpr, CW: tl.constexpr):
    """One head of every row: ``o = softmax(q kᵀ + B) v`` (eqs. 9 / 11) for the queries at
    ``q_ptr + qoff`` (channels ``h·HD …``, stride ``sqc``; scaled by ``qscale = scale·log2(e)``),
    written at ``o_ptr + ooff`` for valid rows. Keys ``gbase + j`` of the staged slot
    (``ks``/``vs`` ``[BLOCK, C]`` fp32 with the head's channels at ``h·HD``; ``tag`` ``[BLOCK]``),
    ``j`` over the window's N tokens in (d, h, w) order. Online softmax one key at a time, base 2;
    the running max starts at -1e30, so a row whose keys are all masked keeps ``l = 0`` and returns
    zeros, and no ``-inf - -inf`` is ever formed.

    The head dim is held in up to four chunks of CW channels (q0..q3, acc0..acc3; HD ≤ 4·CW), each
    a ``[BLOCK, CW]`` tile with a whole row in one thread: one tile of HD channels would be split
    over threads by Triton's layouts at HD > CW, and every score would pay shuffles and a barrier."""
    WD: tl.constexpr = WIN[1]
    WH: tl.constexpr = WIN[2]
    WW: tl.constexpr = WIN[3]
    NC: tl.constexpr = (HD + CW - 1) // CW
    q_ptr = q_ptr + h * HD * sqc
    q0 = _rows_chunk(q_ptr, qoff, sqc, qvalid, 0, HD, CW) * qscale
    q1 = q0
    q2 = q0
    q3 = q0
    if NC > 1:
        q1 = _rows_chunk(q_ptr, qoff, sqc, qvalid, CW, HD, CW) * qscale
    if NC > 2:
        q2 = _rows_chunk(q_ptr, qoff, sqc, qvalid, 2 * CW, HD, CW) * qscale
    if NC > 3:
        q3 = _rows_chunk(q_ptr, qoff, sqc, qvalid, 3 * CW, HD, CW) * qscale
    m = tl.full([BLOCK], -1.0e30, dtype=tl.float32)
    l = tl.full([BLOCK], 0.0, dtype=tl.float32)  # (tl.zeros, itself a jit function, fails in an interpreted helper)
    acc0 = tl.full([BLOCK, CW], 0.0, dtype=tl.float32)
    acc1 = acc0
    acc2 = acc0
    acc3 = acc0
    kh_ptr = ks_ptr + h * HD
    vh_ptr = vs_ptr + h * HD
    for kd in range(WD):
        for kh in range(WH):
            for kw in tl.static_range(WW):
                j = (kd * WH + kh) * WW + kw
                krow = gbase + j
                s = _rows_logit(_rows_dot(q0, q1, q2, q3, kh_ptr, krow, HD, C, CW), bias_ptr, h, qlin,
                                _rows_tlin(kd, kh, kw, BIAS), qlin, j, BIAS, N_PAD)
                s = tl.where(tl.load(tag_ptr + krow) == qkey, s, float("-inf"))
                m, l, acc0, acc1, acc2, acc3 = _rows_online(s, m, l, acc0, acc1, acc2, acc3, vh_ptr, krow, HD, C, CW)
    _rows_normalised_put(o_ptr + h * HD * soc, ooff, soc, qvalid, l, acc0, acc1, acc2, acc3, HD, CW)


@triton.jit
def _rows_online(s, m, l, acc0, acc1, acc2, acc3, vh_ptr, krow, HD: tl.constexpr, C: tl.constexpr,
                 CW: tl.constexpr):
    """One key of the online softmax (base 2): logits ``s`` ``[rows]`` (``-inf`` where masked),
    running max ``m`` and sum ``l``, the head's value accumulators in chunks; the value is the
    staged row ``krow`` at ``vh_ptr``. Returns the updated ``(m, l, acc0, acc1, acc2, acc3)``."""
    NC: tl.constexpr = (HD + CW - 1) // CW
    m_new = tl.maximum(m, s)
    alpha = tl.exp2(m - m_new)
    p = tl.exp2(s - m_new)
    l = l * alpha + p
    alpha = alpha[:, None]
    p = p[:, None]
    acc0 = acc0 * alpha + p * _rows_key(vh_ptr, krow, 0, HD, C, CW)
    if NC > 1:
        acc1 = acc1 * alpha + p * _rows_key(vh_ptr, krow, CW, HD, C, CW)
    if NC > 2:
        acc2 = acc2 * alpha + p * _rows_key(vh_ptr, krow, 2 * CW, HD, C, CW)
    if NC > 3:
        acc3 = acc3 * alpha + p * _rows_key(vh_ptr, krow, 3 * CW, HD, C, CW)
    return m_new, l, acc0, acc1, acc2, acc3


@triton.jit
def _rows_normalised_put(o_ptr, ooff, soc, valid, l, acc0, acc1, acc2, acc3, HD: tl.constexpr, CW: tl.constexpr):
    """``acc / l`` written at ``o_ptr + ooff`` (channel stride ``soc``) for valid rows; 0 where ``l`` is 0
    (a row whose every key was masked), never NaN."""
    inv = tl.where(l > 0.0, 1.0 / tl.where(l > 0.0, l, 1.0), 0.0)[:, None]
    _rows_put_chunks(o_ptr, ooff, soc, valid, acc0 * inv, acc1 * inv, acc2 * inv, acc3 * inv, HD, CW)


@triton.jit
def _rows_load(ptr, off, sc, valid, K: tl.constexpr, KP: tl.constexpr):
    """``[rows, KP]`` channels ``0 … K-1`` of the rows at ``off`` (channel stride ``sc``); zeros on invalid rows."""
    cc = tl.arange(0, KP)
    if K == KP:
        return tl.load(ptr + off[:, None] + cc[None, :] * sc, mask=valid[:, None], other=0.0)
    else:
        return tl.load(ptr + off[:, None] + cc[None, :] * sc, mask=valid[:, None] & (cc < K)[None, :], other=0.0)


@triton.jit
def _rows_put(ptr, off, sc, valid, x, K: tl.constexpr, KP: tl.constexpr):
    cc = tl.arange(0, KP)
    if K == KP:
        tl.store(ptr + off[:, None] + cc[None, :] * sc, x.to(ptr.dtype.element_ty), mask=valid[:, None])
    else:
        tl.store(ptr + off[:, None] + cc[None, :] * sc, x.to(ptr.dtype.element_ty), mask=valid[:, None] & (cc < K)[None, :])


@triton.jit
def _rows_stage(ks_ptr, vs_ptr, tag_ptr, r, k_ptr, koff, skc, v_ptr, voff, svc, key, valid,
                C: tl.constexpr, CP: tl.constexpr):
    """Copy the tile's keys and values (rows ``r``, all C channels) and their tags to the slot."""
    everyone = r >= 0
    _rows_put(ks_ptr, r * C, 1, everyone, _rows_load(k_ptr, koff, skc, valid, C, CP), C, CP)
    _rows_put(vs_ptr, r * C, 1, everyone, _rows_load(v_ptr, voff, svc, valid, C, CP), C, CP)
    tl.store(tag_ptr + r, tl.where(valid, key, -1))


@triton.jit
def _rows_window_base(r, G: tl.constexpr, RS: tl.constexpr, BLOCK: tl.constexpr):
    """The slot row of the first token of row ``r``'s window (0 for the rows past G·RS, which
    hold no query, so that their key walk stays inside the slot)."""
    if G == 1:
        return r * 0
    elif G * RS == BLOCK:
        return (r // RS) * RS
    else:
        return tl.where(r < G * RS, (r // RS) * RS, 0)


@triton.jit
def _rows_tokens(r, tile, geo, WIN: tl.constexpr, G: tl.constexpr, RS: tl.constexpr, BLOCK: tl.constexpr):
    """:func:`_tokens` of a row-wise tile of G windows of RS rows in BLOCK rows (the rows past
    G·RS, there when RS is not a power of two, are no token)."""
    key, t, b, od, oh, ow, valid = _tokens(r, tile, geo, WIN, G, RS)
    if G * RS < BLOCK:
        valid = valid & (r < G * RS)
    return key, t, b, od, oh, ow, valid


@triton.jit(do_not_specialize=_NOSPEC_FWD + ["n_tiles"])
def _fwd_rows_kernel(
    q_ptr, k_ptr, v_ptr, o_ptr, bias_ptr, ks_ptr, vs_ptr, tag_ptr,
    sqb, sqd, sqh, sqw, sqc,
    skb, skd, skh, skw, skc,
    svb, svd, svh, svw, svc,
    sob, sod, soh, sow, soc,
    n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP, scale, n_tiles,
    WIN: tl.constexpr, BIAS: tl.constexpr,
    NH: tl.constexpr, HD: tl.constexpr, CW: tl.constexpr, C: tl.constexpr, CP: tl.constexpr,
    N_PAD: tl.constexpr, G: tl.constexpr, RS: tl.constexpr, BLOCK: tl.constexpr,
):
    """Persistent row-wise forward: tiles ``pid, pid + P, ...`` of G windows of RS rows each (N_PAD,
    or N where packed; BLOCK ≥ G·RS rows, one query each); scratch slot ``pid`` of ``ks``/``vs``
    ``[P, BLOCK, C]`` and ``tag`` ``[P, BLOCK]``."""
    pid = tl.program_id(0)
    r = tl.arange(0, BLOCK)
    ks = ks_ptr + pid.to(tl.int64) * (BLOCK * C)
    vs = vs_ptr + pid.to(tl.int64) * (BLOCK * C)
    tags = tag_ptr + pid.to(tl.int64) * BLOCK
    gbase = _rows_window_base(r, G, RS, BLOCK)
    geo = (n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP)
    for tile in range(pid, n_tiles, tl.num_programs(0)):
        key, t, b, od, oh, ow, valid = _rows_tokens(r, tile, geo, WIN, G, RS, BLOCK)
        _rows_stage(ks, vs, tags, r, k_ptr, b * skb + od * skd + oh * skh + ow * skw, skc,
                    v_ptr, b * svb + od * svd + oh * svh + ow * svw, svc, key, valid, C, CP)
        tl.debug_barrier()
        qlin = _rows_lin(t, WIN[0], BIAS)
        qoff = b * sqb + od * sqd + oh * sqh + ow * sqw
        ooff = b * sob + od * sod + oh * soh + ow * sow
        for h in range(NH):
            _rows_head(q_ptr, qoff, sqc, o_ptr, ooff, soc, valid, key, qlin, gbase, ks, vs, tags, bias_ptr, h,
                       scale * 1.4426950408889634, WIN, BIAS, C, HD, N_PAD, BLOCK, CW)
        tl.debug_barrier()


@triton.jit
def _rows_dot(x0, x1, x2, x3, ptr, row, HD: tl.constexpr, C: tl.constexpr, CW: tl.constexpr):
    """``Σ_c x[:, c] · staged[row, c]`` over the head's HD channels in chunks (fp32, ``[rows]``)."""
    NC: tl.constexpr = (HD + CW - 1) // CW
    s = tl.sum(x0 * _rows_key(ptr, row, 0, HD, C, CW), 1)
    if NC > 1:
        s += tl.sum(x1 * _rows_key(ptr, row, CW, HD, C, CW), 1)
    if NC > 2:
        s += tl.sum(x2 * _rows_key(ptr, row, 2 * CW, HD, C, CW), 1)
    if NC > 3:
        s += tl.sum(x3 * _rows_key(ptr, row, 3 * CW, HD, C, CW), 1)
    return s


@triton.jit
def _rows_chunks(ptr, row, scale, HD: tl.constexpr, C: tl.constexpr, CW: tl.constexpr):
    """The head's HD staged channels of rows ``row`` as four ``[rows, CW]`` chunks (unused ones repeat the first)."""
    NC: tl.constexpr = (HD + CW - 1) // CW
    x0 = _rows_key(ptr, row, 0, HD, C, CW) * scale
    x1 = x0
    x2 = x0
    x3 = x0
    if NC > 1:
        x1 = _rows_key(ptr, row, CW, HD, C, CW) * scale
    if NC > 2:
        x2 = _rows_key(ptr, row, 2 * CW, HD, C, CW) * scale
    if NC > 3:
        x3 = _rows_key(ptr, row, 3 * CW, HD, C, CW) * scale
    return x0, x1, x2, x3


@triton.jit
def _rows_put_chunks(ptr, off, sc, valid, x0, x1, x2, x3, HD: tl.constexpr, CW: tl.constexpr):
    NC: tl.constexpr = (HD + CW - 1) // CW
    _rows_chunk_put(ptr, off, sc, valid, x0, 0, HD, CW)
    if NC > 1:
        _rows_chunk_put(ptr, off, sc, valid, x1, CW, HD, CW)
    if NC > 2:
        _rows_chunk_put(ptr, off, sc, valid, x2, 2 * CW, HD, CW)
    if NC > 3:
        _rows_chunk_put(ptr, off, sc, valid, x3, 3 * CW, HD, CW)


@triton.jit
def _rows_tlin(a, b, c, BIAS: tl.constexpr):
    """The table-linear position of in-window (d, h, w) = (a, b, c) (0 with the dense bias)."""
    if BIAS[0] == 1:
        return a * BIAS[4] + b * BIAS[5] + c
    else:
        return 0


@triton.jit
def _rows_logit(s, bias_ptr, h, lin_q, lin_k, t_q, t_k, BIAS: tl.constexpr, N_PAD: tl.constexpr):
    """``s + B[h, q, k]·log2(e)`` (the table's row ``lin_q - lin_k + T0``, or the dense tile)."""
    if BIAS[0] == 1:
        # (T0 - lin_k folds into the load's offset where lin_k is a loop constant, as in the forward)
        return s + tl.load(bias_ptr + (lin_q + (BIAS[6] - lin_k)) * BIAS[1] + h).to(tl.float32) * 1.4426950408889634
    else:
        return s + tl.load(bias_ptr + (h * N_PAD + t_q) * N_PAD + t_k).to(tl.float32) * 1.4426950408889634


@triton.jit
def _rows_bwd_queries(qs, gs, ks, vs, tags, stat, dq_ptr, dqoff, sdc, qvalid, qkey, qlin, t, gbase, bias_ptr, h,
                      qscale, scale, WIN: tl.constexpr, BIAS: tl.constexpr, NH: tl.constexpr, C: tl.constexpr,
                      HD: tl.constexpr, N_PAD: tl.constexpr, BLOCK: tl.constexpr, CW: tl.constexpr):
    """Backward, one query row per thread, one head: the row's softmax statistics (``lse`` in base
    2 and ``δ = Σ_j P_j dP_j``) by an online pass over the keys, then ``dq = s·Σ_j dS_j k_j`` with
    ``dS_j = P_j (dO·v_j − δ)``. ``lse`` and ``δ`` go to ``stat`` ``[NH, 2, BLOCK]`` for the
    keys' pass; a row without admissible keys gets ``lse = +inf`` (so ``P = 0``), never NaN."""
    WD: tl.constexpr = WIN[1]
    WH: tl.constexpr = WIN[2]
    WW: tl.constexpr = WIN[3]
    r = tl.arange(0, BLOCK)
    q0, q1, q2, q3 = _rows_chunks(qs + h * HD, r, qscale, HD, C, CW)
    g0, g1, g2, g3 = _rows_chunks(gs + h * HD, r, 1.0, HD, C, CW)
    kh_ptr = ks + h * HD
    vh_ptr = vs + h * HD
    m = tl.full([BLOCK], -1.0e30, dtype=tl.float32)
    l = tl.full([BLOCK], 0.0, dtype=tl.float32)
    dd = tl.full([BLOCK], 0.0, dtype=tl.float32)
    for kd in range(WD):
        for kh in range(WH):
            for kw in tl.static_range(WW):
                j = (kd * WH + kh) * WW + kw
                krow = gbase + j
                s = _rows_logit(_rows_dot(q0, q1, q2, q3, kh_ptr, krow, HD, C, CW), bias_ptr, h, qlin,
                                _rows_tlin(kd, kh, kw, BIAS), t, j, BIAS, N_PAD)
                s = tl.where(tl.load(tags + krow) == qkey, s, float("-inf"))
                dp = _rows_dot(g0, g1, g2, g3, vh_ptr, krow, HD, C, CW)
                m_new = tl.maximum(m, s)
                alpha = tl.exp2(m - m_new)
                p = tl.exp2(s - m_new)
                l = l * alpha + p
                dd = dd * alpha + p * dp
                m = m_new
    live = l > 0.0
    lse = tl.where(live, m + tl.log2(tl.where(live, l, 1.0)), float("inf"))
    delta = tl.where(live, dd / tl.where(live, l, 1.0), 0.0)
    tl.store(stat + (h * 2) * BLOCK + r, lse)
    tl.store(stat + (h * 2 + 1) * BLOCK + r, delta)
    a0 = tl.full([BLOCK, CW], 0.0, dtype=tl.float32)
    a1 = a0
    a2 = a0
    a3 = a0
    NC: tl.constexpr = (HD + CW - 1) // CW
    for kd in range(WD):
        for kh in range(WH):
            for kw in tl.static_range(WW):
                j = (kd * WH + kh) * WW + kw
                krow = gbase + j
                s = _rows_logit(_rows_dot(q0, q1, q2, q3, kh_ptr, krow, HD, C, CW), bias_ptr, h, qlin,
                                _rows_tlin(kd, kh, kw, BIAS), t, j, BIAS, N_PAD)
                s = tl.where(tl.load(tags + krow) == qkey, s, float("-inf"))
                ds = tl.exp2(s - lse) * (_rows_dot(g0, g1, g2, g3, vh_ptr, krow, HD, C, CW) - delta)
                ds = ds[:, None]
                a0 += ds * _rows_key(kh_ptr, krow, 0, HD, C, CW)
                if NC > 1:
                    a1 += ds * _rows_key(kh_ptr, krow, CW, HD, C, CW)
                if NC > 2:
                    a2 += ds * _rows_key(kh_ptr, krow, 2 * CW, HD, C, CW)
                if NC > 3:
                    a3 += ds * _rows_key(kh_ptr, krow, 3 * CW, HD, C, CW)
    _rows_put_chunks(dq_ptr + h * HD * sdc, dqoff, sdc, qvalid, a0 * scale, a1 * scale, a2 * scale, a3 * scale, HD, CW)


@triton.jit
def _rows_bwd_keys(qs, gs, ks, vs, tags, qtags, stat, dk_ptr, dv_ptr, xoff, sdc, kvalid, klin, t, gbase, bias_ptr,
                   part, h, qscale, scale, WIN: tl.constexpr, BIAS: tl.constexpr, C: tl.constexpr, HD: tl.constexpr,
                   N_PAD: tl.constexpr, BLOCK: tl.constexpr, CW: tl.constexpr, DBIAS: tl.constexpr):
    """Backward, one key row per thread, one head: ``dv = Σ_i P_i dO_i``, ``dk = s·Σ_i dS_i q_i``
    over the queries of the row's window (their staged q, dO, ``lse``, ``δ``); with DBIAS, ``dS``
    added into the program's partial ``part[h]`` ``[BLOCK (query), BLOCK (key)]``. Each element
    belongs to one thread of one program, so its additions come in that thread's program order: the
    sum is the same on every run. They are relaxed atomic adds whose result is unused, which no
    thread waits on; a load-add-store made each key step wait for the load from L2 (H200, fp32,
    the RDACT training calls: 453 against 261 µs at stage 3, 254 against 202 at stage 1). The
    table gradient came out 1.2e-7 to 1.4e-7 (relative) from the load-add-store's: PTX's
    ``atom.add.f32`` flushes subnormals to zero, an add in registers keeps them."""
    WD: tl.constexpr = WIN[1]
    WH: tl.constexpr = WIN[2]
    WW: tl.constexpr = WIN[3]
    NC: tl.constexpr = (HD + CW - 1) // CW
    r = tl.arange(0, BLOCK)
    k0, k1, k2, k3 = _rows_chunks(ks + h * HD, r, qscale, HD, C, CW)
    v0, v1, v2, v3 = _rows_chunks(vs + h * HD, r, 1.0, HD, C, CW)
    ktag = tl.load(tags + r)
    qh_ptr = qs + h * HD
    gh_ptr = gs + h * HD
    dk0 = tl.full([BLOCK, CW], 0.0, dtype=tl.float32)
    dk1 = dk0
    dk2 = dk0
    dk3 = dk0
    dv0 = dk0
    dv1 = dk0
    dv2 = dk0
    dv3 = dk0
    for qd in range(WD):
        for qh in range(WH):
            for qw in tl.static_range(WW):
                i = (qd * WH + qh) * WW + qw
                qrow = gbase + i
                s = _rows_logit(_rows_dot(k0, k1, k2, k3, qh_ptr, qrow, HD, C, CW), bias_ptr, h,
                                _rows_tlin(qd, qh, qw, BIAS), klin, i, t, BIAS, N_PAD)
                s = tl.where(tl.load(qtags + qrow) == ktag, s, float("-inf"))
                p = tl.exp2(s - tl.load(stat + (h * 2) * BLOCK + qrow))
                ds = p * (_rows_dot(v0, v1, v2, v3, gh_ptr, qrow, HD, C, CW) - tl.load(stat + (h * 2 + 1) * BLOCK + qrow))
                if DBIAS:  # (the result unused: a reduction that no thread waits on, red.global.add)
                    tl.atomic_add(part + (h * BLOCK + qrow) * BLOCK + r, ds, sem="relaxed")
                p = p[:, None]
                ds = ds[:, None]
                dv0 += p * _rows_key(gh_ptr, qrow, 0, HD, C, CW)
                dk0 += ds * _rows_key(qh_ptr, qrow, 0, HD, C, CW)
                if NC > 1:
                    dv1 += p * _rows_key(gh_ptr, qrow, CW, HD, C, CW)
                    dk1 += ds * _rows_key(qh_ptr, qrow, CW, HD, C, CW)
                if NC > 2:
                    dv2 += p * _rows_key(gh_ptr, qrow, 2 * CW, HD, C, CW)
                    dk2 += ds * _rows_key(qh_ptr, qrow, 2 * CW, HD, C, CW)
                if NC > 3:
                    dv3 += p * _rows_key(gh_ptr, qrow, 3 * CW, HD, C, CW)
                    dk3 += ds * _rows_key(qh_ptr, qrow, 3 * CW, HD, C, CW)
    _rows_put_chunks(dk_ptr + h * HD * sdc, xoff, sdc, kvalid, dk0 * scale, dk1 * scale, dk2 * scale, dk3 * scale, HD, CW)
    _rows_put_chunks(dv_ptr + h * HD * sdc, xoff, sdc, kvalid, dv0, dv1, dv2, dv3, HD, CW)


@triton.jit(do_not_specialize=_NOSPEC_BWD + ["n_tiles"])
def _bwd_rows_kernel(
    q_ptr, k_ptr, v_ptr, do_ptr, bias_ptr, dq_ptr, dk_ptr, dv_ptr, part_ptr, scr_ptr, tag_ptr, stat_ptr,
    sqb, sqd, sqh, sqw, sqc,
    skb, skd, skh, skw, skc,
    svb, svd, svh, svw, svc,
    sgb, sgd, sgh, sgw, sgc,
    sxb, sxd, sxh, sxw, sxc,
    n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP, scale, n_tiles,
    WIN: tl.constexpr, BIAS: tl.constexpr,
    NH: tl.constexpr, HD: tl.constexpr, CW: tl.constexpr, C: tl.constexpr, CP: tl.constexpr,
    N_PAD: tl.constexpr, G: tl.constexpr, DBIAS: tl.constexpr,
):
    """Persistent row-wise backward. Per tile: q, k, v, dO (all heads, fp32) and the tags go to
    slot ``pid`` (``scr`` ``[P, 4, BLOCK, C]``; ``tag`` ``[P, 2, BLOCK]``: key tags, query region
    keys; ``stat`` ``[P, 2·NH, BLOCK]``: per head ``lse`` and ``δ``); then per head the queries' pass
    (:func:`_rows_bwd_queries`: statistics, dq) and, after a barrier, the keys' pass
    (:func:`_rows_bwd_keys`: dk, dv, the bias partial). Three barriers per tile."""
    BLOCK: tl.constexpr = G * N_PAD
    pid = tl.program_id(0)
    r = tl.arange(0, BLOCK)
    slot = scr_ptr + pid.to(tl.int64) * (4 * BLOCK * C)
    qs = slot
    ks = slot + BLOCK * C
    vs = slot + 2 * BLOCK * C
    gs = slot + 3 * BLOCK * C
    tags = tag_ptr + pid.to(tl.int64) * (2 * BLOCK)
    qtags = tags + BLOCK
    stat = stat_ptr + pid.to(tl.int64) * (2 * NH * BLOCK)
    part = part_ptr + pid.to(tl.int64) * (NH * BLOCK * BLOCK)
    if G == 1:
        gbase = r * 0
    else:
        gbase = (r // N_PAD) * N_PAD
    everyone = r >= 0
    qscale = scale * 1.4426950408889634
    geo = (n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP)
    for tile in range(pid, n_tiles, tl.num_programs(0)):
        key, t, b, od, oh, ow, valid = _tokens(r, tile, geo, WIN, G, N_PAD)
        _rows_put(qs, r * C, 1, everyone, _rows_load(q_ptr, b * sqb + od * sqd + oh * sqh + ow * sqw, sqc, valid, C, CP), C, CP)
        _rows_put(ks, r * C, 1, everyone, _rows_load(k_ptr, b * skb + od * skd + oh * skh + ow * skw, skc, valid, C, CP), C, CP)
        _rows_put(vs, r * C, 1, everyone, _rows_load(v_ptr, b * svb + od * svd + oh * svh + ow * svw, svc, valid, C, CP), C, CP)
        _rows_put(gs, r * C, 1, everyone, _rows_load(do_ptr, b * sgb + od * sgd + oh * sgh + ow * sgw, sgc, valid, C, CP), C, CP)
        tl.store(tags + r, tl.where(valid, key, -1))
        tl.store(qtags + r, key)
        tl.debug_barrier()
        lin = _rows_lin(t, WIN[0], BIAS)
        xoff = b * sxb + od * sxd + oh * sxh + ow * sxw
        for h in range(NH):
            _rows_bwd_queries(qs, gs, ks, vs, tags, stat, dq_ptr, xoff, sxc, valid, key, lin, t, gbase, bias_ptr, h,
                              qscale, scale, WIN, BIAS, NH, C, HD, N_PAD, BLOCK, CW)
        tl.debug_barrier()
        for h in range(NH):
            _rows_bwd_keys(qs, gs, ks, vs, tags, qtags, stat, dk_ptr, dv_ptr, xoff, sxc, valid, lin, t, gbase, bias_ptr,
                           part, h, qscale, scale, WIN, BIAS, C, HD, N_PAD, BLOCK, CW, DBIAS)
        tl.debug_barrier()


ROWS_HEAD_DIM_MAX = 16  # the row-wise kernels hold a head's channels in at most 4 chunks of 4


def _rows_chunk_width(head_dim: int) -> int:
    """Channels per chunk of the row-wise kernels (at most 4 chunks, so head dims up to 16)."""
    if head_dim > 16:
        raise ValueError(f"the row-wise kernels take head dims up to 16, got {head_dim}")
    return min(4, _next_pow2(head_dim))


def _rows_grid(pl, n_windows: int, device: torch.device, forward: bool = False) -> tuple:
    """``(G, BLOCK, tiles, programs)`` of a row-wise launch: G windows per tile (the forward's and
    the block's: ``rows_fwd_g``, maybe packed; the backward's: ``rows_g`` of N_PAD rows), persistent
    programs ``rows_per_sm`` per SM, as many fewer as a tile has more than 128 rows (on the CPU
    ``rows_per_sm / 2``: 4 by default; the tests take 1, so that one slot serves every tile), at
    most one per tile."""
    g, block = (pl["rows_fwd_g"], pl["rows_fwd_block"]) if forward else (pl["rows_g"], pl["rows_g"] * pl["n_pad"])
    n_tiles = -(-n_windows // g)
    if device.type == "cuda":
        per_sm = _num_sms(device) * max(1, pl["rows_per_sm"] * _ROWS // max(block, _ROWS))
    else:
        per_sm = pl["rows_per_sm"] // 2
    return g, block, n_tiles, max(1, min(n_tiles, per_sm))


def _channels_contiguous(x: torch.Tensor) -> torch.Tensor:
    """``x`` itself where its channel stride is 1, else a contiguous copy. The row-wise kernels
    read a token's channels as one vector; with a strided channel axis (bf16, on an H100:
    the incoming gradient of ``test_gpu_paper_shapes``, reversed strides) the row-wise backward
    gave wrong gradients at RDACT stage 1 (training, E 4: error 1.5) and an illegal address in
    another run of the same case, while fp32 and channel-contiguous bf16 matched the reference.
    The models' tensors are channel-contiguous (linear outputs, their gradients, split views)."""
    return x if x.stride(-1) == 1 else x.contiguous()


def _fwd_rows(pl, q, k, v, out, bias_arg, bias_kind, n_windows, args, geom, num_heads):
    """Launch :func:`_fwd_rows_kernel` for :func:`forward` (its plan, geometry and bias operand)."""
    q, k, v = (_channels_contiguous(t) for t in (q, k, v))
    c = q.shape[-1]
    hd = c // num_heads
    g, block, n_tiles, n_prog = _rows_grid(pl, n_windows, q.device, forward=True)
    ks = torch.empty((n_prog, block, c), dtype=torch.float32, device=q.device)  # fp32: no unpacking per key
    vs = torch.empty_like(ks)
    tags = torch.empty((n_prog, block), dtype=torch.int32, device=q.device)
    launch(_fwd_rows_kernel, (n_prog,),
        q, k, v, out, bias_arg, ks, vs, tags,
        *q.stride(), *k.stride(), *v.stride(), *out.stride(),
        *args, n_tiles, **geom, BIAS=bias_kind,
        NH=num_heads, HD=hd, CW=_rows_chunk_width(hd), C=c, CP=_next_pow2(c), N_PAD=pl["n_pad"], G=g,
        RS=pl["rows_rs"], BLOCK=block, num_warps=pl["rows_fwd_warps"], num_stages=1, maxnreg=pl["rows_maxnreg"],
    )


def _bwd_rows(pl, q, k, v, grad_out, dq, dk, dv, bias_arg, bias_kind, n_windows, args, geom, num_heads, need_dbias):
    """Launch :func:`_bwd_rows_kernel` for :func:`backward`; returns ``(partial, G)``. The bias
    gradient: each program adds ``dS`` of its tiles into its own ``[NH, BLOCK, BLOCK]`` partial
    ([query, key]; one writer per element), the programs capped so that the partials stay within
    ``_BWD_PARTIAL_BYTES``; the caller sums them and gathers the table rows: deterministic."""
    q, k, v, grad_out = (_channels_contiguous(t) for t in (q, k, v, grad_out))
    c = q.shape[-1]
    hd = c // num_heads
    g, block, n_tiles, n_prog = _rows_grid(pl, n_windows, q.device)
    # 16-bit inputs always take the kernel with the bias partial: its DBIAS=False build gave wrong,
    # non-finite and run-to-run different gradients in bf16 at RDACT stage 1 (H100, [4, 8, 64, 80],
    # 1 head of 4, 2x7x7 shifted, at 528 to 1,056 programs), where the DBIAS=True build of the same
    # launch matched the reference (sanitize_window_attention.py --compare; docs/performance.md).
    dbias_kernel = bool(need_dbias) or q.dtype != torch.float32
    if dbias_kernel:
        n_prog = max(1, min(n_prog, _BWD_PARTIAL_BYTES // (4 * num_heads * block * block)))
    part = torch.zeros((n_prog, num_heads, block, block) if dbias_kernel else (1,), dtype=torch.float32,
                       device=q.device)
    scr = torch.empty((n_prog, 4, block, c), dtype=torch.float32, device=q.device)
    tags = torch.empty((n_prog, 2, block), dtype=torch.int32, device=q.device)
    stat = torch.empty((n_prog, 2 * num_heads, block), dtype=torch.float32, device=q.device)
    launch(_bwd_rows_kernel, (n_prog,),
        q, k, v, grad_out, bias_arg, dq, dk, dv, part, scr, tags, stat,
        *q.stride(), *k.stride(), *v.stride(), *grad_out.stride(), *dq.stride(),
        *args, n_tiles, **geom, BIAS=bias_kind,
        NH=num_heads, HD=hd, CW=_rows_chunk_width(hd), C=c, CP=_next_pow2(c), N_PAD=pl["n_pad"], G=g,
        DBIAS=dbias_kernel, num_warps=pl["rows_warps"], num_stages=1,
    )
    return part, g
