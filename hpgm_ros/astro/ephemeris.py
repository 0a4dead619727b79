"""JPL DE421 ephemeris: geocentric Moon and Sun, vectorised over TDB epochs.

The file is ``de421.bsp`` (JPL Development Ephemeris 421, Folkner, Williams & Boggs 2008,
IPN Progress Report 42-178; NAIF SPK, type 2 Chebyshev segments) as shipped inside the
``skyfield-data`` wheel; it is located with :mod:`importlib.resources` and read with
``jplephem`` (memory-mapped).  Nothing is downloaded.

* Coverage: JD TDB 2414864.5 .. 2471184.5, i.e. 1899-07-29T00:00 TDB .. 2053-10-09T00:00 TDB
  (the ``BEGIN_TIME``/``END_TIME`` of the file's NIOSPK log: ``CAL-ET 1899 JUL 29`` ..
  ``CAL-ET 2053 OCT 09``).  Any epoch outside raises :class:`ValueError` naming the range.
* Frame: ICRF axes (DE421 is aligned to the ICRF); geocentric vectors are therefore in GCRS
  axes (geometric, no light time or aberration), km and km/s.
* Time scale: TDB (the ephemeris' argument T_eph, equal to TDB to < 2 ms for these uses).
  Epochs are Julian dates, optionally as two parts ``jd1 + jd2`` (or ``epoch + t_s``) to keep
  sub-microsecond resolution; the caller converts UTC -> TDB (:mod:`hpgm_ros.astro` time-scale
  module, or erfa).

Geocentric Moon = (EMB -> Moon) - (EMB -> Earth) (segments 3->301, 3->399: 4-day Chebyshev
records, 13 coefficients); geocentric Sun = (SSB -> Sun) - (SSB -> EMB) - (EMB -> Earth)
(segments 0->10, 0->3: 16-day records).

:class:`SpanInterpolant` fits the Moon and Sun over one propagation span with piecewise
Chebyshev series (error-checked against the file at build time, default bound 1 m for the
Moon and the Sun) and evaluates them for arrays of distinct per-particle times.  It is the
fast path inside the propagator's right-hand side: 10^5 distinct epochs cost ~100x less
than ``jplephem`` directly (numbers in docs/REALSKY.md, "Ephemeris and dynamics").
:func:`cached_span_interpolant` keeps the fits of the spans already asked for (keyed by kernel,
epoch, span and settings; a hit is the same fit, bit for bit; at most
:data:`SPAN_CACHE_MAX_BYTES`, 64 MiB, least recently used out; :func:`span_cache_info` counts hits,
misses, evictions and bytes): a filter re-propagates the same spans between observations many times.
"""
from __future__ import annotations

import functools
import math
import os
import threading
from collections import OrderedDict
from importlib import resources
from typing import Any

import numpy as np

__all__ = [
    "DE421_FILE",
    "DE421_START_JD_TDB",
    "DE421_END_JD_TDB",
    "DE421_GM_KM3_S2",
    "SECONDS_PER_DAY",
    "Ephemeris",
    "de421",
    "SpanInterpolant",
    "cached_span_interpolant",
    "span_cache_info",
    "span_cache_clear",
    "span_fit_nbytes",
    "SPAN_CACHE_MAX_BYTES",
    "SPAN_CACHE_SIZE",
]

#: File name of the ephemeris inside the skyfield-data wheel (``skyfield_data/data/``).
DE421_FILE = "de421.bsp"
#: First covered epoch: JD 2414864.5 TDB = 1899-07-29T00:00:00 TDB.
DE421_START_JD_TDB = 2414864.5
#: Last covered epoch: JD 2471184.5 TDB = 2053-10-09T00:00:00 TDB.
DE421_END_JD_TDB = 2471184.5
_RANGE_TEXT = ("JD TDB 2414864.5 .. 2471184.5 (1899-07-29T00:00 TDB .. 2053-10-09T00:00 TDB)")
#: GM values of DE421, km^3/s^2 (Folkner, Williams & Boggs 2008, IPN PR 42-178, Table 2; the
#: Sun's from the ephemeris' AU and k^2: GMS = k^2 AU^3 / day^2).
DE421_GM_KM3_S2 = {"earth": 398600.436233, "moon": 4902.800076, "sun": 132712440040.944}
SECONDS_PER_DAY = 86400.0

