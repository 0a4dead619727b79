"""Ephemeris dynamics: point-mass Earth, Moon and Sun in GCRS axes, for the batch propagator.

Frame: geocentric, non-rotating, GCRS axes (ICRF-aligned), Earth's centre at the origin.
The Moon and the Sun move on JPL DE421 (:mod:`hpgm_ros.astro.ephemeris`); since the origin
accelerates, the equations include the indirect terms (the Earth's own acceleration by the
Moon and the Sun, subtracted):

    r'' = - GM_E r / |r|^3
          - GM_M [ (r - r_M) / |r - r_M|^3 + r_M / |r_M|^3 ]
          - GM_S [ (r - r_S) / |r - r_S|^3 + r_S / |r_S|^3 ]
          + a_J2 (optional) + a_SRP (optional)

* GM values (km^3/s^2) are DE421's own (Folkner, Williams & Boggs 2008, IPN Progress Report
  42-178, Table 2): Earth 398600.436233, Moon 4902.800076, Sun 132712440040.944
  (:data:`hpgm_ros.astro.ephemeris.DE421_GM_KM3_S2`), consistent with the file's orbits.
* Earth J2 (``j2=True``): J2 = 1.0826359e-3 with a_E = 6378.1366 km (IERS Conventions 2010,
  Table 1.1), zonal axis = GCRS z.  The true axis is the CIP, which is off the GCRS pole by
  precession-nutation: ~20 arcsec per year since J2000 plus <= ~20 arcsec of nutation, i.e.
  ~0.14 deg in 2025 and ~0.2 deg in 2035, so the J2 acceleration's direction is wrong by that
  angle (relative error of the J2 term ~2.5e-3 .. 3.5e-3; the J2 term itself is ~1e-3 of
  central gravity at 1 Earth radius and falls as r^-4, ~1e-9 of it at lunar distance).
* Solar radiation pressure (``area_to_mass_m2_kg`` > 0): cannonball model, no shadow (the
  object is always lit; Earth and Moon eclipses are ignored), acceleration
  ``Cr (A/m) P_1AU (1 AU / |r - r_S|)^2`` away from the Sun with P_1AU = 1361 W m^-2 / c
  (IAU 2015 Resolution B3 nominal solar irradiance).  It has the form of the Sun's direct term,
  so it is applied as a reduced direct GM of the Sun (GM_S - Cr (A/m) P_1AU AU^2) and enters
  the STM exactly.
* Time: TDB.  Integration time is nondimensional seconds-from-``epoch_jd_tdb`` / T, lengths
  over L (the CR3BP units of :data:`hpgm_ros.astro.constants.EARTH_MOON`: L = 384400 km,
  T = 375190.26 s), so rtol/atol mean the same as for the CR3BP propagator.

Variational equations: Phi' = [[0, I], [G, 0]] Phi with the analytic gravity gradient
``G = sum_b GM_b (3 d_b d_b^T / |d_b|^5 - I / |d_b|^3)`` (d_b = r - r_b; the indirect terms
do not depend on r) plus the J2 Hessian.

The Moon and Sun positions inside the right-hand side come from a per-span Chebyshev fit
(:class:`hpgm_ros.astro.ephemeris.SpanInterpolant`, checked against the file to 1 m by
default) because every particle has its own time; ``bodies="jplephem"`` evaluates the file
directly instead (~100x slower for 10^5 distinct times; kept for checks).
"""
from __future__ import annotations

import copy

import numpy as np

from .constants import EARTH_MOON
from .dynamics import (
    EARTH_RADIUS_ND,
    MOON_RADIUS_ND,
    PropagationResult,
    SoARHS,
    _as_batch,
    _stm_gradient_rows,
    propagate_with,
)
from .ephemeris import DE421_GM_KM3_S2, SECONDS_PER_DAY, Ephemeris, SpanInterpolant, de421

