"""One backend switch for every op.

Backends:
  ``reference``  pure PyTorch, runs anywhere, the truth every kernel is tested against;
  ``triton``     fused Triton kernels (a CUDA GPU, or the CPU under ``TRITON_INTERPRET=1``);
  ``cuda``       fused CUDA C++ kernels from ``csrc/`` (compiled on first use);
  ``auto``       the fused implementation on a GPU when one exists for the op and the inputs,
                 the reference elsewhere.

The choice comes from, in order: ``with use_backend(...):`` / ``set_backend(...)`` in code, then the
environment variable ``COSTFORMER_BACKEND``, then ``auto``. ``use_backend`` is a context manager
only: a bare ``use_backend("triton")`` statement changes nothing, and warns so when it is dropped.

Each op registers its implementations with :func:`register` together with a ``can_run``
function that returns ``None`` when the implementation serves the given inputs and a reason
string when it does not. An explicitly requested backend that cannot run raises
:class:`BackendUnavailable` with that reason; ``auto`` silently moves on to the next candidate.
An op that has no implementation at all for the requested backend runs its reference (with a
one-time warning), so one switch serves a whole model whose ops have different fused backends.
"""
from __future__ import annotations

import contextlib
import threading
import warnings
from dataclasses import dataclass
from typing import Callable, Optional

from .environment import getenv

BACKENDS = ("auto", "reference", "triton", "cuda")
ENV_VAR = "COSTFORMER_BACKEND"

# The backend set in code, per thread. (A thread-local rather than a contextvars.ContextVar, which
# torch.compile cannot trace: asyncio tasks of one thread share it.)
_state = threading.local()


class BackendUnavailable(RuntimeError):
    """An explicitly requested backend cannot run the op on the given inputs."""


@dataclass
class Implementation:
    fn: Callable
    can_run: Callable[..., Optional[str]]


# op name -> backend name -> implementation
_REGISTRY: dict[str, dict[str, Implementation]] = {}
_WARNED: set[str] = set()
# op name -> order in which `auto` tries fused backends on a GPU
_AUTO_ORDER: dict[str, tuple[str, ...]] = {}
# op name -> fn(*args, **kwargs) giving the order for these inputs (measured), or None
_AUTO_CHOOSER: dict[str, Callable[..., Optional[tuple[str, ...]]]] = {}


def _check(name: str) -> str:
    name = name.strip().lower()
    if name not in BACKENDS:
        raise ValueError(f"unknown costformer backend {name!r}; choose one of {', '.join(BACKENDS)}")
    return name


def get_backend() -> str:
    """The backend requested now (``auto`` unless code or the environment says otherwise)."""
    override = getattr(_state, "backend", None)
    if override is not None:
        return override
    env = getenv(ENV_VAR)
    if env:
        try:
            return _check(env)
        except ValueError as e:
            raise ValueError(f"environment variable {ENV_VAR}={env!r}: {e}") from None
    return "auto"


def set_backend(name: Optional[str]) -> None:
    """Set the backend for this thread; ``None`` returns to the environment / ``auto``."""
    _state.backend = None if name is None else _check(name)


class use_backend(contextlib.ContextDecorator):
    """Context manager: run the enclosed ops with backend ``name`` (``with use_backend("triton"): ...``).

    Called without ``with`` it does nothing, so an object dropped without ever being entered warns
    (``set_backend(name)`` is the statement form). The backend it sets is its thread's alone (asyncio
    tasks of one thread share it); as a decorator each call enters a fresh copy, so calls in several
    threads at once each restore their own backend."""

    def __init__(self, name: str):
        self.name = _check(name)  # (a refused name leaves no _entered: nothing to warn about)
        self._previous: list = []
        self._entered = False

    def __enter__(self) -> None:
        self._entered = True
        self._previous.append(getattr(_state, "backend", None))
        set_backend(self.name)

    def __exit__(self, *exc) -> None:
        _state.backend = self._previous.pop()

    def __call__(self, func):  # as a decorator: each call of ``func`` enters a fresh copy
        self._entered = True
        return super().__call__(func)

    def _recreate_cm(self):
        fresh = use_backend(self.name)
        fresh._entered = True
        return fresh

    def __del__(self):
        if not getattr(self, "_entered", True):
            warnings.warn(f"costformer.use_backend({self.name!r}) was never entered, so it changed nothing: it is a "
                          f"context manager (with costformer.use_backend({self.name!r}): ...); "
                          f"costformer.set_backend({self.name!r}) sets the backend", stacklevel=2)


def register(op: str, backend: str, fn: Callable, can_run: Callable[..., Optional[str]]) -> None:
    """Register ``fn`` as the ``backend`` implementation of ``op``."""
    _REGISTRY.setdefault(op, {})[_check(backend)] = Implementation(fn, can_run)


def set_auto_order(op: str, order: tuple[str, ...]) -> None:
    """Fused backends that ``auto`` tries for ``op`` on a GPU, fastest first."""
    _AUTO_ORDER[op] = tuple(_check(b) for b in order)


def set_auto_chooser(op: str, chooser: Callable[..., Optional[tuple[str, ...]]]) -> None:
    """``chooser(*args, **kwargs)`` returns the order ``auto`` tries for these inputs (e.g. from
    measurements, :mod:`costformer.ops.auto_table`), or ``None`` for the :func:`set_auto_order` one."""
    _AUTO_CHOOSER[op] = chooser


def auto_order(op: str, *args, **kwargs) -> tuple[str, ...]:
    """The fused backends ``auto`` tries for ``op`` on these (GPU) inputs, in order."""
    chooser = _AUTO_CHOOSER.get(op)
    order = chooser(*args, **kwargs) if chooser is not None else None
    return tuple(order) if order else _AUTO_ORDER.get(op, ("cuda", "triton"))


def available(op: str) -> tuple[str, ...]:
    """Backends registered for ``op``."""
    return tuple(_REGISTRY.get(op, {}))


def resolve(op: str, *args, backend: Optional[str] = None, **kwargs) -> tuple[str, Callable]:
    """Pick the implementation of ``op`` for these inputs; returns ``(backend, fn)``."""
    impls = _REGISTRY.get(op)
    if not impls or "reference" not in impls:
        raise KeyError(f"op {op!r} has no reference implementation registered")
    requested = _check(backend) if backend is not None else get_backend()
    if requested == "auto":
        on_gpu = any(getattr(a, "is_cuda", False) for a in args)
        if on_gpu:
            for name in auto_order(op, *args, **kwargs):
                impl = impls.get(name)
                if impl is not None and impl.can_run(*args, **kwargs) is None:
                    return name, impl.fn
        return "reference", impls["reference"].fn
    impl = impls.get(requested)
    if impl is None:
        # A whole model runs under one switch, and not every op has every fused backend
        # (window attention has no CUDA C++ kernel): such ops run their reference, said once.
        if op not in _WARNED:
            _WARNED.add(op)
            warnings.warn(f"costformer op {op!r} has no {requested!r} backend (it has {', '.join(impls)}); "
                          f"running its reference", stacklevel=3)
        return "reference", impls["reference"].fn
    reason = impl.can_run(*args, **kwargs)
    if reason is not None:
        raise BackendUnavailable(f"costformer op {op!r}: backend {requested!r} cannot run here: {reason}")
    return requested, impl.fn


def always(*args, **kwargs) -> Optional[str]:
    """``can_run`` for implementations that serve every input (the references)."""
    return None
