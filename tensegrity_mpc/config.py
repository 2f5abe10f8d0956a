# SPDX-License-Identifier: Apache-2.0
"""Locate and read the package's ROS 2 parameter files without ROS.

A parameter file maps node names (or the wildcard ``/**``) to ``ros__parameters``. The lockstep
tools read them with :func:`load_params` so that they see exactly what the nodes see when
started with ``--ros-args --params-file``.
"""

from __future__ import annotations

import os
from pathlib import Path
import re
import sys
from typing import Any

import yaml

from tensegrity_mpc.model import ConfigError

PACKAGE = 'tensegrity_mpc'
NAMESPACE = '/tensegrity'     # the graph's namespace (ros.names.NAMESPACE)


class _Yaml12Loader(yaml.SafeLoader):
    """SafeLoader that reads 8.0e4 and 1e-3 as floats, as rcl's YAML 1.2 parser does.

    PyYAML implements YAML 1.1, where an exponent needs a sign and a dot ('8.0e4' is a
    string); a parameter file must mean the same to the nodes and to the lockstep tools.
    """


_Yaml12Loader.yaml_implicit_resolvers = {
    k: [(tag, rx) for tag, rx in v if tag != 'tag:yaml.org,2002:float']
    for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Yaml12Loader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                  |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                  |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                  |[-+]?\.(?:inf|Inf|INF)
                  |\.(?:nan|NaN|NAN))$""", re.X),
    list('-+0123456789.'))


def load_yaml(path: str | os.PathLike[str]) -> Any:
    """Read a YAML file with YAML 1.2 float rules (see _Yaml12Loader)."""
    with open(path, encoding='utf-8') as fh:
        return yaml.load(fh, Loader=_Yaml12Loader)  # noqa: S506 - a SafeLoader subclass


def config_dir() -> Path:
    """Return the directory holding the shipped config/*.yaml.

    Order: the ament share directory (colcon / ROS install), the venv's share directory (pip
    install), then the source checkout (editable install).
    """
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory(PACKAGE)) / 'config')
    except Exception:  # noqa: BLE001 - not a ROS install, or package not in the index
        pass
    candidates.append(Path(sys.prefix) / 'share' / PACKAGE / 'config')
    candidates.append(Path(__file__).resolve().parent.parent / 'config')
    for c in candidates:
        if (c / 'mechanism.yaml').is_file():
            return c
    raise FileNotFoundError(f'no {PACKAGE} config directory among {[str(c) for c in candidates]}')


def config_file(name: str) -> Path:
    """Return the path of a shipped configuration file, e.g. ``config_file('mpc.yaml')``."""
    return config_dir() / name


def _deep_merge(dst: dict[str, Any], src: dict[str, Any]) -> dict[str, Any]:
    for key, value in src.items():
        if isinstance(value, dict) and isinstance(dst.get(key), dict):
            _deep_merge(dst[key], value)
        else:
            dst[key] = value
    return dst


def _node_matches(key: str, node_name: str) -> bool:
    """Tell whether a parameter-file key applies to a node, with rcl's wildcard rules.

    ``/**`` stands for any number of namespace levels (none included), ``*`` for one name;
    a key or node name without a leading slash is in the root namespace.
    """
    pattern = '/' + key.lstrip('/')
    regex = re.escape(pattern).replace(r'/\*\*', '(?:/[^/]+)*').replace(r'\*', '[^/]+')
    return re.fullmatch(regex, '/' + node_name.lstrip('/')) is not None


def load_params(node_name: str, files: list[str | os.PathLike[str]] | None = None,
                ) -> dict[str, Any]:
    """Return the nested parameters that ``node_name`` gets from the given parameter files.

    Sections whose key matches the node's fully qualified name (rcl's ``/**`` and ``*``
    wildcards, see :func:`_node_matches`) are merged in file order, a file's sections in
    the order they are written, later ones winning: the precedence the nodes apply to their
    command line (doc/ros.md, "Parameter precedence"). A ``node_name`` without a namespace
    is the node in ``/tensegrity``, where the graph runs it, so that the lockstep tools read
    a ``/tensegrity/mpc_controller:`` section as the node does. Without files, the shipped
    defaults (every config/*.yaml except hw.yaml) are used.
    """
    if not node_name.startswith('/'):
        node_name = f'{NAMESPACE}/{node_name}'
    if files is None:
        files = sorted(p for p in config_dir().glob('*.yaml') if p.name != 'hw.yaml')
    merged: dict[str, Any] = {}
    for f in files:
        try:
            doc = load_yaml(f) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f'{f}: not valid YAML: {exc}') from None
        if not isinstance(doc, dict):
            raise ConfigError(f'{f}: expected a mapping of node names to ros__parameters')
        for key, section in doc.items():
            if _node_matches(str(key), node_name):
                params = (section or {}).get('ros__parameters')
                if not isinstance(params, dict):
                    raise ConfigError(f'{f}: section {key!r} has no ros__parameters mapping')
                _deep_merge(merged, params)
    return merged


def flatten(params: dict[str, Any], prefix: str = '') -> dict[str, Any]:
    """Flatten nested parameters to ROS dotted names: {'a': {'b': 1}} -> {'a.b': 1}."""
    out: dict[str, Any] = {}
    for key, value in params.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(flatten(value, name + '.'))
        else:
            out[name] = value
    return out


def unflatten(params: dict[str, Any]) -> dict[str, Any]:
    """Invert :func:`flatten`."""
    out: dict[str, Any] = {}
    for name, value in params.items():
        node = out
        *parents, leaf = name.split('.')
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def mechanism_from_params(params: dict[str, Any]):
    """Return ``(MechanismParams, TensionLimits, sample_time)`` from a node's parameters.

    ``params`` is what :func:`load_params` returns (the ``/**`` section supplies these).
    """
    import math

    from tensegrity_mpc.model import MechanismParams, TensionLimits
    mech = params.get('mechanism')
    if not isinstance(mech, dict):
        raise ConfigError('missing mechanism section (mechanism.L, mechanism.k, ...)')
    lim = params.get('limits') or {}
    if not isinstance(lim, dict):
        raise ConfigError('limits must be a mapping with tau_min and tau_max')
    unknown = sorted(set(lim) - {'tau_min', 'tau_max'})
    if unknown:
        raise ConfigError(f'unknown limits parameter(s) {unknown}')
    ts = params.get('sample_time', 0.007)
    if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not math.isfinite(ts) \
            or ts <= 0:
        raise ConfigError(f'sample_time must be a finite number > 0 (s), got {ts!r}')
    return MechanismParams.from_dict(mech), TensionLimits(**lim), float(ts)
