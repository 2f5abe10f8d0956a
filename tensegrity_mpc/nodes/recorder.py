# SPDX-License-Identifier: Apache-2.0
"""``recorder`` node: record the package's topics into a rosbag2 MCAP bag (no ros2 CLI needed).

Raw subscriptions into a bounded queue, a writer thread into
:class:`tensegrity_mpc.analysis.bag_io.BagWriter`, periodic flushes so that a SIGKILL loses at
most ``flush_period``; run information and parameter snapshots in the bag. All of it:
doc/recording.md.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
import queue
import sys
import threading
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.exceptions import InvalidNodeNameException
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.serialization import serialize_message
from rclpy.validate_node_name import validate_node_name
from std_msgs.msg import String

from tensegrity_mpc.analysis.bag_io import (
    BagError,
    BagWriter,
    CUSTOM_DATA_RUN_INFO,
    CUSTOM_DATA_STATS,
    RUN_INFO_TOPIC,
    TOPICS,
    TopicSpec,
)
from tensegrity_mpc.model import ConfigError
from tensegrity_mpc.ros import qos
from tensegrity_mpc.ros._threads import limit_blas_threads
from tensegrity_mpc.ros.names import QOS

STOP = object()


def _qos(kind: str) -> Any:
    # Subscriber side: the publishers' QoS (ros.names.QOS) and deep enough that a slow
    # executor turn does not overwrite samples in the DDS queue.
    return qos.profile(kind, depth=max(100, QOS[kind].depth))


def _ranged(description: str, lo: float, hi: float) -> ParameterDescriptor:
    d = ParameterDescriptor(description=description, read_only=True)
    if isinstance(lo, int):
        d.integer_range = [IntegerRange(from_value=lo, to_value=int(hi), step=0)]
    else:
        d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    return d


def _msg_class(msgtype: str) -> Any:
    import importlib
    pkg, _, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


def _default_output() -> str:
    return str(Path('bags') / dt.datetime.now().strftime('%Y%m%d-%H%M%S'))


class Recorder(Node):
    """Record the package's topics into one MCAP bag."""

    def __init__(self, node_name: str = 'recorder', namespace: str = '/tensegrity',
                 **node_kw: Any) -> None:
        super().__init__(node_name, namespace=namespace, **node_kw)
        from tensegrity_mpc.ros.params import apply_override_order
        apply_override_order(self)          # -p and later files win (doc/ros.md)
        desc = ParameterDescriptor
        out = self.declare_parameter(
            'output', _default_output(),
            desc(description='bag directory to create (must not exist)',
                 read_only=True)).value
        # Ranges are checked by rclpy when the parameter file is applied: a queue size of 0
        # would be unbounded and a flush period <= 0 stops the writer thread (the bag is lost).
        qsize = self.declare_parameter(
            'queue_size', 20000,
            _ranged('messages buffered between callbacks and the writer thread', 1,
                    10_000_000)).value
        self._flush_period = float(self.declare_parameter(
            'flush_period', 0.5,
            _ranged('seconds between MCAP chunk flushes (loss window on SIGKILL)', 0.01,
                    60.0)).value)
        run_info = self.declare_parameter(
            'run_info', '{}',
            desc(description='JSON object describing the run (experiment, seed, ...)',
                 read_only=True)).value
        # '' entries are skipped: `-p snapshot_nodes:="['']"` is how a command line says
        # none (an empty list has no type there)
        self._snapshot_nodes = [n for n in self.declare_parameter(
            'snapshot_nodes', ['mpc_controller', 'tension_loop', 'plant_sim'],
            desc(description='nodes (in this namespace) whose parameters go into the bag',
                 read_only=True)).value if n]
        for name in self._snapshot_nodes:
            try:
                validate_node_name(name)
            except InvalidNodeNameException as exc:
                raise ConfigError(f'snapshot_nodes: {name!r} is not a node name '
                                  f'({exc})') from None
        try:
            info = json.loads(run_info)
            if not isinstance(info, dict):
                raise ValueError('not an object')
        except ValueError as exc:
            raise ConfigError(f'run_info must be a JSON object, got {run_info!r} '
                              f'({exc})') from None
        ns = self.get_namespace().rstrip('/')
        # resolve the package's topics in this node's namespace (remappable defaults)
        self._specs = [TopicSpec(s.name.replace('/tensegrity', ns, 1)
                                 if s.name.startswith('/tensegrity/') else s.name,
                                 s.msgtype, s.qos) for s in TOPICS]
        self._run_info_topic = RUN_INFO_TOPIC.replace('/tensegrity', ns, 1)
        try:
            self._bag = BagWriter(out, self._specs,
                                  {CUSTOM_DATA_RUN_INFO: json.dumps(info, sort_keys=True)})
        except BagError as exc:
            raise ConfigError(str(exc)) from None
        self.output = self._bag.path
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=int(qsize))
        self.received: dict[str, int] = {s.name: 0 for s in self._specs}
        self.dropped: dict[str, int] = {s.name: 0 for s in self._specs}
        self._error: str | None = None
        self._enqueue(self._run_info_topic, serialize_message(String(data=json.dumps(info))))
        self._writer = threading.Thread(target=self._write_loop, name='bag-writer',
                                        daemon=True)
        self._writer.start()
        self._subs = [
            self.create_subscription(_msg_class(s.msgtype), s.name,
                                     self._callback(s.name), _qos(s.qos), raw=True)
            for s in self._specs]
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics)
        self._pending: dict[str, Any] = {}
        self._snapped: set[str] = set()
        self._snap_timer = self.create_timer(0.5, self._snapshot)
        self._closed = False
        self.get_logger().info(f'recording {len(self._specs)} topics into {self.output}')

    # --- receiving (executor thread) -----------------------------------------------------
    def _callback(self, topic: str) -> Any:
        def cb(data: bytes) -> None:
            self._enqueue(topic, data)
        return cb

    def _enqueue(self, topic: str, data: bytes) -> None:
        self.received[topic] += 1
        try:
            self._queue.put_nowait((topic, time.time_ns(), data))
        except queue.Full:
            self.dropped[topic] += 1

    # --- writing (writer thread) ---------------------------------------------------------
    def _write_loop(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=self._flush_period)
            except queue.Empty:
                item = None
            if item is STOP:
                break
            try:
                if item is not None:
                    self._bag.write(*item)
                if time.monotonic() - last_flush >= self._flush_period:
                    self._bag.flush()
                    last_flush = time.monotonic()
            except Exception as exc:  # noqa: BLE001 - keep draining, report the failure
                if self._error is None:
                    self._error = f'{type(exc).__name__}: {exc}'

    # --- parameter snapshots -------------------------------------------------------------
    def _snapshot(self) -> None:
        ns = self.get_namespace().rstrip('/') or ''
        present = {f'{n_ns.rstrip("/")}/{n}' for n, n_ns in
                   self.get_node_names_and_namespaces()}
        for name in self._snapshot_nodes:
            full = f'{ns}/{name}'
            if full in self._snapped or full in self._pending or full not in present:
                continue
            client = self.create_client(ListParameters, f'{full}/list_parameters')
            if not client.service_is_ready():
                self.destroy_client(client)
                continue
            fut = client.call_async(ListParameters.Request())
            self._pending[full] = (client, None)
            fut.add_done_callback(lambda f, full=full: self._listed(full, f))

    def _listed(self, full: str, fut: Any) -> None:
        client, _ = self._pending.get(full, (None, None))
        if client is not None:
            self.destroy_client(client)
        res = fut.result()
        if res is None:
            self._pending.pop(full, None)
            return
        names = list(res.result.names)
        getter = self.create_client(GetParameters, f'{full}/get_parameters')
        self._pending[full] = (getter, names)
        fut2 = getter.call_async(GetParameters.Request(names=names))
        fut2.add_done_callback(lambda f, full=full: self._got(full, f))

    def _got(self, full: str, fut: Any) -> None:
        getter, names = self._pending.pop(full, (None, []))
        if getter is not None:
            self.destroy_client(getter)
        res = fut.result()
        if res is None:
            return
        params = {}
        for n, v in zip(names, res.values, strict=False):
            val = parameter_value_to_python(v)
            params[n] = list(val) if isinstance(val, (list, tuple)) else val
        self._snapped.add(full)
        doc = {'node': full, 'parameters': params}
        self._enqueue(self._run_info_topic,
                      serialize_message(String(data=json.dumps(doc, default=str))))

    # --- status ----------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Return received / dropped counts per topic and the queue depth."""
        return {'received': dict(self.received), 'dropped': dict(self.dropped),
                'queue_depth': self._queue.qsize(), 'error': self._error}

    def _publish_diagnostics(self) -> None:
        dropped = sum(self.dropped.values())
        st = DiagnosticStatus()
        st.level = (DiagnosticStatus.ERROR if self._error else
                    DiagnosticStatus.WARN if dropped else DiagnosticStatus.OK)
        st.name = f'{self.get_fully_qualified_name()}: bag'
        st.hardware_id = str(self.output)
        st.message = self._error or (f'{dropped} dropped' if dropped else 'recording')
        st.values = [KeyValue(key='received', value=str(sum(self.received.values()))),
                     KeyValue(key='dropped', value=str(dropped)),
                     KeyValue(key='queue_depth', value=str(self._queue.qsize()))]
        # per topic: the experiment node waits for these before it starts a recorded run
        st.values += [KeyValue(key=f'received {t}', value=str(n))
                      for t, n in self.received.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self._diag_pub.publish(arr)

    def close(self) -> None:
        """Drain the queue and close the bag (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._queue.put(STOP)
        self._writer.join()
        self._bag.set_custom_data(CUSTOM_DATA_STATS, json.dumps(self.stats()))
        self._bag.close()
        dropped = sum(self.dropped.values())
        self.get_logger().info(
            f'closed {self.output}: {sum(self._bag.counts.values())} messages written, '
            f'{dropped} dropped')

    def destroy_node(self) -> None:
        """Close the bag, then destroy the node."""
        self.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """Run the recorder until Ctrl-C / SIGTERM, then close the bag (in destroy_node)."""
    limit_blas_threads()
    from tensegrity_mpc.ros.process import run_nodes
    # The nodes' own spin loop and teardown: the events executor (half the CPU of a
    # SingleThreadedExecutor here, which lost every other sample under one busy loop), its
    # shutdown races caught, each teardown step run. Never real-time: a recorder must not
    # take the CPU from the loop it records, whatever TENSEGRITY_RT_PRIORITY says.
    sys.exit(run_nodes([Recorder], args, ['recorder'], exiting=True, realtime=False))


if __name__ == '__main__':
    main()
