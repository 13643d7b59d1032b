"""The kept launchers of ``costformer._kernels.launch`` against Triton's own launch.

CPU: the key separates every argument Triton's specialization separates (dtype, 16-byte alignment,
ints 1 / multiples of 16 / integer range, bool against int, float, None) and refuses what it does not
know; the parameters after the positional ones come from the keywords or the defaults, and a tensor
or an unknown keyword is refused; only a launch hook that would run (not an empty chain) sends a
launch through Triton; under TRITON_INTERPRET=1 ``launch`` runs the kernel as
``kernel[grid]`` and keeps nothing. GPU (pytest -m gpu): a kernel launched through its kept launcher
over changing alignments, sizes (1, multiples of 16, others), dtypes and constexprs gives the same
output as Triton's launch, and a kept launch inside a CUDA graph's capture and on a side stream
runs where Triton's would.
"""
from __future__ import annotations

import os

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

import triton  # noqa: E402
import triton.language as tl  # noqa: E402
from triton.runtime.jit import JITFunction  # noqa: E402

from costformer.ops.triton_kernels import kernel_package  # noqa: E402

kernel_package()  # kernels/ as costformer._kernels in a source checkout too
from costformer._kernels import launch as launch_mod  # noqa: E402
from costformer._kernels.launch import _arg_key, _Kernel, _Unkeyable, launch  # noqa: E402

from conftest import interpreter_only as interp  # noqa: E402


@triton.jit
def _scaled_add_kernel(x_ptr, y_ptr, out_ptr, n, alpha, SQUARE: tl.constexpr, BLOCK: tl.constexpr = 64):
    """out = alpha·x + y (x² with SQUARE) over n elements."""
    offs = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    m = offs < n
    x = tl.load(x_ptr + offs, mask=m).to(tl.float32)
    if SQUARE:
        x = x * x
    y = tl.load(y_ptr + offs, mask=m).to(tl.float32)
    tl.store(out_ptr + offs, (alpha * x + y).to(out_ptr.dtype.element_ty), mask=m)


def _reference(x, y, alpha, square):
    xf = x.float()
    return (alpha * (xf * xf if square else xf) + y.float()).to(x.dtype)


def _grid(n, block=64):
    return (triton.cdiv(n, block),)


# ------------------------------------------------------------------------------------------------ CPU
def test_key_separates_what_triton_specializes():
    base = torch.randn(64)
    keys = {
        "f32 aligned": _arg_key(base),
        "f32 off by 4 bytes": _arg_key(base[1:]),
        "bf16 aligned": _arg_key(base.bfloat16()),
        "int 1": _arg_key(1),
        "int 16": _arg_key(16),
        "int 17": _arg_key(17),
        "int 2**31": _arg_key(2 ** 31),
        "int 2**63": _arg_key(2 ** 63),
        "bool": _arg_key(True),
        "float": _arg_key(1.0),
        "None": _arg_key(None),
    }
    assert len(set(keys.values())) == len(keys), keys
    assert _arg_key(base[4:]) == keys["f32 aligned"]  # 16 bytes on: the same specialization
    assert _arg_key(32) == keys["int 16"] and _arg_key(33) == keys["int 17"]
    assert _arg_key(-(2 ** 31) + 1) == _arg_key(7) == _arg_key(2 ** 31 - 1)  # i32 at both ends
    assert _arg_key(2.5) == keys["float"]  # floats are not specialized by value
    for odd in [(1, 2), torch.float32, "tf32", 3 + 0j]:
        with pytest.raises(_Unkeyable):
            _arg_key(odd)


def _plain_jit():
    """The test kernel as a compiled-path JITFunction, whatever TRITON_INTERPRET says (nothing runs)."""
    fn = getattr(_scaled_add_kernel, "fn", _scaled_add_kernel)
    return JITFunction(fn)


def test_parameters_after_the_positional_ones():
    info = _Kernel(_plain_jit())
    assert info.names == ["x_ptr", "y_ptr", "out_ptr", "n", "alpha", "SQUARE", "BLOCK"]
    assert info.first_constexpr == 5
    assert info.tail(5, {"SQUARE": True}) == (True, 64)  # BLOCK from its default
    assert info.tail(5, {"SQUARE": False, "BLOCK": 128, "num_warps": 2}) == (False, 128)
    assert info.tail(6, {}) == (64,)
    for bad in [{"n": 3, "SQUARE": True},  # a positional parameter again
                {"SQUARE": True, "GRID": 3},  # neither a parameter nor an option
                {"SQUARE": torch.ones(1)}]:  # a tensor: keys hold keywords by value
        with pytest.raises(_Unkeyable):
            info.tail(5, bad)
    with pytest.raises(_Unkeyable):
        info.tail(5, {})  # SQUARE has no default


