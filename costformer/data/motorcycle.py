"""The Middlebury 2014 "Motorcycle" stereo pair that scikit-image ships, as a calibrated two-view
scene with ground-truth depth: real photographs to judge a model on.

scikit-image's ``data`` folder holds ``motorcycle_left.png`` / ``motorcycle_right.png`` (741x500,
rectified) and ``motorcycle_disp.npz`` (``arr_0``: the left view's disparity in pixels, ``inf``
where unknown). Calibration at that size (Middlebury's, scaled; ``shared/reference/mvs-facts.md``):
focal 994.978 px, left principal point (311.193, 254.877), ``doffs`` 31.086 px (right cx = left
cx + doffs), baseline 193.001 mm. Depth ``Z = f·B / (d + doffs)`` in mm; the right camera is the
left one translated by −B along x (world = left camera; world→right ``t = [−B, 0, 0]``).

Decided here: the depth range of both cameras is the ground truth's min / max widened by 10 %
(how the official PatchmatchNet's figure on this pair was measured); the scene lists the left
view as the only reference (only it has ground truth), with the right view as its source.
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np

from .camera import Camera, write_cam
from .errors import FormatError
from .images import read_image
from .io import write_image
from .pair import write_pair
from .pfm import write_pfm

FOCAL = 994.978
PRINCIPAL = (311.193, 254.877)
DOFFS = 31.086
BASELINE = 193.001  # mm
RANGE_MARGIN = 0.10
FILES = ("motorcycle_left.png", "motorcycle_right.png", "motorcycle_disp.npz")


def data_dir() -> str:
    """scikit-image's data folder holding the pair; ``FormatError`` naming what is missing."""
    try:
        import skimage
    except ImportError:
        raise FormatError("skimage", "scikit-image is not installed: it ships the Middlebury motorcycle pair "
                          "(pip install scikit-image)") from None
    folder = os.path.join(os.path.dirname(skimage.__file__), "data")
    for name in FILES:
        if not os.path.isfile(os.path.join(folder, name)):
            raise FormatError(os.path.join(folder, name), "file not found (this scikit-image does not ship the "
                              "motorcycle pair)")
    return folder


@dataclasses.dataclass
class StereoPair:
    """Left / right images ``[H, W, 3]`` float32 in [0, 1], their cameras, and the left view's
    ground-truth depth ``[H, W]`` in mm (0 where unknown)."""

    images: tuple[np.ndarray, np.ndarray]
    cameras: tuple[Camera, Camera]
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.depth > 0


def load_motorcycle() -> StereoPair:
    """The calibrated pair (module doc)."""
    folder = data_dir()
    left, right = (read_image(os.path.join(folder, n)) for n in FILES[:2])
    disparity = np.load(os.path.join(folder, FILES[2]))["arr_0"].astype(np.float64)
    known = np.isfinite(disparity) & (disparity + DOFFS > 0)
    depth = np.zeros(disparity.shape, np.float32)
    depth[known] = FOCAL * BASELINE / (disparity[known] + DOFFS)
    lo, hi = float(depth[known].min()) * (1 - RANGE_MARGIN), float(depth[known].max()) * (1 + RANGE_MARGIN)
    cx, cy = PRINCIPAL
    cams = []
    for i, principal_x in enumerate((cx, cx + DOFFS)):
        k = np.array([[FOCAL, 0, principal_x], [0, FOCAL, cy], [0, 0, 1]])
        e = np.eye(4)
        e[0, 3] = -BASELINE * i
        cams.append(Camera(k, e, depth_min=lo, depth_max=hi))
    return StereoPair((left, right), (cams[0], cams[1]), depth)


def write_motorcycle_scene(out) -> str:
    """Write the pair as a scene folder (``images/``, ``cams/``, ``pair.txt``, ``depths/`` and
    ``masks/`` of view 0) that ``costformer infer`` / ``evaluate`` read; returns ``out``."""
    pair = load_motorcycle()
    out = os.fspath(out)
    for i, (image, cam) in enumerate(zip(pair.images, pair.cameras)):
        write_image(os.path.join(out, "images", f"{i:08d}.png"), image)
        write_cam(os.path.join(out, "cams", f"{i:08d}_cam.txt"), cam)
    write_pair(os.path.join(out, "pair.txt"), [(0, [(1, 1.0)])], num_views=2)
    write_pfm(os.path.join(out, "depths", "00000000.pfm"), pair.depth)
    write_image(os.path.join(out, "masks", "00000000.png"), pair.mask.astype(np.uint8) * 255)
    return out
