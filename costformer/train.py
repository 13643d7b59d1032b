"""Training: ``costformer train`` on one GPU, many (``torchrun``, DDP), or the CPU.

* Data: synthetic scenes by default (rendered once into a cache folder, deterministic by seed,
  every other scene with deliberately repetitive textures), or any dataset on disk by path
  (``--data PATH --format eval|dtu|blendedmvs``). ``--split`` picks DTU scans (default ``train``: the
  79 training scans of the standard split, never its evaluation or validation scans) or BlendedMVS
  scenes (default ``train``: its ``training_list.txt``). A global batch (``--batch-size`` times the
  processes) larger than the training set is refused: it would repeat samples within a step.
  ``--augment``: every view photometrically augmented on the device (:mod:`costformer.data.augment`),
  a function of (seed, step, rank), so a resumed run augments as the uninterrupted one.
* Loss: the model's own ``loss`` (paper §4.1, eq. 20 for PatchmatchNet).
* Optimiser: Adam, lr 1e-3, halved at 10/16, 12/16 and 14/16 of the steps — PatchmatchNet's
  schedule (milestones at epochs 10, 12, 14 of 16) expressed in steps. Optional bf16 autocast
  (projections and homographies stay fp32 inside the ops), gradient-norm clipping.
* Reproducible and resumable: the data order is a pure function of (seed, step), checkpoints
  hold model, optimiser, scheduler, step and every rank's RNG states, written atomically and
  durably (fsync) every ``--checkpoint-every`` steps and at the end; ``--resume`` continues a killed
  run exactly where its last checkpoint stopped, on the same loss curve. It refuses any changed
  setting of the run (:data:`RESUME_MAY_CHANGE` lists the few that may change), ``--steps``
  included: the learning-rate schedule is given in fractions of the steps, so a longer run is
  another run. The run config holds ``--data`` as an absolute path, and the checkpoint the training
  set's size and a fingerprint of its samples (scenes and views): other data under the same or
  another path is refused too (checkpoints from before keep the old, literal comparison of
  ``--data``). ``--resume`` drops log lines past the checkpoint (and torn ones, with a warning),
  hides the killed run's TensorBoard points past it (``purge_step``), and it and ``--overwrite``
  delete temporary files of a save that was killed.
* Non-finite numbers (a diverging run, an overflow): a non-finite loss stops the run before its
  backward pass (:class:`NonFiniteLossError`, naming the 1-based step; ``last.pt`` keeps the last
  good checkpoint). Non-finite gradients with a finite loss skip the update: no optimiser step, the
  weights and Adam's moments stay as they were, the step and the learning-rate schedule move on
  (as a GradScaler does for fp16), with a warning and ``skipped_steps`` in the log and the
  checkpoint; :data:`MAX_SKIPPED_IN_A_ROW` skips in a row stop the run
  (:class:`NonFiniteGradientError`). Under DDP every rank takes the same decision (all-reduced).
  A checkpoint is never written with non-finite weights (:class:`NonFiniteWeightsError`). bf16
  autocast needs no GradScaler (bf16 has float32's exponent range) and none is used: the master
  weights and gradients are float32 and go through the same checks.
* Ctrl-C (one process): a final checkpoint of the last completed step is written (atomically)
  before exiting 130, when the interrupt comes between updates (data loading, forward, backward:
  the weights, optimiser and scheduler are still those of that step, and the batch-norm statistics
  and RNG states kept at its end replace what the interrupted forward changed), so ``--resume``
  continues on the same loss curve. During an optimiser update, a log write or a checkpoint write
  nothing more is written (``last.pt`` keeps the last whole checkpoint); under torchrun neither
  (the ranks cannot agree on a step once interrupted).
* Devices: ``--device`` is ``cpu``, ``cuda`` or ``cuda:N`` (anything else, or CUDA on a torch
  without it, is an error); one process uses ``cuda:N`` as given, torchrun's processes
  ``cuda:LOCAL_RANK``.
* Runs in pieces: ``--time-limit SECONDS`` stops before a step would end past that time (set-up
  included, the next step's length guessed as twice the last one's), with a checkpoint of the last
  completed step; ``--resume`` continues it on the same loss curve (a device call of fixed length
  per piece).
* Fine-tuning: ``--init PATH`` starts from the weights of a weights file or training checkpoint of
  this package (not its optimiser or step), e.g. a backbone's weights into the CostFormer build of
  that backbone (:func:`init_weights`).
* A run folder holds one run: without ``--resume`` a folder with a previous run's checkpoint or
  logs is refused, unless ``--overwrite`` (which deletes them first).
* Several processes: ``torchrun --nproc_per_node=N -m costformer.cli train ...`` (NCCL on GPUs,
  gloo on CPUs); each rank takes its slice of the global batch. ``--resume`` may continue a run on
  another number of processes with the same global batch (``--batch-size`` x N; the ranks it had
  take their RNG states, new ones their own streams). Batch norm is not synchronised
  (no SyncBatchNorm, as in PatchmatchNet and CasMVSNet's default): each rank normalises over its
  own ``--batch-size`` samples, so N processes of batch B are not one process of batch N·B, and
  the running statistics are rank 0's (DDP broadcasts the buffers).
* Logs: a progress bar with loss and throughput, ``metrics.jsonl`` (one line per logged step; with
  ``data_s_per_step``, the mean wait for a batch since the last logged step), and TensorBoard
  scalars and depth images when ``tensorboard`` is installed.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import random
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from typing import Optional

import numpy as np
import torch
import torch.distributed as dist

from .checkpoint import CheckpointError, checkpoint_temp_files, load_checkpoint, save_checkpoint
from .data.augment import augment_seed, photometric_augment
from .devices import autotune_convolutions, parse_device
from .models import build_model
from .models.window_report import record_windows, unshifted_warning
from .training_step import TrainingStep, graphs_possible, set_capturable

LR_MILESTONES = (10 / 16, 12 / 16, 14 / 16)
LR_GAMMA = 0.5
# Settings --resume accepts changed: they change neither the data, the model nor the numbers (the
# synthetic scenes are a pure function of their settings, so another --cache renders the same ones).
RESUME_MAY_CHANGE = ("log_every", "checkpoint_every", "workers", "cache", "time_limit", "cuda_graphs")
FORMATS = ("eval", "dtu", "blendedmvs")
SPLIT_FORMATS = ("dtu", "blendedmvs")  # the formats --split applies to (default "train")
CONVENTIONS = ("mvsnet", "min_max")
MAX_SKIPPED_IN_A_ROW = 10  # non-finite-gradient steps in a row that stop a run


class NonFiniteError(ValueError):
    """Training stopped on a non-finite loss, gradient or weight; ``last.pt`` keeps the last good
    checkpoint. (A ``ValueError``: the CLI prints one line and exits with 2.)"""


class NonFiniteLossError(NonFiniteError):
    """The loss of a step is NaN or infinite (checked before its backward pass, on every rank)."""


class NonFiniteGradientError(NonFiniteError):
    """:data:`MAX_SKIPPED_IN_A_ROW` steps in a row had non-finite gradients (each one skipped)."""


class NonFiniteWeightsError(NonFiniteError):
    """The model holds a non-finite tensor at a checkpoint: it is not written."""


@dataclass
class TrainConfig:
    """Everything that defines a run (stored in every checkpoint).

    ``width`` x ``height``: the training image size; ``format="dtu"`` has the fixed size of MVSNet's
    DTU training set (:data:`~costformer.data.dtu.IMAGE_SIZE`, 640x512), which they must equal.
    """

    model: str = "costformer-patchmatchnet"
    model_overrides: dict = field(default_factory=dict)
    data: str = "synthetic"  # "synthetic", or a folder (stored as an absolute path)
    format: str = "eval"
    split: str = ""  # --format dtu: scans; blendedmvs: scenes ("" = "train"; see add_arguments)
    convention: str = "mvsnet"
    interval_scale: float | None = None  # MIN INTERVAL cams: None = the format's (dtu 1.06, eval 1; see add_arguments)
    scenes: int = 16
    scene_seed: int = 0
    scene_views: int = 10
    rig: str = "random"
    views: int = 3
    width: int = 160
    height: int = 128
    batch_size: int = 2
    steps: int = 1000
    lr: float = 1e-3
    grad_clip: float = 5.0
    bf16: bool = False
    seed: int = 0
    checkpoint_every: int = 200
    log_every: int = 10
    workers: int = 0
    cache: str = ""
    init: str = ""  # weights the run started from (--init), "" = random initialisation
    time_limit: float = 0.0  # seconds this process may train (--time-limit; 0 = no limit)
    augment: bool = False  # photometric augmentation of every view (--augment, costformer.data.augment)
    cuda_graphs: bool = True  # replay each step from CUDA graphs where possible (--no-cuda-graphs: op by op; costformer.training_step)

    def validate(self) -> None:
        """``ValueError`` for a setting no run can have (checked before anything is built or written)."""
        from .data.dtu import IMAGE_SIZE as DTU_SIZE
        from .models.registry import MODEL_NAMES

        for key, low in (("batch_size", 1), ("steps", 1), ("views", 2), ("scenes", 1), ("scene_views", 2),
                         ("checkpoint_every", 1), ("log_every", 1), ("workers", 0)):
            if getattr(self, key) < low:
                raise ValueError(f"--{key.replace('_', '-')} must be at least {low}, got {getattr(self, key)}")
        if not self.time_limit >= 0:
            raise ValueError(f"--time-limit must be at least 0 seconds (0: none), got {self.time_limit}")
        if not self.lr > 0 or not self.grad_clip >= 0:
            raise ValueError(f"need --lr > 0 and --grad-clip >= 0, got {self.lr} and {self.grad_clip}")
        if self.rig not in ("random", "fixed"):
            raise ValueError(f"rig must be 'random' or 'fixed', got {self.rig!r}")
        if self.format not in FORMATS or self.convention not in CONVENTIONS:
            raise ValueError(f"--format must be one of {', '.join(FORMATS)} and --convention one of "
                             f"{', '.join(CONVENTIONS)}; got {self.format!r}, {self.convention!r}")
        if self.model.strip().lower() not in MODEL_NAMES:
            raise ValueError(f"unknown --model {self.model!r}; choose one of {', '.join(MODEL_NAMES)}")
        if not isinstance(self.model_overrides, dict):
            raise ValueError(f"--model-overrides must be a JSON object (a dict), got {self.model_overrides!r}")
        if self.width < 8 or self.height < 8 or self.width % 8 or self.height % 8:
            raise ValueError(f"--width/--height must be positive multiples of 8, got {self.width}x{self.height}")
        if self.data != "synthetic" and self.format == "dtu" and (self.width, self.height) != DTU_SIZE:
            raise ValueError(f"--format dtu has the fixed image size {DTU_SIZE[0]}x{DTU_SIZE[1]} (MVSNet's DTU "
                             f"training set, cameras for it); --width/--height {self.width}x{self.height} cannot change it")
        if self.split:
            normalised_split(self)  # ValueError for a --split this data cannot have
        normalised_interval_scale(self)

    def normalised(self) -> "TrainConfig":
        """A copy with the defaults made explicit, as a run stores them: ``--split train`` for DTU and
        BlendedMVS data, the split in one spelling, the model name as the registry reads it."""
        return replace(self, model=self.model.strip().lower(), split=normalised_split(self),
                       interval_scale=normalised_interval_scale(self))


def normalised_interval_scale(cfg: TrainConfig) -> float:
    """``cfg.interval_scale`` made explicit: 1.06 for DTU training data (MVSNet's, module doc of
    :mod:`costformer.data.dtu`), 1 for the eval layout and where no ``MIN INTERVAL`` line is read; ``ValueError``
    for a scale that is not > 0, or one given for data it does not apply to."""
    from .data.camera import check_interval_scale
    from .data.dtu import INTERVAL_SCALE

    x = cfg.interval_scale
    applies = cfg.data != "synthetic" and cfg.format in ("dtu", "eval")
    if x is None:
        return INTERVAL_SCALE if applies and cfg.format == "dtu" else 1.0
    check_interval_scale(x)
    if not applies and x != 1:
        what = "synthetic data" if cfg.data == "synthetic" else f"--format {cfg.format}"
        raise ValueError(f"--interval-scale applies to the MIN INTERVAL cams of --format dtu and eval; {what} "
                         f"has none (got --interval-scale {x})")
    return float(x)


def normalised_split(cfg: TrainConfig) -> str:
    """``cfg.split`` in one spelling (``""`` where no split applies, ``"train"`` by default); ``ValueError``
    for a split on synthetic or eval-layout data, or DTU scans that are not a split or numbers."""
    from .data.dtu import parse_scans

    applies = cfg.data != "synthetic" and cfg.format in SPLIT_FORMATS
    split = str(cfg.split).strip()
    if not applies:
        if split:
            what = "synthetic data" if cfg.data == "synthetic" else f"--format {cfg.format}"
            raise ValueError(f"--split chooses the scans of --format dtu or the scenes of --format blendedmvs; "
                             f"{what} has none to choose (got --split {cfg.split!r})")
        return ""
    if not split:
        return "train"
    if cfg.format == "dtu":
        try:
            choice = parse_scans(split)
        except ValueError:
            raise ValueError(f"--split {cfg.split!r}: for --format dtu give train, val, eval, all or scan numbers "
                             f"(e.g. 2,6,7)") from None
        return choice if isinstance(choice, str) else ",".join(map(str, choice))
    from .data.blendedmvs import SPLIT_NAMES as BLENDED_SPLITS

    if split.lower() in BLENDED_SPLITS:
        return split.lower()
    scenes = [p.strip() for p in split.split(",") if p.strip()]
    if not scenes:
        raise ValueError(f"--split {cfg.split!r}: for --format blendedmvs give train, val, all or scene ids (PIDs)")
    return ",".join(scenes)


# ---------------------------------------------------------------- distributed
@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: Optional[str] = None) -> Dist:
    """Start the process group when launched by torchrun (``WORLD_SIZE`` > 1). ``device``: see
    :func:`parse_device`; one process keeps a given ``cuda:N``, torchrun's take ``cuda:LOCAL_RANK``
    (a given index is then an error)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = parse_device(device)
    if dev.type == "cuda":
        if world > 1 and dev.index is not None:
            raise ValueError(f"--device {device!r} under torchrun: each of its {world} processes takes "
                             f"cuda:LOCAL_RANK; give --device cuda (and CUDA_VISIBLE_DEVICES to choose GPUs)")
        if dev.index is None:
            dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return Dist(rank, world, local, dev)


