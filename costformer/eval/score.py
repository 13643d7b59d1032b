"""A model's figures on one scene, as the CLI computes them: ``infer`` → ``fuse`` → ``evaluate``.

* :func:`score_scene`: a rendered scene folder (``images/``, ``cams/``, ``pair.txt``, ground-truth
  ``depths/``, ``masks/`` and ``gt_points.ply``): depth metrics against the ground-truth depth maps,
  the maps fused (geometric consistency, the DTU preset) and the cloud scored against the
  ground-truth cloud (DTU accuracy / completeness / overall and precision / recall / F-score at
  each ``tau``, in the scene's units: mm).
* :func:`score_motorcycle`: the Middlebury motorcycle pair (:mod:`costformer.data.motorcycle`): the
  share of ground-truth pixels within 1 / 2 / 5 % relative depth error and the median, the
  figures :data:`OFFICIAL_MOTORCYCLE` gives for the official PatchmatchNet.

``costformer demo`` and ``benchmarks/compare_models.py`` both score through these, so a figure in
the README and one in a comparison mean the same thing.
"""
from __future__ import annotations

import os
import time

# the official PatchmatchNet (its DTU weights) on the motorcycle pair, shared/reference/mvs-facts.md
OFFICIAL_MOTORCYCLE = {"within_1%_rel_%": 67.1, "within_2%_rel_%": 80.7, "within_5%_rel_%": 89.0, "median_rel_error_%": 0.61}


def score_scene(model, scene: str, device: str, num_views: int = 5, seed: int | None = 0, tau=(1.0, 2.0),
                ply: str | None = None, maps_dir: str | None = None, progress=None) -> dict:
    """Infer every view of ``scene`` into ``maps_dir/depth`` and ``maps_dir/confidence`` (default
    ``maps_dir`` = ``scene``; another folder lets several models score one scene), fuse them into
    ``ply`` (default ``maps_dir/fused.ply``) and score both; returns ``{"depth": …, "points": {"dtu":
    …, "fscore": [one per tau]}, "fusion": …, "seconds": {"infer", "fuse", "evaluate"}}`` (no points
    fused: ``points`` holds empty ``dtu`` and ``fscore``)."""
    from ..data import MVSSceneDataset
    from .evaluate import evaluate_depths
    from .fusion import FusionParams, fuse_scene
    from .infer import infer_scene
    from .metrics import dtu_metrics, fscore
    from .ply import read_points

    seconds = {}
    t = time.time()
    ds = MVSSceneDataset(scene, convention="mvsnet", num_views=num_views, load_depth=False)
    maps_dir = maps_dir or scene
    infer_scene(model, ds, maps_dir, device, progress=progress, seed=seed, per_scene=False)
    seconds["infer"] = time.time() - t

    t = time.time()
    ply = ply or os.path.join(maps_dir, "fused.ply")
    fused = fuse_scene(scene, os.path.join(maps_dir, "depth"), ply, FusionParams.preset("dtu"),
                       confidence_dir=os.path.join(maps_dir, "confidence"), device=device)
    seconds["fuse"] = time.time() - t

    t = time.time()
    depth = evaluate_depths(os.path.join(maps_dir, "depth"), os.path.join(scene, "depths"), os.path.join(scene, "masks"),
                            os.path.join(scene, "cams"))
    points, _ = read_points(ply)
    gt, _ = read_points(os.path.join(scene, "gt_points.ply"))
    pts = {"dtu": dtu_metrics(points, gt) if len(points) else {},
           "fscore": [fscore(points, gt, t_) for t_ in tau] if len(points) else []}
    seconds["evaluate"] = time.time() - t
    return {"depth": depth, "points": pts, "fusion": fused, "seconds": seconds}


def score_motorcycle(model, out: str, device: str, seed: int | None = 0) -> dict:
    """Write the motorcycle pair as a scene into ``out``, infer the left view's depth and score it
    against the ground truth; returns the depth figures (``within_1%_rel_%``, ``within_2%_rel_%``,
    ``within_5%_rel_%``, ``median_rel_error_%`` among them) and ``seconds`` (the inference's)."""
    from ..data import MVSSceneDataset
    from ..data.motorcycle import write_motorcycle_scene
    from .evaluate import evaluate_depths
    from .infer import infer_scene

    t = time.time()
    scene = write_motorcycle_scene(out)
    ds = MVSSceneDataset(scene, convention="mvsnet", num_views=2, load_depth=False, multiple=1)
    infer_scene(model, ds, scene, device, seed=seed)
    seconds = time.time() - t
    depth = evaluate_depths(os.path.join(scene, "depth"), os.path.join(scene, "depths"), os.path.join(scene, "masks"))
    return {**depth, "seconds": seconds}
