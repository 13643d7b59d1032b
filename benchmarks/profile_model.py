"""Where one model's inference time goes: ``torch.profiler`` over a few forwards, kernels by GPU time.

Not a benchmark (the profiler adds overhead); it says which kernels to fuse next. Same setting as
``bench_e2e.py`` (1152x864, 5 views, batch 1, ``auto`` backend, batch norm folded)::

    python benchmarks/profile_model.py --model costformer-patchmatchnet --out prof.txt
    python benchmarks/profile_model.py --device cpu --height 64 --width 80   # smoke run
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from costformer import build_model, use_backend  # noqa: E402
from costformer.models.inference import fold_batchnorm  # noqa: E402
from costformer.testing import toy_batch  # noqa: E402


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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="costformer-patchmatchnet")
    ap.add_argument("--height", type=int, default=864)
    ap.add_argument("--width", type=int, default=1152)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--rows", type=int, default=30)
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--out", default="", help="also write the tables to this file")
    args = ap.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        print("profile_model needs a CUDA GPU (or --device cpu)", file=sys.stderr)
        return 2
    torch.backends.cudnn.benchmark = True
    torch.manual_seed(0)
    model = fold_batchnorm(build_model(args.model).to(args.device).eval())
    inputs = toy_batch(1, args.views, args.height, args.width, args.device, seed=0)
    annotate_modules(model)

    def forward():
        with torch.no_grad(), use_backend(args.backend), \
                torch.autocast(args.device, torch.bfloat16, enabled=args.bf16):
            return model(*inputs)["depth"]

    for _ in range(2):  # compile the kernels, let cudnn pick its algorithms
        forward()
    activities = [torch.profiler.ProfilerActivity.CPU]
    if args.device == "cuda":
        torch.cuda.synchronize()
        activities.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=activities) as prof:
        for _ in range(args.reps):
            forward()
        if args.device == "cuda":
            torch.cuda.synchronize()
    key = "self_device_time_total" if args.device == "cuda" else "self_cpu_time_total"
    card = torch.cuda.get_device_name() if args.device == "cuda" else "cpu"
    text = [f"{args.model} {args.width}x{args.height}, {args.views} views, backend {args.backend}, "
            f"bf16 {args.bf16}, {card}; totals over {args.reps} forwards", "",
            "kernels / ops by self time:",
            prof.key_averages().table(sort_by=key, row_limit=args.rows, max_name_column_width=70)]
    if args.device == "cuda":
        text += ["", "model parts (module:...) and ops by total GPU time:",
                 prof.key_averages().table(sort_by="device_time_total", row_limit=2 * args.rows, max_name_column_width=70)]
    report = "\n".join(text)
    print(report)
    if args.out:
        Path(args.out).write_text(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
