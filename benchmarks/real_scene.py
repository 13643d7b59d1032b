"""A real scene through ``infer`` → ``fuse`` with PatchmatchNet's official weights, beside the official
PatchmatchNet (its published TorchScript module, run as it is) through the same fusion.

    python benchmarks/real_scene.py [--scene ../shared/data/fountain-P11] [--out runs/real] [--device cpu]
        [--json benchmarks/results/real_scene_fountain-p11_<device>.json] [--png docs/images/fountain-p11-clouds.jpg]

Both run every view of the scene (5 views a sample, the images as they are, ``torch.manual_seed(0)``
before each view); ours is ``costformer infer``'s path with the shipped ``patchmatchnet`` weights
(batch norm folded). Reported: fused points and the share of pixels fusion keeps (geometric
consistency with 3 views, confidence above 0.8: the DTU preset) for each, and per view how close
our depth is to the official one (share within 1e-4 of the depth range, median relative
difference, share above 1 %). The PNG shows both clouds from 50 degrees beside the middle camera,
ours on the left.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from costformer.checkpoint import load_model  # noqa: E402
from costformer.data import MVSSceneDataset  # noqa: E402
from costformer.data.camera import read_cam  # noqa: E402
from costformer.data.pfm import read_pfm  # noqa: E402
from costformer.eval.fusion import FusionParams, fuse_scene  # noqa: E402
from costformer.eval.infer import infer_scene  # noqa: E402
from costformer.eval.ply import read_points  # noqa: E402
from run_info import run_metadata  # noqa: E402

PEERS = ROOT.parent / "shared" / "peers" / "patchmatchnet"


class OfficialPatchmatchNet(torch.nn.Module):
    """The TorchScript module behind costformer's model interface (``[B, N, 3, H, W]`` in, a dict out)."""

    def __init__(self, path):
        super().__init__()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.module = torch.jit.load(str(path), map_location="cpu")

    def forward(self, images, intrinsics, extrinsics, depth_min, depth_max):
        views = [images[:, i] for i in range(images.shape[1])]
        depth, confidence, _ = self.module(views, intrinsics.clone(), extrinsics, depth_min, depth_max)
        return {"depth": depth, "confidence": confidence.unsqueeze(1)}


def side_view(ply: str, cam, degrees: float = 50.0, size=(768, 512)) -> np.ndarray:
    """The cloud seen from ``cam`` orbited by ``degrees`` about the vertical axis through the cloud's
    median point (half the camera's focal length), as a BGR image; nearer points drawn last."""
    pts, cols = read_points(ply)
    pc = pts @ cam.extrinsics[:3, :3].T + cam.extrinsics[:3, 3]
    centre = np.median(pc, 0)
    a = np.deg2rad(degrees)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    q = (pc - centre) @ rot.T + np.array([0.0, 0.0, centre[2]])
    k = cam.intrinsics / 2
    w, h = size
    z = q[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(k[0, 0] * q[:, 0] / z + k[0, 2])
        v = np.round(k[1, 1] * q[:, 1] / z + k[1, 2])
    ok = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    order = np.argsort(-z[ok])
    canvas = np.zeros((h, w, 3), np.uint8)
    colours = cols[ok][order] if cols is not None else np.full((int(ok.sum()), 3), 255, np.uint8)
    canvas[v[ok][order].astype(int), u[ok][order].astype(int)] = colours[:, ::-1]
    return canvas


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default=str(ROOT.parent / "shared" / "data" / "fountain-P11"))
    p.add_argument("--out", default="runs/real")
    p.add_argument("--module", default=str(PEERS / "module_000007.pt"), help="the official TorchScript module")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--num-views", type=int, default=5)
    p.add_argument("--json", help="results file (default benchmarks/results/real_scene_<scene>_<device>.json)")
    p.add_argument("--png", help="also write the two clouds' side views here")
    args = p.parse_args()
    name = os.path.basename(os.path.normpath(args.scene)).lower()
    card = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    ds = MVSSceneDataset(args.scene, "mvsnet", num_views=args.num_views, multiple=1, load_depth=False)
    runs = {"ours": load_model(ROOT / "costformer" / "weights" / "patchmatchnet.pt"),
            "official": OfficialPatchmatchNet(args.module)}
    doc = {"scene": args.scene, "card": card, **run_metadata(), "command": " ".join(["python"] + sys.argv),
           "views": len(ds), "num_views": args.num_views, "fusion": "dtu preset (3 consistent views, confidence 0.8)"}
    for label, model in runs.items():
        out = os.path.join(args.out, label)
        t0 = time.time()
        infer_scene(model, ds, out, args.device, fold_bn=label == "ours", cuda_graphs=False, write_png=False)
        seconds = time.time() - t0
        stats = fuse_scene(args.scene, os.path.join(out, "depth"), os.path.join(out, "fused.ply"), FusionParams.preset("dtu"),
                           confidence_dir=os.path.join(out, "confidence"), device=args.device)
        doc[label] = {"infer_s": seconds, **stats}
        print(f"{label}: {len(ds)} views in {seconds:.0f} s, {stats['points']} points, "
              f"{100 * stats['kept_fraction']:.1f} % of pixels kept")
    per_view = []
    for i in range(len(ds)):
        ref = int(ds.items[i][1])
        a, b = (read_pfm(os.path.join(args.out, k, "depth", f"{ref:08d}.pfm")) for k in ("ours", "official"))
        cam = read_cam(os.path.join(args.scene, "cams", f"{ref:08d}_cam.txt"), "mvsnet")
        rel = np.abs(a - b) / np.maximum(b, 1e-12)
        per_view.append({"view": ref, "within_1e-4_of_range": float((np.abs(a - b) / (cam.depth_max - cam.depth_min) <= 1e-4).mean()),
                         "median_rel_difference": float(np.median(rel)), "above_1%": float((rel > 0.01).mean())})
    doc["depth_against_official"] = per_view
    doc["depth_against_official_mean"] = {k: float(np.mean([v[k] for v in per_view])) for k in per_view[0] if k != "view"}
    print("our depth against the official:", {k: f"{v:.3g}" for k, v in doc["depth_against_official_mean"].items()})
    if args.png:
        middle = int(ds.items[len(ds) // 2][1])
        cam = read_cam(os.path.join(args.scene, "cams", f"{middle:08d}_cam.txt"), "mvsnet")
        images = [side_view(os.path.join(args.out, k, "fused.ply"), cam) for k in ("ours", "official")]
        Path(args.png).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(args.png, np.concatenate(images, 1))
        doc["png"] = args.png
    path = Path(args.json or ROOT / "benchmarks" / "results" / f"real_scene_{name}_{card.replace(' ', '_')}.json")
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
