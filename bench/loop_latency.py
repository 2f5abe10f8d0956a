# SPDX-License-Identifier: Apache-2.0
"""The ROS 2 graph on this machine: sensor-stamp -> motor-command latency, jitter, misses.

The simulated graph (``plant_sim``, ``mpc_controller``, ``tension_loop``; started with
``tensegrity_mpc.experiments.graph_runner.start_sim_graph``, the process launching the
experiment runner
uses) runs for ``--duration`` s (default 60) per configuration, tracking a reference that
swings theta 90 -> 45 -> 90 deg in 5 s quintics (``tracking_fast``, the QPs of track_5s).
Configurations: executor ``single`` (SingleThreadedExecutor) and ``events`` (EventsExecutor),
chosen through the nodes' ``TENSEGRITY_EXECUTOR`` variable (``tensegrity_mpc.ros.process``), each
without and with a CPU hog (a bounded busy loop pinned to the last core). ``--layouts``
``processes`` (default: one process per node, as deployed) and/or ``composed`` (the three
nodes in one process on one executor, ``tensegrity_mpc.nodes.composed``; labels ``*_composed``).

Every node runs with the loopback-only Fast DDS profile (``--transports``, default
``loopback``: ``config/fastdds_loopback.xml``; ``rmw``: rmw_fastrtps's own transports with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, what ran before issue 17) in a ``ROS_DOMAIN_ID``
of its own (a fresh one per configuration), so no traffic leaves loopback. The probe in this
process keeps rmw's LOCALHOST transports whatever the nodes use (a Fast DDS process loads its
profile once): like a ``ros2`` tool, it takes shared memory from ``rmw`` nodes and UDP from
``loopback`` ones; ``plant p99`` is the nodes' own figure.

Figures per configuration:

* ``latency_ms``: a probe node in this process receives ``joint_states`` and
  ``motor_velocity_command``; the latency of sample k is the ROS time the first command after
  it arrived minus the sample's stamp (its nominal time t0 + k Ts). It includes the plant
  timer's lateness, both DDS hops, MPC, tension loop and the probe's own receive delay.
* ``node_latency_ms``: what the nodes measure themselves over their window, start-up
  included (tension_loop: publish time minus stamp, column ``node p99``; plant_sim: publish ->
  first command and, column ``plant p99``, the sample's stamp -> first command at the plant,
  both steady clock), from their diagnostics.
* ``sample_period_ms`` / ``jitter_ms``: period between consecutive ``joint_states`` at the
  probe and its deviation from Ts; ``publish_delay_ms``: receive time minus stamp.
* ``deadline_misses``: samples with no command before the next sample (probe view), plus the
  nodes' counters over the window (tension_loop late set-points, plant_sim late ticks,
  dropped periods, watchdog trips; MPC steps longer than Ts from ``step_info``).
* ``mpc_step_ms`` / ``mpc_qp_ms``: the controller's own ``step_info`` over the window.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
import random
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any

from tensegrity_mpc.ros._threads import limit_blas_threads

limit_blas_threads()

import numpy as np  # noqa: E402

from bench import common  # noqa: E402

NAME = 'loop_latency'
EXECUTORS = ('single', 'events')
LAYOUTS = ('processes', 'composed')
TARGET_P99_MS = 3.0
# Fast DDS profiles of the nodes (tensegrity_mpc.ros.dds_profile; the rig profile needs a network)
TRANSPORTS = ('loopback', 'loopback_shm', 'rmw')
DEFAULT_TRANSPORT = 'loopback'
STARTUP_TIMEOUT = 30.0    # s from starting the processes to the first MPC step
_START_NICE = os.getpriority(os.PRIO_PROCESS, 0)    # the hog's, whatever the probe's is
_HOG = ('import time\n'
        'end = time.monotonic() + {seconds}\n'
        'x = 0\n'
        'while time.monotonic() < end:\n'
        '    x += 1\n')


def _domain_ids(n: int) -> list[int]:
    """Return n distinct domain ids, none equal to the caller's ROS_DOMAIN_ID.

    From ``TENSEGRITY_TEST_DOMAINS=LO-HI`` when set (a range of one's own on a shared
    machine, as the tests use), else 101-230.
    """
    own = os.environ.get('ROS_DOMAIN_ID')
    lo, hi = 101, 230
    spec = os.environ.get('TENSEGRITY_TEST_DOMAINS', '')     # LO-HI: a range of one's own
    if spec.count('-') == 1 and all(p.strip().isdigit() for p in spec.split('-')):
        lo, hi = (int(p) for p in spec.split('-'))
    pool = [d for d in range(lo, hi + 1) if str(d) != own]
    return random.SystemRandom().sample(pool, n)


def reference_msg(duration: float):
    """Return a JointTrajectory swinging theta 90 -> 45 -> 90 deg in 5 s quintics."""
    from tensegrity_mpc.experiments.definitions import DEG, quintic, REFERENCE_PERIOD
    from tensegrity_mpc.ros import messages as msgs
    leg = 5.0
    n_legs = int(math.ceil((duration + 20.0) / leg))
    times, pos, vel = [], [], []
    for i in range(n_legs):
        a, b = (90.0, 45.0) if i % 2 == 0 else (45.0, 90.0)
        t = np.arange(0.0, leg, REFERENCE_PERIOD)
        p, v = quintic(t, leg, a * DEG, b * DEG)
        times.append(t + i * leg)
        pos.append(p)
        vel.append(v)
    times = np.concatenate(times)
    pos = np.concatenate(pos)[:, None]
    vel = np.concatenate(vel)[:, None]
    return msgs.trajectory_msg(times, ['theta'], pos, vel, start=0.0)


class Probe:
    """An rclpy node in its own context, recording (receive ns, stamp ns) per topic."""

    def __init__(self, domain_id: int, executor: str = 'single') -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory

        from tensegrity_mpc.ros import qos
        from tensegrity_mpc.ros.names import (
            TOPIC_DIAGNOSTICS,
            TOPIC_JOINT_STATES,
            TOPIC_MOTOR_VELOCITY,
            TOPIC_REFERENCE,
            TOPIC_STEP_INFO,
        )

        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = Node('bench_probe', namespace='/tensegrity', context=self.ctx)
        self.clock = self.node.get_clock()
        self.lock = threading.Lock()
        self.js: list[tuple[int, int]] = []        # (rx ns, stamp ns)
        self.cmd: list[int] = []                   # rx ns
        self.info: list[tuple[float, ...]] = []    # step_info rows
        self.diag: dict[str, dict[str, str]] = {}  # latest values per status name
        self.recording = False
        self.info_seen = False
        node = self.node
        node.create_subscription(JointState, TOPIC_JOINT_STATES, self._on_js,
                                 qos.SENSOR_LOG_QOS)
        node.create_subscription(Float64MultiArray, TOPIC_MOTOR_VELOCITY, self._on_cmd,
                                 qos.COMMAND_LOG_QOS)
        node.create_subscription(Float64MultiArray, TOPIC_STEP_INFO, self._on_info,
                                 qos.INFO_QOS)
        node.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS, self._on_diag,
                                 qos.DIAGNOSTICS_QOS)
        self.ref_pub = node.create_publisher(JointTrajectory, TOPIC_REFERENCE,
                                             qos.LATCHED_QOS)
        if executor == 'events':
            from rclpy.experimental import EventsExecutor
            self.executor = EventsExecutor(context=self.ctx)
        else:
            self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(node)
        self._closing = False
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _now(self) -> int:
        return self.clock.now().nanoseconds

    def _on_js(self, msg) -> None:
        t = self._now()
        if self.recording:
            st = msg.header.stamp
            self.js.append((t, st.sec * 1_000_000_000 + st.nanosec))

    def _on_cmd(self, msg) -> None:
        t = self._now()
        if self.recording:
            self.cmd.append(t)

    def _on_info(self, msg) -> None:
        if self.recording:
            self.info.append(tuple(msg.data))
        else:
            self.info_seen = True

    def _on_diag(self, msg) -> None:
        with self.lock:
            for st in msg.status:
                self.diag[st.name] = {kv.key: kv.value for kv in st.values}

    def _spin(self) -> None:
        # spin_once in a loop: Jazzy's EventsExecutor.spin() does not return on shutdown
        try:
            while not self._closing and self.ctx.ok():
                self.executor.spin_once(timeout_sec=0.1)
        except Exception:  # noqa: BLE001 - context shut down while spinning
            pass

    def diag_value(self, prefix: str, key: str) -> float | None:
        """Return the latest numeric diagnostics value ``key`` of a status named prefix*."""
        with self.lock:
            for name, values in self.diag.items():
                if name.startswith(prefix) and key in values:
                    try:
                        return float(values[key])
                    except ValueError:
                        return None
        return None

    def close(self) -> None:
        """Stop spinning and shut the context down."""
        import rclpy
        self._closing = True
        self._thread.join(timeout=2.0)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        self._thread.join(timeout=2.0)


_COUNTERS = (('plant_sim', 'late_ticks'), ('plant_sim', 'dropped_periods'),
             ('plant_sim', 'watchdog_trips'), ('plant_sim', 'deadline_misses'),
             ('tension_loop', 'late_setpoints'), ('tension_loop', 'deadline_misses'),
             ('mpc_controller', 'deadline_misses'), ('mpc_controller', 'fallbacks'))
_NODE_LAT = (('tension_loop', 'latency_median_ms'), ('tension_loop', 'latency_p99_ms'),
             ('tension_loop', 'latency_max_ms'), ('plant_sim', 'latency_median_ms'),
             ('plant_sim', 'latency_p99_ms'), ('plant_sim', 'latency_max_ms'),
             ('plant_sim', 'stamp_latency_median_ms'), ('plant_sim', 'stamp_latency_p99_ms'),
             ('plant_sim', 'stamp_latency_max_ms'),
             ('mpc_controller', 'input_latency_median_ms'),
             ('mpc_controller', 'input_latency_p99_ms'),
             ('mpc_controller', 'setpoint_latency_median_ms'),
             ('mpc_controller', 'setpoint_latency_p99_ms'))


STAGES = ('plant: stamp -> publish', 'DDS -> mpc_controller', 'mpc_controller: rx -> set-point',
          'DDS + tension_loop -> command', 'DDS -> plant_sim')


def stages_ms(node: dict[str, float | None]) -> dict[str, float | None]:
    """Split the loop's median latency into its stages, from the nodes' own medians.

    Each node measures from the sample's stamp (plant_sim also from its publish): stamp ->
    plant publish, -> the controller's receive, -> its set-point out, -> the tension loop's
    command out, -> the command's arrival at the plant. A stage is the difference of two
    medians (not the median of the differences: a breakdown, not a distribution); None where
    a node did not report (the velocity formulation has no tension-loop stage).
    """
    def get(key):
        v = node.get(key)
        return None if v is None else float(v)

    at_plant = get('plant_sim.stamp_latency_median_ms')
    pub_to_plant = get('plant_sim.latency_median_ms')
    published = (None if at_plant is None or pub_to_plant is None
                 else at_plant - pub_to_plant)
    points = [0.0, published, get('mpc_controller.input_latency_median_ms'),
              get('mpc_controller.setpoint_latency_median_ms'),
              get('tension_loop.latency_median_ms'), at_plant]
    out: dict[str, float | None] = {}
    for i, name in enumerate(STAGES):
        a, b = points[i], points[i + 1]
        out[name] = None if a is None or b is None else round(b - a, 3)
    return out


def _analyse(probe: Probe, ts: float) -> dict[str, Any]:
    js = np.array(probe.js, dtype=np.int64).reshape(-1, 2)
    cmd = np.array(probe.cmd, dtype=np.int64)
    out: dict[str, Any] = {'samples': int(len(js)), 'commands': int(len(cmd))}
    if len(js) < 3:
        return out
    rx, stamp = js[:, 0], js[:, 1]
    # First command received after each sample and before the next one.
    idx = np.searchsorted(cmd, rx, side='right')
    lat, missed = [], 0
    for k in range(len(js) - 1):
        i = idx[k]
        if i < len(cmd) and cmd[i] < rx[k + 1]:
            lat.append((cmd[i] - stamp[k]) * 1e-9)
        else:
            missed += 1
    out['latency_ms'] = common.stats(lat)
    out['latency_over_target'] = int(np.count_nonzero(np.asarray(lat) > TARGET_P99_MS * 1e-3))
    period = np.diff(rx) * 1e-9
    out['sample_period_ms'] = common.stats(period)
    out['jitter_ms'] = common.stats(np.abs(period - ts))
    out['publish_delay_ms'] = common.stats((rx - stamp) * 1e-9)
    # A sample received before its own stamp: plant_sim's stamps ran ahead of the clock (it
    # steps once per tick even when a tick comes early, as after a burst of queued timer
    # events); its latencies are then too small by up to a period and the run is not valid.
    out['samples_before_stamp'] = int(np.count_nonzero(rx < stamp))
    stamp_gaps = np.diff(stamp) * 1e-9
    out['samples_lost'] = int(np.sum(np.maximum(0, np.round(stamp_gaps / ts) - 1)))
    out['probe_missed_commands'] = int(missed)
    info = np.array(probe.info, dtype=float).reshape(-1, 5) if probe.info else np.zeros((0, 5))
    out['mpc_step_ms'] = common.stats(info[:, 1], scale=1.0)
    out['mpc_qp_ms'] = common.stats(info[:, 2], scale=1.0)
    out['mpc_steps_over_ts'] = int(np.count_nonzero(info[:, 1] > ts * 1e3))
    out['mpc_fallback_steps'] = int(np.count_nonzero(info[:, 4] != 0))
    return out


def _set_probe_nice(nice: int) -> None:
    # every thread of this process (the probe spins in one of its own)
    for tid in os.listdir('/proc/self/task'):
        os.setpriority(os.PRIO_PROCESS, int(tid), nice)


def _own_cpu() -> float:
    t = os.times()
    return t.user + t.system


def config_label(executor: str, hog: bool, composed: bool = False, nice: int = 0,
                 cpus: str = '', rt: int = 0, probe: str = 'single',
                 transport: str = DEFAULT_TRANSPORT, ahead: bool | None = None) -> str:
    """Return the name of a configuration in the results (``events_composed_nice_hog``)."""
    pin = '' if cpus in ('', 'off') else '_split' if cpus == 'split' else '_pinned'
    dds = '' if transport == DEFAULT_TRANSPORT else f'_dds-{transport}'
    pre = '' if ahead is None else f'_ahead-{"on" if ahead else "off"}'
    return (f'{executor}{"_composed" if composed else ""}{"_nice" if nice else ""}'
            f'{"_rt" if rt else ""}{pin}{"_probe-events" if probe == "events" else ""}'
            f'{dds}{pre}{"_hog" if hog else ""}')


def _ahead_params(wdir: Path, ahead: bool | None) -> list[str] | None:
    """Return the shipped config with mpc_controller.prepare_ahead set (None: as shipped)."""
    if ahead is None:
        return None
    from tensegrity_mpc.config import config_dir
    wdir.mkdir(parents=True, exist_ok=True)
    over = wdir / 'prepare_ahead.yaml'
    over.write_text('/**/mpc_controller:\n  ros__parameters:\n'
                    f'    prepare_ahead: {"true" if ahead else "false"}\n')
    return [str(f) for f in sorted(config_dir().glob('*.yaml')) if f.name != 'hw.yaml'] + [
        str(over)]


def _set_probe_rt(priority: int) -> None:
    # SCHED_FIFO for every thread of this process (0: back to SCHED_OTHER)
    policy = os.SCHED_FIFO if priority else os.SCHED_OTHER
    for tid in os.listdir('/proc/self/task'):
        try:
            os.sched_setscheduler(int(tid), policy, os.sched_param(priority))
        except OSError as exc:
            print(f'probe scheduling unchanged: {exc}', file=sys.stderr)
            return


def run_config(executor: str, hog: bool, duration: float, domain_id: int,
               work: Path, composed: bool = False, nice: int = 0, cpus: str = '',
               rt: int = 0, probe_executor: str = 'single',
               transport: str = DEFAULT_TRANSPORT, ahead: bool | None = None) -> dict[str, Any]:
    """Start the graph, warm up, measure ``duration`` s, stop; return the figures."""
    from tensegrity_mpc.config import load_params, mechanism_from_params
    from tensegrity_mpc.experiments.graph_runner import Graph, start_sim_graph

    _, _, ts = mechanism_from_params(load_params('mpc_controller'))
    label = config_label(executor, hog, composed, nice, cpus, rt, probe_executor, transport,
                         ahead)
    wdir = work / label
    hog_proc = None
    probe = None
    env_extra = {'TENSEGRITY_EXECUTOR': executor}
    if nice:
        env_extra['TENSEGRITY_NICE'] = str(nice)
    # rt 0: SCHED_OTHER explicitly (the nodes' default is SCHED_FIFO 50 since issue 18)
    env_extra['TENSEGRITY_RT_PRIORITY'] = str(rt) if rt else 'off'
    env_extra['TENSEGRITY_CPUS'] = cpus
    env_extra['TENSEGRITY_DDS_PROFILE'] = transport
    graph = Graph(wdir, domain_id=domain_id, env_extra=env_extra)
    # loopback only: rmw's LOCALHOST range, or a shipped loopback profile (dds_profile)
    assert (graph.env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST' if transport == 'rmw'
            else graph.env['FASTRTPS_DEFAULT_PROFILES_FILE'].endswith(f'fastdds_{transport}.xml'))
    out: dict[str, Any] = {'executor': executor, 'cpu_hog': hog, 'composed': composed,
                           'nice': nice, 'cpus': cpus, 'rt_priority': rt,
                           'probe_executor': probe_executor, 'dds_transport': transport,
                           'prepare_ahead': ahead,
                           'duration_s': duration, 'ros_domain_id': domain_id}
    t_start = time.monotonic()
    try:
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        start_sim_graph(graph, wdir, _ahead_params(wdir, ahead), mode='tracking_fast',
                        initial_theta=math.pi / 2, composed=composed)
        probe = Probe(domain_id, probe_executor)
        deadline = time.monotonic() + STARTUP_TIMEOUT
        while not probe.info_seen:
            graph.check_alive()
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f'no mpc_controller/step_info within {STARTUP_TIMEOUT:g} s of starting the '
                    f'graph (executor {executor!r}); node logs: '
                    + '; '.join(f'{n}: {p.output()[-300:].strip()!r}'
                                for n, p in graph.procs.items()))
            time.sleep(0.05)
        out['startup_s'] = round(time.monotonic() - t_start, 2)
        probe.ref_pub.publish(reference_msg(duration))
        if hog:
            cpu = max(os.sched_getaffinity(0))
            hog_proc = subprocess.Popen(
                [sys.executable, '-c', _HOG.format(seconds=duration + 15.0)],
                # a plain process whatever this one's scheduling is (a SCHED_FIFO busy loop
                # would take its core from everyone)
                preexec_fn=lambda: (os.sched_setaffinity(0, {cpu}),
                                    os.sched_setscheduler(0, os.SCHED_OTHER,
                                                          os.sched_param(0)),
                                    os.setpriority(os.PRIO_PROCESS, 0, _START_NICE)))
            out['cpu_hog_core'] = cpu
        time.sleep(1.5)                     # reference in force, hog running
        graph.check_alive()
        before = {f'{n}.{k}': probe.diag_value(n, k) for n, k in _COUNTERS}
        pids = [pr.pid for pr in graph.procs.values()]
        load = common.LoadMonitor(pids + ([hog_proc.pid] if hog_proc is not None else []))
        graph_cpu0 = sum(common.proc_cpu_seconds(p) for p in pids) + _own_cpu()
        hog_cpu0 = common.proc_cpu_seconds(hog_proc.pid) if hog_proc is not None else 0.0
        probe.recording = True
        t_end = time.monotonic() + duration
        while time.monotonic() < t_end:
            time.sleep(min(0.5, max(0.0, t_end - time.monotonic())))
            graph.check_alive()
        probe.recording = False
        ld = load.snapshot()
        # What the graph (three nodes + this probe) and the hog used of the machine.
        machine = (os.cpu_count() or 1) * max(ld['wall_s'], 1e-9)
        graph_cpu = sum(common.proc_cpu_seconds(p) for p in pids) + _own_cpu() - graph_cpu0
        ld['graph_and_probe_cpu_share'] = round(graph_cpu / machine, 3)
        if hog_proc is not None:
            ld['cpu_hog_share'] = round(
                (common.proc_cpu_seconds(hog_proc.pid) - hog_cpu0) / machine, 3)
        time.sleep(1.1)                     # one more diagnostics period
        after = {f'{n}.{k}': probe.diag_value(n, k) for n, k in _COUNTERS}
        out.update(_analyse(probe, ts))
        out['node_counters'] = {k: (None if after[k] is None or before[k] is None
                                    else after[k] - before[k]) for k in after}
        out['node_latency_ms'] = {f'{n}.{k}': probe.diag_value(n, k) for n, k in _NODE_LAT}
        out['stages_ms'] = stages_ms(out['node_latency_ms'])
        nc = out['node_counters']
        out['deadline_misses'] = int(out.get('probe_missed_commands', 0))
        out['late_setpoints'] = nc.get('tension_loop.late_setpoints')
        out['load'] = ld
    finally:
        if hog_proc is not None and hog_proc.poll() is None:
            hog_proc.terminate()
            try:
                hog_proc.wait(5.0)
            except subprocess.TimeoutExpired:
                hog_proc.kill()
        if probe is not None:
            probe.close()
        codes = graph.stop()
        out['exit_codes'] = codes
    out['wall_s'] = round(time.monotonic() - t_start, 1)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(NAME, __doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=None,
                    help='measured seconds per configuration (default 60, quick 5)')
    ap.add_argument('--executors', nargs='+', choices=EXECUTORS, default=list(EXECUTORS))
    ap.add_argument('--hog', choices=('both', 'off', 'on'), default='both',
                    help='run without and/or with the CPU hog (default both)')
    ap.add_argument('--layouts', nargs='+', choices=LAYOUTS, default=['processes'],
                    help='one process per node (default) and/or all three in one process')
    ap.add_argument('--nice', type=int, nargs='+', default=[0], metavar='N',
                    help='also run with the nodes (TENSEGRITY_NICE) and this probe at nice N '
                         '(e.g. 0 -10; needs privileges; default 0 only)')
    ap.add_argument('--cpus', nargs='+', default=[''], metavar='SPEC',
                    help="also run with the nodes' TENSEGRITY_CPUS=SPEC (e.g. '' split; "
                         "'' = unpinned, the default)")
    ap.add_argument('--rt', type=int, nargs='+', default=[0], metavar='PRIO',
                    help='also run with the nodes (TENSEGRITY_RT_PRIORITY) and this probe at '
                         'SCHED_FIFO PRIO (e.g. 0 10; needs privileges; default 0 = off)')
    ap.add_argument('--probe-executor', nargs='+', choices=EXECUTORS, default=['single'],
                    help="the probe's executor (default single; events: cheaper dispatch, "
                         'less of the probe in the latency)')
    ap.add_argument('--transports', nargs='+', choices=TRANSPORTS, default=[DEFAULT_TRANSPORT],
                    help="the nodes' Fast DDS profile (TENSEGRITY_DDS_PROFILE; default "
                         f"{DEFAULT_TRANSPORT}; 'rmw loopback' A/Bs the rmw's own LOCALHOST "
                         'transports against the shipped profile; labels *_dds-NAME)')
    ap.add_argument('--prepare-ahead', nargs='+', choices=('on', 'off'), default=None,
                    help='also run with mpc_controller.prepare_ahead on and/or off (default: '
                         'as shipped; labels *_ahead-on/off)')
    ap.add_argument('--keep-logs', type=Path, default=None,
                    help='keep the node logs in this directory (default: a temp dir)')
    args = ap.parse_args(argv)
    duration = args.duration or (5.0 if args.quick else 60.0)
    hogs = {'both': (False, True), 'off': (False,), 'on': (True,)}[args.hog]
    aheads = [None] if args.prepare_ahead is None else [a == 'on' for a in args.prepare_ahead]
    configs = [(e, h, lay == 'composed', n, c, r, pe, tr, a) for h in hogs for n in args.nice
               for r in args.rt for c in args.cpus for pe in args.probe_executor
               for lay in args.layouts for e in args.executors for tr in args.transports
               for a in aheads
               # Real-time priority is measured on the default executor only: the single
               # executor is the baseline, and every combination would double make bench.
               if not (r and e == 'single' and len(args.executors) > 1)]
    domains = _domain_ids(len(configs))
    results: dict[str, Any] = {'sample_time_ms': 7.0, 'target_latency_p99_ms': TARGET_P99_MS,
                               'reference': 'theta 90 -> 45 -> 90 deg, 5 s quintics, '
                                            'tracking_fast', 'configs': {}}
    tmp = None
    if args.keep_logs is None:
        tmp = tempfile.TemporaryDirectory(prefix='bench_loop_')
        work = Path(tmp.name)
    else:
        work = args.keep_logs
    overall = common.LoadMonitor()
    try:
        for (ex, hog, comp, nice, cpus, rt, pe, tr, ah), dom in zip(configs, domains,
                                                                    strict=True):
            label = config_label(ex, hog, comp, nice, cpus, rt, pe, tr, ah)
            print(f'  {label}: {duration:g} s in ROS_DOMAIN_ID {dom} ...', file=sys.stderr,
                  flush=True)
            # The probe's receive time is part of the latency: it runs at the nodes' nice
            # value (and back at the caller's afterwards).
            own_nice = os.getpriority(os.PRIO_PROCESS, 0)
            try:
                if nice:
                    _set_probe_nice(nice)
                if rt:
                    _set_probe_rt(rt)
                # Same user, same privileges: if the probe got SCHED_FIFO, so did the nodes.
                rt_applied = bool(rt) and os.sched_getscheduler(0) == os.SCHED_FIFO
                results['configs'][label] = run_config(ex, hog, duration, dom, work, comp,
                                                       nice, cpus, rt, pe, tr, ah)
                results['configs'][label]['rt_applied'] = rt_applied
            except Exception as exc:  # noqa: BLE001 - report and go on with the next
                results['configs'][label] = {'executor': ex, 'cpu_hog': hog, 'composed': comp,
                                             'nice': nice,
                                             'error': f'{type(exc).__name__}: {exc}'}
            finally:
                if nice:
                    _set_probe_nice(own_nice)
                if rt:
                    _set_probe_rt(0)
    finally:
        if tmp is not None:
            tmp.cleanup()
    ld = overall.snapshot()
    results['load'] = ld
    base = results['configs'].get('single', {}).get('latency_ms', {}).get('p99')
    for r in results['configs'].values():
        lat = r.get('latency_ms', {}).get('p99')
        r['latency_p99_ratio_vs_single'] = common.ratio(lat, base)
        r['target_met'] = (lat is not None and lat <= TARGET_P99_MS
                           and r.get('deadline_misses', 1) == 0
                           and r.get('samples_before_stamp', 0) == 0)
    path = common.write_result(NAME, results, args.out_dir, args, ld)
    rows = []
    for label, r in results['configs'].items():
        if 'error' in r:
            rows.append([label, 'error: ' + r['error'][:90]] + [''] * 12)
            continue
        lat = r.get('latency_ms', {})
        nl = r.get('node_latency_ms', {})
        rows.append([label, r.get('samples'), lat.get('p50'), lat.get('p99'), lat.get('max'),
                     nl.get('tension_loop.latency_p99_ms'),
                     nl.get('plant_sim.stamp_latency_p99_ms'), r['jitter_ms'].get('p99'),
                     r['jitter_ms'].get('max'), r.get('deadline_misses'),
                     r.get('late_setpoints'), r['mpc_step_ms'].get('p99'),
                     r.get('latency_p99_ratio_vs_single'),
                     r['load'].get('others_cpu_share')])
    bad = [label for label, r in results['configs'].items()
           if r.get('samples_before_stamp', 0) > 0.01 * max(r.get('samples', 1), 1)]
    common.print_table(
        f'Sensor stamp -> motor command over DDS ({duration:g} s per config, Ts 7 ms, '
        f'target p99 <= {TARGET_P99_MS:g} ms, no misses)',
        ['config', 'samples', 'lat p50', 'lat p99', 'lat max', 'node p99', 'plant p99',
         'jitter p99',
         'jitter max', 'misses', 'late sp', 'mpc p99', 'p99/single', 'others cpu'], rows)
    stage_rows = [[label] + [r.get('stages_ms', {}).get(st) for st in STAGES]
                  for label, r in results['configs'].items() if 'error' not in r]
    common.print_table("Where the median goes (ms; differences of the nodes' own medians, "
                       'stamp -> command at the plant)', ['config', *STAGES], stage_rows)
    print('  ' + common.load_line(ld))
    if bad:
        print(f'  NOT VALID: {", ".join(bad)}: over 1 % of the samples arrived before their '
              'stamp (plant_sim stamps ahead of the clock, latencies too small)')
    print(f'  wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
