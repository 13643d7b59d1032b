"""Compile every Triton kernel configuration the paper's shapes use for an sm_90a target, without a GPU.

Triton's interpreter accepts what the GPU compiler rejects (dot sizes, layouts), so a kernel can pass
every CPU test and fail to compile on the first device call. This script runs Triton's front end
and ``ptxas -v`` on this machine for each distinct configuration of CostFormer-PatchmatchNet at
1152x864 inference and 640x512 batch-4 training, in fp32 and bf16, and reports registers, spill
bytes and shared memory per configuration. It also shows whether a change moved register pressure.
This is not a timing: only ``bench_window_attention.py`` on a GPU says what is fast.

    python benchmarks/compile_check.py                 # every configuration, table to stdout
    python benchmarks/compile_check.py --out benchmarks/results/compile_check_sm90a.json
"""
from __future__ import annotations

import argparse
import functools
import importlib.util
import inspect
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _load(path: Path, name: str):
    """A module from a file, or a package from a folder (its modules loaded anew under ``name``), as a
    submodule of a package over kernels/ (the kernels import its ``launch`` module relatively)."""
    import sys

    parent = "_compile_check"
    if parent not in sys.modules:
        init = ROOT / "kernels" / "__init__.py"
        spec = importlib.util.spec_from_file_location(parent, init, submodule_search_locations=[str(init.parent)])
        sys.modules[parent] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[parent])
    name = f"{parent}.{name}"
    if path.is_dir():
        spec = importlib.util.spec_from_file_location(name, path / "__init__.py", submodule_search_locations=[str(path)])
    else:
        spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


@functools.lru_cache(maxsize=4)
def _ptxas(arch: int) -> str:
    """The ptxas this Triton uses for ``arch`` (its PTX version follows that one: Triton 3.9 takes
    its CUDA 13 ``ptxas-blackwell`` for sm_90 too), else the bundled ``ptxas``."""
    import triton

    try:
        from triton.backends.nvidia.compiler import get_ptxas

        return get_ptxas(arch).path
    except Exception:  # noqa: BLE001 - an older Triton: one bundled ptxas
        return os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "ptxas")


def _dot_pad(kern):
    """The kernel file's ``_dot_pad(n, dtype)`` (older kernel files padded every dot to 16)."""
    return getattr(kern, "_dot_pad", lambda n, dt: max(16, kern._next_pow2(n)))


_CHANNEL_STRIDES = ("sqc", "skc", "svc", "soc", "sgc", "sxc")
# fp32 whatever the activations: the bias table, the partials, LayerNorm's parameters, the row-wise scratch
_FP32_POINTERS = ("bias_ptr", "part_ptr", "lnw_ptr", "lnb_ptr", "ks_ptr", "vs_ptr", "scr_ptr", "stat_ptr", "biasd_ptr",
                  "lndw_ptr", "lndb_ptr", "ln1w_ptr", "ln1b_ptr", "ln2w_ptr", "ln2b_ptr")


