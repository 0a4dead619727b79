"""The track report: one self-contained HTML page (plotly) of a run, a track, a catalog or a study.

:func:`write_report` reads the JSON documents the offline commands write, recognised by content
(:func:`classify`):

* ``experiment --json`` (a single-target run: ``steps``, ``snapshots``), and ``experiment
  --scenario multi --json`` (the catalog run: ``tracks``, each with its ``history``);
* ``track --json`` (``n_used``, ...), with the mixture JSON it names (``mixture``; or given
  beside it: schema ``hpgm_ros.mixture/1``, :func:`hpgm_ros.formats.odm.write_mixture_json`);
  ``residuals`` / ``predictions`` / ``ephemeris`` when the track document has them;
* ``study --json`` (``meta``, ``runs``, ``summary``).

and writes one HTML file with plotly's JavaScript inlined (``include_plotlyjs=True``): it opens
with no network.  Per section (one per input; a track and its mixture are one section):

* the Earth-Moon system in 3-D, ECI / GCRS km (Earth and Moon spheres to scale and marked; the
  Moon of the run's frame model: the paper's circular CR3BP Moon for ``frames: paper``, the JPL
  DE421 Moon for ``frames: iers``), the truth (when known), the posterior mean per update, the
  particle cloud and the mixture's 3-sigma position ellipsoids at the chosen updates (first,
  middle, last by default); then the same clouds and ellipsoids around the truth (or the mean);
* the posterior sigma beside the Cramer-Rao bound per site ENU axis over the updates;
* NEES and the truth's HPD level per update with their gates (22.46: chi-square(6) 99.9 %; 0.999);
* residuals per site and per observation (RA cos Dec, Dec, arcsec) with the observations the fit
  did not use marked, and the predictions' observed minus predicted with their 1-sigma;
* the catalog: every track's estimated trajectory and every object's truth in one scene, GOSPA per
  batch, a table of the tracks; a study: its summary table, final sigma/CRLB and NEES/HPD per run.

plotly is imported when a report is made (``plotly==7.1.0``, requirements.txt), never by the rest
of the core.  Nothing here changes a number: the page only draws what the documents hold (the
particles of a track report are drawn from its mixture with a seeded generator and say so).
"""
from __future__ import annotations

import datetime as _dt
import html
import json
import pathlib
import re
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from hpgm_ros.astro.constants import EARTH_MOON
from hpgm_ros.astro.protocols import Frames
from hpgm_ros.filters.metrics import NEES_999_6DOF

__all__ = ["NEES_GATE", "HPD_GATE", "Section", "classify", "load_documents", "sections_of", "render_html",
           "write_report"]

#: The consistency gates drawn on the NEES and HPD panels (filters.metrics.is_consistent).
NEES_GATE = 22.46
HPD_GATE = 0.999
MIXTURE_SCHEMA = "hpgm_ros.mixture/1"
#: Mixture components drawn per snapshot (the heaviest), and particles per cloud (a subsample).
MAX_ELLIPSOIDS = 12
MAX_PARTICLES = 1500
_ENU = ("E", "N", "U", "vE", "vN", "vU")
_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22")


# ------------------------------------------------------------------------------------------ inputs
def classify(doc) -> str:
    """``experiment`` | ``multi`` | ``track`` | ``mixture`` | ``study`` | ``unknown`` by content."""
    if not isinstance(doc, dict):
        return "unknown"
    if doc.get("schema") == MIXTURE_SCHEMA:
        return "mixture"
    if "summary" in doc and "runs" in doc and "meta" in doc:
        return "study"
    if "tracks" in doc and "steps" in doc:
        return "multi"
    if "steps" in doc and "scenario" in doc:
        return "experiment"
    if "n_used" in doc or "residuals" in doc:
        return "track"
    return "unknown"


def load_documents(paths: Iterable[str]) -> list[tuple[str, dict]]:
    """``(path, document)`` per JSON file; ValueError naming the file that is not a known document."""
    out = []
    for p in paths:
        from hpgm_ros.fileio import read_text_capped

        text = read_text_capped(p)  # a regular file of at most 64 MiB (a FIFO or /dev/zero is refused)
        try:
            doc = json.loads(text)
        except json.JSONDecodeError:
            lines = [ln for ln in text.splitlines() if ln.strip()]   # `track --json` may follow other output
            try:
                doc = json.loads(lines[-1]) if lines else None
            except json.JSONDecodeError:
                raise ValueError(f"{p}: not JSON") from None
        if classify(doc) == "unknown":
            raise ValueError(f"{p}: not an experiment, track, mixture or study JSON document")
        out.append((str(p), doc))
    return out


@dataclass
class Snapshot:
    """One chosen update: ``particles`` (P, 3) ECI km or None, the mixture (``weights`` (K,),
    ``means`` (K, 6), ``covs`` (K, 6, 6)) or None, the ``truth`` (6) or None; ``source`` says where
    the particles come from."""

    label: str
    t_s: float
    particles: np.ndarray | None = None
    weights: np.ndarray | None = None
    means: np.ndarray | None = None
    covs: np.ndarray | None = None
    truth: np.ndarray | None = None
    source: str = ""


@dataclass
class TrackLine:
    """A trajectory drawn in the scene: ``t_s`` (M,), ``states`` (M, >= 3) ECI km."""

    name: str
    t_s: np.ndarray
    states: np.ndarray
    kind: str = "estimate"   # estimate | truth


