# SPDX-License-Identifier: Apache-2.0
"""The emulated CAN rig in one process: how soon the devices' answers to a SYNC are in.

What hw_interface with ``emulate_devices`` runs, without ROS: the PC side
(``tensegrity_hw.rig.Rig``: cycle thread, canopen network, notifier thread) and the emulated
drives, sensor board and plant (``tensegrity_sim.emulated.rig.EmulatedRig``) on one
``virtual`` channel, a constant velocity command, for ``--duration`` s per configuration. The
receive window is widened to 6 ms so that late answers are measured, not cut off; the rig
itself waits ``rx_window`` (2 ms) and counts an answer after it as stale (5 in a row trip it).

Per configuration: ``answer_ms``, SYNC sent -> the last of the six answer frames in at the PC
(the sample's arrival times); ``first_answer_ms``; the share of cycles whose answers came after
2 and 3 ms; ``cpu_per_cycle_ms``, the process's CPU time over the cycles (all threads).

Configurations, interleaved ``--rounds`` times in this process:

* ``shipped``: the PC's bus is ``tensegrity_hw.virtual_bus`` (a cheap copy per frame), the
  devices handle each frame in the sending thread (``tensegrity_sim.emulated.bus``);
* ``upstream_pc_bus``: the same with the PC side on python-can's ``VirtualBus`` (a deepcopy
  per frame it sends): the baseline of the bus change, run in the same process.

``python_loop_ms``: 10^6 additions in a Python loop, the machine's speed (a 3.6x slower VM
answered after 2 ms in 5-30 % of the cycles before this emulation was reworked).
"""

from __future__ import annotations

import sys
import time
from typing import Any
import uuid

from tensegrity_mpc.ros._threads import limit_blas_threads

limit_blas_threads()

import can  # noqa: E402
import numpy as np  # noqa: E402

from bench import common  # noqa: E402

NAME = 'emulated_rig'
WINDOW = 0.006          # s: wide, so that late answers are measured
CONFIGS = ('shipped', 'upstream_pc_bus')


def _python_loop_ms() -> float:
    t = time.perf_counter()
    s = 0
    for i in range(1_000_000):
        s += i
    return 1e3 * (time.perf_counter() - t)


def run_config(config: str, duration: float) -> dict[str, Any]:
    """Run the rig against its emulation for ``duration`` s; return the timing lists (s)."""
    from tensegrity_hw.drive import DriveConfig
    from tensegrity_hw.rig import Rig, RigConfig
    from tensegrity_hw.units import DriveUnits
    from tensegrity_hw.virtual_bus import open_bus
    from tensegrity_sim.emulated.rig import EmulatedRig, EmulationConfig
    channel = f'bench-{uuid.uuid4().hex[:8]}'
    units = DriveUnits(2048, 19.0, 0.01, 1.0)
    emu = EmulatedRig(EmulationConfig(channel)).start()
    bus = (open_bus(interface='virtual', channel=channel) if config == 'shipped'
           else can.Bus(interface='virtual', channel=channel))
    rig = Rig(bus, RigConfig(drives=(DriveConfig(1, units), DriveConfig(2, units)),
                             rx_window=WINDOW))
    last, first = [], []
    read = rig.read

    def timed_read(t, period):
        sample = read(t, period)
        ds = [d.sample() for d in rig.drives]
        sr = rig.sensors.poll()
        ts = ([x.status_time for x in ds] + [x.position_time for x in ds]
              + [sr.forces_time, sr.encoder_time])
        last.append(max(ts) - t)
        first.append(min(ts) - t)
        return sample
    rig.read = timed_read
    try:
        rig.configure()
        rig.activate()
        last.clear()
        first.clear()
        c0 = time.process_time()
        end = time.monotonic() + duration
        while time.monotonic() < end:
            rig.set_command((0.5, -0.5))
            time.sleep(0.005)
        cpu = time.process_time() - c0
        n = len(last)
        trip = rig.safety.trip
    finally:
        try:
            rig.cleanup()
        finally:
            bus.shutdown()
            emu.close()
    return {'last': last[:n], 'first': first[:n], 'cpu': cpu, 'cycles': n,
            'trip': None if trip is None else f'{trip.reason.value}: {trip.detail}'}


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(NAME, __doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=None,
                    help='seconds per configuration and round (default 5, quick 1)')
    ap.add_argument('--rounds', type=int, default=None, help='rounds (default 3, quick 1)')
    args = ap.parse_args(argv)
    duration = args.duration or (1.0 if args.quick else 5.0)
    rounds = args.rounds or (1 if args.quick else 3)
    load = common.LoadMonitor()
    loops = [_python_loop_ms() for _ in range(3)]
    acc: dict[str, dict[str, Any]] = {c: {'last': [], 'first': [], 'cpu': 0.0, 'cycles': 0,
                                          'trips': []} for c in CONFIGS}
    for r in range(rounds):
        for config in CONFIGS:
            print(f'  {config}, round {r + 1}/{rounds} ...', file=sys.stderr, flush=True)
            out = run_config(config, duration)
            a = acc[config]
            a['last'] += out['last']
            a['first'] += out['first']
            a['cpu'] += out['cpu']
            a['cycles'] += out['cycles']
            if out['trip']:
                a['trips'].append(out['trip'])
    results: dict[str, Any] = {'python_loop_ms': common.stats(np.array(loops) / 1e3),
                               'window_s': WINDOW, 'duration_s': duration, 'rounds': rounds}
    rows = []
    for config in CONFIGS:
        a = acc[config]
        last = np.asarray(a['last'])
        n = max(1, len(last))
        res = {'answer_ms': common.stats(last), 'first_answer_ms': common.stats(a['first']),
               'after_2ms_share': float(np.count_nonzero(last > 0.002) / n),
               'after_3ms_share': float(np.count_nonzero(last > 0.003) / n),
               'cpu_per_cycle_ms': 1e3 * a['cpu'] / n, 'cycles': a['cycles'],
               'trips': a['trips']}
        results[config] = res
        rows.append([config, a['cycles'], res['first_answer_ms']['p50'], res['answer_ms']['p50'],
                     res['answer_ms']['p99'], res['answer_ms']['max'],
                     f"{100 * res['after_2ms_share']:.1f} %",
                     f"{100 * res['after_3ms_share']:.1f} %", res['cpu_per_cycle_ms'],
                     len(a['trips'])])
    s, u = results['shipped']['answer_ms'], results['upstream_pc_bus']['answer_ms']
    results['ratio_upstream_over_shipped'] = {'answer_p50': common.ratio(u['p50'], s['p50']),
                                              'answer_p99': common.ratio(u['p99'], s['p99'])}
    ld = load.snapshot()
    results['load'] = ld
    path = common.write_result(NAME, results, args.out_dir, args, ld)
    common.print_table(
        f'Emulated CAN rig, SYNC -> answers at the PC (ms), {rounds} x {duration:g} s each',
        ['config', 'cycles', 'first p50', 'last p50', 'last p99', 'last max', '> 2 ms',
         '> 3 ms', 'cpu/cycle', 'trips'], rows)
    ratio = results['ratio_upstream_over_shipped']
    print(f'  ratio upstream_pc_bus / shipped: p50 {common.fmt(ratio["answer_p50"])}, p99 '
          f'{common.fmt(ratio["answer_p99"])}; Python loop of 10^6 additions '
          f'{common.fmt(results["python_loop_ms"]["p50"], 1)} ms (machine speed)')
    print(f'  {common.load_line(ld)}')
    print(f'  wrote {path}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
