"""PatchmatchNet's folded 2D conv blocks (``costformer.ops.conv_relu``) at their shapes in a forward:
the eager reference (the module's convolution with its bias, then the ReLU in place: cuDNN, then two
elementwise passes), ``torch.compile`` of it (``--compile``), and cuDNN's fused convolution + bias +
ReLU as the op dispatches it (under autocast, its dtype rule: ``FP32_MAX_IN_CHANNELS``), side by
side, fp32 and bf16 autocast, inference; under bf16 also the fused op in fp32 whatever the rule
says. The bf16 rows feed each block the dtype a bf16 forward gives it. The floor: input read and
output written once at the card's measured copy bandwidth. The error against the fp32 reference. Each block is timed on its own, once per call a
forward makes of it (the shapes are taken from one forward of the folded model, hooks on its
``ConvBnReLU`` blocks); the totals are per forward. Median of ``triton.testing.do_bench`` over
inputs rotated among sets larger than the L2 cache.

    python benchmarks/bench_conv_relu.py --out benchmarks/results/conv_relu_<card>.json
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

from costformer import build_model  # noqa: E402
from costformer.models import fold_batchnorm  # noqa: E402
from costformer.models.layers import ConvBnReLU  # noqa: E402
from costformer.ops.conv_relu import conv_bias_relu, conv_bias_relu_reference  # noqa: E402
from costformer.testing import toy_batch  # noqa: E402
from run_info import run_metadata  # noqa: E402
from bench_pyramid_merge import copy_bandwidth, rel  # noqa: E402


def blocks_of_a_forward(model_name: str, width: int, height: int, views: int):
    """``[(name, block, input shape, NHWC input, calls, input dtype under bf16 autocast)]``: the folded
    model's ConvBnReLU blocks as one forward calls them on the GPU."""
    model = fold_batchnorm(build_model(model_name).cuda().eval())
    seen: dict = {}

    def hook(name):
        def record(module, args):
            x = args[0]
            key = (name, tuple(x.shape))
            entry = seen.setdefault(key, [module, x.is_contiguous(memory_format=torch.channels_last), 0])
            entry[2] += 1
        return record

    handles = [m.register_forward_pre_hook(hook(n)) for n, m in model.named_modules() if isinstance(m, ConvBnReLU)]
    inputs = toy_batch(1, views, height, width, "cuda", seed=0)
    with torch.no_grad():
        model(*inputs)
    for h in handles:
        h.remove()
    dtypes = {}  # each block's input dtype in a bf16 autocast forward: the bf16 rows time the block on it

    def record_dtype(name):
        def record(module, args):
            dtypes.setdefault(name, args[0].dtype)  # (a pre-hook that returns something replaces the input)
        return record
    handles = [m.register_forward_pre_hook(record_dtype(n)) for n, m in model.named_modules() if isinstance(m, ConvBnReLU)]
    with torch.no_grad(), torch.autocast("cuda", torch.bfloat16):
        model(*inputs)
    for h in handles:
        h.remove()
    return [(name, m, shape, nhwc, calls, dtypes[name]) for (name, shape), (m, nhwc, calls) in seen.items()]


def main(argv=None) -> int:
    import triton.testing as tt

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="patchmatchnet")
    ap.add_argument("--size", default="1152x864", help="WxH of the forward whose blocks are timed")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--compile", action="store_true", help="also torch.compile of the reference (slow to compile)")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("bench_conv_relu needs a CUDA GPU", file=sys.stderr)
        return 2
    width, height = (int(v) for v in args.size.lower().split("x"))
    torch.backends.cudnn.benchmark = True  # as bench_e2e times the forwards
    bw = copy_bandwidth()
    card = torch.cuda.get_device_name()
    print(f"{card}: copy bandwidth {bw / 1e9:.0f} GB/s")
    rows = []
    totals: dict = {}
    for name, block, shape, nhwc, calls, bf16_input in blocks_of_a_forward(args.model, width, height, args.views):
        conv = block.conv
        fmt = torch.channels_last if nhwc else torch.contiguous_format
        per_set = 4 * torch.Size(shape).numel()
        sets = [torch.randn(shape, device="cuda").contiguous(memory_format=fmt)
                for _ in range(max(2, -(-3 * 50 * 2**20 // per_set)))]
        with torch.no_grad():
            ref = conv_bias_relu_reference(conv, sets[0].clone())
        out_numel = ref.numel()
        impls = {"eager": lambda x: conv_bias_relu_reference(conv, x),
                 "fused": lambda x: conv_bias_relu(conv, x, backend="cuda")}
        if args.compile:  # (a fresh cache per block: past dynamo's recompile limit a block would run eager)
            torch._dynamo.reset()
            impls["compile"] = torch.compile(lambda x: conv_bias_relu_reference(conv, x), dynamic=False)
        for dtype in ("fp32", "bf16"):
            cases = dict(impls)
            if dtype == "bf16":  # the fused op left in fp32 inside a bf16 forward
                cases["fused-in-fp32"] = impls["fused"]
            row = {"block": name, "input": list(shape), "nhwc": nhwc, "calls": calls, "dtype": dtype,
                   "input_dtype": str(torch.float32 if dtype == "fp32" else bf16_input).replace("torch.", ""),
                   "out": list(ref.shape)}
            esize = 2 if dtype == "bf16" else 4
            in_bytes = per_set if dtype == "fp32" else per_set // 4 * bf16_input.itemsize
            row["floor_ms"] = (in_bytes + out_numel * esize) / bw * 1e3
            for label, fn in cases.items():
                bf16 = dtype == "bf16" and label != "fused-in-fp32"
                i = [0]
                inputs = sets if not bf16 else [x.to(bf16_input) for x in sets]

                def run(fn=fn, bf16=bf16, inputs=inputs):
                    x = inputs[i[0] % len(inputs)]
                    i[0] += 1
                    with torch.no_grad(), torch.autocast("cuda", torch.bfloat16, enabled=bf16):
                        return fn(x)
                with torch.no_grad():
                    i[0] = 0
                    row[f"{label}_err"] = rel(run().float(), ref)
                row[f"{label}_ms"] = tt.do_bench(run, warmup=25, rep=100, return_mode="median")
                totals[(dtype, label)] = totals.get((dtype, label), 0.0) + calls * row[f"{label}_ms"]
            totals[(dtype, "floor")] = totals.get((dtype, "floor"), 0.0) + calls * row["floor_ms"]
            rows.append(row)
            peers = "  ".join(f"{k} {row[f'{k}_ms'] * 1e3:7.1f}" for k in cases)
            print(f"{name:22} {'x'.join(map(str, shape)):16} x{calls} {dtype}: {peers} us  floor "
                  f"{row['floor_ms'] * 1e3:6.1f} us  err fused {row['fused_err']:.1e}")
    summary = {f"{d}/{k}": round(v, 4) for (d, k), v in totals.items()}
    print("per forward, ms:", "  ".join(f"{k} {v:.3f}" for k, v in summary.items()))
    if args.out:
        doc = {"command": "python benchmarks/bench_conv_relu.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               "card": card, **run_metadata(), "copy_GBps": bw / 1e9,
               "notes": "median ms of do_bench over rotated input sets, one call of a block; per_forward_ms: summed "
                        "over the calls one forward makes; err: ||out - ref|| / ||ref|| against the fp32 reference "
                        "(TF32 convolutions, PyTorch's default)",
               "per_forward_ms": summary, "rows": rows}
        Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
