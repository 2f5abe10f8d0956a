# SPDX-License-Identifier: Apache-2.0
"""Start and stop the ROS 2 graph as separate processes, and run experiments on it.

Used by ``tensegrity-bringup``, by ``tensegrity-experiment NAME`` (graph mode) and by the graph
tests (``launch``/``launch_testing`` are not needed). Every process gets loopback-only
discovery (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) and the caller's ``ROS_DOMAIN_ID``
(a random one when unset).

Parameter files: rcl applies a ``plant_sim:`` section only to a node whose fully qualified
name is ``/plant_sim``; the graph runs in the ``/tensegrity`` namespace. So each node gets one
generated file whose ``/**`` section holds exactly what
:func:`tensegrity_mpc.config.load_params` gives that node from the caller's files, plus the
run's settings (seed, profile, initial state, mode). The nodes see the same values as the
lockstep runner, whatever the section names in the caller's files.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
import contextlib
import json
import math
import os
from pathlib import Path
import random
import shutil
import signal
import subprocess
import sys
import time
from typing import Any
import uuid

import yaml

from tensegrity_mpc.config import load_params
from tensegrity_mpc.experiments.definitions import build_experiment  # noqa: F401 (API)
from tensegrity_mpc.ros import dds_profile

NAMESPACE = '/tensegrity'
SIM_NODES = ('plant_sim', 'mpc_controller', 'tension_loop')
HW_NODES = ('hw_interface', 'mpc_controller', 'tension_loop')
# Rig sides of the graph: simulator, hw_interface + emulated devices, the real rig.
PLANTS = ('sim', 'hw-emulated', 'hw')
_MODULES = {
    'plant_sim': 'tensegrity_sim.plant_sim',
    'mpc_controller': 'tensegrity_mpc.nodes.mpc_controller',
    'tension_loop': 'tensegrity_mpc.nodes.tension_loop',
    'experiment': 'tensegrity_mpc.nodes.experiment',
    'recorder': 'tensegrity_mpc.nodes.recorder',
    'hw_interface': 'tensegrity_hw.hw_interface',
    'composed': 'tensegrity_mpc.nodes.composed',
}
# Label of the one process that runs the simulated graph's nodes with ``composed=True``.
COMPOSED = 'composed'

Progress = Callable[[str, float, float], None]


class GraphError(RuntimeError):
    """A node of the graph did not start, died, or the run failed."""


def ros_env(domain_id: int | None = None, extra: Mapping[str, str] | None = None,
            ) -> dict[str, str]:
    """Return the environment for graph processes: loopback discovery, one BLAS thread."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(domain_id)
    elif 'ROS_DOMAIN_ID' not in env:
        env['ROS_DOMAIN_ID'] = str(random.SystemRandom().randint(10, 200))
    for var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
        env[var] = '1'
    env.setdefault('PYTHONUNBUFFERED', '1')
    env.setdefault('RCUTILS_LOGGING_BUFFERED_STREAM', '0')
    if extra:
        env.update(extra)
    env.update(dds_profile.profile_env(env))    # loopback-only Fast DDS profile (doc/ros.md)
    return env


def node_command(name: str) -> list[str]:
    """Return the command that starts a node: its console script, else ``python -m``."""
    exe = Path(sys.executable).parent / name
    if exe.is_file() and os.access(exe, os.X_OK):
        return [str(exe)]
    try:
        from ament_index_python.packages import get_package_prefix
        lib = Path(get_package_prefix('tensegrity_mpc')) / 'lib' / 'tensegrity_mpc' / name
        if lib.is_file():
            return [str(lib)]
    except Exception:  # noqa: BLE001 - not an ament install
        pass
    found = shutil.which(name)
    if found:
        return [found]
    return [sys.executable, '-m', _MODULES[name]]


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, 'item'):
        return value.item()
    return value


def _node_params(node_name: str, files: Sequence[str | os.PathLike] | None,
                 extra: Mapping[str, Any] | None,
                 keys: Sequence[str] | None = None) -> dict[str, Any]:
    params = load_params(node_name, list(files) if files else None)
    if keys is not None:
        params = {k: v for k, v in params.items() if k in keys}
    for key, value in (extra or {}).items():
        node = params
        *parents, leaf = key.split('.')
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return _plain(params)


