"""The one exception type of the message layer."""
from __future__ import annotations

__all__ = ["MessageError"]


class MessageError(ValueError):
    """A logical message or its carrier is invalid.

    Raised on construction of a logical message (bad content), on encoding (a value the carrier
    cannot hold, e.g. an epoch past 2038) and on decoding (a carrier that does not follow the
    documented layout, an unknown schema version, bad content). The text names the message and
    the field, e.g. ``"AnglesObservation.el_rad: 1.7 is outside [-pi/2, pi/2]"``.

    Attributes (for callers that count refusals by cause, e.g. the tracker's ``/diagnostics``)
    ----------
    field : str or None
        The offending field (``"el_rad"``, ``"sigma_az_rad"``, ``"lower"``, ...), None when the
        problem is the carrier's layout as a whole.
    kind : str
        ``"value"``: the carrier follows the contract but a field's content is invalid (NaN,
        out of range, lower > upper, wrong unit); ``"contract"``: the carrier itself does not
        follow the documented layout (schema version, missing/unknown/repeated keys, a value
        that does not parse as its type, wrong status names).
    """

    def __init__(self, text: str = "", *, field: str | None = None, kind: str = "contract"):
        super().__init__(text)
        self.field = field
        self.kind = kind
