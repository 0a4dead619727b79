"""Characteristic bounds of "the target is in this orbit regime", derived from a scenario's truth.

Paper section 2.3: "knowing that a target exists within this orbit regime may be abstracted ...
into a set of valid observer-target distances or potential energies over time by a simple
simulation".  :func:`bounds_from_orbit` is that simulation; the offline experiments
(:mod:`hpgm_ros.analysis.experiment`) and the ``characteristics`` node both use it.
"""
from __future__ import annotations

import math
from typing import Iterable

import numpy as np

from hpgm_ros.scenarios.paper import Scenario
from hpgm_ros.sensors.characteristics import CHARACTERISTICS, UniformCharacteristics, characteristic

__all__ = ["DEFAULT_MARGIN", "DEFAULT_REL_FLOOR", "bounds_from_orbit"]

#: Default relative widening of a characteristic band (fraction of its width, each side).
DEFAULT_MARGIN = 0.1
#: Smallest half-width of a band, relative to the band's centre (a constant of motion such as
#: the Jacobi constant has a zero-width band along the truth).
DEFAULT_REL_FLOOR = 1e-3


def bounds_from_orbit(scenario: Scenario, names: Iterable[str], margin: float = DEFAULT_MARGIN, *,
                      rel_floor: float = DEFAULT_REL_FLOOR, span_s: float | None = None,
                      step_s: float = 600.0) -> UniformCharacteristics:
    """Characteristic bounds of "the target is in this orbit", from the scenario truth.

    Every characteristic in ``names`` (``range`` km from the site, ``rates`` rad/s as the
    telescope sees them, ``energy`` U*, ``jacobi``; the registry of :mod:`hpgm_ros.sensors.characteristics`) is
    evaluated on the truth every ``step_s`` over one orbit period from the scenario epoch (or
    ``span_s``; the truth span for the non-periodic L2 trajectory), from this site (the site
    rotates with the Earth, so the range and rate bands include the daily geometry).  The band
    [min, max] of each column is widened on each side by ``margin`` times its width, and to at
    least ``rel_floor * |centre|`` (the Jacobi constant is constant along the truth).

    Parameters
    ----------
    scenario : Scenario
    names : characteristic names (a comma-separated string is accepted too)
    margin : relative widening (>= 0)
    rel_floor : smallest half-width relative to the band centre (>= 0)
    span_s : time span of the simulation, s (default: one period, else the truth span)
    step_s : grid spacing, s

    Returns
    -------
    UniformCharacteristics
    """
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    names = list(dict.fromkeys(names))
    bad = [n for n in names if n not in CHARACTERISTICS]
    if bad:
        raise ValueError(f"unknown characteristics {bad}; choose from {', '.join(CHARACTERISTICS)}")
    if not (margin >= 0.0 and math.isfinite(margin)) or not (rel_floor >= 0.0 and math.isfinite(rel_floor)):
        raise ValueError("margin and rel_floor must be finite and >= 0")
    if not step_s > 0.0:
        raise ValueError("step_s must be positive")
    if span_s is None:
        span_s = (scenario.period_nd * scenario.model.constants.time_s if scenario.period_nd is not None
                  else scenario.truth_span_s)
    span_s = min(float(span_s), float(scenario.truth_span_s))
    t = np.linspace(0.0, span_s, max(int(math.ceil(span_s / step_s)) + 1, 2))
    x = scenario.truth_eci(t)
    out = {}
    for name in names:
        v = np.asarray(characteristic(name, x, t, scenario.site, scenario.model), dtype=float).reshape(t.size, -1)
        v = v[np.all(np.isfinite(v), axis=1)]
        lo, hi = v.min(axis=0), v.max(axis=0)
        half = 0.5 * (hi - lo)
        mid = 0.5 * (hi + lo)
        pad = np.maximum(margin * (hi - lo), np.maximum(rel_floor * np.abs(mid) - half, 0.0))
        out[name] = (lo - pad, hi + pad)
    return UniformCharacteristics(out)
