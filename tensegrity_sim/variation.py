# SPDX-License-Identifier: Apache-2.0
"""Plant variations: set one error of the simulated rig exactly instead of drawing it.

A seed draws every error of the ``realistic`` profile (spring constant, masses, friction,
load cells, ...). A *variation* replaces some of those draws with given values, so that a
sweep can ask "what if k is 5 % low" on every seed, and a worst case found in a sweep is
reproduced by its (seed, variation) alone. Values are plain numbers in the unit the table
below gives; ``"5%"`` is 0.05 for the relative errors and 5 % of the configured value for the
others (``bandwidth=-20%`` is 0.8 x the configured bandwidth).

====================  ======================================================  =========
name                  what it sets                                            unit
====================  ======================================================  =========
k, m, I_m, C_v        relative error of the true parameter (true = (1 + v) x  relative
                      nominal), replacing the seed's draw
coulomb               Coulomb friction torque of both motors                  N m
offset, offset1/2     load-cell offset of both / one cable                    N
gain, gain1/2         load-cell gain error of both / one cable (reads         relative
                      (1 + v) x true)
bandwidth             drive velocity-loop bandwidth kp / I_m                  rad/s
integral_corner       drive PI zero ki / kp; 0 = proportional-only drive      rad/s
delay                 transport delay of the measurements                     samples
gap_ms, gap_at        scenario: no measurement reaches the controller for     ms, s
                      gap_ms from gap_at on (lockstep, closed_loop.py)
====================  ======================================================  =========
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
import dataclasses
import math
from typing import Any

from tensegrity_mpc.model import ConfigError

# name -> (kind, unit, description); kind 'rel': the value is a relative error, '%' / 100;
# 'abs': an absolute value, '%' relative to the configured one.
VARIATIONS: dict[str, tuple[str, str, str]] = {
    'k': ('rel', '', 'relative error of the spring constant'),
    'm': ('rel', '', 'relative error of the bar mass'),
    'I_m': ('rel', '', 'relative error of the motor inertia'),
    'C_v': ('rel', '', 'relative error of the motor viscous coefficient'),
    'coulomb': ('abs', 'N m', 'Coulomb friction torque of both motors'),
    'offset': ('abs', 'N', 'load-cell offset, both cables'),
    'offset1': ('abs', 'N', 'load-cell offset, cable 1'),
    'offset2': ('abs', 'N', 'load-cell offset, cable 2'),
    'gain': ('rel', '', 'load-cell gain error, both cables'),
    'gain1': ('rel', '', 'load-cell gain error, cable 1'),
    'gain2': ('rel', '', 'load-cell gain error, cable 2'),
    'bandwidth': ('abs', 'rad/s', 'drive velocity-loop bandwidth kp / I_m'),
    'integral_corner': ('abs', 'rad/s', 'drive PI zero ki / kp (0: proportional only)'),
    'delay': ('abs', 'samples', 'transport delay of the measurements'),
    'gap_ms': ('abs', 'ms', 'measurement gap length (scenario)'),
    'gap_at': ('abs', 's', 'measurement gap start (scenario)'),
}
SCENARIO_KEYS = ('gap_ms', 'gap_at')


def parse_value(name: str, text: str) -> tuple[float, bool]:
    """Parse one value of ``name``: (number, given as a percentage). ConfigError if bad."""
    if name not in VARIATIONS:
        raise ConfigError(f'unknown plant variation {name!r}; known: {", ".join(VARIATIONS)}')
    s = str(text).strip()
    pct = s.endswith('%')
    try:
        v = float(s[:-1] if pct else s)
    except ValueError:
        raise ConfigError(f'{name}: {text!r} is not a number or a percentage') from None
    if not math.isfinite(v):
        raise ConfigError(f'{name}: {text!r} must be finite')
    return v, pct


def parse_axis(spec: str) -> tuple[str, list[str]]:
    """Parse ``NAME=V1,V2,...`` into (name, value texts), checking every value."""
    name, sep, values = str(spec).partition('=')
    name = name.strip()
    if not sep or not values.strip():
        raise ConfigError(f'a variation is NAME=V1,V2,... (e.g. k=-5%,+5%), got {spec!r}')
    texts = [v.strip() for v in values.split(',') if v.strip()]
    for t in texts:
        parse_value(name, t)
    return name, texts


def resolve(texts: Mapping[str, str], drive: Any = None, delay_samples: int = 0
            ) -> dict[str, float]:
    """Turn {name: value text} into {name: value} in the units of the table.

    ``drive`` (a DriveConfig) and ``delay_samples`` are the configured values that
    percentages of absolute quantities refer to.
    """
    out: dict[str, float] = {}
    base = {'bandwidth': getattr(drive, 'bandwidth', None),
            'integral_corner': getattr(drive, 'integral_corner', None),
            'delay': float(delay_samples)}
    for name, text in texts.items():
        v, pct = parse_value(name, text)
        kind = VARIATIONS[name][0]
        if pct and kind == 'rel':
            v /= 100.0
        elif pct:
            ref = base.get(name)
            if ref is None:
                raise ConfigError(f'{name}: a percentage needs a configured value; give '
                                  f'{VARIATIONS[name][1] or "a number"}')
            v = ref * (1.0 + v / 100.0)
        out[name] = v
    check(out)
    return out


def check(variation: Mapping[str, float]) -> None:
    """Raise ConfigError naming the first value no plant can have."""
    for name, v in variation.items():
        if name not in VARIATIONS:
            raise ConfigError(f'unknown plant variation {name!r}; known: '
                              f'{", ".join(VARIATIONS)}')
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f'{name} must be a finite number, got {v!r}')
        kind = VARIATIONS[name][0]
        if kind == 'rel' and not -0.5 <= v <= 0.5:
            raise ConfigError(f'{name} = {v:g} is a relative error; must be in [-0.5, 0.5]')
        if name in ('coulomb', 'integral_corner', 'delay', 'gap_ms', 'gap_at') and v < 0.0:
            raise ConfigError(f'{name} must be >= 0, got {v:g}')
        if name == 'bandwidth' and v <= 0.0:
            raise ConfigError(f'bandwidth must be > 0, got {v:g}')
        if name == 'delay' and v != int(v):
            raise ConfigError(f'delay is a number of samples, got {v:g}')


def plant_config(cfg: Any, variation: Mapping[str, float] | None) -> Any:
    """Return the PlantConfig with the variation's drive and delay values applied."""
    if not variation:
        return cfg
    drive = {k: float(variation[k]) for k in ('bandwidth', 'integral_corner')
             if k in variation}
    if drive:
        cfg = dataclasses.replace(cfg, drive=dataclasses.replace(cfg.drive, **drive))
    if 'delay' in variation:
        cfg = dataclasses.replace(cfg, delay_samples=int(variation['delay']))
    return cfg


def label(variation: Mapping[str, Any]) -> str:
    """Short stable label, e.g. ``k=-0.05 offset1=0.1`` (``nominal`` when empty)."""
    if not variation:
        return 'nominal'
    return ' '.join(f'{k}={_fmt(variation[k])}' for k in sorted(variation))


def cli_args(variation: Mapping[str, Any]) -> list[str]:
    """``--vary`` arguments reproducing a variation on ``tensegrity-experiment``."""
    return [f'--vary {k}={_fmt(variation[k])}' for k in sorted(variation)]


def _fmt(v: Any) -> str:
    return f'{float(v):g}'


def names() -> Iterable[str]:
    """Every variation name."""
    return VARIATIONS.keys()
