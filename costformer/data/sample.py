"""Assemble one model-ready sample from views on disk.

A sample is a dict that feeds ``model(images, intrinsics, extrinsics, depth_min, depth_max)`` after
batching (view 0 = reference):

* ``images`` ``[N, 3, H, W]`` float32 in [0, 1], ``intrinsics`` ``[N, 3, 3]`` at image resolution,
  ``extrinsics`` ``[N, 4, 4]`` world→camera (float32),
* ``depth_min``, ``depth_max``, ``depth_interval`` 0-dim float32 (the reference camera's range),
* ``depth`` / ``mask`` ``[1, H, W]`` float32 of the reference view when ground truth is given
  (mask 1 where the depth is valid, else 0),
* ``valid_hw`` ``[2]`` int64: the rows/columns holding image content (``< H, W`` only when padded),
* ``view_ids`` ``[N]`` int64 and ``scene`` (str).

:func:`check_inputs` validates what a model is given (finite images in [0, 1], finite cameras,
``0 < depth_min < depth_max``); :func:`build_sample` and ``costformer infer`` call it, on the host,
before the model runs — the models do not check (a check in ``forward`` would sync the GPU and break
CUDA-graph capture), so one NaN would silently turn a whole depth map into NaN.
"""
from __future__ import annotations

import numpy as np
import torch

from .camera import DEFAULT_DEPTH_NUM, Camera
from .errors import FormatError
from .images import fit_multiple, read_image, resize, target_size


IMAGE_TOLERANCE = 1e-3  # how far outside [0, 1] an image value may lie (resampling rounding)


def _array(x) -> np.ndarray:
    return x.detach().float().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x, np.float64)


def _prefix(where: str) -> str:
    return f"{where}: " if where else ""


def check_images(images, where: str = "") -> None:
    """``ValueError`` unless ``images`` are finite and within [0, 1] (± :data:`IMAGE_TOLERANCE`)."""
    imgs = _array(images)
    bad = ~np.isfinite(imgs)
    if bad.any():
        raise ValueError(f"{_prefix(where)}the image holds {int(bad.sum())} non-finite values (NaN/inf) of {imgs.size}; "
                         f"a model would return NaN depth for the whole view")
    lo, hi = (float(imgs.min()), float(imgs.max())) if imgs.size else (0.0, 0.0)
    if lo < -IMAGE_TOLERANCE or hi > 1 + IMAGE_TOLERANCE:
        hint = " (8-bit values? divide by 255)" if hi > 1.5 else ""
        raise ValueError(f"{_prefix(where)}images must be floats in [0, 1], this ranges over [{lo:g}, {hi:g}]{hint}")


def check_cameras(intrinsics, extrinsics, where: str = "") -> None:
    """``ValueError`` unless the intrinsics and extrinsics are finite."""
    for name, value in (("intrinsics", intrinsics), ("extrinsics", extrinsics)):
        a = _array(value)
        bad = ~np.isfinite(a)
        if bad.any():
            raise ValueError(f"{_prefix(where)}the {name} hold non-finite values ({int(bad.sum())} of {a.size} are NaN/inf)")


def check_depth_range(depth_min, depth_max, where: str = "") -> None:
    """``ValueError`` unless ``0 < depth_min < depth_max``, both finite."""
    dmin, dmax = _array(depth_min), _array(depth_max)
    if not (np.isfinite(dmin).all() and np.isfinite(dmax).all() and (dmin > 0).all() and (dmax > dmin).all()):
        raise ValueError(f"{_prefix(where)}the depth range must be finite with 0 < depth_min < depth_max, "
                         f"got depth_min {dmin.tolist()}, depth_max {dmax.tolist()}")


def check_inputs(images, intrinsics, extrinsics, depth_min, depth_max, where: str = "") -> None:
    """``ValueError`` unless the model inputs are usable: images finite and within [0, 1]
    (± :data:`IMAGE_TOLERANCE`), intrinsics / extrinsics finite, depth range finite with
    ``0 < depth_min < depth_max``. Torch tensors or numpy arrays, any batch shape; ``where``
    (e.g. the scene and view) starts the message."""
    check_images(images, where)
    check_cameras(intrinsics, extrinsics, where)
    check_depth_range(depth_min, depth_max, where)


def check_num_views(num_views: int) -> int:
    """``num_views`` if it is a reference plus at least one source, else ``ValueError``."""
    if int(num_views) < 2:
        raise ValueError(f"views per sample (--num-views / --views) must be at least 2, a reference and a source; "
                         f"got {num_views}")
    return int(num_views)


