"""What a failed CUDA-graph capture leaves behind, put right.

A capture registers the CUDA generators with the graph; when it fails, PyTorch's ``capture_end``
raises before the generators are released, and every later random op of the process fails with
"Offset increment outside graph capture encountered unexpectedly" — a failed capture would poison
the eager fallback it is meant to leave. :func:`capture_guard` keeps a clean copy of each
generator's state before the capture and, if the capture raises, swaps it back in (with the
seed and offset of before), then lets the error go on to the caller's fallback.

A failed capture's error is often not the first one: ``capture_end`` raises "operation failed due
to a previous error during capture" while the capture's own error goes up.
:func:`exception_chain` / :func:`describe_failure` put the first cause first, for the warning and
the record of what failed.
"""
from __future__ import annotations

import contextlib
import traceback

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


def exception_chain(e: BaseException) -> list:
    """``e`` and the exceptions it was raised while handling, first cause first (at most 8): a
    capture's own error comes before the one ``capture_end`` raises on the way up ("operation
    failed due to a previous error during capture")."""
    chain = [e]
    while (chain[-1].__cause__ or chain[-1].__context__) is not None and len(chain) < 8:
        chain.append(chain[-1].__cause__ or chain[-1].__context__)
    return chain[::-1]


def describe_failure(e: BaseException, frames: int = 6) -> str:
    """:func:`exception_chain` of ``e``, each exception with the last ``frames`` frames of its traceback."""
    return "\n-- then, while it went up --\n".join(
        f"{x!r:.400}\n" + "".join(traceback.format_tb(x.__traceback__)[-frames:]) for x in exception_chain(e))
