"""Encode/decode the logical messages to and from their common_interfaces carriers.

The carriers, their layouts and the reasons for choosing them are documented in
``msg_defs/README.md``. In short:

=======================  =====================================  ==========================
logical message          carrier                                schema version travels as
=======================  =====================================  ==========================
AnglesObservation        ``diagnostic_msgs/DiagnosticArray``    key ``schema_version``
PosteriorSummary         ``diagnostic_msgs/DiagnosticArray``    key ``schema_version``
GaussianMixture          ``sensor_msgs/PointCloud2``            field ``schema_version``
CharacteristicBounds     ``diagnostic_msgs/DiagnosticArray``    key ``schema_version``
FilterInfo               ``diagnostic_msgs/DiagnosticArray``    key ``schema_version``
TrackList                ``diagnostic_msgs/DiagnosticArray``    key ``schema_version``
(posterior, tools view)  ``nav_msgs/Odometry`` (SI, lossy)      (plain REP-103 semantics)
=======================  =====================================  ==========================

DiagnosticArray layout: ``header`` = (stamp, frame_id) of the logical message; one
``DiagnosticStatus`` per message (per quantity for the bounds) with ``name`` =
``"hpgm/<Message>"``, ``level`` = OK, ``message`` = a one-line human summary (ignored by the
decoder), ``hardware_id`` = the sensor id (observations) or empty, and ``values`` = one KeyValue
per IDL field, the key being the field name: ``schema_version`` first, then numbers written
with Python's ``repr`` (shortest text that reads back to the same float64; ``nan``/``inf``),
integers in decimal, arrays as ``[a, b, c]``, strings verbatim.

Message classes are imported inside the functions: importing this module needs no ROS, and
nothing here calls ``rclpy.init``.
"""
from __future__ import annotations

import functools
import math
import typing
from dataclasses import fields

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.msg.errors import MessageError, clip
from hpgm_ros.msg.stamps import seconds_to_time, time_to_seconds
from hpgm_ros.msg.types import (
    AnglesObservation,
    CharacteristicBound,
    CharacteristicBounds,
    FilterInfo,
    MixtureMsg,
    PosteriorSummary,
    TrackList,
    TrackSummary,
    check_covariances,
    cov_from_upper,
    cov_upper,
)

__all__ = [
    "CARRIERS",
    "STATUS_PREFIX",
    "carrier_type",
    "encode_angles_observation",
    "decode_angles_observation",
    "encode_posterior_summary",
    "decode_posterior_summary",
    "encode_mixture",
    "decode_mixture",
    "encode_characteristic_bounds",
    "decode_characteristic_bounds",
    "encode_filter_info",
    "decode_filter_info",
    "encode_track_list",
    "decode_track_list",
    "encode_posterior_odometry",
    "decode_posterior_odometry",
    "encode",
    "decode",
]

#: Logical message (IDL file stem) -> carrier type ("pkg/msg/Type").
CARRIERS: dict[str, str] = {
    "AnglesObservation": "diagnostic_msgs/msg/DiagnosticArray",
    "PosteriorSummary": "diagnostic_msgs/msg/DiagnosticArray",
    "GaussianMixture": "sensor_msgs/msg/PointCloud2",
    "CharacteristicBounds": "diagnostic_msgs/msg/DiagnosticArray",
    "FilterInfo": "diagnostic_msgs/msg/DiagnosticArray",
    "TrackList": "diagnostic_msgs/msg/DiagnosticArray",
}
#: DiagnosticStatus.name prefix of every hpgm_ros status.
STATUS_PREFIX = "hpgm/"
SCHEMA_KEY = "schema_version"


def carrier_type(name: str) -> type:
    """The carrier message class of a logical message, for ``create_publisher``/``create_subscription``.

    ``name`` is an IDL stem (``"AnglesObservation"``, ``"GaussianMixture"``, ...) or the logical
    class (``MixtureMsg`` maps to ``GaussianMixture``).
    """
    import importlib

    if isinstance(name, type):
        name = {MixtureMsg: "GaussianMixture"}.get(name, name.__name__)
    try:
        pkg, _, cls = CARRIERS[name].split("/")
    except KeyError:
        raise KeyError(f"no carrier for {name!r}; known: {', '.join(CARRIERS)}") from None
    return getattr(importlib.import_module(f"{pkg}.msg"), cls)


# --------------------------------------------------------------------------- text values
def _fmt_float(x: float) -> str:
    return repr(float(x))


def _fmt_array(a) -> str:
    return "[" + ", ".join(repr(float(v)) for v in np.asarray(a, dtype=np.float64).ravel()) + "]"


