# SPDX-License-Identifier: Apache-2.0
"""tensegrity-analyse: bags -> metrics.json, report.md, figures, CSV; clear errors."""

import json
import subprocess
import sys

from bagtools import DEG, write_tracking_bag
import pytest

from tensegrity_mpc.analysis import analyse, bag_io, metrics


def test_one_bag_gives_the_runner_document_report_figures_and_csv(tmp_path):
    write_tracking_bag(tmp_path / 'bag', n=300, err=0.01)
    out = tmp_path / 'out'
    assert analyse.main([str(tmp_path / 'bag'), '--out', str(out), '--csv']) == 0
    doc = json.loads((out / 'metrics.json').read_text())
    assert doc['source'] == 'simulation' and doc['formulation'] == 'torque'
    m = doc['experiments']['track_test']
    assert m['rmse_deg'] == pytest.approx(0.01 / DEG)
    assert (out / 'report.md').exists() and (out / 'fig3_tracking.png').exists()
    assert (out / 'solve_times.png').exists()
    assert (out / 'csv' / 'track_test.csv').exists()


def metrics_differences(live, bag, rel=2e-3, abs_tol=2e-3, path=''):
    """Return {key: (live, bag)} where two metrics documents differ.

    Numbers compare within ``rel``/``abs_tol`` (degrees, N, ms: the units of metrics.json),
    everything else exactly; nested dicts and lists (the probe rows) key by dotted path.
    """
    out = {}
    if isinstance(live, dict) and isinstance(bag, dict):
        for k in sorted(set(live) | set(bag)):
            out.update(metrics_differences(live.get(k), bag.get(k), rel, abs_tol,
                                           f'{path}.{k}' if path else str(k)))
    elif isinstance(live, list) and isinstance(bag, list) and len(live) == len(bag):
        for i, (a, b) in enumerate(zip(live, bag, strict=True)):
            out.update(metrics_differences(a, b, rel, abs_tol, f'{path}[{i}]'))
    elif (isinstance(live, (int, float)) and isinstance(bag, (int, float))
          and not isinstance(live, bool) and not isinstance(bag, bool)):
        if live != pytest.approx(bag, rel=rel, abs=abs_tol):
            out[path] = (live, bag)
    elif live != bag:
        out[path] = (live, bag)
    return out


def test_metrics_from_the_bag_equal_metrics_from_the_runlog_it_holds(tmp_path):
    # The live-run twin of this check is test_graph_record.py (a recorded graph run: metrics
    # of the runner's RunLog against those of bag_to_runlogs); both use metrics_differences.
    write_tracking_bag(tmp_path / 'bag', n=200)
    log = bag_io.bag_to_runlogs(tmp_path / 'bag')['track_test']
    path = tmp_path / 'log.npz'
    log.save_npz(str(path))
    again = type(log).load_npz(str(path))
    assert metrics_differences(metrics.compute(again), metrics.compute(log), 0.0, 0.0) == {}
    assert metrics.compute(again) == metrics.compute(log)


def test_two_formulations_go_side_by_side(tmp_path):
    write_tracking_bag(tmp_path / 'a', n=200, err=0.01)
    write_tracking_bag(tmp_path / 'b', n=200, err=0.02, run_info={'formulation': 'velocity'})
    out = tmp_path / 'out'
    assert analyse.main([str(tmp_path / 'a'), str(tmp_path / 'b'), '--out', str(out)]) == 0
    doc = json.loads((out / 'metrics.json').read_text())
    assert set(doc['runs']) == {'simulation, torque', 'simulation, velocity'}
    md = (out / 'report.md').read_text()
    assert 'simulation, torque RMSE' in md and 'simulation, velocity RMSE' in md


def test_the_same_experiment_twice_with_labels(tmp_path):
    write_tracking_bag(tmp_path / 'a', n=100)
    write_tracking_bag(tmp_path / 'b', n=100)
    out = tmp_path / 'out'
    assert analyse.main([str(tmp_path / 'a'), str(tmp_path / 'b'), '--out', str(out),
                         '--label', 'sim', '--label', 'rig']) == 0
    assert set(json.loads((out / 'metrics.json').read_text())['runs']) == {'sim', 'rig'}


@pytest.mark.parametrize('make, match', [
    (lambda p: p.mkdir(), 'not a rosbag2 MCAP bag'),
    (lambda p: None, 'does not exist'),
])
def test_bad_bags_give_one_line_errors_and_no_traceback(tmp_path, make, match):
    bag = tmp_path / 'bag'
    make(bag)
    proc = subprocess.run([sys.executable, '-m', 'tensegrity_mpc.analysis.analyse', str(bag),
                           '--out', str(tmp_path / 'out')], capture_output=True, text=True)
    assert proc.returncode == 1
    assert 'Traceback' not in proc.stderr
    assert match in proc.stderr and proc.stderr.startswith('tensegrity-analyse: error:')
