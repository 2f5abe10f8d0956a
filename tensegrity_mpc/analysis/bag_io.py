# SPDX-License-Identifier: Apache-2.0
"""rosbag2 (MCAP) bags of this package <-> RunLogs, with no ROS needed.

Writing (:class:`BagWriter`, used by the ``recorder`` node): a rosbag2 directory with one
``<name>.mcap`` file and, on a clean close, ``metadata.yaml``, laid out as Jazzy's rosbag2
writes them (metadata version 9; each MCAP channel's metadata has ``offered_qos_profiles`` and
``topic_type_hash``; Jazzy message definitions and RIHS01 type hashes from ``rosbags``'
typesys; all CRCs; written with the ``mcap`` library's Writer). The open MCAP chunk is
closed and flushed to the file every ``flush_period`` seconds, so a recorder killed with
SIGKILL leaves an MCAP file whose complete chunks are all readable; only its summary
section, footer and ``metadata.yaml`` are missing. :func:`recover` turns such an
*unfinished* bag into a complete one; :func:`bag_to_runlogs` reads unfinished bags
transparently (through a patched temporary copy), so ``tensegrity-analyse`` works on them as
they are.

Reading (:func:`bag_to_runlogs`): series are aligned on the ``joint_states`` stamps (the sample
times). ``step_info`` and ``ground_truth`` carry the measurement stamp and are matched on it;
un-stamped topics (commands, stiffness) are held from their arrival until the next sample
arrives (the command computed from sample k arrives before sample k+1). The reference is
sampled like the nodes do (linear interpolation from its header stamp, first point before,
last point held). Phases: a reference with cable joints is stiffness modulation from its
start; a theta-only reference is tracking while it moves and hold once it stops; a switch of
the MPC mode to ``stiffness`` (mode topic or parameter event) starts the stiffness phase too.

Errors are :class:`BagError` with a message that names the bag and what is wrong.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import struct
import tempfile
from typing import Any, NamedTuple
import zlib

import numpy as np

from tensegrity_mpc.analysis.runlog import (
    PHASE_HOLD,
    PHASE_STIFFNESS,
    PHASE_TRACKING,
    PHASES,
    RunLog,
)
from tensegrity_mpc.ros.names import JOINT_NAMES, NAMESPACE, QOS

RUN_INFO_TOPIC = f'{NAMESPACE}/run_info'
CUSTOM_DATA_RUN_INFO = 'tensegrity.run_info'
CUSTOM_DATA_STATS = 'tensegrity.recorder_stats'
STIFFNESS_MODE = 'stiffness'

MCAP_MAGIC = b'\x89MCAP0\r\n'


class BagError(Exception):
    """A bag cannot be read or written: not a bag, corrupted, truncated, empty, wrong topics."""


class TopicSpec(NamedTuple):
    """One recorded topic: full name, rosbag2 message type and the QoS kind of its publisher."""

    name: str
    msgtype: str
    qos: str   # 'sensor', 'command', 'latched', 'info', 'default', 'parameter_events'


# The package's topics (doc/ARCHITECTURE.md), in the default namespace.
TOPICS: tuple[TopicSpec, ...] = (
    TopicSpec(f'{NAMESPACE}/joint_states', 'sensor_msgs/msg/JointState', 'sensor'),
    TopicSpec(f'{NAMESPACE}/plant_sim/ground_truth', 'sensor_msgs/msg/JointState', 'sensor'),
    TopicSpec(f'{NAMESPACE}/reference', 'trajectory_msgs/msg/JointTrajectory', 'latched'),
    TopicSpec(f'{NAMESPACE}/tension_setpoint', 'std_msgs/msg/Float64MultiArray', 'command'),
    TopicSpec(f'{NAMESPACE}/motor_velocity_command', 'std_msgs/msg/Float64MultiArray',
              'command'),
    TopicSpec(f'{NAMESPACE}/hw_interface/motor_velocity_applied', 'sensor_msgs/msg/JointState',
              'info'),
    TopicSpec(f'{NAMESPACE}/plant_sim/motor_velocity_applied', 'sensor_msgs/msg/JointState',
              'info'),
    TopicSpec(f'{NAMESPACE}/stiffness', 'std_msgs/msg/Float64', 'command'),
    TopicSpec(f'{NAMESPACE}/external_torque', 'std_msgs/msg/Float64', 'command'),
    TopicSpec(f'{NAMESPACE}/mpc_controller/mode', 'std_msgs/msg/String', 'latched'),
    TopicSpec(f'{NAMESPACE}/mpc_controller/step_info', 'std_msgs/msg/Float64MultiArray',
              'info'),
    TopicSpec(RUN_INFO_TOPIC, 'std_msgs/msg/String', 'latched'),
    TopicSpec('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', 'default'),
    TopicSpec('/parameter_events', 'rcl_interfaces/msg/ParameterEvent', 'parameter_events'),
)
REQUIRED_SUFFIX = '/joint_states'


def _typestore() -> Any:
    from rosbags.typesys import get_typestore, Stores
    return get_typestore(Stores.ROS2_JAZZY)


# --- writing -------------------------------------------------------------------------------

_INF = {'sec': 9223372036, 'nsec': 854775807}   # rosbag2's infinite QoS duration
ROS_DISTRO = 'jazzy'          # the message definitions and type hashes are Jazzy's
BAG_VERSION = 9               # rosbag2 metadata version of Jazzy (rosbag2_storage 0.26)


def _qos(kind: str) -> list[dict[str, Any]]:
    """Offered QoS profiles of a topic's publisher (ros.names.QOS), rosbag2's v9 layout."""
    spec = QOS.get(kind, QOS['default'])
    return [{'history': 'keep_last', 'depth': spec.depth,
             'reliability': spec.reliability, 'durability': spec.durability,
             'deadline': dict(_INF), 'lifespan': dict(_INF), 'liveliness': 'automatic',
             'liveliness_lease_duration': dict(_INF),
             'avoid_ros_namespace_conventions': False}]


def _qos_from_rosbags(profiles: Sequence[Any]) -> list[dict[str, Any]]:
    """Convert rosbags' Qos objects (as its reader returns them) to rosbag2's v9 layout."""
    def t(x: Any) -> dict[str, int]:
        return {'sec': int(x.sec), 'nsec': int(x.nsec)}
    return [{'history': q.history.name.lower(), 'depth': int(q.depth),
             'reliability': q.reliability.name.lower(),
             'durability': q.durability.name.lower(), 'deadline': t(q.deadline),
             'lifespan': t(q.lifespan), 'liveliness': q.liveliness.name.lower(),
             'liveliness_lease_duration': t(q.liveliness_lease_duration),
             'avoid_ros_namespace_conventions': bool(q.avoid_ros_namespace_conventions)}
            for q in profiles]


def _yaml(doc: Any) -> str:
    import yaml
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=False, width=1 << 30,
                          allow_unicode=True).rstrip('\n')


def type_hash(msgtype: str, typestore: Any = None) -> str:
    """Return the REP-2011 type hash (``RIHS01_<sha256 hex>``) of a Jazzy message type.

    It is what rclpy reports as a publisher's ``topic_type_hash`` and what rosbag2 stores as
    the topic's ``type_description_hash`` (computed by rosbags' typesys from the type
    descriptions of its Jazzy store; test_bag_io checks it against the ``.json`` type
    descriptions installed with the message packages, test_recorder against rclpy).
    """
    ts = typestore or _typestore()
    return str(ts.hash_rihs01(msgtype))


class Channel(NamedTuple):
    """A topic as a bag stores it: the MCAP channel, its schema and the rosbag2 metadata."""

    name: str
    msgtype: str
    msgdef: str                 # schema data: the message definition with its dependencies
    msgdef_encoding: str        # 'ros2msg' or 'ros2idl'
    type_hash: str              # RIHS01_..., '' if unknown (as rosbag2 writes it then)
    qos: list[dict[str, Any]]   # offered QoS profiles, rosbag2 version-9 layout
    serialization_format: str = 'cdr'


def channel(spec: TopicSpec, typestore: Any = None) -> Channel:
    """Return the bag channel of one of the package's topics (Jazzy definitions and hash)."""
    ts = typestore or _typestore()
    try:
        msgdef, _ = ts.generate_msgdef(spec.msgtype, ros_version=2)
    except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds for unknown types
        raise BagError(f'unknown message type {spec.msgtype!r} for {spec.name}: {exc}') \
            from None
    return Channel(spec.name, spec.msgtype, msgdef, 'ros2msg', type_hash(spec.msgtype, ts),
                   _qos(spec.qos))