@functools.lru_cache(maxsize=None)
def _kind(cls: type, name: str) -> str:
    """'float' | 'int' | 'str' | 'array' | 'other' from the dataclass annotation."""
    ann = typing.get_type_hints(cls)[name]
    if ann is float:
        return "float"
    if ann is int:
        return "int"
    if ann is str:
        return "str"
    if ann is np.ndarray:
        return "array"
    return "other"


def _format_value(cls: type, name: str, value) -> str:
    kind = _kind(cls, name)
    if kind == "float":
        return _fmt_float(value)
    if kind == "int":
        return str(int(value))
    if kind == "str":
        return str(value)
    if kind == "array":
        return _fmt_array(value)
    raise TypeError(f"{cls.__name__}.{name} has no text form")


def _parse_float(owner: str, key: str, text: str) -> float:
    # float() also reads "1_000" (PEP 515 underscores), which no writer of the layout produces
    if not isinstance(text, str) or "_" in text:
        raise MessageError(f"{owner}.{key}: value {clip(repr(text))} is not a number (Python repr text expected)")
    try:
        return float(text)
    except (TypeError, ValueError):
        raise MessageError(f"{owner}.{key}: value {clip(repr(text))} is not a number") from None


def _parse_value(owner: str, cls: type, key: str, text: str):
    kind = _kind(cls, key)
    if kind == "str":
        return text
    if kind == "float":
        return _parse_float(owner, key, text)
    if kind == "int":
        if "_" in text:
            raise MessageError(f"{owner}.{key}: value {clip(repr(text))} is not a decimal integer")
        try:
            return int(text.strip(), 10)
        except (TypeError, ValueError):
            raise MessageError(f"{owner}.{key}: value {clip(repr(text))} is not a decimal integer") from None
    if kind == "array":
        body = text.strip()
        if not (body.startswith("[") and body.endswith("]")):
            raise MessageError(f"{owner}.{key}: value {clip(repr(text))} is not a list '[a, b, ...]'")
        body = body[1:-1].strip()
        items = [] if not body else body.split(",")
        return np.array([_parse_float(owner, key, item.strip()) for item in items], dtype=np.float64)
    raise MessageError(f"{owner}.{key}: unsupported field kind")


# --------------------------------------------------------------------------- DiagnosticArray
def _status(name: str, message: str, hardware_id: str, items: list[tuple[str, str]]):
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    return DiagnosticStatus(
        level=DiagnosticStatus.OK,
        name=name,
        message=message,
        hardware_id=hardware_id,
        values=[KeyValue(key=k, value=v) for k, v in items],
    )


def _array_msg(stamp: float, frame_id: str, statuses: list, what: str):
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Header

    header = Header(stamp=seconds_to_time(stamp, f"{what}.stamp"), frame_id=frame_id)
    return DiagnosticArray(header=header, status=statuses)


def _items(obj, keys: tuple[str, ...]) -> list[tuple[str, str]]:
    cls = type(obj)
    return [(SCHEMA_KEY, str(cls.SCHEMA_VERSION))] + [
        (k, _format_value(cls, k, getattr(obj, k))) for k in keys
    ]


#: Size bounds of a carrier, checked before anything is parsed: a message above
#: one is refused as a whole (``MessageError`` of kind ``"size"``; the tracker's reason ``size``),
#: so no decoder, log line or ``/diagnostics`` value ever handles megabytes of attacker text.
#: Generous next to what hpgm_ros writes (an observation: 1 status, 8 keys, values < 30
#: characters; a PosteriorSummary's covariance: ~900 characters).
MAX_ID_CHARS = 256  # header.frame_id, DiagnosticStatus.name and .hardware_id (sensor_id)
MAX_STATUSES = 64  # DiagnosticStatus per DiagnosticArray
MAX_KEYS = 64  # KeyValues per DiagnosticStatus
MAX_KEY_CHARS = 64
MAX_VALUE_CHARS = 8192  # one KeyValue.value, and DiagnosticStatus.message
SIZE_LIMITS = {"MAX_ID_CHARS": MAX_ID_CHARS, "MAX_STATUSES": MAX_STATUSES, "MAX_KEYS": MAX_KEYS,
               "MAX_KEY_CHARS": MAX_KEY_CHARS, "MAX_VALUE_CHARS": MAX_VALUE_CHARS}


def _too_big(what: str, field: str, n: int, limit: int, unit: str = "characters") -> MessageError:
    return MessageError(f"{what}: {field} has {n} {unit}, more than {limit}; refused unread", field=field, kind="size")


