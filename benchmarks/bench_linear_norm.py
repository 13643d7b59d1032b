"""The plug-ins' embeddings and heads (``embed_norm``, ``norm_head``, ``patch_*``) at the calls of one model forward.

One inference forward of the model records every call of the two ops (shapes, strides, weights,
residual); each distinct call is then replayed: the eager reference (``F.linear`` + ``F.layer_norm``),
``torch.compile`` of it (``--compile``), the fused kernel with the package's launch (64 rows a
program, 32 for the patch head; programs over each batch entry's pixels, so that a
pixel-contiguous operand, RRT's ``[B, D, H·W]`` cost read as ``[B, H·W, D]``, is read and written
along its contiguous axis), the memory floor (x read, out written, residual read, at the card's
measured copy bandwidth) and the error against the reference on the recorded inputs (a
zero-initialised REC / RER weight replaced by a random one).

    python benchmarks/bench_linear_norm.py --out benchmarks/results/linear_norm_<card>.json
    python benchmarks/bench_linear_norm.py --device cpu --height 64 --width 80   # smoke run (interpreter)
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def record_calls(model_name: str, height: int, width: int, views: int, device, bf16: bool):
    """Every ``embed_norm`` / ``norm_head`` call of one no-grad forward: a list of dicts with the
    op's name, its positional arguments (tensors cloned with their strides) and keyword arguments."""
    import torch

    from costformer import build_model, use_backend
    from costformer.models import costformer as cf
    from costformer.models.inference import fold_batchnorm
    from costformer.testing import toy_batch

    calls, seen = [], {}
    originals = {name: getattr(cf, name) for name in OPS}

    def keep(t):
        if not isinstance(t, torch.Tensor):
            return t
        c = torch.empty_strided(t.shape, t.stride(), dtype=t.dtype, device=t.device)
        c.copy_(t)
        return c

    def recorder(name):
        def call(*args, **kwargs):
            key = (name,) + tuple((tuple(a.shape), a.stride(), str(a.dtype)) if isinstance(a, torch.Tensor) else a
                                  for a in list(args) + [kwargs.get("residual")])
            if key in seen:
                seen[key]["count"] += 1
            else:
                seen[key] = dict(op=name, args=[keep(a) for a in args], kwargs={k: keep(v) for k, v in kwargs.items() if k != "site"},
                                 count=1)
                calls.append(seen[key])
            return originals[name](*args, **kwargs)
        return call

    torch.manual_seed(0)
    model = fold_batchnorm(build_model(model_name).to(device).eval())
    inputs = toy_batch(1, views, height, width, device, seed=0)
    for name in OPS:
        setattr(cf, name, recorder(name))
    try:
        with torch.no_grad(), use_backend("auto" if device.type == "cuda" else "reference"), \
                torch.autocast(device.type, torch.bfloat16, enabled=bf16):
            model(*inputs)
    finally:
        for name in OPS:
            setattr(cf, name, originals[name])
    return calls


# the recorded ops (the model's names in costformer/models/costformer.py): the position of the
# weight among their arguments and of the residual (a keyword, or the patch head's cost)
OPS = {"embed_norm": 1, "norm_head": 4, "patch_embed_norm": 1, "patch_norm_head": 4}


def _residual(call):
    return call["args"][6] if call["op"] == "patch_norm_head" else call["kwargs"].get("residual")


def describe(call) -> dict:
    a = call["args"]
    x = a[0]
    weight = a[OPS[call["op"]]]
    res = _residual(call)
    return dict(op=call["op"], calls_per_forward=call["count"], x_shape=list(x.shape), x_strides=list(x.stride()), dtype=str(x.dtype).replace("torch.", ""),
                weight=list(weight.shape), residual_strides=list(res.stride()) if res is not None else None)


def floor_bytes(call) -> int:
    a = call["args"]
    x = a[0]
    weight = a[OPS[call["op"]]]
    out_elems = x.numel() // weight.shape[1] * weight.shape[0]
    res = _residual(call)
    return x.numel() * x.element_size() + out_elems * 4 + (res.numel() * res.element_size() if res is not None else 0)


