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
