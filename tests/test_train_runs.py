"""``costformer train`` and its run folder: a previous run is never overwritten silently, --resume
refuses changed settings and other data, bad settings fail before any step, Ctrl-C keeps the
checkpoint whole (and writes the last completed step), non-finite numbers never reach a checkpoint."""
import json
import os
import shutil
from dataclasses import asdict, replace
from unittest import mock

import pytest
import torch

from costformer import cli
from costformer import train as train_module
from costformer.checkpoint import load_checkpoint
from costformer.models.patchmatchnet import PatchmatchNet
from costformer.train import RESUME_MAY_CHANGE, TrainConfig, check_resume, synthetic_scene_dirs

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
    assert set(RESUME_MAY_CHANGE) == {"log_every", "checkpoint_every", "workers", "cache", "time_limit", "cuda_graphs"}
    rc, stdout, err = train(capsys, out, cache, "--resume", "--log-every", "5", "--checkpoint-every", "7",
                            "--workers", "0", "--cache", str(tmp_path / "other_cache"), "--time-limit", "60",
                            "--no-cuda-graphs")
    assert rc == 0 and "is at step 2 of 2" in stdout, err


def test_bad_settings_fail_before_anything_is_written(tmp_path, cache, capsys):
    out = tmp_path / "bad"
    cases = {("--checkpoint-every", "0"): "--checkpoint-every must be at least 1",
             ("--log-every", "0"): "--log-every must be at least 1",
             ("--width", "100"): "multiples of 8", ("--views", "1"): "--views must be at least 2",
             ("--model", "foo"): "unknown --model 'foo'",
             ("--model-overrides", '{"bogus": 1}'): "unknown settings ['bogus']",
             ("--model-overrides", "{"): "not valid JSON", ("--steps", "0"): "--steps must be at least 1",
             ("--time-limit", "-1"): "--time-limit must be at least 0",
             # 2 scenes x 3 views = 6 samples: a batch of 7 would repeat samples
             ("--batch-size", "7"): "--batch-size 7 samples a step, but the training set at 'synthetic' has only 6",
             ("--split", "val"): "--split chooses the scans of --format dtu",
             ("--device", "gpu"): "--device 'gpu' is not a device", ("--device", "CUDA"): "--device 'CUDA' is not a device",
             ("--device", "nonsense"): "is not a device", ("--device", "mps"): "runs on cpu or cuda (cuda:N), not mps"}
    if not torch.cuda.is_available():
        cases[("--device", "cuda")] = "--device 'cuda': CUDA is not available here"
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
            f.write(b"partial")  # (save_checkpoint hands torch.save its temporary file, open)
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
    assert rc == 0 and "initialised 242 of 622 tensors" in stdout, err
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
    assert rc == 0 and "initialised 622 of 622 tensors" in stdout and "left at" not in stdout

    bad = tmp_path / "bad"
    from costformer.checkpoint import save_checkpoint
    from costformer.models import build_model

    save_checkpoint(tmp_path / "cas.pt", build_model("casmvsnet"), "casmvsnet")
    refused(train(capsys, bad, cache, "--init", str(tmp_path / "cas.pt")), "another backbone")
    refused(train(capsys, bad, cache, "--init", os.path.join(weights, "patchmatchnet.pt"), "--model-overrides",
                  '{"groups": [4, 4, 4]}'), "other shapes")
    save_checkpoint(tmp_path / "foreign.pt", torch.nn.Linear(2, 2).state_dict(), "patchmatchnet")
    refused(train(capsys, bad, cache, "--init", str(tmp_path / "foreign.pt")), "none of its 2 tensors matches")
    refused(train(capsys, bad, cache, "--init", str(tmp_path / "missing.pt")), "not found")
    assert not bad.exists()


def records(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def finite(state):
    return all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())


def test_a_nonfinite_loss_stops_the_run_before_its_backward_pass(tmp_path, cache, capsys, monkeypatch):
    real_loss, real_backward, calls, backwards = PatchmatchNet.loss, torch.Tensor.backward, [], []

    def loss(self, *args):
        value, terms = real_loss(self, *args)
        calls.append(1)
        return (value + float("nan"), terms) if len(calls) == 2 else (value, terms)

    def backward(self, *args, **kwargs):
        backwards.append(len(calls))
        return real_backward(self, *args, **kwargs)

    monkeypatch.setattr(PatchmatchNet, "loss", loss)
    monkeypatch.setattr(torch.Tensor, "backward", backward)
    out = tmp_path / "run"
    refused(train(capsys, out, cache, "--checkpoint-every", "1", steps=3), "step 2: the loss is not finite (loss nan",
            "stopped before its backward pass", f"{out / 'last.pt'} keeps the last good checkpoint (step 1)")
    assert backwards == [1]  # (PatchmatchNet's grid_sample backward on a NaN crashes the process on the CPU)
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["step"] == 1 and finite(ckpt["model"]) and steps_logged(out) == [1]


