"""GraphedInference: CUDA-graph replay per input shape (GPU), eager passthrough elsewhere (CPU)."""
from __future__ import annotations

import pytest
import torch

from costformer.models.graphed import GraphedInference


class Calls(torch.nn.Module):
    """y = conv(x) * scale + shift, counting its Python calls."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 4, 3, padding=1)
        self.calls = 0

    def forward(self, x, scale, shift):
        self.calls += 1
        return {"depth": self.conv(x) * scale[:, None, None, None] + shift[:, None, None, None], "n": 3}


def test_cpu_inputs_run_eagerly():
    torch.manual_seed(0)
    m = Calls().eval()
    g = GraphedInference(m)
    x, s, b = torch.randn(1, 3, 8, 10), torch.rand(1) + 0.5, torch.randn(1)
    with torch.no_grad():
        out = g(x, s, b)
        again = g(x, s, b)
    assert m.calls == 2 and g.captures == 0
    assert torch.equal(out["depth"], m(x, s, b)["depth"]) and torch.equal(again["depth"], out["depth"])


def test_max_graphs_is_checked():
    with pytest.raises(ValueError, match="max_graphs"):
        GraphedInference(Calls(), max_graphs=0)


def test_infer_scene_takes_the_switch(tmp_path):
    """``cuda_graphs`` is accepted (and ignored) on the CPU."""
    from costformer.eval.infer import infer_scene

    class StandIn(torch.nn.Module):
        def forward(self, images, intrinsics, extrinsics, dmin, dmax):
            h, w = images.shape[-2:]
            return {"depth": torch.full((1, 1, h, w), 3.0), "confidence": torch.ones(1, 1, h, w)}

    sample = {"images": torch.rand(3, 3, 8, 8), "intrinsics": torch.eye(3).expand(3, 3, 3).clone(),
              "extrinsics": torch.eye(4).expand(3, 4, 4).clone(), "depth_min": torch.tensor(2.0),
              "depth_max": torch.tensor(6.0), "valid_hw": (8, 8), "scene": "s", "view_ids": torch.tensor([0, 1, 2])}
    assert infer_scene(StandIn(), [sample], tmp_path, write_png=False, fold_bn=False, cuda_graphs=True) == [0]
    assert (tmp_path / "depth" / "00000000.pfm").is_file()


@pytest.mark.gpu
def test_gpu_replay_matches_eager_for_new_values_and_shapes(monkeypatch):
    """Two inputs of one shape give their own eager results (nothing baked into the graph); a
    second shape is a second capture; gradients enabled or COSTFORMER_CUDA_GRAPHS=0: eager."""
    torch.manual_seed(0)
    m = Calls().cuda().eval()
    g = GraphedInference(m, max_graphs=1)
    with torch.no_grad():
        for shape in ((1, 3, 16, 20), (1, 3, 24, 32)):
            for _ in range(3):
                x = torch.randn(shape, device="cuda")
                s, b = torch.rand(1, device="cuda") + 0.5, torch.randn(1, device="cuda")
                out = g(x, s, b)
                ref = m(x, s, b)
                assert torch.allclose(out["depth"], ref["depth"], rtol=1e-5, atol=1e-6) and out["n"] == 3
        assert g.captures == 2 and len(g._graphs) == 1  # the first shape's graph evicted
        first = g(x, s, b)["depth"]
        (entry,) = g._graphs.values()
        assert first.data_ptr() != entry[2]["depth"].data_ptr()  # a copy, not the graph's buffer
        g(x * 2, s, b)  # the next replay overwrites the graph's buffer, not the caller's result
        assert torch.allclose(first, m(x, s, b)["depth"], rtol=1e-5, atol=1e-6)
        monkeypatch.setenv("COSTFORMER_CUDA_GRAPHS", "0")
        calls = m.calls
        g(x, s, b)
        assert m.calls == calls + 1
    captures = g.captures
    monkeypatch.delenv("COSTFORMER_CUDA_GRAPHS")
    g(x, s, b)  # gradients enabled: eager
    assert g.captures == captures


@pytest.mark.gpu
def test_gpu_graphed_costformer_matches_eager():
    """CostFormer-PatchmatchNet (fused ops) replayed from a graph: the eager fused result for two inputs."""
    from costformer import build_model, use_backend
    from costformer.models.inference import fold_batchnorm
    from costformer.testing import toy_batch

    torch.manual_seed(0)
    model = fold_batchnorm(build_model("costformer-patchmatchnet").cuda().eval())
    g = GraphedInference(model)
    with torch.no_grad(), use_backend("auto"):
        for seed in (0, 1, 2):
            inputs = toy_batch(1, 3, 128, 160, "cuda", seed=seed)
            torch.manual_seed(seed)  # a replay's random first hypotheses are the eager call's for the same seed
            out = g(*inputs)["depth"]
            torch.manual_seed(seed)
            ref = model(*inputs)["depth"]
            assert ((out - ref).norm() / ref.norm()).item() < 1e-5
    assert g.captures == 1
