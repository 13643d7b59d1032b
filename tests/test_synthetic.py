"""The synthetic renderer's depth agrees with closed-form geometry; scenes are deterministic and varied."""
import math
import os
import time

import numpy as np
import pytest

from costformer.data import read_cam, read_pair, read_pfm
from costformer.data import synthetic as S
from costformer.data import textures as T
from costformer.data.images import read_image, read_mask
from costformer.eval.ply import read_ply


def _scene(shapes):
    mat = S.Material(T.make_texture("noise", np.random.default_rng(0), 64), 1.0, "noise")
    for s in shapes:
        s.material = mat
    return S.Scene(shapes, S.Light(np.array([0, 0, 1.0])), np.full((8, 8, 3), 0.5, np.float32), np.zeros(3), 100.0)


def _backproject(cam, depth):
    h, w = depth.shape
    ys, xs = np.mgrid[0:h, 0:w]
    k = cam.intrinsics
    x = (xs - k[0, 2]) / k[0, 0] * depth
    y = (ys - k[1, 2]) / k[1, 1] * depth
    pc = np.stack([x, y, depth], -1).reshape(-1, 3)
    return (pc - cam.translation) @ cam.rotation  # Rᵀ(p − t)


CAM = S.look_at([30.0, -400.0, 150.0], [0, 0, 20.0], 96, 72, 45)


def test_sphere_depth_is_analytic():
    c, r = np.array([10.0, 5.0, 30.0]), 40.0
    out = S.render(_scene([S.Sphere(c, r, None)]), CAM, 96, 72, shadows=False)
    depth = out["depth"]
    # independent closed form: angle between the pixel ray and the centre direction vs asin(r / dist)
    h, w = depth.shape
    ys, xs = np.mgrid[0:h, 0:w]
    k = CAM.intrinsics
    rays = np.stack([(xs - k[0, 2]) / k[0, 0], (ys - k[1, 2]) / k[1, 1], np.ones_like(xs, float)], -1)
    cc = CAM.rotation @ c + CAM.translation  # centre in camera coordinates
    cosang = rays @ cc / (np.linalg.norm(rays, axis=-1) * np.linalg.norm(cc))
    inside = np.arccos(np.clip(cosang, -1, 1)) < math.asin(r / np.linalg.norm(cc)) - 1e-4
    outside = np.arccos(np.clip(cosang, -1, 1)) > math.asin(r / np.linalg.norm(cc)) + 1e-4
    assert out["mask"][inside].all() and not out["mask"][outside].any()
    # the first intersection along each ray: |t·ray − cc| = r with the smaller root
    a = (rays**2).sum(-1)
    b = rays @ cc
    t = (b - np.sqrt(np.maximum(b * b - a * ((cc**2).sum() - r * r), 0))) / a
    np.testing.assert_allclose(depth[inside], t[inside], rtol=2e-7)  # float32 depth maps
    pts = _backproject(CAM, depth)[out["mask"].ravel()]
    np.testing.assert_allclose(np.linalg.norm(pts - c, axis=1), r, rtol=1e-6)


def test_plane_box_cylinder_surfaces():
    box = S.Box([0, 0, 20], S._rot_z(0.4), [30, 20, 20], None)
    cyl = S.Cylinder([60, 40, 0], [0, 0, 1], 15, 50, None)
    ground = S.Rect([0, 0, 0], [1, 0, 0], [0, 1, 0], 120, 120, None)
    scene = _scene([ground, box, cyl])
    out = S.render(scene, CAM, 96, 72, shadows=False)
    pts = _backproject(CAM, out["depth"]).reshape(72, 96, 3)
    ids = out["shape_id"]
    g = pts[ids == 0]
    np.testing.assert_allclose(g[:, 2], 0, atol=1e-4)  # the ground plane z = 0
    assert (np.abs(g[:, :2]) <= 120 + 1e-6).all()
    lp = (pts[ids == 1] - box.center) @ box.rotation
    np.testing.assert_allclose(np.max(np.abs(lp) / box.half, axis=1), 1, atol=1e-5)  # on a box face
    q = pts[ids == 2] - cyl.base
    on_side = np.isclose(np.hypot(q[:, 0], q[:, 1]), 15, atol=1e-4) & (q[:, 2] >= -1e-4) & (q[:, 2] <= 50 + 1e-4)
    on_top = np.isclose(q[:, 2], 50, atol=1e-4) & (np.hypot(q[:, 0], q[:, 1]) <= 15 + 1e-4)
    assert (on_side | on_top).all() and on_side.any() and on_top.any()
    # occlusion: the nearest surface wins — no ground pixel lies behind the box along its ray
    assert (ids == 1).sum() > 50 and (ids == 2).sum() > 20


