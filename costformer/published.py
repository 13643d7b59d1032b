"""The backbones' published weights, read as they are: recognised by their layout and turned into
costformer checkpoints (in memory by :func:`~costformer.checkpoint.load_checkpoint`, on disk by
``costformer convert IN OUT``).

Layouts recognised (by the file's content, never its name):
  * **PatchmatchNet params** (FangjinhuaWang/PatchmatchNet ``checkpoints/params_*.ckpt``): a
    ``torch.save`` dict whose ``"model"`` is the official network's state dict, keys prefixed
    ``module.`` when it was saved from ``DataParallel`` (read with ``weights_only=True``).
  * **PatchmatchNet TorchScript** (``checkpoints/module_*.pt``): the ``torch.jit.save`` of that
    network; its state dict and its settings (iterations, samples, ranges, interval scales, read
    from the module's attributes) are taken, nothing of it is run.
  * **CasMVSNet** (alibaba/cascade-stereo ``train.py``: ``{"epoch", "model", "optimizer"}``) and
    **UniMVSNet** (prstrive/UniMVSNet ``model.py``: the same and ``"lr_scheduler"``): ``"model"`` is
    the state dict of their network class (``CascadeMVSNet(arch_mode="fpn")`` / ``MVSNet(fea_mode="fpn")``).
    UniMVSNet's adaptive aggregation has tensors of its own (``cost_aggregation.weight_net.*``); a
    UniMVSNet trained with ``agg_mode="variance"`` has CasMVSNet's tensors and is told apart by its
    trainer's ``lr_scheduler`` entry (``costformer convert --model`` names it otherwise).
The models of :mod:`costformer.models` have the official module names, so a recognised state dict
is the model's state dict; settings the tensors' shapes fix (PatchmatchNet's propagation /
evaluation neighbours and groups, the cascades' U-Net channels) are read from them, the others are
the originals' defaults (those of their published DTU configurations).

``costformer convert IN OUT`` writes the checkpoint (``--model costformer-<backbone>``: CostFormer
on those weights, its plug-ins at their identity start).

A file of another layout is a :class:`~costformer.checkpoint.CheckpointError` of one line naming the
layouts expected and the first keys that match none. The checkpoint records where it came from
(``source``: layout, file name, SHA-256, the repository and its licence).
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
import warnings
import zipfile
from typing import Callable

import torch

PATCHMATCHNET_LICENCE = ("PatchmatchNet (FangjinhuaWang/PatchmatchNet), MIT licence, "
                         "Copyright (c) 2020 Fangjinhua Wang; see costformer/weights/LICENSE-PatchmatchNet")
PATCHMATCHNET_TRAINING = {"data": "DTU (MVSNet's training set)", "width": 640, "height": 512}  # the official training
EXPECTED = ("a costformer checkpoint, PatchmatchNet's published params file or TorchScript module, or a CasMVSNet / "
            "UniMVSNet training checkpoint (a dict whose 'model' is the original network's state dict, optionally "
            "prefixed 'module.')")


@dataclasses.dataclass(frozen=True)
class Layout:
    """One original network's state-dict layout: ``keys`` every such state dict holds, the model it
    is, the settings its shapes fix, and where it comes from."""

    name: str
    model_name: str
    keys: tuple[str, ...]
    settings_from_state: Callable[[dict], dict]
    repository: str
    licence: str


def patchmatchnet_settings_from_state(state: dict) -> dict:
    """PatchmatchNet constructor settings that the tensors' shapes fix: ``propagate_neighbors``
    (``propa_conv``: 2 channels a neighbour, 1 for none), ``evaluate_neighbors`` (``eval_conv``) and
    ``groups`` (the feature-weight net's input channels), each in the official order (stage 1, 2, 3)."""
    settings: dict[str, list] = {"propagate_neighbors": [], "evaluate_neighbors": [], "groups": []}
    for s in (1, 2, 3):
        p = f"patchmatch_{s}."
        propa = state[p + "propa_conv.weight"].shape[0]
        settings["propagate_neighbors"].append(0 if propa == 1 else propa // 2)
        settings["evaluate_neighbors"].append(state[p + "eval_conv.weight"].shape[0] // 2)
        settings["groups"].append(state[p + "feature_weight_net.conv0.conv.weight"].shape[1])
    return {k: tuple(v) for k, v in settings.items()}


def cascade_settings_from_state(state: dict) -> dict:
    """The cascades' U-Net base channels (``regularization_channels``), from each stage's first conv."""
    return {"regularization_channels": tuple(int(state[f"cost_regularization.{i}.conv0.conv.weight"].shape[0])
                                             for i in range(3))}


def unimvsnet_settings_from_state(state: dict) -> dict:
    adaptive = any(k.startswith("cost_aggregation.weight_net.") for k in state)
    return {**cascade_settings_from_state(state), "aggregation": "adaptive" if adaptive else "variance"}


_CASCADE_KEYS = ("feature.conv0.0.conv.weight", "feature.out3.weight", "cost_regularization.2.prob.weight")
LAYOUTS = (
    Layout("PatchmatchNet", "patchmatchnet",
           ("feature.conv0.conv.weight", "patchmatch_3.eval_conv.weight",
            "patchmatch_1.evaluation.similarity_net.similarity.weight", "upsample_net.res.weight"),
           patchmatchnet_settings_from_state, "FangjinhuaWang/PatchmatchNet", PATCHMATCHNET_LICENCE),
    Layout("UniMVSNet", "unimvsnet", _CASCADE_KEYS + ("cost_aggregation.weight_net.0.w_net.0.conv.weight",),
           unimvsnet_settings_from_state, "prstrive/UniMVSNet", "MIT licence, Copyright (c) 2022 Rui Peng"),
    Layout("CasMVSNet", "casmvsnet", _CASCADE_KEYS, cascade_settings_from_state, "alibaba/cascade-stereo",
           "MIT licence, Copyright (c) 2019 Alibaba"),
)
_BY_MODEL = {layout.model_name: layout for layout in LAYOUTS}


def is_torchscript(path) -> bool:
    """Whether ``path`` is a ``torch.jit.save`` archive (a zip with ``code/`` and ``constants.pkl``)."""
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
    return any(n.endswith("/constants.pkl") for n in names) and any("/code/" in n for n in names)


def sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def strip_prefix(state: dict, prefix: str = "module.") -> dict:
    """``state`` without ``prefix`` on its keys, when every key has it (a ``DataParallel`` save)."""
    if state and all(isinstance(k, str) and k.startswith(prefix) for k in state):
        return {k[len(prefix):]: v for k, v in state.items()}
    return dict(state)


def recognise(state: dict, blob: dict | None = None, model_name: str | None = None) -> Layout | None:
    """The layout of ``state`` (the first whose keys it holds; a CasMVSNet-shaped state dict is
    UniMVSNet's when its file has UniMVSNet's ``lr_scheduler`` entry), or the layout of
    ``model_name`` when given and its keys are there; None when none fits."""
    if model_name is not None:
        layout = _BY_MODEL.get(model_name)
        return layout if layout is not None and all(k in state for k in layout.keys if "weight_net" not in k) else None
    for layout in LAYOUTS:
        if all(k in state for k in layout.keys):
            if layout.model_name == "casmvsnet" and isinstance(blob, dict) and "lr_scheduler" in blob:
                return _BY_MODEL["unimvsnet"]
            return layout
    return None


def torchscript_patchmatchnet_settings(module) -> dict:
    """Every PatchmatchNet setting of an official TorchScript module, read from its attributes."""
    stages = [getattr(module, f"patchmatch_{s}") for s in (1, 2, 3)]
    return {
        "patchmatch_interval_scale": tuple(float(st.patchmatch_interval_scale) for st in stages),
        "propagation_range": tuple(int(st.dilation) for st in stages),
        "patchmatch_iteration": tuple(int(st.patchmatch_iteration) for st in stages),
        "patchmatch_num_sample": tuple(int(st.depth_initialization.patchmatch_num_sample) for st in stages),
        "propagate_neighbors": tuple(int(st.propagate_neighbors) for st in stages),
        "evaluate_neighbors": tuple(int(st.evaluate_neighbors) for st in stages),
        "groups": tuple(int(st.G) for st in stages),
    }


def _not_recognised(path, keys) -> Exception:
    from .checkpoint import CheckpointError

    shown = ", ".join(map(str, list(keys)[:4])) or "none"
    return CheckpointError(f"{path}: not a checkpoint costformer reads: expected {EXPECTED}; its first keys "
                           f"({shown}) match none of these")


def _fitted(path, state: dict, settings: dict, layout: Layout, origin: dict) -> dict:
    """A costformer checkpoint dict of ``layout``'s model with ``settings`` holding ``state``, after
    checking that every tensor's name and shape is the model's (else one :class:`CheckpointError`)."""
    from .checkpoint import FORMAT, VERSION, CheckpointError, _mismatch_text, state_mismatch
    from .models import build_model

    with torch.device("meta"):
        defaults = getattr(build_model(layout.model_name), "config", {})
    config = {k: v for k, v in settings.items() if defaults.get(k) != v}
    try:
        with torch.device("meta"):
            expected = build_model(layout.model_name, **config).state_dict()
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: a {layout.name} checkpoint with settings costformer cannot build ({e})") from None
    mismatch = state_mismatch(expected, state)
    if any(mismatch):
        raise CheckpointError(f"{path}: a {origin['layout']} whose tensors are not the original {layout.name}'s "
                              f"({_mismatch_text(*mismatch)})")
    return {"format": FORMAT, "version": VERSION, "model_name": layout.model_name, "config": config,
            "model": {k: state[k] for k in expected}, "source": origin}


def _origin(path, layout: Layout, kind: str) -> dict:
    origin = {"layout": f"{layout.model_name}-{kind}", "file": os.path.basename(path), "sha256": sha256(path),
              "repository": layout.repository, "licence": layout.licence}
    if layout.model_name == "patchmatchnet":
        origin["trained_on"] = dict(PATCHMATCHNET_TRAINING)
    return origin


def _mapped(t, map_location):
    return t.to(map_location) if isinstance(map_location, (str, torch.device)) else t


def from_torchscript(path, map_location="cpu") -> dict:
    """The costformer checkpoint dict of PatchmatchNet's TorchScript module at ``path``."""
    from .checkpoint import CheckpointError

    path = os.fspath(path)
    try:
        with warnings.catch_warnings():  # torch >= 2.10 calls torch.jit deprecated; it reads the archive all the same
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(path, map_location="cpu")
    except Exception as e:  # a damaged archive, or another program's TorchScript
        raise CheckpointError(f"{path}: a TorchScript archive torch.jit.load cannot read "
                              f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    state = {k: _mapped(v, map_location) for k, v in module.state_dict().items()}
    layout = recognise(state)
    if layout is None or layout.model_name != "patchmatchnet":
        raise _not_recognised(path, state)
    try:
        settings = torchscript_patchmatchnet_settings(module)
    except (AttributeError, RuntimeError):
        raise CheckpointError(f"{path}: a TorchScript module with PatchmatchNet's tensors but not the official "
                              f"PatchmatchNet's settings (patchmatch_N.dilation, .patchmatch_iteration, ...)") from None
    return _fitted(path, state, settings, layout, _origin(path, layout, "torchscript"))


def from_saved(path, blob, model_name: str | None = None) -> dict:
    """The costformer checkpoint dict of ``blob``, what ``torch.load`` read from a published weights
    file at ``path`` (a dict with ``"model"``, or the state dict itself); ``model_name`` picks the
    network where the layout alone cannot tell (module doc)."""
    from .checkpoint import FORMAT, CheckpointError

    path = os.fspath(path)
    if not isinstance(blob, dict):
        raise CheckpointError(f"{path}: not a checkpoint costformer reads: it holds a {type(blob).__name__}; expected {EXPECTED}")
    if blob.get("format") == FORMAT:
        raise CheckpointError(f"{path}: a costformer checkpoint already, not a published weights file")
    state = strip_prefix(blob["model"] if isinstance(blob.get("model"), dict) else blob)
    layout = recognise(state, blob, model_name)
    if layout is None:
        if model_name is not None:
            raise CheckpointError(f"{path}: not a {model_name} checkpoint of the original code (its first keys: "
                                  f"{', '.join(map(str, list(state)[:4]))})")
        raise _not_recognised(path, state)
    origin = _origin(path, layout, "params" if layout.model_name == "patchmatchnet" else "checkpoint")
    if isinstance(blob.get("epoch"), int):
        origin["epoch"] = blob["epoch"]
    return _fitted(path, state, layout.settings_from_state(state), layout, origin)


def read_published(path, map_location="cpu", model_name: str | None = None) -> dict:
    """The costformer checkpoint dict of a published weights file (module doc)."""
    if is_torchscript(path):
        return from_torchscript(path, map_location)
    from .checkpoint import CheckpointError

    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path}: not a checkpoint costformer reads (torch.load with weights_only=True failed: "
                              f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); expected {EXPECTED}") from None
    return from_saved(path, blob, model_name)


# ------------------------------------------------------------------------------- costformer convert
def add_arguments(p) -> None:
    names = [layout.model_name for layout in LAYOUTS]
    p.add_argument("input", help="a published weights file: PatchmatchNet's params_*.ckpt or TorchScript module_*.pt, "
                   "or a CasMVSNet / UniMVSNet training checkpoint")
    p.add_argument("output", help="the costformer checkpoint to write (.pt)")
    p.add_argument("--model", choices=names + [f"costformer-{n}" for n in names],
                   help="what to write (default: the backbone the file holds): a backbone, or CostFormer on it "
                        "(costformer-<backbone>), its RDACT / RRT at their identity start (REC / RER zero: it computes "
                        "the backbone's output until trained); also names the backbone of a file whose layout two "
                        "networks share (a UniMVSNet trained with agg_mode=variance, as CasMVSNet)")
    p.add_argument("--seed", type=int, default=0, help="seed of the transformers' initialisation (--model costformer-*)")


def convert(input_path, output_path, model_name: str | None = None, seed: int = 0) -> dict:
    """Write ``output_path``, the costformer checkpoint of a published weights file; returns its
    ``source`` record. ``model_name`` ``costformer-<backbone>`` wraps the weights as CostFormer's
    backbone (the plug-ins seeded with ``seed``, REC / RER zero)."""
    from .checkpoint import CheckpointError, save_checkpoint
    from .models import build_model

    input_path = os.fspath(input_path)
    if not os.path.isfile(input_path):
        raise CheckpointError(f"{input_path}: file not found")
    name = model_name.strip().lower() if model_name else None
    backbone = name[len("costformer-"):] if name and name.startswith("costformer-") else name
    ckpt = read_published(input_path, model_name=backbone)
    if os.path.abspath(input_path) == os.path.abspath(output_path):
        raise ValueError("the output would overwrite the input: give another OUT")
    name = name or ckpt["model_name"]
    torch.manual_seed(seed)
    model = build_model(name, **ckpt["config"])
    if name.startswith("costformer-"):  # the plug-ins keep their (identity) initialisation
        missing, _ = model.backbone.load_state_dict(ckpt["model"], strict=False)
        assert all(k.startswith(("cost_transformers.", "regression_transformers.")) for k in missing), missing
    else:
        model.load_state_dict(ckpt["model"])
    source = dict(ckpt["source"], seed=seed) if name.startswith("costformer-") else ckpt["source"]
    save_checkpoint(output_path, model, name, ckpt["config"], source=source)
    return source


def run(args) -> int:
    source = convert(args.input, args.output, args.model, args.seed)
    print(f"wrote {args.output}: {args.model or source['layout'].split('-')[0]} from {source['file']} "
          f"({source['layout']}, sha256 {source['sha256'][:12]}…)")
    return 0
