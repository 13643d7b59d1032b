"""The network's hot ops, one file each: a pure-PyTorch reference, the dispatch point, and
(later) the torch.library registrations of the fused backends.

* :func:`homography_warp` — differentiable warping, paper eq. (1)
* :func:`group_correlation` — warping + group-wise correlation, eq. (2)
* :func:`view_weighted_correlation` — eq. (2) aggregated over source views with pixel-wise weights
* :func:`variance_cost` — CasMVSNet's variance cost volume over the reference and warped sources
* :func:`view_adaptive_cost` — UniMVSNet's adaptive cost volume (squared errors weighted per view), fused
  at inference without the per-view volumes
* :func:`window_attention` — (shifted) 3D window attention with relative-position bias, eqs. (9), (11)
* :func:`attention_block`, :func:`mlp_block` — a transformer layer's sub-layers around it (LayerNorm,
  projections, residual; eqs. 12–17), one fused kernel each at inference
* :func:`transformer_layer` — a whole layer (DATL / DASTL, eqs. 12–15, or the RRT's, eq. 17) of
  those sub-layers
* :func:`pointwise_net` — PatchmatchNet's 1x1x1 similarity / view-weight / feature-weight net
  (PatchmatchNet §3.3; weights from :func:`pointwise_net_params`), fused without hidden activations
* :func:`adaptive_aggregation` — PatchmatchNet's adaptive spatial aggregation (eq. 3) over K sampled
  neighbours, fused without the [B, D, K, H, W] weights and samples
* :func:`neighbour_correlation` — group correlation of PatchmatchNet's evaluation neighbours with the
  centre pixel (the feature-weight net's input, PatchmatchNet §3.3), fused without the sampled
  [B, C, K, H, W] neighbours
* :func:`pyramid_merge` — one top-down step of PatchmatchNet's feature pyramid (bilinear up2, the lateral
  and output 1x1 convolutions), fused at inference without the merged map
* :func:`layer_norm` — LayerNorm over a token's few channels (the transformer layers', eqs. 5, 12–18),
  many rows a program
* :func:`batch_norm_relu` — a conv block's training-mode BatchNorm and ReLU, spread over the whole
  tensor whatever its channel count
* :func:`conv_bias_relu` — a folded 2D conv block (convolution, bias, ReLU) at inference, one cuDNN call
* :func:`pointwise_conv` — a 1x1x1 convolution of few channels on its NCDHW volume (the pointwise
  nets' layers in training), one pass each way
"""
from .adaptive_aggregation import adaptive_aggregation, adaptive_aggregation_reference
from .batch_norm import batch_norm_relu, batch_norm_relu_reference
from .conv_relu import conv_bias_relu, conv_bias_relu_reference
from .layer_norm import layer_norm, layer_norm_reference
from .correlation import (
    group_correlation,
    group_correlation_reference,
    variance_cost,
    variance_cost_reference,
    view_weighted_correlation,
    view_weighted_correlation_reference,
)
from .neighbour_correlation import neighbour_correlation, neighbour_correlation_reference
from .pointwise_conv import pointwise_conv, pointwise_conv_reference
from .pointwise_net import pointwise_net, pointwise_net_params, pointwise_net_reference
from .pyramid_merge import pyramid_merge, pyramid_merge_reference
from .view_adaptive_cost import view_adaptive_cost, view_adaptive_cost_reference, weight_net_params
from .transformer_block import (
    AttentionParams,
    MlpParams,
    attention_block,
    attention_block_reference,
    mlp_block,
    mlp_block_reference,
    transformer_layer,
    transformer_layer_reference,
)
from .warp import homography_warp, homography_warp_reference, source_pixel_coords
from .window_attention import (
    bias_table_size,
    clear_reference_caches,
    effective_window,
    relative_position_index,
    window_attention,
    window_attention_reference,
    window_masks,
    window_partition,
    window_reverse,
)

__all__ = [
    "conv_bias_relu",
    "conv_bias_relu_reference",
    "homography_warp",
    "homography_warp_reference",
    "source_pixel_coords",
    "group_correlation",
    "group_correlation_reference",
    "view_weighted_correlation",
    "view_weighted_correlation_reference",
    "variance_cost",
    "variance_cost_reference",
    "view_adaptive_cost",
    "view_adaptive_cost_reference",
    "weight_net_params",
    "window_attention",
    "window_attention_reference",
    "bias_table_size",
    "clear_reference_caches",
    "effective_window",
    "relative_position_index",
    "window_masks",
    "window_partition",
    "window_reverse",
    "attention_block",
    "attention_block_reference",
    "mlp_block",
    "mlp_block_reference",
    "transformer_layer",
    "transformer_layer_reference",
    "AttentionParams",
    "MlpParams",
    "pointwise_net",
    "pointwise_net_reference",
    "pointwise_net_params",
    "adaptive_aggregation",
    "adaptive_aggregation_reference",
    "neighbour_correlation",
    "neighbour_correlation_reference",
    "pyramid_merge",
    "pyramid_merge_reference",
    "batch_norm_relu",
    "batch_norm_relu_reference",
    "pointwise_conv",
    "pointwise_conv_reference",
    "layer_norm",
    "layer_norm_reference",
]
