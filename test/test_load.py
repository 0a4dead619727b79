"""Load on the tracker: bursts and a steady stream, all in one process.

* A burst of 1000 observations published at once (shuffled epochs, nothing spun while
  publishing, so the whole burst waits in the DDS reader history): all received, none rejected,
  queued, then all 1000 used in epoch order (~25 s); ``slow``: a 5000 burst received whole.
* A burst larger than ``observation_depth``: the loss the default depth exists to prevent
  (KEEP_LAST keeps the newest ``depth`` unread samples).
* A steady 10 Hz stream from two sensors at the same site whose epochs interleave and arrive
  out of order across the two: every observation used, in epoch order.

Observations are the NRHO truth (``build_scenario('nrho')``) seen from the scenario's site at
dense epochs across the first pass, plus seeded 1.5 arcsec noise. Small filters (300
particles, 2 components, 50 chains) keep an update at ~0.03-0.1 s. Memory is the process RSS
from ``/proc/self/status``.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from ros_helpers import spin_until, spin_until_cpu  # noqa: E402

from hpgm_ros.astro.constants import ARCSEC_RAD  # noqa: E402
from hpgm_ros.msg import AnglesObservation, carrier_type, encode_angles_observation  # noqa: E402
from hpgm_ros.scenarios.paper import build_scenario  # noqa: E402
from hpgm_ros.sensors.measurements import AzElModel  # noqa: E402

NOISE_RAD = 1.5 * ARCSEC_RAD
#: Small, fast tracker: every load test uses it (PGM-II twice, then PGM-I). The paper's hpgm, named: these
#: tests measure transport and queueing, not the refinement of the default hpgm-refine (whose cost per
#: update grows with the history, scripts/refine_cost.py).
SMALL_TRACKER = {"filter.method": "hpgm", "filter.n_particles": 300, "filter.n_components": 2,
                 "filter.pgm2.mcmc.n_chains": 50, "metrics_samples": 100, "truth_wait_s": 0.0, "seed": 4}


def rss_mb() -> float:
    """Resident set size of this process, MB (VmRSS of /proc/self/status)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def dense_observations(n: int, seed: int = 11, sensor_id: str = "load") -> tuple[list[AnglesObservation], object]:
    """``n`` observations of the NRHO truth at evenly spaced epochs over the first pass.

    Returns the logical messages (epoch order, stamps = Unix s) and the scenario.
    """
    sc = build_scenario("nrho", seed=1)
    t0, t1 = sc.observations[0].t_s, sc.observations[-1].t_s
    t = np.linspace(t0, t1, n)
    sensor = AzElModel(sc.site, sc.model)
    z = sensor.predict(sc.truth_eci(t), t) + np.random.default_rng(seed).standard_normal((n, 2)) * NOISE_RAD
    base = sc.model.epoch_utc.timestamp()
    out = [AnglesObservation(stamp=base + float(ti), frame_id="college_station_enu", sensor_id=sensor_id,
                             az_rad=float(np.mod(zi[0], 2 * math.pi)), el_rad=float(zi[1]),
                             sigma_az_rad=NOISE_RAD, sigma_el_rad=NOISE_RAD, site_lat_deg=sc.site.lat_deg,
                             site_lon_deg=sc.site.lon_deg, site_height_m=sc.site.h_m)
           for ti, zi in zip(t, z, strict=True)]
    return out, sc