def compile_one(kern, kname: str, consts: dict, ptr: str, num_warps: int, num_stages: int, arch: int,
                nvdisasm: str = "", pointers: dict | None = None, options: dict | None = None) -> dict:
    """Front end + ptxas for one configuration: registers, spill bytes, shared memory (or the error);
    with ``nvdisasm``, also the SASS instruction count per thread and how many are integer ones.
    ``pointers`` gives some pointer arguments their own element type (``{"grid_ptr": "*fp32"}``),
    ``options`` more of the launch's compile options (``{"enable_fp_fusion": False}``)."""
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    fn = getattr(kern, kname)
    signature = inspect.signature(fn.fn).parameters
    params = list(signature)
    consts = {k: v for k, v in consts.items() if k in params}  # an older kernel file may lack a knob
    for p, spec in signature.items():  # a constexpr left to its default, as a launch leaves it
        if p not in consts and spec.default is not inspect.Parameter.empty and "constexpr" in str(spec.annotation):
            consts[p] = spec.default
    row = dict(kernel=kname, consts=dict(consts), ptr=ptr, num_warps=num_warps, num_stages=num_stages)
    # as a launch specializes them: channel strides of 1 become constexpr 1 (the model's q, k, v, x
    # have channel stride 1), pointers are 16-byte aligned (Triton's tt.divisibility = 16). Without
    # these the offline compile saw no vector loads and other layouts than the GPU runs.
    consts.update({p: 1 for p in params if p in _CHANNEL_STRIDES})
    sig = {}
    for p in params:
        if p in consts:
            sig[p] = "constexpr"
        elif p == "tag_ptr":
            sig[p] = "*i32"
        elif p.endswith("_ptr"):
            sig[p] = (pointers or {}).get(p) or ("*fp32" if p in _FP32_POINTERS else ptr)
        elif p in ("scale", "eps", "scale_d", "eps_d", "eps1", "eps2", "interval_scale", "inv_n", "inv_v"):
            sig[p] = "fp32"
        else:
            sig[p] = "i32"
    attrs = {(params.index(p),): [["tt.divisibility", 16]] for p in params if sig[p].startswith("*")}
    try:
        src = ASTSource(fn=fn, signature=sig, constexprs={(params.index(n),): v for n, v in consts.items()}, attrs=attrs)
        cc = triton.compile(src, target=GPUTarget("cuda", arch, 32),
                            options={"num_warps": num_warps, "num_stages": num_stages, **(options or {})})
    except Exception as e:  # a GPU-compile error the interpreter never shows
        row["error"] = f"{type(e).__name__}: {str(e)[:300]}"
        return row
    ptxas = _ptxas(arch)
    with tempfile.TemporaryDirectory() as tmp:
        ptx = Path(tmp) / "k.ptx"
        ptx.write_text(cc.asm["ptx"])
        out = subprocess.run([ptxas, "-v", f"--gpu-name=sm_{arch}a", str(ptx), "-o", str(Path(tmp) / "k.cubin")],
                             capture_output=True, text=True).stderr
        if nvdisasm and (Path(tmp) / "k.cubin").exists():
            row.update(_sass_counts(subprocess.run([nvdisasm, "-c", str(Path(tmp) / "k.cubin")], capture_output=True,
                                                   text=True).stdout))
    regs = re.search(r"Used (\d+) registers", out)
    spill = re.search(r"(\d+) bytes spill stores", out)
    row.update(registers=int(regs.group(1)) if regs else None, spill_bytes=int(spill.group(1)) if spill else None,
               shared_bytes=int(cc.metadata.shared))
    if regs is None:  # the front end compiled; this ptxas said nothing usable (e.g. an older one than the PTX)
        row["ptxas"] = out.strip()[-300:]
    return row


# SASS opcodes of integer / address / predicate arithmetic (the rest: floating point, memory, MMA, control)
_INTEGER_OPS = {"IMAD", "ISETP", "SEL", "VIADD", "LOP3", "PRMT", "LEA", "IABS", "IADD3", "SHF", "PLOP3", "P2R", "R2P",
                "MOV", "IMNMX", "I2F", "F2I", "POPC", "FLO", "BREV", "SGXT", "BMSK", "IDP", "IMUL"}


_SASS_OP = re.compile(r"^\s*/\*[0-9a-f]+\*/\s+(?:@!?U?P[0-9T]+\s+)?([A-Z][A-Z0-9_]*)")


def _sass_counts(sass: str) -> dict:
    """Instruction count of a disassembly and its integer share (uniform-datapath ``U*`` ops
    included); and the innermost loop that holds ``MUFU`` (the softmax's exp2): its instructions
    and MUFU count (a row-wise key loop takes 2 MUFU per key, so instructions / (MUFU / 2) is the
    cost of one key for a warp of queries)."""
    ops = re.findall(_SASS_OP.pattern, sass, flags=re.M)
    integer = sum(1 for op in ops if op in _INTEGER_OPS or (op.startswith("U") and op[1:] in _INTEGER_OPS | {"LDC"}))
    row = {"sass_instructions": len(ops), "sass_integer": integer}
    lines = sass.splitlines()
    labels = {m.group(1): i for i, line in enumerate(lines) if (m := re.match(r"\s*(\.L_x_\d+):", line))}
    best = None
    for i, line in enumerate(lines):
        m = re.search(r"BRA\s+`\((\.L_x_\d+)\)", line)
        if m and labels.get(m.group(1), i) < i:  # a backward branch: a loop body
            body = [x for x in lines[labels[m.group(1)]:i + 1] if _SASS_OP.match(x)]
            mufu = sum(_SASS_OP.match(x).group(1) == "MUFU" for x in body)
            if mufu and (best is None or len(body) < best[0]):
                best = (len(body), mufu)
    if best:
        row.update(sass_loop_instructions=best[0], sass_loop_mufu=best[1])
    return row


