"""Checkpoints: one self-describing file per trained model.

A checkpoint is a dict ``{"format": "costformer-checkpoint", "version": 1, "model_name": str,
"config": {build_model overrides}, "model": state_dict, ...extra}`` saved with ``torch.save`` to a
temporary name beside it (``.NAME.XXXX.tmp``), flushed and ``fsync``-ed, renamed over the name, and the
directory ``fsync``-ed: an interrupted save never leaves a truncated file under the name, and a
power loss after the save returned cannot undo it. (A process killed mid-save leaves its temporary
file behind; :func:`checkpoint_temp_files` finds them, ``costformer train`` removes those of its run.)
Loading uses ``torch.load(weights_only=True)``: only tensors and plain containers, no pickled code.
"""
from __future__ import annotations

import contextlib
import glob
import io
import os
import pickle
import re
import warnings

import torch

from .data.io import atomic_open

FORMAT = "costformer-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A file that is not a costformer checkpoint (or of an unsupported version)."""


def unwrap_model(model):
    """The module under ``torch.compile`` (``_orig_mod``) and DDP / DataParallel (``module``) wrappers."""
    from torch.nn.parallel import DataParallel, DistributedDataParallel

    while True:
        if isinstance(getattr(model, "_orig_mod", None), torch.nn.Module):
            model = model._orig_mod
        elif isinstance(model, (DistributedDataParallel, DataParallel)):
            model = model.module
        else:
            return model


def check_recipe(model, model_name: str, config: dict) -> None:
    """``ValueError`` unless ``build_model(model_name, **config)`` builds ``model`` again: the same
    tensors (names and shapes, built on the meta device) and the same backbone settings (its
    ``config``: a setting that changes no shape, such as CasMVSNet's ``ndepths``, would otherwise be
    lost without a trace)."""
    from . import build_model

    try:
        with torch.device("meta"):
            built = build_model(model_name, **config)
    except (TypeError, ValueError) as e:
        raise ValueError(f"save_checkpoint: the recipe {model_name!r} {config} does not build: {e}") from None
    mismatch = state_mismatch(built.state_dict(), model.state_dict())
    if any(mismatch):
        raise ValueError(f"save_checkpoint: the model is not what build_model({model_name!r}, **{config}) builds "
                         f"(tensors {_mismatch_text(*mismatch)}): give the name and settings it was built with")
    want = getattr(getattr(built, "backbone", built), "config", None)
    have = getattr(getattr(model, "backbone", model), "config", None)
    if isinstance(want, dict) and isinstance(have, dict) and want != have:
        diff = [f"{k}: recipe {want.get(k)!r}, model {have.get(k)!r}" for k in sorted(set(want) | set(have))
                if want.get(k) != have.get(k)]
        raise ValueError(f"save_checkpoint: build_model({model_name!r}, **{config}) builds other settings than the "
                         f"model's ({'; '.join(diff)}): give the settings it was built with")


def save_checkpoint(path, model, model_name: str, config: dict | None = None, **extra) -> None:
    """Write ``model``'s state dict with the ``build_model(model_name, **config)`` recipe, atomically.

    A module is unwrapped first (:func:`unwrap_model`) and must be what the recipe builds
    (:func:`check_recipe`); ``extra`` entries (epoch, optimizer state, metrics, ...) must be
    ``weights_only``-loadable. Both are checked before anything is written (``ValueError``), so a
    checkpoint that would not load back never replaces one that does."""
    reserved = {"format", "version", "model_name", "config", "model"} & set(extra)
    if reserved:
        raise ValueError(f"extra keys {sorted(reserved)} are reserved")
    config = dict(config or {})
    if isinstance(model, torch.nn.Module):
        model = unwrap_model(model)
        check_recipe(model, str(model_name), config)
    state = model.state_dict() if hasattr(model, "state_dict") else dict(model)
    payload = {"format": FORMAT, "version": VERSION, "model_name": str(model_name), "config": config,
               "model": state, **extra}
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    try:
        torch.load(io.BytesIO(buffer.getbuffer()), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise ValueError(f"save_checkpoint: the checkpoint would not load back with weights_only=True "
                         f"({_refused_global(e)}); keep extra entries to tensors, numbers, strings and plain "
                         f"containers (e.g. float(x) for a numpy scalar)") from None
    path = os.fspath(path)
    # a temporary sibling (mode 0o666 & ~umask, as any ordinary file), flushed and fsync-ed, then renamed;
    # removed on any exception, Ctrl-C included
    with atomic_open(path, "wb") as f:
        f.write(buffer.getbuffer())
    fsync_directory(os.path.dirname(os.path.abspath(path)))  # the rename itself survives a power loss


def _refused_global(e: Exception) -> str:
    """The line of a ``weights_only`` refusal that names what it refused, without terminal colours."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(e))
    for line in text.splitlines():
        if "Unsupported global" in line or "Unsupported operand" in line:
            return line.strip()
    return text.splitlines()[0].strip() if text else type(e).__name__


def fsync_directory(directory) -> None:
    """``fsync`` a directory, so that a rename into it is on disk; a no-op where directories cannot
    be opened or synced (Windows, some network file systems)."""
    try:
        fd = os.open(os.fspath(directory), os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def checkpoint_temp_files(path) -> list[str]:
    """The temporary files :func:`save_checkpoint` leaves beside ``path`` when its process is killed
    mid-save (``.NAME.*.tmp``), sorted."""
    path = os.fspath(path)
    directory, name = os.path.split(os.path.abspath(path))
    pattern = os.path.join(glob.escape(directory), "." + glob.escape(name) + ".*.tmp")
    return sorted(p for p in glob.glob(pattern) if os.path.isfile(p))


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read and validate a checkpoint (see module doc), or a backbone's published weights file
    (:mod:`costformer.published`, converted in memory); :class:`CheckpointError` for anything else."""
    from . import published

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: checkpoint file not found")
    if published.is_torchscript(path):
        return published.from_torchscript(path, map_location)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"{path}: holds a type that torch.load(weights_only=True) refuses to load "
                              f"({_refused_global(e)}); costformer reads only tensors and plain containers") from None
    except Exception as e:
        raise CheckpointError(f"{path}: not a checkpoint costformer reads (torch.load with weights_only=True failed: "
                              f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); expected "
                              f"{published.EXPECTED}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        return published.from_saved(path, ckpt)
    if ckpt.get("version") != VERSION:
        raise CheckpointError(f"{path}: unsupported checkpoint version {ckpt.get('version')!r} (this costformer reads {VERSION})")
    for key, typ in (("model_name", str), ("config", dict), ("model", dict)):
        if not isinstance(ckpt.get(key), typ):
            raise CheckpointError(f"{path}: checkpoint field {key!r} missing or not a {typ.__name__}")
    _refuse_unofficial_backbone(path, ckpt)
    return ckpt


