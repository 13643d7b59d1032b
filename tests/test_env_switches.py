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


def test_the_hot_paths_read_the_environment_as_os_environ_does(monkeypatch):
    """``costformer.environment.getenv`` gives ``os.environ.get``'s value, default included, after
    assignments and deletions (monkeypatch's, as a user's ``os.environ[...] = ...``), for a value
    outside ASCII too, and reads the replacement where ``os.environ`` itself was replaced."""
    import os

    from costformer.environment import getenv

    name = "COSTFORMER_TEST_GETENV_SWITCH"
    monkeypatch.delenv(name, raising=False)
    assert getenv(name) is None and getenv(name, "1") == "1"
    for value in ("0", "", "triton", "ünï"):
        monkeypatch.setenv(name, value)
        assert getenv(name) == os.environ.get(name) == value
    monkeypatch.delenv(name)
    assert getenv(name, "x") == "x"
    monkeypatch.setattr(os, "environ", {name: "replaced"})
    assert getenv(name) == "replaced"
