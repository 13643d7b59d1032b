"""costformer.training_step: the training step op by op (CPU) and replayed from CUDA graphs (GPU)."""
import copy
import json

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from costformer import build_model
from costformer.testing import toy_training_batch, training_step
from costformer.capture_guard import describe_failure, exception_chain
from costformer.training_step import TrainingStep, graphs_possible, set_capturable

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def _model(name="patchmatchnet", device="cpu", seed=0):
    torch.manual_seed(seed)
    return build_model(name).to(device).train()


def test_op_by_op_step_is_the_plain_step():
    """grads + update = forward, loss, zero_grad, backward, clip, Adam; skip leaves the weights."""
    batch = toy_training_batch(1, 3, 32, 40)
    a, b = _model(), _model()
    b.load_state_dict(a.state_dict())
    stepper, step = training_step(a, batch, lr=1e-3, grad_clip=1.0)
    opt_b = torch.optim.Adam(b.parameters(), lr=1e-3)
    for _ in range(2):
        torch.manual_seed(5)
        loss_a = step()
        torch.manual_seed(5)
        out = b(batch["images"], batch["intrinsics"], batch["extrinsics"], batch["depth_min"], batch["depth_max"])
        loss_b, _ = b.loss(out, batch["depth"], batch["mask"] > 0.5)
        opt_b.zero_grad(set_to_none=True)
        loss_b.backward()
        torch.nn.utils.clip_grad_norm_(b.parameters(), 1.0)
        opt_b.step()
        assert torch.equal(loss_a, loss_b)
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)
    before = [p.detach().clone() for p in a.parameters()]
    stepper.grads(batch)
    stepper.skip()
    assert all(p.grad is None for p in a.parameters())
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), before)) and not stepper.graphed


def test_graphs_need_a_capturable_optimiser_and_a_cuda_device_with_one_process(monkeypatch):
    model = _model()
    opt = torch.optim.Adam(model.parameters())
    with pytest.raises(ValueError, match="capturable"):
        TrainingStep(model, opt, lambda b: None, cuda_graphs=True)
    assert not graphs_possible(torch.device("cpu"), 1)
    assert not graphs_possible(torch.device("cuda", 0), 2)
    monkeypatch.setenv("COSTFORMER_CUDA_GRAPHS", "0")
    assert not graphs_possible(torch.device("cuda", 0), 1)


def test_a_failed_capture_is_told_by_its_first_error():
    """capture_end raises its own error while the capture's goes up: the record starts with the first."""
    def capture():
        try:
            raise RuntimeError("operation not permitted when stream is capturing")
        finally:
            raise RuntimeError("operation failed due to a previous error during capture")

    with pytest.raises(RuntimeError) as info:
        capture()
    first, then = exception_chain(info.value)
    assert "not permitted" in str(first) and "previous error" in str(then)
    text = describe_failure(info.value)
    assert text.index("not permitted") < text.index("then, while it went up") < text.index("previous error")
    assert "in capture" in text  # each with its frames


def test_set_capturable_moves_the_step_counters():
    model = _model()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sum(p.sum() for p in model.parameters()).backward()
    opt.step()
    set_capturable(opt, False)
    assert all(not g["capturable"] for g in opt.param_groups)
    steps = [s["step"] for s in opt.state.values()]
    assert steps and all(t.device.type == "cpu" and t.dtype == torch.float32 for t in steps)


class _HostTraffic(TorchDispatchMode):
    """The ops of a step that a CUDA graph capture refuses on a GPU, by name: tensors made from host
    values (``aten.lift_fresh``: ``t[i] = 1.5``, ``torch.tensor(...)``, a host-to-device copy there) and
    reads of the device by the host (``.item()``, ``bool(t)``, boolean-mask selection, ``nonzero``)."""

    READS = {torch.ops.aten._local_scalar_dense.default, torch.ops.aten.nonzero.default,
             torch.ops.aten.masked_select.default}

    def __init__(self):
        super().__init__()
        self.ops = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        bool_index = func is torch.ops.aten.index.Tensor and any(
            isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in args[1])
        if func is torch.ops.aten.lift_fresh.default or func in self.READS or bool_index:
            self.ops.append(str(func))
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("name", ["patchmatchnet", "costformer-patchmatchnet", "casmvsnet", "costformer-casmvsnet",
                                  "unimvsnet", "costformer-unimvsnet"])
