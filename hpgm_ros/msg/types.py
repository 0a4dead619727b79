"""Logical messages of hpgm_ros as frozen dataclasses over numpy arrays, validated on construction.

One class per ``msg_defs/<Name>.msg`` file, with the same field names (``test_msg_defs_sync``
keeps them in step); a ``std_msgs/Header header`` field of the IDL is the two fields ``stamp``
(float seconds, see :mod:`hpgm_ros.msg.stamps`) and ``frame_id`` here. Units are in the field
names (``_rad``, ``_km``, ``_km_s``, ``_m_s``, ``_deg``, ``_m``, ``_s``). Arrays are stored as
read-only float64 copies. Every violation raises :class:`MessageError` naming
``<Class>.<field>``, so a decoder that builds these objects validates the carrier's content.

The classes compare by identity (numpy fields); compare fields with ``numpy.testing``.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np

from hpgm_ros.msg.errors import MessageError
from hpgm_ros.sensors.characteristics import CHARACTERISTICS

__all__ = [
    "AnglesObservation",
    "PosteriorSummary",
    "MixtureMsg",
    "CharacteristicBound",
    "CharacteristicBounds",
    "FilterInfo",
    "TrackSummary",
    "TrackList",
    "TRACK_STATUSES",
    "QUANTITY_UNITS",
    "QUANTITY_SIZES",
    "KNOWN_STAGES",
    "LOGICAL_MESSAGES",
    "cov_upper",
    "cov_from_upper",
    "enu_sigmas",
]

#: Characteristic quantity -> the one unit string it is carried in, from the registry
#: :data:`hpgm_ros.sensors.characteristics.CHARACTERISTICS` (paper section 4): topocentric range
#: ``km``, ENU angular rates (d az/dt, d el/dt) ``rad/s``, synodic pseudo-potential energy U* and
#: Jacobi constant ``nd`` (nondimensional).
QUANTITY_UNITS: dict[str, str] = {n: c.unit for n, c in CHARACTERISTICS.items()}
#: Characteristic quantity -> number of components of its lower/upper arrays (from the registry).
QUANTITY_SIZES: dict[str, int] = {n: c.size for n, c in CHARACTERISTICS.items()}
#: Filter stages the tracker reports: ``prior`` before the first update, then the ``name`` of each
#: stage of :mod:`hpgm_ros.filters.stages` the methods run (test_factory checks the two agree).  Any
#: lower-case identifier is accepted (``[a-z][a-z0-9_]*``), so a new stage needs no schema change.
KNOWN_STAGES: tuple[str, ...] = ("prior", "pgm2", "pgm1", "enkf", "ukf", "kf_buffer", "kf_iod")

_STAGE_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_IU = np.triu_indices(6)
#: Relative tolerance of the symmetry test, |P_ij - P_ji| <= tol * sqrt(P_ii P_jj).
SYMMETRY_RTOL = 1e-9
#: Smallest eigenvalue allowed for the correlation matrix D^-1/2 P D^-1/2 (scale-free PSD test).
PSD_TOL = 1e-9
#: Relative tolerance of sum(w) == 1.
WEIGHT_SUM_RTOL = 1e-9
#: Relative tolerance of sum(sigma_enu^2) == trace(P block) (rotations keep the trace).
ENU_TRACE_RTOL = 1e-6


# --------------------------------------------------------------------------- checkers
def _err(owner: str, name: str, text: str) -> MessageError:
    return MessageError(f"{owner}.{name}: {text}", field=name, kind="value")


def _float(owner: str, name: str, value, *, allow_nan: bool = False, allow_inf: bool = False) -> float:
    if isinstance(value, (bool, np.bool_)) or isinstance(value, (str, bytes)):
        raise _err(owner, name, f"{value!r} is not a number")
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise _err(owner, name, f"{value!r} is not a number") from None
    if math.isnan(out) and not allow_nan:
        raise _err(owner, name, "is NaN")
    if math.isinf(out) and not allow_inf:
        raise _err(owner, name, f"is {out} (must be finite)")
    return out


def _int(owner: str, name: str, value, *, minimum: int = 0, maximum: int = 2**32 - 1) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise _err(owner, name, f"{value!r} is not an integer")
    out = int(value)
    if not minimum <= out <= maximum:
        raise _err(owner, name, f"{out} is outside [{minimum}, {maximum}]")
    return out


def _str(owner: str, name: str, value, *, nonempty: bool = True) -> str:
    if not isinstance(value, str):
        raise _err(owner, name, f"{value!r} is not a string")
    if "\x00" in value:  # ROS strings are NUL-terminated: the carrier would cut the text there
        raise _err(owner, name, f"{value!r} contains a NUL character, which a ROS string cannot carry")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:  # a lone surrogate: serializing the carrier would raise
        raise _err(owner, name, f"{value!r} is not valid Unicode (lone surrogate); ROS strings are UTF-8") from None
    if nonempty and not value.strip():
        raise _err(owner, name, "is empty")
    return value


def _stamp(owner: str, value) -> float:
    # Finite and >= 0 here; the int32 (2038) limit is checked where a Time is built.
    out = _float(owner, "stamp", value)
    if out < 0.0:
        raise _err(owner, "stamp", f"{out!r} is negative (seconds since the clock origin)")
    return out


def _array(owner: str, name: str, value, shape: tuple, *, allow_nan: bool = False,
           allow_inf: bool = False) -> np.ndarray:
    """Read-only float64 copy of ``value`` with exactly ``shape`` (None = any length)."""
    try:
        arr = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError):
        raise _err(owner, name, "is not an array of numbers") from None
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape, strict=True)):
        want = "(" + ", ".join("K" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise _err(owner, name, f"has shape {arr.shape}, expected {want}")
    if not allow_nan and np.isnan(arr).any():
        raise _err(owner, name, f"contains NaN at index {tuple(int(i) for i in np.argwhere(np.isnan(arr))[0])}")
    if not allow_inf and np.isinf(arr).any():
        raise _err(owner, name, "contains inf (must be finite)")
    arr.setflags(write=False)
    return arr


def check_covariances(owner: str, name: str, covs: np.ndarray, *, indexed: bool) -> None:
    """Symmetric and positive semi-definite, tested scale-free on correlation matrices.

    ``covs`` (K, n, n). Position (km^2) and velocity (km^2/s^2) variances differ by ~1e10, so
    the PSD test uses C = D^-1/2 P D^-1/2 (D = diag P) and one tolerance on C's eigenvalues.
    """
    def where(k) -> str:
        return f"[{int(k)}]" if indexed else ""

    finite = np.isfinite(covs).all(axis=(-2, -1))
    if not finite.all():  # NaN/inf would slip through the comparisons below and stall eigvalsh
        k = int(np.argmin(finite))
        raise _err(owner, f"{name}{where(k)}", "contains NaN or inf (must be finite)")
    diag = np.diagonal(covs, axis1=-2, axis2=-1)
    bad = np.argwhere(diag < 0.0)
    if bad.size:
        k, i = bad[0]
        raise _err(owner, f"{name}{where(k)}", f"variance [{i},{i}] = {float(diag[k, i])!r} is negative")
    scale = np.sqrt(diag)
    scale = np.where(scale > 0.0, scale, 1.0)
    with np.errstate(over="ignore", invalid="ignore"):
        corr = covs / (scale[:, :, None] * scale[:, None, :])
        asym = np.abs(corr - np.swapaxes(corr, -1, -2)).max(axis=(-2, -1))
    # a correlation beyond 1 (or one that overflowed) already makes a 2x2 minor negative; testing
    # it first keeps the eigenvalue problem finite (1e308 off-diagonals used to pass as NaN)
    big = np.where(np.isfinite(corr), np.abs(corr), np.inf).max(axis=(-2, -1))
    if (np.isfinite(asym) & (asym > SYMMETRY_RTOL)).any():  # (non-finite: overflowed, caught below)
        k = int(np.argmax(np.where(np.isfinite(asym), asym, 0.0)))
        raise _err(owner, f"{name}{where(k)}", f"is not symmetric (relative asymmetry {asym[k]:.3g} > {SYMMETRY_RTOL:g})")
    if (big > 1.0 + PSD_TOL).any():
        k = int(np.argmax(big))
        raise _err(owner, f"{name}{where(k)}", f"is not positive semi-definite (a correlation of {big[k]:.3g} > 1)")
    try:
        low = np.linalg.eigvalsh(0.5 * (corr + np.swapaxes(corr, -1, -2)))[:, 0]
    except np.linalg.LinAlgError as exc:  # pragma: no cover - finite, bounded input converges
        raise _err(owner, name, f"eigenvalues could not be computed ({exc})") from None
    if (low < -PSD_TOL).any():
        k = int(np.argmin(low))
        raise _err(owner, f"{name}{where(k)}", f"is not positive semi-definite (smallest correlation-matrix "
                   f"eigenvalue {low[k]:.3g} < -{PSD_TOL:g})")


def _check_stage(owner: str, value) -> str:
    out = _str(owner, "stage", value)
    if not _STAGE_RE.match(out):
        raise _err(owner, "stage", f"{out!r} is not a lower-case identifier (known: {', '.join(KNOWN_STAGES)})")
    return out


def _set(obj, name: str, value) -> None:
    object.__setattr__(obj, name, value)


# --------------------------------------------------------------------------- helpers
def cov_upper(covs: np.ndarray) -> np.ndarray:
    """Row-major upper triangle of (..., 6, 6) covariances -> (..., 21).

    Order: (0,0) (0,1) ... (0,5) (1,1) (1,2) ... (5,5), the order the carriers use.
    """
    covs = np.asarray(covs, dtype=np.float64)
    return covs[..., _IU[0], _IU[1]]


def cov_from_upper(upper: np.ndarray) -> np.ndarray:
    """Inverse of :func:`cov_upper`: (..., 21) -> symmetric (..., 6, 6)."""
    upper = np.asarray(upper, dtype=np.float64)
    if upper.shape[-1] != 21:
        raise MessageError(f"covariance upper triangle has {upper.shape[-1]} terms, expected 21")
    out = np.zeros(upper.shape[:-1] + (6, 6))
    out[..., _IU[0], _IU[1]] = upper
    out[..., _IU[1], _IU[0]] = upper
    return out


def enu_sigmas(cov_eci: np.ndarray, r_eci_to_enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Standard deviations of an ECI state covariance along a site's ENU axes.

    Parameters
    ----------
    cov_eci : (6, 6) array
        Covariance of [x, y, z, vx, vy, vz] in ECI (km, km/s).
    r_eci_to_enu : (3, 3) array
        Rotation taking ECI components to (E, N, U) at the epoch (e.g.
        ``hpgm_ros.astro.frames.eci_to_enu_matrix(site, t_s, model)``); the velocity is the
        inertial one, only re-expressed in ENU axes.

    Returns
    -------
    sigma_position_enu_km : (3,) array, km
    sigma_velocity_enu_m_s : (3,) array, m/s
    """
    cov = np.asarray(cov_eci, dtype=np.float64)
    rot = np.asarray(r_eci_to_enu, dtype=np.float64)
    if cov.shape != (6, 6) or rot.shape != (3, 3):
        raise ValueError(f"cov_eci must be (6, 6) and r_eci_to_enu (3, 3), got {cov.shape}, {rot.shape}")
    pos = np.einsum("ij,jk,lk->il", rot, cov[:3, :3], rot)
    vel = np.einsum("ij,jk,lk->il", rot, cov[3:, 3:], rot)
    return np.sqrt(np.clip(np.diag(pos), 0.0, None)), 1e3 * np.sqrt(np.clip(np.diag(vel), 0.0, None))


