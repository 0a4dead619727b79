"""Periodic orbits and reference trajectories of the paper's scenarios (section 5).

A single-shooting differential corrector for periodic orbits symmetric about the x-z plane
(the 9:2 NRHO and the L2 butterfly), and the three initial states of the paper's examples
(``docs/REFERENCES.md``, "Orbits and trajectories").  All states are synodic, barycentric and
nondimensional ``[x, y, z, vx, vy, vz]``.

Symmetric orbits cross y = 0 perpendicularly (vx = vz = 0) at t = 0 and at half a period.
With x0 fixed, the corrector solves

    F(z0, vy0, T/2) = [y, vx, vz](T/2) = 0

by Newton's method, the Jacobian built from the state transition matrix Phi(T/2) and the
state derivative at T/2:  dF = [Phi[(1, 3, 5), (2, 4)], f(x(T/2))[(1, 3, 5)]] d[z0, vy0, T/2].
The trajectories are integrated with ``scipy.integrate.solve_ivp(method="DOP853")`` at
rtol = atol = 1e-12, independently of :func:`hpgm_ros.astro.dynamics.propagate`.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from .constants import EARTH_MOON
from .dynamics import jacobi_constant

__all__ = [
    "PeriodicOrbit",
    "correct_periodic_orbit",
    "nrho_9_2_south",
    "butterfly_south",
    "l2_approach_state",
    "NRHO_9_2_SOUTH_SEED",
    "BUTTERFLY_NORTH_SEED",
    "L2_APPROACH_STATE",
]

#: Closed 9:2 southern L2 NRHO (Gateway-style) state, docs/REFERENCES.md; period 1.51110546287394.
NRHO_9_2_SOUTH_SEED = (1.02202108343387, 0.0, -0.182096487798513, 0.0, -0.103255420206012, 0.0)
#: Grebow (2006) northern L2 butterfly seed, docs/REFERENCES.md; half period at the 2nd y = 0 crossing.
BUTTERFLY_NORTH_SEED = (1.0406, 0.0, 0.1735, 0.0, -0.0770, 0.0)
#: The authors' "L2 Lagrange point approach" state (not periodic), docs/REFERENCES.md.
L2_APPROACH_STATE = (1.16429257222878, -0.0144369085836121, 0.0,
                     -0.0389308426824481, 0.0153488211249537, 0.0)

_RTOL = 1e-12
_ATOL = 1e-12


@dataclass(frozen=True, eq=False)
class PeriodicOrbit:
    """A closed periodic orbit of the CR3BP.

    Attributes
    ----------
    state0_nd : ndarray, shape (6,), read-only
        Synodic state at t = 0 (a perpendicular x-z-plane crossing), nondimensional.
    period_nd : float
        Period, nondimensional (multiply by ``EARTH_MOON.time_s`` for seconds).
    jacobi : float
        Jacobi constant of ``state0_nd``.
    closure_error : float
        ``max |x(T) - x(0)|`` over the six components after one period, nondimensional
        (DOP853, rtol = atol = 1e-12).
    """

    state0_nd: np.ndarray
    period_nd: float
    jacobi: float
    closure_error: float

    def __post_init__(self):
        s = np.array(self.state0_nd, dtype=float)
        if s.shape != (6,) or not np.all(np.isfinite(s)):
            raise ValueError(f"state0_nd must be 6 finite numbers, got {self.state0_nd!r}")
        if not (np.isfinite(self.period_nd) and self.period_nd > 0):
            raise ValueError(f"period_nd must be positive, got {self.period_nd}")
        s.setflags(write=False)
        object.__setattr__(self, "state0_nd", s)
        object.__setattr__(self, "period_nd", float(self.period_nd))
        object.__setattr__(self, "jacobi", float(self.jacobi))
        object.__setattr__(self, "closure_error", float(self.closure_error))

    @property
    def period_s(self) -> float:
        """Period in seconds (Earth-Moon time unit)."""
        return self.period_nd * EARTH_MOON.time_s


def _rhs_single(mu):
    """Scalar-state CR3BP rhs (Eq. 1) for solve_ivp, shape (6,) -> (6,)."""
    one_m = 1.0 - mu

    def f(_t, s):
        x, y, z, vx, vy, vz = s
        r1 = ((x + mu) ** 2 + y * y + z * z) ** 1.5
        r2 = ((x - one_m) ** 2 + y * y + z * z) ** 1.5
        c1, c2 = one_m / r1, mu / r2
        return np.array([vx, vy, vz,
                         x + 2.0 * vy - c1 * (x + mu) - c2 * (x - one_m),
                         y - 2.0 * vx - (c1 + c2) * y,
                         -(c1 + c2) * z])

    return f


def _rhs_stm(mu):
    """State + STM rhs for solve_ivp, shape (42,) -> (42,): Phi' = A Phi."""
    one_m = 1.0 - mu
    f6 = _rhs_single(mu)

    def f(t, Y):
        s = Y[:6]
        phi = Y[6:].reshape(6, 6)
        d = np.array([s[0] + mu, s[1], s[2]])
        m = np.array([s[0] - one_m, s[1], s[2]])
        r1, r2 = np.sqrt(d @ d), np.sqrt(m @ m)
        G = (3.0 * one_m / r1**5) * np.outer(d, d) + (3.0 * mu / r2**5) * np.outer(m, m)
        G -= (one_m / r1**3 + mu / r2**3) * np.eye(3)
        G[0, 0] += 1.0
        G[1, 1] += 1.0
        dphi = np.empty((6, 6))
        dphi[:3] = phi[3:]
        dphi[3:] = G @ phi[:3]
        dphi[3] += 2.0 * phi[4]
        dphi[4] -= 2.0 * phi[3]
        return np.concatenate([f6(t, s), dphi.ravel()])

    return f


