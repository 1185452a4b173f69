"""The repository explains itself: every document the code cites lives in docs/, and a cited section
("docs/metrics.md, "Report names"") is a heading there. A bare `metrics.md` (a document outside the
repository, as the code cited before issue 24) is an error."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
DOCS = ("metrics", "pipeline", "data", "model", "formats")
BARE = re.compile(r"(?<![\w/.-])(?:%s)\.md\b" % "|".join(DOCS))
CITED = re.compile(r"docs/(\w+)\.md(?:,\s*\"([^\"]+)\")?")


def _tracked_texts() -> dict[str, str]:
    names = subprocess.run(["git", "ls-files", "*.py", "*.md", "Makefile", "pyproject.toml", ".ci/*"],
                           cwd=REPO_ROOT, capture_output=True, text=True, check=True).stdout.split()
    return {name: (REPO_ROOT / name).read_text() for name in names if (REPO_ROOT / name).is_file()}


def _headings(doc: Path) -> set[str]:
    """The heading texts of a Markdown file, and each heading's words before a parenthesis."""
    out = set()
    for line in doc.read_text().splitlines():
        if line.startswith("#"):
            text = line.lstrip("#").strip()
            out |= {text, text.split(" (")[0]}
    return out


def test_no_citation_points_outside_the_repository():
    bare = [(name, n + 1, line.strip()) for name, text in _tracked_texts().items()
            for n, line in enumerate(text.splitlines()) if BARE.search(line) and name != "tests/test_docs.py"]
    assert bare == []


def test_every_cited_document_and_section_exists():
    cited = [(name, doc, " ".join(section.split())) for name, text in _tracked_texts().items()
             for doc, section in CITED.findall(text) if name != "tests/test_docs.py"]
    assert len(cited) >= 50  # the code cites its contracts throughout
    missing = [(name, doc) for name, doc, _ in cited if not (REPO_ROOT / "docs" / f"{doc}.md").is_file()]
    assert missing == []
    sections = [(name, doc, section) for name, doc, section in cited
                if section and section not in _headings(REPO_ROOT / "docs" / f"{doc}.md")]
    assert sections == []


def test_worked_examples_in_the_docs_name_tests_that_exist():
    named = {path for doc in DOCS for path in re.findall(r"tests/[\w/]+\.py", (REPO_ROOT / "docs" / f"{doc}.md").read_text())}
    assert named and [path for path in sorted(named) if not (REPO_ROOT / path).is_file()] == []
