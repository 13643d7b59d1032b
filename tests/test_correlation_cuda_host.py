"""The CUDA C++ correlation kernels (csrc/correlation_kernels.cu) run on the CPU against the
PyTorch references.

A host C++ compiler builds the kernels and their launchers against the shim headers of
tests/cuda_host/ (``-DCOSTFORMER_HOST_EMULATION``: each launch runs its grid as a loop over blocks
and threads); ``HostExtension`` gives them the binding's interface (csrc/correlation.cpp), so the
whole ``cuda`` backend of :mod:`costformer.ops.correlation` (launch plans, buffers, channels-last
copies, the autograd of the custom ops) runs on CPU tensors. What this cannot check: the GPU's
memory model (the atomics are serial here), the sm_90 vector atomics (the shim compiles the
scalar path) and speed; the GPU tests (``pytest -m gpu``) cover those.
"""
from __future__ import annotations

import contextlib
import ctypes
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from conftest import force_correlation_modes

from costformer import backend as bk
from costformer.ops import correlation as corr
from test_correlation_fused import agreeing_views_weight_grad_error, check_against_reference, make_case, rel

REPO = Path(__file__).resolve().parents[1]
HOST = REPO / "tests" / "cuda_host"
pytestmark = pytest.mark.skipif(shutil.which("g++") is None, reason="no host C++ compiler")

_DTYPES = {torch.float32: 0, torch.bfloat16: 1, torch.float16: 2}
_P, _I = ctypes.c_void_p, ctypes.c_int
_SIGNATURES = {  # the C interface of tests/cuda_host/harness.cpp
    "cf_corr_forward": [_I] + [_P] * 6 + [_I] * 10,
    "cf_corr_backward": [_I] + [_P] * 9 + [_I] * 12,
    "cf_var_forward": [_I] + [_P] * 5 + [_I] * 8,
    "cf_var_backward": [_I] + [_P] * 7 + [_I] * 10,
}


