"""The one factory of a tracking run's models: frame model, angles (measurement) model, dynamics.

``track`` (offline, :mod:`hpgm_ros.commands.track`) and the tests build the filter of a run through
:func:`build_models`, so the three choices are made in one place (it lives in ``analysis`` because
the real-sky frame model with the DE421 Moon comes from :mod:`hpgm_ros.scenarios.realsky`):

* ``frames``: ``paper`` (:class:`~hpgm_ros.astro.frames.FrameModel`, the paper's GMST-only ECI and
  circular Moon; its geometry depends on ``epoch_utc``, so a file simulated in it must be tracked
  with the same epoch) or ``iers`` (the real sky, docs/REALSKY.md; any epoch is only the origin
  of ``t_s``).
* ``angles``: the pair the filter's own sensor measures (``azel`` | ``radec``); observations of
  the other pair are modelled by the filter's :meth:`sensor_for` hook where the filter has one.
* ``dynamics``: ``cr3bp`` (the paper's) or ``ephemeris`` (DE421 point masses; ``iers`` only).
* ``force_model`` (:data:`FORCE_MODELS`, ``ephemeris`` only; docs/REALSKY.md "Force models"):
  ``point-mass`` (Earth, Moon, Sun on DE421: the ephemeris dynamics as they always were),
  ``j2`` (+ Earth's J2 about the true pole), ``j2-srp`` (+ cannonball solar radiation pressure
  with the Earth's and the Moon's conical shadows), ``j2-j3-j4-srp`` (+ J3 and J4).  The SRP
  presets take ``amr_m2_per_kg`` (area-to-mass ratio, m^2/kg; None = :data:`DEFAULT_AMR_M2_PER_KG`,
  a starting value, reported by :meth:`TrackingModels.describe`) and ``reflectivity_cr``.

Times: ``epoch_utc`` is the UTC instant of ``t_s = 0``; ``t_s`` counts SI seconds (the paper
frames' UTC seconds equal SI seconds away from a leap second).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from hpgm_ros.astro.frames import FrameModel, Site
from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.sensors.measurements import AzElModel

__all__ = ["FRAMES", "ANGLES", "DYNAMICS_NAMES", "FORCE_MODELS", "DEFAULT_AMR_M2_PER_KG", "TrackingModels",
           "build_models"]

FRAMES = ("paper", "iers")
ANGLES = ("azel", "radec")
DYNAMICS_NAMES = ("cr3bp", "ephemeris")
#: Named force models of the ``ephemeris`` dynamics (:func:`hpgm_ros.scenarios.realsky.force_model_options`).
FORCE_MODELS = ("point-mass", "j2", "j2-srp", "j2-j3-j4-srp")
#: Area-to-mass ratio (m^2/kg) the SRP presets use when none is given: a starting value of the
#: order of spent upper stages and small spacecraft (0.005-0.03 m^2/kg), to be estimated or given.
DEFAULT_AMR_M2_PER_KG = 0.01


@dataclass(frozen=True)
class TrackingModels:
    """What :func:`build_models` chose: ``frame_model``, the filter's own ``sensor`` and the
    ``dynamics`` model (None = the filter's default, the paper CR3BP in ``frame_model``);
    ``force_model`` (one of :data:`FORCE_MODELS`), the SRP area-to-mass ratio ``amr_m2_per_kg``
    (m^2/kg, None without SRP) and ``reflectivity_cr``."""

    frames: str
    angles: str
    dynamics_name: str
    epoch_utc: datetime
    frame_model: Any
    sensor: Any
    dynamics: Any = None
    force_model: str = "point-mass"
    amr_m2_per_kg: float | None = None
    reflectivity_cr: float = 1.0

    def make_filter(self, config: FilterConfig) -> Filter:
        """The filter of these models (the same class the tracker node and ``experiment`` run)."""
        if self.dynamics is None:
            return Filter(config, self.sensor)
        return Filter(config, self.sensor, dynamics=self.dynamics)

    def describe(self) -> dict:
        d = {"frames": self.frames, "angles": self.angles, "dynamics": self.dynamics_name,
             "epoch_utc": self.epoch_utc.isoformat(), "force_model": self.force_model,
             "amr_m2_per_kg": self.amr_m2_per_kg}
        if self.amr_m2_per_kg is not None:
            d["reflectivity_cr"] = self.reflectivity_cr
        return d


def build_models(*, frames: str, epoch_utc: datetime, site: Site, sigma_rad: float, angles: str = "azel",
                 dynamics: str = "cr3bp", force_model: str = "point-mass", amr_m2_per_kg: float | None = None,
                 reflectivity_cr: float = 1.0) -> TrackingModels:
    """Frame model, sensor (site ``site``, default sigma ``sigma_rad`` rad) and dynamics of a run.

    ``force_model`` (:data:`FORCE_MODELS`) chooses the forces of the ``ephemeris`` dynamics;
    ``amr_m2_per_kg`` (m^2/kg) and ``reflectivity_cr`` the SRP of the ``*-srp`` presets (an AMR
    given to a preset without SRP is refused, not ignored).  Raises ValueError for an unknown or
    unsupported combination (``ephemeris`` needs ``iers``; the CR3BP has point masses only).
    """
    if force_model not in FORCE_MODELS:
        raise ValueError(f"force_model must be one of {FORCE_MODELS}, got {force_model!r}")
    srp = force_model.endswith("-srp")
    if amr_m2_per_kg is not None and not srp:
        raise ValueError(f"an area-to-mass ratio needs a force model with SRP (j2-srp), not {force_model!r}")
    if amr_m2_per_kg is not None and not (float(amr_m2_per_kg) >= 0.0 and math.isfinite(float(amr_m2_per_kg))):
        raise ValueError(f"amr_m2_per_kg must be finite and >= 0, got {amr_m2_per_kg!r}")
    if not (float(reflectivity_cr) >= 0.0 and math.isfinite(float(reflectivity_cr))):
        raise ValueError(f"reflectivity_cr must be finite and >= 0, got {reflectivity_cr!r}")
    if force_model != "point-mass" and dynamics != "ephemeris":
        raise ValueError(f"force_model {force_model!r} needs dynamics 'ephemeris' (frames 'iers'); the CR3BP "
                         "of the paper frames has point masses only")
    amr = (DEFAULT_AMR_M2_PER_KG if amr_m2_per_kg is None else float(amr_m2_per_kg)) if srp else None
    forces = dict(force_model=force_model, amr_m2_per_kg=amr, reflectivity_cr=float(reflectivity_cr))
    if frames not in FRAMES:
        raise ValueError(f"frames must be one of {FRAMES}, got {frames!r}")
    if angles not in ANGLES:
        raise ValueError(f"angles must be one of {ANGLES}, got {angles!r}")
    if dynamics not in DYNAMICS_NAMES:
        raise ValueError(f"dynamics must be one of {DYNAMICS_NAMES}, got {dynamics!r}")
    if frames == "paper":
        if dynamics != "cr3bp":
            raise ValueError("dynamics 'ephemeris' needs frames 'iers' (the real sky); the paper frames have the CR3BP")
        model = FrameModel(epoch_utc=epoch_utc)
        if angles != "azel":
            raise ValueError("RA/Dec observations need the real-sky filter (frames 'iers'); the paper frames "
                             "track az/el")
        return TrackingModels(frames, angles, dynamics, model.epoch_utc, model, AzElModel(site, model, sigma_rad=sigma_rad),
                              **forces)
    try:
        from hpgm_ros.scenarios.realsky import de421_frame_model, realsky_dynamics_model
        from hpgm_ros.sensors.angles import TopocentricAzElModel, make_angles_model
    except ImportError:
        raise ValueError("frames 'iers' is not wired into the filter in this version (needs the real-sky "
                         "scenarios and Filter.sensor_for)") from None
    model = de421_frame_model(epoch_utc)  # the iers model with the DE421 Sun and Moon (as the nodes use)
    sensor = (TopocentricAzElModel(site, model, sigma_rad=sigma_rad) if angles == "azel"
              else make_angles_model(angles, site, model, sigma_rad=sigma_rad))
    dyn = (realsky_dynamics_model(dynamics, model) if force_model == "point-mass"
           else realsky_dynamics_model(dynamics, model, force_model=force_model, amr_m2_per_kg=amr,
                                       reflectivity_cr=float(reflectivity_cr)))
    return TrackingModels(frames, angles, dynamics, model.epoch_utc, model, sensor, dyn, **forces)
