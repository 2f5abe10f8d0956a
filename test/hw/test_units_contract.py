# SPDX-License-Identifier: Apache-2.0
"""``motor_velocity_command`` is the pulley shaft's angular velocity (rad/s), end to end.

One definition (doc/ARCHITECTURE.md topic table): ``alpha_dot``, the angular velocity of the
pulley the cable winds on, ``rho_dot = R alpha_dot``; positive winds the cable in. The gear
(hw.yaml ``units.gear_ratio`` motor revolutions per pulley revolution) belongs to the drive
and appears only in the hardware conversion. Checked here through the hardware path: a
command on the topic -> hw_interface -> RPDO1 -> the emulated drive's target velocity 0x60FF
in drive units (motor rev/min per ``velocity_unit_rpm``) -> the plant's cable speed, against
the conversion written out by hand, and the same command through plant_sim's Plant.
"""

import math
import time
import uuid

from graph_probe import SpinThread
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from tensegrity_hw.hw_interface import default_params, HwInterface
from tensegrity_mpc.config import config_file, load_params
from tensegrity_mpc.model import MechanismParams
from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros import qos
from tensegrity_mpc.ros.names import TOPIC_MOTOR_VELOCITY
from tensegrity_sim.plant import Plant, PlantConfig

COMMAND = (0.5, 0.3)          # pulley rad/s: winds both cables in, slowly (a few mm)


def _drive_units_by_hand(omega, gear, rpm_per_unit, direction):
    # pulley rad/s -> pulley rev/min -> motor rev/min (x gear) -> drive velocity units
    return round(direction * omega * 60.0 / (2.0 * math.pi) * gear / rpm_per_unit)


@pytest.mark.parametrize('rpm_per_unit', [1.0, 0.001])
def test_a_command_gives_the_drive_target_and_cable_speed_of_the_pulley_shaft(rpm_per_unit):
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = HwInterface(context=ctx, parameter_overrides=[
        Parameter('channel', value=f'units-{uuid.uuid4().hex[:8]}'),
        Parameter('units.velocity_unit_rpm', value=rpm_per_unit),
        # units, not the stale-data trip: a fresh-clone suite on a starved VM tripped it
        # (the emulated sensor board's thread 35 ms late) and the drives read 0 (as test_hw_node)
        Parameter('safety.stale_cycles', value=1000)])
    probe = rclpy.create_node('units_probe', context=ctx)
    pub = probe.create_publisher(Float64MultiArray, TOPIC_MOTOR_VELOCITY, qos.COMMAND_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(probe)
    spinner = SpinThread(ex)
    try:
        assert node.trigger_configure().name == 'SUCCESS'
        assert node.trigger_activate().name == 'SUCCESS'
        end = time.monotonic() + 0.25
        targets, rho_dot, reported = [], [], []
        while time.monotonic() < end:
            pub.publish(msgs.array_msg(list(COMMAND)))
            time.sleep(0.005)
            targets.append([d.read(0x60FF) for d in node._emu.drives])
            rho_dot.append(node._emu.plant.true_state[3:5])
            # read while commanding: once the commands stop, the command watchdog ramps
            # the drives down within 35 ms, and on a slow VM the lines below take longer
            reported.append(node._rig._last.rho_dot)
        params = default_params()
        R = params['mechanism']['R']
        gear = params['units']['gear_ratio']
        direction = params['drives']['direction']
        want = [_drive_units_by_hand(w, gear, rpm_per_unit, s)
                for w, s in zip(COMMAND, direction, strict=True)]
        assert targets[-1] == want            # e.g. 0.5 rad/s at 19:1 -> 90.7 motor rpm
        # the cable follows at R alpha_dot (drive loop settled; the last 50 ms)
        speed = np.mean(rho_dot[-8:], axis=0)
        assert speed == pytest.approx([R * w for w in COMMAND], rel=0.05)
        # what the rig reports back on joint_states (drive velocity actual -> m/s)
        assert np.mean(reported[-8:], axis=0) == pytest.approx([R * w for w in COMMAND],
                                                              rel=0.05)
    finally:
        spinner.stop()
        node.destroy_node()
        probe.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_plant_sim_reads_the_same_command_as_pulley_rad_s():
    # plant_sim hands the topic's values to Plant.step: the cable speed is R alpha_dot too
    params = load_params('plant_sim', [config_file('mechanism.yaml'),
                                       config_file('plant.yaml')])
    mech = MechanismParams.from_dict(params['mechanism'])
    plant = Plant(mech, PlantConfig.from_params(params, profile='ideal'), seed=0)
    th = math.pi / 2
    plant.reset_equilibrium(th, np.array([6.0 * math.cos(th / 2), 6.0 * math.sin(th / 2)]))
    for _ in range(10):
        plant.step(np.array(COMMAND))
    assert plant.true_state[3:5] == pytest.approx([mech.R * w for w in COMMAND], rel=0.05)


def test_every_description_of_the_command_names_the_pulley_shaft():
    # Before: "rad/s (motor shaft)" in doc/ARCHITECTURE.md and config/mpc.yaml, the pulley
    # in doc/plant.md and the code, a 19:1 gear between them: read literally, 19x apart.
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    texts = {p: p.read_text() for pat in ('doc/*.md', 'config/*.yaml', 'README.md')
             for p in root.glob(pat)}
    for p, text in texts.items():
        assert 'motor shaft)' not in text, p
    row = next(line for line in texts[root / 'doc' / 'ARCHITECTURE.md'].splitlines()
               if line.startswith('| `motor_velocity_command`'))
    assert 'pulley shaft' in row and 'R alpha_dot' in row, row
    mpc = texts[root / 'config' / 'mpc.yaml']
    line = next(x for x in mpc.splitlines() if 'max_motor_velocity' in x)
    assert 'pulley' in line, line
