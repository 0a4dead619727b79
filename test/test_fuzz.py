"""Property-based fuzzing of every decoder and every tracker callback (hypothesis).

Properties
----------
1. Round trips: a valid logical message survives ``encode -> (CDR bytes) -> decode`` exactly
   (AnglesObservation, PosteriorSummary, GaussianMixture, CharacteristicBounds, FilterInfo).
2. Decoders never crash: on random and malformed carriers (DiagnosticArray key/value pairs
   missing, doubled, renamed, with NaN/inf/huge/unicode/empty values, wrong schema version,
   status names and counts; PointCloud2 fields, sizes, byte order and data; Odometry with
   NaN/inf/huge entries) every ``decode_*`` either returns a valid object or raises the
   documented :class:`MessageError`, nothing else.
3. Callbacks never crash and never change the estimate: ``TrackerNode._on_observation``,
   ``_on_bounds`` and ``_on_truth``, called directly on a tracker holding an estimate, never
   raise; a message that does not decode is counted as rejected (observations) or ignored, and
   leaves the queue, the bounds and the truth table as they were; the state and history never
   change (the fuzzed observations are older than the estimate, so even those that decode are
   rejected by the worker).

Deterministic (``derandomize=True``, no example database); example counts keep the file at
about 20 s. ``FUZZ_EXAMPLES`` (environment) scales them for a longer campaign.
"""
from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
pytest.importorskip("rclpy")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from hpgm_ros.msg import (  # noqa: E402
    AnglesObservation,
    CharacteristicBound,
    CharacteristicBounds,
    FilterInfo,
    MessageError,
    MixtureMsg,
    PosteriorSummary,
    decode,
    decode_angles_observation,
    decode_characteristic_bounds,
    decode_filter_info,
    decode_mixture,
    decode_posterior_odometry,
    decode_posterior_summary,
    encode,
    encode_angles_observation,
    encode_characteristic_bounds,
    encode_mixture,
    enu_sigmas,
)
from hpgm_ros.msg.types import QUANTITY_SIZES, QUANTITY_UNITS  # noqa: E402

SCALE = float(os.environ.get("FUZZ_EXAMPLES", "1"))


def _fuzz(n: int):
    return settings(max_examples=max(1, int(n * SCALE)), deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])


#: Counts per property (printed at the end of the module with -s, for the closing note).
TALLY: dict[str, dict[str, int]] = {}


@pytest.fixture(scope="module", autouse=True)
def _print_tally():
    """After the module: how many cases each property ran and how they ended (shown with -s)."""
    yield
    for prop, outcomes in sorted(TALLY.items()):
        print(f"\n{prop}: " + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())), end="")
    print()


def _count(prop: str, outcome: str) -> None:
    TALLY.setdefault(prop, {}).setdefault(outcome, 0)
    TALLY[prop][outcome] += 1


DECODERS = {
    "decode_angles_observation": decode_angles_observation,
    "decode_posterior_summary": decode_posterior_summary,
    "decode_filter_info": decode_filter_info,
    "decode_characteristic_bounds": decode_characteristic_bounds,
    "decode_mixture": decode_mixture,
    "decode_posterior_odometry": decode_posterior_odometry,
    "decode": decode,
}


def _decode_or_refuse(prop: str, decoder, msg):
    """Run a decoder: a valid object, or MessageError; any other exception fails the test."""
    try:
        out = decoder(msg)
    except MessageError:
        _count(prop, "MessageError")
        return None
    _count(prop, "decoded")
    return out


# ------------------------------------------------------------------------------ strategies
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


def ros_text(**kw):
    """Text a ROS string can carry: UTF-8 without NUL (the carrier would cut the text at a NUL and
    cannot serialize a lone surrogate; the logical messages refuse both with MessageError)."""
    return st.text(alphabet=st.characters(codec="utf-8", exclude_characters="\x00"), **kw)


