"""3D (shifted-)window multi-head self-attention with relative-position bias, reference.

One op serves every attention of CostFormer (paper §3.2–3.3):
  * DA-MSA1 — full 3D windows ``(wd, wh, ww)`` with bias B1 from a table of
    ``(2wd-1)(2wh-1)(2ww-1)`` entries per head (eq. 9);
  * DA-MSA2 — attention along depth only: window ``(wd, 1, 1)``, bias B2 over Δd (eq. 11);
  * the RRT's 2D windows: ``wd = 1``.

Inputs ``q, k, v`` are ``[B, D, H, W, C]`` token volumes, ``C = heads · head_dim`` with head
``h`` owning channels ``h·hd … (h+1)·hd - 1`` (Video Swin's ``qkv`` layout). The output has the
same layout, before the output projection.

Semantics, decided here and shared by every backend:
  * **Window shrinking.** An axis not larger than its window gets a window equal to the axis
    and no shift (Video Swin's rule). The bias is indexed with the *full* window's table
    strides and the shrunken window's offsets, so a token pair at offset Δ always reads table
    entry Δ (Video Swin instead slices the full window's index, which mixes offsets).
  * **Padding.** Axes that are not multiples of the window are padded at the end. Padded
    tokens never receive attention weight: they are masked as keys, in shifted and unshifted
    windows alike (Video Swin lets them take weight in unshifted windows).
  * **Cyclic shift.** With shift ``s`` the padded volume is rolled by ``-s``; key and query
    from different regions of a wrapped window are masked (hard mask, exactly zero weight;
    Video Swin adds -100, which differs by < 1e-40 in the weights).
  * **Softmax** in float32 (float64 for float64 inputs); a row with no admissible key (only
    possible for padded queries) returns zeros, never NaN, and has zero gradient.
  * Scale defaults to ``head_dim ** -0.5``.
"""
from __future__ import annotations

import functools
from typing import Optional, Sequence

import torch

from ..backend import always, register, resolve, set_auto_order
from .eager import call as call_op
from .launch_defaults import attention_variant

Triple = tuple[int, int, int]


def _triple(v: Sequence[int] | int, name: str) -> Triple:
    if type(v) is tuple and len(v) == 3 and type(v[0]) is int and type(v[1]) is int and type(v[2]) is int:
        return v  # the common case, without the copy (called a few times per op call)
    if isinstance(v, int):
        v = (v, v, v)
    v = tuple(int(x) for x in v)
    if len(v) != 3:
        raise ValueError(f"{name} must have 3 entries (d, h, w), got {v}")
    return v  # type: ignore[return-value]


def effective_window(size: Sequence[int], window_size: Sequence[int], shift_size: Sequence[int]) -> tuple[Triple, Triple]:
    """Window and shift actually used for a ``(D, H, W)`` volume (shrinking rule above)."""
    shrink = _effective_window.__wrapped__ if torch.compiler.is_compiling() else _effective_window  # traced: no cache
    return shrink(tuple(int(n) for n in size), _triple(window_size, "window_size"), _triple(shift_size, "shift_size"))


@functools.lru_cache(maxsize=1024)
def _effective_window(size: Triple, window_size: Triple, shift_size: Triple) -> tuple[Triple, Triple]:
    ws, ss = [], []
    for n, w, s in zip(size, window_size, shift_size):
        if w < 1:
            raise ValueError(f"window sizes must be >= 1, got {window_size}")
        if not 0 <= s < w:
            raise ValueError(f"shift sizes must satisfy 0 <= shift < window, got shift {shift_size} for window {window_size}")
        if n <= w:
            ws.append(max(n, 1))  # an empty axis (n = 0) keeps a window of 1: an empty output
            ss.append(0)
        else:
            ws.append(w)
            ss.append(s)
    return tuple(ws), tuple(ss)  # type: ignore[return-value]