def _unrolled_source(path: Path) -> Path:
    """A copy of the kernel package (or file) with every ``for x in range(...)`` loop as
    ``tl.static_range``: all loops of these kernels have compile-time bounds, so the static SASS
    count of the copy is the instructions one thread executes (the looped kernel's count is per loop body)."""
    out = Path(tempfile.mkdtemp()) / "window_attention_unrolled"
    files = sorted(path.glob("*.py")) if path.is_dir() else [path]
    out.mkdir()
    for f in files:
        text = re.sub(r"for (\w+) in range\(", r"for \1 in tl.static_range(", f.read_text())
        (out / f.name).write_text(text)
    return out if path.is_dir() else out / path.name


def _describe(row: dict) -> str:
    if "error" in row:
        return row["error"]
    shared = f"shared {row['shared_bytes'] // 1024:4d} KB"
    if row.get("registers") is None:
        return f"compiled; ptxas gave no register count ({row.get('ptxas', '')[:120]}); {shared}"
    sass = f"  sass {row['sass_instructions']:5d} ({row['sass_integer']} integer)" if "sass_instructions" in row else ""
    if "sass_loop_instructions" in row:
        sass += f"  innermost exp2 loop {row['sass_loop_instructions']} ({row['sass_loop_mufu']} MUFU)"
    return f"regs {row['registers']:3d}  spill {row['spill_bytes']:5d} B  {shared}{sass}"


def configurations(kern, bench) -> list[tuple]:
    """Distinct (kernel, constexprs, pointer dtype, warps, stages) of every paper case."""
    seen, out = set(), []
    for case in bench.paper_cases(include_large=True):
        b, d, h, w = case["shape"]
        heads, hd = case["heads"], case["head_dim"]
        c = heads * hd
        from costformer.ops.window_attention import effective_window

        win, shift = effective_window((d, h, w), case["window"], case["shift"])
        for dtype, ptr in ((torch.float32, "*fp32"), (torch.bfloat16, "*bf16")):
            pl = kern._plan((d, h, w), tuple(win), tuple(shift), tuple(case["window"]), heads, hd, dtype)
            common = dict(NH=heads, HD=hd, HDP=pl["hdp"], N_PAD=pl["n_pad"], G=pl["g"], PREC=pl["prec"])
            if hasattr(kern, "_common_args") and len(inspect.signature(kern._common_args).parameters) > 7:
                # the window geometry and the bias layout are constexpr
                common.update(kern._common_args(pl, b, (d, h, w), win, shift, heads, 1.0)[2])
                if hasattr(kern, "_bias_constexpr"):
                    common["BIAS"] = kern._bias_constexpr(pl, heads, win)
            cfgs = [
                ("_fwd_kernel", dict(common, BM=pl.get("fwd_bm", pl["bm"]), BN=pl.get("bn"),
                                     **({"QS": pl["fwd_qsplit"], "HS": pl["fwd_hsplit"]} if "fwd_qsplit" in pl else {})),
                 pl["num_warps"],
                 pl.get("fwd_stages", 3)),
                ("_bwd_kernel", dict(common, BM=pl["bm"], DBIAS=True, ITERS=1), pl["bwd_warps"], 3),
            ]
            if hasattr(kern, "_dbias_rows_per_program"):  # the bias-table gradient of the tile and row-wise backward
                n_rows = 1
                for t in case["window"]:
                    n_rows *= 2 * t - 1
                for g in dict.fromkeys((pl["g"], pl.get("rows_g", pl["g"]))):
                    block = g * pl["n_pad"]
                    bt = kern._dbias_rows_per_program(n_rows, block)
                    cfgs.append(("_dbias_kernel", dict(NH=heads, G=g, N_PAD=pl["n_pad"], BT=bt), kern._dbias_warps(bt, block), 3))
            if "rows_g" in pl and hd <= 16:  # the row-wise kernels (fwd="rows", bwd="rows", block="rows")
                rows_common = dict(common, CW=kern._rows_chunk_width(hd), C=c, G=pl["rows_g"])
                rows_common.pop("HDP", None)
                rows_common.pop("PREC", None)
                tiles = [(dict(RS=pl["n_pad"], BLOCK=pl["rows_g"] * pl["n_pad"]), pl["rows_warps"])]
                cfgs.append(("_bwd_rows_kernel", dict(rows_common, CP=kern._next_pow2(c), DBIAS=True), pl["rows_warps"], 1))
                for tile, warps in tiles:
                    cfgs.append(("_fwd_rows_kernel", dict(rows_common, CP=kern._next_pow2(c), **tile), warps, 1))
                    if c <= 64:
                        cfgs.append(("_attn_block_rows_kernel", dict(rows_common, HDP=pl["hdp"], CP=_dot_pad(kern)(c, dtype),
                                                                     PREC=pl["prec"], HAS_RES=True, **tile), warps, 1))
            if c <= 64 and hasattr(kern, "_attn_block_kernel"):
                pad = _dot_pad(kern)
                cp = pad(c, dtype)
                for has_res in (True, False):
                    cfgs.append(("_attn_block_kernel", dict(common, C=c, CP=cp, BM=pl.get("block_bm", pl["bm"]),
                                                            BN=pl.get("bn"), HAS_RES=has_res,
                                                            **({"QS": pl["block_qsplit"], "KVW": pl["block_kv"] == "window"}
                                                               if "block_qsplit" in pl else {})),
                                 pl["num_warps"],
                                 pl.get("fwd_stages", 3)))
                hid = 4 * c
                hidp = pad(hid, dtype)
                cfgs.append(("_mlp_block_kernel", dict(C=c, CP=cp, HID=hid, HIDP=hidp, BM=32 if hidp <= 64 else 16,
                                                       PREC=pl["prec"], WDT=_tl_dtype(dtype)), 8 if hidp >= 256 else 4, 3))
            for kname, consts, warps, stages in cfgs + _embedding_cfgs(kern, pl["prec"], dtype):
                key = (kname, tuple(sorted(consts.items())), ptr, warps, stages)
                if key not in seen:
                    seen.add(key)
                    out.append((kname, consts, ptr, warps, stages))
    return out


