"""PatchmatchNet's adaptive spatial aggregation (PatchmatchNet eq. 3) as one op: the matching
similarity summed over K learned neighbours with weights from depth and feature similarity.

    out[b, d, p] = Σ_k sim_k · w_k / Σ_j w_j
    w_k = sigmoid(4 − 2 · clamp(|inv_k − inv[b, d, p]| / interval_scale, 0, 4)) · feature_weight[b, k, p]

``x_k`` is plane ``x[b, d]`` sampled at neighbour k of pixel p, ``grid[b, k·H + h, w]``
(``F.grid_sample``: bilinear, ``padding_mode="border"``, ``align_corners=False``, as the official
network samples). Inputs: ``sim [B, D, H, W]`` (the similarity, float32 or 16-bit), ``inv
[B, D, H, W]`` (normalised inverse depth of the hypotheses), ``grid [B, K·H, W, 2]`` (normalised
(x, y), :func:`costformer.models.patchmatchnet.neighbour_grid`), ``feature_weight [B, K, H, W]``,
``interval_scale`` a float. Computed in the widest input dtype, at least float32 (a 16-bit sim is
sampled in float32, as the model samples it): the output ``[B, D, H, W]`` is float32, or float64
if an input is.

Gradients flow into sim, grid (through the sampled similarity only: the depth weights see the
grid detached) and feature_weight; inv is detached (the hypotheses carry no gradient into the
aggregation), so it gets none.

Backends: ``reference`` (grid_sample and elementwise ops, the truth: the same operations as
PatchmatchNet's, to the bit on the CPU) and ``triton`` (``kernels/adaptive_aggregation.py``): one
pass that samples the K neighbours of a pixel for each hypothesis and writes its one output. The
reference keeps two ``[B, D, K, H, W]`` tensors (the weights and the sampled neighbours); at
1920x1056 those two, ``[1, 8, 9, 528, 960]`` float32 at 139 MiB each, are the largest alive at
PatchmatchNet's inference memory peak. The fused forward is the ``torch.library`` custom op
``costformer::adaptive_aggregation`` with a fake kernel; its gradient recomputes the reference's,
so training through it is correct but saves nothing.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from ..backend import always, register, resolve, set_auto_order
from .eager import call as call_op
from .recompute import recomputed_gradients
from .triton_kernels import TritonKernels

OP = "adaptive_aggregation"
MAX_NEIGHBOURS = 32  # kernels/adaptive_aggregation.py unrolls the K neighbours, their geometry in registers
_TRITON_DTYPES = (torch.float32, torch.bfloat16, torch.float16)
_NAMES = ("sim", "inv", "grid", "feature_weight")


def _check_inputs(sim, inv, grid, feature_weight, interval_scale) -> None:
    """``ValueError`` naming the expected shapes unless the inputs form one aggregation."""
    if sim.dim() != 4:
        raise ValueError(f"sim must be [B, D, H, W], got shape {tuple(sim.shape)}")
    b, d, h, w = sim.shape
    if tuple(inv.shape) != (b, d, h, w):
        raise ValueError(f"inv must be [B, D, H, W] = {(b, d, h, w)} (sim's shape), got {tuple(inv.shape)}")
    fw_shape = tuple(feature_weight.shape)
    if len(fw_shape) != 4 or (fw_shape[0], fw_shape[2], fw_shape[3]) != (b, h, w):
        raise ValueError(f"feature_weight must be [B, K, H, W] with B, H, W = {b}, {h}, {w} (sim's), "
                         f"got {tuple(feature_weight.shape)}")
    k = feature_weight.shape[1]
    if k < 1:
        raise ValueError("feature_weight has no neighbours (K = 0)")
    if tuple(grid.shape) != (b, k * h, w, 2):
        raise ValueError(f"grid must be [B, K*H, W, 2] = {(b, k * h, w, 2)} (K = {k}: feature_weight's neighbours), "
                         f"got {tuple(grid.shape)}")
    if not interval_scale > 0:
        raise ValueError(f"interval_scale must be positive, got {interval_scale}")


def _compute_dtype(*tensors: torch.Tensor) -> torch.dtype:
    """The widest input dtype, at least float32 (16-bit inputs are sampled in float32, as autocast
    runs grid_sample); the output's dtype."""
    dt = torch.float32
    for t in tensors:
        dt = torch.promote_types(dt, t.dtype)
    return dt


