"""One launch variant of the fused attention-block kernel on one layer shape, alone in its process:
the error against the fp32 reference, or the fault it raises (run with CUDA_LAUNCH_BLOCKING=1 so a
bad access is reported by the launch that made it, not by a later call).

    python benchmarks/check_block_variant.py --case infer1152x864/rdact_s1_D8/damsa1_shift --variant 3
    python benchmarks/check_block_variant.py --list      # the variant indices
    python benchmarks/check_block_variant.py --bounds --device cpu --variant 3   # in Triton's interpreter,
        # every masked-in load and store checked against its launch's tensors (check_wa_bounds.py); slow
"""
from __future__ import annotations

import argparse
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from bench_blocks import BLOCK_ARGS, BLOCK_VARIANTS, block_cases, make_block, variant_call  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="infer1152x864/rdact_s1_D8/damsa1_shift")
    ap.add_argument("--variant", type=int, default=0, help="index into bench_blocks.BLOCK_VARIANTS")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--tiny", action="store_true", help="shrunken volume (CPU, Triton's interpreter)")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--bounds", action="store_true", help="interpreter bounds checks (implies --device cpu)")
    args = ap.parse_args()
    if args.bounds:
        args.device = "cpu"
        import check_wa_bounds  # noqa: F401 - sets TRITON_INTERPRET=1 and installs the checks
    if args.list:
        for i, v in enumerate(BLOCK_VARIANTS):
            print(i, v)
        return
    import torch

    from costformer.backend import use_backend
    from costformer.ops.transformer_block import attention_block_reference
    from costformer.ops.window_attention import _triton_kernels

    case = {c["name"]: c for c in block_cases(args.tiny)}[args.case]
    dev, dtype = torch.device(args.device), getattr(torch, args.dtype)
    var = BLOCK_VARIANTS[args.variant]
    label = ",".join(f"{k}={v}" for k, v in var.items()) or "default"
    torch.manual_seed(0)
    p, _ = make_block(case, dtype, dev)
    a = tuple(p[k] for k in BLOCK_ARGS)
    with torch.no_grad(), use_backend("reference"):
        ref = attention_block_reference(*(t.float() if isinstance(t, torch.Tensor) else t for t in a))
    kernels = _triton_kernels(dev.type)
    try:
        out = variant_call(kernels, p, case, dtype, var, dev)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        err = ((out.float() - ref).norm() / ref.norm()).item()
        print(f"OK    {args.case} {args.dtype} [{args.variant}] {label}: rel err {err:.1e}", flush=True)
    except Exception as e:  # noqa: BLE001 - the fault is the result
        print(f"FAULT {args.case} {args.dtype} [{args.variant}] {label}: {type(e).__name__}: {str(e)[:160]}", flush=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
