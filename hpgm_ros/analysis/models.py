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

Times: ``epoch_utc`` is the UTC instant of ``t_s = 0``; ``t_s`` counts SI seconds (the paper
frames' UTC seconds equal SI seconds away from a leap second).
"""
from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

from hpgm_ros.astro.frames import FrameModel, Site
from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.sensors.measurements import AzElModel

__all__ = ["FRAMES", "ANGLES", "DYNAMICS_NAMES", "TrackingModels", "build_models"]

FRAMES = ("paper", "iers")
ANGLES = ("azel", "radec")
DYNAMICS_NAMES = ("cr3bp", "ephemeris")


@dataclass(frozen=True)
class TrackingModels:
    """What :func:`build_models` chose: ``frame_model``, the filter's own ``sensor`` and the
    ``dynamics`` model (None = the filter's default, the paper CR3BP in ``frame_model``)."""

    frames: str
    angles: str
    dynamics_name: str
    epoch_utc: datetime
    frame_model: Any
    sensor: Any
    dynamics: Any = None

    def make_filter(self, config: FilterConfig) -> Filter:
        """The filter of these models (the same class the tracker node and ``experiment`` run)."""
        if self.dynamics is None:
            return Filter(config, self.sensor)
        return Filter(config, self.sensor, dynamics=self.dynamics)

    def describe(self) -> dict:
        return {"frames": self.frames, "angles": self.angles, "dynamics": self.dynamics_name,
                "epoch_utc": self.epoch_utc.isoformat()}


def build_models(*, frames: str, epoch_utc: datetime, site: Site, sigma_rad: float, angles: str = "azel",
                 dynamics: str = "cr3bp") -> TrackingModels:
    """Frame model, sensor (site ``site``, default sigma ``sigma_rad`` rad) and dynamics of a run.

    Raises ValueError for an unknown or unsupported combination (``ephemeris`` needs ``iers``).
    """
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
        return TrackingModels(frames, angles, dynamics, model.epoch_utc, model, AzElModel(site, model, sigma_rad=sigma_rad))
    try:
        from hpgm_ros.scenarios.realsky import de421_frame_model, realsky_dynamics_model
        from hpgm_ros.sensors.angles import TopocentricAzElModel, make_angles_model
    except ImportError:
        raise ValueError("frames 'iers' is not wired into the filter in this version (needs the real-sky "
                         "scenarios and Filter.sensor_for)") from None
    model = de421_frame_model(epoch_utc)  # the iers model with the DE421 Sun and Moon (as the nodes use)
    sensor = (TopocentricAzElModel(site, model, sigma_rad=sigma_rad) if angles == "azel"
              else make_angles_model(angles, site, model, sigma_rad=sigma_rad))
    return TrackingModels(frames, angles, dynamics, model.epoch_utc, model, sensor,
                          realsky_dynamics_model(dynamics, model))