def _sample(x: torch.Tensor, grid: torch.Tensor, k) -> torch.Tensor:
    """``x [B, C, H, W]`` at ``grid [B, K·H, W, 2]`` → ``[B, C, K, H, W]`` (bilinear, border,
    ``align_corners=False``); both already in the compute dtype. (K given: a ``view(b, c, -1, h, w)``
    makes symbolic shape tracing divide K·H by H, which hangs in sympy where K = H.)"""
    b, c, h, w = x.shape
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.view(b, c, k, h, w)


def adaptive_aggregation_reference(sim, inv, grid, feature_weight, interval_scale):
    """Adaptive spatial aggregation, PatchmatchNet eq. 3 (module doc): ``sim``, ``inv``
    ``[B, D, H, W]``, ``grid [B, K·H, W, 2]``, ``feature_weight [B, K, H, W]`` → ``[B, D, H, W]``.

    PatchmatchNet's operations in their order: the depth weights in place in the sampled inverse
    depth, ``weight = depth_weight · feature_weight``, ``weight / weight.sum(K)``, then
    ``(neighbours · weight).sum(K)``; in place without autograd, out of place where it records
    (the same values). Differentiable in sim, grid (the sampled similarity's path) and
    feature_weight; inv is detached."""
    _check_inputs(sim, inv, grid, feature_weight, interval_scale)
    dt = _compute_dtype(sim, inv, grid, feature_weight)
    k = feature_weight.shape[1]
    grid = grid.to(dt)
    inv = inv.detach().to(dt)
    # depth similarity, detached: in place in one [B, D, K, H, W] buffer (4 - 2c = -2c + 4 exactly)
    depth_weight = _sample(inv, grid.detach(), k)
    depth_weight.sub_(inv.unsqueeze(2)).abs_().div_(interval_scale)
    depth_weight.clamp_(0, 4).mul_(-2.0).add_(4.0).sigmoid_()
    fw = feature_weight.to(dt).unsqueeze(1)
    if torch.is_grad_enabled() and fw.requires_grad:  # autograd keeps both factors
        weight = depth_weight * fw
        weight = weight / weight.sum(2, keepdim=True)
    else:
        weight = depth_weight.mul_(fw)
        weight = weight.div_(weight.sum(2, keepdim=True))
    neighbours = _sample(sim.to(dt), grid, k)
    if torch.is_grad_enabled() and (neighbours.requires_grad or weight.requires_grad):
        return (neighbours * weight).sum(2)
    return neighbours.mul_(weight).sum(2)


# ============================================================================================
# triton backend: kernel loading, the torch.library custom op
# ============================================================================================
_KERNELS = TritonKernels("adaptive_aggregation", "Triton kernel")


def _triton():
    """The Triton kernel module (imported on first use, see :class:`TritonKernels`)."""
    return _KERNELS.module()


def _dtype_reason(tensors) -> Optional[str]:
    bad = [f"{name} {t.dtype}" for name, t in zip(_NAMES, tensors) if t.dtype not in _TRITON_DTYPES]
    if bad:
        return f"{', '.join(bad)}; the fused kernel reads float32/bfloat16/float16 (float64: reference)"
    return None


