"""The fused inference blocks (:mod:`costformer.ops.transformer_block`) against their reference.

CPU: Triton's interpreter, fp32 (and bf16 under CPU autocast), small shapes — DA-MSA1 windows
with shift and padding, DA-MSA2 depth windows, the RRT's 2D windows, shrunken windows, batch > 1,
with and without the residual; the MLP block, forward and its fused backward; when the fused
attention block must not run (gradient needed, switched off, reference backend) the composition
runs and gradients flow; opcheck;
heavy padding gives no NaN. GPU (``-m gpu``): every paper shape of the attention benchmark, fp32
and bf16, and whole-model inference with the blocks on vs off.
"""
from __future__ import annotations

import importlib

import pytest
import torch

from costformer.backend import use_backend
from costformer.ops import attention_block, attention_block_reference, bias_table_size, mlp_block, mlp_block_reference
from costformer.ops.transformer_block import embed_norm, embed_norm_reference, norm_head, norm_head_reference

tb_mod = importlib.import_module("costformer.ops.transformer_block")


# an interpreter overflow / NaN warning is a kernel reading past a buffer or forming inf - inf
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")


def rel(a, b) -> float:
    return ((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-30)).item()


@pytest.fixture
def op_calls(monkeypatch):
    """The fused ops this module's dispatch calls (``call_op`` / ``call_kept``), in order."""
    calls = []
    count_op_calls(monkeypatch, calls.append)
    return calls


def count_op_calls(monkeypatch, seen):
    """``seen(op)`` at each fused op the module calls, through either of its two dispatch functions."""
    for name in ("call_op", "call_kept"):
        real = getattr(tb_mod, name)
        monkeypatch.setattr(tb_mod, name, lambda op, *a, real=real: seen(op) or real(op, *a))


def block_params(c: int, heads: int, window, device="cpu"):
    """Random LayerNorm, qkv, proj, bias-table and MLP parameters (nothing zero, nothing trivial)."""
    def r(*shape, s=1.0):
        return torch.randn(*shape, device=device) * s

    return dict(
        ln_weight=1 + r(c, s=0.3), ln_bias=r(c, s=0.1), eps=1e-5,
        qkv_weight=r(3 * c, c, s=c ** -0.5), qkv_bias=r(3 * c, s=0.1),
        proj_weight=r(c, c, s=c ** -0.5), proj_bias=r(c, s=0.1),
        bias_table=r(bias_table_size(window), heads, s=0.5),
    ), dict(
        ln_weight=1 + r(c, s=0.3), ln_bias=r(c, s=0.1), eps=1e-5,
        fc1_weight=r(4 * c, c, s=c ** -0.5), fc1_bias=r(4 * c, s=0.1),
        fc2_weight=r(c, 4 * c, s=(4 * c) ** -0.5), fc2_bias=r(c, s=0.1),
    )


def run_attention(fn, x, residual, p, heads, window, shift):
    return fn(x, residual, p["ln_weight"], p["ln_bias"], p["eps"], p["qkv_weight"], p["qkv_bias"], p["proj_weight"],
              p["proj_bias"], p["bias_table"], heads, window, shift)


def run_mlp(fn, x, p):
    return fn(x, p["ln_weight"], p["ln_bias"], p["eps"], p["fc1_weight"], p["fc1_bias"], p["fc2_weight"], p["fc2_bias"])


CASES = [  # shape [B, D, H, W, C], heads, window, shift, residual
    ((2, 5, 9, 11, 8), 2, (2, 7, 7), (1, 3, 3), True),     # DASTL DA-MSA1: shift, padding on every axis, batch 2
    ((1, 6, 8, 8, 8), 2, (2, 1, 1), (1, 0, 0), False),     # DA-MSA2, shifted, no residual
    ((1, 7, 6, 9, 4), 1, (2, 1, 1), (0, 0, 0), False),     # DA-MSA2, odd depth (padded), E = 4
    ((1, 1, 10, 13, 32), 2, (1, 8, 8), (0, 4, 4), True),   # RRT shifted 2D windows, padding
    ((1, 1, 9, 8, 64), 4, (1, 8, 8), (0, 0, 0), True),     # RRT at E = 64 (4 heads)
    ((1, 3, 4, 5, 4), 1, (2, 7, 7), (0, 0, 0), True),      # shrunken windows (H, W < 7)
]


@pytest.mark.parametrize("shape,heads,window,shift,res", CASES, ids=[f"{c[0]}-{c[2]}-{c[3]}" for c in CASES])
def test_attention_block_matches_reference(interpret_triton, shape, heads, window, shift, res):
    attn_p, _ = block_params(shape[-1], heads, window)
    x = torch.randn(shape)
    residual = torch.randn(shape) if res else None
    with torch.no_grad(), use_backend("triton"):
        out = run_attention(attention_block, x, residual, attn_p, heads, window, shift)
    with use_backend("reference"):
        ref = run_attention(attention_block_reference, x, residual, attn_p, heads, window, shift)
    assert out.shape == ref.shape and out.dtype == ref.dtype
    assert torch.isfinite(out).all()
    assert rel(out, ref) < 2e-6


@pytest.mark.parametrize("block_bm,bn,qsplit,kv", [(128, 16, 1, "chunk"), (32, 32, 8, "chunk"), (32, 32, 1, "window"),
                                                  (16, 32, 2, "window")])
