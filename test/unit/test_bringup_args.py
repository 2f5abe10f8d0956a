# SPDX-License-Identifier: Apache-2.0
"""tensegrity-bringup's scheduling flags become the nodes' environment (no DDS)."""

import pytest

from tensegrity_mpc.experiments import bringup


def _env(*argv):
    return bringup.node_env(bringup._parser().parse_args(['--sim', *argv]))


def test_no_flags_leave_the_environment_alone():
    assert _env() == {}


def test_scheduling_flags_set_the_node_variables():
    assert _env('--rt-priority', '10', '--cpus', 'split') == {
        'TENSEGRITY_RT_PRIORITY': '10', 'TENSEGRITY_CPUS': 'split'}
    assert _env('--rt-priority', '0') == {'TENSEGRITY_RT_PRIORITY': 'off'}   # explicitly off
    assert _env('--cpus', 'mpc_controller=1;plant_sim=0') == {
        'TENSEGRITY_CPUS': 'mpc_controller=1;plant_sim=0'}


@pytest.mark.parametrize('argv, match', [
    (('--rt-priority', '100'), '0-99'), (('--cpus', '1-0'), 'backwards'),
    (('--cpus', 'two'), 'not a CPU list'),
])
def test_bad_scheduling_flags_are_refused(argv, match):
    with pytest.raises(ValueError, match=match):
        _env(*argv)
