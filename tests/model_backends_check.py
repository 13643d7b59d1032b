"""Whole-model check of a fused backend against the reference: outputs and every gradient.

Runs CostFormer-PatchmatchNet (plug-in weights moved off their identity start, so attention
matters) forward in eval mode and forward + backward in training mode, once with the
``reference`` backend and once with ``--backend``, on the same weights, inputs and seeds, and
prints ‖x − x_ref‖ / ‖x_ref‖ for the depth, the confidence, the stage depths and the
concatenated parameter gradients as JSON.

    TRITON_INTERPRET=1 python tests/model_backends_check.py --backend triton          # CPU
    python tests/model_backends_check.py --backend auto --device cuda --height 256 --width 320
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from costformer import build_model, use_backend  # noqa: E402
from costformer.testing import toy_batch  # noqa: E402


def _rel(a, b) -> float:
    return float(torch.linalg.norm((a - b).double()) / torch.linalg.norm(b.double()).clamp_min(1e-30))


def run_model(model, inputs, backend, dtype, seed=0):
    outs = {}
    with use_backend(backend), torch.autocast(inputs[0].device.type, dtype=dtype, enabled=dtype != torch.float32):
        with torch.no_grad():
            model.eval()
            torch.manual_seed(seed)  # the same random first hypotheses as the reference run
            o = model(*inputs)
        outs["depth"] = o["depth"].float()
        outs["confidence"] = o["confidence"].float()
        model.train()
        model.zero_grad(set_to_none=True)
        torch.manual_seed(seed)
        o = model(*inputs)
        loss = o["depth"].float().mean() + sum(d.float().mean() for v in o["stage_depths"].values() for d in v)
    loss.backward()
    outs["stage_depths"] = torch.cat([d.detach().float().flatten() for v in o["stage_depths"].values() for d in v])
    outs["grads"] = torch.cat([p.grad.flatten().float() for p in model.parameters() if p.grad is not None])
    return outs


def check(backend="triton", device="cpu", batch=2, views=3, height=32, width=40, dtype=torch.float32, seed=0) -> dict:
    torch.manual_seed(seed)
    model = build_model("costformer-patchmatchnet").to(device)
    with torch.no_grad():
        for m in model.backbone.cost_transformers.values():
            m.rec.weight.normal_(0, 0.2)
        for m in model.backbone.regression_transformers.values():
            m.rer.weight.normal_(0, 0.2)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    inputs = list(toy_batch(batch, views, height, width, device, seed))
    ref = run_model(model, inputs, "reference", dtype, seed)
    model.load_state_dict(state)  # training mode moved the BN running statistics
    fused = run_model(model, inputs, backend, dtype, seed)
    return {k: _rel(fused[k], ref[k]) for k in ref}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backend", default="triton")
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--views", type=int, default=3)
    p.add_argument("--height", type=int, default=32)
    p.add_argument("--width", type=int, default=40)
    p.add_argument("--bf16", action="store_true")
    args = p.parse_args()
    errors = check(args.backend, args.device, args.batch, args.views, args.height, args.width,
                   torch.bfloat16 if args.bf16 else torch.float32)
    print(json.dumps(errors))
    return 0


if __name__ == "__main__":
    sys.exit(main())
