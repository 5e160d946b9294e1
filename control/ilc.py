"""Path learning (iterative learning control): learn the robot's repeatable path error pass
by pass and feed it forward.

What is left of the force error while the robot feeds is the robot's own path error: the
pad compression follows the robot's height error along the path (a few tenths of a mm, up
to ~1 mm/s of rate, i.e. ~2 N/s of force drift on a 2 N/mm pad), and the feedback can only
react to it after the error has built up, through the valves' ~0.1 s lag and the piston's
static friction (docs/control.md §8). Most of that path error repeats: it comes from the
robot's calibration, its compliance and the part's mismatch with its CAD model, and a
stage runs the same raster path 2-4 times. So the error met at a place on the path in one
pass says what the command should have been there, and the next pass can push ahead of
it. This is P-type iterative learning control with a phase lead and a Q filter:

    u_{j+1}(p) = clip( u_j(p) + γ · Q[e_j](p + δ) ),     e = F_target − F  [N]

indexed by the path's progress p (0..1, from the robot), in ``bins`` bins. ``δ`` (lead_s)
attributes the error met at time t to the place the tool was δ earlier, where the command
had to act; ``Q`` a Gaussian smoothing along the path (σ = ``smooth_bins``) that keeps the
stick-slip noise and the non-repeating part of the path error out of the table and the
learning robust; ``γ`` the learning gain. The table's mean over the pass is removed: a
constant offset is the integral's job. The learned push is limited to ``limit_n``.

The table belongs to one stage of one run (the path, force and feed are fixed within it):
it is cleared when a new stage or run begins, folded in when a new cycle of the same stage
begins, and kept across a hold/resume. Costs in the loop: ``feedforward`` and ``observe``
are a few scalar operations per cycle; the fold (two short convolutions over the table) runs
once per cycle over the part, in the loop cycle where feeding starts (~0.3 ms measured here;
one loop cycle in ~9000 at the paper's feed).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Hashable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PathLearningConfig:
    """``gain`` γ [N/N per pass] (0 switches learning off), ``lead_s`` δ [s], ``bins`` over
    the path's progress, ``smooth_bins`` σ of the Q filter [bins], ``limit_n`` bound of the
    learned push [N], ``error_clip_n`` bound of one sample's error in the update [N] (a
    slip or a bump teaches nothing about the path)."""

    gain: float = 0.8
    lead_s: float = 0.12
    bins: int = 8192
    smooth_bins: float = 4.0
    limit_n: float = 1.0
    error_clip_n: float = 0.5

    def __post_init__(self) -> None:
        for name in ("gain", "lead_s", "smooth_bins", "limit_n", "error_clip_n"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"PathLearningConfig.{name} must be a finite number, got {v!r}")
            if v < 0:
                raise ValueError(f"PathLearningConfig.{name} must be >= 0, got {v!r}")
        if self.gain > 2.0:
            raise ValueError(f"PathLearningConfig.gain must be <= 2 (a larger step per pass "
                             f"overshoots), got {self.gain!r}")
        if isinstance(self.bins, bool) or not isinstance(self.bins, int) or self.bins < 16:
            raise ValueError(f"PathLearningConfig.bins must be an integer >= 16, got "
                             f"{self.bins!r}")


class PathLearner:
    """The learned feed-forward table of one stage's path; see the module docstring."""

    def __init__(self, config: PathLearningConfig | None = None, period_s: float = 0.03) -> None:
        self.config = config or PathLearningConfig()
        n = self.config.bins
        self.table = np.zeros(n)
        self._num = np.zeros(n)  # this pass: Σ w·e per bin
        self._den = np.zeros(n)  # this pass: Σ w per bin
        self._lag = max(0, round(self.config.lead_s / period_s))
        self._positions: deque[float] = deque(maxlen=self._lag + 1)
        self._stage: Hashable = None
        self._cycle: Hashable = None
        self.passes = 0  # passes folded into the table since the stage began
        sigma = self.config.smooth_bins
        r = max(1, math.ceil(3.0 * sigma))
        x = np.arange(-r, r + 1, dtype=float)
        k = np.exp(-0.5 * (x / sigma) ** 2) if sigma > 0 else (x == 0).astype(float)
        self._kernel = k / k.sum()

    @property
    def active(self) -> bool:
        return self.config.gain > 0.0

    def reset(self) -> None:
        """Forget everything (a new stage or run, new settings)."""
        self.table[:] = 0.0
        self._num[:] = 0.0
        self._den[:] = 0.0
        self._positions.clear()
        self._stage = self._cycle = None
        self.passes = 0

    def start_feeding(self, stage: Hashable, cycle: Hashable) -> None:
        """The robot starts (or resumes) feeding in ``cycle`` of ``stage``.

        A new stage clears the table; a new cycle of the same stage folds the last pass in;
        a resume within the same cycle only restarts the position history."""
        self._positions.clear()
        if stage != self._stage:
            self.reset()
            self._stage, self._cycle = stage, cycle
        elif cycle != self._cycle:
            self._fold()
            self._cycle = cycle

    def _locate(self, progress: float) -> tuple[int, float]:
        """Bin ``i`` and weight ``w`` of progress (clamped to 0..1) between bins i and i+1."""
        x = min(max(progress, 0.0), 1.0) * (self.config.bins - 1)
        i = min(int(x), self.config.bins - 2)
        return i, x - i

    def feedforward(self, progress: float) -> float:
        """Learned push [N] at this place of the path (linear between bins)."""
        if self.passes == 0:
            return 0.0
        i, w = self._locate(progress)
        t = self.table
        return float(t[i] + w * (t[i + 1] - t[i]))

    def observe(self, progress: float, error_n: float) -> None:
        """This cycle's force error [N] at the robot's progress; credited to where the tool
        was ``lead_s`` ago."""
        pos = self._positions
        pos.append(progress)
        if len(pos) <= self._lag or not math.isfinite(error_n):
            return
        c = self.config.error_clip_n
        e = min(max(error_n, -c), c)
        i, w = self._locate(pos[0])
        self._num[i] += (1.0 - w) * e
        self._den[i] += 1.0 - w
        self._num[i + 1] += w * e
        self._den[i + 1] += w

    def _fold(self) -> None:
        seen = self._den > 0.0
        if seen.any():
            # Normalised convolution: smooths the pass's errors and fills bins that no
            # sample fell in (a 30 ms sample covers ~1 bin at the paper's feed).
            num = np.convolve(self._num, self._kernel, mode="same")
            den = np.convolve(self._den, self._kernel, mode="same")
            covered = den > 1e-3
            e = np.zeros_like(num)
            e[covered] = num[covered] / den[covered]
            e[covered] -= e[covered].mean()
            lim = self.config.limit_n
            np.clip(self.table + self.config.gain * e, -lim, lim, out=self.table)
            self.passes += 1
        self._num[:] = 0.0
        self._den[:] = 0.0
