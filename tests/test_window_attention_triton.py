"""The ``triton`` backend of :func:`costformer.ops.window_attention` against the reference.

CPU: the kernels run under Triton's interpreter (``TRITON_INTERPRET=1``; CPU tensors always get
an interpreted copy of the kernels, see ``_triton_kernels``), fp32, small shapes: odd sizes,
shift on and off, padding, shrunken windows, batch > 1, heads > 1, non-contiguous q/k/v and
incoming gradients; forward and the q, k, v, bias-table gradients by relative norm error on
fresh random inputs; opcheck; torch.compile(fullgraph=True).
GPU (``-m gpu``): every paper shape (benchmarks/bench_window_attention.py) in fp32 and bf16.
"""
from __future__ import annotations

import importlib
import os

import pytest
import torch

from costformer.backend import BackendUnavailable, resolve, use_backend
from costformer.ops import bias_table_size, window_attention, window_attention_reference

wa_mod = importlib.import_module("costformer.ops.window_attention")

FP32_TOL = 2e-5

# The interpreter computes on NumPy: an overflow or NaN there means a kernel read memory it
# should not (a masked-off lane past a buffer) or formed inf - inf; fail instead of warning.
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-30)).item()


def make_inputs(shape, heads, head_dim, window, dtype=torch.float32, device="cpu", noncontig=True):
    """Random q, k, v as ``qkv(x).split`` views (non-contiguous) of one leaf, and a random table."""
    b, d, h, w = shape
    c = heads * head_dim
    if noncontig:
        base = torch.randn(b, d, h, w, 3 * c, dtype=dtype, device=device, requires_grad=True)
        q, k, v = base.split(c, -1)
        leaves = [base]
    else:
        q, k, v = (torch.randn(b, d, h, w, c, dtype=dtype, device=device, requires_grad=True) for _ in range(3))
        leaves = [q, k, v]
    table = (torch.randn(bias_table_size(window), heads, device=device) * 0.5).to(dtype).requires_grad_()
    return q, k, v, table, leaves


def fused_vs_reference(shape, heads, head_dim, window, shift, scale=None, dtype=torch.float32, device="cpu",
                       noncontig=True, grad_noncontig=True):
    """Fused first (so no freed reference buffer can pose as its output), then the reference."""
    q, k, v, table, leaves = make_inputs(shape, heads, head_dim, window, dtype, device, noncontig)
    params = leaves + [table]
    out = wa_mod.window_attention_triton(q, k, v, table, heads, window, shift, scale)
    if grad_noncontig:  # a non-contiguous incoming gradient (transposed storage)
        g = torch.randn(out.shape[::-1], dtype=dtype, device=device).permute(4, 3, 2, 1, 0)
    else:
        g = torch.randn_like(out)
    grads = torch.autograd.grad(out, params, g)
    ref = window_attention_reference(q, k, v, table, heads, window, shift, scale)
    ref_grads = torch.autograd.grad(ref, params, g)
    assert torch.isfinite(out).all() and all(torch.isfinite(x).all() for x in grads)
    errs = {"out": rel(out, ref)}
    for name, a, b in zip([f"d{i}" for i in range(len(leaves))] + ["dtable"], grads, ref_grads):
        errs[name] = rel(a, b)
    return errs


CPU_CASES = [
    # shape (B, D, H, W), heads, head_dim, window, shift
    pytest.param((1, 4, 9, 10), 1, 4, (2, 7, 7), (1, 3, 3), id="damsa1-shift-pad"),
    pytest.param((2, 3, 8, 9), 2, 4, (2, 7, 7), (0, 0, 0), id="damsa1-batch2-heads2-pad"),
    pytest.param((1, 1, 5, 9), 1, 4, (2, 7, 7), (1, 3, 3), id="damsa1-shrunk-d-h"),
    pytest.param((2, 5, 3, 4), 2, 4, (2, 1, 1), (1, 0, 0), id="damsa2-shift-oddD"),
    pytest.param((1, 3, 3, 5), 2, 3, (4, 1, 1), (2, 0, 0), id="depth-shrunk-4to3-hd3"),
    pytest.param((1, 1, 11, 13), 1, 16, (1, 8, 8), (0, 4, 4), id="rrt-shift-pad-hd16-dot"),
    pytest.param((2, 1, 9, 7), 2, 8, (1, 8, 8), (0, 4, 4), id="rrt-shrunk-w-hd8"),
    pytest.param((1, 3, 5, 6), 2, 20, (2, 3, 3), (1, 1, 2), id="hd20-padded-dot"),
]


