# SPDX-License-Identifier: Apache-2.0
"""Process-wide test settings: one BLAS thread, loopback-only DDS in a domain of our own."""

import os
import random

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
# One domain per test run so parallel runs on this machine do not cross-talk; graph tests
# that start several graphs pick further domains with graph_probe.fresh_domain_id().
from graph_probe import domain_range  # noqa: E402

os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(*domain_range())))
os.environ.setdefault('MPLBACKEND', 'Agg')

from tensegrity_mpc.ros._threads import limit_blas_threads  # noqa: E402

limit_blas_threads(1)
