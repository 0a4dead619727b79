"""The nodes' ``filter.*`` parameters are generated from FilterConfig: every setting reachable, one
name per knob, the node defaults equal to the offline ones (but the documented exceptions), and
docs/NODES.md's table and config/*.yaml in step with the dataclasses."""
from __future__ import annotations

import pathlib
from dataclasses import replace

import pytest
import yaml

from hpgm_ros.filters.hpgm import FilterConfig
from hpgm_ros.filters.pgm2 import MCMCConfig
from hpgm_ros.filters.refine import RefineConfig
from hpgm_ros.nodes import filter_parameters as fp

REPO = pathlib.Path(__file__).resolve().parents[1]


def _tracker_specs():
    from hpgm_ros.nodes.tracker import PARAMETERS
    return {s.name: s for s in PARAMETERS}


def test_every_setting_is_a_parameter_with_a_description():
    paths = [p for p, _v, _t in fp.filter_settings()]
    assert len(paths) == len(set(paths)) > 40
    for must in ("n_particles", "pgm1.variant", "pgm2.mcmc.n_chains", "refine.max_history", "propagator",
                 "kf.range_km", "ukf.kappa", "large_n_threshold"):
        assert must in paths, must
    specs = _tracker_specs()
    for path in paths:
        spec = specs[f"filter.{path}"]
        assert spec.read_only and len(spec.description) > 10, spec
    # one name per knob: the flat names of earlier releases are declared only as deprecated aliases
    assert "n_particles" not in specs
    for old in ("particles", "components", "chains", "burn_in", "pgm1_variant", "pgm1_posterior", "method", "fuse",
                "gate_probability", "min_points"):
        assert specs[old].description.startswith("Deprecated name of filter."), old


def test_node_defaults_are_the_offline_defaults_but_the_gate():
    specs = _tracker_specs()
    node = fp.filter_config_from({n: s.default for n, s in specs.items()})
    assert set(fp.NODE_DEFAULTS) == {"gate_probability"}
    assert node == FilterConfig(gate_probability=0.9999)
    assert fp.filter_config_from({}) == node


def test_nested_and_unset_settings_reach_the_filter():
    p = {"filter.refine.max_history": 100, "filter.propagator": "numba", "filter.pgm2.mcmc.n_chains": 51,
         "filter.kf.range_km": [1.0e5, 4.0e5], "filter.pgm2.prior_components": 12, "filter.method": "hpgm",
         "filter.pgm1.max_linearization_error": 2.5, "filter.fuse": ["range"]}
    cfg = fp.filter_config_from(p)
    assert cfg == replace(FilterConfig(method="hpgm", gate_probability=0.9999, fuse=("range",), propagator="numba"),
                          refine=RefineConfig(max_history=100),
                          pgm2=replace(FilterConfig().pgm2, mcmc=MCMCConfig(n_chains=51), prior_components=12),
                          kf=replace(FilterConfig().kf, range_km=(1.0e5, 4.0e5)),
                          pgm1=replace(FilterConfig().pgm1, max_linearization_error=2.5))
    # the sentinel 0 stands for None ("the method's default")
    unset = fp.filter_config_from({"filter.pgm2.prior_components": 0, "filter.pgm1.max_linearization_error": 0.0})
    assert unset.pgm2.prior_components is None and unset.pgm1.max_linearization_error is None
    with pytest.raises(ValueError, match="kf.poly_degree"):
        fp.filter_config_from({"filter.kf.poly_degree": 99})


def test_the_earlier_parameter_names_still_work_and_conflicts_are_refused(caplog):
    specs = _tracker_specs()
    p = {n: s.default for n, s in specs.items()}
    cfg = fp.filter_config_from({**p, "particles": 5000, "chains": 40, "min_points": 30, "pgm1_variant": "ukf"})
    assert (cfg.n_particles, cfg.pgm2.mcmc.n_chains, cfg.min_points, cfg.pgm2.min_points) == (5000, 40, 30, 30)
    assert cfg.pgm1.variant == "ukf"
    assert "'particles' is deprecated: use filter.n_particles" in caplog.text
    # the same value under both names is fine; different values are refused, naming both
    assert fp.filter_config_from({**p, "particles": 5000, "filter.n_particles": 5000}).n_particles == 5000
    with pytest.raises(ValueError, match="'particles'.*'filter.n_particles'"):
        fp.filter_config_from({**p, "particles": 5000, "filter.n_particles": 7000})
    # a legacy name left at its default changes nothing
    assert fp.filter_config_from({**p, "filter.n_particles": 7000}).n_particles == 7000


def test_the_catalog_declares_the_filter_settings_its_tracks_use():
    from hpgm_ros.nodes.catalog import PARAMETERS
    names = {s.name for s in PARAMETERS}
    filt = {f"filter.{p}" for p, _v, _t in fp.filter_settings()}
    assert filt - names == {"filter.fuse", "filter.fuse_order", "filter.gate_probability"}
    assert {s.name: s.default for s in PARAMETERS}["filter.prior_velocity_km_s"] == 3.0


def test_the_catalogs_legacy_prior_velocity_follows_the_catalog_default():
    """The catalog's prior box default (3 km/s) differs from the tracker's (100): its earlier name
    ``prior_velocity_km_s`` set explicitly to 100 must give 100, and left alone the catalog's 3."""
    from hpgm_ros.nodes.catalog import _CATALOG_DEFAULTS, _FIXED_FILTER, PARAMETERS
    p = {s.name: s.default for s in PARAMETERS}
    node = {n: v for n, (v, _) in _CATALOG_DEFAULTS.items() if n.startswith("filter.")}
    assert p["prior_velocity_km_s"] == 3.0
    assert fp.filter_config_from({**p, **_FIXED_FILTER}, node).prior_velocity_km_s == 3.0
    wide = fp.filter_config_from({**p, **_FIXED_FILTER, "prior_velocity_km_s": 100.0}, node)
    assert wide.prior_velocity_km_s == 100.0


def test_docs_table_is_the_generated_one():
    text = (REPO / "docs" / "NODES.md").read_text(encoding="utf-8")
    assert fp.DOC_BEGIN in text, "docs/NODES.md lost its generated filter table"
    got = text.split(fp.DOC_BEGIN, 1)[1].split(fp.DOC_END, 1)[0]
    assert got == fp.markdown_table(), ("docs/NODES.md's filter table is stale: regenerate it with "
                                        "python -m hpgm_ros.nodes.filter_parameters docs/NODES.md")


def test_update_docs_rewrites_only_the_table(tmp_path):
    doc = tmp_path / "N.md"
    doc.write_text("# head\n" + fp.DOC_BEGIN + "| stale |\n" + fp.DOC_END + "\n\n## next\n", encoding="utf-8")
    assert fp.update_docs(str(doc)) and not fp.update_docs(str(doc))
    text = doc.read_text(encoding="utf-8")
    assert text.startswith("# head\n") and text.endswith(fp.DOC_END + "\n\n## next\n") and "| stale |" not in text
    assert "`filter.refine.max_history`" in text


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


@pytest.mark.parametrize("name", ["nrho", "l2", "butterfly"])
def test_the_shipped_params_files_name_declared_parameters(name):
    doc = yaml.safe_load((REPO / "config" / f"{name}.yaml").read_text(encoding="utf-8"))
    params = _flatten(doc["tracker"]["ros__parameters"])
    unknown = sorted(set(params) - set(_tracker_specs()) - {"use_sim_time"})
    assert unknown == [], f"config/{name}.yaml sets parameters the tracker does not declare: {unknown}"
    cfg = fp.filter_config_from(params)
    assert cfg.fuse == ("range",) and cfg.n_particles == 20000


def test_the_catalogs_gaussian_mode_and_dask_parameters():
    from hpgm_ros.commands.runner import InsecureSchedulerError
    from hpgm_ros.nodes.catalog import PARAMETERS, executor_from, gaussian_config_from
    from hpgm_ros.tracking.gaussian_mode import GaussianModeConfig

    specs = {s.name: s for s in PARAMETERS}
    p = {s.name: s.default for s in PARAMETERS}
    assert gaussian_config_from(p) == GaussianModeConfig()          # the defaults are the catalog's
    for name in ("gaussian.enabled", "gaussian.enter_after", "gaussian.gate_probability", "gaussian.particles",
                 "dask.jobs", "dask.scheduler", "dask.tls_ca", "dask.tls_cert", "dask.tls_key"):
        assert specs[name].read_only, name                           # start-up only: they build the catalog
    g = gaussian_config_from({**p, "gaussian.enabled": False, "gaussian.enter_after": 4,
                              "gaussian.gate_probability": 0.999, "gaussian.particles": 200})
    assert g == GaussianModeConfig(enabled=False, enter_after=4, gate_probability=0.999, particles=200)
    assert specs["dask.jobs"].default == 0 and executor_from(p) is None   # in this process by default
    with pytest.raises(InsecureSchedulerError):                      # never a plain-TCP scheduler from the node
        executor_from({**p, "dask.scheduler": "tcp://127.0.0.1:8786"})
    with pytest.raises(InsecureSchedulerError):                      # TLS needs its credentials
        executor_from({**p, "dask.scheduler": "tls://127.0.0.1:8786"})