NASTY_TEXT = ["nan", "NaN", "-nan", "inf", "-inf", "+inf", "Infinity", "1e400", "-1e400", "1e308", "-1e308",
              "1e-400", "4.9e-324", "0", "-0", "", " ", "  1.5  ", "1_000", "0x10", "1e", "e5", "--1", "1.0.0",
              "[]", "[1, 2]", "[nan]", "[", "]", "None", "True", "\x00", "\u0661\u0662", "\U0001d7cf", "١.٥",
              "3\u00a0", "½", "9" * 400, "-" + "9" * 400, "1" * 5000]
value_text = st.one_of(
    st.sampled_from(NASTY_TEXT),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-(10**40), max_value=10**40).map(str),
    st.text(max_size=30),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=40).map(
        lambda v: "[" + ", ".join(repr(x) for x in v) + "]"),
)
key_text = st.one_of(st.sampled_from(["schema_version", "az_rad", "el_rad", "sigma_az_rad", "sigma_el_rad",
                                      "site_lat_deg", "site_lon_deg", "site_height_m", "stamp", "quantity",
                                      "lower", "upper", "unit", "frame", "covariance", "stage", ""]),
                     st.text(max_size=20))


@st.composite
def angles_observations(draw, stamp=None):
    return AnglesObservation(
        stamp=draw(st.floats(0.0, 2.0**31 - 1.0)) if stamp is None else draw(stamp),
        frame_id=draw(ros_text(min_size=1, max_size=20).filter(str.strip)),
        sensor_id=draw(ros_text(max_size=20)),
        az_rad=draw(st.floats(0.0, 2.0 * math.pi)), el_rad=draw(st.floats(-0.5 * math.pi, 0.5 * math.pi)),
        sigma_az_rad=draw(st.floats(1e-300, math.pi).filter(lambda x: x > 0)),
        sigma_el_rad=draw(st.floats(1e-300, math.pi).filter(lambda x: x > 0)),
        site_lat_deg=draw(st.floats(-90.0, 90.0)), site_lon_deg=draw(st.floats(-180.0, 360.0)),
        site_height_m=draw(st.floats(-1e4, 1e5)))


def _spd(draw, scale_exp=(-6, 12)) -> np.ndarray:
    """A random symmetric positive-definite 6x6 (variances spanning many decades)."""
    a = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=36, max_size=36))).reshape(6, 6)
    d = 10.0 ** np.array(draw(st.lists(st.floats(*scale_exp), min_size=6, max_size=6)))
    c = a @ a.T + 1e-3 * np.eye(6)
    s = np.sqrt(d / np.diag(c))
    out = c * np.outer(s, s)
    return 0.5 * (out + out.T)


@st.composite
def posterior_summaries(draw):
    cov = _spd(draw)
    q = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4))) + np.array([0, 0, 0, 1e-3])
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    sp, sv = enu_sigmas(cov, R)
    return PosteriorSummary(
        stamp=draw(st.floats(0.0, 2.0**31 - 1.0)), frame_id="eci",
        stage=draw(st.from_regex(r"\A[a-z][a-z0-9_]{0,10}\Z")), update_index=draw(st.integers(0, 2**32 - 1)),
        n_components=draw(st.integers(1, 2**32 - 1)), entropy=draw(finite),
        mean_position_km=draw(st.lists(finite, min_size=3, max_size=3)),
        mean_velocity_km_s=draw(st.lists(finite, min_size=3, max_size=3)),
        enu_frame_id=draw(ros_text(min_size=1, max_size=10).filter(str.strip)),
        sigma_position_enu_km=sp, sigma_velocity_enu_m_s=sv, covariance=cov)


@st.composite
def mixtures(draw):
    k = draw(st.integers(1, 6))
    w = np.array(draw(st.lists(st.floats(1e-6, 1.0), min_size=k, max_size=k)))
    w = w / w.sum()
    means = np.array(draw(st.lists(finite, min_size=6 * k, max_size=6 * k))).reshape(k, 6)
    covs = np.stack([_spd(draw) for _ in range(k)])
    return MixtureMsg(stamp=draw(st.floats(0.0, 2.0**31 - 1.0)), frame_id="eci", weights=w, means=means, covs=covs)


