"""Every safety fault, injected into the simulator, ends in the safe state in the same cycle.

Safe state: FAULT latched with its reason, both valves at the retract command in the very
sample in which the fault was detected, the loop still running, and reset refused while the
cause is present.
"""

from __future__ import annotations

import pytest
from control_helpers import engage, make_loop, retract_volts, start_stage1_run

from control import commands as C
from control.safety import Alarm, State


def _first_fault_row(loop, reader):
    rows = reader.read().rows
    faulted = rows[rows["state"] == int(State.FAULT)]
    assert len(faulted), "the cell never went to FAULT"
    return faulted[0]


CASES = [
    # (fault kind, channel, params, alarm expected, cycles allowed to detect)
    ("nan", "force_z", {}, Alarm.FORCE_SENSOR_INVALID, 1),
    ("saturated", "force_z", {"volts": 10.0}, Alarm.FORCE_SENSOR_RANGE, 1),
    ("stuck", "force_z", {}, Alarm.FORCE_SENSOR_STALE, 40),
    ("nan", "pitch", {}, Alarm.TILT_SENSOR_INVALID, 1),
    ("saturated", "roll", {"volts": 0.0}, Alarm.TILT_OUT_OF_RANGE, 1),
    ("read_error", None, {}, Alarm.DAQ_READ_ERROR, 1),
    ("write_error", None, {}, Alarm.DAQ_WRITE_ERROR, 1),
    ("slow_read", None, {"delay_s": 0.2}, Alarm.DEADLINE_MISSES, 3),
]


