"""The sub-layers of CostFormer's transformer layers as single ops (inference; the MLP block, the
LN + linear ``norm_head`` and the output projection ``linear`` in training too).

``attention_block`` — ``out = [residual +] proj(window_attention(qkv(LN(x))))``: DA-MSA2 (no
residual, eq. 12's inner term), DA-MSA1 and the RRT's MSA (with the residual, eqs. 13 and 17).
``mlp_block`` — ``out = x + fc2(gelu(fc1(LN(x))))`` (eqs. 14 and 17).
``embed_norm`` — ``LN(x Wᵀ + b)``: RDACT's patch embedding (eq. 5) and RRT's 1x1 embedding with
their LayerNorms; ``norm_head`` — ``[residual +] LN(x) Wᵀ + b``: the final LayerNorm with REC / RER
(eqs. 6, 18), RRT's residual included, written straight into the cost's layout; ``linear`` —
``[residual +] x Wᵀ + b``, ``norm_head``'s op without the LayerNorm: the attention's output projection
with its residual (eqs. 13, 17) in training;
``patch_embed_norm`` / ``patch_norm_head`` — RDACT's two on the ``[B, G, D, H, W]`` volume itself
(the patches as index arithmetic, the cost added in the kernel) where H and W are multiples of the patch;
``transformer_layer`` — a whole layer of those sub-layers (DATL / DASTL, eqs. 12–15; the RRT's, eq. 17).

The reference is the composition the modules always computed (LayerNorm, ``F.linear``,
:func:`~costformer.ops.window_attention`, ``F.linear``, ``+``; the LayerNorm and the attention
through their own backend switches, :func:`~costformer.ops.layer_norm.layer_norm`),
so it serves training and every backend. The fused path (``kernels/window_attention/blocks.py``,
``_attn_block_kernel`` / ``_mlp_block_kernel``) makes each sub-layer one pass over memory: at
E = 4..64 a token's channels sit in registers and LayerNorm, the projections, the attention,
the bias and the residual never leave the chip. Decided here:

  * **Where they run.** Where the Triton attention would run (backend ``triton``, or ``auto`` on a
    GPU), with E <= 64. The attention block and the embeddings are forward-only: they run where no
    gradient is needed (``torch.no_grad()``, ``inference_mode``, or no input requiring grad), and
    training takes the reference composition. Two have fused backwards, each keeping only x and
    recomputing what it needs from it, the parameters' gradients summed from per-program partials
    (no atomics): the MLP block (``costformer::mlp_block_backward``; LN, fc1 and the GELU again: a
    training step runs three kernels per MLP where the composition ran some fifteen) and
    ``norm_head`` (``costformer::norm_head_backward``; the RRT's head, and in training the attention
    block's ``qkv(LN(x))`` and, as ``linear``, its output projection and residual, which its
    composition computes through them). Both hold the weight's gradient in a program's registers:
    E <= 32 for the MLP and the qkv projection (the RRT's E = 64 layers train those through the
    composition), 64 x 64 for the output projection.
    ``COSTFORMER_FUSED_BLOCKS=0`` turns the fused blocks off (benchmarks compare).
  * **Autocast.** Under CUDA/CPU autocast the projections run in the autocast dtype as
    ``F.linear`` would (LayerNorm and softmax in fp32); the result has the dtype the composition
    gives (the residual's promoted with the autocast dtype). The weights' casts are kept between
    calls while the weights are unchanged (:func:`~costformer.ops.weight_cast.weight_as`): a bf16 forward of
    CostFormer-PatchmatchNet cast ~290 small weight tensors, one launch each, at every call. In
    training the trainable ops take the fp32 weights themselves and round them to the autocast
    dtype in the kernel (``product_dtype``), as the cast would; their gradients are the kernels' fp32
    sums, where a cast weight's were rounded to bf16 and cast back (three launches a weight: a
    DASTL's bf16 step cast 33 tensors, now none).
  * Registered as ``torch.library`` custom ops with fake implementations (``torch.compile``
    and ``opcheck`` accept them); the MLP block's and ``norm_head``'s ops have autograd formulas,
    the others none (forward only, above).
"""
from __future__ import annotations

import math
import os
from typing import NamedTuple, Optional, Sequence

import torch
import torch.nn.functional as F

from ..backend import get_backend
from . import eager, prepared
from .eager import call as call_op
from .eager import quiet
from .eager import plain as plain_tensor
from .block_launch_table import block_variant
from .launch_defaults import block_default
from .layer_norm import layer_norm
from .weight_cast import weight_as as _weight_as
from .window_attention import (
    _check_attention_inputs,
    _triple,
    _triton_can_run,
    _triton_kernels,
    _upcast_for_interpreter,
    effective_window,
    window_attention,
)

MAX_FUSED_CHANNELS = 64
MAX_FUSED_HIDDEN = 256


def attention_block_reference(x, residual, ln_weight, ln_bias, eps, qkv_weight, qkv_bias, proj_weight, proj_bias,
                              bias_table, num_heads, window_size, shift_size=(0, 0, 0), scale=None):
    """``[B, D, H, W, C]`` → ``[B, D, H, W, C]``: ``[residual +] proj(WA(qkv(LN(x))))`` (eqs. 9–13, 17).
    ``qkv(LN(x))`` is :func:`norm_head` and ``[residual +] proj(·)`` :func:`linear` (one kernel each
    way in training where they can be, else ``F.linear(layer_norm(x))`` and ``F.linear(·) + residual``)."""
    c = x.shape[-1]
    if qkv_bias is None:
        qkv = F.linear(layer_norm(x, ln_weight, ln_bias, eps), qkv_weight)
    else:
        qkv = norm_head(x.reshape(1, -1, c), ln_weight, ln_bias, eps, qkv_weight, qkv_bias).view(*x.shape[:-1], -1)
    q, k, v = qkv.split(c, dim=-1)
    out = window_attention(q, k, v, bias_table, num_heads, window_size, shift_size, scale)
    if proj_bias is None:
        out = F.linear(out, proj_weight)
        return out if residual is None else residual + out
    res = None if residual is None or residual.shape != x.shape else residual.reshape(1, -1, c)
    y = linear(out.reshape(1, -1, c), proj_weight, proj_bias, res).reshape(*x.shape[:-1], -1)
    return y if residual is None or res is not None else residual + y


def mlp_block_reference(x, ln_weight, ln_bias, eps, fc1_weight, fc1_bias, fc2_weight, fc2_bias):
    """``[..., C]`` → ``x + fc2(gelu(fc1(LN(x))))`` (exact GELU; eqs. 14, 17)."""
    return x + F.linear(F.gelu(F.linear(layer_norm(x, ln_weight, ln_bias, eps), fc1_weight, fc1_bias)),
                        fc2_weight, fc2_bias)


def _needs_grad(*tensors) -> bool:
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)


def _fused_blocks_reason(x: torch.Tensor, *tensors, max_channels: int = MAX_FUSED_CHANNELS,
                         trainable: bool = False) -> Optional[str]:
    """``None`` when the fused blocks may run for these inputs, else why not (shared by the blocks;
    ``trainable``: the op has a fused backward, so a gradient does not rule it out)."""
    if os.environ.get("COSTFORMER_FUSED_BLOCKS", "1") == "0":
        return "COSTFORMER_FUSED_BLOCKS=0"
    if not trainable and _needs_grad(x, *tensors):
        return "a gradient is needed (the fused blocks are forward-only)"
    backend = get_backend()
    if backend not in ("triton", "auto") or (backend == "auto" and not x.is_cuda):
        return f"backend {backend!r} on {x.device.type}"
    if x.shape[-1] > max_channels:
        return f"{x.shape[-1]} channels (> {max_channels})"
    if any(t is not None and t.device != x.device for t in tensors):
        return "tensors on different devices"
    return None