# ---------------------------------------------------------------- data
def _render_one(job) -> None:
    from .data.synthetic import write_scene

    d, seed, views, width, height, kind, rig = job
    write_scene(d, seed=seed, num_views=views, width=width, height=height, kind=kind, rig=rig)


def synthetic_scene_dirs(cache: str, count: int, seed: int, views: int, width: int, height: int, workers: int = 0,
                         rig: str = "random") -> list[str]:
    """Render (once) ``count`` synthetic scenes into ``cache``; odd-indexed scenes are repetitive.

    Scene ``i`` has seed ``seed * 100003 + i``; ``rig`` ``"random"`` draws each scene's cameras from
    that seed (:func:`~costformer.data.synthetic.random_rig`), ``"fixed"`` puts every scene on the
    rig of ``costformer render``; ``workers`` > 1 renders in parallel processes.
    """
    from .data.synthetic import is_current_scene

    dirs, jobs = [], []
    tag = "" if rig == "fixed" else f"_{rig}rig"
    for i in range(count):
        kind = "repetitive" if i % 2 else "mixed"
        d = os.path.join(cache, f"scene{seed:04d}_{i:04d}_{kind}_{views}v_{width}x{height}{tag}")
        if not is_current_scene(d):  # complete (scene.json is written last) and of this generator version
            jobs.append((d, seed * 100003 + i, views, width, height, kind, rig))
        dirs.append(d)
    render_scenes(jobs, workers)
    return dirs


