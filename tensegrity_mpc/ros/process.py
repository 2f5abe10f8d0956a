# SPDX-License-Identifier: Apache-2.0
"""A node process's entry point: executor, CPU pinning, real-time priority, signals, teardown.

What each setting does and why: doc/ros.md ("Executors", "Scheduling", "Stopping").
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
import faulthandler
import gc
import os
import signal
import sys
import threading
import time
import traceback
from typing import Any

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
import rclpy.logging
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from tensegrity_mpc.model import ConfigError
from tensegrity_mpc.ros import dds_profile
from tensegrity_mpc.ros.params import set_process_args, warn_unknown_overrides

# --- process entry point --------------------------------------------------------------------

EXECUTORS = ('single', 'events')


def make_executor(kind: str):
    """Return an executor: 'single' (SingleThreadedExecutor) or 'events' (EventsExecutor)."""
    if kind == 'single':
        return SingleThreadedExecutor()
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    raise ValueError(f'unknown executor {kind!r}; known: {EXECUTORS}')


def executor_kind() -> str:
    """Return the executor selected by TENSEGRITY_EXECUTOR (default: DEFAULT_EXECUTOR)."""
    return os.environ.get('TENSEGRITY_EXECUTOR', DEFAULT_EXECUTOR)


DEFAULT_EXECUTOR = 'events'   # measured in doc/ros.md


# Control-path nodes: real-time scheduling and locked memory by default (as ros2_control's
# controller manager); every other process (experiment, recorder) stays SCHED_OTHER.
RT_NODES = frozenset({'plant_sim', 'hw_interface', 'mpc_controller', 'tension_loop'})
DEFAULT_RT_PRIORITY = 50    # ros2_control's default; below the kernel's IRQ threads (50 on RT)
# The experiment logs every sample and sends the simulated external torque per sample: it
# runs real-time too, 10 below the loop, so that the loop always comes first but a busy
# machine does not starve the run's record (it lost 10 % of the samples otherwise).
OBSERVER_NODES = frozenset({'experiment'})
OBSERVER_BELOW = 10
_OFF = ('', '0', 'off', 'false', 'no')

# What raise_priority applied in this process (a node puts it in its diagnostics).
SCHEDULING: dict[str, Any] = {'policy': 'SCHED_OTHER', 'priority': 0, 'memory_locked': False,
                              'refused': ''}


def _mlockall() -> None:
    """Lock this process's memory (MCL_CURRENT | MCL_FUTURE); OSError if refused."""
    import ctypes
    import resource
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if os.geteuid() != 0 and soft != resource.RLIM_INFINITY:
        # Locked with a finite limit, every allocation beyond it would fail later.
        raise OSError(f'RLIMIT_MEMLOCK is {soft // 1024} KiB, not unlimited')
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(1 | 2) != 0:      # MCL_CURRENT | MCL_FUTURE
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def raise_priority(env: Mapping[str, str] | None = None,
                   nodes: Sequence[str] = ()) -> str:
    """Apply the scheduling of a process; return what was applied ('' for nothing).

    A process running a control-path node (:data:`RT_NODES`: plant_sim, hw_interface,
    mpc_controller, tension_loop) asks for SCHED_FIFO at ``TENSEGRITY_RT_PRIORITY``
    (default :data:`DEFAULT_RT_PRIORITY`; ``0`` or ``off`` turns it off) and locks its memory
    (``TENSEGRITY_MLOCK``, default on with real-time scheduling; ``0`` turns it off). The
    experiment node (:data:`OBSERVER_NODES`) gets the same, ``OBSERVER_BELOW`` lower. Other
    processes get SCHED_FIFO only when ``TENSEGRITY_RT_PRIORITY`` is set for them. Refused
    (no root, CAP_SYS_NICE or ``rtprio`` / ``memlock`` in limits.conf), the process says so in
    one line on stderr and runs on at normal priority. ``TENSEGRITY_NICE=-10``: a lower nice
    value. Call it before ``rclpy.init``: Linux schedules threads, and the DDS threads inherit
    from the thread that creates them. The result is kept in :data:`SCHEDULING`.
    """
    env = os.environ if env is None else env
    done = []
    refused = []
    control = bool(RT_NODES & set(nodes))
    observer = not control and bool(OBSERVER_NODES & set(nodes))
    nice = env.get('TENSEGRITY_NICE')
    if nice:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, int(nice))
            done.append(f'nice {int(nice)}')
        except (OSError, ValueError) as exc:
            refused.append(f'nice {nice}: {exc}')
    rt_text = env.get('TENSEGRITY_RT_PRIORITY')
    if rt_text is None:
        rt_text = str(DEFAULT_RT_PRIORITY) if control or observer else ''
    rt = 0
    if rt_text.strip().lower() not in _OFF:
        try:
            rt = int(rt_text)
            if observer and 1 <= rt <= 99:
                rt = max(1, rt - OBSERVER_BELOW)
            if not 1 <= rt <= 99:
                raise ValueError(f'TENSEGRITY_RT_PRIORITY must be 1-99 or off, got {rt_text!r}')
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt))
            done.append(f'SCHED_FIFO {rt}')
            SCHEDULING.update(policy='SCHED_FIFO', priority=rt)
        except (OSError, ValueError) as exc:
            refused.append(f'SCHED_FIFO {rt_text}: {exc}')
            rt = 0
    if rt and env.get('TENSEGRITY_MLOCK', '1').strip().lower() not in _OFF:
        try:
            _mlockall()
            done.append('memory locked')
            SCHEDULING['memory_locked'] = True
        except OSError as exc:
            refused.append(f'mlockall: {exc}')
    who = ', '.join(nodes) or os.path.basename(sys.argv[0] or 'process')
    if refused:
        SCHEDULING['refused'] = '; '.join(refused)
        print(f'{who}: real-time scheduling refused ({SCHEDULING["refused"]}); running on '
              f'with {", ".join(done) or "normal priority"} (a rig needs rtprio and memlock in '
              '/etc/security/limits.conf, see README "Real-time scheduling")', file=sys.stderr)
    elif done:
        print(f'{who}: {", ".join(done)}', file=sys.stderr)
    return ', '.join(done)


