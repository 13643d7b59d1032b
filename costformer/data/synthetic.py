"""Synthetic scenes with exact ground truth, rendered on the CPU by vectorised ray casting (numpy).

A scene is a textured ground rectangle carrying analytic objects (boxes, spheres, capped cylinders,
standing panels), lit by a directional light with hard shadows and an ambient term, in front of an
environment at infinity (background pixels: depth 0, mask 0). Cameras sit on a ring (an arc at one
elevation) or a hemisphere band and look at the scene centre. Units are millimetres, sizes DTU-like.

Decisions: depth is the camera z of the first hit through the pixel *centre* (pixel (0, 0) = centre of
the top-left pixel, as everywhere in the package); images are Lambertian albedo × shading, then a
per-view gain/offset (the brightness change between views) and sensor noise, seeded by (seed, view);
``supersample`` averages colour over sub-pixel rays (depth stays the centre ray's).
The depth range written to the cams is the scene's: min/max rendered depth over all views × 0.95 / 1.05
(one range for every view, as DTU has). ``pair.txt`` uses the colmap2mvsnet view-selection score on the
ground-truth surface samples. Surfaces are two-sided, as the renderer shades them (a standing
panel seen from behind is in the depth maps, so its samples count as seen in the ground-truth cloud
and in the view selection). Everything is deterministic given the seed and :data:`GENERATOR_VERSION`
(recorded in ``scene.json``): version 1, before 2026-12-18, counted a panel's samples as seen only
from its front, with other ``pair.txt`` scores and a sparser ``gt_points.ply`` (images, depth maps,
masks and cameras are the same in both).

Layouts: :func:`write_scene` (evaluation layout ``images/ cams/ pair.txt`` + ``depths/*.pfm``,
``masks/*.png``, ``gt_points.ply``, ``scene.json``) and :func:`write_dtu_train` (the DTU training layout
of :mod:`costformer.data.dtu`). CLI: ``costformer render``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os

import numpy as np

from .camera import Camera, write_cam, write_cam_mvsnet_short
from .io import write_image, write_text
from .pair import write_pair
from .pfm import write_pfm
from .textures import PATTERNS, PHOTO_LIKE, TEXTURES, make_texture, sample_texture
from .view_selection import pair_scores, select_views

EPS = 1e-6
NUM_DEPTH = 192
GENERATOR_VERSION = 2  # what a scene.json of this code records; caches of another version are re-rendered


def is_current_scene(scene_dir) -> bool:
    """Whether ``scene_dir`` holds a complete scene (``scene.json`` is written last) of this
    :data:`GENERATOR_VERSION` (a ``scene.json`` without the field is version 1)."""
    path = os.path.join(os.fspath(scene_dir), "scene.json")
    if not os.path.isfile(path):
        return False
    try:
        with open(path) as f:
            return json.load(f).get("generator", 1) == GENERATOR_VERSION
    except (OSError, ValueError):
        return False


def _dot(a, b):
    return np.einsum("...i,...i->...", a, b)


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclasses.dataclass
class Material:
    """A texture ``[S, S, 3]`` wrapped over the surface's (u, v) millimetres at ``texel_mm`` per texel."""

    texture: np.ndarray
    texel_mm: float
    name: str = ""

    def albedo(self, uv: np.ndarray) -> np.ndarray:
        return sample_texture(self.texture, uv[:, 0] / self.texel_mm, uv[:, 1] / self.texel_mm)


class Shape:
    """Analytic surface: ``intersect(o, d) -> t`` (``inf`` on a miss, rays ``o + t·d``),
    ``surface(p) -> (outward normal [N, 3], uv [N, 2] in mm)``, ``sample(rng, density) -> (points, normals)``."""

    material: Material

    def describe(self) -> dict:
        d = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in vars(self).items() if k != "material"}
        return {"type": type(self).__name__, **d, "texture": self.material.name, "texel_mm": self.material.texel_mm}


class Rect(Shape):
    """Rectangle: centre, in-plane unit axes ``a1``, ``a2``, half extents ``e1``, ``e2``; normal ``a1 × a2``."""

    def __init__(self, center, a1, a2, e1, e2, material):
        self.center, self.a1, self.a2 = np.asarray(center, float), _unit(a1), _unit(a2)
        self.e1, self.e2, self.material = float(e1), float(e2), material
        self.normal = np.cross(self.a1, self.a2)

    def intersect(self, o, d):
        denom = d @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = _dot(self.center - o, self.normal) / denom
        p = o + t[:, None] * d
        s1, s2 = (p - self.center) @ self.a1, (p - self.center) @ self.a2
        ok = (np.abs(denom) > 1e-12) & (t > EPS) & (np.abs(s1) <= self.e1) & (np.abs(s2) <= self.e2)
        return np.where(ok, t, np.inf)

    def surface(self, p):
        q = p - self.center
        uv = np.stack([q @ self.a1 + self.e1, q @ self.a2 + self.e2], 1)
        return np.broadcast_to(self.normal, p.shape).copy(), uv

    def area(self):
        return 4 * self.e1 * self.e2

    def bounds(self):
        return self.center, math.hypot(self.e1, self.e2) * (1 + 1e-6)

    def sample(self, rng, density):
        n = rng.poisson(density * self.area())
        s = rng.uniform(-1, 1, (n, 2)) * [self.e1, self.e2]
        return self.center + s[:, :1] * self.a1 + s[:, 1:] * self.a2, np.tile(self.normal, (n, 1))