@functools.lru_cache(maxsize=1)
def _embedding_shapes() -> tuple:
    """(K, N, NORM_IN, HAS_RES) of every (re-)embedding of CostFormer-PatchmatchNet, from its weights."""
    from costformer import build_model

    model = build_model("costformer-patchmatchnet").backbone
    shapes = []
    for m in model.cost_transformers.values():
        e, k = m.embed.out_channels, m.embed.weight[0].numel()
        shapes += [(k, e, False, False), (e, k, True, False)]
        g = m.embed.in_channels
        shapes += [("patch", (g,) + tuple(m.patch_size[1:]), k, e, False), ("patch", (g,) + tuple(m.patch_size[1:]), e, k, True)]
    for m in model.regression_transformers.values():
        e, d = m.embed.out_channels, m.depth
        shapes += [(d, e, False, False), (e, d, True, True)]
    return tuple(dict.fromkeys(shapes))


def _embedding_cfgs(kern, prec: str, dtype=torch.float32) -> list[tuple]:
    """``_linear_norm_kernel`` at every (re-)embedding of CostFormer-PatchmatchNet (from the model's weights)."""
    if not hasattr(kern, "_linear_norm_kernel"):
        return []
    out = []
    for shape in _embedding_shapes():
        if shape[0] == "patch":  # RDACT's embedding / REC on the volume (_patch_linear_norm_kernel)
            _, (g, ph, pw), k, n, norm_in = shape
            if hasattr(kern, "_patch_linear_norm_kernel"):
                kp, np_ = _dot_pad(kern)(k, dtype), _dot_pad(kern)(n, dtype)
                out.append(("_patch_linear_norm_kernel", dict(G=g, PH=ph, PW=pw, K=k, KP=kp, N=n, NP=np_, cw=1, I64=False,
                                                              BM=32 if kp * np_ <= 64 * 64 else 16, NORM_IN=norm_in,
                                                              PREC=prec), 4, 3))
            continue
        k, n, norm_in, has_res = shape
        kp, np_ = _dot_pad(kern)(k, dtype), _dot_pad(kern)(n, dtype)
        base = dict(K=k, KP=kp, N=n, NP=np_, BM=32 if kp * np_ <= 64 * 64 else 16, NORM_IN=norm_in, HAS_RES=has_res,
                    PREC=prec, WDT=_tl_dtype(dtype), PER_BATCH=False)  # (dropped for a kernel file without the knob)
        out.append(("_linear_norm_kernel", base, 4, 3))
        if "PER_BATCH" in inspect.signature(kern._linear_norm_kernel.fn).parameters and not norm_in:
            # COSTFORMER_LN_GRID=batch on RRT's pixel-contiguous cost (pixel stride 1 specialised)
            out.append(("_linear_norm_kernel", dict(base, PER_BATCH=True, sxp=1), 4, 3))
    return out


