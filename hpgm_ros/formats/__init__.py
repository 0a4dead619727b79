"""Standard data formats in and out: observations from CCSDS TDM, MPC ADES and MPC 80-column files,
orbit products to CCSDS OEM/OPM (and the full mixture to a documented JSON beside them).

A core layer: imports :mod:`hpgm_ros.astro`, :mod:`hpgm_ros.sensors` and :mod:`hpgm_ros.filters`
only; no rclpy. Readers return :class:`~hpgm_ros.formats.records.ReadResult` (observations with
exact UTC epochs, plus the refused ones counted by reason); :func:`to_measurements` makes the
project's :class:`~hpgm_ros.sensors.measurement.AnglesMeasurement` from them for a frame epoch.
"""
import re

from hpgm_ros.formats.ades import read_ades, read_ades_text
from hpgm_ros.formats.mpc80 import looks_like_mpc80, read_mpc80, read_mpc80_text
from hpgm_ros.formats.obscodes import ObsCodes, builtin_obscodes, load_obscodes
from hpgm_ros.formats.odm import OemAppender, read_mixture_json, read_oem, write_mixture_json, write_oem, write_opm
from hpgm_ros.formats.records import (
    DEFAULT_MAX_BYTES,
    DEFAULT_MAX_OBSERVATIONS,
    FormatError,
    Observation,
    ReadResult,
    merge,
    read_capped_file,
    split_lines,
    to_measurements,
)
from hpgm_ros.formats.sites import MPC_SITES, load_sites, site_table
from hpgm_ros.formats.tdm import read_tdm, read_tdm_text, write_tdm
from hpgm_ros.formats.utc import UtcEpoch, parse_epoch

__all__ = ["FormatError", "Observation", "ReadResult", "merge", "to_measurements", "MPC_SITES", "load_sites",
           "site_table", "UtcEpoch", "parse_epoch", "read_observations", "read_tdm", "read_tdm_text", "write_tdm",
           "read_ades", "read_ades_text", "read_mpc80", "read_mpc80_text", "ObsCodes", "builtin_obscodes",
           "load_obscodes", "OemAppender", "read_mixture_json", "read_oem", "write_mixture_json",
           "write_oem", "write_opm"]


def read_observations(path, *, max_bytes: int = DEFAULT_MAX_BYTES, max_observations: int | None = DEFAULT_MAX_OBSERVATIONS,
                      **kw) -> ReadResult:
    """Read any supported observation file, chosen by content: TDM (KVN or XML), ADES (PSV or XML)
    or MPC 80-column.

    Keywords: ``sites`` (the user's station table, wins), ``obscodes`` (MPC code -> Site, replaces
    the packaged MPC list), ``sigma_rad`` (rad; None = the file's own, else the MPC weighting
    scheme, else 1.5"), ``weighting`` (MPC files only: ``"veres2017"`` or None), ``strict``,
    ``require``; see :func:`hpgm_ros.formats.tdm.read_tdm_text`,
    :func:`hpgm_ros.formats.ades.read_ades_text`, :func:`hpgm_ros.formats.mpc80.read_mpc80_text`.
    Content rules, in order (docs/FORMATS.md): ``CCSDS_TDM_VERS`` or ``<tdm>`` is a TDM; ``<ades>``
    is ADES XML; data lines (after blank and ``#`` comment lines and MPC header records) without
    ``|`` of which one parses as an 80-column observation are MPC; otherwise a file starting with
    ``#``/``!`` or with ``|`` in its first line is ADES PSV (whose column line has ``|``, so a
    commented MPC file and an ADES PSV file are told apart).
    The file is read by :func:`~hpgm_ros.formats.records.read_source_text` (a regular file of at
    most ``max_bytes`` bytes, else :class:`FormatError` ``not_regular_file`` / ``too_large``); more
    than ``max_observations`` observations (None: no cap) raise ``too_many_observations``.
    """
    return read_capped_file(path, _read_text, max_bytes=max_bytes, max_observations=max_observations, **kw)


def _read_text(text: str, *, source: str, **kw) -> ReadResult:
    head = text.lstrip()[:4096]
    first = split_lines(head)[0] if head else ""
    mpc_only = {k: kw.pop(k) for k in ("weighting",) if k in kw}  # a keyword of the MPC reader only
    if first.startswith("CCSDS_TDM_VERS") or (head.startswith("<") and re.search(r"<(\w+:)?tdm\b", head, re.ASCII)):
        return read_tdm_text(text, source=source, **kw)
    if head.startswith("<") and re.search(r"<(\w+:)?ades\b", head, re.ASCII):
        return read_ades_text(text, source=source, **kw)
    if looks_like_mpc80(text):
        return read_mpc80_text(text, source=source, **kw, **mpc_only)
    if first.startswith(("#", "!")) or "|" in first:
        return read_ades_text(text, source=source, **kw)
    raise FormatError("unknown_format", "neither a TDM (CCSDS_TDM_VERS / <tdm>), an ADES file (PSV or <ades>) nor "
                      "MPC 80-column observations", 1, source)
