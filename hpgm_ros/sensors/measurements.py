"""Angles-only measurement model (paper Eq. 2) and the kernels of the Table-1 characteristics.

The characteristics themselves (registry, evaluation, bounds) are in
:mod:`hpgm_ros.sensors.characteristics`.

Convention (docs/REFERENCES.md, "Observer, epoch and frames"): right-handed topocentric
East-North-Up axes at the site; azimuth from North toward East in [0, 2 pi), elevation from
the horizon in [-pi/2, pi/2].  The paper's Eq. 2 (``AZ = atan(y/x)``, ``EL = pi/2 -
acos(z / rho)``) is implemented with ``atan2`` forms that are exact in every quadrant and at the
zenith::

    az = atan2(E, N) mod 2 pi,   el = atan2(U, sqrt(E^2 + N^2))

Measurement noise: zero-mean Gaussian, ``sigma = 1.5 arcsec`` per angle (paper section 2),
``R = diag(sigma^2, sigma^2)``.  Residuals wrap the azimuth to (-pi, pi].
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import (
    COLLEGE_STATION,
    FrameModel,
    Site,
    as_states,
    as_times,
    broadcast_states,
    eci_to_enu_matrix,
    enu_matrix,
    site_state_eci,
)
from hpgm_ros.astro.protocols import Frames

__all__ = [
    "wrap_angle",
    "azel_from_enu",
    "enu_from_azel",
    "azel_and_gradient",
    "AzElModel",
    "angular_rates",
    "pseudo_potential",
]

_TWO_PI = 2.0 * math.pi


def wrap_angle(a: Any) -> np.ndarray:
    """Wrap angles (rad) to (-pi, pi]; any shape.  ``pi - ((pi - a) mod 2 pi)``."""
    return math.pi - np.mod(math.pi - np.asarray(a, dtype=float), _TWO_PI)


def azel_from_enu(enu_km: Any) -> np.ndarray:
    """Azimuth/elevation of topocentric ENU vectors.

    Parameters
    ----------
    enu_km : (3,) or (N, 3) array
        Site -> target vectors in East, North, Up components (any length unit).

    Returns
    -------
    ndarray, (2,) or (N, 2)
        ``[az, el]`` rad: az from North toward East in [0, 2 pi) (0 at the zenith),
        el in [-pi/2, pi/2].
    """
    v = as_states(enu_km, width=3, name="enu_km")
    e, n, u = v[..., 0], v[..., 1], v[..., 2]
    az = np.mod(np.arctan2(e, n), _TWO_PI)
    az = np.where(az >= _TWO_PI, az - _TWO_PI, az)  # mod can round a tiny negative up to 2 pi
    el = np.arctan2(u, np.hypot(e, n))
    return np.stack([az, el], -1)


def enu_from_azel(z: Any) -> np.ndarray:
    """Unit ENU vectors of az/el pairs (rad), (2,) or (N, 2) -> (3,) or (N, 3)."""
    zz = as_states(z, width=2, name="z")
    az, el = zz[..., 0], zz[..., 1]
    ce = np.cos(el)
    return np.stack([ce * np.sin(az), ce * np.cos(az), np.sin(el)], -1)


def azel_and_gradient(enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Az/el (…, 2) and d(az, el)/d(E, N, U) (…, 2, 3) of ENU vectors.

    ``d az = (N dE - E dN) / s^2``, ``d el = (s^2 dU - U (E dE + N dN)) / (rho^2 s)`` with
    ``s = sqrt(E^2 + N^2)``.  At the exact zenith (s = 0) the azimuth is undefined; ``s`` is
    floored at ``1e-12 rho`` so the result stays finite (and huge).
    """
    e, n, u = enu[..., 0], enu[..., 1], enu[..., 2]
    s2 = e * e + n * n
    rho2 = s2 + u * u
    if np.any(rho2 == 0.0):
        raise ValueError("target coincides with the site (zero line-of-sight vector)")
    s = np.maximum(np.sqrt(s2), 1e-12 * np.sqrt(rho2))
    s2 = s * s
    grad = np.zeros(enu.shape[:-1] + (2, 3))
    grad[..., 0, 0] = n / s2
    grad[..., 0, 1] = -e / s2
    grad[..., 1, 0] = -u * e / (rho2 * s)
    grad[..., 1, 1] = -u * n / (rho2 * s)
    grad[..., 1, 2] = s / rho2
    return azel_from_enu(enu), grad