@pytest.mark.parametrize("shape,heads,head_dim,window,shift", CPU_CASES)
def test_interpreter_matches_reference(interpret_triton, shape, heads, head_dim, window, shift):
    errs = fused_vs_reference(shape, heads, head_dim, window, shift)
    assert max(errs.values()) < FP32_TOL, errs


@pytest.mark.parametrize("shape,heads,head_dim,window,shift", [
    pytest.param((1, 2, 8, 9), 2, 4, (2, 7, 7), (1, 3, 3), id="damsa1-rows-fwd-bwd"),
    pytest.param((2, 5, 3, 4), 2, 4, (2, 1, 1), (1, 0, 0), id="damsa2-rows-fwd-tile-bwd"),
    pytest.param((1, 2, 4, 5), 1, 32, (2, 3, 3), (1, 1, 1), id="hd32-tiles-dense-bias"),
])
def test_op_with_the_measured_kernel_mix(interpret_triton, monkeypatch, shape, heads, head_dim, window, shift):
    """The op as the GPU launches it (``launch_defaults.py``: the row-wise forward on windows with
    depth, the row-wise backward on DA-MSA1's, the dense bias tile at head dim 32), forward and
    every gradient against the reference."""
    from costformer.ops import launch_defaults

    monkeypatch.undo()  # the measured rule, not interpret_triton's tile kernels
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    assert launch_defaults.attention_variant(window, head_dim)  # not the kernels' own default launch
    errs = fused_vs_reference(shape, heads, head_dim, window, shift)
    assert max(errs.values()) < FP32_TOL, errs


@pytest.mark.parametrize("fwd_bm,bn,qsplit,hsplit", [(32, 64, 1, 1), (128, 32, 1, 1), (128, 128, 1, 1), (32, 32, 3, 2)])
def test_forward_chunking_variants(interpret_triton, fwd_bm, bn, qsplit, hsplit):
    """The online-softmax forward at other query / key chunk sizes: many key chunks (a row's keys
    split over them, some chunks wholly masked for a row), one chunk, and G > 1 windows per tile;
    query chunks and heads spread over programs (a split that does not divide is rounded down)."""
    kernels = wa_mod._triton_kernels("cpu")
    for shape, heads, hd, window, shift in (((1, 4, 9, 10), 2, 4, (2, 7, 7), (1, 3, 3)),
                                            ((2, 5, 3, 4), 2, 4, (2, 1, 1), (1, 0, 0)),
                                            ((1, 2, 5, 6), 1, 8, (2, 2, 2), (1, 1, 1))):
        q, k, v, table, _ = make_inputs(shape, heads, hd, window)
        win, sh = wa_mod._shrunk(q.shape, window, shift)
        out = kernels.forward(q.detach(), k.detach(), v.detach(), table.detach(), heads, win, sh, list(window),
                              hd ** -0.5, variant=(("bn", bn), ("fwd_bm", fwd_bm), ("fwd_qsplit", qsplit),
                                                   ("fwd_hsplit", hsplit)))
        ref = window_attention_reference(q, k, v, table, heads, window, shift)
        assert rel(out, ref) < FP32_TOL, (shape, window)


