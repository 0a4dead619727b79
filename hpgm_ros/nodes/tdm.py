"""``python -m hpgm_ros tdm write|play``: CCSDS TDM files out of scenarios and into a ROS graph.

``tdm write --scenario NAME --kind azel|radec --out F.tdm [--seed K] [--truth-oem T.oem]
[--frames paper|iers --epoch ISO --dynamics ephemeris|cr3bp]`` writes a scenario's observations as a
KVN TDM (:func:`hpgm_ros.formats.write_tdm`: one segment per station, ``COMMENT SITE`` and ``COMMENT
SIGMA`` so it reads back without a site table) and, with ``--truth-oem``, the truth at the same
epochs as an OEM, so ``track F.tdm --truth-oem T.oem`` closes the loop
(:mod:`hpgm_ros.commands.tdm_write`; no rclpy).

``tdm play FILE [--rate R] [--epoch ISO] [--frame-id ID] [--sites SITES] [--obscodes F] [--sigma-arcsec S]``
publishes a file's observations (any TDM, ADES or MPC 80-column file :func:`hpgm_ros.formats.read_observations`
reads) on ``hpgm/observations`` as ``telescope_sim`` does: the AnglesObservation carrier, reliable +
volatile, depth 5000 (:data:`hpgm_ros.nodes.common.OBSERVATION_QOS`), ``header.stamp`` = Unix time of
the tracker's ``epoch_utc`` (``--epoch``, default the tracker's default) + the SI seconds from it to
the observation (what the tracker subtracts to get ``t_s``, so its ``t_s`` is the model's SI seconds even
across a leap second, where this stamp is 1 s after the Unix time of the UTC instant), ``frame_id`` = ``--frame-id`` (the
tracker's ``site_frame_id``), ``hardware_id`` = the station, the observation's own site. It waits for
``--wait-subscribers`` subscribers (up to ``--wait-timeout`` s), then paces the observations by their
epoch differences divided by ``--rate`` (default 1: real time; 0: all at once). The tracker checks
the site against its own ``site_*`` parameters: set them to the file's station (and ``frames: iers``,
``angles``, ``dynamics`` for a real-sky file).

RA/Dec observations need a carrier that says which angle pair it holds (``AnglesObservation.angles``,
schema version 2; the az/el fields then hold RA and Dec); with a carrier that has no such field
``play`` refuses a file with RA/Dec (exit 2).

Exit codes: 0 every observation published; 1 interrupted; 2 bad input. ``play`` uses
``ROS_DOMAIN_ID`` and (default ``LOCALHOST``) ``ROS_AUTOMATIC_DISCOVERY_RANGE``.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
import time

from hpgm_ros.formats.limits import add_input_limit_arguments, input_limits

__all__ = ["add_arguments", "run", "observation_messages", "TdmPlayer"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hpgm_ros.analysis.models import DYNAMICS_NAMES, FRAMES
    from hpgm_ros.astro.frames import AUTHORS_EPOCH_UTC

    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    w = sub.add_parser("write", help="write a scenario's observations as a TDM")
    w.add_argument("--scenario", required=True, choices=("nrho", "l2", "butterfly"), help="paper scenario")
    w.add_argument("--kind", choices=("azel", "radec"), default="azel", help="angle pair (ANGLE_TYPE AZEL | RADEC)")
    w.add_argument("--out", required=True, metavar="F.tdm", help="TDM file to write")
    w.add_argument("--seed", type=int, default=0, help="scenario seed (schedule and noise; default 0)")
    w.add_argument("--noise-arcsec", type=float, default=1.5, help="noise per angle, arcsec (default 1.5)")
    w.add_argument("--frames", choices=FRAMES, default="paper", help="paper (default) or iers (the real sky)")
    w.add_argument("--epoch", default=None, metavar="ISO", help="UTC of the scenario's t = 0 "
                   f"(default {AUTHORS_EPOCH_UTC.isoformat()} for paper)")
    w.add_argument("--dynamics", choices=DYNAMICS_NAMES, default="ephemeris", help="truth dynamics (iers only)")
    w.add_argument("--station", default="COLLEGE_STATION", help="PARTICIPANT_1 (default COLLEGE_STATION)")
    w.add_argument("--object", default="", help="PARTICIPANT_2 (default NAME-1, e.g. NRHO-1)")
    w.add_argument("--max-observations", type=int, default=0, help="write only the first N (0 = all)")
    w.add_argument("--truth-oem", default=None, metavar="T.oem", help="also write the truth at the same epochs")
    p = sub.add_parser("play", help="publish a TDM/ADES/MPC file's observations on hpgm/observations")
    p.add_argument("file", help="observation file (TDM KVN/XML, ADES PSV/XML, MPC 80-column)")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor of the epochs' spacing (0: all at once)")
    p.add_argument("--epoch", default=AUTHORS_EPOCH_UTC.isoformat(), metavar="ISO",
                   help="the tracker's epoch_utc (stamps = its Unix time + SI seconds from it)")
    p.add_argument("--frame-id", default="college_station_enu", help="header.frame_id (the tracker's site_frame_id)")
    p.add_argument("--sites", default=None, help="site table (JSON/YAML {station: {lat_deg, lon_deg, h_m}})")
    p.add_argument("--obscodes", default=None, metavar="FILE",
                   help="MPC observatory-code list (ObsCodes.html) replacing the built-in one")
    p.add_argument("--sigma-arcsec", type=float, default=None,
                   help="sigma where the file gives none, arcsec (default: MPC lines by the weighting scheme, "
                        "else 1.5; docs/FORMATS.md)")
    p.add_argument("--topic", default="hpgm/observations", help="topic (default hpgm/observations, relative)")
    p.add_argument("--wait-subscribers", type=int, default=1, help="wait for N subscribers (default 1; 0: no wait)")
    p.add_argument("--wait-timeout", type=float, default=10.0, help="give up waiting after S s and play (default 10)")
    add_input_limit_arguments(p)


# ------------------------------------------------------------------------------------ write
def _write(args) -> int:
    from hpgm_ros.commands.tdm_write import scenario_observations
    from hpgm_ros.commands.track import parse_epoch_arg
    from hpgm_ros.formats import write_tdm
    from hpgm_ros.formats.odm import write_oem

    try:
        epoch = parse_epoch_arg(args.epoch) if args.epoch else None
        sf = scenario_observations(args.scenario, kind=args.kind, seed=args.seed, noise_arcsec=args.noise_arcsec,
                                   frames=args.frames, epoch_utc=epoch, dynamics=args.dynamics, station=args.station,
                                   object_id=args.object, max_observations=args.max_observations or None)
        if not sf.observations:
            raise ValueError(f"scenario {args.scenario} has no observation")
        write_tdm(sf.observations, args.out, comments=[sf.note])
        if args.truth_oem:
            name = sf.observations[0].object_id
            write_oem(sf.truth_epochs, sf.truth_states_km, None, args.truth_oem, object_name=name, object_id=name,
                      ref_frame=sf.ref_frame, comments=[f"truth of {args.out}", sf.note])
    except (ValueError, OSError) as exc:
        print(f"python -m hpgm_ros tdm write: {exc}", file=sys.stderr)
        return 2
    print(f"tdm write: {len(sf.observations)} observation(s) -> {args.out}"
          + (f", truth -> {args.truth_oem}" if args.truth_oem else ""), file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------ play
def observation_messages(observations, epoch_utc, frame_id: str) -> list:
    """``(t_wall_offset_s, AnglesObservation)`` per observation: the stamp the tracker expects
    (Unix time of ``epoch_utc`` + SI seconds from it) and the seconds after the first observation."""
    from hpgm_ros.formats.utc import UtcEpoch, epoch_of
    from hpgm_ros.msg import AnglesObservation

    when = epoch_of(epoch_utc).to_datetime()  # the tracker's epoch_utc is a datetime (1 us)
    e0, base = UtcEpoch.from_datetime(when), when.timestamp()
    says_pair = "angles" in {f.name for f in dataclasses.fields(AnglesObservation)}  # schema 2: the pair it holds
    out = []
    first = observations[0].epoch_utc if observations else None
    for o in observations:
        if o.kind != "azel" and not says_pair:
            raise ValueError(f"line {o.line}: RA/Dec observations cannot be carried by this version's "
                             "AnglesObservation (az/el only)")
        pair = {"angles": o.kind} if says_pair else {}
        msg = AnglesObservation(stamp=base + o.epoch_utc.seconds_since(e0), frame_id=frame_id,
                                sensor_id=o.station or "tdm", az_rad=float(o.z_rad[0]), el_rad=float(o.z_rad[1]),
                                sigma_az_rad=float(o.sigma_rad[0]), sigma_el_rad=float(o.sigma_rad[1]),
                                site_lat_deg=o.site.lat_deg, site_lon_deg=o.site.lon_deg, site_height_m=o.site.h_m,
                                **pair)
        out.append((o.epoch_utc.seconds_since(first), msg))
    return out


class TdmPlayer:
    """Publishes ``(offset_s, AnglesObservation)`` pairs from ``node`` at ``rate`` x their spacing."""

    def __init__(self, node, messages, rate: float = 1.0, topic: str = "hpgm/observations"):
        from hpgm_ros.msg import carrier_type
        from hpgm_ros.nodes.common import OBSERVATION_QOS, Pacer

        self.messages = list(messages)
        self.pacer = Pacer([off for off, _ in self.messages], rate)
        self.rate = self.pacer.rate
        self.pub = node.create_publisher(carrier_type("AnglesObservation"), topic, OBSERVATION_QOS)

    @property
    def published(self) -> int:
        return self.pacer.released

    @property
    def finished(self) -> bool:
        return self.pacer.finished

    def step(self) -> int:
        """Publish every observation whose (scaled) time has come; return how many."""
        from hpgm_ros.msg import encode_angles_observation

        due = self.pacer.release()
        for i in due:
            self.pub.publish(encode_angles_observation(self.messages[i][1]))
        return len(due)

    def next_due_s(self) -> float:
        return self.pacer.wait_s()


def _play(args) -> int:
    from hpgm_ros.astro.constants import ARCSEC_RAD
    from hpgm_ros.commands.track import parse_epoch_arg
    from hpgm_ros.formats import FormatError, load_obscodes, read_observations

    try:
        sigma_rad = None if args.sigma_arcsec is None else args.sigma_arcsec * ARCSEC_RAD
        codes = None if args.obscodes is None else load_obscodes(args.obscodes)
        res = read_observations(args.file, sites=args.sites, obscodes=codes, sigma_rad=sigma_rad,
                                **input_limits(args))
        obs = sorted(res.observations, key=lambda o: o.epoch_utc)
        messages = observation_messages(obs, parse_epoch_arg(args.epoch), args.frame_id)
    except FormatError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except (ValueError, OSError) as exc:
        print(f"python -m hpgm_ros tdm play: {exc}", file=sys.stderr)
        return 2
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    context = rclpy.Context()
    rclpy.init(context=context, args=[])
    stop = {"flag": False}
    try:
        signal.signal(signal.SIGTERM, lambda *_: stop.update(flag=True))
    except ValueError:  # not the main thread
        pass
    node = None
    try:
        node = rclpy.create_node("hpgm_tdm_play", context=context, start_parameter_services=False)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        player = TdmPlayer(node, messages, args.rate, args.topic)
        deadline = time.monotonic() + args.wait_timeout
        while args.wait_subscribers and player.pub.get_subscription_count() < args.wait_subscribers \
                and time.monotonic() < deadline and not stop["flag"]:
            executor.spin_once(timeout_sec=0.05)
        if args.wait_subscribers and player.pub.get_subscription_count() < args.wait_subscribers:
            print(f"tdm play: fewer than {args.wait_subscribers} subscriber(s) on {player.pub.topic_name} after "
                  f"{args.wait_timeout:g} s; playing anyway", file=sys.stderr)
        try:
            while not stop["flag"] and not player.finished:
                player.step()
                executor.spin_once(timeout_sec=min(0.05, player.next_due_s()))
            t_flush = time.monotonic() + 1.0  # let reliable delivery finish before the publisher goes
            while time.monotonic() < t_flush:
                executor.spin_once(timeout_sec=0.05)
        except KeyboardInterrupt:
            pass
        print(f"tdm play: {player.published} of {len(messages)} observation(s) published on {player.pub.topic_name}",
              file=sys.stderr)
        return 0 if player.finished else 1
    finally:
        if node is not None:
            node.destroy_node()
        context.try_shutdown()


def run(args) -> int:
    return _write(args) if args.action == "write" else _play(args)
