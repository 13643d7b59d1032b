"""UniMVSNet's adaptive cost volume (its released DTU configuration, ``agg_mode="adaptive"``) as one op.

    e_i = (F_0 − F_i(p_{i,j}))²                       per channel, F_i warped by eq. 1
    w_i = relu(a2 · relu(a1 · e_i + b1) + b2)           the view weight net, C → 1 → 1
    out = Σ_i (1 + w_i) · e_i / V                        over the V source views

``ref_feat`` is ``[B, C, H, W]``, ``src_feats`` ``[B, V, C, Hs, Ws]``, ``src_projs`` ``[B, V, 4, 4]``,
``ref_proj`` ``[B, 4, 4]``, ``depth`` ``[B, D, H, W]``; ``params`` ``[C + 3]`` = ``(a1, b1, a2, b2)``, the
weight net's two 1x1x1 conv + BatchNorm + ReLU layers as affine maps (:func:`weight_net_params`: a
BatchNorm in eval mode, or folded, is one). The output is ``[B, C, D, H, W]`` in the features' dtype,
accumulated in float32 for 16-bit features (as :func:`~costformer.ops.variance_cost` is).

Backends: ``reference`` (the warp of :mod:`costformer.ops.warp` per view, the squared error, the weight
as an einsum over the channels: the model's computation, the truth) and ``triton``
(``kernels/correlation.py``'s ``view_adaptive_fwd_kernel``): one pass per pixel and hypothesis over the
views, which samples, squares, weighs and sums in registers. It never writes the reference's per-view
warped volume, errors and weights (at UniMVSNet's stage 3 of a 1152x864 image each is a
``[1, 8, 8, 864, 1152]`` float32 volume, 255 MB). The fused forward is the ``torch.library`` custom op
``costformer::view_adaptive_cost`` with a fake kernel; its gradient recomputes the reference, so training
through it is exact but saves nothing (the model trains through its own modules: their BatchNorms
need the batch's statistics).
"""
from __future__ import annotations

from typing import Optional

import torch

from ..backend import always, register, resolve, set_auto_order
from .correlation import _check_multi_view, _prepare
from .correlation import _KERNELS as _CORRELATION_KERNELS
from .eager import call as call_op
from .recompute import recomputed_gradients
from .warp import homography_warp_reference

OP = "view_adaptive_cost"
MAX_CHANNELS = 64  # the kernel holds every channel of a block of pixels (the weight net's dot over them)
_TRITON_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _check_params(ref_feat: torch.Tensor, params: torch.Tensor) -> None:
    c = ref_feat.shape[1]
    if params.dim() != 1 or params.shape[0] != c + 3:
        raise ValueError(f"params must be [C + 3] = [{c + 3}] (a1 over the C = {c} channels, b1, a2, b2), "
                         f"got shape {tuple(params.shape)}")


def weight_net_params(first_conv, first_bn, second_conv, second_bn) -> torch.Tensor:
    """``(a1 [C], b1, a2, b2)`` of UniMVSNet's view weight net, two 1x1x1 ``Conv3d`` (C → 1, 1 → 1; bias
    or none) each followed by a BatchNorm in eval mode or ``nn.Identity`` (folded) and a ReLU: each layer
    is ``relu(k · conv(x) + c)``. In float32 (float64 for float64 weights); differentiable in the layers'
    parameters."""
    out = []
    dt = torch.promote_types(first_conv.weight.dtype, torch.float32)
    for conv, bn in ((first_conv, first_bn), (second_conv, second_bn)):
        if conv.weight.shape[0] != 1 or conv.weight.shape[2:].numel() != 1:
            raise ValueError(f"the weight net's layers are 1x1x1 convolutions to one channel, got weight "
                             f"{tuple(conv.weight.shape)}")
        weight = conv.weight.to(dt).reshape(-1)
        bias = conv.bias.to(dt).reshape(1) if conv.bias is not None else weight.new_zeros(1)
        if isinstance(bn, torch.nn.modules.batchnorm._BatchNorm):
            if bn.training:
                raise ValueError("weight_net_params needs the BatchNorms in eval mode (training uses the batch's "
                                 "statistics)")
            k = bn.running_var.to(dt).add(bn.eps).rsqrt()
            c = -bn.running_mean.to(dt) * k
            if bn.affine:
                k, c = k * bn.weight.to(dt), c * bn.weight.to(dt) + bn.bias.to(dt)
            weight, bias = weight * k, bias * k + c
        out.append((weight, bias))
    (a1, b1), (a2, b2) = out
    return torch.cat([a1, b1, a2, b2])


