"""Reference frames: synodic (CR3BP) <-> Earth-centred inertial <-> Earth-fixed <-> topocentric.

Frames (``docs/REFERENCES.md``, "Observer, epoch and frames"; paper section 2):

* **synodic** -- barycentric, rotating with the Earth-Moon line, nondimensional (``_nd``);
  Earth at (-mu, 0, 0), Moon at (1 - mu, 0, 0), angular velocity (0, 0, 1).
* **ECI** -- Earth-centred inertial, km and km/s (``_eci``); the filter frame.  Its z axis is
  Earth's rotation axis and its x axis the one the GMST angle is measured from.  No
  precession/nutation/polar motion is modelled: the truth and the filter share this model, so
  it is self-consistent, not an IERS realisation.
* **ECEF** -- Earth-fixed, rotating about the ECI z axis by the GMST angle.
* **ENU** -- right-handed topocentric East-North-Up axes at a :class:`Site` (geodetic WGS-84).

The synodic -> ECI map (authors' model, generalised by two optional angles) is, with
``theta(t) = t_s / T + initial_phase_rad`` (T = ``constants.time_s``)::

    r_eci = L * R(t) (r_syn + mu e_x)
    v_eci = V * R(t) (v_syn + e_z x (r_syn + mu e_x))        (velocity transport)
    R(t)  = R_node * Rz(theta(t)),   R_node = Rz(Omega) Rx(i) Rz(-Omega)

``R_node`` tilts the synodic (Moon orbit) plane to the equator by ``i = moon_plane_tilt_rad``
about the node line at right ascension ``Omega = moon_node_ra_rad``; with ``i = 0`` (the
default and the authors' model) it is the identity whatever ``Omega``.

Earth rotation: ``gmst(t) = GMST(epoch) + omega_E * t_s`` with GMST(epoch) from the IAU 1982
formula evaluated at the UTC Julian date, taking UT1 = UTC (|UT1 - UTC| < 0.9 s, i.e. up to
about 13 arcsec of Earth rotation; truth and filter share the same convention).

Shapes: states ``(6,)`` or ``(N, 6)``; times ``t_s`` scalar or ``(N,)``; they broadcast against
each other (a single state at M times gives ``(M, 6)``).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from typing import Any

import numpy as np

from hpgm_ros.astro.constants import EARTH_MOON, SystemConstants
from hpgm_ros.astro.protocols import Frames
from hpgm_ros.fileio import safe_text

__all__ = [
    "Site",
    "COLLEGE_STATION",
    "AUTHORS_EPOCH_UTC",
    "J2000_UTC",
    "FrameModel",
    "julian_centuries_j2000",
    "gmst_iau1982_rad",
    "gmst_rad",
    "synodic_to_eci_rotation",
    "synodic_to_eci_jacobian",
    "synodic_to_eci",
    "eci_to_synodic",
    "eci_to_ecef_rotation",
    "eci_to_ecef",
    "ecef_to_eci",
    "geodetic_to_ecef_km",
    "site_ecef_km",
    "enu_matrix",
    "eci_to_enu_matrix",
    "site_state_eci",
    "moon_position_eci",
    "sun_direction_eci",
    "as_times",
    "as_states",
    "broadcast_states",
    "apply_matrix",
    "apply_matrix_t",
]

#: Authors' epoch for t_s = 0 (docs/REFERENCES.md, "Observer, epoch and frames").
AUTHORS_EPOCH_UTC = datetime(2024, 5, 3, 2, 41, 15, tzinfo=timezone.utc)
#: The J2000.0 instant, taken on the UTC/UT1 time scale (JD 2451545.0).
J2000_UTC = datetime(2000, 1, 1, 12, 0, 0, tzinfo=timezone.utc)

_SECONDS_PER_DAY = 86400.0


# --------------------------------------------------------------------------------------------
# Observer
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Site:
    """A ground observer on the WGS-84 ellipsoid.

    Parameters
    ----------
    lat_deg : float
        Geodetic latitude, deg, in [-90, 90].
    lon_deg : float
        Longitude, deg east, in [-180, 360).
    h_m : float
        Height above the ellipsoid, m, in [-11000, 100000].
    """

    lat_deg: float
    lon_deg: float
    h_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "h_m"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value):
                raise ValueError(f"Site.{name} must be a finite number, got {safe_text(value)}")
            object.__setattr__(self, name, float(value))
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"Site.lat_deg must be in [-90, 90] deg, got {self.lat_deg}")
        if not -180.0 <= self.lon_deg < 360.0:
            raise ValueError(f"Site.lon_deg must be in [-180, 360) deg, got {self.lon_deg}")
        if not -11000.0 <= self.h_m <= 100000.0:
            raise ValueError(f"Site.h_m must be in [-11000, 100000] m, got {self.h_m}")

    def as_dict(self) -> dict[str, float]:
        """The site as a JSON-ready dict (deg, deg, m)."""
        return {"lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "h_m": self.h_m}


#: College Station, TX (authors' code): 30.618963 N, 96.339214 W, 103.8 m.
COLLEGE_STATION = Site(30.618963, -96.339214, 103.8)


# --------------------------------------------------------------------------------------------
# Frame model
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrameModel:
    """Epoch and orientation parameters of the synodic -> ECI -> ECEF chain.

    Parameters
    ----------
    epoch_utc : datetime
        Timezone-aware instant of t_s = 0 (stored converted to UTC).  Default: the authors'
        2024-05-03 02:41:15 UTC.
    moon_plane_tilt_rad : float
        Inclination of the synodic x-y plane to the equator, rad, in [0, pi]; 0 = authors.
    initial_phase_rad : float
        Rotation angle of the synodic frame at t_s = 0, rad; 0 = authors.
    constants : SystemConstants
        Unit system and Earth data (default :data:`EARTH_MOON`).
    moon_node_ra_rad : float
        Right ascension of the node line about which the tilt is applied, rad.
    """

    epoch_utc: datetime = AUTHORS_EPOCH_UTC
    moon_plane_tilt_rad: float = 0.0
    initial_phase_rad: float = 0.0
    constants: SystemConstants = field(default=EARTH_MOON)
    moon_node_ra_rad: float = 0.0

    #: The ``frames`` parameter value of this model (:class:`hpgm_ros.astro.protocols.Frames`).
    name = "paper"
    #: The Moon is the CR3BP primary on a circular orbit: the CR3BP is exact in the synodic frame.
    circular_moon = True
    #: No barycentric motion of the Earth (astrometric RA/Dec needs the ``iers`` model).
    has_barycentric_motion = False
    #: The inertial frame of the states: the GMST-only ECI of the paper (module docstring).
    inertial_frame = "ECI"

    def __post_init__(self) -> None:
        if not isinstance(self.epoch_utc, datetime):
            raise ValueError(f"FrameModel.epoch_utc must be a datetime, got {type(self.epoch_utc).__name__}")
        if self.epoch_utc.tzinfo is None or self.epoch_utc.utcoffset() is None:
            raise ValueError("FrameModel.epoch_utc must be timezone-aware (e.g. tzinfo=timezone.utc)")
        object.__setattr__(self, "epoch_utc", self.epoch_utc.astimezone(timezone.utc))
        for name in ("moon_plane_tilt_rad", "initial_phase_rad", "moon_node_ra_rad"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value):
                raise ValueError(f"FrameModel.{name} must be a finite number (rad), got {value!r}")
            object.__setattr__(self, name, float(value))
        if not 0.0 <= self.moon_plane_tilt_rad <= math.pi:
            raise ValueError(f"FrameModel.moon_plane_tilt_rad must be in [0, pi], got {self.moon_plane_tilt_rad}")
        if not isinstance(self.constants, SystemConstants):
            raise ValueError("FrameModel.constants must be a SystemConstants")

    @property
    def gmst_epoch_rad(self) -> float:
        """GMST at the epoch, rad in [0, 2 pi) (IAU 1982, UT1 = UTC)."""
        return float(gmst_iau1982_rad(julian_centuries_j2000(self.epoch_utc)))

    @property
    def node_matrix(self) -> np.ndarray:
        """``R_node = Rz(Omega) Rx(i) Rz(-Omega)``, (3, 3): tilts the synodic plane to the equator."""
        return _rot_z(self.moon_node_ra_rad) @ _rot_x(self.moon_plane_tilt_rad) @ _rot_z(-self.moon_node_ra_rad)

    def as_dict(self) -> dict[str, Any]:
        """Every parameter as JSON-ready values (epoch as an ISO-8601 UTC string)."""
        return {
            "epoch_utc": self.epoch_utc.isoformat(),
            "moon_plane_tilt_rad": self.moon_plane_tilt_rad,
            "initial_phase_rad": self.initial_phase_rad,
            "moon_node_ra_rad": self.moon_node_ra_rad,
            "gmst_epoch_rad": self.gmst_epoch_rad,
            "gmst_model": "IAU 1982, UT1 = UTC",
            "constants": asdict(self.constants),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "FrameModel":
        """Inverse of :meth:`as_dict` (derived entries such as ``gmst_epoch_rad`` are ignored)."""
        try:
            epoch = datetime.fromisoformat(str(data["epoch_utc"]))
        except (KeyError, ValueError) as exc:
            raise ValueError(f"FrameModel.from_dict needs an ISO 'epoch_utc': {exc}") from None
        constants = SystemConstants(**data["constants"]) if "constants" in data else EARTH_MOON
        return cls(
            epoch_utc=epoch,
            moon_plane_tilt_rad=float(data.get("moon_plane_tilt_rad", 0.0)),
            initial_phase_rad=float(data.get("initial_phase_rad", 0.0)),
            constants=constants,
            moon_node_ra_rad=float(data.get("moon_node_ra_rad", 0.0)),
        )

    # ----- the Frames protocol (:mod:`hpgm_ros.astro.protocols`); the module functions call these
    def synodic_to_eci(self, states_nd: Any, t_s: Any) -> np.ndarray:
        """:func:`synodic_to_eci` in this model: ``r = L R (r_syn + mu e_x)``, ``v = V R (v_syn + e_z x (r_syn + mu e_x))``."""
        x, t = broadcast_states(as_states(states_nd, name="states_nd"), as_times(t_s))
        c = self.constants
        rot = synodic_to_eci_rotation(t, self)
        r_e = x[..., :3] + np.array([c.mu, 0.0, 0.0])  # Earth-centred, rotating axes
        v_rot = x[..., 3:] + np.stack([-r_e[..., 1], r_e[..., 0], np.zeros_like(r_e[..., 0])], -1)
        return np.concatenate([c.length_km * apply_matrix(rot, r_e), c.velocity_km_s * apply_matrix(rot, v_rot)], -1)

    def eci_to_synodic(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """:func:`eci_to_synodic` in this model (the inverse of :meth:`synodic_to_eci`)."""
        x, t = broadcast_states(as_states(states_eci, name="states_eci"), as_times(t_s))
        c = self.constants
        rot = synodic_to_eci_rotation(t, self)
        r_e = apply_matrix_t(rot, x[..., :3]) / c.length_km
        v_in = apply_matrix_t(rot, x[..., 3:]) / c.velocity_km_s
        v_syn = v_in - np.stack([-r_e[..., 1], r_e[..., 0], np.zeros_like(r_e[..., 0])], -1)
        return np.concatenate([r_e - np.array([c.mu, 0.0, 0.0]), v_syn], -1)

    def eci_to_enu_matrix(self, site: Site, t_s: Any) -> np.ndarray:
        """Rotation from ECI axes to the site's ENU axes, (3, 3) or (N, 3, 3)."""
        return np.einsum("ij,...jk->...ik", enu_matrix(site), eci_to_ecef_rotation(t_s, self))

    def site_state_eci(self, site: Site, t_s: Any) -> np.ndarray:
        """Inertial state of the (Earth-fixed) site, km and km/s: (6,) or (N, 6) per ``t_s``."""
        t = as_times(t_s)
        fixed = np.concatenate([site_ecef_km(site, self.constants), np.zeros(3)])
        return ecef_to_eci(np.broadcast_to(fixed, t.shape + (6,)), t, self)

    def eci_to_earth_fixed(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """:func:`eci_to_ecef` in this model (km, km/s; Earth-fixed velocity)."""
        return eci_to_ecef(states_eci, t_s, self)

    def site_fixed_km(self, site: Site) -> np.ndarray:
        """ECEF position of ``site``, km, (3,)."""
        return site_ecef_km(site, self.constants)

    def moon_position_eci(self, t_s: Any) -> np.ndarray:
        """The model Moon (the CR3BP primary at (1 - mu, 0, 0)) in ECI, km: (3,) or (N, 3)."""
        t = as_times(t_s)
        moon_nd = np.array([1.0 - self.constants.mu, 0.0, 0.0, 0.0, 0.0, 0.0])
        return self.synodic_to_eci(np.broadcast_to(moon_nd, t.shape + (6,)), t)[..., :3]

    def sun_direction_eci(self, t_s: Any) -> np.ndarray:
        """Unit vector Earth -> Sun in ECI axes (:func:`sun_direction_eci`), (3,) or (N, 3)."""
        n = julian_centuries_j2000(self.epoch_utc, t_s) * 36525.0
        lon_mean = np.radians(280.460 + 0.9856474 * n)
        anomaly = np.radians(357.528 + 0.9856003 * n)
        lam = lon_mean + np.radians(1.915 * np.sin(anomaly) + 0.020 * np.sin(2.0 * anomaly))
        eps = np.radians(23.439 - 4.0e-7 * n)
        return np.stack([np.cos(lam), np.cos(eps) * np.sin(lam), np.sin(eps) * np.sin(lam)], -1)

    def earth_velocity_bcrs(self, t_s: Any) -> np.ndarray:
        """Not known in these frames (``has_barycentric_motion`` is False): raises ValueError."""
        raise ValueError("the paper frames have no barycentric motion of the Earth: use an IersFrameModel "
                         "(frames: iers)")


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------
def _rot_z(theta: Any) -> np.ndarray:
    """Active rotation about z by ``theta`` (rad): (..., 3, 3) for theta of shape (...)."""
    theta = np.asarray(theta, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    zero, one = np.zeros_like(theta), np.ones_like(theta)
    return np.stack(
        [np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1), np.stack([zero, zero, one], -1)], -2
    )


def _rot_x(theta: float) -> np.ndarray:
    """Active rotation about x by ``theta`` (rad), (3, 3)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def as_times(t_s: Any) -> np.ndarray:
    """``t_s`` as a float array of shape () or (N,), validated finite."""
    t = np.asarray(t_s, dtype=float)
    if t.ndim > 1:
        raise ValueError(f"t_s must be a scalar or 1-D array of seconds, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s must be finite")
    return t


def as_states(states: Any, width: int = 6, name: str = "states") -> np.ndarray:
    """``states`` as a float array of shape (width,) or (N, width)."""
    x = np.asarray(states, dtype=float)
    if x.ndim not in (1, 2) or x.shape[-1] != width:
        raise ValueError(f"{name} must have shape ({width},) or (N, {width}), got {x.shape}")
    return x


def broadcast_states(x: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Broadcast (…, k) rows against times (…): returns (x (M, k) or (k,), t matching)."""
    try:
        lead = np.broadcast_shapes(x.shape[:-1], t.shape)
    except ValueError:
        raise ValueError(
            f"states with {x.shape[:-1] or 'one'} rows and t_s of shape {t.shape} do not broadcast "
            "(give one time, or one time per state)"
        ) from None
    return np.broadcast_to(x, lead + x.shape[-1:]), np.broadcast_to(t, lead)


def apply_matrix(mat: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """``mat @ vec`` over leading axes: mat (3, 3) or (N, 3, 3), vec (3,) or (N, 3)."""
    return np.einsum("...ij,...j->...i", mat, vec)


def apply_matrix_t(mat: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """``mat.T @ vec`` over leading axes."""
    return np.einsum("...ji,...j->...i", mat, vec)


# The former private names, kept for code not yet moved to the public ones.
_times, _states, _broadcast = as_times, as_states, broadcast_states
_apply, _apply_t = apply_matrix, apply_matrix_t


# --------------------------------------------------------------------------------------------
# Time: Julian centuries and GMST
# --------------------------------------------------------------------------------------------
def julian_centuries_j2000(when_utc: datetime, t_s: Any = 0.0) -> np.ndarray:
    """Julian centuries of UT (UT1 = UTC) since J2000.0 at ``when_utc + t_s``.

    ``T = (JD - 2451545.0) / 36525`` computed from the day offset to J2000 directly (not from
    the 7-digit JD) to keep float precision; datetime arithmetic ignores leap seconds, which is
    the UTC calendar convention of a Julian date.
    """
    if when_utc.tzinfo is None:
        raise ValueError("when_utc must be timezone-aware")
    days = (when_utc - J2000_UTC).total_seconds() / _SECONDS_PER_DAY
    return (days + as_times(t_s) / _SECONDS_PER_DAY) / 36525.0


def gmst_iau1982_rad(t_ut1_centuries: Any) -> np.ndarray:
    """Greenwich mean sidereal time, IAU 1982 (Aoki et al. 1982; Vallado Eq. 3-47), rad in [0, 2 pi).

    ``GMST[s] = 67310.54841 + (876600 * 3600 + 8640184.812866) T + 0.093104 T^2 - 6.2e-6 T^3``
    with ``T`` Julian UT1 centuries from J2000.0; at T = 0 this is 280.46061837 deg.
    """
    t = np.asarray(t_ut1_centuries, dtype=float)
    seconds = 67310.54841 + (876600.0 * 3600.0 + 8640184.812866) * t + 0.093104 * t**2 - 6.2e-6 * t**3
    return np.mod(seconds * (2.0 * math.pi / _SECONDS_PER_DAY), 2.0 * math.pi)


def gmst_rad(t_s: Any, model: FrameModel) -> np.ndarray:
    """Earth rotation angle used by the frames, rad in [0, 2 pi): GMST(epoch) + omega_E t_s.

    Parameters
    ----------
    t_s : float or (N,) array
        Seconds from ``model.epoch_utc``.
    model : FrameModel

    Returns
    -------
    ndarray, shape of ``t_s``
    """
    t = as_times(t_s)
    return np.mod(model.gmst_epoch_rad + model.constants.earth_rotation_rad_s * t, 2.0 * math.pi)


# --------------------------------------------------------------------------------------------
# Synodic <-> ECI
# --------------------------------------------------------------------------------------------
def synodic_to_eci_rotation(t_s: Any, model: FrameModel) -> np.ndarray:
    """Rotation ``R(t) = R_node Rz(t_s / T + phase)`` from synodic to ECI axes, (3, 3) or (N, 3, 3)."""
    t = as_times(t_s)
    theta = t / model.constants.time_s + model.initial_phase_rad
    return np.einsum("ij,...jk->...ik", model.node_matrix, _rot_z(theta))


def synodic_to_eci_jacobian(t_s: Any, model: FrameModel) -> np.ndarray:
    """d state_eci / d state_nd of the (affine) synodic -> ECI map, (6, 6) or (N, 6, 6).

    ``[[L R, 0], [V R W, V R]]`` with ``W = [e_z]_x`` (the velocity-transport term); use it to
    map covariances and state-transition matrices between the frames.
    """
    c = model.constants
    rot = synodic_to_eci_rotation(t_s, model)
    w = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # e_z x (.)
    jac = np.zeros(rot.shape[:-2] + (6, 6))
    jac[..., :3, :3] = c.length_km * rot
    jac[..., 3:, :3] = c.velocity_km_s * (rot @ w)
    jac[..., 3:, 3:] = c.velocity_km_s * rot
    return jac


def synodic_to_eci(states_nd: Any, t_s: Any, model: Frames) -> np.ndarray:
    """Synodic nondimensional states -> ECI states in km, km/s.

    Parameters
    ----------
    states_nd : (6,) or (N, 6) array
        Barycentric rotating states [x, y, z, vx, vy, vz], nondimensional.
    t_s : float or (N,) array
        Seconds from the epoch.
    model : FrameModel

    Returns
    -------
    ndarray, (6,) or (N, 6)
        ``[r_eci (km), v_eci (km/s)]``: ``r = L R (r_syn + mu e_x)``,
        ``v = V R (v_syn + e_z x (r_syn + mu e_x))``.

    With another frame model (``iers``) the synodic frame is the instantaneous rotating,
    pulsating frame of that model's Moon (:func:`hpgm_ros.astro.rotating_frame.pulsating_to_gcrs`).
    """
    return model.synodic_to_eci(states_nd, t_s)


def eci_to_synodic(states_eci: Any, t_s: Any, model: Frames) -> np.ndarray:
    """ECI states (km, km/s) -> synodic nondimensional states; inverse of :func:`synodic_to_eci`.

    Returns
    -------
    ndarray, (6,) or (N, 6)

    With another frame model (``iers``): the instantaneous pulsating frame of its Moon.
    """
    return model.eci_to_synodic(states_eci, t_s)


# --------------------------------------------------------------------------------------------
# ECI <-> ECEF
# --------------------------------------------------------------------------------------------
def eci_to_ecef_rotation(t_s: Any, model: FrameModel) -> np.ndarray:
    """Rotation from ECI to ECEF axes, ``Rz(-gmst)``: (3, 3) or (N, 3, 3)."""
    return _rot_z(-gmst_rad(t_s, model))


def eci_to_ecef(states_eci: Any, t_s: Any, model: FrameModel) -> np.ndarray:
    """ECI states -> Earth-fixed states (km, km/s); ``v_ecef = C v_eci - w_E x r_ecef``.

    Parameters
    ----------
    states_eci : (6,) or (N, 6) array, km and km/s
    t_s : float or (N,) array, s from the epoch
    model : FrameModel

    Returns
    -------
    ndarray, (6,) or (N, 6)
    """
    x, t = broadcast_states(as_states(states_eci, name="states_eci"), as_times(t_s))
    w = model.constants.earth_rotation_rad_s
    rot = eci_to_ecef_rotation(t, model)
    r = apply_matrix(rot, x[..., :3])
    v = apply_matrix(rot, x[..., 3:]) - w * np.stack([-r[..., 1], r[..., 0], np.zeros_like(r[..., 0])], -1)
    return np.concatenate([r, v], -1)


def ecef_to_eci(states_ecef: Any, t_s: Any, model: FrameModel) -> np.ndarray:
    """Earth-fixed states -> ECI states (km, km/s); inverse of :func:`eci_to_ecef`."""
    x, t = broadcast_states(as_states(states_ecef, name="states_ecef"), as_times(t_s))
    w = model.constants.earth_rotation_rad_s
    rot = eci_to_ecef_rotation(t, model)
    r = x[..., :3]
    v_in_fixed_axes = x[..., 3:] + w * np.stack([-r[..., 1], r[..., 0], np.zeros_like(r[..., 0])], -1)
    return np.concatenate([apply_matrix_t(rot, r), apply_matrix_t(rot, v_in_fixed_axes)], -1)


# --------------------------------------------------------------------------------------------
# Observer geometry
# --------------------------------------------------------------------------------------------
def geodetic_to_ecef_km(
    lat_deg: Any, lon_deg: Any, h_m: Any, constants: SystemConstants = EARTH_MOON
) -> np.ndarray:
    """Geodetic WGS-84 (deg, deg, m) -> ECEF position, km; (3,) or (N, 3).

    ``N = a / sqrt(1 - e^2 sin^2 phi)``; ``[(N + h) cos phi cos lam, (N + h) cos phi sin lam,
    (N (1 - e^2) + h) sin phi]``.
    """
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    h = np.asarray(h_m, dtype=float) / 1000.0
    a, f = constants.earth_radius_km, constants.earth_flattening
    e2 = f * (2.0 - f)
    n = a / np.sqrt(1.0 - e2 * np.sin(lat) ** 2)
    return np.stack(
        [(n + h) * np.cos(lat) * np.cos(lon), (n + h) * np.cos(lat) * np.sin(lon), (n * (1.0 - e2) + h) * np.sin(lat)],
        -1,
    )


def site_ecef_km(site: Site, constants: SystemConstants = EARTH_MOON) -> np.ndarray:
    """ECEF position of ``site``, km, (3,)."""
    return geodetic_to_ecef_km(site.lat_deg, site.lon_deg, site.h_m, constants)


def enu_matrix(site: Site) -> np.ndarray:
    """Rows E, N, U (unit vectors in ECEF) at the site's geodetic latitude/longitude, (3, 3).

    ``enu = enu_matrix(site) @ (r_ecef - r_site_ecef)``; right-handed (E x N = U).
    """
    lat, lon = math.radians(site.lat_deg), math.radians(site.lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


def eci_to_enu_matrix(site: Site, t_s: Any, model: Frames) -> np.ndarray:
    """Rotation from ECI axes to the site's ENU axes, (3, 3) or (N, 3, 3).

    ``model`` may also be another frame model (the ``iers`` one, GCRS axes): its own
    ``eci_to_enu_matrix(site, t_s)`` answers (the same holds for :func:`site_state_eci`,
    :func:`moon_position_eci` and :func:`sun_direction_eci`).
    """
    return model.eci_to_enu_matrix(site, t_s)


def site_state_eci(site: Site, t_s: Any, model: Frames) -> np.ndarray:
    """Inertial state of the (Earth-fixed) site, km and km/s: (6,) or (N, 6) per ``t_s``."""
    return model.site_state_eci(site, t_s)


# --------------------------------------------------------------------------------------------
# Moon and Sun
# --------------------------------------------------------------------------------------------
def moon_position_eci(t_s: Any, model: Frames) -> np.ndarray:
    """ECI position (km) of the model Moon (the CR3BP primary at (1 - mu, 0, 0)), (3,) or (N, 3).

    This is the Moon consistent with the dynamics (circular orbit of radius L in the synodic
    plane), not an ephemeris.  Another frame model (``iers``) answers with its own Moon hook.
    """
    return model.moon_position_eci(t_s)


def sun_direction_eci(t_s: Any, model: Frames) -> np.ndarray:
    """Unit vector Earth -> Sun in ECI axes, (3,) or (N, 3).

    Low-precision formula of the Astronomical Almanac (section C, "Sun"; about 0.01 deg
    accuracy 1950-2050), with ``n = JD - 2451545.0`` (UT used for TT, a < 0.001 deg effect)::

        L = 280.460 + 0.9856474 n          g = 357.528 + 0.9856003 n       (deg)
        lambda = L + 1.915 sin g + 0.020 sin 2g        eps = 23.439 - 4e-7 n
        u = [cos lambda, cos eps sin lambda, sin eps sin lambda]

    The axes are the mean equator and equinox of date, taken as the model's ECI axes (GMST is
    measured from the same equinox).  Another frame model (``iers``) answers with its own Sun hook.
    """
    return model.sun_direction_eci(t_s)
