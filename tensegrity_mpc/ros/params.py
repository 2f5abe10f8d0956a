# SPDX-License-Identifier: Apache-2.0
"""Parameters of the nodes: schema (descriptors, ranges), shipped defaults, override order.

The order a node applies its command line in: doc/ros.md, "Parameter precedence".
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
import difflib
from typing import Any

import numpy as np
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.node import Node
from rclpy.parameter import Parameter

from tensegrity_mpc.config import config_file, flatten, load_params, load_yaml, unflatten

# --- parameters -----------------------------------------------------------------------------

@dataclass(frozen=True)
class ParamSpec:
    """Schema entry of one parameter: description, unit and validation (descriptor)."""

    description: str
    read_only: bool = False
    lo: float | None = None          # inclusive bounds, scalar parameters only
    hi: float | None = None
    step: float = 0.0
    length: int | None = None        # required length of an array parameter
    choices: tuple[str, ...] = ()    # allowed values of a string parameter


def descriptor(name: str, value: Any, spec: ParamSpec) -> ParameterDescriptor:
    """Return the ParameterDescriptor for a parameter with default ``value``."""
    extra = []
    if spec.length is not None:
        extra.append(f'{spec.length} values')
    if spec.choices:
        extra.append('one of ' + ', '.join(spec.choices))
    d = ParameterDescriptor(name=name, description=spec.description, read_only=spec.read_only,
                            additional_constraints='; '.join(extra))
    if spec.lo is not None and spec.hi is not None and not isinstance(value, (list, tuple)):
        if isinstance(value, bool):
            pass
        elif isinstance(value, int):
            d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi),
                                            step=int(spec.step))]
        elif isinstance(value, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo),
                                                         to_value=float(spec.hi),
                                                         step=float(spec.step))]
    return d


def _coerce_default(value: Any) -> Any:
    """Make YAML values ROS parameter values (int lists that are float become float)."""
    if isinstance(value, (list, tuple)):
        if value and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            if any(isinstance(v, float) for v in value):
                return [float(v) for v in value]
        return list(value)
    return value


# --- parameter precedence -------------------------------------------------------------------
#
# The ROS convention, and this package's (doc/ros.md, "Parameter precedence"): the node's
# shipped defaults < earlier --params-file < later --params-file < -p (wherever it stands); in
# a file, sections apply in the order they are written, whatever their key (``/**``,
# ``/**/name``, ``/ns/name``). rcl merges every file and -p into one table keyed by section
# name, kept in the order a name was first seen, and rclpy applies that table in that order:
# a ``/**`` section seen first (config/mechanism.yaml) loses to a ``/**/hw_interface`` section
# of a later file, and ``-p`` values (stored under ``/**``) with it. The nodes therefore apply
# their command line themselves, in order (:func:`apply_override_order`).

_ROS_ARGS: list[str] | None = None     # this process's command line (run_nodes, recorder)
_ARG_OPTIONS = {'-r', '--remap', '-e', '--enclave', '--log-level', '--log-config-file',
                '--log-file-name'}     # --ros-args options with a value, besides -p, files


def set_process_args(args: Sequence[str] | None) -> None:
    """Remember the process's command line for :func:`apply_override_order`."""
    global _ROS_ARGS
    _ROS_ARGS = None if args is None else list(args)


def ros_arg_items(args: Sequence[str]) -> list[tuple[str, str]]:
    """Return ``('file', path)`` and ``('param', '[node:]name:=value')`` in command-line order.

    Only what is inside ``--ros-args`` sections (up to ``--``) counts, as for rcl.
    """
    items: list[tuple[str, str]] = []
    inside = False
    it = iter(args)
    for a in it:
        if a == '--ros-args':
            inside = True
        elif a == '--':
            inside = False
        elif not inside:
            continue
        elif a in ('-p', '--param'):
            items.append(('param', next(it, '')))
        elif a == '--params-file':
            items.append(('file', next(it, '')))
        elif a in _ARG_OPTIONS:
            next(it, None)
    return items


