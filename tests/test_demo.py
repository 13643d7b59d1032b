"""`costformer demo` end to end, the shipped weights, and --help for every command."""
import glob
import json
import os

import pytest
import torch

from costformer import build_model, cli
from costformer.checkpoint import load_checkpoint, save_checkpoint
from costformer.demo import WEIGHTS_DIR


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


def test_every_command_documents_every_flag():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) == set(cli.COMMANDS)
    for name, p in sub.choices.items():
        for action in p._actions:
            if action.dest != "help":
                assert action.help, f"costformer {name}: {action.dest} has no help"


def test_demo_pipeline_with_a_given_checkpoint(tmp_path):
    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, build_model("patchmatchnet"), "patchmatchnet", {}, train_config={"width": 96, "height": 64})
    out = tmp_path / "demo"
    assert cli.main(["demo", "--out", str(out), "--checkpoint", str(ckpt), "--views", "4", "--num-views", "3"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["scene"]["width"] == 96 and res["scene"]["height"] == 64  # the checkpoint's training size
    assert res["depth"]["views"] == 4 and res["depth"]["abs_error"] > 0
    for v in range(4):
        for sub in ("depth", "confidence"):
            assert (out / "scene" / sub / f"{v:08d}.pfm").is_file()
        assert (out / "scene" / "depth_png" / f"{v:08d}.png").is_file()
    assert (out / "fused.ply").is_file()


def test_demo_without_weights_or_with_a_bad_device_says_what_to_do(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--out", str(out), "--model", "no-such-model"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("costformer demo: error: no shipped weights for 'no-such-model'") and "--checkpoint" in err
    for device, needle in (("gpu", "'gpu' is not a device"), ("mps", "not mps")):
        assert cli.main(["demo", "--out", str(out), "--device", device]) == 2
        assert needle in capsys.readouterr().err
    assert not out.exists()  # refused before rendering anything


def test_a_second_demo_replaces_the_first_and_a_foreign_folder_is_refused(tmp_path, capsys):
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, build_model("patchmatchnet"), "patchmatchnet", {}, train_config={"width": 64, "height": 48})
    out = tmp_path / "demo"
    run = ["demo", "--out", str(out), "--checkpoint", str(ckpt), "--num-views", "3"]
    assert cli.main([*run, "--views", "5"]) == 0
    (out / "notes.txt").write_text("mine")
    assert cli.main([*run, "--views", "3"]) == 0
    assert "deleted the previous demo's scene, fused.ply, results.json" in capsys.readouterr().out
    res = json.loads((out / "results.json").read_text())
    assert res["depth"]["views"] == 3 and res["scene"]["num_views"] == 3  # not the first demo's 5 depth maps
    assert sorted(os.listdir(out / "scene" / "depth")) == [f"{v:08d}.pfm" for v in range(3)]
    assert (out / "notes.txt").read_text() == "mine"  # only the demo's own outputs go
    foreign = tmp_path / "project"
    (foreign / "scene").mkdir(parents=True)
    (foreign / "scene" / "pair.txt").write_text("mine")
    assert cli.main(["demo", "--out", str(foreign), "--checkpoint", str(ckpt), "--views", "3"]) == 2
    assert "holds scene but no .costformer-demo file" in capsys.readouterr().err
    assert (foreign / "scene" / "pair.txt").read_text() == "mine"
    # weights that do not fit their recipe fail before the previous demo is deleted
    blob = load_checkpoint(ckpt)
    blob["model_name"] = "casmvsnet"
    torch.save(blob, tmp_path / "misfit.pt")
    before = sorted(os.listdir(out / "scene" / "depth"))
    assert cli.main(["demo", "--out", str(out), "--checkpoint", str(tmp_path / "misfit.pt")]) == 2
    assert "do not fit" in capsys.readouterr().err
    assert sorted(os.listdir(out / "scene" / "depth")) == before and (out / "fused.ply").is_file()


def test_demo_reads_model_names_as_build_model_does():
    from costformer.demo import shipped_weights

    assert SHIPPED, "the shipped weights are part of the package"
    assert shipped_weights(" " + SHIPPED[0].upper()) == os.path.join(WEIGHTS_DIR, f"{SHIPPED[0]}.pt")


SHIPPED = [m for m in ("patchmatchnet", "costformer-patchmatchnet") if os.path.isfile(os.path.join(WEIGHTS_DIR, f"{m}.pt"))]


def test_both_models_ship_weights():
    assert SHIPPED == ["patchmatchnet", "costformer-patchmatchnet"], f"shipped: {SHIPPED}"


@pytest.mark.parametrize("model", SHIPPED)
def test_shipped_weights_reconstruct_an_unseen_scene_without_stripes(model, tmp_path):
    """The shipped weights (the official DTU ones; CostFormer fine-tuned from them) on an
    unseen synthetic scene: several times more pixels within 2 mm than an untrained net (1.4 %), a fused cloud.
    Their confidence maps follow the scene: the mean confidence of one stage-1 row (2 image rows)
    and the next differ by 0.02 on average (the weights shipped before, trained on the CPU, put
    every other stage-1 row's probability at the edge of its hypotheses: 0.21, full-width stripes)."""
    from costformer.data.pfm import read_pfm

    out = tmp_path / model
    assert cli.main(["demo", "--out", str(out), "--model", model, "--width", "320", "--height", "256"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["depth"]["within_2_%"] > 5.0 and res["fusion"]["points"] > 1000, res["depth"]
    for v in range(8):
        conf = read_pfm(out / "scene" / "confidence" / f"{v:08d}.pfm")
        stage1_rows = conf.mean(1).reshape(-1, 2).mean(1)
        assert abs(stage1_rows[1:] - stage1_rows[:-1]).mean() < 0.05, v


def test_demo_real_shows_the_motorcycle_pair(tmp_path, capsys):
    pytest.importorskip("skimage")
    out = tmp_path / "real"
    assert cli.main(["demo", "--real", "--out", str(out), "--model", "patchmatchnet"]) == 0
    printed = capsys.readouterr().out
    assert "official PatchmatchNet" in printed and "motorcycle.png" in printed
    res = json.loads((out / "results.json").read_text())
    assert abs(res["depth"]["within_1%_rel_%"] - 67.1) < 0.5 and res["official_patchmatchnet"]["within_1%_rel_%"] == 67.1
    import cv2

    panel = cv2.imread(str(out / "motorcycle.png"))
    assert panel.shape[1] == 4 * 741 and panel.shape[0] > 500


def test_the_shipped_costformer_weights_beat_the_official_patchmatchnet_on_the_motorcycle_pair(tmp_path, capsys):
    """The demo says how the shipped CostFormer weights were made and gives, on the real pair, the figure
    they were chosen by (benchmarks/compare_models.py --export): ahead of the official PatchmatchNet's 67.1 %."""
    pytest.importorskip("skimage")
    if "costformer-patchmatchnet" not in SHIPPED:
        pytest.skip("no shipped CostFormer weights")
    info = load_checkpoint(os.path.join(WEIGHTS_DIR, "costformer-patchmatchnet.pt"))["trained"]
    chosen = info["heldout_metrics"]["motorcycle"]["within_1%_rel_%"]
    out = tmp_path / "real"
    assert cli.main(["demo", "--real", "--out", str(out), "--model", "costformer-patchmatchnet"]) == 0
    printed = capsys.readouterr().out
    assert f"{info['steps']} steps of synthetic scenes" in printed and f"within 1 %: {chosen:.1f} %" in printed, printed
    got = json.loads((out / "results.json").read_text())["depth"]["within_1%_rel_%"]
    assert abs(got - chosen) < 0.5 and got > 67.1 + 1.0, (got, chosen)


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(WEIGHTS_DIR, "*.pt"))))
def test_every_shipped_checkpoint_loads_and_says_how_it_was_made(path):
    """Trained here (the command and steps) or converted from published weights (layout, checksum, licence)."""
    from costformer.checkpoint import load_model

    blob = load_checkpoint(path)
    assert os.path.basename(path) == f"{blob['model_name']}.pt"
    if "source" in blob:
        src = blob["source"]
        assert src["layout"].startswith("patchmatchnet-") and len(src["sha256"]) == 64 and "MIT" in src["licence"]
        assert os.path.isfile(os.path.join(WEIGHTS_DIR, "LICENSE-PatchmatchNet"))
    else:
        info = blob["trained"]
        assert info["command"].startswith("benchmarks/compare_models.py") and info["steps"] > 0
    model = load_model(path)
    assert sum(p.numel() for p in model.parameters()) > 0
