"""Merge ``compare_models.py`` results files of one experiment, trained in separate calls, into one.

Each file holds the per-seed held-out metrics of some seeds; the merged file holds every seed's and
the mean ± std over all of them (``compare_models.summarise``), without evaluating anything again.
The files must agree on every setting that defines the experiment (models, steps, sizes, scenes,
rig, views, dtype, controls, init, baselines) and on the card, and no (model, seed) may appear twice (the
``--baselines``, scored as they are, appear in every file and must score alike):

    python benchmarks/merge_compare_results.py runs/c/results/a_cpu-2cores.json runs/c/results/b_cpu-2cores.json \\
        --out benchmarks/results/c_3seeds_cpu-2cores.json

The merged file records its own command, and the command, card and seeds of each file it came from.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

from compare_models import print_summary, summarise  # noqa: E402

from costformer.data.io import write_text  # noqa: E402

# Settings that only say where things go or how a call ran, not what was trained and evaluated.
PER_CALL_SETTINGS = {"out", "seeds", "name", "results", "skip_train", "export", "export_models", "checkpoints", "workers",
                     "time_budget", "time_limit"}


def merge(records: list[dict], command: str) -> dict:
    """The merged record of ``records`` (each as ``compare_models.py`` writes it), made by ``command``. Raises ValueError
    on records of different experiments or cards, or a (model, seed) in two of them."""
    if not records:
        raise ValueError("nothing to merge")
    first = records[0]
    same = {k: v for k, v in first["settings"].items() if k not in PER_CALL_SETTINGS}
    per_seed: dict[str, dict[str, dict]] = {}
    train_seconds: dict[str, float] = {}
    for i, rec in enumerate(records):
        if rec["card"] != first["card"]:
            raise ValueError(f"file {i} was measured on {rec['card']!r}, file 0 on {first['card']!r}")
        other = {k: v for k, v in rec["settings"].items() if k not in PER_CALL_SETTINGS}
        diff = sorted(k for k in set(same) | set(other) if same.get(k) != other.get(k))
        if diff:
            raise ValueError(f"file {i} is another experiment: settings differ in "
                             + ", ".join(f"{k} ({same.get(k)!r} vs {other.get(k)!r})" for k in diff))
        if sorted(rec["per_seed"]) != sorted(first["per_seed"]):
            raise ValueError(f"file {i} has models {sorted(rec['per_seed'])}, file 0 {sorted(first['per_seed'])}")
        baselines = {b.partition("=")[0] for b in rec["settings"].get("baselines") or []}
        for m, by_seed in rec["per_seed"].items():
            for s, metrics in by_seed.items():
                if m in baselines and s in per_seed.get(m, {}):  # weights scored as they are: in every file, alike
                    if per_seed[m][s] != metrics:
                        raise ValueError(f"baseline {m} scores differently in file {i} than in an earlier file")
                    continue
                if s in per_seed.setdefault(m, {}):
                    raise ValueError(f"{m} seed {s} is in more than one file")
                per_seed[m][s] = metrics
        train_seconds.update(rec.get("train_seconds") or {})
    per_seed = {m: dict(sorted(v.items(), key=lambda kv: int(kv[0]))) for m, v in per_seed.items()}
    seeds = sorted({int(s) for v in per_seed.values() for s in v})
    return {
        "command": command,
        "card": first["card"], "processor": first.get("processor"), "torch": first.get("torch"),
        "settings": {**first["settings"], "seeds": seeds},
        "merged_from": [{"command": r["command"], "card": r["card"], "seeds": r["settings"]["seeds"]} for r in records],
        "train_seconds": train_seconds, "per_seed": per_seed, "summary": summarise(per_seed),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="+", help="results files of compare_models.py")
    p.add_argument("--out", required=True, help="merged results file")
    args = p.parse_args()
    records = []
    for path in args.files:
        with open(path) as f:
            records.append(json.load(f))
    try:
        merged = merge(records, " ".join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:]))
    except ValueError as e:
        raise SystemExit(f"merge_compare_results: {e}")
    print_summary(merged["summary"])
    write_text(args.out, json.dumps(merged, indent=1))
    print("wrote", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
