"""COLMAP sparse text models (``cameras.txt``, ``images.txt``, ``points3D.txt``) → MVS cameras.

Decisions:
* Views are ordered by image name (view id = index in that order, as colmap2mvsnet does).
* COLMAP puts pixel (0, 0) at the top-left *corner*; this package at the top-left pixel's
  *centre*, so the principal point is shifted by −0.5 (and +0.5 when writing).
* Only undistorted models are accepted (SIMPLE_PINHOLE, PINHOLE, or a radial/OpenCV model whose
  distortion is exactly zero); anything else is an error asking for ``colmap image_undistorter``.
* Depth ranges and ``pair.txt`` follow :mod:`costformer.data.view_selection`.

``costformer colmap2mvs SPARSE_DIR IMAGES_DIR OUT`` (:func:`colmap_to_mvs`) writes a model and its
images as a scene folder of the evaluation layout.
"""
from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from .camera import Camera
from .errors import FormatError, read_text_lines
from .io import write_text
from .view_selection import depth_range_from_points, pair_scores, select_views

# model -> (param count, index of fx, fy (None = same as fx), cx, cy, first distortion index)
_MODELS = {
    "SIMPLE_PINHOLE": (3, 0, None, 1, 2, 3),
    "PINHOLE": (4, 0, 1, 2, 3, 4),
    "SIMPLE_RADIAL": (4, 0, None, 1, 2, 3),
    "RADIAL": (5, 0, None, 1, 2, 3),
    "OPENCV": (8, 0, 1, 2, 3, 4),
    "FULL_OPENCV": (12, 0, 1, 2, 3, 4),
}


@dataclasses.dataclass
class ColmapModel:
    """Views ordered by name: ``names``, ``cameras`` (with depth ranges), ``sizes`` ``[(W, H)]``,
    ``pairs`` (``[(ref, [(src, score), ...])]``), sparse ``points`` ``[P, 3]``, ``colors`` ``[P, 3]`` uint8,
    ``visibility`` ``[V, P]`` bool."""

    names: list
    cameras: list
    sizes: list
    pairs: list
    points: np.ndarray
    colors: np.ndarray
    visibility: np.ndarray


def _nums(path, lineno, toks, what, kind=float):
    try:
        vals = [kind(t) for t in toks]
    except ValueError:
        raise FormatError(path, f"expected numbers ({what}), found {' '.join(toks)[:60]!r}", lineno) from None
    if kind is float and not all(math.isfinite(v) for v in vals):
        raise FormatError(path, f"expected finite numbers ({what})", lineno)
    return vals


def _content(path):
    return [(i + 1, ln.strip()) for i, ln in enumerate(read_text_lines(path)) if ln.strip() and not ln.lstrip().startswith("#")]


def _read_cameras(path):
    cams = {}
    for lineno, text in _content(path):
        toks = text.split()
        if len(toks) < 4:
            raise FormatError(path, "expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'", lineno)
        cid, model = _nums(path, lineno, toks[:1], "CAMERA_ID", int)[0], toks[1]
        w, h = _nums(path, lineno, toks[2:4], "WIDTH HEIGHT", int)
        if model not in _MODELS:
            raise FormatError(
                path, f"camera model {model} is not a pinhole model: undistort first (colmap image_undistorter)", lineno
            )
        n, ifx, ify, icx, icy, idist = _MODELS[model]
        params = _nums(path, lineno, toks[4:], f"{model} parameters", float)
        if len(params) != n:
            raise FormatError(path, f"{model} expects {n} parameters, found {len(params)}", lineno)
        if any(p != 0 for p in params[idist:]):
            raise FormatError(
                path, f"camera {cid} ({model}) has non-zero distortion: undistort first (colmap image_undistorter)", lineno
            )
        fx = params[ifx]
        fy = fx if ify is None else params[ify]
        if fx <= 0 or fy <= 0 or w <= 0 or h <= 0:
            raise FormatError(path, "expected positive focal lengths and image size", lineno)
        k = np.array([[fx, 0, params[icx] - 0.5], [0, fy, params[icy] - 0.5], [0, 0, 1.0]])
        cams[cid] = (k, (w, h))
    if not cams:
        raise FormatError(path, "no camera defined")
    return cams


