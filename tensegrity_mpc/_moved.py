# SPDX-License-Identifier: Apache-2.0
"""Old module paths (before the layout of issue 14) kept importable for one release.

One import hook for all of them: importing an old path (``import tensegrity_mpc.mpc``, ``python
-m tensegrity_mpc.bag_io``) emits a DeprecationWarning and gives the module at its new path (the
same module object, so state and ``isinstance`` agree). Removed in 0.2.0; the list is in
doc/ARCHITECTURE.md, "Moved modules".
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import types
from typing import Any
import warnings

REMOVED_IN = '0.2.0'

_ROS = 'tensegrity_mpc.ros.'
MOVED: dict[str, str | tuple[str, ...]] = {
    **{f'tensegrity_mpc.{m}': f'tensegrity_mpc.control.{m}'
       for m in ('estimator', 'mpc', 'prediction', 'preview_cache', 'qp', 'reference',
                 'tension_control')},
    **{f'tensegrity_mpc.{m}': f'tensegrity_mpc.analysis.{m}'
       for m in ('analyse', 'bag_io', 'loop_quality', 'metrics', 'report', 'runlog')},
    **{f'tensegrity_mpc.{m}': f'tensegrity_mpc.nodes.{m}'
       for m in ('composed', 'experiment', 'mpc_controller', 'recorder', 'tension_loop')},
    **{f'tensegrity_mpc.{m}': f'tensegrity_mpc.experiments.{m}'
       for m in ('bringup', 'graph_runner', 'runner', 'sweep')},
    'tensegrity_mpc.closed_loop': 'tensegrity_mpc.experiments.lockstep',
    'tensegrity_mpc.identify': 'tensegrity_mpc.identification.identify',
    'tensegrity_mpc.identify_fit': 'tensegrity_mpc.identification.fit',
    'tensegrity_mpc.identify_check': 'tensegrity_mpc.identification.check',
    'tensegrity_mpc.dds_profile': 'tensegrity_mpc.ros.dds_profile',
    # ros_io was split by concern: the old name reads from all six (read-only: a test that
    # patches a name must patch the module that holds it).
    'tensegrity_mpc.ros_io': tuple(_ROS + m for m in ('names', 'qos', 'messages', 'params',
                                                      'diagnostics', 'process')),
    **{f'tensegrity_sim.emulated_{m}': f'tensegrity_sim.emulated.{m}'
       for m in ('drive', 'rig', 'sensors')},
}
# ``tensegrity_mpc.experiments`` was the definitions module and is now the package holding
# them: its ``__getattr__`` (tensegrity_mpc/experiments/__init__.py) forwards the old names.
EXPERIMENTS_MOVED_TO = 'tensegrity_mpc.experiments.definitions'


def warn_moved(old: str, new: str, skip: tuple[str, ...] = ()) -> None:
    """Emit the DeprecationWarning of an old module path, attributed to the importing code.

    Python shows a DeprecationWarning by default only when it is attributed to ``__main__``,
    so it must point at the line with the ``import``, not into the import machinery (whose
    depth differs between ``import a.b``, ``from a import b`` and ``importlib.import_module``).
    ``skip``: more files whose frames are not the importer (a module ``__getattr__``).
    """
    warnings.warn(f'{old} moved to {new}; the old path goes in {REMOVED_IN}',
                  DeprecationWarning,
                  stacklevel=_importer_level(skip))


def _importer_level(skip: tuple[str, ...]) -> int:
    """Return the ``stacklevel`` of the first frame outside this file and importlib.

    Python 3.11's warnings.warn has no ``skip_file_prefixes``.
    """
    frame = sys._getframe(2)        # warn_moved's caller
    level = 2
    while frame is not None and (frame.f_code.co_filename in (__file__, *skip)
                                 or 'importlib' in frame.f_code.co_filename):
        frame = frame.f_back
        # warnings.warn does not count importlib._bootstrap's frames in stacklevel
        if frame is not None and not _bootstrap(frame):
            level += 1
    return level


def _bootstrap(frame: types.FrameType) -> bool:
    name = frame.f_code.co_filename
    return 'importlib' in name and '_bootstrap' in name


class _Union(types.ModuleType):
    """The old ``ros_io``: a read-only view of the modules it was split into."""

    def __init__(self, name: str, parts: tuple[str, ...]) -> None:
        super().__init__(name)
        self._parts = [importlib.import_module(p) for p in parts]

    def __getattr__(self, attr: str) -> Any:
        for m in self._parts:
            if hasattr(m, attr):
                return getattr(m, attr)
        raise AttributeError(f'module {self.__name__!r} has no attribute {attr!r}')


_REAL_SPECS: dict[str, Any] = {}    # new path -> its module's own spec


class _MovedFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds the old paths and loads them as the modules at the new ones."""

    def find_spec(self, fullname: str, path: Any = None, target: Any = None):
        if fullname not in MOVED:
            return None
        new = MOVED[fullname]
        real = None if isinstance(new, tuple) else importlib.util.find_spec(new)
        # The old path is never a package (``python -m`` needs to know).
        return importlib.machinery.ModuleSpec(fullname, self, is_package=False,
                                              origin=real.origin if real else None)

    def create_module(self, spec):
        new = MOVED[spec.name]
        warn_moved(spec.name, ', '.join(new) if isinstance(new, tuple) else new)
        if isinstance(new, tuple):
            return _Union(spec.name, new)
        module = importlib.import_module(new)
        _REAL_SPECS[module.__name__] = module.__spec__
        return module

    def exec_module(self, module) -> None:
        # The import system set the old path's spec on the module: give it back its own.
        if not isinstance(module, _Union):
            module.__spec__ = _REAL_SPECS[module.__name__]

    def get_code(self, fullname: str):
        """Code of the new module, for ``python -m <old path>`` (runpy)."""
        new = MOVED[fullname]
        if isinstance(new, tuple):
            raise ImportError(f'{fullname} was split into {", ".join(new)}; run one of them')
        warn_moved(fullname, new)
        spec = importlib.util.find_spec(new)
        return spec.loader.get_code(new)


def install() -> None:
    """Put the finder on ``sys.meta_path`` once (after the regular finders)."""
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.append(_MovedFinder())
