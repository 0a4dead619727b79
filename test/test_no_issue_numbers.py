"""No code, test, script or document of the repository refers to a tracker's issue by its number.

An issue number means nothing to a reader of a clone (the tracker is not part of it): text says
what a thing is and why, and the history lives in docs/CHANGELOG.md, without numbers either.
"""
from __future__ import annotations

import pathlib
import re

REPO = pathlib.Path(__file__).resolve().parents[1]

#: Where text is written by the project (vendored data files such as hpgm_ros/data/ObsCodes.htm,
#: whose telescope names carry "#1", are not).
ROOTS = ("hpgm_ros", "test", "scripts", "docs", "examples", "config", "launch", ".ci", "msg_defs")
TOP_FILES = ("README.md", "setup.py", "setup.cfg", "package.xml", "pytest.ini", "ruff.toml")
SUFFIXES = {".py", ".md", ".rst", ".txt", ".yaml", ".yml", ".toml", ".cfg", ".ini", ".xml", ".sh", ".msg", ""}
SKIP_DIRS = {"__pycache__", ".venv", "data", "figures", "build", "install", "log"}

#: The word followed by a number (singular or plural, with or without "no." or a hash sign), and a
#: bare hash-number (a GitHub reference); not doc comments ("#: "), CSS colours (after a colon) or
#: anchors ("page.md#section"). Examples in :func:`test_the_pattern_catches_what_it_claims`.
ISSUE_REF = re.compile(r"\bissues?\s*(?:no\.?\s*)?#?\s*\d+|(?<![\w&/#:\"'])#\d{1,4}(?![\w-])", re.IGNORECASE)


def project_text_files() -> list[pathlib.Path]:
    out = [REPO / f for f in TOP_FILES if (REPO / f).is_file()]
    for root in ROOTS:
        base = REPO / root
        if not base.is_dir():
            continue
        for path in sorted(base.rglob("*")):
            rel = path.relative_to(REPO).parts
            if path.is_file() and path.suffix in SUFFIXES and not SKIP_DIRS.intersection(rel[:-1]):
                out.append(path)
    return out


def issue_references(text: str) -> list[str]:
    return [m.group(0) for m in ISSUE_REF.finditer(text)]


def test_no_issue_number_in_code_tests_or_docs():
    offenders = []
    for path in project_text_files():
        for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            for ref in issue_references(line):
                offenders.append(f"{path.relative_to(REPO)}:{lineno}: {ref!r}: {line.strip()[:100]}")
    assert offenders == [], "say what the thing is, not which issue asked for it:\n" + "\n".join(offenders)


def test_the_pattern_catches_what_it_claims():
    word, h = "iss" + "ue", chr(35)  # built so this file does not match itself
    for text in (f"({word} 15, item 4)", f"{word.title()} 12 acceptance", f"{word}s 11 and 12",
                 f"see {word} {h}7", f"fixed in ({h}12)", f"{word} no. 3", f"see {h}3 above"):
        assert issue_references(text), text
    for text in (h + ": a doc comment", f"color:{h}222", f"docs/NODES.md{h}floods", "item 3 of the table",
                 "the review's flood", f"x = y  {h} 10 at once", f"{word}s of the tracker"):
        assert not issue_references(text), text
    assert len(project_text_files()) > 100
