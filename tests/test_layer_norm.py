"""LayerNorm over a token's channels (``costformer.ops.layer_norm``): the fused Triton kernels
against ``F.layer_norm``.

CPU: the kernels under TRITON_INTERPRET=1 (set below before they are first imported) on small odd
shapes (E = 4 to 64 and a non-power of two, rows not a multiple of a program's), float32 and
bfloat16, plain and under autocast: output, the gradients of x, weight and bias; a constant row (no
NaN); float64 gradcheck of the reference; opcheck of both custom ops; the transformer layer's
training path through either backend; the backend switch and its reasons.
GPU (pytest -m gpu): CostFormer-PatchmatchNet's training shapes, fp32 and bf16, and opcheck.
"""
from __future__ import annotations

import importlib
import os

import pytest
import torch
import torch.nn.functional as F

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

from costformer import backend as bk  # noqa: E402
from costformer.ops import layer_norm, layer_norm_reference  # noqa: E402

from conftest import interpreter_only as interp, rel  # noqa: E402

lnmod = importlib.import_module("costformer.ops.layer_norm")  # (costformer.ops.layer_norm is the function)


def inputs(shape, seed=0, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    e = shape[-1]
    x = torch.randn(shape, generator=g) * 2 + 0.7
    w = 1 + 0.3 * torch.randn(e, generator=g)
    b = 0.2 * torch.randn(e, generator=g)
    dy = torch.randn(shape, generator=g)
    return [t.to(device) for t in (x, w, b, dy)]


def both(x, w, b, dy, dtype=torch.float32, autocast=False):
    """(fused, reference): each (y, dx, dweight, dbias)."""
    out = []
    for backend in ("triton", "reference"):
        leaves = [x.to(dtype).requires_grad_(True), w.clone().requires_grad_(True), b.clone().requires_grad_(True)]
        with torch.autocast(x.device.type, torch.bfloat16, enabled=autocast):
            y = layer_norm(*leaves, 1e-5, backend=backend)
        grads = torch.autograd.grad(y, leaves, dy.to(y.dtype))
        out.append((y,) + grads)
    return out


@interp
@pytest.mark.parametrize("shape", [(2, 5, 8), (3, 7, 4), (1, 3, 5, 16), (2, 4, 2, 3, 64), (37, 12)])
def test_fused_equals_f_layer_norm_fp32(shape):
    fused, ref = both(*inputs(shape))
    assert fused[0].dtype == torch.float32 and fused[0].shape == ref[0].shape
    for name, a, r in zip(("y", "dx", "dweight", "dbias"), fused, ref):
        assert rel(a, r) <= 2e-6, name


@interp
def test_bf16_input_plain_and_under_autocast():
    x, w, b, dy = inputs((3, 9, 32), seed=1)
    fused, ref = both(x, w, b, dy, dtype=torch.bfloat16)
    assert fused[0].dtype == ref[0].dtype == torch.bfloat16 and fused[1].dtype == torch.bfloat16
    for name, a, r in zip(("y", "dx", "dweight", "dbias"), fused, ref):
        assert rel(a, r) <= 1e-2, name
    fused, ref = both(x, w, b, dy, dtype=torch.bfloat16, autocast=True)  # CPU autocast leaves LayerNorm alone
    assert fused[0].dtype == ref[0].dtype == torch.bfloat16
    for name, a, r in zip(("y", "dx", "dweight", "dbias"), fused, ref):
        assert rel(a, r) <= 1e-2, name


@interp
def test_many_programs_and_a_partial_last_one():
    """1000 rows of E = 8, 64 rows a program (tile 512): 16 programs, the last one partial."""
    x, w, b, dy = inputs((1000, 8), seed=2)
    kern = lnmod._triton()
    y, mean, rstd = kern.layer_norm_forward(x, w, b, 1e-5, torch.float32, tile=512)
    assert rel(y, F.layer_norm(x, (8,), w, b, 1e-5)) <= 2e-6
    dx, (dw, db) = kern.layer_norm_backward(dy, x, w, mean, rstd, tile=512)
    leaves = [t.double().requires_grad_(True) for t in (x, w, b)]
    expect = torch.autograd.grad(F.layer_norm(leaves[0], (8,), leaves[1], leaves[2], 1e-5), leaves, dy.double())
    for got, e in zip((dx, dw, db), expect):
        assert rel(got, e) <= 1e-5


@interp
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_a_constant_row_gives_no_nan(dtype):
    x, w, b, dy = inputs((4, 6, 16), seed=3)
    x[1, 2] = 3.0
    fused, ref = both(x, w, b, dy, dtype=dtype)
    for t in fused:
        assert torch.isfinite(t.float()).all()
    assert rel(fused[0], ref[0]) <= (1e-2 if dtype == torch.bfloat16 else 1e-5)


def test_reference_gradcheck_float64():
    x, w, b, _ = inputs((2, 3, 5), seed=4)
    leaves = [t.double().requires_grad_(True) for t in (x, w, b)]
    torch.autograd.gradcheck(lambda *t: layer_norm_reference(*t, 1e-5), leaves)


@interp
def test_opcheck():
    x, w, b, dy = inputs((2, 3, 8), seed=5)
    args = (x.requires_grad_(True), w.requires_grad_(True), b.requires_grad_(True), 1e-5, torch.float32)
    torch.library.opcheck(torch.ops.costformer.layer_norm.default, args)
    _, mean, rstd = torch.ops.costformer.layer_norm(x.detach(), w.detach(), b.detach(), 1e-5, torch.float32)
    torch.library.opcheck(torch.ops.costformer.layer_norm_backward.default, (dy, x.detach(), w.detach(), mean, rstd))


@interp
def test_a_transformer_layer_trains_alike_through_either_backend():
    """A DASTL layer's training path (its LayerNorms through this op): output and every gradient."""
    from costformer.models import CostTransformerLayer

    torch.manual_seed(6)
    layer = CostTransformerLayer(8, 2, (2, 4, 4), shifted=True, depth_attention=True).train()
    x = torch.randn(1, 4, 8, 8, 8)
    results = []
    for backend in ("triton", "reference"):
        layer.zero_grad()
        leaf = x.clone().requires_grad_(True)
        with bk.use_backend(backend):
            out = layer(leaf)
        out.square().mean().backward()
        results.append([out, leaf.grad] + [p.grad.clone() for p in layer.parameters()])
    for a, r in zip(*results):
        assert rel(a, r) <= 1e-4


def test_dispatch_reasons():
    x, w, b, _ = inputs((2, 3, 8))
    assert "float64" in lnmod._can_run_triton(x.double(), w, b, 1e-5)
    assert "> 128" in lnmod._can_run_triton(torch.randn(2, 200), torch.ones(200), torch.zeros(200), 1e-5)
    assert "no affine" in lnmod._can_run_triton(x, None, None, 1e-5)
    assert bk.resolve("layer_norm", x, w, b, 1e-5)[0] == "reference"  # CPU tensors: auto runs F.layer_norm
    with pytest.raises(bk.BackendUnavailable, match="float64"):
        layer_norm(x.double(), w.double(), b.double(), 1e-5, backend="triton")
    with pytest.raises(ValueError, match=r"\[E\] = \[8\]"):
        lnmod._check(x, torch.ones(4), torch.zeros(4))


# --------------------------------------------------------------------------------------------
# GPU: the compiled kernels
# --------------------------------------------------------------------------------------------
@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("shape", [(4, 16, 32, 40, 8), (4, 1, 128, 160, 16), (4, 8, 64, 80, 4), (4, 1, 64, 80, 64)])
def test_gpu_costformer_training_shapes(shape):
    x, w, b, dy = inputs(shape, seed=7, device="cuda")
    assert bk.resolve("layer_norm", x, w, b, 1e-5)[0] == "triton"
    fused, ref = both(x, w, b, dy)
    for name, a, r in zip(("y", "dx", "dweight", "dbias"), fused, ref):
        assert rel(a, r) <= 1e-5, name
    fused, ref = both(x, w, b, dy, dtype=torch.bfloat16, autocast=True)  # CUDA autocast: LayerNorm in float32
    assert fused[0].dtype == ref[0].dtype == torch.float32
    for name, a, r in zip(("y", "dx", "dweight", "dbias"), fused, ref):
        assert torch.isfinite(a.float()).all() and rel(a, r) <= (1e-2 if name == "dx" else 1e-5), name  # dx: bf16


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_gpu_opcheck():
    x, w, b, _ = inputs((2, 3, 8), seed=8, device="cuda")
    args = (x.requires_grad_(True), w.requires_grad_(True), b.requires_grad_(True), 1e-5, torch.float32)
    torch.library.opcheck(torch.ops.costformer.layer_norm.default, args)
