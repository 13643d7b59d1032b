"""COLMAP sparse models → MVS cameras: text (``cameras.txt``, ``images.txt``, ``points3D.txt``)
or binary (``cameras.bin``, ``images.bin``, ``points3D.bin``, COLMAP's default output).

Decisions:
* A folder with all three ``.txt`` files is read as text, else one with all three ``.bin`` files
  as binary (text first: it is what ``colmap model_converter --output_type TXT`` wrote for this
  package, and hand edits happen there). Both give the same :class:`ColmapModel`.
* Views are ordered by image name (view id = index in that order, as colmap2mvsnet does).
* COLMAP puts pixel (0, 0) at the top-left *corner*; this package at the top-left pixel's
  *centre*, so the principal point is shifted by −0.5 (and +0.5 when writing).
* Only undistorted models are accepted (SIMPLE_PINHOLE, PINHOLE, or a radial/OpenCV model whose
  distortion is exactly zero); anything else is an error asking for ``colmap image_undistorter``.
* Camera, image, 3D point ids and image names must be unique; RGB lies in 0-255.
* In ``images.txt`` every image line is followed by its POINTS2D line (``X Y POINT3D_ID`` triples,
  empty for none); only the last image line may lack it, as then the file ends.
* Depth ranges and ``pair.txt`` follow :mod:`costformer.data.view_selection`.

``costformer colmap2mvs SPARSE_DIR IMAGES_DIR OUT`` (:func:`colmap_to_mvs`) writes a model and its
images as a scene folder of the evaluation layout.
"""
from __future__ import annotations

import dataclasses
import math
import os
import struct

import numpy as np

from .camera import Camera
from .errors import FormatError, read_text_lines, require_file
from .io import write_text
from .view_selection import depth_range_from_points, pair_scores, select_views

TEXT_FILES = ("cameras.txt", "images.txt", "points3D.txt")
BINARY_FILES = ("cameras.bin", "images.bin", "points3D.bin")

# model -> (param count, index of fx, fy (None = same as fx), cx, cy, first distortion index)
_MODELS = {
    "SIMPLE_PINHOLE": (3, 0, None, 1, 2, 3),
    "PINHOLE": (4, 0, 1, 2, 3, 4),
    "SIMPLE_RADIAL": (4, 0, None, 1, 2, 3),
    "RADIAL": (5, 0, None, 1, 2, 3),
    "OPENCV": (8, 0, 1, 2, 3, 4),
    "FULL_OPENCV": (12, 0, 1, 2, 3, 4),
}
# COLMAP's binary model ids -> (model, param count)
_MODEL_IDS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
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


def model_files(model_dir) -> tuple[str, str, str]:
    """The ``cameras``, ``images``, ``points3D`` files :func:`read_colmap` reads in ``model_dir``: all
    three ``.txt`` if present, else all three ``.bin``; :class:`FormatError` naming a missing one."""
    model_dir = os.fspath(model_dir)
    if not os.path.isdir(model_dir):
        raise FormatError(model_dir, "COLMAP model folder not found")
    sets = [[os.path.join(model_dir, f) for f in names] for names in (TEXT_FILES, BINARY_FILES)]
    for files in sets:
        if all(os.path.isfile(f) for f in files):
            return tuple(files)
    files = max(sets, key=lambda fs: sum(os.path.isfile(f) for f in fs))  # the more complete set (text on a tie)
    if not any(os.path.isfile(f) for f in files):
        raise FormatError(model_dir, f"no COLMAP model: expected {', '.join(TEXT_FILES)} or {', '.join(BINARY_FILES)}")
    missing = next(f for f in files if not os.path.isfile(f))
    raise FormatError(missing, "file not found (a COLMAP model is cameras, images and points3D, all .txt or all .bin)")


def _require_pinhole(path, line, cid, model):
    if model not in _MODELS:
        raise FormatError(
            path, f"camera {cid}: model {model} is not a pinhole model: undistort first (colmap image_undistorter)",
            line,
        )