def test_a_warm_training_step_neither_copies_to_nor_reads_from_the_device(name, monkeypatch):
    """After a first step (which fills the per-device caches: window masks, grids), a step's forward,
    loss and backward make no tensor from a host value and read nothing back, so the step can be
    captured in a CUDA graph (the input checks told they are under a capture, as on a GPU, where they
    skip their value checks). 80 columns: the cascades pad to 96 and zero the sources' padding.
    (On an H200 the cascades' capture failed at an item assignment in their projections' half-pixel
    shift, and UniMVSNet's on an H100 at its loss's test for an empty mask.)"""
    import costformer.models.patchmatchnet as pmn

    monkeypatch.setattr(pmn, "_capturing", lambda t: True)
    model = _model(name)
    batch = toy_training_batch(1, 3, 64, 80)
    seen = []
    for _ in range(2):
        with _HostTraffic() as host:
            out = model(batch["images"], batch["intrinsics"], batch["extrinsics"], batch["depth_min"], batch["depth_max"])
            model.loss(out, batch["depth"], batch["mask"] > 0.5)[0].backward()
        seen.append(host.ops)
    assert not seen[1], seen[1]


def test_costformer_train_says_how_it_runs_the_step(tmp_path, capsys):
    from costformer import cli

    rc = cli.main(["train", "--model", "patchmatchnet", "--out", str(tmp_path / "run"), "--steps", "1", "--width", "32",
                   "--height", "32", "--batch-size", "1", "--scenes", "1", "--cache", str(tmp_path / "cache"),
                   "--no-progress", "--device", "cpu"])
    out = capsys.readouterr().out
    assert rc == 0 and "training step: op by op, fp32, on cpu" in out, out


# ---------------------------------------------------------------- GPU
def _curves(name, steps, bf16, graphs, seed=0, size=(128, 160), capturable=None):
    """The loss of ``steps`` steps on one fixed batch from the same initial weights (seed 0);
    ``seed``: the generator the random hypotheses draw from; ``capturable``: Adam's (default: where graphed)."""
    h, w = size
    batch = toy_training_batch(2, 3, h, w, "cuda", seed=1)
    model = _model(name, "cuda", 0)
    stepper, step = training_step(model, batch, lr=1e-4, bf16=bf16, cuda_graphs=graphs, capturable=capturable)
    torch.manual_seed(seed)
    losses = [float(step()) for _ in range(steps)]
    return losses, stepper


@cuda
@pytest.mark.gpu
@pytest.mark.parametrize("name", ["patchmatchnet", "costformer-patchmatchnet"])
def test_graphed_step_follows_the_op_by_op_loss_curve_fp32(name):
    # the op-by-op baseline with the graphed run's capturable Adam (its step counter and bias correction on
    # the device), so that the two differ only by the replay: the plain Adam computes its update another way
    # (on an H200 the graphed curve sat 4.4e-4 from the plain Adam's within 5 steps, where two repeats of
    # that curve drifted 7.5e-5; PatchMatch's discrete choices amplify any last-bit difference)
    eager, _ = _curves(name, 50, False, False, capturable=True)
    repeats = [_curves(name, 50, False, False, capturable=True)[0] for _ in range(2)]
    graphed, stepper = _curves(name, 50, False, True)
    assert stepper.captures == 1 and stepper.graphed
    rel = [abs(g - e) / abs(e) for g, e in zip(graphed, eager)]
    drifts = [[abs(a - e) / abs(e) for a, e in zip(again, eager)] for again in repeats]
    noise, noise5 = max(max(d) for d in drifts), max(max(d[:5]) for d in drifts)
    print(f"\n{name} fp32, 50 steps: graphed vs op by op max {max(rel):.2e}, first 5 steps {max(rel[:5]):.2e} "
          f"(op by op again, max of 2: {noise:.2e}, {noise5:.2e}); loss {eager[0]:.4f} -> {eager[-1]:.4f}")
    assert all(map(lambda x: x == x, graphed)) and eager[-1] < eager[0]
    # The GPU's backward passes add with atomics (grid_sample's and the correlation's among them), so
    # two op-by-op runs drift apart too (1.9e-3 after 50 steps on an H100) once PatchMatch's discrete
    # choices amplify the last bits, already within the first steps (4.9e-5, 8.8e-5 and 2.6e-4 within
    # 5 in three draws). One repeat is one draw of that drift (on an H100 the graphed curve sat 1.8e-4
    # from the op-by-op one where the one repeat sat 4.9e-5), so the drift is the larger of two
    # repeats: every step is held to 1e-4 or 3x that.
    assert max(rel[:5]) <= max(1e-4, 3 * noise5), (rel, drifts)
    assert max(rel) <= max(1e-4, 3 * noise), (rel, drifts)


