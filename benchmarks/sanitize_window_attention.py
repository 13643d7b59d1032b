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
from costformer.ops.window_attention import _triton_kernels, clear_reference_caches  # noqa: E402

# (B, D, h', w'), heads, head dim: RDACT's tokens at stages 3 (D 64, 32), 2 and 1
TRAINING_SHAPES = [((4, 64, 16, 20), 2, 4), ((4, 32, 16, 20), 2, 4), ((4, 16, 32, 40), 2, 4), ((4, 8, 64, 80), 1, 4)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="stage 3 (D 64) and stage 1 only, bf16 only")
    ap.add_argument("--programs-per-sm", default="4,5,8", help="comma-separated rows_per_sm values")
    ap.add_argument("--locate", action="store_true",
                    help="take stage 2's shifted fp32 launch apart on fresh inputs (no checker needed)")
    ap.add_argument("--compare", type=int, default=0, metavar="N",
                    help="run each launch N times and compare with the reference (no checker needed)")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print("needs a CUDA GPU", file=sys.stderr)
        return 2
    kernels = _triton_kernels("cuda")
    if args.locate:
        return locate_stage2(kernels)
    shapes = [TRAINING_SHAPES[0], TRAINING_SHAPES[3]] if args.quick else TRAINING_SHAPES
    dtypes = (torch.bfloat16,) if args.quick else (torch.bfloat16, torch.float32)
    torch.manual_seed(0)
    located = False  # the first wrong launch is taken apart (locate), once per run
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
                        wrong = False
                        if want is not None:
                            text, wrong = compared(got, want, need_dbias, dtype)
                            line.append(text)
                        print(*line, flush=True)
                        if wrong and not located:
                            locate(kernels, grad_out, q, k, v, table, heads, window, shift,
                                   {**variant, "rows_per_sm": per_sm})
                            located = True
    return 0


def reference_gradients(grad_out, q, k, v, table, heads, window, shift):
    """``(dq, dk, dv, dtable)`` of the float32 reference on the same (maybe bf16) inputs, with
    its masks built anew (a cached mask that an earlier launch wrote over would pose as a kernel
    fault: the likely story of the H100 stage-2 result, docs/performance.md)."""
    clear_reference_caches()
    leaves = [t.detach().float().requires_grad_() for t in (q, k, v, table)]
    out = window_attention_reference(*leaves, heads, window, shift)
    return torch.autograd.grad(out, leaves, grad_out.float())


def _rel(a, b) -> float:
    return float((a.double().cpu() - b.double().cpu()).norm() / b.double().cpu().norm())


OTHER_VARIANTS = ({"bwd": "tiles"}, {"rows_warps": 2}, {"rows_warps": 8}, {"rows_block": 256})