def _camera(path, line, cid, model, w, h, params):
    """``(K, (W, H))`` of an undistorted camera (``line`` None in a binary file), else FormatError."""
    _require_pinhole(path, line, cid, model)
    n, ifx, ify, icx, icy, idist = _MODELS[model]
    if len(params) != n:
        raise FormatError(path, f"{model} expects {n} parameters, found {len(params)}", line)
    if any(p != 0 for p in params[idist:]):
        raise FormatError(
            path, f"camera {cid} ({model}) has non-zero distortion: undistort first (colmap image_undistorter)", line
        )
    fx = params[ifx]
    fy = fx if ify is None else params[ify]
    if fx <= 0 or fy <= 0 or w <= 0 or h <= 0:
        raise FormatError(path, f"camera {cid}: expected positive focal lengths and image size", line)
    k = np.array([[fx, 0, params[icx] - 0.5], [0, fy, params[icy] - 0.5], [0, 0, 1.0]])
    return k, (int(w), int(h))


def _read_cameras(path):
    cams, first = {}, {}
    for lineno, text in _content(path):
        toks = text.split()
        if len(toks) < 4:
            raise FormatError(path, "expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'", lineno)
        cid, model = _nums(path, lineno, toks[:1], "CAMERA_ID", int)[0], toks[1]
        w, h = _nums(path, lineno, toks[2:4], "WIDTH HEIGHT", int)
        if cid in cams:
            raise FormatError(path, f"camera {cid} defined twice (first on line {first[cid]})", lineno)
        _require_pinhole(path, lineno, cid, model)
        params = _nums(path, lineno, toks[4:], f"{model} parameters", float)
        cams[cid], first[cid] = _camera(path, lineno, cid, model, w, h, params), lineno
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


def _image(path, line, iid, q, t, cid, name, cams, cams_path):
    """``(name, camera id, world→camera 4x4)`` of an image record, else FormatError."""
    if cid not in cams:
        raise FormatError(
            path, f"image {iid} refers to camera {cid}, which {os.path.basename(cams_path)} does not define", line
        )
    if np.linalg.norm(q) < 1e-12:
        raise FormatError(path, f"image {iid}: expected a non-zero quaternion", line)
    ext = np.eye(4)
    ext[:3, :3] = _quat_to_rot(*q)
    ext[:3, 3] = t
    return name, cid, ext


def _is_image_line(toks) -> bool:
    """Whether ``toks`` read as 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'."""
    if len(toks) < 10:
        return False
    try:
        int(toks[0]), int(toks[8]), [float(x) for x in toks[1:8]]
    except ValueError:
        return False
    return True


def _check_points2d(path, lineno, text, iid, image_line):
    """A POINTS2D line is empty or ``X Y POINT3D_ID`` triples."""
    toks = text.split()
    try:
        ok = len(toks) % 3 == 0 and bool(np.isfinite(np.array(toks, np.float64)).all())
        for t in toks[2::3]:
            int(t)  # POINT3D_ID (-1: none)
    except ValueError:
        ok = False
    if ok:
        return
    if _is_image_line(toks):
        raise FormatError(
            path, f"missing the POINTS2D line of image {iid} (line {image_line}): this is an image line; every image "
                  f"line is followed by its POINTS2D line ('X Y POINT3D_ID ...', empty if none)", lineno
        )
    raise FormatError(
        path, f"expected the POINTS2D line of image {iid}: 'X Y POINT3D_ID' triples (a multiple of 3 numbers, "
              f"empty if none), found {text[:60]!r}", lineno
    )


