"""Differentiable homography warping (paper eq. 1), reference implementation.

For a reference pixel ``p = (x, y)`` and depth hypothesis ``d`` the source pixel is

    p_src ~ P_src · P_ref⁻¹ · [x·d, y·d, d, 1]ᵀ          (eq. 1, with P = [[K·[R|t]], [0 0 0 1]])

Conventions (PatchmatchNet's): projections are computed in float32 (float64 when the inputs
are float64) whatever the feature dtype; pixel ``(0, 0)`` is the centre of the top-left pixel;
the grid is normalised as ``x / ((W - 1) / 2) - 1`` and sampled with bilinear interpolation,
zero padding and ``align_corners=True``; points whose depth in the source camera is at most
``MIN_SOURCE_DEPTH`` sample nothing (zero). Hypotheses and projections carry no gradient use in
the models, but the reference is differentiable in the features (and, for completeness, in
``depth``).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..backend import always, register, resolve

MIN_SOURCE_DEPTH = 1e-3


def _check_warp_inputs(src_feat, src_proj, ref_proj, depth) -> None:
    if src_feat.dim() != 4:
        raise ValueError(f"src_feat must be [B, C, Hs, Ws], got shape {tuple(src_feat.shape)}")
    if depth.dim() != 4:
        raise ValueError(f"depth must be [B, D, H, W], got shape {tuple(depth.shape)}")
    b = src_feat.shape[0]
    for name, proj in (("src_proj", src_proj), ("ref_proj", ref_proj)):
        if proj.shape != (b, 4, 4):
            raise ValueError(f"{name} must be [B, 4, 4] = [{b}, 4, 4], got {tuple(proj.shape)}")
    if depth.shape[0] != b:
        raise ValueError(f"depth batch {depth.shape[0]} != feature batch {b}")
    if src_feat.shape[-1] < 2 or src_feat.shape[-2] < 2:
        raise ValueError("source feature maps must be at least 2x2 for align_corners=True sampling")


def projection_dtype(*tensors: torch.Tensor) -> torch.dtype:
    """float64 if any input is float64, else float32: projections never run in 16 bits."""
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


def source_pixel_coords(
    src_proj: torch.Tensor, ref_proj: torch.Tensor, depth: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Source-view pixel coordinates of every reference pixel and hypothesis.

    Args: ``src_proj``, ``ref_proj`` ``[B, 4, 4]``; ``depth`` ``[B, D, H, W]``.
    Returns ``(x, y, valid)``, each ``[B, D, H, W]``: ``x``, ``y`` in source pixels (float32 or
    float64), ``valid`` false where the point lies at or behind the source camera.
    """
    with torch.autocast(device_type=depth.device.type, enabled=False):  # bf16 autocast must not touch the geometry
        return _source_pixel_coords(src_proj, ref_proj, depth)


def _source_pixel_coords(src_proj, ref_proj, depth):
    dtype = projection_dtype(src_proj, ref_proj, depth)
    b, d, h, w = depth.shape
    proj = src_proj.to(dtype) @ torch.linalg.inv_ex(ref_proj.to(dtype)).inverse  # inv_ex: no host sync
    rot, trans = proj[:, :3, :3], proj[:, :3, 3]
    ys, xs = torch.meshgrid(
        torch.arange(h, device=depth.device, dtype=dtype),
        torch.arange(w, device=depth.device, dtype=dtype),
        indexing="ij",
    )
    pix = torch.stack((xs, ys, torch.ones_like(xs)), 0).reshape(3, h * w)  # [3, HW]
    rays = rot @ pix  # [B, 3, HW]
    pts = rays.unsqueeze(2) * depth.to(dtype).reshape(b, 1, d, h * w) + trans.view(b, 3, 1, 1)
    z = pts[:, 2]
    valid = z > MIN_SOURCE_DEPTH
    safe_z = torch.where(valid, z, torch.ones_like(z))
    x = (pts[:, 0] / safe_z).view(b, d, h, w)
    y = (pts[:, 1] / safe_z).view(b, d, h, w)
    return x, y, valid.view(b, d, h, w)


def homography_warp_reference(
    src_feat: torch.Tensor, src_proj: torch.Tensor, ref_proj: torch.Tensor, depth: torch.Tensor
) -> torch.Tensor:
    """Warp source features into the reference view for every hypothesis (eq. 1).

    Args:
        src_feat: ``[B, C, Hs, Ws]`` source-view features.
        src_proj, ref_proj: ``[B, 4, 4]`` with ``K·[R|t]`` in the top three rows, K at the
            feature maps' resolution.
        depth: ``[B, D, H, W]`` per-pixel depth hypotheses of the reference view.
    Returns: ``[B, C, D, H, W]`` in ``src_feat``'s dtype.
    """
    _check_warp_inputs(src_feat, src_proj, ref_proj, depth)
    b, c, hs, ws = src_feat.shape
    _, d, h, w = depth.shape
    x, y, valid = source_pixel_coords(src_proj, ref_proj, depth)
    gx = x / ((ws - 1) / 2) - 1
    gy = y / ((hs - 1) / 2) - 1
    # Points behind the camera go far outside the image, where zero padding returns 0.
    outside = torch.full_like(gx, -4.0)
    gx = torch.where(valid, gx, outside)
    gy = torch.where(valid, gy, outside)
    grid = torch.stack((gx, gy), -1).view(b, d * h, w, 2)
    sample_dtype = grid.dtype if src_feat.dtype in (torch.float16, torch.bfloat16) else src_feat.dtype
    warped = F.grid_sample(
        src_feat.to(sample_dtype), grid.to(sample_dtype), mode="bilinear", padding_mode="zeros", align_corners=True
    )
    return warped.view(b, c, d, h, w).to(src_feat.dtype)


def homography_warp(src_feat, src_proj, ref_proj, depth, *, backend=None):
    """Public op: see :func:`homography_warp_reference`. ``backend`` overrides the switch."""
    _, fn = resolve("homography_warp", src_feat, src_proj, ref_proj, depth, backend=backend)
    return fn(src_feat, src_proj, ref_proj, depth)


register("homography_warp", "reference", homography_warp_reference, always)
