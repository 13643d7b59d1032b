"""Depth-map and point-cloud metrics.

Depth metrics (pooled over every valid ground-truth pixel of every view): mean absolute error,
RMSE, % of pixels within absolute thresholds, % within relative thresholds (``|d̂ − d| / d`` within
1, 2, 5 %) and the median relative error (%, from a histogram of 10,000 log-spaced bins from 1e-6
to 100, interpolated within its bin: about 0.2 % of the value), and BlendedMVS's EPE / e1 / e3 in
depth-interval units (mean ``|d̂ − d| / Δ`` and the % of pixels above 1 and 3 intervals). A pixel without a prediction
(``d̂ <= 0`` or non-finite) counts with the error of predicting 0: a missing depth is an error.
With no valid ground-truth pixel (an empty mask, an empty BlendedMVS map) every metric is NaN, not
0; EPE / e1 / e3 are NaN when intervals were given but none of their views had a valid pixel, and
``interval_pixels`` says how many pixels they cover when that is not every pixel.

DTU point metrics follow the MATLAB protocol (BaseEvalMain / PointCompareMain):
1. the reconstruction is reduced so no two points are closer than 0.2 mm (greedy over a random
   order — computed here in parallel rounds that give exactly the sequential greedy result),
2. accuracy = mean distance reconstruction → ground truth over reduced points inside the
   observation mask (voxel grid ``ObsMask`` with bounding box ``BB`` and resolution ``Res``, MATLAB
   rounding) and < 20 mm,
3. completeness = mean distance ground truth → (all reduced) reconstruction over ground-truth points
   above the plane ``P`` (``[x y z 1]·P > 0``) and < 20 mm; with an ``ObsMask``, points outside
   the 20 mm blocks MATLAB's ``MaxDistCP`` visits from ``BB``'s minimum corner (which reach past
   ``BB``'s maximum, :meth:`ObsMask.in_blocks`) count as 20 mm, so they are left out of both means,
4. overall = (accuracy + completeness) / 2.
Without mask / plane files every point counts (synthetic scenes).

ETH3D / Tanks-style: precision and recall at a distance τ (% of reconstructed points within τ of
the ground truth and vice versa), F = 2PR / (P + R); optionally both clouds voxel-downsampled first.
This is the core of those benchmarks, not their official tools (no occlusion handling, crop files or
alignment).
"""
from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
from scipy.spatial import cKDTree

from ..data.errors import FormatError, require_file


# ------------------------------------------------------------------------------- depth metrics
class DepthMetrics:
    """Accumulate depth errors over views: ``update(est, gt, mask, interval)`` then ``result()``."""

    def __init__(self, thresholds=(1.0, 2.0, 4.0), relative_thresholds=(1.0, 2.0, 5.0)):
        self.thresholds = tuple(float(t) for t in thresholds)
        self.relative_thresholds = tuple(float(t) for t in relative_thresholds)  # in %
        self.within_rel = np.zeros(len(self.relative_thresholds))
        self.rel_hist = np.zeros(len(REL_BINS) + 1, np.int64)  # bin 0: below REL_BINS[0]; last: above
        self.n = 0
        self.abs_sum = self.sq_sum = self.epe_sum = 0.0
        self.within = np.zeros(len(self.thresholds))
        self.e1 = self.e3 = 0
        self.n_interval = 0
        self.interval_given = False

    def update(self, est, gt, mask=None, interval: float | None = None):
        est = np.asarray(est, np.float64)
        gt = np.asarray(gt, np.float64)
        if est.shape != gt.shape:
            raise ValueError(f"estimate {est.shape} and ground truth {gt.shape} differ in shape")
        valid = np.isfinite(gt) & (gt > 0)
        if mask is not None:
            valid &= np.asarray(mask, bool)
        e = np.where(np.isfinite(est) & (est > 0), est, 0.0)
        err = np.abs(e[valid] - gt[valid])
        self.n += err.size
        self.abs_sum += err.sum()
        self.sq_sum += (err**2).sum()
        self.within += np.array([(err <= t).sum() for t in self.thresholds])
        rel = err / gt[valid]
        self.within_rel += np.array([(rel <= t / 100.0).sum() for t in self.relative_thresholds])
        self.rel_hist += np.bincount(np.searchsorted(REL_BINS, rel, side="right"), minlength=len(self.rel_hist))
        if interval is not None:
            if not interval > 0:
                raise ValueError(f"depth interval must be positive, got {interval}")
            self.interval_given = True
            r = err / interval
            self.epe_sum += r.sum()
            self.e1 += int((r > 1).sum())
            self.e3 += int((r > 3).sum())
            self.n_interval += r.size
        return self

    def result(self) -> dict:
        """The metrics (module doc); NaN where there is nothing to average."""
        n = self.n or math.nan
        out = {"pixels": self.n, "abs_error": self.abs_sum / n, "rmse": math.sqrt(self.sq_sum / n)}
        for t, w in zip(self.thresholds, self.within):
            out[f"within_{t:g}_%"] = 100.0 * w / n
        for t, w in zip(self.relative_thresholds, self.within_rel):
            out[f"within_{t:g}%_rel_%"] = 100.0 * w / n
        out["median_rel_error_%"] = 100.0 * _histogram_median(self.rel_hist) if self.n else math.nan
        if self.interval_given:
            m = self.n_interval or math.nan
            out.update({"epe": self.epe_sum / m, "e1_%": 100.0 * self.e1 / m, "e3_%": 100.0 * self.e3 / m})
            if self.n_interval != self.n:
                out["interval_pixels"] = self.n_interval
        return {k: v if isinstance(v, int) else float(v) for k, v in out.items()}


