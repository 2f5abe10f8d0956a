# SPDX-License-Identifier: Apache-2.0
"""The hardware side finds its shipped files the way a colcon install lays them out.

A colcon (ament_python) install puts the modules in ``lib/python3.X/site-packages`` and the
data files in ``share/tensegrity_mpc/config``, found through the ament index: nothing sits
next to the source tree. The test builds that layout from a copy of the package and imports
the rig's and the emulation's configuration from it in a fresh interpreter.
"""

import os
from pathlib import Path
import shutil
import subprocess
import sys

ROOT = Path(__file__).resolve().parents[2]


def _install_layout(prefix: Path) -> Path:
    site = prefix / 'lib' / 'python3' / 'site-packages'
    for pkg in ('tensegrity_mpc', 'tensegrity_hw', 'tensegrity_sim'):
        shutil.copytree(ROOT / pkg, site / pkg, ignore=shutil.ignore_patterns('__pycache__'))
    shutil.copytree(ROOT / 'config', prefix / 'share' / 'tensegrity_mpc' / 'config')
    index = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages'
    index.mkdir(parents=True)
    (index / 'tensegrity_mpc').write_text('')
    return site


def test_rig_and_emulation_find_eds_and_dbc_in_an_install(tmp_path):
    prefix = tmp_path / 'install'
    site = _install_layout(prefix)
    code = (
        'import os, sys\n'
        'from tensegrity_hw.hw_interface import default_params\n'
        'from tensegrity_hw.rig import RigConfig\n'
        'from tensegrity_sim.emulated.rig import EmulationConfig\n'
        'import tensegrity_hw.rig as rig\n'
        'assert rig.__file__.startswith(sys.argv[1]), rig.__file__\n'
        'cfg = RigConfig.from_params(default_params())\n'
        'emu = EmulationConfig(channel="x")\n'
        'for p in (cfg.eds_path, cfg.dbc_path, emu.eds_path, emu.dbc_path):\n'
        '    assert os.path.isfile(p), p\n'
        '    print(p)\n')
    env = dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(prefix))
    # run from a directory without config/, as ros2 run does
    out = subprocess.run([sys.executable, '-c', code, str(site)], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    share = str(prefix / 'share' / 'tensegrity_mpc' / 'config')
    paths = out.stdout.split()
    assert len(paths) == 4 and all(p.startswith(share) for p in paths), out.stdout
