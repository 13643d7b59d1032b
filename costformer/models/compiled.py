"""``torch.compile`` of CostFormer's transformer layers: the glue around the fused attention.

A :class:`~costformer.models.costformer.CostTransformerLayer` (eqs. 12–15 for RDACT, the Swin
layer of RRT) is, besides its window attention, a chain of small memory-bound ops on tokens of
E = 4–64 channels: LayerNorms, the qkv and output projections, the MLP with its GELU, and the
residual adds. :func:`compile_transformer_layers` compiles every such layer with Inductor,
which fuses those passes into a few generated kernels. The window attention stays one opaque
``costformer::window_attention`` call (a ``torch.library`` custom op with a fake implementation
and autograd), so a layer compiles as one graph (``fullgraph=True``) with the ``triton`` /
``auto`` backend on a GPU.

Decisions:
  * Only the layers are compiled, not the whole model: their shapes are few (one per stage and
    iteration, ``dynamic=False``), they compile in seconds, and the backbone keeps its cuDNN
    convolutions and PatchMatch control flow as written.
  * ``fullgraph`` defaults to ``False`` (a graph break inside a layer costs little); every backend's
    window attention compiles with ``fullgraph=True`` too (the reference decides its masking from
    the geometry, with no data-dependent branch; tests/test_window_attention.py).
  * Whether this pays is measured, not assumed: ``bench_e2e.py --compile`` times the
    ``fused+fold+compiled`` variant beside the others.
  * torch.compile's on-disk caches do not key a custom op's backward formula (pytorch/pytorch#144344):
    after an upgrade of this package that changed one, a kept ``TORCHINDUCTOR_CACHE_DIR`` replays the
    old backward (an op called with the old arguments fails). Clear it after upgrading.
"""
from __future__ import annotations

import copy

import torch.nn as nn

from .costformer import CostTransformerLayer


def transformer_layers(model: nn.Module) -> list[str]:
    """Names of the :class:`CostTransformerLayer` modules of ``model`` (RDACT and RRT layers)."""
    return [name for name, m in model.named_modules() if isinstance(m, CostTransformerLayer)]


def compile_transformer_layers(model: nn.Module, inplace: bool = False, fullgraph: bool = False,
                               **compile_kwargs) -> nn.Module:
    """``model`` (or a deep copy) with every :class:`CostTransformerLayer` compiled in place by
    :meth:`torch.nn.Module.compile` (``dynamic=False`` unless given). Compilation happens at
    each layer's first call per input shape. A model without plug-in layers is returned as is."""
    if not inplace:
        model = copy.deepcopy(model)
    compile_kwargs.setdefault("dynamic", False)
    for m in model.modules():
        if isinstance(m, CostTransformerLayer):
            m.compile(fullgraph=fullgraph, **compile_kwargs)
    return model
