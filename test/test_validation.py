"""Validation at the tracker node boundary, in process (rclpy Context of conftest.py).

Every refusal is counted under exactly one reason (``rejected_<reason>`` / ``bounds_rejected_<reason>``
in the "observations" status of /diagnostics), logged once, and leaves the estimate untouched.
The subscription callbacks are called directly with crafted carriers (no DDS round trip needed
for the boundary); one test reads the counters back from /diagnostics.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from hpgm_ros.astro.constants import ARCSEC_RAD  # noqa: E402
from hpgm_ros.msg import (  # noqa: E402
    AnglesObservation,
    CharacteristicBound,
    CharacteristicBounds,
    encode_angles_observation,
    encode_characteristic_bounds,
)
from hpgm_ros.nodes.validation import BOUNDS_REASONS, OBSERVATION_REASONS  # noqa: E402
from hpgm_ros.scenarios.paper import build_scenario  # noqa: E402

SITE_FRAME = "college_station_enu"


def _h_pgm_stages(history, n_pgm2: int = 2) -> bool:
    """PGM-II for the first ``n_pgm2`` updates and PGM-I after, except where hpgm-refine ran a PGM-I
    update whose angles are nonlinear across its components as PGM-II (its nonlinear share said)."""
    infos = [r.info for r in history]
    return (all(i.stage == "pgm2" for i in infos[:n_pgm2])
            and all(i.stage == "pgm1" or (i.stage == "pgm2" and (i.nonlinear_share or 0.0) > 0.01)
                    for i in infos[n_pgm2:]))


@pytest.fixture(scope="module")
def scenario():
    return build_scenario("nrho", seed=1)


def _obs(sc, k=0, **over) -> AnglesObservation:
    from hpgm_ros.nodes.common import epoch_unix_s

    o = sc.observations[k]
    kw = dict(stamp=epoch_unix_s(sc.model) + o.t_s, frame_id=SITE_FRAME, sensor_id="test", az_rad=o.az_rad,
              el_rad=o.el_rad, sigma_az_rad=o.sigma_az_rad, sigma_el_rad=o.sigma_el_rad, site_lat_deg=sc.site.lat_deg,
              site_lon_deg=sc.site.lon_deg, site_height_m=sc.site.h_m)
    kw.update(over)
    return AnglesObservation(**kw)


def _carrier(sc, k=0, values: dict | None = None, **over):
    """Carrier of observation k with logical overrides, then raw KeyValue text overrides."""
    msg = encode_angles_observation(_obs(sc, k, **over))
    for key, text in (values or {}).items():
        kv = [v for v in msg.status[0].values if v.key == key]
        if text is None:
            msg.status[0].values = [v for v in msg.status[0].values if v.key != key]
        elif kv:
            kv[0].value = text
        else:
            from diagnostic_msgs.msg import KeyValue

            msg.status[0].values.append(KeyValue(key=key, value=text))
    return msg


def _wait(pred, timeout=60.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


@pytest.fixture(scope="module")
def tracker(ros_context):
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    node = TrackerNode(node_name="tracker", namespace="/validation", context=ros_context, parameter_overrides=[
        Parameter("filter.n_particles", value=600), Parameter("truth_wait_s", value=0.0),
        Parameter("metrics_samples", value=200), Parameter("seed", value=2),
        # the sigma range is changed at run time below (read-only without this)
        Parameter("allow_runtime_reconfigure", value=True)])
    yield node
    node.destroy_node()


def _mutate_twice(sc):
    msg = _carrier(sc)
    from diagnostic_msgs.msg import KeyValue

    msg.status[0].values.append(KeyValue(key="az_rad", value="1.0"))
    return msg


def _two_statuses(sc):
    msg = _carrier(sc)
    msg.status.append(_carrier(sc, 1).status[0])
    return msg


def _renamed(sc):
    msg = _carrier(sc)
    msg.status[0].name = "hpgm/Observation"
    return msg


def _warn_level(sc):
    msg = _carrier(sc)
    msg.status[0].level = b"\x02"
    return msg


def _odometry(sc):
    from nav_msgs.msg import Odometry

    return Odometry()


#: (case, carrier builder, reason) - every case the boundary refuses
BOUNDARY_CASES = [
    ("az NaN", lambda sc: _carrier(sc, values={"az_rad": "nan"}), "nonfinite"),
    ("el NaN", lambda sc: _carrier(sc, values={"el_rad": "nan"}), "nonfinite"),
    ("az inf", lambda sc: _carrier(sc, values={"az_rad": "inf"}), "nonfinite"),
    ("el -inf", lambda sc: _carrier(sc, values={"el_rad": "-inf"}), "nonfinite"),
    ("el 97 deg", lambda sc: _carrier(sc, values={"el_rad": repr(math.radians(97.0))}), "elevation"),
    ("el -90.5 deg", lambda sc: _carrier(sc, values={"el_rad": repr(math.radians(-90.5))}), "elevation"),
    ("el given in degrees", lambda sc: _carrier(sc, values={"el_rad": "45.0"}), "elevation"),
    ("az negative", lambda sc: _carrier(sc, values={"az_rad": "-0.1"}), "azimuth"),
    ("az given in degrees", lambda sc: _carrier(sc, values={"az_rad": "123.4"}), "azimuth"),
    ("sigma zero", lambda sc: _carrier(sc, values={"sigma_az_rad": "0.0"}), "sigma"),
    ("sigma negative", lambda sc: _carrier(sc, values={"sigma_el_rad": "-7e-06"}), "sigma"),
    ("sigma NaN", lambda sc: _carrier(sc, values={"sigma_el_rad": "nan"}), "sigma"),
    ("sigma inf", lambda sc: _carrier(sc, values={"sigma_az_rad": "inf"}), "sigma"),
    ("sigma 4 rad", lambda sc: _carrier(sc, values={"sigma_az_rad": "4.0"}), "sigma"),
    ("sigma 1e-4 arcsec", lambda sc: _carrier(sc, sigma_az_rad=1e-4 * ARCSEC_RAD), "sigma"),
    ("sigma 2 deg", lambda sc: _carrier(sc, sigma_el_rad=math.radians(2.0)), "sigma"),
    ("unknown site frame", lambda sc: _carrier(sc, frame_id="paris_enu"), "frame"),
    ("empty frame_id", lambda sc: _set_frame(_carrier(sc), ""), "frame"),
    ("other site", lambda sc: _carrier(sc, site_lat_deg=48.85), "site"),
    ("site 5 m higher", lambda sc: _carrier(sc, site_height_m=sc.site.h_m + 5.0), "site"),
    ("unset stamp (1970)", lambda sc: _carrier(sc, stamp=0.0), "epoch"),
    ("stamp in 1990", lambda sc: _set_sec(_carrier(sc), 631152000), "epoch"),
    ("schema version 99", lambda sc: _carrier(sc, values={"schema_version": "99"}), "contract"),
    ("no schema version", lambda sc: _carrier(sc, values={"schema_version": None}), "contract"),
    ("missing key", lambda sc: _carrier(sc, values={"sigma_el_rad": None}), "contract"),
    ("unknown key (degrees)", lambda sc: _carrier(sc, values={"az_deg": "12.0"}), "contract"),
    ("key twice", _mutate_twice, "contract"),
    ("not a number", lambda sc: _carrier(sc, values={"az_rad": "east"}), "contract"),
    ("number with underscore", lambda sc: _carrier(sc, values={"site_height_m": "1_03.8"}), "contract"),
    ("two statuses", _two_statuses, "contract"),
    ("wrong status name", _renamed, "contract"),
    ("status level ERROR", _warn_level, "contract"),
    ("site latitude 95 deg", lambda sc: _carrier(sc, values={"site_lat_deg": "95.0"}), "contract"),
    ("nanosec out of range", lambda sc: _set_nsec(_carrier(sc), 1_500_000_000), "contract"),
    ("not a DiagnosticArray", _odometry, "contract"),
]


def _set_frame(msg, frame):
    msg.header.frame_id = frame
    return msg


def _set_sec(msg, sec):
    msg.header.stamp.sec = sec
    return msg


def _set_nsec(msg, ns):
    from builtin_interfaces.msg import Time

    msg.header.stamp = Time(sec=msg.header.stamp.sec, nanosec=0)
    object.__setattr__(msg.header.stamp, "_nanosec", ns)  # bypass the setter's range check: a raw wire value
    return msg


@pytest.mark.parametrize("case, build, reason", BOUNDARY_CASES, ids=[c[0] for c in BOUNDARY_CASES])
def test_boundary_refusals_are_counted_by_reason_and_leave_the_estimate(tracker, scenario, case, build, reason):
    assert _wait(lambda: tracker.idle)
    before, state, n_rej = dict(tracker.rejected), tracker.state, tracker.n_rejected
    tracker._on_observation(build(scenario))
    after = tracker.rejected
    assert after[reason] == before[reason] + 1, f"{case}: {tracker.last_reject}"
    assert {k: v for k, v in after.items() if k != reason} == {k: v for k, v in before.items() if k != reason}
    assert tracker.n_rejected == n_rej + 1 and tracker.last_reject.startswith(reason + ":")
    assert tracker.queue_depth == 0 and tracker.state is state


def test_site_longitude_in_either_convention_is_the_same_site(scenario):
    """Longitudes are accepted in [-180, 360] deg: -96.34 and 263.66 deg east are one meridian, so an
    observation stating the tracker's site the other way round is for this tracker (0.5 deg off is not)."""
    from hpgm_ros.nodes.common import epoch_unix_s
    from hpgm_ros.nodes.validation import check_observation

    sc = scenario
    kw = dict(site_frame=SITE_FRAME, site=sc.site, site_tolerance_deg=1e-6, sigma_min_arcsec=1e-3,
              sigma_max_arcsec=3600.0, epoch_unix_s=epoch_unix_s(sc.model), epoch_window_s=1e9)
    assert sc.site.lon_deg < 0.0
    assert check_observation(_obs(sc, site_lon_deg=sc.site.lon_deg + 360.0), **kw) is None
    assert check_observation(_obs(sc, site_lon_deg=sc.site.lon_deg + 360.5), **kw)[0] == "site"
    assert check_observation(_obs(sc, site_lon_deg=sc.site.lon_deg + 0.5), **kw)[0] == "site"


