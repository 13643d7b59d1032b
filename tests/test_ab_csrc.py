"""``benchmarks/ab_csrc.py`` off the GPU: the batch it writes from scene folders (what a device call
carries to profile the correlation kernels on real training samples) and its refusals. The timing
itself needs a GPU and nvcc (``bash benchmarks/device_run.sh ab-csrc``)."""
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "ab_csrc.py"


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


def test_save_batch_writes_four_training_samples(tmp_path):
    from costformer.data.synthetic import write_scene

    scene = tmp_path / "scene"
    write_scene(scene, seed=3, num_views=5, width=64, height=48, num_src=4, shadows=False)
    out = tmp_path / "batch.pt"
    r = run("--save-batch", out, "--scenes", scene)
    assert r.returncode == 0, r.stdout + r.stderr
    batch = torch.load(out, weights_only=True)
    assert batch["images"].dtype == torch.uint8 and batch["images"].shape == (4, 5, 3, 512, 640)
    assert batch["images"].float().std() > 10  # a rendered scene, not a blank
    assert batch["depth"].shape == (4, 1, 512, 640) and batch["mask"].dtype == torch.bool
    valid = batch["depth"][batch["mask"]]
    assert valid.numel() > 0 and (valid > 0).all()
    assert (batch["depth_min"] < batch["depth_max"]).all()
    assert batch["intrinsics"].shape == (4, 5, 3, 3) and batch["extrinsics"].shape == (4, 5, 4, 4)


def test_refuses_what_it_cannot_run(tmp_path):
    r = run("--save-batch", tmp_path / "b.pt")
    assert r.returncode != 0 and "--save-batch needs --scenes" in r.stderr
    r = run()
    assert r.returncode != 0 and "--before is required" in r.stderr
    if not torch.cuda.is_available():
        r = run("--before", tmp_path)
        assert r.returncode != 0 and "needs a CUDA GPU" in r.stderr
