"""One training step — forward, loss (paper eq. 20), backward, gradient clipping, Adam — op by op or
replayed from CUDA graphs.

A fused training step launches some thousands of small kernels (PatchmatchNet's iterations,
CostFormer's transformer layers and their backward passes); op by op the GPU waits for the host
between them. :class:`TrainingStep` with ``cuda_graphs=True`` records the step once and replays it.
Decided here:

  * **Two graphs.** ``grads``: copy the batch into static inputs, forward, loss, backward and the
    clipped gradients' norm; ``update``: Adam's step. Between them the host reads the loss and
    whether the gradients are finite (one synchronisation, as op by op), so a step with non-finite
    gradients is skipped without touching the weights or Adam's moments, and a non-finite loss
    stops the run with the weights of the step before.
  * **When.** The first step of a run (and of a resumed piece) runs op by op: it compiles the
    Triton kernels, lets cuDNN choose and fills the ops' caches, none of which may happen in a
    capture. The second step captures both graphs, then replays them. The op-by-op steps, a
    warm-up forward and backward, and the capture all run on one side stream (cuDNN's and cuBLAS's
    workspaces are kept per stream, and so are autograd's gradient accumulators: the capture finds
    them made on its own stream, whatever the caller still holds of the step before); the batch-norm
    statistics and the random generators the warm-up moved are put back, so capturing changes
    nothing the run would compute. Errors are the capturing thread's own (``thread_local``: a data
    loader's pinning thread may run meanwhile).
  * **Adam** is built ``capturable`` (its step counter on the device) for a graphed run, its
    op-by-op steps too, so both paths of the run compute the same update. Its learning rate is a number baked into the
    ``update`` graph, which is captured again when the schedule changes it (a handful of times a
    run).
  * **Only where it holds:** a CUDA device, one process (DDP's gradient hooks are not captured
    here), gradients of fixed shapes. A batch of other shapes drops the graphs and runs op by op,
    then is captured anew; after :data:`MAX_RECAPTURES` such changes the run stays op by op (and
    says so). ``costformer train`` uses it by default (``--no-cuda-graphs`` or
    ``COSTFORMER_CUDA_GRAPHS=0``: op by op): measured faster for both PatchmatchNet and
    CostFormer-PatchmatchNet (``docs/performance.md``).
  * **A capture that fails** (a host read of device data in the step, say) warns once and runs
    op by op from then on; :mod:`costformer.capture_guard` keeps the random generators usable.

Numerics: a replay runs the kernels the op-by-op step runs, on the same inputs; PatchmatchNet's
random hypotheses come from the same generator (PyTorch's graph-safe Philox offsets). The GPU
tests check 50 steps of a fixed batch against the op-by-op step with the same capturable Adam
(the plain Adam computes its update another way): fp32 within 1e-4 relative or 3x the drift of two
op-by-op repeats, over the first five steps and over all fifty (the backward passes add with
atomics: two op-by-op runs were 1.9e-3 apart after 50 steps on an H100); bf16 within the
seed-to-seed spread.
"""
from __future__ import annotations

import contextlib
import gc
import os
import traceback
import warnings
from typing import Callable, Optional

import torch

from .capture_guard import capture_guard, describe_failure, exception_chain

MAX_RECAPTURES = 3  # batch shapes changed this many times: graphs off for the rest of the run


def graphs_possible(device: torch.device, world: int) -> bool:
    """Whether the step can be replayed from CUDA graphs here (see the module doc)."""
    return (device.type == "cuda" and world == 1 and os.environ.get("COSTFORMER_CUDA_GRAPHS", "1") != "0")


def set_capturable(opt: torch.optim.Optimizer, capturable: bool) -> None:
    """Make every group of ``opt`` (Adam) ``capturable`` or not, its step counters on the parameters'
    device or the host to match; after ``load_state_dict``, which takes the flag of the run that
    saved the state."""
    for group in opt.param_groups:
        group["capturable"] = capturable
        for p in group["params"]:
            state = opt.state.get(p, {})
            if isinstance(state.get("step"), torch.Tensor):
                state["step"] = state["step"].to(device=p.device if capturable else "cpu", dtype=torch.float32)


def _key(batch: dict) -> tuple:
    return tuple((k, tuple(v.shape), v.dtype) for k, v in sorted(batch.items()) if isinstance(v, torch.Tensor))


