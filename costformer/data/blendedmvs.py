"""BlendedMVS: ``PID/blended_images/%08d.jpg``, ``PID/cams/%08d_cam.txt`` (depth line
``MIN INTERVAL NUM MAX``) + ``PID/cams/pair.txt``, ``PID/rendered_depth_maps/%08d.pfm`` (768x576).

Decisions: a ``depth_min <= 0`` (some cams have it) is clamped to ``depth_max / 100`` so inverse-depth
sampling stays finite; an empty depth map gives an all-zero mask (the sample is kept — the loss sees
no valid pixel); masked images (``*_masked.jpg``) are never used.

Scenes: BlendedMVS ships ``training_list.txt`` and ``validation_list.txt`` at its root (one PID a
line). ``scenes="train"`` (the default) reads the first — without it, every scene is used, with a
warning (the validation scenes are then trained on); ``"val"`` the second (an error without it);
``"all"`` (or None) every sub-folder with ``cams/pair.txt``; any other string or path names a list
file; a list gives the PIDs. Every scene named must be there.
"""
from __future__ import annotations

import dataclasses
import os
import warnings

from torch.utils.data import Dataset

from .camera import read_cam
from .errors import FormatError
from .images import find_image
from .pair import read_pair
from .pfm import read_depth
from .sample import build_sample, check_num_views, source_views

MIN_DEPTH_FRACTION = 0.01
SPLIT_LISTS = {"train": "training_list.txt", "val": "validation_list.txt"}
SPLIT_NAMES = ("train", "val", "all")


def read_scene_list(path) -> list[str]:
    from .errors import read_text_lines

    return [ln.strip() for ln in read_text_lines(path) if ln.strip()]


def all_scenes(root) -> list[str]:
    """Every sub-folder of ``root`` with ``cams/pair.txt`` (sorted); :class:`FormatError` when there is none."""
    root = os.fspath(root)
    if not os.path.isdir(root):
        raise FormatError(root, "BlendedMVS root not found")
    scenes = sorted(d for d in os.listdir(root) if os.path.isfile(os.path.join(root, d, "cams", "pair.txt")))
    if not scenes:
        raise FormatError(os.path.join(root, "*/cams/pair.txt"), "no BlendedMVS scene found")
    return scenes


def select_scenes(root, scenes="train") -> list[str]:
    """The PIDs of selection ``scenes`` (module doc)."""
    root = os.fspath(root)
    if scenes is None or (isinstance(scenes, str) and scenes.strip().lower() == "all"):
        return all_scenes(root)
    if isinstance(scenes, str) and scenes.strip().lower() in SPLIT_LISTS:
        name = scenes.strip().lower()
        if not os.path.isdir(root):
            raise FormatError(root, "BlendedMVS root not found")
        path = os.path.join(root, SPLIT_LISTS[name])
        if os.path.isfile(path):
            return read_scene_list(path)
        if name == "val":
            raise FormatError(path, "file not found: the 'val' split is BlendedMVS's validation_list.txt")
        found = all_scenes(root)
        warnings.warn(f"{path} not found: using every scene of {root} ({len(found)}), the validation scenes "
                      f"included (BlendedMVS ships training_list.txt and validation_list.txt at its root)", stacklevel=3)
        return found
    if isinstance(scenes, (str, os.PathLike)):
        return read_scene_list(scenes)
    return [str(s) for s in scenes]


class BlendedMVSDataset(Dataset):
    """One sample per (scene, reference view). ``scenes``: ``"train"`` (default), ``"val"``, ``"all"``
    or None, PIDs, or a list-file path (module doc)."""

    def __init__(self, root, scenes="train", num_views: int = 5, size=None, max_size=None, multiple: int = 8, fit="resize"):
        check_num_views(num_views)
        self.root = os.fspath(root)
        scenes = select_scenes(self.root, scenes)
        if not scenes:
            raise FormatError(self.root, "no BlendedMVS scene selected (an empty scene list)")
        self.scenes = list(scenes)
        self.num_views, self.size, self.max_size, self.multiple, self.fit = num_views, size, max_size, multiple, fit
        self.items = []
        for pid in scenes:
            if not os.path.isdir(os.path.join(self.root, pid)):
                raise FormatError(os.path.join(self.root, pid), "BlendedMVS scene folder not found (a scene of the selection)")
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