# --------------------------------------------------------------------------- messages
@dataclass(frozen=True, eq=False)
class AnglesObservation:
    """One angles-only observation from a ground site (``msg_defs/AnglesObservation.msg``).

    Attributes
    ----------
    stamp : float
        Observation epoch, s since the clock origin (carried in ``header.stamp``).
    frame_id : str
        The site's topocentric East-North-Up frame id (``header.frame_id``).
    sensor_id : str
        Telescope / sensor identifier (may be empty).
    az_rad : float
        Azimuth, rad, from North toward East, in [0, 2 pi] (2 pi accepted as 0 + one turn).
    el_rad : float
        Elevation above the local horizontal, rad, in [-pi/2, pi/2].
    sigma_az_rad, sigma_el_rad : float
        1-sigma noise of the azimuth angle itself (not az * cos el) and of the elevation, rad,
        in (0, pi].
    site_lat_deg, site_lon_deg, site_height_m : float
        Geodetic WGS-84 latitude (deg, [-90, 90]), longitude (deg, east positive, [-180, 360])
        and height above the ellipsoid (m) of the site.
    angles : str
        Which angle pair the two angle fields hold (schema version 2): ``"azel"`` (default;
        topocentric azimuth/elevation in the site's ENU frame, refraction removed) or ``"radec"``
        (astrometric right ascension in ``az_rad``, [0, 2 pi], and declination in ``el_rad``,
        [-pi/2, pi/2], on ICRF/GCRS axes, light-time corrected; the sigmas are those of RA itself
        and of Dec). ``header.frame_id`` still names the observing site's frame. Version-1
        carriers (no ``angles`` key) decode as ``"azel"``.
    """

    SCHEMA_VERSION: ClassVar[int] = 2
    #: Schema versions the decoder reads (1: before ``angles``; it decodes as "azel").
    _accepted_schema_versions: ClassVar[tuple[int, ...]] = (1, 2)
    #: Keys a version-1 carrier lacks, with the value they decode to.
    _version_1_defaults: ClassVar[dict] = {"angles": "azel"}

    stamp: float
    frame_id: str
    sensor_id: str
    az_rad: float
    el_rad: float
    sigma_az_rad: float
    sigma_el_rad: float
    site_lat_deg: float
    site_lon_deg: float
    site_height_m: float
    angles: str = "azel"

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "stamp", _stamp(o, self.stamp))
        _set(self, "frame_id", _str(o, "frame_id", self.frame_id))
        _set(self, "sensor_id", _str(o, "sensor_id", self.sensor_id, nonempty=False))
        if self.angles not in ("azel", "radec"):
            raise _err(o, "angles", f"{self.angles!r} is not an angle pair; choose 'azel' or 'radec'")
        az = _float(o, "az_rad", self.az_rad)
        if not 0.0 <= az <= 2.0 * math.pi:
            raise _err(o, "az_rad", f"{az!r} is outside [0, 2 pi] (radians from North toward East; "
                       "wrap with numpy.mod(az, 2*pi); degrees given?)")
        el = _float(o, "el_rad", self.el_rad)
        if not -0.5 * math.pi <= el <= 0.5 * math.pi:
            raise _err(o, "el_rad", f"{el!r} is outside [-pi/2, pi/2] (radians; degrees given?)")
        _set(self, "az_rad", az)
        _set(self, "el_rad", el)
        for name in ("sigma_az_rad", "sigma_el_rad"):
            sig = _float(o, name, getattr(self, name))
            if not 0.0 < sig <= math.pi:
                raise _err(o, name, f"{sig!r} must be in (0, pi] rad")
            _set(self, name, sig)
        lat = _float(o, "site_lat_deg", self.site_lat_deg)
        if not -90.0 <= lat <= 90.0:
            raise _err(o, "site_lat_deg", f"{lat!r} is outside [-90, 90] deg")
        lon = _float(o, "site_lon_deg", self.site_lon_deg)
        if not -180.0 <= lon <= 360.0:
            raise _err(o, "site_lon_deg", f"{lon!r} is outside [-180, 360] deg")
        _set(self, "site_lat_deg", lat)
        _set(self, "site_lon_deg", lon)
        _set(self, "site_height_m", _float(o, "site_height_m", self.site_height_m))


