"""Every relative link in the README and the docs resolves (issue 28).

Checked: Markdown inline links and images ``[text](path)``, ``[text](path#anchor)``, ``[text](#anchor)``
and reference definitions ``[label]: path`` in README.md, docs/*.md and data/README.md.  A path is
resolved against the folder of the file that holds the link and must exist (a file or a folder); an
anchor into a Markdown file must name one of its headings by GitHub's slug rule (lower case, markup
and punctuation dropped, spaces to hyphens, ``-1``, ``-2`` ... for repeats) or an explicit
``<a name=...>`` / ``id=...``.  Links inside code spans and fenced code blocks are not links.
External links (``http(s)://``, ``mailto:``) are not fetched.
"""
from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

REPO = Path(__file__).resolve().parents[1]

_FENCE = re.compile(r"^\s*(```|~~~)")
_CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1")
_INLINE = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
_REFDEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
_HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
_HTML_ANCHOR = re.compile(r"<a\s+[^>]*(?:name|id)\s*=\s*\"([^\"]+)\"", re.IGNORECASE)
_EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")      # http:, https:, mailto:, ...


def doc_files(repo: Path = REPO) -> list[Path]:
    """The Markdown files whose links are checked."""
    files = [repo / "README.md", repo / "data" / "README.md", *sorted((repo / "docs").glob("*.md"))]
    return [f for f in files if f.is_file()]


def _prose_lines(text: str, spans: bool = False):
    """(line number, line) outside fenced code blocks, code spans blanked out unless ``spans``."""
    fenced = False
    for no, line in enumerate(text.splitlines(), 1):
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield no, line if spans else _CODE_SPAN.sub(lambda m: " " * len(m.group(0)), line)


def links(text: str) -> list[tuple[int, str]]:
    """Every link target of a Markdown text, with its line number."""
    out = []
    for no, line in _prose_lines(text):
        out += [(no, m.group(1)) for m in _INLINE.finditer(line)]
        m = _REFDEF.match(line)
        if m:
            out.append((no, m.group(1)))
    return out


def slug(heading: str) -> str:
    """GitHub's anchor of a heading's text: the rendered text (no markup), lower case, characters
    other than letters, digits, spaces, hyphens and underscores dropped, spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)      # links and images: their text
    text = re.sub(r"<[^>]+>", "", text)                              # inline HTML
    text = text.replace("`", "").replace("*", "")
    text = re.sub(r"(?<!\w)_+|_+(?!\w)", "", text)                   # _emphasis_, not snake_case
    text = re.sub(r"[^\w\- ]", "", text.strip().lower())
    return text.replace(" ", "-")


def anchors(text: str) -> set[str]:
    """The anchors a Markdown file defines: heading slugs (repeats numbered) and HTML anchors."""
    seen: dict[str, int] = {}
    out = set()
    for _, line in _prose_lines(text, spans=True):
        m = _HEADING.match(line)
        if m:
            s = slug(m.group(2))
            n = seen.get(s, 0)
            seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
        out |= {a.lower() for a in _HTML_ANCHOR.findall(line)}
    return out


def broken_links(path: Path) -> list[str]:
    """One message per link of ``path`` that does not resolve: 'file:line: target: why'."""
    text = path.read_text(encoding="utf-8")
    problems = []
    for no, target in links(text):
        if not target or _EXTERNAL.match(target):
            continue
        file_part, _, anchor = target.partition("#")
        file_part = unquote(file_part.split("?", 1)[0])
        dest = (path.parent / file_part).resolve() if file_part else path
        where = f"{path}:{no}: {target}"
        if not dest.exists():
            problems.append(f"{where}: no such file {dest}")
        elif anchor and dest.is_file() and dest.suffix.lower() == ".md":
            if unquote(anchor).lower() not in anchors(dest.read_text(encoding="utf-8")):
                problems.append(f"{where}: no heading '#{anchor}' in {dest.name}")
    return problems


def test_every_relative_link_in_readme_and_docs_resolves():
    files = doc_files()
    assert REPO / "README.md" in files and any(f.parent.name == "docs" for f in files)
    problems = [p for f in files for p in broken_links(f)]
    assert not problems, "\n".join(problems)


def test_every_docs_page_is_linked_from_the_readme_or_the_docs_index():
    linked = set()
    for f in (REPO / "README.md", REPO / "docs" / "index.md"):
        if f.is_file():
            linked |= {(f.parent / unquote(t.partition("#")[0])).resolve()
                       for _, t in links(f.read_text(encoding="utf-8")) if t and not _EXTERNAL.match(t)}
    pages = {p.resolve() for p in (REPO / "docs").glob("*.md")} - {(REPO / "docs" / "index.md").resolve()}
    assert pages, "docs/ holds no pages"
    assert not sorted(pages - linked), f"docs pages linked from nowhere: {sorted(pages - linked)}"


def test_the_checker_finds_broken_links_and_accepts_good_ones(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "data").mkdir()
    (tmp_path / "docs" / "page.md").write_text(
        "# A page\n\n## How it drives (`drive`)\n\n## Shipped since: the polish\n\n## Notes\n\n## Notes\n"
        "\n### final_shielded.toml, 3 seeds\n<a name=\"custom\"></a>\n", encoding="utf-8")
    good = ["docs/page.md", "docs/page.md#a-page", "docs/page.md#how-it-drives-drive",
            "docs/page.md#shipped-since-the-polish", "docs/page.md#notes-1", "docs/page.md#custom",
            "docs/page.md#final_shieldedtoml-3-seeds", "data", "data/", "https://example.org/nowhere.md",
            "#title", "docs/page.md#A-Page"]
    bad = ["docs/missing.md", "docs/page.md#no-such-heading", "docs/page.md#notes-2", "#nowhere",
           "data/missing.csv"]
    body = "# Title\n\n" + "\n".join(f"- [l{i}]({t})" for i, t in enumerate(good + bad))
    body += "\n\n```\n[not a link](docs/fenced.md)\n```\nand `[code](docs/span.md)`\n"
    body += "\n![figure](docs/missing.png)\n[ref]: docs/nothing.md\n"
    readme = tmp_path / "README.md"
    readme.write_text(body, encoding="utf-8")
    problems = broken_links(readme)
    found = sorted(p.split(": ")[1] for p in problems)
    assert found == sorted(bad + ["docs/missing.png", "docs/nothing.md"]), problems
    assert doc_files(tmp_path) == [readme, tmp_path / "docs" / "page.md"]


def test_slugs_follow_githubs_rule():
    assert slug("Results (measured; commands to rerun them)") == "results-measured-commands-to-rerun-them"
    assert slug("One policy for every route (beyond the thesis: limitation 3)") == \
        "one-policy-for-every-route-beyond-the-thesis-limitation-3"
    assert slug("**Shipped since:** the `drive_searched` rollout") == "shipped-since-the-drive_searched-rollout"
    assert slug("Kybartai -> Paneriai stand-in (`kybartai_paneriai/`)") == "kybartai---paneriai-stand-in-kybartai_paneriai"