def locate(kernels, grad_out, q, k, v, table, heads, window, shift, variant, others=OTHER_VARIANTS) -> None:
    """Print where one launch's gradients differ from a float64 reference computed on the CPU from
    the same inputs (and the GPU float32 reference's own distance to it): the same launch with
    contiguous copies of q, k, v and in ``others`` (variants: the tile backward, other warp counts,
    two windows a tile); then where the wrong values of dv lie: by window position along each axis,
    by in-window index and shift region, by batch, and the worst tokens' coordinates."""
    head_dim = q.shape[-1] // heads
    win, sh = effective_window(q.shape[1:4], window, shift)
    names = ("dq", "dk", "dv", "dtable")
    leaves = [t.detach().cpu().double().requires_grad_() for t in (q, k, v, table)]
    want = torch.autograd.grad(window_attention_reference(*leaves, heads, window, shift), leaves,
                               grad_out.cpu().double())

    def errors(got):
        return " ".join(f"{n} {_rel(g, w):.2e}" for n, g, w in zip(names, got, want))

    def launch(q_, k_, v_, extra=None):
        return kernels.backward(grad_out, q_, k_, v_, table, heads, win, sh, list(window), head_dim**-0.5, True,
                                {**variant, **(extra or {})})

    got = launch(q, k, v)
    print("  locate: kernel vs cpu64", errors(got), "| gpu float32 reference vs cpu64",
          errors(reference_gradients(grad_out, q, k, v, table, heads, window, shift)), flush=True)
    print("  contiguous q, k, v:", errors(launch(*(t.contiguous() for t in (q, k, v)))), flush=True)
    for extra in others:
        print(f"  variant {extra}:", errors(launch(q, k, v, extra)), flush=True)
    err = (got[2].double().cpu() - want[2]).norm(dim=-1)  # [B, D, H, W]: each token's dv error
    bad = err > 1e-3 * want[2].norm(dim=-1).mean()
    print(f"  tokens with a wrong dv: {int(bad.sum())} of {bad.numel()}; by batch {[int(x.sum()) for x in bad]}",
          flush=True)
    for axis, (n, wn, s) in enumerate(zip(q.shape[1:4], win, sh)):
        p = n + (-n) % wn
        rolled = (torch.arange(n) - s) % p  # each coordinate's position in the rolled, padded volume
        last = rolled >= p - wn
        region = torch.where(last, torch.where(rolled >= p - s, 2, 1), 0) if s else torch.zeros(n, dtype=torch.long)
        dims = [1, 1, 1, 1]
        dims[axis + 1] = n
        by_region = [(r, int((bad & (region.view(dims) == r)).sum()), int((region == r).sum())) for r in range(3)]
        by_index = [int((bad & ((rolled % wn).view(dims) == i)).sum()) for i in range(wn)]
        print(f"  axis {'DHW'[axis]} (size {n}, padded {p}, window {wn}, shift {s}): wrong tokens by region "
              f"(region, wrong, coordinates) {by_region}, by in-window index {by_index}", flush=True)
    worst = torch.topk(err.flatten(), 12).indices
    coords = torch.stack(torch.unravel_index(worst, err.shape), -1)
    print("  worst tokens (b, d, h, w):", [tuple(int(x) for x in c) for c in coords], flush=True)


def locate_stage2(kernels, device="cuda", shape=(4, 16, 32, 40), heads=2, head_dim=4) -> int:
    """:func:`locate` of stage 2's shifted fp32 launch on fresh inputs, at batch 4 and 1."""
    torch.manual_seed(0)
    c = heads * head_dim
    window, shift = (2, 7, 7), (1, 3, 3)
    for batch in (shape[0], 1):
        q, k, v = torch.randn(batch, *shape[1:], 3 * c, device=device).split(c, -1)
        grad_out = torch.randn(q.shape, device=device)
        table = torch.randn(bias_table_size(window), heads, device=device) * 0.5
        win, _ = effective_window(shape[1:], window, shift)
        print(f"batch {batch}", flush=True)
        locate(kernels, grad_out, q, k, v, table, heads, window, shift, dict(attention_variant(win, head_dim)))
    return 0


def compared(got, want, need_dbias, dtype) -> tuple[str, bool]:
    """Worst ‖got−want‖/‖want‖ of each gradient over the repeats, bit-equality of the repeats,
    finiteness; and whether the launch is wrong (an error above 1e-4 in fp32, 1e-2 in 16 bits, a
    non-finite value or repeats that differ)."""
    names = ("dq", "dk", "dv", "dtable") if need_dbias else ("dq", "dk", "dv")
    worst = [max(float((g[i].float() - want[i]).norm() / want[i].norm()) for g in got) for i in range(len(names))]
    same = all(torch.equal(g[i], got[0][i]) for g in got[1:] for i in range(len(names)))
    finite = all(bool(torch.isfinite(g[i]).all()) for g in got for i in range(len(names)))
    tol = 1e-4 if dtype == torch.float32 else 1e-2
    wrong = not (same and finite and all(e <= tol for e in worst))  # (a NaN error fails its comparison)
    return " ".join(f"{n} {e:.2e}" for n, e in zip(names, worst)) + f" repeats_equal {same} finite {finite}", wrong


if __name__ == "__main__":
    sys.exit(main())
