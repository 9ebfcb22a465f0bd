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


# ----------------------------------------------------------------------------- the public names

# What the README and the package docstring show a user, beyond the signatures below: renaming one is a
# decision with a CHANGELOG line (CHANGELOG.md), and this list changes with it.
PUBLIC = {
    "torchrl_pql": ["PQLLoss", "BetaTimeSampler", "JacobianRegularizer", "make_pql_networks", "make_update", "load_policy",
                    "VARIANTS", "OGBenchExperienceReplay", "__version__"],
    "torchrl_pql.loss": ["PQLLoss.from_variant", "PQLLoss.flow_loss", "PQLLoss.pde_loss", "PQLLoss.flow_terms"],
    "torchrl_pql.time_sampler": ["BetaTimeSampler.sample"],
    "torchrl_pql.update": ["Update.check", "NonFiniteError"],
    "torchrl_pql.data": ["load_dataset", "register", "OfflineDataset", "DatasetError", "default_data_dir"],
    "torchrl_pql.config": ["PQLConfig", "PQLLossConfig", "apply", "from_dict", "make_pql_loss"],
    "torchrl_pql.runs": ["configure", "configure_and_load", "load_run", "load_policy", "evaluate_run"],
    "torchrl_pql.trainer": ["train", "make_trainer", "PQLTrainer"],
    "torchrl_pql.video": ["record"],
    "torchrl_pql.sweep": ["Sweep", "make_runs", "submit", "wait"],
    "torchrl_pql.study": ["collect", "aggregate", "paired", "write", "to_markdown"],
    "torchrl_pql.diagnostics": ["diagnose_run", "to_markdown", "plot"],
}


def resolve(module: str, dotted: str):
    import functools
    import importlib

    return functools.reduce(getattr, dotted.split("."), importlib.import_module(module))


@pytest.mark.parametrize("module", sorted(PUBLIC))
def test_public_names_resolve(module):
    missing = []
    for name in PUBLIC[module]:
        try:
            resolve(module, name)
        except AttributeError:
            missing.append(name)
    assert not missing, f"{module}: {missing}"


def split_top_level(text: str) -> list[str]:
    parts, depth, current = [], 0, ""
    for char in text:
        depth += char in "([{" and 1 or (char in ")]}" and -1 or 0)
        if char == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += char
    return [*parts, current]


def test_the_package_docstring_signatures_are_the_code_s():
    """Each ``name(arg, ..., kw=default)`` line of ``torchrl_pql.__doc__`` names parameters the callable has."""
    import inspect

    import torchrl_pql

    doc = re.sub(r",\n\s+", ", ", torchrl_pql.__doc__)  # continued argument lists
    checked = 0
    for dotted, args in re.findall(r"^([A-Za-z_][\w.]*)\((.*?)\)(?:\s|$|;| ->)", doc, re.M):
        module, _, name = ("torchrl_pql." + dotted.removeprefix("torchrl_pql.")).rpartition(".")
        while module not in ("torchrl_pql", *PUBLIC) and "." in module:  # Class.method
            module, _, owner = module.rpartition(".")
            name = f"{owner}.{name}"
        params = inspect.signature(resolve(module, name)).parameters
        named = [a.split("=")[0].strip() for a in split_top_level(args) if a.strip() not in ("*", "...", "")]
        assert set(named) <= set(params), f"{dotted}: {sorted(set(named) - set(params))} not in {list(params)}"
        checked += 1
    assert checked >= 9


def test_configure_and_load_returns_the_config_and_the_dataset():
    import typing

    from torchrl_pql.config import PQLConfig
    from torchrl_pql.data import OfflineDataset
    from torchrl_pql.runs import configure_and_load

    assert typing.get_type_hints(configure_and_load)["return"] == tuple[PQLConfig, OfflineDataset]