class Sphere(Shape):
    def __init__(self, center, radius, material):
        self.center, self.radius, self.material = np.asarray(center, float), float(radius), material

    def intersect(self, o, d):
        oc = o - self.center
        a = _dot(d, d)
        b = _dot(oc, d)
        c = _dot(oc, oc) - self.radius**2
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0))
        t1, t2 = (-b - sq) / a, (-b + sq) / a
        t = np.where(t1 > EPS, t1, t2)
        return np.where((disc >= 0) & (t > EPS), t, np.inf)

    def bounds(self):
        return self.center, self.radius * (1 + 1e-6)

    def surface(self, p):
        n = (p - self.center) / self.radius
        uv = np.stack([np.arctan2(n[:, 1], n[:, 0]) * self.radius, np.arcsin(np.clip(n[:, 2], -1, 1)) * self.radius], 1)
        return n, uv + math.pi * self.radius

    def sample(self, rng, density):
        n = rng.poisson(density * 4 * math.pi * self.radius**2)
        nrm = _unit(rng.standard_normal((n, 3))) if n else np.zeros((0, 3))
        return self.center + self.radius * nrm, nrm


class Box(Shape):
    """Oriented box: centre, rotation (columns = box axes in world), half sizes."""

    def __init__(self, center, rotation, half, material):
        self.center, self.rotation = np.asarray(center, float), np.asarray(rotation, float)
        self.half, self.material = np.asarray(half, float), material

    def intersect(self, o, d):
        lo = (o - self.center) @ self.rotation
        ld = d @ self.rotation
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / ld
            t1 = (-self.half - lo) * inv
            t2 = (self.half - lo) * inv
        t1 = np.nan_to_num(t1, nan=-np.inf)
        t2 = np.nan_to_num(t2, nan=np.inf)
        tmin = np.max(np.minimum(t1, t2), axis=-1)
        tmax = np.min(np.maximum(t1, t2), axis=-1)
        t = np.where(tmin > EPS, tmin, tmax)
        return np.where((tmax >= tmin) & (t > EPS), t, np.inf)

    def bounds(self):
        return self.center, float(np.linalg.norm(self.half)) * (1 + 1e-6)

    def surface(self, p):
        lp = (p - self.center) @ self.rotation
        axis = np.argmax(np.abs(lp) / self.half, axis=1)
        sign = np.sign(lp[np.arange(len(lp)), axis])
        n = self.rotation[:, axis].T * sign[:, None]
        others = np.array([[1, 2], [0, 2], [0, 1]])[axis]
        uv = np.take_along_axis(lp, others, 1) + self.half[others]
        return n, uv

    def sample(self, rng, density):
        pts, nrms = [], []
        for axis in range(3):
            j, k = [a for a in range(3) if a != axis]
            for sign in (-1.0, 1.0):
                n = rng.poisson(density * 4 * self.half[j] * self.half[k])
                lp = np.zeros((n, 3))
                lp[:, axis] = sign * self.half[axis]
                lp[:, j] = rng.uniform(-1, 1, n) * self.half[j]
                lp[:, k] = rng.uniform(-1, 1, n) * self.half[k]
                pts.append(self.center + lp @ self.rotation.T)
                nrms.append(np.tile(sign * self.rotation[:, axis], (n, 1)))
        return np.concatenate(pts), np.concatenate(nrms)


