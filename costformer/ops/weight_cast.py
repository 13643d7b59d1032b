"""A weight in the dtype a fused op's products take, the cast kept between calls (the transformer
blocks and the feature pyramid's steps under autocast): a bf16 forward of CostFormer-PatchmatchNet
cast ~290 small weight tensors, one launch each, at every call without it."""
from __future__ import annotations

import weakref

import torch

# (id(weight), dtype, memory format) -> (weakref to the weight, (version, data_ptr, device), the cast copy)
_CAST_CACHE: dict = {}


def clear_weight_cache() -> None:
    """Drop every cached cast weight (:func:`weight_as`): needed only after writing a weight in
    place through ``.data`` (``p.data.copy_(...)``), the one change the cache cannot see."""
    _CAST_CACHE.clear()


def weight_as(t: torch.Tensor, dt: torch.dtype,
              memory_format: torch.memory_format = torch.contiguous_format) -> torch.Tensor:
    """``t`` in ``dt``, contiguous in ``memory_format``. Where no gradient flows to ``t``, the cast copy is kept and
    reused while ``t`` lives and is unchanged: same version counter (an optimiser step or
    ``load_state_dict`` bumps it), same storage and device (``Module.to``, ``.data = ...`` and
    ``vector_to_parameters`` swap them), so inference does not re-cast its weights at every call.
    An in-place write through ``.data`` changes none of these: call :func:`clear_weight_cache` then.
    With autograd, under ``torch.compile`` or for fake / inference tensors: a plain ``.to``."""
    if t.dtype == dt and t.is_contiguous(memory_format=memory_format):
        return t
    if (t.requires_grad and torch.is_grad_enabled()) or torch.compiler.is_compiling() or \
            isinstance(t, torch._subclasses.FakeTensor) or t.is_inference():
        return t.to(dt).contiguous(memory_format=memory_format)
    key = (id(t), dt, memory_format)
    state = (t._version, t.data_ptr(), t.device)
    hit = _CAST_CACHE.get(key)
    if hit is not None and hit[0]() is t and hit[1] == state:
        return hit[2]
    out = t.detach().to(dt).contiguous(memory_format=memory_format)
    _CAST_CACHE[key] = (weakref.ref(t, lambda _, key=key: _CAST_CACHE.pop(key, None)), state, out)
    return out
