"""One top-down step of PatchmatchNet's feature pyramid (``costformer.ops.pyramid_merge``) against the
model's composition, and the fused Triton kernel against the reference.

CPU: the reference equals the pyramid's ``F.interpolate`` + lateral conv + output conv bit for bit
(with and without the merged map kept, the banded last step); the Triton kernel under
TRITON_INTERPRET=1 on small shapes (odd sizes, a masked last program, channels-last and sliced
inputs, float32 / bfloat16 / float16, autocast); float64 gradcheck of the reference; gradients
through the fused op; opcheck; input checks and the backend switch. GPU (pytest -m gpu): the
pyramid's shapes at 1152x864, fp32 (TF32 products, as cuDNN's) and bf16, in a CUDA graph.
"""
from __future__ import annotations

import os

import pytest
import torch
import torch.nn.functional as F

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

from costformer import backend as bk  # noqa: E402
from costformer.ops import pyramid_merge, pyramid_merge_reference  # noqa: E402

from conftest import interpreter_only as interp, rel  # noqa: E402

pm_mod = __import__("costformer.ops.pyramid_merge", fromlist=["pyramid_merge"])  # the module (the package exports the op)


def model_step(coarse, lateral, inner, output, banded):
    """The pyramid's step as the model wrote it: ``up2(coarse) += inner(lateral)`` (in bands of rows
    where ``banded``), then ``output``."""
    top = F.interpolate(coarse, scale_factor=2.0, mode="bilinear", align_corners=False)
    if not banded:
        top += inner(lateral)
    else:
        rows = -(-top.shape[-2] // 4)
        for r0 in range(0, top.shape[-2], rows):
            top[..., r0:r0 + rows, :] += inner(lateral[..., r0:r0 + rows, :])
    return output(top), top


def rnd(*shape, dtype=torch.float32, device="cpu"):
    """N(0, 1) shifted by ±0.25: no exact zeros, mixed signs."""
    x = torch.randn(*shape, device=device)
    return (x + 0.25 * torch.sign(x)).to(dtype)


def layers(m, cl, co, device="cpu"):
    inner = torch.nn.Conv2d(cl, m, 1, bias=True).to(device)
    output = torch.nn.Conv2d(m, co, 1, bias=False).to(device)
    with torch.no_grad():
        inner.bias.normal_(0, 0.3)
    return inner, output


def args_of(coarse, lateral, inner, output):
    return coarse, lateral, inner.weight, inner.bias, output.weight


# --------------------------------------------------------------------------------------------
# the reference
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("keep", [True, False])
def test_reference_is_the_model_computation(keep):
    inner, output = layers(64, 32, 32)
    coarse, lateral = rnd(1, 64, 5, 7), rnd(1, 32, 10, 14)
    with torch.no_grad():
        out, merged = pyramid_merge_reference(*args_of(coarse, lateral, inner, output), keep)
        expect, top = model_step(coarse, lateral, inner, output, banded=False)
    assert torch.equal(out, expect)
    assert (merged is None) != keep and (merged is None or torch.equal(merged, top))


def test_reference_bands_the_last_step_at_inference_only(monkeypatch):
    """The last step (merged map not kept) of a map of 2^20 values or more: the lateral in 4 bands at
    inference (5 convolutions with the output's), whole with a gradient; the kept step never banded.
    Each equals the model's."""
    inner, output = layers(16, 16, 16)
    coarse, lateral = rnd(1, 16, 128, 130), rnd(1, 16, 256, 260)  # 16·256·260 > 2^20
    convs = []
    real = F.conv2d
    monkeypatch.setattr(pm_mod.F, "conv2d", lambda *a, **k: convs.append(1) or real(*a, **k))

    def reference(keep):
        convs.clear()
        out, _ = pyramid_merge_reference(*args_of(coarse, lateral, inner, output), keep)
        return out, len(convs)

    with torch.no_grad():
        out, n = reference(False)
        assert n == 5 and torch.equal(out, model_step(coarse, lateral, inner, output, banded=True)[0])
        out, n = reference(True)
        assert n == 2 and torch.equal(out, model_step(coarse, lateral, inner, output, banded=False)[0])
    out, n = reference(False)
    assert n == 2 and out.requires_grad
    assert torch.equal(out.detach(), model_step(coarse, lateral, inner, output, banded=False)[0].detach())


def test_gradcheck_reference_float64():
    inner, output = layers(16, 16, 16)
    inner, output = inner.double(), output.double()
    coarse = rnd(1, 16, 2, 3).double().requires_grad_()
    lateral = rnd(1, 16, 4, 6).double().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda c, lt, lw, lb, ow: pyramid_merge_reference(c, lt, lw, lb, ow, False)[0],
        (coarse, lateral, inner.weight, inner.bias, output.weight))


