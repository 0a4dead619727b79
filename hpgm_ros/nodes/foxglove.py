"""Live 3-D views in Foxglove: the tracker's estimate served on a Foxglove WebSocket server.

With the node parameter ``foxglove_port`` > 0 (default 0: off) the tracker starts
``foxglove-sdk``'s WebSocket server on ``foxglove_host`` (default ``127.0.0.1``: loopback only) and,
after every update with a posterior, logs on its own channels (Foxglove's well-known schemas,
protobuf encoded by the SDK; the scene's unit is the km, frame ``eci_frame_id``):

* ``/hpgm/scene`` (``foxglove.SceneUpdate``): entities ``earth`` and ``moon`` (spheres to scale;
  the Moon of the tracker's frame model: the CR3BP Moon for ``frames: paper``, the IERS model's
  ephemeris Moon for ``iers``), ``site`` (the tracker's site, a marked sphere of ``foxglove_site_km``),
  ``mixture`` (one sphere per component scaled and rotated to its 3-sigma position ellipsoid,
  opacity by weight) and ``mean`` (the posterior mean, labelled with the update);
* ``/hpgm/particles`` (``foxglove.PointCloud``): ``foxglove_particles`` particles of the
  ensemble (a seeded subsample, float32 x, y, z km).

The ``catalog`` node takes the same parameters: every site of its table, and per confirmed track
``track/<id8>/mixture`` and ``track/<id8>/mean`` (no particle cloud), deleted from the scene
(:meth:`FoxgloveLive.forget`) when the track is no longer confirmed.

Open it in Foxglove with "Open connection" -> ``ws://127.0.0.1:PORT`` and a 3D panel (docs/REPORT.md,
"Foxglove").  The same class writes an MCAP file (``mcap_path``: the SDK's MCAP writer, the
schemas inside) when asked.  The tracker calls only :meth:`FoxgloveLive.from_params`,
:meth:`~FoxgloveLive.write` and :meth:`~FoxgloveLive.close`; nothing here imports rclpy.
"""
from __future__ import annotations

import math

import numpy as np

from hpgm_ros.astro.constants import EARTH_MOON
from hpgm_ros.astro.frames import moon_position_eci, site_state_eci
from hpgm_ros.nodes.common import ParamSpec

__all__ = ["FOXGLOVE_PARAMETERS", "FoxgloveLive", "SCENE_TOPIC", "PARTICLES_TOPIC", "scene_entities", "scene_update",
           "particle_cloud"]

SCENE_TOPIC = "/hpgm/scene"
PARTICLES_TOPIC = "/hpgm/particles"

#: The tracker's Foxglove parameters (read-only: set at start-up).
FOXGLOVE_PARAMETERS = [
    ParamSpec("foxglove_port", 0, "TCP port of the Foxglove WebSocket server (scene + particles, km); 0 = off.",
              lo=0, hi=65535, read_only=True),
    ParamSpec("foxglove_host", "127.0.0.1", "Address the Foxglove server binds to (default loopback only).",
              read_only=True),
    ParamSpec("foxglove_particles", 500, "Particles sent per update on /hpgm/particles (a subsample).",
              lo=0, hi=100000, read_only=True),
    ParamSpec("foxglove_site_km", 500.0, "Diameter of the site's marker sphere in the scene, km.", lo=0.0, hi=1e6,
              read_only=True),
]


def _stamp(unix_s: float):
    from foxglove.messages import Timestamp

    sec = math.floor(unix_s)
    return Timestamp(int(sec), int(round((unix_s - sec) * 1e9)) % 1_000_000_000)


def _quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a proper rotation matrix (columns = the rotated axes)."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0, R[1, 0] - R[0, 1])
    return x, y, z, w


def _sphere(center, size, rgba, R=None):
    from foxglove.messages import Color, Pose, Quaternion, SpherePrimitive, Vector3

    q = (0.0, 0.0, 0.0, 1.0) if R is None else _quaternion(R)
    c = [float(v) for v in center]
    s = [float(v) for v in np.broadcast_to(np.asarray(size, float), (3,))]
    return SpherePrimitive(pose=Pose(position=Vector3(x=c[0], y=c[1], z=c[2]),
                                     orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])),
                           size=Vector3(x=s[0], y=s[1], z=s[2]), color=Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))


def _text(center, text: str):
    from foxglove.messages import Color, Pose, TextPrimitive, Vector3

    c = [float(v) for v in center]
    return TextPrimitive(pose=Pose(position=Vector3(x=c[0], y=c[1], z=c[2])), billboard=True, font_size=14.0,
                         scale_invariant=True, color=Color(r=1.0, g=1.0, b=1.0, a=1.0), text=text)


