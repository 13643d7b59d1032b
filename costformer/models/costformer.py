"""CostFormer's plug-ins: RDACT on the cost volume and RRT before regression (paper §3.2–3.3).

RDACT (Residual Depth-Aware Cost Transformer), one per stage, on the view-aggregated cost
``C_0`` ``[B, G, D, H, W]``:
  depth-aware patch embedding (3D conv, kernel = stride = ``(1, h, w)``, after zero padding
  H and W to multiples of the patch) + LayerNorm → L layers alternating DATL / DASTL (eq. 12–15:
  ``X̂ = DA-MSA1(LN(DA-MSA2(LN(X)))) + X``, ``X = MLP(LN(X̂)) + X̂``, the DASTL with windows
  shifted by half a window on every axis) → LayerNorm → REC → crop → ``C_out = REC(C_L) + C_0``
  (eq. 6).
RRT (Residual Regression Transformer), one per PatchMatch iteration, on the aggregated cost
``[B, D, H, W]`` with depth as channels: 1x1 embedding D→E + LayerNorm → regular then shifted
Swin layers in 2D windows → LayerNorm → RER (1x1 conv E→D) → ``C_out = RER(C_L) + C_0`` (eq. 18).

Decisions where the paper is silent:
  1. Heads: RDACT uses head dim 4 (E/4 heads: 2, 2, 1 at stages 3, 2, 1), RRT head dim 16
     (max(1, E/16) heads). Small heads keep every window's score tile on chip.
  2. MLP hidden ratio 4 (Swin's).
  3. REC is a transposed 3D conv with kernel = stride = the patch — the exact inverse of the
     embedding's tiling, each token expanding back to its own h x w patch; padding is cropped.
  4. D changes between iterations (48 then 32 at stage 3): nothing in RDACT depends on D; a D
     that is odd or smaller than the depth window is padded with masked tokens or shrinks the
     window (both handled by :func:`costformer.ops.window_attention`).
  5. The depth axis follows hypothesis order: the backbone sorts hypotheses by depth.
  6. RRT on H, W that are not multiples of the window: padded, padded keys masked, also under
     the shift.
  7. No dropout or drop-path (the paper gives none).
  8. REC and RER are zero-initialised, so a fresh plug-in is the identity and CostFormer starts
     as its backbone — pretrained backbones keep their accuracy at step 0 (tested). REC / RER
     are always present, even when E = G or E = D (the paper then allows ``C_L + C_0``), so the
     identity start holds in every configuration.
  9. DA-MSA2 uses the depth extent of the 3D window (``(ds, 1, 1)``, bias B2 of ``2·ds - 1``
     entries), shifted by ``ds / 2`` in the DASTL.
 10. DA-MSA2 has its own qkv and output projections. The paper says Q2, K2, V2 are "reshaped from
     Q, K and V", as Q1, K1, V1 are, yet eq. 12 applies DA-MSA1 to DA-MSA2's output: one set of
     projections cannot serve both, so each attention projects its own input.
 11. "Depth number" (§4: 4, 2, 2 for RDACT at stages 3, 2, 1; 2 for RRT) counts layers, as Swin's
     depths do: 4 = DATL, DASTL, DATL, DASTL (eq. 5's ``k`` runs over 2 pairs), not 4 pairs.
"""
from __future__ import annotations

from typing import Mapping, Optional, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..ops.prepared import Site
from ..ops.transformer_block import (
    AttentionParams,
    MlpParams,
    embed_norm,
    norm_head,
    patch_embed_norm,
    patch_norm_head,
    transformer_layer,
)
from ..ops.weight_cast import weight_repeated
from .attention import WindowAttention3D