class OffThePath:
    """Run work that is not on a sample's path one SCHED_FIFO level below the loop.

    Such work (the MPC's linearisation for the next sample, after the set-point is out)
    would otherwise keep its core at the loop's priority, FIFO-equal to the tension loop and
    the plant, until done: on two cores both of them waited for it (0.4 -> 1.0 ms median
    from the command's publication to the plant, ``bench.loop_latency --prepare-ahead``).
    One level below, any loop thread that becomes runnable takes the core from it at once,
    while a normal process still cannot (at SCHED_OTHER a CPU hog delayed it past the next
    sample: 22 -> 319 missed periods in 60 s). At priority 1, or in a thread that is not
    SCHED_FIFO, the work runs as it is. If the thread cannot return to its priority, it
    stays one level below and ``refused`` says why.
    """

    def __init__(self) -> None:
        self._fifo: tuple[os.sched_param, os.sched_param] | None = None
        self._checked = False
        self.refused = ''

    @property
    def lowers(self) -> bool:
        """Whether work runs below the loop here (SCHED_FIFO > 1; checked once, then kept)."""
        if not self._checked:
            # The executor's thread: its scheduling is set before rclpy.init and stays.
            self._checked = True
            if hasattr(os, 'sched_getscheduler') and os.sched_getscheduler(0) == os.SCHED_FIFO:
                prio = os.sched_getparam(0).sched_priority
                if prio > os.sched_get_priority_min(os.SCHED_FIFO):
                    self._fifo = (os.sched_param(prio), os.sched_param(prio - 1))
        return self._fifo is not None

    def __call__(self, fn: Callable[[], Any]) -> Any:
        """Return ``fn()``, run one SCHED_FIFO level lower if this thread is SCHED_FIFO > 1."""
        if not self.lowers:
            return fn()
        own, below = self._fifo
        os.sched_setscheduler(0, os.SCHED_FIFO, below)
        try:
            return fn()
        finally:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, own)
            except OSError as exc:
                self._fifo = None
                self.refused = (f'back to SCHED_FIFO {own.sched_priority} refused: {exc}')


