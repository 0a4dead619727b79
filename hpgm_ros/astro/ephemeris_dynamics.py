"""Ephemeris dynamics: Earth, Moon and Sun (+ Earth zonals, + SRP) in GCRS axes, for the batch propagator.

Frame: geocentric, non-rotating, GCRS axes (ICRF-aligned), Earth's centre at the origin.
The Moon and the Sun move on JPL DE421 (:mod:`hpgm_ros.astro.ephemeris`); since the origin
accelerates, the equations include the indirect terms (the Earth's own acceleration by the
Moon and the Sun, subtracted):

    r'' = - GM_E r / |r|^3
          - GM_M [ (r - r_M) / |r - r_M|^3 + r_M / |r_M|^3 ]
          - GM_S [ (r - r_S) / |r - r_S|^3 + r_S / |r_S|^3 ]
          + a_zonal (J2, J3, J4; optional) + a_SRP (optional)

* GM values (km^3/s^2) are DE421's own (Folkner, Williams & Boggs 2008, IPN Progress Report
  42-178, Table 2): Earth 398600.436233, Moon 4902.800076, Sun 132712440040.944
  (:data:`hpgm_ros.astro.ephemeris.DE421_GM_KM3_S2`), consistent with the file's orbits.
* Earth's zonal harmonics (``j2``, ``j3``, ``j4``): J2 = 1.0826359e-3 with a_E = 6378.1366 km
  (IERS Conventions 2010, Table 1.1); J3 = -2.5324e-6, J4 = -1.6199e-6 from EGM2008
  (:data:`J3_EARTH`, :data:`J4_EARTH`).  Potential ``-GM/r sum_n J_n (a_E/r)^n P_n(sin phi)``
  with ``sin phi = p . r / |r|`` about the pole ``p`` (:func:`zonal_coefficients`).  Default
  ``pole="cip"``: the Celestial Intermediate Pole in GCRS at the model's epoch (IAU 2006/2000A,
  ``erfa.xy06``), held fixed.  Its error: the pole moves by precession (~0.055 arcsec/day) and
  nutation (the 13.7-day and 183-day terms, <= ~0.6 arcsec; the 18.6-year term ~9 arcsec over
  9 years), so over a month from the epoch the axis is off by ~2 arcsec (~1e-5 rad: relative
  error ~1e-5 of the zonal terms); polar motion (ITRS pole vs CIP, <= ~0.5 arcsec) is ignored.
  ``pole="gcrs-z"`` takes the GCRS z axis (off the CIP by ~0.14 deg in 2025, ~0.2 deg in 2035).
  The J2 term is ~1e-3 of central gravity at 1 Earth radius and falls as r^-4 (~1e-9 of it at
  lunar distance); J3 and J4 are ~1e-3 of J2 and fall faster still.
* Solar radiation pressure (``area_to_mass_m2_kg`` > 0, a float or one per particle):
  cannonball model ``nu Cr (A/m) P_1AU (1 AU / |r - r_S|)^2`` along ``(r - r_S) / |r - r_S|``
  (away from the Sun) with P_1AU = 1361 W m^-2 / c (IAU 2015 Resolution B3 nominal solar
  irradiance; 4.54e-6 N/m^2; for A/m = 0.027 m^2/kg and Cr = 1, 1.226e-10 km/s^2 at 1 AU).
  ``nu`` is the lit fraction of the Sun's disc (``shadow=True``): the conical shadow model of
  Montenbruck & Gill, *Satellite Orbits* (2000), sec. 3.4.2 (umbra, penumbra as the overlap of
  the two discs, annular phase), for the Earth (sphere of 6378.1366 km) and the Moon (1737.4 km)
  with the Sun of 695700 km (IAU 2015 B3); the two fractions multiply (exact unless both bodies
  cover the Sun at once).  The Sun's position is geometric (no light time: < 20 arcsec of
  direction).  SRP has the form of the Sun's direct term, so it enters as a per-particle direct
  coefficient ``GM_S - nu Cr (A/m) P AU^2``; without shadow and with one ratio this is the
  reduced GM of the Sun, as before.
* Time: TDB.  Integration time is nondimensional seconds-from-``epoch_jd_tdb`` / T, lengths
  over L (the CR3BP units of :data:`hpgm_ros.astro.constants.EARTH_MOON`: L = 384400 km,
  T = 375190.26 s), so rtol/atol mean the same as for the CR3BP propagator.

Variational equations: Phi' = [[0, I], [G, 0]] Phi with the analytic gravity gradient
``G = sum_b GM_b (3 d_b d_b^T / |d_b|^5 - I / |d_b|^3)`` (d_b = r - r_b; the indirect terms
do not depend on r) plus the zonal Hessian and the SRP term's gradient at fixed lit fraction
(``nu`` times the cannonball gradient: the shadow function is not differentiable at the
shadow edges, and its slope across the penumbra, which a particle crosses in minutes, is left
out of the STM).  ``amr_partial=True`` adds the column ``S = d x / d (A/m)`` (per m^2/kg):
``S' = [[0, I], [G, 0]] S + [0, d a_SRP / d (A/m)]``, ``S(t0) = 0``.  A per-particle ratio
rides through the integrator as a constant row of the state block
(:attr:`hpgm_ros.astro.dynamics.SoARHS.n_param_rows`).

The Moon and Sun positions inside the right-hand side come from a per-span Chebyshev fit
(:class:`hpgm_ros.astro.ephemeris.SpanInterpolant`, checked against the file to 1 m by
default) because every particle has its own time; ``bodies="jplephem"`` evaluates the file
directly instead (~100x slower for 10^5 distinct times; kept for checks).
"""
from __future__ import annotations