def _header(msg, what: str) -> tuple[float, str]:
    try:
        header = msg.header
        stamp, frame_id = header.stamp, header.frame_id
    except AttributeError:
        raise MessageError(f"{what}: carrier {type(msg).__name__} has no std_msgs/Header 'header'") from None
    if isinstance(frame_id, str) and len(frame_id) > MAX_ID_CHARS:
        raise _too_big(what, "frame_id", len(frame_id), MAX_ID_CHARS)
    return time_to_seconds(stamp, f"{what}.stamp"), frame_id


def _statuses(msg, what: str) -> list:
    try:
        statuses = msg.status
        n = len(statuses)
    except (AttributeError, TypeError):
        raise MessageError(f"{what}: carrier {type(msg).__name__} is not a diagnostic_msgs/DiagnosticArray") from None
    if n > MAX_STATUSES:
        raise _too_big(what, "status", n, MAX_STATUSES, "DiagnosticStatus entries")
    for st in statuses:
        for name in ("name", "hardware_id"):
            text = getattr(st, name, "")
            if isinstance(text, str) and len(text) > MAX_ID_CHARS:
                raise _too_big(what, name, len(text), MAX_ID_CHARS)
        message = getattr(st, "message", "")
        if isinstance(message, str) and len(message) > MAX_VALUE_CHARS:
            raise _too_big(what, "message", len(message), MAX_VALUE_CHARS)
        values = getattr(st, "values", ())
        if len(values) > MAX_KEYS:
            raise _too_big(what, "values", len(values), MAX_KEYS, "KeyValues")
        for kv in values:
            if len(kv.key) > MAX_KEY_CHARS:
                raise _too_big(what, "key", len(kv.key), MAX_KEY_CHARS)
            if len(kv.value) > MAX_VALUE_CHARS:
                raise _too_big(what, "value", len(kv.value), MAX_VALUE_CHARS)
    return list(statuses)


def _values(status, owner: str, cls: type, keys: tuple[str, ...]) -> dict:
    """KeyValues of one status -> {key: parsed value}, after the schema and layout checks."""
    level = status.level
    if (level if isinstance(level, int) else int.from_bytes(bytes(level), "little")) != 0:
        raise MessageError(f"{owner}: status {status.name!r} has level {bytes(level)!r}; an hpgm_ros carrier "
                           "is always level OK (0)")
    raw: dict[str, str] = {}
    for kv in status.values:
        if kv.key in raw:
            raise MessageError(f"{owner}: key {kv.key!r} appears twice in status {status.name!r}")
        raw[kv.key] = kv.value
    if SCHEMA_KEY not in raw:
        raise MessageError(f"{owner}: status {status.name!r} has no {SCHEMA_KEY!r} key; not an hpgm_ros carrier")
    version = raw.pop(SCHEMA_KEY).strip()
    accepted = tuple(str(v) for v in getattr(cls, "_accepted_schema_versions", (cls.SCHEMA_VERSION,)))
    if version not in accepted:
        raise MessageError(
            f"{owner}: unknown schema version {version!r} (this hpgm_ros decodes "
            f"{'version' if len(accepted) == 1 else 'versions'} {', '.join(accepted)}); upgrade the decoder "
            "or the publisher"
        )
    defaults = getattr(cls, "_version_1_defaults", {}) if version == "1" and version != str(cls.SCHEMA_VERSION) else {}
    if defaults:  # an older carrier: the keys it lacks take their documented values
        keys = tuple(k for k in keys if k not in defaults)
        if any(k in raw for k in defaults):
            raise MessageError(f"{owner}: a version-1 status carries version-2 key(s) {sorted(set(defaults) & set(raw))}")
    missing = [k for k in keys if k not in raw]
    if missing:
        raise MessageError(f"{owner}: status {status.name!r} lacks key(s) {', '.join(missing)}")
    extra = sorted(set(raw) - set(keys))
    if extra:
        raise MessageError(f"{owner}: status {status.name!r} has unknown key(s) {', '.join(extra)}")
    return {**defaults, **{k: _parse_value(owner, cls, k, raw[k]) for k in keys}}


def _single_status(msg, cls: type, what: str):
    statuses = _statuses(msg, what)
    want = STATUS_PREFIX + what
    if len(statuses) != 1 or statuses[0].name != want:
        raise MessageError(
            f"{what}: expected exactly one DiagnosticStatus named {want!r}, got "
            f"{[s.name for s in statuses]!r}"
        )
    return statuses[0]