def _tl_dtype(dtype: torch.dtype):
    """A torch dtype as Triton's (the kernels' ``WDT`` constexpr: the products' dtype)."""
    import triton.language as tl

    return {torch.float32: tl.float32, torch.bfloat16: tl.bfloat16, torch.float16: tl.float16}[dtype]


def training_configurations() -> list[tuple]:
    """``(kernel file, kernel, consts, ptr, pointers, warps, options)`` of the transformer ops that train
    fused, at CostFormer-PatchmatchNet's widths (RDACT E = 4 / 8, the RRT's E = 8 / 16 / 32): the MLP
    block, the LN + qkv projection (``norm_head``) and the output projection with its residual
    (``linear``: LN False), forward and backward, in fp32 and as bf16 autocast trains them (fp32
    weights, products in bf16: ``WDT``), at the launchers' block sizes."""
    kern = _load(ROOT / "kernels" / "window_attention", "_compile_check_training")
    fp32 = "*fp32"
    out = []
    for dtype in (torch.float32, torch.bfloat16):
        wdt, prec = _tl_dtype(dtype), ("tf32x3" if dtype == torch.float32 else "tf32")
        out_ptr = {"o_ptr": "*bf16"} if dtype == torch.bfloat16 else {}  # norm_head's qkv out under autocast
        for e in (4, 8, 16, 32):
            hid = 4 * e
            cp, hidp = kern._dot_pad(e, dtype), kern._dot_pad(hid, dtype)
            out.append((kern, "_mlp_block_kernel", dict(C=e, CP=cp, HID=hid, HIDP=hidp, BM=32 if hidp <= 64 else 16,
                                                        PREC=prec, WDT=wdt), fp32, {}, 8 if hidp >= 256 else 4, {}))
            bcp, bhidp = kern.bwd_pads(e, hid)
            out.append((kern, "_mlp_block_bwd_kernel", dict(C=e, CP=bcp, HID=hid, HIDP=bhidp,
                                                            BM=32 if bhidp <= 64 else 16, PREC=prec, WDT=wdt),
                        fp32, {}, 4 if bcp * bhidp <= 1024 else 8, {}))
            k, n = e, 3 * e
            kp, np_ = kern._dot_pad(k, dtype), kern._dot_pad(n, dtype)
            out.append((kern, "_linear_norm_kernel", dict(K=k, KP=kp, N=n, NP=np_, BM=kern._linear_norm_rows(kp, np_),
                                                          NORM_IN=True, HAS_RES=False, PREC=prec, WDT=wdt,
                                                          PER_BATCH=True), fp32, out_ptr, 4, {}))
            bkp, bnp = kern.bwd_pads(k, n)
            out.append((kern, "_norm_linear_bwd_kernel", dict(K=k, KP=bkp, N=n, NP=bnp, BM=32 if bnp <= 64 else 16,
                                                              PREC=prec, WDT=wdt),
                        fp32, {"dy_ptr": "*bf16"} if dtype == torch.bfloat16 else {},
                        4 if bkp * bnp <= 1024 else 8, {}))
            # the output projection with its residual (no LayerNorm): bf16 attention output in, fp32 out
            kp = kern._dot_pad(e, dtype)
            x_ptr = {"x_ptr": "*bf16"} if dtype == torch.bfloat16 else {}
            out.append((kern, "_linear_norm_kernel", dict(K=e, KP=kp, N=e, NP=kp, BM=kern._linear_norm_rows(kp, kp),
                                                          NORM_IN=True, HAS_RES=True, PREC=prec, WDT=wdt,
                                                          PER_BATCH=True, LN=False), fp32, x_ptr, 4, {}))
            bkp, = kern.bwd_pads(e)
            out.append((kern, "_norm_linear_bwd_kernel", dict(K=e, KP=bkp, N=e, NP=bkp, BM=32 if bkp <= 64 else 16,
                                                              PREC=prec, WDT=wdt, LN=False),
                        fp32, {**x_ptr, "dx_ptr": x_ptr["x_ptr"]} if x_ptr else {}, 4 if bkp * bkp <= 1024 else 8, {}))
    return out


