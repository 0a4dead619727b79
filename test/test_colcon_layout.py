"""``colcon build`` installs hpgm_ros where ``ros2 run`` and ``ros2 pkg prefix`` look.

One isolated (non-merged, colcon's default) build per module into a tmp dir:
``<install>/hpgm_ros/{lib/hpgm_ros/<exe>, share/hpgm_ros/..., share/ament_index/...}``, i.e. what
``colcon build --packages-select hpgm_ros`` produces in a ROS 2 workspace. About 2 s here.
Executables whose module (``hpgm_ros.nodes.X``) does not exist yet are skipped, so the check
tightens itself when the nodes arrive.
"""
from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
PKG = "hpgm_ros"


def console_scripts() -> dict[str, str]:
    """``{executable: "module:function"}`` parsed from setup.py's console_scripts."""
    text = (REPO / "setup.py").read_text(encoding="utf-8")
    pairs = re.findall(r'"\s*([A-Za-z_][\w-]*)\s*=\s*([\w.]+:\w+)\s*"', text)
    return dict(pairs)


EXECUTABLES = console_scripts()


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory) -> pathlib.Path:
    """Build the repo with colcon once; return the package's install prefix."""
    pytest.importorskip("colcon_core", reason="colcon is not installed (see requirements.txt)")
    pytest.importorskip("colcon_ros", reason="colcon-ros is not installed (see requirements.txt)")
    tmp = tmp_path_factory.mktemp("colcon")
    env = dict(os.environ, COLCON_HOME=str(tmp / "colcon_home"), COLCON_LOG_PATH=str(tmp / "log"),
               OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "colcon", "--log-base", str(tmp / "log"), "build",
           "--base-paths", str(REPO), "--packages-select", PKG,
           "--build-base", str(tmp / "build"), "--install-base", str(tmp / "install"),
           "--event-handlers", "console_direct-"]
    proc = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True,
                          stdin=subprocess.DEVNULL, timeout=300)
    assert proc.returncode == 0, f"colcon build failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    prefix = tmp / "install" / PKG
    assert prefix.is_dir(), f"no isolated install prefix {prefix}:\n{proc.stdout}"
    return prefix


def test_setup_py_declares_the_executables():
    assert EXECUTABLES == {
        "telescope_sim": "hpgm_ros.nodes.telescope_sim:main",
        "tracker": "hpgm_ros.nodes.tracker:main",
        "characteristics": "hpgm_ros.nodes.characteristics:main",
        "catalog": "hpgm_ros.nodes.catalog:main",
        "hpgm_ros": "hpgm_ros.cli:main",
    }


def test_ament_index_marker(colcon_install):
    assert (colcon_install / "share/ament_index/resource_index/packages" / PKG).is_file()


def test_package_xml_installed(colcon_install):
    installed = colcon_install / "share" / PKG / "package.xml"
    assert installed.read_bytes() == (REPO / "package.xml").read_bytes()


def test_config_files_installed(colcon_install):
    expected = sorted(p.name for p in (REPO / "config").glob("*.yaml"))
    assert {"nrho.yaml", "l2.yaml", "butterfly.yaml"} <= set(expected)
    installed = sorted(p.name for p in (colcon_install / "share" / PKG / "config").glob("*.yaml"))
    assert installed == expected


def test_msg_defs_installed(colcon_install):
    expected = sorted(p.name for p in (REPO / "msg_defs").glob("*.msg"))
    installed = sorted(p.name for p in (colcon_install / "share" / PKG / "msg_defs").glob("*.msg"))
    assert installed == expected


@pytest.mark.parametrize("exe", sorted(EXECUTABLES))
def test_executable_installed_for_ros2_run(colcon_install, exe):
    module = EXECUTABLES[exe].split(":")[0]
    if not _module_in_repo(module):
        pytest.skip(f"{module} does not exist yet; lib/{PKG}/{exe} is checked once it does")
    script = colcon_install / "lib" / PKG / exe
    assert script.is_file(), f"{script} missing (setup.cfg install_scripts?)"
    assert os.access(script, os.X_OK), f"{script} is not executable"


def _module_in_repo(module: str) -> bool:
    """Whether ``module`` exists as a source file or package in this checkout."""
    path = REPO.joinpath(*module.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _installed_env(prefix: pathlib.Path) -> dict[str, str]:
    """Environment of a shell that sourced the install's setup script (the parts that matter)."""
    site = prefix / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    assert site.is_dir(), f"no {site}"
    return dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(prefix))


def test_installed_cli_runs_from_the_install(colcon_install, tmp_path):
    script = colcon_install / "lib" / PKG / PKG
    # Run the generated script under this interpreter (its shebang names the build's python).
    code = ("import runpy, sys, hpgm_ros; print('FROM', hpgm_ros.__file__); "
            "sys.argv = [sys.argv[1], '--help']; runpy.run_path(sys.argv[0], run_name='__main__')")
    proc = subprocess.run([sys.executable, "-c", code, str(script)], cwd=tmp_path,
                          env=_installed_env(colcon_install), capture_output=True, text=True,
                          stdin=subprocess.DEVNULL, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "usage: python -m hpgm_ros" in proc.stdout
    origin = proc.stdout.split("FROM", 1)[1].split()[0]
    assert pathlib.Path(origin).is_relative_to(colcon_install), origin


def test_share_directory_found_through_ament_index(colcon_install, tmp_path):
    pytest.importorskip("ament_index_python", reason="ament_index_python comes with ros-rclpy")
    code = ("from ament_index_python.packages import get_package_share_directory as g; "
            f"print(g({PKG!r}))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path,
                          env=_installed_env(colcon_install), capture_output=True, text=True,
                          stdin=subprocess.DEVNULL, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert pathlib.Path(proc.stdout.strip()) == colcon_install / "share" / PKG


def test_obscodes_table_installed_and_read_from_the_install(colcon_install, tmp_path):
    """The MPC observatory-code list is package data: installed beside the code, read from there."""
    env = _installed_env(colcon_install)
    installed = pathlib.Path(env["PYTHONPATH"]) / PKG / "data" / "ObsCodes.htm"
    assert installed.read_bytes() == (REPO / PKG / "data" / "ObsCodes.htm").read_bytes()
    code = ("from hpgm_ros.formats.obscodes import BUILTIN_PATH, builtin_obscodes; "
            "t = builtin_obscodes(); print(BUILTIN_PATH, len(t), len(t.names))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                          stdin=subprocess.DEVNULL, timeout=60)
    assert proc.returncode == 0, proc.stderr
    path, n_sites, n_codes = proc.stdout.split()
    assert pathlib.Path(path) == installed and int(n_codes) == 2712 and int(n_sites) == 2683