CHUNK_SIZE = 768 * 1024      # the MCAP C++ library's default chunk size, as rosbag2 uses it


def _mcap_writer_module() -> Any:
    """Return ``mcap.writer``, or raise BagError when the ``mcap`` package (>= 1.6) is missing."""
    import importlib
    try:
        writer = importlib.import_module('mcap.writer')
    except ImportError as exc:
        raise BagError(f"writing bags needs the 'mcap' package (pip install 'mcap>=1.6'): "
                       f'{exc}') from None
    if not hasattr(writer.Writer, 'flush'):     # public since mcap 1.6
        raise BagError("writing bags needs 'mcap>=1.6' (Writer.flush); pip install -U mcap")
    return writer


def _mcap_writer(stream: Any) -> Any:
    """Return a started ``mcap.writer.Writer`` (profile ``ros2``) on an open binary stream.

    Options: uncompressed chunks of :data:`CHUNK_SIZE` (rosbag2's default storage preset),
    chunk, message and metadata indexes (no attachment index: a bag has no attachments),
    every CRC (chunk ``uncompressed_crc``, data section, summary). The library keeps
    registered schemas and channels in the open chunk and writes a chunk only when it holds
    messages, so they reach the file with the first messages and ``flush`` never writes an
    empty chunk (test_bag_io checks both, and a flush before the first message).
    """
    m = _mcap_writer_module()
    writer = m.Writer(stream, chunk_size=CHUNK_SIZE, compression=m.CompressionType.NONE,
                      index_types=m.IndexType.CHUNK | m.IndexType.MESSAGE | m.IndexType.METADATA,
                      enable_crcs=True, enable_data_crcs=True)
    writer.start(profile='ros2', library=f'tensegrity_mpc bag_io; {m.LIBRARY_IDENTIFIER}')
    return writer


