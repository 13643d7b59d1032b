"""Model inputs are checked on the host before a model runs: a NaN pixel or camera entry, or
0-255 images, raise a clear ValueError instead of a silently all-NaN (then all-zero) depth map."""
import os

import cv2
import numpy as np
import pytest

import costformer
from costformer import cli
from costformer.data import MVSSceneDataset, build_sample, read_cam
from costformer.eval.infer import infer_scene
from costformer.testing import toy_batch


@pytest.fixture(scope="module")
def scene(render_scene):
    return render_scene("inputs", views=3, width=64, height=48, gt_density=0.1)


def _views(scene):
    paths = [str(scene / "images" / f"{v:08d}.png") for v in range(3)]
    cams = [read_cam(scene / "cams" / f"{v:08d}_cam.txt", "mvsnet") for v in range(3)]
    images = [cv2.cvtColor(cv2.imread(p), cv2.COLOR_BGR2RGB).astype(np.float32) / 255 for p in paths]
    return paths, cams, images


def test_check_inputs_accepts_good_and_refuses_bad_inputs():
    images, k, e, dmin, dmax = toy_batch(1, 3, 32, 32)
    costformer.check_inputs(images, k, e, dmin, dmax)
    bad = images.clone()
    bad[0, 1, 2, 3, 4] = float("nan")
    with pytest.raises(ValueError, match="1 non-finite values"):
        costformer.check_inputs(bad, k, e, dmin, dmax)
    with pytest.raises(ValueError, match=r"\[0, 1\].*divide by 255"):
        costformer.check_inputs(images * 255, k, e, dmin, dmax)
    costformer.check_inputs(images.clamp(0, 1) + 5e-4, k, e, dmin, dmax)  # within the tolerance
    bad_k = k.clone()
    bad_k[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="intrinsics hold non-finite"):
        costformer.check_inputs(images, bad_k, e, dmin, dmax)
    bad_e = e.clone()
    bad_e[0, 2, 0, 3] = float("inf")
    with pytest.raises(ValueError, match="extrinsics hold non-finite"):
        costformer.check_inputs(images, k, bad_e, dmin, dmax)
    with pytest.raises(ValueError, match="depth range"):
        costformer.check_inputs(images, k, e, dmax, dmin)


def test_build_sample_refuses_nan_pixels_cameras_and_8bit_values(scene):
    paths, cams, images = _views(scene)
    assert build_sample(paths, cams, images=images)["images"].shape == (3, 3, 48, 64)
    nan = [img.copy() for img in images]
    nan[2][5, 7, 1] = np.nan
    with pytest.raises(ValueError, match="00000002.png.*non-finite"):
        build_sample(paths, cams, images=nan)
    with pytest.raises(ValueError, match="divide by 255"):
        build_sample(paths, cams, images=[img * 255 for img in images])
    cams[1].intrinsics[0, 2] = np.nan
    with pytest.raises(ValueError, match="intrinsics hold non-finite"):
        build_sample(paths, cams, images=images)


def test_infer_refuses_bad_samples_before_running_the_model(scene, tmp_path, capsys):
    good = MVSSceneDataset(scene, "mvsnet", num_views=2, load_depth=False)[0]
    bad = {**good, "images": good["images"].clone()}
    bad["images"][0, 0, 0, 0] = float("nan")
    calls = []

    def model(*args):
        calls.append(1)
        raise AssertionError("the model must not run on bad inputs")

    model.to = lambda device: model
    model.eval = lambda: model
    with pytest.raises(ValueError, match="sample 0 .*view 0.*non-finite"):
        infer_scene(model, [bad], tmp_path, fold_bn=False)
    assert not calls and not os.listdir(tmp_path)

    # through the CLI: a float TIFF in 0-255 (read as stored) is refused with a one-line error
    tiff = tmp_path / "scene"
    import shutil

    shutil.copytree(scene, tiff)
    img = cv2.imread(str(tiff / "images" / "00000001.png")).astype(np.float32)
    os.remove(tiff / "images" / "00000001.png")
    assert cv2.imwrite(str(tiff / "images" / "00000001.tiff"), img)
    capsys.readouterr()
    assert cli.main(["infer", str(tiff), "--model", "patchmatchnet", "--convention", "mvsnet", "--num-views", "2",
                     "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "costformer infer: error:" in err and "00000001.tiff" in err and "divide by 255" in err
