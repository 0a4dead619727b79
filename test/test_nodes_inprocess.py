"""The three nodes in one process on the session's own rclpy Context (see conftest.py).

Short scenario slices keep the file fast: the first 4 NRHO observations with 3000 particles and
n_pgm2 = 2, so both stages (PGM-II, then PGM-I) occur. Truth consistency is checked from the
published mixture against the scenario truth computed here, not from the tracker's own number.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from ros_helpers import spin_until  # noqa: E402

from hpgm_ros.filters.metrics import NEES_999_6DOF  # noqa: E402
from hpgm_ros.filters.mixture import GaussianMixture  # noqa: E402
from hpgm_ros.msg import (  # noqa: E402
    carrier_type,
    decode_characteristic_bounds,
    decode_filter_info,
    decode_mixture,
    decode_posterior_summary,
    encode_angles_observation,
)
from hpgm_ros.msg.convert import observation_from_measurement  # noqa: E402
from hpgm_ros.scenarios.paper import build_scenario  # noqa: E402
from hpgm_ros.sensors.measurement import AnglesMeasurement  # noqa: E402

N_OBS = 4


def _nees(mixture: GaussianMixture, truth: np.ndarray) -> float:
    m, P = mixture.moment_match()
    e = truth - m
    return float(e @ np.linalg.solve(P, e))


class _Recorder:
    """A listener node that keeps every decoded message per topic."""

    def __init__(self, context, namespace: str = "/"):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from hpgm_ros.nodes.common import DIAGNOSTICS_QOS, OBSERVATION_QOS

        self.node = rclpy.create_node("recorder", namespace=namespace, context=context)
        self.summaries, self.infos, self.mixtures, self.bounds, self.diagnostics = [], [], [], [], []
        deep = OBSERVATION_QOS  # reliable, volatile, deep: every live message (compatible with latched)
        self.node.create_subscription(carrier_type("PosteriorSummary"), "hpgm/posterior",
                                      lambda m: self.summaries.append(decode_posterior_summary(m)), deep)
        self.node.create_subscription(carrier_type("FilterInfo"), "hpgm/posterior/info",
                                      lambda m: self.infos.append(decode_filter_info(m)), deep)
        self.node.create_subscription(carrier_type("GaussianMixture"), "hpgm/posterior/mixture",
                                      lambda m: self.mixtures.append(decode_mixture(m)), deep)
        self.node.create_subscription(carrier_type("CharacteristicBounds"), "hpgm/characteristics",
                                      lambda m: self.bounds.append(decode_characteristic_bounds(m)), deep)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, DIAGNOSTICS_QOS)


@pytest.fixture(scope="module")
def nrho_run(ros_context):
    """Characteristics (range) + tracker (3000 particles, fuse range) + simulator (4 observations)."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.characteristics import CharacteristicsNode
    from hpgm_ros.nodes.telescope_sim import TelescopeSimNode
    from hpgm_ros.nodes.tracker import TrackerNode

    rec = _Recorder(ros_context)
    chars = CharacteristicsNode(context=ros_context, parameter_overrides=[Parameter("quantities", value=["range"])])
    tracker = TrackerNode(context=ros_context, parameter_overrides=[
        Parameter("filter.n_particles", value=3000), Parameter("filter.n_pgm2", value=2),
        Parameter("filter.fuse", value=["range"]),
        Parameter("seed", value=3)])
    sim = TelescopeSimNode(context=ros_context, parameter_overrides=[
        Parameter("max_observations", value=N_OBS), Parameter("time_scale", value=1e6),
        Parameter("start_delay_s", value=0.1)])
    executor = SingleThreadedExecutor(context=ros_context)
    nodes = [rec.node, chars, tracker, sim]
    for n in nodes:
        executor.add_node(n)
    t0 = time.monotonic()
    ok = spin_until(executor, lambda: len(rec.summaries) >= N_OBS and len(rec.infos) >= N_OBS
                     and len(rec.mixtures) >= N_OBS and tracker.idle, 60.0)
    wall = time.monotonic() - t0
    try:
        yield dict(ok=ok, rec=rec, tracker=tracker, sim=sim, chars=chars, executor=executor, wall=wall)
    finally:
        for n in nodes:
            n.destroy_node()
        executor.shutdown()


