"""PatchmatchNet, RDACT, RRT and CostFormer on the CPU: shapes, gradients, identity start, loss."""
import io
import math
from contextlib import redirect_stdout

import pytest
import torch

import costformer
from costformer.cli import main as cli_main
from costformer.models import (
    MODEL_NAMES,
    RDACT,
    RRT,
    CostFormer,
    PatchmatchNet,
    build_model,
    patchmatchnet_loss,
)
from costformer.models.summary import count_parameters
from costformer.testing import toy_batch


scene = toy_batch  # (b, n, h, w, device, seed) -> images, intrinsics, extrinsics, depth_min, depth_max


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_build_model_every_name(name):
    model = build_model(name)
    assert isinstance(model, torch.nn.Module)
    assert costformer.build_model(name).__class__ is model.__class__


def test_build_model_rejects_unknown_names_and_settings():
    with pytest.raises(ValueError, match="unknown model"):
        build_model("mvsnet")
    with pytest.raises(TypeError, match="unknown settings"):
        build_model("patchmatchnet", rdact_layers={3: 1, 2: 1, 1: 1})
    model = build_model("costformer-patchmatchnet", rdact_layers=1, patchmatch_iteration=(1, 1, 1), rrt_embed="depth")
    assert len(model.backbone.cost_transformers["stage3"].layers) == 1
    assert sorted(model.backbone.regression_transformers) == ["stage1_iter1", "stage2_iter1", "stage3_iter1"]


PATCHMATCH_NAMES = tuple(n for n in MODEL_NAMES if n.endswith("patchmatchnet"))  # cascades: test_cascade_models.py