def write_params_file(path: Path, node_name: str, files: Sequence[str | os.PathLike] | None,
                      extra: Mapping[str, Any] | None = None,
                      keys: Sequence[str] | None = None) -> Path:
    """Write the parameters ``node_name`` gets from ``files`` (+ ``extra``) under ``/**``.

    ``keys`` keeps only those top-level names of what ``node_name`` gets (the experiment
    reads a few of the controller's sections and would warn about the others).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    params = _node_params(node_name, files, extra, keys)
    with open(path, 'w', encoding='utf-8') as fh:
        yaml.safe_dump({'/**': {'ros__parameters': params}}, fh, sort_keys=False)
    return path


def write_composed_params_file(path: Path, namespace: str,
                               nodes: Mapping[str, Mapping[str, Any] | None],
                               files: Sequence[str | os.PathLike] | None) -> Path:
    """Write one file for nodes sharing a process: a section per fully qualified node name.

    ``nodes`` maps each node name to its ``extra`` settings (see :func:`write_params_file`).
    """
    doc = {f'{namespace.rstrip("/")}/{name}': {
        'ros__parameters': _node_params(name, files, extra)} for name, extra in nodes.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'w', encoding='utf-8') as fh:
        yaml.safe_dump(doc, fh, sort_keys=False)
    return path


class NodeProcess:
    """One node in its own process (own session, so the caller decides how it stops)."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str], log_path: Path | None,
                 ) -> None:
        self.name = name
        self.argv = argv
        self.log_path = log_path
        # No log file: the process shares the caller's terminal output.
        if log_path is not None and log_path.exists():
            # A node restarted under the same label: keep its predecessor's log (the one that
            # holds what happened before a kill) next to the new one.
            log_path.replace(log_path.with_name(log_path.name + '.1'))
        self._log = open(log_path, 'wb') if log_path is not None else None
        self.popen = subprocess.Popen(argv, env=env, stdout=self._log,
                                      stderr=subprocess.STDOUT if self._log else None,
                                      start_new_session=True)

    @property
    def pid(self) -> int:
        """Process id."""
        return self.popen.pid

    def poll(self) -> int | None:
        """Return the exit code, None while running."""
        return self.popen.poll()

    def signal(self, sig: int) -> None:
        """Send a signal if still running."""
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(sig)

    def wait(self, timeout: float | None = None) -> int | None:
        """Wait for the exit code (None on timeout)."""
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def close(self) -> None:
        """Close the log file."""
        if self._log is not None:
            self._log.close()

    def output(self) -> str:
        """Return what the process printed so far (empty without a log file)."""
        if self.log_path is None or not self.log_path.exists():
            return ''
        return self.log_path.read_text(errors='replace')


class Graph:
    """A set of node processes started and stopped together (a context manager).

    ``stop()`` sends SIGINT (rclpy's handler: clean shutdown, nodes destroyed) in reverse
    start order, waits, then SIGTERM, then SIGKILL for anything still running.
    """

    def __init__(self, log_dir: Path | None = None, domain_id: int | None = None,
                 namespace: str = NAMESPACE, env_extra: Mapping[str, str] | None = None,
                 ) -> None:
        self.log_dir = Path(log_dir) if log_dir is not None else None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = ros_env(domain_id, env_extra)
        self.namespace = namespace
        self.procs: dict[str, NodeProcess] = {}

    @property
    def domain_id(self) -> int:
        """ROS_DOMAIN_ID of the graph."""
        return int(self.env['ROS_DOMAIN_ID'])

    def start(self, name: str, params_files: Sequence[str | os.PathLike] = (),
              params: Mapping[str, Any] | None = None, ros_args: Sequence[str] = (),
              label: str | None = None, args: Sequence[str] = ()) -> NodeProcess:
        """Start node ``name`` with parameter files, ``-p`` parameters and extra ros args.

        ``args`` are the executable's own arguments (before ``--ros-args``).
        """
        label = label or name
        argv = node_command(name) + list(args) + ['--ros-args', '-r',
                                                  f'__ns:={self.namespace}']
        for f in params_files:
            argv += ['--params-file', str(f)]
        for key, value in (params or {}).items():
            argv += ['-p', f'{key}:={_yaml_value(value)}']
        argv += list(ros_args)
        log = self.log_dir / f'{label}.log' if self.log_dir is not None else None
        proc = NodeProcess(label, argv, self.env, log)
        self.procs[label] = proc
        return proc

    def check_alive(self) -> None:
        """Raise GraphError naming any node that exited."""
        dead = {n: p.poll() for n, p in self.procs.items() if p.poll() is not None}
        if dead:
            details = '; '.join(f'{n} exited {rc}: {self.procs[n].output()[-800:]}'
                                for n, rc in dead.items())
            raise GraphError(f'node(s) exited: {details}')

    def stop(self, names: Sequence[str] | None = None, timeout: float = 5.0,
             ) -> dict[str, int | None]:
        """Stop nodes (all by default) cleanly; return their exit codes."""
        labels = list(names) if names is not None else list(self.procs)[::-1]
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 2.0),
                          (signal.SIGKILL, 2.0)):
            running = [n for n in labels if self.procs[n].poll() is None]
            if not running:
                break
            for n in running:
                self.procs[n].signal(sig)
            deadline = time.monotonic() + wait
            for n in running:
                self.procs[n].wait(max(0.0, deadline - time.monotonic()))
        codes = {n: self.procs[n].poll() for n in labels}
        for n in labels:
            self.procs[n].close()
        return codes

    def __enter__(self) -> Graph:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_yaml_value(v) for v in value) + ']'
    if isinstance(value, float):
        return repr(float(value))
    return str(value)


