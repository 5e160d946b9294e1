"""Shared set-up for loop tests: a simulated cell with the tool engaged on the part."""

from __future__ import annotations

from dataclasses import replace

from control import commands as C
from control.daq import create_backend
from control.loop import ControlLoop, LoopConfig
from control.recipes import PAPER_STAGES
from control.robot import PathSpec
from control.safety import State
from control.sample import SampleRing
from control.sequencer import Phase


def make_loop(seed: int = 0, **config: object) -> ControlLoop:
    cell = create_backend("sim", seed=seed, paced=False)
    return ControlLoop(cell, LoopConfig(**config), ring=SampleRing(20000))  # type: ignore[arg-type]


def engage(loop: ControlLoop, settle_s: float = 1.5) -> None:
    """Retract, bring the robot to the path start, enable, and regulate for ``settle_s``."""
    loop.run_for(1.0)
    loop.cell.robot.start_cycle(PathSpec())
    loop.run_for(until=lambda lp: lp.cell.robot.pose().at_start, max_cycles=2000)
    loop.submit(C.Enable())
    n = loop.run_for(until=lambda lp: lp.state is State.REGULATING, max_cycles=3000)
    assert loop.state is State.REGULATING, f"no contact after {n} cycles: {loop.state}"
    loop.run_for(loop.config.ramp_s + settle_s)


def retract_volts(loop: ControlLoop) -> tuple[float, float]:
    a = loop.allocator.retract()
    return loop.cell.channel_map.valve_volts(a.p_rodless_mpa, a.p_rod_mpa)


def start_stage1_run(loop: ControlLoop, run_id: int, until_feeding: bool = True) -> None:
    """Submit a run of the paper's stage 1 (one cycle); unless told otherwise, run the loop
    until the robot feeds."""
    loop.submit(C.StartRun(run_id, (replace(PAPER_STAGES[0], cycles=1),)))
    if until_feeding:
        loop.run_for(until=lambda lp: lp.sequencer.phase is Phase.FEEDING, max_cycles=20000)
