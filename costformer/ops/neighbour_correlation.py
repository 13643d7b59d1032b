"""Feature similarity of PatchmatchNet's evaluation neighbours (adaptive evaluation, PatchmatchNet
§3.3: the input of the feature-weight net whose output is eq. 3's w_k) as one op.

    out[b, g, k, h, w] = mean_{c in group g} feat[b, c](grid[b, k·H + h, w]) · feat[b, c, h, w]

``feat`` is ``[B, C, H, W]``, ``grid`` the ``[B, K·H, W, 2]`` normalised sampling points of the
K neighbours (:func:`costformer.models.patchmatchnet.neighbour_grid`), sampled bilinearly with
border padding and ``align_corners=False``; ``groups`` G divides C. The output is
``[B, G, K, H, W]`` in ``promote_types(feat.dtype, grid.dtype)`` (float32 for a bfloat16 ``feat``
and a float32 grid, as autocast runs ``grid_sample``).

Backends: ``reference`` (``grid_sample``, product with the centre, mean over the group's
channels: the model's own ops, the truth) and ``triton`` (``kernels/neighbour_correlation.py``):
one pass that samples, multiplies and averages in registers, never writing the reference's
sampled ``[B, C, K, H, W]`` neighbours (278 MiB in float32 at PatchmatchNet stage 1 of a
1920x1056 image, that stage's largest temporary). The fused forward is the ``torch.library``
custom op ``costformer::neighbour_correlation`` with a fake kernel; its gradient recomputes the
reference, so training through it is correct but saves nothing.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from ..backend import always, register, resolve, set_auto_order
from .eager import call as call_op
from .recompute import recomputed_gradients
from .triton_kernels import TritonKernels

OP = "neighbour_correlation"
MAX_CHANNELS = 64  # kernels/neighbour_correlation.py loops over a group's channels per neighbour
MAX_NEIGHBOURS = 32  # K: the kernel unrolls its neighbour loop
_TRITON_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _check_inputs(feat: torch.Tensor, grid: torch.Tensor, groups: int) -> None:
    """``ValueError`` naming the expected shapes unless ``feat``, ``grid`` and ``groups`` fit together."""
    if feat.dim() != 4:
        raise ValueError(f"feat must be [B, C, H, W], got shape {tuple(feat.shape)}")
    b, c, h, w = feat.shape
    if isinstance(groups, bool) or not isinstance(groups, int) or groups < 1 or c % groups != 0:
        raise ValueError(f"groups must be a positive integer dividing C = {c} (feat's channels), got {groups!r}")
    if (grid.dim() != 4 or grid.shape[0] != b or grid.shape[2] != w or grid.shape[3] != 2
            or h == 0 or grid.shape[1] == 0 or grid.shape[1] % h != 0):
        raise ValueError(f"grid must be [B, K*H, W, 2] = [{b}, K*{h}, {w}, 2] (K >= 1 neighbours) for feat "
                         f"{tuple(feat.shape)}, got shape {tuple(grid.shape)}")


def _out_shape(feat: torch.Tensor, grid: torch.Tensor, groups: int) -> tuple:
    b, _, h, w = feat.shape
    return b, groups, grid.shape[1] // h, h, w


def neighbour_correlation_reference(feat, grid, groups):
    """The similarity as the model computes it (module doc): ``feat [B, C, H, W]``, ``grid
    [B, K·H, W, 2]`` → ``[B, G, K, H, W]`` in ``promote_types(feat.dtype, grid.dtype)``.

    ``grid_sample`` (bilinear, border, ``align_corners=False``) of ``feat`` in that dtype, times the
    centre ``feat`` viewed ``[B, G, C/G, 1, H, W]``, mean over the group's C/G channels. Without
    autograd (grad mode off, or neither input requiring grad) the product is taken in place in the
    sampled neighbours; otherwise out of place, with the same values, and the gradient reaches
    ``feat`` through both the neighbours and the centre, and ``grid``."""
    _check_inputs(feat, grid, groups)
    b, c, h, w = feat.shape
    dt = torch.promote_types(feat.dtype, grid.dtype)
    neigh = F.grid_sample(feat.to(dt), grid.to(dt), mode="bilinear", padding_mode="border", align_corners=False)
    neigh = neigh.view(b, groups, c // groups, -1, h, w)
    centre = feat.reshape(b, groups, c // groups, 1, h, w)
    if torch.is_grad_enabled() and (feat.requires_grad or grid.requires_grad):
        return (neigh * centre).mean(2)
    return neigh.mul_(centre).mean(2)


# ============================================================================================
# triton backend: kernel loading, the torch.library custom op
# ============================================================================================
_KERNELS = TritonKernels("neighbour_correlation", "Triton kernel")


def _triton():
    """The Triton kernel module (imported on first use, see :class:`TritonKernels`)."""
    return _KERNELS.module()


@torch.library.custom_op("costformer::neighbour_correlation", mutates_args=())
def _neighbour_correlation_op(feat: torch.Tensor, grid: torch.Tensor, groups: int) -> torch.Tensor:
    """Fused forward: ``feat [B, C, H, W]``, ``grid [B, K·H, W, 2]`` (any strides) → contiguous
    ``[B, G, K, H, W]``."""
    _check_inputs(feat, grid, groups)
    return _triton().neighbour_correlation_forward(feat.contiguous(), grid.contiguous(), groups,
                                                   torch.promote_types(feat.dtype, grid.dtype))


@_neighbour_correlation_op.register_fake
def _(feat, grid, groups):
    _check_inputs(feat, grid, groups)
    return feat.new_empty(_out_shape(feat, grid, groups), dtype=torch.promote_types(feat.dtype, grid.dtype))


def _setup_context(ctx, inputs, output):
    feat, grid, groups = inputs
    ctx.save_for_backward(feat, grid)
    ctx.groups = groups


def _backward(ctx, grad_out):
    """The reference's gradient, recomputed (the fused forward stored no sampled neighbours)."""
    return recomputed_gradients(neighbour_correlation_reference, ctx.saved_tensors, ctx.needs_input_grad[:2],
                                grad_out, ctx.groups) + (None,)


