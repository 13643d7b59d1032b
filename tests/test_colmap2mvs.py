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


def _tree(root):
    return {os.path.relpath(os.path.join(d, f), root): open(os.path.join(d, f), "rb").read()
            for d, _, files in os.walk(root) for f in files}


def test_colmap2mvs_reads_a_binary_model_as_its_text_model(tmp_path, capsys):
    from test_formats import colmap_text_to_binary

    sparse, images, _, _ = _model(tmp_path)
    colmap_text_to_binary(sparse, tmp_path / "sparse_bin")
    assert sorted(os.listdir(tmp_path / "sparse_bin")) == ["cameras.bin", "images.bin", "points3D.bin"]
    assert cli.main(["colmap2mvs", str(sparse), str(images), str(tmp_path / "from_txt"), "--num-src", "2"]) == 0
    assert "from the text model" in capsys.readouterr().out
    assert cli.main(["colmap2mvs", str(tmp_path / "sparse_bin"), str(images), str(tmp_path / "from_bin"),
                     "--num-src", "2"]) == 0
    assert "wrote 4 views (200 sparse points)" in capsys.readouterr().out
    txt, binary = _tree(tmp_path / "from_txt"), _tree(tmp_path / "from_bin")
    assert len(txt) == 4 + 4 + 2 and txt == binary
    os.remove(images / "img_a.png")  # the errors name the binary images file
    assert cli.main(["colmap2mvs", str(tmp_path / "sparse_bin"), str(images), str(tmp_path / "c")]) == 2
    assert "image 'img_a.png' of " + str(tmp_path / "sparse_bin" / "images.bin") + " not found" in capsys.readouterr().err


@pytest.mark.parametrize("case, what", [
    ("no points", "no 3D points"),
    ("one image per track", "no two of its 4 images observe a common 3D point"),
    ("one image", "the model has a single image"),
])
def test_colmap2mvs_refuses_a_model_without_view_pairs(tmp_path, capsys, case, what):
    """pair.txt needs a reference with a source: refused before anything is written, not a pair.txt
    that no reader takes."""
    sparse, images, cams, points = _model(tmp_path)
    names = list(cams)
    vis = np.zeros((4, len(points)), bool)
    if case == "one image per track":
        vis[np.arange(len(points)) % 3, np.arange(len(points))] = True
    if case == "one image":
        write_colmap(sparse, names[:1], [cams[names[0]]], [(W, H)], points, visibility=vis[:1] | True)
    else:
        write_colmap(sparse, names, list(cams.values()), [(W, H)] * 4, None if case == "no points" else points,
                     visibility=None if case == "no points" else vis)
    assert cli.main(["colmap2mvs", str(sparse), str(images), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert str(sparse / "points3D.txt") + ": no view would get a source view in pair.txt" in err and what in err
    assert not (tmp_path / "out").exists()
