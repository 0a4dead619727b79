"""The one exception type of the message layer."""
from __future__ import annotations

__all__ = ["MessageError"]


class MessageError(ValueError):
    """A logical message or its carrier is invalid.

    Raised on construction of a logical message (bad content), on encoding (a value the carrier
    cannot hold, e.g. an epoch past 2038) and on decoding (a carrier that does not follow the
    documented layout, an unknown schema version, bad content). The text names the message and
    the field, e.g. ``"AnglesObservation.el_rad: 1.7 is outside [-pi/2, pi/2]"``.
    """