def start_sim_graph(graph: Graph, params_dir: Path, params_files=None, seed: int = 0,
                    plant_profile: str = 'realistic', formulation: str | None = None,
                    mode: str | None = None, initial_theta: float | None = None,
                    initial_tau=None, composed: bool = False) -> dict[str, NodeProcess]:
    """Start plant_sim, mpc_controller and (torque formulation) tension_loop.

    One process per node, or with ``composed`` all of them in one process on one executor
    (``tensegrity_mpc.nodes.composed``, labelled ``COMPOSED``).
    """
    plant_extra: dict[str, Any] = {'seed': int(seed), 'profile': plant_profile}
    if initial_theta is not None:
        plant_extra['initial_theta'] = float(initial_theta)
    if initial_tau is not None:
        plant_extra['initial_tau'] = [float(v) for v in initial_tau]
    if composed:
        nodes: dict[str, Any] = {'plant_sim': plant_extra,
                                 'mpc_controller': _controller_extra(formulation, mode)}
        if _formulation(params_files, formulation) != 'velocity':
            nodes['tension_loop'] = None
        f = write_composed_params_file(params_dir / 'composed.yaml', graph.namespace, nodes,
                                       params_files)
        return {COMPOSED: graph.start(COMPOSED, [f], args=list(nodes))}
    procs = {'plant_sim': graph.start('plant_sim', [write_params_file(
        params_dir / 'plant_sim.yaml', 'plant_sim', params_files, plant_extra)])}
    procs.update(_start_controller(graph, params_dir, params_files, formulation, mode))
    return procs


def unique_channel() -> str:
    """Return a python-can ``virtual`` channel name of its own for one graph."""
    return f'hw_{uuid.uuid4().hex[:12]}'


def hw_overrides(emulated: bool = True, channel: str | None = None, seed: int = 0,
                 plant_profile: str = 'realistic', initial_theta: float | None = None,
                 initial_tau=None, interface: str = 'socketcan', autostart: bool = True,
                 ) -> dict[str, Any]:
    """Return the ``-p`` overrides of ``hw_interface`` for the emulated or the real rig.

    Emulated: ``virtual`` bus on a channel of its own (``channel`` or a fresh one), the
    emulator's plant with ``seed``/``plant_profile`` at rest at ``initial_theta`` with
    ``|initial_tau|`` of pretension (the shipped experiments start in the null-space
    direction, ``tau = |tau| (cos theta/2, sin theta/2)``, which is what the emulator sets).
    Real: ``interface``/``channel`` (default socketcan ``can0``), no emulation.
    """
    params: dict[str, Any] = {'autostart': bool(autostart)}
    if emulated:
        params.update({'emulate_devices': True, 'interface': 'virtual',
                       'channel': channel or unique_channel(),
                       'emulation.seed': int(seed), 'emulation.profile': plant_profile})
        if initial_theta is not None:
            params['emulation.initial_theta'] = float(initial_theta)
        if initial_tau is not None:
            params['emulation.initial_tension'] = float(math.hypot(*map(float, initial_tau)))
    else:
        params.update({'emulate_devices': False, 'interface': interface,
                       'channel': channel or 'can0'})
    return params