def scheduling_status() -> dict[str, Any]:
    """Return the scheduling of this process for diagnostics (policy, priority, mlock)."""
    out = {'scheduling': SCHEDULING['policy'], 'rt_priority': SCHEDULING['priority'],
           'memory_locked': SCHEDULING['memory_locked'],
           'scheduling_refused': SCHEDULING['refused']}
    out.update(cpu_wait_status())
    return out


def cpu_wait_status(task: str = '/proc/thread-self') -> dict[str, float]:
    """Return how long this thread waited for a CPU so far (diagnostics; {} if unknown).

    ``runqueue_wait_ms``: runnable but not running, in the guest's run queue (other
    processes of this machine had the CPU; ``/proc/<task>/schedstat``);
    ``involuntary_switches``: times it was preempted. Host steal time is not in either: a
    stolen vCPU looks like a running one from inside the guest (see
    ``analysis.loop_quality.read_host_cpu``).
    """
    out: dict[str, float] = {}
    try:
        with open(f'{task}/schedstat') as f:
            out['runqueue_wait_ms'] = round(int(f.read().split()[1]) / 1e6, 3)
        with open(f'{task}/status') as f:
            for line in f:
                if line.startswith('nonvoluntary_ctxt_switches:'):
                    out['involuntary_switches'] = int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return out


CONTROLLER_NODES = frozenset({'mpc_controller'})


def _parse_cpu_list(text: str) -> set[int]:
    """Return the CPUs of a list like ``0``, ``0,2`` or ``0-3`` (raise ValueError if not one)."""
    cpus: set[int] = set()
    for part in text.split(','):
        part = part.strip()
        lo, sep, hi = part.partition('-')
        if not lo.strip().isdigit() or (sep and not hi.strip().isdigit()):
            raise ValueError(f'not a CPU list: {text!r} (give e.g. 0, 0,2 or 0-3)')
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise ValueError(f'not a CPU list: {text!r} ({part} runs backwards)')
        cpus.update(range(a, b + 1))
    return cpus


def affinity_for(spec: str, nodes: Sequence[str], allowed: Iterable[int]) -> set[int] | None:
    """Return the CPUs a process running ``nodes`` is pinned to by ``spec`` (None: unpinned).

    ``spec`` (``TENSEGRITY_CPUS``):

    * ``''`` or ``off``: no pinning;
    * ``split``: the MPC on a core of its own (the highest allowed CPU), every other process
      (plant, tension loop, recorder, hardware interface, unnamed ones) on the other allowed
      CPUs; a process holding both kinds (composed) stays unpinned, and so does everything
      on a single CPU;
    * a CPU list (``1``, ``0-1``): this process on those CPUs;
    * ``node=CPUS;node=CPUS;...`` (e.g. ``mpc_controller=1;plant_sim=0;tension_loop=0``):
      per node; a process runs on the union of its nodes' CPUs, unpinned if none is named.

    Only CPUs in ``allowed`` (the process's current affinity) are used; a spec that leaves
    none raises ValueError, as does a malformed one.
    """
    spec = spec.strip()
    allowed_set = set(allowed)
    if spec in ('', 'off'):
        return None
    if spec == 'split':
        if len(allowed_set) < 2:
            return None
        ctrl = {max(allowed_set)}
        kinds = {n in CONTROLLER_NODES for n in nodes} or {False}
        if len(kinds) > 1:
            return None
        return ctrl if kinds == {True} else allowed_set - ctrl
    if '=' in spec:
        want: set[int] = set()
        for item in filter(None, (i.strip() for i in spec.split(';'))):
            name, sep, cpus = item.partition('=')
            if not sep or not name.strip():
                raise ValueError(f'TENSEGRITY_CPUS item {item!r} is not node=CPUS')
            if name.strip() in nodes:
                want |= _parse_cpu_list(cpus)
        if not want:
            return None
    else:
        want = _parse_cpu_list(spec)
    got = want & allowed_set
    if not got:
        raise ValueError(f'TENSEGRITY_CPUS={spec!r} leaves no CPU of the allowed '
                         f'{sorted(allowed_set)}')
    return got


