"""PatchmatchNet's adaptive spatial aggregation, eq. 3 (``costformer.ops.adaptive_aggregation``),
against the model's computation and the fused Triton kernel against the reference.

CPU: the reference equals PatchmatchNet's operations to the bit (written out below, with and
without autograd); the Triton kernel under TRITON_INTERPRET=1 (set below before the kernel is
first imported) on small odd shapes, float32 and bfloat16 similarity, K = 9 and 8; float64
gradcheck of the reference; opcheck of the custom op; input checks and the backend switch.
GPU (pytest -m gpu): a PatchmatchNet stage-1 shape.
"""
from __future__ import annotations

import os

import pytest
import torch
import torch.nn.functional as F

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

from costformer import backend as bk  # noqa: E402
from costformer.ops import adaptive_aggregation, adaptive_aggregation_reference  # noqa: E402

from conftest import interpreter_only as interp, rel  # noqa: E402

SCALE = 0.025  # PatchmatchNet's interval scale of stage 1


def base_offsets(k: int) -> list[tuple[int, int]]:
    """(dy, dx) of K neighbours: PatchmatchNet's dilated 3x3 (K = 9), without the centre (K = 8),
    else the first K of a dilated 7x7."""
    ring = [(dy, dx) for dy in (-2, 0, 2) for dx in (-2, 0, 2)]
    if k == 9:
        return ring
    if k == 8:
        return [o for o in ring if o != (0, 0)]
    return [(2 * dy, 2 * dx) for dy in range(-3, 4) for dx in range(-3, 4)][:k]