def start_hw_graph(graph: Graph, params_dir: Path, params_files=None, emulated: bool = True,
                   seed: int = 0, plant_profile: str = 'realistic',
                   formulation: str | None = None, mode: str | None = None,
                   initial_theta: float | None = None, initial_tau=None,
                   channel: str | None = None, interface: str = 'socketcan',
                   autostart: bool = True) -> dict[str, NodeProcess]:
    """Start hw_interface (emulated devices or the real rig), mpc_controller, tension_loop.

    ``hw_interface`` takes the shipped ``hw.yaml`` as its defaults; the generated file holds
    what the caller's files give it, and the rig selection goes on the command line (``-p``),
    as doc/hardware.md shows.
    """
    over = hw_overrides(emulated, channel, seed, plant_profile, initial_theta, initial_tau,
                        interface, autostart)
    procs = {'hw_interface': graph.start(
        'hw_interface', [write_params_file(params_dir / 'hw_interface.yaml', 'hw_interface',
                                           params_files)], params=over)}
    procs['hw_interface'].channel = over['channel']
    procs.update(_start_controller(graph, params_dir, params_files, formulation, mode))
    return procs


def start_graph(graph: Graph, params_dir: Path, plant: str = 'sim', params_files=None,
                seed: int = 0, plant_profile: str = 'realistic', formulation: str | None = None,
                mode: str | None = None, initial_theta: float | None = None, initial_tau=None,
                channel: str | None = None, composed: bool = False) -> dict[str, NodeProcess]:
    """Start the rig side chosen by ``plant`` (one of PLANTS) and the controller.

    ``composed`` (``plant='sim'`` only): all nodes in one process, see start_sim_graph.
    """
    if plant not in PLANTS:
        raise ValueError(f'plant must be one of {PLANTS}, got {plant!r}')
    if plant == 'sim':
        return start_sim_graph(graph, params_dir, params_files, seed, plant_profile,
                               formulation, mode, initial_theta, initial_tau, composed)
    if composed:
        raise ValueError(f'composed runs the simulated graph only, not plant={plant!r}')
    return start_hw_graph(graph, params_dir, params_files, emulated=plant == 'hw-emulated',
                          seed=seed, plant_profile=plant_profile, formulation=formulation,
                          mode=mode, initial_theta=initial_theta, initial_tau=initial_tau,
                          channel=channel)


def _controller_extra(formulation: str | None, mode: str | None) -> dict[str, Any]:
    ctrl_extra: dict[str, Any] = {}
    if formulation is not None:
        ctrl_extra['formulation'] = formulation
    if mode is not None:
        ctrl_extra['mode'] = mode
    return ctrl_extra


def _formulation(params_files, formulation: str | None) -> str:
    ctrl_params = load_params('mpc_controller', list(params_files) if params_files else None)
    return formulation or ctrl_params.get('formulation', 'torque')


def _start_controller(graph: Graph, params_dir: Path, params_files, formulation: str | None,
                      mode: str | None) -> dict[str, NodeProcess]:
    ctrl_extra = _controller_extra(formulation, mode)
    procs = {'mpc_controller': graph.start('mpc_controller', [write_params_file(
        params_dir / 'mpc_controller.yaml', 'mpc_controller', params_files, ctrl_extra)])}
    if _formulation(params_files, formulation) != 'velocity':
        procs['tension_loop'] = graph.start('tension_loop', [write_params_file(
            params_dir / 'tension_loop.yaml', 'tension_loop', params_files)])
    return procs


# --- recording -------------------------------------------------------------------------------

def run_info(experiment: str | None, plant: str, ctrl: Mapping[str, Any], seed: int,
             plant_profile: str, exp=None, **more: Any) -> dict[str, Any]:
    """Return the ``run_info`` document of a recording (doc/recording.md).

    ``ctrl`` is the controller's parameters (``load_params('mpc_controller', files)`` with
    the run's formulation); ``exp`` the Experiment (duration, description, probe data).
    """
    from tensegrity_mpc.config import mechanism_from_params
    p, limits, ts = mechanism_from_params(dict(ctrl))
    info: dict[str, Any] = {
        'source': 'hardware' if plant == 'hw' else 'simulation',
        'plant': plant,
        'formulation': ctrl.get('formulation', 'torque'),
        'sample_time': ts,
        'plant_profile': None if plant == 'hw' else plant_profile,
        'seed': None if plant == 'hw' else int(seed),
        'mechanism': p.to_dict(),
        'limits': {'tau_min': limits.tau_min, 'tau_max': limits.tau_max},
        'mode': ctrl.get('mode'),
        'modes': list((ctrl.get('presets') or {}).keys()),
        'presets': ctrl.get('presets') or {},
        'controller': dict(ctrl),
        'runner': 'graph',
    }
    if experiment is not None:
        info['experiment'] = experiment
    if exp is not None:
        info.update({'duration': exp.duration, 'description': exp.description,
                     'extra': exp.extra, 'mode': exp.mode_at(0.0)})
    info.update(more)
    return _plain(info)


