"""What a benchmark result needs to be reproduced, beyond its command: versions, the commit, the
environment switches that pick kernel variants, and the tables in effect.

``run_metadata()`` → a dict for the results JSON: ``torch``, ``triton``, ``cuda``, ``commit``
(``COSTFORMER_COMMIT`` where set — a copy of the tree on a lent machine carries stale git
metadata, so its caller names the commit —, else ``git rev-parse HEAD``, with ``+dirty`` when the
tree has changes; None outside a checkout),
``env`` (every ``COSTFORMER_*`` / ``TRITON_*`` variable that is set: ``gpu_session.sh`` selects
variants through them) and ``tables`` (the measured launch / backend tables the ops read, where
they exist).
"""
from __future__ import annotations

import os
import pathlib
import subprocess

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
TABLES = ("costformer/ops/auto_table.json", "costformer/ops/block_launch_table.json")


def git_commit(root: pathlib.Path = ROOT) -> str | None:
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def run_metadata() -> dict:
    try:
        import triton

        triton_version = triton.__version__
    except ImportError:
        triton_version = None
    env = {k: v for k, v in sorted(os.environ.items()) if k.startswith(("COSTFORMER_", "TRITON_"))}
    tables = [t for t in TABLES if (ROOT / t).is_file()]
    return {"torch": torch.__version__, "triton": triton_version, "cuda": torch.version.cuda,
            "commit": os.environ.get("COSTFORMER_COMMIT") or git_commit(), "env": env, "tables": tables}
