"""Default uncertainties of MPC 80-column astrometry, which states none: by observatory, epoch, technique.

**Angles: the ``veres2017`` scheme.** P. Vereš, D. Farnocchia, S. R. Chesley, A. B. Chamberlin,
"Statistical analysis of astrometric errors for the most productive asteroid surveys", Icarus 296,
139-149 (2017), arXiv:1703.03479: from the residuals of the major surveys they tabulate a one-sigma
uncertainty per observatory code (the same for RA cos(dec) and Dec), for some codes per epoch, per
star catalogue or per program code, and a default for every other CCD station. :data:`VERES2017`
holds that table as published (the values were cross-checked against an independent public
implementation of the same table); :func:`mpc_sigma_arcsec` applies it:

* a code of the table: its value (epoch / catalogue / program conditions as tabulated);
* any other CCD-like observation (note 2 ``C``, ``B`` CMOS, ``c``, ``D``, ``n``, ``N``, ``E``, ``H``):
  1.0" when the line names its reference catalogue (column 72), 1.5" when it does not;
* observations that are not CCD-like (photographic: note 2 blank, ``P``, ``Z``, ``A``; encoder ``e``;
  transit circle ``T``; micrometer ``M``): 3.0". The paper covers the CCD era only; this value is
  our conservative rule (old catalogues, plate measurement), not a published number.

Not applied: any relaxation for many observations from one station in one night (their errors
are correlated, so N of them carry less than N times the information). :func:`mpc_sigma_arcsec` is
per observation; the caller (the orbit fit) sees the batches and may add such a rule.

The sigma of RA cos(dec) given by the table becomes the sigma of the RA angle itself (the
convention of :class:`~hpgm_ros.formats.records.Observation`) by dividing by cos(dec).

**Time: the printed precision.** An MPC time is printed to a fixed number of decimals of a day
(5 decimals: 0.864 s) or, in Find_Orb's high-precision form, of a second. A true time uniformly
distributed within half a unit of the last printed digit has the standard deviation
``unit / sqrt(12)`` (= half a unit / sqrt(3)): 0.249 s for 5 decimals of a day, 0.0249 s for 6,
0.029 s for a time printed to 0.1 s (:func:`time_sigma_s`). This is the floor from rounding alone:
a station's clock error adds to it and is not known from the line.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from hpgm_ros.formats.utc import UtcEpoch

__all__ = ["VERES2017", "SCHEME", "CATALOGS", "CCD_LIKE_NOTE2", "mpc_sigma_arcsec", "time_sigma_s",
           "DEFAULT_CCD_ARCSEC", "DEFAULT_CCD_NO_CATALOG_ARCSEC", "NON_CCD_ARCSEC"]

#: Name of the scheme (``Observation.sigma_source`` of the lines it weighted).
SCHEME = "veres2017"
#: Any other CCD observation: with / without a named reference catalogue, arcsec (Vereš et al. 2017).
DEFAULT_CCD_ARCSEC = 1.0
DEFAULT_CCD_NO_CATALOG_ARCSEC = 1.5
#: Photographic, encoder, transit-circle, micrometer observations: our rule (module doc), arcsec.
NON_CCD_ARCSEC = 3.0
#: Note-2 codes of detector (CCD-like) astrometry: CCD, CMOS, corrected CCD, CCD from XML, video
#: mini-normal places, normal places, occultation-derived, Hipparcos.
CCD_LIKE_NOTE2 = frozenset("CBcDnNEH")

#: MPC reference-catalogue codes (80-column column 72) -> catalogue (MPC list of catalogue codes).
CATALOGS = {
    "a": "USNO-A1.0", "b": "USNO-SA1.0", "c": "USNO-A2.0", "d": "USNO-SA2.0", "e": "UCAC-1", "f": "Tycho-1",
    "g": "Tycho-2", "h": "GSC-1.0", "i": "GSC-1.1", "j": "GSC-1.2", "k": "GSC-2.2", "l": "ACT", "m": "GSC-ACT",
    "n": "SDSS-DR8", "o": "USNO-B1.0", "p": "PPM", "q": "UCAC-4", "r": "UCAC-2", "s": "USNO-B2.0", "t": "PPMXL",
    "u": "UCAC-3", "v": "NOMAD", "w": "CMC-14", "x": "Hipparcos 2", "y": "Hipparcos", "z": "GSC",
    "A": "AC", "B": "SAO 1984", "C": "SAO", "D": "AGK 3", "E": "FK4", "F": "ACRS", "G": "Lick Gaspra",
    "H": "Ida93", "I": "Perth 70", "J": "COSMOS/UKST", "K": "Yale", "L": "2MASS", "M": "GSC-2.3",
    "N": "SDSS-DR7", "O": "SST-RC1", "P": "MPOSC3", "Q": "CMC-15", "R": "SST-RC4", "S": "URAT-1", "T": "URAT-2",
    "U": "Gaia-DR1", "V": "Gaia-DR2", "W": "Gaia-DR3", "X": "Gaia-EDR3", "Y": "UCAC-5", "Z": "ATLAS-2",
    "0": "IHW", "1": "PS1-DR1", "2": "PS1-DR2", "3": "Gaia-Int", "4": "GZ", "5": "USNO-UBAD", "6": "Gaia2016",
}
_GAIA = frozenset("UVWX")  # Gaia DR1, DR2, DR3, EDR3


@dataclass(frozen=True)
class _Rule:
    """One row of the table: ``sigma`` arcsec for ``code`` [and program] [before / from a UTC date]
    [by catalogue: ``by_catalog`` maps a set of catalogue codes to a sigma, ``otherwise`` the rest]."""

    code: str
    sigma: float
    program: str | None = None
    before: tuple[int, int, int] | None = None   # applies to epochs before this UTC date
    since: tuple[int, int, int] | None = None    # applies to epochs from this UTC date on
    by_catalog: tuple[tuple[frozenset, float], ...] = ()
    no_catalog: float | None = None              # sigma when the line names no catalogue


def _r(code, sigma, **kw):
    return _Rule(code, sigma, **kw)


#: Vereš et al. (2017), weighting-scheme table: observatory code -> one-sigma, arcsec.
VERES2017: tuple[_Rule, ...] = (
    _r("703", 1.0, before=(2014, 1, 1)), _r("703", 0.8, since=(2014, 1, 1)),        # Catalina Sky Survey
    _r("691", 0.6, before=(2003, 1, 1)), _r("691", 0.5, since=(2003, 1, 1)),        # Spacewatch
    _r("644", 0.6, before=(2003, 9, 1)), _r("644", 0.4, since=(2003, 9, 1)),        # NEAT, Palomar
    _r("704", 1.0), _r("G96", 0.5), _r("F51", 0.2), _r("G45", 0.6), _r("699", 0.8), _r("D29", 0.75),
    _r("C51", 1.0), _r("E12", 0.75), _r("608", 0.6), _r("J75", 1.0), _r("645", 0.3), _r("673", 0.3),
    _r("689", 0.5), _r("950", 0.5), _r("H01", 0.3), _r("J04", 0.4), _r("W84", 0.5),
    _r("G83", 0.3, program="2", by_catalog=((frozenset("qt"), 0.3), (_GAIA, 0.2)), no_catalog=1.0),
    *(_r(c, 0.4) for c in ("K92", "K93", "Q63", "Q64", "V37", "W85", "W86", "W87", "K91", "E10", "F65")),  # LCO
    _r("Y28", 1.5, by_catalog=((frozenset("tU"), 0.3),), no_catalog=1.5),
    _r("568", 1.5, by_catalog=((frozenset("os"), 0.5), (_GAIA, 0.1), (frozenset("t"), 0.2)), no_catalog=1.5),
    *(_r(c, 1.5, by_catalog=((_GAIA, 0.1),), no_catalog=1.5) for c in ("T09", "T12", "T14")),
    _r("309", 1.5, program="&", by_catalog=((frozenset("qt"), 0.3), (_GAIA, 0.2)), no_catalog=1.5),
)
_BY_CODE: dict[str, list[_Rule]] = {}
for _rule in VERES2017:
    _BY_CODE.setdefault(_rule.code, []).append(_rule)


def _applies(rule: _Rule, epoch: UtcEpoch, program: str) -> bool:
    if rule.program is not None and program != rule.program:
        return False
    if rule.before is not None and epoch >= UtcEpoch.from_calendar(*rule.before):
        return False
    if rule.since is not None and epoch < UtcEpoch.from_calendar(*rule.since):
        return False
    return True


def mpc_sigma_arcsec(code: str, epoch: UtcEpoch, note2: str = "C", catalog: str = " ", program: str = " ") -> float:
    """One-sigma of RA cos(dec) and of Dec, arcsec, for an MPC line (module doc: the ``veres2017`` scheme).

    ``note2`` is column 15 (technique), ``catalog`` column 72 (reference catalogue code, blank if
    none), ``program`` column 14 (note 1 / program code).
    """
    cat = catalog if catalog in CATALOGS else ""
    if note2 not in CCD_LIKE_NOTE2:
        return NON_CCD_ARCSEC
    for rule in _BY_CODE.get(code, ()):
        if not _applies(rule, epoch, program):
            continue
        if not cat and rule.no_catalog is not None:
            return rule.no_catalog
        for cats, sigma in rule.by_catalog:
            if cat in cats:
                return sigma
        return rule.sigma
    return DEFAULT_CCD_ARCSEC if cat else DEFAULT_CCD_NO_CATALOG_ARCSEC


def time_sigma_s(unit_s: float) -> float:
    """One-sigma of a time printed to a last digit worth ``unit_s`` seconds: ``unit_s / sqrt(12)``."""
    return unit_s / math.sqrt(12.0)
