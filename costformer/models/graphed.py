"""Inference replayed from CUDA graphs: one capture per input shape, then copy in, replay, copy out.

CostFormer's plug-ins launch many small kernels, so a fused forward is bound by the host's
launches: on an H100 (1152x864, 5 views, fp32) CostFormer-PatchmatchNet took
36.8 ms a call launched op by op and 19.8 ms replayed from one graph (PatchmatchNet 17.5 and
16.4). :class:`GraphedInference` wraps a model for inference so that every call of a shape seen
before is one replay. Decided here:

  * **Keyed by the inputs' shapes, dtypes and devices** (and the autocast state): a new key is
    run once eagerly (the first call compiles the Triton kernels, lets cuDNN choose its
    algorithms and builds the ops' cached masks and indices, none of which may happen inside a
    capture), then captured after a warm-up on a side stream. At most ``max_graphs`` keys are kept
    (least recently used first out): each holds its inputs, outputs and memory pool.
  * **Values are never baked in**: a capture fails on any host read of device data (``.item()``,
    ``.cpu()``), so a captured forward depends on its inputs only through the tensors copied into
    its static inputs before each replay (the GPU test checks two inputs of one shape).
  * **Outputs are copies** (the graph's own buffers are overwritten by the next replay). A
    capture that fails falls back to eager calls for that key, with one warning; CPU inputs,
    gradients enabled or ``COSTFORMER_CUDA_GRAPHS=0`` always run eagerly.
"""
from __future__ import annotations

import collections
import gc
import os
import warnings
from typing import Any, Callable

import torch

from ..capture_guard import capture_guard, exception_chain


def _key(args) -> tuple:
    return tuple((tuple(a.shape), a.dtype, str(a.device)) if isinstance(a, torch.Tensor) else ("value", a)
                 for a in args) + (torch.is_autocast_enabled("cuda"), torch.get_autocast_dtype("cuda"))


def _clone(out: Any) -> Any:
    if isinstance(out, torch.Tensor):
        return out.clone()
    if isinstance(out, dict):
        return {k: _clone(v) for k, v in out.items()}
    if isinstance(out, (list, tuple)):
        return type(out)(_clone(v) for v in out)
    return out


class GraphedInference:
    """``fn(*tensors)`` (a model in eval mode) replayed from a CUDA graph per input key (see module)."""

    def __init__(self, fn: Callable, max_graphs: int = 4):
        if max_graphs < 1:
            raise ValueError(f"max_graphs must be at least 1, got {max_graphs}")
        self.fn = fn
        self.max_graphs = max_graphs
        self._graphs: collections.OrderedDict = collections.OrderedDict()  # key -> (graph, inputs, outputs) or None
        self.captures = 0  # graphs captured so far (tests, logs)

    def _eager_only(self, args) -> bool:
        tensors = [a for a in args if isinstance(a, torch.Tensor)]
        return (os.environ.get("COSTFORMER_CUDA_GRAPHS", "1") == "0" or torch.is_grad_enabled()
                or not tensors or not all(t.is_cuda for t in tensors))

    def __call__(self, *args):
        if self._eager_only(args):
            return self.fn(*args)
        key = _key(args)
        if key not in self._graphs:
            out = self.fn(*args)  # the first call of a key: compiles, cuDNN's choice, the ops' caches
            self._graphs[key] = self._capture(args)
            while len(self._graphs) > self.max_graphs:
                self._graphs.popitem(last=False)
            return out
        self._graphs.move_to_end(key)
        entry = self._graphs[key]
        if entry is None:  # its capture failed: eager calls
            return self.fn(*args)
        graph, static_in, static_out = entry
        for dst, src in zip(static_in, args):
            if isinstance(dst, torch.Tensor):
                dst.copy_(src)
        graph.replay()
        return _clone(static_out)

    def release(self) -> None:
        """Drop every captured graph (and so its private memory pool)."""
        self._graphs.clear()

    def _capture(self, args):
        static_in = [a.detach().clone() if isinstance(a, torch.Tensor) else a for a in args]
        graph = static_out = None
        try:
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                self.fn(*static_in)
            torch.cuda.current_stream().wait_stream(side)
            # The capture's private pool cannot take the blocks cached by the calls before it, and
            # nothing is given back to the driver during a capture: hand them back first, so that
            # a card (or a memory cap) that fits the eager call also fits the graph.
            torch.cuda.synchronize()
            torch.cuda.empty_cache()
            graph = torch.cuda.CUDAGraph()
            with capture_guard(), torch.cuda.graph(graph, capture_error_mode="thread_local"):  # (a loader's pinning thread may run)
                static_out = self.fn(*static_in)
        except Exception as e:  # noqa: BLE001 - any capture failure: eager calls for this key, said once
            message = f"{exception_chain(e)[0]!r:.200}"
            graph = static_out = static_in = None  # the failed capture's pool goes with its last tensor
            gc.collect()
            torch.cuda.synchronize()
            torch.cuda.empty_cache()
            warnings.warn(f"CUDA graph capture failed ({message}); running this input shape op by op", stacklevel=3)
            return None
        self.captures += 1
        return graph, static_in, static_out
