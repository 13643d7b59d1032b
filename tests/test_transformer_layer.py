"""``transformer_layer``: a whole DATL / DASTL layer (DA-MSA2, DA-MSA1, MLP; eqs. 12–15) or RRT layer
(MSA, MLP; eq. 17) as one kernel.

CPU: Triton's interpreter against the three sub-layers' reference composition, fp32 (and bf16
under CPU autocast) at small shapes — shift on and off, padding on every axis, odd depth, shrunken
windows, batch 2, one and two heads, the RRT's 2D windows — plus the fallbacks, the model's layer,
opcheck. GPU (``-m gpu``): every RDACT layer and the RRT's layers of up to 16 channels at the paper's
shapes in fp32 and bf16.
"""
from __future__ import annotations

import importlib

import pytest
import torch

from costformer.backend import use_backend
from costformer.models.costformer import CostTransformerLayer, _attention_params
from costformer.ops.transformer_block import MlpParams, transformer_layer, transformer_layer_reference

tb = importlib.import_module("costformer.ops.transformer_block")

pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")


def rel(a, b) -> float:
    return ((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-30)).item()


def random_layer(c: int, heads: int, shifted: bool, device="cpu", seed=0, rrt=False) -> CostTransformerLayer:
    """A layer (RDACT's, or the RRT's with ``rrt``) with every parameter random (unit LayerNorms replaced)."""
    torch.manual_seed(seed)
    window, depth = ((1, 8, 8), False) if rrt else ((2, 7, 7), True)
    layer = CostTransformerLayer(c, heads, window, shifted=shifted, depth_attention=depth).to(device)
    with torch.no_grad():
        for name, p in layer.named_parameters():
            if "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.3 * torch.randn_like(p))
            else:
                p.normal_(0, 0.3)
    return layer.eval()


def layer_args(layer: CostTransformerLayer):
    n, m = layer.norm2, layer.mlp
    depth = _attention_params(layer.norm_depth, layer.depth_attn) if layer.depth_attention else None
    return (depth, _attention_params(layer.norm1, layer.attn),
            MlpParams(n.weight, n.bias, n.eps, m.fc1.weight, m.fc1.bias, m.fc2.weight, m.fc2.bias), layer.shift_size)


@pytest.fixture
def fused_layer(interpret_triton, monkeypatch):
    monkeypatch.setenv("COSTFORMER_FUSED_LAYER", "1")
    yield


CASES = [  # [B, D, H, W], E, heads, shifted, RRT
    ((2, 3, 7, 8), 8, 2, True, False),     # DASTL: shift, padding on H and W, odd depth (padded), batch 2
    ((1, 4, 9, 8), 8, 2, False, False),    # DATL: no shift, padding
    ((1, 5, 4, 5), 4, 1, True, False),     # shrunken spatial windows (H, W < 7: no spatial shift), odd depth, E = 4
    ((1, 2, 8, 9), 4, 1, True, False),     # D = 2: the depth window shrinks to the whole depth, no depth shift
    ((2, 1, 10, 12), 16, 1, True, True),   # RRT RST: 8x8 windows shifted by 4, padding, batch 2, E = 16
    ((1, 1, 9, 8), 8, 1, False, True),     # RRT RT, E = 8
]


@pytest.mark.parametrize("shape,c,heads,shifted,rrt", CASES,
                         ids=[f"{c[0]}-E{c[1]}-{'shift' if c[3] else 'plain'}{'-rrt' if c[4] else ''}" for c in CASES])
def test_fused_layer_matches_reference(fused_layer, shape, c, heads, shifted, rrt):
    layer = random_layer(c, heads, shifted, rrt=rrt)
    x = torch.randn(*shape, c)
    args = layer_args(layer)
    with torch.no_grad(), use_backend("triton"):
        assert tb._layer_reason(x, *args) is None  # the one-kernel path runs
        out = transformer_layer(x, *args)
    ref = transformer_layer_reference(x, *args)
    assert torch.isfinite(out).all()
    assert rel(out, ref) < 1e-5, rel(out, ref)


def test_the_model_layer_takes_it_and_agrees_with_the_three_ops(fused_layer, monkeypatch):
    layer = random_layer(4, 1, True, seed=3)  # (two heads: test_fused_layer_matches_reference)
    x = torch.randn(1, 4, 8, 9, 4)
    with torch.no_grad(), use_backend("triton"):
        fused = layer(x)
        monkeypatch.setenv("COSTFORMER_FUSED_LAYER", "0")
        three = layer(x)
    assert rel(fused, three) < 1e-5
    with torch.no_grad(), use_backend("reference"):
        assert rel(layer(x), fused) < 1e-5


