"""PatchmatchNet against the official network: its published files load as they are, and with them
our model gives the official TorchScript module's output (fp32, CPU), CostFormer at its identity
start too; the real motorcycle pair through infer → evaluate gives the official figures.

Needs ``../shared/peers/patchmatchnet/`` (the published checkpoint and TorchScript module); skipped
with the reason where that folder is absent, as in a user's clone.
"""
import contextlib
import copy
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from costformer.checkpoint import CheckpointError, load_checkpoint, load_model, save_checkpoint
from costformer.data import MVSSceneDataset
from costformer.models import build_model

PEERS = Path(__file__).resolve().parents[2] / "shared" / "peers" / "patchmatchnet"
PARAMS, MODULE = PEERS / "params_000007.ckpt", PEERS / "module_000007.pt"
needs_peers = pytest.mark.skipif(not MODULE.is_file() or not PARAMS.is_file(),
                                 reason=f"the published PatchmatchNet files are not at {PEERS}")
SHIPPED = Path(__file__).resolve().parents[1] / "costformer" / "weights"


@pytest.fixture(scope="module")
def official():
    return torch.jit.load(str(MODULE), map_location="cpu").eval()


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A rendered scene (structure, not noise) of 6 views at 100x76 (sides not multiples of 8)."""
    from costformer.data import synthetic as S

    root = tmp_path_factory.mktemp("scene")
    S.write_scene(root, seed=11, num_views=6, width=100, height=76, gt_density=0.02)
    return root


def _sample(root, n_views, size=None):
    s = MVSSceneDataset(root, "mvsnet", num_views=n_views, multiple=1, size=size, load_depth=False)[0]
    return [s[k].unsqueeze(0) for k in ("images", "intrinsics", "extrinsics", "depth_min", "depth_max")]


def _official_output(module, images, k, e, dmin, dmax, seed):
    torch.manual_seed(seed)
    with torch.no_grad():  # the module scales the intrinsics in place when it resizes: a clone
        depth, conf, _ = module([images[:, i] for i in range(images.shape[1])], k.clone(), e, dmin, dmax)
    return depth, conf


def _agreement(ours: dict, depth, conf, dmin, dmax):
    rel = (ours["depth"] - depth).abs() / (dmax - dmin).view(-1, 1, 1, 1)
    return float((rel <= 1e-4).float().mean()), float((ours["confidence"][:, 0] - conf).abs().mean())


@needs_peers
def test_both_published_files_load_as_the_same_official_weights():
    a, b = load_checkpoint(PARAMS), load_checkpoint(MODULE)
    assert a["model_name"] == b["model_name"] == "patchmatchnet" and a["config"] == b["config"] == {}
    assert a["source"]["layout"] == "patchmatchnet-params" and b["source"]["layout"] == "patchmatchnet-torchscript"
    assert a["model"].keys() == b["model"].keys() and len(a["model"]) == 242
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    model = load_model(MODULE)
    assert sum(p.numel() for p in model.parameters()) == 222_632  # the official count
    assert not any(p.requires_grad for p in model.patchmatch_1.propa_conv.parameters())  # never used: frozen


@needs_peers
@pytest.mark.parametrize("n_views,size", [(2, (96, 72)), (3, None), (5, None)])
def test_official_numerics_on_a_rendered_scene(official, rendered, n_views, size):
    """Sides multiples of 8 (96x72) and not (100x76); 2, 3 and 5 views; the same seed before each call
    (the same random first hypotheses): the issue's bar is 99.9 % of depth pixels within 1e-4 of the
    range and confidence within 1e-4 on average; on the CPU the two agree to the last bit."""
    model = load_model(PARAMS)
    images, k, e, dmin, dmax = _sample(rendered, n_views, size)
    depth, conf = _official_output(official, images, k, e, dmin, dmax, seed=3)
    torch.manual_seed(3)
    with torch.no_grad():
        ours = model(images, k, e, dmin, dmax)
    assert ours["depth"].shape == depth.shape and ours["confidence"].shape == (1, 1, *conf.shape[-2:])
    within, conf_mad = _agreement(ours, depth, conf, dmin, dmax)
    assert within >= 0.999 and conf_mad <= 1e-4
    assert torch.equal(ours["depth"], depth) and torch.equal(ours["confidence"][:, 0], conf)
    torch.manual_seed(4)  # another draw moves the output: the comparison is not of a constant
    with torch.no_grad():
        assert not torch.equal(model(images, k, e, dmin, dmax)["depth"], depth)


@needs_peers
def test_costformer_from_the_official_init_is_the_official_model(official, rendered, tmp_path, capsys):
    """``train --init`` with the published file: RDACT / RRT at their identity start, the output is
    the official one (the shipped CostFormer weights were fine-tuned from this start)."""
    from costformer.train import init_weights

    cf = build_model("costformer-patchmatchnet")
    report = init_weights(cf, "costformer-patchmatchnet", str(PARAMS))
    assert "initialised 242 of" in report
    images, k, e, dmin, dmax = _sample(rendered, 3)
    depth, conf = _official_output(official, images, k, e, dmin, dmax, seed=1)
    torch.manual_seed(1)
    with torch.no_grad():
        out = cf.eval()(images, k, e, dmin, dmax)
    assert torch.equal(out["depth"], depth) and torch.equal(out["confidence"][:, 0], conf)


@needs_peers
def test_shipped_patchmatchnet_weights_are_the_official_ones():
    shipped = load_checkpoint(SHIPPED / "patchmatchnet.pt")
    official = load_checkpoint(PARAMS)
    assert shipped["source"]["sha256"] == official["source"]["sha256"] and "MIT" in shipped["source"]["licence"]
    assert all(torch.equal(shipped["model"][k], v) for k, v in official["model"].items())


@needs_peers
def test_convert_writes_a_checkpoint_that_records_its_source(tmp_path):
    out = tmp_path / "pmn.pt"
    cli = [sys.executable, "-m", "costformer", "convert"]
    r = subprocess.run(cli + [str(MODULE), str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    ckpt = load_checkpoint(out)
    assert ckpt["format"] == "costformer-checkpoint" and ckpt["source"]["layout"] == "patchmatchnet-torchscript"
    r = subprocess.run(cli + [str(out), str(tmp_path / "again.pt")], capture_output=True, text=True)
    assert r.returncode == 2 and "costformer checkpoint already" in r.stderr and not (tmp_path / "again.pt").exists()


def test_other_layouts_fail_with_one_line_naming_the_expected_layout(tmp_path):
    bad = tmp_path / "other.ckpt"
    torch.save({"model": {"module.encoder.weight": torch.ones(2), "module.head.bias": torch.ones(1)}}, bad)
    with pytest.raises(CheckpointError, match=r"expected .*PatchmatchNet's published params.*encoder\.weight") as e:
        load_model(bad)
    assert "\n" not in str(e.value)
    # the official key names with a tensor of another shape: named, nothing loaded
    state = build_model("patchmatchnet").state_dict()
    state["upsample_net.res.weight"] = torch.ones(1, 8, 5, 5)
    torch.save({"model": state}, bad)
    with pytest.raises(CheckpointError, match=r"of another shape upsample_net\.res\.weight"):
        load_model(bad)


def test_a_checkpoint_of_the_earlier_unofficial_patchmatchnet_is_refused(tmp_path):
    state = {"patchmatch.stage3.eval_conv.weight": torch.ones(1), "refinement.res.weight": torch.ones(1)}
    torch.save({"format": "costformer-checkpoint", "version": 1, "model_name": "patchmatchnet", "config": {},
                "model": state}, tmp_path / "old.pt")
    with pytest.raises(CheckpointError, match="was not the original network.*cannot be converted"):
        load_model(tmp_path / "old.pt")


def test_a_costformer_checkpoint_of_the_official_network_round_trips(tmp_path):
    torch.manual_seed(0)
    model = build_model("patchmatchnet")
    save_checkpoint(tmp_path / "a.pt", model, "patchmatchnet")
    again = load_model(tmp_path / "a.pt")
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), again.state_dict().values()))


def test_motorcycle_pair_infer_and_evaluate_give_the_official_figures(tmp_path):
    """Real photographs: the Middlebury motorcycle pair (scikit-image's files), 741x500, 2 views,
    through the code paths of ``infer`` → ``evaluate`` with the shipped weights: the official
    PatchmatchNet's figures (67.1 % within 1 %, 80.7 % within 2 %, 89.0 % within 5 %, median 0.61 %)."""
    pytest.importorskip("skimage")
    from costformer.data.motorcycle import write_motorcycle_scene
    from costformer.eval.evaluate import evaluate_depths
    from costformer.eval.infer import infer_scene

    scene = write_motorcycle_scene(tmp_path / "motorcycle")
    model = load_model(SHIPPED / "patchmatchnet.pt")
    ds = MVSSceneDataset(scene, "mvsnet", num_views=2, load_depth=False, multiple=1)
    assert infer_scene(model, ds, os.path.join(scene, "out"), write_png=False) == [0]
    m = evaluate_depths(os.path.join(scene, "out", "depth"), os.path.join(scene, "depths"), os.path.join(scene, "masks"))
    assert m["pixels"] == 343_274
    assert abs(m["within_1%_rel_%"] - 67.1) < 0.5 and abs(m["within_2%_rel_%"] - 80.7) < 0.5
    assert abs(m["within_5%_rel_%"] - 89.0) < 0.5 and abs(m["median_rel_error_%"] - 0.61) < 0.03


@needs_peers
@pytest.mark.gpu
@pytest.mark.parametrize("size,n_views", [((324, 244), 5), ((640, 512), 3)], ids=["324x244-5views", "640x512-3views"])
def test_fused_build_on_the_gpu_matches_the_official_module_on_the_gpu(tmp_path, size, n_views):
    """Our build with the official weights against the TorchScript module on the same GPU, the same
    seed, both in IEEE fp32 (:func:`costformer.testing.ieee_fp32`: no TF32 convolutions).

    * Our network op by op (the reference ops, batch norm as it is) with its 2D nets' weights NCHW,
      as the module's: the module's depth to 1e-6 (the same ops). On a GPU those nets keep their
      weights NHWC (:class:`costformer.models.layers.ChannelsLastOnCuda`), where cuDNN rounds
      otherwise: op by op in NHWC is held to the module's own spread, as the fused build is.
    * The fused build (Triton / CUDA warp + correlation, the fused pointwise nets, batch norm
      folded; also replayed from a CUDA graph): within the module's own spread. PatchMatch's
      discrete steps (the sort of the hypotheses, their selection) amplify rounding, so the
      module against itself with other cuDNN convolution algorithms (``cudnn.benchmark``) differs
      too — on an H200 by 1.0e-4 relative (L2) at 324x244 with 5 views and 1.5e-3 (90.3 % of the
      pixels within 1e-3) at 640x512 with 3 views, where the fused build gave 7.7e-5 and 1.25e-3
      (88.9 %). The bound: relative L2 at most max(1e-3, 1.5x that spread), and a share of pixels
      within 1e-3 at most 5 points below the module's against itself (and 99 % where that is 100 %).
    """
    from costformer import use_backend
    from costformer.data import synthetic as S
    from costformer.models.graphed import GraphedInference
    from costformer.models.inference import fold_batchnorm
    from costformer.testing import ieee_fp32

    def rel_and_share(ours, depth):
        return (float((ours - depth).norm() / depth.norm()),
                float(((ours - depth).abs() / depth <= 1e-3).float().mean()))

    S.write_scene(tmp_path, seed=5, num_views=n_views + 1, width=size[0], height=size[1], gt_density=0.01)
    inputs = [t.cuda() for t in _sample(tmp_path, n_views)]
    benchmark = torch.backends.cudnn.benchmark
    try:
        with ieee_fp32():
            module = torch.jit.load(str(MODULE), map_location="cuda").eval()
            torch.backends.cudnn.benchmark = False
            depth, _ = _official_output(module, *inputs, seed=2)
            torch.backends.cudnn.benchmark = True
            spread, official_share = rel_and_share(_official_output(module, *inputs, seed=2)[0], depth)
            torch.backends.cudnn.benchmark = False
            model = load_model(PARAMS, map_location="cuda")
            assert model.feature.conv0.conv.weight.is_contiguous(memory_format=torch.channels_last)
            official_layout = copy.deepcopy(model)  # the 2D nets' weights NCHW, as the module's
            for net in (official_layout.feature, official_layout.upsample_net):
                for p in net.parameters():
                    p.data = p.data.contiguous()
            torch.manual_seed(2)
            with torch.no_grad(), use_backend("reference"):
                op_by_op = official_layout(*inputs)["depth"]
            folded = fold_batchnorm(model)
            graphed = GraphedInference(folded)
            runs = {}
            for label, run in (("op by op, NHWC", model), ("fused+fold", folded), ("graph: eager first call", graphed),
                               ("graph: replay", graphed)):
                torch.manual_seed(2)
                with torch.no_grad(), (use_backend("reference") if label.startswith("op by op") else contextlib.nullcontext()):
                    runs[label] = run(*inputs)["depth"]
    finally:
        torch.backends.cudnn.benchmark = benchmark
    assert graphed.captures == 1
    print(f"official against itself (other cuDNN algorithms): relative L2 {spread:.2e}, "
          f"{official_share:.2%} of pixels within 1e-3")
    print(f"op by op: relative L2 {rel_and_share(op_by_op, depth)[0]:.2e}")
    assert rel_and_share(op_by_op, depth)[0] <= 1e-6
    for label, ours in runs.items():
        rel_l2, share = rel_and_share(ours, depth)
        print(f"{label}: relative L2 {rel_l2:.2e}, {share:.2%} of pixels within 1e-3")
        assert rel_l2 <= max(1e-3, 1.5 * spread) and share >= min(0.99, official_share - 0.05), (label, rel_l2, share)


FOUNTAIN = Path(__file__).resolve().parents[2] / "shared" / "data" / "fountain-P11"


@pytest.mark.skipif(not (FOUNTAIN / "pair.txt").is_file(), reason=f"the fountain-P11 scene is not at {FOUNTAIN}")
def test_a_real_scene_folder_of_jpegs_through_infer_and_fuse(tmp_path):
    """fountain-P11 (real JPEG photographs, ground-truth cameras) shrunk to 250x167 (sides not multiples
    of 8), 10 views a sample, through the commands with the shipped weights: a fused cloud."""
    out = tmp_path / "fountain"
    cli = [sys.executable, "-m", "costformer"]
    r = subprocess.run(cli + ["infer", str(FOUNTAIN), "--checkpoint", str(SHIPPED / "patchmatchnet.pt"), "--convention",
                              "mvsnet", "--out", str(out), "--max-size", "250", "--num-views", "10", "--no-png"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    from costformer.data.pfm import read_pfm

    depth = read_pfm(out / "depth" / "00000005.pfm")
    assert depth.shape == (167, 250) and (depth > 0).mean() > 0.99
    r = subprocess.run(cli + ["fuse", str(FOUNTAIN), "--depth-dir", str(out / "depth"), "--out", str(out / "fused.ply")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    kept = float(r.stdout.split("% of pixels kept")[0].rsplit("(", 1)[1])
    assert kept > 25, r.stdout  # 44.9 % at 1536x1024
