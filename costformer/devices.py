"""``--device`` values of the commands (train, demo, infer) → ``torch.device``, with a clear error."""
from __future__ import annotations

from typing import Optional

import torch


def parse_device(device: Optional[str], flag: str = "--device") -> torch.device:
    """The ``torch.device`` of a ``--device`` value: ``None`` is cuda when available, else cpu; ``cpu``,
    ``cuda`` and ``cuda:N`` are taken as given. ``ValueError`` for any other value (``gpu``, ``CUDA``,
    ``mps``: this package runs on CPUs and CUDA GPUs), for CUDA on a torch or machine without it, and
    for a CUDA index past the last GPU."""
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(str(device).strip())
    except (RuntimeError, ValueError, TypeError):
        raise ValueError(f"{flag} {device!r} is not a device: give cpu, cuda or cuda:N") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"{flag} {device!r}: costformer runs on cpu or cuda (cuda:N), not {dev.type}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{flag} {device!r}: CUDA is not available here (torch {torch.__version__}, "
                             f"torch.cuda.is_available() is False); give --device cpu")
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise ValueError(f"{flag} {device!r}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    return dev


def autotune_convolutions(device: torch.device | str) -> None:
    """On a CUDA device, let cuDNN time its convolution algorithms for each new input shape and keep
    the fastest (``torch.backends.cudnn.benchmark``), as every benchmark of ``benchmarks/`` times the
    forwards and training steps; inference runs each image size many times (one CUDA graph per size)
    and training one size for every step, so the one-off timing is paid once. The official module's outputs with it on and off differ within their own
    spread (``benchmarks/official_spread.py``). Nothing on the CPU."""
    if torch.device(device).type == "cuda":
        torch.backends.cudnn.benchmark = True
