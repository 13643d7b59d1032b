"""costformer.ops.eager: a fused op called in plain eager code goes straight to its implementation
(with a gradient to record, inside a plain autograd Function of its own formula); under fake
tensors, dispatch or function modes, functorch transforms, the profiler or for tensor subclasses it
goes through the dispatcher — and the results are the same either way (a test op here, the fused
attention block and a training step through the fused BatchNorm under Triton's interpreter)."""
from __future__ import annotations

import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.utils._python_dispatch import TorchDispatchMode

from costformer.backend import use_backend
from costformer.ops import attention_block, bias_table_size, eager
from costformer.ops import transformer_block as tb


@torch.library.custom_op("costformer_test::affine", mutates_args=())
def _affine(x: torch.Tensor, w: torch.Tensor, shift: float) -> torch.Tensor:
    return x * w + shift


@_affine.register_fake
def _(x, w, shift):
    return torch.empty_like(x)


_affine.register_autograd(lambda ctx, g: (g * ctx.w, g * ctx.x, None),
                          setup_context=lambda ctx, inputs, output: setattr(ctx, "w", inputs[1]) or setattr(ctx, "x", inputs[0]))


@pytest.fixture
def direct_calls(monkeypatch):
    """Counts the calls that skip the dispatcher (the dispatcher calls its own copy of the function)."""
    calls = []
    fn = _affine._init_fn

    def spy(*args):
        calls.append(args)
        return fn(*args)

    monkeypatch.setattr(_affine, "_init_fn", spy)
    return calls


def _inputs(requires_grad=False):
    x = torch.randn(4, 5, requires_grad=requires_grad)
    w = torch.nn.Parameter(torch.randn(4, 5), requires_grad=requires_grad)
    return x, w


def test_no_grad_goes_straight_to_the_implementation_with_the_same_result(direct_calls):
    x, w = _inputs(requires_grad=True)
    with torch.no_grad():
        got = eager.call(_affine, x, w, 0.5)
    assert len(direct_calls) == 1
    torch.testing.assert_close(got, _affine(x, w, 0.5), rtol=0, atol=0)
    x2, w2 = _inputs()
    eager.call(_affine, x2, w2, 0.5)  # grad mode on, nothing requires grad
    assert len(direct_calls) == 2


def test_a_gradient_to_record_runs_the_ops_own_formula_directly(direct_calls):
    x, w = _inputs(requires_grad=True)
    y = eager.call(_affine, x, w, 0.5)
    assert len(direct_calls) == 1 and y.grad_fn is not None and "Direct" in type(y.grad_fn).__name__
    y.sum().backward()
    torch.testing.assert_close(x.grad, w.detach(), rtol=0, atol=0)
    torch.testing.assert_close(w.grad, x.detach(), rtol=0, atol=0)
    x2, w2 = x.detach().clone().requires_grad_(True), torch.nn.Parameter(w.detach().clone())
    _affine(x2, w2, 0.5).sum().backward()  # through the dispatcher: the same gradients, bit for bit
    assert torch.equal(x2.grad, x.grad) and torch.equal(w2.grad, w.grad)


@torch.library.custom_op("costformer_test::no_formula", mutates_args=())
def _no_formula(x: torch.Tensor) -> torch.Tensor:
    return x * 2


def test_an_op_without_a_formula_or_with_defaults_left_out_goes_through_the_dispatcher():
    x, _ = _inputs(requires_grad=True)
    assert not eager.direct_autograd_ok(_no_formula, (x,))  # the dispatcher says it has no formula
    assert eager.direct_autograd_ok(_affine, (x, x, 0.5)) and not eager.direct_autograd_ok(_affine, (x, x))
    with torch.no_grad():
        assert not eager.direct_autograd_ok(_affine, (x, x, 0.5))  # nothing to record: direct_ok's case