import copy
from typing import Any

import numpy as np

from .constants import EARTH_MOON
from .dynamics import (
    EARTH_RADIUS_ND,
    MOON_RADIUS_ND,
    PropagationResult,
    SoARHS,
    propagate_with,
)
from .dynamics import (
    as_batch as _as_batch,
)
from .dynamics import (
    stm_gradient_rows as _stm_gradient_rows,
)
from .ephemeris import DE421_GM_KM3_S2, SECONDS_PER_DAY, Ephemeris, SpanInterpolant, cached_span_interpolant, de421

__all__ = [
    "LENGTH_UNIT_KM",
    "TIME_UNIT_S",
    "VELOCITY_UNIT_KM_S",
    "J2_EARTH",
    "J2_EARTH_RADIUS_KM",
    "J3_EARTH",
    "J4_EARTH",
    "POLES",
    "SUN_RADIUS_KM",
    "lit_fraction",
    "zonal_coefficients",
    "zonal_potential",
    "cip_pole_gcrs",
    "SOLAR_PRESSURE_1AU_N_M2",
    "AU_KM",
    "EphemerisRHS",
    "ephemeris_rhs",
    "ephemeris_jacobian",
    "propagate",
]

#: Integration units: the CR3BP's (lengths / L, times / T), GCRS axes, Earth centre.
LENGTH_UNIT_KM = EARTH_MOON.length_km
TIME_UNIT_S = EARTH_MOON.time_s
VELOCITY_UNIT_KM_S = EARTH_MOON.velocity_km_s
#: Earth's dynamical form factor and its reference radius (IERS Conventions 2010, Table 1.1).
J2_EARTH = 1.0826359e-3
J2_EARTH_RADIUS_KM = 6378.1366
#: Earth's J3 and J4 from the EGM2008 normalised coefficients (Pavlis et al. 2012, J. Geophys.
#: Res. 117, B04406; the model of IERS Conventions 2010, sec. 6.1): C30 = 9.57161207093473e-7,
#: C40 = 5.39965866638991e-7; J_n = -sqrt(2 n + 1) C_n0 (unnormalised, reference radius
#: 6378.1363 km, used here with :data:`J2_EARTH_RADIUS_KM`: 0.3 m apart, ~1e-7 relative).
J3_EARTH = -np.sqrt(7.0) * 9.57161207093473e-7
J4_EARTH = -3.0 * 5.39965866638991e-7
#: Astronomical unit, km (IAU 2012 Resolution B2).
AU_KM = 149597870.7
#: Solar radiation pressure at 1 AU, N/m^2: 1361 W/m^2 (IAU 2015 B3) / c.
SOLAR_PRESSURE_1AU_N_M2 = 1361.0 / 299792458.0
#: Radii of the shadow model, km: the nominal solar radius (IAU 2015 Resolution B3), the
#: Earth's equatorial radius (IERS 2010, as :data:`J2_EARTH_RADIUS_KM`; a sphere: the polar
#: flattening moves the shadow edge by < 21 km) and the Moon's mean radius (IAU WGCCRE).
SUN_RADIUS_KM = 695700.0
EARTH_SHADOW_RADIUS_KM = J2_EARTH_RADIUS_KM
MOON_SHADOW_RADIUS_KM = 1737.4
#: Zonal axis choices (``pole=``): the CIP at the model's epoch or the GCRS z axis.
POLES = ("cip", "gcrs-z")

_ZONAL_J = {2: J2_EARTH, 3: J3_EARTH, 4: J4_EARTH}
# Legendre polynomials P_n(u) = sum_k c_k u^k, as {k: c_k}.
_LEGENDRE = {2: {0: -0.5, 2: 1.5}, 3: {1: -1.5, 3: 2.5}, 4: {0: 3.0 / 8.0, 2: -30.0 / 8.0, 4: 35.0 / 8.0}}


def zonal_coefficients(degrees, gm_nd: float, radius_nd: float) -> np.ndarray:
    """Polynomial coefficients ``(3, 5, 5)`` of the zonal terms of degrees 2-4 (rows 0-2; zero
    when absent), in powers ``u^0 .. u^4`` of ``u = z_b / r`` (``z_b`` along the pole).

    The potential of degree n is ``U_n = -GM J_n R^n r^-(n+1) P_n(z_b / r) = sum_k K_k z_b^k r^-m``
    with ``K_k = -GM J_n R^n c_k``, ``m = n + 1 + k``; its gradient and Hessian are, with
    ``s = 1 / r`` and the five polynomials ``qA = sum K m u^k``, ``qB = sum K k u^(k-1)``,
    ``qD = sum K m (m + 2) u^k``, ``qE = sum K k m u^(k-1)``, ``qF = sum K k (k - 1) u^(k-2)``
    (rows 0-4 of each degree's block):

        grad U_n = s^(n+2) qB p - s^(n+3) qA r
        hess U_n = -s^(n+3) qA I + s^(n+5) qD r r^T - s^(n+4) qE (p r^T + r p^T) + s^(n+3) qF p p^T
    """
    c = np.zeros((3, 5, 5))
    for n in degrees:
        if n not in _LEGENDRE:
            raise ValueError(f"zonal degrees are 2, 3 and 4, got {n}")
        for k, ck in _LEGENDRE[n].items():
            K = -gm_nd * _ZONAL_J[n] * radius_nd**n * ck
            m = n + 1 + k
            c[n - 2, 0, k] += K * m
            c[n - 2, 2, k] += K * m * (m + 2)
            if k >= 1:
                c[n - 2, 1, k - 1] += K * k
                c[n - 2, 3, k - 1] += K * k * m
            if k >= 2:
                c[n - 2, 4, k - 2] += K * k * (k - 1)
    return c


