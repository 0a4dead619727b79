"""The core layers stay pure and import only downward (docs/ARCHITECTURE.md, "Layers").

* No module outside ``hpgm_ros/nodes`` and ``hpgm_ros/msg`` imports rclpy, directly or through
  other modules (the message layer imports the message packages lazily, never rclpy itself).
* Each core layer imports only the layers below it (:data:`ALLOWED`).
"""
from __future__ import annotations

import ast
import json
import pathlib
import re
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
PKG = REPO / "hpgm_ros"

#: Core layers, bottom up, and the hpgm_ros packages each may import (besides itself).
ALLOWED = {
    "fileio": set(),
    "astro": {"fileio"},
    "sensors": {"fileio", "astro"},
    "filters": {"fileio", "astro", "sensors"},
    "scenarios": {"fileio", "astro", "sensors"},
    "tracking": {"fileio", "astro", "sensors", "filters"},
    "analysis": {"fileio", "astro", "sensors", "filters", "scenarios", "tracking"},
    "formats": {"fileio", "astro", "sensors", "filters"},
}
#: Packages that may import rclpy (the adapters); everything else must not.
RCLPY_ALLOWED = {"nodes", "msg"}

# `import rclpy`, `from rclpy...`, `import_module("rclpy...")`, `__import__("rclpy...")`.
RCLPY_IMPORT = re.compile(
    r"\bimport\s+rclpy\b|\bfrom\s+rclpy\b|import_module\(\s*['\"]rclpy|__import__\(\s*['\"]rclpy"
)


def layer_modules(layers=ALLOWED) -> list[str]:
    """Dotted names of every module and subpackage of the core layers (sorted)."""
    names = []
    for layer in layers:
        for path in sorted((PKG / layer).rglob("*.py")):
            parts = path.relative_to(REPO).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            names.append(".".join(parts))
    return sorted(names)


def imported_hpgm_packages(path: pathlib.Path) -> set[str]:
    """Second-level hpgm_ros packages a source file imports (absolute or relative, anywhere in it)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    own = path.relative_to(PKG).parts[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import: inside the own package unless it climbs out
                if node.level >= 2 + len(path.relative_to(PKG).parts) - 2:
                    out.add(node.module.split(".")[0] if node.module else "?")
                continue
            mods = [node.module or ""]
        else:
            continue
        for m in mods:
            parts = m.split(".")
            if parts[0] == "hpgm_ros" and len(parts) > 1:
                out.add(parts[1])
            elif parts[0] == "hpgm_ros":
                out.add("hpgm_ros")
    out.discard(own)
    return out


def test_layers_exist():
    modules = layer_modules()
    for layer in ALLOWED:
        assert f"hpgm_ros.{layer}" in modules, modules
    assert not (PKG / "core").exists(), "the flat hpgm_ros/core package was split into layers"


def test_each_layer_imports_only_downward():
    offenders = []
    for layer, allowed in ALLOWED.items():
        for path in sorted((PKG / layer).rglob("*.py")):
            bad = imported_hpgm_packages(path) - allowed
            if bad:
                offenders.append(f"{path.relative_to(REPO)} imports {sorted(bad)} (layer {layer} may import "
                                 f"{sorted(allowed) or 'nothing of hpgm_ros'})")
    assert offenders == [], "\n".join(offenders)


def test_importing_the_layers_does_not_load_rclpy():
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
    modules = layer_modules()
    proc = subprocess.run(
        [sys.executable, "-c", probe, json.dumps(modules)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, f"importing the core layers failed:\n{proc.stderr}"
    culprits = json.loads(proc.stdout.strip().splitlines()[-1])
    assert culprits == {}, f"importing this core module loaded rclpy: {culprits}"


def test_only_the_adapters_mention_import_rclpy():
    offenders = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG).parts
        if len(rel) > 1 and rel[0] in RCLPY_ALLOWED:
            continue
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if RCLPY_IMPORT.search(line):
                offenders.append(f"{path.relative_to(REPO)}:{lineno}: {line.strip()}")
    assert offenders == [], "only hpgm_ros/nodes and msg may import rclpy:\n" + "\n".join(offenders)


def test_the_guards_catch_what_they_claim(tmp_path):
    # Guards the guard: the regex must flag real imports and not prose.
    for line in ("import rclpy", "from rclpy.node import Node", "  import rclpy.qos",
                 "importlib.import_module('rclpy')", "__import__(\"rclpy.node\")"):
        assert RCLPY_IMPORT.search(line), line
    for line in ("Nothing under this package imports rclpy", "import rclpyx_not_ros", "# rclpy"):
        assert not RCLPY_IMPORT.search(line), line
    # ... and the import scan sees an upward import in a function body.
    fake = PKG / "astro" / "_probe_upward_import.py"
    try:
        fake.write_text("def f():\n    from hpgm_ros.filters import mixture\n    return mixture\n")
        assert imported_hpgm_packages(fake) == {"filters"}
    finally:
        fake.unlink()
