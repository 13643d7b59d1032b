"""Image and mask loading, and the geometric transforms that keep cameras in step with pixels.

Every transform takes and returns ``(arrays, camera)``: images ``[H, W, 3]`` float32 in [0, 1]
(RGB), depth / mask ``[H, W]``. Depth and masks are resized with nearest neighbour (never blend
depths across an edge); images with area interpolation when shrinking, bilinear when enlarging.
"""
from __future__ import annotations

import math
import os

import cv2
import numpy as np

from .camera import Camera
from .errors import FormatError, require_file

IMAGE_EXTS = (".jpg", ".png", ".jpeg", ".JPG", ".PNG", ".bmp", ".tif", ".tiff")


def read_image(path) -> np.ndarray:
    """``[H, W, 3]`` float32 RGB in [0, 1] (8- or 16-bit files; float files, e.g. TIFF, as stored, so
    :func:`~costformer.data.sample.check_inputs` refuses them outside [0, 1]; gray is replicated)."""
    p = require_file(path)
    img = cv2.imread(p, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FormatError(p, "not a readable image (expected PNG/JPEG/...)")
    scale = 1.0 if img.dtype.kind == "f" else 65535.0 if img.dtype == np.uint16 else 255.0  # float files: as stored
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, 2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img.astype(np.float32) / scale


def read_mask(path, threshold: int = 10) -> np.ndarray:
    """``[H, W]`` bool: pixels whose (first channel) value exceeds ``threshold`` of 255."""
    p = require_file(path)
    m = cv2.imread(p, cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise FormatError(p, "not a readable mask image")
    return m > threshold


def find_image(directory, stem: str) -> str:
    """The file ``directory/stem.<ext>`` for the first known image extension, else FormatError."""
    for ext in IMAGE_EXTS:
        p = os.path.join(directory, stem + ext)
        if os.path.isfile(p):
            return p
    raise FormatError(os.path.join(directory, stem + ".jpg"), f"file not found (also tried {', '.join(IMAGE_EXTS[1:])})")


def _resize(a: np.ndarray, w: int, h: int, nearest: bool) -> np.ndarray:
    if a.shape[1] == w and a.shape[0] == h:
        return a
    if nearest:
        interp = cv2.INTER_NEAREST
    else:
        interp = cv2.INTER_AREA if w < a.shape[1] and h < a.shape[0] else cv2.INTER_LINEAR
    src = a.astype(np.uint8) if a.dtype == bool else a
    out = cv2.resize(src, (w, h), interpolation=interp)
    return out.astype(bool) if a.dtype == bool else out


def resize(image, cam: Camera, w: int, h: int, depth=None, mask=None):
    """Resize to ``w x h``; intrinsics scaled (see :meth:`Camera.scaled`)."""
    ih, iw = image.shape[:2]
    cam = cam.scaled(w / iw, h / ih)
    image = _resize(image, w, h, False)
    depth = None if depth is None else _resize(depth, w, h, True)
    mask = None if mask is None else _resize(mask, w, h, True)
    return image, cam, depth, mask


def crop(image, cam: Camera, x0: int, y0: int, w: int, h: int, depth=None, mask=None):
    """Crop ``w x h`` at column ``x0``, row ``y0``; principal point shifted."""
    ih, iw = image.shape[:2]
    if x0 < 0 or y0 < 0 or x0 + w > iw or y0 + h > ih:
        raise ValueError(f"crop {w}x{h} at ({x0}, {y0}) exceeds the {iw}x{ih} image")
    sl = (slice(y0, y0 + h), slice(x0, x0 + w))
    return (
        image[sl],
        cam.cropped(x0, y0),
        None if depth is None else depth[sl],
        None if mask is None else mask[sl],
    )


def pad(image, cam: Camera, w: int, h: int, depth=None, mask=None):
    """Pad right and bottom with zeros to ``w x h`` (the camera is unchanged; padded depth/mask = 0)."""
    ih, iw = image.shape[:2]
    if w < iw or h < ih:
        raise ValueError(f"cannot pad a {iw}x{ih} image to {w}x{h}")

    def _p(a):
        if a is None:
            return None
        out = np.zeros((h, w) + a.shape[2:], a.dtype)
        out[:ih, :iw] = a
        return out

    return _p(image), cam, _p(depth), _p(mask)


def target_size(w: int, h: int, size=None, max_size=None) -> tuple[int, int]:
    """The size before fitting to a multiple: ``size=(W, H)`` exactly, or the image shrunk so its
    longer side is at most ``max_size`` (aspect kept, rounded), or unchanged."""
    if size is not None:
        return int(size[0]), int(size[1])
    if max_size is not None and max(w, h) > max_size:
        s = max_size / max(w, h)
        return max(1, round(w * s)), max(1, round(h * s))
    return w, h


def fit_multiple(image, cam: Camera, multiple: int = 8, mode: str = "resize", depth=None, mask=None):
    """Make ``H`` and ``W`` multiples of ``multiple``.

    ``mode``: ``"resize"`` to the nearest multiple (at least one multiple; intrinsics scaled),
    ``"crop"`` centred down to the multiple below, ``"pad"`` right/bottom up to the multiple above
    (the content stays at the top-left; crop outputs back with ``valid_hw``).
    Returns ``(image, cam, depth, mask, valid_hw)``.
    """
    h, w = image.shape[:2]
    if mode == "resize":
        nw = max(multiple, int(round(w / multiple)) * multiple)
        nh = max(multiple, int(round(h / multiple)) * multiple)
        out = resize(image, cam, nw, nh, depth, mask)
        return (*out, (nh, nw))
    if mode == "crop":
        nw, nh = (w // multiple) * multiple, (h // multiple) * multiple
        if nw == 0 or nh == 0:
            raise ValueError(f"a {w}x{h} image is smaller than one {multiple}-pixel multiple")
        out = crop(image, cam, (w - nw) // 2, (h - nh) // 2, nw, nh, depth, mask)
        return (*out, (nh, nw))
    if mode == "pad":
        nw, nh = math.ceil(w / multiple) * multiple, math.ceil(h / multiple) * multiple
        out = pad(image, cam, nw, nh, depth, mask)
        return (*out, (h, w))
    raise ValueError(f"mode must be 'resize', 'crop' or 'pad', got {mode!r}")