@dataclass(frozen=True, eq=False)
class PosteriorSummary:
    """Mean and covariance of the posterior plus what a person wants to read
    (``msg_defs/PosteriorSummary.msg``).

    Attributes
    ----------
    stamp : float
        Epoch of the estimate, s.
    frame_id : str
        Filter frame of the mean and covariance (Earth-centred inertial, e.g. ``"eci"``).
    stage : str
        Filter stage that produced it (``pgm2``, ``pgm1``, ...; see :data:`KNOWN_STAGES`).
    update_index : int
        Number of measurement updates so far (0 = prior or prediction before any update).
    n_components : int
        Number of mixture components, >= 1.
    entropy : float
        Differential entropy of the posterior, nats, with the state in km and km/s.
    mean_position_km : (3,) array
        ECI position of the mean, km.
    mean_velocity_km_s : (3,) array
        ECI velocity of the mean, km/s.
    enu_frame_id : str
        The site frame whose East-North-Up axes ``sigma_*_enu`` use.
    sigma_position_enu_km : (3,) array
        Position standard deviations along E, N, U, km.
    sigma_velocity_enu_m_s : (3,) array
        Inertial-velocity standard deviations along E, N, U, m/s. Both must agree with
        ``covariance``: sum of squares = trace of the block (checked to 1e-6 relative; see
        :func:`enu_sigmas`).
    covariance : (6, 6) array
        Covariance of [x, y, z, vx, vy, vz] (km^2, km^2/s, km^2/s^2), symmetric PSD, with the
        position-velocity cross terms.
    """

    SCHEMA_VERSION: ClassVar[int] = 1

    stamp: float
    frame_id: str
    stage: str
    update_index: int
    n_components: int
    entropy: float
    mean_position_km: np.ndarray
    mean_velocity_km_s: np.ndarray
    enu_frame_id: str
    sigma_position_enu_km: np.ndarray
    sigma_velocity_enu_m_s: np.ndarray
    covariance: np.ndarray

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "stamp", _stamp(o, self.stamp))
        _set(self, "frame_id", _str(o, "frame_id", self.frame_id))
        _set(self, "stage", _check_stage(o, self.stage))
        _set(self, "update_index", _int(o, "update_index", self.update_index))
        _set(self, "n_components", _int(o, "n_components", self.n_components, minimum=1))
        _set(self, "entropy", _float(o, "entropy", self.entropy))
        _set(self, "mean_position_km", _array(o, "mean_position_km", self.mean_position_km, (3,)))
        _set(self, "mean_velocity_km_s", _array(o, "mean_velocity_km_s", self.mean_velocity_km_s, (3,)))
        cov = _array(o, "covariance", self.covariance, (6, 6))
        check_covariances(o, "covariance", cov[None], indexed=False)
        _set(self, "covariance", cov)
        _set(self, "enu_frame_id", _str(o, "enu_frame_id", self.enu_frame_id))
        for name, block, to_km in (("sigma_position_enu_km", slice(0, 3), 1.0),
                                   ("sigma_velocity_enu_m_s", slice(3, 6), 1e-3)):
            sig = _array(o, name, getattr(self, name), (3,))
            if (sig < 0.0).any():
                raise _err(o, name, f"{sig.tolist()} has a negative standard deviation")
            trace = float(np.trace(cov[block, block]))
            total = float(np.sum((sig * to_km) ** 2))
            if abs(total - trace) > ENU_TRACE_RTOL * max(trace, total, 1e-300):
                raise _err(o, name, f"sum of squares {total:.9g} (in km units) differs from the trace "
                           f"{trace:.9g} of the matching covariance block: wrong units (km vs m) or a "
                           "different covariance?")
            _set(self, name, sig)