@st.composite
def characteristic_bounds(draw):
    names = draw(st.lists(st.sampled_from(sorted(QUANTITY_UNITS)), min_size=1, max_size=4, unique=True))
    out = []
    for q in names:
        n = QUANTITY_SIZES[q]
        a = np.array(draw(st.lists(st.floats(allow_nan=False), min_size=n, max_size=n)))
        b = np.array(draw(st.lists(st.floats(allow_nan=False), min_size=n, max_size=n)))
        out.append(CharacteristicBound(quantity=q, lower=np.minimum(a, b), upper=np.maximum(a, b),
                                       unit=QUANTITY_UNITS[q], frame=draw(ros_text(min_size=1, max_size=10).filter(str.strip))))
    return CharacteristicBounds(stamp=draw(st.floats(0.0, 2.0**31 - 1.0)), frame_id="college_station_enu",
                                bounds=tuple(out))


@st.composite
def filter_infos(draw):
    nan_or = lambda lo, hi: st.one_of(st.just(math.nan), st.floats(lo, hi))  # noqa: E731
    return FilterInfo(
        stamp=draw(st.floats(0.0, 2.0**31 - 1.0)), frame_id="eci", stage=draw(st.from_regex(r"\A[a-z][a-z0-9_]{0,8}\Z")),
        update_index=draw(st.integers(0, 2**32 - 1)), n_components=draw(st.integers(1, 1000)),
        entropy=draw(finite), ess=draw(nan_or(0.0, 1e300)), mcmc_acceptance=draw(nan_or(0.0, 1.0)),
        nees=draw(nan_or(0.0, 1e300)), truth_hpd_level=draw(nan_or(0.0, 1.0)), runtime_s=draw(st.floats(0.0, 1e9)),
        n_obs_accepted=draw(st.integers(0, 2**32 - 1)), n_obs_rejected=draw(st.integers(0, 2**32 - 1)))


def _same(a, b) -> None:
    """Field-wise equality of two logical messages (NaN == NaN)."""
    from dataclasses import fields

    assert type(a) is type(b)
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "bounds":
            for bx, by in zip(x, y, strict=True):
                _same(bx, by)
        elif isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y)
        elif isinstance(x, float):
            assert (math.isnan(x) and math.isnan(y)) or x == y, (f.name, x, y)
        else:
            assert x == y, (f.name, x, y)


# ------------------------------------------------------------------------------ 1. round trips
@pytest.mark.parametrize("strategy", [angles_observations(), posterior_summaries(), mixtures(),
                                      characteristic_bounds(), filter_infos()],
                         ids=["AnglesObservation", "PosteriorSummary", "GaussianMixture", "CharacteristicBounds",
                              "FilterInfo"])
def test_round_trip_through_the_carrier_and_cdr_bytes(strategy):
    from rclpy.serialization import deserialize_message, serialize_message

    @_fuzz(60)
    @given(strategy)
    def run(obj):
        carrier = encode(obj)
        back = decode(deserialize_message(serialize_message(carrier), type(carrier)))
        # stamps go through integer ns: exact to 1 ns (and exact for floats of the form k/1e9)
        assert abs(back.stamp - obj.stamp) <= 1e-9 * max(1.0, obj.stamp) or back.stamp == obj.stamp
        object.__setattr__(back, "stamp", obj.stamp)
        _same(obj, back)
        _count(f"round trip {type(obj).__name__}", "exact")

    run()


# ------------------------------------------------------------------------------ 2. decoders
DIAG_MUTATIONS = st.one_of(
    st.tuples(st.just("drop"), st.integers(0, 20)),
    st.tuples(st.just("dup"), st.integers(0, 20)),
    st.tuples(st.just("set"), st.integers(0, 20), value_text),
    st.tuples(st.just("rename"), st.integers(0, 20), key_text),
    st.tuples(st.just("add"), key_text, value_text),
    st.tuples(st.just("schema"), st.one_of(st.sampled_from(["0", "2", " 1", "1 ", "01", "1.0", "", "one"]), value_text)),
    st.tuples(st.just("name"), st.one_of(st.sampled_from(["hpgm/AnglesObservation", "hpgm/PosteriorSummary",
                                                          "hpgm/FilterInfo", "hpgm/CharacteristicBounds/range",
                                                          "hpgm/CharacteristicBounds/", "hpgm/", ""]), st.text(max_size=30))),
    st.tuples(st.just("hardware_id"), st.text(max_size=30)),
    st.tuples(st.just("frame_id"), st.text(max_size=30)),
    st.tuples(st.just("copy_status"), st.integers(0, 5)),
    st.tuples(st.just("drop_status"), st.integers(0, 5)),
    st.tuples(st.just("stamp"), st.integers(0, 2**31 - 1), st.integers(0, 999_999_999)),
)


