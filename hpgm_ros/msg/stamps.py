"""Float seconds <-> ``builtin_interfaces/Time``, without int32 wrap-around or float drift.

``builtin_interfaces/Time`` is ``int32 sec`` + ``uint32 nanosec``. rclpy accepts any Python int
for ``sec`` and the serializer silently wraps it (2**31 s, 2038-01-19T03:14:08Z, becomes
-2**31), so every conversion here checks the range and raises :class:`MessageError` instead.
Negative times are refused too: rclpy's own ``Time`` refuses them, and a negative ``sec`` read
from a carrier is what a wrapped far-future epoch looks like.

Seconds are split as ``sec = floor(t)`` and ``nanosec = round((t - sec) * 1e9)`` (the fraction
``t - sec`` is exact in float64), with the carry when it rounds to 1e9; the way back divides the
integer ``sec * 1e9 + nanosec`` once (correctly rounded). So a stamp is kept to the nearest
nanosecond, and any float of the form ``k / 1e9`` (and any float above about 4.5e6 s, whose
spacing exceeds 1 ns) survives ``seconds -> Time -> seconds`` exactly. Float64 itself resolves
only about 2.4e-7 s at Unix epochs of 2024: use the ``*_ns`` functions where integer nanoseconds
must survive.
"""
from __future__ import annotations

import math
from datetime import datetime, timezone

from hpgm_ros.msg.errors import MessageError

__all__ = [
    "INT32_MAX",
    "MAX_STAMP_S",
    "seconds_to_time",
    "time_to_seconds",
    "ns_to_time",
    "time_to_ns",
    "check_stamp",
    "stamp_iso",
]

INT32_MAX = 2**31 - 1
#: The last representable epoch: 2038-01-19T03:14:07.999999999Z as float seconds.
MAX_STAMP_S = INT32_MAX + 0.999999999
_NS = 1_000_000_000


def _range_error(what: str, value) -> MessageError:
    return MessageError(
        f"{what}: epoch {value!r} s is outside [0, 2**31) s, i.e. before 1970-01-01 or after "
        "2038-01-19T03:14:07Z; builtin_interfaces/Time.sec is int32 and would wrap. Stamp with "
        "a time base that fits (e.g. seconds from the scenario epoch) instead"
    )


def check_stamp(t_s: float, what: str = "stamp") -> float:
    """Return ``float(t_s)`` if it is a finite epoch that fits ``builtin_interfaces/Time``.

    Raises
    ------
    MessageError
        Not a finite number, negative, or at/after 2**31 s (2038).
    """
    try:
        value = float(t_s)
    except (TypeError, ValueError):
        raise MessageError(f"{what}: {t_s!r} is not a number of seconds") from None
    if not math.isfinite(value):
        raise MessageError(f"{what}: {value!r} is not a finite number of seconds")
    sec, _ = _split(value)
    if sec < 0 or sec > INT32_MAX:
        raise _range_error(what, t_s)
    return value


def _split(value: float) -> tuple[int, int]:
    """(sec, nanosec) of finite float seconds, rounded to the nearest ns with carry."""
    sec = math.floor(value)
    nanosec = round((value - sec) * 1e9)  # value - sec is exact in float64
    if nanosec >= _NS:
        sec, nanosec = sec + 1, nanosec - _NS
    return int(sec), int(nanosec)


def seconds_to_time(t_s: float, what: str = "stamp"):
    """``builtin_interfaces.msg.Time`` for ``t_s`` seconds (float, >= 0, < 2**31).

    Rounds to the nearest nanosecond, carrying into ``sec`` (0.9999999999 -> sec=1, nanosec=0).

    Raises
    ------
    MessageError
        NaN/inf, negative, or past int32 seconds (2038-01-19T03:14:07Z).
    """
    from builtin_interfaces.msg import Time

    sec, nanosec = _split(check_stamp(t_s, what))
    return Time(sec=sec, nanosec=nanosec)


def _check_time_msg(msg, what: str) -> tuple[int, int]:
    try:
        sec, nanosec = int(msg.sec), int(msg.nanosec)
    except (AttributeError, TypeError, ValueError):
        raise MessageError(f"{what}: {msg!r} is not a builtin_interfaces/Time") from None
    if sec < 0:
        raise MessageError(
            f"{what}: Time.sec={sec} is negative: either before 1970 or a far-future epoch that "
            "wrapped int32 seconds (after 2038-01-19T03:14:07Z); refusing it"
        )
    if sec > INT32_MAX:
        raise _range_error(what, sec)
    if not 0 <= nanosec < _NS:
        raise MessageError(f"{what}: Time.nanosec={nanosec} is outside [0, 1e9)")
    return sec, nanosec


def time_to_seconds(msg, what: str = "stamp") -> float:
    """Float seconds of a ``builtin_interfaces/Time`` (nearest float64 to sec + nanosec/1e9)."""
    sec, nanosec = _check_time_msg(msg, what)
    # sec + nanosec * 1e-9 would round twice; the integer sum divided once is correctly rounded.
    return (sec * _NS + nanosec) / _NS


def ns_to_time(t_ns: int, what: str = "stamp"):
    """``builtin_interfaces.msg.Time`` for integer nanoseconds (exact)."""
    from builtin_interfaces.msg import Time

    if isinstance(t_ns, bool) or not isinstance(t_ns, int):
        raise MessageError(f"{what}: {t_ns!r} is not an integer number of nanoseconds")
    sec, nanosec = divmod(t_ns, _NS)
    if sec < 0 or sec > INT32_MAX:
        raise _range_error(what, t_ns / _NS)
    return Time(sec=int(sec), nanosec=int(nanosec))


def time_to_ns(msg, what: str = "stamp") -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time`` (exact)."""
    sec, nanosec = _check_time_msg(msg, what)
    return sec * _NS + nanosec


def stamp_iso(t_s: float) -> str:
    """``t_s`` (s since 1970-01-01 UTC) as ISO 8601 UTC text, for humans."""
    try:
        sec, nanosec = _split(float(t_s))
        text = datetime.fromtimestamp(sec, tz=timezone.utc).strftime("%Y-%m-%dT%H:%M:%S")
    except (OverflowError, OSError, ValueError):
        return "?"
    return f"{text}.{nanosec:09d}Z"
