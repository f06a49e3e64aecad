"""Per-episode and dataset statistics with LeRobot's `compute_stats.py` conventions: numeric features,
images (per-channel, from 256-bin value counts) and the aggregation of episode stats.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from bindgen.dataset.format import QUANTILE_KEYS, QUANTILES, STAT_KEYS
from bindgen.errors import ShapeError

# --------------------------------------------------------------------------------------------
# Statistics (LeRobot `compute_stats.py` conventions)
# --------------------------------------------------------------------------------------------


def numeric_stats(values: np.ndarray, batched: bool = False) -> dict[str, np.ndarray]:
    """Stats of one episode's values of a numeric feature, reduced over frames.

    Args:
        values: (T,) for shape-(1,) features or (T, *shape); with `batched`, (B, T) or (B, T, *shape):
            B episodes at once (one numpy call per statistic instead of B).

    Returns:
        min, max (feature dtype), mean, std, quantiles (float64), each of shape `shape` ((1,) for
        scalar features), and count = [T]; with `batched` each with a leading B.
    """
    v = np.asarray(values)
    if v.ndim == 1 + batched:
        v = v[..., None]
    ax = int(batched)
    x = v.astype(np.float64)
    count = np.full((*v.shape[:ax], 1), v.shape[ax], dtype=np.int64)
    out = {"min": v.min(axis=ax), "max": v.max(axis=ax), "mean": x.mean(axis=ax), "std": x.std(axis=ax),
           "count": count}
    qs = np.quantile(x, QUANTILES, axis=ax)
    for k, q in zip(QUANTILE_KEYS, qs, strict=True):
        out[k] = q
    return out


def _sorted_value_at(cum_counts: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Value (bin index) of the k-th smallest element (0-based) given cumulative bin counts."""
    return np.searchsorted(cum_counts, k, side="right").astype(np.float64)


_PAIR_CHANNELS = ((0, 1), (2, 0), (1, 2))
"""Channels of the low and high byte of each little-endian uint16 of a 6-byte (two-pixel) RGB group."""


def channel_histograms(images: np.ndarray) -> np.ndarray:
    """(3, 256) int64 counts of each value of each channel of uint8 RGB pixels (..., 3).

    Equal to ``[np.bincount(images[..., c].ravel(), minlength=256) for c in range(3)]`` and about twice as
    fast: the bytes are counted two at a time (one 65,536-bin bincount per uint16 column of the two-pixel
    groups, then the 256 x 256 table summed along each byte), half as many elements as three strided
    bincounts. It is 28 % of a PNG encoder's CPU time otherwise (docs/benchmarks.md).
    """
    b = np.ascontiguousarray(images).reshape(-1)
    n6 = b.size // 6 * 6
    out = np.zeros((3, 256), np.int64)
    pairs = b[:n6].view("<u2").reshape(-1, 3)
    for j, (lo, hi) in enumerate(_PAIR_CHANNELS):
        h = np.bincount(pairs[:, j], minlength=65536).reshape(256, 256)  # [high byte, low byte]
        out[lo] += h.sum(axis=0)
        out[hi] += h.sum(axis=1)
    rest = b[n6:].reshape(-1, 3)  # one pixel left over when the pixel count is odd
    for c in range(3):
        out[c] += np.bincount(rest[:, c], minlength=256)
    return out


def image_stats(images: np.ndarray, hist: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-channel stats of uint8 images (T, H, W, 3) normalized to [0, 1], shape (3, 1, 1).

    Quantiles are exact (numpy's linear interpolation) via 256-bin counts.

    Args:
        images: The episode's frames (T, H, W, 3) uint8.
        hist: Their per-channel value counts (3, 256) if already known (`channel_histograms`, or computed on
            the device by `BatchSim.rollout(image_hist=True)`); then the frames are not read.
    """
    imgs = np.asarray(images)
    if imgs.dtype != np.uint8 or imgs.ndim != 4 or imgs.shape[-1] != 3:
        raise ShapeError(f"images must be uint8 (T, H, W, 3), got {imgs.dtype} {imgs.shape}")
    n = imgs.size // 3
    if hist is None:
        hist = channel_histograms(imgs)
    elif np.shape(hist) != (3, 256) or int(np.asarray(hist).sum()) != 3 * n:
        raise ShapeError(f"hist must be (3, 256) counts summing to 3 x {n} pixels, got {np.shape(hist)}")
    stats: dict[str, list] = {k: [] for k in STAT_KEYS if k != "count"}
    levels = np.arange(256, dtype=np.float64)
    hist = np.asarray(hist, dtype=np.float64)
    for c in range(3):
        counts = hist[c]
        mean = (counts * levels).sum() / n
        var = (counts * (levels - mean) ** 2).sum() / n
        nz = np.nonzero(counts)[0]
        stats["min"].append(nz[0])
        stats["max"].append(nz[-1])
        stats["mean"].append(mean)
        stats["std"].append(math.sqrt(var))
        cum = np.cumsum(counts)
        for key, q in zip(QUANTILE_KEYS, QUANTILES, strict=True):
            h = (n - 1) * q
            lo = math.floor(h)
            a, b = _sorted_value_at(cum, np.array([lo, min(lo + 1, n - 1)]))
            stats[key].append(a + (h - lo) * (b - a))
    out = {k: (np.asarray(v, dtype=np.float64) / 255.0).reshape(3, 1, 1) for k, v in stats.items()}
    out["count"] = np.array([imgs.shape[0]], dtype=np.int64)
    return out


def aggregate_stats(stats_list: Sequence[Mapping[str, Mapping[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Dataset stats from episode stats, with LeRobot's `aggregate_feature_stats` rule.

    min/max: elementwise extremes; mean: count-weighted; std: parallel-variance combination (exact);
    quantiles: count-weighted mean of the episode quantiles (an approximation, as in LeRobot).
    """
    out: dict[str, dict[str, np.ndarray]] = {}
    keys = list(dict.fromkeys(k for s in stats_list for k in s))
    for key in keys:
        fs = [s[key] for s in stats_list if key in s]
        counts = np.stack([s["count"] for s in fs]).astype(np.float64)  # (E, 1)
        total = counts.sum(axis=0)
        means = np.stack([s["mean"] for s in fs])
        w = counts.reshape((-1,) + (1,) * (means.ndim - 1))
        mean = (means * w).sum(axis=0) / total.reshape((1,) * (means.ndim - 1))
        var = ((np.stack([s["std"] for s in fs]) ** 2 + (means - mean) ** 2) * w).sum(axis=0)
        var = var / total.reshape((1,) * (means.ndim - 1))
        agg = {"min": np.min(np.stack([s["min"] for s in fs]), axis=0),
               "max": np.max(np.stack([s["max"] for s in fs]), axis=0),
               "mean": mean, "std": np.sqrt(var), "count": total.astype(np.int64)}
        for q in QUANTILE_KEYS:
            agg[q] = (np.stack([s[q] for s in fs]) * w).sum(axis=0) / total.reshape((1,) * (means.ndim - 1))
        out[key] = agg
    return out
