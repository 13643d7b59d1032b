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
import json
import os
import sys
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from costformer import build_model, use_backend  # noqa: E402
from costformer.models.inference import fold_batchnorm  # noqa: E402
from costformer.testing import toy_batch  # noqa: E402

NOT_LAUNCHES = {
    "view", "_unsafe_view", "reshape", "_reshape_alias", "permute", "transpose", "transpose_", "t", "t_", "expand",
    "squeeze", "unsqueeze", "select", "slice", "split", "split_with_sizes", "unbind", "alias", "as_strided", "detach",
    "lift_fresh", "unflatten", "flatten", "narrow", "chunk", "view_as", "empty", "empty_like", "empty_strided",
    "new_empty", "new_empty_strided", "sym_size", "is_nonzero", "_local_scalar_dense",
}


class CountOps(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.counts: dict[str, int] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        if name not in NOT_LAUNCHES:
            self.counts[name] = self.counts.get(name, 0) + 1
        return func(*args, **(kwargs or {}))


def count(name: str, backend: str, height: int, width: int, views: int) -> dict[str, int]:
    torch.manual_seed(0)
    model = fold_batchnorm(build_model(name).eval())
    inputs = toy_batch(1, views, height, width, "cpu", seed=0)
    with torch.no_grad(), use_backend(backend):
        model(*inputs)  # first call: caches, lazy imports
        counter = CountOps()
        with counter:
            model(*inputs)
    return counter.counts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="patchmatchnet,costformer-patchmatchnet")
    ap.add_argument("--backend", default="reference")
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--out", default="", help="also write the counts as JSON")
    args = ap.parse_args()
    command = " ".join(["python", os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])
    if os.environ.get("TRITON_INTERPRET"):
        command = f"TRITON_INTERPRET={os.environ['TRITON_INTERPRET']} " + command
    result = {"command": command, "backend": args.backend, "size": [args.height, args.width], "views": args.views, "models": {}}
    for name in filter(None, args.models.split(",")):
        counts = count(name, args.backend, args.height, args.width, args.views)
        result["models"][name] = {"total": sum(counts.values()), "by_op": dict(sorted(counts.items(), key=lambda x: -x[1]))}
        top = ", ".join(f"{k} {v}" for k, v in list(result["models"][name]["by_op"].items())[:args.top])
        print(f"{name}: {result['models'][name]['total']} ops per forward ({args.backend}); {top}", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
