"""Codecs of hpgm_ros.msg: round trips (in memory and through CDR bytes), every validation error,
the int32 (2038) time limit. No rclpy.init anywhere: message classes and rclpy.serialization
work without a context."""
from __future__ import annotations

import dataclasses
import math
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

from hpgm_ros import msg as hm
from hpgm_ros.msg import samples
from hpgm_ros.msg.types import cov_upper

serialization = pytest.importorskip("rclpy.serialization")
from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, KeyValue  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
KINDS = ("AnglesObservation", "PosteriorSummary", "GaussianMixture", "CharacteristicBounds", "FilterInfo")
ENCODE = {
    "AnglesObservation": (hm.encode_angles_observation, hm.decode_angles_observation),
    "PosteriorSummary": (hm.encode_posterior_summary, hm.decode_posterior_summary),
    "GaussianMixture": (hm.encode_mixture, hm.decode_mixture),
    "CharacteristicBounds": (hm.encode_characteristic_bounds, hm.decode_characteristic_bounds),
    "FilterInfo": (hm.encode_filter_info, hm.decode_filter_info),
}


def sample(kind: str, seed: int = 0, **kw):
    return samples.random_message(kind, np.random.default_rng(seed), **kw)


def kwargs_of(obj) -> dict:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}


def assert_same(a, b) -> None:
    """Field-by-field equality, exact, NaN == NaN, recursing into bounds."""
    assert type(a) is type(b)
    for name in kwargs_of(a):
        x, y = getattr(a, name), getattr(b, name)
        if name == "bounds":
            assert len(x) == len(y)
            for bx, by in zip(x, y, strict=True):
                assert_same(bx, by)
        elif isinstance(x, np.ndarray):
            assert x.shape == y.shape and x.dtype == y.dtype == np.float64, name
            np.testing.assert_array_equal(x, y, err_msg=name)
        elif isinstance(x, float) and math.isnan(x):
            assert isinstance(y, float) and math.isnan(y), name
        else:
            assert x == y and type(x) is type(y), (name, x, y)


def cdr_round_trip(carrier):
    data = serialization.serialize_message(carrier)
    assert isinstance(data, bytes) and len(data) > 0
    return serialization.deserialize_message(data, type(carrier))


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_round_trip_in_memory_and_through_bytes(kind, seed):
    obj = sample(kind, seed)
    enc, dec = ENCODE[kind]
    carrier = enc(obj)
    assert isinstance(carrier, hm.carrier_type(kind))
    assert_same(dec(carrier), obj)
    assert_same(dec(cdr_round_trip(carrier)), obj)
    assert_same(hm.decode(carrier), obj)  # generic dispatch
    assert_same(hm.decode(hm.encode(obj)), obj)


def test_carrier_type_accepts_class_and_name():
    assert hm.carrier_type(hm.MixtureMsg) is PointCloud2
    assert hm.carrier_type("FilterInfo") is DiagnosticArray
    with pytest.raises(KeyError, match="no carrier"):
        hm.carrier_type("Nope")


def test_diagnostic_layout_is_what_echo_shows():
    obs = sample("AnglesObservation")
    msg = hm.encode_angles_observation(obs)
    assert msg.header.frame_id == obs.frame_id
    (status,) = msg.status
    assert status.name == "hpgm/AnglesObservation" and status.hardware_id == obs.sensor_id
    assert status.level == b"\x00"
    keys = [kv.key for kv in status.values]
    assert keys == ["schema_version", "az_rad", "el_rad", "sigma_az_rad", "sigma_el_rad",
                    "site_lat_deg", "site_lon_deg", "site_height_m", "angles"]
    assert status.values[0].value == "2"
    # repr text reads back to the identical float64
    assert float(status.values[1].value) == obs.az_rad
    assert "deg" in status.message and "arcsec" in status.message


