"""UniMVSNet (Peng et al., "Rethinking Depth Estimation for Multi-View Stereo: A Unified
Representation", CVPR 2022) on the cascade of :mod:`costformer.models.cascade`.

Same backbone as :class:`~costformer.models.CasMVSNet` (stages 1 = 1/4 resolution → 3 = full;
48/32/8 hypotheses at interval ratios 4/2/1; variance cost; 3D U-Net), with the *unification*
representation instead of the softmax expectation. Per stage, with hypotheses ``d_i`` of spacing
``Δ_s`` (the stage's "interval") and the regularised cost ``C`` (after RRT when plugged in):

  * unity ``p_i = sigmoid(C_i)`` — one independent probability per hypothesis;
  * target (unity generation): ``q_k = 1 − (gt − d_k) / Δ_s`` at the one bin ``k`` with
    ``d_k ≤ gt < d_k + Δ_s``, 0 at every other bin (all zero when gt lies outside the window);
  * regression (unity regression): ``k* = argmax_i p_i``, ``d̂ = d_{k*} + (1 − p_{k*}) · Δ_s`` —
    the inverse of the target, so a perfect unity returns gt exactly;
  * confidence: ``max_i softmax_D(C)_i`` (UniMVSNet's; a softmax over the same logits, in [0, 1]);
  * Unified Focal Loss, per voxel with ``q⁺`` the pixel's positive target (1 if it has none) and
    ``S(x) = 1 / (1 + 5^(−x))``::

        UFL = BCE(p, q) · (1 + 4·(S(|q − p| / q⁺) − 1/2))^γ        where q > 0   (weights in [1, 3])
        UFL = BCE(p, q) · α · (2·(S(p / q⁺) − 1/2))^γ              where q = 0   (weights in [0, 1])

    averaged over the valid pixels × D, with γ = 2/1/0 and α = 0.75/0.5/0.25 at stages 1/2/3
    (UniMVSNet's ``fl_gamas`` / ``fl_alphas``), stages weighted 0.5/1/2 (their ``dlossw``).

Decisions where UniMVSNet's code is silent, inconsistent, or differs from this implementation:
  * The bin of gt is found as the last hypothesis ``≤ gt``, then kept only if ``gt < d_k + Δ_s``:
    at most one positive per pixel even when rounding makes ``d_k + Δ_s`` and ``d_{k+1}`` differ in
    the last bit (UniMVSNet compares every bin and may mark two or none).
  * BCE is computed from the logits (``q·softplus(−C) + (1 − q)·softplus(C)``, the same value as
    ``binary_cross_entropy(sigmoid(C), q)`` without its log clamp at −100) and in float32 under bf16
    autocast. The focal weights are not detached (UniMVSNet's are not either).
  * Views are aggregated as UniMVSNet's released DTU configuration does (``agg_mode="adaptive"``,
    the default ``aggregation``): per source view the squared difference of the reference and the
    warped source ``e_i`` ``[B, C, D, h, w]``, a learned weight ``w_i = weight_net(e_i)`` (two 1x1x1
    conv-BN-ReLU, C → 1 → 1), and the cost ``Σ_i (1 + w_i) · e_i / (N − 1)``; ``aggregation="variance"``
    takes the cascade's variance cost instead (UniMVSNet's ``agg_mode="variance"``, fused on a GPU).
    In training the adaptive cost warps each source on its own (the reference warp, the weight net's
    modules: their BatchNorms take the batch's statistics); in eval mode, where the weight net is an
    affine map, it is :func:`~costformer.ops.view_adaptive_cost.view_adaptive_cost`, fused on a GPU.
  * Hypothesis spacing ``Δ_s``: stage 1 ``(dmax − dmin) / (48 − 1)``, stage k > 1
    ``n · ratio · Δ / (n − 1)`` — UniMVSNet's ``interval`` values. A later stage's window is built
    around the previous depth resampled bilinearly (``align_corners=False``) to this stage's grid,
    as UniMVSNet resamples the window itself.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F

import torch.nn as nn

from ..ops import homography_warp
from ..ops.view_adaptive_cost import view_adaptive_cost, weight_net_params
from .cascade import BASE_DIVISIONS, FEATURE_CHANNELS, STAGES, CascadeMVSNet, per_stage
from .layers import ConvBnReLU3D
from .casmvsnet import check_ground_truth, stage_ground_truth

SIGMOID_BASE = 5.0  # UniMVSNet's S_b with b = 5


def unification_target(hypotheses: torch.Tensor, interval: torch.Tensor, depth_gt: torch.Tensor):
    """Unity generation.

    Args: ``hypotheses`` ``[B, D, h, w]`` (increasing along D, spacing ``interval``), ``interval``
    ``[B]``, ``depth_gt`` ``[B, 1, h, w]``.
    Returns ``(target [B, D, h, w], q_plus [B, 1, h, w])``: ``q_plus`` is the positive target of the
    pixel, 1 where it has none.
    """
    b, d = hypotheses.shape[:2]
    hyps = hypotheses.float()
    gt = depth_gt.float()
    step = interval.float().view(b, 1, 1, 1)
    k = (hyps <= gt).sum(1, keepdim=True) - 1  # last bin at or below gt, -1 if none
    kc = k.clamp(0, d - 1)
    offset = (gt - torch.gather(hyps, 1, kc)) / step
    inside = (k >= 0) & (offset < 1)
    q = torch.where(inside, 1.0 - offset, torch.zeros_like(offset))
    target = torch.zeros_like(hyps).scatter(1, kc, q)
    q_plus = torch.where(inside & (q > 0), q, torch.ones_like(q))
    return target, q_plus


def unity_regression(logits: torch.Tensor, hypotheses: torch.Tensor, interval: torch.Tensor) -> torch.Tensor:
    """``d̂ = d_{k*} + (1 − p_{k*}) · Δ`` with ``p = sigmoid(logits)``, ``k* = argmax p``: ``[B, D, h, w]`` → ``[B, 1, h, w]``."""
    b = logits.shape[0]
    p = torch.sigmoid(logits)
    value, index = p.max(1, keepdim=True)
    return torch.gather(hypotheses, 1, index) + (1.0 - value) * interval.view(b, 1, 1, 1).to(p.dtype)


def _sigmoid_base(x: torch.Tensor, base: float = SIGMOID_BASE) -> torch.Tensor:
    """``1 / (1 + base^(−x))``."""
    return torch.sigmoid(x * math.log(base))


def unified_focal_loss(logits, target, q_plus, mask, gamma: float, alpha: float) -> torch.Tensor:
    """Mean UFL (module docstring) over the valid voxels.

    ``logits``, ``target`` ``[B, D, h, w]``; ``q_plus`` and ``mask`` (bool) ``[B, 1, h, w]``.
    Zero (with a graph) when the mask is empty. The mask weighs the voxels rather than selecting them:
    a selection, or a test of whether the mask is empty, reads the GPU from the host, which a CUDA
    graph capture of the training step refuses.
    """
    logits = logits.float()
    voxels = mask.to(logits.dtype).expand_as(logits)
    p = torch.sigmoid(logits)
    bce = target * F.softplus(-logits) + (1.0 - target) * F.softplus(logits)
    positive_w = (1.0 + 4.0 * (_sigmoid_base((target - p).abs() / q_plus) - 0.5)).pow(gamma)
    negative_w = alpha * (2.0 * (_sigmoid_base(p / q_plus) - 0.5)).pow(gamma)
    weight = torch.where(target > 0, positive_w, negative_w)
    return (bce * weight * voxels).sum() / voxels.sum().clamp_min(1.0)


class AggregationWeightNet(nn.Module):
    """UniMVSNet's per-voxel view weight: ``[B, C, D, h, w]`` → ``[B, 1, D, h, w]`` (``w_net``: 1x1x1
    conv-BN-ReLU C → 1, then 1 → 1; UniMVSNet's ``AggWeightNetVolume`` and its names)."""

    def __init__(self, channels: int):
        super().__init__()
        self.w_net = nn.Sequential(ConvBnReLU3D(channels, 1, 1, 1, 0), ConvBnReLU3D(1, 1, 1, 1, 0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.w_net(x)


class AdaptiveAggregation(nn.Module):
    """UniMVSNet's adaptive cost (module doc), one weight net per stage (``weight_net.{stage - 1}``)."""

    def __init__(self):
        super().__init__()
        self.weight_net = nn.ModuleList(AggregationWeightNet(FEATURE_CHANNELS[s]) for s in STAGES)

    def forward(self, stage: int, ref_feat, src_feats, ref_proj, src_projs, hypotheses) -> torch.Tensor:
        first, second = self.weight_net[stage - 1].w_net
        if not (first.bn.training or second.bn.training):  # eval (or folded): the weight net is affine, one op
            params = weight_net_params(first.conv, first.bn, second.conv, second.bn)
            return view_adaptive_cost(ref_feat, src_feats, src_projs, ref_proj, hypotheses, params)
        ref = ref_feat.unsqueeze(2)  # [B, C, 1, h, w]
        total = 0.0
        for i in range(src_feats.shape[1]):
            error = (ref - homography_warp(src_feats[:, i], src_projs[:, i], ref_proj, hypotheses)).pow(2)
            total = total + (self.weight_net[stage - 1](error) + 1) * error
        return total / src_feats.shape[1]


class UniMVSNet(CascadeMVSNet):
    """UniMVSNet with CostFormer's plug-in hooks (empty here).

    Args: those of :class:`~costformer.models.cascade.CascadeMVSNet`, plus ``aggregation``
    (``"adaptive"``, UniMVSNet's released configuration, or ``"variance"``), ``focal_gamma``
    (2, 1, 0) and ``focal_alpha`` (0.75, 0.5, 0.25), per stage coarse to fine.
    Outputs: :class:`~costformer.models.cascade.CascadeMVSNet`'s; ``logits`` hold the cost before
    the unity sigmoid.
    """

    def __init__(
        self,
        ndepths: Sequence[int] = (48, 32, 8),
        depth_interval_ratios: Sequence[float] = (4, 2, 1),
        regularization_channels: Sequence[int] = (8, 8, 8),
        base_divisions: int = BASE_DIVISIONS,
        stage_weights: Sequence[float] = (0.5, 1.0, 2.0),
        aggregation: str = "adaptive",
        focal_gamma: Sequence[float] = (2.0, 1.0, 0.0),
        focal_alpha: Sequence[float] = (0.75, 0.5, 0.25),
    ):
        super().__init__(ndepths, depth_interval_ratios, regularization_channels, base_divisions, stage_weights)
        if aggregation not in ("adaptive", "variance"):
            raise ValueError(f"aggregation must be 'adaptive' or 'variance', got {aggregation!r}")
        self.config["aggregation"] = aggregation
        if aggregation == "adaptive":
            self.cost_aggregation = AdaptiveAggregation()
        self.config["focal_gamma"] = tuple(float(g) for g in focal_gamma)
        self.config["focal_alpha"] = tuple(float(a) for a in focal_alpha)
        self.focal_gamma = per_stage(self.config["focal_gamma"], "focal_gamma")
        self.focal_alpha = per_stage(self.config["focal_alpha"], "focal_alpha")

    def previous_depth(self, depth, stage, image_hw, hw):
        """UniMVSNet's way: the previous depth bilinear (``align_corners=False``) to this stage's grid."""
        return F.interpolate(depth, size=hw, mode="bilinear", align_corners=False)

    def cost_volume(self, stage, ref_feat, src_feats, ref_proj, src_projs, hypotheses):
        if self.config["aggregation"] == "variance":
            return super().cost_volume(stage, ref_feat, src_feats, ref_proj, src_projs, hypotheses)
        return self.cost_aggregation(stage, ref_feat, src_feats, ref_proj, src_projs, hypotheses)

    def regress(self, logits, hypotheses, interval):
        depth = unity_regression(logits, hypotheses, interval)
        with torch.no_grad():
            confidence = torch.softmax(logits, dim=1).amax(1, keepdim=True)
        return depth, confidence

    def loss(self, outputs: dict, depth_gt: torch.Tensor, mask: torch.Tensor):
        """``Σ_s λ_s · UFL_s``; returns ``(loss, {f"stage{s}": unweighted UFL})``."""
        depth_gt, mask = check_ground_truth(outputs, depth_gt, mask)
        terms = {}
        for s in STAGES:
            logits = outputs["logits"][s]
            gt, m = stage_ground_truth(depth_gt, mask, s, logits.shape[-2], logits.shape[-1])
            target, q_plus = unification_target(outputs["hypotheses"][s], outputs["intervals"][s], gt)
            terms[f"stage{s}"] = unified_focal_loss(logits, target, q_plus, m, self.focal_gamma[s], self.focal_alpha[s])
        loss = sum(self.stage_weights[s] * terms[f"stage{s}"] for s in STAGES)
        return loss, terms
