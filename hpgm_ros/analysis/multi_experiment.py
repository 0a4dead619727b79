"""Offline multi-target run: the multi-object scenario through association + one filter per track.

:func:`run_multi_experiment` builds :func:`hpgm_ros.scenarios.multi.build_multi_scenario`,
feeds its batches (unlabelled) to a :class:`hpgm_ros.tracking.tracks.TrackManager` whose tracks
are :class:`~hpgm_ros.tracking.tracks.SessionTrack` (one
:class:`~hpgm_ros.tracking.session.TrackingSession` per track: the loop of the single-target
``tracker`` node and ``experiment``), and scores the result with the hidden labels and the truth
(:mod:`hpgm_ros.analysis.multitarget`).

Tracker settings (beside the filter's defaults): the per-track prior box keeps the default
position half-width but bounds the ECI velocity to +-``prior_velocity_km_s`` (default 3 km/s:
cislunar objects move at most ~2.5 km/s in ECI, the scenario's at <= 1.3 km/s); with the
default +-100 km/s a track with one line of sight predicts the next one tens of degrees wide,
below any clutter density, and could not claim its second observation.  The filter's own gate
is off (the association gates).  The clutter density the association uses is the scenario's
sensor characteristic (:meth:`MultiScenario.clutter_density`), never its labels.

Randomness: the run's named streams ``tracker``, ``metrics`` and ``reference``
(:func:`hpgm_ros.astro.random.stream_seed_sequences`): the tracker (UUIDs, every track's filter
and prediction streams), the metrics (posterior draws of the final HPD) and the optional
single-target reference; the scenario draws from other names of the same parent.
"""
from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from hpgm_ros.analysis.experiment import build_config, config_dict, jsonable
from hpgm_ros.analysis.multitarget import DEFAULT_GOSPA_C_KM, DEFAULT_GOSPA_P, count_swaps, gospa, track_purity
from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import COLLEGE_STATION
from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.astro.random import stream_seed_sequences
from hpgm_ros.filters.hpgm import DEFAULT_METHOD, METHODS, Filter
from hpgm_ros.filters.metrics import is_consistent, step_metrics
from hpgm_ros.scenarios.multi import MultiScenario, build_multi_scenario
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.association import AssociationConfig
from hpgm_ros.tracking.gaussian_mode import GaussianModeConfig, GaussianModeFilter
from hpgm_ros.tracking.tracks import SessionTrack, TrackManager, TrackManagerConfig

__all__ = ["MULTI_STEP_KEYS", "run_multi_experiment"]

#: Keys of every record in ``result["steps"]`` of a multi run (one per batch).
MULTI_STEP_KEYS = ("index", "t_s", "site", "n_observations", "n_false_observations", "n_tracks_tentative",
                   "n_tracks_confirmed", "started", "confirmed", "deleted", "gospa", "runtime_s")


def _mean_position(tr, t_s: float, model, cfg) -> np.ndarray | None:
    """A track's posterior mean position (ECI km) propagated to ``t_s``."""
    st = SessionTrack.of(tr).state
    if st.mixture is None or st.t_s is None:  # (a posterior has an epoch)
        return None
    m, _ = st.mixture.moment_match()
    if st.t_s == t_s:
        return m[:3]
    prop = propagate_eci(m[None], st.t_s, t_s, model, rtol=cfg.rtol, atol=cfg.atol)
    return prop.states_eci[0, :3] if prop.ok[0] else None


def _record_history(mgr: TrackManager, t_s: float, history: dict[str, list]) -> None:
    """Append each confirmed track updated at ``t_s`` to its ``history``: ``t_s``, the posterior
    ``mean_inertial`` (6, ECI km, km/s; moment-matched mixture) and ``std_inertial`` (6)."""
    for tr in mgr.live("confirmed"):
        st = SessionTrack.of(tr).state
        if st.mixture is not None and st.t_s == t_s:
            m, P = st.mixture.moment_match()
            history.setdefault(tr.id, []).append(
                {"t_s": float(t_s), "mean_inertial": [float(v) for v in m],
                 "std_inertial": [float(v) for v in np.sqrt(np.clip(np.diag(P), 0.0, None))]})