def test_angles_observation_says_its_pair_and_old_carriers_still_decode():
    obs = dataclasses.replace(sample("AnglesObservation"), angles="radec")
    msg = hm.encode_angles_observation(obs)
    back = hm.decode_angles_observation(msg)
    assert back.angles == "radec" and back.az_rad == obs.az_rad and "ra " in msg.status[0].message
    # a version-1 carrier (as published before schema version 2): no 'angles' key -> "azel"
    (status,) = msg.status
    status.values = [kv for kv in status.values if kv.key != "angles"]
    status.values[0].value = "1"
    old = hm.decode_angles_observation(msg)
    assert old.angles == "azel" and old.el_rad == obs.el_rad
    # version 1 with a version-2 key, or an unknown version, is refused
    from diagnostic_msgs.msg import KeyValue
    status.values.append(KeyValue(key="angles", value="radec"))
    with pytest.raises(hm.MessageError, match="version-2 key"):
        hm.decode_angles_observation(msg)
    status.values[0].value = "3"
    with pytest.raises(hm.MessageError, match="unknown schema version"):
        hm.decode_angles_observation(msg)
    with pytest.raises(hm.MessageError, match="angle pair"):
        dataclasses.replace(obs, angles="altaz")


def test_posterior_covariance_travels_with_cross_terms():
    post = sample("PosteriorSummary", 5)
    assert np.abs(post.covariance[:3, 3:]).max() > 0  # the sample has position-velocity correlation
    values = {kv.key: kv.value for kv in hm.encode_posterior_summary(post).status[0].values}
    assert len(values["covariance"].strip("[]").split(",")) == 36
    assert values["stage"] == post.stage and values["enu_frame_id"] == post.enu_frame_id


def test_mixture_layout():
    mix = sample("GaussianMixture", 3)
    msg = hm.encode_mixture(mix)
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, mix.n_components, 232, 232 * mix.n_components)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ("weight", 0, 8, 1), ("x", 8, 8, 1), ("y", 16, 8, 1), ("z", 24, 8, 1), ("vx", 32, 8, 1),
        ("vy", 40, 8, 1), ("vz", 48, 8, 1), ("cov", 56, 8, 21), ("schema_version", 224, 2, 1)]
    # row 0 read by hand: weight, then x..vz, then the upper triangle
    row = np.frombuffer(bytes(msg.data)[:224], dtype="<f8")
    assert row[0] == mix.weights[0]
    np.testing.assert_array_equal(row[1:7], mix.means[0])
    np.testing.assert_array_equal(row[7:], cov_upper(mix.covs[0]))
    assert bytes(msg.data)[224] == 1


def test_mixture_decodes_big_endian_and_repacked_offsets():
    mix = sample("GaussianMixture", 4)
    msg = hm.encode_mixture(mix)
    k = mix.n_components
    rows = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(k, 232)
    # Swap each float64 to big-endian, keep the u1 schema byte.
    floats = rows[:, :224].copy().view("<f8").astype(">f8").view(np.uint8)
    msg.data = np.concatenate([floats, rows[:, 224:]], axis=1).tobytes()
    msg.is_bigendian = True
    assert_same(hm.decode_mixture(msg), mix)
    # Repack: schema byte first, floats after (point_step 240).
    msg = hm.encode_mixture(mix)
    packed = np.zeros((k, 240), dtype=np.uint8)
    packed[:, 0] = 1
    packed[:, 8:232] = rows[:, :224]
    for f in msg.fields:
        f.offset = 0 if f.name == "schema_version" else f.offset + 8
    msg.point_step, msg.row_step, msg.data = 240, 240 * k, packed.tobytes()
    assert_same(hm.decode_mixture(msg), mix)