@dataclass(frozen=True)
class AzElModel:
    """Ground-telescope azimuth/elevation measurement of ECI states.

    Parameters
    ----------
    site : Site
        Observer (default College Station, TX).
    model : FrameModel
        Epoch and frames.
    sigma_rad : float
        Noise standard deviation per angle, rad (default 1.5 arcsec).
    """

    site: Site = COLLEGE_STATION
    model: FrameModel = field(default_factory=FrameModel)
    sigma_rad: float = 1.5 * ARCSEC_RAD

    #: The angle pair measured (:class:`hpgm_ros.sensors.protocols.AnglesModel`).
    kind = "azel"

    def __post_init__(self) -> None:
        if not isinstance(self.site, Site):
            raise ValueError("AzElModel.site must be a Site")
        if not isinstance(self.model, FrameModel):
            raise ValueError("AzElModel.model must be a FrameModel")
        if not (math.isfinite(self.sigma_rad) and self.sigma_rad > 0.0):
            raise ValueError(f"AzElModel.sigma_rad must be a positive finite angle (rad), got {self.sigma_rad}")
        object.__setattr__(self, "sigma_rad", float(self.sigma_rad))

    @property
    def R(self) -> np.ndarray:
        """Measurement noise covariance ``diag(sigma^2, sigma^2)``, rad^2, (2, 2)."""
        return np.eye(2) * self.sigma_rad**2

    def for_site(self, site: Site | None) -> "AzElModel":
        """The same model (frame model, sigma) observed from ``site``.

        Returns ``self`` itself when ``site`` is None or equals this model's site, so a
        single-site caller gets bit-identical results; another site gives a new model
        (memoised per (model, site): a network has a handful of sites).
        """
        if site is None or site == self.site:
            return self
        return _model_at_site(self, site)

    def for_measurement(self, meas) -> "AzElModel":
        """:meth:`for_site` of ``meas.site`` (an :class:`AnglesMeasurement`; None = own site)."""
        return self.for_site(getattr(meas, "site", None))

    def site_eci(self, t_s: Any) -> np.ndarray:
        """Site position in ECI, km: (3,) or (N, 3) per ``t_s``."""
        return site_state_eci(self.site, t_s, self.model)[..., :3]

    def _enu(self, states_eci: Any, t_s: Any) -> tuple[np.ndarray, np.ndarray]:
        x, t = as_states(states_eci, name="states_eci"), as_times(t_s)
        if t.ndim == 0:  # one epoch for every state (the filter's case): one rotation, one site
            rot, site = _site_frame(self.site, self.model, float(t))
            return (x[..., :3] - site) @ rot.T, rot
        x, t = broadcast_states(x, t)
        rot = eci_to_enu_matrix(self.site, t, self.model)
        rel = x[..., :3] - self.site_eci(t)
        return np.einsum("...ij,...j->...i", rot, rel), rot

    def predict(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """Noise-free ``h(x) = [az, el]`` (rad) of ECI states (km), (2,) or (N, 2).

        Parameters
        ----------
        states_eci : (6,) or (N, 6) array
            ECI states, km and km/s (only the position is used).
        t_s : float or (N,) array
            Seconds from the epoch.
        """
        enu, _ = self._enu(states_eci, t_s)
        return azel_from_enu(enu)

    def jacobian(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """Analytic ``dh/dx`` with respect to the ECI state, rad/km, (2, 6) or (N, 2, 6).

        ``dh/dr_eci = d(az, el)/d(enu) @ C_enu<-eci``; the velocity columns are zero.
        """
        enu, rot = self._enu(states_eci, t_s)
        _, grad = azel_and_gradient(enu)
        jac = np.zeros(enu.shape[:-1] + (2, 6))
        jac[..., :3] = grad @ rot
        return jac

    def residual(self, z: Any, z_pred: Any) -> np.ndarray:
        """``z - z_pred`` with the azimuth difference wrapped to (-pi, pi]; broadcasts, (..., 2)."""
        d = np.asarray(z, dtype=float) - np.asarray(z_pred, dtype=float)
        if d.shape[-1:] != (2,):
            raise ValueError(f"az/el arrays must end in 2 columns, got shape {d.shape}")
        d = d.copy()
        d[..., 0] = wrap_angle(d[..., 0])
        return d

    def los_eci(self, z: Any, t_s: Any) -> np.ndarray:
        """Unit line-of-sight vectors in ECI axes for measured ``[az, el]``; (3,) or (N, 3).

        The inverse direction map of :meth:`predict`:
        ``predict(site_eci + rho * los_eci(z)) == z`` for any rho > 0.
        """
        u, t = broadcast_states(enu_from_azel(z), as_times(t_s))
        rot = eci_to_enu_matrix(self.site, t, self.model)
        return np.einsum("...ji,...j->...i", rot, u)

    def line_of_sight_args(self, z: Any, sigma_rad: Any, t_s: float) -> tuple:
        """Arguments of ``filters.los.LineOfSight.from_measurement`` for a measured ``[az, el]``:
        ``(az, el, sigma_az, sigma_el, site_eci (3,), eci_to_enu (3, 3))`` in this model's ENU axes."""
        rot = eci_to_enu_matrix(self.site, t_s, self.model)
        return z[0], z[1], sigma_rad[0], sigma_rad[1], self.site_eci(t_s), rot

    def eci_from_range_azel(self, range_km: Any, z: Any, t_s: Any) -> np.ndarray:
        """ECI positions (km) at ``range_km`` from the site along the lines of sight of ``z``.

        Parameters
        ----------
        range_km : float or (N,) array
            Site -> target distances, km (> 0).
        z : (2,) or (N, 2) array
            ``[az, el]``, rad.
        t_s : float or (N,) array

        Returns
        -------
        ndarray, (3,) or (N, 3)
        """
        rho = np.asarray(range_km, dtype=float)
        if rho.ndim > 1 or not np.all(np.isfinite(rho)) or np.any(rho <= 0.0):
            raise ValueError("range_km must be positive finite kilometres, scalar or (N,)")
        t = as_times(t_s)
        los = self.los_eci(z, t)
        lead = np.broadcast_shapes(los.shape[:-1], rho.shape, t.shape)
        return np.broadcast_to(self.site_eci(t), lead + (3,)) + rho[..., None] * los


@functools.lru_cache(maxsize=256)
def _site_frame(site: Site, model: FrameModel, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(ECI -> ENU rotation (3, 3), site ECI position (3,) km) at one epoch ``t_s`` (s), read-only.

    Memoised: the filter evaluates ``predict`` hundreds of times per observation epoch (every
    MCMC step of PGM-II), and these two small products cost more than the prediction itself.
    The values are exactly those of ``eci_to_enu_matrix`` / ``site_state_eci`` (same calls).
    """
    t = as_times(t_s)
    rot = eci_to_enu_matrix(site, t, model)
    pos = site_state_eci(site, t, model)[..., :3]
    rot.setflags(write=False)
    pos = np.array(pos)
    pos.setflags(write=False)
    return rot, pos


@functools.lru_cache(maxsize=64)
def _model_at_site(model: AzElModel, site: Site) -> AzElModel:
    if not isinstance(site, Site):
        raise ValueError(f"site must be a Site or None, got {type(site).__name__}")
    return replace(model, site=site)


def angular_rates(states_eci: Any, t_s: Any, site: Site, model: Frames) -> np.ndarray:
    """Time derivatives of the measured az/el, rad/s: (2,) or (N, 2) as ``[d az/dt, d el/dt]``.

    What a telescope tracking in its own rotating frame sees: the relative position and
    velocity are taken in the Earth-fixed frame (ECEF velocity includes ``-w_E x r``), rotated
    to the site's ENU axes, and (paper Table 1, in right-handed ENU form)::

        d az/dt = (N dE - E dN) / (E^2 + N^2)
        d el/dt = (dU (E^2 + N^2) - U (E dE + N dN)) / (rho^2 sqrt(E^2 + N^2))

    (The paper's Table 1 writes an overall minus sign on d el/dt, a consequence of the authors'
    left-handed frame; here d el/dt is exactly the time derivative of the measured elevation.)
    Both rates are undefined exactly at the zenith/nadir (E = N = 0) and come out inf/nan there.
    """
    x, t = broadcast_states(as_states(states_eci, name="states_eci"), as_times(t_s))
    fixed = model.eci_to_earth_fixed(x, t)  # ECEF (paper) or ITRS (iers), Earth-fixed velocity
    site_fixed = model.site_fixed_km(site)
    rot = enu_matrix(site)
    rel = (fixed[..., :3] - site_fixed) @ rot.T
    vel = fixed[..., 3:] @ rot.T
    e, n, u = rel[..., 0], rel[..., 1], rel[..., 2]
    de, dn, du = vel[..., 0], vel[..., 1], vel[..., 2]
    s2 = e * e + n * n
    rho2 = s2 + u * u
    s = np.sqrt(s2)
    with np.errstate(divide="ignore", invalid="ignore"):
        daz = (n * de - e * dn) / s2
        del_ = (du * s2 - u * (e * de + n * dn)) / (rho2 * s)
    return np.stack([daz, del_], -1)


def pseudo_potential(states_nd: Any, mu: float) -> np.ndarray:
    """``U* = (x^2 + y^2)/2 + (1 - mu)/r1 + mu/r2`` (paper Table 1), nondimensional; () or (N,)."""
    x = np.asarray(states_nd, dtype=float)
    r1 = np.sqrt((x[..., 0] + mu) ** 2 + x[..., 1] ** 2 + x[..., 2] ** 2)
    r2 = np.sqrt((x[..., 0] - 1.0 + mu) ** 2 + x[..., 1] ** 2 + x[..., 2] ** 2)
    return 0.5 * (x[..., 0] ** 2 + x[..., 1] ** 2) + (1.0 - mu) / r1 + mu / r2