REL_BINS = np.logspace(-6, 2, 10_001)  # edges of the relative-error histogram (module doc)


def _histogram_median(hist: np.ndarray) -> float:
    """The median of values counted in ``hist`` over :data:`REL_BINS`, interpolated in log within its bin."""
    half = hist.sum() / 2.0
    cum = np.cumsum(hist)
    i = int(np.searchsorted(cum, half))
    if i == 0:
        return float(REL_BINS[0])
    if i >= len(REL_BINS):
        return float(REL_BINS[-1])
    lo, hi = np.log(REL_BINS[i - 1]), np.log(REL_BINS[i])
    frac = (half - (cum[i - 1] if i else 0)) / max(hist[i], 1)
    return float(np.exp(lo + frac * (hi - lo)))


def depth_metrics(est, gt, mask=None, interval=None, thresholds=(1.0, 2.0, 4.0)) -> dict:
    """Metrics of one depth map (see :class:`DepthMetrics`)."""
    return DepthMetrics(thresholds).update(est, gt, mask, interval).result()


# ------------------------------------------------------------------------------- point metrics
def nearest_distance(src: np.ndarray, dst: np.ndarray, upper: float = np.inf) -> np.ndarray:
    """Distance of every ``src`` point to its nearest ``dst`` point (``inf`` beyond ``upper``)."""
    if len(dst) == 0:
        return np.full(len(src), np.inf)
    d, _ = cKDTree(dst).query(src, k=1, distance_upper_bound=upper)
    return d


PAIR_BUDGET = 1 << 20  # neighbour pairs greedy_downsample holds at once (1M: under 0.2 GB in all)


