"""The training step's per-layer ops at the calls of one training forward: the conv blocks'
BatchNorm + ReLU (``costformer.ops.batch_norm_relu``), the transformer layers' LayerNorm
(``costformer.ops.layer_norm``) and the pointwise nets' 1x1x1 convs (``costformer.ops.pointwise_conv``).

One training-mode forward of the model (``--model``, 640x512, batch 4, 5 views: bench_e2e's training
step) records the shape and count of every BatchNorm call (``--op batch_norm``, PatchmatchNet's),
LayerNorm call (``--op layer_norm``, CostFormer-PatchmatchNet's) or 1x1x1 3D conv
(``--op pointwise_conv``, PatchmatchNet's); each distinct shape is then timed forward and
forward + backward (dx and the parameters' gradients), replayed from a CUDA graph (GPU time) and
op by op (what an ungraphed step pays), float32 and bfloat16 (under autocast where the bf16
training step runs the op so), for:

  batch_norm          cudnn    the module itself, ``F.relu(bn(x))`` (PyTorch picks cuDNN on a GPU)
                      native   ATen's own CUDA kernels (``torch.batch_norm(..., cudnn_enabled=False)``) + ReLU
  layer_norm          aten     ``F.layer_norm``
  pointwise_conv      cudnn    the ``nn.Conv3d`` itself (cuDNN)
                      eager    the reference, an ``einsum`` over the channels
  all                 compile  ``torch.compile`` of the reference (Inductor's generated kernels; the
                               ``--compile`` largest shapes only, each compiles twice)
                      fused    the Triton kernels (``kernels/batch_norm.py``, ``kernels/layer_norm.py``,
                               ``kernels/pointwise_conv.py``)

with the floor (the bytes each must move once: a normalisation's forward reads x and writes y, its
backward reads x and dy and writes dx; a conv's output has Cout/Cin of x's bytes; over the card's
measured copy bandwidth), each result's error against the first implementation's (y and dx,
relative L2) and the card. The totals weigh each shape by its calls in one step. Writes JSON with
the command. ``--channels-last`` keeps the 2D / 3D maps and their gradients channels last (what
channels-last convolutions would hand the BatchNorm; the fused op reads them in place).

    python benchmarks/bench_norms.py --op batch_norm --out benchmarks/results/batch_norm_<card>.json
    python benchmarks/bench_norms.py --op layer_norm --out benchmarks/results/layer_norm_<card>.json
    python benchmarks/bench_norms.py --op pointwise_conv --out benchmarks/results/pointwise_conv_<card>.json
    python benchmarks/bench_norms.py --device cpu --height 32 --width 40 --batch 1 --views 2  # smoke (interpreter)
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

DEFAULT_MODEL = {"batch_norm": "patchmatchnet", "layer_norm": "costformer-patchmatchnet",
                 "pointwise_conv": "patchmatchnet"}


def _training_forward(model_name, height, width, batch, views, device):
    """A training-mode forward of the model under the reference backend (which calls the modules
    and ``F.layer_norm`` themselves), no gradients: ``(model, run)``."""
    import torch

    from costformer import build_model, use_backend
    from costformer.testing import toy_training_batch

    torch.manual_seed(0)
    model = build_model(model_name).to(device).train()
    b = toy_training_batch(batch, views, height, width, device)

    def run():
        with torch.no_grad(), use_backend("reference"):
            model(b["images"], b["intrinsics"], b["extrinsics"], b["depth_min"], b["depth_max"])
    return model, run


def record_batch_norm(model_name, height, width, batch, views, device) -> list[dict]:
    """``[{"shape", "count"}]`` of every BatchNorm call of one training forward, largest first."""
    import torch

    model, run = _training_forward(model_name, height, width, batch, views, device)
    seen: dict = {}

    def hook(module, inputs, _):
        key = tuple(inputs[0].shape)
        seen[key] = seen.get(key, 0) + 1

    handles = [m.register_forward_hook(hook) for m in model.modules()
               if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    try:
        run()
    finally:
        for h in handles:
            h.remove()
    return _largest_first(seen)


def record_layer_norm(model_name, height, width, batch, views, device) -> list[dict]:
    """``[{"shape", "count"}]`` of every ``F.layer_norm`` call of one training forward, largest first."""
    import torch.nn.functional as F
    from torch.overrides import TorchFunctionMode

    _, run = _training_forward(model_name, height, width, batch, views, device)
    seen: dict = {}

    class Recorder(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            if func is F.layer_norm:
                key = tuple(args[0].shape)
                seen[key] = seen.get(key, 0) + 1
            return func(*args, **(kwargs or {}))

    with Recorder():
        run()
    return _largest_first(seen)


def record_pointwise_conv(model_name, height, width, batch, views, device) -> list[dict]:
    """``[{"shape", "count", "conv"}]`` of the input of every 1x1x1 3D conv (the pointwise nets'
    layers; ``conv``: its output channels and bias) of one training forward, largest first."""
    import math

    from costformer.ops.pointwise_conv import _is_pointwise

    model, run = _training_forward(model_name, height, width, batch, views, device)
    seen: dict = {}

    def hook(module, inputs, _):
        key = (tuple(inputs[0].shape), module.out_channels, module.bias is not None)
        seen[key] = seen.get(key, 0) + 1

    handles = [m.register_forward_hook(hook) for m in model.modules() if _is_pointwise(m)]
    try:
        run()
    finally:
        for h in handles:
            h.remove()
    rows = [dict(shape=list(shape), count=n, conv=dict(cout=cout, bias=bias)) for (shape, cout, bias), n in seen.items()]
    return sorted(rows, key=lambda r: -r["count"] * math.prod(r["shape"]))


def _largest_first(seen: dict) -> list[dict]:
    import math

    rows = [dict(shape=list(s), count=n) for s, n in seen.items()]
    return sorted(rows, key=lambda r: -r["count"] * math.prod(r["shape"]))


def batch_norm_case(torch, shape, gen, dev, compile_it: bool):
    """(params, implementations): a training-mode BatchNorm of shape[1] channels with random affine;
    name -> fn(x, params) → relu(bn(x)), each with the module's semantics (params deep-copied per run)."""
    import torch.nn.functional as F

    from costformer.ops.batch_norm import batch_norm_relu, batch_norm_relu_reference

    c = shape[1]
    bn = {3: torch.nn.BatchNorm1d, 4: torch.nn.BatchNorm2d, 5: torch.nn.BatchNorm3d}[len(shape)](c).to(dev).train()
    with torch.no_grad():
        bn.weight.copy_(0.5 + torch.rand(c, generator=gen).to(dev))
        bn.bias.copy_(0.3 * torch.randn(c, generator=gen).to(dev))

    def native(x, m):
        y = torch.batch_norm(x, m.weight, m.bias, m.running_mean, m.running_var, True, m.momentum, m.eps, False)
        return F.relu(y, inplace=True)

    impls = {"cudnn": batch_norm_relu_reference, "native": native,
             "fused": lambda x, m: batch_norm_relu(x, m, backend="triton")}
    if compile_it:
        impls["compile"] = torch.compile(lambda x, m: F.relu(m(x)), dynamic=False)
    return bn, impls