def _truth_trajectories(sc: MultiScenario, times: list[float], labels: list[str]) -> dict:
    """``{label: {"t_s": [...], "states_inertial": [[6], ...]}}`` at the batch epochs (ECI km, km/s)."""
    t = np.asarray(times, dtype=float)
    if t.size == 0:
        return {}
    return {lab: {"t_s": t.tolist(), "states_inertial": np.asarray(sc.truth_eci(lab, t)).reshape(-1, 6).tolist()}
            for lab in labels}


def _epoch_gospa(mgr: TrackManager, sc: MultiScenario, t_s: float, known: list[str], c: float, p: float, cfg):
    tracks, est = [], []
    for tr in mgr.live("confirmed"):
        x = _mean_position(tr, t_s, sc.model, cfg)
        if x is not None:
            tracks.append(tr)
            est.append(x)
    truths = np.array([sc.truth_eci(lab, t_s)[:3] for lab in known]).reshape(-1, 3)
    g = gospa(np.array(est).reshape(-1, 3), truths, c=c, p=p)
    match = {tr.id: (known[int(j)] if j >= 0 else None) for tr, j in zip(tracks, g.assignment, strict=True)}
    return g, match


def _reference(lab, ss, batches, cfg, sensor, sc, metrics_rng, metric_samples, predict_particles, keep_state=False):
    """One tracking session over object ``lab``'s own (labelled) detections: its final metrics."""
    est = SessionTrack(Filter(cfg, sensor), ss, predict_particles=predict_particles)
    try:
        for b in batches:
            for m, l2 in zip(b.measurements, b.labels, strict=True):
                if l2 == lab:
                    est.update(m)
    except (RuntimeError, ValueError, np.linalg.LinAlgError) as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}
    st = est.state
    if st.mixture is None:
        return None
    m = step_metrics(st.mixture, st.t_s, sensor.site, sc.model, metrics_rng, sc.truth_eci(lab, st.t_s),
                     n_samples=metric_samples).as_json()
    out = {"t_s": float(st.t_s), "n_updates": int(st.n_updates), "std_enu": m["std_enu"],
           "nees": m["nees"], "truth_hpd": m["truth_hpd"], "consistent": bool(is_consistent(m["nees"], m["truth_hpd"]))}
    if keep_state:
        out["state"] = st
    return out


