"""One SMC ITV1050 electro-pneumatic pressure regulator: static map, errors, dead time, lag.

The ITV measures its own output pressure and regulates it, so it is modelled as a pressure
source, not a flow valve:

* command volts -> set pressure: 0-10 V <-> 0-0.9 MPa gauge, clamped; below the minimum
  settable 0.005 MPa the valve exhausts to 0;
* backlash (hysteresis) on the set pressure, total width ``valve_hysteresis_fs``·F.S.;
* repeatability: an offset drawn from the valve's seeded rng, uniform in
  ±``valve_repeatability_fs``·F.S., re-drawn when the set pressure moves by more than the
  backlash width since the last draw (a small correction keeps the offset, as the pilot's
  dead band does). A new draw never moves the output against the move that caused it
  ("monotone landing"): the regulator only supplies air while its output is below the set
  pressure and only exhausts while it is above, so a higher set point cannot end at a lower
  output. If the draw would, the regulator finds its output already acceptable for the new
  set point and does not act (the output target stays; the offset is re-expressed relative
  to the new set point, still within ±bound). Datasheet meaning: repeatability is the
  scatter between approaches to the same set point *from the same direction* (direction
  differences are the separate hysteresis figure); an unconstrained draw would let a small
  upward move land the output below where it was, i.e. reach its new value from above.
  ``Valve.monotone_landing = False`` restores the unconstrained draw (for comparisons);
* linearity: a fixed smooth curve per valve, zero at both range ends;
* dead time then a first-order lag (``valve_tau_s``) towards that static target, capped by
  the supply pressure (a regulator cannot output more than it is fed).

``command`` runs when the DAQ writes (the static map and the random draw happen at the
write); the cell applies the returned target after the dead time and integrates the lag
with ``lag_step``.
"""

from __future__ import annotations

import math
import random

import numpy as np

from control.sim.params import SimParams


class Valve:
    """Static behaviour and output state of one valve (pressures gauge, Pa)."""

    monotone_landing: bool = True  # see the module docstring; False = the unconstrained draw

    def __init__(self, params: SimParams, rng: random.Random, name: str) -> None:
        self.name = name
        self.fs = params.valve_full_scale_pa
        self.gain = params.valve_gain_pa_per_v
        self.v_max = params.valve_full_scale_v
        self.p_min = params.valve_min_set_pa
        self.half_backlash = 0.5 * params.valve_hysteresis_fs * self.fs
        self.rep_bound = params.valve_repeatability_fs * self.fs
        self._rng = rng
        # Linearity curve: e(x) = Σ c_k·sin(k·π·x), x = p/F.S., scaled so its peak is a drawn
        # 50-100 % of the datasheet bound. Low harmonics only: a smooth bow, as real ones are.
        coef = [rng.uniform(-1.0, 1.0) for _ in range(3)]
        grid = np.linspace(0.0, 1.0, 1001)
        shape = sum(c * np.sin((k + 1) * math.pi * grid) for k, c in enumerate(coef))
        peak = float(np.max(np.abs(shape)))
        scale = rng.uniform(0.5, 1.0) * params.valve_linearity_fs * self.fs / peak
        self._lin = tuple(c * scale for c in coef)
        # State. The valve starts exhausted (no command yet).
        self.backlash_pa = 0.0  # set pressure after the backlash
        self._anchor_pa = 0.0  # set pressure at the last repeatability draw
        self.offset_pa = 0.0  # current repeatability offset
        self.target_pa = 0.0  # static output the lag tends to (after the dead time)
        self._last_static_pa = 0.0  # static target returned by the last command
        self.output_pa = 0.0  # regulated output pressure, gauge
        self.stuck = False  # fault: the output stays where it is

    def preset(self, p_pa: float) -> None:
        """Start at a steady output ``p_pa`` [Pa gauge], as if last commanded to it."""
        self.backlash_pa = self._anchor_pa = p_pa
        self.target_pa = self.output_pa = self._last_static_pa = p_pa

    def set_pressure(self, volts: float) -> float:
        """Command volts -> set pressure [Pa gauge], clamped to the valve's 0-10 V input."""
        v = min(self.v_max, max(0.0, volts))
        return v * self.gain

    def linearity_error(self, p_pa: float) -> float:
        """Static linearity error [Pa] at set pressure ``p_pa`` (fixed per valve)."""
        x = min(1.0, max(0.0, p_pa / self.fs))
        a, b, c = self._lin
        px = math.pi * x
        return a * math.sin(px) + b * math.sin(2.0 * px) + c * math.sin(3.0 * px)

    def command(self, volts: float) -> float:
        """Take a new command; returns the static output target [Pa gauge]."""
        p_set = self.set_pressure(volts)
        h = self.half_backlash
        # Backlash: the effective set point moves only when the command leaves the band.
        if p_set > self.backlash_pa + h:
            self.backlash_pa = p_set - h
        elif p_set < self.backlash_pa - h:
            self.backlash_pa = p_set + h
        if abs(p_set - self._anchor_pa) > 2.0 * h:
            r = self._rng.uniform(-self.rep_bound, self.rep_bound)
            if self.monotone_landing:
                # The output may not move against the move: keep the previous target if
                # the draw would land behind it (the offset stays within ±bound: see below).
                p = self.backlash_pa
                hold = self._last_static_pa - p - self.linearity_error(p)
                r = max(r, hold) if p_set > self._anchor_pa else min(r, hold)
                r = min(self.rep_bound, max(-self.rep_bound, r))
            self.offset_pa = r
            self._anchor_pa = p_set
        if p_set < self.p_min:
            self._last_static_pa = 0.0
            return 0.0  # below the settable range the valve exhausts completely
        p = self.backlash_pa
        target = p + self.linearity_error(p) + self.offset_pa
        target = min(self.fs, max(0.0, target))
        self._last_static_pa = target
        return target

    def static_error(self, volts: float) -> float:
        """Command and return target − ideal set pressure [Pa] (tests, characterisation)."""
        return self.command(volts) - self.set_pressure(volts)


def lag_step(output_pa: float, target_pa: float, supply_pa: float, k: float) -> float:
    """Exact first-order step of the regulated output towards min(target, supply).

    ``k = 1 − exp(−h/τ_v)`` for a substep h, so the update is exact for any h.
    """
    goal = target_pa if target_pa < supply_pa else supply_pa
    return output_pa + (goal - output_pa) * k
