"""The ``iers`` frame model: the real sky beside the paper's ``paper`` model (:mod:`hpgm_ros.astro.frames`).

Choose with the parameter ``frames: paper | iers`` (:data:`FRAME_MODEL_NAMES`,
:func:`make_frame_model`).

* **Inertial frame** -- geocentric, GCRS axes (ICRF-aligned), km and km/s. Where the paper model
  says "ECI" this model means GCRS; method names say ``gcrs`` and keep ``eci`` aliases so code
  written for the paper model reads the same.
* **Time** -- ``t_s`` counts **SI (TAI) seconds** from ``epoch_utc``, not UTC clock seconds: across
  an inserted leap second the UTC reading advances by ``t_s - 1``. :meth:`IersFrameModel.t_s_of_utc`
  and :meth:`IersFrameModel.utc_datetime` convert both ways; a ROS header stamp (UTC) maps to
  ``t_s`` through them.
* **Earth orientation** -- :mod:`hpgm_ros.astro.earth_orientation` (IAU 2006/2000A, ERA, polar
  motion, IERS EOP bundled; predictions then a held-value fallback with a warning, never a
  download). Sites are WGS-84 (``erfa.gd2gc``) in the ITRS; ENU axes as in the paper model.
* **Sun, Moon, Earth's barycentric velocity** -- hooks. Each is a callable
  ``f(tdb_jd1, tdb_jd2) -> array (..., 3) or (..., 6)`` (km or km and km/s, GCRS axes, geocentric
  for Sun and Moon; Earth velocity barycentric, km/s). Defaults, all from ERFA (no files):
  the Sun from ``erfa.epv00`` (minus the heliocentric Earth; ~5 km, i.e. 0.01 arcsec), the Moon
  from ``erfa.moon98`` (Meeus; RMS 2.9 arcsec / 6 km, worst 18 arcsec / 32 km against ELP/MPP02),
  the Earth's barycentric velocity from ``erfa.epv00`` (~1.4 mm/s). Replace the Moon with the JPL
  ephemeris (:mod:`hpgm_ros.astro.ephemeris`, when present) for tracking work.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import TYPE_CHECKING, Any, Callable, ClassVar

import erfa
import numpy as np

from hpgm_ros.astro.constants import EARTH_MOON, SystemConstants
from hpgm_ros.astro.earth_orientation import (
    EarthRotation,
    earth_rotation,
    gcrs_to_itrs_state,
    itrs_to_gcrs_state,
    site_itrs_km,
)
from hpgm_ros.astro.frames import AUTHORS_EPOCH_UTC, FrameModel, Site, as_states, as_times, broadcast_states, enu_matrix
from hpgm_ros.astro.protocols import Frames
from hpgm_ros.astro.rotating_frame import gcrs_to_pulsating, pulsating_to_gcrs
from hpgm_ros.astro.timescales import SECONDS_PER_DAY, Epochs

__all__ = [
    "FRAME_MODEL_NAMES",
    "AU_KM",
    "IersFrameModel",
    "make_frame_model",
    "frame_model_name",
    "erfa_sun_gcrs_km",
    "erfa_moon_gcrs_km",
    "erfa_earth_velocity_bcrs_km_s",
]

#: Values of the ``frames`` parameter.
FRAME_MODEL_NAMES = ("paper", "iers")
#: Astronomical unit, km (IAU 2012, exact).
AU_KM = 149597870.7

EphemerisHook = Callable[[np.ndarray, np.ndarray], np.ndarray]


# --------------------------------------------------------------------------------------------
# Default hooks (ERFA, no files)
# --------------------------------------------------------------------------------------------
def erfa_sun_gcrs_km(tdb_jd1: np.ndarray, tdb_jd2: np.ndarray) -> np.ndarray:
    """Geometric geocentric Sun, GCRS axes: position km and velocity km/s, (..., 6) (``erfa.epv00``)."""
    pvh, _ = erfa.epv00(tdb_jd1, tdb_jd2)
    return -np.concatenate([pvh["p"] * AU_KM, pvh["v"] * (AU_KM / SECONDS_PER_DAY)], -1)


def erfa_moon_gcrs_km(tdb_jd1: np.ndarray, tdb_jd2: np.ndarray) -> np.ndarray:
    """Geometric geocentric Moon, GCRS: km and km/s, (..., 6) (``erfa.moon98``; TDB used for TT)."""
    pv = erfa.moon98(tdb_jd1, tdb_jd2)
    return np.concatenate([pv["p"] * AU_KM, pv["v"] * (AU_KM / SECONDS_PER_DAY)], -1)


def erfa_earth_velocity_bcrs_km_s(tdb_jd1: np.ndarray, tdb_jd2: np.ndarray) -> np.ndarray:
    """Barycentric velocity of the geocentre, km/s, ICRS axes, (..., 3) (``erfa.epv00``)."""
    _, pvb = erfa.epv00(tdb_jd1, tdb_jd2)
    return pvb["v"] * (AU_KM / SECONDS_PER_DAY)


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class IersFrameModel:
    """Epoch, Earth orientation and ephemeris hooks of the real sky.

    Parameters
    ----------
    epoch_utc : datetime
        Timezone-aware UTC instant of ``t_s = 0`` (default: the authors' 2024-05-03T02:41:15Z).
    constants : SystemConstants
        Kept for interface parity with :class:`~hpgm_ros.astro.frames.FrameModel` (GM values, radii).
    sun_gcrs_km, moon_gcrs_km : callable or None
        Ephemeris hooks ``f(tdb_jd1, tdb_jd2) -> (..., 3 or 6)`` km (km/s), geocentric GCRS;
        None = the ERFA defaults (module docstring).
    earth_velocity_bcrs_km_s : callable or None
        ``f(tdb_jd1, tdb_jd2) -> (..., 3)`` km/s; None = ``erfa.epv00``.
    """

    epoch_utc: datetime = AUTHORS_EPOCH_UTC
    constants: SystemConstants = field(default=EARTH_MOON)
    sun_gcrs_km: EphemerisHook | None = field(default=None, compare=False, repr=False)
    moon_gcrs_km: EphemerisHook | None = field(default=None, compare=False, repr=False)
    earth_velocity_bcrs_km_s: EphemerisHook | None = field(default=None, compare=False, repr=False)

    #: The ``frames`` parameter value of this model (:class:`hpgm_ros.astro.protocols.Frames`).
    name = "iers"
    #: A real Moon (eccentric, inclined, perturbed): the CR3BP is a model error here.
    circular_moon = False
    #: The Earth's barycentric velocity is known (:meth:`earth_velocity_bcrs`).
    has_barycentric_motion = True
    #: The inertial frame of the states.
    inertial_frame = "GCRS"
    if TYPE_CHECKING:  # set once by __post_init__ (not dataclass fields: they stay out of eq/repr)
        _epoch0: ClassVar[Epochs]
        _rotation_cache: ClassVar[dict[float, EarthRotation]]

    def __post_init__(self) -> None:
        if not isinstance(self.epoch_utc, datetime):
            raise ValueError(f"IersFrameModel.epoch_utc must be a datetime, got {type(self.epoch_utc).__name__}")
        if self.epoch_utc.tzinfo is None or self.epoch_utc.utcoffset() is None:
            raise ValueError("IersFrameModel.epoch_utc must be timezone-aware (e.g. tzinfo=timezone.utc)")
        object.__setattr__(self, "epoch_utc", self.epoch_utc.astimezone(timezone.utc))
        if not isinstance(self.constants, SystemConstants):
            raise ValueError("IersFrameModel.constants must be a SystemConstants")
        for name in ("sun_gcrs_km", "moon_gcrs_km", "earth_velocity_bcrs_km_s"):
            hook = getattr(self, name)
            if hook is not None and not callable(hook):
                raise ValueError(f"IersFrameModel.{name} must be callable or None")
        object.__setattr__(self, "_epoch0", Epochs.from_utc_datetime(self.epoch_utc))
        object.__setattr__(self, "_rotation_cache", {})

    # ----- time
    def epochs(self, t_s: Any) -> Epochs:
        """The instants ``epoch_utc + t_s`` SI seconds, () or (M,)."""
        t = as_times(t_s)
        e0 = self._epoch0
        return Epochs(np.broadcast_to(e0.tai_jd1, t.shape), e0.tai_jd2 + t / SECONDS_PER_DAY)

    def t_s_of_utc(self, when_utc: datetime) -> float:
        """SI seconds from the epoch to a UTC instant (a ROS header stamp, an observation time)."""
        return float(Epochs.from_utc_datetime(when_utc).seconds_since(self._epoch0))

    def utc_datetime(self, t_s: float) -> datetime:
        """UTC datetime of ``t_s`` (inside a leap second: the first second of the next day)."""
        return self.epochs(float(t_s)).utc_datetimes()[0]

    def utc_iso(self, t_s: float) -> str:
        """ISO 8601 UTC string of ``t_s``, e.g. ``2027-03-01T00:00:00.000000Z``."""
        return self.utc_datetime(t_s).strftime("%Y-%m-%dT%H:%M:%S.%fZ")

    # ----- Earth orientation
    def rotation(self, t_s: Any) -> EarthRotation:
        """GCRS -> ITRS rotation and its rate at ``t_s`` (scalar epochs are cached, 256 entries)."""
        t = as_times(t_s)
        if t.ndim == 0:
            key = float(t)
            cache = self._rotation_cache
            hit = cache.get(key)
            if hit is None:
                if len(cache) >= 256:
                    cache.pop(next(iter(cache)))
                hit = cache[key] = earth_rotation(self.epochs(t))
            return hit
        return earth_rotation(self.epochs(t))

    def gcrs_to_itrs_matrix(self, t_s: Any) -> np.ndarray:
        """``r_itrs = M r_gcrs``: (3, 3) or (M, 3, 3)."""
        return self.rotation(t_s).matrix

    def gcrs_to_itrs(self, states_gcrs: Any, t_s: Any) -> np.ndarray:
        """GCRS states (km, km/s) -> ITRS states (Earth-fixed velocity)."""
        t = as_times(t_s)
        return gcrs_to_itrs_state(states_gcrs, self.epochs(t), self.rotation(t))

    def itrs_to_gcrs(self, states_itrs: Any, t_s: Any) -> np.ndarray:
        """ITRS states (km, km/s) -> GCRS states."""
        t = as_times(t_s)
        return itrs_to_gcrs_state(states_itrs, self.epochs(t), self.rotation(t))

    # ----- observer
    def site_itrs_km(self, site: Site) -> np.ndarray:
        """WGS-84 site position in the ITRS, km, (3,)."""
        return site_itrs_km(site)

    def site_state_gcrs(self, site: Site, t_s: Any) -> np.ndarray:
        """Inertial state of the Earth-fixed site, GCRS axes, km and km/s: (6,) or (M, 6)."""
        t = as_times(t_s)
        fixed = np.concatenate([site_itrs_km(site), np.zeros(3)])
        return self.itrs_to_gcrs(np.broadcast_to(fixed, t.shape + (6,)), t)

    def gcrs_to_enu_matrix(self, site: Site, t_s: Any) -> np.ndarray:
        """Rotation from GCRS axes to the site's East-North-Up axes, (3, 3) or (M, 3, 3)."""
        return np.einsum("ij,...jk->...ik", enu_matrix(site), self.gcrs_to_itrs_matrix(t_s))

    # Aliases with the paper model's vocabulary ("ECI" = GCRS here).
    site_state_eci = site_state_gcrs
    eci_to_enu_matrix = gcrs_to_enu_matrix
    eci_to_earth_fixed = gcrs_to_itrs
    site_fixed_km = site_itrs_km

    # ----- the synodic frame: the instantaneous rotating, pulsating frame of this model's Moon
    def synodic_to_eci(self, states_nd: Any, t_s: Any) -> np.ndarray:
        """Pulsating synodic nondimensional states -> GCRS km, km/s
        (:func:`hpgm_ros.astro.rotating_frame.pulsating_to_gcrs`)."""
        x, t = broadcast_states(as_states(states_nd, name="states_nd"), as_times(t_s))
        return pulsating_to_gcrs(x, self.moon_state_gcrs(t), self.constants.mu)

    def eci_to_synodic(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """GCRS km, km/s -> pulsating synodic nondimensional states (the inverse of :meth:`synodic_to_eci`)."""
        x, t = broadcast_states(as_states(states_eci, name="states_eci"), as_times(t_s))
        return gcrs_to_pulsating(x, self.moon_state_gcrs(t), self.constants.mu)

    # ----- Sun, Moon, Earth motion
    def _hook(self, hook: EphemerisHook | None, default: EphemerisHook, t_s: Any) -> np.ndarray:
        tdb1, tdb2 = self.epochs(t_s).tdb_jd()
        return np.asarray((hook or default)(tdb1, tdb2), dtype=float)

    def sun_position_gcrs(self, t_s: Any) -> np.ndarray:
        """Geocentric Sun position, GCRS, km: (3,) or (M, 3)."""
        return self._hook(self.sun_gcrs_km, erfa_sun_gcrs_km, t_s)[..., :3]

    def sun_direction_gcrs(self, t_s: Any) -> np.ndarray:
        """Unit vector Earth -> Sun, GCRS: (3,) or (M, 3)."""
        p = self.sun_position_gcrs(t_s)
        return p / np.linalg.norm(p, axis=-1, keepdims=True)

    def moon_state_gcrs(self, t_s: Any) -> np.ndarray:
        """Geocentric Moon state, GCRS, km and km/s (NaN velocity if the hook gives positions only)."""
        out = self._hook(self.moon_gcrs_km, erfa_moon_gcrs_km, t_s)
        if out.shape[-1] == 3:
            out = np.concatenate([out, np.full(out.shape, math.nan)], -1)
        return out

    def moon_position_gcrs(self, t_s: Any) -> np.ndarray:
        """Geocentric Moon position, GCRS, km: (3,) or (M, 3)."""
        return self._hook(self.moon_gcrs_km, erfa_moon_gcrs_km, t_s)[..., :3]

    def earth_velocity_bcrs(self, t_s: Any) -> np.ndarray:
        """Barycentric velocity of the geocentre, km/s, ICRS (= GCRS) axes: (3,) or (M, 3)."""
        return self._hook(self.earth_velocity_bcrs_km_s, erfa_earth_velocity_bcrs_km_s, t_s)[..., :3]

    sun_direction_eci = sun_direction_gcrs
    moon_position_eci = moon_position_gcrs

    # ----- serialisation
    def as_dict(self) -> dict[str, Any]:
        """JSON-ready parameters (the hooks are code, not data: recorded by name only)."""
        def hook_name(h):
            return None if h is None else getattr(h, "__qualname__", type(h).__name__)

        from hpgm_ros.astro.earth_orientation import eop_table
        from hpgm_ros.astro.timescales import leap_second_table

        tab = eop_table()
        return {
            "frames": self.name,
            "epoch_utc": self.epoch_utc.isoformat(),
            "time_scale_of_t_s": "TAI (SI seconds from epoch_utc)",
            "precession_nutation": "IAU 2006/2000A, CIO based (erfa), IERS dX dY",
            "eop_source": tab.source.rsplit("/", 1)[-1],
            "eop_predictions_from_mjd_utc": tab.first_prediction_mjd_utc,
            "eop_end_mjd_utc": tab.end_mjd_utc,
            "leap_seconds_expire_mjd_utc": leap_second_table().expires_mjd_utc,
            "sun": hook_name(self.sun_gcrs_km) or "erfa.epv00",
            "moon": hook_name(self.moon_gcrs_km) or "erfa.moon98",
            "earth_velocity_bcrs": hook_name(self.earth_velocity_bcrs_km_s) or "erfa.epv00",
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "IersFrameModel":
        """Inverse of :meth:`as_dict` for the epoch (hooks are not restored: pass them again)."""
        try:
            epoch = datetime.fromisoformat(str(data["epoch_utc"]))
        except (KeyError, ValueError) as exc:
            raise ValueError(f"IersFrameModel.from_dict needs an ISO 'epoch_utc': {exc}") from None
        return cls(epoch_utc=epoch)


#: The frame model class of each ``frames`` value.
FRAME_MODEL_CLASSES: dict[str, type] = {"paper": FrameModel, "iers": IersFrameModel}


def make_frame_model(frames: str, epoch_utc: datetime | None = None, **kwargs: Any):
    """The frame model named by the ``frames`` parameter: ``"paper"`` -> FrameModel, ``"iers"`` -> IersFrameModel."""
    if frames not in FRAME_MODEL_NAMES:
        raise ValueError(f"frames must be one of {FRAME_MODEL_NAMES}, got {frames!r}")
    if epoch_utc is not None:
        kwargs["epoch_utc"] = epoch_utc
    return FRAME_MODEL_CLASSES[frames](**kwargs)


def frame_model_name(model: Any) -> str:
    """``"paper"`` or ``"iers"`` for a frame model instance (its ``name``)."""
    if not isinstance(model, Frames):
        raise ValueError(f"not a frame model: {type(model).__name__}")
    return model.name
