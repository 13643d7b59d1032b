"""What bf16 autocast buys, part by part: one model's inference forward (or ``--train``: training
step) profiled in fp32 and in bf16 in one process, its GPU time grouped by what launched it, and
how much faster bf16 could be at most given the parts it did not move.

Each group is one launcher: a fused kernel by its name (Triton's and ours do not change name with
the dtype), else the ATen / custom op with its first operands' shapes (a convolution's kernel name
changes with the dtype, its op and shapes do not), inside the innermost model part that ran it.
Per group: fp32 ms, bf16 ms and bf16 / fp32; groups only bf16 has are its casts. The summary:

* ``kernel busy``: the summed kernels' own time per call (what a CUDA graph's replay is left with);
* ``unmoved``: fp32 time in groups that bf16 made less than 10 % faster (or slower);
* ``bound``: the speed-up bf16 would give if every other group took half its fp32 time and the
  unmoved ones and the casts stayed as measured — the most that halving the bytes can give here
  (Amdahl); against it, the measured ``kernel busy`` ratio and the timed ratio (graphed inference).

    python benchmarks/bf16_account.py --model patchmatchnet --json benchmarks/results/bf16_account_<card>.json
    python benchmarks/bf16_account.py --device cpu --height 64 --width 80     # smoke run (CPU ops)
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

from costformer import build_model, use_backend  # noqa: E402
from costformer.models.inference import fold_batchnorm  # noqa: E402
from costformer.testing import toy_batch, toy_training_batch, training_step  # noqa: E402
from profile_model import annotate_modules, host_and_gpu_ms  # noqa: E402
from run_info import run_metadata  # noqa: E402

UNMOVED = 0.9  # bf16 / fp32 at or above this: the group did not get faster


def _launcher(event) -> str:
    """The group of a profiler event that launched kernels: model part, then op or kernel name."""
    where, parent = "", event.cpu_parent
    while parent is not None:
        if parent.name.startswith("autograd::engine::evaluate_function: ") and not where:
            where = parent.name.removeprefix("autograd::engine::evaluate_function: ")
        if parent.name.startswith("module:"):
            where = parent.name.removeprefix("module:") + (f" / {where}" if where else "")
            break
        parent = parent.cpu_parent
    op = event.name
    if op.startswith(("cu", "cuda")) or "triton" in op.lower():  # a raw launch: the kernel names itself
        return f"{where}  {event.kernels[0].name[:60]}"
    shapes = getattr(event, "input_shapes", None) or []
    dims = " ".join("x".join(map(str, s)) for s in shapes[:2] if s)
    return f"{where}  {op} {dims}".rstrip()


def profile_groups(call, reps: int, on_cuda: bool) -> tuple[dict, float]:
    """``({group: ms per call}, kernel busy ms per call)`` of ``call`` under the profiler."""
    activities = [torch.profiler.ProfilerActivity.CPU]
    if on_cuda:
        activities.append(torch.profiler.ProfilerActivity.CUDA)
        torch.cuda.synchronize()
    with torch.profiler.profile(activities=activities, record_shapes=True) as prof:
        for _ in range(reps):
            call()
        if on_cuda:
            torch.cuda.synchronize()
    groups: dict[str, float] = {}
    for e in prof.events():
        kernels = getattr(e, "kernels", None)
        if on_cuda and kernels:
            groups[_launcher(e)] = groups.get(_launcher(e), 0.0) + sum(k.duration for k in kernels) / reps / 1e3
        elif not on_cuda and e.cpu_parent is not None and e.cpu_parent.name.startswith("module:") \
                and e.name.startswith("aten::"):  # the CPU smoke run: ops directly under a model part
            groups[_launcher(e)] = groups.get(_launcher(e), 0.0) + e.self_cpu_time_total / reps / 1e3
    return groups, sum(groups.values())


def timed_ms(call, reps: int, on_cuda: bool) -> float:
    """Median ms of ``call`` (:func:`profile_model.host_and_gpu_ms`: CUDA events on a GPU, the host
    clock on the CPU)."""
    times = host_and_gpu_ms(call, reps, on_cuda)
    return times["gpu_ms"] if on_cuda else times["host_ms"]


def make_call(model_name: str, train: bool, bf16: bool, size, batch: int, views: int, device: str, graphs: bool):
    """A no-argument call of one forward / training step, the model annotated by part; with
    ``graphs`` on a GPU also a second call replaying it from a CUDA graph (``None`` otherwise)."""
    torch.manual_seed(0)
    w, h = size
    if train:
        model = build_model(model_name).to(device).train()
        data = toy_training_batch(batch, views, h, w, device, seed=1)
        _, step = training_step(model, data, bf16=bf16)
        _, graphed = training_step(build_model(model_name).to(device).train(), data, bf16=bf16, cuda_graphs=True) \
            if graphs else (None, None)
        annotate_modules(model)
        return step, graphed
    model = fold_batchnorm(build_model(model_name).to(device).eval())
    inputs = toy_batch(batch, views, h, w, device, seed=0)

    def call():
        with torch.no_grad(), use_backend("auto"), torch.autocast(device, torch.bfloat16, enabled=bf16):
            return model(*inputs)["depth"]

    graphed = None
    if graphs:
        from costformer.models.graphed import GraphedInference

        replay = GraphedInference(lambda *x: model(*x)["depth"])

        def graphed():
            with torch.no_grad(), use_backend("auto"), torch.autocast(device, torch.bfloat16, enabled=bf16):
                return replay(*inputs)
    for _ in range(2):
        call()
    annotate_modules(model)
    return call, graphed


def account(model_name: str, train: bool, size, batch: int, views: int, device: str, reps: int) -> dict:
    on_cuda = device == "cuda"
    per_dtype = {}
    for name, bf16 in (("fp32", False), ("bf16", True)):
        call, graphed = make_call(model_name, train, bf16, size, batch, views, device, graphs=on_cuda)
        for _ in range(2):
            call()
            if graphed is not None:
                graphed()
        timed = timed_ms(graphed or call, max(reps, 5), on_cuda)
        groups, busy = profile_groups(call, reps, on_cuda)
        per_dtype[name] = {"timed_ms": timed, "graphed": graphed is not None, "kernel_busy_ms": busy, "groups": groups}
    f, b = per_dtype["fp32"], per_dtype["bf16"]
    names = sorted(set(f["groups"]) | set(b["groups"]), key=lambda k: -max(f["groups"].get(k, 0), b["groups"].get(k, 0)))
    rows, unmoved, moved, casts = [], 0.0, 0.0, 0.0
    for k in names:
        a, c = f["groups"].get(k, 0.0), b["groups"].get(k, 0.0)
        if a == 0.0:
            casts += c
        elif c >= UNMOVED * a:
            unmoved += a
        else:
            moved += a
        rows.append({"group": k, "fp32_ms": round(a, 4), "bf16_ms": round(c, 4),
                     "bf16_over_fp32": round(c / a, 3) if a else None})
    unmoved_bf16 = sum(r["bf16_ms"] for r in rows if r["fp32_ms"] and r["bf16_ms"] >= UNMOVED * r["fp32_ms"])
    bound = f["kernel_busy_ms"] / (unmoved_bf16 + moved / 2 + casts) if f["kernel_busy_ms"] else None
    return {"model": model_name, "train": train, "size": list(size), "batch": batch, "views": views,
            "fp32_timed_ms": round(f["timed_ms"], 3), "bf16_timed_ms": round(b["timed_ms"], 3),
            "timed_speedup": round(f["timed_ms"] / b["timed_ms"], 3), "graphed": f["graphed"],
            "fp32_kernel_busy_ms": round(f["kernel_busy_ms"], 3), "bf16_kernel_busy_ms": round(b["kernel_busy_ms"], 3),
            "kernel_busy_speedup": round(f["kernel_busy_ms"] / b["kernel_busy_ms"], 3) if b["kernel_busy_ms"] else None,
            "unmoved_fp32_ms": round(unmoved, 3), "unmoved_bf16_ms": round(unmoved_bf16, 3),
            "moved_fp32_ms": round(moved, 3), "casts_bf16_ms": round(casts, 3),
            "bound_if_moved_halve": round(bound, 3) if bound else None, "groups": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="patchmatchnet", help="comma-separated model names")
    ap.add_argument("--train", action="store_true", help="a training step (graphed for the timing) instead")
    ap.add_argument("--height", type=int, default=0, help="default 864 (inference), 512 (--train)")
    ap.add_argument("--width", type=int, default=0, help="default 1152 (inference), 640 (--train)")
    ap.add_argument("--batch", type=int, default=0, help="default 1 (inference), 4 (--train)")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--rows", type=int, default=25, help="groups printed per model")
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("bf16_account needs a CUDA GPU (or --device cpu)", file=sys.stderr)
        return 2
    torch.backends.cudnn.benchmark = True
    size = (args.width or (640 if args.train else 1152), args.height or (512 if args.train else 864))
    batch = args.batch or (4 if args.train else 1)
    card = torch.cuda.get_device_name() if args.device == "cuda" else "cpu"
    results = []
    for name in [m for m in args.model.split(",") if m]:
        r = account(name, args.train, size, batch, args.views, args.device, args.reps)
        results.append(r)
        what = "training step" if args.train else "forward"
        print(f"\n{name} {what} {size[0]}x{size[1]}, batch {batch}, {args.views} views, {card}")
        print(f"  timed{' (graphed)' if r['graphed'] else ''}: fp32 {r['fp32_timed_ms']:.2f} ms, bf16 "
              f"{r['bf16_timed_ms']:.2f} ms: {r['timed_speedup']:.2f}x")
        print(f"  kernel busy: fp32 {r['fp32_kernel_busy_ms']:.2f} ms, bf16 {r['bf16_kernel_busy_ms']:.2f} ms: "
              f"{r['kernel_busy_speedup']}x")
        print(f"  unmoved by bf16 (>= {UNMOVED:.0%} of fp32): {r['unmoved_fp32_ms']:.2f} ms fp32 -> "
              f"{r['unmoved_bf16_ms']:.2f} bf16; moved {r['moved_fp32_ms']:.2f} ms fp32; bf16's casts "
              f"{r['casts_bf16_ms']:.2f} ms; bound if the moved halve: {r['bound_if_moved_halve']}x")
        print(f"  {'fp32 ms':>8} {'bf16 ms':>8} {'ratio':>6}  group")
        for g in r["groups"][:args.rows]:
            ratio = f"{g['bf16_over_fp32']:.2f}" if g["bf16_over_fp32"] is not None else "cast"
            print(f"  {g['fp32_ms']:8.3f} {g['bf16_ms']:8.3f} {ratio:>6}  {g['group'][:110]}")
    if args.json:
        doc = {"command": "python benchmarks/bf16_account.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               "card": card, **run_metadata(), "unmoved_threshold": UNMOVED, "results": results}
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