def _device_cached(cached, device):
    """``cached`` (an ``lru_cache`` of tensors built on a device), or the function it wraps while
    ``torch.compile`` traces (the graph builds them on the device) or a CUDA graph is captured (a
    tensor made then lives in the graph's pool and holds its values only on replay, and a cached
    one could be evicted while the graph still reads it)."""
    if torch.compiler.is_compiling():
        return cached.__wrapped__
    if torch.device(device).type == "cuda" and torch.cuda.is_current_stream_capturing():
        return cached.__wrapped__
    return cached


def _check_window(window_size: Triple) -> None:
    if any(w < 1 for w in window_size):
        raise ValueError(f"window sizes must be >= 1, got {tuple(window_size)}")


def bias_table_size(window_size: Sequence[int]) -> int:
    """Rows of the relative-position bias table: ``(2wd-1)(2wh-1)(2ww-1)``."""
    wd, wh, ww = _triple(window_size, "window_size")
    return (2 * wd - 1) * (2 * wh - 1) * (2 * ww - 1)


@functools.lru_cache(maxsize=256)
def _relative_position_index_cached(window: Triple, table_window: Triple, device=None) -> torch.Tensor:
    """Built on ``device`` and kept there: the reference copies nothing from the host per call (and
    a compiled reference builds it on the device)."""
    wd, wh, ww = table_window
    coords = torch.stack(
        torch.meshgrid(*(torch.arange(n, device=device) for n in window), indexing="ij"), 0
    ).flatten(1)  # [3, N]
    rel = coords[:, :, None] - coords[:, None, :]  # [3, N, N]
    return (rel[0] + wd - 1) * (2 * wh - 1) * (2 * ww - 1) + (rel[1] + wh - 1) * (2 * ww - 1) + (rel[2] + ww - 1)


def relative_position_index(window: Sequence[int], table_window: Optional[Sequence[int]] = None) -> torch.Tensor:
    """``[N, N]`` table rows for the token pairs of a ``window`` (N = its token count).

    ``table_window`` is the window the table was built for (default: ``window``); a shrunken
    window indexes the full table with its own offsets:
    ``(Δd + Wd-1)(2Wh-1)(2Ww-1) + (Δh + Wh-1)(2Ww-1) + (Δw + Ww-1)``.
    """
    window = _triple(window, "window")
    table_window = window if table_window is None else _triple(table_window, "table_window")
    if any(a > b for a, b in zip(window, table_window)):
        raise ValueError(f"window {window} is larger than the table's window {table_window}")
    return _relative_position_index_cached(window, table_window).clone()


