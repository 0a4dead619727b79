"""The one exception type of the message layer."""
from __future__ import annotations

__all__ = ["MessageError", "clip", "ECHO_CHARS", "ERROR_CHARS"]

#: Longest piece of received text echoed into a log line or ``/diagnostics``.
ECHO_CHARS = 200
#: Longest MessageError text: a few clipped values plus the explanation.
ERROR_CHARS = 1000


def clip(value, limit: int = ECHO_CHARS) -> str:
    """``str(value)`` made safe to echo: control characters escaped (no forged log lines, no
    terminal escapes) and cut to ``limit`` characters with the number cut, e.g.
    ``'aaaa...(+4194100 characters)'``."""
    text = value if isinstance(value, str) else str(value)
    cut = len(text) - limit
    if cut > 0:
        text = text[:limit]
    if not text.isprintable():
        text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return text + (f"...(+{cut} characters)" if cut > 0 else "")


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
        that does not parse as its type, wrong status names); ``"size"``: the carrier exceeds a
        size bound (:data:`hpgm_ros.msg.codecs.SIZE_LIMITS`) and was refused before decoding.

    The text is cut to :data:`ERROR_CHARS` characters with control characters escaped: it quotes
    received values, and callers log it.
    """

    def __init__(self, text: str = "", *, field: str | None = None, kind: str = "contract"):
        super().__init__(clip(text, ERROR_CHARS))
        self.field = field
        self.kind = kind
