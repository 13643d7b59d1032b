"""The row-wise window-attention backward at RDACT's training shapes, for compute-sanitizer.

Not a benchmark: it launches ``kernels/window_attention``'s row-wise backward (DA-MSA1, 2x7x7,
unshifted and shifted) at the four RDACT calls of a 640x512, batch-4 CostFormer-PatchmatchNet step,
in bf16 and fp32, with and without the bias-table gradient, at several persistent-program counts
(``rows_per_sm``: the grid is that many programs per SM, fewer where the bias partials would pass
their memory cap), and prints one ``ok`` line per launch. Run under the memory checker, with
PyTorch's caching allocator off so that every tensor is its own allocation and a read past one is
seen::

    PYTORCH_NO_CUDA_MEMORY_CACHING=1 compute-sanitizer --tool memcheck --error-exitcode 3 \\
        python benchmarks/sanitize_window_attention.py [--quick]

With ``--compare N`` (no checker) each launch runs N times and its gradients are compared with
the reference's (``window_attention_reference`` in float32 on the same inputs, by autograd):
the worst relative error of dq, dk, dv and the table gradient over the repeats, whether the
repeats gave the same bits, and whether any value was not finite. A wrong token offset that stays
inside the tensor reads the wrong row instead of faulting, and shows here.

What they found is in ``docs/performance.md`` ("An out-of-bounds read in the row-wise backward",
"The row-wise backward against the reference on a GPU"); ``tests/test_window_attention_triton.py``
runs this script under the checker, and the same comparison as a GPU test.
"""
from __future__ import annotations

import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from costformer.ops import bias_table_size, effective_window, window_attention_reference  # noqa: E402
from costformer.ops.launch_defaults import attention_variant  # noqa: E402
from costformer.ops.window_attention import _triton_kernels  # noqa: E402

# (B, D, h', w'), heads, head dim: RDACT's tokens at stages 3 (D 64, 32), 2 and 1
TRAINING_SHAPES = [((4, 64, 16, 20), 2, 4), ((4, 32, 16, 20), 2, 4), ((4, 16, 32, 40), 2, 4), ((4, 8, 64, 80), 1, 4)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="stage 3 (D 64) and stage 1 only, bf16 only")
    ap.add_argument("--programs-per-sm", default="4,5,8", help="comma-separated rows_per_sm values")
    ap.add_argument("--compare", type=int, default=0, metavar="N",
                    help="run each launch N times and compare with the reference (no checker needed)")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print("needs a CUDA GPU", file=sys.stderr)
        return 2
    kernels = _triton_kernels("cuda")
    shapes = [TRAINING_SHAPES[0], TRAINING_SHAPES[3]] if args.quick else TRAINING_SHAPES
    dtypes = (torch.bfloat16,) if args.quick else (torch.bfloat16, torch.float32)
    torch.manual_seed(0)
    for dtype in dtypes:
        for shape, heads, head_dim in shapes:
            c = heads * head_dim
            qkv = torch.randn(*shape, 3 * c, device="cuda", dtype=dtype)
            q, k, v = qkv.split(c, -1)  # the model's qkv(x).split views
            grad_out = torch.randn(q.shape, device="cuda", dtype=dtype)
            for window, shift in (((2, 7, 7), (1, 3, 3)), ((2, 7, 7), (0, 0, 0))):
                table = (torch.randn(bias_table_size(window), heads, device="cuda") * 0.5).to(dtype)
                win, sh = effective_window(shape[1:], window, shift)
                variant = dict(attention_variant(win, head_dim))
                want = reference_gradients(grad_out, q, k, v, table, heads, window, shift) if args.compare else None
                for per_sm in (int(x) for x in args.programs_per_sm.split(",")):
                    for need_dbias in (True, False):
                        def launch():
                            return kernels.backward(grad_out, q, k, v, table, heads, win, sh, list(window),
                                                    head_dim**-0.5, need_dbias, {**variant, "rows_per_sm": per_sm})
                        got = [launch() for _ in range(max(1, args.compare))]
                        torch.cuda.synchronize()
                        line = ["ok", str(dtype).removeprefix("torch."), shape, window, shift, f"rows_per_sm {per_sm}",
                                f"dbias {need_dbias}"]
                        if want is not None:
                            line.append(compared(got, want, need_dbias))
                        print(*line, flush=True)
    return 0


def reference_gradients(grad_out, q, k, v, table, heads, window, shift):
    """``(dq, dk, dv, dtable)`` of the float32 reference on the same (maybe bf16) inputs."""
    leaves = [t.detach().float().requires_grad_() for t in (q, k, v, table)]
    out = window_attention_reference(*leaves, heads, window, shift)
    return torch.autograd.grad(out, leaves, grad_out.float())


def compared(got, want, need_dbias) -> str:
    """Worst ‖got−want‖/‖want‖ of each gradient over the repeats, bit-equality of the repeats, finiteness."""
    names = ("dq", "dk", "dv", "dtable") if need_dbias else ("dq", "dk", "dv")
    worst = [max(float((g[i].float() - want[i]).norm() / want[i].norm()) for g in got) for i in range(len(names))]
    same = all(torch.equal(g[i], got[0][i]) for g in got[1:] for i in range(len(names)))
    finite = all(bool(torch.isfinite(g[i]).all()) for g in got for i in range(len(names)))
    return " ".join(f"{n} {e:.2e}" for n, e in zip(names, worst)) + f" repeats_equal {same} finite {finite}"


if __name__ == "__main__":
    sys.exit(main())