__all__ = [
    "LENGTH_UNIT_KM",
    "TIME_UNIT_S",
    "VELOCITY_UNIT_KM_S",
    "J2_EARTH",
    "J2_EARTH_RADIUS_KM",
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
#: Astronomical unit, km (IAU 2012 Resolution B2).
AU_KM = 149597870.7
#: Solar radiation pressure at 1 AU, N/m^2: 1361 W/m^2 (IAU 2015 B3) / c.
SOLAR_PRESSURE_1AU_N_M2 = 1361.0 / 299792458.0


class _EphWorkspace:
    """Scratch space for blocks of up to ``nmax`` particles.

    Flat buffers: the (rows, n) prefix views stay C-contiguous (BLAS outputs need that).
    """

    _VEC = ("r2", "dm2", "ds2", "ce", "cm", "cs", "t0", "t1")
    _STM = ("g0", "g1", "g2", "g3", "g4", "g5", "p5", "w", "q")

    def __init__(self, nmax: int, stm: bool, n_basis: int):
        for name in self._VEC + (self._STM if stm else ()):
            setattr(self, name, np.empty(nmax))
        self.r1min = np.empty(nmax)
        self.r2min = np.empty(nmax)
        self._flat = {name: np.empty(rows * nmax) for name, rows in
                      (("bodies", 9), ("basis", max(n_basis, 2)), ("D", 3), ("E", 3), ("T3", 3))}
        self._rows = {"bodies": 9, "basis": max(n_basis, 2), "D": 3, "E": 3, "T3": 3}
        self.stm_tmp = np.empty((6, nmax)) if stm else None

    def block(self, name: str, n: int) -> np.ndarray:
        rows = self._rows[name]
        return self._flat[name][: rows * n].reshape(rows, n)


class EphemerisRHS(SoARHS):
    """Earth + Moon + Sun point masses (+ J2, + SRP) as a :class:`SoARHS`, nondim GCRS.

    Parameters
    ----------
    epoch_jd_tdb : float
        Julian date (TDB) of integration time 0.
    ephemeris : Ephemeris, optional
        Default: the shared DE421 reader.
    j2 : bool
        Add Earth's J2 (zonal axis GCRS z; see the module docstring for the error).
    area_to_mass_m2_kg : float
        Cannonball SRP area-to-mass ratio, m^2/kg (0: no SRP).
    reflectivity_cr : float
        Radiation pressure coefficient Cr (1 = absorbing, 2 = perfect mirror).
    gm_km3_s2 : dict, optional
        Override of the GM values (keys ``earth``, ``moon``, ``sun``), e.g. to switch bodies off.
    bodies : {"interpolant", "jplephem"}
        Moon/Sun positions from the per-span Chebyshev fit (default) or the file directly.
    interp_tol_km : float
        Error bound of the per-span fit (Moon and Sun), km.
    """

    time_dependent = True

    def __init__(self, epoch_jd_tdb: float, *, ephemeris: Ephemeris | None = None, j2: bool = False,
                 area_to_mass_m2_kg: float = 0.0, reflectivity_cr: float = 1.0,
                 gm_km3_s2: dict | None = None, bodies: str = "interpolant",
                 interp_tol_km: float = 1e-3):
        if bodies not in ("interpolant", "jplephem"):
            raise ValueError(f"bodies must be 'interpolant' or 'jplephem', got {bodies!r}")
        if area_to_mass_m2_kg < 0 or reflectivity_cr < 0:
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
        self._set_area_to_mass(area_to_mass_m2_kg)
        self.j2 = bool(j2)
        self.j2_a = 0.5 * gm["earth"] * J2_EARTH * J2_EARTH_RADIUS_KM**2 * k / LENGTH_UNIT_KM**2
        self.bodies = bodies
        self.interp_tol_km = float(interp_tol_km)
        self.interp: SpanInterpolant | None = None

    def _set_area_to_mass(self, area_to_mass_m2_kg) -> None:
        amr = float(area_to_mass_m2_kg)
        if not (amr >= 0.0 and np.isfinite(amr)):
            raise ValueError(f"area_to_mass_m2_kg must be finite and >= 0, got {area_to_mass_m2_kg!r}")
        self.area_to_mass_m2_kg = amr
        # SRP as a reduction of the Sun's direct GM: Cr (A/m) P AU^2, (m^2/kg)(N/m^2) = m/s^2 -> km/s^2.
        srp = self.reflectivity_cr * amr * SOLAR_PRESSURE_1AU_N_M2 * 1e-3 * AU_KM**2
        self.srp_km3_s2 = srp
        self.gm_s_direct = (self.gm_km3_s2["sun"] - srp) * TIME_UNIT_S**2 / LENGTH_UNIT_KM**3

    def with_area_to_mass(self, area_to_mass_m2_kg) -> "EphemerisRHS":
        """A copy with another area-to-mass ratio (m^2/kg); shares the ephemeris and the fits."""
        new = copy.copy(self)
        new._set_area_to_mass(area_to_mass_m2_kg)
        return new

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
                # ~4e-16 km/s^2; the Sun's term is ~2.2, so that is ~5e-14 relative).
                self.interp = SpanInterpolant(
                    self.ephemeris, self.epoch_jd_tdb, lo, hi, time_unit_s=TIME_UNIT_S,
                    length_unit_km=LENGTH_UNIT_KM, tol_km=self.interp_tol_km,
                    derived=(lambda v: self.earth_acceleration(v / LENGTH_UNIT_KM), 1e-13))

    def workspace(self, nmax: int, stm: bool):
        deg = self.interp.degree + 1 if self.interp is not None else 2
        return _EphWorkspace(nmax, stm, deg)

    def earth_acceleration(self, bodies_nd):
        """The Earth's acceleration by the Moon and the Sun, nondim, (3, m), from the (6, m)
        nondim Moon/Sun positions: GM_M r_M / |r_M|^3 + GM_S r_S / |r_S|^3 (the indirect term)."""
        m, s = bodies_nd[0:3], bodies_nd[3:6]
        return (self.gm_m * m / np.sum(m * m, axis=0) ** 1.5
                + self.gm_s * s / np.sum(s * s, axis=0) ** 1.5)

    def body_positions(self, t, out, basis=None):
        """Rows 0-2 Moon, 3-5 Sun (nondim positions), 6-8 the Earth's acceleration by them
        (nondim), at nondim TDB times ``t`` (n,), into ``out`` (9, n)."""
        if self.bodies == "interpolant":
            return self.interp.positions(t, out, basis)
        out[:6] = self.ephemeris.moon_sun_gcrs_km(self.epoch_jd_tdb, t * TIME_UNIT_S)
        out[:6] /= LENGTH_UNIT_KM
        out[6:9] = self.earth_acceleration(out[:6])
        return out

    def __call__(self, t, Y, out, ws, n, stm):
        _eph_rhs_soa(self, t, Y, out, ws, n, stm)

    def compiled(self):
        """``(kind, params, coef)`` of the compiled twin (backend ``numba``; after ``prepare``)."""
        from .dynamics_jit import KIND_EPHEMERIS, ephemeris_params
        return (KIND_EPHEMERIS, *ephemeris_params(self))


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
    if m.j2:
        _j2_accel(m, R[0], R[1], R[2], r2, out, ws, n, stm)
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
    for gk, (i, j) in zip(g, pairs):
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
    if m.j2:
        _j2_gradient(m, pos[0], pos[1], pos[2], ws, n, g)
    _stm_gradient_rows(Y, out, g, ws.stm_tmp[:, :n], n)   # Phi' = [[0, I], [G, 0]] Phi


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


def _j2_accel(m, x, y, z, r2, out, ws, n, stm):
    """Add a_J2 = A r^-5 [x (w - 3), y (w - 3), z (w - 9)], w = 15 z^2 / r^2, A = GM J2 R^2 / 2.

    Leaves ``ws.p5 = A r^-5`` and ``ws.w = w`` for the gradient when ``stm``.
    """
    # r2 still holds |r|^2 here (the gradient block overwrites it later).
    p5 = np.sqrt(r2)
    p5 *= r2
    p5 *= r2
    np.divide(m.j2_a, p5, out=p5)                        # A / r^5
    w = np.multiply(z, z)
    w /= r2
    w *= 15.0
    t1 = ws.t1[:n]
    np.subtract(w, 3.0, out=t1)
    t1 *= p5
    out[3] += t1 * x
    out[4] += t1 * y
    t1 -= 6.0 * p5
    out[5] += t1 * z
    if stm:
        ws.p5[:n] = p5
        ws.w[:n] = w
        np.divide(15.0 - 7.0 * w, r2, out=ws.q[:n])      # q = (15 - 105 z^2 / r^2) / r^2


def _j2_gradient(m, x, y, z, ws, n, g):
    """Add the J2 Hessian: p5 [delta (w - 3) + q x_i x_j - 6 dz dz + 30 z (dz x_j + dz x_i) / r^2]."""
    p5, w, q = ws.p5[:n], ws.w[:n], ws.q[:n]
    r2 = x * x + y * y + z * z                           # (ws.r2 was reused by the caller)
    h30 = 30.0 / r2
    gxx, gyy, gzz, gxy, gxz, gyz = g
    gxx += p5 * ((w - 3.0) + q * x * x)
    gyy += p5 * ((w - 3.0) + q * y * y)
    gzz += p5 * ((5.0 * w - 9.0) + q * z * z)
    gxy += p5 * q * x * y
    gxz += p5 * x * z * (q + h30)
    gyz += p5 * y * z * (q + h30)


# ---- array-of-structures helpers (tests, one-by-one baselines) ------------------------------
def _aos_eval(model: EphemerisRHS, states_nd, t_nd, stm: bool):
    arr, single = _as_batch(states_nd)
    n = arr.shape[0]
    t = np.broadcast_to(np.asarray(t_nd, dtype=float), (n,)).copy()
    model.prepare(float(t.min()), float(t.max()))
    ws = model.workspace(n, stm)
    ws.r1min[:] = np.inf
    ws.r2min[:] = np.inf
    D = 42 if stm else 6
    Y = np.empty((D, n))
    Y[:6] = arr.T
    if stm:
        Y[6:] = np.eye(6).reshape(36, 1)
    out = np.empty_like(Y)
    _eph_rhs_soa(model, t, Y, out, ws, n, stm)
    return out, single


def ephemeris_rhs(states_nd, t_nd, model: EphemerisRHS):
    """State derivative (N, 6) or (6,) of nondim GCRS states at nondim TDB times ``t_nd``."""
    out, single = _aos_eval(model, states_nd, t_nd, False)
    res = out.T.copy()
    return res[0] if single else res


def ephemeris_jacobian(states_nd, t_nd, model: EphemerisRHS):
    """Analytic Jacobian d(rhs)/d(state), (N, 6, 6) or (6, 6), nondim."""
    out, single = _aos_eval(model, states_nd, t_nd, True)
    A = out[6:].T.reshape(-1, 6, 6)                      # Phi' at Phi = I is A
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
              backend: str = "numpy", **model_kw) -> PropagationResult:
    """Propagate nondim GCRS states with ephemeris dynamics; the interface of
    :func:`hpgm_ros.astro.dynamics.propagate`.

    States are ``[r / L, v / V]`` (GCRS axes, Earth centre), times ``t / T`` in TDB seconds
    from ``epoch_jd_tdb``; give either ``epoch_jd_tdb`` (plus :class:`EphemerisRHS` keywords
    in ``model_kw``) or a ready ``model``.  The Moon impact radius is checked against the
    DE421 Moon.  Raises ValueError if the span leaves the ephemeris' coverage.
    ``backend="numba"``: the compiled per-particle DOP853 (:mod:`hpgm_ros.astro.dynamics_jit`).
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
                          first_step_nd=first_step_nd, chunk_size=chunk_size, backend=backend)
