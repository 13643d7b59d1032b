"""Fused Triton kernels for (shifted) 3D window attention with relative-position bias.

Implements exactly :func:`costformer.ops.window_attention_reference` (DA-MSA1, eq. 9;
DA-MSA2, eq. 11; the RRT's 2D windows) on ``[B, D, H, W, C]`` token volumes, reading
``q, k, v`` in place through their strides (the ``qkv(x).split`` views of the model need no
copy) and writing ``out`` ``[B, D, H, W, C]`` (contiguous):

* the cyclic shift by ``-s``, the window partition, the end padding and their inverse are
  index arithmetic: row ``r`` of a program's tile is token ``r % N_PAD`` of window
  ``tile·G + r // N_PAD``, whose rolled coordinate ``p`` maps to the original ``(p + s) mod P``.
  The window shape and shift are constexpr (a few compiled variants per model) and one window
  per program has scalar coordinates: an earlier version took them at run time and ~90 % of their
  SASS instructions were integer arithmetic, mostly divisions (``compile_check.py --sass
  --unroll``, bf16 forward, instructions a thread executes: RRT stage 1 5312 → 920, shifted
  2x7x7 14088 → 5296; registers 201 → 92 and 255 with spills → 128);
* the bias is gathered from the ``[T, NH]`` table inside the kernel (full table strides,
  shrunken-window offsets); the variant ``bias="dense"`` reads a ``[NH, N_PAD, N_PAD]`` tile
  gathered once per call instead (:func:`dense_bias`). Keys of other windows (several windows
  share a tile when they are small), of other shift regions and of the padding are hard-masked;
  softmax in float32 (``exp2``), a row without admissible key gives zeros, never NaN;
* ``G = max(1, 32 // N_PAD)`` windows per program (DA-MSA2's 2-token windows: 16 per tile);
  the forward walks the queries in chunks of ``BM`` rows and, for each, the keys in chunks of
  ``BN`` with FlashAttention's online softmax, so only a ``[BM, BN]`` score tile is live, and it
  runs unpipelined (one stage). The first version held a ``[BM, BLOCK]`` tile and the tile's
  keys; at 2x7x7 windows it used 255 registers, 556 bytes of spills and 70 KB of shared memory
  (``benchmarks/compile_check.py``, sm_90a) and ran 200-400x above the memory floor on the H100
  (that version). The present forward uses 115-193 registers there, no spills. Its timing is pending
  (``bench_window_attention.py``; ``gpu_session.sh run3``);
* every product is a ``tl.dot`` with the head dim zero-padded to ``HDP >= 16`` (the GPU needs
  K >= 16): fp32 inputs use ``tf32x3`` (three tf32 products, fp32-level accuracy) by default,
  16-bit inputs the tensor cores directly with fp32 accumulation, P and dS rounded to the input
  dtype before their products, as in FlashAttention.

Backward (one persistent kernel; every window lies in one tile, so q, k, v need no atomics):
``dV = Pᵀ dO``, ``dS = P ∘ (dO Vᵀ − rowsum(P ∘ dO Vᵀ))``, ``dQ = s·dS K``, ``dK = s·dSᵀ Q``.
The bias-table gradient is **deterministic**: each program adds ``dS`` of its tiles into its
own ``[BLOCK, BLOCK]`` partial per head (program-private memory, no atomics); the partials are
summed over the programs (``torch.sum``: coalesced, no atomics), then a second kernel, one program
per (table row, head), sums the summed partial along that row's offset in a fixed order. The
table kernel used to gather every program's partial for every table row (n_prog·BLOCK loads per
row), which is the likely cause of the ~1 ms that every fused backward cost in that earlier version.
No atomics anywhere.

Padded queries (and tile rows past ``N``) attend to nothing and are never written.
Shapes: ``N = wd·wh·ww ≤ 128`` tokens per (shrunken) window, padded to ``N_PAD`` (power of 2).

Row-wise kernels (variant ``fwd="rows"``, ``bwd="rows"``, ``block="rows"``, which
``costformer/ops/launch_defaults.py`` picks per window shape; head dims up to 16, else the tile
kernels): one query row per thread and
the window's keys walked one at a time on the CUDA cores, from a program-private scratch copy of
the tile's keys and values (persistent programs, barriers between the copy and the walk). No
tensor-core tile, no padding of the keys to ``N_PAD`` or of the head dim to a dot's K, no shuffles
or shared-memory round trips in the key loop (the head dim is held in chunks of 4 channels, each
a whole row per thread): offline (sm_90a) the shifted 2x7x7 forward's key loop is 29 instructions
per key and warp of 32 queries, at 52-72 registers, against the tile forward's 190-255 registers
(``compile_check.py --sass``; ``benchmarks/results/compile_check_sm90a_rows.json``).
The backward: a queries' pass (the row's ``lse`` and ``δ`` online, then dq) and a keys' pass
(dk, dv, and the bias gradient added into a program-private partial that each element's thread
owns, so no atomics).
"""
from __future__ import annotations

import functools
import os

import torch
import triton
import triton.language as tl

MAX_TOKENS = 128
_MIN_BLOCK = 32
# fp32 products on the tensor cores: "tf32x3" (three tf32 products: fp32 accuracy); the variant key
# ``fp32`` takes "tf32" or "ieee" for comparisons
FP32_PRECISION = "tf32x3"


def is_interpreted() -> bool:
    """Whether this module's kernels were defined under ``TRITON_INTERPRET=1`` (CPU)."""
    return not isinstance(_fwd_kernel, triton.runtime.JITFunction)


@triton.jit
def _roll_axis(a, i, P, WN: tl.constexpr, S: tl.constexpr):
    """One axis of the cyclic shift for window ``a`` (maybe a per-program scalar) and in-window
    index ``i``: (wrapped, original coordinate). With ``0 <= S < WN`` only the last window along
    the axis holds wrapped tokens, those with ``i >= WN - S`` (Swin's mask regions)."""
    p = a * WN + i
    if S == 0:
        return p < 0, p
    else:
        # (i * 0: a vector compare; Triton 3.9's interpreter gives an int32 "bool" for vector & scalar)
        wrapped = (a * WN + i * 0 >= P - WN) & (i >= WN - S)
        return wrapped, p + S - tl.where(wrapped, P, 0)