def source_views(srcs: list[int], count: int) -> list[int]:
    """The first ``count`` sources; a short list is cycled (decision: keeps N fixed for batching)."""
    if count <= 0:
        return []
    if not srcs:
        raise ValueError("no source view to choose from")
    return [srcs[i % len(srcs)] for i in range(count)]


def depth_interval(cam: Camera) -> float:
    if cam.depth_interval is not None:
        return float(cam.depth_interval)
    return (cam.depth_max - cam.depth_min) / ((cam.depth_num or DEFAULT_DEPTH_NUM) - 1)


def build_sample(
    image_paths: list[str],
    cams: list[Camera],
    *,
    images: list[np.ndarray] | None = None,
    depth: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    size=None,
    max_size=None,
    multiple: int = 8,
    fit: str = "resize",
    scene: str = "",
    view_ids=None,
    mask_path: str | None = None,
) -> dict:
    """Load, check and transform the views (see module doc). ``images`` replaces loading from
    ``image_paths`` (which then only name the files in errors). All views must share one size.
    ``depth``/``mask`` (reference view) must have the image's size (:class:`FormatError`, naming
    ``mask_path`` if given) and are transformed alongside."""
    ref = cams[0]
    if ref.depth_min is None or ref.depth_max is None:
        raise FormatError(image_paths[0], "the reference camera has no depth range")
    check_depth_range(ref.depth_min, ref.depth_max, f"{image_paths[0]}: the reference camera")
    imgs, ks, es = [], [], []
    first_hw = None
    valid_hw = None
    for v, (path, cam) in enumerate(zip(image_paths, cams)):
        img = read_image(path) if images is None else images[v]
        check_images(img, path)
        check_cameras(cam.intrinsics, cam.extrinsics, f"{path}: its camera")
        if first_hw is None:
            first_hw = img.shape[:2]
        elif img.shape[:2] != first_hw:
            raise FormatError(
                path, f"image is {img.shape[1]}x{img.shape[0]}, the reference {image_paths[0]} is {first_hw[1]}x{first_hw[0]}"
            )
        d = depth if v == 0 else None
        m = mask if v == 0 else None
        if v == 0 and d is not None and d.shape != img.shape[:2]:
            raise FormatError(path, f"depth map is {d.shape[1]}x{d.shape[0]}, the image {img.shape[1]}x{img.shape[0]}")
        if v == 0 and m is not None and np.shape(m) != img.shape[:2]:
            mh, mw = (tuple(np.shape(m)) + (0, 0))[:2]
            raise FormatError(mask_path or path, f"mask is {mw}x{mh}, the image {path} {img.shape[1]}x{img.shape[0]}")
        h, w = img.shape[:2]
        tw, th = target_size(w, h, size, max_size)
        if (tw, th) != (w, h):
            img, cam, d, m = resize(img, cam, tw, th, d, m)
        img, cam, d, m, vhw = fit_multiple(img, cam, multiple, fit, d, m) if multiple > 1 else (img, cam, d, m, img.shape[:2])
        if v == 0:
            depth, mask, valid_hw = d, m, vhw
        imgs.append(torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))))
        ks.append(torch.from_numpy(cam.intrinsics.astype(np.float32)))
        es.append(torch.from_numpy(cam.extrinsics.astype(np.float32)))
    sample = {
        "images": torch.stack(imgs).float(),
        "intrinsics": torch.stack(ks),
        "extrinsics": torch.stack(es),
        "depth_min": torch.tensor(ref.depth_min, dtype=torch.float32),
        "depth_max": torch.tensor(ref.depth_max, dtype=torch.float32),
        "depth_interval": torch.tensor(depth_interval(ref), dtype=torch.float32),
        "valid_hw": torch.tensor(valid_hw, dtype=torch.int64),
        "view_ids": torch.tensor(list(view_ids) if view_ids is not None else list(range(len(cams))), dtype=torch.int64),
        "scene": scene,
    }
    if depth is not None:
        dep = np.asarray(depth, np.float32)
        valid = dep > 0
        if mask is not None:
            valid &= np.asarray(mask, bool)
        sample["depth"] = torch.from_numpy(np.ascontiguousarray(dep))[None]
        sample["mask"] = torch.from_numpy(np.ascontiguousarray(valid))[None].float()
    return sample
