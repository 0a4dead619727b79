"""The nodes in the real sky: telescope_sim publishes astrometric RA/Dec
carriers of the NRHO at a 2027 epoch (frames iers, ephemeris truth), characteristics derives its
range band from the same real-sky orbit, and the tracker (ephemeris dynamics, RA/Dec) follows it;
the carriers say their angle pair (schema version 2). Short: 4 observations, 2000 particles."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy")

from ros_helpers import spin_until  # noqa: E402

from hpgm_ros.filters.metrics import NEES_999_6DOF  # noqa: E402
from hpgm_ros.filters.mixture import GaussianMixture  # noqa: E402
from hpgm_ros.msg import carrier_type, decode_angles_observation, decode_mixture  # noqa: E402

N_OBS = 4
EPOCH = "2027-01-21T22:00:00+00:00"
REALSKY = (("epoch_utc", EPOCH), ("frames", "iers"), ("dynamics", "ephemeris"), ("angles", "radec"))


def test_realsky_pipeline_tracks_radec(ros_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.characteristics import CharacteristicsNode
    from hpgm_ros.nodes.common import OBSERVATION_QOS
    from hpgm_ros.nodes.telescope_sim import TelescopeSimNode
    from hpgm_ros.nodes.tracker import TrackerNode
    from hpgm_ros.sensors.angles import AstrometricRaDecModel

    common = [Parameter(k, value=v) for k, v in REALSKY]
    obs, mixes = [], []
    rec = rclpy.create_node("realsky_recorder", context=ros_context)
    rec.create_subscription(carrier_type("AnglesObservation"), "hpgm/observations",
                            lambda m: obs.append(decode_angles_observation(m)), OBSERVATION_QOS)
    rec.create_subscription(carrier_type("GaussianMixture"), "hpgm/posterior/mixture",
                            lambda m: mixes.append(decode_mixture(m)), OBSERVATION_QOS)
    chars = CharacteristicsNode(context=ros_context, parameter_overrides=common + [
        Parameter("quantities", value=["range"])])
    tracker = TrackerNode(context=ros_context, parameter_overrides=common + [
        Parameter("filter.n_particles", value=2000), Parameter("filter.n_pgm2", value=2), Parameter("filter.fuse",
                                                                                                    value=["range"]),
        Parameter("seed", value=3)])
    sim = TelescopeSimNode(context=ros_context, parameter_overrides=common + [
        Parameter("max_observations", value=N_OBS), Parameter("time_scale", value=1e6),
        Parameter("start_delay_s", value=0.1), Parameter("min_subscribers", value=2)])
    executor = SingleThreadedExecutor(context=ros_context)
    nodes = [rec, chars, tracker, sim]
    for n in nodes:
        executor.add_node(n)
    try:
        ok = spin_until(executor, lambda: len(mixes) >= N_OBS and tracker.idle, 90.0)
        assert ok, f"pipeline did not finish ({len(obs)} observations, {len(mixes)} mixtures)"
        assert isinstance(tracker.filter.sensor, AstrometricRaDecModel)
        assert tracker.filter.dynamics.name == "ephemeris"
        assert [o.angles for o in obs] == ["radec"] * N_OBS
        # a carrier's stamp is the UTC instant of its observation
        for o, m in zip(obs, sim.observations, strict=False):
            assert o.stamp == pytest.approx(sim.scenario.model.epoch_utc.timestamp() + m.t_s, abs=1e-6)
            assert (o.az_rad, o.el_rad) == pytest.approx(tuple(m.z), abs=1e-15)
        assert tracker.n_rejected == 0 and tracker.n_failed == 0
        assert tracker.history[0].info.fused == ("range",)
        gm = GaussianMixture(mixes[-1].weights, mixes[-1].means, mixes[-1].covs)
        m, P = gm.moment_match()
        e = sim.scenario.truth_eci(sim.observations[-1].t_s) - m
        assert float(e @ np.linalg.solve(P, e)) <= NEES_999_6DOF
    finally:
        for n in nodes:
            n.destroy_node()
        executor.shutdown()


def test_paper_frames_refuse_real_sky_choices(ros_context):
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.telescope_sim import TelescopeSimNode

    with pytest.raises(ValueError, match="needs frames: iers"):
        TelescopeSimNode(context=ros_context, parameter_overrides=[Parameter("dynamics", value="ephemeris")])
