"""The catalog node in one process (the session's rclpy Context, see conftest.py).

The first batches of the multi-object scenario (3 objects, College Station + Teide) as
AnglesObservation messages, 300 particles per track: the node publishes the TrackList, one
posterior/mixture topic pair per confirmed track and /diagnostics per track; it refuses an
unknown site; restarted on its state_dir it republishes the same tracks.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy")

from ros_helpers import spin_until  # noqa: E402

from hpgm_ros.astro.frames import Site  # noqa: E402
from hpgm_ros.msg import (  # noqa: E402
    carrier_type,
    decode,
    decode_posterior_summary,
    decode_track_list,
    encode_angles_observation,
    format_summary,
)
from hpgm_ros.msg.convert import observation_from_measurement  # noqa: E402
from hpgm_ros.scenarios.multi import build_multi_scenario  # noqa: E402
from hpgm_ros.sensors.measurement import AnglesMeasurement  # noqa: E402

N_BATCHES = 8


@pytest.fixture(scope="module")
def run(ros_context, tmp_path_factory):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.catalog import CatalogNode, track_topic
    from hpgm_ros.nodes.common import DIAGNOSTICS_QOS, LATCHED_QOS, OBSERVATION_QOS

    sc = build_multi_scenario(seed=2)
    state_dir = str(tmp_path_factory.mktemp("catalog"))
    params = [Parameter("filter.n_particles", value=300), Parameter("seed", value=2), Parameter("batch_delay_s", value=0.2),
              Parameter("state_dir", value=state_dir)]
    node = CatalogNode(context=ros_context, parameter_overrides=params)
    io = rclpy.create_node("catalog_io", context=ros_context)
    pub = io.create_publisher(carrier_type("AnglesObservation"), "hpgm/observations", OBSERVATION_QOS)
    lists, diags = [], []
    io.create_subscription(carrier_type("TrackList"), "hpgm/tracks", lambda m: lists.append(m), LATCHED_QOS)
    io.create_subscription(DiagnosticArray, "/diagnostics", diags.append, DIAGNOSTICS_QOS)
    ex = SingleThreadedExecutor(context=ros_context)
    for n in (node, io):
        ex.add_node(n)
    assert spin_until(ex, lambda: io.count_subscribers("hpgm/observations") > 0, 10.0)
    epoch = node._epoch_unix
    frames = node.site_frames
    for b in sc.batches[:N_BATCHES]:
        for m in b.measurements:
            pub.publish(encode_angles_observation(observation_from_measurement(
                m, epoch, frame_id=frames[b.site_name], sensor_id=b.site_name)))
        want = b.index + 1
        assert spin_until(ex, lambda want=want: node.catalog.manager.n_updates >= want and not node.catalog.pending, 60.0)
    m0 = sc.batches[N_BATCHES].measurements[0]
    stray = AnglesMeasurement(m0.t_s, m0.z, m0.sigma_rad, site=Site(-31.27, 149.06, 1165.0))   # not in the table
    pub.publish(encode_angles_observation(observation_from_measurement(stray, epoch, frame_id="siding_spring_enu")))
    last_stamp = epoch + sc.batches[N_BATCHES - 1].t_s
    assert spin_until(ex, lambda: node.catalog.refused.get("site", 0) == 1 and len(diags) >= 2 and lists
                       and decode_track_list(lists[-1]).stamp == pytest.approx(last_stamp, abs=1e-6), 30.0)
    confirmed = [t.id for t in node.catalog.manager.live("confirmed")]
    posts = {}
    for tid in confirmed:
        io.create_subscription(carrier_type("PosteriorSummary"), track_topic(tid, "posterior"),
                               lambda m, tid=tid: posts.setdefault(tid, decode_posterior_summary(m)), LATCHED_QOS)
    assert spin_until(ex, lambda: len(posts) == len(confirmed), 20.0)
    before = decode_track_list(lists[-1])
    ex.remove_node(node)
    node.destroy_node()
    # restart on the same state_dir: the latched TrackList comes back with the same tracks
    lists.clear()
    again = CatalogNode(context=ros_context, parameter_overrides=params)
    ex.add_node(again)
    spin_until(ex, lambda: bool(lists), 20.0)
    after = decode_track_list(lists[-1]) if lists else None
    try:
        yield dict(node=node, again=again, before=before, after=after, diags=diags, posts=posts, confirmed=confirmed,
                   sc=sc, lists=lists)
    finally:
        for n in (again, io):
            n.destroy_node()
        ex.shutdown()


def test_three_tracks_confirmed_and_summarised(run):
    tl = run["before"]
    assert len(run["confirmed"]) == 3
    assert sorted(t.track_id for t in tl.tracks if t.status == "confirmed") == sorted(run["confirmed"])
    for t in tl.tracks:
        if t.status == "confirmed":
            assert t.stage == "pgm1" and t.n_associated >= 3 and np.all(np.isfinite(t.sigma_position_enu_km))
            assert t.enu_frame_id == "college_station_enu"
    text = format_summary(tl)
    assert "track_id: " + run["confirmed"][0] in text and "sigma_position_enu_km" in text


def test_catalog_defaults_refine_and_new_site_inflation(run):
    """The catalog's tracks default to hpgm-refine and widen the association's prediction at a new
    site (the multi-object acceptance, docs/CATALOG.md)."""
    from hpgm_ros.tracking.gaussian_mode import GaussianModeConfig
    from hpgm_ros.tracking.tracks import TrackManagerConfig

    cat = run["node"].catalog
    assert cat.filter_config.method == "hpgm-refine"
    assert cat.config.gaussian == GaussianModeConfig() and run["node"].dask_executor is None   # gaussian.*, dask.* defaults
    assert cat.config.manager.new_site_inflation == TrackManagerConfig().new_site_inflation > 1.0


def test_per_track_posterior_topics(run):
    tl = {t.track_id: t for t in run["before"].tracks}
    for tid, post in run["posts"].items():
        np.testing.assert_allclose(post.mean_position_km, tl[tid].mean_position_km, rtol=1e-12)
        assert post.stamp == pytest.approx(tl[tid].epoch_s, abs=1e-6)


def test_unknown_site_refused_and_diagnostics_per_track(run):
    assert run["node"].catalog.refused == {"site": 1}
    last = run["diags"][-1] if run["diags"] else None
    names = [s.name for d in run["diags"] for s in d.status]
    assert any(n.endswith(": catalog") for n in names)
    for tid in run["confirmed"]:
        assert any(n.endswith(f": track {tid}") for n in names)
    assert last is not None


def test_restart_resumes_the_same_tracks(run):
    after = run["after"]
    assert after is not None, "the restarted catalog published no TrackList"
    b = {t.track_id: t for t in run["before"].tracks}
    a = {t.track_id: t for t in after.tracks}
    assert set(a) == set(b)
    for tid in a:
        assert a[tid].status == b[tid].status and a[tid].n_associated == b[tid].n_associated
        np.testing.assert_array_equal(a[tid].mean_position_km, b[tid].mean_position_km)
    assert run["again"].catalog.resumed_from["batches"] == N_BATCHES


def test_decode_dispatches_the_track_list(run):
    from hpgm_ros.msg import encode

    tl = run["before"]
    back = decode(encode(tl))
    assert [t.track_id for t in back.tracks] == [t.track_id for t in tl.tracks]
