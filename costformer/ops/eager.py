"""Calling a fused op in plain eager code straight through to its implementation.

Every fused op is a ``torch.library`` custom op, so ``torch.compile``, ``opcheck``, fake tensors,
dispatch modes and autograd see one op with its fake implementation and its backward. In plain
eager code with no gradient to record, the dispatcher's layers add nothing but host time: an
autograd wrapper that calls the forward under no-grad, a redispatch, the
``torch._dynamo.disable`` wrapper around the implementation — about 70 µs a call on a 2-core CPU
(the implementation's own Python up to its kernel's launch is some 50 µs; ``benchmarks/host_path.py``), paid at each
of the ~80 fused calls of a CostFormer-PatchmatchNet forward, and at each fused backward of a training
step (autograd runs a backward formula with grad mode off). :func:`call` runs the implementation
directly when nothing can observe the difference, and the op otherwise:

  * no gradient is needed (grad mode off, or no input requires grad);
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


def direct_ok(op: CustomOpDef, args) -> bool:
    """Whether ``op(*args)`` may skip the dispatcher (module docstring). The ops take no tensor lists:
    only the arguments themselves are looked at."""
    if (torch.compiler.is_compiling() or torch.jit.is_tracing() or torch._C._len_torch_dispatch_stack()
            or torch._C._is_torch_function_mode_enabled() or torch._C._autograd._profiler_enabled()
            or op._backend_fns.keys() - {None} or op._disabled_kernel or torch._C._has_torch_function(args)):
        return False  # (the last: an argument with its own __torch_function__, an FX proxy say)
    grad = torch.is_grad_enabled()
    for t in args:
        if isinstance(t, torch.Tensor) and (type(t) not in _PLAIN or _is_wrapped(t) or (grad and t.requires_grad)):
            return False
    return True


def call(op: CustomOpDef, *args):
    """``op(*args)``, through its implementation directly where that is the same (module docstring)."""
    if direct_ok(op, args):
        return op._init_fn(*args)
    return op(*args)
