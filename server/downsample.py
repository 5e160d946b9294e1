"""Min-max downsampling of a run's force history for plotting.

A plot 2 000 pixels wide cannot show 120 000 samples, but it must not hide a force spike
either: averaging or decimating would. The samples are cut into equal-count buckets and from
each bucket the samples holding the minimum and the maximum of every plotted series (force,
target, error) are kept, in time order. The result is a subset of the real samples, so all
series share one time axis, and every series' global minimum and maximum survive (each is
the extreme of its own bucket).

The bucket count is first chosen so that even 6 distinct points per bucket fit in
``max_points``; since extremes often coincide (error = target - force), a second pass with
more buckets is tried when the first used the budget poorly.

The columns come from one SELECT into numpy arrays (``server.db.samples.fetch_columns``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from sqlalchemy import Connection

from server.db.samples import fetch_columns

SERIES: tuple[str, ...] = ("force_n", "target_n", "error_n")
TIME_COLUMN = "wall_time_s"


@dataclass
class Series:
    """Downsampled (or complete, when small) columns of one run."""

    run_id: int
    total_samples: int  # samples in the requested window before downsampling
    downsampled: bool
    columns: dict[str, np.ndarray]  # TIME_COLUMN and each of SERIES, same length

    @property
    def points(self) -> int:
        return len(self.columns[TIME_COLUMN])


def _bucket_extremes(values: Sequence[np.ndarray], n: int, n_buckets: int) -> np.ndarray:
    """Sorted unique indices of each bucket's min and max, for every array in ``values``."""
    size = math.ceil(n / n_buckets)
    n_buckets = math.ceil(n / size)
    pad = n_buckets * size - n
    base = np.arange(n_buckets) * size
    picks = []
    for v in values:
        # Pad the last bucket with its own last value: the padding can tie but never win
        # over a real sample, and a padded index is clamped back onto that sample.
        padded = np.concatenate([v, np.full(pad, v[-1])]) if pad else v
        grid = padded.reshape(n_buckets, size)
        nan = np.isnan(grid)
        if nan.any():
            # A faulted sensor's samples hold NaN, which argmin/argmax would pick over every
            # real extreme: take the extremes of the valid values, plus the bucket's first
            # NaN so the plot shows the gap.
            picks.append(base + np.argmin(np.where(nan, np.inf, grid), axis=1))
            picks.append(base + np.argmax(np.where(nan, -np.inf, grid), axis=1))
            picks.append((base + np.argmax(nan, axis=1))[nan.any(axis=1)])
        else:
            picks.append(base + np.argmin(grid, axis=1))
            picks.append(base + np.argmax(grid, axis=1))
    idx = np.unique(np.concatenate(picks))
    return np.minimum(idx, n - 1) if pad else idx


def minmax_indices(values: Sequence[np.ndarray], max_points: int) -> np.ndarray:
    """Indices (sorted) of at most ``max_points`` samples keeping every bucket's extremes."""
    if max_points < 2:
        raise ValueError("max_points must be at least 2")
    n = len(values[0]) if values else 0
    if n <= max_points:
        return np.arange(n)
    per_bucket = 2 * len(values)
    n_buckets = max(1, max_points // per_bucket)
    idx = _bucket_extremes(values, n, n_buckets)
    if len(idx) < 0.8 * max_points:
        # Coinciding extremes left budget unused: retry with proportionally more buckets.
        more = int(n_buckets * max_points / max(len(idx), 1))
        if more > n_buckets:
            better = _bucket_extremes(values, n, min(more, n))
            if len(better) <= max_points:
                idx = better
    return np.unique(idx)


def downsample_arrays(columns: dict[str, np.ndarray], max_points: int,
                      series: Sequence[str] = SERIES) -> tuple[dict[str, np.ndarray], bool]:
    """Min-max downsample aligned ``columns`` on ``series``; returns (columns, downsampled)."""
    n = len(next(iter(columns.values()))) if columns else 0
    if n <= max_points:
        return columns, False
    idx = minmax_indices([columns[s] for s in series], max_points)
    return {k: v[idx] for k, v in columns.items()}, True


def downsample_run(conn: Connection, run_id: int, *, start: float | None = None,
                   end: float | None = None, max_points: int = 2000,
                   series: Sequence[str] = SERIES) -> Series:
    """One run's samples with ``start <= wall_time_s <= end``, reduced to ``max_points``."""
    names = (TIME_COLUMN, *series)
    cols = fetch_columns(conn, run_id, names, start, end)
    total = len(cols[TIME_COLUMN])
    out, reduced = downsample_arrays(cols, max_points, series)
    return Series(run_id=run_id, total_samples=total, downsampled=reduced, columns=out)
