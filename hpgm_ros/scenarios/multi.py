"""A multi-object, multi-site scenario: three cislunar objects, two telescopes, clutter.

Objects: the three paper trajectories of :mod:`hpgm_ros.scenarios.paper` flown at the same time
(same epoch and frame model; each paper scenario serves for its truth only, its own schedule
and observations are not used): the 9:2 southern NRHO, the southern butterfly and the L2 approach
(labels ``"nrho"``, ``"butterfly"``, ``"l2"``).  Seen from the default frame model's epoch, the
NRHO and the butterfly stay 0.6-0.8 deg apart on the sky during the first day and the L2
object 8-10 deg from both (measured on a 10-min grid; a close pair is the hard case for
association).

Sites (:data:`SITES`): College Station, TX and Teide, Tenerife (28.30 N, 16.51 W, 2390 m; 80 deg
of longitude east, so the Moon rises there ~5.5 h earlier): with the default visibility (5 deg
mask, lunar occultation, 0.3 deg from the Moon's centre) Teide sees the NRHO from 2.5 h to
13.2 h after the epoch, College Station from 8.0 h to 18.7 h; the default horizon of 19 h holds
both first passes and their 5 h overlap.  Siding Spring (31.27 S, 149.06 E, 1165 m) is in
the table for a third site.

Schedule: each site observes at its own sensor epochs ``offset + k * cadence`` (default every
40 min, College Station at 0 and Teide at +20 min, so the two sites' epochs interleave);
at each sensor epoch every visible object is detected with probability
``detection_probability`` (default 1) with 1.5 arcsec Gaussian noise per angle, and
``Poisson(clutter_rate * n_visible)`` false detections are added (``clutter_rate`` = mean false
detections per true one; default 0): each false one is uniform over the square field of view
of half-width ``fov_half_width_deg`` (default 1 deg, in azimuth * cos(elevation) and elevation,
i.e. uniform in solid angle to first order) centred on the noise-free direction of one of the
visible objects chosen uniformly.  Its density in the (az, el) measurement space is therefore
``clutter_rate * cos(el) / (2 w)^2`` per rad^2 around each object (:meth:`MultiScenario.
clutter_density`), the sensor characteristic a tracker may know.

One :class:`ObservationBatch` per sensor epoch with at least one detection, batches in epoch
order (ties: site order), the detections of a batch shuffled: ``batch.measurements`` is what a
tracker sees (unlabelled, each :class:`AnglesMeasurement` carrying its site), ``batch.labels``
the hidden truth (object name, None for clutter) for checking only.

Randomness: the run's named streams (:func:`hpgm_ros.astro.random.stream_seed_sequences`):
detection draws, measurement noise, clutter and the shuffle, each its own stream.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel, Site
from hpgm_ros.astro.random import stream_seed_sequences
from hpgm_ros.scenarios.paper import DEFAULT_VISIBILITY, Scenario, build_scenario
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.sensors.telescope import VisibilityConfig, visibility_masks

__all__ = ["MULTI_OBJECTS", "SITES", "TEIDE", "SIDING_SPRING", "ObservationBatch", "MultiScenario",
           "build_multi_scenario"]

#: Teide Observatory, Tenerife: 28.30 N, 16.51 W, 2390 m.
TEIDE = Site(28.30, -16.51, 2390.0)
#: Siding Spring Observatory, NSW: 31.27 S, 149.06 E, 1165 m.
SIDING_SPRING = Site(-31.27, 149.06, 1165.0)
#: Named sites of the network.
SITES: dict[str, Site] = {"college_station": COLLEGE_STATION, "teide": TEIDE, "siding_spring": SIDING_SPRING}
#: Default objects: the three paper trajectories.
MULTI_OBJECTS: tuple[str, ...] = ("nrho", "butterfly", "l2")

_HOUR_S = 3600.0


@dataclass(frozen=True)
class ObservationBatch:
    """All detections of one sensor epoch.

    Attributes
    ----------
    index : 0-based position of the batch in epoch order.
    t_s : epoch, s from the frame model's epoch (UTC = epoch_utc + t_s).
    site_name : key of :data:`SITES` (or of the scenario's site table).
    measurements : the detections, shuffled; what a tracker sees.
    labels : hidden truth per detection: the object's name, or None for a false detection.
    """

    index: int
    t_s: float
    site_name: str
    site: Site
    measurements: tuple[AnglesMeasurement, ...]
    labels: tuple[str | None, ...]

    @property
    def n_true(self) -> int:
        return sum(lab is not None for lab in self.labels)


@dataclass(frozen=True, eq=False)
class MultiScenario:
    """Objects (paper scenarios used for their truth), sites and the batches of detections."""

    objects: dict[str, Scenario]
    sites: dict[str, Site]
    model: FrameModel
    batches: tuple[ObservationBatch, ...]
    horizon_s: float
    cadence_s: float
    site_offsets_s: dict[str, float]
    clutter_rate: float
    fov_half_width_deg: float
    detection_probability: float
    noise_arcsec: float
    visibility: VisibilityConfig
    seed: int
    extra: dict = field(default_factory=dict)

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(self.objects)

    def truth_eci(self, label: str, t_s) -> np.ndarray:
        """ECI truth (km, km/s) of object ``label`` at ``t_s`` (scalar -> (6,), (M,) -> (M, 6))."""
        return self.objects[label].truth_eci(t_s)

    def clutter_density(self, el_rad) -> np.ndarray:
        """False-detection density around each object, per rad^2 of (az, el): ``rate cos(el) / (2 w)^2``."""
        w = math.radians(self.fov_half_width_deg)
        return self.clutter_rate * np.cos(np.asarray(el_rad, dtype=float)) / (2.0 * w) ** 2

    def first_detection_s(self) -> dict[str, float | None]:
        """Epoch of each object's first detection, s (None if never detected)."""
        out: dict[str, float | None] = {lab: None for lab in self.objects}
        for b in self.batches:
            for lab in b.labels:
                if lab is not None and out[lab] is None:
                    out[lab] = b.t_s
        return out

    def summary(self) -> dict:
        """JSON-ready labelled truth (the ``scenario multi --json`` contract).

        Keys: ``name`` ("multi"), ``objects`` (label -> {``truth_initial_synodic``, ``period_days``,
        ``n_detections``, ``first_detection_s``}), ``sites`` (name -> lat/lon/h), ``epoch_utc``,
        ``horizon_s``, ``cadence_s``, ``site_offsets_s``, ``clutter_rate``,
        ``fov_half_width_deg``, ``detection_probability``, ``noise_arcsec``, ``sigma_rad``,
        ``visibility``, ``seed``, ``n_batches``, ``n_observations``, ``n_false``, and
        ``batches``: per batch ``{index, t_s, site, observations: [{az_rad, el_rad, label}]}``
        (label null for a false detection), in the order a tracker receives them.
        """
        first = self.first_detection_s()
        counts = {lab: 0 for lab in self.objects}
        n_false = 0
        for b in self.batches:
            for lab in b.labels:
                if lab is None:
                    n_false += 1
                else:
                    counts[lab] += 1
        objs = {}
        for lab, sc in self.objects.items():
            objs[lab] = {"truth_initial_synodic": [float(v) for v in sc.truth_initial_nd],
                         "period_days": None if sc.period_nd is None
                         else float(sc.period_nd * self.model.constants.time_s / 86400.0),
                         "n_detections": counts[lab], "first_detection_s": first[lab]}
        return {
            "name": "multi",
            "objects": objs,
            "sites": {k: s.as_dict() for k, s in self.sites.items()},
            "epoch_utc": self.model.epoch_utc.isoformat(),
            "horizon_s": float(self.horizon_s),
            "cadence_s": float(self.cadence_s),
            "site_offsets_s": {k: float(v) for k, v in self.site_offsets_s.items()},
            "clutter_rate": float(self.clutter_rate),
            "fov_half_width_deg": float(self.fov_half_width_deg),
            "detection_probability": float(self.detection_probability),
            "noise_arcsec": float(self.noise_arcsec),
            "sigma_rad": float(self.noise_arcsec * ARCSEC_RAD),
            "visibility": self.visibility.as_dict(),
            "seed": int(self.seed),
            "n_batches": len(self.batches),
            "n_observations": sum(len(b.measurements) for b in self.batches),
            "n_false": n_false,
            "batches": [{"index": b.index, "t_s": b.t_s, "site": b.site_name,
                         "observations": [{"az_rad": m.az_rad, "el_rad": m.el_rad, "label": lab}
                                          for m, lab in zip(b.measurements, b.labels, strict=False)]}
                        for b in self.batches],
        }


@functools.lru_cache(maxsize=16)
def _object_truth(name: str, model: FrameModel) -> Scenario:
    """The paper scenario of one object, used for its truth only (which no seed changes)."""
    return build_scenario(name, seed=0, model=model)


def _check_rate(name: str, v: float, lo: float, hi: float | None = None) -> float:
    v = float(v)
    if not math.isfinite(v) or v < lo or (hi is not None and v > hi):
        raise ValueError(f"{name} must lie in [{lo}, {hi if hi is not None else 'inf'}), got {v!r}")
    return v


def build_multi_scenario(*, seed: int = 0, objects=MULTI_OBJECTS, sites=("college_station", "teide"),
                         horizon_hours: float = 19.0, cadence_minutes: float = 40.0,
                         site_offsets_minutes: dict | None = None, clutter_rate: float = 0.0,
                         fov_half_width_deg: float = 1.0, detection_probability: float = 1.0,
                         noise_arcsec: float = 1.5, visibility: VisibilityConfig | None = None,
                         model: FrameModel | None = None, site_table: dict[str, Site] | None = None
                         ) -> MultiScenario:
    """Build the multi-object scenario (module docstring).

    Parameters
    ----------
    seed : root of the detection, noise, clutter and shuffle streams.
    objects : paper scenario names flown together (at least one).
    sites : names in ``site_table`` (default :data:`SITES`).
    horizon_hours : end of the scenario, h after the epoch.
    cadence_minutes : spacing of each site's sensor epochs, min.
    site_offsets_minutes : first sensor epoch per site, min (default: site i at i * cadence / n_sites).
    clutter_rate : mean false detections per true detection (>= 0).
    fov_half_width_deg : half-width of the square field of view around each object, deg.
    detection_probability : probability of detecting a visible object, in (0, 1].
    noise_arcsec : one-sigma noise per angle, arcsec (> 0).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    objects = tuple(objects)
    if not objects or len(set(objects)) != len(objects):
        raise ValueError(f"objects must be distinct paper scenario names, got {objects!r}")
    table = dict(SITES if site_table is None else site_table)
    sites = tuple(sites)
    bad = [s for s in sites if s not in table]
    if bad or not sites:
        raise ValueError(f"unknown sites {bad}; choose from {', '.join(table)}")
    horizon_s = _check_rate("horizon_hours", horizon_hours, 1e-3) * _HOUR_S
    cadence_s = _check_rate("cadence_minutes", cadence_minutes, 1e-3) * 60.0
    clutter_rate = _check_rate("clutter_rate", clutter_rate, 0.0)
    w_deg = _check_rate("fov_half_width_deg", fov_half_width_deg, 1e-6, 20.0)
    p_d = _check_rate("detection_probability", detection_probability, 1e-9, 1.0)
    noise = _check_rate("noise_arcsec", noise_arcsec, 1e-9)
    if site_offsets_minutes is None:
        offsets = {s: i * cadence_s / len(sites) for i, s in enumerate(sites)}
    else:
        offsets = {s: float(site_offsets_minutes.get(s, 0.0)) * 60.0 for s in sites}
    model = FrameModel() if model is None else model
    vis = DEFAULT_VISIBILITY if visibility is None else visibility
    scs = {name: _object_truth(name, model) for name in objects}
    for name, sc in scs.items():
        if sc.truth_span_s < horizon_s:
            raise ValueError(f"horizon {horizon_hours} h is beyond the truth span of {name!r} "
                             f"({sc.truth_span_s / _HOUR_S:.1f} h)")
    ss = stream_seed_sequences(int(seed))  # the run's named streams: disjoint from the tracker's
    ss_det, ss_noise, ss_clutter, ss_shuffle = ss["detections"], ss["noise"], ss["clutter"], ss["shuffle"]
    rng_det, rng_noise = np.random.default_rng(ss_det), np.random.default_rng(ss_noise)
    rng_clutter, rng_shuffle = np.random.default_rng(ss_clutter), np.random.default_rng(ss_shuffle)
    sigma = noise * ARCSEC_RAD
    w = math.radians(w_deg)

    # sensor epochs of every site, merged in epoch order (ties: site order)
    epochs = []
    for si, s in enumerate(sites):
        t = np.arange(offsets[s], horizon_s + 1e-6, cadence_s)
        epochs.extend((float(tk), si, s) for tk in t)
    epochs.sort()
    per_site_t = {s: np.array([e[0] for e in epochs if e[2] == s]) for s in sites}
    # visibility and noise-free directions, one vectorised call per (site, object)
    vis_of, z_of = {}, {}
    for s in sites:
        t = per_site_t[s]
        sensor = AzElModel(table[s], model, sigma_rad=sigma)
        for name, sc in scs.items():
            x = sc.truth_eci(t) if t.size else np.empty((0, 6))
            vis_of[s, name] = visibility_masks(t, x, table[s], model, vis).visible if t.size else np.zeros(0, bool)
            z_of[s, name] = np.atleast_2d(sensor.predict(x, t)) if t.size else np.empty((0, 2))

    batches = []
    counter = {s: 0 for s in sites}
    for t, _, s in epochs:
        j = counter[s]
        counter[s] += 1
        visible = [name for name in objects if vis_of[s, name][j]]
        zs, labels = [], []
        for name in visible:
            if rng_det.random() >= p_d:
                continue
            zs.append(z_of[s, name][j] + sigma * rng_noise.standard_normal(2))
            labels.append(name)
        n_false = int(rng_clutter.poisson(clutter_rate * len(visible))) if visible and clutter_rate > 0 else 0
        for _ in range(n_false):
            c = z_of[s, visible[int(rng_clutter.integers(len(visible)))]][j]
            u, v = rng_clutter.uniform(-w, w, 2)
            el = float(np.clip(c[1] + v, -math.pi / 2, math.pi / 2))
            zs.append(np.array([c[0] + u / math.cos(c[1]), el]))
            labels.append(None)
        if not zs:
            continue
        order = rng_shuffle.permutation(len(zs))
        meas = []
        for k in order:
            az = float(np.mod(zs[k][0], 2.0 * math.pi))
            az = 0.0 if az >= 2.0 * math.pi else az
            el = float(np.clip(zs[k][1], -math.pi / 2, math.pi / 2))
            meas.append(AnglesMeasurement(t, (az, el), sigma, "azel", table[s]))
        batches.append(ObservationBatch(len(batches), t, s, table[s], tuple(meas), tuple(labels[k] for k in order)))
    return MultiScenario(objects=scs, sites={s: table[s] for s in sites}, model=model, batches=tuple(batches),
                         horizon_s=horizon_s, cadence_s=cadence_s, site_offsets_s=offsets,
                         clutter_rate=clutter_rate, fov_half_width_deg=w_deg, detection_probability=p_d,
                         noise_arcsec=noise, visibility=vis, seed=int(seed))
