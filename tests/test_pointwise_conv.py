"""The 1x1x1 convolution of few channels (``costformer.ops.pointwise_conv``): the reference against
``nn.Conv3d``, the fused Triton kernels against the reference, and the pointwise nets' training
path through it.

CPU: the reference equals the conv; float64 gradcheck of the reference; the Triton kernels under
TRITON_INTERPRET=1 (set below before they are first imported) on small odd shapes, float32 and
bfloat16, forward and backward, with and without bias; opcheck of both custom ops; input checks,
the backend switch and which modules are routed; a training ``PointwiseNet3D`` with the fused
backend gives the modules' output, gradients and running statistics. GPU (pytest -m gpu): the
training step's largest calls.
"""
from __future__ import annotations

import os

import pytest
import torch
import torch.nn as nn

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

from costformer import backend as bk  # noqa: E402
from costformer.models.patchmatchnet import PointwiseNet3D  # noqa: E402
from costformer.ops import pointwise_conv, pointwise_conv_reference  # noqa: E402
from costformer.ops.pointwise_conv import _is_pointwise  # noqa: E402

from conftest import interpreter_only as interp, rel  # noqa: E402


def random_inputs(n=2, cin=8, cout=16, spatial=(3, 7, 29), dtype=torch.float32, device="cpu", bias=True, grad=False):
    """x ``[n, cin, *spatial]``, w ``[cout, cin]``, b ``[cout]`` (or None): random, none of them zero."""
    x = torch.randn(n, cin, *spatial, device=device).to(dtype)
    w = torch.randn(cout, cin, device=device) * cin ** -0.5
    b = torch.randn(cout, device=device) * 0.3 + 0.1 if bias else None
    return tuple(t.requires_grad_(grad) if t is not None else None for t in (x, w, b))


@pytest.mark.parametrize("cin,cout,bias", [(8, 16, False), (16, 8, False), (8, 1, True)])
def test_reference_equals_conv3d(cin, cout, bias):
    conv = nn.Conv3d(cin, cout, kernel_size=1, bias=bias)
    x = torch.randn(2, cin, 3, 5, 7)
    with torch.no_grad():
        got = pointwise_conv_reference(x, conv.weight.view(cout, cin), conv.bias)
        expect = conv(x)
    assert got.shape == (2, cout, 3, 5, 7) and got.dtype == x.dtype
    assert rel(got, expect) <= 1e-6


def test_gradcheck_reference_float64():
    x, w, b = (t.double().detach().requires_grad_() for t in random_inputs(2, 3, 4, (2, 3, 4)))
    assert torch.autograd.gradcheck(pointwise_conv_reference, (x, w, b))
    assert torch.autograd.gradcheck(pointwise_conv_reference, (x, w, None))


def test_input_checks():
    x, w, b = random_inputs()
    with pytest.raises(ValueError, match=r"\[N, Cin, \*\]"):
        pointwise_conv(torch.randn(5), w, b)
    with pytest.raises(ValueError, match=r"w must be \[Cout, Cin\] with Cin = 8"):
        pointwise_conv(x, w[:, :7], b)
    with pytest.raises(ValueError, match=r"b must be \[Cout\] = \[16\]"):
        pointwise_conv(x, w, b[:3])


def test_backend_switch():
    x, w, b = random_inputs()
    assert {"reference", "triton"} <= set(bk.available("pointwise_conv"))
    assert bk.resolve("pointwise_conv", x, w, b)[0] == "reference"  # auto off the GPU
    reason = bk._REGISTRY["pointwise_conv"]["triton"].can_run(x.double(), w, b)
    assert reason and "float64" in reason
    reason = bk._REGISTRY["pointwise_conv"]["triton"].can_run(*random_inputs(1, 65, 4, (2, 3)))
    assert reason and "65" in reason


