"""costformer.ops.prepared: a fused block's decision kept per input signature, decided afresh
where anything it reads changes, the kept call computing what a fresh decision does, and each op's
kept runner (its launch worked out once) reading every call's own tensors."""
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


def test_a_kept_runner_reads_each_calls_tensors(interpret_triton, monkeypatch):
    """Every prepared op keeps its runner (the launch worked out once) and runs it on each call's own
    tensors: three calls with the same signature and fresh values of every input and weight each give
    their own reference's output, and each op's runner is built once."""
    from costformer.ops import attention_block_reference, bias_table_size
    from costformer.ops.transformer_block import (
        attention_block, embed_norm, embed_norm_reference, norm_head, norm_head_reference, patch_embed_norm,
        patch_embed_norm_reference, patch_norm_head, patch_norm_head_reference)

    prepared.clear()
    built = []
    for name in ("_attention_block_runner", "_mlp_block_runner", "_embed_norm_runner", "_norm_head_runner",
                 "_patch_embed_norm_runner", "_patch_norm_head_runner"):
        real = getattr(tb_mod, name)
        monkeypatch.setattr(tb_mod, name, lambda *a, real=real, name=name: built.append(name) or real(*a))
    g = torch.Generator().manual_seed(7)

    def r(*shape, s=1.0, o=0.0):
        return o + s * torch.randn(*shape, generator=g)

    def cases():
        """(fused op, its reference, the arguments) with fresh values, the same signatures each time."""
        c, heads, window = 8, 2, (2, 7, 7)
        x, res = r(1, 4, 9, 10, c), r(1, 4, 9, 10, c)
        attn = (r(c, s=0.3, o=1), r(c, s=0.1), 1e-5, r(3 * c, c, s=c ** -0.5), r(3 * c, s=0.1), r(c, c, s=c ** -0.5),
                r(c, s=0.1), r(bias_table_size(window), heads, s=0.5), heads, window, (1, 3, 3), None)
        mlp = (r(c, s=0.3, o=1), r(c, s=0.1), 1e-5, r(32, c, s=c ** -0.5), r(32, s=0.1), r(c, 32, s=32 ** -0.5),
               r(c, s=0.1))
        tokens = r(2, 48, 5, 7).flatten(2).transpose(1, 2)  # [B, H·W, D], strided, as RRT's
        k = 48
        emb = (r(32, k, s=k ** -0.5), r(32, s=0.1), r(32, s=0.3, o=1), r(32, s=0.1), 1e-5)
        head_x = r(2, 35, 32)
        head = (r(32, s=0.3, o=1), r(32, s=0.1), 1e-5, r(48, 32, s=32 ** -0.5), r(48, s=0.1), tokens)
        cost = r(2, 3, 4, 8, 12).transpose(1, 2)  # [B, G, D, H, W], not contiguous
        kp, e, patch = 4 * 4 * 4, 8, (4, 4)
        pe = (r(e, kp, s=kp ** -0.5), r(e, s=0.1), r(e, s=0.3, o=1), r(e, s=0.1), 1e-5, patch)
        ptok = r(2, 3, 2, 3, e)
        ph = (r(e, s=0.3, o=1), r(e, s=0.1), 1e-5, r(kp, e, s=e ** -0.5), r(kp, s=0.1), cost, patch)
        return [(attention_block, attention_block_reference, (x, res, *attn)),
                (mlp_block, mlp_block_reference, (x, *mlp)),
                (embed_norm, embed_norm_reference, (tokens, *emb)),
                (norm_head, norm_head_reference, (head_x, *head)),
                (patch_embed_norm, patch_embed_norm_reference, (cost, *pe)),
                (patch_norm_head, patch_norm_head_reference, (ptok, *ph))]

    outs = []
    with torch.no_grad():
        for _ in range(3):
            for fused, reference, args in cases():
                with use_backend("triton"):
                    out = fused(*args)
                with use_backend("reference"):  # (the attention block's reference projects through norm_head)
                    ref = reference(*args)
                assert (out - ref).norm() / ref.norm() < 2e-6, fused.__name__
                outs.append(out)
    assert sorted(built) == sorted(set(built)) and len(built) == 6, built
    assert not torch.equal(outs[0], outs[6])  # fresh values gave a fresh output


def _layer_and_tokens(depth_attention=True, shape=(1, 4, 7, 7, 8), seed=5):
    from costformer.models.costformer import CostTransformerLayer
    torch.manual_seed(seed)
    layer = CostTransformerLayer(8, 2, (2, 7, 7), shifted=True, depth_attention=depth_attention).eval()
    with torch.no_grad():
        for p in layer.parameters():
            p.add_(0.05 * torch.randn_like(p))  # zero-initialised tables and biases would hide a misread operand
    return layer, torch.randn(*shape)