def _read_images(path, cams, cams_path):
    rows = [(i + 1, ln) for i, ln in enumerate(read_text_lines(path)) if not ln.lstrip().startswith("#")]
    # an image line is followed by its (possibly blank) POINTS2D line; blank lines at the end are ignored
    while rows and not rows[0][1].strip():
        rows.pop(0)
    images, first, names = {}, {}, {}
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
        if iid in images:
            raise FormatError(path, f"image {iid} defined twice (first on line {first[iid]})", lineno)
        if name in names:
            raise FormatError(path, f"image name {name!r} used twice (first on line {names[name]})", lineno)
        images[iid] = _image(path, lineno, iid, q, t, cid, name, cams, cams_path)
        first[iid] = names[name] = lineno
        if i + 1 < len(rows):  # else the file ends: the last image has no 2D points
            _check_points2d(path, rows[i + 1][0], rows[i + 1][1], iid, lineno)
        i += 2
    if not images:
        raise FormatError(path, "no image defined")
    return images


def _read_points(path, images, images_path):
    pts, cols, tracks, first = [], [], [], {}
    for lineno, text in _content(path):
        toks = text.split()
        if len(toks) < 8 or (len(toks) - 8) % 2:
            raise FormatError(path, "expected 'POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...'", lineno)
        pid = _nums(path, lineno, toks[:1], "POINT3D_ID", int)[0]
        xyz = _nums(path, lineno, toks[1:4], "X Y Z")
        rgb = _nums(path, lineno, toks[4:7], "R G B", int)
        _nums(path, lineno, toks[7:8], "ERROR")
        track = _nums(path, lineno, toks[8:], "track", int)[0::2]
        if pid in first:
            raise FormatError(path, f"3D point {pid} defined twice (first on line {first[pid]})", lineno)
        if not all(0 <= c <= 255 for c in rgb):
            raise FormatError(path, f"expected R G B in 0-255, found {' '.join(toks[4:7])}", lineno)
        for im in track:
            if im not in images:
                raise FormatError(
                    path, f"track refers to image {im}, which {os.path.basename(images_path)} does not define", lineno
                )
        first[pid] = lineno
        pts.append(xyz)
        cols.append(rgb)
        tracks.append(track)
    return np.array(pts, np.float64).reshape(-1, 3), np.array(cols, np.uint8).reshape(-1, 3), tracks


# ----------------------------------------------------------------------- binary model
class _Binary:
    """A COLMAP binary file read front to back (little-endian); FormatError where it ends early."""

    def __init__(self, path):
        self.path = require_file(path)
        with open(self.path, "rb") as f:
            self.data = f.read()
        self.pos = 0

    def _need(self, n, what, at_least=""):
        left = len(self.data) - self.pos
        if n > left:
            raise FormatError(
                self.path, f"truncated: expected {what} ({at_least}{n} bytes) at byte {self.pos}, {left} left"
            )

    def take(self, st: struct.Struct, what):
        self._need(st.size, what)
        vals = st.unpack_from(self.data, self.pos)
        self.pos += st.size
        return vals

    def skip(self, n, what):
        self._need(n, what)
        self.pos += n

    def array(self, dtype, count, what):
        dt = np.dtype(dtype)
        self._need(dt.itemsize * count, what)
        a = np.frombuffer(self.data, dt, count, self.pos)
        self.pos += dt.itemsize * count
        return a

    def count(self, record_bytes, what):
        """The leading uint64 record count; each record takes at least ``record_bytes``."""
        (n,) = self.take(_U64, f"the number of {what}")
        self._need(n * record_bytes, f"{n} {what}", "at least ")
        return n

    def name(self, what):
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise FormatError(self.path, f"truncated: {what} has no terminating null byte (from byte {self.pos})")
        raw = self.data[self.pos:end]
        try:
            name = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise FormatError(self.path, f"{what} at byte {self.pos} is not UTF-8 text") from None
        self.pos = end + 1
        return name

    def end(self, what):
        if self.pos != len(self.data):
            raise FormatError(self.path, f"{len(self.data) - self.pos} unexpected bytes after the last of the {what}")


_U64 = struct.Struct("<Q")
_CAMERA = struct.Struct("<iiQQ")  # camera_id, model_id, width, height (then float64 params)
_IMAGE = struct.Struct("<i4d3di")  # image_id, qvec, tvec, camera_id (then name, uint64 num_points2D)
_POINT = struct.Struct("<Q3d3BdQ")  # point3D_id, xyz, rgb, error, track_length (then int32 pairs)


