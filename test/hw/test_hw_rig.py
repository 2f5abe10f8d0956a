# SPDX-License-Identifier: Apache-2.0
"""Loopback tests: the rig layer against the emulated drives and sensor board on ``virtual``.

Every test gets its own virtual channel. Fault tests measure the wall time from injection to
standstill (demand 0 and true pulley velocity < 0.05 rad/s) and print it (``pytest -s``);
they assert the reaction, not a tight time.
"""

import math
import time
import uuid

import numpy as np
import pytest

from tensegrity_hw.cia402 import State
from tensegrity_hw.drive import DriveConfig
from tensegrity_hw.errors import DeviceMissingError, HwError
from tensegrity_hw.rig import Phase, Rig, RigConfig
from tensegrity_hw.safety import SafetyLimits, TripReason
from tensegrity_hw.units import DriveUnits
from tensegrity_hw.virtual_bus import open_bus
from tensegrity_sim.emulated.rig import EmulatedRig, EmulationConfig, time_to_standstill

UNITS = DriveUnits(2048, 19.0, 0.01, 1.0)
REACTIONS: dict[str, float] = {}


def rig_config(**kw):
    drive_kw = kw.pop('drive_kw', {})
    return RigConfig(drives=(DriveConfig(1, UNITS, **drive_kw), DriveConfig(2, UNITS, **drive_kw)),
                     **kw)


@pytest.fixture
def channel(request):
    return f'{request.node.name[:40]}-{uuid.uuid4().hex[:8]}'


