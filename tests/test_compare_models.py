"""benchmarks/compare_models.py end to end at a tiny size: train, evaluate, controls, export; fine-tuning from
published weights in time-limited pieces beside the weights as they are."""
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_compare_models_reports_the_controls(tmp_path):
    """Besides the held-out metrics per scene kind, the JSON has the three controls (source images
    of another scene, the fixed rig, twice the size) and the exported weights say how they were made."""
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "compare_models.py"), "--out", str(tmp_path / "runs"),
           "--models", "patchmatchnet", "--seeds", "0", "--steps", "2", "--width", "32", "--height", "32",
           "--batch-size", "1", "--train-scenes", "2", "--eval-scenes", "2", "--eval-views", "3", "--workers", "0",
           "--no-motorcycle", "--export", str(tmp_path / "weights"), "--results", str(tmp_path / "results")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    (path,) = (tmp_path / "results").iterdir()
    record = json.loads(path.read_text())
    metrics = record["per_seed"]["patchmatchnet"]["0"]
    assert {"all", "mixed", "repetitive", "swapped_sources", "fixed_rig", "64x64"} <= set(metrics)
    for name, m in metrics.items():
        if name == "points":  # the fused clouds of the main held-out scenes
            assert set(m) >= {"accuracy", "completeness", "overall", "f_score_1mm_%", "empty_clouds"}
            continue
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


def test_compare_models_fine_tunes_in_pieces_beside_a_baseline(tmp_path):
    """From published weights (--init), in time-limited calls: the first call stops short and evaluates
    nothing, the same command finishes the run; the run and the weights as they are (--baselines)
    are scored on the held-out clouds and the real motorcycle pair."""
    pytest.importorskip("skimage")
    weights = os.path.join(ROOT, "costformer", "weights", "patchmatchnet.pt")
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "compare_models.py"), "--out", str(tmp_path / "runs"),
           "--models", "costformer-patchmatchnet", "--seeds", "0", "--steps", "3", "--width", "64", "--height", "64",
           "--batch-size", "1", "--train-scenes", "2", "--eval-scenes", "1", "--eval-views", "3", "--workers", "0",
           "--no-controls", "--init", weights, "--baselines", f"official-patchmatchnet={weights}",
           "--results", str(tmp_path / "results")]
    r = subprocess.run(cmd + ["--time-limit", "0.5"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "not evaluated: 1 of 1 runs are short of 3 steps" in r.stdout and not (tmp_path / "results").exists()
    log = (tmp_path / "runs" / "costformer-patchmatchnet_seed0.log").read_text()
    assert "initialised 242 of" in log and "from " + weights in log

    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    (path,) = (tmp_path / "results").iterdir()
    record = json.loads(path.read_text())
    run, base = record["per_seed"]["costformer-patchmatchnet"]["0"], record["per_seed"]["official-patchmatchnet"]["0"]
    for scored in (run, base):
        assert 0 < scored["motorcycle"]["within_1%_rel_%"] <= scored["motorcycle"]["within_5%_rel_%"] <= 100
        assert scored["points"]["empty_clouds"] == 0 and scored["points"]["overall"] > 0
    # the published weights as they are give the official PatchmatchNet's figure on the pair (67.1 %)
    assert abs(base["motorcycle"]["within_1%_rel_%"] - 67.1) < 0.5
    assert record["summary"]["official-patchmatchnet"]["motorcycle"]["within_1%_rel_%"]["std"] == 0


def test_export_ships_the_best_seed_only_where_it_beats_the_baselines():
    from conftest import benchmark_module

    compare = benchmark_module("compare_models")
    moto = lambda x: {"motorcycle": {"within_1%_rel_%": x}}  # noqa: E731
    results = {"cf": {0: moto(60.0), 1: moto(70.0)}, "official": {0: moto(67.1)}}
    assert compare.export_choice("cf", [0, 1], results, {"official": "w.pt"})[0] == 1
    seed, why = compare.export_choice("cf", [0, 1], {**results, "official": {0: moto(71.0)}}, {"official": "w.pt"})
    assert seed is None and "not exported" in why and "71.0" in why
    assert compare.export_choice("cf", [0, 1], {"cf": {0: {}, 1: {}}}, {})[0] == 0  # the pair not scored: seed 0
