# SPDX-License-Identifier: Apache-2.0
"""Process-wide test settings and the layer markers (test/README.md).

One BLAS thread, loopback-only DDS in a domain of our own. Every test gets the marker of the
layer folder it sits in (unit, nodes, graph, hw, install), so ``-m unit`` or
``-m "not graph"`` select by layer; a test file outside those folders is a collection error.
"""

import gc
import os
from pathlib import Path
import random

import pytest

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
# One domain per test run so parallel runs on this machine do not cross-talk; graph tests
# that start several graphs pick further domains with graph_probe.fresh_domain_id().
from domain_ids import domain_range  # noqa: E402

os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(*domain_range())))
os.environ.setdefault('MPLBACKEND', 'Agg')

from tensegrity_mpc.ros._threads import limit_blas_threads  # noqa: E402

limit_blas_threads(1)

HERE = Path(__file__).resolve().parent
LAYERS = ('unit', 'nodes', 'graph', 'hw', 'install')
# Opt-in acceptance runs (marker ``acceptance``): shown to pass on this VM, not yet in CI;
# skipped, with this reason in the summary, unless asked for.
ACCEPTANCE_ENV = 'TENSEGRITY_ACCEPTANCE'


def pytest_addoption(parser):
    parser.addoption('--acceptance', action='store_true',
                     help=f'run the opt-in acceptance tests (or {ACCEPTANCE_ENV}=1)')


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Mark each test with its layer folder, before ``-m`` selects (hence tryfirst)."""
    for item in items:
        path = Path(str(item.path)).resolve()
        if HERE not in path.parents:
            continue                    # a file given on the command line from elsewhere
        layer = path.relative_to(HERE).parts[0]
        if layer not in LAYERS:
            raise pytest.UsageError(
                f'{path.relative_to(HERE.parent)}: a test belongs in one of the layer folders '
                f'test/{{{",".join(LAYERS)}}}/ (test/README.md)')
        item.add_marker(layer)
    wanted = config.getoption('--acceptance') or os.environ.get(ACCEPTANCE_ENV) == '1'
    skip = pytest.mark.skip(reason=f'opt-in acceptance run: --acceptance or {ACCEPTANCE_ENV}=1 '
                                   '(test/README.md)')
    for item in items:
        if not wanted and item.get_closest_marker('acceptance'):
            item.add_marker(skip)


_REAL_TIME_LAYERS = ('hw', 'nodes', 'graph')


@pytest.fixture(autouse=True)
def _no_full_collection_of_the_suites_heap(request):
    """Freeze what earlier tests left alive before a test that runs a loop in real time.

    This process's heap grows with the suite (thousands of tests' objects), and a full
    collection walks all of it in one go, holding the GIL: the in-process rig's cycle and
    emulated devices, and the probes, stop meanwhile. The nodes' own processes freeze their
    start-up objects the same way (``process.freeze_startup_objects``). The collection here
    runs before the test, outside what it times.
    """
    if request.node.path.parent.name in _REAL_TIME_LAYERS:
        gc.unfreeze()
        gc.collect()
        gc.freeze()
    yield
