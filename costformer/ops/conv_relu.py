"""A folded conv block at inference: ``relu(conv2d(x, w, b))`` in one cuDNN call.

Once :func:`costformer.models.fold_batchnorm` has merged a ``ConvBnReLU``'s BatchNorm into its
convolution, the block is a 2D convolution with a bias, then a ReLU. Run as modules, cuDNN's
convolution is followed by two more passes over the output, each a launch: the bias added in place
(``aten::add_``) and the ReLU (``aten::clamp_min_``); at PatchmatchNet's full-resolution layers
(8 channels, 1152x864) they cost about as much as the convolution (H100,
``bf16_account_inference_*.json``). On a GPU without autograd, :func:`conv_bias_relu` runs
``aten::cudnn_convolution_relu`` instead: cuDNN's fused convolution + bias + activation, the
output written once. Under autocast it takes the autocast dtype, as ``nn.Conv2d`` would (autocast
does not cast that op's arguments itself). Its weights keep their layout (channels-last on a GPU,
:class:`costformer.models.layers.ChannelsLastOnCuda`), and a bf16 copy of them is kept between
calls (:func:`~costformer.ops.weight_cast.weight_as`).

Elsewhere (the CPU, training, a gradient wanted, a conv without a bias) the reference
:func:`conv_bias_relu_reference` runs: the module's own convolution, then the ReLU in place — what
the block computed before.
"""
from __future__ import annotations

import os
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..backend import always, register, resolve, set_auto_order
from .weight_cast import weight_as


def conv_bias_relu_reference(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    """``relu(conv(x))``: ``x [B, Cin, H, W]`` → ``[B, Cout, H', W']`` (module doc)."""
    return F.relu(conv(x), inplace=True)


def _can_run_cudnn(conv: nn.Conv2d, x: torch.Tensor) -> Optional[str]:
    if not x.is_cuda:
        return "needs a CUDA tensor"
    if not isinstance(conv, nn.Conv2d) or x.dim() != 4:
        return "needs an nn.Conv2d on a 4D map"
    if conv.bias is None:
        return "needs a conv with a bias (a folded block)"
    if conv.padding_mode != "zeros" or isinstance(conv.padding, str):
        return "needs numeric zero padding"
    if torch.is_grad_enabled():
        return "inference only (no autograd through cuDNN's fused op)"
    return None


def conv_bias_relu_cudnn(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    """``cuda`` backend of :func:`conv_bias_relu`: ``aten::cudnn_convolution_relu`` (module doc)."""
    dt = torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else x.dtype
    if os.environ.get("COSTFORMER_CONV_RELU") == "2" and torch.is_autocast_enabled("cuda") and conv.in_channels <= 8:
        dt = torch.float32
    if os.environ.get("COSTFORMER_CONV_RELU") == "3" and torch.is_autocast_enabled("cuda"):
        dt = torch.float32
    fmt = torch.channels_last if conv.weight.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format
    weight = weight_as(conv.weight, dt, memory_format=fmt)
    bias = weight_as(conv.bias, dt)
    return torch.cudnn_convolution_relu(x.to(dt), weight, bias, conv.stride, conv.padding, conv.dilation,
                                        conv.groups)


def conv_bias_relu(conv: nn.Conv2d, x: torch.Tensor, *, backend: Optional[str] = None) -> torch.Tensor:
    """``relu(conv(x))`` for a 2D convolution with a bias: ``x [B, Cin, H, W]`` → ``[B, Cout, H', W']``;
    cuDNN's fused convolution + bias + ReLU on a GPU without autograd (module doc), else the reference.
    ``backend`` overrides the switch (:mod:`costformer.backend`)."""
    if os.environ.get("COSTFORMER_CONV_RELU") == "0":
        return conv_bias_relu_reference(conv, x)
    _, fn = resolve(OP, conv, x, backend=backend)
    return fn(conv, x)


OP = "conv_bias_relu"
register(OP, "reference", conv_bias_relu_reference, always)
register(OP, "cuda", conv_bias_relu_cudnn, _can_run_cudnn)
set_auto_order(OP, ("cuda",))