@torch.library.custom_op("costformer::adaptive_aggregation", mutates_args=())
def _adaptive_aggregation_op(sim: torch.Tensor, inv: torch.Tensor, grid: torch.Tensor, feature_weight: torch.Tensor,
                             interval_scale: float) -> torch.Tensor:
    """Fused forward: ``sim``, ``inv [B, D, H, W]``, ``grid [B, K·H, W, 2]``, ``feature_weight
    [B, K, H, W]`` (any strides) → contiguous float32 ``[B, D, H, W]``."""
    _check_inputs(sim, inv, grid, feature_weight, interval_scale)
    reason = _dtype_reason((sim, inv, grid, feature_weight))
    if reason is not None:
        raise ValueError(reason)
    b, d, h, w = sim.shape
    k = feature_weight.shape[1]
    out = _triton().adaptive_aggregation_forward(
        sim.contiguous().view(b, d, h * w), inv.contiguous().view(b, d, h * w),
        grid.contiguous().view(b, k, h * w, 2), feature_weight.contiguous().view(b, k, h * w),
        float(interval_scale), h, w)
    return out.view(b, d, h, w)


@_adaptive_aggregation_op.register_fake
def _(sim, inv, grid, feature_weight, interval_scale):
    _check_inputs(sim, inv, grid, feature_weight, interval_scale)
    return sim.new_empty(sim.shape, dtype=_compute_dtype(sim, inv, grid, feature_weight))


def _setup_context(ctx, inputs, output):
    sim, inv, grid, feature_weight, interval_scale = inputs
    ctx.save_for_backward(sim, inv, grid, feature_weight)
    ctx.interval_scale = interval_scale


def _backward(ctx, grad_out):
    """The reference's gradient, recomputed (the fused forward stored nothing of size [B, D, K, H, W]);
    none for inv (detached) and interval_scale."""
    needs = [ctx.needs_input_grad[i] and i != 1 for i in range(4)]  # sim, grid, feature_weight
    return recomputed_gradients(adaptive_aggregation_reference, ctx.saved_tensors, needs, grad_out,
                                ctx.interval_scale) + (None,)


_adaptive_aggregation_op.register_autograd(_backward, setup_context=_setup_context)


@torch.compiler.assume_constant_result
def _triton_reason(on_cuda: bool) -> Optional[str]:
    """Why the Triton kernel cannot run on this device type (``None``: it can). A constant to
    ``torch.compile``, which cannot trace the kernel's first import."""
    return _KERNELS.reason(on_cuda)


def _can_run_triton(sim, inv, grid, feature_weight, interval_scale) -> Optional[str]:
    tensors = (sim, inv, grid, feature_weight)
    reason = _dtype_reason(tensors)
    if reason is not None:
        return reason
    devices = {t.device for t in tensors}
    if len(devices) != 1:
        return f"inputs on several devices: {sorted(map(str, devices))}"
    if feature_weight.dim() == 4 and feature_weight.shape[1] > MAX_NEIGHBOURS:
        return f"K = {feature_weight.shape[1]} neighbours > {MAX_NEIGHBOURS} (the kernel unrolls them)"
    return _triton_reason(sim.is_cuda)


def adaptive_aggregation_triton(sim, inv, grid, feature_weight, interval_scale):
    """``triton`` backend of :func:`adaptive_aggregation`: the fused forward, no [B, D, K, H, W] tensor."""
    _check_inputs(sim, inv, grid, feature_weight, interval_scale)
    return call_op(_adaptive_aggregation_op, sim, inv, grid, feature_weight, float(interval_scale))


# ============================================================================================
# public op: the single dispatch point
# ============================================================================================
def adaptive_aggregation(sim, inv, grid, feature_weight, interval_scale, *, backend=None):
    """Adaptive spatial aggregation, PatchmatchNet eq. 3: ``sim``, ``inv [B, D, H, W]``, ``grid
    [B, K·H, W, 2]``, ``feature_weight [B, K, H, W]``, ``interval_scale`` → ``[B, D, H, W]``. See
    :func:`adaptive_aggregation_reference`; ``backend`` overrides the switch."""
    args = (sim, inv, grid, feature_weight, interval_scale)
    _, fn = resolve(OP, *args, backend=backend)
    return fn(*args)


register(OP, "reference", adaptive_aggregation_reference, always)
register(OP, "triton", adaptive_aggregation_triton, _can_run_triton)
set_auto_order(OP, ("triton",))