def view_adaptive_cost_reference(ref_feat, src_feats, src_projs, ref_proj, depth, params):
    """The adaptive cost as the model computes it (module doc), differentiable in every input."""
    _check_multi_view(ref_feat, src_feats, src_projs, ref_proj, depth)
    _check_params(ref_feat, params)
    acc = torch.float32 if ref_feat.dtype in (torch.float16, torch.bfloat16) else ref_feat.dtype
    c = ref_feat.shape[1]
    a1, b1, a2, b2 = params[:c].to(acc), params[c].to(acc), params[c + 1].to(acc), params[c + 2].to(acc)
    ref = ref_feat.to(acc).unsqueeze(2)  # [B, C, 1, H, W]
    total = 0.0
    for i in range(src_feats.shape[1]):
        error = (ref - homography_warp_reference(src_feats[:, i], src_projs[:, i], ref_proj, depth).to(acc)).pow(2)
        hidden = torch.relu(torch.einsum("c,bcdhw->bdhw", a1, error) + b1)
        weight = torch.relu(a2 * hidden + b2).unsqueeze(1)  # [B, 1, D, H, W]
        total = total + (weight + 1) * error
    return (total / src_feats.shape[1]).to(ref_feat.dtype)


# ============================================================================================
# triton backend: the torch.library custom op
# ============================================================================================
@torch.library.custom_op("costformer::view_adaptive_cost", mutates_args=())
def _view_adaptive_cost_op(ref_feat: torch.Tensor, src_feats: torch.Tensor, src_projs: torch.Tensor,
                           ref_proj: torch.Tensor, depth: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
    """Fused forward (any strides) → contiguous ``[B, C, D, H, W]`` in the features' dtype."""
    _check_multi_view(ref_feat, src_feats, src_projs, ref_proj, depth)
    _check_params(ref_feat, params)
    ref, srcs, proj, dep, _ = _prepare(ref_feat, src_feats, src_projs, ref_proj, depth)
    return _CORRELATION_KERNELS.module().view_adaptive_forward(ref, srcs, proj, dep, params.detach().float().contiguous(),
                                                               ref_feat.dtype)


@_view_adaptive_cost_op.register_fake
def _(ref_feat, src_feats, src_projs, ref_proj, depth, params):
    _check_multi_view(ref_feat, src_feats, src_projs, ref_proj, depth)
    _check_params(ref_feat, params)
    b, c, h, w = ref_feat.shape
    return ref_feat.new_empty((b, c, depth.shape[1], h, w))


def _setup_context(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _backward(ctx, grad_out):
    """The reference's gradient, recomputed (the fused forward stored no per-view volume)."""
    return recomputed_gradients(view_adaptive_cost_reference, ctx.saved_tensors, ctx.needs_input_grad, grad_out)


_view_adaptive_cost_op.register_autograd(_backward, setup_context=_setup_context)


@torch.compiler.assume_constant_result
def _triton_reason(on_cuda: bool) -> Optional[str]:
    """Why the Triton kernel cannot run on this device type (``None``: it can). A constant to
    ``torch.compile``, which cannot trace the kernel's first import."""
    return _CORRELATION_KERNELS.reason(on_cuda)


def _can_run_triton(ref_feat, src_feats, src_projs, ref_proj, depth, params) -> Optional[str]:
    if ref_feat.dtype not in _TRITON_DTYPES:
        return f"features are {ref_feat.dtype}; the fused kernel takes float32/bfloat16/float16 (float64: reference)"
    devices = {t.device for t in (ref_feat, src_feats, src_projs, ref_proj, depth, params)}
    if len(devices) != 1:
        return f"inputs on several devices: {sorted(map(str, devices))}"
    if ref_feat.dim() == 4 and ref_feat.shape[1] > MAX_CHANNELS:
        return f"C = {ref_feat.shape[1]} channels > {MAX_CHANNELS} (one program holds every channel of its pixels)"
    return _triton_reason(ref_feat.is_cuda)


def view_adaptive_cost_triton(ref_feat, src_feats, src_projs, ref_proj, depth, params):
    """``triton`` backend of :func:`view_adaptive_cost`: the fused forward, no per-view volume stored."""
    return call_op(_view_adaptive_cost_op, ref_feat, src_feats, src_projs, ref_proj, depth, params)


# ============================================================================================
# public op: the single dispatch point
# ============================================================================================
def view_adaptive_cost(ref_feat, src_feats, src_projs, ref_proj, depth, params, *, backend=None):
    """UniMVSNet's adaptive cost ``[B, C, D, H, W]`` (module doc); ``params`` from :func:`weight_net_params`.
    See :func:`view_adaptive_cost_reference`; ``backend`` overrides the switch."""
    args = (ref_feat, src_feats, src_projs, ref_proj, depth, params)
    _, fn = resolve(OP, *args, backend=backend)
    return fn(*args)


register(OP, "reference", view_adaptive_cost_reference, always)
register(OP, "triton", view_adaptive_cost_triton, _can_run_triton)
set_auto_order(OP, ("triton",))
