"""The application's extras: a missing one is one line naming the pip command, and the CLI answers
``--help`` from its declarations, before torch or any extra is imported."""
import importlib.util
import json
import subprocess
import sys

import pytest

from torchrl_pql.cli import main
from torchrl_pql.extras import EXTRAS, MissingExtra, extra_of, require


def without(monkeypatch, *names):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a, **k: None if name in names else real(name, *a, **k))


@pytest.mark.parametrize("argv,extra", [(["train", "--steps", "1"], "train"), (["generate", "scene"], "ogbench"),
                                        (["sweep", "ogbench:scene-play-v0"], "sweep")])
def test_a_command_without_its_extra_is_one_line_naming_the_pip_command(argv, extra, monkeypatch, capsys):
    missing = next(iter(EXTRAS[extra]))
    without(monkeypatch, missing)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"torchrl-pql {argv[0]} needs {EXTRAS[extra][missing]}: pip install 'torchrl_pql[{extra}]'" in err


def test_require_names_the_module_and_imports_nothing(monkeypatch):
    without(monkeypatch, "submitit")
    with pytest.raises(MissingExtra, match=r"^torchrl_pql.sweep needs submitit>=1.5: pip install 'torchrl_pql\[sweep\]' "
                                           r"\(or 'torchrl_pql\[all\]' for the whole application\)$"):
        require("sweep", "torchrl_pql.sweep")
    require("train", "torchrl_pql.config")  # installed: nothing raised
    assert extra_of("hydra.core") == "train" and extra_of("torch") is None


@pytest.mark.parametrize("argv", [["--help"], ["train", "--help"], ["sweep", "--help"]])
def test_help_is_answered_before_torch_or_an_extra_is_imported(argv):
    code = ("import sys, json\nfrom torchrl_pql.cli import main\ntry:\n    main(%r)\nexcept SystemExit:\n    pass\n"
            "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))" % argv)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    modules = set(json.loads(out.splitlines()[-1]))
    assert "usage: torchrl-pql" in out
    assert not modules & {"torch", "torchrl", "tensordict", "numpy", "hydra", "omegaconf", *(n for e in EXTRAS.values() for n in e)}
