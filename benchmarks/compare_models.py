"""The paper's claim on our own data: CostFormer-PatchmatchNet vs PatchmatchNet, same budget.

One command trains every (model, seed) pair with the same data, steps, schedule and seeds
(``costformer train`` processes run side by side), evaluates each on held-out synthetic scenes
— half of them with deliberately repetitive textures — and writes a table of depth metrics,
mean ± std over seeds, to ``benchmarks/results/compare_models_<card>.json``. Seed 0's weights
are exported, optimiser stripped, to ``--export`` (the package ships them).

    python benchmarks/compare_models.py --out runs/compare --steps 3000 --seeds 0 1

Runs are trained with ``--resume``: the same command again continues killed runs and reuses
finished ones, so a seed can be added to an earlier comparison without retraining the others.
Each run's training wall time and the cards it trained on are kept in ``<run>/train_seconds.json``
(summed over the calls that finished training it; the results' ``train_runs``), so a reused run still
reports the time it took.

Depth metrics (:class:`costformer.eval.metrics.DepthMetrics`) pooled over the ground-truth-valid
pixels of every reference view: mean absolute error (mm), RMSE, % within 1 / 2 / 4 mm, and EPE /
e1 / e3 in depth-interval units (the interval of the scenes' cam files), as BlendedMVS tables report.

From published weights (``--init``, e.g. ``costformer/weights/patchmatchnet.pt``: PatchmatchNet's DTU
weights, into the CostFormer build too, whose plug-ins start as the identity), with the weights as
they are beside the fine-tuned runs (``--baselines NAME=PATH``: scored, not trained):

    python benchmarks/compare_models.py --out runs/finetune --init costformer/weights/patchmatchnet.pt \
        --baselines official-patchmatchnet=costformer/weights/patchmatchnet.pt --width 640 --height 512 \
        --views 5 --steps 20000 --augment --time-limit 480

With ``--time-limit`` a call takes at most that many seconds until its runs stop: the training scenes'
rendering counts, and every run trains for what is left (``costformer train --time-limit``, at least a
second), so a device call of fixed length is not cut off before the runs' checkpoints. A call that
leaves a run short of ``--steps`` says how far each is and stops before evaluating: the same command
continues them (a device call of fixed length per piece; ``benchmarks/device_run.sh experiment``).

Besides the depth metrics every checkpoint is scored (:mod:`costformer.eval.score`, as ``costformer
demo`` scores) on the main held-out scenes' fused point clouds (DTU accuracy / completeness /
overall, precision / recall / F-score at 1 and 2 mm; the mean over the scenes: ``points``) and on
the real Middlebury motorcycle pair (share of ground-truth pixels within 1 / 2 / 5 % relative depth
error, the median: ``motorcycle``); ``--no-points`` / ``--no-motorcycle`` skip them. ``--export``
writes, for each model of ``--export-models`` (default: every trained model), the seed that is
best on the motorcycle pair (within 1 %; seed 0 with ``--no-motorcycle``), with its figures, the
command, the commit and the training settings as provenance.

Controls, overall only: ``swapped_sources`` (each sample's source images from another held-out
scene, cameras kept: what is left when matching is impossible), ``fixed_rig`` (the held-out scenes
on the fixed rig of ``costformer render``) and ``<2W>x<2H>`` (the held-out scenes at twice the
training size); ``--no-controls`` skips the three (they take most of the evaluation's time).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

from costformer.checkpoint import load_checkpoint, load_model, save_checkpoint  # noqa: E402
from costformer.data import MVSSceneDataset  # noqa: E402
from costformer.data.synthetic import is_current_scene  # noqa: E402
from costformer.eval.metrics import DepthMetrics  # noqa: E402
from costformer.eval.score import OFFICIAL_MOTORCYCLE, score_motorcycle, score_scene  # noqa: E402
from run_info import run_metadata  # noqa: E402

HELD_OUT_SEED = 900_000  # training scenes use seeds seed * 100003 + i; these never collide


def held_out_scenes(root: str, count: int, views: int, width: int, height: int, rig: str = "random",
                    workers: int = 0) -> list[tuple[str, str]]:
    """``count`` held-out scenes under ``root`` as ``[(folder, kind)]``, odd ones repetitive, rendered once
    (``workers`` > 1: in that many processes; 0: one per CPU core)."""
    from costformer.train import render_scenes

    out, jobs = [], []
    tag = "" if rig == "fixed" else f"_{rig}rig"
    for i in range(count):
        kind = "repetitive" if i % 2 else "mixed"
        d = os.path.join(root, f"heldout{i:03d}_{kind}_{width}x{height}{tag}")
        if not is_current_scene(d):
            jobs.append((d, HELD_OUT_SEED + i, views, width, height, kind, rig))
        out.append((d, kind))
    render_scenes(jobs, workers or os.cpu_count() or 1)
    return out


@torch.no_grad()
def evaluate_model(model: torch.nn.Module, scene_sets: dict, views: int, device, swapped: bool = True) -> dict:
    """Depth metrics of ``model``, pooled over the pixels of every view: per scene kind and
    overall on the main held-out set (``scene_sets["main"]``), overall on every other set, and
    (``swapped``) the control ``swapped_sources``: the main set with each sample's source images taken
    from the next held-out scene (cameras kept). A network that matches across views must fail the
    control; one that has learnt depth from image content and position alone keeps its score."""
    model.eval()
    acc = {}

    def run(s, images, keys):
        torch.manual_seed(0)  # PatchmatchNet draws its first hypotheses at random: the same draws for every variant
        out = model(images[None].to(device), s["intrinsics"][None].to(device), s["extrinsics"][None].to(device),
                    s["depth_min"][None].to(device), s["depth_max"][None].to(device))
        args = (out["depth"][0, 0].cpu().numpy(), s["depth"][0].numpy(), s["mask"][0].numpy() > 0.5, float(s["depth_interval"]))
        for k in keys:
            acc.setdefault(k, DepthMetrics()).update(*args)

    for set_name, scenes in scene_sets.items():
        sets = [MVSSceneDataset(scene, convention="mvsnet", num_views=views) for scene, _ in scenes]
        for j, ((scene, kind), ds) in enumerate(zip(scenes, sets)):
            other = sets[(j + 1) % len(sets)]
            for i in range(len(ds)):
                s = ds[i]
                run(s, s["images"], ["all", kind] if set_name == "main" else [set_name])
                if swapped and set_name == "main" and len(sets) > 1:
                    run(s, torch.cat([s["images"][:1], other[i % len(other)]["images"][1:]]), ["swapped_sources"])
    return {k: m.result() for k, m in acc.items()}


POINT_KEYS = ("accuracy", "completeness", "overall")
TAUS = (1.0, 2.0)  # mm, the F-score thresholds (costformer demo's)
MOTORCYCLE_KEYS = tuple(OFFICIAL_MOTORCYCLE)


def score_points(model: torch.nn.Module, scenes: list, maps_root: str, views: int, device) -> dict:
    """The fused clouds of ``scenes`` (``[(folder, kind)]``) against their ground-truth clouds
    (:func:`costformer.eval.score.score_scene`; the maps under ``maps_root/<scene>``): DTU accuracy,
    completeness, overall and F-score at :data:`TAUS`, each the mean over the scenes (a scene
    with no fused point counts as F-score 0 and is left out of the distances: ``empty_clouds``)."""
    rows = []
    for scene, _ in scenes:
        maps = os.path.join(maps_root, os.path.basename(scene))
        rows.append(score_scene(model, scene, str(device), num_views=views, tau=TAUS, maps_dir=maps)["points"])
    out = {k: float(np.mean([r["dtu"][k] for r in rows if r["dtu"]] or [np.nan])) for k in POINT_KEYS}
    for i, tau in enumerate(TAUS):
        out[f"f_score_{tau:g}mm_%"] = float(np.mean([r["fscore"][i]["f_score_%"] if r["fscore"] else 0.0 for r in rows]))
    out["empty_clouds"] = sum(not r["dtu"] for r in rows)
    return out


def score_checkpoint(ckpt: str, scene_sets: dict, args, eval_dir: str, device) -> dict:
    """Every figure of one checkpoint: the depth metrics per scene set (:func:`evaluate_model`), ``points``
    on the main held-out scenes and ``motorcycle`` (the real pair), unless switched off."""
    model = load_model(ckpt, map_location="cpu")
    result = evaluate_model(model.to(device), scene_sets, args.eval_views, device, swapped=not args.no_controls)
    if not args.no_points:
        result["points"] = score_points(model, scene_sets["main"], os.path.join(eval_dir, "points"), args.eval_views, device)
    if not args.no_motorcycle:
        m = score_motorcycle(model, os.path.join(eval_dir, "motorcycle"), str(device))
        result["motorcycle"] = {k: float(m[k]) for k in MOTORCYCLE_KEYS}
    return result


def _checkpoint_step(ckpt: str) -> int:
    """The step a run's ``last.pt`` is at (0 when it has none)."""
    return int(load_checkpoint(ckpt)["step"]) if os.path.isfile(ckpt) else 0