def _finite(path, vals, what):
    if not all(math.isfinite(v) for v in vals):
        raise FormatError(path, f"expected finite numbers ({what})")


def _read_cameras_bin(path):
    f = _Binary(path)
    cams = {}
    for k in range(f.count(_CAMERA.size, "cameras")):
        cid, mid, w, h = f.take(_CAMERA, f"camera record {k + 1}")
        if mid not in _MODEL_IDS:
            raise FormatError(path, f"camera {cid}: unknown camera model id {mid} (COLMAP's are 0-{max(_MODEL_IDS)})")
        model, n = _MODEL_IDS[mid]
        params = list(f.take(struct.Struct(f"<{n}d"), f"the {model} parameters of camera {cid}"))
        if cid in cams:
            raise FormatError(path, f"camera {cid} defined twice (records {list(cams).index(cid) + 1} and {k + 1})")
        _require_pinhole(path, None, cid, model)
        _finite(path, params, f"{model} parameters of camera {cid}")
        cams[cid] = _camera(path, None, cid, model, w, h, params)
    f.end("cameras")
    if not cams:
        raise FormatError(path, "no camera defined")
    return cams


def _read_images_bin(path, cams, cams_path):
    f = _Binary(path)
    images, names = {}, set()
    for k in range(f.count(_IMAGE.size + 1 + 8, "images")):
        iid, *qt, cid = f.take(_IMAGE, f"image record {k + 1}")
        name = f.name(f"the name of image {iid}")
        (npts,) = f.take(_U64, f"the POINTS2D count of image {iid}")
        f.skip(24 * npts, f"the {npts} POINTS2D (x, y, point3D_id) of image {iid}")
        _finite(path, qt, f"qvec, tvec of image {iid}")
        if iid in images:
            raise FormatError(path, f"image {iid} defined twice (records {list(images).index(iid) + 1} and {k + 1})")
        if not name:
            raise FormatError(path, f"image {iid} has an empty name")
        if name in names:
            raise FormatError(path, f"image name {name!r} used twice")
        names.add(name)
        images[iid] = _image(path, None, iid, qt[:4], qt[4:], cid, name, cams, cams_path)
    f.end("images")
    if not images:
        raise FormatError(path, "no image defined")
    return images


def _read_points_bin(path, images, images_path):
    f = _Binary(path)
    n = f.count(_POINT.size, "3D points")
    pts, cols, tracks, seen = np.zeros((n, 3)), np.zeros((n, 3), np.uint8), [], set()
    for k in range(n):
        pid, x, y, z, r, g, b, err, length = f.take(_POINT, f"3D point record {k + 1}")
        track = f.array("<i4", 2 * length, f"the track of 3D point {pid}")[0::2].tolist()
        _finite(path, (x, y, z, err), f"X Y Z ERROR of 3D point {pid}")
        if pid in seen:
            raise FormatError(path, f"3D point {pid} defined twice")
        for im in track:
            if im not in images:
                raise FormatError(
                    path, f"the track of 3D point {pid} refers to image {im}, which "
                          f"{os.path.basename(images_path)} does not define"
                )
        seen.add(pid)
        pts[k], cols[k] = (x, y, z), (r, g, b)
        tracks.append(track)
    f.end("3D points")
    return pts, cols, tracks


