"""The project's documents stand alone: every document they point at is in the repository."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md"), *(ROOT / "src").rglob("*.py")])
# Documents that live outside the repository (the project's private notes) must not be cited.
OUTSIDE = re.compile(r"\b(model\.md|facts\.md|architecture\.md|style\.md)\b|shared/(docs|seed)")
DOC_PATH = re.compile(r"\bdocs/[A-Za-z0-9_.-]+\.md\b")


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_pointer_to_a_document_outside_the_repository(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    hits = [m.group(0) for m in OUTSIDE.finditer(text)]
    assert not hits, f"{path.relative_to(ROOT)} cites {sorted(set(hits))}, not in the repository"


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_cited_doc_exists(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    missing = sorted({m for m in DOC_PATH.findall(text) if not (ROOT / m).is_file()})
    assert not missing, f"{path.relative_to(ROOT)} cites {missing}, which do not exist"


#: ``tests/x.py::test_name`` and, after one of those, ``::test_name`` in the same file.
TEST_REF = re.compile(r"`(tests/[\w/]+\.py)?::(test_\w+)")


def test_every_test_the_safety_case_names_exists() -> None:
    """docs/safety.md ties each hazard to the test that shows its control: each test named
    there must be a test of the suite (a renamed test would leave a hazard unverified)."""
    text = (ROOT / "docs" / "safety.md").read_text(encoding="utf-8")
    named, missing = 0, []
    for row in text.splitlines():
        current: str | None = None
        for m in TEST_REF.finditer(row):
            current = m.group(1) or current
            assert current is not None, f"::{m.group(2)} names no file before it: {row[:80]}"
            source = (ROOT / current).read_text(encoding="utf-8")
            named += 1
            if not re.search(rf"^(async )?def {m.group(2)}\b", source, re.MULTILINE):
                missing.append(f"{current}::{m.group(2)}")
    assert named >= 40 and not missing, missing
