"""Angles as real telescopes report them: topocentric az/el and astrometric RA/Dec, with analytic Jacobians.

Two measurement models with the interface of :class:`hpgm_ros.sensors.measurements.AzElModel`
(``predict``, ``jacobian``, ``residual``, ``R``, ``site_eci``, ``los_eci``, ``eci_from_range_*``),
so the filters, the gate and the CRLB can take either. They work with both frame models
(:class:`~hpgm_ros.astro.frames.FrameModel`, ``frames: paper``, and
:class:`~hpgm_ros.astro.iers_frames.IersFrameModel`, ``frames: iers``); states are geocentric
inertial (GCRS axes for ``iers``), km and km/s, ``t_s`` the model's seconds (SI seconds for
``iers``).

:class:`TopocentricAzElModel` (``kind = "azel"``)
    Azimuth from North toward East, elevation above the WGS-84 horizon, of the **geometric**
    direction from the site at t to the object at t (``light_time=False``, default) or at t - tau
    (``light_time=True``). **Refraction is removed** (not modelled): a mount's refracted reading
    must be corrected before use. No aberration: the apparent direction of a real telescope differs
    by the annual (up to 20.5 arcsec) and diurnal (up to 0.32 arcsec) aberration, and by up to
    ~0.7 arcsec of light-time at the Moon's distance when ``light_time=False``.

:class:`AstrometricRaDecModel` (``kind = "radec"``)
    Right ascension and declination on ICRF (GCRS) axes of the **astrometric** direction, as a
    plate reduced against a star catalogue (Gaia) gives it: the direction from the site at t to
    the object at t - tau, light-time corrected, in the barycentric frame (``astrometric=True``,
    default, needs the Earth's barycentric velocity V_E from the frame model)::

        p = r_obj,BCRS(t - tau) - r_site,BCRS(t) = (r - s) - tau (v + V_E),   |p| = c tau

    (light deflection, < 2 mas away from the Sun, is neglected). ``astrometric=False`` drops V_E
    (the light-time direction in the geocentric frame; this is what the paper frames offer, whose
    Earth does not orbit). The V_E term is ~V_E/c = 20 arcsec: it matters.

Light time
----------
The object's state is propagated back linearly, ``r(t - tau) ~ r - tau v``; with that model the
light-time equation ``|p0 - tau w| = c tau`` (``p0 = r - s``, ``w = v (+ V_E)``) is a quadratic,
solved in closed form (no iteration): ``tau = |p0|^2 / (p0.w + sqrt((p0.w)^2 + (c^2 - w^2)|p0|^2))``.
The neglected term is ``a tau^2 / 2`` of the object's acceleration ``a``: for ``|a| <= 6e-4 km/s^2``
(lunar gravity 2,800 km from the Moon's centre) and ``tau <= 1.5 s`` it is <= 0.7 m, i.e. < 0.001
arcsec at 100,000 km and beyond; in LEO (``|a| ~ 1e-2 km/s^2``, ``tau < 0.02 s``) < 2 mm. The
Earth's barycentric acceleration (6e-6 km/s^2) adds < 1e-5 km.

Jacobians (analytic)
--------------------
With ``p̂ = p/|p|``, the light-time solution gives ``dp/dr = A = I - w p̂^T / (c + p̂.w)`` and
``dp/dv = -tau A``; with ``G`` = d(angles)/dp (the az/el or RA/Dec gradient),
``H = [G A, -tau G A]`` (2, 6). Without light time ``H = [G, 0]``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import (
    COLLEGE_STATION,
    Site,
    as_states,
    as_times,
    broadcast_states,
)
from hpgm_ros.astro.iers_frames import IersFrameModel
from hpgm_ros.astro.protocols import Frames
from hpgm_ros.sensors.measurements import AzElModel, azel_and_gradient, azel_from_enu, enu_from_azel

__all__ = [
    "SPEED_OF_LIGHT_KM_S",
    "ANGLE_MODEL_NAMES",
    "radec_from_vector",
    "vector_from_radec",
    "radec_and_gradient",
    "light_time_solution",
    "TopocentricAzElModel",
    "AstrometricRaDecModel",
    "make_angles_model",
    "AZEL_MODELS",
]

#: Speed of light, km/s (exact).
SPEED_OF_LIGHT_KM_S = 299792.458
#: Values of the ``angles`` parameter.
ANGLE_MODEL_NAMES = ("azel", "radec")
_TWO_PI = 2.0 * math.pi

AnyFrameModel = Frames  # the former Union[FrameModel, IersFrameModel]: any frame model


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------
_XYZ_AS_ENU = [1, 0, 2]  # RA/Dec of (x, y, z) are the az/el of (E, N, U) = (y, x, z)


def radec_from_vector(p: Any) -> np.ndarray:
    """RA in [0, 2 pi) and Dec in [-pi/2, pi/2] (rad) of vectors (..., 3) -> (..., 2)."""
    return azel_from_enu(np.asarray(p, dtype=float)[..., _XYZ_AS_ENU])


def vector_from_radec(z: Any) -> np.ndarray:
    """Unit vectors of ``[ra, dec]`` pairs (rad), (2,) or (N, 2) -> (3,) or (N, 3)."""
    return enu_from_azel(z)[..., _XYZ_AS_ENU]


def radec_and_gradient(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RA/Dec (..., 2) and d(ra, dec)/dp (..., 2, 3) of vectors (..., 3).

    ``d ra = (x dy - y dx) / s^2``, ``d dec = (s^2 dz - z (x dx + y dy)) / (rho^2 s)`` with
    ``s = sqrt(x^2 + y^2)`` (floored at 1e-12 rho at the celestial poles, where RA is undefined):
    the az/el formulas of :func:`~hpgm_ros.sensors.measurements.azel_and_gradient` with
    (E, N, U) = (y, x, z).
    """
    angles, grad = azel_and_gradient(np.asarray(p, dtype=float)[..., _XYZ_AS_ENU])
    return angles, grad[..., _XYZ_AS_ENU]