def test_dense_bias_variant(interpret_triton):
    """The sweep's ``bias="dense"`` variant (a [heads, N_PAD, N_PAD] tile instead of the per-pair
    table gather): forward and backward, shifted and padded 3D windows and G > 1 small windows."""
    for shape, heads, hd, window, shift in (((1, 4, 9, 10), 2, 4, (2, 7, 7), (1, 3, 3)),
                                            ((2, 5, 3, 4), 2, 4, (2, 1, 1), (1, 0, 0))):
        q, k, v, table, _ = make_inputs(shape, heads, hd, window)
        q, k, v, table = (t.detach() for t in (q, k, v, table))
        win, sh = wa_mod._shrunk(q.shape, window, shift)
        kernels = wa_mod._triton_kernels("cpu")
        args = (q, k, v, table, heads, win, sh, list(window), hd ** -0.5)
        out = kernels.forward(*args, variant=(("bias", "dense"),))
        assert rel(out, kernels.forward(*args)) < FP32_TOL
        assert rel(out, window_attention_reference(q, k, v, table, heads, window, shift)) < FP32_TOL
        g = torch.randn_like(out)
        dense = kernels.backward(g, *args, True, variant=(("bias", "dense"),))
        for a, b in zip(dense, kernels.backward(g, *args, True)):
            assert rel(a, b) < FP32_TOL, shape


ROWS_CASES = [  # small: the interpreter walks the keys one at a time
    pytest.param((1, 2, 8, 9), 2, 4, (2, 7, 7), (1, 3, 3), "table", id="damsa1-shift-pad-heads2"),
    pytest.param((2, 1, 5, 9), 1, 4, (2, 7, 7), (1, 3, 3), "table", id="damsa1-shrunk-batch2"),
    pytest.param((1, 2, 5, 6), 2, 4, (2, 3, 3), (1, 1, 2), "dense", id="3d-shift-pad-dense-bias"),
    pytest.param((2, 5, 3, 4), 2, 4, (2, 1, 1), (1, 0, 0), "table", id="damsa2-many-windows-per-tile"),
    pytest.param((1, 3, 3, 5), 2, 3, (4, 1, 1), (2, 0, 0), "table", id="depth-shrunk-hd3-masked-chunk"),
    pytest.param((1, 1, 5, 7), 1, 16, (1, 4, 4), (0, 2, 2), "table", id="2d-hd16-four-chunks"),
    pytest.param((1, 1, 7, 9), 2, 8, (1, 8, 8), (0, 4, 4), "table", id="rrt-shrunk-hd8-two-chunks"),
    pytest.param((1, 2, 4, 5), 1, 12, (2, 3, 3), (1, 1, 2), "table", id="hd12-three-chunks"),
]
# 32-row tiles and one program on the CPU (rows_per_sm 2): every tile of a call goes through one scratch slot
ROWS_ONE_PROGRAM = (("rows_block", 32), ("rows_per_sm", 2))


def kernel_inputs(shape, heads, head_dim, window, shift):
    """Detached random q, k, v, table and the shrunken window and shift, for direct kernel calls."""
    q, k, v, table, _ = make_inputs(shape, heads, head_dim, window)
    win, sh = wa_mod._shrunk(q.shape, window, shift)
    return q.detach(), k.detach(), v.detach(), table.detach(), win, sh


@pytest.mark.parametrize("shape,heads,head_dim,window,shift,bias", ROWS_CASES)
def test_rows_forward_matches_reference(interpret_triton, shape, heads, head_dim, window, shift, bias):
    """The row-wise forward (one query per thread, the keys walked one at a time; variant
    ``fwd="rows"``): G > 1 windows per tile, head dims in 1-4 chunks (a masked one at HD = 3),
    shift regions, padding, shrunken windows, both bias layouts; one program takes every tile
    through its scratch slot."""
    kernels = wa_mod._triton_kernels("cpu")
    q, k, v, table, win, sh = kernel_inputs(shape, heads, head_dim, window, shift)
    variant = (("fwd", "rows"), ("bias", bias)) + ROWS_ONE_PROGRAM
    plan = kernels._plan(tuple(q.shape[1:4]), tuple(win), tuple(sh), window, heads, head_dim, torch.float32,
                         kernels._freeze(variant))
    assert plan["fwd_impl"] == "rows"
    out = kernels.forward(q, k, v, table, heads, win, sh, list(window), head_dim ** -0.5, variant=variant)
    ref = window_attention_reference(q, k, v, table, heads, window, shift)
    assert torch.isfinite(out).all() and rel(out, ref) < FP32_TOL


