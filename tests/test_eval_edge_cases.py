"""fuse / evaluate on imperfect input: missing depth maps and invalid (NaN, inf, negative) pixels are
warned about, not silently skipped or refused; empty or far-off clouds give a warning and JSON null."""
import json
import shutil

import numpy as np
import pytest

from costformer import cli
from costformer.data.pfm import read_pfm, write_pfm
from costformer.eval.ply import write_ply


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


@pytest.fixture(scope="module")
def scene(render_scene):
    return render_scene("edge", views=4, width=64, height=48, seed=3, gt_density=0.2)


def _strict_json(path):
    def refuse(name):
        raise AssertionError(f"{path} holds {name}: not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_missing_maps_and_invalid_pixels_are_warned_about(scene, tmp_path, capsys):
    est = tmp_path / "est"
    shutil.copytree(scene / "depths", est)
    (est / "00000002.pfm").unlink()
    d = read_pfm(est / "00000001.pfm").copy()
    d[0, :3] = [np.nan, np.inf, -np.inf]
    d[1, 0] = -1.0
    write_pfm(est / "00000001.pfm", d)
    capsys.readouterr()
    assert cli.main(["fuse", str(scene), "--depth-dir", str(est), "--min-views", "1", "--out", str(tmp_path / "f.ply")]) == 0
    err = capsys.readouterr().err
    assert "costformer fuse: warning:" in err and "no depth map for 1 of the 4 views of pair.txt (views 2)" in err
    assert "4 depth pixels were NaN, inf or negative; they count as no depth" in err
    js = tmp_path / "r.json"
    assert cli.main(["evaluate", "--scene", str(scene), "--depth-dir", str(est), "--json", str(js)]) == 0
    err = capsys.readouterr().err
    assert "costformer evaluate: warning:" in err and "no depth map for 1 of the views: 00000002.pfm" in err
    assert "4 estimated depth pixels were NaN, inf or negative" in err
    res = _strict_json(js)["depth"]
    assert res["views"] == 3 and res["invalid_estimate_pixels"] == 4


@pytest.mark.parametrize("cloud", ["empty", "far"])
def test_empty_or_far_off_clouds_warn_and_write_null(scene, tmp_path, capsys, cloud):
    ply = tmp_path / f"{cloud}.ply"
    write_ply(ply, np.zeros((0, 3)) if cloud == "empty" else np.full((5, 3), 1e6))
    js = tmp_path / "r.json"
    capsys.readouterr()
    assert cli.main(["evaluate", "--scene", str(scene), "--ply", str(ply), "--json", str(js)]) == 0
    err = capsys.readouterr().err
    assert "accuracy, completeness, overall undefined" in err and "points_evaluated 0" in err
    if cloud == "empty":
        assert "holds no point" in err
    res = _strict_json(js)["points"]
    assert res["accuracy"] is None and res["overall"] is None and res["points_evaluated"] == 0


def test_convention_flags_list_their_choices():
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    for name in ("infer", "fuse", "evaluate", "train"):
        action = next(a for a in sub.choices[name]._actions if a.dest == "convention")
        assert list(action.choices) == ["mvsnet", "min_max"], name
        assert "mvsnet" in action.help and "min_max" in action.help, name