def pin_cpus(nodes: Sequence[str], env: Mapping[str, str] | None = None) -> str:
    """Pin this process to the CPUs ``TENSEGRITY_CPUS`` gives ``nodes`` (see affinity_for).

    Call it before ``rclpy.init`` so that the DDS threads inherit it. A malformed spec or
    one this machine cannot follow is reported on stderr and changes nothing (a node is
    better unpinned than not running). Return what was applied ('' for nothing).
    """
    env = os.environ if env is None else env
    spec = env.get('TENSEGRITY_CPUS', '')
    if not spec or not hasattr(os, 'sched_setaffinity'):
        return ''
    try:
        cpus = affinity_for(spec, nodes, os.sched_getaffinity(0))
        if cpus is None:
            return ''
        os.sched_setaffinity(0, cpus)
    except (OSError, ValueError) as exc:
        print(f'CPU affinity unchanged: {exc}', file=sys.stderr)
        return ''
    return 'CPUs ' + ','.join(str(c) for c in sorted(cpus))


def freeze_startup_objects() -> None:
    """Exclude everything alive now from the cyclic garbage collector.

    After start-up a node holds ~50k long-lived objects (numpy, scipy, rclpy, the MPC); every
    full collection walks all of them (~10-20 ms, in the middle of a period). Frozen, a full
    collection sees only what was allocated since, and the per-message garbage is young.
    No ``gc.collect()`` first: it would stall the executor for those 10-20 ms just after
    plant_sim's timer started, and plant_sim's catch-up turns the burst of ticks after such a
    stall into stamps that run a period ahead of the clock for good (the start-up garbage
    frozen with the rest is a few kB).
    """
    gc.freeze()


def run_node(factory: Callable[[], Node], args: list[str] | None = None,
             name: str | None = None) -> int:
    """Init rclpy, build the node, spin until Ctrl-C/SIGTERM/shutdown, clean up; return 0.

    The shape of ``demo_nodes_py`` talker's main. rclpy's own signal handlers turn SIGINT and
    SIGTERM into a context shutdown, so bringup can stop its children with SIGTERM and they
    still destroy their nodes. A node with a ``done`` future (the experiment) ends the spin
    when it completes; its ``exit_code`` attribute becomes the return value. A ConfigError
    while building the node, or a parameter value rclpy refuses (out of its range, wrong
    type), is reported on one line and returns 2.
    """
    return run_nodes([factory], args, None if name is None else [name], exiting=True)


_STOP: threading.Event | None = None      # the process's stop request (stop_on_signals)


def stop_requested() -> bool:
    """Return True once SIGINT/SIGTERM asked this process to stop (see stop_on_signals).

    For a callback that blocks for long (hw_interface configuring the drives at autostart):
    the spin loop only sees the request when the callback returns.
    """
    return _STOP is not None and _STOP.is_set()


TEARDOWN_TIMEOUT = 10.0     # s a stopping process may take to tear down (env overrides)
STARTUP_DUMP = 60.0         # s after which a process still starting dumps its tracebacks


