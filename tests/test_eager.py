"""costformer.ops.eager: a fused op called in plain eager code without a gradient goes straight to
its implementation; with a gradient to record, under fake tensors, dispatch or function modes,
functorch transforms, the profiler or for tensor subclasses it goes through the dispatcher — and
the results are the same either way (a test op here, and the fused attention block under Triton's
interpreter)."""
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


def test_a_gradient_to_record_goes_through_autograd(direct_calls):
    x, w = _inputs(requires_grad=True)
    y = eager.call(_affine, x, w, 0.5)
    assert not direct_calls
    y.sum().backward()
    torch.testing.assert_close(x.grad, w.detach())
    torch.testing.assert_close(w.grad, x.detach())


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
