# SPDX-License-Identifier: Apache-2.0
"""The external torque a rig side accepts on ``external_torque``: clamped, and only while fresh.

plant_sim and hw_interface's emulation apply a torque (N m) on the end effector that an
experiment (``stiffness_probe``) or a user (``ros2 topic pub``) publishes. A torque applied
for ever after its publisher died (kill -9, a crash, Ctrl-C, whose publish comes too late)
keeps pushing the end effector; an absurd value (1e3 N m) spins it. So
:class:`ExternalTorqueInput`:

* drops a non-finite value (the torque in effect is kept; counted);
* clamps ``|torque|`` to ``max_torque`` (counted);
* releases the torque (back to 0) once no message came for ``timeout`` s (counted): a
  publisher re-sends it at least that often (the experiment node sends it on every sample).
  ``timeout`` 0 keeps a torque until the next message, for a one-off ``ros2 topic pub
  --once`` by hand.

No rclpy: the nodes pass their steady clock's ``now`` (s) and apply what it returns.
"""

from __future__ import annotations

import math


class ExternalTorqueInput:
    """The external torque in effect, from messages that must be refreshed."""

    def __init__(self, max_torque: float, timeout: float) -> None:
        self.configure(max_torque, timeout)
        self.torque = 0.0           # in effect now (N m)
        self.received = 0           # messages taken (clamped ones included)
        self.clamped = 0            # messages whose |value| was above max_torque
        self.dropped = 0            # non-finite messages
        self.released = 0           # nonzero torques released because no refresh came
        self.last_drop = ''
        self._t_last: float | None = None   # when the torque in effect was (re)sent

    def configure(self, max_torque: float, timeout: float) -> None:
        """Set the clamp (N m, > 0) and the timeout (s, >= 0; 0 = never released)."""
        max_torque, timeout = float(max_torque), float(timeout)
        if not (math.isfinite(max_torque) and max_torque > 0.0):
            raise ValueError(f'external_torque_max must be finite and > 0 N m, got '
                             f'{max_torque!r}')
        if not (math.isfinite(timeout) and timeout >= 0.0):
            raise ValueError(f'external_torque_timeout must be finite and >= 0 s (0: no '
                             f'timeout), got {timeout!r}')
        self.max_torque = max_torque
        self.timeout = timeout

    def offer(self, value: float, now: float) -> float | None:
        """Take a message's torque received at ``now`` (s); return the torque to apply.

        None if the message was dropped (non-finite): the torque in effect stays, and so does
        its deadline, so that a flood of NaN cannot keep a dead publisher's push alive.
        """
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v):
            self.dropped += 1
            self.last_drop = f'external torque is not finite: {value!r}'
            return None
        self.received += 1
        if abs(v) > self.max_torque:
            self.clamped += 1
            v = math.copysign(self.max_torque, v)
        self.torque = v
        self._t_last = now
        return v

    def expire(self, now: float) -> bool:
        """Release a nonzero torque not refreshed for ``timeout`` s; True if released now."""
        if (self.torque == 0.0 or self.timeout <= 0.0 or self._t_last is None
                or now - self._t_last <= self.timeout):
            return False
        self.torque = 0.0
        self.released += 1
        return True

    def age(self, now: float) -> float | None:
        """Return s since the torque in effect was last sent (None before any message)."""
        return None if self._t_last is None else now - self._t_last

    def counters(self) -> dict[str, float | int]:
        """Return the values the nodes put in their diagnostics."""
        return {'external_torque': self.torque,
                'external_torque_max': self.max_torque,
                'external_torque_timeout': self.timeout,
                'external_torque_messages': self.received,
                'external_torque_clamped': self.clamped,
                'external_torque_dropped': self.dropped,
                'external_torque_released': self.released}
