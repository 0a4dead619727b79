"""Earth-Moon CR3BP dynamics and a batch propagator for particle clouds.

Equations of motion: the circular restricted three-body problem in the synodic (rotating,
barycentric) frame, nondimensional units (paper, section 2, Eq. 1; ``docs/REFERENCES.md``,
"Constants").  Earth sits at ``(-mu, 0, 0)``, the Moon at ``(1 - mu, 0, 0)``:

    x'' =  x + 2 y' - (1 - mu)(x + mu) / r1^3 - mu (x - 1 + mu) / r2^3
    y'' =  y - 2 x' - (1 - mu) y / r1^3       - mu y / r2^3
    z'' =           - (1 - mu) z / r1^3       - mu z / r2^3

(The paper's Eq. 1c prints ``+(1 - mu) z / r1^3``; the sign is a typo, gravity attracts.)

:func:`propagate` carries N particles (N up to 1e5 and beyond) with the Dormand-Prince 8(5,3)
pair (DOP853, Hairer, Norsett & Wanner, *Solving ODEs I*, sec. II.10; the same tableau and step
controller as ``scipy.integrate.solve_ivp(method="DOP853")``).  Every particle has its own time
and adaptive step; each iteration advances the still-active particles in one vectorised
sweep over structure-of-arrays buffers ``(D, n)`` (D = 6, or 42 with the STM) that are
allocated once.  Particles that finish or stop leave the active set (compaction), so a few
slow particles (close passes, very fast particles) cost only their own steps plus a small
per-iteration overhead.

The integrator core, :func:`propagate_with`, is generic in the right-hand side: any object
with the small :class:`SoARHS` interface (a workspace factory and an in-place evaluation of
a structure-of-arrays block at per-particle stage times) is carried with the same error
control, output clipping, STM handling and impact checks.  :func:`propagate` is the CR3BP
instance (:class:`CR3BPRHS`); :mod:`hpgm_ros.astro.ephemeris_dynamics` supplies the
ephemeris (Earth, Moon, Sun point masses) one.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import numpy as np

# DOP853 tableau, exactly the coefficients scipy's solve_ivp(method="DOP853") uses.
from scipy.integrate._ivp import dop853_coefficients as _dop853

from .constants import EARTH_MOON

__all__ = [
    "STATUS_OK",
    "STATUS_EARTH_IMPACT",
    "STATUS_MOON_IMPACT",
    "STATUS_MAX_STEPS",
    "STATUS_NAMES",
    "PropagationResult",
    "cr3bp_rhs",
    "cr3bp_jacobian",
    "jacobi_constant",
    "propagate",
    "propagate_with",
    "SoARHS",
    "CR3BPRHS",
    "BACKENDS",
    "backend_available",
    "BACKEND_ENV",
    "default_backend",
    "default_backend_reason",
    "warm_up",
    "set_compiled_threads",
    "compiled_threads",
]

#: Integrator backends: the vectorised numpy core and the compiled per-particle twin (numba).
#: The filter's default is :func:`default_backend` (numba where it imports, else numpy); the
#: functions of this module keep ``backend="numpy"`` as their own default.
BACKENDS = ("numpy", "numba")
#: Environment variable that overrides :func:`default_backend` (``numpy`` or ``numba``).
BACKEND_ENV = "HPGM_PROPAGATOR"

_log = logging.getLogger("hpgm_ros.propagator")
_fallback_said = False


def backend_available(backend: str) -> bool:
    """True when ``backend`` (one of :data:`BACKENDS`) can run here (numba imports)."""
    if backend == "numpy":
        return True
    if backend == "numba":
        from .dynamics_jit import available
        return available()
    return False


def default_backend_reason() -> str:
    """Why :func:`default_backend` answers what it does (one sentence, for logs and ``bench --json``)."""
    forced = os.environ.get(BACKEND_ENV, "").strip()
    if forced:
        return f"{BACKEND_ENV}={forced}"
    if backend_available("numba"):
        return "numba imports: the compiled DOP853 (hpgm_ros/astro/dynamics_jit.py)"
    return "numba does not import here: the numpy DOP853 runs instead (about 2x slower)"


def default_backend() -> str:
    """The propagator backend a filter uses unless told otherwise (``FilterConfig.propagator``).

    ``numba`` where numba imports (its kernel is compiled once, at install time, by
    ``python -m hpgm_ros warmup``, and loaded from numba's cache after), ``numpy`` where it does
    not (said once in the log, logger ``hpgm_ros.propagator``).  ``HPGM_PROPAGATOR=numpy|numba``
    overrides the choice (``numba`` without numba installed is an error).  The two agree to the
    integration tolerance, not to the bit (docs/BENCHMARKS.md, "Propagator backends").
    """
    global _fallback_said
    forced = os.environ.get(BACKEND_ENV, "").strip()
    if forced:
        if forced not in BACKENDS:
            raise ValueError(f"{BACKEND_ENV}={forced!r}: choose one of {', '.join(BACKENDS)}")
        if not backend_available(forced):
            raise RuntimeError(f"{BACKEND_ENV}={forced} but numba does not import here "
                               "(pip install -r requirements.txt, or unset it)")
        return forced
    if backend_available("numba"):
        return "numba"
    if not _fallback_said:
        _fallback_said = True
        _log.warning("propagator: %s", default_backend_reason())
    return "numpy"


def warm_up(backend: str | None = None) -> dict:
    """Make ``backend`` (default :func:`default_backend`) ready to run: for numba, compile its
    kernel or load it from numba's on-disk cache (once per process; later calls return at once).

    Returns ``{"backend", "seconds", "compiled"}``: ``compiled`` True when this call compiled
    the kernel (no usable cache: it was missing, stale, or for another CPU), False when it was
    loaded from the cache, None for numpy (nothing to prepare) or when already warm.
    ``python -m hpgm_ros warmup`` (run by the install step) calls it; :class:`Filter
    <hpgm_ros.filters.hpgm.Filter>` calls it when built, so a tracker pays the load (~0.5 s)
    at start-up rather than in its first update.
    """
    b = default_backend() if backend is None else backend
    if b == "numpy":
        return {"backend": b, "seconds": 0.0, "compiled": None}
    from . import dynamics_jit
    return {"backend": b, **dynamics_jit.warm_up()}

#: Particle reached every output time.
STATUS_OK = 0
#: Particle came closer than ``earth_min_radius_nd`` to the Earth's centre and was stopped.
STATUS_EARTH_IMPACT = 1
#: Particle came closer than ``moon_min_radius_nd`` to the Moon's centre and was stopped.
STATUS_MOON_IMPACT = 2
#: Particle used ``max_steps`` step attempts (or its step size underflowed) and was stopped.
STATUS_MAX_STEPS = 3
#: Status code -> name, for reports.
STATUS_NAMES = {STATUS_OK: "ok", STATUS_EARTH_IMPACT: "earth_impact",
                STATUS_MOON_IMPACT: "moon_impact", STATUS_MAX_STEPS: "max_steps"}

#: Default impact radii, nondimensional: Earth equatorial radius and Moon mean radius over L.
EARTH_RADIUS_ND = EARTH_MOON.earth_radius_km / EARTH_MOON.length_km
MOON_RADIUS_ND = EARTH_MOON.moon_radius_km / EARTH_MOON.length_km

# ---- DOP853 tableau ------------------------------------------------------------------------
_NS = _dop853.N_STAGES  # 12 stages; the 13th row of K holds f(y_new) (FSAL)
_A = np.ascontiguousarray(_dop853.A[:_NS, :_NS])
_B = np.ascontiguousarray(_dop853.B)
_E35 = np.ascontiguousarray(np.vstack([_dop853.E3, _dop853.E5]))  # (2, 13): 3rd/5th-order errors
_ERR_EXP = -1.0 / 8.0  # error estimator order 7 -> exponent -1/(7+1)
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 10.0  # scipy's controller constants
# Stage rows: A[s, :s] has leading zeros for several stages; keep only from the first nonzero.
_A_ROWS = []
for _s in range(1, _NS):
    _nz = np.flatnonzero(_A[_s, :_s])
    _A_ROWS.append((_s, int(_nz[0]), np.ascontiguousarray(_A[_s, _nz[0]:_s])))
_C = np.asarray(_dop853.C[:_NS], dtype=float)  # stage nodes: stage s is evaluated at t + c_s h


# ---- right-hand side -------------------------------------------------------------------------
def _as_batch(states_nd, name="states_nd"):
    """Validate ``(N, 6)`` or ``(6,)`` input; return ``(float64 (N, 6), was_single)``."""
    arr = np.asarray(states_nd, dtype=float)
    if arr.ndim == 1 and arr.shape[0] == 6:
        return arr[None, :], True
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise ValueError(f"{name} must have shape (N, 6) or (6,), got {arr.shape}")
    return arr, False


class _Workspace:
    """Scratch vectors of length ``nmax`` for the structure-of-arrays RHS (allocated once)."""

    def __init__(self, nmax: int, stm: bool):
        names = ["dx1", "dx2", "rho", "r1s", "r2s", "c1", "c2", "t0", "t1"]
        if stm:
            names += ["d1", "d2", "g0", "g1", "g2", "g3", "g4", "g5", "q"]
        for name in names:
            setattr(self, name, np.empty(nmax))
        # Running minima of r1^2 and r2^2 over the stages of the current step (impact checks).
        self.r1min = np.empty(nmax)
        self.r2min = np.empty(nmax)
        self.stm_tmp = np.empty((6, nmax)) if stm else None


def _rhs_soa(Y, out, mu, ws, n, stm):
    """CR3BP (+ variational) derivative of a structure-of-arrays block, in place.

    Parameters
    ----------
    Y : ndarray, shape (6, n) or (42, n)
        Rows 0-5: synodic state [x, y, z, vx, vy, vz] (nondim); rows 6-41 (``stm``): the STM,
        row ``6 + 6 i + j`` = Phi[i, j].
    out : ndarray, same shape as Y
        Receives dY/dt (Eq. 1, and Phi' = A Phi).
    ws : _Workspace
        Scratch space; ``ws.r1min``/``ws.r2min`` are lowered to the squared distances seen here.
    """
    x, y, z = Y[0], Y[1], Y[2]
    dx1 = np.add(x, mu, out=ws.dx1[:n])                 # x + mu (Earth)
    dx2 = np.subtract(x, 1.0 - mu, out=ws.dx2[:n])      # x - 1 + mu (Moon)
    rho = np.multiply(y, y, out=ws.rho[:n])
    t0 = np.multiply(z, z, out=ws.t0[:n])
    rho += t0                                           # y^2 + z^2, shared by r1 and r2
    r1s = np.multiply(dx1, dx1, out=ws.r1s[:n])
    r1s += rho
    r2s = np.multiply(dx2, dx2, out=ws.r2s[:n])
    r2s += rho
    np.minimum(ws.r1min[:n], r1s, out=ws.r1min[:n])
    np.minimum(ws.r2min[:n], r2s, out=ws.r2min[:n])
    c1 = np.sqrt(r1s, out=ws.c1[:n])
    c1 *= r1s
    np.divide(1.0 - mu, c1, out=c1)                     # (1 - mu) / r1^3
    c2 = np.sqrt(r2s, out=ws.c2[:n])
    c2 *= r2s
    np.divide(mu, c2, out=c2)                           # mu / r2^3
    np.copyto(out[0:3], Y[3:6])                         # position' = velocity
    ax, ay, az = out[3], out[4], out[5]
    t1 = ws.t1[:n]
    # x'' = x + 2 vy - c1 (x + mu) - c2 (x - 1 + mu)
    np.multiply(c1, dx1, out=ax)
    np.multiply(c2, dx2, out=t1)
    ax += t1
    np.subtract(x, ax, out=ax)
    np.add(ax, Y[4], out=ax)
    np.add(ax, Y[4], out=ax)
    csum = np.add(c1, c2, out=t0)                       # c1 + c2 (t0 reused)
    # y'' = y - 2 vx - (c1 + c2) y ;  z'' = -(c1 + c2) z
    np.multiply(csum, y, out=ay)
    np.subtract(y, ay, out=ay)
    np.subtract(ay, Y[3], out=ay)
    np.subtract(ay, Y[3], out=ay)
    np.multiply(csum, z, out=az)
    np.negative(az, out=az)
    if not stm:
        return
    # Gravity-gradient block G = d(accel)/d(position) (pseudo-potential Hessian):
    #   G = I_xy - (c1 + c2) I + 3 c1 / r1^2 d1 d1^T + 3 c2 / r2^2 d2 d2^T.
    d1 = np.divide(c1, r1s, out=ws.d1[:n])
    d1 *= 3.0
    d2 = np.divide(c2, r2s, out=ws.d2[:n])
    d2 *= 3.0
    dsum = np.add(d1, d2, out=ws.q[:n])
    gxx, gyy, gzz = ws.g0[:n], ws.g1[:n], ws.g2[:n]
    gxy, gxz, gyz = ws.g3[:n], ws.g4[:n], ws.g5[:n]
    np.multiply(dx1, dx1, out=gxx)
    gxx *= d1
    np.multiply(dx2, dx2, out=t1)
    t1 *= d2
    gxx += t1
    gxx -= csum
    gxx += 1.0
    np.multiply(y, y, out=gyy)
    gyy *= dsum
    gyy -= csum
    gyy += 1.0
    np.multiply(z, z, out=gzz)
    gzz *= dsum
    gzz -= csum
    np.multiply(d1, dx1, out=t1)                        # d1 (x + mu) + d2 (x - 1 + mu)
    np.multiply(d2, dx2, out=gxz)
    t1 += gxz
    np.multiply(t1, y, out=gxy)
    np.multiply(t1, z, out=gxz)
    np.multiply(dsum, y, out=gyz)
    gyz *= z
    # Phi' = A Phi, A = [[0, I], [G, W]], W = [[0, 2, 0], [-2, 0, 0], [0, 0, 0]].
    Q = Y[24:42].reshape(3, 6, n)
    dQ = _stm_gradient_rows(Y, out, (gxx, gyy, gzz, gxy, gxz, gyz), ws.stm_tmp[:, :n], n)
    dQ[0] += Q[1]
    dQ[0] += Q[1]
    dQ[1] -= Q[0]
    dQ[1] -= Q[0]


class SoARHS:
    """Interface of a right-hand side the generic integrator (:func:`propagate_with`) carries.

    Subclasses set :attr:`time_dependent` and implement :meth:`workspace` and
    :meth:`__call__`; :meth:`prepare` is called once per propagation with its time span.
    """

    #: True when the derivative depends on time: the integrator then passes each particle's
    #: stage time; False lets it pass ``None`` (and skip computing stage times).
    time_dependent: bool = False
    #: Constant per-particle parameter rows carried at the end of the block (derivative 0, not in
    #: the error norm; :meth:`param_rows` gives their values), e.g. an area-to-mass ratio.
    n_param_rows: int = 0
    #: Parameter-sensitivity columns the right-hand side can add to the STM (d x / d p, written
    #: after the six state columns: the block's STM rows are then a 6 x (6 + k) matrix).
    n_sensitivities: int = 0

    def param_rows(self, n_particles: int) -> np.ndarray:
        """The ``(n_param_rows, n_particles)`` parameter rows of the particles (when any)."""
        return np.empty((0, n_particles))

    def prepare(self, t0: float, t_end: float) -> None:
        """Called once before integrating from ``t0`` to ``t_end`` (integration time units)."""

    def workspace(self, nmax: int, stm: bool):
        """Scratch space for blocks of up to ``nmax`` particles; must expose ``r1min`` and
        ``r2min`` (length ``nmax``), the running minima of the squared distances to the
        Earth's and the Moon's centres that the impact checks read."""
        raise NotImplementedError

    def __call__(self, t, Y, out, ws, n: int, stm: bool) -> None:
        """Write dY/dt of the ``(6, n)`` or ``(42, n)`` block ``Y`` into ``out`` and lower
        ``ws.r1min[:n]``/``ws.r2min[:n]``; ``t`` is the (n,) time of each column, or None.
        With sensitivities the STM rows are a 6 x ``ws.ncol`` matrix (``workspace(..., ncol=)``);
        the :attr:`n_param_rows` parameter rows are the block's last rows (their derivative 0)."""
        raise NotImplementedError


class CR3BPRHS(SoARHS):
    """The CR3BP (+ variational equations) as a :class:`SoARHS`, synodic nondim units."""

    time_dependent = False

    def __init__(self, mu: float = EARTH_MOON.mu):
        self.mu = float(mu)

    def workspace(self, nmax: int, stm: bool):
        return _Workspace(nmax, stm)

    def __call__(self, t, Y, out, ws, n, stm):
        _rhs_soa(Y, out, self.mu, ws, n, stm)

    def compiled(self):
        """``(kind, params, coef)`` of the compiled twin (backend ``numba``)."""
        from .dynamics_jit import KIND_CR3BP
        return KIND_CR3BP, np.array([self.mu]), np.zeros((1, 1, 1))


def _stm_gradient_rows(Y, out, g, tmp, n, ncol=6):
    """Variational rows of a second-order system: ``Phi_r' = Phi_v`` and ``Phi_v' = G Phi_r``.

    ``G`` is the symmetric 3x3 gravity gradient per particle, given as its six distinct rows
    ``g = (gxx, gyy, gzz, gxy, gxz, gyz)`` of shape (n,); ``Y``/``out`` are (42, n) blocks
    (STM rows 6..41; with ``ncol`` > 6 columns, rows 6 .. 6 + 6 ncol of a 6 x ncol matrix).
    Returns the (3, ncol, n) view of ``Phi_v'`` for velocity-dependent and forcing terms.
    """
    gxx, gyy, gzz, gxy, gxz, gyz = g
    h = 6 + 3 * ncol
    P = Y[6:h].reshape(3, ncol, n)
    dQ = out[h:h + 3 * ncol].reshape(3, ncol, n)
    np.copyto(out[6:h], Y[h:h + 3 * ncol])
    for i, (ga, gb, gc) in enumerate(((gxx, gxy, gxz), (gxy, gyy, gyz), (gxz, gyz, gzz))):
        row = dQ[i]
        np.multiply(P[0], ga, out=row)
        np.multiply(P[1], gb, out=tmp)
        row += tmp
        np.multiply(P[2], gc, out=tmp)
        row += tmp
    return dQ


def cr3bp_rhs(states_nd, mu: float = EARTH_MOON.mu):
    """CR3BP state derivative (paper Eq. 1), vectorised over particles.

    Parameters
    ----------
    states_nd : array_like, shape (N, 6) or (6,)
        Synodic barycentric states [x, y, z, vx, vy, vz], nondimensional.
    mu : float
        Mass parameter.

    Returns
    -------
    ndarray, shape (N, 6) or (6,)
        [vx, vy, vz, ax, ay, az], nondimensional.
    """
    arr, single = _as_batch(states_nd)
    n = arr.shape[0]
    Y = np.ascontiguousarray(arr.T)
    out = np.empty_like(Y)
    ws = _Workspace(n, stm=False)
    ws.r1min[:] = np.inf
    ws.r2min[:] = np.inf
    _rhs_soa(Y, out, float(mu), ws, n, stm=False)
    res = out.T.copy()
    return res[0] if single else res


def cr3bp_jacobian(states_nd, mu: float = EARTH_MOON.mu):
    """Jacobian A = d(rhs)/d(state) of the CR3BP, vectorised over particles.

    Parameters
    ----------
    states_nd : array_like, shape (N, 6) or (6,)
        Synodic states, nondimensional.
    mu : float
        Mass parameter.

    Returns
    -------
    ndarray, shape (N, 6, 6) or (6, 6)
        ``A = [[0, I], [G, W]]`` with G the pseudo-potential Hessian and
        ``W = [[0, 2, 0], [-2, 0, 0], [0, 0, 0]]`` (Coriolis).
    """
    arr, single = _as_batch(states_nd)
    mu = float(mu)
    d = arr[:, :3] - np.array([-mu, 0.0, 0.0])          # from the Earth
    m = arr[:, :3] - np.array([1.0 - mu, 0.0, 0.0])     # from the Moon
    r1 = np.linalg.norm(d, axis=1)
    r2 = np.linalg.norm(m, axis=1)
    c1 = (1.0 - mu) / r1**3
    c2 = mu / r2**3
    G = (3.0 * (1.0 - mu) / r1**5)[:, None, None] * d[:, :, None] * d[:, None, :]
    G += (3.0 * mu / r2**5)[:, None, None] * m[:, :, None] * m[:, None, :]
    G -= (c1 + c2)[:, None, None] * np.eye(3)
    G[:, 0, 0] += 1.0
    G[:, 1, 1] += 1.0
    A = np.zeros((arr.shape[0], 6, 6))
    A[:, 0:3, 3:6] = np.eye(3)
    A[:, 3:6, 0:3] = G
    A[:, 3, 4] = 2.0
    A[:, 4, 3] = -2.0
    return A[0] if single else A


def jacobi_constant(states_nd, mu: float = EARTH_MOON.mu):
    """Jacobi constant ``C = x^2 + y^2 + 2 (1 - mu) / r1 + 2 mu / r2 - v^2``.

    Parameters
    ----------
    states_nd : array_like, shape (N, 6) or (6,)
        Synodic states, nondimensional.
    mu : float
        Mass parameter.

    Returns
    -------
    ndarray, shape (N,), or float for (6,) input
        Nondimensional Jacobi constant (C(L1) = 3.188341, C(L2) = 3.172160; docs/REFERENCES.md).
    """
    arr, single = _as_batch(states_nd)
    mu = float(mu)
    x, y, z = arr[:, 0], arr[:, 1], arr[:, 2]
    r1 = np.sqrt((x + mu) ** 2 + y**2 + z**2)
    r2 = np.sqrt((x - 1.0 + mu) ** 2 + y**2 + z**2)
    v2 = np.sum(arr[:, 3:6] ** 2, axis=1)
    c = x**2 + y**2 + 2.0 * (1.0 - mu) / r1 + 2.0 * mu / r2 - v2
    return float(c[0]) if single else c


# ---- batch propagator ------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PropagationResult:
    """Output of :func:`propagate`.

    Attributes
    ----------
    t_nd : float or ndarray, shape (M,)
        The requested output times (nondim), as given.
    states : ndarray, shape (N, 6) or (M, N, 6)
        Synodic states at the output times (for (6,) input the particle axis is dropped:
        (6,) or (M, 6)).  A stopped particle keeps its last state in every later output.
    stm : ndarray or None, shape (N, 6, 6) or (M, N, 6, 6)
        State transition matrices d x(t) / d x(t0) when ``stm=True``.
    status : ndarray of int8, shape (N,)
        ``STATUS_OK``, ``STATUS_EARTH_IMPACT``, ``STATUS_MOON_IMPACT`` or ``STATUS_MAX_STEPS``.
    t_stop_nd : ndarray, shape (N,)
        Time each particle reached (the last output time for ``STATUS_OK``).
    n_steps, n_rejected : ndarray of int64, shape (N,)
        Step attempts and rejected attempts per particle.
    n_rhs_evals : int
        Particle-RHS evaluations in total (one per particle per stage; with ``stm=True`` each
        includes the 36 variational equations).
    n_iterations : int
        Vectorised sweeps (batch steps) the propagator made.
    sensitivity : ndarray or None, shape (N, 6, k) or (M, N, 6, k)
        Parameter sensitivities d x(t) / d p (``propagate_with(..., sensitivities=k)``), or None.
    """

    t_nd: object
    states: np.ndarray
    stm: np.ndarray | None
    status: np.ndarray
    t_stop_nd: np.ndarray
    n_steps: np.ndarray
    n_rejected: np.ndarray
    n_rhs_evals: int
    n_iterations: int
    sensitivity: np.ndarray | None = None


_compiled_threads = 1


def set_compiled_threads(n: int) -> int:
    """Threads of the ``numba`` backend from now on (``n`` >= 1; it splits the particles into
    blocks, results identical for any ``n``); returns ``n``.  :func:`hpgm_ros.threads.limit_threads`
    calls it at start-up."""
    global _compiled_threads
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"propagator threads must be an int >= 1, got {n!r}")
    _compiled_threads = n
    return n


def compiled_threads() -> int:
    """Threads the ``numba`` backend uses (:func:`set_compiled_threads`; default 1)."""
    return _compiled_threads


def propagate(states_nd, t0_nd, t_out_nd, *, mu: float = EARTH_MOON.mu, rtol: float = 1e-10,
              atol: float = 1e-12, stm: bool = False,
              earth_min_radius_nd: float = EARTH_RADIUS_ND,
              moon_min_radius_nd: float = MOON_RADIUS_ND,
              max_steps: int = 100_000, first_step_nd: float | None = None,
              chunk_size: int | None = None, backend: str = "numpy") -> PropagationResult:
    """Propagate a batch of CR3BP states (optionally with STMs) to one or many output times.

    DOP853 with scipy's error norm and step controller, per particle: the error of a step is
    the RMS over the six *state* components of ``err / (atol + rtol max(|y|, |y_new|))``; the
    STM (when requested) is integrated with the same steps but does not enter the error
    control.  Steps are clipped so that each particle lands exactly on every output time.

    Parameters
    ----------
    states_nd : array_like, shape (N, 6) or (6,)
        Initial synodic states at ``t0_nd``, nondimensional.
    t0_nd : float
        Initial time, nondimensional.
    t_out_nd : float or array_like, shape (M,)
        Output times, all on the same side of ``t0_nd`` (backward integration when below it);
        any order, repeats allowed; times equal to ``t0_nd`` return the initial state.
    mu : float
        Mass parameter.
    rtol, atol : float
        Relative and absolute tolerances (as in ``solve_ivp``).
    stm : bool
        Also integrate the 6x6 state transition matrix (Phi' = A Phi, Phi(t0) = I).
    earth_min_radius_nd, moon_min_radius_nd : float
        Impact radii (nondim); a particle whose accepted step (any stage or the end point)
        comes closer to the Earth's / Moon's centre is stopped.  Use 0 to disable.
    max_steps : int
        Step attempts allowed per particle before it is stopped with ``STATUS_MAX_STEPS``.
    first_step_nd : float, optional
        Initial step magnitude for every particle; default: Hairer's per-particle estimate
        (as ``solve_ivp``).
    chunk_size : int, optional
        Particles integrated together as one vectorised block (default 16384, 4096 with
        ``stm``); blocks run one after the other.  Results agree to rounding for any value.
    backend : {"numpy", "numba"}
        ``"numpy"`` (default): the vectorised structure-of-arrays core of this module;
        ``"numba"``: the same DOP853 compiled per particle (:mod:`hpgm_ros.astro.dynamics_jit`;
        agrees with numpy to the integration tolerance, not to the bit; ``chunk_size`` unused).

    Returns
    -------
    PropagationResult
    """
    return propagate_with(CR3BPRHS(mu), states_nd, t0_nd, t_out_nd, rtol=rtol, atol=atol, stm=stm,
                          earth_min_radius_nd=earth_min_radius_nd,
                          moon_min_radius_nd=moon_min_radius_nd, max_steps=max_steps,
                          first_step_nd=first_step_nd, chunk_size=chunk_size, backend=backend)


def propagate_with(rhs: SoARHS, states_nd, t0_nd, t_out_nd, *, rtol: float = 1e-10,
                   atol: float = 1e-12, stm: bool = False, earth_min_radius_nd: float = 0.0,
                   moon_min_radius_nd: float = 0.0, max_steps: int = 100_000,
                   first_step_nd: float | None = None,
                   chunk_size: int | None = None, backend: str = "numpy",
                   sensitivities: int = 0) -> PropagationResult:
    """The generic batch DOP853 core: :func:`propagate` with any :class:`SoARHS`.

    Same parameters, semantics and result as :func:`propagate`, in the units of ``rhs`` (its
    states, times and impact radii); ``rhs.prepare(t0, t_end)`` is called first.  With
    ``backend="numba"`` the right-hand side must have a compiled twin (``rhs.compiled()`` ->
    ``(kind, params, coef)``, :mod:`hpgm_ros.astro.dynamics_jit`); ``n_iterations`` is then 0.
    ``sensitivities`` (with ``stm``; at most ``rhs.n_sensitivities``): also integrate that many
    parameter columns d x / d p (zero at ``t0``), returned as ``PropagationResult.sensitivity``.
    The right-hand side's per-particle parameter rows (``rhs.n_param_rows``) ride along.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")
    sensitivities = int(sensitivities)
    if sensitivities and not stm:
        raise ValueError("parameter sensitivities need stm=True")
    if not 0 <= sensitivities <= int(getattr(rhs, "n_sensitivities", 0)):
        raise ValueError(f"this right-hand side has {getattr(rhs, 'n_sensitivities', 0)} parameter "
                         f"sensitivities, {sensitivities} asked")
    arr, single = _as_batch(states_nd)
    if not np.all(np.isfinite(arr)):
        raise ValueError("states_nd contains non-finite values")
    if not (np.isscalar(t0_nd) or np.ndim(t0_nd) == 0) or not np.isfinite(t0_nd):
        raise ValueError("t0_nd must be a finite scalar")
    t0 = float(t0_nd)
    scalar_out = np.ndim(t_out_nd) == 0
    t_out = np.atleast_1d(np.asarray(t_out_nd, dtype=float))
    if t_out.ndim != 1 or t_out.size == 0:
        raise ValueError("t_out_nd must be a scalar or a non-empty 1-D array, "
                         f"got shape {np.shape(t_out_nd)}")
    if not np.all(np.isfinite(t_out)):
        raise ValueError("t_out_nd contains non-finite values")
    if not (rtol > 0 and atol > 0):
        raise ValueError(f"rtol and atol must be positive, got rtol={rtol}, atol={atol}")
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if np.any(t_out > t0) and np.any(t_out < t0):
        raise ValueError("t_out_nd has times on both sides of t0_nd; call propagate once per direction")
    direction = -1.0 if np.any(t_out < t0) else 1.0
    max_steps = int(max_steps)

    N = arr.shape[0]
    M = t_out.size
    ncol = 6 + sensitivities                            # STM columns: state, then parameters
    n_par = int(getattr(rhs, "n_param_rows", 0))
    par = rhs.param_rows(N) if n_par else None          # (n_par, N) per-particle parameter rows
    D = (6 + 6 * ncol if stm else 6) + n_par
    # Distinct targets beyond t0 in integration order; outputs are expanded at the end.
    beyond = t_out[t_out != t0]
    targets = np.unique(beyond)
    if direction < 0:
        targets = targets[::-1]
    L = targets.size
    rhs.prepare(t0, float(targets[-1]) if L else t0)

    out_states = np.empty((L, N, 6))
    out_stm = np.empty((L, N, 6, ncol)) if stm else None
    status = np.zeros(N, dtype=np.int8)
    t_stop = np.full(N, t0)
    n_steps_all = np.zeros(N, dtype=np.int64)
    n_rej_all = np.zeros(N, dtype=np.int64)
    n_rhs = 0
    n_iter = 0

    re2 = float(earth_min_radius_nd) ** 2
    rm2 = float(moon_min_radius_nd) ** 2
    if first_step_nd is not None and not first_step_nd > 0:
        raise ValueError(f"first_step_nd must be positive, got {first_step_nd}")
    if chunk_size is None:
        chunk_size = _DEFAULT_CHUNK_STM if stm else _DEFAULT_CHUNK
    chunk_size = int(chunk_size)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if backend == "numba":
        from . import dynamics_jit

        kind, params, coef = rhs.compiled()
        X = arr if par is None else np.concatenate([arr, par.T], axis=1)
        (out_states, out_stm, status, t_stop, n_steps_all, n_rej_all,
         n_rhs) = dynamics_jit.propagate_compiled(
            kind, params, coef, X, t0, targets, direction, rtol=rtol, atol=atol, stm=stm,
            re2=re2, rm2=rm2, max_steps=max_steps, first_step=first_step_nd, n_threads=_compiled_threads,
            ncol=ncol, n_par=n_par)
        N = 0                                           # skip the numpy core below
    nmax = min(N, chunk_size)
    bufs = _Buffers(nmax, D, stm, rhs, ncol) if N > 0 else None
    ctx = dict(rhs=rhs, rtol=float(rtol), atol=float(atol), stm=stm, re2=re2, rm2=rm2,
               max_steps=max_steps, first_step=first_step_nd, t0=t0, targets=targets,
               direction=direction, out_states=out_states, out_stm=out_stm, status=status,
               t_stop=t_stop, n_steps=n_steps_all, n_rej=n_rej_all, ncol=ncol, par=par)
    # Blocks run one after the other until only stragglers (slow particles: close passes,
    # tight orbits) are left; the stragglers of all blocks are then pooled and finished
    # together, so the per-iteration overhead of a long tail is paid once, not per block.
    min_active = max(1, chunk_size // _STRAGGLER_FRACTION) if N > chunk_size else 0
    stragglers = []
    for c0 in range(0, N, chunk_size):
        act, c_rhs = _start_chunk(arr[c0:c0 + chunk_size], c0, bufs, ctx)
        n_rhs += c_rhs
        if act is None:
            continue
        c_rhs, c_iter = _advance(act, bufs, ctx, min_active)
        n_rhs += c_rhs
        n_iter += c_iter
        if act.n:
            stragglers.append(act)
    while stragglers:
        pool = _Active.concat(stragglers)
        stragglers = []
        for c0 in range(0, pool.n, chunk_size):
            part = pool.subset(slice(c0, c0 + chunk_size))
            c_rhs, c_iter = _advance(part, bufs, ctx, 0)
            n_rhs += c_rhs
            n_iter += c_iter

    N = arr.shape[0]
    # ---- assemble outputs in the requested order ----
    at_t0 = t_out == t0
    pos = None
    if L > 0:
        pos = np.searchsorted(targets[::-1] if direction < 0 else targets, t_out[~at_t0])
        if direction < 0:
            pos = L - 1 - pos
    if not at_t0.any() and np.array_equal(pos, np.arange(L)):
        states_out, stm_out = out_states, out_stm      # already in order: no copy
    else:
        states_out = np.empty((M, N, 6))
        stm_out = np.empty((M, N, 6, ncol)) if stm else None
        states_out[at_t0] = arr
        if stm:
            stm_out[at_t0] = np.eye(6, ncol)
        if L > 0:
            states_out[~at_t0] = out_states[pos]
            if stm:
                stm_out[~at_t0] = out_stm[pos]
    if scalar_out:
        states_out = states_out[0]
        stm_out = stm_out[0] if stm else None
    if single:
        states_out = states_out[..., 0, :]
        if stm:
            stm_out = stm_out[..., 0, :, :]
        status, t_stop, n_steps_all, n_rej_all = status[0], t_stop[0], n_steps_all[0], n_rej_all[0]
    sens = None
    if sensitivities:
        stm_out, sens = np.ascontiguousarray(stm_out[..., :6]), np.ascontiguousarray(stm_out[..., 6:])
    t_report = float(t_out[0]) if scalar_out else t_out.copy()
    return PropagationResult(t_nd=t_report, states=states_out, stm=stm_out, status=status,
                             t_stop_nd=t_stop, n_steps=n_steps_all, n_rejected=n_rej_all,
                             n_rhs_evals=int(n_rhs), n_iterations=int(n_iter), sensitivity=sens)


def _fill_stopped(out_states, out_stm, jn, gidx, Y, L):
    """Write the last state of stopped particles into every output slot from ``jn`` on.

    ``jn`` (m,) next output index, ``gidx`` (m,) global particle index, ``Y`` (D, m) SoA.
    """
    mask = np.arange(L)[:, None] >= jn[None, :]
    jj, ii = np.nonzero(mask)
    if jj.size == 0:
        return
    out_states[jj, gidx[ii]] = Y[:6, ii].T
    if out_stm is not None:
        ncol = out_stm.shape[-1]
        out_stm[jj, gidx[ii]] = Y[6:6 + 6 * ncol, ii].T.reshape(-1, 6, ncol)


# Particles per vectorised block: small enough that the 13 stage rows stay in cache and that
# the buffers are reused across calls, large enough to amortise the per-call numpy overhead.
_DEFAULT_CHUNK = 16384
_DEFAULT_CHUNK_STM = 4096
# A block hands its particles to the straggler pool once fewer than chunk / this remain.
_STRAGGLER_FRACTION = 8


class _Buffers:
    """Buffers of one block of up to ``nmax`` particles, reused for every block and step."""

    def __init__(self, nmax: int, D: int, stm: bool, rhs: SoARHS, ncol: int = 6):
        self.ws = rhs.workspace(nmax, stm) if ncol == 6 else rhs.workspace(nmax, stm, ncol=ncol)
        self.ts = np.empty(nmax) if rhs.time_dependent else None   # stage times
        self.k = np.empty(13 * D * nmax)      # stage derivatives K, (13, D, n) prefix views
        self.tmp = np.empty(D * nmax)         # stage state
        self.ynew = np.empty(D * nmax)        # candidate state at t + h
        self.D = D


class _Active:
    """Per-particle integration state of a set of active particles (structure of arrays)."""

    FIELDS = ("t", "h", "idx", "jn", "steps", "nrej", "rejected_last")

    def __init__(self, y, f, **fields):
        self.y, self.f = y, f
        for k in self.FIELDS:
            setattr(self, k, fields[k])

    @property
    def n(self) -> int:
        return self.idx.size

    def subset(self, keep):
        return _Active(np.ascontiguousarray(self.y[:, keep]), np.ascontiguousarray(self.f[:, keep]),
                       **{k: getattr(self, k)[keep] for k in self.FIELDS})

    @staticmethod
    def concat(parts):
        return _Active(np.concatenate([p.y for p in parts], axis=1),
                       np.concatenate([p.f for p in parts], axis=1),
                       **{k: np.concatenate([getattr(p, k) for p in parts]) for k in _Active.FIELDS})


def _start_chunk(arr, c0, bufs, ctx):
    """Initial derivative, impact-at-start check and initial steps of particles ``c0 ..``.

    Returns ``(_Active or None, particle-RHS evaluations)``.
    """
    rhs, rtol, atol, stm = ctx["rhs"], ctx["rtol"], ctx["atol"], ctx["stm"]
    re2, rm2 = ctx["re2"], ctx["rm2"]
    t0, targets, direction = ctx["t0"], ctx["targets"], ctx["direction"]
    out_states, out_stm, status = ctx["out_states"], ctx["out_stm"], ctx["status"]
    D = bufs.D
    ws = bufs.ws
    L = targets.size
    n = arr.shape[0]
    n_rhs = 0

    y = np.empty((D, n))
    y[:6] = arr.T
    ncol = ctx["ncol"]
    if stm:
        y[6:6 + 6 * ncol] = np.eye(6, ncol).reshape(6 * ncol, 1)
    if ctx["par"] is not None:
        y[D - ctx["par"].shape[0]:] = ctx["par"][:, c0:c0 + n]
    idx = np.arange(c0, c0 + n)

    # Initial derivative (also tells whether a particle starts inside a body).
    f = np.empty((D, n))
    ws.r1min[:n] = np.inf
    ws.r2min[:n] = np.inf
    t_start = np.full(n, t0) if rhs.time_dependent else None
    rhs(t_start, y, f, ws, n, stm)
    n_rhs += n
    inside_e = ws.r1min[:n] < re2
    inside_m = (ws.r2min[:n] < rm2) & ~inside_e
    status[idx[inside_e]] = STATUS_EARTH_IMPACT
    status[idx[inside_m]] = STATUS_MOON_IMPACT
    if L == 0:
        return None, n_rhs

    t = np.full(n, t0)
    span = abs(targets[-1] - t0)
    # ---- initial step (Hairer, Norsett & Wanner II.4, as scipy's select_initial_step) ----
    if ctx["first_step"] is not None:
        h_abs = np.full(n, min(float(ctx["first_step"]), span))
    else:
        scale = atol + np.abs(y[:6]) * rtol
        d0 = np.sqrt(np.mean((y[:6] / scale) ** 2, axis=0))
        d1 = np.sqrt(np.mean((f[:6] / scale) ** 2, axis=0))
        with np.errstate(divide="ignore", invalid="ignore"):
            h0 = np.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / d1)
        h0 = np.minimum(h0, span)
        y1 = y + (h0 * direction) * f
        f1 = np.empty_like(f)
        ws.r1min[:n] = np.inf
        ws.r2min[:n] = np.inf
        rhs(t_start + h0 * direction if rhs.time_dependent else None, y1, f1, ws, n, stm)
        n_rhs += n
        d2 = np.sqrt(np.mean(((f1[:6] - f[:6]) / scale) ** 2, axis=0)) / h0
        dmax = np.maximum(d1, d2)
        with np.errstate(divide="ignore"):
            h1 = np.where(dmax <= 1e-15, np.maximum(1e-6, h0 * 1e-3), (0.01 / dmax) ** (1.0 / 8.0))
        h_abs = np.minimum(np.minimum(100 * h0, h1), span)
        del y1, f1
    h = direction * h_abs
    jn = np.zeros(n, dtype=np.int64)
    steps = np.zeros(n, dtype=np.int64)
    nrej = np.zeros(n, dtype=np.int64)
    rejected_last = np.zeros(n, dtype=bool)

    # Particles that start inside a body are stopped before the first step.
    act = _Active(y, f, t=t, h=h, idx=idx, jn=jn, steps=steps, nrej=nrej, rejected_last=rejected_last)
    first_stop = inside_e | inside_m
    if first_stop.any():
        _fill_stopped(out_states, out_stm, jn[first_stop], idx[first_stop], y[:, first_stop], L)
        act = act.subset(~first_stop)
    return act, n_rhs


def _advance(act, bufs, ctx, min_active=0):
    """Step the active particles until fewer than ``min_active`` (or none) remain.

    Finished and stopped particles are written into the ``ctx`` outputs and dropped; the
    survivors stay in ``act`` (updated in place).  Returns ``(particle-RHS evaluations,
    iterations)``.
    """
    rhs, rtol, atol, stm = ctx["rhs"], ctx["rtol"], ctx["atol"], ctx["stm"]
    re2, rm2, max_steps = ctx["re2"], ctx["rm2"], ctx["max_steps"]
    targets, direction = ctx["targets"], ctx["direction"]
    out_states, out_stm, status = ctx["out_states"], ctx["out_stm"], ctx["status"]
    D = bufs.D
    ws = bufs.ws
    L = targets.size
    y, f = act.y, act.f
    t, h, idx, jn = act.t, act.h, act.idx, act.jn
    steps, nrej, rejected_last = act.steps, act.nrej, act.rejected_last
    n = idx.size
    n_rhs = 0
    n_iter = 0
    timed = rhs.time_dependent
    while n > 0 and n >= min_active:
        n_iter += 1
        K = bufs.k[: 13 * D * n].reshape(13, D, n)
        K2 = K.reshape(13, D * n)
        tmp = bufs.tmp[: D * n].reshape(D, n)
        tmp_flat = tmp.reshape(D * n)
        ynew = bufs.ynew[: D * n].reshape(D, n)
        r1min, r2min = ws.r1min[:n], ws.r2min[:n]
        r1min.fill(np.inf)
        r2min.fill(np.inf)

        target = targets[jn]
        t_new = t + h
        clip = direction * (t_new - target) >= 0.0
        hs = np.where(clip, target - t, h)
        t_new = np.where(clip, target, t_new)

        # ---- the 12 DOP853 stages over the active set ----
        np.copyto(K[0], f)
        ts = bufs.ts[:n] if timed else None
        for s, j0, a in _A_ROWS:
            np.dot(a, K2[j0:s], out=tmp_flat)          # sum_j a_sj k_j (one BLAS gemv)
            tmp *= hs
            tmp += y
            if timed:
                np.multiply(hs, _C[s], out=ts)
                ts += t
            rhs(ts, tmp, K[s], ws, n, stm)
        np.dot(_B, K2[:_NS], out=ynew.reshape(D * n))
        ynew *= hs
        ynew += y
        rhs(t_new if timed else None, ynew, K[_NS], ws, n, stm)  # f(y_new): error estimate, FSAL
        n_rhs += _NS * n

        # ---- error norm on the 6 state rows (scipy's DOP853 estimate, 5th/3rd-order blend) ----
        e35 = np.dot(_E35, K2[:, : 6 * n]).reshape(2, 6, n)
        scale = np.maximum(np.abs(y[:6]), np.abs(ynew[:6]))
        scale *= rtol
        scale += atol
        e35 /= scale
        e35 *= e35
        e3sq = e35[0].sum(axis=0)
        e5sq = e35[1].sum(axis=0)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            err = np.abs(hs) * e5sq / np.sqrt((e5sq + 0.01 * e3sq) * 6.0)
            err = np.where((e5sq == 0) & (e3sq == 0), 0.0, err)
            err = np.where(np.isfinite(err), err, np.inf)
            fac = np.where(err == 0, _MAX_FACTOR, _SAFETY * err**_ERR_EXP)
        acc = err < 1.0
        fac_acc = np.minimum(_MAX_FACTOR, fac)
        fac_acc = np.where(rejected_last, np.minimum(1.0, fac_acc), fac_acc)
        fac_rej = np.maximum(_MIN_FACTOR, fac)
        h_next = hs * np.where(acc, fac_acc, fac_rej)
        # A clipped, accepted step keeps the step it would have taken unclipped.
        h_next = np.where(acc & clip & (np.abs(h) > np.abs(h_next)), h, h_next)
        rejected_last = ~acc
        steps += 1
        nrej += ~acc

        np.copyto(y, ynew, where=acc)
        np.copyto(f, K[_NS], where=acc)
        t = np.where(acc, t_new, t)

        # ---- impacts (closest stage of an accepted step), outputs, stopping ----
        hit_e = acc & (r1min < re2)
        hit_m = acc & (r2min < rm2) & ~hit_e
        hit = hit_e | hit_m
        reached = acc & clip & ~hit
        if reached.any():
            ri = np.flatnonzero(reached)
            out_states[jn[ri], idx[ri]] = y[:6, ri].T
            if stm:
                ncol = out_stm.shape[-1]
                out_stm[jn[ri], idx[ri]] = y[6:6 + 6 * ncol, ri].T.reshape(-1, 6, ncol)
            jn[ri] += 1
        done = reached & (jn == L)
        with np.errstate(invalid="ignore"):
            tiny = np.abs(h_next) < 10.0 * np.abs(np.spacing(t))
        stall = ~done & ~hit & ((steps >= max_steps) | tiny | ~np.isfinite(h_next))
        stop = done | hit | stall
        h = h_next
        if stop.any():
            si = np.flatnonzero(stop)
            gi = idx[si]
            status[gi[hit_e[si]]] = STATUS_EARTH_IMPACT
            status[gi[hit_m[si]]] = STATUS_MOON_IMPACT
            status[gi[stall[si]]] = STATUS_MAX_STEPS
            ctx["t_stop"][gi] = t[si]
            ctx["n_steps"][gi] = steps[si]
            ctx["n_rej"][gi] = nrej[si]
            early = si[~done[si]]
            if early.size:
                _fill_stopped(out_states, out_stm, jn[early], idx[early], y[:, early], L)
            keep = ~stop
            y = np.ascontiguousarray(y[:, keep])
            f = np.ascontiguousarray(f[:, keep])
            t, h, idx, jn = t[keep], h[keep], idx[keep], jn[keep]
            steps, nrej, rejected_last = steps[keep], nrej[keep], rejected_last[keep]
            n = idx.size
    act.y, act.f = y, f
    act.t, act.h, act.idx, act.jn = t, h, idx, jn
    act.steps, act.nrej, act.rejected_last = steps, nrej, rejected_last
    return n_rhs, n_iter


# Public names of the kernels the ephemeris dynamics and the benchmarks share with this module.
as_batch, Workspace, rhs_soa, stm_gradient_rows = _as_batch, _Workspace, _rhs_soa, _stm_gradient_rows
