"""benchmarks/ablate_plugins.py: trained weights with a plug-in removed, at the training size and twice it."""
import json
import os
import subprocess
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

from ablate_plugins import TiledLayer, ablations, tiled_variants, window_use  # noqa: E402

from costformer.checkpoint import save_checkpoint  # noqa: E402
from costformer.models import build_model  # noqa: E402


def _costformer_with_live_plugins(seed=0):
    """CostFormer-PatchmatchNet whose REC / RER are non-zero, so each plug-in changes the output
    (a fresh one is the identity: decision 8 of costformer.models.costformer)."""
    torch.manual_seed(seed)
    model = build_model("costformer-patchmatchnet")
    for m in list(model.backbone.cost_transformers.values()) + list(model.backbone.regression_transformers.values()):
        head = m.rec if hasattr(m, "rec") else m.rer
        torch.nn.init.normal_(head.weight, std=0.05)
    return model.eval()


def _sample(size, seed=1):
    g = torch.Generator().manual_seed(seed)
    k = torch.tensor([[60.0 * size / 64, 0, size / 2], [0, 60 * size / 64, size / 2], [0, 0, 1]]).repeat(3, 1, 1)
    e = torch.eye(4).repeat(3, 1, 1)
    e[1, 0, 3], e[2, 0, 3] = 0.1, -0.1
    return {"images": torch.rand(3, 3, size, size, generator=g), "intrinsics": k, "extrinsics": e,
            "depth_min": torch.tensor(1.0), "depth_max": torch.tensor(3.0)}


def _depth(model, s):
    torch.manual_seed(0)  # the same random first hypotheses for every variant
    with torch.no_grad():
        return model(s["images"][None], s["intrinsics"][None], s["extrinsics"][None], s["depth_min"][None],
                     s["depth_max"][None])["depth"]


def test_ablations_remove_exactly_the_named_plugins():
    model = _costformer_with_live_plugins()
    variants = ablations(model)
    bb = model.backbone
    assert set(variants) == {"whole", "no RDACT", "no RDACT stage1", "no RDACT stage2", "no RDACT stage3", "no RRT",
                             "neither (backbone only)"}
    assert set(variants["no RDACT stage2"].backbone.cost_transformers) == {"stage1", "stage3"}
    assert len(variants["no RDACT"].backbone.cost_transformers) == 0
    assert len(variants["no RRT"].backbone.regression_transformers) == 0
    assert set(variants["no RRT"].backbone.cost_transformers) == set(bb.cost_transformers)
    assert len(bb.cost_transformers) == 3 and len(bb.regression_transformers) == 5  # the input is kept

    sample = _sample(64)
    depth = {n: _depth(m, sample) for n, m in variants.items()}
    for n in variants:
        assert torch.isfinite(depth[n]).all()
        if n != "whole":  # every removal changes the result: the plug-ins were live
            assert (depth[n] - depth["whole"]).abs().max() > 0, n

    rows = window_use(model, sample)
    names = [r["plugin"] for r in rows]
    assert names.count("stage3") == 2 and "stage1_iter1" in names  # stage 3 runs RDACT once per iteration
    stage3 = rows[names.index("stage3")]
    # 64x64 -> 8x8 features at stage 3 -> 2x2 tokens: the 7x7 window shrinks to the grid, never shifted in H, W
    assert stage3["tokens"][1:] == [2, 2]
    assert all(la["window"][1:] == [2, 2] and la["shift"][1:] == [0, 0] for la in stage3["layers"])


def test_training_tiles_are_the_whole_grid_at_the_training_size():
    """Tiled at the size the tiles come from, every variant is the model itself; at twice the size the
    attention stays inside each tile (a layer on a 2x2 grid of tiles = the layer on each tile)."""
    model = _costformer_with_live_plugins()
    small, large = _sample(64), _sample(128)
    variants = tiled_variants(model, window_use(model, small))
    assert set(variants) == {"RDACT stage3 in training tiles", "RDACT in training tiles", "all plug-ins in training tiles"}
    ref = _depth(model, small)
    for name, m in variants.items():
        torch.testing.assert_close(_depth(m, small), ref, rtol=1e-5, atol=1e-5, msg=name)
        out = _depth(m, large)
        assert torch.isfinite(out).all() and (out - _depth(model, large)).abs().max() > 0, name

    layer = model.backbone.cost_transformers["stage2"].layers[1]  # shifted
    x = torch.randn(2, 4, 6, 10, layer.norm1.normalized_shape[0])
    y = TiledLayer(layer, (3, 5))(x)
    with torch.no_grad():
        for i in range(2):
            for j in range(2):
                tile = x[:, :, 3 * i:3 * i + 3, 5 * j:5 * j + 5]
                torch.testing.assert_close(y[:, :, 3 * i:3 * i + 3, 5 * j:5 * j + 5], layer(tile))
    try:
        TiledLayer(layer, (4, 5))(x)
    except ValueError as err:
        assert "not a multiple of the tile" in str(err)
    else:
        raise AssertionError("a grid the tiles do not divide must be refused")


def test_ablate_plugins_end_to_end(tmp_path):
    ckpt = tmp_path / "cf.pt"
    save_checkpoint(ckpt, _costformer_with_live_plugins(), "costformer-patchmatchnet",
                    trained={"train_config": {"width": 32, "height": 32, "rig": "random"}})
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "ablate_plugins.py"), "--checkpoint", str(ckpt),
           "--out", str(tmp_path / "runs"), "--eval-scenes", "1", "--eval-views", "3", "--scene-views", "4",
           "--results", str(tmp_path / "results"), "--variants", "whole", "no RDACT",
           "all plug-ins in training tiles"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    (path,) = (tmp_path / "results").iterdir()
    record = json.loads(path.read_text())
    assert set(record["windows"]) == {"32x32", "64x64"}
    metrics = record["metrics"]
    assert set(metrics["whole"]) == {"32x32", "64x64"} and set(metrics) == {"whole", "no RDACT", "all plug-ins in training tiles"}
    for per_size in metrics.values():
        for m in per_size.values():
            assert m["pixels"] > 0 and 0 <= m["within_2_%"] <= 100
    assert metrics["no RDACT"]["64x64"] != metrics["whole"]["64x64"]
    tiles = metrics["all plug-ins in training tiles"]
    assert abs(tiles["32x32"]["abs_error"] - metrics["whole"]["32x32"]["abs_error"]) < 1e-4  # the tiles = the grid
    assert tiles["64x64"] != metrics["whole"]["64x64"]

    script = os.path.join(ROOT, "benchmarks", "ablate_plugins.py")
    bad = subprocess.run([sys.executable, script, "--checkpoint", str(tmp_path / "missing.pt")],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode == 2 and "no checkpoint" in bad.stderr
    bad = subprocess.run([sys.executable, script, "--checkpoint", str(ckpt), "--variants", "no RDACT stage9"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode == 2 and "unknown variants" in bad.stderr
