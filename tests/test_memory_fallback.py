"""``infer``'s memory fallback: a forward that runs out of device memory is run again without
CUDA graphs, in bf16, then on shrunk images — each step said once — or stops with one clear
error; never an out-of-memory traceback, and the maps always come back at the input size."""
from __future__ import annotations

import warnings

import pytest
import torch

from costformer.eval.infer import SMALLEST_FALLBACK_SCALE, DoesNotFit, MemoryFallback
from costformer.models.graphed import GraphedInference
from costformer.testing import toy_batch


class NeedsPixels:
    """A stand-in model: out of memory above ``limit`` pixels per view; else depth = fx / 100
    of the reference view (so a wrong intrinsics scaling shows) and a confidence map."""

    def __init__(self, limit: int):
        self.limit, self.calls = limit, []

    def __call__(self, images, intrinsics, extrinsics, depth_min, depth_max):
        h, w = images.shape[-2:]
        self.calls.append((w, h, torch.is_autocast_enabled(images.device.type)))
        if h * w > self.limit:
            raise torch.OutOfMemoryError(f"CUDA out of memory. Tried to allocate {h * w} bytes")
        depth = (intrinsics[:, 0, 0, 0] / w).view(-1, 1, 1, 1).expand(-1, 1, h, w)
        return {"depth": depth.clone(), "confidence": torch.rand(images.shape[0], h, w)}


def _batch(w=96, h=64):
    return [t for t in toy_batch(1, 3, h, w, "cpu", seed=0)]


def test_a_forward_that_fits_runs_once_and_unchanged():
    model = NeedsPixels(limit=10**9)
    args = _batch()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = MemoryFallback(model, "cpu")(*args, where="view 0")
    assert model.calls == [(96, 64, False)]
    assert out["depth"].shape == (1, 1, 64, 96)


def test_out_of_memory_shrinks_the_images_and_returns_maps_at_the_input_size():
    model = NeedsPixels(limit=96 * 64 // 2 - 100)  # 68x45 is too many: two 1/sqrt(2) steps
    args = _batch()
    run = MemoryFallback(GraphedInference(model), "cpu")
    with pytest.warns(UserWarning) as record:
        out = run(*args, where="view 7")
    messages = [str(r.message) for r in record]
    assert any("no CUDA graphs" in m for m in messages) and any("shrunk to 0.50" in m for m in messages), messages
    assert all("view 7" in m for m in messages)
    assert [c[:2] for c in model.calls] == [(96, 64), (96, 64), (68, 45), (48, 32)]
    assert out["depth"].shape == (1, 1, 64, 96) and out["confidence"].shape == (1, 1, 64, 96)
    # the intrinsics were scaled with the images: fx / w is the same at every size
    full = args[1][0, 0, 0, 0] / 96
    assert torch.allclose(out["depth"], full.expand_as(out["depth"]), rtol=1e-5)
    with warnings.catch_warnings():  # the fallback is kept: the next view runs shrunk at once, quietly
        warnings.simplefilter("error")
        run(*args, where="view 8")
    assert model.calls[-1][:2] == (48, 32)


def test_out_of_memory_everywhere_is_one_clear_error():
    model = NeedsPixels(limit=0)
    with pytest.warns(UserWarning), pytest.raises(DoesNotFit) as err:
        MemoryFallback(model, "cpu")(*_batch(), where="view 3")
    msg = str(err.value)
    assert "view 3" in msg and "96x64 with 3 views" in msg and "--num-views" in msg and "--max-size" in msg
    smallest = min(w for w, _, _ in model.calls)
    assert smallest >= 96 * SMALLEST_FALLBACK_SCALE - 1


class Raises:
    """A stand-in model that raises ``error`` on its first ``times`` calls, then gives a depth."""

    def __init__(self, error, times=1):
        self.error, self.times, self.calls = error, times, 0

    def __call__(self, images, *rest):
        self.calls += 1
        if self.calls <= self.times:
            raise self.error
        return {"depth": images[:, 0, :1].clone()}


@pytest.mark.parametrize("message", ["cuDNN error: CUDNN_STATUS_ALLOC_FAILED",
                                     "CUDA error: CUBLAS_STATUS_ALLOC_FAILED when calling cublasCreate",
                                     "CUDA out of memory. Tried to allocate 2.00 MiB"])
def test_a_library_that_cannot_allocate_falls_back_too(message):
    model = Raises(RuntimeError(message))
    with pytest.warns(UserWarning, match="ran out of device memory"):
        out = MemoryFallback(model, "cpu")(*_batch(), where="view 0")
    assert model.calls == 2 and out["depth"].shape[-2:] == (64, 96)


def test_another_error_is_not_taken_for_memory():
    model = Raises(RuntimeError("Offset increment outside graph capture encountered unexpectedly"))
    with pytest.raises(RuntimeError, match="Offset increment"):
        MemoryFallback(model, "cpu")(*_batch(), where="view 0")
    assert model.calls == 1


def test_the_cli_says_it_in_one_line(tmp_path, monkeypatch, capsys):
    from costformer import cli
    from costformer.eval import infer

    def no_memory(self, *args, where=""):
        raise DoesNotFit(f"{where}: 1920x1056 with 5 views does not fit")
    monkeypatch.setattr(infer.MemoryFallback, "__call__", no_memory)
    from costformer.data.synthetic import write_scene  # a real scene folder, made here

    scene = tmp_path / "scene"
    write_scene(scene, seed=0, num_views=3, width=64, height=48, num_src=2, gt_density=0.01)
    rc = cli.main(["infer", str(scene), "--model", "patchmatchnet", "--convention", "mvsnet", "--no-png",
                   "--num-views", "3", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("costformer infer: error: ") and "does not fit" in err[-1], err


@pytest.mark.gpu
def test_a_real_out_of_memory_on_the_gpu_falls_back_without_a_traceback(tmp_path):
    """bench_fallback on a small scene: under a cap far below its fp32 peak the shipped
    PatchmatchNet's forward raises a real CUDA out-of-memory error, and the fallback either ends
    on a forward that fits (a finite depth at the input size) or in one DoesNotFit line."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "fallback.json"
    r = subprocess.run([sys.executable, str(root / "benchmarks" / "bench_fallback.py"), "--width", "640", "--height",
                        "512", "--views", "3", "--caps", "0.02", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, cwd=root)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stdout + r.stderr
    whole, capped = json.loads(out.read_text())["runs"]
    assert whole["steps"] == [] and whole["finite"]
    assert capped["steps"] or "does_not_fit" in capped, capped
    if "does_not_fit" not in capped:  # it fitted after the steps it names
        assert capped["finite"] and capped["final"]["bf16"] and len(capped["steps"]) >= 2
