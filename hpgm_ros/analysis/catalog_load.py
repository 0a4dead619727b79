"""The catalog under load: N objects seen from S sites every C seconds, cost, latency and accuracy.

:func:`load_batches` makes the observations: object i is the NRHO, the butterfly or the L2
approach (i mod 3) at t = 0 displaced by N(0, 3000 km) per position axis and N(0, 5 m/s) per
velocity axis, propagated with the CR3BP of the default frame model; the sites are College
Station, Teide, Siding Spring and then further sites spread in longitude (:func:`load_sites`);
every site observes every object once per cadence ``C`` (site k at the offset ``k C / S``; 1.5
arcsec noise), so each batch is one site's epoch with N shuffled detections.  Visibility is
ignored (every object from every site at every epoch, the elevation mask off): a load test, the
worst case.

:func:`run_catalog_load` runs them through :class:`~hpgm_ros.tracking.catalog.Catalog` (the
catalog node's core: association, initiation, one tracking session per track, the Gaussian mode
of its config), back to back, optionally with an executor (Dask, :mod:`hpgm_ros.tracking.parallel`).
Per batch it measures the wall time and the CPU time of this process plus, with an executor that
reports it (``cpu_s()``), of its workers.  Real time is replayed from the wall times with one
committing process: batch k arrives at its sensor epoch, starts when it has arrived and the
previous batch is done, and its *latency* is its end minus its arrival.  Figures of the steady
state leave out the first ``warmup_min`` minutes (the initiation: every track's PGM-II updates;
the latencies of the steady state still carry any backlog the start left).

Accuracy: for the first ``reference_objects`` objects the same filter (particles throughout, no
Gaussian mode, no association) runs once over that object's own labelled detections; each
confirmed track is matched to the object whose detections it took most often; an object's *own*
track is the confirmed track holding most of its detections (ties: the earliest), and
``sigma_ratio_to_single_median`` is the median over the referenced objects of their own track's final
position sigma (sqrt of the trace of its position covariance, km) over the reference's.  (The first
confirmed track matched to an object in creation order, which this used to take, can be a duplicate
or a mixed track; those are counted apart: ``details.duplicate_tracks``, ``mixed_tracks``.)
``consistent_tracks`` counts the confirmed matched tracks whose truth passes NEES <= 22.46 and
HPD <= 0.999 (:func:`~hpgm_ros.filters.metrics.is_consistent`).  Every confirmed track (not only
the referenced ones) is also held against the Cramer-Rao bound of exactly the detections it holds,
along its majority object's truth (:func:`detections_bound`; ``details.all_tracks``,
``details.all_tracks_summary``), and each reference against the bound of the detections it fused:
the same yardstick for both.
"""
from __future__ import annotations

import math
import os
import time
from collections import Counter
from typing import Any

import numpy as np

from hpgm_ros.analysis.experiment import build_config
from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import FrameModel, Site, synodic_to_eci
from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.filters.hpgm import Filter
from hpgm_ros.filters.metrics import is_consistent, step_metrics
from hpgm_ros.scenarios.multi import SITES
from hpgm_ros.scenarios.trajectories import SCENARIOS
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.catalog import Catalog, CatalogConfig
from hpgm_ros.tracking.gaussian_mode import GaussianModeConfig
from hpgm_ros.tracking.tracks import SessionTrack, TrackManagerConfig

__all__ = ["CATALOG_BENCH_KEYS", "load_sites", "load_batches", "replay_latency", "match_tracks", "run_catalog_load"]

#: The keys of ``bench catalog --json`` (its contract), in this order.
CATALOG_BENCH_KEYS = ("objects", "sites", "cadence_s", "particles", "workers", "cpu_s_per_min", "wall_s_per_min",
                   "latency_p50_s", "latency_p99_s", "keeps_up", "sigma_ratio_to_single_median",
                   "consistent_tracks", "confirmed_tracks")


def load_sites(n: int) -> dict[str, Site]:
    """``n`` sites: College Station, Teide, Siding Spring, then ``site_k`` at latitude +-30 deg,
    longitudes spread evenly from 0 deg E (height 1000 m)."""
    if n < 1:
        raise ValueError(f"need at least one site, got {n}")
    out = dict(list(SITES.items())[:n])
    for k in range(len(out), n):
        out[f"site_{k}"] = Site(30.0 if k % 2 else -30.0, -180.0 + 360.0 * k / n, 1000.0)
    return out


