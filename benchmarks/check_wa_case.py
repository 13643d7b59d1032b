"""One window-attention case of ``bench_window_attention.paper_cases()`` run by parts, each
followed by a device sync, so that a fault names its kernel (with ``CUDA_LAUNCH_BLOCKING=1``,
or under ``compute-sanitizer``): the fused forward, then the fused backward, then the errors
against the fp32 reference.

    CUDA_LAUNCH_BLOCKING=1 python benchmarks/check_wa_case.py --case infer1152x864/rdact_s3_D48/damsa1_shift --dtype bfloat16
    compute-sanitizer --print-limit 5 python benchmarks/check_wa_case.py --case ... --dtype bfloat16
    python benchmarks/check_wa_case.py --all [--after NAME/DTYPE]   # every case and dtype in turn
    python benchmarks/check_wa_case.py --case ... --impl rows --grad-layout transposed --verdict

``--impl`` picks the kernels as the GPU tests do (``default``: the measured mix of
``launch_defaults.py``; ``tiles``: the tile kernels everywhere; ``rows``: the row-wise ones
everywhere), ``--grad-layout transposed`` feeds the incoming gradient with reversed strides (as
``test_gpu_paper_shapes`` does), and ``--verdict`` ends with one line ``OK``/``BAD``/``FAULT <phase>``.

With ``--all`` the first fault ends the process (a CUDA fault poisons the context) after printing
``FAIL <case>/<dtype>``; run it again with ``--after`` that name to go on (gpu_session.sh wa-debug).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", help="a name of bench_window_attention.paper_cases()")
    ap.add_argument("--dtype", default="bfloat16")
    ap.add_argument("--all", action="store_true", help="every case (large ones excluded) in fp32 and bf16")
    ap.add_argument("--after", default="", help="with --all: start after this CASE/DTYPE")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--impl", default="default", choices=["default", "tiles", "rows"])
    ap.add_argument("--grad-layout", default="contiguous", choices=["contiguous", "transposed"])
    ap.add_argument("--verdict", action="store_true", help="end with one line: OK / BAD / FAULT <phase>")
    args = ap.parse_args()
    import os

    if args.impl == "tiles":
        os.environ["COSTFORMER_WA_DEFAULTS"] = "tiles"
    elif args.impl == "rows":
        os.environ["COSTFORMER_WA_FWD"] = os.environ["COSTFORMER_WA_BWD"] = "rows"

    from bench_window_attention import paper_cases

    by_name = {c["name"]: c for c in paper_cases(include_large=False)}
    if not args.all:
        if args.case not in by_name:
            raise SystemExit(f"unknown case {args.case!r}; known: {sorted(by_name)}")
        if not args.verdict:
            check(by_name[args.case], args.dtype, args.seed, args.grad_layout)
            return 0
        phase = ["forward"]
        try:
            r = check(by_name[args.case], args.dtype, args.seed, args.grad_layout, phase)
        except Exception as e:  # noqa: BLE001 - the verdict line names the phase that raised
            print(f"FAULT {args.case} {args.dtype} {args.impl} {args.grad_layout} in {phase[0]}: {e!r}"[:400], flush=True)
            return 3
        worst = max(r["err_out"], r["err_dqkv"], r["err_dtable"])
        ok = worst < (1e-4 if args.dtype == "float32" else 2e-2)
        print(f"{'OK' if ok else 'BAD'} {args.case} {args.dtype} {args.impl} {args.grad_layout} err {worst:.1e}", flush=True)
        return 0 if ok else 1
    todo = [(name, d) for name in by_name for d in ("float32", "bfloat16")]
    if args.after:
        todo = todo[[f"{n}/{d}" for n, d in todo].index(args.after) + 1:]
    for name, d in todo:
        print(f"RUN {name}/{d}", flush=True)
        try:
            r = check(by_name[name], d, args.seed)
        except Exception as e:
            print(f"FAIL {name}/{d} {e!r}"[:300], flush=True)
            return 3
        tol = 1e-4 if d == "float32" else 2e-2
        worst = max(r["err_out"], r["err_dqkv"], r["err_dtable"])
        print(f"{'OK' if worst < tol else 'BAD'} {name}/{d} err {worst:.1e}", flush=True)
    print("ALL DONE", flush=True)
    return 0


def check(case, dtype_name, seed, grad_layout="contiguous", phase=None):
    """Forward, backward, reference; ``phase[0]`` names the part running (for the verdict)."""
    from bench_window_attention import make_inputs

    from costformer.ops import window_attention_reference
    from costformer.ops.window_attention import window_attention_triton

    dtype = getattr(torch, dtype_name)
    torch.manual_seed(seed)
    base, q, k, v, table = make_inputs(case, dtype, requires_grad=True)
    a = (q, k, v, table, case["heads"], case["window"], case["shift"])
    if grad_layout == "transposed":  # reversed strides, as test_gpu_paper_shapes feeds it
        gout = torch.randn(q.shape[::-1], dtype=dtype, device="cuda").permute(4, 3, 2, 1, 0)
    else:
        gout = torch.randn(q.shape, dtype=dtype, device="cuda")
    phase = phase if phase is not None else [""]
    report = {"case": case["name"], "dtype": dtype_name, "shape": list(q.shape), "strides": list(q.stride())}
    print(json.dumps(report), flush=True)
    phase[0] = "forward"
    out = window_attention_triton(*a)
    torch.cuda.synchronize()
    print("forward ok", flush=True)
    phase[0] = "backward"
    grads = torch.autograd.grad(out, [base, table], gout)
    torch.cuda.synchronize()
    print("backward ok", flush=True)
    phase[0] = "reference"
    ref = window_attention_reference(*a)
    ref_grads = torch.autograd.grad(ref, [base, table], gout)

    def rel(x, y):
        return ((x.float() - y.float()).norm() / y.float().norm()).item()

    report.update(err_out=rel(out, ref), err_dqkv=rel(grads[0], ref_grads[0]), err_dtable=rel(grads[1], ref_grads[1]))
    print(json.dumps(report), flush=True)
    return report


if __name__ == "__main__":
    sys.exit(main())
