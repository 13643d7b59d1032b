"""A conv block's BatchNorm and ReLU as one op (``costformer.ops.batch_norm_relu``): the fused Triton
kernels against the module itself (``F.relu(bn(x))``).

CPU: the kernels under TRITON_INTERPRET=1 (set below before they are first imported) on small odd
shapes (1D, 2D and 3D maps; rows shorter and longer than a program's block; more partials than the
final program reads at once), float32 and bfloat16: output, the gradients of x, weight and bias, the
running estimates and the step count; a mean far from zero (no cancellation); a constant channel
(no NaN); channels-last maps (2D, 3D) read and returned channels last; float64 gradcheck of the
reference; opcheck of both custom ops (contiguous and channels-last input); a conv block and
PatchmatchNet's refinement trained a step through either backend; the backend switch and its reasons.
GPU (pytest -m gpu): PatchmatchNet's largest training shapes, fp32 and bf16, against cuDNN, opcheck,
and the forward and backward captured in a CUDA graph.
"""
from __future__ import annotations

import copy
import os

import pytest
import torch
import torch.nn as nn

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

from costformer import backend as bk  # noqa: E402
from costformer.ops import batch_norm_relu, batch_norm_relu_reference  # noqa: E402
from costformer.ops import batch_norm as bnop  # noqa: E402

from conftest import interpreter_only as interp, rel  # noqa: E402


def make_bn(c: int, dims: int, seed: int = 0, device="cpu") -> nn.Module:
    """A training-mode BatchNorm{dims}d of c channels with random affine and running estimates."""
    g = torch.Generator().manual_seed(seed)
    bn = {1: nn.BatchNorm1d, 2: nn.BatchNorm2d, 3: nn.BatchNorm3d}[dims](c)
    with torch.no_grad():
        bn.weight.copy_(0.5 + torch.rand(c, generator=g))
        bn.bias.copy_(0.3 * torch.randn(c, generator=g))
        bn.running_mean.copy_(0.1 * torch.randn(c, generator=g))
        bn.running_var.copy_(0.5 + torch.rand(c, generator=g))
    return bn.to(device).train()


def run_both(x, bn, grad, dtype=torch.float32):
    """(triton, reference): each a dict of y, the gradients and the module's state after one call."""
    out = []
    for backend, module in (("triton", copy.deepcopy(bn)), ("reference", copy.deepcopy(bn))):
        leaf = x.detach().to(dtype).requires_grad_(True)
        y = batch_norm_relu(leaf, module, backend=backend)
        y.backward(grad.to(y.dtype))
        out.append(dict(y=y, dx=leaf.grad, dw=module.weight.grad, db=module.bias.grad, rm=module.running_mean.clone(),
                        rv=module.running_var.clone(), steps=int(module.num_batches_tracked)))
    return out


SHAPES = [  # (shape, BatchNorm dims): 2D and 3D maps, a row shorter and longer than BLOCK = 2048
    ((2, 3, 5, 7), 2),
    ((3, 4, 2, 3, 50), 3),
    ((1, 2, 4100), 1),
    ((2, 8, 33, 65), 2),
]


@interp
@pytest.mark.parametrize("shape,dims", SHAPES)
def test_fused_equals_the_module_fp32(shape, dims):
    torch.manual_seed(1)
    x = torch.randn(shape) * 2 + 0.5
    fused, ref = run_both(x, make_bn(shape[1], dims), torch.randn(shape))
    assert fused["y"].shape == ref["y"].shape and fused["y"].dtype == torch.float32
    for key in ("y", "dx", "dw", "db", "rm", "rv"):
        assert rel(fused[key], ref[key]) <= 2e-6, key
    assert fused["steps"] == ref["steps"] == 1


@interp
@pytest.mark.parametrize("shape,fmt", [((2, 3, 5, 7), torch.channels_last), ((2, 16, 3, 4, 9), torch.channels_last_3d),
                                       ((3, 8, 33, 65), torch.channels_last)], ids=["2d", "3d", "2d-many-blocks"])
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-6), (torch.bfloat16, 1e-2)], ids=["fp32", "bf16"])
def test_channels_last_maps_are_read_and_returned_channels_last(shape, fmt, dtype, tol):
    """A channels-last map (a conv's output in that memory format) goes through the kernels in
    place: y and dx come back channels last, with the module's values, gradients and running
    estimates (bf16: against the float32 module on the same rounded values). The incoming
    gradient is contiguous NCHW, as a loss's is."""
    torch.manual_seed(5)
    x = (torch.randn(shape) * 2 + 0.5).to(dtype).float().contiguous(memory_format=fmt)
    grad = torch.randn(shape).to(dtype).float()
    bn = make_bn(shape[1], len(shape) - 2)
    fused, _ = run_both(x, bn, grad, dtype=dtype)
    _, ref = run_both(x.contiguous(), bn, grad)
    for key in ("y", "dx"):
        assert fused[key].is_contiguous(memory_format=fmt) and not fused[key].is_contiguous(), key
        assert fused[key].dtype == dtype
    for key in ("y", "dx"):
        assert rel(fused[key], ref[key]) <= tol, key
    for key in ("dw", "db", "rm", "rv"):  # accumulated in float32
        assert rel(fused[key], ref[key]) <= 2e-5, key