def greedy_downsample(points: np.ndarray, min_dist: float, seed: int = 0, max_pairs: int = PAIR_BUDGET) -> np.ndarray:
    """Indices of the points the sequential greedy pruning keeps: visit points in a random order
    (``seed``), keep a point unless an already kept point lies within ``min_dist``.

    Computed in parallel rounds: a point whose undecided neighbours all come later is kept and its
    neighbours removed — the same set as the sequential loop, in O(log n) vectorised rounds. Memory
    is bounded: while the undecided points have more than ``max_pairs`` neighbour pairs, a round
    finds them a chunk at a time (spatially coherent chunks of about ``max_pairs`` pairs) instead of
    holding them all; a dense fused cloud of millions of points needs no more than that.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    n = len(points)
    if max_pairs < 1:
        raise ValueError(f"max_pairs must be at least 1, got {max_pairs}")
    if n == 0:
        return np.zeros(0, np.int64)
    prio = np.empty(n, np.int64)
    prio[np.random.default_rng(seed).permutation(n)] = np.arange(n)
    state = np.zeros(n, np.int8)  # 0 undecided, 1 kept, 2 removed
    active = np.arange(n)
    while active.size:
        sub, p = points[active], prio[active]
        tree = cKDTree(sub)
        m = active.size
        n_pairs = m * (m - 1) // 2
        if n_pairs > max_pairs:  # estimated from a sample (an estimate is enough for a memory bound)
            sample = np.random.default_rng(seed).choice(m, min(m, 16384), replace=False)
            per_point = (cKDTree(sub[sample]).count_neighbors(tree, min_dist) - len(sample)) / len(sample)
            n_pairs = int(math.ceil(per_point * m / 2))
        if n_pairs <= max_pairs:
            state[active] = _greedy_rounds(p, tree.query_pairs(min_dist, output_type="ndarray"))
            break
        # One round without holding every pair: keep the points no undecided neighbour precedes,
        # then remove every neighbour of a kept point.
        chunk = max(1, int(max_pairs * m // (2 * max(n_pairs, 1))))
        first = np.full(m, np.iinfo(np.int64).max)
        for a, b in _pairs_by_chunk(sub, tree, tree, min_dist, chunk):
            np.minimum.at(first, a, p[b])
        kept = p < first
        kept_idx = np.flatnonzero(kept)
        removed = np.zeros(m, bool)
        for a, b in _pairs_by_chunk(sub, tree, cKDTree(sub[kept_idx]), min_dist, chunk):
            removed[a] = True
        state[active[removed]] = 2
        state[active[kept]] = 1  # a kept point is its own neighbour in the pass above
        active = active[state[active] == 0]
    return np.flatnonzero(state == 1)


def _pairs_by_chunk(sub, tree, other, r, chunk):
    """Yield ``(a, b)``: every point ``a`` of ``sub`` (indexed by ``tree``) with a point ``b`` of
    ``other`` within ``r`` (self pairs left out when ``other`` is ``tree``), ``chunk`` points of
    ``sub`` at a time in the tree's leaf order (so each chunk is one compact region)."""
    order = tree.indices
    for s in range(0, len(order), chunk):
        idx = order[s:s + chunk]
        res = cKDTree(sub[idx]).sparse_distance_matrix(other, r, output_type="ndarray")
        a, b = idx[res["i"]], res["j"]
        if other is tree:
            a, b = a[a != b], b[a != b]
        yield a, b


