"""How many (non-view) ATen ops one forward of each model runs: a device-free proxy for kernel count.

Counted under a ``TorchDispatchMode`` on the CPU, batch norm folded, eval mode. With
``--backend triton`` and ``TRITON_INTERPRET=1`` a fused op counts as one op (its Triton kernels
are not ATen ops), as it is one launch on a GPU. Views, allocations and scalar reads are not
counted (they launch nothing). What it says: how many launches CostFormer adds to its backbone;
what it cannot say: how long any of them takes (``profile_model.py`` on a GPU does that).

    TRITON_INTERPRET=1 python benchmarks/count_ops.py --backend triton
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.module_tracker import ModuleTracker

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from costformer import build_model, use_backend  # noqa: E402
from costformer.models.inference import fold_batchnorm  # noqa: E402
from costformer.testing import toy_batch  # noqa: E402

NOT_LAUNCHES = {
    "view", "_unsafe_view", "reshape", "_reshape_alias", "permute", "transpose", "transpose_", "t", "t_", "expand",
    "squeeze", "unsqueeze", "select", "slice", "split", "split_with_sizes", "unbind", "alias", "as_strided", "detach",
    "lift_fresh", "unflatten", "flatten", "narrow", "chunk", "view_as", "empty", "empty_like", "empty_strided",
    "new_empty", "new_empty_strided", "sym_size", "is_nonzero", "_local_scalar_dense", "promote_types", "result_type",
}


def _tensor_bytes(tree) -> int:
    """Bytes of the distinct tensors in ``tree`` (a view counts as the elements it spans)."""
    seen, total = set(), 0
    for t in torch.utils._pytree.tree_leaves(tree):
        if isinstance(t, torch.Tensor) and t.numel() > 1:
            key = (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape), tuple(t.stride()))
            if key not in seen:
                seen.add(key)
                total += t.numel() * t.element_size()
    return total


class CountOps(TorchDispatchMode):
    """Counts launching ops by name; with a ``tracker`` also the bytes each module's ops read and
    write (inputs + outputs, each tensor once per op: the DRAM traffic of unfused kernels)."""

    def __init__(self, tracker=None, depth: int = 3):
        super().__init__()
        self.counts: dict[str, int] = {}
        self.tracker, self.depth = tracker, depth
        self.bytes: dict[str, int] = {}

    def _part(self) -> str:
        names = [n for n in self.tracker.parents if n != "Global"]
        if not names:
            return "(top level)"
        deepest = max(names, key=lambda n: n.count("."))
        return ".".join(deepest.split(".")[1:1 + self.depth]) or "(top level)"

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        out = func(*args, **(kwargs or {}))
        if name not in NOT_LAUNCHES:
            self.counts[name] = self.counts.get(name, 0) + 1
            if self.tracker is not None:
                part = self._part()
                self.bytes[part] = self.bytes.get(part, 0) + _tensor_bytes((args, kwargs)) + _tensor_bytes(out)
        return out


def count(name: str, backend: str, height: int, width: int, views: int, bytes_depth: int = 0,
          bf16: bool = False) -> CountOps:
    torch.manual_seed(0)
    model = fold_batchnorm(build_model(name).eval())
    inputs = toy_batch(1, views, height, width, "cpu", seed=0)
    with torch.no_grad(), use_backend(backend), torch.autocast("cpu", torch.bfloat16, enabled=bf16):
        model(*inputs)  # first call: caches, lazy imports
        tracker = ModuleTracker() if bytes_depth else None
        counter = CountOps(tracker, bytes_depth)
        with (tracker or contextlib.nullcontext()), counter:
            model(*inputs)
    return counter


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="patchmatchnet,costformer-patchmatchnet")
    ap.add_argument("--backend", default="reference")
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--bytes-depth", type=int, default=0,
                    help="also sum the bytes each model part's ops read and write, parts named to this many dots")
    ap.add_argument("--bandwidth-gbs", type=float, default=0.0,
                    help="with --bytes-depth: also print bytes over this bandwidth (GB/s) as a time floor per part")
    ap.add_argument("--out", default="", help="also write the counts as JSON")
    ap.add_argument("--bf16", action="store_true", help="under bf16 autocast (the CPU's; its casts count as ops)")
    args = ap.parse_args()
    command = " ".join(["python", os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])
    if os.environ.get("TRITON_INTERPRET"):
        command = f"TRITON_INTERPRET={os.environ['TRITON_INTERPRET']} " + command
    result = {"command": command, "backend": args.backend, "bf16": args.bf16, "size": [args.height, args.width], "views": args.views, "models": {}}
    for name in filter(None, args.models.split(",")):
        counter = count(name, args.backend, args.height, args.width, args.views, args.bytes_depth, args.bf16)
        counts = counter.counts
        result["models"][name] = {"total": sum(counts.values()), "by_op": dict(sorted(counts.items(), key=lambda x: -x[1]))}
        top = ", ".join(f"{k} {v}" for k, v in list(result["models"][name]["by_op"].items())[:args.top])
        print(f"{name}: {result['models'][name]['total']} ops per forward ({args.backend}{', bf16' if args.bf16 else ''}); {top}", flush=True)
        if args.bytes_depth:
            parts = dict(sorted(counter.bytes.items(), key=lambda x: -x[1]))
            result["models"][name]["bytes_by_part"] = parts
            total = sum(parts.values())
            print(f"  bytes read + written: {total / 1e9:.2f} GB", flush=True)
            for part, b in parts.items():
                if b >= 0.01 * total:
                    floor = f"  {b / args.bandwidth_gbs / 1e6:7.2f} ms" if args.bandwidth_gbs else ""
                    print(f"    {part:55s} {b / 1e9:7.3f} GB{floor}")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
