"""torch.compile of the transformer layers (costformer.models.compiled) against eager, on the CPU.

The layers run the Triton attention kernels through the interpreter, as a GPU runs them
compiled, so each layer is one graph (``fullgraph=True``); RDACT and RRT, forward and backward."""
import torch

from costformer import use_backend
from costformer.models import RDACT, RRT
from costformer.models.compiled import compile_transformer_layers, transformer_layers


def test_compiled_layers_match_eager(interpret_triton, one_thread):
    torch.manual_seed(0)
    plugins = torch.nn.ModuleDict({"rdact": RDACT(groups=4, embed_dim=8, num_layers=2), "rrt": RRT(depth=8, embed_dim=16)})
    torch.nn.init.normal_(plugins["rdact"].rec.weight, std=0.5)
    torch.nn.init.normal_(plugins["rrt"].rer.weight, std=0.5)
    compiled = compile_transformer_layers(plugins, fullgraph=True)
    assert transformer_layers(compiled) == ["rdact.layers.0", "rdact.layers.1", "rrt.layers.0", "rrt.layers.1"]
    assert compiled is not plugins  # a copy: the eager modules stay as they were
    cost = torch.randn(1, 4, 4, 12, 16, requires_grad=True)
    reg = torch.randn(1, 8, 9, 11, requires_grad=True)
    with use_backend("triton"):
        outs = [(m["rdact"](cost), m["rrt"](reg)) for m in (plugins, compiled)]
    (a1, a2), (b1, b2) = outs
    assert torch.allclose(a1, b1, atol=1e-5) and torch.allclose(a2, b2, atol=1e-5)
    g1, g2 = torch.randn_like(a1), torch.randn_like(a2)
    for m, (o1, o2) in zip((plugins, compiled), outs):
        m.zero_grad()
        (o1 * g1).sum().add((o2 * g2).sum()).backward()
    for p, q in zip(plugins.parameters(), compiled.parameters()):
        assert torch.allclose(p.grad, q.grad, atol=1e-4, rtol=1e-4)
