"""``hpgm_ros.core`` stays pure: no module under it imports rclpy, directly or through others."""
from __future__ import annotations

import json
import pathlib
import re
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
CORE = REPO / "hpgm_ros" / "core"

# `import rclpy`, `from rclpy...`, `import_module("rclpy...")`, `__import__("rclpy...")`.
RCLPY_IMPORT = re.compile(
    r"\bimport\s+rclpy\b|\bfrom\s+rclpy\b|import_module\(\s*['\"]rclpy|__import__\(\s*['\"]rclpy"
)


def core_modules() -> list[str]:
    """Dotted names of every module and subpackage under hpgm_ros/core (sorted)."""
    names = []
    for path in sorted(CORE.rglob("*.py")):
        parts = path.relative_to(REPO).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names.append(".".join(parts))
    return names


def test_core_has_modules():
    modules = core_modules()
    assert "hpgm_ros.core" in modules and "hpgm_ros.core.constants" in modules, modules


def test_importing_core_does_not_load_rclpy():
    # A fresh interpreter: this pytest process may already hold rclpy from other tests.
    probe = (
        "import importlib, json, sys\n"
        "culprits = {}\n"
        "for name in json.loads(sys.argv[1]):\n"
        "    importlib.import_module(name)\n"
        "    loaded = sorted(m for m in sys.modules if m == 'rclpy' or m.startswith('rclpy.'))\n"
        "    if loaded:\n"
        "        culprits[name] = loaded[:5]\n"
        "        break\n"
        "print(json.dumps(culprits))\n"
    )
    modules = core_modules()
    proc = subprocess.run(
        [sys.executable, "-c", probe, json.dumps(modules)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, f"importing hpgm_ros.core modules failed:\n{proc.stderr}"
    culprits = json.loads(proc.stdout.strip().splitlines()[-1])
    assert culprits == {}, f"importing this core module loaded rclpy: {culprits}"


def test_no_core_source_mentions_import_rclpy():
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if RCLPY_IMPORT.search(line):
                offenders.append(f"{path.relative_to(REPO)}:{lineno}: {line.strip()}")
    assert offenders == [], "hpgm_ros/core must never import rclpy:\n" + "\n".join(offenders)


def test_pattern_catches_the_forms_it_claims():
    # Guards the guard: the regex must flag real imports and not the core docstring's prose.
    for line in ("import rclpy", "from rclpy.node import Node", "  import rclpy.qos",
                 "importlib.import_module('rclpy')", "__import__(\"rclpy.node\")"):
        assert RCLPY_IMPORT.search(line), line
    for line in ("Nothing under this package imports rclpy", "import rclpyx_not_ros", "# rclpy"):
        assert not RCLPY_IMPORT.search(line), line