def _build(cls: type, what: str, **kwargs):
    try:
        return cls(**kwargs)
    except TypeError as exc:  # e.g. a field of the wrong type slipped through
        raise MessageError(f"{what}: {exc}") from None


def _fields_except(cls: type, *skip: str) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls) if f.name not in skip)


_HEADER_FIELDS = ("stamp", "frame_id")


# --------------------------------------------------------------------------- AnglesObservation
_OBS_KEYS = _fields_except(AnglesObservation, *_HEADER_FIELDS, "sensor_id")


def encode_angles_observation(obs: AnglesObservation):
    """``AnglesObservation`` -> ``diagnostic_msgs/DiagnosticArray`` (one status).

    ``hardware_id`` carries ``sensor_id``; keys ``schema_version, az_rad, el_rad, sigma_az_rad,
    sigma_el_rad, site_lat_deg, site_lon_deg, site_height_m, angles`` (version 2; a version-1
    carrier without ``angles`` decodes as ``"azel"``).
    """
    what = "AnglesObservation"
    if not isinstance(obs, AnglesObservation):
        raise MessageError(f"{what}: cannot encode {type(obs).__name__}")
    a, b = ("az", "el") if obs.angles == "azel" else ("ra", "dec")
    text = (f"{a} {math.degrees(obs.az_rad):.7f} deg, {b} {math.degrees(obs.el_rad):.7f} deg, "
            f"sigma {obs.sigma_az_rad / ARCSEC_RAD:.3g}/{obs.sigma_el_rad / ARCSEC_RAD:.3g} arcsec")
    status = _status(STATUS_PREFIX + what, text, obs.sensor_id, _items(obs, _OBS_KEYS))
    return _array_msg(obs.stamp, obs.frame_id, [status], what)


def decode_angles_observation(msg) -> AnglesObservation:
    """``diagnostic_msgs/DiagnosticArray`` -> validated :class:`AnglesObservation`."""
    what = "AnglesObservation"
    stamp, frame_id = _header(msg, what)
    status = _single_status(msg, AnglesObservation, what)
    values = _values(status, what, AnglesObservation, _OBS_KEYS)
    return _build(AnglesObservation, what, stamp=stamp, frame_id=frame_id,
                  sensor_id=status.hardware_id, **values)


# --------------------------------------------------------------------------- PosteriorSummary
_POST_KEYS = _fields_except(PosteriorSummary, *_HEADER_FIELDS)


def encode_posterior_summary(post: PosteriorSummary):
    """``PosteriorSummary`` -> ``diagnostic_msgs/DiagnosticArray`` (one status, key per field).

    ``covariance`` is the 36 terms row-major (so a decoder can detect asymmetry).
    """
    what = "PosteriorSummary"
    if not isinstance(post, PosteriorSummary):
        raise MessageError(f"{what}: cannot encode {type(post).__name__}")
    sp = ", ".join(f"{v:.4g}" for v in post.sigma_position_enu_km)
    sv = ", ".join(f"{v:.4g}" for v in post.sigma_velocity_enu_m_s)
    text = (f"{post.stage} update {post.update_index}, K={post.n_components}: sigma ENU "
            f"position [{sp}] km, velocity [{sv}] m/s")
    status = _status(STATUS_PREFIX + what, text, "", _items(post, _POST_KEYS))
    return _array_msg(post.stamp, post.frame_id, [status], what)


def decode_posterior_summary(msg) -> PosteriorSummary:
    """``diagnostic_msgs/DiagnosticArray`` -> validated :class:`PosteriorSummary`."""
    what = "PosteriorSummary"
    stamp, frame_id = _header(msg, what)
    status = _single_status(msg, PosteriorSummary, what)
    values = _values(status, what, PosteriorSummary, _POST_KEYS)
    cov = values["covariance"]
    if cov.size != 36:
        raise MessageError(f"{what}.covariance: has {cov.size} values, expected 36 (6x6 row-major)")
    values["covariance"] = cov.reshape(6, 6)
    return _build(PosteriorSummary, what, stamp=stamp, frame_id=frame_id, **values)


# --------------------------------------------------------------------------- FilterInfo
_INFO_KEYS = _fields_except(FilterInfo, *_HEADER_FIELDS)


def encode_filter_info(info: FilterInfo):
    """``FilterInfo`` -> ``diagnostic_msgs/DiagnosticArray`` (one status, key per field)."""
    what = "FilterInfo"
    if not isinstance(info, FilterInfo):
        raise MessageError(f"{what}: cannot encode {type(info).__name__}")
    text = (f"{info.stage} update {info.update_index}, K={info.n_components}, ESS {info.ess:.4g}, "
            f"acceptance {info.mcmc_acceptance:.3g}, {info.runtime_s:.3g} s, "
            f"{info.n_obs_accepted} accepted / {info.n_obs_rejected} rejected")
    status = _status(STATUS_PREFIX + what, text, "", _items(info, _INFO_KEYS))
    return _array_msg(info.stamp, info.frame_id, [status], what)


