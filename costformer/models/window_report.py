"""What windows CostFormer's plug-ins actually attend in, for one forward at a given image size.

Every RDACT / RRT layer attends in windows of its configured size, shrunk to the token grid on an
axis no larger than the window, and then never shifted there
(:func:`costformer.ops.window_attention.effective_window`). A plug-in trained where its grid is
that small attends over the whole image: RDACT's stage 3, at PatchmatchNet's 1/8 scale and 4x4
patches, sees a 4x5 grid at 160x128 against its 7x7 window. On a larger image the same window
covers part of it. Measured on CostFormer-PatchmatchNet weights trained at 160x128 on synthetic
scenes (``benchmarks/ablate_plugins.py``; the measurements are in ``docs/performance.md``): at twice
the training size the error was 35.4 mm with the stage-3 RDACT and 27.0 mm without it, at the
training size 13.8 and 15.6 mm; run in tiles of its training grid the stage-3 RDACT did worse
(42.8 mm): it learnt whole-image attention. Trained at 256x256, where that grid is 8x8, two seeds
of three carried over to 512x512: shifting windows are needed, not enough.

:func:`record_windows` records it per plug-in call; :func:`unshifted_axes` lists the plug-ins
whose shifted layers cannot shift on an axis, and the image size at which they would.
"""
from __future__ import annotations

import contextlib
from typing import Iterator

import torch.nn as nn

from ..ops.window_attention import effective_window
from .costformer import RDACT, RRT

_AXES = ("D", "H", "W")


def _plugins(model: nn.Module) -> list[tuple[str, nn.Module]]:
    """``[(name, module)]`` of every RDACT (``stage{s}``) and RRT (``stage{s}_iter{i}``) in ``model``."""
    backbone = getattr(model, "backbone", model)
    out = []
    for attr in ("cost_transformers", "regression_transformers"):
        out += list(getattr(backbone, attr, {}).items())
    return [(k, m) for k, m in out if isinstance(m, (RDACT, RRT))]


@contextlib.contextmanager
def record_windows(model: nn.Module) -> Iterator[list[dict]]:
    """Within the block, every plug-in call of ``model`` appends to the yielded list
    ``{"plugin", "kind", "tokens": [D, H, W], "pixels": [H, W] (of the image), "layers": [{"window",
    "shift", "configured_window", "configured_shift", ["depth_window", "depth_shift"]}]}``: the
    windows and shifts as used, and as configured.

    ``pixels`` is the image size of the forward's first input (``[B, V, 3, H, W]``), recorded so a
    caller can tell how many pixels one token spans."""
    rows: list[dict] = []
    image_hw: list[int] = []
    hooks = []

    def on_model(module, inputs):
        if inputs and hasattr(inputs[0], "shape") and inputs[0].dim() >= 2:
            image_hw[:] = list(inputs[0].shape[-2:])

    def on_plugin(name):
        def hook(module, inputs):
            cost = inputs[0]
            if isinstance(module, RDACT):
                _, ph, pw = module.patch_size
                grid = (int(cost.shape[2]), -(-int(cost.shape[3]) // ph), -(-int(cost.shape[4]) // pw))
            else:
                grid = (1, int(cost.shape[2]), int(cost.shape[3]))
            layers = []
            for layer in module.layers:
                win, shift = effective_window(grid, layer.window_size, layer.shift_size)
                entry = {"window": list(win), "shift": list(shift), "configured_window": list(layer.window_size),
                         "configured_shift": list(layer.shift_size)}
                if layer.depth_attention:
                    dwin, dshift = effective_window(grid, (layer.window_size[0], 1, 1), (layer.shift_size[0], 0, 0))
                    entry.update(depth_window=dwin[0], depth_shift=dshift[0])
                layers.append(entry)
            rows.append({"plugin": name, "kind": type(module).__name__, "tokens": list(grid),
                         "pixels": list(image_hw), "layers": layers})
        return hook

    hooks.append(model.register_forward_pre_hook(on_model))
    for name, module in _plugins(model):
        hooks.append(module.register_forward_pre_hook(on_plugin(name)))
    try:
        yield rows
    finally:
        for h in hooks:
            h.remove()


def unshifted_axes(rows: list[dict]) -> list[dict]:
    """The plug-ins (from :func:`record_windows`) with a shifted layer that cannot shift on an axis
    because the grid is no larger than the window there: ``[{"plugin", "kind", "tokens", "window",
    "axes": ["H", ...], "min_pixels": [H, W]}]``, one entry per plug-in name. ``min_pixels``: the
    smallest image (same aspect of tokens to pixels) whose grid exceeds the window on every such
    axis; an axis not listed keeps the recorded size."""
    out: dict[str, dict] = {}
    for r in rows:
        axes = set()
        for la in r["layers"]:
            for i, (s_cfg, s, n, w) in enumerate(zip(la["configured_shift"], la["shift"], r["tokens"], la["configured_window"])):
                if s_cfg > 0 and s == 0 and n <= w:
                    axes.add(i)
        if not axes or r["plugin"] in out:
            continue
        window = r["layers"][0]["configured_window"]
        min_px = list(r["pixels"]) if r["pixels"] else None
        if min_px:
            for i in (1, 2):  # H, W: pixels per token x (window + 1) tokens
                if i in axes:
                    per_token = r["pixels"][i - 1] / r["tokens"][i]
                    min_px[i - 1] = int(-(-per_token * (window[i] + 1) // 1))
        out[r["plugin"]] = {"plugin": r["plugin"], "kind": r["kind"], "tokens": r["tokens"], "window": window,
                            "axes": [_AXES[i] for i in sorted(axes)], "min_pixels": min_px}
    return list(out.values())


def unshifted_warning(rows: list[dict]) -> str | None:
    """One message naming every plug-in :func:`unshifted_axes` lists, or None when there is none."""
    found = unshifted_axes(rows)
    if not found:
        return None
    parts = [f"{f['kind']} {f['plugin']} sees a {'x'.join(map(str, f['tokens']))} token grid against its "
             f"{'x'.join(map(str, f['window']))} window (never shifted in {', '.join(f['axes'])})" for f in found]
    sizes = [f["min_pixels"] for f in found if f["min_pixels"] and set(f["axes"]) & {"H", "W"}]
    hint = ""
    if sizes:
        h = max(s[0] for s in sizes)
        w = max(s[1] for s in sizes)
        hint = f"; at {w}x{h} (width x height) or larger every plug-in shifts in H and W"
    if any("D" in f["axes"] for f in found):
        hint += "; the depth axis shifts only with more hypotheses than the depth window"
    pixels = rows[0]["pixels"] if rows and rows[0]["pixels"] else None
    size = f" at {pixels[1]}x{pixels[0]}" if pixels else ""
    return ("CostFormer plug-ins attend in windows no smaller than their token grid" + size + ": "
            + "; ".join(parts) + ". Such a layer learns attention over the whole image, which its window no "
            "longer covers on a larger image (benchmarks/ablate_plugins.py measures what that costs the shipped "
            "weights, trained so at 160x128)" + hint + ".")
