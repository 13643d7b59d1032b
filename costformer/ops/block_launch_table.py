"""Measured launch settings of the fused attention-block kernel, per layer shape.

``benchmarks/bench_blocks.py --variants --write-table`` times the block kernel's launch variants
(the query split over programs, the window keys, the query chunk) at every layer shape of
CostFormer-PatchmatchNet on a GPU and writes ``block_launch_table.json`` beside this file: for
each shape where a variant beat the default launch by at least ``MIN_GAIN``, that variant.
:func:`block_variant` gives the op layer the entry of a call's shape, so a GPU run changes the
launch without a code change. Decided here:

  * The key is the exact shape ``[B, D, H, W]``, the shrunken window, the heads, the head dim and
    the products' dtype, and the card's name: another card or shape takes the kernel's defaults.
  * Only the block kernel's own settings (``block_qsplit``, ``block_kv``, ``block_bm``,
    ``block_warps``, ``block_maxnreg``; ``block="rows"`` and the row-wise kernel's ``rows_*``) are applied;
    they change the launch, never the result beyond rounding (the tests cover every value).
"""
from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Optional

TABLE_PATH = Path(__file__).with_name("block_launch_table.json")
BLOCK_KEYS = ("block_qsplit", "block_kv", "block_bm", "block_warps", "block_maxnreg",
              "block", "rows_per_sm", "rows_block", "rows_warps", "rows_maxnreg")
MIN_GAIN = 0.03  # a variant must be at least 3 % faster than the default launch to be written
MAX_ERR_RATIO = 2.0  # ... and no more than twice as far from the reference


def entry_key(shape, window, heads: int, head_dim: int, dtype: str, card: str) -> str:
    return "|".join([card, "x".join(str(int(s)) for s in shape), "x".join(str(int(w)) for w in window),
                     f"h{int(heads)}", f"d{int(head_dim)}", dtype])


@functools.lru_cache(maxsize=4)
def _load(path: str) -> dict:
    p = Path(path)
    if not p.exists():
        return {}
    doc = json.loads(p.read_text())
    return {e["key"]: {k: v for k, v in e["variant"].items() if k in BLOCK_KEYS} for e in doc.get("entries", [])}


@functools.lru_cache(maxsize=8)
def _card(index: int) -> str:
    import torch

    return torch.cuda.get_device_name(index)


def block_variant(x, window, heads: int, head_dim: int, dtype) -> tuple:
    """The table's launch variant for a block call on ``x`` ``[B, D, H, W, C]`` (a sorted tuple of
    items, as the kernels' ``variant`` argument), or ``()``."""
    if x.device.type != "cuda" or not _load(str(TABLE_PATH)):  # no table: no per-call cost beyond this
        return ()
    card = _card(x.device.index if x.device.index is not None else 0)
    return lookup(x.shape[:4], window, heads, head_dim, dtype, card, TABLE_PATH)


def lookup(shape, window, heads: int, head_dim: int, dtype, card: str, path: Path = TABLE_PATH) -> tuple:
    """The entry of ``path`` for this key, as sorted ``(setting, value)`` items, or ``()``."""
    table = _load(str(path))
    hit: Optional[dict] = table.get(entry_key(shape, window, heads, head_dim, str(dtype).replace("torch.", ""), card))
    return tuple(sorted(hit.items())) if hit else ()


def best_entries(rows: list, card: str) -> list:
    """Table entries from ``bench_blocks.py`` rows: per row, the fastest variant of the block
    kernel's own settings (graph-replay times against the row's ``default`` launch) when it gains
    at least ``MIN_GAIN`` and its error against the reference (the row's ``err``) is finite and at
    most :data:`MAX_ERR_RATIO` times the default launch's (a fast wrong variant is never chosen;
    a row without errors chooses nothing)."""
    out = []
    for r in rows:
        base = r["ms"].get("default")
        err = r.get("err", {})
        base_err = err.get("default")
        if not isinstance(base, float) or not isinstance(base_err, float) or not math.isfinite(base_err):
            continue
        best, best_ms = None, base * (1 - MIN_GAIN)
        for label, var in r.get("variants", {}).items():
            ms, e = r["ms"].get(label), err.get(label)
            if not (isinstance(e, float) and math.isfinite(e) and e <= MAX_ERR_RATIO * max(base_err, 1e-7)):
                continue
            if isinstance(ms, float) and ms < best_ms and var and set(var) <= set(BLOCK_KEYS):
                best, best_ms = var, ms
        if best is not None:
            out.append(dict(key=entry_key(r["shape"][:4], r["window_eff"], r["heads"], r["head_dim"], r["dtype"], card),
                            case=r["name"], variant=best, ms=best_ms, default_ms=base))
    return out