def _quat_to_rot(qw, qx, qy, qz):
    q = np.array([qw, qx, qy, qz], np.float64)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rot_to_quat(r):
    tr = np.trace(r)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k]) * 2
        q = [0.0] * 4
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.array(q)
    return q if q[0] >= 0 else -q


def _read_images(path, cams):
    rows = [(i + 1, ln) for i, ln in enumerate(read_text_lines(path)) if not ln.lstrip().startswith("#")]
    # an image line is followed by its (possibly blank) POINTS2D line; blank lines at the end are ignored
    while rows and not rows[0][1].strip():
        rows.pop(0)
    images = {}
    i = 0
    while i < len(rows):
        lineno, text = rows[i]
        if not text.strip() and all(not r[1].strip() for r in rows[i:]):
            break
        toks = text.split()
        if len(toks) < 10:
            raise FormatError(path, "expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'", lineno)
        iid = _nums(path, lineno, toks[:1], "IMAGE_ID", int)[0]
        q = _nums(path, lineno, toks[1:5], "QW QX QY QZ")
        t = _nums(path, lineno, toks[5:8], "TX TY TZ")
        cid = _nums(path, lineno, toks[8:9], "CAMERA_ID", int)[0]
        name = " ".join(toks[9:])
        if cid not in cams:
            raise FormatError(path, f"image {iid} refers to camera {cid}, which cameras.txt does not define", lineno)
        if np.linalg.norm(q) < 1e-12:
            raise FormatError(path, "expected a non-zero quaternion", lineno)
        ext = np.eye(4)
        ext[:3, :3] = _quat_to_rot(*q)
        ext[:3, 3] = t
        images[iid] = (name, cid, ext)
        i += 2
    if not images:
        raise FormatError(path, "no image defined")
    return images


def _read_points(path, image_ids):
    pts, cols, tracks = [], [], []
    for lineno, text in _content(path):
        toks = text.split()
        if len(toks) < 8 or (len(toks) - 8) % 2:
            raise FormatError(path, "expected 'POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...'", lineno)
        xyz = _nums(path, lineno, toks[1:4], "X Y Z")
        rgb = _nums(path, lineno, toks[4:7], "R G B", int)
        track = _nums(path, lineno, toks[8:], "track", int)[0::2]
        for im in track:
            if im not in image_ids:
                raise FormatError(path, f"track refers to image {im}, which images.txt does not define", lineno)
        pts.append(xyz)
        cols.append(rgb)
        tracks.append(track)
    return np.array(pts, np.float64).reshape(-1, 3), np.array(cols, np.uint8).reshape(-1, 3), tracks


def read_colmap(model_dir, num_src: int = 10, depth_num: int = 192) -> ColmapModel:
    """Read a COLMAP text model folder → :class:`ColmapModel` with depth ranges and view pairs.

    A view that sees no sparse point gets no depth range (``None``) and no sources.
    """
    model_dir = os.fspath(model_dir)
    cams = _read_cameras(os.path.join(model_dir, "cameras.txt"))
    images = _read_images(os.path.join(model_dir, "images.txt"), cams)
    points, colors, tracks = _read_points(os.path.join(model_dir, "points3D.txt"), images)
    order = sorted(images, key=lambda iid: images[iid][0])
    index = {iid: v for v, iid in enumerate(order)}
    vis = np.zeros((len(order), len(points)), bool)
    for p, track in enumerate(tracks):
        for im in track:
            vis[index[im], p] = True
    names, cameras, sizes = [], [], []
    for iid in order:
        name, cid, ext = images[iid]
        k, size = cams[cid]
        cam = Camera(k, ext)
        z = (points[vis[index[iid]]] @ cam.rotation.T + cam.translation)[:, 2] if len(points) else np.zeros(0)
        rng = depth_range_from_points(z)
        if rng is not None:
            cam.depth_min, cam.depth_max = rng
            cam.depth_num = depth_num
            cam.depth_interval = (rng[1] - rng[0]) / (depth_num - 1)
        names.append(name)
        cameras.append(cam)
        sizes.append(size)
    centers = np.array([c.center for c in cameras])
    pairs = select_views(pair_scores(centers, points, vis), num_src) if len(points) else [(v, []) for v in range(len(order))]
    return ColmapModel(names, cameras, sizes, pairs, points, colors, vis)