def test_only_hooks_that_would_run_take_tritons_path():
    from costformer._kernels.launch import _hooked

    assert not _hooked(None)
    assert _hooked(lambda *a: None)
    try:
        from triton.knobs import HookChain
    except ImportError:  # Triton < 3.5: hooks are plain callables or None
        return
    chain = HookChain()
    assert not _hooked(chain)
    chain.add(print)
    assert _hooked(chain)


@interp
def test_interpreter_takes_tritons_path():
    launch_mod.clear_kept_launchers()
    x, y = torch.randn(100), torch.randn(100)
    for square in (False, True):
        out = torch.empty(100)
        launch(_scaled_add_kernel, _grid(100), x, y, out, 100, 0.5, SQUARE=square)
        torch.testing.assert_close(out, _reference(x, y, 0.5, square))
    assert launch_mod.kept_launchers() == 0


# ------------------------------------------------------------------------------------------------ GPU
def _count_triton_launches(monkeypatch) -> list:
    """From here on, ``JITFunction.run`` (Triton's own launch) counts its calls into the list returned."""
    calls = [0]
    run = JITFunction.run

    def counted(self, *args, **kwargs):
        calls[0] += 1
        return run(self, *args, **kwargs)

    monkeypatch.setattr(JITFunction, "run", counted)
    return calls


@pytest.mark.gpu
def test_kept_launcher_matches_tritons_launch(monkeypatch):
    launch_mod.clear_kept_launchers()
    torch.manual_seed(1)
    buf = torch.randn(4096, device="cuda")
    cases = []
    for dtype in (torch.float32, torch.bfloat16):
        src = buf.to(dtype)
        for off in (0, 1, 8):  # 16-byte aligned, then not (fp32 +4 bytes, bf16 +2 / +16 bytes)
            for n in (1, 16, 1000, 1024, 1003):
                for square in (False, True):
                    cases.append((src[off:off + n], src[2048 + off:2048 + off + n], n, square))
    for rounds in range(2):  # the second round runs every case from a kept launcher
        for x, y, n, square in cases:
            alpha = 0.25 + n / 4096.0
            out = torch.empty(n, device="cuda", dtype=x.dtype)
            tritons = _count_triton_launches(monkeypatch)
            launch(_scaled_add_kernel, _grid(n), x, y, out, n, alpha, SQUARE=square)
            if rounds == 1:
                assert tritons[0] == 0, "a second launch of the same specialization went through JITFunction.run"
            monkeypatch.undo()
            want = torch.empty_like(out)
            _scaled_add_kernel[_grid(n)](x, y, want, n, alpha, SQUARE=square)
            torch.testing.assert_close(out, want, rtol=0, atol=0)
            torch.testing.assert_close(out, _reference(x, y, alpha, square))
        if rounds == 0:
            kept = launch_mod.kept_launchers()
    assert launch_mod.kept_launchers() == kept  # the second round kept nothing new
    assert 2 <= kept <= len(cases)
    out = torch.empty(300, device="cuda")  # a keyword constexpr that differs is a specialization of its own
    x, y = buf[:300], buf[300:600]
    launch(_scaled_add_kernel, _grid(300, 128), x, y, out, 300, 1.5, SQUARE=False, BLOCK=128)
    launch(_scaled_add_kernel, _grid(300, 128), x, y, out, 300, 1.5, SQUARE=False, BLOCK=128)
    torch.testing.assert_close(out, _reference(x, y, 1.5, False))


@pytest.mark.gpu
def test_kept_launcher_in_a_graph_and_on_a_side_stream():
    launch_mod.clear_kept_launchers()
    n = 5000
    x, y = torch.randn(n, device="cuda"), torch.randn(n, device="cuda")
    out = torch.empty(n, device="cuda")
    launch(_scaled_add_kernel, _grid(n), x, y, out, n, 2.0, SQUARE=True)  # kept from here
    assert launch_mod.kept_launchers() == 1
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(3):
            launch(_scaled_add_kernel, _grid(n), x, y, out, n, 2.0, SQUARE=True)
        torch.cuda.synchronize()
    torch.testing.assert_close(out, _reference(x, y, 2.0, True))
    graph = torch.cuda.CUDAGraph()
    out.zero_()
    with torch.cuda.graph(graph):
        launch(_scaled_add_kernel, _grid(n), x, y, out, n, 3.0, SQUARE=True)
    torch.cuda.synchronize()
    assert out.abs().max().item() == 0  # captured, not run
    x.copy_(torch.randn(n, device="cuda"))
    graph.replay()
    torch.cuda.synchronize()
    torch.testing.assert_close(out, _reference(x, y, 3.0, True))