def cip_pole_gcrs(jd_tt: float) -> np.ndarray:
    """Unit vector (3,) of the Celestial Intermediate Pole in GCRS axes at ``jd_tt`` (IAU
    2006/2000A precession-nutation, ``erfa.xy06``; TDB may be given for TT: < 2 ms apart)."""
    import erfa

    x, y = erfa.xy06(float(jd_tt), 0.0)
    return np.array([x, y, np.sqrt(1.0 - x * x - y * y)])


class _EphWorkspace:
    """Scratch space for blocks of up to ``nmax`` particles.

    Flat buffers: the (rows, n) prefix views stay C-contiguous (BLAS outputs need that).
    """

    _VEC = ("r2", "dm2", "ds2", "ce", "cm", "cs", "t0", "t1")
    _STM = ("g0", "g1", "g2", "g3", "g4", "g5", "p5", "w", "q")

    def __init__(self, nmax: int, stm: bool, n_basis: int, ncol: int = 6):
        for name in self._VEC + (self._STM if stm else ()):
            setattr(self, name, np.empty(nmax))
        self.r1min = np.empty(nmax)
        self.r2min = np.empty(nmax)
        self._flat = {name: np.empty(rows * nmax) for name, rows in
                      (("bodies", 9), ("basis", max(n_basis, 2)), ("D", 3), ("E", 3), ("T3", 3))}
        self._rows = {"bodies": 9, "basis": max(n_basis, 2), "D": 3, "E": 3, "T3": 3}
        self.stm_tmp = np.empty((ncol, nmax)) if stm else None
        self.ncol = ncol
        self.zonal = None                                # (B, A) or (B, A, D, E, F) of the last call
        self.srp_unit = np.empty(nmax)                   # lit fraction x d(coefficient)/d(AMR), per particle

    def block(self, name: str, n: int) -> np.ndarray:
        rows = self._rows[name]
        return self._flat[name][: rows * n].reshape(rows, n)


