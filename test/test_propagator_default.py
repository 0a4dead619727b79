"""The filter's default propagator: numba where it imports (its kernel built by the install step),
numpy as the fallback (said once in the log), HPGM_PROPAGATOR to force one."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hpgm_ros.astro import dynamics
from hpgm_ros.filters.hpgm import FilterConfig

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_override(monkeypatch):
    monkeypatch.delenv(dynamics.BACKEND_ENV, raising=False)


def test_default_is_numba_where_it_imports(no_override):
    want = "numba" if dynamics.backend_available("numba") else "numpy"
    assert dynamics.default_backend() == want
    assert FilterConfig().propagator == want
    assert FilterConfig(propagator="numpy").propagator == "numpy"     # an explicit choice stays
    assert FilterConfig(method="hpgm").ensemble().backend == want      # and reaches the stages


def test_numpy_is_the_fallback_and_says_so_once(no_override, monkeypatch, caplog):
    real = dynamics.backend_available
    monkeypatch.setattr(dynamics, "backend_available", lambda b: b == "numpy" or (b != "numba" and real(b)))
    monkeypatch.setattr(dynamics, "_fallback_said", False)
    with caplog.at_level(logging.WARNING, logger="hpgm_ros.propagator"):
        assert dynamics.default_backend() == "numpy"
        assert dynamics.default_backend() == "numpy"
        assert FilterConfig().propagator == "numpy"
    said = [r for r in caplog.records if r.name == "hpgm_ros.propagator"]
    assert len(said) == 1 and "numpy" in said[0].getMessage() and "numba" in said[0].getMessage()
    assert "numba does not import" in dynamics.default_backend_reason()
    assert dynamics.warm_up("numpy") == {"backend": "numpy", "seconds": 0.0, "compiled": None}


def test_environment_forces_a_backend(monkeypatch):
    monkeypatch.setenv(dynamics.BACKEND_ENV, "numpy")
    assert dynamics.default_backend() == "numpy" == FilterConfig().propagator
    assert dynamics.default_backend_reason() == "HPGM_PROPAGATOR=numpy"
    monkeypatch.setenv(dynamics.BACKEND_ENV, "fortran")
    with pytest.raises(ValueError, match="HPGM_PROPAGATOR"):
        dynamics.default_backend()
    if not dynamics.backend_available("numba"):
        monkeypatch.setenv(dynamics.BACKEND_ENV, "numba")
        with pytest.raises(RuntimeError, match="numba"):
            dynamics.default_backend()


def test_default_backend_runs_and_agrees_with_numpy(no_override):
    """Whatever the default is, it carries a cloud like the numpy core to the tolerance."""
    x0 = np.array([1.0221, 0.0, -0.1821, 0.0, -0.1033, 0.0])            # near the 9:2 NRHO, synodic nondim
    X = x0 + np.random.default_rng(5).normal(0.0, 1e-4, (40, 6))
    a = dynamics.propagate(X, 0.0, [0.3, 1.2], backend="numpy")
    b = dynamics.propagate(X, 0.0, [0.3, 1.2], backend=dynamics.default_backend())
    assert np.array_equal(a.status, b.status)
    assert np.max(np.abs(a.states - b.states)) < 1e-7


@pytest.mark.skipif(not dynamics.backend_available("numba"), reason="numba not installed")
def test_install_step_left_a_cache_so_no_test_compiles():
    """scripts/_venv.sh ran ``python -m hpgm_ros warmup``: a new process loads the kernel from
    numba's cache (it does not compile), in seconds, and says where the cache is."""
    if not (Path(sys.prefix) / ".hpgm_ros-warmup.stamp").exists():
        pytest.skip("this interpreter's venv was not set up by scripts/_venv.sh (no warm-up stamp)")
    env = {k: v for k, v in os.environ.items() if k != dynamics.BACKEND_ENV}
    out = subprocess.run([sys.executable, "-m", "hpgm_ros", "warmup", "--json", "-"], capture_output=True,
                         text=True, timeout=300, env=env, cwd=REPO)
    assert out.returncode == 0, out.stderr[-2000:]
    doc = json.loads(out.stdout)
    assert doc["default_backend"] == doc["backend"] == "numba"
    assert doc["compiled"] is False, "the kernel was compiled in a test: the install step's cache is missing or stale"
    assert Path(doc["cache_dir"]).is_dir()


def test_warmup_command_with_the_numpy_fallback():
    env = {**os.environ, dynamics.BACKEND_ENV: "numpy"}
    out = subprocess.run([sys.executable, "-m", "hpgm_ros", "warmup"], capture_output=True, text=True,
                         timeout=300, env=env, cwd=REPO)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "propagator numpy" in out.stdout and "nothing to prepare" in out.stdout


def test_heyoka_comparison_skips_cleanly_without_heyoka(capsys):
    """heyoka is optional (not in requirements.txt): the comparison script says so and exits 0."""
    import importlib.util

    if importlib.util.find_spec("heyoka") is not None:
        pytest.skip("heyoka is installed here: the script would run the whole measurement")
    spec = importlib.util.spec_from_file_location("heyoka_compare", REPO / "scripts" / "heyoka_compare.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--particles", "100"]) == 0
    assert "heyoka is not installed" in capsys.readouterr().out