def _light_time(rel: np.ndarray, w: np.ndarray, c_km_s: float):
    """tau (…), p (…, 3) of ``|rel - tau w| = c tau`` (closed form, module docstring)."""
    rr = np.einsum("...i,...i->...", rel, rel)
    b = np.einsum("...i,...i->...", rel, w)
    a = c_km_s * c_km_s - np.einsum("...i,...i->...", w, w)
    if np.any(a <= 0.0):
        raise ValueError("retardation velocity must be below the speed of light")
    tau = rr / (b + np.sqrt(b * b + a * rr))
    return tau, rel - tau[..., None] * w


def _rank_one_row(p: np.ndarray, w: np.ndarray, c_km_s: float) -> np.ndarray:
    """``k = p̂ / (c + p̂.w)`` (…, 3), so that ``A = dp/d rel = I - w k^T``."""
    unit = p / np.linalg.norm(p, axis=-1, keepdims=True)
    return unit / (c_km_s + np.einsum("...i,...i->...", unit, w))[..., None]


def light_time_solution(rel_km: np.ndarray, w_km_s: np.ndarray, c_km_s: float = SPEED_OF_LIGHT_KM_S):
    """Solve ``|rel - tau w| = c tau`` in closed form (module docstring).

    Parameters
    ----------
    rel_km : (..., 3) object minus site at the reception time t, km
    w_km_s : (..., 3) velocity of the retardation (object velocity, plus V_E when astrometric), km/s

    Returns
    -------
    (tau_s (...,), p_km (..., 3), A (..., 3, 3)): light time, retarded line-of-sight vector
    ``p = rel - tau w`` and ``A = dp/d rel = I - w p̂^T / (c + p̂.w)``.
    """
    rel = np.asarray(rel_km, dtype=float)
    w = np.broadcast_to(np.asarray(w_km_s, dtype=float), rel.shape)
    tau, p = _light_time(rel, w, c_km_s)
    k = _rank_one_row(p, w, c_km_s)
    return tau, p, np.eye(3) - w[..., :, None] * k[..., None, :]


