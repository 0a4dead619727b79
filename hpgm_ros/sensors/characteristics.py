"""The characteristic quantities of paper Table 1: one registry, their evaluation, uniform bounds on them.

:data:`CHARACTERISTICS` is the one table of the quantities (name -> :class:`Characteristic`: size,
unit, frame, description and the function evaluating it on ECI states).  Everything else derives
from it: the message layer's units and sizes (:data:`hpgm_ros.msg.QUANTITY_UNITS`,
:data:`~hpgm_ros.msg.QUANTITY_SIZES`), the frames the ``characteristics`` node publishes, the
tracker's site-frame check and the ``fuse`` names the filter accepts.

=========  ====  =====================  =======  ============================================
name       size  unit (``unit_name``)   frame    quantity
=========  ====  =====================  =======  ============================================
range      1     km                     site     distance site -> target (topocentric)
rates      2     rad/s                  site     d az/dt, d el/dt (ENU, Earth-fixed)
energy     1     nd (nondimensional)    synodic  pseudo-potential U* = (x^2 + y^2)/2 + ...
jacobi     1     nd (nondimensional)    synodic  Jacobi constant C = 2 U* - v^2
=========  ====  =====================  =======  ============================================

``unit`` is the symbol the messages carry (``CharacteristicBound.unit``); ``unit_name`` spells it
out and is what the JSON files (``experiment --json`` ``bounds``, the tracker's ``.bounds`` file)
have always written, so both stay as they were.

:class:`UniformCharacteristics` is the multivariate uniform ``p(Theta | x)`` on these quantities
(paper section 4.3): its likelihood is the indicator I_F(x) of Eq. 24.  (It is not the message
:class:`hpgm_ros.msg.CharacteristicBounds`, the wire form; :mod:`hpgm_ros.msg.convert` converts.)
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from hpgm_ros.astro.frames import Site, as_states, as_times, broadcast_states, eci_to_synodic, site_state_eci
from hpgm_ros.astro.protocols import Frames
from hpgm_ros.sensors.measurements import angular_rates, pseudo_potential

__all__ = ["Characteristic", "CHARACTERISTICS", "SITE_FRAME_QUANTITIES", "characteristic", "UniformCharacteristics"]

#: frame kinds of :attr:`Characteristic.frame`
FRAMES = ("site", "synodic")


def _range_km(x: np.ndarray, t: np.ndarray, site: Site, model: Frames) -> np.ndarray:
    return np.linalg.norm(x[..., :3] - site_state_eci(site, t, model)[..., :3], axis=-1)


def _energy(x: np.ndarray, t: np.ndarray, site: Site, model: Frames) -> np.ndarray:
    return pseudo_potential(eci_to_synodic(x, t, model), model.constants.mu)


def _jacobi(x: np.ndarray, t: np.ndarray, site: Site, model: Frames) -> np.ndarray:
    syn = eci_to_synodic(x, t, model)
    return 2.0 * pseudo_potential(syn, model.constants.mu) - np.sum(syn[..., 3:] ** 2, axis=-1)


@dataclass(frozen=True)
class Characteristic:
    """One characteristic quantity.

    Attributes
    ----------
    name : registry key (``range``, ``rates``, ``energy``, ``jacobi``).
    size : number of components (columns) of its value and bounds.
    unit : unit symbol carried by the messages (``km``, ``rad/s``, ``nd``).
    unit_name : the unit spelled out (``nondimensional`` for ``nd``), as the JSON files write it.
    frame : ``"site"`` (computed from the site, published in its ENU frame id) or ``"synodic"``.
    description : what it is, with the frame (for docs and messages).
    label : short phrase naming it in parameter descriptions ("the range", "U*").
    evaluate : ``f(states_eci (..., 6) km, km/s; t_s (...) s; site; model) -> (...) or (..., size)``,
        on broadcast states and times.
    """

    name: str
    size: int
    unit: str
    unit_name: str
    frame: str
    description: str
    label: str
    evaluate: Callable[[np.ndarray, np.ndarray, Site, Frames], np.ndarray] = field(repr=False, compare=False)

    @property
    def columns(self) -> int:
        """Alias of :attr:`size`."""
        return self.size

    def message_frame(self, site_frame: str) -> str:
        """The frame string of a bound message: the site's frame id, or ``synodic``."""
        return site_frame if self.frame == "site" else self.frame