def test_odometry_view_maps_blocks_and_drops_cross_covariance():
    post = sample("PosteriorSummary", 7)
    odo = hm.encode_posterior_odometry(post, child_frame_id="target")
    assert odo.header.frame_id == "eci" and odo.child_frame_id == "target"
    assert odo.pose.pose.position.x == post.mean_position_km[0] * 1e3  # metres (REP 103)
    assert (odo.pose.pose.orientation.w, odo.pose.pose.orientation.x) == (1.0, 0.0)
    pose_cov = np.asarray(odo.pose.covariance).reshape(6, 6)
    twist_cov = np.asarray(odo.twist.covariance).reshape(6, 6)
    np.testing.assert_array_equal(pose_cov[:3, :3], post.covariance[:3, :3] * 1e6)
    np.testing.assert_array_equal(twist_cov[:3, :3], post.covariance[3:, 3:] * 1e6)
    assert not pose_cov[3:].any() and not pose_cov[:, 3:].any() and not twist_cov[3:].any()
    stamp, frame, mean, cov = hm.decode_posterior_odometry(cdr_round_trip(odo))
    assert stamp == post.stamp and frame == "eci"
    # km -> m -> km multiplies by 1e3 then 1e-3: at most a couple of ulps.
    np.testing.assert_allclose(mean, np.r_[post.mean_position_km, post.mean_velocity_km_s], rtol=4e-16, atol=0)
    np.testing.assert_allclose(cov[:3, :3], post.covariance[:3, :3], rtol=4e-16, atol=0)
    np.testing.assert_allclose(cov[3:, 3:], post.covariance[3:, 3:], rtol=4e-16, atol=0)
    assert not cov[:3, 3:].any()
    odo.pose.pose.orientation.z = 1.0
    with pytest.raises(hm.MessageError, match="orientation"):
        hm.decode_posterior_odometry(odo)


def test_enu_sigmas_against_rotated_covariance():
    rng = np.random.default_rng(11)
    cov, rot = samples.random_covariance(rng), samples.random_rotation(rng)
    sp, sv = hm.enu_sigmas(cov, rot)
    big = np.zeros((6, 6))
    big[:3, :3] = big[3:, 3:] = rot
    full = big @ cov @ big.T
    np.testing.assert_allclose(sp, np.sqrt(np.diag(full)[:3]), rtol=1e-13)
    np.testing.assert_allclose(sv, 1e3 * np.sqrt(np.diag(full)[3:]), rtol=1e-13)


# --------------------------------------------------------------------------- time
def test_seconds_to_time_rounds_with_carry_and_keeps_nanoseconds():
    assert (hm.seconds_to_time(0.9999999999).sec, hm.seconds_to_time(0.9999999999).nanosec) == (1, 0)
    t = hm.seconds_to_time(1e-9)
    assert (t.sec, t.nanosec) == (0, 1)
    t = hm.seconds_to_time(1714704075.25)
    assert (t.sec, t.nanosec) == (1714704075, 250000000)
    # 0.3 s is not a binary fraction: truncation would give 299999999
    assert hm.seconds_to_time(12.3).nanosec == 300000000
    rng = np.random.default_rng(3)
    for k in rng.integers(0, 2**31 * 10**9, size=200):
        f = int(k) / 1e9
        assert hm.time_to_seconds(hm.seconds_to_time(f)) == f
    for k in (0, 1, 10**9 - 1, 2**31 * 10**9 - 1, 1714704075123456789):
        assert hm.time_to_ns(hm.ns_to_time(k)) == k  # exact, unlike float64 at Unix epochs


def test_last_representable_epoch_and_2038_refusal():
    t = hm.seconds_to_time(float(2**31 - 1))
    assert (t.sec, t.nanosec) == (2**31 - 1, 0)
    t = hm.ns_to_time(2**31 * 10**9 - 1)
    assert (t.sec, t.nanosec) == (2**31 - 1, 999999999)
    for bad in (2.0**31, 2**31 - 1e-10, 4e9, -1e-3):  # 2**31 - 1e-10 rounds up to 2**31
        with pytest.raises(hm.MessageError, match="2038"):
            hm.seconds_to_time(bad)
    with pytest.raises(hm.MessageError, match="2038"):
        hm.ns_to_time(2**31 * 10**9)
    for bad in (math.nan, math.inf, "soon"):
        with pytest.raises(hm.MessageError, match="stamp"):
            hm.seconds_to_time(bad)