class EphemerisRHS(SoARHS):
    """Earth + Moon + Sun point masses (+ zonal harmonics, + SRP) as a :class:`SoARHS`, nondim GCRS.

    Parameters
    ----------
    epoch_jd_tdb : float
        Julian date (TDB) of integration time 0.
    ephemeris : Ephemeris, optional
        Default: the shared DE421 reader.
    j2, j3, j4 : bool
        Add Earth's zonal harmonics J2, J3, J4 (module docstring).
    pole : {"cip", "gcrs-z"} or array (3,)
        Zonal axis: the CIP at ``epoch_jd_tdb`` (default), the GCRS z axis, or a given unit vector.
    area_to_mass_m2_kg : float or array (N,)
        Cannonball SRP area-to-mass ratio, m^2/kg (0: no SRP); an (N,) array gives one per
        particle (then every propagation must carry exactly N particles).
    reflectivity_cr : float
        Radiation pressure coefficient Cr (1 = absorbing, 2 = perfect mirror).
    shadow : bool
        SRP scaled by the lit fraction of the Sun's disc (conical Earth and Moon shadows).
    gm_km3_s2 : dict, optional
        Override of the GM values (keys ``earth``, ``moon``, ``sun``), e.g. to switch bodies off.
    bodies : {"interpolant", "jplephem"}
        Moon/Sun positions from the per-span Chebyshev fit (default) or the file directly.
    interp_tol_km : float
        Error bound of the per-span fit (Moon and Sun), km.
    """

    time_dependent = True
    n_sensitivities = 1          # d x / d (area-to-mass ratio)

    def __init__(self, epoch_jd_tdb: float, *, ephemeris: Ephemeris | None = None, j2: bool = False,
                 j3: bool = False, j4: bool = False, pole="cip",
                 area_to_mass_m2_kg=0.0, reflectivity_cr: float = 1.0, shadow: bool = True,
                 gm_km3_s2: dict | None = None, bodies: str = "interpolant",
                 interp_tol_km: float = 1e-3):
        if bodies not in ("interpolant", "jplephem"):
            raise ValueError(f"bodies must be 'interpolant' or 'jplephem', got {bodies!r}")
        if not (float(reflectivity_cr) >= 0 and np.isfinite(reflectivity_cr)):
            raise ValueError("area_to_mass_m2_kg and reflectivity_cr must be >= 0")
        self.epoch_jd_tdb = float(epoch_jd_tdb)
        self.ephemeris = ephemeris or de421()
        self.ephemeris.check_coverage(self.epoch_jd_tdb)
        gm = dict(DE421_GM_KM3_S2)
        if gm_km3_s2:
            unknown = set(gm_km3_s2) - set(gm)
            if unknown:
                raise ValueError(f"unknown bodies in gm_km3_s2: {sorted(unknown)}")
            gm.update(gm_km3_s2)
        self.gm_km3_s2 = gm
        k = TIME_UNIT_S**2 / LENGTH_UNIT_KM**3
        self.gm_e, self.gm_m, self.gm_s = gm["earth"] * k, gm["moon"] * k, gm["sun"] * k
        self.reflectivity_cr = float(reflectivity_cr)
        # SRP per unit area-to-mass ratio, as a (negative) GM of the Sun's direct term:
        # Cr P AU^2 (m^2/kg x N/m^2 = m/s^2, x 1e-3 -> km/s^2), nondim.
        self.srp_unit_nd = self.reflectivity_cr * SOLAR_PRESSURE_1AU_N_M2 * 1e-3 * AU_KM**2 * k
        self.shadow = bool(shadow)
        self.shadow_radii_nd = (SUN_RADIUS_KM / LENGTH_UNIT_KM, EARTH_SHADOW_RADIUS_KM / LENGTH_UNIT_KM,
                                MOON_SHADOW_RADIUS_KM / LENGTH_UNIT_KM)
        self._set_area_to_mass(area_to_mass_m2_kg)
        self.j2 = bool(j2)
        self.zonal_degrees = tuple(n for n, on in ((2, j2), (3, j3), (4, j4)) if on)
        if isinstance(pole, str):
            if pole not in POLES:
                raise ValueError(f"pole must be one of {POLES} or a unit vector, got {pole!r}")
            p = cip_pole_gcrs(self.epoch_jd_tdb) if pole == "cip" else np.array([0.0, 0.0, 1.0])
            self.pole_name = pole
        else:
            p = np.asarray(pole, dtype=float).reshape(3)
            if not abs(np.linalg.norm(p) - 1.0) < 1e-9:
                raise ValueError("a pole vector must be a unit vector")
            self.pole_name = "given"
        self.pole = p
        self.zonal_coef = zonal_coefficients(self.zonal_degrees, self.gm_e,
                                             J2_EARTH_RADIUS_KM / LENGTH_UNIT_KM)
        self.bodies = bodies
        self.interp_tol_km = float(interp_tol_km)
        self.interp: SpanInterpolant | None = None

    def _set_area_to_mass(self, area_to_mass_m2_kg) -> None:
        amr: Any  # float, or an (N,) array per particle
        if np.ndim(area_to_mass_m2_kg) == 0:
            amr = float(area_to_mass_m2_kg)
            per_particle = False
        else:
            amr = np.array(area_to_mass_m2_kg, dtype=float)
            if amr.ndim != 1 or amr.size == 0:
                raise ValueError(f"area_to_mass_m2_kg must be a float or an (N,) array, got shape {amr.shape}")
            per_particle = True
        if not (np.all(np.asarray(amr) >= 0.0) and np.all(np.isfinite(amr))):
            raise ValueError("area_to_mass_m2_kg and reflectivity_cr must be >= 0 (and finite)")
        self.area_to_mass_m2_kg = amr
        self.per_particle_amr = per_particle
        self.n_param_rows = 1 if per_particle else 0
        # SRP on when any particle has area: per-particle ratios always run the SRP terms.
        self.srp = per_particle or amr > 0.0
        # The scalar case without shadow folds SRP into the Sun's direct GM (as it always did).
        srp = self.reflectivity_cr * (0.0 if per_particle else amr) * SOLAR_PRESSURE_1AU_N_M2 * 1e-3 * AU_KM**2
        self.srp_km3_s2 = srp
        self.gm_s_direct = (self.gm_km3_s2["sun"] - srp) * TIME_UNIT_S**2 / LENGTH_UNIT_KM**3

    def with_area_to_mass(self, area_to_mass_m2_kg) -> "EphemerisRHS":
        """A copy with another area-to-mass ratio (m^2/kg, float or (N,)); shares the ephemeris
        and the fits."""
        new = copy.copy(self)
        new._set_area_to_mass(area_to_mass_m2_kg)
        return new

    def with_zonal_degrees(self, degrees) -> "EphemerisRHS":
        """A copy with other Earth zonal harmonics (degrees among 2, 3, 4; empty for none); shares
        the ephemeris and the fits (the orbit fit's consider analysis of an omitted J2)."""
        degrees = tuple(sorted(set(int(n) for n in degrees)))
        new = copy.copy(self)
        new.zonal_coef = zonal_coefficients(degrees, self.gm_e, J2_EARTH_RADIUS_KM / LENGTH_UNIT_KM)
        new.zonal_degrees = degrees
        new.j2 = 2 in degrees
        return new

    def param_rows(self, n_particles: int) -> np.ndarray:
        """The per-particle area-to-mass row (1, N) (m^2/kg) carried through the integrator."""
        if not self.per_particle_amr:
            return np.empty((0, n_particles))
        if self.area_to_mass_m2_kg.size != n_particles:
            raise ValueError(f"the model has {self.area_to_mass_m2_kg.size} per-particle area-to-mass "
                             f"ratios for {n_particles} particles")
        return self.area_to_mass_m2_kg[None, :]

    def describe(self) -> dict:
        """The forces as a JSON-able dict (zonal degrees, pole, SRP)."""
        amr = self.area_to_mass_m2_kg
        return {"zonal_degrees": list(self.zonal_degrees), "pole": self.pole_name,
                "area_to_mass_m2_kg": (float(np.mean(amr)) if self.per_particle_amr else amr),
                "per_particle_area_to_mass": self.per_particle_amr,
                "reflectivity_cr": self.reflectivity_cr, "shadow": "conical Earth+Moon" if self.shadow else "none"}

    # ---- SoARHS interface ----
    def prepare(self, t0: float, t_end: float) -> None:
        # Check the whole span first: the error names the range, before any step is taken.
        self.ephemeris.check_coverage(self.epoch_jd_tdb,
                                      np.array([t0, t_end]) * TIME_UNIT_S / SECONDS_PER_DAY)
        if self.bodies == "interpolant":
            it = self.interp
            lo, hi = min(t0, t_end), max(t0, t_end)
            if it is None or lo < it.t_lo or hi > it.t_hi:
                # The indirect term is fitted with the bodies, to 1e-13 (nondim acceleration,
                # ~4e-16 km/s^2; the Sun's term is ~2.2, so that is ~5e-14 relative). The fit of
                # a span is shared by every model of the same kernel, epoch and GMs (a filter
                # re-propagates the same spans between observations many times): the same
                # numbers as a new fit, bit for bit (ephemeris.cached_span_interpolant).
                gm_m, gm_s = self.gm_m, self.gm_s
                self.interp = cached_span_interpolant(
                    self.ephemeris, self.epoch_jd_tdb, lo, hi, time_unit_s=TIME_UNIT_S,
                    length_unit_km=LENGTH_UNIT_KM, tol_km=self.interp_tol_km,
                    derived=(lambda v: _earth_acceleration(v / LENGTH_UNIT_KM, gm_m, gm_s), 1e-13),
                    derived_key=("earth_acceleration", gm_m, gm_s, 1e-13))

    def workspace(self, nmax: int, stm: bool, ncol: int = 6):
        deg = self.interp.degree + 1 if self.interp is not None else 2
        return _EphWorkspace(nmax, stm, deg, ncol)

    def earth_acceleration(self, bodies_nd):
        """The Earth's acceleration by the Moon and the Sun, nondim, (3, m), from the (6, m)
        nondim Moon/Sun positions: GM_M r_M / |r_M|^3 + GM_S r_S / |r_S|^3 (the indirect term)."""
        return _earth_acceleration(bodies_nd, self.gm_m, self.gm_s)

    def body_positions(self, t, out, basis=None):
        """Rows 0-2 Moon, 3-5 Sun (nondim positions), 6-8 the Earth's acceleration by them
        (nondim), at nondim TDB times ``t`` (n,), into ``out`` (9, n)."""
        if self.bodies == "interpolant":
            return self.interp.positions(t, out, basis)
        out[:6] = self.ephemeris.moon_sun_gcrs_km(self.epoch_jd_tdb, t * TIME_UNIT_S)
        out[:6] /= LENGTH_UNIT_KM
        out[6:9] = self.earth_acceleration(out[:6])
        return out

    def lit_fraction(self, states_nd, t_nd) -> np.ndarray:
        """Fraction (N,) of the solar disc seen from nondim GCRS positions at nondim TDB times
        (1 = full Sun; Earth and Moon conical shadows, :func:`lit_fraction`)."""
        arr = np.atleast_2d(np.asarray(states_nd, dtype=float))
        n = arr.shape[0]
        t = np.broadcast_to(np.asarray(t_nd, dtype=float), (n,)).copy()
        self.prepare(float(t.min()), float(t.max()))
        B = self.body_positions(t, np.empty((9, n)), np.empty((max(self.interp.degree + 1, 2), n))
                                if self.interp is not None else None)
        R = arr[:, :3].T
        return _lit_fraction_bodies(self, R, R - B[0:3], R - B[3:6])

    def __call__(self, t, Y, out, ws, n, stm):
        _eph_rhs_soa(self, t, Y, out, ws, n, stm)

    def compiled(self):
        """``(kind, params, coef)`` of the compiled twin (backend ``numba``; after ``prepare``)."""
        from .dynamics_jit import KIND_EPHEMERIS, ephemeris_params
        return (KIND_EPHEMERIS, *ephemeris_params(self))