@cuda
@pytest.mark.gpu
@pytest.mark.parametrize("name", ["patchmatchnet", "costformer-patchmatchnet"])
def test_graphed_step_in_bf16_stays_within_the_seed_spread(name):
    eager, _ = _curves(name, 50, True, False, seed=0)
    others = [_curves(name, 50, True, False, seed=s)[0] for s in (1, 2, 3)]
    graphed, stepper = _curves(name, 50, True, True, seed=0)
    assert stepper.graphed
    diff = sum(abs(g - e) for g, e in zip(graphed, eager)) / 50
    # the spread of three other seeds' curves about seed 0's (one seed alone is one draw of it: on an
    # H200 the graphed curve sat 1.00e-3 from the op-by-op one, seed 1's 0.94e-3; on an H100 1.23e-3
    # where the larger of two seeds' was 1.02e-3)
    spread = max(sum(abs(o - e) for o, e in zip(other, eager)) / 50 for other in others)
    print(f"\n{name} bf16, 50 steps: mean |graphed - op by op| {diff:.2e}, mean seed-to-seed (max of 3) {spread:.2e}")
    assert diff <= spread


@cuda
@pytest.mark.gpu
def test_costformer_train_graphed_resumes_on_the_same_curve(tmp_path, capsys):
    """A graphed run of 8 steps against one of 1 + 7 (the resumed piece: its first step op by op,
    the second captured, then replays), beside a second whole run: the GPU's atomics make two whole
    runs drift apart too (on an H200 the resumed run sat 3e-5 from the whole one at its first step
    and 1.2e-2 at its eighth, at 64x64 and lr 1e-3, with no second whole run to compare),
    so the resumed run is held to 1e-4 or 3x that drift."""
    from costformer import cli

    def train(out, *extra):
        rc = cli.main(["train", "--model", "patchmatchnet", "--out", str(out), "--steps", "8", "--width", "64",
                       "--height", "64", "--views", "3", "--batch-size", "2", "--scenes", "2", "--scene-views", "4",
                       "--cache", str(tmp_path / "cache"), "--log-every", "1", "--checkpoint-every", "4",
                       "--no-progress", "--device", "cuda", "--cuda-graphs", *extra])
        return rc, capsys.readouterr().out

    rc, out = train(tmp_path / "whole")
    assert rc == 0 and "training step: CUDA graphs" in out, out
    rc, out = train(tmp_path / "pieces", "--time-limit", "0.001")
    assert rc == 0 and "stopped at step 1 of 8" in out, out
    rc, out = train(tmp_path / "pieces", "--resume")
    assert rc == 0 and "resumed from" in out, out

    def losses(run):
        return [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]

    rc, out = train(tmp_path / "again")
    assert rc == 0, out
    whole, pieces, again = (losses(tmp_path / run) for run in ("whole", "pieces", "again"))
    assert len(whole) == len(pieces) == len(again) == 8
    rel = [abs(a - b) / abs(a) for a, b in zip(whole, pieces)]
    noise = [abs(a - b) / abs(a) for a, b in zip(whole, again)]
    print(f"\ngraphed run whole against 1 + 7 resumed: max rel {max(rel):.2e} (two whole runs: {max(noise):.2e})")
    assert max(rel) <= max(1e-4, 3 * max(noise)), (rel, noise)


def _allocated_without_cublas_workspaces() -> int:
    """Bytes allocated on the GPU, less cuBLAS's workspaces: PyTorch keeps one per (handle, stream)
    in the caching allocator (32 MiB on Hopper), so the first matmul on the step's capture stream
    holds one for the rest of the process. An H100 held 30.0 MiB more after the failed capture
    than before the first step, where Adam's moments are 1.7 MiB: likely that workspace."""
    torch.cuda.synchronize()
    getattr(torch._C, "_cuda_clearCublasWorkspaces", lambda: None)()  # (a private function)
    return torch.cuda.memory_allocated()