def render_scenes(jobs: list, workers: int = 0) -> None:
    """Write each scene of ``jobs`` (``(folder, seed, views, width, height, kind, rig)``), in ``workers``
    processes when more than one (spawned: no fork of a process that holds CUDA)."""
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            pool.map(_render_one, jobs)
    else:
        for job in jobs:
            _render_one(job)


def build_dataset(cfg: TrainConfig, main_process: bool = True):
    """The training set of ``cfg`` (a torch Dataset of model-ready samples)."""
    from .data import BlendedMVSDataset, DTUTrainDataset, MVSSceneDataset

    size = (cfg.width, cfg.height)
    if cfg.data == "synthetic":
        cache = cfg.cache or os.path.join(os.path.expanduser("~"), ".cache", "costformer", "synthetic")
        args = (cache, cfg.scenes, cfg.scene_seed, cfg.scene_views, cfg.width, cfg.height)
        if main_process:
            synthetic_scene_dirs(*args, workers=max(cfg.workers, 1), rig=cfg.rig)
        if dist.is_initialized():
            dist.barrier()  # rank 0 renders, the others wait for the files
        dirs = synthetic_scene_dirs(*args, rig=cfg.rig)
        root = os.path.commonpath(dirs) if len(dirs) > 1 else os.path.dirname(dirs[0])
        return MVSSceneDataset(root, convention=cfg.convention, num_views=cfg.views,
                               scenes=[os.path.relpath(d, root) for d in dirs], size=size)
    if cfg.format == "eval":
        ds = MVSSceneDataset(cfg.data, convention=cfg.convention, num_views=cfg.views, size=size,
                             interval_scale=normalised_interval_scale(cfg))
        missing = ds.missing_depths()
        if missing:
            scene, ref = missing[0]
            raise ValueError(f"--data {cfg.data}: training needs ground-truth depth maps, and {len(missing)} of "
                             f"{len(ds)} reference views have none (e.g. {os.path.join(scene, 'depths', f'{ref:08d}.pfm')}); "
                             f"a scene of the evaluation layout without depths/ can be inferred on, not trained on")
        return ds
    split = normalised_split(cfg)
    if cfg.format == "dtu":
        return DTUTrainDataset(cfg.data, scans=split, num_views=cfg.views, interval_scale=normalised_interval_scale(cfg))
    if cfg.format == "blendedmvs":
        from .data.blendedmvs import SPLIT_NAMES as BLENDED_SPLITS

        scenes = split if split in BLENDED_SPLITS else split.split(",")
        return BlendedMVSDataset(cfg.data, scenes=scenes, num_views=cfg.views, size=size)
    raise ValueError(f"unknown --format {cfg.format!r} (eval, dtu, blendedmvs)")


def _portable(x):
    """An item field without the folder it lies in (scene paths by name), for :func:`dataset_identity`."""
    if isinstance(x, str) and (os.sep in x or (os.altsep and os.altsep in x)):
        return os.path.basename(os.path.normpath(x))
    if isinstance(x, (list, tuple)):
        return [_portable(y) for y in x]
    return x if isinstance(x, (int, float, str)) or x is None else str(x)


def dataset_identity(dataset) -> dict:
    """``{"size", "fingerprint"}`` of a training set: its length and a hash of its samples (scene
    names, reference and source views, DTU scans and lights), independent of where it lies (a
    synthetic cache may move). Stored in every checkpoint; ``--resume`` compares it."""
    h = hashlib.sha256()
    for item in getattr(dataset, "items", []):
        h.update(json.dumps(_portable(item)).encode())
        h.update(b"\n")
    return {"size": len(dataset), "fingerprint": h.hexdigest()[:16]}


def check_dataset(saved: dict, now: dict, data: str, path: str) -> None:
    """``ValueError`` unless training set identity ``now`` is the run's (``saved``, from its checkpoint)."""
    if saved.get("size") != now["size"]:
        raise ValueError(f"--resume: the run in {path} trained on {saved.get('size')} samples, the training set at "
                         f"--data {data} now has {now['size']}: other data (other scenes, scans or views); restore "
                         f"the run's data, or start a new run in another --out")
    if saved.get("fingerprint") not in (None, now["fingerprint"]):
        raise ValueError(f"--resume: the training set at --data {data} has the run's {now['size']} samples, but "
                         f"other ones (other scenes, scans or views than the run in {path} trained on); restore "
                         f"the run's data, or start a new run in another --out")


def batch_indices(step: int, n: int, batch: int, world: int, rank: int, seed: int) -> list[int]:
    """Dataset indices of ``rank``'s share of global batch ``step``: a pure function of its
    arguments, so a resumed run reads exactly what the killed one would have read.

    The index stream is the concatenation of per-epoch permutations ``randperm(n, seed + epoch)``.
    ``ValueError`` when a global batch (``batch * world``) is larger than the ``n`` samples.
    """
    if batch * world > n:
        raise ValueError(f"a global batch of {batch * world} samples ({batch} per process x {world}) is larger "
                         f"than the {n} samples of the training set")
    out = []
    start = step * batch * world + rank * batch
    for p in range(start, start + batch):
        epoch, pos = divmod(p, n)
        g = torch.Generator().manual_seed(seed * 7919 + epoch)
        out.append(int(torch.randperm(n, generator=g)[pos]))
    return out


class StepBatches(torch.utils.data.Sampler):
    """Batch sampler for steps ``start … steps-1`` (see :func:`batch_indices`)."""

    def __init__(self, n, batch, world, rank, seed, start, steps):
        self.args = (n, batch, world, rank, seed)
        self.start, self.steps = start, steps

    def __len__(self):
        return self.steps - self.start

    def __iter__(self):
        for s in range(self.start, self.steps):
            yield batch_indices(s, *self.args)


def collate(samples: list[dict]) -> dict:
    out = {}
    for k in samples[0]:
        v = [s[k] for s in samples]
        out[k] = torch.stack(v) if isinstance(v[0], torch.Tensor) else v
    return out


# ---------------------------------------------------------------- RNG state
def rng_state() -> dict:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": (np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]), int(np_state[3]), float(np_state[4])),
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():  # (a machine with fewer GPUs takes the first ones)
        for i, cuda_state in enumerate(state["cuda"][:torch.cuda.device_count()]):
            torch.cuda.set_rng_state(cuda_state, i)
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    random.setstate(state["python"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# ---------------------------------------------------------------- the loop
def float_outputs(outputs: dict) -> dict:
    """``outputs`` with the depth and stage depths in float32, as the losses expect under bf16 autocast."""
    return {**outputs, "depth": outputs["depth"].float(),
            "stage_depths": {s: [x.float() for x in v] for s, v in outputs["stage_depths"].items()}}


def make_optimizer(model, cfg: TrainConfig, capturable: bool = False):
    """Adam and its schedule: halved at each of :data:`LR_MILESTONES` of the steps. The milestones
    are a list, not a set: where two fall on the same step (few ``--steps``) MultiStepLR, which
    counts repeated milestones, halves twice there, so the rate still ends at 1/8. ``capturable``:
    Adam's step can be recorded in a CUDA graph (:mod:`costformer.training_step`)."""
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, capturable=capturable)
    milestones = [max(1, int(round(f * cfg.steps))) for f in LR_MILESTONES]
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=LR_GAMMA)
    return opt, sched


