"""Where one model's time goes: host time against GPU time, kernel launches, and ``torch.profiler``'s
kernels by GPU time, for one inference forward or (``--train``) one training step.

Not a benchmark (the profiler adds overhead to the tables; the timing block is measured before it,
without the profiler). Inference as in ``bench_e2e.py`` (1152x864, 5 views, batch 1, ``auto``
backend, batch norm folded); ``--train`` as its training rows (640x512, batch 4, Adam step;
``--graphs``: replayed from CUDA graphs, as ``costformer train`` runs it)::

    python benchmarks/profile_model.py --model costformer-patchmatchnet --out prof.txt
    python benchmarks/profile_model.py --model patchmatchnet --train --bf16
    python benchmarks/profile_model.py --device cpu --height 64 --width 80   # smoke run

The timing block: ``host`` is the time the Python call takes to return (it enqueues the kernels;
nothing in the forward waits for the GPU), ``GPU`` the time between CUDA events around it,
``kernel busy`` the sum of the kernels' own times and ``launches`` their count, per call. A call
whose host time is near its GPU time, with kernel busy well below, is bound by launches: a CUDA
graph removes that part, and only ``kernel busy`` is left.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from costformer import build_model, use_backend  # noqa: E402
from costformer.models.inference import fold_batchnorm  # noqa: E402
from costformer.testing import toy_batch, toy_training_batch, training_step  # noqa: E402


def annotate_modules(model: torch.nn.Module, depth: int = 3) -> None:
    """Wrap every module down to ``depth`` dots (``backbone.cost_transformers.1``, ...) in a
    ``record_function`` range of its name, so the table shows what each part of the model costs."""
    for name, module in model.named_modules():
        if not name or name.count(".") >= depth or isinstance(module, (torch.nn.ModuleDict, torch.nn.ModuleList)):
            continue
        ranges = []
        module.register_forward_pre_hook(lambda m, a, n=name, r=ranges: r.append(
            torch.autograd.profiler.record_function(f"module:{n}").__enter__()))
        module.register_forward_hook(lambda m, a, o, r=ranges: r.pop().__exit__(None, None, None))


def host_and_gpu_ms(fn, reps: int, on_cuda: bool) -> dict:
    """Median host time (the call's return) and GPU time (CUDA events around it) of ``fn``, ms."""
    host, gpu = [], []
    for _ in range(reps):
        if on_cuda:
            torch.cuda.synchronize()
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
        t0 = time.perf_counter()
        fn()
        host.append((time.perf_counter() - t0) * 1e3)
        if on_cuda:
            end.record()
            end.synchronize()
            gpu.append(start.elapsed_time(end))
    out = {"host_ms": statistics.median(host)}
    if gpu:
        out["gpu_ms"] = statistics.median(gpu)
    return out


def kernel_totals(prof, reps: int) -> dict:
    """Kernel launches (memcpy / memset included) and their summed own time per call, from the profile."""
    kernels = [e for e in prof.key_averages() if e.device_type == torch.autograd.DeviceType.CUDA
               and not e.key.startswith("module:")]  # (the module ranges' GPU spans are not kernels)
    return {"launches": sum(e.count for e in kernels) / reps,
            "kernel_busy_ms": sum(e.self_device_time_total for e in kernels) / reps / 1e3}


def kernels_by_launcher(prof, reps: int, rows: int) -> str:
    """A table of GPU time by what launched it: the op that made each kernel's launch, with its
    autograd node in a backward (``ConvolutionBackward0``) or the model part in a forward (a
    convolution with its first two operands' shapes: input and weight forward, output gradient and
    input backward), and the kernel's name. Op by op only: a CUDA graph's replay has one launcher."""
    totals: dict[tuple[str, str, str], list[float]] = {}
    for e in prof.events():
        if not getattr(e, "kernels", None):
            continue
        where, parent = "forward", e.cpu_parent
        while parent is not None:
            if parent.name.startswith("autograd::engine::evaluate_function: "):
                where = parent.name.removeprefix("autograd::engine::evaluate_function: ")
                break
            if parent.name.startswith("module:") and where == "forward":
                where = parent.name
            parent = parent.cpu_parent
        op = e.name
        if "conv" in op and getattr(e, "input_shapes", None):  # which convolution: its first two operands' shapes
            op += " " + " ".join("x".join(map(str, shape)) for shape in e.input_shapes[:2])
        for k in e.kernels:
            t = totals.setdefault((where, op, k.name[:60]), [0.0, 0])
            t[0] += k.duration / reps / 1e3
            t[1] += 1 / reps
    lines = [f"{'ms/call':>8} {'launches':>8}  {'where':44} {'op (a convolution: its first two operands)':60} kernel"]
    for (where, op, kernel), (ms, n) in sorted(totals.items(), key=lambda kv: -kv[1][0])[:rows]:
        lines.append(f"{ms:8.3f} {n:8.1f}  {where[:44]:44} {op[:60]:60} {kernel}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="costformer-patchmatchnet")
    ap.add_argument("--train", action="store_true", help="one training step instead of an inference forward")
    ap.add_argument("--height", type=int, default=0, help="default 864 (inference), 512 (--train)")
    ap.add_argument("--width", type=int, default=0, help="default 1152 (inference), 640 (--train)")
    ap.add_argument("--batch", type=int, default=0, help="default 1 (inference), 4 (--train)")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--rows", type=int, default=30)
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--graphs", action="store_true", help="with --train: the step replayed from CUDA graphs "
                    "(costformer.training_step), as costformer train runs it")
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--out", default="", help="also write the tables to this file")
    args = ap.parse_args()
    args.height = args.height or (512 if args.train else 864)
    args.width = args.width or (640 if args.train else 1152)
    args.batch = args.batch or (4 if args.train else 1)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("profile_model needs a CUDA GPU (or --device cpu)", file=sys.stderr)
        return 2
    on_cuda = args.device == "cuda"
    torch.backends.cudnn.benchmark = True
    torch.manual_seed(0)
    if args.train:
        model = build_model(args.model).to(args.device).train()
        batch = toy_training_batch(args.batch, args.views, args.height, args.width, args.device, seed=1)
        stepper, one_step = training_step(model, batch, bf16=args.bf16, cuda_graphs=args.graphs)

        def call():
            with use_backend(args.backend):
                return one_step()
    else:
        model = fold_batchnorm(build_model(args.model).to(args.device).eval())
        inputs = toy_batch(args.batch, args.views, args.height, args.width, args.device, seed=0)

        def call():
            with torch.no_grad(), use_backend(args.backend), \
                    torch.autocast(args.device, torch.bfloat16, enabled=args.bf16):
                return model(*inputs)["depth"]

    if args.graphs and not (args.train and on_cuda):
        ap.error("--graphs profiles a training step on a CUDA device (--train)")
    for _ in range(2):  # compile the kernels, let cudnn pick its algorithms (and capture, with --graphs)
        call()
    times = host_and_gpu_ms(call, max(args.reps, 5), on_cuda)  # before the profiler's hooks
    annotate_modules(model)
    activities = [torch.profiler.ProfilerActivity.CPU]
    if on_cuda:
        torch.cuda.synchronize()
        activities.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=activities, record_shapes=not args.graphs) as prof:
        for _ in range(args.reps):
            call()
        if on_cuda:
            torch.cuda.synchronize()
    if on_cuda:
        times.update(kernel_totals(prof, args.reps))
    key = "self_device_time_total" if on_cuda else "self_cpu_time_total"
    card = torch.cuda.get_device_name() if on_cuda else "cpu"
    what = ("graphed training step" if args.graphs else "training step") if args.train else "forward"
    timing = "  ".join(f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}" for k, v in times.items())
    text = [f"{args.model} {what} {args.width}x{args.height}, batch {args.batch}, {args.views} views, "
            f"backend {args.backend}, bf16 {args.bf16}, {card}; tables total {args.reps} calls", "",
            f"per {what} (no profiler): {timing}", "",
            "kernels / ops by self time:",
            prof.key_averages().table(sort_by=key, row_limit=args.rows, max_name_column_width=70)]
    if on_cuda:
        text += ["", "model parts (module:...) and ops by total GPU time:",
                 prof.key_averages().table(sort_by="device_time_total", row_limit=2 * args.rows, max_name_column_width=70)]
        if not args.graphs:
            text += ["", "GPU time by launcher (the op, its autograd node or model part, the kernel), per call:",
                     kernels_by_launcher(prof, args.reps, 2 * args.rows)]
    report = "\n".join(text)
    print(report)
    if args.out:
        Path(args.out).write_text(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