@cuda
@pytest.mark.gpu
def test_a_failed_capture_leaves_an_op_by_op_step_that_works():
    """A forward that reads the GPU from the host cannot be captured: one warning, the step runs op
    by op, the random generator (PatchmatchNet's hypotheses) still works after the failure, and the
    failed capture's memory is given back (a later model ran out of memory on an H100 with 25.7 GiB
    left in private pools after failed captures)."""
    model = _model("patchmatchnet", "cuda")
    batch = toy_training_batch(1, 3, 64, 64, "cuda")
    base = _allocated_without_cublas_workspaces()
    opt = torch.optim.Adam(model.parameters(), capturable=True)

    def forward_loss(bt):
        out = model(bt["images"], bt["intrinsics"], bt["extrinsics"], bt["depth_min"], bt["depth_max"])
        loss, terms = model.loss(out, bt["depth"], bt["mask"] > 0.5)
        float(loss)  # a host read: not capturable
        return out, loss, terms

    stepper = TrainingStep(model, opt, forward_loss, cuda_graphs=True)
    with pytest.warns(UserWarning, match="capture failed"):
        for _ in range(3):
            _, loss, _, _ = stepper.grads(batch)
            stepper.update()
    assert not stepper.graphed and stepper.capture_error and torch.isfinite(loss)
    assert torch.isfinite(torch.rand(4, device="cuda")).all()
    del loss
    stepper.opt.zero_grad(set_to_none=True)
    held = _allocated_without_cublas_workspaces() - base  # Adam's moments are all that may stay
    moments = 2 * sum(p.numel() * p.element_size() for p in model.parameters())
    assert held <= moments + (8 << 20), (held, moments)


@cuda
@pytest.mark.gpu
def test_a_batch_of_other_shapes_is_recaptured():
    model = _model("patchmatchnet", "cuda")
    small, big = toy_training_batch(1, 3, 64, 64, "cuda"), toy_training_batch(1, 3, 64, 96, "cuda")
    stepper, _ = training_step(model, small, cuda_graphs=True)
    ref = copy.deepcopy(model)
    for batch in (small, small, small, big, big, big):
        _, loss, _, _ = stepper.grads(batch)
        stepper.update()
    assert stepper.captures == 2 and stepper.graphed and torch.isfinite(loss)
    assert any(not torch.equal(p, q) for p, q in zip(model.parameters(), ref.parameters()))


@cuda
@pytest.mark.gpu
@pytest.mark.parametrize("name", ["patchmatchnet", "costformer-patchmatchnet"])
def test_a_caller_holding_the_last_steps_loss_still_gets_graphs(name):
    """bench_e2e held the first step's loss, and with it that step's autograd graph, while the second
    step captured: PatchmatchNet's capture failed on an H200 at 640x512 ("operation would make the
    legacy stream depend on a capturing blocking stream"). Every step on the capture's stream
    makes the held graph harmless."""
    model = _model(name, "cuda")
    batch = toy_training_batch(2, 3, 128, 160, "cuda")
    stepper, step = training_step(model, batch, cuda_graphs=True)
    held = [step() for _ in range(3)]  # every loss kept, the first with its graph
    torch.cuda.synchronize()
    assert stepper.capture_error is None and stepper.graphed and all(torch.isfinite(x) for x in held)


def test_capture_guard_swaps_clean_generator_states_back_only_on_failure(monkeypatch):
    """CPU stand-ins for the CUDA generators: a failing capture gets each generator's clean state
    (and its seed and offset) back; a capture that works leaves them alone."""
    from costformer import capture_guard as guard

    class Generator:
        def __init__(self):
            self.swapped, self.restored = None, None

        def clone_state(self):
            return "clean"

        def get_state(self):
            return "seed+offset"

        def graphsafe_set_state(self, state):
            self.swapped = state

        def set_state(self, state):
            self.restored = state

    gens = [Generator(), Generator()]
    monkeypatch.setattr(guard.torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(guard.torch.cuda, "default_generators", gens, raising=False)
    with guard.capture_guard():
        pass
    assert all(g.swapped is None for g in gens)
    with pytest.raises(RuntimeError, match="stream is capturing"):
        with guard.capture_guard():
            raise RuntimeError("operation not permitted when stream is capturing")
    assert all(g.swapped == "clean" and g.restored == "seed+offset" for g in gens)
