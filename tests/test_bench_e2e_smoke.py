"""The end-to-end benchmark script runs (``--device cpu`` smoke mode, tiny sizes) and its tables render.

Not a measurement: this keeps ``benchmarks/bench_e2e.py`` and ``benchmarks/tables.py`` from rotting
between GPU runs (a broken script would waste a device call)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def test_bench_e2e_cpu_smoke_and_tables(tmp_path):
    out = tmp_path / "e2e.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_e2e.py"), "--device", "cpu",
           "--models", "patchmatchnet,costformer-patchmatchnet", "--train-models", "costformer-patchmatchnet",
           "--height", "32", "--width", "40", "--views", "3", "--train-height", "32", "--train-width", "40",
           "--train-batch", "1", "--reps", "1", "--train-reps", "1", "--warmup", "0", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    assert doc["card"] == "cpu"
    official = [r for r in doc["inference"] if r["model"] == "official-patchmatchnet"]
    peers = ROOT.parent / "shared" / "peers" / "patchmatchnet" / "module_000007.pt"
    assert len(official) == int(peers.is_file())  # the official module's row where its file is at hand
    for row in official:
        assert row["variants"]["torchscript"]["median_ms"] > 0
        pmn = next(r for r in doc["inference"] if r["model"] == "patchmatchnet")["variants"]
        assert pmn["eager"]["err_depth_vs_official"] == 0.0  # the shipped weights are the official ones: bit-exact
        assert pmn["fused+fold"]["err_depth_vs_official"] < 1e-4
    for row in doc["inference"]:
        if row["model"] == "official-patchmatchnet":
            continue
        assert row["weights"].startswith(f"costformer/weights/{row['model']}.pt")  # trained: a wrong kernel shows
        for label in ("eager", "eager+fold", "fused", "fused+fold"):
            v = row["variants"][label]
            assert "error" not in v, v
            assert v["finite"] and v["median_ms"] > 0
        # folding is exact to rounding, which the perturbed, untrained plug-ins amplify (bench_e2e's doc)
        bound = 1e-3 if row["model"].startswith("costformer") else 1e-4
        assert row["variants"]["fused+fold"]["err_depth_vs_eager"] < bound
        if row["model"].startswith("costformer"):
            assert row["variants"]["fused+fold/no-blocks"]["err_depth_vs_eager"] < bound
    step = doc["train_step"][0]["variants"]
    assert step["eager"]["loss_finite"] and step["fused"]["loss_finite"]
    assert "costformer_over_pmn_time/eager" in doc["summary"]
    assert "speedup_vs_eager_fold/patchmatchnet/fused+fold" in doc["summary"]
    assert doc["commit"] and doc["torch"] == __import__("torch").__version__ and "env" in doc
    t = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tables.py"), str(out)], capture_output=True,
                       text=True, timeout=60, cwd=ROOT)
    assert t.returncode == 0, t.stderr
    assert "| costformer-patchmatchnet |" in t.stdout and "Training step" in t.stdout
    assert "fused+fold/no-blocks" in t.stdout


def test_bench_e2e_runs_the_chosen_variants_only(tmp_path):
    out = tmp_path / "e2e.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_e2e.py"), "--device", "cpu", "--official", "",
           "--models", "patchmatchnet", "--variants", "eager,fused+fold", "--train-models", "", "--height", "32",
           "--width", "40", "--views", "3", "--reps", "1", "--warmup", "0", "--no-graphs", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    assert [row["model"] for row in doc["inference"]] == ["patchmatchnet"]
    assert sorted(doc["inference"][0]["variants"]) == ["eager", "fused+fold"]


@pytest.mark.parametrize("mode", ["forward", "training step"])
def test_profile_model_cpu_smoke(tmp_path, mode):
    out = tmp_path / "prof.txt"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "profile_model.py"), "--device", "cpu", "--height", "32",
           "--width", "40", "--views", "3", "--batch", "1", "--reps", "1", "--rows", "200", "--out", str(out)]
    r = subprocess.run(cmd + (["--train"] if mode == "training step" else []), capture_output=True, text=True,
                       timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    text = out.read_text()
    assert f"per {mode} (no profiler): host_ms" in text
    assert "module:backbone.cost_transformers" in text or "module:backbone.patchmatch" in text


def test_window_attention_table_renders(tmp_path):
    """tables.py on a window-attention result: every row has as many cells as the header."""
    case = {"name": "infer/x", "dtype": "float32", "windows": 5, "eager_fwd_ms": 1.0, "fused_fwd_ms": 0.1,
            "fused_graph_fwd_ms": 0.05, "speedup_fwd": 10.0, "eager_fwdbwd_ms": 3.0,
            "fused_fwdbwd_ms": 0.3, "speedup_fwdbwd": 10.0, "floor_fwd_ms": 0.01, "graph_fwd_over_floor": 5.0,
            "err_out": 1e-6, "err_dqkv": 2e-6, "err_dtable": 3e-6}
    doc = {"card": "card", "copy_bandwidth_GBps": 3000.0, "cases": [case],
           "model_totals": {"infer/float32": {k: case[k] for k in ("eager_fwd_ms", "fused_fwd_ms", "fused_graph_fwd_ms",
                                                                    "eager_fwdbwd_ms", "fused_fwdbwd_ms")}}}
    path = tmp_path / "window_attention.json"
    path.write_text(json.dumps(doc))
    t = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tables.py"), str(path)], capture_output=True,
                       text=True, timeout=60, cwd=ROOT)
    assert t.returncode == 0, t.stderr
    tables = [[line for line in block.splitlines() if line.startswith("|")] for block in t.stdout.split("\n\n")]
    tables = [rows for rows in tables if rows]
    assert len(tables) == 2
    for rows in tables:
        assert len({row.count("|") for row in rows}) == 1, rows
    assert "| infer/x | float32 | 5 |" in t.stdout


def test_sweep_table_ranks_variants_against_the_default(tmp_path):
    """tables.py on a sweep-only result: fastest first, speed-ups over the same group's default,
    a failed variant listed last as an error, and no speed-up where a group has no default."""
    def row(direction, variant, ms, err):
        return dict(case="infer/x", dtype="torch.float32", dir=direction, variant=variant, ms=ms, err_vs_default=err)

    sweep = [row("fwd", {}, 0.2, 0.0), row("fwd", {"fwd": "rows"}, 0.05, 1e-7),
             row("fwd", {"fwd": "rows", "rows_per_sm": 4}, "RuntimeError('a|b')", None),
             row("fwd", {"fwd": "rows", "rows_per_sm": 4}, 0.4, 2e-7), row("bwd", {"bwd": "rows"}, 0.3, 3e-7)]
    path = tmp_path / "window_attention_rows.json"
    path.write_text(json.dumps({"card": "card", "copy_bandwidth_GBps": 3000.0, "cases": [], "sweep": sweep}))
    t = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tables.py"), str(path)], capture_output=True,
                       text=True, timeout=60, cwd=ROOT)
    assert t.returncode == 0, t.stderr
    rows = [line for line in t.stdout.splitlines() if line.startswith("| infer/x")]
    assert len({line.count("|") for line in rows}) == 1, rows
    assert [r.split("|")[4].strip() for r in rows] == ["fwd=rows", "default", "fwd=rows, rows_per_sm=4",
                                                       "fwd=rows, rows_per_sm=4", "bwd=rows"]
    assert "| 4.00x |" in rows[0] and "| 1.00x |" in rows[1] and "| 0.50x |" in rows[2]
    assert "error: RuntimeError('a/b')" in rows[3]
    assert rows[4].split("|")[6].strip() == "–"  # the backward group has no default to compare with


def _compile_check(*args: str) -> str:
    """``benchmarks/compile_check.py ARGS``'s output, which must succeed (skipped where this Triton has no
    bundled ptxas to compile for sm_90a offline)."""
    import os

    import triton

    if not os.path.exists(os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "ptxas")):
        pytest.skip("this Triton has no bundled ptxas")
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "compile_check.py"), *args],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return r.stdout


def test_compile_check_for_sm90a():
    """The GPU compiler accepts what the interpreter ran: the MLP block configurations of the
    paper's shapes compile for sm_90a offline (Triton's front end + its bundled ptxas, no GPU)."""
    assert "0 failed to compile" in _compile_check("--only", "_mlp_block_kernel")


def test_patchmatchnet_kernels_compile_for_sm90a():
    """PatchmatchNet's fused kernels (adaptive aggregation here; the JSON in benchmarks/results has
    all twelve configurations) compile for sm_90a offline, fp32 and bf16, without spilling."""
    out = _compile_check("--patchmatchnet", "--only", "adaptive_aggregation_kernel")
    assert "2 configurations for sm_90a: 0 failed to compile, 0 spill" in out


def test_unimvsnet_adaptive_cost_kernel_compiles_for_sm90a():
    """UniMVSNet's fused adaptive cost compiles for sm_90a offline at its three stages, fp32 and bf16,
    without spilling (the JSON in benchmarks/results has the cascades' variance kernels beside it)."""
    out = _compile_check("--cascades", "--only", "view_adaptive_fwd_kernel")
    assert "6 configurations for sm_90a: 0 failed to compile, 0 spill" in out


def test_trainable_transformer_kernels_compile_for_sm90a():
    """The fused backwards of the LN + qkv projection and of the output projection (no LayerNorm)
    compile for sm_90a offline in fp32 and as bf16 autocast trains them (fp32 weights, the products in
    bf16: ``WDT``), without spilling (the JSON in benchmarks/results has the MLP block and the forwards)."""
    out = _compile_check("--training", "--only", "_norm_linear_bwd_kernel")
    assert "16 configurations for sm_90a: 0 failed to compile, 0 spill" in out
    assert out.count('"WDT": "bf16"') == 8 and out.count('"LN": false') == 8


def test_bench_blocks_cpu_smoke(tmp_path):
    """``bench_blocks.py`` runs in the interpreter (one tiny layer, three launch variants, the MLP)
    and every fused path matches the eager composition."""
    out = tmp_path / "blocks.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_blocks.py"), "--device", "cpu", "--tiny",
           "--dtypes", "float32", "--variants", "--variant", "block_qsplit=2", "--variant", "block_kv=window",
           "--variant", "block=rows", "--mlp", "--only", "infer1152x864/rrt_s1_D8_E8_shift", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    (row,) = doc["rows"]
    assert {"eager", "unfused", "fused", "mlp_eager", "mlp_fused", "block_qsplit=2", "block_kv=window", "block=rows"} <= set(row["ms"])
    assert "block_bm=16" not in row["ms"]
    assert all(isinstance(v, float) for v in row["ms"].values()), row["ms"]
    assert max(row["err"].values()) < 1e-5, row["err"]
    assert doc["per_forward_ms"]["float32"]["fused"] > 0