def run_multi_experiment(particles: int, seed: int, clutter_rate: float = 0.0, *, method: str = DEFAULT_METHOD,
                         prior_velocity_km_s: float = 3.0, config_overrides=None,
                         manager_config: TrackManagerConfig | None = None,
                         gospa_c_km: float = DEFAULT_GOSPA_C_KM, gospa_p: float = DEFAULT_GOSPA_P,
                         metric_samples: int = 5000, predict_particles: int = 1000,
                         max_batches: int | None = None, scenario: MultiScenario | None = None,
                         single_target_reference: bool = False, gaussian: GaussianModeConfig | None = None,
                         progress: Callable[[dict], None] | None = None, **scenario_kw) -> dict:
    """Run the multi-target tracker over the multi-object scenario and score it.

    Parameters
    ----------
    particles : particles per track.
    seed : scenario seed and root of the tracker / metrics streams (module docstring).
    clutter_rate : mean false detections per true detection (scenario).
    method : filter method of every track (:data:`METHODS`); default :data:`DEFAULT_METHOD`
        (hpgm-refine: H-PGM with the full-history refinement; the final tracks at the
        single-target precision, README).
    prior_velocity_km_s : ECI velocity half-width of every track's prior box (module docstring).
    config_overrides : further :class:`FilterConfig` fields.
    manager_config : confirmation / deletion / association settings (default
        :class:`TrackManagerConfig`).
    gospa_c_km, gospa_p : GOSPA cut-off (km) and order (alpha = 2).
    metric_samples : posterior draws of the final NEES/HPD metrics per track.
    predict_particles : particles propagated per track for its predicted measurement density.
    max_batches : use only the first batches (tests).
    scenario : an already built multi scenario; else built with ``seed``, ``clutter_rate`` and
        ``scenario_kw`` (:func:`build_multi_scenario`).
    single_target_reference : also run, per object, one tracking session of the same configuration over
        that object's own (labelled) detections, no association: ``single_target`` (label ->
        ``final`` as in ``tracks``), the precision a perfect association would give; with
        ``paired``: the same run on the random streams of the track matched to the object (it
        differs from that track only through the association; ``identical_to_track``: the final
        means are bit-identical).
    gaussian : every track's Gaussian mode (:mod:`hpgm_ros.tracking.gaussian_mode`; None or
        ``enabled=False``: particles throughout); the single-target reference runs never use it
        (particles throughout: the precision the Gaussian mode must keep). ``n_gaussian_updates``
        counts the Gaussian-mode updates over every track; ``tracker_cpu_s`` is the CPU time (this
        process) of the tracker's batches (association and track updates, not the scoring).

    Returns
    -------
    dict (JSON-ready; km, km/s, s)
        Today's experiment keys (``scenario`` "multi", ``method``, ``particles``, ``seed``,
        ``fuse`` [], ``n_observations``, ``config``, ``bounds`` None, ``steps`` (one record per
        batch, keys :data:`MULTI_STEP_KEYS`), ``final`` (the last step), ``failed_at_step``,
        ``error``, ``first_inconsistent_step`` (None), ``total_runtime_s``) and:
        ``tracks``: per track confirmed and alive at the end: ``id`` (UUID), ``truth_label``
        (the truth its final GOSPA assignment matched, None if none within ``c``),
        ``majority_label`` / ``purity`` (of the observations it took), ``confirmed_at_update``
        (1-based batch), ``confirmed_at_t_s``, ``created_at_update``, ``n_associated``,
        ``swaps``, ``final`` (``t_s`` of its last update, ``std_enu`` (6, College Station ENU
        axes), ``std_inertial``, ``nees``, ``truth_hpd``, ``consistent``, ``error_enu``, against
        its ``truth_label``'s truth at that epoch; None without a truth label);
        ``false_tracks`` (count of tracks ever confirmed whose majority label is a false
        detection), ``false_track_ids``, ``swaps`` (total over every track ever confirmed,
        from the observation labels), ``gospa_swaps`` (from the per-epoch GOSPA matches),
        ``missed_objects`` (labels no live confirmed track matches at the end),
        ``duplicate_tracks`` (live confirmed tracks matched to no truth whose majority label is
        an object), ``time_to_confirm_s`` (label -> s from first detection to the confirmation
        of the first track it matched, None if never), ``gospa`` (list over batches of
        ``{update, t_s, distance, localisation, missed, false, n_missed, n_false, c, p,
        alpha}``, the truth set being the objects detected so far), ``gospa_params``
        (``{c_km, p, alpha}``), ``n_tracks_started``, ``deleted`` (reason -> count),
        ``clutter_rate``, ``objects``, ``sites``; per track ``history`` (one record per batch
        that updated it once confirmed: ``t_s``, ``mean_inertial`` (6), ``std_inertial`` (6), ECI km,
        km/s) and ``truth_trajectories`` (label -> ``t_s``, ``states_inertial`` at the batch epochs of
        the objects detected).
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    t_total = time.perf_counter()
    sc = scenario if scenario is not None else build_multi_scenario(seed=int(seed), clutter_rate=clutter_rate,
                                                                    **scenario_kw)
    overrides = dict(config_overrides or {})
    overrides.setdefault("prior_velocity_km_s", float(prior_velocity_km_s))
    overrides.setdefault("gate_probability", 0.0)
    cfg = build_config(method, particles, (), overrides)
    sensor = AzElModel(COLLEGE_STATION, sc.model, sigma_rad=sc.noise_arcsec * ARCSEC_RAD)
    ss = stream_seed_sequences(int(seed))  # one parent for the scenario's and the tracker's streams
    tracker_ss, metrics_ss, reference_ss = ss["tracker"], ss["metrics"], ss["reference"]
    metrics_rng = np.random.default_rng(metrics_ss)
    mcfg = manager_config or TrackManagerConfig(association=AssociationConfig())

    made: list = []

    def factory(track_id, ss):
        if gaussian is not None and gaussian.enabled:
            filt = GaussianModeFilter(cfg, sensor, gaussian=gaussian)
            made.append(filt)
        else:
            filt = Filter(cfg, sensor)
        return SessionTrack(filt, ss, predict_particles=predict_particles)

    mgr = TrackManager(factory, mcfg, tracker_ss)
    batches = sc.batches[:max_batches] if max_batches else sc.batches
    obs_labels: dict[str, list] = {}
    obs_label_epochs: list[dict] = []
    gospa_matches: list[dict] = []
    gospa_list: list[dict] = []
    steps: list[dict] = []
    known: list[str] = []
    confirm_t: dict[str, float] = {}
    first_det = {}
    history: dict[str, list] = {}
    failed_at, error = None, None
    tracker_cpu = 0.0
    labels_of: dict[int, Any] = {}   # manager batch number -> the batch's hidden labels
    for b in batches:
        t0 = time.perf_counter()
        for lab in b.labels:
            if lab is not None and lab not in known:
                known.append(lab)
                first_det[lab] = b.t_s
        dens = sc.clutter_density(np.array([m.el_rad for m in b.measurements]))
        c0 = time.process_time()
        try:
            rep = mgr.process(b.measurements, b.t_s, b.site, clutter_density=dens)
        except (RuntimeError, ValueError, np.linalg.LinAlgError) as exc:   # a bug, not a lost track
            failed_at, error = b.index + 1, f"{type(exc).__name__}: {exc}"
            break
        tracker_cpu += time.process_time() - c0
        step_lab = {}
        labels_of[rep.update] = b.labels
        for i, tid in enumerate(rep.obs_track):
            if tid is not None:
                obs_labels.setdefault(tid, []).append(b.labels[i])
                step_lab[tid] = b.labels[i]
        for kb, i, tid in rep.late:   # earlier batches' detections taken now (the pending-births queue)
            obs_labels.setdefault(tid, []).append(labels_of[kb][i])
        obs_label_epochs.append(step_lab)
        for tid in rep.confirmed:
            confirm_t[tid] = b.t_s
        _record_history(mgr, b.t_s, history)
        g, match = _epoch_gospa(mgr, sc, b.t_s, known, gospa_c_km, gospa_p, cfg)
        gospa_matches.append(match)
        grec = {"update": rep.update, "t_s": b.t_s, **g.as_dict()}
        gospa_list.append(grec)
        rec = {"index": rep.update, "t_s": b.t_s, "site": b.site_name, "n_observations": len(b.measurements),
               "n_false_observations": len(b.measurements) - b.n_true,
               "n_tracks_tentative": len(mgr.live("tentative")), "n_tracks_confirmed": len(mgr.live("confirmed")),
               "started": list(rep.started), "confirmed": list(rep.confirmed), "deleted": list(rep.deleted),
               "gospa": grec, "runtime_s": time.perf_counter() - t0}
        steps.append(rec)
        if progress is not None:
            progress(rec)

    # ---- scoring with the hidden labels and the truth
    ever_confirmed = [tr for tr in mgr.tracks if tr.confirmed_at_update is not None]
    obs_swaps, obs_swaps_per = count_swaps(
        [{tid: lab} for ep in obs_label_epochs for tid, lab in ep.items()
         if any(tr.id == tid for tr in ever_confirmed)])
    g_swaps, _ = count_swaps(gospa_matches)
    final_match = gospa_matches[-1] if gospa_matches else {}
    false_ids = [tr.id for tr in ever_confirmed if track_purity(obs_labels.get(tr.id, []))[0] is None]
    tracks_out, matched_labels, duplicates = [], set(), 0
    for tr in mgr.live("confirmed"):
        lab = final_match.get(tr.id)
        maj, purity = track_purity(obs_labels.get(tr.id, []))
        st = SessionTrack.of(tr).state
        final = None
        if lab is not None:
            matched_labels.add(lab)
            # a confirmed track has a posterior: its hits needed predictions (FilterState.mixture)
            assert st.mixture is not None and st.t_s is not None
            truth = sc.truth_eci(lab, st.t_s)
            try:
                m = step_metrics(st.mixture, st.t_s, sensor.site, sc.model, metrics_rng, truth,
                                 n_samples=metric_samples).as_json()
                final = {"t_s": float(st.t_s), "std_enu": m["std_enu"], "std_inertial": m["std_inertial"],
                         "nees": m["nees"], "truth_hpd": m["truth_hpd"], "error_enu": m["error_enu"],
                         "consistent": bool(is_consistent(m["nees"], m["truth_hpd"]))}
            except ValueError as exc:
                final = {"t_s": float(st.t_s), "metrics_error": f"{type(exc).__name__}: {exc}"}
        elif maj is not None:
            duplicates += 1
        tracks_out.append({"id": tr.id, "truth_label": lab, "majority_label": maj, "purity": purity,
                           "created_at_update": tr.created_at_update, "confirmed_at_update": tr.confirmed_at_update,
                           "confirmed_at_t_s": confirm_t.get(tr.id), "n_associated": tr.n_associated,
                           "swaps": obs_swaps_per.get(tr.id, 0), "final": final,
                           "monitor": (SessionTrack.of(tr).session.monitor_status()
                                       if getattr(tr.estimator, "session", None) is not None else None),
                           "history": history.get(tr.id, []), "events": list(tr.events)})
    # time to confirm: first confirmed track that any epoch's GOSPA matched to the object
    ttc: dict = {lab: None for lab in sc.labels}
    for lab in sc.labels:
        cands = [confirm_t[tid] for ep in gospa_matches for tid, l2 in ep.items() if l2 == lab and tid in confirm_t]
        if cands and lab in first_det:
            ttc[lab] = float(min(cands) - first_det[lab])
    single = None
    if single_target_reference:
        # the streams of the track matched to each object at the end: a paired run with them
        # differs from the track only through the association (same filter draws)
        paired = {}
        for tr in mgr.live("confirmed"):
            lab = final_match.get(tr.id)
            if lab is not None:
                sd = SessionTrack.of(tr).seed
                paired[lab] = (tr, np.random.SeedSequence(sd.entropy, spawn_key=sd.spawn_key, pool_size=sd.pool_size))
        single = {}
        for lab, lab_ss in zip(sc.labels, reference_ss.spawn(len(sc.labels)), strict=True):
            single[lab] = _reference(lab, lab_ss, batches, cfg, sensor, sc, metrics_rng, metric_samples, predict_particles)
            if lab in paired and single[lab] is not None and "error" not in single[lab]:
                tr, pss = paired[lab]
                ref = _reference(lab, pss, batches, cfg, sensor, sc, metrics_rng, metric_samples, predict_particles,
                                 keep_state=True)
                if ref is not None and "error" not in ref:
                    mine = SessionTrack.of(tr).state
                    rst = ref.pop("state")
                    ref["identical_to_track"] = bool(
                        mine.mixture is not None and rst.t_s == mine.t_s
                        and np.array_equal(rst.mixture.moment_match()[0], mine.mixture.moment_match()[0]))
                single[lab]["paired"] = ref
    deleted: dict = {}
    for tr in mgr.tracks:
        if tr.deleted_reason:
            deleted[tr.deleted_reason] = deleted.get(tr.deleted_reason, 0) + 1
    n_obs = sum(len(b.measurements) for b in batches)
    return {
        "scenario": "multi", "method": method, "particles": int(particles), "seed": int(seed), "fuse": [],
        "n_observations": n_obs, "config": config_dict(cfg), "bounds": None, "steps": steps,
        "final": steps[-1] if steps else None, "failed_at_step": failed_at, "error": error,
        "first_inconsistent_step": None,
        "tracks": tracks_out, "false_tracks": len(false_ids), "false_track_ids": false_ids,
        "swaps": int(obs_swaps), "gospa_swaps": int(g_swaps),
        "missed_objects": [lab for lab in sc.labels if lab not in matched_labels],
        "duplicate_tracks": duplicates, "time_to_confirm_s": ttc,
        "gospa": gospa_list, "gospa_params": {"c_km": float(gospa_c_km), "p": float(gospa_p), "alpha": 2.0},
        "n_tracks_started": len(mgr.tracks), "deleted": deleted,
        "clutter_rate": float(sc.clutter_rate), "objects": list(sc.labels), "sites": list(sc.sites),
        "manager_config": jsonable(mcfg), "single_target": single,
        "truth_trajectories": _truth_trajectories(sc, [b.t_s for b in batches[:len(steps)]], known),
        "n_gaussian_updates": int(sum(f.n_gaussian for f in made)), "tracker_cpu_s": tracker_cpu,
        "total_runtime_s": time.perf_counter() - t_total,
    }