def _reason(tb, op, a, res):
    """Why the fused kernel would not run for this call (``None``: it runs)."""
    if op == "patch_embed_norm":  # (cost, weight, bias, ln_weight, ln_bias, eps, patch)
        return tb._patch_reason(a[0], a[6], a[1], a[2], a[3], a[4], a[1].shape[1])
    if op == "patch_norm_head":  # (x, ln_weight, ln_bias, eps, weight, bias, cost, patch)
        return tb._patch_reason(a[6], a[7], a[4], a[5], a[1], a[2], a[4].shape[0], a[0])
    if op == "embed_norm":  # (x, weight, bias, ln_weight, ln_bias, eps)
        return tb._linear_reason(a[0], a[1], a[2], a[3], a[4], norm_input=False)
    # norm_head: (x, ln_weight, ln_bias, eps, weight, bias)
    return tb._linear_reason(a[0], a[4], a[5], a[1], a[2], *(() if res is None else (res,)), norm_input=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="costformer-patchmatchnet")
    ap.add_argument("--height", type=int, default=864)
    ap.add_argument("--width", type=int, default=1152)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--bf16", action="store_true", help="record the calls under bf16 autocast")
    ap.add_argument("--compile", action="store_true", help="also torch.compile of the reference (slow to compile)")
    ap.add_argument("--max-calls", type=int, default=0, help="replay only the first N distinct calls (smoke runs)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    if args.device == "cpu":
        os.environ.setdefault("TRITON_INTERPRET", "1")
    import torch

    from costformer import use_backend
    from costformer.ops import transformer_block as tb
    from run_info import run_metadata

    dev = torch.device(args.device)
    cuda = dev.type == "cuda"
    backend = "auto" if cuda else "triton"
    if cuda:
        from triton.testing import do_bench

        from bench_window_attention import copy_bandwidth, graphed

        card, bw = torch.cuda.get_device_name(0), copy_bandwidth()

        def bench(fn):
            return do_bench(graphed(fn), warmup=5, rep=30, return_mode="median")
    else:
        card, bw = "cpu", float("nan")

        def bench(fn):
            fn()
            t0 = time.perf_counter()
            fn()
            return (time.perf_counter() - t0) * 1e3

    calls = record_calls(args.model, args.height, args.width, args.views, dev, args.bf16)
    if args.max_calls:
        calls = calls[:args.max_calls]
    result = dict(card=card, command=" ".join([sys.executable] + sys.argv), **run_metadata(),
                  settings=vars(args), copy_bandwidth_GBps=bw / 1e9 if cuda else None, rows=[])
    refs = {name: getattr(tb, name + "_reference") for name in OPS}
    fused = {name: getattr(tb, name) for name in OPS}
    totals = {}
    for call in calls:
        row = describe(call)
        a, kw = call["args"], call["kwargs"]
        w_at = OPS[call["op"]]
        if not a[w_at].any():  # REC / RER start at zero: their output would be the bias, hiding LN and the product
            g = torch.Generator(device="cpu").manual_seed(len(result["rows"]))
            a[w_at] = (torch.randn(a[w_at].shape, generator=g) / a[w_at].shape[1] ** 0.5).to(a[w_at])
            row["weight_randomised"] = True
        ref_fn = refs[call["op"]]
        with torch.autocast(dev.type, torch.bfloat16, enabled=args.bf16):
            ref = ref_fn(*[t.float() if isinstance(t, torch.Tensor) else t for t in a],
                         **{k: v.float() if isinstance(v, torch.Tensor) else v for k, v in kw.items()})
        row["floor_ms"] = floor_bytes(call) / bw * 1e3 if cuda else None
        res = _residual(call)
        with torch.no_grad(), use_backend(backend):
            reason = _reason(tb, call["op"], a, res)
        if reason is not None:  # the "fused" times would be the reference's
            raise SystemExit(f"{row['op']} {row['x_shape']}: the fused kernel would not run ({reason})")
        row["ms"], row["err"] = {}, {}

        def run_eager():
            with torch.no_grad(), torch.autocast(dev.type, torch.bfloat16, enabled=args.bf16):
                return ref_fn(*a, **kw)
        row["ms"]["eager"] = bench(run_eager)
        if args.compile and cuda:
            comp = torch.compile(ref_fn)

            def run_compiled():
                with torch.no_grad(), torch.autocast(dev.type, torch.bfloat16, enabled=args.bf16):
                    return comp(*a, **kw)
            row["ms"]["compile"] = bench(run_compiled)
        def run_fused():
            with torch.no_grad(), use_backend(backend), torch.autocast(dev.type, torch.bfloat16, enabled=args.bf16):
                return fused[call["op"]](*a, **kw)
        out = run_fused()
        row["err"]["fused"] = ((out.float() - ref.float()).norm() / ref.float().norm().clamp_min(1e-30)).item()
        row["ms"]["fused"] = bench(run_fused)
        for k, v in row["ms"].items():
            if isinstance(v, float):
                totals[k] = totals.get(k, 0.0) + v * call["count"]
        result["rows"].append(row)
        ms = "  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in row["ms"].items())
        floor = f"floor {row['floor_ms']:.4f}" if row["floor_ms"] is not None else ""
        errs = " ".join(f"{v:.1e}" for v in row["err"].values())
        print(f"{row['op']:<10} x{call['count']} {row['x_shape']} strides {row['x_strides']} -> {row['weight'][0]} {row['dtype']:<8} "
              f"res {row['residual_strides']} {floor}  {ms}  err {errs}", flush=True)
    result["totals_ms"] = totals
    print(f"{card}: {len(calls)} distinct calls of one forward ({args.model}, {args.width}x{args.height}); "
          "per forward (time x calls), ms: " + "  ".join(f"{k} {v:.3f}" for k, v in totals.items()), flush=True)
    if args.out:
        pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
