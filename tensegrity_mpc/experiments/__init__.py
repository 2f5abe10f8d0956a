# SPDX-License-Identifier: Apache-2.0
"""Experiments: their definitions, the lockstep loop, and the tools that run them (CLIs)."""

from typing import Any


def __getattr__(name: str) -> Any:
    # Until 0.2.0: this path was the definitions module (tensegrity_mpc/_moved.py).
    import importlib

    from tensegrity_mpc import _moved
    definitions = importlib.import_module(_moved.EXPERIMENTS_MOVED_TO)
    if name.startswith('__') or not hasattr(definitions, name):
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    _moved.warn_moved(f'{__name__}.{name}', f'{_moved.EXPERIMENTS_MOVED_TO}.{name}',
                      skip=(__file__,))
    return getattr(definitions, name)
