"""The window kernels' token arithmetic (``kernels/window_attention/common.py``: ``_tokens``,
``_roll_axis``) as a Triton kernel computes it: over a persistent launch, the valid rows of the
tiles hold every token of the ``[B, D, H, W]`` volume exactly once, and no valid row has a
coordinate outside it (shifted and unshifted windows, padded axes, one and several windows per tile).

The row-wise backward has read outside its q/k/v tensors on an H200 at some program counts
(``docs/performance.md``); a probe that runs the same arithmetic in the same persistent loop, and
writes out what it computes, tells whether the coordinates themselves come out wrong there.
"""
from __future__ import annotations

import importlib

import pytest
import torch
import triton
import triton.language as tl

wa = importlib.import_module("costformer.ops.window_attention")  # (the package's name is the op)

# the kernels as the op loads them (the installed package, or kernels/ of a source checkout on
# PYTHONPATH, as on the device), compiled on a GPU and interpreted on the CPU
_common = wa._triton_kernels("cuda" if torch.cuda.is_available() else "cpu").common
_common_args, _freeze, _plan, _tokens = _common._common_args, _common._freeze, _common._plan, _common._tokens


@triton.jit
def _tokens_probe_kernel(out_ptr, n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP, n_tiles,
                         WIN: tl.constexpr, G: tl.constexpr, N_PAD: tl.constexpr):
    """Per tile row: ``(b, d, h, w, valid)`` into ``out[tile, row]`` ``[n_tiles, G·N_PAD, 5]`` int32,
    with the row-wise backward's loop over the tiles ``pid, pid + P, ...``."""
    BLOCK: tl.constexpr = G * N_PAD
    pid = tl.program_id(0)
    r = tl.arange(0, BLOCK)
    geo = (n_windows, nw_batch, nw_hw, nw_w, D, H, W, DP, HP, WP)
    for tile in range(pid, n_tiles, tl.num_programs(0)):
        key, t, b, od, oh, ow, valid = _tokens(r, tile, geo, WIN, G, N_PAD)
        row = out_ptr + (tile * BLOCK + r) * 5  # (int32: the probed launches have < 2**31 / 5 rows)
        zero = r * 0  # (b is a per-program scalar with one window a tile)
        tl.store(row, (b + zero).to(tl.int32))
        tl.store(row + 1, (od + zero).to(tl.int32))
        tl.store(row + 2, (oh + zero).to(tl.int32))
        tl.store(row + 3, (ow + zero).to(tl.int32))
        tl.store(row + 4, valid.to(tl.int32))


def probe(b, size, window, shift, programs, device):
    """``[n_tiles·BLOCK, 5]`` coordinates and validity the kernel computes for every tile row."""
    pl = _plan(size, window, shift, window, 1, 4, torch.float32, _freeze(()))
    n_windows, args, consts = _common_args(pl, b, size, window, shift, 1, 1.0)
    g, n_pad = pl["g"], pl["n_pad"]
    n_tiles = -(-n_windows // g)
    out = torch.full((n_tiles, g * n_pad, 5), -7, dtype=torch.int32, device=device)
    _tokens_probe_kernel[(min(programs, n_tiles),)](out, *args[:10], n_tiles, WIN=consts["WIN"], G=g, N_PAD=n_pad)
    return out.view(-1, 5).cpu()


def check_every_token_once(coords, b, size):
    """The valid rows cover the volume exactly once, inside it."""
    d, h, w = size
    valid = coords[:, 4] == 1
    c = coords[valid, :4].long()
    inside = (c >= 0).all(1) & (c[:, 0] < b) & (c[:, 1] < d) & (c[:, 2] < h) & (c[:, 3] < w)
    assert inside.all(), f"valid rows outside the volume: {c[~inside][:8].tolist()}"
    flat = ((c[:, 0] * d + c[:, 1]) * h + c[:, 2]) * w + c[:, 3]
    counts = torch.bincount(flat, minlength=b * d * h * w)
    assert counts.numel() == b * d * h * w and (counts == 1).all(), \
        f"{int((counts == 0).sum())} tokens missing, {int((counts > 1).sum())} repeated"


@pytest.mark.parametrize("b, size, window, shift, programs", [
    (1, (4, 9, 10), (2, 7, 7), (1, 3, 3), 3),     # padded h and w, shifted, one window a tile
    (2, (3, 8, 9), (2, 7, 7), (0, 0, 0), 2),      # padded d too, unshifted
    (1, (5, 6, 4), (2, 3, 3), (1, 1, 1), 2),      # several windows a tile (18 tokens in 32 rows)
    (2, (6, 3, 2), (2, 1, 1), (1, 0, 0), 1),      # DA-MSA2's depth pairs, 64 a tile
    (1, (1, 12, 10), (1, 8, 8), (0, 4, 4), 2),    # the RRT's flat windows
])
def test_the_tiles_hold_every_token_once(b, size, window, shift, programs):
    from costformer.ops.window_attention import effective_window

    win, sh = effective_window(size, window, shift)
    check_every_token_once(probe(b, size, win, sh, programs, "cuda" if torch.cuda.is_available() else "cpu"),
                           b, size)


@pytest.mark.gpu
@pytest.mark.parametrize("programs", [512, 528, 660, 668, 1056])
@pytest.mark.parametrize("size", [(64, 16, 20), (32, 16, 20), (16, 32, 40), (8, 64, 80)], ids=str)
@pytest.mark.parametrize("shift", [(0, 0, 0), (1, 3, 3)], ids=["unshifted", "shifted"])
def test_gpu_rdact_training_tiles_hold_every_token_once(programs, size, shift):
    """RDACT's DA-MSA1 calls of a 640x512, batch-4 training step, at the program counts the row-wise
    backward has run with (512: two heads with the bias gradient; 668 and 1,056 read out of bounds)."""
    check_every_token_once(probe(4, size, (2, 7, 7), shift, programs, "cuda"), 4, size)