@pytest.fixture(scope="module")
def host_lib(tmp_path_factory):
    lib = tmp_path_factory.mktemp("cuda_host") / "libcorr_host.so"
    cmd = ["g++", "-std=c++17", "-O1", "-shared", "-fPIC", "-Wall", "-Werror", "-Wno-unknown-pragmas",
           "-DCOSTFORMER_HOST_EMULATION", f"-I{HOST / 'include'}", f"-I{REPO / 'csrc'}",
           str(HOST / "harness.cpp"), "-o", str(lib)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    dll = ctypes.CDLL(str(lib))
    for name, args in _SIGNATURES.items():
        getattr(dll, name).argtypes, getattr(dll, name).restype = args, _I
    return dll


def _ptr(t):
    return None if t is None else t.data_ptr()


class HostExtension:
    """``csrc/correlation.cpp``'s four functions (same arguments, same checks of layout and
    alignment) over the host-compiled kernels; a nonzero return code raises, as the binding does.
    Every buffer the kernels must write whole (not the zero-initialised atomic targets) is filled
    with NaN first, so an element they miss fails the comparison with the reference."""

    def __init__(self, lib):
        self.lib = lib

    @staticmethod
    def _check(proj, hs, ws, *tensors):
        for t in tensors:
            assert t is None or t.is_contiguous()
        assert proj.data_ptr() % 16 == 0, "proj must be 16-byte aligned"
        assert hs * ws <= corr._CUDA_MAX_SOURCE_PLANE

    @staticmethod
    def _rc(rc, what):
        if rc != 0:
            raise RuntimeError(f"costformer cuda correlation: {what} failed with CUDA error {rc}")

    def corr_forward(self, ref, src, proj, depth, weights, out, groups, all_groups, stream):
        scl = all_groups == 2
        hs, ws = (src.shape[2], src.shape[3]) if scl else (src.shape[3], src.shape[4])
        assert src.shape[4 if scl else 2] == ref.shape[1]
        self._check(proj, hs, ws, ref, src, depth, weights, out)
        out.fill_(float("nan"))
        b, c, h, w = ref.shape
        self._rc(self.lib.cf_corr_forward(_DTYPES[ref.dtype], _ptr(ref), _ptr(src), _ptr(proj), _ptr(depth),
                                          _ptr(weights), _ptr(out), b, c, h, w, hs, ws, depth.shape[1], src.shape[1],
                                          groups, all_groups), "corr_forward")

    def corr_backward(self, gout, ref, src, proj, depth, weights, gref, gsrc, gw, groups, vsplit, dchunk, cl,
                      stream):
        self._check(proj, src.shape[3], src.shape[4], gout, ref, src, depth, weights, gref, gsrc, gw)
        assert gsrc.dtype == torch.float32 and gsrc.numel() == src.numel()
        chunks = -(-depth.shape[1] // dchunk)
        if (src.shape[1] if vsplit else 1) * chunks == 1:  # unsplit: stored, not accumulated
            gref.fill_(float("nan"))
        if gw is not None and chunks == 1:
            gw.fill_(float("nan"))
        b, c, h, w = ref.shape
        self._rc(self.lib.cf_corr_backward(_DTYPES[ref.dtype], _ptr(gout), _ptr(ref), _ptr(src),
                                           _ptr(proj), _ptr(depth), _ptr(weights), _ptr(gref), _ptr(gsrc), _ptr(gw),
                                           b, c, h, w, src.shape[3], src.shape[4], depth.shape[1], src.shape[1],
                                           groups, vsplit, dchunk, int(cl)), "corr_backward")

    def var_forward(self, ref, src, proj, depth, out, stream):
        self._check(proj, src.shape[3], src.shape[4], ref, src, depth, out)
        out.fill_(float("nan"))
        b, c, h, w = ref.shape
        self._rc(self.lib.cf_var_forward(_DTYPES[ref.dtype], _ptr(ref), _ptr(src), _ptr(proj), _ptr(depth),
                                         _ptr(out), b, c, h, w, src.shape[3], src.shape[4], depth.shape[1],
                                         src.shape[1]), "var_forward")

    def var_backward(self, gout, ref, src, proj, depth, gref, gsrc, dchunk, cl, stream):
        self._check(proj, src.shape[3], src.shape[4], gout, ref, src, depth, gref, gsrc)
        if -(-depth.shape[1] // dchunk) == 1:
            gref.fill_(float("nan"))
        b, c, h, w = ref.shape
        self._rc(self.lib.cf_var_backward(_DTYPES[ref.dtype], _ptr(gout), _ptr(ref), _ptr(src), _ptr(proj),
                                          _ptr(depth), _ptr(gref), _ptr(gsrc), b, c, h, w, src.shape[3],
                                          src.shape[4], depth.shape[1], src.shape[1], dchunk, int(cl)),
                 "var_backward")


@pytest.fixture
def host_cuda(host_lib, monkeypatch):
    """The ``cuda`` backend on CPU tensors through :class:`HostExtension`."""
    monkeypatch.setattr(corr, "cuda_extension", lambda: HostExtension(host_lib))
    monkeypatch.setattr(corr, "_stream", lambda t: 0)
    monkeypatch.setattr(torch.cuda, "device", lambda device: contextlib.nullcontext())
    for op in ("group_correlation", "view_weighted_correlation", "variance_cost"):
        impl = bk._REGISTRY[op]["cuda"]
        monkeypatch.setitem(bk._REGISTRY[op], "cuda", bk.Implementation(impl.fn, lambda *a, **k: None))
    return monkeypatch


SHAPES = [
    # b, v, c, g, h, w, hs, ws, d: C/G of 4 and 8 (the all-groups kernels' instances, 6 groups: a
    # partial pass of 4), 3 (odd: one thread per group), 16 (the largest); batch 2, odd sizes
    (2, 3, 16, 4, 5, 7, 6, 9, 3),
    (1, 2, 48, 6, 4, 6, 7, 5, 2),
    (1, 2, 12, 4, 6, 5, 4, 7, 2),
    (1, 2, 32, 2, 3, 4, 5, 4, 3),
]
TOL = {torch.float32: (2e-5, 5e-5), torch.bfloat16: (1.5e-2, 2e-2), torch.float16: (2e-3, 3e-3)}


def _case(shape, dtype):
    b, v, c, g, h, w, hs, ws, d = shape
    t32 = make_case(b, v, c, h, w, hs, ws, d)
    t = {k: (x.to(dtype) if k in ("ref", "srcs") else x.clone()) for k, x in t32.items()}
    ref_t = {k: (x.float() if k in ("ref", "srcs") else x.clone()) for k, x in t.items()}
    return t, ref_t, g


@pytest.mark.parametrize("fwd", ["group", "all_groups"])
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_view_weighted_forward_modes(host_cuda, fwd, shape):
    force_correlation_modes(host_cuda, "split,cl", fwd)
    t, ref_t, g = _case(shape, torch.float32)
    check_against_reference("view_weighted", t, g, "cuda", *TOL[torch.float32], ref_t=ref_t)


@pytest.mark.parametrize("bwd", ["plain", "split", "cl", "split,cl"])
@pytest.mark.parametrize("op", ["group", "view_weighted", "variance"])
def test_backward_modes(host_cuda, op, bwd):
    force_correlation_modes(host_cuda, bwd)
    # 12 hypotheses: "split" chunks them (at most D // 4 chunks: 6 would leave one) and the views,
    # as at the coarse PatchmatchNet stages
    t, ref_t, g = _case((2, 3, 16, 4, 5, 6, 7, 6, 12), torch.float32)
    host_cuda.setattr(corr, "_BWD_TARGET_THREADS", 1 << 12)
    d = t["depth"].shape[1]
    plan = corr.cuda_backward_plan(2 * 4 * 5 * 6, 2, d, True)
    if "split" in bwd and op != "variance":
        assert plan["dchunk"] < d  # the chunked paths run
    check_against_reference(op, t, g, "cuda", *TOL[torch.float32], ref_t=ref_t)


def consecutive_same_cell_fraction(t) -> float:
    """Of the (view, pixel, hypothesis > 0) samples with a corner in the image, the fraction whose
    source cell (top-left corner) is the previous hypothesis' cell: what the backward sums in
    registers before it scatters (csrc/correlation_kernels.cu, ``PendingScatter``)."""
    proj = corr._projections(t["src_projs"], t["ref_proj"]).view(*t["src_projs"].shape[:2], 3, 4)
    depth = t["depth"]
    h, w = depth.shape[-2:]
    hs, ws = t["srcs"].shape[-2:]
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    pix = torch.stack([xx, yy, torch.ones_like(xx)])  # [3, h, w]
    ray = torch.einsum("bvij,jhw->bvihw", proj[..., :3], pix)  # [B, V, 3, h, w]
    pts = ray[:, :, :, None] * depth[:, None, None] + proj[..., 3][..., None, None, None]  # [B, V, 3, D, h, w]
    z = pts[:, :, 2]
    x = torch.floor(pts[:, :, 0] / z.clamp_min(1e-3)).clamp(-2, ws + 1)
    y = torch.floor(pts[:, :, 1] / z.clamp_min(1e-3)).clamp(-2, hs + 1)
    inside = (z > 1e-3) & (x >= -1) & (x < ws) & (y >= -1) & (y < hs)
    same = inside[:, :, 1:] & inside[:, :, :-1] & (x[:, :, 1:] == x[:, :, :-1]) & (y[:, :, 1:] == y[:, :, :-1])
    return same.sum().item() / max(inside[:, :, 1:].sum().item(), 1)


@pytest.mark.parametrize("bwd", ["plain", "cl"])
@pytest.mark.parametrize("op", ["group", "view_weighted"])
def test_backward_sums_hypotheses_of_one_source_cell(host_cuda, op, bwd):
    """Sorted hypotheses close together (as PatchmatchNet's after its first iteration) fall into the
    same source cell one after the other; the backward adds them up before its atomics, and where
    the cell or its in-image corners change (the image's border, points behind the camera) it
    scatters what it holds. Each case of that against the reference."""
    force_correlation_modes(host_cuda, bwd)
    t, ref_t, g = _case((2, 3, 16, 4, 7, 9, 24, 30, 12), torch.float32)
    base = torch.rand(2, 1, 7, 9) * 3.0 + 0.2
    close = base * (1 + 0.2 * torch.randn(2, 12, 7, 9))  # most pixels: hypotheses about one depth
    spread = torch.rand(2, 12, 7, 9) * 3.3 + 0.2  # a third: over the whole range (more changes of cell)
    t["depth"] = torch.sort(torch.where(torch.rand(2, 1, 7, 9) < 0.3, spread, close), dim=1)[0].contiguous()
    # the first row's hypotheses straddle the depth at which the point reaches the first source
    # view's limit (z = 1e-3): its first ones sample nothing there, the later ones do
    proj = corr._projections(t["src_projs"], t["ref_proj"]).view(2, 3, 3, 4)[:, 0]
    xs = torch.arange(9, dtype=torch.float32)
    slope = proj[:, 2, 0, None] * xs + proj[:, 2, 2, None]  # z = slope · depth + proj[2, 3] on row 0
    limit = (1e-3 - proj[:, 2, 3, None]) / slope
    t["depth"][:, :, 0] = limit[:, None] + torch.linspace(-1e-3, 1e-3, 12).view(1, 12, 1) / slope.abs()[:, None]
    ref_t["depth"] = t["depth"].clone()
    assert 0.3 < consecutive_same_cell_fraction(t) < 0.9  # the sums run, and so do the changes of cell
    check_against_reference(op, t, g, "cuda", *TOL[torch.float32], ref_t=ref_t)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=str)
# the forward mode picks the correlation kernel only: the variance cost has one
@pytest.mark.parametrize("op,fwd", [("view_weighted", "group"), ("view_weighted", "all_groups"),
                                    ("variance", "group")])
def test_16bit_features(host_cuda, op, fwd, dtype):
    force_correlation_modes(host_cuda, forward=fwd)
    t, ref_t, g = _case((1, 2, 16, 2, 5, 6, 6, 5, 3), dtype)
    check_against_reference(op, t, g, "cuda", *TOL[dtype], ref_t=ref_t)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("bwd", ["plain", "split"])
def test_view_weight_gradient_where_views_agree(host_cuda, bwd, dtype):
    """Where the views nearly agree the view-weight gradient keeps float32's accuracy in 16 bits
    too, split or not: it is formed from the kernels' float32 partials, not from the stored
    output (whose rounding gave a relative error of order 1 here)."""
    force_correlation_modes(host_cuda, bwd)
    host_cuda.setattr(corr, "_BWD_TARGET_THREADS", 1 << 12)
    assert agreeing_views_weight_grad_error("cuda", dtype, shape=(1, 3, 16, 4, 5, 6, 6, 5, 12)) < 1e-3


def test_launchers_reject_what_the_kernels_cannot_take(host_lib):
    """The launchers' own checks (csrc/correlation_kernels.cu): a misaligned projection, groups that
    do not divide C and an unknown forward code return cudaErrorInvalidValue (1)."""
    t, _, g = _case((1, 2, 16, 4, 4, 5, 4, 5, 2), torch.float32)
    proj = corr._projections(t["src_projs"], t["ref_proj"])
    out = torch.empty(1, g, 2, 4, 5)

    def fwd(proj_, groups, code, srcs=t["srcs"]):
        return host_lib.cf_corr_forward(0, t["ref"].data_ptr(), srcs.data_ptr(), proj_.data_ptr(),
                                        t["depth"].data_ptr(), t["weights"].data_ptr(), out.data_ptr(),
                                        1, 16, 4, 5, 4, 5, 2, 2, groups, code)

    assert fwd(proj, g, 0) == 0 and torch.isfinite(out).all()
    misaligned = torch.empty(proj.numel() + 1)[1:].view_as(proj).copy_(proj)
    assert misaligned.data_ptr() % 16 != 0 and fwd(misaligned, g, 0) == 1
    assert fwd(proj, 3, 0) == 1 and fwd(proj, 0, 0) == 1  # 16 channels in 3 or 0 groups
    assert fwd(proj, g, 2) == 1 and fwd(proj, g, 3) == 1
