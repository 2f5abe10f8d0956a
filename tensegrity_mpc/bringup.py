# SPDX-License-Identifier: Apache-2.0
"""``tensegrity-bringup``: start the rig (simulated or real) and the controller as processes.

The console-script twin of ``launch/tensegrity_sim_launch.py`` for machines without
``ros2 launch``::

    tensegrity-bringup --sim                      # plant_sim, mpc_controller, tension_loop
    tensegrity-bringup --sim --params-file my.yaml --seed 3 --plant-profile ideal
    tensegrity-bringup --hw                       # hw_interface instead of plant_sim

Each node runs in its own process (own session) in the ``/tensegrity`` namespace with
loopback-only discovery. Ctrl-C or SIGTERM stops all of them cleanly (SIGINT to each, in
reverse start order, then SIGTERM/SIGKILL for stragglers); if one node dies, the others are
stopped too and the exit code is 1.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import signal
import sys
import tempfile
import threading

from tensegrity_mpc._threads import limit_blas_threads


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='tensegrity-bringup', description=__doc__.split('\n')[0])
    rig = ap.add_mutually_exclusive_group(required=True)
    rig.add_argument('--sim', action='store_true', help='simulated rig (plant_sim)')
    rig.add_argument('--hw', action='store_true', help='real rig (hw_interface)')
    ap.add_argument('--params-file', action='append', default=None, metavar='YAML',
                    help='ROS 2 parameter file(s) replacing the shipped config (repeatable)')
    ap.add_argument('--seed', type=int, default=0, help='plant seed (--sim)')
    ap.add_argument('--plant-profile', choices=('realistic', 'ideal'), default='realistic')
    ap.add_argument('--formulation', choices=('torque', 'velocity'), default=None)
    ap.add_argument('--mode', default=None, help='start mode of the MPC (default: config)')
    ap.add_argument('--log-dir', type=Path, default=None,
                    help='write one log per node here instead of to the terminal')
    ap.add_argument('--domain-id', type=int, default=None,
                    help='ROS_DOMAIN_ID (default: the environment, else random)')
    return ap


def main(argv: list[str] | None = None) -> int:
    """Start the graph and wait for Ctrl-C / SIGTERM; return the exit code."""
    limit_blas_threads()
    args = _parser().parse_args(argv)
    from tensegrity_mpc.config import load_params
    from tensegrity_mpc.graph_runner import Graph, GraphError, start_sim_graph, write_params_file

    stop = threading.Event()

    def _on_signal(signum, _frame) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    params_dir = Path(tempfile.mkdtemp(prefix='tensegrity-bringup-'))
    graph = Graph(args.log_dir, domain_id=args.domain_id)
    print(f'tensegrity-bringup: ROS_DOMAIN_ID={graph.domain_id}, namespace '
          f'{graph.namespace}, parameters in {params_dir}', file=sys.stderr)
    rc = 0
    try:
        if args.sim:
            start_sim_graph(graph, params_dir, args.params_file, seed=args.seed,
                            plant_profile=args.plant_profile, formulation=args.formulation,
                            mode=args.mode)
        else:
            files = args.params_file
            extra = {'formulation': args.formulation} if args.formulation else {}
            if args.mode:
                extra['mode'] = args.mode
            graph.start('hw_interface', [write_params_file(params_dir / 'hw_interface.yaml',
                                                           'hw_interface', files)])
            graph.start('mpc_controller', [write_params_file(
                params_dir / 'mpc_controller.yaml', 'mpc_controller', files, extra)])
            form = args.formulation or load_params('mpc_controller', files).get('formulation')
            if form != 'velocity':
                graph.start('tension_loop', [write_params_file(
                    params_dir / 'tension_loop.yaml', 'tension_loop', files)])
        print('tensegrity-bringup: started ' + ', '.join(
            f'{n} (pid {p.pid})' for n, p in graph.procs.items()), file=sys.stderr)
        while not stop.wait(0.2):
            try:
                graph.check_alive()
            except GraphError as exc:
                print(f'tensegrity-bringup: {exc}', file=sys.stderr)
                rc = 1
                break
    finally:
        codes = graph.stop()
        print('tensegrity-bringup: stopped ' + ', '.join(f'{n} ({c})' for n, c in codes.items()),
              file=sys.stderr)
    return rc


if __name__ == '__main__':
    sys.exit(main())