@pytest.mark.parametrize("name", PATCHMATCH_NAMES)
@pytest.mark.parametrize("n_views,h,w", [(3, 64, 80), (5, 60, 76)])
def test_forward_shapes_and_finite(name, n_views, h, w):
    model = build_model(name).eval()
    images, k, e, dmin, dmax = scene(2, n_views, h, w)
    with torch.no_grad():
        out = model(images, k, e, dmin, dmax)
    assert out["depth"].shape == (2, 1, h, w)
    assert out["confidence"].shape == (2, 1, h, w)
    assert torch.isfinite(out["depth"]).all() and torch.isfinite(out["confidence"]).all()
    assert (out["confidence"] >= 0).all() and (out["confidence"] <= 1 + 1e-6).all()
    hn, wn = round(h / 8) * 8, round(w / 8) * 8  # the network's grid: the image resized to multiples of 8
    assert [len(out["stage_depths"][s]) for s in (3, 2, 1)] == [2, 2, 1]
    for s, maps in out["stage_depths"].items():
        for m in maps:
            assert m.shape == (2, 1, hn >> s, wn >> s)
            assert (m >= 2.0 - 1e-4).all() and (m <= 6.0 + 1e-4).all()  # regression stays in the range
    assert out["view_weights"].shape == (2, n_views - 1, hn // 2, wn // 2)


def test_network_size_rounds_as_the_official_network():
    from costformer.models.patchmatchnet import network_size

    assert network_size(500, 741) == (496, 744)  # 62.5 -> 62 (half to even), 92.6 -> 93
    assert network_size(76, 100) == (80, 96) and network_size(864, 1152) == (864, 1152)
    with pytest.raises(ValueError, match="too small"):
        network_size(11, 64)


def test_eval_draws_its_first_hypotheses_at_random_as_the_official_network():
    """The same seed gives the same output, another seed another (eval mode included)."""
    model = build_model("patchmatchnet").eval()
    inputs = scene(1, 3)

    def run(seed):
        torch.manual_seed(seed)
        with torch.no_grad():
            return model(*inputs)["depth"]

    assert torch.equal(run(1), run(1)) and not torch.equal(run(1), run(2))


def test_hypotheses_per_iteration_are_the_official_networks():
    """Stage 3 propagates in its first iteration too (48 + 16), stage 1 never (no neighbours)."""
    slots = PatchmatchNet().plugin_slots()
    assert slots["regression"] == {(3, 1): 64, (3, 2): 32, (2, 1): 16, (2, 2): 16, (1, 1): 8}
    assert slots["cost"] == {3: 8, 2: 8, 1: 4}


def test_only_the_official_networks_unused_tensors_are_frozen():
    """Stage 1 has a propagation conv and stages 2 and 1 a view-weight net that never run (as in the
    official network, so its state dict loads 1:1): frozen; every other parameter trains."""
    model = PatchmatchNet()
    names = [n for n, p in model.named_parameters() if not p.requires_grad]
    unused = ("patchmatch_1.propa_conv.", "patchmatch_1.evaluation.pixel_wise_net.", "patchmatch_2.evaluation.pixel_wise_net.")
    assert all(n.startswith(unused) for n in names)
    assert all(any(n.startswith(u) for n in names) for u in unused)
    assert sum(p.numel() for p in model.parameters() if not p.requires_grad) == 707  # 222,632 - 221,925


def test_parameter_counts_and_the_params_command():
    pm = count_parameters(build_model("patchmatchnet"))
    cf = build_model("costformer-patchmatchnet")
    assert 0.20e6 < pm < 0.25e6  # PatchmatchNet is about 0.22 M parameters
    assert count_parameters(cf) == pm + sum(p.numel() for p in cf.plugin_parameters())
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert cli_main(["params"]) == 0
    text = buf.getvalue()
    assert f"{pm:,}" in text and "costformer-patchmatchnet" in text


def test_costformer_starts_as_its_backbone():
    torch.manual_seed(1)
    plain = PatchmatchNet()
    cf = CostFormer(PatchmatchNet())
    missing, unexpected = cf.backbone.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all("transformers" in k for k in missing)
    images, k, e, dmin, dmax = scene()

    def run(model):
        # Training mode: batch statistics give the untrained features an O(1) scale (running
        # statistics of a fresh net shrink them towards 0); the same seed draws the same hypotheses.
        torch.manual_seed(7)
        with torch.no_grad():
            return model.train()(images, k, e, dmin, dmax)

    a, b = run(cf), run(plain)
    for s in (3, 2, 1):
        for x, y in zip(a["stage_depths"][s], b["stage_depths"][s]):
            assert torch.equal(x, y)  # REC / RER add exact zeros
    assert torch.equal(a["depth"], b["depth"])
    # ... and stops being the identity once REC / RER move
    with torch.no_grad():
        for m in cf.backbone.cost_transformers.values():
            m.rec.weight.normal_(0, 0.5)
        for m in cf.backbone.regression_transformers.values():
            m.rer.weight.normal_(0, 0.5)
    a = run(cf)
    assert (a["stage_depths"][3][0] - b["stage_depths"][3][0]).abs().max() > 1e-2


def test_backward_reaches_every_parameter():
    torch.manual_seed(2)
    model = build_model("costformer-patchmatchnet").train()
    with torch.no_grad():  # leave the identity start so gradients reach the transformers' insides
        for m in model.backbone.cost_transformers.values():
            m.rec.weight.normal_(0, 0.1)
        for m in model.backbone.regression_transformers.values():
            m.rer.weight.normal_(0, 0.1)
        for s in (3, 2, 1):  # and the zero-initialised offset convs
            st = model.backbone.stage(s)
            for conv in (st.propa_conv, st.eval_conv):
                conv.weight.normal_(0, 1e-3)
    images, k, e, dmin, dmax = scene(2, 3)
    out = model(images, k, e, dmin, dmax)
    gt = 2.5 + 3 * torch.rand(2, 1, 64, 80)
    loss, terms = patchmatchnet_loss(out, gt, torch.ones_like(gt, dtype=torch.bool))
    assert set(terms) == {"stage3_iter1", "stage3_iter2", "stage2_iter1", "stage2_iter2", "stage1_iter1", "refined"}
    loss.backward()
    no_grad = [n for n, p in model.named_parameters()
               if p.requires_grad and (p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0)]
    # the view-weight net acts only through stage 3's first iteration; everything must get a gradient
    assert not no_grad, no_grad


def test_rdact_and_rrt_keep_shapes_on_odd_sizes():
    torch.manual_seed(3)
    rdact = RDACT(groups=4, embed_dim=8, num_layers=2)
    cost = torch.randn(2, 4, 5, 13, 11)
    assert rdact(cost).shape == cost.shape
    assert torch.equal(rdact(cost), cost)  # zero-initialised REC: identity
    rrt = RRT(depth=6, embed_dim=16)
    c2 = torch.randn(2, 6, 13, 11)
    assert rrt(c2).shape == c2.shape
    with pytest.raises(ValueError, match="D=6"):
        rrt(torch.randn(2, 5, 13, 11))
    with pytest.raises(ValueError, match="patch depth"):
        RDACT(groups=4, patch_size=(2, 4, 4))


@pytest.mark.parametrize("h,w", [(12, 16), (13, 18)], ids=["whole-patches", "padded"])
def test_rdact_patch_matmul_is_the_convolutions(h, w):
    """RDACT computes its embedding / REC as matmuls over patches: the same map as its ``embed``
    Conv3d and ``rec`` ConvTranspose3d (kernel = stride), outputs and every gradient, float64."""
    import torch.nn.functional as F

    torch.manual_seed(5)
    m = RDACT(groups=8, embed_dim=8, num_layers=2).double()
    torch.nn.init.normal_(m.rec.weight, std=0.5)
    torch.nn.init.normal_(m.rec.bias, std=0.5)
    cost = torch.randn(2, 8, 5, h, w, dtype=torch.float64, requires_grad=True)
    out = m(cost)
    x = F.pad(cost, (0, (-w) % 4, 0, (-h) % 4))
    x = m.embed_norm(m.embed(x).permute(0, 2, 3, 4, 1))
    for layer in m.layers:
        x = layer(x)
    ref = m.rec(m.norm(x).permute(0, 4, 1, 2, 3).contiguous())[..., :h, :w] + cost
    assert out.shape == cost.shape and out.is_contiguous()
    assert torch.allclose(out, ref, rtol=0, atol=1e-12)
    g = torch.randn_like(ref)
    leaves = [cost] + list(m.parameters())
    for a, b in zip(torch.autograd.grad(out, leaves, g), torch.autograd.grad(ref, leaves, g)):
        assert torch.allclose(a, b, rtol=0, atol=1e-10)


def test_rrt_matmul_is_the_convolutions():
    """RRT's 1x1 ``embed`` / ``rer`` convolutions computed as matmuls: same outputs and gradients."""
    torch.manual_seed(6)
    m = RRT(depth=8, embed_dim=16).double()
    torch.nn.init.normal_(m.rer.weight, std=0.5)
    torch.nn.init.normal_(m.rer.bias, std=0.5)
    cost = torch.randn(2, 8, 11, 13, dtype=torch.float64, requires_grad=True)
    out = m(cost)
    x = m.embed_norm(m.embed(cost).permute(0, 2, 3, 1)).unsqueeze(1)
    for layer in m.layers:
        x = layer(x)
    ref = m.rer(m.norm(x.squeeze(1)).permute(0, 3, 1, 2).contiguous()) + cost
    assert out.is_contiguous() and torch.allclose(out, ref, rtol=0, atol=1e-12)
    g = torch.randn_like(ref)
    leaves = [cost] + list(m.parameters())
    for a, b in zip(torch.autograd.grad(out, leaves, g), torch.autograd.grad(ref, leaves, g)):
        assert torch.allclose(a, b, rtol=0, atol=1e-10)


def test_rdact_mixes_across_windows_and_depth():
    """One changed voxel reaches other patches and, through the shifted depth windows, the next
    depth window — but never a depth the masks of two layers keep apart."""
    torch.manual_seed(4)
    rdact = RDACT(groups=4, embed_dim=8, num_layers=2)  # DATL then DASTL, windows (2, 7, 7)
    torch.nn.init.normal_(rdact.rec.weight, std=0.5)
    cost = torch.randn(1, 4, 4, 32, 32)  # 4 depths, an 8 x 8 token grid
    bumped = cost.clone()
    bumped[0, :, 1, 13, 13] += 5.0  # token (d=1, h=3, w=3)
    with torch.no_grad():
        diff = (rdact(bumped) - rdact(cost)).abs().sum(1)[0]  # [D, H, W]
    # d=1 -> token (6, 6) in layer 1 (same window), -> d=2 in layer 2 (depth windows shifted by 1)
    assert diff[2, 24:28, 24:28].min() > 1e-6
    # d=3 shares a shifted depth window only with d=0, which the shift mask separates from it
    assert diff[3].max() == 0


def test_loss_on_a_hand_built_case():
    h, w = 60, 76  # not a multiple of 8: stage maps live on the image resized to 64 x 72
    gt = torch.full((1, 1, h, w), 4.0)
    mask = torch.ones(1, 1, h, w, dtype=torch.bool)
    mask[..., :10, :] = False
    outputs = {
        "depth": gt + 2.0,  # smooth-L1: |2| - 0.5 = 1.5
        "stage_depths": {s: [torch.full((1, 1, 64 >> s, 72 >> s), 4.5)] * n for s, n in ((3, 2), (2, 2), (1, 1))},
    }
    loss, terms = patchmatchnet_loss(outputs, gt, mask)
    assert math.isclose(terms["refined"].item(), 1.5, rel_tol=1e-6)
    for name, value in terms.items():
        if name != "refined":
            assert math.isclose(value.item(), 0.125, rel_tol=1e-6), name  # 0.5 * 0.5**2
    assert math.isclose(loss.item(), 5 * 0.125 + 1.5, rel_tol=1e-6)
    # masked pixels never count: a wrong prediction on rows that the resized mask leaves out changes nothing
    outputs["stage_depths"][1][0] = outputs["stage_depths"][1][0].clone()
    outputs["stage_depths"][1][0][..., :6, :] = 100.0  # stage-1 rows 0..5 take image rows floor(1.875 i) <= 9
    assert math.isclose(patchmatchnet_loss(outputs, gt, mask)[1]["stage1_iter1"].item(), 0.125, rel_tol=1e-6)
    outputs["stage_depths"][1][0][..., 6, :] = 100.0  # row 6 takes image row 11: valid, so it counts
    assert patchmatchnet_loss(outputs, gt, mask)[1]["stage1_iter1"].item() > 1


def test_forward_rejects_bad_inputs():
    model = build_model("patchmatchnet").eval()
    images, k, e, dmin, dmax = scene(1, 3, 32, 32)
    with pytest.raises(ValueError, match="intrinsics"):
        model(images, k[:, :2], e, dmin, dmax)
    with pytest.raises(ValueError, match="depth ranges"):
        model(images, k, e, dmax, dmin)
    with pytest.raises(ValueError, match="at least one source"):
        model(images[:, :1], k[:, :1], e[:, :1], dmin, dmax)


def test_patchmatch_geometry_stays_float32_under_bf16_autocast():
    """The adaptive propagation / evaluation grid and the random initial hypotheses are computed in
    float32 even where autocast makes the features and offsets bf16 (bf16 holds no integer above 256
    and would leave 5 positions per stratum)."""
    from costformer.models.patchmatchnet import PatchMatchStage, neighbour_grid, sample_neighbours

    torch.manual_seed(0)
    st = PatchMatchStage(stage=3, channels=16, groups=4, iterations=1, num_samples=8, propagate_neighbors=0,
                         evaluate_neighbors=9, patchmatch_range=6, interval_scale=0.005)
    torch.nn.init.normal_(st.eval_conv.weight, std=0.05)
    h, w = 256, 320  # a 1/2-scale map of 640x512: pixel coordinates above bf16's integers
    feat = torch.randn(1, 16, h, w)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        off = st.eval_conv(feat)
        grid = neighbour_grid(st.evaluation_base, off)
        sampled = sample_neighbours(feat.to(torch.bfloat16), grid)
        samples = st.random_samples(torch.tensor([425.0]), torch.tensor([935.0]), 8, 8, off)
    assert off.dtype == torch.bfloat16 and grid.dtype == torch.float32
    assert torch.equal(grid, neighbour_grid(st.evaluation_base, off.float()))
    ref = sample_neighbours(feat.to(torch.bfloat16).float(), grid)
    assert sampled.dtype == torch.float32 and torch.equal(sampled, ref)
    assert samples.dtype == torch.float32
    inv = 1.0 / samples
    u = (inv - 1 / 935.0) / (1 / 425.0 - 1 / 935.0) * 48 - torch.arange(48).view(1, 48, 1, 1)
    assert u.min() > -1e-3 and u.max() < 1 + 1e-3 and len(torch.unique((u[:, 40:] * 1e4).round())) > 100


def test_transformer_layer_reads_parametrized_weights():
    """A transformer layer reads its parameters from the modules' registered parameters where they are,
    else as attributes: a parametrized qkv weight (torch.nn.utils.parametrize) and a bias-free linear
    give the same output as the same layer with those values as plain parameters."""
    from torch.nn.utils import parametrize

    from costformer.models.costformer import CostTransformerLayer, _param

    class Doubled(torch.nn.Module):
        def forward(self, w):
            return 2 * w

    torch.manual_seed(3)
    layer = CostTransformerLayer(8, 2, (2, 3, 3), shifted=True).eval()
    plain = CostTransformerLayer(8, 2, (2, 3, 3), shifted=True).eval()
    plain.load_state_dict(layer.state_dict())
    parametrize.register_parametrization(layer.attn.qkv, "weight", Doubled())
    layer.attn.proj.bias = None
    with torch.no_grad():
        plain.attn.qkv.weight.mul_(2)
        plain.attn.proj.bias.zero_()
    assert _param(layer.attn.proj, "bias") is None
    assert torch.equal(_param(layer.attn.qkv, "weight"), plain.attn.qkv.weight)
    assert _param(plain.attn.qkv, "weight") is plain.attn.qkv.weight
    x = torch.randn(1, 4, 6, 6, 8)
    with torch.no_grad():
        torch.testing.assert_close(layer(x), plain(x), rtol=1e-6, atol=1e-6)