def _mutate_diag(msg, ops):
    """Apply mutation ops to a DiagnosticArray carrier in place (statuses/key-values)."""
    import copy

    from diagnostic_msgs.msg import KeyValue

    for op in ops:
        statuses = list(msg.status)
        kind = op[0]
        if kind in ("copy_status", "drop_status"):
            if statuses:
                i = op[1] % len(statuses)
                if kind == "copy_status":
                    statuses.append(copy.deepcopy(statuses[i]))
                else:
                    del statuses[i]
                msg.status = statuses
            continue
        if kind == "frame_id":
            msg.header.frame_id = op[1]
            continue
        if kind == "stamp":
            msg.header.stamp.sec, msg.header.stamp.nanosec = op[1], op[2]
            continue
        if not statuses:
            continue
        s = statuses[0]
        values = list(s.values)
        if kind == "name":
            s.name = op[1]
        elif kind == "hardware_id":
            s.hardware_id = op[1]
        elif kind == "add":
            values.append(KeyValue(key=op[1], value=op[2]))
        elif kind == "schema":
            values = [KeyValue(key=kv.key, value=op[1] if kv.key == "schema_version" else kv.value) for kv in values]
        elif values:
            i = op[1] % len(values)
            if kind == "drop":
                del values[i]
            elif kind == "dup":
                values.append(KeyValue(key=values[i].key, value=values[i].value))
            elif kind == "set":
                values[i] = KeyValue(key=values[i].key, value=op[2])
            elif kind == "rename":
                values[i] = KeyValue(key=op[2], value=values[i].value)
        s.values = values
    return msg


def _check_decoded_observation(ob) -> None:
    assert isinstance(ob, AnglesObservation)
    vals = [ob.stamp, ob.az_rad, ob.el_rad, ob.sigma_az_rad, ob.sigma_el_rad, ob.site_lat_deg, ob.site_lon_deg,
            ob.site_height_m]
    assert all(math.isfinite(v) for v in vals)
    assert 0 <= ob.az_rad <= 2 * math.pi and abs(ob.el_rad) <= math.pi / 2 and 0 < ob.sigma_az_rad <= math.pi


diag_carriers = st.one_of(
    st.builds(encode, angles_observations()),
    st.builds(encode, characteristic_bounds()),
    st.builds(encode, filter_infos()),
    st.builds(encode, posterior_summaries()),
)


@_fuzz(400)
@given(diag_carriers, st.lists(DIAG_MUTATIONS, max_size=5))
def test_diagnostic_array_decoders_refuse_malformed_carriers(carrier, ops):
    msg = _mutate_diag(carrier, ops)
    for name, decoder in DECODERS.items():
        out = _decode_or_refuse(f"{name} on mutated DiagnosticArray", decoder, msg)
        if isinstance(out, AnglesObservation):
            _check_decoded_observation(out)


@st.composite
def random_diagnostic_arrays(draw):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    statuses = []
    for _ in range(draw(st.integers(0, 3))):
        kvs = [KeyValue(key=draw(key_text), value=draw(value_text)) for _ in range(draw(st.integers(0, 12)))]
        statuses.append(DiagnosticStatus(level=bytes([draw(st.integers(0, 255))]), name=draw(st.one_of(
            st.sampled_from(["hpgm/AnglesObservation", "hpgm/PosteriorSummary", "hpgm/FilterInfo",
                             "hpgm/CharacteristicBounds/range", "hpgm/CharacteristicBounds/jacobi"]),
            st.text(max_size=30))), message=draw(st.text(max_size=20)), hardware_id=draw(st.text(max_size=10)),
            values=kvs))
    msg = DiagnosticArray(status=statuses)
    msg.header.stamp.sec = draw(st.integers(0, 2**31 - 1))
    msg.header.stamp.nanosec = draw(st.integers(0, 999_999_999))
    msg.header.frame_id = draw(st.text(max_size=10))
    return msg


