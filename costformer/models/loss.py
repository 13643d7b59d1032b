"""The training loss of CostFormer on PatchmatchNet (paper §4.1, eq. 20).

    Loss = Σ_stages Σ_iterations L_i^k + L_ref

each term a smooth-L1 between a predicted depth map and the ground truth over valid pixels
(PatchmatchNet's choice, ``beta = 1`` in depth units). The ground truth of a PatchmatchNet stage is
the full-resolution map resized to the stage map with nearest neighbour (PatchmatchNet runs on the
image resized to multiples of 8: on sides that are multiples already, this is every ``2**s``-th
pixel). The cascades pad instead: :func:`_ground_truth_at` zero-pads (mask 0) the map to the padded
grid they ran on, then subsamples it, so every stage map lines up with its pixels.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def _ground_truth_at(depth_gt: torch.Tensor, mask: torch.Tensor, h: int, w: int, factor: int):
    """GT depth and mask ``[B, 1, H, W]`` at a stage map of ``h x w`` that is ``1/factor`` of the padded grid."""
    hp, wp = h * factor, w * factor
    ph, pw = hp - depth_gt.shape[-2], wp - depth_gt.shape[-1]
    if ph < 0 or pw < 0:
        raise ValueError(f"stage map {h}x{w} (x{factor}) is smaller than the ground truth {tuple(depth_gt.shape[-2:])}")
    gt = F.pad(depth_gt, (0, pw, 0, ph))[..., ::factor, ::factor]
    m = F.pad(mask.to(torch.bool), (0, pw, 0, ph))[..., ::factor, ::factor]
    return gt, m


def _ground_truth_resized(depth_gt: torch.Tensor, mask: torch.Tensor, h: int, w: int):
    """GT depth and mask ``[B, 1, H, W]`` resized to a stage map of ``h x w`` (nearest neighbour)."""
    gt = F.interpolate(depth_gt, size=(h, w), mode="nearest")
    m = F.interpolate(mask.to(depth_gt.dtype), size=(h, w), mode="nearest") > 0.5
    return gt, m


def smooth_l1_masked(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    """Mean smooth-L1 over ``mask`` (sum over the mask / its count), zero with a graph when the mask is
    empty. No host read of device data (no boolean indexing): one step can be captured in a CUDA
    graph, and nothing waits for the GPU. Pixels outside the mask give 0 even where ``pred`` is not
    finite there."""
    gt = torch.where(mask, gt.to(pred.dtype), torch.zeros((), dtype=pred.dtype, device=pred.device))
    pred = torch.where(mask, pred, gt)  # outside the mask: no difference, no gradient (and no NaN through it)
    total = F.smooth_l1_loss(pred, gt, reduction="sum", beta=beta)
    return total / mask.sum().clamp_min(1).to(total.dtype)


def patchmatchnet_loss(outputs: dict, depth_gt: torch.Tensor, mask: torch.Tensor, beta: float = 1.0) -> tuple[torch.Tensor, dict]:
    """Eq. 20 over a model's outputs.

    Args:
        outputs: the model's dict (``depth`` ``[B,1,H,W]`` and ``stage_depths``).
        depth_gt: ``[B, 1, H, W]`` ground-truth depth of the reference view.
        mask: ``[B, 1, H, W]`` valid pixels (bool or 0/1).
        beta: smooth-L1 transition point, in depth units.
    Returns ``(loss, terms)`` with ``terms`` naming each summand (``stage3_iter1`` …, ``refined``).
    """
    if depth_gt.shape != outputs["depth"].shape:
        raise ValueError(f"depth_gt {tuple(depth_gt.shape)} != predicted depth {tuple(outputs['depth'].shape)}")
    mask = mask.to(torch.bool) & torch.isfinite(depth_gt)
    depth_gt = torch.where(mask, depth_gt, torch.zeros_like(depth_gt))
    terms = {}
    for stage, depths in outputs["stage_depths"].items():
        for i, pred in enumerate(depths, 1):
            gt, m = _ground_truth_resized(depth_gt, mask, pred.shape[-2], pred.shape[-1])
            terms[f"stage{stage}_iter{i}"] = smooth_l1_masked(pred, gt, m, beta)
    terms["refined"] = smooth_l1_masked(outputs["depth"], depth_gt, mask, beta)
    return sum(terms.values()), terms
