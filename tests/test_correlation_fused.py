"""Fused homography warp + group correlation / view-weighted correlation / variance cost
(eqs. 1-2) against the pure-PyTorch references.

CPU: the Triton kernels under TRITON_INTERPRET=1 (set below before the kernels are first
imported; the kernel module is imported lazily by costformer.ops.correlation), float32, small
odd shapes, batch > 1, points behind the camera and samples outside the image; opcheck;
torch.compile(fullgraph=True); float64 gradcheck of the references; nvcc compiles the CUDA
sources. GPU (pytest -m gpu): every benchmark shape, float32 and bfloat16, triton and cuda.
"""
from __future__ import annotations

import math
import os
import shutil
import subprocess
import sysconfig
from pathlib import Path

import pytest
import torch

from conftest import benchmark_module, force_correlation_modes, interpreter_only as interp, rel

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

from costformer import backend as bk  # noqa: E402
from costformer.ops import correlation as corr  # noqa: E402
from costformer.ops.warp import source_pixel_coords  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _rot(a):
    ax, ay, az = a.tolist()
    rx = torch.tensor([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = torch.tensor([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = torch.tensor([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def make_case(b, v, c, h, w, hs, ws, d, dtype=torch.float32, device="cpu"):
    """Random features and cameras; depths span [-0.5, 3] so some points lie behind the
    cameras, and the source views are rotated / translated enough that samples leave the image."""

    def proj(k, r, t):
        m = torch.eye(4)
        m[:3, :3] = k @ r
        m[:3, 3] = k @ t
        return m

    refs, srcs = [], []
    for _ in range(b):
        k = torch.tensor([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
        ks = torch.tensor([[0.9 * ws, 0, ws / 2], [0, 0.9 * ws, hs / 2], [0, 0, 1.0]])
        rr, tr = _rot(torch.randn(3) * 0.1), torch.randn(3) * 0.1
        refs.append(proj(k, rr, tr))
        srcs.append(torch.stack([proj(ks, _rot(torch.randn(3) * 0.15) @ rr, tr + torch.randn(3) * 0.3) for _ in range(v)]))
    t = dict(
        ref=torch.randn(b, c, h, w), srcs=torch.randn(b, v, c, hs, ws), src_projs=torch.stack(srcs),
        ref_proj=torch.stack(refs), depth=torch.rand(b, d, h, w) * 3.5 - 0.5, weights=torch.rand(b, v, h, w) + 0.05,
    )
    return {k: x.to(device, dtype if k in ("ref", "srcs") else torch.float32) for k, x in t.items()}


def run_op(op, t, groups, backend):
    if op == "group":
        return corr.group_correlation(t["ref"], t["srcs"][:, 0], t["src_projs"][:, 0], t["ref_proj"], t["depth"],
                                      groups, backend=backend)
    if op == "view_weighted":
        return corr.view_weighted_correlation(t["ref"], t["srcs"], t["src_projs"], t["ref_proj"], t["depth"],
                                              groups, t["weights"], backend=backend)
    return corr.variance_cost(t["ref"], t["srcs"], t["src_projs"], t["ref_proj"], t["depth"], backend=backend)


def grad_keys(op):
    return ("ref", "srcs", "weights") if op == "view_weighted" else ("ref", "srcs")


def check_against_reference(op, t, groups, backend, tol_fwd, tol_bwd, ref_t=None):
    """Forward and feature / weight gradients of ``backend`` vs the reference (on ``ref_t``,
    default the same inputs)."""
    ref_t = ref_t or t
    for k in grad_keys(op):
        t[k] = t[k].detach().requires_grad_(True)
        ref_t[k] = ref_t[k].detach().requires_grad_(True)
    out = run_op(op, t, groups, backend)
    expect = run_op(op, ref_t, groups, "reference")
    assert out.shape == expect.shape and out.dtype == t["ref"].dtype
    assert torch.isfinite(out).all()
    err = rel(out, expect)
    assert err < tol_fwd, f"{op} {backend} forward rel err {err:.2e}"
    gout = torch.randn(expect.shape, dtype=expect.dtype, device=expect.device)
    grads = torch.autograd.grad(out, [t[k] for k in grad_keys(op)], gout.to(out.dtype))
    grads_ref = torch.autograd.grad(expect, [ref_t[k] for k in grad_keys(op)], gout)
    for k, g, gr in zip(grad_keys(op), grads, grads_ref):
        assert g.shape == gr.shape and torch.isfinite(g).all()
        e = rel(g, gr)
        assert e < tol_bwd, f"{op} {backend} grad {k} rel err {e:.2e}"
    return err


def agreeing_views_weight_grad_error(backend, dtype, shape=(1, 3, 16, 4, 5, 6, 6, 5, 4)):
    """Relative error of ``backend``'s view-weight gradient where the source views nearly agree (one
    view plus 1 % noise, the same camera): the true gradient is small beside each view's term, so
    an error of the output's 16-bit rounding (which a backward subtracting the stored output
    makes) shows; the float64 reference runs on the same ``dtype``-valued inputs."""
    b, v, c, g, h, w, hs, ws, d = shape
    t = make_case(b, v, c, h, w, hs, ws, d)
    t["srcs"] = t["srcs"][:, :1] + 0.01 * torch.randn_like(t["srcs"])
    t["src_projs"] = t["src_projs"][:, :1].expand_as(t["src_projs"]).contiguous()
    t["ref"], t["srcs"] = t["ref"].to(dtype), t["srcs"].to(dtype)
    t["weights"].requires_grad_(True)
    out = run_op("view_weighted", t, g, backend)
    gout = torch.randn(out.shape).to(out.dtype)  # the reference gets the same rounded values
    (gw,) = torch.autograd.grad(out, [t["weights"]], gout)
    t64 = {k: x.detach().double() for k, x in t.items()}
    t64["weights"].requires_grad_(True)
    expect = run_op("view_weighted", t64, g, "reference")
    (gw64,) = torch.autograd.grad(expect, [t64["weights"]], gout.double())
    assert torch.isfinite(gw).all()
    return rel(gw, gw64)


CPU_SHAPES = [
    # b, v, c, g, h, w, hs, ws, d
    (2, 3, 8, 4, 5, 7, 6, 9, 3),   # odd sizes, batch 2, source larger than reference
    (1, 2, 12, 3, 6, 5, 4, 7, 2),  # C/G = 3 (not a power of two), source smaller
]


@interp
@pytest.mark.parametrize("op", ["group", "view_weighted", "variance"])
@pytest.mark.parametrize("shape", CPU_SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_triton_interpreter_matches_reference(op, shape):
    b, v, c, g, h, w, hs, ws, d = shape
    t = make_case(b, v, c, h, w, hs, ws, d)
    # the inputs exercise both special cases: behind the camera and outside the image
    x, y, valid = source_pixel_coords(t["src_projs"][:, 0], t["ref_proj"], t["depth"])
    inside = valid & (x > -1) & (x < ws) & (y > -1) & (y < hs)
    assert 0 < (~valid).sum() and 0 < (valid & ~inside).sum() and 0 < inside.sum()
    check_against_reference(op, t, g, "triton", 1e-5, 1e-5)


@interp
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_triton_view_weight_gradient_where_views_agree(dtype):
    """The view-weight gradient comes from float32 sums only (``corr.view_weight_grad``), never
    from the stored 16-bit output: where the views nearly agree its error stays near float32's."""
    assert agreeing_views_weight_grad_error("triton", dtype) < 1e-3


def test_view_weight_grad_is_the_quotient_rule():
    """``view_weight_grad`` of the kernels' partials is autograd's gradient of Σ w S / (Σ w + ε)."""
    sims = torch.randn(2, 3, 4, 5, 6, 7, dtype=torch.float64)  # [B, V, G, D, H, W]
    w = (torch.rand(2, 3, 6, 7, dtype=torch.float64) + 0.05).requires_grad_(True)
    gout = torch.randn(2, 4, 5, 6, 7, dtype=torch.float64)
    out = (sims * w[:, :, None, None]).sum(1) / (w.sum(1) + corr.VIEW_WEIGHT_EPS)[:, None, None]
    (expect,) = torch.autograd.grad(out, [w], gout)
    inv_den = 1 / (w.detach().sum(1, keepdim=True) + corr.VIEW_WEIGHT_EPS)
    partials = (gout[:, None] * sims).sum((2, 3)) * inv_den
    assert rel(corr.view_weight_grad(partials, w.detach()), expect) < 1e-12


@interp
def test_triton_interpreter_poisoned_output_fully_written(monkeypatch):
    """Outputs start as NaN: every element must be written by the kernels."""
    def poisoned(real):
        def alloc(*args, **kwargs):
            out = real(*args, **kwargs)
            return out.fill_(float("nan")) if out.is_floating_point() else out

        return alloc

    t = make_case(2, 2, 8, 5, 7, 6, 9, 3)
    monkeypatch.setattr(torch, "empty", poisoned(torch.empty))
    monkeypatch.setattr(torch, "empty_like", poisoned(torch.empty_like))
    for op in ("view_weighted", "variance"):
        check_against_reference(op, dict(t), 4, "triton", 1e-5, 1e-5)


def _kernel_args(t, weighted=True, groups=4):
    ref, srcs, proj, dep, w = corr._prepare(t["ref"], t["srcs"], t["src_projs"], t["ref_proj"], t["depth"],
                                            t["weights"] if weighted else None)
    return ref, srcs, proj, dep, w


@interp
def test_triton_opcheck():
    t = make_case(2, 2, 8, 4, 5, 5, 6, 3)
    ref, srcs, proj, dep, w = _kernel_args(t)
    corr_op, var_op = corr.FUSED_OPS["triton"]
    ref.requires_grad_(True)
    srcs.requires_grad_(True)
    w.requires_grad_(True)
    torch.library.opcheck(corr_op, (ref, srcs, proj, dep, w, 4))
    torch.library.opcheck(corr_op, (ref, srcs[:, :1].detach().requires_grad_(True), proj[:, :1], dep, None, 2))
    torch.library.opcheck(var_op, (ref, srcs, proj, dep))
    # a non-contiguous incoming gradient
    out = corr_op(ref, srcs, proj, dep, w, 4)
    gout = torch.randn(out.shape[::-1]).permute(4, 3, 2, 1, 0)
    g = torch.autograd.grad(out, (ref, srcs, w), gout)
    g2 = torch.autograd.grad(corr_op(ref, srcs, proj, dep, w, 4), (ref, srcs, w), gout.contiguous())
    for a, b in zip(g, g2):
        assert rel(a, b) < 1e-6


def test_registered_ops_refuse_inputs_that_disagree_in_shape():
    """The kernels index projections, weights, depth and gradients by the sizes of ref, srcs and
    depth: the ops (and their fake implementations) refuse any that disagree before a kernel runs."""
    t = make_case(2, 3, 8, 4, 5, 5, 6, 3)
    ref, srcs, proj, dep, w = _kernel_args(t)
    for backend in ("triton", "cuda"):
        corr_op, var_op = corr.FUSED_OPS[backend]
        cases = [((ref, srcs, proj, dep, w[:, :1], 4), "weights"), ((ref, srcs, proj[:, :1], dep, w, 4), "proj"),
                 ((ref, srcs, proj, dep[:1], w, 4), "depth"), ((ref, srcs, proj, dep[..., :3], w, 4), "depth"),
                 ((ref, srcs[:, :, :4], proj, dep, w, 4), "srcs"), ((ref, srcs, proj, dep, w, 3), "groups")]
        for args, needle in cases:
            with pytest.raises(ValueError, match=needle):
                corr_op(*args)
        with pytest.raises(ValueError, match="proj"):
            var_op(ref, srcs, proj[:, :1], dep)
        bwd = getattr(torch.ops.costformer, f"corr_bwd_{backend}")
        gout = torch.randn(2, 4, dep.shape[1], 4, 5)
        with pytest.raises(ValueError, match="gout"):
            bwd(gout[:, :2], ref, srcs, proj, dep, w, 4)
        with pytest.raises(ValueError, match="gout"):
            getattr(torch.ops.costformer, f"var_bwd_{backend}")(gout, ref, srcs, proj, dep)  # C = 8 channels, not 4


def test_an_interrupted_cuda_build_records_nothing(monkeypatch):
    """A build stopped by Ctrl-C leaves no "built, no error" state behind: the next call builds again."""
    monkeypatch.setattr(corr, "_CUDA", {})

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(corr, "_build_cuda_extension", interrupted)
    with pytest.raises(KeyboardInterrupt):
        corr.cuda_extension()
    assert "module" not in corr._CUDA
    monkeypatch.setattr(corr, "_build_cuda_extension", lambda: (None, "no CUDA GPU"))
    assert corr.cuda_extension() is None and corr._CUDA["error"] == "no CUDA GPU"


def test_extensions_of_other_trees_build_apart(tmp_path, monkeypatch):
    """The package's extension and one of another csrc tree under another module name (as
    benchmarks/ab_csrc.py builds) get build folders of their own, the other tree's flags on both
    compilers, and the package's its plain flags."""
    from torch.utils import cpp_extension

    calls = []
    monkeypatch.setattr(cpp_extension, "load", lambda **kw: calls.append(kw) or kw["name"])
    monkeypatch.setenv("COSTFORMER_BUILD_DIR", str(tmp_path))
    assert corr.load_extension(corr._csrc_dir()) == "costformer_correlation_cuda"
    other = tmp_path / "csrc"
    assert corr.load_extension(other, name="cf_other", flags=("-Dcostformer=cf_other",)) == "cf_other"
    own, theirs = calls
    assert Path(own["build_directory"]).parent == tmp_path and Path(own["build_directory"]).is_dir()
    assert theirs["build_directory"] == own["build_directory"] + "_cf_other"
    assert own["extra_cflags"] == ["-O3"] and own["extra_cuda_cflags"] == ["-O3", "-lineinfo"]
    assert theirs["extra_cflags"][-1] == theirs["extra_cuda_cflags"][-1] == "-Dcostformer=cf_other"
    assert theirs["sources"] == [str(other / "correlation.cpp"), str(other / "correlation_kernels.cu")]
    assert theirs["extra_include_paths"] == [str(other)]


def test_a_stale_cuda_build_lock_is_removed(tmp_path):
    import os
    import time

    lock = tmp_path / "lock"
    lock.write_text("")
    assert not corr.remove_stale_build_lock(tmp_path) and lock.exists()  # a build may hold it now
    old = time.time() - corr.STALE_LOCK_S - 5
    os.utime(lock, (old, old))
    with pytest.warns(UserWarning, match="removing the build lock"):
        assert corr.remove_stale_build_lock(tmp_path)
    assert not lock.exists() and not corr.remove_stale_build_lock(tmp_path)


@interp
def test_triton_compile_fullgraph():
    t = make_case(1, 2, 8, 4, 5, 5, 6, 3)
    for k in ("ref", "srcs", "weights"):
        t[k].requires_grad_(True)

    def f(ref, srcs, src_projs, ref_proj, depth, weights):
        a = corr.view_weighted_correlation(ref, srcs, src_projs, ref_proj, depth, 4, weights, backend="triton")
        b = corr.variance_cost(ref, srcs, src_projs, ref_proj, depth, backend="triton")
        return a.sum() + (b * b).sum()

    args = (t["ref"], t["srcs"], t["src_projs"], t["ref_proj"], t["depth"], t["weights"])
    compiled = torch.compile(f, fullgraph=True, backend="aot_eager")
    loss_c = compiled(*args)
    grads_c = torch.autograd.grad(loss_c, (t["ref"], t["srcs"], t["weights"]))
    loss_e = f(*args)
    grads_e = torch.autograd.grad(loss_e, (t["ref"], t["srcs"], t["weights"]))
    assert rel(loss_c, loss_e) < 1e-6
    for a, b in zip(grads_c, grads_e):
        assert rel(a, b) < 1e-5


@interp
def test_no_gradient_to_depth_and_projections():
    t = make_case(1, 2, 8, 4, 5, 5, 6, 3)
    for k in ("ref", "depth", "src_projs", "ref_proj"):
        t[k].requires_grad_(True)
    out = run_op("view_weighted", t, 4, "triton")
    out.sum().backward()
    assert t["ref"].grad is not None and t["ref"].grad.abs().sum() > 0
    assert t["depth"].grad is None and t["src_projs"].grad is None and t["ref_proj"].grad is None


def test_projections_stay_float32_under_autocast():
    """bf16 autocast would run the projection matmul in bf16 (found on the H100: the CUDA kernel
    refused the bf16 projections); the fused ops' geometry is computed in fp32 whatever autocast says."""
    t = make_case(2, 3, 8, 4, 5, 5, 6, 3)
    plain = corr._projections(t["src_projs"], t["ref_proj"])
    with torch.autocast("cpu", torch.bfloat16):
        auto = corr._projections(t["src_projs"], t["ref_proj"])
    assert auto.dtype == torch.float32 and torch.equal(auto, plain)


def test_backend_switch_reasons():
    t = make_case(1, 2, 8, 4, 5, 5, 6, 3)
    args = (t["ref"], t["srcs"], t["src_projs"], t["ref_proj"], t["depth"], 4, t["weights"])
    # auto stays on the reference off the GPU
    assert bk.resolve("view_weighted_correlation", *args)[0] == "reference"
    with pytest.raises(bk.BackendUnavailable, match="not on a CUDA GPU|no CUDA"):
        corr.view_weighted_correlation(*args, backend="cuda")
    t64 = {k: x.double() for k, x in t.items()}
    args64 = (t64["ref"], t64["srcs"], t64["src_projs"], t64["ref_proj"], t64["depth"], 4, t64["weights"])
    reason = bk._REGISTRY["view_weighted_correlation"]["triton"].can_run(*args64)
    assert reason and "float64" in str(reason)
    for op in ("group_correlation", "view_weighted_correlation", "variance_cost"):
        assert {"reference", "triton", "cuda"} <= set(bk.available(op))
    # shape errors are raised by the fused path too, not hidden
    if os.environ.get("TRITON_INTERPRET") == "1":
        with pytest.raises(ValueError):
            corr.view_weighted_correlation(*args[:5], 3, t["weights"], backend="triton")


def test_variance_reference_is_population_variance():
    """Independent formulation: torch.var over the stacked V+1 views."""
    t = make_case(2, 3, 6, 5, 7, 6, 9, 4, dtype=torch.float64)
    t = {k: x.double() for k, x in t.items()}
    got = corr.variance_cost_reference(t["ref"], t["srcs"], t["src_projs"], t["ref_proj"], t["depth"])
    from costformer.ops.warp import homography_warp_reference

    d = t["depth"].shape[1]
    views = [t["ref"].unsqueeze(2).expand(-1, -1, d, -1, -1)]
    views += [homography_warp_reference(t["srcs"][:, i], t["src_projs"][:, i], t["ref_proj"], t["depth"])
              for i in range(3)]
    expect = torch.stack(views).var(0, unbiased=False)
    assert rel(got, expect) < 1e-12


def test_gradcheck_references_float64():
    t = make_case(1, 2, 4, 3, 4, 4, 5, 2)
    t = {k: x.double() for k, x in t.items()}
    t["depth"] = torch.rand(1, 2, 3, 4, dtype=torch.float64) * 2 + 0.7
    ref = t["ref"].requires_grad_(True)
    srcs = t["srcs"].requires_grad_(True)
    w = t["weights"].requires_grad_(True)
    sp, rp, dep = t["src_projs"], t["ref_proj"], t["depth"]
    assert torch.autograd.gradcheck(lambda a, s: corr.group_correlation_reference(a, s, sp[:, 0], rp, dep, 2),
                                    (ref, srcs[:, 0].detach().requires_grad_(True)))
    assert torch.autograd.gradcheck(
        lambda a, s, ww: corr.view_weighted_correlation_reference(a, s, sp, rp, dep, 2, ww), (ref, srcs, w))
    assert torch.autograd.gradcheck(lambda a, s: corr.variance_cost_reference(a, s, sp, rp, dep), (ref, srcs))


NVCC = shutil.which("nvcc") or ("/usr/local/bin/nvcc" if os.path.exists("/usr/local/bin/nvcc") else None)


@pytest.mark.skipif(NVCC is None, reason="nvcc not found")
def test_cuda_kernels_compile_with_nvcc(tmp_path):
    """The kernels (no torch headers) compile for sm_90 with no errors, no spills."""
    src = REPO / "csrc" / "correlation_kernels.cu"
    res = subprocess.run([NVCC, "-c", "-O3", "-arch=sm_90", "-Xptxas", "-v", str(src), "-o", str(tmp_path / "k.o")],
                         capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (tmp_path / "k.o").stat().st_size > 0
    assert "spill stores" not in res.stderr or all(
        "0 bytes spill stores" in line for line in res.stderr.splitlines() if "spill stores" in line)


@pytest.mark.skipif(shutil.which("g++") is None, reason="no host C++ compiler")
def test_cuda_binding_compiles_against_torch_headers():
    """The torch binding needs no CUDA headers: syntax-check it with the host compiler."""
    from torch.utils import cpp_extension

    inc = [f"-I{p}" for p in cpp_extension.include_paths()] + [f"-I{sysconfig.get_paths()['include']}",
                                                               f"-I{REPO / 'csrc'}"]
    res = subprocess.run(["g++", "-std=c++20", "-fsyntax-only", "-w", *inc, "-DTORCH_EXTENSION_NAME=costformer_test",
                          str(REPO / "csrc" / "correlation.cpp")], capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]


# ============================================================================================
# GPU: every benchmark shape, float32 and bfloat16, both fused backends
# ============================================================================================
def _bench_module():
    return benchmark_module("bench_correlation")


def _poison_allocator():
    """Fill the caching allocator's free blocks with NaN so unwritten outputs show."""
    free = torch.cuda.mem_get_info()[0]
    x = torch.empty(int(min(free * 0.3, 8e9)) // 4, device="cuda")
    x.fill_(float("nan"))
    del x


def test_cuda_backward_plan():
    """The CUDA backward's splits (no GPU needed: the plan is host arithmetic)."""
    plan = corr.cuda_backward_plan
    # the default is split + channels-last (the fastest measured), neither when asked
    assert plan(124416, 4, 32, True) == plan(124416, 4, 32, True, mode="split,cl") == dict(vsplit=1, dchunk=16, cl=True)
    assert plan(124416, 4, 32, True, mode="plain") == dict(vsplit=0, dchunk=32, cl=False)
    # PatchmatchNet stage 3 at 1152x864 (B1 G8 144x108): 124k threads -> the views, then 2 chunks
    p = plan(124416, 4, 32, True, mode="split")
    assert p == dict(vsplit=1, dchunk=16, cl=False)
    assert 4 * 124416 * (32 // p["dchunk"]) >= corr._BWD_TARGET_THREADS
    # enough threads already (stage 1, 995k): no split; channels-last only where 4-wide fits
    assert plan(995328, 4, 8, True, mode="split,cl") == dict(vsplit=0, dchunk=8, cl=True)
    assert plan(995328, 4, 8, False, mode="cl")["cl"] is False
    # chunks keep at least _BWD_MIN_CHUNK hypotheses; no view split for the variance
    p = plan(1000, 4, 6, True, mode="split", view_split=False)
    assert p["vsplit"] == 0 and p["dchunk"] >= min(6, corr._BWD_MIN_CHUNK)
    assert plan(1000, 1, 48, True, mode="split")["vsplit"] == 0  # one view: nothing to split
    with pytest.raises(ValueError, match="backward's mode"):
        plan(1000, 4, 8, True, mode="fast")


def test_cuda_forward_mode():
    """The CUDA forward of a shape (host logic: no GPU needed)."""
    assert corr.cuda_forward_mode() == "group"  # no shape given
    # the measured rule: all groups per thread at PatchmatchNet's stages 2 and 3 (G 8, C/G 4 or 8, 4 sources)
    assert corr.cuda_forward_mode(groups=8, channels_per_group=8, source_views=4) == "all_groups"
    assert corr.cuda_forward_mode(groups=8, channels_per_group=4, source_views=4) == "all_groups"
    assert corr.cuda_forward_mode(groups=4, channels_per_group=4, source_views=4) == "group"  # stage 1
    assert corr.cuda_forward_mode(groups=8, channels_per_group=8, source_views=1) == "group"  # one source view
    assert corr.cuda_forward_mode(groups=8, channels_per_group=16, source_views=4) == "group"  # untimed C/G
    assert corr.cuda_forward_mode("all_groups") == "all_groups"
    with pytest.raises(ValueError, match="forward's mode"):
        corr.cuda_forward_mode("fast")
    assert [corr.cuda_forward_code(m, 4) for m in ("group", "all_groups")] == [0, 1]


CUDA_BWD_MODES = ("plain", "split", "cl", "split,cl")
# (backend, backward plan, forward) of the GPU tests: every backward plan, and the all-groups
# forward with the default backward (conftest.force_correlation_modes)
GPU_MODES = ([("triton", "plain", "group")] + [("cuda", m, "group") for m in CUDA_BWD_MODES]
             + [("cuda", "split,cl", "all_groups")])


@pytest.mark.gpu
@pytest.mark.parametrize("case_idx", range(8))
def test_gpu_benchmark_shapes(case_idx, monkeypatch):
    bench = _bench_module()
    case = bench.CASES[case_idx]
    op = case[1]
    # float64 reference on the GPU
    t64 = bench.make_inputs(case, torch.float64, "cuda", seed=3)
    for k in grad_keys(op if op != "group" else "group"):
        t64[k].requires_grad_(True)
    out64 = bench.call(op, t64)
    gout = torch.randn_like(out64)
    grads64 = torch.autograd.grad(out64, [t64[k] for k in grad_keys(op)], gout)
    for dtype in (torch.float32, torch.bfloat16):
        t = bench.make_inputs(case, dtype, "cuda", seed=3)
        for k in grad_keys(op):
            t[k].requires_grad_(True)
        eager = bench.call(op, t)
        eager_err = rel(eager, out64)
        eager_g = torch.autograd.grad(eager, [t[k] for k in grad_keys(op)], gout.to(dtype))
        del eager
        for backend, mode, fwd_mode in GPU_MODES:
            force_correlation_modes(monkeypatch, mode, fwd_mode)
            _poison_allocator()
            out = bench.call(op, t, backend=backend)
            label = backend if backend == "triton" else f"cuda[{mode}, fwd {fwd_mode}]"
            assert torch.isfinite(out).all(), f"{case[0]} {dtype} {label}: non-finite output"
            err = rel(out, out64)
            # fp32: within 10x eager's error (floor 1e-4). Measured on an H100: the fused kernels and
            # torch.compile of the reference agree at 2e-5..1e-4, eager grid_sample is ~4x closer to
            # float64; one fp32 ulp of a pixel coordinate near x = 1000 is 6e-5 px.
            tol = min(max(10 * eager_err, 1e-4), 1e-3) if dtype == torch.float32 else max(2 * eager_err, 5e-3)
            assert err < tol, f"{case[0]} {dtype} {label}: fwd err {err:.2e} (eager {eager_err:.2e})"
            grads = torch.autograd.grad(out, [t[k] for k in grad_keys(op)], gout.to(dtype))
            for k, g, g64, ge in zip(grad_keys(op), grads, grads64, eager_g):
                e, ee = rel(g, g64), rel(ge, g64)
                gtol = min(max(10 * ee, 1e-4), 1e-3) if dtype == torch.float32 else max(2 * ee, 1e-2)
                assert e < gtol, f"{case[0]} {dtype} {label} grad {k}: {e:.2e} (eager {ee:.2e})"
            del out, grads


@pytest.mark.gpu
def test_gpu_opcheck_compile_and_auto(monkeypatch):
    t = make_case(2, 3, 16, 9, 13, 11, 14, 5, device="cuda")
    for backend, mode, fwd_mode in GPU_MODES:
        force_correlation_modes(monkeypatch, mode, fwd_mode)
        ref, srcs, proj, dep, w = _kernel_args(t)
        corr_op, var_op = corr.FUSED_OPS[backend]
        for x in (ref, srcs, w):
            x.requires_grad_(True)
        torch.library.opcheck(corr_op, (ref, srcs, proj, dep, w, 4))
        torch.library.opcheck(corr_op, (ref, srcs[:, :1].detach().requires_grad_(True), proj[:, :1], dep, None, 8))
        torch.library.opcheck(var_op, (ref, srcs, proj, dep))
        for op in ("group", "view_weighted", "variance"):
            check_against_reference(op, dict(t), 4, backend, 1e-5, 1e-5)

    def f(ref, srcs, src_projs, ref_proj, depth, weights):
        a = corr.view_weighted_correlation(ref, srcs, src_projs, ref_proj, depth, 4, weights)
        return a.square().mean() + corr.variance_cost(ref, srcs, src_projs, ref_proj, depth).mean()

    for k in ("ref", "srcs", "weights"):
        t[k] = t[k].detach().requires_grad_(True)
    args = (t["ref"], t["srcs"], t["src_projs"], t["ref_proj"], t["depth"], t["weights"])
    assert bk.resolve("view_weighted_correlation", *args[:5], 4, args[5])[0] in ("cuda", "triton")
    lc = torch.compile(f, fullgraph=True)(*args)
    gc = torch.autograd.grad(lc, (t["ref"], t["srcs"], t["weights"]))
    with bk.use_backend("reference"):
        le = f(*args)
    ge = torch.autograd.grad(le, (t["ref"], t["srcs"], t["weights"]))
    assert rel(lc, le) < 1e-5
    for a, b in zip(gc, ge):
        assert rel(a, b) < 1e-5
