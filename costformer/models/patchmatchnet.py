"""PatchmatchNet (Wang et al., CVPR 2021), the main CostFormer backbone, compatible with the official
network: the same modules under the same names (its published state dict loads as it is, 242
tensors, 222,632 values) and the same computation, so that the official weights give the official
output (tested against the published TorchScript module, ``tests/test_official_patchmatchnet.py``).

Pipeline (CostFormer §3.1, PatchmatchNet's evaluation defaults): a feature pyramid at 1/8, 1/4 and
1/2 resolution (64/32/16 channels, stages 3/2/1), then per stage a few learned PatchMatch
iterations — initialisation (48 random samples stratified in inverse depth at the start of stage 3,
local inverse-depth perturbation later), adaptive propagation (the middle hypothesis sampled at
learned-offset neighbours, appended, and all sorted by depth), adaptive evaluation (group-wise
correlation, eq. 2, aggregated over views with pixel-wise view weights; a 1x1x1 similarity net;
adaptive spatial aggregation over learned-offset neighbours, eq. 3) and regression — and finally a
refinement to full resolution and the photometric confidence.

CostFormer's plug-ins go into two hooks, both empty here:
``cost_transformers[f"stage{s}"]`` maps the view-aggregated cost ``[B, G, D, H, W]`` to a cost of
the same shape before the similarity net (RDACT), and
``regression_transformers[f"stage{s}_iter{i}"]`` maps the aggregated cost ``[B, D, H, W]`` before
the softmax (RRT). :meth:`PatchmatchNet.plugin_slots` lists their shapes.

The official behaviour, kept where it is odd (each point is what the published weights were trained
with, and changing it changes their output):
  * Images whose sides are not multiples of 8 are resized (bilinear, ``align_corners=False``) to
    ``round(side / 8) * 8`` with the intrinsics scaled, and the refined depth is resized back
    (bilinear), the confidence with nearest neighbour.
  * The 48 initial hypotheses are drawn with ``torch.rand`` in eval mode too (one ``[B, 48, h, w]``
    draw on the inputs' device, the forward's first random numbers): seed with
    ``torch.manual_seed`` for repeatable output.
  * Stage 3 propagates in its first iteration too (48 + 16 = 64 hypotheses), the last iteration of
    stage 1 never does; hypotheses are sorted by depth only where propagation appended some
    (stage 1's perturbed samples run from far to near, and its photometric confidence and inverse
    regression follow that order).
  * The propagation / evaluation grids are normalised for ``align_corners=True`` and sampled with
    ``align_corners=False`` (a half-pixel shift the offsets were learned with).
  * Every stage has a pixel-wise view-weight net and a propagation conv, as the official network
    does, though only stage 3 computes view weights and stage 1 (no propagation neighbours) never
    propagates; those tensors exist so that the official state dict loads 1:1, and are frozen
    (``requires_grad=False``) so that training (DDP included) sees no unused parameter.
  * Images are expected in [0, 1] (the official loaders divide by 255; no mean/std).
"""
from __future__ import annotations

import functools
from typing import Optional, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..backend import resolve
from ..ops import adaptive_aggregation, batch_norm_relu, group_correlation, neighbour_correlation, pointwise_net_params, pyramid_merge, view_weighted_correlation
from ..ops.correlation import VIEW_WEIGHT_EPS
from ..ops.pointwise_conv import conv3d
from .layers import ChannelsLastOnCuda, ConvBnReLU, ConvBnReLU3D
from .loss import patchmatchnet_loss

STAGES = (3, 2, 1)  # coarse to fine; stage s runs at 1 / 2**s of the image
RANDOM_SAMPLES = 48  # stratified random hypotheses of the very first iteration (the official constant)
SIZE_MULTIPLE = 8  # the network runs on sides that are multiples of this (images are resized to them)


def _per_stage(values: Sequence, name: str) -> dict[int, object]:
    """PatchmatchNet lists per-stage settings in the order (stage 1, stage 2, stage 3)."""
    values = list(values)
    if len(values) != 3:
        raise ValueError(f"{name} needs one value per stage (stage 1, 2, 3), got {values}")
    return {1: values[0], 2: values[1], 3: values[2]}


