"""An impulsive manoeuvre of the truth: a delta-v the filter does not know about.

:class:`ImpulsiveManeuver` (``t_s`` s from the scenario epoch, ``dv_km_s`` (3,) inertial) is
applied by the scenario builders (:func:`hpgm_ros.scenarios.paper.build_scenario` ``maneuver=``,
also for ``frames="iers"``): the truth is the unchanged dense solution up to and including
``t_s``, and after it a second dense solution of the same dynamics started from
``x(t_s) + [0, dv]``.  The delta-v is added in the inertial frame the truth is expressed in:
the paper's ECI of the frame model (:mod:`hpgm_ros.astro.frames`; Earth-centred, the authors'
axes) with the paper frames, GCRS with ``frames: iers``.  The schedule, visibility and
observations are simulated from that truth (so the observations up to ``t_s`` are those of
the scenario without the manoeuvre: same times, same noise draws), and observations after
``t_s`` see the manoeuvred object.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, cast

import numpy as np

__all__ = ["ImpulsiveManeuver", "PiecewiseTruth", "parse_dv_mps"]


@dataclass(frozen=True)
class ImpulsiveManeuver:
    """A delta-v ``dv_km_s`` (3,), km/s, inertial (module docstring), at ``t_s`` s from the epoch."""

    t_s: float
    dv_km_s: tuple[float, float, float]

    def __post_init__(self) -> None:
        dv = tuple(float(v) for v in np.asarray(self.dv_km_s, dtype=float).reshape(-1))
        if len(dv) != 3 or not all(math.isfinite(v) for v in dv):
            raise ValueError(f"a manoeuvre delta-v is 3 finite numbers, got {self.dv_km_s!r}")
        if not (math.isfinite(float(self.t_s)) and float(self.t_s) >= 0.0):
            raise ValueError(f"a manoeuvre epoch must be finite and >= 0 s, got {self.t_s!r}")
        object.__setattr__(self, "dv_km_s", dv)
        object.__setattr__(self, "t_s", float(self.t_s))

    @classmethod
    def from_mps(cls, t_s: float, dv_mps) -> "ImpulsiveManeuver":
        """From a delta-v in m/s (the command line's unit)."""
        dv = tuple(float(v) / 1000.0 for v in np.asarray(dv_mps, dtype=float).reshape(-1))
        return cls(t_s, cast("tuple[float, float, float]", dv))  # __post_init__ checks the length

    @property
    def dv_mps(self) -> list[float]:
        return [1000.0 * v for v in self.dv_km_s]

    def applied_to(self, state: np.ndarray) -> np.ndarray:
        """``state`` (6,) with the delta-v added to its velocity (same frame and units: km, km/s)."""
        x = np.array(state, dtype=float).reshape(6)
        x[3:] += np.asarray(self.dv_km_s)
        return x

    def as_dict(self, frame: str) -> dict:
        return {"t_s": self.t_s, "dv_mps": self.dv_mps, "dv_km_s": list(self.dv_km_s), "frame": frame}


def parse_dv_mps(text: str) -> tuple[float, float, float]:
    """``"DX,DY,DZ"`` (m/s) -> a 3-tuple; ValueError otherwise."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 3:
        raise ValueError(f"a delta-v is DX,DY,DZ (three numbers, m/s), got {text!r}")
    vals = (float(parts[0]), float(parts[1]), float(parts[2]))
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"a delta-v must be finite, got {text!r}")
    return vals


class PiecewiseTruth:
    """``f(t (M,)) -> (M, rows)`` from ``before`` for ``t <= t_burn`` and ``after`` beyond it.

    ``before``/``after`` are callables of an array of times; ``layout`` is ``"rows"`` when they
    return (M, 6) and ``"columns"`` when they return (6, M) (scipy's dense solutions).
    """

    def __init__(self, before: Callable, after: Callable, t_burn: float, layout: str = "rows"):
        self.before, self.after, self.t_burn, self.layout = before, after, float(t_burn), layout

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        scalar = t.ndim == 0
        t1 = np.atleast_1d(t)
        late = t1 > self.t_burn
        if self.layout == "columns":
            out = np.array(np.asarray(self.before(t1), dtype=float).reshape(6, -1))
            if late.any():
                out[:, late] = np.asarray(self.after(t1[late]), dtype=float).reshape(6, -1)
            return out[:, 0] if scalar else out
        out = np.array(np.asarray(self.before(t1), dtype=float).reshape(-1, 6))
        if late.any():
            out[late] = np.asarray(self.after(t1[late]), dtype=float).reshape(-1, 6)
        return out[0] if scalar else out
