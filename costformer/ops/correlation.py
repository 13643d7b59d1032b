"""Group-wise correlation of warped source features with the reference (paper eq. 2), the
multi-view aggregations built on it, and their fused GPU backends.

    S_i(p, j)^g = (G / C) · < F_0(p)^g , F_i(p_{i,j})^g >                       (eq. 2)

i.e. the mean over the C/G channels of group g of the product of the reference feature and
the source feature warped with hypothesis j (eq. 1, :mod:`costformer.ops.warp`).

Ops (one dispatch point each, backends ``reference`` / ``triton`` / ``cuda``):
  * :func:`group_correlation` — one source view, ``[B, G, D, H, W]``;
  * :func:`view_weighted_correlation` — PatchmatchNet's ``Σ_i w_i·S_i / (Σ_i w_i + ε)`` with
    pixel-wise view weights ``[B, V, H, W]``, fused over the views in one pass;
  * :func:`variance_cost` — CasMVSNet's variance volume ``[B, C, D, H, W]``: mean over the V+1
    views (reference unwarped, sources warped) of ``f²`` minus the squared mean.

The fused kernels (``kernels/correlation.py`` for Triton, ``csrc/correlation_kernels.cu`` for
CUDA) project in float32, sample bilinearly and reduce per pixel and hypothesis; they write
only the output, never the warped ``[B, C, D, H, W]`` volume. They are ``torch.library``
custom ops (``costformer::{corr,var}_{fwd,bwd}_{triton,cuda}``) with fake kernels and
autograd formulas, so ``torch.compile(fullgraph=True)`` and ``opcheck`` work.

Gradients of the fused ops: reference features and view weights by a per-pixel gather
(deterministic); source features by a bilinear scatter with float32 atomics
(non-deterministic summation order, as ``grid_sample``'s backward). ``depth`` and the
projections get **no** gradient from the fused ops (``None``; PatchmatchNet detaches them);
the references are differentiable in every input. 16-bit features are accumulated in float32.
The CUDA backend keeps at most 16 channels per group in registers (others: Triton).
"""
from __future__ import annotations

import contextlib
import os
import threading
import time
import warnings
from pathlib import Path
from typing import Optional

import torch

from ..backend import always, register, resolve, set_auto_chooser, set_auto_order
from .eager import call as call_op
from . import auto_table
from .warp import _check_warp_inputs, homography_warp_reference
from .triton_kernels import TritonKernels

VIEW_WEIGHT_EPS = 1e-5


def _check_single_view_ranks(ref_feat, src_feat) -> None:
    if ref_feat.dim() != 4 or src_feat.dim() != 4:
        raise ValueError(f"ref_feat [B,C,H,W] and src_feat [B,C,Hs,Ws] expected, got {tuple(ref_feat.shape)} and "
                         f"{tuple(src_feat.shape)}")


def _check_groups(channels: int, groups: int) -> None:
    if groups <= 0 or channels % groups:
        raise ValueError(f"groups={groups} must divide the feature channels C={channels}")


