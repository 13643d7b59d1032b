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
* per model at a tiny size, batch norm folded as ``costformer infer`` runs it (the backbone's own
  PyTorch ops still run on the CPU, so this row is an upper bound): fused launches and non-view ATen
  ops per forward, host ms, both ways.

On the CPU not a GPU figure: the real Triton launcher and the CUDA driver add their own cost per
launch. ``--device cuda`` runs the same rows on a GPU with the kernels launched for real (nothing
waits for them: the host's time is what is timed) and says how much of each row is Triton's own
launcher (``JITFunction.run``: binding the arguments, the compiled kernel's lookup, the driver
call). A launch whose specialization ran before skips it (``costformer._kernels.launch``): the
column holds what still goes through it, and the launch counts are taken with none kept.
``benchmarks/profile_model.py`` measures a forward's host against its GPU time. Each figure is the
best of several batches of calls, the two ways taking turns (a shared machine is noisy)::

    python benchmarks/host_path.py --batches 15 --json benchmarks/results/host_path_cpu.json
    python benchmarks/host_path.py --device cuda --size 1152x864 --json benchmarks/results/host_path_<card>.json
"""
from __future__ import annotations

import argparse
import collections
import importlib
import json
import os
import platform
import sys
import time
from pathlib import Path

ON_CUDA = "--device=cuda" in sys.argv or any(a == "--device" and b == "cuda" for a, b in zip(sys.argv, sys.argv[1:]))
if not ON_CUDA:  # the fused ops' Triton path under the interpreter, its launches stubbed (main)
    os.environ["TRITON_INTERPRET"] = "1"
os.environ["COSTFORMER_BACKEND"] = "triton"

import torch  # noqa: E402
import triton.runtime.interpreter as interpreter  # noqa: E402
import triton.runtime.jit as triton_jit  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import costformer.models.patchmatchnet as patchmatchnet  # noqa: E402
from costformer.models import build_model, fold_batchnorm  # noqa: E402
from costformer.models.costformer import RRT, CostTransformerLayer  # noqa: E402
from costformer.models.layers import ConvBnReLU3D  # noqa: E402
from costformer.ops import eager  # noqa: E402
from costformer.ops.triton_kernels import kernel_package  # noqa: E402
from costformer.testing import toy_batch  # noqa: E402

from run_info import run_metadata  # noqa: E402

LAUNCHES: collections.Counter = collections.Counter()
LAUNCHER_S = [0.0]  # seconds spent in Triton's own launcher (``--device cuda``)


def _count_launch(self, *args, grid, warmup, **kwargs):
    """Stands in for a Triton kernel's launch: counts it, runs nothing."""
    LAUNCHES[self.fn.__name__] += 1


_jit_run = triton_jit.JITFunction.run


def _timed_launch(self, *args, grid, warmup, **kwargs):
    """Triton's launcher, counted and timed (a real launch, on a GPU)."""
    LAUNCHES[self.fn.__name__] += 1
    t0 = time.perf_counter()
    try:
        return _jit_run(self, *args, grid=grid, warmup=warmup, **kwargs)
    finally:
        LAUNCHER_S[0] += time.perf_counter() - t0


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
    """Fused launches of one call of ``fn``: the kept launchers are forgotten first and none is kept
    during the call (``costformer._kernels.launch``), so that each launch goes through Triton's, where
    it is counted (a launch kept earlier in the same call would skip it)."""
    if not ON_CUDA:
        LAUNCHES.clear()
        fn()
        return sum(LAUNCHES.values())
    kernel_package()  # a source checkout registers kernels/ as costformer._kernels first
    launch = importlib.import_module("costformer._kernels.launch")
    launch.clear_kept_launchers()
    most = launch._MAX_KEPT
    launch._MAX_KEPT = 0
    try:
        LAUNCHES.clear()
        fn()
        torch.cuda.synchronize()
    finally:
        launch._MAX_KEPT = most
        launch.clear_kept_launchers()
    return sum(LAUNCHES.values())


def launcher_us(fn, calls: int) -> float:
    """Mean µs per call of ``fn`` spent inside Triton's launcher."""
    LAUNCHER_S[0] = 0.0
    for _ in range(calls):
        fn()
    return round(LAUNCHER_S[0] / calls * 1e6, 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="64x64", help="WxH of the whole-model rows (default 64x64)")
    ap.add_argument("--batches", type=int, default=9)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                    help="cuda: real launches on a GPU, Triton's launcher timed apart")
    ap.add_argument("--json", default="", help="also write the rows here")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    dev = args.device
    if dev == "cuda" and not torch.cuda.is_available():
        print("--device cuda needs a CUDA GPU", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    torch.manual_seed(0)
    if dev == "cuda":
        triton_jit.JITFunction.run = _timed_launch
    else:
        interpreter.InterpretedFunction.run = _count_launch
        patchmatchnet._capturing = lambda t: True  # skip the depth-range value check: the images are random
    rows = []

    def row(name, fn, calls):
        r = {"name": name, "launches": launches_of(fn), **both_ways(fn, calls, args.batches)}
        if dev == "cuda":
            r["triton_launcher_us"] = launcher_us(fn, calls)
            torch.cuda.synchronize()
        return r

    with torch.no_grad():
        layer = CostTransformerLayer(8, 2, (2, 7, 7), shifted=True).eval().to(dev)
        tokens = torch.randn(1, 48, 27, 36, 8, device=dev)  # RDACT stage 3 of 1152x864: D 48, 108x144 / 4
        rrt = RRT(8, 8).eval().to(dev)
        cost = torch.randn(1, 8, 432, 576, device=dev)  # stage 1 of 1152x864
        for name, fn in [("RDACT DASTL layer, stage 3 of 1152x864", lambda: layer(tokens)),
                         ("RRT (embed, 2 layers, head), stage 1 of 1152x864", lambda: rrt(cost))]:
            rows.append(row(name, fn, 200))
        with torch.enable_grad():  # training: forward and backward, the fused ops' formulas recorded
            layer_t = CostTransformerLayer(8, 2, (2, 7, 7), shifted=True).train().to(dev)
            block = ConvBnReLU3D(8, 8).train().to(dev)
            volume = torch.randn(1, 8, 2, 8, 8, device=dev)
            few_tokens = torch.randn(1, 4, 14, 14, 8, device=dev)  # small: the host path, not the CPU's own ops
            for name, fn in [("RDACT DASTL layer fwd+bwd, [1, 4, 14, 14, 8]",
                              lambda: layer_t(few_tokens).sum().backward()),
                             ("conv block (BatchNorm + ReLU) fwd+bwd, [1, 8, 2, 8, 8]",
                              lambda: block(volume).sum().backward())]:
                rows.append(row(name, fn, 20))
        for model_name in ("patchmatchnet", "costformer-patchmatchnet"):
            model = fold_batchnorm(build_model(model_name).eval()).to(dev)  # as infer and bench_e2e run it
            inputs = toy_batch(1, 5, h, w, dev)
            fn = (lambda m=model, x=inputs: m(*x))
            fn()
            with _AtenOps() as mode:
                n_launch = launches_of(fn)
            rows.append({**row(f"{model_name} forward {w}x{h}, 5 views", fn, 5), "launches": n_launch,
                         "aten_ops": mode.count})
    where = torch.cuda.get_device_name() + " (real launches)" if dev == "cuda" else "fused launches stubbed"
    print(f"host path, {where}, on {platform.processor() or platform.machine()} "
          f"({os.cpu_count()} cores), torch {torch.__version__}")
    print(f"{'call':<52} {'launches':>8} {'aten ops':>8} {'direct':>11} {'dispatched':>11} {'in Triton':>11}")
    for r in rows:
        unit = 1e3 if r["direct_us"] > 1e4 else 1
        u = "ms" if unit > 1 else "us"
        launcher = f"{r['triton_launcher_us'] / unit:>8.1f} {u}" if "triton_launcher_us" in r else ""
        print(f"{r['name']:<52} {r['launches']:>8} {r.get('aten_ops', ''):>8} "
              f"{r['direct_us'] / unit:>8.1f} {u} {r['dispatched_us'] / unit:>8.1f} {u} {launcher:>11}")
    pmn, cf = rows[-2]["direct_us"], rows[-1]["direct_us"]
    plugins = {"plugins_host_ms": round((cf - pmn) / 1e3, 2), "costformer_over_patchmatchnet_host": round(cf / pmn, 3)}
    print(f"the plug-ins' host share of a forward: {plugins['plugins_host_ms']:.2f} ms; CostFormer-PatchmatchNet over "
          f"PatchmatchNet, host: {plugins['costformer_over_patchmatchnet_host']:.3f}x (direct)")
    if args.json:
        doc = {"command": "python benchmarks/host_path.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               "card": torch.cuda.get_device_name() if dev == "cuda" else "cpu",
               **run_metadata(), "cpu_count": os.cpu_count(), "rows": rows, **plugins}
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