@dataclass
class Section:
    """What one section of the page draws (all arrays ECI km, km/s; NaN where a value is missing)."""

    title: str
    kind: str
    frames: str = "paper"
    epoch_utc: _dt.datetime | None = None
    meta: list = field(default_factory=list)               # (key, value) rows
    t_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    labels: list = field(default_factory=list)              # update labels for hovers
    std_enu: np.ndarray | None = None                      # (M, 6)
    crlb_std_enu: np.ndarray | None = None                 # (M, 6)
    std_inertial: np.ndarray | None = None                 # (M, 6)
    nees: np.ndarray | None = None
    hpd: np.ndarray | None = None
    lines: list = field(default_factory=list)              # TrackLine
    snapshots: list = field(default_factory=list)          # Snapshot
    residuals: list = field(default_factory=list)
    predictions: list = field(default_factory=list)
    ephemeris: list = field(default_factory=list)
    gospa: list = field(default_factory=list)
    tables: list = field(default_factory=list)             # (caption, header, rows)
    study: dict | None = None
    notes: list = field(default_factory=list)


def _arr(rows, width: int = 6) -> np.ndarray:
    """(M, width) float array from a list of lists / None (None -> NaN row)."""
    out = np.full((len(rows), width), np.nan)
    for i, r in enumerate(rows):
        if r is not None:
            out[i] = [np.nan if v is None else float(v) for v in list(r)[:width]]
    return out


def _vec(values) -> np.ndarray:
    return np.array([np.nan if v is None else float(v) for v in values], dtype=float)


def _parse_epoch(text) -> _dt.datetime | None:
    if not text:
        return None
    try:
        t = _dt.datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    except ValueError:
        return None
    return t if t.tzinfo else t.replace(tzinfo=_dt.timezone.utc)


