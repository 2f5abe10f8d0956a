# SPDX-License-Identifier: Apache-2.0
"""Which Fast DDS transport profile the package's processes use, chosen before rclpy starts.

Every entry point calls :func:`apply` or :func:`profile_env`; a profile file the user set wins.
The profiles (``TENSEGRITY_DDS_PROFILE``: loopback, loopback_shm, rig, rmw) and why the
discovery range becomes ``SYSTEM_DEFAULT``: doc/ros.md, "Transport".
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping
import fcntl
import hashlib
import ipaddress
import os
from pathlib import Path
import shlex
import socket
import struct
import sys
import tempfile

from tensegrity_mpc.config import config_file
from tensegrity_mpc.model import ConfigError

PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
RANGE_VAR = 'ROS_AUTOMATIC_DISCOVERY_RANGE'
PROFILES = ('loopback', 'loopback_shm', 'rig', 'rmw')
DEFAULT_PROFILE = 'loopback'
_PEERS_MARK = '<!-- @PEERS@ -->'


def _is_fastdds(env: Mapping[str, str]) -> bool:
    rmw = env.get('RMW_IMPLEMENTATION', '')
    return rmw in ('', 'rmw_fastrtps_cpp', 'rmw_fastrtps_dynamic_cpp')


def interface_ipv4(name: str) -> str:
    """Return the IPv4 address of network interface ``name`` (ConfigError if it has none)."""
    if not name or len(name) >= 16 or '/' in name:
        raise ConfigError(f'TENSEGRITY_DDS_INTERFACE: not an interface name: {name!r}')
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            req = struct.pack('256s', name.encode())
            res = fcntl.ioctl(s.fileno(), 0x8915, req)      # SIOCGIFADDR
        except OSError as exc:
            raise ConfigError(f'TENSEGRITY_DDS_INTERFACE={name}: no IPv4 address on that '
                              f'interface ({exc.strerror})') from None
    return socket.inet_ntoa(res[20:24])


def _peers(text: str) -> list[str]:
    peers = [p.strip() for p in text.split(',') if p.strip()]
    if not peers:
        raise ConfigError('TENSEGRITY_DDS_PROFILE=rig needs TENSEGRITY_DDS_PEERS: the other '
                          "PC's IPv4 address(es), comma separated")
    for p in peers:
        try:
            ipaddress.IPv4Address(p)
        except ValueError:
            raise ConfigError(f'TENSEGRITY_DDS_PEERS: not an IPv4 address: {p!r}') from None
    return peers


def rig_profile_text(address: str, peers: list[str]) -> str:
    """Return config/fastdds_rig.xml filled in with this PC's address and its peers."""
    text = config_file('fastdds_rig.xml').read_text(encoding='utf-8')
    locators = ''.join(f'\n            <locator><udpv4><address>{p}</address></udpv4></locator>'
                       for p in peers)
    return text.replace('@ADDRESS@', address).replace(_PEERS_MARK, locators.lstrip('\n '))


def _runtime_path(env: Mapping[str, str]) -> Path:
    base = env.get('XDG_RUNTIME_DIR') or tempfile.gettempdir()
    return Path(base) / f'tensegrity_mpc-{os.getuid()}'


def _runtime_dir(env: Mapping[str, str]) -> Path:
    d = _runtime_path(env)
    d.mkdir(mode=0o700, exist_ok=True)
    return d


def is_package_profile(path: str, env: Mapping[str, str]) -> bool:
    """Return True if ``path`` is one of this package's profiles (shipped or filled in)."""
    p = Path(path)
    if not p.name.startswith('fastdds_') or p.suffix != '.xml':
        return False
    try:
        shipped = config_file(p.name).resolve() == p.resolve()
    except FileNotFoundError:
        shipped = False
    return shipped or p.parent.resolve() == _runtime_path(env).resolve()


def rig_profile_file(env: Mapping[str, str]) -> Path:
    """Write the filled-in rig profile for ``env``'s interface and peers; return its path."""
    iface = env.get('TENSEGRITY_DDS_INTERFACE', '')
    if not iface:
        raise ConfigError('TENSEGRITY_DDS_PROFILE=rig needs TENSEGRITY_DDS_INTERFACE: the '
                          'name of the interface of the rig network (e.g. enp3s0)')
    address = interface_ipv4(iface)
    text = rig_profile_text(address, _peers(env.get('TENSEGRITY_DDS_PEERS', '')))
    # One file per content: processes with other interfaces or peers (network namespaces,
    # a changed set-up) never read each other's.
    digest = hashlib.sha1(text.encode()).hexdigest()[:10]
    path = _runtime_dir(env) / f'fastdds_rig_{iface}_{address}_{digest}.xml'
    tmp = path.with_suffix(f'.{os.getpid()}.tmp')
    tmp.write_text(text, encoding='utf-8')
    os.replace(tmp, path)
    return path


def selected(env: Mapping[str, str]) -> str:
    """Return the profile name ``env`` selects (ConfigError for an unknown one)."""
    name = env.get('TENSEGRITY_DDS_PROFILE', '') or DEFAULT_PROFILE
    if name not in PROFILES:
        raise ConfigError(f'TENSEGRITY_DDS_PROFILE must be one of {", ".join(PROFILES)}, '
                          f'got {name!r}')
    return name


def profile_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """Return the variables to set so that a process started with ``env`` uses the profile.

    Empty when the user set a profile file of their own, chose ``rmw``, or runs another
    middleware; only the discovery range when one of the package's profiles is set already.
    """
    env = os.environ if env is None else env
    if not _is_fastdds(env):
        return {}
    chosen = next((env[v] for v in PROFILE_VARS if env.get(v)), None)
    if chosen is not None:
        # The user's own file wins. One of ours set already (a shell that ran the exports
        # of main(), a parent process) still needs the range that keeps rmw from adding
        # its transports, whatever range a launcher put back.
        if is_package_profile(chosen, env) and env.get(RANGE_VAR) not in ('OFF',
                                                                           'SYSTEM_DEFAULT'):
            return {RANGE_VAR: 'SYSTEM_DEFAULT'}
        return {}
    name = selected(env)
    if name == 'rmw':
        return {}
    path = rig_profile_file(env) if name == 'rig' else config_file(f'fastdds_{name}.xml')
    out = dict.fromkeys(PROFILE_VARS, str(path))
    if env.get(RANGE_VAR, '') != 'OFF':
        out[RANGE_VAR] = 'SYSTEM_DEFAULT'
    return out


def apply(env: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Set the profile for this process (before ``rclpy.init``); return what was set.

    A malformed selection (unknown profile, rig without interface or peers) is reported on
    one line and ends the process with exit code 2, as a configuration error of a node does.
    """
    env = os.environ if env is None else env
    try:
        changes = profile_env(env)
    except ConfigError as exc:
        print(f'configuration error: {exc}', file=sys.stderr)
        raise SystemExit(2) from None
    env.update(changes)
    return changes


def main(argv: list[str] | None = None) -> int:
    """Print ``export`` lines for the profile this environment selects (for ``ros2`` tools).

    ``eval "$(python3 -m tensegrity_mpc.ros.dds_profile)"`` gives a shell (and the ``ros2``
    commands run from it) the transport the nodes choose for themselves.
    """
    del argv
    try:
        changes = profile_env()
    except ConfigError as exc:
        print(f'configuration error: {exc}', file=sys.stderr)
        return 2
    for key, value in changes.items():
        print(f'export {key}={shlex.quote(value)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