@interp
def test_channels_last_kernels_merge_many_partials():
    """Channels last at small blocks: 2 rows of 8 channels a program, 5 x 7 x 9 rows (the last
    block half full), partials merged 4 at a time; against float64, forward and backward."""
    kern = bnop._triton()
    torch.manual_seed(6)
    rows = torch.randn(5 * 7 * 9, 6) * 3 + 1  # [M, C]: C = 6 padded to 8 in the kernels
    w, b = 0.5 + torch.rand(6), 0.3 * torch.randn(6)
    y, mean, invstd, var = kern.batch_norm_relu_forward(rows, w, b, 1e-5, block=16, final_block=4, channels_last=True)
    x64 = rows.double()
    assert rel(mean, x64.mean(0)) <= 1e-6 and rel(var, x64.var(0)) <= 1e-6
    assert rel(invstd, 1 / torch.sqrt(x64.var(0, unbiased=False) + 1e-5)) <= 1e-6
    leaf = x64.t()[None].clone().requires_grad_(True)  # [1, C, M] for nn.functional.batch_norm
    w64, b64 = w.double().requires_grad_(True), b.double().requires_grad_(True)
    out = torch.relu(torch.nn.functional.batch_norm(leaf, None, None, w64, b64, True, 0.1, 1e-5))
    assert rel(y, out[0].t()) <= 1e-6
    dy = torch.randn_like(rows)
    dx, dw, db = kern.batch_norm_relu_backward(dy, rows, w, b, mean, invstd, block=16, final_block=4,
                                               channels_last=True)
    ex, ew, eb = torch.autograd.grad(out, (leaf, w64, b64), dy.double().t()[None])
    assert rel(dx, ex[0].t()) <= 1e-5 and rel(dw, ew) <= 1e-5 and rel(db, eb) <= 1e-5


@interp
def test_many_partials_per_channel_and_small_blocks():
    """Rows of 3 blocks of 16, 2 x 3 x 7 partials merged 4 at a time: the final programs' loops."""
    kern = bnop._triton()
    torch.manual_seed(2)
    x = torch.randn(7, 3, 40) * 3 + 1
    w, b = 0.5 + torch.rand(3), 0.3 * torch.randn(3)
    y, mean, invstd, var = kern.batch_norm_relu_forward(x, w, b, 1e-5, block=16, final_block=4)
    x64 = x.double()
    m = x64.mean((0, 2))
    v = x64.var((0, 2), unbiased=False)
    assert rel(mean, m) <= 1e-6 and rel(var, x64.var((0, 2), unbiased=True)) <= 1e-6
    assert rel(invstd, 1 / torch.sqrt(v + 1e-5)) <= 1e-6
    expect = torch.relu((x64 - m[:, None]) / torch.sqrt(v[:, None] + 1e-5) * w[:, None].double() + b[:, None].double())
    assert rel(y, expect) <= 1e-6
    dy = torch.randn_like(x)
    dx, dw, db = kern.batch_norm_relu_backward(dy, x, w, b, mean, invstd, block=16, final_block=4)
    leaf = x64.clone().requires_grad_(True)
    w64, b64 = w.double().requires_grad_(True), b.double().requires_grad_(True)
    out = torch.relu(torch.nn.functional.batch_norm(leaf, None, None, w64, b64, True, 0.1, 1e-5))
    ex, ew, eb = torch.autograd.grad(out, (leaf, w64, b64), dy.double())
    assert rel(dx, ex) <= 1e-5 and rel(dw, ew) <= 1e-5 and rel(db, eb) <= 1e-5


@interp
def test_bf16_input_within_bf16_rounding():
    torch.manual_seed(3)
    shape = (2, 4, 6, 37)
    x = torch.randn(shape)
    bn = make_bn(4, 2)
    grad = torch.randn(shape)
    fused, _ = run_both(x, bn, grad, dtype=torch.bfloat16)
    _, ref = run_both(x.bfloat16().float(), bn, grad.bfloat16().float())  # the same values in float32
    assert fused["y"].dtype == torch.bfloat16 and fused["dx"].dtype == torch.bfloat16
    assert fused["dw"].dtype == torch.float32
    for key in ("y", "dx"):
        assert rel(fused[key], ref[key]) <= 1e-2, key
    for key in ("dw", "db", "rm", "rv"):  # accumulated in float32 from the same bf16 values
        assert rel(fused[key], ref[key]) <= 1e-5, key


