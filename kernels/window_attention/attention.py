"""The window-attention op's launchers: forward and backward of either kernel family (tiles or
rows, as the plan says) and the bias-table gradient from the backward's partials."""
from __future__ import annotations

import torch
import triton
import triton.language as tl

from .common import _bias_operand, _bwd_programs, _common_args, _freeze, _next_pow2, _num_sms, _plan
from .tiles import _bwd_kernel, _dbias_kernel, _fwd_kernel
from .rows import _bwd_rows, _fwd_rows
from ..launch import launch


def forward(q, k, v, bias_table, num_heads, window, shift, table_window, scale, variant=()):
    """``[B, D, H, W, C]`` q, k, v (any strides) → contiguous ``out``; ``window``/``shift`` already shrunk."""
    b, d, h, w, c = q.shape
    hd = c // num_heads
    pl = _plan((d, h, w), tuple(window), tuple(shift), tuple(table_window), num_heads, hd, q.dtype,
               _freeze(variant, q.device))
    out = torch.empty((b, d, h, w, c), dtype=q.dtype, device=q.device)
    if out.numel() == 0:
        return out
    n_windows, args, geom = _common_args(pl, b, (d, h, w), window, shift, num_heads, scale, (q, k, v, out))
    bias_arg, bias_kind = _bias_operand(pl, bias_table, window, table_window)
    if pl["fwd_impl"] == "rows":
        _fwd_rows(pl, q, k, v, out, bias_arg, bias_kind, n_windows, args, geom, num_heads)
        return out
    n_tiles = -(-n_windows // pl["g"])
    launch(_fwd_kernel, (n_tiles, pl["fwd_qsplit"], pl["fwd_hsplit"]),
        q, k, v, out, bias_arg,
        *q.stride(), *k.stride(), *v.stride(), *out.stride(),
        *args, **geom, BIAS=bias_kind,
        NH=num_heads, HD=hd, HDP=pl["hdp"], N_PAD=pl["n_pad"], G=pl["g"], BM=pl["fwd_bm"], BN=pl["bn"],
        PREC=pl["prec"], QS=pl["fwd_qsplit"], HS=pl["fwd_hsplit"], num_warps=pl["num_warps"],
        num_stages=pl["fwd_stages"], maxnreg=pl["fwd_maxnreg"],
    )
    return out


def backward(grad_out, q, k, v, bias_table, num_heads, window, shift, table_window, scale, need_dbias=True,
             variant=()):
    """Gradients ``(dq, dk, dv, dtable)`` of :func:`forward`; ``dtable`` is zeros without ``need_dbias``."""
    b, d, h, w, c = q.shape
    hd = c // num_heads
    pl = _plan((d, h, w), tuple(window), tuple(shift), tuple(table_window), num_heads, hd, q.dtype, _freeze(variant))
    dq = torch.empty((b, d, h, w, c), dtype=q.dtype, device=q.device)
    dk = torch.empty_like(dq)
    dv = torch.empty_like(dq)
    dtable = torch.zeros(bias_table.shape, dtype=bias_table.dtype, device=bias_table.device)
    if dq.numel() == 0:
        return dq, dk, dv, dtable
    n_windows, args, geom = _common_args(pl, b, (d, h, w), window, shift, num_heads, scale,
                                         (q, k, v, grad_out, dq))
    bias_arg, bias_kind = _bias_operand(pl, bias_table, window, table_window)
    if pl["bwd_impl"] == "rows":
        part, g = _bwd_rows(pl, q, k, v, grad_out, dq, dk, dv, bias_arg, bias_kind, n_windows, args, geom, num_heads,
                            need_dbias)
        if need_dbias:  # the row-wise partial is [query, key]
            _table_grad(part.sum(0, keepdim=True).transpose(-1, -2).contiguous(), dtable, pl, g, window, table_window)
        return dq, dk, dv, dtable
    n_tiles = -(-n_windows // pl["g"])
    block = pl["block"]
    sms = _num_sms(q.device) if q.device.type == "cuda" else 0
    iters, n_prog = _bwd_programs(pl, n_tiles, num_heads, need_dbias, sms)
    part = torch.empty((n_prog, num_heads, block, block) if need_dbias else (1,), dtype=torch.float32, device=q.device)
    dx = dq.stride()
    launch(_bwd_kernel, (n_prog,),
        q, k, v, grad_out, bias_arg, dq, dk, dv, part,
        *q.stride(), *k.stride(), *v.stride(), *grad_out.stride(), *dx,
        *args, **geom, BIAS=bias_kind,
        NH=num_heads, HD=hd, HDP=pl["hdp"], N_PAD=pl["n_pad"], G=pl["g"], BM=pl["bm"], PREC=pl["prec"],
        DBIAS=bool(need_dbias), ITERS=iters, num_warps=pl["bwd_warps"], maxnreg=pl["bwd_maxnreg"],
    )
    if need_dbias:
        # Sum the programs' partials first: one coalesced, deterministic reduction over the
        # programs (torch.sum uses no atomics), so the table kernel gathers from one [BLOCK, BLOCK]
        # per head instead of n_prog of them (it read every partial once per table row).
        _table_grad(part.sum(0, keepdim=True), dtable, pl, pl["g"], window, table_window)
    return dq, dk, dv, dtable


def _table_grad(part, dtable, pl, g, window, table_window):
    """``dtable`` ``[T, NH]`` from the summed partial ``[1, NH, BLOCK, BLOCK]`` ([key, query]) of G-window tiles."""
    td, th, tw = table_window
    num_heads = dtable.shape[1]
    block = g * pl["n_pad"]
    n_rows = dtable.shape[0]
    bt = _dbias_rows_per_program(n_rows, block)
    launch(_dbias_kernel, (-(-n_rows // bt), num_heads),
        part, dtable, *dtable.stride(), n_rows, pl["n"], *window,
        pl["tsd"], pl["tsh"], td - 1, th - 1, tw - 1,
        NH=num_heads, G=g, N_PAD=pl["n_pad"], BT=bt,
        num_warps=_dbias_warps(bt, block),
    )


def _dbias_rows_per_program(n_rows: int, block: int) -> int:
    """Table rows ``BT`` per program of :func:`_dbias_kernel`: a ``[BT, BLOCK]`` gather of at most
    2048 values. On an H100 one row per program took 3.5 us over 507 programs, bound by
    their start-up; under the interpreter each program costs tens of milliseconds, and 507 of them
    per head per backward made this kernel 80 % of the interpreted whole-model check (245 s → 61 s
    with BT = 16)."""
    return max(1, min(_next_pow2(n_rows), 2048 // block))


def _dbias_warps(bt: int, block: int) -> int:
    """Warps of a :func:`_dbias_kernel` program gathering ``bt × block`` values."""
    return 4 if bt * block >= 64 else 1