class _SignalStop(threading.Event):
    """Set by SIGINT/SIGTERM; ``restore()`` puts the previous handlers back.

    The stop contract of every node process (run_node, run_nodes, the recorder), as rclpy's
    own handler has it:

    * SIGINT is idempotent. A Ctrl-C in the terminal running ``ros2 launch`` reaches every
      process of the group and launch then forwards its own SIGINT to each node: the second
      one must not interrupt the teardown the first one started (a KeyboardInterrupt inside
      ``destroy_node`` left the drives without their quick stop and the bag unclosed).
    * The first SIGINT or SIGTERM stops the spin; the nodes are destroyed, then the context
      is shut down, and the process exits 0.
    * A SIGTERM after the stop was requested (launch escalates to it ``sigterm_timeout``,
      5 s, after its SIGINT) means the teardown hangs: the process ends at once, killed by
      SIGTERM (exit -15), without waiting for the rest of the teardown.
    * The teardown is bounded anyway (:func:`teardown_guard`, ``TEARDOWN_TIMEOUT``).
    """

    def __init__(self) -> None:
        global _STOP
        super().__init__()
        self.signals: list[int] = []
        self._previous = {sig: signal.signal(sig, self._on_signal)
                          for sig in (signal.SIGINT, signal.SIGTERM)}
        _STOP = self

    def _on_signal(self, signum, frame) -> None:
        self.signals.append(signum)
        if not self.is_set():
            self.set()
            return
        if signum == signal.SIGTERM:
            _die_now('SIGTERM during teardown: exiting without finishing it', signum)
        # a repeated SIGINT: the stop is already under way

    def restore(self) -> None:
        """Put the previous handlers back; after a SIGINT stop, SIGINT stays ignored.

        A process that a Ctrl-C stopped is on its way out: launch's forwarded SIGINT can
        still come after the teardown (between here and the interpreter's exit), and must
        not turn a clean exit 0 into a KeyboardInterrupt (exit -2).
        """
        global _STOP
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        if signal.SIGINT in self.signals:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        if _STOP is self:
            _STOP = None


def _die_now(why: str, signum: int | None = None) -> None:
    """End the process at once (a hung teardown): by ``signum`` at its default, else exit 1."""
    try:
        os.write(2, f'[{os.path.basename(sys.argv[0] or "node")}] {why}\n'.encode())
    except OSError:
        pass
    if signum is not None:
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
    os._exit(1)


def _env_seconds(name: str, default: float) -> float:
    try:
        return float(os.environ.get(name, default))
    except ValueError:
        return default


class teardown_guard:  # noqa: N801 - used as a context manager, named like one
    """Bound the teardown of a stopping process: ``with teardown_guard(): destroy...``.

    Past ``TEARDOWN_TIMEOUT`` s (env ``TENSEGRITY_TEARDOWN_TIMEOUT``) a watchdog thread
    prints that the teardown hangs and ends the process with exit 1: a stuck driver or DDS
    call cannot keep a node alive for good when nobody escalates to SIGTERM / SIGKILL.

    That watchdog is Python and needs the GIL, which a C call stuck while holding it (a DDS
    destructor, a driver's ioctl) never gives back. ``HARD_MARGIN`` s later, faulthandler's
    own watchdog (a C thread, no GIL) prints every thread's traceback and ends the process
    with exit 1. ``through_exit`` leaves that one armed after the block, over the interpreter's
    exit (joins of non-daemon threads, atexit handlers): for a process's main, never for a
    caller that goes on living (a test calling run_nodes in-process).
    """

    HARD_MARGIN = 1.0

    def __init__(self, timeout: float | None = None, through_exit: bool = False) -> None:
        if timeout is None:
            timeout = _env_seconds('TENSEGRITY_TEARDOWN_TIMEOUT', TEARDOWN_TIMEOUT)
        self.timeout = timeout
        self.through_exit = through_exit
        self._timer: threading.Timer | None = None

    def __enter__(self) -> teardown_guard:
        if self.timeout > 0:
            self._timer = threading.Timer(
                self.timeout, _die_now, (f'teardown did not finish within {self.timeout:g} s '
                                         '(TENSEGRITY_TEARDOWN_TIMEOUT): exiting',))
            self._timer.daemon = True
            self._timer.start()
            faulthandler.dump_traceback_later(self.timeout + self.HARD_MARGIN, exit=True)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._timer is not None:
            self._timer.cancel()
            if not self.through_exit:
                faulthandler.cancel_dump_traceback_later()