@dataclass(frozen=True, eq=False)
class MixtureMsg:
    """The full Gaussian-mixture posterior (``msg_defs/GaussianMixture.msg``).

    Attributes
    ----------
    stamp : float
        Epoch, s.
    frame_id : str
        Filter frame (ECI).
    weights : (K,) array
        Component weights, >= 0, summing to 1 within 1e-9 (relative).
    means : (K, 6) array
        Component means [x, y, z, vx, vy, vz], km and km/s.
    covs : (K, 6, 6) array
        Component covariances (km^2, km^2/s, km^2/s^2), symmetric PSD.
    """

    SCHEMA_VERSION: ClassVar[int] = 1

    stamp: float
    frame_id: str
    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "stamp", _stamp(o, self.stamp))
        _set(self, "frame_id", _str(o, "frame_id", self.frame_id))
        w = _array(o, "weights", self.weights, (None,))
        k = w.shape[0]
        if k < 1:
            raise _err(o, "weights", "is empty (a mixture needs at least one component)")
        if (w < 0.0).any():
            raise _err(o, "weights", f"weight [{int(np.argmin(w))}] = {float(w.min())!r} is negative")
        if abs(float(np.sum(w)) - 1.0) > WEIGHT_SUM_RTOL:
            raise _err(o, "weights", f"sum to {float(np.sum(w))!r}, not 1 (within {WEIGHT_SUM_RTOL:g})")
        _set(self, "weights", w)
        _set(self, "means", _array(o, "means", self.means, (k, 6)))
        covs = _array(o, "covs", self.covs, (k, 6, 6))
        check_covariances(o, "covs", covs, indexed=True)
        _set(self, "covs", covs)

    @property
    def n_components(self) -> int:
        """K."""
        return int(self.weights.shape[0])


