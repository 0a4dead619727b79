"""Packaging for hpgm_ros: one setup.py for ``colcon build`` (ament_python) and ``pip install``.

colcon (colcon-ros + colcon-python-setup-py) reads ``setup.cfg`` and installs the console scripts
into ``<prefix>/lib/hpgm_ros/`` where ``ros2 run hpgm_ros <exe>`` looks. ``pip install .`` ignores
those ``setup.cfg`` options and puts the same scripts into ``<venv>/bin``; the ``data_files`` land
under ``<prefix>/share/`` in both cases (pip: ``<venv>/share/...``).
"""
import os
from glob import glob

from setuptools import find_packages, setup

PACKAGE_NAME = "hpgm_ros"
HERE = os.path.dirname(os.path.abspath(__file__))


def _files(pattern):
    """Repo-relative paths matching ``pattern`` (sorted; empty if the folder has none yet)."""
    return sorted(os.path.relpath(p, HERE) for p in glob(os.path.join(HERE, pattern)))


def _version():
    """``__version__`` from hpgm_ros/__init__.py, read without importing the package."""
    with open(os.path.join(HERE, PACKAGE_NAME, "__init__.py"), encoding="utf-8") as fh:
        for line in fh:
            if line.startswith("__version__"):
                return line.split("=", 1)[1].strip().strip("\"'")
    raise RuntimeError("hpgm_ros/__init__.py defines no __version__")


setup(
    name=PACKAGE_NAME,
    version=_version(),
    packages=find_packages(exclude=["test", "test.*"]),
    # The MPC observatory-code list (hpgm_ros/data/ObsCodes.htm, provenance in its README) is read
    # at run time by hpgm_ros.formats.obscodes: it ships inside the package.
    package_data={PACKAGE_NAME: ["data/ObsCodes.htm", "data/README.md"]},
    data_files=[
        # The ament index marker: makes ``ros2 pkg prefix hpgm_ros`` and
        # ``ament_index_python.get_package_share_directory('hpgm_ros')`` find the package.
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE_NAME]),
        ("share/" + PACKAGE_NAME, ["package.xml"]),
        ("share/" + PACKAGE_NAME + "/config", _files("config/*.yaml")),
        ("share/" + PACKAGE_NAME + "/msg_defs", _files("msg_defs/*.msg")),
    ],
    # ROS 2 packages (rclpy, *_msgs) are not listed: on a ROS distribution they come from the
    # distro (no Python distribution metadata), in a venv from requirements.txt.
    install_requires=["setuptools"],
    python_requires=">=3.10",
    zip_safe=False,
    maintainer="hpgm_ros maintainers",
    maintainer_email="maintainers@users.noreply.github.com",
    description="Angles-only cislunar tracking with the H-PGM filter, as ROS 2 (rclpy) nodes",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "telescope_sim = hpgm_ros.nodes.telescope_sim:main",
            "tracker = hpgm_ros.nodes.tracker:main",
            "characteristics = hpgm_ros.nodes.characteristics:main",
            "catalog = hpgm_ros.nodes.catalog:main",
            "hpgm_ros = hpgm_ros.cli:main",
        ],
    },
)
