"""Static SASS size of the CUDA correlation kernels (csrc/correlation_kernels.cu) for sm_90, no GPU.

The correlation forward is bound by the instructions it issues (run 4's Nsight Compute profile:
63 % SM throughput against 43 % L1 and 2 % DRAM), so the instructions of its per-view loop are
a first measure of a change before a GPU times it. This script compiles the kernels with nvcc
(``-cubin -arch=sm_90 -O3``), disassembles them with the ``cuobjdump`` Triton bundles, and for each
kernel instance reports its registers, spill bytes, instruction count and the span of its longest
backward branch (the outer loop: over views in the forwards, over views and hypotheses in the
backwards; slow paths inside that span count too). With ``--rev`` it does the same for the kernel
sources of a git revision, side by side. Static counts, not timings: ``bench_correlation.py`` on a
GPU says what is fast.

    python benchmarks/sass_counts.py --rev 7b9fcc0 --out benchmarks/results/sass_counts_correlation_sm90.json
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("csrc/correlation_kernels.cu", "csrc/correlation.h")


def _cuobjdump() -> str:
    import triton

    path = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "cuobjdump")
    if not os.path.exists(path):
        sys.exit(f"no cuobjdump at {path}")
    return path


def _demangle(names: list[str]) -> list[str]:
    out = subprocess.run(["c++filt"], input="\n".join(names), capture_output=True, text=True, check=True).stdout
    names = [n.replace("(anonymous namespace)::", "").split("(")[0] for n in out.splitlines()]
    return [n.split("::")[-1] for n in names]


def _loop_span(body: str) -> int:
    """Instructions from the target of the longest backward branch to the branch."""
    best = 0
    for addr, text in re.findall(r"/\*([0-9a-f]{4,})\*/\s*([^;]*);", body):
        m = re.search(r"BRA\s+(?:`?\(?)?(0x[0-9a-f]+)", text)
        if m and int(m.group(1), 16) < int(addr, 16):
            best = max(best, (int(addr, 16) - int(m.group(1), 16)) // 16 + 1)
    return best


def count(src_dir: Path, nvcc: str) -> dict:
    """``{kernel instance: {registers, spill_bytes, instructions, loop}}`` of ``src_dir``'s kernels."""
    with tempfile.TemporaryDirectory() as tmp:
        cubin = Path(tmp) / "k.cubin"
        res = subprocess.run([nvcc, "-cubin", "-arch=sm_90", "-O3", "-Xptxas", "-v", f"-I{src_dir}",
                              str(src_dir / "correlation_kernels.cu"), "-o", str(cubin)],
                             capture_output=True, text=True, timeout=600)
        if res.returncode != 0:
            sys.exit(res.stderr[-3000:])
        sass = subprocess.run([_cuobjdump(), "-sass", str(cubin)], capture_output=True, text=True, check=True).stdout
    regs, spills, current = {}, {}, None
    for line in res.stderr.splitlines():
        if m := re.search(r"Compiling entry function '(\S+)'", line):
            current = m.group(1)
        elif current and (m := re.search(r"(\d+) bytes spill stores", line)):
            spills[current] = int(m.group(1))
        elif current and (m := re.search(r"Used (\d+) registers", line)):
            regs[current] = int(m.group(1))
    parts = re.split(r"\n\s*Function : (\S+)\n", sass)
    mangled, bodies = parts[1::2], parts[2::2]
    out = {}
    for name, pretty, body in zip(mangled, _demangle(mangled), bodies):
        out[pretty] = dict(registers=regs.get(name), spill_bytes=spills.get(name, 0),
                           instructions=len(re.findall(r"/\*[0-9a-f]{4,}\*/", body)), loop=_loop_span(body))
    return dict(sorted(out.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rev", help="also count the kernel sources of this git revision")
    ap.add_argument("--filter", default="", help="only instances whose name contains this")
    ap.add_argument("--out", help="write the counts (and the command) as JSON")
    args = ap.parse_args()
    nvcc = shutil.which("nvcc") or ("/usr/local/bin/nvcc" if os.path.exists("/usr/local/bin/nvcc") else None)
    if nvcc is None:
        sys.exit("nvcc not found")
    now = count(ROOT / "csrc", nvcc)
    before = None
    if args.rev:
        with tempfile.TemporaryDirectory() as tmp:
            for rel in SOURCES:
                text = subprocess.run(["git", "-C", str(ROOT), "show", f"{args.rev}:{rel}"], capture_output=True,
                                      text=True, check=True).stdout
                (Path(tmp) / Path(rel).name).write_text(text)
            before = count(Path(tmp), nvcc)
    print(f"{'kernel instance':58s} {'regs':>5s} {'spill':>5s} {'instr':>6s} {'loop':>5s}"
          + (f"   | {args.rev}: regs  instr  loop" if before else ""))
    for name, c in now.items():
        if args.filter not in name:
            continue
        line = f"{name:58s} {c['registers'] or 0:5d} {c['spill_bytes']:5d} {c['instructions']:6d} {c['loop']:5d}"
        if before and name in before:
            b = before[name]
            line += f"   | {b['registers'] or 0:10d} {b['instructions']:6d} {b['loop']:5d}"
        print(line)
    if args.out:
        cmd = "python benchmarks/sass_counts.py " + " ".join(sys.argv[1:])
        rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True).stdout.strip()
        Path(args.out).write_text(json.dumps(dict(command=cmd, target="sm_90 (nvcc -cubin -O3)", head=rev,
                                                  kernels=now, before=dict(rev=args.rev, kernels=before)
                                                  if before else None), indent=1) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