def patchmatchnet_configurations() -> list[tuple]:
    """``(kernel file, kernel, consts, ptr, pointers, warps, options)`` of PatchmatchNet's own fused ops at
    its shapes (stages 1-3: C = 16 / 32 / 64 channels in G = 4 / 8 / 8 groups, K = 9 evaluation
    neighbours; the training nets' 1x1x1 convs), with fp32 and bf16 activations, at the
    launchers' block sizes."""
    pw = _load(ROOT / "kernels" / "pointwise_net.py", "_compile_check_pointwise_net")
    nc = _load(ROOT / "kernels" / "neighbour_correlation.py", "_compile_check_neighbour_correlation")
    aa = _load(ROOT / "kernels" / "adaptive_aggregation.py", "_compile_check_adaptive_aggregation")
    pc = _load(ROOT / "kernels" / "pointwise_conv.py", "_compile_check_pointwise_conv")
    fp32 = "*fp32"
    out = []
    for act in (fp32, "*bf16"):
        for g in (4, 8):  # the similarity / view-weight nets (G groups in), the feature-weight net (G = 4 or 8)
            out.append((pw, "pointwise_net_kernel", dict(G=g, C1=16, C1P=16, C2=8, BLOCK=pw.BLOCK), act,
                        {"w0_ptr": fp32, "b0_ptr": fp32, "w1_ptr": fp32, "b1_ptr": fp32, "w2_ptr": fp32, "b2_ptr": fp32},
                        pw.NUM_WARPS, {}))
        for c, g in ((16, 4), (32, 8), (64, 8)):
            out.append((nc, "neighbour_correlation_kernel", dict(C=c, G=g, GP=g, K=9, BLOCK=nc.BLOCK), act,
                        {"grid_ptr": fp32, "out_ptr": fp32}, nc.NUM_WARPS, {}))
        out.append((aa, "adaptive_aggregation_kernel", dict(K=9, BLOCK=aa.BLOCK), act,
                    {"inv_ptr": fp32, "grid_ptr": fp32, "fw_ptr": fp32, "out_ptr": fp32}, aa.NUM_WARPS,
                    {"enable_fp_fusion": False}))
        # the nets' layers in training (G → 16 → 8 → 1), forward and backward
        for cin, cout, bias in ((4, 16, False), (8, 16, False), (16, 8, False), (8, 1, True)):
            consts = dict(CIN=cin, COUT=cout, COUTP=cout, BLOCK=pc.block_for(cout))
            out.append((pc, "pointwise_conv_fwd_kernel", dict(consts, HAS_BIAS=bias), act,
                        {"w_ptr": fp32, "b_ptr": fp32}, pc.NUM_WARPS, {}))
            out.append((pc, "pointwise_conv_bwd_kernel", dict(consts, NEED_DX=True), act,
                        {"w_ptr": fp32, "part_ptr": fp32}, pc.NUM_WARPS, {}))
    return out


