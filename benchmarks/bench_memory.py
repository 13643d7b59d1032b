"""Inference memory and time against image size: the official PatchmatchNet beside ours.

    python benchmarks/bench_memory.py --out benchmarks/results/memory_<card>.json --png docs/images/memory.png
    python benchmarks/bench_memory.py --plot benchmarks/results/memory_<card>.json --png docs/images/memory.png

One forward, batch 1, ``--views`` views (5), under ``torch.no_grad()``, at each size of
``--sizes`` (1152x864 to 3200x2112). Rows:

* ``official-patchmatchnet`` — the published TorchScript module (``--official``), fp32, as published;
* ``patchmatchnet`` and ``costformer-patchmatchnet`` (their shipped weights; CostFormer's plug-in
  projections moved off their zero start, as in ``bench_e2e.py``) in the fused build with batch
  norm folded: fp32 and bf16 autocast, each eager and replayed from a CUDA graph.

Per row: ``peak_above_inputs_MiB`` (``torch.cuda.max_memory_allocated`` during a call after a first
one, minus what was allocated before it: weights and inputs excluded; for a graph, the peak over
capture and replay after one eager call, its private pool included), median time (CUDA events around the call), and the relative
L2 error of the depth against the official module's (fp32 rows of ``patchmatchnet``: the
drop-in's error on the GPU). A row that does not fit the card says so (``error``) and the others
go on. ``--png`` draws time and peak memory against the image's pixel count (OpenCV, no plotting
library needed); ``--plot`` draws it from a JSON written before.

What is alive at a peak, and why: ``benchmarks/memory_account.py``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_e2e as e2e  # noqa: E402
from costformer import use_backend  # noqa: E402
from costformer.testing import toy_batch  # noqa: E402
from run_info import run_metadata  # noqa: E402

SIZES = "1152x864,1920x1056,2688x1792,3200x2112"
MODELS = ("patchmatchnet", "costformer-patchmatchnet")
MIB = 1 << 20


def _measure(label, make, reps, official_depth, log, warm=None) -> dict:
    """``make()`` → a callable returning the depth (for a graph: capture it); the peak over
    ``make()`` and one call, the time and the error, or the error that stopped it. ``warm`` (or the
    callable itself) is called once before the peak is taken: a first call holds what later ones do
    not (cuDNN's benchmark tries algorithms with large workspaces, TorchScript profiles its graph),
    which at 1152x864 tripled the official module's peak (2127 against 726 MiB)."""
    rec = {"variant": label}
    try:
        if warm is not None:
            warm()
        torch.cuda.synchronize()
        e2e._empty_cache()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        fn = make()
        if warm is None:  # an eager callable: its first call warms, the second is measured
            fn()
            torch.cuda.synchronize()
            e2e._empty_cache()
            base = torch.cuda.memory_allocated()
            torch.cuda.reset_peak_memory_stats()
        torch.manual_seed(e2e.SEED)
        fn()
        torch.cuda.synchronize()
        rec["peak_above_inputs_MiB"] = (torch.cuda.max_memory_allocated() - base) / MIB
        torch.manual_seed(e2e.SEED)
        depth = fn().float()
        if official_depth is not None:
            rec["err_depth_vs_official"] = e2e.rel(depth, official_depth)
        rec["finite"] = bool(torch.isfinite(depth).all())
        del depth
        rec.update(e2e.time_cuda(fn, reps, 1))
        log(f"    {label:34s} {rec['median_ms']:8.2f} ms  {rec['peak_above_inputs_MiB']:8.0f} MiB"
            + (f"  err vs official {rec['err_depth_vs_official']:.1e}" if "err_depth_vs_official" in rec else ""))
    except torch.cuda.OutOfMemoryError as e:
        rec["error"] = f"out of memory: {str(e).splitlines()[0][:200]}"
        log(f"    {label:34s} {rec['error']}")
    except Exception as e:  # report and go on
        rec["error"] = f"{type(e).__name__}: {str(e)[:300]}"
        log(f"    {label:34s} {rec['error']}")
    e2e._empty_cache()
    return rec


def bench_size(w, h, args, models, log) -> dict:
    inputs = toy_batch(1, args.views, h, w, "cuda", seed=0)
    row = {"size": f"{w}x{h}", "pixels": w * h, "rows": []}
    log(f"  {w}x{h}, {args.views} views")
    official_depth = None
    if args.official and Path(args.official).is_file():
        run = e2e.official_module(args.official)

        def make_official():
            def f():
                with torch.no_grad():
                    return run(*inputs)
            return f
        rec = _measure("official-patchmatchnet fp32", make_official, args.reps, None, log)
        if "error" not in rec:
            torch.manual_seed(e2e.SEED)
            official_depth = make_official()().float()
        row["rows"].append({"model": "official-patchmatchnet", **rec})
    for name, model in models.items():
        for bf16 in (False, True):
            def forward(m=model, bf16=bf16):
                def f():
                    with torch.no_grad(), use_backend("auto"), torch.autocast("cuda", torch.bfloat16, enabled=bf16):
                        return m(*inputs)["depth"]
                return f

            def make_graphed(forward=forward):
                replay, out = e2e.graphed(forward())

                def f():
                    replay()
                    return out
                return f
            ref = official_depth if name == "patchmatchnet" and not bf16 else None
            dt = "bf16" if bf16 else "fp32"
            row["rows"].append({"model": name, **_measure(f"{name} {dt}", forward, args.reps, ref, log)})
            if not args.no_graphs:
                row["rows"].append({"model": name, **_measure(f"{name} {dt} graphed", make_graphed, args.reps, ref, log,
                                                              warm=forward())})
    del inputs
    e2e._empty_cache()
    return row


def ratios(doc) -> dict:
    """Our rows over the official's, per size: peak memory and time."""
    out = {}
    for size in doc["sizes"]:
        by = {r["variant"]: r for r in size["rows"] if "error" not in r}
        off = by.get("official-patchmatchnet fp32")
        if off is None:
            continue
        for label, r in by.items():
            if label.startswith("official"):
                continue
            out[f"{size['size']}/{label}/memory_over_official"] = r["peak_above_inputs_MiB"] / off["peak_above_inputs_MiB"]
            out[f"{size['size']}/{label}/time_over_official"] = r["median_ms"] / off["median_ms"]
        pmn, cf = by.get("patchmatchnet fp32"), by.get("costformer-patchmatchnet fp32")
        if pmn and cf:
            out[f"{size['size']}/costformer_over_patchmatchnet_memory"] = cf["peak_above_inputs_MiB"] / pmn["peak_above_inputs_MiB"]
        if pmn and by.get("patchmatchnet bf16"):
            out[f"{size['size']}/bf16_over_fp32_memory"] = by["patchmatchnet bf16"]["peak_above_inputs_MiB"] / pmn["peak_above_inputs_MiB"]
    return out


# ---------------------------------------------------------------- the picture
COLOURS = {"official-patchmatchnet fp32": (40, 40, 200), "patchmatchnet fp32": (200, 120, 30),
           "patchmatchnet bf16": (230, 180, 90), "costformer-patchmatchnet fp32": (40, 150, 40),
           "costformer-patchmatchnet bf16": (120, 200, 120)}


def draw(doc, path: Path) -> None:
    """Two panels, time and peak memory against megapixels, one polyline per variant (eager)."""
    import cv2

    pw, ph, m = 560, 400, 60
    img = np.full((ph + 2 * m, 2 * pw + 3 * m, 3), 255, np.uint8)
    sizes = doc["sizes"]
    xs = [s["pixels"] / 1e6 for s in sizes]
    for panel, (key, unit) in enumerate((("median_ms", "ms"), ("peak_above_inputs_MiB", "MiB"))):
        x0, y0 = m + panel * (pw + m), m
        series = {}
        for label in COLOURS:
            pts = []
            for s, x in zip(sizes, xs):
                r = next((r for r in s["rows"] if r["variant"] == label and "error" not in r), None)
                if r is not None:
                    pts.append((x, r[key]))
            if pts:
                series[label] = pts
        if not series:
            continue
        ymax = max(v for pts in series.values() for _, v in pts) * 1.1
        xmin, xmax = 0.0, max(xs) * 1.05
        def to_px(x, y):
            return int(x0 + (x - xmin) / (xmax - xmin) * pw), int(y0 + ph - y / ymax * ph)
        cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), (0, 0, 0), 1)
        for i in range(5):
            yv = ymax * i / 4
            _, py = to_px(0, yv)
            cv2.line(img, (x0, py), (x0 + pw, py), (225, 225, 225), 1)
            cv2.putText(img, f"{yv:.0f}", (x0 - 50, py + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for s, x in zip(sizes, xs):
            px, _ = to_px(x, 0)
            cv2.putText(img, s["size"], (px - 30, y0 + ph + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        title = f"{'time' if key == 'median_ms' else 'peak memory above inputs'} ({unit}), one 5-view forward"
        cv2.putText(img, title, (x0, y0 - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        for k, (label, pts) in enumerate(series.items()):
            poly = np.array([to_px(x, y) for x, y in pts], np.int32)
            wide = 6 if label.startswith("patchmatchnet") else 2  # under CostFormer's line where they coincide
            cv2.polylines(img, [poly], False, COLOURS[label], wide, cv2.LINE_AA)
            for p in poly:
                cv2.circle(img, tuple(int(v) for v in p), 3, COLOURS[label], -1, cv2.LINE_AA)
            if panel == 0:
                cv2.putText(img, label, (x0 + 10, y0 + 18 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.42, COLOURS[label], 1,
                            cv2.LINE_AA)
    cv2.putText(img, f"{doc['card']}, batch 1, no_grad, fused build (batch norm folded), no CUDA graph; image pixels",
                (m, ph + 2 * m - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (60, 60, 60), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default=SIZES, help="comma-separated WxH")
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--models", default=",".join(MODELS))
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--no-graphs", action="store_true")
    p.add_argument("--official", default=str(ROOT.parent / "shared" / "peers" / "patchmatchnet" / "module_000007.pt"))
    p.add_argument("--out", default="")
    p.add_argument("--png", default="", help="draw time and memory against size here")
    p.add_argument("--plot", default="", help="only draw --png from this JSON")
    a = p.parse_args(argv)
    if a.plot:
        if not a.png:
            p.error("--plot needs --png")
        draw(json.loads(Path(a.plot).read_text()), Path(a.png))
        return 0
    if not torch.cuda.is_available():
        print("bench_memory needs a CUDA GPU (--plot draws a JSON written before)", file=sys.stderr)
        return 2
    torch.backends.cudnn.benchmark = True
    from costformer.models.inference import fold_batchnorm

    card = torch.cuda.get_device_name()
    out = Path(a.out) if a.out else ROOT / "benchmarks" / "results" / f"memory_{card.replace(' ', '_')}.json"
    doc = {"card": card, **run_metadata(), "command": " ".join(["python"] + sys.argv), "views": a.views,
           "notes": "peak_above_inputs_MiB: max_memory_allocated during one call minus allocated before it "
                    "(weights, inputs excluded); graphed: over capture and replay; median of CUDA-event times",
           "sizes": []}
    t0 = time.time()
    models = {}
    for name in filter(None, a.models.split(",")):
        model, _ = e2e.benchmark_model(name)
        models[name] = fold_batchnorm(model.eval()).cuda()
    print(f"{card}: {a.views} views", flush=True)
    for size in a.sizes.split(","):
        w, h = map(int, size.lower().split("x"))
        doc["sizes"].append(bench_size(w, h, a, models, lambda s: print(s, flush=True)))
        doc["ratios"] = ratios(doc)
        doc["wall_s"] = time.time() - t0
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=1))
    for k, v in doc["ratios"].items():
        print(f"  {k:70s} {v:6.3f}")
    if a.png:
        draw(doc, Path(a.png))
    print(f"wrote {out} in {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