@dataclass(frozen=True, eq=False)
class CharacteristicBound:
    """Bounds on one characteristic quantity (``msg_defs/CharacteristicBound.msg``).

    Attributes
    ----------
    quantity : str
        One of :data:`QUANTITY_UNITS`: ``range`` (topocentric, km), ``rates`` (d az/dt,
        d el/dt in the site's ENU frame, rad/s), ``energy`` (U*, nondimensional, synodic),
        ``jacobi`` (Jacobi constant, nondimensional).
    lower, upper : (n,) arrays
        Elementwise bounds, n = :data:`QUANTITY_SIZES` [quantity]; lower <= upper; -inf / +inf
        allowed for a one-sided bound, NaN never.
    unit : str
        Must equal ``QUANTITY_UNITS[quantity]`` (``km``, ``rad/s``, ``nd``).
    frame : str
        Frame the quantity is expressed in (the site frame for range/rates, e.g. ``synodic``
        for energy/jacobi).
    """

    SCHEMA_VERSION: ClassVar[int] = 1

    quantity: str
    lower: np.ndarray
    upper: np.ndarray
    unit: str
    frame: str

    def __post_init__(self) -> None:
        o = type(self).__name__
        q = _str(o, "quantity", self.quantity)
        if q not in QUANTITY_UNITS:
            raise _err(o, "quantity", f"{q!r} is not one of {', '.join(QUANTITY_UNITS)}")
        o = f"{o}[{q}]"
        n = QUANTITY_SIZES[q]
        lo = _array(o, "lower", self.lower, (n,), allow_inf=True)
        hi = _array(o, "upper", self.upper, (n,), allow_inf=True)
        if (lo > hi).any():
            i = int(np.argmax(lo > hi))
            raise _err(o, "lower", f"lower[{i}] = {float(lo[i])!r} > upper[{i}] = {float(hi[i])!r}")
        unit = _str(o, "unit", self.unit)
        if unit != QUANTITY_UNITS[q]:
            raise _err(o, "unit", f"{unit!r} is not the unit of {q} ({QUANTITY_UNITS[q]!r})")
        _set(self, "quantity", q)
        _set(self, "lower", lo)
        _set(self, "upper", hi)
        _set(self, "frame", _str(o, "frame", self.frame))


