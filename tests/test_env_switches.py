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
    """Full names, with the ``COSTFORMER_WA_…`` knobs written as ``_BM`` etc. and the table's
    ``COSTFORMER_WA_FWD``, ``_BWD``, ``_BLOCK`` shorthand expanded."""
    sec = _section()
    names = {n for n in NAME.findall(sec) if n + "_…" not in sec}  # "COSTFORMER_WA_…" names a family
    knobs = sec[sec.index("Launch knobs"):]
    names |= {"COSTFORMER_WA" + k for k in re.findall(r"`(_[A-Z0-9_]+)`", knobs)}
    for row in sec.splitlines():
        m = re.match(r"\| `(COSTFORMER_[A-Z0-9_]+)`((?:, `_[A-Z0-9_]+`)+)", row)
        if m:
            prefix = m.group(1).rsplit("_", 1)[0]
            names |= {prefix + k for k in re.findall(r"`(_[A-Z0-9_]+)`", m.group(2))}
    return names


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
