# SPDX-License-Identifier: Apache-2.0
"""tensegrity-experiment --record on the graph: one bag per experiment, equal to the live run.

One recorded ``track_1s`` run (plant_sim, real time, about 10 s) is shared by the tests: the
bag is closed, holds every sample the plant published during the run, decodes with the Jazzy
typestore, carries the run information, and the metrics computed from it equal those the
runner computed from the experiment node's RunLog.
"""

import copy
import json

from graph_probe import fresh_domain_id
import numpy as np
import pytest
from test_analyse import metrics_differences

from tensegrity_mpc.analysis import bag_io, metrics

pytestmark = pytest.mark.graph

NAME = 'track_1s'
# metrics that come from mpc_controller/step_info (matched to the samples on its stamp)
PHASE_KEYS = {'rmse_tracking_deg', 'rmse_hold_deg'}
STEP_INFO_KEYS = {'solve_ms_median', 'solve_ms_p99', 'solve_ms_max', 'solve_ms_over_deadline',
                  'qp_iter_median', 'deadline_misses'}


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    from tensegrity_mpc.experiments.graph_runner import run_graph_experiment
    out = tmp_path_factory.mktemp('record')
    log = run_graph_experiment(NAME, out, seed=0, record=True, domain_id=fresh_domain_id())
    return out, log


def _window(bag_log, live):
    """Keep the run's samples of a bag RunLog: the first len(live) after the reference.

    The bag holds the recorder's whole lifetime (it is stopped after the experiment node has
    exited), bag_to_runlogs does not end the run at run_info['duration'] yet (see
    test_bag_io_ends_the_run_at_its_duration).
    """
    n = len(live) - len(live.meta['lost_indices'])
    if len(bag_log) > n:
        bag_log.truncate(n)
    return bag_log