def group_correlation_reference(ref_feat, src_feat, src_proj, ref_proj, depth, groups: int):
    """Warp and correlate one source view.

    Args: ``ref_feat`` ``[B, C, H, W]``, ``src_feat`` ``[B, C, Hs, Ws]``, projections
    ``[B, 4, 4]``, ``depth`` ``[B, D, H, W]``, ``groups`` G dividing C.
    Returns ``[B, G, D, H, W]`` in the features' dtype (accumulated in float32 for 16-bit inputs).
    """
    _check_single_view_ranks(ref_feat, src_feat)
    b, c, h, w = ref_feat.shape
    _check_groups(c, groups)
    if depth.shape[-2:] != (h, w):
        raise ValueError(f"depth is {tuple(depth.shape[-2:])} but the reference features are {(h, w)}")
    if src_feat.shape[:2] != (b, c):
        raise ValueError(f"src_feat {tuple(src_feat.shape)} does not match ref_feat {tuple(ref_feat.shape)}")
    warped = homography_warp_reference(src_feat, src_proj, ref_proj, depth)
    d = depth.shape[1]
    acc = torch.float32 if ref_feat.dtype in (torch.float16, torch.bfloat16) else ref_feat.dtype
    warped = warped.to(acc).view(b, groups, c // groups, d, h, w)
    ref = ref_feat.to(acc).view(b, groups, c // groups, 1, h, w)
    return (warped * ref).mean(2).to(ref_feat.dtype)


def view_weighted_correlation_reference(ref_feat, src_feats, src_projs, ref_proj, depth, groups: int, view_weights):
    """PatchmatchNet's view-weighted cost ``Σ_i w_i·S_i / (Σ_i w_i + ε)``.

    Args: ``ref_feat`` ``[B, C, H, W]``; ``src_feats`` ``[B, V, C, Hs, Ws]``; ``src_projs``
    ``[B, V, 4, 4]``; ``ref_proj`` ``[B, 4, 4]``; ``depth`` ``[B, D, H, W]``; ``view_weights``
    ``[B, V, H, W]``. Returns ``[B, G, D, H, W]`` in the features' dtype; the sums are accumulated
    in float32 for 16-bit features, as :func:`variance_cost_reference` does.
    """
    _check_multi_view(ref_feat, src_feats, src_projs, ref_proj, depth, view_weights)  # as the fused backends do
    _check_groups(ref_feat.shape[1], groups)
    n_views = src_feats.shape[1]
    acc = torch.float32 if ref_feat.dtype in (torch.float16, torch.bfloat16) else ref_feat.dtype
    total = 0.0
    weight_sum = VIEW_WEIGHT_EPS  # ε first, then the views in order: PatchmatchNet's sums, to the last bit
    for i in range(n_views):
        sim = group_correlation_reference(ref_feat, src_feats[:, i], src_projs[:, i], ref_proj, depth, groups)
        wgt = view_weights[:, i].unsqueeze(1).unsqueeze(1).to(acc)  # [B, 1, 1, H, W]
        total = total + sim.to(acc) * wgt
        weight_sum = weight_sum + wgt
    return (total / weight_sum).to(ref_feat.dtype)




def variance_cost_reference(ref_feat, src_feats, src_projs, ref_proj, depth):
    """CasMVSNet's variance cost volume over V+1 views.

    Args: ``ref_feat`` ``[B, C, H, W]``; ``src_feats`` ``[B, V, C, Hs, Ws]``; ``src_projs``
    ``[B, V, 4, 4]``; ``ref_proj`` ``[B, 4, 4]``; ``depth`` ``[B, D, H, W]``.
    Returns ``[B, C, D, H, W]`` = ``mean_v f_v² − (mean_v f_v)²`` with ``f_0`` the reference
    feature (broadcast over D) and ``f_v`` source v warped by eq. 1; accumulated in float32
    for 16-bit inputs, returned in the features' dtype.
    """
    _check_multi_view(ref_feat, src_feats, src_projs, ref_proj, depth)
    acc = torch.float32 if ref_feat.dtype in (torch.float16, torch.bfloat16) else ref_feat.dtype
    ref = ref_feat.to(acc).unsqueeze(2)  # [B, C, 1, H, W]
    total = ref
    total_sq = ref * ref
    n_views = src_feats.shape[1]
    for i in range(n_views):
        warped = homography_warp_reference(src_feats[:, i], src_projs[:, i], ref_proj, depth).to(acc)
        total = total + warped
        total_sq = total_sq + warped * warped
    inv_n = 1.0 / (n_views + 1)
    mean = total * inv_n
    return (total_sq * inv_n - mean * mean).to(ref_feat.dtype)


# ============================================================================================
# input checks shared by every backend
# ============================================================================================
def _check_multi_view(ref_feat, src_feats, src_projs, ref_proj, depth, view_weights=None) -> None:
    if ref_feat.dim() != 4 or src_feats.dim() != 5 or src_projs.dim() != 4:
        raise ValueError("ref_feat [B,C,H,W], src_feats [B,V,C,Hs,Ws] and src_projs [B,V,4,4] expected")
    b, c, h, w = ref_feat.shape
    n_views = src_feats.shape[1]
    if src_feats.shape[0] != b or src_feats.shape[2] != c:
        raise ValueError(f"src_feats {tuple(src_feats.shape)} does not match ref_feat {tuple(ref_feat.shape)}")
    if src_projs.shape != (b, n_views, 4, 4):
        raise ValueError(f"src_projs must be [B, V, 4, 4] = [{b}, {n_views}, 4, 4], got {tuple(src_projs.shape)}")
    if depth.dim() != 4 or depth.shape[0] != b or depth.shape[-2:] != (h, w):
        raise ValueError(f"depth {tuple(depth.shape)} must be [B, D, H, W] with (H, W) = {(h, w)}")
    if n_views < 1:
        raise ValueError("at least one source view is needed")
    _check_warp_inputs(src_feats[:, 0], src_projs[:, 0], ref_proj, depth)
    if view_weights is not None and view_weights.shape != (b, n_views, h, w):
        raise ValueError(f"view_weights must be [B, V, H, W] = {(b, n_views, h, w)}, got {tuple(view_weights.shape)}")


# ============================================================================================
# fused backends: preparation, kernel loading, torch.library custom ops
# ============================================================================================
_FEATURE_DTYPES = (torch.float32, torch.bfloat16, torch.float16)
_REPO_ROOT = Path(__file__).resolve().parents[2]


def _projections(src_projs: torch.Tensor, ref_proj: torch.Tensor) -> torch.Tensor:
    """``(src_proj @ inv(ref_proj))[:, :, :3, :4]`` in float32, ``[B, V, 12]``, no gradient.
    Always float32: autocast (which would run the matmul in bf16) is switched off here."""
    with torch.no_grad(), torch.autocast(device_type=src_projs.device.type, enabled=False):
        proj = src_projs.detach().float() @ torch.linalg.inv_ex(ref_proj.detach().float()).inverse.unsqueeze(1)
        return proj[:, :, :3, :].reshape(proj.shape[0], proj.shape[1], 12).contiguous()




_KERNELS = TritonKernels("correlation", "Triton kernels")


def _triton():
    """The Triton kernel module (imported on first use, see :class:`TritonKernels`)."""
    return _KERNELS.module()


_CUDA: dict = {}


def _csrc_dir() -> Path:
    try:
        import costformer._csrc as csrc  # installed package data

        return Path(csrc.__file__).parent
    except ImportError:
        return _REPO_ROOT / "csrc"


_CUDA_LOCK = threading.Lock()
STALE_LOCK_S = 600  # a build lock older than this is a build that was killed (a build takes minutes)


def cuda_extension():
    """The compiled CUDA extension, built on first use with ``torch.utils.cpp_extension.load``
    into ``$COSTFORMER_BUILD_DIR`` (default ``~/.cache/costformer/ext``); ``None`` (with the
    reason in :func:`cuda_unavailable_reason`) when there is no GPU or no compiler.

    One build per process, under a lock: another thread waits for it rather than taking an
    unfinished build for a working one. The outcome is recorded only once known (an interrupted
    build, Ctrl-C included, leaves nothing, so the next call builds again). A build lock that
    ``cpp_extension`` left behind more than :data:`STALE_LOCK_S` seconds ago (its build was
    killed) is removed with a warning: ``cpp_extension`` would wait for it forever."""
    if "module" in _CUDA:
        return _CUDA["module"]
    with _CUDA_LOCK:
        if "module" not in _CUDA:
            module, error = _build_cuda_extension()
            _CUDA["error"] = error
            _CUDA["module"] = module  # last: "module" present means the outcome is known
    return _CUDA["module"]


def _build_cuda_extension():
    """``(module, None)`` or ``(None, reason)``; see :func:`cuda_extension`."""
    if not torch.cuda.is_available():
        return None, "no CUDA GPU"
    from torch.utils import cpp_extension

    if cpp_extension.CUDA_HOME is None:
        error = "no CUDA compiler found (set CUDA_HOME or put nvcc on PATH)"
        warnings.warn(f"costformer: cuda correlation backend disabled: {error}; using Triton or the reference")
        return None, error
    try:
        module = load_extension(_csrc_dir())
    except Exception as exc:  # compiler error, missing ninja, ...
        error = f"building the CUDA extension failed ({type(exc).__name__}: {exc})"
        warnings.warn(f"costformer: cuda correlation backend disabled: {error}; using Triton or the reference")
        return None, error
    return module, None


def load_extension(src: Path, name: str = "costformer_correlation_cuda", flags: tuple = ()):
    """``torch.utils.cpp_extension.load`` of the csrc tree ``src`` as module ``name`` (``flags``: more
    compiler flags for both compilers), built in ``$COSTFORMER_BUILD_DIR`` (default
    ``~/.cache/costformer/ext``) under a folder of the torch and CUDA versions (and of ``name``)."""
    from torch.utils import cpp_extension

    tag = f"torch{torch.__version__.split('+')[0]}_cuda{torch.version.cuda}".replace(".", "")
    if name != "costformer_correlation_cuda":
        tag += "_" + name
    build = Path(os.environ.get("COSTFORMER_BUILD_DIR", Path.home() / ".cache" / "costformer" / "ext")) / tag
    build.mkdir(parents=True, exist_ok=True)
    remove_stale_build_lock(build)
    return cpp_extension.load(
        name=name,
        sources=[str(src / "correlation.cpp"), str(src / "correlation_kernels.cu")],
        extra_include_paths=[str(src)],
        extra_cflags=["-O3", *flags],
        extra_cuda_cflags=["-O3", "-lineinfo", *flags],
        build_directory=str(build),
        verbose=os.environ.get("COSTFORMER_VERBOSE_BUILD") == "1",
    )


def remove_stale_build_lock(build: Path, max_age_s: float = STALE_LOCK_S) -> bool:
    """Remove ``build/lock`` when it is older than ``max_age_s`` (module doc of :func:`cuda_extension`);
    True when one was removed."""
    lock = Path(build) / "lock"
    try:
        age = time.time() - lock.stat().st_mtime
    except OSError:
        return False
    if age <= max_age_s:
        return False
    warnings.warn(f"costformer: removing the build lock {lock}, left {age:.0f} s ago by a CUDA extension build that "
                  f"did not finish (cpp_extension would wait for it forever)")
    with contextlib.suppress(OSError):
        lock.unlink()
    return True


@torch.compiler.assume_constant_result
def cuda_unavailable_reason() -> Optional[str]:
    """Why the CUDA extension cannot be used (``None`` if it loaded). A constant to
    ``torch.compile``, which cannot trace the extension's build on first use."""
    cuda_extension()
    return _CUDA["error"]


def _stream(t: torch.Tensor) -> int:
    return torch.cuda.current_stream(t.device).cuda_stream


def _contiguous(*tensors):
    """The CUDA kernels index dense tensors: views (e.g. ``srcs[:, :1]``) are copied first."""
    return tuple(t.contiguous() if t is not None else None for t in tensors)


# The CUDA backward's launch plan (csrc/correlation.h). One thread per (batch, group, pixel) over
# every view and hypothesis, scattering the source gradient channel by channel, costs about 4x the
# forward at every PatchmatchNet stage (the same number of bilinear atomics, ~5e8, at stage 3 and
# stage 1). The plan takes two remedies where they apply:
#   split: the views one by one and chunks of hypotheses in parallel (grid.y), up to about
#          _BWD_TARGET_THREADS threads, for the coarse stages (stage 3: 124k threads of 128
#          iterations); the reference gradient is then added across splits in float32;
#   cl:    a channels-last float32 source gradient, four channels per vector atomic
#          (REDG.ADD.F32x4 on sm_90), transposed back once, where the channels allow it.
# Measured (H100, fp32, bench_correlation.py, fwd+bwd ms without either / split / cl / both):
# PatchmatchNet stage 3 D32 2.64 / 2.37 / 1.93 / 1.91, stage 1 2.66 / 2.66 / 2.41 / 2.40,
# CasMVSNet stage 2 11.0 / 10.9 / 9.76 / 9.65.
_BWD_DEFAULT = "split,cl"
_BWD_TARGET_THREADS = 1 << 19
_BWD_MIN_CHUNK = 4  # hypotheses per split at least (the per-thread setup is V loads of weights)
_BWD_MODES = ("plain", "split", "cl")


def cuda_backward_plan(threads: int, views: int, depth: int, vector_ok: bool, view_split: bool = True,
                       mode: Optional[str] = None) -> dict:
    """``dict(vsplit, dchunk, cl)`` for the CUDA backward of ``threads`` (pixel, group or channel
    chunk) threads over ``views`` x ``depth``; ``vector_ok``: the channels allow 4-wide atomics.
    ``mode`` (default :data:`_BWD_DEFAULT`, both remedies; the tests give each): comma-separated
    words of ``_BWD_MODES``."""
    mode = mode if mode is not None else _BWD_DEFAULT
    words = {m.strip() for m in mode.split(",") if m.strip()}
    if not words <= set(_BWD_MODES):
        raise ValueError(f"the correlation backward's mode must be comma-separated words of {_BWD_MODES}, got {mode!r}")
    plan = dict(vsplit=0, dchunk=max(1, depth), cl=bool("cl" in words and vector_ok))
    need = -(-_BWD_TARGET_THREADS // max(1, threads))
    if "split" in words and need > 1 and depth > 0:
        if view_split and views > 1:
            plan["vsplit"] = 1
            need = -(-need // views)
        chunks = max(1, min(need, depth // _BWD_MIN_CHUNK))
        plan["dchunk"] = -(-depth // chunks)
    return plan


# The CUDA forward of the (view-weighted) group correlation: "group" (one thread per output
# element: a view's projection computed G times per pixel and hypothesis) or "all_groups" (one
# thread per pixel and hypothesis, 4 groups per pass: the projection G / 4 times; C / G of 4 or 8,
# else "group"), by the measured rule of :func:`default_forward_mode`.
_FWD_MODES = ("group", "all_groups")


def default_forward_mode(groups: int, channels_per_group: int, source_views: int) -> str:
    """The CUDA forward of a shape: "all_groups" at 8 groups or more of 4 or 8 channels with two
    source views or more, else "group".

    Measured (H100, ``bench_correlation.py``, view-weighted, 4 source views), forward ms group →
    all_groups: PatchmatchNet stage 3 (C 64, G 8, D 32) 0.376 → 0.249 fp32, 0.379 → 0.239 bf16; D 48
    0.533 → 0.318 bf16; stage 2 (C 32, G 8, D 16) 0.426 → 0.305 bf16; but stage 1 (C 16, G 4, D 8)
    0.455 → 0.512 fp32, 0.439 → 0.474 bf16, and stage 3 with one source view 0.249 → 0.256 bf16.
    (All groups on channels-last sources, fastest at stage 1 in bf16, 0.349, allocated a
    channels-last copy of the sources, 3x the output's memory there, and was no default anywhere.)
    End to end (H100, CostFormer-PatchmatchNet 1152x864 graphed, fp32 / bf16): 18.76 / 16.46 ms
    with this rule, 18.97 / 16.84 with "group" everywhere."""
    if groups >= 8 and channels_per_group in (4, 8) and source_views >= 2:
        return "all_groups"
    return "group"


def cuda_forward_mode(mode: Optional[str] = None, groups: int = 0, channels_per_group: int = 0,
                      source_views: int = 0) -> str:
    """The CUDA correlation forward: ``mode`` (the tests give each), else :func:`default_forward_mode`
    of the shape (``group`` where no shape is given); one of :data:`_FWD_MODES`."""
    if mode is None:
        mode = default_forward_mode(groups, channels_per_group, source_views)
    mode = mode.strip()
    if mode not in _FWD_MODES:
        raise ValueError(f"the correlation forward's mode must be one of {_FWD_MODES}, got {mode!r}")
    return mode


def cuda_forward_code(mode: str, channels_per_group: int) -> int:
    """The extension's ``all_groups`` argument (csrc/correlation.h) for a forward mode: 0 one thread
    per group, 1 all groups."""
    return int(mode == "all_groups")


def _aligned16(t: torch.Tensor) -> torch.Tensor:
    """``t`` (contiguous) at a 16-byte aligned address: a copy where it is not (a view into a
    larger tensor); the CUDA kernels read such tensors in 16-byte loads."""
    return t if t.data_ptr() % 16 == 0 else t.clone()


def _cuda_inputs(*tensors):
    """The CUDA kernels index dense tensors (views such as ``srcs[:, :1]`` are copied first) and
    read the projections (the third) in 16-byte loads, so those are aligned too."""
    out = _contiguous(*tensors)
    return out[:2] + (_aligned16(out[2]),) + out[3:]


def _split_buffers(ref, plan, views, depth):
    """The reference-gradient buffer of a backward plan: float32 zeros when split, else ref's dtype."""
    split = (views if plan["vsplit"] else 1) * max(1, -(-depth // plan["dchunk"])) > 1
    return (torch.zeros(ref.shape, device=ref.device, dtype=torch.float32) if split else torch.empty_like(ref)), split


def _source_grad(srcs, plan):
    """Zeroed float32 source-gradient buffer (channels-last ``[B, V, Hs, Ws, C]`` with ``cl``)."""
    b, v, c, hs, ws = srcs.shape
    shape = (b, v, hs, ws, c) if plan["cl"] else (b, v, c, hs, ws)
    return torch.zeros(shape, device=srcs.device, dtype=torch.float32)


def _source_grad_out(gsrc, plan):
    """``[B, V, C, Hs, Ws]`` contiguous float32 from a buffer of :func:`_source_grad`."""
    return gsrc.permute(0, 1, 4, 2, 3).contiguous() if plan["cl"] else gsrc


def view_weight_grad(partials: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """∂L/∂w ``[B, V, H, W]`` of ``out = Σ_v w_v S_v / (Σ_v w_v + ε)`` from the kernels' partials
    ``A_v = Σ_{g,d} ∂L/∂out · S_v / (Σ w + ε)``: ``∂L/∂w_v = A_v − Σ_u w̃_u A_u``, ``w̃ = w / (Σ w + ε)``.

    Exact, and formed from float32 sums only: the kernels used to subtract the stored output from
    each ``S_v``, which in 16 bits left the output's rounding error where the views agree (true
    gradient near 0). It also spares the backward a read of the output.
    """
    normed = weights / (weights.sum(1, keepdim=True) + VIEW_WEIGHT_EPS)
    return partials - (normed * partials).sum(1, keepdim=True)


def _kernel_impls(backend: str):
    """Launchers ``(corr_fwd, corr_bwd, var_fwd, var_bwd)`` of one backend, tensors in/out."""
    if backend == "triton":
        k = _triton()
        return k.corr_forward, k.corr_backward, k.var_forward, k.var_backward

    ext = cuda_extension()
    if ext is None:
        raise RuntimeError(f"costformer cuda backend unavailable: {_CUDA['error']}")

    def corr_fwd(ref, srcs, proj, depth, weights, groups):
        cpg = ref.shape[1] // groups
        code = cuda_forward_code(cuda_forward_mode(groups=groups, channels_per_group=cpg, source_views=srcs.shape[1]), cpg)
        ref, srcs, proj, depth, weights = _cuda_inputs(ref, srcs, proj, depth, weights)
        b, c, h, w = ref.shape
        out = ref.new_empty((b, groups, depth.shape[1], h, w))
        with torch.cuda.device(ref.device):
            ext.corr_forward(ref, srcs, proj, depth, weights, out, groups, code, _stream(ref))
        return out

    def corr_bwd(gout, ref, srcs, proj, depth, weights, groups):
        ref, srcs, proj, depth, weights, gout = _cuda_inputs(ref, srcs, proj, depth, weights, gout)
        b, c, h, w = ref.shape
        v, d = srcs.shape[1], depth.shape[1]
        plan = cuda_backward_plan(b * groups * h * w, v, d, (c // groups) % 4 == 0)
        gref, split = _split_buffers(ref, plan, v, d)
        gsrc = _source_grad(srcs, plan)
        gw = None
        if weights is not None:  # partials per group; added over hypothesis chunks when chunked
            alloc = torch.zeros if plan["dchunk"] < d else torch.empty
            gw = alloc((groups,) + tuple(weights.shape), device=ref.device, dtype=torch.float32)
        with torch.cuda.device(ref.device):
            ext.corr_backward(gout, ref, srcs, proj, depth, weights, gref, gsrc, gw, groups,
                              plan["vsplit"], plan["dchunk"], plan["cl"], _stream(ref))
        gref = gref.to(ref.dtype) if split else gref
        return gref, _source_grad_out(gsrc, plan), (gw.sum(0) if gw is not None else None)

    def var_fwd(ref, srcs, proj, depth):
        ref, srcs, proj, depth = _cuda_inputs(ref, srcs, proj, depth)
        b, c, h, w = ref.shape
        out = ref.new_empty((b, c, depth.shape[1], h, w))
        with torch.cuda.device(ref.device):
            ext.var_forward(ref, srcs, proj, depth, out, _stream(ref))
        return out

    def var_bwd(gout, ref, srcs, proj, depth):
        ref, srcs, proj, depth, gout = _cuda_inputs(ref, srcs, proj, depth, gout)
        b, c, h, w = ref.shape
        v, d = srcs.shape[1], depth.shape[1]
        # one thread per 8 channels (kVarChunk); the views stay together (each needs the mean)
        plan = cuda_backward_plan(b * -(-c // 8) * h * w, v, d, c % 4 == 0, view_split=False)
        gref, split = _split_buffers(ref, plan, v, d)
        gsrc = _source_grad(srcs, plan)
        with torch.cuda.device(ref.device):
            ext.var_backward(gout, ref, srcs, proj, depth, gref, gsrc, plan["dchunk"], plan["cl"], _stream(ref))
        gref = gref.to(ref.dtype) if split else gref
        return gref, _source_grad_out(gsrc, plan)

    return corr_fwd, corr_bwd, var_fwd, var_bwd


def _check_kernel_inputs(ref, srcs, proj, depth, weights=None, groups=None, gout=None, out_channels=None) -> None:
    """``ValueError`` unless the registered ops' inputs agree in shape: the kernels take B, C, V,
    D, H and W from ``ref``, ``srcs`` and ``depth`` and index the rest by them, so a smaller
    projection, weight, depth or gradient tensor would be read past its end."""
    if ref.dim() != 4 or srcs.dim() != 5 or proj.dim() != 3 or depth.dim() != 4:
        raise ValueError(f"kernel inputs: ref [B,C,H,W], srcs [B,V,C,Hs,Ws], proj [B,V,12], depth [B,D,H,W] expected, "
                         f"got {tuple(ref.shape)}, {tuple(srcs.shape)}, {tuple(proj.shape)}, {tuple(depth.shape)}")
    b, c, h, w = ref.shape
    v = srcs.shape[1]
    want = {"srcs[:3]": (tuple(srcs.shape[:3]), (b, v, c)), "proj": (tuple(proj.shape), (b, v, 12)),
            "depth (B, H, W)": ((depth.shape[0], *depth.shape[2:]), (b, h, w))}
    if weights is not None:
        want["weights"] = (tuple(weights.shape), (b, v, h, w))
    if groups is not None:
        _check_groups(c, groups)
    if gout is not None:
        want["gout"] = (tuple(gout.shape), (b, out_channels if out_channels is not None else c, depth.shape[1], h, w))
    bad = [f"{k} {got} (expected {exp})" for k, (got, exp) in want.items() if got != exp]
    if bad:
        raise ValueError("kernel inputs of other shapes: " + "; ".join(bad))


def _define_ops(backend: str):
    """Define ``costformer::{corr,var}_{fwd,bwd}_<backend>`` and their autograd; returns the
    forward ops ``(corr, var)``.

    corr: ``(ref [B,C,H,W], srcs [B,V,C,Hs,Ws], proj [B,V,12] f32, depth [B,D,H,W] f32,
    weights [B,V,H,W] f32 or None, groups) -> [B,G,D,H,W]``; weights None means V = 1 and no
    normalisation (plain eq. 2). var: ``(ref, srcs, proj, depth) -> [B,C,D,H,W]``.
    """
    lib = "costformer"

    @torch.library.custom_op(f"{lib}::corr_fwd_{backend}", mutates_args=())
    def corr_fwd(ref: torch.Tensor, srcs: torch.Tensor, proj: torch.Tensor, depth: torch.Tensor,
                 weights: Optional[torch.Tensor], groups: int) -> torch.Tensor:
        _check_kernel_inputs(ref, srcs, proj, depth, weights, groups)
        return _kernel_impls(backend)[0](ref, srcs, proj, depth, weights, groups)

    @corr_fwd.register_fake
    def _(ref, srcs, proj, depth, weights, groups):
        _check_kernel_inputs(ref, srcs, proj, depth, weights, groups)
        b, _, h, w = ref.shape
        return ref.new_empty((b, groups, depth.shape[1], h, w))

    @torch.library.custom_op(f"{lib}::corr_bwd_{backend}", mutates_args=())
    def corr_bwd(gout: torch.Tensor, ref: torch.Tensor, srcs: torch.Tensor,
                 proj: torch.Tensor, depth: torch.Tensor, weights: Optional[torch.Tensor],
                 groups: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        _check_kernel_inputs(ref, srcs, proj, depth, weights, groups, gout, groups)
        gref, gsrc, partials = _kernel_impls(backend)[1](gout, ref, srcs, proj, depth, weights, groups)
        gw = view_weight_grad(partials, weights) if weights is not None else ref.new_empty((0,), dtype=torch.float32)
        return gref, gsrc.to(srcs.dtype), gw

    @corr_bwd.register_fake
    def _(gout, ref, srcs, proj, depth, weights, groups):
        gw = torch.empty_like(weights) if weights is not None else ref.new_empty((0,), dtype=torch.float32)
        return torch.empty_like(ref), torch.empty_like(srcs), gw

    def corr_setup(ctx, inputs, output):
        ref, srcs, proj, depth, weights, groups = inputs
        ctx.groups = groups
        ctx.weighted = weights is not None
        ctx.save_for_backward(ref, srcs, proj, depth, weights)

    def corr_backward(ctx, gout):
        ref, srcs, proj, depth, weights = ctx.saved_tensors
        gref, gsrc, gw = call_op(corr_bwd, gout.contiguous(), ref, srcs, proj, depth, weights, ctx.groups)
        return gref, gsrc, None, None, (gw if ctx.weighted else None), None

    corr_fwd.register_autograd(corr_backward, setup_context=corr_setup)

    @torch.library.custom_op(f"{lib}::var_fwd_{backend}", mutates_args=())
    def var_fwd(ref: torch.Tensor, srcs: torch.Tensor, proj: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        _check_kernel_inputs(ref, srcs, proj, depth)
        return _kernel_impls(backend)[2](ref, srcs, proj, depth)

    @var_fwd.register_fake
    def _(ref, srcs, proj, depth):
        _check_kernel_inputs(ref, srcs, proj, depth)
        b, c, h, w = ref.shape
        return ref.new_empty((b, c, depth.shape[1], h, w))

    @torch.library.custom_op(f"{lib}::var_bwd_{backend}", mutates_args=())
    def var_bwd(gout: torch.Tensor, ref: torch.Tensor, srcs: torch.Tensor, proj: torch.Tensor,
                depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _check_kernel_inputs(ref, srcs, proj, depth, gout=gout)
        gref, gsrc = _kernel_impls(backend)[3](gout, ref, srcs, proj, depth)
        return gref, gsrc.to(srcs.dtype)

    @var_bwd.register_fake
    def _(gout, ref, srcs, proj, depth):
        return torch.empty_like(ref), torch.empty_like(srcs)

    def var_setup(ctx, inputs, output):
        ctx.save_for_backward(*inputs)

    def var_backward(ctx, gout):
        ref, srcs, proj, depth = ctx.saved_tensors
        gref, gsrc = call_op(var_bwd, gout.contiguous(), ref, srcs, proj, depth)
        return gref, gsrc, None, None

    var_fwd.register_autograd(var_backward, setup_context=var_setup)
    return corr_fwd, var_fwd


FUSED_OPS = {name: _define_ops(name) for name in ("triton", "cuda")}


def _prepare(ref_feat, src_feats, src_projs, ref_proj, depth, view_weights=None):
    """Contiguous kernel inputs: features as given, projections / depth / weights float32."""
    weights = None if view_weights is None else view_weights.float().contiguous()
    return (ref_feat.contiguous(), src_feats.to(ref_feat.dtype).contiguous(), _projections(src_projs, ref_proj),
            depth.detach().float().contiguous(), weights)


def _fused_group_correlation(backend: str):
    def fn(ref_feat, src_feat, src_proj, ref_proj, depth, groups: int):
        """Fused :func:`group_correlation_reference` (``[B, G, D, H, W]``)."""
        _check_single_view_ranks(ref_feat, src_feat)
        _check_multi_view(ref_feat, src_feat.unsqueeze(1), src_proj.unsqueeze(1), ref_proj, depth)
        _check_groups(ref_feat.shape[1], groups)
        ref, srcs, proj, dep, _ = _prepare(ref_feat, src_feat.unsqueeze(1), src_proj.unsqueeze(1), ref_proj, depth)
        return call_op(FUSED_OPS[backend][0], ref, srcs, proj, dep, None, groups)

    fn.__name__ = f"group_correlation_{backend}"
    return fn


def _fused_view_weighted_correlation(backend: str):
    def fn(ref_feat, src_feats, src_projs, ref_proj, depth, groups: int, view_weights):
        """Fused :func:`view_weighted_correlation_reference`: all views in one pass."""
        _check_multi_view(ref_feat, src_feats, src_projs, ref_proj, depth, view_weights)
        _check_groups(ref_feat.shape[1], groups)
        ref, srcs, proj, dep, weights = _prepare(ref_feat, src_feats, src_projs, ref_proj, depth, view_weights)
        return call_op(FUSED_OPS[backend][0], ref, srcs, proj, dep, weights, groups)

    fn.__name__ = f"view_weighted_correlation_{backend}"
    return fn


def _fused_variance_cost(backend: str):
    def fn(ref_feat, src_feats, src_projs, ref_proj, depth):
        """Fused :func:`variance_cost_reference` (``[B, C, D, H, W]``)."""
        _check_multi_view(ref_feat, src_feats, src_projs, ref_proj, depth)
        ref, srcs, proj, dep, _ = _prepare(ref_feat, src_feats, src_projs, ref_proj, depth)
        return call_op(FUSED_OPS[backend][1], ref, srcs, proj, dep)

    fn.__name__ = f"variance_cost_{backend}"
    return fn


def _common_reason(ref_feat, *tensors) -> Optional[str]:
    if ref_feat.dtype not in _FEATURE_DTYPES:
        return f"features are {ref_feat.dtype}; the fused kernels take float32/bfloat16/float16 (float64: reference)"
    devices = {t.device for t in (ref_feat,) + tensors if isinstance(t, torch.Tensor)}
    if len(devices) != 1:
        return f"inputs on several devices: {sorted(map(str, devices))}"
    return None


def _can_run_triton(ref_feat, *args) -> Optional[str]:
    reason = _common_reason(ref_feat, *args)
    if reason:
        return reason
    return _triton_reason(ref_feat.is_cuda)


@torch.compiler.assume_constant_result
def _triton_reason(on_cuda: bool) -> Optional[str]:
    """Why the Triton kernels cannot run on this device type (``None``: they can). A constant to
    ``torch.compile``, which cannot trace the kernels' first import."""
    return _KERNELS.reason(on_cuda)


# The CUDA kernels address a view's channel planes with 32-bit offsets: Hs·Ws at most this
# (csrc/correlation.h, kMaxSourcePlane).
_CUDA_MAX_SOURCE_PLANE = (1 << 31) // 64


def _can_run_cuda(ref_feat, *args) -> Optional[str]:
    reason = _common_reason(ref_feat, *args)
    if reason:
        return reason
    src = args[0]
    if src.dim() >= 2 and src.shape[-2] * src.shape[-1] > _CUDA_MAX_SOURCE_PLANE:
        return f"source planes of {src.shape[-2]}x{src.shape[-1]} pixels exceed the CUDA kernels' {_CUDA_MAX_SOURCE_PLANE}"
    if not ref_feat.is_cuda:
        return "inputs are not on a CUDA GPU"
    return cuda_unavailable_reason()


def _can_run_cuda_corr(ref_feat, src, src_proj, ref_proj, depth, groups, *rest) -> Optional[str]:
    if groups > 0 and ref_feat.shape[1] // groups > 16:
        return f"C/G = {ref_feat.shape[1] // groups} > 16 channels per group (the CUDA kernel's register budget)"
    return _can_run_cuda(ref_feat, src, src_proj, ref_proj, depth, *rest)


# ============================================================================================
# public ops: the single dispatch point of each
# ============================================================================================
def group_correlation(ref_feat, src_feat, src_proj, ref_proj, depth, groups: int, *, backend=None):
    """Warp one source view and correlate (eqs. 1-2): ``[B, G, D, H, W]``.
    See :func:`group_correlation_reference`; ``backend`` overrides the switch."""
    _, fn = resolve("group_correlation", ref_feat, src_feat, src_proj, ref_proj, depth, groups, backend=backend)
    return fn(ref_feat, src_feat, src_proj, ref_proj, depth, groups)


def view_weighted_correlation(ref_feat, src_feats, src_projs, ref_proj, depth, groups: int, view_weights, *, backend=None):
    """``Σ_i w_i·S_i / (Σ_i w_i + ε)`` over source views: ``[B, G, D, H, W]``.
    See :func:`view_weighted_correlation_reference`."""
    args = (ref_feat, src_feats, src_projs, ref_proj, depth, groups, view_weights)
    _, fn = resolve("view_weighted_correlation", *args, backend=backend)
    return fn(*args)


def variance_cost(ref_feat, src_feats, src_projs, ref_proj, depth, *, backend=None):
    """CasMVSNet's variance cost volume ``[B, C, D, H, W]``. See :func:`variance_cost_reference`."""
    args = (ref_feat, src_feats, src_projs, ref_proj, depth)
    _, fn = resolve("variance_cost", *args, backend=backend)
    return fn(*args)


register("group_correlation", "reference", group_correlation_reference, always)
register("view_weighted_correlation", "reference", view_weighted_correlation_reference, always)
register("variance_cost", "reference", variance_cost_reference, always)
for _backend in ("triton", "cuda"):
    register("group_correlation", _backend, _fused_group_correlation(_backend),
             _can_run_triton if _backend == "triton" else _can_run_cuda_corr)
    register("view_weighted_correlation", _backend, _fused_view_weighted_correlation(_backend),
             _can_run_triton if _backend == "triton" else _can_run_cuda_corr)
    register("variance_cost", _backend, _fused_variance_cost(_backend),
             _can_run_triton if _backend == "triton" else _can_run_cuda)

# `auto` on a GPU: the order measured for this card at the nearest shape
# (costformer/ops/auto_table.json, written by `benchmarks/bench_correlation.py --write-auto`);
# for a card that was never measured, this static order (CUDA first: it needs no JIT compile).
AUTO_ORDER = {
    "group_correlation": ("cuda", "triton"),
    "view_weighted_correlation": ("cuda", "triton"),
    "variance_cost": ("cuda", "triton"),
}


def correlation_size(ref_feat, src, src_proj, ref_proj, depth, groups=None, *rest) -> dict:
    """The shape keys of :mod:`auto_table` entries: C, G, D, H, W and V (source views)."""
    size = {"C": ref_feat.shape[1], "D": depth.shape[1], "H": ref_feat.shape[-2], "W": ref_feat.shape[-1],
            "V": src.shape[1] if src.dim() == 5 else 1}
    if groups is not None:
        size["G"] = groups
    return size


for _op, _order in AUTO_ORDER.items():
    set_auto_order(_op, _order)
    set_auto_chooser(_op, auto_table.chooser(_op, correlation_size, _order))