def _f(x) -> str:
    return repr(float(x))


def write_colmap(model_dir, names, cameras, sizes, points=None, colors=None, visibility=None) -> None:
    """Write a PINHOLE text model (one COLMAP camera per view; image ids 1..V in the given order).

    ``visibility`` ``[V, P]`` bool gives the tracks (each observation gets a running POINT2D index;
    the written 2D points are the projections)."""
    model_dir = os.fspath(model_dir)
    points = np.zeros((0, 3)) if points is None else np.asarray(points, np.float64)
    colors = np.full((len(points), 3), 128, np.uint8) if colors is None else np.asarray(colors)
    vis = np.zeros((len(names), len(points)), bool) if visibility is None else np.asarray(visibility, bool)
    cam_lines = ["# Camera list with one line of data per camera:"]
    img_lines = ["# Image list with two lines of data per image:"]
    track = [[] for _ in range(len(points))]
    for v, (name, cam, (w, h)) in enumerate(zip(names, cameras, sizes)):
        k = cam.intrinsics
        cam_lines.append(f"{v + 1} PINHOLE {w} {h} {_f(k[0, 0])} {_f(k[1, 1])} {_f(k[0, 2] + 0.5)} {_f(k[1, 2] + 0.5)}")
        q = _rot_to_quat(cam.rotation)
        t = cam.translation
        img_lines.append(f"{v + 1} " + " ".join(repr(float(x)) for x in list(q) + list(t)) + f" {v + 1} {name}")
        seen = np.flatnonzero(vis[v])
        obs = []
        if len(seen):
            uv, _ = cam.project(points[seen])
            for n, (p, (x, y)) in enumerate(zip(seen, uv)):
                obs.append(f"{_f(x + 0.5)} {_f(y + 0.5)} {p + 1}")
                track[p].append(f"{v + 1} {n}")
        img_lines.append(" ".join(obs))
    pt_lines = ["# 3D point list with one line of data per point:"]
    for p, (xyz, rgb) in enumerate(zip(points, colors)):
        pt_lines.append(
            f"{p + 1} " + " ".join(repr(float(x)) for x in xyz) + " " + " ".join(str(int(c)) for c in rgb) + " 0.5 "
            + " ".join(track[p])
        )
    write_text(os.path.join(model_dir, "cameras.txt"), "\n".join(cam_lines) + "\n")
    write_text(os.path.join(model_dir, "images.txt"), "\n".join(img_lines) + "\n")
    write_text(os.path.join(model_dir, "points3D.txt"), "\n".join(pt_lines) + "\n")