def ordered_overrides(node_fqn: str, args: Sequence[str]) -> dict[str, Any]:
    """Return the parameter values the command line gives node ``node_fqn``, later winning.

    The files in command-line order, a file's sections in document order, each applied if
    its key matches the node (rcl's ``/**`` and ``*`` wildcards); then every ``-p``, in
    order, wherever it stands among the files. ``-p`` values are YAML as for rcl;
    ``-p node:name:=value`` applies to the node ``node`` only.
    """
    import yaml

    from tensegrity_mpc.config import _node_matches, _Yaml12Loader
    out: dict[str, Any] = {}
    items = ros_arg_items(args)
    items = [i for i in items if i[0] == 'file'] + [i for i in items if i[0] == 'param']
    for kind, text in items:
        if kind == 'file':
            try:
                doc = load_yaml(text) or {}
            except (OSError, yaml.YAMLError):
                continue            # rcl refused it already, with its own message
            if not isinstance(doc, dict):
                continue
            for key, section in doc.items():
                params = (section or {}).get('ros__parameters') \
                    if isinstance(section, dict) else None
                if isinstance(params, dict) and _node_matches(str(key), node_fqn):
                    out.update(flatten(params))
        else:
            lhs, sep, value = text.partition(':=')
            if not sep:
                continue
            target, colon, name = lhs.rpartition(':')
            if colon and not _node_matches(target, node_fqn):
                continue
            try:
                out[name] = yaml.load(value, Loader=_Yaml12Loader)  # noqa: S506 - SafeLoader
            except yaml.YAMLError:
                continue
    return out


def apply_override_order(node: Node) -> None:
    """Make the node's parameter overrides follow command-line order (see above).

    Only for a node of a process whose command line :func:`set_process_args` recorded
    (the entry points); a node built in-process with ``parameter_overrides=`` keeps rclpy's.
    """
    if _ROS_ARGS is None or getattr(node, '_tensegrity_ordered', False):
        return
    node._tensegrity_ordered = True
    overrides = getattr(node, '_parameter_overrides', None)
    if overrides is None:
        return
    for name, value in ordered_overrides(node.get_fully_qualified_name(), _ROS_ARGS).items():
        try:
            param = Parameter(name, value=_coerce_default(value))
        except (TypeError, ValueError):
            continue                # a value rclpy cannot hold: keep what rcl made of it
        overrides[name] = param


def declare_from_defaults(node: Node, defaults: Mapping[str, Any],
                          schema: Mapping[str, ParamSpec], default_spec: ParamSpec | None = None,
                          ) -> dict[str, Any]:
    """Declare every flattened default of ``defaults`` with its schema descriptor.

    Names not in ``schema`` get ``default_spec`` (read-only by default: structure the node
    reads once at start-up). Parameter overrides (``--params-file``) win over the defaults,
    as with any ROS node; an integer override of a float parameter is accepted as float.
    Return the nested values in effect.
    """
    default_spec = default_spec or ParamSpec('from the shipped configuration', read_only=True)
    apply_override_order(node)
    flat = flatten(dict(defaults))
    overrides = getattr(node, '_parameter_overrides', {})
    values = {}
    for name, value in flat.items():
        value = _coerce_default(value)
        ov = overrides.get(name)
        if ov is not None and isinstance(value, float) and ov.type_ == Parameter.Type.INTEGER:
            overrides[name] = Parameter(name, Parameter.Type.DOUBLE, float(ov.value))
        if (ov is not None and isinstance(value, list) and value
                and isinstance(value[0], float) and ov.type_ == Parameter.Type.INTEGER_ARRAY):
            overrides[name] = Parameter(name, Parameter.Type.DOUBLE_ARRAY,
                                        [float(v) for v in ov.value])
        spec = schema.get(name, default_spec)
        p = node.declare_parameter(name, value, descriptor(name, value, spec))
        values[name] = p.value
    for name in schema:
        if name not in flat:
            raise KeyError(f'parameter {name!r} is in the schema but has no default in the '
                           f'configuration files')
    return unflatten({k: (list(v) if isinstance(v, (list, tuple, np.ndarray)) else v)
                      for k, v in values.items()})


