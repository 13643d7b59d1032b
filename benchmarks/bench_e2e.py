"""End-to-end benchmark: whole-model inference and a training step, eager reference vs fused.

Inference (``--height 864 --width 1152 --views 5``, batch 1, eval mode, as the paper's
complexity analysis), for every model of ``--models``:

* ``eager``        — every op on its PyTorch reference (``COSTFORMER_BACKEND=reference``);
* ``eager+fold``   — ``eager`` with batch norm folded (a transform any eager user can apply), and
  ``eager+fold+graph`` replayed from one CUDA graph: the like-for-like baselines of ``fused+fold``
  and ``fused+fold+graph`` (``speedup_vs_eager_fold/*`` in the summary);
* ``fused``        — ``auto`` backend (the fused window-attention and correlation kernels);
* ``fused+fold``   — ``fused`` with batch norm folded into the convolutions
  (:func:`costformer.models.inference.fold_batchnorm`);
* ``fused+fold/no-blocks`` (CostFormer models) — ``fused+fold`` with the fused transformer
  blocks off (``COSTFORMER_FUSED_BLOCKS=0``): the attention kernel alone, LayerNorm, projections,
  MLP and residuals in PyTorch, as before the blocks;
* ``fused+fold+graph`` — the same, replayed from one CUDA graph (no launch gaps);
* ``eager+compile`` (``--compile``, opt-in: it compiles each model for minutes) — ``torch.compile``
  of the eager model (reference ops, batch norm folded, default mode), the peer a user would
  otherwise write; its ``first_call_s`` is the compile time;
* ``fused+fold+compiled`` (``--compile`` or ``--compile-layers``) — ``fused+fold`` with the transformer layers compiled
  (:func:`costformer.models.compiled.compile_transformer_layers`: Inductor fuses the glue around
  the attention kernel).

Per variant: median / p10 / p90 time (CUDA events around the whole forward, so launch gaps
count), peak memory allocated during the forward (``torch.cuda.max_memory_allocated``, weights
and inputs included) and peak above the inputs, and the relative L2 error of the depth against
the eager run on the same weights and inputs. Also bf16 autocast for the fused variants
(``--bf16``). Beside them the paper's V100 figures (PatchmatchNet 2323 MB / 0.169 s, CostFormer
2693 MB / 0.231 s; CasMVSNet 262 % memory / 221 % time and UCSNet 195 % / 203 % of
CostFormer-PatchmatchNet) and our ratios.

Training step (``--train-height 512 --train-width 640 --train-batch 4``, 5 views): forward in
training mode, the model's own loss, backward, the host's read of the loss, Adam step — eager,
fused, and fused replayed from CUDA graphs (``fused+graph``: :mod:`costformer.training_step`, what
``costformer train`` runs on one GPU), fp32 and bf16 autocast; median time and peak memory.

The official PatchmatchNet (``--official``, default its published TorchScript module in
``../shared/peers/patchmatchnet/``) is timed on the same card and inputs as a row of its own
(``official-patchmatchnet``: the module as published, fp32, eager, the same ``torch.manual_seed``
before each call); every variant of our ``patchmatchnet`` reports ``err_depth_vs_official``, the
relative L2 of its depth against the module's (the shipped ``patchmatchnet`` weights are the
official ones, so this is the drop-in's error on the GPU).

Weights: the ones shipped in ``costformer/weights/<model>.pt`` where there are some (with
random weights the depth hardly depends on the correlation, so the error could not show a wrong
kernel), else a random initialisation; where the plug-in projections REC/RER are at their zero
(identity) start they are moved off zero (std 0.02) so the attention's numerics show in the error;
the JSON says which. Untrained plug-ins make the iterations expansive: a rounding difference of
1e-7 (batch norm folded, another summation order) grows to ~1e-4 of the depth over the five
iterations, so a CostFormer row's error bounds its kernels' rounding from above; a wrong kernel
shows as an error of order 1. Images are random (never zeros), cameras a short-baseline rig
(:func:`costformer.testing.toy_batch`).

    python benchmarks/bench_e2e.py --out benchmarks/results/e2e_<card>.json
"""
from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(ROOT / "benchmarks"))

from costformer import build_model, use_backend  # noqa: E402
from costformer.testing import toy_batch, toy_training_batch, training_step  # noqa: E402
from run_info import run_metadata  # noqa: E402

WEIGHTS = ROOT / "costformer" / "weights"