# ----------------------------------------------------------------------- costformer colmap2mvs
def colmap_to_mvs(sparse_dir, images_dir, out_dir, num_src: int = 10, depth_num: int = 192) -> dict:
    """Convert a COLMAP text model and its (undistorted) images into the evaluation layout
    ``OUT/{images/%08d.<ext>, cams/%08d_cam.txt, pair.txt, view_names.txt}`` (:func:`read_colmap`:
    views by image name, pairs by :mod:`~costformer.data.view_selection`, depth ranges from the
    sparse points; the depth line is ``MIN INTERVAL NUM MAX``, the same under both conventions).

    Every image must exist in ``images_dir`` at its COLMAP camera's size (:class:`FormatError`
    otherwise). A view that sees no sparse point gets a camera without a depth range and no pair
    entry. Returns ``{"views", "without_depth_range", "points"}``.
    """
    import cv2

    from .camera import write_cam
    from .images import IMAGE_EXTS
    from .io import write_bytes, write_image
    from .pair import write_pair

    model = read_colmap(sparse_dir, num_src=num_src, depth_num=depth_num)
    images_dir, out_dir = os.fspath(images_dir), os.fspath(out_dir)
    sources = []
    for name, (w, h) in zip(model.names, model.sizes):  # every check before anything is written
        path = os.path.join(images_dir, name)
        if not os.path.isfile(path):
            raise FormatError(path, f"image {name!r} of {os.path.join(os.fspath(sparse_dir), 'images.txt')} not found")
        img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise FormatError(path, "not a readable image")
        if img.shape[:2] != (h, w):
            raise FormatError(path, f"image is {img.shape[1]}x{img.shape[0]}, its COLMAP camera {w}x{h} "
                                    f"(give the undistorted images of this model)")
        sources.append((path, img))
    names = []
    for v, ((path, img), cam) in enumerate(zip(sources, model.cameras)):
        ext = os.path.splitext(path)[1]
        if ext in IMAGE_EXTS:
            with open(path, "rb") as f:
                write_bytes(os.path.join(out_dir, "images", f"{v:08d}{ext}"), f.read())
        else:  # a format find_image does not look for: re-encode losslessly
            rgb = img if img.ndim == 2 else cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
            write_image(os.path.join(out_dir, "images", f"{v:08d}.png"), rgb)
        write_cam(os.path.join(out_dir, "cams", f"{v:08d}_cam.txt"), cam, "mvsnet")
        names.append(f"{v:08d} {model.names[v]}")
    write_text(os.path.join(out_dir, "view_names.txt"), "\n".join(names) + "\n")
    write_pair(os.path.join(out_dir, "pair.txt"), model.pairs, num_views=len(model.names))
    no_range = [model.names[v] for v, cam in enumerate(model.cameras) if cam.depth_min is None]
    return {"views": len(model.names), "without_depth_range": no_range, "points": int(len(model.points))}


def add_arguments(p) -> None:
    p.add_argument("sparse_dir", help="COLMAP text model folder: cameras.txt, images.txt, points3D.txt "
                   "(colmap model_converter --output_type TXT; pinhole cameras, i.e. after image_undistorter)")
    p.add_argument("images_dir", help="folder of the model's (undistorted) images, named as in images.txt")
    p.add_argument("out", help="scene folder to write: images/, cams/, pair.txt, view_names.txt")
    p.add_argument("--num-src", type=int, default=10, help="source views per reference in pair.txt (default 10)")
    p.add_argument("--depth-num", type=int, default=192,
                   help="depth hypotheses written in each cam.txt's depth line (default 192)")


def run(args) -> int:
    """``costformer colmap2mvs``: a COLMAP text model → the evaluation layout (:func:`colmap_to_mvs`)."""
    import warnings

    if args.num_src < 1 or args.depth_num < 2:
        raise ValueError(f"need --num-src >= 1 and --depth-num >= 2, got {args.num_src} and {args.depth_num}")
    stats = colmap_to_mvs(args.sparse_dir, args.images_dir, args.out, args.num_src, args.depth_num)
    if stats["without_depth_range"]:
        warnings.warn(f"{len(stats['without_depth_range'])} views see no sparse point, so they have no depth range "
                      f"and are no reference in pair.txt: {', '.join(stats['without_depth_range'][:8])}", stacklevel=1)
    print(f"wrote {stats['views']} views ({stats['points']} sparse points) to {args.out}; "
          f"run e.g. costformer infer {args.out} --convention mvsnet --checkpoint ...")
    return 0