class BagWriter:
    """A rosbag2 MCAP bag being written, with periodic chunk flushes for crash safety.

    The layout is rosbag2's (Jazzy): each MCAP channel's metadata has ``offered_qos_profiles``
    and ``topic_type_hash`` (what ``ros2 bag reindex`` reads back), the file ends with a
    ``rosbag2`` metadata record, a summary and the footer, all CRCs are written (the ``mcap``
    library's Writer, :func:`_mcap_writer`), and ``metadata.yaml`` (version 9) lists each
    topic with its QoS and ``type_description_hash``.

    Not thread-safe: one thread (the recorder's writer thread) calls everything.

    Args:
        path: bag directory to create (must not exist).
        topics: topics to register, in this order (channel ids 1..n): the package's
            :class:`TopicSpec` (Jazzy definitions) or ready :class:`Channel` s.
        custom_data: ``custom_data`` strings of ``metadata.yaml``.

    """

    def __init__(self, path: str | Path, topics: Sequence[TopicSpec | Channel] = TOPICS,
                 custom_data: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
        ts = _typestore()
        channels = [t if isinstance(t, Channel) else channel(t, ts) for t in topics]
        names = [c.name for c in channels]
        if len(set(names)) != len(names):
            raise BagError(f'cannot create bag {self.path}: a topic is listed twice ({names})')
        if self.path.exists():
            raise BagError(f'cannot create bag {self.path}: it exists')
        _mcap_writer_module()       # a missing library: a clear error, and no directory left
        self._file = None
        try:
            self.path.mkdir(parents=True)
            self.mcap_path = self.path / f'{self.path.name}.mcap'
            self._file = self.mcap_path.open('xb')
            self._mcap = _mcap_writer(self._file)
        except OSError as exc:
            if self._file is not None:
                self._file.close()
            raise BagError(f'cannot create bag {self.path}: {exc}') from None
        self._custom = dict(custom_data or {})
        self.channels: dict[str, Channel] = {}
        self._ids: dict[str, int] = {}
        schemas: dict[tuple[str, str], int] = {}
        for c in channels:
            key = (c.msgtype, c.msgdef)
            if key not in schemas:
                schemas[key] = self._mcap.register_schema(c.msgtype, c.msgdef_encoding,
                                                          c.msgdef.encode('utf-8'))
            self._ids[c.name] = self._mcap.register_channel(
                c.name, c.serialization_format, schemas[key],
                {'offered_qos_profiles': _yaml(c.qos), 'topic_type_hash': c.type_hash})
            self.channels[c.name] = c
        self.counts: dict[str, int] = dict.fromkeys(self.channels, 0)
        self._first_ns: int | None = None
        self._last_ns = 0
        self._closed = False

    def write(self, topic: str, stamp_ns: int, data: bytes | memoryview) -> None:
        """Append one CDR-serialised message received at ``stamp_ns`` (ns, log time)."""
        # log times must not go backwards: an unindexed (recovered) MCAP is read in file order
        stamp_ns = max(int(stamp_ns), self._last_ns)
        self._last_ns = stamp_ns
        # sequence 0 and publish time = log time, as rosbag2 writes them
        self._mcap.add_message(self._ids[topic], stamp_ns, data, stamp_ns)
        if self._first_ns is None:
            self._first_ns = stamp_ns
        self.counts[topic] += 1

    def set_custom_data(self, key: str, value: str) -> None:
        """Set a ``custom_data`` entry of metadata.yaml (written at close)."""
        self._custom[str(key)] = str(value)

    def flush(self) -> None:
        """Close the open MCAP chunk and push it to the OS (survives SIGKILL of the writer).

        Nothing is written while no message came since the last flush: the schemas and
        channels reach the file with the first chunk of messages, as rosbag2 writes them.
        """
        if not self._closed:
            self._mcap.flush()

    def metadata(self) -> dict[str, Any]:
        """Return the bag's rosbag2 metadata (version 9), as metadata.yaml holds it."""
        n = sum(self.counts.values())
        # rosbag2 keeps its initial time_point::max() as the start of a bag without messages
        start = self._first_ns if self._first_ns is not None else 2 ** 63 - 1
        duration = self._last_ns - start if n else 0
        rel = self.mcap_path.name
        topics = [{'topic_metadata': {'name': c.name, 'type': c.msgtype,
                                      'serialization_format': c.serialization_format,
                                      'offered_qos_profiles': c.qos,
                                      'type_description_hash': c.type_hash},
                   'message_count': self.counts[c.name]} for c in self.channels.values()]
        return {'version': BAG_VERSION, 'storage_identifier': 'mcap',
                'duration': {'nanoseconds': duration},
                'starting_time': {'nanoseconds_since_epoch': start},
                'message_count': n, 'topics_with_message_count': topics,
                'compression_format': '', 'compression_mode': '',
                'relative_file_paths': [rel],
                'files': [{'path': rel, 'starting_time': {'nanoseconds_since_epoch': start},
                           'duration': {'nanoseconds': duration}, 'message_count': n}],
                'custom_data': dict(self._custom), 'ros_distro': ROS_DISTRO}

    def close(self) -> None:
        """Write the MCAP summary and footer, then metadata.yaml (idempotent)."""
        if self._closed:
            return
        self._closed = True
        meta = self.metadata()
        # as rosbag2_storage_mcap's update_metadata: the metadata in the MCAP file too, after
        # the last chunk (the library's add_metadata alone would put it before the open one)
        try:
            self._mcap.flush()
            self._mcap.add_metadata('rosbag2', {'serialized_metadata': _yaml(meta)})
            self._mcap.finish()
        finally:
            self._file.close()
        tmp = self.path / '.metadata.yaml.tmp'
        tmp.write_text(_yaml({'rosbag2_bagfile_information': meta}) + '\n', encoding='utf-8')
        tmp.replace(self.path / 'metadata.yaml')


# --- reading: raw access ---------------------------------------------------------------------

class RawMessage(NamedTuple):
    """One message of a bag, CDR-serialised."""

    topic: str
    msgtype: str
    log_ns: int
    data: bytes


def find_mcap(path: Path) -> Path | None:
    """Return the MCAP file of a bag directory (or the file itself), None if there is none."""
    if path.is_file():
        return path if path.suffix == '.mcap' else None
    files = sorted(path.glob('*.mcap'))
    return files[0] if files else None


def is_unfinished(path: str | Path) -> bool:
    """Tell whether a bag was not closed (no metadata.yaml or no MCAP footer)."""
    path = Path(path)
    mcap = find_mcap(path)
    if mcap is None:
        return False
    if path.is_dir() and not (path / 'metadata.yaml').exists():
        return True
    with mcap.open('rb') as f:
        size = f.seek(0, 2)
        if size < len(MCAP_MAGIC) * 2:
            return True
        f.seek(-len(MCAP_MAGIC), 2)
        return f.read() != MCAP_MAGIC


def _complete_prefix(mcap: Path) -> int:
    """Return the byte length of the whole top-level records at the start of an MCAP file."""
    with mcap.open('rb') as f:
        if f.read(8) != MCAP_MAGIC:
            raise BagError(f'{mcap} is not an MCAP file (bad magic)')
        end = f.seek(0, 2)
        pos = 8
        while pos + 9 <= end:
            f.seek(pos)
            op, length = struct.unpack('<BQ', f.read(9))
            if op in (0x00, 0x02) or pos + 9 + length > end:   # footer or cut-off record
                break
            pos += 9 + length
            if op == 0x0F:   # data end: the summary follows
                break
        return pos


def _patched_copy(mcap: Path, tmpdir: Path) -> Path:
    """Copy the complete records of an unfinished MCAP and close it with data end + footer."""
    n = _complete_prefix(mcap)
    out = tmpdir / mcap.name
    crc = 0
    with mcap.open('rb') as src, out.open('wb') as dst:
        remaining = n
        while remaining:
            buf = src.read(min(remaining, 1 << 20))
            if not buf:
                break
            dst.write(buf)
            crc = zlib.crc32(buf, crc)
            remaining -= len(buf)
        dst.write(struct.pack('<BQI', 0x0F, 4, crc))             # data end
        dst.write(struct.pack('<BQQQI', 0x02, 20, 0, 0, 0))      # footer, no summary
        dst.write(MCAP_MAGIC)
    return out


# What rosbags raises on damaged input: its ReaderError, and plain errors from parsing random
# bytes (lengths that overflow, short reads, failed decompression).
_READ_ERRORS = (Exception,)


def _why(exc: BaseException) -> str:
    text = str(exc)
    return text if type(exc).__name__ == 'ReaderError' else f'{type(exc).__name__}: {text}'


def _open_reader(mcap_or_dir: Path) -> Any:
    from rosbags.rosbag2 import Reader
    try:
        reader = Reader(mcap_or_dir)
        reader.open()
    except _READ_ERRORS as exc:
        raise BagError(f'cannot read bag {mcap_or_dir}: {_why(exc)}') from None
    return reader


class _Opened:
    """A bag opened for reading: a finished bag as is, an unfinished one via a patched copy."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        if not self.path.exists():
            raise BagError(f'{self.path} does not exist')
        mcap = find_mcap(self.path)
        if self.path.is_dir() and mcap is None:
            what = ('an empty directory' if not any(self.path.iterdir())
                    else 'a directory with no .mcap file')
            raise BagError(f'{self.path} is not a rosbag2 MCAP bag ({what})')
        if mcap is None:
            raise BagError(f'{self.path} is not a rosbag2 MCAP bag (expected a directory or '
                           f'a .mcap file)')
        if mcap.stat().st_size == 0:
            raise BagError(f'bag {self.path} is empty ({mcap.name} has 0 bytes)')
        self.unfinished = is_unfinished(self.path)
        self.metadata = self._metadata()
        if self.unfinished:
            self._tmp = tempfile.TemporaryDirectory(prefix='tensegrity-bag-')
            target = _patched_copy(mcap, Path(self._tmp.name))
        else:
            target = self.path
        try:
            self.reader = _open_reader(target)
        except BagError:
            self.close()
            raise

    def _metadata(self) -> dict[str, Any]:
        meta = self.path / 'metadata.yaml' if self.path.is_dir() else None
        if meta is None or not meta.exists():
            return {}
        import yaml
        try:
            doc = yaml.safe_load(meta.read_text(encoding='utf-8')) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise BagError(f'cannot read {meta}: {exc}') from None
        return doc.get('rosbag2_bagfile_information', {}) if isinstance(doc, dict) else {}

    def close(self) -> None:
        reader = getattr(self, 'reader', None)
        if reader is not None and reader.is_open:
            reader.close()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> _Opened:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def custom_data(path: str | Path) -> dict[str, str]:
    """Return the ``custom_data`` of a finished bag's metadata.yaml ({} if none)."""
    with _Opened(path) as bag:
        return dict(bag.metadata.get('custom_data') or {})


def iter_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
    """Yield the raw messages of a bag in log-time order (optionally only some topics)."""
    with _Opened(path) as bag:
        conns = [c for c in bag.reader.connections if topics is None or c.topic in set(topics)]
        try:
            for conn, ns, data in bag.reader.messages(connections=conns):
                yield RawMessage(conn.topic, conn.msgtype, ns, bytes(data))
        except _READ_ERRORS as exc:
            raise BagError(f'bag {bag.path} is corrupted: {_why(exc)}') from None


def topic_counts(path: str | Path) -> dict[str, int]:
    """Return the number of messages per topic."""
    counts: dict[str, int] = defaultdict(int)
    for m in iter_messages(path):
        counts[m.topic] += 1
    return dict(counts)


def recover(path: str | Path, out: str | Path | None = None) -> Path:
    """Rewrite an unfinished bag (recorder killed) as a complete bag; return its path.

    The complete MCAP chunks are kept, a cut-off last record is dropped; the new bag (default
    ``<path>.recovered``) has a summary, a footer and metadata.yaml, so ``ros2 bag info``,
    Foxglove and indexed readers open it.
    """
    path = Path(path)
    out = Path(out) if out is not None else path.with_name(path.name + '.recovered')
    ts = _typestore()
    with _Opened(path) as bag:
        channels = []
        for c in bag.reader.connections:
            fmt = 'ros2idl' if c.msgdef.data.startswith('=' * 80 + '\nIDL: ') else 'ros2msg'
            channels.append(Channel(c.topic, c.msgtype, c.msgdef.data, fmt,
                                    _known_hash(ts, c.msgtype, c.msgdef.data),
                                    _qos_from_rosbags(c.ext.offered_qos_profiles),
                                    c.ext.serialization_format))
        writer = BagWriter(out, channels, {'tensegrity.recovered_from': str(path)})
        try:
            for c, ns, data in bag.reader.messages():
                writer.write(c.topic, ns, data)
        except _READ_ERRORS as exc:
            raise BagError(f'bag {path} is corrupted: {_why(exc)}') from None
        finally:
            writer.close()
    return out


def _known_hash(ts: Any, msgtype: str, msgdef: str) -> str:
    """Return a recovered channel's type hash: Jazzy's if its schema is Jazzy's, else ''."""
    try:
        if ts.generate_msgdef(msgtype, ros_version=2)[0] == msgdef:
            return type_hash(msgtype, ts)
    except Exception:  # noqa: BLE001, S110 - a type rosbags does not know: hash unknown
        pass
    return ''


# --- reading: RunLogs ------------------------------------------------------------------------

def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


@dataclass
class _Reference:
    log_ns: int
    start_ns: int          # header stamp; 0 = from receipt
    names: tuple[str, ...]
    times: np.ndarray      # (n,) s
    pos: np.ndarray        # (n, m)

    def sample(self, t_rel: np.ndarray, joint: str) -> np.ndarray:
        if joint not in self.names:
            return np.full(t_rel.shape, np.nan)
        col = self.pos[:, self.names.index(joint)]
        return np.interp(t_rel, self.times, col)

    def motion_end(self) -> float:
        """Time since start (s) from which the positions no longer change."""
        moving = np.any(np.abs(self.pos - self.pos[-1]) > 1e-12, axis=1)
        if not np.any(moving):
            return 0.0
        return float(self.times[int(np.flatnonzero(moving)[-1]) + 1])


@dataclass
class _Series:
    """Decoded content of one bag, before alignment."""

    js_stamp: list[int] = field(default_factory=list)
    js_log: list[int] = field(default_factory=list)
    js_pos: list[list[float]] = field(default_factory=list)
    js_tau: list[list[float]] = field(default_factory=list)
    gt: dict[int, tuple[float, float, float]] = field(default_factory=dict)  # theta, tau1, tau2
    # hw_interface's commands as sent with each SYNC: stamp (ns) -> pulley velocities (rad/s)
    applied: dict[int, tuple[float, float]] = field(default_factory=dict)
    refs: list[_Reference] = field(default_factory=list)
    held: dict[str, tuple[list[int], list[Any]]] = field(
        default_factory=lambda: defaultdict(lambda: ([], [])))
    step: dict[float, tuple[float, float, float, float]] = field(default_factory=dict)
    modes: list[tuple[int, str]] = field(default_factory=list)
    run_info: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    param_events: list[dict[str, Any]] = field(default_factory=list)
    topics: set[str] = field(default_factory=set)


def _ordered(names: Sequence[str], values: Sequence[float]) -> list[float] | None:
    names = list(names)
    if sorted(names) != sorted(JOINT_NAMES) or len(values) != len(names):
        return None
    return [float(values[names.index(j)]) for j in JOINT_NAMES]


def _param_value(v: Any) -> Any:
    # rcl_interfaces/ParameterValue: type 1 bool, 2 int, 3 double, 4 string, 5..9 arrays
    pick = {1: 'bool_value', 2: 'integer_value', 3: 'double_value', 4: 'string_value',
            5: 'byte_array_value', 6: 'bool_array_value', 7: 'integer_array_value',
            8: 'double_array_value', 9: 'string_array_value'}.get(int(v.type))
    if pick is None:
        return None
    val = getattr(v, pick)
    if isinstance(val, np.ndarray):
        return val.tolist()
    if isinstance(val, (list, tuple)):
        return list(val)
    return val


def _decode(path: Path) -> _Series:
    ts = _typestore()
    s = _Series()
    suffix = {spec.name.rsplit(NAMESPACE, 1)[-1]: spec for spec in TOPICS}

    def kind(topic: str) -> str:
        for key in sorted(suffix, key=len, reverse=True):
            if topic.endswith(key):
                return key
        return topic

    for m in iter_messages(path):
        s.topics.add(m.topic)
        k = kind(m.topic)
        if k not in suffix:
            continue
        try:
            msg = ts.deserialize_cdr(m.data, m.msgtype)
        except Exception as exc:  # noqa: BLE001 - any decoding failure means a corrupted bag
            raise BagError(f'bag {path}: cannot decode a {m.msgtype} message on {m.topic} '
                           f'({type(exc).__name__}: {exc})') from None
        if k == '/joint_states':
            pos = _ordered(msg.name, msg.position)
            eff = _ordered(msg.name, msg.effort)
            if pos is None or eff is None:
                continue
            s.js_stamp.append(_stamp_ns(msg.header.stamp))
            s.js_log.append(m.log_ns)
            s.js_pos.append(pos)
            s.js_tau.append(eff[1:])
        elif k == '/plant_sim/ground_truth':
            pos = _ordered(msg.name, msg.position)
            eff = _ordered(msg.name, msg.effort)
            if pos is not None and eff is not None:
                s.gt[_stamp_ns(msg.header.stamp)] = (pos[0], eff[1], eff[2])
        elif k == '/reference':
            if not msg.points or not msg.joint_names:
                continue
            times = np.array([_stamp_ns(p.time_from_start) * 1e-9 for p in msg.points])
            try:
                pos = np.array([list(p.positions) for p in msg.points], dtype=float)
                pos = pos.reshape(len(msg.points), len(msg.joint_names))
            except ValueError:
                continue
            s.refs.append(_Reference(m.log_ns, _stamp_ns(msg.header.stamp),
                                     tuple(msg.joint_names), times, pos))
        elif k in ('/hw_interface/motor_velocity_applied', '/plant_sim/motor_velocity_applied'):
            if len(msg.velocity) == 2 and np.all(np.isfinite(msg.velocity)):
                s.applied[_stamp_ns(msg.header.stamp)] = (float(msg.velocity[0]),
                                                          float(msg.velocity[1]))
        elif k in ('/tension_setpoint', '/motor_velocity_command'):
            if len(msg.data) == 2:
                s.held[k][0].append(m.log_ns)
                s.held[k][1].append(np.asarray(msg.data, dtype=float))
        elif k in ('/stiffness', '/external_torque'):
            s.held[k][0].append(m.log_ns)
            s.held[k][1].append(float(msg.data))
        elif k == '/mpc_controller/step_info':
            d = np.asarray(msg.data, dtype=float)
            if d.size >= 4:
                # d[0] is a float of ~1e9 s (0.2 us resolution): matched to the nearest
                # sample stamp later, not on exact ns
                s.step[float(d[0])] = (d[1], d[2], d[3], d[4] if d.size > 4 else 0.0)
        elif k == '/mpc_controller/mode':
            s.modes.append((m.log_ns, str(msg.data)))
        elif k == '/run_info':
            try:
                doc = json.loads(msg.data)
            except ValueError:
                continue
            if isinstance(doc, dict):
                s.run_info.append((m.log_ns, doc))
        elif k == '/parameter_events':
            for p in list(msg.new_parameters) + list(msg.changed_parameters):
                ev = {'log_ns': m.log_ns, 'node': str(msg.node), 'name': str(p.name),
                      'value': _param_value(p.value)}
                s.param_events.append(ev)
                if (p.name == 'mode' and str(msg.node).endswith('mpc_controller')
                        and isinstance(ev['value'], str)):
                    s.modes.append((m.log_ns, ev['value']))
    s.modes.sort(key=lambda x: x[0])
    return s


def _merge_run_info(s: _Series, bag_meta: Mapping[str, Any]) -> dict[str, Any]:
    info: dict[str, Any] = {}
    cd = (bag_meta.get('custom_data') or {}).get(CUSTOM_DATA_RUN_INFO)
    if cd:
        try:
            doc = json.loads(cd)
            if isinstance(doc, dict):
                info.update(doc)
        except ValueError:
            pass
    nodes: dict[str, Any] = {}
    for _, doc in s.run_info:
        if 'node' in doc and 'parameters' in doc:   # parameter snapshot of one node
            nodes[str(doc['node'])] = doc['parameters']
        else:
            info.update(doc)
    if nodes:
        info['node_parameters'] = nodes
        ctrl = next((v for k, v in nodes.items() if k.endswith('mpc_controller')), None)
        if isinstance(ctrl, dict):
            info.setdefault('controller', ctrl)
            if 'formulation' in ctrl:
                info.setdefault('formulation', ctrl['formulation'])
            mech = {k.split('.', 1)[1]: v for k, v in ctrl.items()
                    if k.startswith('mechanism.')}
            if mech:
                info.setdefault('mechanism', mech)
            lim = {k.split('.', 1)[1]: v for k, v in ctrl.items() if k.startswith('limits.')}
            if {'tau_min', 'tau_max'} <= set(lim):
                info.setdefault('limits', lim)
            if 'sample_time' in ctrl:
                info.setdefault('sample_time', ctrl['sample_time'])
    return info


def _held(log_times: np.ndarray, ev_ns: list[int], values: list[Any], width: int) -> np.ndarray:
    """Value of an un-stamped topic per sample: the last one that arrived before the next sample.

    The command computed from sample k arrives between sample k and sample k+1.
    """
    n = log_times.size
    out = np.full((n, width) if width > 1 else (n,), np.nan)
    if not ev_ns:
        return out
    ev = np.asarray(ev_ns, dtype=np.int64)
    vals = np.asarray(values, dtype=float)
    nxt = np.append(log_times[1:], np.iinfo(np.int64).max)
    idx = np.searchsorted(ev, nxt, side='left') - 1
    ok = idx >= 0
    out[ok] = vals[idx[ok]]
    return out


def _split_points(s: _Series) -> list[tuple[int, dict[str, Any]]]:
    """Start log times of the experiments in a bag (run_info messages naming an experiment)."""
    starts = [(ns, d) for ns, d in s.run_info if 'experiment' in d and 'parameters' not in d]
    out: list[tuple[int, dict[str, Any]]] = []
    for ns, d in starts:
        if out and out[-1][1].get('experiment') == d.get('experiment'):
            continue
        out.append((ns, d))
    return out


def bag_to_runlogs(path: str | Path) -> dict[str, RunLog]:
    """Read a bag of this package into RunLogs, one per experiment it holds (name -> RunLog).

    Raises:
        BagError: not a bag, corrupted, empty, or no usable ``joint_states`` in it.

    """
    path = Path(path)
    with _Opened(path) as bag:
        bag_meta = bag.metadata
        unfinished = bag.unfinished
    s = _decode(path)
    if not any(t.endswith(REQUIRED_SUFFIX) for t in s.topics):
        have = ', '.join(sorted(s.topics)) or 'no messages at all'
        raise BagError(f'bag {path} has no {NAMESPACE}{REQUIRED_SUFFIX} topic (it has: {have})')
    if not s.js_stamp:
        raise BagError(f'bag {path} has no valid joint_states messages (names must be '
                       f'{list(JOINT_NAMES)})')
    info = _merge_run_info(s, bag_meta)
    splits = _split_points(s)
    js_log = np.asarray(s.js_log, dtype=np.int64)
    bounds = [ns for ns, _ in splits[1:]]
    groups = np.searchsorted(np.asarray(bounds, dtype=np.int64), js_log, side='right') \
        if bounds else np.zeros(js_log.size, dtype=int)
    logs: dict[str, RunLog] = {}
    for g in range(max(1, len(splits))):
        sel = np.flatnonzero(groups == g)
        if not sel.size:
            continue
        extra = splits[g][1] if splits else {}
        run_info = {**info, **extra}
        name = str(run_info.get('experiment') or path.name.removesuffix('.mcap'))
        start_ns = splits[g][0] if splits else -(2 ** 63)
        log = _build_runlog(s, sel, start_ns, name, run_info, unfinished, path)
        if log is not None:
            logs[name if name not in logs else f'{name}_{g}'] = log
    if not logs:
        raise BagError(f'bag {path} has joint_states but no reference: nothing to analyse')
    return logs


def _build_runlog(s: _Series, sel: np.ndarray, start_ns: int, name: str,
                  info: Mapping[str, Any], unfinished: bool, path: Path) -> RunLog | None:
    stamp = np.asarray(s.js_stamp, dtype=np.int64)[sel]
    logt = np.asarray(s.js_log, dtype=np.int64)[sel]
    pos = np.asarray(s.js_pos, dtype=float)[sel]
    tau = np.asarray(s.js_tau, dtype=float)[sel]
    refs = [r for r in s.refs if start_ns <= r.log_ns <= logt[-1]]
    if not refs:
        refs = [r for r in s.refs if r.log_ns <= logt[-1]][-1:]
    if not refs:
        return None
    # A reference stamped 0 starts when received: on the sample clock, at the stamp of the
    # last sample that arrived before it.
    for r in refs:
        if r.start_ns == 0:
            j = max(int(np.searchsorted(logt, r.log_ns, side='right')) - 1, 0)
            r.start_ns = int(stamp[j])
    # the experiment starts with its first reference
    t0 = refs[0].start_ns
    keep = stamp >= t0
    duration = info.get('duration')
    if isinstance(duration, (int, float)) and duration > 0:
        # the recorder outlives the run: end it where the experiment ended (sample
        # round(duration / Ts) is the first one after the run, as in the live RunLog)
        ts_nom = float(info.get('sample_time') or 0.007)
        n_run = int(round(duration / ts_nom))
        keep &= stamp < t0 + int(round((n_run - 0.5) * ts_nom * 1e9))
    if not np.any(keep):
        return None
    stamp, logt, pos, tau = stamp[keep], logt[keep], pos[keep], tau[keep]
    n = stamp.size
    sample_time = float(info.get('sample_time') or
                        (np.median(np.diff(stamp)) * 1e-9 if n > 1 else 0.007))
    modes_seen = [m for _, m in s.modes]
    modes = list(dict.fromkeys(list(info.get('modes') or []) + modes_seen))
    source = info.get('source') or ('simulation' if s.gt else 'hardware')
    meta = {k: v for k, v in info.items() if k not in ('experiment', 'source', 'formulation')}
    meta['bag'] = str(path)
    meta['bag_unfinished'] = unfinished
    log = RunLog.allocate(name, sample_time, n, source=str(source),
                          formulation=str(info.get('formulation') or 'torque'), modes=modes,
                          meta=meta)
    d = log.data
    d['t'][:] = (stamp - t0) * 1e-9
    d['theta_meas'][:] = pos[:, 0]
    d['rho_meas'][:] = pos[:, 1:]
    d['tau_meas'][:] = tau
    # reference active at each sample: the last one received before that sample arrived
    active = np.searchsorted(np.asarray([r.log_ns for r in refs]), logt, side='right') - 1
    ts_abs = stamp * 1e-9
    stiff_start = math.inf
    phase = np.full(n, PHASES.index(PHASE_TRACKING), dtype=float)
    for i, r in enumerate(refs):
        idx = np.flatnonzero(active == i)
        if not idx.size:
            continue
        t_rel = ts_abs[idx] - r.start_ns * 1e-9
        d['theta_ref'][idx] = r.sample(t_rel, 'theta')
        d['rho_ref'][idx, 0] = r.sample(t_rel, 'cable_1')
        d['rho_ref'][idx, 1] = r.sample(t_rel, 'cable_2')
        if 'cable_1' in r.names or 'cable_2' in r.names:
            stiff_start = min(stiff_start, r.start_ns * 1e-9)
            phase[idx] = PHASES.index(PHASE_STIFFNESS)
        else:
            phase[idx] = np.where(t_rel < r.motion_end() - 1e-9, PHASES.index(PHASE_TRACKING),
                                  PHASES.index(PHASE_HOLD))
    # mode per sample (held from arrival); a switch to stiffness starts that phase as well
    mode = np.full(n, -1.0)
    for ns, mname in s.modes:
        after = logt >= ns
        mode[after] = modes.index(mname)
        if mname == STIFFNESS_MODE and np.any(after):
            stiff_start = min(stiff_start, ts_abs[int(np.argmax(after))])
    if math.isfinite(stiff_start):
        phase[ts_abs >= stiff_start - 1e-9] = PHASES.index(PHASE_STIFFNESS)
    d['phase'][:] = phase
    d['mode'][:] = mode
    if s.gt:
        gt = np.array([s.gt.get(int(x), (np.nan, np.nan, np.nan)) for x in stamp])
        d['theta_true'][:] = gt[:, 0]
        d['tau_true'][:] = gt[:, 1:]
    for key, col in (('/tension_setpoint', 'tau_cmd'), ('/motor_velocity_command',
                                                        'motor_vel_cmd')):
        if key in s.held:
            ev, vals = s.held[key]
            d[col][:] = _held(logt, ev, vals, 2)
    if '/stiffness' in s.held:
        ev, vals = s.held['/stiffness']
        d['k_theta'][:] = _held(logt, ev, vals, 1)
    if '/external_torque' in s.held:
        ev, vals = s.held['/external_torque']
        d['ext_torque'][:] = _held(logt, ev, vals, 1)
    if s.step:
        st = _match_stamps(stamp, s.step, 0.5 * sample_time)
        d['solve_ms'][:] = st[:, 0]
        d['qp_iter'][:] = st[:, 2]
        ok = np.isfinite(st[:, 0])
        log.deadline_misses = int(np.count_nonzero(st[ok, 0] > 1000.0 * sample_time))
    return log


def _match_stamps(stamp_ns: np.ndarray, rows: Mapping[float, tuple], tol_s: float,
                  ) -> np.ndarray:
    """Rows keyed by a float stamp (s), one per sample stamp (ns): the nearest within tol_s."""
    keys = np.array(sorted(rows), dtype=float)
    vals = np.array([rows[k] for k in keys], dtype=float)
    out = np.full((stamp_ns.size, vals.shape[1]), np.nan)
    # relative to the first sample, so that the float differences keep sub-us resolution
    base = int(stamp_ns[0])
    t = (stamp_ns - base) * 1e-9
    k = keys - base * 1e-9
    j = np.clip(np.searchsorted(k, t), 1, max(len(k) - 1, 1))
    cand = np.stack([j - 1, np.minimum(j, len(k) - 1)])
    best = cand[np.argmin(np.abs(k[cand] - t), axis=0), np.arange(t.size)]
    ok = np.abs(k[best] - t) <= tol_s
    out[ok] = vals[best[ok]]
    return out


def write_csv(log: RunLog, path: str | Path) -> Path:
    """Export a RunLog's aligned time series as CSV (one column per series component)."""
    path = Path(path)
    cols: list[str] = []
    arrays: list[np.ndarray] = []
    for name in RunLog.series_names():
        if name not in log.data:
            continue
        a = np.asarray(log.data[name], dtype=float)
        if a.ndim == 1:
            cols.append(name)
            arrays.append(a)
        else:
            for j in range(a.shape[1]):
                cols.append(f'{name}_{j + 1}')
                arrays.append(a[:, j])
    table = np.column_stack(arrays) if arrays else np.zeros((0, 0))
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, table, delimiter=',', header=','.join(cols), comments='', fmt='%.9g')
    return path


def main(argv: list[str] | None = None) -> int:
    """``python -m tensegrity_mpc.analysis.bag_io recover BAG [OUT]``: repair an unfinished bag."""
    import argparse
    import sys
    ap = argparse.ArgumentParser(prog='python -m tensegrity_mpc.analysis.bag_io',
                                 description='Repair a bag whose recorder was killed.')
    sub = ap.add_subparsers(dest='cmd', required=True)
    rec = sub.add_parser('recover', help='rewrite an unfinished bag as a complete one')
    rec.add_argument('bag', type=Path)
    rec.add_argument('out', type=Path, nargs='?', default=None,
                     help='new bag directory (default BAG.recovered)')
    args = ap.parse_args(argv)
    try:
        out = recover(args.bag, args.out)
    except BagError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 1
    n = sum(topic_counts(out).values())
    print(f'recovered {n} messages into {out}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
