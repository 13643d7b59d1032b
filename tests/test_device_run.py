"""``benchmarks/device_run.sh`` asks for nothing its scripts do not take.

Device time is scarce and a call comes rarely: a misspelt flag or a renamed test would cost the
whole call. On the CPU, for every command line of the script (continuation lines joined):
the shell parses it, every benchmark script and test file it names exists, every ``--flag`` it
gives a benchmark script is in that script's ``--help``, and every pytest call collects at least
one GPU test.
"""
from __future__ import annotations

import re
import shlex
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "device_run.sh"


def _logical_lines() -> list[str]:
    """The script's lines with backslash continuations joined and comments dropped."""
    text = re.sub(r"\\\n\s*", " ", SCRIPT.read_text())
    return [ln.split(" # ")[0] for ln in text.splitlines() if not ln.lstrip().startswith("#")]


def _commands(prog: str) -> list[str]:
    """Every command line segment that runs ``prog`` up to its redirection, pipe or subshell end."""
    out = []
    for ln in _logical_lines():
        for m in re.finditer(re.escape(prog) + r"([^>|;&)]*)", ln):
            out.append(m.group(1))
    return out


@lru_cache(maxsize=None)
def _help(script: str) -> str:
    run = subprocess.run([sys.executable, str(ROOT / script), "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, f"{script} --help failed:\n{run.stderr[-2000:]}"
    return run.stdout


def test_the_shell_parses_it():
    run = subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def test_every_named_file_exists():
    text = SCRIPT.read_text()
    named = set(re.findall(r"\b((?:benchmarks|tests)/[A-Za-z0-9_]+\.py)\b", text))
    assert named, "the script names no file: the pattern is wrong"
    missing = sorted(p for p in named if not (ROOT / p).is_file())
    assert not missing, missing


def _benchmark_invocations() -> list[tuple[str, list[str]]]:
    calls = []
    for ln in _logical_lines():
        for m in re.finditer(r"python (benchmarks/[A-Za-z0-9_]+\.py)([^>|;&)]*)", ln):
            flags = re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", m.group(2))
            calls.append((m.group(1), flags))
    return calls


def test_the_script_runs_many_benchmarks():
    assert len(_benchmark_invocations()) >= 5, "too few benchmark calls found: the pattern is wrong"


def _unknown_flags(script: str, flags: list[str]) -> list[str]:
    """The flags of ``flags`` that ``script --help`` does not list."""
    accepted = set(re.findall(r"(--[a-z][a-z0-9-]*)", _help(script)))
    return [f for f in flags if f not in accepted]


@pytest.mark.parametrize("script", sorted({s for s, flags in _benchmark_invocations() if flags}))
def test_every_benchmark_flag_is_one_the_script_takes(script):
    unknown = {f for name, flags in _benchmark_invocations() if name == script for f in _unknown_flags(script, flags)}
    assert not unknown, sorted(unknown)


def test_a_misspelt_flag_would_be_caught():
    """The check above can fail: of a real flag and a misspelt one, it names the misspelt one."""
    assert _unknown_flags("benchmarks/bench_correlation.py", ["--quick", "--quik", "--cases"]) == ["--quik"]


def _pytest_calls() -> list[list[str]]:
    return [shlex.split(seg) for seg in _commands("python -m pytest")]


def _selection(args: list[str]) -> tuple[str, ...]:
    """The call's ``-m`` and ``-k`` options: what narrows the tests its files hold."""
    out = []
    for opt in ("-m", "-k"):
        if opt in args:
            out += [opt, args[args.index(opt) + 1]]
    return tuple(out)


def test_every_pytest_call_collects_gpu_tests():
    """One collection per distinct ``-m``/``-k`` selection (each a pytest start-up of about five
    seconds), and every call's files hold at least one selected test."""
    calls = _pytest_calls()
    assert len(calls) >= 3, "fewer pytest calls than the script has: the pattern is wrong"
    groups: dict[tuple[str, ...], list[list[str]]] = {}
    for args in calls:
        groups.setdefault(_selection(args), []).append([a for a in args if a.startswith("tests/")])
    for selection, file_lists in groups.items():
        files = sorted({f for fl in file_lists for f in fl})
        run = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:xdist", *selection, *files],
                             cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, (selection, run.stdout[-1500:], run.stderr[-1500:])
        collected = [ln.split("::")[0] for ln in run.stdout.splitlines() if "::" in ln]
        for fl in file_lists:
            assert fl and any(c in fl for c in collected), (selection, fl, run.stdout[-1500:])
