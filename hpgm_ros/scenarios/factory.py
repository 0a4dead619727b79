"""The one factory of a run's models: frame model x angles model x dynamics x force model.

Every program that tracks builds its models here: ``track`` and the tests through
:func:`hpgm_ros.analysis.models.build_models` (which adds the filter), ``experiment`` (and so
``study``, ``reproduce``, ``bench filter``) through :func:`build_models` with the scenario's own
frame model, and the ROS nodes (:mod:`hpgm_ros.nodes.common`) from their parameters.  The choices
are str enums whose values are the CLI/JSON/parameter strings (``FramesName.IERS == "iers"``), and
each frame model is a frozen :class:`FramesDefinition` in :data:`FRAMES_DEFINITIONS` (what it can
measure and propagate, how its models are made), so a third sky is one more definition, not one
more ``if frames == ...`` in three modules (docs/EXTENDING.md).

* ``frames``: ``paper`` (:class:`~hpgm_ros.astro.frames.FrameModel`: the paper's GMST-only ECI and
  circular Moon; its geometry depends on ``epoch_utc``) or ``iers`` (the real sky with the DE421
  Sun and Moon, docs/REALSKY.md; the epoch is only the origin of ``t_s``).
* ``angles``: the pair the filter's own sensor measures (``azel`` | ``radec``,
  :func:`hpgm_ros.sensors.angles.make_angles_model`); ``radec`` needs ``iers``.
* ``dynamics``: ``cr3bp`` (the paper's; with ``iers`` the CR3BP of the DE421 Moon at each
  propagation) or ``ephemeris`` (DE421 point masses; ``iers`` only).
* ``force_model`` (``ephemeris`` only; :func:`hpgm_ros.scenarios.realsky.force_model_options`) with
  the SRP area-to-mass ratio ``amr_m2_per_kg`` (m^2/kg; None = :data:`DEFAULT_AMR_M2_PER_KG`) and
  ``reflectivity_cr``.

Times: ``epoch_utc`` is the UTC instant of ``t_s = 0``; ``t_s`` counts SI seconds (the paper
frames' UTC seconds equal SI seconds away from a leap second).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime
from enum import Enum
from typing import TYPE_CHECKING, Any, Callable, TypeVar, cast

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import FrameModel, Site
from hpgm_ros.astro.protocols import DynamicsModel, Frames
from hpgm_ros.scenarios.realsky import FORCE_MODEL_NAMES, de421_frame_model, realsky_dynamics_model
from hpgm_ros.sensors.angles import make_angles_model
from hpgm_ros.sensors.protocols import AnglesModel

if TYPE_CHECKING:
    from hpgm_ros.astro.iers_frames import IersFrameModel

_E = TypeVar("_E", bound="_NameEnum")

__all__ = ["FramesName", "AnglesName", "DynamicsName", "FORCE_MODELS", "DEFAULT_AMR_M2_PER_KG",
           "FramesDefinition", "FRAMES_DEFINITIONS", "ModelSet", "frame_model_for", "scenario_args",
           "build_models"]


class _NameEnum(str, Enum):
    """A str enum whose members are their values in text (``str``, f-strings, JSON)."""

    def __str__(self) -> str:
        return str(self.value)

    def __format__(self, format_spec: str) -> str:
        return str.__format__(self, format_spec)

    @classmethod
    def values(cls) -> tuple[str, ...]:
        return tuple(m.value for m in cls)

    @classmethod
    def parse(cls: type[_E], value: Any, what: str) -> _E:
        """The member of ``value``; ValueError ``"<what> must be one of (...), got ..."``."""
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"{what} must be one of {cls.values()}, got {value!r}") from None


class FramesName(_NameEnum):
    """Values of the ``frames`` parameter."""

    PAPER = "paper"
    IERS = "iers"


class AnglesName(_NameEnum):
    """Values of the ``angles`` parameter (the filter's own angle pair)."""

    AZEL = "azel"
    RADEC = "radec"


class DynamicsName(_NameEnum):
    """Values of the ``dynamics`` parameter."""

    CR3BP = "cr3bp"
    EPHEMERIS = "ephemeris"


#: Named force models of the ``ephemeris`` dynamics (:func:`hpgm_ros.scenarios.realsky.force_model_options`).
FORCE_MODELS: tuple[str, ...] = tuple(FORCE_MODEL_NAMES)
#: Area-to-mass ratio (m^2/kg) the SRP presets use when none is given: a starting value of the
#: order of spent upper stages and small spacecraft (0.005-0.03 m^2/kg), to be estimated or given.
DEFAULT_AMR_M2_PER_KG = 0.01


@dataclass(frozen=True)
class FramesDefinition:
    """What one frame model offers the factory.

    Attributes
    ----------
    name : the ``frames`` value.
    make_frame_model : ``(epoch_utc, moon_plane_tilt_rad) -> Frames``.
    angles, dynamics : the angle pairs and dynamics its filter supports.
    default_dynamics : the dynamics a command uses when none is asked for.
    make_dynamics : ``(dynamics name, frame model, **forces) -> DynamicsModel | None`` (None = the
        filter's default, the paper CR3BP in the sensor's frame model: bit-identical paper runs).
    refusal : the reason a dynamics or angles choice outside this model's is refused, by choice.
    scenario_args : ``(frame model, truth dynamics) -> dict``, the keywords of
        :func:`hpgm_ros.scenarios.paper.build_scenario` that put a scenario in this frame model.
    """

    name: FramesName
    make_frame_model: Callable[[datetime, float], Frames]
    angles: tuple[AnglesName, ...]
    dynamics: tuple[DynamicsName, ...]
    default_dynamics: DynamicsName
    make_dynamics: Callable[..., DynamicsModel | None]
    refusal: dict[str, str]
    scenario_args: Callable[[Frames, str], dict]


def _paper_frame_model(epoch_utc: datetime, moon_plane_tilt_rad: float = 0.0) -> FrameModel:
    return FrameModel(epoch_utc=epoch_utc, moon_plane_tilt_rad=moon_plane_tilt_rad)


def _iers_frame_model(epoch_utc: datetime, moon_plane_tilt_rad: float = 0.0) -> Frames:
    return de421_frame_model(epoch_utc)  # the tilt is the real Moon's own


def _iers_dynamics(name: str, model: Frames, *, force_model: str = "point-mass", amr_m2_per_kg: float | None = None,
                   reflectivity_cr: float = 1.0) -> DynamicsModel:
    model = cast("IersFrameModel", model)  # the iers world's frame model (_iers_frame_model)
    if force_model == "point-mass":
        return realsky_dynamics_model(name, model)
    return realsky_dynamics_model(name, model, force_model=force_model, amr_m2_per_kg=amr_m2_per_kg,
                                  reflectivity_cr=reflectivity_cr)


#: The frame models by name.
FRAMES_DEFINITIONS: dict[FramesName, FramesDefinition] = {
    FramesName.PAPER: FramesDefinition(
        FramesName.PAPER, _paper_frame_model, (AnglesName.AZEL,), (DynamicsName.CR3BP,), DynamicsName.CR3BP,
        lambda name, model, **forces: None,
        {"dynamics": "dynamics 'ephemeris' needs frames 'iers' (the real sky); the paper frames have the CR3BP",
         "angles": "RA/Dec observations need the real-sky filter (frames 'iers'); the paper frames track az/el"},
        lambda model, dynamics: {"model": model}),
    FramesName.IERS: FramesDefinition(
        FramesName.IERS, _iers_frame_model, tuple(AnglesName), tuple(DynamicsName), DynamicsName.EPHEMERIS,
        _iers_dynamics, {},
        lambda model, dynamics: {"epoch_utc": model.epoch_utc, "frames": "iers", "dynamics": dynamics}),
}


@dataclass(frozen=True)
class ModelSet:
    """What :func:`build_models` chose: ``frame_model``, the filter's own ``sensor`` and the
    ``dynamics`` model (None = the filter's default, the paper CR3BP in ``frame_model``);
    ``force_model`` (one of :data:`FORCE_MODELS`), the SRP area-to-mass ratio ``amr_m2_per_kg``
    (m^2/kg, None without SRP) and ``reflectivity_cr``.  The names are plain strings (the JSON values)."""

    frames: str
    angles: str
    dynamics_name: str
    epoch_utc: datetime
    frame_model: Frames
    sensor: AnglesModel
    dynamics: DynamicsModel | None = None
    force_model: str = "point-mass"
    amr_m2_per_kg: float | None = None
    reflectivity_cr: float = 1.0

    def describe(self) -> dict:
        d = {"frames": self.frames, "angles": self.angles, "dynamics": self.dynamics_name,
             "epoch_utc": self.epoch_utc.isoformat(), "force_model": self.force_model,
             "amr_m2_per_kg": self.amr_m2_per_kg}
        if self.amr_m2_per_kg is not None:
            d["reflectivity_cr"] = self.reflectivity_cr
        return d


def scenario_args(frame_model: Frames, truth_dynamics: str) -> dict:
    """Keywords of :func:`hpgm_ros.scenarios.paper.build_scenario` for a scenario in ``frame_model``
    (the paper model itself; the real sky at its epoch with ``truth_dynamics``)."""
    return FRAMES_DEFINITIONS[FramesName.parse(frame_model.name, "frames")].scenario_args(frame_model, truth_dynamics)


def frame_model_for(frames: str, epoch_utc: datetime, *, moon_plane_tilt_rad: float = 0.0) -> Frames:
    """The frame model ``frames`` at ``epoch_utc`` (UTC of ``t_s = 0``): ``paper`` with its synodic-plane
    tilt (rad), ``iers`` with the DE421 Sun and Moon (the tilt is then the real Moon's own)."""
    return FRAMES_DEFINITIONS[FramesName.parse(frames, "frames")].make_frame_model(epoch_utc, moon_plane_tilt_rad)


def _check_forces(force_model: str, dynamics: str, amr_m2_per_kg, reflectivity_cr) -> float | None:
    """The SRP area-to-mass ratio the force model uses (None without SRP); ValueError for a bad choice."""
    if force_model not in FORCE_MODELS:
        raise ValueError(f"force_model must be one of {FORCE_MODELS}, got {force_model!r}")
    srp = force_model.endswith("-srp")
    if amr_m2_per_kg is not None and not srp:
        raise ValueError(f"an area-to-mass ratio needs a force model with SRP (j2-srp), not {force_model!r}")
    if amr_m2_per_kg is not None and not (float(amr_m2_per_kg) >= 0.0 and math.isfinite(float(amr_m2_per_kg))):
        raise ValueError(f"amr_m2_per_kg must be finite and >= 0, got {amr_m2_per_kg!r}")
    if not (float(reflectivity_cr) >= 0.0 and math.isfinite(float(reflectivity_cr))):
        raise ValueError(f"reflectivity_cr must be finite and >= 0, got {reflectivity_cr!r}")
    if force_model != "point-mass" and dynamics != DynamicsName.EPHEMERIS:
        raise ValueError(f"force_model {force_model!r} needs dynamics 'ephemeris' (frames 'iers'); the CR3BP "
                         "of the paper frames has point masses only")
    return (DEFAULT_AMR_M2_PER_KG if amr_m2_per_kg is None else float(amr_m2_per_kg)) if srp else None


def build_models(*, frames: str | None = None, epoch_utc: datetime | None = None, site: Site,
                 sigma_rad: float = 1.5 * ARCSEC_RAD, angles: str = "azel", dynamics: str = "cr3bp",
                 force_model: str = "point-mass", amr_m2_per_kg: float | None = None, reflectivity_cr: float = 1.0,
                 frame_model: Frames | None = None, moon_plane_tilt_rad: float = 0.0) -> ModelSet:
    """Frame model, sensor (site ``site``, default sigma ``sigma_rad`` rad) and dynamics of a run.

    Give ``frames`` and ``epoch_utc`` (a new frame model, :func:`frame_model_for`), or an existing
    ``frame_model`` (a scenario's: ``frames`` then defaults to its ``name``).  ``force_model`` chooses
    the forces of the ``ephemeris`` dynamics; ``amr_m2_per_kg`` (m^2/kg) and ``reflectivity_cr`` the
    SRP of the ``*-srp`` presets (an AMR given to a preset without SRP is refused, not ignored).
    Raises ValueError for an unknown or unsupported combination (``ephemeris`` and ``radec`` need
    ``iers``; the CR3BP has point masses only).
    """
    amr = _check_forces(force_model, dynamics, amr_m2_per_kg, reflectivity_cr)
    forces: dict[str, Any] = dict(force_model=force_model, amr_m2_per_kg=amr, reflectivity_cr=float(reflectivity_cr))
    frames_name = FramesName.parse(frame_model.name if frames is None and frame_model is not None else frames,
                                   "frames")
    angles_name = AnglesName.parse(angles, "angles")
    dynamics_name = DynamicsName.parse(dynamics, "dynamics")
    world = FRAMES_DEFINITIONS[frames_name]
    if dynamics_name not in world.dynamics:
        raise ValueError(world.refusal["dynamics"])
    if angles_name not in world.angles:
        raise ValueError(world.refusal["angles"])
    if frame_model is None:
        if epoch_utc is None:
            raise ValueError("build_models needs epoch_utc or frame_model")
        frame_model = world.make_frame_model(epoch_utc, moon_plane_tilt_rad)
    elif frame_model.name != frames_name:
        raise ValueError(f"frame_model is a {frame_model.name!r} model, not {frames_name.value!r}")
    sensor = make_angles_model(angles_name.value, site, frame_model, sigma_rad=sigma_rad)
    dyn = world.make_dynamics(dynamics_name.value, frame_model, **forces)
    return ModelSet(frames_name.value, angles_name.value, dynamics_name.value, frame_model.epoch_utc, frame_model,
                    sensor, dyn, **forces)
