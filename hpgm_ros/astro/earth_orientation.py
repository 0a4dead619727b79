"""Earth orientation of the real sky: UT1, GCRS <-> ITRS (IAU 2006/2000A), WGS-84 sites.

The celestial-to-terrestrial rotation (IERS Conventions 2010, CIO based; SOFA/ERFA)::

    r_ITRS = W(xp, yp, s') R3(ERA(UT1)) Q(X + dX, Y + dY, s) r_GCRS = M(t) r_GCRS

* ``Q`` -- ``erfa.c2ixys`` of the CIP coordinates X, Y of the IAU 2006 precession + IAU 2000A
  nutation (``erfa.pnm06a`` -> ``erfa.bpn2xy``), the IERS celestial pole offsets dX, dY (zero
  where the table has none: a < 1 mas effect) and the CIO locator ``s`` (``erfa.s06``);
* ``ERA`` -- Earth rotation angle ``erfa.era00`` of UT1 = TAI + (UT1 - TAI);
* ``W`` -- polar motion ``erfa.pom00(xp, yp, erfa.sp00)``.

With dX = dY = 0 this is exactly ``erfa.c2t06a`` (the test checks ERFA's own validation values).

Velocities: ``v_ITRS = M v_GCRS + dM/dt r_GCRS`` with ``dM/dt = W dR3(ERA)/dt Q`` and
``dERA/dt = 2 pi 1.00273781191135448 / 86400 s * (1 + d(UT1 - TAI)/dt)`` -- the Earth's rotation
rate including the IERS length-of-day excess (the slope of the tabulated UT1 - TAI, i.e.
``-LOD / 86400 s``). The rates of precession-nutation and polar motion are neglected: below
1.1e-11 rad/s, i.e. < 5 mm/s at 400,000 km (and exactly zero for Earth-fixed sites).

Earth orientation parameters (EOP) come from the IERS ``finals2000A.all`` bundled in the
``astropy-iers-data`` wheel (nothing is downloaded, ever): Bulletin B values where the file has
them, Bulletin A (rapid service, then about one year of *predictions*, flag ``P``) after, linearly
interpolated in TAI (UT1 - TAI is interpolated, not UT1 - UTC, so leap seconds do not smear).
Past the last tabulated row the last values are *held* (documented fallback) and an
:class:`EopExtrapolationWarning` is issued once per process: UT1 - UTC then drifts from the
truth by up to ~1 ms/day (~15 mas/day of Earth rotation, i.e. ~5 arcsec after a year), and xp, yp
by ~0.3 arcsec. Epochs before the table (1973-01-02) raise ``ValueError``.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import erfa
import numpy as np

from hpgm_ros.astro.frames import Site, apply_matrix, apply_matrix_t, as_states
from hpgm_ros.astro.timescales import SECONDS_PER_DAY, Epochs, leap_second_table, warn_once

__all__ = [
    "ARCSEC_RAD",
    "ERA_RATE_RAD_S",
    "EopExtrapolationWarning",
    "EopTable",
    "EopValues",
    "eop_table",
    "celestial_to_terrestrial_matrix",
    "EarthRotation",
    "earth_rotation",
    "ut1_jd",
    "gcrs_to_itrs_matrix",
    "gcrs_to_itrs_state",
    "itrs_to_gcrs_state",
    "geodetic_to_itrs_km",
    "site_itrs_km",
]

ARCSEC_RAD = math.pi / (180.0 * 3600.0)
#: d ERA / d UT1, rad per SI second of UT1 (IAU 2000 ERA: 2 pi * 1.00273781191135448 per day).
ERA_RATE_RAD_S = 2.0 * math.pi * 1.00273781191135448 / SECONDS_PER_DAY


class EopExtrapolationWarning(UserWarning):
    """An epoch lies past the last row of the IERS EOP table: the last values are held."""


# --------------------------------------------------------------------------------------------
# The EOP table
# --------------------------------------------------------------------------------------------
def _field(line: str, lo: int, hi: int) -> float:
    """Fixed-width float in 1-based inclusive columns ``lo..hi``; NaN when blank."""
    text = line[lo - 1:hi].strip()
    return float(text) if text else math.nan


@dataclass(frozen=True)
class EopValues:
    """Earth orientation parameters at some epochs (arrays of the epochs' shape).

    ``ut1_minus_utc_s``, ``ut1_minus_tai_s`` (s); ``ut1_rate`` = d(UT1)/d(TAI) (dimensionless,
    1 - LOD/86400 s); ``xp_rad``, ``yp_rad`` polar motion; ``dx_rad``, ``dy_rad`` celestial pole
    offsets; ``extrapolated`` True where the epoch is past the table (values held).
    """

    ut1_minus_utc_s: np.ndarray
    ut1_minus_tai_s: np.ndarray
    ut1_rate: np.ndarray
    xp_rad: np.ndarray
    yp_rad: np.ndarray
    dx_rad: np.ndarray
    dy_rad: np.ndarray
    extrapolated: np.ndarray


@dataclass(frozen=True)
class EopTable:
    """Daily EOP rows on a TAI MJD abscissa (see the module docstring for sources and fallback).

    Attributes
    ----------
    mjd_tai : (K,) TAI MJD of each row (UTC 0h of the row's day)
    ut1_minus_tai_s, xp_arcsec, yp_arcsec : (K,) arrays (s, arcsec, arcsec); rows without a
        value are dropped from their column's interpolant
    dx_mas, dy_mas : (K,) celestial pole offsets, mas (NaN where absent -> 0 used)
    first_prediction_mjd_utc : UTC MJD of the first predicted (flag P) UT1 row (inf if none)
    end_mjd_utc : UTC MJD of the last row with UT1 - UTC
    source : file path
    """

    mjd_tai: np.ndarray
    ut1_minus_tai_s: np.ndarray
    xp_arcsec: np.ndarray
    yp_arcsec: np.ndarray
    dx_mas: np.ndarray
    dy_mas: np.ndarray
    first_prediction_mjd_utc: float
    end_mjd_utc: float
    source: str

    @classmethod
    def from_finals2000a(cls, path: str | Path) -> "EopTable":
        """Parse an IERS/USNO ``finals2000A`` file (byte layout of its ReadMe.finals2000A)."""
        rows = []
        first_pred = math.inf
        for line in Path(path).read_text(encoding="ascii", errors="replace").splitlines():
            if len(line) < 68 or not line[7:15].strip():
                continue
            ut1_b = _field(line, 155, 165)
            ut1 = ut1_b if math.isfinite(ut1_b) else _field(line, 59, 68)
            if not math.isfinite(ut1):
                continue  # beyond the predictions: no more data
            mjd = _field(line, 8, 15)
            if line[57:58] == "P" and not math.isfinite(ut1_b):
                first_pred = min(first_pred, mjd)
            xb, yb = _field(line, 135, 144), _field(line, 145, 154)
            x = xb if math.isfinite(xb) else _field(line, 19, 27)
            y = yb if math.isfinite(yb) else _field(line, 38, 46)
            dxb, dyb = _field(line, 166, 175), _field(line, 176, 185)
            dx = dxb if math.isfinite(dxb) else _field(line, 98, 106)
            dy = dyb if math.isfinite(dyb) else _field(line, 117, 125)
            rows.append((mjd, ut1, x, y, dx, dy))
        if len(rows) < 2:
            raise ValueError(f"no EOP rows in {path}")
        arr = np.array(rows)
        mjd_utc = arr[:, 0]
        leaps = leap_second_table()
        # TAI - UTC at each row without the expiry warning (the predictions extend past it and
        # are themselves computed assuming no new leap second).
        idx = np.clip(np.searchsorted(leaps.mjd_utc, mjd_utc, side="right") - 1, 0, None)
        dat = leaps.tai_minus_utc_s[idx]
        return cls(mjd_utc + dat / SECONDS_PER_DAY, arr[:, 1] - dat, arr[:, 2], arr[:, 3], arr[:, 4], arr[:, 5],
                   float(first_pred), float(mjd_utc[-1]), str(path))

    def at(self, tai_mjd: Any) -> EopValues:
        """Interpolate every parameter at TAI MJDs (vectorised); see the module docstring."""
        t = np.asarray(tai_mjd, dtype=float)
        if np.any(t < self.mjd_tai[0]):
            raise ValueError(f"epoch before the IERS EOP table start (UTC MJD {self.mjd_tai[0]:.0f})")
        beyond = t > self.mjd_tai[-1]
        if np.any(beyond):
            _warn_extrapolation(self.source, self.end_mjd_utc)
        ut1_tai = np.interp(t, self.mjd_tai, self.ut1_minus_tai_s)
        slope = np.diff(self.ut1_minus_tai_s) / np.diff(self.mjd_tai) / SECONDS_PER_DAY  # s/s per interval
        k = np.clip(np.searchsorted(self.mjd_tai, t, side="right") - 1, 0, slope.size - 1)
        rate = np.where(beyond, 1.0, 1.0 + slope[k])
        dat = leap_second_table().tai_minus_utc_at_tai(t)

        def col(values: np.ndarray, fill: float) -> np.ndarray:
            ok = np.isfinite(values)
            return np.interp(t, self.mjd_tai[ok], values[ok]) if np.any(ok) else np.full(t.shape, fill)

        mas = ARCSEC_RAD * 1e-3
        dx = np.where(t > self.mjd_tai[np.isfinite(self.dx_mas)][-1], 0.0, col(self.dx_mas, 0.0)) * mas
        dy = np.where(t > self.mjd_tai[np.isfinite(self.dy_mas)][-1], 0.0, col(self.dy_mas, 0.0)) * mas
        return EopValues(ut1_tai + dat, ut1_tai, rate, col(self.xp_arcsec, 0.0) * ARCSEC_RAD,
                         col(self.yp_arcsec, 0.0) * ARCSEC_RAD, dx, dy, beyond)


def _warn_extrapolation(source: str, end_mjd_utc: float) -> None:
    warn_once(f"epoch past the end (UTC MJD {end_mjd_utc:.0f}) of the IERS EOP table {source}: holding the "
              "last UT1-UTC and polar motion (UT1 error grows ~1 ms/day; upgrade astropy-iers-data)",
              EopExtrapolationWarning)


@functools.lru_cache(maxsize=None)
def eop_table() -> EopTable:
    """The ``finals2000A.all`` bundled in ``astropy-iers-data`` (parsed once per process, ~0.1 s)."""
    import astropy_iers_data  # data-only package: file paths, no network

    return EopTable.from_finals2000a(astropy_iers_data.IERS_A_FILE)


# --------------------------------------------------------------------------------------------
# Rotations
# --------------------------------------------------------------------------------------------
def celestial_to_terrestrial_matrix(tt_jd1: Any, tt_jd2: Any, ut1_jd1: Any, ut1_jd2: Any, xp_rad: Any,
                                    yp_rad: Any, dx_rad: Any = 0.0, dy_rad: Any = 0.0):
    """GCRS -> ITRS rotation from explicit EOP (IAU 2006/2000A, CIO based); (3, 3) or (M, 3, 3).

    Returns ``(M, era_rad, W, Q)``: the matrix, the Earth rotation angle and the polar-motion and
    celestial-to-intermediate factors (``M = W R3(era) Q``), all vectorised over the inputs.
    """
    tt1, tt2 = np.asarray(tt_jd1, dtype=float), np.asarray(tt_jd2, dtype=float)
    x, y = erfa.bpn2xy(erfa.pnm06a(tt1, tt2))
    x = x + np.asarray(dx_rad, dtype=float)
    y = y + np.asarray(dy_rad, dtype=float)
    q = erfa.c2ixys(x, y, erfa.s06(tt1, tt2, x, y))
    era = erfa.era00(np.asarray(ut1_jd1, dtype=float), np.asarray(ut1_jd2, dtype=float))
    w = erfa.pom00(np.asarray(xp_rad, dtype=float), np.asarray(yp_rad, dtype=float), erfa.sp00(tt1, tt2))
    return erfa.c2tcio(q, era, w), era, w, q


@dataclass(frozen=True)
class EarthRotation:
    """The GCRS -> ITRS rotation at some epochs and its time derivative.

    ``matrix`` (…, 3, 3): ``r_itrs = matrix @ r_gcrs``; ``rate`` (…, 3, 3): d matrix / dt per SI
    second; ``era_rad`` and ``omega_rad_s`` (…): Earth rotation angle and its rate; ``eop``: the
    interpolated parameters used.
    """

    matrix: np.ndarray
    rate: np.ndarray
    era_rad: np.ndarray
    omega_rad_s: np.ndarray
    eop: EopValues


def ut1_jd(epochs: Epochs, table: EopTable | None = None) -> tuple[np.ndarray, np.ndarray]:
    """UT1 two-part Julian dates of ``epochs``: ``UT1 = TAI + (UT1 - TAI)`` from the IERS table."""
    eop = (table or eop_table()).at(epochs.tai_mjd)
    return epochs.tai_jd1.copy(), epochs.tai_jd2 + eop.ut1_minus_tai_s / SECONDS_PER_DAY


def earth_rotation(epochs: Epochs, table: EopTable | None = None) -> EarthRotation:
    """GCRS -> ITRS rotation (and its rate) at ``epochs`` with EOP from the IERS table."""
    eop = (table or eop_table()).at(epochs.tai_mjd)
    tt1, tt2 = epochs.tt_jd()
    ut1_1, ut1_2 = epochs.tai_jd1, epochs.tai_jd2 + eop.ut1_minus_tai_s / SECONDS_PER_DAY
    mat, era, w, q = celestial_to_terrestrial_matrix(tt1, tt2, ut1_1, ut1_2, eop.xp_rad, eop.yp_rad,
                                                     eop.dx_rad, eop.dy_rad)
    omega = ERA_RATE_RAD_S * eop.ut1_rate
    c, s = np.cos(era), np.sin(era)
    zero = np.zeros_like(era)
    # d/dt of the passive R3(era) = [[c, s, 0], [-s, c, 0], [0, 0, 1]].
    d_r3 = np.stack([np.stack([-s, c, zero], -1), np.stack([-c, -s, zero], -1),
                     np.stack([zero, zero, zero], -1)], -2) * omega[..., None, None]
    return EarthRotation(mat, w @ d_r3 @ q, era, omega, eop)


def gcrs_to_itrs_matrix(epochs: Epochs, table: EopTable | None = None) -> np.ndarray:
    """GCRS -> ITRS rotation at ``epochs``: (3, 3) or (M, 3, 3)."""
    return earth_rotation(epochs, table).matrix


def _rows(states: Any, epochs: Epochs, name: str) -> np.ndarray:
    x = as_states(states, name=name)
    try:
        lead = np.broadcast_shapes(x.shape[:-1], epochs.shape)
    except ValueError:
        raise ValueError(f"{name} with {x.shape[:-1] or 'one'} rows and epochs of shape {epochs.shape} do not "
                         "broadcast (give one epoch, or one epoch per state)") from None
    return np.broadcast_to(x, lead + (6,))


def gcrs_to_itrs_state(states_gcrs_km: Any, epochs: Epochs, rotation: EarthRotation | None = None) -> np.ndarray:
    """Geocentric GCRS states (km, km/s) -> ITRS states: ``r' = M r``, ``v' = M v + dM/dt r``.

    Shapes: states (6,) or (N, 6) against epochs () or (N,); pass ``rotation`` to reuse one.
    """
    x = _rows(states_gcrs_km, epochs, "states_gcrs_km")
    rot = rotation or earth_rotation(epochs)
    r = apply_matrix(rot.matrix, x[..., :3])
    v = apply_matrix(rot.matrix, x[..., 3:]) + apply_matrix(rot.rate, x[..., :3])
    return np.concatenate([r, v], -1)


def itrs_to_gcrs_state(states_itrs_km: Any, epochs: Epochs, rotation: EarthRotation | None = None) -> np.ndarray:
    """ITRS states (km, km/s) -> geocentric GCRS states; inverse of :func:`gcrs_to_itrs_state`.

    ``r = M^T r'``, ``v = M^T (v' - dM/dt M^T r')``.
    """
    x = _rows(states_itrs_km, epochs, "states_itrs_km")
    rot = rotation or earth_rotation(epochs)
    r = apply_matrix_t(rot.matrix, x[..., :3])
    v = apply_matrix_t(rot.matrix, x[..., 3:] - apply_matrix(rot.rate, r))
    return np.concatenate([r, v], -1)


# --------------------------------------------------------------------------------------------
# Sites
# --------------------------------------------------------------------------------------------
def geodetic_to_itrs_km(lat_deg: Any, lon_deg: Any, h_m: Any) -> np.ndarray:
    """WGS-84 geodetic (deg, deg east, m above the ellipsoid) -> ITRS position, km (``erfa.gd2gc``)."""
    xyz_m = erfa.gd2gc(1, np.radians(np.asarray(lon_deg, dtype=float)),
                       np.radians(np.asarray(lat_deg, dtype=float)), np.asarray(h_m, dtype=float))
    return xyz_m / 1000.0


def site_itrs_km(site: Site) -> np.ndarray:
    """ITRS position of a WGS-84 :class:`~hpgm_ros.astro.frames.Site`, km, (3,)."""
    return geodetic_to_itrs_km(site.lat_deg, site.lon_deg, site.h_m)
