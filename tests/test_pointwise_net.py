"""PatchmatchNet's 1x1x1 per-voxel net (``costformer.ops.pointwise_net``) against the model's
``PointwiseNet3D`` and the fused Triton kernel against the reference.

CPU: the reference equals the module (BatchNorm in eval mode, and folded); the Triton kernel
under TRITON_INTERPRET=1 (set below before the kernel is first imported) on small odd shapes,
float32 and bfloat16; float64 gradcheck of the reference; opcheck of the custom op; input
checks and the backend switch. GPU (pytest -m gpu): a PatchmatchNet stage-1 shape.
"""
from __future__ import annotations

import os

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

from costformer import backend as bk  # noqa: E402
from costformer.models.inference import fold_batchnorm  # noqa: E402
from costformer.models.patchmatchnet import PointwiseNet3D  # noqa: E402
from costformer.ops import pointwise_net, pointwise_net_params, pointwise_net_reference  # noqa: E402
from costformer.ops import pointwise_net as pn  # noqa: E402

from conftest import interpreter_only as interp, rel  # noqa: E402


def random_net(groups: int, last: str = "similarity") -> PointwiseNet3D:
    """A PointwiseNet3D in eval mode with random weights, BatchNorm statistics and affines."""
    net = PointwiseNet3D(groups, last=last)
    with torch.no_grad():
        for block in (net.conv0, net.conv1):
            bn = block.bn
            bn.running_mean.normal_(0.0, 0.5)
            bn.running_var.uniform_(0.5, 2.0)
            bn.weight.uniform_(0.5, 1.5)
            bn.bias.normal_(0.0, 0.3)
    return net.eval()


def random_params(groups: int, c1: int = 16, c2: int = 8, dtype=torch.float32, device="cpu"):
    """Random folded weights ``(w0, b0, w1, b1, w2, b2)``; biases such that some units are off."""
    shapes = [(c1, groups), (c1,), (c2, c1), (c2,), (c2,), (1,)]
    return tuple((torch.randn(s) * (0.5 if len(s) == 2 else 0.3)).to(device, dtype) for s in shapes)


@pytest.mark.parametrize("groups,last", [(4, "similarity"), (8, "conv2")])
def test_reference_equals_module(groups, last):
    net = random_net(groups, last)
    x = torch.randn(2, groups, 3, 5, 7)
    with torch.no_grad():
        expect = net(x)
        got = pointwise_net_reference(x, *pointwise_net_params(net))
    assert got.shape == (2, 3, 5, 7) and got.dtype == x.dtype
    assert rel(got, expect) <= 1e-6


@pytest.mark.parametrize("groups", [4, 8])
def test_reference_equals_module_with_batchnorm_folded(groups):
    net = random_net(groups)
    folded = fold_batchnorm(net)
    assert isinstance(folded.conv0.bn, torch.nn.Identity) and isinstance(folded.conv1.bn, torch.nn.Identity)
    x = torch.randn(2, groups, 3, 5, 7)
    with torch.no_grad():
        expect = net(x)
        got = pointwise_net_reference(x, *pointwise_net_params(folded))
        from_bn = pointwise_net_params(net)
        from_folded = pointwise_net_params(folded)
    assert rel(got, expect) <= 1e-6
    for a, b in zip(from_bn, from_folded):
        assert a.shape == b.shape and torch.allclose(a, b, rtol=1e-5, atol=1e-6)


def test_params_shapes_and_errors():
    net = random_net(8)
    w0, b0, w1, b1, w2, b2 = pointwise_net_params(net)
    assert [tuple(t.shape) for t in (w0, b0, w1, b1, w2, b2)] == [(16, 8), (16,), (8, 16), (8,), (8,), (1,)]
    with pytest.raises(ValueError, match="training"):
        pointwise_net_params(net.train())


def test_reference_math():
    """The formula of the module doc, written out with einsum."""
    params = random_params(8, dtype=torch.float64)
    w0, b0, w1, b1, w2, b2 = params
    x = torch.randn(2, 8, 2, 3, 4, dtype=torch.float64)
    h0 = torch.relu(torch.einsum("cg,bgdhw->bcdhw", w0, x) + b0.view(1, -1, 1, 1, 1))
    h1 = torch.relu(torch.einsum("kc,bcdhw->bkdhw", w1, h0) + b1.view(1, -1, 1, 1, 1))
    expect = torch.einsum("k,bkdhw->bdhw", w2, h1) + b2
    assert rel(pointwise_net_reference(x, *params), expect) < 1e-12


