# SPDX-License-Identifier: Apache-2.0
"""Composition: the graph's nodes in one process get their own parameter sections."""

import pytest
import rclpy
from rclpy.context import Context

from tensegrity_mpc.experiments.graph_runner import write_composed_params_file
from tensegrity_mpc.nodes.composed import COMPOSABLE, node_classes


def test_node_classes_are_the_nodes_own_and_unknown_names_are_refused():
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    from tensegrity_mpc.nodes.tension_loop import TensionLoop
    from tensegrity_sim.plant_sim import PlantSim
    assert node_classes(['plant_sim', 'mpc_controller', 'tension_loop']) == [
        PlantSim, MPCController, TensionLoop]
    with pytest.raises(ValueError, match="cannot compose \\['recorder'\\]"):
        node_classes(['plant_sim', 'recorder'])
    with pytest.raises(ValueError, match='each node once'):
        node_classes(['plant_sim', 'plant_sim'])
    with pytest.raises(ValueError, match='name the nodes'):
        node_classes([])
    assert set(COMPOSABLE) == {'plant_sim', 'mpc_controller', 'tension_loop'}


def test_each_composed_node_gets_its_own_section_of_one_parameter_file(tmp_path):
    f = write_composed_params_file(
        tmp_path / 'composed.yaml', '/composed_test',
        {'plant_sim': {'seed': 7, 'profile': 'ideal'}, 'mpc_controller': {'mode': 'stiffness'},
         'tension_loop': None}, None)
    ctx = Context()
    rclpy.init(context=ctx, args=['--ros-args', '-r', '__ns:=/composed_test',
                                  '--params-file', str(f)])
    nodes = []
    try:
        for cls in node_classes(['plant_sim', 'mpc_controller', 'tension_loop']):
            nodes.append(cls(context=ctx))
        plant, mpc, loop = nodes
        assert plant.get_parameter('seed').value == 7
        assert plant.get_parameter('profile').value == 'ideal'
        assert mpc.get_parameter('mode').value == 'stiffness'
        assert not mpc.has_parameter('seed') and not loop.has_parameter('seed')
        assert loop.get_parameter('sample_time').value == mpc.get_parameter('sample_time').value
    finally:
        for n in reversed(nodes):
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)