def start_recorder(graph: Graph, params_dir: Path, output: Path, info: Mapping[str, Any],
                   snapshot_nodes: Sequence[str] | None = None) -> NodeProcess:
    """Start the recorder node writing ``output`` with ``info`` as its run_info.

    ``run_info`` is a JSON string; it goes through a parameter file (a ``-p`` value would be
    parsed as YAML by rcl). An existing ``output`` is moved aside to ``output.N`` (the
    recorder refuses to overwrite a bag).
    """
    output = Path(output).resolve()
    if output.exists():
        n = 1
        while output.with_name(f'{output.name}.{n}').exists():
            n += 1
        output.rename(output.with_name(f'{output.name}.{n}'))
    output.parent.mkdir(parents=True, exist_ok=True)
    params: dict[str, Any] = {'output': str(output),
                              'run_info': json.dumps(_plain(dict(info)), sort_keys=True,
                                                     default=str)}
    if snapshot_nodes is not None:
        params['snapshot_nodes'] = list(snapshot_nodes)
    path = params_dir / 'recorder.yaml'
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'w', encoding='utf-8') as fh:
        yaml.safe_dump({'/**': {'ros__parameters': params}}, fh, sort_keys=False)
    proc = graph.start('recorder', [path])
    proc.bag = output
    return proc


def stop_recorder(graph: Graph, timeout: float = 30.0) -> int | None:
    """Stop the recorder with SIGINT and wait until it has closed its bag; return its code."""
    if 'recorder' not in graph.procs:
        return None
    return graph.stop(['recorder'], timeout=timeout)['recorder']


def snapshot_nodes_for(plant: str) -> list[str]:
    """Nodes whose parameters the recorder snapshots for a rig side."""
    rig = 'plant_sim' if plant == 'sim' else 'hw_interface'
    return ['mpc_controller', 'tension_loop', rig]


# --- experiments -----------------------------------------------------------------------------

