"""The 2D nets' layout (:class:`costformer.models.layers.ChannelsLastOnCuda`): NHWC weights on a GPU,
contiguous on the CPU, the same results either way, and contiguous features and depth for the ops
after them."""
import copy

import pytest
import torch

from costformer.models import build_model
from costformer.models.layers import ChannelsLastOnCuda
from costformer.models.patchmatchnet import FeatureNet, Refinement
from costformer.testing import toy_batch

CL = torch.channels_last


def nets(model):
    return [m for m in model.modules() if isinstance(m, ChannelsLastOnCuda)]


def as_channels_last(model):
    """The weights of the model's 2D nets in NHWC by hand (what a GPU gets from ``.cuda()``)."""
    for net in nets(model):
        for p in net.parameters():
            if p.dim() == 4:
                p.data = p.data.contiguous(memory_format=CL)
    return model


def rel(a, b):
    return ((a - b).norm() / b.norm()).item()


def weights_4d(model):
    return [p for net in nets(model) for p in net.parameters() if p.dim() == 4]


def test_patchmatchnet_layout_nets_are_the_feature_pyramid_and_refinement():
    model = build_model("costformer-patchmatchnet")
    kinds = sorted(type(n).__name__ for n in nets(model))
    assert kinds == ["FeatureNet", "Refinement"]
    assert all(p.is_contiguous() for p in weights_4d(model))


def test_cpu_conversions_bring_nhwc_weights_back_to_contiguous_and_keep_the_parameters():
    model = as_channels_last(build_model("patchmatchnet"))
    params = [id(p) for p in model.parameters()]
    assert all(p.is_contiguous(memory_format=CL) and not p.is_contiguous() for p in weights_4d(model)
               if p.shape[1] > 1 and p.shape[2] * p.shape[3] > 1)
    model.to("cpu")
    assert all(p.is_contiguous() for p in weights_4d(model))
    assert [id(p) for p in model.parameters()] == params  # an optimiser built before still holds them
    state = as_channels_last(copy.deepcopy(model)).state_dict()  # NHWC tensors load into NCHW weights
    fresh = build_model("patchmatchnet")
    fresh.load_state_dict(state)
    for (name, a), b in zip(fresh.state_dict().items(), model.state_dict().values()):
        assert torch.equal(a, b), name


@pytest.mark.parametrize("train", [False, True], ids=["inference", "training"])
def test_nhwc_weights_give_the_same_maps_gradients_and_contiguous_stacks(train):
    """In float64: in fp32 the layouts' rounding flips a few ReLUs of the small batch, whose batch
    statistics then move the input gradient by up to 1 % (with one CPU thread)."""
    torch.manual_seed(3)
    feat = FeatureNet().double().train(train)
    ref = copy.deepcopy(feat)
    as_channels_last(feat)
    x = torch.randn(2, 3, 64, 80, dtype=torch.float64)
    xs = [x.clone().requires_grad_(train) for _ in range(2)]
    with torch.set_grad_enabled(train):
        out, expected = feat(xs[0]), ref(xs[1])
    for s in expected:
        assert rel(out[s], expected[s]) <= 1e-12, s
    if train:
        grads = {s: torch.randn_like(f) for s, f in expected.items()}
        torch.autograd.backward([out[s] for s in grads], [grads[s] for s in grads])
        torch.autograd.backward([expected[s] for s in grads], [grads[s] for s in grads])
        assert rel(xs[0].grad, xs[1].grad) <= 1e-10
        for (name, p), q in zip(feat.named_parameters(), ref.parameters()):
            assert rel(p.grad, q.grad) <= 1e-10, name

    model = as_channels_last(build_model("patchmatchnet").double().train(train))
    views = torch.randn(2, 3, 3, 64, 80, dtype=torch.float64)
    with torch.set_grad_enabled(train):
        stacks = model.view_features(views)
    for s, f in stacks.items():  # the stacks the stages read: contiguous, NHWC maps or not
        assert f.is_contiguous() and f.shape[:2] == (2, 3), s

    refine = Refinement().double().train(train)
    ref = copy.deepcopy(refine)
    as_channels_last(refine)
    image = torch.randn(2, 3, 64, 80, dtype=torch.float64)
    depth = 2 + torch.rand(2, 1, 32, 40, dtype=torch.float64)
    dmin, dmax = torch.full((2,), 1.5, dtype=torch.float64), torch.full((2,), 6.0, dtype=torch.float64)
    with torch.set_grad_enabled(train):
        out, expected = refine(image, depth, dmin, dmax), ref(image, depth, dmin, dmax)
    assert out.shape == (2, 1, 64, 80) and out.is_contiguous()
    assert rel(out, expected) <= 1e-12


