# SPDX-License-Identifier: Apache-2.0
"""Identification through the emulated CAN rig meets the issue's tolerances (issue 16).

A shortened ``identify`` (the first 4 of its 10 equilibria, 39 s of rig time) on the graph
with hw_interface and the emulated CANopen drives and sensor board, recorded, then
``tensegrity-identify`` on the bag with the drive anchor: k within 1 %, m and I_m within
5 %, C_v within 20 %, load-cell offsets within 0.03 N and gains within 0.5 % of the emulated
plant's true values (seed 0), and no ``motor model misfit``.

On main's code (d404254) it fails: the fit refused (C_v < 0, motor model misfit at 3.1x
the quantisation, k -2.7 %). Three things were missing (doc/identification.md, "Graph and
emulated-CAN runs"): the command each SYNC sent (``hw_interface/motor_velocity_applied``;
the controller's own topic does not say whether it reached the drives one or two SYNCs
after its sample), no joint_states for a sample a device answered late, and the configured
period instead of the stamps' median interval.
"""

import json

from graph_probe import fresh_domain_id
import pytest

pytestmark = [pytest.mark.graph, pytest.mark.slow]

POINTS = [[90.0, 0.5], [70.0, 0.2], [70.0, 0.8], [57.0, 0.5]]


def _emulation_counters(bag):
    """Return the emulated rig's counters from hw_interface's last rig diagnostics."""
    from tensegrity_mpc.analysis.bag_io import _typestore, iter_messages
    ts, last = _typestore(), {}
    for m in iter_messages(bag, ['/diagnostics']):
        for st in ts.deserialize_cdr(m.data, m.msgtype).status:
            if st.name == 'hw_interface: rig':
                last = {kv.key: kv.value for kv in st.values if kv.key.startswith('emulation')
                        or kv.key == 'stale_samples_not_published'}
    return last


# Opt-in (--acceptance): passed in every fresh-clone suite run on the development VM since
# the emulated plant keeps wall-clock time (4 of 4), failed in CI (stop 20, as an xfail:
# how, CI did not print). As a non-strict xfail it could not fail; opted in, it must pass.
@pytest.mark.acceptance
def test_identification_through_the_emulated_can_rig_meets_the_tolerances(tmp_path):
    from tensegrity_mpc.experiments.graph_runner import run_graph_experiment
    from tensegrity_mpc.identification import identify as ID
    from tensegrity_mpc.identification.check import judge, truth
    log = run_graph_experiment('identify', tmp_path / 'run', seed=0, formulation='velocity',
                               record=True, domain_id=fresh_domain_id(), plant='hw-emulated',
                               experiment_args={'points': POINTS})
    assert log.meta['plant'] == 'hw-emulated'
    # how the loop ran, for a failure's report (once in a full-suite run the fit came out
    # 15-18 % off with a motor model misfit; 5 runs alone were within tolerance), and what
    # the emulator saw: periods stepped without a SYNC, SYNCs it handled late
    from tensegrity_mpc.analysis.metrics import compute
    m = compute(log)
    print('loop', m.get('loop_verdict'), m.get('degraded_reasons'), m.get('loop_notes'))
    bag = tmp_path / 'run' / 'bags' / 'identify'
    print('emulation', _emulation_counters(bag))
    status = ID.main([str(bag), '--sim-drive-gains', '0', '--out', str(tmp_path / 'fit')])
    doc = json.loads((tmp_path / 'fit' / 'identification.json').read_text())
    print('motor delay', doc.get('motor_delay_samples'), 'warnings', doc.get('warnings'))
    judged = judge(doc['estimates'], truth(0))
    for name, j in judged.items():
        print(f'{name:20s} {j["value"]:.6g} true {j["true"]:.6g} error {j["error"]:+.4g}')
    assert status == 0
    assert not any('misfit' in w for w in doc.get('warnings', []))
    bad = {n: round(j['error'], 5) for n, j in judged.items() if not j['ok']}
    assert not bad
