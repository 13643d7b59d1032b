"""Our PatchmatchNet against the official TorchScript module on a GPU, beside the module's own spread.

    python benchmarks/official_spread.py --out benchmarks/results/official_spread_<card>.json

On rendered scenes (324x244 with 5 views, 640x512 with 3 views), the published weights, the same
``torch.manual_seed`` before each call, all in IEEE fp32 (:func:`costformer.testing.ieee_fp32`: no
TF32 convolutions), the relative L2 error of the depth against the module's and the share of
pixels within 1e-3 relative, for:

* the module against itself with ``cudnn.benchmark`` on (other convolution algorithms): the
  spread that rounding alone gives this network, whose PatchMatch steps (sort, selection) amplify
  a last-bit difference;
* ours op by op (reference ops) with batch norm as it is, and folded;
* ours fused (the ``auto`` backend), batch norm as it is, and folded (what ``costformer infer`` runs).

The GPU test ``tests/test_official_patchmatchnet.py`` bounds the fused build by that spread.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from run_info import run_metadata  # noqa: E402

PEERS = ROOT.parent / "shared" / "peers" / "patchmatchnet"
CASES = (((324, 244), 5), ((640, 512), 3))


def agreement(ours: torch.Tensor, ref: torch.Tensor) -> dict:
    return {"rel_l2": float((ours - ref).norm() / ref.norm()),
            "within_1e-3": float(((ours - ref).abs() / ref <= 1e-3).float().mean())}


def spread(size, n_views, module, model, folded, scene_dir) -> dict:
    from costformer import use_backend
    from costformer.data import MVSSceneDataset
    from costformer.data import synthetic as S

    S.write_scene(scene_dir, seed=5, num_views=n_views + 1, width=size[0], height=size[1], gt_density=0.01)
    s = MVSSceneDataset(scene_dir, "mvsnet", num_views=n_views, multiple=1, load_depth=False)[0]
    images, k, e, dmin, dmax = (s[n].unsqueeze(0).cuda() for n in ("images", "intrinsics", "extrinsics", "depth_min", "depth_max"))

    def official():
        torch.manual_seed(2)  # the module scales the intrinsics in place when it resizes: a clone
        return module([images[:, i] for i in range(n_views)], k.clone(), e, dmin, dmax)[0]

    def ours(m, backend):
        torch.manual_seed(2)
        with use_backend(backend):
            return m(images, k, e, dmin, dmax)["depth"]

    saved = torch.backends.cudnn.benchmark
    try:
        torch.backends.cudnn.benchmark = False
        ref = official()
        torch.backends.cudnn.benchmark = True
        rows = {"official, cudnn.benchmark on": agreement(official(), ref)}
        torch.backends.cudnn.benchmark = False
        for label, m, backend in (("ours op by op, batch norm as it is", model, "reference"),
                                  ("ours op by op, batch norm folded", folded, "reference"),
                                  ("ours fused, batch norm as it is", model, "auto"),
                                  ("ours fused, batch norm folded", folded, "auto")):
            rows[label] = agreement(ours(m, backend), ref)
    finally:
        torch.backends.cudnn.benchmark = saved
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--peers", default=str(PEERS), help="folder of the published files (module_000007.pt, params_000007.ckpt)")
    p.add_argument("--out", default="")
    a = p.parse_args(argv)
    if not torch.cuda.is_available():
        print("official_spread needs a CUDA GPU", file=sys.stderr)
        return 2
    from costformer.checkpoint import load_model
    from costformer.models.inference import fold_batchnorm
    from costformer.testing import ieee_fp32

    card = torch.cuda.get_device_name()
    doc = {"card": card, **run_metadata(), "command": " ".join(["python"] + sys.argv), "cases": {}}
    with ieee_fp32(), torch.no_grad(), tempfile.TemporaryDirectory() as tmp:
        module = torch.jit.load(str(Path(a.peers) / "module_000007.pt"), map_location="cuda").eval()
        model = load_model(Path(a.peers) / "params_000007.ckpt", map_location="cuda")
        folded = fold_batchnorm(model)
        for (w, h), n in CASES:
            name = f"{w}x{h}-{n}views"
            doc["cases"][name] = spread((w, h), n, module, model, folded, Path(tmp) / name)
            for label, r in doc["cases"][name].items():
                print(f"{name:16s} {label:38s} relative L2 {r['rel_l2']:.2e}  within 1e-3 {r['within_1e-3']:.2%}", flush=True)
    out = Path(a.out) if a.out else ROOT / "benchmarks" / "results" / f"official_spread_{card.replace(' ', '_')}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