def test_only_plain_1x1x1_convs_are_routed():
    assert _is_pointwise(nn.Conv3d(8, 16, 1))
    assert not _is_pointwise(nn.Conv3d(8, 16, 3, padding=1))
    assert not _is_pointwise(nn.Conv3d(8, 16, 1, stride=2))
    assert not _is_pointwise(nn.Conv3d(8, 16, 1, groups=2))
    assert not _is_pointwise(nn.Conv2d(8, 16, 1))


# --------------------------------------------------------------------------------------------
# the Triton kernels under the interpreter
# --------------------------------------------------------------------------------------------
@interp
@pytest.mark.parametrize("cin,cout,bias", [(8, 16, False), (16, 8, False), (8, 1, True), (13, 5, True)])
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-6), (torch.bfloat16, 1e-2)], ids=["fp32", "bf16"])
def test_triton_matches_reference(cin, cout, bias, dtype, tol):
    """S = 609 voxels (not a multiple of the block), forward and every gradient."""
    x, w, b = random_inputs(2, cin, cout, (3, 7, 29), dtype=dtype, bias=bias, grad=True)
    grad_out = torch.randn(2, cout, 3, 7, 29).to(dtype)
    got = pointwise_conv(x, w, b, backend="triton")
    assert got.shape == (2, cout, 3, 7, 29) and got.dtype == dtype and torch.isfinite(got).all()
    xf = x.detach().float().requires_grad_()
    expect = pointwise_conv_reference(xf, w, b)
    assert rel(got, expect) <= tol
    leaves = [t for t in (x, w, b) if t is not None]
    grads = torch.autograd.grad(got, leaves, grad_out)
    expect_grads = torch.autograd.grad(expect, [xf] + leaves[1:], grad_out.float())
    assert grads[0].dtype == dtype and grads[1].dtype == w.dtype and grads[1].shape == w.shape
    assert all(torch.isfinite(g).all() for g in grads)
    assert rel(grads[0], expect_grads[0]) <= tol
    for g, e in zip(grads[1:], expect_grads[1:]):
        assert rel(g, e) <= 1e-5


@interp
def test_triton_2d_maps_strides_and_no_input_gradient():
    """A [N, C, H, W] map, a channel slice (not contiguous), a transposed output gradient, and x
    without a gradient (the backward then writes no dx)."""
    x = torch.randn(3, 12, 9, 11)[:, 2:10]
    w, b = torch.randn(4, 8, requires_grad=True), torch.randn(4, requires_grad=True)
    grad_out = torch.randn(3, 4, 11, 9).transpose(2, 3)
    got = pointwise_conv(x, w, b, backend="triton")
    expect = pointwise_conv_reference(x, w, b)
    assert rel(got, expect) <= 1e-6
    for a, e in zip(torch.autograd.grad(got, (w, b), grad_out), torch.autograd.grad(expect, (w, b), grad_out)):
        assert rel(a, e) <= 1e-5


@interp
def test_triton_gradient_is_the_same_on_every_call():
    x, w, b = random_inputs(2, 8, 16, (2, 17, 40), grad=True)  # several programs a batch entry: partials summed
    grad_out = torch.randn(2, 16, 2, 17, 40)
    first = torch.autograd.grad(pointwise_conv(x, w, b, backend="triton"), (x, w, b), grad_out)
    again = torch.autograd.grad(pointwise_conv(x, w, b, backend="triton"), (x, w, b), grad_out)
    assert all(torch.equal(a, c) for a, c in zip(first, again))


@interp
def test_opcheck():
    x, w, b = random_inputs(2, 4, 3, (2, 3, 5), grad=True)
    torch.library.opcheck(torch.ops.costformer.pointwise_conv.default, (x, w, b))
    torch.library.opcheck(torch.ops.costformer.pointwise_conv.default, (x, w, None))
    dy = torch.randn(2, 3, 2, 3, 5)
    for need_dx in (True, False):
        torch.library.opcheck(torch.ops.costformer.pointwise_conv_backward.default,
                              (dy, x.detach(), w.detach(), need_dx))


