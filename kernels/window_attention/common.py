"""What every window-attention kernel shares: the tile geometry (rows to tokens through the shift and
padding), the products, the bias read and the online softmax (Triton helpers), and the host's launch
plan of one problem (:func:`_plan`, cached per shape and variant) with the arguments it passes."""
from __future__ import annotations

import functools

import torch
import triton
import triton.language as tl


MAX_TOKENS = 128


_MIN_BLOCK = 32


# fp32 products on the tensor cores: "tf32x3" (three tf32 products: fp32 accuracy); the variant key
# ``fp32`` takes "tf32" or "ieee" for comparisons
FP32_PRECISION = "tf32x3"

# a torch dtype as the kernels' ``WDT`` constexpr (the products' dtype where the weights come in another)
TL_DTYPES = {torch.float32: tl.float32, torch.bfloat16: tl.bfloat16, torch.float16: tl.float16}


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


# The backward's bias-gradient partials (fp32 [programs, NH, BLOCK, BLOCK], summed once after the
# kernel): their size bounds the number of backward programs. 64 MB is read once by the sum
# (~25 us at 3 TB/s) and is transient.
_BWD_PARTIAL_BYTES = 64 << 20


def _next_pow2(n: int) -> int:
    return 1 << max(0, (int(n) - 1).bit_length())


BWD_MAX_TILE = 4096  # padded elements of the weight gradient a program of a fused backward holds in registers


def bwd_pads(*sizes: int) -> tuple:
    """The fused backwards' padded sizes: powers of two, at least 16 (their weight gradients'
    products ``dyᵀ·a`` put an output size on a dot's M side)."""
    return tuple(max(16, _next_pow2(n)) for n in sizes)


def bwd_fits(rows: int, cols: int) -> bool:
    """Whether a ``[rows, cols]`` weight's gradient, padded, fits a fused backward's program."""
    rp, cp = bwd_pads(rows, cols)
    return rp * cp <= BWD_MAX_TILE


def bwd_grid(m: int, wide: int, device: torch.device, programs: int = 0) -> tuple:
    """``(BM, blocks, programs)`` of a fused backward over ``m`` rows: blocks of 32 rows (16 where
    the padded wide side passes 64), walked by persistent programs, two per SM on a GPU (``programs``
    overrides; three interpreted), never more programs than blocks."""
    bm = 32 if wide <= 64 else 16
    n_blocks = -(-m // bm)
    if not programs:
        programs = 2 * _num_sms(device) if device.type == "cuda" else 3
    return bm, n_blocks, max(1, min(programs, n_blocks))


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


_ROWS = 128  # query rows per program of the row-wise kernels: G = max(1, _ROWS // N_PAD) windows