@interp
def test_a_mean_far_from_zero_keeps_the_variance():
    """x = 1000 + N(0, 0.01): E[x²] − E[x]² in float32 would lose every digit of the variance, and
    x·(invstd·w) + shift most of the output's."""
    torch.manual_seed(4)
    x = 1000 + 0.01 * torch.randn(3, 2, 700)
    w, b = torch.tensor([1.0, 0.7]), torch.tensor([0.0, 2.0])
    y, mean, invstd, var = bnop._triton().batch_norm_relu_forward(x, w, b, 1e-12, block=64)
    x64 = x.double()
    assert rel(var, x64.var((0, 2))) <= 1e-4
    assert rel(mean, x64.mean((0, 2))) <= 1e-7
    expect = torch.relu((x64 - x64.mean((0, 2))[:, None]) / x64.std((0, 2), unbiased=False)[:, None]
                        * w[:, None].double() + b[:, None].double())
    assert rel(y, expect) <= 1e-3


@interp
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_a_constant_channel_gives_no_nan(dtype):
    """Variance 0 in channel 0: invstd = 1/sqrt(eps), finite values and gradients."""
    torch.manual_seed(5)
    x = torch.randn(2, 3, 4, 5)
    x[:, 0] = 2.5
    fused, ref = run_both(x, make_bn(3, 2), torch.randn(2, 3, 4, 5), dtype=dtype)
    for key in ("y", "dx", "dw", "db", "rm", "rv"):
        assert torch.isfinite(fused[key].float()).all(), key
    # (the module's float32 variance of the constant channel is rounding residue, ours exactly 0:
    # the channel's outputs differ by that residue times invstd = 316)
    assert rel(fused["y"].float(), ref["y"].float()) <= (1e-2 if dtype == torch.bfloat16 else 1e-4)


def test_reference_gradcheck_float64():
    torch.manual_seed(6)
    bn = make_bn(3, 2).double()
    x = torch.randn(2, 3, 3, 4, dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda t: batch_norm_relu_reference(t, bn) * 1.0, (x,))


@interp
def test_opcheck():
    torch.manual_seed(7)
    x = torch.randn(2, 3, 5, 6, requires_grad=True)
    w = (0.5 + torch.rand(3)).requires_grad_(True)
    b = (0.3 * torch.randn(3)).requires_grad_(True)
    torch.library.opcheck(torch.ops.costformer.batch_norm_relu.default, (x, w, b, 1e-5))
    _, mean, invstd, _ = torch.ops.costformer.batch_norm_relu(x.detach(), w.detach(), b.detach(), 1e-5)
    torch.library.opcheck(torch.ops.costformer.batch_norm_relu_backward.default,
                          (torch.randn(2, 3, 5, 6), x.detach(), w.detach(), b.detach(), mean, invstd))
    xc = x.detach().contiguous(memory_format=torch.channels_last).requires_grad_(True)  # the fake's layout too
    torch.library.opcheck(torch.ops.costformer.batch_norm_relu.default, (xc, w, b, 1e-5))
    torch.library.opcheck(torch.ops.costformer.batch_norm_relu_backward.default,
                          (torch.randn(2, 3, 5, 6), xc.detach(), w.detach(), b.detach(), mean, invstd))


@interp
def test_a_refinement_step_trains_alike_through_either_backend():
    """PatchmatchNet's refinement (three conv blocks and a deconv's BatchNorm): loss, every gradient
    and every running estimate after one training step."""
    from costformer.models.patchmatchnet import Refinement

    torch.manual_seed(8)
    net = Refinement().train()
    image, depth = torch.rand(2, 3, 16, 20), 2 + torch.rand(2, 1, 8, 10)
    dmin, dmax = torch.full((2,), 1.5), torch.full((2,), 3.5)
    results = []
    for backend in ("triton", "reference"):
        m = copy.deepcopy(net)
        with bk.use_backend(backend):
            out = m(image, depth, dmin, dmax)
        out.square().mean().backward()
        results.append((out, {k: v.clone() for k, v in m.state_dict().items()},
                        [p.grad for p in m.parameters()]))
    (out_a, state_a, grads_a), (out_b, state_b, grads_b) = results
    assert rel(out_a, out_b) <= 1e-6
    for ga, gb in zip(grads_a, grads_b):
        assert rel(ga, gb) <= 1e-4
    for k in state_a:
        assert torch.allclose(state_a[k].double(), state_b[k].double(), rtol=1e-5, atol=1e-7), k