MODELS = ["patchmatchnet", "costformer-patchmatchnet", "casmvsnet", "costformer-casmvsnet",
          "unimvsnet", "costformer-unimvsnet"]
PAPER_V100 = {"patchmatchnet": {"memory_MB": 2323, "time_s": 0.169},
              "costformer-patchmatchnet": {"memory_MB": 2693, "time_s": 0.231}}
PAPER_PERCENT_OF_COSTFORMER_PMN = {"casmvsnet": {"memory": 262, "time": 221}, "ucsnet": {"memory": 195, "time": 203}}
MIB = 1 << 20
DEVICE = "cuda"


def perturb_plugins(model) -> None:
    """Move the zero-initialised REC / RER projections off zero (deterministically)."""
    backbone = getattr(model, "backbone", model)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for m in getattr(backbone, "cost_transformers", {}).values():
            m.rec.weight.copy_(torch.randn(m.rec.weight.shape, generator=g) * 0.02)
        for m in getattr(backbone, "regression_transformers", {}).values():
            m.rer.weight.copy_(torch.randn(m.rer.weight.shape, generator=g) * 0.02)


def benchmark_model(name: str):
    """``(model, weights)``: the shipped trained weights of ``name`` when there are some, else a
    random initialisation with the plug-ins perturbed (module doc); ``weights`` says which."""
    path = WEIGHTS / f"{name}.pt"
    if path.is_file():
        from costformer.checkpoint import load_model

        model = load_model(path, map_location="cpu")
        backbone = getattr(model, "backbone", model)
        heads = [m.rec for m in getattr(backbone, "cost_transformers", {}).values()]
        heads += [m.rer for m in getattr(backbone, "regression_transformers", {}).values()]
        if heads and all(not h.weight.any() for h in heads):  # plug-ins at their identity start: make them count
            perturb_plugins(model)
            return model, str(path.relative_to(ROOT)) + " (plug-ins at the identity, perturbed)"
        return model, str(path.relative_to(ROOT))
    torch.manual_seed(0)
    model = build_model(name)
    perturb_plugins(model)
    return model, "random (plug-ins perturbed)"


def time_cuda(fn, reps: int, warmup: int) -> dict:
    for _ in range(warmup):
        fn()
    times = []
    if DEVICE == "cpu":  # --device cpu: a smoke run of this script, not a measurement
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
    _sync()
    for _ in range(reps if DEVICE == "cuda" else 0):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
    times.sort()
    q = lambda f: times[min(len(times) - 1, int(f * len(times)))]  # noqa: E731
    return {"median_ms": q(0.5), "p10_ms": q(0.1), "p90_ms": q(0.9), "reps": reps}


def peak_memory(fn) -> dict:
    if DEVICE == "cpu":
        fn()
        return {"peak_MiB": float("nan"), "peak_above_inputs_MiB": float("nan")}
    torch.cuda.synchronize()
    _empty_cache()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    fn()
    torch.cuda.synchronize()
    peak = torch.cuda.max_memory_allocated()
    return {"peak_MiB": peak / MIB, "peak_above_inputs_MiB": (peak - base) / MIB}


def _sync():
    if DEVICE == "cuda":
        torch.cuda.synchronize()


def _empty_cache():
    """Free what earlier variants / models left: a CUDA graph's private pool only goes with the
    graph object, which a reference cycle can keep alive until a collection (on an H100 that
    counted ~100 MiB of PatchmatchNet's leftovers in CostFormer's peak), nor the eager reference's
    cached masks (another ~100 MiB in every later CostFormer variant's peak)."""
    from costformer.ops import clear_reference_caches

    clear_reference_caches()
    gc.collect()
    if DEVICE == "cuda":
        clear = getattr(torch._C, "_cuda_clearCublasWorkspaces", None)
        if clear is not None:  # cuBLAS keeps a workspace per stream it has run on
            clear()
        torch.cuda.empty_cache()


@contextlib.contextmanager
def _fused_blocks(on: bool):
    """``COSTFORMER_FUSED_BLOCKS=0`` inside when ``on`` is False (the variant without the blocks)."""
    old = os.environ.get("COSTFORMER_FUSED_BLOCKS")
    if not on:
        os.environ["COSTFORMER_FUSED_BLOCKS"] = "0"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("COSTFORMER_FUSED_BLOCKS", None)
        else:
            os.environ["COSTFORMER_FUSED_BLOCKS"] = old


def rel(a, b) -> float:
    return float((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-30))


_CAPTURE_STREAM = None


