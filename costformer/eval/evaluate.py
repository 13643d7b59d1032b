"""``costformer evaluate``: depth-map metrics and point-cloud metrics, as a table and as JSON.

Depth: every ``DEPTH_DIR/%08d.pfm`` with a ground truth ``GT_DEPTH_DIR/%08d.pfm`` (default
``SCENE/depths``, masks ``SCENE/masks`` when present); an estimate at another resolution is resized
to the ground truth's with nearest neighbour; EPE / e1 / e3 use each view's depth interval from its
``cam.txt`` (a view without one is left out of those three, with a warning). Points: ``--ply``
against ``--gt-ply`` with the DTU protocol (optionally the official ``ObsMask*.mat`` /
``Plane*.mat``) or precision / recall / F-score at ``--tau``.
See :mod:`costformer.eval.metrics` for the definitions.

Estimated depth maps may mark invalid pixels NaN, inf or negative (as many MVS methods do): they
count as no depth, and a warning says how many there were. A view with ground truth but no estimate
(or the reverse) is skipped with a warning naming it. A metric with nothing to average (an empty or
far-off cloud, no valid ground-truth pixel) is NaN with a warning; ``--json`` writes it as ``null`` (strict JSON).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
import warnings

import cv2
import numpy as np

from ..data.camera import read_cam
from ..data.errors import FormatError
from ..data.images import read_mask
from ..data.io import write_text
from ..data.pfm import read_depth, read_estimated_depth
from ..data.sample import depth_interval
from .metrics import DepthMetrics, dtu_metrics, fscore, load_obs_mask, load_plane
from .ply import read_ply


def evaluate_depths(est_dir, gt_dir, mask_dir=None, cams_dir=None, convention="mvsnet", thresholds=(1.0, 2.0, 4.0),
                    average: str = "pooled") -> dict:
    """Depth metrics over the views present in both folders (a view in only one is skipped with a
    warning; invalid estimated pixels, see the module doc, count as no depth).

    ``average``: ``"pooled"`` over every valid pixel of every view (each pixel weighs the same), or
    ``"per-view"``: each view's metrics, then their mean over the views with a valid pixel (each view
    weighs the same, as the MVSNet-family BlendedMVS / DTU depth validations average per image);
    ``pixels`` stays the pooled count and ``views_averaged`` says how many views the mean covers."""
    if average not in ("pooled", "per-view"):
        raise ValueError(f"average must be 'pooled' or 'per-view', got {average!r}")
    if not os.path.isdir(est_dir):
        raise FormatError(est_dir, "depth folder not found")
    estimated = {f for f in os.listdir(est_dir) if f.endswith(".pfm")}
    truth = {f for f in os.listdir(gt_dir) if f.endswith(".pfm")} if os.path.isdir(gt_dir) else set()
    names = sorted(estimated & truth)
    if not names:
        raise FormatError(gt_dir, f"no ground-truth depth map matches a .pfm of {est_dir}")
    for where, missing in ((est_dir, truth - estimated), (gt_dir, estimated - truth)):
        if missing:
            warnings.warn(f"{where} has no depth map for {len(missing)} of the views: {_list(missing)}; "
                          f"they are skipped", stacklevel=2)
    acc = DepthMetrics(thresholds)
    per_view: list[dict] = []
    invalid = 0
    no_interval: list[str] = []
    for name in names:
        gt = read_depth(os.path.join(gt_dir, name))
        est, n = read_estimated_depth(os.path.join(est_dir, name))
        invalid += n
        if est.shape != gt.shape:
            est = cv2.resize(est, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST)
        mask = None
        stem = os.path.splitext(name)[0]
        if mask_dir and os.path.isfile(os.path.join(mask_dir, stem + ".png")):
            mask = read_mask(os.path.join(mask_dir, stem + ".png"))
        interval = _view_interval(cams_dir, stem, convention)
        if interval is None:
            no_interval.append(name)
        acc.update(est, gt, mask, interval)
        if average == "per-view":
            per_view.append(DepthMetrics(thresholds).update(est, gt, mask, interval).result())
    out = acc.result()
    if average == "per-view":
        out.update(_mean_over_views(per_view))
    out["views"] = len(names)
    out["invalid_estimate_pixels"] = invalid
    if invalid:
        warnings.warn(f"{est_dir}: {invalid} estimated depth pixels were NaN, inf or negative; "
                      f"they count as no depth", stacklevel=2)
    if no_interval and len(no_interval) < len(names):
        out["interval_views"] = len(names) - len(no_interval)
        warnings.warn(f"{cams_dir}: no depth interval (cam.txt or its depth line) for {len(no_interval)} of the "
                      f"{len(names)} views: {_list(no_interval)}; EPE / e1 / e3 cover only the other views, "
                      f"the other metrics every view", stacklevel=2)
    if out["pixels"] == 0:
        warnings.warn(f"{gt_dir}: no valid ground-truth pixel (positive, finite and inside the mask) in any of the "
                      f"{len(names)} views; every depth metric is NaN (null in --json)", stacklevel=2)
    return out


def _mean_over_views(results: list[dict]) -> dict:
    """Each metric's mean over the views where it is defined (NaN where none is)."""
    out = {}
    for k in ("abs_error", "rmse", *[k for k in results[0] if k.startswith("within_")], "median_rel_error_%", "epe",
              "e1_%", "e3_%"):
        vals = [r[k] for r in results if k in r and math.isfinite(r[k])]
        if k in results[0] or vals:
            out[k] = float(np.mean(vals)) if vals else math.nan
    out["views_averaged"] = sum(r["pixels"] > 0 for r in results)
    return out