def decode_filter_info(msg) -> FilterInfo:
    """``diagnostic_msgs/DiagnosticArray`` -> validated :class:`FilterInfo`."""
    what = "FilterInfo"
    stamp, frame_id = _header(msg, what)
    status = _single_status(msg, FilterInfo, what)
    values = _values(status, what, FilterInfo, _INFO_KEYS)
    return _build(FilterInfo, what, stamp=stamp, frame_id=frame_id, **values)


# --------------------------------------------------------------------------- CharacteristicBounds
_BOUND_KEYS = _fields_except(CharacteristicBound)
_BOUNDS_PREFIX = STATUS_PREFIX + "CharacteristicBounds/"


def encode_characteristic_bounds(cb: CharacteristicBounds):
    """``CharacteristicBounds`` -> ``diagnostic_msgs/DiagnosticArray``, one status per quantity.

    Status name ``hpgm/CharacteristicBounds/<quantity>``; keys ``schema_version, quantity,
    lower, upper, unit, frame``.
    """
    what = "CharacteristicBounds"
    if not isinstance(cb, CharacteristicBounds):
        raise MessageError(f"{what}: cannot encode {type(cb).__name__}")
    statuses = []
    for b in cb.bounds:
        span = ", ".join(f"[{lo:.6g}, {hi:.6g}]" for lo, hi in zip(b.lower, b.upper, strict=False))
        statuses.append(_status(_BOUNDS_PREFIX + b.quantity, f"{b.quantity} in {span} {b.unit} ({b.frame})",
                                "", _items(b, _BOUND_KEYS)))
    return _array_msg(cb.stamp, cb.frame_id, statuses, what)


def decode_characteristic_bounds(msg) -> CharacteristicBounds:
    """``diagnostic_msgs/DiagnosticArray`` -> validated :class:`CharacteristicBounds`."""
    what = "CharacteristicBounds"
    stamp, frame_id = _header(msg, what)
    statuses = _statuses(msg, what)
    if not statuses:
        raise MessageError(f"{what}: the DiagnosticArray has no status (expected one per quantity)")
    bounds = []
    for status in statuses:
        if not status.name.startswith(_BOUNDS_PREFIX):
            raise MessageError(f"{what}: status {status.name!r} is not named {_BOUNDS_PREFIX}<quantity>")
        values = _values(status, f"{what}.bounds", CharacteristicBound, _BOUND_KEYS)
        if status.name != _BOUNDS_PREFIX + values["quantity"]:
            raise MessageError(f"{what}: status {status.name!r} carries quantity {values['quantity']!r}")
        bounds.append(_build(CharacteristicBound, what, **values))
    return _build(CharacteristicBounds, what, stamp=stamp, frame_id=frame_id, bounds=tuple(bounds))


# --------------------------------------------------------------------------- TrackList
_TRACK_KEYS = _fields_except(TrackSummary)
_TRACKS_NAME = STATUS_PREFIX + "TrackList"


def encode_track_list(tl: TrackList):
    """``TrackList`` -> ``diagnostic_msgs/DiagnosticArray``: a status ``hpgm/TrackList`` (key
    ``schema_version``; its message counts the tracks), then one ``hpgm/TrackList/<track_id>`` per
    track (``hardware_id`` = the id; keys ``schema_version`` + the TrackSummary fields)."""
    what = "TrackList"
    if not isinstance(tl, TrackList):
        raise MessageError(f"{what}: cannot encode {type(tl).__name__}")
    n_conf = sum(t.status == "confirmed" for t in tl.tracks)
    head = _status(_TRACKS_NAME, f"{len(tl.tracks)} track(s), {n_conf} confirmed", "",
                   [(SCHEMA_KEY, str(TrackList.SCHEMA_VERSION))])
    statuses = [head]
    for t in tl.tracks:
        sp = ", ".join(f"{v:.4g}" for v in t.sigma_position_enu_km)
        statuses.append(_status(f"{_TRACKS_NAME}/{t.track_id}", f"{t.status}, {t.n_associated} obs, {t.stage}: "
                                f"sigma ENU [{sp}] km", t.track_id, _items(t, _TRACK_KEYS)))
    return _array_msg(tl.stamp, tl.frame_id, statuses, what)