def _shapes_reason(*expected) -> Optional[str]:
    """``None`` when every ``(name, tensor, shape)`` has that shape (``None`` tensors skipped), else which
    does not: the fused kernels index by the shapes they are given, so a mismatch goes to the
    reference, which raises as PyTorch does (or broadcasts where it does)."""
    for name, t, shape in expected:
        if t is not None and tuple(t.shape) != tuple(shape):
            return f"{name} is {tuple(t.shape)}, expected {tuple(shape)}"
    return None


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype ``F.linear`` would compute in here (autocast's, else x's)."""
    dev = x.device.type
    if torch.is_autocast_enabled(dev):
        return torch.get_autocast_dtype(dev)
    return x.dtype


def _product_weight(w: torch.Tensor, dt: torch.dtype) -> torch.Tensor:
    """What a trainable fused op (the MLP block, ``norm_head``, ``linear``) takes of a weight whose
    products run in ``dt``, contiguous (the kernels read it row-major): where a gradient flows to it,
    the weight itself, rounded to ``dt`` in the kernel, so that neither the cast nor its backward is a
    launch and the fp32 sums come back as its gradient (a strided view, RDACT's transposed REC weight on
    its padded path, is copied contiguous); else the kept cast copy
    (:func:`~costformer.ops.weight_cast.weight_as`)."""
    if w.requires_grad and torch.is_grad_enabled():
        return w.contiguous()
    return _weight_as(w, dt)


@torch.library.custom_op("costformer::attention_block", mutates_args=())
def _attention_block_op(
    x: torch.Tensor, residual: Optional[torch.Tensor], ln_weight: torch.Tensor, ln_bias: torch.Tensor, eps: float,
    qkv_weight: torch.Tensor, qkv_bias: torch.Tensor, proj_weight: torch.Tensor, proj_bias: torch.Tensor,
    bias_table: torch.Tensor, num_heads: int, window_size: list[int], shift_size: list[int], scale: float,
    out_dtype: torch.dtype,
) -> torch.Tensor:
    """Fused ``[residual +] proj(WA(qkv(LN(x))))``; weights in the products' dtype, x channel-contiguous."""
    run = _attention_block_runner(x, residual, ln_weight, ln_bias, eps, qkv_weight, qkv_bias, proj_weight, proj_bias,
                                  bias_table, num_heads, window_size, shift_size, scale, out_dtype)
    return run(x, residual, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight, proj_bias, bias_table)


def _attention_block_runner(x, residual, ln_weight, ln_bias, eps, qkv_weight, qkv_bias, proj_weight, proj_bias,
                            bias_table, num_heads, window_size, shift_size, scale, out_dtype):
    """What :func:`_attention_block_op` runs for every call whose tensors have these shapes, strides,
    dtypes and devices: ``run(x, residual, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight,
    proj_bias, bias_table)``, the kernel's choice and launch computed once (a prepared call keeps it)."""
    win, shift = effective_window(tuple(x.shape[1:4]), window_size, shift_size)
    kernels = _triton_kernels(x.device.type)
    head_dim = x.shape[-1] // num_heads
    if _upcast_for_interpreter(kernels, qkv_weight) or _upcast_for_interpreter(kernels, x):
        f = (lambda t: None if t is None else t.float())

        def upcast(x, residual, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight, proj_bias, bias_table):
            out = kernels.attention_block_forward(
                f(x), f(residual), f(ln_weight), f(ln_bias), eps, f(qkv_weight), f(qkv_bias), f(proj_weight),
                f(proj_bias), bias_table, num_heads, list(win), list(shift), list(window_size), scale, torch.float32,
                block_default(win, head_dim))
            return out.to(out_dtype)
        return upcast
    # a measured table entry for this shape and card, else the measured rule (launch_defaults.py)
    variant = block_variant(x, win, num_heads, head_dim, qkv_weight.dtype) or block_default(win, head_dim)
    return kernels.attention_block_runner(x, residual, qkv_weight.dtype, bias_table, eps, num_heads, list(win),
                                          list(shift), list(window_size), scale, out_dtype, variant)


@_attention_block_op.register_fake
def _(x, residual, ln_weight, ln_bias, eps, qkv_weight, qkv_bias, proj_weight, proj_bias, bias_table, num_heads,
      window_size, shift_size, scale, out_dtype):
    return x.new_empty(x.shape, dtype=out_dtype)


@torch.library.custom_op("costformer::mlp_block", mutates_args=())
def _mlp_block_op(
    x: torch.Tensor, ln_weight: torch.Tensor, ln_bias: torch.Tensor, eps: float, fc1_weight: torch.Tensor,
    fc1_bias: torch.Tensor, fc2_weight: torch.Tensor, fc2_bias: torch.Tensor, product_dtype: torch.dtype,
    out_dtype: torch.dtype,
) -> torch.Tensor:
    """Fused ``x + fc2(gelu(fc1(LN(x))))``; x contiguous, the products in ``product_dtype`` (the
    weights, of any float dtype, rounded to it in the kernel)."""
    run = _mlp_block_runner(x, ln_weight, ln_bias, eps, fc1_weight, fc1_bias, fc2_weight, fc2_bias, product_dtype,
                            out_dtype)
    return run(x, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias)


def _mlp_block_runner(x, ln_weight, ln_bias, eps, fc1_weight, fc1_bias, fc2_weight, fc2_bias, product_dtype,
                      out_dtype):
    """What :func:`_mlp_block_op` runs for every call whose tensors have these shapes, dtypes and
    devices: ``run(x, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias)``."""
    kernels = _triton_kernels(x.device.type)
    if _interpreted_bf16(kernels, product_dtype, x, fc1_weight):
        def upcast(x, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias):
            out = kernels.mlp_block_forward(x.float(), ln_weight.float(), ln_bias.float(), eps, fc1_weight.float(),
                                            fc1_bias.float(), fc2_weight.float(), fc2_bias.float(), torch.float32)
            return out.to(out_dtype)
        return upcast
    return kernels.mlp_block_runner(x, fc1_weight.shape[0], product_dtype, eps, out_dtype)


def _interpreted_bf16(kernels, product_dtype: torch.dtype, *tensors) -> bool:
    """Whether Triton's interpreter would meet bf16 here (products or tensors): then the kernel runs in
    fp32 (:func:`~costformer.ops.window_attention._upcast_for_interpreter`)."""
    return ((product_dtype == torch.bfloat16 and kernels.is_interpreted())
            or any(_upcast_for_interpreter(kernels, t) for t in tensors))


@_mlp_block_op.register_fake
def _(x, ln_weight, ln_bias, eps, fc1_weight, fc1_bias, fc2_weight, fc2_bias, product_dtype, out_dtype):
    return x.new_empty(x.shape, dtype=out_dtype)


