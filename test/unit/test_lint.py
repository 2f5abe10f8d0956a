# SPDX-License-Identifier: Apache-2.0
"""Lint (ruff, flake8 + pep257 rules at ament's line length) and licence headers."""

from pathlib import Path
import shutil
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[2]
SOURCES = [p for d in ('tensegrity_mpc', 'tensegrity_hw', 'tensegrity_sim', 'test', 'bench',
                       'launch') for p in sorted((ROOT / d).rglob('*.py'))] + [ROOT / 'setup.py']


def _ruff() -> str:
    exe = Path(sys.executable).with_name('ruff')
    if exe.exists():
        return str(exe)
    found = shutil.which('ruff')
    if not found:
        pytest.skip('ruff is not installed')
    return found


def test_ruff_finds_no_problems():
    proc = subprocess.run([_ruff(), 'check', '--no-cache', str(ROOT)], capture_output=True,
                          text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize('path', SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_source_file_has_a_licence_header(path):
    head = path.read_text(encoding='utf-8').splitlines()[:3]
    assert any('SPDX-License-Identifier: Apache-2.0' in line for line in head), path