class TrainingStep:
    """``grads(batch)`` then ``update()`` (or ``skip()``): one training step of ``model``.

    ``forward_loss(batch) -> (outputs, loss, terms)``: the forward (autocast inside it) and the
    loss; ``check_loss(loss, terms)``: called before the backward pass op by op, after the
    replay of a graph (it raises to stop the run); ``grad_clip``: the gradients' norm bound (0: none,
    the norm is still returned). ``cuda_graphs``: replay from CUDA graphs where
    :func:`graphs_possible` (the optimiser must then be ``capturable``)."""

    def __init__(self, model: torch.nn.Module, opt: torch.optim.Optimizer, forward_loss: Callable,
                 check_loss: Optional[Callable] = None, grad_clip: float = 0.0, cuda_graphs: bool = False):
        self.model, self.opt, self.forward_loss = model, opt, forward_loss
        self.check_loss = check_loss or (lambda loss, terms: None)
        self.max_norm = grad_clip if grad_clip > 0 else float("inf")
        self.cuda_graphs = cuda_graphs
        if cuda_graphs and not all(g.get("capturable", False) for g in opt.param_groups):
            raise ValueError("a training step replayed from CUDA graphs needs a capturable optimiser "
                             "(torch.optim.Adam(..., capturable=True))")
        self.recaptures = 0
        self.capture_error: Optional[str] = None  # why the last capture failed (logs, benchmarks)
        self.captures = 0  # grads graphs captured so far (tests, logs)
        self._seen: Optional[tuple] = None  # the key of the last op-by-op step, to capture at the next
        self._graph = None  # (key, grads graph, static batch, outputs, loss, terms, grad norm)
        self._update_graph = None  # (learning rates, graph)
        self._last_replayed = False
        self._stream: Optional[torch.cuda.Stream] = None  # the captures' stream, the op-by-op steps' too

    @property
    def graphed(self) -> bool:
        """Whether the last ``grads`` call was a replay."""
        return self._graph is not None and self._last_replayed

    # ------------------------------------------------------------------ the step
    def grads(self, batch: dict):
        """The forward, loss and backward of ``batch``; returns ``(outputs, loss, terms, grad_norm)``
        (from a replay: the graph's own tensors, valid until the next call)."""
        self._last_replayed = False
        if self.cuda_graphs:
            key = _key(batch)
            if self._graph is not None and self._graph[0] != key:
                self._drop(f"the batch's shapes changed ({self._graph[0]} -> {key})")
            if self._graph is None and self._seen == key:
                self._capture(batch, key)
            if self._graph is not None:
                return self._replay(batch)
            self._seen = key
        return self._eager(batch)

    def update(self) -> None:
        """Adam's step with the gradients of the last ``grads``."""
        if self._graph is None or not self._last_replayed:
            self.opt.step()
            return
        lrs = tuple(float(g["lr"]) for g in self.opt.param_groups)
        if self._update_graph is None or self._update_graph[0] != lrs:
            self._update_graph = None
            graph = torch.cuda.CUDAGraph()
            torch.cuda.synchronize()
            try:
                with capture_guard(), torch.cuda.graph(graph, pool=self._graph[1].pool(), capture_error_mode="thread_local"):
                    self.opt.step()
            except Exception as e:  # noqa: BLE001 - the update op by op from here on (the gradients stay graphed)
                graph = None
                self._update_graph = (lrs, None)
                warnings.warn(f"training step: CUDA graph capture of the optimiser failed ({e!r:.300}); its step "
                              "runs op by op", stacklevel=2)
            else:
                self._update_graph = (lrs, graph)
        if self._update_graph[1] is None:
            self.opt.step()
        else:
            self._update_graph[1].replay()

    def skip(self) -> None:
        """No update for the last ``grads`` (non-finite gradients): the gradients are dropped (a
        replay overwrites its own)."""
        if self._graph is None or not self._last_replayed:
            self.opt.zero_grad(set_to_none=True)

    def release(self) -> None:
        """Drop the graphs (and their memory pool); the next steps run op by op until one is captured again."""
        self._graph = self._update_graph = None
        self._seen = None
        for p in self.model.parameters():
            p.grad = None
        gc.collect()
        torch.cuda.empty_cache()

    # ------------------------------------------------------------------ op by op
    def _backward(self, loss):
        loss.backward()
        return torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.max_norm)

    def _eager(self, batch):
        with self._on_capture_stream(batch):
            outputs, loss, terms = self.forward_loss(batch)
            self.check_loss(loss, terms)
            self.opt.zero_grad(set_to_none=True)
            return outputs, loss, terms, self._backward(loss)

    @contextlib.contextmanager
    def _on_capture_stream(self, batch: dict):
        """With ``cuda_graphs`` (CUDA tensors), the op-by-op steps run on the stream the graphs
        are captured on; the caller's stream waits for them. Autograd keeps a parameter's gradient
        accumulator, and the stream it was made on, while any graph through the parameter is alive
        (a caller holding the last step's loss): made on the default stream, it makes the capture's
        backward wait on that legacy stream, which no capture may record ("operation would make the
        legacy stream depend on a capturing blocking stream"; an H200 at 640x512, batch 4)."""
        on_cuda = any(isinstance(v, torch.Tensor) and v.is_cuda for v in batch.values())
        if not (on_cuda and (self.cuda_graphs or self._stream is not None)):
            yield
            return
        if self._stream is None:
            self._stream = torch.cuda.Stream()
        caller = torch.cuda.current_stream()
        self._stream.wait_stream(caller)
        try:
            with torch.cuda.stream(self._stream):
                yield
        finally:
            caller.wait_stream(self._stream)

    # ------------------------------------------------------------------ graphs
    def _drop(self, why: str) -> None:
        self.release()
        self.recaptures += 1
        if self.recaptures >= MAX_RECAPTURES:
            self.cuda_graphs = False
            warnings.warn(f"training step: {why}, {self.recaptures} times; running op by op from here on", stacklevel=3)

    def _capture(self, batch: dict, key: tuple) -> None:
        static = {k: (v.detach().clone() if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
        buffers = [(b, b.detach().clone()) for b in self.model.buffers()]
        rng = (torch.get_rng_state(), torch.cuda.get_rng_state())
        try:
            self.opt.zero_grad(set_to_none=True)
            if self._stream is None:
                self._stream = torch.cuda.Stream()
            side = self._stream
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                _, loss, _ = self.forward_loss(static)
                loss.backward()
            torch.cuda.current_stream().wait_stream(side)
            del loss
            with torch.no_grad():  # what the warm-up moved: the statistics, the generators
                for b, saved in buffers:
                    b.copy_(saved)
            torch.set_rng_state(rng[0])
            torch.cuda.set_rng_state(rng[1])
            self.opt.zero_grad(set_to_none=True)  # the graph's backward makes the gradients in its pool
            torch.cuda.synchronize()
            gc.collect()
            torch.cuda.empty_cache()
            graph = torch.cuda.CUDAGraph()
            with capture_guard(), torch.cuda.graph(graph, stream=side, capture_error_mode="thread_local"):
                outputs, loss, terms = self.forward_loss(static)
                grad_norm = self._backward(loss)
            torch.set_rng_state(rng[0])  # the replays draw from where the op-by-op step would
            torch.cuda.set_rng_state(rng[1])
        except Exception as e:  # noqa: BLE001 - any capture failure: op by op from here on, said once
            self.capture_error = describe_failure(e)
            message = f"{exception_chain(e)[0]!r:.300}"
            # the tracebacks' frames hold the failed capture's tensors and graph (its private pool):
            # cleared, release() below gives the memory back, where it stayed held until the next
            # garbage collection (25.7 GiB in private pools ran a later model out of memory on an H100)
            for x in exception_chain(e):
                traceback.clear_frames(x.__traceback__)
            graph = None
            with torch.no_grad():
                for b, saved in buffers:
                    b.copy_(saved)
            torch.set_rng_state(rng[0])
            torch.cuda.set_rng_state(rng[1])
            self.release()
            self.cuda_graphs = False
            warnings.warn(f"training step: CUDA graph capture failed ({message}); running op by op", stacklevel=3)
            return
        self._graph = (key, graph, static, outputs, loss, terms, grad_norm)
        self._update_graph = None
        self.captures += 1

    def _replay(self, batch: dict):
        _, graph, static, outputs, loss, terms, grad_norm = self._graph
        for k, v in batch.items():
            if isinstance(v, torch.Tensor):
                static[k].copy_(v, non_blocking=True)
        graph.replay()
        self._last_replayed = True
        self.check_loss(loss, terms)
        return outputs, loss, terms, grad_norm
