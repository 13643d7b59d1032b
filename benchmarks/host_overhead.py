"""Host (Python + dispatch) cost of the fused window-attention op, without its kernels.

The Triton kernels are replaced by stubs that only allocate their outputs, so what is timed is
everything around them: argument checks, ``torch.library`` dispatch, autograd's custom-op
machinery and the backward op's call. It runs on the CPU (no GPU needed) and answers one
question: can the host cost explain a per-call fused fwd+bwd time measured on a GPU? The
eager reference's fwd+bwd on the same tiny inputs is printed beside it, as a scale.
What it cannot say: the Triton launch cost itself (a few µs per launch on a GPU host), nor how
fast this machine's CPU is against the GPU host's.

    python benchmarks/host_overhead.py [--reps 300] [--out FILE]
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


class _StubKernels:
    """Stands in for ``kernels/window_attention.py``: outputs allocated, nothing computed."""

    @staticmethod
    def is_interpreted() -> bool:
        return False

    @staticmethod
    def forward(q, k, v, *args, **kwargs):
        return torch.empty_like(q)

    @staticmethod
    def backward(grad_out, q, k, v, bias_table, *args, **kwargs):
        return torch.empty_like(q), torch.empty_like(q), torch.empty_like(q), torch.empty_like(bias_table)


def _per_call_us(fn, reps: int) -> float:
    for _ in range(20):
        fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--out", default="")
    args = ap.parse_args()

    os.environ.setdefault("TRITON_INTERPRET", "1")  # lets the op accept CPU tensors
    wa = importlib.import_module("costformer.ops.window_attention")
    wa._triton_kernels = lambda device_type="cuda": _StubKernels()
    torch.manual_seed(0)
    heads, window, shift = 2, (2, 7, 7), (1, 3, 3)
    base = torch.randn(3, 1, 2, 7, 7, 8, requires_grad=True)  # one 2x7x7 window, E = 8
    table = torch.randn(wa.bias_table_size(window), heads, requires_grad=True)
    q, k, v = base.unbind(0)
    g = torch.randn(q.shape)

    def fused_fwd():
        with torch.no_grad():
            wa.window_attention_triton(q, k, v, table, heads, window, shift)

    def fused_fwdbwd():
        out = wa.window_attention_triton(q, k, v, table, heads, window, shift)
        torch.autograd.grad(out, [base, table], g)

    def eager_fwdbwd():
        out = wa.window_attention_reference(q, k, v, table, heads, window, shift)
        torch.autograd.grad(out, [base, table], g)

    rows = {name: _per_call_us(fn, args.reps) for name, fn in
            (("fused_fwd_host_us", fused_fwd), ("fused_fwdbwd_host_us", fused_fwdbwd),
             ("eager_fwdbwd_us", eager_fwdbwd))}
    result = dict(command=" ".join([sys.executable] + sys.argv), machine=platform.processor() or platform.machine(),
                  threads=torch.get_num_threads(), torch=torch.__version__, **rows)
    for name, us in rows.items():
        print(f"{name:<22} {us:8.1f} us")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