def test_the_bag_is_closed_and_holds_every_sample_of_the_run(run):
    out, live = run
    bag = out / 'bags' / NAME
    assert live.meta['bag'] == str(bag.resolve())
    assert (bag / 'metadata.yaml').exists() and not bag_io.is_unfinished(bag)
    assert live.meta['exit_codes']['recorder'] == 0
    stats = json.loads(bag_io.custom_data(bag)[bag_io.CUSTOM_DATA_STATS])
    assert sum(stats['dropped'].values()) == 0 and stats['error'] is None
    counts = bag_io.topic_counts(bag)
    # every message the recorder received is in the bag (+ its own run_info messages)
    for topic, n in stats['received'].items():
        assert counts.get(topic, 0) == n, topic

    from rosbags.typesys import get_typestore, Stores
    ts = get_typestore(Stores.ROS2_JAZZY)
    last_log = 0
    js_stamps = []
    for m in bag_io.iter_messages(bag):
        msg = ts.deserialize_cdr(m.data, m.msgtype)      # every message decodes
        assert m.log_ns >= last_log                       # log times monotonic
        last_log = m.log_ns
        if m.topic == '/tensegrity/joint_states':
            js_stamps.append(msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec)
    js = np.asarray(js_stamps, dtype=np.int64)
    assert np.all(np.diff(js) > 0)                        # sample stamps strictly increasing

    # The run: n samples from the start stamp, one every sample_time.
    n, ts_ns = len(live), int(round(live.sample_time * 1e9))
    start = live.meta['start_stamp_ns']
    in_run = js[(js >= start) & (js < start + n * ts_ns)]
    assert np.all((in_run - start) % ts_ns == 0)
    in_bag = set(((in_run - start) // ts_ns).tolist())
    missing_in_bag = sorted(set(range(n)) - in_bag)
    lost_live = live.meta['lost_indices']
    assert live.meta['received_samples'] + live.meta['lost_samples'] == n
    assert len(lost_live) == live.meta['lost_samples']
    # The bag and the experiment node have the same samples: what is missing in one is
    # missing in the other, i.e. it was never published. plant_sim publishes one sample per
    # timer tick; after a late tick (load on the 2 shared cores) it simulates the missed
    # periods and publishes only the latest sample (counted as late_ticks in its
    # diagnostics). Nothing was lost on the way to either subscriber.
    assert missing_in_bag == lost_live, (missing_in_bag, lost_live)
    assert len(missing_in_bag) <= 0.1 * n   # 0 idle; 19 of 571 seen with a load average of 4
    print(f'{NAME}: {n - len(missing_in_bag)} of {n} samples in the bag and in the experiment '
          f'node; not published (plant_sim late ticks): {missing_in_bag}')


def test_the_bag_carries_the_run_information(run):
    out, live = run
    bag = out / 'bags' / NAME
    info = json.loads(bag_io.custom_data(bag)[bag_io.CUSTOM_DATA_RUN_INFO])
    assert info['experiment'] == NAME and info['source'] == 'simulation'
    assert info['plant'] == 'sim' and info['plant_profile'] == 'realistic' and info['seed'] == 0
    assert info['formulation'] == live.formulation
    assert info['sample_time'] == live.sample_time
    assert info['mechanism'] == live.meta['mechanism']
    assert info['limits'] == live.meta['limits']
    assert info['modes'] == live.modes and info['mode'] == 'tracking_fast'
    assert set(info['presets']) == set(live.modes)
    assert info['presets']['tracking_fast']['q_diag'] == \
        live.meta['controller']['presets']['tracking_fast']['q_diag']
    assert info['duration'] == pytest.approx(len(live) * live.sample_time, abs=live.sample_time)
    log = bag_io.bag_to_runlogs(bag)[NAME]
    # parameter snapshots of the running nodes (recorder's snapshot_nodes)
    assert {'/tensegrity/mpc_controller', '/tensegrity/plant_sim'} <= \
        set(log.meta['node_parameters'])
    assert log.meta['node_parameters']['/tensegrity/plant_sim']['seed'] == 0


def _published(live):
    """Return a copy of the live RunLog without the rows plant_sim never published."""
    log = copy.deepcopy(live)
    keep = np.setdiff1d(np.arange(len(live)), live.meta['lost_indices'])
    log.data = {k: v[keep] for k, v in log.data.items()}
    return log


def _common_step_info(live, bag_log, got):
    for key in ('solve_ms', 'qp_iter'):
        seen_live = np.isfinite(live[key][got])
        seen_bag = np.isfinite(bag_log[key])
        both = seen_live & seen_bag
        assert np.count_nonzero(both) >= 0.9 * len(bag_log), key
        live.data[key][got[~both]] = np.nan
        bag_log.data[key][~both] = np.nan


def test_metrics_from_the_bag_equal_the_live_metrics(run):
    out, live = run
    live = copy.deepcopy(live)
    bag_log = _window(bag_io.bag_to_runlogs(out / 'bags' / NAME)[NAME], live)
    lost = live.meta['lost_indices']
    assert len(bag_log) + len(lost) == len(live)
    # the bag's samples are the live ones that were published (the live log holds the
    # previous sample over the unpublished ones)
    got = np.setdiff1d(np.arange(len(live)), lost)
    assert np.allclose(bag_log['t'], live['t'][got], atol=1e-9)
    assert np.array_equal(bag_log['theta_meas'], live['theta_meas'][got])
    allowed = set()
    if np.count_nonzero(np.isfinite(bag_log['solve_ms'])) < 0.5 * len(bag_log):
        # bag_io matches step_info on round(stamp_s * 1e9), which a float of ~1.8e9 s misses
        # by up to ~0.2 us, all but by chance (see test_bag_io_matches_step_info_on_the_stamp)
        allowed |= STEP_INFO_KEYS
    # step_info is reliable but two subscribers under load may each miss some late answers
    # (a step reported after the next one): compare the solve statistics over the steps both
    # saw, so a delivery difference is not mistaken for a metric difference.
    _common_step_info(live, bag_log, got)
    live_m, bag_m = metrics.compute(live), metrics.compute(bag_log)
    # The live log labels phases from the schedule, the bag's from the recorded reference
    # and mode events: a boundary sample may fall on the other side. Those per-phase RMSEs
    # must still agree closely; every other key exactly (to the comparison's tolerance).
    for key in PHASE_KEYS:
        if live_m.get(key) is not None and bag_m.get(key) is not None:
            assert abs(live_m[key] - bag_m[key]) < 0.05, (key, live_m[key], bag_m[key])
    allowed |= PHASE_KEYS
    # how the loop ran comes from the live diagnostics; the bag analysis has no such view
    allowed |= {'loop', 'degraded', 'degraded_reasons', 'loop_verdict', 'loop_notes'}
    # What the runner computed live: equal, unless plant_sim skipped samples; then the live
    # log has one row per period (held over the skipped ones) and the bag one per sample.
    diff = metrics_differences(live_m, bag_m)
    print(f'{len(lost)} unpublished samples; live vs bag differ in:', diff)
    if not lost:
        assert set(diff) <= allowed, {k: v for k, v in diff.items() if k not in allowed}
    else:
        assert live_m['n_samples'] - bag_m['n_samples'] == len(lost)
        # ... and over the same samples they are equal
        diff = metrics_differences(metrics.compute(_published(live)), bag_m)
        assert set(diff) <= allowed, {k: v for k, v in diff.items() if k not in allowed}


def test_bag_io_ends_the_run_at_its_duration(run):
    out, live = run
    assert len(bag_io.bag_to_runlogs(out / 'bags' / NAME)[NAME]) == \
        len(live) - len(live.meta['lost_indices'])


def test_bag_io_matches_step_info_on_the_stamp(run):
    out, live = run
    log = _window(bag_io.bag_to_runlogs(out / 'bags' / NAME)[NAME], live)
    assert np.count_nonzero(np.isfinite(log['solve_ms'])) >= 0.9 * len(log)
