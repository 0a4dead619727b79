"""The stage refactor of the filter driver reproduces the pre-refactor numbers.

``data/filter_stages_reference.json`` was written by ``python test/test_filter_stages.py --write``
on the *pre-refactor* driver (string dispatch in ``filters/hpgm.py``, commit 41245b2): for each
method (and the PGM-I variants, posteriors, fusion orders and the gate) a short NRHO run, 2000
particles, the first 4 observations, seed 3.  The refactored driver must draw the same random
numbers in the same order, so every number agrees to ``rtol=1e-9`` (not bit-level: a CPU with
another SIMD path or BLAS may differ in the last bits; on the recording machine the runs are
bit-identical, see the ``sha256`` entries, which are printed, not asserted).
"""
from __future__ import annotations

import functools
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.filters.kfpgm import KFPGMConfig
from hpgm_ros.filters.pgm1 import PGM1Config
from hpgm_ros.filters.pgm2 import MCMCConfig, PGM2Config
from hpgm_ros.filters.sigma_points import UnscentedParams
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel

try:
    from hpgm_ros.scenarios.bounds import bounds_from_orbit
except ImportError:  # the pre-refactor layout, used to record the reference
    from hpgm_ros.analysis.experiment import bounds_from_orbit

REFERENCE = Path(__file__).parent / "data" / "filter_stages_reference.json"
N_OBS = 4
SEED = 3
# propagator="numpy": the reference was recorded with the numpy propagator (the default then);
# the default numba one agrees with it to the integration tolerance, not to the bit
_FAST = dict(n_particles=2000, pgm2=PGM2Config(mcmc=MCMCConfig(n_chains=60)), propagator="numpy")

#: name -> (FilterConfig keywords, characteristics to bound or None)
CASES = {
    "hpgm": (dict(method="hpgm"), None),
    "hpgm-ekf": (dict(method="hpgm", pgm1=PGM1Config(variant="ekf")), None),
    "hpgm-ukf": (dict(method="hpgm", pgm1=PGM1Config(variant="ukf")), None),
    "hpgm-resample": (dict(method="hpgm", pgm1=PGM1Config(posterior="resample")), None),
    "hpgm-fuse-after": (dict(method="hpgm", fuse=("range",)), ("range",)),
    "hpgm-fuse-before": (dict(method="hpgm", fuse=("range", "rates"), fuse_order="before"), ("range", "rates")),
    "hpgm-gate": (dict(method="hpgm", gate_probability=0.9999), None),
    "hpgm-gate-refuses": (dict(method="hpgm", gate_probability=0.05), None),
    "pgm1": (dict(method="pgm1"), None),
    "pgm1-ukf": (dict(method="pgm1", pgm1=PGM1Config(variant="ukf"), n_components=3), None),
    "pgm2": (dict(method="pgm2"), None),
    "pgm2-ukf": (dict(method="pgm2-ukf", ukf=UnscentedParams(alpha=0.9, kappa=0.5)), None),
    "pgm2-ukf-gate-refuses": (dict(method="pgm2-ukf", gate_probability=0.05), None),
    "pgm2-enkf": (dict(method="pgm2-enkf", n_pgm2=1), None),
    "kfpgm": (dict(method="kfpgm", kf=KFPGMConfig(3, 2, (9.0e4, 5.0e5))), None),
    "kfpgm-fuse": (dict(method="kfpgm", kf=KFPGMConfig(2, 1), fuse=("range",)), ("range",)),
}


def _num(v):
    return None if v is None else float(v)


@functools.lru_cache(maxsize=1)
def _scenario():
    return build_scenario("nrho", seed=SEED)


def run_case(name: str, with_truth: bool = False, **extra) -> dict:
    """Run one case (``extra``: more FilterConfig keywords); numbers per step and a summary of the
    final state (JSON-ready); ``with_truth``: also the truth's NEES under the final moment match."""
    kw, bounded = CASES[name]
    sc = _scenario()
    sensor = AzElModel(sc.site, sc.model)
    bounds = bounds_from_orbit(sc, list(bounded)) if bounded else None
    filt = Filter(FilterConfig(**{**_FAST, **kw, **extra}), sensor, bounds)
    st = filt.initial_state()
    rng = np.random.default_rng(SEED)
    steps, digest = [], hashlib.sha256()
    for o in sc.observations[:N_OBS]:
        st, info = filt.update(st, o, rng)
        steps.append(dict(stage=info.stage, index=info.index, n_components=info.n_components,
                          n_particles=info.n_particles, n_lost=info.n_lost, fused=list(info.fused),
                          gated=info.gated, accept_rate=_num(info.accept_rate), ess=_num(info.ess),
                          log_evidence=_num(info.log_evidence), fused_fraction=_num(info.fused_fraction),
                          gate_d2=_num(info.gate_d2)))
        if st.particles is not None:
            digest.update(np.ascontiguousarray(st.particles).tobytes())
            digest.update(np.ascontiguousarray(st.mixture.weights).tobytes())
    out = dict(steps=steps, sha256=digest.hexdigest(), n_updates=st.n_updates,
               characteristics_fused=st.characteristics_fused)
    if st.particles is not None:
        m, P = st.mixture.moment_match()
        out.update(particle_mean=st.particles.mean(axis=0).tolist(), particle_std=st.particles.std(axis=0).tolist(),
                   mixture_mean=m.tolist(), mixture_cov_diag=np.diag(P).tolist(),
                   weights=sorted(st.mixture.weights.tolist()), label_counts=np.bincount(st.labels).tolist())
        if with_truth:
            e = m - sc.truth_eci(np.array([st.t_s]))[0]
            out["truth_nees"] = float(e @ np.linalg.solve(P, e))
    # the next draw of the generator: the same number of draws were taken
    out["next_draw"] = float(rng.random())
    return out


