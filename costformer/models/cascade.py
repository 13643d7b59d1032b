"""The cascade backbone shared by CasMVSNet (Gu et al., CVPR 2020) and UniMVSNet (Peng et al., CVPR 2022),
compatible with their public code (alibaba/cascade-stereo, prstrive/UniMVSNet): the same modules
under the same names, so that their checkpoints' state dicts load as they are, and the same
computation (tested against outputs of their code, ``tests/test_official_cascades.py``).

Pipeline: an FPN feature net (3 stages: 32 channels at 1/4, 16 at 1/2, 8 at full resolution), run
on each view, then per stage, coarse to fine, depth hypotheses → a cost volume ``[B, C, D, h, w]``
over the reference and the warped sources (eq. 1 of CostFormer): the variance (CasMVSNet;
:func:`costformer.ops.variance_cost`, fused on a GPU) or UniMVSNet's adaptive aggregation → a 3D
U-Net (base channels 8) down to one channel, the regularised cost ``[B, D, h, w]`` → the subclass's
regression (softmax expectation for CasMVSNet, the unification representation for UniMVSNet).
The depth of one stage centres the hypotheses of the next.

Stages are numbered as in CasMVSNet: **1 is the coarsest (1/4 resolution), 3 the finest (full
resolution)** — the opposite of PatchmatchNet's numbering (3 = coarsest). Stage ``s`` runs at
``1 / 2**(3 - s)`` of the (padded) image.

Hypotheses (``ndepths`` 48/32/8, ``depth_interval_ratios`` 4/2/1 of the base interval
``Δ = (dmax − dmin) / 192``; the originals take MVSNet's 192 ``depth_values`` from ``dmin`` to ``dmax``):
  * stage 1: ``ndepth`` values uniform over ``[dmin, dmax]`` (both included);
  * stage k > 1: ``ndepth`` values uniform over ``d ± ndepth/2 · ratio · Δ`` around the previous
    stage's depth ``d`` (detached, resampled to this stage's grid as each original does: see
    :meth:`CascadeMVSNet.previous_depth`), spacing ``ndepth · ratio · Δ / (ndepth − 1)``; nothing
    keeps them positive (as in the originals; the warp samples nothing at or behind a camera).

The originals' conventions, kept: the warp normalises the grid as ``x / ((W − 1) / 2) − 1`` and
samples with ``align_corners=False`` (a half-pixel shift against the scaled intrinsics, which their
weights were trained with). The fused warp ops sample with ``align_corners=True``; the shift is an
affine map of the source pixel, ``x' = x · W / (W − 1) − 1/2`` (and so for y), put into the source
projection (:func:`half_pixel_shifted`), so the ops sample exactly where the originals do.

Where this implementation differs, and why:
  * The originals need sides that are multiples of 32 (the 1/4-resolution U-Net halves three
    times). Other sizes are padded (replicate) at the bottom/right to multiples of 32 with the
    intrinsics unchanged, and outputs are cropped back; stage maps in the outputs live on the
    padded grid (top-left aligned). The source views' features are 0 in the padding (a warp into
    it reads 0, as outside an unpadded image). ``ndepths`` must be multiples of 8 for the same
    reason along depth.
  * The base interval, and UniMVSNet's stage-1 interval, are per sample; the originals take the
    first sample's for the whole batch (the same for batch 1).
  * The warp samples nothing (zero) where a hypothesis lies at or behind the source camera (depth
    ≤ 1e-3 there); the originals project such points through the camera centre.
  * Images in [0, 1] (the originals' loaders divide by 255, no mean/std).
  * Every stage has its own U-Net (cascade-stereo's default ``share_cr=False``), base channels
    8/8/8; batch-norm momentum is PyTorch's default 0.1 (as theirs).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..ops import batch_norm_relu, variance_cost
from .layers import ConvBnReLU, ConvBnReLU3D
from .patchmatchnet import check_inputs, projection_matrices

STAGES = (1, 2, 3)  # coarse to fine; stage s runs at 1 / 2**(3 - s) of the image
FEATURE_CHANNELS = {1: 32, 2: 16, 3: 8}
BASE_DIVISIONS = 192  # the base interval is (dmax - dmin) / 192 (CasMVSNet's 192 DTU hypotheses)
PAD_MULTIPLE = 32


def stage_scale(stage: int) -> float:
    """Resolution of ``stage`` relative to the image: 1/4, 1/2, 1."""
    return 0.5 ** (max(STAGES) - stage)


def per_stage(values: Sequence, name: str) -> dict[int, object]:
    """Per-stage settings listed coarse to fine (stage 1, 2, 3) → ``{stage: value}``."""
    values = list(values)
    if len(values) != len(STAGES):
        raise ValueError(f"{name} needs one value per stage (stage 1, 2, 3 = coarse to fine), got {values}")
    return dict(zip(STAGES, values))


def pad_to_multiple(images: torch.Tensor, multiple: int) -> torch.Tensor:
    """Replicate-pad ``[B, N, 3, H, W]`` at the bottom/right to multiples of ``multiple`` (K unchanged)."""
    h, w = images.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return images
    b, n = images.shape[:2]
    flat = F.pad(images.flatten(0, 1), (0, pw, 0, ph), mode="replicate")
    return flat.view(b, n, 3, h + ph, w + pw)


def zero_source_padding(feat: torch.Tensor, h: int, w: int, hp: int, wp: int) -> torch.Tensor:
    """``[B, N, C, hs, ws]`` features of images padded from ``h x w`` to ``hp x wp`` → the same with the
    source views (1..N−1) 0 at the rows / columns past the image (``ceil(h · hs / hp)`` on): a warp
    that lands in the padding reads 0, as it does outside an image of a size that needs no padding
    (the warp's zero padding), instead of the replicated border. The reference view keeps its
    padded features (its outputs there are cropped)."""
    hs, ws = feat.shape[-2:]
    rows, cols = -(-h * hs // hp), -(-w * ws // wp)
    if rows >= hs and cols >= ws or feat.shape[1] < 2:
        return feat
    keep = torch.zeros(1, feat.shape[1], 1, hs, ws, dtype=feat.dtype, device=feat.device)
    keep[:, 0].fill_(1)  # (fill_: no host-to-device copy under a CUDA graph capture)
    keep[:, 1:, :, :rows, :cols].fill_(1)
    return feat * keep


class CascadeFeatureNet(nn.Module):
    """FPN (base 8 channels): ``[B, 3, H, W]`` → ``{1: [B,32,H/4,W/4], 2: [B,16,H/2,W/2], 3: [B,8,H,W]}``
    (the originals' ``FeatureNet(arch_mode="fpn")``, their module names)."""

    def __init__(self, base: int = 8):
        super().__init__()
        self.conv0 = nn.Sequential(ConvBnReLU(3, base, 3, 1, 1), ConvBnReLU(base, base, 3, 1, 1))
        self.conv1 = nn.Sequential(
            ConvBnReLU(base, 2 * base, 5, 2, 2), ConvBnReLU(2 * base, 2 * base, 3, 1, 1), ConvBnReLU(2 * base, 2 * base, 3, 1, 1)
        )
        self.conv2 = nn.Sequential(
            ConvBnReLU(2 * base, 4 * base, 5, 2, 2), ConvBnReLU(4 * base, 4 * base, 3, 1, 1), ConvBnReLU(4 * base, 4 * base, 3, 1, 1)
        )
        top = 4 * base
        self.out1 = nn.Conv2d(top, 4 * base, 1, bias=False)
        self.inner1 = nn.Conv2d(2 * base, top, 1, bias=True)
        self.inner2 = nn.Conv2d(base, top, 1, bias=True)
        self.out2 = nn.Conv2d(top, 2 * base, 3, padding=1, bias=False)
        self.out3 = nn.Conv2d(top, base, 3, padding=1, bias=False)

    def forward(self, x: torch.Tensor) -> dict[int, torch.Tensor]:
        full = self.conv0(x)
        half = self.conv1(full)
        top = self.conv2(half)
        out = {1: self.out1(top)}
        top = F.interpolate(top, scale_factor=2.0, mode="nearest") + self.inner1(half)
        out[2] = self.out2(top)
        top = F.interpolate(top, scale_factor=2.0, mode="nearest") + self.inner2(full)
        out[3] = self.out3(top)
        return out


class DeconvBnReLU3D(nn.Module):
    """Transposed 3D conv (3x3x3, stride 2, no bias) → BatchNorm3d → ReLU: doubles D, H and W."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.ConvTranspose3d(in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=False)
        self.bn = nn.BatchNorm3d(out_channels)

    def forward(self, x):
        return batch_norm_relu(self.conv(x), self.bn)


class CostRegNet(nn.Module):
    """3D U-Net regularisation: ``[B, C, D, h, w]`` → ``[B, 1, D, h, w]`` (D, h, w multiples of 8).

    Three stride-2 levels (base, 2·base, 4·base, 8·base channels), transposed convs back up with
    skip additions, a plain 3x3x3 conv to one channel (the originals' ``CostRegNet``, their names).
    """

    def __init__(self, in_channels: int, base: int = 8):
        super().__init__()
        self.conv0 = ConvBnReLU3D(in_channels, base)
        self.conv1 = ConvBnReLU3D(base, 2 * base, stride=2)
        self.conv2 = ConvBnReLU3D(2 * base, 2 * base)
        self.conv3 = ConvBnReLU3D(2 * base, 4 * base, stride=2)
        self.conv4 = ConvBnReLU3D(4 * base, 4 * base)
        self.conv5 = ConvBnReLU3D(4 * base, 8 * base, stride=2)
        self.conv6 = ConvBnReLU3D(8 * base, 8 * base)
        self.conv7 = DeconvBnReLU3D(8 * base, 4 * base)
        self.conv9 = DeconvBnReLU3D(4 * base, 2 * base)
        self.conv11 = DeconvBnReLU3D(2 * base, base)
        self.prob = nn.Conv3d(base, 1, 3, padding=1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c0 = self.conv0(x)
        c2 = self.conv2(self.conv1(c0))
        c4 = self.conv4(self.conv3(c2))
        x = c4 + self.conv7(self.conv6(self.conv5(c4)))
        x = c2 + self.conv9(x)
        x = c0 + self.conv11(x)
        return self.prob(x)


def half_pixel_shifted(proj: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """``[..., 4, 4]`` projections to a ``h x w`` grid, with the originals' half-pixel shift put in front:
    pixel ``x → x · w / (w − 1) − 1/2``, ``y → y · h / (h − 1) − 1/2`` (module doc). Sampling the result
    with ``align_corners=True`` is sampling ``proj`` with ``align_corners=False`` after a grid
    normalised as ``x / ((w − 1) / 2) − 1``."""
    shift = torch.eye(4, dtype=proj.dtype, device=proj.device)
    # fill_ takes the value as a kernel argument: an item assignment copies a host scalar to the
    # device, which a CUDA graph capture refuses (the cascades' graphed training step failed so)
    shift[0, 0].fill_(w / max(w - 1, 1))
    shift[1, 1].fill_(h / max(h - 1, 1))
    shift[:2, 2].fill_(-0.5)
    return shift @ proj


def uniform_hypotheses(depth_min: torch.Tensor, depth_max: torch.Tensor, ndepth: int, h: int, w: int):
    """Stage 1: ``ndepth`` depths uniform over ``[dmin, dmax]``.

    Returns ``(hypotheses [B, ndepth, h, w], spacing [B])``.
    """
    b = depth_min.shape[0]
    spacing = (depth_max - depth_min) / (ndepth - 1)
    steps = torch.arange(ndepth, device=depth_min.device, dtype=depth_min.dtype)
    values = depth_min.view(b, 1) + steps.view(1, ndepth) * spacing.view(b, 1)
    return values.view(b, ndepth, 1, 1).expand(b, ndepth, h, w).contiguous(), spacing


def local_hypotheses(depth: torch.Tensor, ndepth: int, interval: torch.Tensor):
    """Stage k > 1: ``ndepth`` depths uniform over ``depth ± ndepth/2 · interval``.

    ``depth`` ``[B, 1, h, w]`` (the previous stage's, on this stage's grid), ``interval`` ``[B]`` =
    ratio · base interval. Returns ``(hypotheses [B, ndepth, h, w], spacing [B])``, no gradient.
    """
    depth = depth.detach()
    b = depth.shape[0]
    half = (ndepth / 2 * interval).view(b, 1, 1, 1)
    spacing = (2 * half) / (ndepth - 1)  # (max - min) / (n - 1), as the originals compute it
    steps = torch.arange(ndepth, device=depth.device, dtype=depth.dtype).view(1, ndepth, 1, 1)
    return (depth - half) + steps * spacing, spacing.view(b)


class CascadeMVSNet(nn.Module):
    """The shared cascade; subclasses define :meth:`regress`, :meth:`loss` and how the previous
    depth is resampled (:meth:`previous_depth`).

    Args (per-stage lists coarse to fine, stage 1, 2, 3):
        ndepths: hypotheses per stage (multiples of 8), default 48/32/8.
        depth_interval_ratios: window spacing over the base interval, default 4/2/1.
        regularization_channels: base channels of each stage's 3D U-Net, default 8/8/8.
        base_divisions: the base interval is ``(dmax − dmin) / base_divisions`` (192).
        stage_weights: loss weight per stage, default 0.5/1.0/2.0.

    Forward: ``images`` ``[B, N, 3, H, W]`` in [0, 1] (view 0 the reference), ``intrinsics``
    ``[B, N, 3, 3]`` at image resolution, ``extrinsics`` ``[B, N, 4, 4]`` world→camera,
    ``depth_min`` / ``depth_max`` ``[B]``. Returns a dict:
      ``depth`` ``[B, 1, H, W]`` and ``confidence`` ``[B, 1, H, W]`` (stage 3's);
      ``stage_depths`` ``{s: [[B, 1, Hp·f_s, Wp·f_s]]}`` (one map per stage, ``f_s`` = 1/4, 1/2, 1,
      ``Hp``, ``Wp`` = H, W rounded up to multiples of 32); ``hypotheses`` ``{s: [B, D_s, h_s, w_s]}``,
      ``intervals`` ``{s: [B]}`` (hypothesis spacing), ``logits`` ``{s: [B, D_s, h_s, w_s]}`` (the
      regularised cost after RRT, before the softmax / sigmoid), ``stage_confidence`` ``{s: ...}``.
    """

    pad_multiple = PAD_MULTIPLE

    def __init__(
        self,
        ndepths: Sequence[int] = (48, 32, 8),
        depth_interval_ratios: Sequence[float] = (4, 2, 1),
        regularization_channels: Sequence[int] = (8, 8, 8),
        base_divisions: int = BASE_DIVISIONS,
        stage_weights: Sequence[float] = (0.5, 1.0, 2.0),
    ):
        super().__init__()
        self.config = dict(
            ndepths=tuple(int(n) for n in ndepths),
            depth_interval_ratios=tuple(float(r) for r in depth_interval_ratios),
            regularization_channels=tuple(int(c) for c in regularization_channels),
            base_divisions=int(base_divisions),
            stage_weights=tuple(float(x) for x in stage_weights),
        )
        self.ndepths = per_stage(self.config["ndepths"], "ndepths")
        self.ratios = per_stage(self.config["depth_interval_ratios"], "depth_interval_ratios")
        self.stage_weights = per_stage(self.config["stage_weights"], "stage_weights")
        channels = per_stage(self.config["regularization_channels"], "regularization_channels")
        for s, n in self.ndepths.items():
            if n < 8 or n % 8:
                raise ValueError(f"stage {s}: ndepth must be a positive multiple of 8 (the U-Net halves D three times), got {n}")
        if base_divisions < 1:
            raise ValueError(f"base_divisions must be >= 1, got {base_divisions}")
        self.feature = CascadeFeatureNet()
        self.cost_regularization = nn.ModuleList(CostRegNet(FEATURE_CHANNELS[s], channels[s]) for s in STAGES)
        self.cost_transformers = nn.ModuleDict()
        self.regression_transformers = nn.ModuleDict()

    # ----- plug-in protocol -----
    def plugin_slots(self) -> dict:
        """``{"cost": {stage: C}, "regression": {(stage, 1): D}}``, coarse to fine (one regression per stage)."""
        return {
            "cost": {s: FEATURE_CHANNELS[s] for s in STAGES},
            "regression": {(s, 1): self.ndepths[s] for s in STAGES},
        }

    def plugin_defaults(self) -> dict:
        """CostFormer's settings for the cascade (the paper gives none for this backbone).

        RDACT: 2 layers (one DATL + one DASTL, the smallest pair that mixes across shifted
        windows) and E = 8 at every stage — PatchmatchNet's E at its stages of 8 groups, head dim
        4; the cost volumes here already carry 32/16/8 channels and a 3D U-Net follows, so a light
        transformer keeps the overhead proportionate. RRT: E = D (48/32/8) — the paper's
        PatchmatchNet RRT widths track D (32 for 48, 16 for 16, 8 for 8) and the cost has D channels.
        """
        return {"rdact_layers": {s: 2 for s in STAGES}, "rdact_embed": {s: 8 for s in STAGES}, "rrt_embed": "depth"}

    # ----- per stage -----
    def previous_depth(self, depth: torch.Tensor, stage: int, image_hw: tuple[int, int], hw: tuple[int, int]) -> torch.Tensor:
        """The previous stage's depth ``[B, 1, h', w']`` on stage ``stage``'s ``hw`` grid (``image_hw``:
        the padded image's size). CasMVSNet's way: bilinear (``align_corners=False``) up to the image,
        then down to the stage's grid as its trilinear resampling of the hypotheses does (the two
        commute with the window's offsets, so the window is built on the stage's grid)."""
        full = F.interpolate(depth, size=image_hw, mode="bilinear", align_corners=False)
        return full if tuple(hw) == tuple(image_hw) else F.interpolate(full, size=hw, mode="bilinear", align_corners=False)

    def hypotheses(self, stage: int, depth, depth_min, depth_max, image_hw, hw):
        """Hypotheses ``[B, D, h, w]`` and their spacing ``[B]`` for ``stage`` on its ``hw`` grid.

        ``depth``: None at stage 1, else the previous stage's ``[B, 1, h', w']``.
        """
        if stage == min(STAGES):
            return uniform_hypotheses(depth_min, depth_max, self.ndepths[stage], *hw)
        if depth is None:
            raise ValueError(f"stage {stage} needs the previous stage's depth")
        base = (depth_max - depth_min) / self.config["base_divisions"]
        return local_hypotheses(self.previous_depth(depth.detach(), stage, image_hw, hw), self.ndepths[stage],
                                self.ratios[stage] * base)

    def cost_volume(self, stage: int, ref_feat, src_feats, ref_proj, src_projs, hypotheses) -> torch.Tensor:
        """``[B, C, D, h, w]``: the variance of the reference and the warped sources (CasMVSNet's)."""
        return variance_cost(ref_feat, src_feats, src_projs, ref_proj, hypotheses)

    def regress(self, logits: torch.Tensor, hypotheses: torch.Tensor, interval: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Regularised cost ``[B, D, h, w]`` → ``(depth [B, 1, h, w], confidence [B, 1, h, w])``."""
        raise NotImplementedError

    def forward(self, images, intrinsics, extrinsics, depth_min, depth_max):
        check_inputs(images, intrinsics, extrinsics, depth_min, depth_max)
        b, n, _, h, w = images.shape
        depth_min = depth_min.float()
        depth_max = depth_max.float()
        padded = pad_to_multiple(images, self.pad_multiple)
        image_hw = tuple(padded.shape[-2:])
        per_view = [self.feature(padded[:, i]) for i in range(n)]  # one view a call, as the originals
        feats = {s: zero_source_padding(torch.stack([f[s] for f in per_view], 1), h, w, *image_hw) for s in STAGES}

        depth = None
        out = {"stage_depths": {}, "hypotheses": {}, "intervals": {}, "logits": {}, "stage_confidence": {}}
        for s in STAGES:
            f = feats[s]
            hw = tuple(f.shape[-2:])
            proj = projection_matrices(intrinsics.float(), extrinsics.float(), stage_scale(s))
            src_projs = half_pixel_shifted(proj[:, 1:], *hw)
            hyps, interval = self.hypotheses(s, depth, depth_min, depth_max, image_hw, hw)
            cost = self.cost_volume(s, f[:, 0], f[:, 1:], proj[:, 0], src_projs, hyps)  # [B, C, D, hs, ws]
            if f"stage{s}" in self.cost_transformers:
                cost = self.cost_transformers[f"stage{s}"](cost)  # RDACT
            logits = self.cost_regularization[s - 1](cost).squeeze(1)  # [B, D, hs, ws]
            if f"stage{s}_iter1" in self.regression_transformers:
                logits = self.regression_transformers[f"stage{s}_iter1"](logits)  # RRT
            logits = logits.float()
            depth, confidence = self.regress(logits, hyps, interval)
            out["stage_depths"][s] = [depth]
            out["hypotheses"][s] = hyps
            out["intervals"][s] = interval
            out["logits"][s] = logits
            out["stage_confidence"][s] = confidence
            depth = depth.detach()
        last = max(STAGES)
        out["depth"] = out["stage_depths"][last][0][..., :h, :w]
        out["confidence"] = out["stage_confidence"][last][..., :h, :w]
        return out
