# SPDX-License-Identifier: Apache-2.0
"""The ``experiment`` node's parameters: names and defaults, and what it reads of the controller's.

Here and not in the node so that graph_runner, which writes the node's parameter file, imports
no node (and no rclpy).
"""

NODE_DEFAULTS = {
    'experiment': 'track_5s',
    'output': '',                  # .npz path; '' = <experiment>.npz in the working directory
    'controller': 'mpc_controller',  # node name (relative to this node's namespace)
    'start_delay': 0.2,            # s after the graph is up
    'lead': 0.021,                 # s: request modes this early
    'reference_lead': 0.25,        # s: publish reference segments this early (the controller
                                   # holds a segment until its stamp)
    'ready_timeout': 60.0,         # s to wait for the graph
    'tail': 0.1,                   # s to wait after the end for late messages
    'source': 'simulation',        # RunLog source: simulation (plant_sim, emulated rig) or
                                   # hardware (the real rig)
    'wait_for_nodes': '',          # comma-separated node names that must subscribe to
                                   # joint_states and reference before the start (recorder)
    'experiment_args': '',         # JSON object: keyword arguments of the experiment's
                                   # factory (a shortened stiffness_probe), '' = as named
}

# What the experiment needs from the controller's configuration (same files as the nodes).
CONTROLLER_KEYS = ('mechanism', 'limits', 'sample_time', 'horizon_p', 'reference', 'presets',
                    'formulation')
