# SPDX-License-Identifier: Apache-2.0
"""ROS domain ids for a test run (``TENSEGRITY_TEST_DOMAINS``), without importing rclpy.

test/conftest.py picks the run's default from here, so the unit layer never loads rclpy;
graph_probe re-exports both functions for the graph tests.
"""

import os
import random


def domain_range() -> tuple[int, int]:
    """Return the domain ids this test run may use: ``TENSEGRITY_TEST_DOMAINS=LO-HI``, else 20-200.

    Several suites running at once on one machine (developers' worktrees) give each its own
    range, so that two graphs never share a domain by chance.
    """
    text = os.environ.get('TENSEGRITY_TEST_DOMAINS', '')
    if text:
        lo, _, hi = text.partition('-')
        return int(lo), int(hi or lo)
    return 20, 200


def fresh_domain_id() -> int:
    """Return a domain id for one graph test, different from the test run's default."""
    base = int(os.environ.get('ROS_DOMAIN_ID', '0'))
    lo, hi = domain_range()
    while True:
        d = random.SystemRandom().randint(lo, hi)
        if d != base or lo == hi:
            return d