_neighbour_correlation_op.register_autograd(_backward, setup_context=_setup_context)


@torch.compiler.assume_constant_result
def _triton_reason(on_cuda: bool) -> Optional[str]:
    """Why the Triton kernel cannot run on this device type (``None``: it can). A constant to
    ``torch.compile``, which cannot trace the kernel's first import."""
    return _KERNELS.reason(on_cuda)


def _can_run_triton(feat, grid, groups) -> Optional[str]:
    if feat.dtype not in _TRITON_DTYPES:
        return f"feat is {feat.dtype}; the fused kernel takes float32/bfloat16/float16 (float64: reference)"
    if grid.dtype not in _TRITON_DTYPES:
        return f"grid is {grid.dtype}; the fused kernel takes float32/bfloat16/float16 (float64: reference)"
    dt = torch.promote_types(feat.dtype, grid.dtype)
    if dt != torch.float32:
        return (f"feat {feat.dtype} and grid {grid.dtype} sample in {dt}; the fused kernel computes and writes "
                f"float32 (a float32 feat or grid)")
    if feat.device != grid.device:
        return f"inputs on several devices: {sorted(map(str, {feat.device, grid.device}))}"
    if feat.dim() == 4 and feat.shape[1] > MAX_CHANNELS:
        return f"C = {feat.shape[1]} channels > {MAX_CHANNELS}"
    if feat.dim() == 4 and grid.dim() == 4 and feat.shape[2] > 0 and grid.shape[1] // feat.shape[2] > MAX_NEIGHBOURS:
        return f"K = {grid.shape[1] // feat.shape[2]} neighbours > {MAX_NEIGHBOURS} (the kernel unrolls them)"
    return _triton_reason(feat.is_cuda)


def neighbour_correlation_triton(feat, grid, groups):
    """``triton`` backend of :func:`neighbour_correlation`: the fused forward, no sampled neighbours stored."""
    _check_inputs(feat, grid, groups)
    return call_op(_neighbour_correlation_op, feat, grid, groups)


# ============================================================================================
# public op: the single dispatch point
# ============================================================================================
def neighbour_correlation(feat, grid, groups, *, backend=None):
    """Group correlation of every evaluation neighbour's feature with the centre's (PatchmatchNet
    §3.3): ``feat [B, C, H, W]``, ``grid [B, K·H, W, 2]``, ``groups`` G dividing C →
    ``[B, G, K, H, W]``. See :func:`neighbour_correlation_reference`; ``backend`` overrides the switch."""
    args = (feat, grid, groups)
    _, fn = resolve(OP, *args, backend=backend)
    return fn(*args)


register(OP, "reference", neighbour_correlation_reference, always)
register(OP, "triton", neighbour_correlation_triton, _can_run_triton)
set_auto_order(OP, ("triton",))
