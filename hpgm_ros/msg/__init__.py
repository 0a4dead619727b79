"""hpgm_ros message layer: logical messages <-> common_interfaces carriers.

The logical messages are defined once, as IDL in ``msg_defs/*.msg`` (units and frames in the
comments), and mirrored here as frozen dataclasses over numpy arrays. Each has an
``encode_*`` (object -> carrier message) and ``decode_*`` (carrier -> validated object) pair;
``msg_defs/README.md`` gives the carriers, their layouts, topics, QoS and the reasons.

Importing this package needs neither rclpy nor the message packages (they are imported when a
codec runs), and nothing in it calls ``rclpy.init``.

>>> from hpgm_ros.msg import AnglesObservation, encode, decode, format_summary
"""
from hpgm_ros.msg.codecs import (
    CARRIERS,
    MIXTURE_FIELDS,
    carrier_type,
    decode,
    decode_angles_observation,
    decode_characteristic_bounds,
    decode_filter_info,
    decode_mixture,
    decode_posterior_odometry,
    decode_posterior_summary,
    decode_track_list,
    encode,
    encode_angles_observation,
    encode_characteristic_bounds,
    encode_filter_info,
    encode_mixture,
    encode_posterior_odometry,
    encode_posterior_summary,
    encode_track_list,
)
from hpgm_ros.msg.errors import MessageError
from hpgm_ros.msg.stamps import (
    MAX_STAMP_S,
    ns_to_time,
    seconds_to_time,
    time_to_ns,
    time_to_seconds,
)
from hpgm_ros.msg.text import format_summary
from hpgm_ros.msg.types import (
    KNOWN_STAGES,
    LOGICAL_MESSAGES,
    QUANTITY_SIZES,
    QUANTITY_UNITS,
    AnglesObservation,
    CharacteristicBound,
    CharacteristicBounds,
    FilterInfo,
    MixtureMsg,
    PosteriorSummary,
    TrackList,
    TrackSummary,
    cov_from_upper,
    cov_upper,
    enu_sigmas,
)

__all__ = [
    "MessageError",
    "AnglesObservation", "PosteriorSummary", "MixtureMsg", "CharacteristicBound",
    "CharacteristicBounds", "FilterInfo", "TrackSummary", "TrackList",
    "LOGICAL_MESSAGES", "KNOWN_STAGES", "QUANTITY_UNITS", "QUANTITY_SIZES",
    "cov_upper", "cov_from_upper", "enu_sigmas",
    "CARRIERS", "MIXTURE_FIELDS", "carrier_type", "encode", "decode",
    "encode_angles_observation", "decode_angles_observation",
    "encode_posterior_summary", "decode_posterior_summary",
    "encode_mixture", "decode_mixture",
    "encode_characteristic_bounds", "decode_characteristic_bounds",
    "encode_filter_info", "decode_filter_info",
    "encode_track_list", "decode_track_list",
    "encode_posterior_odometry", "decode_posterior_odometry",
    "seconds_to_time", "time_to_seconds", "ns_to_time", "time_to_ns", "MAX_STAMP_S",
    "format_summary",
]
