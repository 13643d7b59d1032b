"""``costformer train`` and its run folder: a previous run is never overwritten silently, --resume
refuses changed settings, bad settings fail before any step, Ctrl-C keeps the checkpoint whole."""
import json
import os
import shutil

import pytest
import torch

from costformer import cli
from costformer.checkpoint import load_checkpoint
from costformer.train import RESUME_MAY_CHANGE

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--model", "patchmatchnet", "--scenes", "2", "--scene-views", "3", "--width", "32", "--height", "32",
        "--views", "2", "--batch-size", "1", "--log-every", "1", "--no-progress", "--device", "cpu"]


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("synthetic")


def train(capsys, out, cache, *extra, steps=2):
    capsys.readouterr()
    rc = cli.main(["train", "--out", str(out), "--cache", str(cache), "--steps", str(steps), *TINY, *extra])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def steps_logged(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line)["step"] for line in f]


def refused(result, *needles):
    rc, _, err = result
    assert rc == 2 and err.startswith("costformer train: error: ") and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, (needle, err)


def test_a_previous_run_is_refused_unless_resume_or_overwrite(tmp_path, cache, capsys):
    out = tmp_path / "run"
    assert train(capsys, out, cache)[0] == 0
    before = (out / "last.pt").read_bytes()
    refused(train(capsys, out, cache), "already holds a run", "step 2 of 2", "--resume", "--overwrite")
    assert (out / "last.pt").read_bytes() == before and steps_logged(out) == [1, 2]
    events = os.listdir(out / "tensorboard") if (out / "tensorboard").is_dir() else []
    rc, stdout, _ = train(capsys, out, cache, "--overwrite")
    assert rc == 0 and "deleted the previous run's last.pt, metrics.jsonl" in stdout
    assert "warning: CostFormer" not in stdout  # a backbone alone has no plug-in windows
    assert steps_logged(out) == [1, 2]  # afresh, not appended
    if events:
        assert not set(events) & set(os.listdir(out / "tensorboard"))  # the old events are gone
    # logs of a run killed before its first checkpoint count as a run too; --resume restarts it cleanly
    killed = tmp_path / "killed"
    killed.mkdir()
    (killed / "metrics.jsonl").write_text('{"step": 1, "loss": 1.0}\n')
    refused(train(capsys, killed, cache), "logs (no checkpoint yet)")
    assert train(capsys, killed, cache, "--resume")[0] == 0 and steps_logged(killed) == [1, 2]


def test_resume_refuses_every_changed_setting_of_the_run(tmp_path, cache, capsys):
    out = tmp_path / "run"
    assert train(capsys, out, cache)[0] == 0
    changes = {"--width": "40", "--height": "40", "--views": "3", "--scenes": "3", "--scene-views": "4",
               "--format": "dtu", "--convention": "min_max", "--grad-clip": "1", "--lr": "0.01", "--rig": "fixed",
               "--seed": "1", "--scene-seed": "1", "--batch-size": "2", "--model-overrides": '{"groups": [4, 4, 4]}'}
    for flag, value in changes.items():
        key = flag[2:].replace("-", "_")
        refused(train(capsys, out, cache, "--resume", flag, value), f"{key}: saved ", "--log-every")
    refused(train(capsys, out, cache, "--resume", "--bf16"), "bf16: saved False, now True")
    refused(train(capsys, out, cache, "--resume", "--model", "costformer-patchmatchnet"), "model: saved 'patchmatchnet'")
    refused(train(capsys, out, cache, "--resume", steps=4), "a run of 2 steps", "--steps 4", "another run")
    assert set(RESUME_MAY_CHANGE) == {"log_every", "checkpoint_every", "workers", "cache"}
    rc, stdout, err = train(capsys, out, cache, "--resume", "--log-every", "5", "--checkpoint-every", "7",
                            "--workers", "0", "--cache", str(tmp_path / "other_cache"))
    assert rc == 0 and "is at step 2 of 2" in stdout, err


def test_bad_settings_fail_before_anything_is_written(tmp_path, cache, capsys):
    out = tmp_path / "bad"
    cases = {("--checkpoint-every", "0"): "--checkpoint-every must be at least 1",
             ("--log-every", "0"): "--log-every must be at least 1",
             ("--width", "100"): "multiples of 8", ("--views", "1"): "--views must be at least 2",
             ("--model", "foo"): "unknown --model 'foo'",
             ("--model-overrides", '{"bogus": 1}'): "unknown settings ['bogus']",
             ("--model-overrides", "{"): "not valid JSON", ("--steps", "0"): "--steps must be at least 1"}
    for extra, needle in cases.items():
        refused(train(capsys, out, cache, *extra), needle)
        assert not out.exists(), extra
    run = tmp_path / "weights"
    run.mkdir()
    shutil.copy(os.path.join(ROOT, "costformer", "weights", "patchmatchnet.pt"), run / "last.pt")
    refused(train(capsys, run, cache, "--resume"), "is a weights file", "not a training checkpoint")


