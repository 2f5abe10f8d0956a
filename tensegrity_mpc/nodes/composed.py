# SPDX-License-Identifier: Apache-2.0
"""``composed``: several of the graph's nodes in one process, on one executor.

ROS 2 composition for rclpy: the nodes stay the same classes (each is also its own
``ros2 run`` executable), they are only built into one process and spun by one executor::

    composed plant_sim mpc_controller tension_loop --ros-args -r __ns:=/tensegrity
        --params-file composed.yaml    (one line)

They still talk over their topics (rclpy has no intra-process transport, the RMW delivers
within the process), but a sample travels plant -> controller -> tension loop -> plant in one
thread, with no process switches on a busy machine. The parameter file must name each node
by its fully qualified name (``/tensegrity/mpc_controller:``; a ``/**`` section would reach
all of them); ``tensegrity-bringup --sim --composed`` writes it.
"""

from __future__ import annotations

import importlib
import sys

from tensegrity_mpc.ros._threads import limit_blas_threads

# name -> (module, class) of the nodes that may share a process
COMPOSABLE = {
    'plant_sim': ('tensegrity_sim.plant_sim', 'PlantSim'),
    'mpc_controller': ('tensegrity_mpc.nodes.mpc_controller', 'MPCController'),
    'tension_loop': ('tensegrity_mpc.nodes.tension_loop', 'TensionLoop'),
}


def node_classes(names: list[str]) -> list[type]:
    """Return the node classes of ``names``; raise ValueError for an unknown or repeated one."""
    if not names:
        raise ValueError(f'name the nodes to compose, from {sorted(COMPOSABLE)}')
    unknown = [n for n in names if n not in COMPOSABLE]
    if unknown:
        raise ValueError(f'cannot compose {unknown}; composable: {sorted(COMPOSABLE)}')
    if len(set(names)) != len(names):
        raise ValueError(f'each node once: {names}')
    return [getattr(importlib.import_module(COMPOSABLE[n][0]), COMPOSABLE[n][1])
            for n in names]


def main(args: list[str] | None = None) -> int:
    """Run the named nodes in one process (``ros2 run tensegrity_mpc composed NODE...``)."""
    limit_blas_threads()
    from rclpy.utilities import remove_ros_args

    from tensegrity_mpc.ros import process as proc
    argv = list(sys.argv if args is None else args)
    names = remove_ros_args(argv)[1:]
    try:
        classes = node_classes(names)
    except ValueError as exc:
        print(f'composed: {exc}', file=sys.stderr)
        return 2
    return proc.run_nodes(classes, argv, names, exiting=True)


if __name__ == '__main__':
    raise SystemExit(main())
