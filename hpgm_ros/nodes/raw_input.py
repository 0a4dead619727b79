"""Raw input subscriptions: a byte limit checked before deserialising, malformed CDR and DDS losses counted.

Every input topic of the ``tracker`` (``hpgm/observations``, ``hpgm/characteristics``,
``hpgm/truth``) and of the ``catalog`` (``hpgm/observations``) is subscribed with ``raw=True``:
the callback receives the serialised CDR bytes and a :class:`RawGuard` decides what to do with
them before any Python message object exists:

* more than ``max_message_bytes`` (default :data:`DEFAULT_MAX_MESSAGE_BYTES`, 64 KiB; a real
  observation is about 0.7 kB, a truth Odometry 0.7 kB, a set of characteristic bounds 2-3 kB)
  -> refused as ``size`` and dropped, never deserialised. The size bounds of
  :mod:`hpgm_ros.msg.codecs` apply after deserialising and stay as a second line: before this
  guard, 60 messages of 4.8 MB kept the tracker's executor busy for 155 s (each took seconds to
  turn into 200,000 Python ``KeyValue`` objects) and its RSS grew from 153 to 515 MB;
* bytes that do not deserialise (malformed CDR) -> refused as ``contract``, instead of being
  dropped unseen by the middleware;
* otherwise the message is handed on with the publisher's sequence number
  (``MessageInfo.publication_sequence_number``), from which :class:`LossCounter` counts what a
  full KEEP_LAST history overwrote (Fast DDS reports no ``message_lost`` event for that).

Deserialisation goes through ``rclpy.serialization.deserialize_message`` looked up at call time.
"""
from __future__ import annotations

import threading
from typing import Any, Callable

from hpgm_ros.msg.errors import clip
from hpgm_ros.nodes.common import ParamSpec

__all__ = ["DEFAULT_MAX_MESSAGE_BYTES", "max_message_bytes_param", "RawGuard", "LossCounter"]

#: Largest serialised input message accepted, bytes (every input topic; parameter ``max_message_bytes``).
DEFAULT_MAX_MESSAGE_BYTES = 65536


def max_message_bytes_param() -> ParamSpec:
    """The start-up parameter ``max_message_bytes`` (tracker and catalog)."""
    return ParamSpec("max_message_bytes", DEFAULT_MAX_MESSAGE_BYTES,
                     "Largest serialised message accepted on an input topic (observations, characteristics, truth), "
                     "bytes: a larger one is refused as size before it is deserialised (a real observation is about "
                     "0.7 kB).", 1024, 64 << 20, True)


class RawGuard:
    """The callback of a ``raw=True`` subscription (module docstring).

    ``deliver(msg, seq)`` gets each message that is small enough and deserialises (``seq``: the
    publication sequence number, or None); ``refuse(reason, why)`` gets every other one
    (``reason`` "size" or "contract"). ``what`` names the topic in the refusal text.
    """

    def __init__(self, msg_type, max_bytes: int, deliver: Callable[[Any, int | None], None],
                 refuse: Callable[[str, str], Any], what: str):
        self.msg_type, self.max_bytes, self.what = msg_type, int(max_bytes), what
        self._deliver, self._refuse = deliver, refuse

    def __call__(self, data: bytes, info) -> None:  # two arguments: rclpy passes the MessageInfo
        from rclpy import serialization

        n = len(data)
        if n > self.max_bytes:
            self._refuse("size", f"{self.what}: {n} bytes serialised, more than max_message_bytes = {self.max_bytes}: "
                                 "dropped before deserialising")
            return
        try:
            msg = serialization.deserialize_message(data, self.msg_type)
        except Exception as exc:  # noqa: BLE001 - whatever the deserialiser raises for garbage
            self._refuse("contract", f"{self.what}: malformed CDR ({n} bytes): {type(exc).__name__}")
            return
        seq = None
        if info:
            try:
                seq = info.get("publication_sequence_number")
            except AttributeError:
                seq = None
        self._deliver(msg, seq)


class LossCounter:
    """Observations the middleware dropped: gaps in each ``sensor_id``'s publication sequence numbers.

    Two publishers with one ``sensor_id`` confuse it, and what was lost before the first received
    sample is not seen. At most ``max_sensors`` sensor ids are followed (a flood of forged ids
    cannot grow it). ``on_loss(sensor_id, n)`` is called for every gap (the node logs it).
    """

    def __init__(self, on_loss: Callable[[str, int], None] | None = None, max_sensors: int = 1024):
        self.n_lost = 0
        self._last: dict[str, int] = {}
        self._max = int(max_sensors)
        self._on_loss = on_loss
        self._lock = threading.Lock()

    def count(self, sensor_id: str, seq: int | None) -> None:
        if seq is None:
            return
        with self._lock:
            last = self._last.get(sensor_id)
            gap = seq - last - 1 if last is not None and seq > last + 1 else 0
            self.n_lost += gap
            if len(self._last) < self._max or sensor_id in self._last:
                self._last[sensor_id] = seq
        if gap and self._on_loss is not None:
            self._on_loss(clip(sensor_id), gap)
