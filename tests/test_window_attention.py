"""The window-attention reference (eqs. 9, 11) against brute force and against Video Swin's recipe."""
import itertools

import pytest
import torch
import torch.nn.functional as F

from costformer.models import WindowAttention3D
from costformer.ops import (
    clear_reference_caches,
    bias_table_size,
    effective_window,
    relative_position_index,
    window_attention,
    window_masks,
    window_partition,
    window_reverse,
)


def _inputs(b, d, h, w, heads, hd, window, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = heads * hd
    q, k, v = (torch.randn(b, d, h, w, c, generator=g, dtype=dtype) for _ in range(3))
    table = torch.randn(bias_table_size(window), heads, generator=g, dtype=dtype)
    return q, k, v, table


def brute_force_attention(q, k, v, table, heads, window, shift):
    """Token by token: find each query's window and region explicitly, softmax over its admissible keys."""
    b, d, h, w, c = q.shape
    hd = c // heads
    win, sh = effective_window((d, h, w), window, shift)
    sizes = (d, h, w)
    padded = [-(-n // k) * k for n, k in zip(sizes, win)]

    def place(p):
        """Rolled coordinate, window id, region id and in-window offset of original position p."""
        out = []
        for axis in range(3):
            r = (p[axis] - sh[axis]) % padded[axis]
            region = 0 if sh[axis] == 0 or r < padded[axis] - win[axis] else (1 if r < padded[axis] - sh[axis] else 2)
            out.append((r // win[axis], region, r % win[axis]))
        return out

    tokens = list(itertools.product(range(d), range(h), range(w)))
    info = {p: place(p) for p in tokens}
    wd, wh, ww = window
    out = torch.zeros_like(q)
    scale = hd**-0.5
    for p in tokens:
        keys = [t for t in tokens if all(info[t][a][:2] == info[p][a][:2] for a in range(3))]
        for hh in range(heads):
            sl = slice(hh * hd, (hh + 1) * hd)
            logits = []
            for t in keys:
                rel = [info[p][a][2] - info[t][a][2] for a in range(3)]
                idx = (rel[0] + wd - 1) * (2 * wh - 1) * (2 * ww - 1) + (rel[1] + wh - 1) * (2 * ww - 1) + (rel[2] + ww - 1)
                logits.append(scale * (q[:, p[0], p[1], p[2], sl] * k[:, t[0], t[1], t[2], sl]).sum(-1) + table[idx, hh])
            attn = torch.softmax(torch.stack(logits, -1), -1)  # [B, keys]
            vals = torch.stack([v[:, t[0], t[1], t[2], sl] for t in keys], 1)  # [B, keys, hd]
            out[:, p[0], p[1], p[2], sl] = (attn[..., None] * vals).sum(1)
    return out


CASES = [
    # size (D, H, W), window, shift, heads
    ((4, 6, 6), (2, 3, 3), (0, 0, 0), 2),  # exact tiling
    ((4, 6, 6), (2, 3, 3), (1, 1, 1), 2),  # shifted, exact tiling
    ((5, 7, 4), (2, 3, 3), (0, 0, 0), 1),  # padding on every axis
    ((5, 7, 8), (2, 3, 3), (1, 1, 1), 2),  # padding + shift
    ((1, 7, 5), (2, 4, 4), (1, 2, 2), 1),  # depth shrinks to 1 (shift 0 there), others pad
    ((3, 2, 9), (2, 4, 4), (1, 2, 2), 2),  # H shrinks to 2
    ((6, 1, 1), (2, 1, 1), (1, 0, 0), 2),  # DA-MSA2: depth-only windows
    ((7, 2, 3), (2, 1, 1), (1, 0, 0), 1),  # DA-MSA2 with odd D
    ((1, 9, 10), (1, 4, 4), (0, 2, 2), 2),  # RRT-style 2D windows, shifted, padded
]


@pytest.mark.parametrize("size,window,shift,heads", CASES)
def test_matches_brute_force(size, window, shift, heads):
    q, k, v, table = _inputs(2, *size, heads, 3, window)
    out = window_attention(q, k, v, table, heads, window, shift)
    ref = brute_force_attention(q, k, v, table, heads, window, shift)
    assert torch.linalg.norm(out - ref) / torch.linalg.norm(ref) < 1e-12


def test_partition_and_reverse_round_trip():
    x = torch.randn(2, 4, 6, 9, 5)
    win = (2, 3, 3)
    parts = window_partition(x, win)
    assert parts.shape == (2 * 2 * 2 * 3, 18, 5)
    assert torch.equal(window_reverse(parts, win, 2, 4, 6, 9), x)
    # the first window holds exactly the first 2x3x3 block, d-major then h then w
    assert torch.equal(parts[0], x[0, :2, :3, :3].reshape(18, 5))
    assert torch.equal(parts[1], x[0, :2, :3, 3:6].reshape(18, 5))


def test_relative_position_index_formula():
    win = (2, 3, 4)
    idx = relative_position_index(win)
    coords = list(itertools.product(range(2), range(3), range(4)))
    for i, a in enumerate(coords):
        for j, bb in enumerate(coords):
            dd, dh, dw = a[0] - bb[0], a[1] - bb[1], a[2] - bb[2]
            assert idx[i, j] == (dd + 1) * 5 * 7 + (dh + 2) * 7 + (dw + 3)
    assert idx.max() == bias_table_size(win) - 1 and idx.min() == 0


def test_shrunken_window_indexes_the_full_table_by_offset():
    full = (2, 7, 7)
    win = (1, 5, 7)  # depth shrank to 1, height to 5
    idx = relative_position_index(win, full)
    coords = list(itertools.product(range(1), range(5), range(7)))
    for i, a in enumerate(coords):
        for j, bb in enumerate(coords):
            row = int(idx[i, j])
            dd, rest = divmod(row, 13 * 13)
            dh, dw = divmod(rest, 13)
            assert (dd - 1, dh - 6, dw - 6) == (a[0] - bb[0], a[1] - bb[1], a[2] - bb[2])
    assert effective_window((1, 5, 9), full, (1, 3, 3)) == ((1, 5, 7), (0, 0, 3))


def _video_swin_mask(size, window, shift):
    """Video Swin's shifted-window mask: label slices of the padded volume, compare labels."""
    dp, hp, wp = size
    img = torch.zeros(dp, hp, wp)
    cnt = 0
    for dsl in (slice(-window[0]), slice(-window[0], -shift[0]), slice(-shift[0], None)):
        for hsl in (slice(-window[1]), slice(-window[1], -shift[1]), slice(-shift[1], None)):
            for wsl in (slice(-window[2]), slice(-window[2], -shift[2]), slice(-shift[2], None)):
                img[dsl, hsl, wsl] = cnt
                cnt += 1
    ids = window_partition(img[None, ..., None], window)[..., 0]
    return ids[:, None, :] != ids[:, :, None]


def test_shift_mask_regions_and_padding_mask():
    window, shift = (2, 3, 3), (1, 1, 1)
    masked, dead = window_masks((4, 6, 9), window, shift)
    assert torch.equal(masked, _video_swin_mask((4, 6, 9), window, shift))
    assert not dead.any()
    # With padding, padded keys are masked on top of the regions (Video Swin does not mask them).
    masked, _ = window_masks((3, 5, 9), window, shift)
    valid = torch.zeros(4, 6, 9, dtype=torch.bool)
    valid[:3, :5] = True
    valid = torch.roll(valid, (-1, -1, -1), (0, 1, 2))
    valid_w = window_partition(valid[None, ..., None], window)[..., 0]
    assert torch.equal(masked, _video_swin_mask((4, 6, 9), window, shift) | ~valid_w[:, None, :])
    # unshifted: only padding
    masked, _ = window_masks((3, 5, 9), window, (0, 0, 0))
    assert masked.any() and torch.equal(masked, ~window_partition(
        F.pad(torch.ones(3, 5, 9, dtype=torch.bool), (0, 0, 0, 1, 0, 1))[None, ..., None], window)[..., 0][:, None, :].expand_as(masked))


def test_padded_keys_receive_no_weight():
    # W = 5 with window 4: the second window along W has one real token; it can only attend itself.
    q, k, v, table = _inputs(1, 1, 1, 5, 2, 2, (1, 1, 4), dtype=torch.float32)
    out = window_attention(q, k, v, table, 2, (1, 1, 4))
    assert torch.equal(out[0, 0, 0, 4], v[0, 0, 0, 4])


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_no_nan_with_padding_and_shift(dtype):
    q, k, v, table = _inputs(2, 3, 5, 11, 2, 4, (2, 4, 4), dtype=dtype)
    for t in (q, k, v, table):
        t.requires_grad_()
    out = window_attention(q * 30, k * 30, v, table, 2, (2, 4, 4), (1, 2, 2))  # large logits too
    assert out.dtype == dtype and torch.isfinite(out.float()).all()
    out.float().square().sum().backward()
    for t in (q, k, v, table):
        assert torch.isfinite(t.grad.float()).all()


def test_gradcheck_float64():
    q, k, v, table = _inputs(1, 3, 4, 5, 2, 2, (2, 3, 3))
    for t in (q, k, v, table):
        t.requires_grad_()
    fn = lambda q, k, v, t: window_attention(q, k, v, t, 2, (2, 3, 3), (1, 1, 1))  # noqa: E731
    assert torch.autograd.gradcheck(fn, (q, k, v, table))


def test_bad_inputs():
    q, k, v, table = _inputs(1, 2, 4, 4, 2, 2, (2, 2, 2))
    with pytest.raises(ValueError, match="bias_table"):
        window_attention(q, k, v, table[:-1], 2, (2, 2, 2))
    with pytest.raises(ValueError, match="num_heads"):
        window_attention(q, k, v, table, 3, (2, 2, 2))
    with pytest.raises(ValueError, match="shift"):
        window_attention(q, k, v, table, 2, (2, 2, 2), (2, 0, 0))
    with pytest.raises(ValueError, match="unknown costformer backend"):
        window_attention(q, k, v, table, 2, (2, 2, 2), backend="gpu")
    with pytest.raises(ValueError, match=r"window sizes must be >= 1, got \(0, 2, 2\)"):
        window_attention(q, k, v, table, 2, (0, 2, 2))


@pytest.mark.parametrize("size", [(0, 4, 4), (2, 4, 0), (2, 0, 4)])
def test_an_empty_axis_gives_an_empty_output(size):
    q, k, v, table = _inputs(1, *size, 2, 2, (2, 3, 3))
    for t in (q, k, v):
        t.requires_grad_(True)
    out = window_attention(q, k, v, table, 2, (2, 3, 3), (1, 1, 1))
    assert out.shape == q.shape
    out.sum().backward()
    assert q.grad.shape == q.shape


def test_reference_compiles_without_graph_breaks():
    """The masking is decided from the geometry: ``torch.compile(fullgraph=True)`` takes the reference."""
    from costformer.ops.window_attention import window_attention_reference

    q, k, v, table = _inputs(1, 3, 9, 9, 2, 4, (2, 4, 4), dtype=torch.float32, seed=4)
    for window, shift in (((2, 4, 4), (1, 2, 2)), ((2, 4, 4), (0, 0, 0)), ((3, 3, 3), (0, 0, 0))):
        t = torch.randn(bias_table_size(window), 2)
        fn = torch.compile(lambda a, b, c: window_attention_reference(a, b, c, t, 2, window, shift), fullgraph=True,
                           backend="aot_eager")
        torch.testing.assert_close(fn(q, k, v), window_attention_reference(q, k, v, t, 2, window, shift))


class VideoSwinWindowAttention(torch.nn.Module):
    """Video Swin's WindowAttention3D recipe, written out for the comparison (windows in, windows out)."""

    def __init__(self, ours: WindowAttention3D):
        super().__init__()
        self.m = ours

    def forward(self, x, mask=None):
        m = self.m
        b_, n, c = x.shape
        qkv = m.qkv(x).reshape(b_, n, 3, m.num_heads, c // m.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0] * m.scale, qkv[1], qkv[2]
        attn = q @ k.transpose(-2, -1)
        bias = m.relative_position_bias_table[m.relative_position_index[:n, :n].reshape(-1)].reshape(n, n, -1)
        attn = attn + bias.permute(2, 0, 1).unsqueeze(0)
        if mask is not None:
            nw = mask.shape[0]
            attn = attn.view(b_ // nw, nw, m.num_heads, n, n) + mask.unsqueeze(1).unsqueeze(0)
            attn = attn.view(-1, m.num_heads, n, n)
        attn = attn.softmax(-1)
        return m.proj((attn @ v).transpose(1, 2).reshape(b_, n, c))


@pytest.mark.parametrize("shift", [(0, 0, 0), (1, 3, 3)])
def test_module_returns_what_video_swin_returns(shift):
    torch.manual_seed(3)
    window = (2, 7, 7)
    m = WindowAttention3D(8, window, num_heads=2).double()
    assert torch.equal(m.relative_position_index, relative_position_index(window))
    x = torch.randn(2, 4, 14, 21, 8, dtype=torch.float64)
    swin = VideoSwinWindowAttention(m)
    # Video Swin's block: roll, partition, attend with the -100 mask, reverse, roll back
    rolled = torch.roll(x, tuple(-s for s in shift), (1, 2, 3)) if any(shift) else x
    mask = None
    if any(shift):
        mask = _video_swin_mask((4, 14, 21), window, shift).double() * -100.0
    y = window_reverse(swin(window_partition(rolled, window), mask), window, 2, 4, 14, 21)
    y = torch.roll(y, shift, (1, 2, 3)) if any(shift) else y
    ours = m(x, shift)
    assert torch.linalg.norm(ours - y) / torch.linalg.norm(y) < 1e-12


def test_clear_reference_caches_frees_the_masks_and_index():
    """The reference keeps its masks and index per device between calls; ``clear_reference_caches``
    drops them (benchmarks call it so that one variant's cache is not counted in the next one's peak)."""
    import importlib

    wa = importlib.import_module("costformer.ops.window_attention")  # the module (the package exports the op)
    q, k, v = (torch.randn(1, 3, 5, 6, 8) for _ in range(3))
    table = torch.randn(bias_table_size((2, 3, 3)), 2)
    wa.window_attention_reference(q, k, v, table, 2, (2, 3, 3), (1, 1, 1))
    assert wa._window_masks_cached.cache_info().currsize > 0
    assert wa._relative_position_index_cached.cache_info().currsize > 0
    clear_reference_caches()
    assert wa._window_masks_cached.cache_info().currsize == 0
    assert wa._relative_position_index_cached.cache_info().currsize == 0