def test_gradcheck_reference_float64():
    params = tuple(p.requires_grad_(True) for p in random_params(4, c1=6, c2=3, dtype=torch.float64))
    x = torch.randn(2, 4, 2, 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(pointwise_net_reference, (x, *params))


def test_input_checks():
    params = random_params(8)
    with pytest.raises(ValueError, match=r"\[B, G, D, H, W\]"):
        pointwise_net(torch.randn(2, 8, 5, 7), *params)
    with pytest.raises(ValueError, match=r"w0 must be \[C1, G\] with G = 4"):
        pointwise_net(torch.randn(1, 4, 2, 3, 3), *params)
    w0, b0, w1, b1, w2, b2 = params
    with pytest.raises(ValueError, match=r"w2 \(7,\) \(expected \(8,\)\)"):
        pointwise_net(torch.randn(1, 8, 2, 3, 3), w0, b0, w1, b1, w2[:7], b2)


def test_backend_switch():
    x = torch.randn(1, 8, 2, 3, 3)
    params = random_params(8)
    assert {"reference", "triton"} <= set(bk.available("pointwise_net"))
    assert bk.resolve("pointwise_net", x, *params)[0] == "reference"  # auto off the GPU
    reason = bk._REGISTRY["pointwise_net"]["triton"].can_run(x.double(), *params)
    assert reason and "float64" in reason
    reason = bk._REGISTRY["pointwise_net"]["triton"].can_run(torch.randn(1, 65, 2, 3, 3), *random_params(65))
    assert reason and "65" in reason


def test_triton_needs_the_interpreter_on_the_cpu(monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    reason = bk._REGISTRY["pointwise_net"]["triton"].can_run(torch.randn(1, 4, 2, 3, 3), *random_params(4))
    assert reason is not None and "TRITON_INTERPRET" in reason


# --------------------------------------------------------------------------------------------
# the Triton kernel under the interpreter
# --------------------------------------------------------------------------------------------
@interp
@pytest.mark.parametrize("groups", [4, 8])
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.bfloat16, 2e-2)], ids=["fp32", "bf16"])
def test_triton_matches_reference(groups, dtype, tol):
    params = random_params(groups)
    x = torch.randn(2, groups, 3, 7, 29).to(dtype)  # S = 609 voxels: not a multiple of the block
    got = pointwise_net(x, *params, backend="triton")
    expect = pointwise_net_reference(x.float(), *params)
    assert got.shape == (2, 3, 7, 29) and got.dtype == dtype
    assert torch.isfinite(got).all()
    assert rel(got, expect) <= tol


@interp
def test_triton_other_sizes_and_strides():
    """G = 13, C1 = 12 (padded to 16), C2 = 5; a non-contiguous x (a channel slice) is copied first."""
    params = random_params(13, c1=12, c2=5)
    x = torch.randn(2, 20, 2, 5, 9)[:, 3:16]
    got = pointwise_net(x, *params, backend="triton")
    assert rel(got, pointwise_net_reference(x, *params)) <= 1e-5


@interp
def test_triton_gradient_is_the_reference_gradient():
    params = tuple(p.requires_grad_(True) for p in random_params(4))
    x = torch.randn(2, 4, 2, 3, 5, requires_grad=True)
    grad_out = torch.randn(2, 2, 3, 5)
    got = torch.autograd.grad(pointwise_net(x, *params, backend="triton"), (x, *params), grad_out)
    expect = torch.autograd.grad(pointwise_net_reference(x, *params), (x, *params), grad_out)
    for a, b in zip(got, expect):
        assert rel(a, b) <= 1e-5


@interp
def test_opcheck():
    params = tuple(p.requires_grad_(True) for p in random_params(4, c1=6, c2=3))
    x = torch.randn(2, 4, 2, 3, 5, requires_grad=True)
    torch.library.opcheck(torch.ops.costformer.pointwise_net.default, (x, *params))


# --------------------------------------------------------------------------------------------
# GPU: the compiled kernel
# --------------------------------------------------------------------------------------------
@pytest.mark.gpu
@pytest.mark.parametrize("groups", [4, 8])
def test_gpu_stage_shape(groups):
    """PatchmatchNet stage 1 of a 1152x864 image: [1, G, 8, 216, 288]; fp32 and bf16, auto picks triton."""
    from costformer.testing import ieee_fp32

    params = random_params(groups, device="cuda")
    x32 = torch.randn(1, groups, 8, 216, 288, device="cuda")
    with ieee_fp32():  # the reference's cuDNN convolutions in fp32, not TF32
        expect = pointwise_net_reference(x32, *params)
    assert bk.resolve("pointwise_net", x32, *params)[0] == "triton"
    for dtype, tol in ((torch.float32, 1e-5), (torch.bfloat16, 2e-2)):
        got = pointwise_net(x32.to(dtype), *params, backend="triton")
        assert got.dtype == dtype and torch.isfinite(got).all()
        assert rel(got, expect) <= tol
    torch.library.opcheck(torch.ops.costformer.pointwise_net.default, (x32[:, :, :2, :20, :30].contiguous(), *params))