@_fuzz(300)
@given(random_diagnostic_arrays())
def test_decoders_refuse_random_diagnostic_arrays(msg):
    for name, decoder in DECODERS.items():
        _decode_or_refuse(f"{name} on random DiagnosticArray", decoder, msg)


_F64 = st.one_of(st.floats(width=64), st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, 0.0]))
PC_MUTATIONS = st.one_of(
    st.tuples(st.just("weight"), st.integers(0, 10), _F64),
    st.tuples(st.just("mean"), st.integers(0, 10), st.integers(0, 5), _F64),
    st.tuples(st.just("cov"), st.integers(0, 10), st.integers(0, 20), _F64),
    st.tuples(st.just("byte"), st.integers(0, 10**6), st.integers(0, 255)),
    st.tuples(st.just("truncate"), st.integers(0, 10**6)),
    st.tuples(st.just("append"), st.binary(max_size=300)),
    st.tuples(st.just("field_datatype"), st.integers(0, 20), st.integers(0, 12)),
    st.tuples(st.just("field_count"), st.integers(0, 20), st.integers(0, 40)),
    st.tuples(st.just("field_offset"), st.integers(0, 20), st.integers(0, 400)),
    st.tuples(st.just("field_name"), st.integers(0, 20), st.one_of(key_text, st.sampled_from(["x", "cov", "weight"]))),
    st.tuples(st.just("drop_field"), st.integers(0, 20)),
    st.tuples(st.just("dup_field"), st.integers(0, 20)),
    st.tuples(st.just("dims"), st.integers(0, 4), st.integers(0, 12), st.integers(0, 600), st.integers(0, 3000)),
    st.tuples(st.just("bigendian"), st.booleans()),
    st.tuples(st.just("schema"), st.integers(0, 10), st.integers(0, 255)),
)


def _mutate_cloud(msg, ops):
    import copy

    from sensor_msgs.msg import PointField

    data = bytearray(bytes(msg.data))
    fields = [copy.deepcopy(f) for f in msg.fields]
    k = int(msg.width)
    step = int(msg.point_step)
    off = {f.name: int(f.offset) for f in fields}

    def put(row, offset, value):
        pos = (row % max(k, 1)) * step + offset
        if 0 <= pos and pos + 8 <= len(data):
            data[pos:pos + 8] = np.float64(value).tobytes()

    for op in ops:
        kind = op[0]
        if kind == "weight":
            put(op[1], off.get("weight", 0), op[2])
        elif kind == "mean":
            put(op[1], off.get(("x", "y", "z", "vx", "vy", "vz")[op[2]], 8), op[3])
        elif kind == "cov":
            put(op[1], off.get("cov", 56) + 8 * op[2], op[3])
        elif kind == "schema":
            pos = (op[1] % max(k, 1)) * step + off.get("schema_version", 224)
            if pos < len(data):
                data[pos] = op[2]
        elif kind == "byte" and data:
            data[op[1] % len(data)] = op[2]
        elif kind == "truncate":
            del data[op[1] % (len(data) + 1):]
        elif kind == "append":
            data += op[1]
        elif kind.startswith("field_") and fields:
            f = fields[op[1] % len(fields)]
            setattr(f, {"field_datatype": "datatype", "field_count": "count", "field_offset": "offset",
                        "field_name": "name"}[kind], op[2])
        elif kind == "drop_field" and fields:
            del fields[op[1] % len(fields)]
        elif kind == "dup_field" and fields:
            f = fields[op[1] % len(fields)]
            fields.append(PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count))
        elif kind == "dims":
            msg.height, msg.width, msg.point_step, msg.row_step = op[1], op[2], op[3], op[4]
        elif kind == "bigendian":
            msg.is_bigendian = op[1]
    msg.fields = fields
    msg.data = bytes(data)
    return msg