class Cylinder(Shape):
    """Capped cylinder from ``base`` along unit ``axis`` with ``radius`` and ``height``."""

    def __init__(self, base, axis, radius, height, material):
        self.base, self.axis = np.asarray(base, float), _unit(axis)
        self.radius, self.height, self.material = float(radius), float(height), material
        helper = np.array([1.0, 0, 0]) if abs(self.axis[0]) < 0.9 else np.array([0, 1.0, 0])
        self.e1 = _unit(np.cross(self.axis, helper))
        self.e2 = np.cross(self.axis, self.e1)
        self.frame = np.stack([self.e1, self.e2, self.axis], 1)

    def intersect(self, o, d):
        lo = (o - self.base) @ self.frame
        ld = d @ self.frame
        a = ld[:, 0] ** 2 + ld[:, 1] ** 2
        b = lo[..., 0] * ld[:, 0] + lo[..., 1] * ld[:, 1]
        c = lo[..., 0] ** 2 + lo[..., 1] ** 2 - self.radius**2
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0))
        best = np.full(len(ld), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for t in ((-b - sq) / a, (-b + sq) / a):
                z = lo[..., 2] + t * ld[:, 2]
                ok = (disc >= 0) & (a > 1e-12) & (t > EPS) & (z >= 0) & (z <= self.height)
                best = np.where(ok & (t < best), t, best)
            for zc in (0.0, self.height):
                t = (zc - lo[..., 2]) / ld[:, 2]
                x = lo[..., 0] + t * ld[:, 0]
                y = lo[..., 1] + t * ld[:, 1]
                ok = (np.abs(ld[:, 2]) > 1e-12) & (t > EPS) & (x * x + y * y <= self.radius**2)
                best = np.where(ok & (t < best), t, best)
        return best

    def bounds(self):
        return self.base + self.axis * self.height / 2, math.hypot(self.radius, self.height / 2) * (1 + 1e-6)

    def surface(self, p):
        lp = (p - self.base) @ self.frame
        rho = np.hypot(lp[:, 0], lp[:, 1])
        cap_dist = np.minimum(np.abs(lp[:, 2]), np.abs(lp[:, 2] - self.height))
        side = np.abs(rho - self.radius) < cap_dist
        top = lp[:, 2] > self.height / 2
        radial = (lp[:, :1] * self.e1 + lp[:, 1:2] * self.e2) / np.maximum(rho, 1e-12)[:, None]
        cap_n = np.where(top[:, None], self.axis, -self.axis)
        n = np.where(side[:, None], radial, cap_n)
        side_uv = np.stack([(np.arctan2(lp[:, 1], lp[:, 0]) + math.pi) * self.radius, lp[:, 2]], 1)
        cap_uv = lp[:, :2] + self.radius
        return n, np.where(side[:, None], side_uv, cap_uv)

    def sample(self, rng, density):
        n_side = rng.poisson(density * 2 * math.pi * self.radius * self.height)
        ang = rng.uniform(0, 2 * math.pi, n_side)
        z = rng.uniform(0, self.height, n_side)
        radial = np.cos(ang)[:, None] * self.e1 + np.sin(ang)[:, None] * self.e2
        pts = [self.base + self.radius * radial + z[:, None] * self.axis]
        nrms = [radial]
        for zc, nrm in ((0.0, -self.axis), (self.height, self.axis)):
            n = rng.poisson(density * math.pi * self.radius**2)
            r = self.radius * np.sqrt(rng.uniform(0, 1, n))
            a = rng.uniform(0, 2 * math.pi, n)
            pts.append(self.base + zc * self.axis + (r * np.cos(a))[:, None] * self.e1 + (r * np.sin(a))[:, None] * self.e2)
            nrms.append(np.tile(nrm, (n, 1)))
        return np.concatenate(pts), np.concatenate(nrms)


@dataclasses.dataclass
class Light:
    direction: np.ndarray  # unit vector towards the light
    ambient: float = 0.35
    diffuse: float = 0.75


@dataclasses.dataclass
class Scene:
    shapes: list
    light: Light
    sky: np.ndarray  # environment texture [S, S, 3]
    center: np.ndarray  # look-at target
    extent: float
    seed: int = 0
    kind: str = "mixed"

    def describe(self) -> dict:
        return {
            "seed": self.seed, "kind": self.kind, "extent": self.extent, "center": self.center.tolist(),
            "light": {"direction": self.light.direction.tolist(), "ambient": self.light.ambient, "diffuse": self.light.diffuse},
            "shapes": [s.describe() for s in self.shapes],
        }


def _rot_z(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def random_scene(seed: int = 0, kind: str = "mixed", extent: float = 150.0, num_objects: int | None = None) -> Scene:
    """A random scene. ``kind``: ``"mixed"`` (every texture family) or ``"repetitive"`` (clean periodic
    stripes / checkers / dots with short periods on most surfaces — deliberately ambiguous matching)."""
    if kind not in ("mixed", "repetitive"):
        raise ValueError(f"kind must be 'mixed' or 'repetitive', got {kind!r}")
    rng = np.random.default_rng(seed)
    repetitive = kind == "repetitive"

    def material():
        if repetitive and rng.uniform() < 0.8:
            name = str(rng.choice(sorted(PATTERNS)))
        else:
            name = str(rng.choice(sorted(TEXTURES)))
        tex = make_texture(name, rng, 256, repetitive=repetitive)
        return Material(tex, float(rng.uniform(0.35, 0.9)), name)

    shapes = [Rect([0, 0, 0], [1, 0, 0], [0, 1, 0], extent * 1.4, extent * 1.4, material())]
    n = int(rng.integers(4, 8)) if num_objects is None else num_objects
    kinds = ["box", "sphere", "cylinder", "panel"]
    for i in range(n):
        k = kinds[i % 4] if i < 4 else str(rng.choice(kinds))
        r = extent * 0.65 * math.sqrt(rng.uniform(0.05, 1))
        phi = rng.uniform(0, 2 * math.pi)
        x, y = r * math.cos(phi), r * math.sin(phi)
        s = extent * rng.uniform(0.25, 0.5)
        mat = material()
        if k == "box":
            half = s * rng.uniform(0.3, 0.6, 3)
            shapes.append(Box([x, y, half[2]], _rot_z(rng.uniform(0, math.pi)), half, mat))
        elif k == "sphere":
            rad = s * rng.uniform(0.35, 0.55)
            shapes.append(Sphere([x, y, rad + (s * rng.uniform(0, 0.4) if rng.uniform() < 0.3 else 0)], rad, mat))
        elif k == "cylinder":
            shapes.append(Cylinder([x, y, 0], [0, 0, 1], s * rng.uniform(0.25, 0.45), s * rng.uniform(0.8, 1.6), mat))
        else:
            yaw, tilt = rng.uniform(0, math.pi), rng.uniform(-0.3, 0.3)
            a1 = np.array([math.cos(yaw), math.sin(yaw), 0])
            a2 = _unit(np.array([0, 0, 1.0]) + tilt * np.cross(a1, [0, 0, 1]))
            e1, e2 = s * rng.uniform(0.5, 0.9), s * rng.uniform(0.4, 0.7)
            shapes.append(Rect(np.array([x, y, 0]) + a2 * e2, a1, a2, e1, e2, mat))
    az, el = rng.uniform(0, 2 * math.pi), rng.uniform(math.radians(35), math.radians(70))
    light = Light(np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)]))
    sky = make_texture("noise", rng, 128) * 0.6 + 0.3
    return Scene(shapes, light, sky, np.array([0, 0, extent * 0.2]), extent, seed, kind)