def test_nonfinite_gradients_skip_the_update_and_never_reach_a_checkpoint(tmp_path, cache, capsys, monkeypatch):
    real_loss, calls, saved = PatchmatchNet.loss, [], {}
    nan_at = {2}

    def loss(self, *args):
        value, terms = real_loss(self, *args)
        calls.append(1)
        if len(calls) in nan_at or "all" in nan_at:
            value = value + torch.sqrt((next(self.parameters()).sum() * 0).abs())  # adds 0, its gradient is NaN
        return value, terms

    real_save = train_module.save_checkpoint

    def save(path, state, *args, **kwargs):
        sd = state.state_dict() if hasattr(state, "state_dict") else state
        saved[kwargs["step"]] = {k: v.clone() for k, v in sd.items()}
        return real_save(path, state, *args, **kwargs)

    monkeypatch.setattr(PatchmatchNet, "loss", loss)
    monkeypatch.setattr(train_module, "save_checkpoint", save)
    out = tmp_path / "run"
    rc, stdout, err = train(capsys, out, cache, "--checkpoint-every", "1", steps=3)
    assert rc == 0, err
    assert "costformer train: warning: step 2: the gradients are not finite (norm nan)" in err and "update skipped" in err
    assert "(1 step(s) skipped: non-finite gradients)" in stdout
    assert all(finite(state) for state in saved.values())
    params = {k for k, _ in PatchmatchNet().named_parameters()}
    assert all(torch.equal(saved[1][k], saved[2][k]) for k in params)  # step 2 changed no weight
    assert not all(torch.equal(saved[2][k], saved[3][k]) for k in params)  # step 3 did
    logged = records(out)
    assert [(r["step"], r["skipped_steps"], r["grad_norm"] is None) for r in logged] == [(1, 0, False), (2, 1, True), (3, 1, False)]
    assert load_checkpoint(out / "last.pt")["skipped_steps"] == 1
    # gradients that stay non-finite stop the run
    monkeypatch.setattr(train_module, "MAX_SKIPPED_IN_A_ROW", 2)
    nan_at.add("all")
    rc, _, err = train(capsys, tmp_path / "stuck", cache, steps=3)
    assert rc == 2 and err.splitlines()[-1].startswith("costformer train: error: steps 1-2: the gradients were not "
                                                       "finite 2 times in a row"), err
    assert "no checkpoint had been written" in err and "lr_scheduler" not in err and "Traceback" not in err
    assert not (tmp_path / "stuck" / "last.pt").exists()


def test_device_index_is_kept_in_one_process(monkeypatch):
    from costformer.devices import parse_device
    from costformer.train import init_distributed

    monkeypatch.delenv("WORLD_SIZE", raising=False)
    monkeypatch.delenv("LOCAL_RANK", raising=False)
    assert parse_device("cpu") == torch.device("cpu") and parse_device(" cpu ") == torch.device("cpu")
    with mock.patch.object(torch.cuda, "is_available", return_value=True), \
            mock.patch.object(torch.cuda, "device_count", return_value=2), \
            mock.patch.object(torch.cuda, "set_device") as set_device:
        assert init_distributed("cuda:1").device == torch.device("cuda", 1)
        set_device.assert_called_with(torch.device("cuda", 1))
        assert init_distributed("cuda").device == torch.device("cuda", 0)
        with pytest.raises(ValueError, match="has 2 CUDA device"):
            parse_device("cuda:2")
        monkeypatch.setenv("WORLD_SIZE", "2")
        with pytest.raises(ValueError, match="under torchrun"):
            init_distributed("cuda:1")


