"""``costformer infer``: a scene folder and a model in, per-view depth and confidence maps out.

Writes ``OUT/depth/%08d.pfm`` and ``OUT/confidence/%08d.pfm`` at the network's output resolution
(any padding cropped away; ``costformer fuse`` scales the cameras to that size), plus colour-mapped
``OUT/depth_png/%08d.png`` (turbo, the sample's depth range; black = no depth) and
``OUT/confidence_png/%08d.png``. ``OUT`` defaults to the scene folder itself, so ``costformer fuse SCENE``
finds the maps. Given a folder of scenes, each scene's maps go to ``OUT/<scene name>/`` (by default
each scene's own folder). The model: ``--checkpoint`` (see :mod:`costformer.checkpoint`) or ``--model NAME``
(randomly initialised — for testing the pipeline).
"""
from __future__ import annotations

import argparse
import gc
import os
import time

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..data.io import progress as progress_bar
from ..data.io import write_image
from ..data.pfm import write_pfm
from ..data.scene_dataset import MVSSceneDataset

_TURBO = getattr(cv2, "COLORMAP_TURBO", cv2.COLORMAP_JET)
SMALLEST_FALLBACK_SCALE = 0.25  # the memory fallback shrinks the images at most to this (sides)


class DoesNotFit(RuntimeError):
    """A view's forward runs out of device memory even on the smallest fallback."""


# What libraries say when the caching allocator gives them no more memory (cuDNN's and cuBLAS's own
# workspaces come through it, and they raise RuntimeError rather than torch.OutOfMemoryError).
_ALLOCATION_FAILED = ("out of memory", "CUDNN_STATUS_ALLOC_FAILED", "CUBLAS_STATUS_ALLOC_FAILED")


def out_of_memory(e: BaseException) -> bool:
    """Whether ``e`` says that a device allocation failed."""
    return isinstance(e, torch.OutOfMemoryError) or (
        isinstance(e, RuntimeError) and any(m in str(e) for m in _ALLOCATION_FAILED))


class MemoryFallback:
    """One forward that fits the device: on ``torch.OutOfMemoryError`` the model is run again,
    each step said once (a warning) and kept for the samples after it:

    1. without the CUDA graphs (their private pools go);
    2. in bf16 autocast (when not already);
    3. on images shrunk by 1/√2 in each side, down to :data:`SMALLEST_FALLBACK_SCALE` (intrinsics
       scaled; the maps come back at the input size: depth bilinear, confidence nearest).

    After the last step a :class:`DoesNotFit` names the view, its size and the options that
    reduce the memory. Never an out-of-memory traceback."""

    def __init__(self, model, device, bf16: bool = False):
        self.model, self.device, self.bf16, self.scale = model, torch.device(device), bf16, 1.0

    def _autocast(self):
        return torch.autocast(self.device.type, torch.bfloat16, enabled=self.bf16)

    def _run(self, images, intrinsics, *rest):
        if self.scale == 1.0:
            with self._autocast():
                return self.model(images, intrinsics, *rest)
        b, n, _, h, w = images.shape
        sh, sw = max(8, round(h * self.scale)), max(8, round(w * self.scale))
        small = F.interpolate(images.flatten(0, 1), size=(sh, sw), mode="bilinear", align_corners=False,
                              antialias=True).view(b, n, 3, sh, sw)
        k = intrinsics.clone()
        k[..., 0, :] *= sw / w
        k[..., 1, :] *= sh / h
        with self._autocast():
            out = dict(self.model(small, k, *rest))
        out["depth"] = F.interpolate(out["depth"].float(), size=(h, w), mode="bilinear", align_corners=False)
        if out.get("confidence") is not None:
            conf = out["confidence"].float()
            conf = conf if conf.dim() == 4 else conf.unsqueeze(1)
            out["confidence"] = F.interpolate(conf, size=(h, w), mode="nearest")
        return out

    def _next_step(self) -> str | None:
        from ..models.graphed import GraphedInference

        if isinstance(self.model, GraphedInference):
            self.model.release()
            self.model = self.model.fn
            return "running op by op (no CUDA graphs)"
        if not self.bf16 and self.device.type == "cuda":
            self.bf16 = True
            return "running in bf16 autocast"
        if self.scale / 2**0.5 >= SMALLEST_FALLBACK_SCALE - 1e-6:
            self.scale /= 2**0.5
            return f"running on images shrunk to {self.scale:.2f} of their sides (maps resized back)"
        return None

    def __call__(self, *args, where: str = ""):
        while True:
            try:
                return self._run(*args)
            except RuntimeError as e:  # (torch.OutOfMemoryError is one)
                if not out_of_memory(e):
                    raise
                first = str(e).splitlines()[0] if str(e) else "out of memory"
            if self.device.type == "cuda":  # the failed forward's tensors (cycles through its frames too) go back
                gc.collect()
                torch.cuda.empty_cache()
            step = self._next_step()
            if step is None:
                _, n, _, h, w = args[0].shape
                raise DoesNotFit(f"{where}: {w}x{h} with {n} views does not fit in {self.device}'s memory even in "
                                 f"bf16 on images shrunk to {self.scale:.2f} ({first}); give fewer --num-views, a "
                                 f"smaller --max-size, or a device with more memory")
            import warnings

            warnings.warn(f"infer: {where} ran out of device memory ({first[:120]}); {step} from here on",
                          stacklevel=2)


