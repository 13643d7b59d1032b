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
  (``benchmarks/compile_check.py``, sm_90a) and ran 200-400x above the memory floor on the H100.
  The present forward uses 115-193 registers there, no spills;
* every product is a ``tl.dot`` with the head dim zero-padded to ``tl.dot``'s smallest K (8 for
  fp32, 16 for 16-bit inputs: :func:`common._dot_pad`): fp32 inputs use ``tf32x3`` (three tf32 products, fp32-level accuracy) by default,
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
The tile kernels use no atomics.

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
owns, by relaxed atomic adds that nothing waits on: one writer per element, so the same sum on
every run).

The modules, one kernel family each: :mod:`.common` (tile geometry, products, bias, online softmax;
the launch plan), :mod:`.tiles` (tile forward / backward), :mod:`.rows` (row-wise forward /
backward), :mod:`.attention` (the op's launchers), :mod:`.blocks` (the fused attention and MLP
blocks), :mod:`.linear_norm` (the embeddings and heads). Launch choices come from the op layer
(``costformer/ops/launch_defaults.py``, the measured tables) as the plan's ``variant``.
"""
from __future__ import annotations

from .common import (  # noqa: F401
    BWD_MAX_TILE, FP32_PRECISION, MAX_TOKENS, _BWD_PARTIAL_BYTES, _GEOM, _MIN_BLOCK, _NOSPEC_BWD, _NOSPEC_FWD, _ROWS,
    _bias, _bias_constexpr, _bias_index, _bias_operand, _bwd_programs, _common_args, _dot_pad, _finish, _freeze,
    _load_heads, _min_dot_k, _mm, _next_pow2, _num_sms, _online_step, _plan, _probs, _roll_axis, _round_iters,
    _sm_count, _store_heads, _store_heads_t, _tokens, bwd_fits, bwd_grid, bwd_pads, dense_bias,
)
from .tiles import (  # noqa: F401
    _bwd_kernel, _dbias_kernel, _fwd_kernel, is_interpreted,
)
from .rows import (  # noqa: F401
    ROWS_HEAD_DIM_MAX, _bwd_rows, _bwd_rows_kernel, _channels_contiguous, _fwd_rows, _fwd_rows_kernel,
    _rows_bwd_keys, _rows_bwd_queries, _rows_chunk, _rows_chunk_put, _rows_chunk_width, _rows_chunks, _rows_dot,
    _rows_grid, _rows_head, _rows_key, _rows_lin, _rows_load, _rows_logit, _rows_normalised_put, _rows_online,
    _rows_put, _rows_put_chunks, _rows_stage, _rows_tlin, _rows_tokens, _rows_window_base,
)
from .attention import (  # noqa: F401
    _dbias_rows_per_program, _dbias_warps, _table_grad, backward, forward,
)
from .blocks import (  # noqa: F401
    _attn_block_kernel, _attn_block_rows_kernel, _head_keys_t, _head_proj, _layer_norm_rows, _load_rows,
    _mlp_block_bwd_kernel, _mlp_block_kernel, _vec, _weight_cols_t, _weight_t, attention_block_forward,
    attention_block_runner, mlp_block_backward, mlp_block_forward, mlp_block_runner,
)
from .linear_norm import (  # noqa: F401
    LN_GRID_BATCHES, LN_PATCH_HEAD_ROWS, LN_ROWS, _linear_norm_kernel, _linear_norm_rows, _norm_linear_bwd_kernel,
    _patch_linear_norm_kernel, _patch_offsets, linear_norm_forward, linear_norm_runner, norm_linear_backward,
    patch_linear_norm_forward, patch_linear_norm_runner,
)