class FeatureNet(ChannelsLastOnCuda):
    """Feature pyramid: ``[B, 3, H, W]`` → ``{3: [B,64,H/8,W/8], 2: [B,32,H/4,W/4], 1: [B,16,H/2,W/2]}``
    (NHWC on a GPU, :class:`ChannelsLastOnCuda`; :meth:`PatchmatchNet.view_features` stacks them
    contiguous)."""

    def __init__(self):
        super().__init__()
        self.conv0 = ConvBnReLU(3, 8, 3, 1, 1)
        self.conv1 = ConvBnReLU(8, 8, 3, 1, 1)
        self.conv2 = ConvBnReLU(8, 16, 5, 2, 2)
        self.conv3 = ConvBnReLU(16, 16, 3, 1, 1)
        self.conv4 = ConvBnReLU(16, 16, 3, 1, 1)
        self.conv5 = ConvBnReLU(16, 32, 5, 2, 2)
        self.conv6 = ConvBnReLU(32, 32, 3, 1, 1)
        self.conv7 = ConvBnReLU(32, 32, 3, 1, 1)
        self.conv8 = ConvBnReLU(32, 64, 5, 2, 2)
        self.conv9 = ConvBnReLU(64, 64, 3, 1, 1)
        self.conv10 = ConvBnReLU(64, 64, 3, 1, 1)
        self.output1 = nn.Conv2d(64, 64, 1, bias=False)
        self.inner1 = nn.Conv2d(32, 64, 1, bias=True)
        self.inner2 = nn.Conv2d(16, 64, 1, bias=True)
        self.output2 = nn.Conv2d(64, 32, 1, bias=False)
        self.output3 = nn.Conv2d(64, 16, 1, bias=False)

    def forward(self, x: torch.Tensor) -> dict[int, torch.Tensor]:
        half = self.conv4(self.conv3(self.conv2(self.conv1(self.conv0(x)))))
        quarter = self.conv7(self.conv6(self.conv5(half)))
        eighth = self.conv10(self.conv9(self.conv8(quarter)))
        out = {3: self.output1(eighth)}
        # the top-down steps (up2 + lateral 1x1, then the output 1x1): one fused kernel each at inference
        out[2], top = pyramid_merge(eighth, quarter, self.inner1.weight, self.inner1.bias, self.output2.weight,
                                    keep_merged=True)
        out[1], _ = pyramid_merge(top, half, self.inner2.weight, self.inner2.bias, self.output3.weight)
        return out


