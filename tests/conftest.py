import importlib
import importlib.util
import os
import shutil
import tempfile

import pytest
import torch

# Without a GPU the Triton kernels run only through the interpreter, and Triton reads
# TRITON_INTERPRET when its language module is first imported: set it before any test module
# imports triton (a fixture would be too late for `pytest tests/test_compiled_layers.py` alone).
if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

# torch.compile's on-disk caches do not key a custom op's backward formula (pytorch/pytorch#144344):
# a cache left by another checkout replays that checkout's backward, so each pytest process (each
# xdist worker) compiles into its own directory
_INDUCTOR_DIR = None
if "TORCHINDUCTOR_CACHE_DIR" not in os.environ:
    _INDUCTOR_DIR = os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="costformer-tests-inductor-")


def pytest_unconfigure(config):
    if _INDUCTOR_DIR is not None:
        shutil.rmtree(_INDUCTOR_DIR, ignore_errors=True)

# pytest-xdist (the README's test command runs two workers, CI has two cores): one torch thread
# per worker, and per process a test starts (the commands run end to end), so the workers do not
# fight over the cores
if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


HAS_TRITON = importlib.util.find_spec("triton") is not None

# the fused ops' CPU tests: Triton's interpreter on the CPU (the GPU tests cover the compiled kernels)
interpreter_only = pytest.mark.skipif(
    torch.cuda.is_available() or not HAS_TRITON or os.environ.get("TRITON_INTERPRET") != "1",
    reason="CPU interpreter tests (the GPU tests cover the compiled kernels)",
)


def rel(a, b) -> float:
    """‖a − b‖ / ‖b‖ in float64 (the fused-against-reference measure)."""
    a, b = a.detach().double(), b.detach().double()
    return ((a - b).norm() / b.norm()).item()


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


def benchmark_module(name: str):
    """``benchmarks/<name>.py`` imported as a module (the benchmarks are scripts, not a package)."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"_benchmark_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def force_kernel_family(monkeypatch, family: str) -> None:
    """Make the fused attention ops launch one kernel family everywhere ("tiles" or "rows"; head dims
    above 16 keep the tiles) instead of the measured rule of ``costformer/ops/launch_defaults.py``:
    the ops' calls of the rule are patched (no switch in the package does this)."""
    wa = importlib.import_module("costformer.ops.window_attention")
    tb = importlib.import_module("costformer.ops.transformer_block")
    if family == "tiles":
        monkeypatch.setattr(wa, "attention_variant", lambda window, head_dim: ())
        monkeypatch.setattr(tb, "block_default", lambda window, head_dim: ())
    else:
        monkeypatch.setattr(wa, "attention_variant", lambda window, head_dim: (("bwd", "rows"), ("fwd", "rows")))
        monkeypatch.setattr(tb, "block_default", lambda window, head_dim: (("block", "rows"),))
    monkeypatch.setattr(tb, "block_variant", lambda *args: ())
    # the prepared calls keep the kernel chosen at their first call: none kept from before, none left after
    monkeypatch.setattr(importlib.import_module("costformer.ops.prepared"), "_KEPT", {})


def force_correlation_modes(monkeypatch, backward: str | None = None, forward: str | None = None) -> None:
    """Make the CUDA correlation kernels take a given backward plan (comma-separated words of
    ``plain``, ``split``, ``cl``) and forward (``group`` or ``all_groups``) instead of the measured
    ones (``costformer/ops/correlation.py``): each is the default on some shape, so each is tested
    on all."""
    corr = importlib.import_module("costformer.ops.correlation")
    if backward is not None:
        monkeypatch.setattr(corr, "_BWD_DEFAULT", backward)
    if forward is not None:
        monkeypatch.setattr(corr, "default_forward_mode", lambda groups, channels_per_group, source_views: forward)


@pytest.fixture
def interpret_triton(monkeypatch):
    """Run Triton kernels through the interpreter on the CPU (set before the kernels compile).

    The fused ops launch the tile kernels here (:func:`force_kernel_family`): the per-op tests are
    sized for them, and the interpreter walks the row-wise kernels' keys one at a time (7x slower
    at a 2x7x7 op test). The row-wise kernels have their own tests at smaller shapes, and the
    measured mix runs in ``test_op_with_the_measured_kernel_mix`` and the whole-model test."""
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    force_kernel_family(monkeypatch, "tiles")
    yield


@pytest.fixture
def one_thread():
    """One torch thread: elementwise ops on this shared 2-core machine slow down badly with two."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def paper_attention_cases():
    """Every window-attention call of CostFormer-PatchmatchNet at the paper's sizes, as
    ``benchmarks/bench_window_attention.py`` lists them (the large problem left out)."""
    return benchmark_module("bench_window_attention").paper_cases(include_large=False)


@pytest.fixture(scope="session")
def render_scene(tmp_path_factory):
    """Factory: ``render_scene(name, views=, width=, height=, gt_density=, seed=None)`` renders one
    synthetic scene with ``costformer render`` into a new directory and returns its path (the
    modules' scene fixtures call it once each; ``seed=None`` keeps the command's default)."""
    from costformer import cli

    def render(name, *, views, width, height, gt_density, seed=None):
        root = tmp_path_factory.mktemp(name) / "scene"
        argv = ["render", str(root), "--views", str(views), "--width", str(width), "--height", str(height),
                "--gt-density", str(gt_density)] + ([] if seed is None else ["--seed", str(seed)])
        assert cli.main(argv) == 0
        return root

    return render
