"""The feature similarity of PatchmatchNet's evaluation neighbours (``costformer.ops.neighbour_correlation``)
against the model's computation and the fused Triton kernel against the reference.

CPU: the reference equals the model's ``grid_sample`` / ``mul_`` / ``mean`` bit for bit (float32
and bfloat16 features, grids reaching outside the image, with and without autograd); the Triton
kernel under TRITON_INTERPRET=1 (set below before the kernel is first imported) on small odd
shapes, float32 and 16-bit features; float64 gradcheck of the reference; opcheck of the custom
op; gradients through it; input checks and the backend switch. GPU (pytest -m gpu): a
PatchmatchNet stage-1 shape.
"""
from __future__ import annotations

import os

import pytest
import torch
import torch.nn.functional as F

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

from costformer import backend as bk  # noqa: E402
from costformer.ops import neighbour_correlation, neighbour_correlation_reference  # noqa: E402

from conftest import interpreter_only as interp, rel  # noqa: E402


def model_similarity(feat, grid, groups):
    """PatchmatchNet's ``sample_neighbours`` + ``PatchMatchStage.feature_weights`` similarity, inline."""
    b, c, h, w = feat.shape
    dt = torch.promote_types(feat.dtype, grid.dtype)
    neigh = F.grid_sample(feat.to(dt), grid.to(dt), mode="bilinear", padding_mode="border",
                          align_corners=False).view(b, c, -1, h, w)
    neigh = neigh.view(b, groups, c // groups, -1, h, w)
    centre = feat.view(b, groups, c // groups, 1, h, w)
    return neigh.mul_(centre).mean(2)


def random_feat(b, c, h, w, dtype=torch.float32, device="cpu"):
    """Features away from zero: N(0, 1) shifted by ±0.25 (no exact zeros, mixed signs)."""
    x = torch.randn(b, c, h, w, device=device)
    return (x + 0.25 * torch.sign(x)).to(dtype)


def random_grid(b, k, h, w, spread=3.0, device="cpu", dtype=torch.float32):
    """A neighbour grid ``[B, K·H, W, 2]`` as ``neighbour_grid`` forms it: every pixel plus random
    offsets of up to ``spread`` pixels, normalised ``x / ((W - 1) / 2) - 1``; points near the border
    fall outside the image (border clipping)."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    off = (torch.rand(b, k, 2, h, w) * 2 - 1) * spread
    gx = (xs + off[:, :, 0]) / max((w - 1) / 2, 1e-6) - 1
    gy = (ys + off[:, :, 1]) / max((h - 1) / 2, 1e-6) - 1
    return torch.stack((gx, gy), -1).view(b, k * h, w, 2).to(device, dtype)


def outside_fraction(grid):
    return (grid.abs() > 1).any(-1).float().mean().item()


# --------------------------------------------------------------------------------------------
# the reference
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("c,groups,k", [(16, 4, 9), (32, 8, 8), (12, 3, 5)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_reference_is_the_model_computation(c, groups, k, dtype):
    feat = random_feat(2, c, 6, 9, dtype)
    grid = random_grid(2, k, 6, 9)
    assert outside_fraction(grid) > 0.05
    expect = model_similarity(feat, grid, groups)
    got = neighbour_correlation_reference(feat, grid, groups)
    assert got.shape == (2, groups, k, 6, 9) and got.dtype == torch.float32
    assert torch.equal(got, expect)
    with torch.no_grad():
        assert torch.equal(neighbour_correlation(feat, grid, groups), expect)  # auto: the reference on the CPU
    # with autograd (out-of-place product): the same bits, and gradients for feat and grid
    feat_g, grid_g = feat.clone().requires_grad_(), grid.clone().requires_grad_()
    got = neighbour_correlation_reference(feat_g, grid_g, groups)
    assert got.requires_grad and torch.equal(got, expect)
    gf, gg = torch.autograd.grad(got.sum(), (feat_g, grid_g))
    assert gf.abs().sum() > 0 and gg.abs().sum() > 0
    got = neighbour_correlation_reference(feat, grid_g, groups)  # grid alone
    assert got.requires_grad and torch.equal(got, expect)


def test_reference_float64_and_wide_grids():
    """A float64 grid samples a float32 feat in float64, as the model's promotion does; points far outside."""
    feat = random_feat(1, 8, 5, 7)
    grid = (torch.rand(1, 3 * 5, 7, 2, dtype=torch.float64) * 6 - 3)
    got = neighbour_correlation_reference(feat, grid, 2)
    assert got.dtype == torch.float64 and torch.equal(got, model_similarity(feat, grid, 2))


def test_reference_math():
    """The module doc's formula, sampling written out (border: clip the pixel coordinate)."""
    b, c, h, w, k, groups = 1, 6, 4, 5, 3, 3
    feat = random_feat(b, c, h, w).double()
    grid = random_grid(b, k, h, w).double()
    ix = (((grid[..., 0] + 1) * w - 1) / 2).clamp(0, w - 1)
    iy = (((grid[..., 1] + 1) * h - 1) / 2).clamp(0, h - 1)
    x0, y0 = ix.floor().long(), iy.floor().long()
    fx, fy = ix - x0, iy - y0
    padded = F.pad(feat, (0, 1, 0, 1))  # the x0 + 1 = W / y0 + 1 = H corners weigh 0
    sample = sum(padded[0][:, y0[0] + dy, x0[0] + dx] * (fx[0] if dx else 1 - fx[0]) * (fy[0] if dy else 1 - fy[0])
                 for dy in (0, 1) for dx in (0, 1))  # [C, K·H, W]
    prod = sample.view(groups, c // groups, k, h, w) * feat[0].view(groups, c // groups, 1, h, w)
    assert rel(neighbour_correlation_reference(feat, grid, groups)[0], prod.mean(1)) < 1e-12


def off_lines_grid(b, k, h, w):
    """A float64 grid whose pixel coordinates stay 0.2 px or more off the pixel-grid lines (the
    bilinear kinks); a tenth of the points lie beyond the left/top border (clipped: gradient 0)."""
    ix = torch.randint(0, w - 1, (b, k * h, w)) + 0.2 + 0.6 * torch.rand(b, k * h, w)
    iy = torch.randint(0, h - 1, (b, k * h, w)) + 0.2 + 0.6 * torch.rand(b, k * h, w)
    out = torch.rand(b, k * h, w) < 0.1
    ix = torch.where(out, -0.5 - torch.rand(b, k * h, w), ix)
    gx, gy = (2 * ix + 1) / w - 1, (2 * iy + 1) / h - 1  # unnormalised by ((g + 1)·W − 1) / 2
    return torch.stack((gx, gy), -1).double()


def test_gradcheck_reference_float64():
    feat = random_feat(1, 4, 3, 4).double().requires_grad_()
    grid = off_lines_grid(1, 3, 3, 4).requires_grad_()
    assert torch.autograd.gradcheck(neighbour_correlation_reference, (feat, grid, 2))


def test_input_checks():
    feat, grid = random_feat(1, 12, 4, 5), random_grid(1, 3, 4, 5)
    with pytest.raises(ValueError, match="groups must be a positive integer dividing C = 12"):
        neighbour_correlation(feat, grid, 5)
    with pytest.raises(ValueError, match="groups must be"):
        neighbour_correlation(feat, grid, 0)
    with pytest.raises(ValueError, match=r"feat must be \[B, C, H, W\]"):
        neighbour_correlation(feat[0], grid, 3)
    bad = [grid[:, :-1], grid[:, :, :-1], grid[..., :1], torch.cat([grid, grid]), grid[0]]
    for g in bad:
        with pytest.raises(ValueError, match=r"grid must be \[B, K\*H, W, 2\] = \[1, K\*4, 5, 2\]"):
            neighbour_correlation(feat, g, 3)
    with pytest.raises(ValueError, match="groups must be"):
        neighbour_correlation(feat, grid, 5, backend="reference")


def test_backend_switch():
    feat, grid = random_feat(1, 8, 3, 4), random_grid(1, 2, 3, 4)
    assert {"reference", "triton"} <= set(bk.available("neighbour_correlation"))
    assert bk.resolve("neighbour_correlation", feat, grid, 4)[0] == "reference"  # auto off the GPU
    can_run = bk._REGISTRY["neighbour_correlation"]["triton"].can_run
    reason = can_run(feat.double(), grid, 4)
    assert reason and "float64" in reason
    reason = can_run(feat, grid.double(), 4)
    assert reason and "float64" in reason
    reason = can_run(feat.bfloat16(), grid.bfloat16(), 4)  # the reference samples in bfloat16 then
    assert reason and "bfloat16" in reason
    reason = can_run(random_feat(1, 72, 3, 4), grid, 8)
    assert reason and "72" in reason


def test_triton_needs_the_interpreter_on_the_cpu(monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    can_run = bk._REGISTRY["neighbour_correlation"]["triton"].can_run
    reason = can_run(random_feat(1, 8, 3, 4), random_grid(1, 2, 3, 4), 4)
    assert reason is not None and "TRITON_INTERPRET" in reason


# --------------------------------------------------------------------------------------------
# the Triton kernel under the interpreter
# --------------------------------------------------------------------------------------------
@interp
@pytest.mark.parametrize("c,groups,k", [(16, 4, 9), (32, 8, 8)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["fp32", "bf16", "fp16"])
def test_triton_matches_reference(c, groups, k, dtype):
    feat = random_feat(1, c, 5, 53, dtype)  # 265 pixels: two programs, the second partly masked
    grid = random_grid(1, k, 5, 53)
    got = neighbour_correlation(feat, grid, groups, backend="triton")
    expect = neighbour_correlation_reference(feat, grid, groups)
    assert got.shape == (1, groups, k, 5, 53) and got.dtype == torch.float32
    assert torch.isfinite(got).all()
    assert rel(got, expect) <= 1e-5


@interp
def test_triton_other_sizes_and_strides():
    """B = 2, C = 6, G = 3 (padded to 4), K = 3, a 1-pixel-wide image; a non-contiguous feat (a
    channel slice) and a bfloat16 grid are copied / read as float32."""
    feat = random_feat(2, 10, 7, 1)[:, 2:8]
    grid = random_grid(2, 3, 7, 1).bfloat16()
    got = neighbour_correlation(feat, grid, 3, backend="triton")
    assert rel(got, neighbour_correlation_reference(feat, grid, 3)) <= 1e-5
    feat = random_feat(2, 6, 4, 6)
    grid = torch.rand(2, 3 * 4, 6, 2) * 8 - 4  # far outside: every sample clipped to the border
    got = neighbour_correlation(feat, grid, 3, backend="triton")
    assert rel(got, neighbour_correlation_reference(feat, grid, 3)) <= 1e-5


@interp
def test_triton_gradient_is_the_reference_gradient():
    feat = random_feat(1, 8, 3, 5).requires_grad_()
    grid = random_grid(1, 3, 3, 5).requires_grad_()
    grad_out = torch.randn(1, 2, 3, 3, 5)
    got = torch.autograd.grad(neighbour_correlation(feat, grid, 2, backend="triton"), (feat, grid), grad_out)
    expect = torch.autograd.grad(neighbour_correlation_reference(feat, grid, 2), (feat, grid), grad_out)
    for a, b in zip(got, expect):
        assert torch.equal(a, b)
    (g,) = torch.autograd.grad(neighbour_correlation(feat.detach(), grid, 2, backend="triton"), grid, grad_out)
    assert torch.equal(g, expect[1])


@interp
def test_opcheck():
    feat = random_feat(1, 4, 3, 5).requires_grad_()
    grid = random_grid(1, 2, 3, 5).requires_grad_()
    torch.library.opcheck(torch.ops.costformer.neighbour_correlation.default, (feat, grid, 2))


# --------------------------------------------------------------------------------------------
# GPU: the compiled kernel
# --------------------------------------------------------------------------------------------
@pytest.mark.gpu
def test_gpu_stage_shape():
    """PatchmatchNet stage 1 of a 1152x864 image: feat [1, 16, 216, 288], G = 4, K = 9; fp32 and
    bf16 features, auto picks triton; the launch is captured in a CUDA graph."""
    feat32 = random_feat(1, 16, 216, 288, device="cuda")
    grid = random_grid(1, 9, 216, 288, device="cuda")
    assert bk.resolve("neighbour_correlation", feat32, grid, 4)[0] == "triton"
    for dtype in (torch.float32, torch.bfloat16):
        feat = feat32.to(dtype)
        expect = neighbour_correlation_reference(feat, grid, 4)
        got = neighbour_correlation(feat, grid, 4, backend="triton")
        assert got.dtype == torch.float32 and torch.isfinite(got).all()
        assert rel(got, expect) <= 1e-5
    out = neighbour_correlation(feat32, grid, 4, backend="triton")
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = neighbour_correlation(feat32, grid, 4, backend="triton")
    feat32.add_(0.5)  # new inputs in place: the replay reads them
    graph.replay()
    torch.cuda.synchronize()
    assert rel(out, neighbour_correlation_reference(feat32, grid, 4)) <= 1e-5
    torch.library.opcheck(torch.ops.costformer.neighbour_correlation.default,
                          (random_feat(1, 16, 20, 30, device="cuda"), random_grid(1, 9, 20, 30, device="cuda"), 4))
