"""``costformer colmap2mvs``: a small hand-written COLMAP text model + images → the evaluation layout."""
import os

import numpy as np
import pytest

from costformer import cli
from costformer.data import Camera, MVSSceneDataset, read_cam, read_pair, write_colmap
from costformer.data.io import write_image

W, H = 64, 48


def _model(tmp_path):
    """Four cameras on a line looking down +z at points near z = 5; the image ids are not in name
    order, and the last view (named zz) looks away and sees no point."""
    k = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    names = ["img_b.png", "img_a.png", "img_c.png", "zz.png"]
    cams = []
    for x in (0.2, 0.0, 0.4, 0.0):
        e = np.eye(4)
        e[0, 3] = -x
        cams.append(Camera(k, e))
    away = np.eye(4)
    away[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # turned around: +z points behind
    cams[3] = Camera(k, away)
    g = np.random.default_rng(0)
    points = np.stack([g.uniform(-1, 1, 200), g.uniform(-0.7, 0.7, 200), g.uniform(4.5, 5.5, 200)], 1)
    vis = np.zeros((4, len(points)), bool)
    for v, cam in enumerate(cams):
        uv, z = cam.project(points)
        vis[v] = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    assert vis[:3].sum(1).min() > 50 and not vis[3].any()
    sparse, images = tmp_path / "sparse", tmp_path / "images"
    write_colmap(sparse, names, cams, [(W, H)] * 4, points, visibility=vis)
    for name in names:
        write_image(images / name, g.integers(0, 256, (H, W, 3), dtype=np.uint8))
    return sparse, images, dict(zip(names, cams)), points


def test_colmap2mvs_writes_a_scene_that_infers(tmp_path, capsys):
    sparse, images, cams, points = _model(tmp_path)
    out = tmp_path / "scene"
    assert cli.main(["colmap2mvs", str(sparse), str(images), str(out), "--num-src", "2"]) == 0
    captured = capsys.readouterr()
    assert "wrote 4 views (200 sparse points)" in captured.out
    assert "1 views see no sparse point" in captured.err and "zz.png" in captured.err
    order = sorted(cams)  # views by image name
    assert (out / "view_names.txt").read_text().split("\n")[:4] == [f"{v:08d} {n}" for v, n in enumerate(order)]
    for v, name in enumerate(order):
        assert (out / "images" / f"{v:08d}.png").read_bytes() == (images / name).read_bytes()
        cam = read_cam(out / "cams" / f"{v:08d}_cam.txt", "mvsnet", require_depth=False)
        assert np.allclose(cam.intrinsics, cams[name].intrinsics) and np.allclose(cam.extrinsics, cams[name].extrinsics)
        if name != "zz.png":  # depth range: the sparse depths (4.5-5.5) with MVSNet's margins
            assert 4.5 * 0.75 - 0.05 < cam.depth_min < 4.5 * 0.75 + 0.1 and 5.5 * 1.25 - 0.1 < cam.depth_max < 5.5 * 1.25 + 0.05
            assert cam.depth_num == 192
        else:
            assert cam.depth_min is None
    pairs = dict(read_pair(out / "pair.txt"))
    assert sorted(pairs) == [0, 1, 2] and all(len(s) == 2 and 3 not in s for s in pairs.values())
    assert pairs[1][0] in (0, 2)  # img_b's best partners: its neighbours on the line
    sample = MVSSceneDataset(out, "mvsnet", num_views=3, load_depth=False)[0]
    assert sample["images"].shape == (3, 3, H, W)


def test_colmap2mvs_refuses_missing_or_resized_images(tmp_path, capsys):
    sparse, images, _, _ = _model(tmp_path)
    os.remove(images / "img_c.png")
    assert cli.main(["colmap2mvs", str(sparse), str(images), str(tmp_path / "a")]) == 2
    assert "img_c.png" in capsys.readouterr().err and not (tmp_path / "a").exists()
    write_image(images / "img_c.png", np.zeros((H, W + 8, 3), np.uint8))
    assert cli.main(["colmap2mvs", str(sparse), str(images), str(tmp_path / "b")]) == 2
    assert "image is 72x48, its COLMAP camera 64x48" in capsys.readouterr().err
