# SPDX-License-Identifier: Apache-2.0
"""``tensegrity-bringup``: start the rig (simulated or real) and the controller as processes.

The console-script twin of ``launch/tensegrity_sim_launch.py`` for machines without ``ros2
launch``: each node its own process (or ``--composed``: three in one), stopped together on
Ctrl-C. Options and what they do: doc/ros.md, "tensegrity-bringup".
"""

from __future__ import annotations

import argparse
from pathlib import Path
import signal
import sys
import tempfile
import threading
import time

from tensegrity_mpc.ros._threads import limit_blas_threads


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='tensegrity-bringup', description=__doc__.split('\n')[0])
    rig = ap.add_mutually_exclusive_group(required=True)
    rig.add_argument('--sim', action='store_true', help='simulated rig (plant_sim)')
    rig.add_argument('--hw-emulated', action='store_true',
                     help='hw_interface against emulated CANopen drives + sensor board')
    rig.add_argument('--hw', action='store_true', help='real rig (hw_interface, socketcan)')
    ap.add_argument('--channel', default=None,
                    help='CAN channel (--hw: default can0; --hw-emulated: default a fresh '
                         'virtual channel hw_<hex>, one per graph)')
    ap.add_argument('--can-interface', default='socketcan',
                    help='python-can interface of the real rig (--hw)')
    ap.add_argument('--no-autostart', action='store_true',
                    help='--hw: leave hw_interface unconfigured (drive it through its '
                         'lifecycle services)')
    ap.add_argument('--composed', action='store_true',
                    help='--sim: run plant_sim, mpc_controller and tension_loop in one process '
                         'on one executor')
    ap.add_argument('--record', action='store_true',
                    help='also start the recorder (bag under --bag, default '
                         'bags/<timestamp>)')
    ap.add_argument('--bag', type=Path, default=None, help='bag directory for --record')
    ap.add_argument('--params-file', action='append', default=None, metavar='YAML',
                    help='ROS 2 parameter file(s) replacing the shipped config (repeatable)')
    ap.add_argument('--seed', type=int, default=0, help='plant seed (--sim, --hw-emulated)')
    ap.add_argument('--plant-profile', choices=('realistic', 'ideal'), default='realistic')
    ap.add_argument('--formulation', choices=('torque', 'velocity'), default=None)
    ap.add_argument('--mode', default=None, help='start mode of the MPC (default: config)')
    ap.add_argument('--log-dir', type=Path, default=None,
                    help='write one log per node here instead of to the terminal')
    ap.add_argument('--domain-id', type=int, default=None,
                    help='ROS_DOMAIN_ID (default: the environment, else random)')
    ap.add_argument('--rt-priority', type=int, default=None, metavar='N',
                    help='SCHED_FIFO priority of the control-path nodes (1-99, 0 = off; '
                         'default: TENSEGRITY_RT_PRIORITY of the environment, else 50; '
                         'refused without privileges, the nodes then say so and run on)')
    ap.add_argument('--cpus', default=None, metavar='SPEC',
                    help="CPU affinity of the nodes: 'split' (the MPC on a core of its own, "
                         "the rest on the others), a CPU list, or 'node=CPUS;...' (default: "
                         'TENSEGRITY_CPUS of the environment, else unpinned)')
    return ap


def node_env(args: argparse.Namespace) -> dict[str, str]:
    """Return the environment variables the scheduling flags set for the nodes."""
    from tensegrity_mpc.ros.process import affinity_for
    env = {}
    if args.rt_priority is not None:
        if not 0 <= args.rt_priority <= 99:
            raise ValueError(f'--rt-priority must be 0-99, got {args.rt_priority}')
        env['TENSEGRITY_RT_PRIORITY'] = str(args.rt_priority) if args.rt_priority else 'off'
    if args.cpus is not None:
        affinity_for(args.cpus, ['mpc_controller'], range(1024))   # malformed -> ValueError
        env['TENSEGRITY_CPUS'] = args.cpus
    return env


def main(argv: list[str] | None = None) -> int:
    """Start the graph and wait for Ctrl-C / SIGTERM; return the exit code."""
    limit_blas_threads()
    ap = _parser()
    args = ap.parse_args(argv)
    if args.composed and not args.sim:
        ap.error('--composed needs --sim')
    try:
        env_extra = node_env(args)
    except ValueError as exc:
        ap.error(str(exc))
    from tensegrity_mpc.config import load_params
    from tensegrity_mpc.experiments import graph_runner as gr
    from tensegrity_mpc.model import ConfigError

    stop = threading.Event()

    def _on_signal(signum, _frame) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    params_dir = Path(tempfile.mkdtemp(prefix='tensegrity-bringup-'))
    try:
        graph = gr.Graph(args.log_dir, domain_id=args.domain_id, env_extra=env_extra)
    except ConfigError as exc:      # TENSEGRITY_DDS_PROFILE malformed (dds_profile)
        ap.error(str(exc))
    print(f'tensegrity-bringup: ROS_DOMAIN_ID={graph.domain_id}, namespace '
          f'{graph.namespace}, parameters in {params_dir}', file=sys.stderr)
    rc = 0
    try:
        plant = 'sim' if args.sim else 'hw-emulated' if args.hw_emulated else 'hw'
        if plant == 'hw':
            gr.start_hw_graph(graph, params_dir, args.params_file, emulated=False,
                              formulation=args.formulation, mode=args.mode,
                              channel=args.channel, interface=args.can_interface,
                              autostart=not args.no_autostart)
        else:
            gr.start_graph(graph, params_dir, plant, args.params_file, seed=args.seed,
                           plant_profile=args.plant_profile, formulation=args.formulation,
                           mode=args.mode, channel=args.channel, composed=args.composed)
        if 'hw_interface' in graph.procs:
            print(f'tensegrity-bringup: CAN channel {graph.procs["hw_interface"].channel}',
                  file=sys.stderr)
        if args.record:
            ctrl = load_params('mpc_controller', args.params_file)
            if args.formulation:
                ctrl['formulation'] = args.formulation
            if args.mode:
                ctrl['mode'] = args.mode
            bag = args.bag or Path('bags') / time.strftime('%Y%m%d-%H%M%S')
            rec = gr.start_recorder(graph, params_dir, bag,
                                    gr.run_info(None, plant, ctrl, args.seed,
                                                args.plant_profile),
                                    gr.snapshot_nodes_for(plant))
            print(f'tensegrity-bringup: recording into {rec.bag}', file=sys.stderr)
        print('tensegrity-bringup: started ' + ', '.join(
            f'{n} (pid {p.pid})' for n, p in graph.procs.items()), file=sys.stderr)
        while not stop.wait(0.2):
            try:
                graph.check_alive()
            except gr.GraphError as exc:
                print(f'tensegrity-bringup: {exc}', file=sys.stderr)
                rc = 1
                break
    finally:
        # the recorder first (it closes its bag while the publishers are still there)
        codes = {}
        if 'recorder' in graph.procs:
            codes.update(graph.stop(['recorder'], timeout=30.0))
        codes = {**graph.stop(), **codes}
        if any(c != 0 for c in codes.values()):
            rc = 1
        print('tensegrity-bringup: stopped ' + ', '.join(f'{n} ({c})' for n, c in codes.items()),
              file=sys.stderr)
    return rc


if __name__ == '__main__':
    sys.exit(main())