def test_one_posterior_summary_per_observation(nrho_run):
    assert nrho_run["ok"], f"pipeline did not finish in 60 s ({len(nrho_run['rec'].summaries)} summaries)"
    rec, sim = nrho_run["rec"], nrho_run["sim"]
    assert [s.update_index for s in rec.summaries] == list(range(1, N_OBS + 1))
    # each summary carries its observation's epoch (UTC of the scenario epoch + t_s)
    want = [sim.stamp_of(o.t_s) for o in sim.observations]
    np.testing.assert_allclose([s.stamp for s in rec.summaries], want, rtol=0, atol=1e-6)
    assert [i.update_index for i in rec.infos] == list(range(1, N_OBS + 1))
    assert nrho_run["tracker"].n_rejected == 0 and nrho_run["tracker"].n_failed == 0


def test_stage_switches_after_n_pgm2_updates(nrho_run):
    stages = [s.stage for s in nrho_run["rec"].summaries]
    # PGM-II for the first n_pgm2 = 2 updates, PGM-I after; hpgm-refine runs a PGM-I update whose
    # angles are nonlinear across its components as PGM-II (the fallback: its nonlinear share is said)
    assert stages[:2] == ["pgm2", "pgm2"] and stages[-1] == "pgm1"
    infos = [r.info for r in nrho_run["tracker"].history]
    for stage, info in zip(stages[2:], infos[2:], strict=False):
        assert stage == "pgm1" or (info.nonlinear_share is not None and info.nonlinear_share > 0.01), info
    assert [i.stage for i in nrho_run["rec"].infos] == stages
    # MCMC acceptance is reported for PGM-II only
    acc = [i.mcmc_acceptance for i in nrho_run["rec"].infos]
    assert all(np.isfinite(a) == (s == "pgm2") for a, s in zip(acc, stages, strict=False))


def test_characteristics_fused_exactly_once(nrho_run):
    tracker = nrho_run["tracker"]
    fused = [r.info.fused for r in tracker.history]
    assert fused[0] == ("range",) and all(f == () for f in fused[1:])
    assert tracker.fused_at == 1
    assert len(nrho_run["rec"].bounds) >= 1 and nrho_run["rec"].bounds[-1].bounds[0].quantity == "range"


def test_final_estimate_contains_the_truth(nrho_run):
    rec, sim = nrho_run["rec"], nrho_run["sim"]
    scenario = build_scenario("nrho", seed=1)  # the simulator's scenario, rebuilt independently
    for mix, ob, info in zip(rec.mixtures, sim.observations, rec.infos, strict=False):
        gm = GaussianMixture(mix.weights, mix.means, mix.covs)
        value = _nees(gm, scenario.truth_eci(ob.t_s))
        # the tracker's published NEES (truth from hpgm/truth) agrees with ours
        assert info.nees == pytest.approx(value, rel=1e-6)
        assert 0.0 <= info.truth_hpd_level <= 1.0
    assert value <= NEES_999_6DOF, f"final NEES {value:.2f} > {NEES_999_6DOF:.2f}"
    # the estimate has learnt something: position sigma below the 550000 km prior half-width / 10
    assert np.all(rec.summaries[-1].sigma_position_enu_km < 55000.0)


def test_posterior_is_latched_for_late_subscribers(nrho_run, ros_context):
    import rclpy

    from hpgm_ros.nodes.common import LATCHED_QOS

    got = []
    late = rclpy.create_node("late_subscriber", context=ros_context)
    late.create_subscription(carrier_type("PosteriorSummary"), "hpgm/posterior",
                             lambda m: got.append(decode_posterior_summary(m)), LATCHED_QOS)
    ex = nrho_run["executor"]
    ex.add_node(late)
    try:
        assert spin_until(ex, lambda: bool(got), 5.0)
        assert got[0].update_index == N_OBS  # depth 1: only the current estimate
    finally:
        ex.remove_node(late)
        late.destroy_node()