def _to(batch: dict, device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def _gather_rng(d: Dist) -> list:
    states = [None] * d.world
    mine = rng_state()
    if d.world > 1:
        dist.all_gather_object(states, mine)
    else:
        states = [mine]
    return states


def temp_files(out: str) -> list[str]:
    """Temporary files of ``last.pt`` and ``metrics.jsonl`` writes in ``out`` that were killed
    (``.last.pt.*.tmp``, ``.metrics.jsonl.*.tmp``): nothing ever reads them."""
    return [f for n in ("last.pt", "metrics.jsonl") for f in checkpoint_temp_files(os.path.join(out, n))]


def run_files(out: str) -> list[str]:
    """The files of a previous run in ``out``: ``last.pt``, ``metrics.jsonl``, TensorBoard event files,
    and :func:`temp_files`."""
    files = [os.path.join(out, n) for n in ("last.pt", "metrics.jsonl") if os.path.isfile(os.path.join(out, n))]
    tb = os.path.join(out, "tensorboard")
    if os.path.isdir(tb):
        files += sorted(os.path.join(tb, n) for n in os.listdir(tb) if n.startswith("events.out.tfevents."))
    return files + temp_files(out)


def _refuse_previous_run(out: str, files: list[str]) -> None:
    last = os.path.join(out, "last.pt")
    what = "logs (no checkpoint yet)"
    if set(files) <= set(temp_files(out)):
        what = "temporary files of a checkpoint or log write that was killed"
    if last in files:
        try:
            ckpt = load_checkpoint(last)
            what = f"a checkpoint at step {ckpt.get('step', '?')} of {(ckpt.get('train_config') or {}).get('steps', '?')}"
        except ValueError:
            what = "a last.pt"
    raise ValueError(f"--out {out} already holds a run ({what}): pass --resume to continue it, --overwrite to "
                     f"start afresh (deletes its last.pt, metrics.jsonl and TensorBoard events), or another --out")


def check_resume(saved: dict, cfg: TrainConfig, path: str, saved_world: int = 1, world: int = 1) -> None:
    """``ValueError`` unless ``cfg`` is the run of checkpoint config ``saved`` (only
    :data:`RESUME_MAY_CHANGE` may differ), naming every changed key with both values.

    On another number of processes (``world`` against the checkpoint's ``saved_world``) the run
    continues if its global batch is the same (``--batch-size`` x processes): each step then reads
    the same samples (:func:`batch_indices`); otherwise the error names the ``--batch-size`` that
    keeps it."""
    from .data.dtu import IMAGE_SIZE as DTU_SIZE

    saved = {"rig": "fixed", "augment": False, **saved}  # runs from before --rig had the fixed rig, before --augment none
    if saved.get("format") == "dtu" and saved.get("data") != "synthetic":  # the size was ignored before it was checked
        saved["width"], saved["height"] = DTU_SIZE
    no_scale = "interval_scale" not in saved
    if no_scale:  # runs from before --interval-scale read every interval as written
        saved["interval_scale"] = 1.0
    no_split = "split" not in saved
    if no_split:  # runs from before --split trained on every DTU scan / BlendedMVS scene
        saved["split"] = "all" if saved.get("data") != "synthetic" and saved.get("format") in SPLIT_FORMATS else ""
    new = asdict(cfg.normalised())
    data = str(saved.get("data", ""))
    if data != "synthetic" and os.path.isabs(data) and new["data"] != "synthetic":
        new["data"] = os.path.abspath(new["data"])  # runs of this version store the absolute path
    # (a relative saved --data is a run from before, compared as the string it was given as)
    if isinstance(saved.get("model"), str):  # the registry reads names in any case and spacing
        saved["model"] = saved["model"].strip().lower()
    if "steps" in saved and saved["steps"] != cfg.steps:
        raise ValueError(f"--resume: {path} is a run of {saved['steps']} steps, this one asks for --steps {cfg.steps}; "
                         f"the learning-rate schedule is set in fractions of the steps (halved at 10/16, 12/16, 14/16), "
                         f"so a run of {cfg.steps} steps is another run, not a continuation: keep --steps "
                         f"{saved['steps']}, or start a new run in another --out")
    may_change = RESUME_MAY_CHANGE
    if world != saved_world and "batch_size" in saved:
        global_batch = saved["batch_size"] * saved_world
        if cfg.batch_size * world != global_batch:
            fix = (f"give --batch-size {global_batch // world}" if global_batch % world == 0 else
                   f"use a number of processes that divides {global_batch}")
            raise ValueError(f"--resume: {path} was written by {saved_world} process(es) of --batch-size "
                             f"{saved['batch_size']} (global batch {global_batch}); {world} process(es) of "
                             f"--batch-size {cfg.batch_size} make a global batch of {cfg.batch_size * world}: {fix}")
        may_change = (*may_change, "batch_size")
    changed = [f"{k}: saved {saved[k]!r}, now {new[k]!r}" for k in new
               if k in saved and k not in may_change and saved[k] != new[k]]
    hints = {"split": "the run is from before --split, when every scan or scene was trained on: --split all "
                      "continues it",
             "interval_scale": "the run is from before --interval-scale, when intervals were read as written: "
                               "--interval-scale 1 continues it"}
    older = {k for k, absent in (("split", no_split), ("interval_scale", no_scale)) if absent}
    changed = [c + f" ({hints[c.split(':')[0]]})" if c.split(":")[0] in older else c for c in changed]
    if changed:
        raise ValueError(f"--resume: this run's settings differ from those of {path}: {'; '.join(changed)} "
                         f"(only {', '.join('--' + k.replace('_', '-') for k in RESUME_MAY_CHANGE)} may change)")


def _load_training_checkpoint(path: str, cfg: TrainConfig, world: int = 1) -> dict:
    ckpt = load_checkpoint(path, map_location="cpu")
    lacking = [k for k in ("optimizer", "scheduler", "step", "rng", "train_config") if k not in ckpt]
    if lacking:
        raise CheckpointError(f"--resume: {path} is a weights file (model {ckpt['model_name']!r} without "
                              f"{', '.join(lacking)}), not a training checkpoint of costformer train; "
                              f"to start from its weights, train in a new --out")
    cfg.init = ckpt["train_config"].get("init", "")  # the run keeps the weights it was started from
    check_resume(ckpt["train_config"], cfg, path, saved_world=len(ckpt["rng"]), world=world)
    return ckpt


def _backbone_name(model_name: str) -> str:
    name = model_name.strip().lower()
    return name[len("costformer-"):] if name.startswith("costformer-") else name


def _prefixes(keys, depth: int = 2) -> str:
    counts: dict = {}
    for k in keys:
        p = ".".join(k.split(".")[:depth])
        counts[p] = counts.get(p, 0) + 1
    return ", ".join(f"{p} ({n})" for p, n in counts.items())


def init_weights(model, model_name: str, path: str) -> str:
    """Load the weights of ``path`` (a weights file or training checkpoint of this package) into
    ``model`` (built as ``model_name``); returns a one-line report.

    The checkpoint's model must have the same backbone: the same model, a backbone into its
    CostFormer build (its tensors under ``backbone.``; RDACT and RRT keep their initialisation, the
    identity) or a CostFormer build into its backbone (the plug-ins' tensors unused). ``ValueError``
    when no tensor matches or a matched tensor has another shape (a different configuration)."""
    ckpt = load_checkpoint(path)
    if _backbone_name(ckpt["model_name"]) != _backbone_name(model_name):
        raise ValueError(f"--init {path}: it holds {ckpt['model_name']!r} weights, which cannot initialise "
                         f"{model_name!r} (another backbone)")
    source, target = ckpt["model"], model.state_dict()
    renames = (lambda k: k, lambda k: "backbone." + k, lambda k: k[len("backbone."):] if k.startswith("backbone.") else None)
    mapped = max(({rename(k): k for k in source if rename(k) is not None} for rename in renames),
                 key=lambda m: sum(k in target for k in m))
    matched = [k for k in target if k in mapped]
    if not matched:
        raise ValueError(f"--init {path}: none of its {len(source)} tensors matches a tensor of {model_name!r}")
    other_shape = [f"{k} {tuple(source[mapped[k]].shape)} vs {tuple(target[k].shape)}" for k in matched
                   if tuple(source[mapped[k]].shape) != tuple(target[k].shape)]
    if other_shape:
        raise ValueError(f"--init {path}: {len(other_shape)} tensors have other shapes than in {model_name!r} "
                         f"(another configuration? compare --model-overrides with its config {ckpt['config']}), "
                         f"e.g. {'; '.join(other_shape[:3])}")
    model.load_state_dict({k: source[mapped[k]] for k in matched}, strict=False)
    left = [k for k in target if k not in mapped]
    unused = [k for k in source if k not in {mapped[m] for m in matched}]
    return (f"initialised {len(matched)} of {len(target)} tensors of {model_name} from {path} ({ckpt['model_name']})"
            + (f"; left at their initialisation: {_prefixes(left)}" if left else "")
            + (f"; not used from {path}: {_prefixes(unused)}" if unused else ""))


def build_train_model(cfg: TrainConfig):
    """``build_model(cfg.model, **cfg.model_overrides)``; ``ValueError`` for an unknown setting."""
    try:
        return build_model(cfg.model, **cfg.model_overrides)
    except TypeError as e:
        raise ValueError(f"--model-overrides: {e}") from None


def _truncate_metrics(path: str, step: int) -> None:
    """Drop log lines past ``step`` (written by a run killed after its last checkpoint) and lines that
    do not parse (torn by a kill while appending them; with a warning); rewritten atomically."""
    from .data.io import write_text

    if not os.path.isfile(path):
        return
    keep, torn = [], []
    with open(path, encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                at = json.loads(line)["step"]
                ok = isinstance(at, int)
            except (ValueError, KeyError, TypeError, IndexError):
                ok = False
            if not ok:
                torn.append(number)
            elif at <= step:
                keep.append(line if line.endswith("\n") else line + "\n")
    if torn:
        warnings.warn(f"{path}: skipped {len(torn)} line(s) that do not parse as a log record (line "
                      f"{', '.join(map(str, torn[:3]))}{', ...' if len(torn) > 3 else ''}; torn by a kill while written?)")
    write_text(path, "".join(keep))


def _after_newest_event_file(tb_dir: str, limit_s: float = 2.0) -> None:
    """Wait (at most ``limit_s``) until the clock's second is past the newest TensorBoard event
    file's in ``tb_dir``. Readers take the files in name order, ``events.out.tfevents.<second>.
    <host>.<pid>.<counter>``: a resumed run's file written in the killed run's second could sort
    before it (counter 10 before 9), and then the killed run's points, read last, would not be
    hidden by the resumed run's ``purge_step``."""
    import re

    try:
        names = os.listdir(tb_dir)
    except OSError:
        return
    stamps = [int(m.group(1)) for n in names if (m := re.match(r"events\.out\.tfevents\.(\d+)\.", n))]
    if not stamps:
        return
    deadline = time.time() + limit_s
    while int(time.time()) <= max(stamps) and time.time() < deadline:
        time.sleep(0.05)


class _Logger:
    """``metrics.jsonl`` and TensorBoard. ``purge_step``: a resumed run's first step; TensorBoard hides
    the killed run's points from it on (they are logged again)."""

    def __init__(self, out: str, enabled: bool, purge_step: Optional[int] = None):
        self.enabled = enabled
        self.path = os.path.join(out, "metrics.jsonl")
        self.tb = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                tb_dir = os.path.join(out, "tensorboard")
                if purge_step is not None:
                    _after_newest_event_file(tb_dir)
                self.tb = SummaryWriter(tb_dir, purge_step=purge_step)
            except Exception:  # tensorboard is optional
                self.tb = None

    def scalars(self, step: int, values: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps({"step": step, **values}) + "\n")
        if self.tb is not None:
            for k, v in values.items():
                if v is not None:
                    self.tb.add_scalar(k, v, step)

    def depth_images(self, step: int, pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> None:
        if not self.enabled or self.tb is None:
            return
        pred, gt, m = pred[0].detach().float().cpu(), gt[0].float().cpu(), mask[0].cpu() > 0.5  # [1, H, W]
        lo, hi = (gt[m].min(), gt[m].max()) if m.any() else (pred.min(), pred.max())
        norm = lambda x: ((x - lo) / (hi - lo + 1e-6)).clamp(0, 1)  # noqa: E731  (the GT's range, both images)
        self.tb.add_image("depth/pred", norm(pred), step)
        self.tb.add_image("depth/gt", norm(gt), step)

    def close(self):
        if self.tb is not None:
            self.tb.close()


def _nonfinite(state: dict) -> list[str]:
    """Names of the floating-point tensors of ``state`` holding NaN or inf."""
    return [k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())]


def _ranks_with(flag: bool, d: Dist) -> int:
    """How many ranks have ``flag`` (all-reduced, so every rank decides alike)."""
    if d.world == 1:
        return int(flag)
    t = torch.tensor([float(flag)], device=d.device)
    dist.all_reduce(t)
    return int(round(t.item()))


@dataclass
class _Run:
    """What one training run holds between its steps (set up by :func:`_set_up`)."""

    cfg: TrainConfig
    out: str
    d: Dist
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: object
    dataset: object
    identity: dict
    step: int = 0  # steps done
    skipped: int = 0  # steps whose update was skipped (non-finite gradients), over the whole run
    saved_step: int = 0  # the step last.pt holds (0: none)
    resumed: bool = False
    graphs: bool = False  # the step may be replayed from CUDA graphs (costformer.training_step)
    stepper: Optional[TrainingStep] = None

    @property
    def last_path(self) -> str:
        return os.path.join(self.out, "last.pt")

    def kept(self) -> str:
        return (f"{self.last_path} keeps the last good checkpoint (step {self.saved_step})" if self.saved_step
                else f"no checkpoint had been written ({self.last_path})")

    def save(self, at: int, rng: list, state: Optional[dict] = None, skipped_then: Optional[int] = None) -> None:
        """Write ``last.pt`` at step ``at`` (rank 0), refusing non-finite weights on every rank alike."""
        state = self.model.state_dict() if state is None else state
        bad = _nonfinite(state)  # every rank alike: DDP keeps the weights equal
        if bad:
            raise NonFiniteWeightsError(f"step {at}: {len(bad)} tensor(s) of the model are not finite (e.g. {bad[0]}), "
                                        f"so no checkpoint is written: {self.kept()}")
        if self.d.main:
            save_checkpoint(self.last_path, state, self.cfg.model, self.cfg.model_overrides,
                            optimizer=self.opt.state_dict(), scheduler=self.sched.state_dict(), step=at, rng=rng,
                            skipped_steps=self.skipped if skipped_then is None else skipped_then,
                            train_config=asdict(self.cfg), dataset=self.identity)


def _check_batch_fits(cfg: TrainConfig, d: Dist, n: int) -> None:
    if n == 0:
        raise ValueError(f"the training set at {cfg.data!r} is empty")
    if cfg.batch_size * d.world > n:
        per = f"--batch-size {cfg.batch_size} x {d.world} processes = {cfg.batch_size * d.world}" if d.world > 1 \
            else f"--batch-size {cfg.batch_size}"
        fix = f"give a --batch-size of at most {n // d.world}" if n >= d.world else "use fewer processes"
        raise ValueError(f"{per} samples a step, but the training set at {cfg.data!r} has only {n}: every "
                         f"batch would repeat samples; {fix}")


def _set_up(cfg: TrainConfig, out: str, resume: bool, overwrite: bool, device: Optional[str]) -> _Run:
    """Set-up: check the settings, build the model, optimiser and data, resume or start afresh (a
    previous run's files deleted only after every check has passed)."""
    cfg = replace(cfg)  # a copy: the stored run config gets the --init it was started from
    cfg.validate()
    cfg = cfg.normalised()
    if resume and overwrite:
        raise ValueError("--resume continues the run in --out, --overwrite deletes it: give one of them")
    if resume and cfg.init:
        raise ValueError("--init starts a new run from given weights, --resume continues the run in --out "
                         "(which keeps the --init it was started with): give one of them")
    d = init_distributed(device)
    autotune_convolutions(d.device)  # cuDNN times its algorithms per shape once, as bench_e2e's training rows run
    last_path = os.path.join(out, "last.pt")
    seed_everything(cfg.seed + d.rank)
    model = build_train_model(cfg).to(d.device)
    graphs = cfg.cuda_graphs and graphs_possible(d.device, d.world)
    opt, sched = make_optimizer(model, cfg, capturable=graphs)
    ckpt = _load_training_checkpoint(last_path, cfg, d.world) if resume and os.path.isfile(last_path) else None
    if cfg.data != "synthetic":
        cfg.data = os.path.abspath(cfg.data)  # the run config names the data wherever the run is resumed
    # a previous run's files, to delete before starting afresh; a resumed run's leftover temporary files
    stale = run_files(out) if ckpt is None else temp_files(out)
    if stale and ckpt is None and not resume and not overwrite:
        _refuse_previous_run(out, stale)
    if cfg.init and ckpt is None:  # (a resumed run has its weights in last.pt)
        report = init_weights(model, cfg.model, cfg.init)
        cfg.init = os.path.abspath(cfg.init)  # the run config names the file wherever the run is resumed
        if d.main:
            print(report, flush=True)
    with warnings.catch_warnings():
        if not d.main:
            warnings.simplefilter("ignore")  # a warning about the data once, from rank 0
        dataset = build_dataset(cfg, d.main)
    _check_batch_fits(cfg, d, len(dataset))
    identity = dataset_identity(dataset)
    if ckpt is not None and isinstance(ckpt.get("dataset"), dict):  # (checkpoints from before have none)
        check_dataset(ckpt["dataset"], identity, cfg.data, last_path)
    os.makedirs(out, exist_ok=True)
    if stale and d.main:  # --overwrite, --resume of a run killed before its first checkpoint, temporary files
        for f in stale:
            os.remove(f)
        names = ", ".join(os.path.relpath(f, out) for f in stale)
        print(f"deleted the previous run's {names} in {out}" if ckpt is None else
              f"deleted {names} in {out} (temporary files of a write that was killed)", flush=True)
    if d.world > 1:
        dist.barrier()  # nobody logs before the old files are gone
    run = _Run(cfg, out, d, model, opt, sched, dataset, identity, graphs=graphs)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        set_capturable(opt, graphs)  # (the saved state has the flag of the run that wrote it)
        sched.load_state_dict(ckpt["scheduler"])
        run.step = run.saved_step = int(ckpt["step"])
        run.skipped = int(ckpt.get("skipped_steps", 0))
        run.resumed = True
        saved_world = len(ckpt["rng"])
        if d.rank < saved_world:
            set_rng_state(ckpt["rng"][d.rank])
        else:  # a rank the killed run did not have: its own stream, not one that step 0 drew already
            seed_everything(cfg.seed + d.rank + 7919 * run.step)
        if d.main:
            _truncate_metrics(os.path.join(out, "metrics.jsonl"), run.step)
            moved = f" (written by {saved_world} process(es), continued on {d.world}: the same global batches; " \
                    f"batch norm sees {cfg.batch_size} per process)" if saved_world != d.world else ""
            print(f"resumed from {last_path} at step {run.step}{moved}", flush=True)
    elif resume and d.main:
        print(f"--resume: no checkpoint at {last_path}; starting from step 0", flush=True)
    return run


def _data_loader(run: _Run):
    """The batches of the steps left, in the run's deterministic order (a pure function of seed and step)."""
    cfg, d = run.cfg, run.d
    return torch.utils.data.DataLoader(
        run.dataset,
        batch_sampler=StepBatches(len(run.dataset), cfg.batch_size, d.world, d.rank, cfg.seed, run.step, cfg.steps),
        collate_fn=collate,
        num_workers=cfg.workers,
        pin_memory=d.device.type == "cuda",
        generator=torch.Generator().manual_seed(cfg.seed),  # the iterator's seed draw must not touch the global RNG
    )


def _check_loss(run: _Run, k: int, loss, terms) -> None:
    """Stop on a non-finite loss on any rank, before the update: op by op before the backward pass
    too (a NaN there can crash grid_sample's CPU backward), after the replay of a graphed step
    (:mod:`costformer.training_step`); there is nothing to update with."""
    bad = _ranks_with(not bool(torch.isfinite(loss.detach()).all()), run.d)
    if bad:
        where = f" on {bad} of {run.d.world} ranks" if run.d.world > 1 else ""
        values = ", ".join(f"{n} {v.detach().item():.4g}" for n, v in [("loss", loss), *terms.items()])
        raise NonFiniteLossError(f"step {k}: the loss is not finite{where} ({values}); stopped before its "
                                 f"backward pass and update: {run.kept()}. A diverging run? Try a lower --lr")


def _reduced_stats(run: _Run, loss, terms, grad_norm) -> tuple[float, dict, bool]:
    """One all-reduce: the loss and its terms (averaged over the ranks) and whether any rank's
    gradients are not finite."""
    stats = torch.stack([loss.detach().float().reshape(()), *(v.detach().float().reshape(()) for v in terms.values()),
                         (~torch.isfinite(grad_norm.detach())).float().reshape(()).to(loss.device)])
    if run.d.world > 1:
        dist.all_reduce(stats)
    stats = stats.cpu()
    return float(stats[0]) / run.d.world, {n: float(v) / run.d.world for n, v in zip(terms, stats[1:-1])}, bool(stats[-1] > 0)


def _update(run: _Run, k: int, skip: bool, in_a_row: int, grad_norm, loss_value: float) -> int:
    """The optimiser and scheduler steps of step ``k``, or a skipped update (non-finite gradients:
    the weights and Adam's moments stay, the step and the schedule move on); returns the skips in a row."""
    if not skip:
        run.stepper.update()
        run.sched.step()
        return 0
    run.skipped += 1
    in_a_row += 1
    run.stepper.skip()
    if in_a_row >= MAX_SKIPPED_IN_A_ROW:
        raise NonFiniteGradientError(
            f"steps {k - in_a_row + 1}-{k}: the gradients were not finite {in_a_row} times in a row (with "
            f"a finite loss), each update skipped; stopped: {run.kept()}")
    if run.d.main:
        warnings.warn(f"step {k}: the gradients are not finite (norm {float(grad_norm)}) with a finite loss "
                      f"{loss_value:.4g}: update skipped, weights unchanged ({run.skipped} skipped so far)")
    with warnings.catch_warnings():  # (the step before any optimizer.step() is a skipped one)
        warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler\.step\(\)`")
        run.sched.step()
    return in_a_row


def train(cfg: TrainConfig, out: str, resume: bool = False, device: Optional[str] = None, progress: bool = True,
          overwrite: bool = False) -> dict:
    """Run (or continue) training; returns ``{"step", "loss", "skipped"}`` of the last step.

    ``resume``: continue ``out/last.pt`` (same settings and data, see :func:`check_resume`). Otherwise
    a folder holding a previous run is refused unless ``overwrite``, which deletes that run's files
    first. Every check runs before anything in ``out`` is changed. Non-finite numbers and Ctrl-C:
    see the module doc. The steps: :func:`_set_up`, :func:`_data_loader`, then per batch the
    forward and loss (:func:`_check_loss`), backward, :func:`_reduced_stats`, :func:`_update`, the
    log and the checkpoint."""
    started = time.time()
    run = _set_up(cfg, out, resume, overwrite, device)
    cfg, d, model = run.cfg, run.d, run.model
    net = model
    if d.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[d.local_rank] if d.device.type == "cuda" else None)
    loader = _data_loader(run)
    log = _Logger(out, d.main, purge_step=run.step + 1 if run.resumed else None)
    bar = None
    if progress and d.main:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=run.step, desc=cfg.model, dynamic_ncols=True, file=sys.stderr)
    autocast = torch.autocast(device_type=d.device.type, dtype=torch.bfloat16, enabled=cfg.bf16)
    first = True

    def forward_loss(batch):
        nonlocal first
        with autocast, (record_windows(model) if first and d.main else contextlib.nullcontext()) as windows:
            outputs = net(batch["images"], batch["intrinsics"], batch["extrinsics"], batch["depth_min"], batch["depth_max"])
        if first and d.main:
            message = unshifted_warning(windows)
            if message:
                print("warning: " + message, flush=True)
        first = False
        outputs = float_outputs(outputs)
        loss, terms = model.loss(outputs, batch["depth"], batch["mask"] > 0.5)
        return outputs, loss, terms

    step_k = [run.step + 1]
    run.stepper = TrainingStep(model, run.opt, forward_loss, lambda loss, terms: _check_loss(run, step_k[0], loss, terms),
                               cfg.grad_clip, cuda_graphs=run.graphs)
    if d.main:
        print(f"training step: {'CUDA graphs (from the second step)' if run.graphs else 'op by op'}, "
              f"{'bf16 autocast' if cfg.bf16 else 'fp32'}, on {d.device}"
              + (", cuDNN autotuning" if torch.backends.cudnn.benchmark and d.device.type == "cuda" else "")
              + ("" if run.graphs or d.device.type != "cuda" else
                 " (graphs off: " + ("--no-cuda-graphs" if not cfg.cuda_graphs else
                                      "several processes" if d.world > 1 else "COSTFORMER_CUDA_GRAPHS=0") + ")"),
              flush=True)
    model.train()
    last = {"step": run.step, "loss": None, "skipped": run.skipped}  # loss None: no step left to run
    t0, seen = time.time(), 0
    step_end = t0
    data_wait, logged_at = 0.0, run.step  # seconds waiting for batches since the last log, and its step
    in_a_row = 0  # skipped steps in a row
    buffer_keys = {k for k, _ in model.named_buffers()} & set(model.state_dict())
    done = None  # one process: the step last completed, its RNG states and batch-norm statistics
    updating = False  # between an update's start and its step's end (logs, checkpoint): no state to save
    try:
        for batch in loader:
            k = run.step + 1  # the step being run, 1-based as in the logs and checkpoints
            data_wait += time.time() - step_end  # since the last step ended: the loader's share of the time
            batch = _to(batch, d.device)
            if cfg.augment:
                batch["images"] = photometric_augment(batch["images"], augment_seed(cfg.seed, k, d.rank))
            step_k[0] = k
            outputs, loss, terms, grad_norm = run.stepper.grads(batch)
            loss_value, term_values, skip = _reduced_stats(run, loss, terms, grad_norm)
            lr = run.opt.param_groups[0]["lr"]  # the rate of this step's update (sched.step() sets the next step's)
            updating = True
            in_a_row = _update(run, k, skip, in_a_row, grad_norm, loss_value)
            run.step += 1
            seen += cfg.batch_size * d.world
            last = {"step": run.step, "loss": loss_value, "skipped": run.skipped}
            if run.step % cfg.log_every == 0 or run.step == cfg.steps:
                rate = seen / max(time.time() - t0, 1e-9)
                norm = float(grad_norm)
                data_s = data_wait / max(run.step - logged_at, 1)
                data_wait, logged_at = 0.0, run.step
                log.scalars(run.step, {"loss": loss_value, "lr": lr, "grad_norm": norm if math.isfinite(norm) else None,
                                       "skipped_steps": run.skipped, "samples_per_s": rate, "data_s_per_step": data_s,
                                       **{f"loss/{n}": v for n, v in term_values.items()}})
                log.depth_images(run.step, outputs["depth"], batch["depth"], batch["mask"])
            if bar is not None:
                bar.set_postfix(loss=f"{loss_value:.3f}", samples_s=f"{seen / max(time.time() - t0, 1e-9):.1f}")
                bar.update(1)
            if run.step % cfg.checkpoint_every == 0 or run.step == cfg.steps:
                run.save(run.step, _gather_rng(d))
                run.saved_step = run.step
            if d.world == 1:  # what a final checkpoint needs if Ctrl-C comes before the next update
                done = {"step": run.step, "rng": rng_state(), "skipped": run.skipped,
                        "buffers": {n: v.detach().clone() for n, v in model.state_dict().items() if n in buffer_keys}}
            del outputs, loss, terms, batch
            updating = False
            now = time.time()
            last_step_s, step_end = now - step_end, now
            if cfg.time_limit and run.step < cfg.steps and _out_of_time(d, now - started + 2 * last_step_s, cfg.time_limit):
                if run.saved_step != run.step:
                    run.save(run.step, _gather_rng(d))
                    run.saved_step = run.step
                last["time_limit"] = True
                if d.main:
                    print(f"time limit: {cfg.time_limit:g} s would pass before step {run.step + 1} ends; stopped at "
                          f"step {run.step} of {cfg.steps} with a checkpoint ({run.last_path}); --resume continues",
                          flush=True)
                break
    except KeyboardInterrupt:
        if d.main:
            _final_checkpoint(done, updating, d, run.saved_step, run.last_path, model, run.save)
        raise
    finally:
        if bar is not None:
            bar.close()
        log.close()
    if d.world > 1:
        dist.barrier()
    return last


def _out_of_time(d: Dist, expected_s: float, limit_s: float) -> bool:
    """Whether the next step would end past ``limit_s`` (``expected_s``: the time spent so far plus
    twice the last step's); every rank takes the slowest rank's answer."""
    late = expected_s > limit_s
    if d.world > 1:
        flag = torch.tensor([float(late)], device=d.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        late = bool(flag.item() > 0)
    return late


def _final_checkpoint(done, updating, d: Dist, saved_step: int, path: str, model, save) -> None:
    """On Ctrl-C: write the last completed step when that is safe (module doc); say what ``path`` holds."""
    where = f"{path} is at step {saved_step}" if saved_step else f"no checkpoint was written ({path})"
    if d.world > 1:
        print(f"interrupted: no final checkpoint under torchrun; {where}", file=sys.stderr, flush=True)
    elif updating:
        print(f"interrupted during an update, a log or a checkpoint write: no final checkpoint; {where}",
              file=sys.stderr, flush=True)
    elif done is None or done["step"] <= saved_step:
        print(f"interrupted: {where}, the last completed step", file=sys.stderr, flush=True)
    else:
        state = {**model.state_dict(), **done["buffers"]}  # the statistics before the interrupted forward
        try:
            save(done["step"], [done["rng"]], state, done["skipped"])
        except NonFiniteWeightsError as e:
            print(f"interrupted: {e}", file=sys.stderr, flush=True)
            return
        print(f"interrupted: wrote {path} at step {done['step']}, the last completed step (--resume continues it)",
              file=sys.stderr, flush=True)


# ---------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    c = TrainConfig()
    p.add_argument("--out", default="runs/train", help="run folder: checkpoints (last.pt), metrics.jsonl, tensorboard/ (default runs/train)")
    p.add_argument("--model", default=c.model, help=f"model name for build_model (default {c.model})")
    p.add_argument("--model-overrides", default="{}", help="JSON dict of build_model settings, e.g. '{\"rdact_layers\": 2}'")
    p.add_argument("--data", default=c.data, help="'synthetic' (default: scenes rendered into --cache) or a dataset folder")
    p.add_argument("--format", default=c.format, choices=FORMATS,
                   help="layout of --data: eval (scene/{images,cams,pair.txt} + depths/), dtu (DTU training, fixed "
                        "640x512 images), blendedmvs")
    p.add_argument("--split", default=c.split, metavar="SPLIT",
                   help="--format dtu: train (default: the 79 training scans of the standard split), val (its 18 "
                        "validation scans), eval (the 22 evaluation scans), all (every Rectified/scan*_train) or "
                        "scan numbers, e.g. 2,6,7; --format blendedmvs: train (default: training_list.txt at --data; "
                        "every scene, with a warning, without it), val (validation_list.txt), all, or scene ids "
                        "(PIDs) separated by commas. Part of the run config (--resume compares it)")
    p.add_argument("--convention", default=c.convention, choices=CONVENTIONS,
                   help="cam.txt depth-line convention of eval-layout data: mvsnet (MIN INTERVAL) or min_max "
                        "(MIN MAX) for a 2-field depth line (default mvsnet)")
    p.add_argument("--interval-scale", type=float, default=None, metavar="S",
                   help="multiplies the interval of MIN INTERVAL cam lines, and so the depth range: default 1.06 for "
                        "--format dtu (the MVSNet family's 425-931 mm; 1 ends at 902.5 mm, short of DTU's ground "
                        "truth), 1 for --format eval; not for synthetic or BlendedMVS data. Part of the run config")
    p.add_argument("--scenes", type=int, default=c.scenes, help=f"synthetic scenes to render (default {c.scenes})")
    p.add_argument("--scene-seed", type=int, default=c.scene_seed, help="seed of the synthetic training scenes, "
                   f"independent of --seed so runs of several seeds share their data (default {c.scene_seed})")
    p.add_argument("--scene-views", type=int, default=c.scene_views, help=f"cameras per synthetic scene (default {c.scene_views})")
    p.add_argument("--rig", default=c.rig, choices=["random", "fixed"],
                   help="cameras of the synthetic scenes: 'random' (distance, elevation, field of view, arc, roll "
                        "drawn per scene, so depth cannot be read off the pixel position) or 'fixed' (one rig for "
                        f"all, the runs before this option; default {c.rig})")
    p.add_argument("--cache", default=c.cache, help="folder for rendered synthetic scenes (default ~/.cache/costformer/synthetic)")
    p.add_argument("--views", type=int, default=c.views, help=f"views per sample, reference included (default {c.views})")
    p.add_argument("--width", type=int, help=f"training image width, multiple of 8 (default {c.width}); images are "
                   "resized to it, except with --format dtu, whose size is fixed (640x512: giving another is an error)")
    p.add_argument("--height", type=int, help=f"training image height, multiple of 8 (default {c.height}; see --width)")
    p.add_argument("--batch-size", type=int, default=c.batch_size, help=f"samples per process and step (default {c.batch_size})")
    p.add_argument("--steps", type=int, default=c.steps, help=f"optimiser steps in all (default {c.steps})")
    p.add_argument("--lr", type=float, default=c.lr, help=f"Adam learning rate (default {c.lr}); halved at 10/16, 12/16, 14/16 of the steps")
    p.add_argument("--grad-clip", type=float, default=c.grad_clip, help=f"gradient-norm clip, 0 = off (default {c.grad_clip})")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast (geometry stays fp32)")
    p.add_argument("--augment", action="store_true", help="photometric augmentation of every view on the device "
                   "(exposure, white balance, vignetting, defocus, sensor noise, response curve; costformer.data.augment)")
    p.add_argument("--cuda-graphs", action=argparse.BooleanOptionalAction, default=c.cuda_graphs,
                   help="on a CUDA device with one process, replay each step from CUDA graphs from the second step "
                        "(default on: 1.7x PatchmatchNet's op-by-op step and 2.9x CostFormer-PatchmatchNet's, measured on "
                        "an H100; costformer.training_step; a capture that fails falls back to op by op with a warning)")
    p.add_argument("--seed", type=int, default=c.seed, help=f"seed of data order and initialisation; --scene-seed picks the scenes (default {c.seed})")
    p.add_argument("--checkpoint-every", type=int, default=c.checkpoint_every, help=f"steps between checkpoints (default {c.checkpoint_every})")
    p.add_argument("--log-every", type=int, default=c.log_every, help=f"steps between log lines (default {c.log_every})")
    p.add_argument("--workers", type=int, default=c.workers, help="data-loading worker processes (default 0)")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda when available); under torchrun "
                   "each process takes cuda:LOCAL_RANK")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help="continue the run in --out from its last.pt: every setting must be the one it was started "
                            f"with, --steps included, except {', '.join('--' + k.replace('_', '-') for k in RESUME_MAY_CHANGE)}; "
                            "the data too (the same folder, --data compared as an absolute path, with the same samples)")
    again.add_argument("--overwrite", action="store_true",
                       help="start afresh in an --out that holds a previous run, deleting its last.pt, metrics.jsonl, "
                            "TensorBoard events and temporary files of a killed write (without --resume or --overwrite "
                            "such a folder is refused)")
    p.add_argument("--init", default="", metavar="PATH",
                   help="fine-tune: start from the model weights of PATH, a weights file (e.g. costformer/weights/*.pt) "
                        "or training checkpoint of this package (its optimiser and step are not used); a backbone's "
                        "weights initialise that backbone inside its costformer-* build (RDACT and RRT keep their "
                        "identity initialisation). Not with --resume")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--time-limit", type=float, default=0.0, metavar="SECONDS",
                   help="stop, with a checkpoint, before a step would end more than SECONDS after the start (set-up "
                        "included; 0: no limit): a run in pieces of a fixed length, each continued with --resume")


def config_from_args(args) -> TrainConfig:
    from .data.dtu import IMAGE_SIZE as DTU_SIZE

    try:
        overrides = json.loads(args.model_overrides)
    except json.JSONDecodeError as e:
        raise ValueError(f"--model-overrides is not valid JSON: {e}") from None
    c = TrainConfig()
    width, height = (c.width, c.height) if args.data == "synthetic" or args.format != "dtu" else DTU_SIZE
    return TrainConfig(
        model=args.model, model_overrides=overrides, data=args.data, format=args.format, split=args.split,
        convention=args.convention, interval_scale=args.interval_scale,
        scenes=args.scenes, scene_seed=args.scene_seed, scene_views=args.scene_views, rig=args.rig, views=args.views,
        width=width if args.width is None else args.width, height=height if args.height is None else args.height,
        batch_size=args.batch_size, steps=args.steps, lr=args.lr, grad_clip=args.grad_clip, bf16=args.bf16,
        seed=args.seed, checkpoint_every=args.checkpoint_every, log_every=args.log_every, workers=args.workers,
        cache=args.cache, init=args.init, time_limit=args.time_limit, augment=args.augment,
        cuda_graphs=args.cuda_graphs,
    )


def run(args) -> int:
    cfg = config_from_args(args)
    result = train(cfg, args.out, resume=args.resume, device=args.device, progress=not args.no_progress,
                   overwrite=args.overwrite)
    if int(os.environ.get("RANK", "0")) == 0:
        if result["loss"] is None:
            print(f"nothing to do: {args.out} is at step {result['step']} of {cfg.steps}")
        elif result.get("time_limit"):
            print(f"step {result['step']} of {cfg.steps}: loss {result['loss']:.4f}; checkpoint "
                  f"{os.path.join(args.out, 'last.pt')} (time limit; --resume continues)")
        else:
            skipped = f" ({result['skipped']} step(s) skipped: non-finite gradients)" if result.get("skipped") else ""
            print(f"step {result['step']}: loss {result['loss']:.4f}; checkpoint {os.path.join(args.out, 'last.pt')}{skipped}")
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0
