"""Which CostFormer plug-in fails to carry over to a larger image: trained weights with one plug-in removed.

A CostFormer checkpoint (default: the shipped CostFormer-PatchmatchNet) is evaluated on the
held-out scenes of :mod:`benchmarks.compare_models` at the training size and at twice it, once
whole and once per ablation: every RDACT removed, one RDACT stage removed, every RRT removed, both
removed. RDACT and RRT are residual (``C_out = REC(C_L) + C_0``, eqs. 6 and 18), so removing one
leaves its backbone's cost unchanged: a valid, if not retrained, network. Nothing is retrained;
the weights are the checkpoint's.

It also prints, per plug-in and size, the token grid each attention layer sees and the window and
shift it actually uses (:mod:`costformer.models.window_report`): an axis no
larger than its window is attended whole and never shifted, so a plug-in trained on small images
may meet shifted windows, their masks and bias offsets for the first time at a larger size.
The "in training tiles" variants test that: the named plug-ins' layers attend within tiles of the
token grid they had at the training size (:class:`TiledLayer`), so their windows, shifts and bias
offsets are the trained ones while the rest of the network runs at the larger size. On the shipped
weights they do worse than the whole model at 320x256 (42.8 against 35.4 mm), while removing the
stage-3 RDACT helps (27.0 mm): it learnt attention over the whole image, not just unshifted windows
(README, "Why CostFormer degrades at twice the size").

    python benchmarks/ablate_plugins.py --out runs/ablate            # shipped weights, 160x128 and 320x256

Results: ``benchmarks/results/ablate_plugins_<card>.json`` with the command.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import shlex
import sys
import time

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

from compare_models import _processor, evaluate_model, held_out_scenes  # noqa: E402

from costformer.checkpoint import load_checkpoint, load_model  # noqa: E402
from costformer.data import MVSSceneDataset  # noqa: E402
from costformer.models.window_report import record_windows  # noqa: E402


def ablations(model: torch.nn.Module) -> dict[str, torch.nn.Module]:
    """``{name: model}``: the model whole (itself) and with plug-ins removed (deep copies: the input keeps them)."""
    backbone = model.backbone
    rdact = sorted(backbone.cost_transformers.keys())
    if not rdact and not len(backbone.regression_transformers):
        raise ValueError("this model has no CostFormer plug-in to remove (a plain backbone?)")

    def without(rdact_keys=(), rrt=False):
        m = copy.deepcopy(model)
        for k in rdact_keys:
            del m.backbone.cost_transformers[k]
        if rrt:
            for k in list(m.backbone.regression_transformers.keys()):
                del m.backbone.regression_transformers[k]
        return m.eval()

    out = {"whole": model.eval()}
    if rdact:
        out["no RDACT"] = without(rdact)
        if len(rdact) > 1:
            out.update({f"no RDACT {k}": without([k]) for k in rdact})
    if len(backbone.regression_transformers):
        out["no RRT"] = without(rrt=True)
        if rdact:
            out["neither (backbone only)"] = without(rdact, rrt=True)
    return out


class TiledLayer(torch.nn.Module):
    """A transformer layer run on each ``(th, tw)`` tile of its ``[B, D, H, W, E]`` token grid on its
    own: attention never crosses a tile, and a tile no larger than the window is attended whole and
    unshifted, as the layer was on a grid of that size. Token-wise parts (LayerNorm, MLP) are
    unchanged. H and W must be multiples of the tile."""

    def __init__(self, layer: torch.nn.Module, tile: tuple[int, int]):
        super().__init__()
        self.layer, self.tile = layer, tuple(tile)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, d, h, w, e = x.shape
        th, tw = self.tile
        if h % th or w % tw:
            raise ValueError(f"token grid {h}x{w} is not a multiple of the tile {th}x{tw}")
        nh, nw = h // th, w // tw
        tiles = x.reshape(b, d, nh, th, nw, tw, e).permute(0, 2, 4, 1, 3, 5, 6).reshape(b * nh * nw, d, th, tw, e)
        y = self.layer(tiles)
        return y.reshape(b, nh, nw, d, th, tw, e).permute(0, 3, 1, 4, 2, 5, 6).reshape(b, d, h, w, e)


def tiled(model: torch.nn.Module, train_rows: list[dict], keys) -> torch.nn.Module:
    """A copy of ``model`` whose plug-ins named in ``keys`` attend within tiles of the token grid
    they had at the training size (``train_rows``: :func:`window_use` there)."""
    grids = {r["plugin"]: tuple(r["tokens"][1:]) for r in train_rows}
    m = copy.deepcopy(model)
    bb = m.backbone
    for k in keys:
        plugin = bb.cost_transformers[k] if k in bb.cost_transformers else bb.regression_transformers[k]
        plugin.layers = torch.nn.ModuleList(TiledLayer(layer, grids[k]) for layer in plugin.layers)
    return m.eval()


TILED_VARIANTS = ("RDACT stage3 in training tiles", "RDACT in training tiles", "all plug-ins in training tiles")


def tiled_variants(model: torch.nn.Module, train_rows: list[dict]) -> dict[str, torch.nn.Module]:
    """:data:`TILED_VARIANTS`: the stage-3 RDACT, every RDACT, and every plug-in attending in tiles
    of their training grids (those the model has)."""
    bb = model.backbone
    rdact = sorted(bb.cost_transformers.keys())
    keys = {TILED_VARIANTS[0]: ["stage3"] if "stage3" in rdact else [], TILED_VARIANTS[1]: rdact,
            TILED_VARIANTS[2]: rdact + sorted(bb.regression_transformers.keys())}
    return {name: tiled(model, train_rows, k) for name, k in keys.items() if k}


@torch.no_grad()
def window_use(model: torch.nn.Module, sample: dict) -> list[dict]:
    """:func:`costformer.models.window_report.record_windows` of one forward on ``sample``."""
    with record_windows(model) as rows:
        model(sample["images"][None], sample["intrinsics"][None], sample["extrinsics"][None],
              sample["depth_min"][None], sample["depth_max"][None])
    return rows


def _describe(rows: list[dict]) -> str:
    out = []
    for r in rows:
        d, h, w = r["tokens"]
        shifted = sum(1 for la in r["layers"] if any(la["shift"]))
        wins = sorted({tuple(la["window"]) for la in r["layers"]})
        out.append(f"{r['plugin']}: tokens {d}x{h}x{w}, windows {', '.join('x'.join(map(str, x)) for x in wins)}, "
                   f"{shifted}/{len(r['layers'])} layers shifted")
    return "\n    ".join(out)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=os.path.join(ROOT, "costformer", "weights", "costformer-patchmatchnet.pt"))
    p.add_argument("--out", default="runs/ablate", help="folder for the held-out scenes")
    p.add_argument("--width", type=int, default=None, help="training width (default: the checkpoint's)")
    p.add_argument("--height", type=int, default=None, help="training height (default: the checkpoint's)")
    p.add_argument("--scales", type=float, nargs="+", default=[1.0, 2.0], help="sizes to test, over the training size")
    p.add_argument("--eval-scenes", type=int, default=6)
    p.add_argument("--eval-views", type=int, default=5)
    p.add_argument("--scene-views", type=int, default=10)
    p.add_argument("--variants", nargs="+", default=None, help="a subset of the ablations by name (default: all)")
    p.add_argument("--results", default=os.path.join(HERE, "results"))
    p.add_argument("--name", default="ablate_plugins")
    args = p.parse_args()
    if not os.path.isfile(args.checkpoint):
        p.error(f"no checkpoint at {args.checkpoint}")

    ckpt = load_checkpoint(args.checkpoint, "cpu")
    # exported weights keep it under "trained", a run's last.pt at the top
    train_cfg = (ckpt.get("trained") or {}).get("train_config") or ckpt.get("train_config") or {}
    width = args.width or train_cfg.get("width")
    height = args.height or train_cfg.get("height")
    if not (width and height):
        p.error("the checkpoint does not record its training size: give --width and --height")
    rig = train_cfg.get("rig", "random")
    model = load_model(args.checkpoint, map_location="cpu")
    variants = ablations(model)
    if args.variants:
        unknown = sorted(set(args.variants) - set(variants) - set(TILED_VARIANTS))
        if unknown:
            p.error(f"unknown variants {unknown}; this model has {sorted(variants)}")
        variants = {k: v for k, v in variants.items() if k in args.variants}
    device = torch.device("cpu")
    torch.manual_seed(0)

    def scenes_at(scale):
        w, h = int(round(width * scale / 32)) * 32, int(round(height * scale / 32)) * 32
        scenes = held_out_scenes(os.path.join(args.out, "scenes"), args.eval_scenes, args.scene_views, w, h, rig)
        first = MVSSceneDataset(scenes[0][0], convention="mvsnet", num_views=args.eval_views)[0]
        return f"{w}x{h}", scenes, window_use(model, first)

    _, _, train_rows = scenes_at(1.0)
    variants.update({k: v for k, v in tiled_variants(model, train_rows).items()
                     if not args.variants or k in args.variants})
    results, windows = {}, {}
    t0 = time.time()
    for scale in args.scales:
        size, scenes, windows[size] = scenes_at(scale)
        print(f"{size}:\n    {_describe(windows[size])}", flush=True)
        for name, m in variants.items():
            try:
                # a set not named "main": overall metrics only, without the swapped-sources control's second pass
                r = evaluate_model(m, {"all": scenes}, args.eval_views, device)["all"]
            except ValueError as err:  # a tiled variant on a grid its tiles do not divide
                if "tile" not in str(err):
                    raise
                results.setdefault(name, {})[size] = {"skipped": str(err)}
                print(f"  {size} {name:<26} skipped: {err}", flush=True)
                continue
            results.setdefault(name, {})[size] = r
            print(f"  {size} {name:<26} abs {r['abs_error']:6.2f} mm  within 2 mm {r['within_2_%']:5.1f} %  "
                  f"EPE {r['epe']:6.2f}  ({time.time() - t0:.0f} s)", flush=True)

    card = "cpu-%dcores" % os.cpu_count()
    os.makedirs(args.results, exist_ok=True)
    path = os.path.join(args.results, f"{args.name}_{card}.json")
    with open(path, "w") as f:
        json.dump({"command": "python " + shlex.join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:]),
                   "card": card, "processor": _processor(), "checkpoint": os.path.relpath(args.checkpoint, ROOT),
                   "trained": {k: train_cfg.get(k) for k in ("width", "height", "steps", "rig", "views")},
                   "eval_scenes": args.eval_scenes, "eval_views": args.eval_views,
                   "windows": windows, "metrics": results}, f, indent=1)
    print("wrote", path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
