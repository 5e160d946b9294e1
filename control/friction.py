"""Friction compensation from the force drift: push in the direction the piston must move next.

While the robot feeds, the piston is stuck most of the time (static friction 0.55 N against
a 2 N/mm pad on the simulator) and the contact force follows the robot's path error. Before
the piston can follow the part the other way, the net piston force has to cross the whole
friction band, and a controller driven by the force *error* starts that crossing only once
the error has built up: that is where the ±0.2 N misses came from (docs/control.md §8).

The drift of the measured force says early which way the piston will have to move: a force
falling at a steady rate means the part is receding and the piston must extend, a rising one
that it must retract. This term adds

    u_fc = A · tanh(−Ḟ_f / r₀)          [N of net piston force]

where Ḟ_f is the measured force's rate [N/s] through a first-order filter of time constant
τ (backward Euler, as the PID's derivative). It is a derivative action that saturates at A,
about the gap between static and Coulomb friction plus the valves' repeatability, so it
moves the command across part of the band as soon as the drift shows, without the large
kicks a linear derivative would give on a slip (a slip's force rate is ~15 N/s, where the
term is simply ±A). It runs only while the robot feeds (the loop switches it, bumplessly);
on a still part there is no drift to follow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class FrictionCompConfig:
    """``amplitude_n`` A [N] (0 switches the term off), ``rate_scale_n_s`` r₀ [N/s],
    ``tau_s`` τ [s] of the rate filter."""

    amplitude_n: float = 0.35
    rate_scale_n_s: float = 1.5
    tau_s: float = 0.01

    def __post_init__(self) -> None:
        for name in ("amplitude_n", "rate_scale_n_s", "tau_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"FrictionCompConfig.{name} must be a finite number >= 0, "
                                 f"got {v!r}")
        if self.rate_scale_n_s <= 0.0:
            raise ValueError("FrictionCompConfig.rate_scale_n_s must be > 0")


class DriftFrictionCompensator:
    """``update(force_n, dt) -> u_fc`` [N]; ``reset()`` forgets the last reading.

    The first update after a reset returns 0 (no rate known yet), so switching the term on
    never steps the output.
    """

    __slots__ = ("_last_f", "_rate", "config", "last_output_n")

    def __init__(self, config: FrictionCompConfig | None = None) -> None:
        self.config = config or FrictionCompConfig()
        self.reset()

    def reset(self) -> None:
        self._last_f: float | None = None
        self._rate = 0.0
        self.last_output_n = 0.0

    def update(self, force_n: float, dt: float) -> float:
        if not (math.isfinite(force_n) and dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"DriftFrictionCompensator.update: bad input (force={force_n!r}, "
                             f"dt={dt!r})")
        cfg = self.config
        last = self._last_f
        self._last_f = force_n
        if last is None or cfg.amplitude_n == 0.0:
            self._rate = 0.0
            self.last_output_n = 0.0
            return 0.0
        self._rate = (cfg.tau_s * self._rate + (force_n - last)) / (cfg.tau_s + dt)
        out = cfg.amplitude_n * math.tanh(-self._rate / cfg.rate_scale_n_s)
        self.last_output_n = out
        return out

    @property
    def rate_n_s(self) -> float:
        """The filtered rate of the measured force [N/s]."""
        return self._rate
