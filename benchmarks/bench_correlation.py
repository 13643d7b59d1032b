"""Benchmark of the fused homography warp + correlation ops (eqs. 1-2), the variance cost and UniMVSNet's
adaptive cost.

Cases (1152x864 input, 5 views = reference + 4 sources):
  PatchmatchNet view-weighted group correlation at stages 3 (1/8, C64 G8, D32 and D48),
  2 (1/4, C32 G8 D16), 1 (1/2, C16 G4 D8); one single-view group correlation (stage 3);
  CasMVSNet variance cost at 1/4 (C32 D48), 1/2 (C16 D32), full resolution (C8 D8);
  UniMVSNet's adaptive cost (``view_adaptive_cost``, Triton only, its backward the reference's) at the same
  three shapes, with a random weight net.
Implementations: eager reference (grid_sample + reduce), torch.compile of it, fused triton,
fused cuda (its default backward), ``cuda[mode]`` for each backward mode of ``--bwd-modes``
(``COSTFORMER_CORR_BWD``: plain / split / cl; the forward is the same kernel) and
``cuda{fwd=mode}`` for each forward mode of ``--fwd-modes`` (``COSTFORMER_CORR_FWD``); float32 and
bfloat16; forward and forward+backward (feature and view-weight gradients). Reports median times (triton.testing.do_bench, rotating input sets larger than
L2), peak memory above the inputs, the memory floor (features read once, output written once,
over the device-to-device copy bandwidth measured here), relative errors against a float64
reference, and the card. Writes benchmarks/results/correlation_<card>.json.

    python benchmarks/bench_correlation.py [--quick] [--compile fp32|all|none] [--out PATH]
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from costformer.ops import correlation as corr  # noqa: E402
from costformer.ops.view_adaptive_cost import view_adaptive_cost, view_adaptive_cost_reference  # noqa: E402
from run_info import run_metadata  # noqa: E402

IMG_H, IMG_W, N_VIEWS = 864, 1152, 5

CASES = [
    # name, op, scale (1/s of 1152x864), C, G, D, hypotheses
    ("pmn_stage3_D32", "view_weighted", 8, 64, 8, 32, "random"),
    ("pmn_stage3_D48", "view_weighted", 8, 64, 8, 48, "random"),
    ("pmn_stage2", "view_weighted", 4, 32, 8, 16, "local"),
    ("pmn_stage1", "view_weighted", 2, 16, 4, 8, "local"),
    ("pmn_stage3_1view", "group", 8, 64, 8, 32, "random"),
    ("cas_stage1", "variance", 4, 32, None, 48, "planes"),
    ("cas_stage2", "variance", 2, 16, None, 32, "local"),
    ("cas_stage3", "variance", 1, 8, None, 8, "local"),
    ("uni_stage1", "adaptive", 4, 32, None, 48, "planes"),
    ("uni_stage2", "adaptive", 2, 16, None, 32, "local"),
    ("uni_stage3", "adaptive", 1, 8, None, 8, "local"),
]
CUDA_OPS = ("view_weighted", "group", "variance")  # the ops with a CUDA backend


def _rot(yaw: float, pitch: float, roll: float) -> torch.Tensor:
    cy, sy, cp, sp, cr, sr = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                              math.cos(roll), math.sin(roll))
    ry = torch.tensor([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]], dtype=torch.float64)
    rx = torch.tensor([[1, 0, 0], [0, cp, -sp], [0, sp, cp]], dtype=torch.float64)
    rz = torch.tensor([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]], dtype=torch.float64)
    return rz @ rx @ ry


def make_cameras(n_src: int, h: int, w: int, gen: torch.Generator):
    """DTU-like rig: object at 650 mm, sources orbiting it by 5-15 degrees. Returns
    ``src_projs [1, V, 4, 4]``, ``ref_proj [1, 4, 4]`` (float32, K at the h x w resolution)."""
    f = 1.8 * w
    k = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    centre = torch.tensor([0.0, 0.0, 650.0], dtype=torch.float64)

    def proj(r, t):
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3] = k @ r
        m[:3, 3] = k @ t
        return m

    ref = proj(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    srcs = []
    for i in range(n_src):
        ang = (5 + 10 * torch.rand(1, generator=gen).item()) * math.pi / 180
        sign = 1 if i % 2 == 0 else -1
        r = _rot(sign * ang, 0.3 * ang * (1 if i < 2 else -1), 0.02 * torch.randn(1, generator=gen).item())
        t = torch.tensor([0.0, 0.0, 650.0], dtype=torch.float64) - r @ centre
        srcs.append(proj(r, t))
    return torch.stack(srcs)[None].float(), ref[None].float()


def make_depth(kind: str, d: int, h: int, w: int, gen: torch.Generator) -> torch.Tensor:
    dmin, dmax = 425.0, 935.0
    if kind == "random":  # PatchmatchNet's first iteration: stratified random inverse depth per pixel
        inv = 1 / dmax + (1 / dmin - 1 / dmax) * (torch.arange(d).view(1, d, 1, 1) + torch.rand(1, d, h, w, generator=gen)) / d
        return (1 / inv).flip(1)
    if kind == "planes":  # CasMVSNet's first stage: fronto-parallel planes over the range
        return torch.linspace(dmin, dmax, d).view(1, d, 1, 1).expand(1, d, h, w).contiguous()
    ys, xs = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    base = 650 + 120 * torch.sin(3 * xs) * torch.cos(2 * ys) + 5 * torch.rand(h, w, generator=gen)
    offs = torch.linspace(-1, 1, d).view(1, d, 1, 1) * 4.0 * d
    return base.view(1, 1, h, w) + offs


def make_inputs(case, dtype, device, seed):
    name, op, scale, c, g, d, hyp = case
    gen = torch.Generator().manual_seed(seed)
    h, w = IMG_H // scale, IMG_W // scale
    v = N_VIEWS - 1
    ref = torch.randn(1, c, h, w, generator=gen)
    srcs = torch.randn(1, v, c, h, w, generator=gen)
    src_projs, ref_proj = make_cameras(v, h, w, gen)
    depth = make_depth(hyp, d, h, w, gen)
    weights = torch.rand(1, v, h, w, generator=gen) + 0.05
    # the adaptive cost's weight net (a1 [C], b1, a2, b2): mixed signs, both sides of each ReLU
    params = torch.cat([torch.randn(c, generator=gen) * 0.3, torch.tensor([0.1, 0.8, -0.2])])
    t = dict(ref=ref.to(device, dtype), srcs=srcs.to(device, dtype), src_projs=src_projs.to(device),
             ref_proj=ref_proj.to(device), depth=depth.to(device), weights=weights.to(device), groups=g,
             params=params.to(device, torch.float64 if dtype == torch.float64 else torch.float32))
    return t


def call(op, t, backend=None, fn=None):
    if op == "view_weighted":
        args = (t["ref"], t["srcs"], t["src_projs"], t["ref_proj"], t["depth"], t["groups"], t["weights"])
        f = fn or corr.view_weighted_correlation_reference
    elif op == "group":
        args = (t["ref"], t["srcs"][:, 0], t["src_projs"][:, 0], t["ref_proj"], t["depth"], t["groups"])
        f = fn or corr.group_correlation_reference
    elif op == "adaptive":
        args = (t["ref"], t["srcs"], t["src_projs"], t["ref_proj"], t["depth"], t["params"])
        f = fn or view_adaptive_cost_reference
    else:
        args = (t["ref"], t["srcs"], t["src_projs"], t["ref_proj"], t["depth"])
        f = fn or corr.variance_cost_reference
    if backend is not None:
        f = {"view_weighted": corr.view_weighted_correlation, "group": corr.group_correlation,
             "variance": corr.variance_cost, "adaptive": view_adaptive_cost}[op]
        return f(*args, backend=backend)
    return f(*args)


def grad_inputs(op, t):
    xs = [t["ref"], t["srcs"]]
    if op == "view_weighted":
        xs.append(t["weights"])
    return xs


OP_NAMES = {"view_weighted": "view_weighted_correlation", "group": "group_correlation", "variance": "variance_cost",
            "adaptive": "view_adaptive_cost"}
REFERENCES = {"view_weighted": corr.view_weighted_correlation_reference, "group": corr.group_correlation_reference,
              "variance": corr.variance_cost_reference, "adaptive": view_adaptive_cost_reference}


def auto_entries(results) -> list:
    """:mod:`costformer.ops.auto_table` entries (fused backends' times per shape) from ``results``."""
    entries = []
    for e in results:
        size = {"C": e["shape"]["C"], "D": e["shape"]["D"], "H": e["hw"][0], "W": e["hw"][1],
                "V": 1 if e["op"] == "group" else e["views"] - 1}
        if e["shape"].get("G"):
            size["G"] = e["shape"]["G"]
        fused = {b: r for b, r in e["impls"].items() if b in ("triton", "cuda") and "fwd_ms" in r}
        if fused and e["op"] in CUDA_OPS:  # the auto table orders the backends of ops that have two
            entries.append({"op": OP_NAMES[e["op"]], "dtype": e["dtype"], "size": size, "case": e["case"],
                            "fwd_ms": {b: r["fwd_ms"] for b, r in fused.items()},
                            "fwdbwd_ms": {b: r["fwdbwd_ms"] for b, r in fused.items()}})
    return entries


@contextlib.contextmanager
def backward_mode(mode, var="COSTFORMER_CORR_BWD"):
    """``var=mode`` inside (``COSTFORMER_CORR_BWD``: the CUDA backward's variant, or
    ``COSTFORMER_CORR_FWD``: the forward's); ``None`` leaves it as it is."""
    old = os.environ.get(var)
    if mode is not None:
        os.environ[var] = mode
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(var, None)
        else:
            os.environ[var] = old


def nbytes(x):
    return x.numel() * x.element_size()


def copy_bandwidth(device) -> float:
    x = torch.randn(256 * 1024 * 1024, device=device)  # 1 GiB
    y = torch.empty_like(x)
    import triton.testing as tt

    ms = tt.do_bench(lambda: y.copy_(x), warmup=20, rep=200, return_mode="median")
    del x, y
    return 2 * 1024**3 / (ms * 1e-3)


def rel(a, b):
    a, b = a.double(), b.double()
    return ((a - b).norm() / b.norm().clamp_min(1e-30)).item()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--compile", default="fp32", choices=["none", "fp32", "all"],
                    help="which dtypes get a torch.compile baseline (compiles are slow)")
    ap.add_argument("--cases", default="", help="comma-separated case names (default all)")
    ap.add_argument("--dtypes", default="float32,bfloat16")
    ap.add_argument("--skip", default="", help="comma-separated impls to leave out (e.g. triton)")
    ap.add_argument("--fwd-modes", default="all_groups;all_groups_cl",
                    help="COSTFORMER_CORR_FWD modes of the CUDA correlation forward, ';'-separated: each is an "
                         "impl cuda{fwd=MODE} (the default backward)")
    ap.add_argument("--bwd-modes", default="plain;split;cl",
                    help="COSTFORMER_CORR_BWD modes of the CUDA backward, ';'-separated: each is an impl "
                         "'cuda[mode]' beside 'cuda' (the default mode, split,cl unless the variable is set)")
    ap.add_argument("--out", default="")
    ap.add_argument("--write-auto", default="", metavar="TABLE",
                    help="write this card's measured backend order into TABLE (costformer/ops/auto_table.json)")
    args = ap.parse_args()
    import triton.testing as tt

    device = torch.device("cuda")
    card = torch.cuda.get_device_name(device)
    card_tag = re.sub(r"[^A-Za-z0-9]+", "_", card).strip("_").lower()
    bw = copy_bandwidth(device)
    print(f"card {card}; copy bandwidth {bw / 1e12:.2f} TB/s", flush=True)
    warm, rep = (5, 25) if args.quick else (10, 60)
    cases = [c for c in CASES if not args.cases or c[0] in args.cases.split(",")]
    compiled = {}
    results = []
    t_start = time.time()
    out_path = Path(args.out) if args.out else Path(__file__).resolve().parent / "results" / f"correlation_{card_tag}.json"

    def save(results):
        out_path.parent.mkdir(parents=True, exist_ok=True)
        doc = dict(card=card, **run_metadata(), command=" ".join(["python"] + sys.argv),
                   copy_bandwidth_Bps=bw, wall_s=time.time() - t_start, auto_order=corr.AUTO_ORDER,
                   notes="times are medians in ms; peak_* are bytes allocated above the inputs "
                         "(output included); err_* are relative L2 errors vs a float64 reference; "
                         "floor = what the op reads (ref, the source views it uses, depth, the weights where "
                         "it weights views) once + output written once over copy bandwidth; fwd+bwd adds those "
                         "reads again, the incoming gradient and the gradients written (the output is not needed)",
                   results=results)
        out_path.write_text(json.dumps(doc, indent=1))
        if os.environ.get("OUT"):
            Path(os.environ["OUT"], out_path.name).write_text(json.dumps(doc, indent=1))
        if args.write_auto:  # after every case, so a run stopped early keeps what it measured
            from costformer.ops import auto_table

            auto_table.write_card(args.write_auto, card, auto_entries(results), " ".join(["python"] + sys.argv))
    for case in cases:
        name, op = case[0], case[1]
        ref64 = make_inputs(case, torch.float64, device, seed=1)
        for x in grad_inputs(op, ref64):
            x.requires_grad_(True)
        out64 = call(op, ref64)
        g64 = torch.randn(out64.shape, generator=torch.Generator().manual_seed(7), dtype=torch.float64).to(device)
        grads64 = torch.autograd.grad(out64, grad_inputs(op, ref64), g64)
        for dtype in [getattr(torch, n) for n in args.dtypes.split(",")]:
            dname = str(dtype).replace("torch.", "")
            base = make_inputs(case, dtype, device, seed=1)
            in_bytes = sum(nbytes(x) for k, x in base.items() if isinstance(x, torch.Tensor))
            n_sets = max(1, min(4, math.ceil(96e6 / in_bytes)))  # rotate inputs past the 50 MB L2
            sets = [base] + [make_inputs(case, dtype, device, seed=100 + i) for i in range(n_sets - 1)]
            for s in sets:
                for x in grad_inputs(op, s):
                    x.requires_grad_(True)
            out_shape = out64.shape
            out_bytes = math.prod(out_shape) * base["ref"].element_size()
            # what the op reads (ref, the source views it uses, depth, and the weights only where it
            # weights views) once, and its output written once; the backward reads them again (the
            # forward is not kept), reads the incoming gradient (and the output where it is normalised)
            # and writes the gradients of what it read
            srcs_used = nbytes(base["srcs"]) // (base["srcs"].shape[1] if op == "group" else 1)
            weights_used = nbytes(base["weights"]) if op == "view_weighted" else 0
            reads = nbytes(base["ref"]) + srcs_used + nbytes(base["depth"]) + weights_used
            grads_written = nbytes(base["ref"]) + srcs_used + weights_used
            floor_fwd = (reads + out_bytes) / bw
            floor_bwd = floor_fwd + (reads + out_bytes + grads_written) / bw  # the backward needs no output
            gout = torch.randn(out_shape, device=device, dtype=dtype)
            entry = dict(case=name, op=op, dtype=dname, shape=dict(zip("CGD", case[3:6])),
                         hw=[IMG_H // case[2], IMG_W // case[2]], views=N_VIEWS,
                         out_bytes=out_bytes, floor_fwd_ms=floor_fwd * 1e3,
                         floor_fwdbwd_ms=floor_bwd * 1e3, impls={})
            impls = [("eager", None, None)]
            if args.compile == "all" or (args.compile == "fp32" and dtype == torch.float32):
                impls.append(("compile", None, "compile"))
            impls += [("triton", "triton", None)]
            if op in CUDA_OPS:
                impls += [("cuda", "cuda", None)]
                impls += [(f"cuda[{m}]", "cuda", m) for m in filter(None, args.bwd_modes.split(";"))]
            if op in ("view_weighted", "group"):
                impls += [(f"cuda{{fwd={m}}}", "cuda", f"fwd={m}") for m in filter(None, args.fwd_modes.split(";"))]
            impls = [i for i in impls if i[0] not in args.skip.split(",")]
            for iname, backend, special in impls:
                rec = {}
                fwd_special = special is not None and special.startswith("fwd=")
                with backward_mode(special if backend == "cuda" and not fwd_special else None), \
                        backward_mode(special[4:] if fwd_special else None, "COSTFORMER_CORR_FWD"):
                    try:
                        fn = None
                        if special == "compile":
                            key = (name, dname)  # one compile per case and dtype (static shapes)
                            if key not in compiled:
                                torch._dynamo.reset()
                                compiled[key] = torch.compile(REFERENCES[op], dynamic=False)  # static, as the others
                            fn = compiled[key]
                        counter = [0]

                        def fwd():
                            s = sets[counter[0] % len(sets)]
                            counter[0] += 1
                            return call(op, s, backend=backend, fn=fn)

                        def fwdbwd():
                            s = sets[counter[0] % len(sets)]
                            counter[0] += 1
                            o = call(op, s, backend=backend, fn=fn)
                            return torch.autograd.grad(o, grad_inputs(op, s), gout)

                        tc = time.time()
                        with torch.no_grad():
                            o = call(op, base, backend=backend, fn=fn)  # compile / warm up
                        o2 = call(op, base, backend=backend, fn=fn)
                        grads = torch.autograd.grad(o2, grad_inputs(op, base), g64.to(dtype))
                        torch.cuda.synchronize()
                        rec["first_call_s"] = time.time() - tc
                        rec["err_fwd"] = rel(o, out64)
                        rec["err_grads"] = [rel(a, b) for a, b in zip(grads, grads64)]
                        del o, o2, grads
                        torch.cuda.synchronize()
                        torch.cuda.empty_cache()
                        before = torch.cuda.memory_allocated()
                        torch.cuda.reset_peak_memory_stats()
                        with torch.no_grad():
                            o = call(op, base, backend=backend, fn=fn)
                        torch.cuda.synchronize()
                        rec["peak_fwd_bytes"] = torch.cuda.max_memory_allocated() - before
                        del o
                        torch.cuda.reset_peak_memory_stats()
                        gg = fwdbwd()
                        torch.cuda.synchronize()
                        rec["peak_fwdbwd_bytes"] = torch.cuda.max_memory_allocated() - before
                        del gg
                        with torch.no_grad():
                            rec["fwd_ms"] = tt.do_bench(fwd, warmup=warm, rep=rep, return_mode="median")
                        rec["fwdbwd_ms"] = tt.do_bench(fwdbwd, warmup=warm, rep=rep, return_mode="median")
                        rec["fwd_ms_repeat"] = tt.do_bench(fwd, warmup=warm, rep=rep, return_mode="median") \
                            if iname in ("triton", "cuda") else None
                    except Exception as exc:  # report and go on
                        rec["error"] = f"{type(exc).__name__}: {str(exc)[:400]}"
                entry["impls"][iname] = rec
                torch.cuda.empty_cache()
            e = entry["impls"].get("eager", {})
            for iname, rec in entry["impls"].items():
                if "fwd_ms" in rec and "fwd_ms" in e:
                    rec["speedup_fwd"] = e["fwd_ms"] / rec["fwd_ms"]
                    rec["speedup_fwdbwd"] = e["fwdbwd_ms"] / rec["fwdbwd_ms"]
                    rec["fwd_over_floor"] = rec["fwd_ms"] / entry["floor_fwd_ms"]
                    rec["peak_fwd_over_out"] = rec["peak_fwd_bytes"] / out_bytes
            results.append(entry)
            save(results)
            line = f"{name:18s} {dname:8s} floor {floor_fwd * 1e3:7.3f} ms |"
            for iname, rec in entry["impls"].items():
                if "fwd_ms" in rec:
                    line += f" {iname} {rec['fwd_ms']:.3f}/{rec['fwdbwd_ms']:.3f}"
                else:
                    line += f" {iname} ERR"
            print(line, flush=True)
            del sets, base
            torch.cuda.empty_cache()
        del ref64, out64, grads64
        torch.cuda.empty_cache()

    save(results)
    # summary table
    print(f"\n{card}, copy {bw / 1e12:.2f} TB/s. fwd ms / fwd+bwd ms (speedup vs eager), fwd/floor, peak/out")
    for e in results:
        for iname in [k for k in e["impls"] if k != "eager"]:
            rec = e["impls"].get(iname)
            if not rec or "fwd_ms" not in rec:
                if rec:
                    print(f"{e['case']:18s} {e['dtype']:8s} {iname:15s} {rec.get('error', '')[:120]}")
                continue
            print(f"{e['case']:18s} {e['dtype']:8s} {iname:15s} eager {e['impls']['eager']['fwd_ms']:.3f}/"
                  f"{e['impls']['eager']['fwdbwd_ms']:.3f}  {rec['fwd_ms']:.3f}/{rec['fwdbwd_ms']:.3f} "
                  f"({rec['speedup_fwd']:.1f}x/{rec['speedup_fwdbwd']:.1f}x) floor {rec['fwd_over_floor']:.1f}x "
                  f"mem {rec['peak_fwd_over_out']:.2f} err {rec['err_fwd']:.1e} "
                  f"g {max(rec['err_grads']):.1e}")
    print(f"wrote {out_path}")
    if args.write_auto:
        print(f"wrote the measured backend order for {card} into {args.write_auto}")


if __name__ == "__main__":
    main()
