"""The feature pyramid's top-down steps (``costformer.ops.pyramid_merge``) at PatchmatchNet's shapes:
the eager reference (the model's composition: ``F.interpolate``, the lateral 1x1 conv added in
place, the output 1x1 conv; cuDNN, channels-last maps as the model has them on a GPU),
``torch.compile`` of it, and the fused kernel, side by side, fp32 and bf16 autocast, inference;
the floor (coarse and lateral read once, out and, where kept, the merged map written once, at the
card's measured copy bandwidth); the error against the reference; the extra memory of one call.
Median of ``triton.testing.do_bench`` over inputs rotated among sets larger than the L2 cache.

    python benchmarks/bench_pyramid_merge.py --out benchmarks/results/pyramid_merge_<card>.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from costformer.ops.pyramid_merge import pyramid_merge, pyramid_merge_reference  # noqa: E402
from run_info import run_metadata  # noqa: E402

# (name, M, Cl, Co, coarse h, w, keep): the two steps of a 1152x864 image and of 1920x1056
CASES = [("1152x864 quarter (inner1/output2)", 64, 32, 32, 108, 144, True),
         ("1152x864 half (inner2/output3)", 64, 16, 16, 216, 288, False),
         ("1920x1056 half (inner2/output3)", 64, 16, 16, 264, 480, False)]


def copy_bandwidth() -> float:
    import triton.testing as tt

    x = torch.randn(256 * 1024 * 1024, device="cuda")
    y = torch.empty_like(x)
    ms = tt.do_bench(lambda: y.copy_(x), warmup=20, rep=200, return_mode="median")
    return 2 * x.numel() * 4 / (ms * 1e-3)


def rel(a, b) -> float:
    a, b = a.double(), b.double()
    return ((a - b).norm() / b.norm().clamp_min(1e-30)).item()


def main(argv=None) -> int:
    import triton.testing as tt

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--compile", action="store_true", help="also torch.compile of the reference (slow to compile)")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("bench_pyramid_merge needs a CUDA GPU", file=sys.stderr)
        return 2
    torch.backends.cudnn.benchmark = True
    bw = copy_bandwidth()
    card = torch.cuda.get_device_name()
    print(f"{card}: copy bandwidth {bw / 1e9:.0f} GB/s")
    rows = []
    for name, m, cl, co, h, w, keep in CASES:
        inner = torch.nn.Conv2d(cl, m, 1).cuda().to(memory_format=torch.channels_last)
        output = torch.nn.Conv2d(m, co, 1, bias=False).cuda().to(memory_format=torch.channels_last)
        sets = []
        per_set = (m * h * w + cl * 4 * h * w) * 4
        for _ in range(max(2, -(-3 * 50 * 2**20 // per_set))):  # > 3x a 50 MiB L2 in all
            sets.append((torch.randn(1, m, h, w, device="cuda").to(memory_format=torch.channels_last),
                         torch.randn(1, cl, 2 * h, 2 * w, device="cuda").to(memory_format=torch.channels_last)))
        params = (inner.weight, inner.bias, output.weight)
        for dtype in ("fp32", "bf16"):
            i = [0]

            def runner(fn):
                def run():
                    c, lt = sets[i[0] % len(sets)]
                    i[0] += 1
                    with torch.no_grad(), torch.autocast("cuda", torch.bfloat16, enabled=dtype == "bf16"):
                        return fn(c, lt, *params, keep)
                return run

            impls = {"eager": pyramid_merge_reference,
                     "fused": lambda *a: pyramid_merge(*a, backend="triton")}
            if args.compile:
                impls["compile"] = torch.compile(pyramid_merge_reference)
            row = {"case": name, "dtype": dtype, "M": m, "Cl": cl, "Co": co, "coarse": [h, w], "keep_merged": keep}
            c, lt = sets[0]
            with torch.no_grad():
                ref_out, ref_merged = pyramid_merge_reference(c, lt, *params, keep)  # fp32 truth
            esize = 2 if dtype == "bf16" else 4
            floor_bytes = (m * h * w + cl * 4 * h * w) * 4 + co * 4 * h * w * esize + (m * 4 * h * w * 4 if keep else 0)
            row["floor_ms"] = floor_bytes / bw * 1e3
            for label, fn in impls.items():
                run = runner(fn)
                torch.cuda.synchronize()
                base = torch.cuda.memory_allocated()
                torch.cuda.reset_peak_memory_stats()
                i[0] = 0
                out, merged = run()
                torch.cuda.synchronize()
                row[f"{label}_extra_MiB"] = (torch.cuda.max_memory_allocated() - base) / 2**20
                row[f"{label}_err"] = rel(out.float(), ref_out)
                del out, merged
                row[f"{label}_ms"] = tt.do_bench(run, warmup=25, rep=200, return_mode="median")
            row["fused_speedup"] = row["eager_ms"] / row["fused_ms"]
            rows.append(row)
            peers = "  ".join(f"{k} {row[f'{k}_ms']:.3f} ms" for k in impls)
            print(f"{name:36} {dtype}: {peers}  floor {row['floor_ms']:.3f} ms  speed-up {row['fused_speedup']:.2f}x  "
                  f"err {row['fused_err']:.1e}  extra MiB eager {row['eager_extra_MiB']:.0f} fused "
                  f"{row['fused_extra_MiB']:.0f}")
    if args.out:
        doc = {"command": "python benchmarks/bench_pyramid_merge.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               "card": card, **run_metadata(), "copy_GBps": bw / 1e9,
               "notes": "median ms of do_bench over rotated input sets; err: ‖out − ref‖/‖ref‖ against the fp32 "
                        "reference (TF32 convolutions, PyTorch's default); extra_MiB: peak above the inputs of one call",
               "rows": rows}
        Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