def test_an_empty_sigma_range_is_refused_at_runtime(tracker):
    from rclpy.parameter import Parameter

    assert tracker.set_parameters([Parameter("sigma_max_arcsec", value=60.0)])[0].successful
    assert tracker.params["sigma_max_arcsec"] == 60.0
    res = tracker.set_parameters([Parameter("sigma_min_arcsec", value=100.0)])
    assert not res[0].successful and "sigma_max_arcsec" in res[0].reason
    assert tracker.params["sigma_min_arcsec"] == pytest.approx(1e-3)
    assert tracker.get_parameter("sigma_min_arcsec").value == pytest.approx(1e-3)
    assert tracker.set_parameters([Parameter("sigma_max_arcsec", value=3600.0)])[0].successful


def test_every_reason_is_a_diagnostics_key(tracker):
    values = tracker._rejection_values()
    assert {f"rejected_{r}" for r in OBSERVATION_REASONS} | {f"bounds_rejected_{r}" for r in BOUNDS_REASONS} \
        | {"bounds_rejected", "duplicates"} <= set(values)


def test_ordering_duplicates_gating_custody_and_time_jump(tracker, scenario, ros_context):
    """True observations 1-3 (pgm2, pgm2, pgm1); then a duplicate, an old epoch, another object (gated,
    state identical), a true one, three other-object ones (custody lost -> PGM-II re-init), a bag loop
    (reset_on_time_jump_s). Finally the counters and the custody status are read from /diagnostics."""
    from rclpy.parameter import Parameter

    sc = scenario
    tr = tracker
    base = dict(tr.rejected)
    dup0 = tr.n_duplicates

    def delta():
        return {k: v - base[k] for k, v in tr.rejected.items() if v != base[k]}

    def feed(msg, n_hist=None):
        tr._on_observation(msg)
        assert _wait(lambda: tr.idle and (n_hist is None or len(tr.history) >= n_hist))

    for k in range(3):
        feed(_carrier(sc, k), k + 1)
    assert len(tr.history) == 3 and _h_pgm_stages(tr.history)
    assert delta() == {}
    feed(_carrier(sc, 2))                                   # the same observation again (exact copy)
    feed(_carrier(sc, 2, stamp=_obs(sc, 2).stamp + 2e-4))   # same epoch within duplicate_tolerance_s
    feed(_carrier(sc, 2, az_rad=sc.observations[2].az_rad + 1e-5))  # another detection at the fused epoch
    assert delta() == {} and tr.n_duplicates == dup0 + 3 and len(tr.history) == 3  # ignored, not rejected
    feed(_carrier(sc, 0, sigma_az_rad=2 * sc.observations[0].sigma_az_rad))  # older than the estimate
    assert delta() == {"old": 1} and "older than the estimate" in tr.last_reject
    st = tr.state
    other = _carrier(sc, 3, az_rad=(sc.observations[3].az_rad + math.radians(1.0)) % (2 * math.pi))
    feed(other)
    # every old one counts in the streak: old + gated = 2
    assert delta()["gated"] == 1 and tr.state is st and len(tr.history) == 3 and tr.custody.streak == 2
    assert tr.last_gate_d2 > 18.42
    feed(_carrier(sc, 3, az_rad=(sc.observations[3].az_rad + math.radians(1.0)) % (2 * math.pi),
                  sigma_el_rad=2 * sc.observations[3].sigma_el_rad))  # same epoch and angles as the gated one
    assert delta() == {"old": 1, "gated": 1} and tr.custody.streak == 2 and tr.n_duplicates == dup0 + 4
    feed(_carrier(sc, 3), 4)                                # the true one at that epoch: fused, streak reset
    assert tr.custody.streak == 0 and tr.history[-1].info.index == 4
    for k in (4, 5, 6):
        feed(_carrier(sc, k, el_rad=sc.observations[k].el_rad - math.radians(1.0)))
    assert _wait(lambda: len(tr.history) == 5)
    assert delta() == {"old": 1, "gated": 3}  # 1 + 2: the third re-initialised
    assert tr.custody.resets == 1 and tr.reacquiring and tr.history[-1].info.index == 1
    assert tr.history[-1].info.stage == "pgm2" and tr.state.t_s == pytest.approx(sc.observations[6].t_s)
    from hpgm_ros.nodes.common import level_name

    status = tr._custody_status(tr.get_fully_qualified_name())
    assert level_name(status.level) == "ERROR" and "custody lost" in status.message
    # a looping bag: allow restarts on a jump back of more than 60 s
    assert tr.set_parameters([Parameter("reset_on_time_jump_s", value=60.0)])[0].successful
    # (not an exact copy of observation 1: those are duplicates by content id, see Persistence)
    feed(_carrier(sc, 0, sigma_el_rad=1.1 * sc.observations[0].sigma_az_rad), 6)
    assert delta() == {"old": 1, "gated": 3}
    assert tr.history[-1].info.index == 1 and tr.state.t_s == pytest.approx(sc.observations[0].t_s)
    # every counter on /diagnostics
    diag = _diagnostics(tr, ros_context)
    obs = diag["/validation/tracker: observations"]
    assert obs["rejected_gated"] == str(tr.rejected["gated"]) and obs["duplicates"] == str(tr.n_duplicates)
    assert obs["rejected"] == str(tr.n_rejected) and obs["rejected_old"] == str(tr.rejected["old"])
    cust = diag["/validation/tracker: custody"]
    # the restart from the prior on the time jump is a custody reset too (it discards the estimate)
    assert cust["custody_resets"] == "2" and float(cust["gate_threshold_d2"]) == pytest.approx(18.4207, abs=1e-3)
    assert "time jumped back" in cust["last_loss"] and cust["_level"] == "ERROR"


