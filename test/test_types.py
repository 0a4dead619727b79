"""Types: ``mypy`` over the core (the packages listed in mypy.ini: astro, sensors, filters,
scenarios, tracking, formats, analysis, fileio) finds no error.

mypy is pinned in requirements.txt, so ./scripts/test runs this on every clone; a finding fails the
suite with mypy's own report (file:line: error: message [code]). The first run on a clone checks
every module (about 20 s of CPU); later runs reuse .mypy_cache/ and take about a second.
"""
from __future__ import annotations

import configparser
import pathlib
import re
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
CORE = ("astro", "sensors", "filters", "scenarios", "tracking", "formats", "analysis", "fileio")


def test_mypy_finds_no_error_in_the_core():
    proc = subprocess.run([sys.executable, "-m", "mypy", "--config-file", "mypy.ini", "--no-error-summary",
                           "--hide-error-context", "--no-pretty"],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"mypy found problems:\n{proc.stdout}{proc.stderr}"


def test_every_type_ignore_names_its_code_and_says_why():
    """``# type: ignore[code]  # reason``: mypy checks the code (and that the ignore is still needed);
    this checks the reason beside it."""
    bare = []
    for pkg in CORE:
        for path in sorted((REPO / "hpgm_ros" / pkg).rglob("*.py")):
            for n, line in enumerate(path.read_text().splitlines(), start=1):
                m = re.search(r"#\s*type:\s*ignore(\[[^\]]*\])?(.*)$", line)
                if m and not (m.group(1) and re.match(r"\s*#\s*\S", m.group(2))):
                    bare.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert not bare, "type: ignore without a code and a reason:\n" + "\n".join(bare)


def test_the_checked_packages_are_the_core():
    cfg = configparser.ConfigParser()
    cfg.read(REPO / "mypy.ini")
    files = {f.strip() for f in cfg["mypy"]["files"].split(",")}
    assert files == {f"hpgm_ros/{p}" for p in CORE}
    assert cfg["mypy"].getboolean("warn_unused_ignores")
    assert "ignore-without-code" in cfg["mypy"]["enable_error_code"]
