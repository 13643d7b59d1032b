"""The measured kernel choice of the fused attention ops (``costformer/ops/launch_defaults.py``)."""
import importlib

import pytest
import torch

from costformer.ops import launch_defaults as ld

RDACT_DAMSA1, RDACT_DAMSA2, RRT = (2, 7, 7), (2, 1, 1), (1, 8, 8)


def test_row_wise_where_the_sweep_measured_it_faster():
    assert ld.attention_variant(RDACT_DAMSA1, 4) == (("bwd", "rows"), ("fwd", "rows"))
    assert ld.attention_variant(RDACT_DAMSA2, 4) == (("fwd", "rows"),)  # its row-wise backward lost in bf16
    assert ld.attention_variant(RRT, 8) == ()
    # the row-wise kernels hold 16 channels a row; at head dim 32 the tile kernels read a dense bias tile
    assert ld.attention_variant(RDACT_DAMSA1, 32) == (("bias", "dense"),)
    assert ld.attention_variant(RRT, 16) == ()
    assert ld.block_default(RDACT_DAMSA1, 4) == (("block", "rows"),)
    assert ld.block_default(RDACT_DAMSA2, 4) == (("block", "rows"),)
    assert ld.block_default(RRT, 16) == ()


def test_the_ops_pass_the_choice_to_the_kernels(monkeypatch):
    """The window-attention op (forward and backward) and the attention-block op hand the rule's
    items to the kernels as their launch variant (shrunken window: a 1-deep volume is an RRT case)."""
    wa = importlib.import_module("costformer.ops.window_attention")
    tb = importlib.import_module("costformer.ops.transformer_block")
    seen = []

    class Fake:
        @staticmethod
        def is_interpreted():
            return False

        @staticmethod
        def forward(q, *args):
            seen.append(("fwd", args[-1]))
            return torch.zeros_like(q)

        @staticmethod
        def backward(g, q, *args):
            seen.append(("bwd", args[-1]))
            return torch.zeros_like(q), torch.zeros_like(q), torch.zeros_like(q), torch.zeros_like(args[2])

        @staticmethod
        def attention_block_runner(x, *args):
            seen.append(("block", args[-1]))
            return lambda x, *tensors: torch.zeros_like(x)

    monkeypatch.setattr(wa, "_triton_kernels", lambda device_type="cuda": Fake)
    monkeypatch.setattr(tb, "_triton_kernels", lambda device_type="cuda": Fake)
    table = torch.randn(3 * 13 * 13, 2)
    for depth, expect in ((4, ("rows",) * 3), (1, ())):
        seen.clear()
        q = torch.randn(1, depth, 8, 8, 8)
        wa._window_attention_op(q, q, q, table, 2, [2, 7, 7], [1, 3, 3], 0.5)
        wa._window_attention_backward_op(q, q, q, q, table, 2, [2, 7, 7], [1, 3, 3], 0.5, True)
        w = torch.randn(24, 8)
        tb._attention_block_op(q, q, torch.ones(8), torch.zeros(8), 1e-5, w, torch.zeros(24), w[:8], torch.zeros(8),
                               table, 2, [2, 7, 7], [1, 3, 3], 0.5, torch.float32)
        got = {k: dict(v) for k, v in seen}
        if expect:
            assert got == {"fwd": {"bwd": "rows", "fwd": "rows"}, "bwd": {"bwd": "rows", "fwd": "rows"},
                           "block": {"block": "rows"}}
        else:  # depth 1: the window shrinks to 1x7x7, the tile kernels
            assert got == {"fwd": {}, "bwd": {}, "block": {}}