def load_batches(n_objects: int, sites: dict[str, Site], cadence_s: float, minutes: float, seed: int,
                 model: FrameModel, sigma_arcsec: float = 1.5):
    """``(batches, x0)``: batches ``[(t_s, site_name, [AnglesMeasurement], labels)]`` in epoch order
    (``labels[j]``: the object index of measurement j) and the truths (n_objects, 6) ECI at t = 0."""
    if n_objects < 1 or not cadence_s > 0.0 or not minutes > 0.0:
        raise ValueError("need objects >= 1, cadence_s > 0 and minutes > 0")
    rng = np.random.default_rng(seed)
    # the scenarios' synodic states at t = 0 in the model's ECI (what build_scenario(...).truth_eci(0) is)
    base = [np.asarray(synodic_to_eci(SCENARIOS[name].orbit()[0][None], 0.0, model), dtype=float).reshape(6)
            for name in ("nrho", "butterfly", "l2")]
    x0 = np.array([base[i % 3] for i in range(n_objects)], dtype=float)
    x0[:, :3] += rng.normal(0.0, 3000.0, (n_objects, 3))
    x0[:, 3:] += rng.normal(0.0, 0.005, (n_objects, 3))
    n_epochs = max(1, int(math.floor(60.0 * minutes / cadence_s + 1e-9)))
    names = list(sites)
    epochs = sorted((cadence_s * k + cadence_s * j / len(names), name)
                    for k in range(n_epochs) for j, name in enumerate(names))
    sig = sigma_arcsec * ARCSEC_RAD
    out, x, t = [], x0.copy(), 0.0
    for t_s, name in epochs:
        if t_s != t:
            x, t = propagate_eci(x, t, t_s, model).states_eci, t_s
        site = sites[name]
        z = AzElModel(site, model).predict(x, t_s) + rng.normal(0.0, sig, (n_objects, 2))
        z[:, 0] %= 2.0 * math.pi
        perm = rng.permutation(n_objects)
        ms = [AnglesMeasurement(t_s, z[i], np.array((sig, sig)), site=site) for i in perm]
        out.append((t_s, name, ms, [int(i) for i in perm]))
    return out, x0


def replay_latency(arrivals: np.ndarray, costs: np.ndarray) -> np.ndarray:
    """Latency of each batch (s) with one worker: start = max(arrival, previous end)."""
    end = -math.inf
    lat = np.empty(len(costs))
    for k, (a, c) in enumerate(zip(arrivals, costs, strict=True)):
        end = max(a, end) + c
        lat[k] = end - a
    return lat


def match_tracks(track_ids, track_labels: dict) -> dict:
    """Which confirmed track is each object's own, and how many are not.

    ``track_ids``: the confirmed tracks in creation order; ``track_labels``: track id -> Counter of
    the object labels of the detections it took.  Returns ``own`` (object -> the id of the track
    holding most of its detections; ties: the earliest), ``duplicate_tracks`` (tracks that are not
    their majority object's own track), ``mixed_tracks`` (tracks that took detections of more than
    one object) and ``foreign_detections`` (detections a track took of objects other than its
    majority object)."""
    best: dict[int, tuple[int, str]] = {}
    for tid in track_ids:
        for lab, n in sorted(track_labels.get(tid, Counter()).items()):
            if n > best.get(lab, (0, ""))[0]:
                best[lab] = (n, tid)
    own = {lab: tid for lab, (_n, tid) in best.items()}
    dup = mixed = foreign = 0
    for tid in track_ids:
        cnt = track_labels.get(tid)
        if not cnt:
            continue
        lab = cnt.most_common(1)[0][0]
        f = sum(cnt.values()) - cnt[lab]
        foreign += f
        mixed += f > 0
        dup += own.get(lab) != tid
    return {"own": own, "duplicate_tracks": dup, "mixed_tracks": mixed, "foreign_detections": foreign}


