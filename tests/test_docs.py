"""The repository documents itself: no file points outside it, and every docs/ link resolves.

A clone has no folder beside the repository, so no tracked file may name a path into one or cite
a document that lives there by its section numbers (``OUTSIDE`` below); the method's home is
``docs/method.md``.
Every ``docs/<page>.md`` and ``docs/<page>.md#<anchor>`` that a tracked file names must exist, the
anchor as GitHub derives it from a heading of that page.
"""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve().relative_to(ROOT).as_posix()

#: What a file that stands on its own never says: a path to the folder beside the repository, or a
#: citation of the outside document (its name in capitals followed by a section number, or its
#: lower-case name with "the" or "section").
OUTSIDE = [
    re.compile(r"\.\./shared"),
    re.compile(r"\bSPEC\b"),
    re.compile(r"\bthe spec\b|\bspec sections?\b", re.IGNORECASE),
]
DOC_LINK = re.compile(r"\bdocs/([A-Za-z0-9_]+)\.md(?:#([A-Za-z0-9_-]+))?")


def _tracked_text_files() -> dict[str, str]:
    """Every tracked file that is text (no NUL byte, UTF-8), by its path relative to the root."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:  # an unpacked archive has no git
        pytest.skip(f"git ls-files failed in {ROOT}: {e}")
    files = {}
    for name in out.decode().split("\0"):
        path = ROOT / name
        if not name or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data:
            continue
        try:
            files[name] = data.decode("utf-8")
        except UnicodeDecodeError:
            continue
    return files


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    """The anchors of a page's headings (outside fenced code blocks)."""
    out, fenced = set(), False
    for line in markdown.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and (m := re.match(r"#{1,6} +(.*?) *#*$", line)):
            out.add(slug(m.group(1)))
    return out


@pytest.fixture(scope="module")
def files():
    return _tracked_text_files()


def test_slug_follows_github():
    assert slug("Where this project differs from the paper, and why") == "where-this-project-differs-from-the-paper-and-why"
    assert slug("Risk: AV@R and the path") == "risk-avr-and-the-path"
    assert slug("`raem run` and the run directory") == "raem-run-and-the-run-directory"
    assert slug("RaEM mask") == "raem-mask" and slug("Fisher information (EIG)") == "fisher-information-eig"
    assert anchors("# A\n```\n# not a heading\n```\n## B c\n") == {"a", "b-c"}


@pytest.mark.parametrize("pattern", OUTSIDE, ids=lambda p: p.pattern)
def test_no_tracked_file_points_outside_the_repository(files, pattern):
    hits = [
        f"{name}:{n}: {line.strip()[:100]}"
        for name, text in files.items()
        if name != THIS
        for n, line in enumerate(text.splitlines(), 1)
        if pattern.search(line)
    ]
    assert not hits, f"{len(hits)} lines match {pattern.pattern!r}:\n" + "\n".join(hits[:40])


def test_every_docs_link_resolves(files):
    pages = {name[len("docs/") : -len(".md")]: text for name, text in files.items() if re.fullmatch(r"docs/\w+\.md", name)}
    assert "method" in pages, "docs/method.md, the method's home, is missing"
    page_anchors = {page: anchors(text) for page, text in pages.items()}
    bad = []
    for name, text in files.items():
        for n, line in enumerate(text.splitlines(), 1):
            for m in DOC_LINK.finditer(line):
                page, anchor = m.group(1), m.group(2)
                if page not in pages:
                    bad.append(f"{name}:{n}: docs/{page}.md does not exist")
                elif anchor and anchor not in page_anchors[page]:
                    bad.append(f"{name}:{n}: docs/{page}.md has no heading with anchor #{anchor}")
    assert not bad, "\n".join(bad)


def test_the_vendored_meshes_carry_their_license():
    meshes = ROOT / "tests" / "data" / "meshes"
    license_text = (meshes / "LICENSE").read_text()
    assert "zlib" in license_text and "pybullet_data" in license_text
    for f in ["table/table.obj", "table/table.mtl", "table/table.png", "duck/duck.obj", "duck/duckCM.png", "kiva_shelf/pod_lowres.stl"]:
        assert (meshes / f).is_file(), f
