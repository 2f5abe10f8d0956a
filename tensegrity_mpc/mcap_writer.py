# SPDX-License-Identifier: Apache-2.0
"""A chunked MCAP file writer (profile ``ros2``), laid out as rosbag2's MCAP storage writes it.

rosbag2 (Jazzy, ``rosbag2_storage_mcap``) writes through the MCAP C++ library: schemas and
channels go into the first chunk, with the first messages; a chunk is closed when it exceeds
the chunk size (768 KiB) or at close; the summary repeats the schemas and channels and holds
the statistics, the chunk indexes, the ``rosbag2`` metadata index and the summary offsets.
This writer does the same, and in addition

* writes every CRC: each chunk's ``uncompressed_crc``, the data section CRC in DataEnd and the
  summary CRC in the footer (rosbag2's defaults leave the first two 0, "not computed"; the
  MCAP library writes them with ``noChunkCRC: false`` / ``enableDataCRC: true``);
* has :meth:`flush`: close the open chunk and hand the file to the OS, so a process killed
  with SIGKILL leaves a file whose complete chunks are all readable. A chunk is written only
  when it holds messages (no empty chunk with sentinel times); a file without any message
  at close gets its schemas and channels as plain data-section records.

Format: https://mcap.dev/spec (records, field order and widths are the spec's).
"""

from __future__ import annotations

from collections.abc import Mapping
from io import BytesIO
from pathlib import Path
import struct
import zlib

MAGIC = b'\x89MCAP0\r\n'
CHUNK_SIZE = 768 * 1024          # the MCAP C++ library's default, as rosbag2 uses it

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_SUMMARY_OFFSET = 0x0E
OP_DATA_END = 0x0F


def _str(s: str) -> bytes:
    b = s.encode('utf-8')
    return struct.pack('<I', len(b)) + b


def _str_map(m: Mapping[str, str]) -> bytes:
    body = b''.join(_str(k) + _str(v) for k, v in m.items())
    return struct.pack('<I', len(body)) + body


def record(op: int, body: bytes) -> bytes:
    """One MCAP record: opcode, uint64 length, body."""
    return struct.pack('<BQ', op, len(body)) + body