def read_colmap(model_dir, num_src: int = 10, depth_num: int = 192) -> ColmapModel:
    """Read a COLMAP model folder, text or binary (:func:`model_files`) → :class:`ColmapModel` with
    depth ranges and view pairs.

    A view that sees no sparse point gets no depth range (``None``) and no sources.
    """
    cams_path, images_path, points_path = model_files(model_dir)
    if cams_path.endswith(".txt"):
        cams = _read_cameras(cams_path)
        images = _read_images(images_path, cams, cams_path)
        points, colors, tracks = _read_points(points_path, images, images_path)
    else:
        cams = _read_cameras_bin(cams_path)
        images = _read_images_bin(images_path, cams, cams_path)
        points, colors, tracks = _read_points_bin(points_path, images, images_path)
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
    """Convert a COLMAP model (text or binary) and its (undistorted) images into the evaluation layout
    ``OUT/{images/%08d.<ext>, cams/%08d_cam.txt, pair.txt, view_names.txt}`` (:func:`read_colmap`:
    views by image name, pairs by :mod:`~costformer.data.view_selection`, depth ranges from the
    sparse points; the depth line is ``MIN INTERVAL NUM MAX``, the same under both conventions).

    Every image must exist in ``images_dir`` at its COLMAP camera's size, and at least one view must
    get a source view (two images observing a common 3D point): :class:`FormatError` otherwise,
    before anything is written. A view that sees no sparse point gets a camera without a depth range
    and no pair entry. Returns ``{"views", "without_depth_range", "points", "model"}`` (``model``:
    the images file read).
    """
    import cv2

    from .camera import write_cam
    from .images import IMAGE_EXTS
    from .io import write_bytes, write_image
    from .pair import write_pair

    _, images_file, points_file = model_files(sparse_dir)
    model = read_colmap(sparse_dir, num_src=num_src, depth_num=depth_num)
    images_dir, out_dir = os.fspath(images_dir), os.fspath(out_dir)
    if not any(srcs for _, srcs in model.pairs):  # every check before anything is written
        if len(model.names) < 2:
            why = "the model has a single image, and pair.txt needs two that observe common 3D points"
        elif len(model.points) == 0:
            why = ("the model has no 3D points, and view pairs come from the points two images observe: "
                   "triangulate first (colmap mapper, or colmap point_triangulator for known poses)")
        else:
            why = (f"no two of its {len(model.names)} images observe a common 3D point (no track spans two images): "
                   f"give the model with its full tracks (colmap mapper or point_triangulator)")
        raise FormatError(points_file, f"no view would get a source view in pair.txt: {why}")
    sources = []
    for name, (w, h) in zip(model.names, model.sizes):
        path = os.path.join(images_dir, name)
        if not os.path.isfile(path):
            raise FormatError(path, f"image {name!r} of {images_file} not found")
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
    return {"views": len(model.names), "without_depth_range": no_range, "points": int(len(model.points)),
            "model": images_file}


def add_arguments(p) -> None:
    p.add_argument("sparse_dir", help="COLMAP model folder: cameras, images, points3D as .txt or as .bin "
                   "(text if both; pinhole cameras, i.e. after colmap image_undistorter)")
    p.add_argument("images_dir", help="folder of the model's (undistorted) images, named as in the model")
    p.add_argument("out", help="scene folder to write: images/, cams/, pair.txt, view_names.txt")
    p.add_argument("--num-src", type=int, default=10, help="source views per reference in pair.txt (default 10)")
    p.add_argument("--depth-num", type=int, default=192,
                   help="depth hypotheses written in each cam.txt's depth line (default 192)")


def run(args) -> int:
    """``costformer colmap2mvs``: a COLMAP model (text or binary) → the evaluation layout (:func:`colmap_to_mvs`)."""
    import warnings

    if args.num_src < 1 or args.depth_num < 2:
        raise ValueError(f"need --num-src >= 1 and --depth-num >= 2, got {args.num_src} and {args.depth_num}")
    stats = colmap_to_mvs(args.sparse_dir, args.images_dir, args.out, args.num_src, args.depth_num)
    if stats["without_depth_range"]:
        warnings.warn(f"{len(stats['without_depth_range'])} views see no sparse point, so they have no depth range "
                      f"and are no reference in pair.txt: {', '.join(stats['without_depth_range'][:8])}", stacklevel=1)
    kind = "text" if stats["model"].endswith(".txt") else "binary"
    print(f"wrote {stats['views']} views ({stats['points']} sparse points) to {args.out} from the {kind} model; "
          f"run e.g. costformer infer {args.out} --convention mvsnet --checkpoint ...")
    return 0
