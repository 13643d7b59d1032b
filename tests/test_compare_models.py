"""benchmarks/compare_models.py end to end at a tiny size: train, evaluate, controls, export."""
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_compare_models_reports_the_controls(tmp_path):
    """Besides the held-out metrics per scene kind, the JSON has the three controls (source images
    of another scene, the fixed rig, twice the size) and the exported weights say how they were made."""
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "compare_models.py"), "--out", str(tmp_path / "runs"),
           "--models", "patchmatchnet", "--seeds", "0", "--steps", "2", "--width", "32", "--height", "32",
           "--batch-size", "1", "--train-scenes", "2", "--eval-scenes", "2", "--eval-views", "3", "--workers", "0",
           "--export", str(tmp_path / "weights"), "--results", str(tmp_path / "results")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    (path,) = (tmp_path / "results").iterdir()
    record = json.loads(path.read_text())
    metrics = record["per_seed"]["patchmatchnet"]["0"]
    assert {"all", "mixed", "repetitive", "swapped_sources", "fixed_rig", "64x64"} <= set(metrics)
    for m in metrics.values():
        assert m["pixels"] > 0 and 0 <= m["within_2_%"] <= 100
    assert metrics["swapped_sources"]["pixels"] == metrics["all"]["pixels"]
    assert record["settings"]["rig"] == "random"
    from costformer.checkpoint import load_checkpoint

    info = load_checkpoint(str(tmp_path / "weights" / "patchmatchnet.pt"))["trained"]
    assert info["train_config"]["rig"] == "random" and info["steps"] == 2
    seconds = record["train_seconds"]["patchmatchnet_seed0"]
    assert seconds > 0 and info["train_seconds"] == seconds

    # the same command again reuses the finished run and still reports the time it took to train
    cmd_again = cmd[:cmd.index("--export")] + ["--no-controls", "--results", str(tmp_path / "again")]
    r = subprocess.run(cmd_again, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    (path,) = (tmp_path / "again").iterdir()
    again = json.loads(path.read_text())
    assert again["train_seconds"]["patchmatchnet_seed0"] == seconds
    assert again["per_seed"]["patchmatchnet"]["0"]["all"] == metrics["all"]

    # the same held-out sets for given weights, nothing trained
    cmd2 = cmd[:cmd.index("--export")] + ["--checkpoints", str(tmp_path / "weights" / "patchmatchnet.pt"), "--no-controls",
                                           "--results", str(tmp_path / "given"), "--name", "given"]
    r = subprocess.run(cmd2, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    (path,) = (tmp_path / "given").iterdir()
    given = json.loads(path.read_text())["per_seed"]["patchmatchnet"]["0"]
    assert given["all"] == metrics["all"]  # the exported weights are the trained run's
