# SPDX-License-Identifier: Apache-2.0
"""Synthetic bags of this package's topics, written with rosbags (no ROS) for the tests."""

import json
import math

import numpy as np
from rosbags.typesys import get_typestore, Stores

from tensegrity_mpc.analysis.bag_io import BagWriter, NAMESPACE, RUN_INFO_TOPIC

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
DEG = math.pi / 180.0
SAMPLE = 0.007
T0_NS = 1_000_000_000_000   # sample clock at experiment start (ns)


def stamp(ns):
    return T['builtin_interfaces/msg/Time'](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(ns):
    return T['std_msgs/msg/Header'](stamp=stamp(ns), frame_id='')


def joint_state(ns, theta, tau):
    return T['sensor_msgs/msg/JointState'](
        header=header(ns), name=['theta', 'cable_1', 'cable_2'],
        position=np.array([theta, 0.001, 0.002]), velocity=np.zeros(3),
        effort=np.array([0.0, tau[0], tau[1]]))


def array(values):
    layout = T['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0)
    return T['std_msgs/msg/Float64MultiArray'](layout=layout,
                                               data=np.asarray(values, dtype=float))


def trajectory(start_ns, names, times, positions):
    pts = []
    for t, p in zip(times, positions, strict=True):
        ns = int(round(t * 1e9))
        pts.append(T['trajectory_msgs/msg/JointTrajectoryPoint'](
            positions=np.asarray(p, dtype=float), velocities=np.zeros(0),
            accelerations=np.zeros(0), effort=np.zeros(0),
            time_from_start=T['builtin_interfaces/msg/Duration'](sec=ns // 1_000_000_000,
                                                                 nanosec=ns % 1_000_000_000)))
    return T['trajectory_msgs/msg/JointTrajectory'](header=header(start_ns),
                                                    joint_names=list(names), points=pts)


def string(s):
    return T['std_msgs/msg/String'](data=s)


def ser(msg):
    return bytes(TS.serialize_cdr(msg, msg.__msgtype__))


def write_tracking_bag(path, n=400, err=0.01, move_s=1.0, stiffness_at=None, run_info=None,
                       close=True, flush_every=None):
    """Write a bag: theta ref 90 -> 45 deg linearly over move_s, measured = ref - err (rad).

    Returns (writer, expected) where expected holds the published counts and arrays.
    """
    w = BagWriter(path, custom_data={'tensegrity.run_info': json.dumps(run_info or {})})
    ns0 = 5_000_000_000   # log clock
    info = {'experiment': 'track_test', 'source': 'simulation', 'formulation': 'torque',
            'sample_time': SAMPLE, **(run_info or {})}
    w.write(RUN_INFO_TOPIC, ns0, ser(string(json.dumps(info))))
    times = np.linspace(0.0, move_s, 11)
    ref = trajectory(T0_NS, ['theta'], times, (90 - 45 * times / move_s)[:, None] * DEG)
    w.write(f'{NAMESPACE}/reference', ns0 + 1, ser(ref))
    w.write(f'{NAMESPACE}/mpc_controller/mode', ns0 + 2, ser(string('tracking')))
    counts = {}
    theta_ref = np.interp(np.arange(n) * SAMPLE, times, (90 - 45 * times / move_s) * DEG)

    def put(topic, ns, msg):
        w.write(topic, ns, ser(msg))
        counts[topic] = counts.get(topic, 0) + 1

    for k in range(n):
        s_ns = T0_NS + int(round(k * SAMPLE * 1e9))
        log_ns = ns0 + 1000 + int(round(k * SAMPLE * 1e9))
        tau = (8.0 + 0.001 * k, 6.0)
        put(f'{NAMESPACE}/joint_states', log_ns, joint_state(s_ns, theta_ref[k] - err, tau))
        put(f'{NAMESPACE}/plant_sim/ground_truth', log_ns + 10,
            joint_state(s_ns, theta_ref[k] - err / 2, tau))
        put(f'{NAMESPACE}/mpc_controller/step_info', log_ns + 500_000,
            array([s_ns * 1e-9, 1.0 + (k % 10), 0.5, 4, 0]))
        put(f'{NAMESPACE}/tension_setpoint', log_ns + 600_000, array([float(k), 6.0]))
        if stiffness_at is not None and k == stiffness_at:
            put(f'{NAMESPACE}/mpc_controller/mode', log_ns + 700_000, string('stiffness'))
        if flush_every and k % flush_every == 0:
            w.flush()
    expected = {'counts': counts, 'theta_ref': theta_ref, 'n': n}
    if close:
        w.close()
    return w, expected


def installed_type_hash(msgtype):
    """Return the RIHS01 hash rosidl computed when the message package was built, or None.

    ``share/<pkg>/msg/<Type>.json`` (rosidl_generator_type_description) is installed with every
    Jazzy message package, in the venv as on a ROS install.
    """
    import os
    from pathlib import Path
    import sys
    pkg, _, name = msgtype.split('/')
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    for prefix in [*prefixes, sys.prefix]:
        path = Path(prefix) / 'share' / pkg / 'msg' / f'{name}.json'
        if path.exists():
            doc = json.loads(path.read_text())
            return next(h['hash_string'] for h in doc['type_hashes'] if h['type_name'] == msgtype)
    return None


def mcap_records(path, unfinished=False):
    """All records of an MCAP file in file order, chunks expanded, CRCs validated by ``mcap``.

    ``unfinished``: the file may end early (a writer killed): return what is complete.

    Returns (records, chunks): the top-level and in-chunk records, and per chunk the chunk
    record with the records it holds.
    """
    from mcap.exceptions import EndOfFile
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk, StreamReader
    records, chunks = [], []
    with open(path, 'rb') as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=True,
                                    validate_crcs=True).records:
                records.append(rec)
                if isinstance(rec, Chunk):
                    inner = breakup_chunk(rec, validate_crc=True)
                    chunks.append((rec, inner))
                    records.extend(inner)
        except EndOfFile:
            if not unfinished:
                raise
    return records, chunks