def decode_track_list(msg) -> TrackList:
    """``diagnostic_msgs/DiagnosticArray`` -> validated :class:`TrackList`."""
    what = "TrackList"
    stamp, frame_id = _header(msg, what)
    statuses = _statuses(msg, what)
    if not statuses or statuses[0].name != _TRACKS_NAME:
        raise MessageError(f"{what}: the first status must be named {_TRACKS_NAME!r}, got "
                           f"{[s.name for s in statuses[:1]]!r}")
    _values(statuses[0], what, TrackList, ())
    tracks = []
    for status in statuses[1:]:
        values = _values(status, f"{what}.tracks", TrackSummary, _TRACK_KEYS)
        if status.name != f"{_TRACKS_NAME}/{values['track_id']}":
            raise MessageError(f"{what}: status {status.name!r} carries track {values['track_id']!r}")
        tracks.append(_build(TrackSummary, what, **values))
    return _build(TrackList, what, stamp=stamp, frame_id=frame_id, tracks=tuple(tracks))


# --------------------------------------------------------------------------- GaussianMixture
#: PointCloud2 row layout of the mixture: (name, count, datatype). Offsets follow in order,
#: little-endian; ``x..vz`` are the component mean (km, km/s), ``cov`` the 21-term upper triangle.
MIXTURE_FIELDS: tuple[tuple[str, int, str], ...] = (
    ("weight", 1, "FLOAT64"),
    ("x", 1, "FLOAT64"),
    ("y", 1, "FLOAT64"),
    ("z", 1, "FLOAT64"),
    ("vx", 1, "FLOAT64"),
    ("vy", 1, "FLOAT64"),
    ("vz", 1, "FLOAT64"),
    ("cov", 21, "FLOAT64"),
    (SCHEMA_KEY, 1, "UINT8"),
)
#: sensor_msgs/PointField datatype name -> (code, numpy type).
_PF_TYPES = {"INT8": (1, "i1"), "UINT8": (2, "u1"), "INT16": (3, "i2"), "UINT16": (4, "u2"),
             "INT32": (5, "i4"), "UINT32": (6, "u4"), "FLOAT32": (7, "f4"), "FLOAT64": (8, "f8")}
_PF_BY_CODE = {code: np_type for code, np_type in _PF_TYPES.values()}
_MEAN_NAMES = ("x", "y", "z", "vx", "vy", "vz")


def _mixture_dtype() -> tuple[np.dtype, int]:
    names, formats, offsets, offset = [], [], [], 0
    for name, count, dt in MIXTURE_FIELDS:
        names.append(name)
        base = np.dtype("<" + _PF_TYPES[dt][1])
        formats.append((base, (count,)) if count > 1 else base)
        offsets.append(offset)
        offset += base.itemsize * count
    point_step = -(-offset // 8) * 8  # pad rows to 8 bytes
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}), point_step


def encode_mixture(mix: MixtureMsg):
    """``MixtureMsg`` -> ``sensor_msgs/PointCloud2``: height 1, width K, one row per component.

    Row (232 bytes): weight f8, x y z vx vy vz f8 (km, km/s), cov f8 x 21 (upper triangle),
    schema_version u1, padding.
    """
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    what = "GaussianMixture"
    if not isinstance(mix, MixtureMsg):
        raise MessageError(f"{what}: cannot encode {type(mix).__name__}")
    dtype, point_step = _mixture_dtype()
    k = mix.n_components
    rows = np.zeros(k, dtype=dtype)
    rows["weight"] = mix.weights
    for i, name in enumerate(_MEAN_NAMES):
        rows[name] = mix.means[:, i]
    rows["cov"] = cov_upper(mix.covs)
    rows[SCHEMA_KEY] = MixtureMsg.SCHEMA_VERSION
    pfields = [PointField(name=name, offset=int(dtype.fields[name][1]), datatype=_PF_TYPES[dt][0], count=count)
               for name, count, dt in MIXTURE_FIELDS]
    return PointCloud2(
        header=Header(stamp=seconds_to_time(mix.stamp, f"{what}.stamp"), frame_id=mix.frame_id),
        height=1, width=k, fields=pfields, is_bigendian=False, point_step=point_step,
        row_step=point_step * k, data=rows.tobytes(), is_dense=True,
    )


