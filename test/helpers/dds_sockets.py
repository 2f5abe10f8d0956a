# SPDX-License-Identifier: Apache-2.0
"""What a process holds of the network and of /dev/shm, read from /proc (Linux).

A socket is matched to its process by inode: ``/proc/<pid>/fd/*`` links to ``socket:[N]``,
and ``/proc/<pid>/net/{udp,udp6,tcp,tcp6}`` (the tables of the process's network namespace)
give the local address of inode N.
"""

from __future__ import annotations

import os
from pathlib import Path
import socket
import struct


def socket_inodes(pid: int) -> set[int]:
    """Return the inodes of the sockets process ``pid`` has open."""
    out = set()
    for fd in os.listdir(f'/proc/{pid}/fd'):
        try:
            target = os.readlink(f'/proc/{pid}/fd/{fd}')
        except OSError:
            continue
        if target.startswith('socket:['):
            out.add(int(target[8:-1]))
    return out


def _ipv4(hexaddr: str) -> str:
    return socket.inet_ntop(socket.AF_INET, struct.pack('<I', int(hexaddr, 16)))


def _ipv6(hexaddr: str) -> str:
    raw = bytes.fromhex(hexaddr)
    raw = b''.join(raw[i:i + 4][::-1] for i in range(0, 16, 4))
    return socket.inet_ntop(socket.AF_INET6, raw)


def bound_sockets(pid: int) -> list[tuple[str, str, int]]:
    """Return (table, local address, port) of every UDP/TCP socket of process ``pid``."""
    inodes = socket_inodes(pid)
    found = []
    for table, conv in (('udp', _ipv4), ('udp6', _ipv6), ('tcp', _ipv4), ('tcp6', _ipv6)):
        path = Path(f'/proc/{pid}/net/{table}')
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            addr, port = f[1].split(':')
            if int(f[9]) in inodes:
                found.append((table, conv(addr), int(port, 16)))
    return sorted(found)


def shm_files(pid: int) -> list[str]:
    """Return the Fast DDS shared-memory files (/dev/shm/fastrtps_*) ``pid`` maps or holds."""
    names = set()
    for line in Path(f'/proc/{pid}/maps').read_text().splitlines():
        if '/dev/shm/fastrtps_' in line or '/dev/shm/sem.fastrtps_' in line:
            names.add(line.split()[-1])
    for fd in os.listdir(f'/proc/{pid}/fd'):
        try:
            target = os.readlink(f'/proc/{pid}/fd/{fd}')
        except OSError:
            continue
        if target.startswith('/dev/shm/') and 'fastrtps_' in target:
            names.add(target)
    return sorted(names)


def children(pid: int) -> list[int]:
    """Return the pids whose parent is ``pid``."""
    out = []
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f'/proc/{entry}/stat').read_text()
        except OSError:
            continue
        # the command name is in parentheses and may hold spaces
        if int(stat.rsplit(')', 1)[1].split()[1]) == pid:
            out.append(int(entry))
    return sorted(out)


def cmdline(pid: int) -> str:
    """Return the command line of ``pid`` (arguments joined by spaces)."""
    return Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode().strip()
