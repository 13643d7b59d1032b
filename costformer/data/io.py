"""Atomic output: every file is written to a temporary name in its directory, then renamed.

An interrupted run therefore never leaves a half-written file under the final name. The file gets
the mode of an ordinary ``open(path, "w")``, ``0o666 & ~umask`` (``mkstemp`` alone makes 0600).
"""
from __future__ import annotations

import contextlib
import os
import tempfile

import cv2
import numpy as np


def current_umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux ``/proc``)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore (briefly process-wide)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode ``open(path, "w")`` would give a new file: ``0o666 & ~umask``."""
    return 0o666 & ~current_umask()


def temporary_sibling(path) -> tuple[int, str]:
    """``(fd, name)`` of a new temporary file beside ``path`` (parents created), with :func:`file_mode`."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=directory)
    try:
        os.fchmod(fd, file_mode())
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    return fd, tmp


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb", encoding: str | None = None):
    """Open a temporary sibling of ``path``; on success ``os.replace`` it onto ``path``.

    Parent directories are created. On an exception the temporary file is removed and
    ``path`` is left untouched. The file's mode is :func:`file_mode`.
    """
    path = os.fspath(path)
    fd, tmp = temporary_sibling(path)
    try:
        with os.fdopen(fd, mode, encoding=encoding if "b" not in mode else None) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) atomically."""
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write(text)


def write_bytes(path, data: bytes) -> None:
    """Write ``data`` atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_image(path, image: np.ndarray, quality: int = 95) -> None:
    """Write an image atomically; the format follows the extension (``.png``, ``.jpg``, ...).

    ``image``: ``[H, W, 3]`` RGB or ``[H, W]`` gray, uint8 or uint16 (float in [0, 1] is
    converted to uint8). Colour order on disk is whatever the format uses (cv2 handles BGR).
    """
    path = os.fspath(path)
    img = np.asarray(image)
    if img.dtype.kind == "f":
        img = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ext = os.path.splitext(path)[1].lower() or ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise ValueError(f"{path}: could not encode image as {ext}")
    write_bytes(path, buf.tobytes())


def progress(iterable, desc: str = "", unit: str = "it"):
    """A tqdm progress bar on stderr; a plain counter when tqdm is not installed."""
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is an install requirement
        import sys

        items = list(iterable)

        def gen():
            for i, x in enumerate(items, 1):
                yield x
                print(f"\r{desc}: {i}/{len(items)} {unit}", end="" if i < len(items) else "\n", file=sys.stderr)

        return gen()
    return tqdm(iterable, desc=desc, unit=unit)
