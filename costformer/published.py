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
:mod:`costformer.models.patchmatchnet` has the official module names, so a recognised state dict
is the model's state dict; settings the tensors' shapes fix (propagation / evaluation neighbours,
groups) are read from them, and a params file's other settings are the official evaluation
defaults (those of the published DTU weights).

``costformer convert IN OUT`` writes the checkpoint (``--model costformer-patchmatchnet``: CostFormer on
those weights, its plug-ins at their identity start).

A file of another layout is a :class:`~costformer.checkpoint.CheckpointError` of one line naming the
layouts expected and the first keys that match none. The checkpoint records where it came from
(``source``: layout, file name, SHA-256, licence note).
"""
from __future__ import annotations

import hashlib
import os
import warnings
import zipfile

import torch

PATCHMATCHNET_LICENCE = ("PatchmatchNet (FangjinhuaWang/PatchmatchNet), MIT licence, "
                         "Copyright (c) 2020 Fangjinhua Wang; see costformer/weights/LICENSE-PatchmatchNet")
# keys that every official PatchmatchNet state dict holds (with any settings)
_PATCHMATCHNET_KEYS = ("feature.conv0.conv.weight", "patchmatch_3.eval_conv.weight",
                       "patchmatch_1.evaluation.similarity_net.similarity.weight", "upsample_net.res.weight")
EXPECTED = ("a costformer checkpoint, PatchmatchNet's published params file (a dict whose 'model' is the official "
            "state dict: feature.*, patchmatch_1/2/3.*, upsample_net.*, optionally prefixed 'module.') or its "
            "TorchScript module")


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


def patchmatchnet_settings_from_state(state: dict) -> dict:
    """PatchmatchNet constructor settings that the tensors' shapes fix: ``propagate_neighbors``
    (``propa_conv``: 2 channels a neighbour, 1 for none), ``evaluate_neighbors`` (``eval_conv``) and
    ``groups`` (the feature-weight net's input channels), each in the official order (stage 1, 2, 3)."""
    settings: dict[str, list] = {"propagate_neighbors": [], "evaluate_neighbors": [], "groups": []}
    for s in (1, 2, 3):
        p = f"patchmatch_{s}."
        try:
            propa = state[p + "propa_conv.weight"].shape[0]
            settings["propagate_neighbors"].append(0 if propa == 1 else propa // 2)
            settings["evaluate_neighbors"].append(state[p + "eval_conv.weight"].shape[0] // 2)
            settings["groups"].append(state[p + "feature_weight_net.conv0.conv.weight"].shape[1])
        except (KeyError, AttributeError, IndexError):
            return {}
    return {k: tuple(v) for k, v in settings.items()}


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


def _not_recognised(path, keys) -> "Exception":
    from .checkpoint import CheckpointError

    shown = ", ".join(map(str, list(keys)[:4])) or "none"
    return CheckpointError(f"{path}: not a checkpoint costformer reads: expected {EXPECTED}; its first keys "
                           f"({shown}) match none of these")


def _fitted(path, state: dict, settings: dict, layout: str, origin: dict) -> dict:
    """A costformer checkpoint dict of ``patchmatchnet`` with ``settings`` holding ``state``, after
    checking that every tensor's name and shape is the model's (else one :class:`CheckpointError`)."""
    from .checkpoint import FORMAT, VERSION, CheckpointError, _mismatch_text, state_mismatch
    from .models import build_model
    from .models.patchmatchnet import PatchmatchNet

    defaults = PatchmatchNet().config
    config = {k: v for k, v in settings.items() if defaults.get(k) != tuple(v)}
    try:
        with torch.device("meta"):
            expected = build_model("patchmatchnet", **config).state_dict()
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: a {layout} with settings costformer's PatchmatchNet cannot build ({e})") from None
    mismatch = state_mismatch(expected, state)
    if any(mismatch):
        raise CheckpointError(f"{path}: a {layout} whose tensors are not the official PatchmatchNet's "
                              f"({_mismatch_text(*mismatch)})")
    return {"format": FORMAT, "version": VERSION, "model_name": "patchmatchnet", "config": config,
            "model": {k: state[k] for k in expected}, "source": origin}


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
    if not all(k in state for k in _PATCHMATCHNET_KEYS):
        raise _not_recognised(path, state)
    try:
        settings = torchscript_patchmatchnet_settings(module)
    except (AttributeError, RuntimeError):
        raise CheckpointError(f"{path}: a TorchScript module with PatchmatchNet's tensors but not the official "
                              f"PatchmatchNet's settings (patchmatch_N.dilation, .patchmatch_iteration, ...)") from None
    return _fitted(path, state, settings, "PatchmatchNet TorchScript module", _origin(path, "patchmatchnet-torchscript"))


def from_saved(path, blob) -> dict:
    """The costformer checkpoint dict of ``blob``, what ``torch.load`` read from a published params
    file at ``path`` (a dict with ``"model"``, or the state dict itself)."""
    from .checkpoint import FORMAT, CheckpointError

    path = os.fspath(path)
    if not isinstance(blob, dict):
        raise CheckpointError(f"{path}: not a checkpoint costformer reads: it holds a {type(blob).__name__}; expected {EXPECTED}")
    if blob.get("format") == FORMAT:
        raise CheckpointError(f"{path}: a costformer checkpoint already, not a published weights file")
    state = strip_prefix(blob["model"] if isinstance(blob.get("model"), dict) else blob)
    if not all(k in state for k in _PATCHMATCHNET_KEYS):
        raise _not_recognised(path, state)
    origin = _origin(path, "patchmatchnet-params")
    if isinstance(blob.get("epoch"), int):
        origin["epoch"] = blob["epoch"]
    return _fitted(path, state, patchmatchnet_settings_from_state(state), "PatchmatchNet params file", origin)


PATCHMATCHNET_TRAINING = {"data": "DTU (MVSNet's training set)", "width": 640, "height": 512}  # the official training


def _origin(path, layout: str) -> dict:
    return {"layout": layout, "file": os.path.basename(path), "sha256": sha256(path), "licence": PATCHMATCHNET_LICENCE,
            "trained_on": dict(PATCHMATCHNET_TRAINING)}


def _mapped(t, map_location):
    return t.to(map_location) if isinstance(map_location, (str, torch.device)) else t


# ------------------------------------------------------------------------------- costformer convert
def add_arguments(p) -> None:
    p.add_argument("input", help="a published weights file: PatchmatchNet's params_*.ckpt or its TorchScript module_*.pt")
    p.add_argument("output", help="the costformer checkpoint to write (.pt)")
    p.add_argument("--model", default="patchmatchnet", choices=["patchmatchnet", "costformer-patchmatchnet"],
                   help="what to write: the backbone itself (default), or CostFormer on it, its RDACT / RRT at their "
                        "identity start (REC / RER zero: it computes the backbone's output until trained)")
    p.add_argument("--seed", type=int, default=0, help="seed of the transformers' initialisation (--model costformer-*)")


def convert(input_path, output_path, model_name: str = "patchmatchnet", seed: int = 0) -> dict:
    """Write ``output_path``, the costformer checkpoint of a published weights file; returns its
    ``source`` record. ``model_name`` ``costformer-<backbone>`` wraps the weights as CostFormer's
    backbone (the plug-ins seeded with ``seed``, REC / RER zero)."""
    from .checkpoint import CheckpointError, save_checkpoint
    from .models import build_model

    input_path = os.fspath(input_path)
    if not os.path.isfile(input_path):
        raise CheckpointError(f"{input_path}: file not found")
    ckpt = read_published(input_path)
    if os.path.abspath(input_path) == os.path.abspath(output_path):
        raise ValueError("the output would overwrite the input: give another OUT")
    name = model_name.strip().lower()
    if name not in (ckpt["model_name"], "costformer-" + ckpt["model_name"]):
        raise ValueError(f"{input_path} holds {ckpt['model_name']} weights, not {model_name}")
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


def read_published(path, map_location="cpu") -> dict:
    """The costformer checkpoint dict of a published weights file (module doc)."""
    if is_torchscript(path):
        return from_torchscript(path, map_location)
    from .checkpoint import CheckpointError

    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path}: not a checkpoint costformer reads (torch.load with weights_only=True failed: "
                              f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); expected {EXPECTED}") from None
    return from_saved(path, blob)


def run(args) -> int:
    source = convert(args.input, args.output, args.model, args.seed)
    print(f"wrote {args.output}: {args.model} from {source['file']} ({source['layout']}, sha256 {source['sha256'][:12]}…)")
    return 0