def scene_entities(mixture, t_s: float, model, site, *, label: str = "", site_km: float = 500.0,
                   sigma: float = 3.0, prefix: str = "") -> list[dict]:
    """The scene of one estimate as plain data (km, ECI): per entity ``id``, ``spheres`` (``center``
    (3), ``size`` (3) diameters, ``rgba``, ``R`` (3, 3) rotation: columns = the sphere's axes) and
    ``texts`` (``center``, ``text``): Earth, Moon, the site(s) (``site``: a Site, ``{name: Site}`` or
    None), the mixture's 3-sigma ellipsoids and the mean (ids ``prefix + "mixture"``, ``prefix +
    "mean"``: one pair per track of a catalog)."""
    c = EARTH_MOON
    moon = np.asarray(moon_position_eci(float(t_s), model), float).reshape(3)
    I3 = np.eye(3)
    ents = [{"id": "earth", "spheres": [((0.0, 0.0, 0.0), [2 * c.earth_radius_km] * 3, (0.16, 0.44, 0.86, 1.0), I3)],
             "texts": [((0.0, 0.0, 1.2 * c.earth_radius_km), "Earth")]},
            {"id": "moon", "spheres": [(moon, [2 * c.moon_radius_km] * 3, (0.6, 0.6, 0.6, 1.0), I3)],
             "texts": [(moon + [0.0, 0.0, 1.5 * c.moon_radius_km], "Moon")]}]
    sites = {} if site is None else dict(site) if isinstance(site, dict) else {"site": site}
    for name, st in sites.items():
        r = np.asarray(site_state_eci(st, float(t_s), model), float).reshape(6)[:3]
        ents.append({"id": "site" if name == "site" else f"site/{name}",
                     "spheres": [(r, [site_km] * 3, (1.0, 0.85, 0.1, 1.0), I3)], "texts": [(r, name)]})
    if mixture is not None:
        w = np.asarray(mixture.weights, float)
        spheres = []
        for k in range(w.size):
            P = np.asarray(mixture.covs[k], float)[:3, :3]
            vals, vecs = np.linalg.eigh(0.5 * (P + P.T))
            if np.linalg.det(vecs) < 0:
                vecs[:, 2] *= -1.0
            spheres.append((np.asarray(mixture.means[k][:3], float), 2 * sigma * np.sqrt(np.clip(vals, 0.0, None)),
                            (0.85, 0.2, 0.2, float(0.15 + 0.5 * w[k] / w.max())), vecs))
        m, _ = mixture.moment_match()
        ents.append({"id": prefix + "mixture", "spheres": spheres, "texts": []})
        ents.append({"id": prefix + "mean", "spheres": [(m[:3], [site_km] * 3, (1.0, 1.0, 1.0, 1.0), I3)],
                     "texts": [(m[:3], f"estimate {label}".strip())]})
    return ents


def scene_update(mixture, t_s: float, stamp_unix_s: float, model, site, *, frame_id: str = "eci",
                 label: str = "", site_km: float = 500.0, sigma: float = 3.0, prefix: str = ""):
    """The ``foxglove.SceneUpdate`` of :func:`scene_entities`."""
    from foxglove.messages import SceneEntity, SceneUpdate

    ts = _stamp(stamp_unix_s)
    return SceneUpdate(entities=[
        SceneEntity(timestamp=ts, frame_id=frame_id, id=e["id"],
                    spheres=[_sphere(cen, size, rgba, R) for cen, size, rgba, R in e["spheres"]],
                    texts=[_text(cen, t) for cen, t in e["texts"]])
        for e in scene_entities(mixture, t_s, model, site, label=label, site_km=site_km, sigma=sigma, prefix=prefix)])


def particle_cloud(particles: np.ndarray, stamp_unix_s: float, *, frame_id: str = "eci"):
    """``foxglove.PointCloud`` of particle positions (N, >= 3) km, float32 x, y, z."""
    from foxglove.messages import PackedElementField, PackedElementFieldNumericType, PointCloud, Pose, Quaternion, Vector3

    xyz = np.ascontiguousarray(np.asarray(particles, float)[:, :3], dtype="<f4")
    f32 = PackedElementFieldNumericType.Float32
    return PointCloud(timestamp=_stamp(stamp_unix_s), frame_id=frame_id,
                      pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0, y=0, z=0, w=1)),
                      point_stride=12, fields=[PackedElementField(name=n, offset=4 * i, type=f32)
                                               for i, n in enumerate("xyz")], data=xyz.tobytes())


