"""costformer.models.window_report: the windows CostFormer's plug-ins use, and the too-small-grid warning."""
import pytest
import torch

from costformer.models import build_model
from costformer.models.window_report import record_windows, unshifted_axes, unshifted_warning


def _forward_rows(model, height, width, seed=0):
    g = torch.Generator().manual_seed(seed)
    k = torch.tensor([[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1]]).repeat(1, 3, 1, 1)
    e = torch.eye(4).repeat(1, 3, 1, 1)
    e[0, 1, 0, 3], e[0, 2, 0, 3] = 0.1, -0.1
    with record_windows(model) as rows, torch.no_grad():
        model(torch.rand(1, 3, 3, height, width, generator=g), k, e, torch.tensor([1.0]), torch.tensor([3.0]))
    return rows


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model("costformer-patchmatchnet").eval()


def test_records_every_plugin_call_with_the_windows_it_uses(model):
    rows = _forward_rows(model, 128, 160)
    names = [r["plugin"] for r in rows]
    # PatchmatchNet: RDACT per stage and iteration (2, 2, 1), an RRT before each regression
    assert names == ["stage3", "stage3_iter1", "stage3", "stage3_iter2", "stage2", "stage2_iter1", "stage2",
                     "stage2_iter2", "stage1", "stage1_iter1"]
    stage3 = rows[0]
    assert stage3["kind"] == "RDACT" and stage3["tokens"] == [64, 4, 5] and stage3["pixels"] == [128, 160]
    assert [la["window"] for la in stage3["layers"]] == [[2, 4, 5]] * 4  # 7x7 shrunk to the 4x5 grid
    assert [la["shift"] for la in stage3["layers"]] == [[0, 0, 0], [1, 0, 0]] * 2  # shifted in D only
    assert [la["depth_window"] for la in stage3["layers"]] == [2] * 4
    rrt = rows[1]
    assert rrt["kind"] == "RRT" and rrt["tokens"] == [1, 16, 20] and rrt["layers"][1]["shift"] == [0, 4, 4]
    assert not model.backbone.cost_transformers["stage3"]._forward_pre_hooks and not model._forward_pre_hooks  # removed


def test_unshifted_axes_and_the_size_that_cures_them(model):
    found = unshifted_axes(_forward_rows(model, 128, 160))
    assert [(f["plugin"], f["axes"], f["min_pixels"]) for f in found] == [("stage3", ["H", "W"], [256, 256])]
    message = unshifted_warning(_forward_rows(model, 128, 160))
    assert "RDACT stage3 sees a 64x4x5 token grid against its 2x7x7 window (never shifted in H, W)" in message
    assert "at 256x256 (width x height) or larger every plug-in shifts in H and W" in message
    assert "depth axis" not in message
    # at the size it names, nothing is left to warn about; one token less on H and stage 3 is back
    assert unshifted_axes(_forward_rows(model, 256, 256)) == [] and unshifted_warning(_forward_rows(model, 256, 256)) is None
    again = unshifted_axes(_forward_rows(model, 224, 256))
    assert [(f["plugin"], f["axes"]) for f in again] == [("stage3", ["H"])]


def test_a_backbone_alone_records_nothing():
    torch.manual_seed(0)
    rows = _forward_rows(build_model("patchmatchnet").eval(), 64, 64)
    assert rows == [] and unshifted_warning(rows) is None


def test_a_depth_axis_within_its_window_is_named_without_an_image_size():
    rows = [{"plugin": "stage3", "kind": "RDACT", "tokens": [2, 10, 10], "pixels": [320, 320], "layers": [
        {"window": [2, 7, 7], "shift": [0, 3, 3], "configured_window": [2, 7, 7], "configured_shift": [1, 3, 3]}]}]
    (found,) = unshifted_axes(rows)
    assert found["axes"] == ["D"] and found["min_pixels"] == [320, 320]
    message = unshifted_warning(rows)
    assert "never shifted in D" in message and "more hypotheses than the depth window" in message
    assert "width x height" not in message