def _view_interval(cams_dir, stem: str, convention: str) -> float | None:
    """The depth interval of ``cams_dir/<stem>_cam.txt``, or None without that file or its depth line.
    A non-positive depth minimum is accepted (BlendedMVS has them): only the interval is used."""
    path = os.path.join(cams_dir, stem + "_cam.txt") if cams_dir else None
    if not path or not os.path.isfile(path):
        return None
    cam = read_cam(path, convention, require_depth=False, allow_nonpositive_min=True)
    if cam.depth_interval is None and (cam.depth_min is None or cam.depth_max is None):
        return None
    return depth_interval(cam)


def _list(names, n: int = 8) -> str:
    names = sorted(names)
    return ", ".join(names[:n]) + (f", ... ({len(names)} in all)" if len(names) > n else "")


def warn_empty_metrics(section: str, result: dict, source: str) -> None:
    """Warn about the NaN metrics of ``result`` (nothing to average), saying why."""
    bad = [k for k, v in result.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        counts = ", ".join(f"{k} {v}" for k, v in result.items() if isinstance(v, int) and not isinstance(v, bool))
        warnings.warn(f"[{section}] {', '.join(bad)} undefined (NaN, null in --json): nothing to average in {source} "
                      f"({counts}); an empty cloud, or one farther than --max-dist from the ground truth?", stacklevel=2)


def finite_or_none(x):
    """``x`` with every non-finite float replaced by ``None`` (for strict JSON)."""
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_none(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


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
                   help="cam.txt depth-line convention for the intervals: mvsnet (a 2-field line is MIN INTERVAL) "
                   "or min_max (MIN MAX) (default mvsnet)")
    p.add_argument("--thresholds", type=float, nargs="+", default=[1.0, 2.0, 4.0],
                   help="absolute depth-error thresholds for the 'within' percentages (default 1 2 4, scene units)")
    p.add_argument("--average", choices=["pooled", "per-view"], default="pooled",
                   help="depth metrics pooled over every valid pixel (default), or each view's then their mean over "
                   "the views (as MVSNet-family BlendedMVS / DTU depth validations report)")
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
        results["depth"] = evaluate_depths(args.depth_dir, gt_dir, mask_dir, cams_dir, args.convention, args.thresholds,
                                           args.average)
    if args.ply:
        gt_ply = args.gt_ply or (scene and os.path.join(scene, "gt_points.ply"))
        if not gt_ply:
            raise ValueError("--ply needs --gt-ply or --scene")
        data, gt = _xyz(args.ply), _xyz(gt_ply, args.gt_min_views)
        if len(data) == 0:
            warnings.warn(f"{args.ply} holds no point", stacklevel=1)
        if args.protocol == "dtu":
            obs = load_obs_mask(args.obs_mask) if args.obs_mask else None
            plane = load_plane(args.plane) if args.plane else None
            results["points"] = dtu_metrics(data, gt, obs, plane, args.downsample, args.max_dist, args.seed)
            warn_empty_metrics("points", results["points"], args.ply)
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
        write_text(args.json, json.dumps(finite_or_none(results), indent=1, allow_nan=False) + "\n")
    return 0