def _earth_acceleration(bodies_nd, gm_m: float, gm_s: float):
    """:meth:`EphemerisRHS.earth_acceleration` of given nondim GMs (a function of its arguments
    only, so a cached span fit cannot depend on a model it was not keyed on)."""
    m, s = bodies_nd[0:3], bodies_nd[3:6]
    return gm_m * m / np.sum(m * m, axis=0) ** 1.5 + gm_s * s / np.sum(s * s, axis=0) ** 1.5


def lit_fraction(s, e, body_radius, sun_radius, s2=None, e2=None):
    """Fraction of the Sun's disc visible past one spherical body (the conical shadow model of
    Montenbruck & Gill, *Satellite Orbits*, 2000, sec. 3.4.2), vectorised.

    ``s`` (3, n): body -> object, ``e`` (3, n): Sun -> object (any one length unit, also for the
    radii; ``s2``/``e2`` their squared norms when known).  With the apparent radii
    ``a = asin(R_sun / |e|)`` (Sun), ``b = asin(R_body / |s|)`` and the angle ``c`` between the
    directions to their centres: 1 when ``c >= a + b``, 0 in the umbra (``c <= b - a``),
    ``1 - b^2 / a^2`` when the body is inside the disc (annular), else ``1 - A / (pi a^2)`` with
    ``A`` the area of the overlap of the two discs.  The lit test ``cos c <= cos(a + b)`` needs
    no trigonometry, so only objects near a shadow pay for it.
    """
    s = np.asarray(s, dtype=float)
    e = np.asarray(e, dtype=float)
    s2 = s[0] * s[0] + s[1] * s[1] + s[2] * s[2] if s2 is None else s2
    e2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2] if e2 is None else e2
    sn = np.sqrt(s2)
    en = np.sqrt(e2)
    cosc = s[0] * e[0] + s[1] * e[1] + s[2] * e[2]
    cosc /= sn * en
    sa = np.minimum(sun_radius / en, 1.0)
    sb = np.minimum(body_radius / sn, 1.0)
    # cos(a + b) = cos a cos b - sin a sin b; c < a + b  <=>  cos c > cos(a + b).
    near = cosc > np.sqrt((1.0 - sa * sa) * (1.0 - sb * sb)) - sa * sb
    nu = np.ones(s.shape[1])
    if not near.any():
        return nu
    a = np.arcsin(sa[near])
    b = np.arcsin(sb[near])
    c = np.arccos(np.clip(cosc[near], -1.0, 1.0))
    v = np.ones(a.size)
    umbra = c <= b - a
    annular = (c <= a - b) & ~umbra
    partial = (c < a + b) & ~umbra & ~annular
    v[umbra] = 0.0
    v[annular] = 1.0 - (b[annular] / a[annular]) ** 2
    if partial.any():
        aa, bb, cc = a[partial], b[partial], c[partial]
        x = (cc * cc + aa * aa - bb * bb) / (2.0 * cc)
        y = np.sqrt(np.maximum(aa * aa - x * x, 0.0))
        area = (aa * aa * np.arccos(np.clip(x / aa, -1.0, 1.0))
                + bb * bb * np.arccos(np.clip((cc - x) / bb, -1.0, 1.0)) - cc * y)
        v[partial] = np.clip(1.0 - area / (np.pi * aa * aa), 0.0, 1.0)
    nu[near] = v
    return nu


