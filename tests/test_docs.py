"""The docs stay true to the code: the command reference is click's own help, and every relative link resolves.

- docs/reference.md is what ``python -m selfcal_cli.cli.reference`` writes now;
- every relative link (and image) of README.md, docs/*.md and benchmarks/README.md points at a file of the
  checkout, and every ``#anchor`` at a heading of the file it names;
- no doc names a machine's absolute paths.
"""

from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import pytest

from selfcal_cli.cli.reference import REGENERATE, render

REPO = Path(__file__).resolve().parents[1]
DOCS = sorted([REPO / "README.md", REPO / "benchmarks" / "README.md", *(REPO / "docs").glob("*.md")])

_FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
_CODE = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$", re.M)


def _prose(text: str) -> str:
    """The text without fenced blocks and code spans (their brackets are not links)."""
    return _CODE.sub("", _FENCE.sub("", text))


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped but '-' and '_', spaces to '-'.

    >>> github_anchor("OpenCV's SIFT (the default; `--extractor colmap` for COLMAP's own)")
    'opencvs-sift-the-default---extractor-colmap-for-colmaps-own'
    """
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).replace("`", "").lower()
    kept = (c for c in text if c in " -_" or unicodedata.category(c)[0] in "LMN")
    return "".join(kept).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a markdown file, with GitHub's -1, -2 suffixes for repeats."""
    seen: dict[str, int] = {}
    out = set()
    for heading in _HEADING.findall(_FENCE.sub("", path.read_text(encoding="utf-8"))):
        slug = github_anchor(heading)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def relative_links(path: Path) -> list[str]:
    targets = _LINK.findall(_prose(path.read_text(encoding="utf-8")))
    return [t for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:", t)]  # http:, https:, mailto: ...


def test_reference_is_current():
    doc = REPO / "docs" / "reference.md"
    assert doc.is_file(), f"docs/reference.md is missing: run `{REGENERATE}`"
    assert doc.read_text(encoding="utf-8") == render(), f"docs/reference.md is stale: run `{REGENERATE}`"


def test_reference_covers_every_command():
    import click

    from selfcal_cli.cli.main import cli

    text = render()

    def walk(group, path):
        for name, command in group.commands.items():
            yield f"{path} {name}", command
            if isinstance(command, click.Group):
                yield from walk(command, f"{path} {name}")

    for path, command in walk(cli, "selfcal"):
        assert f"## `{path}`" in text, path
        for param in command.params:
            if isinstance(param, click.Option) and not param.hidden:
                assert param.opts[-1] in text, f"{path} {param.opts[-1]}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(REPO).as_posix())
def test_relative_links_resolve(doc):
    broken = []
    for target in relative_links(doc):
        file, _, anchor = target.partition("#")
        dest = (doc.parent / file).resolve() if file else doc
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: no heading with that anchor in {dest.relative_to(REPO).as_posix()}")
    assert not broken, f"{doc.relative_to(REPO).as_posix()}: " + "; ".join(broken)


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(REPO).as_posix())
def test_no_machine_paths(doc):
    found = re.findall(r"(?<![\w.~])/(?:work|home|root|Users)/[\w./-]*", doc.read_text(encoding="utf-8"))
    assert not found, f"{doc.relative_to(REPO).as_posix()} names absolute machine paths: {sorted(set(found))}"