def test_eval_mode_and_folded_blocks_run_the_module_under_any_backend():
    torch.manual_seed(9)
    bn = make_bn(3, 2).eval()
    x = torch.randn(2, 3, 4, 5)
    with torch.no_grad():
        expect = torch.relu(bn(x))
        assert torch.equal(batch_norm_relu(x, bn, backend="triton"), expect)
        assert torch.equal(batch_norm_relu(x, nn.Identity(), backend="triton"), torch.relu(x))


def test_dispatch_reasons():
    x = torch.randn(2, 3, 4, 5)
    bn = make_bn(3, 2)
    assert "float64" in bnop._can_run_triton(x.double(), bn.double())
    assert "momentum=None" in bnop._can_run_triton(x, nn.BatchNorm2d(3, momentum=None))
    assert "affine=False" in bnop._can_run_triton(x, nn.BatchNorm2d(3, affine=False))
    assert "4 features" in bnop._can_run_triton(x, nn.BatchNorm2d(4))
    assert bk.resolve("batch_norm_relu", x, bn)[0] == "reference"  # CPU tensors: auto runs the module
    with pytest.raises(bk.BackendUnavailable, match="float64"):
        batch_norm_relu(x.double(), make_bn(3, 2).double(), backend="triton")


def test_bad_input_is_refused_clearly():
    bn = make_bn(3, 2)
    with pytest.raises(ValueError, match="more than 1 value per channel"):
        bnop._check(torch.randn(1, 3, 1, 1), bn.weight, bn.bias)
    with pytest.raises(ValueError, match=r"\[C\] = \[4\]"):
        bnop._check(torch.randn(2, 4, 3, 3), bn.weight, bn.bias)
    with pytest.raises(ValueError, match="more than 1 value per channel"):  # the module's own error
        batch_norm_relu(torch.randn(1, 3, 1, 1), bn)


# --------------------------------------------------------------------------------------------
# GPU: the compiled kernels
# --------------------------------------------------------------------------------------------
@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("channels_last", [False, True], ids=["nchw", "channels-last"])
@pytest.mark.parametrize("shape", [(4, 8, 512, 640), (4, 16, 9, 256, 320), (4, 64, 64, 80)])
def test_gpu_patchmatchnet_training_shapes_against_cudnn(shape, channels_last):
    torch.manual_seed(10)
    x = torch.randn(shape, device="cuda") * 1.5 + 0.3
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last if x.dim() == 4 else torch.channels_last_3d)
    grad = torch.randn(shape, device="cuda")
    bn = make_bn(shape[1], len(shape) - 2, device="cuda")
    assert bk.resolve("batch_norm_relu", x, bn)[0] == "triton"
    fused, ref = run_both(x, bn, grad)
    for key in ("y", "dx", "dw", "db", "rm", "rv"):
        assert rel(fused[key], ref[key]) <= 1e-5, key
    fused, ref = run_both(x, bn, grad, dtype=torch.bfloat16)
    for key in ("y", "dx"):
        assert torch.isfinite(fused[key].float()).all() and rel(fused[key], ref[key]) <= 2e-2, key
    for key in ("dw", "db"):
        assert rel(fused[key], ref[key]) <= 2e-2, key


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_gpu_opcheck_and_a_captured_graph():
    torch.manual_seed(11)
    x = torch.randn(2, 3, 5, 6, device="cuda", requires_grad=True)
    w = (0.5 + torch.rand(3, device="cuda")).requires_grad_(True)
    b = (0.3 * torch.randn(3, device="cuda")).requires_grad_(True)
    torch.library.opcheck(torch.ops.costformer.batch_norm_relu.default, (x, w, b, 1e-5))

    bn = make_bn(8, 2, device="cuda")
    static_x = torch.randn(4, 8, 64, 80, device="cuda", requires_grad=True)
    eager = copy.deepcopy(bn)
    leaf = static_x.detach().clone().requires_grad_(True)
    y_eager = batch_norm_relu(leaf, eager)
    y_eager.sum().backward()
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):  # warm up (compile the kernels) off the capture
        batch_norm_relu(static_x.detach().clone().requires_grad_(True), copy.deepcopy(bn)).sum().backward()
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        y = batch_norm_relu(static_x, bn)
        y.sum().backward()
    graph.replay()
    torch.cuda.synchronize()
    assert rel(y, y_eager) <= 1e-6 and rel(static_x.grad, leaf.grad) <= 1e-6
    assert rel(bn.weight.grad, eager.weight.grad) <= 1e-6
    assert int(bn.num_batches_tracked) == 1  # the capture itself runs nothing