def test_the_serializer_would_wrap_so_decoders_refuse_negative_seconds():
    wrapped = serialization.deserialize_message(serialization.serialize_message(Time(sec=2**31)), Time)
    assert wrapped.sec == -(2**31)  # what rclpy does silently
    with pytest.raises(hm.MessageError, match="wrapped int32"):
        hm.time_to_seconds(wrapped)
    msg = hm.encode_filter_info(sample("FilterInfo"))
    msg.header.stamp = wrapped
    with pytest.raises(hm.MessageError, match="FilterInfo.stamp.*wrapped"):
        hm.decode_filter_info(msg)
    with pytest.raises(hm.MessageError, match="nanosec"):
        hm.time_to_seconds(Time(sec=1, nanosec=10**9))


@pytest.mark.parametrize("kind", KINDS)
def test_encoding_a_post_2038_stamp_is_refused(kind):
    obj = sample(kind)
    object.__setattr__(obj, "stamp", 2.5e9)  # a valid logical message (no limit there) ...
    with pytest.raises(hm.MessageError, match=r"\.stamp: epoch .*2038"):
        ENCODE[kind][0](obj)  # ... that no builtin_interfaces/Time can hold


# --------------------------------------------------------------------------- validation on decode
def set_value(msg, key: str, text: str, status: int = 0):
    for kv in msg.status[status].values:
        if kv.key == key:
            kv.value = text
            return msg
    raise KeyError(key)


def drop_key(msg, key: str, status: int = 0):
    msg.status[status].values = [kv for kv in msg.status[status].values if kv.key != key]
    return msg


def as_text(values) -> str:
    """An array as the carrier writes it: '[a, b, ...]' with repr floats."""
    return "[" + ", ".join(repr(float(v)) for v in np.ravel(values)) + "]"


def _asym_cov(post):
    c = post.covariance.copy()
    c[0, 4] *= 1.0 + 1e-6
    return c


def _nonpsd_cov(post):
    c = post.covariance.copy()
    c[0, 1] = c[1, 0] = 1.5 * math.sqrt(c[0, 0] * c[1, 1])  # correlation 1.5
    return c


OBS_CASES = [
    ("az_rad", "nan", "AnglesObservation.az_rad: is NaN"),
    ("az_rad", "inf", "AnglesObservation.az_rad: is inf"),
    ("az_rad", "-0.1", r"az_rad: .*outside \[0, 2 pi\]"),
    ("az_rad", "123.4", r"az_rad: .*degrees given"),
    ("el_rad", "1.5708", r"el_rad: 1.5708 is outside \[-pi/2, pi/2\]"),
    ("el_rad", "-1.58", r"el_rad: .*outside"),
    ("el_rad", "-inf", r"el_rad: is -inf"),
    ("sigma_az_rad", "0.0", r"sigma_az_rad: 0.0 must be in \(0, pi\]"),
    ("sigma_el_rad", "-7e-06", r"sigma_el_rad: .*must be in"),
    ("sigma_el_rad", "nan", r"sigma_el_rad: is NaN"),
    ("site_lat_deg", "91.0", r"site_lat_deg: .*outside"),
    ("site_height_m", "abc", r"AnglesObservation.site_height_m: value 'abc' is not a number"),
]


@pytest.mark.parametrize("key,text,match", OBS_CASES)
def test_observation_content_errors(key, text, match):
    msg = set_value(hm.encode_angles_observation(sample("AnglesObservation")), key, text)
    with pytest.raises(hm.MessageError, match=match):
        hm.decode_angles_observation(msg)


def _post(seed=1):
    return sample("PosteriorSummary", seed)


