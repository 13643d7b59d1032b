"""The fused blocks' decisions kept per input signature, so that a repeated call only launches.

Each of :mod:`~costformer.ops.transformer_block`'s wrappers (``attention_block``, ``mlp_block``, the
embeddings and heads) decides at every call whether its fused kernel serves the inputs, and with
which dtypes: some fifty checks of shapes, dtypes, devices, strides, the gradient, the autocast
state, the backend and the switches, ~70 µs a call on a 2-core CPU, where a CostFormer-PatchmatchNet
forward makes ~80 such calls and is bound by its host without a CUDA graph. Everything those checks
read goes into :func:`signature`; the wrapper's ``prepare`` turns the decision into a call of the
tensors alone (the fused launch or the reference), kept under that key, and the next call with the
same signature runs it straight away. Tensors' values never enter a decision, so nothing else can
make a kept call wrong. What the call itself does each time: the weights' casts (their own cache,
``weight_cast.weight_as``, sees a changed weight), the copies a stride asks for, and the op's call:
where the call is plain and unobserved, through the op's runner, its launch worked out at the first
such call and kept with the decision (``transformer_block.call_kept``), else through the op.

Not kept: under ``torch.compile`` or ``torch.jit`` tracing (their shapes may be symbolic) and inside
a functorch transform (its wrapped tensors look plain): the key is None and the wrapper decides
afresh. At most :data:`MAX_ENTRIES` signatures are kept (then all are dropped and kept anew);
:func:`clear` drops them.
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence

import torch

from ..backend import get_backend
from ..environment import getenv

MAX_ENTRIES = 2048

_KEPT: dict = {}
_functorch_level = torch._C._functorch.peek_interpreter_stack


def clear() -> None:
    """Drop every kept decision."""
    _KEPT.clear()


def signature(name: str, tensors: Sequence[Optional[torch.Tensor]], scalars: tuple) -> Optional[tuple]:
    """What a wrapper's decision reads: ``name``, ``scalars`` (hashable), per tensor its type,
    shape, strides, dtype, device and ``requires_grad`` (None stays None), grad mode, the autocast
    state of the first tensor's device type, the backend and the two environment switches the
    checks read. None under ``torch.compile``, jit tracing or a functorch transform (its wrapped
    tensors look plain)."""
    if torch.compiler.is_compiling() or torch.jit.is_tracing() or _functorch_level() is not None:
        return None
    dev = tensors[0].device.type
    return (name, scalars, torch.is_grad_enabled(), torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev)
            else None, get_backend(), getenv("COSTFORMER_FUSED_BLOCKS"), dev == "cuda" or getenv("TRITON_INTERPRET"),
            *[None if t is None else (type(t), t.shape, t.stride(), t.dtype, t.device, t.requires_grad) for t in tensors])


def run(name: str, tensors: Sequence[Optional[torch.Tensor]], scalars: tuple,
        prepare: Callable[..., Callable[..., torch.Tensor]]) -> torch.Tensor:
    """``prepare(*tensors, *scalars)(*tensors)``, the prepared call kept under the inputs' signature."""
    key = signature(name, tensors, scalars)
    call = _KEPT.get(key) if key is not None else None
    if call is None:
        call = prepare(*tensors, *scalars)  # raises for inputs the op refuses: nothing kept
        if key is not None:
            if len(_KEPT) >= MAX_ENTRIES:
                _KEPT.clear()
            _KEPT[key] = call
    return call(*tensors)