@pytest.mark.parametrize("shape,heads,head_dim,window,shift,bias", [
    pytest.param((1, 2, 5, 6), 2, 4, (2, 3, 3), (1, 1, 2), "table", id="3d-shift-pad-heads2"),
    pytest.param((1, 2, 5, 6), 2, 4, (2, 3, 3), (1, 1, 2), "dense", id="3d-shift-pad-dense-bias"),
    pytest.param((2, 5, 3, 4), 2, 4, (2, 1, 1), (1, 0, 0), "table", id="damsa2-many-windows-per-tile"),
    pytest.param((1, 3, 3, 5), 2, 3, (4, 1, 1), (2, 0, 0), "table", id="depth-shrunk-hd3-masked-chunk"),
    pytest.param((1, 1, 5, 7), 1, 16, (1, 4, 4), (0, 2, 2), "table", id="2d-hd16-four-chunks"),
    pytest.param((1, 2, 3, 3), 1, 12, (2, 3, 3), (0, 0, 0), "table", id="hd12-three-chunks-one-window"),
])
def test_rows_backward_matches_reference(interpret_triton, shape, heads, head_dim, window, shift, bias):
    """The row-wise backward (variant ``bwd="rows"``): dq from the queries' pass, dk, dv and the
    bias partial from the keys' pass, one program for every tile (so its partial takes every
    tile's dS), with and without the bias gradient (the latter leaves it zero)."""
    kernels = wa_mod._triton_kernels("cpu")
    q, k, v, table, win, sh = kernel_inputs(shape, heads, head_dim, window, shift)
    q, k, v, table = (t.requires_grad_() for t in (q, k, v, table))
    g = torch.randn(q.shape)
    variant = (("bwd", "rows"), ("bias", bias)) + ROWS_ONE_PROGRAM
    args = (g, q.detach(), k.detach(), v.detach(), table.detach(), heads, win, sh, list(window), head_dim ** -0.5)
    got = kernels.backward(*args, True, variant=variant)
    ref = torch.autograd.grad(window_attention_reference(q, k, v, table, heads, window, shift), (q, k, v, table), g)
    for name, a, b in zip(("dq", "dk", "dv", "dtable"), got, ref):
        assert torch.isfinite(a).all() and rel(a, b) < FP32_TOL, name
    no_bias = kernels.backward(*args, False, variant=variant)
    assert all(rel(a, b) < FP32_TOL for a, b in zip(no_bias[:3], ref[:3])) and not no_bias[3].any()


def test_rows_forward_no_nan_and_fallback(interpret_triton):
    """Heavy padding and large logits give no NaN in the row-wise forward; head dims above 16
    (more than four chunks) take the tile kernel instead, and a bad knob is refused."""
    kernels = wa_mod._triton_kernels("cpu")
    q, k, v, table, win, sh = kernel_inputs((1, 2, 8, 8), 1, 4, (2, 7, 7), (1, 3, 3))
    out = kernels.forward(q * 30, k, v, table, 1, win, sh, [2, 7, 7], 0.5, variant=(("fwd", "rows"),))
    assert torch.isfinite(out).all()
    assert rel(out, window_attention_reference(q * 30, k, v, table, 1, (2, 7, 7), (1, 3, 3), 0.5)) < FP32_TOL
    q, k, v, table, win, sh = kernel_inputs((1, 2, 4, 4), 1, 4, (2, 3, 3), (1, 1, 1))  # second window row: one real row
    grads = kernels.backward(torch.randn_like(q), q * 30, k, v, table, 1, win, sh, [2, 3, 3], 0.5, True,
                             variant=(("bwd", "rows"),))
    assert all(torch.isfinite(x).all() for x in grads)
    assert kernels._plan((3, 5, 6), (2, 3, 3), (1, 1, 2), (2, 3, 3), 2, 20, torch.float32, (("fwd", "rows"),))[
        "fwd_impl"] == "tiles"
    with pytest.raises(ValueError, match="variant fwd"):
        kernels._plan((3, 5, 6), (2, 3, 3), (1, 1, 2), (2, 3, 3), 2, 4, torch.float32, (("fwd", "row"),))