def _lit_fraction_bodies(m, R, D, E, r2=None, dm2=None, ds2=None):
    """Lit fraction past the Earth and the Moon (their product; nondim vectors (3, n))."""
    r_sun, r_earth, r_moon = m.shadow_radii_nd
    nu = lit_fraction(R, E, r_earth, r_sun, r2, ds2)
    nu *= lit_fraction(D, E, r_moon, r_sun, dm2, ds2)
    return nu


def _eph_rhs_soa(m, t, Y, out, ws, n, stm):
    """Ephemeris (+ variational) derivative of a structure-of-arrays block, in place."""
    B = m.body_positions(t, ws.block("bodies", n), ws.block("basis", n))
    R = Y[0:3]
    t0, t1 = ws.t0[:n], ws.t1[:n]
    D = np.subtract(R, B[0:3], out=ws.block("D", n))     # r - r_M
    E = np.subtract(R, B[3:6], out=ws.block("E", n))     # r - r_S
    r2 = _norm2(R, ws.r2[:n], t0)
    np.minimum(ws.r1min[:n], r2, out=ws.r1min[:n])
    dm2 = _norm2(D, ws.dm2[:n], t0)
    np.minimum(ws.r2min[:n], dm2, out=ws.r2min[:n])
    ds2 = _norm2(E, ws.ds2[:n], t0)
    ce = _inv_cube(r2, m.gm_e, ws.ce[:n])                # GM_E / r^3
    cm = _inv_cube(dm2, m.gm_m, ws.cm[:n])
    sens = stm and ws.ncol > 6                           # d x / d AMR column wanted
    if m.srp and (m.shadow or m.per_particle_amr) or sens:
        # a_SRP = nu Cr (A/m) P AU^2 (r - r_S) / |r - r_S|^3: the Sun's direct coefficient becomes
        # (GM_S - nu k AMR) / |e|^3 per particle (nu: lit fraction, k: srp_unit_nd).
        nu = _lit_fraction_bodies(m, R, D, E, r2, dm2, ds2) if m.shadow else np.ones(n)
        amr = Y[-1] if m.per_particle_amr else m.area_to_mass_m2_kg
        unit = ws.srp_unit[:n]
        np.multiply(nu, m.srp_unit_nd, out=unit)        # nu k
        cs = np.multiply(unit, amr, out=ws.cs[:n])
        np.subtract(m.gm_s, cs, out=cs)
        e3 = np.sqrt(ds2)
        e3 *= ds2
        cs /= e3
        unit /= e3                                       # nu k / |e|^3 = d(a_SRP)/d(AMR) per unit e
    else:
        cs = _inv_cube(ds2, m.gm_s_direct, ws.cs[:n])
    np.copyto(out[0:3], Y[3:6])
    A = out[3:6]
    T3 = ws.block("T3", n)
    # a = -(ce r + cm d + cs e) - a_Earth(t)
    np.multiply(R, ce, out=A)
    np.multiply(D, cm, out=T3)
    A += T3
    np.multiply(E, cs, out=T3)
    A += T3
    A += B[6:9]
    np.negative(A, out=A)
    if m.zonal_degrees:
        _zonal_accel(m, R, r2, A, ws, n, stm)
    if m.per_particle_amr:
        out[-1] = 0.0                                    # the parameter row is constant
    if not stm:
        return
    pos, d, e = R, D, E
    # Gravity gradient G = -(ce + cm + cs) I + 3 ce r r^T / r^2 + 3 cm d d^T / dm^2 + 3 cs e e^T / ds^2
    csum = np.add(ce, cm, out=t0)
    csum += cs
    np.divide(ce, r2, out=r2)                            # 3 c / |.|^2 (r2, dm2, ds2 reused)
    r2 *= 3.0
    np.divide(cm, dm2, out=dm2)
    dm2 *= 3.0
    np.divide(cs, ds2, out=ds2)
    ds2 *= 3.0
    fe, fm, fs = r2, dm2, ds2
    g = (ws.g0[:n], ws.g1[:n], ws.g2[:n], ws.g3[:n], ws.g4[:n], ws.g5[:n])
    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    for gk, (i, j) in zip(g, pairs, strict=True):
        np.multiply(pos[i], pos[j], out=gk)
        gk *= fe
        np.multiply(d[i], d[j], out=t1)
        t1 *= fm
        gk += t1
        np.multiply(e[i], e[j], out=t1)
        t1 *= fs
        gk += t1
        if i == j:
            gk -= csum
    if m.zonal_degrees:
        _zonal_gradient(m, pos, ws, g)
    ncol = ws.ncol
    dQ = _stm_gradient_rows(Y, out, g, ws.stm_tmp[:, :n], n, ncol)   # Phi' = [[0, I], [G, 0]] Phi
    if sens:
        # d/dt (d v / d AMR) += d a_SRP / d AMR = nu k e / |e|^3 (the forcing term).
        unit = ws.srp_unit[:n]
        for i in range(3):
            dQ[i, 6] += unit * e[i]