def _truth_at(x0: np.ndarray, t_s: float, model) -> np.ndarray:
    return x0 if t_s == 0.0 else propagate_eci(x0, 0.0, t_s, model).states_eci


def _sigma_km(st) -> float:
    _, cov = st.mixture.moment_match()
    return float(math.sqrt(max(float(np.trace(cov[:3, :3])), 0.0)))


def truth_grid(x0: np.ndarray, epochs, model) -> tuple[np.ndarray, np.ndarray]:
    """``(X, PHI)``: every object's true state at each of ``epochs`` (ascending, s; X (E, N, 6), ECI km,
    km/s) and its state transition matrix from t = 0 (PHI (E, N, 6, 6)), all objects propagated together
    interval by interval along the truth."""
    x = np.asarray(x0, dtype=float)
    n = x.shape[0]
    X, PHI = np.empty((len(epochs), n, 6)), np.empty((len(epochs), n, 6, 6))
    phi, t = np.broadcast_to(np.eye(6), (n, 6, 6)).copy(), 0.0
    for k, te in enumerate(epochs):
        if float(te) != t:
            p = propagate_eci(x, t, float(te), model, stm=True)
            if not np.all(p.ok) or p.stm_eci is None:
                raise RuntimeError(f"truth propagation failed between {t} s and {te} s")
            x, phi, t = p.states_eci, p.stm_eci @ phi, float(te)
        X[k], PHI[k] = x, phi
    return X, PHI


def detections_bound(lab: int, idx: list[int], ms: list, k_end: int, X: np.ndarray, PHI: np.ndarray,
                     epochs: np.ndarray, sensor: AzElModel, prior_box) -> np.ndarray:
    """The Cramer-Rao bound (ECI km, km/s, 6 x 6) at ``epochs[k_end]`` of object ``lab`` given the
    detections ``ms`` (their epochs ``epochs[idx]``, sites and sigmas): the Fisher information of
    each along the truth (``X``, ``PHI`` of :func:`truth_grid`), summed, plus ``prior_box``'s
    ``diag(12 / width^2)`` at the first detection's epoch (:mod:`hpgm_ros.analysis.crlb`, as
    ``experiment``'s bound).  The batch posterior of exactly those detections, evaluated at the truth."""
    idx_a = np.asarray(idx, dtype=int)
    M = np.zeros((6, 6))
    sites = [m.site for m in ms]
    for site in dict.fromkeys(sites):
        sel = np.array([s == site for s in sites])
        k = idx_a[sel]
        H = sensor.for_site(site).jacobian(X[k, lab], epochs[k]).reshape(-1, 2, 6)
        Rinv = np.stack([np.diag(1.0 / np.asarray(m.sigma_rad, dtype=float) ** 2)
                         for m, s in zip(ms, sel, strict=True) if s])
        HP = H @ PHI[k, lab]                                        # d(angles_j) / d x(0)
        M += np.einsum("kai,kab,kbj->ij", HP, Rinv, HP)
    if prior_box is not None:
        F = PHI[int(idx_a.min()), lab]                              # x(t_first) = F x(0)
        M += F.T @ np.diag(12.0 / (prior_box.hi - prior_box.lo) ** 2) @ F
    F = PHI[k_end, lab]
    P = F @ _inverse_information(0.5 * (M + M.T)) @ F.T
    return 0.5 * (P + P.T)


def _inverse_information(M: np.ndarray) -> np.ndarray:
    """Inverse of a 6 x 6 information matrix through its correlation scaling (its entries span
    1e-11 km^-2 to 1e3 s^2/km^2); ValueError when it is not positive definite."""
    d = np.sqrt(np.diag(M))
    if not (np.all(np.isfinite(d)) and np.all(d > 0.0)):
        raise ValueError("information matrix with a non-positive diagonal")
    L = np.linalg.cholesky(M / np.outer(d, d))   # LinAlgError when not positive definite
    Li = np.linalg.solve(L, np.eye(M.shape[0]))
    return (Li.T @ Li) / np.outer(d, d)


