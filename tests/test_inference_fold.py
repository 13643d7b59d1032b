"""fold_batchnorm: every model's outputs are unchanged by folding BN into its conv, no BN is left,
training mode is refused and the original model is untouched unless inplace."""
import pytest
import torch
import torch.nn as nn

from costformer.models import MODEL_NAMES, build_model, fold_batchnorm, folded_pairs
from costformer.models.inference import _fold
from costformer.testing import toy_batch

# Every BatchNorm in these models directly follows a convolution (ConvBnReLU, ConvBnReLU3D,
# DeconvBnReLU3D, Refinement.deconv -> bn), so all of them fold and none is left over.
EXPECTED_PAIRS = {
    "patchmatchnet": 34,  # FeatureNet 11 + 3 stages x (feature-weight, view-weight, similarity nets) 6 + Refinement 5
    "casmvsnet": 38,
    "unimvsnet": 44,  # + the adaptive aggregation's weight nets, 2 a stage
    "costformer-patchmatchnet": 34,  # the plug-ins use LayerNorm only
    "costformer-casmvsnet": 38,
    "costformer-unimvsnet": 44,
}


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


def bn_modules(model):
    return [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


def randomise_bn(model, seed=1):
    """Non-default running stats and affine parameters, so a wrong fold shows."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for bn in bn_modules(model):
            c = bn.num_features
            bn.running_mean.copy_(torch.randn(c, generator=g) * 0.5)
            bn.running_var.copy_(torch.rand(c, generator=g) * 1.5 + 0.25)
            bn.weight.copy_(torch.rand(c, generator=g) + 0.5)
            bn.bias.copy_(torch.randn(c, generator=g) * 0.3)
    return model


def rel(a, b):
    return ((a.double() - b.double()).norm() / b.double().norm()).item()


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_fold_matches_unfolded(name):
    model = randomise_bn(build_model(name)).eval()
    n_bn = len(bn_modules(model))
    assert len(folded_pairs(model)) == EXPECTED_PAIRS[name] == n_bn
    # 64x80: PatchmatchNet needs multiples of 8, the cascades pad to multiples of 32 themselves.
    batch = toy_batch(1, 3, 64, 80)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        torch.manual_seed(0)  # the same random first hypotheses (PatchmatchNet) for both
        ref = model(*batch)
        folded = fold_batchnorm(model)
        torch.manual_seed(0)
        out = folded(*batch)
    assert bn_modules(folded) == [] and folded_pairs(folded) == []
    for key in ("depth", "confidence"):
        assert out[key].shape == ref[key].shape
        assert rel(out[key], ref[key]) < 1e-5, (name, key, rel(out[key], ref[key]))
    # inplace=False: the original keeps its BatchNorms and its weights
    assert len(bn_modules(model)) == n_bn
    after = model.state_dict()
    assert after.keys() == before.keys() and all(torch.equal(after[k], before[k]) for k in before)


def test_training_mode_raises():
    model = build_model("patchmatchnet")
    assert model.training
    with pytest.raises(ValueError, match="eval"):
        fold_batchnorm(model)
    model.eval()
    model.feature.conv0.bn.train()  # a stray BN in training mode is refused too
    with pytest.raises(ValueError, match="eval"):
        fold_batchnorm(model)


def test_inplace_folds_the_given_model():
    model = randomise_bn(build_model("patchmatchnet")).eval()
    assert fold_batchnorm(model, inplace=True) is model
    assert bn_modules(model) == []
    assert isinstance(model.upsample_net.bn, nn.Identity) and model.upsample_net.deconv.bias is not None


@pytest.mark.parametrize("cls, dims", [(nn.Conv2d, 2), (nn.ConvTranspose2d, 2), (nn.Conv3d, 3), (nn.ConvTranspose3d, 3)])
@pytest.mark.parametrize("groups, bias", [(1, False), (2, True)])
def test_fold_single_pair_groups(cls, dims, groups, bias):
    torch.manual_seed(0)
    conv = cls(4, 6, 3, padding=1, groups=groups, bias=bias).double()
    bn = randomise_bn(nn.Sequential((nn.BatchNorm2d if dims == 2 else nn.BatchNorm3d)(6))).double().eval()[0]
    x = torch.randn(2, 4, *([5] * dims), dtype=torch.double)
    with torch.no_grad():
        ref = bn(conv(x))
        _fold(conv, bn)
        assert conv.bias is not None
        torch.testing.assert_close(conv(x), ref, rtol=1e-12, atol=1e-12)