@_fuzz(400)
@given(mixtures(), st.lists(PC_MUTATIONS, max_size=4))
def test_mixture_decoder_refuses_malformed_point_clouds(mix, ops):
    msg = _mutate_cloud(encode_mixture(mix), ops)
    out = _decode_or_refuse("decode_mixture on mutated PointCloud2", decode_mixture, msg)
    if out is not None:
        assert np.isfinite(out.weights).all() and abs(out.weights.sum() - 1) < 1e-6
        assert np.isfinite(out.means).all() and np.isfinite(out.covs).all()
    _decode_or_refuse("decode on mutated PointCloud2", decode, msg)


@st.composite
def random_point_clouds(draw):
    from sensor_msgs.msg import PointCloud2, PointField

    names = ["weight", "x", "y", "z", "vx", "vy", "vz", "cov", "schema_version"]
    fields = [PointField(name=draw(st.one_of(st.sampled_from(names), st.text(max_size=8))),
                         offset=draw(st.integers(0, 300)), datatype=draw(st.integers(0, 10)),
                         count=draw(st.integers(0, 30))) for _ in range(draw(st.integers(0, 12)))]
    msg = PointCloud2(height=draw(st.integers(0, 3)), width=draw(st.integers(0, 5)), fields=fields,
                      is_bigendian=draw(st.booleans()), point_step=draw(st.integers(0, 300)),
                      row_step=draw(st.integers(0, 1500)), is_dense=draw(st.booleans()))
    msg.data = draw(st.binary(max_size=1500))
    return msg


@_fuzz(300)
@given(random_point_clouds())
def test_mixture_decoder_refuses_random_point_clouds(msg):
    _decode_or_refuse("decode_mixture on random PointCloud2", decode_mixture, msg)


ODOM_FIELDS = ["px", "py", "pz", "vx", "vy", "vz", "qx", "qy", "qz", "qw"]