def _norm2(v, out, tmp):
    np.multiply(v[0], v[0], out=out)
    np.multiply(v[1], v[1], out=tmp)
    out += tmp
    np.multiply(v[2], v[2], out=tmp)
    out += tmp
    return out


def _inv_cube(s2, gm, out):
    """gm / |.|^3 from the squared norm ``s2``, into ``out``."""
    np.sqrt(s2, out=out)
    out *= s2
    np.divide(gm, out, out=out)
    return out


def _poly(c, u):
    """sum_j c[j] u^j (Horner), c of length 5."""
    acc = np.full_like(u, c[4])
    for j in (3, 2, 1, 0):
        acc *= u
        acc += c[j]
    return acc


def _zonal_terms(m, R, r2, stm):
    """``(gB, gA[, hD, hE, hF])``: grad U = gB p - gA r; hess U = -gA I + hD r r^T
    - hE (p r^T + r p^T) + hF p p^T (sums over the degrees, :func:`zonal_coefficients`)."""
    p = m.pole
    s = 1.0 / np.sqrt(r2)
    u = (p[0] * R[0] + p[1] * R[1] + p[2] * R[2]) * s
    gA = gB = hD = hE = hF = 0.0
    for n in m.zonal_degrees:
        c = m.zonal_coef[n - 2]
        sp = s ** (n + 2)
        gB = gB + sp * _poly(c[1], u)
        sp3 = sp * s
        gA = gA + sp3 * _poly(c[0], u)
        if stm:
            hF = hF + sp3 * _poly(c[4], u)
            hE = hE + sp3 * s * _poly(c[3], u)
            hD = hD + sp3 * s * s * _poly(c[2], u)
    return (gB, gA, hD, hE, hF) if stm else (gB, gA)


def _zonal_accel(m, R, r2, A, ws, n, stm):
    """Add the zonal acceleration gB p - gA r to ``A``; keep the terms in ``ws.zonal`` for the STM."""
    terms = _zonal_terms(m, R, r2, stm)
    gB, gA = terms[0], terms[1]
    p = m.pole
    for i in range(3):
        A[i] += gB * p[i] - gA * R[i]
    ws.zonal = terms


def _zonal_gradient(m, R, ws, g):
    """Add the zonal Hessian -gA I + hD r r^T - hE (p r^T + r p^T) + hF p p^T to ``g``."""
    _, gA, hD, hE, hF = ws.zonal
    p = m.pole
    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    for gk, (i, j) in zip(g, pairs, strict=True):
        gk += hD * R[i] * R[j] - hE * (p[i] * R[j] + R[i] * p[j]) + hF * (p[i] * p[j])
        if i == j:
            gk -= gA