def _diagnostics(tr, ros_context) -> dict:
    """{status name: {key: value}} of one /diagnostics message from ``tr`` (level in key "_level")."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    from hpgm_ros.nodes.common import DIAGNOSTICS_QOS, level_name

    got = []
    node = rclpy.create_node("diag_listener", context=ros_context)
    node.create_subscription(DiagnosticArray, "/diagnostics", got.append, DIAGNOSTICS_QOS)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    try:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            tr.publish_diagnostics()
            ex.spin_once(timeout_sec=0.1)
            mine = [a for a in got if any(s.name.startswith("/validation/tracker") for s in a.status)]
            if mine:
                return {s.name: {"_level": level_name(s.level), **{kv.key: kv.value for kv in s.values}}
                        for s in mine[-1].status}
        raise AssertionError("no /diagnostics from the tracker in 10 s")
    finally:
        ex.remove_node(node)
        node.destroy_node()
        ex.shutdown()


# ------------------------------------------------------------------------------------ bounds
def _bounds_carrier(items, frame_id=SITE_FRAME, values: dict | None = None):
    msg = encode_characteristic_bounds(CharacteristicBounds(stamp=1.7e9, frame_id=frame_id, bounds=tuple(items)))
    for (i, key), text in (values or {}).items():
        for kv in msg.status[i].values:
            if kv.key == key:
                kv.value = text
    return msg


def _range(lo=300000.0, hi=450000.0, frame=SITE_FRAME):
    return CharacteristicBound(quantity="range", lower=[lo], upper=[hi], unit="km", frame=frame)


def _energy():
    return CharacteristicBound(quantity="energy", lower=[1.5], upper=[1.6], unit="nd", frame="synodic")


def _unknown_quantity():
    msg = _bounds_carrier([_range()])
    msg.status[0].name = "hpgm/CharacteristicBounds/mass"
    for kv in msg.status[0].values:
        if kv.key == "quantity":
            kv.value = "mass"
    return msg


def _range_twice():
    msg = _bounds_carrier([_range()])
    msg.status.append(_bounds_carrier([_range(1.0, 2.0)]).status[0])
    return msg


BOUNDS_CASES = [
    ("lower > upper", lambda: _bounds_carrier([_range()], values={(0, "lower"): "[500000.0]"}), "order"),
    ("rates lower > upper", lambda: _bounds_carrier([_range(), CharacteristicBound(
        quantity="rates", lower=[-1e-4, -1e-4], upper=[1e-4, 1e-4], unit="rad/s", frame=SITE_FRAME)],
        values={(1, "upper"): "[0.0001, -0.001]"}), "order"),
    ("unknown quantity", _unknown_quantity, "quantity"),
    ("quantity twice", _range_twice, "quantity"),
    ("range in m", lambda: _bounds_carrier([_range()], values={(0, "unit"): "m"}), "units"),
    ("energy in J", lambda: _bounds_carrier([_range(), _energy()], values={(1, "unit"): "J"}), "units"),
    ("range for another site", lambda: _bounds_carrier([_range(frame="paris_enu")]), "frame"),
    ("computed for another site", lambda: _bounds_carrier([_range()], frame_id="paris_enu"), "frame"),
    ("no range (fuse = range)", lambda: _bounds_carrier([_energy()]), "missing"),
    ("schema version 7", lambda: _bounds_carrier([_range()], values={(0, "schema_version"): "7"}), "contract"),
    ("lower NaN", lambda: _bounds_carrier([_range()], values={(0, "lower"): "[nan]"}), "contract"),
    ("lower not a list", lambda: _bounds_carrier([_range()], values={(0, "lower"): "300000"}), "contract"),
]


@pytest.fixture(scope="module")
def fusing_tracker(ros_context):
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    node = TrackerNode(node_name="tracker", namespace="/validation_bounds", context=ros_context,
                       parameter_overrides=[Parameter("filter.n_particles", value=500), Parameter("filter.fuse",
                                                                                                  value=["range"])])
    yield node
    node.destroy_node()


@pytest.mark.parametrize("case, build, reason", BOUNDS_CASES, ids=[c[0] for c in BOUNDS_CASES])
def test_invalid_bounds_are_refused_by_reason(fusing_tracker, case, build, reason):
    tr = fusing_tracker
    before = dict(tr.bounds_rejected)
    tr._on_bounds(build())
    assert tr.bounds_rejected[reason] == before[reason] + 1, f"{case}: {tr.last_bounds_reject}"
    assert sum(tr.bounds_rejected.values()) == sum(before.values()) + 1
    assert tr.bounds is None and tr.last_bounds_reject.startswith(reason + ":")


def test_valid_bounds_are_kept(fusing_tracker):
    tr = fusing_tracker
    n = sum(tr.bounds_rejected.values())
    tr._on_bounds(_bounds_carrier([_range(), _energy()]))
    assert tr.bounds is not None and tr.bounds.names == ("range",) and sum(tr.bounds_rejected.values()) == n
    np.testing.assert_array_equal(tr.bounds.bounds["range"][0], [300000.0])


def test_inconsistent_bounds_are_refused_at_the_update_and_the_angles_fused(ros_context, scenario):
    """Bounds no particle satisfies (range 1-2 km): refused (bounds_rejected_inconsistent), never retried,
    and the first observation is still fused (angles only)."""
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    tr = TrackerNode(node_name="tracker", namespace="/validation_inconsistent", context=ros_context,
                     parameter_overrides=[Parameter("filter.n_particles", value=500), Parameter("filter.fuse", value=["range"]),
                                          Parameter("truth_wait_s", value=0.0), Parameter("metrics_samples", value=200)])
    try:
        tr._on_bounds(_bounds_carrier([_range(1.0, 2.0)]))
        assert tr.bounds is not None
        tr._on_observation(_carrier(scenario, 0))
        assert _wait(lambda: tr.idle and len(tr.history) == 1)
        assert tr.bounds_rejected["inconsistent"] == 1 and tr.bounds is None and tr.fused_at is None
        assert tr.history[0].info.fused == () and tr.n_rejected == 0 and tr.n_failed == 0
    finally:
        tr.destroy_node()


def test_random_carrier_mutations_are_each_counted_once(ros_context, scenario):
    """400 seeded random corruptions of true observations (values, keys, level, frame, stamp): no
    exception leaves the callback and every observation is accounted for exactly once
    (received == rejected + duplicates + used), with no update failing."""
    import random

    from diagnostic_msgs.msg import KeyValue
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    tr = TrackerNode(node_name="tracker", namespace="/validation_fuzz", context=ros_context,
                     parameter_overrides=[
        Parameter("filter.n_particles", value=200), Parameter("truth_wait_s", value=0.0), Parameter("metrics_samples",
                                                                                                    value=100),
        # the update-2 sheet check off: its pool costs seconds of CPU whatever the particle count (when
        # it fires: the clustering), which the 5 s bound below (a corrupted stamp must not make the worker
        # propagate for years) is not about; test_sheet_check.py tests the check
        Parameter("filter.pgm2.sheet_check_mass", value=1.0)])
    from rclpy.logging import LoggingSeverity

    tr.get_logger().set_level(LoggingSeverity.ERROR)  # keep the 400 warnings out of the log
    rnd = random.Random(0)
    texts = ["nan", "inf", "-inf", "", " ", "1e400", "-0.0", "0", "1", "3.2", "7", "-1", "1_0", "0x10", "[1, 2]",
             "abc", "1e-300", repr(2 * math.pi), repr(math.pi / 2), "1.5707963267948968", "True", "None"]
    try:
        for _ in range(400):
            msg = _carrier(scenario, rnd.randrange(len(scenario.observations)))
            st = msg.status[0]
            for _ in range(rnd.randrange(1, 4)):
                r = rnd.random()
                if r < 0.6:
                    rnd.choice(st.values).value = rnd.choice(texts)
                elif r < 0.7:
                    drop = rnd.choice(st.values)
                    st.values = [v for v in st.values if v is not drop]
                elif r < 0.8:
                    st.values.append(KeyValue(key=rnd.choice(["az_rad", "x", "schema_version", ""]), value=rnd.choice(texts)))
                elif r < 0.85:
                    st.level = rnd.choice([b"\x01", b"\x02", b"\x03"])
                elif r < 0.9:
                    msg.header.frame_id = rnd.choice(["", "eci", SITE_FRAME])
                else:
                    msg.header.stamp.sec = rnd.choice([0, 1, 2**31 - 1, msg.header.stamp.sec + 1])
            t0 = time.monotonic()  # a corrupted stamp must not make the worker propagate for years
            tr._on_observation(msg)
            deadline = time.monotonic() + 30.0
            while not tr.idle and time.monotonic() < deadline:
                time.sleep(0.001)
            assert time.monotonic() - t0 < 5.0, f"one observation held the worker {time.monotonic() - t0:.1f} s"
        assert tr.n_received == 400 and tr.n_failed == 0
        assert tr.n_rejected + tr.n_duplicates + len(tr.history) == 400
        assert tr.n_rejected == sum(tr.rejected.values())
        assert sum(1 for v in tr.rejected.values() if v) >= 8  # the corruptions reach most reasons
    finally:
        tr.destroy_node()


def test_counters_and_custody_survive_a_restart(ros_context, scenario, tmp_path):
    """With state_file, the per-reason counters and the custody bookkeeping are in the snapshot:
    a restarted tracker continues them (rejected == sum of rejected_<reason> still holds)."""
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    sc = scenario
    params = [Parameter("filter.n_particles", value=500), Parameter("truth_wait_s", value=0.0),
              Parameter("metrics_samples", value=100), Parameter("custody_loss_streak", value=1),
              Parameter("state_file", value=str(tmp_path / "t.state"))]
    tr = TrackerNode(node_name="tracker", namespace="/validation_restart", context=ros_context,
                     parameter_overrides=params)
    try:
        for k in range(3):
            tr._on_observation(_carrier(sc, k))
        assert _wait(lambda: tr.idle and len(tr.history) == 3)
        tr._on_observation(_carrier(sc, 3, values={"el_rad": "nan"}))  # refused at the boundary
        tr._on_observation(_carrier(sc, 3, el_rad=sc.observations[3].el_rad - math.radians(1.0)))  # custody lost
        assert _wait(lambda: tr.idle and len(tr.history) == 4)
        assert tr.custody.resets == 1 and tr.reacquiring and tr.rejected["nonfinite"] == 1
        rejected, custody = dict(tr.rejected), tr.custody
    finally:
        tr.destroy_node()
    tr = TrackerNode(node_name="tracker", namespace="/validation_restart", context=ros_context,
                     parameter_overrides=params)
    try:
        assert tr.resumed_from is not None and tr.state.n_updates == 1
        assert tr.rejected == rejected and tr.custody == custody and tr.reacquiring
        assert tr.n_rejected == sum(tr.rejected.values())
    finally:
        tr.destroy_node()


def test_custody_recovers_from_a_reinitialisation_at_a_corrupted_future_epoch(ros_context, scenario):
    """Three observations stamped 10 years ahead (a broken clock; inside epoch_window_s) are a gap streak:
    two refused (gap), the third re-initialises there. The true observations that follow are then more
    than max_gap_s *before* the estimate: they are a streak too (refused as old), and the third
    re-initialises from the prior at the three true epochs, instead of every true
    observation being refused for ever."""
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    sc = scenario
    tr = TrackerNode(node_name="tracker", namespace="/validation_future", context=ros_context, parameter_overrides=[
        Parameter("filter.n_particles", value=500), Parameter("truth_wait_s", value=0.0), Parameter("metrics_samples", value=100),
        # stamps 10 years ahead are in the future of the system clock too: refused as "future" before
        # the journal with the default future_reference (test_adversarial_graph.py); this test is about
        # the custody rules behind that check, so it compares with the stream (playback)
        Parameter("future_reference", value="stream")])
    ten_years = 10 * 365.25 * 86400.0
    try:
        def feed(msg):
            tr._on_observation(msg)
            assert _wait(lambda: tr.idle)

        for k in range(3):
            feed(_carrier(sc, k))
        assert len(tr.history) == 3
        for k in (3, 4, 5):
            feed(_carrier(sc, k, stamp=_obs(sc, k).stamp + ten_years))
        assert tr.rejected["gap"] == 2 and tr.custody.resets == 1
        assert tr.state.t_s == pytest.approx(sc.observations[5].t_s + ten_years)
        for k in (6, 7, 8):
            feed(_carrier(sc, k))
        # two refused as old; the third re-initialises and fuses all three (PGM-II, PGM-II, PGM-I), so
        # the two refusals are taken back: every observation counted once (received == refused + used)
        assert tr.rejected["old"] == 0 and tr.custody.resets == 2 and not tr.reacquiring
        assert "before the estimate" in tr.custody.last_loss
        assert tr.state.t_s == pytest.approx(sc.observations[8].t_s) and tr.state.n_updates == 3
        assert _h_pgm_stages(tr.history[-3:])
        feed(_carrier(sc, 9))
        assert tr.state.n_updates == 4 and tr.history[-1].info.stage == "pgm1"
        assert tr.n_rejected == sum(tr.rejected.values()) == 2 and tr.n_failed == 0
        assert tr.n_received == 10 == tr.n_rejected + tr.n_duplicates + len(tr.history)
    finally:
        tr.destroy_node()
