"""Drift friction compensation (control.friction): direction, saturation, switching, errors,
and that the loop applies it only while the robot feeds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.commands import StartRun
from control.friction import DriftFrictionCompensator, FrictionCompConfig
from control.recipes import PAPER_STAGES
from control.sequencer import Phase
from control.simulate import SimulateOptions, build_loop

DT = 0.03


def _drift(comp: DriftFrictionCompensator, f0: float, rate_n_s: float, n: int) -> float:
    out = 0.0
    for k in range(n):
        out = comp.update(f0 + rate_n_s * k * DT, DT)
    return out


def test_first_update_after_a_reset_is_zero_so_switching_on_never_steps() -> None:
    comp = DriftFrictionCompensator()
    assert comp.update(2.5, DT) == 0.0
    _drift(comp, 2.5, -1.0, 10)
    assert comp.last_output_n > 0.1
    comp.reset()
    assert comp.update(9.0, DT) == 0.0  # a stale reading does not count as a rate


def test_a_falling_force_pushes_and_a_rising_one_pulls() -> None:
    cfg = FrictionCompConfig()
    down = _drift(DriftFrictionCompensator(cfg), 2.5, -0.5, 40)
    up = _drift(DriftFrictionCompensator(cfg), 2.5, +0.5, 40)
    # Small steady drift: the linear part, A·tanh(r/r0) with the filtered rate = the drift.
    expected = cfg.amplitude_n * math.tanh(0.5 / cfg.rate_scale_n_s)
    assert down == pytest.approx(expected, rel=1e-6)
    assert up == pytest.approx(-expected, rel=1e-6)


def test_the_output_never_exceeds_the_amplitude_even_on_a_slip() -> None:
    cfg = FrictionCompConfig(amplitude_n=0.3, rate_scale_n_s=1.0, tau_s=0.01)
    comp = DriftFrictionCompensator(cfg)
    rng = np.random.default_rng(1)
    outs = [comp.update(float(f), DT) for f in 2.5 + np.cumsum(rng.normal(0, 0.5, 500))]
    assert max(abs(o) for o in outs) <= 0.3
    assert max(abs(o) for o in outs) > 0.29  # 15 N/s slips saturate it


def test_amplitude_zero_switches_it_off() -> None:
    comp = DriftFrictionCompensator(FrictionCompConfig(amplitude_n=0.0))
    assert _drift(comp, 2.5, -3.0, 20) == 0.0


@pytest.mark.parametrize(("field", "value"), [("amplitude_n", -0.1), ("rate_scale_n_s", 0.0),
                                              ("tau_s", math.nan), ("amplitude_n", math.inf)])
def test_bad_settings_are_refused_with_the_field_named(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        FrictionCompConfig(**{field: value})


def test_non_finite_force_or_dt_is_refused() -> None:
    comp = DriftFrictionCompensator()
    comp.update(2.5, DT)
    with pytest.raises(ValueError):
        comp.update(math.nan, DT)
    with pytest.raises(ValueError):
        comp.update(2.5, 0.0)


def test_in_the_loop_it_acts_only_while_the_robot_feeds() -> None:
    """Stage 1 on the simulator, through contact and the first passes: the compensation in
    the command is zero on every cycle the robot is not feeding (approach, contact ramp,
    settling) and does act while it feeds."""
    from dataclasses import replace

    loop = build_loop(SimulateOptions(seed=0, tool_mass_kg=1.0))
    feeding: list[bool] = []
    fc: list[float] = []

    def on_cycle(lp) -> None:  # type: ignore[no-untyped-def]
        feeding.append(lp._feeding and lp.sequencer.phase is Phase.FEEDING)
        fc.append(lp._fc_applied)

    loop.on_cycle = on_cycle
    loop.submit(StartRun(1, (replace(PAPER_STAGES[0], cycles=1),)))
    loop.run_for(60.0)  # the first pass starts ~8 s in
    feed = np.array(feeding)
    comp = np.array(fc)
    assert feed.any() and (~feed).any()
    assert np.all(comp[~feed] == 0.0)
    assert np.max(np.abs(comp[feed])) > 0.1