def look_at(center, target, width, height, fov_deg, roll_deg: float = 0.0) -> Camera:
    """A camera at ``center`` looking at ``target`` with world +z up (image y down), horizontal FOV,
    turned by ``roll_deg`` about its optical axis."""
    c = np.asarray(center, float)
    f = _unit(np.asarray(target, float) - c)
    right = np.cross(f, [0, 0, 1.0])
    if np.linalg.norm(right) < 1e-9:
        right = np.array([1.0, 0, 0])
    right = _unit(right)
    down = np.cross(f, right)
    if roll_deg:
        r = math.radians(roll_deg)
        right, down = math.cos(r) * right + math.sin(r) * down, -math.sin(r) * right + math.cos(r) * down
    rot = np.stack([right, down, f])
    ext = np.eye(4)
    ext[:3, :3], ext[:3, 3] = rot, -rot @ c
    fx = (width / 2) / math.tan(math.radians(fov_deg) / 2)
    k = np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1.0]])
    return Camera(k, ext)


def ring_cameras(num, width, height, target, radius=450.0, elevation_deg=35.0, arc_deg=150.0, fov_deg=50.0, start_deg=-90.0,
                 roll_deg=0.0):
    """``num`` cameras evenly spread over an arc (full circle when ``arc_deg >= 360``)."""
    step = arc_deg / num if arc_deg >= 360 else arc_deg / max(num - 1, 1)
    el = math.radians(elevation_deg)
    cams = []
    for i in range(num):
        az = math.radians(start_deg - arc_deg / 2 + i * step) if arc_deg < 360 else math.radians(start_deg + i * step)
        c = np.asarray(target) + radius * np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        cams.append(look_at(c, target, width, height, fov_deg, roll_deg))
    return cams


def hemisphere_cameras(num, width, height, target, radius=450.0, min_el=20.0, max_el=70.0, fov_deg=50.0, start_deg=0.0,
                       roll_deg=0.0):
    """``num`` cameras on a Fibonacci spiral over the band of elevations ``[min_el, max_el]``."""
    golden = math.pi * (3 - math.sqrt(5))
    lo, hi = math.sin(math.radians(min_el)), math.sin(math.radians(max_el))
    cams = []
    for i in range(num):
        z = lo + (hi - lo) * (i + 0.5) / num
        az = i * golden + math.radians(start_deg)
        rxy = math.sqrt(1 - z * z)
        c = np.asarray(target) + radius * np.array([rxy * math.cos(az), rxy * math.sin(az), z])
        cams.append(look_at(c, target, width, height, fov_deg, roll_deg))
    return cams