def _closure(state0, period, mu):
    """``max |x(T) - x(0)|`` after one period (DOP853, rtol = atol = 1e-12)."""
    sol = solve_ivp(_rhs_single(mu), (0.0, period), state0, method="DOP853", rtol=_RTOL, atol=_ATOL)
    if not sol.success:
        raise RuntimeError(f"closure integration failed: {sol.message}")
    return float(np.max(np.abs(sol.y[:, -1] - state0)))


def _half_period_guess(state0, mu, crossing, t_max):
    """Time of the ``crossing``-th y = 0 crossing after t = 0 (DOP853 event)."""
    event = lambda _t, s: s[1]  # noqa: E731
    sol = solve_ivp(_rhs_single(mu), (0.0, t_max), state0, method="DOP853", rtol=_RTOL,
                    atol=_ATOL, events=event)
    times = sol.t_events[0]
    times = times[times > 1e-9]
    if times.size < crossing:
        raise RuntimeError(f"found only {times.size} y = 0 crossings before t = {t_max}")
    return float(times[crossing - 1])


def correct_periodic_orbit(state0_nd, *, mu: float = EARTH_MOON.mu, crossing: int = 1,
                           half_period_guess_nd: float | None = None, tol: float = 1e-12,
                           max_iter: int = 25, t_search_nd: float = 10.0) -> PeriodicOrbit:
    """Correct an x-z-plane-symmetric periodic orbit (fix x0; correct z0, vy0 and T/2).

    Parameters
    ----------
    state0_nd : array_like, shape (6,)
        Seed ``[x0, 0, z0, 0, vy0, 0]`` (synodic, nondim); y0, vx0, vz0 must be 0.
    mu : float
        Mass parameter.
    crossing : int
        Which y = 0 crossing after t = 0 is the half period (1 for halo orbits and NRHOs,
        2 for the butterfly, whose first crossing is not perpendicular).  Ignored when
        ``half_period_guess_nd`` is given.
    half_period_guess_nd : float, optional
        Initial guess of T/2.
    tol : float
        Newton stops when ``max |[y, vx, vz](T/2)| < tol``.
    max_iter : int
        Newton iterations allowed.
    t_search_nd : float
        How far to search for the y = 0 crossings of the seed.

    Returns
    -------
    PeriodicOrbit
        Corrected state, full period ``2 T/2``, Jacobi constant and one-period closure error.

    Raises
    ------
    ValueError
        For a seed that is not a perpendicular x-z-plane crossing.
    RuntimeError
        When Newton does not converge.
    """
    s0 = np.array(state0_nd, dtype=float)
    if s0.shape != (6,) or not np.all(np.isfinite(s0)):
        raise ValueError(f"state0_nd must be 6 finite numbers, got {state0_nd!r}")
    if np.any(s0[[1, 3, 5]] != 0.0):
        raise ValueError("seed must be a perpendicular x-z-plane crossing: y0 = vx0 = vz0 = 0")
    if int(crossing) < 1:
        raise ValueError(f"crossing must be >= 1, got {crossing}")
    mu = float(mu)
    th = (float(half_period_guess_nd) if half_period_guess_nd is not None
          else _half_period_guess(s0, mu, int(crossing), t_search_nd))
    f6 = _rhs_single(mu)
    f42 = _rhs_stm(mu)
    Y0 = np.concatenate([s0, np.eye(6).ravel()])
    for _ in range(int(max_iter)):
        Y0[:6] = s0
        sol = solve_ivp(f42, (0.0, th), Y0, method="DOP853", rtol=_RTOL, atol=_ATOL)
        if not sol.success:
            raise RuntimeError(f"corrector integration failed: {sol.message}")
        sT = sol.y[:6, -1]
        phi = sol.y[6:, -1].reshape(6, 6)
        F = sT[[1, 3, 5]]
        if np.max(np.abs(F)) < tol:
            break
        fT = f6(th, sT)
        J = np.column_stack([phi[[1, 3, 5], 2], phi[[1, 3, 5], 4], fT[[1, 3, 5]]])
        dz, dvy, dth = np.linalg.solve(J, -F)
        s0[2] += dz
        s0[4] += dvy
        th += dth
    else:
        raise RuntimeError(f"differential corrector did not converge in {max_iter} iterations "
                           f"(residual {np.max(np.abs(F)):.3e})")
    period = 2.0 * th
    return PeriodicOrbit(state0_nd=s0, period_nd=period, jacobi=jacobi_constant(s0, mu),
                         closure_error=_closure(s0, period, mu))