def merge_defaults(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Return ``base`` (a node's own defaults) deep-merged with ``over`` (the config files)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge_defaults(out[k], v)
        else:
            out[k] = v
    return out


def node_defaults(node_name: str) -> dict[str, Any]:
    """Return the shipped defaults of a node (config/*.yaml as ROS would read them)."""
    return load_params(node_name)


def check_vector(name: str, value: Any, length: int, positive: bool = False,
                 nonnegative: bool = False) -> str | None:
    """Return why ``value`` is not a valid ``length``-vector (None when valid)."""
    try:
        v = np.asarray(list(value), dtype=float)
    except (TypeError, ValueError):
        return f'{name} must be a list of {length} numbers, got {value!r}'
    if v.shape != (length,):
        return f'{name} must have {length} values, got {v.size}: {v.tolist()}'
    if not np.all(np.isfinite(v)):
        return f'{name} must be finite, got {v.tolist()}'
    if positive and np.any(v <= 0.0):
        return f'{name} must be > 0, got {v.tolist()}'
    if nonnegative and np.any(v < 0.0):
        return f'{name} must be >= 0, got {v.tolist()}'
    return None


def rejected(reason: str) -> SetParametersResult:
    """Return a refusing SetParametersResult with ``reason``."""
    return SetParametersResult(successful=False, reason=reason)


def accepted() -> SetParametersResult:
    """Return an accepting SetParametersResult."""
    return SetParametersResult(successful=True)


class CountsRefusedSets:
    """Node mixin (before ``Node`` in the bases): count every refused parameter set.

    rclpy refuses a wrong type, an out-of-range or a read-only value in its descriptor checks
    before any on-set callback runs, so a count kept in that callback misses them. Both
    public entry points are wrapped (the parameter services call ``set_parameters_atomically``,
    once per parameter for SetParameters); the flag counts a set once should one call the
    other. The count is ``rejected_parameter_sets`` in the node's diagnostics.
    """

    rejected_parameter_sets = 0
    _in_set = False

    def set_parameters(self, parameter_list):
        """Set parameters one at a time (rclpy); each refusal counts as a rejected set."""
        return self._count_refusals(super().set_parameters, parameter_list)

    def set_parameters_atomically(self, parameter_list):
        """Set parameters all at once (rclpy, and the SetParameters services); count a refusal."""
        return self._count_refusals(super().set_parameters_atomically, parameter_list)

    def _count_refusals(self, call, parameter_list):
        outer = not self._in_set
        self._in_set = True
        try:
            out = call(parameter_list)
        except Exception:
            if outer:
                # e.g. ParameterNotDeclaredException: the service answers it as a refusal too
                self.rejected_parameter_sets += 1
            raise
        finally:
            if outer:
                self._in_set = False
        if outer:
            self.rejected_parameter_sets += sum(
                not r.successful for r in (out if isinstance(out, list) else [out]))
        return out


def unknown_overrides(node: Node) -> list[str]:
    """Return the parameter overrides (-p, --params-file) that name no declared parameter.

    The names of config/mechanism.yaml's ``/**`` section are left out: that file feeds every
    node of the graph, including those that need none of it (recorder).
    """
    shared = set(flatten(load_yaml(config_file('mechanism.yaml'))['/**']['ros__parameters']))
    overrides = getattr(node, '_parameter_overrides', {})
    return sorted(n for n in overrides if not node.has_parameter(n) and n not in shared)


def warn_unknown_overrides(node: Node) -> None:
    """Warn about overrides the node ignores: a misspelt name would otherwise go unnoticed.

    A warning, not a refusal: ROS applies ``/**`` sections and global ``-p`` values to every
    node of a process, so a value meant for another node is legitimate.
    """
    unknown = unknown_overrides(node)
    if unknown:
        known = sorted(node._parameters)
        hints = []
        for n in unknown:
            close = difflib.get_close_matches(n, known, n=1)
            hints.append(f'{n} (did you mean {close[0]}?)' if close else n)
        node.get_logger().warning('ignoring parameters this node does not have: '
                                  + ', '.join(hints))
