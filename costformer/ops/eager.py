"""Calling a fused op in plain eager code straight through to its implementation.

Every fused op is a ``torch.library`` custom op, so ``torch.compile``, ``opcheck``, fake tensors,
dispatch modes and autograd see one op with its fake implementation and its backward. In plain
eager code with no gradient to record, the dispatcher's layers add nothing but host time: an
autograd wrapper that calls the forward under no-grad, a redispatch, the
``torch._dynamo.disable`` wrapper around the implementation — about 70 µs a call on a 2-core CPU
(the implementation's own Python up to its kernel's launch is some 50 µs; ``benchmarks/host_path.py``), paid at each
of the ~80 fused calls of a CostFormer-PatchmatchNet forward, and at each fused backward of a training
step (autograd runs a backward formula with grad mode off). :func:`call` runs the implementation
directly when nothing can observe the difference, and the op otherwise. With no gradient to record
(grad mode off, or no input requires grad) it calls the implementation; with one, a plain
``torch.autograd.Function`` of the op's own implementation, ``setup_context`` and ``backward`` (the
Function the dispatcher generates, without its redispatch; the op must have its autograd formula
and be given every argument). Either way only where:

  * not under ``torch.compile``, ``torch.jit`` tracing or a functorch transform (vmap, grad);
  * no ``TorchDispatchMode`` or ``TorchFunctionMode`` active (fake tensors, FLOP counters,
    ``with torch.device(...)``), no tensor subclass among the inputs (``nn.Parameter`` aside) and
    no argument with a ``__torch_function__`` of its own (an FX proxy);
  * the autograd profiler is off, so profiles keep the op's name (``costformer::attention_block``);
  * the op has no kernel registered per device (``register_kernel``) and none disabled: its one
    implementation is the function it was defined with.

The implementation is the same function either way, so the results are bit for bit the same
(tested).
"""
from __future__ import annotations

import torch
from torch._library.custom_ops import CustomOpDef

_PLAIN = (torch.Tensor, torch.nn.Parameter)
_is_wrapped = torch._C._functorch.is_functorch_wrapped_tensor


def quiet(op: CustomOpDef) -> bool:
    """The conditions of the module docstring that do not depend on the arguments."""
    return not (torch.compiler.is_compiling() or torch.jit.is_tracing() or torch._C._len_torch_dispatch_stack()
                or torch._C._is_torch_function_mode_enabled() or torch._C._autograd._profiler_enabled()
                or op._backend_fns.keys() - {None} or op._disabled_kernel)


def plain(t) -> bool:
    """``t`` is no tensor, or a plain (unwrapped) ``Tensor`` / ``Parameter``."""
    return not isinstance(t, torch.Tensor) or (type(t) in _PLAIN and not _is_wrapped(t))


def _unobserved(op: CustomOpDef, args) -> bool:
    """Nothing but plain eager code can see ``op(*args)`` (module docstring, every condition but the
    gradient's). The ops take no tensor lists: only the arguments themselves are looked at."""
    if not quiet(op) or torch._C._has_torch_function(args):
        return False  # (the last: an argument with its own __torch_function__, an FX proxy say)
    return all(map(plain, args))


def _records_grad(args) -> bool:
    return torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad for t in args)


def direct_ok(op: CustomOpDef, args) -> bool:
    """Whether ``op(*args)`` may skip the dispatcher: unobserved and no gradient to record."""
    return _unobserved(op, args) and not _records_grad(args)


def direct_autograd_ok(op: CustomOpDef, args) -> bool:
    """Whether ``op(*args)``, with a gradient to record, may skip the dispatcher: unobserved, the op
    has its autograd formula and every argument is given (the formula sees the inputs the dispatcher
    would pass)."""
    if not (_unobserved(op, args) and _records_grad(args)):  # first: torch.compile cannot trace a schema
        return False
    schema = op._opoverload._schema
    return (op._backward_fn is not None and len(args) == len(schema.arguments)
            and not any(a.kwarg_only for a in schema.arguments))


_FUNCTIONS: dict = {}


def _autograd_function(op: CustomOpDef) -> type:
    """A plain ``torch.autograd.Function`` of ``op``: its implementation forward, its registered
    ``setup_context`` and ``backward`` (what the dispatcher's generated Function runs, without the
    redispatch)."""
    fn = _FUNCTIONS.get(op)
    if fn is None:
        def forward(ctx, *args):
            out = op._init_fn(*args)
            if op._setup_context_fn is not None:
                op._setup_context_fn(ctx=ctx, inputs=args, output=out)
            return out

        def backward(ctx, *grads):
            return op._backward_fn(ctx, *grads)

        fn = _FUNCTIONS[op] = type(f"Direct_{op._namespace}_{op._name}", (torch.autograd.Function,),
                                   {"forward": staticmethod(forward), "backward": staticmethod(backward)})
    return fn


def call(op: CustomOpDef, *args):
    """``op(*args)``, through its implementation directly where that is the same (module docstring)."""
    if direct_ok(op, args):
        return op._init_fn(*args)
    if direct_autograd_ok(op, args):
        return _autograd_function(op).apply(*args)
    return op(*args)


def call_known_plain(op: CustomOpDef, *args):
    """:func:`call` for arguments whose caller knows that every tensor among them is plain (:func:`plain`)
    and that no gradient is recorded (``costformer.ops.prepared``'s signature says both): only the
    global conditions are looked at."""
    return op._init_fn(*args) if quiet(op) else op(*args)