#: Paper Table 1 (module docstring).
CHARACTERISTICS: dict[str, Characteristic] = {c.name: c for c in (
    Characteristic("range", 1, "km", "km", "site", "topocentric range, site to target", "the range", _range_km),
    Characteristic("rates", 2, "rad/s", "rad/s", "site", "topocentric ENU, Earth-fixed (d az/dt, d el/dt)",
                   "(d az/dt, d el/dt)", lambda x, t, site, model: angular_rates(x, t, site, model)),
    Characteristic("energy", 1, "nd", "nondimensional", "synodic", "synodic pseudo-potential energy (U*)", "U*",
                   _energy),
    Characteristic("jacobi", 1, "nd", "nondimensional", "synodic", "synodic Jacobi constant (2 U* - v^2)",
                   "the Jacobi constant", _jacobi),
)}
#: Quantities computed from (and published in the frame of) the observing site.
SITE_FRAME_QUANTITIES: tuple[str, ...] = tuple(n for n, c in CHARACTERISTICS.items() if c.frame == "site")


def characteristic(name: str, states_eci: Any, t_s: Any, site: Site, model: Frames) -> np.ndarray:
    """Evaluate a paper Table-1 characteristic ``theta(x)`` of ECI states.

    Parameters
    ----------
    name : {'range', 'rates', 'energy', 'jacobi'}
        See :data:`CHARACTERISTICS` for units and frames.
    states_eci : (6,) or (N, 6) array
        ECI states, km and km/s.
    t_s : float or (N,) array
        Seconds from the epoch.
    site : Site
    model : Frames (frame model)

    Returns
    -------
    ndarray
        ``()`` / ``(N,)`` for one-column characteristics, ``(2,)`` / ``(N, 2)`` for ``rates``.
    """
    if name not in CHARACTERISTICS:
        raise ValueError(f"unknown characteristic {name!r}; choose one of {', '.join(CHARACTERISTICS)}")
    x, t = broadcast_states(as_states(states_eci, name="states_eci"), as_times(t_s))
    return CHARACTERISTICS[name].evaluate(x, t, site, model)


@dataclass(frozen=True)
class UniformCharacteristics:
    """Uniform bounds on Table-1 characteristics: ``{name: (lower, upper)}`` (paper section 4.3).

    Units per :data:`CHARACTERISTICS`: range km (site to target), rates rad/s (d az/dt, d el/dt
    as the telescope sees them; two columns), energy U* and Jacobi constant nondimensional
    (synodic).  A missing name is unconstrained.  A scalar bound of a multi-column quantity
    applies to every column.
    """

    bounds: Mapping[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        clean: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for name, pair in dict(self.bounds).items():
            if name not in CHARACTERISTICS:
                raise ValueError(f"unknown characteristic {name!r}; choose from {', '.join(CHARACTERISTICS)}")
            cols = CHARACTERISTICS[name].size
            lo = np.asarray(pair[0], dtype=float).reshape(-1)
            hi = np.asarray(pair[1], dtype=float).reshape(-1)
            if lo.size == 1 and cols > 1:
                lo = np.repeat(lo, cols)
            if hi.size == 1 and cols > 1:
                hi = np.repeat(hi, cols)
            if lo.shape != (cols,) or hi.shape != (cols,):
                raise ValueError(f"{name} bounds need {cols} value(s) each, got {lo.size} and {hi.size}")
            if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
                raise ValueError(f"{name} bounds must satisfy lower <= upper, got {lo} > {hi}")
            lo.setflags(write=False)
            hi.setflags(write=False)
            clean[name] = (lo, hi)
        object.__setattr__(self, "bounds", clean)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.bounds)

    def subset(self, names) -> "UniformCharacteristics":
        """Bounds restricted to ``names`` (unknown or absent names raise)."""
        names = list(names)
        missing = [n for n in names if n not in self.bounds]
        if missing:
            raise ValueError(f"no bounds for {missing}; have {list(self.bounds)}")
        return UniformCharacteristics({n: self.bounds[n] for n in names})

    def indicator(self, states_eci: np.ndarray, t_s: float, site: Site, model: Frames) -> np.ndarray:
        """I_F(x) of paper Eq. 24: (N,) bool, True where every bounded characteristic is inside."""
        x = np.atleast_2d(states_eci)
        ok = np.ones(x.shape[0], dtype=bool)
        for name, (lo, hi) in self.bounds.items():
            val = characteristic(name, x, t_s, site, model).reshape(x.shape[0], -1)
            ok &= np.all((val >= lo) & (val <= hi), axis=1)
        return ok

    def as_dict(self) -> dict:
        """``{name: {"lower": [...], "upper": [...], "unit": unit_name}}`` (the JSON files' layout)."""
        return {n: {"lower": lo.tolist(), "upper": hi.tolist(), "unit": CHARACTERISTICS[n].unit_name}
                for n, (lo, hi) in self.bounds.items()}
