"""A folded conv block at inference: ``relu(conv2d(x, w, b))`` in one cuDNN call.

Once :func:`costformer.models.fold_batchnorm` has merged a ``ConvBnReLU``'s BatchNorm into its
convolution, the block is a 2D convolution with a bias, then a ReLU. Run as modules, cuDNN's
convolution is followed by two more passes over the output, each a launch: the bias added in place
(``aten::add_``) and the ReLU (``aten::clamp_min_``); at PatchmatchNet's full-resolution layers
(8 channels, 1152x864) they cost about as much as the convolution (H100,
``bf16_account_inference_*.json``). On a GPU without autograd, :func:`conv_bias_relu` runs
``aten::cudnn_convolution_relu`` instead: cuDNN's fused convolution + bias + activation, the
output written once. Its weights keep their layout (channels-last on a GPU,
:class:`costformer.models.layers.ChannelsLastOnCuda`).

Under autocast (autocast does not cast this op's arguments itself) a block of at most
:data:`FP32_MAX_IN_CHANNELS` input channels runs in fp32 (TF32), the others in the autocast dtype,
with a copy of their weights in it kept between calls (:func:`~costformer.ops.weight_cast.weight_as`).
PatchmatchNet's blocks of 1, 3 and 8 input channels are its full-resolution ones: there cuDNN's
bf16 kernels were slower than its TF32 ones, and the images come in fp32. Measured end to end,
graphed, 1152x864 (H100): PatchmatchNet's bf16 forward 9.65 ms before this op, 8.42 and 8.53 ms with
this rule, 9.19 and 9.01 ms with every block in fp32; all blocks in bf16 gave 8.80 and 8.82 ms on an
H200 where this rule gave 8.39 (``docs/performance.md``).

Elsewhere (the CPU, training, a gradient wanted, a conv without a bias) the reference
:func:`conv_bias_relu_reference` runs: the module's own convolution, then the ReLU in place — what
the block computed before.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..backend import always, register, resolve, set_auto_order
from .weight_cast import weight_as


def conv_bias_relu_reference(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    """``relu(conv(x))``: ``x [B, Cin, H, W]`` → ``[B, Cout, H', W']`` (module doc)."""
    return F.relu(conv(x), inplace=True)


FP32_MAX_IN_CHANNELS = 8  # under autocast, blocks of at most this many input channels run in fp32 (module doc)


def _can_run_cudnn(conv: nn.Conv2d, x: torch.Tensor) -> Optional[str]:
    if not isinstance(conv, nn.Conv2d) or x.dim() != 4:
        return "needs an nn.Conv2d on a 4D map"
    if conv.bias is None:
        return "needs a conv with a bias (a folded block)"
    if conv.padding_mode != "zeros" or isinstance(conv.padding, str):
        return "needs numeric zero padding"
    if not x.is_cuda:
        return "needs a CUDA tensor"
    if torch.is_grad_enabled():
        return "inference only (no autograd through cuDNN's fused op)"
    return None


def conv_bias_relu_cudnn(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    """``cuda`` backend of :func:`conv_bias_relu`: ``aten::cudnn_convolution_relu`` (module doc)."""
    dt = x.dtype
    if torch.is_autocast_enabled("cuda"):
        dt = torch.float32 if conv.in_channels <= FP32_MAX_IN_CHANNELS else torch.get_autocast_dtype("cuda")
    fmt = torch.channels_last if conv.weight.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format
    weight = weight_as(conv.weight, dt, memory_format=fmt)
    bias = weight_as(conv.bias, dt)
    return torch.cudnn_convolution_relu(x.to(dt), weight, bias, conv.stride, conv.padding, conv.dilation,
                                        conv.groups)


def conv_bias_relu(conv: nn.Conv2d, x: torch.Tensor, *, backend: Optional[str] = None) -> torch.Tensor:
    """``relu(conv(x))`` for a 2D convolution with a bias: ``x [B, Cin, H, W]`` → ``[B, Cout, H', W']``;
    cuDNN's fused convolution + bias + ReLU on a GPU without autograd (module doc), else the reference.
    ``backend`` overrides the switch (:mod:`costformer.backend`)."""
    _, fn = resolve(OP, conv, x, backend=backend)
    return fn(conv, x)


OP = "conv_bias_relu"
register(OP, "reference", conv_bias_relu_reference, always)
register(OP, "cuda", conv_bias_relu_cudnn, _can_run_cudnn)
set_auto_order(OP, ("cuda",))
