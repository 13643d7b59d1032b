"""CasMVSNet, UniMVSNet and CostFormer on them, on the CPU: shapes, gradients, identity start,
hypotheses, the unification representation, both losses on hand-built cases, train and infer."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import costformer
from costformer import cli
from costformer.checkpoint import load_model, save_checkpoint
from costformer.testing import toy_batch
from costformer.models import MODEL_NAMES, RDACT, RRT, CasMVSNet, CostFormer, UniMVSNet, build_model
from costformer.models.cascade import half_pixel_shifted, local_hypotheses, uniform_hypotheses, zero_source_padding
from costformer.models.unimvsnet import unification_target, unified_focal_loss, unity_regression

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NEW_NAMES = ("casmvsnet", "unimvsnet", "costformer-casmvsnet", "costformer-unimvsnet")


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


scene = toy_batch  # (b, n, h, w, device, seed)


def backbone_of(model):
    return model.backbone if isinstance(model, CostFormer) else model


# ----------------------------------------------------------------------------------------------
# registry and plug-in slots
# ----------------------------------------------------------------------------------------------
def test_build_model_new_names_and_overrides():
    for name in NEW_NAMES:
        model = build_model(name)
        assert name in MODEL_NAMES and costformer.build_model(name).__class__ is model.__class__
        assert isinstance(backbone_of(model), CasMVSNet if "casmvsnet" in name else UniMVSNet)
        assert isinstance(model, CostFormer) == name.startswith("costformer-")
    m = build_model("costformer-unimvsnet", ndepths=(16, 16, 8), focal_gamma=(1, 1, 1), rdact_layers=1, rrt_embed=(8, 8, 8))
    bb = m.backbone
    assert bb.plugin_slots()["regression"] == {(1, 1): 16, (2, 1): 16, (3, 1): 8}
    assert bb.focal_gamma == {1: 1.0, 2: 1.0, 3: 1.0}
    assert all(len(t.layers) == 1 for t in bb.cost_transformers.values())
    assert [t.embed.out_channels for t in bb.regression_transformers.values()] == [8, 8, 8]
    with pytest.raises(TypeError, match="unknown settings"):
        build_model("casmvsnet", focal_gamma=(1, 1, 1))  # a UniMVSNet setting
    with pytest.raises(ValueError, match="multiple of 8"):
        build_model("casmvsnet", ndepths=(48, 30, 8))
    with pytest.raises(ValueError, match="one value per stage"):
        build_model("unimvsnet", depth_interval_ratios=(4, 2))


def test_plugin_slots_and_defaults():
    for cls in (CasMVSNet, UniMVSNet):
        bb = cls()
        assert bb.plugin_slots() == {"cost": {1: 32, 2: 16, 3: 8}, "regression": {(1, 1): 48, (2, 1): 32, (3, 1): 8}}
        cf = CostFormer(cls())
        assert sorted(cf.backbone.cost_transformers) == ["stage1", "stage2", "stage3"]
        assert sorted(cf.backbone.regression_transformers) == ["stage1_iter1", "stage2_iter1", "stage3_iter1"]
        for s, c in ((1, 32), (2, 16), (3, 8)):
            rdact = cf.backbone.cost_transformers[f"stage{s}"]
            assert isinstance(rdact, RDACT) and rdact.embed.in_channels == c and rdact.embed.out_channels == 8
            assert len(rdact.layers) == 2
        for s, d in ((1, 48), (2, 32), (3, 8)):
            rrt = cf.backbone.regression_transformers[f"stage{s}_iter1"]
            assert isinstance(rrt, RRT) and rrt.depth == d and rrt.embed.out_channels == d  # E = D


# ----------------------------------------------------------------------------------------------
# forward
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NEW_NAMES)
@pytest.mark.parametrize("n_views,h,w", [(3, 64, 80), (5, 60, 76)])
def test_forward_shapes_and_finite(name, n_views, h, w):
    model = build_model(name).eval()
    images, k, e, dmin, dmax = scene(2, n_views, h, w)
    with torch.no_grad():
        out = model(images, k, e, dmin, dmax)
    assert out["depth"].shape == (2, 1, h, w) and out["confidence"].shape == (2, 1, h, w)
    assert torch.isfinite(out["depth"]).all() and torch.isfinite(out["confidence"]).all()
    assert (out["confidence"] >= 0).all() and (out["confidence"] <= 1 + 1e-6).all()
    hp, wp = -(-h // 32) * 32, -(-w // 32) * 32
    for s, f, d in ((1, 4, 48), (2, 2, 32), (3, 1, 8)):
        (depth,) = out["stage_depths"][s]
        hyps, step = out["hypotheses"][s], out["intervals"][s]
        assert depth.shape == (2, 1, hp // f, wp // f)
        assert hyps.shape == out["logits"][s].shape == (2, d, hp // f, wp // f)
        assert torch.isfinite(out["logits"][s]).all() and (hyps > 0).all()
        assert torch.allclose(hyps.diff(dim=1), step.view(2, 1, 1, 1).expand(2, d - 1, *hyps.shape[-2:]), rtol=1e-4, atol=1e-6)
        lo, hi = hyps[:, :1], hyps[:, -1:]
        if "casmvsnet" in name:  # an expectation stays inside the hypotheses
            assert (depth >= lo - 1e-4).all() and (depth <= hi + 1e-4).all()
        else:  # winner plus an offset of at most one interval
            assert (depth >= lo - 1e-4).all() and (depth <= hi + step.view(2, 1, 1, 1) + 1e-4).all()
    assert torch.equal(out["depth"], out["stage_depths"][3][0][..., :h, :w])
    # stage 1 spans the whole range, later stages centre on the previous depth
    assert torch.allclose(out["hypotheses"][1][:, 0], torch.full_like(out["hypotheses"][1][:, 0], 2.0))
    assert torch.allclose(out["hypotheses"][1][:, -1], torch.full_like(out["hypotheses"][1][:, 0], 6.0))


def test_forward_rejects_bad_inputs():
    model = CasMVSNet().eval()
    images, k, e, dmin, dmax = scene(1, 3, 32, 32)
    with pytest.raises(ValueError, match="intrinsics"):
        model(images, k[:, :2], e, dmin, dmax)
    with pytest.raises(ValueError, match="depth ranges"):
        model(images, k, e, dmax, dmin)
    with pytest.raises(ValueError, match="at least one source"):
        model(images[:, :1], k[:, :1], e[:, :1], dmin, dmax)


@pytest.mark.parametrize("cls", [CasMVSNet, UniMVSNet])
def test_costformer_starts_as_its_backbone(cls):
    torch.manual_seed(1)
    plain = cls()
    cf = CostFormer(cls())
    missing, unexpected = cf.backbone.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all("transformers" in k for k in missing)
    images, k, e, dmin, dmax = scene(2, 3, 64, 80)

    def run(model):
        with torch.no_grad():  # training mode: batch statistics give the features an O(1) scale
            return model.train()(images, k, e, dmin, dmax)

    a, b = run(cf), run(plain)
    for s in (1, 2, 3):
        assert torch.equal(a["logits"][s], b["logits"][s])  # REC / RER add exact zeros
        assert torch.equal(a["stage_depths"][s][0], b["stage_depths"][s][0])
        assert torch.equal(a["hypotheses"][s], b["hypotheses"][s])
    assert torch.equal(a["depth"], b["depth"]) and torch.equal(a["confidence"], b["confidence"])
    with torch.no_grad():  # ... and stops being the identity once REC / RER move
        for m in cf.backbone.cost_transformers.values():
            m.rec.weight.normal_(0, 0.5)
        for m in cf.backbone.regression_transformers.values():
            m.rer.weight.normal_(0, 0.5)
    a = run(cf)
    for s in (1, 2, 3):
        assert (a["logits"][s] - b["logits"][s]).abs().max() > 1e-2


@pytest.mark.parametrize("name", ["costformer-casmvsnet", "costformer-unimvsnet"])
def test_backward_reaches_every_parameter(name):
    torch.manual_seed(2)
    model = build_model(name).train()
    with torch.no_grad():  # leave the identity start so gradients reach the transformers' insides
        for m in model.backbone.cost_transformers.values():
            m.rec.weight.normal_(0, 0.1)
        for m in model.backbone.regression_transformers.values():
            m.rer.weight.normal_(0, 0.1)
    images, k, e, dmin, dmax = scene(2, 3, 64, 64)
    out = model(images, k, e, dmin, dmax)
    gt = 2.5 + 3 * torch.rand(2, 1, 64, 64)
    loss, terms = model.loss(out, gt, torch.ones_like(gt, dtype=torch.bool))
    assert set(terms) == {"stage1", "stage2", "stage3"} and torch.isfinite(loss)
    loss.backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
    assert not no_grad, no_grad


# ----------------------------------------------------------------------------------------------
# hypotheses
# ----------------------------------------------------------------------------------------------
def test_stage1_hypotheses_are_uniform_over_the_range():
    hyps, step = uniform_hypotheses(torch.tensor([2.0, 425.0]), torch.tensor([6.0, 935.0]), 48, 3, 5)
    assert hyps.shape == (2, 48, 3, 5)
    assert torch.allclose(step, torch.tensor([4.0 / 47, 510.0 / 47]))
    assert torch.allclose(hyps[0, :, 1, 2], torch.linspace(2.0, 6.0, 48), atol=1e-6)
    assert torch.allclose(hyps[1, :, 0, 0], torch.linspace(425.0, 935.0, 48), atol=1e-3)


@pytest.mark.parametrize("cls", [CasMVSNet, UniMVSNet])
def test_stage2_and_3_hypotheses_centre_on_the_previous_depth(cls):
    """Windows of ndepth/2 · ratio · Δ each side, around the previous depth resampled as each original
    does: CasMVSNet bilinear up to the image and down to the stage, UniMVSNet bilinear to the stage
    (both align_corners=False)."""
    import torch.nn.functional as F

    model = cls()
    dmin, dmax = torch.tensor([2.0]), torch.tensor([6.0])
    base = 4.0 / 192
    prev = torch.full((1, 1, 4, 5), 4.0)
    hyps, step = model.hypotheses(2, prev, dmin, dmax, (16, 20), (8, 10))  # 32 hypotheses, ratio 2
    assert hyps.shape == (1, 32, 8, 10)
    half = 16 * 2 * base  # ndepth / 2 * ratio * base interval
    assert math.isclose(step.item(), 32 * 2 * base / 31, rel_tol=1e-6)
    assert torch.allclose(hyps[0, :, 3, 7], torch.linspace(4.0 - half, 4.0 + half, 32), atol=1e-5)
    prev[..., 1, 2] = 3.0
    hyps, _ = model.hypotheses(2, prev, dmin, dmax, (16, 20), (8, 10))
    if cls is CasMVSNet:
        centre = F.interpolate(F.interpolate(prev, size=(16, 20), mode="bilinear"), size=(8, 10), mode="bilinear")
    else:
        centre = F.interpolate(prev, size=(8, 10), mode="bilinear")
    assert torch.allclose(hyps, centre - half + torch.arange(32.0).view(1, 32, 1, 1) * step, atol=1e-5)
    hyps3, step3 = model.hypotheses(3, torch.full((1, 1, 8, 10), 4.0), dmin, dmax, (16, 20), (16, 20))  # 8, ratio 1
    assert hyps3.shape == (1, 8, 16, 20)
    assert torch.allclose(hyps3[0, :, 7, 7], torch.linspace(4.0 - 4 * base, 4.0 + 4 * base, 8), atol=1e-6)
    assert math.isclose(step3.item(), 8 * base / 7, rel_tol=1e-6)
    assert not hyps.requires_grad


def test_hypothesis_windows_are_not_clamped_and_the_model_stays_finite():
    """A wide range (0.5 to 50) puts stage 2's window below 0 near depth_min, as in the originals; the
    warp samples nothing behind the camera, so the model stays finite."""
    interval = torch.tensor([(50.0 - 0.5) / 192 * 2])
    hyps, step = local_hypotheses(torch.tensor([1.0, 20.0]).view(1, 1, 1, 2), 32, interval)
    assert hyps[0, 0, 0, 0] < 0 and torch.allclose(hyps.diff(dim=1), step.view(1, 1, 1, 1).expand(1, 31, 1, 2))
    images, k, e, _, _ = scene(1, 3, 64, 64)
    with torch.no_grad():
        out = build_model("casmvsnet").eval()(images, k, e, torch.tensor([0.5]), torch.tensor([50.0]))
    assert torch.isfinite(out["depth"]).all()


def test_source_features_are_zero_in_the_padding():
    feat = torch.randn(2, 3, 4, 8, 10)  # features at 1/4 of images padded to 32 x 40
    # 29 x 37: feature row 7 is image row 28 and column 9 image column 36, both in the image
    assert zero_source_padding(feat, 29, 37, 32, 40) is feat
    out = zero_source_padding(feat, 25, 33, 32, 40)  # rows 0-6 (row 6 = image row 24) and columns 0-8 are image
    assert torch.equal(out[:, 0], feat[:, 0])  # the reference view untouched
    assert torch.equal(out[:, 1:, :, :7, :9], feat[:, 1:, :, :7, :9])
    assert not out[:, 1:, :, 7:].any() and not out[:, 1:, :, :, 9:].any()
    assert zero_source_padding(feat, 32, 40, 32, 40) is feat  # no padding: the same tensor


def test_the_half_pixel_shift_samples_where_the_originals_sample():
    """The originals normalise x / ((W - 1) / 2) - 1 and sample with align_corners=False; our warp
    (align_corners=True) with the shift in the source projection reads the same values."""
    import torch.nn.functional as F

    from costformer.ops import homography_warp
    from costformer.ops.warp import source_pixel_coords

    torch.manual_seed(3)
    src = torch.randn(1, 4, 12, 16)
    _, k, e, _, _ = scene(1, 2, 12, 16)
    proj = torch.eye(4).repeat(1, 2, 1, 1)
    proj[..., :3, :4] = k @ e[..., :3, :4]
    depth = 2.0 + 4 * torch.rand(1, 5, 12, 16)
    x, y, _ = source_pixel_coords(proj[:, 1], proj[:, 0], depth)
    grid = torch.stack((x / 7.5 - 1, y / 5.5 - 1), -1).view(1, 5 * 12, 16, 2)
    theirs = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=False).view(1, 4, 5, 12, 16)
    ours = homography_warp(src, half_pixel_shifted(proj[:, 1], 12, 16), proj[:, 0], depth)
    assert torch.allclose(ours, theirs, atol=1e-5)
    assert not torch.allclose(homography_warp(src, proj[:, 1], proj[:, 0], depth), theirs, atol=1e-3)


# ----------------------------------------------------------------------------------------------
# unification representation
# ----------------------------------------------------------------------------------------------
def test_unification_target_on_hand_built_cases():
    hyps = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 4, 1, 1).expand(1, 4, 1, 6).contiguous()
    gt = torch.tensor([2.5, 2.0, 4.0, 4.75, 0.5, 5.0]).view(1, 1, 1, 6)
    target, q_plus = unification_target(hyps, torch.tensor([1.0]), gt)
    expected = torch.tensor([
        [0, 0.5, 0, 0],  # exactly between two hypotheses: half way, at the lower bin
        [0, 1.0, 0, 0],  # on a hypothesis
        [0, 0, 0, 1.0],  # on the last one
        [0, 0, 0, 0.25],  # inside the last bin, beyond the last hypothesis
        [0, 0, 0, 0],  # below the window
        [0, 0, 0, 0],  # one interval past the last hypothesis: outside
    ]).t().view(1, 4, 1, 6)
    assert torch.allclose(target, expected)
    assert torch.allclose(q_plus.flatten(), torch.tensor([0.5, 1.0, 1.0, 0.25, 1.0, 1.0]))


def test_unity_regression_inverts_the_target():
    hyps = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 4, 1, 1)
    logits = torch.tensor([-3.0, 0.0, -2.0, -4.0]).view(1, 4, 1, 1)  # p = 0.5 at the winner, d = 2
    assert torch.allclose(unity_regression(logits, hyps, torch.tensor([1.0])), torch.tensor(2.5).view(1, 1, 1, 1))
    # random ground truth inside the window: the logits of its own target regress it back
    g = torch.Generator().manual_seed(5)
    hyps, step = uniform_hypotheses(torch.tensor([2.0]), torch.tensor([6.0]), 48, 6, 7)
    gt = 2.0 + 4.0 * torch.rand(1, 1, 6, 7, generator=g)
    target, _ = unification_target(hyps, step, gt)
    assert ((target > 0).sum(1) == 1).all()
    logits = torch.logit(target.clamp(1e-4, 1 - 1e-6))
    assert torch.allclose(unity_regression(logits, hyps, step), gt, atol=1e-4)


def _ufl_by_hand(p, q, gamma, alpha):
    """One pixel of the Unified Focal Loss written out with floats."""
    s5 = lambda x: 1.0 / (1.0 + 5.0 ** (-x))  # noqa: E731
    qp = max(q) if max(q) > 0 else 1.0
    total = 0.0
    for pi, qi in zip(p, q):
        bce = -(qi * math.log(pi) + (1 - qi) * math.log(1 - pi))
        if qi > 0:
            w = (1 + 4 * (s5(abs(qi - pi) / qp) - 0.5)) ** gamma
        else:
            w = alpha * (2 * (s5(pi / qp) - 0.5)) ** gamma
        total += bce * w
    return total / len(p)


def test_unified_focal_loss_on_a_hand_computed_case():
    p = [0.2, 0.6, 0.1, 0.5]
    q = [0.0, 0.75, 0.0, 0.0]
    logits = torch.logit(torch.tensor(p, dtype=torch.float64)).view(1, 4, 1, 1)
    target = torch.tensor(q, dtype=torch.float64).view(1, 4, 1, 1)
    q_plus = torch.tensor(0.75, dtype=torch.float64).view(1, 1, 1, 1)
    mask = torch.ones(1, 1, 1, 1, dtype=torch.bool)
    for gamma, alpha in ((2.0, 0.75), (1.0, 0.5), (0.0, 0.25)):
        got = unified_focal_loss(logits, target, q_plus, mask, gamma, alpha).item()
        assert math.isclose(got, _ufl_by_hand(p, q, gamma, alpha), rel_tol=1e-6)
    # gamma 2 / alpha 0.75 on paper: BCE 0.2231, 0.6122, 0.1054, 0.6931; weights 0.0335, 1.7401, 0.0086, 0.1803
    assert math.isclose(unified_focal_loss(logits, target, q_plus, mask, 2.0, 0.75).item(), 0.29966, abs_tol=1e-4)
    assert unified_focal_loss(logits, target, q_plus, ~mask, 2.0, 0.75).item() == 0.0


def test_unimvsnet_loss_weights_its_stages():
    """Three stages of a 4 x 4 image (1 x 1, 2 x 2, 4 x 4 maps), each pixel the hand-built case."""
    model = UniMVSNet()
    p = [0.2, 0.6, 0.1, 0.5]
    hyps1 = torch.tensor([1.0, 2.0, 3.0, 4.0])
    gt_value = 2.25  # bin 1, target 0.75
    outputs = {"depth": torch.zeros(1, 1, 4, 4), "logits": {}, "hypotheses": {}, "intervals": {}}
    for s, n in ((1, 1), (2, 2), (3, 4)):
        outputs["logits"][s] = torch.logit(torch.tensor(p)).view(1, 4, 1, 1).expand(1, 4, n, n)
        outputs["hypotheses"][s] = hyps1.view(1, 4, 1, 1).expand(1, 4, n, n)
        outputs["intervals"][s] = torch.tensor([1.0])
    gt = torch.full((1, 1, 4, 4), gt_value)
    loss, terms = model.loss(outputs, gt, torch.ones(1, 1, 4, 4, dtype=torch.bool))
    q = [0.0, 0.75, 0.0, 0.0]
    by_hand = {s: _ufl_by_hand(p, q, g, a) for s, g, a in ((1, 2, 0.75), (2, 1, 0.5), (3, 0, 0.25))}
    for s in (1, 2, 3):
        assert math.isclose(terms[f"stage{s}"].item(), by_hand[s], rel_tol=1e-5)
    assert math.isclose(loss.item(), 0.5 * by_hand[1] + 1.0 * by_hand[2] + 2.0 * by_hand[3], rel_tol=1e-5)
    # masked pixels never count: a different ground truth there changes nothing
    gt2 = gt.clone()
    gt2[..., 2:, :] = 3.9
    mask = torch.ones(1, 1, 4, 4, dtype=torch.bool)
    mask[..., 2:, :] = False
    assert math.isclose(model.loss(outputs, gt2, mask)[1]["stage3"].item(), by_hand[3], rel_tol=1e-5)


# ----------------------------------------------------------------------------------------------
# CasMVSNet loss
# ----------------------------------------------------------------------------------------------
def test_casmvsnet_loss_on_a_hand_built_case():
    h, w = 60, 76  # stage maps live on the padded 64 x 96 grid
    gt = torch.full((1, 1, h, w), 4.0)
    mask = torch.ones(1, 1, h, w, dtype=torch.bool)
    mask[..., :10, :] = False
    preds = {1: 4.5, 2: 5.0, 3: 6.5}  # smooth-L1: 0.5·0.5² = 0.125, 0.5·1² = 0.5, 2.5 − 0.5 = 2.0
    outputs = {"depth": torch.full((1, 1, h, w), 6.5),
               "stage_depths": {s: [torch.full((1, 1, 64 // f, 96 // f), preds[s])] for s, f in ((1, 4), (2, 2), (3, 1))}}
    loss, terms = CasMVSNet().loss(outputs, gt, mask)
    assert {k: round(v.item(), 6) for k, v in terms.items()} == {"stage1": 0.125, "stage2": 0.5, "stage3": 2.0}
    assert math.isclose(loss.item(), 0.5 * 0.125 + 1.0 * 0.5 + 2.0 * 2.0, rel_tol=1e-6)
    # padded and masked pixels never count
    outputs["stage_depths"][2][0][..., 30:, :] = 100.0  # rows 60..63 of the padded grid at 1/2
    outputs["stage_depths"][3][0][..., :10, :] = 100.0  # masked rows
    outputs["stage_depths"][3][0][..., 76:] = 100.0  # padded columns
    terms = CasMVSNet().loss(outputs, gt, mask)[1]
    assert math.isclose(terms["stage2"].item(), 0.5, rel_tol=1e-6) and math.isclose(terms["stage3"].item(), 2.0, rel_tol=1e-6)
    with pytest.raises(ValueError, match="depth_gt"):
        CasMVSNet().loss(outputs, gt[..., :50], mask[..., :50])


# ----------------------------------------------------------------------------------------------
# through the commands
# ----------------------------------------------------------------------------------------------
def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    return env


@pytest.fixture(scope="module")
def synthetic_cache(tmp_path_factory):
    from costformer.train import synthetic_scene_dirs

    path = tmp_path_factory.mktemp("synthetic")
    synthetic_scene_dirs(str(path), 2, 0, 4, 80, 64)
    return path


@pytest.mark.parametrize("name", ["costformer-casmvsnet", "costformer-unimvsnet"])
def test_train_command_runs_the_cascade(name, tmp_path, synthetic_cache):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "costformer.cli", "train", "--model", name, "--out", str(out), "--cache", str(synthetic_cache),
           "--steps", "2", "--checkpoint-every", "2", "--scenes", "2", "--scene-views", "4", "--width", "80", "--height", "64",
           "--views", "3", "--batch-size", "1", "--log-every", "1", "--no-progress", "--model-overrides", '{"rdact_layers": 1}']
    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    with open(out / "metrics.jsonl") as f:
        rows = [json.loads(line) for line in f]
    assert [r["step"] for r in rows] == [1, 2]
    assert all(math.isfinite(r["loss"]) and r["loss"] > 0 for r in rows)
    assert {"loss/stage1", "loss/stage2", "loss/stage3"} <= set(rows[0])
    model = load_model(out / "last.pt")
    assert isinstance(model.backbone, CasMVSNet if "casmvsnet" in name else UniMVSNet)
    assert all(len(t.layers) == 1 for t in model.backbone.cost_transformers.values())


@pytest.fixture(scope="module")
def tiny_scene(render_scene):
    return render_scene("cascade_cli", views=4, width=80, height=64, seed=3, gt_density=0.3)


def test_infer_command_with_costformer_unimvsnet(tiny_scene, tmp_path):
    out = tmp_path / "out"
    assert cli.main(["infer", str(tiny_scene), "--model", "costformer-unimvsnet", "--convention", "mvsnet",
                     "--num-views", "3", "--out", str(out), "--device", "cpu", "--no-png"]) == 0
    from costformer.data import read_pfm

    for v in range(4):
        d = read_pfm(out / "depth" / f"{v:08d}.pfm")
        c = read_pfm(out / "confidence" / f"{v:08d}.pfm")
        assert d.shape == c.shape == (64, 80) and np.isfinite(d).all() and (d > 0).any()
        assert (c >= 0).all() and (c <= 1 + 1e-5).all()


def test_checkpoint_round_trip_with_cascade_overrides(tmp_path):
    overrides = {"ndepths": (16, 16, 8), "rdact_embed": 4}
    model = build_model("costformer-casmvsnet", **overrides)
    path = tmp_path / "c.pt"
    save_checkpoint(path, model, "costformer-casmvsnet", overrides, step=1)
    loaded = load_model(path)
    assert loaded.backbone.plugin_slots()["regression"][(1, 1)] == 16
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k


# ----------------------------------------------------------------------------------------------
# the fused variance cost serves the cascade (whole model, outputs and every gradient)
# ----------------------------------------------------------------------------------------------
def _fused_vs_reference(name, backend, device, h, w):
    """The fused build against the reference, both in fp32, anchored on the reference in fp64.

    Comparing two fp32 runs with a fixed tolerance is fragile: on a GPU cuDNN's convolutions run in
    TF32 by default, which rounds two inputs that differ by 1e-6 to values 1e-3 apart now and then,
    and three cascade stages compound it. So the float64 reference is the truth and the fused build
    must be about as close to it as the fp32 reference is (errors are relative L2)."""
    from costformer import use_backend

    torch.manual_seed(0)
    model = build_model(name).to(device).train()
    with torch.no_grad():
        for m in model.backbone.cost_transformers.values():
            m.rec.weight.normal_(0, 0.2)
    images, k, e, dmin, dmax = (t.to(device) for t in scene(1, 3, h, w))
    gt = torch.full((1, 1, h, w), 4.0, device=device)
    mask = torch.ones_like(gt, dtype=torch.bool)
    got = {}
    for be, dtype in (("reference", torch.float64), ("reference", torch.float32), (backend, torch.float32)):
        model.to(dtype).zero_grad(set_to_none=True)
        with use_backend(be):
            out = model(images.to(dtype), k, e, dmin, dmax)
            loss = model.loss(out, gt, mask)[0]
        loss.backward()
        assert torch.isfinite(out["depth"]).all()
        got[be, dtype] = (out["depth"].detach().double(),
                          torch.cat([p.grad.flatten() for p in model.parameters()]).double())
    d64, g64 = got["reference", torch.float64]

    def rel(a, b):
        return float((a - b).norm() / b.norm())

    (d_ref, g_ref), (d, g) = got["reference", torch.float32], got[backend, torch.float32]
    d_ref_err, g_ref_err = rel(d_ref, d64), rel(g_ref, g64)
    d_err, g_err = rel(d, d64), rel(g, g64)
    msg = (f"vs fp64: depth rel {d_err:.2e} (fp32 reference {d_ref_err:.2e}), grads rel {g_err:.2e} "
           f"(fp32 reference {g_ref_err:.2e}); fused vs fp32 reference: depth {rel(d, d_ref):.2e}, "
           f"grads {rel(g, g_ref):.2e}")
    print(msg)
    assert d_err <= 3 * d_ref_err + 1e-5, msg
    assert g_err <= 3 * g_ref_err + 1e-4, msg


@pytest.mark.gpu
@pytest.mark.parametrize("name", ["costformer-casmvsnet", "costformer-unimvsnet"])
def test_fused_variance_cost_in_the_model_gpu(name):
    _fused_vs_reference(name, "auto", "cuda", 128, 160)


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("COSTFORMER_SLOW_TESTS"), reason="about two minutes in the Triton interpreter; "
                    "set COSTFORMER_SLOW_TESTS=1")
def test_fused_variance_cost_in_the_model_triton_interpreter(interpret_triton):
    """The Triton kernels through the interpreter on the CPU, the whole model."""
    _fused_vs_reference("costformer-unimvsnet", "triton", "cpu", 32, 32)
