# SPDX-License-Identifier: Apache-2.0
"""report.md and figures from synthetic runs, one run and several side by side."""

import numpy as np
import pytest
from test_metrics import stiffness_log, synthetic_log

from tensegrity_mpc.analysis import metrics, report


@pytest.fixture
def logs():
    return {
        'track_30s': synthetic_log('track_30s', err_deg=lambda t: np.full_like(t, 0.2)),
        'track_5s': synthetic_log('track_5s', err_deg=lambda t: np.full_like(t, 0.4)),
        'stiffness_70deg': stiffness_log()[0],
    }


def _png(path):
    assert path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n', path


def test_one_run_writes_report_and_figures_with_table_1_rows(logs, tmp_path):
    doc = metrics.summarise(logs, formulation='torque', source='simulation')
    written = report.write_report(doc, logs, tmp_path)
    names = {p.name for p in written}
    assert names == {'report.md', report.FIG_TRACKING, report.FIG_STIFFNESS, report.FIG_SOLVE}
    for p in written[1:]:
        _png(p)
    md = (tmp_path / 'report.md').read_text()
    assert 'our numbers come from **simulation**' in md
    assert '| track_30s | 0.97 | 0.47 | 0.20 |' in md
    assert '| track_5s | 3.60 | 1.28 | 0.40 |' in md
    assert '| K_theta start (N m/rad) | 0.98 |' in md
    assert '| K_theta end (N m/rad) | 0.89 |' in md
    assert '![fig3_tracking](fig3_tracking.png)' in md


def test_several_runs_go_side_by_side_in_one_table(logs, tmp_path):
    doc_a = metrics.summarise(logs, formulation='torque', source='simulation')
    other = {k: v for k, v in logs.items()}
    other['track_30s'] = synthetic_log('track_30s', err_deg=lambda t: np.full_like(t, 0.1),
                                       formulation='velocity')
    doc_b = metrics.summarise(other, formulation='velocity', source='simulation')
    written = report.write_report([('torque', doc_a), ('velocity', doc_b)],
                                  {'torque': logs, 'velocity': other}, tmp_path)
    md = (tmp_path / 'report.md').read_text()
    assert 'torque RMSE' in md and 'velocity RMSE' in md
    row = next(line for line in md.splitlines() if line.startswith('| track_30s |'))
    assert '0.20' in row and '0.10' in row
    assert len(written) == 4


def test_metrics_without_logs_give_a_report_without_figures(logs, tmp_path):
    doc = metrics.summarise(logs)
    doc['source'] = 'hardware'
    written = report.write_report(doc, None, tmp_path)
    assert [p.name for p in written] == ['report.md']
    assert '**hardware**' in (tmp_path / 'report.md').read_text()


def test_a_comparison_document_and_run_tuples_are_accepted(logs):
    doc = metrics.summarise(logs)
    runs = report.as_runs({'runs': {'a': doc, 'b': doc}}, {'a': logs})
    assert [r.label for r in runs] == ['a', 'b'] and runs[1].logs is None
    runs = report.as_runs([report.Run('x', doc, logs)])
    assert runs[0].logs is logs
    with pytest.raises(ValueError, match='unique'):
        report.as_runs([('a', doc), ('a', doc)])
    with pytest.raises(TypeError, match='metrics.json'):
        report.as_runs(42)


def test_a_probe_run_gets_its_measured_stiffness_table_side_by_side(tmp_path):
    probe = {'kind': 'probe', 'k_probe_decreases_with_tension': True,
             'probe': [{'lambda': 170.0, 'tau_norm_n': 8.5, 'k_eq5': 0.98, 'k_measured': 0.95},
                       {'lambda': 220.0, 'tau_norm_n': 11.0, 'k_eq5': 0.92, 'k_measured': 0.9}]}
    doc = {'source': 'simulation', 'formulation': 'torque',
           'experiments': {'stiffness_probe': probe}}
    report.write_report([('a', doc), ('b', doc)], None, tmp_path)
    text = (tmp_path / 'report.md').read_text()
    assert '## Measured stiffness (stiffness_probe)' in text
    assert '| 170.0 | 8.50 | 0.980 | 0.950 | -3.1 % | 0.950 | -3.1 % |' in text
    assert 'Decreases with tension: a yes, b yes' in text