POST_CASES = [
    ("covariance", lambda p: as_text(_asym_cov(p)), r"PosteriorSummary.covariance: is not symmetric"),
    ("covariance", lambda p: as_text(_nonpsd_cov(p)), r"covariance: is not positive semi-definite"),
    ("covariance", lambda p: as_text(p.covariance.ravel()[:35]), r"covariance: has 35 values, expected 36"),
    ("covariance", lambda p: as_text(np.where(np.eye(6, dtype=bool), -1.0, 0.0)), r"covariance: variance \[0,0\] .* negative"),
    ("mean_position_km", lambda p: "[1.0, 2.0]", r"mean_position_km: has shape \(2,\), expected \(3,\)"),
    ("mean_velocity_km_s", lambda p: "[1.0, nan, 2.0]", r"mean_velocity_km_s: contains NaN"),
    ("mean_velocity_km_s", lambda p: "1.0, 2.0, 3.0", r"mean_velocity_km_s: value .* is not a list"),
    # the velocity sigmas in km/s instead of m/s: caught by the trace identity
    ("sigma_velocity_enu_m_s", lambda p: as_text(p.sigma_velocity_enu_m_s * 1e-3), r"sigma_velocity_enu_m_s: .*wrong units"),
    ("sigma_position_enu_km", lambda p: as_text(-p.sigma_position_enu_km), r"sigma_position_enu_km: .*negative"),
    ("stage", lambda p: "PGM-2", r"PosteriorSummary.stage: 'PGM-2' is not a lower-case identifier"),
    ("stage", lambda p: "", r"stage: is empty"),
    ("n_components", lambda p: "0", r"n_components: 0 is outside \[1,"),
    ("update_index", lambda p: "-1", r"update_index: -1 is outside"),
    ("update_index", lambda p: "1.5", r"update_index: value '1.5' is not a decimal integer"),
    ("entropy", lambda p: "nan", r"PosteriorSummary.entropy: is NaN"),
]


@pytest.mark.parametrize("key,text,match", POST_CASES)
def test_posterior_content_errors(key, text, match):
    post = _post()
    msg = set_value(hm.encode_posterior_summary(post), key, text(post))
    with pytest.raises(hm.MessageError, match=match):
        hm.decode_posterior_summary(msg)


INFO_CASES = [
    ("mcmc_acceptance", "1.5", r"FilterInfo.mcmc_acceptance: 1.5 is outside \[0, 1\]"),
    ("truth_hpd_level", "-0.1", r"truth_hpd_level: .*outside"),
    ("ess", "-1.0", r"FilterInfo.ess: -1.0 is outside"),
    ("nees", "inf", r"FilterInfo.nees: is inf"),
    ("runtime_s", "nan", r"FilterInfo.runtime_s: is NaN"),
    ("n_obs_rejected", "-2", r"n_obs_rejected: -2 is outside"),
    ("n_obs_accepted", "4294967296", r"n_obs_accepted: .* is outside"),  # uint32 in the IDL
]


@pytest.mark.parametrize("key,text,match", INFO_CASES)
def test_filter_info_content_errors(key, text, match):
    msg = set_value(hm.encode_filter_info(sample("FilterInfo")), key, text)
    with pytest.raises(hm.MessageError, match=match):
        hm.decode_filter_info(msg)


def test_filter_info_nan_means_unknown():
    info = sample("FilterInfo")
    msg = hm.encode_filter_info(info)
    for key in ("nees", "truth_hpd_level", "ess", "mcmc_acceptance"):
        set_value(msg, key, "nan")
    out = hm.decode_filter_info(msg)
    assert all(math.isnan(getattr(out, k)) for k in ("nees", "truth_hpd_level", "ess", "mcmc_acceptance"))


def _bounds_msg():
    cb = sample("CharacteristicBounds")
    msg = hm.encode_characteristic_bounds(cb)
    index = {s.name.rsplit("/", 1)[1]: i for i, s in enumerate(msg.status)}
    return msg, index