def report_crashes() -> None:
    """Have a fatal signal (SIGSEGV, SIGABRT, ...) print every thread's Python traceback.

    A node process that crashes in C (rclpy, the DDS, a driver) otherwise leaves only
    "process has died [exit code -11]" in the launch log: not which thread was where. The
    signal is then raised again, so the exit status still says what killed it.
    """
    if not faulthandler.is_enabled():
        faulthandler.enable(all_threads=True)


def end_process(code: int) -> None:
    """End a node process whose teardown finished: flush the output, ``os._exit(code)``.

    Everything the process owns is closed by then (nodes destroyed, the bag closed, the
    context shut down, ROS logging finalised). What an ordinary exit would still run is the
    interpreter's finalisation and the native libraries' static destructors (rcl, Fast DDS):
    hw_interface once died there with SIGSEGV on a Ctrl-C (exit -11 in a fresh-clone suite,
    1 of ~100 stops, no Python traceback although faulthandler was on, so after its
    finalisation), and launch reported a clean stop as "process has died". Nothing of ours
    runs there, and a thread left behind cannot hold the exit either.
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):
            pass
    os._exit(code)


def stop_on_signals() -> _SignalStop:
    """Take SIGINT and SIGTERM from rclpy: an Event the spin loop checks (see run_nodes).

    With rclpy's own handlers (``rclpy.init`` without ``SignalHandlerOptions.NO``) the
    context went down first, while the executor could still be inside a callback: a publish
    there logged a FATAL "context is invalid" on most Ctrl-C, and a node's ``destroy_node``
    could no longer publish (the experiment's release of the external torque). Here the spin
    ends, the nodes are destroyed, then the context is shut down. What repeated signals do:
    :class:`_SignalStop`.
    """
    return _SignalStop()


def shutdown_follows(wait: float = 0.5, poll: float = 0.01) -> bool:
    """Return True if rclpy's context is, or within ``wait`` s becomes, shut down."""
    deadline = time.monotonic() + wait
    while rclpy.ok():
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll)
    return True


GRAPH_SETTLE = 0.2     # s the graph anchor outlives the process's nodes


def graph_anchor() -> Node:
    """Return the hidden node that keeps this process's DDS participant until the last.

    rmw_fastrtps deletes the participant with the last node, right after announcing that
    node's end on ``ros_discovery_info``; the participant's removal reaches a ros2 daemon by
    another socket and thread. When the daemon (rmw_dds_common's GraphCache) handled the
    removal before announcements still queued from the destroyed entities, one of those put
    the participant back with its node, for good: ``ros2 node list`` went on listing a node
    that had ended (upstream ros2/ros2#1413; here 1 in 6-14 stops of ``ros2 launch``).
    Destroyed ``GRAPH_SETTLE`` s (env ``TENSEGRITY_GRAPH_SETTLE``) after the real nodes, the
    anchor is the one whose end races the removal, and all it can leave is an empty
    participant. Hidden (``ros2 node list -a`` shows it), no services, no rosout, and blind to
    the command line, whose ``__node`` remap would rename it.
    """
    return Node(f'_graph_anchor_{os.getpid()}', use_global_arguments=False,
                start_parameter_services=False, enable_rosout=False)


def _let_the_graph_hear_it() -> None:
    time.sleep(max(0.0, _env_seconds('TENSEGRITY_GRAPH_SETTLE', GRAPH_SETTLE)))


