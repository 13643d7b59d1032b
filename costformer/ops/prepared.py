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

A :class:`Site` keeps, for one caller that always makes the same sequence of such calls (a
transformer layer's two or three sub-layers), the sequence's kept calls under a guard of the caller's
inputs, checked in C++ (``torch._C._dynamo.guards.TensorGuards``: sizes, strides, dtype, device,
dispatch keys, ``requires_grad``; ~0.06 µs a tensor where :func:`signature` takes ~1 µs). What the
later calls' signatures would read follows from the caller's inputs and scalars, so the sequence
runs its kept calls without them.

Not kept: under ``torch.compile`` or ``torch.jit`` tracing (their shapes may be symbolic) and inside
a functorch transform (its wrapped tensors look plain): the key is None and the wrapper decides
afresh. At most :data:`MAX_ENTRIES` signatures are kept (then all are dropped and kept anew);
:func:`clear` drops them, the sites' sequences too.
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence

import torch

from ..backend import get_backend
from ..environment import getenv

MAX_ENTRIES = 2048

_KEPT: dict = {}
_GENERATION = [0]  # bumped by clear(): a site's sequences hold calls of _KEPT's generation
_functorch_level = torch._C._functorch.peek_interpreter_stack
try:
    from torch._C._dynamo.guards import TensorGuards as _TensorGuards
except ImportError:  # a torch without dynamo's guards: sites keep nothing, each call goes by its signature
    _TensorGuards = None


def clear() -> None:
    """Drop every kept decision, and every site's kept sequences."""
    _KEPT.clear()
    _GENERATION[0] += 1


def _keepable() -> bool:
    return not (torch.compiler.is_compiling() or torch.jit.is_tracing() or _functorch_level() is not None)


def _state(dev: str) -> tuple:
    """The non-tensor part of a decision's inputs: grad mode, the autocast state of device type ``dev``,
    the backend and the two environment switches the checks read."""
    return (torch.is_grad_enabled(), torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else None,
            get_backend(), getenv("COSTFORMER_FUSED_BLOCKS"), dev == "cuda" or getenv("TRITON_INTERPRET"))


def signature(name: str, tensors: Sequence[Optional[torch.Tensor]], scalars: tuple) -> Optional[tuple]:
    """What a wrapper's decision reads: ``name``, ``scalars`` (hashable), per tensor its type,
    shape, strides, dtype, device and ``requires_grad`` (None stays None), and :func:`_state`: grad
    mode, the autocast state of the first tensor's device type, the backend and the two environment
    switches the checks read. None under ``torch.compile``, jit tracing or a functorch transform (its
    wrapped tensors look plain)."""
    if not _keepable():
        return None
    return (name, scalars, *_state(tensors[0].device.type),
            *[None if t is None else (type(t), t.shape, t.stride(), t.dtype, t.device, t.requires_grad) for t in tensors])


def lookup(name: str, tensors: Sequence[Optional[torch.Tensor]], scalars: tuple,
           prepare: Callable[..., Callable[..., torch.Tensor]]) -> Callable[..., torch.Tensor]:
    """The call ``prepare(*tensors, *scalars)`` made for the inputs' signature: kept from an earlier
    call, or prepared now and kept (where a signature is taken: not under ``torch.compile``, tracing
    or functorch)."""
    key = signature(name, tensors, scalars)
    call = _KEPT.get(key) if key is not None else None
    if call is None:
        call = prepare(*tensors, *scalars)  # raises for inputs the op refuses: nothing kept
        if key is not None:
            if len(_KEPT) >= MAX_ENTRIES:
                _KEPT.clear()
            _KEPT[key] = call
    return call


def run(name: str, tensors: Sequence[Optional[torch.Tensor]], scalars: tuple,
        prepare: Callable[..., Callable[..., torch.Tensor]], site: Optional["Site"] = None) -> torch.Tensor:
    """``prepare(*tensors, *scalars)(*tensors)``, the prepared call kept under the inputs' signature;
    with ``site`` (the caller's own :class:`Site`), kept there too, found by its guard."""
    call = site.find(tensors, (name, scalars)) if site is not None else None
    if call is None:
        call = lookup(name, tensors, scalars, prepare)
        if site is not None:
            site.keep(tensors, (name, scalars), call)  # (nothing where no signature is taken)
    return call(*tensors)


class Site:
    """One caller's kept sequences of prepared calls (module docstring), at most :attr:`MAX_ENTRIES`
    input layouts: :meth:`find` the sequence kept for these inputs, :meth:`keep` one. A module holds
    its site as a plain attribute; a copy or a pickle of it starts empty."""

    MAX_ENTRIES = 8

    def __init__(self):
        self._entries: dict = {}  # (scalars, state, the tensors' types) -> [(guard, sequence)]
        self._count, self._generation = 0, (_KEPT, _GENERATION[0])

    def _stale(self) -> bool:
        return self._generation[0] is not _KEPT or self._generation[1] != _GENERATION[0]

    def _key(self, tensors, scalars):
        return scalars, _state(tensors[0].device.type), tuple(map(type, tensors))

    def find(self, tensors: Sequence[Optional[torch.Tensor]], scalars: tuple):
        """The sequence kept for tensors of these types, sizes, strides, dtypes, devices, dispatch keys and
        ``requires_grad``, these ``scalars`` and this grad mode, autocast state, backend and switches; else
        None (also where nothing may be kept)."""
        if not self._count or not _keepable():
            return None
        if self._stale():
            self.__init__()  # prepared.clear() or another _KEPT since these were kept
            return None
        for guard, sequence in self._entries.get(self._key(tensors, scalars), ()):
            if guard.check(*[t for t in tensors if t is not None]):
                return sequence
        return None

    def keep(self, tensors: Sequence[Optional[torch.Tensor]], scalars: tuple, sequence) -> None:
        """Keep ``sequence`` for inputs like these (nothing where nothing may be kept)."""
        if _TensorGuards is None or not _keepable():
            return
        if self._count >= self.MAX_ENTRIES or self._stale():
            self.__init__()
        guard = _TensorGuards(*[t for t in tensors if t is not None], dynamic_dims_sizes=None,
                              dynamic_dims_strides=None)
        self._entries.setdefault(self._key(tensors, scalars), []).append((guard, sequence))
        self._count += 1

    def __deepcopy__(self, memo):
        return Site()

    def __reduce__(self):
        return Site, ()
