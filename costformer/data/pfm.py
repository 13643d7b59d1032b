"""PFM images: ``Pf`` (1 channel) / ``PF`` (3 channels), ``W H``, scale (negative = little-endian),
float32 rows stored bottom-up. Arrays in memory are top-down, ``[H, W]`` or ``[H, W, 3]`` float32.
"""
from __future__ import annotations

import re

import numpy as np

from .errors import FormatError, require_file
from .io import write_bytes


def _header_line(path, data: bytes, pos: int, lineno: int, what: str) -> tuple[str, int]:
    end = data.find(b"\n", pos)
    if end < 0 or end - pos > 256:
        raise FormatError(path, f"truncated or malformed header: expected {what}", lineno)
    try:
        return data[pos:end].decode("ascii").strip(), end + 1
    except UnicodeDecodeError:
        raise FormatError(path, f"non-ASCII header: expected {what}", lineno) from None


def read_pfm(path) -> np.ndarray:
    """Read a PFM → ``[H, W]`` (``Pf``) or ``[H, W, 3]`` (``PF``) float32, rows top-down."""
    p = require_file(path)
    with open(p, "rb") as f:
        data = f.read()
    kind, pos = _header_line(p, data, 0, 1, "'Pf' or 'PF'")
    if kind not in ("Pf", "PF"):
        raise FormatError(p, f"expected 'Pf' or 'PF', found {kind[:16]!r}", 1)
    dims, pos = _header_line(p, data, pos, 2, "'WIDTH HEIGHT'")
    m = re.fullmatch(r"(\d+)\s+(\d+)", dims)
    if not m:
        raise FormatError(p, f"expected 'WIDTH HEIGHT' (two positive integers), found {dims[:32]!r}", 2)
    w, h = int(m.group(1)), int(m.group(2))
    if w <= 0 or h <= 0:
        raise FormatError(p, f"expected positive width and height, found {w} {h}", 2)
    scale_text, pos = _header_line(p, data, pos, 3, "the scale (negative = little-endian)")
    try:
        scale = float(scale_text)
    except ValueError:
        raise FormatError(p, f"expected the scale (a number), found {scale_text[:32]!r}", 3) from None
    if scale == 0 or not np.isfinite(scale):
        raise FormatError(p, f"expected a non-zero finite scale, found {scale_text!r}", 3)
    channels = 3 if kind == "PF" else 1
    count = w * h * channels
    payload = data[pos:]
    if len(payload) < 4 * count:
        raise FormatError(p, f"truncated data: {w}x{h}x{channels} float32 need {4 * count} bytes, found {len(payload)}")
    if len(payload) > 4 * count:
        raise FormatError(p, f"{len(payload) - 4 * count} unexpected bytes after the {w}x{h}x{channels} float32 data")
    dtype = "<f4" if scale < 0 else ">f4"
    arr = np.frombuffer(payload, dtype=dtype, count=count).astype(np.float32)
    shape = (h, w, 3) if channels == 3 else (h, w)
    return np.ascontiguousarray(np.flipud(arr.reshape(shape)))


def write_pfm(path, array, scale: float = 1.0, little_endian: bool = True) -> None:
    """Write ``[H, W]`` / ``[H, W, 1]`` / ``[H, W, 3]`` as PFM (float32, rows bottom-up), atomically."""
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        kind = "Pf"
    elif a.ndim == 3 and a.shape[2] == 3:
        kind = "PF"
    else:
        raise ValueError(f"write_pfm expects [H, W] or [H, W, 3], got shape {a.shape}")
    if scale <= 0:
        raise ValueError("scale must be positive; the sign encodes the endianness")
    h, w = a.shape[:2]
    s = -abs(scale) if little_endian else abs(scale)
    header = f"{kind}\n{w} {h}\n{s:g}\n".encode("ascii")
    body = np.flipud(a).astype("<f4" if little_endian else ">f4").tobytes()
    write_bytes(path, header + body)


def read_depth(path, allow_negative: bool = False) -> np.ndarray:
    """A depth map PFM ``[H, W]`` float32; :class:`FormatError` on 3 channels, NaN/inf or negative
    values (0 = no depth; ``allow_negative`` for maps that mark invalid pixels negative)."""
    d = read_pfm(path)
    if d.ndim != 2:
        raise FormatError(path, f"expected a 1-channel depth map ('Pf'), found {d.shape[2]} channels", 1)
    bad = ~np.isfinite(d)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise FormatError(path, f"{int(bad.sum())} non-finite depth values (first at row {r}, column {c}); expected finite depths")
    if not allow_negative and (d < 0).any():
        r, c = np.argwhere(d < 0)[0]
        raise FormatError(path, f"negative depth {d[r, c]} at row {r}, column {c}; expected depth >= 0 (0 = invalid)")
    return d


def read_estimated_depth(path) -> tuple[np.ndarray, int]:
    """An estimated depth map (another method's, say) and how many of its pixels were invalid:
    NaN, inf and negative values — what many MVS methods write where they have no depth — become 0
    (no depth). Ground truth goes through the strict :func:`read_depth`."""
    d = read_pfm(path)
    if d.ndim != 2:
        raise FormatError(path, f"expected a 1-channel depth map ('Pf'), found {d.shape[2]} channels", 1)
    invalid = ~np.isfinite(d) | (d < 0)
    n = int(invalid.sum())
    return (np.where(invalid, 0, d).astype(np.float32) if n else d), n
