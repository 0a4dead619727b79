"""The residuals of an orbit fit, written as observers and orbit computers exchange them: ADES PSV and
an MPC-style residual listing.

Input: the observations (:class:`~hpgm_ros.formats.records.Observation`, RA/Dec) and, in the same
order, one residual row each: a mapping with ``dra_cosdec_arcsec`` and ``ddec_arcsec`` (observed
minus computed, arcsec; None where the fit has none), ``sigma_ra_cosdec_arcsec`` and
``sigma_dec_arcsec`` (the sigmas the fit adopted, arcsec; None allowed), ``used`` (bool) and
``reason`` (why not used; "" when used): the rows of ``track``'s ``residuals``. Observations of
other kinds (az/el) have no place in either format and are skipped (the writers return how many
rows they wrote).

ADES PSV (:func:`residuals_ades_text`): one header keyword record (``# version=2022``) and one
column line, then one row per observation with the ADES field names (ADES Description, "Residual
elements"; IAU-ADES/ADES-Master ``xsd/general.xsd``):

* the observation: ``trkSub`` (the object as the file named it, ``|`` removed; ``UNKNOWN`` if
  none), ``stn``, ``obsTime`` (UTC, ISO 8601 with ``Z``, as many decimals as the epoch needs:
  exact), ``ra``, ``dec`` (deg, 9 decimals: 3.6 micro-arcsec), ``rmsRA`` (of RA cos(Dec)),
  ``rmsDec`` (arcsec), ``rmsTime`` (s): the sigmas the fit was given (the file's own, the MPC
  weighting scheme's or ``--sigma-arcsec``), so the file read back weighs the observations as the
  fit did;
* the fit: ``orbProd`` (``hpgm_ros``), ``orbID`` (the caller's label of the fit), ``resRA``
  (residual of RA cos(Dec), arcsec), ``resDec`` (arcsec), ``selAst`` (``A``: used by the fit, an
  automatic accept; ``D``: not used, an automatic delete: an outlier, or outside the fitted arc,
  or a duplicate), ``sigRA``, ``sigDec`` (the adopted sigmas, arcsec, the timing uncertainty
  folded in), ``sigTime`` (s). An empty field is a value the fit does not have.

The ADES reader of this package reads it back (the observations, their stations and sigmas); its
residual fields are ignored there.

MPC-style listing (:func:`residuals_mpc_text`): the residual block of a Minor Planet Electronic
Circular ("Residuals in seconds of arc": date, observatory code, then each residual with its sign
after the value), one observation a line, with more digits: ``YYMMDD.dddddd`` (UTC, 2-digit year
of the 21st or 20th century as the MPC prints it), the code, RA*cos(Dec) and Dec residuals
(``%7.2f`` of the magnitude and ``+``/``-``); an observation the fit did not use is in
parentheses, its reason after it. ``#`` lines say what the columns are.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.fileio import safe_write_text

__all__ = ["ADES_COLUMNS", "residuals_ades_text", "write_residuals_ades", "residuals_mpc_text",
           "write_residuals_mpc"]

#: Columns of the ADES PSV residual file, in order.
ADES_COLUMNS = ("trkSub", "stn", "obsTime", "ra", "dec", "rmsRA", "rmsDec", "rmsTime", "orbProd", "orbID",
                "resRA", "resDec", "selAst", "sigRA", "sigDec", "sigTime")


def _clean(text: str, default: str = "") -> str:
    """A PSV value: no ``|``, no line breaks, no padding."""
    t = " ".join(str(text).replace("|", " ").split())
    return t or default


def _num(v, fmt: str) -> str:
    if v is None:
        return ""
    v = float(v)
    return format(v, fmt) if math.isfinite(v) else ""


def _obs_time(epoch) -> str:
    """The exact UTC epoch in ISO 8601 with the fewest decimals (3, 6 or 9) that hold it."""
    ns = epoch.calendar()[-1]
    decimals = 3 if ns % 1_000_000 == 0 else (6 if ns % 1000 == 0 else 9)
    return epoch.iso(decimals) + "Z"


def _pairs(observations, residuals):
    obs, rows = list(observations), list(residuals)
    if len(obs) != len(rows):
        raise ValueError(f"{len(obs)} observations but {len(rows)} residual rows")
    return [(o, r) for o, r in zip(obs, rows, strict=True) if o.kind == "radec"]


def residuals_ades_text(observations: Sequence, residuals: Sequence[Mapping], *, orb_id: str = "",
                        orb_prod: str = "hpgm_ros") -> tuple[str, int]:
    """The ADES PSV text of the residuals (module docstring) and the number of rows written."""
    lines = ["# version=2022", "|".join(ADES_COLUMNS)]
    pairs = _pairs(observations, residuals)
    for o, r in pairs:
        cos_dec = math.cos(float(o.z_rad[1]))
        values = {
            "trkSub": _clean(o.object_id, "UNKNOWN"), "stn": _clean(o.station), "obsTime": _obs_time(o.epoch_utc),
            "ra": f"{round(math.degrees(float(o.z_rad[0])) % 360.0, 9) % 360.0:.9f}",  # [0, 360) once printed
            "dec": f"{math.degrees(float(o.z_rad[1])):.9f}",
            "rmsRA": _num(float(o.sigma_rad[0]) * cos_dec / ARCSEC_RAD, ".6g"),
            "rmsDec": _num(float(o.sigma_rad[1]) / ARCSEC_RAD, ".6g"),
            "rmsTime": _num(o.sigma_time_s, ".6g") if o.sigma_time_s else "",
            "orbProd": _clean(orb_prod), "orbID": _clean(orb_id),
            "resRA": _num(r.get("dra_cosdec_arcsec"), ".4f"), "resDec": _num(r.get("ddec_arcsec"), ".4f"),
            "selAst": "A" if r.get("used") else "D",
            "sigRA": _num(r.get("sigma_ra_cosdec_arcsec"), ".4f"), "sigDec": _num(r.get("sigma_dec_arcsec"), ".4f"),
            "sigTime": _num(o.sigma_time_s, ".6g") if o.sigma_time_s else "",
        }
        lines.append("|".join(values[c] for c in ADES_COLUMNS))
    return "\n".join(lines) + "\n", len(pairs)


def write_residuals_ades(path, observations: Sequence, residuals: Sequence[Mapping], *, orb_id: str = "",
                         orb_prod: str = "hpgm_ros") -> int:
    """Write :func:`residuals_ades_text` to ``path`` (:func:`hpgm_ros.fileio.safe_write_text`); rows written."""
    text, n = residuals_ades_text(observations, residuals, orb_id=orb_id, orb_prod=orb_prod)
    safe_write_text(path, text)
    return n


def _signed(v) -> str:
    if v is None or not math.isfinite(float(v)):
        return "    ---  "
    return f"{abs(float(v)):7.2f}{'-' if float(v) < 0 else '+'}"


def residuals_mpc_text(observations: Sequence, residuals: Sequence[Mapping], *, title: str = "") -> tuple[str, int]:
    """The MPC-style residual listing (module docstring) and the number of observations listed."""
    lines = ["# Residuals in seconds of arc (observed - computed)" + (f": {_clean(title)}" if title else ""),
             "# date UTC (YYMMDD.dddddd) code   RA*cos(Dec)     Dec   ( ) = not used by the fit, then why"]
    pairs = _pairs(observations, residuals)
    for o, r in pairs:
        y, mo, d, h, mi, s, ns = o.epoch_utc.calendar()
        frac = ((h * 60 + mi) * 60 + s + ns * 1e-9) / 86400.0
        day = f"{y % 100:02d}{mo:02d}{d:02d}.{min(int(round(frac * 1e6)), 999999):06d}"
        body = f"{_signed(r.get('dra_cosdec_arcsec'))} {_signed(r.get('ddec_arcsec'))}"
        if r.get("used"):
            lines.append(f"{day} {_clean(o.station):<4}  {body} ")
        else:
            lines.append(f"{day} {_clean(o.station):<4} ({body})  {_clean(r.get('reason') or 'excluded')}")
    return "\n".join(lines) + "\n", len(pairs)


def write_residuals_mpc(path, observations: Sequence, residuals: Sequence[Mapping], *, title: str = "") -> int:
    """Write :func:`residuals_mpc_text` to ``path`` (:func:`hpgm_ros.fileio.safe_write_text`); rows written."""
    text, n = residuals_mpc_text(observations, residuals, title=title)
    safe_write_text(path, text)
    return n
