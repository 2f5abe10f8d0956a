# SPDX-License-Identifier: Apache-2.0
"""Parameter files: ROS 2 format, node-name matching, validation naming the field."""

import math

import pytest

from tensegrity_mpc import config
from tensegrity_mpc.model import ConfigError, MechanismParams


def write(tmp_path, text, name='p.yaml'):
    f = tmp_path / name
    f.write_text(text)
    return f


def test_shipped_mechanism_file_gives_the_documented_defaults():
    p, lim, ts = config.mechanism_from_params(
        config.load_params('mpc_controller', [config.config_file('mechanism.yaml')]))
    assert p == MechanismParams()
    assert (lim.tau_min, lim.tau_max, ts) == (4.0, 10.0, 0.007)


def test_node_sections_override_the_wildcard_in_file_order(tmp_path):
    a = write(tmp_path, '/**:\n  ros__parameters:\n    x: 1\n    y: {a: 1, b: 2}\n', 'a.yaml')
    b = write(tmp_path, '/**/node:\n  ros__parameters:\n    y: {b: 3}\n', 'b.yaml')
    assert config.load_params('node', [a, b]) == {'x': 1, 'y': {'a': 1, 'b': 3}}
    assert config.load_params('other', [a, b]) == {'x': 1, 'y': {'a': 1, 'b': 2}}


def test_flatten_and_unflatten_are_inverse():
    nested = {'mechanism': {'L': 0.05, 'k': 480.0}, 'mode': 'tracking'}
    flat = config.flatten(nested)
    assert flat == {'mechanism.L': 0.05, 'mechanism.k': 480.0, 'mode': 'tracking'}
    assert config.unflatten(flat) == nested


@pytest.mark.parametrize(('text', 'match'), [
    ('/**:\n  ros__parameters:\n    mechanism: {L: -0.05}\n', 'mechanism.L'),
    ('/**:\n  ros__parameters:\n    mechanism: {k: .nan}\n', 'mechanism.k'),
    ('/**:\n  ros__parameters:\n    mechanism: {}\n    limits: {tau_min: 10.0, tau_max: 4.0}\n',
     'tau_min'),
    ('/**:\n  ros__parameters:\n    mechanism: {}\n    sample_time: 0.0\n', 'sample_time'),
    ('/**:\n  ros__parameters:\n    mechanism: {}\n    limits: {tau_mn: 4.0}\n', 'tau_mn'),
    ('/**:\n  ros__parameters:\n    sample_time: 0.007\n', 'missing mechanism'),
    ('/**:\n  params: {}\n', 'ros__parameters'),
    ('[1, 2', 'not valid YAML'),
])
def test_bad_configuration_fails_at_load_naming_the_field(tmp_path, text, match):
    f = write(tmp_path, text)
    with pytest.raises(ConfigError, match=match):
        config.mechanism_from_params(config.load_params('mpc_controller', [f]))


def test_nan_in_mechanism_file_is_refused(tmp_path):
    f = write(tmp_path, '/**:\n  ros__parameters:\n    mechanism: {m: .inf}\n')
    with pytest.raises(ConfigError, match='mechanism.m'):
        config.mechanism_from_params(config.load_params('x', [f]))
    assert math.isinf(config.load_params('x', [f])['mechanism']['m'])


def test_exponent_floats_read_as_floats_as_rcl_does(tmp_path):
    f = write(tmp_path, '/**:\n  ros__parameters:\n    a: 8.0e4\n    b: [1e-3, 2E5, 3]\n'
              '    c: "8.0e4"\n    d: .nan\n    e: 7\n')
    got = config.load_params('x', [f])
    assert got['a'] == 8.0e4 and isinstance(got['a'], float)
    assert got['b'] == [1e-3, 2e5, 3] and isinstance(got['b'][1], float)
    assert got['c'] == '8.0e4' and math.isnan(got['d']) and got['e'] == 7


@pytest.mark.parametrize(('key', 'node', 'applies'), [
    ('/**', '/tensegrity/mpc_controller', True),
    ('/**/mpc_controller', 'mpc_controller', True),
    ('/**/mpc_controller', '/tensegrity/mpc_controller', True),
    ('/**/mpc_controller', '/tensegrity/plant_sim', False),
    ('/tensegrity/mpc_controller', 'mpc_controller', True),   # lockstep: as in the graph
    ('/tensegrity/mpc_controller', '/mpc_controller', False),
    ('mpc_controller', '/tensegrity/mpc_controller', False),   # rcl: root namespace only
    ('/tensegrity/*', '/tensegrity/plant_sim', True),
    ('/tensegrity/*', '/other/plant_sim', False),
])
def test_section_keys_follow_rcl_wildcards(tmp_path, key, node, applies):
    f = write(tmp_path, f'{key}:\n  ros__parameters:\n    x: 1\n')
    assert config.load_params(node, [f]) == ({'x': 1} if applies else {})


def test_shipped_node_sections_apply_in_the_tensegrity_namespace():
    for node in ('mpc_controller', 'tension_loop', 'plant_sim'):
        assert config.load_params(f'/tensegrity/{node}') == config.load_params(node)
        assert set(config.load_params(node)) - {'mechanism', 'limits', 'sample_time'}, node
