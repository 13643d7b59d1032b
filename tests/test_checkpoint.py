"""Checkpoints save only what loads back: the recipe rebuilds the module, extras load with
weights_only, wrappers are taken off; loading refuses what does not fit, strict or not; build_model
refuses settings of the wrong kind with a ValueError."""
import warnings

import numpy as np
import pytest
import torch

import costformer
from costformer import build_model
from costformer.checkpoint import CheckpointError, load_checkpoint, load_model, save_checkpoint


def test_the_recipe_must_rebuild_the_saved_module(tmp_path):
    cas = build_model("casmvsnet", ndepths=(16, 16, 8))  # a setting that changes no tensor shape
    with pytest.raises(ValueError, match=r"ndepths: recipe \(48, 32, 8\), model \(16, 16, 8\)"):
        save_checkpoint(tmp_path / "a.pt", cas, "casmvsnet")
    save_checkpoint(tmp_path / "a.pt", cas, "casmvsnet", {"ndepths": (16, 16, 8)})
    assert load_model(tmp_path / "a.pt").config["ndepths"] == (16, 16, 8)
    cf = build_model("costformer-patchmatchnet")
    with pytest.raises(ValueError, match="is not what build_model\\('patchmatchnet'"):
        save_checkpoint(tmp_path / "b.pt", cf, "patchmatchnet")
    with pytest.raises(ValueError, match="does not build"):
        save_checkpoint(tmp_path / "b.pt", cf, "no-such-net")
    assert not (tmp_path / "b.pt").exists()


def test_a_compiled_module_is_saved_unwrapped(tmp_path):
    m = build_model("patchmatchnet")
    save_checkpoint(tmp_path / "c.pt", torch.compile(m), "patchmatchnet")
    ck = load_checkpoint(tmp_path / "c.pt")
    assert not any(k.startswith("_orig_mod.") for k in ck["model"])
    load_model(tmp_path / "c.pt")


def test_extras_that_would_not_load_are_refused_before_the_good_file_is_replaced(tmp_path):
    m = build_model("patchmatchnet")
    save_checkpoint(tmp_path / "last.pt", m, "patchmatchnet", step=1)
    with pytest.raises(ValueError, match="would not load back with weights_only=True .*Unsupported global"):
        save_checkpoint(tmp_path / "last.pt", m, "patchmatchnet", step=np.float64(2.0))
    assert load_checkpoint(tmp_path / "last.pt")["step"] == 1  # the good one is still there
    torch.save({"format": "costformer-checkpoint", "x": np.float64(1.0)}, tmp_path / "np.pt")
    with pytest.raises(CheckpointError, match="refuses to load .*Unsupported global") as e:
        load_checkpoint(tmp_path / "np.pt")
    assert "\x1b[" not in str(e.value)  # no terminal colour codes in the one error line


def test_non_strict_loading_refuses_a_file_with_nothing_of_the_model(tmp_path):
    pmn = build_model("patchmatchnet")
    save_checkpoint(tmp_path / "p.pt", pmn, "patchmatchnet")
    ck = load_checkpoint(tmp_path / "p.pt")
    ck["model"] = {"backbone." + k: v for k, v in ck["model"].items()}  # every key under another prefix
    torch.save(ck, tmp_path / "prefixed.pt")
    for strict in (True, False):
        with pytest.raises(CheckpointError, match="do not fit"):
            load_model(tmp_path / "prefixed.pt", strict=strict)
    ck = load_checkpoint(tmp_path / "p.pt")
    key = next(k for k in ck["model"] if k.endswith("conv0.conv.weight"))
    ck["model"][key] = ck["model"][key][:1]  # one tensor of another shape
    torch.save(ck, tmp_path / "shape.pt")
    with pytest.raises(CheckpointError, match="of another shape"):
        load_model(tmp_path / "shape.pt", strict=False)
    ck = load_checkpoint(tmp_path / "p.pt")
    del ck["model"][key]
    torch.save(ck, tmp_path / "partial.pt")
    with pytest.warns(UserWarning, match="loaded non-strictly: 1 of the model's"):
        load_model(tmp_path / "partial.pt", strict=False)


def test_settings_of_the_wrong_kind_are_value_errors():
    for name, kw, needle in (("costformer-patchmatchnet", {"use_rdact": "false"}, "use_rdact takes true or false"),
                             ("costformer-patchmatchnet", {"use_rrt": 1}, "use_rrt takes true or false"),
                             ("costformer-patchmatchnet", {"mlp_ratio": "4"}, "mlp_ratio takes a number"),
                             ("costformer-patchmatchnet", {"groups": 4}, "cannot use the settings"),
                             ("costformer-patchmatchnet", {"groups": (0, 8, 8)}, "cannot use the settings")):
        with pytest.raises(ValueError, match=needle):
            build_model(name, **kw)
    with pytest.raises(TypeError, match="unknown settings"):
        build_model("patchmatchnet", bogus=1)


def test_a_bad_config_in_a_checkpoint_is_a_checkpoint_error(tmp_path):
    ck = {"format": "costformer-checkpoint", "version": 1, "model_name": "costformer-patchmatchnet",
          "config": {"groups": [0, 8, 8]}, "model": {}}
    torch.save(ck, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="cannot build its model"):
        load_model(tmp_path / "bad.pt")


def test_subpackages_are_reachable_after_a_bare_import():
    assert callable(costformer.models.fold_batchnorm) and callable(costformer.checkpoint.load_model)
    with pytest.raises(AttributeError):
        costformer.no_such_thing  # noqa: B018


def test_infer_scene_leaves_the_callers_model_as_it_was(tmp_path, render_scene):
    from costformer.data import MVSSceneDataset
    from costformer.eval.infer import infer_scene

    scene = render_scene("ckpt_infer", views=2, width=32, height=24, seed=2, gt_density=0.1)
    model = build_model("patchmatchnet").train()
    ds = MVSSceneDataset(scene, convention="mvsnet", num_views=2, load_depth=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        infer_scene(model, ds, tmp_path, write_png=False)
    assert model.training
