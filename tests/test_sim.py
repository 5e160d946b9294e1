"""Behaviour of the simulated cell (control.sim), checked against the physics it models.

Every expectation is derived from the model's equations and parameters (force balance,
first-order valve, datasheet error bounds, geometry of the raster), not from recorded runs.
All runs are unpaced (virtual clock): nothing here depends on wall-clock time.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from control.cell import Cell
from control.clock import VirtualClock
from control.daq import AI_NAMES, DAQ, ChannelMap, DAQError, create_backend
from control.robot import PathSpec
from control.sim import FAULT_KINDS, SimParams, create_sim_cell
from control.sim.valve import Valve

PERIOD = 0.030
V_PER_MPA = 10.0 / 0.9  # ITV1050: 0-10 V for 0-0.9 MPa
RETRACT = (0.0, 0.30 * V_PER_MPA)  # rodless low, rod high


def step(cell: Cell, vd: float, vf: float, period: float = PERIOD) -> tuple[float, ...]:
    """One loop cycle: wait for the deadline, read, write."""
    cell.clock.sleep_until(cell.clock.now() + period)
    volts = cell.daq.read_inputs()
    cell.daq.write_outputs(vd, vf)
    return volts


def run(cell: Cell, seconds: float, vd: float, vf: float,
        period: float = PERIOD) -> list[tuple[float, ...]]:
    return [step(cell, vd, vf, period) for _ in range(round(seconds / period))]


def wait_robot(cell: Cell, vd: float, vf: float, max_s: float = 10.0) -> float:
    """Cycle until the robot stops moving; returns the time it took."""
    t0 = cell.clock.now()
    while cell.robot.pose().moving:
        step(cell, vd, vf)
        assert cell.clock.now() - t0 < max_s, "robot never arrived"
    return cell.clock.now() - t0


def volts_for_force(cell: Cell, force_n: float, p_rod_mpa: float = 0.30) -> tuple[float, float]:
    """Open-loop commands that would hold ``force_n`` at the current pose (ideal valves)."""
    p = cell.sim.params
    net = p.net_piston_force_for(force_n, cell.sim.robot.cos_phi,
                                 math.acos(cell.sim.robot.cos_theta))
    p_d = (net + p_rod_mpa * 1e6 * p.area_rod_m2) / p.area_rodless_m2
    return p_d * 1e-6 * V_PER_MPA, p_rod_mpa * V_PER_MPA


def in_contact_at_centre(seed: int = 0, force_n: float = 2.5, **overrides: float) -> Cell:
    """Robot held over the flat crown of the part, pad pressed with about ``force_n``."""
    cell = create_sim_cell(seed=seed, **overrides)
    run(cell, 0.6, *RETRACT)
    cell.robot.move_to(0.0, 0.0)
    wait_robot(cell, *RETRACT)
    run(cell, 3.0, *volts_for_force(cell, force_n))
    return cell


# --- backend, determinism, time ---------------------------------------------------------


def test_registered_backend_builds_a_cell() -> None:
    cell = create_backend("sim", seed=2, tool_mass_kg=0.8)
    assert isinstance(cell, Cell)
    assert isinstance(cell.daq, DAQ)
    assert isinstance(cell.clock, VirtualClock)
    assert cell.sim.params.tool_mass_kg == 0.8
    assert cell.robot is cell.sim.robot
    volts = cell.daq.read_inputs()
    assert len(volts) == len(AI_NAMES) and all(math.isfinite(v) for v in volts)
    with pytest.raises(ValueError, match="unknown simulator parameter"):
        create_sim_cell(no_such_field=1.0)


def _scenario(seed: int) -> list[tuple[float, ...]]:
    cell = create_sim_cell(seed=seed)
    out = run(cell, 0.5, *RETRACT)
    cell.robot.start_cycle(PathSpec())
    wait_robot(cell, *RETRACT)
    out += run(cell, 1.5, *volts_for_force(cell, 2.5))
    cell.robot.feed(True)
    out += run(cell, 2.0, *volts_for_force(cell, 2.5))
    return out


def test_deterministic_for_a_seed() -> None:
    a, b, c = _scenario(5), _scenario(5), _scenario(6)
    assert a == b
    assert a != c


def test_unpaced_never_sleeps(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_sleep(_s: float) -> None:
        raise AssertionError("unpaced simulation slept")

    monkeypatch.setattr(time, "sleep", no_sleep)
    cell = create_sim_cell(seed=1)
    run(cell, 0.3, *RETRACT)
    cell.sim.inject("slow_read", delay_s=0.05)
    t0 = cell.clock.now()
    cell.daq.read_inputs()
    # The delay shows as virtual time passing during the read, never as a sleep.
    assert cell.clock.now() == pytest.approx(t0 + 0.05)
    assert cell.sim.state().t_s == pytest.approx(cell.clock.now())


def test_long_gap_integrates_like_many_short_reads() -> None:
    a, b = create_sim_cell(seed=4), create_sim_cell(seed=4)
    for cell in (a, b):
        cell.daq.read_inputs()
        cell.daq.write_outputs(2.0, 1.0)
    run(a, 6.0, 2.0, 1.0)
    b.clock.sleep_until(a.clock.now())
    b.daq.read_inputs()  # one 6 s gap, integrated in chunks
    sa, sb = a.sim.state(), b.sim.state()
    assert sb.t_s == pytest.approx(sa.t_s)
    assert sb.piston_mm == pytest.approx(sa.piston_mm, abs=1e-6)
    assert sb.p_rodless_mpa == pytest.approx(sa.p_rodless_mpa, abs=1e-9)
    assert sb.p_rod_mpa == pytest.approx(sa.p_rod_mpa, abs=1e-9)


def test_paced_mode_integrates_to_the_wall_clock() -> None:
    cell = create_sim_cell(seed=0, paced=True)
    assert cell.clock.paced
    cell.daq.read_inputs()
    t_before = cell.clock.now()
    cell.daq.read_inputs()
    assert cell.sim.state().t_s >= t_before


def test_initial_state_retracted_or_cold_vented() -> None:
    s = create_sim_cell(seed=0).sim.state()
    # Default: as a previous run's retract left it - rod side held, piston on the inner stop.
    assert -0.2 < s.piston_mm <= 0.0 and not s.in_contact
    assert s.p_rod_mpa == pytest.approx(0.30) and s.p_rodless_mpa == 0.0
    cold = create_sim_cell(seed=0, initial_rod_gauge_pa=0.0)
    s = cold.sim.state()
    assert 30.0 <= s.piston_mm < 30.2 and s.p_rod_mpa == 0.0  # hangs on the outer stop
    run(cold, 0.5, 0.0, 0.0)
    s2 = cold.sim.state()
    assert s2.piston_mm == pytest.approx(s.piston_mm, abs=1e-3) and not s2.in_contact


# --- valves -------------------------------------------------------------------------------


@pytest.mark.parametrize("valve", [0, 1])
def test_valve_step_response_dead_time_and_time_constant(valve: int) -> None:
    cell = create_sim_cell(seed=3, initial_rod_gauge_pa=0.0)  # both valves start exhausted
    p = cell.sim.params
    run(cell, 0.3, 0.0, 0.0)
    cmd = [0.0, 0.0]
    cmd[valve] = 5.0
    t_w = cell.clock.now()
    cell.daq.write_outputs(*cmd)
    ts, ps = [], []
    for _ in range(1000):  # 1 s at 1 ms
        step(cell, *cmd, period=0.001)
        s = cell.sim.state()
        ts.append(s.t_s - t_w)
        ps.append(s.valve_rodless_mpa if valve == 0 else s.valve_rod_mpa)
    t, pv = np.array(ts), np.array(ps)
    final = cell.sim.valves[valve].target_pa * 1e-6
    assert abs(final - 0.45) < 0.0175 * 0.9  # within the valve's static error bound
    # Dead time: nothing moves before it, the output moves right after it.
    assert np.all(pv[t < 0.9 * p.valve_dead_time_s] == 0.0)
    assert pv[np.searchsorted(t, p.valve_dead_time_s + 0.005)] > 0.0
    # First-order lag: 63.2 % of the final value one time constant after the dead time.
    t63 = float(np.interp(0.632 * final, pv, t)) - p.valve_dead_time_s
    assert t63 == pytest.approx(0.1, rel=0.05)
    t95 = float(np.interp(0.95 * final, pv, t)) - p.valve_dead_time_s
    assert t95 == pytest.approx(3 * 0.1, rel=0.05)


def test_valve_static_errors_stay_within_datasheet_bounds() -> None:
    import random

    p = SimParams()
    fs = p.valve_full_scale_pa
    lin, hyst, rep = p.valve_linearity_fs * fs, p.valve_hysteresis_fs * fs, \
        p.valve_repeatability_fs * fs
    rng = np.random.default_rng(0)
    worst = 0.0
    for seed in range(8):
        v = Valve(p, random.Random(seed), "valve_rodless")
        curve = max(abs(v.linearity_error(x)) for x in np.linspace(0, fs, 181))
        assert 0.5 * lin <= curve <= lin + 1e-9
        for u in rng.uniform(0.1, 10.0, 400):
            err = v.static_error(float(u))
            # Deviation from the linearity curve: backlash half-width plus repeatability.
            p_set = v.set_pressure(float(u))
            dev = v.command(float(u)) - p_set - v.linearity_error(v.backlash_pa)
            assert abs(dev) <= hyst / 2 + rep + 1e-6
            worst = max(worst, abs(err))
        assert abs(v.offset_pa) <= rep
    # Total static error: linearity + hysteresis/2 + repeatability (±1.75 % F.S.).
    assert worst <= lin + hyst / 2 + rep + 1e-6
    assert worst > 0.3 * lin  # the errors are really there


def test_valve_hysteresis_loop_and_repeatability() -> None:
    import random

    p = SimParams()
    fs = p.valve_full_scale_pa
    v = Valve(p, random.Random(7), "valve_rod")
    up, down = [], []
    for _ in range(200):
        v.command(2.0)
        up.append(v.command(5.0))  # approach 0.45 MPa from below
        v.command(8.0)
        down.append(v.command(5.0))  # and from above
    up_a, down_a = np.array(up), np.array(down)
    rep = p.valve_repeatability_fs * fs
    # Same-direction approaches scatter by the repeatability only...
    assert np.ptp(up_a) <= 2 * rep and np.ptp(up_a) > 0.5 * rep
    # ...and the two directions differ on average by the hysteresis (backlash) width.
    assert np.mean(down_a - up_a) == pytest.approx(p.valve_hysteresis_fs * fs, rel=0.25)
    # A correction smaller than the backlash does not move the output.
    base = v.command(5.0)
    assert v.command(5.0 + 0.5 * p.valve_hysteresis_fs * 10.0 * 0.9) == base
    # Below the minimum settable pressure the valve exhausts.
    assert v.command(0.9 * p.valve_min_set_pa / p.valve_gain_pa_per_v) == 0.0


# --- mechanics and contact ---------------------------------------------------------------


def test_static_equilibrium_matches_force_balance_within_friction() -> None:
    cell = in_contact_at_centre(seed=2)
    s = cell.sim.state()
    p = cell.sim.params
    cos_t = cell.sim.robot.cos_theta
    assert s.in_contact and abs(s.piston_velocity_mm_s) < 1e-9
    # At rest: F_n·cos θ = F_net + M·g·cos φ − F_friction, |F_friction| <= F_s.
    residual = s.contact_force_n * cos_t - (s.net_piston_force_n + p.moving_mass_kg * p.g_m_s2
                                            * s.cos_phi)
    assert abs(residual) <= p.friction_static_n + 1e-6
    # The pad compression agrees with K_e: z − gap = F_n / (K_e·cos θ).
    pen = (s.piston_mm - s.gap_mm) * 1e-3
    assert pen * cos_t * p.contact_stiffness_n_per_m == pytest.approx(s.contact_force_n, rel=1e-6)
    # Without friction the balance is exact.
    cell0 = in_contact_at_centre(seed=2, friction_coulomb_n=0.0, friction_static_n=0.0)
    s0 = cell0.sim.state()
    res0 = s0.contact_force_n * cos_t - (s0.net_piston_force_n + p.moving_mass_kg * p.g_m_s2
                                         * s0.cos_phi)
    assert abs(res0) < 2e-3
    # Open loop the force is off the 2.5 N aimed at only by the valves' static errors.
    eps = (p.valve_linearity_fs + p.valve_hysteresis_fs / 2 + p.valve_repeatability_fs) \
        * p.valve_full_scale_pa
    assert abs(s0.contact_force_n - 2.5) <= eps * (p.area_rodless_m2 + p.area_rod_m2) / cos_t
    net_targets = (s0.valve_rodless_target_mpa * p.area_rodless_m2
                   - s0.valve_rod_target_mpa * p.area_rod_m2) * 1e6
    assert s0.net_piston_force_n == pytest.approx(net_targets, abs=1e-3)


def test_retract_lifts_off_and_venting_drops_the_tool() -> None:
    cell = in_contact_at_centre(seed=1)
    assert cell.sim.state().in_contact
    run(cell, 1.0, *RETRACT)
    s = cell.sim.state()
    assert not s.in_contact and s.contact_force_n == 0.0
    assert -0.2 < s.piston_mm < 0.05  # on the inner bumper
    # Both valves at 0 V vent both chambers: gravity pulls the tool onto the part.
    run(cell, 2.0, 0.0, 0.0)
    s = cell.sim.state()
    p = cell.sim.params
    cos_t = cell.sim.robot.cos_theta
    assert s.p_rodless_mpa == pytest.approx(0.0, abs=1e-4)
    assert s.p_rod_mpa == pytest.approx(0.0, abs=1e-4)
    w = p.moving_mass_kg * p.g_m_s2 * s.cos_phi
    assert s.in_contact
    assert (w - p.friction_static_n) / cos_t - 1e-6 <= s.contact_force_n
    assert s.contact_force_n <= (w + p.friction_static_n) / cos_t + 1e-6


def test_spin_friction_and_contact_show_on_sensor_xy() -> None:
    cell = in_contact_at_centre(seed=3)
    cmap = cell.channel_map
    on = np.array([cmap.physical(v) for v in run(cell, 1.0, *volts_for_force(cell, 2.5))])
    fn = cell.sim.state().contact_force_n
    run(cell, 1.0, *RETRACT)
    off = np.array([cmap.physical(v) for v in run(cell, 1.0, *RETRACT)])
    d = on[:, :2].mean(axis=0) - off[:, :2].mean(axis=0)
    p = cell.sim.params
    theta = math.acos(cell.sim.robot.cos_theta)
    expected = fn * math.hypot(math.sin(theta), p.spin_friction_coefficient)
    assert float(np.hypot(*d)) == pytest.approx(expected, rel=0.05)


# --- sensors -----------------------------------------------------------------------------


@pytest.mark.parametrize(("tool_mass", "tilt_deg"), [(1.0, 5.0), (0.5, 25.0), (1.5, 15.0)])
def test_sensor_without_contact_reads_offset_minus_tool_weight(tool_mass: float,
                                                               tilt_deg: float) -> None:
    cell = create_sim_cell(seed=9, tool_mass_kg=tool_mass)
    cell.robot.move_to(40.0, -30.0, lift_mm=40.0, tilt_rad=math.radians(tilt_deg))
    wait_robot(cell, *RETRACT)
    volts = run(cell, 3.0, *RETRACT)[-60:]
    phys = np.array([cell.channel_map.physical(v) for v in volts])
    s = cell.sim.state()
    assert not s.in_contact and abs(s.piston_velocity_mm_s) < 1e-9
    b = cell.sim.sensor_offsets[2]
    g_tool = tool_mass * cell.sim.params.g_m_s2
    # cos α·cos β of the true pose equals cos φ (reference pose: sensor z straight down).
    assert math.cos(s.roll_rad) * math.cos(s.pitch_rad) == pytest.approx(s.cos_phi, abs=1e-12)
    sigma = cell.sim.params.force_noise_n / math.sqrt(len(phys))
    assert phys[:, 2].mean() == pytest.approx(b - g_tool * s.cos_phi, abs=4 * sigma + 2e-3)
    # Seen through the tilt sensor (0.3° steps) the same holds within its resolution.
    cg = np.cos(phys[:, 3]) * np.cos(phys[:, 4])
    assert phys[:, 2].mean() == pytest.approx(b - g_tool * cg.mean(), abs=0.06)


def test_tilt_readings_are_quantised_to_the_resolution() -> None:
    cell = create_sim_cell(seed=11)
    res = cell.sim.params.tilt_resolution_rad
    cell.robot.start_cycle(PathSpec())
    wait_robot(cell, *RETRACT)
    cell.robot.feed(True)
    readings, truths = [], []
    for _ in range(300):
        step(cell, *RETRACT, period=0.1)
        readings.append(cell.channel_map.physical(cell.daq.read_inputs())[3:])
        s = cell.sim.state()
        truths.append((s.roll_rad, s.pitch_rad, s.yaw_rad))
    r, tr = np.array(readings), np.array(truths)
    lsb = 20.0 / 65536 * np.array([72.0, 36.0, 72.0])  # ADC step in degrees per channel
    frac = np.abs(np.degrees(r) / 0.3 - np.round(np.degrees(r) / 0.3)) * 0.3
    assert np.all(frac <= lsb / 2 + 1e-9)
    assert np.all(np.abs(r - tr) <= res / 2 + 4 * cell.sim.params.tilt_noise_rad
                  + np.radians(lsb))
    assert len(np.unique(np.round(np.degrees(r[:, 1]) / 0.3))) > 5  # the pose really changes


# --- robot and path ----------------------------------------------------------------------


def test_raster_path_covers_the_part() -> None:
    cell = create_sim_cell(seed=0)
    path = cell.robot.tool_path(PathSpec())
    rec = path.records
    x, y = rec[:, 0], rec[:, 1]
    assert x.min() == pytest.approx(-125.0) and x.max() == pytest.approx(125.0)
    assert y.min() == pytest.approx(-100.0) and y.max() == pytest.approx(100.0)
    assert len(path.waypoints) == 2 * 21  # 21 passes along the 250 mm side
    assert path.plan_length_mm == pytest.approx(21 * 250.0 + 20 * 10.0)
    # 3D arc length: longer than the plan length by the surface slopes, not by much.
    assert path.plan_length_mm < path.length_mm < 1.03 * path.plan_length_mm
    # Every point of the part is within half an interval of a pass.
    gx, gy = np.meshgrid(np.linspace(-125, 125, 26), np.linspace(-100, 100, 41))
    pass_y = np.unique(np.round(path.waypoints[:, 1], 6))
    assert np.max(np.min(np.abs(gy.ravel()[:, None] - pass_y[None, :]), axis=1)) <= 5.0 + 1e-9
    assert np.all(np.abs(gx) <= 125.0)
    # Heights are on the surface; slopes reach the intended 15-25°.
    assert np.allclose(rec[:, 2], cell.sim.part.surface_z(x, y))
    assert math.radians(15) < cell.sim.part.max_slope_rad() < math.radians(25)
    zs = cell.sim.part.surface_z(x, y)
    assert 15.0 < np.ptp(zs) <= 20.0


def test_start_cycle_feed_and_cycle_duration() -> None:
    cell = create_sim_cell(seed=0)
    run(cell, 0.3, *RETRACT)
    cell.robot.start_cycle(PathSpec(feed_mm_min=1200.0))
    assert not cell.robot.pose().at_start and cell.robot.pose().moving
    t_rapid = wait_robot(cell, *RETRACT)
    assert 1.0 <= t_rapid <= 2.5
    pose = cell.robot.pose()
    assert pose.at_start and not pose.done
    assert (pose.x_mm, pose.y_mm) == (pytest.approx(-125.0), pytest.approx(-100.0))
    run(cell, 0.5, *RETRACT)
    assert cell.robot.pose().progress == 0.0  # holds until told to feed
    cell.robot.feed(True)
    t0 = cell.clock.now()
    last = 0.0
    while not cell.robot.pose().done:
        step(cell, *RETRACT, period=0.1)
        prog = cell.robot.pose().progress
        assert prog >= last
        last = prog
        assert cell.clock.now() - t0 < 400.0
    length = cell.robot.tool_path(PathSpec()).length_mm
    assert cell.clock.now() - t0 == pytest.approx(length / 20.0, abs=0.1)
    assert 4.4 * 60 < length / 20.0 < 4.8 * 60  # one cycle ~4.5 min at 1200 mm/min
    end = cell.robot.pose()
    assert (end.x_mm, end.y_mm) == (pytest.approx(125.0), pytest.approx(100.0))
    assert not end.moving
    cell.robot.park()
    wait_robot(cell, *RETRACT)
    assert not cell.robot.pose().at_start and cell.robot.pose().progress == 0.0


def test_pose_changes_along_the_path_and_flips_with_the_pass_direction() -> None:
    cell = create_sim_cell(seed=0)
    path = cell.robot.tool_path(PathSpec())
    roll, pitch = np.degrees(path.records[:, 3]), np.degrees(path.records[:, 4])
    assert np.ptp(roll) > 5.0 and np.ptp(pitch) > 20.0
    # At the crown (x = 0) the normal is vertical-ish: pitch ≈ ±5° depending on direction.
    s_mid0 = 125.0  # middle of pass 0 (along +x)
    s_mid1 = path.length_mm / 21 + 125.0  # roughly the middle of pass 1 (along −x)
    p0 = float(np.degrees(path.record_at(s_mid0)[4]))
    p1 = float(np.degrees(path.record_at(s_mid1)[4]))
    assert p0 - p1 == pytest.approx(10.0, abs=2.0)


def test_path_error_amplitude_is_a_few_tenths_of_a_mm() -> None:
    errs = []
    for seed in (0, 1, 2):
        cell = create_sim_cell(seed=seed)
        e = cell.robot.tool_path(PathSpec()).error_mm
        assert np.max(np.abs(e)) <= cell.sim.params.path_error_amplitude_m * 1000 + 1e-12
        assert np.max(np.abs(e)) > 0.1 and np.std(e) > 0.03
        errs.append(e[:1000])
    assert not np.allclose(errs[0], errs[1])
    # The error reaches the contact: on the path, gap = contact extension + error.
    cell = create_sim_cell(seed=0)
    cell.robot.start_cycle(PathSpec())
    wait_robot(cell, *RETRACT)
    cell.robot.feed(True)
    run(cell, 2.0, *RETRACT)
    s = cell.sim.state()
    assert s.gap_mm == pytest.approx(15.0 + s.path_error_mm, abs=1e-9)


def _error_along_a_cycle(cell: Cell, seconds: float = 30.0) -> np.ndarray:
    cell.robot.start_cycle(PathSpec())
    wait_robot(cell, *RETRACT)
    cell.robot.feed(True)
    errs = []
    for _ in range(int(seconds / 0.5)):
        run(cell, 0.5, *RETRACT)
        errs.append(cell.sim.state().path_error_mm)
    cell.robot.park()
    wait_robot(cell, *RETRACT)
    return np.array(errs)


@pytest.mark.parametrize("repeat_mm", [0.07, 0.0])
def test_the_path_error_repeats_from_cycle_to_cycle_but_for_the_robots_repeatability(
        repeat_mm: float) -> None:
    """Two cycles over the same path meet the same error at the same place, within twice
    the non-repeatable bound; with that bound at 0 exactly the same."""
    cell = create_sim_cell(seed=3, path_repeat_error_amplitude_m=repeat_mm * 1e-3)
    first, second = _error_along_a_cycle(cell), _error_along_a_cycle(cell)
    diff = np.abs(first - second)
    assert np.ptp(first) > 0.05  # the repeatable error itself is there
    assert np.max(diff) <= 2 * repeat_mm + 1e-9
    if repeat_mm:
        assert np.max(diff) > 0.2 * repeat_mm  # redrawn, not a constant offset


# --- faults ------------------------------------------------------------------------------


def _reads(cell: Cell, n: int = 40) -> np.ndarray:
    return np.array(run(cell, n * PERIOD, *RETRACT))


@pytest.mark.parametrize("channel", ["force_z", "pitch"])
def test_channel_faults_change_only_their_channel(channel: str) -> None:
    cell = create_sim_cell(seed=5)
    i = AI_NAMES.index(channel)
    cell.robot.start_cycle(PathSpec())
    wait_robot(cell, *RETRACT)
    cell.robot.feed(True)  # the pose (tilt) changes while reading
    normal = _reads(cell, 100)
    others = [k for k in range(6) if k != i]
    cell.sim.inject("nan", channel)
    r = _reads(cell)
    assert np.all(np.isnan(r[:, i])) and np.all(np.isfinite(r[:, others]))
    cell.sim.inject("stuck", channel)  # a stuck input holds what it last read: NaN here
    assert np.all(np.isnan(_reads(cell, 5)[:, i]))
    cell.sim.clear_faults()
    last = _reads(cell, 5)[-1, i]
    cell.sim.inject("stuck", channel)
    r = _reads(cell, 100)
    assert np.all(r[:, i] == last) and np.isfinite(last)
    assert np.ptp(normal[:, i]) > 0  # while unfaulted it does change
    cell.sim.inject("saturated", channel)
    assert np.all(_reads(cell)[:, i] == pytest.approx(10.0, abs=1e-3))
    cell.sim.inject("noisy", channel, sigma=0.5)
    assert np.std(_reads(cell, 200)[:, i]) > 0.3 > 10 * np.std(np.diff(normal[:, i]))
    cell.sim.inject("dropout", channel, probability=0.5)
    r = _reads(cell, 100)
    assert 10 < np.sum(r[:, i] == 0.0) < 90
    cell.sim.clear_faults()
    r = _reads(cell)
    assert np.all(np.isfinite(r)) and not np.any(r[:, i] == 0.0)
    assert cell.sim.faults == []


def test_read_and_write_errors_raise_daq_error() -> None:
    cell = create_sim_cell(seed=5)
    run(cell, 0.3, *RETRACT)
    cell.sim.inject("read_error", count=2)
    for _ in range(2):
        with pytest.raises(DAQError):
            cell.daq.read_inputs()
    cell.daq.read_inputs()  # the fault cleared itself after two failures
    cell.sim.inject("write_error")
    target = cell.sim.valves[1].target_pa
    for _ in range(3):
        with pytest.raises(DAQError):
            cell.daq.write_outputs(0.0, 8.0)
    run_s = 0.5
    cell.clock.sleep_until(cell.clock.now() + run_s)
    cell.daq.read_inputs()
    assert cell.sim.valves[1].target_pa == target  # the failed writes were not applied
    cell.sim.clear_faults()
    cell.daq.write_outputs(0.0, 8.0)
    run(cell, 0.1, 0.0, 8.0)
    assert cell.sim.valves[1].target_pa != target
    with pytest.raises(DAQError):
        cell.daq.write_outputs(math.nan, 1.0)


def test_slow_read_shows_as_lateness() -> None:
    cell = create_sim_cell(seed=5)
    cell.sim.inject("slow_read", delay_s=0.045)
    deadline = cell.clock.now() + PERIOD
    cell.clock.sleep_until(deadline)
    cell.daq.read_inputs()
    assert cell.clock.now() - deadline == pytest.approx(0.045)
    cell.sim.clear_faults()
    t = cell.clock.now()
    cell.daq.read_inputs()
    assert cell.clock.now() == t


def test_valve_stuck_and_supply_loss() -> None:
    cell = create_sim_cell(seed=6)
    run(cell, 1.0, 3.0, 3.0)
    before = cell.sim.state()
    cell.sim.inject("valve_stuck", "valve_rod")
    run(cell, 1.0, 3.0, 6.0)
    s = cell.sim.state()
    assert s.valve_rod_mpa == before.valve_rod_mpa  # stuck where it was
    assert s.valve_rod_target_mpa > before.valve_rod_mpa + 0.2  # though commanded higher
    cell.sim.clear_faults()
    run(cell, 1.0, 3.0, 6.0)
    assert cell.sim.state().valve_rod_mpa > before.valve_rod_mpa + 0.2
    cell.sim.inject("supply_loss")
    run(cell, 3.0, 4.0, 4.0)
    s = cell.sim.state()
    assert s.supply_mpa < 0.005
    assert s.p_rodless_mpa < 0.01 and s.p_rod_mpa < 0.01  # neither chamber holds pressure
    with pytest.raises(ValueError):
        cell.sim.inject("valve_stuck", "force_z")


def test_fault_api_rejects_unknown_kinds_channels_and_params() -> None:
    sim = create_sim_cell(seed=0).sim
    assert set(FAULT_KINDS) >= {"nan", "stuck", "saturated", "noisy", "dropout", "read_error",
                                "write_error", "slow_read", "valve_stuck", "supply_loss"}
    with pytest.raises(ValueError, match="unknown fault kind"):
        sim.inject("gremlins")
    with pytest.raises(ValueError, match="needs an input channel"):
        sim.inject("nan")
    with pytest.raises(ValueError, match="needs an input channel"):
        sim.inject("nan", "force_w")
    with pytest.raises(ValueError, match="unknown parameter"):
        sim.inject("noisy", "force_x", sigmaa=1.0)
    with pytest.raises(ValueError, match="takes no channel"):
        sim.inject("read_error", "force_x")
    with pytest.raises(ValueError, match="probability"):
        sim.inject("dropout", "roll", probability=2.0)
    assert sim.faults == []


# --- channel map ---------------------------------------------------------------------------


def test_channel_map_round_trip() -> None:
    cmap = ChannelMap.from_dict({
        "inputs": {"force_z": {"channel": 2, "gain": 9.8, "offset": 0.3},
                   "pitch": {"channel": 4, "gain": 36.5, "offset": -91.0}},
    })
    cell = create_sim_cell(seed=8, channel_map=cmap)
    assert cell.channel_map is cmap
    cell.robot.start_cycle(PathSpec())
    wait_robot(cell, *RETRACT)
    cell.robot.feed(True)
    lsb = 20.0 / 65536
    for _ in range(50):
        cell.clock.sleep_until(cell.clock.now() + PERIOD)
        got = cmap.physical(cell.daq.read_inputs())
        truth = cell.sim.last_physical
        assert truth is not None
        for k, name in enumerate(AI_NAMES):
            tol = abs(cmap.inputs[name].gain) * lsb / 2 * (math.pi / 180 if k >= 3 else 1.0)
            assert got[k] == pytest.approx(truth[k], abs=tol + 1e-12), name
