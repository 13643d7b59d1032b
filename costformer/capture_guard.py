"""What a failed CUDA-graph capture leaves behind, put right.

A capture registers the CUDA generators with the graph; when it fails, PyTorch's ``capture_end``
raises before the generators are released, and every later random op of the process fails with
"Offset increment outside graph capture encountered unexpectedly" — a failed capture would poison
the eager fallback it is meant to leave. :func:`capture_guard` keeps a clean copy of each
generator's state before the capture and, if the capture raises, swaps it back in (with the
seed and offset of before), then lets the error go on to the caller's fallback.
"""
from __future__ import annotations

import contextlib

import torch


@contextlib.contextmanager
def capture_guard():
    """Around a ``torch.cuda.graph`` capture: on an exception, the CUDA generators are as before it."""
    gens = list(torch.cuda.default_generators) if torch.cuda.is_available() else []
    clean = [(g, g.clone_state(), g.get_state()) for g in gens]
    try:
        yield
    except BaseException:
        for gen, state, seed_offset in clean:
            try:
                gen.graphsafe_set_state(state)
                gen.set_state(seed_offset)
            except RuntimeError:  # (a generator that cannot be reset: leave it, the error says what failed)
                pass
        raise
