"""benchmarks/tables.py: the README's generated tables match their committed JSON."""
import json
from pathlib import Path

import pytest
from conftest import benchmark_module

ROOT = Path(__file__).resolve().parents[1]


def _tables():
    return benchmark_module("tables")


def test_the_readme_tables_are_made_from_the_committed_json():
    tables = _tables()
    text = (ROOT / "README.md").read_text()
    blocks = list(tables.BLOCK.finditer(text))
    assert blocks, "the README has no generated table"
    assert tables.rewrite_blocks(text, ROOT) == text, "run: python benchmarks/tables.py --readme README.md"


def test_a_block_is_rewritten_from_its_file_and_a_stale_one_is_found(tmp_path):
    tables = _tables()
    doc = {"card": "Test Card", "views": 5, "command": "python benchmarks/bench_memory.py",
           "sizes": [{"size": "64x48", "rows": [{"variant": "ours fp32", "median_ms": 1.25, "peak_above_inputs_MiB": 10.4},
                                                {"variant": "official fp32", "error": "out of memory"}]}]}
    (tmp_path / "m.json").write_text(json.dumps(doc))
    md = tmp_path / "README.md"
    md.write_text("before\n<!-- table: m.json -->\nstale numbers\n<!-- end table -->\nafter\n")
    assert tables.main(["--readme", str(md), "--check"]) == 1
    assert tables.main(["--readme", str(md)]) == 0
    out = md.read_text()
    assert "| ours fp32 | 1.2 / 10 |" in out and "| official fp32 | does not fit |" in out and "stale" not in out
    assert out.startswith("before\n") and out.endswith("<!-- end table -->\nafter\n")
    assert tables.main(["--readme", str(md), "--check"]) == 0
    with pytest.raises(ValueError):
        tables.table({"unknown": 1})


def test_a_graphed_training_row_whose_capture_failed_is_marked():
    from conftest import benchmark_module

    tables = benchmark_module("tables")
    ok = {"median_ms": 214.6, "peak_MiB": 9226.0, "graphed": True}
    assert tables._train_cell("fused+graph", ok) == "214.6 / 9226"
    assert tables._train_cell("fused+graph", {**ok, "graphed": False}).endswith("(capture failed: op by op)")
    assert tables._train_cell("fused", {**ok, "graphed": False}) == "214.6 / 9226"
    assert tables._train_cell("fused", None) == "–" and tables._train_cell("fused", {"error": "x"}) == "err"


def test_a_comparison_gives_each_trained_model_its_spread_and_a_baseline_its_figure():
    tables = _tables()
    scored = lambda err, moto: {"all": {"abs_error": err, "within_2_%": 10.0, "e1_%": 50.0},  # noqa: E731
                                "motorcycle": {"within_1%_rel_%": moto, "within_5%_rel_%": 90.0, "median_rel_error_%": 0.6}}
    per_seed = {"cf": {"0": scored(2.0, 68.0), "1": scored(4.0, 70.0)}, "official": {"0": scored(5.0, 67.1)}}
    summary = {m: {kind: {k: {"mean": sum(per_seed[m][s][kind][k] for s in per_seed[m]) / len(per_seed[m]),
                              "std": 1.0 if m == "cf" else 0.0} for k in per_seed[m]["0"][kind]}
                   for kind in per_seed[m]["0"]} for m in per_seed}
    doc = {"card": "Test Card", "settings": {"steps": 10, "width": 64, "height": 64, "batch_size": 1, "views": 3,
                                             "lr": 1e-4, "init": "w.pt"},
           "baselines": {"official": "w.pt"}, "per_seed": per_seed, "summary": summary}
    text = tables.table(doc)
    assert "| cf | 2 | 3.00 ± 1.00 | 10.0 ± 1.0 | 50.0 ± 1.0 | – | – | – | – | 69.0 ± 1.0 |" in text
    assert "| official | as they are | 5.00 | 10.0 | 50.0 | – | – | – | – | 67.1 |" in text


def test_inference_ratios_are_taken_from_the_rows_each_against_its_own_twin():
    tables = _tables()
    row = lambda model, **ms: {"model": model, "variants": {v.replace("_", "+").replace("+bf16", "/bf16"):  # noqa: E731
                                                           {"median_ms": x} for v, x in ms.items()}}
    doc = {"card": "Test Card", "settings": {"width": 64, "height": 48, "views": 3},
           "inference": [{"model": "official-patchmatchnet", "variants": {"torchscript": {"median_ms": 80.0}}},
                         row("patchmatchnet", fused_fold=20.0, fused_fold_graph=10.0, fused_fold_graph_bf16=8.0),
                         row("costformer-patchmatchnet", fused_fold=30.0, fused_fold_graph=12.5, fused_fold_graph_bf16=10.0),
                         {"model": "casmvsnet", "variants": {"fused+fold+graph": {"median_ms": 40.0}, "eager": {"error": "x"}}}]}
    r = tables.inference_ratios(doc)
    assert r["patchmatchnet"] == {"bf16 speed-up, graphed": 1.25, "speed-up over the official module, graphed": 8.0}
    assert r["costformer-patchmatchnet"]["over its backbone, op by op"] == 1.5
    assert r["costformer-patchmatchnet"]["over its backbone, graphed"] == 1.25
    assert r["costformer-patchmatchnet"]["over its backbone, graphed bf16"] == 1.25
    assert "casmvsnet" not in r  # no twin, and no official module of its own
    text = tables.e2e(doc)
    casmvsnet = next(line for line in text.splitlines() if line.startswith("| casmvsnet |"))
    assert "40.0" in casmvsnet and casmvsnet.endswith("| err |")  # its failed eager row, the last column
    assert "| costformer-patchmatchnet | – | 1.25x | 1.50x | 1.25x | 1.25x | 6.40x |" in text
