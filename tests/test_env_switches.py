"""Every ``COSTFORMER_*`` environment variable the package reads is in ``docs/switches.md``,
and every one the list names is read somewhere: the documentation cannot drift from the code."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NAME = re.compile(r"COSTFORMER_[A-Z0-9_]*[A-Z0-9]")


def _section() -> str:
    return (ROOT / "docs" / "switches.md").read_text()


def _documented() -> set[str]:
    return set(NAME.findall(_section()))


def _read_in_code() -> set[str]:
    """Names in the package's and kernels' sources (string literals and the docstrings that name them)."""
    names = set()
    for path in list((ROOT / "costformer").rglob("*.py")) + list((ROOT / "kernels").rglob("*.py")):
        names |= set(NAME.findall(path.read_text()))
    return names


def test_every_variable_the_code_reads_is_documented():
    missing = sorted(_read_in_code() - _documented())
    assert not missing, f"add these to docs/switches.md: {missing}"


def test_every_documented_variable_is_read():
    stale = sorted(_documented() - _read_in_code())
    assert not stale, f"docs/switches.md lists variables no code reads: {stale}"