# key prefixes of costformer 0.1's backbones, which were not the original networks (module doc of each model)
_UNOFFICIAL_PREFIXES = {"patchmatchnet": ("patchmatch.stage", "refinement."),
                        "casmvsnet": ("regularization.stage", "feature.conv_full."),
                        "unimvsnet": ("regularization.stage", "feature.conv_full.")}


def _refuse_unofficial_backbone(path, ckpt: dict) -> None:
    """costformer 0.1's backbones were not the original networks (PatchmatchNet: other tensors, 48
    first hypotheses, other sampling; the cascades: other names, a warp half a pixel apart, other
    hypothesis windows): their weights give neither their own output nor the originals' in these
    models, and are refused with a line saying so."""
    name = str(ckpt["model_name"]).strip().lower()
    backbone = name[len("costformer-"):] if name.startswith("costformer-") else name
    prefixes = _UNOFFICIAL_PREFIXES.get(backbone, ())
    prefixes = prefixes + tuple("backbone." + p for p in prefixes)
    if prefixes and any(k.startswith(prefixes) for k in ckpt["model"]):
        raise CheckpointError(f"{path}: a {ckpt['model_name']} checkpoint of costformer 0.1, whose {backbone} was not the "
                              f"original network (keys {', '.join(_UNOFFICIAL_PREFIXES[backbone])}...): its weights cannot "
                              f"be converted. Use published weights of the original (they load as they are), the shipped "
                              f"ones, or train again (costformer train --init)")


def state_mismatch(expected: dict, given: dict) -> tuple[list, list, list]:
    """``(missing, unexpected, other_shape)`` keys of state dict ``given`` against ``expected``."""
    missing = [k for k in expected if k not in given]
    unexpected = [k for k in given if k not in expected]
    other_shape = [k for k in expected if k in given and tuple(given[k].shape) != tuple(expected[k].shape)]
    return missing, unexpected, other_shape


def _some(keys: list, n: int = 3) -> str:
    return ", ".join(keys[:n]) + (f", ... ({len(keys)} in all)" if len(keys) > n else "")


def _mismatch_text(missing: list, unexpected: list, other_shape: list) -> str:
    """:func:`state_mismatch`'s three lists in one phrase, e.g. ``missing a, b; of another shape c``."""
    return "; ".join(f"{what} {_some(keys)}" for what, keys in
                     (("missing", missing), ("unexpected", unexpected), ("of another shape", other_shape)) if keys)


def build_checkpoint_model(ckpt: dict, path=""):
    """``build_model(model_name, **config)`` of a loaded checkpoint; :class:`CheckpointError` when the
    checkpoint names an unknown model or setting."""
    from . import build_model

    try:
        return build_model(ckpt["model_name"], **ckpt["config"])
    except (TypeError, ValueError, RuntimeError, ZeroDivisionError) as e:  # settings no model can have
        raise CheckpointError(f"{path}: cannot build its model {ckpt['model_name']!r} from config "
                              f"{ckpt['config']}: {type(e).__name__}: {e}") from None


def load_model(path, map_location="cpu", strict: bool = True):
    """``build_model(model_name, **config)`` with the checkpoint's weights, in eval mode, on
    ``map_location`` when that is a device.

    :class:`CheckpointError` when the model cannot be built or the weights do not fit it: with
    ``strict`` any missing, unexpected or differently shaped tensor; without it a tensor of another
    shape, or no tensor of the model in the file at all (the matching ones are loaded, and a
    warning counts the rest)."""
    ckpt = load_checkpoint(path, map_location)
    model = build_checkpoint_model(ckpt, path)
    missing, unexpected, other_shape = state_mismatch(model.state_dict(), ckpt["model"])
    bad = other_shape or (strict and (missing or unexpected)) or len(missing) == len(model.state_dict())
    if bad:
        raise CheckpointError(f"{path}: its weights do not fit model_name {ckpt['model_name']!r} "
                              f"(config {ckpt['config']}): tensors {_mismatch_text(missing, unexpected, other_shape)}")
    if missing or unexpected:
        warnings.warn(f"{path}: loaded non-strictly: {len(missing)} of the model's {len(model.state_dict())} tensors "
                      f"are not in the file (they keep their initialisation: {_some(missing)}) and {len(unexpected)} "
                      f"of the file's are not the model's", stacklevel=2)
    model.load_state_dict(ckpt["model"], strict=False)
    if isinstance(map_location, (str, torch.device)):  # the model where its weights were mapped (it is built on the CPU)
        model.to(map_location)
    return model.eval()
