"""A toy multi-view batch for smoke tests and backend checks (not a scene with ground truth:
for that, :mod:`costformer.data.synthetic`)."""
from __future__ import annotations

import contextlib
from typing import Optional

import torch


def toy_batch(b: int = 2, n: int = 3, h: int = 64, w: int = 80, device="cpu", seed: int = 0):
    """Random images and cameras on a short baseline looking down +z, depth range 2–6.

    Returns ``(images [B,N,3,H,W], intrinsics [B,N,3,3], extrinsics [B,N,4,4], depth_min [B], depth_max [B])``.
    """
    g = torch.Generator().manual_seed(seed)
    k = torch.tensor([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1]]).expand(b, n, 3, 3).clone()
    e = torch.eye(4).expand(b, n, 4, 4).clone()
    for i in range(n):
        e[:, i, 0, 3] = -0.15 * i
        e[:, i, 1, 3] = 0.05 * (i % 2)
    images = torch.rand(b, n, 3, h, w, generator=g)
    return tuple(t.to(device) for t in (images, k, e, torch.full((b,), 2.0), torch.full((b,), 6.0)))


def toy_training_batch(b: int = 4, n: int = 5, h: int = 512, w: int = 640, device="cpu", seed: int = 1) -> dict:
    """:func:`toy_batch` with a smooth ground-truth depth (3 ± 1.5) and a full mask, as the training
    step takes it (``costformer.train``'s batch keys): the fixed batch the benchmarks time and the
    tests train on."""
    images, intr, extr, dmin, dmax = toy_batch(b, n, h, w, device, seed=seed)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h, device=device), torch.linspace(0, 1, w, device=device), indexing="ij")
    depth = (3.0 + 1.5 * torch.sin(3 * xx) * torch.cos(2 * yy)).expand(b, 1, h, w).contiguous()
    return {"images": images, "intrinsics": intr, "extrinsics": extr, "depth_min": dmin, "depth_max": dmax,
            "depth": depth, "mask": torch.ones(b, 1, h, w, device=device)}


def training_step(model, batch: dict, lr: float = 1e-4, bf16: bool = False, cuda_graphs: bool = False,
                  grad_clip: float = 0.0, capturable: Optional[bool] = None):
    """A :class:`~costformer.training_step.TrainingStep` of ``model`` (Adam at ``lr``; ``capturable``,
    default: where graphed) on ``batch``, and ``step()``: one whole step that returns the loss (a tensor).
    An op-by-op step with ``capturable=True`` computes a graphed run's update (Adam's step counter and
    bias correction on the device), the like-for-like baseline of a replay."""
    from .train import float_outputs
    from .training_step import TrainingStep

    device = batch["images"].device
    opt = torch.optim.Adam(model.parameters(), lr=lr, capturable=cuda_graphs if capturable is None else capturable)

    def forward_loss(bt):
        with torch.autocast(device.type, torch.bfloat16, enabled=bf16):
            out = model(bt["images"], bt["intrinsics"], bt["extrinsics"], bt["depth_min"], bt["depth_max"])
        loss, terms = model.loss(float_outputs(out), bt["depth"], bt["mask"] > 0.5)
        return out, loss, terms

    stepper = TrainingStep(model, opt, forward_loss, grad_clip=grad_clip, cuda_graphs=cuda_graphs)

    def step():  # as costformer.train's: the host reads the loss and the gradients' norm before the update
        _, loss, _, grad_norm = stepper.grads(batch)
        torch.stack([loss.detach().float(), grad_norm.float()]).cpu()
        stepper.update()
        return loss
    return stepper, step


def random_state(shapes: dict, seed: int, gains: dict | None = None) -> dict:
    """Random weights for a state dict of these ``{name: shape}`` (sorted by name, one generator):
    convolution / linear weights N(0, 1 / fan_in), biases N(0, 0.1), batch norms' weight U(0.5, 1.5),
    bias N(0, 0.1), running mean N(0, 0.1), running variance U(0.5, 1.5), ``num_batches_tracked`` 0;
    ``gains`` multiplies the tensors whose names end with a key (e.g. a last layer, so that a
    softmax is not flat). A recipe two programs can share: the official networks' fixtures are
    made and checked with it."""
    g = torch.Generator().manual_seed(seed)
    gains = gains or {}
    out = {}
    for name in sorted(shapes):
        shape = tuple(shapes[name])
        leaf = name.rsplit(".", 1)[-1]
        is_bn = ".bn." in name or name.rsplit(".", 2)[-2] == "bn"
        if leaf == "num_batches_tracked":
            out[name] = torch.zeros(shape, dtype=torch.long)
        elif leaf in ("running_var",) or (is_bn and leaf == "weight"):
            out[name] = 0.5 + torch.rand(shape, generator=g)
        elif leaf in ("running_mean", "bias"):
            out[name] = 0.1 * torch.randn(shape, generator=g)
        else:
            fan_in = max(1, int(torch.tensor(shape[1:]).prod())) if len(shape) > 1 else 1
            out[name] = torch.randn(shape, generator=g) / fan_in**0.5
        for suffix, gain in gains.items():
            if name.endswith(suffix):
                out[name] = out[name] * gain
    return out


@contextlib.contextmanager
def ieee_fp32():
    """TF32 off for cuDNN convolutions and matmuls inside: PyTorch lets cuDNN convolve fp32 in TF32
    by default (10-bit mantissa, ~1e-3 relative per conv), so two fp32 builds that pick other
    convolution algorithms, or a fused kernel in true fp32 against a TF32 convolution, differ by
    that much before PatchMatch's discrete choices (sort, argmax of the hypotheses) amplify it.
    Comparisons "in fp32" on a GPU run inside this."""
    saved = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved
