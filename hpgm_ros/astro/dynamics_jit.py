"""Compiled (numba) backend of the batch propagator: the same DOP853 per particle, in machine code.

:func:`hpgm_ros.astro.dynamics.propagate_with` with ``backend="numba"`` lands here.  Each particle
is carried on its own by a scalar DOP853 loop compiled with numba (LLVM, at run time): the same
tableau (scipy's), the same error norm on the six state rows, the same step controller, initial
step, output clipping, impact checks (closest stage of an accepted step) and step guard as the
numpy structure-of-arrays core, so results agree with it to the integration tolerance (not to
the bit: sums run in a different order; ``test/test_dynamics_jit.py`` checks them with relative
tolerances, and the STMs against finite differences).

Why compiled: the numpy core makes ~40 array passes per stage over the whole active set; here
16 particles advance in lockstep lanes (each lane with its own time, step, controller, outputs;
an idle lane is refilled from the queue at once), so a step stays in L1 cache and LLVM
vectorises the right-hand side (sqrt, division) across the lanes.  Lanes never mix: a
particle's result does not depend on which lane or neighbours it had.

Threads: the compiled driver releases the GIL (``nogil``), so :func:`propagate_compiled` splits
the particles into blocks that ``n_threads`` threads carry at once (default
:func:`hpgm_ros.astro.dynamics.compiled_threads`, 1: the program runs one thread per pool and
studies scale out over processes; :func:`hpgm_ros.threads.limit_threads` sets it from
``--propagator-threads``).  A particle's result does not depend on its block, so
the states are bit-identical for any thread count (``test/test_dynamics_jit.py``).

Right-hand sides (``kind``): 0 = CR3BP (synodic nondim; ``params[0] = mu``), 1 = ephemeris
(Earth, Moon, Sun point masses, optional zonals J2-J4 and SRP with the conical shadows, nondim
GCRS; ``params`` and the Chebyshev coefficients of :class:`hpgm_ros.astro.ephemeris.SpanInterpolant`,
see :func:`ephemeris_params`; the physics of :mod:`hpgm_ros.astro.ephemeris_dynamics`).  Both
with the variational equations (42 rows) on request; the ephemeris one also with the AMR
sensitivity column (a 6 x 7 STM block) and a per-particle area-to-mass row after it.

First call: numba compiles the kernels (30-55 s measured at load average 8-14 on the 2-core
development machine) and caches the machine code beside this file (``__pycache__``,
``cache=True``), so later processes load it in ~0.5 s.  numba is optional: :func:`available`
says whether it imports.

Trust of the cache (docs/RELIABILITY.md, "numba cache"): numba loads its cache files (an index
and the compiled code, read with ``pickle``) from ``hpgm_ros/astro/__pycache__``, or, where that
is not writable, from a per-user directory (``~/.cache/numba``, or ``NUMBA_CACHE_DIR``). Anyone
who can write there can run code in every process that uses the numba backend, so the directory
must be writable only by the user running hpgm_ros (a venv of one's own is; a shared writable
install is not). ``HPGM_NUMBA_CACHE=0`` compiles without any cache (nothing read or written;
every process then compiles on first use).
"""
from __future__ import annotations

import math
import os

import numpy as np
from scipy.integrate._ivp import dop853_coefficients as _dop853

__all__ = ["available", "warm_up", "cache_dir", "propagate_compiled", "ephemeris_params", "KIND_CR3BP", "KIND_EPHEMERIS"]

KIND_CR3BP = 0
KIND_EPHEMERIS = 1

_NS = _dop853.N_STAGES
_A = np.ascontiguousarray(_dop853.A[:_NS, :_NS], dtype=np.float64)
_B = np.ascontiguousarray(_dop853.B, dtype=np.float64)
_E3 = np.ascontiguousarray(_dop853.E3, dtype=np.float64)
_E5 = np.ascontiguousarray(_dop853.E5, dtype=np.float64)
_C = np.ascontiguousarray(_dop853.C[:_NS], dtype=np.float64)

#: Whether numba's on-disk cache is used (``HPGM_NUMBA_CACHE=0`` turns it off; module docstring).
CACHE = os.environ.get("HPGM_NUMBA_CACHE", "1").strip() != "0"

try:  # pragma: no cover - exercised where numba is installed
    import numba as _nb
    _HAVE_NUMBA = True
    njit = _nb.njit(cache=CACHE, fastmath=False, nogil=True, error_model="numpy")
except ImportError:  # pragma: no cover
    _nb = None
    _HAVE_NUMBA = False

    def njit(fn):
        return fn


_pool = None            # (threads, ThreadPoolExecutor) reused across calls
#: Fewest particles per block of a threaded propagation (smaller sets run on one thread).
MIN_BLOCK = 1024
#: Blocks per thread: the pool hands them out as threads free up, which balances particles of
#: very different cost (close passes, impacts) across the threads.
BLOCKS_PER_THREAD = 8


def _executor(n: int):
    global _pool
    if _pool is None or _pool[0] != n:
        from concurrent.futures import ThreadPoolExecutor
        if _pool is not None:
            _pool[1].shutdown(wait=False)
        _pool = (n, ThreadPoolExecutor(max_workers=n, thread_name_prefix="hpgm-propagate"))
    return _pool[1]


def available() -> bool:
    """True when numba imports (the ``numba`` backend can run)."""
    return _HAVE_NUMBA


#: Layout of the ephemeris ``params`` vector (:func:`ephemeris_params`).
_P_GM_E, _P_GM_M, _P_GM_S_DIRECT, _P_ZONAL, _P_SRP, _P_SHADOW, _P_GM_S, _P_SRP_UNIT, _P_AMR = range(9)
_P_T_LO, _P_PIECE, _P_NPC, _P_NROWS = 9, 10, 11, 12
_P_POLE = 13               # 3 values
_P_RADII = 16              # Sun, Earth, Moon shadow radii (nondim)
_P_ZCOEF = 19              # (3, 5, 5) zonal polynomial coefficients, degrees 2-4
_P_LEN = _P_ZCOEF + 75


def ephemeris_params(rhs) -> tuple[np.ndarray, np.ndarray]:
    """``(params, coef)`` of an :class:`~hpgm_ros.astro.ephemeris_dynamics.EphemerisRHS` whose
    ``prepare`` has run: params = [gm_e, gm_m, gm_s_direct, zonal (0/1), srp mode (0 none or
    folded into gm_s_direct, 1 per-particle coefficient), shadow (0/1), gm_s, srp per unit AMR,
    scalar AMR, t_lo, piece, n_pieces, n_rows, pole (3), shadow radii (3), zonal coefficients
    (75)] (nondim), coef = (pieces, rows, degree + 1) Chebyshev coefficients."""
    if rhs.bodies != "interpolant" or rhs.interp is None:
        raise ValueError("the numba backend needs the interpolant bodies (bodies='interpolant')")
    it = rhs.interp
    params = np.zeros(_P_LEN)
    srp_mode = 1.0 if (rhs.srp and (rhs.shadow or rhs.per_particle_amr)) else 0.0
    params[:_P_POLE] = [rhs.gm_e, rhs.gm_m, rhs.gm_s_direct, 1.0 if rhs.zonal_degrees else 0.0, srp_mode,
                        1.0 if rhs.shadow else 0.0, rhs.gm_s, rhs.srp_unit_nd,
                        0.0 if rhs.per_particle_amr else rhs.area_to_mass_m2_kg,
                        it.t_lo, it.piece, float(it.n_pieces), float(it.n_rows)]
    params[_P_POLE:_P_POLE + 3] = rhs.pole
    params[_P_RADII:_P_RADII + 3] = rhs.shadow_radii_nd
    params[_P_ZCOEF:] = rhs.zonal_coef.reshape(-1)
    return params, np.ascontiguousarray(it.coef, dtype=np.float64)


#: Particles advanced together in lockstep (two AVX-512 vectors of doubles, four AVX2 ones;
#: 16 ran ~15 % faster than 8 on the development machine, the extra lanes hide sqrt/div latency):
#: every stage loop runs over the lanes, so LLVM vectorises the right-hand side (sqrt, division)
#: across particles while each lane keeps its own time, step, controller and outputs.
LANES = 16
#: Particles whose initial derivative and first step are computed in one batch (memory bound).
_INIT_CHUNK = 4096


# ---- kernels (module level, so numba can cache their machine code) ----
A, B, E3, E5, C = _A, _B, _E3, _E5, _C   # frozen into the machine code as constants
W = LANES

@njit
def stm_rows(Y, F, g, coriolis, nc):
    """Phi_r' = Phi_v, Phi_v' = G Phi_r (+ W Phi_v for the rotating frame), lane-wise; the STM
    is 6 x ``nc`` (row-major from row 6; columns beyond 6 are parameter sensitivities)."""
    for j in range(nc):
        for w in range(W):
            p0 = Y[6 + j, w]
            p1 = Y[6 + nc + j, w]
            p2 = Y[6 + 2 * nc + j, w]
            F[6 + j, w] = Y[6 + 3 * nc + j, w]
            F[6 + nc + j, w] = Y[6 + 4 * nc + j, w]
            F[6 + 2 * nc + j, w] = Y[6 + 5 * nc + j, w]
            F[6 + 3 * nc + j, w] = g[0, w] * p0 + g[3, w] * p1 + g[4, w] * p2
            F[6 + 4 * nc + j, w] = g[3, w] * p0 + g[1, w] * p1 + g[5, w] * p2
            F[6 + 5 * nc + j, w] = g[4, w] * p0 + g[5, w] * p1 + g[2, w] * p2
    if coriolis:
        for j in range(6):
            for w in range(W):
                F[24 + j, w] += 2.0 * Y[30 + j, w]
                F[30 + j, w] -= 2.0 * Y[24 + j, w]

@njit
def cr3bp(t, Y, F, params, coef, stm, dist, scr, basis, nc, poff, npar):
    mu = params[0]
    g = scr[9:15]
    for w in range(W):
        x = Y[0, w]
        yy = Y[1, w]
        z = Y[2, w]
        dx1 = x + mu
        dx2 = x - (1.0 - mu)
        rho = yy * yy + z * z
        r1s = dx1 * dx1 + rho
        r2s = dx2 * dx2 + rho
        c1 = (1.0 - mu) / (math.sqrt(r1s) * r1s)
        c2 = mu / (math.sqrt(r2s) * r2s)
        cs = c1 + c2
        F[0, w] = Y[3, w]
        F[1, w] = Y[4, w]
        F[2, w] = Y[5, w]
        F[3, w] = x - (c1 * dx1 + c2 * dx2) + 2.0 * Y[4, w]
        F[4, w] = yy - cs * yy - 2.0 * Y[3, w]
        F[5, w] = -cs * z
        dist[0, w] = r1s
        dist[1, w] = r2s
        scr[17, w] = c1
        scr[18, w] = c2
    if not stm:
        return
    for w in range(W):   # gravity gradient (pseudo-potential Hessian) for the STM
        dx1 = Y[0, w] + mu
        dx2 = Y[0, w] - (1.0 - mu)
        yy = Y[1, w]
        z = Y[2, w]
        c1 = scr[17, w]
        c2 = scr[18, w]
        cs = c1 + c2
        d1 = 3.0 * c1 / dist[0, w]
        d2 = 3.0 * c2 / dist[1, w]
        ds = d1 + d2
        tt = d1 * dx1 + d2 * dx2
        g[0, w] = d1 * dx1 * dx1 + d2 * dx2 * dx2 - cs + 1.0
        g[1, w] = ds * yy * yy - cs + 1.0
        g[2, w] = ds * z * z - cs
        g[3, w] = tt * yy
        g[4, w] = tt * z
        g[5, w] = ds * yy * z
    stm_rows(Y, F, g, True, 6)

@njit
def lit(sx, sy, sz, s2, ex, ey, ez, e2, rsun, rbody):
    """Lit fraction of the Sun's disc past one sphere (conical model, Montenbruck & Gill 3.4.2):
    ``s`` body -> object, ``e`` Sun -> object (squared norms ``s2``, ``e2``)."""
    sn = math.sqrt(s2)
    en = math.sqrt(e2)
    cosc = (sx * ex + sy * ey + sz * ez) / (sn * en)
    sa = min(rsun / en, 1.0)
    sb = min(rbody / sn, 1.0)
    if cosc <= math.sqrt((1.0 - sa * sa) * (1.0 - sb * sb)) - sa * sb:
        return 1.0                       # c >= a + b (cos c <= cos(a + b)): no occultation
    a = math.asin(sa)
    b = math.asin(sb)
    c = math.acos(min(max(cosc, -1.0), 1.0))
    if c >= a + b:
        return 1.0
    if c <= b - a:
        return 0.0
    if c <= a - b:
        return 1.0 - (b / a) ** 2
    x = (c * c + a * a - b * b) / (2.0 * c)
    y = math.sqrt(max(a * a - x * x, 0.0))
    area = (a * a * math.acos(min(max(x / a, -1.0), 1.0))
            + b * b * math.acos(min(max((c - x) / b, -1.0), 1.0)) - c * y)
    return min(max(1.0 - area / (math.pi * a * a), 0.0), 1.0)

@njit
def zpoly(params, n, q, u):
    """Zonal polynomial ``q`` of degree ``n`` at ``u`` (coefficients at params[_P_ZCOEF:])."""
    base = _P_ZCOEF + (n - 2) * 25 + q * 5
    acc = params[base + 4]
    for j in range(3, -1, -1):
        acc = acc * u + params[base + j]
    return acc

@njit
def ephem(t, Y, F, params, coef, stm, dist, scr, basis, nc, poff, npar):
    gm_e, gm_m, gm_s_direct = params[_P_GM_E], params[_P_GM_M], params[_P_GM_S_DIRECT]
    has_z, srp_mode, has_shadow = params[_P_ZONAL] != 0.0, params[_P_SRP] != 0.0, params[_P_SHADOW] != 0.0
    gm_s, srp_unit, amr0 = params[_P_GM_S], params[_P_SRP_UNIT], params[_P_AMR]
    t_lo, piece, npc = params[_P_T_LO], params[_P_PIECE], int(params[_P_NPC])
    px, py, pz = params[_P_POLE], params[_P_POLE + 1], params[_P_POLE + 2]
    r_sun, r_earth, r_moon = params[_P_RADII], params[_P_RADII + 1], params[_P_RADII + 2]
    sens = stm and nc > 6
    per_coef = srp_mode or sens
    nb = coef.shape[2]
    bd = scr[0:9]
    g = scr[9:15]
    seg = np.empty(W, dtype=np.int64)
    # Chebyshev evaluation of Moon (rows 0-2), Sun (3-5), Earth's acceleration by them (6-8).
    for w in range(W):
        if npc == 1:
            sg = 0
            xc = (t[w] - t_lo) * (2.0 / piece) - 1.0
        else:
            u = (t[w] - t_lo) / piece
            sf = min(max(math.floor(u), 0.0), npc - 1.0)
            sg = int(sf)
            xc = 2.0 * (u - sf) - 1.0
        seg[w] = sg
        basis[0, w] = 1.0
        basis[1, w] = min(max(xc, -1.0), 1.0)
    for j in range(2, nb):
        for w in range(W):
            basis[j, w] = 2.0 * basis[1, w] * basis[j - 1, w] - basis[j - 2, w]
    for r in range(9):
        for w in range(W):
            acc = 0.0
            for j in range(nb):
                acc += coef[seg[w], r, j] * basis[j, w]
            bd[r, w] = acc
    for w in range(W):
        rx, ry, rz = Y[0, w], Y[1, w], Y[2, w]
        dx, dy, dz = rx - bd[0, w], ry - bd[1, w], rz - bd[2, w]
        ex, ey, ez = rx - bd[3, w], ry - bd[4, w], rz - bd[5, w]
        r2 = rx * rx + ry * ry + rz * rz
        dm2 = dx * dx + dy * dy + dz * dz
        ds2 = ex * ex + ey * ey + ez * ez
        ce = gm_e / (math.sqrt(r2) * r2)
        cm = gm_m / (math.sqrt(dm2) * dm2)
        e3 = math.sqrt(ds2) * ds2
        if per_coef:
            nu = 1.0
            if has_shadow:
                nu = (lit(rx, ry, rz, r2, ex, ey, ez, ds2, r_sun, r_earth)
                      * lit(dx, dy, dz, dm2, ex, ey, ez, ds2, r_sun, r_moon))
            amr = Y[poff, w] if npar > 0 else amr0
            unit = nu * srp_unit
            cs = (gm_s - unit * amr) / e3
            scr[23, w] = unit / e3
        else:
            cs = gm_s_direct / e3
        F[0, w] = Y[3, w]
        F[1, w] = Y[4, w]
        F[2, w] = Y[5, w]
        ax = -(ce * rx + cm * dx + cs * ex + bd[6, w])
        ay = -(ce * ry + cm * dy + cs * ey + bd[7, w])
        az = -(ce * rz + cm * dz + cs * ez + bd[8, w])
        dist[0, w] = r2
        dist[1, w] = dm2
        if has_z:
            s = 1.0 / math.sqrt(r2)
            u = (px * rx + py * ry + pz * rz) * s
            gA = 0.0
            gB = 0.0
            for n in range(2, 5):
                sp = s ** (n + 2)
                gB += sp * zpoly(params, n, 1, u)
                gA += sp * s * zpoly(params, n, 0, u)
            ax += gB * px - gA * rx
            ay += gB * py - gA * ry
            az += gB * pz - gA * rz
            scr[21, w] = gA
        F[3, w] = ax
        F[4, w] = ay
        F[5, w] = az
        for k in range(npar):
            F[poff + k, w] = 0.0
        scr[17, w] = ce
        scr[18, w] = cm
        scr[19, w] = cs
        scr[20, w] = ds2
    if not stm:
        return
    for w in range(W):   # gravity gradient for the STM
        rx, ry, rz = Y[0, w], Y[1, w], Y[2, w]
        dx, dy, dz = rx - bd[0, w], ry - bd[1, w], rz - bd[2, w]
        ex, ey, ez = rx - bd[3, w], ry - bd[4, w], rz - bd[5, w]
        r2 = dist[0, w]
        ce, cm, cs = scr[17, w], scr[18, w], scr[19, w]
        csum = ce + cm + cs
        fe = 3.0 * ce / r2
        fm = 3.0 * cm / dist[1, w]
        fs = 3.0 * cs / scr[20, w]
        g[0, w] = fe * rx * rx + fm * dx * dx + fs * ex * ex - csum
        g[1, w] = fe * ry * ry + fm * dy * dy + fs * ey * ey - csum
        g[2, w] = fe * rz * rz + fm * dz * dz + fs * ez * ez - csum
        g[3, w] = fe * rx * ry + fm * dx * dy + fs * ex * ey
        g[4, w] = fe * rx * rz + fm * dx * dz + fs * ex * ez
        g[5, w] = fe * ry * rz + fm * dy * dz + fs * ey * ez
        if has_z:
            s = 1.0 / math.sqrt(r2)
            u = (px * rx + py * ry + pz * rz) * s
            gA = scr[21, w]
            hD = 0.0
            hE = 0.0
            hF = 0.0
            for n in range(2, 5):
                sp3 = s ** (n + 3)
                hF += sp3 * zpoly(params, n, 4, u)
                hE += sp3 * s * zpoly(params, n, 3, u)
                hD += sp3 * s * s * zpoly(params, n, 2, u)
            g[0, w] += hD * rx * rx - 2.0 * hE * px * rx + hF * px * px - gA
            g[1, w] += hD * ry * ry - 2.0 * hE * py * ry + hF * py * py - gA
            g[2, w] += hD * rz * rz - 2.0 * hE * pz * rz + hF * pz * pz - gA
            g[3, w] += hD * rx * ry - hE * (px * ry + rx * py) + hF * px * py
            g[4, w] += hD * rx * rz - hE * (px * rz + rx * pz) + hF * px * pz
            g[5, w] += hD * ry * rz - hE * (py * rz + ry * pz) + hF * py * pz
    stm_rows(Y, F, g, False, nc)
    if sens:   # d/dt (d v / d AMR) += d a_SRP / d AMR = nu k e / |e|^3
        for w in range(W):
            f = scr[23, w]
            F[6 + 3 * nc + 6, w] += f * (Y[0, w] - bd[3, w])
            F[6 + 4 * nc + 6, w] += f * (Y[1, w] - bd[4, w])
            F[6 + 5 * nc + 6, w] += f * (Y[2, w] - bd[5, w])

@njit
def rhs(kind, t, Y, F, params, coef, stm, dist, scr, basis, nc, poff, npar):
    if kind == 0:
        cr3bp(t, Y, F, params, coef, stm, dist, scr, basis, nc, poff, npar)
    else:
        ephem(t, Y, F, params, coef, stm, dist, scr, basis, nc, poff, npar)

@njit
def spacing(t):
    a = abs(t)
    if a == 0.0:
        return 5e-324
    m, e = math.frexp(a)
    return math.ldexp(1.0, e - 53)

@njit
def write_out(out_states, out_stm, stm, j0, j1, p, Y, w, nc):
    for j in range(j0, j1):
        for i in range(6):
            out_states[j, p, i] = Y[i, w]
        if stm:
            for i in range(6 * nc):
                out_stm[j, p, i // nc, i % nc] = Y[6 + i, w]

@njit
def load(Y, X, p, w, stm, nc, poff, npar):
    """Lane ``w`` of ``Y`` <- particle ``p``: state, identity STM (zero sensitivities), parameters."""
    for i in range(6):
        Y[i, w] = X[p, i]
    if stm:
        for i in range(6 * nc):
            Y[6 + i, w] = 1.0 if i // nc == i % nc else 0.0
    for k in range(npar):
        Y[poff + k, w] = X[p, 6 + k]

@njit
def init_chunk(kind, X, c0, c1, t0, L, span, direction, rtol, atol, stm, re2, rm2, first_step,
               params, coef, out_states, out_stm, status, t_stop, F0, H0, dist, scr, basis, nc, npar):
    """Initial derivative (impact-at-start check) and first step of particles c0..c1-1."""
    poff = (6 + 6 * nc if stm else 6)
    D = poff + npar
    Yi = np.empty((D, W))
    Fi = np.empty((D, W))
    Ti = np.empty((D, W))
    F1 = np.empty((D, W))
    tv = np.empty(W)
    n_rhs = 0
    for b in range(c0, c1, W):
        for w in range(W):
            p = min(b + w, c1 - 1)
            load(Yi, X, p, w, stm, nc, poff, npar)
            for k in range(npar):
                Ti[poff + k, w] = Yi[poff + k, w]
            tv[w] = t0
        rhs(kind, tv, Yi, Fi, params, coef, stm, dist, scr, basis, nc, poff, npar)
        nv = min(W, c1 - b)
        n_rhs += nv
        if first_step <= 0.0 and L > 0:
            for w in range(W):
                s0 = 0.0
                s1 = 0.0
                for i in range(6):
                    sc = atol + abs(Yi[i, w]) * rtol
                    s0 += (Yi[i, w] / sc) ** 2
                    s1 += (Fi[i, w] / sc) ** 2
                d0 = math.sqrt(s0 / 6.0)
                d1 = math.sqrt(s1 / 6.0)
                h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
                h0 = min(h0, span)
                scr[15, w] = h0
                scr[16, w] = d1
                for i in range(6):
                    Ti[i, w] = Yi[i, w] + (h0 * direction) * Fi[i, w]
                tv[w] = t0 + h0 * direction
            rhs(kind, tv, Ti, F1, params, coef, False, dist[2:4], scr, basis, nc, poff, npar)
            n_rhs += nv
        for w in range(nv):
            p = b + w
            st = 0
            if dist[0, w] < re2:
                st = 1
            elif dist[1, w] < rm2:
                st = 2
            status[p] = st
            t_stop[p] = t0
            for i in range(D):
                F0[p - c0, i] = Fi[i, w]
            if L == 0:
                continue
            if st != 0:
                write_out(out_states, out_stm, stm, 0, L, p, Yi, w, nc)
                continue
            if first_step > 0.0:
                H0[p - c0] = direction * min(first_step, span)
            else:
                h0 = scr[15, w]
                s2 = 0.0
                for i in range(6):
                    sc = atol + abs(Yi[i, w]) * rtol
                    s2 += ((F1[i, w] - Fi[i, w]) / sc) ** 2
                d2 = math.sqrt(s2 / 6.0) / h0
                dmax = max(scr[16, w], d2)
                h1 = max(1e-6, h0 * 1e-3) if dmax <= 1e-15 else (0.01 / dmax) ** (1.0 / 8.0)
                H0[p - c0] = direction * min(min(100.0 * h0, h1), span)
    return n_rhs

@njit
def drive(kind, X, t0, targets, direction, rtol, atol, stm, re2, rm2, max_steps, first_step,
          params, coef, out_states, out_stm, status, t_stop, n_steps, n_rej, n_rhs, chunk, nc, npar):
    N = X.shape[0]
    L = targets.shape[0]
    poff = (6 + 6 * nc if stm else 6)
    D = poff + npar
    span = abs(targets[L - 1] - t0) if L > 0 else 0.0
    dist = np.empty((4, W))
    scr = np.zeros((24, W))   # rows 0-8 bodies, 9-14 G, 15-16 first step, 17-22 RHS terms
    basis = np.zeros((max(coef.shape[2], 2), W))
    F0 = np.empty((chunk, D))
    H0 = np.empty(chunk)
    K = np.zeros((13, D, W))
    y = np.zeros((D, W))
    f = np.zeros((D, W))
    tmp = np.empty((D, W))
    ynew = np.empty((D, W))
    t = np.full(W, t0)
    h = np.zeros(W)
    hs = np.zeros(W)
    tn = np.zeros(W)
    ts = np.zeros(W)
    clip = np.zeros(W, dtype=np.bool_)
    r1min = np.empty(W)
    r2min = np.empty(W)
    e3 = np.empty(W)
    e5 = np.empty(W)
    jn = np.zeros(W, dtype=np.int64)
    steps = np.zeros(W, dtype=np.int64)
    nrej = np.zeros(W, dtype=np.int64)
    rej_last = np.zeros(W, dtype=np.bool_)
    pid = np.full(W, -1, dtype=np.int64)
    total = 0
    # queue of particles: chunk [c0, c1) initialised, next candidate q
    c0 = 0
    c1 = 0
    q = 0
    if N > 0:
        for w in range(W):
            for i in range(6):
                y[i, w] = X[0, i]
    while True:
        # ---- refill idle lanes from the queue ----
        for w in range(W):
            if pid[w] >= 0:
                continue
            while L > 0 and q < N:
                if q >= c1:
                    c0 = c1
                    c1 = min(N, c0 + chunk)
                    total += init_chunk(kind, X, c0, c1, t0, L, span, direction, rtol, atol, stm,
                                        re2, rm2, first_step, params, coef, out_states, out_stm,
                                        status, t_stop, F0, H0, dist, scr, basis, nc, npar)
                p = q
                q += 1
                if status[p] == 0:
                    pid[w] = p
                    load(y, X, p, w, stm, nc, poff, npar)
                    for i in range(D):
                        f[i, w] = F0[p - c0, i]
                    t[w] = t0
                    h[w] = H0[p - c0]
                    jn[w] = 0
                    steps[w] = 0
                    nrej[w] = 0
                    rej_last[w] = False
                    break
        if L == 0 and q < N:       # no output times: only the start-up checks
            while q < N:
                c0 = q
                c1 = min(N, c0 + chunk)
                total += init_chunk(kind, X, c0, c1, t0, L, span, direction, rtol, atol, stm,
                                    re2, rm2, first_step, params, coef, out_states, out_stm,
                                    status, t_stop, F0, H0, dist, scr, basis, nc, npar)
                q = c1
        n_act = 0
        for w in range(W):
            if pid[w] >= 0:
                n_act += 1
        if n_act == 0:
            break
        # ---- one DOP853 step of every lane ----
        for w in range(W):
            target = targets[jn[w]]
            tw = t[w] + h[w]
            c = direction * (tw - target) >= 0.0
            hw = h[w]
            if c:
                hw = target - t[w]
                tw = target
            if pid[w] < 0:
                hw = 0.0
                tw = t[w]
            clip[w] = c
            hs[w] = hw
            tn[w] = tw
            r1min[w] = np.inf
            r2min[w] = np.inf
        for i in range(D):
            for w in range(W):
                K[0, i, w] = f[i, w]
        for s in range(1, 12):
            for i in range(D):
                for w in range(W):
                    tmp[i, w] = 0.0
                for j in range(s):
                    a = A[s, j]
                    if a != 0.0:
                        for w in range(W):
                            tmp[i, w] += a * K[j, i, w]
                for w in range(W):
                    tmp[i, w] = y[i, w] + hs[w] * tmp[i, w]
            for w in range(W):
                ts[w] = t[w] + C[s] * hs[w]
            rhs(kind, ts, tmp, K[s], params, coef, stm, dist, scr, basis, nc, poff, npar)
            for w in range(W):
                r1min[w] = min(r1min[w], dist[0, w])
                r2min[w] = min(r2min[w], dist[1, w])
        for i in range(D):
            for w in range(W):
                ynew[i, w] = 0.0
            for j in range(12):
                bj = B[j]
                if bj != 0.0:
                    for w in range(W):
                        ynew[i, w] += bj * K[j, i, w]
            for w in range(W):
                ynew[i, w] = y[i, w] + hs[w] * ynew[i, w]
        rhs(kind, tn, ynew, K[12], params, coef, stm, dist, scr, basis, nc, poff, npar)
        total += 12 * n_act
        for w in range(W):
            r1min[w] = min(r1min[w], dist[0, w])
            r2min[w] = min(r2min[w], dist[1, w])
            e3[w] = 0.0
            e5[w] = 0.0
        for i in range(6):
            for w in range(W):
                a3 = 0.0
                a5 = 0.0
                for j in range(13):
                    a3 += E3[j] * K[j, i, w]
                    a5 += E5[j] * K[j, i, w]
                sc = max(abs(y[i, w]), abs(ynew[i, w])) * rtol + atol
                a3 /= sc
                a5 /= sc
                e3[w] += a3 * a3
                e5[w] += a5 * a5
        # ---- per-lane control: accept / reject, outputs, impacts, stopping ----
        for w in range(W):
            p = pid[w]
            if p < 0:
                continue
            e3sq = e3[w]
            e5sq = e5[w]
            if e5sq == 0.0 and e3sq == 0.0:
                err = 0.0
            else:
                err = abs(hs[w]) * e5sq / math.sqrt((e5sq + 0.01 * e3sq) * 6.0)
                if not math.isfinite(err):
                    err = np.inf
            fac = 10.0 if err == 0.0 else 0.9 * err ** (-1.0 / 8.0)
            acc = err < 1.0
            if acc:
                fa = min(10.0, fac)
                if rej_last[w]:
                    fa = min(1.0, fa)
                h_next = hs[w] * fa
                if clip[w] and abs(h[w]) > abs(h_next):
                    h_next = h[w]
            else:
                h_next = hs[w] * max(0.2, fac)
            rej_last[w] = not acc
            steps[w] += 1
            if not acc:
                nrej[w] += 1
            hit = 0
            done = False
            if acc:
                for i in range(D):
                    y[i, w] = ynew[i, w]
                    f[i, w] = K[12, i, w]
                t[w] = tn[w]
                if r1min[w] < re2:
                    hit = 1
                elif r2min[w] < rm2:
                    hit = 2
                if clip[w] and hit == 0:
                    write_out(out_states, out_stm, stm, jn[w], jn[w] + 1, p, y, w, nc)
                    jn[w] += 1
                    done = jn[w] == L
            h[w] = h_next
            stall = False
            if not done and hit == 0:
                tiny = abs(h_next) < 10.0 * spacing(t[w])
                stall = steps[w] >= max_steps or tiny or not math.isfinite(h_next)
            if done or hit != 0 or stall:
                if hit != 0:
                    status[p] = hit
                elif stall:
                    status[p] = 3
                t_stop[p] = t[w]
                n_steps[p] = steps[w]
                n_rej[p] = nrej[w]
                if not done:
                    write_out(out_states, out_stm, stm, jn[w], L, p, y, w, nc)
                pid[w] = -1
                h[w] = 0.0
                jn[w] = 0
    n_rhs[0] = total



def kernel():
    """The compiled batch driver (numba compiles it, or loads it from its cache, on first call)."""
    if not _HAVE_NUMBA:
        raise RuntimeError("backend 'numba' needs the numba package (pip install -r requirements.txt)")
    return drive


_warm = False


def cache_dir() -> str | None:
    """Where numba reads and writes this module's compiled kernels (None without numba)."""
    return drive.stats.cache_path if _HAVE_NUMBA else None


def warm_up() -> dict:
    """Compile the kernel, or load it from numba's cache, by carrying one CR3BP particle a short
    way (the one signature every call of :func:`propagate_compiled` uses); once per process.

    Returns ``{"seconds": wall s, "compiled": True (no usable cache: compiled now, and cached
    for later processes) | False (loaded from the cache) | None (already warm), "cache_dir"}``.
    """
    global _warm
    if _warm:
        return {"seconds": 0.0, "compiled": None, "cache_dir": cache_dir()}
    d = kernel()
    import time

    from .constants import EARTH_MOON

    misses = sum(d.stats.cache_misses.values())
    w0 = time.perf_counter()
    x = np.array([[1.02, 0.0, -0.18, 0.0, -0.1, 0.0]])   # near the 9:2 NRHO (synodic nondim)
    params = np.zeros(_P_LEN)
    params[0] = EARTH_MOON.mu
    propagate_compiled(KIND_CR3BP, params, np.zeros((1, 1, 1)), x, 0.0, np.array([1e-3]), 1.0, rtol=1e-10,
                       atol=1e-12, stm=True, re2=0.0, rm2=0.0, max_steps=1000, first_step=None)
    _warm = True
    compiled = sum(d.stats.cache_misses.values()) > misses or not CACHE
    return {"seconds": time.perf_counter() - w0, "compiled": bool(compiled), "cache_dir": cache_dir()}


def propagate_compiled(kind: int, params, coef, arr, t0, targets, direction, *, rtol, atol, stm,
                       re2, rm2, max_steps, first_step, n_threads: int | None = None,
                       ncol: int = 6, n_par: int = 0):
    """Carry ``arr`` (N, 6 + n_par) nondim states (and per-particle parameter columns) to each
    of ``targets`` (L,), in integration order.

    ``n_threads``: threads (default 1); with more than one, blocks of at least :data:`MIN_BLOCK`
    particles run concurrently (results identical to one thread).  ``ncol``: STM columns (6, or
    more with parameter sensitivities).

    Returns ``(states (L, N, 6), stm (L, N, 6, ncol) or None, status, t_stop, n_steps, n_rej,
    n_rhs_evals)`` with the meaning of :class:`hpgm_ros.astro.dynamics.PropagationResult`.
    """
    drive = kernel()
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    N = arr.shape[0]
    L = targets.size
    status = np.zeros(N, dtype=np.int8)
    t_stop = np.full(N, float(t0))
    n_steps = np.zeros(N, dtype=np.int64)
    n_rej = np.zeros(N, dtype=np.int64)
    coef = np.ascontiguousarray(coef, dtype=np.float64)
    if coef.ndim != 3:
        coef = np.zeros((1, 1, 1))
    fixed = (float(t0), np.ascontiguousarray(targets, dtype=np.float64), float(direction), float(rtol),
             float(atol), bool(stm), float(re2), float(rm2), int(max_steps),
             float(first_step) if first_step is not None else -1.0,
             np.ascontiguousarray(params, dtype=np.float64), coef)

    def block(a: int, b: int):
        """Particles a..b-1 on their own (contiguous views of the per-particle outputs)."""
        out_states = np.empty((L, b - a, 6))
        out_stm = np.empty((L, b - a, 6, ncol)) if stm else np.empty((0, 0, 6, ncol))
        n_rhs = np.zeros(1, dtype=np.int64)
        drive(int(kind), arr[a:b], *fixed, out_states, out_stm, status[a:b], t_stop[a:b], n_steps[a:b],
              n_rej[a:b], n_rhs, _INIT_CHUNK, int(ncol), int(n_par))
        return out_states, out_stm, int(n_rhs[0])

    T = 1 if n_threads is None else int(n_threads)
    n_blocks = min(T * BLOCKS_PER_THREAD, N // MIN_BLOCK) if T > 1 else 1
    if n_blocks <= 1:
        out_states, out_stm, n_rhs = block(0, N)
        return out_states, (out_stm if stm else None), status, t_stop, n_steps, n_rej, n_rhs
    edges = np.linspace(0, N, n_blocks + 1).astype(int)
    parts = list(_executor(T).map(block, edges[:-1], edges[1:]))
    out_states = np.concatenate([p[0] for p in parts], axis=1)
    out_stm = np.concatenate([p[1] for p in parts], axis=1) if stm else None
    return out_states, out_stm, status, t_stop, n_steps, n_rej, sum(p[2] for p in parts)
