"""What one training step launches, counted on the CPU: the non-view ATen ops (each at least one
kernel on a GPU) and the fused Triton kernels of a forward, loss and backward, per model, and what the
CostFormer plug-in adds to its backbone, op by op.

The fused ops run their Triton path (``COSTFORMER_BACKEND=triton``) under Triton's interpreter, as
on a GPU but slowly, so the sizes are tiny (default 40x32, batch 1, 3 views: about 12 minutes on
2 cores). The counts do not depend on the card; a GPU step also has cuDNN's and cuBLAS's own
kernels, and CUDA graphs change the launch cost, not the count (``profile_model.py`` on a GPU
gives both). The ATen ops a custom op runs inside itself are not seen (a dispatch mode stands
aside there): the fused backwards that sum their programs' partials (the MLP block, the LN + linear,
the LayerNorm, the pointwise convs) make one more launch each (``fused_backward_sums`` counts them),
and the window attention's backward fills and sums its bias-table partials. Gradients are cleared
before the counted step, as ``costformer train`` does::

    python benchmarks/count_train_ops.py --json benchmarks/results/train_ops_cpu.json
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys
from pathlib import Path

os.environ["TRITON_INTERPRET"] = "1"
os.environ["COSTFORMER_BACKEND"] = "triton"

import torch  # noqa: E402
import triton.runtime.interpreter as interpreter  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from costformer import build_model  # noqa: E402
from costformer.testing import toy_training_batch  # noqa: E402
from costformer.train import float_outputs  # noqa: E402
from run_info import run_metadata  # noqa: E402

LAUNCHES: collections.Counter = collections.Counter()
_run = interpreter.InterpretedFunction.run


def _counted_run(self, *args, grid, warmup, **kwargs):
    LAUNCHES[self.fn.__name__] += 1
    return _run(self, *args, grid=grid, warmup=warmup, **kwargs)


class AtenOps(TorchDispatchMode):
    """Counts the non-view ATen ops by name."""

    def __init__(self):
        super().__init__()
        self.ops = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not func.is_view and func.namespace == "aten":
            self.ops[str(func.overloadpacket)] += 1
        return func(*args, **(kwargs or {}))


def count_step(name: str, batch: dict, bf16: bool) -> dict:
    """``{"aten": Counter, "triton": Counter}`` of one training step of ``name`` after a warm one."""
    from bench_e2e import perturb_plugins

    torch.manual_seed(0)
    model = build_model(name).train()
    perturb_plugins(model)

    def step():
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            out = model(batch["images"], batch["intrinsics"], batch["extrinsics"], batch["depth_min"], batch["depth_max"])
        loss, _ = model.loss(float_outputs(out), batch["depth"], batch["mask"] > 0.5)
        loss.backward()

    step()
    for p in model.parameters():
        p.grad = None
    LAUNCHES.clear()
    with AtenOps() as mode:
        step()
    return {"aten": mode.ops, "triton": collections.Counter(LAUNCHES)}


# the fused backwards that sum their programs' partials with one ``torch.sum`` each, inside their ops
_PARTIAL_SUM_KERNELS = ("_mlp_block_bwd_kernel", "_norm_linear_bwd_kernel", "pointwise_conv_bwd_kernel",
                        "backward_kernel")  # (the last: kernels/layer_norm.py's)


def _partial_sums(triton: collections.Counter) -> int:
    return sum(triton.get(k, 0) for k in _PARTIAL_SUM_KERNELS)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="40x32", help="WxH (default 40x32)")
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--backbones", default="patchmatchnet")
    ap.add_argument("--bf16", action="store_true", help="bf16 autocast")
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    interpreter.InterpretedFunction.run = _counted_run
    batch = toy_training_batch(1, args.views, h, w, "cpu", seed=1)
    rows = []
    for backbone in [b for b in args.backbones.split(",") if b]:
        base = count_step(backbone, batch, args.bf16)
        plug = count_step(f"costformer-{backbone}", batch, args.bf16)
        extra = {k: plug["aten"][k] - base["aten"].get(k, 0) for k in plug["aten"]}
        extra = dict(sorted(((k, v) for k, v in extra.items() if v), key=lambda kv: -kv[1]))
        row = {"backbone": backbone,
               "aten_ops": {"backbone": sum(base["aten"].values()), "costformer": sum(plug["aten"].values())},
               "triton_launches": {"backbone": sum(base["triton"].values()), "costformer": sum(plug["triton"].values())},
               "fused_backward_sums": {"backbone": _partial_sums(base["triton"]), "costformer": _partial_sums(plug["triton"])},
               "plug_in_aten_ops_by_name": extra,
               "plug_in_triton_launches_by_kernel": {k: plug["triton"][k] - base["triton"].get(k, 0)
                                                     for k in plug["triton"] if plug["triton"][k] != base["triton"].get(k, 0)}}
        rows.append(row)
        print(f"{backbone}: ATen ops {row['aten_ops']['backbone']} -> {row['aten_ops']['costformer']}, "
              f"Triton launches {row['triton_launches']['backbone']} -> {row['triton_launches']['costformer']}")
        for k, v in list(extra.items())[:15]:
            print(f"  {v:+6d}  {k}")
    if args.json:
        doc = {"command": "python benchmarks/count_train_ops.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               **run_metadata(), "size": [w, h], "views": args.views, "bf16": args.bf16, "rows": rows}
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