def cascade_configurations() -> list[tuple]:
    """``(kernel file, kernel, consts, ptr, pointers, warps, options)`` of the cascades' cost kernels at their
    three stages of a 1152x864 image with 4 source views (C 32 / 16 / 8 channels, D 48 / 32 / 8 hypotheses):
    CasMVSNet's variance forward and backward and UniMVSNet's adaptive cost, fp32 and bf16 features, at
    the launchers' block sizes (``kernels/correlation.py``)."""
    corr = _load(ROOT / "kernels" / "correlation.py", "_compile_check_correlation")
    fp32 = "*fp32"
    out = []
    for act in (fp32, "*bf16"):
        for c, d in ((32, 48), (16, 32), (8, 8)):
            for kname, target in (("var_fwd_kernel", 2048), ("var_bwd_kernel", 1024)):
                bc, _, bp = corr._var_blocks(c, target, None)
                pointers = {"proj_ptr": fp32, "depth_ptr": fp32, "gsrc_ptr": fp32}
                out.append((corr, kname, dict(D=d, V=4, BLOCK_P=bp, BLOCK_C=bc), act, pointers, 4, {}))
            bc = corr._p2(c)
            out.append((corr, "view_adaptive_fwd_kernel", dict(D=d, V=4, BLOCK_P=corr._block_p(bc, 1024), BLOCK_C=bc),
                        act, {"proj_ptr": fp32, "depth_ptr": fp32, "par_ptr": fp32}, 4, {}))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--only", default="", help="comma-separated kernel names")
    ap.add_argument("--kernels", default=str(ROOT / "kernels" / "window_attention"),
                    help="the kernel package folder (or an older single kernel file)")
    ap.add_argument("--sass", action="store_true", help="also count SASS instructions (needs nvdisasm: "
                    "`pip install nvidia-cuda-nvdisasm`, or --nvdisasm PATH)")
    ap.add_argument("--nvdisasm", default="", help="the nvdisasm binary (default: PATH, then the pip package)")
    ap.add_argument("--unroll", action="store_true", help="compile the kernels with their loops unrolled, so that "
                    "--sass counts the instructions a thread executes")
    ap.add_argument("--patchmatchnet", action="store_true", help="PatchmatchNet's kernels (pointwise net, neighbour "
                    "correlation, adaptive aggregation) instead of the window-attention ones")
    ap.add_argument("--cascades", action="store_true", help="the cascades' cost kernels (CasMVSNet's variance, "
                    "UniMVSNet's adaptive cost) instead of the window-attention ones")
    ap.add_argument("--training", action="store_true", help="the transformer ops that train fused (MLP block, LN + "
                    "qkv), forward and backward, fp32 and bf16 autocast, instead of the inference configurations")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    nvdisasm = ""
    if args.sass:
        nvdisasm = args.nvdisasm or shutil.which("nvdisasm") or ""
        if not nvdisasm:
            try:
                import nvidia  # the nvidia-cuda-nvdisasm wheel installs nvidia/cu*/bin/nvdisasm
                found = sorted(Path(list(nvidia.__path__)[0]).glob("cu*/bin/nvdisasm"))
                nvdisasm = str(found[-1]) if found else ""
            except ImportError:
                pass
        if not nvdisasm:
            raise SystemExit("--sass needs nvdisasm: pip install nvidia-cuda-nvdisasm, or pass --nvdisasm PATH")
    sys.path.insert(0, str(ROOT))
    # Triton decides at definition time: interpreted kernels (TRITON_INTERPRET=1, as CI sets) cannot compile
    os.environ.pop("TRITON_INTERPRET", None)
    if args.patchmatchnet or args.cascades or args.training:
        sets = (patchmatchnet_configurations() if args.patchmatchnet else
                cascade_configurations() if args.cascades else training_configurations())
        todo = [(kern, kname, consts, ptr, warps, 1, pointers, options)
                for kern, kname, consts, ptr, pointers, warps, options in sets]
    else:
        kern = _load(_unrolled_source(Path(args.kernels)) if args.unroll else Path(args.kernels), "_compile_check_kernels")
        bench = _load(ROOT / "benchmarks" / "bench_window_attention.py", "_compile_check_bench")
        todo = [(kern, kname, consts, ptr, warps, stages, None, None)
                for kname, consts, ptr, warps, stages in configurations(kern, bench)]
    only = set(filter(None, args.only.split(",")))
    rows = []
    for kern, kname, consts, ptr, warps, stages, pointers, options in todo:
        if only and kname not in only:
            continue
        row = compile_one(kern, kname, consts, ptr, warps, stages, args.arch, nvdisasm, pointers, options)
        rows.append(row)
        shown = {k: v for k, v in consts.items() if k not in ("PREC",)}
        result = _describe(row)
        print(f"{kname:20s} {ptr:6s} w{warps} s{stages} {json.dumps(shown, default=str):90s} {result}", flush=True)
    errors = [r for r in rows if "error" in r]
    spilling = [r for r in rows if (r.get("spill_bytes") or 0) > 0]
    print(f"{len(rows)} configurations for sm_{args.arch}a: {len(errors)} failed to compile, {len(spilling)} spill")
    if args.out:
        command = " ".join(["python", os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])
        Path(args.out).write_text(json.dumps({"command": command, "arch": f"sm_{args.arch}a", "rows": rows}, indent=1,
                                              default=str))
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
