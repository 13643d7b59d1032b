"""Small building blocks shared by the backbones: conv + batch-norm + ReLU in 2D and 3D (the last two
one op, :func:`costformer.ops.batch_norm_relu`; a 1x1x1 3D conv through
:func:`costformer.ops.pointwise_conv.conv3d`)."""
from __future__ import annotations

import torch.nn as nn

from ..ops import batch_norm_relu
from ..ops.pointwise_conv import conv3d


class ConvBnReLU(nn.Module):
    """2D conv (no bias) → BatchNorm2d → ReLU; ``[B, Cin, H, W]`` → ``[B, Cout, H', W']``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, pad: int = 1, dilation: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=pad, dilation=dilation, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x):
        return batch_norm_relu(self.conv(x), self.bn)


class ConvBnReLU3D(nn.Module):
    """3D conv (no bias) → BatchNorm3d → ReLU; ``[B, Cin, D, H, W]`` → ``[B, Cout, D', H', W']``.
    A 1x1x1 conv runs as the fused pointwise conv where one runs (a GPU)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, pad: int = 1):
        super().__init__()
        self.conv = nn.Conv3d(in_channels, out_channels, kernel_size, stride=stride, padding=pad, bias=False)
        self.bn = nn.BatchNorm3d(out_channels)

    def forward(self, x):
        return batch_norm_relu(conv3d(self.conv, x), self.bn)