def test_resume_compares_the_data_by_absolute_path_and_content(tmp_path, cache, capsys, monkeypatch):
    dirs = synthetic_scene_dirs(str(cache), 2, 0, 3, 32, 32)  # TINY's scenes, as a folder of eval-layout scenes
    a, b = tmp_path / "a", tmp_path / "b"
    for root, scenes in ((a, dirs), (b, dirs[1:])):
        (root / "data").mkdir(parents=True)
        for d in scenes:
            os.symlink(d, root / "data" / os.path.basename(d))
    out, data = tmp_path / "run", ("--data", "data", "--format", "eval")
    monkeypatch.chdir(a)
    assert train(capsys, out, cache, *data)[0] == 0
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["train_config"]["data"] == str(a / "data") and ckpt["dataset"]["size"] == 6
    monkeypatch.chdir(b)  # the same relative --data is other data
    refused(train(capsys, out, cache, *data, "--resume"), f"data: saved '{a / 'data'}', now '{b / 'data'}'")
    monkeypatch.chdir(a)
    gone = a / "data" / os.path.basename(dirs[0])
    os.remove(gone)  # the same folder with other content
    refused(train(capsys, out, cache, *data, "--resume"), "trained on 6 samples", "now has 3")
    os.symlink(dirs[0], gone)
    rc, stdout, err = train(capsys, out, cache, *data, "--resume", "--model", "PatchmatchNet")  # the registry's spelling
    assert rc == 0 and "is at step 2 of 2" in stdout, err
    # a checkpoint from before: relative --data, no split, no dataset identity; resumable as before
    blob = torch.load(out / "last.pt", weights_only=True)
    blob["train_config"]["data"] = "data"
    del blob["train_config"]["split"], blob["dataset"]
    torch.save(blob, out / "last.pt")
    rc, stdout, err = train(capsys, out, cache, *data, "--resume")
    assert rc == 0 and "is at step 2 of 2" in stdout, err


def test_split_is_part_of_the_run_config():
    cfg = TrainConfig(data="/dtu", format="dtu", width=640, height=512)
    assert cfg.normalised().split == "train" and replace(cfg, split=" 4, 2,4").normalised().split == "2,4"
    assert TrainConfig().normalised().split == "" and replace(cfg, format="blendedmvs").normalised().split == "train"
    saved = asdict(cfg.normalised())
    check_resume(saved, cfg, "last.pt")
    with pytest.raises(ValueError, match="split: saved 'train', now 'val'"):
        check_resume(saved, replace(cfg, split="val"), "last.pt")
    del saved["split"]  # a run from before --split trained on every scan
    with pytest.raises(ValueError, match=r"split: saved 'all', now 'train' \(the run is from before --split"):
        check_resume(saved, cfg, "last.pt")
    check_resume(saved, replace(cfg, split="all"), "last.pt")
    with pytest.raises(ValueError, match="for --format dtu give train, val, eval, all or scan numbers"):
        replace(cfg, split="test").validate()


def test_interval_scale_is_part_of_the_run_config():
    cfg = TrainConfig(data="/dtu", format="dtu", width=640, height=512)
    assert cfg.normalised().interval_scale == 1.06  # MVSNet's DTU reading
    assert replace(cfg, format="eval").normalised().interval_scale == 1.0
    assert TrainConfig().normalised().interval_scale == 1.0
    assert replace(cfg, interval_scale=1).normalised().interval_scale == 1.0
    saved = asdict(cfg.normalised())
    check_resume(saved, cfg, "last.pt")
    with pytest.raises(ValueError, match="interval_scale: saved 1.06, now 1.0"):
        check_resume(saved, replace(cfg, interval_scale=1.0), "last.pt")
    del saved["interval_scale"]  # a run from before --interval-scale read 2.5 mm as 2.5 mm
    with pytest.raises(ValueError, match=r"interval_scale: saved 1.0, now 1.06 \(the run is from before --interval"):
        check_resume(saved, cfg, "last.pt")
    check_resume(saved, replace(cfg, interval_scale=1.0), "last.pt")
    check_resume({k: v for k, v in asdict(TrainConfig().normalised()).items() if k != "interval_scale"},
                 TrainConfig(), "last.pt")  # a synthetic run of before: nothing changed
    for bad, needle in ((0.0, "finite number > 0"), (float("nan"), "finite number > 0")):
        with pytest.raises(ValueError, match=needle):
            replace(cfg, interval_scale=bad).validate()
    with pytest.raises(ValueError, match="--interval-scale applies to the MIN INTERVAL cams"):
        TrainConfig(interval_scale=1.06).validate()


def test_temporary_files_of_a_killed_save_are_removed(tmp_path, cache, capsys):
    from costformer.train import run_files

    out = tmp_path / "run"
    assert train(capsys, out, cache)[0] == 0
    junk = out / ".last.pt.k1ll3d.tmp"  # what a process killed inside torch.save leaves
    junk.write_bytes(b"half a checkpoint")
    assert str(junk) in run_files(str(out))
    rc, stdout, _ = train(capsys, out, cache, "--resume")
    assert rc == 0 and not junk.exists() and ".last.pt.k1ll3d.tmp" in stdout
    junk.write_bytes(b"half a checkpoint")
    assert train(capsys, out, cache, "--overwrite")[0] == 0 and not junk.exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / ".last.pt.x.tmp").write_bytes(b"")
    refused(train(capsys, other, cache), "temporary files of a checkpoint or log write that was killed")


