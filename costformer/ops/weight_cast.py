"""A weight in the dtype a fused op's products take, the cast kept between calls (the transformer
blocks and the feature pyramid's steps under autocast): a bf16 forward of CostFormer-PatchmatchNet
cast ~290 small weight tensors, one launch each, at every call without it. The same keeping for a
weight's entries repeated (:func:`weight_repeated`: RDACT's reconstruction bias per output column)."""
from __future__ import annotations

import weakref

import torch

# (id(weight), what was made of it) -> (weakref to the weight, (version, data_ptr, device), what was made)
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
    return _kept(t, (dt, memory_format), lambda w: w.to(dt).contiguous(memory_format=memory_format))


def weight_repeated(t: torch.Tensor, repeats: int) -> torch.Tensor:
    """``t.repeat_interleave(repeats)`` (``[N]`` → ``[N·repeats]``), kept between calls as :func:`weight_as`
    keeps a cast."""
    return _kept(t, ("repeat", int(repeats)), lambda w: w.repeat_interleave(repeats))


def _kept(t: torch.Tensor, what, make):
    """``make(t)``, kept while ``t`` lives and is unchanged (see :func:`weight_as`); made afresh, not kept,
    where a gradient flows to ``t``, under ``torch.compile`` and for fake or inference tensors."""
    if (t.requires_grad and torch.is_grad_enabled()) or torch.compiler.is_compiling() or \
            isinstance(t, torch._subclasses.FakeTensor) or t.is_inference():
        return make(t)
    key = (id(t), what)
    state = (t._version, t.data_ptr(), t.device)
    hit = _CAST_CACHE.get(key)
    if hit is not None and hit[0]() is t and hit[1] == state:
        return hit[2]
    out = make(t.detach())
    _CAST_CACHE[key] = (weakref.ref(t, lambda _, key=key: _CAST_CACHE.pop(key, None)), state, out)
    return out