def test_head_dim_padding_follows_tritons_dot_rule(interpret_triton):
    """fp32 head dims pad to tl.dot's smallest K for 32-bit inputs (8 in this Triton), 16-bit ones
    to 16; the old padding (variant ``min_k=16``) gives the same forward and backward."""
    kernels = wa_mod._triton_kernels("cpu")
    k32 = kernels._min_dot_k(32)
    assert k32 in (8, 16) and kernels._min_dot_k(16) == 16
    plan = kernels._plan((4, 9, 10), (2, 7, 7), (1, 3, 3), (2, 7, 7), 2, 4, torch.float32)
    assert plan["hdp"] == k32
    assert kernels._plan((4, 9, 10), (2, 7, 7), (1, 3, 3), (2, 7, 7), 2, 4, torch.bfloat16)["hdp"] == 16
    assert kernels._dot_pad(24, torch.float32) == 32 and kernels._dot_pad(4, torch.float32, 16) == 16
    q, k, v, table, _ = make_inputs((1, 4, 9, 10), 2, 4, (2, 7, 7))
    q, k, v, table = (t.detach() for t in (q, k, v, table))
    win, sh = wa_mod._shrunk(q.shape, (2, 7, 7), (1, 3, 3))
    args = (q, k, v, table, 2, win, sh, [2, 7, 7], 0.5)
    out = kernels.forward(*args)
    assert rel(out, kernels.forward(*args, variant=(("min_k", 16),))) < FP32_TOL
    g = torch.randn_like(out)
    for a, b in zip(kernels.backward(g, *args, True), kernels.backward(g, *args, True, variant=(("min_k", 16),))):
        assert rel(a, b) < FP32_TOL


def test_interpreter_contiguous_inputs_custom_scale(interpret_triton):
    errs = fused_vs_reference((1, 2, 5, 6), 2, 4, (2, 3, 3), (1, 1, 1), scale=0.37, noncontig=False,
                              grad_noncontig=False)
    assert max(errs.values()) < FP32_TOL, errs


@pytest.mark.parametrize("case", [0, 5], ids=lambda i: CPU_CASES[i].id)
def test_interpreter_fp16_runs_the_16bit_kernels(interpret_triton, case):
    """fp16 runs the kernels with 16-bit operands in the interpreter (bf16 is upcast there): the
    backward's keys-x-queries products (no dot result transposed), forward and gradients."""
    shape, heads, head_dim, window, shift = CPU_CASES[case].values
    errs = fused_vs_reference(shape, heads, head_dim, window, shift, dtype=torch.float16)
    assert max(errs.values()) < 5e-3, errs


@pytest.mark.parametrize("case", [0, 3, 5], ids=lambda i: CPU_CASES[i].id)
def test_interpreter_bf16_matches_reference(interpret_triton, case):
    """bf16 (as autocast hands the attention): the interpreter has no bf16 arithmetic, so the op
    runs its kernels in fp32 there; before that it returned ~1e9 (whole-model bf16 check on CPU)."""
    shape, heads, head_dim, window, shift = CPU_CASES[case].values
    errs = fused_vs_reference(shape, heads, head_dim, window, shift, dtype=torch.bfloat16)
    assert max(errs.values()) < 2e-2, errs


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_no_nan_with_heavy_padding(interpret_triton, dtype):
    # H = 8 with window 7: the second window row holds one real row and six padded ones;
    # large logits stress the softmax.
    q, k, v, table, leaves = make_inputs((1, 2, 8, 8), 1, 4, (2, 7, 7), dtype=dtype)
    qs = q * 30
    out = wa_mod.window_attention_triton(qs, k, v, table, 1, (2, 7, 7), (1, 3, 3))
    ref = window_attention_reference(qs, k, v, table, 1, (2, 7, 7), (1, 3, 3))
    assert torch.isfinite(out).all()
    assert rel(out, ref) < (FP32_TOL if dtype == torch.float32 else 2e-2)
    grads = torch.autograd.grad(out.square().sum(), leaves + [table])
    assert all(torch.isfinite(g).all() for g in grads)