def pixel_rays(cam: Camera, width: int, height: int, offset=(0.0, 0.0)):
    """World ray directions ``[H·W, 3]`` scaled so that ``t`` equals the camera z-depth."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    pix = np.stack([xs.ravel() + offset[0], ys.ravel() + offset[1], np.ones(width * height)], 1)
    d_cam = pix @ np.ascontiguousarray(np.linalg.inv(cam.intrinsics).T)
    return d_cam @ cam.rotation  # Rᵀ·d for every row


def cast(scene: Scene, o, d):
    """First hit: ``(t [R], shape index [R], -1 for a miss)``."""
    best = np.full(len(d), np.inf)
    idx = np.full(len(d), -1)
    o = np.broadcast_to(o, d.shape)
    a = _dot(d, d)
    for k, shape in enumerate(scene.shapes):
        c, r = shape.bounds()
        # cull rays that miss the bounding sphere (the objects cover a small part of each image)
        oc = o - c
        b = _dot(oc, d)
        oc2 = _dot(oc, oc)
        near = (b * b - a * (oc2 - r * r) >= 0) & ((b <= 0) | (oc2 <= r * r))
        sel = np.flatnonzero(near)
        if len(sel) == 0:
            continue
        t = shape.intersect(o[sel], d[sel])
        closer = t < best[sel]
        best[sel[closer]] = t[closer]
        idx[sel[closer]] = k
    return best, idx


def _shade(scene: Scene, o, d, t, idx, light: Light, shadows: bool):
    col = np.zeros((len(d), 3), np.float32)
    hit = idx >= 0
    p = o + t[:, None] * d
    for k, shape in enumerate(scene.shapes):
        sel = idx == k
        if not sel.any():
            continue
        n, uv = shape.surface(p[sel])
        n = np.where((_dot(n, d[sel]) > 0)[:, None], -n, n)  # face the viewer
        lam = np.maximum(n @ light.direction, 0)
        if shadows:
            ps = p[sel] + n * 1e-3 * scene.extent
            ts, _ = cast(scene, ps, np.broadcast_to(light.direction, ps.shape))
            lam = np.where(np.isfinite(ts), 0.0, lam)
        col[sel] = shape.material.albedo(uv) * (light.ambient + light.diffuse * lam)[:, None]
    miss = ~hit
    if miss.any():
        du = _unit(d[miss])
        az = (np.arctan2(du[:, 1], du[:, 0]) / (2 * math.pi) + 0.5) * scene.sky.shape[0] * 3
        el = (np.arcsin(np.clip(du[:, 2], -1, 1)) / math.pi + 0.5) * scene.sky.shape[0] * 2
        col[miss] = sample_texture(scene.sky, az, el)
    return col


def render(scene: Scene, cam: Camera, width: int, height: int, light: Light | None = None, shadows: bool = True, supersample: int = 1):
    """Render one view → dict with ``image`` ``[H, W, 3]`` float32 (before per-view gain/noise),
    ``depth`` ``[H, W]`` float32 (0 = background), ``mask`` ``[H, W]`` bool, ``shape_id`` ``[H, W]`` int."""
    light = light or scene.light
    o = cam.center
    d = pixel_rays(cam, width, height)
    t, idx = cast(scene, o, d)
    if supersample <= 1:
        col = _shade(scene, o, d, t, idx, light, shadows)
    else:
        col = np.zeros((width * height, 3), np.float32)
        for i in range(supersample):
            for j in range(supersample):
                off = ((i + 0.5) / supersample - 0.5, (j + 0.5) / supersample - 0.5)
                ds = pixel_rays(cam, width, height, off)
                ts, ids = cast(scene, o, ds)
                col += _shade(scene, o, ds, ts, ids, light, shadows)
        col /= supersample**2
    hit = idx >= 0
    depth = np.where(hit, t, 0).astype(np.float32)
    return {
        "image": col.reshape(height, width, 3),
        "depth": depth.reshape(height, width),
        "mask": hit.reshape(height, width),
        "shape_id": idx.reshape(height, width),
    }


def photometric(image: np.ndarray, seed: int, view: int, noise: float = 0.01) -> np.ndarray:
    """Per-view brightness change (gain 0.75-1.25, offset ±0.04, slight per-channel tint) + noise."""
    rng = np.random.default_rng([seed, view, 7])
    gain = rng.uniform(0.75, 1.25) * rng.uniform(0.95, 1.05, 3)
    offset = rng.uniform(-0.04, 0.04)
    out = image * gain + offset + rng.normal(0, noise, image.shape)
    return np.clip(out, 0, 1).astype(np.float32)


def surface_samples(scene: Scene, density: float, seed: int):
    """Points ``[P, 3]``, normals and albedo colours ``[P, 3]`` sampled uniformly by area."""
    rng = np.random.default_rng([seed, 99])
    pts, nrms, cols = [], [], []
    for shape in scene.shapes:
        p, n = shape.sample(rng, density)
        if len(p) == 0:
            continue
        _, uv = shape.surface(p)
        pts.append(p)
        nrms.append(n)
        cols.append(shape.material.albedo(uv))
    return np.concatenate(pts), np.concatenate(nrms), np.concatenate(cols)


def visibility(scene: Scene, points, normals, cams, sizes) -> np.ndarray:
    """``[V, P]`` bool: the point's surface is not seen edge-on from camera v, the point projects
    inside its ``(W, H)`` image, and the ray from the camera centre to it hits nothing before it
    (exact, by ray casting). Either side of a surface counts, as the renderer draws both: a closed
    shape hides its far side by the ray cast, a standing panel seen from behind is seen."""
    vis = np.zeros((len(cams), len(points)), bool)
    for v, (cam, (w, h)) in enumerate(zip(cams, sizes)):
        facing = _dot(normals, cam.center - points) != 0
        uv, z = cam.project(points)
        cand = np.flatnonzero(facing & (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5))
        t, _ = cast(scene, cam.center, points[cand] - cam.center)  # t = 1 at the point itself
        vis[v, cand[t > 1 - 1e-6]] = True
    return vis


def depth_range(depths) -> tuple[float, float]:
    vals = np.concatenate([d[d > 0] for d in depths])
    return float(vals.min() * 0.95), float(vals.max() * 1.05)


@dataclasses.dataclass(frozen=True)
class Rig:
    """Where a scene's cameras stand: ``cameras`` ``"ring"`` (an arc of ``arc`` degrees centred on
    azimuth ``start`` at one ``elevation``) or ``"hemisphere"`` (a band of elevations ``elevation``
    ± 15°, spiral starting at ``start``), all at ``radius`` mm from the scene centre moved by
    ``target_offset`` mm, looking at it with horizontal ``fov`` and ``roll`` degrees about the axis.
    The defaults are the fixed rig of ``costformer render``."""

    cameras: str = "ring"
    radius: float = 450.0
    elevation: float = 35.0
    fov: float = 50.0
    arc: float = 150.0
    start: float = -90.0
    roll: float = 0.0
    target_offset: tuple = (0.0, 0.0, 0.0)

    def make(self, num: int, width: int, height: int, scene: Scene) -> list[Camera]:
        target = np.asarray(scene.center, float) + np.asarray(self.target_offset, float)
        if self.cameras == "ring":
            return ring_cameras(num, width, height, target, self.radius, self.elevation, self.arc, self.fov,
                                self.start, self.roll)
        if self.cameras == "hemisphere":
            lo, hi = max(self.elevation - 15, 5.0), min(self.elevation + 15, 85.0)
            return hemisphere_cameras(num, width, height, target, self.radius, lo, hi, self.fov, self.start, self.roll)
        raise ValueError(f"cameras must be 'ring' or 'hemisphere', got {self.cameras!r}")

    def describe(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def random_rig(seed: int) -> Rig:
    """A rig drawn from ``seed`` (its own random stream, so the scene of the same seed is unchanged).

    Decision: training on one fixed rig lets a network learn depth from pixel position alone (the
    ground plane is always at the same depth in the same place of the image), so the training and
    held-out scenes draw distance (330–620 mm), elevation (20–60°), field of view (40–62°), arc
    (100–180°), azimuth, roll (±12°) and a shifted look-at point (±25 mm) per scene; a quarter of
    them are hemisphere bands."""
    rng = np.random.default_rng([int(seed), 7])
    return Rig(
        cameras="hemisphere" if rng.uniform() < 0.25 else "ring",
        radius=float(rng.uniform(330, 620)), elevation=float(rng.uniform(20, 60)), fov=float(rng.uniform(40, 62)),
        arc=float(rng.uniform(100, 180)), start=float(rng.uniform(0, 360)), roll=float(rng.uniform(-12, 12)),
        target_offset=tuple(float(x) for x in rng.uniform(-25, 25, 3)),
    )


def _rig(rig, seed, cameras, radius, elevation, fov) -> Rig:
    if rig is None:
        return Rig(cameras, radius, elevation, fov)
    if isinstance(rig, Rig):
        return rig
    if rig == "random":
        return random_rig(seed)
    if rig == "fixed":
        return Rig(cameras, radius, elevation, fov)
    raise ValueError(f"rig must be 'fixed', 'random' or a Rig, got {rig!r}")


def write_scene(
    out_dir, seed: int = 0, num_views: int = 10, width: int = 640, height: int = 512, kind: str = "mixed",
    cameras: str = "ring", image_ext: str = "png", gt_density: float = 1.0, num_src: int = 10,
    radius: float = 450.0, elevation: float = 35.0, fov: float = 50.0, supersample: int = 1, shadows: bool = True,
    rig=None,
) -> dict:
    """Render a scene into the evaluation layout (module doc). Returns a summary dict (also ``scene.json``).

    ``gt_points.ply`` holds surface samples (``gt_density`` per mm²) seen by at least one view, with
    normals, albedo colour and ``views`` = how many views see each point. ``rig``: ``None`` /
    ``"fixed"`` (the rig of ``cameras``, ``radius``, ``elevation``, ``fov``), ``"random"``
    (:func:`random_rig` of ``seed``) or a :class:`Rig`.
    """
    out_dir = os.fspath(out_dir)
    scene = random_scene(seed, kind)
    rig = _rig(rig, seed, cameras, radius, elevation, fov)
    cams = rig.make(num_views, width, height, scene)
    renders = [render(scene, cam, width, height, shadows=shadows, supersample=supersample) for cam in cams]
    dmin, dmax = depth_range([r["depth"] for r in renders])
    pts, nrms, cols = surface_samples(scene, gt_density, seed)
    vis = visibility(scene, pts, nrms, cams, [(width, height)] * len(cams))
    pairs = select_views(pair_scores(np.array([c.center for c in cams]), pts, vis), num_src)
    for v, (cam, r) in enumerate(zip(cams, renders)):
        cam = dataclasses.replace(cam, depth_min=dmin, depth_max=dmax, depth_num=NUM_DEPTH, depth_interval=(dmax - dmin) / (NUM_DEPTH - 1))
        write_image(os.path.join(out_dir, "images", f"{v:08d}.{image_ext}"), photometric(r["image"], seed, v))
        write_cam(os.path.join(out_dir, "cams", f"{v:08d}_cam.txt"), cam)
        write_pfm(os.path.join(out_dir, "depths", f"{v:08d}.pfm"), r["depth"])
        write_image(os.path.join(out_dir, "masks", f"{v:08d}.png"), r["mask"].astype(np.uint8) * 255)
    write_pair(os.path.join(out_dir, "pair.txt"), pairs, num_views)
    seen = vis.sum(0)
    keep = seen > 0
    from ..eval.ply import write_ply

    write_ply(os.path.join(out_dir, "gt_points.ply"), pts[keep], colors=cols[keep], normals=nrms[keep], views=seen[keep].astype(np.uint8))
    summary = {
        "layout": "eval", "seed": seed, "num_views": num_views, "width": width, "height": height, "cameras": rig.cameras,
        "rig": rig.describe(),
        "depth_min": dmin, "depth_max": dmax, "depth_num": NUM_DEPTH, "gt_points": int(keep.sum()), "gt_density": gt_density,
        "generator": GENERATOR_VERSION,
        "scene": scene.describe(),
    }
    write_text(os.path.join(out_dir, "scene.json"), json.dumps(summary, indent=1))
    return summary


def dtu_lights(scene: Scene) -> list[Light]:
    """Seven lighting conditions (DTU has 7): the light swings around and dims/brightens."""
    base = scene.light.direction
    az0 = math.atan2(base[1], base[0])
    out = []
    for i in range(7):
        az, el = az0 + (i - 3) * 0.5, math.radians(30 + 6 * i)
        out.append(Light(np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)]),
                         ambient=0.25 + 0.03 * i, diffuse=0.55 + 0.06 * i))
    return out


def write_dtu_train(
    root, scans=(1, 2), num_views: int = 8, width: int = 640, height: int = 512, seed: int = 0, kind: str = "mixed",
    cameras: str = "ring", num_src: int = 10, radius: float = 450.0, elevation: float = 35.0, fov: float = 50.0,
    rig=None,
) -> dict:
    """Render scans into the DTU training layout (:mod:`costformer.data.dtu`): shared cams for an image
    of ``width/4 x height/4`` with the 2-field ``MIN INTERVAL`` line (192 hypotheses), 7 lights per view,
    depth maps at a quarter of the image size rendered with the quarter camera (the MVSNet convention),
    ``depth_visual`` masks. ``width`` and ``height`` must be multiples of 4. ``rig`` as in
    :func:`write_scene` (one rig for every scan, as DTU has; ``"random"`` draws it from ``seed``)."""
    if width % 4 or height % 4:
        raise ValueError("width and height must be multiples of 4")
    root = os.fspath(root)
    scenes = {scan: random_scene(seed * 1000 + scan, kind) for scan in scans}
    first = scenes[scans[0]]
    cams = _rig(rig, seed, cameras, radius, elevation, fov).make(num_views, width, height, first)
    quarter = [c.scaled(0.25) for c in cams]
    depths = {scan: [render(sc, q, width // 4, height // 4, shadows=False)["depth"] for q in quarter] for scan, sc in scenes.items()}
    dmin, dmax = depth_range([d for ds in depths.values() for d in ds])
    interval = (dmax - dmin) / (NUM_DEPTH - 1)
    scores = 0
    for scan, sc in scenes.items():
        pts, nrms, _ = surface_samples(sc, 0.05, seed)
        vis = visibility(sc, pts, nrms, quarter, [(width // 4, height // 4)] * len(quarter))
        scores = scores + pair_scores(np.array([c.center for c in cams]), pts, vis)
    write_pair(os.path.join(root, "Cameras", "pair.txt"), select_views(scores, num_src), num_views)
    for v, q in enumerate(quarter):
        q = dataclasses.replace(q, depth_min=dmin, depth_interval=interval, depth_num=NUM_DEPTH, depth_max=dmax)
        write_cam_mvsnet_short(os.path.join(root, "Cameras", "train", f"{v:08d}_cam.txt"), q)
    for scan, sc in scenes.items():
        for v, cam in enumerate(cams):
            for li, light in enumerate(dtu_lights(sc)):
                img = photometric(render(sc, cam, width, height, light=light)["image"], seed * 1000 + scan, v * 7 + li)
                write_image(os.path.join(root, "Rectified", f"scan{scan}_train", f"rect_{v + 1:03d}_{li}_r5000.png"), img)
            d = depths[scan][v]
            write_pfm(os.path.join(root, "Depths", f"scan{scan}_train", f"depth_map_{v:04d}.pfm"), d)
            write_image(os.path.join(root, "Depths", f"scan{scan}_train", f"depth_visual_{v:04d}.png"), (d > 0).astype(np.uint8) * 255)
    return {"layout": "dtu-train", "scans": list(scans), "depth_min": dmin, "depth_interval": interval, "num_views": num_views}


# ----------------------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="output folder (a scene folder, or the DTU root with --layout dtu-train)")
    p.add_argument("--seed", type=int, default=0, help="random seed: same seed, same scene, same files (default 0)")
    p.add_argument("--views", type=int, default=10, help="number of cameras (default 10)")
    p.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    p.add_argument("--height", type=int, default=512, help="image height in pixels (default 512)")
    p.add_argument("--kind", choices=["mixed", "repetitive"], default="mixed",
                   help="'mixed' textures or deliberately 'repetitive' periodic patterns (default mixed)")
    p.add_argument("--cameras", choices=["ring", "hemisphere"], default="ring",
                   help="camera placement: an arc at one elevation, or a hemisphere band (default ring)")
    p.add_argument("--radius", type=float, default=450.0, help="camera distance to the scene centre in mm (default 450)")
    p.add_argument("--elevation", type=float, default=35.0, help="ring elevation in degrees (default 35)")
    p.add_argument("--fov", type=float, default=50.0, help="horizontal field of view in degrees (default 50)")
    p.add_argument("--rig", choices=["fixed", "random"], default="fixed",
                   help="'fixed': the rig of --cameras/--radius/--elevation/--fov; 'random': distance, elevation, "
                        "field of view, arc, roll and look-at point drawn from --seed (as the training scenes; default fixed)")
    p.add_argument("--layout", choices=["eval", "dtu-train"], default="eval",
                   help="'eval': scene/{images,cams,pair.txt,depths,masks,gt_points.ply}; 'dtu-train': the DTU training layout")
    p.add_argument("--scans", type=int, nargs="+", default=[1, 2], help="scan numbers for --layout dtu-train (default 1 2)")
    p.add_argument("--image-format", choices=["png", "jpg"], default="png", help="image file type for --layout eval (default png)")
    p.add_argument("--gt-density", type=float, default=1.0, help="ground-truth surface samples per mm² (default 1)")
    p.add_argument("--num-src", type=int, default=10, help="source views listed per view in pair.txt (default 10)")
    p.add_argument("--supersample", type=int, default=1, help="colour rays per pixel side (anti-aliasing; default 1)")
    p.add_argument("--no-shadows", action="store_true", help="disable cast shadows")


def run(args) -> int:
    import time

    t0 = time.time()
    common = dict(seed=args.seed, num_views=args.views, width=args.width, height=args.height, kind=args.kind,
                  cameras=args.cameras, num_src=args.num_src, radius=args.radius, elevation=args.elevation, fov=args.fov,
                  rig=args.rig)
    if args.layout == "eval":
        s = write_scene(args.out, image_ext=args.image_format, gt_density=args.gt_density, supersample=args.supersample,
                        shadows=not args.no_shadows, **common)
        print(f"rendered {args.views} views {args.width}x{args.height} to {args.out} "
              f"(depth {s['depth_min']:.1f}-{s['depth_max']:.1f} mm, {s['gt_points']} GT points) in {time.time() - t0:.1f} s")
    else:
        write_dtu_train(args.out, scans=tuple(args.scans), **common)
        print(f"rendered DTU training layout, scans {args.scans}, {args.views} views x 7 lights to {args.out} in {time.time() - t0:.1f} s")
    return 0
