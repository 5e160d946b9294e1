"""Fuzzy-PID force controller of the paper (§4.2, eq. 30): u = u1 + u2, plus feed-forward.

    u_n = feedforward_n + u1 + u2
    u1  = k_u1 · FuzzyController().infer(k_e·e, k_ec·ec)     (Mamdani on [−6, 6])
    u2  = PID(e)                                              (control.pid, eq. 29)

Units (the paper leaves them open; these are the choices, see docs/control.md):

    e     [N]     target contact force − measured contact force
    ec    [N/s]   rate of the error *per second* (not per sample), first-order filtered with
                  the same time constant as the PID derivative, and taken on the measurement
                  (ec = −dF_n/dt): equal to de/dt while the target is constant, and free of a
                  kick when the target steps (a one-sample Δe/T spike would slam the fuzzy
                  input to ±6)
    k_e   [1/N]   error quantisation factor (e = 6/k_e N saturates the fuzzy universe)
    k_ec  [s/N]   rate quantisation factor
    k_u1  [N]     newtons of net piston force per fuzzy output unit
    kp [N/N], ki [N/(N·s)], kd [N·s/N]   PID gains (control.pid)
    u_n   [N]     net piston force p_rodless·A_d − p_rod·A_f, for control.allocation

Feed-forward: the caller passes ``feedforward_n`` (the loop: target·cos θ minus the weight of
the moving parts along the axis), so the feedback only corrects what the static force balance
gets wrong. The controller's output limits and anti-windup apply to the *total* (feed-forward
included), so the integral stops at the real pressure limits rather than at some guess for
the PID part alone; pass the allocator's ``force_range()`` as ``output_limits`` (the default
is the range of the default ``AllocationConfig``).

Presets (``PRESETS``):

* ``"paper"``: Table 4 (kp 0.24, ki 50, kd 0.01, k_e 1, k_ec 0.1, k_u1 0.05) read as
  continuous-time gains acting on newtons and producing *valve command volts* (the paper's u
  is the valve voltage). With 0–10 V ↔ 0–0.9 MPa and A_d = 1.131e-4 m², 1 V on the rodless
  valve is 0.09 MPa·1.131e-4 m² = 10.179 N of net piston force, so kp, ki, kd and k_u1 are
  multiplied by 10.179 N/V: kp 2.44296 N/N, ki 508.95 N/(N·s), kd 0.10179 N·s/N,
  k_u1 0.50895 N; k_e = 1 /N and k_ec = 0.1 s/N (ec per second) are unit-free of volts and stay.
  No derivative filter (the paper has none). Under this reading the paper's integral gain is
  far too high for this plant (unstable in closed loop, see control.model and docs/control.md);
  it is kept as a named reference, not for use.
* ``"tuned"`` (default): kp 0.33, ki 4.6, kd 0, k_e 16.7, k_ec 0.4, k_u1 0.0086, tau_d 0.045,
  tuned on the simulator for the paper's recipe (docs/control.md, "Tuning and results").
  These gains run whenever the robot is not feeding (approach, contact ramp, settling, a
  still part) and are linearly stable with margin on both plant models (simulator, 1 kg,
  worst fuzzy slope: GM 6.7 dB, PM 88°; brief's nominal plant: GM 15.4 dB, PM 71°). While
  the robot feeds the loop multiplies kp and k_u1 by ``LoopConfig.feed_gain_scale`` (7: kp
  2.31, k_u1 0.060): the path error then keeps the piston in stick-slip (friction
  0.55/0.4 N, 2 N/mm pad), and only a high gain gets the net force across the friction band
  fast enough at each path reversal. The fuzzy part is then a smooth friction compensator:
  it saturates at |e| >= 0.36 N with |u1| <= 0.32 N, about the Coulomb friction, and its ec
  input (saturating at 15 N/s, a slip's force rate) backs it off while the force is already
  moving. Those feed gains would not be linearly stable on a freely sliding piston (the
  ~5 Hz pad mode): on the simulator friction stops every slip; on a cell with much less
  friction they must be re-checked (docs/control.md lists the caveat).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from control.allocation import Allocator
from control.fuzzy import FuzzyController
from control.pid import PID

# 1 V on the rodless valve -> net piston force [N/V]: 0.09 MPa/V · 1.131e-4 m² · 1e6 Pa/MPa.
VOLT_TO_NEWTON: float = 0.09 * 1.131e-4 * 1e6  # 10.179 N/V

_Q_MAX = 6.0  # fuzzy universe [−6, 6]


@dataclass(frozen=True, slots=True)
class FuzzyPIDGains:
    """Gains of the fuzzy-PID (units in the module docstring).

    kp [N/N], ki [N/(N·s)], kd [N·s/N]: PID part. k_e [1/N], k_ec [s/N], k_u1 [N]: fuzzy part.
    tau_d [s]: first-order filter on the derivative and on ec. fuzzy: False turns u1 off, so
    a plain PID is the same controller class. setpoint_weight: b of the PID's P term.
    """

    kp: float
    ki: float
    kd: float
    k_e: float
    k_ec: float
    k_u1: float
    tau_d: float = 0.0
    fuzzy: bool = True
    setpoint_weight: float = 1.0

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd", "k_e", "k_ec", "k_u1", "tau_d"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v < 0.0:
                raise ValueError(f"FuzzyPIDGains.{name} must be a finite number >= 0, got {v!r}")
        b = self.setpoint_weight
        if not (math.isfinite(b) and 0.0 <= b <= 1.0):
            raise ValueError(f"FuzzyPIDGains.setpoint_weight must be in [0, 1], got {b!r}")


PRESETS: dict[str, FuzzyPIDGains] = {
    # Table 4 converted from volts to newtons by VOLT_TO_NEWTON (= 10.179 N/V); see docstring.
    "paper": FuzzyPIDGains(
        kp=2.44296,  # 0.24 V/N · 10.179 N/V
        ki=508.95,  # 50 V/(N·s) · 10.179 N/V
        kd=0.10179,  # 0.01 V·s/N · 10.179 N/V
        k_e=1.0,  # 1/N
        k_ec=0.1,  # s/N, ec per second
        k_u1=0.50895,  # 0.05 V · 10.179 N/V per fuzzy unit
        tau_d=0.0,
    ),
    # Tuned on the simulator for the paper's recipe (docs/control.md, "Tuning and results").
    # This runs whenever the robot is not feeding; while it feeds, the loop multiplies kp
    # and k_u1 by LoopConfig.feed_gain_scale (7: kp 2.31, k_u1 0.060).
    "tuned": FuzzyPIDGains(
        kp=0.33,  # x7 while feeding: pushes across the friction band at path reversals
        ki=4.6,  # removes the valves' static errors and the friction bias; ~4.6 rad/s
        kd=0.0,  # a derivative only costs margin at the ~5 Hz pad mode
        k_e=16.7,  # |e| >= 0.36 N saturates the fuzzy universe
        k_ec=0.4,  # 15 N/s saturates it: a slip's force rate, not the path drift
        k_u1=0.0086,  # x7 while feeding: |u1| <= 0.32 N, about the friction band
        tau_d=0.045,  # ec filter (1.5 samples): sensor noise out of the rate input
    ),
}
DEFAULT_PRESET = "tuned"


class ControlOutput(NamedTuple):
    """One controller step [N]: u_n = feedforward_n + u1_n + u2_n."""

    u1_n: float  # fuzzy part
    u2_n: float  # PID part
    u_n: float  # total net piston force command
    feedforward_n: float = 0.0


def _default_limits() -> tuple[float, float]:
    return Allocator().force_range()


class FuzzyPID:
    """u = feedforward + u1 (fuzzy) + u2 (PID) with shared limits and anti-windup.

    Args:
        gains: a ``FuzzyPIDGains`` (default ``PRESETS["tuned"]``).
        output_limits: (low, high) [N] on the total net force; the allocator's
            ``force_range()``. Default: the range of the default ``AllocationConfig``.
    """

    __slots__ = ("_ec", "_fuzzy", "_gains", "_last_e", "_last_f", "_pending", "_rate", "last",
                 "pid")

    def __init__(self, gains: FuzzyPIDGains | None = None,
                 output_limits: tuple[float, float] | None = None) -> None:
        g = PRESETS[DEFAULT_PRESET] if gains is None else gains
        limits = _default_limits() if output_limits is None else output_limits
        self._gains = g
        self._fuzzy = FuzzyController()
        self.pid = PID(g.kp, g.ki, g.kd, tau_d=g.tau_d, output_limits=limits,
                       setpoint_weight=g.setpoint_weight)
        self._rate = 0.0
        self._ec = 0.0
        self._last_e = 0.0
        self._last_f: float | None = None
        self._pending: float | None = None
        self.last = ControlOutput(0.0, 0.0, 0.0, 0.0)

    @property
    def gains(self) -> FuzzyPIDGains:
        return self._gains

    @property
    def output_limits(self) -> tuple[float, float]:
        return self.pid.output_limits

    @output_limits.setter
    def output_limits(self, limits: tuple[float, float]) -> None:
        self.pid.output_limits = limits

    @property
    def last_ec(self) -> float:
        """Filtered error rate of the last update [N/s]."""
        return self._ec

    def _u1(self, g: FuzzyPIDGains, e: float, ec: float) -> float:
        if not g.fuzzy:
            return 0.0
        eq = g.k_e * e
        ecq = g.k_ec * ec
        # The controller clamps too; clamping here keeps ±inf products (huge gains) out of it.
        eq = _Q_MAX if eq > _Q_MAX else (-_Q_MAX if eq < -_Q_MAX else eq)
        ecq = _Q_MAX if ecq > _Q_MAX else (-_Q_MAX if ecq < -_Q_MAX else ecq)
        return g.k_u1 * self._fuzzy.infer(eq, ecq)

    def update(self, target_n: float, force_n: float, dt: float,
               saturated: bool | int = False, feedforward_n: float = 0.0) -> ControlOutput:
        """One step. ``saturated``: the allocator's report on the previous command, ideally
        ``Allocation.saturation_direction`` (+1/−1/0); a bare ``True`` freezes the integral.
        """
        if not (math.isfinite(target_n) and math.isfinite(force_n)
                and math.isfinite(feedforward_n)):
            raise ValueError(
                f"FuzzyPID.update: non-finite input (target={target_n!r}, force={force_n!r}, "
                f"feedforward={feedforward_n!r})"
            )
        if not (dt > 0.0 and dt < math.inf):
            raise ValueError(f"FuzzyPID.update: dt must be finite and > 0, got {dt!r}")
        g = self._gains
        e = target_n - force_n
        # ec on the measurement, same backward-Euler filter as the PID derivative.
        last_f = self._last_f
        if last_f is None:
            rate = 0.0
        else:
            rate = (g.tau_d * self._rate + (force_n - last_f)) / (g.tau_d + dt)
        ec = -rate
        u1 = self._u1(g, e, ec)
        offset = feedforward_n + u1
        if self._pending is not None:
            # Bumpless start: make the PID deliver exactly what keeps the total unchanged.
            self.pid.reset(initial_output=self._pending - offset)
            self._pending = None
        u2 = self.pid.update(target_n, force_n, dt, saturated, offset)
        self._rate = rate
        self._ec = ec
        self._last_e = e
        self._last_f = force_n
        out = ControlOutput(u1, u2, u1 + u2 + feedforward_n, feedforward_n)
        self.last = out
        return out

    def set_gains(self, gains: FuzzyPIDGains) -> None:
        """Switch gains without an output jump (PID integral absorbs the P, D and u1 changes)."""
        old = self._gains
        if self._last_f is not None and self._pending is None:
            du1 = self._u1(old, self._last_e, self._ec) - self._u1(gains, self._last_e, self._ec)
            self.pid.shift_integral(du1)
        self.pid.set_gains(gains.kp, gains.ki, gains.kd, gains.tau_d, gains.setpoint_weight)
        self._gains = gains

    def reset(self, initial_output: float | None = None) -> None:
        """Forget the history. With ``initial_output`` [N] (the net force being commanded now),
        the first update after the reset returns exactly that total (bumpless hand-over, e.g.
        from approach to regulation); with ``None`` the integral starts from zero.
        """
        if initial_output is not None and not math.isfinite(initial_output):
            raise ValueError(f"initial_output must be finite, got {initial_output!r}")
        self.pid.reset()
        self._rate = self._ec = self._last_e = 0.0
        self._last_f = None
        self._pending = None if initial_output is None else float(initial_output)
