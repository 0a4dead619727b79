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


# --------------------------------------------------------------------------------------------
# The module graph: no import cycle, no private name imported across modules
# --------------------------------------------------------------------------------------------
def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(name: str) -> str | None:
    """The hpgm_ros module ``name`` is (a module file or a package), else None."""
    rel = pathlib.Path(*name.split("."))
    if (REPO / rel).with_suffix(".py").is_file() or (REPO / rel / "__init__.py").is_file():
        return name
    return None


def module_imports(path: pathlib.Path) -> list[tuple[str, str | None, int]]:
    """``(imported module, imported name or None, line)`` of every hpgm_ros import in a file (anywhere
    in it, function bodies included: a lazy import closes a cycle as surely as a top-level one;
    ``if TYPE_CHECKING:`` blocks left out, they never run).  ``from pkg import mod`` names the
    module ``pkg.mod`` when that is a module."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    here = module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    typing_only = {id(n) for block in ast.walk(tree)
                   if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test)
                   for stmt in block.body for n in ast.walk(stmt)}
    out = []
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names if a.name.split(".")[0] == "hpgm_ros"]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            if base.split(".")[0] != "hpgm_ros":
                continue
            for a in node.names:
                sub = _resolve(f"{base}.{a.name}")
                out.append((sub, None, node.lineno) if sub else (base, a.name, node.lineno))
    return out


def import_graph() -> dict[str, set[str]]:
    """Edges module -> hpgm_ros modules it imports (the package's own ``__init__`` chain left out)."""
    graph: dict[str, set[str]] = {}
    for path in sorted(PKG.rglob("*.py")):
        here = module_name(path)
        targets = {_resolve(m) or m for m, _, _ in module_imports(path)}
        graph[here] = {t for t in targets if t != here and not here.startswith(t + ".")}
    return graph


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module (the import cycles)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def private_imports(path: pathlib.Path) -> list[str]:
    """``from x import _name`` and ``x._name`` (x an hpgm_ros module alias) across modules."""
    here = module_name(path)
    out = []
    for mod, name, line in module_imports(path):
        if name and name.startswith("_") and not name.startswith("__") and mod != here:
            out.append(f"{path.relative_to(REPO)}:{line}: from {mod} import {name}")
    tree = ast.parse(path.read_text(encoding="utf-8"))
    aliases = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            aliases.update({a.asname: a.name for a in node.names if a.asname and a.name.startswith("hpgm_ros.")})
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("hpgm_ros"):
            for a in node.names:
                sub = _resolve(f"{node.module}.{a.name}")
                if sub:
                    aliases[a.asname or a.name] = sub
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and node.attr.startswith("_") and not node.attr.startswith("__")
                and aliases[node.value.id] != here):
            out.append(f"{path.relative_to(REPO)}:{node.lineno}: {aliases[node.value.id]}.{node.attr}")
    return out


def test_no_import_cycle_between_modules():
    cycles = strongly_connected(import_graph())
    assert cycles == [], "modules that import each other (directly or round a loop):\n" + "\n".join(
        " <-> ".join(c) for c in cycles)


def test_no_private_name_imported_across_modules():
    offenders = [o for path in sorted(PKG.rglob("*.py")) for o in private_imports(path)]
    assert offenders == [], ("a name another module uses is public in the module that owns it "
                             "(or in a small shared module):\n" + "\n".join(offenders))


def test_the_graph_guards_catch_what_they_claim():
    assert strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert strongly_connected({"a": {"b"}, "b": set()}) == []
    fake = PKG / "astro" / "_probe_private_import.py"
    try:
        fake.write_text("from hpgm_ros.astro.frames import _rot_z\nfrom hpgm_ros.astro import frames as fr\n"
                        "def f():\n    return fr._rot_x, fr.as_times\n")
        found = private_imports(fake)
        assert len(found) == 2 and "_rot_z" in found[0] and "_rot_x" in found[1], found
        assert ("hpgm_ros.astro.frames", "_rot_z", 1) in module_imports(fake)
    finally:
        fake.unlink()