def run_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None,
              names: Sequence[str] | None = None, exiting: bool = False,
              realtime: bool = True) -> int:
    """Run several nodes in one process on one executor (composition); see :func:`run_node`.

    The nodes are built in order and destroyed in reverse order. The spin ends when any
    node's ``done`` future completes; the exit code is the first non-zero ``exit_code``.
    ``names`` (the nodes' names) select the CPUs of ``TENSEGRITY_CPUS`` (:func:`pin_cpus`).
    ``exiting``: the process ends after this (a main): faulthandler reports a crash
    (:func:`report_crashes`), and after the teardown the process ends at once with the code
    (:func:`end_process`) instead of returning it. ``realtime=False``: no
    :func:`raise_priority` (the recorder).
    """
    pin_cpus(list(names or ()))
    if realtime:
        raise_priority(nodes=list(names or ()))
    dds_profile.apply()     # the shipped Fast DDS profile unless the user set one
    stop = stop_on_signals()
    if exiting:
        report_crashes()
    args = args if args is not None else sys.argv
    set_process_args(args)
    if exiting:
        # A start that hangs (DDS, a driver) is killed by nobody: after STARTUP_DUMP s every
        # thread's traceback goes to stderr (the process runs on), so the log says where.
        faulthandler.dump_traceback_later(_env_seconds('TENSEGRITY_STARTUP_DUMP', STARTUP_DUMP),
                                          exit=False)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    nodes: list[Node] = []
    executor = None
    anchor = None
    try:
        anchor = graph_anchor()
        for factory in factories:
            try:
                nodes.append(factory())
            except ValueError as exc:
                # A value the node's own classes refuse while it is built (a parameter out of
                # what the model allows): the same one-line report as a ConfigError. Only
                # here: a ValueError while running is a bug and keeps its traceback.
                raise ConfigError(str(exc)) from None
            warn_unknown_overrides(nodes[-1])
        if len(nodes) > 1:
            # Nodes sharing the thread may arrange their work among themselves.
            for node in nodes:
                hook = getattr(node, 'composed_with', None)
                if hook is not None:
                    hook(nodes)
        executor = make_executor(executor_kind())
        for node in nodes:
            executor.add_node(node)
        dones = [d for d in (getattr(n, 'done', None) for n in nodes) if d is not None]
        freeze_startup_objects()
        if exiting:
            faulthandler.cancel_dump_traceback_later()
        # spin_once in a loop rather than spin(): rclpy's EventsExecutor.spin() (Jazzy) does
        # not return on SIGINT/SIGTERM; spin_once does, for both executors.
        while not stop.is_set() and rclpy.ok() and not any(d.done() for d in dones):
            try:
                executor.spin_once(timeout_sec=0.1)
            except RuntimeError:
                # EventsExecutor may raise from a callback interrupted by shutdown, a moment
                # before rclpy.ok() turns False (seen once on SIGTERM in a loaded test run:
                # "Unable to convert call argument '0' to Python object", exit 1).
                if stop.is_set() or shutdown_follows():
                    break
                raise
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ConfigError, ParameterException) as exc:
        # A parameter file or -p value the node refuses (range, type, cross-check): one line
        # naming the value, no traceback.
        print(f'configuration error: {exc}', file=sys.stderr)
        return 2
    finally:
        # Teardown after a requested stop: a failure here (seen once in ~20 loaded runs, at
        # the executor's shutdown) must not skip the remaining steps or turn a clean run into
        # exit 1; it is printed with its traceback for the log.
        steps = [getattr(executor, 'shutdown', None)]
        steps += [getattr(n, 'destroy_node', None) for n in reversed(nodes)]
        if anchor is not None:
            steps += [_let_the_graph_hear_it, anchor.destroy_node]
        with teardown_guard(through_exit=exiting):
            for step in steps + [rclpy.try_shutdown]:
                if step is None:
                    continue
                try:
                    step()
                except Exception:  # noqa: BLE001 - teardown goes on, the traceback is printed
                    print('teardown error (ignored):', file=sys.stderr)
                    traceback.print_exc()
        stop.restore()
    codes = [int(getattr(n, 'exit_code', 0)) for n in nodes]
    code = next((c for c in codes if c != 0), 0)
    if exiting:
        end_process(code)
    return code
