"""Per-layer benchmark of the fused transformer sub-layers at the paper's shapes (inference).

The fused attention block (``costformer.ops.attention_block``: LayerNorm, qkv, window attention,
output projection, residual in one kernel) is the largest single cost of fused
CostFormer-PatchmatchNet (an H100 profile: 5.5 ms per forward at 1152x864), but the
end-to-end benchmark only gives its total. This script times it per RDACT / RRT layer shape of
``bench_window_attention.paper_cases()`` (1152x864 inference), with the peers side by side:

* ``eager``     the reference composition (``F.layer_norm``, ``F.linear``, the reference window
                attention, ``F.linear``, ``+``), as the modules compute it in training;
* ``unfused``   the same composition with the fused Triton window attention (what
                ``COSTFORMER_FUSED_BLOCKS=0`` runs);
* ``compile``   ``torch.compile`` of ``eager`` (for the cases of ``--compile-cases``);
* ``fused``     the public ``attention_block`` op (the fused kernel, host cost included);
* ``graph``     the fused kernel replayed from a CUDA graph (no host cost);
* variants of the fused kernel (``--variants``: the query split, the window keys, the query
  chunk), called through the kernel module with explicit launch settings (``default``: the
  kernel's defaults, without the launch table); ``--write-table`` keeps the fastest per shape
  (``costformer/ops/block_launch_table.py``), which the public op then uses;

plus the MLP block of the same layer (``--mlp``: eager, fused), the memory floor (x, residual and
output once, weights once, over the measured copy bandwidth), the FLOPs, the error of every
fused path against the eager fp32 result on fresh random inputs, and the per-forward total
(time x calls of the layer shape in one CostFormer-PatchmatchNet forward).

    python benchmarks/bench_blocks.py [--dtypes float32,bfloat16] [--variants] [--mlp] [--out FILE]
    python benchmarks/bench_blocks.py --device cpu --tiny      # smoke run in Triton's interpreter
    python benchmarks/bench_blocks.py --once --variants --mlp  # each fused path once (profilers, compile warm-up)
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from run_info import run_metadata  # noqa: E402

# launch settings of the fused attention block tried with --variants (see kernels/window_attention/common.py, _plan)
BLOCK_VARIANTS = [
    {},
    {"block_qsplit": 2},
    {"block_qsplit": 4},
    {"block_kv": "window"},  # the fp32 default
    {"block_kv": "chunk"},   # the 16-bit default
    {"block_kv": "window", "block_qsplit": 2},
    {"block_bm": 16},
    {"block_bm": 64},
    {"bn": 64},
    {"bias": "dense"},
    {"min_k": 16},  # fp32: head dims and channels padded to 16 (an earlier version), not 8
    # occupancy (ncu on an H100: 2 programs of 4 warps per SM at 230-236 registers)
    {"block_warps": 8},
    {"block_maxnreg": 168},
    {"block_maxnreg": 128},
    # {"block_warps": 8, "block_bm": 64} faulted at RDACT stage 1 on an H100: the launcher refuses it
    # the row-wise block (one query per thread, CUDA cores)
    {"block": "rows"},
    {"block": "rows", "rows_per_sm": 4},
    {"block": "rows", "rows_per_sm": 16},
    {"block": "rows", "rows_block": 256, "rows_warps": 8},
]


def variant_label(var: dict) -> str:
    """How a launch variant is printed and keyed in the JSON: ``k=v`` pairs joined by commas."""
    return ",".join(f"{k}={v}" for k, v in var.items()) or "default"


def block_cases(tiny: bool = False):
    """The attention-block layer shapes of one CostFormer-PatchmatchNet forward at 1152x864:
    ``paper_cases()``'s inference cases with the layer's residual (DA-MSA2 has none) and ``calls``.
    ``tiny`` shrinks every volume (interpreter smoke runs)."""
    from bench_window_attention import paper_cases

    out = []
    for c in paper_cases(include_large=False):
        if not c["name"].startswith("infer"):
            continue
        c = dict(c)
        c["residual"] = "damsa2" not in c["name"]
        c["mlp"] = c["residual"]  # one MLP per layer: after DA-MSA1 (RDACT) or the MSA (RRT)
        if tiny:
            b, d, h, w = c["shape"]
            c["shape"] = (b, min(d, 4), min(h, 9), min(w, 10))
        out.append(c)
    return out


def make_block(case, dtype, device, seed=0):
    """Random inputs and weights of one layer (weights in ``dtype``, as autocast gives F.linear)."""
    import torch

    from costformer.ops import bias_table_size

    g = torch.Generator().manual_seed(seed)
    b, d, h, w = case["shape"]
    c = case["heads"] * case["head_dim"]

    def rnd(*shape, s=1.0, mean=0.0):
        return (torch.randn(*shape, generator=g) * s + mean).to(device=device, dtype=dtype)

    p = dict(
        x=rnd(b, d, h, w, c), residual=rnd(b, d, h, w, c) if case["residual"] else None,
        ln_weight=rnd(c, s=0.1, mean=1.0), ln_bias=rnd(c, s=0.1), eps=1e-5,
        qkv_weight=rnd(3 * c, c, s=c ** -0.5), qkv_bias=rnd(3 * c, s=0.02),
        proj_weight=rnd(c, c, s=c ** -0.5), proj_bias=rnd(c, s=0.02),
        bias_table=rnd(bias_table_size(case["window"]), case["heads"], s=0.5),
        num_heads=case["heads"], window_size=tuple(case["window"]), shift_size=tuple(case["shift"]),
    )
    hid = 4 * c
    m = dict(x=p["residual"] if p["residual"] is not None else p["x"], ln_weight=rnd(c, s=0.1, mean=1.0),
             ln_bias=rnd(c, s=0.1), eps=1e-5, fc1_weight=rnd(hid, c, s=c ** -0.5), fc1_bias=rnd(hid, s=0.02),
             fc2_weight=rnd(c, hid, s=hid ** -0.5), fc2_bias=rnd(c, s=0.02))
    return p, m


BLOCK_ARGS = ("x", "residual", "ln_weight", "ln_bias", "eps", "qkv_weight", "qkv_bias", "proj_weight",
              "proj_bias", "bias_table", "num_heads", "window_size", "shift_size")  # attention_block's, in order


def variant_call(kernels, p, case, dtype, var, device):
    """The fused block kernel on :func:`make_block`'s inputs ``p`` with the launch settings ``var``
    (a dict; ``{}``: the kernel's defaults, no launch table)."""
    from costformer.ops.window_attention import effective_window

    win, shift = effective_window(tuple(case["shape"][1:]), case["window"], case["shift"])
    return kernels.attention_block_forward(
        p["x"], p["residual"], p["ln_weight"], p["ln_bias"], p["eps"], p["qkv_weight"], p["qkv_bias"],
        p["proj_weight"], p["proj_bias"], p["bias_table"], case["heads"], list(win), list(shift),
        list(case["window"]), case["head_dim"] ** -0.5, dtype, kernels._freeze(var, device))


def block_floor_bytes(case, esz):
    b, d, h, w = case["shape"]
    c = case["heads"] * case["head_dim"]
    tokens = b * d * h * w
    weights = (3 * c * c + 3 * c + c * c + c + 2 * c) * esz
    return tokens * c * esz * (3 if case["residual"] else 2) + weights


def block_flops(case):
    """qkv + projection + q·kᵀ + p·v (the real window, not the padding)."""
    b, d, h, w = case["shape"]
    c = case["heads"] * case["head_dim"]
    n = math.prod(min(k, s) for k, s in zip(case["window"], (d, h, w)))
    tokens = b * d * h * w
    return 2 * tokens * (3 * c * c + c * c) + 4 * tokens * n * c


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--tiny", action="store_true", help="shrunken volumes (CPU smoke runs)")
    ap.add_argument("--dtypes", default="float32,bfloat16")
    ap.add_argument("--only", default="", help="comma-separated case names (default: every inference layer)")
    ap.add_argument("--variants", action="store_true", help="also time the fused kernel's launch variants")
    ap.add_argument("--variant-cases", default="", help="comma-separated cases of --variants (default: all)")
    ap.add_argument("--variant", action="append", default=[], metavar="LABEL",
                    help="with --variants: time only this one (a label as printed, e.g. block_qsplit=2; repeatable)")
    ap.add_argument("--once", action="store_true",
                    help="run each fused path once, untimed, without the eager peers (ncu, Triton's compile cache)")
    ap.add_argument("--mlp", action="store_true", help="also time the MLP block of each layer")
    ap.add_argument("--compile-cases", default="infer1152x864/rdact_s1_D8/damsa1_shift,infer1152x864/rrt_s1_D8_E8_shift")
    ap.add_argument("--budget-s", type=float, default=400, help="skip compile and variants once this much time has passed")
    ap.add_argument("--out", default=None)
    ap.add_argument("--write-table", default="", metavar="PATH",
                    help="with --variants: write the measured launch table (costformer/ops/block_launch_table.json)")
    args = ap.parse_args()
    unknown = set(args.variant) - {variant_label(v) for v in BLOCK_VARIANTS}
    if args.variant and args.write_table:
        ap.error("--write-table takes the best of every variant: leave out --variant")
    if unknown:
        ap.error(f"unknown --variant {sorted(unknown)}; the labels are: "
                 + " ".join(variant_label(v) for v in BLOCK_VARIANTS))

    if args.device == "cpu":
        os.environ.setdefault("TRITON_INTERPRET", "1")
    import torch
    import triton

    from costformer.backend import use_backend
    from costformer.ops.transformer_block import (
        attention_block, attention_block_reference, mlp_block, mlp_block_reference)
    from costformer.ops.window_attention import _triton_kernels, effective_window

    dev = torch.device(args.device)
    cuda = dev.type == "cuda"
    t_start = time.time()
    if cuda:
        from bench_window_attention import copy_bandwidth
        from triton.testing import do_bench

        card = torch.cuda.get_device_name(0)
        bw = copy_bandwidth()

        def bench(fn):
            return do_bench(fn, warmup=5, rep=30, return_mode="median")
    else:
        card, bw = "cpu", float("nan")

        def bench(fn):
            fn()
            t0 = time.perf_counter()
            fn()
            return (time.perf_counter() - t0) * 1e3
    if args.once:
        def bench(fn):
            fn()
            if cuda:
                torch.cuda.synchronize()
            return 0.0

    from bench_window_attention import graphed as graph_replay

    def graphed(fn):
        return fn if args.once else graph_replay(fn)

    def rel(a, b):
        return ((a.float() - b.float()).norm() / b.float().norm()).item()

    kernels = _triton_kernels(dev.type)
    cases = block_cases(args.tiny)
    if args.only:
        known = {c["name"]: c for c in cases}
        missing = [n for n in args.only.split(",") if n not in known]
        if missing:
            raise SystemExit(f"--only: unknown cases {missing}; known: {sorted(known)}")
        cases = [known[n] for n in args.only.split(",")]
    compile_cases = set() if args.once else set(filter(None, args.compile_cases.split(",")))
    variant_cases = set(filter(None, args.variant_cases.split(",")))
    result = dict(card=card, command=" ".join([sys.executable] + sys.argv), **run_metadata(),
                  copy_bandwidth_GBps=bw / 1e9, rows=[])
    print(f"card {card}, copy bandwidth {bw / 1e9:.0f} GB/s", flush=True)
    out_path = pathlib.Path(args.out) if args.out else None

    for dtype in [getattr(torch, d) for d in args.dtypes.split(",")]:
        for case in cases:
            torch.manual_seed(0)
            p, m = make_block(case, dtype, dev)
            esz = torch.finfo(dtype).bits // 8
            c = case["heads"] * case["head_dim"]
            row = dict(name=case["name"], dtype=str(dtype).replace("torch.", ""), shape=list(case["shape"]) + [c],
                       heads=case["heads"], window=case["window"], shift=case["shift"], residual=case["residual"],
                       calls_per_forward=case["calls"], floor_ms=block_floor_bytes(case, esz) / bw * 1e3,
                       gflop=block_flops(case) / 1e9, ms={}, err={})
            a = tuple(p[k] for k in BLOCK_ARGS)
            f32 = tuple(t.float() if isinstance(t, torch.Tensor) else t for t in a)
            with torch.no_grad():
                with use_backend("reference"):
                    ref = attention_block_reference(*f32)
                    if not args.once:
                        row["ms"]["eager"] = bench(lambda: attention_block_reference(*a))
                    if case["name"] in compile_cases and time.time() - t_start < args.budget_s and cuda:
                        try:
                            comp = torch.compile(attention_block_reference, dynamic=False)
                            row["err"]["compile"] = rel(comp(*a), ref)
                            row["ms"]["compile"] = bench(lambda: comp(*a))
                        except Exception as e:  # noqa: BLE001 - a peer that fails is reported, not fatal
                            row["ms"]["compile"] = f"FAILED {e!r}"[:200]
                with use_backend("triton"):
                    row["err"]["unfused"] = rel(attention_block_reference(*a), ref)
                    row["ms"]["unfused"] = bench(lambda: attention_block_reference(*a))
                    out = attention_block(*a)
                    row["err"]["fused"] = rel(out, ref)
                    row["ms"]["fused"] = bench(lambda: attention_block(*a))
                    if cuda:
                        row["ms"]["graph"] = bench(graphed(lambda: attention_block(*a)))
                if (args.variants and time.time() - t_start < args.budget_s
                        and (not variant_cases or case["name"] in variant_cases)):
                    win, _ = effective_window(tuple(case["shape"][1:]), case["window"], case["shift"])
                    row["window_eff"], row["head_dim"], row["variants"] = list(win), case["head_dim"], {}
                    for var in BLOCK_VARIANTS:
                        label = variant_label(var)
                        if args.variant and label not in args.variant:
                            continue
                        row["variants"][label] = var
                        call = (lambda var=var: variant_call(kernels, p, case, dtype, var, dev))
                        try:
                            row["err"][label] = rel(call(), ref)
                            row["ms"][label] = bench(graphed(call) if cuda else call)
                        except Exception as e:  # noqa: BLE001
                            row["ms"][label] = f"FAILED {e!r}"[:200]
                if args.mlp and case["mlp"]:
                    mn = ("x", "ln_weight", "ln_bias", "eps", "fc1_weight", "fc1_bias", "fc2_weight", "fc2_bias")
                    ma = tuple(m[k] for k in mn)
                    mref = mlp_block_reference(*(t.float() if isinstance(t, torch.Tensor) else t for t in ma))
                    if not args.once:
                        row["ms"]["mlp_eager"] = bench(lambda: mlp_block_reference(*ma))
                    with use_backend("triton"):
                        row["err"]["mlp_fused"] = rel(mlp_block(*ma), mref)
                        row["ms"]["mlp_fused"] = bench(lambda: mlp_block(*ma))
                        maybe_graphed = graphed if cuda else (lambda f: f)
                        row["ms"]["mlp_fused_graph"] = bench(maybe_graphed(lambda: mlp_block(*ma)))
            for k, v in row["err"].items():
                if not math.isfinite(v):
                    raise SystemExit(f"{case['name']} {dtype}: non-finite error for {k}")
            result["rows"].append(row)
            ms = "  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in row["ms"].items())
            print(f"{case['name']:<44} {row['dtype']:<8} x{case['calls']} floor {row['floor_ms']:.4f}  {ms}  "
                  f"err fused {row['err']['fused']:.1e}", flush=True)
            if out_path:
                out_path.write_text(json.dumps(result, indent=1))
        totals = {}
        for row in result["rows"]:
            if row["dtype"] != str(dtype).replace("torch.", ""):
                continue
            for k, v in row["ms"].items():
                if isinstance(v, float):
                    totals[k] = totals.get(k, 0.0) + v * row["calls_per_forward"]
        result.setdefault("per_forward_ms", {})[str(dtype).replace("torch.", "")] = totals
        print(f"per forward ({dtype}, time x calls, every layer shape): "
              + "  ".join(f"{k} {v:.3f}" for k, v in totals.items() if k in ("eager", "unfused", "fused", "graph",
                                                                                   "mlp_eager", "mlp_fused",
                                                                                   "mlp_fused_graph")),
              flush=True)
    if args.write_table and cuda and not args.once:
        from costformer.ops.block_launch_table import best_entries

        entries = best_entries(result["rows"], card)
        result["launch_table"] = entries
        doc = dict(card=card, command=result["command"], torch=torch.__version__, triton=triton.__version__,
                   entries=entries)
        pathlib.Path(args.write_table).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"launch table: {len(entries)} entries -> {args.write_table}", flush=True)
    if out_path:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
