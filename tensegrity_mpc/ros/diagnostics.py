# SPDX-License-Identifier: Apache-2.0
"""``/diagnostics`` statuses and the counters and latency windows the nodes report in them."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import math
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
import rclpy
import rclpy.logging
from rclpy.node import Node

# --- diagnostics ----------------------------------------------------------------------------

# Levels as ints (the message field is a byte).
OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = ('OK', 'WARN', 'ERROR', 'STALE')


def diagnostic_status(name: str, hardware_id: str, level: int, message: str,
                      values: Mapping[str, Any]) -> DiagnosticStatus:
    """Build a DiagnosticStatus; ``values`` are formatted as key/value strings."""
    st = DiagnosticStatus()
    st.level = bytes([int(level)])
    st.name = name
    st.hardware_id = hardware_id
    st.message = message
    st.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    return st


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f'{v:.6g}'
    if isinstance(v, (list, tuple, np.ndarray)):
        return '[' + ', '.join(_fmt(float(x)) for x in v) + ']'
    return str(v)


def diagnostic_array(node: Node, statuses: Sequence[DiagnosticStatus]) -> DiagnosticArray:
    """Wrap statuses in a DiagnosticArray stamped with the node's clock."""
    arr = DiagnosticArray()
    arr.header.stamp = node.get_clock().now().to_msg()
    arr.status = list(statuses)
    return arr


def status_level(st: DiagnosticStatus) -> int:
    """Return the level of a DiagnosticStatus as int (bytes or int in message)."""
    lv = st.level
    return lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)


class TimingStats:
    """Running statistics of a per-step duration (last/max/mean, deadline misses)."""

    def __init__(self, deadline: float) -> None:
        self.deadline = deadline
        self.last = 0.0
        self.max = 0.0
        self.total = 0.0
        self.count = 0
        self.misses = 0

    def add(self, dt: float) -> None:
        """Record one duration (s)."""
        self.last = dt
        self.max = max(self.max, dt)
        self.total += dt
        self.count += 1
        if dt > self.deadline:
            self.misses += 1

    @property
    def mean(self) -> float:
        """Mean duration (s)."""
        return self.total / self.count if self.count else 0.0


class DropCounter:
    """Count dropped inputs per reason; log a throttled warning naming the reason."""

    def __init__(self, node: Node, period: float = 2.0) -> None:
        self._node = node
        self._period = period
        self._last_log = -math.inf
        self.count = 0
        self.last_reason = ''

    def drop(self, what: str, reason: str) -> None:
        """Count one dropped input of kind ``what`` and why."""
        self.count += 1
        self.last_reason = f'{what}: {reason}'
        self.warn_throttled(f'dropped {what} ({reason}); {self.count} dropped so far')

    def warn_throttled(self, text: str) -> bool:
        """Log ``text`` as a warning unless one was logged in the last period; return if so."""
        now = time.monotonic()
        if now - self._last_log < self._period:
            return False
        self._last_log = now
        self._node.get_logger().warning(text)
        return True


class LatencyWindow:
    """The last ``maxlen`` latencies (s) with median / p99 / max in O(bins), not O(n log n).

    A node reports its latency statistics from a 1 Hz timer in the executor thread that also
    runs the control callbacks; sorting 20000 samples there (1-5 ms) delayed the next sample
    about once a second, which is 1 % of the samples: the p99. Here every sample also goes into
    a histogram of ``resolution`` s bins (samples are evicted from both), so a summary is a
    cumulative sum over the bins. Median and p99 are bin centres (within ``resolution`` / 2
    of the exact order statistic; past ``top`` s the maximum, an upper bound), the maximum is
    exact.
    """

    def __init__(self, maxlen: int = 20000, resolution: float = 1e-6, top: float = 0.05,
                 ) -> None:
        self._values = np.zeros(int(maxlen))
        self._bins = np.zeros(int(round(top / resolution)) + 1, dtype=np.int64)
        self._bin_of = np.zeros(int(maxlen), dtype=np.int64)
        self._scale = 1.0 / resolution
        self._resolution = resolution
        self._n = 0          # samples held
        self._i = 0          # next slot

    def __len__(self) -> int:
        return self._n

    def append(self, latency: float) -> None:
        """Add one latency (s); the oldest one goes when the window is full."""
        i = self._i
        if self._n == len(self._values):
            self._bins[self._bin_of[i]] -= 1
        else:
            self._n += 1
        b = min(max(int(latency * self._scale), 0), len(self._bins) - 1)
        self._bins[b] += 1
        self._bin_of[i] = b
        self._values[i] = latency
        self._i = (i + 1) % len(self._values)

    def values(self) -> np.ndarray:
        """Return the latencies held (s), in no particular order."""
        return self._values[:self._n].copy()

    def summary(self, prefix: str = 'latency') -> dict[str, Any]:
        """Return ``{prefix}_n``, ``_median_ms``, ``_p99_ms``, ``_max_ms``."""
        n = self._n
        if n == 0:
            return {f'{prefix}_n': 0}
        mx = float(self._values[:n].max())
        cum = np.cumsum(self._bins)
        # the first bin whose cumulative count reaches the rank (np.percentile's 'lower')
        ranks = (int(np.floor(0.5 * (n - 1))) + 1, int(np.floor(0.99 * (n - 1))) + 1)
        last = len(self._bins) - 1
        med, p99 = (mx if b == last else min((b + 0.5) * self._resolution, mx)
                    for b in (int(np.searchsorted(cum, r)) for r in ranks))
        return {f'{prefix}_n': n, f'{prefix}_median_ms': med * 1e3,
                f'{prefix}_p99_ms': p99 * 1e3, f'{prefix}_max_ms': mx * 1e3}


def latency_summary(samples: Any) -> dict[str, Any]:
    """Return median / p99 / max (ms) of latencies given in s, for diagnostics and logs."""
    if isinstance(samples, LatencyWindow):
        return samples.summary()
    lat = np.fromiter(samples, dtype=float)
    if lat.size == 0:
        return {'latency_n': 0}
    med, p99 = np.percentile(lat, [50, 99])
    return {'latency_n': int(lat.size),
            'latency_median_ms': float(med * 1e3),
            'latency_p99_ms': float(p99 * 1e3),
            'latency_max_ms': float(lat.max() * 1e3)}


def log_latency_at_exit(node: Node, what: str, summary: dict[str, Any], extra: str) -> None:
    """Log a node's latency summary as it is destroyed (nothing if it measured none)."""
    if not summary.get('latency_n'):
        return
    # A plain logger: the node's own would try to publish to /rosout after shutdown.
    rclpy.logging.get_logger(node.get_name()).info(
        f'{what} latency over {summary["latency_n"]} steps: median '
        f'{summary["latency_median_ms"]:.3f} ms, p99 {summary["latency_p99_ms"]:.3f} ms, max '
        f'{summary["latency_max_ms"]:.3f} ms; {extra}')
