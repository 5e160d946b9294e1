"""Two-valve allocation: net piston force -> rodless and rod chamber pressures -> valve volts.

The controller asks for a net piston force ``F = p_d·A_d − p_f·A_f`` (gauge pressures, p_d the
rodless chamber, p_f the rod chamber). One equation, two unknowns: the extra freedom is used to
keep both chambers inside a working window [p_min, p_max] around a bias point, as in the
paper (small net forces from two pressures that both stay in the cylinder's good range, rather
than one chamber near zero gauge where the valve and the seals behave worst).

Rule (weighted minimum-norm deviation from the bias point (b_d, b_f)):

    F_b = b_d·A_d − b_f·A_f                net force at the bias point
    r   = F − F_b                          what the deviation must add
    minimise δ_d²/w_d + δ_f²/w_f  subject to  A_d·δ_d − A_f·δ_f = r,   w_d = s, w_f = 1 − s
    =>  δ_d =  w_d·A_d·r / (w_d·A_d² + w_f·A_f²)
        δ_f = −w_f·A_f·r / (w_d·A_d² + w_f·A_f²)

(Lagrange: the weighted gradient is parallel to the constraint normal (A_d, −A_f).) ``s`` is
``rodless_share``. With s = 0.5 and b_d = b_f = b this is the plain minimum-norm split (the
default ``AllocationConfig()``): both pressures move in opposite directions by the least
amount. With s = 0 only the rod-side pressure moves (δ_d = 0, δ_f = −r/A_f) and the rodless
chamber holds its bias: ``ROD_MODULATED``, the loop's default (docs/control.md, "Tuning and
results": every valve move costs a fresh repeatability error and a hysteresis reversal, so
one valve doing all the small moves, with the smaller piston area and hence the finer
newtons per kPa, halves those events and shrinks each one in newtons). Either way the split
is a fixed linear map: the net force is linear in the request.

If the split leaves the window, the pressure that left is clamped and the other one
re-solved exactly (p_f = (p_d·A_d − F)/A_f or p_d = (F + p_f·A_f)/A_d); if that one leaves the
window too, both sit at limits, the request is out of range, and ``saturated`` is reported with
the force actually achieved (one of the ``force_range`` ends). Either sign of F works: a
negative net force (rod chamber above the rodless one) holds back a tool whose weight along the
axis exceeds the wanted contact force.

Valve hysteresis (``HysteresisCompensator``): the ITV's set pressure has a hysteresis of
0.5 % F.S. (datasheet), i.e. a backlash: after a reversal the command must travel the loop
width before the output moves. For the force loop that is a dead band of ~0.4 N on the rod
valve at every reversal, on top of the cylinder's friction. The compensator is the classic
backlash inverse: it adds ±``hysteresis_comp_mpa`` in the direction the set pressure last
moved, and changes direction only after the desired pressure has moved back by more than
``hysteresis_deadband_mpa`` (so sensor noise in the command does not flip it every cycle).
It is stateful and applied by the loop after ``Allocator.allocate``; with
``hysteresis_comp_mpa = 0`` (the ``AllocationConfig()`` default) it is the identity.

Units: pressures in MPa (API convention), areas in m², force in N; ``A·1e6`` converts MPa to N.
The hot path (``Allocator.allocate``, ``HysteresisCompensator.apply``) is plain floats, ~1 µs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from control.daq import ChannelMap

# SMC ITV1050-311L set range (REFERENCE.md, Table 1).
VALVE_P_MIN_MPA: float = 0.005
VALVE_P_MAX_MPA: float = 0.9
# AIRTAC MI12-30 (12 mm bore, 6 mm rod).
A_RODLESS_M2: float = 1.131e-4
A_ROD_M2: float = 0.848e-4
# Half the ITV's hysteresis (datasheet 0.5 % F.S. of 0.9 MPa): the backlash half-width.
ITV_HALF_HYSTERESIS_MPA: float = 0.5 * 0.005 * 0.9  # 2.25 kPa


@dataclass(frozen=True, slots=True)
class AllocationConfig:
    """Working window, bias and geometry for the allocation.

    p_min_mpa / p_max_mpa: pressure window for both chambers while regulating; must lie within
        the valves' set range 0.005–0.9 MPa. The default 0.05–0.60 MPa keeps away from the
        near-zero gauge region (valve and seal friction worst) and from supply pressure (the
        valve needs headroom above its outlet to regulate quickly).
    bias_mpa: common pressure at zero deviation, inside the window. Mid-window-ish 0.30 MPa
        leaves room both ways: at the bias the net force is b·(A_d − A_f) ≈ 8.5 N. It is the
        rod-side bias, and the rodless one too unless ``bias_rodless_mpa`` is given.
    a_rodless_m2 / a_rod_m2: piston areas (A_d, A_f).
    retract_rodless_mpa: rodless pressure for retract; ``None`` means p_min_mpa.
    retract_rod_mpa: rod-side pressure for retract. The pair must give a negative net force.
    rodless_share: s in [0, 1], the rodless valve's weight in the split (module docstring):
        0.5 shares the moves (minimum norm), 0 moves only the rod-side valve, 1 only the
        rodless one.
    bias_rodless_mpa: rodless bias pressure; ``None`` means ``bias_mpa``.
    hysteresis_comp_mpa: half-width of the valve backlash the loop's ``HysteresisCompensator``
        cancels (0 = off). The ITV's datasheet hysteresis 0.5 % F.S. is 2.25 kPa half-width.
    hysteresis_deadband_mpa: how far the desired pressure must move back before the
        compensator reverses (keeps command noise from flipping it).
    """

    p_min_mpa: float = 0.05
    p_max_mpa: float = 0.60
    bias_mpa: float = 0.30
    a_rodless_m2: float = A_RODLESS_M2
    a_rod_m2: float = A_ROD_M2
    retract_rodless_mpa: float | None = None
    retract_rod_mpa: float = 0.30
    rodless_share: float = 0.5
    bias_rodless_mpa: float | None = None
    hysteresis_comp_mpa: float = 0.0
    hysteresis_deadband_mpa: float = 0.0015

    def __post_init__(self) -> None:
        for name in ("p_min_mpa", "p_max_mpa", "bias_mpa", "a_rodless_m2", "a_rod_m2",
                     "retract_rod_mpa", "rodless_share", "hysteresis_comp_mpa",
                     "hysteresis_deadband_mpa"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"AllocationConfig.{name} must be a finite number, got {v!r}")
        lo, hi = VALVE_P_MIN_MPA, VALVE_P_MAX_MPA
        if not lo <= self.p_min_mpa < self.p_max_mpa <= hi:
            raise ValueError(
                f"AllocationConfig: working window [{self.p_min_mpa}, {self.p_max_mpa}] MPa must "
                f"satisfy {lo} <= p_min < p_max <= {hi} (valve set range)"
            )
        if not self.p_min_mpa <= self.bias_mpa <= self.p_max_mpa:
            raise ValueError(
                f"AllocationConfig: bias_mpa={self.bias_mpa} must lie inside the working window "
                f"[{self.p_min_mpa}, {self.p_max_mpa}] MPa"
            )
        bd = self.bias_rodless_mpa
        if bd is not None and (isinstance(bd, bool) or not isinstance(bd, int | float)
                               or not self.p_min_mpa <= bd <= self.p_max_mpa):
            raise ValueError(
                f"AllocationConfig: bias_rodless_mpa={bd!r} must be None or inside the working "
                f"window [{self.p_min_mpa}, {self.p_max_mpa}] MPa"
            )
        if not 0.0 <= self.rodless_share <= 1.0:
            raise ValueError(
                f"AllocationConfig.rodless_share={self.rodless_share} must be within [0, 1]"
            )
        if not 0.0 <= self.hysteresis_comp_mpa <= 0.02:
            raise ValueError(
                f"AllocationConfig.hysteresis_comp_mpa={self.hysteresis_comp_mpa} must be within "
                "0..0.02 MPa (the ITV's half hysteresis is 0.00225 MPa)"
            )
        if not 0.0 <= self.hysteresis_deadband_mpa <= 0.02:
            raise ValueError(
                f"AllocationConfig.hysteresis_deadband_mpa={self.hysteresis_deadband_mpa} must be "
                "within 0..0.02 MPa"
            )
        if not (self.a_rodless_m2 > 0.0 and self.a_rod_m2 > 0.0):
            raise ValueError("AllocationConfig: piston areas must be > 0")
        if self.a_rod_m2 >= self.a_rodless_m2:
            raise ValueError(
                "AllocationConfig: rod-side area must be smaller than the rodless area "
                f"(got A_d={self.a_rodless_m2}, A_f={self.a_rod_m2})"
            )
        rr = self.retract_rodless_mpa
        if rr is not None and (isinstance(rr, bool) or not isinstance(rr, int | float)
                               or not lo <= rr <= hi):
            raise ValueError(
                f"AllocationConfig.retract_rodless_mpa={rr!r} must be None or in [{lo}, {hi}] MPa"
            )
        if not lo <= self.retract_rod_mpa <= hi:
            raise ValueError(
                f"AllocationConfig.retract_rod_mpa={self.retract_rod_mpa} must be in "
                f"[{lo}, {hi}] MPa"
            )
        p_d = self.p_min_mpa if rr is None else rr
        if p_d * self.a_rodless_m2 - self.retract_rod_mpa * self.a_rod_m2 >= 0.0:
            raise ValueError(
                "AllocationConfig: retract pressures must give a negative (retracting) net force"
            )


class Allocation(NamedTuple):
    """Result of one allocation (a tuple: cheap to build every cycle)."""

    p_rodless_mpa: float
    p_rod_mpa: float
    saturated: bool  # the request was outside force_range(); achieved != requested
    achieved_force_n: float  # p_rodless·A_d − p_rod·A_f actually commanded
    requested_force_n: float = math.nan

    @property
    def saturation_direction(self) -> int:
        """+1 if the request was above the range, -1 below, 0 if not saturated.

        Pass this (rather than the bare bool) to ``PID.update``/``FuzzyPID.update`` as
        ``saturated`` so that anti-windup knows which way integration must stop.
        """
        if not self.saturated:
            return 0
        return 1 if self.requested_force_n > self.achieved_force_n else -1


class Allocator:
    """Applies an ``AllocationConfig``; constants are precomputed for the hot path."""

    __slots__ = ("_ad", "_af", "_bd", "_bf", "_f_bias", "_f_max", "_f_min", "_hi", "_kd", "_kf",
                 "_lo", "_retract", "config")

    def __init__(self, config: AllocationConfig | None = None) -> None:
        cfg = AllocationConfig() if config is None else config
        self.config = cfg
        ad = cfg.a_rodless_m2 * 1e6  # N per MPa
        af = cfg.a_rod_m2 * 1e6
        wd = cfg.rodless_share
        wf = 1.0 - wd
        n2 = wd * ad * ad + wf * af * af
        self._ad, self._af = ad, af
        self._kd, self._kf = wd * ad / n2, wf * af / n2  # MPa per N of residual
        self._lo, self._hi = cfg.p_min_mpa, cfg.p_max_mpa
        self._bf = cfg.bias_mpa
        self._bd = cfg.bias_mpa if cfg.bias_rodless_mpa is None else cfg.bias_rodless_mpa
        self._f_bias = self._bd * ad - self._bf * af
        self._f_max = cfg.p_max_mpa * ad - cfg.p_min_mpa * af
        self._f_min = cfg.p_min_mpa * ad - cfg.p_max_mpa * af
        rr = cfg.p_min_mpa if cfg.retract_rodless_mpa is None else cfg.retract_rodless_mpa
        f_retract = rr * ad - cfg.retract_rod_mpa * af
        self._retract = Allocation(rr, cfg.retract_rod_mpa, False, f_retract, f_retract)

    def force_range(self) -> tuple[float, float]:
        """(min, max) achievable net force [N] inside the window: (p_min, p_max)..(p_max, p_min)."""
        return self._f_min, self._f_max

    @property
    def bias_force_n(self) -> float:
        """Net force at the bias point, b_d·A_d − b_f·A_f [N]."""
        return self._f_bias

    def allocate(self, net_force_n: float) -> Allocation:
        """Chamber pressures for a net piston force [N] (see the module docstring)."""
        f = net_force_n
        if not math.isfinite(f):
            raise ValueError(f"allocate: net force must be finite, got {f!r}")
        lo, hi, ad, af = self._lo, self._hi, self._ad, self._af
        r = f - self._f_bias
        pd = self._bd + self._kd * r
        pf = self._bf - self._kf * r
        if pd > hi or pd < lo:
            pd = hi if pd > hi else lo
            pf = (pd * ad - f) / af
        if pf > hi or pf < lo:
            pf = hi if pf > hi else lo
            pd = (f + pf * af) / ad
            if pd > hi:
                pd = hi
            elif pd < lo:
                pd = lo
        achieved = pd * ad - pf * af
        # Saturation is decided against the range, not by comparing floats after the solve,
        # so rounding at an exact range end is not reported as saturation.
        saturated = f > self._f_max or f < self._f_min
        return Allocation(pd, pf, saturated, achieved, f)

    def retract(self) -> Allocation:
        """The retract pressures (rodless at p_min unless configured, rod side high)."""
        return self._retract


class HysteresisCompensator:
    """Backlash inverse for the two valves (module docstring), one direction memory each.

    ``apply(p_rodless, p_rod)`` returns the set pressures to command [MPa]: each desired
    pressure plus ``hysteresis_comp_mpa`` times the direction (+1/−1, 0 before the first
    move) in which that valve's set pressure last moved; a valve's direction reverses only
    when its desired pressure has come back by more than ``hysteresis_deadband_mpa`` from
    the extreme of the current leg. ``reset()`` forgets the history (the loop calls it
    whenever it commands the fixed retract pressures, which are passed through unchanged).
    """

    __slots__ = ("_dir_d", "_dir_f", "_dz", "_h", "_ref_d", "_ref_f")

    def __init__(self, config: AllocationConfig | None = None) -> None:
        cfg = AllocationConfig() if config is None else config
        self._h = cfg.hysteresis_comp_mpa
        self._dz = cfg.hysteresis_deadband_mpa
        self.reset()

    @property
    def active(self) -> bool:
        return self._h > 0.0

    def reset(self) -> None:
        self._ref_d = self._ref_f = math.nan
        self._dir_d = self._dir_f = 0

    @staticmethod
    def _step(p: float, ref: float, d: int, dz: float) -> tuple[float, int]:
        if ref != ref:  # first call after a reset: no direction yet
            return p, 0
        if d >= 0 and p > ref:
            return p, 1
        if d <= 0 and p < ref:
            return p, -1
        if d > 0 and p < ref - dz:
            return p, -1
        if d < 0 and p > ref + dz:
            return p, 1
        return ref, d

    def apply(self, p_rodless_mpa: float, p_rod_mpa: float) -> tuple[float, float]:
        h = self._h
        if h <= 0.0:
            return p_rodless_mpa, p_rod_mpa
        dz = self._dz
        self._ref_d, self._dir_d = self._step(p_rodless_mpa, self._ref_d, self._dir_d, dz)
        self._ref_f, self._dir_f = self._step(p_rod_mpa, self._ref_f, self._dir_f, dz)
        lo, hi = VALVE_P_MIN_MPA, VALVE_P_MAX_MPA
        pd = p_rodless_mpa + h * self._dir_d
        pf = p_rod_mpa + h * self._dir_f
        pd = lo if pd < lo else (hi if pd > hi else pd)
        pf = lo if pf < lo else (hi if pf > hi else pf)
        return pd, pf


# The loop's default (docs/control.md, "Tuning and results"): only the rod-side valve
# modulates, the rodless chamber holds 0.20 MPa (the rod side then sits at ~0.33-0.45 MPa
# for tools of 0.5-1.5 kg at 2.5 N), and the valves' datasheet hysteresis is compensated.
ROD_MODULATED = AllocationConfig(rodless_share=0.0, bias_rodless_mpa=0.20,
                                 hysteresis_comp_mpa=ITV_HALF_HYSTERESIS_MPA,
                                 hysteresis_deadband_mpa=0.0015)


def to_volts(alloc: Allocation, channel_map: ChannelMap) -> tuple[float, float]:
    """(v_rodless, v_rod) for the two valves through each valve's calibration (clamped)."""
    return channel_map.valve_volts(alloc.p_rodless_mpa, alloc.p_rod_mpa)
