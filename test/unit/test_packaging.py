# SPDX-License-Identifier: Apache-2.0
"""The package builds with colcon as on a ROS install, and its executables start."""

import ast
import os
from pathlib import Path
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

ROOT = Path(__file__).resolve().parents[2]


def entry_points():
    tree = ast.parse((ROOT / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for k, v in zip(node.keys, node.values, strict=True):
                if isinstance(k, ast.Constant) and k.value == 'console_scripts':
                    return [ast.literal_eval(e) for e in v.elts]
    raise AssertionError('no console_scripts in setup.py')


def test_package_xml_is_format_3_and_names_the_package():
    root = ET.parse(ROOT / 'package.xml').getroot()
    assert root.get('format') == '3'
    assert root.findtext('name') == 'tensegrity_mpc'
    assert root.find('export/build_type').text == 'ament_python'
    deps = {e.text for e in root if e.tag.endswith('depend')}
    assert {'rclpy', 'sensor_msgs', 'trajectory_msgs', 'diagnostic_msgs'} <= deps


def test_every_console_script_points_at_a_main_that_exists():
    for spec in entry_points():
        name, target = (s.strip() for s in spec.split('='))
        module, func = target.split(':')
        path = ROOT / (module.replace('.', '/') + '.py')
        assert path.is_file(), f'{name}: {path} missing'
        tree = ast.parse(path.read_text())
        assert any(isinstance(n, ast.FunctionDef) and n.name == func for n in tree.body), name


@pytest.mark.slow
def test_colcon_build_installs_executables_under_lib_that_start(tmp_path):
    colcon = Path(sys.executable).with_name('colcon')
    if not colcon.exists():
        colcon = shutil.which('colcon')
        if colcon is None:
            pytest.skip('colcon is not installed')
    # Build a copy, as `colcon build` in a workspace would, so the checkout stays clean.
    src = tmp_path / 'src' / 'tensegrity_mpc'
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'runs', 'build', 'install', 'log', '__pycache__', '*.egg-info',
        '.pytest_cache', '.ruff_cache'))
    proc = subprocess.run(
        [str(colcon), '--log-base', str(tmp_path / 'l'), 'build', '--base-paths',
         str(tmp_path / 'src'), '--build-base', str(tmp_path / 'b'),
         '--install-base', str(tmp_path / 'i')],
        capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    prefix = tmp_path / 'i' / 'tensegrity_mpc'
    libexec = prefix / 'lib' / 'tensegrity_mpc'
    for spec in entry_points():
        assert (libexec / spec.split('=')[0].strip()).is_file()
    assert (prefix / 'share' / 'tensegrity_mpc' / 'config' / 'mechanism.yaml').is_file()
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages'
            / 'tensegrity_mpc').is_file()
    site = next((prefix / 'lib').glob('python3*/site-packages'))
    env = dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(prefix))
    run = subprocess.run([str(libexec / 'tensegrity-experiment'), '--help'], env=env,
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert run.returncode == 0 and 'track_30s' in run.stdout, run.stderr
    # the installed copy finds its configuration through the ament index
    probe = subprocess.run([sys.executable, '-c', 'from tensegrity_mpc import config; '
                            'print(config.config_dir())'], env=env, capture_output=True,
                           text=True, timeout=60, cwd=tmp_path)
    assert probe.stdout.strip() == str(prefix / 'share' / 'tensegrity_mpc' / 'config'), \
        probe.stderr