def graphed(fn):
    """Capture ``fn`` in a CUDA graph (after warm-up on a side stream); returns (replay, outputs).
    One side stream for every capture: cuBLAS allocates a workspace for each new stream and keeps
    it, which an H100 showed as ~65 MiB more ``allocated_before_MiB`` per model."""
    global _CAPTURE_STREAM
    if _CAPTURE_STREAM is None:
        _CAPTURE_STREAM = torch.cuda.Stream()
    s = _CAPTURE_STREAM
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        for _ in range(2):
            fn()
    torch.cuda.current_stream().wait_stream(s)
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        out = fn()
    return g.replay, out


SEED = 0  # torch.manual_seed before every first call: PatchmatchNet draws its first hypotheses at random


def official_module(path):
    """The official PatchmatchNet as published (its TorchScript module) as a callable of our inputs."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        module = torch.jit.load(str(path), map_location=DEVICE).eval()

    def forward(images, intrinsics, extrinsics, depth_min, depth_max):
        views = [images[:, i] for i in range(images.shape[1])]
        depth, _, _ = module(views, intrinsics.clone(), extrinsics, depth_min, depth_max)  # K scaled in place: a clone
        return depth
    return forward


def bench_official(args, log) -> dict:
    """The official module's row (module doc); its depth goes to ``OFFICIAL_DEPTH`` for the errors."""
    _empty_cache()
    run = official_module(args.official)
    inputs = toy_batch(1, args.views, args.height, args.width, DEVICE, seed=0)

    def f():
        with torch.no_grad():
            return run(*inputs)

    rec = {}
    torch.manual_seed(SEED)
    t0 = time.time()
    OFFICIAL_DEPTH[0] = f().float()
    _sync()
    rec["first_call_s"] = time.time() - t0
    rec.update(peak_memory(f))
    rec.update(time_cuda(f, args.reps, args.warmup))
    log(f"  {'official-patchmatchnet':26s} {'torchscript':18s} {rec['median_ms']:8.2f} ms  {rec['peak_MiB']:8.0f} MiB")
    _empty_cache()
    return {"model": "official-patchmatchnet", "weights": str(args.official), "variants": {"torchscript": rec}}


OFFICIAL_DEPTH: dict = {}