def _bound_figures(cov: np.ndarray, bound: np.ndarray) -> dict:
    """A track's covariance against its detections' bound: position sigma ratio (sqrt of the traces),
    the per-axis sigma ratios' range (6 ECI axes) and the smallest generalised eigenvalue."""
    from hpgm_ros.analysis.experiment import cov_ratio_to_batch

    axes = np.sqrt(np.diag(cov) / np.diag(bound))
    return {"sigma_to_crlb": float(math.sqrt(np.trace(cov[:3, :3]) / np.trace(bound[:3, :3]))),
            "axis_ratio_min": float(axes.min()), "axis_ratio_max": float(axes.max()),
            "cov_ratio_to_batch_min": float(cov_ratio_to_batch(cov, bound))}


def _summary(values, tol: float = 0.05) -> dict:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()),
            "outside_5pct": int(np.sum(np.abs(v - 1.0) > tol))}


def _in_gaussian_mode(est_tr) -> bool:
    """The track's estimate is a Gaussian-mode one (its filter says so; False for a particle filter)."""
    is_gauss = getattr(est_tr.filter, "is_gaussian_state", None)
    st = est_tr.state
    return bool(is_gauss is not None and st.mixture is not None and is_gauss(st))


def _load_average() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def run_catalog_load(n_objects: int, n_sites: int, cadence_s: float, minutes: float, *, particles: int,
                     method: str = "hpgm-refine", seed: int = 1, executor=None,
                     gaussian: GaussianModeConfig | None = None, warmup_min: float | None = None,
                     reference_objects: int = 10, predict_particles: int = 1000,
                     metric_samples: int = 2000, progress=None, manager: dict | None = None) -> dict:
    """Run the load (module docstring); returns the :data:`CATALOG_BENCH_KEYS` and ``details``.

    ``gaussian``: the tracks' Gaussian mode (None: the catalog's default); ``warmup_min``: minutes
    left out of the steady state (None: a third of ``minutes``, at most 10); ``reference_objects``:
    objects run single-target for the accuracy ratio (0: none, the ratio is NaN; -1: all);
    ``manager``: :class:`~hpgm_ros.tracking.tracks.TrackManagerConfig` fields other than the defaults
    (e.g. ``{"pending_births": 0}``: refused births dropped, as before the pending-births queue).
    """
    model = FrameModel()
    sites = load_sites(n_sites)
    batches, x0 = load_batches(n_objects, sites, cadence_s, minutes, seed, model)
    cfg = build_config(method, particles, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
    g = GaussianModeConfig() if gaussian is None else gaussian
    ccfg = CatalogConfig(manager=TrackManagerConfig(**{"min_elevation_deg": -90.0, **(manager or {})}),
                         predict_particles=predict_particles,
                         gaussian=g)
    cat = Catalog(cfg, model, sites, config=ccfg, seed=np.random.SeedSequence(seed).spawn(3)[0], executor=executor)
    workers = int(getattr(executor, "workers", 1)) if executor is not None else 1
    remote_cpu = getattr(executor, "cpu_s", None)
    by_worker = getattr(executor, "cpu_by_worker", None)
    worker_last: dict = {}
    if by_worker is not None:
        def remote_cpu() -> float:   # noqa: F811 - the sum, remembering each worker's share
            nonlocal worker_last
            worker_last = by_worker()
            return float(sum(worker_last.values()))
    worker_total: dict = {}
    cpu, wall, arrivals, local_cpu, critical = [], [], [], [], []
    track_labels: dict[str, Counter] = {}
    first_taken: dict[tuple, float] = {}   # (track id, object) -> epoch (s) of the first detection taken
    load_before = _load_average()
    labels_of: dict[int, tuple[float, list]] = {}   # manager batch number -> (epoch, labels)
    for t_s, _name, ms, labels in batches:
        r0 = remote_cpu() if remote_cpu is not None else 0.0
        before = dict(worker_last)
        c0, w0 = time.process_time(), time.perf_counter()
        for m in ms:
            cat.submit(m)
        res = cat.flush()
        w = time.perf_counter() - w0
        lc = time.process_time() - c0
        c = lc + ((remote_cpu() - r0) if remote_cpu is not None else 0.0)
        shares = {a: v - before.get(a, 0.0) for a, v in worker_last.items()}
        for a, v in shares.items():
            worker_total[a] = worker_total.get(a, 0.0) + v
        # this process then the busiest worker: the batch's cost with one core per process
        critical.append(lc + (max(shares.values()) if shares else c - lc))
        local_cpu.append(lc)
        cpu.append(c)
        wall.append(w)
        arrivals.append(t_s)
        for r in res:
            labels_of[r.report.update] = (float(t_s), labels)
            for j, tid in enumerate(r.report.obs_track):
                if tid is not None:
                    track_labels.setdefault(tid, Counter())[labels[j]] += 1
                    first_taken.setdefault((tid, labels[j]), float(t_s))
            for kb, j, tid in r.report.late:   # earlier batches' detections: births from the queue, catch-up
                t_b, lab_b = labels_of[kb]
                track_labels.setdefault(tid, Counter())[lab_b[j]] += 1
                key = (tid, lab_b[j])
                first_taken[key] = min(first_taken.get(key, math.inf), t_b)
        if progress is not None:
            progress({"t_s": t_s, "cpu_s": c, "wall_s": w, "confirmed": len(cat.manager.live("confirmed"))})
    load_after = _load_average()
    arr, cpu_a, wall_a = np.array(arrivals), np.array(cpu), np.array(wall)
    warm = min(10.0, minutes / 3.0) if warmup_min is None else float(warmup_min)
    steady = arr >= 60.0 * warm
    if not steady.any():
        steady = np.ones_like(arr, dtype=bool)
    span_min = (arr[steady].max() - arr[steady].min() + cadence_s) / 60.0
    lat = replay_latency(arr, wall_a)
    lat_cpu = replay_latency(arr, cpu_a)
    cpu_per_min = float(cpu_a[steady].sum() / span_min)
    wall_per_min = float(wall_a[steady].sum() / span_min)

    # ---- accuracy: confirmed tracks against the truth and against single-target runs
    confirmed = cat.manager.live("confirmed")
    first_site = next(iter(sites.values()))
    sensor = AzElModel(first_site, model)
    metrics_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[1])
    n_ref = n_objects if reference_objects < 0 else min(int(reference_objects), n_objects)
    by_label: dict[int, SessionTrack] = {}   # referenced object -> its own track
    n_consistent, n_gauss = 0, 0
    n_particle_mode = n_noise = 0   # confirmed tracks ending in particle mode; with the monitor's process noise raised
    # each confirmed track's detections as it holds them now (a track rebuilt by the audit released some)
    for tr in confirmed:
        if tr.observations and all(kb in labels_of for kb, _j in tr.observations):
            track_labels[tr.id] = Counter(labels_of[kb][1][j] for kb, j in tr.observations)
            for key in [key for key in first_taken if key[0] == tr.id]:
                del first_taken[key]
            for kb, j in tr.observations:
                key = (tr.id, labels_of[kb][1][j])
                first_taken[key] = min(first_taken.get(key, math.inf), labels_of[kb][0])
    # every confirmed track against the Cramer-Rao bound of the detections it holds (along its
    # majority object's truth): a cheap independent check of each, beside the single-target references
    c_check = time.process_time()
    epochs = np.array(sorted({float(b[0]) for b in batches}))
    epoch_index = {float(t): k for k, t in enumerate(epochs)}
    X_truth, PHI_truth = truth_grid(x0, epochs, model)
    check_cpu = time.process_time() - c_check   # the truths, then each bound (the references' runs apart)
    all_tracks: list[dict] = []
    match = match_tracks([tr.id for tr in confirmed], track_labels)
    own = match["own"]
    session_of = {tr.id: SessionTrack.of(tr) for tr in confirmed}
    of_note: list[dict] = []   # confirmed tracks mixed, duplicate, in particle mode, with process noise or inconsistent
    for tr in confirmed:
        est_tr = session_of[tr.id]
        st = est_tr.state
        n_gauss += int(getattr(est_tr.filter, "n_gaussian", 0))
        mon = est_tr.session.monitor
        cnt0 = track_labels.get(tr.id) or Counter()
        note: dict[str, Any] = {"track": tr.id, "labels": {int(k): int(v) for k, v in cnt0.most_common()},
                "own": bool(cnt0) and own.get(cnt0.most_common(1)[0][0]) == tr.id,
                "gaussian_mode": _in_gaussian_mode(est_tr), "q_km2_s3": float(mon.q_km2_s3),
                "n_alarms": int(mon.n_mismatch + mon.n_maneuver), "n_withdrawn": int(mon.n_withdrawn),
                "n_quiet": int(mon.n_quiet), "n_relapse": int(mon.n_relapse),
                "refinement_suspended": bool(mon.refinement_suspended), "history": len(st.history),
                "last_verdict": None if mon.last is None else mon.last.status,
                "events": [e["event"] for e in tr.events], "consistent": None}
        n_particle_mode += not _in_gaussian_mode(est_tr)
        n_noise += est_tr.session.monitor.q_km2_s3 > 0.0
        cnt = track_labels.get(tr.id)
        if st.mixture is None or st.t_s is None or not cnt:
            continue
        lab = cnt.most_common(1)[0][0]
        truth = _truth_at(x0[lab:lab + 1], st.t_s, model)[0]
        try:
            m = step_metrics(st.mixture, st.t_s, first_site, model, metrics_rng, truth_eci=truth,
                             n_samples=metric_samples)
            n_consistent += bool(is_consistent(m.nees, m.truth_hpd))
            note["consistent"] = bool(is_consistent(m.nees, m.truth_hpd))
            note["nees"] = float(m.nees)
        except ValueError:
            pass
        if (tr.measurements and len(tr.measurements) == len(tr.observations) and float(st.t_s) in epoch_index
                and all(float(mm.t_s) in epoch_index for mm in tr.measurements)):
            c_check = time.process_time()
            try:
                bound = detections_bound(lab, [epoch_index[float(mm.t_s)] for mm in tr.measurements],
                                         list(tr.measurements), epoch_index[float(st.t_s)], X_truth, PHI_truth,
                                         epochs, sensor, cfg.prior_box)
                _, cov = st.mixture.moment_match()
                all_tracks.append({"track": tr.id, "object": int(lab), "detections": len(tr.measurements),
                                   **_bound_figures(cov, bound), "nees": note.get("nees")})
            except (ValueError, np.linalg.LinAlgError):
                pass
            check_cpu += time.process_time() - c_check
        if (len(note["labels"]) > 1 or not note["own"] or not note["gaussian_mode"] or note["q_km2_s3"] > 0.0
                or note["consistent"] is False or note["events"]):
            note["sigma_km"] = _sigma_km(st) if st.mixture is not None else None
            of_note.append(note)
    # each referenced object's own track, whichever object holds the majority of that track's detections
    # (a track can be the own track of a minority object when that object's detections went mostly to it)
    for lab in range(n_ref):
        own_tr = session_of.get(own.get(lab))
        if own_tr is not None and own_tr.state.mixture is not None and own_tr.state.t_s is not None:
            by_label[lab] = own_tr
    ratios = []
    ref_details: list[dict] = []
    ref_ss = np.random.SeedSequence(seed).spawn(3)[2]
    for lab, child in zip(range(n_ref), ref_ss.spawn(n_ref), strict=True):
        if lab not in by_label:
            continue
        est = SessionTrack(Filter(cfg, sensor), child, predict_particles=predict_particles)
        ref_ms = []   # the object's detections the reference fused
        try:
            for _t, _n, ms, labels in batches:
                if est.update(ms[labels.index(lab)]):
                    ref_ms.append(ms[labels.index(lab)])
        except (RuntimeError, ValueError, np.linalg.LinAlgError):
            continue
        if est.state.mixture is not None:
            own_tr, tid = by_label[lab], own[lab]
            sigma_km, ref_sigma_km = _sigma_km(own_tr.state), _sigma_km(est.state)
            ratios.append(sigma_km / ref_sigma_km)
            by_track = next((a for a in all_tracks if a["track"] == tid), None)
            ref_to_crlb = None
            t_ref = est.state.t_s
            try:   # the reference against the bound of the object's detections it fused
                ref_bound = detections_bound(lab, [epoch_index[float(mm.t_s)] for mm in ref_ms], ref_ms,
                                             epoch_index[float(t_ref if t_ref is not None else math.nan)],
                                             X_truth, PHI_truth, epochs, sensor, cfg.prior_box)
                ref_to_crlb = _bound_figures(est.state.mixture.moment_match()[1], ref_bound)["sigma_to_crlb"]
            except (ValueError, KeyError, IndexError, np.linalg.LinAlgError):
                pass
            ref_details.append({
                "object": lab, "track": tid, "ratio": ratios[-1],
                "sigma_km": sigma_km, "reference_sigma_km": ref_sigma_km,
                # detections of this object its own track took, of all the object's detections
                "detections_taken": int(track_labels[tid][lab]), "object_detections": len(batches),
                "track_detections": int(sum(track_labels[tid].values())),
                "first_taken_t_s": first_taken.get((tid, lab)),
                "gaussian_mode": _in_gaussian_mode(own_tr),
                "q_km2_s3": float(own_tr.session.monitor.q_km2_s3),
                "n_alarms": int(own_tr.session.monitor.n_mismatch + own_tr.session.monitor.n_maneuver),
                # the cheap all-track figure of its own track, and the reference against the bound of its detections
                "sigma_to_crlb": None if by_track is None else by_track["sigma_to_crlb"],
                "reference_sigma_to_crlb": ref_to_crlb})
    cat.close()
    nees = [a["nees"] for a in all_tracks if a["nees"] is not None]
    refs_both = [r for r in ref_details if r["sigma_to_crlb"] is not None and r["reference_sigma_to_crlb"] is not None]
    all_summary = {
        "tracks": len(all_tracks), "confirmed_tracks": len(confirmed),
        "sigma_to_crlb": _summary([a["sigma_to_crlb"] for a in all_tracks]),
        # per track its worst axis either way: how many tracks have an axis outside 1.00 +- 5 %
        "axis_ratio_min": float(min(a["axis_ratio_min"] for a in all_tracks)) if all_tracks else None,
        "axis_ratio_max": float(max(a["axis_ratio_max"] for a in all_tracks)) if all_tracks else None,
        "tracks_with_an_axis_outside_5pct": int(sum(a["axis_ratio_min"] < 0.95 or a["axis_ratio_max"] > 1.05
                                                    for a in all_tracks)),
        "cov_ratio_to_batch_min": _summary([a["cov_ratio_to_batch_min"] for a in all_tracks]),
        "nees_median": float(np.median(nees)) if nees else None, "nees_max": float(max(nees)) if nees else None,
        "nees_above_22_46": int(sum(v > 22.46 for v in nees)),
        # the yardstick: the single-target references against the bound of the object's detections (a
        # single-target run's own ratio; the track's ratio to it is ``sigma_to_crlb`` over this when the
        # track holds all of them), and the referenced tracks' own figure
        "reference_sigma_to_crlb": _summary([r["reference_sigma_to_crlb"] for r in refs_both]),
        "referenced_sigma_to_crlb": _summary([r["sigma_to_crlb"] for r in refs_both]),
        "cpu_s": float(check_cpu)}
    doc: dict[str, Any] = {
        "objects": int(n_objects), "sites": int(n_sites), "cadence_s": float(cadence_s), "particles": int(particles),
        "workers": workers, "cpu_s_per_min": cpu_per_min, "wall_s_per_min": wall_per_min,
        "latency_p50_s": float(np.percentile(lat[steady], 50)), "latency_p99_s": float(np.percentile(lat[steady], 99)),
        "keeps_up": bool(wall_per_min <= 60.0),
        "sigma_ratio_to_single_median": float(np.median(ratios)) if ratios else math.nan,
        "consistent_tracks": int(n_consistent), "confirmed_tracks": len(confirmed),
    }
    doc["details"] = {
        "method": method, "minutes": float(minutes), "warmup_min": warm, "batches": len(batches),
        "observations": int(sum(len(b[2]) for b in batches)), "tracks_started": cat.manager.n_births,
        "gaussian_mode": bool(g.enabled), "gaussian_updates": n_gauss,
        "cpu_total_s": float(cpu_a.sum()), "wall_total_s": float(wall_a.sum()),
        "local_cpu_total_s": float(sum(local_cpu)),   # this (committing) process alone
        "worker_cpu_total_s": [float(v) for _a, v in sorted(worker_total.items())],
        # per batch this process's CPU plus its busiest worker's: the cost per minute of data on an otherwise
        # idle machine with a core per process (the batch's work on the workers runs side by side)
        "cpu_critical_path_s_per_min": float(np.array(critical)[steady].sum() / span_min),
        "executor_puts": int(getattr(executor, "n_puts", 0)), "executor_fetches": int(getattr(executor, "n_fetches", 0)),
        "batch_wall_max_s": float(wall_a.max()), "batch_wall_steady_max_s": float(wall_a[steady].max()),
        "latency_max_s": float(lat.max()), "latency_last_s": float(lat[-1]),
        # the same replay from the CPU times: what an otherwise idle machine would see (one committing process)
        "latency_cpu_p50_s": float(np.percentile(lat_cpu[steady], 50)),
        "latency_cpu_p99_s": float(np.percentile(lat_cpu[steady], 99)), "latency_cpu_max_s": float(lat_cpu.max()),
        "keeps_up_cpu": bool(cpu_per_min <= 60.0 * workers),
        "batch_t_s": arr.tolist(), "batch_cpu_s": cpu_a.tolist(), "batch_wall_s": wall_a.tolist(),
        "cpu_per_observation_steady_s": float(cpu_a[steady].sum() / max(1, sum(len(b[2]) for b, s in
                                                                                zip(batches, steady, strict=True) if s))),
        "sigma_ratios": [float(r) for r in ratios], "reference_objects": n_ref,
        # referenced objects with no confirmed track of their own (left out of the median)
        "reference_objects_untracked": n_ref - len(by_label),
        # per referenced object with a ratio: its own track, the detections it took, its mode
        "reference_details": ref_details,
        # every confirmed track against the Cramer-Rao bound of the detections it holds (docs/CATALOG.md)
        "all_tracks_summary": all_summary, "all_tracks": all_tracks,
        # confirmed tracks that are not their majority object's own track (another holds more of its
        # detections), that took detections of more than one object, and those foreign detections
        "duplicate_tracks": match["duplicate_tracks"], "mixed_tracks": match["mixed_tracks"],
        "foreign_detections": match["foreign_detections"], "objects_tracked": len(own),
        "particle_mode_tracks": int(n_particle_mode), "process_noise_tracks": int(n_noise),
        # the pending-births queue (docs/CATALOG.md, "Births without loss"): births from it, earlier
        # detections its births fused (those births included), detections it dropped, left at the end
        "births_from_queue": cat.manager.n_births_from_queue, "late_detections": cat.manager.n_late_detections,
        "births_dropped": cat.manager.n_births_dropped_age + cat.manager.n_births_dropped_full,
        "births_pending_end": cat.manager.n_pending,
        "births_refused": cat.manager.n_births_refused_rate + cat.manager.n_births_refused_cap,
        # the audits of confirmed tracks: audits run, tracks rebuilt without the detections their own
        # posterior refused, those detections, confirmed tracks deleted as another's duplicate
        "audits": cat.manager.n_audits, "tracks_split": cat.manager.n_tracks_split,
        "detections_released": cat.manager.n_detections_released,
        "duplicates_deleted": cat.manager.n_duplicates_deleted, "history_rebuilt": cat.manager.n_history_rebuilt,
        "ghosts_deleted": cat.manager.n_ghosts_deleted, "detections_requeued": cat.manager.n_detections_requeued,
        # model-adequacy alarms of confirmed tracks tested against their detections / explained by one or a few
        "alarms_tested": cat.manager.n_alarms_tested, "alarms_untestable": cat.manager.n_alarms_untestable,
        "alarms_explained": cat.manager.n_alarms_explained,
        # per confirmed track that is mixed, not its object's own, in particle mode, with process noise,
        # inconsistent or with events: its object labels, mode, monitor state, consistency
        "tracks_of_note": of_note,
        # a lost worker's tracks (docs/CATALOG.md, "A lost worker"): the workers lost, each track's events
        "workers_lost": [str(a) for a in getattr(executor, "lost", ()) or ()],
        "track_events": {tr.id: list(tr.events) for tr in cat.manager.tracks if tr.events},
        "load_average_before": load_before, "load_average_after": load_after, "cpus": os.cpu_count()}
    return doc
