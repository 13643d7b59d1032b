"""The whole CostFormer-PatchmatchNet through the fused Triton kernels (interpreted on the CPU)
against the reference: outputs and every parameter gradient."""
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_whole_model_triton_interpreter_matches_reference():
    env = dict(os.environ, TRITON_INTERPRET="1", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, os.path.join(ROOT, "tests", "model_backends_check.py"), "--backend", "triton",
           "--batch", "1", "--views", "2", "--height", "24", "--width", "32"]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-3000:]
    errors = json.loads(res.stdout.strip().splitlines()[-1])
    assert set(errors) == {"depth", "confidence", "stage_depths", "grads"}
    for name, err in errors.items():
        # outputs to 1e-5; the gradients of the untrained net (64 hypotheses at stage 3, where float32
        # atomics sum the source features' gradients in another order) to 1e-4
        assert err < (1e-4 if name == "grads" else 1e-5), (name, err)
