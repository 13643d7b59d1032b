"""Bounds check of the window-attention kernels in Triton's interpreter (CPU, fp32): every
masked-in load and store address must lie inside a tensor argument of the current launch (its
extent from shape and strides). Runs the fused forward and backward of the named cases of
``bench_window_attention.paper_cases()`` with the GPU's chunk sizes; an out-of-bounds access
raises with the kernel's name. Slow (minutes per stage-3 case). ``--sms N`` gives the backward
the program count and tiles per program of a GPU with N SMs (132: the H100), not the
interpreter's 4 programs.

    python benchmarks/check_wa_bounds.py [--sms 132] infer1152x864/rdact_s3_D48/damsa1_shift
"""
import os, pathlib, sys
import numpy as np, torch
os.environ["TRITON_INTERPRET"] = "1"
ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT)); sys.path.insert(0, str(ROOT / "benchmarks"))
from triton.runtime import interpreter as I

RANGES = []
orig_call = I.GridExecutor.__call__
def call(self, *args, **kwargs):
    RANGES.clear()
    for a in list(args) + list(kwargs.values()):
        if isinstance(a, torch.Tensor) and a.numel():
            reach = sum((n - 1) * s for n, s in zip(a.shape, a.stride())) + 1
            RANGES.append((a.data_ptr(), a.data_ptr() + reach * a.element_size(), tuple(a.shape)))
    I.CURRENT = self.fn.__name__ if hasattr(self.fn, "__name__") else str(self.fn)
    return orig_call(self, *args, **kwargs)
I.GridExecutor.__call__ = call

def check(ptrs, mask, what):
    p = ptrs.data.astype(np.uint64).ravel()
    m = np.ones_like(p, bool) if mask is None else mask.data.astype(bool).ravel() if mask.data.size == p.size else np.broadcast_to(mask.data.astype(bool), ptrs.data.shape).ravel()
    p = p[m]
    if p.size == 0: return
    ok = np.zeros(p.shape, bool)
    for lo, hi, _ in RANGES:
        ok |= (p >= lo) & (p < hi)
    if not ok.all():
        bad = p[~ok][:5]
        raise AssertionError(f"OOB {what} in {getattr(I, 'CURRENT', '?')}: {int((~ok).sum())} addresses, e.g. {bad.tolist()}; ranges {[(lo, hi, s) for lo, hi, s in RANGES]}")

B = I.InterpreterBuilder
for name in ("create_masked_load", "create_masked_store", "create_load", "create_store"):
    f = getattr(B, name)
    def wrap(f=f, name=name):
        def g(self, ptrs, *a, **k):
            mask = a[1] if name == "create_masked_store" else (a[0] if name == "create_masked_load" else None)
            check(ptrs, mask, name)
            return f(self, ptrs, *a, **k)
        return g
    setattr(B, name, wrap())


def main():
    from bench_window_attention import paper_cases, make_inputs
    from costformer.ops.window_attention import _triton_kernels
    cases = {c["name"]: c for c in paper_cases(include_large=False)}
    names = sys.argv[1:]
    K = _triton_kernels("cpu")
    if names[:1] == ["--sms"]:
        sms, names = int(names[1]), names[2:]
        cpu_programs = K._bwd_programs
        def gpu_programs(pl, n_tiles, num_heads, need_dbias, _sms):
            iters, n_prog = cpu_programs(pl, n_tiles, num_heads, need_dbias, sms)
            print(f"backward: {n_prog} programs x {iters} tiles for {n_tiles} tiles ({sms} SMs)", flush=True)
            return iters, n_prog
        K._bwd_programs = gpu_programs
    for nm in names:
        c = dict(cases[nm])
        torch.manual_seed(0)
        base, q, k, v, table = make_inputs(c, torch.float32, device="cpu")
        from costformer.ops import effective_window
        win, shift = effective_window(tuple(q.shape[1:4]), c["window"], c["shift"])
        hd = c["head_dim"]
        variant = (("bm", 32), ("bn", 32), ("fwd_bm", 64), ("block_bm", 32))  # the GPU's chunks
        out = K.forward(q, k, v, table, c["heads"], list(win), list(shift), list(c["window"]), hd ** -0.5, variant)
        print(nm, "forward ok", flush=True)
        g = torch.randn_like(out)
        K.backward(g, q, k, v, table, c["heads"], list(win), list(shift), list(c["window"]), hd ** -0.5, True, variant)
        print(nm, "backward ok", flush=True)


if __name__ == "__main__":  # importing this module installs the checks only (check_block_variant.py --bounds)
    main()
