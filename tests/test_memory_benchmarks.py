"""The memory benchmarks on the CPU: the account of a forward's peak adds up, sees the fused ops as
single ops and names our source lines; bench_memory's picture draws from its JSON."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import memory_account  # noqa: E402

MODULE = ROOT.parent / "shared" / "peers" / "patchmatchnet" / "module_000007.pt"


def test_the_account_adds_up_and_models_the_fused_ops():
    acc = memory_account.account("patchmatchnet", None, 64, 80, 3, "cpu")
    rows = acc["at_peak"]
    assert acc["peak_MiB"] > 0 and abs(sum(r["bytes"] for r in rows) / 2**20 - acc["peak_MiB"]) < 1e-9
    assert rows == sorted(rows, key=lambda r: -r["bytes"])
    ops = {r["op"] for peak in acc["at_module_peak"].values() for r in peak}
    # the fused ops' outputs are counted as theirs (their internals, e.g. the warped volume, are not)
    assert {"view_weighted_correlation", "pointwise_net"} & ops, ops
    assert all(r["line"].startswith("costformer/") for r in rows if r["op"] != "new_empty"), rows[:3]
    assert set(acc["module_peaks_MiB"]) >= {"feature", "patchmatch_3", "patchmatch_2", "patchmatch_1", "upsample_net"}
    assert max(acc["module_peaks_MiB"].values()) == pytest.approx(acc["peak_MiB"])


@pytest.mark.skipif(not MODULE.is_file(), reason=f"the official module is not at {MODULE}")
def test_the_official_module_is_accounted_too():
    ours = memory_account.account("patchmatchnet", None, 64, 80, 3, "cpu")
    official = memory_account.account(None, str(MODULE), 64, 80, 3, "cpu")
    assert official["peak_MiB"] > ours["peak_MiB"] > 0  # it builds the warped volume, ours does not
    assert any(r["op"] == "grid_sampler_2d" and len(r["shape"]) == 4 for r in official["at_peak"])


def test_bench_memory_draws_its_picture_from_a_json(tmp_path):
    def rows(s):
        return [{"variant": "official-patchmatchnet fp32", "median_ms": 60 * s, "peak_above_inputs_MiB": 700 * s},
                {"variant": "patchmatchnet fp32", "median_ms": 15 * s, "peak_above_inputs_MiB": 330 * s},
                {"variant": "patchmatchnet bf16", "error": "out of memory: ..."}]
    doc = {"card": "a card", "sizes": [{"size": "1152x864", "pixels": 1152 * 864, "rows": rows(1)},
                                       {"size": "1920x1056", "pixels": 1920 * 1056, "rows": rows(2)}]}
    (tmp_path / "m.json").write_text(json.dumps(doc))
    png = tmp_path / "m.png"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_memory.py"), "--plot", str(tmp_path / "m.json"),
                        "--png", str(png)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 300 and (img < 250).any()
    import bench_memory

    ratios = bench_memory.ratios(doc)
    assert ratios["1920x1056/patchmatchnet fp32/memory_over_official"] == pytest.approx(330 / 700)