def window_partition(x: torch.Tensor, window: Sequence[int]) -> torch.Tensor:
    """``[B, D, H, W, C]`` (each axis a multiple of its window) → ``[B·nW, N, C]``.

    Windows are ordered d-major, then h, then w; tokens inside a window likewise.
    """
    b, d, h, w, c = x.shape
    wd, wh, ww = window
    if d % wd or h % wh or w % ww:
        raise ValueError(f"volume {(d, h, w)} is not a multiple of the window {tuple(window)}")
    x = x.view(b, d // wd, wd, h // wh, wh, w // ww, ww, c)
    return x.permute(0, 1, 3, 5, 2, 4, 6, 7).reshape(-1, wd * wh * ww, c)


def window_reverse(windows: torch.Tensor, window: Sequence[int], b: int, d: int, h: int, w: int) -> torch.Tensor:
    """Inverse of :func:`window_partition`: ``[B·nW, N, C]`` → ``[B, D, H, W, C]``."""
    wd, wh, ww = window
    c = windows.shape[-1]
    x = windows.view(b, d // wd, h // wh, w // ww, wd, wh, ww, c)
    return x.permute(0, 1, 4, 2, 5, 3, 6, 7).reshape(b, d, h, w, c)


def _region_ids(n: int, w: int, s: int, device=None) -> torch.Tensor:
    """Per-position region label along one padded axis of length ``n`` after a roll by ``-s``."""
    ids = torch.zeros(n, dtype=torch.int64, device=device)
    if s > 0:
        ids[n - w : n - s] = 1
        ids[n - s :] = 2
    return ids


@functools.lru_cache(maxsize=64)
def _window_masks_cached(size: Triple, window: Triple, shift: Triple, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`window_masks`, built on ``device`` and kept there, as Video Swin keeps its attention
    mask: the reference neither rebuilds them nor copies them from the host per call (64 entries:
    a few hundred MB at most, at a CostFormer forward's layer shapes)."""
    d, h, w = size
    padded = tuple(-(-n // k) * k for n, k in zip(size, window))
    dp, hp, wp = padded
    region = (
        _region_ids(dp, window[0], shift[0], device)[:, None, None] * 9
        + _region_ids(hp, window[1], shift[1], device)[None, :, None] * 3
        + _region_ids(wp, window[2], shift[2], device)[None, None, :]
    ).to(torch.int8)
    valid = torch.zeros(padded, dtype=torch.bool, device=device)
    valid[:d, :h, :w] = True
    valid = torch.roll(valid, shifts=tuple(-s for s in shift), dims=(0, 1, 2))
    region_w = window_partition(region[None, ..., None], window)[..., 0]  # [nW, N]
    valid_w = window_partition(valid[None, ..., None], window)[..., 0]  # [nW, N]
    masked = (region_w[:, :, None] != region_w[:, None, :]) | ~valid_w[:, None, :]  # [nW, N, N]
    return masked, masked.all(-1)


def clear_reference_caches() -> None:
    """Free the reference path's per-device masks and relative-position indices (kept between calls,
    as Video Swin keeps its attention mask): about 100 MiB on the GPU after an eager fp32
    CostFormer-PatchmatchNet forward at 1152x864 (H100). The fused kernels keep none."""
    _window_masks_cached.cache_clear()
    _relative_position_index_cached.cache_clear()


def window_masks(size: Sequence[int], window: Sequence[int], shift: Sequence[int], device=None):
    """Key masks of every window of a ``(D, H, W)`` volume (after shrinking), on ``device``.

    Returns ``(masked [nW, N, N], dead_rows [nW, N])``: ``masked[w, i, j]`` is true where query
    ``i`` may not attend key ``j`` (different shift region, or ``j`` is padding); ``dead_rows``
    marks queries with no admissible key.
    """
    device = torch.device("cpu") if device is None else torch.device(device)
    return _device_cached(_window_masks_cached, device)(tuple(size), tuple(window), tuple(shift), device)


def _check_attention_inputs(q, k, v, bias_table, num_heads, window_size):
    if q.dim() != 5:
        raise ValueError(f"q must be a [B, D, H, W, C] token volume, got shape {tuple(q.shape)}")
    if k.shape != q.shape or v.shape != q.shape:
        raise ValueError(f"q, k, v shapes differ: {tuple(q.shape)}, {tuple(k.shape)}, {tuple(v.shape)}")
    c = q.shape[-1]
    if num_heads <= 0 or c % num_heads:
        raise ValueError(f"num_heads={num_heads} must divide the channels C={c}")
    rows = bias_table_size(window_size)
    if bias_table.shape != (rows, num_heads):
        raise ValueError(
            f"bias_table must be [{rows}, {num_heads}] for window {tuple(window_size)}, got {tuple(bias_table.shape)}"
        )


def window_attention_reference(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    bias_table: torch.Tensor,
    num_heads: int,
    window_size: Sequence[int],
    shift_size: Sequence[int] = (0, 0, 0),
    scale: Optional[float] = None,
) -> torch.Tensor:
    """Window attention on ``[B, D, H, W, C]`` volumes (eqs. 9 and 11); see module docstring.

    Args:
        q, k, v: ``[B, D, H, W, C]``.
        bias_table: ``[(2wd-1)(2wh-1)(2ww-1), heads]`` learned relative-position bias.
        num_heads: heads; ``C // num_heads`` is the head dim.
        window_size: ``(wd, wh, ww)`` of the table.
        shift_size: cyclic shift ``(sd, sh, sw)``, each ``< window``.
        scale: logit scale, default ``head_dim ** -0.5``.
    Returns: ``[B, D, H, W, C]`` in ``q``'s dtype.
    """
    window_size = _triple(window_size, "window_size")
    _check_window(window_size)
    _check_attention_inputs(q, k, v, bias_table, num_heads, window_size)
    b, d, h, w, c = q.shape
    hd = c // num_heads
    scale = hd**-0.5 if scale is None else float(scale)
    win, shift = effective_window((d, h, w), window_size, shift_size)
    n = win[0] * win[1] * win[2]
    pads = [(-size) % wsz for size, wsz in zip((d, h, w), win)]
    dp, hp, wp = d + pads[0], h + pads[1], w + pads[2]
    acc = torch.float64 if q.dtype == torch.float64 else torch.float32

    def to_windows(t: torch.Tensor) -> torch.Tensor:
        t = t.to(acc)
        if any(pads):
            t = torch.nn.functional.pad(t, (0, 0, 0, pads[2], 0, pads[1], 0, pads[0]))
        if any(shift):
            t = torch.roll(t, shifts=tuple(-s for s in shift), dims=(1, 2, 3))
        t = window_partition(t, win)  # [B·nW, N, C]
        return t.view(-1, n, num_heads, hd).transpose(1, 2)  # [B·nW, heads, N, hd]

    qw, kw, vw = to_windows(q), to_windows(k), to_windows(v)
    logits = (qw * scale) @ kw.transpose(-2, -1)  # [B·nW, heads, N, N]
    index = _device_cached(_relative_position_index_cached, q.device)(win, window_size, q.device)  # (win ≤ table)
    bias = bias_table.to(acc)[index.view(-1)].view(n, n, num_heads).permute(2, 0, 1)
    logits = logits + bias.unsqueeze(0)
    masked, dead = window_masks((d, h, w), win, shift, q.device)
    n_windows = masked.shape[0]
    logits = logits.view(b, n_windows, num_heads, n, n)
    if any(shift) or any(pads):  # (what makes a mask: known from the geometry, no data-dependent branch)
        live_mask = (masked & ~dead[:, :, None])[None, :, None]
        logits = logits.masked_fill(live_mask, float("-inf"))
    attn = torch.softmax(logits, dim=-1)
    if any(pads):  # dead rows are padded queries
        attn = attn.masked_fill(dead[None, :, None, :, None], 0.0)
    out = attn.view(-1, num_heads, n, n) @ vw  # [B·nW, heads, N, hd]
    out = out.transpose(1, 2).reshape(-1, n, c)
    out = window_reverse(out, win, b, dp, hp, wp)
    if any(shift):
        out = torch.roll(out, shifts=shift, dims=(1, 2, 3))
    return out[:, :d, :h, :w].to(q.dtype)


def window_attention(
    q, k, v, bias_table, num_heads, window_size, shift_size=(0, 0, 0), scale=None, *, backend=None
):
    """Public op: see :func:`window_attention_reference`. ``backend`` overrides the switch."""
    window_size = _triple(window_size, "window_size")
    shift_size = _triple(shift_size, "shift_size")
    _check_window(window_size)
    args = (q, k, v, bias_table, num_heads, window_size, shift_size, scale)
    _, fn = resolve("window_attention", *args, backend=backend)
    return fn(*args)


register("window_attention", "reference", window_attention_reference, always)


# ----------------------------------------------------------------------------------------------
# ``triton`` backend: torch.library registration of the fused kernels (the package
# kernels/window_attention/, installed as ``costformer._kernels.window_attention``) and its dispatch glue.

_KERNELS: dict = {}
_KERNEL_MODULE = "costformer._kernels.window_attention"


def _load_kernels(name: str):
    """The kernel package as module ``name``: :data:`_KERNEL_MODULE` itself (installed, or kernels/ of
    a source checkout, :func:`~costformer.ops.triton_kernels.kernel_package`), or a fresh copy of its
    files under ``name``, its modules loaded anew (their ``triton.jit`` reads ``TRITON_INTERPRET``
    when they are defined)."""
    import importlib
    import importlib.util
    import pathlib
    import sys

    from .triton_kernels import kernel_package

    kernel_package()  # the kernels' shared modules (kernels/launch.py) import from it
    if name == _KERNEL_MODULE:
        return importlib.import_module(name)
    path = pathlib.Path(importlib.util.find_spec(_KERNEL_MODULE).origin)
    spec = importlib.util.spec_from_file_location(name, path, submodule_search_locations=[str(path.parent)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _triton_kernels(device_type: str = "cuda"):
    """The kernel module, imported on first use.

    CUDA tensors use ``costformer._kernels.window_attention`` (compiled, or interpreted if
    ``TRITON_INTERPRET`` was set when it was first imported). CPU tensors use a private copy
    defined with ``TRITON_INTERPRET=1`` (Triton decides at definition time), so the order in
    which the variable is set and the kernels imported does not matter.
    """
    interpret = device_type != "cuda"
    mod = _KERNELS.get(interpret)
    if mod is None:
        import os

        main = _KERNELS.get(False)
        if not interpret:
            mod = _load_kernels(_KERNEL_MODULE)
        elif main is not None and main.is_interpreted():
            mod = main
        else:
            old = os.environ.get("TRITON_INTERPRET")
            os.environ["TRITON_INTERPRET"] = "1"
            try:
                mod = _load_kernels(_KERNEL_MODULE + "_interpreted")
            finally:
                if old is None:
                    del os.environ["TRITON_INTERPRET"]
                else:
                    os.environ["TRITON_INTERPRET"] = old
        _KERNELS[interpret] = mod
    return mod


def _shrunk(shape, window_size, shift_size):
    win, shift = effective_window(tuple(shape[1:4]), window_size, shift_size)
    return list(win), list(shift)


def _upcast_for_interpreter(kernels, q: torch.Tensor) -> bool:
    """Triton's interpreter has no bfloat16 arithmetic: it stores bf16 as uint16 and its ``tl.dot``
    multiplies the bit patterns (triton-lang/triton#11584; the kernels returned values ~1e9 on
    the CPU). Interpreted, bf16 inputs therefore run the kernels in fp32 and the results are cast
    back; compiled kernels take bf16 as they are."""
    return q.dtype == torch.bfloat16 and kernels.is_interpreted()


@torch.library.custom_op("costformer::window_attention", mutates_args=())
def _window_attention_op(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias_table: torch.Tensor,
    num_heads: int, window_size: list[int], shift_size: list[int], scale: float,
) -> torch.Tensor:
    """Fused forward (eqs. 9, 11): ``[B, D, H, W, C]`` q, k, v (any strides) → contiguous out."""
    win, shift = _shrunk(q.shape, window_size, shift_size)
    kernels = _triton_kernels(q.device.type)
    variant = attention_variant(win, q.shape[-1] // num_heads)
    if _upcast_for_interpreter(kernels, q):
        out = kernels.forward(q.float(), k.float(), v.float(), bias_table, num_heads, win, shift, list(window_size),
                              scale, variant)
        return out.to(q.dtype)
    return kernels.forward(q, k, v, bias_table, num_heads, win, shift, list(window_size), scale, variant)


@_window_attention_op.register_fake
def _(q, k, v, bias_table, num_heads, window_size, shift_size, scale):
    return q.new_empty(q.shape)


@torch.library.custom_op("costformer::window_attention_backward", mutates_args=())
def _window_attention_backward_op(
    grad_out: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias_table: torch.Tensor,
    num_heads: int, window_size: list[int], shift_size: list[int], scale: float, need_bias_grad: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fused backward: ``(dq, dk, dv, dbias_table)``; the table gradient is deterministic (each
    element of the kernels' partial sums has one writer)."""
    win, shift = _shrunk(q.shape, window_size, shift_size)
    kernels = _triton_kernels(q.device.type)
    variant = attention_variant(win, q.shape[-1] // num_heads)
    if _upcast_for_interpreter(kernels, q):
        dq, dk, dv, dtable = kernels.backward(grad_out.float(), q.float(), k.float(), v.float(), bias_table, num_heads,
                                              win, shift, list(window_size), scale, need_bias_grad, variant)
        return dq.to(q.dtype), dk.to(q.dtype), dv.to(q.dtype), dtable.to(bias_table.dtype)
    return kernels.backward(grad_out, q, k, v, bias_table, num_heads, win, shift, list(window_size), scale,
                            need_bias_grad, variant)


@_window_attention_backward_op.register_fake
def _(grad_out, q, k, v, bias_table, num_heads, window_size, shift_size, scale, need_bias_grad):
    return q.new_empty(q.shape), q.new_empty(q.shape), q.new_empty(q.shape), bias_table.new_empty(bias_table.shape)


def _wa_setup_context(ctx, inputs, output):
    q, k, v, bias_table, num_heads, window_size, shift_size, scale = inputs
    ctx.save_for_backward(q, k, v, bias_table)
    ctx.params = (num_heads, window_size, shift_size, scale)


def _wa_backward(ctx, grad_out):
    q, k, v, bias_table = ctx.saved_tensors
    num_heads, window_size, shift_size, scale = ctx.params
    dq, dk, dv, dtable = call_op(
        _window_attention_backward_op, grad_out, q, k, v, bias_table, num_heads, window_size, shift_size, scale, bool(ctx.needs_input_grad[3])
    )
    return dq, dk, dv, (dtable if ctx.needs_input_grad[3] else None), None, None, None, None


_window_attention_op.register_autograd(_wa_backward, setup_context=_wa_setup_context)

_TRITON_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _triton_can_run(q, k, v, bias_table, num_heads, window_size, shift_size=(0, 0, 0), scale=None) -> Optional[str]:
    """``None`` when the fused kernels serve these inputs, else the reason."""
    try:
        import triton  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the environment
        return f"triton is not importable ({e})"
    import os

    tensors = (q, k, v, bias_table)
    if not all(isinstance(t, torch.Tensor) for t in tensors):
        return "inputs must be tensors"
    if len({t.device for t in tensors}) != 1:
        return "q, k, v and bias_table are on different devices"
    if q.device.type != "cuda" and os.environ.get("TRITON_INTERPRET", "0") in ("", "0"):
        return f"tensors are on {q.device.type}, not CUDA, and TRITON_INTERPRET is not set"
    if q.dtype not in _TRITON_DTYPES or k.dtype != q.dtype or v.dtype != q.dtype:
        return f"unsupported dtypes q {q.dtype}, k {k.dtype}, v {v.dtype} (float32, bfloat16, float16)"
    if not bias_table.dtype.is_floating_point or bias_table.dtype == torch.float64:
        return f"unsupported bias_table dtype {bias_table.dtype}"
    if q.dim() != 5:
        return f"q must be [B, D, H, W, C], got {tuple(q.shape)}"
    win, _ = effective_window(tuple(q.shape[1:4]), window_size, shift_size)
    n = win[0] * win[1] * win[2]
    if n > 128:
        return f"windows of {n} tokens (> 128) are not supported"
    return None


def window_attention_triton(q, k, v, bias_table, num_heads, window_size, shift_size=(0, 0, 0), scale=None):
    """``triton`` backend of :func:`window_attention` (same semantics as the reference)."""
    window_size = _triple(window_size, "window_size")
    shift_size = _triple(shift_size, "shift_size")
    _check_attention_inputs(q, k, v, bias_table, num_heads, window_size)
    effective_window(tuple(q.shape[1:4]), window_size, shift_size)  # validates the shift
    hd = q.shape[-1] // num_heads
    scale = hd**-0.5 if scale is None else float(scale)
    return call_op(
        _window_attention_op, q, k, v, bias_table, int(num_heads), list(window_size), list(shift_size), scale
    )


register("window_attention", "triton", window_attention_triton, _triton_can_run)
set_auto_order("window_attention", ("triton",))