@st.composite
def odometries(draw):
    from hpgm_ros.nodes.common import encode_truth_odometry

    x = np.array(draw(st.lists(st.floats(-1e9, 1e9), min_size=6, max_size=6)))
    msg = encode_truth_odometry(draw(st.floats(0.0, 2.0**31 - 1.0)), x)
    for _ in range(draw(st.integers(0, 4))):
        what = draw(st.sampled_from(["field", "pose_cov", "twist_cov", "frame_id"]))
        value = draw(_F64)
        if what == "field":
            name = draw(st.sampled_from(ODOM_FIELDS))
            obj = {"p": msg.pose.pose.position, "v": msg.twist.twist.linear, "q": msg.pose.pose.orientation}[name[0]]
            setattr(obj, name[1], value)
        elif what == "frame_id":
            msg.header.frame_id = draw(st.sampled_from(["eci", "ECI", "", "map"]))
        else:
            cov = np.array((msg.pose if what == "pose_cov" else msg.twist).covariance, dtype=float)
            i = draw(st.integers(0, 35))
            cov[i] = value
            if draw(st.booleans()):  # keep it symmetric
                cov[(i % 6) * 6 + i // 6] = value
            (msg.pose if what == "pose_cov" else msg.twist).covariance = cov
    return msg


@_fuzz(400)
@given(odometries())
def test_odometry_decoders_refuse_nan_inf_and_asymmetric_covariances(msg):
    from hpgm_ros.nodes.common import decode_truth_odometry

    out = _decode_or_refuse("decode_posterior_odometry on Odometry", decode_posterior_odometry, msg)
    if out is not None:
        _, _, mean, cov = out
        assert np.isfinite(mean).all() and np.isfinite(cov).all()
        assert np.linalg.eigvalsh(cov[:3, :3]).min() >= -1e-6 * max(1.0, np.abs(cov[:3, :3]).max())
    _decode_or_refuse("decode_truth_odometry on Odometry", decode_truth_odometry, msg)


def _wrong_carriers():
    from diagnostic_msgs.msg import DiagnosticArray, KeyValue
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    return [None, 0, 1.5, "hpgm/AnglesObservation", b"\x00\x01", [], {}, object(), Header(), KeyValue(),
            DiagnosticArray(), PointCloud2(), Odometry()]


@pytest.mark.parametrize("name", sorted(DECODERS))
def test_decoders_refuse_wrong_carrier_types(name):
    """Not a message, or a carrier of another type (defaults, all fields empty): MessageError only."""
    for obj in _wrong_carriers():
        if name == "decode_posterior_odometry" and type(obj).__name__ == "Odometry":
            continue  # a default Odometry (identity orientation, zeros) is a valid one
        _decode_or_refuse(f"{name} on wrong carrier types", DECODERS[name], obj)
    assert TALLY[f"{name} on wrong carrier types"].get("decoded", 0) == 0


# ------------------------------------------------------------------------------ 3. callbacks
@pytest.fixture(scope="module")
def tracker_with_estimate(ros_context):
    """A tracker (fuse range) that has made 3 updates from NRHO observations; not spun."""
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.telescope_sim import TelescopeSimNode
    from hpgm_ros.nodes.tracker import TrackerNode
    from hpgm_ros.scenarios.paper import build_scenario

    sc = build_scenario("nrho", seed=1)
    tracker = TrackerNode(node_name="fuzz_tracker", namespace="/fuzz", context=ros_context, parameter_overrides=[
        Parameter("filter.n_particles", value=300), Parameter("filter.n_components",
                                                              value=2), Parameter("filter.pgm2.mcmc.n_chains", value=50),
        Parameter("metrics_samples", value=100), Parameter("truth_wait_s", value=0.0), Parameter("filter.fuse", value=["range"])])
    sim = TelescopeSimNode(node_name="fuzz_sim_helper", namespace="/fuzz_helper", context=ros_context,
                           parameter_overrides=[Parameter("max_observations", value=4), Parameter("min_subscribers", value=0)])
    try:
        # the estimate is at the 3rd observation; fuzzed epochs stay before the 2nd
        for ob in sim.observations[:3]:
            tracker._on_observation(encode_angles_observation(sim.to_message(ob)))
        deadline = time.monotonic() + 60
        while not (len(tracker.history) == 3 and tracker.idle) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(tracker.history) == 3 and tracker.n_rejected == 0
        yield dict(tracker=tracker, sim=sim, scenario=sc, t_max=sim.stamp_of(sim.observations[1].t_s))
    finally:
        sim.destroy_node()
        tracker.destroy_node()


def _snapshot(tr):
    st_ = tr.state
    with tr._lock:
        return dict(state=st_, t_s=st_.t_s, n=st_.n_updates, means=st_.mixture.means.copy(),
                    weights=st_.mixture.weights.copy(), particles=st_.particles.copy(), history=len(tr.history),
                    last=tr.history[-1], queue=tr.queue_depth, bounds=tr.bounds, truth=dict(tr._truth),
                    rejected=tr.n_rejected, received=tr.n_received, failed=tr.n_failed,
                    duplicates=getattr(tr, "n_duplicates", 0))


def _assert_estimate_unchanged(tr, snap) -> None:
    st_ = tr.state
    assert st_ is snap["state"] and st_.t_s == snap["t_s"] and st_.n_updates == snap["n"]
    np.testing.assert_array_equal(st_.mixture.means, snap["means"])
    np.testing.assert_array_equal(st_.mixture.weights, snap["weights"])
    np.testing.assert_array_equal(st_.particles, snap["particles"])
    assert len(tr.history) == snap["history"] and tr.history[-1] is snap["last"]


def _wait_idle(tr, timeout=10.0) -> None:
    deadline = time.monotonic() + timeout
    while not tr.idle and time.monotonic() < deadline:
        time.sleep(0.001)
    assert tr.idle


def test_observation_callback_never_raises_nor_changes_the_estimate(tracker_with_estimate):
    tr, sim = tracker_with_estimate["tracker"], tracker_with_estimate["sim"]
    t_max = tracker_with_estimate["t_max"]
    site = sim.site

    @st.composite
    def stale_observations(draw):
        """Valid for the tracker's site half the time, epochs older than the estimate."""
        ob = draw(angles_observations(stamp=st.floats(0.0, t_max)))
        if draw(st.booleans()):
            ob = AnglesObservation(stamp=ob.stamp, frame_id=ob.frame_id, sensor_id=ob.sensor_id, az_rad=ob.az_rad,
                                   el_rad=ob.el_rad, sigma_az_rad=ob.sigma_az_rad, sigma_el_rad=ob.sigma_el_rad,
                                   site_lat_deg=site.lat_deg, site_lon_deg=site.lon_deg, site_height_m=site.h_m)
        return encode_angles_observation(ob)

    stamp_ops = st.tuples(st.just("stamp"), st.integers(0, int(t_max) - 1), st.integers(0, 999_999_999))
    ops = st.one_of(DIAG_MUTATIONS.filter(lambda op: op[0] != "stamp"), stamp_ops)
    snap0 = _snapshot(tr)

    @_fuzz(250)
    @given(st.one_of(stale_observations(), random_diagnostic_arrays().map(
        lambda m: _set_stamp_before(m, t_max))), st.lists(ops, max_size=4))
    def run(carrier, mutations):
        msg = _mutate_diag(carrier, mutations)
        before = _snapshot(tr)
        try:
            ob = decode_angles_observation(msg)
        except MessageError:
            ob = None
        tr._on_observation(msg)  # must not raise
        _wait_idle(tr)
        after = _snapshot(tr)
        assert after["received"] == before["received"] + 1
        # refused at decode, at the site check or as stale, or ignored as a duplicate of an earlier case
        refused = after["rejected"] - before["rejected"]
        duplicate = after["duplicates"] - before["duplicates"]
        assert (refused, duplicate) in ((1, 0), (0, 1))
        assert after["queue"] == 0 and after["failed"] == before["failed"]
        _count("tracker._on_observation", "refused (decode)" if ob is None else
               ("duplicate" if duplicate else "refused (site or stale epoch)"))
        _assert_estimate_unchanged(tr, snap0)

    run()


def _set_stamp_before(msg, t_max):
    sec = int(msg.header.stamp.sec) % max(1, int(t_max) - 1)
    msg.header.stamp.sec = sec
    return msg


def test_bounds_callback_never_raises_nor_changes_the_estimate(tracker_with_estimate):
    tr = tracker_with_estimate["tracker"]
    snap0 = _snapshot(tr)

    @_fuzz(250)
    @given(st.one_of(st.builds(encode_characteristic_bounds, characteristic_bounds()), random_diagnostic_arrays(),
                     st.builds(encode, angles_observations())), st.lists(DIAG_MUTATIONS, max_size=4))
    def run(carrier, mutations):
        msg = _mutate_diag(carrier, mutations)
        before = tr.bounds
        try:
            cb = decode_characteristic_bounds(msg)
            from hpgm_ros.nodes.characteristics import from_message

            from_message(cb)
            ok = True
        except (MessageError, ValueError):
            ok = False
        tr._on_bounds(msg)  # must not raise
        if not ok:
            assert tr.bounds is before  # refused: nothing changes
        _count("tracker._on_bounds", "stored" if tr.bounds is not before else ("refused" if not ok else "ignored"))
        _assert_estimate_unchanged(tr, snap0)

    run()
    assert tr.fused_at is None  # fused only inside an update, and no update ran


def test_truth_callback_never_raises_nor_changes_the_estimate(tracker_with_estimate):
    from hpgm_ros.nodes.common import decode_truth_odometry

    tr = tracker_with_estimate["tracker"]
    snap0 = _snapshot(tr)

    @_fuzz(250)
    @given(odometries())
    def run(msg):
        with tr._lock:
            before = dict(tr._truth)
        try:
            decode_truth_odometry(msg)
            ok = True
        except MessageError:
            ok = False
        tr._on_truth(msg)  # must not raise
        with tr._lock:
            after = dict(tr._truth)
        if not ok:
            assert after.keys() == before.keys() and all(after[k] is before[k] for k in before)
        _count("tracker._on_truth", "stored" if ok else "refused")
        _assert_estimate_unchanged(tr, snap0)

    run()
