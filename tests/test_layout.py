"""The package reads top-down: cli -> (sweep, diagnostics) -> runs -> trainer -> (hooks, online, video,
evaluate, loss, data, ...), and no module imports one at its own layer or above, at the top of
the file or inside a function."""
import ast
import pathlib

import torchrl_pql

LAYERS = [
    {"options", "extras", "signals", "process", "_compat"},  # _compat imports no module of the package
    {"checkpoints", "jacobian", "time_sampler", "networks", "update", "presets", "report", "data.common"},
    {"data.ogbench", "data.minari", "data.d4rl", "loss"},
    {"data", "data.generate", "config"},
    {"evaluate", "rundir"},
    {"video", "online"},
    {"hooks"},
    {"trainer"},
    {"runs"},
    {"diagnostics", "sweep"},
    {"study"},
    {"cli"},
    {"__main__"},
]
LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}
ROOT = pathlib.Path(torchrl_pql.__file__).parent


def imports(path: pathlib.Path) -> set[str]:
    """The torchrl_pql modules a file imports, by their names under the package."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("torchrl_pql"):
            module = node.module.removeprefix("torchrl_pql").lstrip(".")
            if not module:  # from torchrl_pql import x: x is a module or a name of the package's top
                found.update(alias.name for alias in node.names if alias.name in LAYER)
            else:
                found.add(module)
        elif isinstance(node, ast.Import):
            found.update(a.name.removeprefix("torchrl_pql.") for a in node.names if a.name.startswith("torchrl_pql."))
    return found


def test_every_module_has_a_layer():
    modules = {str(p.relative_to(ROOT).with_suffix("")).replace("/", ".").removesuffix(".__init__")
               for p in ROOT.rglob("*.py")} - {"__init__"}
    assert modules == set(LAYER)


def test_no_module_imports_its_own_layer_or_above():
    upward = []
    for name, layer in LAYER.items():
        path = ROOT / (name.replace(".", "/") + ".py")
        if not path.exists():
            path = ROOT / name.replace(".", "/") / "__init__.py"
        for imported in imports(path):
            base = imported if imported in LAYER else imported.rsplit(".", 1)[0]
            if base != name and not base.startswith(name + ".") and LAYER[base] >= layer:
                upward.append(f"{name} imports {imported}")
    assert not upward


# ----------------------------------------------------------------------------- the core stands alone

CORE = "from torchrl_pql import BetaTimeSampler, JacobianRegularizer, PQLLoss, VARIANTS, make_pql_networks, make_update"
TORCHRL = "import torchrl, torchrl.objectives, torchrl.modules, torchrl.data"
APPLICATION = {"gymnasium", "ogbench", "minari", "h5py", "hydra", "omegaconf", "submitit", "rliable", "pandas", "matplotlib",
               "wandb", "imageio", "gymnasium_robotics", "scipy"}


PROBE = """
import json, sys
def registered():
    from torchrl.data.datasets import load_dataset
    try:
        load_dataset("ogbench:cube-single-play-v0", data_dir="/nonexistent")
    except ValueError as err:
        return "Unknown dataset source" not in str(err)
    except Exception:
        return True
"""


def run(code: str) -> dict:
    """What a fresh interpreter prints, as JSON, after ``PROBE`` and ``code``."""
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", PROBE + code], capture_output=True, text=True, check=True).stdout
    return json.loads(out.splitlines()[-1])


def test_the_core_imports_nothing_beyond_torchrl_and_changes_no_registry():
    """``import torchrl_pql`` and its core names load what torchrl (with its objectives, modules and data) loads
    itself, and of torchrl_pql only the core's modules; they add no prefix to torchrl's dataset registry, which
    ``torchrl_pql.data`` does, where data is asked for."""
    found = run(f"{TORCHRL}\ntorchrl = sorted(sys.modules)\nimport torchrl_pql\n{CORE}\ncore = sorted(sys.modules)\n"
                "before = registered()\nimport torchrl_pql.data\n"
                "print(json.dumps({'torchrl': torchrl, 'core': core, 'before': before, 'after': registered()}))")
    core, torchrl = set(found["core"]), set(found["torchrl"])
    assert {m.split(".")[0] for m in core - torchrl} == {"torchrl_pql"}
    assert not {m.split(".")[0] for m in core} & APPLICATION
    ours = {m.removeprefix("torchrl_pql.") for m in core if m.startswith("torchrl_pql.")}
    assert ours == {"options", "jacobian", "time_sampler", "networks", "loss", "update"}
    assert (found["before"], found["after"]) == (False, True)
    assert "torch" not in run("import torchrl_pql\nprint(json.dumps(sorted(sys.modules)))")  # where the CLI's --help starts


def test_setup_cfg_extras_are_the_extras_module():
    """setup.cfg's extras are extras.EXTRAS, ``all`` is their union, ``test`` holds ``all``; the core requires
    torch, torchrl, tensordict and numpy only."""
    import configparser
    import re

    from torchrl_pql.extras import EVERYTHING, EXTRAS

    cfg = configparser.ConfigParser()
    cfg.read(ROOT.parent / "setup.cfg")

    def requirements(text):
        return {line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")}

    def names(reqs):
        return {re.split(r"[\[<>=!]", r)[0] for r in reqs}

    assert names(requirements(cfg["options"]["install_requires"])) == {"torch", "torchrl", "tensordict", "numpy"}
    extras = {k: requirements(v) for k, v in cfg["options.extras_require"].items()}
    assert {k: extras[k] for k in EXTRAS} == {k: set(v.values()) for k, v in EXTRAS.items()}
    union = set().union(*(set(v.values()) for v in EXTRAS.values()))
    assert extras[EVERYTHING] == union
    assert names(union) <= names(extras["test"])


def test_benchmark_scripts_import_what_the_package_has():
    """Every ``from torchrl_pql... import name`` in benchmarks/ resolves (a module moved by a refactor breaks a
    benchmark only when it runs, which CI does not do)."""
    import importlib
    import importlib.util

    missing = []
    for path in sorted((ROOT.parent / "benchmarks").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("torchrl_pql"):
                module = importlib.import_module(node.module)
                for alias in node.names:
                    if not hasattr(module, alias.name) and importlib.util.find_spec(f"{node.module}.{alias.name}") is None:
                        missing.append(f"{path.name}:{node.lineno} {node.module}.{alias.name}")
    assert not missing
