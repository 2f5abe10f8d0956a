# SPDX-License-Identifier: Apache-2.0
"""Known transport delay of the measurements: predicted over by the MPC, slowed for in the loop.

With two samples of measurement delay (``--vary delay=2``) the torque cascade went unstable
for every weight tried (track_5s 14 deg RMSE, a cable slack). The instability is the inner
tension loop's: a command acting three periods after its measurement leaves the 38 rad/s loop
without phase margin. ``tension_loop.measurement_delay`` divides its gains as for a late
command, ``mpc_controller.delay_compensation`` predicts the state over the delay with the
inputs sent meanwhile.
"""

import math

import numpy as np
import pytest
import yaml

from tensegrity_mpc.analysis import metrics
from tensegrity_mpc.config import config_dir
from tensegrity_mpc.control.mpc import MPC, MPCConfig
from tensegrity_mpc.control.tension_control import TensionControlConfig, TensionController
from tensegrity_mpc.experiments.lockstep import run_lockstep
from tensegrity_mpc.model import ConfigError

pytestmark = pytest.mark.slow


def _files(tmp_path, samples):
    over = tmp_path / 'delay.yaml'
    over.write_text(yaml.safe_dump({
        '/**/mpc_controller': {'ros__parameters': {'delay_compensation': samples}},
        '/**/tension_loop': {'ros__parameters': {'measurement_delay': samples}}}))
    shipped = sorted(p for p in config_dir().glob('*.yaml') if p.name != 'hw.yaml')
    return [str(p) for p in shipped] + [str(over)]


def _bare_and_compensated(tmp_path, samples):
    """track_5s with ``samples`` of delay: without and with both compensations."""
    return [metrics.compute(run_lockstep('track_5s', seed=0, formulation='torque',
                                         params_files=files, variation={'delay': samples}))
            for files in (None, _files(tmp_path, samples))]


def test_two_samples_of_delay_are_unstable_without_and_track_with_compensation(tmp_path):
    bare, comp = _bare_and_compensated(tmp_path, 2)
    assert bare['rmse_deg'] > 2.0                    # measured: 14 deg, a cable slack
    assert comp['rmse_deg'] <= 0.4 and comp['static_err_deg'] <= 0.225
    assert 3.5 <= comp['tension_min_n'] and comp['tension_max_n'] <= 10.5


def test_one_sample_of_delay_tracks_better_compensated(tmp_path):
    bare, comp = _bare_and_compensated(tmp_path, 1)
    assert comp['rmse_deg'] < bare['rmse_deg']


def test_the_loop_divides_its_gains_by_the_known_delay():
    late = TensionController(TensionControlConfig(measurement_delay=2), 0.007)
    told = TensionController(TensionControlConfig(), 0.007)
    np.testing.assert_array_equal(late.step([6.0, 6.0], [5.9, 6.1]),
                                  told.step([6.0, 6.0], [5.9, 6.1], delay_periods=3))


def test_the_mpc_predicts_over_the_delay_with_the_inputs_sent():
    """With the inputs held since, the delayed state's plan is that of the state they lead to."""
    from tensegrity_mpc.config import load_params
    from tensegrity_mpc.model import MechanismParams, TensionLimits
    params = load_params('mpc_controller')
    p = MechanismParams.from_dict(params['mechanism'])
    lim = TensionLimits(**{k: params['limits'][k] for k in ('tau_min', 'tau_max')})
    cfg0 = MPCConfig.from_params(params)
    cfg2 = MPCConfig.from_params(dict(params, delay_compensation=2))
    assert cfg2.delay_compensation == 2
    a, b = MPC(p, lim, cfg0), MPC(p, lim, cfg2)
    theta = math.radians(70.0)
    from tensegrity_mpc import model as M
    tau = M.tensions_for_lambda(p, theta, 8.6 / p.L)
    x = np.concatenate([M.rho_for_tensions(p, theta, tau), [theta, 0.0, 0.0, 0.0]])
    x_ref = np.tile(x, (cfg0.horizon_p, 1))
    x_ref[:, 2] += math.radians(5.0)
    ra = a.step(x, x_ref)
    rb = b.step(x, x_ref)
    np.testing.assert_allclose(ra.u, rb.u)            # nothing sent yet: the same
    rb2 = b.step(x, x_ref)
    assert not np.allclose(rb2.u, a.step(x, x_ref).u)  # now it starts from a moved state
    with pytest.raises(ConfigError, match='delay_compensation'):
        MPCConfig.from_params(dict(params, delay_compensation=-1))
    for bad in (-1.0, 1.5):
        with pytest.raises(ConfigError, match='measurement_delay'):
            TensionControlConfig(measurement_delay=bad)