def nchw_twin(net):
    """A copy of ``net`` (on the GPU) whose 4D weights are contiguous again: the layout before."""
    twin = copy.deepcopy(net)
    for p in twin.parameters():
        if p.dim() == 4:
            p.data = p.data.contiguous()
    return twin


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_gpu_nets_in_nhwc_give_the_nchw_maps_and_gradients(monkeypatch):
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)  # both layouts' convs in full fp32
    torch.manual_seed(4)
    feat = FeatureNet().cuda().train()
    assert all(p.is_contiguous(memory_format=CL) for p in feat.parameters() if p.dim() == 4)
    twin = nchw_twin(feat)
    x = torch.randn(4, 3, 128, 160, device="cuda")
    xs = [x.clone().requires_grad_(True) for _ in range(2)]
    out, expected = feat(xs[0]), twin(xs[1])
    grads = {s: torch.randn_like(f) for s, f in expected.items()}
    for s in expected:
        assert rel(out[s], expected[s]) <= 1e-5, s
    torch.autograd.backward([out[s] for s in grads], [grads[s] for s in grads])
    torch.autograd.backward([expected[s] for s in grads], [grads[s] for s in grads])
    assert rel(xs[0].grad, xs[1].grad) <= 1e-5
    for (name, p), q in zip(feat.named_parameters(), twin.parameters()):
        assert rel(p.grad, q.grad) <= 1e-5, name

    refine = Refinement().cuda().train()
    twin = nchw_twin(refine)
    image, depth = torch.randn(4, 3, 128, 160, device="cuda"), 2 + torch.rand(4, 1, 64, 80, device="cuda")
    dmin, dmax = torch.full((4,), 1.5, device="cuda"), torch.full((4,), 6.0, device="cuda")
    out, expected = refine(image, depth, dmin, dmax), twin(image, depth, dmin, dmax)
    assert out.is_contiguous() and rel(out, expected) <= 1e-5
    g = torch.randn_like(out)
    out.backward(g)
    expected.backward(g)
    for (name, p), q in zip(refine.named_parameters(), twin.parameters()):
        assert rel(p.grad, q.grad) <= 1e-5, name


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_gpu_a_training_step_in_nhwc_gives_the_nchw_loss(monkeypatch):
    """The whole step: the same loss; the gradients pass through PatchMatch's sampling at depths
    that the features' rounding moves, so they are compared loosely (the nets' own test above is
    the tight one)."""
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    torch.manual_seed(4)
    model = build_model("patchmatchnet").train().cuda()
    ref = copy.deepcopy(model)
    ref.feature, ref.upsample_net = nchw_twin(model.feature), nchw_twin(model.upsample_net)
    images, k, e, dmin, dmax = toy_batch(2, 3, 128, 160, device="cuda", seed=4)

    def step(net):
        torch.manual_seed(5)
        out = net(images, k, e, dmin, dmax)
        assert out["depth"].is_contiguous() and torch.isfinite(out["depth"]).all()
        loss = sum(d.mean() for ds in out["stage_depths"].values() for d in ds) + out["depth"].mean()
        loss.backward()
        return loss.item(), [p.grad for p in net.feature.parameters()]

    (loss, grads), (loss_ref, grads_ref) = step(model), step(ref)
    assert abs(loss - loss_ref) <= 1e-4 * abs(loss_ref)
    for (name, _), g, r in zip(model.feature.named_parameters(), grads, grads_ref):
        assert torch.isfinite(g).all() and rel(g, r) <= 3e-2, name