# NAIF ids
_SSB, _EMB, _SUN, _MOON, _EARTH = 0, 3, 10, 301, 399


def _de421_path() -> str:
    """Absolute path of de421.bsp inside the installed skyfield-data package."""
    try:
        root = resources.files("skyfield_data")
    except ModuleNotFoundError as exc:  # pragma: no cover - dependency listed in requirements.txt
        raise ModuleNotFoundError("the DE421 ephemeris needs the 'skyfield-data' package "
                                  "(requirements.txt); nothing is downloaded at run time") from exc
    path = root / "data" / DE421_FILE
    if not path.is_file():  # pragma: no cover
        raise FileNotFoundError(f"{DE421_FILE} not found in skyfield-data at {path}")
    return str(path)


class Ephemeris:
    """Reader of a JPL SPK ephemeris (DE421 by default) for geocentric Moon and Sun.

    Parameters
    ----------
    path : str, optional
        SPK file; default the ``de421.bsp`` of ``skyfield-data``.
    """

    def __init__(self, path: str | None = None):
        from jplephem.spk import SPK

        self.path = path or _de421_path()
        self._kernel = SPK.open(self.path)
        seg = {(s.center, s.target): s for s in self._kernel.segments}
        try:
            self._emb_moon = seg[(_EMB, _MOON)]
            self._emb_earth = seg[(_EMB, _EARTH)]
            self._ssb_sun = seg[(_SSB, _SUN)]
            self._ssb_emb = seg[(_SSB, _EMB)]
        except KeyError as exc:
            raise ValueError(f"{self.path}: missing SPK segment {exc}") from exc
        used = (self._emb_moon, self._emb_earth, self._ssb_sun, self._ssb_emb)
        #: Covered interval, JD TDB (the intersection of the segments used).
        self.start_jd_tdb = max(s.start_jd for s in used)
        self.end_jd_tdb = min(s.end_jd for s in used)
        self.name = self.path.rsplit("/", 1)[-1]
        st = os.stat(self.path)
        #: Identity of the kernel for :func:`cached_span_interpolant`: its real path, size and
        #: modification time (another file, or this one rewritten, is another key).
        self.cache_key = (os.path.realpath(self.path), st.st_size, st.st_mtime_ns)

    def close(self) -> None:
        self._kernel.close()

    # ---- coverage ----
    def check_coverage(self, jd1, jd2=0.0) -> None:
        """Raise ValueError if any epoch ``jd1 + jd2`` (JD TDB) lies outside the file."""
        jd = np.asarray(jd1, dtype=float) + np.asarray(jd2, dtype=float)
        if jd.size == 0:
            return
        if not np.all(np.isfinite(jd)):
            raise ValueError("ephemeris epochs must be finite Julian dates (TDB)")
        lo, hi = float(np.min(jd)), float(np.max(jd))
        if lo < self.start_jd_tdb or hi > self.end_jd_tdb:
            bad = lo if lo < self.start_jd_tdb else hi
            rng = (_RANGE_TEXT if self.name == DE421_FILE else
                   f"JD TDB {self.start_jd_tdb} .. {self.end_jd_tdb}")
            raise ValueError(f"epoch JD {bad:.6f} TDB is outside the coverage of {self.name}: {rng}")

    # ---- geocentric vectors ----
    def _vec(self, segs_signs, jd1, jd2, rates: bool):
        pos: Any = 0.0  # sums of the segments' arrays
        vel: Any = 0.0
        for seg, sign in segs_signs:
            if rates:
                p, v = seg.compute_and_differentiate(jd1, jd2)
                vel = vel + sign * v
            else:
                p = seg.compute(jd1, jd2)
            pos = pos + sign * p
        pos = np.moveaxis(np.asarray(pos, dtype=float), 0, -1)
        if not rates:
            return pos
        return pos, np.moveaxis(np.asarray(vel, dtype=float), 0, -1) / SECONDS_PER_DAY

    def _args(self, jd1, jd2):
        jd1 = np.asarray(jd1, dtype=float)
        jd2 = np.asarray(jd2, dtype=float)
        self.check_coverage(jd1, jd2)
        jd1, jd2 = np.broadcast_arrays(jd1, jd2)
        return (float(jd1), float(jd2)) if jd1.ndim == 0 else (jd1.ravel(), jd2.ravel()), jd1.shape

    def _reshape(self, out, shape):
        if isinstance(out, tuple):
            return tuple(o.reshape(shape + (3,)) for o in out)
        return out.reshape(shape + (3,))

    def moon_gcrs(self, jd1_tdb, jd2_tdb=0.0, *, velocity: bool = True):
        """Geocentric Moon at JD TDB ``jd1 + jd2`` (any shape S), GCRS axes.

        Returns ``(position km (S, 3), velocity km/s (S, 3))``, or the position alone with
        ``velocity=False``.
        """
        (a, b), shape = self._args(jd1_tdb, jd2_tdb)
        out = self._vec(((self._emb_moon, 1.0), (self._emb_earth, -1.0)), a, b, velocity)
        return self._reshape(out, shape)

    def sun_gcrs(self, jd1_tdb, jd2_tdb=0.0, *, velocity: bool = True):
        """Geocentric Sun at JD TDB ``jd1 + jd2`` (any shape S), GCRS axes, km and km/s."""
        (a, b), shape = self._args(jd1_tdb, jd2_tdb)
        out = self._vec(((self._ssb_sun, 1.0), (self._ssb_emb, -1.0), (self._emb_earth, -1.0)),
                        a, b, velocity)
        return self._reshape(out, shape)

    def moon_sun_gcrs_km(self, epoch_jd_tdb: float, t_s) -> np.ndarray:
        """Moon and Sun positions at ``epoch + t_s`` (TDB seconds), km, shape (6, n): rows
        0-2 Moon, 3-5 Sun (structure of arrays, as the propagator's RHS uses them)."""
        t = np.asarray(t_s, dtype=float).ravel()
        jd2 = t / SECONDS_PER_DAY
        self.check_coverage(epoch_jd_tdb, jd2)
        earth = self._emb_earth.compute(epoch_jd_tdb, jd2)
        out = np.empty((6, t.size))
        out[0:3] = self._emb_moon.compute(epoch_jd_tdb, jd2) - earth
        out[3:6] = self._ssb_sun.compute(epoch_jd_tdb, jd2) - self._ssb_emb.compute(epoch_jd_tdb, jd2) - earth
        return out


@functools.lru_cache(maxsize=1)
def de421() -> Ephemeris:
    """The process-wide DE421 reader (opened once, memory-mapped)."""
    return Ephemeris()


class SpanInterpolant:
    """Piecewise Chebyshev fit of the geocentric Moon and Sun over one time span.

    Times are ``t`` in units of ``time_unit_s`` seconds (TDB) from ``epoch_jd_tdb``; positions
    are returned in units of ``length_unit_km`` (so the propagator can fit directly in its
    nondimensional units).  The span ``[t_a, t_b]`` is cut into equal pieces of at most
    ``max_piece_days``; each piece gets the lowest Chebyshev degree (from ``min_degree`` up to
    ``max_degree``) whose fit, interpolating at Chebyshev points of the first kind, agrees
    with the file within ``tol_km`` at 4 (degree + 1) check points per piece (Chebyshev extrema,
    piece ends included).  If no degree meets the
    bound the piece length is halved (ValueError if that cannot help).

    ``derived = (fn, tol)`` fits extra rows too: ``fn`` maps the (6, m) Moon/Sun positions in
    km to (k, m) quantities of the same epochs (e.g. the Earth's acceleration by the Moon and
    the Sun), checked to the absolute bound ``tol`` in their own units; :meth:`positions` then
    returns ``6 + k`` rows.

    Attributes
    ----------
    degree : int
        Common degree of every piece.
    n_pieces : int
    n_rows : int
        Rows returned by :meth:`positions` (6, plus the derived ones).
    max_error_km : dict
        Largest check-point error found at build time, ``{"moon": km, "sun": km}`` (and
        ``"derived"``, in the derived rows' units).
    """

    def __init__(self, ephemeris: Ephemeris, epoch_jd_tdb: float, t_a: float, t_b: float, *,
                 time_unit_s: float = 1.0, length_unit_km: float = 1.0, tol_km: float = 1e-3,
                 max_piece_days: float = 1.0, min_degree: int = 3, max_degree: int = 24,
                 derived=None):
        lo, hi = (float(t_a), float(t_b)) if t_b >= t_a else (float(t_b), float(t_a))
        if hi == lo:
            hi = lo + 60.0 / time_unit_s                    # one minute for a zero span
        self.epoch_jd_tdb = float(epoch_jd_tdb)
        self.time_unit_s = float(time_unit_s)
        self.length_unit_km = float(length_unit_km)
        eph = ephemeris
        day = SECONDS_PER_DAY / self.time_unit_s
        eph.check_coverage(self.epoch_jd_tdb, np.array([lo, hi]) / day)
        n_pieces = max(1, math.ceil((hi - lo) / (max_piece_days * day) - 1e-12))
        self._derived = derived
        for _ in range(12):
            fit = self._fit(eph, lo, hi, n_pieces, tol_km, min_degree, max_degree)
            if fit is not None:
                break
            n_pieces *= 2
        else:  # pragma: no cover
            raise ValueError("SpanInterpolant: Chebyshev fit did not reach the error bound")
        self.coef, self.degree, self.max_error_km = fit
        self.n_rows = self.coef.shape[1]
        self.n_pieces = n_pieces
        self.t_lo, self.t_hi = lo, hi
        self.piece = (hi - lo) / n_pieces
        self._inv_half = 2.0 / self.piece

    def _fit(self, eph, lo, hi, n_pieces, tol_km, dmin, dmax):
        piece = (hi - lo) / n_pieces
        best = None
        for deg in range(dmin, dmax + 1):
            k = np.arange(deg + 1)
            xn = np.cos(np.pi * (k + 0.5) / (deg + 1))     # Chebyshev nodes (first kind)
            # Checks: 4 (deg + 1) Chebyshev extrema, ends included (the error peaks there).
            xc = np.cos(np.pi * np.arange(4 * deg + 4) / (4 * deg + 3))
            centres = lo + piece * (np.arange(n_pieces) + 0.5)
            tn = (centres[:, None] + 0.5 * piece * xn[None, :]).ravel()
            tc = (centres[:, None] + 0.5 * piece * xc[None, :]).ravel()
            vn = eph.moon_sun_gcrs_km(self.epoch_jd_tdb, tn * self.time_unit_s)
            vc = eph.moon_sun_gcrs_km(self.epoch_jd_tdb, tc * self.time_unit_s)
            if self._derived is not None:
                fn, dtol = self._derived
                vn = np.vstack([vn / self.length_unit_km, fn(vn)])
                vc = np.vstack([vc / self.length_unit_km, fn(vc)])
            else:
                vn = vn / self.length_unit_km
                vc = vc / self.length_unit_km
            rows = vn.shape[0]
            # Interpolation coefficients by the discrete orthogonality of T_j at the nodes.
            T = np.cos(np.outer(k, np.arccos(xn)))           # (deg+1, deg+1): T_j(x_i)
            c = 2.0 / (deg + 1) * np.einsum("ji,cpi->pcj", T, vn.reshape(rows, n_pieces, deg + 1))
            c[:, :, 0] *= 0.5                                # (pieces, rows, deg+1)
            Tc = np.cos(np.outer(k, np.arccos(xc)))
            approx = np.einsum("pcj,ji->cpi", c, Tc).reshape(rows, -1)
            err = np.abs(approx - vc)
            err[:6] *= self.length_unit_km                  # km
            e_moon = float(np.max(np.linalg.norm(err[0:3], axis=0)))
            e_sun = float(np.max(np.linalg.norm(err[3:6], axis=0)))
            e = {"moon": e_moon, "sun": e_sun}
            ok = e_moon <= tol_km and e_sun <= tol_km
            if self._derived is not None:
                e["derived"] = float(np.max(err[6:]))
                ok = ok and e["derived"] <= self._derived[1]
            if ok:
                best = (np.ascontiguousarray(c), deg, e)
                break
        return best

    # ---- evaluation ----
    def positions(self, t, out=None, basis=None):
        """Moon (rows 0-2) and Sun (rows 3-5) at times ``t`` (n,), length units, (6, n)
        (then the derived rows, if any: ``(n_rows, n)``).

        ``out`` (n_rows, n) and ``basis`` (degree + 1, n) are optional preallocated buffers.
        Times outside the fitted span are clipped to it (the propagator never asks for them).
        """
        t = np.asarray(t, dtype=float)
        n = t.size
        d1 = self.degree + 1
        if out is None:
            out = np.empty((self.n_rows, n))
        if basis is None:
            basis = np.empty((d1, n))
        x = basis[1]
        if self.n_pieces == 1:
            np.subtract(t, self.t_lo, out=x)
            x *= self._inv_half
            x -= 1.0
            np.clip(x, -1.0, 1.0, out=x)
            self._basis(basis)
            np.dot(self.coef[0], basis, out=out)
            return out
        u = (t - self.t_lo) / self.piece
        seg = np.clip(np.floor(u), 0, self.n_pieces - 1).astype(np.intp)
        np.subtract(u, seg, out=x)
        x *= 2.0
        x -= 1.0
        np.clip(x, -1.0, 1.0, out=x)
        self._basis(basis)
        s_lo, s_hi = int(seg.min()), int(seg.max())
        if s_lo == s_hi:
            np.dot(self.coef[s_lo], basis, out=out)
            return out
        for s in range(s_lo, s_hi + 1):
            sel = np.flatnonzero(seg == s)
            if sel.size:
                out[:, sel] = self.coef[s] @ basis[:, sel]
        return out

    @staticmethod
    def _basis(basis):
        """Fill rows 0 and 2.. of ``basis`` with T_j(x), x already in row 1."""
        basis[0].fill(1.0)
        x = basis[1]
        if basis.shape[0] > 2:
            np.multiply(x, x, out=basis[2])
            basis[2] *= 2.0
            basis[2] -= 1.0
        for j in range(3, basis.shape[0]):
            row = basis[j]
            np.multiply(x, basis[j - 1], out=row)
            row *= 2.0
            row -= basis[j - 2]


# ---- the span cache ----
#: Largest total weight of the span fits kept, bytes (least recently used first out): 64 MiB. A fit
#: weighs its coefficients, (pieces, rows, degree + 1) doubles, plus :data:`SPAN_FIT_OVERHEAD_BYTES`;
#: measured (tracemalloc, the propagator's 9-row fits at 1 m): 1.8 kB for a 30-minute span, 2.0 kB
#: for a day, 7.3 kB for 10 days, ~20 kB for 30 days; the whole Chang'e 5-T1 track asked for 221
#: distinct spans, about 0.5 MiB. 64 MiB holds ~30,000 day-long fits (a catalog of hundreds of
#: objects, each with its own spans) and caps a run that asks for long spans.
SPAN_CACHE_MAX_BYTES = 64 * 1024 * 1024
#: Largest number of span fits kept (a second bound; 0 switches the cache off).
SPAN_CACHE_SIZE = 32768
#: What a cached fit weighs besides its coefficient array, bytes (the SpanInterpolant object, its
#: attribute and error dicts, the key tuple and the cache's entry): measured 1,516-1,520 B.
SPAN_FIT_OVERHEAD_BYTES = 1536
_SPAN_CACHE: OrderedDict = OrderedDict()
_SPAN_LOCK = threading.Lock()
_SPAN_STATS = {"hits": 0, "misses": 0, "evictions": 0, "not_stored": 0}
_SPAN_BYTES = [0]   # total weight of the fits in _SPAN_CACHE (a list: updated under the lock)