def test_bounds_content_errors():
    msg, idx = _bounds_msg()
    set_value(msg, "lower", "[2.0]", idx["range"])
    set_value(msg, "upper", "[1.0]", idx["range"])
    with pytest.raises(hm.MessageError, match=r"CharacteristicBound\[range\].lower: lower\[0\] = 2.0 > upper\[0\] = 1.0"):
        hm.decode_characteristic_bounds(msg)

    msg, idx = _bounds_msg()
    set_value(msg, "unit", "m", idx["range"])
    with pytest.raises(hm.MessageError, match=r"\[range\].unit: 'm' is not the unit of range \('km'\)"):
        hm.decode_characteristic_bounds(msg)

    msg, idx = _bounds_msg()
    set_value(msg, "unit", "deg/s", idx["rates"])
    with pytest.raises(hm.MessageError, match=r"\[rates\].unit"):
        hm.decode_characteristic_bounds(msg)

    msg, idx = _bounds_msg()
    set_value(msg, "quantity", "speed", idx["range"])
    msg.status[idx["range"]].name = "hpgm/CharacteristicBounds/speed"
    with pytest.raises(hm.MessageError,
                       match=r"CharacteristicBound.quantity: 'speed' is not one of range, rates, energy, jacobi"):
        hm.decode_characteristic_bounds(msg)

    msg, idx = _bounds_msg()
    set_value(msg, "lower", "[0.1]", idx["rates"])
    with pytest.raises(hm.MessageError, match=r"\[rates\].lower: has shape \(1,\), expected \(2,\)"):
        hm.decode_characteristic_bounds(msg)

    msg, idx = _bounds_msg()
    set_value(msg, "upper", "[nan]", idx["jacobi"])
    with pytest.raises(hm.MessageError, match=r"\[jacobi\].upper: contains NaN"):
        hm.decode_characteristic_bounds(msg)

    msg, idx = _bounds_msg()
    msg.status[idx["energy"]].name = "hpgm/CharacteristicBounds/jacobi"
    with pytest.raises(hm.MessageError, match="carries quantity 'energy'"):
        hm.decode_characteristic_bounds(msg)

    msg, idx = _bounds_msg()
    set_value(msg, "quantity", "range", idx["jacobi"])
    msg.status[idx["jacobi"]].name = "hpgm/CharacteristicBounds/range"
    set_value(msg, "unit", "km", idx["jacobi"])
    set_value(msg, "frame", "x", idx["jacobi"])
    with pytest.raises(hm.MessageError, match="quantity 'range' appears twice"):
        hm.decode_characteristic_bounds(msg)

    msg, _ = _bounds_msg()
    msg.status = []
    with pytest.raises(hm.MessageError, match="no status"):
        hm.decode_characteristic_bounds(msg)


def test_mixture_content_errors():
    mix = sample("GaussianMixture", 2, n_components=3)

    def tampered(edit):
        msg = hm.encode_mixture(mix)
        rows = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(mix.n_components, 232).copy()
        f = rows[:, :224].view("<f8")
        edit(f, rows)
        msg.data = rows.tobytes()
        return msg

    def weights_off(f, rows):
        f[:, 0] *= 1.0 + 1e-6

    def negative_weight(f, rows):
        f[0, 0], f[1, 0] = -f[0, 0], f[1, 0] + 2 * f[0, 0]

    def nan_mean(f, rows):
        f[0, 3] = np.nan

    def non_psd(f, rows):
        f[1, 8] = 3.0 * math.sqrt(f[1, 7] * f[1, 13])  # (0,1) term: correlation 3

    def schema_two(f, rows):
        rows[:, 224] = 2

    for edit, match in ((weights_off, r"MixtureMsg.weights: sum to .* not 1"),
                        (negative_weight, r"MixtureMsg.weights: weight \[0\] = .* is negative"),
                        (nan_mean, r"MixtureMsg.means: contains NaN at index \(0, 2\)"),
                        (non_psd, r"MixtureMsg.covs\[1\]: is not positive semi-definite"),
                        (schema_two, r"unknown schema version\(s\) \[2\]")):
        with pytest.raises(hm.MessageError, match=match):
            hm.decode_mixture(tampered(edit))
    # 1e-9 relative is the documented tolerance: a 1e-12 slip still decodes
    ok = tampered(lambda f, rows: f.__setitem__((0, 0), f[0, 0] + 1e-12))
    assert hm.decode_mixture(ok).n_components == mix.n_components