def test_bench_linear_norm_cpu_smoke(tmp_path):
    """``bench_linear_norm.py`` records a forward's embeddings and heads (RDACT's patch embedding
    and REC on the volume, and on the padded copy where H or W is not a multiple of the patch;
    RRT's with its pixel-contiguous cost) and replays them on both launch grids in the
    interpreter, matching the reference (not trivially: the zero-initialised heads are replaced)."""
    out = tmp_path / "ln.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_linear_norm.py"), "--device", "cpu",
           "--height", "64", "--width", "80", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    rows = doc["rows"]
    assert {r["op"] for r in rows} == {"embed_norm", "norm_head", "patch_embed_norm", "patch_norm_head"}
    assert any(r["x_strides"][1] == 1 for r in rows)  # RRT's tokens: the pixel axis is the contiguous one
    assert any(r["residual_strides"] for r in rows)  # RRT's head, with its residual in the cost's layout
    assert any(r.get("weight_randomised") for r in rows)
    for row in rows:
        assert set(row["ms"]) == {"eager", "fused"}
        assert 0 < max(row["err"].values()) < 1e-5, row["err"]




def test_host_path_counts_the_fused_launches(tmp_path):
    """benchmarks/host_path.py: every row timed both ways, the plug-ins' launches counted (RDACT's
    layer: DA-MSA2, DA-MSA1, MLP; the RRT: embedding, 2 x (MSA, MLP), head), CostFormer's forward
    launching more fused kernels than its backbone's with about the same ATen ops."""
    out = tmp_path / "host.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "host_path.py"), "--batches", "1", "--json", str(out)],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = {row["name"].split(",")[0].split(" (")[0]: row for row in json.loads(out.read_text())["rows"]}
    assert rows["RDACT DASTL layer"]["launches"] == 3 and rows["RRT"]["launches"] == 6
    pmn, cf = rows["patchmatchnet forward 64x64"], rows["costformer-patchmatchnet forward 64x64"]
    assert cf["launches"] > pmn["launches"] > 0 and abs(cf["aten_ops"] - pmn["aten_ops"]) < 0.05 * pmn["aten_ops"]
    assert all(row["direct_us"] > 0 and row["dispatched_us"] > 0 for row in rows.values())
    doc = json.loads(out.read_text())
    assert doc["plugins_host_ms"] == round((cf["direct_us"] - pmn["direct_us"]) / 1e3, 2)
    assert doc["costformer_over_patchmatchnet_host"] == round(cf["direct_us"] / pmn["direct_us"], 3)


def test_bf16_account_cpu_smoke(tmp_path):
    """benchmarks/bf16_account.py on the CPU at a tiny size: both dtypes profiled, every group with
    its two times, the unmoved and moved shares adding up to fp32's total, a bound computed."""
    out = tmp_path / "bf16.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bf16_account.py"), "--device", "cpu", "--height",
                        "32", "--width", "40", "--views", "2", "--reps", "1", "--json", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    (res,) = json.loads(out.read_text())["results"]
    assert res["groups"] and all({"fp32_ms", "bf16_ms"} <= set(g) for g in res["groups"])
    total = res["unmoved_fp32_ms"] + res["moved_fp32_ms"]
    assert abs(total - res["fp32_kernel_busy_ms"]) < 0.01 * res["fp32_kernel_busy_ms"] + 0.002
    assert res["bound_if_moved_halve"] > 0


@pytest.mark.parametrize("script,args", [("bench_pyramid_merge.py", []), ("bf16_account.py", []),
                                         ("host_path.py", ["--device", "cuda"])])
def test_gpu_benchmarks_say_they_need_a_gpu(script, args):
    if torch.cuda.is_available():
        pytest.skip("a GPU is here")
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "GPU" in r.stderr, r.stderr[-1000:]