@interp
@pytest.mark.parametrize("last", ["similarity", "conv2"])
def test_training_pointwise_net_through_the_fused_convs(last):
    """A PointwiseNet3D in training mode (its BatchNorms on the batch's statistics): the same output,
    gradients and running statistics as its modules."""
    net = PointwiseNet3D(4, last=last).train()
    x = torch.randn(2, 4, 3, 5, 6, requires_grad=True)
    grad_out = torch.randn(2, 3, 5, 6)
    params = [x] + list(net.parameters())
    state = {k: v.clone() for k, v in net.state_dict().items()}
    expect = net(x)
    expect_grads = torch.autograd.grad(expect, params, grad_out)
    expect_state = {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(state)  # the running statistics as before the first call
    with bk.use_backend("triton"):
        got = net(x)
    got_grads = torch.autograd.grad(got, params, grad_out)
    assert rel(got, expect) <= 1e-5
    for a, e in zip(got_grads, expect_grads):
        assert rel(a, e) <= 1e-4
    for k, v in net.state_dict().items():  # (running means, variances; num_batches_tracked)
        torch.testing.assert_close(v, expect_state[k], rtol=1e-5, atol=1e-6, msg=k)


@interp
def test_conv3d_under_autocast_gives_the_autocast_dtype():
    """As ``nn.Conv3d`` under autocast: a float32 x comes out bfloat16; the weight's gradient float32."""
    from costformer.ops.pointwise_conv import conv3d

    conv = nn.Conv3d(8, 4, 1, bias=False)
    x = torch.randn(2, 8, 2, 3, 5)
    with bk.use_backend("triton"), torch.autocast("cpu", torch.bfloat16):
        y = conv3d(conv, x)
    assert y.dtype == torch.bfloat16
    assert rel(y, conv(x)) <= 1e-2
    y.float().sum().backward()
    assert conv.weight.grad.dtype == torch.float32 and torch.isfinite(conv.weight.grad).all()


# --------------------------------------------------------------------------------------------
# GPU: the compiled kernels
# --------------------------------------------------------------------------------------------
@pytest.mark.gpu
@pytest.mark.parametrize("cin,cout,bias", [(8, 16, False), (16, 8, False), (8, 1, True)])
def test_gpu_training_shapes(cin, cout, bias):
    """The feature-weight net's layers at stage 1 of a 640x512, batch-4 training step
    (``[4, C, 9, 256, 320]``); fp32 and bf16, auto picks triton; opcheck on a crop."""
    x32, w, b = random_inputs(4, cin, cout, (9, 256, 320), device="cuda", bias=bias)
    grad_out = torch.randn(4, cout, 9, 256, 320, device="cuda")
    assert bk.resolve("pointwise_conv", x32, w, b)[0] == "triton"
    leaves = [t.detach().double().requires_grad_() for t in (x32, w, b) if t is not None]
    expect = pointwise_conv_reference(*leaves) if bias else pointwise_conv_reference(*leaves, None)
    expect_grads = torch.autograd.grad(expect, leaves, grad_out.double())
    for dtype, tol in ((torch.float32, 1e-6), (torch.bfloat16, 1e-2)):
        x = x32.to(dtype).requires_grad_()
        params = [t.clone().requires_grad_() for t in (w, b) if t is not None]
        got = pointwise_conv(x, params[0], params[1] if bias else None)
        assert got.dtype == dtype and torch.isfinite(got).all()
        assert rel(got, expect) <= tol
        grads = torch.autograd.grad(got, [x] + params, grad_out.to(dtype))
        assert all(torch.isfinite(g).all() for g in grads)
        assert rel(grads[0], expect_grads[0]) <= tol
        for g, e in zip(grads[1:], expect_grads[1:]):
            assert rel(g, e) <= (1e-5 if dtype == torch.float32 else 1e-2)
    crop = x32[:, :, :2, :20, :30].contiguous().requires_grad_()
    torch.library.opcheck(torch.ops.costformer.pointwise_conv.default,
                          (crop, w.clone().requires_grad_(), None if b is None else b.clone().requires_grad_()))