class PointwiseNet3D(nn.Module):
    """1x1x1 3D convs G→16→8→1: ``[B, G, D, H, W]`` → ``[B, D, H, W]`` (two bias-free conv-BN-ReLU
    blocks, a plain last conv). ``last`` names the last conv as the official net of that role does:
    ``"similarity"`` (similarity and feature-weight nets) or ``"conv2"`` (pixel-wise view-weight net).
    Inference (eval mode, no autograd) on a GPU runs :func:`costformer.ops.pointwise_net`, one kernel
    that stores no hidden activation (the 16- and 8-channel volumes were the largest tensors alive at
    the forward's memory peak). Training on a GPU, each conv is :func:`costformer.ops.pointwise_conv`
    (cuDNN ran them on NDHWC copies, the last as a slow ``gemv``); elsewhere the modules run as the
    official network's."""

    def __init__(self, groups: int, last: str = "similarity"):
        super().__init__()
        self.conv0 = ConvBnReLU3D(groups, 16, 1, 1, 0)
        self.conv1 = ConvBnReLU3D(16, 8, 1, 1, 0)
        self.last = last
        self.add_module(last, nn.Conv3d(8, 1, kernel_size=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training and not torch.is_grad_enabled():  # inference: the fused net where one runs
            params = pointwise_net_params(self)
            backend, fn = resolve("pointwise_net", x, *params)
            if backend != "reference":  # (the reference path is the modules below, bit for bit the official)
                return fn(x, *params)
        return conv3d(getattr(self, self.last), self.conv1(self.conv0(x))).squeeze(1)


class Evaluation(nn.Module):
    """The adaptive evaluation's two nets (PatchmatchNet §3.3): ``pixel_wise_net`` (view weights)
    and ``similarity_net`` (the matching cost's 1x1x1 net); the computation is in
    :meth:`PatchMatchStage.forward`."""

    def __init__(self, groups: int):
        super().__init__()
        self.pixel_wise_net = PointwiseNet3D(groups, last="conv2")
        self.similarity_net = PointwiseNet3D(groups, last="similarity")


class Refinement(ChannelsLastOnCuda):
    """Depth residual at full resolution from the image and the half-resolution depth.

    ``image`` ``[B, 3, H, W]``, ``depth`` ``[B, 1, H/2, W/2]`` → ``[B, 1, H, W]`` (contiguous;
    NHWC inside on a GPU, :class:`ChannelsLastOnCuda`); depth is normalised to [0, 1] by the depth
    range before the net and mapped back after it.
    """

    def __init__(self):
        super().__init__()
        self.conv0 = ConvBnReLU(3, 8)
        self.conv1 = ConvBnReLU(1, 8)
        self.conv2 = ConvBnReLU(8, 8)
        self.deconv = nn.ConvTranspose2d(8, 8, kernel_size=3, padding=1, output_padding=1, stride=2, bias=False)
        self.bn = nn.BatchNorm2d(8)
        self.conv3 = ConvBnReLU(16, 8)
        self.res = nn.Conv2d(8, 1, 3, padding=1, bias=False)

    def forward(self, image, depth, depth_min, depth_max):
        lo = depth_min.view(-1, 1, 1, 1)
        span = (depth_max - depth_min).view(-1, 1, 1, 1)
        normed = (depth - lo) / span
        up = batch_norm_relu(self.deconv(self.conv2(self.conv1(normed))), self.bn)
        res = self.res(self.conv3(torch.cat((up, self.conv0(image)), 1)))
        return ((F.interpolate(normed, scale_factor=2.0, mode="nearest") + res) * span + lo).contiguous()


def neighbour_offsets(kind: str, count: int, spacing: int) -> list[tuple[int, int]]:
    """Base ``(dy, dx)`` offsets of the propagation (4/8/16) or evaluation (9/17) neighbourhoods,
    in the official order (the learned offsets' channels follow it)."""
    ring = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
    if kind == "propagation":
        table = {4: [(-1, 0), (0, -1), (0, 1), (1, 0)], 8: ring, 16: ring + [(2 * y, 2 * x) for y, x in ring]}
    elif kind == "evaluation":
        grid9 = ring[:4] + [(0, 0)] + ring[4:]
        table = {9: grid9, 17: grid9 + [(2 * y, 2 * x) for y, x in ring]}
    else:
        raise ValueError(kind)
    if count not in table:
        raise ValueError(f"{kind} supports {sorted(table)} neighbours, got {count}")
    return [(y * spacing, x * spacing) for y, x in table[count]]


@functools.lru_cache(maxsize=64)
def _base_offsets(base: tuple, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``base`` as a ``[K, 2]`` tensor on ``device``, made once: a host-to-device copy every forward
    would be a sync (and is not allowed inside a CUDA graph)."""
    return torch.tensor(base, device=device, dtype=dtype)


def neighbour_grid(base: list[tuple[int, int]], learned: torch.Tensor) -> torch.Tensor:
    """Sampling grid of adaptive propagation / evaluation.

    ``learned`` ``[B, 2K, H, W]`` holds per-pixel (x, y) offsets added to the ``K`` base offsets.
    Returns ``[B, K·H, W, 2]`` normalised as ``x / ((W - 1) / 2) - 1`` (the official grid; it is
    sampled with ``align_corners=False``, :func:`sample_neighbours`), in float32 at least whatever
    ``learned``'s dtype (under bf16 autocast the offsets come from a bf16 conv, and bf16 holds no
    integer above 256 nor sub-pixel steps at 1/2 scale: the geometry stays fp32).
    """
    b, _, h, w = learned.shape
    k = len(base)
    learned = learned.to(torch.promote_types(learned.dtype, torch.float32))
    ys, xs = torch.meshgrid(
        torch.arange(h, device=learned.device, dtype=learned.dtype),
        torch.arange(w, device=learned.device, dtype=learned.dtype),
        indexing="ij",
    )
    base_t = _base_offsets(tuple(map(tuple, base)), learned.device, learned.dtype)  # [K, 2] as (dy, dx)
    off = learned.view(b, k, 2, h, w)
    x = xs + (off[:, :, 0] + base_t[:, 1].view(1, k, 1, 1))  # the official order of the additions
    y = ys + (off[:, :, 1] + base_t[:, 0].view(1, k, 1, 1))
    gx = x / max((w - 1) / 2, 1e-6) - 1
    gy = y / max((h - 1) / 2, 1e-6) - 1
    return torch.stack((gx, gy), -1).view(b, k * h, w, 2)


def sample_neighbours(x: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``x`` ``[B, C, H, W]`` at a :func:`neighbour_grid` → ``[B, C, K, H, W]`` (bilinear, border,
    ``align_corners=False`` as the official network samples), in the wider of the two dtypes (a
    16-bit ``x`` in float32, as autocast runs grid_sample)."""
    b, c, h, w = x.shape
    dt = torch.promote_types(x.dtype, grid.dtype)
    out = F.grid_sample(x.to(dt), grid.to(dt), mode="bilinear", padding_mode="border", align_corners=False)
    return out.view(b, c, -1, h, w)


def normalised_inverse_depth(depth, depth_min, depth_max):
    """Map depth to [0, 1] in inverse depth: 0 at ``depth_max``, 1 at ``depth_min``."""
    inv_lo = 1.0 / depth_max.view(-1, 1, 1, 1)
    inv_hi = 1.0 / depth_min.view(-1, 1, 1, 1)
    return (1.0 / depth - inv_lo) / (inv_hi - inv_lo)


class PatchMatchStage(nn.Module):
    """The learned PatchMatch of one stage (PatchmatchNet §3.2–3.4), the official ``PatchMatch``.

    Forward: reference features ``[B, C, h, w]``, source features ``[B, V, C, h, w]``,
    projections ``[B, 4, 4]`` / ``[B, V, 4, 4]`` at this resolution, depth range ``[B]``, the
    previous depth ``[B, 1, h, w]`` (None at the start) and view weights ``[B, V, h, w]`` (None
    until stage 3's first iteration computes them). Returns the depth of every iteration
    (``[B, 1, h, w]`` each), the last probability volume ``[B, D, h, w]`` and the view weights.
    """

    def __init__(
        self,
        stage: int,
        channels: int,
        groups: int,
        iterations: int,
        num_samples: int,
        propagate_neighbors: int,
        evaluate_neighbors: int,
        patchmatch_range: int,
        interval_scale: float,
    ):
        super().__init__()
        if channels % groups:
            raise ValueError(f"stage {stage}: groups={groups} must divide channels={channels}")
        if patchmatch_range < 2:
            raise ValueError(f"stage {stage}: patchmatch_range must be >= 2 (evaluation spacing is range - 1)")
        if iterations < 1 or num_samples < 1:
            raise ValueError(f"stage {stage}: patchmatch_iteration and patchmatch_num_sample must be >= 1")
        self.stage = stage
        self.groups = groups
        self.iterations = iterations
        self.num_samples = num_samples
        self.propagate_neighbors = propagate_neighbors
        self.evaluate_neighbors = evaluate_neighbors
        self.interval_scale = interval_scale
        self.propagation_base = (
            neighbour_offsets("propagation", propagate_neighbors, patchmatch_range) if propagate_neighbors > 0 else []
        )
        self.evaluation_base = neighbour_offsets("evaluation", evaluate_neighbors, patchmatch_range - 1)
        conv = functools.partial(nn.Conv2d, channels, kernel_size=3, padding=patchmatch_range, dilation=patchmatch_range)
        self.propa_conv = conv(max(2 * propagate_neighbors, 1))
        self.eval_conv = conv(2 * evaluate_neighbors)
        for c in (self.propa_conv, self.eval_conv):  # offsets start at 0: the base neighbourhood
            nn.init.zeros_(c.weight)
            nn.init.zeros_(c.bias)
        self.feature_weight_net = PointwiseNet3D(groups)  # feature weights of the evaluation neighbours
        self.evaluation = Evaluation(groups)
        if not self.uses_propagation():
            self.propa_conv.requires_grad_(False)
        if not self.first_is_random():  # view weights come from stage 3
            self.evaluation.pixel_wise_net.requires_grad_(False)

    # ----- structure -----
    def first_is_random(self) -> bool:
        return self.stage == max(STAGES)

    def propagates(self, iteration: int) -> bool:
        """Whether iteration ``iteration`` (1-based) appends propagated hypotheses."""
        if self.propagate_neighbors <= 0:
            return False
        return not (self.stage == min(STAGES) and iteration == self.iterations)  # stage 1's last only refines

    def uses_propagation(self) -> bool:
        return any(self.propagates(i) for i in range(1, self.iterations + 1))

    def hypotheses(self, iteration: int) -> int:
        """Depth hypotheses D evaluated at ``iteration`` (1-based)."""
        base = RANDOM_SAMPLES if (self.first_is_random() and iteration == 1) else self.num_samples
        return base + (self.propagate_neighbors if self.propagates(iteration) else 0)

    def inverse_regression(self, iteration: int) -> bool:
        return self.stage == min(STAGES) and iteration == self.iterations

    # ----- hypotheses -----
    def random_samples(self, depth_min, depth_max, h, w, like: torch.Tensor) -> torch.Tensor:
        """48 random samples stratified in inverse depth, ``[B, 48, h, w]``, from far to near: one
        ``torch.rand`` draw in float32 (the official draw: its random numbers are the same for the
        same seed), then computed in the depth range's dtype (float32 at least; never bf16)."""
        b, n = depth_min.shape[0], RANDOM_SAMPLES
        dt = torch.promote_types(depth_min.dtype, torch.float32)
        u = torch.rand(b, n, h, w, device=like.device).to(dt)
        u = (u + torch.arange(n, device=like.device, dtype=dt).view(1, n, 1, 1)) / n
        inv_lo = 1.0 / depth_max.view(b, 1, 1, 1)
        inv_hi = 1.0 / depth_min.view(b, 1, 1, 1)
        return 1.0 / (inv_lo + u * (inv_hi - inv_lo))

    def perturbed_samples(self, depth, depth_min, depth_max) -> torch.Tensor:
        """``num_samples`` hypotheses at ``k · interval_scale`` steps of the inverse depth range around
        ``depth`` ``[B,1,h,w]`` (``k`` from ``-n//2`` up, far to near), clamped to the range; with one
        sample, ``depth`` itself."""
        depth = depth.detach()
        n = self.num_samples
        if n == 1:
            return depth
        b = depth.shape[0]
        steps = torch.arange(-n // 2, n // 2, device=depth.device, dtype=depth.dtype).view(1, n, 1, 1)
        inv_lo = 1.0 / depth_max.view(b, 1, 1, 1)
        inv_hi = 1.0 / depth_min.view(b, 1, 1, 1)
        inv = 1.0 / depth + (inv_hi - inv_lo) * self.interval_scale * steps
        return 1.0 / torch.minimum(torch.maximum(inv, inv_lo), inv_hi)

    # ----- adaptive evaluation (each step a function or op of its own: no [B, D, K, h, w] or
    # [B, C, K, h, w] temporary outlives it, and the fused ops make none)
    def feature_weights(self, ref_feat, eval_grid):
        """Feature weights of the evaluation neighbours ``[B, K, h, w]``: group correlation of
        each neighbour's reference feature with the centre's, through the weight net."""
        similarity = neighbour_correlation(ref_feat.detach(), eval_grid, self.groups)  # [B, G, K, h, w]
        return torch.sigmoid(self.feature_weight_net(similarity))

    def view_weighted_cost(self, ref_feat, src_feats, src_projs, ref_proj, samples):
        """The cost ``[B, G, D, h, w]`` of eq. 2 with the pixel-wise view weights it computes
        (``[B, N-1, h, w]``, detached) — the first evaluation of a stage without given weights.
        One source view's correlation at a time is alive: the weighted sum and the weights' sum
        run as the official ``sum`` / ``reduce`` do, in the same order (the same bits)."""
        numerator, weight_sum, weights = None, VIEW_WEIGHT_EPS, []  # ε first
        in_place = not torch.is_grad_enabled()  # autograd keeps sim for the view-weight net
        for i in range(src_feats.shape[1]):
            sim = group_correlation(ref_feat, src_feats[:, i], src_projs[:, i], ref_proj, samples, self.groups)
            vw = torch.sigmoid(self.evaluation.pixel_wise_net(sim)).amax(1, keepdim=True)  # [B, 1, h, w]
            weight_sum = torch.add(weight_sum, vw.unsqueeze(1))
            same_dtype = torch.promote_types(sim.dtype, vw.dtype) == sim.dtype  # in place changes no dtype
            weighted = sim.mul_(vw.unsqueeze(1)) if in_place and same_dtype else sim * vw.unsqueeze(1)
            if numerator is None:  # 0 + x is x: the official sum's first term
                numerator = weighted
            elif in_place and numerator.dtype == torch.promote_types(numerator.dtype, weighted.dtype):
                # one [B, G, D, h, w] volume less alive (stage 3: 64 hypotheses)
                numerator.add_(weighted)
            else:
                numerator = numerator + weighted
            weights.append(vw)
            del sim, weighted
        in_place = in_place and numerator.dtype == torch.promote_types(numerator.dtype, weight_sum.dtype)
        return (numerator.div_(weight_sum) if in_place else numerator / weight_sum), torch.cat(weights, 1).detach()

    # ----- forward -----
    def forward(
        self,
        ref_feat,
        src_feats,
        ref_proj,
        src_projs,
        depth_min,
        depth_max,
        depth=None,
        view_weights=None,
        cost_transformer: Optional[nn.Module] = None,
        regression_transformers: Optional[Sequence[Optional[nn.Module]]] = None,
    ):
        h, w = ref_feat.shape[-2:]
        if depth is None and not self.first_is_random():
            raise ValueError(f"stage {self.stage} needs the previous stage's depth")
        eval_grid = neighbour_grid(self.evaluation_base, self.eval_conv(ref_feat))
        propa_grid = neighbour_grid(self.propagation_base, self.propa_conv(ref_feat)) if self.uses_propagation() else None
        feature_weight = self.feature_weights(ref_feat, eval_grid)
        evaluation = self.evaluation

        depths, score = [], None
        for it in range(1, self.iterations + 1):
            if depth is None:
                samples = self.random_samples(depth_min, depth_max, h, w, ref_feat)
            else:
                samples = self.perturbed_samples(depth, depth_min, depth_max)
            if self.propagates(it):
                middle = samples[:, samples.shape[1] // 2 : samples.shape[1] // 2 + 1]
                propagated = sample_neighbours(middle, propa_grid).squeeze(1)  # [B, K, h, w]
                samples = torch.sort(torch.cat((samples, propagated), 1), dim=1)[0]
            # The hypotheses carry gradient only into the regression below (which trains propa_conv,
            # as in PatchmatchNet); warping and weights see them detached, so every correlation
            # backend computes the same gradients.
            fixed = samples.detach()

            # matching cost aggregated over source views, eq. 2 with pixel-wise view weights
            if view_weights is None:
                cost, view_weights = self.view_weighted_cost(ref_feat, src_feats, src_projs, ref_proj, fixed)
            else:
                cost = view_weighted_correlation(ref_feat, src_feats, src_projs, ref_proj, fixed, self.groups, view_weights)
            if cost_transformer is not None:
                cost = cost_transformer(cost)  # RDACT, [B, G, D, h, w]
            sim = evaluation.similarity_net(cost)  # [B, D, h, w]
            del cost
            # adaptive spatial aggregation (eq. 3): depth x feature weights of the K neighbours
            inv = normalised_inverse_depth(fixed, depth_min, depth_max)
            aggregated = adaptive_aggregation(sim, inv, eval_grid, feature_weight, self.interval_scale)  # [B, D, h, w]
            del sim, inv
            rrt = regression_transformers[it - 1] if regression_transformers is not None else None
            if rrt is not None:
                aggregated = rrt(aggregated)  # RRT, [B, D, h, w]
            score = torch.log_softmax(aggregated, dim=1).exp()  # the official softmax, to the last bit

            if self.inverse_regression(it):
                n = samples.shape[1]
                index = (score * torch.arange(n, device=score.device, dtype=score.dtype).view(1, n, 1, 1)).sum(1, keepdim=True)
                inv_first, inv_last = 1.0 / samples[:, :1], 1.0 / samples[:, -1:]
                depth = 1.0 / (inv_first + index / (n - 1) * (inv_last - inv_first))
            else:
                depth = (score * samples).sum(1, keepdim=True)
            depths.append(depth)
            depth = depth.detach()
        return depths, score, view_weights


def projection_matrices(intrinsics: torch.Tensor, extrinsics: torch.Tensor, scale: float) -> torch.Tensor:
    """``[B, N, 4, 4]`` matrices with ``K·[R|t]`` on top, K scaled by ``scale`` (pixel grid of that resolution)."""
    with torch.autocast(device_type=intrinsics.device.type, enabled=False):  # geometry stays fp32
        k = intrinsics.float().clone()
        k[..., :2, :] = k[..., :2, :] * scale
        proj = extrinsics.float().clone()
        proj[..., :3, :4] = k @ extrinsics[..., :3, :4].float()
    return proj


def photometric_confidence(score: torch.Tensor) -> torch.Tensor:
    """Sum of the 4 probabilities around the expected index: ``[B, D, h, w]`` → ``[B, 1, h, w]``."""
    n = score.shape[1]
    window4 = 4 * F.avg_pool3d(F.pad(score.unsqueeze(1), (0, 0, 0, 0, 1, 2)), (4, 1, 1), stride=1).squeeze(1)
    index = (score * torch.arange(n, device=score.device, dtype=score.dtype).view(1, n, 1, 1)).sum(1, keepdim=True)
    index = index.long().clamp(0, n - 1)
    return torch.gather(window4, 1, index)


def _capturing(t: torch.Tensor) -> bool:
    return t.is_cuda and torch.cuda.is_current_stream_capturing()


def check_inputs(images, intrinsics, extrinsics, depth_min, depth_max) -> None:
    """Shape and value checks shared by every model's forward."""
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(f"images must be [B, N, 3, H, W], got {tuple(images.shape)}")
    b, n = images.shape[:2]
    if n < 2:
        raise ValueError(f"need a reference and at least one source view, got N={n}")
    if intrinsics.shape != (b, n, 3, 3):
        raise ValueError(f"intrinsics must be [B, N, 3, 3] = [{b}, {n}, 3, 3], got {tuple(intrinsics.shape)}")
    if extrinsics.shape != (b, n, 4, 4):
        raise ValueError(f"extrinsics must be [B, N, 4, 4] = [{b}, {n}, 4, 4], got {tuple(extrinsics.shape)}")
    if depth_min.shape != (b,) or depth_max.shape != (b,):
        raise ValueError(f"depth_min / depth_max must be [B] = [{b}], got {tuple(depth_min.shape)}, {tuple(depth_max.shape)}")
    if _capturing(depth_min):  # a value check reads the GPU (a host sync): not allowed inside a CUDA graph
        return
    if not torch.all(depth_min > 0) or not torch.all(depth_max > depth_min):
        raise ValueError("depth ranges must satisfy 0 < depth_min < depth_max")


def network_size(h: int, w: int, multiple: int = SIZE_MULTIPLE) -> tuple[int, int]:
    """The official ``round(side / multiple) · multiple`` of each side (round half to even, as
    TorchScript's and Python's ``round``); ``ValueError`` below 2 multiples (stage 3 needs 2x2)."""
    nh, nw = round(h / multiple) * multiple, round(w / multiple) * multiple
    if min(nh, nw) < 2 * multiple:
        raise ValueError(f"images of {w}x{h} are too small: PatchmatchNet needs sides of at least {2 * multiple - multiple // 2} pixels")
    return nh, nw


def resize_to_network(images: torch.Tensor, intrinsics: torch.Tensor, multiple: int = SIZE_MULTIPLE):
    """``[B, N, 3, H, W]`` images and their ``[B, N, 3, 3]`` intrinsics at :func:`network_size`
    (bilinear, ``align_corners=False``; K's first row times ``W'/W``, second times ``H'/H``); the
    same tensors when the sides are multiples already."""
    b, n, _, h, w = images.shape
    nh, nw = network_size(h, w, multiple)
    if (nh, nw) == (h, w):
        return images, intrinsics
    flat = F.interpolate(images.flatten(0, 1), size=(nh, nw), mode="bilinear", align_corners=False)
    k = intrinsics.clone()
    k[..., 0, :] = k[..., 0, :] * (nw / w)
    k[..., 1, :] = k[..., 1, :] * (nh / h)
    return flat.view(b, n, 3, nh, nw), k


class PatchmatchNet(nn.Module):
    """PatchmatchNet, official-compatible, with CostFormer's plug-in hooks (empty here; see module
    docstring).

    Per-stage lists are in PatchmatchNet's order (stage 1, stage 2, stage 3); defaults are the
    official evaluation settings (those of the published weights).

    Forward: ``images`` ``[B, N, 3, H, W]`` in [0, 1] (view 0 the reference), ``intrinsics``
    ``[B, N, 3, 3]`` at image resolution, ``extrinsics`` ``[B, N, 4, 4]`` world→camera,
    ``depth_min`` / ``depth_max`` ``[B]``. Returns a dict:
      ``depth`` ``[B, 1, H, W]`` (refined), ``confidence`` ``[B, 1, H, W]`` (photometric, from
      stage 1), ``stage_depths`` ``{3: [...], 2: [...], 1: [...]}`` with one ``[B, 1, H'/2**s, W'/2**s]``
      map per iteration on the network's grid (``H'``, ``W'`` = :func:`network_size`, the image
      resized), and ``view_weights`` ``[B, N-1, H'/2, W'/2]``.
    """

    def __init__(
        self,
        patchmatch_interval_scale: Sequence[float] = (0.005, 0.0125, 0.025),
        propagation_range: Sequence[int] = (6, 4, 2),
        patchmatch_iteration: Sequence[int] = (1, 2, 2),
        patchmatch_num_sample: Sequence[int] = (8, 8, 16),
        propagate_neighbors: Sequence[int] = (0, 8, 16),
        evaluate_neighbors: Sequence[int] = (9, 9, 9),
        groups: Sequence[int] = (4, 8, 8),
    ):
        super().__init__()
        self.config = dict(
            patchmatch_interval_scale=tuple(patchmatch_interval_scale),
            propagation_range=tuple(propagation_range),
            patchmatch_iteration=tuple(patchmatch_iteration),
            patchmatch_num_sample=tuple(patchmatch_num_sample),
            propagate_neighbors=tuple(propagate_neighbors),
            evaluate_neighbors=tuple(evaluate_neighbors),
            groups=tuple(groups),
        )
        cfg = {k: _per_stage(v, k) for k, v in self.config.items()}
        channels = {3: 64, 2: 32, 1: 16}
        self.feature = FeatureNet()
        for s in STAGES:
            self.add_module(f"patchmatch_{s}", PatchMatchStage(
                stage=s,
                channels=channels[s],
                groups=cfg["groups"][s],
                iterations=cfg["patchmatch_iteration"][s],
                num_samples=cfg["patchmatch_num_sample"][s],
                propagate_neighbors=cfg["propagate_neighbors"][s],
                evaluate_neighbors=cfg["evaluate_neighbors"][s],
                patchmatch_range=cfg["propagation_range"][s],
                interval_scale=cfg["patchmatch_interval_scale"][s],
            ))
        self.upsample_net = Refinement()
        self.cost_transformers = nn.ModuleDict()
        self.regression_transformers = nn.ModuleDict()

    def stage(self, s: int) -> PatchMatchStage:
        """The PatchMatch module of stage ``s`` (3, 2 or 1)."""
        return getattr(self, f"patchmatch_{s}")

    def plugin_slots(self) -> dict:
        """Shapes the CostFormer plug-ins must accept.

        Returns ``{"cost": {stage: groups}, "regression": {(stage, iteration): D}}``.
        """
        cost, regression = {}, {}
        for s in STAGES:
            st = self.stage(s)
            cost[s] = st.groups
            for it in range(1, st.iterations + 1):
                regression[(s, it)] = st.hypotheses(it)
        return {"cost": cost, "regression": regression}

    def plugin_defaults(self) -> dict:
        """CostFormer's settings for this backbone (paper §4.2): RDACT layers 4/2/2 and embedding
        8/8/4 at stages 3/2/1; RRT embedding 32, 64, 16, 16, 8 over the five iterations."""
        return {"rdact_layers": {3: 4, 2: 2, 1: 2}, "rdact_embed": {3: 8, 2: 8, 1: 4}, "rrt_embed": (32, 64, 16, 16, 8)}

    def loss(self, outputs: dict, depth_gt: torch.Tensor, mask: torch.Tensor):
        """Paper eq. 20 over ``outputs``; returns ``(loss, terms)`` (see :func:`patchmatchnet_loss`)."""
        return patchmatchnet_loss(outputs, depth_gt, mask)

    def view_features(self, images: torch.Tensor) -> dict[int, torch.Tensor]:
        """``{s: [B, N, C_s, H_s, W_s]}`` contiguous: the feature pyramid of each view, one view a
        call as the official network runs it (its batch statistics in training too). Without
        autograd each view's maps are copied into the stacks as they come (one view's maps alive
        besides them; the copy also takes them out of NHWC)."""
        n = images.shape[1]
        if torch.is_grad_enabled():
            per_view = [self.feature(images[:, i]) for i in range(n)]
            return {s: torch.stack([f[s].contiguous() for f in per_view], 1) for s in STAGES}
        feats = {}
        for i in range(n):
            view = self.feature(images[:, i])
            for s in STAGES:
                if s not in feats:
                    feats[s] = view[s].new_empty((view[s].shape[0], n, *view[s].shape[1:]))
                feats[s][:, i].copy_(view[s])
            del view
        return feats

    def forward(self, images, intrinsics, extrinsics, depth_min, depth_max):
        check_inputs(images, intrinsics, extrinsics, depth_min, depth_max)
        b, n, _, h, w = images.shape
        depth_min = depth_min.float()
        depth_max = depth_max.float()
        images, intrinsics = resize_to_network(images, intrinsics.float())
        feats = self.view_features(images)

        depth, view_weights, score = None, None, None
        stage_depths: dict[int, list[torch.Tensor]] = {}
        for s in STAGES:
            proj = projection_matrices(intrinsics, extrinsics.float(), 0.5**s)
            rrts = [self.regression_transformers[f"stage{s}_iter{i}"] if f"stage{s}_iter{i}" in self.regression_transformers else None
                    for i in range(1, self.stage(s).iterations + 1)]
            feat = feats.pop(s)  # each stage's features are freed once it is done
            depths, score, view_weights = self.stage(s)(
                feat[:, 0],
                feat[:, 1:],
                proj[:, 0],
                proj[:, 1:],
                depth_min,
                depth_max,
                depth=depth,
                view_weights=view_weights,
                cost_transformer=self.cost_transformers[f"stage{s}"] if f"stage{s}" in self.cost_transformers else None,
                regression_transformers=rrts,
            )
            del feat
            stage_depths[s] = depths
            depth = depths[-1].detach()
            if s > min(STAGES):
                depth = F.interpolate(depth, scale_factor=2.0, mode="nearest")
                view_weights = F.interpolate(view_weights, scale_factor=2.0, mode="nearest")

        refined = self.upsample_net(images[:, 0], depth, depth_min, depth_max)
        if refined.shape[-2:] != (h, w):
            refined = F.interpolate(refined, size=(h, w), mode="bilinear", align_corners=False)
        with torch.no_grad():
            confidence = F.interpolate(photometric_confidence(score), size=(h, w), mode="nearest")
        return {"depth": refined, "confidence": confidence, "stage_depths": stage_depths, "view_weights": view_weights}