def test_backend_switch(interpret_triton, monkeypatch):
    q, k, v, table, _ = make_inputs((1, 2, 3, 4), 1, 4, (2, 2, 2))
    with use_backend("triton"):
        out = window_attention(q, k, v, table, 1, (2, 2, 2), (1, 1, 1))
    ref = window_attention_reference(q, k, v, table, 1, (2, 2, 2), (1, 1, 1))
    assert rel(out, ref) < FP32_TOL
    # auto on the CPU stays on the reference
    assert resolve("window_attention", q, k, v, table, 1, (2, 2, 2), (1, 1, 1))[0] == "reference"
    # reasons
    assert wa_mod._triton_can_run(q.double(), k.double(), v.double(), table, 1, (2, 2, 2)) is not None
    big = torch.randn(1, 2, 8, 9, 4)
    assert wa_mod._triton_can_run(big, big, big, torch.zeros(bias_table_size((2, 8, 9)), 1), 1, (2, 8, 9)) is not None
    monkeypatch.delenv("TRITON_INTERPRET")
    reason = wa_mod._triton_can_run(q, k, v, table, 1, (2, 2, 2))
    assert reason is not None and "TRITON_INTERPRET" in reason
    with use_backend("triton"), pytest.raises(BackendUnavailable):
        window_attention(q, k, v, table, 1, (2, 2, 2))


def test_opcheck(interpret_triton):
    q, k, v, table, _ = make_inputs((1, 3, 3, 5), 2, 4, (2, 2, 2))
    args = (q, k, v, table, 2, [2, 2, 2], [1, 1, 1], 0.5)
    torch.library.opcheck(torch.ops.costformer.window_attention.default, args)
    g = torch.randn(q.shape)
    bargs = (g, q.detach(), k.detach(), v.detach(), table.detach(), 2, [2, 2, 2], [1, 1, 1], 0.5, True)
    torch.library.opcheck(torch.ops.costformer.window_attention_backward.default, bargs,
                          test_utils=("test_schema", "test_faketensor"))


def test_compile_fullgraph(interpret_triton):
    q, k, v, table, leaves = make_inputs((1, 2, 4, 5), 1, 4, (2, 3, 3))

    def layer(q, k, v, table):
        with use_backend("triton"):
            return window_attention(q, k, v, table, 1, (2, 3, 3), (1, 1, 1)).square().sum()

    torch._dynamo.reset()
    compiled = torch.compile(layer, fullgraph=True, backend="aot_eager")
    loss = compiled(q, k, v, table)
    grads = torch.autograd.grad(loss, leaves + [table])
    ref = window_attention_reference(q, k, v, table, 1, (2, 3, 3), (1, 1, 1)).square().sum()
    ref_grads = torch.autograd.grad(ref, leaves + [table])
    assert rel(loss, ref) < FP32_TOL
    assert all(rel(a, b) < FP32_TOL for a, b in zip(grads, ref_grads))


# ------------------------------------------------------------------------------------------ GPU


GPU_TOL = {torch.float32: 2e-5, torch.bfloat16: 2e-2}