def decode_mixture(msg) -> MixtureMsg:
    """``sensor_msgs/PointCloud2`` -> validated :class:`MixtureMsg`.

    Field offsets are read from the message (a re-packed cloud decodes); names, datatypes and
    counts must match :data:`MIXTURE_FIELDS` exactly, with no extra fields.
    """
    what = "GaussianMixture"
    stamp, frame_id = _header(msg, what)
    try:
        given = {f.name: f for f in msg.fields}
        height, width, point_step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
        data = bytes(msg.data)
        bigendian = bool(msg.is_bigendian)
    except (AttributeError, TypeError):
        raise MessageError(f"{what}: carrier {type(msg).__name__} is not a sensor_msgs/PointCloud2") from None
    if SCHEMA_KEY not in given:
        raise MessageError(f"{what}: PointCloud2 has no {SCHEMA_KEY!r} field; not an hpgm_ros mixture")
    if len(given) != len(msg.fields):
        raise MessageError(f"{what}: PointCloud2 repeats a field name")
    want = {name: (count, _PF_TYPES[dt][0]) for name, count, dt in MIXTURE_FIELDS}
    missing = [n for n in want if n not in given]
    extra = [n for n in given if n not in want]
    if missing or extra:
        raise MessageError(f"{what}: PointCloud2 fields do not follow the layout (missing {missing}, unknown {extra})")
    end = "<>"[bigendian]
    names, formats, offsets = [], [], []
    for name, (count, datatype) in want.items():
        f = given[name]
        if int(f.datatype) != datatype or int(f.count) != count:
            raise MessageError(f"{what}: PointCloud2 field {name!r} has datatype {f.datatype} x {f.count}, "
                               f"expected {datatype} x {count}")
        base = np.dtype(end + _PF_BY_CODE[datatype])
        if int(f.offset) + base.itemsize * count > point_step:
            raise MessageError(f"{what}: PointCloud2 field {name!r} ends past point_step={point_step}")
        names.append(name)
        formats.append((base, (count,)) if count > 1 else base)
        offsets.append(int(f.offset))
    if height != 1 or width < 1:
        raise MessageError(f"{what}: PointCloud2 must be height 1 x width K >= 1, got {height} x {width}")
    if row_step != point_step * width or len(data) != row_step * height:
        raise MessageError(f"{what}: PointCloud2 sizes disagree (point_step {point_step}, width {width}, "
                           f"row_step {row_step}, {len(data)} data bytes)")
    spans = sorted((off, off + np.dtype(fmt).itemsize, name) for name, fmt, off in zip(names, formats, offsets, strict=False))
    for (_, end_a, a), (start_b, _, b) in zip(spans, spans[1:], strict=False):
        if start_b < end_a:  # numpy would happily alias them
            raise MessageError(f"{what}: PointCloud2 fields {a!r} and {b!r} overlap")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    rows = np.frombuffer(data, dtype=dtype, count=width)
    versions = np.unique(rows[SCHEMA_KEY])
    if versions.tolist() != [MixtureMsg.SCHEMA_VERSION]:
        raise MessageError(f"{what}: unknown schema version(s) {versions.tolist()} (this hpgm_ros decodes "
                           f"version {MixtureMsg.SCHEMA_VERSION}); upgrade the decoder or the publisher")
    means = np.stack([rows[n].astype(np.float64) for n in _MEAN_NAMES], axis=1)
    covs = cov_from_upper(rows["cov"].astype(np.float64))
    return _build(MixtureMsg, what, stamp=stamp, frame_id=frame_id,
                  weights=rows["weight"].astype(np.float64), means=means, covs=covs)


# --------------------------------------------------------------------------- Odometry view
def encode_posterior_odometry(post: PosteriorSummary, child_frame_id: str = "hpgm_target"):
    """A ``nav_msgs/Odometry`` view of a posterior summary, in SI units (REP 103), for rviz,
    PlotJuggler and other stock tools. Lossy by construction.

    - ``header`` = (stamp, frame_id) of the summary; ``child_frame_id`` names the target.
    - ``pose.pose.position`` = mean position in **m**; ``orientation`` = identity (no attitude is
      estimated), so the child frame's axes are the ECI axes and the twist below is ECI.
    - ``pose.covariance`` (6x6 over x, y, z, rot x, rot y, rot z, row-major): the position block
      in m^2 at [0:3, 0:3]; every rotational row/column 0.
    - ``twist.twist.linear`` = mean velocity in **m/s**; ``twist.covariance``: velocity block in
      m^2/s^2 at [0:3, 0:3], angular rows/columns 0.
    - The position-velocity cross-covariance has no slot in Odometry and is dropped; so are the
      stage, counts, entropy and ENU sigmas. The full information is in the PosteriorSummary and
      GaussianMixture carriers.
    """
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Header

    if not isinstance(post, PosteriorSummary):
        raise MessageError(f"Odometry view: cannot encode {type(post).__name__}")
    msg = Odometry(header=Header(stamp=seconds_to_time(post.stamp, "Odometry.stamp"), frame_id=post.frame_id),
                   child_frame_id=child_frame_id)
    p = post.mean_position_km * 1e3
    v = post.mean_velocity_km_s * 1e3
    msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = map(float, p)
    msg.pose.pose.orientation.w = 1.0
    msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.linear.z = map(float, v)
    pose_cov = np.zeros((6, 6))
    pose_cov[:3, :3] = post.covariance[:3, :3] * 1e6
    twist_cov = np.zeros((6, 6))
    twist_cov[:3, :3] = post.covariance[3:, 3:] * 1e6
    msg.pose.covariance = pose_cov.ravel()
    msg.twist.covariance = twist_cov.ravel()
    return msg