def _tracker(ros_context, namespace: str, **overrides):
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    params = {**SMALL_TRACKER, **overrides}
    return TrackerNode(namespace=namespace, context=ros_context,
                       parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


class _Rig:
    """A tracker, feeder node(s) with publishers on hpgm/observations, one executor."""

    def __init__(self, ros_context, namespace: str, feeders=("feeder",), **overrides):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from hpgm_ros.nodes.common import OBSERVATION_QOS

        self.tracker = _tracker(ros_context, namespace, **overrides)
        self.feeders = [rclpy.create_node(name, namespace=namespace, context=ros_context) for name in feeders]
        self.pubs = [f.create_publisher(carrier_type("AnglesObservation"), "hpgm/observations", OBSERVATION_QOS)
                     for f in self.feeders]
        self.ex = SingleThreadedExecutor(context=ros_context)
        for n in (self.tracker, *self.feeders):
            self.ex.add_node(n)
        assert spin_until(self.ex, lambda: all(p.get_subscription_count() >= 1 for p in self.pubs), 10.0)

    def close(self) -> None:
        for n in (self.tracker, *self.feeders):
            n.destroy_node()
        self.ex.shutdown()


def _queued_t_s(tracker) -> list[float]:
    """Epochs (scenario s) waiting in the tracker's queue, in the order the worker takes them."""
    return tracker.session.queued_epochs()


def _publish_burst(pub, obs, rng) -> tuple[list[float], float]:
    """Publish ``obs`` shuffled, without spinning; return (the stamps in publish order, seconds)."""
    order = rng.permutation(len(obs))
    msgs = [encode_angles_observation(obs[i]) for i in order]
    t0 = time.perf_counter()
    for m in msgs:
        pub.publish(m)
    return [obs[i].stamp for i in order], time.perf_counter() - t0


# --------------------------------------------------------------------------------- bursts
def test_burst_of_1000_is_received_queued_then_all_used_in_epoch_order(ros_context):
    """1000 shuffled observations in one burst: all received and queued (none dropped, none
    rejected, each epoch once); released, the worker makes 1000 updates, epochs strictly
    increasing, none rejected or failed, RSS growth bounded. Prints the figures (``-s``).

    The small filter loses consistency over 1000 dense updates without process noise (NEES
    ~1e18 at the end; offline also with 1000 particles; 3000 particles/6 components reach NEES
    ~130-180 after 700+ updates): a filter finding, not a load one, so the estimate is not
    asserted here, and the innovation gate and custody re-initialisation are off
    (``gate_probability`` 0, ``custody_loss_streak`` 0): with them the overconfident estimate
    refuses observations and restarts from the prior (PGM-II, ~30x the work per observation),
    which tests the gate, not the queue (with the defaults: 957 of 1000 updates in 300 s).
    """
    from rclpy.parameter import Parameter

    obs, sc = dense_observations(1000)
    base = sc.model.epoch_utc.timestamp()
    rig = _Rig(ros_context, "/burst1000", reorder_delay_s=3600.0,  # hold everything in the queue
               **{"filter.gate_probability": 0.0}, custody_loss_streak=0,
               allow_runtime_reconfigure=True)  # reorder_delay_s is locked at run time otherwise
    tr = rig.tracker
    try:
        rss0 = rss_mb()
        stamps, t_pub = _publish_burst(rig.pubs[0], obs, np.random.default_rng(5))
        t0 = time.monotonic()
        assert spin_until(rig.ex, lambda: tr.n_received >= 1000, 60.0), f"received {tr.n_received} of 1000"
        t_recv = time.monotonic() - t0
        spin_until(rig.ex, lambda: False, 0.3)  # nothing more arrives (no duplicates)
        assert tr.n_received == 1000 and tr.n_rejected == 0 and tr.queue_depth == 1000 and not tr.history
        queued = _queued_t_s(tr)
        want = sorted(s - base for s in stamps)
        assert queued == pytest.approx(want, abs=1e-6)  # every epoch exactly once
        grow_queue = rss_mb() - rss0
        assert grow_queue < 50.0, f"queueing 1000 observations grew the RSS by {grow_queue:.1f} MB"

        # release the queue (a runtime parameter change wakes the worker)
        assert tr.set_parameters([Parameter("reorder_delay_s", value=0.0)])[0].successful
        peak, rss_at = [rss_mb()], {}

        def sample():
            peak.append(rss_mb())
            for mark in (500, 1000):
                if len(tr.history) >= mark and mark not in rss_at:
                    rss_at[mark] = peak[-1]

        t1, c1 = time.monotonic(), time.process_time()
        # the limit is the process's CPU (the worker runs in this process): ~25 s of it idle; a wall
        # limit failed at load 5+ (953 of 1000 updates in 300 s of wall), which measured the machine
        ok = spin_until_cpu(rig.ex, lambda: len(tr.history) >= 1000 and tr.idle, 300.0, 1800.0, every=sample)
        wall, cpu = time.monotonic() - t1, time.process_time() - c1
        sample()
        assert ok, f"{len(tr.history)} of 1000 updates in {wall:.0f} s of wall, {cpu:.0f} s of CPU"
        t_s = np.array([r.info.t_s for r in tr.history])
        assert len(t_s) == 1000 and np.all(np.diff(t_s) > 0)
        np.testing.assert_allclose(t_s, want, rtol=0, atol=1e-6)
        assert tr.n_received == 1000 and tr.n_rejected == 0 and tr.n_failed == 0 and tr.queue_depth == 0
        runtimes = np.array([r.info.runtime_s for r in tr.history])
        grow = max(peak) - rss0
        slope = (rss_at[1000] - rss_at[500]) / 500 * 1024  # kB per update, second half
        e = sc.truth_eci(t_s[-1]) - tr.history[-1].mean
        nees = float(e @ np.linalg.solve(tr.history[-1].cov, e))
        print(f"\nburst 1000: publish {t_pub:.3f} s, all received and queued in {t_recv:.2f} s "
              f"(RSS +{grow_queue:.1f} MB); 1000 updates in {wall:.1f} s ({cpu:.1f} s CPU), update runtime mean "
              f"{runtimes.mean():.4f} s (max {runtimes.max():.3f}), RSS {rss0:.0f} -> peak {max(peak):.0f} MB "
              f"(+{grow:.1f}), {slope:.1f} kB/update over updates 500-1000, final NEES {nees:.3g}, "
              f"rejected {tr.n_rejected}, failed {tr.n_failed}")
        assert grow < 150.0, f"RSS grew {grow:.1f} MB over 1000 updates"
        assert slope < 50.0, f"RSS grows {slope:.1f} kB per update (updates 500-1000)"
    finally:
        rig.close()


def test_burst_beyond_the_depth_loses_the_oldest(ros_context):
    """Why ``observation_depth`` is 5000: KEEP_LAST keeps only the newest ``depth`` unread samples.

    With depth 100 a 150-message burst (in epoch order, nothing taken meanwhile) delivers the
    newest 100 and drops the first 50 silently; the same burst at the default depth arrives whole.
    """
    obs, sc = dense_observations(150)
    base = sc.model.epoch_utc.timestamp()
    want = [o.stamp - base for o in obs]
    for depth, expect in ((100, want[50:]), (None, want)):
        extra = {"reorder_delay_s": 3600.0}
        if depth is not None:
            extra["observation_depth"] = depth
        rig = _Rig(ros_context, f"/depth{depth or 'default'}", **extra)
        try:
            for o in obs:
                rig.pubs[0].publish(encode_angles_observation(o))
            spin_until(rig.ex, lambda rig=rig, expect=expect: rig.tracker.n_received >= len(expect), 20.0)
            spin_until(rig.ex, lambda: False, 0.5)
            assert rig.tracker.n_received == len(expect)
            assert _queued_t_s(rig.tracker) == pytest.approx(expect, abs=1e-6)
        finally:
            rig.close()


@pytest.mark.slow
def test_burst_of_5000_at_the_default_depth_is_received_whole(ros_context):
    """The default depth (Fast DDS's own limit) holds a 5000-observation burst."""
    obs, sc = dense_observations(5000)
    rig = _Rig(ros_context, "/burst5000", reorder_delay_s=3600.0)
    try:
        stamps, t_pub = _publish_burst(rig.pubs[0], obs, np.random.default_rng(7))
        t0 = time.monotonic()
        assert spin_until(rig.ex, lambda: rig.tracker.n_received >= 5000, 120.0), rig.tracker.n_received
        spin_until(rig.ex, lambda: False, 0.5)
        base = sc.model.epoch_utc.timestamp()
        assert rig.tracker.n_received == 5000 and rig.tracker.n_rejected == 0
        assert _queued_t_s(rig.tracker) == pytest.approx(sorted(s - base for s in stamps), abs=1e-6)
        print(f"\nburst 5000: publish {t_pub:.2f} s, received in {time.monotonic() - t0:.2f} s")
    finally:
        rig.close()


# --------------------------------------------------------------------------------- steady stream
def test_steady_10hz_from_two_sensors_all_used_in_epoch_order(ros_context):
    """Two sensors at one site, 10 Hz each for 3 s, epochs interleaved: sensor B reports the epoch
    between A's previous and current one, after A's current one (out of order across the two).
    ``reorder_delay_s`` = 0.3 s restores the order: every observation used, epochs strictly
    increasing, none rejected."""
    n_ticks, period = 30, 0.1
    obs, sc = dense_observations(2 * n_ticks, seed=12)
    base = sc.model.epoch_utc.timestamp()
    a_obs, b_obs = obs[0::2], obs[1::2]  # A: epochs 0, 2, 4, ...; B: 1, 3, 5, ...
    rig = _Rig(ros_context, "/steady", feeders=("scope_a", "scope_b"), reorder_delay_s=0.3)
    tr = rig.tracker
    sent: dict[str, list] = {"a": [], "b": []}
    arrival: list[float] = []  # epochs in publish order

    def tick_a():
        k = len(sent["a"])
        if k < n_ticks:
            rig.pubs[0].publish(encode_angles_observation(a_obs[k]))
            sent["a"].append(time.monotonic())
            arrival.append(a_obs[k].stamp)

    def tick_b():
        k = len(sent["b"])
        # B's k-th epoch lies between A's k-th and (k+1)-th; it is sent once A's (k+1)-th is out
        if k < n_ticks and (len(sent["a"]) > k + 1 or len(sent["a"]) == n_ticks):
            rig.pubs[1].publish(encode_angles_observation(b_obs[k]))
            sent["b"].append(time.monotonic())
            arrival.append(b_obs[k].stamp)

    rig.feeders[0].create_timer(period, tick_a)
    rig.feeders[1].create_timer(period, tick_b)
    try:
        rss0 = rss_mb()
        depth_max = [0]

        def sample():
            depth_max[0] = max(depth_max[0], tr.queue_depth)

        t0 = time.monotonic()
        ok = spin_until(rig.ex, lambda: len(sent["b"]) == n_ticks and len(tr.history) == 2 * n_ticks and tr.idle,
                         90.0, every=sample)
        wall = time.monotonic() - t0
        assert ok, f"{len(tr.history)} of {2 * n_ticks} updates ({len(sent['a'])}+{len(sent['b'])} sent) in {wall:.0f} s"
        inversions = sum(1 for x, y in zip(arrival, arrival[1:], strict=False) if y < x)
        assert inversions >= n_ticks - 2  # the stream really was out of order across the sensors
        rates = {}
        for name in ("a", "b"):  # the timers held about 10 Hz (a check that the test did what it says)
            rates[name] = (len(sent[name]) - 1) / (sent[name][-1] - sent[name][0])
            assert rates[name] > 7.0, f"sensor {name} published at {rates[name]:.1f} Hz"
        t_s = [r.info.t_s for r in tr.history]
        assert t_s == pytest.approx(sorted(s - base for s in arrival), abs=1e-6)
        assert np.all(np.diff(t_s) > 0)
        assert tr.n_received == 2 * n_ticks and tr.n_rejected == 0 and tr.n_failed == 0
        grow = rss_mb() - rss0
        assert grow < 50.0, f"RSS grew {grow:.1f} MB"
        print(f"\nsteady 2 x 10 Hz (measured {rates['a']:.1f} / {rates['b']:.1f} Hz): {len(t_s)} observations "
              f"({inversions} arrived after a later epoch), "
              f"all used in epoch order in {wall:.1f} s, max queue {depth_max[0]}, RSS +{grow:.1f} MB")
    finally:
        rig.close()
