# SPDX-License-Identifier: Apache-2.0
"""The layer rules of doc/ARCHITECTURE.md, read from the source with ``ast`` (nothing imported).

Every ``.py`` under tensegrity_mpc/, tensegrity_sim/ and tensegrity_hw/ is in exactly one
layer of :data:`LAYERS` (a new file in none fails until it is placed), and:

* no import cycles between the package's modules;
* the core (model, config, control, the plant, the hw drivers, the CAN emulators, analysis,
  the experiment definitions and the lockstep loop, the plain part of ``ros/``) imports no
  rclpy or ROS message package, directly or through the modules it imports;
* a layer imports only the layers :data:`MAY_IMPORT` lists: the core never imports a node or
  the ROS plumbing; the tools (runner, graph_runner, bringup, sweep, identification) import
  no node module (they start nodes as processes, or by name with importlib in ``composed``).

Imports inside functions count the same as those at the top of a module.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from fnmatch import fnmatchcase
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ('tensegrity_mpc', 'tensegrity_sim', 'tensegrity_hw')

# Layer -> module patterns (fnmatch on the dotted name; a package is its __init__.py).
LAYERS: dict[str, tuple[str, ...]] = {
    'base': ('tensegrity_mpc', 'tensegrity_mpc._moved', 'tensegrity_mpc.model',
             'tensegrity_mpc.config'),
    'control': ('tensegrity_mpc.control', 'tensegrity_mpc.control.*'),
    'sim': ('tensegrity_sim', 'tensegrity_sim.plant', 'tensegrity_sim.disturbance',
            'tensegrity_sim.variation'),
    'hw': ('tensegrity_hw', 'tensegrity_hw.cia402', 'tensegrity_hw.drive',
           'tensegrity_hw.errors', 'tensegrity_hw.rig', 'tensegrity_hw.safety',
           'tensegrity_hw.sensor_board', 'tensegrity_hw.units',
           'tensegrity_hw.virtual_bus'),
    'emulation': ('tensegrity_sim.emulated', 'tensegrity_sim.emulated.*'),
    'analysis': ('tensegrity_mpc.analysis', 'tensegrity_mpc.analysis.*'),
    'ros_plain': ('tensegrity_mpc.ros', 'tensegrity_mpc.ros.names',
                  'tensegrity_mpc.ros.dds_profile', 'tensegrity_mpc.ros._threads'),
    'ros': ('tensegrity_mpc.ros.qos', 'tensegrity_mpc.ros.messages', 'tensegrity_mpc.ros.params',
            'tensegrity_mpc.ros.diagnostics', 'tensegrity_mpc.ros.process'),
    'experiments': ('tensegrity_mpc.experiments', 'tensegrity_mpc.experiments.definitions',
                    'tensegrity_mpc.experiments.lockstep',
                    'tensegrity_mpc.experiments.node_params'),
    'nodes': ('tensegrity_mpc.nodes', 'tensegrity_mpc.nodes.*', 'tensegrity_sim.plant_sim',
              'tensegrity_hw.hw_interface'),
    'tools': ('tensegrity_mpc.experiments.runner', 'tensegrity_mpc.experiments.graph_runner',
              'tensegrity_mpc.experiments.bringup', 'tensegrity_mpc.experiments.sweep',
              'tensegrity_mpc.identification', 'tensegrity_mpc.identification.*'),
}
CORE = {'base', 'control', 'sim', 'hw', 'emulation', 'analysis', 'ros_plain', 'experiments'}
MAY_IMPORT: dict[str, set[str]] = {
    'base': {'base'},
    'control': {'base', 'control'},
    'sim': {'base', 'sim'},
    'hw': {'base', 'hw'},
    'emulation': {'base', 'sim', 'hw', 'emulation'},
    'analysis': {'base', 'ros_plain', 'analysis'},
    'ros_plain': {'base', 'ros_plain'},
    'ros': {'base', 'ros_plain', 'ros'},
    'experiments': {'base', 'control', 'sim', 'analysis', 'experiments'},
    'nodes': CORE | {'ros', 'nodes'},
    'tools': CORE | {'ros', 'tools'},
}
# What needs the ROS 2 runtime: rclpy and the message/interface packages.
ROS_RUNTIME = {'rclpy', 'rcl_interfaces', 'builtin_interfaces', 'sensor_msgs', 'std_msgs',
               'std_srvs', 'trajectory_msgs', 'diagnostic_msgs', 'launch', 'launch_ros'}
RCLPY_FREE = CORE


def _modules(root: Path = ROOT) -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob('*.py')):
            parts = path.relative_to(root).with_suffix('').parts
            if parts[-1] == '__init__':
                parts = parts[:-1]
            out['.'.join(parts)] = path
    return out


def _imported_names(path: Path, module: str) -> Iterator[str]:
    """Every module name an import statement of the file names (absolute, resolved)."""
    is_pkg = path.name == '__init__.py'
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ''
            if node.level:
                pkg = module.split('.') if is_pkg else module.split('.')[:-1]
                pkg = pkg[:len(pkg) - node.level + 1]
                base = '.'.join(pkg + ([base] if base else []))
            for a in node.names:
                yield f'{base}.{a.name}'   # a submodule, or a name in `base`
            yield base


def _graph(mods: dict[str, Path]) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """Return (internal edges, external top-level packages) per module.

    An old module path (tensegrity_mpc/_moved.py) counts as the module it names now, and is
    also an edge to the pseudo-module ``<moved>`` that :func:`test_the_package_imports_no_old_path`
    refuses.
    """
    internal: dict[str, set[str]] = {m: set() for m in mods}
    external: dict[str, set[str]] = {m: set() for m in mods}
    for m, path in mods.items():
        for name in _imported_names(path, m):
            top = name.split('.')[0]
            if top not in PACKAGES:
                external[m].add(top)
                continue
            old = next((o for o in MOVED if name == o or name.startswith(o + '.')), None)
            if old is not None:
                internal[m].add(f'<moved> {old}')
                new = MOVED[old]
                name = new if isinstance(new, str) else new[-1]
            target = name
            while target not in mods:
                target = target.rpartition('.')[0]
            if target and target != m:
                internal[m].add(target)
    return internal, external


def _moved_table() -> dict[str, str | tuple[str, ...]]:
    """Read the old paths from tensegrity_mpc/_moved.py without importing the package."""
    tree = ast.parse((ROOT / 'tensegrity_mpc' / '_moved.py').read_text())
    env: dict[str, object] = {}
    for node in tree.body:   # the table is built from literals and comprehensions only
        if isinstance(node, (ast.Assign, ast.AnnAssign)):
            target = node.targets[0] if isinstance(node, ast.Assign) else node.target
            if isinstance(target, ast.Name) and target.id in ('_ROS', 'MOVED'):
                env[target.id] = eval(compile(ast.Expression(node.value), '_moved', 'eval'),
                                      dict(env))
    return env['MOVED']


MOVED = _moved_table()


def _layer_of(module: str) -> list[str]:
    if module.startswith('<moved>'):
        return []
    return [layer for layer, pats in LAYERS.items()
            if any(fnmatchcase(module, p) for p in pats)]


def _parents(module: str) -> list[str]:
    parts = module.split('.')
    return ['.'.join(parts[:i]) for i in range(1, len(parts))]


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(w for w in edges[v] if w in edges):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def _ros_chain(module: str, edges: dict[str, set[str]],
               external: dict[str, set[str]]) -> list[str] | None:
    """Shortest import chain from module to a ROS runtime package (parents' __init__ count)."""
    prev: dict[str, str | None] = {module: None}
    queue = [module]
    while queue:
        v = queue.pop(0)
        ros = sorted(external[v] & ROS_RUNTIME)
        if ros:
            chain = [ros[0], v]
            while prev[chain[-1]] is not None:
                chain.append(prev[chain[-1]])
            return chain[::-1]
        for w in sorted(w for w in edges[v] | set(_parents(v)) if w in edges):
            if w not in prev:
                prev[w] = v
                queue.append(w)
    return None


MODS = _modules()
EDGES, EXTERNAL = _graph(MODS)


def test_the_package_files_are_found():
    assert 'tensegrity_mpc.control.mpc' in MODS and 'tensegrity_sim.plant' in MODS
    assert len(MODS) > 50


@pytest.mark.parametrize('module', sorted(MODS))
def test_every_module_is_in_exactly_one_layer(module):
    layers = _layer_of(module)
    assert len(layers) == 1, (
        f'{MODS[module].relative_to(ROOT)} is in {layers or "no layer"}: add it to exactly one '
        'layer of test/unit/test_import_rules.py LAYERS and of the table in doc/ARCHITECTURE.md')


def test_there_are_no_import_cycles():
    cycles = _cycles(EDGES)
    assert not cycles, 'import cycles: ' + '; '.join(' <-> '.join(c) for c in cycles)


@pytest.mark.parametrize('module', sorted(m for m in MODS if set(_layer_of(m)) & RCLPY_FREE))
def test_the_core_imports_no_rclpy(module):
    chain = _ros_chain(module, EDGES, EXTERNAL)
    assert chain is None, (f'{module} ({_layer_of(module)[0]}) needs the ROS runtime: '
                           + ' -> '.join(chain))


@pytest.mark.parametrize('module', sorted(MODS))
def test_each_layer_imports_only_what_it_may(module):
    (layer,) = _layer_of(module) or ('?',)
    if layer == '?':
        pytest.skip('in no layer (test_every_module_is_in_exactly_one_layer fails)')
    bad = sorted(f'{t} ({_layer_of(t)[0] if _layer_of(t) else "no layer"})'
                 for t in EDGES[module] if not t.startswith('<moved>')
                 and not set(_layer_of(t)) & MAY_IMPORT[layer])
    assert not bad, (f'{module} ({layer}) may import {sorted(MAY_IMPORT[layer])}, '
                     f'but imports {", ".join(bad)}')


def test_the_package_imports_no_old_path():
    old = sorted(f'{m} imports {t.split()[1]}' for m in MODS for t in EDGES[m]
                 if t.startswith('<moved>'))
    assert not old, 'old module paths (use the new ones, doc/ARCHITECTURE.md): ' + '; '.join(old)


def test_the_rules_catch_a_violation(tmp_path):
    """The checks above on a copy with a node import in the MPC and an rclpy in the plant."""
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob('*.py'):
            dst = tmp_path / path.relative_to(ROOT)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_text(path.read_text())
    mpc = tmp_path / 'tensegrity_mpc/control/mpc.py'
    mpc.write_text(mpc.read_text() + '\n\ndef _f():\n    from ..nodes import mpc_controller\n')
    plant = tmp_path / 'tensegrity_sim/plant.py'
    plant.write_text(plant.read_text() + '\nimport rclpy\n')
    (tmp_path / 'tensegrity_mpc/stray.py').write_text('import tensegrity_mpc.model\n')
    qp = tmp_path / 'tensegrity_mpc/control/qp.py'
    qp.write_text(qp.read_text() + '\nfrom tensegrity_mpc import ros_io\n')   # an old path
    mods = _modules(tmp_path)
    edges, external = _graph(mods)
    assert 'tensegrity_mpc.nodes.mpc_controller' in edges['tensegrity_mpc.control.mpc']
    assert _cycles(edges)       # mpc_controller imports the MPC
    assert _ros_chain('tensegrity_sim.plant', edges, external) == ['tensegrity_sim.plant',
                                                                     'rclpy']
    assert _ros_chain('tensegrity_mpc.experiments.lockstep', edges, external)
    assert _layer_of('tensegrity_mpc.stray') == []
    assert '<moved> tensegrity_mpc.ros_io' in edges['tensegrity_mpc.control.qp']
    assert _ros_chain('tensegrity_mpc.control.qp', edges, external)