def decode_posterior_odometry(msg) -> tuple[float, str, np.ndarray, np.ndarray]:
    """Inverse of :func:`encode_posterior_odometry`.

    Returns
    -------
    stamp : float, s
    frame_id : str
    mean : (6,) array, km and km/s (ECI)
    cov : (6, 6) array, km^2, km^2/s^2, with a zero position-velocity block (not carried)
    """
    what = "Odometry"
    stamp, frame_id = _header(msg, what)
    try:
        p, q, v = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist.linear
        pose_cov = np.asarray(msg.pose.covariance, dtype=np.float64)
        twist_cov = np.asarray(msg.twist.covariance, dtype=np.float64)
    except AttributeError:
        raise MessageError(f"{what}: carrier {type(msg).__name__} is not a nav_msgs/Odometry") from None
    if (q.x, q.y, q.z, q.w) != (0.0, 0.0, 0.0, 1.0):
        raise MessageError(f"{what}.pose.pose.orientation: expected the identity quaternion (axes = {frame_id!r})")
    for name, c in (("pose.covariance", pose_cov), ("twist.covariance", twist_cov)):
        if c.size != 36:
            raise MessageError(f"{what}.{name}: has {c.size} terms, expected 36")
    mean = np.array([p.x, p.y, p.z, v.x, v.y, v.z], dtype=np.float64) * 1e-3
    cov = np.zeros((6, 6))
    cov[:3, :3] = pose_cov.reshape(6, 6)[:3, :3] * 1e-6
    cov[3:, 3:] = twist_cov.reshape(6, 6)[:3, :3] * 1e-6
    if not np.isfinite(mean).all():
        raise MessageError(f"{what}: mean position/velocity is not finite")
    check_covariances(what, "covariance", cov[None], indexed=False)
    return stamp, frame_id, mean, cov


# --------------------------------------------------------------------------- dispatch
_ENCODERS = {
    AnglesObservation: encode_angles_observation,
    PosteriorSummary: encode_posterior_summary,
    MixtureMsg: encode_mixture,
    CharacteristicBounds: encode_characteristic_bounds,
    FilterInfo: encode_filter_info,
    TrackList: encode_track_list,
}


def encode(obj):
    """Carrier message of any logical message object."""
    try:
        return _ENCODERS[type(obj)](obj)
    except KeyError:
        raise MessageError(f"no carrier for {type(obj).__name__}") from None


def decode(msg):
    """Logical message of any hpgm_ros carrier, recognised by its status names or fields.

    A ``DiagnosticArray`` is dispatched on the name of its first status
    (``hpgm/AnglesObservation``, ``hpgm/PosteriorSummary``, ``hpgm/FilterInfo``,
    ``hpgm/CharacteristicBounds/<quantity>``, ``hpgm/TrackList``); a ``PointCloud2`` is a mixture.
    """
    if hasattr(msg, "status"):
        statuses = _statuses(msg, "DiagnosticArray")
        name = statuses[0].name if statuses else ""
        if name.startswith(_BOUNDS_PREFIX):
            return decode_characteristic_bounds(msg)
        if name == _TRACKS_NAME:
            return decode_track_list(msg)
        decoder = {
            STATUS_PREFIX + "AnglesObservation": decode_angles_observation,
            STATUS_PREFIX + "PosteriorSummary": decode_posterior_summary,
            STATUS_PREFIX + "FilterInfo": decode_filter_info,
        }.get(name)
        if decoder is None:
            raise MessageError(f"DiagnosticArray with status {name!r} is not an hpgm_ros message")
        return decoder(msg)
    if hasattr(msg, "point_step"):
        return decode_mixture(msg)
    raise MessageError(f"{type(msg).__name__} is not an hpgm_ros carrier")
