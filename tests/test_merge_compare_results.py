"""benchmarks/merge_compare_results.py: results files of one experiment's separate calls, merged."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

from merge_compare_results import merge  # noqa: E402

MODELS = ("patchmatchnet", "costformer-patchmatchnet")
SETS = ("all", "swapped_sources", "512x512")
METRICS = ("abs_error", "within_2_%", "epe", "e1_%", "e3_%")  # the columns print_summary shows


def _record(seeds, rng, steps=632, card="cpu-2cores"):
    """A results file as compare_models.py writes it, with random metrics for ``seeds``."""
    per_seed = {m: {str(s): {k: {q: float(rng.uniform(1, 60)) for q in METRICS} for k in SETS} for s in seeds}
                for m in MODELS}
    settings = {"out": "runs/x", "models": list(MODELS), "seeds": list(seeds), "steps": steps, "width": 256,
                "height": 256, "train_scenes": 192, "name": f"x_seed{seeds[0]}", "results": "runs/x/results",
                "workers": 0, "skip_train": False}
    return {"command": f"benchmarks/compare_models.py --seeds {' '.join(map(str, seeds))}", "card": card,
            "settings": settings, "train_seconds": {f"{m}_seed{s}": 100.0 + s for m in MODELS for s in seeds},
            "per_seed": per_seed, "summary": {}}


def test_merge_pools_every_seed_and_recomputes_the_summary():
    rng = np.random.default_rng(7)
    a, b = _record([1, 2], rng), _record([0], rng)
    merged = merge([a, b], "merge")
    assert merged["command"] == "merge" and merged["settings"]["seeds"] == [0, 1, 2]
    assert [r["seeds"] for r in merged["merged_from"]] == [[1, 2], [0]]
    assert sorted(merged["train_seconds"]) == sorted(list(a["train_seconds"]) + list(b["train_seconds"]))
    for m in MODELS:
        assert list(merged["per_seed"][m]) == ["0", "1", "2"]
        for k in SETS:
            for q in METRICS:
                values = [a["per_seed"][m]["1"][k][q], a["per_seed"][m]["2"][k][q], b["per_seed"][m]["0"][k][q]]
                assert merged["summary"][m][k][q]["mean"] == pytest.approx(np.mean(values))
                assert merged["summary"][m][k][q]["std"] == pytest.approx(np.std(values))


@pytest.mark.parametrize("change, message", [
    (lambda r: r["settings"].update(steps=400), "settings differ in steps"),
    (lambda r: r.update(card="NVIDIA H100 80GB HBM3"), "measured on"),
    (lambda r: r["per_seed"].pop("patchmatchnet"), "has models"),
])
def test_merge_refuses_files_of_another_experiment(change, message):
    rng = np.random.default_rng(8)
    a, b = _record([0], rng), _record([1], rng)
    change(b)
    with pytest.raises(ValueError, match=message):
        merge([a, b], "merge")


def test_merge_refuses_a_seed_twice():
    rng = np.random.default_rng(9)
    with pytest.raises(ValueError, match="seed 1 is in more than one file"):
        merge([_record([0, 1], rng), _record([1], rng)], "merge")


def test_merge_command_writes_the_file_and_fails_clearly(tmp_path):
    rng = np.random.default_rng(10)
    paths = []
    for i, seeds in enumerate(([0], [1])):
        paths.append(tmp_path / f"r{i}.json")
        paths[-1].write_text(json.dumps(_record(seeds, rng)))
    script = os.path.join(ROOT, "benchmarks", "merge_compare_results.py")
    out = tmp_path / "merged" / "m.json"
    done = subprocess.run([sys.executable, script, *map(str, paths), "--out", str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    merged = json.loads(out.read_text())
    assert merged["command"].startswith("benchmarks/merge_compare_results.py") and merged["settings"]["seeds"] == [0, 1]
    bad = subprocess.run([sys.executable, script, str(paths[0]), str(paths[0]), "--out", str(tmp_path / "b.json")],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "more than one file" in bad.stderr and not (tmp_path / "b.json").exists()
