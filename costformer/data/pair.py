"""MVSNet ``pair.txt``: the view count, then per view a line with the reference id and a line
``n src score src score ...``.

Decisions: entries with 0 sources are skipped (as every MVSNet reader does) but a file with no
usable entry is an error; ids must lie in ``[0, count)``; a view may not be its own source, nor be
listed twice as a reference or twice among one reference's sources. The writer refuses the same.
"""
from __future__ import annotations

import math
import operator

from .errors import FormatError, read_text_lines
from .io import write_text


def _int(path, lineno, tok, what):
    try:
        v = int(tok)
    except ValueError:
        raise FormatError(path, f"expected an integer ({what}), found {tok!r}", lineno) from None
    return v


def read_pair_scores(path) -> list[tuple[int, list[tuple[int, float]]]]:
    """``[(ref, [(src, score), ...]), ...]`` in file order; see :func:`read_pair`."""
    lines = [ln for ln in read_text_lines(path)]
    # keep original line numbers while skipping blank lines
    numbered = [(i + 1, ln.strip()) for i, ln in enumerate(lines) if ln.strip()]
    if not numbered:
        raise FormatError(path, "empty file: expected the number of views on the first line", 1)
    lineno, first = numbered[0]
    if len(first.split()) != 1:
        raise FormatError(path, f"expected a single integer (the number of views), found {first!r}", lineno)
    count = _int(path, lineno, first, "number of views")
    if count <= 0:
        raise FormatError(path, f"expected a positive number of views, found {count}", lineno)
    if len(numbered) - 1 < 2 * count:
        last = numbered[-1][0]
        raise FormatError(
            path, f"truncated: {count} views need {2 * count} lines after the count, found {len(numbered) - 1}", last
        )
    if len(numbered) - 1 > 2 * count:
        lineno = numbered[1 + 2 * count][0]
        raise FormatError(path, f"unexpected extra content after {count} views", lineno)
    out = []
    seen = set()
    for v in range(count):
        ln_ref, ref_text = numbered[1 + 2 * v]
        ln_src, src_text = numbered[2 + 2 * v]
        if len(ref_text.split()) != 1:
            raise FormatError(path, f"expected a single reference view id, found {ref_text!r}", ln_ref)
        ref = _int(path, ln_ref, ref_text, "reference view id")
        if not 0 <= ref < count:
            raise FormatError(path, f"reference view id {ref} out of range [0, {count})", ln_ref)
        if ref in seen:
            raise FormatError(path, f"reference view {ref} listed twice", ln_ref)
        seen.add(ref)
        toks = src_text.split()
        n = _int(path, ln_src, toks[0], "number of source views")
        if n < 0 or len(toks) != 1 + 2 * n:
            raise FormatError(
                path, f"expected {n} (source id, score) pairs after the count {toks[0]}, found {len(toks) - 1} numbers",
                ln_src,
            )
        srcs = []
        for k in range(n):
            s = _int(path, ln_src, toks[1 + 2 * k], "source view id")
            if not 0 <= s < count:
                raise FormatError(path, f"source view id {s} out of range [0, {count})", ln_src)
            if s == ref:
                raise FormatError(path, f"view {ref} listed as its own source", ln_src)
            if any(s == t for t, _ in srcs):
                raise FormatError(path, f"source view {s} listed twice", ln_src)
            try:
                score = float(toks[2 + 2 * k])
            except ValueError:
                raise FormatError(path, f"expected a score (number), found {toks[2 + 2 * k]!r}", ln_src) from None
            if not math.isfinite(score):
                raise FormatError(path, f"expected a finite score, found {toks[2 + 2 * k]!r}", ln_src)
            srcs.append((s, score))
        if srcs:
            out.append((ref, srcs))
    if not out:
        raise FormatError(path, "no view has any source view: expected at least one non-empty entry")
    return out


def read_pair(path) -> list[tuple[int, list[int]]]:
    """``[(ref, [src, ...]), ...]``: the source ids of every reference view, best first as listed."""
    return [(ref, [s for s, _ in srcs]) for ref, srcs in read_pair_scores(path)]


def _view_id(x, what) -> int:
    try:
        return operator.index(x)
    except TypeError:
        raise ValueError(f"pair.txt: {what} must be an integer, got {x!r}") from None


def format_pair(pairs, num_views: int | None = None) -> str:
    """``pair.txt`` text. ``pairs``: ``[(ref, [src, ...] or [(src, score), ...]), ...]``;
    missing scores are written as ``0``. ``num_views`` defaults to ``max id + 1`` and every view
    id below it without an entry gets an empty entry.

    ``ValueError`` for what :func:`read_pair` rejects: an id outside ``[0, num_views)``, a view as
    its own source, a reference or one reference's source listed twice, a non-finite score, no
    entry with a source."""
    entries = {}
    top = -1
    for ref, srcs in pairs:
        ref = _view_id(ref, "a reference view id")
        if ref in entries:
            raise ValueError(f"pair.txt: reference view {ref} listed twice")
        items = []
        for s in srcs:
            s, sc = (s, 0.0) if not isinstance(s, (tuple, list)) else s
            s, sc = _view_id(s, f"a source view id (reference {ref})"), float(sc)
            if s == ref:
                raise ValueError(f"pair.txt: view {ref} listed as its own source")
            if any(s == t for t, _ in items):
                raise ValueError(f"pair.txt: source view {s} listed twice for reference {ref}")
            if not math.isfinite(sc):
                raise ValueError(f"pair.txt: source view {s} of reference {ref} has score {sc}, expected a finite one")
            items.append((s, sc))
        entries[ref] = items
        top = max([top, ref] + [s for s, _ in items])
    n = top + 1 if num_views is None else _view_id(num_views, "num_views")
    if n <= 0:
        raise ValueError(f"pair.txt: expected a positive number of views, got {n}")
    for ref, items in entries.items():
        if not 0 <= ref < n:
            raise ValueError(f"pair.txt: reference view id {ref} out of range [0, {n})")
        for s, _ in items:
            if not 0 <= s < n:
                raise ValueError(f"pair.txt: source view id {s} of reference {ref} out of range [0, {n})")
    if not any(entries.values()):
        raise ValueError("pair.txt: no view has any source view (a reader rejects such a file)")
    lines = [str(n)]
    for v in range(n):
        items = entries.get(v, [])
        lines.append(str(v))
        lines.append(" ".join([str(len(items))] + [f"{s} {sc:g}" for s, sc in items]))
    return "\n".join(lines) + "\n"


def write_pair(path, pairs, num_views: int | None = None) -> None:
    """Write ``pair.txt`` atomically (see :func:`format_pair`; nothing is written on ``ValueError``)."""
    write_text(path, format_pair(pairs, num_views))
