"""Which window-attention kernel the fused ops launch, per window shape, from the H100 measurements.

``kernels/window_attention/`` has two families: the tile kernels (tensor-core products over
padded window tiles; the kernels' own default) and the row-wise kernels (one query per thread,
the keys walked on the CUDA cores). Neither wins everywhere. The kernel sweep on an H100
(``benchmarks/results/window_attention_rows_NVIDIA_H100_80GB_HBM3.json`` and the sweep's console
rows for RDACT stage 3, DA-MSA2 and the RRT's E64; the row-wise variants against the tile
kernels' default launch; ranges over fp32 and bf16, pairs fp32 / bf16):

==========================================  ================  ================
window (heads x head dim)                    row-wise forward  row-wise backward
==========================================  ================  ================
RDACT DA-MSA1, 2x7x7 (2 x 4), stages 1, 3    2.8-6.1x faster   1.4-2.0x faster
RDACT DA-MSA2, 2x1x1 (2 x 4), stage 1        4.7-5.3x faster   1.04x / 0.72x
20,000 windows of 2x7x7 (1 x 8)              2.0-3.0x faster   1.2-1.5x faster
RRT, 1x8x8 (E = 8)                           1.08x / 0.75x     0.70x / 0.46x
==========================================  ================  ================

So the row-wise forward (and the row-wise fused attention block, its inference twin) is the
default for windows with depth (``wd > 1``: RDACT's two attentions) and the row-wise backward for
windows with depth *and* extent (``wd > 1`` and ``wh·ww > 1``: DA-MSA1); the RRT's flat windows
and DA-MSA2's backward keep the tile kernels, and so does every head dim above 16 (the row-wise
kernels hold at most 16 channels a row; at head dim 32 the tile kernels read the bias as a dense
tile, :func:`dense_bias`). End to end (``bench_e2e.py``, H100, graphed fp32
CostFormer-PatchmatchNet at 1152x864) the row-wise kernels on every layer took 19.7 ms against the
tile kernels' 22.2 (two H100 machines, whose PatchmatchNet times agreed within 0.3 %); per-layer
block times are not measured yet (``bench_blocks.py --variants``).

The same rule runs on the CPU (Triton's interpreter), so a whole model run there takes the GPU's
kernels (the test suite's per-op interpreter tests pin the tile kernels, which they are sized for,
and test the row-wise ones at smaller shapes: the interpreter walks their keys one at a time).

A measured block launch table entry (``block_launch_table.py``) wins over the rule for the fused
attention block. The rule costs a few comparisons a call: the ops' host cost matters where the
kernels take tens of µs.
"""
from __future__ import annotations

from typing import Sequence

ROWS_MAX_HEAD_DIM = 16  # the row-wise kernels hold at most 4 chunks of 4 channels per row


def rows_forward(window: Sequence[int], head_dim: int) -> bool:
    """Whether the row-wise forward is the measured choice for a (shrunken) ``window``."""
    return window[0] > 1 and head_dim <= ROWS_MAX_HEAD_DIM


def rows_backward(window: Sequence[int], head_dim: int) -> bool:
    """Whether the row-wise backward is the measured choice for a (shrunken) ``window``."""
    return window[0] > 1 and window[1] * window[2] > 1 and head_dim <= ROWS_MAX_HEAD_DIM


def dense_bias(head_dim: int) -> bool:
    """Whether the tile kernels read the bias as a dense per-call tile (``bias="dense"``) rather than
    gathering it from the table per pair: measured faster only at head dim 32 (20,000 windows of
    2x7x7, 2 heads: forward 1.37x / 1.69x, backward 1.81x / 1.61x, fp32 / bf16); at RDACT's and the
    RRT's head dims it lost or was not tried."""
    return head_dim >= 32


def attention_variant(window: Sequence[int], head_dim: int) -> tuple:
    """The kernels' ``variant`` items for the window-attention op (forward and backward): the bias
    layout, the backward and the forward, from the measured rule."""
    items = (("bias", "dense" if dense_bias(head_dim) else None),
             ("bwd", "rows" if rows_backward(window, head_dim) else None),
             ("fwd", "rows" if rows_forward(window, head_dim) else None))
    return tuple((k, v) for k, v in items if v)


def block_default(window: Sequence[int], head_dim: int) -> tuple:
    """The fused attention block's ``variant`` items where the launch table has no entry: the measured rule."""
    return (("block", "rows"),) if rows_forward(window, head_dim) else ()