@pytest.mark.parametrize(("kind", "channel", "params", "alarm", "cycles"), CASES,
                         ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_injected_fault_retracts_in_the_detecting_cycle(kind, channel, params, alarm, cycles):
    loop = make_loop(seed=3)
    engage(loop)
    reader = loop.ring.reader()
    start_seq = loop.seq
    loop.cell.sim.inject(kind, channel, **params)
    loop.run_for(max_cycles=cycles + 2)
    row = _first_fault_row(loop, reader)
    assert int(row["alarms"]) & alarm, f"expected {alarm.name}, got {Alarm(int(row['alarms']))!r}"
    assert row["seq"] - start_seq <= cycles + 20  # slow reads skip periods: seq jumps
    assert (row["v_rodless"], row["v_rod"]) == pytest.approx(retract_volts(loop))
    # The loop keeps running and the fault stays latched with a reason naming it.
    before = loop.seq
    loop.run_for(max_cycles=20)
    assert loop.seq > before and loop.state is State.FAULT
    assert loop.supervisor.reason
    messages = [e.message for e in loop.events.since(0) if e.kind == "alarm_raised"]
    assert messages, "no alarm event"


def test_reset_refused_while_the_cause_persists_then_accepted():
    loop = make_loop(seed=4)
    engage(loop)
    loop.cell.sim.inject("nan", "force_z")
    loop.run_for(max_cycles=3)
    assert loop.state is State.FAULT
    loop.submit(C.Reset())
    loop.run_for(max_cycles=2)
    assert loop.state is State.FAULT
    refused = [e for e in loop.events.since(0) if e.kind == "command" and "Reset" in e.message]
    assert refused and "not a number" in refused[-1].message
    loop.cell.sim.clear_faults()
    loop.run_for(loop.config.reset_settle_s)
    loop.submit(C.Reset())
    loop.run_for(max_cycles=2)
    assert loop.state is State.IDLE
    assert loop.supervisor.alarms == 0


def test_overforce_faults_and_retracts():
    loop = make_loop(seed=5)
    engage(loop)
    reader = loop.ring.reader()
    # Lower the maximum below the force being held: the next cycle must fault.
    loop.submit(C.SetConfig({"force_max_n": 1.0}))
    loop.run_for(max_cycles=2)
    row = _first_fault_row(loop, reader)
    assert int(row["alarms"]) & Alarm.OVERFORCE
    assert (row["v_rodless"], row["v_rod"]) == pytest.approx(retract_volts(loop))


def test_supply_loss_faults_with_the_valves_commanded_to_retract():
    # Without air neither chamber holds pressure: the tool (1.35 kg moving) settles on the part
    # under its own weight, ~13 N, which no valve command can prevent (docs/safety.md). The
    # loop must notice, latch a fault naming the force and command the retract state.
    loop = make_loop(seed=6)
    engage(loop)
    reader = loop.ring.reader()
    loop.cell.sim.inject("supply_loss", pressure_mpa=0.0)
    loop.run_for(5.0)
    assert loop.state is State.FAULT
    assert loop.supervisor.faults & (Alarm.OVERFORCE | Alarm.TARGET_UNREACHABLE
                                     | Alarm.SATURATION_TIMEOUT)
    assert "N" in loop.supervisor.reason
    row = _first_fault_row(loop, reader)
    assert (row["v_rodless"], row["v_rod"]) == pytest.approx(retract_volts(loop))


def test_estop_retracts_in_the_same_cycle_and_needs_reset():
    loop = make_loop(seed=7)
    engage(loop)
    reader = loop.ring.reader()
    loop.submit(C.EStop("test"))
    loop.run_for(max_cycles=1)
    row = reader.read().rows[-1]
    assert row["state"] == int(State.ESTOP)
    assert (row["v_rodless"], row["v_rod"]) == pytest.approx(retract_volts(loop))
    loop.submit(C.Enable())
    loop.run_for(max_cycles=2)
    assert loop.state is State.ESTOP
    loop.run_for(loop.config.reset_settle_s)
    loop.submit(C.Reset())
    loop.run_for(max_cycles=2)
    assert loop.state is State.IDLE


def _reset_refusals(loop) -> list[str]:
    return [e.data["reason"] for e in loop.events.since(0)
            if e.kind == "command" and e.data.get("command") == "Reset"
            and e.data.get("accepted") is False]


def test_reset_waits_for_the_retract_to_settle_after_a_fault_in_contact():
    # A fault steps the valves to the retract state without the lift-off ramp; the piston
    # slams onto its inner stop 0.2-0.4 s later, and the tool's inertia can read beyond the
    # sensor's range. A reset accepted before that would fault the cell again as a broken
    # sensor, so it is refused with the time to wait, and accepted once that has passed.
    loop = make_loop(seed=8)
    engage(loop)
    loop.submit(C.EStop("drill"))
    loop.run_for(max_cycles=4)
    loop.submit(C.Reset())
    loop.run_for(max_cycles=1)
    assert loop.state is State.ESTOP
    why = _reset_refusals(loop)
    assert why and "still retracting" in why[-1] and "reset again in 0." in why[-1], why
    loop.run_for(loop.config.reset_settle_s)
    loop.submit(C.Reset())
    loop.run_for(2.0)
    assert loop.state is State.IDLE and loop.supervisor.alarms == 0
    assert len(_reset_refusals(loop)) == 1


def test_an_estop_from_idle_resets_at_once():
    # Nothing moves when the valves were already at the retract state: no wait.
    loop = make_loop(seed=8)
    loop.run_for(2.0)
    loop.submit(C.EStop("drill"))
    loop.run_for(max_cycles=2)
    loop.submit(C.Reset())
    loop.run_for(max_cycles=2)
    assert loop.state is State.IDLE
    assert _reset_refusals(loop) == []


def test_watchdog_retracts_when_the_loop_stalls():
    import time

    from control.daq import create_backend
    from control.loop import ControlLoop, LoopConfig
    from control.sample import SampleRing
    from control.watchdog import Watchdog

    cell = create_backend("sim", seed=1, paced=True)
    loop = ControlLoop(cell, LoopConfig(period_s=0.01), ring=SampleRing(4096))
    writes: list[tuple[float, float]] = []
    real_write = cell.daq.write_outputs

    def spy(a: float, b: float) -> None:
        writes.append((a, b))
        real_write(a, b)

    cell.daq.write_outputs = spy  # type: ignore[method-assign]
    stalled = {"done": False}

    def stall(lp: ControlLoop) -> None:
        if lp.seq == 20 and not stalled["done"]:
            stalled["done"] = True
            writes.clear()
            time.sleep(0.2)  # 20 periods without a cycle

    loop.on_cycle = stall
    dog = Watchdog(loop, timeout_s=0.03)
    loop.start()
    dog.start()
    try:
        deadline = time.monotonic() + 5
        while loop.seq < 60 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        dog.stop()
        loop.stop()
    assert dog.trips >= 1
    # The watchdog's own write (the retract command) came before the loop woke up again.
    assert writes and writes[0] == pytest.approx(retract_volts(loop))
    assert loop.supervisor.faults & Alarm.WATCHDOG


def test_enable_with_no_part_under_the_tool_faults_no_contact():
    # The robot holds the tool 100 mm above the part: far beyond the piston's stroke. The
    # approach must neither declare contact on the tool's own inertia nor wait for ever.
    loop = make_loop(seed=1)
    loop.run_for(1.0)
    loop.cell.robot.move_to(125.0, 100.0, lift_mm=100.0)
    loop.run_for(until=lambda lp: not lp.cell.robot.pose().moving, max_cycles=3000)
    loop.submit(C.Enable())
    states = []
    loop.on_cycle = lambda lp: states.append(lp.state)
    limit = loop.config.limits.approach_timeout_s
    loop.run_for(limit + 5.0, until=lambda lp: lp.state is State.FAULT)
    assert State.REGULATING not in states  # no false contact on the way out
    assert loop.state is State.FAULT
    assert loop.supervisor.faults & Alarm.NO_CONTACT
    assert "no contact found" in loop.supervisor.reason
    assert states.count(State.APPROACH) * loop.config.period_s == pytest.approx(limit, abs=0.1)
    last = loop.ring.latest()
    assert (last["v_rodless"], last["v_rod"]) == pytest.approx(retract_volts(loop))


def test_an_estop_during_a_run_ends_the_run_and_a_reset_does_not_restart_it():
    # Regression: state changes made by a command (E-STOP, reset, enable, retract) were
    # applied before the cycle noted its starting state, so they emitted no state event,
    # an E-STOP left the run active, and the reset after it sent the tool back onto the
    # part by itself (the run's sequencer engaged again from IDLE).
    loop = make_loop(seed=2)
    start_stage1_run(loop, 7)
    assert loop.sequencer.active
    seq = loop.events.last_seq
    loop.submit(C.EStop("drill"))
    loop.run_for(max_cycles=2)
    events = loop.events.since(seq)
    states = [(e.data["previous"], e.data["state"]) for e in events if e.kind == "state"]
    assert states == [("REGULATING", "ESTOP")]
    runs = [e for e in events if e.kind == "run"]
    assert [(e.data["run_id"], e.data["status"]) for e in runs] == [(7, "stopped")]
    assert not loop.sequencer.active
    loop.run_for(loop.config.reset_settle_s)
    seq = loop.events.last_seq
    loop.submit(C.Reset())
    loop.run_for(3.0)
    assert loop.state is State.IDLE
    states = [(e.data["previous"], e.data["state"]) for e in loop.events.since(seq)
              if e.kind == "state"]
    assert states == [("ESTOP", "IDLE")]


def test_enable_and_retract_are_in_the_events():
    loop = make_loop(seed=2)
    loop.run_for(1.0)
    seq = loop.events.last_seq
    loop.submit(C.Enable())
    loop.run_for(max_cycles=2)
    loop.submit(C.Retract())
    loop.run_for(max_cycles=2)
    states = [(e.data["previous"], e.data["state"]) for e in loop.events.since(seq)
              if e.kind == "state"]
    assert states == [("IDLE", "PRELOAD"), ("PRELOAD", "RETRACT")]


def test_a_setpoint_during_a_run_is_refused_and_not_kept_for_later():
    loop = make_loop(seed=2)
    start_stage1_run(loop, 3, until_feeding=False)
    loop.run_for(1.0)
    seq = loop.events.last_seq
    loop.submit(C.SetSetpoint(4.0))
    loop.run_for(max_cycles=2)
    refused = [e for e in loop.events.since(seq) if e.kind == "command"
               and e.data.get("command") == "SetSetpoint" and e.data.get("accepted") is False]
    assert refused and "run 3 is active" in refused[0].data["reason"]
    assert loop.config.setpoint_n == pytest.approx(2.5)


def test_enable_while_a_run_is_held_is_refused_and_moves_nothing():
    # Regression: it was accepted, went to PRELOAD and was retracted again by the held
    # run's sequencer in the same cycle.
    from control.sequencer import Phase

    loop = make_loop(seed=2)
    start_stage1_run(loop, 4)
    loop.submit(C.HoldRun())
    loop.run_for(3.0)
    assert loop.state is State.IDLE and loop.sequencer.phase is Phase.HELD
    seq = loop.events.last_seq
    loop.submit(C.Enable())
    loop.run_for(1.0)
    events = loop.events.since(seq)
    assert [e.kind for e in events] == ["command"], [e.message for e in events]
    assert "run 4 is active; resume or stop it" in events[0].data["reason"]
    assert loop.state is State.IDLE
