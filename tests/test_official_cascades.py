"""CasMVSNet and UniMVSNet against their public code: a training checkpoint of theirs (a dict whose
"model" is their network's state dict) loads as it is, and gives the output their code gave.

The fixture ``fixtures/cascade_official.pt`` holds what ``fixtures/make_cascade_fixtures.py`` recorded
by running alibaba/cascade-stereo's ``CascadeMVSNet`` and prstrive/UniMVSNet's ``MVSNet`` (their DTU
settings; UniMVSNet's adaptive aggregation and unification) on a small rendered scene (3 views,
96x64) with seeded random weights (:func:`costformer.testing.random_state`, whose recipe it keeps):
their depth, confidence and every stage's depth, fp32, CPU.
"""
from pathlib import Path

import pytest
import torch

from costformer.checkpoint import load_checkpoint, load_model
from costformer.testing import random_state

FIXTURE = torch.load(Path(__file__).parent / "fixtures" / "cascade_official.pt", weights_only=True)


def _inputs():
    x = FIXTURE["inputs"]
    images = (x["images_uint8"].float() / 255.0)[None]
    return images, x["intrinsics"][None], x["extrinsics"][None], torch.tensor([x["depth_min"]]), torch.tensor([x["depth_max"]])


def _their_checkpoint(kind, path):
    rec = FIXTURE[kind]
    blob = {"epoch": 5, "model": random_state(rec["shapes"], rec["seed"], rec["gains"]), "optimizer": {"state": {}}}
    if kind == "unimvsnet":
        blob["lr_scheduler"] = {"last_epoch": 5}  # its trainer's checkpoint holds one
    torch.save(blob, path)
    return rec


def _rel(a, b):
    return float((a.double() - b.double()).norm() / b.double().norm())


@pytest.mark.parametrize("kind", ["casmvsnet", "unimvsnet"])
def test_their_checkpoint_loads_and_gives_their_output(kind, tmp_path):
    rec = _their_checkpoint(kind, tmp_path / "model_000005.ckpt")
    ckpt = load_checkpoint(tmp_path / "model_000005.ckpt")
    assert ckpt["model_name"] == kind and ckpt["source"]["repository"] == rec["repository"]
    model = load_model(tmp_path / "model_000005.ckpt")
    with torch.no_grad():
        out = model(*_inputs())
    depth = out["depth"][:, 0]
    assert depth.shape == rec["depth"].shape
    assert _rel(depth, rec["depth"]) <= 1e-4
    assert float(((depth - rec["depth"]).abs() / rec["depth"] <= 1e-4).float().mean()) >= 0.999
    for s in (1, 2, 3):
        assert _rel(out["stage_depths"][s][0][:, 0], rec["stage_depths"][s]) <= 1e-4, s
    assert (out["confidence"][:, 0] - rec["confidence"]).abs().mean() <= 1e-4
    assert rec["depth"].std() > 10  # the random weights make a depth map, not the mean hypothesis


def test_a_unimvsnet_with_the_variance_cost_is_told_apart_by_its_trainer_or_by_name(tmp_path):
    """UniMVSNet with agg_mode="variance" has CasMVSNet's tensors: its trainer's lr_scheduler entry,
    or convert --model, says which it is."""
    from costformer.published import convert

    shapes = {k: v for k, v in FIXTURE["unimvsnet"]["shapes"].items() if not k.startswith("cost_aggregation.")}
    state = random_state(shapes, 3)
    torch.save({"epoch": 1, "model": state, "optimizer": {}, "lr_scheduler": {}}, tmp_path / "uni.ckpt")
    torch.save({"epoch": 1, "model": state, "optimizer": {}}, tmp_path / "cas.ckpt")
    uni, cas = load_checkpoint(tmp_path / "uni.ckpt"), load_checkpoint(tmp_path / "cas.ckpt")
    assert uni["model_name"] == "unimvsnet" and uni["config"] == {"aggregation": "variance"}
    assert cas["model_name"] == "casmvsnet"
    convert(tmp_path / "cas.ckpt", tmp_path / "as_uni.pt", "costformer-unimvsnet")
    again = load_checkpoint(tmp_path / "as_uni.pt")
    assert again["model_name"] == "costformer-unimvsnet" and again["config"] == {"aggregation": "variance"}


def test_a_checkpoint_of_the_earlier_cascade_is_refused(tmp_path):
    from costformer.checkpoint import CheckpointError

    torch.save({"format": "costformer-checkpoint", "version": 1, "model_name": "costformer-casmvsnet", "config": {},
                "model": {"backbone.feature.conv_full.0.conv.weight": torch.ones(1)}}, tmp_path / "old.pt")
    with pytest.raises(CheckpointError, match="casmvsnet was not the original network"):
        load_model(tmp_path / "old.pt")
