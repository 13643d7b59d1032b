"""The folded conv block's op (costformer.ops.conv_relu): the reference is the block as it was, the
cuDNN path agrees with it on a GPU (fp32, bf16 autocast, NCHW and NHWC maps; under autocast the
blocks of few input channels in fp32), and the dispatch falls back wherever the fused op cannot run."""
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from costformer import use_backend
from costformer.backend import BackendUnavailable
from costformer.models import fold_batchnorm
from costformer.models.layers import ConvBnReLU
from costformer.ops.conv_relu import FP32_MAX_IN_CHANNELS, conv_bias_relu, conv_bias_relu_reference


def rel(a, b):
    return ((a.double() - b.double()).norm() / b.double().norm()).item()


def folded_block(cin, cout, k, stride, pad, seed=0):
    torch.manual_seed(seed)
    block = ConvBnReLU(cin, cout, k, stride, pad)
    with torch.no_grad():
        block.bn.running_mean.uniform_(-0.5, 0.5)
        block.bn.running_var.uniform_(0.5, 2.0)
        block.bn.weight.uniform_(0.5, 1.5)
        block.bn.bias.uniform_(-0.3, 0.3)
    block.eval()
    return block, fold_batchnorm(block)


def test_folded_block_on_the_cpu_is_the_module_bit_for_bit():
    block, folded = folded_block(3, 8, 3, 1, 1)
    x = torch.randn(2, 3, 17, 23)
    with torch.no_grad():
        want = F.relu(folded.conv(x))
        got = folded(x)
        unfolded = block(x)
    assert torch.equal(got, want)
    assert rel(got, unfolded) < 1e-5
    assert (got >= 0).all() and (got > 0).any()


def test_dispatch_falls_back_where_the_fused_op_cannot_run():
    _, folded = folded_block(8, 16, 5, 2, 2)
    x = torch.randn(1, 8, 12, 16)
    with torch.no_grad():
        want = conv_bias_relu_reference(folded.conv, x.clone())
        assert torch.equal(conv_bias_relu(folded.conv, x), want)  # the CPU: the reference
        with pytest.raises(BackendUnavailable, match="CUDA"):
            conv_bias_relu(folded.conv, x, backend="cuda")
    with pytest.raises(BackendUnavailable, match="bias"):  # a conv without a bias is not a folded block
        conv_bias_relu(nn.Conv2d(8, 4, 3, bias=False), x, backend="cuda")
    with pytest.raises(BackendUnavailable, match="padding"):
        conv_bias_relu(nn.Conv2d(8, 4, 3, padding="same"), x, backend="cuda")


def test_gradients_flow_through_the_reference():
    _, folded = folded_block(3, 4, 3, 1, 1)
    x = torch.randn(1, 3, 9, 11, dtype=torch.float64, requires_grad=True)
    conv = folded.conv.double()
    assert torch.autograd.gradcheck(lambda t: conv_bias_relu(conv, t), (x,))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("shape", [(3, 8, 3, 1, 1, 96, 128), (8, 8, 3, 1, 1, 96, 128), (8, 16, 5, 2, 2, 96, 128),
                                   (16, 16, 3, 1, 1, 48, 64), (1, 8, 3, 1, 1, 48, 64)])
@pytest.mark.parametrize("nhwc", [False, True])
def test_cudnn_fused_block_matches_the_reference(shape, nhwc):
    cin, cout, k, stride, pad, h, w = shape
    _, folded = folded_block(cin, cout, k, stride, pad, seed=cin + cout)
    folded = folded.cuda()
    fmt = torch.channels_last if nhwc else torch.contiguous_format
    folded.conv.weight.data = folded.conv.weight.data.contiguous(memory_format=fmt)
    x = torch.randn(2, cin, h, w, device="cuda").contiguous(memory_format=fmt)
    with torch.no_grad():
        ref = conv_bias_relu_reference(folded.conv, x.clone())
        got = conv_bias_relu(folded.conv, x, backend="cuda")
        assert got.dtype == torch.float32 and got.shape == ref.shape
        assert rel(got, ref) < 2e-3  # TF32 either way (PyTorch's default for cuDNN)
        with torch.autocast("cuda", torch.bfloat16):
            ref16 = conv_bias_relu_reference(folded.conv, x.clone())
            got16 = conv_bias_relu(folded.conv, x, backend="cuda")
            again = conv_bias_relu(folded.conv, x, backend="cuda")  # the kept bf16 weights
    # the op's dtype rule under autocast: few input channels in fp32, the others in bf16
    assert got16.dtype == (torch.float32 if cin <= FP32_MAX_IN_CHANNELS else torch.bfloat16)
    assert ref16.dtype == torch.bfloat16
    assert torch.isfinite(got16).all()
    assert rel(got16.float(), ref) < 2e-2 and rel(ref16.float(), ref) < 2e-2
    assert torch.equal(got16, again)
    with torch.enable_grad():  # a gradient wanted: the reference, whatever the switch says
        xg = x.clone().requires_grad_()
        y = conv_bias_relu(folded.conv, xg)
        y.sum().backward()
    assert xg.grad is not None and torch.isfinite(xg.grad).all()
    with use_backend("reference"), torch.no_grad():
        assert torch.equal(conv_bias_relu(folded.conv, x.clone()), ref)