class _Count(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops.append(str(func))
        return func(*args, **(kwargs or {}))


def test_modes_fake_tensors_and_the_profiler_see_the_op(direct_calls):
    x, w = _inputs()
    with _Count() as mode:
        eager.call(_affine, x, w, 0.5)
    assert any("costformer_test.affine" in op for op in mode.ops), mode.ops
    with FakeTensorMode() as fake:
        fx, fw = fake.from_tensor(x), fake.from_tensor(w)
        assert eager.call(_affine, fx, fw, 0.5).shape == x.shape
    with torch.device("cpu"):  # a TorchFunctionMode
        eager.call(_affine, x, w, 0.5)
    with torch.profiler.profile() as prof:
        eager.call(_affine, x, w, 0.5)
    assert any("costformer_test::affine" in e.name for e in prof.events())
    assert not direct_calls


def test_functorch_transforms_and_subclasses_see_the_op(direct_calls):
    x, w = _inputs()
    out = torch.vmap(lambda a: eager.call(_affine, a, w[0], 0.5))(x)
    torch.testing.assert_close(out, x * w[0] + 0.5)

    class Tagged(torch.Tensor):
        pass

    assert not eager.direct_ok(_affine, (x.as_subclass(Tagged), w, 0.5))
    class Traced:  # stands in for an FX proxy: not a tensor, but it takes torch functions itself
        @classmethod
        def __torch_function__(cls, func, types, args=(), kwargs=None):
            return NotImplemented

    assert not eager.direct_ok(_affine, (Traced(), w, 0.5))
    xg, _ = _inputs(requires_grad=True)
    assert eager.direct_ok(_affine, (x, w, 0.5)) and not eager.direct_ok(_affine, (x, xg, 0.5))
    assert not direct_calls


def test_fused_attention_block_straight_and_dispatched_agree(monkeypatch):
    """The real op (Triton's interpreter): the direct call and the dispatched one give the same bits."""
    c, heads, window, shift = 8, 2, (2, 3, 3), (1, 1, 1)
    x = torch.randn(1, 4, 5, 6, c)
    r = lambda *s, k=1.0: torch.randn(*s) * k  # noqa: E731
    args = (x, x.clone(), 1 + r(c, k=0.3), r(c, k=0.1), 1e-5, r(3 * c, c, k=c ** -0.5), r(3 * c, k=0.1),
            r(c, c, k=c ** -0.5), r(c, k=0.1), r(bias_table_size(window), heads, k=0.5), heads, window, shift)
    with use_backend("triton"), torch.no_grad():
        assert eager.direct_ok(tb._attention_block_op, (x,))
        direct = attention_block(*args)
        monkeypatch.setattr(eager, "direct_ok", lambda op, a: False)
        dispatched = attention_block(*args)
    assert torch.isfinite(direct).all()
    torch.testing.assert_close(direct, dispatched, rtol=0, atol=0)


def test_a_training_step_through_the_fused_batch_norm_straight_and_dispatched_agree(monkeypatch):
    """A conv block trained a step (Triton's interpreter): the output, every gradient and the running
    estimates, directly through the op's formula and through the dispatcher, the same bits."""
    import copy

    from costformer.models.layers import ConvBnReLU3D

    block = ConvBnReLU3D(3, 4).train()
    x = torch.randn(2, 3, 3, 5, 6)
    results = []
    for way in ("direct", "dispatched"):
        if way == "dispatched":
            monkeypatch.setattr(eager, "direct_autograd_ok", lambda op, a: False)
        m = copy.deepcopy(block)
        with use_backend("triton"):
            y = m(x)
        assert ("Direct" in type(y.grad_fn).__name__) == (way == "direct"), type(y.grad_fn).__name__
        y.square().sum().backward()
        results.append([y.detach()] + [p.grad for p in m.parameters()] + [m.bn.running_mean, m.bn.running_var])
    for a, b in zip(*results):
        assert torch.equal(a, b)