def layer_norm_case(torch, shape, gen, dev, compile_it: bool):
    """(params, implementations): LayerNorm weight and bias of shape[-1] channels; name -> fn(x, (w, b)) → y."""
    import torch.nn as nn
    import torch.nn.functional as F

    from costformer.ops.layer_norm import layer_norm

    e = shape[-1]
    params = nn.ParameterList([nn.Parameter((1 + 0.3 * torch.randn(e, generator=gen)).to(dev)),
                               nn.Parameter((0.2 * torch.randn(e, generator=gen)).to(dev))])

    # bf16 x under autocast, as the model's bf16 training runs it (CUDA autocast's LayerNorm reads it
    # as float32 and returns float32; F.layer_norm refuses bf16 x with float32 weights)
    def aten(x, p):
        return F.layer_norm(x, (e,), p[0], p[1], 1e-5)

    impls = {"aten": _under_autocast(torch, aten),
             "fused": _under_autocast(torch, lambda x, p: layer_norm(x, p[0], p[1], 1e-5, backend="triton"))}
    if compile_it:
        impls["compile"] = _under_autocast(torch, torch.compile(aten, dynamic=False))
    return params, impls


def _under_autocast(torch, fn):
    """``fn`` under autocast for a bfloat16 x, as the model's bf16 training step runs it."""
    def run(x, p):
        with torch.autocast(x.device.type, torch.bfloat16, enabled=x.dtype == torch.bfloat16):
            return fn(x, p)
    return run


