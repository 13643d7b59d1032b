"""``costformer evaluate``: depth-map metrics and point-cloud metrics, as a table and as JSON.

Depth: every ``DEPTH_DIR/%08d.pfm`` with a ground truth ``GT_DEPTH_DIR/%08d.pfm`` (default
``SCENE/depths``, masks ``SCENE/masks`` when present); an estimate at another resolution is resized
to the ground truth's with nearest neighbour; EPE / e1 / e3 use each view's depth interval from its
``cam.txt``. Points: ``--ply`` against ``--gt-ply`` with the DTU protocol (optionally the official
``ObsMask*.mat`` / ``Plane*.mat``) or precision / recall / F-score at ``--tau``.
See :mod:`costformer.eval.metrics` for the definitions.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import cv2
import numpy as np

from ..data.camera import read_cam
from ..data.errors import FormatError
from ..data.images import read_mask
from ..data.io import write_text
from ..data.pfm import read_depth
from ..data.sample import depth_interval
from .metrics import DepthMetrics, dtu_metrics, fscore, load_obs_mask, load_plane
from .ply import read_ply


def evaluate_depths(est_dir, gt_dir, mask_dir=None, cams_dir=None, convention="mvsnet", thresholds=(1.0, 2.0, 4.0)) -> dict:
    """Pooled depth metrics over the views present in both folders."""
    if not os.path.isdir(est_dir):
        raise FormatError(est_dir, "depth folder not found")
    names = sorted(f for f in os.listdir(est_dir) if f.endswith(".pfm") and os.path.isfile(os.path.join(gt_dir, f)))
    if not names:
        raise FormatError(gt_dir, f"no ground-truth depth map matches a .pfm of {est_dir}")
    acc = DepthMetrics(thresholds)
    for name in names:
        gt = read_depth(os.path.join(gt_dir, name))
        est = read_depth(os.path.join(est_dir, name), allow_negative=True)
        if est.shape != gt.shape:
            est = cv2.resize(est, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST)
        mask = None
        stem = os.path.splitext(name)[0]
        if mask_dir and os.path.isfile(os.path.join(mask_dir, stem + ".png")):
            mask = read_mask(os.path.join(mask_dir, stem + ".png"))
        interval = None
        if cams_dir and os.path.isfile(os.path.join(cams_dir, stem + "_cam.txt")):
            interval = depth_interval(read_cam(os.path.join(cams_dir, stem + "_cam.txt"), convention))
        acc.update(est, gt, mask, interval)
    out = acc.result()
    out["views"] = len(names)
    return out


def _xyz(path, min_views=None):
    v = read_ply(path)
    for c in "xyz":
        if c not in v:
            raise FormatError(path, f"vertex element lacks the property {c!r}")
    pts = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    if min_views:
        if "views" not in v:
            raise FormatError(path, "--gt-min-views needs a 'views' vertex property (written by costformer render)")
        pts = pts[v["views"] >= min_views]
    return pts


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", help="scene folder: supplies default depths/, masks/, cams/ and gt_points.ply")
    p.add_argument("--depth-dir", help="estimated depth maps (%%08d.pfm) to score against the ground truth")
    p.add_argument("--gt-depth-dir", help="ground-truth depth maps (default SCENE/depths)")
    p.add_argument("--mask-dir", help="ground-truth masks %%08d.png (default SCENE/masks when present)")
    p.add_argument("--cams-dir", help="cameras for the depth intervals of EPE/e1/e3 (default SCENE/cams)")
    p.add_argument("--convention", choices=["mvsnet", "min_max"], default="mvsnet",
                   help="cam.txt depth-line convention for the intervals (default mvsnet)")
    p.add_argument("--thresholds", type=float, nargs="+", default=[1.0, 2.0, 4.0],
                   help="absolute depth-error thresholds for the 'within' percentages (default 1 2 4, scene units)")
    p.add_argument("--ply", help="reconstructed point cloud to score (e.g. the output of fuse)")
    p.add_argument("--gt-ply", help="ground-truth point cloud (default SCENE/gt_points.ply; DTU: stlNNN_total.ply)")
    p.add_argument("--gt-min-views", type=int,
                   help="keep only ground-truth points seen by at least this many views (needs the 'views' property)")
    p.add_argument("--protocol", choices=["dtu", "fscore"], default="dtu",
                   help="dtu: accuracy / completeness / overall; fscore: precision / recall / F at --tau (default dtu)")
    p.add_argument("--obs-mask", help="DTU ObsMask{scan}_10.mat (accuracy only inside the observation mask)")
    p.add_argument("--plane", help="DTU Plane{scan}.mat (completeness only above the plane)")
    p.add_argument("--downsample", type=float, default=0.2, help="DTU: minimum point spacing after reduction (default 0.2)")
    p.add_argument("--max-dist", type=float, default=20.0, help="DTU: outlier distance cut (default 20)")
    p.add_argument("--seed", type=int, default=0, help="DTU: seed of the reduction's random order (default 0)")
    p.add_argument("--tau", type=float, nargs="+", default=[1.0], help="fscore: distance thresholds (default 1)")
    p.add_argument("--voxel", type=float, help="fscore: voxel-downsample both clouds first with this voxel size")
    p.add_argument("--json", help="also write the results to this JSON file")


def run(args) -> int:
    results: dict = {}
    scene = args.scene
    t0 = time.time()
    if args.depth_dir:
        gt_dir = args.gt_depth_dir or (scene and os.path.join(scene, "depths"))
        if not gt_dir:
            raise ValueError("--depth-dir needs --gt-depth-dir or --scene")
        mask_dir = args.mask_dir or (scene and os.path.join(scene, "masks"))
        cams_dir = args.cams_dir or (scene and os.path.join(scene, "cams"))
        results["depth"] = evaluate_depths(args.depth_dir, gt_dir, mask_dir, cams_dir, args.convention, args.thresholds)
    if args.ply:
        gt_ply = args.gt_ply or (scene and os.path.join(scene, "gt_points.ply"))
        if not gt_ply:
            raise ValueError("--ply needs --gt-ply or --scene")
        data, gt = _xyz(args.ply), _xyz(gt_ply, args.gt_min_views)
        if args.protocol == "dtu":
            obs = load_obs_mask(args.obs_mask) if args.obs_mask else None
            plane = load_plane(args.plane) if args.plane else None
            results["points"] = dtu_metrics(data, gt, obs, plane, args.downsample, args.max_dist, args.seed)
        else:
            results["points"] = [fscore(data, gt, t, args.voxel) for t in args.tau]
    if not results:
        raise ValueError("nothing to do: give --depth-dir and/or --ply")
    for section, res in results.items():
        rows = res if isinstance(res, list) else [res]
        for r in rows:
            print(f"[{section}]")
            for k, v in r.items():
                print(f"  {k:<26} {v:.4f}" if isinstance(v, float) else f"  {k:<26} {v}")
    print(f"({time.time() - t0:.1f} s)")
    if args.json:
        write_text(args.json, json.dumps(results, indent=1) + "\n")
    return 0
