# SPDX-License-Identifier: Apache-2.0
"""The module paths of the flat layout keep working until 0.2.0, with a DeprecationWarning.

And the docs name only the new paths: every dotted ``tensegrity_*`` name in README.md and
doc/*.md (but the list of moved modules) resolves to a module or an attribute of one without a
warning.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path
import re
import subprocess
import sys
import warnings

import pytest

from tensegrity_mpc import _moved

ROOT = Path(__file__).resolve().parents[2]
SINGLE = sorted(k for k, v in _moved.MOVED.items() if isinstance(v, str))


@pytest.mark.parametrize('old', SINGLE)
def test_an_old_path_warns_and_is_the_module_at_its_new_path(old):
    new = _moved.MOVED[old]
    module = importlib.import_module(new)
    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=f'{re.escape(old)} moved to {re.escape(new)}'):
        alias = importlib.import_module(old)
    assert alias is module
    assert module.__name__ == new and module.__spec__.name == new   # its own spec, kept


def test_the_split_ros_io_reads_from_the_modules_it_was_split_into():
    from tensegrity_mpc.ros import messages, process, qos
    sys.modules.pop('tensegrity_mpc.ros_io', None)
    with pytest.warns(DeprecationWarning, match='tensegrity_mpc.ros_io moved to'):
        ros_io = importlib.import_module('tensegrity_mpc.ros_io')
    assert ros_io.SENSOR_QOS is qos.SENSOR_QOS
    assert ros_io.StampGate is messages.StampGate
    assert ros_io.run_nodes is process.run_nodes
    with pytest.raises(AttributeError, match='no attribute'):
        ros_io.no_such_name  # noqa: B018


def test_the_old_experiments_module_names_come_from_the_definitions():
    from tensegrity_mpc.experiments import definitions
    with pytest.warns(DeprecationWarning, match='experiments.definitions.get_experiment'):
        from tensegrity_mpc.experiments import get_experiment
    assert get_experiment is definitions.get_experiment
    with pytest.raises(ImportError):
        from tensegrity_mpc.experiments import no_such_name  # noqa: F401


@pytest.mark.parametrize('argv', [['-m', 'tensegrity_mpc.dds_profile'],
                                  ['-W', 'error::DeprecationWarning', '-m',
                                   'tensegrity_mpc.ros.dds_profile']])
def test_python_m_runs_the_old_and_the_new_path(argv):
    env = {k: v for k, v in os.environ.items()   # a profile of the caller's own wins
           if k not in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')}
    res = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=60,
                         cwd=ROOT, env=env)
    assert res.returncode == 0, res.stderr
    assert 'FASTRTPS_DEFAULT_PROFILES_FILE=' in res.stdout


def _doc_names() -> list[str]:
    names = set()
    for md in [ROOT / 'README.md', *sorted((ROOT / 'doc').glob('*.md'))]:
        # the list of old paths is the one place that names them
        text = re.sub(r'### Moved modules.*?\n(?=#)', '', md.read_text(), flags=re.S)
        names.update(re.findall(r'\btensegrity_(?:mpc|sim|hw)(?:\.\w+)+', text))
    return sorted(names)


@pytest.mark.parametrize('name', _doc_names())
def test_every_dotted_name_in_the_docs_resolves_without_a_warning(name):
    parts = name.split('.')
    with warnings.catch_warnings():
        warnings.simplefilter('error', DeprecationWarning)
        for i in range(len(parts), 0, -1):
            try:
                obj = importlib.import_module('.'.join(parts[:i]))
            except ModuleNotFoundError:
                continue
            for attr in parts[i:]:
                obj = getattr(obj, attr)
            return
    pytest.fail(f'{name} does not resolve')


@pytest.mark.parametrize('line', ['import tensegrity_mpc.mpc',
                                  'from tensegrity_mpc import bag_io',
                                  'import importlib; importlib.import_module("tensegrity_mpc.qp")',
                                  'from tensegrity_mpc.experiments import get_experiment',
                                  'import tensegrity_mpc.ros_io'])
def test_the_warning_points_at_the_import_so_python_shows_it_by_default(tmp_path, line):
    # Python's default filters show a DeprecationWarning only when it is attributed to
    # __main__: pointing into importlib (as a fixed stacklevel did) hid it from scripts.
    script = tmp_path / 'user_script.py'
    script.write_text(f'{line}\n')
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONWARNINGS'}
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         env=env, cwd=tmp_path, timeout=120)
    assert out.returncode == 0, out.stderr
    assert f'{script}:1: DeprecationWarning:' in out.stderr, out.stderr
    assert 'moved to' in out.stderr