class Mlp(nn.Module):
    """Two fully connected layers with GELU between them: ``[..., C]`` → ``[..., C]``."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class CostTransformerLayer(nn.Module):
    """One DATL / DASTL (``depth_attention=True``) or RT / RST (``False``) layer on ``[B, D, H, W, C]``.

    With depth attention (eqs. 12–15): ``x̂ = DA-MSA1(LN(DA-MSA2(LN(x)))) + x``; without it a
    plain Swin layer ``x̂ = MSA(LN(x)) + x``; then ``x = MLP(LN(x̂)) + x̂``. ``shifted`` rolls
    every window by half its size (floor).
    """

    def __init__(self, dim: int, num_heads: int, window_size: Sequence[int], shifted: bool, mlp_ratio: float = 4.0, depth_attention: bool = True):
        super().__init__()
        self.window_size = tuple(int(w) for w in window_size)
        self.shift_size = tuple(w // 2 for w in self.window_size) if shifted else (0, 0, 0)
        self.depth_attention = depth_attention
        if depth_attention:
            self.norm_depth = nn.LayerNorm(dim)
            self.depth_attn = WindowAttention3D(dim, (self.window_size[0], 1, 1), num_heads)  # DA-MSA2
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention3D(dim, self.window_size, num_heads)  # DA-MSA1
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.kept_calls = Site()  # the sub-layers' kept calls, under a guard of this layer's inputs

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """One op, :func:`~costformer.ops.transformer_layer`: its sub-layers as ops, each one fused
        kernel where no gradient is needed and the Triton attention runs, else the modules'
        composition exactly; their decisions kept in :attr:`kept_calls` for inputs like these."""
        mods = self._modules  # not nn.Module.__getattr__: its slow path is a share of a layer's host time
        mlp, norm = mods["mlp"]._modules, mods["norm2"]
        depth = _attention_params(mods["norm_depth"], mods["depth_attn"]) if self.depth_attention else None
        fc1, fc2 = mlp["fc1"], mlp["fc2"]
        return transformer_layer(x, depth, _attention_params(mods["norm1"], mods["attn"]), MlpParams(
            _param(norm, "weight"), _param(norm, "bias"), norm.eps, _param(fc1, "weight"), _param(fc1, "bias"),
            _param(fc2, "weight"), _param(fc2, "bias")), self.shift_size, self.kept_calls)


def _param(module: nn.Module, name: str):
    """``getattr(module, name)`` for a parameter, from ``module._parameters`` where it is registered there
    (``nn.Module.__getattr__``'s slow path is a measurable share of a layer's host time without a CUDA
    graph), else through ``getattr`` (a parametrization or weight norm puts the weight elsewhere)."""
    t = module._parameters.get(name)
    return t if t is not None else getattr(module, name)


def _attention_params(norm: nn.LayerNorm, attn: WindowAttention3D) -> AttentionParams:
    qkv, proj = attn._modules["qkv"], attn._modules["proj"]
    return AttentionParams(_param(norm, "weight"), _param(norm, "bias"), norm.eps, _param(qkv, "weight"),
                           _param(qkv, "bias"), _param(proj, "weight"), _param(proj, "bias"),
                           _param(attn, "relative_position_bias_table"), attn.num_heads, attn.window_size, attn.scale)


class RDACT(nn.Module):
    """Residual Depth-Aware Cost Transformer: ``[B, G, D, H, W]`` → ``[B, G, D, H, W]`` (eqs. 5–6).

    Args:
        groups: G, channels of the cost volume.
        embed_dim: E.
        num_layers: L, alternating DATL (even index) and DASTL (odd index).
        num_heads: default ``max(1, E // 4)``.
        patch_size: ``(d, h, w)`` of the patch embedding, paper (1, 4, 4).
        window_size: ``(ds, hs, ws)``, paper (2, 7, 7).
        mlp_ratio: MLP hidden size over E.
    """

    def __init__(
        self,
        groups: int,
        embed_dim: int = 8,
        num_layers: int = 2,
        num_heads: Optional[int] = None,
        patch_size: Sequence[int] = (1, 4, 4),
        window_size: Sequence[int] = (2, 7, 7),
        mlp_ratio: float = 4.0,
    ):
        super().__init__()
        self.patch_size = tuple(int(p) for p in patch_size)
        if self.patch_size[0] != 1:
            raise ValueError("the depth-aware patch embedding keeps every hypothesis: patch depth must be 1")
        num_heads = num_heads or max(1, embed_dim // 4)
        self.embed = nn.Conv3d(groups, embed_dim, kernel_size=self.patch_size, stride=self.patch_size)
        self.embed_norm = nn.LayerNorm(embed_dim)
        self.layers = nn.ModuleList(
            CostTransformerLayer(embed_dim, num_heads, window_size, shifted=bool(i % 2), mlp_ratio=mlp_ratio)
            for i in range(num_layers)
        )
        self.norm = nn.LayerNorm(embed_dim)
        self.rec = nn.ConvTranspose3d(embed_dim, groups, kernel_size=self.patch_size, stride=self.patch_size)
        nn.init.zeros_(self.rec.weight)
        nn.init.zeros_(self.rec.bias)
        self.kept_calls = Site()  # the embedding's and REC's kept calls (ops.prepared.Site)

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        """The embedding and REC are the ``embed`` / ``rec`` convolutions, computed as one matmul
        over each patch's ``G·ph·pw`` values (kernel = stride, so the two are the same map):
        the tokens come out channels-last for the layers, with no conv-layout round trip."""
        b, g, d, h, w = cost.shape
        _, ph, pw = self.patch_size
        pad_h, pad_w = (-h) % ph, (-w) % pw
        mods = self._modules  # not nn.Module.__getattr__ (as in CostTransformerLayer.forward)
        embed, en, norm, rec = mods["embed"], mods["embed_norm"], mods["norm"], mods["rec"]
        e = embed.out_channels
        if not (pad_h or pad_w):  # the patches as index arithmetic on the volume (fused where it can be)
            x = patch_embed_norm(cost, _param(embed, "weight").reshape(e, -1), _param(embed, "bias"),
                                 _param(en, "weight"), _param(en, "bias"), en.eps, (ph, pw),
                                 site=self.kept_calls)  # [B, D, h', w', E]
            for layer in mods["layers"]:
                x = layer(x)
            rec_bias = weight_repeated(_param(rec, "bias"), ph * pw)
            return patch_norm_head(x, _param(norm, "weight"), _param(norm, "bias"), norm.eps,
                                   _param(rec, "weight").reshape(e, -1).t(), rec_bias, cost, (ph, pw),
                                   site=self.kept_calls)
        x = F.pad(cost, (0, pad_w, 0, pad_h))
        hq, wq = x.shape[3] // ph, x.shape[4] // pw
        x = x.reshape(b, g, d, hq, ph, wq, pw).permute(0, 2, 3, 5, 1, 4, 6).reshape(b, d, hq, wq, g * ph * pw)
        k = g * ph * pw
        x = embed_norm(x.reshape(1, -1, k), _param(embed, "weight").reshape(e, k), _param(embed, "bias"),
                       _param(en, "weight"), _param(en, "bias"), en.eps, site=self.kept_calls).view(b, d, hq, wq, e)
        for layer in mods["layers"]:  # [B, D, h', w', E]
            x = layer(x)
        rec_bias = weight_repeated(_param(rec, "bias"), ph * pw)  # per output column (g, a, c): the bias of g
        y = norm_head(x.reshape(1, -1, e), _param(norm, "weight"), _param(norm, "bias"), norm.eps,
                      _param(rec, "weight").reshape(e, k).t(), rec_bias,
                      site=self.kept_calls)  # [1, B·D·h'·w', G·ph·pw]
        y = y.view(b, d, hq, wq, g, ph, pw).permute(0, 4, 1, 2, 5, 3, 6)  # [B, G, D, h', ph, w', pw], a view
        return y.reshape(b, g, d, hq * ph, wq * pw)[..., :h, :w] + cost


class RRT(nn.Module):
    """Residual Regression Transformer: ``[B, D, H, W]`` → ``[B, D, H, W]`` (eqs. 17–18).

    Args:
        depth: D, hypotheses of the iteration it serves (the channels).
        embed_dim: E (paper: 32, 64, 16, 16, 8 over the five iterations).
        num_layers: regular then shifted layers, paper 2.
        num_heads: default ``max(1, E // 16)``.
        window_size: 2D window, paper 8.
    """

    def __init__(self, depth: int, embed_dim: int, num_layers: int = 2, num_heads: Optional[int] = None, window_size: int = 8, mlp_ratio: float = 4.0):
        super().__init__()
        self.depth = depth
        num_heads = num_heads or max(1, embed_dim // 16)
        self.embed = nn.Conv2d(depth, embed_dim, kernel_size=1)
        self.embed_norm = nn.LayerNorm(embed_dim)
        self.layers = nn.ModuleList(
            CostTransformerLayer(embed_dim, num_heads, (1, window_size, window_size), shifted=bool(i % 2), mlp_ratio=mlp_ratio, depth_attention=False)
            for i in range(num_layers)
        )
        self.norm = nn.LayerNorm(embed_dim)
        self.rer = nn.Conv2d(embed_dim, depth, kernel_size=1)
        nn.init.zeros_(self.rer.weight)
        nn.init.zeros_(self.rer.bias)
        self.kept_calls = Site()  # the embedding's and RER's kept calls (ops.prepared.Site)

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        if cost.shape[1] != self.depth:
            raise ValueError(f"this RRT serves D={self.depth} hypotheses, got a cost with D={cost.shape[1]}")
        # the 1x1 convolutions ``embed`` / ``rer`` as matmuls on channels-last tokens (as in RDACT)
        mods = self._modules  # not nn.Module.__getattr__ (as in CostTransformerLayer.forward)
        embed, en, norm, rer = mods["embed"], mods["embed_norm"], mods["norm"], mods["rer"]
        e, d = embed.out_channels, self.depth
        b, _, h, w = cost.shape
        tokens = cost.flatten(2).transpose(1, 2)  # [B, H·W, D], a view
        x = embed_norm(tokens, _param(embed, "weight").reshape(e, d), _param(embed, "bias"), _param(en, "weight"),
                       _param(en, "bias"), en.eps, site=self.kept_calls)
        x = x.view(b, 1, h, w, e)  # [B, 1, H, W, E]
        for layer in mods["layers"]:
            x = layer(x)
        # eq. 18 with the residual inside the op; the fused op writes in the cost's layout
        y = norm_head(x.reshape(b, h * w, e), _param(norm, "weight"), _param(norm, "bias"), norm.eps,
                      _param(rer, "weight").reshape(d, e), _param(rer, "bias"), residual=tokens,
                      site=self.kept_calls)  # [B, H·W, D]
        return y.transpose(1, 2).reshape(b, d, h, w)


def _stage_map(values, stages: Sequence[int], name: str) -> dict[int, object]:
    """Per-stage settings as ``{stage: value}`` from a mapping (int or str keys) or one value."""
    if isinstance(values, Mapping):
        out = {int(k): v for k, v in values.items()}
        missing = [s for s in stages if s not in out]
        if missing:
            raise ValueError(f"{name} has no value for stage(s) {missing}")
        return out
    return {s: values for s in stages}


class CostFormer(nn.Module):
    """A backbone with RDACT and RRT plugged in; forward is the backbone's (same inputs and outputs).

    The backbone must expose ``plugin_slots()`` → ``{"cost": {stage: channels}, "regression":
    {(stage, iteration): D}}``, ``plugin_defaults()`` → its default ``rdact_layers``,
    ``rdact_embed`` and ``rrt_embed``, ``loss(outputs, depth_gt, mask)``, and the ``nn.ModuleDict``
    hooks ``cost_transformers`` (keys ``stage{s}``) and ``regression_transformers`` (keys
    ``stage{s}_iter{i}``) that its forward calls.

    Args (None: the backbone's defaults — the paper's §4.2 settings for PatchmatchNet):
        backbone: e.g. :class:`~costformer.models.PatchmatchNet`.
        rdact_layers / rdact_embed / rdact_heads: per stage ``{stage: value}`` or one value.
        rdact_patch, rdact_window: ``(d, h, w)``.
        rrt_embed: one E per regression slot in ``plugin_slots`` order; ``"depth"`` for E = D.
        rrt_layers, rrt_heads, rrt_window, mlp_ratio: as in :class:`RRT`.
        use_rdact, use_rrt: ablations.
    """

    def __init__(
        self,
        backbone: nn.Module,
        rdact_layers=None,
        rdact_embed=None,
        rdact_heads=None,
        rdact_patch: Sequence[int] = (1, 4, 4),
        rdact_window: Sequence[int] = (2, 7, 7),
        rrt_embed=None,
        rrt_layers: int = 2,
        rrt_heads: Optional[int] = None,
        rrt_window: int = 8,
        mlp_ratio: float = 4.0,
        use_rdact: bool = True,
        use_rrt: bool = True,
    ):
        super().__init__()
        self.backbone = backbone
        slots = backbone.plugin_slots()
        stages = sorted(slots["cost"], reverse=True)
        defaults = backbone.plugin_defaults()
        layers = _stage_map(rdact_layers if rdact_layers is not None else defaults["rdact_layers"], stages, "rdact_layers")
        embed = _stage_map(rdact_embed if rdact_embed is not None else defaults["rdact_embed"], stages, "rdact_embed")
        rrt_embed = defaults["rrt_embed"] if rrt_embed is None else rrt_embed
        heads = _stage_map(rdact_heads, stages, "rdact_heads")
        if use_rdact:
            for s in stages:
                backbone.cost_transformers[f"stage{s}"] = RDACT(
                    slots["cost"][s], embed[s], layers[s], heads[s], rdact_patch, rdact_window, mlp_ratio
                )
        if use_rrt:
            regression = list(slots["regression"].items())
            dims = [d for _, d in regression] if rrt_embed == "depth" else list(rrt_embed)
            if len(dims) != len(regression):
                raise ValueError(
                    f"rrt_embed has {len(dims)} entries but the backbone has {len(regression)} iterations "
                    f"{[f'stage{s}_iter{i}' for (s, i), _ in regression]}"
                )
            for ((s, i), d), e in zip(regression, dims):
                backbone.regression_transformers[f"stage{s}_iter{i}"] = RRT(d, e, rrt_layers, rrt_heads, rrt_window, mlp_ratio)

    def plugin_parameters(self):
        """Parameters of RDACT and RRT only (the transformer's share)."""
        yield from self.backbone.cost_transformers.parameters()
        yield from self.backbone.regression_transformers.parameters()

    def loss(self, outputs: dict, depth_gt, mask):
        """The backbone's training loss (paper eq. 20 for PatchmatchNet)."""
        return self.backbone.loss(outputs, depth_gt, mask)

    def forward(self, images, intrinsics, extrinsics, depth_min, depth_max):
        return self.backbone(images, intrinsics, extrinsics, depth_min, depth_max)
