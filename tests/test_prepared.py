"""costformer.ops.prepared: a fused block's decision kept per input signature, decided afresh
where anything it reads changes, and the kept call computing what a fresh decision does."""
import torch

import costformer.ops.transformer_block as tb_mod
from costformer import use_backend
from costformer.ops import prepared
from costformer.ops.transformer_block import mlp_block, mlp_block_reference


def _params(c=8, hid=32):
    g = torch.Generator().manual_seed(3)
    r = (lambda *s: torch.randn(*s, generator=g))
    return (1 + 0.1 * r(c), 0.1 * r(c), 1e-5, r(hid, c) / c ** 0.5, 0.1 * r(hid), r(c, hid) / hid ** 0.5, 0.1 * r(c))


def test_a_repeated_signature_is_decided_once_and_a_changed_one_afresh(interpret_triton, monkeypatch):
    prepared.clear()
    decided = []
    real = tb_mod._prepare_mlp_block
    monkeypatch.setattr(tb_mod, "_prepare_mlp_block", lambda *a: decided.append(1) or real(*a))
    p = _params()
    x = torch.randn(2, 5, 8)
    with torch.no_grad(), use_backend("triton"):
        first = mlp_block(x, *p)
        again = mlp_block(torch.randn(2, 5, 8), *p)  # new values, same signature: kept
        assert len(decided) == 1
        mlp_block(x.bfloat16(), *(t.bfloat16() if isinstance(t, torch.Tensor) else t for t in p))  # dtype
        mlp_block(torch.randn(3, 5, 8), *p)  # shape
        mlp_block(torch.randn(5, 2, 8).transpose(0, 1), *p)  # strides
        assert len(decided) == 4
        monkeypatch.setenv("COSTFORMER_FUSED_BLOCKS", "0")  # a switch: the reference
        switched = mlp_block(x, *p)
        monkeypatch.delenv("COSTFORMER_FUSED_BLOCKS")
        with use_backend("reference"):  # the backend
            mlp_block(x, *p)
        assert len(decided) == 6
    mlp_block(x.requires_grad_(), *p)  # grad mode on and an input needing it
    assert len(decided) == 7
    ref = mlp_block_reference(x.detach(), *p)
    assert torch.allclose(first, ref, atol=1e-5) and torch.allclose(switched, ref, atol=1e-6)
    assert not torch.equal(first, again)


def test_a_kept_call_gives_what_a_fresh_decision_gives(interpret_triton):
    p = _params()
    x = torch.randn(2, 7, 8)
    with torch.no_grad(), use_backend("triton"):
        prepared.clear()
        fresh = mlp_block(x, *p)
        kept = mlp_block(x, *p)
    assert torch.equal(fresh, kept)


def test_no_signature_under_tracing_or_a_functorch_transform():
    x = torch.randn(3, 4)
    assert prepared.signature("op", (x,), ()) is not None
    seen = []
    torch.func.vmap(lambda t: seen.append(prepared.signature("op", (t,), ())) or t)(x)
    assert seen == [None]
    torch.jit.trace(lambda t: seen.append(prepared.signature("op", (t,), ())) or t * 2, (x,), check_trace=False)
    assert seen[-1] is None