def _greedy_rounds(prio: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """``[n]`` int8 state (1 kept, 2 removed) of the greedy over ``prio`` given all neighbour ``pairs``."""
    n = len(prio)
    i, j = pairs[:, 0], pairs[:, 1]
    state = np.zeros(n, np.int8)
    big = np.iinfo(np.int64).max
    while True:
        und = state == 0
        if not und.any():
            return state
        live = und[i] & und[j]
        i, j = i[live], j[live]
        m = np.full(n, big)
        np.minimum.at(m, i, prio[j])
        np.minimum.at(m, j, prio[i])
        sel = und & (prio < m)
        state[sel] = 1
        state[j[sel[i]]] = 2
        state[i[sel[j]]] = 2


@dataclasses.dataclass
class ObsMask:
    """DTU observation mask: ``mask`` ``[X, Y, Z]`` bool voxels, ``bb`` ``[2, 3]`` (min, max), ``res`` mm."""

    mask: np.ndarray
    bb: np.ndarray
    res: float

    def contains(self, points: np.ndarray) -> np.ndarray:
        """``[N]`` bool: inside the box and in an observed voxel (MATLAB ``round(q−BB₀)/Res + 1``)."""
        q = (points - self.bb[0]) / self.res + 1
        idx = np.floor(q + 0.5).astype(np.int64)  # MATLAB round (half away from zero; q > 0 here)
        ok = np.all((idx >= 1) & (idx <= np.array(self.mask.shape)), axis=1)
        out = np.zeros(len(points), bool)
        k = idx[ok] - 1
        out[ok] = self.mask[k[:, 0], k[:, 1], k[:, 2]]
        return out

    def in_blocks(self, points: np.ndarray, block: float) -> np.ndarray:
        """``[N]`` bool: inside the blocks MATLAB's ``MaxDistCP`` scores — cubes of side ``block``
        (the outlier distance) from ``BB``'s minimum corner, ``floor((BB₁ − BB₀) / block) + 1`` per
        axis, so past ``BB``'s maximum unless the box is a whole number of blocks; a point outside
        keeps the distance ``block`` and so is left out of the mean."""
        hi = self.bb[0] + (np.floor((self.bb[1] - self.bb[0]) / block) + 1) * block
        return np.all((points >= self.bb[0]) & (points < hi), axis=1)


def _loadmat(path, keys):
    from scipy.io import loadmat

    p = require_file(path)
    try:
        m = loadmat(p)
    except Exception as e:  # scipy raises several types for non-.mat input
        raise FormatError(p, f"not a readable MATLAB .mat file ({e})") from None
    for k in keys:
        if k not in m:
            raise FormatError(p, f"expected the variable {k!r} in the .mat file, found {sorted(x for x in m if not x.startswith('__'))}")
    return m


def load_obs_mask(path) -> ObsMask:
    """Read DTU's ``ObsMask{scan}_10.mat`` (variables ``ObsMask``, ``BB``, ``Res``)."""
    m = _loadmat(path, ("ObsMask", "BB", "Res"))
    bb = np.asarray(m["BB"], np.float64)
    if bb.shape != (2, 3):
        raise FormatError(path, f"expected BB of shape 2x3, found {bb.shape}")
    mask = np.asarray(m["ObsMask"]).astype(bool)
    if mask.ndim != 3:
        raise FormatError(path, f"expected a 3-D ObsMask, found {mask.ndim}-D")
    return ObsMask(mask, bb, float(np.asarray(m["Res"]).ravel()[0]))


def load_plane(path) -> np.ndarray:
    """Read DTU's ``Plane{scan}.mat`` (variable ``P``, 4 numbers) → ``[4]``."""
    m = _loadmat(path, ("P",))
    p = np.asarray(m["P"], np.float64).ravel()
    if p.size != 4:
        raise FormatError(path, f"expected a plane P of 4 numbers, found {p.size}")
    return p


def dtu_metrics(data, gt, obs_mask: ObsMask | None = None, plane=None, downsample: float = 0.2, max_dist: float = 20.0,
                seed: int = 0) -> dict:
    """DTU accuracy / completeness / overall in the units of the clouds (mm for DTU); module doc."""
    data = np.asarray(data, np.float64).reshape(-1, 3)
    gt = np.asarray(gt, np.float64).reshape(-1, 3)
    if len(gt) == 0:
        raise ValueError("the ground-truth cloud is empty")
    if downsample and downsample > 0:
        data = data[greedy_downsample(data, downsample, seed)]
    d_data = nearest_distance(data, gt, max_dist)
    d_gt = nearest_distance(gt, data, max_dist)
    data_ok = np.ones(len(data), bool)
    gt_ok = np.ones(len(gt), bool)
    if obs_mask is not None:
        data_ok &= obs_mask.contains(data) & obs_mask.in_blocks(data, max_dist)
        gt_ok &= obs_mask.in_blocks(gt, max_dist)
    if plane is not None:
        gt_ok &= np.concatenate([gt, np.ones((len(gt), 1))], 1) @ np.asarray(plane, np.float64) > 0
    acc_sel = data_ok & (d_data < max_dist)
    comp_sel = gt_ok & (d_gt < max_dist)
    acc = float(d_data[acc_sel].mean()) if acc_sel.any() else float("nan")
    comp = float(d_gt[comp_sel].mean()) if comp_sel.any() else float("nan")
    return {"accuracy": acc, "completeness": comp, "overall": (acc + comp) / 2, "points_evaluated": int(acc_sel.sum()),
            "gt_points_evaluated": int(comp_sel.sum()), "points_after_downsample": int(len(data))}


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the centroid) per occupied voxel of size ``voxel``."""
    if len(points) == 0 or voxel <= 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inv.ravel(), points)
    return sums / counts[:, None]


def fscore(data, gt, tau: float, voxel: float | None = None) -> dict:
    """Precision, recall (in %) and F-score at distance ``tau`` (ETH3D / Tanks & Temples style)."""
    data = np.asarray(data, np.float64).reshape(-1, 3)
    gt = np.asarray(gt, np.float64).reshape(-1, 3)
    if voxel:
        data, gt = voxel_downsample(data, voxel), voxel_downsample(gt, voxel)
    if len(gt) == 0:
        raise ValueError("the ground-truth cloud is empty")
    p = float((nearest_distance(data, gt, tau) < tau).mean() * 100) if len(data) else 0.0
    r = float((nearest_distance(gt, data, tau) < tau).mean() * 100) if len(data) else 0.0
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return {"tau": tau, "precision_%": p, "recall_%": r, "f_score_%": f}