@pytest.mark.gpu
@pytest.mark.parametrize("impl", ["default", "tiles", "rows"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_gpu_paper_shapes(dtype, impl, paper_attention_cases, monkeypatch):
    """Every paper shape, forward and backward, under the default mix (``launch_defaults.py``), the
    tile kernels everywhere and the row-wise ones everywhere (head dims above 16 fall back to the
    tiles): each family is the default on some shape, so each must hold on all."""
    from conftest import force_kernel_family

    if impl != "default":
        force_kernel_family(monkeypatch, impl)
    failures = []
    for case in paper_attention_cases:
        try:
            errs = fused_vs_reference(case["shape"], case["heads"], case["head_dim"], case["window"], case["shift"],
                                      dtype=dtype, device="cuda")
        except Exception as e:  # a fault poisons the context: name the case it came from
            raise AssertionError(f"{case['name']} ({impl}, {dtype}) raised {e!r}; earlier failures: {failures}") from e
        if not max(errs.values()) < GPU_TOL[dtype]:
            failures.append((case["name"], errs))
    assert not failures, failures


@pytest.mark.gpu
def test_gpu_bias_grad_deterministic_and_auto():
    q, k, v, table, leaves = make_inputs((1, 8, 108, 144), 1, 4, (2, 7, 7), device="cuda")
    assert resolve("window_attention", q, k, v, table, 1, (2, 7, 7), (1, 3, 3))[0] == "triton"
    g = torch.randn(q.shape, device="cuda")
    runs = []
    for _ in range(2):
        out = window_attention(q, k, v, table, 1, (2, 7, 7), (1, 3, 3))
        runs.append(torch.autograd.grad(out, [table], g)[0])
    assert torch.equal(runs[0], runs[1])


@pytest.mark.gpu
def test_gpu_16bit_with_gradients():
    """bf16, shifted 2x7x7 at RDACT stage 3 (a case Triton 3.4-3.6 once miscompiled on Hopper, where
    the backward transposed 16-bit dot results) runs the kernels under auto with gradients and
    matches the reference."""
    q, k, v, table, leaves = make_inputs((1, 48, 27, 36), 2, 4, (2, 7, 7), torch.bfloat16, "cuda")
    args = (q, k, v, table, 2, (2, 7, 7), (1, 3, 3))
    assert resolve("window_attention", *args)[0] == "triton"
    errs = fused_vs_reference((1, 48, 27, 36), 2, 4, (2, 7, 7), (1, 3, 3), dtype=torch.bfloat16, device="cuda")
    assert max(errs.values()) < GPU_TOL[torch.bfloat16], errs


def _sanitize_script():
    """``benchmarks/sanitize_window_attention.py`` as a module (it is a script, not part of the package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "sanitize_window_attention.py"
    spec = importlib.util.spec_from_file_location("sanitize_window_attention", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_sanitize_compare_flags_wrong_launches_and_locate_finds_the_wrong_token(capsys):
    """The GPU check's own logic, on the CPU: ``compared`` calls a launch wrong past its dtype's
    tolerance, on a non-finite value or on repeats that differ; ``locate`` finds the one token a
    broken backward gets wrong, and no other."""
    script = _sanitize_script()
    want = tuple(torch.randn(2, 3) for _ in range(3))
    close = tuple(w * (1 + 1e-6) for w in want)
    assert not script.compared([close, close], want, False, torch.float32)[1]
    assert script.compared([tuple(w * 1.01 for w in want)], want, False, torch.float32)[1]
    assert not script.compared([tuple(w * 1.001 for w in want)], want, False, torch.bfloat16)[1]
    assert script.compared([close, want], want, False, torch.float32)[1]  # repeats differ
    nan = (want[0], want[1], torch.full_like(want[2], float("nan")))
    assert script.compared([nan], want, False, torch.float32)[1]

    kernels = wa_mod._triton_kernels("cpu")

    class OneWrongToken:
        def backward(self, *args):
            dq, dk, dv, dtable = kernels.backward(*args)
            dv = dv.clone()
            dv[0, 1, 2, 3] += 10.0
            return dq, dk, dv, dtable

    shape, heads, head_dim, window, shift = (1, 3, 5, 4), 2, 4, (2, 3, 3), (1, 1, 1)
    q, k, v, table, _ = make_inputs(shape, heads, head_dim, window)
    q, k, v, table = (t.detach() for t in (q, k, v, table))
    grad_out = torch.randn(q.shape)
    win, _ = wa_mod.effective_window(shape[1:], window, shift)
    variant = dict(wa_mod.attention_variant(win, head_dim))
    script.locate(OneWrongToken(), grad_out, q, k, v, table, heads, window, shift, variant, others=())
    printed = capsys.readouterr().out
    assert "tokens with a wrong dv: 1 of 60" in printed, printed
    assert "worst tokens (b, d, h, w): [(0, 1, 2, 3)," in printed, printed


@pytest.mark.gpu
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-4), (torch.bfloat16, 1e-2)], ids=["fp32", "bf16"])
def test_gpu_rows_backward_matches_the_reference_at_rdact_training_shapes(dtype, tol):
    """The row-wise backward of RDACT's four DA-MSA1 training calls (640x512, batch 4; the
    model's q, k, v split from one qkv), shifted and not, with and without the bias gradient, at
    4 and 8 programs per SM: every gradient within tol of the float32 reference, finite, and the
    same bits on a second call (bf16 without the bias gradient once gave inf at stage 1)."""
    from costformer.ops import effective_window
    from costformer.ops.launch_defaults import attention_variant

    kernels = wa_mod._triton_kernels("cuda")
    for shape, heads in (((4, 64, 16, 20), 2), ((4, 32, 16, 20), 2), ((4, 16, 32, 40), 2), ((4, 8, 64, 80), 1)):
        c = heads * 4
        qkv = torch.randn(*shape, 3 * c, device="cuda").to(dtype)
        q, k, v = qkv.split(c, -1)
        grad_out = torch.randn(q.shape, device="cuda").to(dtype)
        for shift in ((1, 3, 3), (0, 0, 0)):
            table = (torch.randn(bias_table_size((2, 7, 7)), heads, device="cuda") * 0.5).to(dtype)
            leaves = [t.detach().float().requires_grad_() for t in (q, k, v, table)]
            wa_mod.clear_reference_caches()  # its masks built anew: an earlier launch's stray write would pose as a fault
            want = torch.autograd.grad(window_attention_reference(*leaves, heads, (2, 7, 7), shift),
                                       leaves, grad_out.float())
            win, sh = effective_window(shape[1:], (2, 7, 7), shift)
            for per_sm in (4, 8):
                for need_dbias in (True, False):
                    variant = {**dict(attention_variant(win, 4)), "rows_per_sm": per_sm}
                    got = [kernels.backward(grad_out, q, k, v, table, heads, win, sh, [2, 7, 7], 0.5, need_dbias,
                                            variant) for _ in range(2)]
                    case = f"{shape} shift {shift} per_sm {per_sm} dbias {need_dbias}"
                    for i in range(4 if need_dbias else 3):
                        assert torch.isfinite(got[0][i]).all(), case
                        assert torch.equal(got[0][i], got[1][i]), case
                        assert rel(got[0][i], want[i]) <= tol, (case, i, rel(got[0][i], want[i]))


@pytest.mark.gpu
def test_gpu_rows_backward_reads_only_its_tensors():
    """The row-wise backward at RDACT's training shapes and several program counts, under
    compute-sanitizer's memory checker (``benchmarks/sanitize_window_attention.py --quick``): no
    access outside the tensors it was given. The checker has found such reads (bf16, RDACT stage
    3, some program counts; docs/performance.md): until they are mended this test may fail."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    sanitizer = shutil.which("compute-sanitizer")
    if sanitizer is None:
        pytest.skip("compute-sanitizer is not on the PATH")
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "sanitize_window_attention.py"
    env = dict(os.environ, PYTORCH_NO_CUDA_MEMORY_CACHING="1")
    run = subprocess.run([sanitizer, "--tool", "memcheck", "--error-exitcode", "3", "--print-limit", "5",
                          sys.executable, str(script), "--quick"], env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]


@pytest.mark.gpu
def test_gpu_compile_fullgraph_inductor():
    q, k, v, table, leaves = make_inputs((2, 4, 16, 20), 2, 4, (2, 7, 7), device="cuda")

    def layer(q, k, v, table):
        return torch.ops.costformer.window_attention(q, k, v, table, 2, [2, 7, 7], [1, 3, 3], 0.5).square().sum()

    torch._dynamo.reset()
    loss = torch.compile(layer, fullgraph=True)(q, k, v, table)
    grads = torch.autograd.grad(loss, leaves + [table])
    ref = window_attention_reference(q, k, v, table, 2, (2, 7, 7), (1, 3, 3), 0.5).square().sum()
    ref_grads = torch.autograd.grad(ref, leaves + [table])
    assert rel(loss, ref) < 1e-5
    assert all(rel(a, b) < 1e-5 for a, b in zip(grads, ref_grads))