def test_data_that_cannot_train_is_refused(tmp_path, cache, capsys):
    scene = tmp_path / "scene"
    assert cli.main(["render", str(scene), "--views", "3", "--width", "32", "--height", "32", "--gt-density", "0.1"]) == 0
    out = tmp_path / "out"
    refused(train(capsys, out, cache, "--data", str(scene), "--format", "dtu"), "fixed image size 640x512")
    shutil.rmtree(scene / "depths")
    refused(train(capsys, out, cache, "--data", str(scene)), "needs ground-truth depth maps", "3 of 3")
    assert not out.exists()


def test_ctrl_c_during_a_checkpoint_leaves_the_last_one_whole(tmp_path, cache, capsys, monkeypatch):
    out = tmp_path / "run"
    real_save = torch.save
    saves = []

    def interrupted_save(obj, f, *args, **kwargs):
        saves.append(obj["step"])
        if len(saves) == 2:  # Ctrl-C in the middle of writing the second checkpoint
            with open(f, "wb") as fh:
                fh.write(b"partial")
            raise KeyboardInterrupt
        return real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", interrupted_save)
    rc, _, err = train(capsys, out, cache, "--checkpoint-every", "1", steps=3)
    monkeypatch.undo()
    assert rc == 130 and "costformer train: interrupted" in err and "Traceback" not in err
    assert load_checkpoint(out / "last.pt")["step"] == 1
    assert sorted(os.listdir(out)) == sorted(n for n in ("last.pt", "metrics.jsonl", "tensorboard") if (out / n).exists())


def test_init_fine_tunes_from_weights_and_checkpoints(tmp_path, cache, capsys):
    from costformer.models import build_model
    from costformer.train import init_weights

    weights = os.path.join(ROOT, "costformer", "weights")
    backbone = load_checkpoint(os.path.join(weights, "patchmatchnet.pt"))["model"]
    model = build_model("costformer-patchmatchnet")
    report = init_weights(model, "costformer-patchmatchnet", os.path.join(weights, "patchmatchnet.pt"))
    assert f"initialised {len(backbone)} of {len(model.state_dict())} tensors" in report
    assert "left at their initialisation: backbone.cost_transformers" in report and "backbone.regression_transformers" in report
    for k, v in backbone.items():
        assert torch.equal(model.state_dict()["backbone." + k], v), k

    out = tmp_path / "fine"
    rc, stdout, err = train(capsys, out, cache, "--model", "costformer-patchmatchnet", "--init",
                            os.path.join(weights, "patchmatchnet.pt"), steps=1)
    assert rc == 0 and "initialised 212 of 592 tensors" in stdout, err
    # at 32x32 every RDACT's grid is within its window: said once, before the first step's line
    assert stdout.count("warning: CostFormer plug-ins attend in windows no smaller than their token grid at 32x32") == 1
    assert stdout.index("warning: CostFormer") < stdout.index("step 1:")
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["train_config"]["init"] == os.path.join(weights, "patchmatchnet.pt") and ckpt["step"] == 1
    rc, stdout, _ = train(capsys, out, cache, "--model", "costformer-patchmatchnet", "--resume", steps=1)
    assert rc == 0 and "is at step 1 of 1" in stdout and "initialised" not in stdout  # keeps its --init
    refused(train(capsys, out, cache, "--model", "costformer-patchmatchnet", "--resume", "--init", str(out / "last.pt"),
                  steps=1), "--init starts a new run", "--resume")
    # a training checkpoint initialises too (its model only)
    rc, stdout, _ = train(capsys, tmp_path / "again", cache, "--model", "costformer-patchmatchnet", "--init",
                          str(out / "last.pt"), steps=1)
    assert rc == 0 and "initialised 592 of 592 tensors" in stdout and "left at" not in stdout

    bad = tmp_path / "bad"
    refused(train(capsys, bad, cache, "--init", os.path.join(weights, "casmvsnet.pt")), "another backbone")
    refused(train(capsys, bad, cache, "--init", os.path.join(weights, "patchmatchnet.pt"), "--model-overrides",
                  '{"groups": [4, 4, 4]}'), "other shapes")
    from costformer.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "foreign.pt", torch.nn.Linear(2, 2), "patchmatchnet")
    refused(train(capsys, bad, cache, "--init", str(tmp_path / "foreign.pt")), "none of its 2 tensors matches")
    refused(train(capsys, bad, cache, "--init", str(tmp_path / "missing.pt")), "not found")
    assert not bad.exists()