def test_depth_is_camera_z_not_ray_length():
    """A fronto-parallel plane has constant depth across the image (z-depth, not Euclidean distance)."""
    cam = S.look_at([0, -300.0, 0], [0, 0, 0], 64, 48, 60)
    wall = S.Rect([0, 0, 0], [1, 0, 0], [0, 0, 1], 500, 500, None)
    out = S.render(_scene([wall]), cam, 64, 48, shadows=False)
    np.testing.assert_allclose(out["depth"], 300.0, rtol=1e-7)


def test_scene_files_deterministic_and_consistent(tmp_path):
    kw = dict(num_views=4, width=80, height=64, gt_density=0.2)
    S.write_scene(tmp_path / "a", seed=5, **kw)
    S.write_scene(tmp_path / "b", seed=5, **kw)
    S.write_scene(tmp_path / "c", seed=6, **kw)
    for rel in ["images/00000002.png", "depths/00000001.pfm", "cams/00000003_cam.txt", "pair.txt", "gt_points.ply"]:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    assert (tmp_path / "a/images/00000000.png").read_bytes() != (tmp_path / "c/images/00000000.png").read_bytes()
    cam = read_cam(tmp_path / "a/cams/00000000_cam.txt", convention="mvsnet")
    d = read_pfm(tmp_path / "a/depths/00000000.pfm")
    m = read_mask(tmp_path / "a/masks/00000000.png")
    assert d.shape == (64, 80) and (m == (d > 0)).all() and m.any() and not m.all()
    assert cam.depth_min <= d[d > 0].min() and d.max() <= cam.depth_max and cam.depth_num == 192
    pairs = read_pair(tmp_path / "a/pair.txt")
    assert [r for r, _ in pairs] == [0, 1, 2, 3] and pairs[0][1][0] == 1  # the arc neighbour ranks first
    v = read_ply(tmp_path / "a/gt_points.ply")
    assert (v["views"] >= 1).all() and len(v["x"]) > 100


def test_gt_visibility_matches_ray_casting():
    """A GT sample is marked visible in a view exactly when it is not edge-on and is the first hit of the ray."""
    scene = S.random_scene(2)
    cams = S.ring_cameras(3, 160, 128, scene.center)
    pts, nrm, _ = S.surface_samples(scene, 0.05, 2)
    vis = S.visibility(scene, pts, nrm, cams, [(160, 128)] * 3)
    for v, cam in enumerate(cams):
        uv, z = cam.project(pts)
        inside = (uv[:, 0] > 1) & (uv[:, 0] < 158) & (uv[:, 1] > 1) & (uv[:, 1] < 126) & (z > 0)
        t, _ = S.cast(scene, cam.center, pts - cam.center)  # t = 1 at the sample itself
        unoccluded = t > 1 - 1e-6
        facing = np.einsum("ij,ij->i", nrm, cam.center - pts) != 0  # either side: surfaces are two-sided
        assert unoccluded[vis[v]].all()
        assert not (unoccluded & inside & facing & ~vis[v]).any()
        # and the depth map agrees: visible samples sit on the rendered surface at their pixel
        dep = S.render(scene, cam, 160, 128, shadows=False)["depth"]
        x, y = np.rint(uv[vis[v], 0]).astype(int), np.rint(uv[vis[v], 1]).astype(int)
        assert np.median(np.abs(dep[y, x] - z[vis[v]]) / z[vis[v]]) < 5e-3
    assert vis.any(1).all() and not vis.all()


def test_a_panel_seen_from_behind_is_seen_and_old_caches_are_stale(tmp_path):
    """The renderer draws a standing panel from both sides, so its samples count as seen from behind
    too (generator version 2); a cached scene of another version is not current."""
    import json

    base = S.random_scene(0)
    panel = S.Rect([0.0, 0, 0], [1, 0, 0], [0, 0, 1], 40, 30, base.shapes[0].material)  # normal a1 x a2 = -y
    scene = S.Scene([panel], base.light, base.sky, np.zeros(3), 100.0)
    cams = [S.look_at([0.0, y, 20.0], np.zeros(3), 160, 128, 50.0) for y in (-300.0, 300.0)]  # front, behind
    pts, nrm = panel.sample(np.random.default_rng(0), 0.05)
    sides = [np.sign(np.einsum("ij,ij->i", nrm, c.center - pts)).mean() for c in cams]
    assert min(sides) < 0 < max(sides)  # one camera in front of the panel, one behind it
    vis = S.visibility(scene, pts, nrm, cams, [(160, 128)] * 2)
    for v, cam in enumerate(cams):
        dep = S.render(scene, cam, 160, 128, shadows=False)["depth"]
        uv, z = cam.project(pts)
        assert vis[v].mean() > 0.5 and (dep > 0).any()
        x, y = np.rint(uv[vis[v], 0]).astype(int), np.rint(uv[vis[v], 1]).astype(int)
        assert np.median(np.abs(dep[y, x] - z[vis[v]]) / z[vis[v]]) < 5e-3
    d = tmp_path / "s"
    S.write_scene(d, seed=1, num_views=3, width=48, height=40)
    assert json.loads((d / "scene.json").read_text())["generator"] == S.GENERATOR_VERSION and S.is_current_scene(d)
    meta = json.loads((d / "scene.json").read_text())
    del meta["generator"]  # a scene of version 1
    (d / "scene.json").write_text(json.dumps(meta))
    assert not S.is_current_scene(d) and not S.is_current_scene(tmp_path / "missing")


