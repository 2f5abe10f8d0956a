# SPDX-License-Identifier: Apache-2.0
"""The MPC's desired-state previews of one reference, built ahead on the sample grid.

``StateReferenceBuilder.build`` samples and differentiates Hp + 2 points per call (about
0.1-0.2 ms), and on the graph it ran between a measurement and its set-point every period. The
samples arrive on a grid (stamps ``t0 + k Ts``), so the previews of many steps are windows of
one long preview: :class:`PreviewCache` builds a chunk of it once (after the controller has
published, see :meth:`PreviewCache.prefetch`) and hands each step its window, the way the
lockstep loop does per segment (``ClosedLoop._segment_previews``).

Every window equals what ``builder.build(ref, t_k - ref_start)`` returns for the step (to
rounding), including its two per-window rules: the given theta velocities replace the central
differences only in a window with no clamped angle, and ``builder.clamped_total`` grows by the
clamped samples of each window. A sample off the grid (more than ``GRID_TOLERANCE`` from it)
or outside the chunk gets an exact per-step ``build`` and moves the grid to itself.
"""

from __future__ import annotations

import numpy as np

from tensegrity_mpc.control.reference import ReferenceTrajectory, StateReferenceBuilder

# A stamp this close to the grid (s) is on it. Float seconds of ROS time (~1.8e9 s) resolve
# 0.24 us; a window taken at the grid time differs from one at the stamp by the reference's
# speed times this, at most about 1e-6 rad.
GRID_TOLERANCE = 1e-6
CHUNK = 1024     # samples per chunk (7.2 s at 7 ms), about 1 ms to build


class PreviewCache:
    """Windows of a long desired-state preview for steps on a sample grid.

    Args:
        builder: the controller's per-step builder (horizon Hp); its ``clamped_total`` is
            kept as if it had built every window.
        chunk: samples covered by one chunk.

    """

    def __init__(self, builder: StateReferenceBuilder, chunk: int = CHUNK) -> None:
        if int(chunk) != chunk or chunk < 1:
            raise ValueError(f'chunk must be an integer >= 1, got {chunk!r}')
        self.builder = builder
        self.hp = builder.hp
        self.ts = builder.ts
        self.chunk = int(chunk)
        self._long = StateReferenceBuilder(builder.p, builder.limits, builder.ts,
                                           self.chunk + self.hp + 1, builder.pretension,
                                           builder.margin_fraction, builder.max_margin)
        self._ref: ReferenceTrajectory | None = None
        self._ref_start = 0.0
        self._anchor: float | None = None   # stamp (s) of grid index 0
        self._m0 = 0                        # grid index of the chunk's first row
        self._x: np.ndarray | None = None   # (rows, 6) desired state at grid m0 + row
        self._cum: np.ndarray | None = None  # clamped rows before each row (rows + 1,)
        self._vel: np.ndarray | None = None  # given theta velocities per row, or None
        self._next: int | None = None       # grid index the next step is expected at
        self.chunks_built = 0
        self.windows_served = 0

    @property
    def reference(self) -> ReferenceTrajectory | None:
        """The reference the previews are of."""
        return self._ref

    def set_reference(self, ref: ReferenceTrajectory, ref_start: float) -> None:
        """Use ``ref``, whose time 0 is the stamp ``ref_start`` (s), from the next step on."""
        self._ref = ref
        self._ref_start = float(ref_start)
        self._anchor = None
        self._x = None
        self._next = None

    def preview(self, t: float) -> np.ndarray:
        """Return the desired states at t + Ts .. t + Hp Ts (Hp, 6) for the sample at t (s)."""
        if self._ref is None:
            raise RuntimeError('PreviewCache.preview before set_reference')
        m = self._grid_index(t)
        if m is None:
            self._anchor, m = t, 0
            self._x = None
        self._next = m + 1
        rows = self._rows(m)
        if rows is None:
            return self.builder.build(self._ref, t - self._ref_start).x_ref
        lo, hi = rows
        x = self._x[lo:hi].copy()
        clamped = int(self._cum[hi] - self._cum[lo])
        if self._vel is not None and clamped == 0:
            x[:, 5] = self._vel[lo:hi]
        self.builder.clamped_total += clamped
        self.windows_served += 1
        return x

    def prefetch(self) -> None:
        """Build the next chunk if the next step's window is not cached (call after publishing)."""
        if self._ref is None or self._next is None or self._rows(self._next) is not None:
            return
        self._build_chunk(self._next)

    def _grid_index(self, t: float) -> int | None:
        if self._anchor is None:
            return None
        k = (t - self._anchor) / self.ts
        m = int(round(k))
        if m < 0 or abs(k - m) * self.ts > GRID_TOLERANCE:
            return None
        return m

    def _rows(self, m: int) -> tuple[int, int] | None:
        """Rows of the window of grid index m in the chunk, None if not all cached."""
        if self._x is None:
            return None
        lo = m + 1 - self._m0
        hi = lo + self.hp
        if lo < 0 or hi > len(self._x):
            return None
        return lo, hi

    def _build_chunk(self, m0: int) -> None:
        ref = self._ref
        tau0 = self._anchor - self._ref_start + m0 * self.ts    # reference time of row 0
        # The long builder's rows are its t_k + Ts .. : start one period early so that row 0
        # is grid m0; its central differences at every row use the same neighbours as a
        # per-step build.
        x = self._long.build(ref, tau0 - self.ts).x_ref
        # The times the long build sampled, to the bit (a clamp is detected by equality).
        times = (tau0 - self.ts) + self.ts * np.arange(len(x) + 2)[1:-1]
        names = ref.joint_names
        cum = np.zeros(len(x) + 1, dtype=np.int64)
        vel = None
        if 'theta' in names:
            i = names.index('theta')
            raw = ref.sample(times)[:, i]
            np.cumsum(x[:, 2] != raw, out=cum[1:])
            if ref.has_velocities:
                vel = ref.sample_velocity(times)[:, i]
        self._m0, self._x, self._cum, self._vel = m0, x, cum, vel
        self.chunks_built += 1
