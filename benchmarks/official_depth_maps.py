"""Depth and confidence maps of a scene folder from the official PatchmatchNet (its published
TorchScript module, run as it is), written as ``costformer infer`` writes ours: the peer for
``costformer fuse`` / ``evaluate`` on real scenes.

    python benchmarks/official_depth_maps.py SCENE --out OUT [--module ../shared/peers/patchmatchnet/module_000007.pt]

Each view is run on the image as it is (the module resizes to multiples of 8 itself), with
``torch.manual_seed(--seed)`` before it, as ``costformer infer`` seeds ours.
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from costformer.data import MVSSceneDataset  # noqa: E402
from costformer.eval.infer import infer_scene  # noqa: E402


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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene")
    p.add_argument("--out", required=True)
    p.add_argument("--module", default=str(ROOT.parent / "shared" / "peers" / "patchmatchnet" / "module_000007.pt"))
    p.add_argument("--convention", default="mvsnet", choices=["mvsnet", "min_max"])
    p.add_argument("--num-views", type=int, default=5)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    model = OfficialPatchmatchNet(args.module)
    ds = MVSSceneDataset(args.scene, args.convention, num_views=args.num_views, multiple=1, load_depth=False)
    t0 = time.time()
    views = infer_scene(model, ds, args.out, args.device, fold_bn=False, cuda_graphs=False, seed=args.seed)
    print(f"official PatchmatchNet: {len(views)} views of {args.scene} -> {args.out} in {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
