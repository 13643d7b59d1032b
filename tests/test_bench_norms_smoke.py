"""``benchmarks/bench_norms.py`` runs (``--device cpu`` smoke mode, tiny sizes) and its rows say what
a device run's will: every recorded call, each implementation timed, the fused result's error.

Not a measurement: this keeps the script from rotting between GPU runs (a broken script would waste
a device call). The fused kernels run under Triton's interpreter."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("op,impls,calls", [("layer_norm", {"aten", "fused"}, 82),
                                            ("batch_norm", {"cudnn", "native", "fused"}, 45)])
def test_bench_norms_cpu_smoke(tmp_path, op, impls, calls):
    out = tmp_path / f"{op}.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_norms.py"), "--op", op, "--device", "cpu",
           "--height", "16", "--width", "16", "--batch", "1", "--views", "2", "--no-bf16", "--compile", "0",
           "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    assert doc["card"] == "cpu" and sum(row["count"] for row in doc["rows"]) == calls
    for row in doc["rows"]:
        assert {k.split("/")[0] for k in row["ms"]} == impls
        err = row["err"]["fused/float32"]
        assert err["y"] <= 1e-5 and err["dx"] <= 1e-4, (row["shape"], err)


def test_sweep_pointwise_conv_cpu_smoke(tmp_path):
    """The launch sweep of the 1x1x1 conv kernels runs and checks each launch against the reference."""
    out = tmp_path / "sweep.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "sweep_pointwise_conv.py"), "--device", "cpu",
                        "--out", str(out)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    assert doc["card"] == "cpu" and {row["dtype"] for row in doc["rows"]} == {"float32", "bfloat16"}
    for row in doc["rows"]:
        bound = 1e-5 if row["dtype"] == "float32" else 1e-2
        assert max(row["err_y"], row["err_dx"], row["err_dw"]) <= bound, row
