"""UniMVSNet's adaptive cost (``costformer.ops.view_adaptive_cost``) against the model's modules, and the
fused Triton kernel against the reference.

CPU: the reference equals UniMVSNet's per-view loop through its weight-net modules (eval BatchNorms with
random statistics, and folded ones); the weight net's affine parameters; the Triton kernel under
TRITON_INTERPRET=1 (set below before the kernel is first imported) on small odd shapes with samples
outside the image and behind the camera, float32 and bf16 features; float64 gradcheck of the reference;
opcheck of the custom op; ``torch.compile(fullgraph=True)`` and its gradient; input checks and the channel
limit; UniMVSNet in eval mode through the kernel against the reference backend, and in training through
its modules. GPU (pytest -m gpu): UniMVSNet's stage-3 shape.
"""
from __future__ import annotations

import os

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

from costformer import backend as bk  # noqa: E402
from costformer import build_model  # noqa: E402
from costformer.models.inference import fold_batchnorm  # noqa: E402
from costformer.models.unimvsnet import AggregationWeightNet  # noqa: E402
from costformer.ops import homography_warp_reference  # noqa: E402
from costformer.ops.view_adaptive_cost import (  # noqa: E402
    _view_adaptive_cost_op, view_adaptive_cost, view_adaptive_cost_reference, weight_net_params)

from conftest import interpreter_only as interp, rel  # noqa: E402
from test_correlation_fused import make_case  # noqa: E402


def _weight_net(c, seed=0):
    """UniMVSNet's view weight net in eval mode, its BatchNorms with random statistics and affines."""
    torch.manual_seed(seed)
    net = AggregationWeightNet(c).eval()
    with torch.no_grad():
        first, second = net.w_net
        first.conv.weight.copy_(torch.linspace(-0.6, 0.5, c).view(1, c, 1, 1, 1)[:, torch.randperm(c)])
        second.conv.weight.fill_(0.8)
        for layer, mean in ((first, 0.3), (second, 1.0)):  # both sides of each ReLU (a test checks the first's)
            layer.bn.running_mean.fill_(mean)
            layer.bn.running_var.uniform_(0.5, 2.0)
            layer.bn.weight.uniform_(0.5, 1.5)
            layer.bn.bias.uniform_(-0.2, 0.2)
    return net


def modules_cost(net, t):
    """UniMVSNet's adaptive cost as its modules compute it (AdaptiveAggregation's training loop)."""
    ref = t["ref"].unsqueeze(2)
    total = 0.0
    for i in range(t["srcs"].shape[1]):
        error = (ref - homography_warp_reference(t["srcs"][:, i], t["src_projs"][:, i], t["ref_proj"], t["depth"])).pow(2)
        total = total + (net(error) + 1) * error
    return total / t["srcs"].shape[1]


def _args(t, params):
    return t["ref"], t["srcs"], t["src_projs"], t["ref_proj"], t["depth"], params


def _params(net):
    first, second = net.w_net
    return weight_net_params(first.conv, first.bn, second.conv, second.bn)


def test_reference_is_the_weight_nets_modules_in_eval_and_folded():
    torch.manual_seed(1)
    t = {k: x.double() for k, x in make_case(2, 3, 6, 5, 7, 6, 8, 4).items()}
    net = _weight_net(6).double()
    expect = modules_cost(net, t)
    got = view_adaptive_cost_reference(*_args(t, _params(net)))
    assert got.shape == (2, 6, 4, 5, 7) and got.dtype == torch.float64
    assert rel(got, expect) < 1e-12
    hidden_active = (net.w_net[0](((t["ref"].unsqueeze(2) - homography_warp_reference(
        t["srcs"][:, 0], t["src_projs"][:, 0], t["ref_proj"], t["depth"])) ** 2)) > 0).float().mean()
    assert 0.05 < hidden_active < 0.95  # both sides of the ReLUs are exercised
    folded = fold_batchnorm(net)
    assert all(isinstance(layer.bn, torch.nn.Identity) for layer in folded.w_net)
    assert rel(_params(folded), _params(net)) < 1e-12


