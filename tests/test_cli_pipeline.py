"""render → infer → fuse → evaluate through the CLI on a tiny scene; checkpoints; --help coverage."""
import json
import os

import numpy as np
import pytest
import torch

from costformer import cli
from costformer.checkpoint import CheckpointError, load_checkpoint, load_model, save_checkpoint
from costformer.data import MVSSceneDataset, read_pfm
from costformer.eval.infer import infer_scene
from costformer.eval.ply import read_ply

MY_COMMANDS = ("render", "infer", "fuse", "evaluate")


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


@pytest.fixture(scope="module")
def tiny(render_scene):
    return render_scene("cli", views=4, width=96, height=64, seed=2, gt_density=0.3)


def test_every_flag_has_help():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name in MY_COMMANDS:
        p = sub.choices[name]
        for action in p._actions:
            if action.dest != "help":
                assert action.help, f"{name}: {action.dest} lacks help"
        assert p.format_help()


def test_gt_pipeline_through_cli(tiny, tmp_path, capsys):
    out_ply = tmp_path / "gt.ply"
    assert cli.main(["fuse", str(tiny), "--depth-dir", str(tiny / "depths"), "--out", str(out_ply), "--min-views", "2"]) == 0
    assert len(read_ply(out_ply)["x"]) > 1000
    js = tmp_path / "r.json"
    assert cli.main(["evaluate", "--scene", str(tiny), "--depth-dir", str(tiny / "depths"), "--ply", str(out_ply),
                     "--gt-min-views", "3", "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert res["depth"]["abs_error"] == 0 and res["depth"]["epe"] == 0 and res["depth"]["within_1_%"] == 100
    from costformer.data import read_cam

    interval = read_cam(tiny / "cams/00000000_cam.txt", convention="mvsnet").depth_interval
    assert res["points"]["accuracy"] < interval and res["points"]["completeness"] < 3 * interval
    assert "accuracy" in capsys.readouterr().out


def test_model_pipeline_through_cli(tiny, tmp_path):
    """A randomly initialised PatchmatchNet, saved as a checkpoint, runs end to end."""
    import costformer

    model = costformer.build_model("patchmatchnet")
    ckpt = tmp_path / "pm.pt"
    save_checkpoint(ckpt, model, "patchmatchnet", {}, epoch=3)
    out = tmp_path / "out"
    assert cli.main(["infer", str(tiny), "--checkpoint", str(ckpt), "--convention", "mvsnet", "--num-views", "3",
                     "--out", str(out), "--device", "cpu"]) == 0
    for v in range(4):
        d = read_pfm(out / "depth" / f"{v:08d}.pfm")
        c = read_pfm(out / "confidence" / f"{v:08d}.pfm")
        assert d.shape == c.shape == (64, 96) and np.isfinite(d).all() and (c >= 0).all() and (c <= 1 + 1e-5).all()
        assert os.path.isfile(out / "depth_png" / f"{v:08d}.png")
    assert cli.main(["fuse", str(tiny), "--depth-dir", str(out / "depth"), "--conf-threshold", "0", "--min-views", "1",
                     "--out", str(tmp_path / "m.ply")]) == 0
    js = tmp_path / "m.json"
    assert cli.main(["evaluate", "--scene", str(tiny), "--depth-dir", str(out / "depth"), "--ply", str(tmp_path / "m.ply"),
                     "--protocol", "fscore", "--tau", "1", "10", "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert res["depth"]["pixels"] > 0 and res["depth"]["abs_error"] > 0  # an untrained net is not exact
    assert [r["tau"] for r in res["points"]] == [1.0, 10.0]
    assert cli.main(["infer", str(tiny), "--model", "patchmatchnet", "--convention", "mvsnet", "--num-views", "2",
                     "--out", str(tmp_path / "out2"), "--no-png"]) == 0
    assert not os.path.exists(tmp_path / "out2" / "depth_png")


class StandIn(torch.nn.Module):
    """Same forward signature as the models; predicts the mid-range plane at half resolution."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(()))

    def forward(self, images, intrinsics, extrinsics, depth_min, depth_max):
        b, n, _, h, w = images.shape
        assert intrinsics.shape == (b, n, 3, 3) and extrinsics.shape == (b, n, 4, 4) and depth_min.shape == (b,)
        depth = ((depth_min + depth_max) / 2).view(b, 1, 1, 1).expand(b, 1, h // 2, w // 2) * self.w
        return {"depth": depth, "confidence": torch.full((b, 1, h // 4, w // 4), 0.5)}


def test_infer_with_stand_in_model_pads_and_crops(tiny, tmp_path):
    ds = MVSSceneDataset(tiny, convention="mvsnet", num_views=2, multiple=16, fit="pad", load_depth=False)
    assert ds[0]["images"].shape[-2:] == (64, 96)
    ds = MVSSceneDataset(tiny, convention="mvsnet", num_views=2, multiple=40, fit="pad", load_depth=False)
    assert ds[0]["images"].shape[-2:] == (80, 120)
    views = infer_scene(StandIn(), ds, tmp_path)
    assert views == [0, 1, 2, 3]
    d = read_pfm(tmp_path / "depth/00000000.pfm")
    assert d.shape == (32, 48)  # half of the 64x96 content: the padding is cropped away
    s = ds[0]
    assert np.allclose(d, (s["depth_min"] + s["depth_max"]).item() / 2)
    assert read_pfm(tmp_path / "confidence/00000000.pfm").shape == (32, 48)


def test_checkpoint_round_trip_and_rejection(tmp_path):
    m = StandIn()
    with torch.no_grad():
        m.w.fill_(2.5)
    save_checkpoint(tmp_path / "a.pt", m.state_dict(), "standin", {"x": 1}, epoch=7, metrics={"epe": 1.5})
    ck = load_checkpoint(tmp_path / "a.pt")
    assert ck["format"] == "costformer-checkpoint" and ck["version"] == 1 and ck["model_name"] == "standin"
    assert ck["config"] == {"x": 1} and ck["epoch"] == 7 and ck["model"]["w"].item() == 2.5
    assert [f for f in os.listdir(tmp_path) if f != "a.pt"] == []  # no temporary file left
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a checkpoint costformer reads"):
        load_checkpoint(tmp_path / "other.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="reserved"):
        save_checkpoint(tmp_path / "b.pt", m.state_dict(), "standin", format="mine")


def test_load_model_builds_and_loads():
    import costformer

    m = costformer.build_model("patchmatchnet")
    for p in m.parameters():
        torch.nn.init.normal_(p)
    path = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"cf_ckpt_{os.getpid()}.pt")
    try:
        save_checkpoint(path, m, "patchmatchnet", {})
        back = load_model(path)
        assert not back.training
        for (k, a), (_, b) in zip(m.state_dict().items(), back.state_dict().items()):
            assert torch.equal(a, b), k
    finally:
        os.remove(path)