def test_diagnostics_name_node_and_task(nrho_run):
    rec, ex = nrho_run["rec"], nrho_run["executor"]
    rec.diagnostics.clear()
    nrho_run["tracker"].publish_diagnostics()

    def tracker_status():
        for arr in rec.diagnostics:
            names = {s.name: s for s in arr.status}
            if "/tracker: observations" in names:
                return names
        return None

    assert spin_until(ex, lambda: tracker_status() is not None, 5.0)
    names = tracker_status()
    assert {"/tracker: observations", "/tracker: filter", "/tracker: characteristics", "/tracker: truth"} <= set(names)
    values = {kv.key: kv.value for kv in names["/tracker: observations"].values}
    assert values["queue_depth"] == "0" and values["updates"] == str(N_OBS) and values["rejected"] == "0"
    assert {kv.key: kv.value for kv in names["/tracker: characteristics"].values}["fused_at_update"] == "1"


def test_characteristics_republished_on_parameter_change(nrho_run):
    from rclpy.parameter import Parameter

    rec, chars, ex = nrho_run["rec"], nrho_run["chars"], nrho_run["executor"]
    before = len(rec.bounds)
    old = rec.bounds[-1].bounds[0]
    res = chars.set_parameters([Parameter("margin", value=0.5)])
    assert res[0].successful
    assert spin_until(ex, lambda: len(rec.bounds) > before, 5.0)
    new = rec.bounds[-1].bounds[0]
    assert new.lower[0] < old.lower[0] and new.upper[0] > old.upper[0]  # wider band
    # a set that cannot produce bounds is refused and nothing is republished
    res = chars.set_parameters([Parameter("regime", value="none")])
    assert not res[0].successful and "range_lower" in res[0].reason
    assert chars.params["regime"] == "nrho_9_2"


