"""Small building blocks shared by the backbones: conv + batch-norm + ReLU in 2D and 3D (the last two
one op, :func:`costformer.ops.batch_norm_relu`; a folded 2D block one cuDNN call,
:func:`costformer.ops.conv_relu.conv_bias_relu`; a 1x1x1 3D conv through
:func:`costformer.ops.pointwise_conv.conv3d`), and 2D nets whose weights are channels-last on a GPU."""
from __future__ import annotations

import torch
import torch.nn as nn

from ..ops import batch_norm_relu
from ..ops.conv_relu import conv_bias_relu
from ..ops.pointwise_conv import conv3d


class ConvBnReLU(nn.Module):
    """2D conv (no bias) → BatchNorm2d → ReLU; ``[B, Cin, H, W]`` → ``[B, Cout, H', W']``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, pad: int = 1, dilation: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=pad, dilation=dilation, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x):
        if isinstance(self.bn, nn.Identity):  # folded (fold_batchnorm): conv + bias + ReLU, one cuDNN call on a GPU
            return conv_bias_relu(self.conv, x)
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


class ChannelsLastOnCuda(nn.Module):
    """A 2D net whose 4D weights are channels-last (NHWC) on a GPU and contiguous elsewhere.

    The layout follows the device on every ``.to()`` / ``.cuda()`` (``_apply``), before an
    optimiser, DDP or a checkpoint sees the parameters (the same ``Parameter`` objects; a state
    dict loads into either layout). With NHWC weights cuDNN runs the convolutions on NHWC maps:
    an NCHW input is read as NHWC inside each conv (no copy kept for backward) and every map after
    it stays NHWC, where cuDNN otherwise wrapped each conv of these few-channel maps in NCHW↔NHWC
    copies both ways (about 8 ms of a 69 ms PatchmatchNet training step, H100;
    ``docs/performance.md``). The fused BatchNorm + ReLU reads NHWC maps in place. On the CPU the
    weights stay contiguous: the official network's bits. The ops after these nets read
    contiguous maps: whoever takes an NHWC output makes it contiguous once (PatchmatchNet's
    ``view_features`` as it stacks the views)."""

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse)
        cuda = any(p.is_cuda for p in self.parameters())
        layout = torch.channels_last if cuda else torch.contiguous_format
        for p in self.parameters():
            if p.dim() == 4 and not p.is_contiguous(memory_format=layout):
                p.data = p.data.contiguous(memory_format=layout)
        return self
