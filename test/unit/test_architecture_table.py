# SPDX-License-Identifier: Apache-2.0
"""doc/ARCHITECTURE.md's folder table has one row for every folder of the tree."""

from __future__ import annotations

from pathlib import Path
import re
import shutil
import subprocess

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _rows() -> list[str]:
    text = (ROOT / 'doc' / 'ARCHITECTURE.md').read_text()
    table = text.split('| folder | what lives there | may import |', 1)[1].split('\n\n', 1)[0]
    rows = []
    for line in table.splitlines()[2:]:
        m = re.match(r'\| `([^`]+)`', line)
        assert m, f'row without a folder: {line[:60]}'
        rows.append(m.group(1).rstrip('/') or '.')
    return rows


def _tracked_folders() -> set[str]:
    if shutil.which('git') is None or not (ROOT / '.git').exists():
        pytest.skip('not a git checkout')
    files = subprocess.run(['git', 'ls-files'], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    return {str(Path(f).parent) for f in files}


def test_every_folder_of_the_tree_has_exactly_one_row():
    rows = _rows()
    assert len(rows) == len(set(rows)), sorted(r for r in rows if rows.count(r) > 1)
    missing = sorted(_tracked_folders() - set(rows))
    assert not missing, f'folders without a row in doc/ARCHITECTURE.md: {missing}'