def test_mixture_constructor_checks_symmetry_and_sizes():
    mix = sample("GaussianMixture", 2, n_components=3)
    covs = mix.covs.copy()
    covs[1, 2, 5] *= 1.001
    with pytest.raises(hm.MessageError, match=r"MixtureMsg.covs\[1\]: is not symmetric"):
        hm.MixtureMsg(mix.stamp, "eci", mix.weights, mix.means, covs)
    with pytest.raises(hm.MessageError, match=r"MixtureMsg.means: has shape .* expected \(\d+, 6\)"):
        hm.MixtureMsg(mix.stamp, "eci", mix.weights, mix.means[:, :5], mix.covs)
    with pytest.raises(hm.MessageError, match=r"MixtureMsg.covs: has shape"):
        hm.MixtureMsg(mix.stamp, "eci", mix.weights, mix.means, mix.covs[:-1])
    with pytest.raises(hm.MessageError, match=r"MixtureMsg.weights: is empty"):
        hm.MixtureMsg(mix.stamp, "eci", [], np.zeros((0, 6)), np.zeros((0, 6, 6)))
    with pytest.raises(hm.MessageError, match=r"MixtureMsg.frame_id: is empty"):
        hm.MixtureMsg(mix.stamp, "", mix.weights, mix.means, mix.covs)


def test_mixture_layout_errors():
    mix = sample("GaussianMixture", 2, n_components=3)

    def check(edit, match):
        msg = hm.encode_mixture(mix)
        edit(msg)
        with pytest.raises(hm.MessageError, match=match):
            hm.decode_mixture(msg)

    check(lambda m: setattr(m.fields[1], "name", "px"), r"fields do not follow the layout \(missing \['x'\], unknown \['px'\]\)")
    check(lambda m: setattr(m, "fields", m.fields[:-1]), "no 'schema_version' field")
    check(lambda m: setattr(m.fields[7], "count", 36), r"field 'cov' has datatype 8 x 36, expected 8 x 21")
    check(lambda m: setattr(m.fields[0], "datatype", 7), r"field 'weight' has datatype 7")
    check(lambda m: setattr(m, "row_step", m.row_step + 1), "sizes disagree")
    check(lambda m: setattr(m, "data", bytes(m.data)[:-1]), "sizes disagree")
    check(lambda m: (setattr(m, "height", 2), setattr(m, "width", 1)), "height 1 x width K")
    check(lambda m: setattr(m.fields[7], "offset", 220), "ends past point_step")
    check(lambda m: setattr(m.fields[2], "offset", 4), "overlap")


@pytest.mark.parametrize("kind", ["AnglesObservation", "PosteriorSummary", "FilterInfo"])
def test_diagnostic_layout_errors(kind):
    enc, dec = ENCODE[kind]
    obj = sample(kind)
    first_key = [kv.key for kv in enc(obj).status[0].values][1]  # [0] is schema_version

    def check(edit, match):
        msg = enc(obj)
        edit(msg)
        with pytest.raises(hm.MessageError, match=match):
            dec(msg)

    decodes = "versions 1, 2" if kind == "AnglesObservation" else "version 1"
    check(lambda m: set_value(m, "schema_version", "99"),
          rf"{kind}: unknown schema version '99' \(this hpgm_ros decodes {decodes}\)")
    check(lambda m: drop_key(m, "schema_version"), "has no 'schema_version' key")
    check(lambda m: drop_key(m, first_key), rf"lacks key\(s\) {first_key}")
    check(lambda m: m.status[0].values.append(KeyValue(key="colour", value="red")), r"unknown key\(s\) colour")
    check(lambda m: m.status[0].values.append(KeyValue(key=first_key, value="1.0")), f"key '{first_key}' appears twice")
    check(lambda m: setattr(m.status[0], "name", "hpgm/Other"), f"expected exactly one DiagnosticStatus named 'hpgm/{kind}'")
    check(lambda m: m.status.append(m.status[0]), "expected exactly one")
    check(lambda m: setattr(m.header, "frame_id", ""), rf"{kind}.frame_id: is empty")


