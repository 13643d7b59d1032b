"""Launching a Triton kernel that has already run with arguments of the same specialization, without
``JITFunction.run``'s per-call work. Installed as ``costformer._kernels.launch``.

``launch(kernel, grid, *args, **constexprs_and_options)`` is ``kernel[grid](*args, **kw)``. The first call
of a specialization goes through Triton (which compiles or loads the kernel and launches it) and keeps
the compiled kernel's launcher. A later call whose arguments specialize the same way calls that launcher
directly: the argument binding, the cache-key string, the globals check and the launch-metadata step of
``JITFunction.run`` are skipped. On an H100's host ``JITFunction.run`` took ~47 µs a launch and a kept
launch ~20 µs less than it (``benchmarks/host_path.py --device cuda``, ``docs/performance.md``).

The key is at least as fine as Triton's own specialization (``specialize_impl`` and the CUDA backend's
``specialize_extra``), so a kept launcher only ever runs arguments its kernel was compiled for:

* a tensor: its dtype and whether its address is a multiple of 16;
* an int: whether it is 1, whether it is a multiple of 16, and its integer range (i32 / i64 / u64);
* a bool, a float, None: their type;
* every keyword (constexprs, ``num_warps``, ``num_stages``, …): its value;
* the current CUDA device.

Anything else among the positional arguments (a tuple, a dtype, a descriptor) and any launch hook of
Triton's that would run (a profiler such as proton) take Triton's own path every time. Positional arguments are
the kernel's leading parameters in order; the rest (constexprs, defaulted parameters) are keywords or
their defaults. Under ``TRITON_INTERPRET=1`` kernels are Triton's interpreted functions and always take
Triton's path. The kept launcher reads the current stream at each call, so launches inside a CUDA
graph's capture go to the capture stream as Triton's would. Triton's compile-time knobs (``debug``,
instrumentation) are those of the specialization's first launch: changing them later recompiles nothing
that is kept (:func:`clear_kept_launchers` does).
"""
from __future__ import annotations

import inspect

import torch
from triton.runtime.jit import JITFunction

try:  # Triton >= 3.4
    from triton import knobs as _knobs
except ImportError:  # pragma: no cover - older Triton: no hooks to honour
    _knobs = None

_I32 = (-(2 ** 31), 2 ** 31 - 1)
_I64_MAX = 2 ** 63 - 1
_OPTIONS = {"num_warps", "num_stages", "num_ctas", "maxnreg", "enable_fp_fusion", "launch_cooperative_grid",
            "launch_pdl", "debug", "num_buffers_warp_spec", "num_consumer_groups", "reg_dec_producer",
            "reg_inc_consumer"}


def _hooked(hook) -> bool:
    """Whether a launch hook of Triton's knobs would run: set, and where it is a chain of hooks
    (``HookChain``, Triton >= 3.5: never None), not empty."""
    return hook is not None and bool(getattr(hook, "calls", True))


class _Unkeyable(Exception):
    """An argument this module does not key: the launch takes Triton's path."""


def _arg_key(a):
    """The part of one positional argument that Triton's specialization reads."""
    cls = a.__class__
    if cls is torch.Tensor or isinstance(a, torch.Tensor):
        return (a.dtype, a.data_ptr() & 15 == 0)
    if cls is bool:
        return bool
    if cls is int:
        return (a == 1, a & 15 == 0, 0 if _I32[0] <= a <= _I32[1] else (1 if a <= _I64_MAX else 2))
    if cls is float:
        return float
    if a is None:
        return None
    raise _Unkeyable(cls)


class _Kept:
    """One specialization's launcher: the compiled kernel's ``run``, its function handle and packed
    metadata, and the parameters after the positional ones (keywords or defaults) in order."""

    __slots__ = ("run", "function", "metadata", "tail")

    def __init__(self, compiled, tail):
        self.run = compiled.run  # initialises the handles (loads the module) once
        self.function = compiled.function
        self.metadata = compiled.packed_metadata
        self.tail = tail


class _Kernel:
    """What a kernel's launches need once: its parameters' names and defaults, the index of its first
    constexpr parameter (positional arguments from there are keyed by value) and its kept launchers."""

    __slots__ = ("kernel", "names", "defaults", "first_constexpr", "kept")

    def __init__(self, kernel: JITFunction):
        self.kernel = kernel
        sig = inspect.signature(kernel.fn)
        self.names = list(sig.parameters)
        self.defaults = {k: p.default for k, p in sig.parameters.items() if p.default is not inspect.Parameter.empty}
        flags = [p.is_constexpr for p in kernel.params]
        self.first_constexpr = flags.index(True) if True in flags else len(flags)
        self.kept: dict = {}

    def tail(self, n_args: int, kwargs: dict) -> tuple:
        """The values of the parameters after the first ``n_args``, from ``kwargs`` or the defaults;
        raises ``_Unkeyable`` for a keyword that is neither a later parameter nor an option, or a
        tensor given as a keyword (keys hold keywords by value)."""
        lead = self.names[:n_args]
        for k, v in kwargs.items():
            if k in lead or (k not in self.names and k not in _OPTIONS) or isinstance(v, torch.Tensor):
                raise _Unkeyable(k)
        try:
            return tuple(kwargs[k] if k in kwargs else self.defaults[k] for k in self.names[n_args:])
        except KeyError as missing:
            raise _Unkeyable(f"no value for {missing}") from None


_KERNELS: dict = {}  # id(kernel) → _Kernel
_MAX_KEPT = 4096  # a kernel's kept launchers; past it (positional values after a constexpr that keep
# changing), new specializations take Triton's path


def launch(kernel, grid, *args, **kwargs) -> None:
    """``kernel[grid](*args, **kwargs)``, through a kept launcher where one fits (module docstring).
    ``grid``: a tuple of 1 to 3 ints."""
    if kernel.__class__ is not JITFunction and not isinstance(kernel, JITFunction):
        kernel[grid](*args, **kwargs)  # the interpreter, an autotuner
        return
    if _knobs is not None and (_hooked(_knobs.runtime.launch_enter_hook) or _hooked(_knobs.runtime.launch_exit_hook)):
        kernel[grid](*args, **kwargs)
        return
    info = _KERNELS.get(id(kernel))
    if info is None:
        info = _KERNELS[id(kernel)] = _Kernel(kernel)
    device = torch._C._cuda_getDevice()
    k = info.first_constexpr
    try:
        if len(args) > k and any(isinstance(a, torch.Tensor) for a in args[k:]):
            raise _Unkeyable("a tensor where the key holds values")
        key = (device, tuple(map(_arg_key, args[:k])), args[k:], tuple(kwargs.items()))
        kept = info.kept.get(key)
    except (_Unkeyable, TypeError):  # TypeError: an unhashable value
        kernel[grid](*args, **kwargs)
        return
    if kept is None:
        compiled = kernel[grid](*args, **kwargs)
        if compiled is not None and len(info.kept) < _MAX_KEPT:
            try:
                info.kept[key] = _Kept(compiled, info.tail(len(args), kwargs))
            except _Unkeyable:
                pass
        return
    n = len(grid)
    kept.run(grid[0], grid[1] if n > 1 else 1, grid[2] if n > 2 else 1,
             torch._C._cuda_getCurrentRawStream(device), kept.function, kept.metadata, None, None, None,
             *args, *kept.tail)


def kept_launchers() -> int:
    """How many specializations have a kept launcher (tests, benchmarks)."""
    return sum(len(i.kept) for i in _KERNELS.values())


def clear_kept_launchers() -> None:
    """Forget every kept launcher: the next launch of each goes through Triton again."""
    _KERNELS.clear()
