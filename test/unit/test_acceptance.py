# SPDX-License-Identifier: Apache-2.0
"""Closed-loop acceptance of the core issue: the paper's experiments in lockstep simulation.

Realistic plant profile, default seed. The bounds are the paper's hardware results (we must be
at least as good in simulation) and the physics the paper's stiffness figure implies; the
stored reference (test/data/paper_lockstep_metrics.json) catches silent regressions.
"""

import json
import math
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from tensegrity_mpc import model as M
from tensegrity_mpc.analysis import metrics
from tensegrity_mpc.analysis.runlog import RunLog
from tensegrity_mpc.experiments.definitions import GROUPS
from tensegrity_mpc.experiments.lockstep import run_lockstep

REFERENCE = Path(__file__).parents[1] / 'data' / 'paper_lockstep_metrics.json'
PAPER_RMSE = {'track_30s': 0.47, 'track_5s': 1.28, 'track_1s': 4.36}
pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def runs():
    logs = {name: run_lockstep(name, seed=0, plant_profile='realistic')
            for name in GROUPS['paper']}
    return logs, {name: metrics.compute(log) for name, log in logs.items()}


@pytest.mark.parametrize('name', sorted(PAPER_RMSE))
def test_tracking_is_at_least_as_good_as_the_papers_hardware(runs, name):
    m = runs[1][name]
    assert m['rmse_deg'] <= PAPER_RMSE[name]
    assert m['static_err_deg'] <= 0.225


@pytest.mark.parametrize('name', GROUPS['paper'])
def test_commanded_tensions_stay_in_the_limits_and_cables_never_slacken(runs, name):
    log = runs[0][name]
    cmd = log['tau_cmd'][np.isfinite(log['tau_cmd'][:, 0])]
    assert cmd.min() >= 4.0 - 1e-9 and cmd.max() <= 10.0 + 1e-9
    assert log['tau_meas'].min() >= 3.5 and log['tau_meas'].max() <= 10.5
    assert log['tau_true'].min() > 0.0


def test_stiffness_modulation_goes_from_eq5_at_start_to_eq5_at_lambda_max(runs):
    m = runs[1]['stiffness_70deg']
    p, lim = M.MechanismParams(), M.TensionLimits()
    th = math.radians(70)
    k_end = M.angular_stiffness(p, th, M.tensions_for_lambda(
        p, th, M.lambda_bounds(p, th, lim).lam_max))
    assert m['k_theta_end'] == pytest.approx(k_end, abs=0.02)
    assert m['k_theta_start'] == pytest.approx(0.98, abs=0.01)
    assert m['k_theta_monotonic'] and m['k_theta_linearity_r2'] > 0.95
    assert m['theta_max_dev_deg'] <= 0.225


def test_metrics_match_the_stored_reference_run(runs):
    if not REFERENCE.exists():
        pytest.skip(f'no reference stored: write it with `python {__file__}`')
    ref = json.loads(REFERENCE.read_text())
    for name, keys in ref.items():
        for key, value in keys.items():
            got = runs[1][name][key]
            # Different BLAS builds reorder sums: allow a little, far less than any tuning
            # change moves these numbers.
            assert got == pytest.approx(value, rel=0.05, abs=0.01), (name, key)


def _lockstep_in_a_fresh_process(tmp_path, seed, name='track_1s'):
    out = tmp_path / f'{name}-{seed}-{len(list(tmp_path.iterdir()))}'
    proc = subprocess.run(
        [sys.executable, '-m', 'tensegrity_mpc.experiments.runner', name, '--lockstep', '--seed',
         str(seed), '--out', str(out), '--quiet'], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return RunLog.load_npz(str(out / f'{name}.npz'))


def test_lockstep_is_deterministic_for_a_seed(tmp_path):
    # The contract is the CLI's: the same --seed gives the same run, process after process.
    # Up to the last bit it does not: numpy's and proxsuite's SIMD sums depend on where the
    # arrays land in memory, and once in a while a 1e-14 difference puts the true angle on
    # the other side of an encoder count. The run is the same to well within its noise.
    a = _lockstep_in_a_fresh_process(tmp_path, 5)
    b = _lockstep_in_a_fresh_process(tmp_path, 5)
    c = _lockstep_in_a_fresh_process(tmp_path, 6)
    np.testing.assert_allclose(a['theta_true'], b['theta_true'], atol=1e-4)
    assert np.count_nonzero(a['theta_meas'] != b['theta_meas']) <= 0.02 * len(a)
    ma, mb = metrics.compute(a), metrics.compute(b)
    for key in ('rmse_deg', 'rmse_true_deg', 'tension_min_n', 'tension_max_n'):
        assert ma[key] == pytest.approx(mb[key], abs=1e-3), key
    assert not np.array_equal(a['tau_meas'], c['tau_meas'])


# Quantised metrics (static error, max error, angle deviation) move by whole encoder counts
# and are bounded above instead; these vary smoothly with the controller.
KEYS = ('rmse_deg', 'rmse_true_deg', 'tension_min_n', 'tension_max_n', 'k_theta_start',
        'k_theta_end')

if __name__ == '__main__':
    from tensegrity_mpc.ros._threads import limit_blas_threads
    limit_blas_threads()
    out = {}
    for name in GROUPS['paper']:
        m = metrics.compute(run_lockstep(name, seed=0, plant_profile='realistic'))
        out[name] = {k: m[k] for k in KEYS if m.get(k) is not None}
    REFERENCE.write_text(json.dumps(out, indent=2, sort_keys=True) + '\n')
    print(f'wrote {REFERENCE}')