def _close(a, b, path: str) -> None:
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            if k != "sha256":
                _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert b == pytest.approx(a, rel=1e-9, abs=1e-300), path
    else:
        assert a == b, path


@pytest.fixture(scope="module")
def reference():
    return json.loads(REFERENCE.read_text())


def test_reference_covers_every_method(reference):
    from hpgm_ros.filters.hpgm import METHODS
    assert set(reference) - {"_platform_canary"} == set(CASES)
    # every method but hpgm-refine (RefineStage after PGM-I), which test_refine.py checks against the CRLB
    assert {CASES[c][0]["method"] for c in CASES} == set(METHODS) - {"hpgm-refine"}


#: Step fields that do not depend on the last bits of the arithmetic (the schedule and its decisions).
_STRUCTURE = ("stage", "index", "n_particles", "fused")


def platform_canary() -> str:
    """sha256 of a computation through numpy's SIMD transcendental kernels and the BLAS: it
    differs between machines whose floating-point paths differ (AVX-512 vs AVX2, OpenBLAS core)."""
    x = np.linspace(-3.0, 3.0, 4099)
    a = np.sin(x) * np.exp(x) + np.log1p(x * x) + np.arctan2(x, 1.3) + np.cbrt(x) * np.cos(3.0 * x)
    m = np.outer(a[:64], a[64:128]) @ np.tanh(np.outer(a[128:192], a[:64]))
    return hashlib.sha256(a.tobytes() + m.tobytes()).hexdigest()


@pytest.mark.parametrize("name", list(CASES))
def test_refactored_driver_reproduces_reference(reference, name):
    """The stage schedule always; the numbers only where they can be reproduced.

    The filter is a Monte Carlo method: a last-bit difference in one kernel (another CPU's SIMD
    path or BLAS core) grows through MCMC, clustering and resampling into different numbers, so
    the pinned values are checked (to 1e-9) only on a machine whose floating-point path is the
    recording machine's (same platform canary; there the run is bit-identical, sha256); elsewhere
    only the schedule and its decisions are compared."""
    got = run_case(name)
    ref = reference[name]
    assert [{k: s[k] for k in _STRUCTURE} for s in got["steps"]] == \
        [{k: s[k] for k in _STRUCTURE} for s in ref["steps"]], name
    assert got["n_updates"] == ref["n_updates"] and got["characteristics_fused"] == ref["characteristics_fused"]
    if platform_canary() != reference["_platform_canary"]:
        pytest.skip("another floating-point path than the recording machine's: numbers not comparable")
    assert got["sha256"] == ref["sha256"], f"{name}: not bit-identical on the recording platform"
    _close(ref, got, name)


@pytest.mark.parametrize("name", ["hpgm", "hpgm-fuse-after"])
def test_large_ensemble_shortcuts_are_off_at_or_below_the_threshold(reference, name, monkeypatch):
    """FilterConfig.large_n_threshold: with N = threshold (2000) the shortcuts are off and the run
    is the pinned pre-shortcut run bit for bit (sha256, on the recording platform) and, on any
    machine, array-equal to a run with the shortcuts out of reach; with the threshold one below N
    they are on (here with a 500-point k-means fit, so that the subset is drawn at all) and the
    run differs, with the same schedule and the truth consistent under both estimates."""
    from hpgm_ros.filters import stages

    at = run_case(name, with_truth=True, large_n_threshold=2000)
    never = run_case(name, with_truth=True, large_n_threshold=10**9)
    assert at == never                                       # every number, exactly
    monkeypatch.setattr(stages, "LARGE_N_CLUSTER_FIT_POINTS", 500)
    on = run_case(name, with_truth=True, large_n_threshold=1999)
    assert on["sha256"] != at["sha256"]
    assert [s["stage"] for s in on["steps"]] == [s["stage"] for s in at["steps"]]
    # a comparable estimate: the truth is consistent under both (the means of two Monte Carlo runs
    # of this early, multimodal posterior can differ by more than 3 sigma on one axis: seen on an
    # AVX2 floating-point path, vx 3.6 sigma apart)
    assert at["truth_nees"] < 22.46 and on["truth_nees"] < 22.46, (at["truth_nees"], on["truth_nees"])
    if platform_canary() != reference["_platform_canary"]:
        pytest.skip("another floating-point path than the recording machine's: numbers not comparable")
    assert at["sha256"] == reference[name]["sha256"]


if __name__ == "__main__":  # pragma: no cover - records the reference (run on the pre-refactor driver)
    if "--write" in sys.argv:
        REFERENCE.parent.mkdir(exist_ok=True)
        REFERENCE.write_text(json.dumps({n: run_case(n) for n in CASES}, indent=1) + "\n")
    else:
        ref = json.loads(REFERENCE.read_text())
        for n in CASES:
            print(n, "bit-identical" if run_case(n)["sha256"] == ref[n]["sha256"] else "DIFFERS")