def pointwise_conv_case(torch, shape, gen, dev, compile_it: bool, cout: int = 1, bias: bool = True):
    """(params, implementations): a random ``nn.Conv3d(Cin, cout, 1)``; name -> fn(x, conv) → y."""
    from costformer.ops.pointwise_conv import pointwise_conv, pointwise_conv_reference

    cin = shape[1]
    conv = torch.nn.Conv3d(cin, cout, kernel_size=1, bias=bias).to(dev)
    with torch.no_grad():
        conv.weight.copy_((torch.randn(cout, cin, generator=gen) * cin ** -0.5).view(cout, cin, 1, 1, 1))
        if bias:
            conv.bias.fill_(0.1)

    def eager(x, m):
        return pointwise_conv_reference(x, m.weight.view(m.out_channels, -1), m.bias)

    impls = {"cudnn": _under_autocast(torch, lambda x, m: m(x)), "eager": eager,
             "fused": lambda x, m: pointwise_conv(x, m.weight.view(m.out_channels, -1), m.bias, backend="triton")}
    if compile_it:
        impls["compile"] = torch.compile(eager, dynamic=False)
    return conv, impls


def floors(op: str, x, bw: float, cout: int = 0) -> dict:
    """Milliseconds to move each pass's bytes once at ``bw`` bytes/s (module doc)."""
    nbytes = x.numel() * x.element_size()
    if op == "pointwise_conv":
        out = nbytes * cout / x.shape[1]
        return dict(fwd=(nbytes + out) / bw * 1e3, fwd_bwd=(nbytes + out + 2 * nbytes + out) / bw * 1e3)
    return dict(fwd=2 * nbytes / bw * 1e3, fwd_bwd=5 * nbytes / bw * 1e3)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--op", default="batch_norm", choices=sorted(DEFAULT_MODEL))
    ap.add_argument("--model", default="", help="the model whose calls are timed (default: PatchmatchNet for "
                    "batch_norm, CostFormer-PatchmatchNet for layer_norm)")
    ap.add_argument("--height", type=int, default=512)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--compile", type=int, default=3, help="time torch.compile on the N largest shapes (0: none)")
    ap.add_argument("--no-bf16", action="store_true", help="float32 only")
    ap.add_argument("--channels-last", action="store_true",
                    help="2D / 3D maps and their gradients in channels-last memory (as channels-last convolutions give them)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    args.model = args.model or DEFAULT_MODEL[args.op]
    if args.device == "cpu":
        os.environ.setdefault("TRITON_INTERPRET", "1")
    import torch

    from run_info import run_metadata

    dev = torch.device(args.device)
    cuda = dev.type == "cuda"
    if cuda:
        from triton.testing import do_bench

        from bench_window_attention import copy_bandwidth, graphed

        card, bw = torch.cuda.get_device_name(0), copy_bandwidth()

        def bench(fn, graph: bool):
            return do_bench(graphed(fn) if graph else fn, warmup=5, rep=40, return_mode="median")
    else:
        card, bw = "cpu", float("nan")

        def bench(fn, graph: bool):
            fn()
            t0 = time.perf_counter()
            fn()
            return (time.perf_counter() - t0) * 1e3

    record, make_case = {"batch_norm": (record_batch_norm, batch_norm_case),
                         "layer_norm": (record_layer_norm, layer_norm_case),
                         "pointwise_conv": (record_pointwise_conv, pointwise_conv_case)}[args.op]
    rows = record(args.model, args.height, args.width, args.batch, args.views, dev)
    result = dict(card=card, command=" ".join([sys.executable] + sys.argv), **run_metadata(), settings=vars(args),
                  copy_bandwidth_GBps=bw / 1e9 if cuda else None, rows=rows)
    dtypes = [torch.float32] + ([] if args.no_bf16 else [torch.bfloat16])
    totals: dict = {}
    for i, row in enumerate(rows):
        shape = row["shape"]
        g = torch.Generator(device="cpu").manual_seed(i)
        x32 = (torch.randn(shape, generator=g) * 1.5 + 0.3).to(dev)
        conv = row.get("conv", {})
        out_shape = [shape[0], conv["cout"]] + shape[2:] if conv else shape
        dy32 = torch.randn(out_shape, generator=g).to(dev)
        if args.channels_last and x32.dim() in (4, 5):
            fmt = torch.channels_last if x32.dim() == 4 else torch.channels_last_3d
            x32, dy32 = x32.contiguous(memory_format=fmt), dy32.contiguous(memory_format=fmt)
        params, impls = make_case(torch, shape, g, dev, cuda and i < args.compile, **conv)
        first = next(iter(impls))
        row["ms"], row["err"] = {}, {}
        for dtype in dtypes:
            dn = str(dtype).replace("torch.", "")
            x, dy = x32.to(dtype), dy32.to(dtype)
            row.setdefault("floor_ms", {})[dn] = floors(args.op, x, bw, conv.get("cout", 0)) if cuda else None
            outs = {}
            for name, fn in impls.items():
                p = copy.deepcopy(params)
                leaf = x.detach().clone().requires_grad_(True)
                y = fn(leaf, p)
                dy_out = dy.to(y.dtype)  # (a LayerNorm under CUDA autocast returns float32)
                y.backward(dy_out)
                outs[name] = (y.detach(), leaf.grad.detach())
                # drop that autograd graph: alive, it would keep the parameters' gradient accumulators
                # bound to this (default) stream, which a graph captured on another stream cannot wait on
                del y
                p = copy.deepcopy(params)
                leaf = x.detach().clone().requires_grad_(True)

                def fwd():
                    with torch.no_grad():
                        return fn(leaf, p)

                def fwd_bwd():
                    leaf.grad = None
                    fn(leaf, p).backward(dy_out)

                for mode, call in (("fwd", fwd), ("fwd_bwd", fwd_bwd)):
                    for graph in ((True, False) if cuda else (False,)):
                        key = f"{name}/{dn}/{mode}/{'graphed' if graph else 'op_by_op'}"
                        row["ms"][key] = bench(call, graph)
                        if name != "compile":  # (timed on a few shapes only: no step total)
                            totals[key] = totals.get(key, 0.0) + row["ms"][key] * row["count"]
            ref_y, ref_dx = outs[first]
            for name, (y, dx) in outs.items():
                if name != first:
                    row["err"][f"{name}/{dn}"] = dict(
                        y=((y.float() - ref_y.float()).norm() / ref_y.float().norm()).item(),
                        dx=((dx.float() - ref_dx.float()).norm() / ref_dx.float().norm()).item())
        fb = "graphed" if cuda else "op_by_op"
        times = "  ".join(f"{n} {row['ms'][f'{n}/float32/fwd_bwd/{fb}']:.3f}" for n in impls)
        floor = f"floor {row['floor_ms']['float32']['fwd_bwd']:.3f}  " if cuda else ""
        to = f" -> {conv['cout']}" if conv else ""
        print(f"x{row['count']:<3} {shape}{to}  fp32 fwd+bwd {fb} ms: {floor}{times}  "
              f"fused err y {row['err']['fused/float32']['y']:.1e} dx {row['err']['fused/float32']['dx']:.1e}", flush=True)
    result["totals_ms"] = totals
    result["floor_total_ms"] = {
        dn: {m: sum(r["floor_ms"][dn][m] * r["count"] for r in rows) for m in ("fwd", "fwd_bwd")}
        for dn in rows[0]["floor_ms"]} if cuda else None
    print(f"{card}: {args.op}, {len(rows)} shapes, {sum(r['count'] for r in rows)} calls of one {args.model} training "
          f"forward ({args.width}x{args.height}, batch {args.batch}, {args.views} views); per step (time x calls), ms:")
    for key in sorted(totals):
        print(f"  {key:<36} {totals[key]:9.3f}")
    if cuda:
        print("  floor: " + "  ".join(f"{dn} fwd {v['fwd']:.3f} fwd+bwd {v['fwd_bwd']:.3f}"
                                      for dn, v in result["floor_total_ms"].items()))
    if args.out:
        pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