class Bench:
    """Emulator + rig on one virtual channel."""

    def __init__(self, channel, emu_kw=None, **rig_kw):
        self.emu = EmulatedRig(EmulationConfig(channel, **(emu_kw or {}))).start()
        self.bus = open_bus(interface='virtual', channel=channel)
        self.rig = Rig(self.bus, rig_config(**rig_kw))

    def close(self):
        try:
            self.rig.cleanup()
        finally:
            self.bus.shutdown()
            self.emu.close()

    def drive(self, v, duration):
        """Send a command every 5 ms for ``duration`` s (a controller at work)."""
        end = time.monotonic() + duration
        while time.monotonic() < end:
            self.rig.set_command(v)
            time.sleep(0.005)

    def reach(self, v, timeout=2.0):
        """Command ``v`` until the drives apply it (a starved machine takes longer than 7 ms)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.rig.set_command(v)
            if self.emu.demands() == pytest.approx(v, abs=UNITS.rad_s_per_unit):
                return
            time.sleep(0.005)

    def wait_trip(self, timeout=2.0, keep_commanding=None):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.rig.safety.trip is not None:
                return self.rig.safety.trip
            if keep_commanding is not None:
                self.rig.set_command(keep_commanding)
            time.sleep(0.002)
        raise AssertionError('no safety trip')


@pytest.fixture
def bench(channel):
    b = Bench(channel)
    yield b
    b.close()


@pytest.fixture
def active(bench):
    bench.rig.configure()
    bench.rig.activate()
    return bench


# --- configure ------------------------------------------------------------------------------

def test_configure_success_writes_the_profile_by_sdo(bench):
    bench.rig.configure()
    assert bench.rig.phase is Phase.CONFIGURED
    assert bench.rig.modes == [9, 9]
    for d in bench.emu.drives:
        assert d.read(0x6060) == 9 and d.read(0x6061) == 9
        assert d.read(0x1006) == 7000
        assert (d.read(0x60C2, 1), d.read(0x60C2, 2)) == (7, -3)
        assert d.read(0x1017) == 50
        assert d.read(0x1016, 1) == (127 << 16) | 100
        assert d.read(0x605A) == 6
        assert d.read(0x607F) == UNITS.velocity_to_drive(30.0)
        # RPDO1 = 0x6040 + 0x60FF, TPDO1 = 0x6041 + 0x6061, TPDO2 = 0x6064 + 0x606C
        assert [d.read(0x1600, s) for s in range(3)] == [2, 0x60400010, 0x60FF0020]
        assert [d.read(0x1A00, s) for s in range(3)] == [2, 0x60410010, 0x60610008]
        assert [d.read(0x1A01, s) for s in range(3)] == [2, 0x60640020, 0x606C0020]
        assert d.read(0x1400, 1) == 0x200 + d.id and d.read(0x1400, 2) == 1
        assert d.read(0x1800, 2) == 1 and d.read(0x1801, 2) == 1
        assert d.read(0x1802, 1) & (1 << 31)          # unused TPDO3 disabled
        assert d.nmt_state == 'PRE-OPERATIONAL'
    assert bench.emu.sensors.node.sdo[0x1017].raw == 50


def test_configure_falls_back_to_profile_velocity_without_csv(channel):
    b = Bench(channel, emu_kw={'supports_csv': False})
    try:
        b.rig.configure()
        assert b.rig.modes == [3, 3]
        assert b.emu.drives[0].read(0x6061) == 3
    finally:
        b.close()


def test_configure_fails_cleanly_naming_the_missing_node(channel):
    b = Bench(channel, emu_kw={'missing': (2,)}, boot_timeout=0.3)
    try:
        with pytest.raises(DeviceMissingError, match=r'drive 2 \(node 2\)') as info:
            b.rig.configure()
        assert info.value.node_ids == (2,)
        assert 'node 1' not in str(info.value)
        assert b.rig.phase is Phase.UNCONFIGURED and b.rig.network is None
    finally:
        b.close()


def test_configure_fails_naming_a_missing_sensor_board(channel):
    b = Bench(channel, emu_kw={'missing': (3,)}, boot_timeout=0.3)
    try:
        with pytest.raises(DeviceMissingError, match=r'sensor board \(node 3\)'):
            b.rig.configure()
    finally:
        b.close()


# --- activate / commands / joint states -----------------------------------------------------

def test_activate_success_enables_operation_with_zero_target(active):
    s = active.rig._last
    assert active.rig.phase is Phase.ACTIVE
    assert s.states == (State.OPERATION_ENABLED, State.OPERATION_ENABLED)
    assert s.fresh and s.trip is None
    assert all(d.nmt_state == 'OPERATIONAL' for d in active.emu.drives)
    assert active.emu.demands() == (0.0, 0.0)


def test_commands_reach_the_drives(active):
    active.drive((2.0, -1.5), 0.1)
    d1, d2 = active.emu.drives
    assert d1.received_targets[-1] == UNITS.velocity_to_drive(2.0)
    assert d2.received_targets[-1] == UNITS.velocity_to_drive(-1.5)
    assert active.emu.demands() == pytest.approx((2.0, -1.5), abs=UNITS.rad_s_per_unit)
    assert active.rig._last.command == (2.0, -1.5)


def test_joint_states_match_the_plant_truth(active):
    active.drive((1.5, -1.5), 0.15)
    active.drive((0.0, 0.0), 0.15)          # settle, so one cycle of latency does not matter
    s = active.rig._last
    x = active.emu.plant.true_state
    assert abs(x[2] - math.pi / 2) > math.radians(1.0)      # it did move
    # one encoder count plus one period of the (undamped, ideal-plant) end-effector motion
    assert s.theta == pytest.approx(x[2], abs=math.radians(0.5))
    # rho offsets come from the tension calibration at activate (nominal k, load-cell noise)
    assert s.rho == pytest.approx(tuple(x[:2]), abs=5e-4)
    assert s.tau == pytest.approx(tuple(active.emu.plant.true_tensions), abs=0.3)
    assert s.rho_dot == pytest.approx((0.0, 0.0), abs=1e-3)


def test_velocity_is_clamped_actuator_side(active):
    active.drive((1e3, -1e3), 0.05)
    lim = active.rig.cfg.limits.max_velocity
    assert active.emu.drives[0].received_targets[-1] == UNITS.velocity_to_drive(lim)
    assert active.emu.drives[1].received_targets[-1] == UNITS.velocity_to_drive(-lim)
    assert active.rig.safety.clamped > 0
    active.drive((0.0, 0.0), 0.2)


def test_watchdog_zeroes_a_command_that_is_not_refreshed(active):
    active.rig.set_command((2.0, 2.0))
    time.sleep(0.15)
    assert active.emu.demands() == (0.0, 0.0)
    assert active.rig._last.states == (State.OPERATION_ENABLED, State.OPERATION_ENABLED)
    assert active.rig.safety.trip is None and active.rig.safety.watchdog_zeroed > 0


def test_deactivate_success_stops_and_disables(active):
    active.drive((1.0, -1.0), 0.05)
    active.rig.deactivate()
    assert active.rig._last.states == (State.SWITCH_ON_DISABLED, State.SWITCH_ON_DISABLED)
    assert active.emu.demands() == (0.0, 0.0)
    active.rig.set_command((3.0, 3.0))               # ignored while inactive
    active.emu.wait_syncs(3)
    assert active.emu.demands() == (0.0, 0.0)


def test_deactivate_can_hold_in_quick_stop(channel):
    b = Bench(channel, deactivate_disable=False)
    try:
        b.rig.configure()
        b.rig.activate()
        b.rig.deactivate()
        assert b.rig._last.states == (State.QUICK_STOP_ACTIVE, State.QUICK_STOP_ACTIVE)
    finally:
        b.close()


def test_reactivate_success(active):
    active.rig.deactivate()
    active.rig.activate()
    assert active.rig._last.states == (State.OPERATION_ENABLED, State.OPERATION_ENABLED)
    active.drive((1.0, 1.0), 0.05)
    assert active.emu.demands() == pytest.approx((1.0, 1.0), abs=UNITS.rad_s_per_unit)


def test_cleanup_stops_the_nodes_and_allows_configure_again(active):
    active.rig.cleanup()
    assert all(d.nmt_state == 'STOPPED' for d in active.emu.drives)
    active.rig.configure()
    active.rig.activate()
    assert active.rig.phase is Phase.ACTIVE


def test_cycle_jitter_is_measured(active):
    time.sleep(0.5)
    summary = active.rig.stats.summary(0.007)
    print(f"\nSYNC period deviation: mean {summary['period_dev_mean_ms']:.3f} ms, "
          f"p99 {summary['period_dev_p99_ms']:.3f} ms, max {summary['period_dev_max_ms']:.3f} "
          f"ms over {summary['cycles']:.0f} cycles, overruns {summary['overruns']:.0f}")
    assert summary['cycles'] > 50
    periods = np.diff(active.emu.sync_times[-60:])
    assert np.median(periods) == pytest.approx(0.007, abs=0.001)


def test_the_cycle_reads_once_every_device_answered_and_at_the_window_when_one_is_silent(
        channel):
    """Each millisecond waited for answers already in is loop latency: read at once."""
    b = Bench(channel, rx_window=0.006)
    waited = []
    read = b.rig.read

    def timed(t, period):
        waited.append(time.monotonic() - t)
        return read(t, period)
    b.rig.read = timed
    try:
        b.rig.configure()
        b.rig.activate()
        waited.clear()
        b.drive((0.5, -0.5), 0.3)
        answered = list(waited)
        b.emu.sensors.go_silent()           # one device does not answer: the whole window
        time.sleep(0.03)                    # (the stale trip comes after 5 such cycles)
        silent = list(waited[len(answered) + 1:])
    finally:
        b.close()
    print(f'\nread after the SYNC: all answered median {1e3 * np.median(answered):.2f} ms; '
          f'sensor board silent min {1e3 * min(silent):.2f} ms (rx_window 6 ms)')
    assert len(answered) > 20 and np.median(answered) < 0.004
    assert silent and min(silent) >= 0.006


# --- faults ---------------------------------------------------------------------------------

def _inject_and_measure(bench, name, inject, reasons, moving=(1.0, -1.0)):
    bench.reach(moving)
    assert max(abs(v) for v in bench.emu.demands()) > 0.5, bench.rig.safety.trip
    t0 = time.monotonic()
    inject(bench.emu)
    trip = bench.wait_trip(keep_commanding=moving)
    dt = time_to_standstill(bench.emu, t0)
    REACTIONS[name] = dt
    print(f'\nREACTION {name}: {trip.reason.value} ({trip.detail}) after '
          f'{(trip.time - t0) * 1e3:.1f} ms, standstill after {dt * 1e3:.1f} ms')
    assert trip.reason in reasons, trip
    assert math.isfinite(dt)
    bench.emu.wait_syncs(3)
    assert bench.emu.demands() == (0.0, 0.0)
    return trip


def _silence_drive(emu):
    emu.drives[1].go_silent()


def _stop_heartbeat_only(emu):
    emu.drives[1].node.nmt.stop_heartbeat()


FAULTS = {
    'drive_fault_emcy': (lambda emu: emu.drives[0].inject_fault(0x2310),
                         {TripReason.EMCY, TripReason.DRIVE_FAULT}),
    'drive_silent': (_silence_drive, {TripReason.STALE_DRIVE, TripReason.HEARTBEAT_LOST}),
    'heartbeat_lost': (_stop_heartbeat_only, {TripReason.HEARTBEAT_LOST}),
    'bus_off': (lambda emu: emu.inject_error_frame(bus_off=True), {TripReason.BUS_OFF}),
    'error_passive': (lambda emu: emu.inject_error_frame(bus_off=False),
                      {TripReason.ERROR_PASSIVE}),
    'stale_sensor_counter': (lambda emu: setattr(emu.sensors, 'freeze_counter', True),
                             {TripReason.STALE_SENSOR}),
    'sensor_silent': (lambda emu: emu.sensors.go_silent(), {TripReason.STALE_SENSOR}),
    'wrong_length_sensor_frame': (lambda emu: setattr(emu.sensors, 'wrong_length', True),
                                  {TripReason.SENSOR_FRAME}),
    'sensor_status_bit': (lambda emu: setattr(emu.sensors, 'forces_status', 0x04),
                          {TripReason.SENSOR_STATUS}),
    'angle_out_of_range': (lambda emu: setattr(emu.sensors, 'theta_override',
                                               math.radians(170.0)),
                           {TripReason.ANGLE_RANGE}),
}


@pytest.mark.parametrize('name', list(FAULTS))
def test_fault_stops_the_rig(active, name):
    inject, reasons = FAULTS[name]
    trip = _inject_and_measure(active, name, inject, reasons)
    assert active.rig.diagnostics()[-1]['level'] == 2
    assert trip.reason.value in active.rig.diagnostics()[-1]['message']


def test_fault_on_one_drive_quick_stops_the_other(active):
    _inject_and_measure(active, 'drive_fault_other_axis',
                        lambda emu: emu.drives[0].inject_fault(0x2310),
                        {TripReason.EMCY, TripReason.DRIVE_FAULT})
    active.emu.wait_syncs(5)
    assert active.emu.drives[1].state is State.QUICK_STOP_ACTIVE
    assert active.emu.drives[0].state is State.FAULT
    diag = active.rig.diagnostics()[0]
    assert diag['values']['last_emcy_code'] == '0x2310'
    assert diag['values']['last_emcy_text'] == 'continuous over-current'


# The physics trips are tested with the stale-data trip off (stale_cycles is tested in FAULTS):
# on a starved VM the emulated sensor board can answer 5 SYNCs late and trip first (CI, once).
def test_slack_cable_trips_by_physics(channel):
    b = Bench(channel, limits=SafetyLimits(tau_slack=2.0, stale_cycles=1000))
    try:
        b.rig.configure()
        b.rig.activate()
        t0 = time.monotonic()
        trip = b.wait_trip(keep_commanding=(-3.0, -3.0))     # pay both cables out
        dt = time_to_standstill(b.emu, t0)
        print(f'\nREACTION slack: {trip.detail}, standstill {dt * 1e3:.0f} ms after start')
        assert trip.reason is TripReason.SLACK
        assert min(b.emu.plant.true_tensions) > 0.5            # stopped before fully slack
    finally:
        b.close()


def test_overload_trips_by_physics(channel):
    b = Bench(channel, limits=SafetyLimits(tau_overload=8.0, stale_cycles=1000))
    try:
        b.rig.configure()
        b.rig.activate()
        trip = b.wait_trip(keep_commanding=(3.0, 3.0))       # wind both cables in
        assert trip.reason is TripReason.OVERLOAD
        assert max(b.emu.plant.true_tensions) < 10.0
    finally:
        b.close()


def test_a_stalled_sync_gives_the_plant_no_extra_period_and_loses_none(active):
    """Physical time follows the SYNCs the PC sent, however long one took to handle.

    The emulated devices handle a SYNC in the PC's cycle thread (emulated/bus.py), so an
    emulator held up for 40 ms holds the PC up too: its next SYNC goes out late, and the
    plant must be stepped on to that SYNC's send time with the demands in force (free steps),
    neither gaining a period (the old emulator did, once per SYNC handled late: a suspect for
    the emulated-CAN identification's 7-18 % scale errors, issue 16) nor losing one. Three
    40 ms stalls: the plant's time must still advance with the SYNCs' send times (within the
    half period a fixed-step plant rounds to).
    """
    emu = active.emu
    period = emu.cfg.period
    active.drive((1.0, -1.0), 0.1)
    real_sync = emu.sensors.sync
    stalled = []

    def slow_sync(theta, tau):
        now = time.monotonic()
        if len(stalled) < 3 and (not stalled or now - stalled[-1] > 0.15):
            stalled.append(now)
            time.sleep(0.04)           # the PC's cycle thread waits meanwhile
        real_sync(theta, tau)

    with emu._lock:
        emu._finish_sync()       # the period of the last SYNC (housekeeping runs it later)
        plant0, sync0, syncs0 = emu.plant.t, emu.sync_times[-1], emu.syncs
        free0 = emu.free_steps
    emu.sensors.sync = slow_sync
    try:
        active.drive((1.0, -1.0), 0.6)
    finally:
        emu.sensors.sync = real_sync
    with emu._lock:
        emu._finish_sync()
        plant1, sync1, syncs1 = emu.plant.t, emu.sync_times[-1], emu.syncs
        lead = emu.physical_time - sync1
    # each stall left about five periods without a SYNC, stepped with the demands in force
    assert len(stalled) == 3 and emu.free_steps - free0 >= 3 * 4
    assert syncs1 - syncs0 > 60
    # the plant stood for the end of the period of each of the two SYNCs (within T / 2 of
    # it): its time advanced with theirs to within a period
    assert abs((plant1 - plant0) - (sync1 - sync0)) < period
    assert lead == pytest.approx(period, abs=0.5 * period)


def test_silent_pc_makes_the_drives_fault_by_their_heartbeat_consumer(active):
    active.drive((1.0, -1.0), 0.08)
    t0 = time.monotonic()
    active.rig.stop_cycle()          # the PC process hangs: no SYNC, no RPDO ...
    active.rig._hb_task.stop()       # ... and no heartbeat
    dt = time_to_standstill(active.emu, t0)
    REACTIONS['pc_silent'] = dt
    print(f'\nREACTION pc_silent: drives faulted, standstill {dt * 1e3:.0f} ms after the PC '
          f'stopped (consumer time 100 ms)')
    assert all(d.state is State.FAULT and d.fault_code == 0x8130 for d in active.emu.drives)
    assert active.emu.free_steps > 3       # the plant kept moving meanwhile
    active.rig._hb_task = None


# --- recovery -------------------------------------------------------------------------------

def test_trip_is_latched_until_recover(active):
    _inject_and_measure(active, 'stale_then_recover',
                        lambda emu: setattr(emu.sensors, 'freeze_counter', True),
                        {TripReason.STALE_SENSOR})
    active.emu.sensors.freeze_counter = False          # cause gone ...
    active.drive((2.0, 2.0), 0.1)
    assert active.emu.demands() == (0.0, 0.0)          # ... but no motion without recover
    assert active.rig.safety.trip is not None
    active.rig.recover()
    assert active.rig.safety.trip is None
    assert active.emu.demands() == (0.0, 0.0)          # recover starts at zero
    active.reach((1.0, 1.0))
    assert active.emu.demands() == pytest.approx((1.0, 1.0), abs=UNITS.rad_s_per_unit)


def test_recover_resets_a_drive_fault_with_the_bit7_edge(active):
    active.emu.drives[0].inject_fault(0x2310)
    active.wait_trip()
    active.emu.wait_syncs(3)
    active.rig.recover()
    d = active.emu.drives[0]
    assert d.state is State.OPERATION_ENABLED and d.fault_code == 0
    assert active.rig._last.states == (State.OPERATION_ENABLED, State.OPERATION_ENABLED)


def test_recover_refuses_while_the_fault_persists(active):
    active.emu.drives[0].inject_fault(0x4210, persistent=True)
    active.wait_trip()
    with pytest.raises(HwError, match='fault persists'):
        active.rig.recover()
    assert active.rig.safety.trip is not None
    active.emu.drives[0].clear_fault()
    active.rig.recover()
    assert active.rig._last.states == (State.OPERATION_ENABLED, State.OPERATION_ENABLED)


def test_halt_and_enable(active):
    active.drive((1.0, 1.0), 0.05)
    active.rig.halt()
    assert active.rig._last.states == (State.QUICK_STOP_ACTIVE, State.QUICK_STOP_ACTIVE)
    active.drive((1.0, 1.0), 0.05)
    assert active.emu.demands() == (0.0, 0.0)
    active.rig.enable()
    active.drive((1.0, 1.0), 0.05)
    assert active.emu.demands() == pytest.approx((1.0, 1.0), abs=UNITS.rad_s_per_unit)


def test_emergency_stop_quick_stops(active):
    active.drive((1.0, -1.0), 0.05)
    t0 = time.monotonic()
    active.rig.emergency_stop()
    assert math.isfinite(time_to_standstill(active.emu, t0))
    assert all(d.state is State.QUICK_STOP_ACTIVE for d in active.emu.drives)


def test_tare_zeroes_the_load_cells_only_when_unloaded(active):
    # tensioned (4.24 N each): a tare would zero the cells under load (issue 13), refused
    with pytest.raises(HwError, match='refused: rig is active'):
        active.rig.tare()
    active.rig.deactivate()
    with pytest.raises(HwError, match=r'cable 1 reads 4\.\d\d N, cable 2 reads'):
        active.rig.tare()
    assert active.rig.sensors._cells[0].offset == 0.0
    # the operator unloads the cables (5 cm of slack each; the plant steps on the
    # emulator's thread, so set it until it holds)
    plant = active.emu.plant
    target = [float(v) - 0.05 for v in plant.true_state[:2]]
    end = time.monotonic() + 3.0
    while max(abs(t) for t in active.rig._last.tau) > 0.5 and time.monotonic() < end:
        plant._s[0], plant._s[1] = target
        time.sleep(0.005)
    before = active.rig._last.tau
    offsets = active.rig.tare()
    assert offsets == pytest.approx(before, abs=0.2)        # the residual zero error
    active.emu.wait_syncs(3)
    assert active.rig._last.tau == pytest.approx((0.0, 0.0), abs=0.2)