class FoxgloveLive:
    """The tracker's Foxglove server (and/or MCAP file): log each published update's scene."""

    def __init__(self, *, port: int = 0, host: str = "127.0.0.1", model=None, site=None, frame_id: str = "eci",
                 particles: int = 500, site_km: float = 500.0, epoch_unix_s: float = 0.0, mcap_path: str | None = None,
                 seed: int = 0, name: str = "hpgm_ros tracker", log=None):
        import foxglove
        from foxglove.channels import PointCloudChannel, SceneUpdateChannel

        self.model, self.site, self.frame_id, self.log = model, site, frame_id, log
        self.n_particles, self.site_km, self.epoch_unix_s = int(particles), float(site_km), float(epoch_unix_s)
        self._rng = np.random.default_rng(seed)
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=int(port), context=self.context) if port else None
        self.writer = foxglove.open_mcap(mcap_path, allow_overwrite=True, context=self.context) if mcap_path else None
        self.scene = SceneUpdateChannel(SCENE_TOPIC, context=self.context)
        self.cloud = PointCloudChannel(PARTICLES_TOPIC, context=self.context)
        self.n_logged = 0
        if self.server is not None and log is not None:
            log.info(f"Foxglove WebSocket server on ws://{host}:{self.server.port} ({SCENE_TOPIC}, {PARTICLES_TOPIC})")

    @property
    def port(self) -> int | None:
        """The bound port (the one asked for, or the OS's choice)."""
        return None if self.server is None else int(self.server.port)

    @classmethod
    def from_params(cls, params: dict, model, site, epoch_unix_s: float, frame_id: str, log=None,
                    name: str = "hpgm_ros tracker"):
        """The node's view (``site``: a Site or ``{name: Site}``), or None when ``foxglove_port`` is 0 (the default)."""
        port = int(params.get("foxglove_port", 0))
        if port <= 0:
            return None
        return cls(port=port, host=params.get("foxglove_host", "127.0.0.1"), model=model, site=site,
                   frame_id=frame_id, particles=params.get("foxglove_particles", 500),
                   site_km=params.get("foxglove_site_km", 500.0), epoch_unix_s=epoch_unix_s,
                   seed=int(params.get("seed", 0)), log=log, name=name)

    def show(self, state, stamp_unix_s: float, label: str = "", *, prefix: str = "", particles: bool = True) -> None:
        """:meth:`log_state`, a failure logged as a warning (a view must never stop a node)."""
        try:
            self.log_state(state, stamp_unix_s, label, prefix=prefix, particles=particles)
        except Exception as exc:
            if self.log is None:
                raise
            self.log.warning(f"Foxglove view: {type(exc).__name__}: {exc}")

    def log_state(self, state, stamp_unix_s: float, label: str = "", *, prefix: str = "",
                  particles: bool = True) -> None:
        """Log the scene and the particle subsample of a filter state (``mixture``, ``particles``, ``t_s``);
        ``prefix`` names its mixture and mean entities (a catalog's tracks: one pair each)."""
        ns = int(round(stamp_unix_s * 1e9))
        self.scene.log(scene_update(state.mixture, state.t_s, stamp_unix_s, self.model, self.site,
                                    frame_id=self.frame_id, label=label, site_km=self.site_km, prefix=prefix),
                       log_time=ns)
        p = getattr(state, "particles", None)
        if particles and p is not None and self.n_particles > 0 and len(p):
            idx = self._rng.choice(len(p), size=min(self.n_particles, len(p)), replace=False)
            self.cloud.log(particle_cloud(np.asarray(p)[np.sort(idx)], stamp_unix_s, frame_id=self.frame_id), log_time=ns)
        self.n_logged += 1

    def forget(self, prefix: str, stamp_unix_s: float) -> None:
        """Delete the ``prefix + "mixture"`` and ``prefix + "mean"`` entities (a catalog's dropped
        track) from the scene, as of ``stamp_unix_s`` (the track's last stamp); failures logged."""
        try:
            from foxglove.messages import SceneEntityDeletion, SceneEntityDeletionType, SceneUpdate

            ts = _stamp(stamp_unix_s)
            self.scene.log(SceneUpdate(deletions=[
                SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.MatchingId, id=prefix + name)
                for name in ("mixture", "mean")]), log_time=int(round(stamp_unix_s * 1e9)))
        except Exception as exc:
            if self.log is None:
                raise
            self.log.warning(f"Foxglove view: {type(exc).__name__}: {exc}")

    def write(self, result) -> None:
        """Log the update of a :class:`~hpgm_ros.tracking.session.StepResult` with a record."""
        if result.record is None or result.state.mixture is None:
            return
        self.show(result.state, float(result.stamp_unix_s), f"update {result.info.index}" if result.info else "")

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.server is not None:
            self.server.stop()
            self.server = None