def test_input_checks():
    inner, output = layers(16, 16, 16)
    coarse, lateral = rnd(1, 16, 3, 4), rnd(1, 16, 6, 8)
    with pytest.raises(ValueError, match="lateral must be"):
        pyramid_merge(coarse, rnd(1, 16, 6, 9), inner.weight, inner.bias, output.weight)
    with pytest.raises(ValueError, match="lateral_weight"):
        pyramid_merge(coarse, lateral, torch.randn(16, 8, 1, 1), inner.bias, output.weight)
    with pytest.raises(ValueError, match="out_weight"):
        pyramid_merge(coarse, lateral, inner.weight, inner.bias, torch.randn(16, 8, 1, 1))
    with pytest.raises(ValueError, match="must be"):
        pyramid_merge(coarse[0], lateral, inner.weight, inner.bias, output.weight)


def test_backend_switch():
    inner, output = layers(64, 32, 32)
    args = (*args_of(rnd(1, 64, 3, 4), rnd(1, 32, 6, 8), inner, output), True)
    assert {"reference", "triton"} <= set(bk.available("pyramid_merge"))
    assert bk.resolve("pyramid_merge", *args)[0] == "reference"  # auto off the GPU
    can_run = bk._REGISTRY["pyramid_merge"]["triton"].can_run
    reason = can_run(args[0].double(), args[1].double(), *args[2:])
    assert reason and "float64" in reason
    reason = can_run(rnd(1, 24, 3, 4), args[1], torch.randn(24, 32, 1, 1), torch.randn(24), torch.randn(32, 24, 1, 1), True)
    assert reason and "powers of two" in reason
    assert pm_mod._auto_order(*args) == ("reference",)  # parameters that need a gradient: auto's reference
    with torch.no_grad():
        assert pm_mod._auto_order(*args) is None