def zonal_potential(m, states_nd) -> np.ndarray:
    """The zonal part of the Earth's potential (nondim, (N,)) at nondim GCRS positions: for
    checks of the acceleration, ``sum_n -GM J_n R^n r^-(n+1) P_n(z_b / r)``."""
    R = np.atleast_2d(np.asarray(states_nd, dtype=float))[:, :3].T
    r = np.sqrt(np.sum(R * R, axis=0))
    u = (m.pole @ R) / r
    Re = J2_EARTH_RADIUS_KM / LENGTH_UNIT_KM
    out = np.zeros(R.shape[1])
    for n in m.zonal_degrees:
        P = sum(ck * u**k for k, ck in _LEGENDRE[n].items())
        out += -m.gm_e * _ZONAL_J[n] * Re**n * P / r ** (n + 1)
    return out


# ---- array-of-structures helpers (tests, one-by-one baselines) ------------------------------
def _aos_eval(model: EphemerisRHS, states_nd, t_nd, stm: bool):
    arr, single = _as_batch(states_nd)
    n = arr.shape[0]
    t = np.broadcast_to(np.asarray(t_nd, dtype=float), (n,)).copy()
    model.prepare(float(t.min()), float(t.max()))
    ws = model.workspace(n, stm)
    ws.r1min[:] = np.inf
    ws.r2min[:] = np.inf
    D = (42 if stm else 6) + model.n_param_rows
    Y = np.empty((D, n))
    Y[:6] = arr.T
    if stm:
        Y[6:42] = np.eye(6).reshape(36, 1)
    if model.n_param_rows:
        Y[D - model.n_param_rows:] = model.param_rows(n)
    out = np.empty_like(Y)
    _eph_rhs_soa(model, t, Y, out, ws, n, stm)
    return out, single


def ephemeris_rhs(states_nd, t_nd, model: EphemerisRHS):
    """State derivative (N, 6) or (6,) of nondim GCRS states at nondim TDB times ``t_nd``."""
    out, single = _aos_eval(model, states_nd, t_nd, False)
    res = out[:6].T.copy()
    return res[0] if single else res


def ephemeris_jacobian(states_nd, t_nd, model: EphemerisRHS):
    """Analytic Jacobian d(rhs)/d(state), (N, 6, 6) or (6, 6), nondim."""
    out, single = _aos_eval(model, states_nd, t_nd, True)
    A = out[6:42].T.reshape(-1, 6, 6)                    # Phi' at Phi = I is A
    return A[0] if single else A


# Particles per vectorised block (``chunk_size`` default): smaller than the CR3BP's 16384
# because each particle carries ~120 doubles of buffers here (bodies, Chebyshev basis, three
# (3, n) blocks); on the 2-core test machine 2048-8192 ran 10-30 % faster than 16384 (noisy,
# shared machine).  Results agree to rounding for any value.
_DEFAULT_CHUNK = 4096
_DEFAULT_CHUNK_STM = 2048


def propagate(states_nd, t0_nd, t_out_nd, *, epoch_jd_tdb: float | None = None,
              model: EphemerisRHS | None = None, rtol: float = 1e-10, atol: float = 1e-12,
              stm: bool = False, earth_min_radius_nd: float = EARTH_RADIUS_ND,
              moon_min_radius_nd: float = MOON_RADIUS_ND, max_steps: int = 100_000,
              first_step_nd: float | None = None, chunk_size: int | None = None,
              backend: str = "numpy", amr_partial: bool = False, **model_kw) -> PropagationResult:
    """Propagate nondim GCRS states with ephemeris dynamics; the interface of
    :func:`hpgm_ros.astro.dynamics.propagate`.

    States are ``[r / L, v / V]`` (GCRS axes, Earth centre), times ``t / T`` in TDB seconds
    from ``epoch_jd_tdb``; give either ``epoch_jd_tdb`` (plus :class:`EphemerisRHS` keywords
    in ``model_kw``) or a ready ``model``.  The Moon impact radius is checked against the
    DE421 Moon.  Raises ValueError if the span leaves the ephemeris' coverage.
    ``backend="numba"``: the compiled per-particle DOP853 (:mod:`hpgm_ros.astro.dynamics_jit`).
    ``amr_partial`` (with ``stm``): also d state / d (area-to-mass ratio), nondim per m^2/kg, as
    ``result.sensitivity[..., 0]`` (the variational equations forced by the SRP acceleration).
    """
    if model is None:
        if epoch_jd_tdb is None:
            raise ValueError("give epoch_jd_tdb or model")
        model = EphemerisRHS(epoch_jd_tdb, **model_kw)
    elif model_kw or epoch_jd_tdb is not None:
        raise ValueError("give either model or epoch_jd_tdb/model keywords, not both")
    if chunk_size is None:
        chunk_size = _DEFAULT_CHUNK_STM if stm else _DEFAULT_CHUNK
    return propagate_with(model, states_nd, t0_nd, t_out_nd, rtol=rtol, atol=atol, stm=stm,
                          earth_min_radius_nd=earth_min_radius_nd,
                          moon_min_radius_nd=moon_min_radius_nd, max_steps=max_steps,
                          first_step_nd=first_step_nd, chunk_size=chunk_size, backend=backend,
                          sensitivities=1 if amr_partial else 0)