def test_bf16_autocast(fused_layer):
    """Under CPU autocast the fused layer rounds as the composition does (its products in bf16)."""
    layer = random_layer(4, 1, True, seed=5)
    x = torch.randn(1, 3, 8, 9, 4)
    args = layer_args(layer)
    ref = transformer_layer_reference(x, *args)
    with torch.no_grad(), use_backend("triton"), torch.autocast("cpu", torch.bfloat16):
        out = transformer_layer(x, *args)
        composed = transformer_layer_reference(x, *args)
    assert out.dtype == composed.dtype
    assert torch.isfinite(out).all()
    assert rel(out, ref) < 3e-2 and rel(out, composed) < 3e-2


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_no_nan_with_heavy_padding(fused_layer, dtype):
    """A 1x1 window column (H = W = 1 shrinks the spatial window; D = 3 pads the depth) never gives NaN."""
    layer = random_layer(4, 1, True, seed=7)
    x = torch.randn(1, 3, 1, 1, 4) * 30
    with torch.no_grad(), use_backend("triton"), torch.autocast("cpu", torch.bfloat16, enabled=dtype == torch.bfloat16):
        assert tb._layer_reason(x, *layer_args(layer)) is None
        out = transformer_layer(x, *layer_args(layer))
    assert torch.isfinite(out).all()


def test_falls_back_where_it_cannot_run(fused_layer, monkeypatch):
    layer = random_layer(8, 2, True, seed=9)
    args = layer_args(layer)
    x = torch.randn(1, 3, 8, 9, 8, requires_grad=True)
    with use_backend("triton"):
        assert "gradient" in tb._layer_reason(x, *args)
        out = transformer_layer(x, *args)  # the composition: gradients flow to x and the weights
        out.square().sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and layer.depth_attn.qkv.weight.grad is not None
    xd = x.detach()
    with torch.no_grad(), use_backend("triton"):
        wide = args[0]._replace(window_size=(3, 1, 1), bias_table=torch.randn(5, 2))  # another depth partition
        assert "depth partition" in tb._layer_reason(xd, wide, *args[1:])
        out = transformer_layer(xd, wide, *args[1:])
        assert rel(out, transformer_layer_reference(xd, wide, *args[1:])) < 1e-5
        odd = args[2]._replace(fc1_weight=torch.randn(24, 8), fc1_bias=torch.randn(24), fc2_weight=torch.randn(8, 24))
        assert "hidden size" in tb._layer_reason(xd, args[0], args[1], odd, args[3])
        monkeypatch.setenv("COSTFORMER_FUSED_LAYER", "0")
        assert "COSTFORMER_FUSED_LAYER" in tb._layer_reason(xd, *args)
        monkeypatch.setenv("COSTFORMER_FUSED_LAYER", "depth")  # the depth-aware layers only
        assert tb._layer_reason(xd, *args) is None
        rrt = random_layer(8, 1, True, rrt=True)
        assert "COSTFORMER_FUSED_LAYER" in tb._layer_reason(torch.randn(1, 1, 9, 9, 8), *layer_args(rrt))
        monkeypatch.setenv("COSTFORMER_FUSED_LAYER", "yes")
        with pytest.raises(ValueError, match="COSTFORMER_FUSED_LAYER"):
            transformer_layer(xd, *args)


def test_opcheck(fused_layer):
    """The op as torch.compile sees it (fake implementation, schema); forward-only: no autograd formula,
    so its inputs carry no gradient here (the model never calls it where one is needed)."""
    layer = random_layer(4, 1, True, seed=11)
    depth, attn, mlp, shift = layer_args(layer)
    d, a, m = ([t.detach() if isinstance(t, torch.Tensor) else t for t in p] for p in (depth, attn, mlp))
    x = torch.randn(1, 3, 5, 6, 4)
    torch.library.opcheck(torch.ops.costformer.transformer_layer.default, (
        x, True, d[0], d[1], 1e-5, d[3], d[4], d[5], d[6], d[7], 2, 0.5,
        a[0], a[1], 1e-5, a[3], a[4], a[5], a[6], a[7], [2, 7, 7], 0.5,
        m[0], m[1], 1e-5, m[3], m[4], m[5], m[6], 1, list(shift), torch.float32))


# ------------------------------------------------------------------------------------------ GPU


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_gpu_paper_layers(dtype, paper_attention_cases, monkeypatch):
    """Every RDACT layer and every RRT layer of up to 16 channels of CostFormer-PatchmatchNet at the
    paper's sizes (inference 1152x864 and training 640x512 batch 4), plain and shifted, fused
    against the fp32 reference."""
    monkeypatch.setenv("COSTFORMER_FUSED_LAYER", "1")
    failures = []
    for case in paper_attention_cases:
        c = case["heads"] * case["head_dim"]
        rrt = "/rrt_" in case["name"]
        if not (case["name"].endswith(("damsa1", "damsa1_shift")) or (rrt and c <= 16)):
            continue
        layer = random_layer(c, case["heads"], max(case["shift"]) > 0, device="cuda", rrt=rrt)
        x = torch.randn(*case["shape"], c, device="cuda")
        args = layer_args(layer)
        with torch.no_grad(), use_backend("reference"):
            ref = transformer_layer_reference(x, *args)
        with torch.no_grad(), use_backend("auto"), torch.autocast("cuda", torch.bfloat16, enabled=dtype == torch.bfloat16):
            assert tb._layer_reason(x, *args) is None, case["name"]
            out = transformer_layer(x, *args)
        err = rel(out, ref)
        if not (torch.isfinite(out).all() and err < (1e-4 if dtype == torch.float32 else 3e-2)):
            failures.append((case["name"], err))
    assert not failures, failures
