"""The READMEs' relative links lead somewhere: each file exists and each #anchor is one of its headings,
as GitHub spells heading anchors (lower case, punctuation dropped, spaces as hyphens). Fenced code is
left out on both sides: a shell comment is no heading, a link in a code block no link."""
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent


def anchor(heading: str) -> str:
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def prose(path: pathlib.Path) -> str:
    return re.sub(r"^```.*?^```", "", path.read_text(), flags=re.M | re.S)


def test_anchor_and_prose_are_githubs():
    assert anchor("The CPU study: `python benchmarks/scores.py --profile study`") == \
        "the-cpu-study-python-benchmarksscorespy---profile-study"
    assert "# 1. install" not in prose(ROOT / "README.md") and "# 1. install" in (ROOT / "README.md").read_text()


@pytest.mark.parametrize("doc", ["README.md", "benchmarks/README.md"])
def test_relative_links_resolve(doc):
    targets = [t for t in re.findall(r"\]\(([^)\s]+)\)", prose(ROOT / doc)) if not re.match(r"[a-z]+:", t)]
    assert len(targets) >= 5, f"{doc}: the link pattern found only {targets}"
    broken = []
    for target in targets:
        path, _, fragment = target.partition("#")
        linked = (ROOT / doc).parent / path if path else ROOT / doc
        if not linked.exists():
            broken.append(target)
        elif fragment and fragment not in {anchor(h) for h in re.findall(r"^#+ (.*)$", prose(linked), re.M)}:
            broken.append(target)
    assert not broken, f"{doc}: {broken}"