def _choose(n: int, wanted: Sequence[int] | None) -> list[int]:
    """0-based indices of the chosen updates: ``wanted`` (1-based, negative from the end) or first,
    middle, last."""
    if n == 0:
        return []
    if wanted:
        idx = [(w - 1) if w > 0 else n + w for w in wanted]
        return sorted({i for i in idx if 0 <= i < n})
    return sorted({0, (n - 1) // 2, n - 1})


def _experiment_section(path: str, doc: dict, updates: Sequence[int] | None) -> Section:
    steps = doc.get("steps") or []
    title = (f"experiment: {doc.get('scenario')} / {doc.get('method')}, {doc.get('particles')} particles, "
             f"seed {doc.get('seed')}")
    s = Section(title=title, kind="experiment", frames=doc.get("frames") or "paper",
                epoch_utc=_parse_epoch(doc.get("epoch_utc")))
    final = doc.get("final") or {}
    s.meta = [("file", path), ("scenario", doc.get("scenario")), ("method", doc.get("method")),
              ("particles", doc.get("particles")), ("seed", doc.get("seed")), ("frames", s.frames),
              ("dynamics", f"{doc.get('dynamics', 'cr3bp')} (truth {doc.get('truth_dynamics', 'cr3bp')})"),
              ("epoch (UTC)", doc.get("epoch_utc")), ("observations", doc.get("n_observations")),
              ("updates recorded", len(steps)),
              ("final consistent (NEES <= 22.46, HPD <= 0.999)", final.get("consistent")),
              ("failed at update", doc.get("failed_at_step")), ("error", doc.get("error"))]
    s.t_s = _vec([st.get("t_s") for st in steps])
    s.labels = [f"update {st.get('index')} ({st.get('stage')})" for st in steps]
    s.std_enu = _arr([st.get("std_enu") for st in steps])
    s.crlb_std_enu = _arr([st.get("crlb_std_enu") for st in steps])
    s.std_inertial = _arr([st.get("std_inertial") for st in steps])
    s.nees = _vec([st.get("nees") for st in steps])
    s.hpd = _vec([st.get("truth_hpd") for st in steps])
    mean = _arr([st.get("mean_inertial") for st in steps])
    truth = _arr([st.get("truth_inertial") for st in steps])
    err = _arr([st.get("error_inertial") for st in steps])
    if np.all(np.isnan(mean)) and not np.all(np.isnan(truth)):   # older files: mean = truth + error
        mean = truth + err
    snaps = doc.get("snapshots") or {}
    snap_truth = {k: v.get("truth") for k, v in snaps.items()}
    if np.all(np.isnan(truth)) and snap_truth:
        s.notes.append("this run file has no per-update truth (older format): the truth is drawn at the "
                       "snapshot updates only")
    if not np.all(np.isnan(truth)):
        s.lines.append(TrackLine("truth", s.t_s, truth, "truth"))
    if not np.all(np.isnan(mean)):
        s.lines.append(TrackLine("posterior mean per update", s.t_s, mean))
    for key in sorted(snaps, key=int):
        sn = snaps[key]
        post = sn.get("posterior")
        s.snapshots.append(Snapshot(
            label=f"update {key}", t_s=float(sn["t_s"]),
            particles=np.asarray(post, dtype=float)[:, :3] if post else None,
            weights=np.asarray(sn["weights"], float) if sn.get("weights") else None,
            means=np.asarray(sn["means"], float) if sn.get("means") else None,
            covs=np.asarray(sn["covs"], float) if sn.get("covs") else None,
            truth=np.asarray(sn["truth"], float) if sn.get("truth") else None,
            source="posterior particles (a subsample of the filter's ensemble)"))
    if not s.snapshots and steps:
        s.notes.append("no particle snapshots in this run file (run `experiment --report` or pass "
                       "snapshot_steps to run_experiment): the clouds and ellipsoids are not drawn")
    del updates  # the snapshot updates were chosen when the run was made
    return s


def _mixture_arrays(rec: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = np.asarray(rec["weights"], float).reshape(-1)
    return w, np.asarray(rec["means"], float).reshape(w.size, 6), np.asarray(rec["covs"], float).reshape(w.size, 6, 6)


def _moments(w, mu, P) -> tuple[np.ndarray, np.ndarray]:
    w = w / w.sum()
    m = w @ mu
    d = mu - m
    return m, np.einsum("k,kij->ij", w, P) + np.einsum("k,ki,kj->ij", w, d, d)


def _sample_mixture(w, mu, P, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` draws of the mixture's position (3) marginal."""
    w = w / w.sum()
    counts = rng.multinomial(n, w)
    out = []
    for k, c in enumerate(counts):
        if c:
            cov = 0.5 * (P[k, :3, :3] + P[k, :3, :3].T)
            vals, vecs = np.linalg.eigh(cov)
            L = vecs * np.sqrt(np.clip(vals, 0.0, None))
            out.append(mu[k, :3] + rng.standard_normal((c, 3)) @ L.T)
    return np.concatenate(out) if out else np.empty((0, 3))


def _utc_seconds(epoch_text: str, t0: _dt.datetime) -> float:
    """SI seconds from ``t0`` (UTC) to an ISO UTC epoch (leap seconds counted; to 1 us)."""
    from hpgm_ros.astro.iers_frames import IersFrameModel

    when = _parse_epoch(re.sub(r"(\.\d{6})\d+", r"\1", str(epoch_text)))
    if when is None:
        raise ValueError(f"not an ISO UTC epoch: {epoch_text!r}")
    return float(IersFrameModel(epoch_utc=t0).t_s_of_utc(when))


def _track_section(path: str, doc: dict, mixture: dict | None, updates: Sequence[int] | None,
                   seed: int) -> Section:
    models = doc.get("models") or {}
    epoch = _parse_epoch(models.get("epoch_utc"))
    s = Section(title=f"track: {', '.join(str(f.get('path', f.get('file', ''))) for f in doc.get('files') or []) or path}",
                kind="track", frames=models.get("frames") or "iers", epoch_utc=epoch)
    rms = doc.get("rms_arcsec") or {}
    s.meta = [("file", path), ("frames", s.frames), ("dynamics", models.get("dynamics")),
              ("force model", models.get("force_model")), ("angles", models.get("angles")),
              ("frame epoch (UTC)", models.get("epoch_utc")), ("observations", doc.get("n_observations")),
              ("used", doc.get("n_used")), ("refused / rejected", doc.get("n_refused", doc.get("n_rejected"))),
              ("residual RMS RA cos Dec, Dec (arcsec)",
               f"{rms.get('ra_cosdec')}, {rms.get('dec')}" if rms else None),
              ("fit_ok", doc.get("fit_ok")), ("final epoch (UTC)", doc.get("final_epoch_utc")),
              ("consistent with the truth OEM", (doc.get("consistent_with") or {}).get("consistent"))]
    s.residuals = list(doc.get("residuals") or [])
    s.predictions = list(doc.get("predictions") or [])
    eph = doc.get("ephemeris")
    s.ephemeris = list(eph.get("rows", [])) if isinstance(eph, dict) else list(eph or [])
    if mixture is None:
        s.notes.append("no mixture JSON found for this track (the `mixture` file it names, or give it as an "
                       "input): no trajectory, clouds or ellipsoids")
        return s
    recs = mixture.get("epochs") or []
    if epoch is None and recs:
        epoch = _parse_epoch(recs[0]["epoch"])
        s.epoch_utc = epoch
    t0 = epoch
    assert t0 is not None or not recs  # the first update's epoch (the mixture file's)
    s.t_s = np.array([_utc_seconds(r["epoch"], t0) for r in recs if t0 is not None], dtype=float)
    s.labels = [f"update {i + 1} ({r['epoch']})" for i, r in enumerate(recs)]
    means, stds = [], []
    for r in recs:
        m, P = _moments(*_mixture_arrays(r))
        means.append(m)
        stds.append(np.sqrt(np.clip(np.diag(P), 0.0, None)))
    s.std_inertial = np.array(stds).reshape(-1, 6)
    s.lines.append(TrackLine("posterior mean per update", s.t_s, np.array(means).reshape(-1, 6)))
    rng = np.random.default_rng(seed)
    for i in _choose(len(recs), updates):
        w, mu, P = _mixture_arrays(recs[i])
        s.snapshots.append(Snapshot(label=f"update {i + 1}", t_s=float(s.t_s[i]),
                                    particles=_sample_mixture(w, mu, P, 1000, rng), weights=w, means=mu, covs=P,
                                    source="1000 draws of the posterior mixture (the report's seeded generator)"))
    return s


def _multi_section(path: str, doc: dict) -> Section:
    s = Section(title=f"catalog run: {len(doc.get('tracks') or [])} confirmed tracks, seed {doc.get('seed')}",
                kind="multi", frames="paper", epoch_utc=None)
    s.meta = [("file", path), ("method", doc.get("method")), ("particles per track", doc.get("particles")),
              ("objects", ", ".join(doc.get("objects") or [])), ("sites", ", ".join(doc.get("sites") or [])),
              ("clutter rate", doc.get("clutter_rate")), ("tracks started", doc.get("n_tracks_started")),
              ("false tracks", doc.get("false_tracks")), ("swaps", doc.get("swaps")),
              ("missed objects", ", ".join(doc.get("missed_objects") or []) or "none")]
    for lab, tr in (doc.get("truth_trajectories") or {}).items():
        s.lines.append(TrackLine(f"truth {lab}", _vec(tr["t_s"]), _arr(tr["states_inertial"]), "truth"))
    rows = []
    for tr in doc.get("tracks") or []:
        h = tr.get("history") or []
        if h:
            s.lines.append(TrackLine(f"track {tr['id'][:8]} ({tr.get('truth_label') or 'no truth'})",
                                     _vec([r["t_s"] for r in h]), _arr([r["mean_inertial"] for r in h])))
        f = tr.get("final") or {}
        sig = f.get("std_enu")
        rows.append([tr["id"][:8], tr.get("truth_label"), tr.get("purity"), tr.get("confirmed_at_update"),
                     tr.get("n_associated"), tr.get("swaps"),
                     ", ".join(f"{v:.3g}" for v in sig[:3]) if sig else "-",
                     _fmt(f.get("nees"), ".2f"), _fmt(f.get("truth_hpd"), ".3f"), f.get("consistent")])
    s.tables.append(("confirmed tracks at the end", ["track", "truth", "purity", "confirmed at batch",
                                                     "observations", "swaps", "final sigma E, N, U (km)",
                                                     "NEES", "HPD", "consistent"], rows))
    s.gospa = list(doc.get("gospa") or [])
    if not any(tr.get("history") for tr in doc.get("tracks") or []):
        s.notes.append("this run file has no per-track history (older format): no estimated trajectories")
    return s


def _study_section(path: str, doc: dict) -> Section:
    meta = doc.get("meta") or {}
    s = Section(title=f"study: {meta.get('n_runs')} runs", kind="study")
    s.meta = [("file", path), ("command", meta.get("command")), ("runs", meta.get("n_runs")),
              ("missing", meta.get("n_missing")), ("where", meta.get("where")), ("consistency", meta.get("consistency"))]
    rows = []
    for g in doc.get("summary") or []:
        r = g.get("median_ratio_std_enu_to_crlb")
        rows.append([g.get("scenario"), g.get("method"), g.get("particles"), g.get("n_runs"),
                     ", ".join(_fmt(v, ".3g") for v in r) if r else "-", f"{g.get('n_consistent')}/{g.get('n_runs')}",
                     _fmt(g.get("median_runtime_s"), ".1f")])
    s.tables.append(("summary (medians over seeds)", ["scenario", "method", "N", "runs",
                                                      "sigma/CRLB E, N, U, vE, vN, vU", "consistent", "runtime s"], rows))
    s.study = doc
    return s


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def sections_of(docs: list[tuple[str, dict]], *, updates: Sequence[int] | None = None, seed: int = 0) -> list[Section]:
    """The page's sections: one per document, a track and its mixture JSON together."""
    mixtures = {str(pathlib.Path(p).resolve()): d for p, d in docs if classify(d) == "mixture"}
    used: set[str] = set()
    out = []
    for p, d in docs:
        kind = classify(d)
        if kind == "experiment":
            out.append(_experiment_section(p, d, updates))
        elif kind == "multi":
            out.append(_multi_section(p, d))
        elif kind == "study":
            out.append(_study_section(p, d))
        elif kind == "track":
            mix, name = None, d.get("mixture")
            if name:
                cands = [pathlib.Path(name), pathlib.Path(p).parent / name, pathlib.Path(p).parent / pathlib.Path(name).name]
                for c in cands:
                    key = str(c.resolve())
                    if key in mixtures:
                        mix = mixtures[key]
                        used.add(key)
                        break
                else:
                    for c in cands:
                        if c.is_file():
                            mix = json.loads(c.read_text(encoding="utf-8"))
                            break
            if mix is None and len(mixtures) - len(used) == 1:   # the one mixture given beside it
                key = next(k for k in mixtures if k not in used)
                mix = mixtures[key]
                used.add(key)
            out.append(_track_section(p, d, mix, updates, seed))
    for p, d in docs:
        key = str(pathlib.Path(p).resolve())
        if classify(d) == "mixture" and key not in used:
            out.append(_track_section(p, {"models": {}}, d, updates, seed))
    return out


# ------------------------------------------------------------------------------------------ geometry
def _frame_model(sec: Section) -> Frames:
    """The section's frame model: its ``frames`` at its epoch (:func:`~hpgm_ros.scenarios.factory.frame_model_for`:
    the DE421 Sun and Moon for ``iers``); the paper's, at its default epoch without one."""
    from hpgm_ros.astro.frames import FrameModel
    from hpgm_ros.scenarios.factory import frame_model_for

    if sec.epoch_utc is None:
        return FrameModel()
    try:
        return frame_model_for(sec.frames, sec.epoch_utc)
    except ValueError:  # a frames value this version does not know: the paper's frames at the epoch
        return FrameModel(epoch_utc=sec.epoch_utc)


def _moon_positions(sec: Section, t_s: np.ndarray) -> np.ndarray | None:
    """The Moon of the section's frame model at ``t_s`` (ECI / GCRS km), or None."""
    if t_s.size == 0:
        return None
    return np.asarray(_frame_model(sec).moon_position_eci(t_s), float).reshape(-1, 3)


def _sphere(center, radius: float, n: int = 24):
    u = np.linspace(0, 2 * np.pi, n)
    v = np.linspace(0, np.pi, n // 2)
    x = center[0] + radius * np.outer(np.cos(u), np.sin(v))
    y = center[1] + radius * np.outer(np.sin(u), np.sin(v))
    z = center[2] + radius * np.outer(np.ones_like(u), np.cos(v))
    return x, y, z


def _ellipsoid(center, cov3, scale: float = 3.0, n: int = 16):
    vals, vecs = np.linalg.eigh(0.5 * (cov3 + cov3.T))
    L = vecs * (scale * np.sqrt(np.clip(vals, 0.0, None)))
    x, y, z = _sphere((0.0, 0.0, 0.0), 1.0, n)
    pts = np.stack([x, y, z], -1) @ L.T + np.asarray(center)[:3]
    return pts[..., 0], pts[..., 1], pts[..., 2]


def _heaviest(snap: Snapshot) -> list[int]:
    if snap.weights is None or snap.means is None or snap.covs is None:
        return []
    order = np.argsort(-snap.weights)
    return [int(k) for k in order[:MAX_ELLIPSOIDS] if snap.weights[k] >= 1e-3]


# ------------------------------------------------------------------------------------------ figures
def _go():
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    return go, make_subplots


def _scene_figure(sec: Section):
    go, _ = _go()
    fig = go.Figure()
    c = EARTH_MOON
    ts = [ln.t_s for ln in sec.lines] + [np.array([sn.t_s for sn in sec.snapshots])]
    t_all = np.concatenate([t for t in ts if t.size]) if any(t.size for t in ts) else np.array([0.0])
    t_all = t_all[np.isfinite(t_all)]
    t0, t1 = (float(t_all.min()), float(t_all.max())) if t_all.size else (0.0, 0.0)
    model = _frame_model(sec)
    moon_name = "model Moon (CR3BP, circular)" if model.circular_moon else "DE421 Moon"
    month = 27.321661 * 86400.0
    t_orbit = np.linspace(t0, t0 + month, 181)
    orbit = _moon_positions(sec, t_orbit)
    moon_now = _moon_positions(sec, np.array([t1]))
    x, y, z = _sphere((0, 0, 0), c.earth_radius_km)
    fig.add_trace(go.Surface(x=x, y=y, z=z, colorscale=[[0, "#2a6fdb"], [1, "#2a6fdb"]], showscale=False,
                             name="Earth (to scale)", hoverinfo="name", showlegend=True))
    fig.add_trace(go.Scatter3d(x=[0], y=[0], z=[0], mode="markers+text", text=["Earth"], textposition="top center",
                               marker=dict(size=5, color="#2a6fdb"), name="Earth (marker)"))
    if orbit is not None and moon_now is not None:  # both or neither (_moon_positions)
        fig.add_trace(go.Scatter3d(x=orbit[:, 0], y=orbit[:, 1], z=orbit[:, 2], mode="lines",
                                   line=dict(color="#999999", dash="dot", width=2),
                                   name=f"{moon_name}: one sidereal month from the first update"))
        m = moon_now[0]
        x, y, z = _sphere(m, c.moon_radius_km)
        fig.add_trace(go.Surface(x=x, y=y, z=z, colorscale=[[0, "#888888"], [1, "#888888"]], showscale=False,
                                 name="Moon (to scale)", hoverinfo="name", showlegend=True))
        fig.add_trace(go.Scatter3d(x=[m[0]], y=[m[1]], z=[m[2]], mode="markers+text", text=["Moon (last update)"],
                                   textposition="top center", marker=dict(size=4, color="#666666"),
                                   name="Moon at the last update"))
    for i, ln in enumerate(sec.lines):
        ok = np.all(np.isfinite(ln.states[:, :3]), axis=1)
        st = ln.states[ok]
        if not st.size:
            continue
        color = "#000000" if ln.kind == "truth" and sec.kind != "multi" else _COLORS[i % len(_COLORS)]
        fig.add_trace(go.Scatter3d(
            x=st[:, 0], y=st[:, 1], z=st[:, 2], mode="lines+markers" if ln.kind != "truth" else "lines",
            line=dict(color=color, width=4 if ln.kind == "truth" else 3, dash="dash" if ln.kind == "truth" else "solid"),
            marker=dict(size=3, color=color), name=ln.name,
            hovertext=[f"{ln.name}<br>t = {t / 3600:.3f} h" for t in ln.t_s[ok]], hoverinfo="text"))
    _add_snapshots(fig, sec.snapshots, origin=None)
    # one scale on the three axes, a box around the Earth, the Moon's orbit and the trajectories
    # (the first updates' clouds, ~1e6 km along the line of sight, are clipped by it)
    parts = [np.zeros((1, 3))] + ([orbit] if orbit is not None else [])
    parts += [ln.states[np.all(np.isfinite(ln.states[:, :3]), axis=1), :3] for ln in sec.lines]
    pts = np.concatenate([p for p in parts if p.size])
    centre, half = 0.5 * (pts.max(0) + pts.min(0)), 0.55 * float(np.max(pts.max(0) - pts.min(0))) + 1e4
    axes = {f"{a}axis": dict(title=f"{a} km", range=[centre[i] - half, centre[i] + half]) for i, a in enumerate("xyz")}
    fig.update_layout(title=f"Earth-Moon system, {model.inertial_frame} ({model.name} frames) km",
                      scene=dict(aspectmode="cube", camera=dict(eye=dict(x=0.9, y=-1.3, z=0.9)), **axes),
                      height=640, margin=dict(l=0, r=0, t=40, b=0), legend=dict(itemsizing="constant"))
    return fig


def _add_snapshots(fig, snaps: list[Snapshot], origin, scene: str = "scene", rotation=None, first_color: int = 0) -> None:
    """Particles, the heaviest components' 3-sigma ellipsoids and the truth of each snapshot, drawn
    as ``R (x - origin)`` (``rotation`` R per snapshot, default the identity; origin default 0)."""
    go, _ = _go()
    for j, sn in enumerate(snaps):
        color = _COLORS[(j + first_color + 3) % len(_COLORS)]
        o = np.zeros(3) if origin is None else np.asarray(origin[j], float)[:3]
        R = np.eye(3) if rotation is None else np.asarray(rotation[j], float)
        if sn.particles is not None and sn.particles.size:
            p = (sn.particles[:MAX_PARTICLES] - o) @ R.T
            fig.add_trace(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", scene=scene,
                                       marker=dict(size=1.5, color=color, opacity=0.6),
                                       name=f"{sn.label}: particles", hoverinfo="name"))
        for n, k in enumerate(_heaviest(sn)):
            assert sn.means is not None and sn.covs is not None and sn.weights is not None  # _heaviest
            x, y, z = _ellipsoid(R @ (sn.means[k, :3] - o), R @ sn.covs[k, :3, :3] @ R.T)
            fig.add_trace(go.Surface(x=x, y=y, z=z, opacity=0.25, showscale=False, scene=scene,
                                     colorscale=[[0, color], [1, color]], legendgroup=f"ell{j}{scene}",
                                     showlegend=n == 0, name=f"{sn.label}: 3-sigma ellipsoids (heaviest components)",
                                     hovertext=f"{sn.label}: component {k}, weight {sn.weights[k]:.3g}",
                                     hoverinfo="text"))
        if sn.truth is not None:
            t = R @ (sn.truth[:3] - o)
            fig.add_trace(go.Scatter3d(x=[t[0]], y=[t[1]], z=[t[2]], mode="markers", scene=scene,
                                       marker=dict(size=5, color="#000000", symbol="diamond"),
                                       name=f"{sn.label}: truth", hoverinfo="name"))


def _principal_axes(sn: Snapshot, origin: np.ndarray) -> np.ndarray:
    """Rows: the principal directions (largest spread first) of the snapshot's positions about
    ``origin`` (its particles, else its mixture's moment-matched covariance)."""
    if sn.particles is not None and sn.particles.shape[0] >= 3:
        d = sn.particles[:, :3] - origin
        C = d.T @ d / d.shape[0]
    else:
        C = _moments(sn.weights, sn.means, sn.covs)[1][:3, :3]
    vals, vecs = np.linalg.eigh(0.5 * (C + C.T))
    return vecs[:, ::-1].T


def _clouds_figure(sec: Section):
    """The chosen updates' clouds and ellipsoids around the truth (else the mixture mean), one scene
    each, on the cloud's principal axes (an angles-only cloud is ~100x longer along the line of sight
    than across it: on the ECI axes it is a line)."""
    go, make_subplots = _go()
    snaps = [sn for sn in sec.snapshots if sn.particles is not None or sn.means is not None]
    if not snaps:
        return None
    origins, what = [], []
    for sn in snaps:
        if sn.truth is not None:
            origins.append(sn.truth[:3])
            what.append("truth")
        elif sn.means is not None:
            origins.append(_moments(sn.weights, sn.means, sn.covs)[0][:3])
            what.append("posterior mean")
        else:
            origins.append(np.mean(sn.particles, axis=0))
            what.append("cloud mean")
    rot = [_principal_axes(sn, o) for sn, o in zip(snaps, origins, strict=True)]
    fig = make_subplots(rows=1, cols=len(snaps), specs=[[{"type": "scene"}] * len(snaps)],
                        subplot_titles=[f"{sn.label} ({sn.t_s / 3600:.2f} h)" for sn in snaps])
    for j, sn in enumerate(snaps):
        _add_snapshots(fig, [sn], [origins[j]], scene="scene" if j == 0 else f"scene{j + 1}", rotation=[rot[j]],
                       first_color=j)
    for j in range(len(snaps)):
        fig.layout["scene" if j == 0 else f"scene{j + 1}"].update(aspectmode="cube", xaxis_title="major km",
                                                                   yaxis_title="middle km", zaxis_title="minor km")
    fig.update_layout(title=f"Clouds and 3-sigma mixture ellipsoids: km from the {what[0]} on the cloud's principal "
                            "axes (each scaled to its spread)", height=480,
                      margin=dict(l=0, r=0, t=60, b=0), showlegend=True)
    return fig


def _sigma_figure(sec: Section):
    go, make_subplots = _go()
    have_enu = sec.std_enu is not None and np.any(np.isfinite(sec.std_enu))
    std = sec.std_enu if have_enu else sec.std_inertial
    if std is None or not np.any(np.isfinite(std)):
        return None
    names = _ENU if have_enu else ("x", "y", "z", "vx", "vy", "vz")
    fig = make_subplots(rows=2, cols=3, subplot_titles=[f"{a} ({'km' if i < 3 else 'm/s'})" for i, a in enumerate(names)],
                        shared_xaxes=True, vertical_spacing=0.12)
    x = np.arange(1, std.shape[0] + 1)
    for i in range(6):
        r, cc = divmod(i, 3)
        f = 1.0 if i < 3 else 1000.0
        fig.add_trace(go.Scatter(x=x, y=f * std[:, i], mode="lines+markers", name="posterior sigma",
                                 line=dict(color=_COLORS[0]), showlegend=i == 0, legendgroup="s",
                                 hovertext=sec.labels, hoverinfo="text+y"), row=r + 1, col=cc + 1)
        if have_enu and sec.crlb_std_enu is not None and np.any(np.isfinite(sec.crlb_std_enu[:, i])):
            fig.add_trace(go.Scatter(x=x, y=f * sec.crlb_std_enu[:, i], mode="lines", name="CRLB",
                                     line=dict(color="#d62728", dash="dash"), showlegend=i == 0, legendgroup="c",
                                     hovertext=sec.labels, hoverinfo="text+y"), row=r + 1, col=cc + 1)
        fig.update_yaxes(type="log", row=r + 1, col=cc + 1)
    fig.update_xaxes(title_text="update", row=2)
    frame = "site ENU axes (inertial velocity)" if have_enu else "ECI axes (no CRLB in this document)"
    fig.update_layout(title=f"Posterior standard deviation vs the Cramer-Rao bound, {frame}", height=520,
                      margin=dict(t=70))
    return fig


def _consistency_figure(sec: Section):
    go, make_subplots = _go()
    if sec.nees is None or sec.hpd is None or not np.any(np.isfinite(sec.nees)):  # (both or neither)
        return None
    x = np.arange(1, sec.nees.size + 1)
    fig = make_subplots(rows=1, cols=2, subplot_titles=["NEES of the truth (6 dof)", "HPD level of the truth"])
    for col, (vals, gate, name) in enumerate(((sec.nees, NEES_GATE, "NEES"), (sec.hpd, HPD_GATE, "HPD")), start=1):
        bad = vals > gate
        colors = np.where(bad, "#d62728", _COLORS[0]).tolist()
        fig.add_trace(go.Scatter(x=x, y=vals, mode="lines+markers", name=name, marker=dict(color=colors, size=7),
                                 line=dict(color="#888888"), hovertext=sec.labels, hoverinfo="text+y"), row=1, col=col)
        fig.add_hline(y=gate, line=dict(color="#d62728", dash="dash"), row=1, col=col,
                      annotation_text=f"gate {gate:g}", annotation_position="bottom right")
    fig.update_yaxes(type="log", row=1, col=1)
    fig.update_yaxes(range=[0, 1.02], row=1, col=2)
    fig.update_xaxes(title_text="update")
    n_bad = int(np.sum((sec.nees > NEES_GATE) | (sec.hpd > HPD_GATE)))
    fig.update_layout(title=f"Consistency per update: {n_bad} of {sec.nees.size} updates outside a gate "
                            f"(red; NEES gate = chi-square(6) 99.9 % = {NEES_999_6DOF:.2f})",
                      height=400, showlegend=False, margin=dict(t=70))
    return fig


def _residuals_figure(sec: Section):
    go, make_subplots = _go()
    if not sec.residuals:
        return None
    fig = make_subplots(rows=2, cols=2, column_widths=[0.75, 0.25], shared_xaxes="columns",
                        subplot_titles=["RA cos Dec residual (arcsec)",
                                        "RMS per site, used (arcsec): RA cos Dec | Dec (hatched)",
                                        "Dec residual (arcsec)", "observations per site"])
    stations = list(dict.fromkeys(str(r.get("stn")) for r in sec.residuals))
    for i, stn in enumerate(stations):
        rows = [r for r in sec.residuals if str(r.get("stn")) == stn]
        color = _COLORS[i % len(_COLORS)]
        for used in (True, False):
            sel = [r for r in rows if bool(r.get("used", True)) == used]
            if not sel:
                continue
            t = [str(r.get("utc")) for r in sel]
            marker = dict(color=color, size=7 if used else 10, symbol="circle" if used else "x",
                          line=dict(width=1, color="#d62728") if not used else None)
            label = f"{stn}" + ("" if used else " (not used: outlier)")
            for row, key in ((1, "dra_cosdec_arcsec"), (2, "ddec_arcsec")):
                fig.add_trace(go.Scatter(x=t, y=_vec([r.get(key) for r in sel]), mode="markers", marker=marker,
                                         name=label, legendgroup=label, showlegend=row == 1,
                                         hovertext=[f"{stn} {u}" for u in t], hoverinfo="text+y"), row=row, col=1)
        used_rows = [r for r in rows if r.get("used", True)]
        for key, axis, pattern in (("dra_cosdec_arcsec", "RA cos Dec", ""), ("ddec_arcsec", "Dec", "/")):
            v = _vec([r.get(key) for r in used_rows])
            v = v[np.isfinite(v)]
            rms = float(np.sqrt(np.mean(v ** 2))) if v.size else np.nan
            fig.add_trace(go.Bar(x=[stn], y=[rms], marker_color=color, marker_pattern_shape=pattern, showlegend=False,
                                 name=f"{stn} RMS {axis}", offsetgroup=axis,
                                 hovertext=f"{stn}: RMS {axis} {rms:.3f} arcsec ({v.size} used)", hoverinfo="text"),
                          row=1, col=2)
        fig.add_trace(go.Bar(x=[stn], y=[len(rows)], marker_color=color, showlegend=False, name=f"{stn} count"),
                      row=2, col=2)
    n_out = sum(not r.get("used", True) for r in sec.residuals)
    fig.update_layout(title=f"Residuals of the final estimate per observation ({len(sec.residuals)} observations, "
                            f"{n_out} not used)", height=560, margin=dict(t=70))
    return fig


def _predictions_figure(sec: Section):
    go, make_subplots = _go()
    if not sec.predictions:
        return None
    fig = make_subplots(rows=1, cols=2, subplot_titles=["RA cos Dec: observed - predicted (arcsec)",
                                                        "Dec: observed - predicted (arcsec)"])
    stations = list(dict.fromkeys(str(p.get("stn")) for p in sec.predictions))
    for i, stn in enumerate(stations):
        sel = [p for p in sec.predictions if str(p.get("stn")) == stn]
        t = [str(p.get("utc")) for p in sel]
        for col, (key, skey) in enumerate((("dra_cosdec_arcsec", "sigma_ra_cosdec_arcsec"),
                                           ("ddec_arcsec", "sigma_dec_arcsec")), start=1):
            fig.add_trace(go.Scatter(x=t, y=_vec([p.get(key) for p in sel]), mode="markers",
                                     error_y=dict(type="data", array=_vec([p.get(skey) for p in sel]), visible=True),
                                     marker=dict(color=_COLORS[i % len(_COLORS)]), name=stn, legendgroup=stn,
                                     showlegend=col == 1), row=1, col=col)
    fig.update_layout(title="Predictions from the final estimate: observed minus predicted, error bars = predicted "
                            "1-sigma", height=420, margin=dict(t=70))
    return fig


def _gospa_figure(sec: Section):
    go, _ = _go()
    if not sec.gospa:
        return None
    x = [g.get("update") for g in sec.gospa]
    fig = go.Figure()
    fig.add_trace(go.Scatter(x=x, y=[g.get("distance") for g in sec.gospa], mode="lines+markers", name="GOSPA"))
    fig.add_trace(go.Scatter(x=x, y=[g.get("localisation") for g in sec.gospa], mode="lines", name="localisation part"))
    fig.update_yaxes(type="log", title_text="km")
    fig.update_xaxes(title_text="batch")
    fig.update_layout(title="GOSPA distance per batch (c, p, alpha of the run)", height=380)
    return fig


def _study_figures(sec: Section) -> list:
    go, make_subplots = _go()
    runs = (sec.study or {}).get("runs") or []
    if not runs:
        return []
    groups = list(dict.fromkeys((r["scenario"], r["method"], r["particles"]) for r in runs))
    fig = make_subplots(rows=2, cols=3, subplot_titles=[f"{a}: final sigma / CRLB" for a in _ENU], shared_xaxes=True)
    fig2 = make_subplots(rows=1, cols=2, subplot_titles=["final NEES per run", "final HPD level per run"])
    for gi, g in enumerate(groups):
        sel = [r for r in runs if (r["scenario"], r["method"], r["particles"]) == g]
        seeds = [r["seed"] for r in sel]
        name = f"{g[0]} {g[1]} N={g[2]}"
        color = _COLORS[gi % len(_COLORS)]
        for i in range(6):
            ratio = []
            for r in sel:
                f = r.get("final") or {}
                s, b = f.get("std_enu"), f.get("crlb_std_enu")
                ratio.append(s[i] / b[i] if s and b and s[i] is not None and b[i] else None)
            rr, cc = divmod(i, 3)
            fig.add_trace(go.Scatter(x=seeds, y=_vec(ratio), mode="markers", marker=dict(color=color), name=name,
                                     legendgroup=name, showlegend=i == 0), row=rr + 1, col=cc + 1)
            fig.update_yaxes(type="log", row=rr + 1, col=cc + 1)
        for col, key in ((1, "nees"), (2, "truth_hpd")):
            fig2.add_trace(go.Scatter(x=seeds, y=_vec([(r.get("final") or {}).get(key) for r in sel]), mode="markers",
                                      marker=dict(color=color), name=name, legendgroup=name, showlegend=col == 1),
                           row=1, col=col)
    fig.update_xaxes(title_text="seed", row=2)
    fig.update_layout(title="Final sigma / CRLB per run and site ENU axis (1 = on the bound)", height=520)
    fig2.add_hline(y=NEES_GATE, line=dict(color="#d62728", dash="dash"), row=1, col=1, annotation_text="22.46")
    fig2.add_hline(y=HPD_GATE, line=dict(color="#d62728", dash="dash"), row=1, col=2, annotation_text="0.999")
    fig2.update_yaxes(type="log", row=1, col=1)
    fig2.update_xaxes(title_text="seed")
    fig2.update_layout(title="Final consistency per run with the gates", height=400)
    return [fig, fig2]


def _figures(sec: Section) -> list:
    figs = []
    if sec.kind == "study":
        return _study_figures(sec)
    if sec.lines or sec.snapshots:
        figs.append(_scene_figure(sec))
    for make in (_clouds_figure, _sigma_figure, _consistency_figure, _gospa_figure, _residuals_figure,
                 _predictions_figure):
        f = make(sec)
        if f is not None:
            figs.append(f)
    return figs


# ------------------------------------------------------------------------------------------ page
_CSS = """body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:1.5em;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em}td,th{border:1px solid #ccc;padding:.2em .5em;
text-align:left}th{background:#f3f3f3}.note{color:#8a4b00}.fig{margin:1em 0}"""


def _table(header, rows, caption: str | None = None) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape('-' if v is None else str(v))}</td>" for v in r) + "</tr>"
                   for r in rows)
    cap = f"<caption>{html.escape(caption)}</caption>" if caption else ""
    return f"<table>{cap}<tr>{h}</tr>{body}</table>"


def render_html(sections: list[Section], *, title: str = "hpgm_ros track report", command: str | None = None,
                stats: dict | None = None) -> str:
    """The page (a string): every section's tables and figures, plotly's JS inlined once; ``stats``
    (if given) receives ``figures`` and ``scenes`` (3-D views) counts."""
    import plotly

    parts, first = [], True
    n_fig = n_scenes = 0
    for k, sec in enumerate(sections):
        parts.append(f"<h2 id='s{k}'>{html.escape(sec.title)}</h2>")
        parts.append(_table(["", ""], [(a, b) for a, b in sec.meta if b is not None]))
        for note in sec.notes:
            parts.append(f"<p class='note'>{html.escape(note)}</p>")
        for caption, header, rows in sec.tables:
            parts.append(_table(header, rows, caption))
        for fig in _figures(sec):
            n_scenes += sum(1 for k in fig.layout.to_plotly_json() if k.startswith("scene"))
            parts.append("<div class='fig'>" + fig.to_html(full_html=False, include_plotlyjs=first,
                                                           config={"displaylogo": False, "responsive": True},
                                                           div_id=f"fig{n_fig}") + "</div>")
            first = False
            n_fig += 1
        if sec.ephemeris:
            keys = list(dict.fromkeys(k for r in sec.ephemeris[:500] for k in r))
            parts.append(_table(keys, [[r.get(c) for c in keys] for r in sec.ephemeris[:500]],
                                "follow-up ephemeris (first 500 rows)"))
    if stats is not None:
        stats.update(figures=n_fig, scenes=n_scenes)
    toc = "".join(f"<li><a href='#s{k}'>{html.escape(s.title)}</a></li>" for k, s in enumerate(sections))
    made = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    head = (f"<h1>{html.escape(title)}</h1><p>made {made} by hpgm_ros"
            + (f" (<code>{html.escape(command)}</code>)" if command else "")
            + f", plotly {html.escape(plotly.__version__)}; {n_fig} figures. Units: km, km/s (velocity sigmas "
              "in m/s), arcsec; ECI = the run's inertial frame (GCRS for the real sky).</p><ul>" + toc + "</ul>")
    return ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
            + head + "".join(parts) + "</body></html>\n")


def write_report(inputs: Iterable, out_path: str, *, title: str | None = None, updates: Sequence[int] | None = None,
                 seed: int = 0, command: str | None = None) -> dict:
    """Write the page for ``inputs`` (paths, or ``(name, document)`` pairs) to ``out_path``.

    Returns ``{"path", "sections": [kind, ...], "figures": n, "scenes": n (3-D views), "bytes": size}``.
    """
    docs = []
    paths = []
    for item in inputs:
        if isinstance(item, tuple):
            docs.append(item)
        else:
            paths.append(item)
    docs = load_documents(paths) + docs
    if not docs:
        raise ValueError("nothing to report: no input document")
    secs = sections_of(docs, updates=updates, seed=seed)
    stats: dict = {}
    page = render_html(secs, title=title or "hpgm_ros track report", command=command, stats=stats)
    out = pathlib.Path(out_path)
    from hpgm_ros.fileio import safe_write_text

    safe_write_text(out, page)  # mkstemp beside it, fsync, rename; a link or non-regular target is refused
    return {"path": str(out), "sections": [s.kind for s in secs], "figures": stats["figures"],
            "scenes": stats["scenes"], "bytes": len(page.encode("utf-8"))}