def test_wrong_carrier_types_are_refused():
    obs_msg = hm.encode_angles_observation(sample("AnglesObservation"))
    with pytest.raises(hm.MessageError, match="not a sensor_msgs/PointCloud2|no 'schema_version' field"):
        hm.decode_mixture(obs_msg)
    with pytest.raises(hm.MessageError, match="expected exactly one DiagnosticStatus named 'hpgm/PosteriorSummary'"):
        hm.decode_posterior_summary(obs_msg)
    with pytest.raises(hm.MessageError, match="not a diagnostic_msgs/DiagnosticArray"):
        hm.decode_filter_info(hm.encode_mixture(sample("GaussianMixture")))
    with pytest.raises(hm.MessageError, match="not an hpgm_ros message"):
        hm.decode(DiagnosticArray())
    with pytest.raises(hm.MessageError, match="not an hpgm_ros carrier"):
        hm.decode(Time())
    with pytest.raises(hm.MessageError, match="no carrier for"):
        hm.encode(object())


def test_constructor_errors_name_the_field():
    good = sample("AnglesObservation")
    kw = kwargs_of(good)
    for field, value, match in (("stamp", -1.0, "AnglesObservation.stamp: -1.0 is negative"),
                                ("stamp", math.nan, "AnglesObservation.stamp: is NaN"),
                                ("frame_id", 3, "AnglesObservation.frame_id: 3 is not a string"),
                                ("az_rad", "1.0", "AnglesObservation.az_rad: '1.0' is not a number"),
                                ("el_rad", True, "AnglesObservation.el_rad: True is not a number")):
        with pytest.raises(hm.MessageError, match=re.escape(match)):
            hm.AnglesObservation(**{**kw, field: value})
    assert issubclass(hm.MessageError, ValueError)
    with pytest.raises(AttributeError):
        good.az_rad = 0.0  # frozen
    post = sample("PosteriorSummary")
    with pytest.raises(ValueError):
        post.covariance[0, 0] = 1.0  # read-only arrays


def test_azimuth_edges_are_accepted():
    kw = kwargs_of(sample("AnglesObservation"))
    for az, el in ((0.0, math.pi / 2), (2 * math.pi, -math.pi / 2)):
        obs = hm.AnglesObservation(**{**kw, "az_rad": az, "el_rad": el})
        assert_same(hm.decode_angles_observation(cdr_round_trip(hm.encode_angles_observation(obs))), obs)


# --------------------------------------------------------------------------- text
def test_format_summary_of_each_message():
    objs = samples.random_messages(np.random.default_rng(9))
    texts = {kind: hm.format_summary(obj) for kind, obj in objs.items()}
    obs = objs["AnglesObservation"]
    for kind, text in texts.items():
        head = "MixtureMsg" if kind == "GaussianMixture" else kind
        version = 2 if kind == "AnglesObservation" else 1
        assert text.startswith(f"{head}:  # schema {version}\n  stamp: "), text
        assert "Z\n  frame_id: " in text  # ISO stamp comment
    assert f"{math.degrees(obs.az_rad):.7f} deg" in texts["AnglesObservation"]
    assert "arcsec" in texts["AnglesObservation"]
    assert "sigma_position_enu_km: [" in texts["PosteriorSummary"] and "correlation:" in texts["PosteriorSummary"]
    assert texts["GaussianMixture"].count("- index: ") == objs["GaussianMixture"].n_components
    assert texts["CharacteristicBounds"].count("- quantity: ") == 4 and "-inf" in texts["CharacteristicBounds"]
    assert "nees: " in texts["FilterInfo"]
    with pytest.raises(hm.MessageError, match="not an hpgm_ros logical message"):
        hm.format_summary(3.0)


# --------------------------------------------------------------------------- no ROS runtime
def test_importing_hpgm_ros_msg_loads_no_ros_and_nothing_calls_rclpy_init():
    code = ("import sys, hpgm_ros.msg; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'diagnostic_msgs', 'sensor_msgs')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
    for path in (REPO / "hpgm_ros" / "msg").glob("*.py"):
        assert not re.search(r"rclpy\.init\s*\(", path.read_text()), path
