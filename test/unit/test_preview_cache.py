# SPDX-License-Identifier: Apache-2.0
"""PreviewCache hands every step the window builder.build would have built for it."""

import math

import numpy as np
import pytest

from tensegrity_mpc.config import load_params, mechanism_from_params
from tensegrity_mpc.control.preview_cache import PreviewCache
from tensegrity_mpc.control.reference import ReferenceTrajectory, StateReferenceBuilder

DEG = math.pi / 180.0


@pytest.fixture(scope='module')
def stack():
    p, limits, ts = mechanism_from_params(load_params('mpc_controller'))
    return p, limits, ts


def _builders(stack, hp=40):
    p, limits, ts = stack
    return StateReferenceBuilder(p, limits, ts, hp), StateReferenceBuilder(p, limits, ts, hp)


def _swing(hi_deg, with_velocities=True):
    t = np.linspace(0.0, 6.0, 601)
    theta = (90.0 + (hi_deg - 90.0) * np.sin(np.pi * t / 6.0) ** 2) * DEG
    vel = np.gradient(theta, t)[:, None] if with_velocities else None
    return ReferenceTrajectory(t, ['theta'], theta[:, None], vel)


def _cables():
    t = np.linspace(0.0, 3.0, 31)
    rho = np.stack([0.001 * np.sin(t), -0.001 * np.sin(t)], axis=-1)
    return ReferenceTrajectory(t, ['cable_1', 'cable_2'], rho)


@pytest.mark.parametrize('ref_name, ref', [
    ('theta with velocities', _swing(135.0)),
    ('theta clamped at the range end, with velocities', _swing(178.0)),
    ('theta without velocities', _swing(135.0, with_velocities=False)),
    ('cables only', _cables()),
])
def test_every_window_equals_a_per_step_build_across_chunks(stack, ref_name, ref):
    direct, cached = _builders(stack)
    cache = PreviewCache(cached, chunk=64)
    ts = stack[2]
    start = 2.5
    cache.set_reference(ref, start)
    for k in range(1100):
        t = start - 0.2 + k * ts
        x = cache.preview(t)
        want = direct.build(ref, t - start)
        assert x.shape == want.x_ref.shape
        np.testing.assert_allclose(x, want.x_ref, rtol=0, atol=1e-12, err_msg=f'step {k}')
        cache.prefetch()
    assert cached.clamped_total == direct.clamped_total
    assert cache.chunks_built >= 1100 // 64 and cache.windows_served >= 1099
    if 'clamped' in ref_name:
        assert direct.clamped_total > 0


def test_off_grid_and_late_samples_get_an_exact_build_and_move_the_grid(stack):
    direct, cached = _builders(stack)
    cache = PreviewCache(cached, chunk=32)
    ts = stack[2]
    ref = _swing(120.0)
    cache.set_reference(ref, 0.0)
    stamps = [k * ts for k in range(10)]
    stamps += [9 * ts + 0.0031 + k * ts for k in range(1, 10)]     # the grid moved
    stamps += [stamps[-1] + 200 * ts + k * ts for k in range(5)]    # a gap past the chunk
    served = []
    for t in stamps:
        before = cache.windows_served
        np.testing.assert_allclose(cache.preview(t), direct.build(ref, t).x_ref, rtol=0,
                                   atol=1e-12)
        served.append(cache.windows_served > before)
        cache.prefetch()
    # the first sample of each run is built directly, the rest come from the chunk
    assert served == [False] + [True] * 9 + [False] + [True] * 8 + [False] + [True] * 4
    assert cached.clamped_total == direct.clamped_total


def test_a_new_reference_replaces_the_cached_windows(stack):
    direct, cached = _builders(stack)
    cache = PreviewCache(cached)
    ts = stack[2]
    a, b = _swing(120.0), _swing(60.0)
    cache.set_reference(a, 0.0)
    for k in range(5):
        cache.preview(k * ts)
        cache.prefetch()
    cache.set_reference(b, 5 * ts)
    assert cache.reference is b
    np.testing.assert_allclose(cache.preview(5 * ts), direct.build(b, 0.0).x_ref, atol=1e-12)


def test_preview_before_a_reference_is_a_programming_error(stack):
    with pytest.raises(RuntimeError, match='before set_reference'):
        PreviewCache(_builders(stack)[0]).preview(0.0)
