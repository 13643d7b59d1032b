"""What inference does at a size that may not fit: PatchmatchNet (shipped weights) at 3200x2112 with
10 views through ``costformer infer``'s path (batch norm folded, CUDA graphs, :class:`MemoryFallback`),
once with the whole card and once per memory cap that stands for a smaller card.

A cap is ``torch.cuda.set_per_process_memory_fraction`` set to the inputs and weights plus
``--caps`` GiB, so the allocator raises a real ``torch.OutOfMemoryError`` past it. For each run:
the fallback steps taken (the warnings ``costformer infer`` prints), the peak allocated above the
inputs, the time of the call that succeeded, and the depth's relative L2 difference from the
uncapped fp32 run; or the one-line :class:`DoesNotFit` message. ::

    python benchmarks/bench_fallback.py --out benchmarks/results/fallback_<card>.json
    python benchmarks/bench_fallback.py --width 1152 --height 864 --views 5 --caps 0.3,0.15
"""
from __future__ import annotations

import argparse
import gc
import json
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.run_info import run_metadata  # noqa: E402
from costformer.checkpoint import load_model  # noqa: E402
from costformer.eval.infer import DoesNotFit, MemoryFallback  # noqa: E402
from costformer.models.graphed import GraphedInference  # noqa: E402
from costformer.models.inference import fold_batchnorm  # noqa: E402
from costformer.testing import toy_batch  # noqa: E402

MIB = 1 << 20


def one_run(model, inputs, cap_gib: float | None, base_bytes: int) -> dict:
    """One sample through graphs + MemoryFallback under ``cap_gib`` GiB above ``base_bytes`` (None: no cap)."""
    total = torch.cuda.get_device_properties(0).total_memory
    frac = 1.0 if cap_gib is None else min(1.0, (base_bytes + cap_gib * (1 << 30)) / total)
    torch.cuda.empty_cache()
    torch.cuda.set_per_process_memory_fraction(frac)
    rec = {"cap_GiB": cap_gib}
    run = MemoryFallback(GraphedInference(model), "cuda")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for call in ("first", "second"):  # the second call replays the graph (if the first captured it)
                torch.cuda.reset_peak_memory_stats()
                torch.cuda.synchronize()
                t0 = time.perf_counter()
                torch.manual_seed(0)
                with torch.no_grad():
                    out = run(*inputs, where="view 0")
                torch.cuda.synchronize()
                rec[f"{call}_call_s"] = time.perf_counter() - t0
            rec["peak_above_inputs_MiB"] = (torch.cuda.max_memory_allocated() - base_bytes) / MIB
        rec["steps"] = [str(w.message).split("; ", 1)[-1] for w in caught if "ran out of device memory" in str(w.message)]
        rec["warnings"] = [str(w.message)[:300] for w in caught]
        rec["final"] = {"bf16": run.bf16, "scale": run.scale, "graphs": isinstance(run.model, GraphedInference)}
        rec["depth"] = out["depth"].float()
    except DoesNotFit as e:
        rec["does_not_fit"] = str(e)
    finally:
        rec["reserved_at_end_MiB"] = torch.cuda.memory_reserved() / MIB
        rec["private_pools_at_end_MiB"] = private_pool_bytes() / MIB
        if isinstance(run.model, GraphedInference):
            run.model.release()
        del run
        gc.collect()
        torch.cuda.empty_cache()
        rec["private_pools_after_release_MiB"] = private_pool_bytes() / MIB
        torch.cuda.set_per_process_memory_fraction(1.0)
    return rec


def private_pool_bytes() -> int:
    """Bytes the caching allocator holds in CUDA graphs' private pools (segments outside pool (0, 0))."""
    return sum(seg["total_size"] for seg in torch.cuda.memory_snapshot() if tuple(seg.get("segment_pool_id", (0, 0))) != (0, 0))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="patchmatchnet")
    ap.add_argument("--width", type=int, default=3200)
    ap.add_argument("--height", type=int, default=2112)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--caps", default="2.5,1.5,0.8,0.3", help="GiB above the inputs and weights, comma-separated")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print("bench_fallback needs a CUDA GPU", file=sys.stderr)
        return 2
    torch.backends.cudnn.benchmark = True
    model = fold_batchnorm(load_model(ROOT / "costformer" / "weights" / f"{args.model}.pt", map_location="cpu").cuda().eval())
    inputs = toy_batch(1, args.views, args.height, args.width, "cuda", seed=0)
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    caps = [None] + [float(c) for c in args.caps.split(",") if c]
    runs, ref = [], None
    card = torch.cuda.get_device_name()
    print(f"{args.model} {args.width}x{args.height}, {args.views} views, {card}; inputs and weights {base / MIB:.0f} MiB")
    for cap in caps:
        rec = one_run(model, inputs, cap, base)
        depth = rec.pop("depth", None)
        if depth is not None:
            if ref is None:
                ref = depth
            rec["depth_rel_vs_uncapped"] = ((depth - ref).norm() / ref.norm()).item()
            rec["finite"] = bool(torch.isfinite(depth).all())
        runs.append(rec)
        cap_s = "whole card" if cap is None else f"cap {cap:.2f} GiB"
        if "does_not_fit" in rec:
            print(f"  {cap_s:16s} DoesNotFit: {rec['does_not_fit']}")
        else:
            print(f"  {cap_s:16s} peak {rec['peak_above_inputs_MiB']:7.0f} MiB  second call {rec['second_call_s'] * 1e3:7.1f} ms  "
                  f"depth vs uncapped {rec['depth_rel_vs_uncapped']:.2e}  steps: {'; '.join(rec['steps']) or 'none'}")
        print(f"  {'':16s} graph pools held at the end {rec['private_pools_at_end_MiB']:.0f} MiB, after release "
              f"{rec['private_pools_after_release_MiB']:.0f} MiB; warnings: {rec.get('warnings', [])}")
    doc = {"benchmark": "fallback", "card": card, "model": args.model, "width": args.width, "height": args.height,
           "views": args.views, "inputs_and_weights_MiB": base / MIB, "runs": runs,
           "command": "python " + " ".join(sys.argv), **run_metadata()}
    if args.out:
        Path(args.out).write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