@dataclass(frozen=True, eq=False)
class CharacteristicBounds:
    """Characteristic bounds fused by the tracker (``msg_defs/CharacteristicBounds.msg``).

    Attributes
    ----------
    stamp : float
        Epoch the bounds refer to, s.
    frame_id : str
        Site frame the characteristics were computed for.
    bounds : tuple of CharacteristicBound
        At least one, each quantity at most once.
    """

    SCHEMA_VERSION: ClassVar[int] = 1

    stamp: float
    frame_id: str
    bounds: tuple[CharacteristicBound, ...]

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "stamp", _stamp(o, self.stamp))
        _set(self, "frame_id", _str(o, "frame_id", self.frame_id))
        try:
            bounds = tuple(self.bounds)
        except TypeError:
            raise _err(o, "bounds", "is not a sequence of CharacteristicBound") from None
        if not bounds:
            raise _err(o, "bounds", "is empty (at least one quantity)")
        seen = set()
        for b in bounds:
            if not isinstance(b, CharacteristicBound):
                raise _err(o, "bounds", f"{b!r} is not a CharacteristicBound")
            if b.quantity in seen:
                raise _err(o, "bounds", f"quantity {b.quantity!r} appears twice")
            seen.add(b.quantity)
        _set(self, "bounds", bounds)