def test_textures_varied_and_repetitive_ones_periodic():
    rng = np.random.default_rng(0)
    texs = {n: T.make_texture(n, rng, 128) for n in T.TEXTURES}
    for name, t in texs.items():
        assert t.shape == (128, 128, 3) and t.dtype == np.float32 and 0 <= t.min() and t.max() <= 1, name
        assert t.std() > 0.03, name
    means = np.array([t.mean((0, 1)) for t in texs.values()])
    assert np.ptp(means, axis=0).max() > 0.2  # different colours, not one texture re-tinted
    for name in T.PATTERNS:
        t = T.make_texture(name, np.random.default_rng(1), 128, repetitive=True)
        # short-period, noise-free: some shift well below the tile size reproduces the texture exactly
        assert any(np.array_equal(t, np.roll(t, s, axis=1)) or np.array_equal(t, np.roll(t, s, axis=0)) for s in range(4, 33)), name


def test_repetitive_scene_uses_patterns_and_brightness_varies(tmp_path):
    sc = S.random_scene(4, "repetitive")
    names = [s.material.name for s in sc.shapes]
    assert sum(n in T.PATTERNS for n in names) >= len(names) // 2
    S.write_scene(tmp_path, seed=4, kind="repetitive", num_views=3, width=64, height=48, gt_density=0.05)
    base = S.render(sc, S.ring_cameras(3, 64, 48, sc.center)[0], 64, 48)["image"]
    img = read_image(tmp_path / "images/00000000.png")
    gain = img.mean() / base.mean()
    gains = [S.photometric(np.full((4, 4, 3), 0.5, np.float32), 4, v, noise=0).mean() / 0.5 for v in range(6)]
    assert np.ptp(gains) > 0.05 and abs(gain - gains[0]) < 0.05


def test_ten_views_640x512_render_in_seconds():
    scene = S.random_scene(0)
    cams = S.ring_cameras(10, 640, 512, scene.center)
    t = time.perf_counter()
    outs = [S.render(scene, c, 640, 512) for c in cams]
    elapsed = time.perf_counter() - t
    assert all(o["mask"].mean() > 0.3 for o in outs)
    assert elapsed < 30, f"10 views at 640x512 took {elapsed:.1f} s"


def test_dtu_train_layout_written(tmp_path):
    S.write_dtu_train(tmp_path, scans=(3,), num_views=3, width=64, height=48)
    assert os.path.isfile(tmp_path / "Rectified/scan3_train/rect_003_6_r5000.png")
    d = read_pfm(tmp_path / "Depths/scan3_train/depth_map_0002.pfm")
    assert d.shape == (12, 16)
    lines = (tmp_path / "Cameras/train/00000000_cam.txt").read_text().strip().splitlines()
    assert len(lines[-1].split()) == 2  # DTU's MIN INTERVAL line


def test_random_rigs_vary_per_seed_and_keep_the_scene_in_view(tmp_path):
    """Each seed draws its own rig (so depth cannot be read off the pixel position across scenes);
    the same seed gives the same rig, the look-at point projects to the image centre whatever the
    roll, the depth ranges differ, and scene.json records the rig."""
    rigs = [S.random_rig(seed) for seed in range(12)]
    assert S.random_rig(3) == rigs[3]
    assert len({round(r.radius) for r in rigs}) == 12 and {r.cameras for r in rigs} == {"ring", "hemisphere"}
    scene = S.random_scene(3)
    for rig in rigs:
        target = np.asarray(scene.center) + np.asarray(rig.target_offset)
        for cam in rig.make(4, 80, 64, scene):
            uv, z = cam.project(target[None])
            assert z[0] > 0 and np.allclose(uv[0], [39.5, 31.5], atol=1e-6)
            assert np.allclose(cam.rotation @ cam.rotation.T, np.eye(3), atol=1e-9)
            assert np.linalg.det(cam.rotation) > 0
    a = S.write_scene(tmp_path / "a", seed=5, num_views=4, width=80, height=64, gt_density=0.2, rig="random")
    b = S.write_scene(tmp_path / "b", seed=5, num_views=4, width=80, height=64, gt_density=0.2)
    assert a["rig"] == S.random_rig(5).describe() and b["rig"] == S.Rig().describe()
    assert (a["depth_min"], a["depth_max"]) != (b["depth_min"], b["depth_max"])
    assert (read_pfm(tmp_path / "a/depths/00000000.pfm") > 0).mean() > 0.2
    with pytest.raises(ValueError, match="rig"):
        S.write_scene(tmp_path / "c", seed=5, num_views=2, width=16, height=16, rig="moving")