def _reference_layer(layer, x):
    from costformer.ops.transformer_block import transformer_layer_reference
    mods = layer._modules
    from costformer.models.costformer import _attention_params
    from costformer.ops.transformer_block import MlpParams
    n, m = mods["norm2"], mods["mlp"]
    depth = _attention_params(mods["norm_depth"], mods["depth_attn"]) if layer.depth_attention else None
    return transformer_layer_reference(x, depth, _attention_params(mods["norm1"], mods["attn"]),
                                       MlpParams(n.weight, n.bias, n.eps, m.fc1.weight, m.fc1.bias, m.fc2.weight,
                                                 m.fc2.bias), layer.shift_size)


def test_a_layers_site_runs_its_kept_calls_without_their_signatures(interpret_triton, monkeypatch):
    """The second call of a layer with inputs like the first's takes no signature (the site's guard
    instead) and computes what the composition does on fresh values; new shapes, dtypes, strides, a
    gradient or a changed weight are served afresh and right."""
    prepared.clear()
    signatures = []
    real = prepared.signature
    monkeypatch.setattr(prepared, "signature", lambda *a: signatures.append(a[0]) or real(*a))
    for depth_attention in (True, False):
        layer, x = _layer_and_tokens(depth_attention)
        with torch.no_grad(), use_backend("triton"):
            layer(x)
            assert len(signatures) == (3 if depth_attention else 2)
            signatures.clear()
            for _ in range(2):
                fresh = torch.randn_like(x)
                out = layer(fresh)
                assert not signatures, signatures
                ref = _reference_layer(layer, fresh)  # (its own prepared calls take signatures)
                signatures.clear()
                assert (out - ref).norm() / ref.norm() < 1e-5
            for other in (torch.randn(1, 4, 14, 7, 8), torch.randn(1, 7, 7, 4, 8).permute(0, 3, 1, 2, 4),
                          torch.randn(2, 4, 7, 7, 8)):
                out = layer(other)
                assert signatures, "a new layout must be decided by its signatures"
                ref = _reference_layer(layer, other)
                signatures.clear()
                assert (out - ref).norm() / ref.norm() < 1e-5
            layer.mlp.fc1.weight.mul_(1.5)  # in place, same layout: the kept calls read the new values
            out = layer(x)
            assert not signatures
            ref = _reference_layer(layer, x)
            signatures.clear()
            assert (out - ref).norm() / ref.norm() < 1e-5
        with use_backend("triton"):
            out = layer(x.clone().requires_grad_())  # a gradient: another state, decided afresh
            assert signatures and out.requires_grad
            out.sum().backward()
        signatures.clear()


def test_a_site_is_dropped_by_clear_and_starts_empty_in_a_copy(interpret_triton, monkeypatch):
    import copy
    import pickle
    layer, x = _layer_and_tokens()
    with torch.no_grad(), use_backend("triton"):
        layer(x)
        assert layer.kept_calls.find((x,), ()) is None  # other scalars: nothing found
        signatures = []
        real = prepared.signature
        monkeypatch.setattr(prepared, "signature", lambda *a: signatures.append(a[0]) or real(*a))
        layer(x)
        assert not signatures
        prepared.clear()
        layer(x)
        assert len(signatures) == 3
        for twin in (copy.deepcopy(layer), pickle.loads(pickle.dumps(layer))):
            assert not twin.kept_calls._entries
            signatures.clear()
            ref = layer(x)
            assert torch.equal(twin(x), ref)
        half = copy.deepcopy(layer)
        half(x)
        half.bfloat16()  # the parameters' dtype changes under the same module: decided afresh
        signatures.clear()
        out = half(x.bfloat16())
        assert len(signatures) == 3
        ref = _reference_layer(layer, x)
    assert out.dtype == torch.bfloat16 and (out.float() - ref).norm() / ref.norm() < 3e-2


def test_the_plugins_take_no_signature_once_their_inputs_repeat(interpret_triton, monkeypatch):
    """RDACT (patches in place, and padded) and RRT: every fused call of a second forward with inputs
    like the first's is found in a site, and the forward computes what the reference does on fresh values."""
    from costformer.models.costformer import RDACT, RRT
    torch.manual_seed(2)
    signatures = []
    real = prepared.signature
    monkeypatch.setattr(prepared, "signature", lambda *a: signatures.append(a[0]) or real(*a))
    cases = [(RDACT(4, 8, 2), (1, 4, 3, 8, 12)), (RDACT(4, 8, 2), (1, 4, 3, 10, 9)), (RRT(6, 8), (1, 6, 16, 12))]
    for module, shape in cases:
        module.eval()
        with torch.no_grad():
            for p in module.parameters():
                p.add_(0.05 * torch.randn_like(p))  # REC / RER start at zero: a misread head would not show
            with use_backend("triton"):
                module(torch.randn(shape))
                assert signatures
                signatures.clear()
                fresh = torch.randn(shape)
                out = module(fresh)
                assert not signatures, (type(module).__name__, shape, signatures)
            with use_backend("reference"):
                ref = module(fresh)
            signatures.clear()
        assert (out - ref).norm() / ref.norm() < 1e-5, (type(module).__name__, shape)