def _train_record(run_dir: str) -> dict:
    """What a run's ``train_seconds.json`` holds: training wall time summed over the calls that trained
    it (``seconds``), ``steps`` and the ``cards`` it trained on; ``{}`` when there is none."""
    path = os.path.join(run_dir, "train_seconds.json")
    if not os.path.isfile(path):
        return {}
    with open(path) as f:
        return json.load(f)


def _stored_seconds(run_dir: str):
    """The training wall time recorded for a run, or None."""
    seconds = _train_record(run_dir).get("seconds")
    return None if seconds is None else float(seconds)


def _add_seconds(run_dir: str, seconds: float, steps: int, card: str) -> float:
    """Add one call's training wall time (on ``card``) to the run's record; returns the total."""
    record = _train_record(run_dir)
    total = float(record.get("seconds", 0.0)) + seconds
    cards = sorted(set(record.get("cards", [])) | {card})
    path = os.path.join(run_dir, "train_seconds.json")
    with open(path + ".tmp", "w") as f:
        json.dump({"seconds": total, "steps": steps, "cards": cards}, f)
    os.replace(path + ".tmp", path)
    return total


def _train_cmd(args, model, seed, out, cache, steps, log_every=None, time_limit=0.0):
    """``costformer train`` of one run: ``--resume`` (a killed or time-limited run continues), or with
    ``--init`` and no checkpoint yet in ``out`` a new run from those weights (``--overwrite``: the
    logs of a call killed before its first checkpoint go)."""
    fresh = not os.path.isfile(os.path.join(out, "last.pt"))
    again = ["--init", args.init, "--overwrite"] if args.init and fresh else ["--resume"]
    return [sys.executable, "-m", "costformer.cli", "train", "--model", model, "--seed", str(seed), "--out", out,
            "--cache", cache, "--scenes", str(args.train_scenes), "--steps", str(steps),
            "--batch-size", str(args.batch_size), "--lr", str(args.lr), "--width", str(args.width), "--height", str(args.height),
            "--views", str(args.views), "--workers", str(args.workers), "--checkpoint-every", str(max(steps // 4, 1)),
            "--log-every", str(log_every or min(50, steps)), "--no-progress", *again, "--rig", args.rig] \
        + (["--bf16"] if args.bf16 else []) + (["--augment"] if args.augment else []) \
        + ([] if args.cuda_graphs else ["--no-cuda-graphs"]) + (["--time-limit", str(time_limit)] if time_limit else [])


def probe_steps(args, cache) -> int:
    """Steps that fit ``--time-budget`` minutes: time a short run of every (model, seed) side by side.

    The rate is taken between steps 20 and 40, so the first steps' one-off costs (Triton
    compiles, cuDNN autotuning, data warm-up) do not shrink the budgeted run."""
    half = 20
    procs = [subprocess.Popen(_train_cmd(args, m, s, os.path.join(args.out, f"probe_{m}_{s}"), cache, 2 * half, half),
                              cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
             for m in args.models for s in args.seeds]
    if any(p.wait() for p in procs):
        raise SystemExit("probe runs failed")
    seconds_per_step = 0.0
    for m in args.models:
        for s in args.seeds:
            with open(os.path.join(args.out, f"probe_{m}_{s}", "metrics.jsonl")) as f:
                rows = [r for r in map(json.loads, f) if "samples_per_s" in r]
            by_step = {r["step"]: r["samples_per_s"] for r in rows}
            # the logged rate is cumulative: elapsed(step) = step * batch / rate(step)
            elapsed = {k: k * args.batch_size / by_step[k] for k in (half, 2 * half)}
            seconds_per_step = max(seconds_per_step, (elapsed[2 * half] - elapsed[half]) / half)  # slowest run
    steps = max(int(args.time_budget * 60 / seconds_per_step), 2 * half)
    print(f"probe: slowest run {seconds_per_step * 1000:.0f} ms/step (steps {half}-{2 * half}) side by side -> "
          f"{steps} steps for {args.time_budget} min", flush=True)
    return steps


def summarise(results: dict) -> dict:
    """``{model: {seed: {scene set: {metric: value}}}}`` -> ``{model: {scene set: {metric: {mean, std}}}}``
    (population std over the seeds)."""
    summary = {}
    for m, by_seed in results.items():
        summary[m] = {}
        for kind in next(iter(by_seed.values())):
            metrics = next(iter(by_seed.values()))[kind]
            summary[m][kind] = {
                k: {"mean": float(np.mean([by_seed[s][kind][k] for s in by_seed])),
                    "std": float(np.std([by_seed[s][kind][k] for s in by_seed]))} for k in metrics
            }
    return summary


def print_summary(summary: dict) -> None:
    """The depth metrics per scene set, then the fused clouds and the motorcycle pair, mean±std over seeds."""
    blocks = [(None, ("abs_error", "within_2_%", "epe", "e1_%", "e3_%")),
              ("points", POINT_KEYS + tuple(f"f_score_{t:g}mm_%" for t in TAUS)), ("motorcycle", MOTORCYCLE_KEYS)]
    for only, cols in blocks:
        rows = [(m, kind, row) for m in summary for kind, row in summary[m].items()
                if (kind == only if only else kind not in ("points", "motorcycle"))]
        if not rows:
            continue
        print(f"\n{'model':<28} {'scenes':<16} " + " ".join(f"{k:>18}" for k in cols))
        for m, kind, row in rows:
            print(f"{m:<28} {kind:<16} " + " ".join(f"{row[k]['mean']:>11.3f}±{row[k]['std']:<6.3f}" for k in cols))


def _baseline(spec: str) -> tuple[str, str]:
    """``NAME=PATH`` of ``--baselines`` -> ``(NAME, PATH)``; ``SystemExit`` naming what is wrong."""
    name, sep, path = spec.partition("=")
    if not sep or not name or not path:
        raise SystemExit(f"--baselines {spec!r}: give NAME=PATH, e.g. official-patchmatchnet=costformer/weights/patchmatchnet.pt")
    if not os.path.isfile(path):
        raise SystemExit(f"--baselines {spec!r}: no file {path}")
    return name, path


def export_choice(model: str, seeds: list, results: dict, baselines: dict) -> tuple:
    """``(seed, why)``: the seed of ``model`` to export — the best on the motorcycle pair (share
    within 1 %), seed 0's when the pair was not scored — or ``(None, why)`` when a baseline scores
    higher on the pair: weights that lose to the ones they started from are not shipped."""
    scored = [s for s in seeds if "motorcycle" in results[model][s]]
    if not scored:
        return seeds[0], f"seed {seeds[0]} (the motorcycle pair not scored)"
    key = "within_1%_rel_%"
    best = max(scored, key=lambda s: results[model][s]["motorcycle"][key])
    mine = results[model][best]["motorcycle"][key]
    for name in baselines:
        theirs = results[name][0]["motorcycle"][key]
        if theirs >= mine:
            return None, (f"not exported: its best seed ({best}) has {mine:.1f} % of the motorcycle pair within 1 %, "
                          f"{name} {theirs:.1f} %")
    ahead = ", ".join(f"{name} {results[name][0]['motorcycle'][key]:.1f} %" for name in baselines)
    return best, f"seed {best}: {mine:.1f} % of the motorcycle pair within 1 %" + (f" (ahead of {ahead})" if ahead else "")


def _processor() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return "unknown"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/compare", help="run folder (one sub-folder per model and seed)")
    p.add_argument("--models", nargs="+", default=["patchmatchnet", "costformer-patchmatchnet"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--steps", type=int, default=2000, help="training steps; 0 = as many as --time-budget allows (probed)")
    p.add_argument("--time-budget", type=float, default=5.0, help="minutes of training wall time when --steps 0")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--lr", type=float, default=1e-3,
                   help="Adam learning rate of every run (costformer train --lr; default 1e-3, PatchmatchNet's from scratch; "
                        "a fine-tune from --init takes less, e.g. 1e-4)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--views", type=int, default=3, help="views per training sample")
    p.add_argument("--eval-views", type=int, default=5, help="views per evaluation sample")
    p.add_argument("--train-scenes", type=int, default=48)
    p.add_argument("--eval-scenes", type=int, default=6)
    p.add_argument("--bf16", action="store_true")
    p.add_argument("--augment", action="store_true", help="photometric augmentation (costformer train --augment)")
    p.add_argument("--cuda-graphs", action=argparse.BooleanOptionalAction, default=True,
                   help="training steps from CUDA graphs (costformer train's default; --no-cuda-graphs: op by op)")
    p.add_argument("--init", default="", metavar="PATH", help="every run starts from these weights (costformer train --init)")
    p.add_argument("--baselines", nargs="+", default=[], metavar="NAME=PATH",
                   help="weights scored as they are beside the trained runs, e.g. "
                        "official-patchmatchnet=costformer/weights/patchmatchnet.pt")
    p.add_argument("--time-limit", type=float, default=0.0, metavar="SECONDS",
                   help="seconds this call may take until its runs stop, the scenes' rendering included (each run "
                        "trains for what is left); runs left short of --steps are continued by the same command, and "
                        "nothing is evaluated until every run is done")
    p.add_argument("--no-points", action="store_true", help="skip the fused clouds' metrics on the held-out scenes")
    p.add_argument("--no-motorcycle", action="store_true", help="skip the real motorcycle pair")
    p.add_argument("--rig", choices=["random", "fixed"], default="random",
                   help="cameras of the training and held-out scenes (costformer train --rig; default random)")
    p.add_argument("--no-controls", action="store_true",
                   help="skip the controls: swapped sources, the held-out scenes on the fixed rig and at twice the size")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--skip-train", action="store_true", help="evaluate the checkpoints already in --out")
    p.add_argument("--checkpoints", nargs="+", default=[],
                   help="evaluate these checkpoints (e.g. costformer/weights/*.pt) on the held-out sets instead of training")
    p.add_argument("--export", default="", help="folder for each exported model's best seed (e.g. costformer/weights)")
    p.add_argument("--export-models", nargs="+", default=[], help="models to export (default: every trained model)")
    p.add_argument("--results", default=os.path.join(HERE, "results"))
    p.add_argument("--name", default="compare_models", help="results file: RESULTS/NAME_<card>.json")
    args = p.parse_args()

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    card = torch.cuda.get_device_name(0) if device.type == "cuda" else f"cpu-{os.cpu_count()}cores"
    os.makedirs(args.out, exist_ok=True)
    cache = os.path.join(args.out, "synthetic")
    runs = {(m, s): os.path.join(args.out, f"{m}_seed{s}", "last.pt") for m in args.models for s in args.seeds}
    if args.checkpoints:  # given weights, one "seed" each, nothing trained or exported
        runs = {(load_checkpoint(c)["model_name"], i): c for i, c in enumerate(args.checkpoints)}
        args.models, args.seeds, args.skip_train, args.export = sorted({m for m, _ in runs}), sorted({i for _, i in runs}), True, ""

    unknown = sorted(set(args.export_models) - set(args.models))
    if args.export and unknown:
        raise SystemExit(f"--export-models {' '.join(unknown)}: not among the trained --models ({' '.join(args.models)})")
    timings, call_start = {}, time.time()
    if not args.skip_train:
        # Render every seed's training scenes once, before the runs start side by side.
        from costformer.train import synthetic_scene_dirs

        t0 = time.time()
        synthetic_scene_dirs(cache, args.train_scenes, 0, 10, args.width, args.height, workers=os.cpu_count() or 1,
                             rig=args.rig)
        print(f"rendered {args.train_scenes} training scenes in {time.time() - t0:.0f} s", flush=True)
        if args.steps <= 0:
            args.steps = probe_steps(args, cache)
        procs, trains = {}, {}
        left = max(args.time_limit - (time.time() - call_start), 1.0) if args.time_limit else 0.0  # rendering counts
        for (m, s), ckpt in runs.items():
            out = os.path.dirname(ckpt)
            trains[(m, s)] = _checkpoint_step(ckpt) < args.steps  # False: finished earlier, reused
            cmd = _train_cmd(args, m, s, out, cache, args.steps, time_limit=left)
            log = open(out + ".log", "w")
            procs[(m, s)] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT), time.time(), log)
        pending = dict(procs)
        while pending:  # poll, so each run's wall time ends when it ends (a finished run reused: seconds)
            for key, (proc, start, log) in list(pending.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                del pending[key]
                log.close()
                run_dir = os.path.dirname(runs[key])
                if rc != 0:
                    print(open(run_dir + ".log").read()[-3000:])
                    raise SystemExit(f"training {key} failed with exit code {rc}")
                timings[f"{key[0]}_seed{key[1]}"] = (_add_seconds(run_dir, time.time() - start, args.steps, card)
                                                     if trains[key] else _stored_seconds(run_dir))
            time.sleep(1)
        print("training wall times (s):", json.dumps(timings), flush=True)
        at = {f"{m}_seed{s}": _checkpoint_step(ckpt) for (m, s), ckpt in runs.items()}
        short = {k: v for k, v in at.items() if v < args.steps}
        if short:  # a time-limited call: continued by the same command, evaluated once every run is done
            print(f"not evaluated: {len(short)} of {len(runs)} runs are short of {args.steps} steps ("
                  + ", ".join(f"{k} at {v}" for k, v in short.items()) + "); the same command continues them", flush=True)
            return 0

    heldout = os.path.join(args.out, "heldout")
    scene_sets = {"main": held_out_scenes(heldout, args.eval_scenes, 10, args.width, args.height, args.rig)}
    if not args.no_controls:  # the same scenes on another rig, and at twice the training size
        scene_sets["fixed_rig" if args.rig == "random" else "random_rig"] = held_out_scenes(
            heldout, args.eval_scenes, 10, args.width, args.height, "fixed" if args.rig == "random" else "random")
        scene_sets[f"{2 * args.width}x{2 * args.height}"] = held_out_scenes(
            heldout, args.eval_scenes, 10, 2 * args.width, 2 * args.height, args.rig)
    baselines = dict(_baseline(b) for b in args.baselines)
    results = {}
    for (m, s), ckpt in list(runs.items()) + [((name, 0), path) for name, path in baselines.items()]:
        results.setdefault(m, {})[s] = score_checkpoint(ckpt, scene_sets, args, os.path.join(args.out, "eval", f"{m}_seed{s}"),
                                                        device)
        print(m, s, json.dumps({k: results[m][s][k] for k in ("all", "points", "motorcycle") if k in results[m][s]}),
              flush=True)

    summary = summarise(results)
    print_summary(summary)

    exported = {}
    if args.export:
        os.makedirs(args.export, exist_ok=True)
        commit = run_metadata()["commit"]
        for m in args.export_models or args.models:
            seed, why = export_choice(m, args.seeds, results, baselines)
            print(f"export {m}: {why}", flush=True)
            if seed is None:
                exported[m] = {"exported": False, "why": why}
                continue
            src = runs[(m, seed)]
            model = load_model(src)
            blob = load_checkpoint(src)
            info = {"command": " ".join(sys.argv), "card": card, "commit": commit, "steps": blob["step"], "seed": seed,
                    "init": args.init, "train_config": blob.get("train_config"), "heldout_metrics": results[m][seed],
                    "train_seconds": timings.get(f"{m}_seed{seed}"), "train_run": _train_record(os.path.dirname(src)),
                    "chosen": why}
            info = json.loads(json.dumps(info, default=float))  # plain types only: weights_only loading
            save_checkpoint(os.path.join(args.export, f"{m}.pt"), model, m, blob["config"], trained=info)
            exported[m] = {"exported": True, "seed": seed, "why": why}

    os.makedirs(args.results, exist_ok=True)
    name = card.replace(" ", "_").replace("/", "_")
    record = {"command": " ".join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:]), "card": card,
              "processor": _processor(),
              **run_metadata(), "settings": vars(args), "train_seconds": timings, "baselines": baselines,
              "train_runs": {f"{m}_seed{s}": _train_record(os.path.dirname(c)) for (m, s), c in runs.items()},
              "exported": exported, "official_patchmatchnet_motorcycle": OFFICIAL_MOTORCYCLE,
              "per_seed": {m: {str(s): r for s, r in v.items()} for m, v in results.items()}, "summary": summary}
    path = os.path.join(args.results, f"{args.name}_{name}.json")
    with open(path + ".tmp", "w") as f:
        json.dump(record, f, indent=1)
    os.replace(path + ".tmp", path)
    print("wrote", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