def _site_state(model: Frames, site: Site, t: np.ndarray) -> np.ndarray:
    return model.site_state_eci(site, t)


def _to_enu(model: Frames, site: Site, t: np.ndarray) -> np.ndarray:
    return model.eci_to_enu_matrix(site, t)


# --------------------------------------------------------------------------------------------
# Common machinery
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _AnglesModelBase:
    """Shared parameters and machinery of the two angle models (the subclasses document them)."""

    site: Site = COLLEGE_STATION
    model: AnyFrameModel = field(default_factory=IersFrameModel)
    sigma_rad: float = 1.5 * ARCSEC_RAD
    light_time: bool = False

    kind = ""

    if TYPE_CHECKING:  # each subclass defines it
        def los_eci(self, z: Any, t_s: Any) -> np.ndarray: ...

    def __post_init__(self) -> None:
        cls = type(self).__name__
        if not isinstance(self.site, Site):
            raise ValueError(f"{cls}.site must be a Site")
        if not isinstance(self.model, Frames):
            raise ValueError(f"{cls}.model must be a frame model (FrameModel, IersFrameModel: astro.protocols.Frames)")
        if not (isinstance(self.sigma_rad, (int, float)) and math.isfinite(self.sigma_rad) and self.sigma_rad > 0.0):
            raise ValueError(f"{cls}.sigma_rad must be a positive finite angle (rad), got {self.sigma_rad}")
        object.__setattr__(self, "sigma_rad", float(self.sigma_rad))
        object.__setattr__(self, "light_time", bool(self.light_time))

    @property
    def R(self) -> np.ndarray:
        """Measurement noise covariance ``diag(sigma^2, sigma^2)``, rad^2, (2, 2)."""
        return np.eye(2) * self.sigma_rad**2

    def for_site(self, site: Site | None):
        """The same model observed from ``site`` (``self`` when None or the own site), as
        :meth:`hpgm_ros.sensors.measurements.AzElModel.for_site`."""
        if site is None or site == self.site:
            return self
        return replace(self, site=site)

    def for_measurement(self, meas):
        """:meth:`for_site` of ``meas.site`` (an :class:`AnglesMeasurement`; None = own site)."""
        return self.for_site(getattr(meas, "site", None))

    def site_state(self, t_s: Any) -> np.ndarray:
        """Site state in the inertial frame (GCRS for ``iers``), km and km/s: (6,) or (N, 6)."""
        return _site_state(self.model, self.site, as_times(t_s))

    def site_eci(self, t_s: Any) -> np.ndarray:
        """Site position in the inertial frame (GCRS for ``iers``), km: (3,) or (N, 3)."""
        return self.site_state(t_s)[..., :3]

    #: ``z - z_pred`` with the first angle (az or RA) wrapped to (-pi, pi]; broadcasts, (..., 2).
    #: The same function as ``AzElModel.residual`` (it does not use the model).
    residual = AzElModel.residual

    # ----- subclass hooks
    def _retardation_velocity_offset(self, t: np.ndarray) -> np.ndarray | None:
        """Velocity added to the object's in the light-time equation (V_E when astrometric)."""
        return None

    def _angles(self, p: np.ndarray, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _angles_and_gradient(self, p: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _los_vectors(self, states_eci: Any, t_s: Any):
        """(p (…, 3), tau (…) or None, w (…, 3) or None, t): the modelled line-of-sight vectors."""
        x, t = as_states(states_eci, name="states_eci"), as_times(t_s)
        if t.ndim != 0:
            x, t = broadcast_states(x, t)
        rel = x[..., :3] - self.site_state(t)[..., :3]
        if not self.light_time:
            return rel, None, None, t
        offset = self._retardation_velocity_offset(t)
        w = x[..., 3:] if offset is None else x[..., 3:] + offset
        tau, p = _light_time(rel, w, SPEED_OF_LIGHT_KM_S)
        return p, tau, w, t

    def retardation_velocity_km_s(self, t_s: Any) -> np.ndarray:
        """The known velocity added to the object's in the light-time equation, km/s, (3,) or (N, 3).

        V_E (the Earth's barycentric velocity) for astrometric RA/Dec, zeros otherwise. With light
        time on, the object at t lies at ``s + p + (|p|/c) (v + this)``: the line-of-sight
        proposal's line should be sheared by ``(rho/c) * this`` (docs/REALSKY.md).
        """
        t = as_times(t_s)
        offset = self._retardation_velocity_offset(t) if self.light_time else None
        return np.zeros(t.shape + (3,)) if offset is None else np.asarray(offset, dtype=float)

    def light_time_s(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """Light time tau (s) of the modelled direction; zeros when ``light_time`` is off."""
        p, tau, _, _ = self._los_vectors(states_eci, t_s)
        return np.zeros(p.shape[:-1]) if tau is None else tau

    def predict(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """Noise-free angles (rad) of inertial states (km, km/s): (2,) or (N, 2).

        Parameters
        ----------
        states_eci : (6,) or (N, 6) array
            Geocentric inertial states (GCRS axes for ``iers``); the velocity matters only with
            light time.
        t_s : float or (N,) array
            Seconds from the frame model's epoch (SI seconds for ``iers``).
        """
        p, _, _, t = self._los_vectors(states_eci, t_s)
        return self._angles(p, t)

    def jacobian(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """Analytic d(angles)/d(state), rad/km and rad/(km/s): (2, 6) or (N, 2, 6) (module docstring)."""
        p, tau, w, t = self._los_vectors(states_eci, t_s)
        _, g = self._angles_and_gradient(p, t)
        jac = np.zeros(p.shape[:-1] + (2, 6))
        if tau is None:
            jac[..., :3] = g
        else:
            # G A = G - (G w) k^T with A = I - w k^T (rank one: no batched 3x3 products).
            k = _rank_one_row(p, w, SPEED_OF_LIGHT_KM_S)
            ga = g - np.einsum("...ij,...j->...i", g, w)[..., :, None] * k[..., None, :]
            jac[..., :3] = ga
            jac[..., 3:] = -tau[..., None, None] * ga
        return jac

    def _retarded_to_current(self, p: np.ndarray, t: np.ndarray, velocity_km_s: Any) -> np.ndarray:
        """Object positions at t from retarded LOS vectors p: ``s + p + (|p|/c) (v + offset)``."""
        site = self.site_eci(t)
        if not self.light_time:
            return site + p
        w = np.zeros(3) if velocity_km_s is None else np.asarray(velocity_km_s, dtype=float)
        offset = self._retardation_velocity_offset(t)
        if offset is not None:
            w = w + offset
        tau = np.linalg.norm(p, axis=-1, keepdims=True) / SPEED_OF_LIGHT_KM_S
        return site + p + tau * w

    def _from_range(self, range_km: Any, z: Any, t_s: Any, velocity_km_s: Any) -> np.ndarray:
        rho = np.asarray(range_km, dtype=float)
        if rho.ndim > 1 or not np.all(np.isfinite(rho)) or np.any(rho <= 0.0):
            raise ValueError("range_km must be positive finite kilometres, scalar or (N,)")
        t = as_times(t_s)
        los = self.los_eci(z, t)
        lead = np.broadcast_shapes(los.shape[:-1], rho.shape, t.shape)
        p = np.broadcast_to(rho[..., None] * los, lead + (3,))
        return self._retarded_to_current(p, np.broadcast_to(t, lead), velocity_km_s)

    def eci_from_range_angles(self, range_km: Any, z: Any, t_s: Any, velocity_km_s: Any = None) -> np.ndarray:
        """Inertial positions (km) of objects seen at angles ``z`` at light-time range ``range_km``.

        Without light time: ``site + rho * los``. With light time the measured direction is the
        retarded one; the object at t is at ``site + rho los + (rho/c) (v + V_E)``, exact in the
        linear light-time model for an object of velocity ``velocity_km_s`` ((3,) or (N, 3),
        default 0: then the error is ``(rho/c) |v|``, ~1.3 km at the Moon for 1 km/s).
        ``predict(state) == z`` for the returned position with that velocity.
        """
        return self._from_range(range_km, z, t_s, velocity_km_s)


# --------------------------------------------------------------------------------------------
# Az/el
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TopocentricAzElModel(_AnglesModelBase):
    """Topocentric geometric azimuth/elevation, refraction removed (module docstring).

    Parameters
    ----------
    site : Site
        WGS-84 observer (default College Station, TX).
    model : FrameModel or IersFrameModel
        Frames (default: the real sky at the authors' epoch).
    sigma_rad : float
        One-sigma noise per angle, rad (default 1.5 arcsec).
    light_time : bool
        False (default): the direction to the object at t; True: at t - tau (no aberration).
    """

    kind = "azel"

    def _enu(self, p: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rot = _to_enu(self.model, self.site, t)
        if rot.ndim == 2:  # one epoch for every state (the filter's case): one BLAS product
            return p @ rot.T, rot
        return np.einsum("...ij,...j->...i", rot, p), rot

    def _angles(self, p: np.ndarray, t: np.ndarray) -> np.ndarray:
        return azel_from_enu(self._enu(p, t)[0])

    def _angles_and_gradient(self, p: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        enu, rot = self._enu(p, t)
        angles, g = azel_and_gradient(enu)
        if rot.ndim == 2:
            return angles, (g.reshape(-1, 3) @ rot).reshape(g.shape)
        return angles, g @ rot

    def los_eci(self, z: Any, t_s: Any) -> np.ndarray:
        """Unit inertial line-of-sight vectors of measured ``[az, el]``: (3,) or (N, 3)."""
        u, t = broadcast_states(enu_from_azel(z), as_times(t_s))
        rot = _to_enu(self.model, self.site, t)
        return np.einsum("...ji,...j->...i", rot, u)

    def line_of_sight_args(self, z: Any, sigma_rad: Any, t_s: float) -> tuple:
        """Arguments of ``filters.los.LineOfSight.from_measurement`` for a measured ``[az, el]``:
        ``(az, el, sigma_az, sigma_el, site_eci (3,), eci_to_enu (3, 3))``."""
        zz, sig = np.asarray(z, dtype=float), np.broadcast_to(np.asarray(sigma_rad, dtype=float), (2,))
        t = float(t_s)
        return (float(zz[0]), float(zz[1]), float(sig[0]), float(sig[1]), self.site_eci(t),
                _to_enu(self.model, self.site, np.asarray(t)))

    def eci_from_range_azel(self, range_km: Any, z: Any, t_s: Any, velocity_km_s: Any = None) -> np.ndarray:
        """Positions at ``range_km`` along the lines of sight of ``z = [az, el]`` (see
        :meth:`eci_from_range_angles`); same signature as ``AzElModel.eci_from_range_azel``."""
        return self._from_range(range_km, z, t_s, velocity_km_s)


# --------------------------------------------------------------------------------------------
# RA/Dec
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AstrometricRaDecModel(_AnglesModelBase):
    """Astrometric topocentric right ascension/declination, ICRF (GCRS) axes (module docstring).

    Parameters
    ----------
    site, model, sigma_rad : as :class:`TopocentricAzElModel`
    light_time : bool
        True (default): light-time corrected direction.
    astrometric : bool
        True (default, needs an :class:`IersFrameModel`): barycentric light-time direction
        (catalogue-reduced astrometry); False: geocentric-frame light-time direction.
    """

    light_time: bool = True
    astrometric: bool = True

    kind = "radec"

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "astrometric", bool(self.astrometric))
        if self.astrometric and not self.model.has_barycentric_motion:
            raise ValueError("astrometric RA/Dec needs the Earth's barycentric motion: use an IersFrameModel "
                             "(frames: iers), or astrometric=False with the paper frames")
        if self.astrometric and not self.light_time:
            raise ValueError("astrometric=True is a light-time correction: it needs light_time=True")

    def _retardation_velocity_offset(self, t: np.ndarray) -> np.ndarray | None:
        if not self.astrometric:
            return None
        return self.model.earth_velocity_bcrs(t)

    def _angles(self, p: np.ndarray, t: np.ndarray) -> np.ndarray:
        return radec_from_vector(p)

    def _angles_and_gradient(self, p: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return radec_and_gradient(p)

    def los_eci(self, z: Any, t_s: Any) -> np.ndarray:
        """Unit vectors of measured ``[ra, dec]`` on GCRS axes, (3,) or (N, 3) (the retarded direction)."""
        u, _ = broadcast_states(vector_from_radec(z), as_times(t_s))
        return np.array(u)

    def line_of_sight_args(self, z: Any, sigma_rad: Any, t_s: float) -> tuple:
        """Arguments of ``filters.los.LineOfSight.from_measurement`` for a measured ``[ra, dec]``.

        ``(pi/2 - ra', dec', sigma_ra, sigma_dec, site_eci (3,), I3)``: with the identity as the
        "ENU" rotation, the az/el basis of ``(pi/2 - ra', dec')`` is ``(u', -e_ra, e_dec)`` on GCRS
        axes and its cross-track noise scale ``cos(dec) sigma_ra``. ``u'`` is the measured
        direction ``u`` plus the known retardation, ``u + V_E/c`` normalised (astrometric; ``u``
        otherwise): objects at rest in the geocentric frame seen at ``z`` lie exactly on that
        line (``s + rho (u + V_E/c)``); a moving one is off it by ``(rho/c) v`` (~0.7 arcsec per
        km/s), which the exact likelihood in the filter's weights accounts for.
        """
        zz, sig = np.asarray(z, dtype=float), np.broadcast_to(np.asarray(sigma_rad, dtype=float), (2,))
        t = float(t_s)
        u = vector_from_radec(zz) + self.retardation_velocity_km_s(t) / SPEED_OF_LIGHT_KM_S
        ra, dec = radec_from_vector(u)
        return (math.pi / 2 - float(ra), float(dec), float(sig[0]), float(sig[1]), self.site_eci(t), np.eye(3))

    def eci_from_range_radec(self, range_km: Any, z: Any, t_s: Any, velocity_km_s: Any = None) -> np.ndarray:
        """Positions seen at ``z = [ra, dec]`` at light-time range ``range_km`` (:meth:`eci_from_range_angles`)."""
        return self._from_range(range_km, z, t_s, velocity_km_s)

    #: The name the filters call (``hpgm`` uses ``sensor.eci_from_range_azel``): same meaning, RA/Dec angles.
    eci_from_range_azel = eci_from_range_radec


#: The az/el model of each frame model (by its ``name``): the paper's :class:`AzElModel` in the
#: paper frames (bit-identical to the paper runs), :class:`TopocentricAzElModel` otherwise.
AZEL_MODELS: dict[str, type] = {"paper": AzElModel, "iers": TopocentricAzElModel}


def make_angles_model(angles: str, site: Site = COLLEGE_STATION, model: AnyFrameModel | None = None,
                      sigma_rad: float = 1.5 * ARCSEC_RAD, **kwargs: Any):
    """The measurement model named by the ``angles`` parameter (``azel`` | ``radec``).

    ``azel`` with the paper frames is today's :class:`~hpgm_ros.sensors.measurements.AzElModel`;
    with ``iers`` frames a :class:`TopocentricAzElModel`. ``radec`` is an
    :class:`AstrometricRaDecModel` (astrometric with ``iers``; geocentric light time with ``paper``).
    """
    if angles not in ANGLE_MODEL_NAMES:
        raise ValueError(f"angles must be one of {ANGLE_MODEL_NAMES}, got {angles!r}")
    model = model if model is not None else IersFrameModel()
    if angles == "azel":
        cls = AZEL_MODELS.get(model.name, TopocentricAzElModel) if not kwargs else TopocentricAzElModel
        return cls(site=site, model=model, sigma_rad=sigma_rad, **kwargs)
    kwargs.setdefault("astrometric", model.has_barycentric_motion)
    return AstrometricRaDecModel(site=site, model=model, sigma_rad=sigma_rad, **kwargs)
