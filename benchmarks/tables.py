"""Markdown tables from the benchmark JSON files (for the README and the issues' notes).

    python benchmarks/tables.py benchmarks/results/window_attention_*.json benchmarks/results/correlation_*.json \
        benchmarks/results/e2e_*.json benchmarks/results/memory_*.json
    python benchmarks/tables.py --readme README.md   # rewrite the README's generated tables from their JSON

A generated table in a Markdown file sits between ``<!-- table: benchmarks/results/X.json -->`` and
``<!-- end table -->``; ``--readme`` rewrites each such block from its file (``--check``: only
say whether they are up to date, exit status 1 if not).

A window-attention file with a variant sweep (``--sweep`` / ``--sweep-only``) also gets the
sweep's table: per case, dtype and direction, every variant against the default launch
(``{}``), fastest first, so the winners to make defaults in ``_plan`` can be read off.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path


def _f(x, fmt="{:.3f}"):
    return "–" if x is None else fmt.format(x)


def window_attention(doc) -> str:
    lines = [f"Window attention on {doc['card']} (copy {doc['copy_bandwidth_GBps']:.0f} GB/s); ms, median",
             "", "| case | dtype | windows | eager fwd | fused fwd | fused graph fwd | speed-up fwd | eager f+b | fused f+b | "
             "speed-up f+b | floor fwd | graph/floor | err out / dqkv / dtable |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in doc["cases"]:
        if "error" in r:
            lines.append(f"| {r['name']} | {r['dtype']} | error: {r['error'][:80]} |")
            continue
        lines.append(
            f"| {r['name']} | {r['dtype']} | {r['windows']} | {_f(r['eager_fwd_ms'])} | {_f(r['fused_fwd_ms'])} | "
            f"{_f(r.get('fused_graph_fwd_ms'), '{:.4f}')} | {r['speedup_fwd']:.1f}x | "
            f"{_f(r['eager_fwdbwd_ms'])} | {_f(r['fused_fwdbwd_ms'])} | "
            f"{r['speedup_fwdbwd']:.1f}x | {r['floor_fwd_ms']:.4f} | "
            f"{_f(r.get('graph_fwd_over_floor'), '{:.1f}')} | {r['err_out']:.1e} / {r['err_dqkv']:.1e} / {r['err_dtable']:.1e} |"
            + (f" compile {r['compile_fwd_ms']:.3f}/{r['compile_fwdbwd_ms']:.3f}" if "compile_fwd_ms" in r else "")
            + (f" flex {r['flex_fwd_ms']:.3f}/{r['flex_fwdbwd_ms']:.3f}" if "flex_fwd_ms" in r else ""))
    lines += ["", "| model totals | eager fwd | fused fwd | graph fwd | eager f+b | fused f+b |", "|---|---|---|---|---|---|"]
    for k, t in doc.get("model_totals", {}).items():
        lines.append(f"| {k} | {_f(t.get('eager_fwd_ms'))} | {_f(t.get('fused_fwd_ms'))} | {_f(t.get('fused_graph_fwd_ms'))} | "
                     f"{_f(t.get('eager_fwdbwd_ms'))} | {_f(t.get('fused_fwdbwd_ms'))} |")
    return "\n".join(lines)


def _variant(v) -> str:
    return "default" if not v else ", ".join(f"{k}={x}" for k, x in v.items())


def sweep(rows) -> str:
    """The variant sweep: per (case, dtype, fwd/bwd) group, ms, speed-up over the default launch
    (the group's ``{}`` variant; "–" where it failed or is absent) and the error against it."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["case"], r["dtype"].replace("torch.", ""), r["dir"]), []).append(r)
    lines = ["Variant sweep; ms, median (speed-up over the default launch of the same case, dtype and direction)",
             "", "| case | dtype | dir | variant | ms | vs default | err vs default |", "|---|---|---|---|---|---|---|"]
    for (case, dtype, direction), rs in groups.items():
        timed = [r for r in rs if isinstance(r["ms"], (int, float))]
        base = next((r["ms"] for r in timed if not r["variant"]), None)
        for r in sorted(timed, key=lambda r: r["ms"]) + [r for r in rs if r not in timed]:
            ok = r in timed
            speed = f"{base / r['ms']:.2f}x" if ok and base else "–"
            err = "–" if r.get("err_vs_default") is None else f"{r['err_vs_default']:.1e}"
            ms = f"{r['ms']:.4f}" if ok else "error: " + str(r["ms"])[:60].replace("|", "/")
            lines.append(f"| {case} | {dtype} | {direction} | {_variant(r['variant'])} | {ms} | {speed} | {err} |")
    return "\n".join(lines)


def correlation(doc) -> str:
    lines = [f"Warp + correlation on {doc['card']} (copy {doc['copy_bandwidth_Bps'] / 1e12:.2f} TB/s); ms, median",
             "", "| case | dtype | floor fwd | eager fwd / f+b | compile | triton | cuda | best/floor | peak/out (best) | err (best) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for e in doc["results"]:
        im = e["impls"]

        def cell(name):
            r = im.get(name, {})
            return f"{r['fwd_ms']:.3f} / {r['fwdbwd_ms']:.3f}" if "fwd_ms" in r else ("err" if r else "–")

        fused = [(n, im[n]) for n in ("triton", "cuda") if "fwd_ms" in im.get(n, {})]
        best = min(fused, key=lambda x: x[1]["fwd_ms"]) if fused else None
        lines.append(f"| {e['case']} | {e['dtype']} | {e['floor_fwd_ms']:.3f} | {cell('eager')} | {cell('compile')} | "
                     f"{cell('triton')} | {cell('cuda')} | "
                     + (f"{best[0]} {best[1]['fwd_over_floor']:.1f}x | {best[1]['peak_fwd_over_out']:.2f} | "
                        f"{best[1]['err_fwd']:.1e} |" if best else "– | – | – |"))
    return "\n".join(lines)


def _train_cell(variant: str, x) -> str:
    """A training row's cell: ms / peak MiB, marked where a graphed variant's capture failed."""
    if x is None:
        return "–"
    if "median_ms" not in x:
        return "err"
    failed = " (capture failed: op by op)" if "graph" in variant and not x.get("graphed") else ""
    return f"{x['median_ms']:.1f} / {x['peak_MiB']:.0f}{failed}"


def _inference_cell(x) -> str:
    """An inference cell: ms / peak MiB above the inputs (a graphed variant's memory is its graph's pool: ms only)."""
    if x is None:
        return "–"
    if "median_ms" not in x:
        return "err"
    peak = x.get("peak_above_inputs_MiB", x.get("peak_MiB"))
    return f"{x['median_ms']:.1f}" + ("" if peak is None or peak != peak else f" / {peak:.0f}")


RATIO_COLUMNS = (("bf16 speed-up, op by op", "bf16", "fused+fold"), ("bf16 speed-up, graphed", "bf16", "fused+fold+graph"),
                 ("over its backbone, op by op", "backbone", "fused+fold"),
                 ("over its backbone, graphed", "backbone", "fused+fold+graph"),
                 ("over its backbone, graphed bf16", "backbone", "fused+fold+graph/bf16"),
                 ("speed-up over the official module, graphed", "official", "fused+fold+graph"))


def inference_ratios(doc) -> dict:
    """Per model of an e2e file's inference rows, :data:`RATIO_COLUMNS`: its bf16 speed-up (fp32 ms / bf16
    ms), a CostFormer model's time over its backbone's, and the official PatchmatchNet module's time over
    our two PatchmatchNet models'."""
    ms = {(r["model"], v): x["median_ms"] for r in doc["inference"] for v, x in r["variants"].items() if "median_ms" in x}
    official = ms.get(("official-patchmatchnet", "torchscript"))
    out = {}
    for model in dict.fromkeys(m for m, _ in ms):
        backbone = model[len("costformer-"):] if model.startswith("costformer-") else None
        row = {}
        for title, kind, v in RATIO_COLUMNS:
            if (model, v) not in ms:
                continue
            other = {"bf16": ms.get((model, v + "/bf16")), "backbone": ms.get((backbone, v)),
                     "official": official if model.endswith("patchmatchnet") else None}[kind]
            if other:
                row[title] = ms[model, v] / other if kind != "official" else other / ms[model, v]
        if row:
            out[model] = row
    return out


def e2e(doc) -> str:
    s = doc["settings"]
    columns = list(dict.fromkeys(v for r in doc["inference"] for v in r["variants"]))  # every model's, in order
    lines = [f"End to end on {doc['card']}: inference {s['width']}x{s['height']}, {s['views']} views, batch 1; "
             "ms (median) / peak MiB above the inputs (graphed: ms; their memory is the graph's pool)",
             "", "| model | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)] if columns else \
        [f"End to end on {doc['card']}"]
    for r in doc["inference"]:
        lines.append(f"| {r['model']} | " + " | ".join(_inference_cell(r["variants"].get(v)) for v in columns) + " |")
    if columns and not doc.get("train_step"):  # inference only: the ratios from the rows, not the summary's every key
        ratios = inference_ratios(doc)
        lines += ["", "| model | " + " | ".join(c[0] for c in RATIO_COLUMNS) + " |", "|---|" + "---|" * len(RATIO_COLUMNS)]
        lines += [f"| {m} | " + " | ".join(_f(row.get(c[0]), "{:.2f}x") for c in RATIO_COLUMNS) + " |"
                  for m, row in ratios.items()]
        return "\n".join(lines)
    if doc.get("train_step"):
        columns = list(dict.fromkeys(v for r in doc["train_step"] for v in r["variants"]))
        lines += ["", f"Training step {s['train_width']}x{s['train_height']}: ms / peak MiB", "",
                  "| model | batch, views | " + " | ".join(columns) + " |", "|---|---|" + "---|" * len(columns)]
        for r in doc["train_step"]:
            cells = [_train_cell(v, r["variants"].get(v)) for v in columns]
            setting = f"{r.get('batch', s.get('train_batch'))}, {r.get('views', s.get('views'))}"
            lines.append(f"| {r['model']} | {setting} | " + " | ".join(cells) + " |")
    lines += ["", "| ratio | value |", "|---|---|"] + [f"| {k} | {v:.3f} |" for k, v in doc.get("summary", {}).items()]
    return "\n".join(lines)


def memory(doc) -> str:
    """bench_memory: per variant (rows) and image size (columns), median ms / peak MiB above the inputs."""
    sizes = [s["size"] for s in doc["sizes"]]
    variants = list(dict.fromkeys(r["variant"] for s in doc["sizes"] for r in s["rows"]))
    lines = [f"Inference against image size on {doc['card']}, batch 1, {doc['views']} views, our builds fused with batch "
             "norm folded; ms (median) / peak MiB above the inputs", "",
             "| model | " + " | ".join(sizes) + " |", "|---|" + "---|" * len(sizes)]
    for v in variants:
        cells = []
        for s in doc["sizes"]:
            r = next((r for r in s["rows"] if r["variant"] == v), None)
            cells.append("–" if r is None else "does not fit" if "error" in r else
                         f"{r['median_ms']:.1f} / {r['peak_above_inputs_MiB']:.0f}")
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


COMPARE_COLUMNS = (  # (scene set, metric, header, format)
    ("all", "abs_error", "held-out depth error (mm)", "{:.2f}"),
    ("all", "within_2_%", "within 2 mm (%)", "{:.1f}"),
    ("all", "e1_%", "e1: > 1 interval (%)", "{:.1f}"),
    ("points", "accuracy", "clouds: accuracy (mm)", "{:.3f}"),
    ("points", "completeness", "completeness (mm)", "{:.3f}"),
    ("points", "overall", "overall (mm)", "{:.3f}"),
    ("points", "f_score_1mm_%", "F-score 1 mm (%)", "{:.1f}"),
    ("motorcycle", "within_1%_rel_%", "motorcycle: within 1 % (%)", "{:.1f}"),
    ("motorcycle", "within_5%_rel_%", "within 5 % (%)", "{:.1f}"),
    ("motorcycle", "median_rel_error_%", "median error (%)", "{:.2f}"),
)


def compare(doc) -> str:
    """compare_models: per model, mean ± spread (population std) over its seeds of the held-out synthetic
    scenes' depth and fused clouds and of the real motorcycle pair; baselines are scored once."""
    s = doc["settings"]
    lines = [f"{s['steps']} steps at {s['width']}x{s['height']}, batch {s['batch_size']}, {s['views']} views, lr {s['lr']:g}"
             f"{', from ' + s['init'] if s.get('init') else ''}; scored on {doc['card']}, mean ± spread over the seeds", "",
             "| model | seeds | " + " | ".join(c[2] for c in COMPARE_COLUMNS) + " |",
             "|---|---|" + "---|" * len(COMPARE_COLUMNS)]
    for m, sets in doc["summary"].items():
        cells = []
        for kind, key, _, fmt in COMPARE_COLUMNS:
            x = sets.get(kind, {}).get(key)
            cells.append("–" if x is None else fmt.format(x["mean"]) + ("" if m in doc.get("baselines", {}) else
                                                                        " ± " + fmt.format(x["std"])))
        seeds = "as they are" if m in doc.get("baselines", {}) else str(len(doc["per_seed"][m]))
        lines.append(f"| {m} | {seeds} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table(doc) -> str:
    """The tables of one benchmark file, by its kind."""
    if "cases" in doc:
        parts = [window_attention(doc)] if doc["cases"] or "sweep" not in doc else []
        return "\n\n".join(parts + ([sweep(doc["sweep"])] if doc.get("sweep") else []))
    if "results" in doc:
        return correlation(doc)
    if "inference" in doc:
        return e2e(doc)
    if "sizes" in doc:
        return memory(doc)
    if "per_seed" in doc:
        return compare(doc)
    raise ValueError("not a benchmark file this script knows (window attention, correlation, e2e, memory, compare_models)")


BLOCK = re.compile(r"(<!-- table: (?P<path>[^ ]+) -->\n)(?P<body>.*?)(<!-- end table -->)", re.S)


def rewrite_blocks(text: str, root: Path) -> str:
    """``text`` with every generated block's body made from its JSON file (paths relative to ``root``)."""
    def body(m):
        doc = json.loads((root / m.group("path")).read_text())
        return m.group(1) + f"<!-- made by `python benchmarks/tables.py --readme` from {m.group('path')}, " \
            f"its command: `{doc.get('command', '?')}` -->\n\n" + table(doc) + "\n\n" + m.group(4)
    return BLOCK.sub(body, text)


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="*", metavar="JSON", help="benchmark result files (window attention, correlation, "
                    "e2e, memory, compare_models)")
    ap.add_argument("--readme", default="", help="rewrite this Markdown file's generated tables from their JSON")
    ap.add_argument("--check", action="store_true", help="with --readme: only check that they are up to date")
    a = ap.parse_args(argv)
    if a.readme:
        path = Path(a.readme)
        text = path.read_text()
        new = rewrite_blocks(text, path.resolve().parent)
        if a.check:
            print(f"{path}: generated tables {'up to date' if new == text else 'out of date (run --readme)'}")
            return 0 if new == text else 1
        path.write_text(new)
        return 0
    if not a.paths:
        ap.error("give JSON files or --readme")
    for p in a.paths:
        try:
            with open(p) as f:
                doc = json.load(f)
            print(table(doc))
        except (OSError, json.JSONDecodeError, ValueError) as e:
            ap.error(f"{p}: {e}")
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