def bench_inference(name, args, log, keep=lambda row: None) -> dict:
    from costformer.models.inference import fold_batchnorm

    _empty_cache()
    before = torch.cuda.memory_allocated() / MIB if DEVICE == "cuda" else 0.0  # leftovers of earlier models
    model, weights = benchmark_model(name)
    model = model.to(DEVICE).eval()
    inputs = toy_batch(1, args.views, args.height, args.width, DEVICE, seed=0)
    row = {"model": name, "weights": weights, "params": sum(p.numel() for p in model.parameters()),
           "allocated_before_MiB": before, "variants": {}}

    def forward(m, backend, bf16=False, blocks=True):
        def f():
            with torch.no_grad(), use_backend(backend), torch.autocast(DEVICE, torch.bfloat16, enabled=bf16), \
                    _fused_blocks(blocks):
                return m(*inputs)["depth"]
        return f

    ref_depth = None
    folded = fold_batchnorm(model)
    variants = [("eager", model, "reference", False), ("eager+fold", folded, "reference", False),
                ("fused", model, "auto", False), ("fused+fold", folded, "auto", False)]
    if name.startswith("costformer"):  # the build before the fused blocks: attention kernel, glue in PyTorch
        variants.append(("fused+fold/no-blocks", folded, "auto", False))
    if args.compile:
        variants.append(("eager+compile", torch.compile(folded), "reference", False))
    if args.compile or args.compile_layers:
        from costformer.models.compiled import compile_transformer_layers

        variants.append(("fused+fold+compiled", compile_transformer_layers(folded), "auto", False))
    if args.bf16:
        variants += [("eager/bf16", model, "reference", True), ("fused+fold/bf16", folded, "auto", True)]
    if args.variants:
        chosen = set(args.variants.split(","))
        variants = [v for v in variants if v[0] in chosen]
    for label, m, backend, bf16 in variants:
        rec = {}
        try:
            f = forward(m, backend, bf16, blocks=not label.endswith("no-blocks"))
            torch.manual_seed(SEED)
            t0 = time.time()
            depth = f().float()
            _sync()
            rec["first_call_s"] = time.time() - t0
            if ref_depth is None:
                ref_depth = depth
            rec["err_depth_vs_eager"] = rel(depth, ref_depth)
            if name == "patchmatchnet" and 0 in OFFICIAL_DEPTH:
                rec["err_depth_vs_official"] = rel(depth, OFFICIAL_DEPTH[0])
            rec["finite"] = bool(torch.isfinite(depth).all())
            del depth
            rec.update(peak_memory(f))
            rec.update(time_cuda(f, args.reps, args.warmup))
        except Exception as e:  # report and go on
            rec["error"] = f"{type(e).__name__}: {str(e)[:300]}"
        row["variants"][label] = rec
        keep(row)
        log(f"  {name:26s} {label:18s} " + (f"{rec['median_ms']:8.2f} ms  {rec['peak_MiB']:8.0f} MiB  err {rec['err_depth_vs_eager']:.1e}"
                                             if "median_ms" in rec else rec.get("error", "")))
        _empty_cache()
    if not args.no_graphs:
        graphs = [("eager+fold+graph", "reference", False), ("fused+fold+graph", "auto", False)]
        if args.bf16:
            graphs.append(("fused+fold+graph/bf16", "auto", True))
        for label, backend, bf16 in graphs:
            if label.startswith("eager") and args.variants and "eager+fold" not in args.variants.split(","):
                continue  # its ungraphed twin was not asked for (the fused graphs follow as before)
            rec = {}
            try:
                replay, out = graphed(forward(folded, backend, bf16))
                torch.manual_seed(SEED)  # a replay draws from the generator's state as an eager call does
                replay()
                torch.cuda.synchronize()
                rec["err_depth_vs_eager"] = rel(out.float(), ref_depth)
                if name == "patchmatchnet" and 0 in OFFICIAL_DEPTH:
                    rec["err_depth_vs_official"] = rel(out.float(), OFFICIAL_DEPTH[0])
                rec.update(time_cuda(replay, args.reps, args.warmup))
                del replay, out
            except Exception as e:
                rec["error"] = f"{type(e).__name__}: {str(e)[:300]}"
            row["variants"][label] = rec
            keep(row)
            log(f"  {name:26s} {label:18s} " + (f"{rec['median_ms']:8.2f} ms  (graph pool)    err {rec['err_depth_vs_eager']:.1e}"
                                                 if "median_ms" in rec else rec.get("error", "")))
            _empty_cache()
    del model, folded
    _empty_cache()
    return row


# Each backbone's training setting per GPU in its public training scripts, at 640x512: (batch, views).
# PatchmatchNet: batch 4, 5 views; CasMVSNet: 3 views (its train.py), batch 2 a GPU (16 on 8 GPUs);
# UniMVSNet: batch 2, 5 views (scripts/dtu_train.sh). The CostFormer build of a backbone trains as
# the backbone does.
PAPER_TRAINING = {"patchmatchnet": (4, 5), "casmvsnet": (2, 3), "unimvsnet": (2, 5)}


def train_setting(name: str, args) -> tuple[int, int]:
    """``(batch, views)`` of a training row: ``--train-batch`` / ``--train-views`` where given (> 0),
    else the backbone's own setting (:data:`PAPER_TRAINING`)."""
    batch, views = PAPER_TRAINING[name.removeprefix("costformer-")]
    return args.train_batch or batch, args.train_views or views


def bench_train_step(name, args, log, keep=lambda row: None) -> dict:
    """One training step (forward, loss, backward, the host's read of the loss, Adam) on a fixed toy
    batch: eager, fused, and fused replayed from CUDA graphs (``costformer.training_step``, what
    ``costformer train`` runs on one GPU), each in fp32 and bf16 autocast. ``keep(row)`` after each
    variant (the caller saves what finished)."""
    torch.manual_seed(0)
    model = build_model(name).to(DEVICE).train()
    perturb_plugins(model)
    (b, n), h, w = train_setting(name, args), args.train_height, args.train_width
    batch = toy_training_batch(b, n, h, w, DEVICE, seed=1)
    row = {"model": name, "batch": b, "views": n, "height": h, "width": w, "variants": {}}
    for label, backend, bf16, graphs in [("eager", "reference", False, False), ("fused", "auto", False, False),
                                         ("fused+graph", "auto", False, True), ("eager/bf16", "reference", True, False),
                                         ("fused/bf16", "auto", True, False), ("fused+graph/bf16", "auto", True, True)]:
        if bf16 and not args.bf16:
            continue
        if args.train_variants and label not in args.train_variants.split(","):
            continue
        stepper, one_step = training_step(model, batch, lr=1e-4, bf16=bf16, cuda_graphs=graphs)

        def step(one_step=one_step, backend=backend):
            with use_backend(backend):
                return one_step()

        rec = {}
        try:
            t0 = time.time()
            loss = step()
            _sync()
            rec["first_call_s"] = time.time() - t0
            rec["loss_finite"] = bool(torch.isfinite(loss))
            del loss  # (its autograd graph is not the next steps' to carry)
            rec.update(peak_memory(step))
            rec.update(time_cuda(step, args.train_reps, 2))
            rec["graphed"] = stepper.graphed
            if stepper.capture_error:
                rec["capture_error"] = stepper.capture_error
        except Exception as e:
            rec["error"] = f"{type(e).__name__}: {str(e)[:300]}"
        row["variants"][label] = rec
        keep(row)
        log(f"  train {name:20s} {label:18s} " + (f"{rec['median_ms']:8.2f} ms  {rec['peak_MiB']:8.0f} MiB"
                                                  + ("  (graphed)" if rec.get("graphed") else "")
                                                  if "median_ms" in rec else rec.get("error", "")))
        stepper.release()
        del stepper, one_step
        _empty_cache()
    del model
    _empty_cache()
    return row