def neighbour_grid(b, k, h, w, spread=1.5, device="cpu"):
    """``[B, K·H, W, 2]`` as PatchmatchNet's: pixel + base offset + random learned offset,
    normalised as ``x / ((W − 1) / 2) − 1``; points near the border fall outside the image."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    base = torch.tensor(base_offsets(k), dtype=torch.float32)  # [K, 2] as (dy, dx)
    off = torch.randn(b, k, 2, h, w) * spread
    x = xs + (off[:, :, 0] + base[:, 1].view(1, k, 1, 1))
    y = ys + (off[:, :, 1] + base[:, 0].view(1, k, 1, 1))
    gx = x / max((w - 1) / 2, 1e-6) - 1
    gy = y / max((h - 1) / 2, 1e-6) - 1
    return torch.stack((gx, gy), -1).view(b, k * h, w, 2).to(device)


def random_inputs(b, d, k, h, w, sim_dtype=torch.float32, device="cpu"):
    """(sim, inv, grid, feature_weight): hypotheses a few interval scales apart with a spatial
    spread (weights both inside and at the clamp), feature weights in (0.05, 0.95)."""
    sim = torch.randn(b, d, h, w).to(sim_dtype)
    inv = torch.linspace(0.2, 0.8, d).view(1, d, 1, 1) + 0.08 * torch.rand(b, d, h, w)
    fw = 0.05 + 0.9 * torch.rand(b, k, h, w)
    grid = neighbour_grid(b, k, h, w)
    return sim.to(device), inv.to(device), grid.to(device), fw.to(device)


def model_formula(sim, inv, grid, feature_weight, interval_scale):
    """PatchmatchNet's computation (``PatchMatchStage.aggregation_weights``, then
    ``weighted_neighbour_sum`` of ``costformer/models/patchmatchnet.py``), written out."""

    def sample_neighbours(x, g):
        b, c, h, w = x.shape
        dt = torch.promote_types(x.dtype, g.dtype)
        out = F.grid_sample(x.to(dt), g.to(dt), mode="bilinear", padding_mode="border", align_corners=False)
        return out.view(b, c, -1, h, w)

    depth_weight = sample_neighbours(inv, grid.detach())
    depth_weight.sub_(inv.unsqueeze(2)).abs_().div_(interval_scale)
    depth_weight.clamp_(0, 4).mul_(-2.0).add_(4.0).sigmoid_()
    if torch.is_grad_enabled() and feature_weight.requires_grad:
        weight = depth_weight * feature_weight.unsqueeze(1)
        weight = weight / weight.sum(2, keepdim=True)
    else:
        weight = depth_weight.mul_(feature_weight.unsqueeze(1))
        weight = weight.div_(weight.sum(2, keepdim=True))
    neighbours = sample_neighbours(sim, grid)
    if torch.is_grad_enabled() and (neighbours.requires_grad or weight.requires_grad):
        return (neighbours * weight).sum(2)
    return neighbours.mul_(weight).sum(2)


def outside_fraction(grid, h, w):
    ix = ((grid[..., 0] + 1) * w - 1) / 2
    iy = ((grid[..., 1] + 1) * h - 1) / 2
    return ((ix < 0) | (ix > w - 1) | (iy < 0) | (iy > h - 1)).float().mean().item()


# --------------------------------------------------------------------------------------------
# the reference
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [9, 8])
@pytest.mark.parametrize("sim_dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_reference_equals_model_without_grad(k, sim_dtype):
    sim, inv, grid, fw = random_inputs(2, 5, k, 13, 17, sim_dtype)
    assert 0.05 < outside_fraction(grid, 13, 17) < 0.5  # border clipping is exercised
    originals = [t.clone() for t in (sim, inv, grid, fw)]
    with torch.no_grad():
        expect = model_formula(sim, inv, grid, fw, SCALE)
        got = adaptive_aggregation_reference(sim, inv, grid, fw, SCALE)
        dispatched = adaptive_aggregation(sim, inv, grid, fw, SCALE)  # auto: the reference on the CPU
    assert got.shape == (2, 5, 13, 17) and got.dtype == torch.float32
    assert torch.equal(got, expect) and torch.equal(dispatched, expect)
    for t, original in zip((sim, inv, grid, fw), originals):
        assert torch.equal(t, original)  # the in-place steps touch only its own buffers


@pytest.mark.parametrize("k", [9, 8])
@pytest.mark.parametrize("sim_dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_reference_equals_model_with_grad(k, sim_dtype):
    sim, inv, grid, fw = random_inputs(2, 4, k, 11, 14, sim_dtype)
    grad_out = torch.randn(2, 4, 11, 14)
    results = []
    for fn in (model_formula, adaptive_aggregation_reference):
        leaves = [t.clone().requires_grad_(True) for t in (sim, grid, fw)]
        out = fn(leaves[0], inv, leaves[1], leaves[2], SCALE)
        results.append((out, torch.autograd.grad(out, leaves, grad_out)))
    (expect, expect_grads), (got, got_grads) = results
    assert torch.equal(got, expect)
    for a, b in zip(got_grads, expect_grads):
        assert a.dtype == b.dtype and torch.equal(a, b)


def test_reference_inverse_depth_gets_no_gradient():
    sim, inv, grid, fw = random_inputs(1, 3, 9, 5, 6)
    inv.requires_grad_(True)
    out = adaptive_aggregation_reference(sim.requires_grad_(True), inv, grid, fw, SCALE)
    out.sum().backward()
    assert inv.grad is None and sim.grad is not None


def fractional_grid(b, k, h, w, dtype=torch.float64):
    """Grid points at fractional pixel positions (≥ 0.2 px from the pixel-grid lines, where
    bilinear sampling has kinks), some outside the image (clipped: zero gradient)."""
    ix = torch.randint(-2, w + 1, (b, k, h, w)).to(dtype) + 0.2 + 0.6 * torch.rand(b, k, h, w, dtype=dtype)
    iy = torch.randint(-2, h + 1, (b, k, h, w)).to(dtype) + 0.2 + 0.6 * torch.rand(b, k, h, w, dtype=dtype)
    return torch.stack(((2 * ix + 1) / w - 1, (2 * iy + 1) / h - 1), -1).view(b, k * h, w, 2)


def test_gradcheck_reference_float64_similarity_and_feature_weight():
    b, d, k, h, w = 2, 2, 3, 4, 5
    sim = torch.randn(b, d, h, w, dtype=torch.float64, requires_grad=True)
    inv = 0.5 + 0.1 * torch.rand(b, d, h, w, dtype=torch.float64)
    fw = (0.1 + 0.8 * torch.rand(b, k, h, w, dtype=torch.float64)).requires_grad_(True)
    grid = fractional_grid(b, k, h, w)
    assert torch.autograd.gradcheck(lambda s, f: adaptive_aggregation_reference(s, inv, grid, f, 0.05), (sim, fw))


def test_gradcheck_reference_float64_grid():
    """The depth weights see the grid detached: with inv constant over each plane they do not
    depend on it, so finite differences see the sampled-similarity path alone."""
    b, d, k, h, w = 1, 2, 3, 4, 5
    sim = torch.randn(b, d, h, w, dtype=torch.float64, requires_grad=True)
    inv = torch.rand(b, d, 1, 1, dtype=torch.float64).expand(b, d, h, w).contiguous()
    fw = (0.1 + 0.8 * torch.rand(b, k, h, w, dtype=torch.float64)).requires_grad_(True)
    grid = fractional_grid(b, k, h, w).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda s, g, f: adaptive_aggregation_reference(s, inv, g, f, 0.05), (sim, grid, fw))


def test_input_checks():
    sim, inv, grid, fw = random_inputs(2, 3, 9, 5, 7)
    with pytest.raises(ValueError, match=r"sim must be \[B, D, H, W\]"):
        adaptive_aggregation(sim[0], inv, grid, fw, SCALE)
    with pytest.raises(ValueError, match=r"inv must be \[B, D, H, W\] = \(2, 3, 5, 7\)"):
        adaptive_aggregation(sim, inv[:, :2], grid, fw, SCALE)
    with pytest.raises(ValueError, match=r"grid must be \[B, K\*H, W, 2\] = \(2, 45, 7, 2\)"):
        adaptive_aggregation(sim, inv, grid.view(2, 9, 5, 7, 2), fw, SCALE)
    with pytest.raises(ValueError, match=r"grid must be \[B, K\*H, W, 2\] = \(2, 40, 7, 2\) \(K = 8"):
        adaptive_aggregation(sim, inv, grid, fw[:, :8], SCALE)  # feature_weight's K against the grid's
    with pytest.raises(ValueError, match=r"feature_weight must be \[B, K, H, W\] with B, H, W = 2, 5, 7"):
        adaptive_aggregation(sim, inv, grid, fw[:, :, :4], SCALE)
    with pytest.raises(ValueError, match="interval_scale must be positive"):
        adaptive_aggregation(sim, inv, grid, fw, 0.0)


def test_backend_switch():
    sim, inv, grid, fw = random_inputs(1, 2, 9, 3, 4)
    assert {"reference", "triton"} <= set(bk.available("adaptive_aggregation"))
    assert bk.resolve("adaptive_aggregation", sim, inv, grid, fw, SCALE)[0] == "reference"  # auto off the GPU
    can_run = bk._REGISTRY["adaptive_aggregation"]["triton"].can_run
    reason = can_run(sim.double(), inv, grid, fw, SCALE)
    assert reason and "float64" in reason and "sim" in reason
    reason = can_run(sim, inv, grid.double(), fw, SCALE)
    assert reason and "grid torch.float64" in reason
    s, i, g, f = random_inputs(1, 2, 33, 3, 4)
    reason = can_run(s, i, g, f, SCALE)
    assert reason and "33" in reason


def test_triton_needs_the_interpreter_on_the_cpu(monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    reason = bk._REGISTRY["adaptive_aggregation"]["triton"].can_run(*random_inputs(1, 2, 9, 3, 4), SCALE)
    assert reason is not None and "TRITON_INTERPRET" in reason


# --------------------------------------------------------------------------------------------
# the Triton kernel under the interpreter
# --------------------------------------------------------------------------------------------
@interp
@pytest.mark.parametrize("k", [9, 8])
@pytest.mark.parametrize("sim_dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_triton_matches_reference(k, sim_dtype):
    sim, inv, grid, fw = random_inputs(2, 3, k, 7, 11, sim_dtype)
    got = adaptive_aggregation(sim, inv, grid, fw, SCALE, backend="triton")
    expect = adaptive_aggregation_reference(sim, inv, grid, fw, SCALE)  # on the same (bf16) similarity
    assert got.shape == (2, 3, 7, 11) and got.dtype == torch.float32
    assert torch.isfinite(got).all()
    assert rel(got, expect) <= 1e-5


@interp
def test_triton_two_blocks_other_k_and_strides():
    """S = 9·17 = 153 pixels (a full block and a tail), K = 5; sim a slice of a larger tensor and
    feature_weight a transposed one (both copied first)."""
    _, inv, grid, fw = random_inputs(1, 2, 5, 9, 17)
    sim = torch.randn(1, 2, 9, 20)[..., 2:19]
    fw = fw.transpose(2, 3).contiguous().transpose(2, 3)
    assert not sim.is_contiguous() and not fw.is_contiguous()
    got = adaptive_aggregation(sim, inv, grid, fw, SCALE, backend="triton")
    assert rel(got, adaptive_aggregation_reference(sim, inv, grid, fw, SCALE)) <= 1e-5


@interp
def test_triton_tiny_feature_weights_and_equal_depths():
    """inv equal over each plane (every depth weight sigmoid(4)), some feature weights 1e-30: finite."""
    sim, inv, grid, fw = random_inputs(1, 2, 9, 5, 6)
    inv = torch.rand(1, 2, 1, 1).expand(1, 2, 5, 6).contiguous()
    fw[:, :5] = 1e-30
    fw[:, :, 0, 0] = 1e-30  # and all nine of one pixel
    got = adaptive_aggregation(sim, inv, grid, fw, SCALE, backend="triton")
    expect = adaptive_aggregation_reference(sim, inv, grid, fw, SCALE)
    assert torch.isfinite(got).all() and torch.isfinite(expect).all()
    assert rel(got, expect) <= 1e-5


@interp
def test_triton_gradient_is_the_reference_gradient():
    sim, inv, grid, fw = random_inputs(2, 2, 9, 4, 5)
    grad_out = torch.randn(2, 2, 4, 5)
    grads = []
    for backend in ("triton", "reference"):
        leaves = [t.clone().requires_grad_(True) for t in (sim, grid, fw)]
        out = adaptive_aggregation(leaves[0], inv, leaves[1], leaves[2], SCALE, backend=backend)
        grads.append(torch.autograd.grad(out, leaves, grad_out))
    for a, b in zip(*grads):
        assert rel(a, b) <= 1e-5
    # feature_weight alone (the depth weights' other path through the reference's backward)
    fw_leaf = fw.clone().requires_grad_(True)
    out = adaptive_aggregation(sim, inv, grid, fw_leaf, SCALE, backend="triton")
    (got,) = torch.autograd.grad(out, fw_leaf, grad_out)
    assert rel(got, grads[1][2]) <= 1e-5


@interp
def test_opcheck():
    """K = H = 3: symbolic shapes give both one symbol (the reference's views must not divide by it)."""
    sim, inv, grid, fw = random_inputs(1, 2, 3, 3, 4)
    args = (sim.requires_grad_(True), inv, grid.requires_grad_(True), fw.requires_grad_(True), SCALE)
    torch.library.opcheck(torch.ops.costformer.adaptive_aggregation.default, args)


# --------------------------------------------------------------------------------------------
# GPU: the compiled kernel
# --------------------------------------------------------------------------------------------
@pytest.mark.gpu
def test_gpu_stage_shape():
    """PatchmatchNet stage 1 of a 2304x1728 image: D = 8, K = 9, [1, 8, 216, 288]; fp32 and bf16
    similarity (each against the reference on the same input), auto picks triton."""
    sim, inv, grid, fw = random_inputs(1, 8, 9, 216, 288, device="cuda")
    assert bk.resolve("adaptive_aggregation", sim, inv, grid, fw, SCALE)[0] == "triton"
    for dtype in (torch.float32, torch.bfloat16):
        s = sim.to(dtype)
        got = adaptive_aggregation(s, inv, grid, fw, SCALE, backend="triton")
        expect = adaptive_aggregation_reference(s, inv, grid, fw, SCALE)
        assert got.dtype == torch.float32 and torch.isfinite(got).all()
        assert rel(got, expect) <= 1e-5
    small = random_inputs(1, 2, 9, 5, 7, device="cuda")
    args = (small[0].requires_grad_(True), small[1], small[2].requires_grad_(True), small[3].requires_grad_(True),
            SCALE)
    torch.library.opcheck(torch.ops.costformer.adaptive_aggregation.default, args)