def run_graph_experiment(name: str, out_dir: str | os.PathLike, seed: int = 0,
                         plant_profile: str = 'realistic', formulation: str | None = None,
                         params_files: Sequence[str] | None = None, record: bool = False,
                         progress: Progress | None = None, timeout: float | None = None,
                         domain_id: int | None = None, executor: str | None = None,
                         plant: str = 'sim', channel: str | None = None,
                         experiment_args: Mapping[str, Any] | None = None):
    """Run experiment ``name`` on a freshly started graph; return its RunLog.

    ``plant`` chooses the rig side: ``'sim'`` (plant_sim), ``'hw-emulated'`` (hw_interface
    with emulated CANopen drives and sensor board on a python-can ``virtual`` channel of its
    own, driven by the same plant model, seed and profile) or ``'hw'`` (the real rig over
    socketcan; the experiment starts from wherever the rig is). The rig side starts at the
    experiment's initial state, mpc_controller in the first phase's mode, then tension_loop,
    (``record``) the recorder and the ``experiment`` node, each its own process. When the
    experiment node has exited, the recorder gets SIGINT and is waited for (bag closed,
    ``OUT/bags/<name>/``), then the rest is stopped and the RunLog the node saved is loaded.
    Logs of every process go to ``out_dir/graph/<name>/``. Raises GraphError if a node dies,
    the experiment fails or the bag was not closed. ``experiment_args`` shorten a protocol
    (:func:`build_experiment`).

    With ``plant='hw-emulated'`` the emulated rig publishes its ground truth and applies the
    ``external_torque`` of ``stiffness_probe``, as plant_sim does; on the real rig
    (``'hw'``) the RunLog's ``theta_true``/``tau_true`` stay NaN.
    """
    from tensegrity_mpc.analysis.runlog import RunLog
    from tensegrity_mpc.config import mechanism_from_params

    if plant not in PLANTS:
        raise ValueError(f'plant must be one of {PLANTS}, got {plant!r}')
    out = Path(out_dir)
    work = out / 'graph' / name
    work.mkdir(parents=True, exist_ok=True)
    files = list(params_files) if params_files else None
    ctrl = load_params('mpc_controller', files)
    if formulation is not None:
        ctrl['formulation'] = formulation
    p, limits, ts = mechanism_from_params(ctrl)
    pre = float((ctrl.get('reference') or {}).get('pretension', 8.6))
    exp = build_experiment(name, p, limits, pre, experiment_args)
    env_extra = {'TENSEGRITY_EXECUTOR': executor} if executor else None
    npz = work / f'{name}.npz'
    if npz.exists():
        npz.unlink()
    source = 'hardware' if plant == 'hw' else 'simulation'
    graph = Graph(work, domain_id=domain_id, env_extra=env_extra)
    t_wall0 = time.monotonic()
    bag: Path | None = None
    recorder_rc: int | None = None
    rig_nodes: list[str] = []
    try:
        started = start_graph(graph, work, plant, files, seed, plant_profile, formulation,
                              mode=exp.mode_at(0.0), initial_theta=exp.theta0,
                              initial_tau=list(exp.tau0), channel=channel)
        rig_nodes = list(started)
        wait_for: list[str] = []
        if record:
            info = run_info(name, plant, ctrl, seed, plant_profile, exp,
                            **({'experiment_args': dict(experiment_args)}
                               if experiment_args else {}))
            if 'hw_interface' in started:
                info['can_channel'] = started['hw_interface'].channel
            rec = start_recorder(graph, work, out / 'bags' / name, info,
                                 snapshot_nodes_for(plant))
            bag = rec.bag
            wait_for.append('recorder')
        exp_extra: dict[str, Any] = {'experiment': name, 'output': str(npz.resolve()),
                                     'source': source}
        if formulation:
            exp_extra['formulation'] = formulation
        if wait_for:
            exp_extra['wait_for_nodes'] = ','.join(wait_for)
        if experiment_args:
            exp_extra['experiment_args'] = json.dumps(_plain(dict(experiment_args)))
        from tensegrity_mpc.experiments.node_params import CONTROLLER_KEYS, NODE_DEFAULTS
        exp_file = write_params_file(work / 'experiment.yaml', 'mpc_controller', files,
                                     exp_extra, keys=(*CONTROLLER_KEYS, *NODE_DEFAULTS))
        proc = graph.start('experiment', [exp_file])
        limit = timeout if timeout is not None else exp.duration + 90.0
        while True:
            rc = proc.poll()
            if rc is not None:
                break
            elapsed = time.monotonic() - t_wall0
            for n in rig_nodes + (['recorder'] if record else []):
                if graph.procs[n].poll() is not None:
                    raise GraphError(f'{n} exited with {graph.procs[n].poll()} during '
                                     f'{name}:\n{graph.procs[n].output()[-2000:]}')
            if elapsed > limit:
                raise GraphError(f'{name} did not finish within {limit:.0f} s')
            if progress is not None:
                progress(name, min(max(elapsed - 3.0, 0.0), exp.duration * 0.999),
                         exp.duration)
            time.sleep(0.25)
        # The experiment is over: close the bag first (while the graph still runs, so the
        # recorder's shutdown is not disturbed by vanishing publishers), then the rest.
        recorder_rc = stop_recorder(graph)
    finally:
        codes = graph.stop()
    if recorder_rc is not None:
        codes['recorder'] = recorder_rc
    if rc != 0 or not npz.exists():
        raise GraphError(f'experiment node for {name} exited with {rc}:\n'
                         f'{graph.procs["experiment"].output()[-3000:]}')
    if record and (recorder_rc != 0 or bag is None or not (bag / 'metadata.yaml').exists()):
        raise GraphError(f'recorder for {name} exited with {recorder_rc} and did not close '
                         f'{bag}:\n{graph.procs["recorder"].output()[-3000:]}')
    if progress is not None:
        progress(name, exp.duration, exp.duration)
    log = RunLog.load_npz(str(npz))
    log.meta.update({
        'controller': _plain(ctrl), 'plant': plant, 'plant_profile': plant_profile,
        'seed': seed, 'exit_codes': codes, 'wall_time_s': time.monotonic() - t_wall0,
        'ros_domain_id': graph.domain_id,
        'executor': executor or os.environ.get('TENSEGRITY_EXECUTOR', 'default'),
    })
    if bag is not None:
        log.meta['bag'] = str(bag)
    if 'hw_interface' in graph.procs:
        log.meta['can_channel'] = graph.procs['hw_interface'].channel
    if plant != 'hw':
        with contextlib.suppress(Exception):
            from tensegrity_sim.plant import Plant
            log.meta['plant_true_params'] = Plant.from_params(
                load_params('plant_sim', files), plant_profile, seed).true_params.to_dict()
    return log
