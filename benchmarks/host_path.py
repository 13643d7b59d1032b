"""The host's own share of an inference forward, measured on the CPU: what the Python and the
PyTorch dispatch cost before each fused kernel's launch.

Without CUDA graphs a forward of CostFormer-PatchmatchNet is bound by its host (on an H200 at
1152x864: 51.3 ms op by op against 15.2 ms replayed from a graph). This benchmark times that host
path on any machine: the fused ops run their Triton path (``COSTFORMER_BACKEND=triton``, Triton's
interpreter) with every kernel launch replaced by a counter, so nothing is computed by the fused
kernels and what is timed is the code in front of them. Printed side by side:

* per plug-in layer (a DASTL of RDACT at stage 3 of 1152x864, an RRT at stage 1): the fused ops
  called straight through to their implementations in plain eager code (:mod:`costformer.ops.eager`,
  the default) against through the dispatcher (the custom ops as ``torch.compile`` sees them);
* training, forward and backward: the DASTL layer and a conv block (its fused BatchNorm + ReLU),
  the same two ways (straight through: the op's own autograd formula in a plain Function);
* per model at a tiny size (the backbone's own PyTorch ops still run on the CPU, so this row is an
  upper bound): fused launches and non-view ATen ops per forward, host ms, both ways.

Not a GPU figure: the real Triton launcher and the CUDA driver add their own cost per launch
(``benchmarks/profile_model.py`` on a GPU measures host against GPU time). Each figure is the best
of several batches of calls, the two ways taking turns (a shared 2-core machine is noisy)::

    python benchmarks/host_path.py --batches 15 --json benchmarks/results/host_path_cpu.json
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ["TRITON_INTERPRET"] = "1"
os.environ["COSTFORMER_BACKEND"] = "triton"

import torch  # noqa: E402
import triton.runtime.interpreter as interpreter  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import costformer.models.patchmatchnet as patchmatchnet  # noqa: E402
from costformer.models import build_model  # noqa: E402
from costformer.models.costformer import RRT, CostTransformerLayer  # noqa: E402
from costformer.models.layers import ConvBnReLU3D  # noqa: E402
from costformer.ops import eager  # noqa: E402
from costformer.testing import toy_batch  # noqa: E402

from run_info import run_metadata  # noqa: E402

LAUNCHES: collections.Counter = collections.Counter()


def _count_launch(self, *args, grid, warmup, **kwargs):
    """Stands in for a Triton kernel's launch: counts it, runs nothing."""
    LAUNCHES[self.fn.__name__] += 1


class _AtenOps(TorchDispatchMode):
    """Counts the non-view ATen ops a call runs (each at least one kernel on a GPU)."""

    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not func.is_view and func.namespace == "aten":
            self.count += 1
        return func(*args, **(kwargs or {}))


def _mean_us(fn, calls: int) -> float:
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - t0) / calls * 1e6


def both_ways(fn, calls: int, batches: int) -> dict:
    """``fn``'s host µs with the fused ops called directly and through the dispatcher: the best
    mean of ``batches`` batches of ``calls`` calls each way, the two ways taking turns (a slow spell
    of a shared machine falls on both)."""
    real = eager.direct_ok, eager.direct_autograd_ok

    def dispatched():
        eager.direct_ok = eager.direct_autograd_ok = lambda op, args: False
        try:
            return _mean_us(fn, calls)
        finally:
            eager.direct_ok, eager.direct_autograd_ok = real

    fn()
    times = {"direct_us": [], "dispatched_us": []}
    for _ in range(batches):
        times["direct_us"].append(_mean_us(fn, calls))
        times["dispatched_us"].append(dispatched())
    return {k: round(min(v), 1) for k, v in times.items()}


def launches_of(fn) -> int:
    LAUNCHES.clear()
    fn()
    return sum(LAUNCHES.values())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="64x64", help="WxH of the whole-model rows (default 64x64)")
    ap.add_argument("--batches", type=int, default=9)
    ap.add_argument("--json", default="", help="also write the rows here")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    torch.set_num_threads(1)
    torch.manual_seed(0)
    interpreter.InterpretedFunction.run = _count_launch
    patchmatchnet._capturing = lambda t: True  # skip the depth-range value check: the images are random
    rows = []
    with torch.no_grad():
        layer = CostTransformerLayer(8, 2, (2, 7, 7), shifted=True).eval()
        tokens = torch.randn(1, 48, 27, 36, 8)  # RDACT stage 3 of 1152x864: D 48, 108x144 / 4
        rrt = RRT(8, 8).eval()
        cost = torch.randn(1, 8, 432, 576)  # stage 1 of 1152x864
        for name, fn in [("RDACT DASTL layer, stage 3 of 1152x864", lambda: layer(tokens)),
                         ("RRT (embed, 2 layers, head), stage 1 of 1152x864", lambda: rrt(cost))]:
            rows.append({"name": name, "launches": launches_of(fn), **both_ways(fn, 200, args.batches)})
        with torch.enable_grad():  # training: forward and backward, the fused ops' formulas recorded
            layer_t = CostTransformerLayer(8, 2, (2, 7, 7), shifted=True).train()
            block = ConvBnReLU3D(8, 8).train()
            volume = torch.randn(1, 8, 2, 8, 8)
            few_tokens = torch.randn(1, 4, 14, 14, 8)  # small: the host path, not the CPU's own ops
            for name, fn in [("RDACT DASTL layer fwd+bwd, [1, 4, 14, 14, 8]",
                              lambda: layer_t(few_tokens).sum().backward()),
                             ("conv block (BatchNorm + ReLU) fwd+bwd, [1, 8, 2, 8, 8]",
                              lambda: block(volume).sum().backward())]:
                rows.append({"name": name, "launches": launches_of(fn), **both_ways(fn, 20, args.batches)})
        for model_name in ("patchmatchnet", "costformer-patchmatchnet"):
            model = build_model(model_name).eval()
            inputs = toy_batch(1, 5, h, w)
            fn = (lambda m=model, x=inputs: m(*x))
            with _AtenOps() as mode:
                n_launch = launches_of(fn)
            rows.append({"name": f"{model_name} forward {w}x{h}, 5 views", "launches": n_launch,
                         "aten_ops": mode.count, **both_ways(fn, 5, args.batches)})
    print(f"host path, fused launches stubbed, on {platform.processor() or platform.machine()} "
          f"({os.cpu_count()} cores), torch {torch.__version__}")
    print(f"{'call':<52} {'launches':>8} {'aten ops':>8} {'direct':>11} {'dispatched':>11}")
    for r in rows:
        unit = 1e3 if r["direct_us"] > 1e4 else 1
        u = "ms" if unit > 1 else "us"
        print(f"{r['name']:<52} {r['launches']:>8} {r.get('aten_ops', ''):>8} "
              f"{r['direct_us'] / unit:>8.1f} {u} {r['dispatched_us'] / unit:>8.1f} {u}")
    if args.json:
        doc = {"command": "python benchmarks/host_path.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               **run_metadata(), "cpu_count": os.cpu_count(), "rows": rows}
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