@dataclass(frozen=True, eq=False)
class FilterInfo:
    """Per-update diagnostics of the filter (``msg_defs/FilterInfo.msg``).

    Attributes
    ----------
    stamp : float
        Epoch of the update, s.
    frame_id : str
        Filter frame (ECI).
    stage : str
        Filter stage (see :data:`KNOWN_STAGES`).
    update_index, n_components : int
        Updates so far (>= 0); components (>= 1).
    entropy : float
        Differential entropy, nats (state in km, km/s); finite.
    ess : float
        Effective sample size of the particle weights, >= 0, NaN if not computed.
    mcmc_acceptance : float
        MCMC acceptance rate in [0, 1], NaN when the stage runs no MCMC.
    nees : float
        Normalised estimation error squared of the mean against the truth, >= 0; NaN when the
        truth is unknown.
    truth_hpd_level : float
        Mass of the highest-posterior-density region whose boundary passes through the truth,
        in [0, 1]; NaN when the truth is unknown.
    runtime_s : float
        Wall-clock time of the step, s, >= 0.
    n_obs_accepted, n_obs_rejected : int
        Observations accepted / rejected so far (>= 0).
    """

    SCHEMA_VERSION: ClassVar[int] = 1

    stamp: float
    frame_id: str
    stage: str
    update_index: int
    n_components: int
    entropy: float
    ess: float
    mcmc_acceptance: float
    nees: float
    truth_hpd_level: float
    runtime_s: float
    n_obs_accepted: int
    n_obs_rejected: int

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "stamp", _stamp(o, self.stamp))
        _set(self, "frame_id", _str(o, "frame_id", self.frame_id))
        _set(self, "stage", _check_stage(o, self.stage))
        _set(self, "update_index", _int(o, "update_index", self.update_index))
        _set(self, "n_components", _int(o, "n_components", self.n_components, minimum=1))
        _set(self, "entropy", _float(o, "entropy", self.entropy))
        for name, hi in (("ess", math.inf), ("mcmc_acceptance", 1.0), ("nees", math.inf),
                         ("truth_hpd_level", 1.0), ("runtime_s", math.inf)):
            value = _float(o, name, getattr(self, name), allow_nan=name != "runtime_s")
            if not math.isnan(value) and not 0.0 <= value <= hi:
                raise _err(o, name, f"{value!r} is outside [0, {hi:g}]")
            _set(self, name, value)
        _set(self, "n_obs_accepted", _int(o, "n_obs_accepted", self.n_obs_accepted))
        _set(self, "n_obs_rejected", _int(o, "n_obs_rejected", self.n_obs_rejected))


#: Statuses a TrackSummary may carry (a deleted track leaves the list).
TRACK_STATUSES: tuple[str, ...] = ("tentative", "confirmed")
_UUID_RE = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$")