def test_attention_block_chunking_variants(interpret_triton, block_bm, bn, qsplit, kv):
    """The GPU's default chunks (the CPU runs whole tiles): several query and key chunks per tile,
    the query chunks spread over ``qsplit`` programs per tile (more programs than chunks: clamped),
    and the keys of the whole tile normalised once per program (``kv="window"``)."""
    kernels = tb_mod._triton_kernels("cpu")
    for shape, heads, window, shift in (((1, 4, 9, 10, 8), 2, (2, 7, 7), (1, 3, 3)), ((1, 1, 10, 13, 32), 2, (1, 8, 8), (0, 4, 4)),
                                        ((2, 5, 3, 4, 8), 2, (2, 1, 1), (1, 0, 0))):  # DA-MSA2: many windows per tile
        p, _ = block_params(shape[-1], heads, window)
        x, r = torch.randn(shape), torch.randn(shape)
        win, sh = tb_mod.effective_window(shape[1:4], window, shift)
        out = kernels.attention_block_forward(
            x, r, p["ln_weight"], p["ln_bias"], p["eps"], p["qkv_weight"], p["qkv_bias"], p["proj_weight"],
            p["proj_bias"], p["bias_table"], heads, list(win), list(sh), list(window), (shape[-1] // heads) ** -0.5,
            torch.float32, variant=(("block_bm", block_bm), ("bn", bn), ("block_qsplit", qsplit), ("block_kv", kv)))
        with use_backend("reference"):
            ref = run_attention(attention_block_reference, x, r, p, heads, window, shift)
        assert rel(out, ref) < 2e-6, shape


@pytest.mark.parametrize("shape,heads,window,shift,res", [c for c in CASES if c[0] != (2, 5, 9, 11, 8)] + [
    ((1, 2, 8, 9, 8), 2, (2, 7, 7), (1, 3, 3), True)], ids=lambda c: str(c))
def test_attention_block_rows(interpret_triton, shape, heads, window, shift, res):
    """The row-wise attention block (variant ``block="rows"``: projections to a scratch slot, the
    keys walked one at a time per query row), 32-row tiles all through one program's slot."""
    kernels = tb_mod._triton_kernels("cpu")
    p, _ = block_params(shape[-1], heads, window)
    x, r = torch.randn(shape), (torch.randn(shape) if res else None)
    win, sh = tb_mod.effective_window(shape[1:4], window, shift)
    out = kernels.attention_block_forward(
        x, r, p["ln_weight"], p["ln_bias"], p["eps"], p["qkv_weight"], p["qkv_bias"], p["proj_weight"],
        p["proj_bias"], p["bias_table"], heads, list(win), list(sh), list(window), (shape[-1] // heads) ** -0.5,
        torch.float32, variant=(("block", "rows"), ("rows_block", 32), ("rows_per_sm", 2)))
    with use_backend("reference"):
        ref = run_attention(attention_block_reference, x, r, p, heads, window, shift)
    assert torch.isfinite(out).all() and rel(out, ref) < 2e-6


def test_block_key_defaults():
    """The measured choice: fp32 blocks keep the tile's keys ("window"), 16-bit ones chunk them; the
    variant overrides it."""
    kernels = tb_mod._triton_kernels("cpu")
    args = ((8, 27, 36), (2, 7, 7), (1, 3, 3), (2, 7, 7), 2, 4)
    assert kernels._plan(*args, torch.float32)["block_kv"] == "window"
    assert kernels._plan(*args, torch.bfloat16)["block_kv"] == "chunk"
    assert kernels._plan(*args, torch.float32, (("block_kv", "chunk"),))["block_kv"] == "chunk"
    # the block's warps and register cap default to the forward's and take their own variant keys
    pl = kernels._plan(*args, torch.float32)
    assert (pl["block_warps"], pl["block_maxnreg"]) == (pl["num_warps"], pl["fwd_maxnreg"])
    pl = kernels._plan(*args, torch.float32, (("block_maxnreg", 128), ("block_warps", 8)))
    assert (pl["block_warps"], pl["block_maxnreg"], pl["num_warps"]) == (8, 128, 4)


def test_attention_block_16bit_keys(interpret_triton):
    """16-bit products take the keys' transposed projection (``_head_keys_t``: no dot result is
    transposed, the pattern Triton miscompiles on Hopper); fp16 runs it in the interpreter (bf16
    is upcast there), chunked and window keys, 3D and 2D windows."""
    kernels = tb_mod._triton_kernels("cpu")
    for shape, heads, window, shift in (((1, 4, 9, 10, 8), 2, (2, 7, 7), (1, 3, 3)),
                                        ((1, 1, 10, 13, 32), 2, (1, 8, 8), (0, 4, 4))):
        p, _ = block_params(shape[-1], heads, window)
        x, r = torch.randn(shape), torch.randn(shape)
        win, sh = tb_mod.effective_window(shape[1:4], window, shift)
        h = {k: (t.half() if k in ("qkv_weight", "qkv_bias", "proj_weight", "proj_bias") else t) for k, t in p.items()}
        with use_backend("reference"):
            ref = run_attention(attention_block_reference, x, r, p, heads, window, shift)
        for kv in ("chunk", "window"):
            out = kernels.attention_block_forward(
                x.half(), r.half(), h["ln_weight"], h["ln_bias"], h["eps"], h["qkv_weight"], h["qkv_bias"],
                h["proj_weight"], h["proj_bias"], h["bias_table"], heads, list(win), list(sh), list(window),
                (shape[-1] // heads) ** -0.5, torch.float32, variant=(("block_kv", kv),))
            assert rel(out, ref) < 2e-3, (shape, kv)


def _linear_norm_grid(monkeypatch, grid: str) -> None:
    """The embedding kernels' grid: per batch entry (the default) or flat over all rows (beyond
    ``LN_GRID_BATCHES`` batch entries; lowered to 0 here to take it)."""
    kern = tb_mod._triton_kernels("cpu")
    monkeypatch.setattr(kern.linear_norm, "LN_GRID_BATCHES", 0 if grid == "flat" else 65535)


@pytest.mark.parametrize("grid", ["flat", "batch"])
def test_embed_norm_and_norm_head(interpret_triton, monkeypatch, grid):
    """RDACT's and RRT's (re-)embeddings with their LayerNorms: strided input (the cost read as
    [B, H·W, D]), K up to 128, and the residual written in the cost's layout; both launch grids
    (per batch entry, and over all rows, taken beyond ``LN_GRID_BATCHES`` entries)."""
    _linear_norm_grid(monkeypatch, grid)
    torch.manual_seed(3)
    cost = torch.randn(2, 48, 5, 7)  # [B, D, H, W]
    tokens = cost.flatten(2).transpose(1, 2)  # [B, H·W, D], strided
    for k_in, n_out, x in ((48, 32, tokens), (128, 8, torch.randn(1, 37, 128))):
        w, b = torch.randn(n_out, k_in) / k_in ** 0.5, torch.randn(n_out) * 0.1
        lw, lb = 1 + torch.randn(n_out) * 0.3, torch.randn(n_out) * 0.1
        with torch.no_grad(), use_backend("triton"):
            out = embed_norm(x, w, b, lw, lb, 1e-5)
        assert out.shape == (x.shape[0], x.shape[1], n_out)
        assert rel(out, embed_norm_reference(x, w, b, lw, lb, 1e-5)) < 2e-6
    x = torch.randn(2, 35, 32)
    w, b = torch.randn(48, 32) / 32 ** 0.5, torch.randn(48) * 0.1
    lw, lb = 1 + torch.randn(32) * 0.3, torch.randn(32) * 0.1
    with torch.no_grad(), use_backend("triton"):
        out = norm_head(x, lw, lb, 1e-5, w, b, residual=tokens)
        out_plain = norm_head(x, lw, lb, 1e-5, w, b)
    assert out.stride() == tokens.stride()  # in the cost's layout: transposing back is a view
    assert rel(out, norm_head_reference(x, lw, lb, 1e-5, w, b, tokens)) < 2e-6
    assert rel(out_plain, norm_head_reference(x, lw, lb, 1e-5, w, b)) < 2e-6
    torch.library.opcheck(torch.ops.costformer.embed_norm.default, (tokens, torch.randn(32, 48), torch.randn(32),
                                                                    lw, lb, 1e-5, torch.float32))
    torch.library.opcheck(torch.ops.costformer.norm_head.default, (x, lw, lb, 1e-5, w, b, tokens.clone().transpose(1, 2).contiguous().transpose(1, 2), torch.float32,
                                                                    torch.float32))


@pytest.mark.parametrize("grid", ["flat", "batch"])
def test_norm_head_with_an_expanded_residual(interpret_triton, monkeypatch, grid):
    """A residual broadcast over the batch (stride 0) must not make the output's rows alias."""
    _linear_norm_grid(monkeypatch, grid)
    torch.manual_seed(5)
    x = torch.randn(2, 6, 8)
    w, b = torch.randn(5, 8) / 8 ** 0.5, torch.randn(5) * 0.1
    lw, lb = 1 + torch.randn(8) * 0.3, torch.randn(8) * 0.1
    residual = torch.randn(1, 6, 5).expand(2, 6, 5)
    with torch.no_grad(), use_backend("triton"):
        out = norm_head(x, lw, lb, 1e-5, w, b, residual=residual)
    assert rel(out, norm_head_reference(x, lw, lb, 1e-5, w, b, residual)) < 2e-6
    torch.library.opcheck(torch.ops.costformer.norm_head.default, (x, lw, lb, 1e-5, w, b, residual, torch.float32,
                                                                    torch.float32))


@pytest.mark.parametrize("shape,patch", [((2, 4, 3, 8, 12), (4, 4)), ((1, 8, 2, 6, 8), (2, 4)), ((1, 2, 1, 8, 8), (2, 4))])
def test_patch_embed_and_head_on_the_volume(interpret_triton, shape, patch):
    """RDACT's patch embedding and REC read and write the ``[B, G, D, H, W]`` volume in place (eqs. 5,
    6): the fused kernels against the reference (the patch-major copy, linear, LayerNorm, the add),
    a non-contiguous cost included; opcheck of both ops."""
    from costformer.ops.transformer_block import (
        patch_embed_norm, patch_embed_norm_reference, patch_norm_head, patch_norm_head_reference)

    torch.manual_seed(11)
    b, g, d, h, w = shape
    k, e = g * patch[0] * patch[1], 8
    cost = torch.randn(b, d, g, h, w).transpose(1, 2)  # [B, G, D, H, W], not contiguous
    we, be = torch.randn(e, k) / k ** 0.5, torch.randn(e) * 0.1
    lw, lb = 1 + torch.randn(e) * 0.3, torch.randn(e) * 0.1
    wr, br = torch.randn(k, e) / e ** 0.5, torch.randn(k) * 0.1
    tb = importlib.import_module("costformer.ops.transformer_block")
    with torch.no_grad(), use_backend("triton"):
        assert tb._patch_reason(cost, list(patch), we, be, lw, lb, k) is None  # the kernels run
        tokens = patch_embed_norm(cost, we, be, lw, lb, 1e-5, patch)
        out = patch_norm_head(tokens, lw, lb, 1e-5, wr, br, cost, patch)
    ref_tokens = patch_embed_norm_reference(cost, we, be, lw, lb, 1e-5, patch)
    assert tokens.shape == (b, d, h // patch[0], w // patch[1], e)
    assert rel(tokens, ref_tokens) < 2e-6
    ref = patch_norm_head_reference(ref_tokens, lw, lb, 1e-5, wr, br, cost, patch)
    assert out.shape == cost.shape and rel(out, ref) < 2e-6 and rel(out - cost, ref - cost) < 2e-6
    torch.library.opcheck(torch.ops.costformer.patch_embed_norm.default,
                          (cost, we, be, lw, lb, 1e-5, list(patch), torch.float32))
    torch.library.opcheck(torch.ops.costformer.patch_norm_head.default,
                          (ref_tokens, lw, lb, 1e-5, wr, br, cost, list(patch), torch.float32))


def test_patch_ops_fuse_at_the_paper_volumes(interpret_triton):
    """The fused patch ops are chosen at PatchmatchNet's 1152x864 volumes (W = 144 and 576 are not
    channels: no channel limit applies to them), checked without running the kernels."""
    tb = importlib.import_module("costformer.ops.transformer_block")
    for g, d, h, w, e in ((8, 48, 108, 144, 8), (4, 8, 432, 576, 4)):
        cost = torch.empty(1, g, d, h, w)
        k = g * 16
        we, be, lw, lb = torch.empty(e, k), torch.empty(e), torch.empty(e), torch.empty(e)
        tokens = torch.empty(1, d, h // 4, w // 4, e)
        with torch.no_grad(), use_backend("triton"):
            assert tb._patch_reason(cost, [4, 4], we, be, lw, lb, k) is None
            assert tb._patch_reason(cost, [4, 4], torch.empty(k, e), torch.empty(k), lw, lb, k, tokens) is None
            assert tb._patch_reason(cost[..., :w - 1], [4, 4], we, be, lw, lb, k) is not None  # W not a multiple
    small = torch.empty(1, 2, 1, 4, 4)  # G·ph·pw = 2 < 16: the reference
    with torch.no_grad(), use_backend("triton"):
        assert tb._patch_reason(small, [1, 1], torch.empty(4, 2), torch.empty(4), torch.empty(4), torch.empty(4), 2)
        assert tb._patch_reason(torch.empty(1, 3, 1, 4, 4), [2, 4], torch.empty(4, 24), torch.empty(4), torch.empty(4),
                                torch.empty(4), 24)  # G = 3: not a power of two


def test_patch_ops_fall_back_where_the_kernel_cannot_run(interpret_triton):
    """H not a multiple of the patch, a weight of the wrong size, or a gradient: the reference's
    result (or its error)."""
    from costformer.ops.transformer_block import patch_embed_norm, patch_embed_norm_reference, patch_norm_head

    torch.manual_seed(12)
    cost = torch.randn(1, 2, 2, 8, 8)
    we, be, lw, lb = torch.randn(4, 32), torch.randn(4), torch.ones(4), torch.zeros(4)
    with torch.no_grad(), use_backend("triton"), pytest.raises(RuntimeError):
        patch_embed_norm(cost[..., :6, :], we, be, lw, lb, 1e-5, (4, 4))  # 6 rows: the reference's reshape fails
    with torch.no_grad(), use_backend("triton"), pytest.raises(RuntimeError):
        patch_embed_norm(cost, torch.randn(4, 30), be, lw, lb, 1e-5, (4, 4))  # K 30 for 32 patch values
    we.requires_grad_()
    with use_backend("triton"):  # (the reference's LayerNorm runs its own triton backend)
        tokens = patch_embed_norm(cost, we, be, lw, lb, 1e-5, (4, 4))
        expect = patch_embed_norm_reference(cost, we, be, lw, lb, 1e-5, (4, 4))
    assert tokens.requires_grad  # the reference ran, with autograd
    assert rel(tokens, expect) == 0
    with torch.no_grad(), use_backend("triton"):
        out = patch_norm_head(tokens.detach(), lw, lb, 1e-5, torch.randn(32, 4), torch.randn(32), cost, (4, 4))
    assert out.shape == cost.shape


def test_linear_norm_rows_rule():
    """The embeddings' rows per program: the measured 64 (32 for the patch head), fewer for big products."""
    kern = importlib.import_module("costformer._kernels.window_attention")
    assert kern._linear_norm_rows(128, 8) == 64 and kern._linear_norm_rows(8, 128, patch_head=True) == 32
    assert kern._linear_norm_rows(64, 64) == 32 and kern._linear_norm_rows(128, 128) == 16


def test_fused_blocks_check_the_shapes_as_the_reference_does(interpret_triton):
    """A weight or table of the wrong shape: the reference's error (or result), never a kernel
    reading past a buffer or an output with rows left unwritten."""
    attn_p, mlp_p = block_params(8, 2, (2, 3, 3))
    x = torch.randn(1, 3, 5, 6, 8)
    with torch.no_grad(), use_backend("triton"):
        for key, bad in (("bias_table", attn_p["bias_table"][:-10]), ("bias_table", torch.randn(75, 1))):
            with pytest.raises(ValueError, match="bias_table must be"):
                run_attention(attention_block, x, None, {**attn_p, key: bad}, 2, (2, 3, 3), (0, 0, 0))
        with pytest.raises(ValueError, match="num_heads=3 must divide"):
            run_attention(attention_block, x, None, attn_p, 3, (2, 3, 3), (0, 0, 0))
        for key, bad in (("qkv_weight", torch.randn(24, 6)), ("proj_bias", torch.randn(6)), ("ln_weight", torch.randn(6))):
            with pytest.raises(RuntimeError):
                run_attention(attention_block, x, None, {**attn_p, key: bad}, 2, (2, 3, 3), (0, 0, 0))
        with pytest.raises(RuntimeError):
            run_mlp(mlp_block, torch.randn(2, 7, 4), mlp_p)  # C = 4 against weights for C = 8
        xs = torch.randn(2, 9, 4)
        w, b = torch.randn(5, 6), torch.randn(5)
        with pytest.raises(RuntimeError):
            embed_norm(xs, w, b, torch.ones(5), torch.zeros(5), 1e-5)  # K = 4, weight for K = 6
        with pytest.raises(RuntimeError):
            norm_head(xs, torch.ones(4), torch.zeros(4), 1e-5, w, b)
    assert tb_mod._shapes_reason(("w", torch.ones(2, 3), (2, 3)), ("b", None, (7,))) is None
    assert tb_mod._shapes_reason(("w", torch.ones(2, 3), (3, 2))) == "w is (2, 3), expected (3, 2)"


@pytest.mark.parametrize("shape", [(2, 3, 5, 7, 8), (1, 1, 6, 9, 64), (3, 11, 4), (2, 5, 3)])
def test_mlp_block_matches_reference(interpret_triton, shape):
    """The fused MLP block (one tile kernel, tensor-core products) against the reference."""
    torch.manual_seed(21)
    _, mlp_p = block_params(shape[-1], 1, (1, 1, 1))
    x = torch.randn(shape)
    with torch.no_grad(), use_backend("triton"):
        out = run_mlp(mlp_block, x, mlp_p)
    ref = run_mlp(mlp_block_reference, x, mlp_p)
    assert out.shape == ref.shape and rel(out, ref) < 2e-6


def test_non_contiguous_inputs(interpret_triton):
    """x as a permuted view (channel stride 1 but others not) and a non-contiguous residual."""
    attn_p, mlp_p = block_params(8, 2, (2, 7, 7))
    x = torch.randn(1, 9, 10, 4, 8).permute(0, 3, 2, 1, 4)  # [1, 4, 10, 9, 8], channels still stride 1
    residual = torch.randn(8, 1, 4, 10, 9).permute(1, 2, 3, 4, 0)  # channel stride not 1
    with torch.no_grad(), use_backend("triton"):
        out = run_attention(attention_block, x, residual, attn_p, 2, (2, 7, 7), (1, 3, 3))
        out_mlp = run_mlp(mlp_block, x, mlp_p)
    with use_backend("reference"):
        ref = run_attention(attention_block_reference, x, residual, attn_p, 2, (2, 7, 7), (1, 3, 3))
    assert rel(out, ref) < 2e-6
    assert rel(out_mlp, run_mlp(mlp_block_reference, x, mlp_p)) < 2e-6


def test_bf16_autocast_matches_reference(interpret_triton):
    """Under autocast the products run in bf16 as F.linear's would; same dtypes out as the composition."""
    attn_p, mlp_p = block_params(8, 2, (2, 7, 7))
    x = torch.randn(1, 4, 9, 10, 8)
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16):
        with use_backend("triton"):
            a = run_attention(attention_block, x, None, attn_p, 2, (2, 7, 7), (1, 3, 3))
            b = run_attention(attention_block, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
            m = run_mlp(mlp_block, x, mlp_p)
        with use_backend("reference"):
            a_ref = run_attention(attention_block_reference, x, None, attn_p, 2, (2, 7, 7), (1, 3, 3))
            b_ref = run_attention(attention_block_reference, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
        m_ref = run_mlp(mlp_block_reference, x, mlp_p)
    for out, ref in ((a, a_ref), (b, b_ref), (m, m_ref)):
        assert out.dtype == ref.dtype
        assert torch.isfinite(out).all() and rel(out, ref) < 3e-2


def test_weight_casts_are_kept_until_the_weight_changes():
    """Inference re-uses a weight's cast copy; an in-place change (an optimiser step) makes a new one;
    a weight autograd tracks, or one already in the dtype, is never cached."""
    import gc

    from costformer.ops.weight_cast import _CAST_CACHE, weight_as as _weight_as

    w = torch.randn(24, 8, requires_grad=True)
    with torch.no_grad():
        a = _weight_as(w, torch.bfloat16)
        assert _weight_as(w, torch.bfloat16) is a and torch.equal(a, w.to(torch.bfloat16))
        w.mul_(-2.0)
        b = _weight_as(w, torch.bfloat16)
        assert b is not a and torch.equal(b, w.to(torch.bfloat16))
        assert _weight_as(w, torch.float32) is w  # already the dtype: no copy
        # a new storage behind the same Parameter (Module.to, vector_to_parameters): same version, new copy
        w.data = torch.randn(24, 8)
        c = _weight_as(w, torch.bfloat16)
        assert c is not b and torch.equal(c, w.to(torch.bfloat16))
        lin = torch.nn.Linear(8, 24)
        _weight_as(lin.weight, torch.bfloat16)
        vec = torch.randn(24 * 8 + 24)
        torch.nn.utils.vector_to_parameters(vec, lin.parameters())
        assert torch.equal(_weight_as(lin.weight, torch.bfloat16), vec[:192].view(24, 8).to(torch.bfloat16))
        # an in-place write through .data is invisible to the cache: clear_weight_cache is the way
        from costformer.ops.weight_cast import clear_weight_cache

        w.data.mul_(3.0)
        clear_weight_cache()
        assert torch.equal(_weight_as(w, torch.bfloat16), w.to(torch.bfloat16))
        b = c
    tracked = _weight_as(w, torch.bfloat16)  # grad enabled, w requires grad: a differentiable cast
    assert tracked.requires_grad and tracked is not b
    key = (id(w), (torch.bfloat16, torch.contiguous_format))
    assert key in _CAST_CACHE
    del w, a, b, c, tracked
    gc.collect()
    assert key not in _CAST_CACHE  # the entry goes with its weight


def test_a_repeated_bias_is_kept_until_the_bias_changes():
    """RDACT's reconstruction bias per output column: ``repeat_interleave`` once, again after a change;
    with autograd on a tracked bias, a differentiable repeat each call."""
    from costformer.ops.weight_cast import weight_repeated

    b = torch.randn(6, requires_grad=True)
    with torch.no_grad():
        r = weight_repeated(b, 16)
        assert weight_repeated(b, 16) is r and torch.equal(r, b.repeat_interleave(16))
        assert weight_repeated(b, 4) is not r and torch.equal(weight_repeated(b, 4), b.repeat_interleave(4))
        b.add_(1.0)
        r2 = weight_repeated(b, 16)
        assert r2 is not r and torch.equal(r2, b.repeat_interleave(16))
    tracked = weight_repeated(b, 16)
    assert tracked.requires_grad and tracked is not r2
    tracked.sum().backward()
    assert torch.equal(b.grad, torch.full((6,), 16.0))


def test_bf16_blocks_cast_weights_once(interpret_triton):
    """A second bf16 forward of the fused blocks launches no weight casts (``aten._to_copy`` of a
    weight), and a changed weight changes the result."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Casts(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.n = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.n += func is torch.ops.aten._to_copy.default and args[0].dim() <= 2
            return func(*args, **(kwargs or {}))

    attn_p, mlp_p = block_params(8, 2, (2, 7, 7))
    x = torch.randn(1, 4, 9, 10, 8)
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16), use_backend("triton"):
        first = run_attention(attention_block, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
        run_mlp(mlp_block, x, mlp_p)
        with Casts() as casts:
            again = run_attention(attention_block, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
            run_mlp(mlp_block, x, mlp_p)
        assert casts.n == 0 and torch.equal(first, again)
        attn_p["proj_weight"].mul_(0.5)
        changed = run_attention(attention_block, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
        with use_backend("reference"):
            ref = run_attention(attention_block_reference, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
    assert rel(changed, ref) < 3e-2 and rel(changed, first) > 1e-2


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_no_nan_with_heavy_padding(interpret_triton, dtype):
    """A 1x1x1 volume in 2x7x7 windows and an 8x8 window on a 1x9 strip: mostly padding, no NaN."""
    for shape, heads, window, shift in (((1, 1, 1, 1, 8), 2, (2, 7, 7), (1, 3, 3)), ((1, 1, 1, 9, 16), 1, (1, 8, 8), (0, 4, 4))):
        attn_p, _ = block_params(shape[-1], heads, window)
        attn_p = {k: (v.to(dtype) if isinstance(v, torch.Tensor) else v) for k, v in attn_p.items()}
        x = torch.randn(shape, dtype=dtype)
        with torch.no_grad(), use_backend("triton"):
            out = run_attention(attention_block, x, x, attn_p, heads, window, shift)
        assert torch.isfinite(out).all()
        with use_backend("reference"):
            ref = run_attention(attention_block_reference, x, x, attn_p, heads, window, shift)
        assert rel(out, ref) < (2e-6 if dtype == torch.float32 else 3e-2)


def test_gradients_take_the_composition(interpret_triton, monkeypatch):
    """With a gradient needed, the switched off flag, or the reference backend, the fused attention
    block is not called, and gradients flow as through the modules (the MLP block's fused backward:
    the next tests)."""
    attn_p, mlp_p = block_params(8, 2, (2, 7, 7))
    calls = []
    count_op_calls(monkeypatch, lambda op: op is tb_mod._attention_block_op and calls.append(1))
    x = torch.randn(1, 4, 9, 10, 8, requires_grad=True)
    with use_backend("triton"):
        out = run_attention(attention_block, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
        out_mlp = run_mlp(mlp_block, x, mlp_p)
    assert not calls and out.requires_grad and out_mlp.requires_grad
    g = torch.autograd.grad((out.square().sum() + out_mlp.sum()), x)[0]
    with use_backend("reference"):
        ref = run_attention(attention_block_reference, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
    g_ref = torch.autograd.grad((ref.square().sum() + run_mlp(mlp_block_reference, x, mlp_p).sum()), x)[0]
    assert rel(g, g_ref) < 1e-5
    with torch.no_grad():
        monkeypatch.setenv("COSTFORMER_FUSED_BLOCKS", "0")
        with use_backend("triton"):
            run_attention(attention_block, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
        monkeypatch.delenv("COSTFORMER_FUSED_BLOCKS")
        with use_backend("reference"):
            run_attention(attention_block, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
        with use_backend("auto"):  # auto on the CPU: the reference
            run_attention(attention_block, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
        assert not calls
        with use_backend("triton"):
            run_attention(attention_block, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
        assert calls == [1]


def _mlp_grads(fn, x, p, dy):
    leaves = [x] + [p[k] for k in ("ln_weight", "ln_bias", "fc1_weight", "fc1_bias", "fc2_weight", "fc2_bias")]
    out = run_mlp(fn, x, p)
    return out, torch.autograd.grad(out, leaves, dy)


@pytest.mark.parametrize("shape", [(2, 3, 5, 7, 8), (1, 200, 4), (3, 37, 16), (2, 21, 32)])
def test_mlp_block_fused_backward_matches_reference(interpret_triton, op_calls, shape):
    """Training through the fused MLP block: its output and all seven gradients against autograd of
    the modules' composition, with several programs each walking several row blocks (their partials
    summed in the final kernel)."""
    torch.manual_seed(22)
    _, mlp_p = block_params(shape[-1], 1, (1, 1, 1))
    mlp_p = {k: v.requires_grad_() if isinstance(v, torch.Tensor) else v for k, v in mlp_p.items()}
    x = (torch.randn(shape) * 2 + 0.5).requires_grad_()
    dy = torch.randn(shape)
    with use_backend("triton"):
        out, grads = _mlp_grads(mlp_block, x, mlp_p, dy)
    assert op_calls == [tb_mod._mlp_block_op, tb_mod._mlp_block_backward_op]
    ref, ref_grads = _mlp_grads(mlp_block_reference, x, mlp_p, dy)
    assert rel(out, ref) < 2e-6
    for name, g, r in zip(("x", "ln_weight", "ln_bias", "fc1_weight", "fc1_bias", "fc2_weight", "fc2_bias"),
                          grads, ref_grads):
        assert g.dtype == r.dtype and rel(g, r) < 2e-6, name


def test_mlp_block_fused_backward_kernel_is_deterministic_and_reads_no_padding(interpret_triton):
    """The same bits on a second run; the same gradients whatever the number of programs summing
    them, up to the order of the fp32 sums; rows past M (a partial last block) and padded channels
    add nothing; no NaN from a constant row (variance 0)."""
    kernels = tb_mod._triton_kernels("cpu")
    torch.manual_seed(23)
    _, p = block_params(8, 1, (1, 1, 1))
    x = torch.randn(45, 8)
    x[3] = 1.5  # a constant token
    dy = torch.randn(45, 8)
    params = (p["ln_weight"], p["ln_bias"], 1e-5, p["fc1_weight"], p["fc1_bias"], p["fc2_weight"])
    one = kernels.mlp_block_backward(dy, x, *params, programs=1)
    again = kernels.mlp_block_backward(dy, x, *params, programs=1)
    four = kernels.mlp_block_backward(dy, x, *params, programs=4)
    assert all(torch.equal(a, b) for a, b in zip(one, again))
    assert all(torch.isfinite(t).all() and rel(a, t) < 1e-6 for a, t in zip(one, four))
    # appending rows whose dy is zero changes no parameter gradient
    more = kernels.mlp_block_backward(torch.cat([dy, torch.zeros(19, 8)]), torch.cat([x, torch.randn(19, 8)]), *params,
                                      programs=1)
    assert torch.equal(more[0][:45], one[0]) and rel(more[1], one[1]) < 1e-6


def test_mlp_block_fused_backward_under_bf16_autocast(interpret_triton):
    """CPU autocast: products in bf16 as ``F.linear``'s; the gradients land in the parameters' fp32
    and follow the bf16 reference's within bf16 rounding."""
    torch.manual_seed(24)
    _, mlp_p = block_params(16, 1, (1, 1, 1))
    mlp_p = {k: v.requires_grad_() if isinstance(v, torch.Tensor) else v for k, v in mlp_p.items()}
    x = torch.randn(2, 40, 16, requires_grad=True)
    dy = torch.randn(2, 40, 16)
    with use_backend("triton"), torch.autocast("cpu", torch.bfloat16):
        out, grads = _mlp_grads(mlp_block, x, mlp_p, dy)
    with torch.autocast("cpu", torch.bfloat16):
        ref, ref_grads = _mlp_grads(mlp_block_reference, x, mlp_p, dy)
    assert out.dtype == ref.dtype == torch.float32
    assert rel(out - x, ref - x) < 2e-2
    assert all(g.dtype == torch.float32 and rel(g, r) < 3e-2 for g, r in zip(grads, ref_grads))


def test_trainable_blocks_take_the_weights_uncast_under_autocast(interpret_triton):
    """A DASTL's training step under bf16 autocast: the fused MLP block, LN + qkv projections and output
    projections take the fp32 weights themselves (rounded to bf16 in the kernels), so nothing is cast
    either way (the composition cast 33 tensors: each weight, its gradient back, the projections'
    incoming gradients), and the fused backwards' gradients come back fp32; the step's gradients are as
    close to the fp32 step's as the composition's under the same autocast."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from costformer.models.costformer import CostTransformerLayer

    torch.manual_seed(27)
    layer = CostTransformerLayer(8, 2, (2, 7, 7), shifted=True)
    for t in layer.parameters():
        t.data.normal_(0, 0.2)
    params = dict(layer.named_parameters())
    by_ptr = {t.data_ptr(): name for name, t in params.items()}
    x = torch.randn(1, 4, 14, 14, 8, requires_grad=True)
    dy = torch.randn(x.shape)

    class Casts(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.cast, self.total = [], 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.overloadpacket is torch.ops.aten._to_copy:
                self.total += 1
                if args[0].data_ptr() in by_ptr:
                    self.cast.append(by_ptr[args[0].data_ptr()])
            return func(*args, **(kwargs or {}))

    def step(backend, autocast=True):
        with use_backend(backend):
            with torch.autocast("cpu", torch.bfloat16, enabled=autocast):
                out = layer(x)
            return torch.autograd.grad(out.float(), [x, *params.values()], dy)

    step("triton")  # the signatures and kept calls made once
    with Casts() as casts:
        grads = step("triton")
    assert casts.cast == [] and casts.total == 0, (casts.cast, casts.total)
    ref, exact = step("reference"), step("reference", autocast=False)
    errs = {n: (rel(g, e), rel(r, e)) for n, g, r, e in zip(["x", *params], grads, ref, exact)}
    assert all(g.dtype == torch.float32 for g in grads)
    # as close to the fp32 step as the composition under autocast is (the bias tables' sums: 4-6 %)
    assert all(fused <= 1.5 * composed + 1e-3 for fused, composed in errs.values()), errs


def test_mlp_block_too_wide_for_the_fused_backward_takes_the_composition(interpret_triton, op_calls):
    """E = 64 (the RRT's widest, hidden 256): the fused forward at inference, the composition with a
    gradient."""
    _, mlp_p = block_params(64, 1, (1, 1, 1))
    x = torch.randn(1, 5, 64, requires_grad=True)
    with use_backend("triton"):
        out = run_mlp(mlp_block, x, mlp_p)
        with torch.no_grad():
            run_mlp(mlp_block, x, mlp_p)
    assert op_calls == [tb_mod._mlp_block_op] and out.requires_grad


def test_mlp_block_reference_gradcheck():
    """The reference composition's gradients in float64 (``torch.autograd.gradcheck``)."""
    torch.manual_seed(25)
    _, p = block_params(4, 1, (1, 1, 1))
    p = {k: v.double().requires_grad_() if isinstance(v, torch.Tensor) else v for k, v in p.items()}
    x = torch.randn(2, 3, 4, dtype=torch.float64, requires_grad=True)
    names = ("ln_weight", "ln_bias", "fc1_weight", "fc1_bias", "fc2_weight", "fc2_bias")
    assert torch.autograd.gradcheck(
        lambda x, *t: run_mlp(mlp_block_reference, x, {**p, **dict(zip(names, t))}), (x, *(p[n] for n in names)))


def _norm_head_grads(x, p, dy, residual=None):
    leaves = [x, p["ln_weight"], p["ln_bias"], p["weight"], p["bias"]] + ([residual] if residual is not None else [])
    out = norm_head(x, p["ln_weight"], p["ln_bias"], 1e-5, p["weight"], p["bias"], residual)
    return out, torch.autograd.grad(out, leaves, dy)


@pytest.mark.parametrize("b,m,k,n,res", [(1, 95, 8, 24, False), (2, 33, 4, 12, False), (1, 70, 32, 96, False),
                                        (2, 40, 16, 8, True)])
def test_norm_head_fused_backward_matches_reference(interpret_triton, op_calls, b, m, k, n, res):
    """Training through the fused ``[residual +] LN(x) Wᵀ + b``: the qkv projections (N = 3E at E = 4,
    8, 32) and an RRT-like head with a transposed residual, output and every gradient against the
    reference composition; the fused forward and backward ops are the ones called."""
    torch.manual_seed(26)
    p = dict(ln_weight=1 + 0.3 * torch.randn(k), ln_bias=0.1 * torch.randn(k), weight=torch.randn(n, k) / k ** 0.5,
             bias=0.1 * torch.randn(n))
    p = {key: v.requires_grad_() for key, v in p.items()}
    x = (torch.randn(b, m, k) * 2 + 0.5).requires_grad_()
    residual = torch.randn(b, n, m).transpose(1, 2).requires_grad_() if res else None
    dy = torch.randn(b, m, n)
    with use_backend("triton"):
        out, grads = _norm_head_grads(x, p, dy, residual)
    assert op_calls == [tb_mod._norm_head_op, tb_mod._norm_head_backward_op]
    with use_backend("reference"):
        ref, ref_grads = _norm_head_grads(x, p, dy, residual)
    assert rel(out, ref) < 2e-6
    for i, (g, r) in enumerate(zip(grads, ref_grads)):
        assert g.shape == r.shape and g.dtype == r.dtype and rel(g, r) < 2e-6, i


@pytest.mark.parametrize("b,m,c,res", [(1, 95, 8, True), (2, 33, 4, False), (1, 70, 32, True)])
def test_linear_fused_backward_matches_reference(interpret_triton, op_calls, b, m, c, res):
    """The attention's output projection with its residual, ``[residual +] x Wᵀ + b`` (``norm_head``'s op
    without its LayerNorm), through the fused kernels both ways: the output and every gradient against
    the reference, no LayerNorm gradient made, and ``opcheck`` of the op and its backward without one."""
    from costformer.ops.transformer_block import linear, linear_reference

    torch.manual_seed(28)
    w, bias = (torch.randn(c, c) / c ** 0.5).requires_grad_(), (0.1 * torch.randn(c)).requires_grad_()
    x = torch.randn(b, m, c, requires_grad=True)
    residual = torch.randn(b, m, c, requires_grad=True) if res else None
    leaves = [x, w, bias] + ([residual] if res else [])
    dy = torch.randn(b, m, c)
    with use_backend("triton"):
        out = linear(x, w, bias, residual)
        grads = torch.autograd.grad(out, leaves, dy)
    assert op_calls == [tb_mod._norm_head_op, tb_mod._norm_head_backward_op]
    ref = linear_reference(x, w, bias, residual)
    ref_grads = torch.autograd.grad(ref, leaves, dy)
    assert rel(out, ref) < 2e-6
    assert all(g.shape == r.shape and rel(g, r) < 2e-6 for g, r in zip(grads, ref_grads))
    args = (x, None, None, 0.0, w, bias, residual, torch.float32, torch.float32)
    torch.library.opcheck(torch.ops.costformer.norm_head.default, args)
    torch.library.opcheck(torch.ops.costformer.norm_head_backward.default,
                          (dy, x.detach(), None, None, 0.0, w.detach(), torch.float32))


def test_linear_reference_gradcheck():
    """The output projection's reference gradients in float64 (``torch.autograd.gradcheck``)."""
    from costformer.ops.transformer_block import linear_reference

    torch.manual_seed(29)
    x, r = (torch.randn(2, 5, 4, dtype=torch.float64, requires_grad=True) for _ in range(2))
    w = torch.randn(4, 4, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(linear_reference, (x, w, bias, r))


def test_rdact_padded_path_trains_through_a_transposed_weight(interpret_triton):
    """RDACT on a cost whose H, W are not multiples of the patch trains its head through ``norm_head``
    with REC's weight as a transposed view: the fused kernels read the weight row-major, so the view
    must reach them contiguous; the output and every gradient against the reference backend."""
    from costformer.models.costformer import RDACT

    torch.manual_seed(30)
    rdact = RDACT(8, 8, 2)
    for t in rdact.parameters():
        t.data.normal_(0, 0.2)
    cost = torch.randn(1, 8, 4, 10, 14, requires_grad=True)  # 10 x 14: padded to 12 x 16
    leaves = [cost, *rdact.parameters()]
    dy = torch.randn(cost.shape)
    runs = {}
    for backend in ("triton", "reference"):
        with use_backend(backend):
            out = rdact(cost)
            runs[backend] = (out, torch.autograd.grad(out, leaves, dy))
    (out, grads), (ref, ref_grads) = runs["triton"], runs["reference"]
    assert rel(out, ref) < 1e-5
    assert all(rel(g, r) < 1e-4 for g, r in zip(grads, ref_grads)), [rel(g, r) for g, r in zip(grads, ref_grads)]


def test_attention_block_trains_through_the_fused_norm_and_qkv(interpret_triton, op_calls):
    """The attention block's training composition takes the fused LN + qkv projection and the fused
    output projection + residual both ways, and its gradients (every parameter's, the bias table's) are
    the reference backend's; at E = 64 the qkv projection (N = 192) is wider than the fused backward
    takes and its composition runs."""
    attn_p, _ = block_params(8, 2, (2, 7, 7))
    attn_p = {key: v.requires_grad_() if isinstance(v, torch.Tensor) else v for key, v in attn_p.items()}
    x = torch.randn(1, 4, 9, 10, 8, requires_grad=True)
    leaves = [x] + [attn_p[key] for key in ("ln_weight", "ln_bias", "qkv_weight", "qkv_bias", "proj_weight",
                                             "proj_bias", "bias_table")]
    grads = {}
    for backend in ("triton", "reference"):
        with use_backend(backend):
            out = run_attention(attention_block, x, x, attn_p, 2, (2, 7, 7), (1, 3, 3))
            grads[backend] = torch.autograd.grad(out.square().sum(), leaves)
        if backend == "triton":  # LN + qkv and the output projection with its residual, each way
            assert op_calls == [tb_mod._norm_head_op] * 2 + [tb_mod._norm_head_backward_op] * 2, op_calls
    assert all(rel(a, b) < 1e-5 for a, b in zip(*grads.values()))
    op_calls.clear()
    wide, _ = block_params(64, 4, (1, 8, 8))
    xw = torch.randn(1, 1, 8, 8, 64, requires_grad=True)
    with use_backend("triton"):
        run_attention(attention_block, xw, xw, wide, 4, (1, 8, 8), (0, 0, 0))
    assert op_calls == [tb_mod._norm_head_op]  # the output projection only (64 x 64 fits its backward)


def test_fused_blocks_reason_says_why():
    x = torch.randn(1, 2, 3, 4, 8, requires_grad=True)
    with use_backend("triton"):
        assert "gradient" in tb_mod._fused_blocks_reason(x)
        with torch.no_grad():
            assert tb_mod._fused_blocks_reason(x) is None
            assert "channels" in tb_mod._fused_blocks_reason(torch.randn(1, 2, 3, 4, 96))
    with torch.no_grad(), use_backend("reference"):
        assert "reference" in tb_mod._fused_blocks_reason(x)


def test_opcheck(interpret_triton):
    attn_p, mlp_p = block_params(8, 2, (2, 7, 7))
    x = torch.randn(1, 3, 9, 10, 8)
    p = attn_p
    torch.library.opcheck(torch.ops.costformer.attention_block.default, (
        x, x.clone(), p["ln_weight"], p["ln_bias"], 1e-5, p["qkv_weight"], p["qkv_bias"], p["proj_weight"],
        p["proj_bias"], p["bias_table"], 2, [2, 7, 7], [1, 3, 3], 0.5, torch.float32))
    torch.library.opcheck(torch.ops.costformer.attention_block.default, (
        x, None, p["ln_weight"], p["ln_bias"], 1e-5, p["qkv_weight"], p["qkv_bias"], p["proj_weight"],
        p["proj_bias"], p["bias_table"], 2, [2, 1, 1], [0, 0, 0], 0.5, torch.float32))
    m = {k: v.requires_grad_() if isinstance(v, torch.Tensor) else v for k, v in mlp_p.items()}
    torch.library.opcheck(torch.ops.costformer.mlp_block.default, (
        x.clone().requires_grad_(), m["ln_weight"], m["ln_bias"], 1e-5, m["fc1_weight"], m["fc1_bias"],
        m["fc2_weight"], m["fc2_bias"], torch.float32, torch.float32))
    xs = torch.randn(2, 7, 8)
    torch.library.opcheck(torch.ops.costformer.norm_head.default, (
        xs.requires_grad_(), m["ln_weight"], m["ln_bias"], 1e-5, p["qkv_weight"].clone().requires_grad_(),
        p["qkv_bias"].clone().requires_grad_(), None, torch.float32, torch.float32))
    torch.library.opcheck(torch.ops.costformer.norm_head_backward.default, (
        torch.randn(2, 7, 24), xs.detach(), m["ln_weight"].detach(), m["ln_bias"].detach(), 1e-5, p["qkv_weight"],
        torch.float32))
    torch.library.opcheck(torch.ops.costformer.mlp_block_backward.default, (
        torch.randn(x.shape), x, *(m[k].detach() for k in ("ln_weight", "ln_bias")), 1e-5,
        *(m[k].detach() for k in ("fc1_weight", "fc1_bias", "fc2_weight")), torch.float32))


def test_block_launch_table(tmp_path, monkeypatch):
    """The measured launch table: entries come from benchmark rows only where a block-kernel
    variant gains enough, lookups match the exact key, and the table is off on the CPU and under
    an explicit COSTFORMER_WA_BLOCK_* setting."""
    lt = importlib.import_module("costformer.ops.block_launch_table")
    row = dict(name="case", dtype="float32", shape=[1, 8, 108, 144, 4], heads=1, head_dim=4, window_eff=[2, 7, 7],
               ms={"default": 1.0, "block_qsplit=2": 0.8, "bn=64": 0.5, "block_kv=window": 0.9},
               variants={"default": {}, "block_qsplit=2": {"block_qsplit": 2}, "bn=64": {"bn": 64},
                         "block_kv=window": {"block_kv": "window"}},
               err={"default": 1e-7, "block_qsplit=2": 1.5e-7, "bn=64": 1e-7, "block_kv=window": 1e-7})
    flat = dict(row, ms={"default": 1.0, "block_qsplit=2": 0.99})  # within MIN_GAIN: nothing written
    entries = lt.best_entries([row, flat], "Card X")
    assert len(entries) == 1 and entries[0]["variant"] == {"block_qsplit": 2}  # bn is not the block's own
    wrong = dict(row, err=dict(row["err"], **{"block_qsplit=2": 3e-2}))  # fastest but wrong: the next one
    assert [e["variant"] for e in lt.best_entries([wrong], "Card X")] == [{"block_kv": "window"}]
    assert lt.best_entries([dict(row, err={})], "Card X") == []  # no errors measured: nothing chosen
    path = tmp_path / "table.json"
    path.write_text(__import__("json").dumps({"entries": entries}))
    key = ((1, 8, 108, 144), (2, 7, 7), 1, 4)
    assert lt.lookup(*key, torch.float32, "Card X", path) == (("block_qsplit", 2),)
    assert lt.lookup(*key, torch.bfloat16, "Card X", path) == ()
    assert lt.lookup(*key, torch.float32, "Card Y", path) == ()
    assert lt.lookup((2, 8, 108, 144), (2, 7, 7), 1, 4, torch.float32, "Card X", path) == ()
    x = torch.zeros(1, 8, 108, 144, 4)
    assert lt.block_variant(x, (2, 7, 7), 1, 4, torch.float32) == ()  # CPU: the kernels' defaults


# ------------------------------------------------------------------------------------------ GPU


@pytest.mark.gpu
@pytest.mark.parametrize("impl", ["default", "tiles", "rows"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_gpu_paper_shapes(dtype, impl, paper_attention_cases, monkeypatch):
    """Every RDACT / RRT attention of the paper's shapes as a fused block, against the composition
    (fp32: the reference; bf16: the composition under autocast, against an fp32 reference), under
    the default mix (``launch_defaults.py``), the tile block everywhere and the row-wise one everywhere."""
    from conftest import force_kernel_family

    if impl != "default":
        force_kernel_family(monkeypatch, impl)
    failures = []
    for case in paper_attention_cases:
        b, d, h, w = case["shape"]
        c = case["heads"] * case["head_dim"]
        attn_p, mlp_p = block_params(c, case["heads"], case["window"], device="cuda")
        x = torch.randn(b, d, h, w, c, device="cuda")
        with use_backend("reference"):
            ref = run_attention(attention_block_reference, x, x, attn_p, case["heads"], case["window"], case["shift"])
            ref_mlp = run_mlp(mlp_block_reference, x, mlp_p)
        with torch.no_grad(), use_backend("auto"), torch.autocast("cuda", torch.bfloat16, enabled=dtype == torch.bfloat16):
            out = run_attention(attention_block, x, x, attn_p, case["heads"], case["window"], case["shift"])
            out_mlp = run_mlp(mlp_block, x, mlp_p)
        tol = 1e-4 if dtype == torch.float32 else 2e-2
        errs = (rel(out, ref), rel(out_mlp, ref_mlp))
        if not (torch.isfinite(out).all() and max(errs) < tol):
            failures.append((case["name"], errs))
    assert not failures, failures


@pytest.mark.gpu
def test_gpu_block_launch_table_changes_the_launch_only(tmp_path, monkeypatch):
    """A table entry reaches the kernel (another launch) and the result stays the default's."""
    lt = importlib.import_module("costformer.ops.block_launch_table")
    b, d, h, w, c, heads, window, shift = 1, 8, 27, 36, 8, 2, (2, 7, 7), (1, 3, 3)
    attn_p, _ = block_params(c, heads, window, device="cuda")
    x = torch.randn(b, d, h, w, c, device="cuda")
    with torch.no_grad(), use_backend("auto"):
        base = run_attention(attention_block, x, x, attn_p, heads, window, shift)
        for variant in ({"block_qsplit": 2}, {"block_kv": "window"}, {"block_bm": 16}):
            path = tmp_path / f"t{len(variant)}{list(variant)[0]}.json"
            key = lt.entry_key((b, d, h, w), window, heads, c // heads, "float32", torch.cuda.get_device_name(0))
            path.write_text(__import__("json").dumps({"entries": [{"key": key, "variant": variant}]}))
            monkeypatch.setattr(lt, "TABLE_PATH", path)
            assert lt.block_variant(x, window, heads, c // heads, torch.float32) == tuple(variant.items())
            out = run_attention(attention_block, x, x, attn_p, heads, window, shift)
            assert rel(out, base) < 1e-5, variant



@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_gpu_patch_embed_head_and_mlp(dtype):
    """RDACT's patch embedding and REC on the volume at PatchmatchNet's stage-3 and stage-1 volumes
    (1152x864), and the MLP block at E = 4, 8 and 16, against the fp32 reference (bf16: autocast)."""
    from costformer.ops.transformer_block import (
        patch_embed_norm, patch_embed_norm_reference, patch_norm_head, patch_norm_head_reference)

    torch.manual_seed(31)
    tol = 2e-5 if dtype == torch.float32 else 2e-2
    for (b, g, d, h, w), e in (((1, 8, 48, 108, 144), 8), ((1, 4, 8, 432, 576), 4)):
        k = g * 16
        cost = torch.randn(b, g, d, h, w, device="cuda")
        we, be = torch.randn(e, k, device="cuda") / k ** 0.5, torch.randn(e, device="cuda") * 0.1
        lw, lb = 1 + torch.randn(e, device="cuda") * 0.3, torch.randn(e, device="cuda") * 0.1
        wr, br = torch.randn(k, e, device="cuda") / e ** 0.5, torch.randn(k, device="cuda") * 0.1
        ref_tokens = patch_embed_norm_reference(cost, we, be, lw, lb, 1e-5, (4, 4))
        ref = patch_norm_head_reference(ref_tokens, lw, lb, 1e-5, wr, br, cost, (4, 4))
        tb = importlib.import_module("costformer.ops.transformer_block")
        with torch.no_grad(), use_backend("auto"):  # the kernels run, not the reference
            assert tb._patch_reason(cost, [4, 4], we, be, lw, lb, k) is None
            assert tb._patch_reason(cost, [4, 4], wr, br, lw, lb, k, ref_tokens) is None
        with torch.no_grad(), use_backend("auto"), torch.autocast("cuda", torch.bfloat16, enabled=dtype == torch.bfloat16):
            tokens = patch_embed_norm(cost, we, be, lw, lb, 1e-5, (4, 4))
            out = patch_norm_head(ref_tokens, lw, lb, 1e-5, wr, br, cost, (4, 4))
        assert rel(tokens, ref_tokens) < tol and rel(out - cost, ref - cost) < tol, (g, d, h, w)
    for shape in ((1, 8, 108, 144, 4), (1, 48, 27, 36, 8), (1, 1, 216, 288, 16)):
        _, mlp_p = block_params(shape[-1], 1, (1, 1, 1), device="cuda")
        x = torch.randn(shape, device="cuda")
        ref = run_mlp(mlp_block_reference, x, mlp_p)
        with torch.no_grad(), use_backend("auto"), torch.autocast("cuda", torch.bfloat16, enabled=dtype == torch.bfloat16):
            out = run_mlp(mlp_block, x, mlp_p)
        assert rel(out - x, ref - x) < tol, shape


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_gpu_mlp_block_fused_backward(dtype):
    """Training through the fused MLP block at CostFormer-PatchmatchNet's training shapes (640x512,
    batch 4: RDACT E = 4 and 8, RRT E = 8, 16 and 32): the output and every gradient against the
    fp32 composition (bf16: under autocast), and the same gradients on a second run (deterministic)."""
    torch.manual_seed(32)
    tol = 2e-5 if dtype == torch.float32 else 3e-2
    for shape in ((4, 8, 64, 80, 4), (4, 64, 16, 20, 8), (4, 1, 256, 320, 8), (4, 1, 128, 160, 16), (4, 1, 64, 80, 32)):
        _, mlp_p = block_params(shape[-1], 1, (1, 1, 1), device="cuda")
        mlp_p = {k: v.requires_grad_() if isinstance(v, torch.Tensor) else v for k, v in mlp_p.items()}
        x = torch.randn(shape, device="cuda", requires_grad=True)
        dy = torch.randn(shape, device="cuda")
        ref, ref_grads = _mlp_grads(mlp_block_reference, x, mlp_p, dy)
        runs = []
        for _ in range(2):
            with use_backend("auto"), torch.autocast("cuda", torch.bfloat16, enabled=dtype == torch.bfloat16):
                runs.append(_mlp_grads(mlp_block, x, mlp_p, dy))
        (out, grads), (_, again) = runs
        assert out.grad_fn is not None and "mlp_block" in type(out.grad_fn).__name__.lower(), type(out.grad_fn)
        assert rel(out - x, ref - x) < tol, shape
        assert all(rel(g, r) < tol for g, r in zip(grads, ref_grads)), (shape, [rel(g, r) for g, r in zip(grads, ref_grads)])
        assert all(torch.equal(a, b) for a, b in zip(grads, again)), shape


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_gpu_attention_block_trains_through_the_fused_norm_and_qkv(dtype):
    """Training shapes of CostFormer-PatchmatchNet (640x512, batch 4): DA-MSA1 at RDACT stage 3 (E 8)
    and stage 1 (E 4), the RRT's MSA at stage 3 (E 32): the block's gradients with the fused LN + qkv
    (backend ``auto``) against the reference backend's, the same bits on a second run."""
    torch.manual_seed(33)
    tol = 2e-5 if dtype == torch.float32 else 3e-2
    for shape, heads, window, shift in (((4, 64, 16, 20, 8), 2, (2, 7, 7), (1, 3, 3)),
                                        ((4, 8, 64, 80, 4), 1, (2, 7, 7), (1, 3, 3)),
                                        ((4, 1, 64, 80, 32), 2, (1, 8, 8), (0, 4, 4))):
        attn_p, _ = block_params(shape[-1], heads, window, device="cuda")
        attn_p = {k: v.requires_grad_() if isinstance(v, torch.Tensor) else v for k, v in attn_p.items()}
        x = torch.randn(shape, device="cuda", requires_grad=True)
        leaves = [x] + [attn_p[k] for k in ("ln_weight", "ln_bias", "qkv_weight", "qkv_bias", "proj_weight",
                                             "proj_bias", "bias_table")]
        runs = {}
        for backend in ("auto", "auto", "reference"):
            with use_backend(backend), torch.autocast("cuda", torch.bfloat16, enabled=dtype == torch.bfloat16):
                out = run_attention(attention_block, x, x, attn_p, heads, window, shift)
            runs.setdefault(backend, []).append(torch.autograd.grad(out.float().square().sum(), leaves))
        (fused, again), (ref,) = runs["auto"], runs["reference"]
        assert all(torch.equal(a, b) for a, b in zip(fused, again)), shape
        assert all(rel(a, b) < tol for a, b in zip(fused, ref)), (shape, [rel(a, b) for a, b in zip(fused, ref)])


def test_a_patch_head_runner_launches_for_its_device(monkeypatch):
    """The patch head's runner is built from meta tensors (their shapes and strides alone): its launch
    takes the rows a program of the device it is given (a GPU's measured 32, the interpreter's 256),
    never the meta tensors' device's."""
    import sys

    kernels = tb_mod._triton_kernels("cpu")
    ln = sys.modules[kernels.__name__ + ".linear_norm"]
    seen = []
    monkeypatch.setattr(ln, "launch", lambda kernel, grid, *args, **kw: seen.append((grid, kw["BM"])))
    cost = torch.empty(1, 4, 2, 8, 8, device="meta")  # [B, G, D, H, W], patch 4x4: K = G·16 = 64
    tokens = torch.empty(1, 2, 2, 2, 8, device="meta")
    for device in (torch.device("cuda"), torch.device("cpu")):
        run = kernels.patch_linear_norm_runner(tokens, cost, cost, (4, 4), (64, 8), torch.float32, 1e-5, True, device)
        run(*[None] * 7)
    assert seen == [((1,), ln.LN_PATCH_HEAD_ROWS), ((1,), 256)]
