"""The CUDA extension of this checkout against one built from another ``csrc/`` tree, in one process:
the fused correlation kernels' GPU time in one op-by-op training step, and the graphed training step
(``bench_e2e``'s rows), each extension in turn on the same model and batch.

    mkdir -p /tmp/before && git archive REV csrc | tar -x -C /tmp/before
    python benchmarks/ab_csrc.py --before /tmp/before/csrc --out benchmarks/results/ab_csrc_<card>.json
        [--models patchmatchnet,costformer-patchmatchnet] [--batch FILE] [--repeats 2]

The other tree is built with its namespace renamed (``-Dcostformer=costformer_before``), so both
load into one process; each timing alternates the two, ``--repeats`` times. The kernel profile runs
each backbone of ``--models`` on the benchmarks' toy batch at its own training batch and views
(``costformer.testing.toy_training_batch``, randomly initialised, as ``bench_e2e``) and, with
``--batch``, PatchmatchNet on a batch of real training samples with its published weights: what
the backward scatters depends on where the hypotheses fall, which depends on the data and the
weights. ``--save-batch FILE --scenes DIR...`` writes such a batch (four samples of the scene
folders, 640x512, 5 views; images as uint8) on a machine that has the scenes.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from costformer import build_model, use_backend  # noqa: E402
from costformer.ops import correlation as corr  # noqa: E402
from costformer.testing import toy_training_batch, training_step  # noqa: E402
from run_info import run_metadata  # noqa: E402

KERNEL_PREFIXES = ("corr_", "var_")  # the fused correlation and variance kernels of csrc/
PUBLISHED = ROOT / "costformer" / "weights" / "patchmatchnet.pt"


def build_other(src: Path, tag: str = "before"):
    """The extension of the ``csrc`` tree ``src``, its namespace renamed to ``costformer_<tag>``."""
    missing = [f for f in ("correlation.cpp", "correlation.h", "correlation_kernels.cu") if not (src / f).is_file()]
    if missing:
        raise SystemExit(f"--before {src}: not a csrc tree (missing {', '.join(missing)})")
    return corr.load_extension(src, name=f"costformer_correlation_cuda_{tag}", flags=(f"-Dcostformer=costformer_{tag}",))


def save_batch(path: str, scenes: list[str]) -> None:
    """Four samples (evenly spread) of the scene folders, 640x512, 5 views, as one training batch."""
    from costformer.data import MVSSceneDataset

    dirs = [Path(s).resolve() for s in scenes]
    root = Path(os.path.commonpath(dirs)) if len(dirs) > 1 else dirs[0].parent
    ds = MVSSceneDataset(root, convention="mvsnet", num_views=5, scenes=[str(d.relative_to(root)) for d in dirs],
                         size=(640, 512))
    items = [ds[round(i * (len(ds) - 1) / 3)] for i in range(4)]
    batch = {k: torch.stack([torch.as_tensor(it[k]) for it in items])
             for k in ("images", "intrinsics", "extrinsics", "depth_min", "depth_max", "depth", "mask")}
    batch["images"] = torch.round(batch["images"] * 255).clamp(0, 255).to(torch.uint8)
    batch["mask"] = batch["mask"] > 0.5
    torch.save(batch, path)
    print(f"wrote {path}: " + ", ".join(f"{k} {tuple(v.shape)}" for k, v in batch.items()))


def load_batch(path: str) -> dict:
    batch = {k: v.cuda() for k, v in torch.load(path, weights_only=True).items()}
    batch["images"] = batch["images"].float() / 255
    batch["mask"] = batch["mask"].float()
    return batch


def kernel_times(model, batch, bf16: bool) -> dict:
    """GPU ms of the fused correlation kernels in one op-by-op training step (after one warm step)."""
    from torch.profiler import ProfilerActivity, profile

    stepper, step = training_step(model, batch, lr=0.0, bf16=bf16, cuda_graphs=False)
    with use_backend("auto"):
        step()
        torch.cuda.synchronize()
        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            step()
            torch.cuda.synchronize()
    stepper.release()
    out = {}
    for e in prof.key_averages():
        name = e.key.split("::")[-1]
        if name.startswith(KERNEL_PREFIXES):
            out[e.key[:120]] = {"calls": e.count, "ms": round(e.device_time_total / 1e3, 4)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", help="the other csrc tree (a folder with correlation.cpp, .h, _kernels.cu)")
    ap.add_argument("--models", default="patchmatchnet,costformer-patchmatchnet")
    ap.add_argument("--batch", help="a batch file of --save-batch: the kernel profile on it too (published weights)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--train-reps", type=int, default=12)
    ap.add_argument("--no-steps", action="store_true", help="the kernel profile only")
    ap.add_argument("--save-batch", help="write a batch of --scenes to this file and stop")
    ap.add_argument("--scenes", nargs="*", default=[])
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    if args.save_batch:
        if not args.scenes:
            raise SystemExit("--save-batch needs --scenes")
        save_batch(args.save_batch, args.scenes)
        return 0
    if not args.before:
        raise SystemExit("--before is required (or --save-batch)")
    if not torch.cuda.is_available():
        raise SystemExit("ab_csrc.py needs a CUDA GPU")
    import bench_e2e as be

    exts = {"this": corr.cuda_extension(), "before": build_other(Path(args.before))}
    if exts["this"] is None:
        raise SystemExit(f"this checkout's extension did not build: {corr.cuda_unavailable_reason()}")
    card = torch.cuda.get_device_name(0)
    doc = {"command": "python " + " ".join(sys.argv), "card": card, **run_metadata(), "kernels": [], "train_step": []}
    out = args.out or str(ROOT / "benchmarks" / "results" / f"ab_csrc_{card.replace(' ', '_')}.json")

    def save():
        Path(out).write_text(json.dumps(doc, indent=1))

    order = ["before", "this"] * args.repeats
    models = [m for m in args.models.split(",") if m]
    backbones = list(dict.fromkeys(m.removeprefix("costformer-") for m in models))
    datasets = [(name, "toy", None) for name in backbones]
    if args.batch:
        datasets.append(("patchmatchnet", "batch", args.batch))
    for name, data, path in datasets:
        torch.manual_seed(0)
        if path is None:  # the backbone at its own training batch and views, as bench_e2e's rows
            b, n = be.PAPER_TRAINING[name]
            model = build_model(name).cuda().train()
            be.perturb_plugins(model)
            batch = toy_training_batch(b, n, 512, 640, "cuda", seed=1)
        else:
            from costformer.checkpoint import load_model

            model = load_model(PUBLISHED).cuda().train()
            batch = load_batch(path)
        for bf16 in (False, True):
            for label in order:
                corr._CUDA["module"] = exts[label]
                k = kernel_times(model, batch, bf16)
                total = sum(r["ms"] for r in k.values())
                doc["kernels"].append({"model": name, "data": data, "bf16": bf16, "csrc": label,
                                       "total_ms": round(total, 4), "per_kernel": k})
                save()
                print(f"kernels  {name:14s} {data:5s} {'bf16' if bf16 else 'fp32'}  {label:6s} {total:8.3f} ms",
                      flush=True)
        del model, batch
    if not args.no_steps:
        be.DEVICE = "cuda"
        targs = argparse.Namespace(train_height=512, train_width=640, train_batch=4, train_views=5, bf16=True,
                                   train_variants="fused+graph,fused+graph/bf16", train_reps=args.train_reps)
        for name in models:
            for label in order:
                corr._CUDA["module"] = exts[label]
                row = be.bench_train_step(name, targs, lambda m, label=label: print(f"{label:6s} {m}", flush=True))
                row["csrc"] = label
                doc["train_step"].append(row)
                save()
    corr._CUDA["module"] = exts["this"]
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