class McapWriter:
    """Write one MCAP file. Not thread-safe.

    Args:
        path: file to create (must not exist).
        library: the header's library string.
        chunk_size: uncompressed chunk size (bytes) above which a chunk is closed.

    """

    def __init__(self, path: str | Path, library: str, chunk_size: int = CHUNK_SIZE) -> None:
        self.path = Path(path)
        self._f = self.path.open('xb')
        self._chunk_size = int(chunk_size)
        self._crc = 0                   # running CRC-32 of the data section
        self._pos = 0
        self._schemas: list[bytes] = []     # schema records (summary copies)
        self._channels: list[bytes] = []    # channel records
        self._pending: list[bytes] = []     # schema/channel records not yet in the file
        self._chunk = BytesIO()
        self._index: dict[int, list[tuple[int, int]]] = {}   # channel -> (log, offset)
        self._cstart = 0                # log time range of the open chunk
        self._cend = 0
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._start = 0
        self._end = 0
        self.message_count = 0
        self._closed = False
        self._out(MAGIC + record(OP_HEADER, _str('ros2') + _str(library)))

    # --- data section ---------------------------------------------------------------------
    def _out(self, data: bytes) -> None:
        self._f.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Register a schema; return its id (1, 2, ...)."""
        sid = len(self._schemas) + 1
        rec = record(OP_SCHEMA, struct.pack('<H', sid) + _str(name) + _str(encoding)
                     + struct.pack('<I', len(data)) + data)
        self._schemas.append(rec)
        self._pending.append(rec)
        return sid

    def add_channel(self, schema_id: int, topic: str, message_encoding: str,
                    metadata: Mapping[str, str]) -> int:
        """Register a channel; return its id (1, 2, ...)."""
        cid = len(self._channels) + 1
        rec = record(OP_CHANNEL, struct.pack('<HH', cid, schema_id) + _str(topic)
                     + _str(message_encoding) + _str_map(metadata))
        self._channels.append(rec)
        self._pending.append(rec)
        return cid

    def write(self, channel_id: int, log_ns: int, data: bytes | memoryview,
              publish_ns: int | None = None) -> None:
        """Append one message (sequence 0, as rosbag2 writes it) to the open chunk."""
        if not 0 < channel_id <= len(self._channels):
            raise ValueError(f'unknown MCAP channel id {channel_id}')
        if self._pending:
            # schemas and channels travel in the chunk of the first message after them
            for rec in self._pending:
                self._chunk.write(rec)
            self._pending.clear()
        log_ns = int(log_ns)
        if not self._chunk_has_messages():
            self._cstart = self._cend = log_ns
        else:
            self._cstart = min(self._cstart, log_ns)
            self._cend = max(self._cend, log_ns)
        if self.message_count == 0:
            self._start = self._end = log_ns
        else:
            self._start = min(self._start, log_ns)
            self._end = max(self._end, log_ns)
        self._index.setdefault(channel_id, []).append((log_ns, self._chunk.tell()))
        self._chunk.write(record(OP_MESSAGE, struct.pack(
            '<HIQQ', channel_id, 0, log_ns, log_ns if publish_ns is None else int(publish_ns))
            + bytes(data)))
        self._counts[channel_id] = self._counts.get(channel_id, 0) + 1
        self.message_count += 1
        if self._chunk.tell() >= self._chunk_size:
            self._close_chunk()

    def _chunk_has_messages(self) -> bool:
        return bool(self._index)

    def _close_chunk(self) -> None:
        if not self._chunk_has_messages():
            return
        data = self._chunk.getvalue()
        start = self._pos
        self._out(record(OP_CHUNK, struct.pack('<QQQI', self._cstart, self._cend, len(data),
                                                zlib.crc32(data))
                         + _str('') + struct.pack('<Q', len(data)) + data))
        chunk_len = self._pos - start
        offsets = []
        index_start = self._pos
        for cid in sorted(self._index):
            offsets.append(struct.pack('<HQ', cid, self._pos))
            entries = b''.join(struct.pack('<QQ', t, o) for t, o in self._index[cid])
            self._out(record(OP_MESSAGE_INDEX, struct.pack('<HI', cid, len(entries))
                             + entries))
        offs = b''.join(offsets)
        self._chunk_indexes.append(record(OP_CHUNK_INDEX, struct.pack(
            '<QQQQ', self._cstart, self._cend, start, chunk_len)
            + struct.pack('<I', len(offs)) + offs
            + struct.pack('<Q', self._pos - index_start) + _str('')
            + struct.pack('<QQ', len(data), len(data))))
        self._chunk = BytesIO()
        self._index = {}

    def flush(self) -> None:
        """Close the open chunk (if it holds messages) and push the file to the OS."""
        self._close_chunk()
        self._f.flush()

    def add_metadata(self, name: str, metadata: Mapping[str, str]) -> None:
        """Write a Metadata record (after the chunks so far), indexed in the summary."""
        self._close_chunk()
        start = self._pos
        self._out(record(OP_METADATA, _str(name) + _str_map(metadata)))
        self._metadata_indexes.append(record(OP_METADATA_INDEX, struct.pack(
            '<QQ', start, self._pos - start) + _str(name)))

    # --- summary ----------------------------------------------------------------------------
    def close(self) -> None:
        """Write the last chunk, DataEnd, the summary and the footer; close the file."""
        if self._closed:
            return
        self._close_chunk()
        if self._pending:
            # no message was ever written: the schemas and channels go in as plain records
            for rec in self._pending:
                self._out(rec)
            self._pending.clear()
        self._out(record(OP_DATA_END, struct.pack('<I', self._crc)))
        summary_start = self._pos
        summary = BytesIO()
        offsets = BytesIO()

        def group(op: int, records: list[bytes]) -> None:
            if not records:
                return
            at = summary_start + summary.tell()
            for rec in records:
                summary.write(rec)
            offsets.write(record(OP_SUMMARY_OFFSET, struct.pack(
                '<BQQ', op, at, summary_start + summary.tell() - at)))

        counts = b''.join(struct.pack('<HQ', cid, n) for cid, n in sorted(self._counts.items()))
        stats = record(OP_STATISTICS, struct.pack(
            '<QHIIIIQQ', self.message_count, len(self._schemas), len(self._channels), 0,
            len(self._metadata_indexes), len(self._chunk_indexes), self._start, self._end)
            + struct.pack('<I', len(counts)) + counts)
        group(OP_SCHEMA, self._schemas)
        group(OP_CHANNEL, self._channels)
        group(OP_STATISTICS, [stats])
        group(OP_CHUNK_INDEX, self._chunk_indexes)
        group(OP_METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + summary.tell()
        summary.write(offsets.getvalue())
        body = summary.getvalue()
        head = struct.pack('<BQQQ', OP_FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(head, zlib.crc32(body))
        self._f.write(body + head + struct.pack('<I', crc) + MAGIC)
        self._f.close()
        self._closed = True

    def abort(self) -> None:
        """Close the file as it is (unfinished)."""
        if not self._closed:
            self._f.close()
            self._closed = True
