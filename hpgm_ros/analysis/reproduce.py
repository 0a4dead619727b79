"""The paper's section 5 as data: a plan of experiment runs -> one results dict.

Pure core of ``python -m hpgm_ros reproduce`` (no matplotlib, no multiprocessing; those live in
:mod:`hpgm_ros.commands.reproduce` and :mod:`hpgm_ros.analysis.plots`).

* :func:`build_plan` lists the runs (:class:`RunSpec`) of the chosen studies (:data:`STUDIES`):
  one *group* per (scenario, method, variant), each over the same seeds.
* :func:`execute` runs one spec with :func:`hpgm_ros.analysis.experiment.run_experiment` and keeps
  the per-update records the analysis needs (plus particle snapshots for the first seed).
* :func:`analyze` turns the runs into the study results: medians and spreads over seeds, never
  one run; :func:`render_markdown` renders them as the tables of ``docs/RESULTS.md``.

Units: km, km/s, s, nats.  Sigmas are square roots of the diagonal of the moment-matched
posterior covariance, in ECI axes (``std_inertial``) and in the site's East-North-Up axes with
the inertial velocity resolved on E, N, U (``std_enu``).  "Spread" is the 25-75 % range over
seeds (the interquartile range) plus the min and max.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

__all__ = ["STUDIES", "GROUPS", "PAPER", "RunSpec", "Profile", "PROFILES", "build_plan", "execute", "analyze",
           "render_markdown", "group_of"]

#: Studies of section 5, in report order.
STUDIES = ("example1", "example2", "example3", "limitations", "fig13", "fig14")

#: Characteristic sets of Fig. 14 (fused once, after the first update).
FUSIONS = {"range": ("range",), "rates": ("rates",), "range+rates": ("range", "rates"),
           "energy": ("energy",), "jacobi": ("jacobi",)}

#: Update at which the extra Fig. 14 variant fuses the Jacobi constant (see GROUPS).
JACOBI_LATE_UPDATE = 4

#: Fig. 13 methods, in the paper's legend order (the group labels; "hpgm" runs :data:`PAPER_HPGM`).
FIG13_METHODS = ("kfpgm", "hpgm", "pgm1", "pgm2", "pgm2-ukf", "pgm2-enkf")

#: The method the "hpgm" groups run: the paper's H-PGM (Algorithm 3, no full-history refinement),
#: so section 5 reproduces; the refined default ``hpgm`` is in docs/RESULTS.md.
PAPER_HPGM = "hpgm"


def _groups() -> dict[str, dict]:
    """Group label -> scenario, method, FilterConfig overrides, fuse, snapshot markers, title."""
    g: dict[str, dict] = {}
    for m in FIG13_METHODS:
        g[f"nrho:{m}"] = {"scenario": "nrho", "method": PAPER_HPGM if m == "hpgm" else m, "overrides": {}, "fuse": (),
                          "title": {"kfpgm": "KF-PGM (8 obs, degree 4)", "hpgm": "H-PGM", "pgm1": "pure PGM-I (6 comp.)",
                                    "pgm2": "pure PGM-II", "pgm2-ukf": "PGM-II + UKF",
                                    "pgm2-enkf": "PGM-II + EnKF"}[m]}
    g["nrho:hpgm"]["snapshots"] = (2, -1)             # Fig. 4a (after 2 PGM-II updates), 4b (end of pass)
    g["nrho:kfpgm"]["snapshots"] = (8, -1)            # Fig. 5a (IOD cloud), 5b (end of pass)
    g["nrho:pgm1"]["snapshots"] = (1, 4)              # Fig. 12 (clustered uniform prior, after 4 updates)
    g["nrho:kfpgm-linear"] = {"scenario": "nrho", "method": "kfpgm", "fuse": (),
                              "overrides": {"kf": {"fit_observations": 2, "poly_degree": 1}},
                              "snapshots": (2, 3), "title": "KF-PGM, linear fit through 2 obs"}   # Fig. 11
    for name, fuse in FUSIONS.items():
        g[f"nrho:hpgm+{name}"] = {"scenario": "nrho", "method": PAPER_HPGM, "overrides": {}, "fuse": fuse,
                                  "title": f"H-PGM + {name}"}
    # Not in the paper: the Jacobi band is a ~3 m/s thin shell in velocity that no particle of the
    # +-100 km/s box hits after update 1; fused at update 4 (velocity sigma ~0.5-1 km/s) it can be.
    g[f"nrho:hpgm+jacobi@{JACOBI_LATE_UPDATE}"] = {"scenario": "nrho", "method": PAPER_HPGM, "overrides": {},
                                                    "fuse": ("jacobi",), "fuse_at_update": JACOBI_LATE_UPDATE,
                                                    "title": f"H-PGM + jacobi fused at update {JACOBI_LATE_UPDATE}"}
    for sc in ("l2", "butterfly"):
        snaps = ("before_gap", "after_gap", -1) if sc == "l2" else (-1,)
        g[f"{sc}:hpgm"] = {"scenario": sc, "method": PAPER_HPGM, "overrides": {"n_components": 20}, "fuse": (),
                           "snapshots": snaps, "title": "H-PGM (20 comp.)"}
        g[f"{sc}:pgm2"] = {"scenario": sc, "method": "pgm2", "overrides": {"n_components": 20}, "fuse": (),
                           "snapshots": snaps, "title": "pure PGM-II (20 comp.)"}
        g[f"{sc}:hpgm-K6"] = {"scenario": sc, "method": PAPER_HPGM, "overrides": {"n_components": 6}, "fuse": (),
                              "snapshots": snaps, "title": "H-PGM (6 comp., the authors' count)"}
    for v in g.values():
        v.setdefault("snapshots", ())
        v.setdefault("fuse_at_update", 1)
    return g


#: Every group of the study.
GROUPS: dict[str, dict] = _groups()

#: Groups per study.
STUDY_GROUPS: dict[str, tuple[str, ...]] = {
    "example1": ("nrho:hpgm", "nrho:kfpgm"),
    "example2": ("l2:hpgm", "l2:pgm2", "l2:hpgm-K6"),
    "example3": ("butterfly:hpgm", "butterfly:pgm2", "butterfly:hpgm-K6"),
    "limitations": ("nrho:kfpgm-linear", "nrho:pgm1"),
    "fig13": tuple(f"nrho:{m}" for m in FIG13_METHODS),
    "fig14": ("nrho:hpgm",) + tuple(f"nrho:hpgm+{n}" for n in FUSIONS) + (f"nrho:hpgm+jacobi@{JACOBI_LATE_UPDATE}",),
}

#: The paper's numbers (Table 2; docs/REFERENCES.md), axes x, y, z, vx, vy, vz, km and km/s.
PAPER = {
    "table2": {
        "kfpgm_start": [15370, 82919, 95764, 54.047, 78.993, 88.644],
        "kfpgm_end": [29869, 9902.4, 5791.4, 0.32216, 1.2984, 1.9414],
        "hpgm_start": [359028, 444363, 449691, 85.836, 88.528, 97.135],
        "hpgm_end": [406.47, 135.18, 77.709, 0.010630, 0.014715, 0.025009],
    },
    "pgm1_lost_after_updates": 4,
    "ukf_lost_by_update": 5,
}


@dataclass(frozen=True)
class Profile:
    """Particle and sample counts of one run size (``full``, ``quick``, ``tiny``)."""

    name: str
    seeds: int
    particles: dict = field(default_factory=dict)      # scenario -> filter particles
    metric_samples: int = 20000                         # posterior draws per update (entropy, HPD)
    snapshot_particles: int = 1000
    max_observations: dict = field(default_factory=dict)  # scenario -> first M observations (tests)


PROFILES = {
    "full": Profile("full", 10, {"nrho": 20000, "l2": 20000, "butterfly": 20000}, 20000, 1000),
    "quick": Profile("quick", 3, {"nrho": 6000, "l2": 4000, "butterfly": 4000}, 3000, 500),
    "tiny": Profile("tiny", 1, {"nrho": 600, "l2": 600, "butterfly": 600}, 300, 50,
                    {"nrho": 9, "l2": 4, "butterfly": 3}),
}


@dataclass(frozen=True)
class RunSpec:
    """One run: a group of :data:`GROUPS` at one seed."""

    group: str
    scenario: str
    method: str
    seed: int
    particles: int
    fuse: tuple = ()
    fuse_at_update: int = 1
    overrides: dict = field(default_factory=dict)
    metric_samples: int = 20000
    snapshots: tuple = ()
    snapshot_particles: int = 1000
    keep_particles: bool = False
    max_observations: int | None = None

    @property
    def run_id(self) -> str:
        g = self.group.replace(":", "__").replace("+", "_").replace("@", "_at")
        return f"{g}__N{self.particles}__s{self.seed}"

    def as_dict(self) -> dict:
        d = asdict(self)
        d["fuse"] = list(self.fuse)
        d["snapshots"] = list(self.snapshots)
        return d


def group_of(label: str) -> dict:
    if label not in GROUPS:
        raise ValueError(f"unknown group {label!r}")
    return GROUPS[label]


def build_plan(studies: Iterable[str] = STUDIES, profile: Profile | str = "full", seeds: int | None = None,
               first_seed: int = 1) -> list[RunSpec]:
    """The runs of ``studies`` (each group once, even if two studies share it), seeds
    ``first_seed .. first_seed + seeds - 1``; particle snapshots are kept for the first seed."""
    prof = PROFILES[profile] if isinstance(profile, str) else profile
    studies = list(dict.fromkeys(studies))
    bad = [s for s in studies if s not in STUDIES]
    if bad:
        raise ValueError(f"unknown studies {bad}; choose from {', '.join(STUDIES)}")
    n_seeds = prof.seeds if seeds is None else int(seeds)
    if n_seeds < 1:
        raise ValueError("seeds must be >= 1")
    labels = list(dict.fromkeys(g for s in studies for g in STUDY_GROUPS[s]))
    plan = []
    for label in labels:
        g = GROUPS[label]
        for seed in range(first_seed, first_seed + n_seeds):
            plan.append(RunSpec(group=label, scenario=g["scenario"], method=g["method"], seed=seed,
                                particles=int(prof.particles[g["scenario"]]), fuse=tuple(g["fuse"]),
                                fuse_at_update=int(g["fuse_at_update"]),
                                overrides=dict(g["overrides"]), metric_samples=prof.metric_samples,
                                snapshots=tuple(g["snapshots"]), snapshot_particles=prof.snapshot_particles,
                                keep_particles=seed == first_seed,
                                max_observations=prof.max_observations.get(g["scenario"])))
    return plan


# --------------------------------------------------------------------------------------------
#: Step keys kept in results.json (the rest of run_experiment's records is dropped to keep it small).
KEEP_STEP_KEYS = ("index", "t_s", "stage", "n_components", "n_eff_components", "entropy", "std_inertial",
                  "std_enu", "crlb_std_enu", "error_enu", "nees", "truth_hpd", "consistent", "accept_rate", "fused",
                  "fused_fraction", "runtime_s", "metrics_runtime_s", "n_lost")


def _resolve_markers(markers: Sequence, scenario) -> list[int]:
    """Snapshot markers -> 1-based update indices (``before_gap``/``after_gap``: around the
    longest interval between observations, the L2 blackout of Example 2)."""
    t = np.array([o.t_s for o in scenario.observations])
    out = []
    for m in markers:
        if isinstance(m, str):
            if t.size < 2:
                continue
            i = int(np.argmax(np.diff(t)))          # gap between update i+1 and i+2 (1-based)
            out.append(i + 1 if m == "before_gap" else i + 2)
        else:
            out.append(int(m))
    return out


def execute(spec: RunSpec, scenario=None) -> dict:
    """Run one spec; returns the compact run record stored in ``runs/<run_id>.json``."""
    from hpgm_ros.analysis.experiment import run_experiment
    from hpgm_ros.scenarios.paper import build_scenario

    sc = scenario if scenario is not None else build_scenario(spec.scenario, seed=spec.seed)
    n_obs = len(sc.observations[:spec.max_observations] if spec.max_observations else sc.observations)
    steps = [k if k > 0 else k + n_obs + 1 for k in _resolve_markers(spec.snapshots, sc)]
    steps = [k for k in steps if 1 <= k <= n_obs]
    r = run_experiment(spec.scenario, spec.method, spec.particles, spec.seed, fuse=spec.fuse,
                       config_overrides=spec.overrides or None, max_observations=spec.max_observations,
                       metric_samples=spec.metric_samples, scenario=sc, snapshot_steps=steps,
                       snapshot_particles=spec.snapshot_particles, snapshot_keep_particles=spec.keep_particles,
                       fuse_at_update=spec.fuse_at_update)
    gaps = np.diff([o.t_s for o in sc.observations[:n_obs]])
    return {
        "spec": spec.as_dict(),
        "run_id": spec.run_id,
        "n_observations": r["n_observations"],
        "events_s": {k: float(v) for k, v in sc.events.items()},
        "longest_gap_s": float(gaps.max()) if gaps.size else None,
        "snapshot_steps": {str(m): k for m, k in zip(spec.snapshots, steps, strict=False)},
        "steps": [{k: s.get(k) for k in KEEP_STEP_KEYS} for s in r["steps"]],
        "snapshots": r["snapshots"],
        "failed_at_step": r["failed_at_step"],
        "error": r["error"],
        "first_inconsistent_step": r["first_inconsistent_step"],
        "total_runtime_s": r["total_runtime_s"],
        "bounds": r["bounds"],
        "config": r["config"],
    }


# --------------------------------------------------------------------------------------------
def _stat(values) -> dict | None:
    """Median and spread of finite values: ``median, p25, p75, min, max, n``."""
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return None
    q = np.percentile(v, [50, 25, 75])
    return {"median": float(q[0]), "p25": float(q[1]), "p75": float(q[2]), "min": float(v.min()),
            "max": float(v.max()), "n": int(v.size)}


def _vec_stat(vectors) -> list | None:
    vs = [v for v in vectors if v is not None]
    if not vs:
        return None
    return [_stat([v[i] for v in vs]) for i in range(len(vs[0]))]


def _lost_from(steps: list[dict]) -> int | None:
    """First update from which every later update fails the consistency gate (lazy import: planning
    a study does not load the filter)."""
    from hpgm_ros.analysis.experiment import lost_custody_from

    return lost_custody_from(steps)


def _step(run: dict, index: int) -> dict | None:
    return next((s for s in run["steps"] if s["index"] == index), None)


def summarize_group(runs: list[dict]) -> dict:
    """Per-group statistics over seeds: per-update curves and final values."""
    runs = sorted(runs, key=lambda r: r["spec"]["seed"])
    n_steps = max((r["n_observations"] for r in runs), default=0)
    per_step = []
    for k in range(1, n_steps + 1):
        recs = [_step(r, k) for r in runs]
        recs = [s for s in recs if s is not None]
        per_step.append({
            "index": k,
            "n_runs": len(recs),
            "stage": recs[0]["stage"] if recs else None,
            "entropy": _stat([s["entropy"] for s in recs]),
            "std_enu": _vec_stat([s["std_enu"] for s in recs]),
            "std_inertial": _vec_stat([s["std_inertial"] for s in recs]),
            "crlb_std_enu": _vec_stat([s["crlb_std_enu"] for s in recs]),
            "n_components": _stat([s["n_components"] for s in recs]),
            "n_eff_components": _stat([s["n_eff_components"] for s in recs]),
            "fraction_consistent": (float(np.mean([bool(s["consistent"]) for s in recs
                                                   if s["consistent"] is not None]))
                                    if any(s["consistent"] is not None for s in recs) else None),
        })
    finals = [r["steps"][-1] if r["steps"] and r["failed_at_step"] is None else None for r in runs]
    consistent = [bool(f and f["consistent"]) for f in finals]
    return {
        "seeds": [r["spec"]["seed"] for r in runs],
        "n_runs": len(runs),
        "particles": sorted({r["spec"]["particles"] for r in runs}),
        "n_failed": sum(r["failed_at_step"] is not None for r in runs),
        "failed_at_step": [r["failed_at_step"] for r in runs],
        "errors": sorted({r["error"] for r in runs if r["error"]}),
        "final_consistent": consistent,
        "n_final_consistent": int(sum(consistent)),
        "lost_from_step": [_lost_from(r["steps"]) for r in runs],
        "first_inconsistent_step": [r["first_inconsistent_step"] for r in runs],
        "final_std_enu": _vec_stat([f["std_enu"] if f else None for f in finals]),
        "final_std_inertial": _vec_stat([f["std_inertial"] if f else None for f in finals]),
        "final_crlb_std_enu": _vec_stat([f["crlb_std_enu"] if f else None for f in finals]),
        "final_entropy": _stat([f["entropy"] if f else None for f in finals]),
        "final_nees": _stat([f["nees"] if f else None for f in finals]),
        "final_n_eff_components": _stat([f["n_eff_components"] if f else None for f in finals]),
        "runtime_s": _stat([r["total_runtime_s"] for r in runs]),
        "per_step": per_step,
    }


def _med(v):
    return None if v is None else [None if s is None else s["median"] for s in v]


def _ratio(a, b):
    if a is None or b is None:
        return None
    return [None if (x is None or y is None or y == 0) else x / y for x, y in zip(a, b, strict=False)]


def _example1(by: dict[str, list[dict]], groups: dict) -> dict | None:
    """Table 2 of the paper (NRHO: H-PGM against KF-PGM at their first and last updates)."""
    if not {"nrho:hpgm", "nrho:kfpgm"} <= groups.keys():
        return None
    h, kf = by["nrho:hpgm"], by["nrho:kfpgm"]
    kf_iod = GROUPS["nrho:kfpgm"]["overrides"].get("kf", {}).get("fit_observations", 8)
    table = {
        "hpgm_start": _vec_stat([(_step(r, 1) or {}).get("std_inertial") for r in h]),
        "hpgm_end": groups["nrho:hpgm"]["final_std_inertial"],
        "kfpgm_start": _vec_stat([(_step(r, kf_iod) or {}).get("std_inertial") for r in kf]),
        "kfpgm_end": groups["nrho:kfpgm"]["final_std_inertial"],
        "hpgm_start_enu": _vec_stat([(_step(r, 1) or {}).get("std_enu") for r in h]),
        "hpgm_end_enu": groups["nrho:hpgm"]["final_std_enu"],
        "kfpgm_start_enu": _vec_stat([(_step(r, kf_iod) or {}).get("std_enu") for r in kf]),
        "kfpgm_end_enu": groups["nrho:kfpgm"]["final_std_enu"],
    }
    ratio_seed = []
    for a in h:
        b = next((r for r in kf if r["spec"]["seed"] == a["spec"]["seed"]), None)
        if b and a["steps"] and b["steps"] and a["steps"][-1]["std_enu"] and b["steps"][-1]["std_enu"]:
            ratio_seed.append(_ratio(b["steps"][-1]["std_enu"], a["steps"][-1]["std_enu"]))
    return {
        "table2": table, "kfpgm_iod_update": kf_iod,
        "prior_box_sigma": _box_sigma(h[0]["config"]) if h and h[0].get("config") else None,
        "kfpgm_over_hpgm_final_enu": _vec_stat(ratio_seed),
        "paper_kfpgm_over_hpgm_final": _ratio(PAPER["table2"]["kfpgm_end"], PAPER["table2"]["hpgm_end"]),
        "hpgm_over_crlb_final_enu": _ratio(_med(groups["nrho:hpgm"]["final_std_enu"]),
                                           _med(groups["nrho:hpgm"]["final_crlb_std_enu"])),
    }


def _trajectory_example(name: str, by: dict[str, list[dict]], groups: dict) -> dict | None:
    """Examples 2 (L2, with the gap) and 3 (butterfly): per group, the final state and, for the L2,
    the updates either side of the gap."""
    sc = "l2" if name == "example2" else "butterfly"
    labels = [g for g in STUDY_GROUPS[name] if g in by]
    if not labels:
        return None
    res = {}
    for g in labels:
        rs = by[g]
        d = {"final_std_enu": groups[g]["final_std_enu"], "final_n_eff_components": groups[g]["final_n_eff_components"],
             "n_final_consistent": groups[g]["n_final_consistent"], "n_runs": groups[g]["n_runs"],
             "lost_from_step": groups[g]["lost_from_step"], "failed_at_step": groups[g]["failed_at_step"],
             "final_entropy": groups[g]["final_entropy"],
             "n_updates": max((len(r["steps"]) for r in rs), default=0)}
        if sc == "l2":
            for mk in ("before_gap", "after_gap"):
                ks = [r["snapshot_steps"].get(mk) for r in rs]
                recs = [_step(r, k) if k else None for r, k in zip(rs, ks, strict=True)]
                snaps = [r["snapshots"].get(str(k)) if k else None for r, k in zip(rs, ks, strict=True)]
                d[mk] = {
                    "update": _stat(ks),
                    "t_h": _stat([s["t_s"] / 3600.0 if s else None for s in recs]),
                    "std_enu": _vec_stat([s["std_enu"] if s else None for s in recs]),
                    "n_eff_components": _stat([s["n_eff_components"] if s else None for s in recs]),
                    "fraction_consistent": (float(np.mean([bool(s and s["consistent"]) for s in recs]))
                                            if recs else None),
                    "prior_std_enu": _vec_stat([s["prior_std_enu"] if s else None for s in snaps]),
                }
            d["t_l2_h"] = _stat([r["events_s"].get("t_l2_s", float("nan")) / 3600.0 for r in rs])
            d["final_t_h"] = _stat([r["steps"][-1]["t_s"] / 3600.0 if r["steps"] else None for r in rs])
        res[g] = d
    return res


def _example2(by: dict[str, list[dict]], groups: dict) -> dict | None:
    return _trajectory_example("example2", by, groups)


def _example3(by: dict[str, list[dict]], groups: dict) -> dict | None:
    return _trajectory_example("example3", by, groups)


def _limitations(by: dict[str, list[dict]], groups: dict) -> dict:
    """Figs. 11-12: where the linear KF-PGM and the purely recursive PGM-I lose the target."""
    res = {}
    for g in ("nrho:kfpgm-linear", "nrho:pgm1"):
        if g in by:
            res[g] = {"lost_from_step": groups[g]["lost_from_step"],
                      "first_inconsistent_step": groups[g]["first_inconsistent_step"],
                      "failed_at_step": groups[g]["failed_at_step"],
                      "n_final_consistent": groups[g]["n_final_consistent"], "n_runs": groups[g]["n_runs"],
                      "lost_from": _stat(groups[g]["lost_from_step"]),
                      "final_nees": groups[g]["final_nees"]}
    return res


def _fig13(by: dict[str, list[dict]], groups: dict) -> dict:
    """Fig. 13: the entropy of every method along the NRHO pass."""
    res = {}
    for m in FIG13_METHODS:
        g = f"nrho:{m}"
        if g not in by:
            continue
        ent = groups[g]["per_step"]
        res[m] = {"entropy": [s["entropy"] for s in ent],
                  "n_final_consistent": groups[g]["n_final_consistent"], "n_runs": groups[g]["n_runs"],
                  "lost_from_step": groups[g]["lost_from_step"],
                  "final_std_enu": groups[g]["final_std_enu"],
                  "uptick_1_to_2": _stat([_d(r, 2, 1) for r in by[g]]),
                  "runtime_s": groups[g]["runtime_s"]}
    return res


def _fig14(by: dict[str, list[dict]], groups: dict) -> dict | None:
    """Fig. 14: the entropy difference each fused characteristic makes against plain H-PGM."""
    if "nrho:hpgm" not in by:
        return None
    base = {r["spec"]["seed"]: r for r in by["nrho:hpgm"]}
    res = {}
    for g in STUDY_GROUPS["fig14"][1:]:
        name = g.split("+", 1)[1]
        if g not in by:
            continue
        rs = by[g]
        at = GROUPS[g]["fuse_at_update"]
        n = max((r["n_observations"] for r in rs), default=0)
        diffs = []
        for k in range(1, n + 1):
            vals = []
            for r in rs:
                b = base.get(r["spec"]["seed"])
                s, c = _step(r, k), _step(b, k) if b else None
                if s and c and s["entropy"] is not None and c["entropy"] is not None:
                    vals.append(s["entropy"] - c["entropy"])
            diffs.append(_stat(vals))
        fused = [(_step(r, at) or {}).get("fused_fraction") for r in rs]
        res[name] = {"entropy_diff": diffs, "fuse_at_update": at, "failed_at_step": groups[g]["failed_at_step"],
                     "errors": groups[g]["errors"], "n_failed": groups[g]["n_failed"],
                     "n_final_consistent": groups[g]["n_final_consistent"], "n_runs": groups[g]["n_runs"],
                     "fused_fraction": _stat(fused),
                     "final_std_enu": groups[g]["final_std_enu"]}
    return res


#: Each study's analysis, in the order of the result: (runs by group, group summaries) -> its
#: section of ``studies``, or None when its groups did not run.
STUDY_ANALYSES: dict[str, Callable[[dict, dict], dict | None]] = {
    "example1": _example1, "example2": _example2, "example3": _example3, "limitations": _limitations,
    "fig13": _fig13, "fig14": _fig14,
}


def analyze(runs: Iterable[dict], studies: Iterable[str] = STUDIES) -> dict:
    """Study results from run records (:func:`execute`); every number a median over seeds with
    its spread, plus the per-seed verdicts (one function per study, :data:`STUDY_ANALYSES`)."""
    by: dict[str, list[dict]] = {}
    for r in runs:
        by.setdefault(r["spec"]["group"], []).append(r)
    groups = {label: summarize_group(rs) for label, rs in by.items()}
    wanted = set(studies)
    results = {name: fn(by, groups) for name, fn in STUDY_ANALYSES.items() if name in wanted}
    return {"groups": groups, "studies": {k: v for k, v in results.items() if v is not None}}


def _box_sigma(config: dict) -> list[float]:
    """Sigma of the uniform prior box (half-widths a: sigma = a / sqrt(3)), km and km/s."""
    a, b = float(config["prior_position_km"]), float(config["prior_velocity_km_s"])
    return [a / math.sqrt(3.0)] * 3 + [b / math.sqrt(3.0)] * 3


def _d(run: dict, k: int, j: int) -> float | None:
    a, b = _step(run, k), _step(run, j)
    if a is None or b is None or a["entropy"] is None or b["entropy"] is None:
        return None
    return a["entropy"] - b["entropy"]


# --------------------------------------------------------------------------------------------
def _g(x, spec=".4g") -> str:
    return "-" if x is None else format(x, spec)


def _ms(s: dict | None, spec=".4g") -> str:
    """median [p25, p75]"""
    if s is None:
        return "-"
    if s["n"] == 1:
        return format(s["median"], spec)
    return f"{format(s['median'], spec)} [{format(s['p25'], spec)}, {format(s['p75'], spec)}]"


def _seeds(v: list) -> str:
    return ", ".join("-" if x is None else str(x) for x in v)


_AX = ("x", "y", "z", "vx", "vy", "vz")
_AX_ENU = ("E", "N", "U", "vE", "vN", "vU")


def _per_update_rows(names: Sequence[str], series: Sequence[list]) -> list[str]:
    """Markdown rows of a table with one row per update and one column per series of stats
    (``"-"`` where a series is shorter)."""
    n = max(len(v) for v in series)
    rows = ["| update | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k in range(n):
        rows.append(f"| {k + 1} | " + " | ".join(_ms(v[k], ".3g") if k < len(v) else "-" for v in series) + " |")
    return rows


def render_markdown(results: dict, figures: Mapping[str, str] | None = None) -> str:
    """The generated part of docs/RESULTS.md from ``results.json`` (tables, verdicts, figures).

    ``figures`` maps a figure key (see :mod:`hpgm_ros.analysis.plots`) to a relative path to embed.
    """
    figures = dict(figures or {})
    meta = results.get("meta", {})
    st = results.get("analysis", {}).get("studies", {})
    groups = results.get("analysis", {}).get("groups", {})
    L: list[str] = []
    add = L.append

    def fig(key: str, caption: str):
        if key in figures:
            add(f"\n![{caption}]({figures[key]})\n")

    add(f"Command: `{meta.get('command', '?')}`  ")
    add(f"Profile `{meta.get('profile')}`: {meta.get('seeds')} seeds per result, particles "
        + ", ".join(f"{k} {v}" for k, v in (meta.get("particles") or {}).items())
        + f", {meta.get('metric_samples')} posterior draws per update for entropy/HPD; "
        f"{meta.get('n_runs')} runs ({meta.get('n_skipped', 0)} reused from an earlier invocation), "
        f"{meta.get('jobs')} jobs, wall time {_g(meta.get('wall_s'), '.0f')} s.  ")
    v = meta.get("versions", {})
    add("Versions: " + ", ".join(f"{k} {val}" for k, val in v.items())
        + (" (of the runs)" if meta.get("report_versions") else "") + ".  ")
    if meta.get("report_versions"):
        add("Report rendered with: " + ", ".join(f"{k} {val}" for k, val in meta["report_versions"].items()) + ".  ")
    add(f"Machine: {meta.get('machine', '?')}.")
    add("")
    add("Every number is the median over seeds, with the interquartile range [p25, p75] in brackets; "
        "per-seed verdicts list the seeds in order.")

    e1 = st.get("example1")
    if e1:
        t = e1["table2"]
        add("\n### Example 1: 9:2 NRHO first pass (Table 2)\n")
        add("Sigmas in ECI axes (the paper's frame is called \"topocentric\"; see the discussion), "
            f"\"start\" = after update 1 for H-PGM and after the IOD (update {e1['kfpgm_iod_update']}) for KF-PGM.\n")
        add("| component | paper KF-PGM start | ours | paper KF-PGM end | ours | paper H-PGM start | ours "
            "| paper H-PGM end | ours |")
        add("|---|---|---|---|---|---|---|---|---|")
        P = PAPER["table2"]
        unit = ["km"] * 3 + ["km/s"] * 3
        for i, ax in enumerate(_AX):
            cells = []
            for key in ("kfpgm_start", "kfpgm_end", "hpgm_start", "hpgm_end"):
                cells += [_g(P[key][i], ".5g"), _ms(t[key][i] if t[key] else None)]
            add(f"| {ax} ({unit[i]}) | " + " | ".join(cells) + " |")
        add("\nThe same in the site's ENU axes (inertial velocity on E, N, U), beside the paper's "
            "\"topocentric\" numbers:\n")
        add("| component | paper KF-PGM start | ours | paper KF-PGM end | ours | paper H-PGM start | ours "
            "| paper H-PGM end | ours | CRLB end |")
        add("|---|---|---|---|---|---|---|---|---|---|")
        crlb = groups.get("nrho:hpgm", {}).get("final_crlb_std_enu")
        for i, ax in enumerate(_AX_ENU):
            cells = []
            for key in ("kfpgm_start", "kfpgm_end", "hpgm_start", "hpgm_end"):
                v = t[key + "_enu"]
                cells += [_g(P[key][i], ".5g"), _ms(v[i] if v else None)]
            cells.append(_ms(crlb[i] if crlb else None))
            add(f"| {ax} ({unit[i]}) | " + " | ".join(cells) + " |")
        box = e1.get("prior_box_sigma")
        if box:
            add(f"\nThe paper's H-PGM \"start\" is the IOD stage, i.e. the uniform prior box, whose sigma is "
                f"{box[0]:.6g} km and {box[3]:.5g} km/s on every axis of any rotated frame; ours is after update 1.")
        r = e1.get("kfpgm_over_hpgm_final_enu")
        pr = e1.get("paper_kfpgm_over_hpgm_final")
        if r:
            add("\nKF-PGM / H-PGM final sigma ratio per axis (per-seed ratios, ENU): "
                + ", ".join(f"{a} {_ms(s, '.3g')}" for a, s in zip(_AX_ENU, r, strict=False))
                + "; paper (its frame): " + ", ".join(f"{a} {x:.3g}" for a, x in zip(_AX, pr, strict=False)) + ".")
        for g in STUDY_GROUPS["example1"]:
            if g in groups:
                d = groups[g]
                add(f"\n{GROUPS[g]['title']}: final estimate consistent in {d['n_final_consistent']}/{d['n_runs']} "
                    f"seeds; custody lost from update (per seed): {_seeds(d['lost_from_step'])}; runtime "
                    f"{_ms(d['runtime_s'], '.1f')} s per run.")
        fig("fig4", "Fig. 4: H-PGM after 2 PGM-II updates and at the end of the pass")
        fig("fig5", "Fig. 5: KF-PGM at the IOD and at the end of the pass")

    for name, title in (("example2", "Example 2: L2 approach, daily observations and the multi-day gap"),
                        ("example3", "Example 3: southern butterfly, one orbit")):
        e = st.get(name)
        if not e:
            continue
        add(f"\n### {title}\n")
        if name == "example2":
            add("| method | estimate | update (t, h) | sigma E; N; U (km) | sigma vE; vN; vU (km/s) "
                "| eff. components | consistent |")
            add("|---|---|---|---|---|---|---|")

            def vec(v, lo, hi):
                return "-" if v is None else "; ".join(_ms(x) for x in v[lo:hi])
            for g, d in e.items():
                bg, ag = d["before_gap"], d["after_gap"]
                t = GROUPS[g]["title"]

                def when(x):
                    return (f"{_g(x['update'] and x['update']['median'], '.0f')} "
                            f"({_g(x['t_h'] and x['t_h']['median'], '.1f')})")
                add(f"| {t} | last before the gap | {when(bg)} | {vec(bg['std_enu'], 0, 3)} | {vec(bg['std_enu'], 3, 6)} "
                    f"| {_ms(bg['n_eff_components'], '.2g')} | {_g(bg['fraction_consistent'], '.0%')} |")
                add(f"| {t} | a priori after the gap (propagated particles) | {when(ag)} | {vec(ag['prior_std_enu'], 0, 3)} "
                    f"| {vec(ag['prior_std_enu'], 3, 6)} | - | - |")
                add(f"| {t} | first update after the gap | {when(ag)} | {vec(ag['std_enu'], 0, 3)} "
                    f"| {vec(ag['std_enu'], 3, 6)} | {_ms(ag['n_eff_components'], '.2g')} "
                    f"| {_g(ag['fraction_consistent'], '.0%')} |")
                add(f"| {t} | final (~12 d after L2) | {d['n_updates']} ({_ms(d.get('final_t_h'), '.1f')}) "
                    f"| {vec(d['final_std_enu'], 0, 3)} | {vec(d['final_std_enu'], 3, 6)} "
                    f"| {_ms(d['final_n_eff_components'], '.2g')} | {d['n_final_consistent']}/{d['n_runs']} |")
            add("\nCustody lost from update (per seed): " + "; ".join(
                f"{GROUPS[g]['title']}: {_seeds(d['lost_from_step'])}" for g, d in e.items()) + ".")
            any_d = next(iter(e.values()))
            add(f"\nL2 passage at t = {_g(any_d['t_l2_h'] and any_d['t_l2_h']['median'], '.1f')} h.  The a priori "
                "sigmas are sample sigmas of posterior particles propagated over the gap (the snapshot draws).")
            fig("fig6_7", "Figs. 6-7: L2 approach, a priori and posterior at the first update after the gap")
            fig("fig8", "Fig. 8: L2 approach, final estimates")
        else:
            add("| method | final sigma E, N, U (km) | final sigma vE, vN, vU (km/s) | final entropy (nats) "
                "| final eff. components | final consistent | custody lost from (per seed) |")
            add("|---|---|---|---|---|---|---|")
            for g, d in e.items():
                v6 = d["final_std_enu"]
                add(f"| {GROUPS[g]['title']} | {'-' if v6 is None else '; '.join(_ms(s) for s in v6[:3])} "
                    f"| {'-' if v6 is None else '; '.join(_ms(s) for s in v6[3:])} | {_ms(d['final_entropy'], '.3g')} "
                    f"| {_ms(d['final_n_eff_components'], '.2g')} | {d['n_final_consistent']}/{d['n_runs']} "
                    f"| {_seeds(d['lost_from_step'])} |")
            fig("fig9", "Fig. 9: butterfly, final estimates")
            fig("fig10", "Fig. 10: butterfly, entropy per update")

    lim = st.get("limitations")
    if lim:
        add("\n### Limitations (section 5): KF-PGM with a linear fit, pure PGM-I\n")
        add("| method | custody lost from update (per seed) | median | final consistent | final NEES |")
        add("|---|---|---|---|---|")
        for g, d in lim.items():
            add(f"| {GROUPS[g]['title']} | {_seeds(d['lost_from_step'])} | {_ms(d['lost_from'], '.2g')} "
                f"| {d['n_final_consistent']}/{d['n_runs']} | {_ms(d['final_nees'], '.3g')} |")
        add("\nPaper: KF-PGM with a linear fit is inconsistent after one PGM-I update (Fig. 11); pure "
            f"PGM-I becomes inconsistent after {PAPER['pgm1_lost_after_updates']} updates (Fig. 12).  "
            "\"Custody lost from update k\": from update k on, every update fails the gate (NEES <= 22.46 "
            "and truth HPD <= 0.999); \"-\" = never lost.")
        fig("fig11_12", "Figs. 11-12: limitations")

    f13 = st.get("fig13")
    if f13:
        add("\n### Fig. 13: entropy per update, six methods, Example 1 observations\n")
        for row in _per_update_rows([GROUPS[f"nrho:{m}"]["title"] for m in f13], [d["entropy"] for d in f13.values()]):
            add(row)
        add("\n| method | H(2) - H(1) (nats; > 0 = the paper's uptick) | final consistent | custody lost from "
            "(per seed) | runtime (s) |")
        add("|---|---|---|---|---|")
        for m, d in f13.items():
            add(f"| {GROUPS[f'nrho:{m}']['title']} | {_ms(d['uptick_1_to_2'], '.3g')} | "
                f"{d['n_final_consistent']}/{d['n_runs']} | {_seeds(d['lost_from_step'])} | {_ms(d['runtime_s'], '.1f')} |")
        fig("fig13", "Fig. 13: entropy per update")

    f14 = st.get("fig14")
    if f14:
        add("\n### Fig. 14: entropy difference to the baseline (H-PGM, no fusion) when characteristics are "
            "fused after update 1\n")
        for row in _per_update_rows(list(f14), [d["entropy_diff"] for d in f14.values()]):
            add(row)
        add("\n| fused | at update | fraction of particles inside the band there | runs failed (at update) | "
            "final consistent | final sigma E, N, U (km) |")
        add("|---|---|---|---|---|---|")
        for name, d in f14.items():
            v6 = d["final_std_enu"]
            add(f"| {name} | {d['fuse_at_update']} | {_ms(d['fused_fraction'], '.3g')} "
                f"| {d['n_failed']} ({_seeds(d['failed_at_step'])}) "
                f"| {d['n_final_consistent']}/{d['n_runs']} | {'-' if v6 is None else '; '.join(_ms(s) for s in v6[:3])} |")
        errs = sorted({e for d in f14.values() for e in d["errors"]})
        if errs:
            add("\nErrors: " + "; ".join(f"`{e}`" for e in errs))
        fig("fig14", "Fig. 14: entropy difference to the baseline")

    if groups:
        add("\n### Runtime per run (s, filter + metrics, one single-threaded worker)\n")
        add("| group | particles | runs | runtime median [p25, p75] | max |")
        add("|---|---|---|---|---|")
        for g, d in groups.items():
            rt = d["runtime_s"]
            add(f"| {g} | {', '.join(str(p) for p in d['particles'])} | {d['n_runs']} | {_ms(rt, '.1f')} "
                f"| {_g(rt and rt['max'], '.1f')} |")
        add(f"\nSum over runs: {_g(meta.get('cpu_s_sum'), '.0f')} s.")
    return "\n".join(L) + "\n"