def span_fit_nbytes(fit: SpanInterpolant) -> int:
    """The weight of one cached fit, bytes (:data:`SPAN_CACHE_MAX_BYTES`)."""
    return int(fit.coef.nbytes) + SPAN_FIT_OVERHEAD_BYTES


def cached_span_interpolant(ephemeris: Ephemeris, epoch_jd_tdb: float, t_a: float, t_b: float, *,
                            derived_key=None, **kw) -> SpanInterpolant:
    """:class:`SpanInterpolant` of exactly this span, fitted once per process and reused.

    A filter re-propagates the same spans many times (the refinement of every posterior refits the
    whole history, segment by segment between the same observation epochs), and each fit costs
    ~50 ``jplephem`` evaluations per check degree. The cache key is everything the fit depends on:
    the kernel (:attr:`Ephemeris.cache_key`: real path, size, modification time), the epoch, the
    span's two ends, the keywords (units, tolerance, piece length, degrees) and ``derived_key``,
    which names the ``derived`` rows' function and its constants (required with ``derived``: a
    function has no value identity). The fit of a key is a pure function of it, so a hit returns
    the very numbers a new fit would (bit for bit); another span or kernel is another fit.
    An ephemeris without ``cache_key`` is fitted every time.

    The cache holds at most :data:`SPAN_CACHE_MAX_BYTES` of fits (:func:`span_fit_nbytes`) and
    :data:`SPAN_CACHE_SIZE` of them, the least recently used evicted first; a fit heavier than the
    whole bound is returned without being kept. :func:`span_cache_info` reports hits, misses,
    evictions and bytes.
    """
    kernel = getattr(ephemeris, "cache_key", None)
    if kw.get("derived") is not None and derived_key is None:
        kernel = None                      # an anonymous derived function: never shared
    if kernel is None:
        return SpanInterpolant(ephemeris, epoch_jd_tdb, t_a, t_b, **kw)
    key = (kernel, float(epoch_jd_tdb), float(t_a), float(t_b), derived_key,
           tuple(sorted((k, v) for k, v in kw.items() if k != "derived")))
    with _SPAN_LOCK:
        fit = _SPAN_CACHE.get(key)
        if fit is not None:
            _SPAN_CACHE.move_to_end(key)
            _SPAN_STATS["hits"] += 1
            return fit
    fit = SpanInterpolant(ephemeris, epoch_jd_tdb, t_a, t_b, **kw)
    size = span_fit_nbytes(fit)
    with _SPAN_LOCK:
        _SPAN_STATS["misses"] += 1
        max_bytes, max_n = int(SPAN_CACHE_MAX_BYTES), int(SPAN_CACHE_SIZE)
        if size > max_bytes or max_n <= 0:
            _SPAN_STATS["not_stored"] += 1
            return fit
        old = _SPAN_CACHE.pop(key, None)   # another thread fitted the same key meanwhile
        if old is not None:
            _SPAN_BYTES[0] -= span_fit_nbytes(old)
        _SPAN_CACHE[key] = fit
        _SPAN_BYTES[0] += size
        while len(_SPAN_CACHE) > max_n or _SPAN_BYTES[0] > max_bytes:
            _, gone = _SPAN_CACHE.popitem(last=False)
            _SPAN_BYTES[0] -= span_fit_nbytes(gone)
            _SPAN_STATS["evictions"] += 1
    return fit


def span_cache_info() -> dict:
    """The span cache's account: ``hits``, ``misses`` (fits built), ``evictions`` (fits dropped for
    the bounds), ``not_stored`` (fits heavier than the whole bound, or the cache off), ``size``
    (fits kept) and ``max_size``, ``bytes`` (their weight, :func:`span_fit_nbytes`) and
    ``max_bytes``."""
    with _SPAN_LOCK:
        return {**_SPAN_STATS, "size": len(_SPAN_CACHE), "max_size": int(SPAN_CACHE_SIZE),
                "bytes": int(_SPAN_BYTES[0]), "max_bytes": int(SPAN_CACHE_MAX_BYTES)}


def span_cache_clear() -> None:
    """Empty the span cache and zero its counters."""
    with _SPAN_LOCK:
        _SPAN_CACHE.clear()
        _SPAN_BYTES[0] = 0
        _SPAN_STATS.update(hits=0, misses=0, evictions=0, not_stored=0)
