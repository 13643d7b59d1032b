"""BlendedMVS: ``PID/blended_images/%08d.jpg``, ``PID/cams/%08d_cam.txt`` (depth line
``MIN INTERVAL NUM MAX``) + ``PID/cams/pair.txt``, ``PID/rendered_depth_maps/%08d.pfm`` (768x576).

Decisions: a ``depth_min <= 0`` (some cams have it) is clamped to ``depth_max / 100`` so inverse-depth
sampling stays finite; an empty depth map gives an all-zero mask (the sample is kept — the loss sees
no valid pixel); masked images (``*_masked.jpg``) are never used.
"""
from __future__ import annotations

import dataclasses
import os

from torch.utils.data import Dataset

from .camera import read_cam
from .errors import FormatError
from .images import find_image
from .pair import read_pair
from .pfm import read_depth
from .sample import build_sample, check_num_views, source_views

MIN_DEPTH_FRACTION = 0.01


def read_scene_list(path) -> list[str]:
    from .errors import read_text_lines

    return [ln.strip() for ln in read_text_lines(path) if ln.strip()]


class BlendedMVSDataset(Dataset):
    """One sample per (scene, reference view). ``scenes``: PIDs, a list-file path, or None (all
    sub-folders of ``root`` with ``cams/pair.txt``)."""

    def __init__(self, root, scenes=None, num_views: int = 5, size=None, max_size=None, multiple: int = 8, fit="resize"):
        check_num_views(num_views)
        self.root = os.fspath(root)
        if isinstance(scenes, (str, os.PathLike)):
            scenes = read_scene_list(scenes)
        if scenes is None:
            if not os.path.isdir(self.root):
                raise FormatError(self.root, "BlendedMVS root not found")
            scenes = sorted(d for d in os.listdir(self.root) if os.path.isfile(os.path.join(self.root, d, "cams", "pair.txt")))
            if not scenes:
                raise FormatError(os.path.join(self.root, "*/cams/pair.txt"), "no BlendedMVS scene found")
        self.num_views, self.size, self.max_size, self.multiple, self.fit = num_views, size, max_size, multiple, fit
        self.items = []
        for pid in scenes:
            for ref, srcs in read_pair(os.path.join(self.root, pid, "cams", "pair.txt")):
                self.items.append((pid, ref, srcs))

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        pid, ref, srcs = self.items[index]
        base = os.path.join(self.root, pid)
        views = [ref] + source_views(srcs, self.num_views - 1)
        paths = [find_image(os.path.join(base, "blended_images"), f"{v:08d}") for v in views]
        cams = []
        for v in views:
            cam = read_cam(os.path.join(base, "cams", f"{v:08d}_cam.txt"), "mvsnet", allow_nonpositive_min=True)
            if cam.depth_min <= 0:
                cam = dataclasses.replace(cam, depth_min=cam.depth_max * MIN_DEPTH_FRACTION)
            cams.append(cam)
        depth = read_depth(os.path.join(base, "rendered_depth_maps", f"{ref:08d}.pfm"))
        mask = (depth >= cams[0].depth_min) & (depth <= cams[0].depth_max)
        return build_sample(
            paths, cams, depth=depth, mask=mask, size=self.size, max_size=self.max_size, multiple=self.multiple,
            fit=self.fit, scene=pid, view_ids=views,
        )
