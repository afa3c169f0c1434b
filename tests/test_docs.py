"""The documentation's cross-references: every relative link in README.md and docs/ names a file that
exists (and, with a #fragment, a heading of it), and every section that the code, configs, probes and
docs cite by title ('docs/tuning.md, "Peaks as candidates"') is a heading or a bold label of that page.

Sections move (the pages keep their measurement logs at the end); these tests catch a citation left
pointing at a title that no longer exists.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
FENCE = re.compile(r"```.*?```", re.S)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but '-' and '_' dropped, spaces as '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    out: set[str] = set()
    for line in FENCE.sub("", page.read_text(encoding="utf-8")).split("\n"):
        m = re.match(r"#{1,6} (.*)", line)
        if m:
            s = _slug(m.group(1))
            k = seen.get(s, 0)
            seen[s] = k + 1
            out.add(s if k == 0 else f"{s}-{k}")
        out.update(re.findall(r'<a (?:name|id)="([^"]+)"', line))
    return out


def _titles(page: Path) -> list[str]:
    """Headings and **bold labels**, normalised (no backticks or asterisks, no trailing colon or stop)."""
    out = []
    for line in page.read_text(encoding="utf-8").split("\n"):
        m = re.match(r"#{1,6} (.*)", line)
        if m:
            out.append(_norm(m.group(1)))
        out.extend(_norm(b) for b in re.findall(r"\*\*([^*]+)\*\*", line))
    return out


def _norm(s: str) -> str:
    return re.sub(r"[`*]", "", s).strip().rstrip(".:").lower()


def _pages() -> list[Path]:
    return [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]


def test_every_relative_link_resolves_to_a_file_and_heading():
    bad, checked = [], 0
    for page in _pages():
        text = FENCE.sub("", page.read_text(encoding="utf-8"))
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue  # http:, https:, mailto:
            checked += 1
            path, _, fragment = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                bad.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif fragment and dest.suffix == ".md" and fragment not in _anchors(dest):
                bad.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert checked > 20, f"only {checked} links found: the pattern no longer matches the docs' links"
    assert not bad, "\n".join(bad)


def test_every_section_cited_by_title_exists():
    titles = {p.name: _titles(p) for p in DOCS.glob("*.md")}
    sources = [
        *_pages(),
        *ROOT.glob("fatjax/**/*.py"),
        *ROOT.glob("tuning/*.py"),
        *ROOT.glob("tests/*.py"),
        *ROOT.glob("configs/*.toml"),
        *ROOT.glob("docs/probes/*.py"),
    ]
    cite = re.compile(r"(?:docs/)?(\w+)\.md,? \(?\"([^\"]{3,120})\"")
    bad, checked = [], 0
    for src in sources:
        if src.name == Path(__file__).name:
            continue  # this file's docstring quotes an example
        # a citation may break across lines of a comment or a paragraph
        text = re.sub(r"\s*\n\s*(?:#\s*)?", " ", src.read_text(encoding="utf-8"))
        for page, title in cite.findall(text):
            if f"{page}.md" not in titles:
                continue
            checked += 1
            if not any(t.startswith(_norm(title)) for t in titles[f"{page}.md"]):
                bad.append(f"{src.relative_to(ROOT)}: {page}.md, \"{title}\"")
    assert checked > 20, f"only {checked} citations found: the pattern no longer matches the docs' style"
    assert not bad, "\n".join(bad)
