"""The 1x1 convolution to one channel (``costformer.ops.channel_projection``): the reference
against ``nn.Conv3d``, the fused Triton kernels against the reference, and the pointwise nets'
training path through it.

CPU: the reference equals the conv; float64 gradcheck of the reference; the Triton kernels under
TRITON_INTERPRET=1 (set below before they are first imported) on small odd shapes, float32 and
bfloat16, forward and backward; opcheck of both custom ops; input checks and the backend switch;
a training ``PointwiseNet3D`` with the fused backend gives the modules' output and gradients. GPU
(pytest -m gpu): the training step's largest call.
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
from costformer.ops import channel_projection, channel_projection_reference  # noqa: E402

from conftest import interpreter_only as interp, rel  # noqa: E402


def random_inputs(n=2, c=8, spatial=(3, 7, 29), dtype=torch.float32, device="cpu", grad=False):
    """x ``[n, c, *spatial]``, w ``[c]``, b ``[1]``: random, none of them zero."""
    x = torch.randn(n, c, *spatial, device=device).to(dtype)
    w = torch.randn(c, device=device) * 0.5
    b = torch.randn(1, device=device) * 0.3 + 0.1
    return tuple(t.requires_grad_(grad) for t in (x, w, b))


def test_reference_equals_conv3d():
    conv = nn.Conv3d(8, 1, kernel_size=1)
    x = torch.randn(2, 8, 3, 5, 7)
    with torch.no_grad():
        got = channel_projection_reference(x, conv.weight.view(-1), conv.bias)
        expect = conv(x).squeeze(1)
    assert got.shape == (2, 3, 5, 7) and got.dtype == x.dtype
    assert rel(got, expect) <= 1e-6


def test_gradcheck_reference_float64():
    x, w, b = (t.double().detach().requires_grad_() for t in random_inputs(2, 3, (2, 3, 4)))
    assert torch.autograd.gradcheck(channel_projection_reference, (x, w, b))


def test_input_checks():
    x, w, b = random_inputs()
    with pytest.raises(ValueError, match=r"\[N, C, \*\]"):
        channel_projection(torch.randn(5), w, b)
    with pytest.raises(ValueError, match=r"w must be \[C\] = \[8\]"):
        channel_projection(x, w[:7], b)
    with pytest.raises(ValueError, match=r"b must be \[1\]"):
        channel_projection(x, w, torch.zeros(2))


def test_backend_switch():
    x, w, b = random_inputs()
    assert {"reference", "triton"} <= set(bk.available("channel_projection"))
    assert bk.resolve("channel_projection", x, w, b)[0] == "reference"  # auto off the GPU
    reason = bk._REGISTRY["channel_projection"]["triton"].can_run(x.double(), w, b)
    assert reason and "float64" in reason
    reason = bk._REGISTRY["channel_projection"]["triton"].can_run(*random_inputs(1, 65, (2, 3)))
    assert reason and "65" in reason


# --------------------------------------------------------------------------------------------
# the Triton kernels under the interpreter
# --------------------------------------------------------------------------------------------
@interp
@pytest.mark.parametrize("c", [1, 8, 13])
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-6), (torch.bfloat16, 1e-2)], ids=["fp32", "bf16"])
def test_triton_matches_reference(c, dtype, tol):
    """S = 609 voxels (not a multiple of the block), forward and all three gradients."""
    x, w, b = random_inputs(2, c, (3, 7, 29), dtype=dtype, grad=True)
    grad_out = torch.randn(2, 3, 7, 29).to(dtype)
    got = channel_projection(x, w, b, backend="triton")
    assert got.shape == (2, 3, 7, 29) and got.dtype == dtype and torch.isfinite(got).all()
    xf = x.detach().float().requires_grad_()
    expect = channel_projection_reference(xf, w, b)
    assert rel(got, expect) <= tol
    gx, gw, gb = torch.autograd.grad(got, (x, w, b), grad_out)
    ex, ew, eb = torch.autograd.grad(expect, (xf, w, b), grad_out.float())
    assert gx.dtype == dtype and gw.dtype == w.dtype and gb.dtype == b.dtype
    assert all(torch.isfinite(g).all() for g in (gx, gw, gb))
    assert rel(gx, ex) <= tol and rel(gw, ew) <= 1e-5 and rel(gb, eb) <= 1e-5


@interp
def test_triton_2d_maps_and_strides():
    """A [N, C, H, W] map, a channel slice (not contiguous) and a transposed output gradient."""
    x = torch.randn(3, 12, 9, 11)[:, 2:10].requires_grad_()
    w, b = torch.randn(8, requires_grad=True), torch.randn(1, requires_grad=True)
    grad_out = torch.randn(3, 11, 9).transpose(1, 2)
    got = channel_projection(x, w, b, backend="triton")
    expect = channel_projection_reference(x, w, b)
    assert rel(got, expect) <= 1e-6
    for a, e in zip(torch.autograd.grad(got, (x, w, b), grad_out), torch.autograd.grad(expect, (x, w, b), grad_out)):
        assert rel(a, e) <= 1e-5


@interp
def test_triton_gradient_is_the_same_on_every_call():
    x, w, b = random_inputs(2, 8, (2, 33, 40), grad=True)  # three programs a batch entry: partials summed
    grad_out = torch.randn(2, 2, 33, 40)
    first = torch.autograd.grad(channel_projection(x, w, b, backend="triton"), (x, w, b), grad_out)
    again = torch.autograd.grad(channel_projection(x, w, b, backend="triton"), (x, w, b), grad_out)
    assert all(torch.equal(a, c) for a, c in zip(first, again))


@interp
def test_opcheck():
    x, w, b = random_inputs(2, 4, (2, 3, 5), grad=True)
    torch.library.opcheck(torch.ops.costformer.channel_projection.default, (x, w, b))
    dout = torch.randn(2, 2, 3, 5)
    torch.library.opcheck(torch.ops.costformer.channel_projection_backward.default, (dout, x.detach(), w.detach()))


@interp
@pytest.mark.parametrize("last", ["similarity", "conv2"])
def test_training_pointwise_net_through_the_fused_last_layer(last):
    """A PointwiseNet3D in training mode: the same output and parameter gradients as its modules."""
    net = PointwiseNet3D(4, last=last).train()
    x = torch.randn(2, 4, 3, 5, 6, requires_grad=True)
    grad_out = torch.randn(2, 3, 5, 6)
    params = [x] + list(net.parameters())
    state = {k: v.clone() for k, v in net.state_dict().items()}
    expect = net(x)
    expect_grads = torch.autograd.grad(expect, params, grad_out)
    net.load_state_dict(state)  # the running statistics as before the first call
    with bk.use_backend("triton"):
        got = net(x)
    got_grads = torch.autograd.grad(got, params, grad_out)
    assert rel(got, expect) <= 1e-5
    for a, e in zip(got_grads, expect_grads):
        assert rel(a, e) <= 1e-4


# --------------------------------------------------------------------------------------------
# GPU: the compiled kernels
# --------------------------------------------------------------------------------------------
@pytest.mark.gpu
def test_gpu_training_shape():
    """The training step's largest call (the feature-weight net at stage 1 of 640x512, batch 4:
    [4, 8, 9, 256, 320]); fp32 and bf16, auto picks triton; opcheck on a crop."""
    x32, w, b = random_inputs(4, 8, (9, 256, 320), device="cuda")
    grad_out = torch.randn(4, 9, 256, 320, device="cuda")
    assert bk.resolve("channel_projection", x32, w, b)[0] == "triton"
    leaves = [t.detach().double().requires_grad_() for t in (x32, w, b)]
    expect = channel_projection_reference(*leaves)
    expect_grads = torch.autograd.grad(expect, leaves, grad_out.double())
    for dtype, tol in ((torch.float32, 1e-6), (torch.bfloat16, 1e-2)):
        x = x32.to(dtype).requires_grad_()
        wg, bg = w.clone().requires_grad_(), b.clone().requires_grad_()
        got = channel_projection(x, wg, bg)
        assert got.dtype == dtype and torch.isfinite(got).all()
        assert rel(got, expect) <= tol
        grads = torch.autograd.grad(got, (x, wg, bg), grad_out.to(dtype))
        assert all(torch.isfinite(g).all() for g in grads)
        assert rel(grads[0], expect_grads[0]) <= tol
        assert rel(grads[1], expect_grads[1]) <= (1e-5 if dtype == torch.float32 else 1e-2)
        assert rel(grads[2], expect_grads[2]) <= (1e-5 if dtype == torch.float32 else 1e-2)
    crop = x32[:, :, :2, :20, :30].contiguous().requires_grad_()
    torch.library.opcheck(torch.ops.costformer.channel_projection.default,
                          (crop, w.clone().requires_grad_(), b.clone().requires_grad_()))