# --------------------------------------------------------------------------------------------
# the Triton kernel under the interpreter
# --------------------------------------------------------------------------------------------
@interp
@pytest.mark.parametrize("m,cl,co,keep", [(64, 32, 32, True), (64, 16, 16, False), (16, 16, 32, True)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["fp32", "bf16", "fp16"])
def test_triton_matches_reference(m, cl, co, keep, dtype):
    inner, output = layers(m, cl, co)
    inner, output = inner.to(dtype), output.to(dtype)
    coarse, lateral = rnd(2, m, 3, 5, dtype=dtype), rnd(2, cl, 6, 10, dtype=dtype)  # 120 pixels: a masked program
    with torch.no_grad():
        out, merged = pyramid_merge(*args_of(coarse, lateral, inner, output), keep, backend="triton")
        e_out, e_merged = pyramid_merge_reference(*args_of(coarse.float(), lateral.float(), inner.float(), output.float()),
                                                  keep)
    tol = 1e-5 if dtype == torch.float32 else 2e-2
    assert out.dtype == dtype and out.shape == (2, co, 6, 10) and torch.isfinite(out).all()
    assert rel(out, e_out) <= tol
    assert (merged is None) != keep and (merged is None or (merged.dtype == dtype and rel(merged, e_merged) <= tol))


@interp
def test_triton_strides_sizes_and_autocast():
    """Channels-last inputs give channels-last outputs; a channel slice (strided) and a 1x1 coarse map
    (every corner clamped) read right; under autocast the products in bf16, outputs as the
    composition's dtypes (out bf16, the kept merged map in coarse's fp32)."""
    inner, output = layers(64, 32, 32)
    coarse, lateral = rnd(1, 64, 4, 3), rnd(1, 32, 8, 6)
    with torch.no_grad():
        expect, e_merged = pyramid_merge_reference(*args_of(coarse, lateral, inner, output), True)
        cl = [t.to(memory_format=torch.channels_last) for t in (coarse, lateral)]
        out, merged = pyramid_merge(*args_of(*cl, inner, output), True, backend="triton")
        assert out.is_contiguous(memory_format=torch.channels_last) and not out.is_contiguous()
        assert rel(out, expect) <= 1e-5 and rel(merged, e_merged) <= 1e-5
        wide = rnd(1, 96, 4, 3)[:, 16:80]  # a slice: channel stride 1 of 12 pixels, not contiguous
        out, _ = pyramid_merge(*args_of(wide, lateral, inner, output), False, backend="triton")
        assert rel(out, pyramid_merge_reference(*args_of(wide, lateral, inner, output), False)[0]) <= 1e-5
        one, one_lat = rnd(1, 64, 1, 1), rnd(1, 32, 2, 2)
        out, _ = pyramid_merge(*args_of(one, one_lat, inner, output), False, backend="triton")
        assert rel(out, pyramid_merge_reference(*args_of(one, one_lat, inner, output), False)[0]) <= 1e-5
        with torch.autocast("cpu", torch.bfloat16):
            out, merged = pyramid_merge(*args_of(coarse, lateral, inner, output), True, backend="triton")
            ref_out, ref_merged = pyramid_merge_reference(*args_of(coarse, lateral, inner, output), True)
        assert (out.dtype, merged.dtype) == (ref_out.dtype, ref_merged.dtype) == (torch.bfloat16, torch.float32)
        assert rel(out, expect) <= 1e-2 and rel(merged, e_merged) <= 1e-2


@interp
def test_triton_gradient_is_the_reference_gradient():
    inner, output = layers(16, 16, 16)
    coarse, lateral = rnd(1, 16, 2, 3).requires_grad_(), rnd(1, 16, 4, 6).requires_grad_()
    g_out, g_merged = torch.randn(1, 16, 4, 6), torch.randn(1, 16, 4, 6)
    params = (coarse, lateral, inner.weight, inner.bias, output.weight)
    out, merged = pyramid_merge(*params, True, backend="triton")
    got = torch.autograd.grad((out, merged), params, (g_out, g_merged))
    out, merged = pyramid_merge_reference(*params, True)
    expect = torch.autograd.grad((out, merged), params, (g_out, g_merged))
    for a, b in zip(got, expect):
        assert a.shape == b.shape and rel(a, b) <= 1e-6


@interp
def test_triton_gradient_under_autocast_with_bf16_maps():
    """A training step under bf16 autocast whose maps are bf16 already (the pyramid's earlier convs
    ran under autocast): the fused op's backward recomputes the reference under autocast too (its
    weights bf16, its bias fp32, as the forward took them) and gives the reference's gradients."""
    inner, output = layers(16, 16, 16)
    coarse = rnd(1, 16, 2, 3, dtype=torch.bfloat16).requires_grad_()
    lateral = rnd(1, 16, 4, 6, dtype=torch.bfloat16).requires_grad_()
    g_out = torch.randn(1, 16, 4, 6)
    params = (coarse, lateral, inner.weight, inner.bias, output.weight)
    grads = []
    for backend in ("triton", "reference"):
        with torch.autocast("cpu", torch.bfloat16):
            out, _ = pyramid_merge(*params, False, backend=backend)
        grads.append(torch.autograd.grad(out, params, g_out.to(out.dtype)))
    for a, b in zip(*grads):
        assert a.dtype == b.dtype and torch.isfinite(a).all() and rel(a, b) <= 2e-2


@interp
def test_opcheck():
    inner, output = layers(16, 16, 16)
    coarse, lateral = rnd(1, 16, 2, 3).requires_grad_(), rnd(1, 16, 4, 6)
    for keep in (True, False):
        torch.library.opcheck(torch.ops.costformer.pyramid_merge.default,
                              (coarse, lateral, inner.weight.detach().reshape(16, 16), inner.bias.detach(),
                               output.weight.detach().reshape(16, 16), keep, torch.float32, "ieee"))


# --------------------------------------------------------------------------------------------
# GPU: the compiled kernel
# --------------------------------------------------------------------------------------------
@pytest.mark.gpu
@pytest.mark.parametrize("m,cl,co,h,w,keep", [(64, 32, 32, 108, 144, True), (64, 16, 16, 216, 288, False)],
                         ids=["quarter", "half"])
def test_gpu_pyramid_shapes(m, cl, co, h, w, keep):
    """The pyramid's steps of a 1152x864 image on channels-last maps: auto picks triton at inference;
    fp32 against the composition (TF32 both) and against fp32 IEEE products, bf16 autocast; the launch
    is captured in a CUDA graph and reads new inputs on replay."""
    inner, output = layers(m, cl, co, "cuda")
    coarse = rnd(1, m, h, w, device="cuda").to(memory_format=torch.channels_last)
    lateral = rnd(1, cl, 2 * h, 2 * w, device="cuda").to(memory_format=torch.channels_last)
    args = (*args_of(coarse, lateral, inner, output), keep)
    with torch.no_grad():
        assert bk.resolve("pyramid_merge", *args)[0] == "triton"
        expect, e_merged = pyramid_merge_reference(*args)
        out, merged = pyramid_merge(*args, backend="triton")
        assert rel(out, expect) <= 3e-3 and (merged is None or rel(merged, e_merged) <= 3e-3)
        torch.backends.cudnn.allow_tf32 = False
        try:
            exact, _ = pyramid_merge(*args, backend="triton")
            assert rel(exact, pyramid_merge_reference(*args)[0]) <= 1e-5
        finally:
            torch.backends.cudnn.allow_tf32 = True
        with torch.autocast("cuda", torch.bfloat16):
            out16, _ = pyramid_merge(*args, backend="triton")
            ref16, _ = pyramid_merge_reference(*args)
        assert out16.dtype == ref16.dtype == torch.bfloat16 and rel(out16, expect) <= 2e-2
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            g_out, _ = pyramid_merge(*args, backend="triton")
        coarse.add_(0.5)
        graph.replay()
        torch.cuda.synchronize()
        assert rel(g_out, pyramid_merge_reference(*args)[0]) <= 3e-3