def colorize_depth(depth: np.ndarray, dmin: float, dmax: float) -> np.ndarray:
    """``[H, W]`` depth → ``[H, W, 3]`` uint8 RGB (near = blue … far = red, invalid = black)."""
    t = np.clip((depth - dmin) / max(dmax - dmin, 1e-12), 0, 1)
    bgr = cv2.applyColorMap(np.rint(t * 255).astype(np.uint8), _TURBO)
    bgr[~(depth > 0)] = 0
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def colorize_confidence(conf: np.ndarray) -> np.ndarray:
    bgr = cv2.applyColorMap(np.rint(np.clip(conf, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _crop_valid(t: torch.Tensor, valid_hw, in_hw) -> torch.Tensor:
    """Crop a ``[1, h, w]`` output to the share of the input that held image content."""
    h, w = t.shape[-2:]
    vh = int(round(int(valid_hw[0]) * h / in_hw[0]))
    vw = int(round(int(valid_hw[1]) * w / in_hw[1]))
    return t[..., :vh, :vw]


@torch.no_grad()
def infer_scene(model, dataset, out_dir, device="cpu", progress=None, write_png: bool = True,
                fold_bn: bool = True, per_scene: bool | None = None, cuda_graphs: bool = True,
                seed: int | None = 0, bf16: bool = False) -> list[int]:
    """Run ``model`` over every sample of ``dataset`` (batch 1) and write the maps; returns the view ids.

    ``seed``: ``torch.manual_seed(seed)`` before each sample, so that a model that draws random
    hypotheses (PatchmatchNet's first iteration, as the official network does in eval mode too)
    gives each view the same maps in any order and on any run (None: the global generator as it is).

    ``fold_bn``: fold batch norm into the convolutions first (a copy; same outputs to rounding, faster).
    ``cuda_graphs``: on a CUDA device, replay each input size's forward from a CUDA graph
    (:class:`~costformer.models.graphed.GraphedInference`; the first sample of a size runs op by op).
    ``bf16``: bf16 autocast (about half the activation memory). A forward that runs out of device
    memory falls back as :class:`MemoryFallback` says (a warning per step), or stops with
    :class:`DoesNotFit`.
    Every sample's inputs are checked first (:func:`~costformer.data.sample.check_inputs`: a NaN
    pixel or camera entry, or images outside [0, 1], is a ``ValueError``); a view whose depth comes
    back with no finite pixel is warned about (it is written as 0, no depth).

    Maps go to ``out_dir/{depth,confidence}/%08d.pfm``; with ``per_scene`` each scene's go to
    ``out_dir/<scene name>/…`` instead, so that ``out_dir`` = a folder of scenes puts them in each
    scene's folder. ``per_scene=None``: when the dataset has several scenes (its ``scenes`` attribute,
    as :class:`~costformer.data.MVSSceneDataset` has); ``costformer infer`` decides from its
    argument (a folder of scenes, even of one, or a scene). Two samples that would write the same
    file are a ``ValueError`` (nothing is overwritten). The caller's ``model`` is left in the mode
    and on the device it came in."""
    from ..models.inference import fold_batchnorm

    restore = None  # the caller's module as it came: (training mode, device); stand-ins are not restored
    if isinstance(model, torch.nn.Module):
        first = next(iter(model.parameters()), None)
        restore = (model.training, first.device if first is not None else None)
    try:
        model = model.to(device).eval()
        run = fold_batchnorm(model) if fold_bn else model
        if cuda_graphs and torch.device(device).type == "cuda":
            from ..models.graphed import GraphedInference

            run = GraphedInference(run)
        return _infer_samples(MemoryFallback(run, device, bf16), dataset, out_dir, device, progress, write_png,
                              per_scene, seed)
    finally:  # a validation pass inside training must not leave the model in eval mode
        if restore is not None:
            model.train(restore[0])
            if restore[1] is not None:
                model.to(restore[1])


def _infer_samples(model, dataset, out_dir, device, progress, write_png, per_scene, seed) -> list[int]:
    """The loop of :func:`infer_scene` on a model already on ``device`` in eval mode."""
    import warnings

    from ..data.sample import check_inputs

    done = []
    if per_scene is None:
        per_scene = len(getattr(dataset, "scenes", ())) > 1
    written: dict[str, int] = {}
    indices = range(len(dataset))
    for i in (progress(indices) if progress else indices):
        s = dataset[i]
        names = ("images", "intrinsics", "extrinsics", "depth_min", "depth_max")
        ref = int(s["view_ids"][0]) if "view_ids" in s else i
        where = f"sample {i} (scene {s.get('scene', '?')!r}, view {ref})"
        view_dir = os.path.join(out_dir, s["scene"]) if per_scene else out_dir
        depth_path = os.path.join(view_dir, "depth", f"{ref:08d}.pfm")
        if depth_path in written:
            raise ValueError(f"infer: {where} would overwrite {depth_path}, written for sample {written[depth_path]}; "
                             f"give each scene its own output folder")
        written[depth_path] = i
        check_inputs(*(s[k] for k in names), where=where)
        args = [s[k].unsqueeze(0).to(device) for k in names]
        if seed is not None:
            torch.manual_seed(seed)
        out = model(*args, where=where) if isinstance(model, MemoryFallback) else model(*args)
        if not isinstance(out, dict) or "depth" not in out:
            raise TypeError("the model must return a dict with 'depth' [B, 1, H, W] (and 'confidence')")
        depth = out["depth"].float()[0]
        if depth.dim() == 2:
            depth = depth[None]
        conf = out.get("confidence")
        conf = torch.ones_like(depth) if conf is None else conf.float()[0].reshape(1, *conf.shape[-2:])
        if conf.shape[-2:] != depth.shape[-2:]:
            conf = F.interpolate(conf[None], size=depth.shape[-2:], mode="bilinear", align_corners=False)[0]
        in_hw = s["images"].shape[-2:]
        depth, conf = _crop_valid(depth, s["valid_hw"], in_hw), _crop_valid(conf, s["valid_hw"], in_hw)
        d = depth[0].cpu().numpy()
        c = conf[0].cpu().numpy()
        if not np.isfinite(d).any():
            warnings.warn(f"infer: view {ref}: the model returned no finite depth; written as 0 (no depth)", stacklevel=2)
        d = np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)  # 0 = no depth (the PFM convention here)
        c = np.where(np.isfinite(c), c, 0).astype(np.float32)
        write_pfm(depth_path, d)
        write_pfm(os.path.join(view_dir, "confidence", f"{ref:08d}.pfm"), c)
        if write_png:
            write_image(os.path.join(view_dir, "depth_png", f"{ref:08d}.png"),
                        colorize_depth(d, float(s["depth_min"]), float(s["depth_max"])))
            write_image(os.path.join(view_dir, "confidence_png", f"{ref:08d}.png"), colorize_confidence(c))
        done.append(ref)
    return done


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", help="scene folder in the evaluation layout: images/, cams/ (or --cams-dir), pair.txt; "
                   "or a folder of such scenes (each scene's maps then go to OUT/<scene name>/)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="costformer checkpoint (.pt) to load (see costformer.checkpoint)")
    from ..models.registry import MODEL_NAMES

    src.add_argument("--model", choices=MODEL_NAMES, metavar="NAME",
                     help=f"a randomly initialised network (pipeline testing): one of {', '.join(MODEL_NAMES)}")
    p.add_argument("--convention", required=True, choices=["mvsnet", "min_max"],
                   help="what a 2-field cam.txt depth line means: 'mvsnet' = MIN INTERVAL (DTU, BlendedMVS, synthetic), "
                   "'min_max' = MIN MAX (PatchmatchNet's cams_1 for ETH3D / Tanks & Temples)")
    p.add_argument("--interval-scale", type=float, default=1.0,
                   help="multiplies the interval of a MIN INTERVAL depth line, and so the depth range (default 1; "
                        "1.06 for MVSNet's DTU test cams, as the MVSNet family reads them: 425-931 mm)")
    p.add_argument("--out", help="output folder (default: the scene folder)")
    p.add_argument("--cams-dir", default="cams", help="camera folder inside the scene (default cams)")
    p.add_argument("--num-views", type=int, default=5, help="views per sample: reference + N-1 sources (default 5)")
    p.add_argument("--max-size", type=int, help="shrink images so the longer side is at most this many pixels")
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="resize images to exactly W x H first")
    p.add_argument("--multiple", type=int, default=1,
                   help="make the images' sides multiples of this before the network (default 1: as they are; every "
                        "model takes any size, PatchmatchNet resizing to multiples of 8 inside as the official network "
                        "does and returning maps at the image's size)")
    p.add_argument("--fit", choices=["resize", "pad"], default="resize",
                   help="how to reach --multiple: resize (intrinsics scaled) or pad right/bottom (default resize)")
    p.add_argument("--seed", type=int, default=0,
                   help="torch.manual_seed before each view (default 0): PatchmatchNet draws its first hypotheses at random")
    p.add_argument("--device", help="torch device (default cuda when available, else cpu)")
    p.add_argument("--no-png", action="store_true", help="skip the colour-mapped PNGs")
    p.add_argument("--no-cuda-graphs", action="store_true",
                   help="on a GPU, launch every op of every forward instead of replaying a CUDA graph per image size")
    p.add_argument("--bf16", action="store_true",
                   help="bf16 autocast: less memory and, on a GPU, faster (out of memory, infer falls back to it anyway, "
                        "then to shrunk images, and says so)")


def run(args) -> int:
    from ..checkpoint import load_model

    from ..devices import autotune_convolutions, parse_device

    device = str(parse_device(args.device))  # a bad --device fails before the model is loaded
    autotune_convolutions(device)
    if args.checkpoint:
        model = load_model(args.checkpoint, map_location="cpu")
    else:
        from .. import build_model

        model = build_model(args.model)
    ds = MVSSceneDataset(args.scene, args.convention, num_views=args.num_views, cams_dir=args.cams_dir,
                         size=args.size, max_size=args.max_size, multiple=args.multiple, fit=args.fit, load_depth=False,
                         interval_scale=args.interval_scale)
    out = args.out or args.scene
    per_scene = not os.path.isfile(os.path.join(args.scene, "pair.txt"))  # a folder of scenes, even of one
    t0 = time.time()
    views = infer_scene(model, ds, out, device, progress=lambda it: progress_bar(it, desc="infer", unit="view"),
                        write_png=not args.no_png, per_scene=per_scene, cuda_graphs=not args.no_cuda_graphs,
                        seed=args.seed, bf16=args.bf16)
    where = f"{os.path.join(out, '<scene>')} for {len(ds.scenes)} scene(s)" if per_scene else out
    print(f"wrote depth and confidence of {len(views)} views to {where} on {device} in {time.time() - t0:.1f} s")
    return 0
