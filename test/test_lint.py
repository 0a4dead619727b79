"""Lint: ``ruff check`` (settings in ruff.toml: pycodestyle E/W, pyflakes F, bugbear B, the C901
complexity ratchet, import sorting I, 130 columns) is clean.

ruff is pinned in requirements.txt, so ./scripts/test runs this on every clone; a finding fails the
suite with ruff's own report (file:line:column code message).
"""
from __future__ import annotations

import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_ruff_check_is_clean():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise",
                           "hpgm_ros", "test", "scripts", "setup.py"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"ruff check found problems:\n{proc.stdout}{proc.stderr}"


def test_the_lint_settings_are_the_ones_documented():
    text = (REPO / "ruff.toml").read_text()
    assert "line-length = 130" in text and 'select = ["E", "F", "W", "B", "C901", "I"]' in text
    assert "max-complexity = " in text