@functools.lru_cache(maxsize=None)
def nrho_9_2_south() -> PeriodicOrbit:
    """The 9:2 southern L2 NRHO, corrected from the REFERENCE seed (x0 fixed).

    Expect period 1.51110546287394 nd (6.562 d), Jacobi 3.046501; starts at apolune
    (about 71,000 km from the Moon), perilune about 3,200 km.
    """
    return correct_periodic_orbit(NRHO_9_2_SOUTH_SEED, crossing=1)


@functools.lru_cache(maxsize=None)
def butterfly_south() -> PeriodicOrbit:
    """The southern L2 butterfly: Grebow's northern member corrected, then mirrored z -> -z.

    The northern member corrects to z0 = 0.1735006299, vy0 = -0.0770822391, period
    2.8074092 nd (12.19 d), Jacobi 3.062636 (docs/REFERENCES.md).  The CR3BP is symmetric under
    (z, vz) -> (-z, -vz), so the mirror is periodic too; its closure error is recomputed.
    """
    north = correct_periodic_orbit(BUTTERFLY_NORTH_SEED, crossing=2)
    south = north.state0_nd.copy()
    south[2] = -south[2]
    south[5] = 0.0 - south[5]  # 0.0 - x avoids a negative zero
    return PeriodicOrbit(state0_nd=south, period_nd=north.period_nd, jacobi=jacobi_constant(south),
                         closure_error=_closure(south, north.period_nd, EARTH_MOON.mu))


@functools.lru_cache(maxsize=None)
def l2_approach_state() -> np.ndarray:
    """The authors' L2 approach state as given (not corrected), read-only shape (6,).

    Planar, Jacobi 3.170560; passes within about 7 km of L2 near t = 48 h (docs/REFERENCES.md).
    """
    s = np.array(L2_APPROACH_STATE, dtype=float)
    s.setflags(write=False)
    return s
