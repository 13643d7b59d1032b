"""The backward of a fused forward that keeps no intermediate (``pointwise_net``, ``view_adaptive_cost``,
``neighbour_correlation``, ``adaptive_aggregation``): the reference's gradient, recomputed from the
saved inputs. Training through such an op is exact and saves no memory."""
from __future__ import annotations

from typing import Callable, Sequence

import torch


def recomputed_gradients(reference: Callable, tensors: Sequence[torch.Tensor], needs: Sequence[bool],
                         grad_out: torch.Tensor, *constants) -> tuple:
    """``reference(*tensors, *constants)``'s gradients for the ``tensors`` whose ``needs`` is true
    (None for the others), given the output's gradient ``grad_out``."""
    wanted = [i for i, need in enumerate(needs) if need]
    result = [None] * len(tensors)
    if not wanted:
        return tuple(result)
    with torch.enable_grad():
        leaves = [t.detach().requires_grad_(i in wanted) for i, t in enumerate(tensors)]
        out = reference(*leaves, *constants)
        grads = torch.autograd.grad(out, [leaves[i] for i in wanted], grad_out)
    for i, grad in zip(wanted, grads):
        result[i] = grad
    return tuple(result)