def test_observations_are_used_in_epoch_order_not_arrival(ros_context):
    """Three observations published newest first: the queue (reorder_delay_s) restores epoch order."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.common import OBSERVATION_QOS, epoch_unix_s
    from hpgm_ros.nodes.tracker import TrackerNode

    scenario = build_scenario("nrho", seed=2)
    tracker = TrackerNode(namespace="/reorder", context=ros_context, parameter_overrides=[
        Parameter("filter.n_particles", value=500), Parameter("reorder_delay_s", value=0.5),
        Parameter("truth_wait_s", value=0.0)])
    pub_node = rclpy.create_node("feeder", namespace="/reorder", context=ros_context)
    pub = pub_node.create_publisher(carrier_type("AnglesObservation"), "hpgm/observations", OBSERVATION_QOS)
    ex = SingleThreadedExecutor(context=ros_context)
    for n in (tracker, pub_node):
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: pub.get_subscription_count() >= 1, 5.0)
        base = epoch_unix_s(scenario.model)
        for ob in reversed(scenario.observations[:3]):
            pub.publish(encode_angles_observation(observation_from_measurement(
                ob, base, frame_id="college_station_enu", sensor_id="test")))
        assert spin_until(ex, lambda: len(tracker.history) >= 3 and tracker.idle, 30.0)
        assert [r.info.t_s for r in tracker.history] == pytest.approx([o.t_s for o in scenario.observations[:3]])
        assert tracker.n_rejected == 0
        # an observation older than the estimate is rejected, not used (az moved by 0.02 arcsec: an
        # exact copy of observation 1 would be ignored as a duplicate, test_persistence.py)
        ob = scenario.observations[0]
        moved = AnglesMeasurement(ob.t_s, (ob.az_rad + 1e-7, ob.el_rad), ob.sigma_rad, site=ob.site)
        pub.publish(encode_angles_observation(observation_from_measurement(
            moved, base, frame_id="college_station_enu", sensor_id="test")))
        assert spin_until(ex, lambda: tracker.n_rejected == 1 and tracker.idle, 10.0)
        assert len(tracker.history) == 3 and "older than the estimate" in tracker.last_reject
    finally:
        for n in (tracker, pub_node):
            n.destroy_node()
        ex.shutdown()


def test_two_targets_under_namespaces_do_not_cross_talk(ros_context):
    """/target_a tracks the NRHO, /target_b the butterfly, in one process and one domain.

    Two observations each (the PGM-II stage). Measured offline (3000 particles, seeds 1, 2, 3, 5):
    butterfly NEES after update 2 is 8.4-16.1, but after update 3 it reaches 25.0 for seed 5 and
    later updates lose consistency even with 20000 particles (a filter finding, reported), so
    this crosstalk test stays within the stage where both scenarios are consistent.
    """
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.telescope_sim import TelescopeSimNode
    from hpgm_ros.nodes.tracker import TrackerNode

    n_obs = 2
    nodes, recs = [], {}
    ex = SingleThreadedExecutor(context=ros_context)
    for ns, scen in (("/target_a", "nrho"), ("/target_b", "butterfly")):
        recs[ns] = _Recorder(ros_context, namespace=ns)
        nodes += [recs[ns].node,
                  TrackerNode(namespace=ns, context=ros_context, parameter_overrides=[
                      Parameter("filter.n_particles", value=3000), Parameter("seed", value=5)]),
                  TelescopeSimNode(namespace=ns, context=ros_context, parameter_overrides=[
                      Parameter("scenario", value=scen), Parameter("max_observations", value=n_obs),
                      Parameter("time_scale", value=1e6), Parameter("start_delay_s", value=0.1)])]
    for n in nodes:
        ex.add_node(n)
    trackers = {ns: n for n in nodes if isinstance(n, TrackerNode) for ns in [n.get_namespace()]}
    try:
        assert spin_until(ex, lambda: all(len(r.mixtures) >= n_obs and len(r.summaries) >= n_obs for r in recs.values())
                           and all(t.idle for t in trackers.values()), 60.0)
        truth = {"/target_a": build_scenario("nrho", seed=1), "/target_b": build_scenario("butterfly", seed=1)}
        for ns, other in (("/target_a", "/target_b"), ("/target_b", "/target_a")):
            tr = trackers[ns]
            assert tr.n_received == n_obs  # nothing from the other namespace
            assert len(recs[ns].summaries) == n_obs
            mix = recs[ns].mixtures[-1]
            gm = GaussianMixture(mix.weights, mix.means, mix.covs)
            t_s = tr.history[-1].info.t_s
            own = _nees(gm, truth[ns].truth_eci(t_s))
            assert own <= NEES_999_6DOF, f"{ns}: NEES {own:.2f} against its own truth"
            assert _nees(gm, truth[other].truth_eci(t_s)) > 1e3  # and far from the other target
        # the two scenarios' observation epochs differ, and each tracker used its own
        ta, tb = ([r.info.t_s for r in trackers[ns].history] for ns in ("/target_a", "/target_b"))
        assert ta == pytest.approx([o.t_s for o in truth["/target_a"].observations[:n_obs]])
        assert tb == pytest.approx([o.t_s for o in truth["/target_b"].observations[:n_obs]])
    finally:
        for n in nodes:
            n.destroy_node()
        ex.shutdown()


def test_parameters_are_declared_with_ranges_and_units(ros_context):
    from rclpy.exceptions import InvalidParameterValueException
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    with pytest.raises(InvalidParameterValueException):
        TrackerNode(node_name="bad_tracker", context=ros_context,
                    parameter_overrides=[Parameter("filter.n_particles", value=10)]).destroy_node()
    node = TrackerNode(node_name="described_tracker", context=ros_context)
    try:
        d = node.describe_parameter("filter.prior_position_km")
        assert "km" in d.description and d.floating_point_range[0].to_value == pytest.approx(1e8) and d.read_only
        assert node.get_parameter("filter.fuse").value == [] or list(node.get_parameter("filter.fuse").value) == []
        res = node.set_parameters([Parameter("filter.fuse", value=["range"])])
        assert not res[0].successful  # start-up only
    finally:
        node.destroy_node()