@dataclass(frozen=True, eq=False)
class TrackSummary:
    """One track of the catalog (``msg_defs/TrackSummary.msg``).

    Attributes
    ----------
    track_id : str
        UUID, canonical lower-case text.
    status : str
        One of :data:`TRACK_STATUSES`.
    epoch_s, last_update_s : float
        UTC epoch of the estimate and of the last associated observation, Unix s (NaN: none yet).
    n_associated, update_index : int
        Observations associated; measurement updates of the track's filter.
    score : float
        Track score, nats (finite).
    stage : str
        Filter stage of the estimate (``prior`` without one).
    mean_position_km, mean_velocity_km_s : (3,) arrays
        ECI mean, km and km/s; NaN without an estimate.
    enu_frame_id : str
        Site frame of the ENU sigmas.
    sigma_position_enu_km, sigma_velocity_enu_m_s : (3,) arrays
        Standard deviations along E, N, U, km and m/s (>= 0); NaN without an estimate.
    """

    SCHEMA_VERSION: ClassVar[int] = 1

    track_id: str
    status: str
    epoch_s: float
    last_update_s: float
    n_associated: int
    update_index: int
    score: float
    stage: str
    mean_position_km: np.ndarray
    mean_velocity_km_s: np.ndarray
    enu_frame_id: str
    sigma_position_enu_km: np.ndarray
    sigma_velocity_enu_m_s: np.ndarray

    def __post_init__(self) -> None:
        o = type(self).__name__
        tid = _str(o, "track_id", self.track_id)
        if not _UUID_RE.match(tid):
            raise _err(o, "track_id", f"{tid!r} is not a canonical lower-case UUID")
        _set(self, "track_id", tid)
        o = f"{o}[{tid[:8]}]"
        st = _str(o, "status", self.status)
        if st not in TRACK_STATUSES:
            raise _err(o, "status", f"{st!r} is not one of {', '.join(TRACK_STATUSES)}")
        _set(self, "status", st)
        for name in ("epoch_s", "last_update_s"):
            v = _float(o, name, getattr(self, name), allow_nan=True)
            if v < 0.0:
                raise _err(o, name, f"{v!r} is negative")
            _set(self, name, v)
        _set(self, "n_associated", _int(o, "n_associated", self.n_associated))
        _set(self, "update_index", _int(o, "update_index", self.update_index))
        _set(self, "score", _float(o, "score", self.score))
        _set(self, "stage", _check_stage(o, self.stage))
        for name in ("mean_position_km", "mean_velocity_km_s", "sigma_position_enu_km", "sigma_velocity_enu_m_s"):
            a = _array(o, name, getattr(self, name), (3,), allow_nan=True)
            if name.startswith("sigma") and (a < 0.0).any():
                raise _err(o, name, f"has a negative standard deviation {a.tolist()}")
            _set(self, name, a)
        _set(self, "enu_frame_id", _str(o, "enu_frame_id", self.enu_frame_id))


@dataclass(frozen=True, eq=False)
class TrackList:
    """Every live track of the catalog (``msg_defs/TrackList.msg``).

    Attributes
    ----------
    stamp : float
        Epoch of the last processed batch, s.
    frame_id : str
        Filter frame (ECI).
    tracks : tuple of TrackSummary
        Live tracks (may be empty), each id at most once.
    """

    SCHEMA_VERSION: ClassVar[int] = 1

    stamp: float
    frame_id: str
    tracks: tuple[TrackSummary, ...]

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "stamp", _stamp(o, self.stamp))
        _set(self, "frame_id", _str(o, "frame_id", self.frame_id))
        try:
            tracks = tuple(self.tracks)
        except TypeError:
            raise _err(o, "tracks", "is not a sequence of TrackSummary") from None
        seen = set()
        for t in tracks:
            if not isinstance(t, TrackSummary):
                raise _err(o, "tracks", f"{t!r} is not a TrackSummary")
            if t.track_id in seen:
                raise _err(o, "tracks", f"track {t.track_id} appears twice")
            seen.add(t.track_id)
        _set(self, "tracks", tracks)


#: IDL file stem (``msg_defs/<stem>.msg``) -> logical dataclass.
LOGICAL_MESSAGES: dict[str, type] = {
    "AnglesObservation": AnglesObservation,
    "PosteriorSummary": PosteriorSummary,
    "GaussianMixture": MixtureMsg,
    "CharacteristicBound": CharacteristicBound,
    "CharacteristicBounds": CharacteristicBounds,
    "FilterInfo": FilterInfo,
    "TrackSummary": TrackSummary,
    "TrackList": TrackList,
}


def field_names(cls: type) -> tuple[str, ...]:
    """Dataclass field names of a logical message class, in declaration order."""
    return tuple(f.name for f in fields(cls))
