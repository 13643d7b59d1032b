"""Small building blocks shared by the backbones: conv + batch-norm + ReLU in 2D and 3D (the last two
one op, :func:`costformer.ops.batch_norm_relu`), and the 1x1x1 3D convolution of training."""
from __future__ import annotations

import torch
import torch.nn as nn

from ..ops import batch_norm_relu


def is_pointwise_conv3d(conv: nn.Module) -> bool:
    """Whether ``conv`` is a plain 1x1x1 ``nn.Conv3d`` (stride 1, no padding, no groups)."""
    return (isinstance(conv, nn.Conv3d) and conv.kernel_size == (1, 1, 1) and conv.stride == (1, 1, 1)
            and conv.padding == (0, 0, 0) and conv.dilation == (1, 1, 1) and conv.groups == 1
            and conv.padding_mode == "zeros")


def pointwise_conv3d(x: torch.Tensor, conv: nn.Conv3d) -> torch.Tensor:
    """A 1x1x1 ``conv`` on ``[B, Cin, D, H, W]`` → ``[B, Cout, D, H, W]`` as a batched matmul
    ``W [Cout, Cin] @ x [B, Cin, D·H·W]``, in the volume's own layout; used in training mode.
    cuDNN's 3D convolutions run NDHWC kernels, so each convolution of PatchmatchNet's pointwise nets
    (4 to 16 channels over volumes of up to 10 M voxels a channel at 640x512, batch 4), and each of
    its two backward products, copies its operands to NDHWC and the result back. NCHW↔NHWC copies
    were the largest item of CostFormer-PatchmatchNet's graphed training step on an H200 (11 ms and
    589 copies a step, 2D convolutions' among them). Eval mode keeps the module (the official
    network's numerics; on a GPU the fused :func:`costformer.ops.pointwise_net` runs)."""
    b, cin = x.shape[:2]
    y = torch.matmul(conv.weight.view(conv.out_channels, cin), x.reshape(b, cin, -1))
    if conv.bias is not None:
        y = y + conv.bias.view(1, -1, 1)
    return y.view(b, conv.out_channels, *x.shape[2:])


class ConvBnReLU(nn.Module):
    """2D conv (no bias) → BatchNorm2d → ReLU; ``[B, Cin, H, W]`` → ``[B, Cout, H', W']``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, pad: int = 1, dilation: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=pad, dilation=dilation, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x):
        return batch_norm_relu(self.conv(x), self.bn)


class ConvBnReLU3D(nn.Module):
    """3D conv (no bias) → BatchNorm3d → ReLU; ``[B, Cin, D, H, W]`` → ``[B, Cout, D', H', W']``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, pad: int = 1):
        super().__init__()
        self.conv = nn.Conv3d(in_channels, out_channels, kernel_size, stride=stride, padding=pad, bias=False)
        self.bn = nn.BatchNorm3d(out_channels)

    def forward(self, x):
        y = pointwise_conv3d(x, self.conv) if self.training and is_pointwise_conv3d(self.conv) else self.conv(x)
        return batch_norm_relu(y, self.bn)