@torch.library.custom_op("costformer::mlp_block_backward", mutates_args=())
def _mlp_block_backward_op(
    dy: torch.Tensor, x: torch.Tensor, ln_weight: torch.Tensor, ln_bias: torch.Tensor, eps: float,
    fc1_weight: torch.Tensor, fc1_bias: torch.Tensor, fc2_weight: torch.Tensor, product_dtype: torch.dtype,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradients of :func:`_mlp_block_op` from x and dy alone (LN, fc1 and GELU recomputed): ``(dx``
    in x's shape and dtype, ``sums`` fp32: dfc1_weight, dfc2_weight, dfc1_bias, dfc2_bias, dln_weight,
    dln_bias one after the other``)``; deterministic (program partials summed by one reduction)."""
    kernels = _triton_kernels(x.device.type)
    dy, x = dy.contiguous(), x.contiguous()
    params = (ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight)
    if _interpreted_bf16(kernels, product_dtype, x, dy, fc1_weight):
        dx, sums = kernels.mlp_block_backward(dy.float(), x.float(), *(t.float() for t in params[:2]), eps,
                                              *(t.float() for t in params[2:]))
        return dx.to(x.dtype), sums
    return kernels.mlp_block_backward(dy, x, ln_weight, ln_bias, eps, fc1_weight, fc1_bias, fc2_weight,
                                      product_dtype=product_dtype)


@_mlp_block_backward_op.register_fake
def _(dy, x, ln_weight, ln_bias, eps, fc1_weight, fc1_bias, fc2_weight, product_dtype):
    hid, c = fc1_weight.shape
    return x.new_empty(x.shape), x.new_empty((2 * hid * c + hid + 3 * c,), dtype=torch.float32)


def _grads_from_sums(sums: torch.Tensor, layout) -> list:
    """The parameters' gradients that a fused backward lays out one after the other in ``sums``:
    views shaped as ``layout``'s ``(shape, dtype)`` pairs, cast where the dtype is not fp32."""
    grads, at = [], 0
    for shape, dtype in layout:
        n = math.prod(shape)
        grads.append(sums[at:at + n].view(shape).to(dtype))
        at += n
    return grads


def _mlp_block_setup_context(ctx, inputs, output):
    x, ln_weight, ln_bias, eps, fc1_weight, fc1_bias, fc2_weight, fc2_bias, product_dtype, _ = inputs
    ctx.save_for_backward(x, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight)
    ctx.eps, ctx.product_dtype = eps, product_dtype
    ctx.layout = [(t.shape, t.dtype) for t in (fc1_weight, fc2_weight, fc1_bias, fc2_bias, ln_weight, ln_bias)]


def _mlp_block_backward(ctx, dy):
    x, *params = ctx.saved_tensors
    dx, sums = call_op(_mlp_block_backward_op, dy, x, params[0], params[1], ctx.eps, *params[2:], ctx.product_dtype)
    dw1, dw2, db1, db2, dlnw, dlnb = _grads_from_sums(sums, ctx.layout)
    return dx, dlnw, dlnb, None, dw1, db1, dw2, db2, None, None


_mlp_block_op.register_autograd(_mlp_block_backward, setup_context=_mlp_block_setup_context)


def attention_block(x: torch.Tensor, residual: Optional[torch.Tensor], ln_weight, ln_bias, eps: float,
                    qkv_weight, qkv_bias, proj_weight, proj_bias, bias_table, num_heads: int,
                    window_size: Sequence[int], shift_size: Sequence[int] = (0, 0, 0),
                    scale: Optional[float] = None) -> torch.Tensor:
    """``[B, D, H, W, C]`` → ``[residual +] proj(window_attention(qkv(LN(x))))``; fused where it can
    be (module docstring), else the reference composition. ``qkv_bias`` may be None. The decision
    is kept per input signature (:mod:`~costformer.ops.prepared`)."""
    scalars = _attention_scalars(eps, num_heads, window_size, shift_size, scale)
    return prepared.run("attention_block", (x, residual, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight,
                                            proj_bias, bias_table), scalars, _prepare_attention_block)


def _attention_scalars(eps, num_heads, window_size, shift_size, scale) -> tuple:
    """:func:`attention_block`'s scalars, as its signature holds them."""
    return eps, num_heads, _triple(window_size, "window_size"), _triple(shift_size, "shift_size"), scale


def _prepare_attention_block(x, residual, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight, proj_bias,
                             bias_table, eps, num_heads, window_size, shift_size, scale):
    """:func:`attention_block`'s decision for these inputs: a call of its tensors."""
    c = x.shape[-1]
    tensors = (residual, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight, proj_bias, bias_table)
    reason = _fused_blocks_reason(x, *tensors)
    if reason is None and (ln_weight is None or ln_bias is None):
        reason = "LayerNorm without affine parameters"
    if reason is None and x.dim() == 5:
        _check_attention_inputs(x, x, x, bias_table, num_heads, window_size)  # the reference's errors
        reason = _shapes_reason(("ln_weight", ln_weight, (c,)), ("ln_bias", ln_bias, (c,)),
                                ("qkv_weight", qkv_weight, (3 * c, c)), ("qkv_bias", qkv_bias, (3 * c,)),
                                ("proj_weight", proj_weight, (c, c)), ("proj_bias", proj_bias, (c,)))
    if reason is None:
        reason = _triton_can_run(x, x, x, bias_table, num_heads, window_size, shift_size)
    if reason is not None:
        return lambda x, residual, *params: attention_block_reference(
            x, residual, *params[:2], eps, *params[2:], num_heads, window_size, shift_size, scale)
    if residual is not None and residual.shape != x.shape:
        raise ValueError(f"residual {tuple(residual.shape)} and x {tuple(x.shape)} differ")
    dt = _compute_dtype(x)
    out_dtype = dt if residual is None or residual.dtype == dt else torch.promote_types(residual.dtype, dt)
    scale = (c // num_heads) ** -0.5 if scale is None else float(scale)
    eps, num_heads, window, shift = float(eps), int(num_heads), list(window_size), list(shift_size)
    known_plain = _known_plain(x, residual, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight, proj_bias, bias_table)
    copy_x, copy_res = x.stride(-1) != 1, residual is not None and residual.stride(-1) != 1

    runner = []  # the op's runner, kept at the first plain call (the signature fixes what it depends on)

    def fused(x, residual, ln_weight, ln_bias, qkv_weight, qkv_bias, proj_weight, proj_bias, bias_table):
        if qkv_bias is None:
            qkv_bias = qkv_weight.new_zeros(3 * c)
        x = x.contiguous() if copy_x else x
        residual = residual.contiguous() if copy_res else residual
        tensors = (x, residual, ln_weight, ln_bias, _weight_as(qkv_weight, dt), _weight_as(qkv_bias, dt),
                   _weight_as(proj_weight, dt), _weight_as(proj_bias, dt), bias_table)
        return call_kept(_attention_block_op, runner, _attention_block_runner, known_plain, tensors,
                         (*tensors[:4], eps, *tensors[4:], num_heads, window, shift, scale, out_dtype))
    return fused


def call_kept(op, runner: list, make_runner, known_plain: bool, tensors: tuple, args: tuple):
    """A prepared call's ``op(*args)``. Where the call is plain (``known_plain``: the signature says every
    tensor is plain and no gradient is recorded) and nothing observes it (:func:`~costformer.ops.eager.quiet`),
    through the op's runner: ``make_runner(*args)`` builds it at the first such call into ``runner`` (the
    prepared call's own list), and it runs ``tensors``, the op's tensor arguments; what it computed once (the
    kernel's choice, its grid and constants) depends only on what the signature fixes. Otherwise through
    :func:`~costformer.ops.eager.call_known_plain` or :func:`~costformer.ops.eager.call`."""
    if known_plain and quiet(op):
        if not runner:
            runner.append(make_runner(*args))
        return runner[0](*tensors)
    return (eager.call_known_plain if known_plain else eager.call)(op, *args)


def _known_plain(*tensors) -> bool:
    """Whether a prepared call may call its op through :func:`~costformer.ops.eager.call_known_plain`
    (every tensor plain and no gradient recorded: the signature fixes both), else
    :func:`~costformer.ops.eager.call` (``call_op``; always under ``torch.compile`` or tracing, where
    nothing is kept and the op must be seen)."""
    if torch.compiler.is_compiling() or torch.jit.is_tracing():
        return False
    return all(map(plain_tensor, tensors)) and not _needs_grad(*tensors)


def mlp_block(x: torch.Tensor, ln_weight, ln_bias, eps: float, fc1_weight, fc1_bias, fc2_weight, fc2_bias) -> torch.Tensor:
    """``[..., C]`` → ``x + fc2(gelu(fc1(LN(x))))``; fused where it can be, else the reference. With a
    gradient to record, the fused forward and its fused backward where C x HID, padded, fits the
    backward's tile (``BWD_MAX_TILE`` in ``kernels/window_attention/common.py``: E <= 32 at ratio 4).
    The decision is kept per input signature (:mod:`~costformer.ops.prepared`)."""
    return prepared.run("mlp_block", (x, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias), (eps,),
                        _prepare_mlp_block)


def _prepare_mlp_block(x, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias, eps):
    """:func:`mlp_block`'s decision for these inputs: a call of its tensors."""
    tensors = (ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias)
    reason = _fused_blocks_reason(x, *tensors, trainable=True)
    if reason is None and any(t is None for t in tensors):
        reason = "missing LayerNorm affine parameters or linear biases"
    if reason is None:
        c, hid = x.shape[-1], fc1_weight.shape[0]
        reason = _shapes_reason(("ln_weight", ln_weight, (c,)), ("ln_bias", ln_bias, (c,)),
                                ("fc1_weight", fc1_weight, (hid, c)), ("fc1_bias", fc1_bias, (hid,)),
                                ("fc2_weight", fc2_weight, (c, hid)), ("fc2_bias", fc2_bias, (c,)))
    if reason is None and fc1_weight.shape[0] > MAX_FUSED_HIDDEN:
        reason = f"hidden size {fc1_weight.shape[0]} (> {MAX_FUSED_HIDDEN})"
    if reason is None and (x.dtype not in (torch.float32, torch.bfloat16, torch.float16)):
        reason = f"dtype {x.dtype}"
    if reason is None and not x.is_cuda and os.environ.get("TRITON_INTERPRET", "0") in ("", "0"):
        reason = "not CUDA and TRITON_INTERPRET is not set"
    if reason is None and _needs_grad(x, *tensors) and not _triton_kernels(x.device.type).bwd_fits(*fc1_weight.shape):
        reason = f"a gradient is needed and C x HID = {x.shape[-1]} x {fc1_weight.shape[0]} exceeds the fused backward"
    if reason is not None:
        return lambda x, *params: mlp_block_reference(x, *params[:2], eps, *params[2:])
    dt = _compute_dtype(x)
    out_dtype = x.dtype if x.dtype == dt else torch.promote_types(x.dtype, dt)
    eps = float(eps)
    known_plain = _known_plain(x, *tensors)
    copy_x = not x.is_contiguous()

    runner = []  # as in _prepare_attention_block

    def fused(x, ln_weight, ln_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias):
        tensors = (x.contiguous() if copy_x else x, ln_weight, ln_bias, _product_weight(fc1_weight, dt),
                   _product_weight(fc1_bias, dt), _product_weight(fc2_weight, dt), _product_weight(fc2_bias, dt))
        return call_kept(_mlp_block_op, runner, _mlp_block_runner, known_plain, tensors,
                         (*tensors[:3], eps, *tensors[3:], dt, out_dtype))
    return fused


# ----------------------------------------------------------------------------------------------
# The plug-ins' embeddings and re-embeddings with their LayerNorms (RDACT: eq. 5 patch embedding +
# LN, LN + REC; RRT: 1x1 embedding + LN, LN + RER, eq. 18's residual): one kernel each at inference.


def embed_norm_reference(x, weight, bias, ln_weight, ln_bias, eps):
    """``[B, P, K]`` → ``LN(x Wᵀ + b)`` ``[B, P, N]``."""
    return layer_norm(F.linear(x, weight, bias), ln_weight, ln_bias, eps)


def norm_head_reference(x, ln_weight, ln_bias, eps, weight, bias, residual=None):
    """``[B, P, K]`` → ``[residual +] LN(x) Wᵀ + b`` ``[B, P, N]``."""
    y = F.linear(layer_norm(x, ln_weight, ln_bias, eps), weight, bias)
    return y if residual is None else residual + y


@torch.library.custom_op("costformer::embed_norm", mutates_args=())
def _embed_norm_op(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, ln_weight: torch.Tensor,
                   ln_bias: torch.Tensor, eps: float, out_dtype: torch.dtype) -> torch.Tensor:
    """Fused ``LN(x Wᵀ + b)``: ``[B, P, K]`` (any strides) → contiguous ``[B, P, N]``."""
    return _embed_norm_runner(x, weight, bias, ln_weight, ln_bias, eps, out_dtype)(x, weight, bias, ln_weight, ln_bias)


def _embed_norm_runner(x, weight, bias, ln_weight, ln_bias, eps, out_dtype):
    """What :func:`_embed_norm_op` runs for every call whose tensors have these shapes, strides, dtypes and
    devices: ``run(x, weight, bias, ln_weight, ln_bias)``."""
    kernels = _triton_kernels(x.device.type)
    up = _upcast_for_interpreter(kernels, weight) or _upcast_for_interpreter(kernels, x)
    b, p, _ = x.shape
    shape, device = (b, p, weight.shape[0]), x.device
    if up:
        def upcast(x, weight, bias, ln_weight, ln_bias):
            out = torch.empty(shape, dtype=torch.float32, device=device)
            kernels.linear_norm_forward(x.float(), p, x.stride(), out, out.stride(), weight.float(), bias.float(),
                                        ln_weight.float(), ln_bias.float(), eps, norm_input=False)
            return out.to(out_dtype)
        return upcast
    launch = kernels.linear_norm_runner(x, p, x.stride(), torch.empty(shape, device="meta").stride(),
                                        tuple(weight.shape), weight.dtype, eps, False, False)

    def run(x, weight, bias, ln_weight, ln_bias):
        out = torch.empty(shape, dtype=out_dtype, device=device)
        launch(x, out, weight, bias, ln_weight, ln_bias, None)
        return out
    return run


@_embed_norm_op.register_fake
def _(x, weight, bias, ln_weight, ln_bias, eps, out_dtype):
    return x.new_empty((x.shape[0], x.shape[1], weight.shape[0]), dtype=out_dtype)


def _float(t: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
    return None if t is None else t.float()


def _like_residual(residual: torch.Tensor, dtype) -> torch.Tensor:
    """An output with the residual's strides where they are dense and do not overlap (RRT's transposed
    tokens), else contiguous: an expanded (stride-0) residual must not give an aliased output."""
    return torch.empty_like(residual, dtype=dtype)


@torch.library.custom_op("costformer::norm_head", mutates_args=())
def _norm_head_op(x: torch.Tensor, ln_weight: Optional[torch.Tensor], ln_bias: Optional[torch.Tensor], eps: float,
                  weight: torch.Tensor, bias: torch.Tensor, residual: Optional[torch.Tensor], product_dtype: torch.dtype,
                  out_dtype: torch.dtype) -> torch.Tensor:
    """Fused ``[residual +] LN(x) Wᵀ + b``: ``[B, P, K]`` → ``[B, P, N]`` (the residual's strides, else
    contiguous); the product in ``product_dtype`` (the weight and bias, of any float dtype, rounded to it).
    ``ln_weight`` and ``ln_bias`` None: no LayerNorm, ``[residual +] x Wᵀ + b`` (:func:`linear`)."""
    run = _norm_head_runner(x, ln_weight, ln_bias, eps, weight, bias, residual, product_dtype, out_dtype)
    return run(x, ln_weight, ln_bias, weight, bias, residual)


def _norm_head_runner(x, ln_weight, ln_bias, eps, weight, bias, residual, product_dtype, out_dtype):
    """What :func:`_norm_head_op` runs for every call whose tensors have these shapes, strides, dtypes and
    devices: ``run(x, ln_weight, ln_bias, weight, bias, residual)``."""
    kernels = _triton_kernels(x.device.type)
    up = _interpreted_bf16(kernels, product_dtype, weight, x)
    b, p, _ = x.shape
    shape, device = (b, p, weight.shape[0]), x.device

    def output(residual, dtype):
        return _like_residual(residual, dtype) if residual is not None else torch.empty(shape, dtype=dtype,
                                                                                     device=device)
    out_strides = (torch.empty_like(residual, dtype=out_dtype, device="meta") if residual is not None
                   else torch.empty(shape, device="meta")).stride()
    copy_res = residual is not None and residual.stride() != out_strides  # the kernel reads it with the output's

    if up:
        def upcast(x, ln_weight, ln_bias, weight, bias, residual):
            out = output(residual, torch.float32)
            res = None if residual is None else (residual.contiguous() if copy_res else residual).float()
            kernels.linear_norm_forward(x.float(), p, x.stride(), out, out.stride(), weight.float(), bias.float(),
                                        _float(ln_weight), _float(ln_bias), eps, norm_input=True, residual=res)
            return out.to(out_dtype)
        return upcast
    launch = kernels.linear_norm_runner(x, p, x.stride(), out_strides, tuple(weight.shape), product_dtype, eps, True,
                                        residual is not None, layer_norm=ln_weight is not None)

    def run(x, ln_weight, ln_bias, weight, bias, residual):
        out = output(residual, out_dtype)
        launch(x, out, weight, bias, ln_weight, ln_bias, residual.contiguous() if copy_res else residual)
        return out
    return run


@_norm_head_op.register_fake
def _(x, ln_weight, ln_bias, eps, weight, bias, residual, product_dtype, out_dtype):
    if residual is not None:
        return _like_residual(residual, out_dtype)
    return x.new_empty((x.shape[0], x.shape[1], weight.shape[0]), dtype=out_dtype)


@torch.library.custom_op("costformer::norm_head_backward", mutates_args=())
def _norm_head_backward_op(dy: torch.Tensor, x: torch.Tensor, ln_weight: Optional[torch.Tensor],
                           ln_bias: Optional[torch.Tensor], eps: float, weight: torch.Tensor, product_dtype: torch.dtype
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradients of :func:`_norm_head_op` from x and dy alone (LN recomputed): ``(dx`` in x's shape and
    dtype, ``sums`` fp32 ``[N·K + N + 2·K]``: dW row-major, db, d ln_weight, d ln_bias (0 without a
    LayerNorm)``)``; deterministic (program partials summed by one reduction)."""
    kernels = _triton_kernels(x.device.type)
    k = x.shape[-1]
    xr, dyr = x.reshape(-1, k).contiguous(), dy.reshape(-1, weight.shape[0]).contiguous()
    if _interpreted_bf16(kernels, product_dtype, x, dy, weight):
        dx, sums = kernels.norm_linear_backward(dyr.float(), xr.float(), _float(ln_weight), _float(ln_bias), eps,
                                                weight.float())
        return dx.to(x.dtype).view(x.shape), sums
    dx, sums = kernels.norm_linear_backward(dyr, xr, ln_weight, ln_bias, eps, weight, product_dtype=product_dtype)
    return dx.view(x.shape), sums


@_norm_head_backward_op.register_fake
def _(dy, x, ln_weight, ln_bias, eps, weight, product_dtype):
    n, k = weight.shape
    return x.new_empty(x.shape), x.new_empty((n * k + n + 2 * k,), dtype=torch.float32)


def _norm_head_setup_context(ctx, inputs, output):
    x, ln_weight, ln_bias, eps, weight, bias, residual, product_dtype, _ = inputs
    ctx.save_for_backward(x, ln_weight, ln_bias, weight)
    ctx.eps, ctx.product_dtype = eps, product_dtype
    k = (x.shape[-1],)
    ctx.layout = [(weight.shape, weight.dtype), (bias.shape, bias.dtype)] + [
        (k, torch.float32) if t is None else (t.shape, t.dtype) for t in (ln_weight, ln_bias)]
    ctx.residual_dtype = None if residual is None else residual.dtype


def _norm_head_backward(ctx, dy):
    x, ln_weight, ln_bias, weight = ctx.saved_tensors
    dx, sums = call_op(_norm_head_backward_op, dy, x, ln_weight, ln_bias, ctx.eps, weight, ctx.product_dtype)
    dw, db, dlnw, dlnb = _grads_from_sums(sums, ctx.layout)
    if ln_weight is None:
        dlnw = dlnb = None
    dres = None if ctx.residual_dtype is None else dy.to(ctx.residual_dtype)
    return dx, dlnw, dlnb, None, dw, db, dres, None, None


_norm_head_op.register_autograd(_norm_head_backward, setup_context=_norm_head_setup_context)


MAX_FUSED_LINEAR = 128  # K and N of the embeddings (RDACT: G·ph·pw = 128 at G = 8)


def _linear_reason(x, weight, bias, ln_weight, ln_bias, *residual, norm_input: bool,
                   trainable: bool = False, layer_norm: bool = True) -> Optional[str]:
    tensors = (bias, ln_weight, ln_bias, *residual) if layer_norm else (bias, *residual)
    reason = _fused_blocks_reason(x, weight, *tensors, max_channels=MAX_FUSED_LINEAR, trainable=trainable)
    if reason is None and any(t is None for t in tensors):
        reason = "missing LayerNorm affine parameters or bias" if layer_norm else "no bias"
    if reason is None and x.dim() != 3:
        reason = f"x must be [B, P, K], got {tuple(x.shape)}"
    if reason is None:
        n, k = weight.shape[0], x.shape[-1]
        reason = _shapes_reason(("weight", weight, (n, k)), ("bias", bias, (n,)),
                                ("ln_weight", ln_weight, (k,) if norm_input else (n,)),
                                ("ln_bias", ln_bias, (k,) if norm_input else (n,)))
    return reason or _linear_kernel_reason(x, weight)


def _linear_kernel_reason(x, weight) -> Optional[str]:
    """The embedding kernels' own limits (shared by the token and the patch forms): the weight's
    sides, the dtype, a device the kernels run on."""
    if max(weight.shape) > MAX_FUSED_LINEAR:
        return f"weight {tuple(weight.shape)} (> {MAX_FUSED_LINEAR})"
    if x.dtype not in (torch.float32, torch.bfloat16, torch.float16):
        return f"dtype {x.dtype}"
    if not x.is_cuda and os.environ.get("TRITON_INTERPRET", "0") in ("", "0"):
        return "not CUDA and TRITON_INTERPRET is not set"
    return None


# RDACT's patch embedding and REC straight on the cost volume (eqs. 5, 6): the patches are index
# arithmetic in the kernel instead of a patch-major copy of the volume, and the head adds the cost.


def _patch_tokens(cost: torch.Tensor, patch: Sequence[int]) -> torch.Tensor:
    """``[B, G, D, H, W]`` (H, W multiples of the patch) → ``[B, D, H/ph, W/pw, G·ph·pw]`` (a copy)."""
    b, g, d, h, w = cost.shape
    ph, pw = patch
    x = cost.reshape(b, g, d, h // ph, ph, w // pw, pw).permute(0, 2, 3, 5, 1, 4, 6)
    return x.reshape(b, d, h // ph, w // pw, g * ph * pw)


def patch_embed_norm_reference(cost, weight, bias, ln_weight, ln_bias, eps, patch):
    """``[B, G, D, H, W]`` → tokens ``LN(patches · Wᵀ + b)`` ``[B, D, H/ph, W/pw, E]`` (eq. 5);
    ``weight`` ``[E, G·ph·pw]`` (the embedding convolution's, flattened)."""
    return embed_norm_reference(_patch_tokens(cost, patch), weight, bias, ln_weight, ln_bias, eps)


def patch_norm_head_reference(x, ln_weight, ln_bias, eps, weight, bias, cost, patch):
    """Tokens ``[B, D, H/ph, W/pw, E]`` → ``cost + REC(LN(x))`` ``[B, G, D, H, W]`` (eq. 6);
    ``weight`` ``[G·ph·pw, E]`` (the REC's transposed convolution, flattened and transposed)."""
    b, g, d, h, w = cost.shape
    ph, pw = patch
    y = norm_head_reference(x, ln_weight, ln_bias, eps, weight, bias)  # [B, D, h', w', G·ph·pw]
    y = y.reshape(b, d, h // ph, w // pw, g, ph, pw).permute(0, 4, 1, 2, 5, 3, 6).reshape(b, g, d, h, w)
    return cost + y


@torch.library.custom_op("costformer::patch_embed_norm", mutates_args=())
def _patch_embed_norm_op(cost: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, ln_weight: torch.Tensor,
                         ln_bias: torch.Tensor, eps: float, patch: list[int], out_dtype: torch.dtype) -> torch.Tensor:
    """Fused eq. 5 on ``[B, G, D, H, W]`` (any strides) → contiguous ``[B, D, H/ph, W/pw, E]``."""
    run = _patch_embed_norm_runner(cost, weight, bias, ln_weight, ln_bias, eps, patch, out_dtype)
    return run(cost, weight, bias, ln_weight, ln_bias)


def _patch_embed_norm_runner(cost, weight, bias, ln_weight, ln_bias, eps, patch, out_dtype):
    """What :func:`_patch_embed_norm_op` runs for every call whose tensors have these shapes, strides,
    dtypes and devices: ``run(cost, weight, bias, ln_weight, ln_bias)``."""
    kernels = _triton_kernels(cost.device.type)
    up = _upcast_for_interpreter(kernels, weight) or _upcast_for_interpreter(kernels, cost)
    b, g, d, h, w = cost.shape
    ph, pw = patch
    shape, device = (b, d, h // ph, w // pw, weight.shape[0]), cost.device
    if up:
        def upcast(cost, weight, bias, ln_weight, ln_bias):
            out, c = torch.empty(shape, dtype=torch.float32, device=device), cost.float()
            kernels.patch_linear_norm_forward(c, out, c, (ph, pw), weight.float(), bias.float(), ln_weight.float(),
                                              ln_bias.float(), eps, norm_input=False)
            return out.to(out_dtype)
        return upcast
    launch = kernels.patch_linear_norm_runner(cost, torch.empty(shape, device="meta"), cost, (ph, pw),
                                              tuple(weight.shape), weight.dtype, eps, False, device)

    def run(cost, weight, bias, ln_weight, ln_bias):
        out = torch.empty(shape, dtype=out_dtype, device=device)
        launch(cost, out, cost, weight, bias, ln_weight, ln_bias)
        return out
    return run


@_patch_embed_norm_op.register_fake
def _(cost, weight, bias, ln_weight, ln_bias, eps, patch, out_dtype):
    b, g, d, h, w = cost.shape
    return cost.new_empty((b, d, h // patch[0], w // patch[1], weight.shape[0]), dtype=out_dtype)


@torch.library.custom_op("costformer::patch_norm_head", mutates_args=())
def _patch_norm_head_op(x: torch.Tensor, ln_weight: torch.Tensor, ln_bias: torch.Tensor, eps: float,
                        weight: torch.Tensor, bias: torch.Tensor, cost: torch.Tensor, patch: list[int],
                        out_dtype: torch.dtype) -> torch.Tensor:
    """Fused eq. 6: tokens ``[B, D, H/ph, W/pw, E]`` → contiguous ``cost + REC(LN(x))`` ``[B, G, D, H, W]``."""
    run = _patch_norm_head_runner(x, ln_weight, ln_bias, eps, weight, bias, cost, patch, out_dtype)
    return run(x, ln_weight, ln_bias, weight, bias, cost)


def _patch_norm_head_runner(x, ln_weight, ln_bias, eps, weight, bias, cost, patch, out_dtype):
    """What :func:`_patch_norm_head_op` runs for every call whose tensors have these shapes, strides,
    dtypes and devices: ``run(x, ln_weight, ln_bias, weight, bias, cost)``."""
    kernels = _triton_kernels(x.device.type)
    up = _upcast_for_interpreter(kernels, weight) or _upcast_for_interpreter(kernels, x)
    shape, device, patch = cost.shape, cost.device, tuple(patch)
    if up:
        def upcast(x, ln_weight, ln_bias, weight, bias, cost):
            out = torch.empty(shape, dtype=torch.float32, device=device)
            kernels.patch_linear_norm_forward(x.contiguous().float(), out, cost.contiguous().float(), patch,
                                              weight.float(), bias.float(), ln_weight.float(), ln_bias.float(), eps,
                                              norm_input=True)
            return out.to(out_dtype)
        return upcast
    meta = torch.empty(shape, device="meta")  # the output's and the contiguous cost's strides
    launch = kernels.patch_linear_norm_runner(torch.empty(x.shape, device="meta"), meta, meta, patch,
                                              tuple(weight.shape), weight.dtype, eps, True, device)

    def run(x, ln_weight, ln_bias, weight, bias, cost):
        out = torch.empty(shape, dtype=out_dtype, device=device)
        launch(x.contiguous(), out, cost.contiguous(), weight, bias, ln_weight, ln_bias)
        return out
    return run


@_patch_norm_head_op.register_fake
def _(x, ln_weight, ln_bias, eps, weight, bias, cost, patch, out_dtype):
    return cost.new_empty(cost.shape, dtype=out_dtype)


def _patch_reason(cost, patch, weight, bias, ln_weight, ln_bias, k_tokens, *others) -> Optional[str]:
    """Why the fused patch ops cannot run (``None``: they can): the checks of :func:`_linear_reason`
    on the token view, a 5-D cost whose H and W are multiples of the patch, ``weight`` of the
    right shape (``k_tokens`` its K), and the fused linear's size limit."""
    if cost.dim() != 5 or len(patch) != 2:
        return f"cost must be [B, G, D, H, W] with a 2-D patch, got {tuple(cost.shape)}, {tuple(patch)}"
    b, g, d, h, w = cost.shape
    if h % patch[0] or w % patch[1]:
        return f"H x W {h} x {w} not multiples of the patch {tuple(patch)} (the padded path)"
    if any(v < 1 or v & (v - 1) for v in (g, patch[0], patch[1])) or g * patch[0] * patch[1] < 16:
        return (f"G {g} and the patch {tuple(patch)} must be powers of two with G·ph·pw >= 16 (the kernel's "
                "[G, ph, pw] tile is the product's unpadded K)")
    # the volume's last axis is W, not channels: the channel limit applies to the weight (below)
    reason = _fused_blocks_reason(cost, weight, bias, ln_weight, ln_bias, *others, max_channels=cost.shape[-1])
    if reason is None and any(t is None for t in (bias, ln_weight, ln_bias)):
        reason = "missing LayerNorm affine parameters or bias"
    if reason is None and (weight.dim() != 2 or k_tokens not in weight.shape):
        reason = f"weight {tuple(weight.shape)} does not match G·ph·pw = {g * patch[0] * patch[1]}"
    return reason or _linear_kernel_reason(cost, weight)


def patch_embed_norm(cost: torch.Tensor, weight, bias, ln_weight, ln_bias, eps: float, patch,
                     site: Optional[prepared.Site] = None) -> torch.Tensor:
    """``[B, G, D, H, W]`` → ``LN(patches · Wᵀ + b)`` ``[B, D, H/ph, W/pw, E]`` (eq. 5; ``weight``
    ``[E, G·ph·pw]``): one fused kernel reading the volume in place where it can be, else the reference.
    The decision is kept per input signature (:mod:`~costformer.ops.prepared`), and in ``site``."""
    return prepared.run("patch_embed_norm", (cost, weight, bias, ln_weight, ln_bias), (eps, tuple(int(p) for p in patch)),
                        _prepare_patch_embed_norm, site)


def _prepare_patch_embed_norm(cost, weight, bias, ln_weight, ln_bias, eps, patch):
    """:func:`patch_embed_norm`'s decision for these inputs: a call of its tensors."""
    patch = list(patch)
    g = cost.shape[1] if cost.dim() == 5 else 0
    k = g * patch[0] * patch[1] if len(patch) == 2 else 0
    if (_patch_reason(cost, patch, weight, bias, ln_weight, ln_bias, k) is not None
            or tuple(weight.shape)[1:] != (k,) or tuple(ln_weight.shape) != (weight.shape[0],)
            or tuple(bias.shape) != (weight.shape[0],) or tuple(ln_bias.shape) != (weight.shape[0],)):
        return lambda cost, *params: patch_embed_norm_reference(cost, *params, eps, patch)
    dt = _compute_dtype(cost)
    out_dtype = torch.float32 if torch.is_autocast_enabled(cost.device.type) else cost.dtype
    eps = float(eps)
    known_plain = _known_plain(cost, weight, bias, ln_weight, ln_bias)
    runner = []  # as in _prepare_attention_block

    def fused(cost, weight, bias, ln_weight, ln_bias):
        tensors = (cost, _weight_as(weight, dt), _weight_as(bias, dt), ln_weight, ln_bias)
        return call_kept(_patch_embed_norm_op, runner, _patch_embed_norm_runner, known_plain, tensors,
                         (*tensors, eps, patch, out_dtype))
    return fused


def patch_norm_head(x: torch.Tensor, ln_weight, ln_bias, eps: float, weight, bias, cost: torch.Tensor,
                    patch, site: Optional[prepared.Site] = None) -> torch.Tensor:
    """Tokens ``[B, D, H/ph, W/pw, E]`` → ``cost + REC(LN(x))`` ``[B, G, D, H, W]`` (eq. 6; ``weight``
    ``[G·ph·pw, E]``): one fused kernel writing the volume where it can be, else the reference.
    The decision is kept per input signature (:mod:`~costformer.ops.prepared`), and in ``site``."""
    return prepared.run("patch_norm_head", (x, ln_weight, ln_bias, weight, bias, cost),
                        (eps, tuple(int(p) for p in patch)), _prepare_patch_norm_head, site)


def _prepare_patch_norm_head(x, ln_weight, ln_bias, weight, bias, cost, eps, patch):
    """:func:`patch_norm_head`'s decision for these inputs: a call of its tensors."""
    patch = list(patch)
    g = cost.shape[1] if cost.dim() == 5 else 0
    k = g * patch[0] * patch[1] if len(patch) == 2 else 0
    e = x.shape[-1]
    b, d, h, w = (cost.shape[0], cost.shape[2], cost.shape[3], cost.shape[4]) if cost.dim() == 5 else (0, 0, 0, 0)
    if (_patch_reason(cost, patch, weight, bias, ln_weight, ln_bias, k, x) is not None
            or tuple(weight.shape) != (k, e) or tuple(bias.shape) != (k,)
            or tuple(ln_weight.shape) != (e,) or tuple(ln_bias.shape) != (e,)
            or tuple(x.shape) != (b, d, h // max(patch[0], 1), w // max(patch[1], 1), e) or e > MAX_FUSED_LINEAR):
        return lambda x, ln_weight, ln_bias, weight, bias, cost: patch_norm_head_reference(
            x, ln_weight, ln_bias, eps, weight, bias, cost, patch)
    dt = _compute_dtype(x)
    out_dtype = dt if cost.dtype == dt else torch.promote_types(cost.dtype, dt)
    eps = float(eps)
    known_plain = _known_plain(x, ln_weight, ln_bias, weight, bias, cost)
    runner = []  # as in _prepare_attention_block

    def fused(x, ln_weight, ln_bias, weight, bias, cost):
        tensors = (x, ln_weight, ln_bias, _weight_as(weight, dt), _weight_as(bias, dt), cost)
        return call_kept(_patch_norm_head_op, runner, _patch_norm_head_runner, known_plain, tensors,
                         (*tensors[:3], eps, *tensors[3:], patch, out_dtype))
    return fused


def embed_norm(x: torch.Tensor, weight, bias, ln_weight, ln_bias, eps: float,
               site: Optional[prepared.Site] = None) -> torch.Tensor:
    """``[B, P, K]`` → ``LN(x Wᵀ + b)`` ``[B, P, N]``; one fused kernel where it can be, else the reference.
    The decision is kept per input signature (:mod:`~costformer.ops.prepared`), and in ``site``."""
    return prepared.run("embed_norm", (x, weight, bias, ln_weight, ln_bias), (eps,), _prepare_embed_norm, site)


def _prepare_embed_norm(x, weight, bias, ln_weight, ln_bias, eps):
    """:func:`embed_norm`'s decision for these inputs: a call of its tensors."""
    if _linear_reason(x, weight, bias, ln_weight, ln_bias, norm_input=False) is not None:
        return lambda x, *params: embed_norm_reference(x, *params, eps)
    dt = _compute_dtype(x)
    out_dtype = torch.float32 if torch.is_autocast_enabled(x.device.type) else x.dtype  # layer_norm autocasts to fp32
    eps = float(eps)
    known_plain = _known_plain(x, weight, bias, ln_weight, ln_bias)
    runner = []  # as in _prepare_attention_block

    def fused(x, weight, bias, ln_weight, ln_bias):
        tensors = (x, _weight_as(weight, dt), _weight_as(bias, dt), ln_weight, ln_bias)
        return call_kept(_embed_norm_op, runner, _embed_norm_runner, known_plain, tensors, (*tensors, eps, out_dtype))
    return fused


def norm_head(x: torch.Tensor, ln_weight, ln_bias, eps: float, weight, bias, residual=None,
              site: Optional[prepared.Site] = None) -> torch.Tensor:
    """``[B, P, K]`` → ``[residual +] LN(x) Wᵀ + b`` ``[B, P, N]``; fused where it can be, else the
    reference. With a gradient to record, the fused forward and its fused backward where N x K,
    padded, fits the backward's tile (``BWD_MAX_TILE``: the qkv projections up to E = 32).
    The decision is kept per input signature (:mod:`~costformer.ops.prepared`), and in ``site``."""
    return prepared.run("norm_head", (x, ln_weight, ln_bias, weight, bias, residual), (eps,), _prepare_norm_head,
                        site)


def _prepare_norm_head(x, ln_weight, ln_bias, weight, bias, residual, eps):
    """:func:`norm_head`'s decision for these inputs: a call of its tensors."""
    return _prepare_norm_linear(x, ln_weight, ln_bias, weight, bias, residual, eps, layer_norm=True)


def linear_reference(x, weight, bias, residual=None):
    """``[..., K]`` → ``[residual +] x Wᵀ + b`` ``[..., N]``: the attention's output projection with its
    residual (eqs. 13, 17)."""
    y = F.linear(x, weight, bias)
    return y if residual is None else residual + y


def linear(x: torch.Tensor, weight, bias, residual=None, site: Optional[prepared.Site] = None) -> torch.Tensor:
    """``[B, P, K]`` → ``[residual +] x Wᵀ + b`` ``[B, P, N]``: :func:`norm_head`'s op without its
    LayerNorm where it can be fused, forward and backward (in training the attention's output projection
    and residual add are then two kernels and a sum, where the composition ran five launches in fp32 and
    ten under bf16 autocast: the matmuls, the bias sum, the add and the casts), else the reference. The
    decision is kept per input signature (:mod:`~costformer.ops.prepared`), and in ``site``."""
    return prepared.run("linear", (x, weight, bias, residual), (), _prepare_linear, site)


def _prepare_linear(x, weight, bias, residual):
    """:func:`linear`'s decision for these inputs: a call of its tensors."""
    call = _prepare_norm_linear(x, None, None, weight, bias, residual, 0.0, layer_norm=False)
    return lambda x, weight, bias, residual: call(x, None, None, weight, bias, residual)


def _prepare_norm_linear(x, ln_weight, ln_bias, weight, bias, residual, eps, layer_norm: bool):
    """The decision of :func:`norm_head` (``layer_norm``) or :func:`linear` for these inputs: a call of
    ``(x, ln_weight, ln_bias, weight, bias, residual)`` (the LayerNorm's None for :func:`linear`)."""
    others = () if residual is None else (residual,)
    reason = _linear_reason(x, weight, bias, ln_weight, ln_bias, *others, norm_input=True, trainable=True,
                            layer_norm=layer_norm)
    if (reason is None and _needs_grad(x, weight, bias, ln_weight, ln_bias, *others)
            and not _triton_kernels(x.device.type).bwd_fits(*weight.shape)):
        reason = f"a gradient is needed and N x K = {weight.shape[0]} x {x.shape[-1]} exceeds the fused backward"
    if reason is not None:
        if not layer_norm:
            return lambda x, ln_weight, ln_bias, weight, bias, residual: linear_reference(x, weight, bias, residual)
        return lambda x, ln_weight, ln_bias, weight, bias, residual: norm_head_reference(
            x, ln_weight, ln_bias, eps, weight, bias, residual)
    if residual is not None and residual.shape != (x.shape[0], x.shape[1], weight.shape[0]):
        raise ValueError(f"residual {tuple(residual.shape)} does not match the output {(x.shape[0], x.shape[1], weight.shape[0])}")
    dt = _compute_dtype(x)
    out_dtype = dt if residual is None or residual.dtype == dt else torch.promote_types(residual.dtype, dt)
    eps = float(eps)
    known_plain = _known_plain(x, ln_weight, ln_bias, weight, bias, residual)
    runner = []  # as in _prepare_attention_block

    def fused(x, ln_weight, ln_bias, weight, bias, residual):
        tensors = (x, ln_weight, ln_bias, _product_weight(weight, dt), _product_weight(bias, dt), residual)
        return call_kept(_norm_head_op, runner, _norm_head_runner, known_plain, tensors,
                         (*tensors[:3], eps, *tensors[3:], dt, out_dtype))
    return fused


# ----------------------------------------------------------------------------------------------
# A transformer layer as its sub-layer ops: DATL / DASTL (DA-MSA2, DA-MSA1 and the MLP; eqs. 12–15)
# and the RRT's RT / RST (MSA and the MLP; eq. 17), each an attention_block or mlp_block above.


class AttentionParams(NamedTuple):
    """One window attention with its LayerNorm (an :func:`attention_block`'s parameters)."""
    ln_weight: torch.Tensor
    ln_bias: torch.Tensor
    eps: float
    qkv_weight: torch.Tensor
    qkv_bias: Optional[torch.Tensor]
    proj_weight: torch.Tensor
    proj_bias: torch.Tensor
    bias_table: torch.Tensor
    num_heads: int
    window_size: tuple
    scale: Optional[float] = None


class MlpParams(NamedTuple):
    """An :func:`mlp_block`'s parameters."""
    ln_weight: torch.Tensor
    ln_bias: torch.Tensor
    eps: float
    fc1_weight: torch.Tensor
    fc1_bias: torch.Tensor
    fc2_weight: torch.Tensor
    fc2_bias: torch.Tensor


def transformer_layer_reference(x, depth: Optional[AttentionParams], attn: AttentionParams, mlp: MlpParams,
                                shift_size=(0, 0, 0)) -> torch.Tensor:
    """``[B, D, H, W, C]`` → ``[B, D, H, W, C]``: ``y = DA-MSA2(LN(x))`` (``depth``, shifted by
    ``(shift_size[0], 0, 0)``) or ``y = x`` (``depth`` None); ``x̂ = x + MSA(LN(y))``; then
    ``x̂ + MLP(LN(x̂))`` (eqs. 12–15, 17)."""
    return _layer_composition(x, depth, attn, mlp, _triple(shift_size, "shift_size"), attention_block_reference,
                              mlp_block_reference)


def _layer_composition(x, depth, attn, mlp, shift_size, attention, mlp_fn) -> torch.Tensor:
    """The layer as its sub-layers: ``attention`` / ``mlp_fn`` the references or the (fused) ops."""
    y = x
    if depth is not None:
        y = attention(x, None, *depth[:8], depth.num_heads, depth.window_size, (shift_size[0], 0, 0), depth.scale)
    return mlp_fn(attention(y, x, *attn[:8], attn.num_heads, attn.window_size, shift_size, attn.scale), *mlp)


def transformer_layer(x: torch.Tensor, depth: Optional[AttentionParams], attn: AttentionParams, mlp: MlpParams,
                      shift_size: Sequence[int] = (0, 0, 0), site: Optional[prepared.Site] = None) -> torch.Tensor:
    """A transformer layer ``[B, D, H, W, C]`` → ``[B, D, H, W, C]``: DATL / DASTL with ``depth``
    (DA-MSA2's parameters; eqs. 12–15), the RRT's RT / RST without (eq. 17); shifted by
    ``shift_size``. Its sub-layer ops (:func:`attention_block`, :func:`mlp_block`), each one fused
    kernel where it can be. With ``site`` (the layer's own, :class:`~costformer.ops.prepared.Site`),
    the sub-layers' kept calls are kept there under a guard of the layer's inputs, and a later call
    like it runs them without their signatures. (One kernel for the whole layer, DA-MSA2's depth
    windows inside DA-MSA1's, was measured no faster graphed on an H100 and an H200: 128-180
    registers against the row-wise block's 80-116, the two attentions of a tile one after the other
    in one program. Op by op it was faster, 33.6 ms a CostFormer forward against 35.8-38.6 for the
    sub-layer ops on an H100, by its fewer launches: the host bounds an ungraphed forward,
    ``docs/performance.md``.)"""
    shift_size = _triple(shift_size, "shift_size")
    if site is None:
        return _layer_composition(x, depth, attn, mlp, shift_size, attention_block, mlp_block)
    d = _attention_tensors(depth) if depth is not None else ()
    a = _attention_tensors(attn)
    m = (mlp.ln_weight, mlp.ln_bias, mlp.fc1_weight, mlp.fc1_bias, mlp.fc2_weight, mlp.fc2_bias)
    tensors = (x, *d, *a, *m)
    scalars = (_attention_scalars(depth.eps, depth.num_heads, depth.window_size, (shift_size[0], 0, 0), depth.scale)
               if depth is not None else None,
               _attention_scalars(attn.eps, attn.num_heads, attn.window_size, shift_size, attn.scale), mlp.eps)
    calls = site.find(tensors, scalars)
    if calls is not None:  # what the sub-layers' signatures would read is what the guard checked
        depth_call, attn_call, mlp_call = calls
        y = depth_call(x, None, *d) if depth_call is not None else x
        return mlp_call(attn_call(y, x, *a), *m)
    depth_call, y = None, x  # each sub-layer's call as its signature finds it, then kept in the site
    if depth is not None:
        depth_call = prepared.lookup("attention_block", (x, None, *d), scalars[0], _prepare_attention_block)
        y = depth_call(x, None, *d)
    attn_call = prepared.lookup("attention_block", (y, x, *a), scalars[1], _prepare_attention_block)
    z = attn_call(y, x, *a)
    mlp_call = prepared.lookup("mlp_block", (z, *m), (mlp.eps,), _prepare_mlp_block)
    out = mlp_call(z, *m)
    site.keep(tensors, scalars, (depth_call, attn_call, mlp_call))  # (nothing where no signature is taken)
    return out


def _attention_tensors(p: AttentionParams) -> tuple:
    """An :class:`AttentionParams`' tensors in :func:`attention_block`'s order (after x and the residual)."""
    return p.ln_weight, p.ln_bias, p.qkv_weight, p.qkv_bias, p.proj_weight, p.proj_bias, p.bias_table
