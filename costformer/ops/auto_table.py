"""Measured backend choice for ``auto``: which fused kernel is faster, per card, op, dtype and shape.

A benchmark (``benchmarks/bench_correlation.py --write-auto``) times every fused backend of an op
at the shapes the models use and writes ``costformer/ops/auto_table.json``::

    {"cards": {"NVIDIA H100 80GB HBM3": {"command": "...", "entries": [
        {"op": "view_weighted_correlation", "dtype": "float32",
         "size": {"C": 64, "G": 8, "D": 32, "H": 108, "W": 144, "V": 4},
         "fwd_ms": {"cuda": 0.05, "triton": 0.07}, "fwdbwd_ms": {"cuda": 0.4, "triton": 0.3}}, ...]}}}

At run time :func:`choose` takes the entry of the same card, op and dtype (any dtype if that one
was not measured) whose size is nearest in log space (sum over the size keys of
``|log a - log b|``), and orders the backends by the measured forward time — or forward+backward
time when autograd will run through the op. Backends the entry did not time (or that failed)
follow in the op's static order. No table, or no entry for this card: ``None`` (the static order
of :func:`costformer.backend.set_auto_order` applies).
"""
from __future__ import annotations

import functools
import json
import math
import os
from pathlib import Path
from typing import Callable, Iterable, Optional

import torch

TABLE_PATH = Path(__file__).with_name("auto_table.json")


@functools.lru_cache(maxsize=8)
def _load(path: str, mtime: float) -> dict:
    with open(path) as f:
        doc = json.load(f)
    if not isinstance(doc, dict) or not isinstance(doc.get("cards"), dict):
        raise ValueError(f"{path}: not a costformer auto table (expected {{'cards': {{card: {{'entries': [...]}}}}}})")
    return doc


def load_table(path: Optional[str] = None) -> dict:
    """The table at ``path`` (default: the shipped file, :data:`TABLE_PATH`); empty if absent."""
    path = str(path or TABLE_PATH)
    if not os.path.isfile(path):
        return {"cards": {}}
    return _load(path, os.path.getmtime(path))


def _distance(a: dict, b: dict) -> float:
    keys = set(a) | set(b)
    return sum(abs(math.log(max(a.get(k, 1), 1)) - math.log(max(b.get(k, 1), 1))) for k in keys)


def choose(op: str, card: str, dtype: str, size: dict, grad: bool, static: Iterable[str] = (),
           table: Optional[dict] = None) -> Optional[tuple[str, ...]]:
    """Backends for ``op`` fastest first at the nearest measured shape, or ``None`` if unmeasured."""
    table = load_table() if table is None else table
    entries = [e for e in table["cards"].get(card, {}).get("entries", []) if e.get("op") == op]
    same = [e for e in entries if e.get("dtype") == dtype]
    entries = same or entries
    if not entries:
        return None
    best = min(entries, key=lambda e: _distance(e["size"], size))
    times = best.get("fwdbwd_ms" if grad else "fwd_ms") or best.get("fwd_ms") or {}
    timed = sorted((t, b) for b, t in times.items() if isinstance(t, (int, float)) and math.isfinite(t))
    order = [b for _, b in timed]
    return tuple(order + [b for b in static if b not in order]) or None


_CARDS: dict = {}  # device index -> name
_CHOICES: dict = {}  # (op, device index, dtype, size, grad) -> order


def chooser(op: str, describe: Callable[..., dict], static: Iterable[str]) -> Callable[..., Optional[tuple[str, ...]]]:
    """A :func:`costformer.backend.set_auto_chooser` function for ``op``: ``describe(*args)`` gives
    the size dict of these inputs; the first tensor argument gives the card, dtype and grad mode.

    Eager calls read the table once and remember each choice. While ``torch.compile`` traces,
    it returns ``None`` (the static order): no file or driver call enters the graph, and sizes
    may be symbolic there."""
    static = tuple(static)

    def pick(*args, **kwargs):
        if torch.compiler.is_compiling():
            return None
        tensors = [a for a in args if isinstance(a, torch.Tensor)]
        if not tensors or not tensors[0].is_cuda:
            return None
        grad = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
        index = tensors[0].device.index if tensors[0].device.index is not None else -1
        dtype = str(tensors[0].dtype).replace("torch.", "")
        size = describe(*args)
        key = (op, index, dtype, tuple(sorted(size.items())), grad)
        if key in _CHOICES:
            return _CHOICES[key]
        if index not in _CARDS:
            _CARDS[index] = torch.cuda.get_device_name(None if index < 0 else index)
        _CHOICES[key] = choose(op, _CARDS[index], dtype, size, grad, static)
        return _CHOICES[key]

    return pick


def write_card(path: str, card: str, entries: list, command: str) -> dict:
    """Replace ``card``'s entries in the table at ``path`` (created if absent), atomically."""
    doc = load_table(path) if os.path.isfile(path) else {"cards": {}}
    doc = {"cards": dict(doc["cards"])}
    doc["cards"][card] = {"command": command, "entries": entries}
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1, sort_keys=True)
    os.replace(tmp, path)
    return doc