@triton.jit
def _tokens(r, tile, geo, WIN: tl.constexpr, G: tl.constexpr, N_PAD: tl.constexpr):
    """Per tile row: ``key`` (window slot and shift region: equal keys may attend), ``t`` (the
    token's index in its window: the dense bias is ``[h, t_q, t_k]``), original b, d, h, w
    coordinates (int64 only with I64) and validity (a real token of a real window).
    ``geo`` = (n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP) at run time (the kernels'
    ``_GEOM``); ``WIN`` = (N, WD, WH, WW, SD, SH, SW, I64) constexpr (:func:`_common_args`).

    The window shape and shift are constexpr, so the in-window split of ``t`` is shifts and
    multiplies; with one window per program (G = 1) the window's coordinates are per-program
    scalars. An earlier version took every size at run time (RRT stage 1 bf16: 5032 SASS
    instructions, 89 % of them integer; ``compile_check.py --sass``)."""
    n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP = geo
    N: tl.constexpr = WIN[0]
    WD: tl.constexpr = WIN[1]
    WH: tl.constexpr = WIN[2]
    WW: tl.constexpr = WIN[3]
    SD: tl.constexpr = WIN[4]
    SH: tl.constexpr = WIN[5]
    SW: tl.constexpr = WIN[6]
    I64: tl.constexpr = WIN[7]
    t = r % N_PAD
    iw = t % WW
    ih = (t // WW) % WH
    idd = t // (WW * WH)
    if G == 1:
        g = 0
        win = tile
    else:
        g = r // N_PAD
        win = tile * G + g
    t_ok = (t < N) & (win + t * 0 < n_windows)  # a vector compare: see _roll_axis
    b = win // nw_batch
    rem = win % nw_batch
    ad = rem // nw_hw
    rem = rem % nw_hw
    ah = rem // nw_w
    aw = rem % nw_w
    rd, od = _roll_axis(ad, idd, DP, WD, SD)
    rh, oh = _roll_axis(ah, ih, HP, WH, SH)
    rw, ow = _roll_axis(aw, iw, WP, WW, SW)
    key = g * 8 + rd.to(tl.int32) * 4 + rh.to(tl.int32) * 2 + rw.to(tl.int32) + t * 0
    valid = t_ok & (od < D) & (oh < H) & (ow < W)
    if I64:
        return key, t, b.to(tl.int64), od.to(tl.int64), oh.to(tl.int64), ow.to(tl.int64), valid
    else:
        return key, t, b, od, oh, ow, valid


@triton.jit
def _mm(a, b, PREC: tl.constexpr):
    """fp32 accumulation; PREC picks the fp32 path ("tf32x3": three tf32 products, fp32-level
    accuracy on the tensor cores; "ieee": FMA; "tf32"), ignored for 16-bit inputs."""
    return tl.dot(a, b, input_precision=PREC)


@triton.jit
def _load_heads(ptr, off, sc, h, valid, HD: tl.constexpr, HDP: tl.constexpr):
    """``[rows, HDP]`` channels ``h·HD …`` of the rows at ``off`` (zeros past HD and on invalid rows)."""
    c = tl.arange(0, HDP)
    return tl.load(ptr + off[:, None] + (h * HD + c)[None, :] * sc, mask=valid[:, None] & (c < HD)[None, :], other=0.0)


@triton.jit
def _store_heads(ptr, off, sc, h, valid, x, HD: tl.constexpr, HDP: tl.constexpr):
    c = tl.arange(0, HDP)
    tl.store(ptr + off[:, None] + (h * HD + c)[None, :] * sc, x.to(ptr.dtype.element_ty),
             mask=valid[:, None] & (c < HD)[None, :])


@triton.jit
def _store_heads_t(ptr, off, sc, h, valid, xT, HD: tl.constexpr, HDP: tl.constexpr):
    """:func:`_store_heads` of a transposed ``[HDP, rows]`` tile."""
    c = tl.arange(0, HDP)
    tl.store(ptr + off[None, :] + (h * HD + c)[:, None] * sc, xT.to(ptr.dtype.element_ty),
             mask=valid[None, :] & (c < HD)[:, None])


@triton.jit
def _bias(bias_ptr, h, tq, tk, mask, N_PAD: tl.constexpr, BIAS: tl.constexpr, KEYS_FIRST: tl.constexpr = False):
    """``[rows, cols]`` bias of the pairs (tq, tk) of head ``h`` (``[keys, queries]`` with
    ``KEYS_FIRST``, the backward's orientation). ``BIAS = (0,)``: ``bias_ptr`` is the
    dense ``[NH, N_PAD, N_PAD]`` tile of :func:`dense_bias` (an affine read; padded rows and
    columns hold row 0 of the table). ``BIAS = (1, NH, WH, WW,
    TSD, TSH, T0, N)``: ``bias_ptr`` is the contiguous ``[T, NH]`` table itself, gathered per pair
    (row ``lin_q - lin_k + T0``, ``lin = d·TSD + h·TSH + w``). ``mask`` covers the keys only:
    padded query rows (``tq >= N``, never stored) read row 0's pairs, never past the table."""
    if BIAS[0] == 0:
        if KEYS_FIRST:
            return tl.load(bias_ptr + (h * N_PAD + tq[None, :]) * N_PAD + tk[:, None], mask=mask, other=0.0)
        else:
            return tl.load(bias_ptr + (h * N_PAD + tq[:, None]) * N_PAD + tk[None, :], mask=mask, other=0.0)
    else:
        tq = tl.where(tq < BIAS[7], tq, 0)
        lq = (tq // (BIAS[2] * BIAS[3])) * BIAS[4] + ((tq // BIAS[3]) % BIAS[2]) * BIAS[5] + tq % BIAS[3]
        lk = (tk // (BIAS[2] * BIAS[3])) * BIAS[4] + ((tk // BIAS[3]) % BIAS[2]) * BIAS[5] + tk % BIAS[3]
        if KEYS_FIRST:
            return tl.load(bias_ptr + (lq[None, :] - lk[:, None] + BIAS[6]) * BIAS[1] + h, mask=mask, other=0.0)
        else:
            return tl.load(bias_ptr + (lq[:, None] - lk[None, :] + BIAS[6]) * BIAS[1] + h, mask=mask, other=0.0)


@triton.jit
def _probs(a, b, bias_ptr, h, qkey, qlin, qvalid, kkey, klin, scale, N_PAD: tl.constexpr, BIAS: tl.constexpr,
           PREC: tl.constexpr, KEYS_FIRST: tl.constexpr = False):
    """Softmax rows ``P`` ``[BM, BLOCK]`` (fp32) of ``scale·q kᵀ + B`` with the hard masks, from
    ``a = q`` ``[BM, HDP]`` and ``b = kᵀ`` ``[HDP, BLOCK]``; a row with no admissible key is all zeros.
    With ``KEYS_FIRST``, ``Pᵀ`` ``[BLOCK, BM]`` from ``a = k`` and ``b = qᵀ``: the backward's
    orientation, so that its products ``Pᵀ·dO``, ``dSᵀ·Q`` and ``Kᵀ·dSᵀ`` take the dot results as
    they come. (A dot result transposed and fed to another dot is what Triton 3.4-3.6 miscompiles
    on Hopper for 16-bit operands: flash-linear-attention #826 saw wrong gradients, triton-lang/
    triton #11366 an illegal shared-memory read.)"""
    AX: tl.constexpr = 0 if KEYS_FIRST else 1  # the keys' axis
    if KEYS_FIRST:
        allowed = (kkey[:, None] == qkey[None, :]) & qvalid[None, :]
    else:
        allowed = (qkey[:, None] == kkey[None, :]) & qvalid[:, None]
    s = _mm(a, b, PREC)
    bias = _bias(bias_ptr, h, qlin, klin, allowed, N_PAD, BIAS, KEYS_FIRST)
    s = (s * scale + bias.to(tl.float32)) * 1.4426950408889634
    s = tl.where(allowed, s, float("-inf"))
    m = tl.max(s, AX)
    m = tl.where(m == float("-inf"), 0.0, m)
    p = tl.exp2(s - tl.expand_dims(m, AX))
    l = tl.sum(p, AX)
    inv = tl.where(l > 0.0, 1.0 / tl.where(l > 0.0, l, 1.0), 0.0)
    return p * tl.expand_dims(inv, AX)


@triton.jit
def _online_step(qt, kT, vt, bias_ptr, h, qkey, qlin, qvalid, kkey, klin, scale, m, l, acc,
                 N_PAD: tl.constexpr, BIAS: tl.constexpr, PREC: tl.constexpr):
    """One key chunk of the forward's online softmax (FlashAttention's recurrence, base 2):
    running row max ``m``, row sum ``l`` and unnormalised output ``acc`` ``[BM, HDP]`` (fp32);
    ``kT`` is the chunk's keys transposed, ``[HDP, BN]``. A row whose keys so far are all masked
    keeps ``m = -inf``, ``l = 0``, ``acc = 0``."""
    allowed = qkey[:, None] == kkey[None, :]  # invalid keys carry key -1; invalid query rows are never stored
    s = _mm(qt, kT, PREC)
    bias = _bias(bias_ptr, h, qlin, klin, allowed, N_PAD, BIAS)
    s = (s * scale + bias.to(tl.float32)) * 1.4426950408889634
    s = tl.where(allowed, s, float("-inf"))
    m_new = tl.maximum(m, tl.max(s, 1))
    m_use = tl.where(m_new == float("-inf"), 0.0, m_new)
    alpha = tl.exp2(m - m_use)
    p = tl.exp2(s - m_use[:, None])
    l = l * alpha + tl.sum(p, 1)
    acc = acc * alpha[:, None] + _mm(p.to(vt.dtype), vt, PREC)
    return m_new, l, acc


@triton.jit
def _finish(acc, l):
    """``acc / l`` per row; rows without an admissible key give zeros."""
    inv = tl.where(l > 0.0, 1.0 / tl.where(l > 0.0, l, 1.0), 0.0)
    return acc * inv[:, None]


# run-time geometry (the window shape, the shift, the index width and the bias layout are constexpr)
_GEOM = ["n_windows", "nw_batch", "nw_hw", "nw_w", "D", "H", "W", "DP", "HP", "WP", "scale"]
_NOSPEC_FWD = _GEOM + [f"s{t}{a}" for t in "qkvo" for a in "bdhw"]
_NOSPEC_BWD = _GEOM + [f"s{t}{a}" for t in "qkvgx" for a in "bdhw"]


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


# ----------------------------------------------------------------------------------------------
# host side


# The backward's bias-gradient partials (fp32 [programs, NH, BLOCK, BLOCK], summed once after the
# kernel): their size bounds the number of backward programs. 64 MB is read once by the sum
# (~25 us at 3 TB/s) and is transient.
_BWD_PARTIAL_BYTES = 64 << 20


def _next_pow2(n: int) -> int:
    return 1 << max(0, (int(n) - 1).bit_length())


@functools.lru_cache(maxsize=4)
def _min_dot_k(bits: int) -> int:
    """The smallest inner size ``K`` of ``tl.dot`` on NVIDIA GPUs for inputs of ``bits`` bits, as
    this Triton's compiler states it (``min_dot_size``: 8 for fp32 / tf32 since Triton 3.2, 16 for
    16-bit); 16 where it cannot be read (the variant key ``min_k`` overrides it, e.g. 16 to compare)."""
    try:
        from triton.backends.compiler import GPUTarget
        from triton.backends.nvidia.compiler import min_dot_size

        t = tl.float32 if bits == 32 else tl.bfloat16
        return max(1, int(min_dot_size(GPUTarget("cuda", 90, 32))(t, t)[2]))
    except Exception:  # noqa: BLE001 - another backend or Triton version: the safe padding
        return 16


def _dot_pad(n: int, dtype, min_k: int = 0) -> int:
    """``n`` (a head dim or channel count) padded to a power of two that ``tl.dot`` accepts as K
    for products in ``dtype``: fp32 head dims of 4 take 8 columns, not 16 (half the MMA work and
    half the registers of every q / k / v tile). ``min_k`` (the variant key) overrides the rule.
    Offline (compile_check.py, sm_90a, Triton 3.9, fp32): the 2x7x7 attention block at E = 8
    went from 247 to 167 registers, the forward from 255 to 226; on an H100 (Triton 3.6)
    the shifted DA-MSA1 block took the same time either way (0.332 / 0.330 ms at RDACT stage 3)."""
    return max(int(min_k) or _min_dot_k(32 if dtype == torch.float32 else 16), _next_pow2(n))


def _round_iters(n: int) -> int:
    """The smallest 2^k or 3·2^(k-1) that is ≥ n (1, 2, 3, 4, 6, 8, 12, 16, 24, ...)."""
    p = _next_pow2(n)
    return 3 * p // 4 if p >= 4 and 3 * p // 4 >= n else p


@functools.lru_cache(maxsize=512)
def _plan(size, window, shift, table_window, num_heads, head_dim, dtype, variant=()):
    """Launch constants for one problem (cached: the per-call host cost stays small)."""
    variant = dict(variant)
    d, h, w = size
    wd, wh, ww = window
    n = wd * wh * ww
    n_pad = _next_pow2(n)
    g = max(1, _MIN_BLOCK // n_pad)
    dp, hp, wp = -(-d // wd) * wd, -(-h // wh) * wh, -(-w // ww) * ww
    nwd, nwh, nww = dp // wd, hp // wh, wp // ww
    td, th, tw = table_window
    tsh = 2 * tw - 1
    tsd = (2 * th - 1) * tsh
    t0 = (td - 1) * tsd + (th - 1) * tsh + (tw - 1)
    hdp = _dot_pad(head_dim, dtype, variant.get("min_k", 0))  # tl.dot's smallest K: 8 (fp32), 16 (16-bit)
    block = g * n_pad
    bm = min(block, variant.get("bm") or 32)
    # forward: query chunk and key chunk of the online softmax (registers: a [fwd_bm, bn] score tile)
    fwd_bm = min(block, variant.get("fwd_bm") or 64)
    # the fused attention block holds LayerNorm'd rows and projections too: smaller query chunks
    # (compile_check.py, 2x7x7 windows, E = 8: 40 bytes of spills at 32 rows; a one-off check gave ~300 at 64)
    block_bm = min(block, variant.get("block_bm") or 32)
    bn = min(block, variant.get("bn") or 32)
    # one stage: Triton's default software pipelining of the key loop (3 stages) doubled the live
    # registers (a one-off ptxas check, sm_90a, 2x7x7 windows: 255 and spills at 3 stages, 172 and none at 1)
    fwd_stages = variant.get("fwd_stages") or 1
    num_warps = 4 if block >= 64 else 2
    bwd_warps = variant.get("bwd_warps") or num_warps
    num_warps = variant.get("fwd_warps") or num_warps
    fp32 = variant.get("fp32") or FP32_PRECISION
    # the bias read: "table" (gathered per pair inside the kernel from the L1-resident table) or
    # "dense" (a [NH, N_PAD, N_PAD] tile gathered once per call, read affinely). Offline
    # (compile_check.py --sass [--unroll], shifted 2x7x7 bf16 forward): table 128 registers and
    # 5296 instructions executed per thread, dense 193 and 4456; the GPU sweep decides, until then
    # the table (the design)
    bias = variant.get("bias") or "table"
    if bias not in ("dense", "table"):
        raise ValueError(f"variant bias must be 'dense' or 'table', got {bias!r}")
    # register caps (ptxas --maxrregcount through Triton's maxnreg): occupancy against spills;
    # none by default until a GPU sweep says otherwise (compile_check: the 2x7x7 bf16 forward at
    # 193 registers fits 128 with 36 bytes of spills, or 120 and none at 8 warps)
    fwd_maxnreg = variant.get("fwd_maxnreg") or None
    # the attention block's own warps and register cap (default: the forward's). Nsight
    # Compute: the block at 230-236 registers holds 2 programs of 4 warps per SM (12.5 % occupancy)
    block_warps = variant.get("block_warps") or num_warps
    block_maxnreg = variant.get("block_maxnreg") or fwd_maxnreg
    bwd_maxnreg = variant.get("bwd_maxnreg") or None
    # backward programs per SM (persistent programs, each with a private bias-gradient partial):
    # an earlier version capped the partials at 8 MB and rounded the tiles per program up to a power of two,
    # which left 79-88 programs of 4 warps for 132 SMs on the 2x7x7 cases (its fwd+bwd at 20,000
    # windows, 38.5 ms, was slower than eager's 31.3); now 4 per SM within _BWD_PARTIAL_BYTES
    # (at 255 registers the kernel holds 2 programs per SM). Untimed: the GPU sweep has 1, 2, 8
    bwd_per_sm = variant.get("bwd_per_sm") or 4
    # programs per window tile along the query chunks (forward and attention block) and the heads
    # (forward): 1 keeps a tile's chunks and heads in one program; more give more programs where
    # the windows are few (RDACT stage 3: 576 windows for 132 SMs). Rounded down to a divisor.
    def divisor(k, n):
        k = max(1, min(int(k), n))
        while n % k:
            k -= 1
        return k
    fwd_qsplit = divisor(variant.get("fwd_qsplit") or 1,
                         block // fwd_bm)
    fwd_hsplit = divisor(variant.get("fwd_hsplit") or 1,
                         num_heads)
    # the attention block's keys: "chunk" (each key chunk normalised and projected where it is used,
    # online softmax), "window" (the tile's rows normalised once per program, full-row softmax) or
    # "small" (window for tiles of at most 64 rows: compile_check.py, sm_90a, gave the 8x8 RRT tiles
    # fewer fp32 registers with it, the 2x7x7 tiles 255 and spills)
    # Measured (H100, bench_blocks.py, fp32): "window" took the shifted 2x7x7 DA-MSA1 block from 0.332
    # to 0.201 ms at RDACT stage 3 (D48) and from 0.357 to 0.220 at stage 1, and CostFormer-
    # PatchmatchNet's folded fp32 inference from 40.5 to 38.1 ms; 16-bit is untimed (more registers
    # offline at the 8x8 tiles), so it keeps "chunk"
    block_kv = variant.get("block_kv") or (
        "window" if dtype == torch.float32 else "chunk")
    if block_kv not in ("chunk", "window", "small"):
        raise ValueError(f"variant block_kv must be 'chunk', 'window' or 'small', got {block_kv!r}")
    if block_kv == "small":
        block_kv = "window" if block <= 64 else "chunk"
    block_qsplit = divisor(variant.get("block_qsplit") or 1,
                           block // block_bm)
    # the row-wise kernels (_fwd_rows, _bwd_rows, the attention block's "rows" path): windows per program
    # (G · N_PAD = 128 query rows), persistent programs per SM, warps; "fwd" picks the forward
    # ("tiles": the tensor-core tile kernel above; "rows")
    rows_max = variant.get("rows_block")
    rows_g = max(1, (rows_max or _ROWS) // n_pad)
    rows_per_sm = variant.get("rows_per_sm") or 8
    warps_knob = variant.get("rows_warps")
    rows_warps = warps_knob or max(1, min(4, rows_g * n_pad // 32))
    # the forward's and the block's tiles: G windows of N_PAD rows each (packing the windows end to
    # end, 5 of 98 rows in 512 where one pads to 128, was measured no faster end to end on an H100)
    rows_rs, rows_fwd_g = n_pad, rows_g
    rows_fwd_block = _next_pow2(rows_fwd_g * rows_rs)
    rows_fwd_warps = warps_knob or max(1, min(16, rows_fwd_block // 32))
    # a register cap for the row-wise forward and block (compile_check.py, sm_90a, packed 2x7x7 tiles
    # of 512 rows at 16 warps: 64-128 registers; at 128 one program of 16 warps fills an SM)
    rows_maxnreg = variant.get("rows_maxnreg") or None
    fwd_impl = variant.get("fwd") or "tiles"
    if fwd_impl not in ("tiles", "rows"):
        raise ValueError(f"variant fwd must be 'tiles' or 'rows', got {fwd_impl!r}")
    if head_dim > 16:  # the row-wise kernels hold at most 4 chunks of 4 channels per row
        fwd_impl = "tiles"
    bwd_impl = variant.get("bwd") or "tiles"
    if bwd_impl not in ("tiles", "rows"):
        raise ValueError(f"variant bwd must be 'tiles' or 'rows', got {bwd_impl!r}")
    if head_dim > 16:
        bwd_impl = "tiles"
    block_impl = variant.get("block") or "tiles"
    if block_impl not in ("tiles", "rows"):
        raise ValueError(f"variant block must be 'tiles' or 'rows', got {block_impl!r}")
    if head_dim > 16:
        block_impl = "tiles"
    return dict(
        rows_g=rows_g, rows_per_sm=rows_per_sm, rows_warps=rows_warps, fwd_impl=fwd_impl, block_impl=block_impl,
        rows_rs=rows_rs, rows_fwd_g=rows_fwd_g, rows_fwd_block=rows_fwd_block, rows_fwd_warps=rows_fwd_warps,
        rows_maxnreg=rows_maxnreg,
        bwd_impl=bwd_impl,
        fwd_qsplit=fwd_qsplit, fwd_hsplit=fwd_hsplit, block_qsplit=block_qsplit, block_kv=block_kv,
        n=n, n_pad=n_pad, g=g, padded=(dp, hp, wp), nw=(nwd, nwh, nww), tsd=tsd, tsh=tsh, t0=t0,
        bm=bm, fwd_bm=fwd_bm, block_bm=block_bm, bn=bn, fwd_stages=fwd_stages, hdp=hdp, block=block,
        num_warps=num_warps, bwd_warps=bwd_warps, fwd_maxnreg=fwd_maxnreg, bwd_maxnreg=bwd_maxnreg, bias=bias,
        block_warps=block_warps, block_maxnreg=block_maxnreg,
        bwd_per_sm=bwd_per_sm,
        prec=fp32 if dtype == torch.float32 else "tf32",
    )


def _freeze(variant, device=None):
    """Hashable variant; on the CPU (the interpreter, which pays per op, not per element) the
    default chunks are whole tiles unless the variant says otherwise."""
    v = dict(variant)
    if device is not None and device.type != "cuda":
        for key in ("fwd_bm", "block_bm", "bn"):
            v.setdefault(key, MAX_TOKENS)
    return tuple(sorted(v.items()))


def _num_sms(device: torch.device) -> int:
    if device.type != "cuda":
        return 4
    return _sm_count(device.index if device.index is not None else torch.cuda.current_device())


@functools.lru_cache(maxsize=16)
def _sm_count(index: int) -> int:
    return torch.cuda.get_device_properties(index).multi_processor_count


def _bwd_programs(pl, n_tiles, num_heads, need_dbias, sms):
    """``(tiles per program, programs)`` of the persistent backward; ``sms`` 0 (the interpreter):
    4 programs. Tiles per program are rounded up to 2^k or 3·2^(k-1) (ITERS is constexpr: few
    distinct compiled kernels, and at most 25 % fewer programs than the target, where a power of
    two lost up to half)."""
    if sms <= 0:
        target = 4
    else:
        block = pl["block"]
        budget = max(1, _BWD_PARTIAL_BYTES // (4 * num_heads * block * block)) if need_dbias else n_tiles
        target = max(sms, min(pl["bwd_per_sm"] * sms, budget))
    iters = _round_iters(-(-n_tiles // target))
    return iters, -(-n_tiles // iters)


def _common_args(pl, b, size, window, shift, num_heads, scale, tensors=()):
    """``(n_windows, run-time geometry args, constexpr geometry)`` of one launch; ``I64`` when an
    element offset of one of ``tensors`` may pass 2**31 - 1."""
    d, h, w = size
    nwd, nwh, nww = pl["nw"]
    n_windows = b * nwd * nwh * nww
    dp, hp, wp = pl["padded"]
    if any(not 0 <= int(s) < int(k) for s, k in zip(shift, window)):
        raise ValueError(f"shift {tuple(shift)} must lie in [0, window) per axis, window {tuple(window)}")
    reach = max([sum((n - 1) * st for n, st in zip(t.shape, t.stride())) + 1 for t in tensors if t.numel()] or [0])
    consts = dict(WIN=(pl["n"], int(window[0]), int(window[1]), int(window[2]), int(shift[0]), int(shift[1]),
                       int(shift[2]), reach >= 2 ** 31 - 1))
    return n_windows, [n_windows, nwd * nwh * nww, nwh * nww, nww, d, h, w, dp, hp, wp, float(scale)], consts


@functools.lru_cache(maxsize=256)
def _bias_index(window, table_window, n_pad, device) -> torch.Tensor:
    """``[n_pad, n_pad]`` table rows of every (query, key) pair of a (shrunken) window: the
    relative position ``p_q - p_k`` in the full window's table (eq. 9's B1 / eq. 11's B2); pairs
    with a padding token point at row 0 (their keys are masked in the kernels)."""
    wd, wh, ww = window
    td, th, tw = table_window
    n = wd * wh * ww
    t = torch.arange(n_pad)
    tt = t.clamp(max=n - 1)
    pos = torch.stack([tt // (wh * ww), (tt // ww) % wh, tt % ww], 1)
    rel = pos[:, None, :] - pos[None, :, :] + torch.tensor([td - 1, th - 1, tw - 1])
    idx = (rel[..., 0] * (2 * th - 1) + rel[..., 1]) * (2 * tw - 1) + rel[..., 2]
    idx = torch.where((t[:, None] < n) & (t[None, :] < n), idx, 0)
    return idx.to(device)


def _bias_constexpr(pl, num_heads, window) -> tuple:
    """The kernels' ``BIAS`` constexpr (see :func:`_bias`) for a plan and a (shrunken) window."""
    if pl["bias"] == "table":
        return (1, int(num_heads), int(window[1]), int(window[2]), pl["tsd"], pl["tsh"], pl["t0"], pl["n"])
    return (0,)


def _bias_operand(pl, bias_table, window, table_window):
    """(pointer operand, BIAS constexpr) of the kernels' bias read: the table itself (gathered
    per pair in the kernel) by default, the dense tile with the variant ``bias="dense"``."""
    kind = _bias_constexpr(pl, bias_table.shape[1], window)
    if kind[0] == 1:
        return bias_table.contiguous(), kind
    return dense_bias(bias_table, window, table_window, pl["n_pad"]), kind


def dense_bias(bias_table, window, table_window, n_pad) -> torch.Tensor:
    """``[NH, n_pad, n_pad]`` bias of every pair of a window, gathered from ``bias_table``
    ``[T, NH]`` once per call (one small gather) so that the kernels' bias read is affine in
    (query, key): fewer integer instructions than the per-pair gather, more registers
    (``compile_check.py --sass --unroll``, shifted 2x7x7 bf16 forward: 2280 vs 3527 integer
    instructions executed per thread, 193 vs 128 registers). The index is cached per geometry
    (built on the first call: warm up before a CUDA-graph capture)."""
    idx = _bias_index(tuple(int(x) for x in window), tuple(int(x) for x in table_window), int(n_pad),
                      bias_table.device)
    return bias_table.t()[:, idx]


def forward(q, k, v, bias_table, num_heads, window, shift, table_window, scale, variant=()):
    """``[B, D, H, W, C]`` q, k, v (any strides) → contiguous ``out``; ``window``/``shift`` already shrunk."""
    b, d, h, w, c = q.shape
    hd = c // num_heads
    pl = _plan((d, h, w), tuple(window), tuple(shift), tuple(table_window), num_heads, hd, q.dtype,
               _freeze(variant, q.device))
    out = torch.empty((b, d, h, w, c), dtype=q.dtype, device=q.device)
    if out.numel() == 0:
        return out
    n_windows, args, geom = _common_args(pl, b, (d, h, w), window, shift, num_heads, scale, (q, k, v, out))
    bias_arg, bias_kind = _bias_operand(pl, bias_table, window, table_window)
    if pl["fwd_impl"] == "rows":
        _fwd_rows(pl, q, k, v, out, bias_arg, bias_kind, n_windows, args, geom, num_heads)
        return out
    n_tiles = -(-n_windows // pl["g"])
    _fwd_kernel[(n_tiles, pl["fwd_qsplit"], pl["fwd_hsplit"])](
        q, k, v, out, bias_arg,
        *q.stride(), *k.stride(), *v.stride(), *out.stride(),
        *args, **geom, BIAS=bias_kind,
        NH=num_heads, HD=hd, HDP=pl["hdp"], N_PAD=pl["n_pad"], G=pl["g"], BM=pl["fwd_bm"], BN=pl["bn"],
        PREC=pl["prec"], QS=pl["fwd_qsplit"], HS=pl["fwd_hsplit"], num_warps=pl["num_warps"],
        num_stages=pl["fwd_stages"], maxnreg=pl["fwd_maxnreg"],
    )
    return out


def backward(grad_out, q, k, v, bias_table, num_heads, window, shift, table_window, scale, need_dbias=True,
             variant=()):
    """Gradients ``(dq, dk, dv, dtable)`` of :func:`forward`; ``dtable`` is zeros without ``need_dbias``."""
    b, d, h, w, c = q.shape
    hd = c // num_heads
    pl = _plan((d, h, w), tuple(window), tuple(shift), tuple(table_window), num_heads, hd, q.dtype, _freeze(variant))
    dq = torch.empty((b, d, h, w, c), dtype=q.dtype, device=q.device)
    dk = torch.empty_like(dq)
    dv = torch.empty_like(dq)
    dtable = torch.zeros(bias_table.shape, dtype=bias_table.dtype, device=bias_table.device)
    if dq.numel() == 0:
        return dq, dk, dv, dtable
    n_windows, args, geom = _common_args(pl, b, (d, h, w), window, shift, num_heads, scale,
                                         (q, k, v, grad_out, dq))
    bias_arg, bias_kind = _bias_operand(pl, bias_table, window, table_window)
    if pl["bwd_impl"] == "rows":
        part, g = _bwd_rows(pl, q, k, v, grad_out, dq, dk, dv, bias_arg, bias_kind, n_windows, args, geom, num_heads,
                            need_dbias)
        if need_dbias:  # the row-wise partial is [query, key]
            _table_grad(part.sum(0, keepdim=True).transpose(-1, -2).contiguous(), dtable, pl, g, window, table_window)
        return dq, dk, dv, dtable
    n_tiles = -(-n_windows // pl["g"])
    block = pl["block"]
    sms = _num_sms(q.device) if q.device.type == "cuda" else 0
    iters, n_prog = _bwd_programs(pl, n_tiles, num_heads, need_dbias, sms)
    part = torch.empty((n_prog, num_heads, block, block) if need_dbias else (1,), dtype=torch.float32, device=q.device)
    dx = dq.stride()
    _bwd_kernel[(n_prog,)](
        q, k, v, grad_out, bias_arg, dq, dk, dv, part,
        *q.stride(), *k.stride(), *v.stride(), *grad_out.stride(), *dx,
        *args, **geom, BIAS=bias_kind,
        NH=num_heads, HD=hd, HDP=pl["hdp"], N_PAD=pl["n_pad"], G=pl["g"], BM=pl["bm"], PREC=pl["prec"],
        DBIAS=bool(need_dbias), ITERS=iters, num_warps=pl["bwd_warps"], maxnreg=pl["bwd_maxnreg"],
    )
    if need_dbias:
        # Sum the programs' partials first: one coalesced, deterministic reduction over the
        # programs (torch.sum uses no atomics), so the table kernel gathers from one [BLOCK, BLOCK]
        # per head instead of n_prog of them (it read every partial once per table row).
        _table_grad(part.sum(0, keepdim=True), dtable, pl, pl["g"], window, table_window)
    return dq, dk, dv, dtable


def _table_grad(part, dtable, pl, g, window, table_window):
    """``dtable`` ``[T, NH]`` from the summed partial ``[1, NH, BLOCK, BLOCK]`` ([key, query]) of G-window tiles."""
    td, th, tw = table_window
    num_heads = dtable.shape[1]
    block = g * pl["n_pad"]
    n_rows = dtable.shape[0]
    bt = _dbias_rows_per_program(n_rows, block)
    _dbias_kernel[(-(-n_rows // bt), num_heads)](
        part, dtable, *dtable.stride(), n_rows, pl["n"], *window,
        pl["tsd"], pl["tsh"], td - 1, th - 1, tw - 1,
        NH=num_heads, G=g, N_PAD=pl["n_pad"], BT=bt,
        num_warps=_dbias_warps(bt, block),
    )


def _dbias_rows_per_program(n_rows: int, block: int) -> int:
    """Table rows ``BT`` per program of :func:`_dbias_kernel`: a ``[BT, BLOCK]`` gather of at most
    2048 values. On an H100 one row per program took 3.5 us over 507 programs, bound by
    their start-up; under the interpreter each program costs tens of milliseconds, and 507 of them
    per head per backward made this kernel 80 % of the interpreted whole-model check (245 s → 61 s
    with BT = 16)."""
    return max(1, min(_next_pow2(n_rows), 2048 // block))


def _dbias_warps(bt: int, block: int) -> int:
    """Warps of a :func:`_dbias_kernel` program gathering ``bt × block`` values."""
    return 4 if bt * block >= 64 else 1


# ----------------------------------------------------------------------------------------------
# Row-wise forward ("rows"): one query row per thread, the window's keys walked one at a time on
# the CUDA cores. At head dims of 4-16 a tensor-core tile is mostly padding (a 2x7x7 window's 98
# tokens fill 128 rows, its head dim of 4 a K of 8 or 16) and each tl.dot pays a round trip through
# shared memory and a barrier; from Nsight Compute figures on an H100, the tile forward issues roughly 140 instructions
# per score at 12.5 % occupancy (190 registers). Here a score costs its HD multiply-adds, one bias
# load and the online-softmax update, only real keys are visited (N, not N_PAD), and a thread holds
# its query, its output accumulator and three running scalars.
#
# The program's tile of G windows is first staged: its keys and values (all heads) and a key tag
# (shift region, -1 for padding) are copied to a program-private scratch slot, so that the key loop
# reads them at affine addresses; a barrier (bar.sync: global writes of the CTA become visible to
# it) separates the copy from the loop and the loop from the next tile's copy. Programs are
# persistent (``P`` slots, tiles ``pid, pid + P, ...``), so the scratch is ``P × BLOCK × C``.

_ROWS = 128  # query rows per program of the row-wise kernels: G = max(1, _ROWS // N_PAD) windows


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
    added into the program's partial ``part[h]`` ``[BLOCK (query), BLOCK (key)]``: each element
    belongs to one thread of one program, so the read-add-write needs no atomics."""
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
                if DBIAS:
                    pp = part + (h * BLOCK + qrow) * BLOCK + r
                    tl.store(pp, tl.load(pp) + ds)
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
    _fwd_rows_kernel[(n_prog,)](
        q, k, v, out, bias_arg, ks, vs, tags,
        *q.stride(), *k.stride(), *v.stride(), *out.stride(),
        *args, n_tiles, **geom, BIAS=bias_kind,
        NH=num_heads, HD=hd, CW=_rows_chunk_width(hd), C=c, CP=_next_pow2(c), N_PAD=pl["n_pad"], G=g,
        RS=pl["rows_rs"], BLOCK=block, num_warps=pl["rows_fwd_warps"], num_stages=1, maxnreg=pl["rows_maxnreg"],
    )


def _bwd_rows(pl, q, k, v, grad_out, dq, dk, dv, bias_arg, bias_kind, n_windows, args, geom, num_heads, need_dbias):
    """Launch :func:`_bwd_rows_kernel` for :func:`backward`; returns ``(partial, G)``. The bias
    gradient: each program adds ``dS`` of its tiles into its own ``[NH, BLOCK, BLOCK]`` partial
    ([query, key]; no atomics), the programs capped so that the partials stay within
    ``_BWD_PARTIAL_BYTES``; the caller sums them and gathers the table rows: deterministic."""
    q, k, v, grad_out = (_channels_contiguous(t) for t in (q, k, v, grad_out))
    c = q.shape[-1]
    hd = c // num_heads
    g, block, n_tiles, n_prog = _rows_grid(pl, n_windows, q.device)
    if need_dbias:
        n_prog = max(1, min(n_prog, _BWD_PARTIAL_BYTES // (4 * num_heads * block * block)))
    part = torch.zeros((n_prog, num_heads, block, block) if need_dbias else (1,), dtype=torch.float32, device=q.device)
    scr = torch.empty((n_prog, 4, block, c), dtype=torch.float32, device=q.device)
    tags = torch.empty((n_prog, 2, block), dtype=torch.int32, device=q.device)
    stat = torch.empty((n_prog, 2 * num_heads, block), dtype=torch.float32, device=q.device)
    _bwd_rows_kernel[(n_prog,)](
        q, k, v, grad_out, bias_arg, dq, dk, dv, part, scr, tags, stat,
        *q.stride(), *k.stride(), *v.stride(), *grad_out.stride(), *dq.stride(),
        *args, n_tiles, **geom, BIAS=bias_kind,
        NH=num_heads, HD=hd, CW=_rows_chunk_width(hd), C=c, CP=_next_pow2(c), N_PAD=pl["n_pad"], G=g,
        DBIAS=bool(need_dbias), num_warps=pl["rows_warps"], num_stages=1,
    )
    return part, g


# ----------------------------------------------------------------------------------------------
# Fused inference blocks: the layer around the attention (issue 5, "go further where it pays").
# At E = 4..64 a token's channels fit in registers, so a whole sub-layer is one pass over memory:
#   attention block  out = [res +] proj(window_attention(qkv(LN(x))))   (DA-MSA2, DA-MSA1, RRT MSA)
#   MLP block        out = x + fc2(gelu(fc1(LN(x))))
# Forward only (no autograd): the op layer uses them when no gradient is needed.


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
                      PREC: tl.constexpr):
    """``out = x + fc2(gelu(fc1(LN(x))))`` on BM rows of a contiguous ``[M, C]`` token matrix (exact GELU)."""
    rows = tl.program_id(0) * BM + tl.arange(0, BM)
    valid = rows < M
    off = rows.to(tl.int64) * C
    x = _load_rows(x_ptr, off, 1, valid, C, CP)
    xn = _layer_norm_rows(x, lnw_ptr, lnb_ptr, eps, C, CP).to(w1_ptr.dtype.element_ty)
    hid = _mm(xn, _weight_t(w1_ptr, 0, HID, HIDP, C, CP), PREC) + _vec(b1_ptr, 0, HID, HIDP)[None, :]
    hid = 0.5 * hid * (1.0 + tl.erf(hid * 0.7071067811865476))
    y = _mm(hid.to(w2_ptr.dtype.element_ty), _weight_t(w2_ptr, 0, C, CP, HID, HIDP), PREC)
    y += _vec(b2_ptr, 0, C, CP)[None, :] + x
    cc = tl.arange(0, CP)
    tl.store(o_ptr + off[:, None] + cc[None, :], y.to(o_ptr.dtype.element_ty), mask=valid[:, None] & (cc < C)[None, :])


def attention_block_forward(x, residual, ln_weight, ln_bias, eps, qkv_weight, qkv_bias, proj_weight, proj_bias,
                            bias_table, num_heads, window, shift, table_window, scale, out_dtype, variant=()):
    """``[B, D, H, W, C]`` x (channel stride 1) → contiguous ``[B, D, H, W, C]`` of ``out_dtype``;
    the weights' dtype is the products' dtype; ``window``/``shift`` already shrunk."""
    b, d, h, w, c = x.shape
    hd = c // num_heads
    pl = _plan((d, h, w), tuple(window), tuple(shift), tuple(table_window), num_heads, hd, qkv_weight.dtype,
               _freeze(variant, x.device))
    out = torch.empty((b, d, h, w, c), dtype=out_dtype, device=x.device)
    if out.numel() == 0:
        return out
    res = residual if residual is not None else x
    n_windows, args, geom = _common_args(pl, b, (d, h, w), window, shift, num_heads, scale, (x, res, out))
    bias_arg, bias_kind = _bias_operand(pl, bias_table, window, table_window)
    if pl["block_impl"] == "rows":
        g, block, n_tiles, n_prog = _rows_grid(pl, n_windows, x.device, forward=True)
        scr = torch.empty((n_prog, 4, block, c), dtype=torch.float32, device=x.device)
        tags = torch.empty((n_prog, block), dtype=torch.int32, device=x.device)
        _attn_block_rows_kernel[(n_prog,)](
            x, res, out, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight, proj_bias, bias_arg, scr, tags,
            *x.stride()[:4], *res.stride()[:4], *args, float(eps), n_tiles, **geom, BIAS=bias_kind,
            NH=num_heads, HD=hd, HDP=pl["hdp"], CW=_rows_chunk_width(hd), C=c,
            CP=_dot_pad(c, qkv_weight.dtype, dict(variant).get("min_k", 0)),
            N_PAD=pl["n_pad"], G=g, RS=pl["rows_rs"], BLOCK=block, PREC=pl["prec"], HAS_RES=residual is not None,
            num_warps=pl["rows_fwd_warps"], num_stages=1, maxnreg=pl["rows_maxnreg"],
        )
        return out
    if x.device.type == "cuda" and pl["block_warps"] >= 8 and pl["block_bm"] >= 64:
        # a fault of the block sweep (H100, Triton 3.6): the tile block at 8 warps and
        # 64-row query chunks stopped with an illegal address at RDACT stage 1 (fp32, shifted 2x7x7, E 4); each
        # knob alone ran clean
        raise ValueError(f"the attention block's tile kernel at {pl['block_warps']} warps with {pl['block_bm']}-row "
                         "query chunks faulted on the H100 (Triton 3.6); use fewer warps or smaller chunks")
    n_tiles = -(-n_windows // pl["g"])
    _attn_block_kernel[(n_tiles, pl["block_qsplit"])](
        x, res, out, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight, proj_bias,
        bias_arg,
        *x.stride()[:4], *res.stride()[:4],
        *args, float(eps), **geom, BIAS=bias_kind,
        NH=num_heads, HD=hd, HDP=pl["hdp"], C=c, CP=_dot_pad(c, qkv_weight.dtype, dict(variant).get("min_k", 0)),
        N_PAD=pl["n_pad"], G=pl["g"],
        BM=pl["block_bm"], BN=pl["bn"], PREC=pl["prec"], HAS_RES=residual is not None, QS=pl["block_qsplit"],
        KVW=pl["block_kv"] == "window", num_warps=pl["block_warps"],
        num_stages=pl["fwd_stages"], maxnreg=pl["block_maxnreg"],
    )
    return out


def mlp_block_forward(x, ln_weight, ln_bias, eps, fc1_weight, fc1_bias, fc2_weight, fc2_bias, out_dtype):
    """Contiguous ``[..., C]`` x → ``x + fc2(gelu(fc1(LN(x))))`` of ``out_dtype``."""
    c = x.shape[-1]
    hid = fc1_weight.shape[0]
    out = torch.empty(x.shape, dtype=out_dtype, device=x.device)
    m = x.numel() // c if c else 0
    if m == 0:
        return out
    hidp = _dot_pad(hid, fc1_weight.dtype)
    # no spills (ptxas -v, sm_90a): 32 rows up to a hidden size of 64, 16 rows above, 8 warps at 256
    bm = 32 if hidp <= 64 else 16
    warps = 8 if hidp >= 256 else 4
    if x.device.type != "cuda":  # the interpreter runs a program at a time: fewer, bigger ones
        bm = 256
    prec = FP32_PRECISION if fc1_weight.dtype == torch.float32 else "tf32"
    _mlp_block_kernel[(-(-m // bm),)](
        x, out, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias, m, float(eps),
        C=c, CP=_dot_pad(c, fc1_weight.dtype), HID=hid, HIDP=hidp, BM=bm, PREC=prec, num_warps=warps,
    )
    return out


# the pixel and channel strides are specialised (a stride of 1 becomes a constant), so that with the
# per-batch grid the compiler sees which axis of a tile is contiguous and reads / writes along it
@triton.jit(do_not_specialize=["M", "P", "sxb", "sob", "eps"])
def _linear_norm_kernel(x_ptr, o_ptr, res_ptr, w_ptr, b_ptr, lnw_ptr, lnb_ptr, M, P, sxb, sxp, sxk, sob, sop, son, eps,
                        K: tl.constexpr, KP: tl.constexpr, N: tl.constexpr, NP: tl.constexpr, BM: tl.constexpr,
                        NORM_IN: tl.constexpr, HAS_RES: tl.constexpr, PREC: tl.constexpr,
                        PER_BATCH: tl.constexpr = False):
    """A plug-in's embedding or re-embedding on BM token rows: ``LN(x Wᵀ + b)`` (NORM_IN False) or
    ``[res +] LN(x) Wᵀ + b`` (NORM_IN True). Row ``m`` is (``m // P``, ``m % P``) with strides
    (``sxb``, ``sxp``) and channel stride ``sxk`` (so a ``[B, D, H, W]`` cost read as ``[B·H·W, D]``
    needs no copy); the output (and residual) use (``sob``, ``sop``, ``son``). Flat grid: program
    ``i`` takes rows ``i·BM …``; PER_BATCH: program ``(i, b)`` takes pixels ``i·BM …`` of batch
    entry ``b`` (affine in the program's pixels, so a pixel stride of 1 is seen as contiguous)."""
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
    if NORM_IN:
        x = _layer_norm_rows(x, lnw_ptr, lnb_ptr, eps, K, KP)
    y = _mm(x.to(w_ptr.dtype.element_ty), _weight_t(w_ptr, 0, N, NP, K, KP), PREC) + _vec(b_ptr, 0, N, NP)[None, :]
    if not NORM_IN:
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
    n, k = weight.shape
    b, g, d, h, w = cost.shape
    ph, pw = patch
    if h % ph or w % pw:
        raise ValueError(f"the cost's H x W {h} x {w} must be multiples of the patch {ph} x {pw}")
    hq, wq = h // ph, w // pw
    m = b * d * hq * wq
    if (g * ph * pw) != (n if norm_input else k):
        raise ValueError(f"weight {tuple(weight.shape)} does not match G·PH·PW = {g * ph * pw}")
    if m == 0:
        return out
    strides = cost.stride() if not norm_input else out.stride()
    if norm_input and any(so != sc for so, sc, size in zip(out.stride(), cost.stride(), cost.shape) if size > 1):
        raise ValueError("the head's output and the cost must share their strides")
    kp, np_ = _dot_pad(k, weight.dtype), _dot_pad(n, weight.dtype)
    if any(v & (v - 1) for v in (g, ph, pw)) or (k if not norm_input else n) != (kp if not norm_input else np_):
        raise ValueError(f"G, PH and PW must be powers of two with G·PH·PW a dot size, got {g}, {ph}, {pw}")
    bm = _linear_norm_rows(kp, np_, patch_head=bool(norm_input))
    warps = 4
    if x.device.type != "cuda":  # the interpreter runs a program at a time: fewer, bigger ones
        bm = 256
    prec = FP32_PRECISION if weight.dtype == torch.float32 else "tf32"
    _patch_linear_norm_kernel[(-(-m // bm),)](
        x, out, cost, weight, bias, ln_weight, ln_bias, m, d, hq, wq, *strides, float(eps),
        G=g, PH=ph, PW=pw, K=k, KP=kp, N=n, NP=np_, BM=bm, NORM_IN=bool(norm_input), PREC=prec,
        I64=max(sum((s - 1) * st for s, st in zip(t.shape, t.stride())) + 1 for t in (x, out, cost)) >= 2 ** 31 - 1,
        num_warps=warps,
    )
    return out


def linear_norm_forward(x, rows_per_batch, x_strides, out, out_strides, weight, bias, ln_weight, ln_bias, eps,
                        norm_input, residual=None):
    """Launch :func:`_linear_norm_kernel` over ``M = out rows``; ``x_strides`` / ``out_strides`` are
    ``(batch, pixel, channel)`` element strides, ``rows_per_batch`` the pixels per batch entry."""
    n, k = weight.shape
    m = x.numel() // k if k else 0
    if m == 0:
        return out
    kp, np_ = _dot_pad(k, weight.dtype), _dot_pad(n, weight.dtype)
    bm = _linear_norm_rows(kp, np_)
    warps = 4
    if x.device.type != "cuda":  # the interpreter runs a program at a time: fewer, bigger ones
        bm = 256
    prec = FP32_PRECISION if weight.dtype == torch.float32 else "tf32"
    batches = m // rows_per_batch
    per_batch = batches <= LN_GRID_BATCHES  # programs over each batch entry's pixels (measured); else over all rows
    grid = (-(-rows_per_batch // bm), batches) if per_batch else (-(-m // bm),)
    _linear_norm_kernel[grid](
        x, out, residual if residual is not None else out, weight, bias, ln_weight, ln_bias, m, rows_per_batch,
        *x_strides, *out_strides, float(eps),
        K=k, KP=kp, N=n, NP=np_, BM=bm, NORM_IN=bool(norm_input), HAS_RES=residual is not None, PREC=prec,
        PER_BATCH=per_batch, num_warps=warps,
    )
    return out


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