def test_resume_after_a_kill_in_the_middle_of_a_log_line(tmp_path, cache, capsys, monkeypatch):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    real = train_module._Logger.scalars

    def scalars(self, step, values):
        if step == 4:  # killed while appending step 4's line, after the step-2 checkpoint
            with open(self.path, "a") as f:
                f.write('{"step": 4, "lo')
            if self.tb is not None:
                self.tb.flush()  # step 3 is in TensorBoard
            raise RuntimeError("killed")
        real(self, step, values)

    monkeypatch.setattr(train_module._Logger, "scalars", scalars)
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="killed"):
        train(capsys, out, cache, "--checkpoint-every", "2", steps=4)
    monkeypatch.undo()
    assert load_checkpoint(out / "last.pt")["step"] == 2
    rc, _, err = train(capsys, out, cache, "--checkpoint-every", "2", "--resume", steps=4)
    assert rc == 0 and "skipped 1 line(s) that do not parse as a log record (line 4" in err, err
    assert steps_logged(out) == [1, 2, 3, 4]
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("loss")] == [1, 2, 3, 4]  # the killed run's step 3 is hidden (purge_step)


def test_resumed_event_file_sorts_after_the_killed_runs(tmp_path):
    """A resumed run's TensorBoard file is named in a later second than the newest one there, so it
    sorts after it (in one second, counter 10 would sort before 9 and undo the purge)."""
    import time

    from costformer.train import _after_newest_event_file

    now = int(time.time())
    (tmp_path / f"events.out.tfevents.{now:010d}.host.1.9").write_bytes(b"")
    _after_newest_event_file(str(tmp_path))
    assert int(time.time()) > now
    _after_newest_event_file(str(tmp_path / "missing"))  # no folder yet: nothing to wait for


def test_logged_lr_is_the_rate_of_the_step(tmp_path, cache, capsys, monkeypatch):
    used, real = [], torch.optim.Adam.step

    def step(self, *args, **kwargs):
        used.append(self.param_groups[0]["lr"])
        return real(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", step)
    assert train(capsys, tmp_path / "run", cache, steps=4)[0] == 0
    assert [r["lr"] for r in records(tmp_path / "run")] == used == [1e-3, 1e-3, 5e-4, 2.5e-4]


def test_lr_milestones_on_one_step_still_halve_twice():
    from costformer.train import make_optimizer

    opt, sched = make_optimizer(torch.nn.Linear(1, 1), TrainConfig(steps=2, lr=1.0))  # milestones 1, 2, 2
    rates = []
    for _ in range(2):
        opt.step()
        sched.step()
        rates.append(opt.param_groups[0]["lr"])
    assert rates == [0.5, 0.125]


def test_ctrl_c_between_updates_writes_the_last_completed_step(tmp_path, cache, capsys, monkeypatch):
    straight = tmp_path / "straight"
    assert train(capsys, straight, cache, "--checkpoint-every", "100", steps=4)[0] == 0
    real, calls = PatchmatchNet.loss, []

    def loss(self, *args):
        calls.append(1)
        if len(calls) == 3:  # Ctrl-C after step 3's forward (which changed the batch-norm statistics)
            raise KeyboardInterrupt
        return real(self, *args)

    monkeypatch.setattr(PatchmatchNet, "loss", loss)
    out = tmp_path / "run"
    rc, _, err = train(capsys, out, cache, "--checkpoint-every", "100", steps=4)
    monkeypatch.undo()
    assert rc == 130 and f"wrote {out / 'last.pt'} at step 2, the last completed step" in err, err
    assert load_checkpoint(out / "last.pt")["step"] == 2
    assert train(capsys, out, cache, "--checkpoint-every", "100", "--resume", steps=4)[0] == 0
    assert [(r["step"], r["loss"]) for r in records(out)] == [(r["step"], r["loss"]) for r in records(straight)]
    a, b = load_checkpoint(straight / "last.pt")["model"], load_checkpoint(out / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)  # the same run, as if never interrupted
    # Ctrl-C inside an optimiser update: nothing more is written
    def step(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(torch.optim.Adam, "step", step)
    rc, _, err = train(capsys, tmp_path / "mid", cache, "--checkpoint-every", "100", steps=4)
    assert rc == 130 and "interrupted during an update" in err and not (tmp_path / "mid" / "last.pt").exists()


def test_inference_on_a_gpu_autotunes_convolutions_as_the_benchmarks_time_them():
    from costformer.devices import autotune_convolutions

    saved = torch.backends.cudnn.benchmark
    try:
        torch.backends.cudnn.benchmark = False
        autotune_convolutions("cpu")
        assert torch.backends.cudnn.benchmark is False
        autotune_convolutions(torch.device("cuda", 0))  # (a device object needs no GPU)
        assert torch.backends.cudnn.benchmark is True
    finally:
        torch.backends.cudnn.benchmark = saved
