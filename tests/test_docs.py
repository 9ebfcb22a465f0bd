"""The READMEs' relative links lead somewhere: each file exists and each #anchor is one of its headings,
as GitHub spells heading anchors (lower case, punctuation dropped, spaces as hyphens)."""
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent


def anchor(heading: str) -> str:
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_anchor_is_githubs():
    assert anchor("The CPU study: `python benchmarks/scores.py --profile study`") == \
        "the-cpu-study-python-benchmarksscorespy---profile-study"


@pytest.mark.parametrize("doc", ["README.md", "benchmarks/README.md", "tests/fixtures/data/README.md"])
def test_relative_links_resolve(doc):
    text = (ROOT / doc).read_text()
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path, _, fragment = target.partition("#")
        linked = (ROOT / doc).parent / path if path else ROOT / doc
        if not linked.exists():
            broken.append(target)
        elif fragment and fragment not in {anchor(h) for h in re.findall(r"^#+ (.*)$", linked.read_text(), re.M)}:
            broken.append(target)
    assert not broken, f"{doc}: {broken}"