def summarise(doc) -> dict:
    """Ratios the issues ask for, from the measured rows."""
    inf = {r["model"]: r["variants"] for r in doc["inference"]}
    s = {}

    def get(model, variant, key="median_ms"):
        return inf.get(model, {}).get(variant, {}).get(key)

    best = "fused+fold+graph"
    for v in ("eager", "eager+fold", "eager+fold+graph", "eager+compile", "fused", "fused+fold", "fused+fold+compiled",
              best):
        official = get("official-patchmatchnet", "torchscript")
        for m in ("patchmatchnet", "costformer-patchmatchnet"):
            if official and get(m, v):
                s[f"speedup_vs_official/{m}/{v}"] = official / get(m, v)
        a, b = get("patchmatchnet", v), get("costformer-patchmatchnet", v)
        if a and b:
            s[f"costformer_over_pmn_time/{v}"] = b / a
        ma, mb = get("patchmatchnet", v, "peak_MiB"), get("costformer-patchmatchnet", v, "peak_MiB")
        if ma and mb:
            s[f"costformer_over_pmn_memory/{v}"] = mb / ma
    for m in inf:  # like for like: the fused build over the eager one with the same folding / graph
        for eager_v, fused_v in (("eager+fold", "fused+fold"), ("eager+fold+graph", "fused+fold+graph")):
            if get(m, eager_v) and get(m, fused_v):
                s[f"speedup_vs_eager_fold/{m}/{fused_v}"] = get(m, eager_v) / get(m, fused_v)
        if get(m, "fused+fold/no-blocks") and get(m, "fused+fold"):
            s[f"blocks_speedup/{m}"] = get(m, "fused+fold/no-blocks") / get(m, "fused+fold")
        e = get(m, "eager")
        for v in ("eager+compile", "fused", "fused+fold", "fused+fold+compiled", best):
            if e and get(m, v):
                s[f"speedup_vs_eager/{m}/{v}"] = e / get(m, v)
    cf = "costformer-patchmatchnet"
    for m in ("casmvsnet", "costformer-casmvsnet", "unimvsnet", "costformer-unimvsnet"):
        for v in ("eager", "fused+fold"):
            if get(m, v) and get(cf, v):
                s[f"percent_of_costformer_pmn_time/{m}/{v}"] = 100 * get(m, v) / get(cf, v)
            if get(m, v, "peak_MiB") and get(cf, v, "peak_MiB"):
                s[f"percent_of_costformer_pmn_memory/{m}/{v}"] = 100 * get(m, v, "peak_MiB") / get(cf, v, "peak_MiB")
    train = {r["model"]: r["variants"] for r in doc.get("train_step", [])}

    def step_ms(model, variant):  # None where a graphed variant ran op by op (its capture failed)
        rec = train.get(model, {}).get(variant, {})
        return None if "graph" in variant and not rec.get("graphed") else rec.get("median_ms")

    for m, variants in train.items():  # the training goals: CostFormer over its backbone, bf16 over fp32
        for v in variants:
            if m.startswith("costformer-") and step_ms(m, v) and step_ms(m.removeprefix("costformer-"), v):
                s[f"train_costformer_over_backbone/{m.removeprefix('costformer-')}/{v}"] = (
                    step_ms(m, v) / step_ms(m.removeprefix("costformer-"), v))
            if v.endswith("/bf16") and step_ms(m, v) and step_ms(m, v.removesuffix("/bf16")):
                s[f"train_bf16_speedup/{m}/{v.removesuffix('/bf16')}"] = step_ms(m, v.removesuffix("/bf16")) / step_ms(m, v)
    return s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--train-models", default="patchmatchnet,costformer-patchmatchnet")
    ap.add_argument("--height", type=int, default=864)
    ap.add_argument("--width", type=int, default=1152)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--train-height", type=int, default=512)
    ap.add_argument("--train-width", type=int, default=640)
    ap.add_argument("--train-batch", type=int, default=0, help="the training rows' batch (default: each backbone's "
                    "own, PAPER_TRAINING)")
    ap.add_argument("--train-views", type=int, default=0, help="the training rows' views (default: each backbone's own)")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--train-reps", type=int, default=8)
    ap.add_argument("--train-variants", default="", help="comma-separated training rows to run (default all: eager, "
                    "fused, fused+graph and their /bf16 twins with --bf16)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--bf16", action="store_true", help="also bf16 autocast variants")
    ap.add_argument("--no-graphs", action="store_true")
    ap.add_argument("--variants", default="", help="comma-separated inference variants to run (default: all; "
                    "the graphed ones follow unless --no-graphs)")
    ap.add_argument("--compile", action="store_true", help="also torch.compile of the eager model (slow to compile) "
                    "and the fused model with compiled transformer layers")
    ap.add_argument("--compile-layers", action="store_true", help="also the fused model with compiled transformer layers")
    ap.add_argument("--official", default=str(ROOT.parent / "shared" / "peers" / "patchmatchnet" / "module_000007.pt"),
                    help="the official PatchmatchNet's TorchScript module, timed as a row of its own ('' or a missing "
                         "file: no such row)")
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    global DEVICE
    DEVICE = args.device
    if DEVICE == "cuda" and not torch.cuda.is_available():
        print("bench_e2e needs a CUDA GPU (or --device cpu for a smoke run at a small size)", file=sys.stderr)
        return 2
    torch.backends.cudnn.benchmark = True
    card = torch.cuda.get_device_name() if DEVICE == "cuda" else "cpu"
    if DEVICE == "cpu":
        args.no_graphs = True
    out_path = Path(args.out) if args.out else ROOT / "benchmarks" / "results" / (
        "e2e_" + card.replace(" ", "_").replace("/", "_") + ".json")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    doc = {"card": card, **run_metadata(), "command": " ".join(["python"] + sys.argv),
           "settings": {k: getattr(args, k) for k in ("height", "width", "views", "train_height", "train_width",
                                                         "train_batch", "train_views", "reps", "train_reps", "bf16", "compile", "compile_layers")},
           "cudnn_benchmark": True, "paper_v100": PAPER_V100,
           "paper_percent_of_costformer_pmn": PAPER_PERCENT_OF_COSTFORMER_PMN,
           "notes": "median of CUDA-event times around the whole call; peak_MiB = max_memory_allocated during one "
                    "call incl. weights and inputs; err = relative L2 of depth vs the eager fp32 run",
           "inference": [], "train_step": []}

    def log(msg):
        print(msg, flush=True)

    def save():
        doc["summary"] = summarise(doc)
        doc["wall_s"] = time.time() - t_start
        out_path.write_text(json.dumps(doc, indent=1))

    log(f"{card}: inference {args.width}x{args.height}, {args.views} views")
    if args.official and Path(args.official).is_file():
        doc["inference"].append(bench_official(args, log))
        save()
    def keeper(kind):  # each model's row is saved as each of its variants finishes (a time limit keeps them)
        def keep(row):
            if not doc[kind] or doc[kind][-1] is not row:
                doc[kind].append(row)
            save()
        return keep

    keep = keeper("inference")
    for name in filter(None, args.models.split(",")):
        keep(bench_inference(name, args, log, keep))
    own = "each backbone's own"
    log(f"training step {args.train_width}x{args.train_height}, batch {args.train_batch or own}, "
        f"views {args.train_views or own}")
    keep = keeper("train_step")
    for name in filter(None, args.train_models.split(",")):
        keep(bench_train_step(name, args, log, keep))
    save()
    log("\nsummary:")
    for k, v in doc["summary"].items():
        log(f"  {k:60s} {v:8.3f}")
    log(f"wrote {out_path} in {time.time() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
