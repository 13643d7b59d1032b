"""The measured `auto` choice: table lookup, the backend hook, and the benchmark's table writer."""
import json

import pytest
import torch
from conftest import benchmark_module

from costformer import backend
from costformer.ops import auto_table

CARD = "NVIDIA Test Card"


def _table(tmp_path):
    entries = [
        {"op": "view_weighted_correlation", "dtype": "float32", "size": {"C": 64, "G": 8, "D": 32, "H": 108, "W": 144, "V": 4},
         "fwd_ms": {"cuda": 0.05, "triton": 0.08}, "fwdbwd_ms": {"cuda": 0.9, "triton": 0.4}},
        {"op": "view_weighted_correlation", "dtype": "float32", "size": {"C": 16, "G": 4, "D": 8, "H": 432, "W": 576, "V": 4},
         "fwd_ms": {"cuda": 0.30, "triton": 0.10}, "fwdbwd_ms": {"cuda": 0.5, "triton": 0.7}},
        {"op": "view_weighted_correlation", "dtype": "bfloat16", "size": {"C": 64, "G": 8, "D": 32, "H": 108, "W": 144, "V": 4},
         "fwd_ms": {"triton": 0.03}, "fwdbwd_ms": {"triton": 0.3}},
    ]
    path = tmp_path / "auto_table.json"
    auto_table.write_card(str(path), CARD, entries, "python benchmarks/bench_correlation.py --write-auto ...")
    return auto_table.load_table(str(path))


def test_choose_nearest_shape_and_mode(tmp_path):
    table = _table(tmp_path)
    op, static = "view_weighted_correlation", ("cuda", "triton")
    stage3 = {"C": 64, "G": 8, "D": 48, "H": 100, "W": 150, "V": 4}  # nearest: the first entry
    stage1 = {"C": 16, "G": 4, "D": 8, "H": 400, "W": 600, "V": 2}  # nearest: the second
    assert auto_table.choose(op, CARD, "float32", stage3, False, static, table) == ("cuda", "triton")
    assert auto_table.choose(op, CARD, "float32", stage3, True, static, table) == ("triton", "cuda")
    assert auto_table.choose(op, CARD, "float32", stage1, False, static, table) == ("triton", "cuda")
    assert auto_table.choose(op, CARD, "float32", stage1, True, static, table) == ("cuda", "triton")
    # an entry that timed only triton: the untimed backend follows in the static order
    assert auto_table.choose(op, CARD, "bfloat16", stage3, False, static, table) == ("triton", "cuda")
    # an unmeasured dtype falls back to the card's other entries; an unmeasured card / op to None
    assert auto_table.choose(op, CARD, "float16", stage1, False, static, table) == ("triton", "cuda")
    assert auto_table.choose(op, "Another Card", "float32", stage1, False, static, table) is None
    assert auto_table.choose("variance_cost", CARD, "float32", stage1, False, static, table) is None


def test_missing_and_malformed_tables(tmp_path):
    assert auto_table.load_table(str(tmp_path / "absent.json")) == {"cards": {}}
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"entries": []}))
    with pytest.raises(ValueError, match="not a costformer auto table"):
        auto_table.load_table(str(bad))


def test_write_card_replaces_only_that_card(tmp_path):
    path = tmp_path / "t.json"
    auto_table.write_card(str(path), "A", [{"op": "x"}], "cmd a")
    auto_table.write_card(str(path), "B", [{"op": "y"}], "cmd b")
    auto_table.write_card(str(path), "A", [{"op": "z"}], "cmd a2")
    doc = json.loads(path.read_text())
    assert doc["cards"]["A"] == {"command": "cmd a2", "entries": [{"op": "z"}]}
    assert doc["cards"]["B"]["entries"] == [{"op": "y"}]


class _FakeCuda:
    is_cuda = True


def test_resolve_follows_the_chooser():
    op = "test_auto_table_dummy_op"
    backend.register(op, "reference", lambda *a: "reference", backend.always)
    backend.register(op, "cuda", lambda *a: "cuda", backend.always)
    backend.register(op, "triton", lambda *a: "triton", backend.always)
    backend.set_auto_order(op, ("cuda", "triton"))
    x = _FakeCuda()
    with backend.use_backend("auto"):
        assert backend.resolve(op, x)[0] == "cuda"
        backend.set_auto_chooser(op, lambda *a, **k: ("triton", "cuda"))
        assert backend.resolve(op, x)[0] == "triton"
        backend.set_auto_chooser(op, lambda *a, **k: None)  # unmeasured: the static order
        assert backend.resolve(op, x)[0] == "cuda"
        assert backend.resolve(op, object())[0] == "reference"  # not on a GPU


def test_correlation_ops_register_a_chooser_that_passes_on_cpu():
    from costformer.ops import correlation

    for op in correlation.AUTO_ORDER:
        assert op in backend._AUTO_CHOOSER
    ref = torch.randn(1, 8, 6, 7)
    srcs = torch.randn(1, 2, 8, 6, 7)
    size = correlation.correlation_size(ref, srcs, None, None, torch.rand(1, 5, 6, 7), 4)
    assert size == {"C": 8, "D": 5, "H": 6, "W": 7, "V": 2, "G": 4}
    assert backend._AUTO_CHOOSER["variance_cost"](ref, srcs, None, None, torch.rand(1, 5, 6, 7)) is None


def test_benchmark_results_become_entries():
    bench = benchmark_module("bench_correlation")
    results = [
        {"case": "pmn_stage1", "op": "view_weighted", "dtype": "float32", "shape": {"C": 16, "G": 4, "D": 8},
         "hw": [432, 576], "views": 5,
         "impls": {"eager": {"fwd_ms": 1.0, "fwdbwd_ms": 3.0}, "triton": {"fwd_ms": 0.1, "fwdbwd_ms": 0.7},
                   "cuda": {"error": "RuntimeError: no nvcc"}}},
        {"case": "cas_stage1", "op": "variance", "dtype": "bfloat16", "shape": {"C": 32, "G": None, "D": 48},
         "hw": [216, 288], "views": 5,
         "impls": {"triton": {"fwd_ms": 0.2, "fwdbwd_ms": 0.9}, "cuda": {"fwd_ms": 0.1, "fwdbwd_ms": 1.1}}},
        {"case": "x", "op": "group", "dtype": "float32", "shape": {"C": 8, "G": 2, "D": 4}, "hw": [4, 4], "views": 5,
         "impls": {"triton": {"error": "e"}}},
    ]
    entries = bench.auto_entries(results)
    assert entries[0]["op"] == "view_weighted_correlation" and entries[0]["fwd_ms"] == {"triton": 0.1}
    assert entries[0]["size"] == {"C": 16, "G": 4, "D": 8, "H": 432, "W": 576, "V": 4}
    assert entries[1]["op"] == "variance_cost" and "G" not in entries[1]["size"]
    assert len(entries) == 2  # nothing measured for the third
    table = {"cards": {CARD: {"entries": entries}}}
    assert auto_table.choose("variance_cost", CARD, "bfloat16", entries[1]["size"], False, ("cuda", "triton"), table) == ("cuda", "triton")
    assert auto_table.choose("variance_cost", CARD, "bfloat16", entries[1]["size"], True, ("cuda", "triton"), table) == ("triton", "cuda")
