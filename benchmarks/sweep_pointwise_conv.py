"""Launch shapes of the 1x1x1 conv kernels (``kernels/pointwise_conv.py``): forward and backward
time by voxels a program (BLOCK) and warps, fp32 and bf16, at PatchmatchNet's training shapes
(batch 4; 4/8/16 → 16/8/1 channels over 0.3-0.7 M voxels). The default ``block_for`` / NUM_WARPS
launch is flagged in each row; what it chose is in ``docs/performance.md``.

    python benchmarks/sweep_pointwise_conv.py --out benchmarks/results/pointwise_conv_launch_<card>.json

Times are CUDA-event means of 20 launches after one warm-up; ``bwd_GBps`` is the bytes the
backward must move (x and dx, dy) over its time. Each row also has every launch's error against
the reference (``err_y``, ``err_dx``, ``err_dw``: relative L2 of the forward, dx and the summed
weight gradient against :mod:`costformer.ops.pointwise_conv`'s einsum in float32).
``--device cpu`` runs one tiny shape under Triton's interpreter (a smoke test, not a timing).
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

SHAPES = [(4, 4, 16, 8 * 320 * 256), (4, 16, 8, 8 * 320 * 256), (4, 8, 1, 8 * 320 * 256),
          (4, 8, 16, 16 * 160 * 128), (4, 16, 8, 9 * 320 * 256)]  # (N, Cin, Cout, S = D·H·W)


def mean_us(fn, reps: int = 20) -> float:
    fn()
    if not torch.cuda.is_available():
        t0 = time.perf_counter()
        fn()
        return (time.perf_counter() - t0) * 1e6
    torch.cuda.synchronize()
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    for _ in range(reps):
        fn()
    end.record()
    torch.cuda.synchronize()
    return start.elapsed_time(end) / reps * 1000


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="pointwise_conv_launch.json")
    parser.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        print("needs a CUDA GPU (--device cpu: a smoke test under Triton's interpreter)", file=sys.stderr)
        return 2
    if args.device == "cpu":
        os.environ["TRITON_INTERPRET"] = "1"
    import triton

    import kernels.pointwise_conv as K

    from costformer.ops.pointwise_conv import pointwise_conv_reference

    dev = args.device
    torch.manual_seed(0)
    rows = []
    for n, cin, cout, s in (SHAPES if dev == "cuda" else [(2, 4, 16, 300)]):
        coutp = triton.next_power_of_2(cout)
        for dt in (torch.float32, torch.bfloat16):
            x = torch.randn(n, cin, s, device=dev, dtype=dt)
            dy = torch.randn(n, cout, s, device=dev, dtype=dt)
            w = torch.randn(cout, cin, device=dev)
            dx, y = torch.empty_like(x), torch.empty_like(dy)
            xr, dyr = x.float().requires_grad_(True), dy.float()
            wr = w.clone().requires_grad_(True)
            y_ref = pointwise_conv_reference(xr, wr)
            y_ref.backward(dyr)
            for block, warps in itertools.product((128, 256, 512, 1024), (2, 4, 8)):
                if block * coutp > 16384 or (dev == "cpu" and (block, warps) != (256, 4)):
                    continue
                grid = (triton.cdiv(s, block), n)
                part = torch.empty(grid[0] * n, (cin + 1) * cout, device=dev)
                bwd = mean_us(lambda: K.pointwise_conv_bwd_kernel[grid](
                    x, w, dy, dx, part, s, CIN=cin, COUT=cout, COUTP=coutp, NEED_DX=True, BLOCK=block, num_warps=warps))
                fwd = mean_us(lambda: K.pointwise_conv_fwd_kernel[grid](
                    x, w, w, y, s, CIN=cin, COUT=cout, COUTP=coutp, HAS_BIAS=False, BLOCK=block, num_warps=warps))
                moved = (2 * x.numel() + dy.numel()) * x.element_size()
                dw = part.sum(0)[: cout * cin].view(cout, cin)
                errs = {f"err_{k}": float((a.float() - b).norm() / b.norm())
                        for k, a, b in (("y", y, y_ref.detach()), ("dx", dx, xr.grad), ("dw", dw, wr.grad))}
                row = dict(n=n, cin=cin, cout=cout, s=s, dtype=str(dt).replace("torch.", ""), block=block, warps=warps,
                           bwd_us=round(bwd, 1), fwd_us=round(fwd, 1), bwd_GBps=round(moved / bwd / 1e3), **errs,
                           default=(block == K.block_for(cout) and warps == K.NUM_WARPS))
                rows.append(row)
                print(row, flush=True)
    commit = os.environ.get("COSTFORMER_COMMIT") or subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    card = torch.cuda.get_device_name(0) if dev == "cuda" else "cpu"
    doc = dict(card=card, torch=torch.__version__, triton=triton.__version__, commit=commit,
               command="python benchmarks/sweep_pointwise_conv.py " + " ".join(sys.argv[1:]), rows=rows)
    with open(args.out, "w") as f:
        json.dump(doc, f, indent=1)
    print("wrote", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
