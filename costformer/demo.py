"""``costformer demo``: the whole pipeline on a synthetic scene no model has seen (``--real``: on real
photographs, the Middlebury motorcycle pair).

1. render a scene with exact ground truth (a seed outside every training range; repetitive
   textures by default — the ambiguity CostFormer is meant to resolve),
2. run the shipped weights (``costformer/weights/<model>.pt``) on every view → depth and
   confidence PFMs and colour-mapped PNGs,
3. fuse the depth maps into a coloured PLY (geometric consistency, DTU preset),
4. print depth metrics against the ground-truth depth maps and point-cloud metrics (DTU
   accuracy / completeness / overall, precision / recall / F-score) against the ground-truth
   cloud, and write them to ``OUT/results.json``.

``--real`` instead runs the weights on the calibrated motorcycle pair that scikit-image ships
(:mod:`costformer.data.motorcycle`; 741x500, 2 views, ground-truth depth of the left view) through
``infer`` and ``evaluate``, prints the share of ground-truth pixels within 1 / 2 / 5 % relative
depth error and the median error beside the official PatchmatchNet's (DTU weights: 67.1 / 80.7 /
89.0 %, 0.61 %), and writes ``OUT/motorcycle.png``: the left image, the depth, the ground truth
and the relative error, side by side.

A demo owns ``OUT/scene/``, ``OUT/fused.ply``, ``OUT/motorcycle/``, ``OUT/motorcycle.png`` and
``OUT/results.json`` and marks ``OUT`` with a ``.costformer-demo`` file: a later demo into the same ``OUT`` deletes those three first (so it never
scores a depth map or ground truth left by the first); anything else in ``OUT`` is left alone. An
``OUT`` holding any of them without the marker (nor the ``results.json`` of an older demo) is
refused rather than deleted.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import time

import numpy as np

from .eval.score import OFFICIAL_MOTORCYCLE

WEIGHTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "weights")
DEMO_SEED = 4_242_424  # far from the training (seed * 100003 + i) and held-out (900000 + i) seeds
MARKER = ".costformer-demo"  # in OUT: the demo wrote OUT's scene/, fused.ply and results.json
OUTPUTS = ("scene", "fused.ply", "motorcycle", "motorcycle.png", "results.json")
_RESULT_KEYS = {"checkpoint", "device", "scene", "depth", "points", "fusion", "seconds"}


def shipped_weights(model: str) -> str:
    """The shipped weights file of ``model``; ``ValueError`` (the CLI's error line) when there is none."""
    model = model.strip().lower()  # spelled as build_model and train --model read names
    path = os.path.join(WEIGHTS_DIR, f"{model}.pt")
    if not os.path.isfile(path):
        have = sorted(f[:-3] for f in os.listdir(WEIGHTS_DIR) if f.endswith(".pt")) if os.path.isdir(WEIGHTS_DIR) else []
        raise ValueError(f"no shipped weights for {model!r} at {path} (shipped: {', '.join(have) or 'none'}); "
                         f"pass --checkpoint, or train some with `costformer train`")
    return path


def _written_by_demo(out: str) -> bool:
    """``out`` holds a demo's outputs: its marker, or the ``results.json`` of a demo from before the marker."""
    if os.path.isfile(os.path.join(out, MARKER)):
        return True
    try:
        with open(os.path.join(out, "results.json"), encoding="utf-8") as f:
            result = json.load(f)
    except (OSError, ValueError):
        return False
    return isinstance(result, dict) and _RESULT_KEYS <= set(result)


def _empty_folder(path: str) -> bool:
    return os.path.isdir(path) and not os.path.islink(path) and not os.listdir(path)


def prepare_out(out: str) -> list[str]:
    """Make ``out`` ready for a demo (module doc): delete a previous demo's outputs, refuse anyone else's.
    Returns the names deleted."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out} is a file, not a folder")
    present = [n for n in OUTPUTS if os.path.lexists(os.path.join(out, n))]
    present = [n for n in present if not _empty_folder(os.path.join(out, n))]  # an empty folder holds nothing to score
    if present and not _written_by_demo(out):
        raise ValueError(f"--out {out} holds {', '.join(present)} but no {MARKER} file: not the output of a demo, so "
                         f"the demo neither deletes nor mixes into it; give another --out (or delete them)")
    for name in present:
        path = os.path.join(out, name)
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path)
        else:
            os.remove(path)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, MARKER), "w", encoding="utf-8") as f:
        f.write("written by costformer demo: its scene/, fused.ply and results.json are deleted by the next demo "
                "into this folder\n")
    return present


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="costformer-demo", help="output folder (default ./costformer-demo)")
    p.add_argument("--real", action="store_true",
                   help="run on the real Middlebury motorcycle pair (scikit-image's files) instead of a synthetic scene")
    p.add_argument("--model", default="costformer-patchmatchnet", help="which shipped weights to run (default costformer-patchmatchnet)")
    p.add_argument("--checkpoint", help="run this checkpoint instead of the shipped weights")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help=f"scene seed (default {DEMO_SEED}, never trained on)")
    p.add_argument("--kind", choices=["mixed", "repetitive"], default="repetitive", help="texture family (default repetitive)")
    p.add_argument("--views", type=int, default=8, help="cameras in the scene (default 8)")
    p.add_argument("--num-views", type=int, default=5, help="views per inference sample (default 5)")
    p.add_argument("--width", type=int, help="image width (default: the weights' training width, else 320)")
    p.add_argument("--height", type=int, help="image height (default: the weights' training height, else 256)")
    p.add_argument("--seed-infer", type=int, default=0, help="torch.manual_seed before each view's inference (default 0)")
    p.add_argument("--rig", choices=["fixed", "random"],
                   help="scene cameras (costformer render --rig; default: the rig the weights were trained on)")
    p.add_argument("--tau", type=float, nargs="+", default=[1.0, 2.0], help="F-score thresholds in mm (default 1 2)")
    p.add_argument("--device", help="cpu, cuda or cuda:N (default cuda when available, else cpu)")


def run(args) -> int:
    from .checkpoint import load_checkpoint, load_model
    from .data.io import progress, write_text
    from .data.synthetic import write_scene
    from .eval.score import score_scene

    from .devices import autotune_convolutions, parse_device

    device = str(parse_device(args.device))  # a bad --device fails before anything is rendered
    autotune_convolutions(device)
    ckpt = args.checkpoint or shipped_weights(args.model)
    blob = load_checkpoint(ckpt)
    model = load_model(ckpt, map_location="cpu")  # weights that do not fit fail before OUT is touched
    trained = ((blob.get("trained") or {}).get("train_config") or blob.get("train_config")
               or (blob.get("source") or {}).get("trained_on") or {})
    args.width = args.width or int(trained.get("width", 320))
    args.height = args.height or int(trained.get("height", 256))
    args.rig = args.rig or trained.get("rig", "fixed")  # runs from before --rig trained on the fixed rig
    if blob.get("trained"):
        print(provenance(blob["trained"]))
    if args.real:
        from .data.motorcycle import data_dir

        data_dir()  # scikit-image and its files are there, before OUT is touched
    scene = os.path.join(args.out, "scene")
    deleted = prepare_out(args.out)
    if deleted:
        print(f"deleted the previous demo's {', '.join(deleted)} in {args.out}")
    if args.real:
        return run_real(args, model, ckpt, device)

    t = time.time()
    info = write_scene(scene, seed=args.seed, num_views=args.views, width=args.width, height=args.height, kind=args.kind,
                       rig=args.rig)
    render_s = time.time() - t
    print(f"rendered {args.views} views ({args.kind}, {args.rig} rig) {args.width}x{args.height} in {render_s:.1f} s "
          f"-> {scene}")

    ply = os.path.join(args.out, "fused.ply")
    scored = score_scene(model, scene, device, num_views=args.num_views, seed=args.seed_infer, tau=args.tau, ply=ply,
                         progress=lambda it: progress(it, desc="infer", unit="view"))
    times = {"render": render_s, **scored["seconds"]}
    depth, pts, fused = scored["depth"], scored["points"], scored["fusion"]
    print(f"inferred {fused['views']} depth maps with {os.path.relpath(ckpt)} on {device} in {times['infer']:.1f} s")
    print(f"fused {fused['points']} points in {times['fuse']:.1f} s -> {ply}")

    print("\ndepth maps vs ground truth (mm; EPE / e1 / e3 in depth intervals)")
    for k in ("abs_error", "rmse", "within_1_%", "within_2_%", "within_4_%", "epe", "e1_%", "e3_%"):
        if k in depth:
            print(f"  {k:<12} {depth[k]:10.3f}")
    print("point cloud vs ground truth (mm)")
    for k, v in pts["dtu"].items():
        if isinstance(v, float):
            print(f"  {k:<12} {v:10.3f}")
    for r in pts["fscore"]:
        print("  " + "  ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in r.items()))
    result = {"checkpoint": ckpt, "device": device, "scene": info, "depth": depth, "points": pts, "fusion": fused,
              "seconds": times}
    write_text(os.path.join(args.out, "results.json"), json.dumps(result, indent=1, default=_jsonable) + "\n")
    print(f"\ntotal {sum(times.values()):.1f} s; results in {os.path.join(args.out, 'results.json')}")
    return 0


def provenance(info: dict) -> str:
    """One line on how shipped weights were made (``benchmarks/compare_models.py --export``'s record):
    steps, data, start and seed, and their figure on the motorcycle pair when they were chosen."""
    cfg = info.get("train_config") or {}
    line = (f"weights: {info.get('steps', '?')} steps of {cfg.get('data', '?')} scenes at {cfg.get('width', '?')}x"
            f"{cfg.get('height', '?')}, seed {info.get('seed', '?')}" + (f", from {info['init']}" if info.get("init") else "")
            + (f", commit {info['commit']}" if info.get("commit") else ""))
    moto = (info.get("heldout_metrics") or {}).get("motorcycle")
    if moto:
        line += (f"; the motorcycle pair within 1 %: {moto['within_1%_rel_%']:.1f} % "
                 f"(official PatchmatchNet {OFFICIAL_MOTORCYCLE['within_1%_rel_%']:.1f} %)")
    return line


def run_real(args, model, ckpt: str, device: str) -> int:
    """``--real``: the motorcycle pair through infer and evaluate, its figures and ``motorcycle.png`` (module doc)."""
    from .data.io import write_text
    from .eval.score import score_motorcycle

    scene = os.path.join(args.out, "motorcycle")
    depth = score_motorcycle(model, scene, device, seed=args.seed_infer)
    seconds = depth.pop("seconds")
    png = os.path.join(args.out, "motorcycle.png")
    write_real_panel(scene, png, depth)
    print(f"the Middlebury motorcycle pair (741x500, 2 views) with {os.path.relpath(ckpt)} on {device} in {seconds:.1f} s")
    print(f"  {'':24} {'this model':>10} {'official PatchmatchNet':>24}")
    for k, official in OFFICIAL_MOTORCYCLE.items():
        print(f"  {k:<24} {depth[k]:10.2f} {official:24.2f}")
    print(f"input, depth, ground truth and relative error -> {png}")
    result = {"checkpoint": ckpt, "device": device, "scene": "middlebury-motorcycle", "depth": depth,
              "official_patchmatchnet": OFFICIAL_MOTORCYCLE, "seconds": {"infer": seconds}}
    write_text(os.path.join(args.out, "results.json"), json.dumps(result, indent=1, default=_jsonable) + "\n")
    return 0


def _jsonable(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def write_real_panel(scene: str, path: str, figures: dict, max_error: float = 0.05) -> None:
    """One PNG of the left image, the estimated depth, the ground truth (same colour scale; black:
    none) and the relative error (0 to ``max_error``, black where there is no ground truth), with
    the figures on a line below."""
    import cv2

    from .data.images import read_image, read_mask
    from .data.io import write_image
    from .data.pfm import read_depth, read_pfm
    from .eval.infer import colorize_depth

    image = read_image(os.path.join(scene, "images", "00000000.png"))
    est = read_pfm(os.path.join(scene, "depth", "00000000.pfm"))
    gt = read_depth(os.path.join(scene, "depths", "00000000.pfm"))
    mask = read_mask(os.path.join(scene, "masks", "00000000.png")) & (gt > 0)
    lo, hi = float(gt[mask].min()), float(gt[mask].max())
    err = np.where(mask, np.abs(est - gt) / np.where(mask, gt, 1), 0)
    err_rgb = cv2.cvtColor(cv2.applyColorMap(np.rint(np.clip(err / max_error, 0, 1) * 255).astype(np.uint8),
                                             cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)
    err_rgb[~mask] = 0
    tiles = [np.rint(image * 255).astype(np.uint8), colorize_depth(est, lo, hi), colorize_depth(np.where(mask, gt, 0), lo, hi),
             err_rgb]
    row = np.concatenate(tiles, 1)
    band = np.full((28, row.shape[1], 3), 255, np.uint8)
    text = (f"image | depth | ground truth | relative error (0-{100 * max_error:g} %):  "
            f"{figures['within_1%_rel_%']:.1f} % within 1 %, {figures['within_5%_rel_%']:.1f} % within 5 %, "
            f"median {figures['median_rel_error_%']:.2f} %")
    cv2.putText(band, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    write_image(path, np.concatenate([row, band], 0))