def test_weight_net_params_refuse_training_batch_norms_and_other_shapes():
    net = _weight_net(4).train()
    with pytest.raises(ValueError, match="eval mode"):
        _params(net)
    wide = torch.nn.Conv3d(4, 2, 1, bias=False)
    with pytest.raises(ValueError, match="1x1x1"):
        weight_net_params(wide, torch.nn.Identity(), net.w_net[1].conv, torch.nn.Identity())


def test_bad_params_are_refused():
    t = make_case(1, 2, 4, 5, 6, 5, 6, 3)
    with pytest.raises(ValueError, match=r"params must be \[C \+ 3\]"):
        view_adaptive_cost_reference(*_args(t, torch.ones(4)))
    with pytest.raises(ValueError, match=r"params must be \[C \+ 3\]"):
        _view_adaptive_cost_op(*_args(t, torch.ones(2, 7)))


@interp
@pytest.mark.parametrize("shape", [(2, 3, 8, 5, 7, 6, 8, 4), (1, 2, 12, 9, 11, 7, 10, 3), (1, 4, 3, 4, 6, 4, 6, 5)])
def test_triton_interpreter_matches_reference(shape, monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    torch.manual_seed(2)
    t = make_case(*shape)
    c = shape[2]
    params = _params(_weight_net(c)).detach()
    ref = view_adaptive_cost_reference(*_args(t, params))
    with bk.use_backend("triton"):
        out = view_adaptive_cost(*_args(t, params))
    assert out.shape == ref.shape and out.dtype == torch.float32 and torch.isfinite(out).all()
    assert rel(out, ref) < 1e-5, rel(out, ref)
    # bf16 features: accumulated in float32, written in bf16, against the reference of the same features
    tb = {**t, "ref": t["ref"].bfloat16(), "srcs": t["srcs"].bfloat16()}
    ref_b = view_adaptive_cost_reference(*_args(tb, params))
    with bk.use_backend("triton"):
        out_b = view_adaptive_cost(*_args(tb, params))
    assert out_b.dtype == torch.bfloat16 and torch.isfinite(out_b.float()).all()
    assert rel(out_b.float(), ref_b.float()) < 1e-2


@interp
def test_the_kernel_refuses_more_channels_than_it_holds_and_auto_on_the_cpu_is_the_reference(monkeypatch):
    from costformer.ops.view_adaptive_cost import MAX_CHANNELS, OP

    monkeypatch.setenv("TRITON_INTERPRET", "1")
    fits = make_case(1, 2, 8, 4, 5, 4, 5, 2)
    wide = make_case(1, 2, MAX_CHANNELS + 8, 4, 5, 4, 5, 2)
    assert bk.resolve(OP, *_args(fits, torch.zeros(11)), backend="triton")[0] == "triton"
    assert bk.resolve(OP, *_args(fits, torch.zeros(11)), backend="auto")[0] == "reference"
    with pytest.raises(bk.BackendUnavailable, match=f"C = {MAX_CHANNELS + 8} channels > {MAX_CHANNELS}"):
        bk.resolve(OP, *_args(wide, torch.zeros(MAX_CHANNELS + 11)), backend="triton")


@interp
def test_triton_opcheck(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    torch.manual_seed(3)
    t = make_case(1, 2, 4, 4, 5, 5, 6, 3)
    params = _params(_weight_net(4)).detach()
    torch.library.opcheck(_view_adaptive_cost_op, _args(t, params))
    leaves = [x.clone().requires_grad_(x.is_floating_point()) for x in (t["ref"], t["srcs"])]
    torch.library.opcheck(_view_adaptive_cost_op, (*leaves, t["src_projs"], t["ref_proj"], t["depth"],
                                                   params.clone().requires_grad_()))


@interp
def test_triton_compile_fullgraph_and_its_gradient(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    torch.manual_seed(7)
    t = make_case(1, 2, 4, 4, 5, 5, 6, 3)
    net = _weight_net(4)
    leaves = (t["ref"].requires_grad_(), t["srcs"].requires_grad_())

    def f(ref, srcs, src_projs, ref_proj, depth):
        params = _params(net)  # the weight net's parameters, differentiable, as the model builds them
        return (view_adaptive_cost(ref, srcs, src_projs, ref_proj, depth, params, backend="triton") ** 2).sum()

    args = (*leaves, t["src_projs"], t["ref_proj"], t["depth"])
    compiled = torch.compile(f, fullgraph=True, backend="aot_eager")
    wrt = (*leaves, net.w_net[0].conv.weight, net.w_net[0].bn.weight)
    loss_c = compiled(*args)
    grads_c = torch.autograd.grad(loss_c, wrt)
    with bk.use_backend("reference"):
        loss_r = f(*args)
    grads_r = torch.autograd.grad(loss_r, wrt)
    assert rel(loss_c, loss_r) < 1e-6
    for a, b in zip(grads_c, grads_r):
        assert b.abs().sum() > 0 and rel(a, b) < 1e-5


def test_gradcheck_reference_float64():
    torch.manual_seed(4)
    t = {k: x.double() for k, x in make_case(1, 2, 3, 3, 4, 4, 5, 2).items()}
    params = _params(_weight_net(3).double()).detach()
    inputs = [t["ref"].requires_grad_(), t["srcs"].requires_grad_(), t["src_projs"], t["ref_proj"], t["depth"],
              params.requires_grad_()]
    assert torch.autograd.gradcheck(view_adaptive_cost_reference, inputs)


@interp
def test_unimvsnet_eval_through_the_kernel_and_training_through_its_modules(monkeypatch):
    from costformer.testing import toy_batch

    monkeypatch.setenv("TRITON_INTERPRET", "1")
    torch.manual_seed(5)
    model = build_model("unimvsnet").eval()
    images, k, e, dmin, dmax = toy_batch(1, 3, 32, 40)
    with torch.no_grad(), bk.use_backend("reference"):
        expect = model(images, k, e, dmin, dmax)["depth"]
    calls = []
    real = _view_adaptive_cost_op._init_fn
    monkeypatch.setattr(_view_adaptive_cost_op, "_init_fn", lambda *a: calls.append(1) or real(*a))
    with torch.no_grad(), bk.use_backend("triton"):
        got = model(images, k, e, dmin, dmax)["depth"]
    assert len(calls) == 3  # the fused op, once a stage
    assert torch.isfinite(got).all() and rel(got, expect) < 1e-4
    model.train()
    first = model.cost_aggregation.weight_net[0].w_net[0]
    before = first.bn.running_mean.clone()
    out = model(images, k, e, dmin, dmax)
    assert not torch.equal(first.bn.running_mean, before)  # the modules ran: the batch's statistics moved
    sum(logits.sum() for logits in out["logits"].values()).backward()
    assert first.conv.weight.grad is not None and first.conv.weight.grad.abs().sum() > 0


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_gpu_unimvsnet_stage3_shape(dtype):
    torch.manual_seed(6)
    t = make_case(1, 4, 8, 96, 128, 96, 128, 8, device="cuda")
    t = {**t, "ref": t["ref"].to(dtype), "srcs": t["srcs"].to(dtype)}
    params = _params(_weight_net(8)).detach().cuda()
    ref = view_adaptive_cost_reference(*_args(t, params))
    with bk.use_backend("triton"):
        out = view_adaptive_cost(*_args(t, params))
    assert torch.isfinite(out.float()).all()
    assert rel(out.float(), ref.float()) < (1e-5 if dtype == torch.float32 else 1e-2)
